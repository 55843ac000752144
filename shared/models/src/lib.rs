//! The R3DP models in candle (f32 on CPU).
//!
//! Implemented so far (issue #4, fast path): the DDIM scheduler identical to diffusers' (`ddim`), the
//! min–max action normaliser (`normalizer`), and Diffusion Policy's `ConditionalUnet1D` loading
//! diffusion_policy's state-dict key names (`conditional_unet1d`). Each trainable layer is built from
//! `r3dp-nn`, whose gradients are checked against finite differences.
//!
//! Model code never opens files: callers build a `VarBuilder` (from a checkpoint, or seeded random
//! weights with [`r3dp_nn::seeded_var_builder`]) and hand it in.

pub mod block;
pub mod conditional_unet1d;
pub mod ddim;
pub mod dinov2;
pub mod mvff;
pub mod normalizer;
pub mod prope;
pub mod resnet;
pub mod tfpnet;

/// Errors of model construction and use that are not plain tensor errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is out of range.
    #[error("{model} config: {field} = {value}: {expected}")]
    Config {
        /// Model name.
        model: &'static str,
        /// Field.
        field: &'static str,
        /// Offending value.
        value: String,
        /// What is allowed.
        expected: String,
    },
    /// An input tensor has the wrong shape.
    #[error("{model}: input {input} has shape {actual:?}, expected {expected}")]
    Shape {
        /// Model name.
        model: &'static str,
        /// Which input.
        input: &'static str,
        /// Its shape.
        actual: Vec<usize>,
        /// What was expected.
        expected: String,
    },
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result with the models [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
