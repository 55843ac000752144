//! The camera stage: publishes multi-view frames with `K`, `T_cw`, capture time and proprio at a fixed
//! rate with consecutive ids, and executes the policy's chunks: a step whose due time has passed when
//! its chunk arrives is stale and skipped (Diffusion Policy's latency rule). With receding execution
//! it publishes a frame every control period; with chunk execution (the simulator only) one frame per
//! chunk, whose first `n_action_steps` steps are then executed one per period. Sources, one module each:
//! [`sim`] (the built-in simulator in closed loop; on simulated time in the deterministic modes),
//! [`replay`] (MCAP recordings) and [`synthetic`] (a moving pattern for tests). With an
//! [`external`] source another process publishes the frames and the camera node only watches.

pub mod executor;
pub mod external;
pub mod replay;
pub mod sim;
pub mod synthetic;

use crate::monitor::Monitor;
use crate::{ServiceArgs, wire};
use anyhow::{Result, ensure};
use executor::{Arrival, Executor};
use r3dp_schemas::{ActionChunkHeader, FrameHeader, PixelFormat, Stage, Stream, clock};
use r3dp_settings::{Execution, Mode, Pipeline, Source};
use r3dp_transport::{PortOptions, ReadMode, Subscriber, Transport, pattern, shutdown};
use sim::{Due, SimSource};
use std::hash::Hasher;
use std::time::{Duration, Instant};

/// Camera options beside the config.
#[derive(Debug, Clone, clap::Args)]
pub struct CameraArgs {
    #[command(flatten)]
    pub service: ServiceArgs,
    /// Frames to publish; 0 = until SIGTERM (or the end of a replay).
    #[arg(long, default_value_t = 0)]
    pub frames: u64,
    /// Simulator: stop once this many episodes have finished (0 = no limit); the closed-loop
    /// evaluation through the services (`r3dp eval policy --live`).
    #[arg(long, default_value_t = 0)]
    pub episodes: u64,
    /// Frame readers (slow-encoder, fast-encoder, fuser, a recorder) to wait for before the first
    /// frame. Default: the mode's services (3; 2 in inline mode). The supervisor counts them from the
    /// config's `inputs`.
    #[arg(long)]
    pub wait_subscribers: Option<usize>,
}

/// The action chunks coming back, executed as they arrive.
struct Chunks {
    actions: Subscriber<ActionChunkHeader>,
    exec: Executor,
    /// Newest chunk's observation frame.
    newest: Option<u64>,
    simulated: bool,
}

impl Chunks {
    /// Executes one chunk if there is one (waiting up to `wait`), `id` frames having been sent;
    /// whether there was one.
    fn take(
        &mut self,
        wait: Option<Duration>,
        id: u64,
        source: &mut FrameSource,
        lat: &mut Monitor,
    ) -> Result<bool> {
        let got = match wait {
            Some(w) => self.actions.wait_next(w)?,
            None => self.actions.try_next()?,
        };
        let Some(c) = got else { return Ok(false) };
        let now = clock::monotonic_ns();
        lat.record_ns("action_latency", now.saturating_sub(c.header().t_obs_ns));
        let at = if self.simulated {
            Arrival::Frame(id.saturating_sub(1))
        } else {
            Arrival::WallNs(now)
        };
        self.exec.execute(c.header(), id, at);
        source.offer(c.header(), c.payload(), lat);
        self.newest = self.newest.max(Some(c.header().obs_frame_id));
        Ok(true)
    }
}

/// A frame source behind one interface.
enum FrameSource {
    Synthetic,
    Sim(Box<SimSource>),
    Replay(replay::ReplaySource),
}

impl FrameSource {
    fn open(p: &Pipeline) -> Result<Self> {
        Ok(match p.camera.source {
            Source::Synthetic => Self::Synthetic,
            Source::Sim => Self::Sim(Box::new(SimSource::open(p)?)),
            Source::Replay => Self::Replay(replay::ReplaySource::open(p)?),
            Source::External => {
                anyhow::bail!("the external source's frames come from another process")
            }
        })
    }

