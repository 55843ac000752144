//! Normalisation and attention primitives with correct gradients.
//!
//! Each function uses candle's fused kernel when nothing in its inputs is tracked for backprop
//! (inference), and a composition of differentiable ops otherwise: the fused kernels of candle 0.11.1
//! record no backward op, so gradients would silently stop there.

use crate::cpu::{Real, float_op, mean_rstd};
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, D, Layout, Module, Result, Shape, Tensor,
};
use candle_nn::VarBuilder;
use rayon::prelude::*;

fn tracked(ts: &[Option<&Tensor>]) -> bool {
    ts.iter().flatten().any(|t| t.track_op())
}

/// Whether the fused training op applies: something is tracked, the `R3dp` kernels are selected,
/// and the dtype is one the ops run in.
fn fused(ts: &[Option<&Tensor>]) -> bool {
    tracked(ts)
        && crate::kernels() == crate::Kernels::R3dp
        && ts.iter().flatten().all(|t| t.elem_count() > 0)
        && ts
            .iter()
            .flatten()
            .all(|t| matches!(t.dtype(), candle_core::DType::F32 | candle_core::DType::F64))
}

/// Rows per parallel task: whole rows, about four tasks per thread.
fn rows_per_task(rows: usize) -> usize {
    rows.div_ceil(4 * rayon::current_num_threads()).max(1)
}

/// Fused LayerNorm over the last axis (`d` wide): `(x, γ, β)` → `y`.
struct LayerNormOp {
    d: usize,
    eps: f64,
}

/// Its backward: `(x, γ, dy)` → `[dx (rows·d), dγ (d), dβ (d)]`, flat.
struct LayerNormGrad {
    d: usize,
    eps: f64,
}

fn layer_norm_fwd<T: Real>(x: &[T], w: &[T], b: &[T], d: usize, eps: f64) -> Vec<T> {
    let mut y = vec![T::ZERO; x.len()];
    let chunk = rows_per_task(x.len() / d) * d;
    y.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(y, x)| {
            for (yr, xr) in y.chunks_mut(d).zip(x.chunks(d)) {
                let (mean, rstd) = mean_rstd(xr, eps);
                for (((o, &v), &wv), &bv) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                    *o = T::from_f64((v.f64() - mean) * rstd * wv.f64() + bv.f64());
                }
            }
        });
    y
}

fn layer_norm_bwd<T: Real>(x: &[T], w: &[T], dy: &[T], d: usize, eps: f64) -> Vec<T> {
    let rows = x.len() / d;
    let chunk = rows_per_task(rows) * d;
    let mut dx = vec![T::ZERO; x.len()];
    let partial: Vec<(Vec<f64>, Vec<f64>)> = dx
        .par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk).zip(dy.par_chunks(chunk)))
        .map(|(dx, (x, dy))| {
            let (mut dw, mut db) = (vec![0.0; d], vec![0.0; d]);
            for ((dxr, xr), gr) in dx.chunks_mut(d).zip(x.chunks(d)).zip(dy.chunks(d)) {
                let (mean, rstd) = mean_rstd(xr, eps);
                let (mut m1, mut m2) = (0.0, 0.0);
                for (j, (&v, &g)) in xr.iter().zip(gr).enumerate() {
                    let (xh, g) = ((v.f64() - mean) * rstd, g.f64());
                    let gw = g * w[j].f64();
                    m1 += gw;
                    m2 += gw * xh;
                    dw[j] += g * xh;
                    db[j] += g;
                }
                let (m1, m2) = (m1 / d as f64, m2 / d as f64);
                for (j, (o, &v)) in dxr.iter_mut().zip(xr).enumerate() {
                    let xh = (v.f64() - mean) * rstd;
                    *o = T::from_f64(rstd * (gr[j].f64() * w[j].f64() - m1 - xh * m2));
                }
            }
            (dw, db)
        })
        .collect();
    let mut out = dx;
    let (mut dw, mut db) = (vec![0.0; d], vec![0.0; d]);
    for (pw, pb) in &partial {
        for j in 0..d {
            dw[j] += pw[j];
            db[j] += pb[j];
        }
    }
    out.extend(dw.into_iter().map(T::from_f64));
    out.extend(db.into_iter().map(T::from_f64));
    out
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "r3dp-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (d, eps) = (self.d, self.eps);
        let out = float_op!(self.name(), [(s1, l1, x), (s2, l2, w), (s3, l3, b)], {
            layer_norm_fwd(x, w, b, d, eps)
        });
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (d, n) = (self.d, x.elem_count());
        let packed =
            x.apply_op3_no_bwd(w, &grad.contiguous()?, &LayerNormGrad { d, eps: self.eps })?;
        Ok((
            Some(packed.narrow(0, 0, n)?.reshape(x.shape())?),
            Some(packed.narrow(0, n, d)?),
            Some(packed.narrow(0, n + d, d)?),
        ))
    }
}

