//! `r3dp train <job>` and `r3dp eval <job>`: thin wrappers over `r3dp-train`.

use anyhow::{Context, Result, bail};
use r3dp_models::policy::Variant;
use r3dp_sim::Task;
use r3dp_train::closed_loop;
use r3dp_train::policy::{self, PolicyJob, PolicyNet};
use r3dp_train::teacher::{self, RunOptions, VggtJob};
use r3dp_train::tfpnet::{self, TfpnetJob};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct TrainArgs {
    /// The job config (`configs/train/<job>.toml`; every key commented there).
    #[arg(long)]
    config: PathBuf,
    #[command(flatten)]
    run: RunFlags,
}

// The run-directory flags every trainer takes (a `//` comment: clap would make a doc comment the
// `about` of any subcommand that has none of its own).
#[derive(clap::Args)]
pub struct RunFlags {
    /// Run directory: checkpoint/, the exported weights (+ .json), metrics.csv, loss.svg, job.toml.
    /// Default: runs/train/<job> (policies: runs/train/policy-<variant>-<task>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue from the run directory's checkpoint (same config and episodes), bit for bit.
    #[arg(long)]
    resume: bool,
    /// With --resume: the config may lengthen `optim.steps` (and differ in nothing else), so the
    /// run — a finished one too — trains on; from the checkpoint the cosine schedule follows the
    /// new length (the rate jumps to the new cosine's), recorded in checkpoint.json and in the
    /// weights' .json.
    #[arg(long, requires = "resume")]
    extend: bool,
    /// Stop after this update (with a checkpoint), before the config's step count.
    #[arg(long)]
    stop_after: Option<u64>,
    /// No progress bar (for logs and CI).
    #[arg(long)]
    no_progress: bool,
}

impl RunFlags {
    /// `--out`, or `runs/train/<job>`.
    fn out_dir(&self, job: &str) -> PathBuf {
        self.out
            .clone()
            .unwrap_or_else(|| Path::new("runs/train").join(job))
    }

    fn options(&self) -> RunOptions {
        RunOptions {
            resume: self.resume,
            extend: self.extend,
            stop_after: self.stop_after,
        }
    }
}

/// Reads and parses the job config; `None` (the error printed) when the config is invalid, which
/// the command turns into exit code 2. An unreadable file is an error.
fn read_job<J>(
    config: &Path,
    parse: impl FnOnce(&Path, &str) -> r3dp_train::Result<J>,
) -> Result<Option<J>> {
    let text =
        std::fs::read_to_string(config).with_context(|| format!("reading {}", config.display()))?;
    match parse(config, &text) {
        Ok(j) => Ok(Some(j)),
        Err(e) => {
            eprintln!("error: {e}");
            Ok(None)
        }
    }
}

/// Sets the kernel threads before any candle or rayon work (both read `RAYON_NUM_THREADS` once).
fn set_threads(n: usize) {
    if n > 0 {
        // SAFETY: called first thing in the command, before this process starts any thread.
        unsafe {
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
            std::env::set_var("CANDLE_NUM_THREADS", n.to_string());
        }
    }
}

/// `r3dp train vggt`. Returns the exit code (2: bad config).
pub fn train_vggt(a: TrainArgs) -> Result<i32> {
    let Some(job) = read_job(&a.config, VggtJob::parse)? else {
        return Ok(2);
    };
    set_threads(job.threads);
    let out = a.run.out_dir("vggt");
    let bar = bar("vggt", job.optim.steps, a.run.no_progress);
    let summary = teacher::train(&job, &out, &a.run.options(), &mut |p| tick(&bar, p))?;
    bar.finish();
    report("vggt", &summary);
    Ok(0)
}

