//! T5 encoder (v1.0 and v1.1) in candle, with a padding mask, trainable.
//!
//! Adapted from candle-transformers 0.11.1 `src/models/t5.rs`
//! (Copyright the candle authors, Apache-2.0 OR MIT, <https://github.com/huggingface/candle>),
//! itself a port of Hugging Face transformers' `modeling_t5.py` (Apache-2.0).
//! Changes against the candle original, and why:
//!
//! - **Padding mask.** candle's `forward` has none, so padding changes the outputs of
//!   real tokens. Here, as in transformers, `(1 - mask) * f32::MIN` is added to the
//!   layer-0 relative position bias and that combined bias is shared by every layer.
//! - **Differentiable only.** The `small` preset trains this encoder from scratch with
//!   the policy, and candle's fused kernels (`softmax_last_dim`, `rms_norm`) silently
//!   drop gradients. Softmax is `candle_nn::ops::softmax` and the T5 layer norm is the
//!   explicit `x / sqrt(mean(x^2) + eps) * w`.
//! - **Encoder only**, no KV cache, no decoder: the policy only needs token features.
//! - **Dropout** only in [`T5TextEncoder::forward_t`] with `train = true`, at the places
//!   transformers applies it; `forward` is deterministic inference.
//! - **Initialisation** follows transformers' `T5PreTrainedModel._init_weights` so a
//!   `VarMap`-backed build starts where a freshly initialised HF model would.
//! - **Relative position buckets** are computed in f32 with the same operation order as
//!   transformers, so the truncation to an integer bucket agrees at the log-spaced
//!   boundaries (checked by the parity fixture's bucket table).
//!
//! Tensor names are those of transformers' `T5EncoderModel`: `shared.weight` (or
//! `encoder.embed_tokens.weight`), `encoder.block.{i}.layer.0.SelfAttention.{q,k,v,o}.weight`,
//! `encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight`,
//! `encoder.block.{i}.layer.{0,1}.layer_norm.weight`,
//! `encoder.block.{i}.layer.1.DenseReluDense.{wi|wi_0,wi_1,wo}.weight`,
//! `encoder.final_layer_norm.weight`.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

/// Feed-forward variant, spelled as in transformers' `feed_forward_proj`.
///
/// transformers maps `"gated-gelu"` to the tanh approximation (`gelu_new`) and a plain
/// `"gelu"` to the exact erf GELU; both are reproduced here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FeedForwardProj {
    /// T5 v1.0: `wi` -> ReLU -> `wo`.
    #[serde(rename = "relu")]
    Relu,
    /// `wi` -> exact GELU -> `wo`.
    #[serde(rename = "gelu")]
    Gelu,
    /// T5 v1.1 / flan-T5: `gelu_new(wi_0 x) * wi_1 x` -> `wo`.
    #[serde(rename = "gated-gelu")]
    GatedGelu,
    /// `silu(wi_0 x) * wi_1 x` -> `wo`.
    #[serde(rename = "gated-silu")]
    GatedSilu,
    /// `relu(wi_0 x) * wi_1 x` -> `wo`.
    #[serde(rename = "gated-relu")]
    GatedRelu,
}

impl FeedForwardProj {
    /// Whether the FFN has the two input projections `wi_0` and `wi_1`.
    pub fn is_gated(self) -> bool {
        matches!(self, Self::GatedGelu | Self::GatedSilu | Self::GatedRelu)
    }

    fn activate(self, xs: &Tensor) -> Result<Tensor> {
        match self {
            Self::Relu | Self::GatedRelu => xs.relu(),
            Self::Gelu => xs.gelu_erf(),
            Self::GatedGelu => xs.gelu(),
            Self::GatedSilu => xs.silu(),
        }
    }
}

fn default_num_buckets() -> usize {
    32
}
fn default_max_distance() -> usize {
    128
}
fn default_dropout() -> f64 {
    0.1
}
fn default_eps() -> f64 {
    1e-6
}
fn default_ffn() -> FeedForwardProj {
    FeedForwardProj::Relu
}
fn default_init_factor() -> f64 {
    1.0
}
fn default_pad() -> u32 {
    0
}
fn default_eos() -> u32 {
    1
}

