//! Which cores and thread counts the services should get: the same R3DP pipeline under several
//! placements, interleaved in rounds (A B C … A B C …), each placement's per-round p50 / p99 paired
//! with the unpinned one of the same round, and the ratio's bootstrap 95 % interval over rounds.
//!
//! The pipeline is the embedded default's R3DP (own process, realtime, τ = 8) on the seeded CPU
//! presets with receding execution, replaying the same scripted recording at 10 Hz — the heaviest
//! load the fast path meets (one frame per control period), the same input for every placement.
//! `configs/default.toml`'s `cpu_affinity` and `RAYON_NUM_THREADS` follow what this measures.

use crate::pipeline::{Replay, bootstrap, ms, recording, run_replay};
use anyhow::{Context, Result, ensure};
use r3dp_schemas::Stage;
use r3dp_supervisor::config::{Config, Mode};
use r3dp_telemetry::{Histograms, Summary, write_atomic};
use std::fmt::Write as _;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Seconds per placement and round.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Rounds: every placement runs once per round, in the same order.
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// τ of the R3DP runs (policy inferences per key frame).
    #[arg(long, default_value_t = 8)]
    tau: u64,
    /// Seed of the bootstrap resampling.
    #[arg(long, default_value_t = 0)]
    bootstrap_seed: u64,
    /// Output folder for `placement.md` and each run's files (`placement-runs/`); the scripted
    /// recording is made once under `<out>/pipeline-recording/`.
    #[arg(long, default_value = "perf/results")]
    out: PathBuf,
}

/// Where the services run: the slow encoder against the four fast-path services (camera, fast
/// encoder, fuser, policy).
#[derive(Clone, Copy, PartialEq, Eq)]
enum Placement {
    /// No affinity, one thread each (the embedded default).
    Unpinned,
    /// The slow encoder on the last core, the fast path on core 0 (`r3dp-perf pipeline`'s).
    Split,
    /// The fast path on core 0; the slow encoder wherever the scheduler puts it.
    FastPinned,
    /// No affinity; the slow encoder's kernels on every core.
    SlowAllThreads,
}

impl Placement {
    const ALL: [Self; 4] = [
        Self::Unpinned,
        Self::Split,
        Self::FastPinned,
        Self::SlowAllThreads,
    ];

    fn name(self) -> &'static str {
        match self {
            Self::Unpinned => "unpinned, 1 thread each",
            Self::Split => "slow encoder on the last core, fast path on core 0",
            Self::FastPinned => "fast path on core 0, slow encoder unpinned",
            Self::SlowAllThreads => "unpinned, slow encoder on every core's thread",
        }
    }

    /// Sets each node's affinity and thread count on a machine with `cores` cores.
    fn apply(self, c: &mut Config, cores: usize) {
        for n in &mut c.nodes {
            let slow = n.stage == Some(Stage::SlowEncoder);
            n.cpu_affinity = match self {
                Self::Split if slow => Some(vec![cores - 1]),
                Self::Split | Self::FastPinned if !slow => Some(vec![0]),
                _ => None,
            };
            let threads = if slow && self == Self::SlowAllThreads {
                cores
            } else {
                1
            };
            n.env
                .insert("RAYON_NUM_THREADS".into(), threads.to_string());
        }
    }
}

/// One placement's run in one round.
struct Run {
    placement: Placement,
    round: usize,
    hist: Histograms,
    /// The policy's chunks and its chunks later than the control period.
    chunks: u64,
    misses: u64,
}

impl Run {
    fn summary(&self, stage: &str) -> Option<Summary> {
        self.hist.summaries().into_iter().find(|s| s.stage == stage)
    }
}

/// The statistics compared, each from one stage's histogram: (label, stage, quantile).
const STATS: [(&str, &str, Quantile); 5] = [
    ("obs p50", "fuser.end_to_end", Quantile::P50),
    ("obs p99", "fuser.end_to_end", Quantile::P99),
    ("action p50", "policy.end_to_end", Quantile::P50),
    ("action p99", "policy.end_to_end", Quantile::P99),
    ("VGGT encode p50", "slow_encoder.compute", Quantile::P50),
];

#[derive(Clone, Copy)]
enum Quantile {
    P50,
    P99,
}

impl Quantile {
    fn of(self, s: &Summary) -> u64 {
        match self {
            Self::P50 => s.p50_ns,
            Self::P99 => s.p99_ns,
        }
    }
}

