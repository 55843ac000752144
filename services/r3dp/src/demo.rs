//! The embedded default of `r3dp up` until the pipeline exists: a synthetic camera process and an
//! in-process consumer, exchanging real frames through the transport.

use anyhow::{Context, Result, bail, ensure};
use r3dp_schemas::{FrameHeader, Namespace, Stream, WireHeader, clock};
use r3dp_telemetry::{Histograms, render_table, to_csv, write_atomic};
use r3dp_transport::{PortOptions, ReadMode, Transport, pattern, shutdown};
use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct DemoArgs {
    /// Frames the camera sends.
    #[arg(long, default_value_t = 300)]
    frames: u64,
    /// Camera rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    rate_hz: f64,
    /// Views per frame.
    #[arg(long, default_value_t = 2)]
    views: u32,
    /// Image height (the paper's 168).
    #[arg(long, default_value_t = 168)]
    height: u32,
    /// Image width (the paper's 308).
    #[arg(long, default_value_t = 308)]
    width: u32,
    /// Run folder parent: the run writes `<out>/<namespace>/{histograms.json,latency.csv}`.
    #[arg(long, default_value = "runs")]
    out: PathBuf,
}

#[derive(clap::Args)]
pub struct CameraArgs {
    #[arg(long)]
    ns: String,
    #[arg(long)]
    frames: u64,
    #[arg(long)]
    rate_hz: f64,
    #[arg(long)]
    views: u32,
    #[arg(long)]
    height: u32,
    #[arg(long)]
    width: u32,
}

/// Stops the camera child on every exit path.
struct Camera(Child);

impl Drop for Camera {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            r3dp_transport::shutdown::terminate(&mut self.0, Duration::from_secs(2));
        }
    }
}

pub fn run(a: DemoArgs) -> Result<()> {
    ensure!(
        a.rate_hz > 0.0 && a.rate_hz.is_finite(),
        "--rate-hz must be a positive number, got {}",
        a.rate_hz
    );
    ensure!(a.frames > 0, "--frames must be at least 1");
    let probe = pattern::frame_header(0, a.views, a.height, a.width, 0);
    probe.validate().context("frame geometry")?;
    let ns = Namespace::unique("demo");
    let tp = Transport::new(&ns, "demo-consumer")?;
    let mut sub =
        tp.subscriber::<FrameHeader>(Stream::Frames, ReadMode::Queue, PortOptions::default())?;
    let exe = std::env::current_exe().context("locating the r3dp binary")?;
    let camera = Camera(
        Command::new(exe)
            .arg("demo-camera")
            .args(["--ns", ns.as_str(), "--frames", &a.frames.to_string()])
            .args([
                "--rate-hz",
                &a.rate_hz.to_string(),
                "--views",
                &a.views.to_string(),
            ])
            .args([
                "--height",
                &a.height.to_string(),
                "--width",
                &a.width.to_string(),
            ])
            .spawn()
            .context("starting the demo camera process")?,
    );
    eprintln!(
        "r3dp up (transport demo): {} frames of {}×3×{}×{} u8 at {} Hz through iceoryx2, namespace {ns}",
        a.frames, a.views, a.height, a.width, a.rate_hz
    );

    let mut hist = Histograms::new();
    let mut reference = vec![0u8; probe.pixel_bytes()];
    let (mut received, mut corrupt, mut last_id) = (0u64, 0u64, None);
    let idle_limit = Duration::from_secs_f64((5.0 / a.rate_hz).max(5.0));
    let mut last_seen = Instant::now();
    while !shutdown::requested() && last_id != Some(a.frames - 1) {
        let Some(s) = sub.wait_next(Duration::from_millis(100))? else {
            if last_seen.elapsed() > idle_limit {
                bail!("no frame for {idle_limit:?}: the camera process stopped");
            }
            continue;
        };
        let now = clock::monotonic_ns();
        last_seen = Instant::now();
        let h = *s.header();
        hist.record_ns(
            "transport (send → receive)",
            now.saturating_sub(h.meta.t_send_ns),
        );
        hist.record_ns(
            "end-to-end (capture → receive)",
            now.saturating_sub(h.t_capture_ns),
        );
        pattern::fill(h.frame_id, &mut reference);
        let intact = pattern::geometry_matches(&h)
            && pattern::checksum(&s.payload()[..reference.len()]) == pattern::checksum(&reference);
        corrupt += u64::from(!intact);
        received += 1;
        last_id = Some(h.frame_id);
    }
    drop(camera);
    let stats = sub.stats();
    let table = render_table(&hist.summaries());
    println!("\n{table}");
    println!(
        "frames: {received} received intact {} corrupt {corrupt} dropped {} (queue overflow)",
        received - corrupt,
        stats.dropped
    );
    let dir = a.out.join(ns.as_str());
    write_atomic(&dir.join("histograms.json"), hist.to_json().as_bytes())?;
    write_atomic(
        &dir.join("latency.csv"),
        to_csv(&hist.summaries()).as_bytes(),
    )?;
    println!("wrote {}", dir.display());
    ensure!(corrupt == 0, "{corrupt} frames arrived corrupted");
    Ok(())
}

/// The synthetic camera: pattern frames at a fixed rate, written in place into shared memory.
pub fn camera(a: CameraArgs) -> Result<()> {
    let ns = Namespace::new(&a.ns)?;
    let tp = Transport::new(&ns, "demo-camera")?;
    let probe = pattern::frame_header(0, a.views, a.height, a.width, 0);
    let bytes = probe.payload_bytes()?;
    let mut publisher = tp.publisher::<FrameHeader>(Stream::Frames, PortOptions::new(bytes))?;
    ensure!(
        publisher.wait_for_subscribers(1, Duration::from_secs(10))?,
        "no consumer subscribed within 10 s"
    );
    let period = Duration::from_secs_f64(1.0 / a.rate_hz);
    let start = Instant::now();
    for id in 0..a.frames {
        if shutdown::requested() {
            break;
        }
        let due = start + period.mul_f64(id as f64);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let mut loan = publisher.loan(bytes)?;
        *loan.header_mut() = pattern::frame_header(id, a.views, a.height, a.width, 0);
        pattern::fill(id, &mut loan.payload_mut()[..probe.pixel_bytes()]);
        loan.send()?;
    }
    Ok(())
}
