//! GroupNorm with a fused forward and an analytic backward.
//!
//! candle-nn's `GroupNorm` is a composition of about ten tensor ops, and its backward walks every one
//! of them (some twenty full passes over the activations). In the ResNet-18-GN of the policy that
//! made GroupNorm a large share of the training step. Here the forward is one op (two passes per
//! group) and the backward another (two passes), with the standard gradient
//!
//! `dx = rstd · (ĝ − mean(ĝ) − x̂ · mean(ĝ · x̂))`, `ĝ = dy · γ`, `dγ = Σ dy · x̂`, `dβ = Σ dy`,
//!
//! means taken over each group's `C/G · S` elements, as in PyTorch's `native_group_norm_backward`.

use crate::cpu::{Real, float_op, mean_rstd};
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

/// Sizes of one GroupNorm: per image `c` channels of `s` elements each, `groups` groups.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Dims {
    c: usize,
    s: usize,
    groups: usize,
    eps: f64,
}

impl Dims {
    /// One image: `y = (x − mean) · rstd · γ + β`.
    fn forward<T: Real>(&self, x: &[T], w: &[T], b: &[T], y: &mut [T]) {
        let n = self.c / self.groups * self.s;
        for (xg, (yg, g)) in x.chunks(n).zip(y.chunks_mut(n).zip(0..)) {
            let (mean, rstd) = mean_rstd(xg, self.eps);
            let c0 = g * (self.c / self.groups);
            for (k, (xc, yc)) in xg.chunks(self.s).zip(yg.chunks_mut(self.s)).enumerate() {
                let scale = rstd * w[c0 + k].f64();
                let shift = b[c0 + k].f64() - mean * scale;
                for (yv, xv) in yc.iter_mut().zip(xc) {
                    *yv = T::from_f64(xv.f64() * scale + shift);
                }
            }
        }
    }

    /// One image: `dx` into `out[..c·s]`, this image's `dγ` and `dβ` terms into the next `2c`.
    fn backward<T: Real>(&self, x: &[T], w: &[T], dy: &[T], out: &mut [T]) {
        let cs = self.c * self.s;
        let (dx, rest) = out.split_at_mut(cs);
        let (dw, db) = rest.split_at_mut(self.c);
        let cg = self.c / self.groups;
        let n = cg * self.s;
        for g in 0..self.groups {
            let r = g * n..(g + 1) * n;
            let (xg, dyg) = (&x[r.clone()], &dy[r.clone()]);
            let (mean, rstd) = mean_rstd(xg, self.eps);
            // Means of ĝ and ĝ·x̂ over the group, and the per-channel parameter sums.
            let (mut m1, mut m2) = (0.0, 0.0);
            for k in 0..cg {
                let ch = g * cg + k;
                let (mut sw, mut sb) = (0.0, 0.0);
                for (xv, dv) in xg[k * self.s..][..self.s]
                    .iter()
                    .zip(&dyg[k * self.s..][..self.s])
                {
                    let (xh, d) = ((xv.f64() - mean) * rstd, dv.f64());
                    sw += d * xh;
                    sb += d;
                }
                let wc = w[ch].f64();
                m1 += sb * wc;
                m2 += sw * wc;
                dw[ch] = T::from_f64(sw);
                db[ch] = T::from_f64(sb);
            }
            let (m1, m2) = (m1 / n as f64, m2 / n as f64);
            for k in 0..cg {
                let wc = w[g * cg + k].f64();
                let at = k * self.s;
                for ((o, xv), dv) in dx[r.start + at..][..self.s]
                    .iter_mut()
                    .zip(&xg[at..at + self.s])
                    .zip(&dyg[at..at + self.s])
                {
                    let xh = (xv.f64() - mean) * rstd;
                    *o = T::from_f64(rstd * (dv.f64() * wc - m1 - xh * m2));
                }
            }
        }
    }
}

/// The forward: `(x, γ, β)` → `y`.
struct GroupNormOp(Dims);

