//! Flow matching with aligned noising (paper, "Flow Matching with Aligned
//! Noising" and "Training Objective").
//!
//! * One tau per sample, shared by both branches (same signal-to-noise ratio
//!   for frames and actions). The paper does not say how tau is drawn;
//!   [`TauSampling`] (`tau_sampling` in `config.json`, `trainer --tau-beta`):
//!   uniform in [0, 1] by default (the plain rectified-flow choice), or
//!   Beta(a, 1), which puts more of the updates near tau = 1 (pure noise),
//!   as pi-0 does.
//! * `x_tau = (1 - tau) x + tau eps`; both heads predict the constant velocity
//!   `eps - x` (the paper's objective); history latents stay clean. The
//!   action head may instead predict the clean action `x` itself
//!   ([`ActionPrediction`], `action_prediction` in `config.json`, `trainer
//!   --action-prediction x0`), sampled through the same straight path.
//! * `L_W` is over the future latents only, `L_A` over the K actions;
//!   `L = L_W + lambda L_A`. Both are *mean* squared errors per element (the
//!   paper writes sums of squared norms; means keep lambda = 1 meaningful when
//!   a latent frame has hundreds of elements and an action has eight).
//! * Sampling integrates `dx/dtau = v` with Euler from tau = 1 to 0 in S
//!   equal steps, both branches together, history clean.
//!
//! **Actions.** Training targets are [`Primitive::centred_vector`] (code + 0.5:
//! the middle of the floor cell, so the paper's floor decoding tolerates +-0.5
//! per component), then a per-dimension affine map to [-1, 1] over the
//! table's range ([`ActionNormalizer`]: `cells` by default, `affine` on
//! request), so every component has the same scale as the unit-variance
//! noise. Sampled actions are mapped back before `decode_action` (floor +
//! table match, else an invalid Stop).

use candle_core::{DType, Device, Result, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use worldfly_proto::action::{decode_action, DecodedAction, Primitive, ACTION_DIM};

use crate::transformer::{DualBranchTransformer, HistoryContext, TextContext};

/// Per-dimension map between centred action vectors (what floor decoding
/// reads) and the normalised space the action branch works in (what the
/// noise is compared with). Stored in `config.json` as `action_normalizer`.
///
/// Both kinds send every table target ([`Primitive::centred_vector`]) into
/// [-1, 1] per dimension; they differ in how much error the floor decoding
/// tolerates after un-normalising:
///
/// * `affine`: `n = (v - offset) / scale` over the table's range. Simple, but
///   the tolerance is 0.5 / scale: +-0.067 in the turn components (codes 0 and
///   15 map to -1 and +1, and a floor cell is 1/15 of that span).
/// * `cells` (the default): the distinct centred values of a component
///   (e.g. 0.5, 3.5, 6.5, 9.5 for component 1) sit at evenly spaced levels
///   `t_i` in [-1, 1]; un-normalising maps each level's half-spacing
///   neighbourhood linearly onto that value's floor cell `[c_i - 0.5, c_i + 0.5)`.
///   Every component then tolerates half the level spacing (+-1 for two
///   levels, +-1/3 for four), values between two levels snap to one of them
///   instead of landing on a code no primitive uses, and the decoding is still
///   the paper's floor + table match on the un-normalised vector. Measured on
///   the overfit test: with `affine`, 3 of 16 sampled actions decoded right
///   at a normalised MSE of ~0.007; the `cells` map decodes them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum ActionNormalizer {
    /// `n = (v - offset) / scale` per component.
    Affine { offset: [f32; ACTION_DIM], scale: [f32; ACTION_DIM] },
    /// Per component, the sorted distinct centred values of the table.
    Cells { levels: Vec<Vec<f32>> },
}

impl Default for ActionNormalizer {
    fn default() -> Self {
        Self::cells_from_table()
    }
}

