//! Attention, norms and linear layers of the denoiser.
//!
//! One execution path for training and inference. Softmax, layer norm and
//! GELU are the fused kernels of [`crate::kernels`] (with backward passes;
//! candle's own fused softmax / layer norm have none and measured slower at
//! these shapes: `worldfly-model bench --preset small`, one matmul thread,
//! 15 Dec: denoising step at batch 1 38.4 ms with candle's fused kernels vs
//! 27.4 ms composed).

use crate::kernels;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Standard deviation of the normal init of every weight matrix (the GPT-2 /
/// DiT value). Not zero anywhere: DiT's zero-initialised adaLN gates and output
/// layer would leave upstream weights with an exactly zero gradient at step one,
/// which is the failure our gradient test must be able to detect.
pub const INIT_STD: f64 = 0.02;

/// A linear layer, weights `[out, in]` (the PyTorch / candle-nn layout and
/// names `weight`, `bias`).
///
/// Frozen weights (loaded from a checkpoint, not trainable `Var`s) also keep
/// a contiguous `[in, out]` copy: candle's CPU gemm measured ~2x faster at the
/// model's shapes (112 x 192 @ 192 x 768: 49 vs 23 GFLOP/s) with a
/// contiguous right-hand side than with the transposed view candle-nn uses.
/// Trainable weights never get the copy (it would go stale after an update).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    weight_t: Option<Tensor>,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        let weight_t = if weight.is_variable() { None } else { Some(weight.t()?.contiguous()?) };
        Ok(Self { weight, weight_t, bias })
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let k = *dims.last().ok_or_else(|| candle_core::Error::Msg("linear on a scalar".into()))?;
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((rows, k))?;
        let y = match &self.weight_t {
            Some(wt) => x2.matmul(wt)?,
            None => x2.matmul(&self.weight.t()?)?,
        };
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = y.dim(1)?;
        y.reshape(out)
    }
}

/// A linear layer with N(0, 0.02) weights and zero bias, named
/// `{prefix}.weight` / `{prefix}.bias` like candle-nn's.
pub fn linear(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", Init::Randn { mean: 0.0, stdev: INIT_STD })?;
    let bias = if bias { Some(vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?) } else { None };
    Linear::new(weight, bias)
}

/// A learned table (position embeddings), N(0, 0.02).
pub fn table(rows: usize, width: usize, name: &str, vb: &VarBuilder) -> Result<Tensor> {
    vb.get_with_hints((rows, width), name, Init::Randn { mean: 0.0, stdev: INIT_STD })
}

/// Layer norm without learned affine (adaLN supplies scale and shift; where
/// there is no modulation the following projection absorbs them).
#[derive(Debug, Clone, Copy)]
pub struct PlainNorm {
    eps: f64,
}

impl Default for PlainNorm {
    fn default() -> Self {
        Self { eps: 1e-6 }
    }
}

impl PlainNorm {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        kernels::layer_norm_last_dim(x, self.eps)
    }
}

/// Softmax over the last dim.
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    kernels::softmax_last_dim(x)
}

/// `[B, N, H*hd]` -> contiguous `[B, H, N, hd]`.
fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, d) = x.dims3()?;
    x.reshape((b, n, heads, d / heads))?.transpose(1, 2)?.contiguous()
}

/// Scaled dot-product attention on `[B, H, N, hd]` tensors, queries already
/// scaled by 1/sqrt(hd). `bias` (`[B, 1, 1, Nk]`, 0 or -1e9) masks padded keys.
/// Returns `[B, Nq, H*hd]`.
pub fn attend(q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, h, nq, hd) = q.dims4()?;
    let scores = q.matmul(&k.t()?)?;
    let scores = match bias {
        Some(bias) => scores.broadcast_add(bias)?,
        None => scores,
    };
    let probs = softmax(&scores)?;
    probs.matmul(v)?.transpose(1, 2)?.reshape((b, nq, h * hd))
}

/// Multi-head self-attention with one fused QKV projection.
#[derive(Debug, Clone)]
pub struct SelfAttention {
    qkv: Linear,
    out: Linear,
    heads: usize,
    scale: f64,
}

