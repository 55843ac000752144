//! VGGT's DPT depth head (`vggt/heads/dpt_head.py`, `DPTHead(dim_in=2C, output_dim=2,
//! activation="exp", conf_activation="expp1")`).
//!
//! For each of the 4 taps: patch tokens → the shared LayerNorm → `projects[k]` (1×1 conv) → + the
//! sin/cos UV positional embedding (×0.1) → `resize_layers[k]` (transposed conv ×4, ×2, identity,
//! strided conv); `scratch.layer{k}_rn` (3×3, no bias); RefineNet fusion 4 → 1, each stage resized
//! bilinearly (align_corners) to the next level's size, the last ×2; `output_conv1`; bilinear to
//! `H × W`; + positional embedding; `output_conv2` (3×3 → ReLU → 1×1); depth = exp(c0),
//! confidence = 1 + exp(c1).
//!
//! Kept quirk: VGGT's residual conv units use an in-place ReLU, so their skip adds `relu(x)`, not `x`.
//! Bilinear resizes are fixed interpolation matrices (exact, and differentiable).

use super::{AggregatorOutput, Config, PATCH_START_IDX};
use crate::dinov2::PATCH;
use crate::{Error, Result};
use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};
use r3dp_nn::ops::{LayerNorm, relu};

fn conv_w(c_out: usize, c_in: usize, k: usize, vb: &VarBuilder) -> candle_core::Result<Tensor> {
    let b = 1.0 / ((c_in * k * k) as f64).sqrt();
    vb.get_with_hints(
        (c_out, c_in, k, k),
        "weight",
        Init::Uniform { lo: -b, up: b },
    )
}

fn bias(c: usize, fan_in: usize, vb: &VarBuilder) -> candle_core::Result<Tensor> {
    let b = 1.0 / (fan_in as f64).sqrt();
    vb.get_with_hints(c, "bias", Init::Uniform { lo: -b, up: b })
}

/// A conv with bias, `padding` and `stride`.
struct Conv {
    w: Tensor,
    b: Option<Tensor>,
    padding: usize,
    stride: usize,
}

impl Conv {
    fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        padding: usize,
        stride: usize,
        with_bias: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            w: conv_w(c_out, c_in, k, &vb)?,
            b: if with_bias {
                Some(bias(c_out, c_in * k * k, &vb)?)
            } else {
                None
            },
            padding,
            stride,
        })
    }
}

impl Module for Conv {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        r3dp_nn::conv::conv2d(x, &self.w, self.b.as_ref(), self.stride, self.padding)
    }
}

/// `resize_layers[k]`.
enum Resize {
    /// ConvTranspose2d with kernel = stride = `factor`; weight `[in, out, k, k]`.
    Up {
        w: Tensor,
        b: Tensor,
        factor: usize,
    },
    Identity,
    Down(Conv),
}

impl Resize {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Resize::Up { w, b, factor } => x
                .conv_transpose2d(w, 0, 0, *factor, 1)?
                .broadcast_add(&b.reshape((1, (), 1, 1))?),
            Resize::Identity => Ok(x.clone()),
            Resize::Down(c) => c.forward(x),
        }
    }
}

/// ResidualConvUnit: `relu(x) + conv2(relu(conv1(relu(x))))` (the in-place-ReLU skip).
struct Rcu {
    conv1: Conv,
    conv2: Conv,
}

impl Rcu {
    fn new(f: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            conv1: Conv::new(f, f, 3, 1, 1, true, vb.pp("conv1"))?,
            conv2: Conv::new(f, f, 3, 1, 1, true, vb.pp("conv2"))?,
        })
    }
}

impl Module for Rcu {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let r = relu(x)?;
        self.conv2.forward(&relu(&self.conv1.forward(&r)?)?)? + r
    }
}

/// FeatureFusionBlock.
struct Fusion {
    rcu1: Option<Rcu>,
    rcu2: Rcu,
    out_conv: Conv,
}