impl ActionNormalizer {
    /// The default normaliser ([`ActionNormalizer::cells_from_table`]).
    pub fn from_table() -> Self {
        Self::cells_from_table()
    }

    fn table_levels() -> Vec<Vec<f32>> {
        (0..ACTION_DIM)
            .map(|d| {
                let mut v: Vec<f32> = Primitive::ALL.iter().map(|p| p.centred_vector()[d]).collect();
                v.sort_by(|a, b| a.total_cmp(b));
                v.dedup();
                v
            })
            .collect()
    }

    /// Maps the range of the table's centred vectors onto [-1, 1] per dimension
    /// (e.g. component 1 spans 0.5 ..= 9.5: offset 5, scale 4.5).
    pub fn affine_from_table() -> Self {
        let levels = Self::table_levels();
        let mut offset = [0.0; ACTION_DIM];
        let mut scale = [1.0; ACTION_DIM];
        for d in 0..ACTION_DIM {
            let (lo, hi) = (levels[d][0], levels[d][levels[d].len() - 1]);
            offset[d] = 0.5 * (lo + hi);
            scale[d] = (0.5 * (hi - lo)).max(0.5);
        }
        ActionNormalizer::Affine { offset, scale }
    }

    /// Evenly spaced levels per component (see the type docs).
    pub fn cells_from_table() -> Self {
        ActionNormalizer::Cells { levels: Self::table_levels() }
    }

    /// Checks the parameters (positive scales; sorted, distinct levels at
    /// least one apart so the floor cells do not overlap).
    pub fn validate(&self) -> std::result::Result<(), String> {
        match self {
            ActionNormalizer::Affine { scale, .. } => {
                for (d, s) in scale.iter().enumerate() {
                    if !(s.is_finite() && *s > 0.0) {
                        return Err(format!("scale[{d}] = {s} must be positive"));
                    }
                }
            }
            ActionNormalizer::Cells { levels } => {
                if levels.len() != ACTION_DIM {
                    return Err(format!("{} level lists, expected {ACTION_DIM}", levels.len()));
                }
                for (d, l) in levels.iter().enumerate() {
                    if l.is_empty() || l.iter().any(|x| !x.is_finite()) {
                        return Err(format!("levels[{d}] must be non-empty and finite"));
                    }
                    if l.windows(2).any(|w| w[1] - w[0] < 1.0) {
                        return Err(format!("levels[{d}] must be increasing with gaps of at least 1"));
                    }
                }
            }
        }
        Ok(())
    }

    /// Level positions and spacing of component `d` (cells kind).
    fn grid(levels: &[f32]) -> (f32, f32) {
        // First level at -1, spacing so the last is at +1; a single level sits at 0.
        if levels.len() < 2 {
            (0.0, 2.0)
        } else {
            (-1.0, 2.0 / (levels.len() - 1) as f32)
        }
    }

    /// Action-space vector -> normalised.
    pub fn normalise(&self, v: &[f32; ACTION_DIM]) -> [f32; ACTION_DIM] {
        match self {
            ActionNormalizer::Affine { offset, scale } => std::array::from_fn(|d| (v[d] - offset[d]) / scale[d]),
            ActionNormalizer::Cells { levels } => std::array::from_fn(|d| {
                let l = &levels[d];
                let (t0, g) = Self::grid(l);
                // The level whose value is nearest.
                let i = (0..l.len())
                    .min_by(|&a, &b| (v[d] - l[a]).abs().total_cmp(&(v[d] - l[b]).abs()))
                    .unwrap_or(0);
                t0 + i as f32 * g + (v[d] - l[i]) * g
            }),
        }
    }

