//! Optimisation: AdamW, the cosine schedule with warm-up, clipping by global norm, and the EMA.
//!
//! Own implementations rather than candle-nn's `AdamW` because a resumed run needs the moments
//! (candle-nn keeps them private), and the EMA is Diffusion Policy's, which candle has not.

use crate::{Error, Result};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

/// AdamW hyper-parameters (the learning rate comes from the schedule at every step).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay λ: θ ← θ·(1 − lr·λ) before the Adam update (Loshchilov & Hutter),
    /// applied to every parameter, as Diffusion Policy and VGGT do.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// AdamW over named parameters, with its moments exposed for checkpoints.
pub struct AdamW {
    cfg: AdamWConfig,
    params: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Updates taken (the bias-correction exponent).
    t: u64,
}

impl AdamW {
    /// `params` in any order; they are kept sorted by name so checkpoints are canonical.
    pub fn new(mut params: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params
            .iter()
            .map(|(_, p)| p.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self {
            cfg,
            params,
            m,
            v,
            t: 0,
        })
    }

    /// The parameters, sorted by name.
    pub fn params(&self) -> &[(String, Var)] {
        &self.params
    }

    /// Updates taken so far.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// One update at learning rate `lr`. Parameters without a gradient are left alone (as PyTorch
    /// does for `grad = None`), decay included.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.t += 1;
        let AdamWConfig {
            beta1: b1,
            beta2: b2,
            eps,
            weight_decay: wd,
        } = self.cfg;
        let t = self.t as i32;
        let (bc1, bc2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        for (i, (_, p)) in self.params.iter().enumerate() {
            let Some(g) = grads.get(p.as_tensor()) else {
                continue;
            };
            // Detached: a gradient's op graph reaches back into the step's forward graph (candle
            // builds it from the tracked weights), and moments that kept it would chain every
            // step's graph to the next — the memory grew by the whole graph each step.
            let g = g.detach();
            let m = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?.detach();
            let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
            let denom = ((&v / bc2)?.sqrt()? + eps)?;
            let update = ((&m / bc1)? / denom)?;
            let next = ((p.as_tensor().detach() * (1.0 - lr * wd))? - (update * lr)?)?;
            p.set(&next)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// The moments as named tensors (`adam.m.<name>`, `adam.v.<name>`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (i, (name, _)) in self.params.iter().enumerate() {
            out.push((format!("adam.m.{name}"), self.m[i].clone()));
            out.push((format!("adam.v.{name}"), self.v[i].clone()));
        }
        out
    }

    /// Restores the moments and the step count from [`Self::state`]'s tensors.
    pub fn load_state(&mut self, get: &dyn Fn(&str) -> Result<Tensor>, t: u64) -> Result<()> {
        for (i, (name, p)) in self.params.iter().enumerate() {
            for (kind, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                *slot = state_tensor(get, &format!("adam.{kind}.{name}"), p)?;
            }
        }
        self.t = t;
        Ok(())
    }
}

/// Optimizer or EMA state `key` for parameter `p`, which must have its shape.
fn state_tensor(get: &dyn Fn(&str) -> Result<Tensor>, key: &str, p: &Var) -> Result<Tensor> {
    let x = get(key)?;
    if x.dims() != p.dims() {
        return Err(Error::Invalid(format!(
            "{key}: shape {:?}, the parameter has {:?}",
            x.dims(),
            p.dims()
        )));
    }
    Ok(x)
}

