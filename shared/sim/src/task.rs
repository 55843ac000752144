//! The three tasks, mirroring the paper's 3D-reasoning tasks: object poses drawn from a seed, a
//! success rule in code and a step limit.

use crate::world::{Arm, BLOCK_HALF, Color, PAD_HALF, World};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::Vec3;

/// A tabletop task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Put the red block on the blue pad.
    PickPlace,
    /// Put the black block on the red one.
    StackBlocks,
    /// The left arm picks the red block and hands it to the right arm, which puts it on the blue pad.
    Handover,
}

impl Task {
    pub const ALL: [Task; 3] = [Task::PickPlace, Task::StackBlocks, Task::Handover];

    /// The task's command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Task::PickPlace => "pick-place",
            Task::StackBlocks => "stack-blocks",
            Task::Handover => "handover",
        }
    }

    /// Parses a task name; the error lists the tasks.
    pub fn parse(name: &str) -> Result<Self, crate::Error> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| crate::Error::UnknownTask {
                name: name.to_owned(),
                known: Self::ALL.map(Task::name).join(", "),
            })
    }

    /// The block the task is about moving: the red one, or in stack-blocks the black one (index 1;
    /// the red one is its base). Evaluation counts a grasp only of this block.
    pub fn carried_block(self) -> usize {
        match self {
            Task::PickPlace | Task::Handover => 0,
            Task::StackBlocks => 1,
        }
    }

    /// Control steps before an episode counts as failed.
    pub fn step_limit(self) -> u32 {
        match self {
            Task::PickPlace | Task::StackBlocks => 120,
            Task::Handover => 200,
        }
    }

    /// Builds the task's scene for `seed`.
    pub fn spawn(self, seed: u64) -> World {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5231_4450_7369_6d00);
        let mut w = World::new();
        let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let yaw = |rng: &mut ChaCha8Rng| rng.random_range(-0.6f32..0.6);
        // Two distinct spots on one side of the table (both within one arm's reach).
        let two_spots = |rng: &mut ChaCha8Rng, side: f32| loop {
            let a = (
                rng.random_range(-0.12f32..0.15),
                side * rng.random_range(0.06f32..0.30),
            );
            let b = (
                rng.random_range(-0.12f32..0.15),
                side * rng.random_range(0.06f32..0.30),
            );
            if (a.0 - b.0).hypot(a.1 - b.1) > 0.13 {
                break (a, b);
            }
        };
        match self {
            Task::PickPlace => {
                let (a, b) = two_spots(&mut rng, side);
                let yb = yaw(&mut rng);
                w.add_block(Color::Red, Vec3::new(a.0, a.1, BLOCK_HALF), yb);
                w.add_pad(Color::Blue, b.0, b.1);
            }
            Task::StackBlocks => {
                let (a, b) = two_spots(&mut rng, side);
                let (ya, yb) = (yaw(&mut rng), yaw(&mut rng));
                w.add_block(Color::Red, Vec3::new(a.0, a.1, BLOCK_HALF), ya);
                w.add_block(Color::Black, Vec3::new(b.0, b.1, BLOCK_HALF), yb);
            }
            Task::Handover => {
                let block = (
                    rng.random_range(-0.10f32..0.15),
                    rng.random_range(0.14f32..0.30),
                );
                let pad = (
                    rng.random_range(-0.10f32..0.15),
                    -rng.random_range(0.14f32..0.30),
                );
                let yb = yaw(&mut rng);
                w.add_block(Color::Red, Vec3::new(block.0, block.1, BLOCK_HALF), yb);
                w.add_pad(Color::Blue, pad.0, pad.1);
            }
        }
        w.settle(0.2);
        w
    }

    /// Whether the task is done in `world`.
    pub fn success(self, w: &World) -> bool {
        let at_rest = |b: usize| w.holder(b).is_none() && w.block_speed(b) < 0.05;
        let on_pad = |b: usize, pad: usize| {
            let p = w.block_pose(b).translation;
            let c = w.pads[pad].center;
            let rest_z = c.z + PAD_HALF[2] + BLOCK_HALF;
            (p.x - c.x).abs() <= PAD_HALF[0] - 0.01
                && (p.y - c.y).abs() <= PAD_HALF[1] - 0.01
                && (p.z - rest_z).abs() < 0.006
                && at_rest(b)
        };
        match self {
            Task::PickPlace => on_pad(0, 0),
            Task::StackBlocks => {
                let (red, black) = (w.block_pose(0).translation, w.block_pose(1).translation);
                (black.x - red.x).hypot(black.y - red.y) <= 0.015
                    && (black.z - red.z - 2.0 * BLOCK_HALF).abs() < 0.006
                    && (red.z - BLOCK_HALF).abs() < 0.006
                    && at_rest(1)
                    && at_rest(0)
            }
            Task::Handover => on_pad(0, 0) && w.grasp_history[0] == [Arm::Left, Arm::Right],
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spawns_are_seeded() {
        for t in Task::ALL {
            let a = t.spawn(7);
            let b = t.spawn(7);
            let c = t.spawn(8);
            assert_eq!(a.block_pose(0), b.block_pose(0));
            assert_ne!(a.block_pose(0), c.block_pose(0));
            assert!(!t.success(&a), "{t} must not start solved");
        }
    }

    #[test]
    fn unknown_task_lists_the_tasks() {
        let e = Task::parse("juggle").unwrap_err().to_string();
        assert!(
            e.contains("juggle") && e.contains("pick-place, stack-blocks, handover"),
            "{e}"
        );
    }
}
