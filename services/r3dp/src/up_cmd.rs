//! `r3dp up [CONFIG]` and `r3dp check CONFIG`: the supervisor from the command line.

use anyhow::Result;
use r3dp_supervisor::config::{Overrides, Source};
use r3dp_supervisor::{Config, Outcome, Supervisor};
use std::path::PathBuf;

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
    /// Record every wire message of the run to this MCAP session file (for `r3dp replay`); the run
    /// ends when the camera is done and every frame's chunk is recorded (or at `duration`).
    #[arg(long)]
    record: Option<PathBuf>,
    /// With --record: store S3DF / R3DF as digests (hash + strided sketch) instead of full tensors.
    #[arg(long, requires = "record")]
    record_digests: bool,
}

/// Exit code for configuration errors.
pub const USAGE: i32 = 2;

/// Returns the process exit code.
pub fn up(a: UpArgs) -> Result<i32> {
    if a.record.is_some() && a.tau.is_some() {
        eprintln!(
            "error: --tau with --record: put τ in the config, which the session embeds for replay"
        );
        return Ok(USAGE);
    }
    let overrides = Overrides {
        namespace: a.namespace,
        tau: a.tau,
        duration: a.duration,
        out: a.out,
        ..Overrides::default()
    };
    let Some(mut config) = load(a.config.as_deref(), &overrides) else {
        return Ok(USAGE);
    };
    if let Err(e) = check_bundle(&config) {
        eprintln!("error: {e}");
        return Ok(USAGE);
    }
    r3dp_transport::shutdown::install()?;
    let p = &config.pipeline;
    println!(
        "r3dp up: {} ({} mode, τ = {}, {} camera, {}) → {}",
        config.file,
        p.mode.as_str(),
        p.tau,
        match p.camera.source {
            Source::Sim => format!("simulator {}", p.camera.task),
            Source::Replay => "replay".into(),
            Source::Synthetic => "synthetic".into(),
            Source::External => "external (frames from another process)".into(),
        },
        p.run_time().map_or("until Ctrl-C".into(), |d| format!(
            "{:.0} s",
            d.as_secs_f64()
        )),
        p.out.display()
    );
    let run = match &a.record {
        Some(path) => {
            config.extra_frame_readers = 1;
            let (run, file) =
                r3dp_supervisor::replay::run_recorded(&config, path, a.record_digests)?;
            println!("session recorded to {}", file.display());
            run
        }
        None => Supervisor::new(config.clone()).run()?,
    };
    finish(&config, &run)
}

/// What `r3dp eval policy --live` may override in the config: settings (mode, τ, the executed
/// steps of each chunk, the output folder) and the bundle (the naive row runs the DP+VGGT+MVFF
/// bundle with `--mode inline --tau 1`).
pub struct LiveOverrides {
    pub settings: Overrides,
    pub bundle: Option<PathBuf>,
    /// The first episode's seed, instead of the config's `camera.sim_seed`.
    pub seed_start: Option<u64>,
}