/// T5 encoder hyper-parameters with the field names of a Hugging Face `config.json`.
///
/// Unknown fields (decoder settings, `architectures`, `torch_dtype`, ...) are ignored so
/// that a full T5 checkpoint's config loads unchanged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct T5Config {
    pub vocab_size: usize,
    pub d_model: usize,
    /// Per-head width; `num_heads * d_kv` need not equal `d_model` in T5.
    pub d_kv: usize,
    pub d_ff: usize,
    /// Number of encoder blocks.
    pub num_layers: usize,
    pub num_heads: usize,
    #[serde(default = "default_num_buckets")]
    pub relative_attention_num_buckets: usize,
    #[serde(default = "default_max_distance")]
    pub relative_attention_max_distance: usize,
    /// Applied only by [`T5TextEncoder::forward_t`] with `train = true`.
    #[serde(default = "default_dropout")]
    pub dropout_rate: f64,
    #[serde(default = "default_eps")]
    pub layer_norm_epsilon: f64,
    #[serde(default = "default_ffn")]
    pub feed_forward_proj: FeedForwardProj,
    /// Scale of the random initialisation, as in transformers.
    #[serde(default = "default_init_factor")]
    pub initializer_factor: f64,
    #[serde(default = "default_pad")]
    pub pad_token_id: u32,
    #[serde(default = "default_eos")]
    pub eos_token_id: u32,
}

impl T5Config {
    /// A very small encoder for unit tests: builds and runs in milliseconds.
    pub fn tiny() -> Self {
        Self {
            vocab_size: 512,
            d_model: 32,
            d_kv: 8,
            d_ff: 64,
            num_layers: 2,
            num_heads: 4,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: 128,
            dropout_rate: 0.0,
            layer_norm_epsilon: 1e-6,
            feed_forward_proj: FeedForwardProj::GatedGelu,
            initializer_factor: 1.0,
            pad_token_id: 0,
            eos_token_id: 1,
        }
    }

    /// The encoder the `small` preset trains from scratch with the policy, next to a
    /// tokenizer of about 2000 pieces trained on the instruction corpus. Sized so its
    /// cost is negligible against the denoiser: it runs once per request, not per step.
    pub fn small() -> Self {
        Self {
            vocab_size: 2000,
            d_model: 128,
            d_kv: 32,
            d_ff: 256,
            num_layers: 3,
            num_heads: 4,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: 128,
            dropout_rate: 0.0,
            layer_norm_epsilon: 1e-6,
            feed_forward_proj: FeedForwardProj::GatedGelu,
            initializer_factor: 1.0,
            pad_token_id: 0,
            eos_token_id: 1,
        }
    }

    /// The T5 v1.1 XXL encoder the paper uses (4096-dim outputs), e.g. `google/t5-v1_1-xxl`.
    pub fn v1_1_xxl() -> Self {
        Self {
            vocab_size: 32128,
            d_model: 4096,
            d_kv: 64,
            d_ff: 10240,
            num_layers: 24,
            num_heads: 64,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: 128,
            dropout_rate: 0.1,
            layer_norm_epsilon: 1e-6,
            feed_forward_proj: FeedForwardProj::GatedGelu,
            initializer_factor: 1.0,
            pad_token_id: 0,
            eos_token_id: 1,
        }
    }

    /// Width of the attention projections, `num_heads * d_kv`.
    pub fn inner_dim(&self) -> usize {
        self.num_heads * self.d_kv
    }

    /// Number of trainable parameters of the encoder (embedding included).
    pub fn num_parameters(&self) -> usize {
        let d = self.d_model;
        let attn = 4 * d * self.inner_dim();
        let ffn = if self.feed_forward_proj.is_gated() {
            3 * d * self.d_ff
        } else {
            2 * d * self.d_ff
        };
        self.vocab_size * d
            + self.num_layers * (attn + ffn + 2 * d)
            + self.relative_attention_num_buckets * self.num_heads
            + d
    }
}