#[derive(clap::Args)]
pub struct TrainPolicyArgs {
    /// Which row of the paper's ablation table: dp-single, dp-multi, dp-vggt, dp-vggt-mvff, r3dp.
    #[arg(long)]
    variant: String,
    /// The task the demonstrations are of: pick-place, stack-blocks, handover.
    #[arg(long)]
    task: String,
    /// Everything else (`configs/train/policy.toml`, every key commented there); `variant` and
    /// `task` in it are overridden by the flags.
    #[arg(long, default_value = "configs/train/policy.toml")]
    config: PathBuf,
    #[command(flatten)]
    run: RunFlags,
}

/// `r3dp train policy`. Returns the exit code (2: bad config or flags).
pub fn train_policy(a: TrainPolicyArgs) -> Result<i32> {
    let Some(mut job) = read_job(&a.config, PolicyJob::parse)? else {
        return Ok(2);
    };
    let flags = (|| -> r3dp_train::Result<()> {
        job.variant = Variant::parse(&a.variant)?;
        job.task = Task::parse(&a.task)?;
        job.check(&a.config)
    })();
    if let Err(e) = flags {
        eprintln!("error: {e}");
        return Ok(2);
    }
    set_threads(job.threads);
    let name = format!("policy-{}-{}", job.variant.name(), job.task.name());
    let out = a.run.out_dir(&name);
    let mut on_features = |done: usize, total: usize, computed: bool| {
        if computed && !a.run.no_progress {
            eprint!("\r3-D features: {done}/{total} episodes");
        }
    };
    let bar = bar(&name, job.optim.steps, a.run.no_progress);
    let summary = policy::train(&job, &out, &a.run.options(), &mut on_features, &mut |p| {
        tick(&bar, p)
    })?;
    bar.finish();
    report(&name, &summary);
    Ok(0)
}

#[derive(clap::Args)]
pub struct EvalPolicyArgs {
    /// Exported policy weights (`<run>/weights.safetensors` or a shipped file, with its `.json`).
    /// With --live: the bundle to run, instead of the config's (its teacher and TFPNet beside it).
    #[arg(long, required_unless_present = "live")]
    checkpoint: Option<PathBuf>,
    /// The task to run (the policy's own).
    #[arg(long, required_unless_present = "live")]
    task: Option<String>,
    /// Closed-loop episodes.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// The first episode seed (the seeds must not overlap the training episodes'; with --live:
    /// instead of the config's `camera.sim_seed`).
    #[arg(long, required_unless_present = "live")]
    seed_start: Option<u64>,
    /// R3DP: policy inferences per key frame (default: the τ it was trained with; with --live:
    /// the config's).
    #[arg(long)]
    tau: Option<u64>,
    /// Steps of each 8-step chunk executed before the next observation (default: all 8, as the
    /// policies are trained; with --live: the config's `n_action_steps`); fewer re-observe sooner.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=8))]
    action_steps: Option<u64>,
    /// Write eval_info.json, the table (eval.md) and the GIF here (with --live: the run's output
    /// folder, overriding the config's `out`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Episodes in the GIF (0: none).
    #[arg(long, default_value_t = 2)]
    gif_episodes: usize,
    /// Kernel threads (0 = every core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Through the five services instead of in process: a pipeline config with a bundle (e.g.
    /// configs/default.toml), run until `--episodes` have finished; the episodes' seeds are
    /// `--seed-start` (or the config's `sim_seed`) onwards. Prints the success rate next to the latency table.
    #[arg(long, conflicts_with = "task")]
    live: Option<PathBuf>,
    /// With --live: the mode, overriding the config's (`lockstep`: deterministic, simulated time).
    #[arg(long, value_enum, requires = "live")]
    mode: Option<r3dp_settings::Mode>,
    /// With --live: the iceoryx2 namespace, overriding the config's (two runs at once need two).
    #[arg(long, requires = "live")]
    namespace: Option<String>,
}

