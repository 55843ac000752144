//! One-way frame latency into the fast encoder: the Python client (`shared/python/`, publishing
//! through iceoryx2's Python bindings) against the Rust camera, in one invocation.
//!
//! Both pipelines are the embedded default with seeded random weights, realtime, 2 × 3 × 126 × 224
//! frames at 10 Hz; one run has the Rust synthetic camera, the other `source = "external"` with
//! `perf/python/publisher.py` as the camera. The two run **interleaved in rounds** (Rust, Python;
//! then Python, Rust; …), so a stall of this shared VM hits both alike, and their histograms are
//! merged per source over the rounds. Reported from the fast encoder's HDR histograms:
//!
//! - `fast_encoder.queue_wait` — the publisher's `send` (its `t_send_ns`, stamped just before the
//!   sample is handed over) to the fast encoder holding the frame: the transport one way;
//! - `fast_encoder.end_to_end` — capture to R3DF done; for Python the capture time is the start
//!   of `FramePublisher.send`, so it includes the copy of the pixels into shared memory;
//!
//! and, from the Python process, how long each `send` call took (loan, the one copy of the pixels,
//! header, send, wake-up), exact percentiles over every call.

use anyhow::{Context, Result, ensure};
use r3dp_supervisor::config::{Camera, Config, Mode, Overrides, Source};
use r3dp_supervisor::{Outcome, Supervisor};
use r3dp_telemetry::{Histograms, write_atomic};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

#[derive(clap::Args)]
pub struct Args {
    /// Seconds per run.
    #[arg(long, default_value_t = 15.0)]
    seconds: f64,
    /// Rounds; each runs both sources once, the order alternating.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Python interpreter with iceoryx2 0.10.0 and numpy (`shared/python/setup-venv.sh`); default
    /// `$R3DP_PYTHON`, else `target/pyenv/bin/python`.
    #[arg(long)]
    python: Option<PathBuf>,
    /// Output folder: `python-client.md` and the merged histograms.
    #[arg(long, default_value = "perf/results")]
    out: PathBuf,
}

#[derive(Clone, Copy, PartialEq)]
enum Src {
    Rust,
    Python,
}