impl SelfAttention {
    pub fn new(width: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            qkv: linear(width, 3 * width, true, vb.pp("qkv"))?,
            out: linear(width, width, true, vb.pp("out"))?,
            heads,
            scale: 1.0 / ((width / heads) as f64).sqrt(),
        })
    }

    /// `x`: `[B, N, D]` (already normalised and modulated).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let h = self.heads;
        // One matmul for Q, K and V, then one copy into head-major layout.
        let qkv = self.qkv.forward(x)?.reshape((b, n, 3, h, d / h))?.permute((2, 0, 3, 1, 4))?.contiguous()?;
        let q = (qkv.get(0)? * self.scale)?;
        let k = qkv.get(1)?;
        let v = qkv.get(2)?;
        self.out.forward(&attend(&q, &k, &v, None)?)
    }
}

/// Keys and values of a cross-attention, already split into heads
/// (`[B, H, Nk, hd]` each). Computed once per request for the instruction.
#[derive(Debug, Clone)]
pub struct KeyValues {
    pub k: Tensor,
    pub v: Tensor,
}

/// Multi-head cross-attention: queries from this branch (width `width`), keys
/// and values projected from a source of width `source_width` (the text
/// encoder's D_txt, or the other branch's width in a coupling block) straight
/// to this branch's attention width: no extra projection layer, as the paper's
/// "Asymmetric Hidden Dimensions" paragraph says.
#[derive(Debug, Clone)]
pub struct CrossAttention {
    q: Linear,
    kv: Linear,
    out: Linear,
    heads: usize,
    scale: f64,
}

impl CrossAttention {
    pub fn new(width: usize, source_width: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: linear(width, width, true, vb.pp("q"))?,
            kv: linear(source_width, 2 * width, true, vb.pp("kv"))?,
            out: linear(width, width, true, vb.pp("out"))?,
            heads,
            scale: 1.0 / ((width / heads) as f64).sqrt(),
        })
    }

    /// Projects the source `[B, Nk, source_width]` to per-head keys and values.
    pub fn key_values(&self, source: &Tensor) -> Result<KeyValues> {
        let (b, n, _) = source.dims3()?;
        let h = self.heads;
        let kv = self.kv.forward(source)?;
        let width = kv.dim(2)? / 2;
        let kv = kv.reshape((b, n, 2, h, width / h))?.permute((2, 0, 3, 1, 4))?.contiguous()?;
        Ok(KeyValues { k: kv.get(0)?, v: kv.get(1)? })
    }

    /// `x`: `[B, Nq, D]` (normalised); returns `[B, Nq, D]`.
    pub fn forward(&self, x: &Tensor, kv: &KeyValues, bias: Option<&Tensor>) -> Result<Tensor> {
        let q = (split_heads(&self.q.forward(x)?, self.heads)? * self.scale)?;
        // Batch rows of `kv` may be shared (1) or per sample (B).
        let (k, v) = if kv.k.dim(0)? == q.dim(0)? {
            (kv.k.clone(), kv.v.clone())
        } else {
            let shape = (q.dim(0)?, kv.k.dim(1)?, kv.k.dim(2)?, kv.k.dim(3)?);
            (kv.k.broadcast_as(shape)?.contiguous()?, kv.v.broadcast_as(shape)?.contiguous()?)
        };
        self.out.forward(&attend(&q, &k, &v, bias)?)
    }
}

pub use crate::kernels::gelu_tanh;

/// Two-layer GELU MLP (tanh approximation, as DiT).
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(width: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: linear(width, hidden, true, vb.pp("fc1"))?, fc2: linear(hidden, width, true, vb.pp("fc2"))? })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&gelu_tanh(&self.fc1.forward(x)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn gelu_tanh_equals_candles_gelu() {
        let x = Tensor::arange(-600i64, 600, &Device::Cpu).unwrap().to_dtype(DType::F32).unwrap().affine(0.01, 0.0).unwrap();
        let d = (gelu_tanh(&x).unwrap() - x.gelu().unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
    }

    /// Our norm and softmax compute what candle's (backward-less) kernels do.
    #[test]
    fn norm_and_softmax_equal_candles_kernels() {
        let x = Tensor::randn(0f32, 3.0, (2, 5, 48), &Device::Cpu).unwrap();
        let norm = PlainNorm::default();
        let (ones, zeros) = (Tensor::ones(48, DType::F32, &Device::Cpu).unwrap(), Tensor::zeros(48, DType::F32, &Device::Cpu).unwrap());
        let fused = candle_nn::ops::layer_norm(&x, &ones, &zeros, norm.eps as f32).unwrap();
        let d = (norm.forward(&x).unwrap() - fused).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
        let d = (softmax(&x).unwrap() - candle_nn::ops::softmax_last_dim(&x).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
    }
}
