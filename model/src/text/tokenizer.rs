//! Instruction tokenizer over Hugging Face `tokenizers` (`tokenizer.json`).
//!
//! T5 convention throughout: ids end with the EOS `</s>`; padding uses `<pad>`. Special
//! tokens are appended here rather than by the tokenizer's post-processor, so a real T5
//! `tokenizer.json` (whose template also appends `</s>`) and one trained by
//! [`InstructionTokenizer::train`] give the same layout, and truncation can keep the EOS.

use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use tokenizers::models::bpe::{BpeTrainer, BPE};
use tokenizers::models::unigram::{Unigram, UnigramTrainer};
use tokenizers::models::TrainerWrapper;
use tokenizers::normalizers::{replace::ReplacePattern, Replace, Sequence, Strip, NFKC};
use tokenizers::pre_tokenizers::metaspace::{Metaspace, PrependScheme};
use tokenizers::pre_tokenizers::punctuation::Punctuation;
use tokenizers::pre_tokenizers::sequence::Sequence as PreSequence;
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::{AddedToken, Tokenizer};

use super::TextError;

/// Padding piece; id 0 in a trained tokenizer, as in T5.
pub const PAD_TOKEN: &str = "<pad>";
/// End-of-sequence piece; id 1 in a trained tokenizer, as in T5.
pub const EOS_TOKEN: &str = "</s>";
/// Unknown piece; id 2 in a trained tokenizer, as in T5.
pub const UNK_TOKEN: &str = "<unk>";

/// Which `tokenizers` model [`InstructionTokenizer::train_with`] fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TokenizerModel {
    /// Byte-pair merges by corpus frequency: the default (see
    /// [`InstructionTokenizer::train`] for why).
    #[default]
    Bpe,
    /// T5's Unigram model. Kept to reproduce models trained before 16 Dec
    /// (the bundled `worldfly-small`); on a templated corpus it keeps almost
    /// no whole words.
    Unigram,
}

impl std::str::FromStr for TokenizerModel {
    type Err = TextError;
    fn from_str(s: &str) -> Result<Self, TextError> {
        match s {
            "bpe" => Ok(Self::Bpe),
            "unigram" => Ok(Self::Unigram),
            other => Err(TextError::InvalidArgument { field: "tokenizer", message: format!("unknown model {other:?}: expected bpe or unigram") }),
        }
    }
}

impl std::fmt::Display for TokenizerModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Bpe => "bpe",
            Self::Unigram => "unigram",
        })
    }
}

/// One tokenised instruction, EOS included.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenizedInstruction {
    /// Token ids, ending with the EOS id; at most the requested `max_tokens` long.
    pub ids: Vec<u32>,
    /// Whether tokens were dropped to fit `max_tokens`.
    pub truncated: bool,
    /// Length before truncation, EOS included.
    pub original_len: usize,
}

/// A `tokenizer.json` with the ids of its T5 special tokens resolved once.
#[derive(Clone)]
pub struct InstructionTokenizer {
    inner: Tokenizer,
    pad_id: u32,
    eos_id: u32,
}

impl std::fmt::Debug for InstructionTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InstructionTokenizer")
            .field("vocab_size", &self.vocab_size())
            .field("pad_id", &self.pad_id)
            .field("eos_id", &self.eos_id)
            .finish()
    }
}