    /// Writes frame `id` into `payload` and returns its header, or `None` when a replay is over.
    fn next(
        &mut self,
        p: &Pipeline,
        id: u64,
        due: Instant,
        simulated: bool,
        payload: &mut [u8],
    ) -> Result<Option<FrameHeader>> {
        match self {
            Self::Synthetic => {
                sleep_until(due);
                Ok(Some(synthetic::frame(p, id, payload)))
            }
            Self::Sim(sim) => {
                sleep_until(due);
                let now = clock::monotonic_ns();
                let at = if simulated {
                    Due::Frame(id)
                } else {
                    Due::WallNs(now)
                };
                Ok(Some(sim.frame(id, at, now, payload)?))
            }
            Self::Replay(r) => r.next(p, id, payload),
        }
    }

    /// Offers a received chunk to the source (the simulator executes it).
    fn offer(&mut self, h: &ActionChunkHeader, payload: &[u8], lat: &mut Monitor) {
        if let Self::Sim(sim) = self
            && let Err(why) = sim.offer(h, payload)
        {
            lat.rejected += 1;
            tracing::error!(frame = h.obs_frame_id, "action chunk rejected: {why}");
        }
    }

    /// Chunk execution: the simulator's current state as frame `id`.
    fn observe(&mut self, id: u64, payload: &mut [u8]) -> Result<FrameHeader> {
        match self {
            Self::Sim(sim) => Ok(sim.observe(id, clock::monotonic_ns(), payload)),
            _ => anyhow::bail!("chunk execution needs the simulator camera"),
        }
    }

    /// Chunk execution: one control period; whether the episode ended.
    fn period(&mut self, due: Due) -> Result<bool> {
        match self {
            Self::Sim(sim) => sim.period(due),
            _ => anyhow::bail!("chunk execution needs the simulator camera"),
        }
    }

    fn report(&self) -> String {
        match self {
            Self::Sim(s) => s.report(),
            Self::Replay(r) => r.report(),
            Self::Synthetic => String::new(),
        }
    }
}

pub(crate) fn sleep_until(t: Instant) {
    if let Some(wait) = t.checked_duration_since(Instant::now()) {
        std::thread::sleep(wait);
    }
}

/// The frame readers a mode runs: slow-encoder (not in inline mode), fast-encoder, fuser.
fn default_readers(mode: Mode) -> usize {
    if mode == Mode::Inline { 2 } else { 3 }
}