pub fn run(a: Args) -> Result<()> {
    r3dp_transport::shutdown::install()?;
    ensure!(a.seconds > 0.0, "--seconds must be positive");
    ensure!(
        a.rounds >= 2,
        "--rounds must be at least 2 (the interval is over rounds)"
    );
    ensure!(a.tau >= 1, "--tau must be at least 1");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    ensure!(
        cores >= 2,
        "placements need at least 2 cores (this machine has {cores})"
    );
    let recording = recording(a.seconds, None, &a.out)?;
    let mut runs = Vec::new();
    'rounds: for round in 0..a.rounds {
        for (i, &placement) in Placement::ALL.iter().enumerate() {
            eprintln!(
                "[round {}/{}, {}/{}] {}: {} s …",
                round + 1,
                a.rounds,
                i + 1,
                Placement::ALL.len(),
                placement.name(),
                a.seconds
            );
            let out = a
                .out
                .join("placement-runs")
                .join(format!("round{round}"))
                .join(format!("run{i}"));
            let (hist, beats) = run_replay(
                Replay {
                    mode: Mode::Realtime,
                    tau: a.tau,
                    seconds: a.seconds,
                    recording: &recording,
                    namespace: &format!("place{i}"),
                    out,
                },
                |c| placement.apply(c, cores),
            )
            .with_context(|| placement.name())?;
            let policy = beats.iter().find(|(id, _)| id == "policy").map(|(_, b)| b);
            runs.push(Run {
                placement,
                round,
                hist,
                chunks: policy.map_or(0, |b| b.produced),
                misses: policy.map_or(0, |b| b.deadline_misses),
            });
            if r3dp_transport::shutdown::requested() {
                break 'rounds;
            }
        }
    }
    let md = render(&runs, &a, cores);
    println!("{md}");
    write_atomic(&a.out.join("placement.md"), md.as_bytes())?;
    eprintln!("wrote {}", a.out.join("placement.md").display());
    Ok(())
}

fn render(runs: &[Run], a: &Args, cores: usize) -> String {
    let n = runs.iter().map(|r| r.round + 1).max().unwrap_or(0);
    let find =
        |p: Placement, round: usize| runs.iter().find(|r| r.placement == p && r.round == round);
    let mut s = format!(
        "# Placement: which cores and threads the services get\n\n\
         `cargo run --release -p r3dp-perf -- placement --seconds {} --rounds {} --tau {}` on \
         {cores} cores — R3DP τ = {} in its own process (realtime), the seeded CPU presets, \
         replaying the same scripted pick-place recording at 10 Hz; {n} interleaved rounds of {} s \
         per placement. Obs = capture → fused embedding (`fuser.end_to_end`), action = capture → \
         chunk (`policy.end_to_end`), VGGT encode = the slow encoder's compute; ms. *vs unpinned* \
         = the placement's statistic ÷ the unpinned one's of the same round, geometric mean over \
         rounds with its bootstrap 95 % interval (10 000 resamples, seed {}): below 1 is faster; \
         *better* / *worse* when the whole interval is below / above 1.\n\n\
         Per round, obs p50 / p99:\n\n| placement |",
        a.seconds, a.rounds, a.tau, a.tau, a.seconds, a.bootstrap_seed
    );
    for r in 1..=n {
        let _ = write!(s, " round {r} |");
    }
    s += " chunks | action misses |\n|---|";
    s += &"---|".repeat(n + 2);
    s += "\n";
    for p in Placement::ALL {
        let _ = write!(s, "| {} |", p.name());
        let (mut chunks, mut misses) = (0, 0);
        for r in 0..n {
            let Some(x) = find(p, r) else {
                s += " - |";
                continue;
            };
            chunks += x.chunks;
            misses += x.misses;
            let cell = x.summary("fuser.end_to_end").map_or("-".into(), |o| {
                format!("{} / {}", ms(o.p50_ns as f64), ms(o.p99_ns as f64))
            });
            let _ = write!(s, " {cell} |");
        }
        let _ = writeln!(s, " {chunks} | {misses} |");
    }
    s += "\nEach statistic against the unpinned placement, paired per round:\n\n| placement |";
    for (label, _, _) in STATS {
        let _ = write!(s, " {label}: vs unpinned [95 %] |");
    }
    s += "\n|---|";
    s += &"---|".repeat(STATS.len());
    s += "\n";
    for p in Placement::ALL.into_iter().skip(1) {
        let _ = write!(s, "| {} |", p.name());
        for (k, (_, stage, q)) in STATS.into_iter().enumerate() {
            let ratios: Vec<f64> = (0..n)
                .filter_map(|r| {
                    let x = q.of(&find(p, r)?.summary(stage)?);
                    let base = q.of(&find(Placement::Unpinned, r)?.summary(stage)?);
                    (x > 0 && base > 0).then(|| x as f64 / base as f64)
                })
                .collect();
            if ratios.len() < 2 {
                s += " - |";
                continue;
            }
            let (est, lo, hi) = bootstrap(&ratios, a.bootstrap_seed ^ k as u64);
            let verdict = if hi < 1.0 {
                " **better**"
            } else if lo > 1.0 {
                " **worse**"
            } else {
                ""
            };
            let _ = write!(s, " {est:.2} [{lo:.2}, {hi:.2}]{verdict} |");
        }
        s += "\n";
    }
    s
}
