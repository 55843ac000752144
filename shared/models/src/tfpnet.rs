//! TFPNet, R3DP's fast system (paper §4.2, eq. `fastsystem`): `F_t = G(F_{t−1}, I_t)`, predicting the
//! slow feature (VGGT aggregator tokens at the tap layers) of the current frame from the previous
//! feature — the last R3DF, or the S3DF at a key frame — and the current images.
//!
//! Architecture as the paper describes it: a DINOv2-S backbone per view → alternating-attention blocks
//! (VGGT-style frame / global pairs with q/k norm and 2-D RoPE) for cross-view aggregation →
//! cross-attention from those tokens to the previous feature → one linear head per tap layer. The
//! paper does not give the head's form; here each head predicts a *residual* on the previous feature,
//! `F_t[tap] = F_{t−1}[tap] + head_tap(x)`, so an untrained network starts as "features persist".
//!
//! Feature contract (S3DF / R3DF): `(taps, V, P, D)` with `P = (H/14)·(W/14)` **patch tokens only** —
//! VGGT's camera and register tokens (`[:patch_start_idx]`) are dropped, since the fuser and the DPT
//! head only read patch tokens; `D = 2C` is VGGT's frame‖global width (2048 for VGGT-1B). TFPNet's own
//! patch grid equals VGGT's (both use 14-pixel patches), so token `i` of a view is the same image patch
//! in the input and the output.

use crate::block::{Block, CrossAttention, Mlp, Rope2d, linear};
use crate::dinov2::{self, DinoV2, PATCH};
use crate::{Error, Result};
use candle_core::{Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use r3dp_nn::ops::LayerNorm;

/// Architecture.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The per-view backbone.
    pub dino: dinov2::Config,
    /// Alternating frame/global block pairs (the paper: 4).
    pub aa_depth: usize,
    /// Heads of the alternating-attention and cross-attention blocks.
    pub num_heads: usize,
    /// Width of one teacher feature token (2C; 2048 for VGGT-1B).
    pub feature_dim: usize,
    /// Teacher tap layers, in order (VGGT-1B's DPT taps: 4, 11, 17, 23).
    pub taps: Vec<u32>,
}

impl Config {
    /// The paper's network: DINOv2-S with 12 blocks, 4 alternating-attention pairs, VGGT-1B targets.
    pub fn paper() -> Self {
        Self {
            dino: dinov2::Config::vit_small_reg4(),
            aa_depth: 4,
            num_heads: 6,
            feature_dim: 2048,
            taps: vec![4, 11, 17, 23],
        }
    }

    /// A network that runs in real time on one CPU core for the CPU VGGT preset's features.
    pub fn cpu_small(feature_dim: usize, taps: Vec<u32>) -> Self {
        Self {
            dino: dinov2::Config {
                embed_dim: 96,
                depth: 2,
                num_heads: 2,
                num_register_tokens: 4,
                native_grid: 37,
                interpolation: dinov2::Interpolation::Antialias,
                ls_init: 1.0,
            },
            aa_depth: 1,
            num_heads: 2,
            feature_dim,
            taps,
        }
    }
}

/// The top-level key prefixes of a TFPNet checkpoint (every tensor is under one of them).
pub const KEY_PREFIXES: [&str; 9] = [
    "dino.",
    "frame_blocks.",
    "global_blocks.",
    "cross_norm.",
    "prev_norm.",
    "cross_attn.",
    "mlp_norm.",
    "mlp.",
    "heads.",
];

/// The fast feature predictor.
pub struct Tfpnet {
    cfg: Config,
    dino: DinoV2,
    frame_blocks: Vec<Block>,
    global_blocks: Vec<Block>,
    cross_norm: LayerNorm,
    prev_norm: LayerNorm,
    cross_attn: CrossAttention,
    mlp_norm: LayerNorm,
    mlp: Mlp,
    heads: Vec<Linear>,
}

