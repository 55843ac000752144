//! Convolutions and pooling whose gradients candle 0.11.1 gets wrong, lacks, or computes slowly.

use crate::cpu::{Mat, Real, float_op, gemm, gemm_par};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, D, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The geometry of a 2-D convolution window over a `(c, h, w)` input: kernel `kh × kw`, the same
/// stride and zero padding on both axes, dilation 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Window {
    c: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    ho: usize,
    wo: usize,
}

impl Window {
    fn new(
        (c, h, w): (usize, usize, usize),
        (kh, kw): (usize, usize),
        stride: usize,
        pad: usize,
    ) -> Result<Self> {
        if stride == 0 {
            candle_core::bail!("conv2d: stride must be at least 1");
        }
        let out = |n: usize, k: usize| (n + 2 * pad).checked_sub(k).map(|d| d / stride + 1);
        let (Some(ho), Some(wo)) = (out(h, kh), out(w, kw)) else {
            candle_core::bail!(
                "conv2d: input {h}×{w} padded by {pad} is smaller than the kernel {kh}×{kw}"
            );
        };
        Ok(Self {
            c,
            h,
            w,
            kh,
            kw,
            stride,
            pad,
            ho,
            wo,
        })
    }

    /// Output positions per image.
    fn positions(&self) -> usize {
        self.ho * self.wo
    }

    /// Length of one patch row, `c · kh · kw`.
    fn patch(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// The outputs `o` whose tap `k` lands inside an axis of `n` inputs: `lo..hi`, with input
    /// `o · stride + k − pad`.
    fn valid(&self, k: usize, n: usize, n_out: usize) -> (usize, usize) {
        let s = self.stride;
        let lo = self.pad.saturating_sub(k).div_ceil(s);
        let hi = (n + self.pad).saturating_sub(k).div_ceil(s).min(n_out);
        (lo.min(hi), hi)
    }

    /// One image `(c, h, w)` → its columns `(c·kh·kw, ho·wo)`: row `(ci, ky, kx)` holds that tap
    /// for every output position, zeros where the window hangs over the padding.
    fn im2col<T: Real>(&self, x: &[T], cols: &mut [T]) {
        let (hw, n) = (self.h * self.w, self.positions());
        let (ylo_hi, xlo_hi): (Vec<_>, Vec<_>) = (
            (0..self.kh)
                .map(|k| self.valid(k, self.h, self.ho))
                .collect(),
            (0..self.kw)
                .map(|k| self.valid(k, self.w, self.wo))
                .collect(),
        );
        for ci in 0..self.c {
            let plane = &x[ci * hw..][..hw];
            for ky in 0..self.kh {
                let (ylo, yhi) = ylo_hi[ky];
                for kx in 0..self.kw {
                    let (xlo, xhi) = xlo_hi[kx];
                    let row = &mut cols[((ci * self.kh + ky) * self.kw + kx) * n..][..n];
                    row[..ylo * self.wo].fill(T::ZERO);
                    row[yhi * self.wo..].fill(T::ZERO);
                    for oy in ylo..yhi {
                        let line = &plane[(oy * self.stride + ky - self.pad) * self.w..][..self.w];
                        let d = &mut row[oy * self.wo..][..self.wo];
                        d[..xlo].fill(T::ZERO);
                        d[xhi..].fill(T::ZERO);
                        if xlo == xhi {
                            continue; // this tap sees only padding in every column
                        }
                        let first = xlo * self.stride + kx - self.pad;
                        if self.stride == 1 {
                            d[xlo..xhi].copy_from_slice(&line[first..first + xhi - xlo]);
                        } else {
                            for (j, v) in d[xlo..xhi].iter_mut().enumerate() {
                                *v = line[first + j * self.stride];
                            }
                        }
                    }
                }
            }
        }
    }

    /// The adjoint of [`Window::im2col`]: columns of one image summed back into `(c, h, w)`.
    /// Knows the input size, so odd sizes under a stride come back with their true shape.
    fn col2im<T: Real>(&self, cols: &[T], x: &mut [T]) {
        let (hw, n) = (self.h * self.w, self.positions());
        x.fill(T::ZERO);
        for ci in 0..self.c {
            let plane = &mut x[ci * hw..][..hw];
            for ky in 0..self.kh {
                let (ylo, yhi) = self.valid(ky, self.h, self.ho);
                for kx in 0..self.kw {
                    let (xlo, xhi) = self.valid(kx, self.w, self.wo);
                    let row = &cols[((ci * self.kh + ky) * self.kw + kx) * n..][..n];
                    for oy in ylo..yhi {
                        let line =
                            &mut plane[(oy * self.stride + ky - self.pad) * self.w..][..self.w];
                        let src = &row[oy * self.wo..][..self.wo];
                        if xlo == xhi {
                            continue;
                        }
                        let first = xlo * self.stride + kx - self.pad;
                        for (j, &v) in src[xlo..xhi].iter().enumerate() {
                            line[first + j * self.stride] += v;
                        }
                    }
                }
            }
        }
    }
}

/// Splits `0..n` into about one contiguous range per thread of the current pool.
fn ranges(n: usize) -> Vec<std::ops::Range<usize>> {
    let parts = rayon::current_num_threads().clamp(1, n.max(1));
    (0..parts)
        .map(|p| p * n / parts..(p + 1) * n / parts)
        .collect()
}

/// Forward: `(x (b, c, h, w), w (c_out, c·kh·kw))` → `y (b, c_out, ho, wo)`; per image one
/// im2col into a buffer of its own and one gemm, images in parallel. Carries the input-gradient
/// path its backward will take.
struct Conv2dOp(Window, GradInput);

/// `(x, dy)` → `dw (c_out, c·kh·kw)`: per image `dy_b · cols_bᵀ`, summed.
struct Conv2dGradWeight(Window);

/// `(dy, w)` → `dx (b, c, h, w)`: per image `col2im(wᵀ · dy_b)`, or for stride 1 the
/// correlation of `dy` with the flipped kernel ([`GradInput`]).
struct Conv2dGradInput(Window, GradInput);

/// How conv2d computes its input gradient for stride-1 convolutions (the DPT head's and
/// ResNet's 3×3 and 1×1 convs). Strided convolutions always take the col2im path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GradInput {
    /// `dx = col2im(wᵀ · dy)` per image: a gemm whose inner dimension is only `c_out`, writing a
    /// `c·kh·kw × positions` matrix that col2im then scatters back with `kh·kw` strided adds.
    Col2im,
    /// `dx = conv2d(dy, flip(w)ᵀ)` with padding `k − 1 − p` (the default): the same im2col + gemm
    /// as the forward, inner dimension `c_out·kh·kw`, no scatter. Equal up to summation order.
    Correlate,
}

