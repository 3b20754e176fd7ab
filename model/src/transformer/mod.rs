//! The dual-branch coupled flow-matching transformer (paper, "Dual-Branch
//! Coupled Architecture"; `ARCHITECTURE.md`, "The model").
//!
//! * **World-model branch** (width `d_world`): patch tokens of the L_h clean
//!   history latents followed by the K noised future latents, each frame
//!   patchified (`patch_size`) and embedded, plus learned (frame, row, column)
//!   position embeddings (three tables summed, so 7 frames x 4 x 4 patches
//!   need 7 + 4 + 4 rows, not 112). Full bidirectional attention.
//! * **Action-expert branch** (width `d_act`): the clean history patches
//!   projected to `d_act` (its own (frame, row, column) tables) followed by the
//!   K noised action tokens (8-dim -> `d_act`, plus a learned chunk-position
//!   table). Projecting every history patch (rather than pooling) keeps the
//!   spatial layout the policy needs at intersections; at the paper's scale it
//!   is 3 x 49 extra tokens of width 512, small next to the world branch.
//! * **Shared flow time**: tau -> sinusoidal (tau x 1000, `time_embed_dim`
//!   frequencies, DiT) -> per-branch MLP -> SiLU -> adaLN in every block of
//!   both branches and in both output heads. With `pooled_text` (not the
//!   paper's), a linear map of the instruction encoding's masked mean is
//!   added before the final SiLU, so every adaLN also reads the whole
//!   instruction (SD3 / FLUX condition on a pooled text vector the same way);
//!   cross-attention is unchanged. With `history_conditioning` (not the
//!   paper's either), a linear map of the whole flattened clean history is
//!   added the same way: a global view of the frames, which shows the
//!   motion between them at once (Diffusion Policy conditions its denoiser
//!   on the observation through FiLM); the patch tokens are unchanged.
//!   With `odometry_conditioning` (not the paper's), the UAV's odometry
//!   (distance flown, yaw turned since the episode started) enters the same
//!   sum through its own sinusoid + MLP, the way tau does: the progress
//!   along the instruction ("about 175 metres") that three frames cannot
//!   show; `odometry_leg` adds the distance flown since the last turn.
//! * **Layers**: `num_layers` layers; layer i (1-based) with i % N == 0 is a
//!   Dual-Branch Coupling Block (see [`blocks`]), the others are Instruction
//!   Attention Blocks. The `no-coupling` variant builds the coupling layers
//!   without cross-branch attention; `action-only` has no world branch.
//! * **Heads**: adaLN (shift, scale) + linear to the patch vector (world,
//!   future tokens only) or to the 8-dim action velocity (action tokens only).
//!
//! Inference precomputes what does not change across denoising steps:
//! the instruction keys/values of every block ([`TextContext`]) and the
//! embedded clean history tokens ([`HistoryContext`]).

pub mod attention;
pub mod blocks;
pub mod config;

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use attention::{linear, table, KeyValues, Linear, PlainNorm};
use blocks::{modulate, BranchBlock};
pub use config::{DualBranchConfig, Variant};

/// Sinusoidal embedding of tau in [0, 1] (scaled by 1000 like DiT's integer
/// timesteps): `[B]` -> `[B, dim]` as `[cos, sin]`.
pub fn timestep_embedding(tau: &Tensor, dim: usize) -> Result<Tensor> {
    let half = dim / 2;
    let device = tau.device();
    let freqs: Vec<f32> = (0..half).map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp() as f32).collect();
    let freqs = Tensor::from_vec(freqs, (1, half), device)?;
    let args = (tau.to_dtype(DType::F32)? * 1000.0)?.unsqueeze(1)?.broadcast_mul(&freqs)?;
    Tensor::cat(&[args.cos()?, args.sin()?], D::Minus1)
}

