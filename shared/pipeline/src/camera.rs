//! The camera stage: publishes multi-view frames with `K`, `T_cw`, capture time and proprio at a fixed
//! rate with consecutive ids, and executes the policy's chunks: a step whose due time has passed when
//! its chunk arrives is stale and skipped (Diffusion Policy's latency rule); the rest are counted as
//! executed. Source: a synthetic moving pattern (the simulator and MCAP replay sources are issue #5 and
//! are refused with a clear error until then).

use crate::config::PipelineArgs;
use crate::stage::Latency;
use anyhow::{Result, bail, ensure};
use r3dp_schemas::{ActionChunkHeader, FrameHeader, PixelFormat, Stream, clock};
use r3dp_transport::{PortOptions, ReadMode, Transport, pattern, shutdown};
use std::time::{Duration, Instant};

/// Where frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Source {
    /// A deterministic moving pattern with a fixed two-camera rig.
    Synthetic,
    /// The built-in simulator (issue #5).
    Sim,
    /// An MCAP recording (issue #5).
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

/// Runs the camera until `frames` are sent (then lingers to execute the last chunks) or SIGTERM.
pub fn run(a: CameraArgs) -> Result<()> {
    let c = &a.common;
    c.validate()?;
    if a.source != Source::Synthetic {
        bail!(
            "camera source {:?} is not implemented yet (the simulator and MCAP replay are issue #5); use --source synthetic",
            a.source
        );
    }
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
        if let Some(wait) =
            (start + period.mul_f64(id as f64)).checked_duration_since(Instant::now())
        {
            std::thread::sleep(wait);
        }
        let mut loan = frames.loan(bytes)?;
        let mut h = pattern::frame_header(id, c.views, c.height, c.width, c.proprio_dim);
        h.t_capture_ns = clock::monotonic_ns();
        fill_frame(&h, id, loan.payload_mut());
        *loan.header_mut() = h;
        loan.send()?;
        id += 1;
        lat.produced += 1;
        while let Some(s) = actions.try_next()? {
            exec.execute(s.header(), &mut lat);
        }
    }
    // Execute the chunks still in flight for a moment, so the last frames' actions are counted.
    let until = Instant::now() + Duration::from_secs(2);
    while !shutdown::requested() && Instant::now() < until && exec.chunks < id {
        if let Some(s) = actions.wait_next(Duration::from_millis(50))? {
            exec.execute(s.header(), &mut lat);
        }
    }
    lat.finish(c)?;
    println!(
        "sent {id} frames; {} chunks, {} steps executed, {} stale steps skipped",
        exec.chunks, exec.executed, exec.stale
    );
    Ok(())
}