/// The backward: `(x, γ, dy)` → per image `[dx, dγ terms, dβ terms]`, `(b, c·s + 2c)`.
struct GroupNormGrad(Dims);

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "r3dp-group-norm"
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
        let d = self.0;
        let cs = d.c * d.s;
        let out = float_op!(self.name(), [(s1, l1, x), (s2, l2, w), (s3, l3, b)], {
            let mut y = vec![Default::default(); x.len()];
            y.par_chunks_mut(cs)
                .zip(x.par_chunks(cs))
                .for_each(|(y, x)| d.forward(x, w, b, y));
            y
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
        let d = self.0;
        let bsz = x.dim(0)?;
        let cs = d.c * d.s;
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &GroupNormGrad(d))?;
        let dx = packed.narrow(1, 0, cs)?.reshape(x.shape())?;
        let dw = packed.narrow(1, cs, d.c)?.sum(0)?;
        let db = packed.narrow(1, cs + d.c, d.c)?.sum(0)?;
        debug_assert_eq!(packed.dims(), &[bsz, cs + 2 * d.c]);
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

impl CustomOp3 for GroupNormGrad {
    fn name(&self) -> &'static str {
        "r3dp-group-norm-grad"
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
        let d = self.0;
        let cs = d.c * d.s;
        let bsz = l1.dims()[0];
        let out = float_op!(self.name(), [(s1, l1, x), (s2, l2, w), (s3, l3, dy)], {
            let mut out = vec![Default::default(); bsz * (cs + 2 * d.c)];
            out.par_chunks_mut(cs + 2 * d.c)
                .zip(x.par_chunks(cs).zip(dy.par_chunks(cs)))
                .for_each(|(o, (x, dy))| d.backward(x, w, dy, o));
            out
        });
        Ok((out, Shape::from((bsz, cs + 2 * d.c))))
    }
}

/// GroupNorm over `(b, c, …)`: `groups` groups of `c / groups` channels, per-channel affine `weight`
/// and `bias` `(c)`, PyTorch semantics (biased variance, `eps` inside the square root).
///
/// With the `R3dp` kernels (the default) it is the fused op, in training (with its analytic
/// backward) and in inference alike: one op of two passes per group instead of candle-nn's ten.
/// The `Candle` kernels, half types and empty inputs run candle-nn's composition, bit-identical to
/// the `candle_nn::GroupNorm` this replaces.
pub fn group_norm(
    x: &Tensor,
    groups: usize,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    let dims = x.dims();
    if dims.len() < 2 {
        candle_core::bail!(
            "group_norm: input {:?} needs a batch and a channel axis",
            dims
        );
    }
    let c = dims[1];
    if groups == 0 || !c.is_multiple_of(groups) {
        candle_core::bail!("group_norm: {c} channels do not split into {groups} groups");
    }
    if weight.dims() != [c] || bias.dims() != [c] {
        candle_core::bail!(
            "group_norm: weight {:?} and bias {:?} must both be [{c}]",
            weight.dims(),
            bias.dims()
        );
    }
    let tracked = x.track_op() || weight.track_op() || bias.track_op();
    let fused_dtype = matches!(x.dtype(), DType::F32 | DType::F64);
    let same_dtype = weight.dtype() == x.dtype() && bias.dtype() == x.dtype();
    if crate::kernels() == crate::Kernels::Candle
        || !fused_dtype
        || !same_dtype
        || x.elem_count() == 0
    {
        // candle-nn's composition, step for step (sum / n, not mean; half types in f32).
        let x_dtype = x.dtype();
        let x = match x_dtype {
            DType::F16 | DType::BF16 => x.to_dtype(DType::F32)?,
            _ => x.clone(),
        };
        let n = dims[2..].iter().product::<usize>() * c / groups;
        let xs = x.reshape((dims[0], groups, n))?;
        let mean = (xs.sum_keepdim(2)? / n as f64)?;
        let xc = xs.broadcast_sub(&mean)?;
        let var = (xc.sqr()?.sum_keepdim(2)? / n as f64)?;
        let y = xc
            .broadcast_div(&(var + eps)?.sqrt()?)?
            .to_dtype(x_dtype)?
            .reshape(dims)?;
        let mut shape = vec![1; dims.len()];
        shape[1] = c;
        return y
            .broadcast_mul(&weight.reshape(shape.as_slice())?)?
            .broadcast_add(&bias.reshape(shape.as_slice())?);
    }
    let s = dims[2..].iter().product();
    let (x, w, b) = (x.contiguous()?, weight.contiguous()?, bias.contiguous()?);
    let op = GroupNormOp(Dims { c, s, groups, eps });
    if tracked {
        x.apply_op3(&w, &b, op)
    } else {
        x.apply_op3_no_bwd(&w, &b, &op)
    }
}

/// A GroupNorm layer (keys `weight`, `bias`; init 1 and 0), a drop-in for `candle_nn::GroupNorm`.
#[derive(Debug, Clone)]
pub struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
}