/// Bias-free linear layer that flattens leading dimensions into one matmul (a single
/// gemm is much faster on CPU than candle_nn's batched broadcast path).
#[derive(Debug, Clone)]
struct Linear {
    weight: Tensor,
}

impl Linear {
    fn new(in_dim: usize, out_dim: usize, std: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out_dim, in_dim),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: std,
            },
        )?;
        Ok(Self { weight })
    }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let dims = xs.dims();
        let in_dim = dims[dims.len() - 1];
        let rows = xs.elem_count() / in_dim.max(1);
        let out_dim = self.weight.dim(0)?;
        let ys = xs.reshape((rows, in_dim))?.matmul(&self.weight.t()?)?;
        let mut out_shape = dims.to_vec();
        let last = out_shape.len() - 1;
        out_shape[last] = out_dim;
        ys.reshape(out_shape)
    }
}

/// T5's scale-only RMS norm, written with differentiable primitives (the fused
/// `candle_nn::ops::rms_norm` has no backward). Computed in f32 like transformers.
#[derive(Debug, Clone)]
struct T5LayerNorm {
    weight: Tensor,
    eps: f64,
}

impl T5LayerNorm {
    fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        Ok(Self { weight, eps })
    }
}

impl Module for T5LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let dtype = xs.dtype();
        let xs = xs.to_dtype(DType::F32)?;
        let variance = xs.sqr()?.mean_keepdim(D::Minus1)?;
        let xs = xs.broadcast_div(&(variance + self.eps)?.sqrt()?)?;
        xs.to_dtype(dtype)?
            .broadcast_mul(&self.weight.to_dtype(dtype)?)
    }
}

#[derive(Debug, Clone)]
enum FeedForward {
    Plain {
        wi: Linear,
        wo: Linear,
    },
    Gated {
        wi_0: Linear,
        wi_1: Linear,
        wo: Linear,
    },
}

#[derive(Debug, Clone)]
struct T5LayerFF {
    ffn: FeedForward,
    act: FeedForwardProj,
    layer_norm: T5LayerNorm,
}

impl T5LayerFF {
    fn new(cfg: &T5Config, vb: VarBuilder) -> Result<Self> {
        let f = cfg.initializer_factor;
        let wi_std = f * (cfg.d_model as f64).powf(-0.5);
        let wo_std = f * (cfg.d_ff as f64).powf(-0.5);
        let dense = vb.pp("DenseReluDense");
        let ffn = if cfg.feed_forward_proj.is_gated() {
            FeedForward::Gated {
                wi_0: Linear::new(cfg.d_model, cfg.d_ff, wi_std, dense.pp("wi_0"))?,
                wi_1: Linear::new(cfg.d_model, cfg.d_ff, wi_std, dense.pp("wi_1"))?,
                wo: Linear::new(cfg.d_ff, cfg.d_model, wo_std, dense.pp("wo"))?,
            }
        } else {
            FeedForward::Plain {
                wi: Linear::new(cfg.d_model, cfg.d_ff, wi_std, dense.pp("wi"))?,
                wo: Linear::new(cfg.d_ff, cfg.d_model, wo_std, dense.pp("wo"))?,
            }
        };
        let layer_norm =
            T5LayerNorm::new(cfg.d_model, cfg.layer_norm_epsilon, vb.pp("layer_norm"))?;
        Ok(Self {
            ffn,
            act: cfg.feed_forward_proj,
            layer_norm,
        })
    }

    fn forward(&self, xs: &Tensor, dropout: f32) -> Result<Tensor> {
        let ys = self.layer_norm.forward(xs)?;
        let hidden = match &self.ffn {
            FeedForward::Plain { wi, .. } => self.act.activate(&wi.forward(&ys)?)?,
            FeedForward::Gated { wi_0, wi_1, .. } => {
                (self.act.activate(&wi_0.forward(&ys)?)? * wi_1.forward(&ys)?)?
            }
        };
        let wo = match &self.ffn {
            FeedForward::Plain { wo, .. } | FeedForward::Gated { wo, .. } => wo,
        };
        let ys = wo.forward(&apply_dropout(&hidden, dropout)?)?;
        xs + apply_dropout(&ys, dropout)?
    }
}