thread_local! {
    static GRAD_INPUT: std::cell::Cell<GradInput> = const { std::cell::Cell::new(GradInput::Correlate) };
}

/// Selects the stride-1 input-gradient path for graphs built on the calling thread (benchmarks
/// and tests compare the two; the choice is fixed when the forward records the op).
pub fn set_grad_input(g: GradInput) {
    GRAD_INPUT.with(|c| c.set(g));
}

impl Window {
    fn forward<T: Real>(&self, x: &[T], w: &[T], c_out: usize) -> Vec<T> {
        let (n, k, img) = (self.positions(), self.patch(), self.c * self.h * self.w);
        let b = x.len() / img;
        let mut y = vec![T::ZERO; b * c_out * n];
        // One image: im2col into `cols`, then one gemm split across `split` threads.
        let image = |y: &mut [T], x: &[T], cols: &mut Vec<T>, split: usize| {
            self.im2col(x, cols);
            let (a, c) = (Mat::rows(w, k), Mat::rows(cols.as_slice(), n));
            gemm_par((c_out, n, k), y, false, a, c, split);
        };
        let threads = rayon::current_num_threads();
        if b >= threads || b == 0 {
            y.par_chunks_mut(c_out * n)
                .zip(x.par_chunks(img))
                .for_each_init(|| vec![T::ZERO; k * n], |cols, (y, x)| image(y, x, cols, 1));
        } else {
            // Fewer images than threads (inference on a view or two): one image at a time, each
            // gemm split across the pool, so a batch of one still uses every core.
            let mut cols = vec![T::ZERO; k * n];
            for (y, x) in y.chunks_mut(c_out * n).zip(x.chunks(img)) {
                image(y, x, &mut cols, threads);
            }
        }
        y
    }