impl GroupNorm {
    /// Loads `weight` and `bias` of size `channels`.
    pub fn new(groups: usize, channels: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            candle_core::bail!("GroupNorm: {channels} channels do not split into {groups} groups");
        }
        Ok(Self {
            weight: vb.get_with_hints(channels, "weight", candle_nn::Init::Const(1.))?,
            bias: vb.get_with_hints(channels, "bias", candle_nn::Init::Const(0.))?,
            groups,
            eps,
        })
    }
}

impl Module for GroupNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        group_norm(x, self.groups, &self.weight, &self.bias, self.eps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{check, randn_f64};
    use candle_core::Var;

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        crate::gradcheck::max_abs_diff(a, b).unwrap()
    }

    /// The candle-nn layer this one replaces, on the same parameters.
    fn reference(x: &Tensor, groups: usize, w: &Tensor, b: &Tensor) -> Tensor {
        let c = x.dim(1).unwrap();
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, candle_core::DType::F64, x.device());
        let gn = candle_nn::group_norm(groups, c, 1e-5, vb).unwrap();
        vm.data()
            .lock()
            .unwrap()
            .get("weight")
            .unwrap()
            .set(w)
            .unwrap();
        vm.data()
            .lock()
            .unwrap()
            .get("bias")
            .unwrap()
            .set(b)
            .unwrap();
        gn.forward(x).unwrap()
    }

    #[test]
    fn fused_forward_matches_candle_nn_at_odd_and_even_sizes() {
        for (shape, groups) in [
            (vec![2, 32, 7, 5], 2),
            (vec![3, 16, 8, 8], 1),
            (vec![2, 12, 9], 4),
            (vec![1, 8, 1, 3], 8),
        ] {
            let c = shape[1];
            let x = randn_f64(1, &shape);
            let (w, b) = (randn_f64(2, &[c]), randn_f64(3, &[c]));
            let want = reference(&x, groups, &w, &b);
            let xv = Var::from_tensor(&x).unwrap();
            let fused = group_norm(xv.as_tensor(), groups, &w, &b, 1e-5).unwrap();
            // Inference takes the fused op too; the `Candle` set is candle-nn's layer exactly.
            let plain = group_norm(&x, groups, &w, &b, 1e-5).unwrap();
            crate::set_kernels(crate::Kernels::Candle);
            let composed = group_norm(&x, groups, &w, &b, 1e-5).unwrap();
            crate::set_kernels(crate::Kernels::R3dp);
            assert!(max_abs(&fused, &want) < 1e-12, "{shape:?}");
            assert!(max_abs(&plain, &want) < 1e-12, "{shape:?}");
            assert_eq!(max_abs(&composed, &want), 0.0, "{shape:?}");
            // f32, as the models run: within f32 rounding of the f64 reference.
            let f = |t: &Tensor| t.to_dtype(candle_core::DType::F32).unwrap();
            let plain32 = group_norm(&f(&x), groups, &f(&w), &f(&b), 1e-5).unwrap();
            let d = max_abs(&plain32.to_dtype(candle_core::DType::F64).unwrap(), &want);
            assert!(d < 1e-5, "{shape:?}: f32 off by {d}");
        }
    }

    #[test]
    fn gradients_match_finite_differences_at_odd_and_even_sizes() {
        for (shape, groups) in [
            (vec![2, 32, 7, 5], 2),
            (vec![3, 16, 4, 6], 1),
            (vec![2, 12, 9], 4),
        ] {
            let c = shape[1];
            let vars = [randn_f64(4, &shape), randn_f64(5, &[c]), randn_f64(6, &[c])]
                .map(|t| Var::from_tensor(&t).unwrap());
            let r = check(|t| group_norm(&t[0], groups, &t[1], &t[2], 1e-5), &vars, 32).unwrap();
            assert!(r.max_rel_err < 1e-4, "{shape:?}: {r:?}");
        }
    }

    #[test]
    fn bad_groups_and_parameter_sizes_are_errors() {
        let x = randn_f64(7, &[2, 12, 3]);
        let (w, b) = (randn_f64(8, &[12]), randn_f64(9, &[12]));
        let e = group_norm(&x, 5, &w, &b, 1e-5).unwrap_err().to_string();
        assert!(e.contains("12 channels do not split into 5 groups"), "{e}");
        let e = group_norm(&x, 4, &randn_f64(8, &[6]), &b, 1e-5)
            .unwrap_err()
            .to_string();
        assert!(e.contains("must both be [12]"), "{e}");
    }
}