/// Sinusoids of the odometry features `[B, F]` (metres, degrees) ->
/// `[B, F * dim]`, each feature embedded like
/// tau but unscaled: periods from 2 pi metres (degrees) to ~63 km, so a few
/// metres and a whole street both show.
pub fn odometry_embedding(odometry: &Tensor, dim: usize) -> Result<Tensor> {
    let (_, n) = odometry.dims2()?;
    let per_feature = (0..n)
        .map(|i| timestep_embedding(&(odometry.narrow(1, i, 1)?.squeeze(1)? / 1000.0)?, dim))
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&per_feature, D::Minus1)
}

/// `[B, F, C, h, w]` -> `[B, F * (h/p) * (w/p), C p p]`, frame-major then row, column.
pub fn patchify(latents: &Tensor, p: usize) -> Result<Tensor> {
    let (b, f, c, h, w) = latents.dims5()?;
    let (hp, wp) = (h / p, w / p);
    latents
        .reshape((b * f, c, hp, p, wp, p))?
        .permute((0, 2, 4, 1, 3, 5))?
        .reshape((b, f * hp * wp, c * p * p))
}

/// Inverse of [`patchify`]: `[B, F * (h/p) * (w/p), C p p]` -> `[B, F, C, h, w]`.
pub fn unpatchify(tokens: &Tensor, frames: usize, c: usize, h: usize, w: usize, p: usize) -> Result<Tensor> {
    let b = tokens.dim(0)?;
    let (hp, wp) = (h / p, w / p);
    tokens
        .reshape((b * frames, hp, wp, c, p, p))?
        .permute((0, 3, 1, 4, 2, 5))?
        .reshape((b, frames, c, h, w))
}

/// Learned (frame, row, column) position embeddings summed: `[F * hp * wp, D]`.
#[derive(Debug, Clone)]
struct GridPositions {
    frame: Tensor,
    row: Tensor,
    col: Tensor,
}

impl GridPositions {
    fn new(frames: usize, rows: usize, cols: usize, width: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            frame: table(frames, width, "pos_frame", vb)?,
            row: table(rows, width, "pos_row", vb)?,
            col: table(cols, width, "pos_col", vb)?,
        })
    }

    /// Embeddings of frames `first .. first + count`, `[count * rows * cols, D]`.
    fn frames(&self, first: usize, count: usize) -> Result<Tensor> {
        let (rows, width) = self.row.dims2()?;
        let cols = self.col.dim(0)?;
        let f = self.frame.narrow(0, first, count)?.reshape((count, 1, 1, width))?;
        let r = self.row.reshape((1, rows, 1, width))?;
        let c = self.col.reshape((1, 1, cols, width))?;
        f.broadcast_add(&r)?.broadcast_add(&c)?.reshape((count * rows * cols, width))
    }
}

/// tau embedding MLP of one branch, optionally joined by the pooled
/// instruction and the flattened history.
#[derive(Debug, Clone)]
struct TimeEmbedding {
    fc1: Linear,
    fc2: Linear,
    /// `text_dim -> width` map of the pooled instruction (`pooled_text`).
    text_pool: Option<Linear>,
    /// `L_h C h w -> width` map of the flattened history (`history_conditioning`).
    history_pool: Option<Linear>,
    /// MLP of the odometry's sinusoids (`odometry_conditioning`).
    odometry: Option<(Linear, Linear)>,
    dim: usize,
}

impl TimeEmbedding {
    fn new(cfg: &DualBranchConfig, width: usize, vb: VarBuilder) -> Result<Self> {
        let optional = |on: bool, from: usize, name: &str| if on { linear(from, width, true, vb.pp(name)).map(Some) } else { Ok(None) };
        Ok(Self {
            fc1: linear(cfg.time_embed_dim, width, true, vb.pp("fc1"))?,
            fc2: linear(width, width, true, vb.pp("fc2"))?,
            text_pool: optional(cfg.pooled_text, cfg.text_dim, "text_pool")?,
            history_pool: optional(cfg.history_conditioning, cfg.flat_history_len(), "history_pool")?,
            odometry: if cfg.odometry_conditioning {
                Some((
                    linear(cfg.odometry_features() * cfg.time_embed_dim, width, true, vb.pp("odometry_fc1"))?,
                    linear(width, width, true, vb.pp("odometry_fc2"))?,
                ))
            } else {
                None
            },
            dim: cfg.time_embed_dim,
        })
    }

