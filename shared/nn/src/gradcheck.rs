//! Central finite-difference gradient checks, in f64.
//!
//! The loss is `sum(f(inputs) ⊙ R)` with a fixed random `R`, so every output element matters. For a
//! sample of positions in every input, the analytic gradient from `backward()` is compared with
//! `(L(x + ε) − L(x − ε)) / 2ε`, computed as `Σ (f(x + ε) − f(x − ε)) ⊙ R / 2ε` (outputs subtracted
//! before they are summed). An input that gets no gradient at all is an error — that is how the
//! silently dropped gradients of candle's fused ops show up.
//!
//! Networks with ReLUs are not differentiable everywhere: when a pre-activation lies within ε of
//! zero, the central difference straddles the kink and is off by up to half the slope's jump,
//! although the backward is right (#44: before this and the element-wise difference, the DPT head's
//! check reported a 14 % error at a conv bias). Each position is therefore also checked one-sidedly: when
//! `(L(x + ε) − L(x)) / ε` and `(L(x) − L(x − ε)) / ε` disagree beyond what rounding and curvature
//! explain, the step shrinks tenfold (twice at most), and a position that stays non-smooth is not
//! compared but counted in [`Report::kinks`], so a test can bound how many were left out.

use candle_core::{DType, Result, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Step of the central difference.
const EPS: f64 = 1e-6;

/// Relative disagreement of the two one-sided slopes above which a position straddles a kink.
const KINK_TOL: f64 = 1e-5;

/// Smaller steps tried at a kink before the position is left out.
const KINK_RETRIES: usize = 2;

/// Largest absolute elementwise difference of two f64 tensors of one shape (test comparisons).
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
    (a - b)?.abs()?.max_all()?.to_scalar::<f64>()
}

/// Outcome of a gradient check.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// Largest relative error over all checked positions.
    pub max_rel_err: f64,
    /// Input and flat index where it occurred.
    pub worst: (usize, usize),
    /// Positions compared.
    pub checked: usize,
    /// Positions left out because the function has a kink within the smallest step there (see
    /// the module docs); not counted in `checked`.
    pub kinks: usize,
}

fn outputs(f: &impl Fn(&[Tensor]) -> Result<Tensor>, inputs: &[Var]) -> Result<Tensor> {
    let ts: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
    f(&ts)
}

/// `Σ (a − b) ⊙ R`: the outputs are subtracted element by element before the sum, so the
/// difference of two nearby losses does not cancel catastrophically in one large sum (with 10⁵
/// outputs the sum's rounding alone would swamp a small gradient's difference quotient).
fn projected_diff(a: &Tensor, b: &Tensor, r: &Tensor) -> Result<f64> {
    ((a - b)? * r)?.sum_all()?.to_scalar::<f64>()
}

/// Checks the gradient of `f` with respect to every one of `inputs` (all f64) at `samples` positions
/// per input (or every position, if fewer).
pub fn check(
    f: impl Fn(&[Tensor]) -> Result<Tensor>,
    inputs: &[Var],
    samples: usize,
) -> Result<Report> {
    for (i, v) in inputs.iter().enumerate() {
        if v.dtype() != DType::F64 {
            candle_core::bail!(
                "gradcheck: input {i} is {:?}; run gradient checks in f64",
                v.dtype()
            );
        }
    }
    let ts: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
    let out = f(&ts)?;
    let n_out = out.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(0x6772_6164);
    let r: Vec<f64> = (0..n_out).map(|_| rng.random_range(-1.0..1.0)).collect();
    let r = Tensor::from_vec(r, out.shape(), out.device())?;
    let grads = (out * &r)?.sum_all()?.backward()?;

    let mut report = Report {
        max_rel_err: 0.0,
        worst: (0, 0),
        checked: 0,
        kinks: 0,
    };
    let f0 = outputs(&f, inputs)?;
    // Σ |f ⊙ R|: what the rounding of the projected differences scales with.
    let mag = (&f0 * &r)?.abs()?.sum_all()?.to_scalar::<f64>()?;
    for (i, v) in inputs.iter().enumerate() {
        let Some(g) = grads.get(v) else {
            candle_core::bail!("gradcheck: input {i} {:?} received no gradient", v.shape());
        };
        let g: Vec<f64> = g.flatten_all()?.to_vec1()?;
        let base = v.as_tensor().flatten_all()?.to_vec1::<f64>()?;
        let n = base.len();
        let positions: Vec<usize> = if n <= samples {
            (0..n).collect()
        } else {
            (0..samples).map(|_| rng.random_range(0..n)).collect()
        };
        let at = |j: usize, step: f64| -> Result<Tensor> {
            let mut moved = base.clone();
            moved[j] += step;
            v.set(&Tensor::from_vec(moved, v.shape(), v.device())?)?;
            let y = outputs(&f, inputs);
            v.set(&Tensor::from_vec(base.clone(), v.shape(), v.device())?)?;
            y
        };
        'positions: for j in positions {
            let mut eps = EPS;
            let mut tries = 0;
            let numeric = loop {
                let (fp, fm) = (at(j, eps)?, at(j, -eps)?);
                let up = projected_diff(&fp, &f0, &r)? / eps;
                let down = projected_diff(&f0, &fm, &r)? / eps;
                let slope_scale = up.abs().max(down.abs()).max(1e-3);
                // What rounding alone can put between the slopes: a few ulps of every output.
                let noise = 1e-15 * (mag + 1.0) / eps;
                if (up - down).abs() <= KINK_TOL * slope_scale + noise {
                    break projected_diff(&fp, &fm, &r)? / (2.0 * eps);
                }
                if tries == KINK_RETRIES {
                    report.kinks += 1;
                    continue 'positions;
                }
                tries += 1;
                eps /= 10.0;
            };
            let scale = g[j].abs().max(numeric.abs()).max(1e-3);
            let rel = (g[j] - numeric).abs() / scale;
            if rel > report.max_rel_err {
                report.max_rel_err = rel;
                report.worst = (i, j);
            }
            report.checked += 1;
        }
    }
    Ok(report)
}

