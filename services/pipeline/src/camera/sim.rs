//! The simulator in closed loop: each control period it applies the newest chunk's step that is due,
//! steps the physics and renders both views.
//!
//! "Due" is measured on one of two clocks. On the wall clock (realtime mode) step `k` of a chunk is
//! due at `t_obs + k·dt`. On simulated time (the deterministic modes) the transition from frame
//! `i − 1` to frame `i` applies step `i − obs` of the newest chunk — and the camera does not make that
//! transition before the chunk of frame `i − 1` has arrived — so a run gives the same episodes on any
//! machine at any speed. With zero latency both clocks pick the same step.
//!
//! With chunk execution the camera observes once per chunk and runs `n_action_steps` control
//! periods between observations ([`SimSource::period`]); on simulated time period `k` applies step
//! `k` — what the policy was trained on, a chunk's step 0 being the action taken at its observation
//! — so a lockstep run executes every chunk exactly as `r3dp eval policy` does in process.

use anyhow::Result;
use r3dp_schemas::{ActionChunkHeader, FrameHeader};
use r3dp_settings::Pipeline;
use r3dp_telemetry::episodes::{EpisodeOutcome, Episodes};

/// When a step is due.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Due {
    /// CLOCK_MONOTONIC now, ns.
    WallNs(u64),
    /// The frame the transition leads to (receding execution).
    Frame(u64),
    /// Step `k` of the newest chunk (chunk execution on simulated time).
    Step(u32),
}

/// The step of `h` that is due at `at`, if the chunk still covers it.
pub fn due_step(h: &ActionChunkHeader, at: Due) -> Option<u32> {
    match at {
        Due::WallNs(now) => {
            let half = h.dt_ns / 2;
            (0..h.horizon).find(|&k| h.step_time_ns(k).saturating_add(half) >= now)
        }
        Due::Frame(id) => {
            let k = id.checked_sub(h.obs_frame_id)?;
            (k < u64::from(h.horizon)).then_some(k as u32)
        }
        Due::Step(k) => (k < h.horizon).then_some(k),
    }
}

/// The simulator source.
pub struct SimSource {
    env: r3dp_sim::Env,
    /// Newest chunk: its header and `horizon × action_dim` values.
    chunk: Option<(ActionChunkHeader, Vec<f32>)>,
    episodes: u64,
    solved: u64,
    /// Transitions that applied a policy step.
    applied: u64,
    /// Transitions without a due step (the pose was held).
    held: u64,
    first_frame: bool,
    /// Frames observed since the current episode began (the headers' `episode_frame`).
    episode_frame: u32,
    /// Finished episodes.
    outcomes: Vec<EpisodeOutcome>,
}

impl SimSource {
    /// The task's first episode (seed `camera.sim_seed`) at the pipeline's resolution and rate.
    pub fn open(p: &Pipeline) -> Result<Self> {
        let task = r3dp_sim::Task::parse(&p.camera.task)?;
        let config = r3dp_sim::EnvConfig {
            width: p.width,
            height: p.height,
            control_dt: (1.0 / p.rate_hz) as f32,
            shadows: true,
            vary_light: false,
        };
        let env = r3dp_sim::Env::new(task, p.camera.sim_seed, config)?;
        Ok(Self {
            env,
            chunk: None,
            episodes: 0,
            solved: 0,
            applied: 0,
            held: 0,
            first_frame: true,
            episode_frame: 0,
            outcomes: Vec::new(),
        })
    }

    /// Frame `id` (receding execution): one control period (except before the first frame), then
    /// both views rendered.
    pub fn frame(
        &mut self,
        id: u64,
        due: Due,
        t_capture_ns: u64,
        payload: &mut [u8],
    ) -> Result<FrameHeader> {
        if !std::mem::take(&mut self.first_frame) {
            self.period(due)?;
        }
        Ok(self.observe(id, t_capture_ns, payload))
    }

    /// Frame `id` of the current state, both views rendered, without stepping.
    pub fn observe(&mut self, id: u64, t_capture_ns: u64, payload: &mut [u8]) -> FrameHeader {
        let mut h = self.env.frame_header(id, t_capture_ns);
        h.episode_frame = self.episode_frame;
        self.episode_frame += 1;
        let views = self.env.render();
        self.env.write_payload(&h, &views, payload);
        h
    }