    /// `silu(MLP(sinusoid(tau)) [+ W_t pooled_text] [+ W_h flat_history]
    /// [+ MLP(sinusoid(odometry))])`, `[B, D]`: the conditioning every adaLN
    /// reads.
    fn forward(&self, tau: &Tensor, pooled_text: &Tensor, history: &HistoryContext) -> Result<Tensor> {
        let flat_history = &history.flat;
        let mut t = self.fc2.forward(&self.fc1.forward(&timestep_embedding(tau, self.dim)?)?.silu()?)?;
        if let Some(p) = &self.text_pool {
            t = (t + p.forward(pooled_text)?)?;
        }
        if let Some(p) = &self.history_pool {
            t = (t + p.forward(flat_history)?)?;
        }
        if let Some((fc1, fc2)) = &self.odometry {
            let odometry = history.odometry.as_ref().ok_or_else(|| {
                candle_core::Error::Msg("odometry is required by a model with odometry_conditioning".into())
            })?;
            t = (t + fc2.forward(&fc1.forward(&odometry_embedding(odometry, self.dim)?)?.silu()?)?)?;
        }
        t.silu()
    }
}

/// adaLN-modulated output head.
#[derive(Debug, Clone)]
struct OutputHead {
    ada: Linear,
    out: Linear,
    norm: PlainNorm,
    width: usize,
}

impl OutputHead {
    fn new(width: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            ada: linear(width, 2 * width, true, vb.pp("final_ada"))?,
            out: linear(width, out_dim, true, vb.pp("out"))?,
            norm: PlainNorm::default(),
            width,
        })
    }

    fn forward(&self, x: &Tensor, time_silu: &Tensor) -> Result<Tensor> {
        let m = self.ada.forward(time_silu)?.unsqueeze(1)?;
        let shift = m.narrow(2, 0, self.width)?;
        let scale = m.narrow(2, self.width, self.width)?;
        self.out.forward(&modulate(&self.norm.forward(x)?, &shift, &scale)?)
    }
}

/// Input embeddings and head of the world-model branch.
#[derive(Debug, Clone)]
struct WorldStem {
    patch_embed: Linear,
    pos: GridPositions,
    time: TimeEmbedding,
    head: OutputHead,
}

/// Input embeddings and head of the action-expert branch.
#[derive(Debug, Clone)]
struct ActionStem {
    history_embed: Linear,
    history_pos: GridPositions,
    action_embed: Linear,
    action_pos: Tensor,
    time: TimeEmbedding,
    head: OutputHead,
}

/// One layer: the two branch blocks at the same depth.
#[derive(Debug, Clone)]
struct Layer {
    world: Option<BranchBlock>,
    action: BranchBlock,
}

/// The instruction side of a request, prepared once: per-layer keys/values
/// for both branches, the padding bias (`[B, 1, 1, L]`, 0 for real tokens,
/// -1e9 for padding) and the masked mean of the encoding (`[B, D_txt]`).
#[derive(Debug, Clone)]
pub struct TextContext {
    layers: Vec<(Option<KeyValues>, KeyValues)>,
    bias: Tensor,
    pooled: Tensor,
}

impl TextContext {
    /// Batch rows.
    pub fn batch(&self) -> Result<usize> {
        self.bias.dim(0)
    }
}

