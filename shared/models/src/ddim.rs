//! DDIM sampling exactly as diffusers' `DDIMScheduler` computes it for Diffusion Policy:
//! `squaredcos_cap_v2` betas over 100 training steps, "leading" timestep spacing, epsilon prediction,
//! `clip_sample` to [−1, 1], `set_alpha_to_one`, eta = 0 (`scheduling_ddim.py`).
//!
//! The arithmetic follows diffusers' dtypes: betas from f64 math stored as f32, `alphas_cumprod` as
//! torch's cumprod computes it (f64 accumulator, f32 results), and each step's element-wise formula in f32 — done here on plain `f32`s, so
//! the result matches PyTorch's to the last bit or two.

use crate::{Error, Result};
use candle_core::Tensor;

/// Scheduler settings. Defaults are the Diffusion Policy / R3DP ones.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Training diffusion steps N. Default: 100.
    pub num_train_timesteps: usize,
    /// Sampling steps. Default: 10 (timesteps 90, 80, …, 0).
    pub num_inference_steps: usize,
    /// Clamp the predicted x̂0 to ±`clip_sample_range`. Default: true.
    pub clip_sample: bool,
    /// Default: 1.0.
    pub clip_sample_range: f32,
    /// Use ᾱ = 1 after the last step (else ᾱ_0). Default: true.
    pub set_alpha_to_one: bool,
    /// Added to every timestep. Default: 0.
    pub steps_offset: usize,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            num_train_timesteps: 100,
            num_inference_steps: 10,
            clip_sample: true,
            clip_sample_range: 1.0,
            set_alpha_to_one: true,
            steps_offset: 0,
        }
    }
}

/// The scheduler.
#[derive(Debug, Clone)]
pub struct Ddim {
    cfg: Config,
    betas: Vec<f32>,
    alphas_cumprod: Vec<f32>,
    final_alpha_cumprod: f32,
    timesteps: Vec<usize>,
}

/// ᾱ(s) of the cosine schedule (Nichol & Dhariwal), as diffusers' `betas_for_alpha_bar`.
fn alpha_bar(s: f64) -> f64 {
    ((s + 0.008) / 1.008 * std::f64::consts::PI / 2.0)
        .cos()
        .powi(2)
}

impl Ddim {
    /// Builds the schedule.
    pub fn new(cfg: Config) -> Result<Self> {
        let n = cfg.num_train_timesteps;
        if n == 0 {
            return Err(Error::Config {
                model: "ddim",
                field: "num_train_timesteps",
                value: n.to_string(),
                expected: "at least 1".into(),
            });
        }
        if cfg.num_inference_steps == 0 || cfg.num_inference_steps > n {
            return Err(Error::Config {
                model: "ddim",
                field: "num_inference_steps",
                value: cfg.num_inference_steps.to_string(),
                expected: format!("1..={n} (num_train_timesteps)"),
            });
        }
        let betas: Vec<f32> = (0..n)
            .map(|i| {
                let (t1, t2) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
                (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999) as f32
            })
            .collect();
        // alphas = 1 − β in f32; torch.cumprod on the CPU accumulates f32 inputs in f64 and rounds
        // each partial product to f32 (verified against diffusers in tests/data).
        let mut alphas_cumprod = Vec::with_capacity(n);
        let mut acc = 1.0f64;
        for &b in &betas {
            acc *= f64::from(1.0f32 - b);
            alphas_cumprod.push(acc as f32);
        }
        let final_alpha_cumprod = if cfg.set_alpha_to_one {
            1.0
        } else {
            alphas_cumprod[0]
        };
        // "leading": arange(0, steps) * (N // steps), reversed, plus the offset.
        let ratio = n / cfg.num_inference_steps;
        let timesteps = (0..cfg.num_inference_steps)
            .rev()
            .map(|i| i * ratio + cfg.steps_offset)
            .collect();
        Ok(Self {
            cfg,
            betas,
            alphas_cumprod,
            final_alpha_cumprod,
            timesteps,
        })
    }

    /// β_t, f32.
    pub fn betas(&self) -> &[f32] {
        &self.betas
    }

    /// ᾱ_t, f32.
    pub fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    /// The sampling timesteps, decreasing.
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    fn alpha_at(&self, t: usize) -> Result<f32> {
        self.alphas_cumprod
            .get(t)
            .copied()
            .ok_or_else(|| Error::Config {
                model: "ddim",
                field: "timestep",
                value: t.to_string(),
                expected: format!("0..{}", self.alphas_cumprod.len()),
            })
    }