    fn grad_weight<T: Real>(&self, x: &[T], dy: &[T], c_out: usize) -> Vec<T> {
        let (n, k, img) = (self.positions(), self.patch(), self.c * self.h * self.w);
        let b = x.len() / img;
        let partial: Vec<Vec<T>> = ranges(b)
            .into_par_iter()
            .map(|r| {
                let (mut acc, mut cols) = (vec![T::ZERO; c_out * k], vec![T::ZERO; k * n]);
                for (j, i) in r.enumerate() {
                    self.im2col(&x[i * img..][..img], &mut cols);
                    let g = &dy[i * c_out * n..][..c_out * n];
                    gemm(
                        (c_out, k, n),
                        &mut acc,
                        j > 0,
                        Mat::rows(g, n),
                        Mat::transposed(&cols, n),
                    );
                }
                acc
            })
            .collect();
        let mut dw = vec![T::ZERO; c_out * k];
        for p in &partial {
            for (d, &v) in dw.iter_mut().zip(p) {
                *d += v;
            }
        }
        dw
    }

    /// The stride-1 input gradient as a forward convolution of `dy` (`c_out` channels, `ho × wo`)
    /// with the kernel flipped in space and transposed in channels, padded by `k − 1 − pad`; `None`
    /// where that does not apply (a stride, a non-square kernel, padding beyond `k − 1`).
    fn grad_input_correlate<T: Real>(&self, dy: &[T], w: &[T], c_out: usize) -> Option<Vec<T>> {
        if self.stride != 1 || self.kh != self.kw || self.pad + 1 > self.kh {
            return None;
        }
        let (kh, kw) = (self.kh, self.kw);
        let g = Window::new((c_out, self.ho, self.wo), (kh, kw), 1, kh - 1 - self.pad).ok()?;
        debug_assert_eq!((g.ho, g.wo), (self.h, self.w));
        // w[co][ci][ky][kx] → w'[ci][co][kh−1−ky][kw−1−kx].
        let mut flipped = vec![T::ZERO; w.len()];
        for co in 0..c_out {
            for ci in 0..self.c {
                for ky in 0..kh {
                    for kx in 0..kw {
                        flipped[((ci * c_out + co) * kh + (kh - 1 - ky)) * kw + (kw - 1 - kx)] =
                            w[((co * self.c + ci) * kh + ky) * kw + kx];
                    }
                }
            }
        }
        Some(g.forward(dy, &flipped, self.c))
    }

