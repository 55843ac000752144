//! Normalisation and attention primitives with correct gradients.
//!
//! Each function uses candle's fused kernel when nothing in its inputs is tracked for backprop
//! (inference), and a composition of differentiable ops otherwise: the fused kernels of candle 0.11.1
//! record no backward op, so gradients would silently stop there.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::VarBuilder;

fn tracked(ts: &[Option<&Tensor>]) -> bool {
    ts.iter().flatten().any(|t| t.track_op())
}

/// LayerNorm over the last dimension, `(x − mean) / sqrt(var + eps) · weight + bias`.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    // The fused kernel has no f64 version (and no backward).
    if let Some(b) = bias
        && x.dtype() != candle_core::DType::F64
        && !tracked(&[Some(x), Some(weight), Some(b)])
    {
        return candle_nn::ops::layer_norm(&x.contiguous()?, weight, b, eps as f32);
    }
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let y = xc
        .broadcast_div(&(var + eps)?.sqrt()?)?
        .broadcast_mul(weight)?;
    match bias {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// A LayerNorm layer (keys `weight`, `bias`), PyTorch semantics.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Option<Tensor>,
    eps: f64,
}

impl LayerNorm {
    /// Loads `weight` and `bias` of size `dim` (init 1 and 0).
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.))?,
            bias: Some(vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.))?),
            eps,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm(x, &self.weight, self.bias.as_ref(), self.eps)
    }
}

/// Scaled dot-product attention `softmax(q kᵀ / sqrt(d)) v` for `(…, n, d)` tensors.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let d = q.dim(D::Minus1)?;
    let logits = (q.contiguous()?.matmul(&k.t()?.contiguous()?)? / (d as f64).sqrt())?;
    softmax_last_dim(&logits)?.matmul(&v.contiguous()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check;
    use candle_core::{DType, Device, Var};

    fn var(seed: u64, shape: &[usize]) -> Var {
        crate::gradcheck::randn_var_f64(seed, shape)
    }

    #[test]
    fn fused_and_composed_layer_norm_agree() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(crate::init::randn_f32(1, 2 * 3 * 8), (2, 3, 8), &dev).unwrap();
        let w = Tensor::from_vec(crate::init::randn_f32(2, 8), 8, &dev).unwrap();
        let b = Tensor::from_vec(crate::init::randn_f32(3, 8), 8, &dev).unwrap();
        let fused = layer_norm(&x, &w, Some(&b), 1e-6).unwrap();
        let xv = Var::from_tensor(&x).unwrap();
        let composed = layer_norm(xv.as_tensor(), &w, Some(&b), 1e-6).unwrap();
        let d = (fused - composed)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-5, "{d}");
    }

    #[test]
    fn layer_norm_gradients_match_finite_differences() {
        let (x, w, b) = (var(1, &[2, 3, 8]), var(2, &[8]), var(3, &[8]));
        let r = check(
            |t| layer_norm(&t[0], &t[1], Some(&t[2]), 1e-6),
            &[x, w, b],
            24,
        )
        .unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }

    #[test]
    fn attention_gradients_match_finite_differences() {
        let (q, k, v) = (var(4, &[2, 5, 4]), var(5, &[2, 7, 4]), var(6, &[2, 7, 4]));
        let r = check(|t| attention(&t[0], &t[1], &t[2]), &[q, k, v], 24).unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
        let _ = DType::F64;
    }
}
