//! The optimiser, gradient clipping and the learning-rate schedule.
//!
//! candle-nn's `AdamW` keeps its moments private (no export, so no resumable
//! checkpoint) and offers no clipping, so the trainer has its own:
//!
//! * [`AdamW`]: Loshchilov & Hutter's decoupled weight decay with bias
//!   correction, the PyTorch `torch.optim.AdamW` update:
//!   `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
//!   `m^ = m / (1 - b1^t)`, `v^ = v / (1 - b2^t)`,
//!   `theta = theta (1 - lr wd) - lr m^ / (sqrt(v^) + eps)`.
//!   Moments and the step count are exported and restored exactly
//!   ([`AdamW::state_tensors`], [`AdamW::load_state`]).
//! * [`clip_grad_norm`]: one global L2 norm over every gradient, as
//!   `torch.nn.utils.clip_grad_norm_`.
//! * [`LrSchedule`]: linear warm-up then cosine decay to a floor.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainerError};

/// AdamW hyper-parameters (the learning rate comes per step from the schedule).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay, applied only to tensors of rank >= 2 (weight
    /// matrices, embedding tables): decaying biases and norm gains towards 0
    /// only hurts, the usual transformer practice.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// PyTorch's defaults except the decay, 0.01 as in most DiT recipes.
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// One optimised variable with its moments.
#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    decay: bool,
}

/// AdamW over named candle [`Var`]s with exportable state.
#[derive(Debug)]
pub struct AdamW {
    cfg: AdamWConfig,
    slots: Vec<Slot>,
    /// Number of updates applied so far (the `t` of bias correction).
    step: u64,
}

impl AdamW {
    /// Optimises `vars` (name, variable); moments start at zero. Names must be
    /// unique: they key the exported state.
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        if !(0.0..1.0).contains(&cfg.beta1) || !(0.0..1.0).contains(&cfg.beta2) {
            return Err(TrainerError::config("adamw.beta", "betas must be in [0, 1)"));
        }
        if cfg.eps <= 0.0 || cfg.weight_decay < 0.0 {
            return Err(TrainerError::config("adamw", "eps must be > 0 and weight_decay >= 0"));
        }
        let mut seen = std::collections::HashSet::new();
        let mut slots = Vec::with_capacity(vars.len());
        for (name, var) in vars {
            if !seen.insert(name.clone()) {
                return Err(TrainerError::config("adamw.vars", format!("duplicate variable name {name}")));
            }
            let m = var.zeros_like()?;
            let v = var.zeros_like()?;
            let decay = var.rank() >= 2;
            slots.push(Slot { name, var, m, v, decay });
        }
        Ok(Self { cfg, slots, step: 0 })
    }

    /// Updates applied so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// Number of optimised variables.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// True when no variable is optimised.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// The optimised variables, in order.
    pub fn vars(&self) -> Vec<Var> {
        self.slots.iter().map(|s| s.var.clone()).collect()
    }

    /// Applies one update with learning rate `lr`. A variable without a
    /// gradient in `grads` is left untouched (moments included), as PyTorch
    /// does for parameters whose `.grad` is `None`.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(t);
        let bc2 = 1.0 - b2.powi(t);
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else { continue };
            let g = g.to_dtype(slot.m.dtype())?;
            let m = ((&slot.m * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&slot.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let m_hat = (&m / bc1)?;
            let v_hat = (&v / bc2)?;
            let update = (m_hat / (v_hat.sqrt()? + self.cfg.eps)?)?;
            let theta = slot.var.as_tensor();
            let decayed = if slot.decay && self.cfg.weight_decay > 0.0 {
                (theta * (1.0 - lr * self.cfg.weight_decay))?
            } else {
                theta.clone()
            };
            slot.var.set(&(decayed - (update * lr)?)?)?;
            slot.m = m;
            slot.v = v;
        }
        Ok(())
    }

    /// The moments as named tensors (`m.<name>`, `v.<name>`), for a checkpoint.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.insert(format!("m.{}", s.name), s.m.clone());
            out.insert(format!("v.{}", s.name), s.v.clone());
        }
        out
    }

    /// Restores moments exported by [`AdamW::state_tensors`] and the step
    /// count. Every variable must have both moments with its own shape: a
    /// partial state is refused, never half-applied.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        let mut restored = Vec::with_capacity(self.slots.len());
        for s in &self.slots {
            let refuse = |problem: String| TrainerError::Run(format!("optimizer state: {problem}"));
            let get = |k: String| tensor_for_var(tensors, &k, &s.var, refuse);
            restored.push((get(format!("m.{}", s.name))?, get(format!("v.{}", s.name))?));
        }
        for (s, (m, v)) in self.slots.iter_mut().zip(restored) {
            s.m = m;
            s.v = v;
        }
        self.step = step;
        Ok(())
    }
}

