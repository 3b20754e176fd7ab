//! The four stages of a training run and the final model directory.
//!
//! ```text
//! <work>/tokenizer.json            (a) tokenizer trained on the instructions
//! <work>/vae/                      (b) vae.safetensors (tensors `vae.*`), report.json
//! <work>/latents/<set>/            (c) latent cache per dataset (train, val-easy, val-hard)
//! <work>/checkpoints/step-N/       (d) checkpoints (manifest + SHA-256)
//! <work>/training_log.jsonl        (d) one JSON line per logged step
//! <out>/                           the model directory, written once complete
//! ```
//!
//! An `--out` that already holds a complete model is left as is when its
//! `trainer.json` records this run's settings, and refused otherwise
//! (see [`crate::existing`]).
//!
//! Every stage is skipped when its output exists (and is current: the latent
//! cache checks the VAE hash), so rerunning the same command after a crash
//! redoes only the unfinished work; `--resume` continues stage (d) from its
//! newest checkpoint.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use worldfly_model::checkpoint as mckpt;
use worldfly_model::codec::{psnr, ssim, ConvVae, FrameCodec, CONV_VAE_PREFIX};
use worldfly_model::config::{CodecConfig, WorldFlyConfig};
use worldfly_model::flow::{flow_matching_loss, ActionPrediction, FlowNoise, FlowTargets, TauSampling};
use worldfly_model::text::{pad_batch, InstructionTokenizer, T5TextEncoder, TokenizerModel};
use worldfly_model::transformer::{DualBranchTransformer, Variant};
use worldfly_proto::action::Primitive;

use crate::atomic;
use crate::cache::{self, LatentStore};
use crate::checkpoint;
use worldfly_model::preprocess::rgb8_to_tensor;
use crate::ema::{WeightAverage, EMA_WEIGHTS};
use crate::data::{load_frame, oversample_onsets, rng_for, BatchSampler, DataCursor, Dataset, SampleRef, Stream};
use worldfly_proto::odometry_feature_count;
use crate::error::{Result, TrainerError};
use crate::existing::{self, OutState};
use crate::settings_diff::differing_fields;
use crate::init::seeded_var_builder;
use crate::optim::{clip_grad_norm, tensor_for_var, AdamW, AdamWConfig, LrSchedule};
use crate::report::{self, LogEntry};
use crate::preflight;
use crate::progress::StageProgress;
use crate::validation;

/// Per-preset defaults of the trainer (what `--preset` sets when a flag is not given).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PresetDefaults {
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup_steps: u64,
    pub checkpoint_every: u64,
    pub log_every: u64,
    pub vae_steps: u64,
    pub vae_batch_size: usize,
    pub vae_lr: f64,
}

impl PresetDefaults {
    /// `tiny`: seconds, for tests. `small`: sized for the 2-core CPU (about
    /// two hours for the whole run); `medium` takes its schedule. `paper`:
    /// the paper's appendix (40,000 steps, global batch 128, lr 3e-5).
    pub fn for_preset(preset: &str) -> Result<Self> {
        match preset {
            "tiny" => Ok(Self { steps: 40, batch_size: 8, lr: 3e-3, warmup_steps: 4, checkpoint_every: 10, log_every: 1, vae_steps: 30, vae_batch_size: 8, vae_lr: 2e-3 }),
            "small" => Ok(Self { steps: 600, batch_size: 16, lr: 5e-4, warmup_steps: 30, checkpoint_every: 50, log_every: 10, vae_steps: 250, vae_batch_size: 8, vae_lr: 1e-3 }),
            // The small preset's schedule and frame pipeline: only the widths differ.
            "medium" => Self::for_preset("small"),
            "paper" => Ok(Self { steps: 40_000, batch_size: 128, lr: 3e-5, warmup_steps: 1000, checkpoint_every: 1000, log_every: 50, vae_steps: 0, vae_batch_size: 32, vae_lr: 1e-4 }),
            other => Err(TrainerError::config("preset", format!("unknown preset {other:?} (tiny, small, medium, paper)"))),
        }
    }
}

/// Everything a run needs (the CLI fills it from flags and preset defaults).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunConfig {
    pub data: PathBuf,
    /// `--extra-data`: more datasets trained on together with `data` (e.g.
    /// takeover episodes of `sim-client takeover`), each with its own latent
    /// cache (`<work>/latents/extra-<i>`). The tokenizer and the VAE come
    /// from `data` alone; the checkpoints' dataset fingerprint covers all.
    #[serde(default)]
    pub extra_data: Vec<PathBuf>,
    pub preset: String,
    pub variant: Variant,
    pub out: PathBuf,
    pub work_dir: PathBuf,
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup_steps: u64,
    pub min_lr_ratio: f64,
    pub weight_decay: f64,
    pub clip_norm: f64,
    pub seed: u64,
    pub resume: bool,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    pub log_every: u64,
    /// Tokenizer model of stage (a) (absent in runs before 16 Dec: Unigram
    /// then, but `bpe` is what a missing field reads as).
    #[serde(default)]
    pub tokenizer: TokenizerModel,
    pub vae_steps: u64,
    pub vae_batch_size: usize,
    pub vae_lr: f64,
    pub val_easy: Option<PathBuf>,
    pub val_hard: Option<PathBuf>,
    /// Samples per validation set.
    pub val_samples: usize,
    /// Euler steps when sampling for validation.
    pub val_denoise_steps: usize,
    /// Fraction of training episodes held out for the held-out flow loss.
    pub holdout_fraction: f64,
    /// `--export-checkpoint`: with `resume`, write the newest checkpoint as
    /// the model directory `out` (validated like a finished run) instead of
    /// training on. The work directory is only read, so this is safe beside
    /// a trainer that is still running in it.
    #[serde(default)]
    pub export_checkpoint: bool,
    /// `--lambda-action`: the weight lambda of the action loss in
    /// `L = L_W + lambda L_A` (None: the preset's, 1 as in the paper). It
    /// sets how much of the shared text encoder's gradient comes from the
    /// action branch; recorded in config.json and in every checkpoint.
    #[serde(default)]
    pub lambda_action: Option<f64>,
    /// `--tau-beta A`: draw the flow time tau from Beta(A, 1) instead of
    /// U[0, 1] (None: uniform; see `worldfly_model::flow::TauSampling`).
    /// Recorded in config.json and in every checkpoint.
    #[serde(default)]
    pub tau_beta: Option<f64>,
    /// `--action-prediction`: what the action head predicts (None: the
    /// preset's, the paper's velocity; see
    /// `worldfly_model::flow::ActionPrediction`). Recorded in config.json
    /// and in every checkpoint.
    #[serde(default)]
    pub action_prediction: Option<ActionPrediction>,
    /// `--pooled-text`: condition every adaLN on the mean-pooled instruction
    /// too (`WorldFlyConfig::pooled_text`). Recorded in config.json and in
    /// every checkpoint.
    #[serde(default)]
    pub pooled_text: bool,
    /// `--history-conditioning`: condition every adaLN on a linear map of
    /// the flattened history too (`WorldFlyConfig::history_conditioning`).
    /// Recorded in config.json and in every checkpoint.
    #[serde(default)]
    pub history_conditioning: bool,
    /// `--odometry-conditioning`: condition every adaLN on the odometry
    /// (distance flown, yaw turned) at each sample's step too
    /// (`WorldFlyConfig::odometry_conditioning`), computed from the
    /// episodes' `pos` / `yaw`. Recorded in config.json and in every
    /// checkpoint.
    #[serde(default)]
    pub odometry_conditioning: bool,
    /// `--odometry-leg`: with `odometry_conditioning`, the distance flown
    /// since the last turn as a third odometry feature
    /// (`WorldFlyConfig::odometry_leg`). Recorded in config.json and in
    /// every checkpoint.
    #[serde(default)]
    pub odometry_leg: bool,
    /// `--init-from MODEL_DIR`: start stage (d) from a trained model
    /// directory's policy weights instead of fresh seeded ones (fine-tuning,
    /// e.g. a DAgger round on `sim-client takeover` data); the optimizer and
    /// the schedule start afresh. The directory must hold the same model
    /// (config.json up to the training-only fields), the work directory's
    /// tokenizer and the same VAE. Recorded in every checkpoint (sha256 of
    /// its weights).
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// `--ema-decay D`: validate, export and ship an exponential moving
    /// average of the weights instead of the last iterate (see
    /// [`crate::ema`]; None: the last iterate, as every run before 23 Dec, night).
    /// Training itself is unchanged. Recorded in every checkpoint.
    #[serde(default)]
    pub ema_decay: Option<f64>,
    /// `--onset-oversample K`: each training sample at a decision onset
    /// (the expert starts a turn or stops, `data::Episode::is_onset`)
    /// appears K times per epoch (1: every sample once, as every run before
    /// 25 Dec, evening; not in the paper). Recorded in every checkpoint.
    #[serde(default = "default_onset_oversample")]
    pub onset_oversample: u32,
    /// Test hook simulating `kill -9`: stop right after this many updates,
    /// with no checkpoint and no model directory.
    pub halt_after_step: Option<u64>,
    pub progress: bool,
}