/// Inverted dropout with differentiable ops (`candle_nn::ops::dropout` multiplies by a
/// random mask); identity when `p` is 0.
fn apply_dropout(xs: &Tensor, p: f32) -> Result<Tensor> {
    if p <= 0.0 {
        Ok(xs.clone())
    } else {
        candle_nn::ops::dropout(xs, p)
    }
}

/// transformers' `T5Attention._relative_position_bucket` for the bidirectional
/// (encoder) case. `relative_position` is `key_pos - query_pos`.
///
/// The log branch is evaluated in f32 in transformers' order
/// (`log(n / max_exact) / log(max_distance / max_exact) * (num_buckets - max_exact)`,
/// then truncation), so the bucket agrees even where the value is nearly an integer.
pub fn relative_position_bucket(
    relative_position: i64,
    num_buckets: usize,
    max_distance: usize,
) -> u32 {
    let half = (num_buckets / 2) as i64;
    let mut bucket = if relative_position > 0 { half } else { 0 };
    let n = relative_position.abs();
    let max_exact = half / 2;
    if n < max_exact {
        bucket += n;
    } else {
        let log_ratio = ((n as f32) / (max_exact as f32)).ln();
        let denom = ((max_distance as f64) / (max_exact as f64)).ln() as f32;
        let large = max_exact + (log_ratio / denom * ((half - max_exact) as f32)) as i64;
        bucket += large.min(half - 1);
    }
    bucket as u32
}

#[derive(Debug, Clone)]
struct T5Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    num_heads: usize,
    d_kv: usize,
    /// `[num_buckets, num_heads]`, only in block 0.
    relative_attention_bias: Option<Tensor>,
    num_buckets: usize,
    max_distance: usize,
}

impl T5Attention {
    fn new(has_relative_bias: bool, cfg: &T5Config, vb: VarBuilder) -> Result<Self> {
        let f = cfg.initializer_factor;
        let d = cfg.d_model as f64;
        let inner = cfg.inner_dim();
        let q_std = f * (d * cfg.d_kv as f64).powf(-0.5);
        let kv_std = f * d.powf(-0.5);
        let o_std = f * (inner as f64).powf(-0.5);
        let relative_attention_bias = if has_relative_bias {
            Some(vb.pp("relative_attention_bias").get_with_hints(
                (cfg.relative_attention_num_buckets, cfg.num_heads),
                "weight",
                Init::Randn {
                    mean: 0.0,
                    stdev: kv_std,
                },
            )?)
        } else {
            None
        };
        Ok(Self {
            q: Linear::new(cfg.d_model, inner, q_std, vb.pp("q"))?,
            k: Linear::new(cfg.d_model, inner, kv_std, vb.pp("k"))?,
            v: Linear::new(cfg.d_model, inner, kv_std, vb.pp("v"))?,
            o: Linear::new(inner, cfg.d_model, o_std, vb.pp("o"))?,
            num_heads: cfg.num_heads,
            d_kv: cfg.d_kv,
            relative_attention_bias,
            num_buckets: cfg.relative_attention_num_buckets,
            max_distance: cfg.relative_attention_max_distance,
        })
    }

    /// `[1, num_heads, len, len]` relative position bias (block 0 only).
    fn position_bias(&self, len: usize) -> Result<Option<Tensor>> {
        let Some(table) = &self.relative_attention_bias else {
            return Ok(None);
        };
        let buckets: Vec<u32> = (0..len as i64)
            .flat_map(|q| {
                (0..len as i64).map(move |k| {
                    relative_position_bucket(k - q, self.num_buckets, self.max_distance)
                })
            })
            .collect();
        let buckets = Tensor::from_vec(buckets, len * len, table.device())?;
        let bias = table
            .index_select(&buckets, 0)? // [len*len, heads]
            .reshape((len, len, self.num_heads))?
            .permute((2, 0, 1))?
            .unsqueeze(0)?;
        Ok(Some(bias))
    }