    fn grad_input<T: Real>(&self, dy: &[T], w: &[T], c_out: usize) -> Vec<T> {
        let (n, k, img) = (self.positions(), self.patch(), self.c * self.h * self.w);
        let mut dx = vec![T::ZERO; dy.len() / (c_out * n) * img];
        dx.par_chunks_mut(img)
            .zip(dy.par_chunks(c_out * n))
            .for_each_init(
                || vec![T::ZERO; k * n],
                |cols, (dx, g)| {
                    gemm(
                        (k, n, c_out),
                        cols,
                        false,
                        Mat::transposed(w, k),
                        Mat::rows(g, n),
                    );
                    self.col2im(cols, dx);
                },
            );
        dx
    }
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "r3dp-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let (b, c_out) = (l1.dims()[0], l2.dims()[0]);
        let out = float_op!(
            self.name(),
            [(s1, l1, x), (s2, l2, w)],
            g.forward(x, w, c_out)
        );
        Ok((out, Shape::from((b, c_out, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = self.0;
        let grad = grad.contiguous()?;
        let dx = if x.track_op() {
            Some(grad.apply_op2_no_bwd(w, &Conv2dGradInput(g, self.1))?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&grad, &Conv2dGradWeight(g))?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

impl CustomOp2 for Conv2dGradWeight {
    fn name(&self) -> &'static str {
        "r3dp-conv2d-grad-weight"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let c_out = l2.dims()[1];
        let out = float_op!(
            self.name(),
            [(s1, l1, x), (s2, l2, dy)],
            g.grad_weight(x, dy, c_out)
        );
        Ok((out, Shape::from((c_out, g.patch()))))
    }
}

impl CustomOp2 for Conv2dGradInput {
    fn name(&self) -> &'static str {
        "r3dp-conv2d-grad-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let (b, c_out) = (l1.dims()[0], l1.dims()[1]);
        let mode = self.1;
        let out = float_op!(self.name(), [(s1, l1, dy), (s2, l2, w)], {
            match mode {
                GradInput::Correlate => g.grad_input_correlate(dy, w, c_out),
                GradInput::Col2im => None,
            }
            .unwrap_or_else(|| g.grad_input(dy, w, c_out))
        });
        Ok((out, Shape::from((b, g.c, g.h, g.w))))
    }
}

/// 2-D convolution, PyTorch semantics (dilation 1, groups 1): `x` `(b, c_in, h, w)`, `w`
/// `(c_out, c_in, kh, kw)`, optional `bias` `(c_out)`, the same stride and zero padding on both axes.
///
/// With the `R3dp` kernels (the default) it is one op per direction — per image an im2col into a
/// buffer of its own and one gemm, images in parallel (or, with fewer images than threads, each
/// gemm split across the pool) — in training and in inference alike: candle's conv2d backward goes
/// through a direct transposed convolution that costs several times the forward, and it fails with
/// a shape mismatch whenever a stride maps two input sizes to one output size (9×16 and 9×15 both
/// give 5×8 under stride 2), because it infers the input size from the output; the input gradient
/// here is a col2im that knows it. Its forward is also faster than candle's built-in one
/// (`r3dp-perf peer` times both). The `Candle` kernels, other dtypes and empty inputs take
/// candle's built-in conv2d.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let (_, c_in, h, wd) = x.dims4()?;
    let (c_out, c_in_w, kh, kw) = w.dims4()?;
    if c_in != c_in_w {
        candle_core::bail!("conv2d: input has {c_in} channels, kernel expects {c_in_w}");
    }
    let g = Window::new((c_in, h, wd), (kh, kw), stride, padding)?;
    let tracked = x.track_op() || w.track_op() || bias.is_some_and(|b| b.track_op());
    if tracked && (x.elem_count() == 0 || w.elem_count() == 0 || g.positions() == 0) {
        candle_core::bail!(
            "conv2d: empty input {:?} or kernel {:?} (nothing to train)",
            x.dims(),
            w.dims()
        );
    }
    let ours = crate::kernels() == crate::Kernels::R3dp
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && x.dtype() == w.dtype()
        && x.elem_count() > 0
        && w.elem_count() > 0
        && g.positions() > 0;
    let y = if ours {
        let (x, w) = (
            x.contiguous()?,
            w.contiguous()?.reshape((c_out, g.patch()))?,
        );
        let op = Conv2dOp(g, GRAD_INPUT.with(std::cell::Cell::get));
        if tracked {
            x.apply_op2(&w, op)?
        } else {
            x.apply_op2_no_bwd(&w, &op)?
        }
    } else {
        x.conv2d(&w.contiguous()?, padding, stride, 1, 1)?
    };
    match bias {
        Some(bias) if tracked && ours => add_channel_bias(&y, bias),
        Some(bias) => y.broadcast_add(&bias.reshape((1, c_out, 1, 1))?),
        None => Ok(y),
    }
}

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

impl Window {
    /// Index in one `(h, w)` plane of the first maximum (row-major, as PyTorch picks it) of the
    /// window of output `(oy, ox)`; the padding is −∞, so it is never chosen.
    fn argmax<T: Real>(&self, plane: &[T], oy: usize, ox: usize) -> usize {
        let (y0, x0) = (oy * self.stride, ox * self.stride);
        let (mut best, mut at) = (None::<T>, 0);
        for iy in y0.max(self.pad)..(y0 + self.kh).min(self.h + self.pad) {
            for ix in x0.max(self.pad)..(x0 + self.kw).min(self.w + self.pad) {
                let i = (iy - self.pad) * self.w + ix - self.pad;
                if best.is_none_or(|b| plane[i] > b) {
                    (best, at) = (Some(plane[i]), i);
                }
            }
        }
        at
    }

    fn max_pool<T: Real>(&self, x: &[T]) -> Vec<T> {
        let (hw, n) = (self.h * self.w, self.positions());
        let mut y = vec![T::ZERO; x.len() / hw * n];
        y.par_chunks_mut(n)
            .zip(x.par_chunks(hw))
            .for_each(|(y, plane)| {
                for oy in 0..self.ho {
                    for ox in 0..self.wo {
                        y[oy * self.wo + ox] = plane[self.argmax(plane, oy, ox)];
                    }
                }
            });
        y
    }

    fn max_pool_grad<T: Real>(&self, x: &[T], dy: &[T]) -> Vec<T> {
        let (hw, n) = (self.h * self.w, self.positions());
        let mut dx = vec![T::ZERO; x.len()];
        dx.par_chunks_mut(hw)
            .zip(x.par_chunks(hw).zip(dy.par_chunks(n)))
            .for_each(|(dx, (plane, g))| {
                for oy in 0..self.ho {
                    for ox in 0..self.wo {
                        dx[self.argmax(plane, oy, ox)] += g[oy * self.wo + ox];
                    }
                }
            });
        dx
    }
}

/// Max pool over each `(h, w)` plane; the gradient goes to the first maximum of each window.
struct MaxPoolOp(Window);

/// `(x, dy)` → `dx` of [`MaxPoolOp`].
struct MaxPoolGrad(Window);

impl CustomOp1 for MaxPoolOp {
    fn name(&self) -> &'static str {
        "r3dp-max-pool2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let d = layout.dims();
        let out = float_op!(self.name(), [(storage, layout, x)], g.max_pool(x));
        Ok((out, Shape::from((d[0], d[1], g.ho, g.wo))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &grad.contiguous()?,
            &MaxPoolGrad(self.0),
        )?))
    }
}

impl CustomOp2 for MaxPoolGrad {
    fn name(&self) -> &'static str {
        "r3dp-max-pool2d-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let out = float_op!(
            self.name(),
            [(s1, l1, x), (s2, l2, dy)],
            g.max_pool_grad(x, dy)
        );
        Ok((out, l1.shape().clone()))
    }
}