impl InstructionTokenizer {
    /// Wraps a loaded tokenizer; fails when `<pad>` or `</s>` is missing, naming `source`.
    pub fn from_tokenizer(inner: Tokenizer, source: &str) -> Result<Self, TextError> {
        let lookup = |token: &'static str| {
            inner
                .token_to_id(token)
                .ok_or_else(|| TextError::MissingSpecialToken {
                    token,
                    source_name: source.to_string(),
                })
        };
        let pad_id = lookup(PAD_TOKEN)?;
        let eos_id = lookup(EOS_TOKEN)?;
        Ok(Self {
            inner,
            pad_id,
            eos_id,
        })
    }

    /// Loads a `tokenizer.json`.
    pub fn from_file(path: &Path) -> Result<Self, TextError> {
        let inner = Tokenizer::from_file(path).map_err(|e| TextError::Tokenizer {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_tokenizer(inner, &path.display().to_string())
    }

    /// Tokenises `text` for the text encoder: pieces, then `</s>`.
    ///
    /// When the result is longer than `max_tokens` the tail pieces are dropped and the
    /// EOS is kept as the last id (the encoder was trained with an EOS at the end).
    pub fn encode(&self, text: &str, max_tokens: usize) -> Result<TokenizedInstruction, TextError> {
        if text.trim().is_empty() {
            return Err(TextError::EmptyInput {
                field: "instruction",
            });
        }
        if max_tokens < 2 {
            return Err(TextError::InvalidArgument {
                field: "max_tokens",
                message: format!("must be at least 2 (one piece and the EOS), got {max_tokens}"),
            });
        }
        let encoding = self
            .inner
            .encode(text, false)
            .map_err(|e| TextError::Encode(e.to_string()))?;
        let mut ids = encoding.get_ids().to_vec();
        if ids.is_empty() {
            return Err(TextError::EmptyInput {
                field: "instruction",
            });
        }
        let original_len = ids.len() + 1;
        let truncated = original_len > max_tokens;
        if truncated {
            ids.truncate(max_tokens - 1);
        }
        ids.push(self.eos_id);
        Ok(TokenizedInstruction {
            ids,
            truncated,
            original_len,
        })
    }

    /// Id of `<pad>`.
    pub fn pad_id(&self) -> u32 {
        self.pad_id
    }

    /// Id of `</s>`.
    pub fn eos_id(&self) -> u32 {
        self.eos_id
    }

    /// Vocabulary size including added (special) tokens: the minimum `vocab_size` of an
    /// encoder that consumes these ids.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// The wrapped `tokenizers` tokenizer (for decoding or inspection).
    pub fn inner(&self) -> &Tokenizer {
        &self.inner
    }

    /// Writes `tokenizer.json` atomically: a temporary file in the same directory,
    /// flushed to disk, then renamed, so a reader never sees half a file.
    pub fn save(&self, path: &Path) -> Result<(), TextError> {
        let json = self
            .inner
            .to_string(true)
            .map_err(|e| TextError::Tokenizer {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let file_name = path
            .file_name()
            .ok_or_else(|| TextError::InvalidArgument {
                field: "path",
                message: format!("{} has no file name", path.display()),
            })?
            .to_string_lossy()
            .into_owned();
        let tmp: PathBuf = path.with_file_name(format!(".{file_name}.tmp.{}", std::process::id()));
        let io_err = |p: &Path, source: std::io::Error| TextError::Io {
            path: p.to_path_buf(),
            source,
        };
        let write = || -> Result<(), TextError> {
            let mut f = std::fs::File::create(&tmp).map_err(|e| io_err(&tmp, e))?;
            f.write_all(json.as_bytes()).map_err(|e| io_err(&tmp, e))?;
            f.sync_all().map_err(|e| io_err(&tmp, e))?;
            std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
        };
        let result = write();
        if result.is_err() {
            // Best effort: do not leave the temporary behind.
            let _ = std::fs::remove_file(&tmp);
        }
        result
    }

    /// Trains a BPE tokenizer with T5's conventions on the instruction corpus.
    ///
    /// Pipeline: NFKC, runs of spaces collapsed, trimmed; Metaspace (`▁`) then
    /// punctuation split off; BPE merges up to `vocab_size` (specials included;
    /// a small corpus may yield fewer); `<pad>` = 0, `</s>` = 1, `<unk>` = 2.
    ///
    /// Why BPE and not T5's Unigram: `tokenizers`' Unigram trainer seeds its
    /// pieces from the *distinct* words of the corpus and drops pieces seen
    /// once there, so on a templated corpus (the simulator's ~200 distinct
    /// words) it kept no whole word that no other word contains: 265 pieces
    /// whatever `vocab_size` was asked, "crossing" as `c r o s s ing`, 97
    /// tokens per instruction on average (35 words), batches padded to ~158.
    /// BPE merges by corpus frequency: every frequent word is one token
    /// (about 1.1 tokens per word), an unseen word falls back to sub-words.
    /// BPE training is deterministic; the corpus is still fed in an order
    /// fixed by `seed`, and the same corpus and seed give the same
    /// `tokenizer.json` (tested).
    pub fn train(corpus: &[String], vocab_size: usize, seed: u64) -> Result<Self, TextError> {
        Self::train_with(TokenizerModel::Bpe, corpus, vocab_size, seed)
    }

    /// [`InstructionTokenizer::train`] with the model chosen. For
    /// [`TokenizerModel::Unigram`]: the same normaliser, Metaspace alone as
    /// the pre-tokenizer (as before 16 Dec), and since the Unigram EM in
    /// `tokenizers` iterates hash maps with random state, the trained pieces
    /// are canonicalised (sorted by score, ties by piece), so the same corpus
    /// and seed give the same `tokenizer.json` here too.
    pub fn train_with(model: TokenizerModel, corpus: &[String], vocab_size: usize, seed: u64) -> Result<Self, TextError> {
        if corpus.iter().all(|s| s.trim().is_empty()) {
            return Err(TextError::EmptyInput { field: "corpus" });
        }
        if vocab_size < 8 {
            return Err(TextError::InvalidArgument {
                field: "vocab_size",
                message: format!("must be at least 8, got {vocab_size}"),
            });
        }
        let train_err = |e: tokenizers::Error| TextError::Train(e.to_string());
        let mut tok = match model {
            TokenizerModel::Bpe => Tokenizer::new(BPE::builder().unk_token(UNK_TOKEN.to_string()).build().map_err(train_err)?),
            TokenizerModel::Unigram => Tokenizer::new(Unigram::default()),
        };
        let collapse =
            Replace::new(ReplacePattern::Regex(" {2,}".into()), " ").map_err(train_err)?;
        tok.with_normalizer(Some(Sequence::new(vec![
            NFKC.into(),
            collapse.into(),
            Strip::new(true, true).into(),
        ])))
        .map_err(train_err)?;
        let metaspace = Metaspace::new('▁', PrependScheme::Always, true);
        match model {
            TokenizerModel::Bpe => tok.with_pre_tokenizer(Some(PreSequence::new(vec![metaspace.into(), Punctuation::default().into()]))),
            TokenizerModel::Unigram => tok.with_pre_tokenizer(Some(metaspace)),
        };
        tok.with_decoder(Some(tokenizers::decoders::metaspace::Metaspace::new(
            '▁',
            PrependScheme::Always,
            true,
        )));
        let specials = [PAD_TOKEN, EOS_TOKEN, UNK_TOKEN]
            .iter()
            .map(|t| AddedToken::from(*t, true))
            .collect::<Vec<_>>();
        let mut trainer = match model {
            TokenizerModel::Bpe => TrainerWrapper::BpeTrainer(
                BpeTrainer::builder().show_progress(false).vocab_size(vocab_size).special_tokens(specials).build(),
            ),
            TokenizerModel::Unigram => TrainerWrapper::UnigramTrainer(
                UnigramTrainer::builder()
                    .show_progress(false)
                    .vocab_size(vocab_size as u32)
                    .special_tokens(specials)
                    .unk_token(Some(UNK_TOKEN.to_string()))
                    .build()
                    .map_err(|e| TextError::Train(e.to_string()))?,
            ),
        };
        let ordered = seeded_order(corpus, seed);
        tok.train(&mut trainer, ordered.into_iter())
            .map_err(train_err)?;
        if model == TokenizerModel::Unigram {
            canonicalise_unigram(&mut tok)?;
        }
        let template = TemplateProcessing::builder()
            .try_single(format!("$A {EOS_TOKEN}"))
            .and_then(|b| b.try_pair(format!("$A {EOS_TOKEN} $B {EOS_TOKEN}")))
            .map_err(|e| TextError::Train(e.to_string()))?
            .special_tokens(vec![(EOS_TOKEN, 1)])
            .build()
            .map_err(|e| TextError::Train(e.to_string()))?;
        tok.with_post_processor(Some(template));
        let out = Self::from_tokenizer(tok, "trained tokenizer")?;
        if out.pad_id != 0 || out.eos_id != 1 || out.inner.token_to_id(UNK_TOKEN) != Some(2) {
            return Err(TextError::Train(format!(
                "special token ids are pad={} eos={} unk={:?}, expected 0, 1, 2",
                out.pad_id,
                out.eos_id,
                out.inner.token_to_id(UNK_TOKEN)
            )));
        }
        Ok(out)
    }
}

/// Non-empty lines of the corpus in an order fixed by `seed` (a seeded shuffle of the
/// sorted, de-duplicated lines keeps the feed order independent of the caller's order).
fn seeded_order(corpus: &[String], seed: u64) -> Vec<String> {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let mut lines: Vec<String> = corpus
        .iter()
        .filter(|s| !s.trim().is_empty())
        .cloned()
        .collect();
    lines.sort();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    lines.shuffle(&mut rng);
    lines
}

/// Rebuilds the trained Unigram model with specials first and the other pieces sorted
/// by (score rounded to 1e-6, piece): removes the hash-order dependence of ties.
fn canonicalise_unigram(tok: &mut Tokenizer) -> Result<(), TextError> {
    let tokenizers::models::ModelWrapper::Unigram(model) = tok.get_model() else {
        return Err(TextError::Train(
            "trainer did not produce a Unigram model".into(),
        ));
    };
    let specials = [PAD_TOKEN, EOS_TOKEN, UNK_TOKEN];
    let mut pieces: Vec<(String, f64)> = model
        .iter()
        .filter(|(p, _)| !specials.contains(&p.as_str()))
        .map(|(p, s)| (p.clone(), (s * 1e6).round() / 1e6))
        .collect();
    pieces.sort_by(|a, b| b.1.total_cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
    let mut vocab: Vec<(String, f64)> = specials.iter().map(|s| (s.to_string(), 0.0)).collect();
    vocab.extend(pieces);
    let rebuilt = Unigram::from(vocab, Some(2), model.byte_fallback())
        .map_err(|e| TextError::Train(e.to_string()))?;
    tok.with_model(rebuilt);
    Ok(())
}

/// Pads a batch to its longest sequence with `pad_id`.
///
/// Returns `(ids [B, Lmax] u32, mask [B, Lmax] f32)` with mask 1 for real tokens, 0 for
/// padding, the layout [`super::T5TextEncoder::forward`] takes.
pub fn pad_batch(
    batch: &[TokenizedInstruction],
    pad_id: u32,
    device: &Device,
) -> Result<(Tensor, Tensor), TextError> {
    if batch.is_empty() {
        return Err(TextError::EmptyInput { field: "batch" });
    }
    let max_len = batch.iter().map(|t| t.ids.len()).max().unwrap_or(0);
    if max_len == 0 {
        return Err(TextError::EmptyInput { field: "batch.ids" });
    }
    let mut ids = Vec::with_capacity(batch.len() * max_len);
    let mut mask = Vec::with_capacity(batch.len() * max_len);
    for t in batch {
        ids.extend_from_slice(&t.ids);
        ids.extend(std::iter::repeat_n(pad_id, max_len - t.ids.len()));
        mask.extend(std::iter::repeat_n(1f32, t.ids.len()));
        mask.extend(std::iter::repeat_n(0f32, max_len - t.ids.len()));
    }
    let ids = Tensor::from_vec(ids, (batch.len(), max_len), device)?;
    let mask = Tensor::from_vec(mask, (batch.len(), max_len), device)?;
    Ok((ids, mask))
}
