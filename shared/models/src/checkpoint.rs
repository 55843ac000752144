//! Loading safetensors checkpoints by their official key names, with every problem reported at once.
//!
//! The model is built through a checking `VarBuilder` backend over the memory-mapped file: each tensor
//! the model asks for is looked up and its shape compared; missing and mis-shaped tensors are collected
//! (the model gets zeros so construction can go on), and afterwards tensors in the file that the model
//! never asked for are collected too. One error then lists every key with expected and found shapes.

use crate::{Error, Result};
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Tensor shapes by name.
pub type Shapes = HashMap<String, Vec<usize>>;

/// A checkpoint's tensor shapes by name.
pub fn shapes(file: &Path) -> Result<(Arc<MmapedSafetensors>, Shapes)> {
    // SAFETY: the file is mapped read-only; this process never writes it, and the project's tools
    // replace checkpoints by rename, never in place.
    let st = unsafe { MmapedSafetensors::new(file) }.map_err(|e| Error::Checkpoint {
        path: file.display().to_string(),
        problems: vec![e.to_string()],
    })?;
    let shapes = st
        .tensors()
        .into_iter()
        .map(|(k, v)| (k, v.shape().to_vec()))
        .collect();
    Ok((Arc::new(st), shapes))
}

#[derive(Default)]
struct Report {
    requested: BTreeSet<String>,
    problems: Vec<String>,
}

struct Checked {
    st: Arc<MmapedSafetensors>,
    report: Arc<Mutex<Report>>,
}

impl SimpleBackend for Checked {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut r = self.report.lock().expect("report lock");
        r.requested.insert(name.to_owned());
        match self.st.get(name) {
            Err(_) => {
                r.problems
                    .push(format!("missing {name}: expected {:?}", s.dims()));
                Tensor::zeros(s, dtype, dev)
            }
            Ok(view) if view.shape() != s.dims() => {
                r.problems.push(format!(
                    "{name}: expected {:?}, found {:?}",
                    s.dims(),
                    view.shape()
                ));
                Tensor::zeros(s, dtype, dev)
            }
            Ok(_) => self.st.load(name, dev)?.to_dtype(dtype),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.st.load(name, dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.st.get(name).is_ok()
    }
}

/// Builds a model with `build` from `file`, then checks that every tensor the model needs was present
/// with its shape and that no tensor under `prefixes` went unused (except those in `ignored`). Keys
/// outside `prefixes` are skipped (counted in the returned number).
pub fn load<M>(
    file: &Path,
    st: Arc<MmapedSafetensors>,
    prefixes: &[&str],
    ignored: &[&str],
    dtype: DType,
    build: impl FnOnce(VarBuilder) -> Result<M>,
) -> Result<(M, usize)> {
    let report = Arc::new(Mutex::new(Report::default()));
    let vb = VarBuilder::from_backend(
        Box::new(Checked {
            st: st.clone(),
            report: report.clone(),
        }),
        dtype,
        Device::Cpu,
    );
    let model = build(vb);
    let mut r = report.lock().expect("report lock");
    let mut skipped = 0;
    for (name, view) in st.tensors() {
        if r.requested.contains(&name) || ignored.contains(&name.as_str()) {
            continue;
        }
        if prefixes.iter().any(|p| name.starts_with(p)) {
            r.problems
                .push(format!("unexpected {name}: found {:?}", view.shape()));
        } else {
            skipped += 1;
        }
    }
    let model = model?;
    if !r.problems.is_empty() {
        r.problems.sort();
        return Err(Error::Checkpoint {
            path: file.display().to_string(),
            problems: std::mem::take(&mut r.problems),
        });
    }
    Ok((model, skipped))
}
