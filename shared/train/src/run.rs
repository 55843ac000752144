//! The training loop every job shares: schedule, clipping, AdamW, EMA, logging, validation,
//! checkpoints and `--resume`. A job supplies its parameters and a [`Task`] (the loss of one sample,
//! the validation pass, the description written beside exported weights); the loop owns the rest,
//! so resuming, the step-0 validation row and the checkpoint cadence behave the same for the teacher
//! VGGT and for TFPNet.

use crate::checkpoint::{self, Sidecar};
use crate::optim::{AdamW, AdamWConfig, Cosine, Ema, EmaConfig, clip_grad_norm};
use crate::runlog::{Row, RunLog};
use crate::{Error, Result, write_atomic};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `[optim]` of every job config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Updates in the whole run (the cosine schedule's length).
    pub steps: u64,
    /// Samples per update.
    pub batch: usize,
    pub peak_lr: f64,
    pub warmup_steps: u64,
    /// Clip the global gradient norm to this (0 = off).
    pub clip_grad_norm: f64,
    pub adamw: AdamWConfig,
    pub ema: EmaConfig,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            steps: 2000,
            batch: 1,
            peak_lr: 3e-4,
            warmup_steps: 100,
            clip_grad_norm: 1.0,
            adamw: AdamWConfig {
                weight_decay: 0.05,
                ..AdamWConfig::default()
            },
            ema: EmaConfig::default(),
        }
    }
}

/// `[log]` of every job config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Log a training row every n updates.
    pub every: u64,
    /// Validation loss every n updates (and at the start and the end).
    pub validate_every: u64,
    /// Validation samples (spread over the split, the same ones every time).
    pub validation_frames: usize,
    /// Checkpoint every n updates …
    pub checkpoint_every: u64,
    /// … or after this many minutes since the last one, whichever comes first.
    pub checkpoint_minutes: f64,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self {
            every: 10,
            validate_every: 250,
            validation_frames: 24,
            checkpoint_every: 250,
            checkpoint_minutes: 5.0,
        }
    }
}

/// Options of one invocation (not part of the job: resuming and stopping do not change the result;
/// where an `extend` happens shapes the schedule, and is recorded).
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Continue from the run directory's checkpoint.
    pub resume: bool,
    /// With `resume`: the config may lengthen `optim.steps` (its only difference from the
    /// checkpoint's), so a run — a finished one too — trains on; from the checkpoint's step the
    /// cosine follows the new length (the rate jumps to that schedule's), and the sidecar records
    /// the [`checkpoint::Extension`]. With an unchanged config, a plain resume.
    pub extend: bool,
    /// Stop (with a checkpoint) after this update, before `optim.steps` (tests, time-boxed runs).
    pub stop_after: Option<u64>,
}

/// Progress, for a bar.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub step: u64,
    pub total: u64,
    pub loss: f64,
    pub lr: f64,
    pub samples_per_s: f64,
}

/// How a run ended.
#[derive(Debug, Clone)]
pub struct Summary {
    pub step: u64,
    pub train_seconds: f64,
    pub samples: u64,
    pub last_val_loss: Option<f64>,
    /// The run's exported EMA weights (f32).
    pub weights: PathBuf,
}

/// What a job is, as the loop needs it.
pub struct Spec<'a> {
    /// The job name in configs and checkpoints.
    pub job: &'static str,
    pub seed: u64,
    /// The job config as the run used it (a resume must match it exactly).
    pub config_text: String,
    /// [`crate::data::hash_files`] of the training episodes.
    pub data_hash: String,
    pub optim: &'a OptimConfig,
    pub log: &'a LogConfig,
    /// Names of the per-sample terms [`Task::loss`] returns (metrics.csv columns).
    pub terms: &'a [&'a str],
    /// File name of the exported weights in the run directory.
    pub weights_file: &'a str,
}