impl CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "r3dp-layer-norm-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (d, eps) = (self.d, self.eps);
        let n = l1.shape().elem_count();
        let out = float_op!(self.name(), [(s1, l1, x), (s2, l2, w), (s3, l3, dy)], {
            layer_norm_bwd(x, w, dy, d, eps)
        });
        Ok((out, Shape::from(n + 2 * d)))
    }
}

/// ReLU whose backward is one pass, `g ⊙ [y > 0]` (PyTorch's: no gradient at exactly 0).
struct ReluOp;

/// Its backward: `(y, g)` → `g ⊙ [y > 0]`.
struct ReluGrad;

impl CustomOp1 for ReluOp {
    fn name(&self) -> &'static str {
        "r3dp-relu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(x: &[T]) -> Vec<T> {
            map_par(x, |v| if v > T::ZERO { v } else { T::ZERO })
        }
        let out = float_op!(self.name(), [(storage, layout, x)], run(x));
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad.contiguous()?, &ReluGrad)?))
    }
}

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "r3dp-relu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(y: &[T], g: &[T]) -> Vec<T> {
            map2_par(y, g, |yv, gv| if yv > T::ZERO { gv } else { T::ZERO })
        }
        let out = float_op!(self.name(), [(s1, l1, y), (s2, l2, g)], run(y, g));
        Ok((out, l1.shape().clone()))
    }
}

/// ReLU. Inference is candle's; in training one op each way (candle's backward builds a mask
/// tensor, converts it and multiplies: four passes per call, and it passes the gradient at 0).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if fused(&[Some(x)]) {
        x.contiguous()?.apply_op1(ReluOp)
    } else {
        x.relu()
    }
}

/// GELU (erf form), `x · Φ(x)`, with the analytic backward `Φ(x) + x · φ(x)`.
struct GeluOp;

/// Its backward: `(x, g)` → `g ⊙ (Φ(x) + x φ(x))`.
struct GeluGrad;

/// Elementwise over a slice, in chunks across the pool.
fn map_par<T: Real>(x: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    let mut y = vec![T::ZERO; x.len()];
    let chunk = x.len().div_ceil(4 * rayon::current_num_threads()).max(4096);
    y.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(y, x)| {
            for (o, &v) in y.iter_mut().zip(x) {
                *o = f(v);
            }
        });
    y
}

/// `f(a_i, b_i)` over two slices of one length, in chunks across the pool.
fn map2_par<T: Real>(a: &[T], b: &[T], f: impl Fn(T, T) -> T + Sync) -> Vec<T> {
    let mut y = vec![T::ZERO; a.len()];
    let chunk = a.len().div_ceil(4 * rayon::current_num_threads()).max(4096);
    y.par_chunks_mut(chunk)
        .zip(a.par_chunks(chunk).zip(b.par_chunks(chunk)))
        .for_each(|(y, (a, b))| {
            for ((o, &u), &v) in y.iter_mut().zip(a).zip(b) {
                *o = f(u, v);
            }
        });
    y
}