    /// One reverse step from `x_t` with the model's noise prediction `eps` at timestep `t`; returns
    /// x_{t − N/steps}. Both tensors are f32 of the same shape.
    pub fn step(&self, eps: &Tensor, t: usize, x: &Tensor) -> Result<Tensor> {
        let a_t = self.alpha_at(t)?;
        let prev =
            t as isize - (self.cfg.num_train_timesteps / self.cfg.num_inference_steps) as isize;
        let a_prev = if prev >= 0 {
            self.alpha_at(prev as usize)?
        } else {
            self.final_alpha_cumprod
        };
        let (sqrt_a, sqrt_b) = (a_t.sqrt(), (1.0f32 - a_t).sqrt());
        let (sqrt_a_prev, dir) = (a_prev.sqrt(), (1.0f32 - a_prev).sqrt());
        let range = self.cfg.clip_sample_range;
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let es = eps.flatten_all()?.to_vec1::<f32>()?;
        if xs.len() != es.len() {
            return Err(Error::Shape {
                model: "ddim",
                input: "eps",
                actual: eps.dims().to_vec(),
                expected: format!("{:?} (the sample's shape)", x.dims()),
            });
        }
        let out: Vec<f32> = xs
            .iter()
            .zip(&es)
            .map(|(&x, &e)| {
                let mut x0 = (x - sqrt_b * e) / sqrt_a;
                if self.cfg.clip_sample {
                    x0 = x0.clamp(-range, range);
                }
                sqrt_a_prev * x0 + dir * e
            })
            .collect();
        Ok(Tensor::from_vec(out, x.shape(), x.device())?)
    }

    /// Forward diffusion `√ᾱ_t·x0 + √(1−ᾱ_t)·ε`, with one timestep per batch element (dim 0).
    pub fn add_noise(&self, x0: &Tensor, eps: &Tensor, t: &[usize]) -> Result<Tensor> {
        let b = x0.dim(0)?;
        if t.len() != b {
            return Err(Error::Shape {
                model: "ddim",
                input: "t",
                actual: vec![t.len()],
                expected: format!("[{b}] (one timestep per batch element)"),
            });
        }
        let per = x0.elem_count() / b.max(1);
        let xs = x0.flatten_all()?.to_vec1::<f32>()?;
        let es = eps.flatten_all()?.to_vec1::<f32>()?;
        let mut out = Vec::with_capacity(xs.len());
        for (i, &ti) in t.iter().enumerate() {
            let a = self.alpha_at(ti)?;
            let (sa, sb) = (a.sqrt(), (1.0f32 - a).sqrt());
            for j in i * per..(i + 1) * per {
                out.push(sa * xs[j] + sb * es[j]);
            }
        }
        Ok(Tensor::from_vec(out, x0.shape(), x0.device())?)
    }

