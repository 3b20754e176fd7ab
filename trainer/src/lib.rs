//! `worldfly-trainer`: fits the tokenizer, the frame VAE and the WorldFly
//! policy on datasets written by `sim-client datagen`, and writes model
//! directories the server loads (issue 5).
//!
//! * [`data`]: dataset index, the paper's samples, deterministic batches.
//! * [`cache`]: the latent cache (stage c).
//! * [`optim`]: AdamW with exportable state, global-norm clipping, schedule.
//! * [`ema`]: the exponential moving average of the weights (`--ema-decay`).
//! * [`checkpoint`]: atomic checkpoints with SHA-256 manifests.
//! * [`init`]: seeded parameter initialisation.
//! * [`atomic`]: crash-safe file and directory writes.
//! * [`preflight`]: a run's settings, checked before any stage runs.
//! * [`existing`]: an `--out` that already holds a model (the same run, or refused).
//! * [`report`]: JSONL log and loss-curve PNG.
//! * [`settings_diff`]: which settings differ between two records, with both values.
//! * [`synthetic`]: a synthetic dataset in the datagen layout (tests, benchmarks).
//! * [`pipeline`]: the stages, the training loop, the model directory.
//! * [`progress`]: a stage's progress bar on a terminal, or plain lines with
//!   `--no-progress` or when stderr is not a terminal (a log file).
//! * [`validation`]: the validation report (`validation.json`).

pub mod atomic;
pub mod cache;
pub mod checkpoint;
pub mod data;
pub mod ema;
pub mod error;
pub mod existing;
pub mod init;
pub mod optim;
pub mod pipeline;
pub mod preflight;
pub mod progress;
pub mod report;
pub mod settings_diff;
pub mod synthetic;
pub mod validation;

pub use error::{Result, TrainerError};
