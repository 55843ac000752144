//! Transformer pieces shared by DINOv2, VGGT's alternating-attention aggregator, TFPNet and MVFF, named
//! as in the official code (`vggt/layers/{block,attention,mlp,layer_scale,rope}.py`, DINOv2's
//! `layers/`): `norm1`, `attn.{qkv,q_norm,k_norm,proj}`, `ls1.gamma`, `norm2`, `mlp.{fc1,fc2}`,
//! `ls2.gamma`.
//!
//! Pre-norm block: `x ← x + ls1·attn(norm1(x))`, `x ← x + ls2·mlp(norm2(x))`; erf-form GELU (in f32
//! inference a vectorised one within 1e-6 of it, `r3dp_nn::ops::gelu_erf`); optional per-head q/k
//! LayerNorm and 2-D RoPE (VGGT). All norms and softmaxes go through `r3dp_nn::ops`, so the blocks
//! train with correct gradients.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use r3dp_nn::ops::{LayerNorm, attention};

/// A linear layer with PyTorch's default init bounds (`U(±1/√in)`), keys `weight`, `bias`.
pub fn linear(c_in: usize, c_out: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (c_in as f64).sqrt();
    let w = vb.get_with_hints(
        (c_out, c_in),
        "weight",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    let b = if bias {
        Some(vb.get_with_hints(
            c_out,
            "bias",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?)
    } else {
        None
    };
    Ok(Linear::new(w, b))
}

/// 2-D rotary embedding of VGGT (`RotaryPositionEmbedding2D`): the head splits into a y half and an x
/// half; within each half, channels `j` and `j + half/2` rotate together by `pos · 100^(−2j/half)`
/// ("rotate half" pairing).
#[derive(Debug, Clone)]
pub struct Rope2d {
    /// cos, sin for y and x, each `(n, half)`.
    tables: [Tensor; 4],
}

impl Rope2d {
    /// Tables for `positions[i] = (y, x)` of every token and heads of `head_dim` (a multiple of 4).
    pub fn new(
        positions: &[(usize, usize)],
        head_dim: usize,
        base: f64,
        vb_dtype: candle_core::DType,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        if !head_dim.is_multiple_of(4) {
            candle_core::bail!("rope2d: head_dim {head_dim} is not a multiple of 4");
        }
        let half = head_dim / 2;
        let q = half / 2;
        let inv: Vec<f64> = (0..q)
            .map(|j| base.powf(-((2 * j) as f64) / half as f64))
            .collect();
        let table = |axis: fn(&(usize, usize)) -> usize, f: fn(f64) -> f64| -> Result<Tensor> {
            let v: Vec<f64> = positions
                .iter()
                .flat_map(|p| {
                    let pos = axis(p) as f64;
                    (0..half).map(|c| f(pos * inv[c % q])).collect::<Vec<_>>()
                })
                .collect();
            Tensor::from_vec(v, (positions.len(), half), dev)?.to_dtype(vb_dtype)
        };
        Ok(Self {
            tables: [
                table(|p| p.0, f64::cos)?,
                table(|p| p.0, f64::sin)?,
                table(|p| p.1, f64::cos)?,
                table(|p| p.1, f64::sin)?,
            ],
        })
    }

    /// VGGT's positions for `special` tokens at (0, 0) followed by an `h × w` patch grid shifted by +1.
    pub fn vggt_positions(special: usize, h: usize, w: usize) -> Vec<(usize, usize)> {
        let mut p = vec![(0, 0); special];
        p.extend((0..h).flat_map(|y| (0..w).map(move |x| (y + 1, x + 1))));
        p
    }

    /// Rotates `x` `(…, n, head_dim)`; `n` must be a multiple of the table length (repeated per frame).
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let d = x.dim(D::Minus1)?;
        let n = x.dim(D::Minus2)?;
        let half = d / 2;
        let rot = |t: &Tensor, cos: &Tensor, sin: &Tensor| -> Result<Tensor> {
            let reps = n / cos.dim(0)?;
            let (cos, sin) = if reps > 1 {
                (
                    Tensor::cat(&vec![cos; reps], 0)?,
                    Tensor::cat(&vec![sin; reps], 0)?,
                )
            } else {
                (cos.clone(), sin.clone())
            };
            let q = t.dim(D::Minus1)? / 2;
            let rh = Tensor::cat(
                &[
                    &t.narrow(D::Minus1, q, q)?.neg()?,
                    &t.narrow(D::Minus1, 0, q)?,
                ],
                D::Minus1,
            )?;
            t.broadcast_mul(&cos)? + rh.broadcast_mul(&sin)?
        };
        let y = rot(
            &x.narrow(D::Minus1, 0, half)?,
            &self.tables[0],
            &self.tables[1],
        )?;
        let xh = rot(
            &x.narrow(D::Minus1, half, half)?,
            &self.tables[2],
            &self.tables[3],
        )?;
        Tensor::cat(&[&y, &xh], D::Minus1)
    }
}

/// Multi-head self-attention with fused `qkv`, optional q/k norm and RoPE.
#[derive(Debug, Clone)]
pub struct Attention {
    qkv: Linear,
    proj: Linear,
    q_norm: Option<LayerNorm>,
    k_norm: Option<LayerNorm>,
    num_heads: usize,
}

impl Attention {
    /// `qk_norm`: per-head LayerNorm (eps 1e-5) on q and k, as VGGT's aggregator.
    pub fn new(dim: usize, num_heads: usize, qk_norm: bool, vb: VarBuilder) -> Result<Self> {
        if num_heads == 0 || !dim.is_multiple_of(num_heads) {
            candle_core::bail!("attention: dim {dim} is not divisible by {num_heads} heads");
        }
        let hd = dim / num_heads;
        Ok(Self {
            qkv: linear(dim, 3 * dim, true, vb.pp("qkv"))?,
            proj: linear(dim, dim, true, vb.pp("proj"))?,
            q_norm: if qk_norm {
                Some(LayerNorm::new(hd, 1e-5, vb.pp("q_norm"))?)
            } else {
                None
            },
            k_norm: if qk_norm {
                Some(LayerNorm::new(hd, 1e-5, vb.pp("k_norm"))?)
            } else {
                None
            },
            num_heads,
        })
    }

    /// `x` `(b, n, dim)`.
    pub fn forward(&self, x: &Tensor, rope: Option<&Rope2d>) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let h = self.num_heads;
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, h, c / h))?
            .permute((2, 0, 3, 1, 4))?;
        let (mut q, mut k, v) = (qkv.get(0)?, qkv.get(1)?, qkv.get(2)?);
        if let (Some(qn), Some(kn)) = (&self.q_norm, &self.k_norm) {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        if let Some(r) = rope {
            q = r.apply(&q)?;
            k = r.apply(&k)?;
        }
        let o = attention(&q, &k, &v)?.transpose(1, 2)?.reshape((b, n, c))?;
        self.proj.forward(&o)
    }
}