/// `r3dp eval policy`. Returns the exit code (2: bad flags or seeds).
pub fn eval_policy(a: EvalPolicyArgs) -> Result<i32> {
    if let Some(config) = &a.live {
        return crate::up_cmd::eval_live(
            config,
            a.episodes as u64,
            crate::up_cmd::LiveOverrides {
                settings: r3dp_settings::Overrides {
                    namespace: a.namespace.clone(),
                    mode: a.mode,
                    tau: a.tau,
                    n_action_steps: a.action_steps.map(|n| n as u32),
                    out: a.out.clone(),
                    ..Default::default()
                },
                bundle: a.checkpoint.clone(),
                seed_start: a.seed_start,
            },
        );
    }
    let (Some(checkpoint), Some(task), Some(seed_start)) = (&a.checkpoint, &a.task, a.seed_start)
    else {
        eprintln!("error: --checkpoint, --task and --seed-start are needed without --live");
        return Ok(2);
    };
    set_threads(a.threads);
    let task = match Task::parse(task) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(2);
        }
    };
    let net = PolicyNet::load(checkpoint)?;
    let opts = closed_loop::EvalOptions {
        task,
        episodes: a.episodes,
        seed_start,
        tau: a.tau,
        action_steps: a.action_steps.map(|n| n as usize),
        gif: a
            .out
            .as_ref()
            .filter(|_| a.gif_episodes > 0)
            .map(|d| d.join("rollout.gif")),
        gif_episodes: a.gif_episodes,
    };
    if let Err(e) = closed_loop::check_seeds(&net, &opts) {
        eprintln!("error: {e}");
        return Ok(2);
    }
    let info = closed_loop::evaluate(checkpoint, &net, &opts, &mut |d, n, r| {
        eprint!(
            "\repisode {d}/{n}: seed {} {} in {} steps   ",
            r.seed,
            if r.success { "success" } else { "failure" },
            r.steps
        );
    })?;
    eprintln!();
    let md = format!(
        "`r3dp eval policy --checkpoint {} --task {} --episodes {} --seed-start {}{}`\n\n{}",
        checkpoint.display(),
        task,
        a.episodes,
        seed_start,
        a.tau.map_or(String::new(), |t| format!(" --tau {t}"))
            + &a.action_steps
                .map_or(String::new(), |n| format!(" --action-steps {n}")),
        closed_loop::markdown(&info)
    );
    print!("{md}");
    if let Some(out) = &a.out {
        r3dp_train::write_atomic(&out.join("eval.md"), md.as_bytes())?;
        r3dp_train::write_atomic(
            &out.join("eval_info.json"),
            &serde_json::to_vec_pretty(&info)?,
        )?;
    }
    Ok(0)
}

fn bar(job: &str, steps: u64, hidden: bool) -> indicatif::ProgressBar {
    let bar = if hidden {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(steps)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{job} [{{bar:30}}] {{pos}}/{{len}} {{msg}} {{elapsed}} (eta {{eta}})"
        ))
        .expect("static template")
        .progress_chars("=> "),
    );
    bar
}

fn tick(bar: &indicatif::ProgressBar, p: r3dp_train::run::Progress) {
    bar.set_position(p.step);
    bar.set_message(format!(
        "loss {:.4} lr {:.2e} {:.2} samples/s",
        p.loss, p.lr, p.samples_per_s
    ));
}

fn report(job: &str, summary: &r3dp_train::run::Summary) {
    println!(
        "{job}: step {} ({} samples, {:.0} s of training, {:.3} samples/s){}; weights {}",
        summary.step,
        summary.samples,
        summary.train_seconds,
        summary.samples as f64 / summary.train_seconds.max(1e-9),
        summary
            .last_val_loss
            .map_or(String::new(), |l| format!(", validation loss {l:.4}")),
        summary.weights.display()
    );
}

