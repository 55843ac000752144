//! The external source (`source = "external"`): another process publishes the frames — the Python
//! client (`shared/python/`), a robot's driver — and executes the action chunks. The camera node
//! then only watches, so that the supervisor and `r3dp check` treat the pipeline as with any other
//! source: it is ready at once (heartbeating, so a pipeline waiting for its robot is not a hang),
//! says so when no first frame has come after `camera.external_timeout` seconds, warns when frames
//! stop for that long (a silence: a count, not a failure — a robot may pause), and counts frames, sequence gaps, chunks and stale steps with the same rule as
//! the camera ([`crate::wire::stale_steps`]) — what the external executor will have seen.

use super::CameraArgs;
use crate::monitor::Monitor;
use crate::service::Service;
use crate::wire;
use anyhow::Result;
use r3dp_schemas::{ActionChunkHeader, FrameHeader, Stream, clock};
use r3dp_settings::Execution;
use r3dp_transport::{PortOptions, ReadMode, Received, Subscriber, Transport, shutdown, wait_any};
use std::time::{Duration, Instant};

/// What the watcher saw.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Watch {
    /// Frames received.
    pub frames: u64,
    /// First and last frame id received.
    pub ids: Option<(u64, u64)>,
    /// Frames whose id did not follow the previous one (a new publisher, or frames the client
    /// skipped); the fast encoder treats a new generation as a camera restart.
    pub id_jumps: u64,
    /// Action chunks received.
    pub chunks: u64,
    /// Received frames a chunk answered, by the camera's rule: each frame once, in the order the
    /// chunks come (a chunk older than the newest answered counts as none, one for a frame this
    /// watcher never received counts as none), so `frames − answered` frames never got a chunk.
    pub answered: u64,
    /// The newest frame id a chunk answered.
    pub newest_answered: Option<u64>,
    /// The first frame id of the current publisher generation (ids that went backwards start one).
    pub generation_first: u64,
    /// Steps executed in time.
    pub executed: u64,
    /// Steps already due when their chunk arrived (skipped).
    pub stale: u64,
    /// Silences of `external_timeout` or longer after the first frame.
    pub silences: u64,
    /// The longest gap between two frames, seconds.
    pub longest_gap_s: f64,
}

impl Watch {
    /// The camera's end line.
    pub fn line(&self, dropped: u64) -> String {
        let ids = self
            .ids
            .map_or("none".to_owned(), |(a, b)| format!("{a}..={b}"));
        format!(
            "external source: received {} frames (ids {ids}, {} id jumps, {dropped} dropped); {} \
             chunks, {} frames without a chunk, {} steps executed, {} stale steps skipped; {} \
             silences, longest gap {:.2} s",
            self.frames,
            self.id_jumps,
            self.chunks,
            self.frames.saturating_sub(self.answered),
            self.executed,
            self.stale,
            self.silences,
            self.longest_gap_s
        )
    }
}

impl Watch {
    /// Counts a received frame `id`.
    fn receive(&mut self, id: u64) {
        if let Some((_, prev)) = self.ids
            && prev.checked_add(1) != Some(id)
        {
            self.id_jumps += 1;
            if id <= prev {
                // A new publisher numbering from scratch: its frames are answered afresh.
                self.generation_first = id;
                self.newest_answered = None;
            }
        }
        if self.ids.is_none() {
            self.generation_first = id;
        }
        self.ids = Some((self.ids.map_or(id, |(a, _)| a), id));
        self.frames += 1;
    }

    /// Counts a chunk for observation `obs` (see [`Watch::answered`]).
    fn answer(&mut self, obs: u64) {
        let received = self
            .ids
            .is_some_and(|(_, last)| (self.generation_first..=last).contains(&obs));
        if received && self.newest_answered.is_none_or(|n| obs > n) {
            self.answered += 1;
            self.newest_answered = Some(obs);
        }
    }
}

/// The next well-formed sample, if any: a malformed one from the client is counted as rejected and
/// skipped, not fatal (the subscriber goes on after it).
fn next_valid<H: r3dp_schemas::WireHeader>(
    sub: &mut Subscriber<H>,
    lat: &mut Monitor,
) -> Result<Option<Received<H>>> {
    loop {
        match sub.try_next() {
            Ok(r) => return Ok(r),
            Err(e @ r3dp_transport::Error::BadSample { .. }) => lat.reject(&e.into()),
            Err(e) => return Err(e.into()),
        }
    }
}