impl RunConfig {
    /// Stage (d)'s learning-rate schedule.
    pub fn schedule(&self) -> LrSchedule {
        LrSchedule { peak_lr: self.lr, warmup_steps: self.warmup_steps, total_steps: self.steps, min_lr_ratio: self.min_lr_ratio }
    }
}

/// `state.json` of a checkpoint: with the weights and moments, everything
/// needed to continue exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Updates done.
    pub step: u64,
    /// AdamW's bias-correction count (equals `step`).
    pub optimizer_step: u64,
    pub schedule: LrSchedule,
    pub adamw: AdamWConfig,
    pub clip_norm: f64,
    pub batch_size: usize,
    pub preset: String,
    pub variant: Variant,
    /// The run seed; the RNG of step k is re-derived as
    /// `ChaCha8(seed ^ purpose, stream = k)` (see `data::rng_for`), so no
    /// running generator state has to be stored.
    pub seed: u64,
    pub rng: String,
    pub data_cursor: DataCursor,
    pub dataset_fingerprint: String,
    /// SHA-256 of the VAE whose latents the policy was trained on: a
    /// re-fitted VAE makes the checkpoint's policy meaningless.
    #[serde(default)]
    pub vae_sha256: String,
    /// Action-loss weight of the run (checkpoints before 16 Dec: 1).
    #[serde(default = "default_lambda_action")]
    pub lambda_action: f64,
    /// How tau was drawn (checkpoints before 18 Dec: uniform).
    #[serde(default)]
    pub tau_sampling: TauSampling,
    /// What the action head predicts (checkpoints before 18 Dec: velocity).
    #[serde(default)]
    pub action_prediction: ActionPrediction,
    /// Whether the adaLNs read the pooled instruction (checkpoints before 19 Dec: no).
    #[serde(default)]
    pub pooled_text: bool,
    /// Whether the adaLNs read the flattened history (checkpoints before 19 Dec: no).
    #[serde(default)]
    pub history_conditioning: bool,
    /// Whether the adaLNs read the odometry (checkpoints before 20 Dec: no).
    #[serde(default)]
    pub odometry_conditioning: bool,
    /// Whether the odometry includes the leg distance (checkpoints before
    /// 21 Dec, evening: no).
    #[serde(default)]
    pub odometry_leg: bool,
    /// SHA-256 of the `--init-from` weights the run started from (None:
    /// fresh seeded weights, as every checkpoint before 20 Dec).
    #[serde(default)]
    pub init_from_sha256: Option<String>,
    /// `--holdout-fraction` of the run, which decides the training samples
    /// (None in checkpoints before 22 Dec; their data cursor is still checked).
    #[serde(default)]
    pub holdout_fraction: Option<f64>,
    /// `--ema-decay` of the run (None: no weight average, as every
    /// checkpoint before 23 Dec, night); with it the checkpoint holds
    /// `ema.safetensors`.
    #[serde(default)]
    pub ema_decay: Option<f64>,
    /// `--onset-oversample` of the run (checkpoints before 25 Dec, evening: 1).
    #[serde(default = "default_onset_oversample")]
    pub onset_oversample: u32,
}

fn default_lambda_action() -> f64 {
    1.0
}

fn default_onset_oversample() -> u32 {
    1
}

/// What a finished (or halted) run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunSummary {
    /// Updates done when the process stopped.
    pub step: u64,
    /// True when stopped by `halt_after_step`.
    pub halted: bool,
    pub model_dir: Option<PathBuf>,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    pub samples_per_s: Option<f64>,
    pub validation: Option<serde_json::Value>,
}

/// The work directory used when none is given: `<out>.work` beside the model dir.
pub fn default_work_dir(out: &Path) -> PathBuf {
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
    out.with_file_name(format!("{name}.work"))
}

/// Parses `cpu`, `cuda` or `cuda:N`.
pub fn parse_device(s: &str) -> Result<Device> {
    if s == "cpu" {
        return Ok(Device::Cpu);
    }
    let ordinal = match s.strip_prefix("cuda") {
        Some("") => 0,
        Some(rest) => rest
            .strip_prefix(':')
            .and_then(|n| n.parse::<usize>().ok())
            .ok_or_else(|| TrainerError::config("device", format!("expected cpu or cuda:N, got {s:?}")))?,
        None => return Err(TrainerError::config("device", format!("expected cpu or cuda:N, got {s:?}"))),
    };
    if cfg!(feature = "cuda") {
        Ok(Device::new_cuda(ordinal)?)
    } else {
        Err(TrainerError::config("device", format!("{s}: this trainer was built without CUDA; rebuild with `--features cuda`")))
    }
}

