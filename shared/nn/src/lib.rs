//! Layers for the R3DP models, built on candle 0.11.1 so that their gradients are right.
//!
//! candle 0.11.1 silently drops the gradients of its fused LayerNorm, `softmax_last_dim` and RoPE
//! kernels, computes a wrong `conv1d` weight gradient for batch > 1, and has no `conv_transpose1d`
//! backward (see `candle-notes.md`). This crate gives each of those a version whose gradient is
//! correct — and uses the fast fused kernel when no gradient is being tracked, so inference pays
//! nothing for it:
//!
//! - [`ops`]: `layer_norm`, `softmax_last_dim`, `rope2d` (VGGT/CroCo-style 2-D rotary embedding);
//! - [`conv`]: `conv2d` and `conv1d` (im2col + one gemm; col2im knows the input size, so odd sizes
//!   under a stride train), `conv_transpose1d` (as a 2-D transpose conv), `max_pool2d` (max over
//!   shifted views);
//! - [`norm`]: GroupNorm with a fused forward and an analytic backward (candle-nn's composition
//!   costs some twenty passes in its backward);
//! - [`init`]: a seeded [`candle_nn::VarBuilder`] backend (candle's CPU RNG cannot be seeded), each
//!   tensor drawn from a stream keyed by its name, so the init does not depend on construction order;
//! - [`gradcheck`]: the central-difference gradient check that the tests run on every layer.

pub mod conv;
mod cpu;
pub mod gradcheck;
pub mod init;
pub mod norm;
pub mod ops;

pub use init::{seeded_var_builder, seeded_vars};

use std::cell::Cell;

/// Which kernels conv2d, GroupNorm and the stem's max pool run, in training and in inference, and
/// GELU in f32 inference (LayerNorm, softmax and RoPE always take candle's fused kernels in
/// inference).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// This crate's (the default): im2col convolutions, a fused GroupNorm and a one-pass max pool,
    /// each with its own backward; their forwards serve inference too (faster than candle's
    /// built-ins, equal to f32 rounding), beside a vectorisable f32 GELU (within 1e-6 of erf's).
    R3dp,
    /// candle's built-in conv2d and candle-nn's GroupNorm composition under autograd, as the
    /// project trained and ran before — kept so `r3dp-perf train-step` and `r3dp-perf peer`
    /// measure before and after in one run, and the tests compare the two.
    Candle,
}

impl Kernels {
    /// The benchmark's label.
    pub fn name(self) -> &'static str {
        match self {
            Self::R3dp => "r3dp",
            Self::Candle => "candle",
        }
    }
}

/// Makes glibc's malloc keep freed tensor buffers for reuse instead of handing them back to the
/// kernel, and returns whether it did.
///
/// Every candle op allocates its output. glibc serves blocks above its mmap threshold (128 KiB at
/// first, raised only as far as the largest block freed so far) with a fresh `mmap` and unmaps
/// them on `free`, and trims the heap top beyond 128 KiB; so a training step of the policy
/// page-faulted in most of its activations and gradients anew on every op, zeroed by the kernel
/// under the process's memory lock — about 8 % of a one-thread step's samples were in the page
/// fault path, and with two threads contending for that lock the step ran 1.2–1.4× slower
/// (`perf/RESULTS.md`, #44). Raising the mmap threshold to glibc's maximum (32 MiB: every
/// activation of the policy and the VGGT step lies below it) and the trim threshold to 1 GiB lets
/// freed blocks be reused. The cost is that resident memory stays near its peak instead of
/// falling between steps. Set `R3DP_KEEP_FREED_MEMORY=0` to keep glibc's defaults (the
/// benchmark's "before"). Call it first thing in `main`; elsewhere than glibc it does nothing.
pub fn retain_freed_memory() -> bool {
    if std::env::var("R3DP_KEEP_FREED_MEMORY").is_ok_and(|v| v == "0") {
        return false;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets allocator parameters; both values are in glibc's range
        // (M_MMAP_THRESHOLD ≤ HEAP_MAX_SIZE / 2 = 32 MiB on 64-bit).
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

thread_local! {
    static KERNELS: Cell<Kernels> = const { Cell::new(Kernels::R3dp) };
}

/// Selects the training kernels for graphs built on the calling thread (benchmarks and tests;
/// per thread, so parallel tests cannot switch each other's).
pub fn set_kernels(k: Kernels) {
    KERNELS.with(|c| c.set(k));
}

/// The training kernels in use on the calling thread.
pub fn kernels() -> Kernels {
    KERNELS.with(Cell::get)
}