/// The tensor `key` of a saved state, checked to have `var`'s shape and
/// converted to its dtype and device. A missing tensor or another shape is
/// refused as `refuse(problem)`, so each caller names what it read in its
/// own error (the optimizer state and the weight average a
/// [`TrainerError::Run`], a weights file a corrupt checkpoint naming it);
/// `problem` reads "no tensor K" or "tensor K has shape [..], the variable
/// has [..]". The one check every restore of saved tensors goes through.
pub(crate) fn tensor_for_var(
    tensors: &HashMap<String, Tensor>,
    key: &str,
    var: &Var,
    refuse: impl Fn(String) -> TrainerError,
) -> Result<Tensor> {
    let t = tensors.get(key).ok_or_else(|| refuse(format!("no tensor {key}")))?;
    if t.dims() != var.dims() {
        return Err(refuse(format!("tensor {key} has shape {:?}, the variable has {:?}", t.dims(), var.dims())));
    }
    Ok(t.to_dtype(var.dtype())?.to_device(var.device())?)
}

/// Scales every gradient of `vars` in place so that their global L2 norm is
/// at most `max_norm` (no-op when it already is, or when `max_norm <= 0`).
/// Returns the norm *before* clipping, which the log reports; a non-finite
/// norm is returned unchanged and nothing is scaled, so the caller can stop.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut sum_sq = 0f64;
    for var in vars {
        if let Some(g) = grads.get(var.as_tensor()) {
            let s = g.to_dtype(DType::F32)?.sqr()?.sum_all()?.to_scalar::<f32>()?;
            sum_sq += f64::from(s);
        }
    }
    let norm = sum_sq.sqrt();
    if !norm.is_finite() || max_norm <= 0.0 || norm <= max_norm {
        return Ok(norm);
    }
    // Same epsilon as PyTorch: keeps the factor finite for a norm near 0.
    let factor = max_norm / (norm + 1e-6);
    for var in vars {
        if let Some(g) = grads.get(var.as_tensor()) {
            let scaled = (g * factor)?;
            grads.insert(var.as_tensor(), scaled);
        }
    }
    Ok(norm)
}

/// Linear warm-up then cosine decay, a pure function of the step, so a
/// resumed run follows exactly the schedule of an uninterrupted one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LrSchedule {
    /// Peak learning rate, reached at the end of warm-up.
    pub peak_lr: f64,
    /// Steps of linear warm-up.
    pub warmup_steps: u64,
    /// Total optimisation steps of the run.
    pub total_steps: u64,
    /// Floor of the cosine as a fraction of `peak_lr`.
    pub min_lr_ratio: f64,
}

