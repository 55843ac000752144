//! Seeded initialisation through a `VarBuilder` backend.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// FNV-1a of a name, mixed into the seed so every tensor has its own stream.
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Draws `n` values for `init` from the stream of (`seed`, `name`).
pub fn draw(seed: u64, name: &str, init: Init, shape: &Shape) -> Vec<f64> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ name_hash(name));
    let normal =
        |rng: &mut ChaCha8Rng, std: f64| -> f64 { rng.sample::<f64, _>(StandardNormal) * std };
    match init {
        Init::Const(c) => vec![c; n],
        Init::Randn { mean, stdev } => (0..n).map(|_| mean + normal(&mut rng, stdev)).collect(),
        Init::Uniform { lo, up } => (0..n).map(|_| rng.random_range(lo..up)).collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape).max(1) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Normal => {
                    (0..n).map(|_| normal(&mut rng, std)).collect()
                }
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    (0..n).map(|_| rng.random_range(-b..b)).collect()
                }
            }
        }
    }
}

/// A `VarBuilder` backend that creates every requested tensor from a seeded RNG, optionally as a
/// trainable `Var` registered in a `VarMap`.
struct Seeded {
    seed: u64,
    varmap: Option<VarMap>,
}

impl SimpleBackend for Seeded {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        if let Some(vm) = &self.varmap {
            let data = vm.data().lock().expect("varmap lock");
            if let Some(v) = data.get(name) {
                if v.shape() != &s {
                    candle_core::bail!(
                        "{name}: requested {s:?}, already created as {:?}",
                        v.shape()
                    );
                }
                return Ok(v.as_tensor().clone());
            }
        }
        let t = Tensor::from_vec(draw(self.seed, name, h, &s), s, dev)?.to_dtype(dtype)?;
        match &self.varmap {
            Some(vm) => {
                let var = Var::from_tensor(&t)?;
                let t = var.as_tensor().clone();
                vm.data()
                    .lock()
                    .expect("varmap lock")
                    .insert(name.to_owned(), var);
                Ok(t)
            }
            None => Ok(t),
        }
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("{name}: a seeded initialiser needs the shape of every tensor")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// A `VarBuilder` whose tensors are constants drawn from `seed` (inference with random weights).
pub fn seeded_var_builder(seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(Seeded { seed, varmap: None }),
        dtype,
        device.clone(),
    )
}

/// A `VarBuilder` whose tensors are trainable `Var`s drawn from `seed` and registered in `varmap`.
pub fn seeded_vars(
    seed: u64,
    varmap: &VarMap,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(Seeded {
            seed,
            varmap: Some(varmap.clone()),
        }),
        dtype,
        device.clone(),
    )
}

/// `n` standard-normal `f32` values from `seed`, e.g. diffusion noise.
pub fn randn_f32(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_tensor_regardless_of_order() {
        let dev = Device::Cpu;
        let a = seeded_var_builder(7, DType::F32, &dev);
        let x1 = a
            .get_with_hints((3, 4), "x", candle_nn::init::DEFAULT_KAIMING_NORMAL)
            .unwrap();
        let b = seeded_var_builder(7, DType::F32, &dev);
        let _y = b
            .get_with_hints(
                (5,),
                "y",
                Init::Randn {
                    mean: 0.,
                    stdev: 1.,
                },
            )
            .unwrap();
        let x2 = b
            .get_with_hints((3, 4), "x", candle_nn::init::DEFAULT_KAIMING_NORMAL)
            .unwrap();
        let d = (x1 - x2)
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
        let c = seeded_var_builder(8, DType::F32, &dev);
        let x3 = c
            .get_with_hints((3, 4), "x", candle_nn::init::DEFAULT_KAIMING_NORMAL)
            .unwrap();
        let x1 = a
            .get_with_hints((3, 4), "x", candle_nn::init::DEFAULT_KAIMING_NORMAL)
            .unwrap();
        let d = (x1 - x3)
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d > 0.0);
    }

    #[test]
    fn seeded_vars_are_registered_and_trainable() {
        let vm = VarMap::new();
        let vb = seeded_vars(1, &vm, DType::F64, &Device::Cpu);
        let w = vb
            .pp("lin")
            .get_with_hints((2, 2), "weight", Init::Const(0.5))
            .unwrap();
        assert_eq!(vm.all_vars().len(), 1);
        let loss = w.sum_all().unwrap();
        let g = loss.backward().unwrap();
        assert!(g.get(&vm.all_vars()[0]).is_some());
    }
}