impl Fusion {
    fn new(f: usize, residual: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            rcu1: if residual {
                Some(Rcu::new(f, vb.pp("resConfUnit1"))?)
            } else {
                None
            },
            rcu2: Rcu::new(f, vb.pp("resConfUnit2"))?,
            out_conv: Conv::new(f, f, 1, 0, 1, true, vb.pp("out_conv"))?,
        })
    }

    /// `x` (+ `skip`), then resize to `size` (or ×2) and `out_conv`.
    fn forward(
        &self,
        x: &Tensor,
        skip: Option<&Tensor>,
        size: Option<(usize, usize)>,
    ) -> Result<Tensor> {
        let mut out = x.clone();
        if let (Some(rcu1), Some(s)) = (&self.rcu1, skip) {
            out = (out + rcu1.forward(s)?)?;
        }
        let out = self.rcu2.forward(&out)?;
        let (h, w) = out.dims4().map(|d| (d.2, d.3))?;
        let (th, tw) = size.unwrap_or((2 * h, 2 * w));
        Ok(self
            .out_conv
            .forward(&bilinear_align_corners(&out, th, tw)?)?)
    }
}

/// `(n_out × n_in)` weights of bilinear interpolation with `align_corners = True`.
fn bilinear_matrix(n_in: usize, n_out: usize) -> Vec<f64> {
    let mut m = vec![0.0; n_out * n_in];
    let scale = if n_out > 1 {
        (n_in as f64 - 1.0) / (n_out as f64 - 1.0)
    } else {
        0.0
    };
    for i in 0..n_out {
        let src = scale * i as f64;
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let l = src - i0 as f64;
        m[i * n_in + i0] += 1.0 - l;
        m[i * n_in + i1] += l;
    }
    m
}

/// Bilinear resize of `x` `(b, c, h, w)` to `(b, c, th, tw)`, `align_corners = True`.
pub fn bilinear_align_corners(x: &Tensor, th: usize, tw: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if (h, w) == (th, tw) {
        return Ok(x.clone());
    }
    let (dt, dev) = (x.dtype(), x.device());
    let ah = Tensor::from_vec(bilinear_matrix(h, th), (th, h), dev)?.to_dtype(dt)?;
    let awt = Tensor::from_vec(bilinear_matrix(w, tw), (tw, w), dev)?
        .to_dtype(dt)?
        .t()?
        .contiguous()?;
    let rows = x.reshape((b * c, h, w))?.broadcast_matmul(&awt)?; // (bc, h, tw)
    let out = ah.broadcast_matmul(&rows.contiguous()?)?; // (bc, th, tw)
    Ok(out.reshape((b, c, th, tw))?)
}

/// The sin/cos UV embedding `(c, h, w)` of `_apply_pos_embed` (ratio 0.1 applied), for an image of
/// aspect `aspect = W/H`.
fn uv_pos_embed(
    c: usize,
    h: usize,
    w: usize,
    aspect: f64,
    dt: candle_core::DType,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    let diag = (aspect * aspect + 1.0).sqrt();
    let (sx, sy) = (aspect / diag, 1.0 / diag);
    let lin = |n: usize, span: f64| -> Vec<f32> {
        let (lo, hi) = (
            -span * (n as f64 - 1.0) / n as f64,
            span * (n as f64 - 1.0) / n as f64,
        );
        (0..n)
            .map(|i| {
                if n > 1 {
                    (lo + (hi - lo) * i as f64 / (n as f64 - 1.0)) as f32
                } else {
                    lo as f32
                }
            })
            .collect()
    };
    let (xs, ys) = (lin(w, sx), lin(h, sy));
    let half = c / 2; // channels per coordinate
    let q = half / 2; // frequencies
    let omega: Vec<f64> = (0..q)
        .map(|k| 1.0 / 100f64.powf(k as f64 / (half as f64 / 2.0)))
        .collect();
    let mut emb = vec![0.0f32; c * h * w];
    for y in 0..h {
        for x in 0..w {
            for (axis, p) in [(0, xs[x] as f64), (1, ys[y] as f64)] {
                for k in 0..q {
                    let a = p * omega[k];
                    let base = axis * half;
                    emb[((base + k) * h + y) * w + x] = (0.1 * a.sin() as f32 as f64) as f32;
                    emb[((base + q + k) * h + y) * w + x] = (0.1 * a.cos() as f32 as f64) as f32;
                }
            }
        }
    }
    Ok(Tensor::from_vec(emb, (1, c, h, w), dev)?.to_dtype(dt)?)
}