impl<'a> Spec<'a> {
    /// A job's spec: the config text is `config` serialised (what `--resume` compares), the
    /// weights file the job's [`weights_file`].
    pub fn new(
        job: &'static str,
        config: &impl serde::Serialize,
        seed: u64,
        data_hash: String,
        optim: &'a OptimConfig,
        log: &'a LogConfig,
        terms: &'a [&'a str],
    ) -> Self {
        Self {
            job,
            seed,
            config_text: toml::to_string(config).expect("a job config serialises"),
            data_hash,
            optim,
            log,
            terms,
            weights_file: weights_file(job),
        }
    }
}

/// Builds a network on seeded initial weights ([`r3dp_nn::seeded_vars`]: candle's CPU generator
/// cannot be seeded); the network and its parameters by name, for the loop.
pub fn seeded_params<M, E>(
    seed: u64,
    new: impl FnOnce(VarBuilder<'static>) -> std::result::Result<M, E>,
) -> Result<(M, Vec<(String, Var)>)>
where
    Error: From<E>,
{
    let vm = VarMap::new();
    let net = new(r3dp_nn::seeded_vars(seed, &vm, DType::F32, &Device::Cpu))?;
    let params = vm
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    Ok((net, params))
}

/// Reads the description written beside exported weights (`<weights>.json`, see
/// [`Task::describe`]); `what` names the expected kind in the error.
pub fn read_description<T: serde::de::DeserializeOwned>(weights: &Path, what: &str) -> Result<T> {
    let path = weights.with_extension("json");
    let text = std::fs::read_to_string(&path).map_err(|e| Error::Checkpoint {
        path: path.clone(),
        why: format!("cannot read the weights' description: {e}"),
    })?;
    serde_json::from_str(&text).map_err(|e| Error::Checkpoint {
        path,
        why: format!("not a {what} weights description: {e}"),
    })
}

/// What every exported weights description (`<weights>.json`) records about the run that made
/// it, copied from the checkpoint's sidecar; flattened into each job's description, so the JSON
/// keys are the same as before it was shared.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Provenance {
    pub step: u64,
    pub samples: u64,
    pub train_seconds: f64,
    pub seed: u64,
    pub data_hash: String,
    pub code_version: String,
    pub config: String,
    /// The schedule's lengthenings (`--extend`), if any.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extensions: Vec<checkpoint::Extension>,
}

impl Provenance {
    /// The run's provenance at the checkpoint `side`.
    pub fn of(side: &Sidecar) -> Self {
        Self {
            step: side.step,
            samples: side.samples,
            train_seconds: side.train_seconds,
            seed: side.seed,
            data_hash: side.data_hash.clone(),
            code_version: side.code_version.clone(),
            config: side.config.clone(),
            extensions: side.extensions.clone(),
        }
    }
}

/// The job-specific half of training.
pub trait Task {
    /// The loss of training sample `draw` (update `step` uses draws `step·batch … +batch`), with its
    /// terms for the log.
    fn loss(&mut self, draw: u64) -> Result<(Tensor, Vec<f64>)>;
    /// The mean loss and terms of one update's draws. The default averages [`Task::loss`] draw by
    /// draw; a job whose network batches cheaply (the policies) computes the batch at once.
    fn batch_loss(&mut self, draws: std::ops::Range<u64>) -> Result<(Tensor, Vec<f64>)> {
        let b = (draws.end - draws.start).max(1) as f64;
        let mut loss_sum: Option<Tensor> = None;
        let mut terms: Vec<f64> = Vec::new();
        for draw in draws {
            let (l, t) = self.loss(draw)?;
            terms.resize(t.len().max(terms.len()), 0.0);
            for (a, x) in terms.iter_mut().zip(&t) {
                *a += x / b;
            }
            loss_sum = Some(match loss_sum {
                None => l,
                Some(s) => (s + l)?,
            });
        }
        let sum = loss_sum.ok_or_else(|| Error::Invalid("an update of no samples".into()))?;
        Ok(((sum / b)?, terms))
    }
    /// The validation loss and terms (raw weights, no augmentation), or `None` without a
    /// validation split.
    fn validate(&mut self) -> Result<Option<(f64, Vec<f64>)>>;
    /// Writes what the exported weights are beside them (`<weights>.json`).
    fn describe(&self, weights: &Path, side: &Sidecar) -> Result<()>;
}

