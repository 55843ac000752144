//! Checkpoints: one safetensors file (weights `model.*`, EMA `ema.*`, AdamW moments `adam.{m,v}.*`)
//! and a JSON sidecar that describes it (job, step, seed, data hash, code version, the job config,
//! and the size and CRC-32 of the tensor file).
//!
//! Both files are written through a temporary name and renamed, the sidecar last, so an interrupted
//! write leaves the previous checkpoint readable or is detected (size/CRC mismatch) — never loaded
//! half. Loading checks the job, every tensor's presence and shape, and refuses tensors the model
//! does not have, naming the file and the tensor.

use crate::optim::{AdamW, Ema};
use crate::{Error, Result, io_err, write_atomic};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The tensor file of a run directory's checkpoint.
pub const TENSORS: &str = "checkpoint.safetensors";
/// Its sidecar.
pub const SIDECAR: &str = "checkpoint.json";

/// What a checkpoint is.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    /// `vggt`, `tfpnet` or `policy`.
    pub job: String,
    /// Updates taken.
    pub step: u64,
    pub seed: u64,
    /// CRC-32 over the training episodes' names and bytes ([`crate::data::hash_files`]).
    pub data_hash: String,
    /// `git describe` of the build.
    pub code_version: String,
    /// The job config, as TOML, exactly as the run uses it now (an `--extend` replaces it; the
    /// earlier schedule lengths are in `extensions`).
    pub config: String,
    /// Wall time spent training so far, s (across resumes).
    pub train_seconds: f64,
    /// Samples seen so far.
    pub samples: u64,
    pub ema_updates: u64,
    pub tensor_bytes: u64,
    pub tensor_crc32: String,
    /// Each time `--extend` lengthened the schedule (absent in runs that never did).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extensions: Vec<Extension>,
}

/// One lengthening of a run's cosine schedule (`--resume --extend`): from the checkpoint at
/// `at_step`, the learning rate follows a schedule of `to_steps` instead of `from_steps`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Extension {
    pub at_step: u64,
    pub from_steps: u64,
    pub to_steps: u64,
}

/// The code version compiled in.
pub fn code_version() -> &'static str {
    env!("R3DP_GIT_REV")
}

fn bad(path: &Path, why: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_owned(),
        why: why.into(),
    }
}

/// Writes the checkpoint of `opt` (its parameters and moments) and `ema` into `dir`.
pub fn save(dir: &Path, sidecar: &Sidecar, opt: &AdamW, ema: &Ema) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    for (name, p) in opt.params() {
        tensors.insert(format!("model.{name}"), p.as_tensor().clone());
    }
    for (name, t) in ema.weights(opt.params()) {
        tensors.insert(format!("ema.{name}"), t.clone());
    }
    tensors.extend(opt.state());
    let path = dir.join(TENSORS);
    crate::save_tensors_atomic(&tensors, &path)?;
    let bytes = std::fs::read(&path).map_err(io_err(&path))?;
    let side = Sidecar {
        tensor_bytes: bytes.len() as u64,
        tensor_crc32: format!("{:08x}", crc32fast::hash(&bytes)),
        ..sidecar.clone()
    };
    let json = serde_json::to_vec_pretty(&side).expect("a sidecar serialises");
    write_atomic(&dir.join(SIDECAR), &json)
}

/// Reads a run directory's sidecar, checking that it belongs to `job`.
pub fn read_sidecar(dir: &Path, job: &str) -> Result<Sidecar> {
    let path = dir.join(SIDECAR);
    let text =
        std::fs::read_to_string(&path).map_err(|e| bad(&path, format!("cannot read: {e}")))?;
    let side: Sidecar = serde_json::from_str(&text)
        .map_err(|e| bad(&path, format!("not a checkpoint sidecar: {e}")))?;
    if side.job != job {
        return Err(bad(
            &path,
            format!("is a {:?} checkpoint, this is a {job:?} job", side.job),
        ));
    }
    Ok(side)
}

