//! Convolutions and pooling whose gradients candle 0.11.1 gets wrong or lacks.

use candle_core::{D, Result, Tensor};

/// 1-D convolution, PyTorch semantics: `x` `(b, c_in, l)`, `w` `(c_out, c_in, k)`, optional `bias`
/// `(c_out)`. With a tracked input it runs as im2col + one 2-D gemm, because candle's built-in conv1d
/// weight gradient is wrong for batch > 1; otherwise it uses the built-in forward.
pub fn conv1d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let (b, c_in, l) = x.dims3()?;
    let (c_out, c_in_w, k) = w.dims3()?;
    if c_in != c_in_w {
        candle_core::bail!("conv1d: input has {c_in} channels, kernel expects {c_in_w}");
    }
    let y = if x.track_op() || w.track_op() {
        let l_out = (l + 2 * padding).checked_sub(k).map(|n| n / stride + 1);
        let Some(l_out) = l_out else {
            candle_core::bail!("conv1d: length {l} + 2·{padding} is shorter than the kernel {k}");
        };
        let xp = x.pad_with_zeros(2, padding, padding)?.contiguous()?;
        let cols = (0..k)
            .map(|t| {
                if stride == 1 {
                    xp.narrow(2, t, l_out)
                } else {
                    let idx: Vec<u32> = (0..l_out).map(|j| (t + j * stride) as u32).collect();
                    xp.index_select(&Tensor::new(idx.as_slice(), x.device())?, 2)
                }
            })
            .collect::<Result<Vec<_>>>()?;
        // (b, c_in, k, l_out) → (b, l_out, c_in·k) rows, times w as (c_in·k, c_out).
        let cols = Tensor::stack(&cols, 2)?
            .permute((0, 3, 1, 2))?
            .reshape((b * l_out, c_in * k))?;
        let y = cols.matmul(&w.reshape((c_out, c_in * k))?.t()?)?;
        y.reshape((b, l_out, c_out))?.transpose(1, 2)?
    } else {
        x.conv1d(&w.contiguous()?, padding, stride, 1, 1)?
    };
    match bias {
        Some(bias) => y.broadcast_add(&bias.reshape((1, c_out, 1))?),
        None => Ok(y),
    }
}

/// 1-D transposed convolution, PyTorch semantics: `x` `(b, c_in, l)`, `w` `(c_in, c_out, k)`. Runs as a
/// 2-D transposed convolution on a height-1 view with the padding cropped afterwards, because candle's
/// `conv_transpose1d` has no backward (the forward is bit-identical).
pub fn conv_transpose1d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let (_, c_in, _) = x.dims3()?;
    let (c_in_w, c_out, _) = w.dims3()?;
    if c_in != c_in_w {
        candle_core::bail!("conv_transpose1d: input has {c_in} channels, kernel expects {c_in_w}");
    }
    let y = x
        .unsqueeze(2)?
        .conv_transpose2d(&w.unsqueeze(2)?.contiguous()?, 0, 0, stride, 1)?
        .squeeze(2)?;
    let full = y.dim(2)?;
    let y = y.narrow(2, padding, full - 2 * padding)?;
    match bias {
        Some(bias) => y.broadcast_add(&bias.reshape((1, c_out, 1))?),
        None => Ok(y),
    }
}

/// Max pool with kernel 3, stride 2, padding 1 (the ResNet stem), on `(b, c, h, w)`. The maximum over
/// nine shifted strided views; candle's pooling backward errors for kernel ≠ stride.
pub fn max_pool2d_k3s2p1(x: &Tensor) -> Result<Tensor> {
    if !x.track_op() {
        // Inference: candle's kernel on a −∞-padded input (its backward is wrong, its forward is not).
        return pad_const(&pad_const(x, 2, f64::MIN)?, 3, f64::MIN)?.max_pool2d_with_stride(3, 2);
    }
    let (_, _, h, w) = x.dims4()?;
    let (h_out, w_out) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
    let neg = f64::MIN;
    let xp = pad_const(&pad_const(x, 2, neg)?, 3, neg)?.contiguous()?;
    let mut out: Option<Tensor> = None;
    for dy in 0..3 {
        let rows: Vec<u32> = (0..h_out).map(|i| (dy + 2 * i) as u32).collect();
        let xr = xp
            .index_select(&Tensor::new(rows.as_slice(), x.device())?, 2)?
            .contiguous()?;
        for dx in 0..3 {
            let cols: Vec<u32> = (0..w_out).map(|j| (dx + 2 * j) as u32).collect();
            let v = xr.index_select(&Tensor::new(cols.as_slice(), x.device())?, 3)?;
            out = Some(match out {
                None => v,
                Some(o) => o.maximum(&v)?,
            });
        }
    }
    Ok(out.expect("nine views"))
}