    /// Keeps the chunk if it is newer than the one held; why not if it does not fit the simulator:
    /// its action width, a short payload, or a NaN or infinite action (a policy fault: the world
    /// would hold those components silently, so the chunk is refused and counted instead).
    pub fn offer(&mut self, h: &ActionChunkHeader, payload: &[u8]) -> Result<(), String> {
        if h.action_dim as usize != r3dp_sim::ACTION_DIM {
            return Err(format!(
                "action_dim {}: the simulator takes {}",
                h.action_dim,
                r3dp_sim::ACTION_DIM
            ));
        }
        let n = h.horizon as usize * h.action_dim as usize;
        let Some(bytes) = payload.get(..4 * n) else {
            return Err(format!(
                "payload of {} bytes for {} × {} actions",
                payload.len(),
                h.horizon,
                h.action_dim
            ));
        };
        let values: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if let Some(i) = values.iter().position(|x| !x.is_finite()) {
            return Err(format!(
                "action {i} (step {}, joint {}) is {}; expected finite values",
                i / h.action_dim as usize,
                i % h.action_dim as usize,
                values[i]
            ));
        }
        if self
            .chunk
            .as_ref()
            .is_none_or(|(old, _)| old.obs_frame_id < h.obs_frame_id)
        {
            self.chunk = Some((*h, values));
        }
        Ok(())
    }

    /// One control period: the newest chunk's due step, or hold the current pose; an episode that
    /// ends (solved or out of steps) is reset to the next seed. Returns whether it ended.
    pub fn period(&mut self, due: Due) -> Result<bool> {
        let step = self.chunk.as_ref().and_then(|(h, v)| {
            due_step(h, due).map(|k| {
                let d = h.action_dim as usize;
                v[k as usize * d..(k as usize + 1) * d].to_vec()
            })
        });
        let action = match step {
            Some(a) => {
                self.applied += 1;
                a
            }
            None => {
                self.held += 1;
                let mut a = Vec::with_capacity(r3dp_sim::ACTION_DIM);
                for g in &self.env.world.grippers {
                    a.extend([
                        g.pos.x,
                        g.pos.y,
                        g.pos.z,
                        g.yaw,
                        if g.closing { 0.0 } else { 1.0 },
                    ]);
                }
                a
            }
        };
        self.env.step(&action)?;
        let ended = self.env.success() || self.env.timed_out();
        if ended {
            self.episodes += 1;
            self.solved += u64::from(self.env.success());
            tracing::info!(
                task = %self.env.task,
                seed = self.env.seed,
                success = self.env.success(),
                steps = self.env.steps,
                "episode ended; resetting"
            );
            self.outcomes.push(EpisodeOutcome {
                seed: self.env.seed,
                success: self.env.success(),
                steps: self.env.steps,
            });
            let next = self.env.seed + 1;
            self.env.reset(next);
            self.chunk = None;
            self.episode_frame = 0;
        }
        Ok(ended)
    }

    /// Episodes finished so far.
    pub fn finished(&self) -> u64 {
        self.outcomes.len() as u64
    }

    /// The finished episodes, and the one still running if it has taken a step.
    pub fn episodes(&self) -> Episodes {
        Episodes {
            task: self.env.task.to_string(),
            episodes: self.outcomes.clone(),
            unfinished: (self.env.steps > 0).then_some(self.env.seed),
        }
    }

    /// The end-of-run line.
    pub fn report(&self) -> String {
        format!(
            "; simulator {}: {} episodes ended ({} solved), {} policy steps applied, {} periods held pose without a due step",
            self.env.task, self.episodes, self.solved, self.applied, self.held
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(obs: u64) -> ActionChunkHeader {
        ActionChunkHeader {
            obs_frame_id: obs,
            t_obs_ns: 1_000_000_000,
            dt_ns: 100_000_000,
            horizon: 8,
            action_dim: 10,
            ..Default::default()
        }
    }

    #[test]
    fn simulated_time_counts_frames_and_agrees_with_a_zero_latency_wall_clock() {
        let h = chunk(5);
        assert_eq!(due_step(&h, Due::Frame(6)), Some(1));
        assert_eq!(due_step(&h, Due::Frame(12)), Some(7));
        assert_eq!(due_step(&h, Due::Frame(13)), None, "past the horizon");
        assert_eq!(due_step(&h, Due::Frame(4)), None, "before the observation");
        // One period after capture, the wall clock picks step 1 too.
        assert_eq!(due_step(&h, Due::WallNs(1_100_000_000)), Some(1));
        assert_eq!(due_step(&h, Due::WallNs(1_000_000_000 + 900_000_000)), None);
        // Chunk execution on simulated time names the step itself.
        assert_eq!(due_step(&h, Due::Step(0)), Some(0));
        assert_eq!(due_step(&h, Due::Step(8)), None, "past the horizon");
    }
}
