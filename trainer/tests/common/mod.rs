//! A tiny dataset in the `sim-client datagen` layout, made in the test itself:
//! `episodes.json` with OpenFly field names and one PNG per step.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use worldfly_model::transformer::Variant;
use worldfly_trainer::pipeline::{PresetDefaults, RunConfig};

/// Writes a synthetic dataset in the datagen layout (48x48 PNGs, resized to
/// the tiny preset's 32x32 by the trainer).
pub fn make_dataset(dir: &Path, episodes: usize, steps: usize) {
    worldfly_trainer::synthetic::write_dataset(dir, "train", episodes, steps, 48).expect("synthetic dataset");
}

/// A tiny-preset run config writing to `root/model` with work dir `root/work`.
pub fn tiny_run(data: &Path, root: &Path, steps: u64) -> RunConfig {
    let d = PresetDefaults::for_preset("tiny").expect("tiny preset");
    RunConfig {
        data: data.to_path_buf(),
        extra_data: Vec::new(),
        preset: "tiny".into(),
        variant: Variant::WorldFly,
        out: root.join("model"),
        work_dir: root.join("work"),
        steps,
        batch_size: d.batch_size,
        lr: d.lr,
        warmup_steps: d.warmup_steps,
        min_lr_ratio: 0.1,
        weight_decay: 0.01,
        clip_norm: 1.0,
        seed: 7,
        resume: false,
        checkpoint_every: 5,
        keep_checkpoints: 2,
        log_every: 1,
        tokenizer: Default::default(),
        vae_steps: d.vae_steps,
        vae_batch_size: d.vae_batch_size,
        vae_lr: d.vae_lr,
        val_easy: None,
        val_hard: None,
        val_samples: 8,
        val_denoise_steps: 4,
        holdout_fraction: 0.2,
        export_checkpoint: false,
        lambda_action: None,
        tau_beta: None,
        action_prediction: None,
        pooled_text: false,
        history_conditioning: false,
        odometry_conditioning: false,
        odometry_leg: false,
        init_from: None,
        ema_decay: None,
        onset_oversample: 1,
        halt_after_step: None,
        progress: false,
    }
}

/// Copies the stage (a)-(c) outputs of one work dir into another, so a test
/// run skips them (and proves that skipping works).
pub fn copy_stages(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    copy_dir(from, to, &["tokenizer.json", "vae", "latents"]);
}

fn copy_dir(from: &Path, to: &Path, only: &[&str]) {
    for entry in std::fs::read_dir(from).expect("read_dir").flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !only.is_empty() && !only.contains(&name.as_str()) {
            continue;
        }
        let dst: PathBuf = to.join(&name);
        if entry.path().is_dir() {
            std::fs::create_dir_all(&dst).expect("mkdir");
            copy_dir(&entry.path(), &dst, &[]);
        } else {
            std::fs::copy(entry.path(), &dst).expect("copy");
        }
    }
}