    /// Normalised -> action-space vector.
    pub fn denormalise(&self, n: &[f32; ACTION_DIM]) -> [f32; ACTION_DIM] {
        match self {
            ActionNormalizer::Affine { offset, scale } => std::array::from_fn(|d| n[d] * scale[d] + offset[d]),
            ActionNormalizer::Cells { levels } => std::array::from_fn(|d| {
                let l = &levels[d];
                let (t0, g) = Self::grid(l);
                if !n[d].is_finite() {
                    return n[d];
                }
                // Nearest level, then linear inside its neighbourhood: a
                // half-spacing g/2 maps to the half cell 0.5.
                let i = ((n[d] - t0) / g).round().clamp(0.0, (l.len() - 1) as f32) as usize;
                l[i] + (n[d] - (t0 + i as f32 * g)) / g
            }),
        }
    }

    /// The normalised training target of a primitive.
    pub fn target(&self, p: Primitive) -> [f32; ACTION_DIM] {
        self.normalise(&p.centred_vector())
    }

    /// `[B, K]` primitives -> `[B, K, 8]` normalised targets on `device`.
    pub fn targets_tensor(&self, chunks: &[Vec<Primitive>], device: &Device) -> Result<Tensor> {
        let b = chunks.len();
        let k = chunks.first().map(|c| c.len()).unwrap_or(0);
        let mut data = Vec::with_capacity(b * k * ACTION_DIM);
        for chunk in chunks {
            if chunk.len() != k {
                return Err(candle_core::Error::Msg("action chunks of different lengths".into()));
            }
            for p in chunk {
                data.extend_from_slice(&self.target(*p));
            }
        }
        Tensor::from_vec(data, (b, k, ACTION_DIM), device)
    }
}

/// How the flow time tau of a training sample is drawn (tau = 0: data, 1:
/// noise). Stored in `config.json` as `tau_sampling`; absent in configs
/// written before 18 Dec, which means `uniform`.
///
/// Why it matters here: with the `cells` targets, primitives sit about 2
/// apart per component, so `x_tau` already shows which primitive it is
/// heading for once `tau` is below about 0.7. Only the noisier updates make
/// the action branch decide the primitive from the instruction and the
/// frames; uniform tau spends most updates on refining a decision `x_tau`
/// already carries. `Beta(a, 1)` (density proportional to `tau^(a-1)`) moves
/// updates to the noisy end: `a = 3` puts half of them above tau = 0.79.
/// On the policy probe (`trainer/scripts/policy_probe.py flow`, 103k
/// samples) it doubles the accuracy on turns (trainer/README.md).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum TauSampling {
    /// tau ~ U[0, 1].
    #[default]
    Uniform,
    /// tau ~ Beta(a, 1), drawn as `u^(1/a)` with u ~ U[0, 1]; a = 1 is uniform.
    Beta { a: f64 },
}

impl TauSampling {
    /// Checks the parameter (a finite and positive).
    pub fn validate(&self) -> std::result::Result<(), String> {
        match self {
            TauSampling::Uniform => Ok(()),
            TauSampling::Beta { a } if a.is_finite() && *a > 0.0 => Ok(()),
            TauSampling::Beta { a } => Err(format!("Beta(a, 1) needs a finite a > 0, got {a}")),
        }
    }

    /// One draw in [0, 1]. Both kinds consume one `f32` from `rng`, the
    /// draw uniform runs have always made (their runs reproduce bit for bit).
    pub fn draw(&self, rng: &mut ChaCha8Rng) -> f32 {
        let u = rng.random::<f32>();
        match self {
            TauSampling::Uniform => u,
            TauSampling::Beta { a } => (u as f64).powf(1.0 / a) as f32,
        }
    }
}

