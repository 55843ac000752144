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
