//! A run's settings, checked before any stage runs.
//!
//! A bad value found only when the stage that reads it starts costs what ran
//! before it: stage (d)'s schedule is read after the tokenizer, the VAE fit
//! and the latent cache (up to an hour on a fresh work directory), and
//! `--out` is written after training and validation (the whole run). So
//! everything that can be judged from the settings alone is judged here,
//! first, and the error names the flag and the problem.

use std::path::Path;

use worldfly_model::checkpoint::CONFIG_FILE;

use crate::error::{Result, TrainerError};
use crate::pipeline::RunConfig;

/// Checks every setting of `rc` that needs no stage output.
pub fn check(rc: &RunConfig) -> Result<()> {
    rc.schedule().validate()?;
    if rc.warmup_steps > rc.steps {
        return Err(TrainerError::config(
            "warmup_steps",
            format!("{} exceeds --steps {}: the learning rate would never reach its peak nor decay; lower --warmup-steps", rc.warmup_steps, rc.steps),
        ));
    }
    at_least_one("batch_size", rc.batch_size as u64)?;
    at_least_one("vae_steps", rc.vae_steps)?;
    at_least_one("vae_batch_size", rc.vae_batch_size as u64)?;
    if !(rc.vae_lr.is_finite() && rc.vae_lr > 0.0) {
        return Err(TrainerError::config("vae_lr", format!("must be positive, got {}", rc.vae_lr)));
    }
    if !(rc.weight_decay.is_finite() && rc.weight_decay >= 0.0) {
        return Err(TrainerError::config("weight_decay", format!("must be 0 or more, got {}", rc.weight_decay)));
    }
    if !(rc.clip_norm.is_finite() && rc.clip_norm >= 0.0) {
        return Err(TrainerError::config("clip_norm", format!("must be 0 (no clipping) or more, got {}", rc.clip_norm)));
    }
    if !(0.0..1.0).contains(&rc.holdout_fraction) {
        return Err(TrainerError::config(
            "holdout_fraction",
            format!("must be in [0, 1) (a fraction: 0.05 holds out 5 % of the episodes), got {}", rc.holdout_fraction),
        ));
    }
    if let Some(d) = rc.ema_decay {
        crate::ema::validate_decay(d)?;
    }
    if !(1..=100).contains(&rc.onset_oversample) {
        return Err(TrainerError::config(
            "onset_oversample",
            format!("must be from 1 (every sample once) to 100 (each decision onset 100 times), got {}", rc.onset_oversample),
        ));
    }
    check_out_path(&rc.out, &rc.work_dir)
}

fn at_least_one(field: &'static str, value: u64) -> Result<()> {
    if value == 0 {
        return Err(TrainerError::config(field, "must be at least 1"));
    }
    Ok(())
}

/// `--out` is written once, complete, by renaming a finished temporary onto
/// it, so it must not be an existing directory that holds no model (a
/// complete model directory is [`crate::existing`]'s to judge), nor the work
/// directory.
fn check_out_path(out: &Path, work_dir: &Path) -> Result<()> {
    let same = out == work_dir || matches!((out.canonicalize(), work_dir.canonicalize()), (Ok(a), Ok(b)) if a == b);
    if same {
        return Err(TrainerError::config("out", format!("{} is the work directory too; give --out and --work-dir different paths", out.display())));
    }
    if out.exists() && !out.join(CONFIG_FILE).is_file() {
        return Err(TrainerError::config(
            "out",
            format!(
                "{} exists but holds no model directory (no {CONFIG_FILE}); the trainer writes --out only when the model is complete and never into an existing directory: remove it or choose another --out",
                out.display()
            ),
        ));
    }
    Ok(())
}