/// `r3dp train tfpnet`. Returns the exit code (2: bad config).
pub fn train_tfpnet(a: TrainArgs) -> Result<i32> {
    let Some(job) = read_job(&a.config, TfpnetJob::parse)? else {
        return Ok(2);
    };
    set_threads(job.threads);
    let out = a.run.out_dir("tfpnet");
    let mut on_cache = |done: usize, total: usize, computed: bool| {
        if computed && !a.run.no_progress {
            eprint!("\rteacher features: {done}/{total} episodes");
        }
    };
    let bar = bar("tfpnet", job.optim.steps, a.run.no_progress);
    let summary = tfpnet::train(&job, &out, &a.run.options(), &mut on_cache, &mut |p| {
        tick(&bar, p)
    })?;
    bar.finish();
    report("tfpnet", &summary);
    Ok(0)
}

#[derive(clap::Args)]
pub struct EvalVggtArgs {
    /// Exported teacher weights (`<run>/teacher.safetensors`, with its `.json`).
    #[arg(long)]
    weights: PathBuf,
    /// Held-out episodes (seeds the training never saw).
    #[arg(long)]
    episodes: PathBuf,
    /// The training episodes, for the per-pixel-mean baseline.
    #[arg(long)]
    train_episodes: PathBuf,
    /// Every n-th frame of each held-out episode.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Write depth pictures (RGB | rendered | predicted | per-pixel mean) here.
    #[arg(long)]
    png: Option<PathBuf>,
    /// How many pictures.
    #[arg(long, default_value_t = 6)]
    pictures: usize,
    /// Also write the table (Markdown) and the numbers (JSON, `.json` beside it) here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Kernel threads (0 = every core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

/// `r3dp eval vggt`.
pub fn eval_vggt(a: EvalVggtArgs) -> Result<()> {
    set_threads(a.threads);
    let train = r3dp_train::data::list_episodes(&a.train_episodes)?;
    let eval = r3dp_train::data::list_episodes(&a.episodes)?;
    let overlap: Vec<&Path> = eval
        .iter()
        .filter(|e| train.iter().any(|t| t.file_name() == e.file_name()))
        .map(|p| p.as_path())
        .collect();
    if let Some(p) = overlap.first() {
        bail!(
            "{} is in both the training and the evaluation episodes ({} such); evaluate on seeds \
             the training never saw",
            p.display(),
            overlap.len()
        );
    }
    let png = a.png.as_deref().map(|d| (d, a.pictures));
    let report = teacher::evaluate(&a.weights, &train, &eval, a.stride, png)?;
    let md = format!(
        "`r3dp eval vggt --weights {} --episodes {} --train-episodes {} --stride {}`\n\n{}",
        a.weights.display(),
        a.episodes.display(),
        a.train_episodes.display(),
        a.stride,
        teacher::markdown(&report)
    );
    print!("{md}");
    if let Some(out) = &a.out {
        r3dp_train::write_atomic(out, md.as_bytes())?;
        r3dp_train::write_atomic(
            &out.with_extension("json"),
            &serde_json::to_vec_pretty(&report)?,
        )?;
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct EvalTfpnetArgs {
    /// Exported TFPNet weights (with their `.json`).
    #[arg(long)]
    weights: PathBuf,
    /// The teacher whose S3DF is the target (default: the one in the weights' `.json`).
    #[arg(long)]
    teacher: Option<PathBuf>,
    /// Held-out episodes (seeds the training never saw).
    #[arg(long)]
    episodes: PathBuf,
    /// The teacher-feature cache.
    #[arg(long, default_value = "runs/cache/s3df")]
    cache: PathBuf,
    /// Gaps g = 1 … this (one hop from a true S3DF).
    #[arg(long, default_value_t = 8)]
    max_gap: usize,
    /// Roll-out lengths n = 1 … this (as far as the episodes reach).
    #[arg(long, default_value_t = 32)]
    max_rollout: usize,
    /// Decode depth for every n-th key frame (the DPT head dominates the cost).
    #[arg(long, default_value_t = 4)]
    depth_stride: usize,
    /// Write the Fig. 4 pictures (RGB | teacher | TFPNet | rendered depth, gaps 1, 4, 8) here.
    #[arg(long)]
    png: Option<PathBuf>,
    /// How many episodes get pictures.
    #[arg(long, default_value_t = 2)]
    pictures: usize,
    /// Also write the tables (Markdown) and the numbers (JSON, `.json` beside it) here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Kernel threads (0 = every core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

/// `r3dp eval tfpnet`.
pub fn eval_tfpnet(a: EvalTfpnetArgs) -> Result<()> {
    set_threads(a.threads);
    let (_, info) = tfpnet::load_weights(&a.weights)?;
    let teacher = a.teacher.clone().unwrap_or_else(|| info.teacher.clone());
    let eval = r3dp_train::data::list_episodes(&a.episodes)?;
    let opts = tfpnet::EvalOptions {
        max_gap: a.max_gap,
        max_rollout: a.max_rollout,
        depth_stride: a.depth_stride,
        depth_gaps: vec![1, 4, 8],
        png: a.png.clone().map(|d| (d, a.pictures)),
    };
    let report = tfpnet::evaluate(&a.weights, &teacher, &eval, &a.cache, &opts, &mut |d, n| {
        eprint!("\r{d}/{n} episodes");
    })?;
    eprintln!();
    let md = format!(
        "`r3dp eval tfpnet --weights {} --teacher {} --episodes {}`\n\n{}",
        a.weights.display(),
        teacher.display(),
        a.episodes.display(),
        tfpnet::markdown(&report)
    );
    print!("{md}");
    if let Some(out) = &a.out {
        r3dp_train::write_atomic(out, md.as_bytes())?;
        r3dp_train::write_atomic(
            &out.with_extension("json"),
            &serde_json::to_vec_pretty(&report)?,
        )?;
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct ExportArgs {
    /// The run directory (`r3dp train vggt --out`).
    #[arg(long)]
    run: PathBuf,
    /// The weights file to write (its `.json` description beside it).
    #[arg(long)]
    out: PathBuf,
    /// Store as f16 (half the size; loaded as f32).
    #[arg(long)]
    f16: bool,
}

/// `r3dp train export`: a run's EMA weights as the file to ship.
pub fn export(a: ExportArgs) -> Result<()> {
    let dtype = if a.f16 {
        candle_core::DType::F16
    } else {
        candle_core::DType::F32
    };
    let info = r3dp_train::run::export(&a.run, &a.out, dtype)?;
    println!(
        "{}: {} EMA weights of step {} ({} samples, {:.0} s of training) as {dtype:?}",
        a.out.display(),
        info.job,
        info.step,
        info.samples,
        info.train_seconds
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct CompareArgs {
    /// The first run's episodes: a live run's `episodes.json` or `r3dp eval policy`'s
    /// `eval_info.json`.
    a: PathBuf,
    /// The second run's, on the same seeds.
    b: PathBuf,
    /// Exit 1 unless every seed is in both runs with the same success and steps (a regression
    /// guard: e.g. lockstep against in process).
    #[arg(long)]
    identical: bool,
}

/// `r3dp eval compare A B`: two runs' episodes paired by seed — agreement, the first difference and
/// the exact McNemar test; exit 1 with `--identical` when they differ.
pub fn eval_compare(a: CompareArgs) -> Result<i32> {
    let read = |p: &Path| -> Result<Vec<r3dp_telemetry::episodes::EpisodeOutcome>> {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        r3dp_telemetry::episodes::parse_outcomes(&text)
            .map_err(|why| anyhow::anyhow!("{}: {why}", p.display()))
    };
    let (x, y) = (read(&a.a)?, read(&a.b)?);
    let p = r3dp_telemetry::episodes::pair(&x, &y);
    println!("{} vs {}: {p}", a.a.display(), a.b.display());
    if p.n == 0 {
        bail!(
            "{} and {} share no seed: compare runs on the same seeds",
            a.a.display(),
            a.b.display()
        );
    }
    let same = p.identical == p.n && p.unpaired == 0;
    Ok(if a.identical && !same { 1 } else { 0 })
}
