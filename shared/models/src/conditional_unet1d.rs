//! Diffusion Policy's `ConditionalUnet1D` (Chi et al., 2023; R3DP's action head, paper §4.3), following
//! `diffusion_policy/model/diffusion/conditional_unet1d.py` so its state dicts load by their key names:
//! `diffusion_step_encoder.{1,3}`, `down_modules.{i}.{0,1}` (residual blocks) and `.2.conv`
//! (downsample), `mid_modules.{0,1}`, `up_modules.{i}.{0,1}` and `.2.conv` (upsample),
//! `final_conv.{0.block,1}`; inside a residual block `blocks.{0,1}.block.{0 conv, 1 group norm}`,
//! `cond_encoder.1` and `residual_conv`.
//!
//! Kept from the original on purpose: FiLM is `scale·h + bias` (not `1 + scale`); Mish is applied to
//! the whole conditioning vector in every block; every up level upsamples; `final_conv`'s GroupNorm
//! has 8 groups whatever `n_groups` says; the first skip is pushed and never used. The local-condition
//! path is not implemented (R3DP conditions globally).
//!
//! Convolutions go through `r3dp_nn::conv` so that training gets correct gradients.

use crate::{Error, Result};
use candle_core::{D, DType, Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use r3dp_nn::conv::{conv_transpose1d, conv1d};
use r3dp_nn::norm::GroupNorm;

/// Architecture, with the original constructor's argument names.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Action dimension (the sample's last axis).
    pub input_dim: usize,
    /// Length of the global condition (the fused observation embedding).
    pub global_cond_dim: usize,
    /// Width of the diffusion-step embedding.
    pub diffusion_step_embed_dim: usize,
    /// Channels per U-Net level.
    pub down_dims: Vec<usize>,
    /// Convolution kernel size (odd).
    pub kernel_size: usize,
    /// GroupNorm groups in the residual blocks.
    pub n_groups: usize,
    /// FiLM with scale and bias (true in every Diffusion Policy image config) or bias only.
    pub cond_predict_scale: bool,
}

impl Config {
    /// The Diffusion Policy image-policy head (`dsed 128`, `[512, 1024, 2048]`, kernel 5).
    pub fn diffusion_policy(input_dim: usize, global_cond_dim: usize) -> Self {
        Self {
            input_dim,
            global_cond_dim,
            diffusion_step_embed_dim: 128,
            down_dims: vec![512, 1024, 2048],
            kernel_size: 5,
            n_groups: 8,
            cond_predict_scale: true,
        }
    }