fn named_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>> {
    let data = varmap.data().lock().map_err(|_| TrainerError::Run("VarMap lock poisoned".into()))?;
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// Sets every variable of `varmap` from the weights file `path`. Every
/// tensor is checked (present, same shape) before the first variable is
/// set, so a refused file leaves the model as it was.
fn load_into_varmap(varmap: &VarMap, path: &Path, device: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(path, device)
        .map_err(|e| TrainerError::corrupt(path, format!("unreadable safetensors: {e}")))?;
    let mut checked = Vec::new();
    for (name, var) in named_vars(varmap)? {
        let t = tensor_for_var(&tensors, &name, &var, |problem| TrainerError::corrupt(path, problem))?;
        checked.push((var, t));
    }
    for (var, t) in checked {
        var.set(&t)?;
    }
    Ok(())
}

/// The `config.json` fields that shape training or sampling, not the
/// weights: an `--init-from` model may differ from this run in them (a
/// fine-tuning run may change the loss weight or the sampler).
const NOT_ARCHITECTURE: &[&str] =
    &["lambda_action", "tau_sampling", "denoising_steps", "action_noise_scale", "action_cache_size", "action_vote_decay"];

/// Checks that `dir` (`--init-from`) holds a model this run can start from
/// and returns its weights file and their SHA-256: the same architecture
/// and conditionings as `cfg` (config.json may differ only in the fields
/// that shape training or sampling, not the weights), the work directory's
/// tokenizer (else the token ids would mean other words) and the VAE whose
/// latents the run trains on.
fn check_init_from(dir: &Path, cfg: &WorldFlyConfig, work_dir: &Path, vae_sha: &str) -> Result<(PathBuf, String)> {
    let field = "init_from";
    let bad = |problem: String| TrainerError::config(field, format!("{}: {problem}", dir.display()));
    let theirs = WorldFlyConfig::from_file(&dir.join(mckpt::CONFIG_FILE)).map_err(|e| bad(format!("not a model directory: {e}")))?;
    let differ = differing_fields(&theirs, cfg, NOT_ARCHITECTURE);
    if !differ.is_empty() {
        return Err(bad(format!("another model than this run's (its config.json differs: {}); start from a model of the same preset, variant and conditionings", differ.join("; "))));
    }
    let same_file = |name: &str, ours: &Path| -> Result<()> {
        let theirs = dir.join(name);
        if atomic::sha256_file(&theirs).map_err(|e| bad(format!("{name}: {e}")))? != atomic::sha256_file(ours)? {
            return Err(bad(format!("its {name} is not this run's ({}); fine-tune with the tokenizer and VAE it was trained with", ours.display())));
        }
        Ok(())
    };
    same_file(mckpt::TOKENIZER_FILE, &work_dir.join(mckpt::TOKENIZER_FILE))?;
    let theirs_vae = atomic::sha256_file(&dir.join(mckpt::VAE_WEIGHTS)).map_err(|e| bad(format!("{}: {e}", mckpt::VAE_WEIGHTS)))?;
    if theirs_vae != vae_sha {
        return Err(bad(format!("its VAE (sha256 {theirs_vae}) is not this run's ({vae_sha})")));
    }
    let weights = dir.join(mckpt::MODEL_WEIGHTS);
    let sha = atomic::sha256_file(&weights).map_err(|e| bad(format!("{}: {e}", mckpt::MODEL_WEIGHTS)))?;
    Ok((weights, sha))
}

/// The trainable policy: the text encoder and the denoiser over one VarMap
/// (tensor names `text.*`, `transformer.*`, as `worldfly_model::checkpoint`).
pub struct Policy {
    pub varmap: VarMap,
    pub text: T5TextEncoder,
    pub denoiser: DualBranchTransformer,
}

impl Policy {
    /// Fresh weights drawn from `seed` ([`seeded_var_builder`]: candle's own
    /// initialisers are unseeded).
    pub fn new(cfg: &WorldFlyConfig, device: &Device, seed: u64) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, seed, device);
        let text = T5TextEncoder::new(&cfg.text, vb.pp(mckpt::TEXT_PREFIX))?;
        let denoiser = DualBranchTransformer::new(&cfg.dual_branch(), vb.pp(mckpt::TRANSFORMER_PREFIX))?;
        Ok(Self { varmap, text, denoiser })
    }
}

/// Tokenised instructions of every episode.
fn tokenize(ds: &Dataset, tok: &InstructionTokenizer, max_tokens: usize) -> Result<Vec<worldfly_model::text::TokenizedInstruction>> {
    ds.episodes.iter().map(|e| Ok(tok.encode(&e.instruction, max_tokens)?)).collect()
}

/// A dataset ready for training or evaluation.
pub(crate) struct Prepared {
    pub(crate) ds: Dataset,
    pub(crate) latents: LatentStore,
    pub(crate) tokens: Vec<worldfly_model::text::TokenizedInstruction>,
}

impl Prepared {
    /// Train on `other` too (`--extra-data`).
    fn append(&mut self, other: Prepared) -> Result<()> {
        self.latents.append(other.latents)?;
        self.ds.append(other.ds);
        self.tokens.extend(other.tokens);
        Ok(())
    }
}

/// One batch on the device.
pub(crate) struct Batch {
    pub(crate) ids: Tensor,
    pub(crate) mask: Tensor,
    pub(crate) targets: FlowTargets,
    pub(crate) chunks: Vec<Vec<Primitive>>,
    pub(crate) future_frames: Vec<Vec<usize>>,
}

pub(crate) fn make_batch(p: &Prepared, samples: &[SampleRef], cfg: &WorldFlyConfig, tok: &InstructionTokenizer, device: &Device) -> Result<Batch> {
    let mut hist = Vec::with_capacity(samples.len());
    let mut fut = Vec::with_capacity(samples.len());
    let mut chunks = Vec::with_capacity(samples.len());
    let mut toks = Vec::with_capacity(samples.len());
    let odometry_features = odometry_feature_count(cfg.odometry_leg);
    let mut odometry = Vec::with_capacity(samples.len() * odometry_features);
    for s in samples {
        let parts = p.ds.parts(*s, cfg.history_length, cfg.chunk_length)?;
        if cfg.odometry_conditioning {
            let features = p.ds.odometry(*s)?.features(cfg.odometry_leg);
            // `Odometry::from_poses` always fills the leg distance.
            odometry.extend(features.ok_or_else(|| TrainerError::Run("internal: odometry without its leg distance".into()))?);
        }
        hist.push(parts.history);
        fut.push(parts.future);
        chunks.push(parts.actions);
        toks.push(p.tokens[s.episode as usize].clone());
    }
    let (ids, mask) = pad_batch(&toks, tok.pad_id(), device)?;
    let history = p.latents.gather(&hist, device)?;
    let future = if cfg.variant.has_world_branch() { Some(p.latents.gather(&fut, device)?) } else { None };
    let actions = cfg.action_normalizer.targets_tensor(&chunks, device)?;
    let odometry = if cfg.odometry_conditioning {
        Some(Tensor::from_vec(odometry, (samples.len(), odometry_features), device)?)
    } else {
        None
    };
    Ok(Batch { ids, mask, targets: FlowTargets { history, future, actions, odometry }, chunks, future_frames: fut })
}