/// Scales the gradients of `params` so that their global L2 norm is at most `max_norm`
/// (PyTorch's `clip_grad_norm_`: coefficient `max_norm / (norm + 1e-6)`, capped at 1). Returns the
/// norm before clipping.
pub fn clip_grad_norm(
    grads: &mut GradStore,
    params: &[(String, Var)],
    max_norm: f64,
) -> Result<f64> {
    let mut sq = 0.0f64;
    for (_, p) in params {
        if let Some(g) = grads.get(p.as_tensor()) {
            sq += g
                .to_dtype(candle_core::DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?;
        }
    }
    let norm = sq.sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        for (_, p) in params {
            if let Some(g) = grads.get(p.as_tensor()) {
                let scaled = (g.detach() * coef)?;
                grads.insert(p.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

/// Cosine decay to 0 after a linear warm-up, as diffusers' `get_cosine_schedule_with_warmup` (which
/// Diffusion Policy uses): the multiplier for update `step` (0-based, counted before the update) is
/// `step / warmup` during the warm-up — so the very first update has lr 0, as there — and
/// `½·(1 + cos(π·p))` after it, `p = (step − warmup) / (total − warmup)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cosine {
    pub peak_lr: f64,
    pub warmup: u64,
    pub total: u64,
}

impl Cosine {
    /// The learning rate of update `step`.
    pub fn lr(&self, step: u64) -> f64 {
        let m = if step < self.warmup {
            step as f64 / self.warmup.max(1) as f64
        } else {
            let p = (step - self.warmup) as f64
                / (self.total.saturating_sub(self.warmup)).max(1) as f64;
            (0.5 * (1.0 + (std::f64::consts::PI * p).cos())).max(0.0)
        };
        self.peak_lr * m
    }
}

/// EMA constants (Diffusion Policy's `EMAModel` defaults: power 0.75, inv_gamma 1, max 0.9999).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmaConfig {
    pub power: f64,
    pub inv_gamma: f64,
    pub min_value: f64,
    pub max_value: f64,
    pub update_after_step: u64,
}

impl Default for EmaConfig {
    fn default() -> Self {
        Self {
            power: 0.75,
            inv_gamma: 1.0,
            min_value: 0.0,
            max_value: 0.9999,
            update_after_step: 0,
        }
    }
}

impl EmaConfig {
    /// The decay of the update made when `optimization_step` updates came before it:
    /// `1 − (1 + s/inv_gamma)^(−power)`, `s = optimization_step − update_after_step − 1`, 0 while
    /// `s ≤ 0`, clamped to `[min_value, max_value]`.
    pub fn decay(&self, optimization_step: u64) -> f64 {
        let s = optimization_step as i64 - self.update_after_step as i64 - 1;
        if s <= 0 {
            return 0.0;
        }
        let d = 1.0 - (1.0 + s as f64 / self.inv_gamma).powf(-self.power);
        d.clamp(self.min_value, self.max_value)
    }
}

/// The power-law EMA of a model's parameters: `θ_ema ← d·θ_ema + (1 − d)·θ` after every update.
pub struct Ema {
    cfg: EmaConfig,
    shadow: Vec<Tensor>,
    /// Updates made (DP's `optimization_step`).
    updates: u64,
}

impl Ema {
    /// Starts from a copy of `params`.
    pub fn new(params: &[(String, Var)], cfg: EmaConfig) -> Result<Self> {
        let shadow = params
            .iter()
            .map(|(_, p)| p.as_tensor().detach().copy())
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            shadow,
            updates: 0,
        })
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// One EMA update from the current `params` (the same list, in the same order, as at `new`).
    pub fn update(&mut self, params: &[(String, Var)]) -> Result<()> {
        let d = self.cfg.decay(self.updates);
        for (s, (_, p)) in self.shadow.iter_mut().zip(params) {
            // Detached, or each average would hold the previous one (and the weights) alive.
            *s = ((&*s * d)? + (p.as_tensor().detach() * (1.0 - d))?)?.detach();
        }
        self.updates += 1;
        Ok(())
    }

    /// The averaged weights, named as `params`.
    pub fn weights<'a>(
        &'a self,
        params: &'a [(String, Var)],
    ) -> impl Iterator<Item = (&'a str, &'a Tensor)> {
        params
            .iter()
            .zip(&self.shadow)
            .map(|((n, _), t)| (n.as_str(), t))
    }

    /// Restores the averaged weights (`ema.<name>`) and the update count.
    pub fn load_state(
        &mut self,
        params: &[(String, Var)],
        get: &dyn Fn(&str) -> Result<Tensor>,
        updates: u64,
    ) -> Result<()> {
        for (s, (name, p)) in self.shadow.iter_mut().zip(params) {
            *s = state_tensor(get, &format!("ema.{name}"), p)?;
        }
        self.updates = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn var(name: &str, v: &[f32]) -> (String, Var) {
        (
            name.into(),
            Var::from_tensor(&Tensor::new(v, &Device::Cpu).unwrap()).unwrap(),
        )
    }

    fn vals(v: &Var) -> Vec<f32> {
        v.as_tensor().to_vec1().unwrap()
    }

    /// Two AdamW steps on L = Σ c·x, worked by hand: g = c every step.
    #[test]
    fn adamw_matches_hand_computed_steps() {
        let cfg = AdamWConfig {
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
            weight_decay: 0.1,
        };
        let p = vec![var("w", &[1.0, -2.0])];
        let c = [0.5f64, -3.0];
        let mut opt = AdamW::new(p.clone(), cfg).unwrap();
        let mut expect = [1.0f64, -2.0];
        let (mut m, mut v) = ([0.0f64; 2], [0.0f64; 2]);
        for (t, lr) in [(1, 0.1f64), (2, 0.05)] {
            let x = p[0].1.as_tensor();
            let ct = Tensor::new(&[c[0] as f32, c[1] as f32], &Device::Cpu).unwrap();
            let loss = (x * ct).unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap(), lr).unwrap();
            for j in 0..2 {
                m[j] = 0.9 * m[j] + 0.1 * c[j];
                v[j] = 0.99 * v[j] + 0.01 * c[j] * c[j];
                let mh = m[j] / (1.0 - 0.9f64.powi(t));
                let vh = v[j] / (1.0 - 0.99f64.powi(t));
                expect[j] = expect[j] * (1.0 - lr * 0.1) - lr * mh / (vh.sqrt() + 1e-8);
            }
            let got = vals(&p[0].1);
            for j in 0..2 {
                assert!(
                    (f64::from(got[j]) - expect[j]).abs() < 1e-6,
                    "step {t}: {got:?} vs {expect:?}"
                );
            }
        }
        // The first step by hand: m̂ = g and v̂ = g², so it moves each weight by lr·sign(g) after the
        // decay; the second, with m̂ = g and v̂ = g² again (constant g), by the same rule.
        let first = [1.0 * (1.0 - 0.01) - 0.1, -2.0 * (1.0 - 0.01) + 0.1];
        let second = [
            first[0] * (1.0 - 0.005) - 0.05,
            first[1] * (1.0 - 0.005) + 0.05,
        ];
        for j in 0..2 {
            assert!(
                (expect[j] - second[j]).abs() < 1e-6,
                "{expect:?} vs {second:?}"
            );
        }
        assert_eq!(opt.steps(), 2);
        // The moments hold no op graph (they would chain every step's graph to the next).
        assert!(opt.state().iter().all(|(_, t)| !t.track_op()));
        let ema = Ema::new(&p, EmaConfig::default()).unwrap();
        assert!(ema.weights(&p).all(|(_, t)| !t.track_op()));
    }

    #[test]
    fn adamw_skips_parameters_without_gradient() {
        let p = vec![var("a", &[1.0]), var("b", &[2.0])];
        let mut opt = AdamW::new(p.clone(), AdamWConfig::default()).unwrap();
        let loss = (p[0].1.as_tensor() * 3.0).unwrap().sum_all().unwrap();
        opt.step(&loss.backward().unwrap(), 0.1).unwrap();
        assert_eq!(vals(&p[1].1), vec![2.0]);
        assert!(vals(&p[0].1)[0] < 1.0);
    }

    #[test]
    fn clipping_scales_to_the_global_norm() {
        let p = vec![var("a", &[0.0, 0.0]), var("b", &[0.0])];
        let ca = Tensor::new(&[3.0f32, 0.0], &Device::Cpu).unwrap();
        let loss = ((p[0].1.as_tensor() * ca).unwrap().sum_all().unwrap()
            + (p[1].1.as_tensor() * 4.0).unwrap().sum_all().unwrap())
        .unwrap();
        let mut g = loss.backward().unwrap();
        let norm = clip_grad_norm(&mut g, &p, 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-9);
        let ga: Vec<f32> = g.get(p[0].1.as_tensor()).unwrap().to_vec1().unwrap();
        let gb: Vec<f32> = g.get(p[1].1.as_tensor()).unwrap().to_vec1().unwrap();
        let k = 1.0 / (5.0 + 1e-6);
        assert!((f64::from(ga[0]) - 3.0 * k).abs() < 1e-6 && ga[1] == 0.0);
        assert!((f64::from(gb[0]) - 4.0 * k).abs() < 1e-6);
        // Below the threshold nothing changes.
        let mut g = loss.backward().unwrap();
        assert!((clip_grad_norm(&mut g, &p, 10.0).unwrap() - 5.0).abs() < 1e-9);
        let ga: Vec<f32> = g.get(p[0].1.as_tensor()).unwrap().to_vec1().unwrap();
        assert_eq!(ga, vec![3.0, 0.0]);
    }

    #[test]
    fn cosine_schedule_by_hand() {
        let s = Cosine {
            peak_lr: 1e-3,
            warmup: 10,
            total: 110,
        };
        assert_eq!(s.lr(0), 0.0);
        assert!((s.lr(5) - 5e-4).abs() < 1e-15);
        assert!((s.lr(10) - 1e-3).abs() < 1e-15);
        assert!((s.lr(60) - 5e-4).abs() < 1e-12, "half-way: cos(π/2) = 0");
        assert!(
            (s.lr(35) - 1e-3 * 0.5 * (1.0 + (std::f64::consts::PI * 0.25).cos())).abs() < 1e-15
        );
        assert!(s.lr(110).abs() < 1e-15 && s.lr(500) >= 0.0);
    }

    #[test]
    fn ema_decay_matches_diffusion_policy() {
        let c = EmaConfig::default();
        assert_eq!(c.decay(0), 0.0);
        assert_eq!(c.decay(1), 0.0);
        for (step, want) in [(2u64, 0.405), (10, 0.822), (100, 0.968), (10_000, 0.999)] {
            assert!(
                (c.decay(step) - want).abs() < 1e-3,
                "{step}: {}",
                c.decay(step)
            );
        }
        assert_eq!(c.decay(10_000_000), 0.9999);
    }

    #[test]
    fn ema_updates_by_hand() {
        let p = vec![var("w", &[1.0])];
        let mut ema = Ema::new(&p, EmaConfig::default()).unwrap();
        let mut expect = 1.0f64;
        for (k, x) in [2.0f32, 4.0, 8.0, 16.0].into_iter().enumerate() {
            p[0].1
                .set(&Tensor::new(&[x], &Device::Cpu).unwrap())
                .unwrap();
            ema.update(&p).unwrap();
            let d = EmaConfig::default().decay(k as u64);
            expect = d * expect + (1.0 - d) * f64::from(x);
        }
        // Steps 0 and 1 copy; then d = 1 − 2^−0.75 and 1 − 3^−0.75.
        let d2 = 1.0 - 2f64.powf(-0.75);
        let d3 = 1.0 - 3f64.powf(-0.75);
        let hand = d3 * (d2 * 4.0 + (1.0 - d2) * 8.0) + (1.0 - d3) * 16.0;
        assert!((expect - hand).abs() < 1e-12);
        let got: Vec<f32> = ema.weights(&p).next().unwrap().1.to_vec1().unwrap();
        assert!((f64::from(got[0]) - hand).abs() < 1e-5, "{got:?} vs {hand}");
        assert_eq!(ema.updates(), 4);
    }
}
