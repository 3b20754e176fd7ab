//! Seeded parameter initialisation.
//!
//! candle's initialisers (`Init::Randn`, `Init::Kaiming`, ...) draw from the
//! CPU's unseeded thread generator, so two runs of the same command would
//! start from different weights and a "resume reproduces the run" promise
//! could not be checked. The trainer builds every module through
//! [`seeded_var_builder`]: the model crate's seeded backend
//! (`worldfly_model::checkpoint::seeded_var_builder_from`, one ChaCha8 stream
//! per tensor name) with its base generator derived from the run seed, so the
//! same seed gives the same weights on every machine, whatever order modules
//! are built in.

use candle_core::Device;
use candle_nn::{VarBuilder, VarMap};

use crate::data::{rng_for, Stream};

/// A VarBuilder creating f32 variables in `varmap`, initialised from `seed`.
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, device: &Device) -> VarBuilder<'static> {
    worldfly_model::checkpoint::seeded_var_builder_from(varmap, rng_for(seed, Stream::Init, 0), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Result;
    use candle_nn::Init;

    #[test]
    fn same_seed_same_weights_and_inits_are_honoured() -> Result<()> {
        let build = |seed| -> Result<(Vec<f32>, Vec<f32>)> {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, seed, &Device::Cpu);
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