/// Multi-head cross-attention: queries from `x`, keys and values from `context` (keys `q`, `k`, `v`,
/// `proj`).
#[derive(Debug, Clone)]
pub struct CrossAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    proj: Linear,
    num_heads: usize,
}

impl CrossAttention {
    /// `dim` for queries and output, `ctx_dim` for the context.
    pub fn new(dim: usize, ctx_dim: usize, num_heads: usize, vb: VarBuilder) -> Result<Self> {
        if num_heads == 0 || !dim.is_multiple_of(num_heads) {
            candle_core::bail!("cross-attention: dim {dim} is not divisible by {num_heads} heads");
        }
        Ok(Self {
            q: linear(dim, dim, true, vb.pp("q"))?,
            k: linear(ctx_dim, dim, true, vb.pp("k"))?,
            v: linear(ctx_dim, dim, true, vb.pp("v"))?,
            proj: linear(dim, dim, true, vb.pp("proj"))?,
            num_heads,
        })
    }

    /// `x` `(b, n, dim)`, `context` `(b, m, ctx_dim)` → `(b, n, dim)`.
    pub fn forward(&self, x: &Tensor, context: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let m = context.dim(1)?;
        let h = self.num_heads;
        let heads = |t: Tensor, len: usize| t.reshape((b, len, h, c / h))?.transpose(1, 2);
        let q = heads(self.q.forward(x)?, n)?;
        let k = heads(self.k.forward(context)?, m)?;
        let v = heads(self.v.forward(context)?, m)?;
        let o = attention(&q, &k, &v)?.transpose(1, 2)?.reshape((b, n, c))?;
        self.proj.forward(&o)
    }
}

/// `fc1 → GELU (erf) → fc2`.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    /// Hidden width `hidden`.
    pub fn new(dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: linear(dim, hidden, true, vb.pp("fc1"))?,
            fc2: linear(hidden, dim, true, vb.pp("fc2"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2
            .forward(&r3dp_nn::ops::gelu_erf(&self.fc1.forward(x)?)?)
    }
}

/// Pre-norm transformer block with LayerScale.
#[derive(Debug, Clone)]
pub struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Tensor,
}