/// Max pool with kernel 3, stride 2, padding 1 (the ResNet stem), on `(b, c, h, w)`, PyTorch
/// semantics (−∞ padding). candle's pooling backward errors for kernel ≠ stride; with the `R3dp`
/// kernels this is one op with a first-maximum backward, also in inference (one pass instead of two
/// padded copies and candle's pool). The `Candle` kernel set keeps the maximum over nine shifted
/// strided views the project trained with before, and candle's pool in inference.
pub fn max_pool2d_k3s2p1(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let ours = crate::kernels() == crate::Kernels::R3dp
        && x.elem_count() > 0
        && matches!(x.dtype(), DType::F32 | DType::F64);
    if ours {
        // One pass, no padded copies; the same values as candle's kernel on a padded input.
        let g = Window::new((1, h, w), (3, 3), 2, 1)?;
        let x = x.contiguous()?;
        return if x.track_op() {
            x.apply_op1(MaxPoolOp(g))
        } else {
            x.apply_op1_no_bwd(&MaxPoolOp(g))
        };
    }
    if !x.track_op() {
        // candle's kernel on a −∞-padded input (its backward is wrong, its forward is not).
        return pad_const(&pad_const(x, 2, f64::MIN)?, 3, f64::MIN)?.max_pool2d_with_stride(3, 2);
    }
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

/// `x + b[c]` for `x` `[N, C, …]` and `b` `[C]`, one op each way. candle's `broadcast_add` takes
/// the bias gradient with a generic strided reduction over `(N, H, W)` that cost 14 % of a VGGT
/// training step (the DPT head's full-resolution convolutions); here it is one pass of plane sums.
pub fn add_channel_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    let c = x.dim(1)?;
    if b.dims() != [c] {
        candle_core::bail!("add_channel_bias: bias {:?} for {c} channels", b.dims());
    }
    x.contiguous()?.apply_op2(&b.contiguous()?, ChannelBias)
}

struct ChannelBias;

/// The bias gradient: per-channel sums of `[N, C, …]`.
struct ChannelSum;

/// `(n, c, plane)` of an `[N, C, …]` layout.
fn ncp(l: &Layout) -> (usize, usize, usize) {
    let d = l.shape().dims();
    let (n, c) = (d[0], d.get(1).copied().unwrap_or(1));
    (n, c, d.iter().skip(2).product())
}

