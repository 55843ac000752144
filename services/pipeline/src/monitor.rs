//! The stage monitor: per-stage HDR latency histograms (written to `<out>/<stage>.json` at the end),
//! counters, and the health heartbeat `<out>/health/<stage>.json`, rewritten atomically at least every
//! 500 ms *from the stage's own loop* — so a stage stuck in a computation stops heartbeating, which
//! the supervisor reads as hung.

use crate::Service;
use anyhow::{Context, Result};
use r3dp_schemas::{Stage, WireHeader, clock};
use r3dp_telemetry::{Heartbeat, Histograms, Memory};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// How often the loop rewrites its heartbeat.
const BEAT: Duration = Duration::from_millis(500);

/// When the "warm" memory sample is taken: by then every buffer a stage grows on its first frames
/// (candle's scratch tensors, histogram buckets, the loaned chunks touched) has been grown.
const WARMUP: Duration = Duration::from_secs(60);

/// One stage's bookkeeping.
pub struct Monitor {
    stage: Stage,
    pub hist: Histograms,
    /// Outputs produced.
    pub produced: u64,
    /// Inputs rejected as malformed or not fitting the models.
    pub rejected: u64,
    /// Outputs finished later than one frame period after capture (the next frame's capture).
    pub deadline_misses: u64,
    /// Inputs lost before this stage read them (queue overflow), from the subscriber's sequence gaps.
    pub dropped: u64,
    period_ns: u64,
    crash_after: Option<u64>,
    hang_after: Option<u64>,
    out: PathBuf,
    last_beat: Instant,
    started: Instant,
    shm_prefix: String,
    /// Memory once the stage is ready (models built, ports open) and once warmed up.
    mem_start: Option<Memory>,
    mem_warm: Option<Memory>,
}

impl Monitor {
    /// Bookkeeping of the service `s`; writes the first heartbeat.
    pub fn new(s: &Service) -> Self {
        let p = &s.settings;
        let mut m = Self {
            stage: s.stage,
            hist: Histograms::new(),
            produced: 0,
            rejected: 0,
            deadline_misses: 0,
            dropped: 0,
            period_ns: p.frame_period().as_nanos() as u64,
            crash_after: s.fault_crash_after,
            hang_after: s.fault_hang_after,
            out: s.out.clone(),
            last_beat: Instant::now(),
            started: Instant::now(),
            shm_prefix: p
                .ns()
                .map(|ns| r3dp_transport::Transport::shm_prefix(&ns))
                .unwrap_or_default(),
            mem_start: None,
            mem_warm: None,
        };
        m.mem_start = Memory::sample(&m.shm_prefix);
        m.beat();
        m
    }

    /// The metric `<stage>.<what>`.
    fn metric(&self, what: &str) -> String {
        format!("{}.{what}", self.stage.metric_name())
    }

    fn beat(&mut self) {
        // ~0.1 ms for status + smaps, twice a second: negligible beside a frame.
        let now = Memory::sample(&self.shm_prefix);
        if self.mem_warm.is_none() && self.started.elapsed() >= WARMUP {
            self.mem_warm = now;
        }
        let hb = Heartbeat {
            stage: self.stage.metric_name().to_owned(),
            pid: std::process::id(),
            t_ns: clock::monotonic_ns(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            produced: self.produced,
            rejected: self.rejected,
            deadline_misses: self.deadline_misses,
            dropped: self.dropped,
            memory: now,
            memory_start: self.mem_start,
            memory_warm: self.mem_warm,
        };
        let path = self
            .out
            .join("health")
            .join(format!("{}.json", self.stage.metric_name()));
        if let Err(e) = hb.write(&path) {
            tracing::warn!(error = %e, "heartbeat not written");
        }
        self.last_beat = Instant::now();
    }

    /// Call once per loop iteration: heartbeats when 500 ms have passed (and applies injected faults).
    pub fn tick(&mut self) {
        if self.crash_after.is_some_and(|n| self.produced >= n) {
            tracing::error!(produced = self.produced, "fault injection: crashing");
            std::process::exit(3);
        }
        if self.hang_after.is_some_and(|n| self.produced >= n) {
            tracing::error!(produced = self.produced, "fault injection: hanging");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        if self.last_beat.elapsed() >= BEAT {
            self.beat();
        }
    }

    /// Records queue wait (send → receive) for a received header.
    pub fn received<H: WireHeader>(&mut self, h: &H) {
        let wait = clock::monotonic_ns().saturating_sub(h.meta().t_send_ns);
        self.hist.record_ns(&self.metric("queue_wait"), wait);
    }

    /// Records compute time since `t0_ns` and end-to-end since `capture_ns`, counts a deadline miss
    /// when end-to-end exceeds the frame period; returns now.
    pub fn done(&mut self, t0_ns: u64, capture_ns: u64) -> u64 {
        let now = clock::monotonic_ns();
        let e2e = now.saturating_sub(capture_ns);
        self.hist
            .record_ns(&self.metric("compute"), now.saturating_sub(t0_ns));
        self.hist.record_ns(&self.metric("end_to_end"), e2e);
        self.produced += 1;
        if e2e > self.period_ns {
            self.deadline_misses += 1;
        }
        now
    }

    /// Records a latency `ns` under `<stage>.<what>`.
    pub fn record_ns(&mut self, what: &str, ns: u64) {
        self.hist.record_ns(&self.metric(what), ns);
    }

    /// Records a count `n` (frames, steps) under `<stage>.<what>`.
    pub fn record_count(&mut self, what: &str, n: u64) {
        self.hist.record_count(&self.metric(what), n);
    }

    /// Takes a received frame if it fits the loaded models (recording its queue wait); otherwise
    /// counts and logs the rejection, and the loop skips it.
    pub fn accept(&mut self, p: &r3dp_settings::Pipeline, h: &r3dp_schemas::FrameHeader) -> bool {
        match crate::frame::check(p, h) {
            Ok(()) => {
                self.received(h);
                true
            }
            Err(e) => {
                self.reject(&e);
                false
            }
        }
    }

    /// Counts a rejected input and logs why.
    pub fn reject(&mut self, e: &anyhow::Error) {
        self.rejected += 1;
        tracing::error!(error = %e, rejected = self.rejected, "rejected frame");
    }

    /// Writes the histograms and a last heartbeat; prints the counters.
    pub fn finish(&mut self) -> Result<()> {
        self.beat();
        println!(
            "{}: produced {}, rejected {}, deadline misses {}, dropped {}",
            self.stage.metric_name(),
            self.produced,
            self.rejected,
            self.deadline_misses,
            self.dropped
        );
        let p = self.out.join(format!("{}.json", self.stage.metric_name()));
        r3dp_telemetry::write_atomic(&p, self.hist.to_json().as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
        Ok(())
    }
}
