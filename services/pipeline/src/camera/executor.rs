//! The chunk executor's pure core: which steps of each arriving action chunk execute and which are
//! stale, and which frames a chunk answered. No I/O and no clock: the camera's loop passes the time
//! (or the simulated frame) a chunk arrives at and records what it returns.
//!
//! A step already due when its chunk arrives is stale (Diffusion Policy's latency rule). On simulated
//! time in chunk execution the world waits for the chunk, so nothing is stale; with receding execution
//! on simulated time the next transition leads to frame `f + 1`, so the steps before `f + 1 − obs`
//! are stale; on the wall clock [`crate::wire::stale_steps`] decides.

use r3dp_schemas::ActionChunkHeader;

/// When a chunk arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrival {
    /// Simulated time: the newest published frame was `frame`.
    Frame(u64),
    /// CLOCK_MONOTONIC ns.
    WallNs(u64),
}

/// What one chunk did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Executed {
    /// Steps that run (of the executed span: `n_action_steps` in chunk execution, else the horizon).
    pub executed: u64,
    /// Steps of that span already due on arrival: skipped.
    pub stale: u64,
    /// Whether it answered a frame no earlier chunk answered (of this camera start).
    pub answered: bool,
}

/// Counts over a run: chunks, executed and stale steps, and the frames chunks answered.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Executor {
    /// Steps executed.
    pub executed: u64,
    /// Steps skipped as stale.
    pub stale: u64,
    /// Chunks received.
    pub chunks: u64,
    /// Frames of this start a chunk answered (each counted once, in the order they come — a chunk
    /// older than the newest answered counts as none; chunks of an earlier start's frames are not
    /// counted), so `sent − answered` frames never got one.
    pub answered: u64,
    /// This start's first frame id.
    first: u64,
    /// The newest frame a chunk answered.
    newest: Option<u64>,
    /// Chunk execution: the steps of each chunk that are executed (`n_action_steps`).
    chunk_steps: Option<u32>,
}

impl Executor {
    /// An executor for a camera start whose first frame is `first`; `chunk_steps` = `Some(n)` with
    /// chunk execution (`n_action_steps`), `None` when every period replans.
    pub fn new(first: u64, chunk_steps: Option<u32>) -> Self {
        Self {
            first,
            chunk_steps,
            ..Self::default()
        }
    }

    /// Executes chunk `h` arriving at `at`, frames below `sent` having been published.
    pub fn execute(&mut self, h: &ActionChunkHeader, sent: u64, at: Arrival) -> Executed {
        let span = self.chunk_steps.map_or(h.horizon, |n| n.min(h.horizon));
        let stale = match (self.chunk_steps, at) {
            // Chunk execution on simulated time: the world waited for the chunk.
            (Some(_), Arrival::Frame(_)) => 0,
            // Receding: the next transition leads to frame `f + 1` and applies step `f + 1 − obs`.
            (None, Arrival::Frame(f)) => {
                (f + 1).saturating_sub(h.obs_frame_id).min(u64::from(span))
            }
            (_, Arrival::WallNs(now)) => crate::wire::stale_steps(h, now, self.chunk_steps),
        };
        let executed = u64::from(span) - stale;
        self.stale += stale;
        self.executed += executed;
        self.chunks += 1;
        // Only this start's frames: a late chunk of an earlier start (ids beyond ours when it ran
        // without a generation) would otherwise mask every chunk after it.
        let answered = (self.first..sent).contains(&h.obs_frame_id)
            && self.newest.is_none_or(|n| h.obs_frame_id > n);
        if answered {
            self.answered += 1;
            self.newest = Some(h.obs_frame_id);
        }
        Executed {
            executed,
            stale,
            answered,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(obs: u64, t_obs_ns: u64) -> ActionChunkHeader {
        ActionChunkHeader {
            obs_frame_id: obs,
            t_obs_ns,
            dt_ns: 100,
            horizon: 16,
            action_dim: 10,
            ..Default::default()
        }
    }

    fn done(executed: u64, stale: u64, answered: bool) -> Executed {
        Executed {
            executed,
            stale,
            answered,
        }
    }

    #[test]
    fn on_simulated_time_chunk_execution_never_skips_a_step() {
        let mut e = Executor::new(0, Some(8));
        // However late the chunk of frame 3 comes (frame 9 already out), the world waited for it.
        assert_eq!(
            e.execute(&chunk(3, 0), 10, Arrival::Frame(9)),
            done(8, 0, true)
        );
        // More steps than the horizon: only the horizon runs.
        let mut e = Executor::new(0, Some(32));
        assert_eq!(
            e.execute(&chunk(0, 0), 1, Arrival::Frame(0)),
            done(16, 0, true)
        );
    }

    #[test]
    fn receding_on_simulated_time_skips_the_steps_before_the_next_frame() {
        let mut e = Executor::new(0, None);
        // On time (frame 5 is the newest, its own chunk): step 0 belongs to the past transition.
        assert_eq!(
            e.execute(&chunk(5, 0), 6, Arrival::Frame(5)),
            done(15, 1, true)
        );
        // Two frames late: steps 0..=2 are due before frame 8.
        assert_eq!(
            e.execute(&chunk(6, 0), 9, Arrival::Frame(8)),
            done(13, 3, true)
        );
        // Later than the whole horizon: everything is stale.
        assert_eq!(
            e.execute(&chunk(7, 0), 40, Arrival::Frame(39)),
            done(0, 16, true)
        );
        assert_eq!((e.executed, e.stale, e.chunks), (28, 20, 3));
    }

    #[test]
    fn on_the_wall_clock_a_step_is_stale_once_due() {
        let mut e = Executor::new(0, None);
        // 250 ns after the observation with dt 100: steps 0, 1, 2 are past.
        assert_eq!(
            e.execute(&chunk(0, 1000), 1, Arrival::WallNs(1250)),
            done(13, 3, true)
        );
        // Chunk execution: step k drives the period after t_obs + k·dt, stale once (k+1)·dt passed.
        let mut e = Executor::new(0, Some(4));
        assert_eq!(
            e.execute(&chunk(0, 1000), 1, Arrival::WallNs(1250)),
            done(2, 2, true)
        );
        assert_eq!(
            e.execute(&chunk(1, 1000), 2, Arrival::WallNs(900)),
            done(4, 0, true)
        );
    }

    #[test]
    fn a_frame_is_answered_once_in_order_and_only_by_this_start() {
        let first = r3dp_schemas::first_frame_id(1);
        let mut e = Executor::new(first, Some(8));
        let at = Arrival::Frame(first + 5);
        // Of the previous start (an id below ours): executed, but it answers none of our frames.
        assert!(!e.execute(&chunk(7, 0), first + 6, at).answered);
        assert!(e.execute(&chunk(first + 1, 0), first + 6, at).answered);
        // A duplicate and an older chunk answer nothing new.
        assert!(!e.execute(&chunk(first + 1, 0), first + 6, at).answered);
        assert!(!e.execute(&chunk(first, 0), first + 6, at).answered);
        // A frame not yet published (a corrupt or foreign id) is not ours either.
        assert!(!e.execute(&chunk(first + 9, 0), first + 6, at).answered);
        assert!(e.execute(&chunk(first + 3, 0), first + 6, at).answered);
        assert_eq!((e.chunks, e.answered, e.executed), (6, 2, 48));
    }
}