/// candle's `gelu_erf` kernel, step for step: `(erf(v / √2) + 1) · 0.5 · v`.
fn gelu<T: Real>(v: T) -> T {
    let h = T::from_f64(0.5);
    ((v * T::from_f64(std::f64::consts::FRAC_1_SQRT_2)).erf() + T::ONE) * h * v
}

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "r3dp-gelu-erf"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = float_op!(self.name(), [(storage, layout, x)], map_par(x, gelu));
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(&grad.contiguous()?, &GeluGrad)?))
    }
}

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "r3dp-gelu-erf-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(x: &[T], g: &[T]) -> Vec<T> {
            let inv_sqrt_2pi = 1.0 / (2.0 * std::f64::consts::PI).sqrt();
            map2_par(x, g, |v, gv| {
                let v64 = v.f64();
                let half = T::from_f64(std::f64::consts::FRAC_1_SQRT_2);
                let cdf = 0.5 * (1.0 + (v * half).erf().f64());
                let pdf = (-0.5 * v64 * v64).exp() * inv_sqrt_2pi;
                T::from_f64(gv.f64() * (cdf + v64 * pdf))
            })
        }
        let out = float_op!(self.name(), [(s1, l1, x), (s2, l2, g)], run(x, g));
        Ok((out, l1.shape().clone()))
    }
}

/// GELU, erf form (PyTorch's default `nn.GELU()`). In training one op with an exact analytic
/// backward (candle's runs ten elementwise passes with rounded constants). In f32 inference with
/// the `R3dp` kernels, [`gelu_f32`]: candle's kernel calls a scalar `erf` per element, which made
/// GELU a third of TFPNet's forward; otherwise candle's `gelu_erf`.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if fused(&[Some(x)]) {
        x.contiguous()?.apply_op1(GeluOp)
    } else if !x.track_op()
        && crate::kernels() == crate::Kernels::R3dp
        && x.dtype() == candle_core::DType::F32
        && x.elem_count() > 0
    {
        x.contiguous()?
            .apply_op1_no_bwd(&F32Map("r3dp-gelu-f32", gelu_f32))
    } else {
        x.gelu_erf()
    }
}

/// `eˣ` in f32 without a call or a branch, so that loops over it vectorise: Cody–Waite reduction
/// `x = k·ln 2 + r`, `|r| ≤ ln 2 / 2`, Cephes' `expf` polynomial for `eʳ`, and `2ᵏ` built in the
/// exponent bits. Relative error about 1e-7 over the clamped range `[−87, 88]`.
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Adding 1.5·2²³ rounds to an integer (round-to-nearest) in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let k = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    // ln 2 split in two, so `k · ln 2` is exact enough in f32.
    let r = x - k * 0.693_359_4 - k * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    // k ∈ [−126, 127] after the clamp: a normal power of two.
    e * f32::from_bits(((k as i32 + 127) as u32) << 23)
}

/// GELU of one f32, vectorisable: `½·x·(1 + erf(x/√2))` with `1 ± erf` from Abramowitz & Stegun
/// 7.1.26 (`erfc(z) ≈ t·P(t)·e^(−z²)`, `t = 1/(1 + p·z)`, absolute error ≤ 1.5e-7 — the
/// approximation PyTorch's vectorised CPU `erf` uses too). Within 1e-6·max(1, |x|) of the exact
/// GELU; NaN stays NaN, ±∞ give +∞ and −0.
#[inline(always)]
fn gelu_f32(x: f32) -> f32 {
    let z = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
    let erfc = poly * exp_f32(-(z * z));
    let one_plus_erf = if x >= 0.0 { 2.0 - erfc } else { erfc };
    // `max` keeps −∞ · 0 from becoming NaN; the NaN test keeps NaN from becoming a number.
    let y = 0.5 * x.max(f32::MIN) * one_plus_erf;
    if x.is_nan() { x } else { y }
}

/// Mish, `x · tanh(softplus(x))` (diffusion_policy's U-Net activation). In f32 inference with the
/// `R3dp` kernels one vectorisable pass ([`mish_f32`]) instead of candle-nn's five (`exp`, `+1`,
/// `log`, `tanh`, `·`); otherwise candle-nn's composition, which also carries the gradient.
pub fn mish(x: &Tensor) -> Result<Tensor> {
    if !x.track_op()
        && crate::kernels() == crate::Kernels::R3dp
        && x.dtype() == candle_core::DType::F32
        && x.elem_count() > 0
    {
        x.contiguous()?
            .apply_op1_no_bwd(&F32Map("r3dp-mish-f32", mish_f32))
    } else {
        candle_nn::ops::mish(x)
    }
}