/// A DPT head: the depth head (2 output channels: depth, confidence) or the point head (4: x, y, z,
/// confidence), as VGGT builds both from one class.
pub struct DptHead {
    norm: LayerNorm,
    projects: Vec<Conv>,
    resize: Vec<Resize>,
    layer_rn: Vec<Conv>,
    refine: Vec<Fusion>,
    output_conv1: Conv,
    output_conv2a: Conv,
    output_conv2b: Conv,
    taps: [usize; 4],
}

impl DptHead {
    /// Builds the depth head; `vb` at `depth_head`.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Self::with_outputs(cfg, 2, vb)
    }

    /// Builds the point head (`output_dim = 4`); `vb` at `point_head`.
    pub fn new_point(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Self::with_outputs(cfg, 4, vb)
    }

    fn with_outputs(cfg: &Config, outputs: usize, vb: VarBuilder) -> Result<Self> {
        let dim_in = 2 * cfg.embed_dim;
        let oc = cfg.dpt_out_channels;
        let f = cfg.dpt_features;
        let projects = (0..4)
            .map(|k| Conv::new(dim_in, oc[k], 1, 0, 1, true, vb.pp("projects").pp(k)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let rl = vb.pp("resize_layers");
        let up = |k: usize, factor: usize| -> candle_core::Result<Resize> {
            let v = rl.pp(k);
            let bnd = 1.0 / ((oc[k] * factor * factor) as f64).sqrt();
            Ok(Resize::Up {
                w: v.get_with_hints(
                    (oc[k], oc[k], factor, factor),
                    "weight",
                    Init::Uniform { lo: -bnd, up: bnd },
                )?,
                b: v.get_with_hints(oc[k], "bias", Init::Uniform { lo: -bnd, up: bnd })?,
                factor,
            })
        };
        let resize = vec![
            up(0, 4)?,
            up(1, 2)?,
            Resize::Identity,
            Resize::Down(Conv::new(oc[3], oc[3], 3, 1, 2, true, rl.pp(3))?),
        ];
        let sc = vb.pp("scratch");
        let layer_rn = (0..4)
            .map(|k| {
                Conv::new(
                    oc[k],
                    f,
                    3,
                    1,
                    1,
                    false,
                    sc.pp(format!("layer{}_rn", k + 1)),
                )
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let refine = (1..=4)
            .map(|k| Fusion::new(f, k != 4, sc.pp(format!("refinenet{k}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let half = f / 2;
        Ok(Self {
            norm: LayerNorm::new(dim_in, 1e-5, vb.pp("norm"))?,
            projects,
            resize,
            layer_rn,
            refine,
            output_conv1: Conv::new(f, half, 3, 1, 1, true, sc.pp("output_conv1"))?,
            output_conv2a: Conv::new(half, 32, 3, 1, 1, true, sc.pp("output_conv2").pp("0"))?,
            output_conv2b: Conv::new(32, outputs, 1, 0, 1, true, sc.pp("output_conv2").pp("2"))?,
            taps: cfg.dpt_taps,
        })
    }

    /// Depth `[S, H, W]` (activation `exp`) and confidence `[S, H, W]` (`1 + exp`) for an `h × w`
    /// input.
    pub fn forward(
        &self,
        tokens: &AggregatorOutput,
        h: usize,
        w: usize,
    ) -> Result<(Tensor, Tensor)> {
        let out = self.forward_raw(tokens, h, w)?;
        let depth = out.narrow(1, 0, 1)?.squeeze(1)?.exp()?;
        let conf = (out.narrow(1, 1, 1)?.squeeze(1)?.exp()? + 1.0)?;
        Ok((depth, conf))
    }

    /// The point head's output: points `[S, H, W, 3]` with VGGT's `inv_log` activation
    /// (`sign(x)·(exp|x| − 1)`) and confidence `[S, H, W]` (`1 + exp`).
    pub fn forward_points(
        &self,
        tokens: &AggregatorOutput,
        h: usize,
        w: usize,
    ) -> Result<(Tensor, Tensor)> {
        let out = self.forward_raw(tokens, h, w)?;
        let xyz = out.narrow(1, 0, 3)?.permute((0, 2, 3, 1))?;
        // sign(x)·(exp|x| − 1), written with candle ops that all have a backward.
        let points = (xyz.sign()? * (xyz.abs()?.exp()? - 1.0)?)?;
        let conf = (out.narrow(1, 3, 1)?.squeeze(1)?.exp()? + 1.0)?;
        Ok((points, conf))
    }

    /// Depth and confidence (as [`Self::forward`]) from an S3DF / R3DF `(4 taps, S, P, 2C)`: patch
    /// tokens only, in the head's tap order — how a TFPNet feature is decoded to depth (paper Fig. 4).
    pub fn forward_s3df(&self, s3df: &Tensor, h: usize, w: usize) -> Result<(Tensor, Tensor)> {
        let (taps, _, p, _) = s3df.dims4()?;
        let grid = (h / PATCH, w / PATCH);
        if taps != self.taps.len() || p != grid.0 * grid.1 {
            return Err(Error::Shape {
                model: "vggt dpt_head",
                input: "s3df",
                actual: s3df.dims().to_vec(),
                expected: format!(
                    "[{} taps, S, {} patches ({}×{}), 2C]",
                    self.taps.len(),
                    grid.0 * grid.1,
                    grid.0,
                    grid.1
                ),
            });
        }
        let patches = (0..taps)
            .map(|k| s3df.get(k))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let out = self.decode(&patches, grid, h, w)?;
        let depth = out.narrow(1, 0, 1)?.squeeze(1)?.exp()?;
        let conf = (out.narrow(1, 1, 1)?.squeeze(1)?.exp()? + 1.0)?;
        Ok((depth, conf))
    }

    /// The raw `[S, outputs, H, W]` before the activations.
    fn forward_raw(&self, tokens: &AggregatorOutput, h: usize, w: usize) -> Result<Tensor> {
        let mut patches = Vec::with_capacity(4);
        for &tap in &self.taps {
            let Some(t) = tokens.layers.get(&tap) else {
                return Err(Error::Config {
                    model: "vggt dpt_head",
                    field: "taps",
                    value: tap.to_string(),
                    expected: "a layer the aggregator kept".into(),
                });
            };
            let p = t.dim(1)?;
            patches.push(t.narrow(1, PATCH_START_IDX, p - PATCH_START_IDX)?);
        }
        self.decode(&patches, tokens.grid, h, w)
    }

    /// The head on the patch tokens `[S, P, 2C]` of its four taps.
    fn decode(
        &self,
        patches: &[Tensor],
        (gh, gw): (usize, usize),
        h: usize,
        w: usize,
    ) -> Result<Tensor> {
        let aspect = w as f64 / h as f64;
        let mut levels = Vec::with_capacity(4);
        for (k, t) in patches.iter().enumerate() {
            let (s, _, c) = t.dims3()?;
            let x = self.norm.forward(t)?;
            let x = x.transpose(1, 2)?.reshape((s, c, gh, gw))?;
            let x = self.projects[k].forward(&x)?;
            let (_, ck, hh, ww) = x.dims4()?;
            let x = x.broadcast_add(&uv_pos_embed(ck, hh, ww, aspect, x.dtype(), x.device())?)?;
            let x = self.resize[k].forward(&x)?;
            levels.push(self.layer_rn[k].forward(&x)?);
        }
        let size = |t: &Tensor| t.dims4().map(|d| (d.2, d.3));
        let out = self.refine[3].forward(&levels[3], None, Some(size(&levels[2])?))?;
        let out = self.refine[2].forward(&out, Some(&levels[2]), Some(size(&levels[1])?))?;
        let out = self.refine[1].forward(&out, Some(&levels[1]), Some(size(&levels[0])?))?;
        let out = self.refine[0].forward(&out, Some(&levels[0]), None)?;
        let out = self.output_conv1.forward(&out)?;
        let out = bilinear_align_corners(&out, gh * PATCH, gw * PATCH)?;
        let (_, c1, _, _) = out.dims4()?;
        let out = out.broadcast_add(&uv_pos_embed(
            c1,
            gh * PATCH,
            gw * PATCH,
            aspect,
            out.dtype(),
            out.device(),
        )?)?;
        let out = self
            .output_conv2b
            .forward(&relu(&self.output_conv2a.forward(&out)?)?)?; // [S, outputs, H, W]
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;
    use r3dp_nn::gradcheck;
    use std::collections::BTreeMap;

    /// The head's parameter and input gradients against central differences in f64 at the
    /// teacher's configuration (`cpu_small`: 2C = 256, 32 features, out channels 16/32/64/64) on
    /// its real patch grid 9×16 (126×224) with its taps 1, 3, 5, 7, and on an odd grid with two
    /// taps reading one layer (the tiny test model's `[0, 1, 2, 2]`, where one tensor's gradient
    /// is the sum over both uses). Every parameter tensor is checked (3 positions each), the
    /// shared LayerNorm, the transposed convs ×4 and ×2, the stride-2 conv, every RefineNet conv
    /// and the output convs among them; depth and confidence both enter the loss.
    ///
    /// The issue behind this test (#44) saw 1e-3–6.3e-3 relative differences from PyTorch's f32
    /// autograd all through this head. In f64 the head's gradients equal PyTorch's f64 ones to
    /// 1.8e-8 (`r3dp-perf dpt-grad`); the f32 differences come from ReLU kinks, where f32 rounding
    /// of a pre-activation within ~1e-8 of zero picks the other side (see `perf/RESULTS.md`).
    #[test]
    fn dpt_head_gradients_match_finite_differences_at_the_teachers_grid_and_taps() {
        let cases: [(&str, [usize; 4], (usize, usize)); 2] = [
            ("teacher 9×16, taps 1,3,5,7", [1, 3, 5, 7], (9, 16)),
            ("odd 5×7, taps 0,1,2,2", [0, 1, 2, 2], (5, 7)),
        ];
        for (name, taps, (gh, gw)) in cases {
            let cfg = Config {
                dpt_taps: taps,
                ..Config::cpu_small()
            };
            let vm = VarMap::new();
            let vb = r3dp_nn::seeded_vars(11, &vm, DType::F64, &Device::Cpu).pp("depth_head");
            let head = DptHead::new(&cfg, vb).unwrap();
            // LayerNorm starts at weight 1, bias 0: move it off that point so its gradient is
            // checked where a trained head is.
            for (k, v) in vm.data().lock().unwrap().iter() {
                if k.starts_with("depth_head.norm.") {
                    let n = v.elem_count();
                    let jitter = gradcheck::randn_f64(k.len() as u64, &[n]);
                    v.set(&(v.as_tensor() + (jitter * 0.3).unwrap()).unwrap())
                        .unwrap();
                }
            }
            let (h, w) = (gh * PATCH, gw * PATCH);
            let mut layer_ids: Vec<usize> = taps.to_vec();
            layer_ids.dedup();
            let layers: Vec<Var> = layer_ids
                .iter()
                .map(|&l| {
                    gradcheck::randn_var_f64(
                        100 + l as u64,
                        &[1, PATCH_START_IDX + gh * gw, 2 * cfg.embed_dim],
                    )
                })
                .collect();
            let mut params: Vec<(String, Var)> = vm
                .data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            params.sort_by(|a, b| a.0.cmp(&b.0));
            let mut inputs: Vec<Var> = layers.clone();
            inputs.extend(params.iter().map(|(_, v)| v.clone()));
            let n_layers = layers.len();
            let dino = Tensor::zeros((1, 1, 1), DType::F64, &Device::Cpu).unwrap();
            let f = |t: &[Tensor]| -> candle_core::Result<Tensor> {
                let tokens = AggregatorOutput {
                    layers: layer_ids
                        .iter()
                        .zip(&t[..n_layers])
                        .map(|(&l, x)| (l, x.clone()))
                        .collect::<BTreeMap<_, _>>(),
                    dino_patch_tokens: dino.clone(),
                    grid: (gh, gw),
                };
                let (depth, conf) = head
                    .forward(&tokens, h, w)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
                Tensor::cat(&[depth.flatten_all()?, conf.flatten_all()?], 0)
            };
            let rep = gradcheck::check(f, &inputs, 3).unwrap();
            let worst = if rep.worst.0 < n_layers {
                format!("layer {}", layer_ids[rep.worst.0])
            } else {
                params[rep.worst.0 - n_layers].0.clone()
            };
            eprintln!("{name}: {rep:?} (worst: {worst})");
            // 1e-4: the #44 report's differences were 1e-3 to 6.3e-3; a wrong backward is off by
            // O(1). (Measured: 3.3e-5 at the teacher's grid, with no position left at a kink.)
            assert!(
                rep.max_rel_err < 1e-4,
                "{name}: {rep:?}, worst at {worst} index {}",
                rep.worst.1
            );
            // Positions left out at a ReLU kink are rare; many would make the check vacuous.
            assert!(rep.kinks * 20 <= rep.checked, "{name}: {rep:?}");
        }
    }
}