impl LrSchedule {
    /// Learning rate of update `step` (0-based): `peak (step + 1) / warmup`
    /// during warm-up, then `min + (peak - min) (1 + cos(pi p)) / 2` with
    /// `p` going from 0 to 1 over the remaining steps.
    pub fn lr(&self, step: u64) -> f64 {
        if self.warmup_steps > 0 && step < self.warmup_steps {
            return self.peak_lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let min_lr = self.peak_lr * self.min_lr_ratio;
        let decay_steps = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let done = step.saturating_sub(self.warmup_steps).min(decay_steps);
        let p = done as f64 / decay_steps as f64;
        min_lr + (self.peak_lr - min_lr) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        if !(self.peak_lr.is_finite() && self.peak_lr > 0.0) {
            return Err(TrainerError::config("lr", format!("must be positive, got {}", self.peak_lr)));
        }
        if self.total_steps == 0 {
            return Err(TrainerError::config("steps", "must be at least 1"));
        }
        if !(0.0..=1.0).contains(&self.min_lr_ratio) {
            return Err(TrainerError::config("min_lr_ratio", "must be in [0, 1]"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn approx(a: f32, b: f64, tol: f64) -> bool {
        (f64::from(a) - b).abs() <= tol
    }

    #[test]
    fn adamw_matches_a_hand_computed_step() -> Result<()> {
        let dev = Device::Cpu;
        // A matrix (decayed) and a bias (not decayed).
        let w = Var::from_vec(vec![1.0f32, -2.0], (1, 2), &dev)?;
        let b = Var::from_vec(vec![0.5f32], 1, &dev)?;
        let cfg = AdamWConfig { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.1 };
        let mut opt = AdamW::new(vec![("w".into(), w.clone()), ("b".into(), b.clone())], cfg)?;
        // loss = sum(w * [3, 4]) + 2 b  => grad w = [3, 4], grad b = 2.
        let c = Tensor::new(&[[3.0f32, 4.0]], &dev)?;
        let loss = ((w.as_tensor() * &c)?.sum_all()? + (b.as_tensor() * 2.0)?.sum_all()?)?;
        let grads = loss.backward()?;
        let lr = 0.1;
        opt.step(&grads, lr)?;
        // Step 1: m^ = g, v^ = g^2, update = g / (|g| + eps) ~= sign(g).
        let hand = |theta: f64, g: f64, decay: f64| theta * (1.0 - lr * decay) - lr * g / (g.abs() + 1e-8);
        let wv = w.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        assert!(approx(wv[0], hand(1.0, 3.0, 0.1), 1e-6), "w0 = {}", wv[0]);
        assert!(approx(wv[1], hand(-2.0, 4.0, 0.1), 1e-6), "w1 = {}", wv[1]);
        let bv = b.as_tensor().to_vec1::<f32>()?;
        assert!(approx(bv[0], hand(0.5, 2.0, 0.0), 1e-6), "b = {}", bv[0]);

        // Step 2 with the same gradient, computed by hand in f64.
        let loss = ((w.as_tensor() * &c)?.sum_all()? + (b.as_tensor() * 2.0)?.sum_all()?)?;
        let grads = loss.backward()?;
        opt.step(&grads, lr)?;
        let step2 = |theta1: f64, g: f64, decay: f64| {
            let m = 0.9 * (0.1 * g) + 0.1 * g;
            let v = 0.999 * (0.001 * g * g) + 0.001 * g * g;
            let m_hat = m / (1.0 - 0.9f64.powi(2));
            let v_hat = v / (1.0 - 0.999f64.powi(2));
            theta1 * (1.0 - lr * decay) - lr * m_hat / (v_hat.sqrt() + 1e-8)
        };
        let wv = w.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        assert!(approx(wv[0], step2(hand(1.0, 3.0, 0.1), 3.0, 0.1), 1e-5), "w0 = {}", wv[0]);
        assert_eq!(opt.step_count(), 2);
        Ok(())
    }

    #[test]
    fn state_round_trips_and_partial_state_is_refused() -> Result<()> {
        let dev = Device::Cpu;
        let w = Var::from_vec(vec![1.0f32, 2.0, 3.0], 3, &dev)?;
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default())?;
        let grads = (w.as_tensor().sqr()?.sum_all()?).backward()?;
        opt.step(&grads, 0.01)?;
        let state = opt.state_tensors();
        let w2 = Var::from_vec(vec![1.0f32, 2.0, 3.0], 3, &dev)?;
        let mut opt2 = AdamW::new(vec![("w".into(), w2)], AdamWConfig::default())?;
        opt2.load_state(&state, opt.step_count())?;
        assert_eq!(opt2.step_count(), 1);
        let a = opt2.state_tensors()["m.w"].to_vec1::<f32>()?;
        let b = state["m.w"].to_vec1::<f32>()?;
        assert_eq!(a, b);
        let mut partial = state.clone();
        partial.remove("v.w");
        match opt2.load_state(&partial, 1) {
            Err(TrainerError::Run(msg)) => assert_eq!(msg, "optimizer state: no tensor v.w"),
            other => panic!("expected the missing moment named, got {other:?}"),
        }
        Ok(())
    }

    #[test]
    fn clipping_scales_to_the_max_norm() -> Result<()> {
        let dev = Device::Cpu;
        let a = Var::from_vec(vec![0.0f32, 0.0], 2, &dev)?;
        let b = Var::from_vec(vec![0.0f32], 1, &dev)?;
        // grads: a -> [3, 0], b -> [4]: global norm 5.
        let ca = Tensor::new(&[3.0f32, 0.0], &dev)?;
        let loss = ((a.as_tensor() * &ca)?.sum_all()? + (b.as_tensor() * 4.0)?.sum_all()?)?;
        let mut grads = loss.backward()?;
        let vars = vec![a.clone(), b.clone()];
        let norm = clip_grad_norm(&mut grads, &vars, 1.0)?;
        assert!((norm - 5.0).abs() < 1e-6);
        let ga = grads.get(a.as_tensor()).map(|g| g.to_vec1::<f32>()).transpose()?.unwrap_or_default();
        let gb = grads.get(b.as_tensor()).map(|g| g.to_vec1::<f32>()).transpose()?.unwrap_or_default();
        let new_norm = (ga.iter().chain(gb.iter()).map(|x| x * x).sum::<f32>()).sqrt();
        assert!((new_norm - 1.0).abs() < 1e-5, "clipped norm {new_norm}");
        assert!((ga[0] - 0.6).abs() < 1e-5 && (gb[0] - 0.8).abs() < 1e-5, "direction kept: {ga:?} {gb:?}");
        // Below the max: untouched.
        let norm2 = clip_grad_norm(&mut grads, &vars, 10.0)?;
        assert!((norm2 - 1.0).abs() < 1e-5);
        let ga2 = grads.get(a.as_tensor()).map(|g| g.to_vec1::<f32>()).transpose()?.unwrap_or_default();
        assert_eq!(ga, ga2);
        Ok(())
    }

    #[test]
    fn schedule_warms_up_then_decays_to_the_floor() {
        let s = LrSchedule { peak_lr: 1.0, warmup_steps: 4, total_steps: 14, min_lr_ratio: 0.1 };
        assert!((s.lr(0) - 0.25).abs() < 1e-12);
        assert!((s.lr(3) - 1.0).abs() < 1e-12);
        assert!((s.lr(4) - 1.0).abs() < 1e-12);
        assert!((s.lr(9) - 0.55).abs() < 1e-12);
        assert!((s.lr(14) - 0.1).abs() < 1e-12);
        assert!((s.lr(100) - 0.1).abs() < 1e-12);
        for k in 4..14 {
            assert!(s.lr(k + 1) <= s.lr(k));
        }
    }
}
