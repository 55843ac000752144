//! The paper's latency comparison on the real multi-process pipeline: naive (VGGT on every frame)
//! against R3DP at several τ, each run through the supervisor on the same recording at the same frame
//! rate, side by side in one invocation. Reports observation-encoder latency (capture → fused
//! embedding ready, `fuser.end_to_end`) and action latency (capture → chunk ready,
//! `policy.end_to_end`) from the services' HDR histograms, with ratios naive / R3DP.
//!
//! Not measured here (yet): the "one process, key frames in line" variant of the paper, peak RSS over
//! a 10-minute run, and latency-CDF plots.

use anyhow::{Context, Result, ensure};
use r3dp_sim::{EnvConfig, Task, episode};
use r3dp_supervisor::config::{Camera, Mode, Resolver, Source};
use r3dp_supervisor::{Outcome, Supervisor};
use r3dp_telemetry::{Histograms, Summary, write_atomic};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(clap::Args)]
pub struct Args {
    /// Seconds per configuration.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// τ values for R3DP.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8,16,32")]
    taus: Vec<u64>,
    /// Recording(s) to replay (an MCAP file or folder); default: scripted pick-place episodes
    /// recorded once into `<out>/pipeline-recording/`.
    #[arg(long)]
    recording: Option<PathBuf>,
    /// Output folder for `pipeline.md`, `pipeline.csv` and each run's histograms.
    #[arg(long, default_value = "perf/results")]
    out: PathBuf,
}

struct Row {
    name: String,
    obs: Option<Summary>,
    act: Option<Summary>,
    misses: u64,
    produced: u64,
}

fn summary(h: &Histograms, stage: &str) -> Option<Summary> {
    h.summaries().into_iter().find(|s| s.stage == stage)
}

fn ms(ns: f64) -> String {
    format!("{:.1}", ns / 1e6)
}

pub fn run(a: Args) -> Result<()> {
    r3dp_transport::shutdown::install()?;
    ensure!(a.seconds > 0.0, "--seconds must be positive");
    let recording = match a.recording.clone() {
        Some(r) => r,
        None => {
            let dir = a.out.join("pipeline-recording");
            if !dir.exists() {
                for seed in 0..12 {
                    let path = dir.join(format!("pick-place-{seed:04}.mcap"));
                    episode::record(Task::PickPlace, seed, EnvConfig::default(), &path, || {})?;
                }
            }
            dir
        }
    };
    let recording =
        std::fs::canonicalize(&recording).with_context(|| format!("{}", recording.display()))?;
    // (name, mode, τ)
    let mut configs: Vec<(String, Mode, u64)> = vec![
        ("naive (VGGT every frame)".into(), Mode::Naive, 1),
        (
            "fast path alone (slow encoder idle)".into(),
            Mode::Realtime,
            1_000_000,
        ),
    ];
    for &t in &a.taus {
        configs.push((format!("R3DP τ = {t}"), Mode::Realtime, t));
    }
    let cwd = std::env::current_dir()?;
    let mut rows = Vec::new();
    for (i, (name, mode, tau)) in configs.iter().enumerate() {
        let mut c = r3dp_supervisor::config::parse(
            "<embedded configs/default.toml>",
            r3dp_supervisor::DEFAULT_CONFIG,
            &Resolver::standard(&cwd),
        )?;
        let p = &mut c.pipeline;
        p.namespace = r3dp_schemas::Namespace::unique(&format!("perf{i}")).to_string();
        p.mode = *mode;
        p.tau = *tau;
        p.duration = Some(Duration::from_secs_f64(a.seconds));
        p.out = a.out.join("pipeline-runs").join(format!("run{i}"));
        p.camera = Camera {
            source: Source::Replay,
            task: "pick-place".into(),
            sim_seed: 0,
            replay: Some(recording.clone()),
            speed: 1.0,
        };
        eprintln!("{name}: {} s …", a.seconds);
        let run = Supervisor::new(c.clone()).run()?;
        if let Outcome::Failed(why) = &run.outcome {
            anyhow::bail!("{name}: {why}");
        }
        let _ = r3dp_supervisor::report(&c, &run)?;
        let text = std::fs::read_to_string(p_out(&c.pipeline.out))?;
        let h = Histograms::from_json(&text)?;
        let beat = |id: &str, k: &str| {
            run.nodes
                .iter()
                .find(|n| n.id == id)
                .and_then(|n| n.heartbeat.as_ref())
                .and_then(|h| h.get(k))
                .and_then(serde_json::Value::as_u64)
                .unwrap_or(0)
        };
        rows.push(Row {
            name: name.clone(),
            obs: summary(&h, "fuser.end_to_end"),
            act: summary(&h, "policy.end_to_end"),
            misses: beat("policy", "deadline_misses"),
            produced: beat("policy", "produced"),
        });
        if r3dp_transport::shutdown::requested() {
            break;
        }
    }
    let md = render(&rows, &a);
    println!("{md}");
    write_atomic(&a.out.join("pipeline.md"), md.as_bytes())?;
    let mut csv = String::from("config,metric,count,p50_ns,p90_ns,p99_ns,p999_ns,max_ns,mean_ns\n");
    for r in &rows {
        for (m, s) in [("obs_encoder", &r.obs), ("action", &r.act)] {
            if let Some(s) = s {
                let _ = writeln!(
                    csv,
                    "{},{m},{},{},{},{},{},{},{:.0}",
                    r.name, s.count, s.p50_ns, s.p90_ns, s.p99_ns, s.p999_ns, s.max_ns, s.mean_ns
                );
            }
        }
    }
    write_atomic(&a.out.join("pipeline.csv"), csv.as_bytes())?;
    Ok(())
}

