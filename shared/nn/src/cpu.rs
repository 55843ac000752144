//! Small CPU helpers the custom ops share: the element types, storage access, and one gemm.

use candle_core::{Layout, Result};

/// The element types the custom ops run in (gradient checks run in f64, training in f32).
pub(crate) trait Real:
    Copy
    + Default
    + Send
    + Sync
    + PartialOrd
    + std::ops::AddAssign
    + std::ops::Add<Output = Self>
    + std::ops::Mul<Output = Self>
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    fn f64(self) -> f64;
    fn from_f64(v: f64) -> Self;
    /// candle's own erf for this type, so fused forwards match its kernels bit for bit.
    fn erf(self) -> Self;
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    fn f64(self) -> f64 {
        f64::from(self)
    }
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    fn erf(self) -> Self {
        candle_core::cpu::erf::erf_f32(self)
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    fn f64(self) -> f64 {
        self
    }
    fn from_f64(v: f64) -> Self {
        v
    }
    fn erf(self) -> Self {
        candle_core::cpu::erf::erf_f64(self)
    }
}

/// Mean and `1 / sqrt(var + eps)` of one normalisation group or row (two passes in f64, biased
/// variance, as PyTorch's GroupNorm and LayerNorm).
pub(crate) fn mean_rstd<T: Real>(v: &[T], eps: f64) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = sum_f64(v, |x| x) / n;
    let var = sum_f64(v, |x| (x - mean) * (x - mean)) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// `Σ f(vᵢ)` in f64 over eight interleaved partial sums: a single running sum is one dependent add
/// per element, which the compiler may not reorder or vectorise; eight lanes let it do both.
fn sum_f64<T: Real>(v: &[T], f: impl Fn(f64) -> f64) -> f64 {
    let mut lanes = [0.0f64; 8];
    let chunks = v.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|x| f(x.f64())).sum();
    for c in chunks {
        for (l, x) in lanes.iter_mut().zip(c) {
            *l += f(x.f64());
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// The contiguous part of a storage that `layout` describes, or an error naming the op.
pub(crate) fn slice<'a, T>(data: &'a [T], layout: &Layout, op: &str) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: inputs must be contiguous"),
    }
}

/// Runs `$body` on the f32 or f64 slices of one to three storages (all of one dtype), wrapping the
/// result back into a storage; any other dtype is an error naming the op.
macro_rules! float_op {
    ($name:expr, [$(($s:expr, $l:expr, $a:ident)),+], $body:expr) => {{
        use candle_core::CpuStorage as S;
        #[allow(unused_parens)]
        match ($($s),+) {
            ($(S::F32($a)),+) => {
                $(let $a = $crate::cpu::slice($a, $l, $name)?;)+
                S::F32($body)
            }
            ($(S::F64($a)),+) => {
                $(let $a = $crate::cpu::slice($a, $l, $name)?;)+
                S::F64($body)
            }
            _ => candle_core::bail!(
                "{}: unsupported dtypes {:?} (f32 or f64, all the same)",
                $name,
                [$(candle_core::backend::BackendStorage::dtype($s)),+]
            ),
        }
    }};
}
pub(crate) use float_op;

/// A matrix in a slice: element `(i, j)` at `i · rs + j · cs`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a, T> {
    pub data: &'a [T],
    pub rs: usize,
    pub cs: usize,
}

impl<'a, T> Mat<'a, T> {
    /// Row-major `rows × cols`.
    pub fn rows(data: &'a [T], cols: usize) -> Self {
        Self {
            data,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub fn transposed(data: &'a [T], cols: usize) -> Self {
        Self {
            data,
            rs: 1,
            cs: cols,
        }
    }

    fn covers(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `c = a · b` (or `c += a · b` with `accumulate`): `a` is `m × k`, `b` is `k × n`, `c` is a
/// row-major `m × n`. Single-threaded: the ops parallelise over images instead, which keeps every
/// gemm's working set per core.
pub(crate) fn gemm<T: Real>(
    dims: (usize, usize, usize),
    c: &mut [T],
    accumulate: bool,
    a: Mat<T>,
    b: Mat<T>,
) {
    gemm_par(dims, c, accumulate, a, b, 1);
}

/// [`gemm`] split across `threads` threads of the current rayon pool (1: on the calling thread),
/// for ops with fewer images than threads.
pub(crate) fn gemm_par<T: Real>(
    (m, n, k): (usize, usize, usize),
    c: &mut [T],
    accumulate: bool,
    a: Mat<T>,
    b: Mat<T>,
    threads: usize,
) {
    assert!(
        c.len() >= m * n && a.covers(m, k) && b.covers(k, n),
        "gemm operands smaller than {m}×{k} · {k}×{n}"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(T::ZERO);
        }
        return;
    }
    // SAFETY: the assert above bounds every index the kernel touches — element (i, j) of each
    // operand lies at i·rs + j·cs inside its slice — and `c` is borrowed mutably, so it aliases
    // neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gemm_matches_a_direct_product_for_plain_and_transposed_operands() {
        let (m, n, k) = (3, 5, 4);
        let a: Vec<f64> = (0..m * k).map(|i| (i as f64 * 0.37).sin()).collect();
        let b: Vec<f64> = (0..k * n).map(|i| (i as f64 * 0.11).cos()).collect();
        let want = |i: usize, j: usize| (0..k).map(|t| a[i * k + t] * b[t * n + j]).sum::<f64>();
        let mut c = vec![0.0; m * n];
        gemm((m, n, k), &mut c, false, Mat::rows(&a, k), Mat::rows(&b, n));
        // aᵀ stored as k × m, read transposed, gives the same product.
        let at: Vec<f64> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let mut c2 = vec![1.0; m * n];
        gemm(
            (m, n, k),
            &mut c2,
            true,
            Mat::transposed(&at, m),
            Mat::rows(&b, n),
        );
        for i in 0..m {
            for j in 0..n {
                assert!((c[i * n + j] - want(i, j)).abs() < 1e-12);
                assert!((c2[i * n + j] - 1.0 - want(i, j)).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn a_gemm_split_across_threads_equals_the_single_threaded_one() {
        // Large enough for gemm to split it; odd sizes so the blocks do not divide evenly.
        let (m, n, k) = (67, 301, 129);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let (mut one, mut split) = (vec![0.0; m * n], vec![0.0; m * n]);
        gemm(
            (m, n, k),
            &mut one,
            false,
            Mat::rows(&a, k),
            Mat::rows(&b, n),
        );
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| {
            gemm_par(
                (m, n, k),
                &mut split,
                false,
                Mat::rows(&a, k),
                Mat::rows(&b, n),
                3,
            )
        });
        let d = one
            .iter()
            .zip(&split)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(d < 1e-4, "max |Δ| {d}");
    }

    #[test]
    fn mean_rstd_matches_a_direct_two_pass_sum_at_every_tail_length() {
        for len in [1, 7, 8, 9, 16, 23] {
            let v: Vec<f32> = (0..len)
                .map(|i| (i as f32 * 0.7).sin() * 3.0 + 1.0)
                .collect();
            let n = len as f64;
            let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
            let var = v
                .iter()
                .map(|&x| (f64::from(x) - mean).powi(2))
                .sum::<f64>()
                / n;
            let (m, r) = mean_rstd(&v, 1e-5);
            assert!((m - mean).abs() < 1e-12, "{len}");
            assert!((r - 1.0 / (var + 1e-5).sqrt()).abs() < 1e-9 * r, "{len}");
        }
    }
}
