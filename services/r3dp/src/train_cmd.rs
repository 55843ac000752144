//! `r3dp train <job>` and `r3dp eval <job>`: thin wrappers over `r3dp-train`.

use anyhow::{Context, Result, bail};
use r3dp_train::teacher::{self, RunOptions, VggtJob};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct TrainArgs {
    /// The job config (`configs/train/<job>.toml`; every key commented there).
    #[arg(long)]
    config: PathBuf,
    /// Run directory: checkpoint/, teacher.safetensors (+ .json), metrics.csv, loss.svg, job.toml.
    /// Default: runs/train/<job>.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue from the run directory's checkpoint (same config and episodes), bit for bit.
    #[arg(long)]
    resume: bool,
    /// Stop after this update (with a checkpoint), before the config's step count.
    #[arg(long)]
    stop_after: Option<u64>,
    /// No progress bar (for logs and CI).
    #[arg(long)]
    no_progress: bool,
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
    let text = std::fs::read_to_string(&a.config)
        .with_context(|| format!("reading {}", a.config.display()))?;
    let job = match VggtJob::parse(&a.config, &text) {
        Ok(j) => j,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(2);
        }
    };
    set_threads(job.threads);
    let out = a.out.unwrap_or_else(|| PathBuf::from("runs/train/vggt"));
    let bar = if a.no_progress {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(job.optim.steps)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "vggt [{bar:30}] {pos}/{len} {msg} {elapsed} (eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    let opts = RunOptions {
        resume: a.resume,
        stop_after: a.stop_after,
    };
    let summary = teacher::train(&job, &out, &opts, &mut |p| {
        bar.set_position(p.step);
        bar.set_message(format!(
            "loss {:.4} lr {:.2e} {:.2} samples/s",
            p.loss, p.lr, p.samples_per_s
        ));
    })?;
    bar.finish();
    println!(
        "vggt: step {} ({} samples, {:.0} s of training, {:.3} samples/s){}; weights {}",
        summary.step,
        summary.samples,
        summary.train_seconds,
        summary.samples as f64 / summary.train_seconds.max(1e-9),
        summary
            .last_val_loss
            .map_or(String::new(), |l| format!(", validation loss {l:.4}")),
        summary.weights.display()
    );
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
    let info = teacher::export(&a.run, &a.out, dtype)?;
    println!(
        "{}: EMA weights of step {} ({} samples, {:.0} s of training) as {dtype:?}",
        a.out.display(),
        info.step,
        info.samples,
        info.train_seconds
    );
    Ok(())
}
