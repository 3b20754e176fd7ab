//! The crate's typed error for the model core (config, transformer, flow, plan, checkpoints).

use std::path::PathBuf;

/// Everything that can go wrong building, loading or running a WorldFly model.
/// Every variant names the field or file involved so a server can answer with
/// a precise message.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A config value is out of range or inconsistent with another one.
    #[error("invalid config field `{field}`: {reason}")]
    Config { field: &'static str, reason: String },

    /// A file of a model directory could not be read, parsed or written.
    #[error("model file {path}: {reason}")]
    File { path: PathBuf, reason: String },

    /// A request handed to [`crate::plan::WorldFly::plan`] is malformed.
    #[error("invalid plan input `{field}`: {reason}")]
    Input { field: &'static str, reason: String },

    /// A tensor operation failed (shape mismatch, device error, ...).
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    /// Shorthand for a [`ModelError::Config`].
    pub fn config(field: &'static str, reason: impl Into<String>) -> Self {
        ModelError::Config { field, reason: reason.into() }
    }

    /// Shorthand for a [`ModelError::Input`].
    pub fn input(field: &'static str, reason: impl Into<String>) -> Self {
        ModelError::Input { field, reason: reason.into() }
    }

    /// Shorthand for a [`ModelError::File`].
    pub fn file(path: impl Into<PathBuf>, reason: impl std::fmt::Display) -> Self {
        ModelError::File { path: path.into(), reason: reason.to_string() }
    }
}

/// Result with [`ModelError`].
pub type ModelResult<T> = Result<T, ModelError>;
