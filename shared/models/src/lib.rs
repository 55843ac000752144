//! The R3DP models in candle (f32 on CPU), one model per file, named as in the paper:
//!
//! - [`ddim`]: the DDIM scheduler, identical to diffusers' (checked against a diffusers fixture);
//! - [`conditional_unet1d`]: Diffusion Policy's noise-prediction U-Net, loading diffusion_policy's
//!   state-dict names (checked against the original on a fixture);
//! - [`normalizer`]: the min–max action normaliser to [−1, 1];
//! - [`resnet`]: ResNet-18 with GroupNorm (2-D tokens);
//! - [`prope`]: PRoPE multi-view attention (checked against the reference implementation);
//! - [`mvff`]: the multi-view feature fuser;
//! - [`block`]: transformer blocks shared by DINOv2, TFPNet and the VGGT aggregator (q/k norm, 2-D RoPE);
//! - [`dinov2`]: DINOv2 with registers and PyTorch-exact positional-embedding interpolation;
//! - [`tfpnet`]: the fast feature predictor `F_t = G(F_{t−1}, I_t)`;
//! - [`policy`]: the observation encoder and action head of every ablation variant;
//! - [`afsc`]: the asynchronous fast–slow schedule (which feature each observation is served), the
//!   one definition training, evaluation and the fast encoder share.
//!
//! Every trainable layer is built from `r3dp-nn`, whose gradients are checked against finite
//! differences, and every model here has a gradient check (or, for the full ResNet and DINOv2, a
//! "every parameter receives a gradient" check on top of per-block finite differences).
//!
//! Model code never opens files: callers build a `VarBuilder` (from a checkpoint, or seeded random
//! weights with [`r3dp_nn::seeded_var_builder`]) and hand it in.

pub mod afsc;
pub mod block;
pub mod checkpoint;
pub mod conditional_unet1d;
pub mod ddim;
pub mod dinov2;
pub mod mvff;
pub mod normalizer;
pub mod policy;
pub mod prope;
pub mod resnet;
pub mod spatial_softmax;
pub mod tfpnet;
pub mod vggt;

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
    /// A checkpoint does not fit the model: every missing, mis-shaped or unexpected tensor.
    #[error("loading {path}: {}", problems.join("; "))]
    Checkpoint {
        /// The file.
        path: String,
        /// One line per problem.
        problems: Vec<String>,
    },
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result with the models [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