/// `r3dp eval policy --live CONFIG --episodes N`: the config's bundle in closed loop through the
/// five services until `episodes` simulator episodes have finished (seeds `sim_seed` onwards, refused
/// where they overlap the policy's training episodes); returns the exit code.
pub fn eval_live(file: &std::path::Path, episodes: u64, o: LiveOverrides) -> Result<i32> {
    let overrides = Overrides {
        duration: Some(0.0),
        ..o.settings.clone()
    };
    let Some(mut config) = load(Some(file), &overrides) else {
        return Ok(USAGE);
    };
    if let Some(b) = &o.bundle {
        match std::fs::canonicalize(b) {
            Ok(b) => config.pipeline.models.bundle = Some(b),
            Err(e) => {
                eprintln!("error: --checkpoint {}: {e}", b.display());
                return Ok(USAGE);
            }
        }
    }
    if let Some(s) = o.seed_start {
        config.pipeline.camera.sim_seed = s;
    }
    let p = config.pipeline.clone();
    let bundle = match r3dp_pipeline::bundle::check(&p) {
        Ok(Some(b)) => b,
        Ok(None) => {
            eprintln!(
                "error: {}: --live evaluates a trained policy: set [pipeline.models] bundle",
                config.file
            );
            return Ok(USAGE);
        }
        Err(e) => {
            eprintln!(
                "error: {}:{}: {e}",
                config.file,
                r3dp_settings::line_of(&config.text, &e.key).unwrap_or(0)
            );
            return Ok(USAGE);
        }
    };
    if o.settings.n_action_steps.is_some() && p.execution != r3dp_settings::Execution::Chunk {
        eprintln!(
            "error: {}: --action-steps sets the steps executed per chunk; the config's execution \
             is \"{}\", which replans every period: use execution = \"chunk\"",
            config.file,
            p.execution.as_str()
        );
        return Ok(USAGE);
    }
    if p.camera.source != Source::Sim || episodes == 0 {
        eprintln!(
            "error: --live runs simulator episodes: the config's camera must be source = \"sim\" \
             and --episodes at least 1"
        );
        return Ok(USAGE);
    }
    let seeds = p.camera.sim_seed..p.camera.sim_seed.saturating_add(episodes);
    if let Some(s) = bundle
        .info
        .train_seeds
        .iter()
        .copied()
        .find(|s| seeds.contains(s))
    {
        eprintln!(
            "error: {}: sim_seed {} + {episodes} episodes reach the policy's training seed {s}; \
             evaluate on held-out seeds (e.g. sim_seed = {})",
            config.file,
            p.camera.sim_seed,
            bundle.info.train_seeds.iter().max().map_or(0, |m| m + 1)
        );
        return Ok(USAGE);
    }
    for n in &mut config.nodes {
        if n.stage == Some(r3dp_schemas::Stage::Camera) {
            n.args
                .extend(["--episodes".to_owned(), episodes.to_string()]);
        }
    }
    r3dp_transport::shutdown::install()?;
    println!(
        "r3dp eval policy --live {}: {} ({} {}, τ = {}, {} execution{}) on {} seeds {}–{}",
        config.file,
        bundle.policy.display(),
        bundle.info.variant.name(),
        p.mode.as_str(),
        p.tau,
        p.execution.as_str(),
        match p.execution {
            r3dp_settings::Execution::Chunk => format!(", {} steps per chunk", p.n_action_steps),
            _ => String::new(),
        },
        p.camera.task,
        seeds.start,
        seeds.end - 1
    );
    let run = Supervisor::new(config.clone()).run_until(|s| s.camera_finished)?;
    finish(&config, &run)
}

/// The config (or the embedded default) with `overrides` applied; `None` after printing why not.
fn load(file: Option<&std::path::Path>, overrides: &Overrides) -> Option<Config> {
    match Config::load_or_default(file).and_then(|mut c| {
        c.apply(overrides)?;
        Ok(c)
    }) {
        Ok(c) => Some(c),
        Err(e) => {
            eprintln!("error: {e}");
            None
        }
    }
}