impl Src {
    fn name(self) -> &'static str {
        match self {
            Src::Rust => "Rust camera (synthetic source)",
            Src::Python => "Python client (external source)",
        }
    }
    fn slug(self) -> &'static str {
        match self {
            Src::Rust => "rust",
            Src::Python => "python",
        }
    }
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python(a: &Args) -> PathBuf {
    a.python
        .clone()
        .or_else(|| std::env::var_os("R3DP_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| workspace().join("target/pyenv/bin/python"))
}

/// Exact percentile of sorted values.
fn pct(sorted: &[u64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((q * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1);
    sorted[i] as f64
}

pub fn run(a: Args) -> Result<()> {
    r3dp_transport::shutdown::install()?;
    ensure!(a.seconds >= 3.0, "--seconds must be at least 3");
    ensure!(a.rounds >= 1, "--rounds must be at least 1");
    let py = python(&a);
    ensure!(
        py.exists(),
        "{} not found: run shared/python/setup-venv.sh (or pass --python)",
        py.display()
    );
    let runs_dir = a.out.join("python-client-runs");
    let mut merged = [Histograms::new(), Histograms::new()];
    let mut send_ns: Vec<u64> = Vec::new();
    let mut prepare_ns: Vec<u64> = Vec::new();
    let mut frames = [0u64; 2];
    let mut geometry = String::new();
    for round in 0..a.rounds {
        let order = if round % 2 == 0 {
            [Src::Rust, Src::Python]
        } else {
            [Src::Python, Src::Rust]
        };
        for src in order {
            let ns = r3dp_schemas::Namespace::unique(&format!("py{round}{}", src.slug()));
            let out = runs_dir.join(format!("round{round}-{}", src.slug()));
            let mut c = Config::embedded_default()?;
            c.with_random_weights();
            c.apply(&Overrides {
                mode: Some(Mode::Realtime),
                namespace: Some(ns.to_string()),
                // The Python publisher stops after `seconds`; the pipeline runs a little longer so
                // that its last frames are processed.
                duration: Some(a.seconds + if src == Src::Python { 6.0 } else { 0.0 }),
                out: Some(out.clone()),
                camera: Some(Camera {
                    source: match src {
                        Src::Rust => Source::Synthetic,
                        Src::Python => Source::External,
                    },
                    external_timeout: 30.0,
                    ..Camera::default()
                }),
                ..Overrides::default()
            })?;
            eprintln!(
                "[round {}/{}] {}: {} s …",
                round + 1,
                a.rounds,
                src.name(),
                a.seconds
            );
            let p = &c.pipeline;
            geometry = format!(
                "{} × 3 × {} × {} frames at {} Hz",
                p.views, p.height, p.width, p.rate_hz
            );
            let times = out.join("send-times.json");
            let mut child: Option<Child> = None;
            if src == Src::Python {
                std::fs::create_dir_all(&out)?;
                let p = &c.pipeline;
                child = Some(
                    Command::new(&py)
                        .arg(workspace().join("perf/python/publisher.py"))
                        .args(["--namespace", ns.as_str()])
                        .args(["--views", &p.views.to_string()])
                        .args(["--height", &p.height.to_string()])
                        .args(["--width", &p.width.to_string()])
                        .args(["--proprio", &p.proprio_dim.to_string()])
                        .args(["--rate", &p.rate_hz.to_string()])
                        .args(["--seconds", &a.seconds.to_string()])
                        .arg("--out")
                        .arg(&times)
                        .env("PYTHONPATH", workspace().join("shared/python"))
                        .stdin(Stdio::null())
                        .spawn()
                        .with_context(|| format!("starting {}", py.display()))?,
                );
            }
            let report = Supervisor::new(c.clone()).run();
            if let Some(mut ch) = child {
                if report.is_err() {
                    // The publisher would wait minutes for readers that never come.
                    let _ = ch.kill();
                }
                let status = ch.wait()?;
                if let Err(e) = &report {
                    anyhow::bail!("{}: {e}", src.name());
                }
                ensure!(status.success(), "the Python publisher failed: {status}");
                let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&times)?)?;
                let k = src as usize;
                frames[k] += v["frames"].as_u64().unwrap_or(0);
                let values = |key: &str| -> Vec<u64> {
                    v[key]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(|x| x.as_u64())
                        .collect()
                };
                send_ns.extend(values("send_ns"));
                prepare_ns.extend(values("prepare_ns"));
            }
            let report = report?;
            if let Outcome::Failed(why) = &report.outcome {
                anyhow::bail!("{}: {why}", src.name());
            }
            let _ = r3dp_supervisor::report(&c, &report)?;
            let file = c.pipeline.out.join("histograms.json");
            let text =
                std::fs::read_to_string(&file).with_context(|| format!("{}", file.display()))?;
            let h = Histograms::from_json(&text)?;
            if src == Src::Rust {
                frames[0] += h.get("fast_encoder.queue_wait").map_or(0, |x| x.len());
            }
            merged[src as usize].merge(&h)?;
            if r3dp_transport::shutdown::requested() {
                anyhow::bail!("interrupted");
            }
        }
    }
    send_ns.sort_unstable();
    prepare_ns.sort_unstable();
    let md = render(&a, &geometry, &merged, &send_ns, &prepare_ns, frames);
    println!("{md}");
    std::fs::create_dir_all(&a.out)?;
    write_atomic(&a.out.join("python-client.md"), md.as_bytes())?;
    let mut all = Histograms::new();
    for src in [Src::Rust, Src::Python] {
        all.merge_prefixed(&format!("{}/", src.slug()), &merged[src as usize])?;
    }
    write_atomic(
        &a.out.join("python-client-histograms.json"),
        all.to_json().as_bytes(),
    )?;
    Ok(())
}

fn render(
    a: &Args,
    geometry: &str,
    merged: &[Histograms; 2],
    send_ns: &[u64],
    prepare_ns: &[u64],
    frames: [u64; 2],
) -> String {
    let ms = |ns: f64| format!("{:.3} ms", ns / 1e6);
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Python client vs Rust camera: one-way frame latency into the fast encoder\n\n\
         `cargo run --release -p r3dp-perf -- python-client --rounds {} --seconds {}`: {} rounds, \
         each one run per source (order alternating), realtime, random weights, {geometry}. \
         From the fast encoder's HDR histograms, merged per source over the rounds.\n",
        a.rounds, a.seconds, a.rounds
    );
    let _ = writeln!(
        md,
        "| source | frames | queue wait p50 | p99 | max | capture → R3DF p50 | p99 |\n|---|---|---|---|---|---|---|"
    );
    for src in [Src::Rust, Src::Python] {
        let h = &merged[src as usize];
        let q = h.get("fast_encoder.queue_wait");
        let e = h.get("fast_encoder.end_to_end");
        let v = |x: Option<&hdrhistogram::Histogram<u64>>, p: f64| {
            x.map_or("—".into(), |x| ms(x.value_at_quantile(p) as f64))
        };
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} |",
            src.name(),
            q.map_or(0, |x| x.len()),
            v(q, 0.5),
            v(q, 0.99),
            q.map_or("—".into(), |x| ms(x.max() as f64)),
            v(e, 0.5),
            v(e, 0.99),
        );
    }
    let _ = writeln!(
        md,
        "\nPython `FramePublisher.send`, {} calls (frames the Python client sent: {}; exact \
         percentiles over every call):\n\n\
         | part | p50 | p99 | max |\n|---|---|---|---|\n\
         | until the sample is handed over (checks, loan, the copy of the pixels into shared \
         memory, header) | {} | {} | {} |\n\
         | the whole call (… then send and the wake-up of the four readers, which may preempt \
         the caller on this 2-core VM) | {} | {} | {} |",
        send_ns.len(),
        frames[1],
        ms(pct(prepare_ns, 0.5)),
        ms(pct(prepare_ns, 0.99)),
        ms(prepare_ns.last().copied().unwrap_or(0) as f64),
        ms(pct(send_ns, 0.5)),
        ms(pct(send_ns, 0.99)),
        ms(send_ns.last().copied().unwrap_or(0) as f64),
    );
    md
}
