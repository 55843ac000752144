//! Layers for the R3DP models, built on candle 0.11.1 so that their gradients are right.
//!
//! candle 0.11.1 silently drops the gradients of its fused LayerNorm, `softmax_last_dim` and RoPE
//! kernels, computes a wrong `conv1d` weight gradient for batch > 1, and has no `conv_transpose1d`
//! backward (see `candle-notes.md`). This crate gives each of those a version whose gradient is
//! correct — and uses the fast fused kernel when no gradient is being tracked, so inference pays
//! nothing for it:
//!
//! - [`ops`]: `layer_norm`, `softmax_last_dim`, `rope2d` (VGGT/CroCo-style 2-D rotary embedding);
//! - [`conv`]: `conv1d` (im2col + one gemm), `conv_transpose1d` (as a 2-D transpose conv), `max_pool2d`
//!   (max over shifted views);
//! - [`init`]: a seeded [`candle_nn::VarBuilder`] backend (candle's CPU RNG cannot be seeded), each
//!   tensor drawn from a stream keyed by its name, so the init does not depend on construction order;
//! - [`gradcheck`]: the central-difference gradient check that the tests run on every layer.

pub mod conv;
pub mod gradcheck;
pub mod init;
pub mod ops;

pub use init::{seeded_var_builder, seeded_vars};