fn p_out(out: &Path) -> PathBuf {
    out.join("histograms.json")
}

fn render(rows: &[Row], a: &Args) -> String {
    let mut s = format!(
        "# Pipeline latency: naive vs R3DP across τ\n\n`cargo run --release -p r3dp-perf -- pipeline \
         --seconds {} --taus {}` — five service processes per configuration through the supervisor, \
         replaying the same scripted pick-place recording at 10 Hz, CPU presets, one thread per \
         service, 2 cores. Obs encoder = capture → fused embedding (`fuser.end_to_end`); action = \
         capture → chunk (`policy.end_to_end`). ms.\n\n\
         | configuration | obs p50 | obs p90 | obs p99 | obs p99.9 | obs max | obs mean | action p50 | action p99 | action mean | chunks | deadline misses |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n",
        a.seconds,
        a.taus
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(",")
    );
    for r in rows {
        let (Some(o), Some(c)) = (&r.obs, &r.act) else {
            let _ = writeln!(s, "| {} | no samples |||||||||||", r.name);
            continue;
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.name,
            ms(o.p50_ns as f64),
            ms(o.p90_ns as f64),
            ms(o.p99_ns as f64),
            ms(o.p999_ns as f64),
            ms(o.max_ns as f64),
            ms(o.mean_ns),
            ms(c.p50_ns as f64),
            ms(c.p99_ns as f64),
            ms(c.mean_ns),
            r.produced,
            r.misses
        );
    }
    let naive = rows.first().and_then(|r| r.obs.clone());
    let alone = rows.get(1).and_then(|r| r.obs.clone());
    s += "\n| R3DP | naive / R3DP (mean) | naive / R3DP (p99) | R3DP p99 / fast path alone p99 |\n|---|---|---|---|\n";
    for r in rows.iter().skip(2) {
        if let (Some(n), Some(o), Some(f)) = (&naive, &r.obs, &alone) {
            let _ = writeln!(
                s,
                "| {} | {:.2} | {:.2} | {:.2} |",
                r.name,
                n.mean_ns / o.mean_ns,
                n.p99_ns as f64 / o.p99_ns as f64,
                o.p99_ns as f64 / f.p99_ns as f64
            );
        }
    }
    s += "\nNot measured here (yet): the paper's in-line variant (slow encoder in the fast \
          process), peak RSS over a 10-minute run, latency-CDF plots.\n";
    s
}
