//! Training toolkit for the R3DP networks, written once for every job (`r3dp train vggt|…`).
//!
//! - [`optim`]: AdamW with decoupled weight decay, cosine schedule with linear warm-up, clipping by
//!   global norm, Diffusion Policy's power-law EMA — each checked against hand-computed steps;
//! - [`checkpoint`]: safetensors (weights, EMA, optimizer moments) plus a JSON sidecar (job, step,
//!   seed, data hash, code version, the job config), written atomically; a resumed run continues
//!   bit for bit;
//! - [`run`]: the loop every job shares (schedule, clipping, EMA, validation, checkpoints, resume);
//! - [`runlog`]: a CSV of every logged step and an SVG of the train / validation loss curves;
//! - [`data`]: the simulator's MCAP episodes as datasets, split by episode seed, with seeded
//!   shuffling and colour jitter;
//! - [`teacher`]: the slow system's teacher, VGGT trained on rendered depth and point maps, and its
//!   evaluation against the per-pixel-mean and random-weight baselines;
//! - [`tfpnet`]: the fast system, TFPNet distilled from the frozen teacher over roll-outs, with a
//!   teacher-feature cache, and its evaluation against reusing the key frame's S3DF.
//!
//! - [`policy`]: the five policies of the paper's ablation table, trained by behaviour cloning with
//!   Diffusion Policy's recipe; [`features`]: their frozen 3-D tokens (teacher, or teacher + TFPNet
//!   on the fast–slow schedule), cached; [`closed_loop`]: success rates in the simulator.
//!
//! Determinism: every random draw comes from a ChaCha stream keyed by (job seed, purpose, step or
//! epoch), so a run's batches and augmentations do not depend on where it was resumed.

pub mod checkpoint;
pub mod closed_loop;
pub mod data;
pub mod features;
pub mod optim;
pub mod policy;
pub mod run;
pub mod runlog;
pub mod teacher;
pub mod tfpnet;

use std::path::PathBuf;

/// What can go wrong in training, named with the file, tensor or key at fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Model(#[from] r3dp_models::Error),
    #[error(transparent)]
    Sim(#[from] r3dp_sim::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {why}")]
    Config { path: PathBuf, why: String },
    #[error("checkpoint {path}: {why}; nothing was overwritten")]
    Checkpoint { path: PathBuf, why: String },
    #[error("dataset {path}: {why}")]
    Data { path: PathBuf, why: String },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_owned(),
        source,
    }
}

/// Writes `bytes` to `path` through `path.partial` and a rename, so a reader never sees half a file.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, path).map_err(io_err(path))
    })();
    // A full disk leaves no half-written `.partial` behind.
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Writes `tensors` as safetensors to `path` through `path.partial` and a rename.
pub fn save_tensors_atomic(
    tensors: &std::collections::HashMap<String, candle_core::Tensor>,
    path: &std::path::Path,
) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    // The mode of a file created here as any other (0666 less the umask): safetensors 0.8 writes
    // through a `tempfile`, whose files are 0600, so weights meant to be shipped, copied into a
    // container or read by another user's service would otherwise be private to their writer.
    // (A `.partial` left by a crash keeps its mode through `File::create`: gone first.)
    let _ = std::fs::remove_file(&tmp);
    let saved = std::fs::File::create(&tmp)
        .and_then(|f| f.metadata())
        .map_err(io_err(&tmp))
        .and_then(|probe| {
            candle_core::safetensors::save(tensors, &tmp).map_err(|e| {
                Error::Invalid(format!("{}: cannot write the tensors: {e}", tmp.display()))
            })?;
            std::fs::set_permissions(&tmp, probe.permissions()).map_err(io_err(&tmp))
        })
        .and_then(|()| std::fs::rename(&tmp, path).map_err(io_err(path)));
    // A full disk leaves no half-written `.partial` behind.
    if saved.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    saved
}

/// A ChaCha stream for one purpose of one run: independent of every other stream of the run.
pub fn stream(seed: u64, purpose: &str, index: u64) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&index.to_le_bytes());
    let h = crc32fast::hash(purpose.as_bytes());
    key[16..20].copy_from_slice(&h.to_le_bytes());
    rand_chacha::ChaCha8Rng::from_seed(key)
}
