//! `trainer`: fits the tokenizer, the frame VAE and WorldFly on a
//! `sim-client datagen` dataset and writes a model directory.
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use worldfly_model::flow::ActionPrediction;
use worldfly_model::text::TokenizerModel;
use worldfly_model::transformer::Variant;
use worldfly_trainer::pipeline::{self, PresetDefaults, RunConfig};

/// Train WorldFly (or its baselines) on a sim-client dataset.
///
/// Stages, each skipped when its output exists in the work directory:
/// (a) tokenizer, (b) frame VAE (prints reconstruction PSNR), (c) latent
/// cache, (d) flow-matching training with AdamW (warm-up + cosine, global-norm
/// clipping) and checkpoints. The model directory (config.json,
/// model.safetensors, vae.safetensors, tokenizer.json, training_log.jsonl,
/// loss_curve.png, validation.json) appears only when complete.
///
/// Devices: `--device cpu` (default) or `--device cuda:N`; CUDA needs a build
/// with `cargo build --release -p worldfly-trainer --features cuda` (nvcc and
/// the CUDA libraries at build time).
#[derive(Debug, Parser)]
#[command(name = "trainer", version, about, long_about)]
struct Args {
    /// Training dataset directory (`sim-client datagen --split train --out DIR`).
    #[arg(long, env = "WORLDFLY_DATA")]
    data: PathBuf,
    /// More training data, trained on together with --data (repeatable):
    /// e.g. takeover episodes (`sim-client takeover --out DIR`), whose
    /// samples start where the expert took over. The tokenizer and the VAE
    /// are fitted on --data alone.
    #[arg(long, value_name = "DIR")]
    extra_data: Vec<PathBuf>,
    /// Model preset: tiny (tests), small (bundled default, CPU-sized),
    /// medium (small made wider: D_world 256, D_act 256, same frames), paper
    /// (refused for now: its LTX-Video codec cannot be fitted by this
    /// trainer yet; `worldfly-model params --preset paper` sizes it).
    #[arg(long, default_value = "small", value_parser = ["tiny", "small", "medium", "paper"])]
    preset: String,
    /// worldfly (full), no-coupling (the paper's "w/o DB"), action-only (Pi-0-UAV-like).
    #[arg(long, default_value = "worldfly", value_parser = ["worldfly", "no-coupling", "action-only"])]
    variant: String,
    /// Model directory to write (must not exist yet, checked before any
    /// stage; written atomically at the end).
    #[arg(long)]
    out: PathBuf,
    /// Stage outputs, latent caches, checkpoints and the log [default: <out>.work].
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Optimisation steps [preset: tiny 40, small 600, paper 40000].
    #[arg(long)]
    steps: Option<u64>,
    /// Samples per step [preset: tiny 8, small 16, paper 128].
    #[arg(long)]
    batch_size: Option<usize>,
    /// Peak learning rate [preset: tiny 3e-3, small 5e-4, paper 3e-5].
    #[arg(long)]
    lr: Option<f64>,
    /// Linear warm-up steps, at most --steps [preset: tiny 4, small 30, paper 1000].
    #[arg(long)]
    warmup_steps: Option<u64>,
    /// Floor of the cosine decay, as a fraction of the peak lr.
    #[arg(long, default_value_t = 0.1)]
    min_lr_ratio: f64,
    /// AdamW decoupled weight decay (matrices only).
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Global gradient-norm clip (0 disables).
    #[arg(long, default_value_t = 1.0)]
    clip_norm: f64,
    /// Seed of everything random (init, shuffling, noise, VAE, validation).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue stage (d) from the newest checkpoint in the work directory.
    #[arg(long)]
    resume: bool,
    /// cpu or cuda:N (cuda needs the `cuda` feature).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Checkpoint every N steps (and at the end) [preset: tiny 10, small 50, paper 1000].
    #[arg(long)]
    checkpoint_every: Option<u64>,
    /// Checkpoints kept.
    #[arg(long, default_value_t = 2)]
    keep_checkpoints: usize,
    /// Log (JSONL + progress bar) every N steps [preset: tiny 1, small 10, paper 50].
    #[arg(long)]
    log_every: Option<u64>,
    /// Tokenizer model of stage (a): bpe, or unigram to reproduce models
    /// trained before 16 Dec (the bundled worldfly-small).
    #[arg(long, default_value = "bpe")]
    tokenizer: String,
    /// VAE fitting steps [preset: tiny 30, small 250].
    #[arg(long)]
    vae_steps: Option<u64>,
    /// VAE batch size [preset: tiny 8, small 8].
    #[arg(long)]
    vae_batch_size: Option<usize>,
    /// VAE learning rate [preset: tiny 2e-3, small 1e-3].
    #[arg(long)]
    vae_lr: Option<f64>,
    /// TEST-EASY dataset for the validation report (`sim-client datagen --split easy`).
    #[arg(long)]
    val_easy: Option<PathBuf>,
    /// TEST-HARD dataset for the validation report.
    #[arg(long)]
    val_hard: Option<PathBuf>,
    /// Samples evaluated per validation set.
    #[arg(long, default_value_t = 64)]
    val_samples: usize,
    /// Euler steps used when sampling plans for validation.
    #[arg(long, default_value_t = 10)]
    val_denoise_steps: usize,
    /// Fraction of training episodes held out for the held-out flow loss, in [0, 1).
    #[arg(long, default_value_t = 0.05)]
    holdout_fraction: f64,
    /// Plain progress lines (one per tenth of each stage, on stderr) instead of
    /// progress bars, also on a terminal (without a terminal they are the default).
    #[arg(long)]
    no_progress: bool,
    /// Threads per CPU matmul, 0 = one per core (sets RAYON_NUM_THREADS).
    /// One is faster for the small preset on 2 cores (a training step of 8:
    /// 1.2 s vs 1.5 s idle; 4.9 vs 2.0 samples/s with a second trainer
    /// beside it) and leaves a core for a second trainer.
    #[arg(long, env = "RAYON_NUM_THREADS", default_value_t = 1)]
    matmul_threads: usize,
    /// With --resume: validate the newest checkpoint and write it as the
    /// model directory --out, without training further (to evaluate a run
    /// before it ends; the other flags must match the run's, as for
    /// --resume). Only reads the work directory, so the run may go on beside
    /// it. validation.json and trainer.json record the checkpoint's step.
    #[arg(long)]
    export_checkpoint: bool,
    /// Weight lambda of the action loss in L = L_W + lambda L_A [default:
    /// the preset's, 1 as in the paper]. Only WorldFly and no-coupling have
    /// an L_W; for action-only it just scales the loss.
    #[arg(long)]
    lambda_action: Option<f64>,
    /// Draw the flow time tau of each training sample from Beta(A, 1)
    /// instead of U[0, 1]: more updates near pure noise, where the action
    /// has to come from the instruction and frames (the paper does not say
    /// how tau is drawn; pi-0 leans to the noisy end too). Recorded in
    /// config.json and the checkpoints [default: uniform].
    #[arg(long, value_name = "A")]
    tau_beta: Option<f64>,
    /// What the action head predicts: `velocity` (eps - x, the paper's
    /// objective) or `x0` (the clean action, sampled through the same
    /// straight path; learns the primitive from far fewer samples on the
    /// policy probe MLP, not so far in the transformer). Recorded in
    /// config.json and the checkpoints; the server reads it [default:
    /// velocity].
    #[arg(long, value_name = "velocity|x0")]
    action_prediction: Option<ActionPrediction>,
    /// Add the mean-pooled instruction encoding to the flow-time embedding
    /// that every adaLN of both branches reads (SD3 / FLUX style), beside
    /// the paper's cross-attention: a direct path from the whole instruction
    /// to the action expert. Recorded in config.json and the checkpoints;
    /// the server reads it [default: off, the paper's model].
    #[arg(long)]
    pooled_text: bool,
    /// Add a linear map of the whole flattened history (the L_h clean
    /// latents) to the same adaLN conditioning: a global view of the
    /// frames, which shows the motion between them at once (Diffusion
    /// Policy's FiLM observation conditioning), beside the paper's patch
    /// tokens. Recorded in config.json and the checkpoints; the server
    /// reads it [default: off, the paper's model].
    #[arg(long)]
    history_conditioning: bool,
    /// Add the UAV's odometry (distance flown and yaw turned since the
    /// episode started, from the episodes' `pos` / `yaw`) to the same adaLN
    /// conditioning through a sinusoid + MLP, as tau enters: the progress
    /// along the instruction ("about 175 meters") that three frames cannot
    /// show. Every Plan to the served model must then carry odometry
    /// (sim-client sends it). Recorded in config.json and the checkpoints
    /// [default: off, the paper's model].
    #[arg(long)]
    odometry_conditioning: bool,
    /// With --odometry-conditioning, add the distance flown since the last
    /// turn (the current straight leg) as a third odometry feature: the
    /// instructions give each leg's length ("head straight on for about 175
    /// meters, then ..."), which the distance since the start shows only
    /// summed over the legs before. Every Plan's odometry must then carry
    /// `leg_distance_m` (sim-client sends it). Recorded in config.json and
    /// the checkpoints [default: off; not in the paper].
    #[arg(long, requires = "odometry_conditioning")]
    odometry_leg: bool,
    /// Start training from this trained model directory's weights instead
    /// of fresh ones (fine-tuning, e.g. a DAgger round: `--extra-data` from
    /// `sim-client takeover`, a lower --lr); optimizer and schedule start
    /// afresh. It must be the same model (preset, variant, conditionings)
    /// with the work directory's tokenizer and VAE.
    #[arg(long, value_name = "MODEL_DIR")]
    init_from: Option<PathBuf>,
    /// Validate, export and ship an exponential moving average of the
    /// weights with this decay (e.g. 0.999: about the last 1,000 updates;
    /// warmed up as min(D, (1 + n) / (10 + n))) instead of the last
    /// iterate, as diffusion policies are usually sampled. Training itself
    /// is unchanged; the average is checkpointed, and a resume with another
    /// setting is refused [default: off, the last iterate; not in the paper].
    #[arg(long, value_name = "D")]
    ema_decay: Option<f64>,
    /// Repeat every training sample at a decision onset (the expert's first
    /// step of a turn, or its stop) K times per epoch, so that the rare
    /// steps where the expert decides weigh more: the policies fail by
    /// flying on where the expert turns. 1 = every sample once. Recorded;
    /// a resume with another K is refused [not in the paper].
    #[arg(long, value_name = "K", default_value_t = 1)]
    onset_oversample: u32,
    /// Testing aid: stop abruptly after this many updates (no checkpoint, no
    /// model directory), as a kill -9 would.
    #[arg(long, hide = true)]
    halt_after_step: Option<u64>,
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    // Before any other thread exists: it sets an environment variable.
    worldfly_model::preprocess::pin_cpu_threads(a.matmul_threads);
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let d = PresetDefaults::for_preset(&a.preset)?;
    let variant: Variant = a.variant.parse()?;
    let tokenizer: TokenizerModel = a.tokenizer.parse()?;
    let rc = RunConfig {
        work_dir: a.work_dir.clone().unwrap_or_else(|| pipeline::default_work_dir(&a.out)),
        data: a.data,
        extra_data: a.extra_data,
        preset: a.preset,
        variant,
        out: a.out,
        steps: a.steps.unwrap_or(d.steps),
        batch_size: a.batch_size.unwrap_or(d.batch_size),
        lr: a.lr.unwrap_or(d.lr),
        warmup_steps: a.warmup_steps.unwrap_or(d.warmup_steps),
        min_lr_ratio: a.min_lr_ratio,
        weight_decay: a.weight_decay,
        clip_norm: a.clip_norm,
        seed: a.seed,
        resume: a.resume,
        checkpoint_every: a.checkpoint_every.unwrap_or(d.checkpoint_every),
        keep_checkpoints: a.keep_checkpoints,
        log_every: a.log_every.unwrap_or(d.log_every),
        tokenizer,
        vae_steps: a.vae_steps.unwrap_or(d.vae_steps),
        vae_batch_size: a.vae_batch_size.unwrap_or(d.vae_batch_size),
        vae_lr: a.vae_lr.unwrap_or(d.vae_lr),
        val_easy: a.val_easy,
        val_hard: a.val_hard,
        val_samples: a.val_samples,
        val_denoise_steps: a.val_denoise_steps,
        holdout_fraction: a.holdout_fraction,
        export_checkpoint: a.export_checkpoint,
        lambda_action: a.lambda_action,
        tau_beta: a.tau_beta,
        action_prediction: a.action_prediction,
        pooled_text: a.pooled_text,
        history_conditioning: a.history_conditioning,
        odometry_conditioning: a.odometry_conditioning,
        odometry_leg: a.odometry_leg,
        init_from: a.init_from,
        ema_decay: a.ema_decay,
        onset_oversample: a.onset_oversample,
        halt_after_step: a.halt_after_step,
        progress: !a.no_progress,
    };
    let device = pipeline::parse_device(&a.device)?;
    let summary = pipeline::run(&rc, &device).context("training failed")?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