/// Watches until SIGTERM, or until `--frames` frames have come.
pub fn run(a: &CameraArgs, s: Service) -> Result<()> {
    let p = &s.settings;
    anyhow::ensure!(
        a.episodes == 0,
        "--episodes counts simulator episodes; the external camera has none"
    );
    let tp = Transport::new(&p.ns()?, "camera")?;
    let mut frames = tp.subscriber::<FrameHeader>(
        Stream::Frames,
        ReadMode::Queue,
        PortOptions::default().delivery(p.delivery(Stream::Frames)),
    )?;
    let mut actions = tp.subscriber::<ActionChunkHeader>(
        Stream::Actions,
        ReadMode::Queue,
        PortOptions::default().delivery(p.delivery(Stream::Actions)),
    )?;
    frames.set_wait_strategy(s.wait);
    actions.set_wait_strategy(s.wait);
    println!("ready");
    let mut lat = Monitor::new(&s);
    let chunk_steps = (p.execution == Execution::Chunk).then_some(p.n_action_steps);
    let timeout = Duration::from_secs_f64(p.camera.external_timeout);
    let mut w = Watch::default();
    let started = Instant::now();
    let mut last_frame = Instant::now();
    // A silence counts from the first frame on: before it the client may still be starting.
    let (mut silent, mut told_waiting) = (false, false);
    while !shutdown::requested() && (a.frames == 0 || w.frames < a.frames) {
        lat.tick();
        wait_any(&[&frames, &actions], Duration::from_millis(100))?;
        while let Some(f) = next_valid(&mut frames, &mut lat)? {
            let h = f.header();
            if !lat.accept(p, h) {
                continue;
            }
            let gap = last_frame.elapsed().as_secs_f64();
            if w.frames > 0 {
                w.longest_gap_s = w.longest_gap_s.max(gap);
                lat.record_ns("frame_interval", (gap * 1e9) as u64);
            }
            if silent {
                tracing::info!(frame = h.frame_id, after_s = gap, "frames again");
                silent = false;
            }
            last_frame = Instant::now();
            w.receive(h.frame_id);
            lat.produced += 1;
        }
        while let Some(c) = next_valid(&mut actions, &mut lat)? {
            let h = c.header();
            let now = clock::monotonic_ns();
            lat.record_ns("action_latency", now.saturating_sub(h.t_obs_ns));
            let span = chunk_steps.map_or(h.horizon, |n| n.min(h.horizon));
            let late = wire::stale_steps(h, now, chunk_steps).min(u64::from(span));
            w.stale += late;
            w.executed += u64::from(span) - late;
            w.chunks += 1;
            w.answer(h.obs_frame_id);
        }
        if w.frames == 0 {
            if !told_waiting && started.elapsed() >= timeout {
                told_waiting = true;
                tracing::info!(
                    namespace = %p.namespace,
                    "external source: waiting for the first frame (is the client publishing to \
                     this namespace?)"
                );
                println!("external source: waiting for the first frame");
            }
        } else if !silent && last_frame.elapsed() >= timeout {
            silent = true;
            w.silences += 1;
            tracing::warn!(
                seconds = last_frame.elapsed().as_secs_f64(),
                frames = w.frames,
                "external source: no frames for {:.1} s (is the client running and publishing \
                 to namespace {}?)",
                timeout.as_secs_f64(),
                p.namespace
            );
            println!(
                "external source: no frames for {:.1} s",
                last_frame.elapsed().as_secs_f64()
            );
        }
    }
    lat.dropped = frames.stats().dropped;
    lat.finish()?;
    println!("{}", w.line(frames.stats().dropped));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_without_a_chunk_follow_the_cameras_rule_across_a_publisher_restart() {
        let mut w = Watch::default();
        for id in 0..10 {
            w.receive(id);
        }
        // 2 is older than the newest answered (3), 12 was never received: neither counts.
        for obs in [0, 3, 2, 7, 12] {
            w.answer(obs);
        }
        assert_eq!((w.chunks, w.answered), (0, 3));
        assert!(
            w.line(0).contains("7 frames without a chunk"),
            "{}",
            w.line(0)
        );
        // A new publisher numbers from 0 again: one id jump, and its frame 1 is answered.
        for id in 0..5 {
            w.receive(id);
        }
        w.answer(1);
        assert_eq!((w.frames, w.id_jumps, w.answered), (15, 1, 4));
        assert!(
            w.line(0).contains("11 frames without a chunk"),
            "{}",
            w.line(0)
        );
        assert!(w.line(0).contains("ids 0..=4, 1 id jumps"), "{}", w.line(0));
    }
}