/// `optim.steps` of the checkpoint's config and of `new`, when `new` differs from it in nothing
/// else; `None` when anything else differs (or a config does not parse).
fn steps_change(old: &str, new: &str) -> Option<(u64, u64)> {
    let strip = |text: &str| -> Option<(toml::Table, u64)> {
        let mut t: toml::Table = text.parse().ok()?;
        let optim = t.get_mut("optim")?.as_table_mut()?;
        let steps = optim.remove("steps")?.as_integer()?;
        Some((t, u64::try_from(steps).ok()?))
    };
    let ((a, from), (b, to)) = (strip(old)?, strip(new)?);
    (a == b).then_some((from, to))
}

/// The refusal of a resume whose config or episodes differ from the checkpoint's; `change`: what
/// [`steps_change`] found; `extending`: the config differs only by a lengthening `--extend`
/// accepted, so only the episodes block it.
fn mismatch(
    ckpt: &Path,
    old: &Sidecar,
    change: Option<(u64, u64)>,
    config_same: bool,
    data_hash: &str,
    extending: bool,
) -> Error {
    let same_data = old.data_hash == data_hash;
    let hint = match change {
        _ if extending => String::new(),
        Some((from, to)) if to > from && same_data => format!(
            "; only optim.steps differs ({from} → {to}): pass --extend with --resume to lengthen \
             the schedule"
        ),
        Some((from, to)) if to < from && same_data => format!(
            "; only optim.steps differs, and {to} would shorten the checkpoint's {from}, which \
             --extend refuses"
        ),
        _ => String::new(),
    };
    let (made, has, same) = if extending {
        (
            "this config's shorter schedule",
            "it lengthened (--extend)",
            "episodes",
        )
    } else if config_same {
        ("this config", "the same config", "config and episodes")
    } else {
        (
            "another config",
            "a different config",
            "config and episodes",
        )
    };
    Error::Checkpoint {
        path: ckpt.join(checkpoint::SIDECAR),
        why: format!(
            "was made with {made} (data {}); this run has {has} (data {data_hash}) — resume with \
             the same {same}, or start a new --out{hint}",
            old.data_hash,
        ),
    }
}