/// What the action branch's head outputs. Stored in `config.json` as
/// `action_prediction`; absent in configs written before 18 Dec, which
/// means `velocity`. The world branch always predicts the velocity.
///
/// * `velocity` (the paper's): the head predicts `eps - x`; `L_A` is the
///   MSE of that velocity.
/// * `x0`: the head predicts the clean normalised action `x`; `L_A` is the
///   MSE of `x`, and the sampler integrates the velocity of the straight
///   path through the prediction, `v = (x_tau - x_hat) / tau`.
///
/// The two are the same model up to the loss weighting: the velocity error
/// is the x0 error divided by tau (`eps - x = (x_tau - x) / tau`), so the
/// velocity loss weighs an update by `1 / tau^2` and spends most of its
/// gradient on the nearly clean samples, where `x_tau` already shows the
/// primitive. At pure noise the velocity head must also copy `eps` from its
/// input to its output, which the x0 head does not. On the policy probe
/// (`trainer/scripts/policy_probe.py flow --predict x0`, 103k samples,
/// Beta(3, 1) tau) x0 prediction gets 56 / 48 % of the first actions / turns
/// right on TEST-EASY, velocity 44 / 34 % (and 58 / 48 % only at 1M samples).
/// The small transformer does not show that gain (action-only at 32k and
/// 96k samples: no more turns right, a larger NE; trainer/README.md), so
/// `velocity` stays the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionPrediction {
    /// The head predicts `eps - x`.
    #[default]
    Velocity,
    /// The head predicts `x`.
    X0,
}

impl ActionPrediction {
    /// What the head is trained to output for clean actions `x` noised with `eps`.
    pub fn head_target(self, x: &Tensor, eps: &Tensor) -> Result<Tensor> {
        match self {
            ActionPrediction::Velocity => eps - x,
            ActionPrediction::X0 => Ok(x.clone()),
        }
    }

    /// The velocity `d x_tau / d tau` the sampler integrates, from the head's
    /// output at `x_tau` (`tau > 0`; the Euler sampler never evaluates 0).
    pub fn velocity(self, head: Tensor, x_tau: &Tensor, tau: f64) -> Result<Tensor> {
        match self {
            ActionPrediction::Velocity => Ok(head),
            ActionPrediction::X0 => (x_tau - head)? / tau,
        }
    }
}

impl std::fmt::Display for ActionPrediction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ActionPrediction::Velocity => "velocity",
            ActionPrediction::X0 => "x0",
        })
    }
}

impl std::str::FromStr for ActionPrediction {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "velocity" => Ok(ActionPrediction::Velocity),
            "x0" => Ok(ActionPrediction::X0),
            other => Err(format!("unknown action prediction {other:?} (expected velocity or x0)")),
        }
    }
}

/// The clean data of a training batch (all on one device).
#[derive(Debug, Clone)]
pub struct FlowTargets {
    /// `[B, L_h, C, h, w]` clean history latents (normalised by the codec).
    pub history: Tensor,
    /// `[B, K, C, h, w]` clean future latents (`None` for `action-only`).
    pub future: Option<Tensor>,
    /// `[B, K, 8]` normalised actions ([`ActionNormalizer::targets_tensor`]).
    pub actions: Tensor,
    /// `[B, ODOMETRY_FEATURES]` odometry at each sample's step
    /// (`worldfly_proto::Odometry::features`); required by a model with
    /// `odometry_conditioning`, ignored otherwise.
    pub odometry: Option<Tensor>,
}

/// The random draws of one training step.
#[derive(Debug, Clone)]
pub struct FlowNoise {
    /// `[B]` in [0, 1].
    pub tau: Tensor,
    /// `[B, K, C, h, w]` (None when there is no future).
    pub world: Option<Tensor>,
    /// `[B, K, 8]`.
    pub action: Tensor,
}

/// Standard normal noise drawn on the CPU from a seeded ChaCha8 stream, so the
/// same seed gives the same tensor on every machine and device.
pub fn seeded_normal(rng: &mut ChaCha8Rng, shape: &[usize], device: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
    Tensor::from_vec(data, shape, &Device::Cpu)?.to_device(device)
}