/// A seeded standard-normal f64 tensor on the CPU: the inputs of gradient checks.
pub fn randn_f64(seed: u64, shape: &[usize]) -> Tensor {
    let n = shape.iter().product();
    let v: Vec<f64> = crate::init::randn_f32(seed, n)
        .into_iter()
        .map(f64::from)
        .collect();
    Tensor::from_vec(v, shape, &candle_core::Device::Cpu).expect("shape matches the element count")
}

/// [`randn_f64`] as a trainable `Var`.
pub fn randn_var_f64(seed: u64, shape: &[usize]) -> Var {
    Var::from_tensor(&randn_f64(seed, shape)).expect("a fresh tensor becomes a var")
}

/// Names of the vars in `varmap` that `grads` holds no gradient for — the check for models too large
/// for a finite-difference check of every parameter.
pub fn missing_grads(
    varmap: &candle_nn::VarMap,
    grads: &candle_core::backprop::GradStore,
) -> Vec<String> {
    let mut v: Vec<String> = varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .filter(|(_, var)| grads.get(var).is_none())
        .map(|(k, _)| k.clone())
        .collect();
    v.sort();
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn a_kink_inside_the_step_is_left_out_not_reported_as_an_error() {
        // relu at −4e-7 lies within ε = 1e-6 of its kink (a plain central difference gives a slope
        // of 0.3 there, against 0) but not within ε/10, where the check retries; at 3e-9 it stays
        // within every step tried, so that position is left out; at 0.5 there is no kink.
        let x =
            Var::from_tensor(&Tensor::new(&[3e-9f64, -4e-7, 0.5], &Device::Cpu).unwrap()).unwrap();
        let r = check(|t| t[0].relu(), &[x], 3).unwrap();
        assert!(r.max_rel_err < 1e-8, "{r:?}");
        assert_eq!((r.checked, r.kinks), (2, 1), "{r:?}");
    }

    #[test]
    fn a_cut_gradient_is_reported() {
        let x = Var::from_tensor(&Tensor::new(&[1.0f64, 2.0, 3.0], &Device::Cpu).unwrap()).unwrap();
        let e = check(|t| t[0].detach().sqr(), &[x], 3)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no gradient"), "{e}");
    }

    #[test]
    fn a_wrong_gradient_is_reported() {
        // candle's built-in conv1d weight gradient is wrong for batch > 1 and c_out > 1.
        let dev = Device::Cpu;
        let x = Var::from_tensor(
            &Tensor::from_vec(
                crate::init::randn_f32(1, 3 * 4 * 12)
                    .iter()
                    .map(|&v| v as f64)
                    .collect::<Vec<_>>(),
                (3, 4, 12),
                &dev,
            )
            .unwrap(),
        )
        .unwrap();
        let w = Var::from_tensor(
            &Tensor::from_vec(
                crate::init::randn_f32(2, 6 * 4 * 3)
                    .iter()
                    .map(|&v| v as f64)
                    .collect::<Vec<_>>(),
                (6, 4, 3),
                &dev,
            )
            .unwrap(),
        )
        .unwrap();
        let r = check(|t| t[0].conv1d(&t[1], 1, 1, 1, 1), &[x, w], 24).unwrap();
        assert!(
            r.max_rel_err > 1e-2,
            "the checker missed candle's conv1d bug: {r:?}"
        );
    }
}
