//! The validation report of a finished run (`validation.json`, one entry per
//! set): held-out flow loss with fixed noise, action accuracy of sampled
//! plans, the first action per expert primitive and at the expert's decision
//! onsets (`data::Episode::is_onset`: the first step of a turn, the stop),
//! the invalid-decode rate, and PSNR / SSIM of decoded imagined frames
//! against the true future frames.
//!
//! Accuracy counts a sample as right when the decoded first primitive equals
//! the expert's. An invalid vector executes Stop (the paper's rule), so it is
//! counted as Stop there, as in every earlier report; the per-primitive table
//! lists invalid decodes in a column of their own, so nothing is hidden.

use candle_core::Device;
use worldfly_model::codec::{psnr, ssim, ConvVae, FrameCodec};
use worldfly_model::config::WorldFlyConfig;
use worldfly_model::flow::{decode_actions, euler_sample, flow_matching_loss, invalid_rate, FlowNoise, TauSampling};
use worldfly_model::preprocess::rgb8_to_tensor;
use worldfly_model::text::InstructionTokenizer;
use worldfly_proto::action::{DecodedAction, Primitive, NUM_PRIMITIVES};

use crate::data::{load_frame, rng_for, SampleRef, Stream};
use crate::error::{Result, TrainerError};
use crate::pipeline::{make_batch, scalar, Policy, Prepared, RunConfig};

/// Counts of decoded first actions per expert first action: which primitives
/// a policy gets right (a policy that only ever flies forward scores the
/// forward share overall and 0 on every turn).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FirstActionTally {
    /// `counts[expert][decoded]`; the last column counts invalid decodes.
    counts: [[usize; NUM_PRIMITIVES + 1]; NUM_PRIMITIVES],
}

impl FirstActionTally {
    const INVALID: usize = NUM_PRIMITIVES;

    pub fn add(&mut self, expert: Primitive, decoded: DecodedAction) {
        let column = if decoded.valid { decoded.primitive.index() } else { Self::INVALID };
        self.counts[expert.index()][column] += 1;
    }

    /// Samples whose expert first action is `expert`.
    pub fn samples(&self, expert: Primitive) -> usize {
        self.counts[expert.index()].iter().sum()
    }

    /// Valid decodes equal to the expert's primitive.
    pub fn correct(&self, expert: Primitive) -> usize {
        self.counts[expert.index()][expert.index()]
    }

    /// `{expert name: {samples, accuracy, decoded: {name: count, invalid: count}}}`
    /// for every expert primitive present; only non-zero decoded counts.
    pub fn to_json(&self) -> serde_json::Value {
        let mut out = serde_json::Map::new();
        for expert in Primitive::ALL {
            let n = self.samples(expert);
            if n == 0 {
                continue;
            }
            let row = &self.counts[expert.index()];
            let mut decoded = serde_json::Map::new();
            for p in Primitive::ALL {
                if row[p.index()] > 0 {
                    decoded.insert(p.name().into(), row[p.index()].into());
                }
            }
            if row[Self::INVALID] > 0 {
                decoded.insert("invalid".into(), row[Self::INVALID].into());
            }
            out.insert(
                expert.name().into(),
                serde_json::json!({"samples": n, "accuracy": self.correct(expert) as f64 / n as f64, "decoded": decoded}),
            );
        }
        serde_json::Value::Object(out)
    }
}