impl FlowNoise {
    /// Draws one tau per sample (`tau_sampling`) and Gaussian noise for both
    /// targets.
    pub fn sample(targets: &FlowTargets, tau_sampling: TauSampling, rng: &mut ChaCha8Rng) -> Result<Self> {
        let device = targets.actions.device();
        let b = targets.actions.dim(0)?;
        let taus: Vec<f32> = (0..b).map(|_| tau_sampling.draw(rng)).collect();
        let tau = Tensor::from_vec(taus, b, &Device::Cpu)?.to_device(device)?;
        let world = match &targets.future {
            Some(f) => Some(seeded_normal(rng, f.dims(), device)?),
            None => None,
        };
        let action = seeded_normal(rng, targets.actions.dims(), device)?;
        Ok(Self { tau, world, action })
    }
}

/// The loss terms of one step (scalars).
#[derive(Debug, Clone)]
pub struct FlowLoss {
    /// `L_W + lambda L_A`: call `backward()` on this.
    pub total: Tensor,
    /// `L_W` (None for `action-only`).
    pub world: Option<Tensor>,
    /// `L_A`.
    pub action: Tensor,
}

/// `x_tau = (1 - tau) x + tau eps` with `tau` `[B]` broadcast over the rest.
pub fn interpolate(x: &Tensor, eps: &Tensor, tau: &Tensor) -> Result<Tensor> {
    let mut shape = vec![tau.dim(0)?];
    shape.extend(std::iter::repeat_n(1, x.rank() - 1));
    let t = tau.reshape(shape)?;
    x.broadcast_mul(&(1.0 - &t)?)?.broadcast_add(&eps.broadcast_mul(&t)?)
}

/// The flow-matching loss for one batch. `text` must come from
/// [`DualBranchTransformer::prepare_text`] on the (differentiable) text
/// encoder output so its gradient reaches the encoder. `prediction` says
/// what the action head outputs (the config's `action_prediction`).
pub fn flow_matching_loss(
    model: &DualBranchTransformer,
    text: &TextContext,
    targets: &FlowTargets,
    noise: &FlowNoise,
    lambda_action: f64,
    prediction: ActionPrediction,
) -> Result<FlowLoss> {
    let history = model.prepare_observation(&targets.history, targets.odometry.as_ref())?;
    let noisy_future = match (&targets.future, &noise.world) {
        (Some(x), Some(eps)) => Some(interpolate(x, eps, &noise.tau)?),
        _ => None,
    };
    let noisy_actions = interpolate(&targets.actions, &noise.action, &noise.tau)?;
    let v = model.forward(&history, text, noisy_future.as_ref(), &noisy_actions, &noise.tau)?;
    let action = (v.action - prediction.head_target(&targets.actions, &noise.action)?)?.sqr()?.mean_all()?;
    let world = match (v.world, &targets.future, &noise.world) {
        (Some(vw), Some(x), Some(eps)) => Some((vw - (eps - x)?)?.sqr()?.mean_all()?),
        _ => None,
    };
    let total = match &world {
        Some(w) => (w + (&action * lambda_action)?)?,
        None => (&action * lambda_action)?,
    };
    Ok(FlowLoss { total, world, action })
}

/// Result of [`euler_sample`].
#[derive(Debug, Clone)]
pub struct Sample {
    /// `[B, K, C, h, w]` denoised future latents (None for `action-only`).
    pub future: Option<Tensor>,
    /// `[B, K, 8]` denoised normalised actions.
    pub actions: Tensor,
}