/// The clean history, embedded once per request: `[B, L_h * T, D]` per
/// branch, flattened (`[B, L_h C h w]`) for `history_conditioning`, and the
/// odometry features (`[B, DualBranchConfig::odometry_features]`) for
/// `odometry_conditioning`.
#[derive(Debug, Clone)]
pub struct HistoryContext {
    world: Option<Tensor>,
    action: Tensor,
    flat: Tensor,
    odometry: Option<Tensor>,
}

/// Velocities predicted by one forward pass.
#[derive(Debug, Clone)]
pub struct Velocity {
    /// `[B, K, C, h, w]` for the future latents (None for `action-only`).
    pub world: Option<Tensor>,
    /// `[B, K, action_dim]`, in normalised action space.
    pub action: Tensor,
}

/// The denoiser g_theta = (g_theta_W, g_theta_A).
#[derive(Debug, Clone)]
pub struct DualBranchTransformer {
    cfg: DualBranchConfig,
    world: Option<WorldStem>,
    action: ActionStem,
    layers: Vec<Layer>,
    device: Device,
}

impl DualBranchTransformer {
    /// Builds (or loads, depending on `vb`) the denoiser. Weight names:
    /// `world.*`, `action.*`, `layers.{i}.world.*`, `layers.{i}.action.*`.
    pub fn new(cfg: &DualBranchConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let (hp, wp) = (cfg.latent_height / cfg.patch_size, cfg.latent_width / cfg.patch_size);
        let world = if cfg.variant.has_world_branch() {
            let vbw = vb.pp("world");
            Some(WorldStem {
                patch_embed: linear(cfg.patch_dim(), cfg.d_world, true, vbw.pp("patch_embed"))?,
                pos: GridPositions::new(cfg.num_frames(), hp, wp, cfg.d_world, &vbw)?,
                time: TimeEmbedding::new(cfg, cfg.d_world, vbw.pp("time"))?,
                head: OutputHead::new(cfg.d_world, cfg.patch_dim(), vbw.clone())?,
            })
        } else {
            None
        };
        let vba = vb.pp("action");
        let action = ActionStem {
            history_embed: linear(cfg.patch_dim(), cfg.d_act, true, vba.pp("history_embed"))?,
            history_pos: GridPositions::new(cfg.history_length, hp, wp, cfg.d_act, &vba.pp("history"))?,
            action_embed: linear(cfg.action_dim, cfg.d_act, true, vba.pp("action_embed"))?,
            action_pos: table(cfg.chunk_length, cfg.d_act, "action_pos", &vba)?,
            time: TimeEmbedding::new(cfg, cfg.d_act, vba.pp("time"))?,
            head: OutputHead::new(cfg.d_act, cfg.action_dim, vba.clone())?,
        };
        let mut layers = Vec::with_capacity(cfg.num_layers);
        for i in 0..cfg.num_layers {
            let coupled = cfg.variant.has_coupling() && cfg.is_coupling_layer(i);
            let vbl = vb.pp("layers").pp(i);
            let world = if cfg.variant.has_world_branch() {
                Some(BranchBlock::new(
                    cfg.d_world,
                    cfg.world_heads,
                    cfg.text_dim,
                    cfg.mlp_ratio,
                    coupled.then_some(cfg.d_act),
                    vbl.pp("world"),
                )?)
            } else {
                None
            };
            let action = BranchBlock::new(
                cfg.d_act,
                cfg.act_heads,
                cfg.text_dim,
                cfg.mlp_ratio,
                coupled.then_some(cfg.d_world),
                vbl.pp("action"),
            )?;
            layers.push(Layer { world, action });
        }
        Ok(Self { cfg: cfg.clone(), world, action, layers, device: vb.device().clone() })
    }

    /// The shape this denoiser was built with.
    pub fn config(&self) -> &DualBranchConfig {
        &self.cfg
    }