    /// A head small enough for 10 DDIM steps well inside a 10 Hz budget on one CPU core.
    pub fn cpu_small(input_dim: usize, global_cond_dim: usize) -> Self {
        Self {
            input_dim,
            global_cond_dim,
            diffusion_step_embed_dim: 64,
            down_dims: vec![32, 64, 128],
            kernel_size: 5,
            n_groups: 8,
            cond_predict_scale: true,
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, value: String, expected: &str| {
            Err(Error::Config {
                model: "conditional_unet1d",
                field,
                value,
                expected: expected.into(),
            })
        };
        if self.down_dims.is_empty() {
            return bad("down_dims", "[]".into(), "at least one level");
        }
        if self.kernel_size.is_multiple_of(2) {
            return bad(
                "kernel_size",
                self.kernel_size.to_string(),
                "an odd size (padding k/2 keeps the length)",
            );
        }
        if self.diffusion_step_embed_dim < 4 || !self.diffusion_step_embed_dim.is_multiple_of(2) {
            return bad(
                "diffusion_step_embed_dim",
                self.diffusion_step_embed_dim.to_string(),
                "an even number >= 4",
            );
        }
        for &d in &self.down_dims {
            if d % self.n_groups != 0 {
                return bad(
                    "down_dims",
                    format!("{:?}", self.down_dims),
                    "multiples of n_groups",
                );
            }
        }
        if !self.down_dims[0].is_multiple_of(8) {
            return bad(
                "down_dims[0]",
                self.down_dims[0].to_string(),
                "a multiple of 8 (final_conv's GroupNorm has 8 groups)",
            );
        }
        Ok(())
    }

    /// Horizons must be divisible by this (one halving per level but the last).
    pub fn horizon_multiple(&self) -> usize {
        1 << (self.down_dims.len() - 1)
    }
}

fn mish(x: &Tensor) -> candle_core::Result<Tensor> {
    r3dp_nn::ops::mish(x)
}

/// Conv1d(k, padding k/2) → GroupNorm → Mish; keys `block.0`, `block.1`.
struct Conv1dBlock {
    w: Tensor,
    b: Tensor,
    norm: GroupNorm,
}

impl Conv1dBlock {
    fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        groups: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let vb = vb.pp("block");
        let bound = 1.0 / ((c_in * k) as f64).sqrt();
        Ok(Self {
            w: vb.pp("0").get_with_hints(
                (c_out, c_in, k),
                "weight",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
            b: vb.pp("0").get_with_hints(
                c_out,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
            norm: GroupNorm::new(groups, c_out, 1e-5, vb.pp("1"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let k = self.w.dim(2)?;
        mish(
            &self
                .norm
                .forward(&conv1d(x, &self.w, Some(&self.b), 1, k / 2)?)?,
        )
    }
}

fn linear(c_in: usize, c_out: usize, vb: VarBuilder) -> candle_core::Result<Linear> {
    let bound = 1.0 / (c_in as f64).sqrt();
    let w = vb.get_with_hints(
        (c_out, c_in),
        "weight",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    let b = vb.get_with_hints(
        c_out,
        "bias",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    Ok(Linear::new(w, Some(b)))
}

/// `ConditionalResidualBlock1D`.
struct ResBlock {
    blocks: [Conv1dBlock; 2],
    cond_encoder: Linear,
    residual_conv: Option<(Tensor, Tensor)>,
    out_channels: usize,
    scale: bool,
}

impl ResBlock {
    fn new(c_in: usize, c_out: usize, cfg: &Config, vb: VarBuilder) -> candle_core::Result<Self> {
        let (k, g) = (cfg.kernel_size, cfg.n_groups);
        let cond_dim = cfg.diffusion_step_embed_dim + cfg.global_cond_dim;
        let cond_out = if cfg.cond_predict_scale {
            2 * c_out
        } else {
            c_out
        };
        let residual_conv = if c_in != c_out {
            let vb = vb.pp("residual_conv");
            let bound = 1.0 / (c_in as f64).sqrt();
            Some((
                vb.get_with_hints(
                    (c_out, c_in, 1),
                    "weight",
                    Init::Uniform {
                        lo: -bound,
                        up: bound,
                    },
                )?,
                vb.get_with_hints(
                    c_out,
                    "bias",
                    Init::Uniform {
                        lo: -bound,
                        up: bound,
                    },
                )?,
            ))
        } else {
            None
        };
        Ok(Self {
            blocks: [
                Conv1dBlock::new(c_in, c_out, k, g, vb.pp("blocks").pp("0"))?,
                Conv1dBlock::new(c_out, c_out, k, g, vb.pp("blocks").pp("1"))?,
            ],
            cond_encoder: linear(cond_dim, cond_out, vb.pp("cond_encoder").pp("1"))?,
            residual_conv,
            out_channels: c_out,
            scale: cfg.cond_predict_scale,
        })
    }

    /// `x` (b, c_in, t), `cond` (b, cond_dim).
    fn forward(&self, x: &Tensor, cond: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.blocks[0].forward(x)?;
        let e = self.cond_encoder.forward(&mish(cond)?)?;
        let h = if self.scale {
            let scale = e.narrow(1, 0, self.out_channels)?.unsqueeze(2)?;
            let bias = e
                .narrow(1, self.out_channels, self.out_channels)?
                .unsqueeze(2)?;
            h.broadcast_mul(&scale)?.broadcast_add(&bias)?
        } else {
            h.broadcast_add(&e.unsqueeze(2)?)?
        };
        let h = self.blocks[1].forward(&h)?;
        let res = match &self.residual_conv {
            Some((w, b)) => conv1d(x, w, Some(b), 1, 0)?,
            None => x.clone(),
        };
        h + res
    }
}

/// A stride-2 resampling layer: `Downsample1d` (conv k3 s2 p1) or `Upsample1d` (transposed conv k4 s2 p1).
struct Resample {
    w: Tensor,
    b: Tensor,
    up: bool,
}

impl Resample {
    fn new(dim: usize, up: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        let vb = vb.pp("conv");
        let k = if up { 4 } else { 3 };
        let bound = 1.0 / ((dim * k) as f64).sqrt();
        Ok(Self {
            w: vb.get_with_hints(
                (dim, dim, k),
                "weight",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
            b: vb.get_with_hints(
                dim,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
            up,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if self.up {
            conv_transpose1d(x, &self.w, Some(&self.b), 2, 1)
        } else {
            conv1d(x, &self.w, Some(&self.b), 2, 1)
        }
    }
}

struct Level {
    res: [ResBlock; 2],
    resample: Option<Resample>,
}

/// The conditional 1-D U-Net that predicts the diffusion noise of an action chunk.
pub struct ConditionalUnet1d {
    cfg: Config,
    step_lin1: Linear,
    step_lin2: Linear,
    down: Vec<Level>,
    mid: [ResBlock; 2],
    up: Vec<Level>,
    final_block: Conv1dBlock,
    final_w: Tensor,
    final_b: Tensor,
}

impl ConditionalUnet1d {
    /// Builds the network; `vb` points at the U-Net's own keys (no prefix such as `model.`).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let dsed = cfg.diffusion_step_embed_dim;
        let mut dims = vec![cfg.input_dim];
        dims.extend(&cfg.down_dims);
        let in_out: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n = in_out.len();
        let mut down = Vec::new();
        for (i, &(din, dout)) in in_out.iter().enumerate() {
            let vb = vb.pp("down_modules").pp(i);
            down.push(Level {
                res: [
                    ResBlock::new(din, dout, cfg, vb.pp("0"))?,
                    ResBlock::new(dout, dout, cfg, vb.pp("1"))?,
                ],
                resample: if i + 1 < n {
                    Some(Resample::new(dout, false, vb.pp("2"))?)
                } else {
                    None
                },
            });
        }
        let last = *cfg.down_dims.last().expect("validated non-empty");
        let mid = [
            ResBlock::new(last, last, cfg, vb.pp("mid_modules").pp("0"))?,
            ResBlock::new(last, last, cfg, vb.pp("mid_modules").pp("1"))?,
        ];
        let mut up = Vec::new();
        for (i, &(din, dout)) in in_out[1..].iter().rev().enumerate() {
            let vb = vb.pp("up_modules").pp(i);
            up.push(Level {
                res: [
                    ResBlock::new(2 * dout, din, cfg, vb.pp("0"))?,
                    ResBlock::new(din, din, cfg, vb.pp("1"))?,
                ],
                resample: Some(Resample::new(din, true, vb.pp("2"))?),
            });
        }
        let d0 = cfg.down_dims[0];
        let fvb = vb.pp("final_conv");
        let bound = 1.0 / (d0 as f64).sqrt();
        Ok(Self {
            cfg: cfg.clone(),
            step_lin1: linear(dsed, 4 * dsed, vb.pp("diffusion_step_encoder").pp("1"))?,
            step_lin2: linear(4 * dsed, dsed, vb.pp("diffusion_step_encoder").pp("3"))?,
            down,
            mid,
            up,
            final_block: Conv1dBlock::new(d0, d0, cfg.kernel_size, 8, fvb.pp("0"))?,
            final_w: fvb.pp("1").get_with_hints(
                (cfg.input_dim, d0, 1),
                "weight",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
            final_b: fvb.pp("1").get_with_hints(
                cfg.input_dim,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
        })
    }

    /// The architecture.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// `SinusoidalPosEmb`: `[sin(t·w), cos(t·w)]`, `w_k = exp(−k·ln(10⁴)/(half − 1))`, in f32 as PyTorch.
    fn step_embedding(
        &self,
        timesteps: &[f32],
        dtype: DType,
        dev: &candle_core::Device,
    ) -> candle_core::Result<Tensor> {
        let half = self.cfg.diffusion_step_embed_dim / 2;
        let scale = -((10000f64).ln() / (half - 1) as f64) as f32;
        let w: Vec<f32> = (0..half).map(|k| (k as f32 * scale).exp()).collect();
        let mut emb = Vec::with_capacity(timesteps.len() * 2 * half);
        for &t in timesteps {
            emb.extend(w.iter().map(|&wk| (t * wk).sin()));
            emb.extend(w.iter().map(|&wk| (t * wk).cos()));
        }
        Tensor::from_vec(emb, (timesteps.len(), 2 * half), dev)?.to_dtype(dtype)
    }

    /// Predicts the noise. `sample` (b, horizon, input_dim); `timesteps` one per batch element or a
    /// single one for all; `global_cond` (b, global_cond_dim). Returns (b, horizon, input_dim).
    pub fn forward(
        &self,
        sample: &Tensor,
        timesteps: &[usize],
        global_cond: &Tensor,
    ) -> Result<Tensor> {
        let (b, horizon, a) = sample.dims3()?;
        let shape_err = |input, expected: String, actual: &Tensor| Error::Shape {
            model: "conditional_unet1d",
            input,
            actual: actual.dims().to_vec(),
            expected,
        };
        if a != self.cfg.input_dim || horizon == 0 || horizon % self.cfg.horizon_multiple() != 0 {
            return Err(shape_err(
                "sample",
                format!(
                    "(b, horizon, {}) with horizon a multiple of {}",
                    self.cfg.input_dim,
                    self.cfg.horizon_multiple()
                ),
                sample,
            ));
        }
        if global_cond.dims() != [b, self.cfg.global_cond_dim] {
            return Err(shape_err(
                "global_cond",
                format!("[{b}, {}]", self.cfg.global_cond_dim),
                global_cond,
            ));
        }
        let ts: Vec<f32> = match timesteps.len() {
            1 => vec![timesteps[0] as f32; b],
            n if n == b => timesteps.iter().map(|&t| t as f32).collect(),
            n => {
                return Err(Error::Shape {
                    model: "conditional_unet1d",
                    input: "timesteps",
                    actual: vec![n],
                    expected: format!("1 or {b} timesteps"),
                });
            }
        };
        let emb = self.step_embedding(&ts, sample.dtype(), sample.device())?;
        let emb = self
            .step_lin2
            .forward(&mish(&self.step_lin1.forward(&emb)?)?)?;
        let cond = Tensor::cat(&[&emb, global_cond], D::Minus1)?;

        let mut x = sample.transpose(1, 2)?;
        let mut skips = Vec::new();
        for level in &self.down {
            x = level.res[0].forward(&x, &cond)?;
            x = level.res[1].forward(&x, &cond)?;
            skips.push(x.clone());
            if let Some(r) = &level.resample {
                x = r.forward(&x)?;
            }
        }
        for m in &self.mid {
            x = m.forward(&x, &cond)?;
        }
        for level in &self.up {
            let skip = skips.pop().expect("one skip per down level");
            x = Tensor::cat(&[&x, &skip], 1)?;
            x = level.res[0].forward(&x, &cond)?;
            x = level.res[1].forward(&x, &cond)?;
            if let Some(r) = &level.resample {
                x = r.forward(&x)?;
            }
        }
        let x = conv1d(
            &self.final_block.forward(&x)?,
            &self.final_w,
            Some(&self.final_b),
            1,
            0,
        )?;
        Ok(x.transpose(1, 2)?.contiguous()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    fn fixture(name: &str) -> std::collections::HashMap<String, Tensor> {
        let path = format!("{}/../../tests/data/{name}", env!("CARGO_MANIFEST_DIR"));
        candle_core::safetensors::load(&path, &Device::Cpu)
            .unwrap_or_else(|e| panic!("{path}: {e}"))
    }

    fn fixture_config() -> Config {
        // tests/data/REFERENCE.md: ConditionalUnet1D(input_dim=3, global_cond_dim=5, dsed=8,
        // down_dims=[8, 16, 32], kernel_size=5, n_groups=2, cond_predict_scale=True)
        Config {
            input_dim: 3,
            global_cond_dim: 5,
            diffusion_step_embed_dim: 8,
            down_dims: vec![8, 16, 32],
            kernel_size: 5,
            n_groups: 2,
            cond_predict_scale: true,
        }
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        d / b
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn loads_diffusion_policy_state_dict_and_matches_the_original() {
        let weights = fixture("unet1d_weights.safetensors");
        let io = fixture("unet1d_io.safetensors");
        let n_keys = weights.len();
        let vb = VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
        let net = ConditionalUnet1d::new(&fixture_config(), vb).unwrap();
        let ts: Vec<usize> = io["timestep"]
            .to_vec1::<i64>()
            .unwrap()
            .iter()
            .map(|&t| t as usize)
            .collect();
        let out = net.forward(&io["sample"], &ts, &io["global_cond"]).unwrap();
        let rel = max_rel(&out, &io["output"]);
        assert!(rel < 1e-5, "max |Δ| / max |ref| = {rel}");
        let out42 = net
            .forward(&io["sample"], &[42], &io["global_cond"])
            .unwrap();
        assert!(max_rel(&out42, &io["output_t42"]) < 1e-5);
        assert_eq!(n_keys, 148);
    }

    #[test]
    fn every_checkpoint_key_is_used() {
        // Build through a VarMap from seeded init and compare its key set with the reference file.
        let vm = VarMap::new();
        let vb = r3dp_nn::seeded_vars(0, &vm, DType::F32, &Device::Cpu);
        ConditionalUnet1d::new(&fixture_config(), vb).unwrap();
        let mut ours: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        let mut theirs: Vec<String> = fixture("unet1d_weights.safetensors").into_keys().collect();
        ours.sort();
        theirs.sort();
        assert_eq!(ours, theirs);
    }

    #[test]
    fn gradients_of_every_parameter_match_finite_differences() {
        let cfg = Config {
            input_dim: 2,
            global_cond_dim: 3,
            diffusion_step_embed_dim: 4,
            down_dims: vec![8, 16],
            kernel_size: 3,
            n_groups: 2,
            cond_predict_scale: true,
        };
        let vm = VarMap::new();
        let dev = Device::Cpu;
        let net =
            ConditionalUnet1d::new(&cfg, r3dp_nn::seeded_vars(3, &vm, DType::F64, &dev)).unwrap();
        let x = Var::from_tensor(
            &Tensor::from_vec(
                r3dp_nn::init::randn_f32(1, 2 * 4 * 2)
                    .iter()
                    .map(|&v| v as f64)
                    .collect::<Vec<_>>(),
                (2, 4, 2),
                &dev,
            )
            .unwrap(),
        )
        .unwrap();
        let c = Var::from_tensor(
            &Tensor::from_vec(
                r3dp_nn::init::randn_f32(2, 2 * 3)
                    .iter()
                    .map(|&v| v as f64)
                    .collect::<Vec<_>>(),
                (2, 3),
                &dev,
            )
            .unwrap(),
        )
        .unwrap();
        let mut vars = vec![x, c];
        vars.extend(vm.all_vars());
        let n_params = vars.len() - 2;
        let r = r3dp_nn::gradcheck::check(
            |t| {
                net.forward(&t[0], &[7, 60], &t[1])
                    .map_err(candle_core::Error::wrap)
            },
            &vars,
            6,
        )
        .unwrap();
        assert!(
            r.max_rel_err < 1e-4,
            "{r:?} over {n_params} parameter tensors"
        );
    }

    #[test]
    fn wrong_shapes_are_clear_errors() {
        let cfg = fixture_config();
        let net = ConditionalUnet1d::new(
            &cfg,
            r3dp_nn::seeded_var_builder(0, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let s = Tensor::zeros((2, 6, 3), DType::F32, &Device::Cpu).unwrap();
        let c = Tensor::zeros((2, 5), DType::F32, &Device::Cpu).unwrap();
        let e = net.forward(&s, &[1], &c).unwrap_err().to_string();
        assert!(e.contains("horizon a multiple of 4"), "{e}");
        let s = Tensor::zeros((2, 8, 3), DType::F32, &Device::Cpu).unwrap();
        let e = net.forward(&s, &[1, 2, 3], &c).unwrap_err().to_string();
        assert!(e.contains("timesteps"), "{e}");
        let bad = Config {
            kernel_size: 4,
            ..cfg
        };
        assert!(
            ConditionalUnet1d::new(
                &bad,
                r3dp_nn::seeded_var_builder(0, DType::F32, &Device::Cpu)
            )
            .is_err()
        );
    }
}
