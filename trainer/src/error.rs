//! The trainer library's typed error. Every variant names the file, field or
//! step involved, so a failed multi-hour run says exactly what to fix.

use std::path::PathBuf;

/// Everything that can go wrong in a training stage.
#[derive(Debug, thiserror::Error)]
pub enum TrainerError {
    /// Reading or writing a file or directory failed.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A JSON file could not be parsed or written.
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    /// The dataset directory does not look like `sim-client datagen` output.
    #[error("dataset {path}: {reason}")]
    Dataset { path: PathBuf, reason: String },

    /// A frame could not be decoded.
    #[error("frame {path}: {reason}")]
    Image { path: PathBuf, reason: String },

    /// A checkpoint is missing a file, truncated or fails its SHA-256 check.
    /// Never loaded: the message says which file and what to do.
    #[error("checkpoint {path} is corrupt or incomplete: {reason}")]
    CorruptCheckpoint { path: PathBuf, reason: String },

    /// A cached artefact (latent cache, stage output) is unusable.
    #[error("{path}: {reason}")]
    Artefact { path: PathBuf, reason: String },

    /// A command-line or config value is out of range or inconsistent.
    #[error("invalid `{field}`: {reason}")]
    Config { field: &'static str, reason: String },

    /// The run cannot continue (non-finite loss, existing state without `--resume`, ...).
    #[error("{0}")]
    Run(String),

    /// Writing the loss-curve plot failed.
    #[error("plot {path}: {reason}")]
    Plot { path: PathBuf, reason: String },

    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),

    /// The model library refused a config or a file.
    #[error("model: {0}")]
    Model(#[from] worldfly_model::ModelError),

    /// The tokenizer or text encoder failed.
    #[error("text encoder: {0}")]
    Text(#[from] worldfly_model::text::TextError),
}

impl TrainerError {
    /// Shorthand for [`TrainerError::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TrainerError::Io { path: path.into(), source }
    }

    /// Shorthand for [`TrainerError::Dataset`].
    pub fn dataset(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        TrainerError::Dataset { path: path.into(), reason: reason.into() }
    }

    /// Shorthand for [`TrainerError::Config`].
    pub fn config(field: &'static str, reason: impl Into<String>) -> Self {
        TrainerError::Config { field, reason: reason.into() }
    }

    /// Shorthand for [`TrainerError::CorruptCheckpoint`].
    pub fn corrupt(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        TrainerError::CorruptCheckpoint { path: path.into(), reason: reason.into() }
    }

    /// Shorthand for [`TrainerError::Artefact`].
    pub fn artefact(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        TrainerError::Artefact { path: path.into(), reason: reason.into() }
    }
}

/// Result with [`TrainerError`].
pub type Result<T, E = TrainerError> = std::result::Result<T, E>;