/// Validation of `policy` on `samples` of one prepared set.
#[allow(clippy::too_many_arguments)]
pub(crate) fn validate(
    policy: &Policy,
    cfg: &WorldFlyConfig,
    tok: &InstructionTokenizer,
    vae: &ConvVae,
    p: &Prepared,
    samples: &[SampleRef],
    rc: &RunConfig,
    device: &Device,
) -> Result<serde_json::Value> {
    let (h, w) = (cfg.image_height, cfg.image_width);
    let mut loss_sum = 0.0;
    let mut batches = 0usize;
    let (mut first_ok, mut chunk_ok, mut chunk_n, mut n) = (0usize, 0usize, 0usize, 0usize);
    let (mut onset_ok, mut onset_n) = (0usize, 0usize);
    let mut tally = FirstActionTally::default();
    let (mut psnr_sum, mut ssim_sum, mut frames_n) = (0f64, 0f64, 0usize);
    let mut invalid = 0f64;
    for (bi, chunk) in samples.chunks(16).enumerate() {
        let batch = make_batch(p, chunk, cfg, tok, device)?;
        let text_out = policy.text.forward(&batch.ids, &batch.mask)?;
        let text_ctx = policy.denoiser.prepare_text(&text_out, &batch.mask)?;
        let mut rng = rng_for(rc.seed, Stream::Validation, 1 + bi as u64);
        // Uniform tau whatever the run trained with: the held-out flow loss
        // is then the same quantity (the loss averaged over all tau) for
        // every run, comparable across `--tau-beta` settings. Its action term
        // is in the head's own units (the velocity MSE, or the clean-action
        // MSE with `--action-prediction x0`): compare it only between runs of
        // the same head; the action accuracies compare across all.
        let noise = FlowNoise::sample(&batch.targets, TauSampling::Uniform, &mut rng)?;
        let loss = flow_matching_loss(&policy.denoiser, &text_ctx, &batch.targets, &noise, cfg.lambda_action, cfg.action_prediction)?;
        loss_sum += scalar(&loss.total)?;
        batches += 1;
        let hist = policy.denoiser.prepare_observation(&batch.targets.history, batch.targets.odometry.as_ref())?;
        let world_noise = batch.targets.future.as_ref().map(|f| worldfly_model::flow::seeded_normal(&mut rng, f.dims(), device)).transpose()?;
        let action_noise = worldfly_model::flow::seeded_normal(&mut rng, batch.targets.actions.dims(), device)?;
        let sample = euler_sample(&policy.denoiser, &hist, &text_ctx, world_noise, action_noise, rc.val_denoise_steps.max(1), cfg.action_prediction)?;
        let plans = decode_actions(&sample.actions, &cfg.action_normalizer)?;
        invalid += invalid_rate(&plans) * plans.len() as f64;
        for ((plan, truth), s) in plans.iter().zip(&batch.chunks).zip(chunk) {
            n += 1;
            let onset = p.ds.is_onset(*s);
            onset_n += usize::from(onset);
            if let (Some(a), Some(t)) = (plan.first(), truth.first()) {
                if a.decoded.primitive == *t {
                    first_ok += 1;
                    onset_ok += usize::from(onset);
                }
                tally.add(*t, a.decoded);
            }
            for (a, t) in plan.iter().zip(truth) {
                chunk_n += 1;
                if a.decoded.primitive == *t {
                    chunk_ok += 1;
                }
            }
        }
        if let Some(future) = &sample.future {
            let (b, k, c, lh, lw) = future.dims5()?;
            let decoded = vae.decode(&future.reshape((b * k, c, lh, lw))?)?;
            let mut bytes = Vec::with_capacity(b * k * h * w * 3);
            for row in &batch.future_frames {
                for &f in row {
                    let path = p.ds.frame_path(f).ok_or_else(|| TrainerError::dataset(&p.ds.root, format!("no frame {f}")))?;
                    bytes.extend(load_frame(path, h, w)?);
                }
            }
            let truth = rgb8_to_tensor(&bytes, b * k, h, w, device)?;
            psnr_sum += f64::from(psnr(&decoded, &truth)?) * (b * k) as f64;
            ssim_sum += f64::from(ssim(&decoded, &truth)?) * (b * k) as f64;
            frames_n += b * k;
        }
    }
    let ratio = |a: usize, b: usize| if b == 0 { serde_json::Value::Null } else { serde_json::json!(a as f64 / b as f64) };
    Ok(serde_json::json!({
        "samples": n,
        "flow_loss": if batches > 0 { serde_json::json!(loss_sum / batches as f64) } else { serde_json::Value::Null },
        "action_accuracy_first": ratio(first_ok, n),
        "action_accuracy_chunk": ratio(chunk_ok, chunk_n),
        "onset_samples": onset_n,
        "action_accuracy_onset": ratio(onset_ok, onset_n),
        "first_action_by_expert": tally.to_json(),
        "invalid_decode_rate": if n > 0 { serde_json::json!(invalid / n as f64) } else { serde_json::Value::Null },
        "imagined_psnr_db": if frames_n > 0 { serde_json::json!(psnr_sum / frames_n as f64) } else { serde_json::Value::Null },
        "imagined_ssim": if frames_n > 0 { serde_json::json!(ssim_sum / frames_n as f64) } else { serde_json::Value::Null },
        "imagined_frames": frames_n,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decoded(p: Primitive) -> DecodedAction {
        DecodedAction { primitive: p, valid: true }
    }

    #[test]
    fn tally_counts_per_expert_primitive_and_keeps_invalid_apart() {
        let mut t = FirstActionTally::default();
        t.add(Primitive::Forward9m, decoded(Primitive::Forward9m));
        t.add(Primitive::Forward9m, decoded(Primitive::Forward6m));
        t.add(Primitive::Forward9m, decoded(Primitive::Forward9m));
        t.add(Primitive::TurnLeft30, decoded(Primitive::Forward9m));
        // An invalid decode executes Stop, but is not a correct Stop here.
        t.add(Primitive::Stop, DecodedAction { primitive: Primitive::Stop, valid: false });
        assert_eq!(t.samples(Primitive::Forward9m), 3);
        assert_eq!(t.correct(Primitive::Forward9m), 2);
        assert_eq!(t.correct(Primitive::TurnLeft30), 0);
        assert_eq!(t.correct(Primitive::Stop), 0);
        let j = t.to_json();
        assert_eq!(j["forward_9m"]["samples"], 3);
        assert!((j["forward_9m"]["accuracy"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(j["forward_9m"]["decoded"]["forward_6m"], 1);
        assert_eq!(j["turn_left_30"]["decoded"]["forward_9m"], 1);
        assert_eq!(j["stop"]["decoded"]["invalid"], 1);
        assert!(j["stop"]["decoded"].get("stop").is_none());
        assert!(j.get("turn_right_30").is_none(), "absent expert primitives are left out");
    }
}
