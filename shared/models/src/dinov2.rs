//! DINOv2 ViT (Oquab et al., 2023) with optional register tokens, as used by VGGT's patch embed and by
//! TFPNet's per-view backbone. Key names follow `dinov2/models/vision_transformer.py`: `cls_token`,
//! `pos_embed`, `register_tokens`, `patch_embed.proj`, `blocks.{i}.*`, `norm`.
//!
//! The positional embedding is stored for a square native grid (37×37 for 518 px) and resized to the
//! actual patch grid `(H/14, W/14)` — rows from H, columns from W — with PyTorch's bicubic
//! interpolation: antialiased with `size` (VGGT's copy: `interpolate_antialias=True`, offset 0), or
//! plain with `scale_factor = (n + offset)/native` (the hub models: offset 0.1). The interpolation is a
//! pair of fixed matrices, `pos' = A_h · pos · A_wᵀ`, precomputed in f64 and differentiable.
//! Registers are inserted after the positional embedding, so they get none. Forward returns the
//! normalised patch tokens (`x_norm_patchtokens`).

use crate::block::Block;
use crate::{Error, Result};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Init, VarBuilder};
use r3dp_nn::ops::LayerNorm;

/// Architecture. The number of blocks of a checkpoint is `depth`.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Token width (S 384, B 768, L 1024, g 1536).
    pub embed_dim: usize,
    /// Transformer blocks.
    pub depth: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Register tokens (0 or 4).
    pub num_register_tokens: usize,
    /// Side of the square grid the positional embedding is stored for (37 for 518 px).
    pub native_grid: usize,
    /// Positional-embedding resize rule.
    pub interpolation: Interpolation,
    /// LayerScale init for fresh weights.
    pub ls_init: f64,
}

/// How the positional embedding is resized.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Interpolation {
    /// `F.interpolate(bicubic, antialias=True, size=…)` (VGGT's DINOv2).
    Antialias,
    /// `F.interpolate(bicubic, scale_factor=((h + offset)/N, (w + offset)/N))` (hub DINOv2, offset 0.1).
    Bicubic {
        /// The interpolate offset.
        offset: f64,
    },
}

/// Patch size of every DINOv2 variant.
pub const PATCH: usize = 14;

impl Config {
    fn variant(embed_dim: usize, depth: usize, num_heads: usize, regs: usize) -> Self {
        Self {
            embed_dim,
            depth,
            num_heads,
            num_register_tokens: regs,
            native_grid: 37,
            interpolation: Interpolation::Antialias,
            ls_init: 1.0,
        }
    }
    /// ViT-S/14 with 4 registers (TFPNet's backbone, `paper` preset).
    pub fn vit_small_reg4() -> Self {
        Self::variant(384, 12, 6, 4)
    }
    /// ViT-B/14 with 4 registers.
    pub fn vit_base_reg4() -> Self {
        Self::variant(768, 12, 12, 4)
    }
    /// ViT-L/14 with 4 registers (VGGT-1B's patch embed).
    pub fn vit_large_reg4() -> Self {
        Self::variant(1024, 24, 16, 4)
    }
    /// ViT-g/14 with 4 registers.
    pub fn vit_giant_reg4() -> Self {
        Self::variant(1536, 40, 24, 4)
    }
}

/// PyTorch's antialiased cubic filter (Keys, a = −0.5, "for compatibility with PIL").
fn cubic_aa(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// Plain bicubic convolution weights (Keys, a = −0.75, PyTorch's non-antialiased kernel).
fn cubic_weights(t: f64) -> [f64; 4] {
    let a = -0.75;
    let c1 = |x: f64| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
    let c2 = |x: f64| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
    [c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t)]
}

/// Row `i` of the `(n_out × n_in)` interpolation matrix: antialiased, as `_compute_indices_weights_aa`
/// with `scale = n_in / n_out`.
pub fn aa_matrix(n_in: usize, n_out: usize) -> Vec<Vec<f64>> {
    let scale = n_in as f64 / n_out as f64;
    let (support, inv) = if scale >= 1.0 {
        (2.0 * scale, 1.0 / scale)
    } else {
        (2.0, 1.0)
    };
    (0..n_out)
        .map(|i| {
            let center = scale * (i as f64 + 0.5);
            // C++ truncation towards zero, as the reference casts to int64.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(n_in as i64) as usize;
            let w: Vec<f64> = (xmin..xmax)
                .map(|j| cubic_aa((j as f64 - center + 0.5) * inv))
                .collect();
            let total: f64 = w.iter().sum();
            let mut row = vec![0.0; n_in];
            for (j, wj) in (xmin..xmax).zip(w) {
                row[j] = if total != 0.0 { wj / total } else { wj };
            }
            row
        })
        .collect()
}