    /// The device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Instruction keys/values of every block. `text`: `[B, L, D_txt]`;
    /// `mask`: `[B, L]` f32, 1 for real tokens and 0 for padding.
    pub fn prepare_text(&self, text: &Tensor, mask: &Tensor) -> Result<TextContext> {
        let (b, l) = mask.dims2()?;
        let mask = mask.to_dtype(DType::F32)?;
        let bias = ((&mask - 1.0)? * 1e9)?.reshape((b, 1, 1, l))?;
        // Masked mean over real tokens (a row with none pools to zero).
        let count = mask.sum_keepdim(1)?.clamp(1.0, f64::INFINITY)?;
        let pooled = text.broadcast_mul(&mask.unsqueeze(2)?)?.sum(1)?.broadcast_div(&count)?;
        let mut layers = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let w = match &layer.world {
                Some(block) => Some(block.text_key_values(text)?),
                None => None,
            };
            layers.push((w, layer.action.text_key_values(text)?));
        }
        Ok(TextContext { layers, bias, pooled })
    }

    /// Embeds the clean history latents `[B, L_h, C, h, w]` for both
    /// branches (no odometry: see [`Self::prepare_observation`]).
    pub fn prepare_history(&self, history: &Tensor) -> Result<HistoryContext> {
        self.prepare_observation(history, None)
    }

    /// [`Self::prepare_history`] with the odometry features `[B,
    /// DualBranchConfig::odometry_features]` that `odometry_conditioning` reads (ignored by a
    /// model without it; its absence is an error in [`Self::forward`] of a
    /// model with it).
    pub fn prepare_observation(&self, history: &Tensor, odometry: Option<&Tensor>) -> Result<HistoryContext> {
        let cfg = &self.cfg;
        let patches = patchify(history, cfg.patch_size)?;
        let world = match &self.world {
            Some(stem) => {
                let pos = stem.pos.frames(0, cfg.history_length)?;
                Some(stem.patch_embed.forward(&patches)?.broadcast_add(&pos)?)
            }
            None => None,
        };
        let pos = self.action.history_pos.frames(0, cfg.history_length)?;
        let action = self.action.history_embed.forward(&patches)?.broadcast_add(&pos)?;
        let odometry = match odometry {
            Some(o) if cfg.odometry_conditioning => {
                let want = [history.dim(0)?, cfg.odometry_features()];
                if o.dims() != want {
                    candle_core::bail!("odometry features {:?}, expected {want:?}", o.dims());
                }
                Some(o.to_dtype(DType::F32)?)
            }
            _ => None,
        };
        Ok(HistoryContext { world, action, flat: history.flatten_from(1)?, odometry })
    }

    /// One denoiser evaluation. `noisy_future`: `[B, K, C, h, w]` (required
    /// unless `action-only`); `noisy_actions`: `[B, K, 8]` normalised;
    /// `tau`: `[B]` in [0, 1] (1 = pure noise).
    pub fn forward(
        &self,
        history: &HistoryContext,
        text: &TextContext,
        noisy_future: Option<&Tensor>,
        noisy_actions: &Tensor,
        tau: &Tensor,
    ) -> Result<Velocity> {
        let cfg = &self.cfg;
        let history_tokens = cfg.history_length * cfg.tokens_per_frame();

        // World branch input: [clean history ; noised future] tokens.
        let (mut x_w, t_w) = match (&self.world, &history.world) {
            (Some(stem), Some(hist)) => {
                let future = noisy_future.ok_or_else(|| {
                    candle_core::Error::Msg("noisy_future is required by a model with a world branch".into())
                })?;
                let pos = stem.pos.frames(cfg.history_length, cfg.chunk_length)?;
                let fut = stem.patch_embed.forward(&patchify(future, cfg.patch_size)?)?.broadcast_add(&pos)?;
                (Some(Tensor::cat(&[hist, &fut], 1)?), Some(stem.time.forward(tau, &text.pooled, history)?))
            }
            _ => (None, None),
        };

        // Action branch input: [projected clean history ; noised action] tokens.
        let acts = self.action.action_embed.forward(noisy_actions)?.broadcast_add(&self.action.action_pos)?;
        let mut x_a = Tensor::cat(&[&history.action, &acts], 1)?;
        let t_a = self.action.time.forward(tau, &text.pooled, history)?;

        for (layer, (text_w, text_a)) in self.layers.iter().zip(&text.layers) {
            let m_a = layer.action.modulation(&t_a)?;
            match (&layer.world, x_w.as_ref(), t_w.as_ref(), text_w) {
                (Some(wb), Some(xw), Some(tw), Some(text_w)) => {
                    let m_w = wb.modulation(tw)?;
                    let coupled = wb.is_coupled() && layer.action.is_coupled();
                    // Coupling reads the other branch's block input, taken before self-attention.
                    let (src_w, src_a) = if coupled {
                        (Some(wb.normed(xw)?), Some(layer.action.normed(&x_a)?))
                    } else {
                        (None, None)
                    };
                    let mut hw = wb.self_attention(xw, &m_w)?;
                    let mut ha = layer.action.self_attention(&x_a, &m_a)?;
                    if let (Some(src_w), Some(src_a)) = (&src_w, &src_a) {
                        hw = wb.branch_attention(&hw, src_a)?;
                        ha = layer.action.branch_attention(&ha, src_w)?;
                    }
                    hw = wb.text_attention(&hw, text_w, &text.bias)?;
                    ha = layer.action.text_attention(&ha, text_a, &text.bias)?;
                    x_w = Some(wb.feed_forward(&hw, &m_w)?);
                    x_a = layer.action.feed_forward(&ha, &m_a)?;
                }
                _ => {
                    let ha = layer.action.self_attention(&x_a, &m_a)?;
                    let ha = layer.action.text_attention(&ha, text_a, &text.bias)?;
                    x_a = layer.action.feed_forward(&ha, &m_a)?;
                }
            }
        }

        let world = match (&self.world, &x_w, &t_w) {
            (Some(stem), Some(xw), Some(tw)) => {
                let future = xw.narrow(1, history_tokens, cfg.chunk_length * cfg.tokens_per_frame())?;
                let patches = stem.head.forward(&future, tw)?;
                Some(unpatchify(
                    &patches,
                    cfg.chunk_length,
                    cfg.latent_channels,
                    cfg.latent_height,
                    cfg.latent_width,
                    cfg.patch_size,
                )?)
            }
            _ => None,
        };
        let action_tokens = x_a.narrow(1, history_tokens, cfg.chunk_length)?;
        let action = self.action.head.forward(&action_tokens, &t_a)?;
        Ok(Velocity { world, action })
    }
}