/// Trains (or resumes) `params` with `task` into `out`.
pub fn train(
    spec: &Spec,
    params: Vec<(String, Var)>,
    task: &mut dyn Task,
    out: &Path,
    opts: &RunOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<Summary> {
    let optim = spec.optim;
    let mut opt = AdamW::new(params, optim.adamw)?;
    let mut ema = Ema::new(opt.params(), optim.ema)?;
    let ckpt = out.join("checkpoint");
    let mut side = Sidecar {
        job: spec.job.into(),
        step: 0,
        seed: spec.seed,
        data_hash: spec.data_hash.clone(),
        code_version: checkpoint::code_version().into(),
        config: spec.config_text.clone(),
        train_seconds: 0.0,
        samples: 0,
        ema_updates: 0,
        tensor_bytes: 0,
        tensor_crc32: String::new(),
        extensions: Vec::new(),
    };
    if opts.resume {
        let loaded = checkpoint::load(&ckpt, spec.job)?;
        let old = &loaded.sidecar;
        let change = steps_change(&old.config, &spec.config_text);
        let extension = match change {
            Some((from, to)) if opts.extend && to > from => Some(checkpoint::Extension {
                at_step: old.step,
                from_steps: from,
                to_steps: to,
            }),
            _ => None,
        };
        let config_same = old.config == spec.config_text;
        if (!config_same && extension.is_none()) || old.data_hash != spec.data_hash {
            return Err(mismatch(
                &ckpt,
                old,
                change,
                config_same,
                &spec.data_hash,
                extension.is_some(),
            ));
        }
        if let (Some(_), Some(stop)) = (&extension, opts.stop_after)
            && stop <= old.step
        {
            return Err(Error::Checkpoint {
                path: ckpt.join(checkpoint::SIDECAR),
                why: format!(
                    "is at step {}: --stop-after {stop} would train nothing, so the schedule is \
                     not lengthened (nothing was written)",
                    old.step
                ),
            });
        }
        checkpoint::restore(&loaded, &mut opt, &mut ema)?;
        side = Sidecar {
            code_version: side.code_version,
            config: spec.config_text.clone(),
            ..loaded.sidecar.clone()
        };
        if let Some(e) = extension {
            side.extensions.push(e);
        }
    } else if ckpt.join(checkpoint::SIDECAR).exists() {
        return Err(Error::Checkpoint {
            path: ckpt,
            why: "exists: pass --resume to continue it, or choose another --out".into(),
        });
    }
    std::fs::create_dir_all(out).map_err(crate::io_err(out))?;
    write_atomic(&out.join("job.toml"), spec.config_text.as_bytes())?;
    let mut log = RunLog::new(out, spec.terms, opts.resume.then_some(side.step))?;
    let sched = Cosine {
        peak_lr: optim.peak_lr,
        warmup: optim.warmup_steps,
        total: optim.steps,
    };
    let end = opts.stop_after.map_or(optim.steps, |s| s.min(optim.steps));
    let weights = out.join(spec.weights_file);
    let mut last_ckpt = Instant::now();
    let mut window = (Instant::now(), 0u64);
    let n_terms = spec.terms.len();
    let mut acc = (0.0f64, vec![0.0; n_terms], 0u64, 0.0f64);
    let mut last_val = None;
    let save = |side: &Sidecar, opt: &AdamW, ema: &Ema, task: &dyn Task| -> Result<()> {
        checkpoint::save(&ckpt, side, opt, ema)?;
        checkpoint::export_weights(&weights, opt, ema, DType::F32)?;
        task.describe(&weights, side)
    };
    let val_row = |step: u64, lr: f64, (loss, terms): (f64, Vec<f64>)| Row {
        step,
        split: "val".into(),
        loss,
        lr,
        grad_norm: f64::NAN,
        samples_per_s: f64::NAN,
        terms,
    };
    // The starting point's validation row (random or initial weights), once per run.
    if side.step == 0
        && let Some(v) = task.validate()?
    {
        log.push(val_row(0, sched.lr(0), v))?;
    }
    while side.step < end {
        let t0 = Instant::now();
        let step = side.step;
        let lr = sched.lr(step);
        let b = optim.batch;
        let first = step * b as u64;
        let (loss, mut terms) = task.batch_loss(first..first + b as u64)?;
        terms.resize(n_terms, 0.0);
        let loss_v = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        if !loss_v.is_finite() {
            return Err(Error::Invalid(format!(
                "step {step}: the loss is {loss_v}; the last checkpoint in {} is intact",
                ckpt.display()
            )));
        }
        let mut grads = loss.backward()?;
        let gn = if optim.clip_grad_norm > 0.0 {
            clip_grad_norm(&mut grads, opt.params(), optim.clip_grad_norm)?
        } else {
            f64::NAN
        };
        opt.step(&grads, lr)?;
        drop(grads);
        ema.update(opt.params())?;
        side.step += 1;
        side.samples += b as u64;
        side.ema_updates = ema.updates();
        side.train_seconds += t0.elapsed().as_secs_f64();
        acc.0 += loss_v;
        for (a, x) in acc.1.iter_mut().zip(&terms) {
            *a += x;
        }
        acc.2 += 1;
        acc.3 += gn;
        window.1 += b as u64;
        let sps = window.1 as f64 / window.0.elapsed().as_secs_f64().max(1e-9);
        progress(Progress {
            step: side.step,
            total: optim.steps,
            loss: loss_v,
            lr,
            samples_per_s: sps,
        });
        if side.step.is_multiple_of(spec.log.every.max(1)) || side.step == end {
            let n = acc.2.max(1) as f64;
            log.push(Row {
                step: side.step,
                split: "train".into(),
                loss: acc.0 / n,
                lr,
                grad_norm: acc.3 / n,
                samples_per_s: sps,
                terms: acc.1.iter().map(|x| x / n).collect(),
            })?;
            acc = (0.0, vec![0.0; n_terms], 0, 0.0);
            window = (Instant::now(), 0);
        }
        let validate =
            side.step.is_multiple_of(spec.log.validate_every.max(1)) || side.step == optim.steps;
        if validate && let Some(v) = task.validate()? {
            last_val = Some(v.0);
            log.push(val_row(side.step, lr, v))?;
        }
        let due = side.step.is_multiple_of(spec.log.checkpoint_every.max(1))
            || last_ckpt.elapsed().as_secs_f64() >= 60.0 * spec.log.checkpoint_minutes;
        if due || side.step == end {
            save(&side, &opt, &ema, task)?;
            last_ckpt = Instant::now();
        }
    }
    if !weights.exists() {
        save(&side, &opt, &ema, task)?;
    }
    Ok(Summary {
        step: side.step,
        train_seconds: side.train_seconds,
        samples: side.samples,
        last_val_loss: last_val,
        weights,
    })
}

/// Sets every parameter from exported weights, by name; a missing tensor or a shape that differs
/// is an error naming it (a file of another preset must not half-load).
pub fn init_from(params: &[(String, Var)], path: &Path) -> Result<()> {
    let bad = |why: String| Error::Checkpoint {
        path: path.to_owned(),
        why,
    };
    let tensors = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .map_err(|e| bad(format!("cannot read the initial weights: {e}")))?;
    for (name, var) in params {
        let t = tensors
            .get(name)
            .ok_or_else(|| bad(format!("has no tensor {name} (model.init needs every one)")))?;
        if t.dims() != var.dims() {
            return Err(bad(format!(
                "{name} has shape {:?}, the model's is {:?} (another preset?)",
                t.dims(),
                var.dims()
            )));
        }
        var.set(&t.to_dtype(DType::F32)?)?;
    }
    Ok(())
}

/// The exported weights' file name in a run directory of `job`.
pub fn weights_file(job: &str) -> &'static str {
    match job {
        "vggt" => "teacher.safetensors",
        "tfpnet" => "tfpnet.safetensors",
        _ => "weights.safetensors",
    }
}

