//! The camera stage: publishes multi-view frames with `K`, `T_cw`, capture time and proprio at a fixed
//! rate with consecutive ids, and executes the policy's chunks: a step whose due time has passed when
//! its chunk arrives is stale and skipped (Diffusion Policy's latency rule); the rest are counted as
//! executed. Sources: the built-in simulator in closed loop (each period it applies the chunk step due
//! now, steps the physics, renders both views), an MCAP recording (bit-exact pixels, calibration and
//! proprio; frame ids renumbered consecutively across files, capture time stamped live), or a
//! synthetic moving pattern for tests.

use crate::config::PipelineArgs;
use crate::stage::Latency;
use anyhow::{Context, Result, bail, ensure};
use r3dp_schemas::{ActionChunkHeader, FrameHeader, PixelFormat, Stream, clock};
use r3dp_transport::{PortOptions, ReadMode, Transport, pattern, shutdown};
use std::time::{Duration, Instant};

/// Where frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Source {
    /// A deterministic moving pattern with a fixed two-camera rig.
    Synthetic,
    /// The built-in simulator, closed loop.
    Sim,
    /// MCAP recordings (`--replay FILE|DIR`).
    Replay,
}

/// Camera settings.
#[derive(Debug, Clone, clap::Args)]
pub struct CameraArgs {
    #[command(flatten)]
    pub common: PipelineArgs,
    /// Frame source.
    #[arg(long, value_enum, default_value = "synthetic")]
    pub source: Source,
    /// Frames to publish; 0 = until SIGTERM.
    #[arg(long, default_value_t = 0)]
    pub frames: u64,
    /// Subscribers (slow-encoder, fast-encoder, fuser, …) to wait for before the first frame.
    #[arg(long, default_value_t = 3)]
    pub wait_subscribers: usize,
    /// Simulator task (`--source sim`).
    #[arg(long, default_value = "pick-place")]
    pub task: String,
    /// Seed of the first simulated episode; each reset takes the next.
    #[arg(long, default_value_t = 0)]
    pub sim_seed: u64,
    /// Recording(s) to replay: an MCAP file or a folder of them (`--source replay`).
    #[arg(long)]
    pub replay: Option<std::path::PathBuf>,
    /// Replay speed: 1 = the recorded rate, 2 = twice as fast, 0 = as fast as the pipeline takes them.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
}

/// Writes the synthetic frame `id`: planar RGB with a pattern that moves with the frame id.
fn fill_frame(h: &FrameHeader, id: u64, payload: &mut [u8]) {
    let (hh, ww) = (h.height as usize, h.width as usize);
    let px = h.pixel_bytes();
    for (i, b) in payload[..px].iter_mut().enumerate() {
        let view = i / (3 * hh * ww);
        let c = (i / (hh * ww)) % 3;
        let (y, x) = ((i % (hh * ww)) / ww, i % ww);
        *b = ((x * 3 + y * 5 + id as usize * 7 + c * 50 + view * 30) % 256) as u8;
    }
    payload[px..h.proprio_offset()].fill(0);
    let off = h.proprio_offset();
    for j in 0..h.proprio_len as usize {
        let v = (0.1 * id as f32 + j as f32).sin();
        payload[off + 4 * j..off + 4 * j + 4].copy_from_slice(&v.to_le_bytes());
    }
}

/// Executes action chunks: steps already due when the chunk arrives are stale and skipped.
#[derive(Default)]
struct Executor {
    executed: u64,
    stale: u64,
    chunks: u64,
}

impl Executor {
    fn execute(&mut self, h: &ActionChunkHeader, lat: &mut Latency) {
        let now = clock::monotonic_ns();
        lat.hist
            .record_ns("camera.action_latency", now.saturating_sub(h.t_obs_ns));
        let late = (0..h.horizon).filter(|&k| h.step_time_ns(k) <= now).count() as u64;
        self.stale += late;
        self.executed += u64::from(h.horizon) - late;
        self.chunks += 1;
    }
}