/// The tensors of a checkpoint, after checking them against the sidecar.
pub struct Loaded {
    pub sidecar: Sidecar,
    path: PathBuf,
    tensors: HashMap<String, Tensor>,
}

impl Loaded {
    /// Every tensor by its full key.
    pub fn tensors(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.tensors.iter().map(|(k, t)| (k.as_str(), t))
    }

    /// One tensor by its full key.
    pub fn get(&self, key: &str) -> Result<Tensor> {
        self.tensors
            .get(key)
            .cloned()
            .ok_or_else(|| bad(&self.path, format!("has no tensor {key}")))
    }
}

/// Reads and checks `dir`'s checkpoint for `job`.
pub fn load(dir: &Path, job: &str) -> Result<Loaded> {
    let sidecar = read_sidecar(dir, job)?;
    let path = dir.join(TENSORS);
    let bytes = std::fs::read(&path).map_err(|e| bad(&path, format!("cannot read: {e}")))?;
    let crc = format!("{:08x}", crc32fast::hash(&bytes));
    if bytes.len() as u64 != sidecar.tensor_bytes || crc != sidecar.tensor_crc32 {
        return Err(bad(
            &path,
            format!(
                "{} bytes with CRC-32 {crc}, its sidecar says {} bytes with {} (truncated, or an \
                 interrupted write)",
                bytes.len(),
                sidecar.tensor_bytes,
                sidecar.tensor_crc32
            ),
        ));
    }
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| bad(&path, format!("not a safetensors file: {e}")))?;
    Ok(Loaded {
        sidecar,
        path,
        tensors,
    })
}

/// Restores parameters, moments and EMA from `loaded`. Every parameter must be there with its
/// shape, and the checkpoint may hold no weight the model lacks.
pub fn restore(loaded: &Loaded, opt: &mut AdamW, ema: &mut Ema) -> Result<()> {
    let path = &loaded.path;
    let names: std::collections::HashSet<&str> =
        opt.params().iter().map(|(n, _)| n.as_str()).collect();
    let mut extra: Vec<&str> = loaded
        .tensors
        .keys()
        .filter_map(|k| k.strip_prefix("model."))
        .filter(|k| !names.contains(k))
        .collect();
    extra.sort_unstable();
    if let Some(k) = extra.first() {
        return Err(bad(
            path,
            format!(
                "has weight model.{k} that this model does not have ({} such; a different \
                 architecture?)",
                extra.len()
            ),
        ));
    }
    for (name, p) in opt.params() {
        let key = format!("model.{name}");
        let t = loaded.get(&key)?;
        if t.dims() != p.dims() || t.dtype() != p.dtype() {
            return Err(bad(
                path,
                format!(
                    "{key}: {:?} {:?}, the model expects {:?} {:?}",
                    t.dtype(),
                    t.dims(),
                    p.dtype(),
                    p.dims()
                ),
            ));
        }
    }
    let get = |k: &str| loaded.get(k);
    let wrap = |e: Error| match e {
        Error::Invalid(why) => bad(path, why),
        e => e,
    };
    opt.load_state(&get, loaded.sidecar.step).map_err(wrap)?;
    ema.load_state(opt.params(), &get, loaded.sidecar.ema_updates)
        .map_err(wrap)?;
    // Weights last: nothing is changed unless everything checked out.
    for (name, p) in opt.params() {
        p.set(&loaded.get(&format!("model.{name}"))?)?;
    }
    Ok(())
}

/// Writes the EMA weights alone, under the model's own key names, as `dtype` (the file the
/// services and `r3dp eval` load).
pub fn export_weights(path: &Path, opt: &AdamW, ema: &Ema, dtype: DType) -> Result<()> {
    let mut tensors = HashMap::new();
    for (name, t) in ema.weights(opt.params()) {
        tensors.insert(name.to_owned(), t.to_dtype(dtype)?);
    }
    crate::save_tensors_atomic(&tensors, path)
}