/// Euler integration from tau = 1 (the given noise) to tau = 0 in `steps`
/// equal steps: `x <- x - (1/S) v(x, tau)`, both branches together; the
/// action velocity comes from the head through `prediction`.
pub fn euler_sample(
    model: &DualBranchTransformer,
    history: &HistoryContext,
    text: &TextContext,
    world_noise: Option<Tensor>,
    action_noise: Tensor,
    steps: usize,
    prediction: ActionPrediction,
) -> Result<Sample> {
    if steps == 0 {
        return Err(candle_core::Error::Msg("denoising steps must be at least 1".into()));
    }
    let b = action_noise.dim(0)?;
    let device = action_noise.device().clone();
    let dt = 1.0 / steps as f64;
    let mut future = world_noise;
    let mut actions = action_noise;
    for i in 0..steps {
        let tau_value = 1.0 - i as f64 * dt;
        let tau = Tensor::full(tau_value as f32, b, &device)?;
        let v = model.forward(history, text, future.as_ref(), &actions, &tau)?;
        let va = prediction.velocity(v.action, &actions, tau_value)?;
        actions = (actions - (va * dt)?)?;
        future = match (future, v.world) {
            (Some(f), Some(vw)) => Some((f - (vw * dt)?)?),
            (f, _) => f,
        };
    }
    Ok(Sample { future, actions })
}

/// One decoded action of a plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedAction {
    /// The un-normalised continuous vector (what floor decoding reads).
    pub vector: [f32; ACTION_DIM],
    /// Floor + table match; an unmatched vector is an invalid Stop.
    pub decoded: DecodedAction,
}

/// Un-normalises `[B, K, 8]` sampled actions and decodes every vector.
pub fn decode_actions(actions: &Tensor, norm: &ActionNormalizer) -> Result<Vec<Vec<PlannedAction>>> {
    let rows = actions.to_dtype(DType::F32)?.to_device(&Device::Cpu)?.to_vec3::<f32>()?;
    Ok(rows
        .into_iter()
        .map(|chunk| {
            chunk
                .into_iter()
                .map(|n| {
                    let mut a = [0f32; ACTION_DIM];
                    for (slot, x) in a.iter_mut().zip(n.iter()) {
                        *slot = *x;
                    }
                    let vector = norm.denormalise(&a);
                    PlannedAction { vector, decoded: decode_action(&vector) }
                })
                .collect()
        })
        .collect())
}