/// A frame source behind one interface: the time a frame is due and its header and payload.
enum FrameSource {
    Synthetic,
    Sim(Box<SimSource>),
    Replay(ReplaySource),
}

/// The simulator in closed loop: applies the newest chunk's due step each period.
struct SimSource {
    env: r3dp_sim::Env,
    /// Newest chunk: its header and `horizon × action_dim` values.
    chunk: Option<(ActionChunkHeader, Vec<f32>)>,
    episodes: u64,
    solved: u64,
    held: u64,
    first_frame: bool,
}

/// Frames of one or more recordings, in file order.
struct ReplaySource {
    files: Vec<std::path::PathBuf>,
    file: usize,
    frames: std::vec::IntoIter<(u64, FrameHeader, Vec<u8>)>,
    /// Log time of the previous frame of the current file, for pacing.
    prev_log: Option<u64>,
    due: Option<Instant>,
    speed: f64,
}

impl FrameSource {
    fn open(a: &CameraArgs) -> Result<Self> {
        let c = &a.common;
        Ok(match a.source {
            Source::Synthetic => Self::Synthetic,
            Source::Sim => {
                let task = r3dp_sim::Task::parse(&a.task)?;
                let config = r3dp_sim::EnvConfig {
                    width: c.width,
                    height: c.height,
                    control_dt: (1.0 / c.rate_hz) as f32,
                    shadows: true,
                };
                let env = r3dp_sim::Env::new(task, a.sim_seed, config)?;
                let views = env.cameras.len() as u32;
                ensure!(
                    c.views == views
                        && c.proprio_dim as usize == r3dp_sim::PROPRIO_DIM
                        && c.action_dim as usize == r3dp_sim::ACTION_DIM,
                    "the simulator has {views} views, {} proprio and {} action values; the pipeline \
                     is configured for --views {} --proprio-dim {} --action-dim {}",
                    r3dp_sim::PROPRIO_DIM,
                    r3dp_sim::ACTION_DIM,
                    c.views,
                    c.proprio_dim,
                    c.action_dim
                );
                Self::Sim(Box::new(SimSource {
                    env,
                    chunk: None,
                    episodes: 0,
                    solved: 0,
                    held: 0,
                    first_frame: true,
                }))
            }
            Source::Replay => {
                let Some(path) = &a.replay else {
                    bail!("--source replay needs --replay FILE|DIR");
                };
                ensure!(
                    a.speed >= 0.0 && a.speed.is_finite(),
                    "--speed must be ≥ 0, got {}",
                    a.speed
                );
                let files = if path.is_dir() {
                    let mut v: Vec<_> = std::fs::read_dir(path)
                        .with_context(|| format!("reading {}", path.display()))?
                        .filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                        .collect();
                    v.sort();
                    ensure!(!v.is_empty(), "{}: no .mcap files", path.display());
                    v
                } else {
                    vec![path.clone()]
                };
                let mut r = ReplaySource {
                    files,
                    file: 0,
                    frames: Vec::new().into_iter(),
                    prev_log: None,
                    due: None,
                    speed: a.speed,
                };
                r.load(0, c)?;
                Self::Replay(r)
            }
        })
    }

    /// Writes the frame `id` into `payload` and returns its header, or `None` when a replay is over.
    fn next(
        &mut self,
        c: &PipelineArgs,
        id: u64,
        start: Instant,
        period: Duration,
        payload: &mut [u8],
    ) -> Result<Option<FrameHeader>> {
        match self {
            Self::Synthetic => {
                sleep_until(start + period.mul_f64(id as f64));
                let mut h = pattern::frame_header(id, c.views, c.height, c.width, c.proprio_dim);
                h.t_capture_ns = clock::monotonic_ns();
                fill_frame(&h, id, payload);
                Ok(Some(h))
            }
            Self::Sim(sim) => {
                sleep_until(start + period.mul_f64(id as f64));
                sim.advance()?;
                let h = sim.env.frame_header(id, clock::monotonic_ns());
                let views = sim.env.render();
                sim.env.write_payload(&h, &views, payload);
                Ok(Some(h))
            }
            Self::Replay(r) => r.next(c, id, payload),
        }
    }

