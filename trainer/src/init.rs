//! Seeded parameter initialisation.
//!
//! candle's initialisers (`Init::Randn`, `Init::Kaiming`, ...) draw from the
//! CPU's unseeded thread generator, so two runs of the same command would
//! start from different weights and a "resume reproduces the run" promise
//! could not be checked. [`SeededVarMap`] is a VarBuilder backend that honours
//! every `Init` exactly as candle defines it but draws each tensor from a
//! ChaCha8 stream keyed by `(seed, SHA-256 of the tensor name)`: the same seed
//! gives the same weights on every machine, whatever order modules are built in.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::Rng;
use sha2::{Digest, Sha256};

use crate::data::{rng_for, Stream};

/// A [`VarMap`] whose new variables are initialised from a seed.
#[derive(Clone)]
pub struct SeededVarMap {
    inner: VarMap,
    seed: u64,
}

impl SeededVarMap {
    /// Wraps `inner` (variables are inserted there).
    pub fn new(inner: VarMap, seed: u64) -> Self {
        Self { inner, seed }
    }

    /// A VarBuilder creating variables in `varmap` from `seed`.
    pub fn var_builder(varmap: &VarMap, seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(Self::new(varmap.clone(), seed)), dtype, device.clone())
    }

    fn draw(&self, shape: &Shape, name: &str, init: Init) -> Vec<f32> {
        let n = shape.elem_count();
        let digest = Sha256::digest(name.as_bytes());
        let mut key = [0u8; 8];
        key.copy_from_slice(&digest[..8]);
        let mut rng = rng_for(self.seed, Stream::Init, u64::from_le_bytes(key));
        let normal = |rng: &mut rand_chacha::ChaCha8Rng| -> f64 {
            let u1: f64 = 1.0 - rng.random::<f64>();
            let u2: f64 = rng.random::<f64>();
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        };
        let uniform = |rng: &mut rand_chacha::ChaCha8Rng, lo: f64, up: f64| lo + (up - lo) * rng.random::<f64>();
        match init {
            Init::Const(c) => vec![c as f32; n],
            Init::Randn { mean, stdev } => (0..n).map(|_| (mean + stdev * normal(&mut rng)) as f32).collect(),
            Init::Uniform { lo, up } => (0..n).map(|_| uniform(&mut rng, lo, up) as f32).collect(),
            Init::Kaiming { dist, fan, non_linearity } => {
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        (0..n).map(|_| uniform(&mut rng, -bound, bound) as f32).collect()
                    }
                    NormalOrUniform::Normal => (0..n).map(|_| (std * normal(&mut rng)) as f32).collect(),
                }
            }
        }
    }
}

impl candle_nn::var_builder::SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.inner.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape())
            }
            return Ok(v.as_tensor().clone());
        }
        let values = self.draw(&s, name, h);
        let var = Var::from_tensor(&Tensor::from_vec(values, s, &Device::Cpu)?.to_dtype(dtype)?.to_device(dev)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("`get_unchecked` needs a shape for a new variable ({name})")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.inner.data().lock().map(|d| d.contains_key(name)).unwrap_or(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_weights_and_inits_are_honoured() -> Result<()> {
        let build = |seed| -> Result<(Vec<f32>, Vec<f32>)> {
            let vm = VarMap::new();
            let vb = SeededVarMap::var_builder(&vm, seed, DType::F32, &Device::Cpu);
            let w = vb.get_with_hints((64, 32), "w", Init::Randn { mean: 0.0, stdev: 0.02 })?;
            let b = vb.get_with_hints(32, "b", Init::Const(1.0))?;
            Ok((w.flatten_all()?.to_vec1()?, b.to_vec1()?))
        };
        let (a, ab) = build(1)?;
        let (b, _) = build(1)?;
        let (c, _) = build(2)?;
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(ab.iter().all(|&x| x == 1.0));
        let n = a.len() as f64;
        let std = (a.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>() / n).sqrt();
        assert!((std - 0.02).abs() < 0.002, "std {std}");
        Ok(())
    }
}
