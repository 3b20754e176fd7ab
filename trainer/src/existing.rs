//! An `--out` that already holds a complete model directory.
//!
//! Rerunning a finished command must be cheap and safe (a reproduction script
//! is run twice, a session restarts), so the trainer does nothing when `--out`
//! holds the model that this very run would write. But a directory trained
//! with other settings (another seed, another `--init-from`, more steps) must
//! not be taken for this run's result: that silently skipped the last line of
//! a rebuild once. So the directory's `trainer.json` record is compared with
//! the run, field by field, and any difference is refused, naming the fields.
//!
//! Fields that only say where files go or how the run is shown
//! ([`NOT_MODEL_DEFINING`]) are not compared; path-valued fields compare equal
//! when both spellings resolve to the same existing path
//! ([`crate::settings_diff`]).

use serde_json::Value;
use worldfly_model::checkpoint::CONFIG_FILE;

use crate::atomic;
use crate::error::{Result, TrainerError};
use crate::pipeline::RunConfig;
use crate::settings_diff::differing_fields;

/// The record of how a model directory was trained (written last, inside the
/// atomic directory write, with the run's settings and a summary).
pub const RECORD_FILE: &str = "trainer.json";

/// `RunConfig` fields that do not change the weights written to `--out`.
pub const NOT_MODEL_DEFINING: &[&str] =
    &["out", "work_dir", "resume", "progress", "keep_checkpoints", "log_every", "checkpoint_every", "halt_after_step", "export_checkpoint"];

/// What `--out` holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutState {
    /// No model directory yet: train (or export).
    Empty,
    /// The model this run would write, complete: nothing to do.
    SameRun,
}

/// Checks `rc.out`: empty, or complete and trained by this run's settings.
/// Anything else (a model of other settings, an export, a model with no
/// record) is a [`TrainerError::Config`] on `out` that says what differs.
pub fn check_out(rc: &RunConfig) -> Result<OutState> {
    if !rc.out.join(CONFIG_FILE).is_file() {
        return Ok(OutState::Empty);
    }
    let refuse = |what: String| {
        TrainerError::config(
            "out",
            format!("{} already holds a complete model directory, {what}; choose another --out, or move the directory aside to train it again", rc.out.display()),
        )
    };
    if rc.export_checkpoint {
        return Err(refuse("and an export writes a new one".into()));
    }
    let record_path = rc.out.join(RECORD_FILE);
    if !record_path.is_file() {
        return Err(refuse(format!("with no {RECORD_FILE} saying how it was trained, so it can be neither skipped nor replaced")));
    }
    let record: Value = atomic::read_json(&record_path)?;
    let recorded: RunConfig = serde_json::from_value(record.get("run").cloned().unwrap_or(Value::Null))
        .map_err(|source| TrainerError::Json { path: record_path.clone(), source })?;
    let mut differences = differing_fields(&recorded, rc, NOT_MODEL_DEFINING);
    let trained_steps = record.pointer("/summary/steps").and_then(Value::as_u64);
    if let Some(trained) = trained_steps.filter(|&s| s != rc.steps && recorded.steps == rc.steps) {
        differences.push(format!("steps: it holds the weights of step {trained} (an --export-checkpoint), this run trains to {}", rc.steps));
    }
    if differences.is_empty() {
        Ok(OutState::SameRun)
    } else {
        Err(refuse(format!("trained with other settings ({})", differences.join("; "))))
    }
}