/// What [`export`] wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    pub job: String,
    pub step: u64,
    pub samples: u64,
    pub train_seconds: f64,
}

/// Writes a run's EMA weights (from its checkpoint) to `out` as `dtype`, with the run's weights
/// description (`.json`) beside them: the file to ship (f16 halves it; loaders read it as f32).
pub fn export(run: &Path, out: &Path, dtype: DType) -> Result<Exported> {
    let ckpt = run.join("checkpoint");
    let spath = ckpt.join(checkpoint::SIDECAR);
    let text = std::fs::read_to_string(&spath).map_err(|e| Error::Checkpoint {
        path: spath.clone(),
        why: format!("cannot read (is {} a run directory?): {e}", run.display()),
    })?;
    let side: Sidecar = serde_json::from_str(&text).map_err(|e| Error::Checkpoint {
        path: spath.clone(),
        why: format!("not a checkpoint sidecar: {e}"),
    })?;
    let loaded = checkpoint::load(&ckpt, &side.job)?;
    let ipath = run.join(weights_file(&side.job)).with_extension("json");
    let info = std::fs::read(&ipath).map_err(crate::io_err(&ipath))?;
    let step = serde_json::from_slice::<serde_json::Value>(&info)
        .ok()
        .and_then(|v| v.get("step").and_then(serde_json::Value::as_u64));
    if step != Some(loaded.sidecar.step) {
        return Err(Error::Checkpoint {
            path: ipath,
            why: format!(
                "describes step {step:?}, the checkpoint is at step {}",
                loaded.sidecar.step
            ),
        });
    }
    let mut tensors = std::collections::HashMap::new();
    for (k, t) in loaded.tensors() {
        if let Some(name) = k.strip_prefix("ema.") {
            tensors.insert(name.to_owned(), t.to_dtype(dtype)?);
        }
    }
    crate::save_tensors_atomic(&tensors, out)?;
    write_atomic(&out.with_extension("json"), &info)?;
    Ok(Exported {
        job: side.job,
        step: loaded.sidecar.step,
        samples: loaded.sidecar.samples,
        train_seconds: loaded.sidecar.train_seconds,
    })
}