    /// `bias`: `[B or 1, heads, L, L]`, position bias plus padding mask. T5 does not
    /// scale the scores by `1/sqrt(d_kv)` (folded into the initialisation).
    fn forward(&self, xs: &Tensor, bias: &Tensor, dropout: f32) -> Result<Tensor> {
        let (b, l, _) = xs.dims3()?;
        let heads = |t: Tensor| -> Result<Tensor> {
            t.reshape((b, l, self.num_heads, self.d_kv))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = heads(self.q.forward(xs)?)?;
        let k = heads(self.k.forward(xs)?)?;
        let v = heads(self.v.forward(xs)?)?;
        // Scores and softmax in f32 whatever the weight dtype, as transformers does
        // (the f32::MIN mask bias would also overflow to -inf in bf16).
        let scores = q
            .matmul(&k.t()?)?
            .to_dtype(DType::F32)?
            .broadcast_add(bias)?;
        let weights = crate::kernels::softmax_last_dim(&scores)?.to_dtype(v.dtype())?;
        let weights = apply_dropout(&weights, dropout)?;
        let out =
            weights
                .matmul(&v)?
                .transpose(1, 2)?
                .reshape((b, l, self.num_heads * self.d_kv))?;
        self.o.forward(&out)
    }
}

#[derive(Debug, Clone)]
struct T5Block {
    attn_norm: T5LayerNorm,
    attn: T5Attention,
    ff: T5LayerFF,
}

impl T5Block {
    fn new(index: usize, cfg: &T5Config, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("layer");
        let sa = vb.pp("0");
        Ok(Self {
            attn_norm: T5LayerNorm::new(cfg.d_model, cfg.layer_norm_epsilon, sa.pp("layer_norm"))?,
            attn: T5Attention::new(index == 0, cfg, sa.pp("SelfAttention"))?,
            ff: T5LayerFF::new(cfg, vb.pp("1"))?,
        })
    }

    fn forward(&self, xs: &Tensor, bias: &Tensor, dropout: f32) -> Result<Tensor> {
        let ys = self
            .attn
            .forward(&self.attn_norm.forward(xs)?, bias, dropout)?;
        let xs = (xs + apply_dropout(&ys, dropout)?)?;
        self.ff.forward(&xs, dropout)
    }
}

/// The T5 encoder stack: token embedding, blocks, final norm.
///
/// Built from pretrained weights (`VarBuilder::from_mmaped_safetensors`) or trainable
/// from scratch (`VarBuilder::from_varmap`): every op on the path has a backward.
#[derive(Debug, Clone)]
pub struct T5TextEncoder {
    embed_tokens: candle_nn::Embedding,
    blocks: Vec<T5Block>,
    final_layer_norm: T5LayerNorm,
    cfg: T5Config,
}

impl T5Config {
    /// Checks the values the encoder cannot run with, naming the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (name, v) in [("num_layers", self.num_layers), ("num_heads", self.num_heads), ("d_model", self.d_model), ("d_kv", self.d_kv)] {
            if v == 0 {
                return Err(format!("{name} must be positive"));
            }
        }
        if self.relative_attention_num_buckets < 4 {
            return Err(format!("relative_attention_num_buckets must be at least 4, got {}", self.relative_attention_num_buckets));
        }
        // Beyond the exact buckets (a quarter of them) positions are
        // bucketed by log(n / max_exact) / log(max_distance / max_exact):
        // the denominator must be positive.
        let max_exact = self.relative_attention_num_buckets / 4;
        if self.relative_attention_max_distance <= max_exact {
            return Err(format!(
                "relative_attention_max_distance {} must exceed relative_attention_num_buckets / 4 = {max_exact}",
                self.relative_attention_max_distance
            ));
        }
        Ok(())
    }
}