    /// The full sampling loop: `model(x, t)` predicts ε; starts from `x_init` (standard normal noise).
    pub fn sample(
        &self,
        x_init: Tensor,
        mut model: impl FnMut(&Tensor, usize) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let mut x = x_init;
        for &t in &self.timesteps {
            let eps = model(&x, t)?;
            x = self.step(&eps, t, &x)?;
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn alphas_cumprod_match_diffusers_reference_values() {
        let d = Ddim::new(Config::default()).unwrap();
        let a = d.alphas_cumprod();
        assert!((a[90] - 0.019_544_372).abs() <= 1e-7, "{}", a[90]);
        assert!((a[0] - 0.999_368_7).abs() <= 1e-7, "{}", a[0]);
        assert!((d.betas()[99] - 0.999).abs() < 1e-7);
    }

    #[test]
    fn leading_spacing_gives_ninety_down_to_zero() {
        let d = Ddim::new(Config::default()).unwrap();
        assert_eq!(d.timesteps(), &[90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        let sixteen = Ddim::new(Config {
            num_inference_steps: 16,
            ..Config::default()
        })
        .unwrap();
        assert_eq!(sixteen.timesteps()[..3], [90, 84, 78]);
        assert!(sixteen.timesteps().windows(2).all(|w| w[0] > w[1]));
    }

    #[test]
    fn one_step_matches_the_formula_by_hand() {
        // t = 50 → prev 40. ᾱ_50 and ᾱ_40 from the schedule, x̂0 clipped, direction with the raw ε.
        let d = Ddim::new(Config::default()).unwrap();
        let (a, ap) = (d.alphas_cumprod()[50], d.alphas_cumprod()[40]);
        let x = Tensor::new(&[0.5f32, -3.0, 2.5], &Device::Cpu).unwrap();
        let e = Tensor::new(&[0.1f32, 0.2, -0.3], &Device::Cpu).unwrap();
        let got = d.step(&e, 50, &x).unwrap().to_vec1::<f32>().unwrap();
        for (i, (&xv, &ev)) in [0.5f32, -3.0, 2.5]
            .iter()
            .zip(&[0.1f32, 0.2, -0.3])
            .enumerate()
        {
            let x0 = ((xv as f64 - (1.0 - a as f64).sqrt() * ev as f64) / (a as f64).sqrt())
                .clamp(-1.0, 1.0);
            let want = (ap as f64).sqrt() * x0 + (1.0 - ap as f64).sqrt() * ev as f64;
            assert!(
                (got[i] as f64 - want).abs() < 1e-6,
                "{i}: {} vs {want}",
                got[i]
            );
        }
        // The last step (t = 0 → ᾱ_prev = 1) returns the clipped x̂0.
        let last = d.step(&e, 0, &x).unwrap().to_vec1::<f32>().unwrap();
        assert!(last.iter().all(|v| v.abs() <= 1.0));
    }

    #[test]
    fn golden_vector_of_the_notes() {
        let d = Ddim::new(Config::default()).unwrap();
        let x = Tensor::new(&[-1.5f32, 0.0, 0.7], &Device::Cpu).unwrap();
        let out = d
            .sample(x, |x, t| Ok(((x * 0.1)? + 0.01 * t as f64 / 100.0)?))
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let want = [-0.941_877_3f32, -0.046_480_2, 0.941_434_3];
        for (g, w) in out.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{out:?}");
        }
    }

    fn fixture() -> std::collections::HashMap<String, Tensor> {
        let path = format!(
            "{}/../../tests/data/ddim_reference.safetensors",
            env!("CARGO_MANIFEST_DIR")
        );
        candle_core::safetensors::load(&path, &Device::Cpu)
            .unwrap_or_else(|e| panic!("{path}: {e}"))
    }

    fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn schedule_and_sampling_match_diffusers() {
        let f = fixture();
        let d = Ddim::new(Config::default()).unwrap();
        let ac = f["alphas_cumprod"].to_vec1::<f32>().unwrap();
        let betas = f["betas"].to_vec1::<f32>().unwrap();
        for t in 0..100 {
            assert!(
                (ac[t] - d.alphas_cumprod()[t]).abs() <= 1e-7,
                "alphas_cumprod[{t}]"
            );
            assert!((betas[t] - d.betas()[t]).abs() <= 1e-7, "betas[{t}]");
        }
        let ts: Vec<usize> = f["timesteps"]
            .to_vec1::<i64>()
            .unwrap()
            .iter()
            .map(|&t| t as usize)
            .collect();
        assert_eq!(ts, d.timesteps());
        for (init, trace) in [("x_init", "trace"), ("x_init3", "trace3")] {
            let mut x = f[init].clone();
            for (i, &t) in d.timesteps().iter().enumerate() {
                let eps = ((&x * 0.1).unwrap() + 0.01 * t as f64 / 100.0).unwrap();
                x = d.step(&eps, t, &x).unwrap();
                let want = f[trace].get(i).unwrap();
                assert!(
                    max_abs(&x, &want) < 1e-6,
                    "{trace} step {i} (t = {t}): {}",
                    max_abs(&x, &want)
                );
            }
        }
        let t = f["step_t"].to_vec1::<i64>().unwrap()[0] as usize;
        let out = d.step(&f["step_eps"], t, &f["step_x"]).unwrap();
        assert!(max_abs(&out, &f["step_out"]) < 1e-6);
        let nt: Vec<usize> = f["noise_t"]
            .to_vec1::<i64>()
            .unwrap()
            .iter()
            .map(|&t| t as usize)
            .collect();
        let noisy = d.add_noise(&f["noise_x0"], &f["noise_eps"], &nt).unwrap();
        assert!(max_abs(&noisy, &f["noise_out"]) < 1e-6);
    }

    #[test]
    fn bad_configs_are_rejected() {
        let e = Ddim::new(Config {
            num_inference_steps: 0,
            ..Config::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("num_inference_steps = 0"), "{e}");
        let e = Ddim::new(Config {
            num_inference_steps: 101,
            ..Config::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("1..=100"), "{e}");
    }
}