/// Analytic counts (parameters, FLOPs) of a [`DualBranchConfig`], so the
/// `paper` preset can be sized without allocating its billions of weights.
impl DualBranchConfig {
    fn linear_params(i: usize, o: usize) -> usize {
        i * o + o
    }

    fn block_params(&self, width: usize, other: Option<usize>) -> usize {
        let l = Self::linear_params;
        let mut n = l(width, 6 * width) // adaLN
            + l(width, 3 * width) + l(width, width) // self-attention
            + l(width, width) + l(self.text_dim, 2 * width) + l(width, width) // text cross-attention
            + l(width, self.mlp_ratio * width) + l(self.mlp_ratio * width, width);
        if let Some(o) = other {
            n += l(width, width) + l(o, 2 * width) + l(width, width);
        }
        n
    }

    /// The pooled-instruction, flattened-history and odometry maps of one
    /// branch's time embedding (0 when off).
    fn global_conditioning_params(&self, width: usize) -> usize {
        let l = Self::linear_params;
        (if self.pooled_text { l(self.text_dim, width) } else { 0 })
            + (if self.history_conditioning { l(self.flat_history_len(), width) } else { 0 })
            + (if self.odometry_conditioning { l(self.odometry_features() * self.time_embed_dim, width) + l(width, width) } else { 0 })
    }