/// Scalars of one loss evaluation.
struct StepLoss {
    total: f64,
    world: Option<f64>,
    action: f64,
}

pub(crate) fn scalar(t: &Tensor) -> Result<f64> {
    Ok(f64::from(t.to_dtype(DType::F32)?.to_scalar::<f32>()?))
}

/// Builds the model config of this run.
pub fn model_config(preset: &str, variant: Variant) -> Result<WorldFlyConfig> {
    let cfg = WorldFlyConfig::preset(preset)?.with_variant(variant);
    cfg.validate()?;
    Ok(cfg)
}

/// Runs every stage. See the module docs.
pub fn run(rc: &RunConfig, device: &Device) -> Result<RunSummary> {
    preflight::check(rc)?;
    let mut cfg = model_config(&rc.preset, rc.variant)?;
    if let Some(lambda) = rc.lambda_action {
        cfg.lambda_action = lambda;
    }
    if let Some(a) = rc.tau_beta {
        cfg.tau_sampling = TauSampling::Beta { a };
    }
    if let Some(p) = rc.action_prediction {
        cfg.action_prediction = p;
    }
    cfg.pooled_text |= rc.pooled_text;
    cfg.history_conditioning |= rc.history_conditioning;
    cfg.odometry_conditioning |= rc.odometry_conditioning;
    cfg.odometry_leg |= rc.odometry_leg;
    cfg.validate()?;
    let CodecConfig::ConvVae(vae_cfg) = cfg.codec.clone() else {
        return Err(TrainerError::config(
            "preset",
            format!("preset {} uses the {} codec, which this trainer cannot fit yet (the LTX-Video VAE port is issue 9)", rc.preset, cfg.codec.name()),
        ));
    };
    if existing::check_out(rc)? == OutState::SameRun {
        tracing::info!(out = %rc.out.display(), "model directory already complete, trained with this run's settings: nothing to do");
        return Ok(RunSummary { step: rc.steps, halted: false, model_dir: Some(rc.out.clone()), first_loss: None, last_loss: None, samples_per_s: None, validation: None });
    }
    if rc.export_checkpoint {
        if !rc.resume {
            return Err(TrainerError::config("export_checkpoint", "needs --resume: it exports the newest checkpoint of the work directory"));
        }
        // Before stages (a)-(c), which would otherwise be built for nothing.
        let root = rc.work_dir.join("checkpoints");
        if checkpoint::latest(&root)?.is_none() {
            return Err(TrainerError::config("export_checkpoint", format!("no checkpoint in {} to export", root.display())));
        }
    }
    std::fs::create_dir_all(&rc.work_dir).map_err(|e| TrainerError::io(&rc.work_dir, e))?;
    if !rc.export_checkpoint {
        // Not when exporting: a trainer may be writing a checkpoint right now.
        atomic::remove_stale_temporaries(&rc.work_dir)?;
        atomic::remove_stale_temporaries(&rc.work_dir.join("latents"))?;
        atomic::remove_stale_temporaries_of(&rc.out)?;
    }
    let train_ds = Dataset::load(&rc.data)?;
    tracing::info!(episodes = train_ds.episodes.len(), frames = train_ds.total_frames, "training data");

    // (a) Tokenizer.
    let tok_path = rc.work_dir.join(mckpt::TOKENIZER_FILE);
    // Whether this run made stages (a) and (b) or found them in the work dir
    // (then --tokenizer and --vae-* did not apply): trainer.json says which.
    let tokenizer_trained = !tok_path.is_file();
    let tokenizer = if tok_path.is_file() {
        InstructionTokenizer::from_file(&tok_path)?
    } else {
        eprintln!("[a] training the tokenizer on {} instructions", train_ds.episodes.len());
        let t = InstructionTokenizer::train_with(rc.tokenizer, &train_ds.instructions(), cfg.text.vocab_size, rc.seed)?;
        t.save(&tok_path)?;
        t
    };
    if tokenizer.vocab_size() > cfg.text.vocab_size {
        return Err(TrainerError::artefact(&tok_path, format!("{} ids exceed the encoder's vocab_size {}", tokenizer.vocab_size(), cfg.text.vocab_size)));
    }

    // (b) VAE.
    let vae_dir = rc.work_dir.join("vae");
    let vae_fitted = !vae_dir.join(mckpt::VAE_WEIGHTS).is_file();
    if vae_fitted {
        if vae_dir.exists() {
            // fit_vae writes the directory whole, so it would fit for minutes and then refuse.
            return Err(TrainerError::artefact(
                &vae_dir,
                format!("exists but holds no {} (an interrupted copy?): remove it to fit the VAE again, or copy a VAE's {} and report.json into it", mckpt::VAE_WEIGHTS, mckpt::VAE_WEIGHTS),
            ));
        }
        fit_vae(rc, &vae_cfg, &train_ds, &vae_dir, device)?;
    }
    let vae_file = vae_dir.join(mckpt::VAE_WEIGHTS);
    let vae_sha = atomic::sha256_file(&vae_file)?;
    let vae = ConvVae::load(vae_cfg.clone(), &[&vae_file], CONV_VAE_PREFIX, device)?;
    let vae_report: serde_json::Value = atomic::read_json(&vae_dir.join("report.json")).unwrap_or(serde_json::Value::Null);
    // Before stage (c), which can take minutes on new data.
    let init = rc.init_from.as_deref().map(|dir| check_init_from(dir, &cfg, &rc.work_dir, &vae_sha)).transpose()?;

    // (c) Latent caches.
    let prepare = |ds: Dataset, name: &str| -> Result<Prepared> {
        let dir = rc.work_dir.join("latents").join(name);
        let mut bar = StageProgress::new(rc.progress, ds.total_frames as u64, &format!("[c] encoding {name} frames"));
        let (latents, rebuilt) = cache::load_or_build(&dir, &ds, &vae, &vae_sha, device, 16, |done, _| bar.set_position(done as u64))?;
        bar.finish();
        if rebuilt {
            eprintln!("[c] cached {} latents of {name} in {}", latents.len(), dir.display());
        }
        let tokens = tokenize(&ds, &tokenizer, cfg.max_instruction_tokens)?;
        Ok(Prepared { ds, latents, tokens })
    };
    let mut train = prepare(train_ds, "train")?;
    for (i, dir) in rc.extra_data.iter().enumerate() {
        let extra = prepare(Dataset::load(dir)?, &format!("extra-{i}"))?;
        tracing::info!(data = %dir.display(), episodes = extra.ds.episodes.len(), samples = extra.ds.samples().len(), "extra training data");
        train.append(extra)?;
    }
    let val_sets: Vec<(String, Prepared)> = [("test-easy", &rc.val_easy), ("test-hard", &rc.val_hard)]
        .into_iter()
        .filter_map(|(n, p)| p.as_ref().map(|p| (n, p)))
        .map(|(n, p)| Ok((n.to_string(), prepare(Dataset::load(p)?, n)?)))
        .collect::<Result<_>>()?;

    // Held-out episodes (deterministic from the seed).
    let (train_samples, holdout_samples) = split_holdout(&train, rc.holdout_fraction, rc.seed);
    let train_samples = oversample_onsets(&train.ds, &train_samples, rc.onset_oversample);
    if rc.onset_oversample > 1 {
        tracing::info!(factor = rc.onset_oversample, samples = train_samples.len(), "decision onsets oversampled");
    }

    // (d) WorldFly training.
    let summary = train_policy(rc, &cfg, &tokenizer, &train, &train_samples, &vae_sha, init, device)?;
    let Some((policy, log)) = summary.0 else {
        return Ok(summary.1);
    };
    let mut out = summary.1;

    // Validation and the model directory.
    eprintln!("[v] validating");
    let mut validation = serde_json::Map::new();
    let mut sets: Vec<(String, &Prepared, Vec<SampleRef>)> = Vec::new();
    if !holdout_samples.is_empty() {
        sets.push(("train-holdout".into(), &train, holdout_samples));
    }
    for (name, p) in &val_sets {
        sets.push((name.clone(), p, p.ds.samples()));
    }
    for (name, p, samples) in sets {
        let picked = pick(&samples, rc.val_samples, rc.seed);
        let v = validation::validate(&policy, &cfg, &tokenizer, &vae, p, &picked, rc, device)?;
        validation.insert(name, v);
    }
    let validation = serde_json::json!({
        "preset": rc.preset,
        "variant": rc.variant.as_str(),
        "steps": out.step,
        "val_denoise_steps": rc.val_denoise_steps,
        "vae": vae_report,
        "sets": validation,
    });
    atomic::write_dir(&rc.out, |tmp| {
        cfg.save(&tmp.join(mckpt::CONFIG_FILE))?;
        mckpt::save_varmaps(&tmp.join(mckpt::MODEL_WEIGHTS), &[&policy.varmap])?;
        std::fs::copy(&vae_file, tmp.join(mckpt::VAE_WEIGHTS)).map_err(|e| TrainerError::io(&vae_file, e))?;
        tokenizer.save(&tmp.join(mckpt::TOKENIZER_FILE))?;
        report::write_log(&tmp.join("training_log.jsonl"), &log)?;
        report::plot_loss_curve(&tmp.join("loss_curve.png"), &log, &format!("WorldFly {} ({}), seed {}", rc.preset, rc.variant, rc.seed))?;
        atomic::write_json(&tmp.join("validation.json"), &validation)?;
        let mut record = rc.clone();
        record.progress = false;
        let stages = serde_json::json!({
            "tokenizer_trained_by_this_run": tokenizer_trained,
            "tokenizer_sha256": atomic::sha256_file(&tok_path)?,
            "vae_fitted_by_this_run": vae_fitted,
            "vae_sha256": vae_sha,
        });
        atomic::write_json(
            &tmp.join(existing::RECORD_FILE),
            &serde_json::json!({"run": record, "stages": stages, "summary": {"steps": out.step, "first_loss": out.first_loss, "last_loss": out.last_loss, "samples_per_s": out.samples_per_s}}),
        )
    })?;
    out.model_dir = Some(rc.out.clone());
    out.validation = Some(validation);
    Ok(out)
}