/// Runs the camera until `frames` are sent (then lingers to execute the last chunks) or SIGTERM.
pub fn run(a: CameraArgs) -> Result<()> {
    let s = a.service.load(Stage::Camera)?;
    if s.settings.camera.source == Source::External {
        return external::run(&a, s);
    }
    let p = &s.settings;
    // This run's outcomes only (the supervisor reports the file if it exists).
    let episodes_file = s.out.join(r3dp_telemetry::episodes::FILE);
    let _ = std::fs::remove_file(&episodes_file);
    let mut source = FrameSource::open(p)?;
    // The deterministic modes run a simulator on simulated time: the world waits for each chunk.
    let simulated = p.mode.is_deterministic() && matches!(source, FrameSource::Sim(_));
    let tp = Transport::new(&p.ns()?, "camera")?;
    let mut probe = pattern::frame_header(0, p.views, p.height, p.width, p.proprio_dim);
    probe.pixel_format = PixelFormat::Rgb8Planar as u32;
    let bytes = r3dp_schemas::WireHeader::payload_bytes(&probe)?;
    let mut frames = tp.publisher::<FrameHeader>(
        Stream::Frames,
        PortOptions::new(bytes).delivery(p.delivery(Stream::Frames)),
    )?;
    let mut actions = tp.subscriber::<ActionChunkHeader>(
        Stream::Actions,
        ReadMode::Queue,
        PortOptions::default().delivery(p.delivery(Stream::Actions)),
    )?;
    actions.set_wait_strategy(s.wait);
    let readers = a.wait_subscribers.unwrap_or(default_readers(p.mode));
    ensure!(
        frames.wait_for_subscribers(readers, Duration::from_secs(120))?,
        "only {} of {readers} subscribers appeared within 120 s",
        frames.subscriber_count(),
    );
    println!("ready");
    let mut lat = Monitor::new(&s);
    // Frames as they were seen (pixels + proprio, no times): equal digests, equal episodes.
    let mut digest = std::collections::hash_map::DefaultHasher::new();
    let period = p.period();
    let start = Instant::now();
    // Ids continue past every earlier start of this camera (`r3dp_schemas::first_frame_id`), so a
    // restart never looks like old frames downstream; `id - first` counts this start's frames.
    let first = r3dp_schemas::first_frame_id(s.generation);
    let mut id = first;
    // Chunk execution steps the simulator; other sources publish their frames as they come.
    let chunked = p.execution == Execution::Chunk && matches!(source, FrameSource::Sim(_));
    let mut chunks = Chunks {
        actions,
        exec: Executor::new(first, chunked.then_some(p.n_action_steps)),
        newest: None,
        simulated,
    };
    // Control periods stepped so far (chunk execution paces them, not the frames).
    let mut periods = 0u64;
    ensure!(
        a.episodes == 0 || matches!(source, FrameSource::Sim(_)),
        "--episodes counts simulator episodes; the {} camera has none",
        p.camera.source.as_str()
    );
    let finished = |source: &FrameSource| match source {
        FrameSource::Sim(sim) => a.episodes > 0 && sim.finished() >= a.episodes,
        _ => false,
    };
    while !shutdown::requested() && (a.frames == 0 || id - first < a.frames) && !finished(&source) {
        lat.tick();
        if simulated && id > first {
            // Simulated time: the transition to frame `id` waits for the chunk of frame `id − 1`.
            let mut since = Instant::now();
            while !shutdown::requested() && chunks.newest.is_none_or(|n| n + 1 < id) {
                chunks.take(Some(Duration::from_millis(50)), id, &mut source, &mut lat)?;
                lat.tick();
                if since.elapsed() > Duration::from_secs(10) {
                    tracing::warn!(frame = id - 1, "still waiting for the frame's action chunk");
                    since = Instant::now();
                }
            }
            if shutdown::requested() {
                break;
            }
        }
        if chunked && id > first {
            // The chunk of frame `id − 1`: its first n steps, one per control period, until the
            // episode ends (the next episode's first frame is observed at once).
            for k in 0..p.n_action_steps {
                periods += 1;
                let at = if simulated {
                    Due::Step(k)
                } else {
                    sleep_until(start + period.mul_f64(periods as f64));
                    while chunks.take(None, id, &mut source, &mut lat)? {}
                    // The boundary ends the period that step k drives: step k is due one
                    // period back (`t_obs + k·dt`).
                    let dt = period.as_nanos() as u64;
                    Due::WallNs(clock::monotonic_ns().saturating_sub(dt))
                };
                if source.period(at)? {
                    break;
                }
                lat.tick();
            }
            if shutdown::requested() || finished(&source) {
                break;
            }
        }
        let mut loan = frames.loan(bytes)?;
        let h = if chunked {
            source.observe(id, loan.payload_mut())?
        } else {
            let due = start + period.mul_f64((id - first) as f64);
            let Some(h) = source.next(p, id, due, simulated, loan.payload_mut())? else {
                break;
            };
            h
        };
        digest.write(&loan.payload_mut()[..h.proprio_offset() + 4 * h.proprio_len as usize]);
        *loan.header_mut() = h;
        wire::sent(loan.send())?;
        id += 1;
        lat.produced += 1;
        while chunks.take(None, id, &mut source, &mut lat)? {}
    }
    // Execute the chunks still in flight for a moment, so the last frames' actions are counted.
    let until = Instant::now() + Duration::from_secs(2);
    while !shutdown::requested() && Instant::now() < until && chunks.exec.answered < id - first {
        chunks.take(Some(Duration::from_millis(50)), id, &mut source, &mut lat)?;
    }
    let exec = &chunks.exec;
    lat.finish()?;
    if let FrameSource::Sim(sim) = &source {
        let e = sim.episodes();
        let json = serde_json::to_vec_pretty(&e)?;
        r3dp_telemetry::write_atomic(&episodes_file, &json)?;
        println!("episodes — {}", e.line());
    }
    println!(
        "sent {} frames (digest {:016x}); {} chunks, {} frames without a chunk, {} steps executed, {} stale steps skipped{}",
        id - first,
        digest.finish(),
        exec.chunks,
        (id - first).saturating_sub(exec.answered),
        exec.executed,
        exec.stale,
        source.report()
    );
    Ok(())
}