impl T5TextEncoder {
    /// Builds the encoder under `vb` with transformers' `T5EncoderModel` names.
    ///
    /// The embedding is read from `shared.weight`, or from `encoder.embed_tokens.weight`
    /// when a checkpoint stores only that name of the tied pair.
    pub fn new(cfg: &T5Config, vb: VarBuilder) -> Result<Self> {
        if let Err(e) = cfg.validate() {
            candle_core::bail!("T5Config: {e}");
        }
        let emb_vb = if !vb.contains_tensor("shared.weight")
            && vb.contains_tensor("encoder.embed_tokens.weight")
        {
            vb.pp("encoder").pp("embed_tokens")
        } else {
            vb.pp("shared")
        };
        let emb = emb_vb.get_with_hints(
            (cfg.vocab_size, cfg.d_model),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: cfg.initializer_factor,
            },
        )?;
        let embed_tokens = candle_nn::Embedding::new(emb, cfg.d_model);
        let enc = vb.pp("encoder");
        let blocks = (0..cfg.num_layers)
            .map(|i| T5Block::new(i, cfg, enc.pp("block").pp(i.to_string())))
            .collect::<Result<Vec<_>>>()?;
        let final_layer_norm = T5LayerNorm::new(
            cfg.d_model,
            cfg.layer_norm_epsilon,
            enc.pp("final_layer_norm"),
        )?;
        Ok(Self {
            embed_tokens,
            blocks,
            final_layer_norm,
            cfg: cfg.clone(),
        })
    }

    /// Output width (`d_model`): the `D_txt` of the paper.
    pub fn hidden_size(&self) -> usize {
        self.cfg.d_model
    }

    /// Device of the weights (where `forward` expects its inputs).
    pub fn device(&self) -> &candle_core::Device {
        self.embed_tokens.embeddings().device()
    }

    /// The configuration the encoder was built with.
    pub fn config(&self) -> &T5Config {
        &self.cfg
    }

    /// Encodes a padded batch (inference: no dropout).
    ///
    /// `input_ids`: `[B, L]` u32; `attention_mask`: `[B, L]` f32 with 1 for real tokens
    /// and 0 for padding. Returns `[B, L, d_model]` f32. Outputs at real positions equal
    /// the encoding of the unpadded sequence (to float rounding); outputs at padded
    /// positions are finite but meaningless and must be masked by the consumer.
    pub fn forward(&self, input_ids: &Tensor, attention_mask: &Tensor) -> Result<Tensor> {
        self.forward_t(input_ids, attention_mask, false)
    }

    /// As [`Self::forward`]; with `train` the config's `dropout_rate` is applied where
    /// transformers applies it (embedding, attention weights, FFN hidden, each residual
    /// branch, final output). Dropout draws from the device RNG.
    pub fn forward_t(
        &self,
        input_ids: &Tensor,
        attention_mask: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let dropout = if train {
            self.cfg.dropout_rate as f32
        } else {
            0.0
        };
        let (b, l) = input_ids.dims2()?;
        let (mb, ml) = attention_mask.dims2()?;
        if (mb, ml) != (b, l) {
            candle_core::bail!(
                "attention_mask shape [{mb}, {ml}] does not match input_ids shape [{b}, {l}]"
            );
        }
        if l == 0 {
            candle_core::bail!(
                "input_ids has zero length: an encoded instruction has at least its EOS"
            );
        }
        let xs = self
            .embed_tokens
            .forward(&input_ids.to_dtype(DType::U32)?)?;
        let mut xs = apply_dropout(&xs, dropout)?;
        // (1 - mask) * f32::MIN, shaped [B, 1, 1, L], as transformers'
        // `get_extended_attention_mask`.
        let mask_bias = ((attention_mask.to_dtype(DType::F32)?.affine(-1.0, 1.0)?)
            * f64::from(f32::MIN))?
        .reshape((b, 1, 1, l))?;
        let bias = match self.blocks[0].attn.position_bias(l)? {
            Some(pos) => pos.to_dtype(DType::F32)?.broadcast_add(&mask_bias)?,
            None => mask_bias,
        };
        for block in &self.blocks {
            xs = block.forward(&xs, &bias, dropout)?;
        }
        apply_dropout(&self.final_layer_norm.forward(&xs)?, dropout)?.to_dtype(DType::F32)
    }
}