impl Tfpnet {
    /// Builds the network (keys `dino.*`, `frame_blocks.{i}`, `global_blocks.{i}`, `cross_norm`,
    /// `prev_norm`, `cross_attn`, `mlp_norm`, `mlp`, `heads.{t}`).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        if cfg.taps.is_empty() {
            return Err(Error::Config {
                model: "tfpnet",
                field: "taps",
                value: "[]".into(),
                expected: "at least one tap layer".into(),
            });
        }
        let c = cfg.dino.embed_dim;
        let ctx = cfg.taps.len() * cfg.feature_dim;
        let blocks = |kind: &str| -> candle_core::Result<Vec<Block>> {
            (0..cfg.aa_depth)
                .map(|i| Block::new(c, cfg.num_heads, 4.0, true, 1e-5, 0.01, vb.pp(kind).pp(i)))
                .collect()
        };
        Ok(Self {
            dino: DinoV2::new(&cfg.dino, vb.pp("dino"))?,
            frame_blocks: blocks("frame_blocks")?,
            global_blocks: blocks("global_blocks")?,
            cross_norm: LayerNorm::new(c, 1e-5, vb.pp("cross_norm"))?,
            prev_norm: LayerNorm::new(ctx, 1e-5, vb.pp("prev_norm"))?,
            cross_attn: CrossAttention::new(c, ctx, cfg.num_heads, vb.pp("cross_attn"))?,
            mlp_norm: LayerNorm::new(c, 1e-5, vb.pp("mlp_norm"))?,
            mlp: Mlp::new(c, 4 * c, vb.pp("mlp"))?,
            heads: (0..cfg.taps.len())
                .map(|t| linear(c, cfg.feature_dim, true, vb.pp("heads").pp(t)))
                .collect::<candle_core::Result<_>>()?,
            cfg: cfg.clone(),
        })
    }

    /// Loads trained weights (`r3dp train export`) by key name into the architecture `cfg`: every
    /// tensor must be there with its shape and every key under [`KEY_PREFIXES`] used, except
    /// `dino.mask_token` (DINOv2's masked pre-training token, never read here).
    pub fn load(path: &std::path::Path, cfg: &Config) -> Result<Self> {
        let (st, _) = crate::checkpoint::shapes(path)?;
        let (net, _) = crate::checkpoint::load(
            path,
            st,
            &KEY_PREFIXES,
            &["dino.mask_token"],
            candle_core::DType::F32,
            |vb| Self::new(cfg, vb),
        )?;
        Ok(net)
    }

    /// The architecture.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// `prev`: `(taps, V, P, D)` (last R3DF or the key frame's S3DF); `images`: `(V, 3, H, W)` in [0, 1].
    /// Returns the new feature, same shape as `prev`.
    pub fn forward(&self, prev: &Tensor, images: &Tensor) -> Result<Tensor> {
        let (v, _, h, w) = images.dims4()?;
        let (gh, gw) = (h / PATCH, w / PATCH);
        let n = gh * gw;
        let taps = self.cfg.taps.len();
        let d = self.cfg.feature_dim;
        if prev.dims() != [taps, v, n, d] {
            return Err(Error::Shape {
                model: "tfpnet",
                input: "prev",
                actual: prev.dims().to_vec(),
                expected: format!("[{taps} taps, {v} views, {n} patches ({gh}×{gw}), {d}]"),
            });
        }
        let c = self.cfg.dino.embed_dim;
        let mut x = self.dino.forward(&dinov2::imagenet_normalize(images)?)?; // (V, n, C)
        let rope = Rope2d::new(
            &Rope2d::vggt_positions(0, gh, gw),
            c / self.cfg.num_heads,
            100.0,
            x.dtype(),
            x.device(),
        )?;
        for (fb, gb) in self.frame_blocks.iter().zip(&self.global_blocks) {
            x = fb.forward(&x, Some(&rope))?;
            x = gb
                .forward(&x.reshape((1, v * n, c))?, Some(&rope))?
                .reshape((v, n, c))?;
        }
        let ctx = prev.permute((1, 2, 0, 3))?.reshape((v, n, taps * d))?;
        let ctx = self.prev_norm.forward(&ctx)?;
        let x = (&x
            + self
                .cross_attn
                .forward(&self.cross_norm.forward(&x)?, &ctx)?)?;
        let x = (&x + self.mlp.forward(&self.mlp_norm.forward(&x)?)?)?;
        let out: Vec<Tensor> = self
            .heads
            .iter()
            .enumerate()
            .map(|(t, head)| prev.get(t)? + head.forward(&x)?)
            .collect::<candle_core::Result<_>>()?;
        Ok(Tensor::stack(&out, 0)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    fn tiny() -> Config {
        Config {
            dino: dinov2::Config {
                embed_dim: 16,
                depth: 1,
                num_heads: 2,
                num_register_tokens: 4,
                native_grid: 4,
                interpolation: dinov2::Interpolation::Antialias,
                ls_init: 0.5,
            },
            aa_depth: 1,
            num_heads: 2,
            feature_dim: 8,
            taps: vec![1, 3],
        }
    }

    fn rand64(seed: u64, shape: &[usize]) -> Tensor {
        r3dp_nn::gradcheck::randn_f64(seed, shape)
    }

    #[test]
    fn predicts_a_feature_of_the_previous_features_shape() {
        let net = Tfpnet::new(
            &tiny(),
            r3dp_nn::seeded_var_builder(0, DType::F64, &Device::Cpu),
        )
        .unwrap();
        let prev = rand64(1, &[2, 2, 6, 8]);
        let images = rand64(2, &[2, 3, 28, 42]).affine(0.1, 0.5).unwrap();
        let out = net.forward(&prev, &images).unwrap();
        assert_eq!(out.dims(), prev.dims());
        let e = net
            .forward(&rand64(3, &[2, 2, 5, 8]), &images)
            .unwrap_err()
            .to_string();
        assert!(e.contains("6 patches (2×3)"), "{e}");
    }

    #[test]
    fn gradients_match_finite_differences() {
        let vm = VarMap::new();
        let net = Tfpnet::new(
            &tiny(),
            r3dp_nn::seeded_vars(4, &vm, DType::F64, &Device::Cpu),
        )
        .unwrap();
        let prev = Var::from_tensor(&rand64(5, &[2, 2, 6, 8])).unwrap();
        let images =
            Var::from_tensor(&rand64(6, &[2, 3, 28, 42]).affine(0.1, 0.5).unwrap()).unwrap();
        let mut vars = vec![prev, images];
        vars.extend(vm.all_vars());
        let r = r3dp_nn::gradcheck::check(
            |t| net.forward(&t[0], &t[1]).map_err(candle_core::Error::wrap),
            &vars,
            3,
        )
        .unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }
}