fn split_holdout(p: &Prepared, fraction: f64, seed: u64) -> (Vec<SampleRef>, Vec<SampleRef>) {
    use rand::seq::SliceRandom;
    let n = p.ds.episodes.len();
    let k = if n >= 2 && fraction > 0.0 { ((n as f64 * fraction).round() as usize).clamp(1, n - 1) } else { 0 };
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng_for(seed, Stream::Holdout, 0));
    let held: std::collections::HashSet<usize> = order.into_iter().take(k).collect();
    p.ds.samples().into_iter().partition(|s| !held.contains(&(s.episode as usize)))
}

fn pick(samples: &[SampleRef], n: usize, seed: u64) -> Vec<SampleRef> {
    use rand::seq::SliceRandom;
    let mut v = samples.to_vec();
    v.shuffle(&mut rng_for(seed, Stream::Validation, 0));
    v.truncate(n.max(1));
    v
}

/// Stage (b): fits the conv VAE on random frames, fits the latent
/// statistics, measures reconstruction PSNR/SSIM on other frames, and writes
/// `<work>/vae/` atomically.
fn fit_vae(rc: &RunConfig, vae_cfg: &worldfly_model::codec::ConvVaeConfig, ds: &Dataset, dir: &Path, device: &Device) -> Result<()> {
    use rand::Rng;
    let [h, w] = vae_cfg.image_size;
    let varmap = VarMap::new();
    let vb = seeded_var_builder(&varmap, rc.seed ^ 0x5641_4500, device);
    let vae = ConvVae::new(vae_cfg.clone(), vb.pp(CONV_VAE_PREFIX))?;
    let named: Vec<(String, Var)> = {
        let trainable = vae.trainable_vars(&varmap)?;
        named_vars(&varmap)?.into_iter().filter(|(_, v)| trainable.iter().any(|t| t.as_tensor().id() == v.as_tensor().id())).collect()
    };
    let vars: Vec<Var> = named.iter().map(|(_, v)| v.clone()).collect();
    let mut opt = AdamW::new(named, AdamWConfig { weight_decay: 0.0, ..AdamWConfig::default() })?;
    let schedule = LrSchedule { peak_lr: rc.vae_lr, warmup_steps: (rc.vae_steps / 20).max(1), total_steps: rc.vae_steps.max(1), min_lr_ratio: 0.1 };
    // Frames: a deterministic pool held in memory as bytes; an eval split apart.
    let n = ds.total_frames;
    let pool_size = n.min(20_000);
    let mut order: Vec<usize> = (0..n).collect();
    {
        use rand::seq::SliceRandom;
        order.shuffle(&mut rng_for(rc.seed, Stream::Vae, 0));
    }
    // A tenth of the pool (at most 256 frames) is held out for the PSNR report.
    let eval_n = if pool_size >= 2 { (pool_size / 10).clamp(1, 256) } else { 0 };
    let (eval_idx, train_idx) = order[..pool_size].split_at(eval_n);
    let eval_idx = if eval_idx.is_empty() { train_idx } else { eval_idx };
    let frame_bytes = h * w * 3;
    let load = |idx: &[usize]| -> Result<Vec<u8>> {
        let mut b = Vec::with_capacity(idx.len() * frame_bytes);
        for &i in idx {
            let p = ds.frame_path(i).ok_or_else(|| TrainerError::dataset(&ds.root, format!("no frame {i}")))?;
            b.extend(load_frame(p, h, w)?);
        }
        Ok(b)
    };
    eprintln!("[b] fitting the VAE on {} frames ({} steps)", train_idx.len(), rc.vae_steps);
    let train_bytes = load(train_idx)?;
    let eval_bytes = load(eval_idx)?;
    let mut bar = StageProgress::new(rc.progress, rc.vae_steps, "[b] VAE");
    let mut last = f64::NAN;
    for step in 0..rc.vae_steps {
        let mut rng = rng_for(rc.seed, Stream::Vae, step + 1);
        let picks: Vec<usize> = (0..rc.vae_batch_size).map(|_| rng.random_range(0..train_idx.len())).collect();
        let mut bytes = Vec::with_capacity(picks.len() * frame_bytes);
        for &i in &picks {
            bytes.extend_from_slice(&train_bytes[i * frame_bytes..(i + 1) * frame_bytes]);
        }
        let frames = rgb8_to_tensor(&bytes, picks.len(), h, w, device)?;
        let noise = vae.sample_posterior_noise(picks.len(), &mut rng)?;
        let loss = vae.training_loss(&frames, &noise)?;
        let mut grads = loss.total.backward()?;
        let norm = clip_grad_norm(&mut grads, &vars, 1.0)?;
        last = scalar(&loss.total)?;
        if !last.is_finite() || !norm.is_finite() {
            return Err(TrainerError::Run(format!("VAE loss or gradient became non-finite at step {step}")));
        }
        opt.step(&grads, schedule.lr(step))?;
        bar.set_position(step + 1);
        bar.set_message(format!("loss {last:.5}"));
    }
    bar.finish();
    // Latent statistics over (up to 2048 frames of) the training pool, and
    // the reconstruction report; in batches of 16 frames to bound memory.
    let stats_bytes = &train_bytes[..train_bytes.len().min(2048 * frame_bytes)];
    let batches: Vec<Tensor> = stats_bytes
        .chunks(16 * frame_bytes)
        .map(|c| rgb8_to_tensor(c, c.len() / frame_bytes, h, w, device))
        .collect::<candle_core::Result<_>>()?;
    let stats = vae.fit_latent_stats(batches.iter())?;
    drop(batches);
    vae.set_latent_stats(&stats, &varmap)?;
    let (mut psnr_sum, mut ssim_sum) = (0f64, 0f64);
    for c in eval_bytes.chunks(16 * frame_bytes) {
        let k = c.len() / frame_bytes;
        let eval = rgb8_to_tensor(c, k, h, w, device)?;
        let recon = vae.decode(&vae.encode(&eval)?)?;
        psnr_sum += f64::from(psnr(&recon, &eval)?) * k as f64;
        ssim_sum += f64::from(ssim(&recon, &eval)?) * k as f64;
    }
    let (p, s) = (psnr_sum / eval_idx.len() as f64, ssim_sum / eval_idx.len() as f64);
    eprintln!("[b] VAE reconstruction on {} held-out frames: PSNR {p:.2} dB, SSIM {s:.3}", eval_idx.len());
    let report = serde_json::json!({
        "steps": rc.vae_steps, "batch_size": rc.vae_batch_size, "lr": rc.vae_lr,
        "train_frames": train_idx.len(), "eval_frames": eval_idx.len(),
        "final_loss": last, "reconstruction_psnr_db": p, "reconstruction_ssim": s,
        "latent_stats": stats,
    });
    atomic::write_dir(dir, |tmp| {
        mckpt::save_varmaps(&tmp.join(mckpt::VAE_WEIGHTS), &[&varmap])?;
        atomic::write_json(&tmp.join("report.json"), &report)
    })
}

