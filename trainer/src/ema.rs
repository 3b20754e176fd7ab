//! An exponential moving average of the policy's weights (`--ema-decay`).
//!
//! Diffusion and flow-matching policies are usually sampled from an EMA of
//! their weights rather than from the last iterate (DDPM, DiT, Diffusion
//! Policy; not in the WorldFly paper): with small batches and a high peak
//! learning rate the last iterate carries the noise of its last updates,
//! and the average smooths it out at no training cost. The average never
//! feeds back into training, so a run with `--ema-decay` follows exactly the
//! trajectory of the same run without it; only what is validated, exported
//! and shipped differs.
//!
//! After update `n` (1-based) every shadow tensor becomes
//! `s = d_n s + (1 - d_n) theta` with `d_n = min(decay, (1 + n) / (10 + n))`,
//! the warm-up of TensorFlow's `ExponentialMovingAverage(num_updates=...)`:
//! the early shadow follows the weights closely instead of lingering at the
//! initialisation for ~1 / (1 - decay) updates. The shadow starts as a copy
//! of the weights training starts from (fresh or `--init-from`), and it is
//! checkpointed (`ema.safetensors`) so a resumed run averages exactly as an
//! uninterrupted one.

use std::collections::HashMap;

use candle_core::{Tensor, Var};

use crate::error::{Result, TrainerError};
use crate::optim::tensor_for_var;

/// The shadow weights' file inside a checkpoint directory.
pub const EMA_WEIGHTS: &str = "ema.safetensors";

/// The effective decay after update `n` (1-based) for a configured `decay`.
pub fn decay_at(decay: f64, n: u64) -> f64 {
    decay.min((1.0 + n as f64) / (10.0 + n as f64))
}

/// Checks a configured decay: in (0, 1).
pub fn validate_decay(decay: f64) -> Result<()> {
    if decay.is_finite() && decay > 0.0 && decay < 1.0 {
        return Ok(());
    }
    Err(TrainerError::config(
        "ema_decay",
        format!("must be in (0, 1) (0.999 averages over about the last 1,000 updates), got {decay}"),
    ))
}

/// The shadow weights of named variables.
#[derive(Debug)]
pub struct WeightAverage {
    decay: f64,
    /// (name, the variable it follows, its shadow), in the variables' order.
    slots: Vec<(String, Var, Tensor)>,
}

impl WeightAverage {
    /// Shadows of `vars` (name, variable), each a copy of its current value.
    pub fn new(vars: &[(String, Var)], decay: f64) -> Result<Self> {
        validate_decay(decay)?;
        // Detached: a shadow derived from a variable would record the
        // autograd op, and every later shadow would hold on to all earlier
        // ones (a model copy per update, until the process runs out of memory).
        let slots = vars.iter().map(|(n, v)| Ok((n.clone(), v.clone(), v.as_tensor().detach().copy()?))).collect::<Result<_>>()?;
        Ok(Self { decay, slots })
    }

    /// Folds the variables' current values in as update `n` (1-based: the
    /// number of optimiser updates done, the one just applied included).
    pub fn update(&mut self, n: u64) -> Result<()> {
        let d = decay_at(self.decay, n);
        for (_, var, shadow) in &mut self.slots {
            let theta = var.as_tensor().detach();
            *shadow = ((&*shadow * d)? + (theta * (1.0 - d))?)?;
        }
        Ok(())
    }

    /// The shadows as named tensors, for a checkpoint.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.slots.iter().map(|(n, _, s)| (n.clone(), s.clone())).collect()
    }

    /// Restores shadows saved by [`WeightAverage::tensors`]. Every variable
    /// must have its shadow with its own shape: a partial state is refused,
    /// never half-applied.
    pub fn load(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let mut restored = Vec::with_capacity(self.slots.len());
        for (name, var, _) in &self.slots {
            let refuse = |problem: String| TrainerError::Run(format!("the weight average: {problem}"));
            restored.push(tensor_for_var(tensors, name, var, refuse)?);
        }
        for ((_, _, shadow), t) in self.slots.iter_mut().zip(restored) {
            *shadow = t;
        }
        Ok(())
    }

    /// Writes the shadows into the variables they follow (at the end of a
    /// run, before validation and the model directory; training is over).
    pub fn copy_into_vars(&self) -> Result<()> {
        for (_, var, shadow) in &self.slots {
            var.set(shadow)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_average_follows_the_warmed_up_decay() -> Result<()> {
        let w = Var::from_vec(vec![0.0f32, 10.0], 2, &Device::Cpu)?;
        let mut ema = WeightAverage::new(&[("w".into(), w.clone())], 0.5)?;
        let mut hand = [0.0f64, 10.0];
        for (n, value) in [(1u64, [1.0f32, 20.0]), (2, [3.0, 40.0]), (3, [-5.0, 0.0])] {
            w.set(&Tensor::new(&value, &Device::Cpu)?)?;
            ema.update(n)?;
            let d = decay_at(0.5, n);
            for (h, v) in hand.iter_mut().zip(value) {
                *h = d * *h + (1.0 - d) * f64::from(v);
            }
        }
        // Warm-up: 2/11, 3/12, then the cap 0.5 from n = 8 on.
        assert!((decay_at(0.5, 1) - 2.0 / 11.0).abs() < 1e-12 && decay_at(0.5, 8) == 0.5);
        let got = ema.tensors()["w"].to_vec1::<f32>()?;
        for (g, h) in got.iter().zip(hand) {
            assert!((f64::from(*g) - h).abs() < 1e-5, "{got:?} vs {hand:?}");
        }
        // No shadow is part of an autograd graph, or each would keep every
        // earlier one alive (the run grows by a model copy per update).
        assert!(ema.slots.iter().all(|(_, _, s)| !s.track_op()), "a shadow records autograd ops");
        // The variable is untouched until the end of the run.
        assert_eq!(w.as_tensor().to_vec1::<f32>()?, vec![-5.0, 0.0]);
        ema.copy_into_vars()?;
        assert_eq!(w.as_tensor().to_vec1::<f32>()?, got);
        Ok(())
    }

    #[test]
    fn state_round_trips_and_partial_state_is_refused() -> Result<()> {
        let w = Var::from_vec(vec![1.0f32, 2.0], 2, &Device::Cpu)?;
        let mut a = WeightAverage::new(&[("w".into(), w.clone())], 0.9)?;
        w.set(&Tensor::new(&[5.0f32, 6.0], &Device::Cpu)?)?;
        a.update(1)?;
        let mut b = WeightAverage::new(&[("w".into(), w.clone())], 0.9)?;
        b.load(&a.tensors())?;
        assert_eq!(b.tensors()["w"].to_vec1::<f32>()?, a.tensors()["w"].to_vec1::<f32>()?);
        assert!(b.load(&HashMap::new()).is_err());
        let wrong = HashMap::from([("w".to_string(), Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu)?)]);
        match b.load(&wrong) {
            Err(TrainerError::Run(msg)) => assert_eq!(msg, "the weight average: tensor w has shape [3], the variable has [2]"),
            other => panic!("expected the shape mismatch named, got {other:?}"),
        }
        for bad in [0.0, 1.0, -0.5, f64::NAN] {
            let err = WeightAverage::new(&[("w".into(), w.clone())], bad).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(err.contains("ema_decay"), "{bad}: {err}");
        }
        Ok(())
    }
}
