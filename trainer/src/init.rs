//! Seeded initialization of the trainer's own networks (critics, value
//! head, QMIX's mixer): a run given the same seed starts them from the same
//! weights, so two runs of one command learn the same thing.
//!
//! candle draws a variable's initial values from its CPU device's generator,
//! which cannot be seeded (`Device::set_seed` fails on the CPU). A
//! [`Seeded`] var builder draws each new variable from the distribution the
//! layer asked for (its [`Init`]: constant, uniform, normal or Kaiming, as
//! candle would) with a generator seeded by the run's seed and the
//! variable's name, and keeps it in a [`VarMap`] as candle's own builder
//! does. Values depend on the name only, never on the order in which the
//! layers are built. The policy's weights are seeded otherwise
//! (`policy::checkpoint::seeded_weights`).

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use sha2::{Digest, Sha256};

/// A var builder over `vars` whose new variables are drawn from generators
/// seeded by `seed`, the `network` they belong to (twin critics start
/// apart) and their names.
pub fn var_builder(
    vars: &VarMap,
    seed: u64,
    network: &str,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(Seeded {
            vars: vars.clone(),
            seed,
            network: network.to_string(),
        }),
        DType::F32,
        device.clone(),
    )
}

/// The backend of [`var_builder`].
struct Seeded {
    vars: VarMap,
    seed: u64,
    network: String,
}

/// The generator of the variable `name` of `network` in a run seeded by
/// `seed`: the first eight bytes of SHA-256 over the three (stable across
/// builds and platforms, where `std`'s hasher is not).
fn generator(seed: u64, network: &str, name: &str) -> StdRng {
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(network.as_bytes());
    h.update([0]);
    h.update(name.as_bytes());
    let digest = h.finalize();
    let mut first = [0u8; 8];
    first.copy_from_slice(&digest[..8]);
    StdRng::seed_from_u64(u64::from_le_bytes(first))
}

/// `shape`'s values drawn as `init` says, from `rng`.
fn draw(init: Init, shape: &Shape, rng: &mut StdRng) -> Vec<f32> {
    let n = shape.elem_count();
    let uniform = |rng: &mut StdRng, lo: f64, up: f64| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..up) as f32).collect()
    };
    let normal = |rng: &mut StdRng, mean: f64, stdev: f64| -> Vec<f32> {
        (0..n)
            .map(|_| (mean + stdev * rng.sample::<f64, _>(rand_distr::StandardNormal)) as f32)
            .collect()
    };
    match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => uniform(rng, lo, up),
        Init::Randn { mean, stdev } => normal(rng, mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            // candle's own rule (candle_nn::Init::var).
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(rng, -bound, bound)
                }
                NormalOrUniform::Normal => normal(rng, 0.0, std),
            }
        }
    }
}

impl SimpleBackend for Seeded {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.vars.data().lock().expect("var map lock");
        if let Some(v) = data.get(name) {
            let t = v.as_tensor();
            if t.shape() != &s {
                candle_core::bail!("variable {name} has shape {:?}, asked for {s:?}", t.shape());
            }
            return t.to_dtype(dtype);
        }
        let values = draw(h, &s, &mut generator(self.seed, &self.network, name));
        let var = Var::from_tensor(&Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> Result<Tensor> {
        let data = self.vars.data().lock().expect("var map lock");
        match data.get(name) {
            Some(v) => v.as_tensor().to_dtype(dtype),
            None => candle_core::bail!("no variable {name}"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars
            .data()
            .lock()
            .expect("var map lock")
            .contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(vm: &VarMap, name: &str) -> Vec<f32> {
        let data = vm.data().lock().unwrap();
        data[name]
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    fn build(seed: u64, reversed: bool) -> VarMap {
        build_network(seed, "net", reversed)
    }

    fn build_network(seed: u64, network: &str, reversed: bool) -> VarMap {
        let vm = VarMap::new();
        let vb = var_builder(&vm, seed, network, &Device::Cpu);
        let mut layers = vec!["a", "b"];
        if reversed {
            layers.reverse();
        }
        for l in layers {
            candle_nn::linear(16, 8, vb.pp(l)).unwrap();
        }
        vm
    }

    #[test]
    fn one_seed_gives_one_set_of_weights_whatever_the_build_order() {
        let (x, y) = (build(7, false), build(7, true));
        for name in ["a.weight", "a.bias", "b.weight", "b.bias"] {
            assert_eq!(values(&x, name), values(&y, name), "{name}");
        }
        let other = build(8, false);
        assert_ne!(values(&x, "a.weight"), values(&other, "a.weight"));
        let twin = build_network(7, "twin", false);
        assert_ne!(values(&x, "a.weight"), values(&twin, "a.weight"));
        assert_ne!(values(&x, "a.weight"), values(&x, "b.weight"));
    }

    #[test]
    fn values_follow_the_layer_s_own_distribution() {
        // candle's linear layer: Kaiming-normal weights (std sqrt(2 / fan
        // in)), biases uniform within 1/sqrt(fan in).
        let vm = build(3, false);
        let w = values(&vm, "a.weight");
        let std = (w.iter().map(|v| v * v).sum::<f32>() / w.len() as f32).sqrt();
        let expected = (2.0f32 / 16.0).sqrt();
        assert!(
            (std - expected).abs() < 0.25 * expected,
            "{std} against {expected}"
        );
        let b = values(&vm, "a.bias");
        let bound = 1.0 / 16f32.sqrt();
        assert!(b.iter().all(|v| v.abs() <= bound), "{b:?}");
        assert!(b.iter().any(|v| v.abs() > 0.5 * bound), "{b:?}");
        // A second get of the same name is the same variable.
        let vb = var_builder(&vm, 99, "net", &Device::Cpu);
        let again = vb
            .pp("a")
            .get_with_hints((8, 16), "weight", candle_nn::init::ZERO)
            .unwrap();
        assert_eq!(again.flatten_all().unwrap().to_vec1::<f32>().unwrap(), w);
    }
}