/// Stage (d). Returns the trained policy and its log, or `None` when halted.
#[allow(clippy::type_complexity, clippy::too_many_arguments)]
fn train_policy(
    rc: &RunConfig,
    cfg: &WorldFlyConfig,
    tok: &InstructionTokenizer,
    train: &Prepared,
    samples: &[SampleRef],
    vae_sha: &str,
    init: Option<(PathBuf, String)>,
    device: &Device,
) -> Result<(Option<(Policy, Vec<LogEntry>)>, RunSummary)> {
    let schedule = rc.schedule();
    let adamw = AdamWConfig { weight_decay: rc.weight_decay, ..AdamWConfig::default() };
    let policy = Policy::new(cfg, device, rc.seed)?;
    let init_sha = init.as_ref().map(|(_, sha)| sha.clone());
    let vars = named_vars(&policy.varmap)?;
    let var_list: Vec<Var> = vars.iter().map(|(_, v)| v.clone()).collect();
    // Made once the starting weights are in place (below).
    let new_average = |vars: &[(String, Var)]| rc.ema_decay.map(|d| WeightAverage::new(vars, d)).transpose();
    let averaged_vars = vars.clone();
    let mut opt = AdamW::new(vars, adamw)?;
    let mut average: Option<WeightAverage> = None;
    let mut sampler = BatchSampler::new(samples.len(), rc.batch_size, rc.seed)?;
    let ckpt_root = rc.work_dir.join("checkpoints");
    let log_path = rc.work_dir.join("training_log.jsonl");

    let mut start = 0u64;
    let existing = checkpoint::latest(&ckpt_root)?;
    if rc.resume {
        if let Some((_, dir)) = &existing {
            checkpoint::verify(dir)?;
            let state: TrainState = atomic::read_json(&dir.join("state.json"))?;
            let expect = |field: &'static str, ok: bool, detail: String| if ok { Ok(()) } else { Err(TrainerError::config(field, format!("the checkpoint in {} was made with {detail}; resume with the same settings", dir.display()))) };
            expect("batch_size", state.batch_size == rc.batch_size, format!("--batch-size {}", state.batch_size))?;
            expect("steps/lr/warmup", state.schedule == schedule, format!("schedule {:?}", state.schedule))?;
            expect("seed", state.seed == rc.seed, format!("--seed {}", state.seed))?;
            expect("clip_norm", state.clip_norm == rc.clip_norm, format!("--clip-norm {}", state.clip_norm))?;
            expect("weight_decay", state.adamw == adamw, format!("--weight-decay {}", state.adamw.weight_decay))?;
            if let Some(h) = state.holdout_fraction {
                expect("holdout_fraction", h == rc.holdout_fraction, format!("--holdout-fraction {h}"))?;
            }
            expect("variant", state.variant == rc.variant && state.preset == rc.preset, format!("--preset {} --variant {}", state.preset, state.variant))?;
            expect("data", state.dataset_fingerprint == train.ds.fingerprint, "another dataset (--data and every --extra-data, in order)".into())?;
            // Before the data cursor, which another factor also changes.
            expect("onset_oversample", state.onset_oversample == rc.onset_oversample, format!("--onset-oversample {}", state.onset_oversample))?;
            // Same data and batch size but another number of training samples: another holdout.
            expect("holdout_fraction", state.data_cursor == sampler.cursor(state.step), format!("another number of training samples (data cursor {:?}; --holdout-fraction decides how many episodes are held out)", state.data_cursor))?;
            expect("vae", state.vae_sha256 == vae_sha, format!("another VAE (sha256 {})", state.vae_sha256))?;
            expect("lambda_action", state.lambda_action == cfg.lambda_action, format!("--lambda-action {}", state.lambda_action))?;
            expect("tau_sampling", state.tau_sampling == cfg.tau_sampling, format!("tau sampling {:?}", state.tau_sampling))?;
            expect("action_prediction", state.action_prediction == cfg.action_prediction, format!("--action-prediction {}", state.action_prediction))?;
            // A switch the checkpoint was made with, as its flag or "no FLAG".
            let switch = |on: bool, flag: &str| if on { flag.to_string() } else { format!("no {flag}") };
            expect("pooled_text", state.pooled_text == cfg.pooled_text, switch(state.pooled_text, "--pooled-text"))?;
            expect("history_conditioning", state.history_conditioning == cfg.history_conditioning, switch(state.history_conditioning, "--history-conditioning"))?;
            expect("odometry_conditioning", state.odometry_conditioning == cfg.odometry_conditioning, switch(state.odometry_conditioning, "--odometry-conditioning"))?;
            expect("odometry_leg", state.odometry_leg == cfg.odometry_leg, switch(state.odometry_leg, "--odometry-leg"))?;
            let ema_detail = state.ema_decay.map_or("no --ema-decay".into(), |d| format!("--ema-decay {d}"));
            expect("ema_decay", state.ema_decay == rc.ema_decay, ema_detail)?;
            let init_detail = state.init_from_sha256.as_deref().map_or("fresh weights (no --init-from)".into(), |s| format!("--init-from weights of sha256 {s}"));
            expect("init_from", state.init_from_sha256 == init_sha, init_detail)?;
            load_into_varmap(&policy.varmap, &dir.join("model.safetensors"), device)?;
            let moments = candle_core::safetensors::load(dir.join("optimizer.safetensors"), device)
                .map_err(|e| TrainerError::corrupt(dir, format!("unreadable optimizer.safetensors: {e}")))?;
            opt.load_state(&moments, state.optimizer_step)?;
            average = new_average(&averaged_vars)?;
            if let Some(avg) = &mut average {
                let file = dir.join(EMA_WEIGHTS);
                if !file.is_file() {
                    return Err(TrainerError::corrupt(dir, format!("state.json records --ema-decay but there is no {EMA_WEIGHTS}")));
                }
                let shadows = candle_core::safetensors::load(&file, device)
                    .map_err(|e| TrainerError::corrupt(dir, format!("unreadable {EMA_WEIGHTS}: {e}")))?;
                avg.load(&shadows).map_err(|e| TrainerError::corrupt(dir, format!("{EMA_WEIGHTS}: {e}")))?;
            }
            start = state.step;
            if rc.export_checkpoint {
                eprintln!("[d] exporting {} (step {start} of {})", dir.display(), rc.steps);
                // Read, never truncate: the run may still be appending to it.
                let log: Vec<LogEntry> = report::read_log(&log_path)?.into_iter().filter(|e| e.step <= start).collect();
                if log.is_empty() {
                    // Before validation, which would run for nothing: the model directory needs the loss curve.
                    return Err(TrainerError::artefact(&log_path, format!("holds no logged step up to the checkpoint's step {start}, so there is no loss curve to export")));
                }
                let summary = RunSummary {
                    step: start,
                    halted: false,
                    model_dir: None,
                    first_loss: log.first().map(|e| e.loss),
                    last_loss: log.last().map(|e| e.loss),
                    samples_per_s: log.last().map(|e| e.samples_per_s),
                    validation: None,
                };
                if let Some(avg) = &average {
                    avg.copy_into_vars()?;
                }
                return Ok((Some((policy, log)), summary));
            }
            eprintln!("[d] resuming from {} (step {start} of {})", dir.display(), rc.steps);
        } else if rc.export_checkpoint {
            return Err(TrainerError::config("export_checkpoint", format!("no checkpoint in {} to export", ckpt_root.display())));
        } else {
            eprintln!("[d] --resume: no checkpoint yet, starting from step 0");
        }
    } else if existing.is_some() {
        return Err(TrainerError::Run(format!(
            "{} already holds checkpoints; pass --resume to continue, or delete it to start over",
            ckpt_root.display()
        )));
    }
    if let (0, Some((weights, sha))) = (start, &init) {
        load_into_varmap(&policy.varmap, weights, device)?;
        eprintln!("[d] starting from the weights of {} (sha256 {})", weights.display(), &sha[..12]);
    }
    if start == 0 {
        average = new_average(&averaged_vars)?;
    }
    let mut log = if start > 0 { report::truncate_log(&log_path, start)? } else {
        if log_path.exists() {
            std::fs::remove_file(&log_path).map_err(|e| TrainerError::io(&log_path, e))?;
        }
        Vec::new()
    };

    let save = |step: u64, policy: &Policy, opt: &AdamW, sampler: &BatchSampler, average: Option<&WeightAverage>| -> Result<PathBuf> {
        let state = TrainState {
            step,
            optimizer_step: opt.step_count(),
            schedule,
            adamw,
            clip_norm: rc.clip_norm,
            batch_size: rc.batch_size,
            preset: rc.preset.clone(),
            variant: rc.variant,
            seed: rc.seed,
            rng: "per step k: ChaCha8Rng::seed_from_u64(seed ^ purpose * 0x9E3779B97F4A7C15), set_stream(k); nothing else is carried".into(),
            data_cursor: sampler.cursor(step),
            dataset_fingerprint: train.ds.fingerprint.clone(),
            vae_sha256: vae_sha.to_string(),
            lambda_action: cfg.lambda_action,
            tau_sampling: cfg.tau_sampling,
            action_prediction: cfg.action_prediction,
            pooled_text: cfg.pooled_text,
            history_conditioning: cfg.history_conditioning,
            odometry_conditioning: cfg.odometry_conditioning,
            odometry_leg: cfg.odometry_leg,
            init_from_sha256: init_sha.clone(),
            holdout_fraction: Some(rc.holdout_fraction),
            ema_decay: rc.ema_decay,
            onset_oversample: rc.onset_oversample,
        };
        checkpoint::write(&ckpt_root, step, rc.keep_checkpoints, |d| {
            mckpt::save_varmaps(&d.join("model.safetensors"), &[&policy.varmap])?;
            let moments: HashMap<String, Tensor> = opt.state_tensors();
            mckpt::save_tensors(&d.join("optimizer.safetensors"), &moments)?;
            if let Some(avg) = average {
                mckpt::save_tensors(&d.join(EMA_WEIGHTS), &avg.tensors())?;
            }
            atomic::write_json(&d.join("state.json"), &state)
        })
    };

    let mut bar = StageProgress::new(rc.progress, rc.steps, "[d] train");
    bar.start_at(start);
    let t0 = Instant::now();
    let mut window_t = Instant::now();
    let mut window_samples = 0usize;
    let mut smoothed_loss: Option<f64> = None;
    let mut last_rate = None;
    let first_loss = log.first().map(|e| e.loss);
    let mut first_loss = first_loss;
    for step in start..rc.steps {
        let _span = tracing::debug_span!("train_step", step).entered();
        let lr = schedule.lr(step);
        let picks: Vec<SampleRef> = sampler.batch(step).into_iter().map(|i| samples[i]).collect();
        let batch = make_batch(train, &picks, cfg, tok, device)?;
        let text_out = policy.text.forward(&batch.ids, &batch.mask)?;
        let text_ctx = policy.denoiser.prepare_text(&text_out, &batch.mask)?;
        let mut rng = rng_for(rc.seed, Stream::Noise, step);
        let noise = FlowNoise::sample(&batch.targets, cfg.tau_sampling, &mut rng)?;
        let loss = flow_matching_loss(&policy.denoiser, &text_ctx, &batch.targets, &noise, cfg.lambda_action, cfg.action_prediction)?;
        let mut grads = loss.total.backward()?;
        let grad_norm = clip_grad_norm(&mut grads, &var_list, rc.clip_norm)?;
        let l = StepLoss {
            total: scalar(&loss.total)?,
            world: loss.world.as_ref().map(scalar).transpose()?,
            action: scalar(&loss.action)?,
        };
        if !l.total.is_finite() || !grad_norm.is_finite() {
            return Err(TrainerError::Run(format!("loss {} / gradient norm {grad_norm} is not finite at step {step}; lower --lr", l.total)));
        }
        opt.step(&grads, lr)?;
        let done = step + 1;
        if let Some(avg) = &mut average {
            avg.update(done)?;
        }
        window_samples += picks.len();
        first_loss.get_or_insert(l.total);
        smoothed_loss = Some(smoothed_loss.map_or(l.total, |e| 0.95 * e + 0.05 * l.total));
        // Step 1 always: the run's first loss is in the log, so a resumed run
        // reports the same first_loss as an uninterrupted one.
        if done == 1 || done % rc.log_every.max(1) == 0 || done == rc.steps {
            let rate = window_samples as f64 / window_t.elapsed().as_secs_f64().max(1e-9);
            last_rate = Some(rate);
            let entry = LogEntry { step: done, loss: l.total, loss_world: l.world, loss_action: l.action, lr, grad_norm, samples_per_s: rate, elapsed_s: t0.elapsed().as_secs_f64() };
            report::append_log(&log_path, &entry)?;
            log.push(entry);
            window_t = Instant::now();
            window_samples = 0;
            bar.set_message(format!("loss {:.4} (smoothed {:.4}) lr {lr:.2e} {rate:.1} samples/s", l.total, smoothed_loss.unwrap_or(l.total)));
        }
        bar.set_position(done);
        if rc.halt_after_step == Some(done) {
            bar.abandon();
            return Ok((None, RunSummary { step: done, halted: true, model_dir: None, first_loss, last_loss: Some(l.total), samples_per_s: last_rate, validation: None }));
        }
        if done % rc.checkpoint_every.max(1) == 0 || done == rc.steps {
            save(done, &policy, &opt, &sampler, average.as_ref())?;
        }
    }
    bar.finish();
    if let Some(avg) = &average {
        // What is validated and shipped from here on.
        avg.copy_into_vars()?;
    }
    let last_loss = log.last().map(|e| e.loss);
    eprintln!("[d] trained {} steps: loss {:?} -> {:?}", rc.steps, first_loss, last_loss);
    let summary = RunSummary { step: rc.steps, halted: false, model_dir: None, first_loss, last_loss, samples_per_s: last_rate, validation: None };
    Ok((Some((policy, log)), summary))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A weights file whose second tensor has the wrong shape is refused
    /// as corrupt, and the first variable keeps its value: nothing is set
    /// before every tensor has been checked.
    #[test]
    fn a_refused_weights_file_leaves_the_model_as_it_was() {
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let a = varmap.get((2,), "a", candle_nn::Init::Const(1.0), DType::F32, &device).unwrap();
        varmap.get((3,), "b", candle_nn::Init::Const(1.0), DType::F32, &device).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        let saved = HashMap::from([
            ("a".to_string(), Tensor::new(&[5f32, 6.], &device).unwrap()),
            ("b".to_string(), Tensor::new(&[5f32, 6.], &device).unwrap()),
        ]);
        candle_core::safetensors::save(&saved, &path).unwrap();
        match load_into_varmap(&varmap, &path, &device) {
            Err(TrainerError::CorruptCheckpoint { reason, .. }) => assert!(reason.contains("tensor b has shape [2]"), "{reason}"),
            other => panic!("expected a corrupt-checkpoint refusal, got {other:?}"),
        }
        assert_eq!(a.to_vec1::<f32>().unwrap(), vec![1., 1.], "the refused file changed a variable");
        let good = HashMap::from([
            ("a".to_string(), Tensor::new(&[5f32, 6.], &device).unwrap()),
            ("b".to_string(), Tensor::new(&[7f32, 8., 9.], &device).unwrap()),
        ]);
        candle_core::safetensors::save(&good, &path).unwrap();
        load_into_varmap(&varmap, &path, &device).unwrap();
        assert_eq!(a.to_vec1::<f32>().unwrap(), vec![5., 6.]);
    }
}
