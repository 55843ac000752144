//! What several benchmarks share: the thread count candle runs on, and running a Python peer script.

use anyhow::{Context, Result, ensure};
use std::ffi::OsStr;
use std::path::Path;

/// Sets the thread count candle (rayon) will use. Call before any other thread or candle operation:
/// both read it once, at their first use.
pub fn set_threads(n: usize) {
    // SAFETY: called first thing in a benchmark's `run`, while the process has one thread.
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        std::env::set_var("CANDLE_NUM_THREADS", n.to_string());
    }
}

/// Runs `python script args…` and parses the one JSON object it prints; a missing interpreter, a
/// failed run or other output is an error naming the script (and where to set Python up).
pub fn python_json<I, S>(python: &Path, script: &Path, args: I) -> Result<serde_json::Value>
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let out = std::process::Command::new(python)
        .arg(script)
        .args(args)
        .output()
        .with_context(|| {
            format!(
                "running {} {} (set it up as perf/pytorch/README.md says)",
                python.display(),
                script.display()
            )
        })?;
    ensure!(
        out.status.success(),
        "{} failed: {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .with_context(|| format!("{} printed no JSON", script.display()))
}

/// A seeded standard-normal f32 tensor of `shape` on the CPU (benchmark inputs and weights).
pub fn randn(seed: u64, shape: &[usize]) -> Result<candle_core::Tensor> {
    let n = shape.iter().product();
    Ok(candle_core::Tensor::from_vec(
        r3dp_nn::init::randn_f32(seed, n),
        shape,
        &candle_core::Device::Cpu,
    )?)
}