/// Fraction of decoded actions that matched no table row (counted as invalid Stops).
pub fn invalid_rate(plans: &[Vec<PlannedAction>]) -> f64 {
    let total: usize = plans.iter().map(|p| p.len()).sum();
    if total == 0 {
        return 0.0;
    }
    let invalid = plans.iter().flatten().filter(|a| !a.decoded.valid).count();
    invalid as f64 / total as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisers_round_trip_every_target_and_decode_it() {
        for norm in [ActionNormalizer::affine_from_table(), ActionNormalizer::cells_from_table()] {
            norm.validate().unwrap();
            for p in Primitive::ALL {
                let n = norm.target(p);
                assert!(n.iter().all(|x| (-1.0..=1.0).contains(x)), "{norm:?} {p}: {n:?}");
                let back = norm.denormalise(&n);
                for (a, b) in back.iter().zip(p.centred_vector()) {
                    assert!((a - b).abs() < 1e-5);
                }
                assert_eq!(decode_action(&back), DecodedAction { primitive: p, valid: true });
            }
        }
    }

    #[test]
    fn cells_tolerate_half_the_level_spacing() {
        let norm = ActionNormalizer::cells_from_table();
        for p in Primitive::ALL {
            let n = norm.target(p);
            // Component 2 (turn left) has two levels: +-0.99 still decodes right.
            for delta in [-0.99f32, 0.99] {
                let mut m = n;
                m[2] = (m[2] + delta).clamp(-1.0, 1.0);
                m[1] += delta / 3.1; // four levels: spacing 2/3
                assert_eq!(decode_action(&norm.denormalise(&m)).primitive, p, "{p} {delta}");
            }
        }
        // The affine map fails the same perturbation in a turn component.
        let affine = ActionNormalizer::affine_from_table();
        let mut m = affine.target(Primitive::Forward3m);
        m[2] += 0.1;
        assert!(!decode_action(&affine.denormalise(&m)).valid);
    }

    #[test]
    fn tau_beta_leans_to_the_noise_and_uniform_keeps_its_stream() {
        use rand::SeedableRng;
        let draws = |t: TauSampling| -> Vec<f32> {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            (0..20_000).map(|_| t.draw(&mut rng)).collect()
        };
        // Uniform is exactly the stream of plain f32 draws (earlier runs reproduce).
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let plain: Vec<f32> = (0..20_000).map(|_| rng.random::<f32>()).collect();
        assert_eq!(draws(TauSampling::Uniform), plain);
        // Beta(3, 1): mean a / (a + 1) = 0.75, median 0.5^(1/3) = 0.794, all in [0, 1].
        let b = draws(TauSampling::Beta { a: 3.0 });
        assert!(b.iter().all(|t| (0.0..=1.0).contains(t)));
        let mean = b.iter().map(|&t| t as f64).sum::<f64>() / b.len() as f64;
        assert!((mean - 0.75).abs() < 0.01, "{mean}");
        let above = b.iter().filter(|&&t| t > 0.794).count() as f64 / b.len() as f64;
        assert!((above - 0.5).abs() < 0.02, "{above}");
        // Beta(1, 1) is the uniform draw.
        assert_eq!(draws(TauSampling::Beta { a: 1.0 }), plain);
        assert!(TauSampling::Beta { a: 0.0 }.validate().is_err());
        assert!(TauSampling::Beta { a: f64::NAN }.validate().is_err());
        let j = serde_json::to_value(TauSampling::Beta { a: 3.0 }).unwrap();
        assert_eq!((j["kind"].as_str(), j["a"].as_f64()), (Some("beta"), Some(3.0)));
    }

    #[test]
    fn x0_prediction_trains_on_the_clean_action_and_samples_its_straight_path() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[1.0f32, -1.0, 0.5]], &dev).unwrap();
        let eps = Tensor::new(&[[0.3f32, 0.2, -2.0]], &dev).unwrap();
        let vals = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(vals(&ActionPrediction::Velocity.head_target(&x, &eps).unwrap()), vals(&(&eps - &x).unwrap()));
        assert_eq!(vals(&ActionPrediction::X0.head_target(&x, &eps).unwrap()), vals(&x));
        // A perfect x0 head gives the path's true velocity eps - x at every tau.
        for tau in [1.0f64, 0.7, 0.1] {
            let x_tau = interpolate(&x, &eps, &Tensor::new(&[tau as f32], &dev).unwrap()).unwrap();
            let v = ActionPrediction::X0.velocity(x.clone(), &x_tau, tau).unwrap();
            for (a, b) in vals(&v).iter().zip(vals(&(&eps - &x).unwrap())) {
                assert!((a - b).abs() < 1e-5, "tau {tau}: {a} vs {b}");
            }
            let head = Tensor::new(&[[9.0f32, 9.0, 9.0]], &dev).unwrap();
            assert_eq!(vals(&ActionPrediction::Velocity.velocity(head.clone(), &x_tau, tau).unwrap()), vals(&head));
        }
        assert_eq!(serde_json::to_value(ActionPrediction::X0).unwrap(), "x0");
        assert_eq!(serde_json::to_value(ActionPrediction::default()).unwrap(), "velocity");
        assert_eq!("x0".parse::<ActionPrediction>().unwrap(), ActionPrediction::X0);
        assert!("eps".parse::<ActionPrediction>().unwrap_err().contains("velocity or x0"));
    }

    #[test]
    fn normaliser_serialises_with_its_kind() {
        let j = serde_json::to_value(ActionNormalizer::default()).unwrap();
        assert_eq!(j["kind"], "cells");
        let j = serde_json::to_value(ActionNormalizer::affine_from_table()).unwrap();
        assert_eq!(j["kind"], "affine");
        let back: ActionNormalizer = serde_json::from_value(j).unwrap();
        assert_eq!(back, ActionNormalizer::affine_from_table());
    }
}
