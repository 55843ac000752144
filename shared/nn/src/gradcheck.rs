//! Central finite-difference gradient checks, in f64.
//!
//! The loss is `sum(f(inputs) ⊙ R)` with a fixed random `R`, so every output element matters. For a
//! sample of positions in every input, the analytic gradient from `backward()` is compared with
//! `(L(x + ε) − L(x − ε)) / 2ε`. An input that gets no gradient at all is an error — that is how the
//! silently dropped gradients of candle's fused ops show up.

use candle_core::{DType, Result, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Step of the central difference.
const EPS: f64 = 1e-6;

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
    /// Positions checked.
    pub checked: usize,
}

fn loss(f: &impl Fn(&[Tensor]) -> Result<Tensor>, inputs: &[Var], r: &Tensor) -> Result<Tensor> {
    let ts: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
    (f(&ts)? * r)?.sum_all()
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
    };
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
        for j in positions {
            let mut plus = base.clone();
            plus[j] += EPS;
            v.set(&Tensor::from_vec(plus, v.shape(), v.device())?)?;
            let lp = loss(&f, inputs, &r)?.to_scalar::<f64>()?;
            let mut minus = base.clone();
            minus[j] -= EPS;
            v.set(&Tensor::from_vec(minus, v.shape(), v.device())?)?;
            let lm = loss(&f, inputs, &r)?.to_scalar::<f64>()?;
            v.set(&Tensor::from_vec(base.clone(), v.shape(), v.device())?)?;
            let numeric = (lp - lm) / (2.0 * EPS);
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
