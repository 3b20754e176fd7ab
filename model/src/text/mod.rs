//! Language encoding (paper, "Language Encoding"): instruction -> T5 token features.
//!
//! - [`tokenizer`]: `tokenizer.json` handling, T5 conventions (EOS, `<pad>`), training a
//!   small tokenizer on the instruction corpus, batch padding.
//! - [`t5`]: a trainable T5 encoder with a padding mask that loads Hugging Face
//!   checkpoints (T5 v1.0 and v1.1, e.g. the v1.1 XXL encoder the paper uses).
//!
//! Parity with transformers is proven by `tests/t5_parity.rs` against a fixture made by
//! `scripts/make_t5_fixture.py`.

pub mod t5;
pub mod tokenizer;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;

pub use t5::{FeedForwardProj, T5Config, T5TextEncoder};
pub use tokenizer::{pad_batch, InstructionTokenizer, TokenizedInstruction, TokenizerModel};

/// Errors of the text encoder and tokenizer, each naming the file or field at fault.
#[derive(Debug, thiserror::Error)]
pub enum TextError {
    #[error("{field} is empty")]
    EmptyInput { field: &'static str },
    #[error("invalid {field}: {message}")]
    InvalidArgument {
        field: &'static str,
        message: String,
    },
    #[error("tokenizer {source_name} has no special token {token:?}")]
    MissingSpecialToken {
        token: &'static str,
        source_name: String,
    },
    #[error("tokenizer file {path}: {message}")]
    Tokenizer { path: PathBuf, message: String },
    #[error("tokenising failed: {0}")]
    Encode(String),
    #[error("training the tokenizer failed: {0}")]
    Train(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("config {path}: {source}")]
    Config {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error(
        "tokenizer has {tokenizer} ids but the encoder's vocab_size is {encoder} (from {path})"
    )]
    VocabMismatch {
        tokenizer: usize,
        encoder: usize,
        path: PathBuf,
    },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// A batch of instructions encoded for the policy: the features, the padding mask they
/// must be read with (text cross-attention keys at mask 0 must be ignored), and the
/// tokenisation (to report truncation).
#[derive(Debug, Clone)]
pub struct EncodedInstructions {
    /// `[B, L, d_model]` f32; rows at padded positions are meaningless.
    pub hidden: candle_core::Tensor,
    /// `[B, L]` f32, 1 for real tokens, 0 for padding.
    pub mask: candle_core::Tensor,
    pub tokenized: Vec<TokenizedInstruction>,
}

/// Tokenises (EOS appended, truncated to `max_tokens`), pads and encodes `texts` in one
/// batch on the encoder's device: the once-per-request text path of a plan.
pub fn encode_instructions(
    encoder: &T5TextEncoder,
    tokenizer: &InstructionTokenizer,
    texts: &[&str],
    max_tokens: usize,
) -> Result<EncodedInstructions, TextError> {
    let tokenized = texts
        .iter()
        .map(|t| tokenizer.encode(t, max_tokens))
        .collect::<Result<Vec<_>, _>>()?;
    let vocab = encoder.config().vocab_size;
    if let Some(bad) = tokenized
        .iter()
        .flat_map(|t| t.ids.iter())
        .find(|&&id| id as usize >= vocab)
    {
        return Err(TextError::InvalidArgument {
            field: "input_ids",
            message: format!("token id {bad} is outside the encoder's vocab_size {vocab}"),
        });
    }
    let (ids, mask) = pad_batch(&tokenized, tokenizer.pad_id(), encoder.device())?;
    let hidden = encoder.forward(&ids, &mask)?;
    Ok(EncodedInstructions {
        hidden,
        mask,
        tokenized,
    })
}

/// Reads a T5 `config.json` (HF field names; unknown fields ignored).
pub fn read_t5_config(path: &Path) -> Result<T5Config, TextError> {
    let bytes = std::fs::read(path).map_err(|source| TextError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|source| TextError::Config {
        path: path.to_path_buf(),
        source,
    })
}

/// The safetensors files of a checkpoint directory: `model.safetensors`, or the shards
/// listed by `model.safetensors.index.json` (large checkpoints such as T5 v1.1 XXL).
pub fn checkpoint_files(dir: &Path) -> Result<Vec<PathBuf>, TextError> {
    let single = dir.join("model.safetensors");
    if single.is_file() {
        return Ok(vec![single]);
    }
    let index = dir.join("model.safetensors.index.json");
    if !index.is_file() {
        return Err(TextError::Checkpoint {
            path: dir.to_path_buf(),
            message: "neither model.safetensors nor model.safetensors.index.json exists".into(),
        });
    }
    let bytes = std::fs::read(&index).map_err(|source| TextError::Io {
        path: index.clone(),
        source,
    })?;
    let json: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|source| TextError::Config {
            path: index.clone(),
            source,
        })?;
    let map = json
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| TextError::Checkpoint {
            path: index.clone(),
            message: "no weight_map object".into(),
        })?;
    let mut files: Vec<PathBuf> = map
        .values()
        .filter_map(|v| v.as_str())
        .map(|f| dir.join(f))
        .collect();
    files.sort();
    files.dedup();
    if let Some(missing) = files.iter().find(|f| !f.is_file()) {
        return Err(TextError::Checkpoint {
            path: missing.clone(),
            message: "shard listed in model.safetensors.index.json is missing".into(),
        });
    }
    Ok(files)
}

/// Loads a T5 checkpoint directory (`config.json`, `model.safetensors` or its sharded
/// index, `tokenizer.json`) with f32 weights. Extra tensors (a decoder, an LM head) are
/// ignored, so full `T5ForConditionalGeneration` checkpoints load too.
pub fn load_t5_dir(
    dir: &Path,
    device: &Device,
) -> Result<(T5TextEncoder, T5Config, InstructionTokenizer), TextError> {
    load_t5_dir_with_dtype(dir, device, DType::F32)
}

/// As [`load_t5_dir`], with the weights kept in `dtype` (BF16 halves the memory of the
/// XXL encoder; norms and the output stay f32). Avoid F16: T5 overflows in it.
pub fn load_t5_dir_with_dtype(
    dir: &Path,
    device: &Device,
    dtype: DType,
) -> Result<(T5TextEncoder, T5Config, InstructionTokenizer), TextError> {
    let cfg = read_t5_config(&dir.join("config.json"))?;
    let tokenizer = InstructionTokenizer::from_file(&dir.join("tokenizer.json"))?;
    if tokenizer.vocab_size() > cfg.vocab_size {
        return Err(TextError::VocabMismatch {
            tokenizer: tokenizer.vocab_size(),
            encoder: cfg.vocab_size,
            path: dir.join("config.json"),
        });
    }
    let files = checkpoint_files(dir)?;
    // SAFETY: the files are memory-mapped read-only; as everywhere with mmap, they must
    // not be truncated or rewritten while the model is alive.
    let vb =
        unsafe { VarBuilder::from_mmaped_safetensors(&files, dtype, device) }.map_err(|e| {
            TextError::Checkpoint {
                path: dir.to_path_buf(),
                message: e.to_string(),
            }
        })?;
    let encoder = T5TextEncoder::new(&cfg, vb).map_err(|e| TextError::Checkpoint {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok((encoder, cfg, tokenizer))
}