    /// Parameters of the world-model branch (stem, head and its half of every layer).
    pub fn world_params(&self) -> usize {
        if !self.variant.has_world_branch() {
            return 0;
        }
        let l = Self::linear_params;
        let (hp, wp) = (self.latent_height / self.patch_size, self.latent_width / self.patch_size);
        let d = self.d_world;
        let stem = l(self.patch_dim(), d)
            + (self.num_frames() + hp + wp) * d
            + l(self.time_embed_dim, d)
            + l(d, d)
            + self.global_conditioning_params(d)
            + l(d, 2 * d)
            + l(d, self.patch_dim());
        let layers: usize = (0..self.num_layers)
            .map(|i| {
                let coupled = self.variant.has_coupling() && self.is_coupling_layer(i);
                self.block_params(d, coupled.then_some(self.d_act))
            })
            .sum();
        stem + layers
    }

    /// Parameters of the action-expert branch.
    pub fn action_params(&self) -> usize {
        let l = Self::linear_params;
        let (hp, wp) = (self.latent_height / self.patch_size, self.latent_width / self.patch_size);
        let d = self.d_act;
        let stem = l(self.patch_dim(), d)
            + (self.history_length + hp + wp) * d
            + l(self.action_dim, d)
            + self.chunk_length * d
            + l(self.time_embed_dim, d)
            + l(d, d)
            + self.global_conditioning_params(d)
            + l(d, 2 * d)
            + l(d, self.action_dim);
        let layers: usize = (0..self.num_layers)
            .map(|i| {
                let coupled = self.variant.has_coupling() && self.is_coupling_layer(i);
                self.block_params(d, coupled.then_some(self.d_world))
            })
            .sum();
        stem + layers
    }

    /// Matmul FLOPs (2 per multiply-add) of one denoiser forward at batch
    /// `batch` with `text_len` instruction tokens, excluding what is
    /// precomputed once per request (instruction K/V, history embedding).
    pub fn matmul_flops_per_step(&self, batch: usize, text_len: usize) -> f64 {
        let mm = |m: usize, k: usize, n: usize| 2.0 * m as f64 * k as f64 * n as f64;
        let r = self.mlp_ratio;
        // Token-wise linear layers, attention products, adaLN, per branch block.
        let block = |n: usize, d: usize, other: Option<(usize, usize)>| {
            let mut f = mm(n, d, 3 * d) + mm(n, d, d) // self-attn projections
                + 2.0 * mm(n, d, n) // QK^T and PV
                + mm(n, d, d) + mm(n, d, d) + 2.0 * mm(n, d, text_len) // text cross-attn
                + mm(n, d, r * d) + mm(n, r * d, d) // MLP
                + mm(1, d, 6 * d); // adaLN
            if let Some((no, dother)) = other {
                f += mm(n, d, d) + mm(n, d, d) + mm(no, dother, 2 * d) + 2.0 * mm(n, d, no);
            }
            f
        };
        let nw = self.world_tokens();
        let na = self.action_branch_tokens();
        let mut total = 0.0;
        for i in 0..self.num_layers {
            let coupled = self.variant.has_coupling() && self.is_coupling_layer(i);
            if self.variant.has_world_branch() {
                total += block(nw, self.d_world, coupled.then_some((na, self.d_act)));
            }
            total += block(na, self.d_act, coupled.then_some((nw, self.d_world)));
        }
        // Stems and heads (future patches and action tokens).
        let future = self.chunk_length * self.tokens_per_frame();
        if self.variant.has_world_branch() {
            total += mm(future, self.patch_dim(), self.d_world) + mm(future, self.d_world, self.patch_dim());
        }
        total += mm(self.chunk_length, self.action_dim, self.d_act) + mm(self.chunk_length, self.d_act, self.action_dim);
        total * batch as f64
    }
}
