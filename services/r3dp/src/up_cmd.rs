//! `r3dp up [CONFIG]` and `r3dp check CONFIG`: the supervisor from the command line.

use anyhow::Result;
use r3dp_supervisor::config::{Mode, Resolver};
use r3dp_supervisor::{Config, ConfigError, Outcome, Supervisor};
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(clap::Args)]
pub struct UpArgs {
    /// Pipeline config (TOML, see configs/). Without it: the embedded default (configs/default.toml):
    /// the simulator in closed loop, CPU presets, τ = 8, 20 s.
    config: Option<PathBuf>,
    /// Run time in seconds, overriding the config's `duration` (0 = until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Namespace, overriding the config's (isolates concurrent pipelines).
    #[arg(long)]
    namespace: Option<String>,
    /// Output folder, overriding the config's `out`.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Key-frame period τ, overriding the config's.
    #[arg(long)]
    tau: Option<u64>,
}

/// Exit code for configuration errors.
pub const USAGE: i32 = 2;

fn load(path: Option<&Path>) -> Result<Config, ConfigError> {
    match path {
        Some(p) => Config::load(p),
        None => {
            let cwd = std::env::current_dir().unwrap_or_else(|_| PathBuf::from("."));
            r3dp_supervisor::config::parse(
                "<embedded configs/default.toml>",
                r3dp_supervisor::DEFAULT_CONFIG,
                &Resolver::standard(&cwd),
            )
        }
    }
}

/// Returns the process exit code.
pub fn up(a: UpArgs) -> Result<i32> {
    let mut config = match load(a.config.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(USAGE);
        }
    };
    let p = &mut config.pipeline;
    if let Some(d) = a.duration {
        anyhow::ensure!(
            d >= 0.0 && d.is_finite(),
            "--duration must be ≥ 0 seconds, got {d}"
        );
        p.duration = (d > 0.0).then(|| Duration::from_secs_f64(d));
    }
    if let Some(ns) = a.namespace {
        r3dp_schemas::Namespace::new(&ns)?;
        p.namespace = ns;
    }
    if let Some(out) = a.out {
        p.out = out;
    }
    if let Some(tau) = a.tau {
        anyhow::ensure!(tau >= 1, "--tau must be at least 1");
        p.tau = tau;
    }
    r3dp_transport::shutdown::install()?;
    println!(
        "r3dp up: {} ({} mode, τ = {}, {} camera, {}) → {}",
        config.file,
        match p.mode {
            Mode::Realtime => "realtime",
            Mode::Lockstep => "lockstep",
            Mode::Naive => "naive",
        },
        p.tau,
        match p.camera.source {
            r3dp_supervisor::config::Source::Sim => format!("simulator {}", p.camera.task),
            r3dp_supervisor::config::Source::Replay => "replay".into(),
            r3dp_supervisor::config::Source::Synthetic => "synthetic".into(),
        },
        p.duration.map_or("until Ctrl-C".into(), |d| format!(
            "{:.0} s",
            d.as_secs_f64()
        )),
        p.out.display()
    );
    let run = Supervisor::new(config.clone()).run()?;
    println!("{}", r3dp_supervisor::report(&config, &run)?);
    Ok(match run.outcome {
        Outcome::Completed => 0,
        Outcome::Interrupted => {
            println!("stopped by signal");
            0
        }
        Outcome::Failed(why) => {
            eprintln!("error: pipeline shut down: {why}");
            1
        }
    })
}

#[derive(clap::Args)]
pub struct CheckArgs {
    /// Pipeline config (TOML).
    config: PathBuf,
}

/// Validates without starting anything; returns the exit code.
pub fn check(a: CheckArgs) -> i32 {
    match Config::load(&a.config) {
        Ok(c) => {
            println!(
                "{}: ok — {} services, start order: {}",
                c.file,
                c.nodes.len(),
                c.nodes
                    .iter()
                    .map(|n| n.id.as_str())
                    .collect::<Vec<_>>()
                    .join(" → ")
            );
            0
        }
        Err(e) => {
            eprintln!("error: {e}");
            USAGE
        }
    }
}