/// Mish of one f32 without a call or a branch: with `n = eˣ`, `tanh(ln(1 + n)) = a / (a + 2)`,
/// `a = n·(n + 2)`. Above 20 the factor is 1 in f32; below −87 the product underflows to −0.
/// Within 1e-6·max(1, |x|) of the exact Mish; NaN stays NaN.
#[inline(always)]
fn mish_f32(x: f32) -> f32 {
    let n = exp_f32(x.min(20.0));
    let a = n * (n + 2.0);
    let y = x * a / (a + 2.0);
    let y = if x > 20.0 { x } else { y };
    if x < -87.0 { -0.0 } else { y }
}

/// An f32 map for inference ([`gelu_f32`], [`mish_f32`]) over the slice, in chunks across the pool;
/// generic over the function so that it inlines and the loop vectorises.
struct F32Map<F>(&'static str, F);

impl<F: Fn(f32) -> f32 + Send + Sync> CustomOp1 for F32Map<F> {
    fn name(&self) -> &'static str {
        self.0
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(x) = storage else {
            candle_core::bail!(
                "{}: f32 only, got {:?}",
                self.0,
                candle_core::backend::BackendStorage::dtype(storage)
            );
        };
        let x = crate::cpu::slice(x, layout, self.0)?;
        Ok((CpuStorage::F32(map_par(x, &self.1)), layout.shape().clone()))
    }
}

/// Softmax over the last axis with the analytic backward `dx = s ⊙ (g − Σ g ⊙ s)`.
struct SoftmaxOp;