/// The `(n_out × n_in)` matrix of plain bicubic interpolation with coordinate scale `scale`
/// (`1/scale_factor`), borders replicated.
pub fn bicubic_matrix(n_in: usize, n_out: usize, scale: f64) -> Vec<Vec<f64>> {
    (0..n_out)
        .map(|i| {
            let src = scale * (i as f64 + 0.5) - 0.5;
            let x0 = src.floor();
            let w = cubic_weights(src - x0);
            let mut row = vec![0.0; n_in];
            for (k, wk) in w.iter().enumerate() {
                let j = (x0 as i64 - 1 + k as i64).clamp(0, n_in as i64 - 1) as usize;
                row[j] += wk;
            }
            row
        })
        .collect()
}

fn matrix(rows: &[Vec<f64>], dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
    let (r, c) = (rows.len(), rows.first().map_or(0, Vec::len));
    Tensor::from_vec(
        rows.iter().flatten().copied().collect::<Vec<_>>(),
        (r, c),
        dev,
    )?
    .to_dtype(dtype)
}

/// DINOv2 backbone.
pub struct DinoV2 {
    cfg: Config,
    cls_token: Tensor,
    pos_embed: Tensor,
    register_tokens: Option<Tensor>,
    proj_w: Tensor,
    proj_b: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

impl DinoV2 {
    /// Builds the backbone from `vb` (DINOv2 key names).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let c = cfg.embed_dim;
        if cfg.num_heads == 0 || !c.is_multiple_of(cfg.num_heads) {
            return Err(Error::Config {
                model: "dinov2",
                field: "num_heads",
                value: cfg.num_heads.to_string(),
                expected: format!("a divisor of embed_dim {c}"),
            });
        }
        let n0 = cfg.native_grid * cfg.native_grid;
        let tn = Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let bound = 1.0 / ((3 * PATCH * PATCH) as f64).sqrt();
        Ok(Self {
            cls_token: vb.get_with_hints(
                (1, 1, c),
                "cls_token",
                Init::Randn {
                    mean: 0.0,
                    stdev: 1e-6,
                },
            )?,
            pos_embed: vb.get_with_hints((1, n0 + 1, c), "pos_embed", tn)?,
            register_tokens: if cfg.num_register_tokens > 0 {
                Some(vb.get_with_hints(
                    (1, cfg.num_register_tokens, c),
                    "register_tokens",
                    Init::Randn {
                        mean: 0.0,
                        stdev: 1e-6,
                    },
                )?)
            } else {
                None
            },
            proj_w: vb.pp("patch_embed.proj").get_with_hints(
                (c, 3, PATCH, PATCH),
                "weight",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
            proj_b: vb.pp("patch_embed.proj").get_with_hints(
                c,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
            blocks: (0..cfg.depth)
                .map(|i| {
                    Block::new(
                        c,
                        cfg.num_heads,
                        4.0,
                        false,
                        1e-6,
                        cfg.ls_init,
                        vb.pp("blocks").pp(i),
                    )
                })
                .collect::<candle_core::Result<_>>()?,
            norm: LayerNorm::new(c, 1e-6, vb.pp("norm"))?,
            cfg: cfg.clone(),
        })
    }

    /// The architecture.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Positional embedding of the patches for an `h × w` patch grid, `(1, h·w, C)`.
    pub fn patch_pos_embed(&self, h: usize, w: usize) -> Result<Tensor> {
        let n = self.cfg.native_grid;
        let c = self.cfg.embed_dim;
        let grid = self.pos_embed.narrow(1, 1, n * n)?.reshape((n, n, c))?;
        if (h, w) == (n, n) {
            return Ok(grid.reshape((1, n * n, c))?);
        }
        let (dt, dev) = (grid.dtype(), grid.device());
        let (ah, aw) = match self.cfg.interpolation {
            Interpolation::Antialias => (aa_matrix(n, h), aa_matrix(n, w)),
            Interpolation::Bicubic { offset } => (
                bicubic_matrix(n, h, n as f64 / (h as f64 + offset)),
                bicubic_matrix(n, w, n as f64 / (w as f64 + offset)),
            ),
        };
        let (ah, aw) = (matrix(&ah, dt, dev)?, matrix(&aw, dt, dev)?);
        // rows: (h × n) · (n, n·C) ; then columns per row.
        let rows = ah.matmul(&grid.reshape((n, n * c))?)?.reshape((h * n, c))?; // (h, n, C) flattened
        let rows = rows.reshape((h, n, c))?.transpose(1, 2)?.contiguous()?; // (h, C, n)
        let out = rows.broadcast_matmul(&aw.t()?)?; // (h, C, w)
        Ok(out.transpose(1, 2)?.contiguous()?.reshape((1, h * w, c))?)
    }

    /// Normalised patch tokens `(b, h/14 · w/14, C)` of ImageNet-normalised images `(b, 3, h, w)`.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (b, ch, h, w) = images.dims4()?;
        if ch != 3 || h % PATCH != 0 || w % PATCH != 0 || h == 0 || w == 0 {
            return Err(Error::Shape {
                model: "dinov2",
                input: "images",
                actual: images.dims().to_vec(),
                expected: "(b, 3, h, w) with h and w positive multiples of 14".into(),
            });
        }
        let (gh, gw) = (h / PATCH, w / PATCH);
        let c = self.cfg.embed_dim;
        let x = r3dp_nn::conv::conv2d(images, &self.proj_w, Some(&self.proj_b), PATCH, 0)?;
        let x = x.flatten_from(2)?.transpose(1, 2)?; // (b, gh·gw, C)
        let cls = (self
            .cls_token
            .broadcast_add(&self.pos_embed.narrow(1, 0, 1)?)?)
        .broadcast_as((b, 1, c))?;
        let x = x.broadcast_add(&self.patch_pos_embed(gh, gw)?)?;
        let mut parts = vec![cls.contiguous()?];
        if let Some(r) = &self.register_tokens {
            parts.push(
                r.broadcast_as((b, self.cfg.num_register_tokens, c))?
                    .contiguous()?,
            );
        }
        parts.push(x.contiguous()?);
        let mut x = Tensor::cat(&parts, 1)?;
        for blk in &self.blocks {
            x = blk.forward(&x, None)?;
        }
        let x = self.norm.forward(&x)?;
        let skip = 1 + self.cfg.num_register_tokens;
        Ok(x.narrow(1, skip, gh * gw)?)
    }
}

/// ImageNet normalisation of images in [0, 1], `(b, 3, h, w)`.
pub fn imagenet_normalize(images: &Tensor) -> Result<Tensor> {
    let (dev, dt) = (images.device(), images.dtype());
    let mean = Tensor::new(&[0.485f64, 0.456, 0.406], dev)?
        .to_dtype(dt)?
        .reshape((1, 3, 1, 1))?;
    let std = Tensor::new(&[0.229f64, 0.224, 0.225], dev)?
        .to_dtype(dt)?
        .reshape((1, 3, 1, 1))?;
    Ok(images.broadcast_sub(&mean)?.broadcast_div(&std)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    fn small() -> Config {
        Config {
            embed_dim: 16,
            depth: 2,
            num_heads: 2,
            num_register_tokens: 4,
            native_grid: 4,
            interpolation: Interpolation::Antialias,
            ls_init: 0.5,
        }
    }

    #[test]
    fn interpolation_is_the_identity_on_the_native_grid() {
        for m in [aa_matrix(37, 37), bicubic_matrix(37, 37, 1.0)] {
            for (i, row) in m.iter().enumerate() {
                for (j, &v) in row.iter().enumerate() {
                    assert!(
                        (v - f64::from(u8::from(i == j))).abs() < 1e-12,
                        "({i}, {j}) = {v}"
                    );
                }
            }
        }
    }

    #[test]
    fn antialiased_downsampling_matches_the_hand_computed_case() {
        // 4 → 2: scale 2, support 4, centre 1.0 for output 0; taps at (j − 0.5)/2 for j = 0..4:
        // f(−0.25) = f(0.25) = 0.8671875, f(0.75) = 0.2265625, f(1.25) = −0.0703125; sum 1.890625.
        let m = aa_matrix(4, 2);
        let want = [0.8671875, 0.8671875, 0.2265625, -0.0703125].map(|v| v / 1.890625);
        for (g, w) in m[0].iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{:?}", m[0]);
        }
        // Output 1 mirrors output 0.
        assert!((m[1][3] - want[0]).abs() < 1e-12 && (m[1][0] - want[3]).abs() < 1e-12);
        // Rows sum to one.
        for r in aa_matrix(37, 12) {
            assert!((r.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn non_square_grid_keeps_rows_from_height_and_columns_from_width() {
        // pos_embed = (row, col) in channels 0 and 1; a 4×4 → 2×4 resize keeps columns exactly.
        let cfg = small();
        let n = cfg.native_grid;
        let mut pe = vec![0.0f32; (n * n + 1) * cfg.embed_dim];
        for r in 0..n {
            for c in 0..n {
                let t = 1 + r * n + c;
                pe[t * cfg.embed_dim] = r as f32;
                pe[t * cfg.embed_dim + 1] = c as f32;
            }
        }
        let vm = VarMap::new();
        let vb = r3dp_nn::seeded_vars(0, &vm, DType::F32, &Device::Cpu);
        let model = DinoV2::new(&cfg, vb).unwrap();
        let pos = vm.data().lock().unwrap()["pos_embed"].clone();
        pos.set(&Tensor::from_vec(pe, (1, n * n + 1, cfg.embed_dim), &Device::Cpu).unwrap())
            .unwrap();
        let p = model
            .patch_pos_embed(2, 4)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (i, tok) in p.iter().enumerate() {
            let (r, c) = (i / 4, i % 4);
            assert!((tok[1] - c as f32).abs() < 1e-5, "column of token {i}");
            let row_want: f64 = aa_matrix(4, 2)[r]
                .iter()
                .enumerate()
                .map(|(j, w)| w * j as f64)
                .sum();
            assert!((tok[0] as f64 - row_want).abs() < 1e-5, "row of token {i}");
        }
    }

    #[test]
    fn forward_shapes_and_bad_inputs() {
        let m = DinoV2::new(
            &small(),
            r3dp_nn::seeded_var_builder(1, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let x = Tensor::zeros((2, 3, 28, 42), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(m.forward(&x).unwrap().dims(), &[2, 6, 16]);
        let e = m
            .forward(&Tensor::zeros((1, 3, 30, 42), DType::F32, &Device::Cpu).unwrap())
            .unwrap_err();
        assert!(e.to_string().contains("multiples of 14"), "{e}");
    }

    #[test]
    fn every_parameter_receives_a_gradient() {
        let vm = VarMap::new();
        let m = DinoV2::new(
            &small(),
            r3dp_nn::seeded_vars(2, &vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let x = Tensor::from_vec(
            r3dp_nn::init::randn_f32(3, 2 * 3 * 28 * 42),
            (2, 3, 28, 42),
            &Device::Cpu,
        )
        .unwrap();
        let g = m
            .forward(&x)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let missing = r3dp_nn::gradcheck::missing_grads(&vm, &g);
        assert!(missing.is_empty(), "no gradient for {missing:?}");
    }

    #[test]
    fn patch_embed_and_interpolated_pos_embed_gradients_match_finite_differences() {
        let cfg = Config {
            depth: 1,
            ..small()
        };
        let vm = VarMap::new();
        let m = DinoV2::new(&cfg, r3dp_nn::seeded_vars(4, &vm, DType::F64, &Device::Cpu)).unwrap();
        let x = candle_core::Var::from_tensor(
            &Tensor::from_vec(
                r3dp_nn::init::randn_f32(5, 3 * 28 * 42)
                    .into_iter()
                    .map(f64::from)
                    .collect::<Vec<_>>(),
                (1, 3, 28, 42),
                &Device::Cpu,
            )
            .unwrap(),
        )
        .unwrap();
        let mut vars = vec![x];
        vars.extend(vm.all_vars());
        let r = r3dp_nn::gradcheck::check(
            |t| m.forward(&t[0]).map_err(candle_core::Error::wrap),
            &vars,
            4,
        )
        .unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }
}