impl CustomOp2 for ChannelBias {
    fn name(&self) -> &'static str {
        "r3dp-channel-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(x: &[T], b: &[T], c: usize, plane: usize) -> Vec<T> {
            let mut y = x.to_vec();
            y.par_chunks_mut(plane.max(1))
                .enumerate()
                .for_each(|(i, p)| {
                    let v = b[i % c];
                    for o in p {
                        *o += v;
                    }
                });
            y
        }
        let (_, c, plane) = ncp(l1);
        let out = float_op!(self.name(), [(s1, l1, x), (s2, l2, b)], run(x, b, c, plane));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gb = grad.contiguous()?.apply_op1_no_bwd(&ChannelSum)?;
        Ok((Some(grad.clone()), Some(gb)))
    }
}

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "r3dp-channel-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(g: &[T], n: usize, c: usize, plane: usize) -> Vec<T> {
            (0..c)
                .into_par_iter()
                .map(|ch| {
                    let mut acc = 0.0f64;
                    for i in 0..n {
                        let p = &g[(i * c + ch) * plane..(i * c + ch + 1) * plane];
                        acc += p.iter().map(|v| v.f64()).sum::<f64>();
                    }
                    T::from_f64(acc)
                })
                .collect()
        }
        let (n, c, plane) = ncp(l);
        let out = float_op!(self.name(), [(s, l, g)], run(g, n, c, plane));
        Ok((out, Shape::from(c)))
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn channel_bias_matches_broadcast_add_and_its_gradient() {
        use crate::gradcheck::randn_f64;
        use candle_core::Var;
        let max = |t: Tensor| {
            t.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        for shape in [[2usize, 3, 5, 7], [1, 4, 6, 8]] {
            let x = Var::from_tensor(&randn_f64(1, &shape)).unwrap();
            let b = Var::from_tensor(&randn_f64(2, &[shape[1]])).unwrap();
            let r = randn_f64(3, &shape);
            let ours = add_channel_bias(x.as_tensor(), b.as_tensor()).unwrap();
            let bias = b.as_tensor().reshape((1, shape[1], 1, 1)).unwrap();
            let theirs = x.as_tensor().broadcast_add(&bias).unwrap();
            assert!(max((&ours - &theirs).unwrap()) < 1e-12, "{shape:?}");
            let ga = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let gb = (theirs * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for v in [&x, &b] {
                let (p, q) = (
                    ga.get(v.as_tensor()).unwrap(),
                    gb.get(v.as_tensor()).unwrap(),
                );
                assert!(max((p - q).unwrap()) < 1e-9, "{shape:?}: gradients differ");
            }
        }
    }
    use super::*;
    use crate::gradcheck::check;
    use candle_core::Var;

    fn t64(seed: u64, shape: &[usize]) -> Tensor {
        crate::gradcheck::randn_f64(seed, shape)
    }

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        crate::gradcheck::max_abs_diff(a, b).unwrap()
    }

    /// (h, w, kernel, stride, padding): odd and even sizes, the ResNet stem, its 3×3 stride-2
    /// convolutions and 1×1 downsamples, the DPT head's odd patch grids, and stride-1 convs whose
    /// input gradient is a correlation (3×3 odd, unpadded 3×3, 5×5, 1×1) or cannot be one (a 1×1
    /// padded by 1).
    const CONV2D_CASES: [(usize, usize, usize, usize, usize); 12] = [
        (8, 8, 3, 1, 1),
        (7, 9, 3, 1, 1),
        (9, 6, 3, 1, 0),
        (6, 7, 5, 1, 2),
        (5, 6, 1, 1, 0),
        (4, 5, 1, 1, 1),
        (7, 6, 3, 2, 1),
        (9, 16, 3, 2, 1),
        (9, 15, 3, 2, 1),
        (11, 19, 7, 2, 3),
        (5, 4, 1, 2, 0),
        (6, 7, 2, 2, 0),
    ];

    #[test]
    fn conv2d_im2col_matches_builtin_forward() {
        // Batches of 1 (each gemm split across the pool) and 2, 3 (images in parallel), tracked
        // (training) and not (inference); the `Candle` set is candle's built-in exactly.
        for (h, w, k, stride, pad) in CONV2D_CASES {
            for batch in [1, 2, 3] {
                let case = format!("{h}×{w} k{k} s{stride} p{pad} batch {batch}");
                let x = t64(1, &[batch, 3, h, w]);
                let wt = t64(2, &[5, 3, k, k]);
                let b = t64(3, &[5]);
                let builtin = x
                    .conv2d(&wt, pad, stride, 1, 1)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, 5, 1, 1)).unwrap())
                    .unwrap();
                let xv = Var::from_tensor(&x).unwrap();
                let trained = conv2d(xv.as_tensor(), &wt, Some(&b), stride, pad).unwrap();
                let inferred = conv2d(&x, &wt, Some(&b), stride, pad).unwrap();
                crate::set_kernels(crate::Kernels::Candle);
                let candle = conv2d(&x, &wt, Some(&b), stride, pad).unwrap();
                crate::set_kernels(crate::Kernels::R3dp);
                for ours in [&trained, &inferred] {
                    assert_eq!(builtin.dims(), ours.dims(), "{case}");
                    assert!(max_abs(&builtin, ours) < 1e-12, "{case}");
                }
                assert_eq!(max_abs(&builtin, &candle), 0.0, "{case}");
                // f32, as the models run: within f32 rounding of the f64 result.
                let f = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
                let y32 = conv2d(&f(&x), &f(&wt), Some(&f(&b)), stride, pad).unwrap();
                let d = max_abs(&y32.to_dtype(DType::F64).unwrap(), &builtin);
                assert!(d < 1e-4, "{case}: f32 off by {d}");
            }
        }
    }

    #[test]
    fn conv2d_gradients_match_finite_differences_at_odd_and_even_sizes() {
        for (h, w, k, stride, pad) in CONV2D_CASES {
            let vars = [t64(4, &[2, 3, h, w]), t64(5, &[4, 3, k, k]), t64(6, &[4])]
                .map(|t| Var::from_tensor(&t).unwrap());
            let r = check(
                |t| conv2d(&t[0], &t[1], Some(&t[2]), stride, pad),
                &vars,
                24,
            )
            .unwrap();
            assert!(r.max_rel_err < 1e-4, "{h}×{w} k{k} s{stride} p{pad}: {r:?}");
            // Every input position gets a gradient of the input's own shape.
            let x = vars[0].as_tensor();
            let g = conv2d(x, vars[1].as_tensor(), None, stride, pad)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            assert_eq!(g.get(x).unwrap().dims(), x.dims());
        }
    }

    /// The stride-1 input gradient as a correlation equals the col2im one it replaced, in f64
    /// (up to summation order) and in f32 (within rounding), at every case and batch size.
    #[test]
    fn conv2d_grad_input_by_correlation_equals_col2im() {
        for (h, w, k, stride, pad) in CONV2D_CASES {
            for batch in [1, 3] {
                let case = format!("{h}×{w} k{k} s{stride} p{pad} batch {batch}");
                let x = Var::from_tensor(&t64(12, &[batch, 3, h, w])).unwrap();
                let wt = Var::from_tensor(&t64(13, &[4, 3, k, k])).unwrap();
                let dx = |mode, dt: DType| {
                    set_grad_input(mode);
                    let (xd, wd) = (
                        x.as_tensor().to_dtype(dt).unwrap(),
                        wt.as_tensor().to_dtype(dt).unwrap(),
                    );
                    let xd = Var::from_tensor(&xd).unwrap();
                    let y = conv2d(xd.as_tensor(), &wd, None, stride, pad).unwrap();
                    set_grad_input(GradInput::Correlate);
                    let r = t64(14, y.dims()).to_dtype(dt).unwrap();
                    let g = (y * r).unwrap().sum_all().unwrap().backward().unwrap();
                    g.get(&xd).unwrap().to_dtype(DType::F64).unwrap()
                };
                let (a, b) = (
                    dx(GradInput::Correlate, DType::F64),
                    dx(GradInput::Col2im, DType::F64),
                );
                assert_eq!(a.dims(), &[batch, 3, h, w], "{case}");
                assert!(max_abs(&a, &b) < 1e-12, "{case}: {}", max_abs(&a, &b));
                let (c, d) = (
                    dx(GradInput::Correlate, DType::F32),
                    dx(GradInput::Col2im, DType::F32),
                );
                assert!(max_abs(&c, &d) < 1e-4, "{case}: f32 {}", max_abs(&c, &d));
            }
        }
    }

    /// Where candle's own backward works (both axes of one parity), both kernel sets give the
    /// same gradients.
    #[test]
    fn conv2d_gradients_equal_candles_where_candle_has_them() {
        for (h, w, k, stride, pad) in [(8, 8, 3, 1, 1), (8, 10, 3, 2, 1), (12, 16, 7, 2, 3)] {
            let vars = [t64(9, &[2, 3, h, w]), t64(10, &[4, 3, k, k])]
                .map(|t| Var::from_tensor(&t).unwrap());
            let r = t64(
                11,
                &[
                    2,
                    4,
                    (h + 2 * pad - k) / stride + 1,
                    (w + 2 * pad - k) / stride + 1,
                ],
            );
            let grads = |kernels| {
                crate::set_kernels(kernels);
                let y = conv2d(vars[0].as_tensor(), vars[1].as_tensor(), None, stride, pad);
                let g = (y.unwrap() * &r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                crate::set_kernels(crate::Kernels::R3dp);
                vars.clone().map(|v| g.get(&v).unwrap().clone())
            };
            let (ours, theirs) = (grads(crate::Kernels::R3dp), grads(crate::Kernels::Candle));
            for (a, b) in ours.iter().zip(&theirs) {
                assert!(max_abs(a, b) < 1e-10, "{h}×{w} k{k} s{stride}");
            }
        }
    }

    /// Inputs narrower than the padding: some taps see only padding in every column (the 7×7/2
    /// stem at width 2, a 5×5 at width 1).
    #[test]
    fn conv2d_trains_where_whole_taps_fall_in_the_padding() {
        for (h, w, k, stride, pad) in [(2, 2, 7, 2, 3), (3, 1, 5, 1, 2), (1, 4, 5, 2, 2)] {
            let x = t64(12, &[2, 3, h, w]);
            let wt = t64(13, &[4, 3, k, k]);
            let builtin = conv2d(&x, &wt, None, stride, pad).unwrap();
            let xv = Var::from_tensor(&x).unwrap();
            let ours = conv2d(xv.as_tensor(), &wt, None, stride, pad).unwrap();
            assert!(
                max_abs(&builtin, &ours) < 1e-12,
                "{h}×{w} k{k} s{stride} p{pad}"
            );
            let vars = [x, wt].map(|t| Var::from_tensor(&t).unwrap());
            let r = check(|t| conv2d(&t[0], &t[1], None, stride, pad), &vars, 24).unwrap();
            assert!(r.max_rel_err < 1e-4, "{h}×{w} k{k} s{stride} p{pad}: {r:?}");
        }
    }

    #[test]
    fn conv2d_rejects_mismatched_channels_and_tiny_inputs() {
        let x = t64(7, &[1, 3, 4, 4]);
        let e = conv2d(&x, &t64(8, &[2, 4, 3, 3]), None, 1, 1).unwrap_err();
        assert!(
            e.to_string()
                .contains("input has 3 channels, kernel expects 4"),
            "{e}"
        );
        let e = conv2d(&x, &t64(8, &[2, 3, 7, 7]), None, 1, 1).unwrap_err();
        assert!(e.to_string().contains("smaller than the kernel 7×7"), "{e}");
        let e = conv2d(&x, &t64(8, &[2, 3, 3, 3]), None, 0, 1).unwrap_err();
        assert!(e.to_string().contains("stride must be at least 1"), "{e}");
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
        for (h, w) in [(7, 6), (8, 8), (5, 9), (4, 3)] {
            let x = t64(7, &[2, 3, h, w]);
            let xv = Var::from_tensor(&x).unwrap();
            let ours = max_pool2d_k3s2p1(xv.as_tensor()).unwrap();
            let padded = pad_const(&pad_const(&x, 2, f64::MIN).unwrap(), 3, f64::MIN).unwrap();
            let builtin = padded.max_pool2d_with_stride(3, 2).unwrap();
            assert_eq!(ours.dims(), &[2, 3, (h - 1) / 2 + 1, (w - 1) / 2 + 1]);
            assert_eq!(ours.dims(), builtin.dims());
            assert!(max_abs(&ours, &builtin) == 0.0, "{h}×{w}");
            // Inference takes the same op, and the `Candle` set candle's pool: all equal.
            let inferred = max_pool2d_k3s2p1(&x).unwrap();
            crate::set_kernels(crate::Kernels::Candle);
            let candle = max_pool2d_k3s2p1(&x).unwrap();
            crate::set_kernels(crate::Kernels::R3dp);
            assert_eq!(max_abs(&inferred, &builtin), 0.0, "{h}×{w}");
            assert_eq!(max_abs(&candle, &builtin), 0.0, "{h}×{w}");
            let r = check(|t| max_pool2d_k3s2p1(&t[0]), std::slice::from_ref(&xv), 48).unwrap();
            assert!(r.max_rel_err < 1e-4, "{h}×{w}: {r:?}");
            // Without ties the shifted-view version (the `Candle` set) routes the same gradient.
            let grad = |k| {
                crate::set_kernels(k);
                let g = max_pool2d_k3s2p1(xv.as_tensor())
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                crate::set_kernels(crate::Kernels::R3dp);
                g.get(&xv).unwrap().clone()
            };
            let (a, b) = (grad(crate::Kernels::R3dp), grad(crate::Kernels::Candle));
            assert_eq!(max_abs(&a, &b), 0.0, "{h}×{w}");
        }
    }
}