/// Its backward: `(s, g)` → `dx`.
struct SoftmaxGrad(usize);

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "r3dp-softmax"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(x: &[T], d: usize) -> Vec<T> {
            let mut y = vec![T::ZERO; x.len()];
            let chunk = rows_per_task(x.len() / d) * d;
            y.par_chunks_mut(chunk)
                .zip(x.par_chunks(chunk))
                .for_each(|(y, x)| {
                    for (yr, xr) in y.chunks_mut(d).zip(x.chunks(d)) {
                        let m = xr.iter().map(|v| v.f64()).fold(f64::NEG_INFINITY, f64::max);
                        let mut sum = 0.0;
                        for (o, &v) in yr.iter_mut().zip(xr) {
                            let e = (v.f64() - m).exp();
                            sum += e;
                            *o = T::from_f64(e);
                        }
                        for o in yr.iter_mut() {
                            *o = T::from_f64(o.f64() / sum);
                        }
                    }
                });
            y
        }
        let d = *layout.dims().last().unwrap_or(&1);
        let out = float_op!(self.name(), [(storage, layout, x)], run(x, d));
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let d = res.dim(D::Minus1)?;
        Ok(Some(
            res.contiguous()?
                .apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxGrad(d))?,
        ))
    }
}

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "r3dp-softmax-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(s: &[T], g: &[T], d: usize) -> Vec<T> {
            let mut dx = vec![T::ZERO; s.len()];
            let chunk = rows_per_task(s.len() / d) * d;
            dx.par_chunks_mut(chunk)
                .zip(s.par_chunks(chunk).zip(g.par_chunks(chunk)))
                .for_each(|(dx, (s, g))| {
                    for ((o, sr), gr) in dx.chunks_mut(d).zip(s.chunks(d)).zip(g.chunks(d)) {
                        let dot: f64 = sr.iter().zip(gr).map(|(a, b)| a.f64() * b.f64()).sum();
                        for ((o, &sv), &gv) in o.iter_mut().zip(sr).zip(gr) {
                            *o = T::from_f64(sv.f64() * (gv.f64() - dot));
                        }
                    }
                });
            dx
        }
        let d = self.0;
        let out = float_op!(self.name(), [(s1, l1, s), (s2, l2, g)], run(s, g, d));
        Ok((out, l1.shape().clone()))
    }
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
    let d = x.dim(D::Minus1)?;
    // The fused op takes per-feature parameters of exactly `[d]`; other (broadcastable) shapes
    // take the composition.
    let per_feature = weight.dims() == [d] && bias.is_none_or(|b| b.dims() == [d]);
    if per_feature && fused(&[Some(x), Some(weight), bias]) {
        let zeros;
        let b = match bias {
            Some(b) => b,
            None => {
                zeros = weight.zeros_like()?;
                &zeros
            }
        };
        return x.contiguous()?.apply_op3(
            &weight.contiguous()?,
            &b.contiguous()?,
            LayerNormOp { d, eps },
        );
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
    if fused(&[Some(x)]) {
        x.contiguous()?.apply_op1(SoftmaxOp)
    } else if x.track_op() {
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

    /// The fused training ops against the compositions they replace (the `Candle` kernel set), at
    /// odd and even widths, with and without a bias: same outputs and same gradients.
    #[test]
    fn fused_layer_norm_and_softmax_match_the_compositions_at_odd_and_even_sizes() {
        for shape in [[2usize, 3, 8], [3, 5, 7], [1, 1, 33]] {
            let d = shape[2];
            let (x, w, b) = (var(7, &shape), var(8, &[d]), var(9, &[d]));
            let r = crate::gradcheck::randn_f64(10, &shape);
            let run = |k, bias: bool| {
                crate::set_kernels(k);
                let ln = layer_norm(
                    x.as_tensor(),
                    w.as_tensor(),
                    bias.then(|| b.as_tensor()),
                    1e-5,
                )
                .unwrap();
                let sm = softmax_last_dim(x.as_tensor()).unwrap();
                let g = ((&ln * &r).unwrap().sum_all().unwrap()
                    + (&sm * &r).unwrap().sum_all().unwrap())
                .unwrap()
                .backward()
                .unwrap();
                crate::set_kernels(crate::Kernels::R3dp);
                let mut ts = vec![
                    ln,
                    sm,
                    g.get(&x).unwrap().clone(),
                    g.get(&w).unwrap().clone(),
                ];
                if bias {
                    ts.push(g.get(&b).unwrap().clone());
                }
                ts
            };
            for bias in [true, false] {
                let (ours, theirs) = (
                    run(crate::Kernels::R3dp, bias),
                    run(crate::Kernels::Candle, bias),
                );
                for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                    let d = crate::gradcheck::max_abs_diff(a, b).unwrap();
                    assert!(
                        d < 1e-10,
                        "{shape:?} bias {bias}: output {i} differs by {d}"
                    );
                }
            }
        }
    }

    #[test]
    fn relu_matches_candle_forward_and_its_gradient_checks() {
        let x = var(15, &[2, 5, 9]);
        let plain = x.as_tensor().detach();
        assert_eq!(
            crate::gradcheck::max_abs_diff(&relu(x.as_tensor()).unwrap(), &plain.relu().unwrap())
                .unwrap(),
            0.0
        );
        let r = check(|t| relu(&t[0]), std::slice::from_ref(&x), 48).unwrap();
        assert!(r.max_rel_err < 1e-6, "{r:?}");
    }

    #[test]
    fn gelu_matches_candle_forward_bit_for_bit_and_its_gradient_checks() {
        let x32 = Tensor::from_vec(
            crate::init::randn_f32(13, 4 * 1001),
            (4, 1001),
            &candle_core::Device::Cpu,
        )
        .unwrap()
        .affine(3.0, 0.0)
        .unwrap();
        let v = Var::from_tensor(&x32).unwrap();
        let ours = gelu_erf(v.as_tensor()).unwrap();
        let theirs = x32.gelu_erf().unwrap();
        let d = (ours - theirs)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
        let x = var(14, &[3, 7, 5]);
        let r = check(|t| gelu_erf(&t[0]), std::slice::from_ref(&x), 48).unwrap();
        assert!(r.max_rel_err < 1e-6, "{r:?}");
    }

    #[test]
    fn softmax_and_unbiased_layer_norm_gradients_match_finite_differences() {
        let x = var(11, &[3, 4, 9]);
        let r = check(|t| softmax_last_dim(&t[0]), std::slice::from_ref(&x), 36).unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
        let w = var(12, &[9]);
        let r = check(|t| layer_norm(&t[0], &t[1], None, 1e-5), &[x, w], 36).unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }

    /// Dense over −12 … 12 (where the f32 activations bend) in steps of 1e-3, then `far`.
    fn activation_grid(far: &[f32]) -> Vec<f32> {
        let mut xs: Vec<f32> = (-12_000..=12_000).map(|i| i as f32 * 1e-3).collect();
        xs.extend_from_slice(far);
        xs
    }

    /// The worst `|f(x) − exact(x)| / max(1, |x|)` over `xs`, `exact` in f64.
    fn worst_error(xs: &[f32], f: impl Fn(f32) -> f32, exact: impl Fn(f64) -> f64) -> f64 {
        xs.iter()
            .map(|&x| (f64::from(f(x)) - exact(f64::from(x))).abs() / f64::from(x.abs()).max(1.0))
            .fold(0.0, f64::max)
    }

    #[test]
    fn f32_inference_gelu_is_within_1e6_of_the_exact_one_and_keeps_special_values() {
        // Sparse far out, both signs, and the smallest normals.
        let xs = activation_grid(&[
            -1e30,
            -87.5,
            -30.0,
            30.0,
            1e30,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
        ]);
        let worst = worst_error(&xs, gelu_f32, |x| {
            0.5 * x * (1.0 + candle_core::cpu::erf::erf_f64(x * std::f64::consts::FRAC_1_SQRT_2))
        });
        assert!(worst < 1e-6, "worst |Δ| / max(1, |x|) = {worst:e}");
        assert!(gelu_f32(f32::NAN).is_nan());
        assert_eq!(gelu_f32(f32::INFINITY), f32::INFINITY);
        let neg = gelu_f32(f32::NEG_INFINITY);
        assert!(neg == 0.0, "{neg}");
        assert_eq!(gelu_f32(0.0), 0.0);
        // Through the tensor API: inference takes it, the `Candle` set candle's kernel; each is
        // within the bound of the exact GELU, so of each other within twice it.
        let t = Tensor::from_vec(xs.clone(), xs.len(), &Device::Cpu).unwrap();
        let ours = gelu_erf(&t).unwrap();
        crate::set_kernels(crate::Kernels::Candle);
        let candle = gelu_erf(&t).unwrap();
        crate::set_kernels(crate::Kernels::R3dp);
        let (a, b) = (
            ours.to_vec1::<f32>().unwrap(),
            candle.to_vec1::<f32>().unwrap(),
        );
        for ((&x, &u), &v) in xs.iter().zip(&a).zip(&b) {
            assert!(
                (u - v).abs() <= 2e-6 * x.abs().max(1.0),
                "x {x}: ours {u}, candle {v}"
            );
        }
    }

    #[test]
    fn f32_inference_mish_is_within_1e6_of_the_exact_one_and_keeps_special_values() {
        let xs = activation_grid(&[-1e30, -90.0, -87.0, -50.0, 19.9, 20.1, 50.0, 90.0, 1e30]);
        let worst = worst_error(&xs, mish_f32, |x| x * x.exp().ln_1p().tanh());
        assert!(worst < 1e-6, "worst |Δ| / max(1, |x|) = {worst:e}");
        assert!(mish_f32(f32::NAN).is_nan());
        assert_eq!(mish_f32(f32::INFINITY), f32::INFINITY);
        assert!(mish_f32(f32::NEG_INFINITY) == 0.0);
        // Tensor API: ours in inference, candle-nn's composition under the `Candle` set and with a
        // tracked input (whose gradient it carries).
        let t = Tensor::from_vec(xs.clone(), xs.len(), &Device::Cpu).unwrap();
        let ours = mish(&t).unwrap().to_vec1::<f32>().unwrap();
        crate::set_kernels(crate::Kernels::Candle);
        let candle = mish(&t).unwrap().to_vec1::<f32>().unwrap();
        crate::set_kernels(crate::Kernels::R3dp);
        for ((&x, &u), &v) in xs.iter().zip(&ours).zip(&candle) {
            if x.abs() < 80.0 {
                assert!(
                    (u - v).abs() <= 2e-6 * x.abs().max(1.0),
                    "x {x}: ours {u}, candle {v}"
                );
            }
        }
        let v = Var::from_tensor(&t.narrow(0, 11_000, 2_001).unwrap()).unwrap();
        let g = mish(v.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g.get(&v).is_some(), "the tracked path has a gradient");
    }

    #[test]
    fn attention_gradients_match_finite_differences() {
        let (q, k, v) = (var(4, &[2, 5, 4]), var(5, &[2, 7, 4]), var(6, &[2, 7, 4]));
        let r = check(|t| attention(&t[0], &t[1], &t[2]), &[q, k, v], 24).unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
        let _ = DType::F64;
    }
}
