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

    /// How far (m, horizontally) the carried block's centre lies from where the task wants it —
    /// the red block's centre (stack-blocks) or the pad's (pick-place, handover) — while it is
    /// released and still at the height of lying on that target (for a pad, 4 mm thin, that is
    /// also the table beside it); `None` otherwise (held, moving, or not at the height of lying
    /// on its target).
    /// Stack-blocks succeeds within 1.5 cm; the evaluation reports the closest an episode came,
    /// which tells a near miss from a block never put down on its target.
    pub fn placement_offset(self, w: &World) -> Option<f32> {
        let carried = self.carried_block();
        if !at_rest(w, carried) {
            return None;
        }
        let p = w.block_pose(carried).translation;
        // The target's centre, and how far above it the carried block's centre lies on it.
        let (target, lift) = match self {
            Task::StackBlocks => (w.block_pose(0).translation, 2.0 * BLOCK_HALF),
            Task::PickPlace | Task::Handover => (w.pads[0].center, PAD_HALF[2] + BLOCK_HALF),
        };
        ((p.z - target.z - lift).abs() < 0.006).then(|| (p.x - target.x).hypot(p.y - target.y))
    }

    /// Whether the task is done in `world`.
    pub fn success(self, w: &World) -> bool {
        let on_pad = |b: usize, pad: usize| {
            let p = w.block_pose(b).translation;
            let c = w.pads[pad].center;
            let rest_z = c.z + PAD_HALF[2] + BLOCK_HALF;
            (p.x - c.x).abs() <= PAD_HALF[0] - 0.01
                && (p.y - c.y).abs() <= PAD_HALF[1] - 0.01
                && (p.z - rest_z).abs() < 0.006
                && at_rest(w, b)
        };
        match self {
            Task::PickPlace => on_pad(0, 0),
            Task::StackBlocks => {
                self.placement_offset(w).is_some_and(|d| d <= 0.015)
                    && (w.block_pose(0).translation.z - BLOCK_HALF).abs() < 0.006
                    && at_rest(w, 0)
            }
            Task::Handover => on_pad(0, 0) && w.grasp_history[0] == [Arm::Left, Arm::Right],
        }
    }
}

/// Released and (nearly) still: a block that lies where it was put.
fn at_rest(w: &World, block: usize) -> bool {
    w.holder(block).is_none() && w.block_speed(block) < 0.05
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

    /// A black block set down on the red one, `dx` off its centre, after the blocks settle.
    fn stacked(dx: f32) -> World {
        let mut w = World::new();
        w.add_block(Color::Red, Vec3::new(0.0, 0.2, BLOCK_HALF), 0.0);
        w.add_block(
            Color::Black,
            Vec3::new(dx, 0.2, 3.0 * BLOCK_HALF + 0.001),
            0.0,
        );
        w.settle(1.0);
        w
    }

    #[test]
    fn stacking_succeeds_within_one_and_a_half_centimetres_and_reports_the_offset() {
        for (dx, solved) in [(0.0, true), (0.01, true), (0.013, true), (0.018, false)] {
            let w = stacked(dx);
            let d = Task::StackBlocks
                .placement_offset(&w)
                .expect("the black block lies on the red one");
            assert!((d - dx).abs() < 0.002, "set {dx} m off, measured {d} m");
            assert_eq!(Task::StackBlocks.success(&w), solved, "{dx} m off");
        }
        // On the table beside the red block: no placement on it, no success.
        let mut w = World::new();
        w.add_block(Color::Red, Vec3::new(0.0, 0.2, BLOCK_HALF), 0.0);
        w.add_block(Color::Black, Vec3::new(0.0, 0.3, BLOCK_HALF), 0.0);
        w.settle(0.5);
        assert_eq!(Task::StackBlocks.placement_offset(&w), None);
        assert!(!Task::StackBlocks.success(&w));
        // A fresh stack-blocks scene: the black block lies on the table.
        assert_eq!(
            Task::StackBlocks.placement_offset(&Task::StackBlocks.spawn(3)),
            None
        );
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