impl Block {
    /// `eps`: 1e-6 in DINOv2, 1e-5 in VGGT's aggregator. `ls_init`: LayerScale init (1.0 DINOv2 in
    /// VGGT, 0.01 aggregator) — only used for fresh weights.
    pub fn new(
        dim: usize,
        num_heads: usize,
        mlp_ratio: f64,
        qk_norm: bool,
        eps: f64,
        ls_init: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(dim, eps, vb.pp("norm1"))?,
            attn: Attention::new(dim, num_heads, qk_norm, vb.pp("attn"))?,
            ls1: vb
                .pp("ls1")
                .get_with_hints(dim, "gamma", Init::Const(ls_init))?,
            norm2: LayerNorm::new(dim, eps, vb.pp("norm2"))?,
            mlp: Mlp::new(dim, (dim as f64 * mlp_ratio) as usize, vb.pp("mlp"))?,
            ls2: vb
                .pp("ls2")
                .get_with_hints(dim, "gamma", Init::Const(ls_init))?,
        })
    }

    /// `x` `(b, n, dim)`.
    pub fn forward(&self, x: &Tensor, rope: Option<&Rope2d>) -> Result<Tensor> {
        let x = (x + self
            .attn
            .forward(&self.norm1.forward(x)?, rope)?
            .broadcast_mul(&self.ls1)?)?;
        &x + self
            .mlp
            .forward(&self.norm2.forward(&x)?)?
            .broadcast_mul(&self.ls2)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    fn var64(seed: u64, shape: &[usize]) -> Var {
        r3dp_nn::gradcheck::randn_var_f64(seed, shape)
    }

    #[test]
    fn rope2d_hand_computed_case() {
        // head_dim 4: y half = channels 0..2 (pair (0, 1)), x half = channels 2..4 (pair (2, 3)),
        // one frequency per half: 100^0 = 1. Token at (y, x) = (1, 2).
        let r = Rope2d::new(&[(1, 2)], 4, 100.0, DType::F64, &Device::Cpu).unwrap();
        let t = Tensor::new(&[[1.0f64, 2.0, 3.0, 4.0]], &Device::Cpu).unwrap();
        let got = r.apply(&t).unwrap().to_vec2::<f64>().unwrap()[0].clone();
        let (c1, s1, c2, s2) = (1f64.cos(), 1f64.sin(), 2f64.cos(), 2f64.sin());
        let want = [
            1.0 * c1 - 2.0 * s1,
            2.0 * c1 + 1.0 * s1,
            3.0 * c2 - 4.0 * s2,
            4.0 * c2 + 3.0 * s2,
        ];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{got:?} vs {want:?}");
        }
        // Special tokens at (0, 0) are not rotated; patches start at (1, 1).
        assert_eq!(
            Rope2d::vggt_positions(5, 2, 3)[..6],
            [(0, 0), (0, 0), (0, 0), (0, 0), (0, 0), (1, 1)]
        );
        assert_eq!(Rope2d::vggt_positions(5, 2, 3)[10], (2, 3));
    }

    #[test]
    fn rope2d_attention_depends_only_on_relative_positions() {
        let dev = Device::Cpu;
        let q = var64(1, &[1, 1, 1, 8]).as_tensor().clone();
        let k = var64(2, &[1, 1, 1, 8]).as_tensor().clone();
        let dot = |pq: (usize, usize), pk: (usize, usize)| -> f64 {
            let rq = Rope2d::new(&[pq], 8, 100.0, DType::F64, &dev)
                .unwrap()
                .apply(&q)
                .unwrap();
            let rk = Rope2d::new(&[pk], 8, 100.0, DType::F64, &dev)
                .unwrap()
                .apply(&k)
                .unwrap();
            (rq * rk)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        assert!((dot((1, 2), (3, 5)) - dot((4, 4), (6, 7))).abs() < 1e-12);
    }

    #[test]
    fn aggregator_block_gradients_match_finite_differences() {
        let vm = VarMap::new();
        let dev = Device::Cpu;
        let blk = Block::new(
            16,
            2,
            2.0,
            true,
            1e-5,
            0.5,
            r3dp_nn::seeded_vars(4, &vm, DType::F64, &dev),
        )
        .unwrap();
        let rope =
            Rope2d::new(&Rope2d::vggt_positions(1, 2, 2), 8, 100.0, DType::F64, &dev).unwrap();
        let mut vars = vec![var64(5, &[2, 5, 16])];
        vars.extend(vm.all_vars());
        assert_eq!(
            vars.len(),
            1 + 18,
            "every parameter of the block is checked"
        );
        let r = r3dp_nn::gradcheck::check(|t| blk.forward(&t[0], Some(&rope)), &vars, 6).unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }

    #[test]
    fn cross_attention_gradients_match_finite_differences() {
        let vm = VarMap::new();
        let ca = CrossAttention::new(
            8,
            6,
            2,
            r3dp_nn::seeded_vars(6, &vm, DType::F64, &Device::Cpu),
        )
        .unwrap();
        let mut vars = vec![var64(7, &[2, 3, 8]), var64(8, &[2, 5, 6])];
        vars.extend(vm.all_vars());
        let r = r3dp_nn::gradcheck::check(|t| ca.forward(&t[0], &t[1]), &vars, 8).unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }
}