/// Pads dimension `dim` by one element of value `v` on each side.
fn pad_const(x: &Tensor, dim: usize, v: f64) -> Result<Tensor> {
    let mut shape = x.dims().to_vec();
    shape[dim] = 1;
    let edge = Tensor::full(v, shape, x.device())?.to_dtype(x.dtype())?;
    Tensor::cat(&[&edge, x, &edge], dim)
}

/// Global average pool `(b, c, h, w)` → `(b, c)`.
pub fn global_avg_pool2d(x: &Tensor) -> Result<Tensor> {
    x.mean(D::Minus1)?.mean(D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check;
    use candle_core::Var;

    fn t64(seed: u64, shape: &[usize]) -> Tensor {
        crate::gradcheck::randn_f64(seed, shape)
    }

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    #[test]
    fn conv1d_im2col_matches_builtin_forward() {
        for (stride, pad, k) in [(1, 2, 5), (2, 1, 3), (1, 0, 1)] {
            let x = t64(1, &[3, 4, 12]);
            let w = t64(2, &[6, 4, k]);
            let b = t64(3, &[6]);
            let builtin = conv1d(&x, &w, Some(&b), stride, pad).unwrap();
            let xv = Var::from_tensor(&x).unwrap();
            let im2col = conv1d(xv.as_tensor(), &w, Some(&b), stride, pad).unwrap();
            assert_eq!(builtin.dims(), im2col.dims());
            assert!(
                max_abs(&builtin, &im2col) < 1e-12,
                "stride {stride} pad {pad} k {k}"
            );
        }
    }

    #[test]
    fn conv1d_gradients_match_finite_differences_for_batch_above_one() {
        for (stride, pad, k) in [(1, 2, 5), (2, 1, 3)] {
            let vars = [t64(1, &[3, 4, 12]), t64(2, &[6, 4, k]), t64(3, &[6])]
                .map(|t| Var::from_tensor(&t).unwrap());
            let r = check(
                |t| conv1d(&t[0], &t[1], Some(&t[2]), stride, pad),
                &vars,
                24,
            )
            .unwrap();
            assert!(r.max_rel_err < 1e-4, "stride {stride}: {r:?}");
        }
    }

    #[test]
    fn conv_transpose1d_matches_builtin_and_has_gradients() {
        let x = t64(4, &[2, 3, 5]);
        let w = t64(5, &[3, 4, 4]);
        let b = t64(6, &[4]);
        let ours = conv_transpose1d(&x, &w, Some(&b), 2, 1).unwrap();
        let builtin = x
            .conv_transpose1d(&w, 1, 0, 2, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 4, 1)).unwrap())
            .unwrap();
        assert_eq!(ours.dims(), &[2, 4, 10]);
        assert!(max_abs(&ours, &builtin) < 1e-12);
        let vars = [x, w, b].map(|t| Var::from_tensor(&t).unwrap());
        let r = check(
            |t| conv_transpose1d(&t[0], &t[1], Some(&t[2]), 2, 1),
            &vars,
            24,
        )
        .unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }

    #[test]
    fn max_pool_matches_padded_builtin_and_has_gradients() {
        let x = t64(7, &[2, 3, 7, 6]);
        let ours = max_pool2d_k3s2p1(Var::from_tensor(&x).unwrap().as_tensor()).unwrap();
        let padded = pad_const(&pad_const(&x, 2, f64::MIN).unwrap(), 3, f64::MIN).unwrap();
        let builtin = padded.max_pool2d_with_stride(3, 2).unwrap();
        assert_eq!(ours.dims(), &[2, 3, 4, 3]);
        assert_eq!(ours.dims(), builtin.dims());
        assert!(max_abs(&ours, &builtin) == 0.0);
        let r = check(
            |t| max_pool2d_k3s2p1(&t[0]),
            &[Var::from_tensor(&x).unwrap()],
            48,
        )
        .unwrap();
        assert!(r.max_rel_err < 1e-4, "{r:?}");
    }
}
