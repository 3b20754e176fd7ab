//! The two kinds of layer of the paper: the Instruction Attention Block and
//! the Dual-Branch Coupling Block.
//!
//! Every branch block is pre-norm with adaLN modulation from the shared flow
//! time tau (DiT's adaLN: shift/scale/gate for the self-attention and the MLP):
//!
//! ```text
//! h = x + g_sa * SelfAttn(LN(x) * (1 + s_sa) + b_sa)
//! h = h + CrossAttn(LN(h), LN(other branch's block input))   (coupling blocks of `worldfly` only)
//! h = h + CrossAttn(LN(h), E_I)                              (every block)
//! y = h + g_mlp * MLP(LN(h) * (1 + s_mlp) + b_mlp)
//! ```
//!
//! Choices where the paper is vague, documented here once:
//! * A coupling block keeps the instruction cross-attention (the paper says
//!   both branches are "continuously guided" by the instruction) and puts the
//!   cross-branch attention right after the self-attention, as its equation
//!   `H_out = CrossAttn(SelfAttn(H_in), H_in^other)` reads. The `no-coupling`
//!   ablation is then exactly "drop the cross-branch sublayer".
//! * The other branch's block input is layer-normalised (no parameters) before
//!   its K/V projection; that projection maps the other width to this
//!   branch's width, so no extra projection layer exists.
//! * Cross-attention sublayers are residual without adaLN gate (PixArt-alpha's
//!   choice for text cross-attention).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::attention::{linear, CrossAttention, Linear, KeyValues, Mlp, PlainNorm, SelfAttention};

/// The six adaLN vectors of one block, each `[B, 1, D]`.
#[derive(Debug, Clone)]
pub struct Modulation {
    shift_sa: Tensor,
    scale_sa: Tensor,
    gate_sa: Tensor,
    shift_mlp: Tensor,
    scale_mlp: Tensor,
    gate_mlp: Tensor,
}

/// `x * (1 + scale) + shift` with `[B, 1, D]` modulation.
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    x.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(shift)
}

/// One branch's half of a layer.
#[derive(Debug, Clone)]
pub struct BranchBlock {
    ada: Linear,
    self_attn: SelfAttention,
    branch_attn: Option<CrossAttention>,
    text_attn: CrossAttention,
    mlp: Mlp,
    norm: PlainNorm,
    width: usize,
}

impl BranchBlock {
    /// `other_width`: the other branch's width when this is a coupling block
    /// of the `worldfly` variant, else `None`.
    pub fn new(
        width: usize,
        heads: usize,
        text_dim: usize,
        mlp_ratio: usize,
        other_width: Option<usize>,
        vb: VarBuilder,
    ) -> Result<Self> {
        let branch_attn = match other_width {
            Some(ow) => Some(CrossAttention::new(width, ow, heads, vb.pp("branch_attn"))?),
            None => None,
        };
        Ok(Self {
            ada: linear(width, 6 * width, true, vb.pp("ada"))?,
            self_attn: SelfAttention::new(width, heads, vb.pp("self_attn"))?,
            branch_attn,
            text_attn: CrossAttention::new(width, text_dim, heads, vb.pp("text_attn"))?,
            mlp: Mlp::new(width, mlp_ratio * width, vb.pp("mlp"))?,
            norm: PlainNorm::default(),
            width,
        })
    }

    /// Whether this block has a cross-branch attention.
    pub fn is_coupled(&self) -> bool {
        self.branch_attn.is_some()
    }

    /// adaLN vectors from `silu(time embedding)` (`[B, D]`).
    pub fn modulation(&self, time_silu: &Tensor) -> Result<Modulation> {
        let m = self.ada.forward(time_silu)?.unsqueeze(1)?;
        let d = self.width;
        let part = |i: usize| m.narrow(2, i * d, d);
        Ok(Modulation {
            shift_sa: part(0)?,
            scale_sa: part(1)?,
            gate_sa: part(2)?,
            shift_mlp: part(3)?,
            scale_mlp: part(4)?,
            gate_mlp: part(5)?,
        })
    }

    /// Instruction keys/values of this block from `E_I` (`[B, L, D_txt]`).
    pub fn text_key_values(&self, text: &Tensor) -> Result<KeyValues> {
        self.text_attn.key_values(text)
    }

    /// Layer-normalised block input, the source the other branch's coupling attends to.
    pub fn normed(&self, x: &Tensor) -> Result<Tensor> {
        self.norm.forward(x)
    }

    /// Self-attention sublayer.
    pub fn self_attention(&self, x: &Tensor, m: &Modulation) -> Result<Tensor> {
        let h = modulate(&self.norm.forward(x)?, &m.shift_sa, &m.scale_sa)?;
        x + self.self_attn.forward(&h)?.broadcast_mul(&m.gate_sa)?
    }

    /// Cross-branch sublayer: keys/values from the other branch's (normed) block input.
    pub fn branch_attention(&self, x: &Tensor, other_normed: &Tensor) -> Result<Tensor> {
        match &self.branch_attn {
            Some(attn) => {
                let kv = attn.key_values(other_normed)?;
                x + attn.forward(&self.norm.forward(x)?, &kv, None)?
            }
            None => Ok(x.clone()),
        }
    }

    /// Instruction cross-attention sublayer with precomputed keys/values.
    pub fn text_attention(&self, x: &Tensor, kv: &KeyValues, bias: &Tensor) -> Result<Tensor> {
        x + self.text_attn.forward(&self.norm.forward(x)?, kv, Some(bias))?
    }

    /// MLP sublayer.
    pub fn feed_forward(&self, x: &Tensor, m: &Modulation) -> Result<Tensor> {
        let h = modulate(&self.norm.forward(x)?, &m.shift_mlp, &m.scale_mlp)?;
        x + self.mlp.forward(&h)?.broadcast_mul(&m.gate_mlp)?
    }
}