/// Prints the end-of-run report; the exit code of the run's outcome.
fn finish(config: &Config, run: &r3dp_supervisor::RunReport) -> Result<i32> {
    println!("{}", r3dp_supervisor::report(config, run)?);
    Ok(match &run.outcome {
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

/// The trained bundle's fit check (the services run the same one at start-up), as
/// `file:line: key: message`; the bundle's one-line description when there is one.
fn check_bundle(c: &Config) -> Result<Option<String>, String> {
    match r3dp_pipeline::bundle::check(&c.pipeline) {
        Ok(b) => Ok(b.map(|b| {
            format!(
                "bundle {}: {} policy for {} (step {}), teacher {}{}",
                b.policy.display(),
                b.info.variant.name(),
                b.info.task,
                b.info.provenance.step,
                b.teacher.display(),
                b.tfpnet
                    .as_ref()
                    .map_or(String::new(), |t| format!(", TFPNet {}", t.display()))
            )
        })),
        Err(e) => Err(format!(
            "{}:{}: {e}",
            c.file,
            r3dp_settings::line_of(&c.text, &e.key).unwrap_or(0)
        )),
    }
}

/// Validates without starting anything; returns the exit code.
pub fn check(a: CheckArgs) -> i32 {
    match Config::load(&a.config)
        .map_err(|e| e.to_string())
        .and_then(|c| {
            let b = check_bundle(&c)?;
            Ok((c, b))
        }) {
        Ok((c, bundle)) => {
            if let Some(b) = bundle {
                println!("{b}");
            }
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

#[derive(clap::Args)]
pub struct ReplayArgs {
    /// Session recorded with `r3dp up … --record`.
    session: PathBuf,
    /// Exit non-zero when the replay differs from the recording.
    #[arg(long)]
    check: bool,
    /// Per-stage tolerance instead of bit-exact: `STAGE=MAX_ABS,MIN_COSINE` (stages: s3df, r3df,
    /// fused, actions), e.g. `--tolerance actions=1e-5,0.99999`.
    #[arg(long, value_parser = parse_tolerance)]
    tolerance: Vec<(String, Tolerance)>,
    /// Rewrite SESSION with this replay's outputs (deliberately; never automatic).
    #[arg(long)]
    bless: bool,
    /// Replay with another τ (to see a check fail).
    #[arg(long)]
    tau: Option<u64>,
    /// Replay with another weight seed (to see a check fail).
    #[arg(long)]
    seed: Option<u64>,
    /// Working folder for the replay's run and session (default: a temporary folder).
    #[arg(long)]
    work: Option<PathBuf>,
    /// Resolve the embedded config's relative paths (model bundle, teacher, TFPNet) against this
    /// folder, as `r3dp up` resolved them against the config's (default: the session's folder).
    #[arg(long)]
    config_dir: Option<PathBuf>,
}

use r3dp_supervisor::session::Tolerance;

fn parse_tolerance(s: &str) -> Result<(String, Tolerance), String> {
    let bad = || format!("{s:?}: expected STAGE=MAX_ABS,MIN_COSINE, e.g. actions=1e-5,0.9999");
    let (stage, rest) = s.split_once('=').ok_or_else(bad)?;
    if !r3dp_supervisor::session::STAGES.contains(&stage) {
        return Err(format!(
            "{stage:?}: unknown stage; the stages are {}",
            r3dp_supervisor::session::STAGES.join(", ")
        ));
    }
    let (a, c) = rest.split_once(',').ok_or_else(bad)?;
    let max_abs: f64 = a.parse().map_err(|_| bad())?;
    let min_cosine: f64 = c.parse().map_err(|_| bad())?;
    Ok((
        stage.to_owned(),
        Tolerance {
            max_abs,
            min_cosine,
        },
    ))
}

/// Returns the exit code: 0 equal (or not --check), 1 divergent.
pub fn replay(a: ReplayArgs) -> Result<i32> {
    r3dp_transport::shutdown::install()?;
    let tmp;
    let work = match &a.work {
        Some(w) => w.clone(),
        None => {
            tmp = std::env::temp_dir().join(format!("r3dp-replay-{}", std::process::id()));
            tmp
        }
    };
    let overrides = r3dp_supervisor::replay::Overrides {
        tau: a.tau,
        seed: a.seed,
        config_dir: a.config_dir.clone(),
    };
    let tolerance = a.tolerance.iter().cloned().collect();
    let r = r3dp_supervisor::replay::check(&a.session, &work, &overrides, &tolerance)?;
    let c = &r.comparison;
    println!("replayed {} frames of {}", r.frames, a.session.display());
    for (stage, n) in &c.compared {
        println!(
            "  {stage:<8} {n:>5} messages compared, max |Δ| {:.3e}",
            c.max_abs.get(stage).copied().unwrap_or(0.0)
        );
    }
    let code = match &c.first_divergence {
        None => {
            println!("identical: every stage matches the recording");
            0
        }
        Some(d) => {
            println!("DIVERGED — first divergence: {d}");
            i32::from(a.check)
        }
    };
    if a.bless {
        let dest = &a.session;
        let partial = dest.with_extension("mcap.partial");
        std::fs::copy(&r.session, &partial)?;
        std::fs::rename(&partial, dest)?;
        println!("blessed: {} rewritten from this replay", dest.display());
        return Ok(0);
    }
    if a.work.is_none() {
        let _ = std::fs::remove_dir_all(&work);
    }
    Ok(code)
}