    /// Offers a received chunk to the source (the simulator executes it).
    fn offer(&mut self, h: &ActionChunkHeader, payload: &[u8], lat: &mut Latency) {
        if let Self::Sim(sim) = self {
            if h.action_dim as usize != r3dp_sim::ACTION_DIM
                || payload.len() < h.horizon as usize * h.action_dim as usize * 4
            {
                lat.rejected += 1;
                tracing::error!(
                    frame = h.obs_frame_id,
                    "action chunk with action_dim {} rejected: the simulator takes {}",
                    h.action_dim,
                    r3dp_sim::ACTION_DIM
                );
                return;
            }
            if sim
                .chunk
                .as_ref()
                .is_none_or(|(old, _)| old.obs_frame_id < h.obs_frame_id)
            {
                let n = h.horizon as usize * h.action_dim as usize;
                let values = payload[..4 * n]
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                sim.chunk = Some((*h, values));
            }
        }
    }

    fn report(&self) -> String {
        match self {
            Self::Sim(s) => format!(
                "; simulator {}: {} episodes ended ({} solved), {} periods held pose without a due step",
                s.env.task, s.episodes, s.solved, s.held
            ),
            Self::Replay(r) => format!("; replayed {} file(s)", r.file + 1),
            Self::Synthetic => String::new(),
        }
    }
}

fn sleep_until(t: Instant) {
    if let Some(wait) = t.checked_duration_since(Instant::now()) {
        std::thread::sleep(wait);
    }
}

impl SimSource {
    /// One control period: the newest chunk's step that is due now, or hold the current pose.
    fn advance(&mut self) -> Result<()> {
        if std::mem::take(&mut self.first_frame) {
            return Ok(());
        }
        let now = clock::monotonic_ns();
        let due = self.chunk.as_ref().and_then(|(h, v)| {
            let half = h.dt_ns / 2;
            (0..h.horizon)
                .find(|&k| h.step_time_ns(k) + half >= now)
                .map(|k| {
                    let d = h.action_dim as usize;
                    v[k as usize * d..(k as usize + 1) * d].to_vec()
                })
        });
        let action = match due {
            Some(a) => a,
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
        if self.env.success() || self.env.timed_out() {
            self.episodes += 1;
            self.solved += u64::from(self.env.success());
            tracing::info!(
                task = %self.env.task,
                seed = self.env.seed,
                success = self.env.success(),
                steps = self.env.steps,
                "episode ended; resetting"
            );
            let next = self.env.seed + 1;
            self.env.reset(next);
            self.chunk = None;
        }
        Ok(())
    }
}

impl ReplaySource {
    fn load(&mut self, file: usize, c: &PipelineArgs) -> Result<()> {
        let path = &self.files[file];
        let rec = r3dp_recording::Recording::read(path)?;
        let mut frames = Vec::new();
        for (i, m) in rec.on("/frames").enumerate() {
            let (h, payload) = r3dp_sim::episode::decode_frame(path, i, &m.data)?;
            ensure!(
                h.num_views == c.views
                    && h.height == c.height
                    && h.width == c.width
                    && h.proprio_len == c.proprio_dim,
                "{}: frame {i} has {} views of {}×{} and {} proprio values; the pipeline is configured \
                 for --views {} --height {} --width {} --proprio-dim {}",
                path.display(),
                h.num_views,
                h.width,
                h.height,
                h.proprio_len,
                c.views,
                c.height,
                c.width,
                c.proprio_dim
            );
            frames.push((m.log_time, h, payload));
        }
        ensure!(
            !frames.is_empty(),
            "{}: no /frames messages",
            path.display()
        );
        tracing::info!(file = %path.display(), frames = frames.len(), "replaying");
        self.file = file;
        self.frames = frames.into_iter();
        self.prev_log = None;
        Ok(())
    }

    fn next(
        &mut self,
        c: &PipelineArgs,
        id: u64,
        payload: &mut [u8],
    ) -> Result<Option<FrameHeader>> {
        let (log, mut h, data) = loop {
            match self.frames.next() {
                Some(f) => break f,
                None if self.file + 1 < self.files.len() => self.load(self.file + 1, c)?,
                None => return Ok(None),
            }
        };
        if self.speed > 0.0 {
            let period = Duration::from_secs_f64(1.0 / c.rate_hz);
            let gap = self
                .prev_log
                .map_or(period, |p| Duration::from_nanos(log.saturating_sub(p)));
            let due = self
                .due
                .map_or_else(Instant::now, |d| d + gap.div_f64(self.speed));
            sleep_until(due);
            self.due = Some(due);
        }
        self.prev_log = Some(log);
        ensure!(
            data.len() == payload.len(),
            "recorded frame payload has {} bytes, the pipeline's frames have {}",
            data.len(),
            payload.len()
        );
        payload.copy_from_slice(&data);
        h.frame_id = id;
        h.t_capture_ns = clock::monotonic_ns();
        Ok(Some(h))
    }
}

/// Runs the camera until `frames` are sent (then lingers to execute the last chunks) or SIGTERM.
pub fn run(a: CameraArgs) -> Result<()> {
    let c = &a.common;
    c.validate()?;
    let mut source = FrameSource::open(&a)?;
    let tp = Transport::new(&c.ns()?, "camera")?;
    let mut probe = pattern::frame_header(0, c.views, c.height, c.width, c.proprio_dim);
    probe.pixel_format = PixelFormat::Rgb8Planar as u32;
    let bytes = r3dp_schemas::WireHeader::payload_bytes(&probe)?;
    let mut frames = tp.publisher::<FrameHeader>(
        Stream::Frames,
        PortOptions::new(bytes).delivery(c.delivery(Stream::Frames)),
    )?;
    let mut actions = tp.subscriber::<ActionChunkHeader>(
        Stream::Actions,
        ReadMode::Queue,
        PortOptions::default().delivery(c.delivery(Stream::Actions)),
    )?;
    ensure!(
        frames.wait_for_subscribers(a.wait_subscribers, Duration::from_secs(120))?,
        "only {} of {} subscribers appeared within 120 s",
        frames.subscriber_count(),
        a.wait_subscribers
    );
    println!("ready");
    let mut lat = Latency::new("camera", c);
    let mut exec = Executor::default();
    let period = Duration::from_secs_f64(1.0 / c.rate_hz);
    let start = Instant::now();
    let mut id = 0u64;
    while !shutdown::requested() && (a.frames == 0 || id < a.frames) {
        lat.tick();
        let mut loan = frames.loan(bytes)?;
        let Some(h) = source.next(c, id, start, period, loan.payload_mut())? else {
            break;
        };
        *loan.header_mut() = h;
        crate::stage::sent(loan.send())?;
        id += 1;
        lat.produced += 1;
        while let Some(s) = actions.try_next()? {
            exec.execute(s.header(), &mut lat);
            source.offer(s.header(), s.payload(), &mut lat);
        }
    }
    // Execute the chunks still in flight for a moment, so the last frames' actions are counted.
    let until = Instant::now() + Duration::from_secs(2);
    while !shutdown::requested() && Instant::now() < until && exec.chunks < id {
        if let Some(s) = actions.wait_next(Duration::from_millis(50))? {
            exec.execute(s.header(), &mut lat);
            source.offer(s.header(), s.payload(), &mut lat);
        }
    }
    lat.finish(c)?;
    println!(
        "sent {id} frames; {} chunks, {} steps executed, {} stale steps skipped{}",
        exec.chunks,
        exec.executed,
        exec.stale,
        source.report()
    );
    Ok(())
}
