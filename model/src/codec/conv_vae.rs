//! A small convolutional VAE: the frame codec of the `tiny` and `small` presets.
//!
//! The shape follows the Stable-Diffusion / LTX family, cut down so the trainer
//! can fit it on simulator frames on a 2-core CPU in well under an hour:
//!
//! ```text
//! encoder: x*2-1 -> conv_in -> for each level i: num_res_blocks ResBlocks
//!          (+ stride-2 conv, except after the last level) -> mid ResBlock
//!          -> GroupNorm -> SiLU -> conv_out (2 * latent_channels: mean, logvar)
//! decoder: conv_in -> mid ResBlock -> for each level i, deepest first:
//!          num_res_blocks ResBlocks (+ nearest x2 upsample and conv, except at
//!          level 0) -> GroupNorm -> SiLU -> conv_out (3) -> (y+1)/2
//! ```
//!
//! No attention blocks: at 64x64 they buy little and cost the encode latency
//! budget (a few ms per frame on CPU). Every convolution is im2col plus one
//! matmul (see `Conv` and the `im2col` module), for training and inference
//! alike: candle's conv backward (`conv_transpose2d` on CPU) is far slower
//! than its forward, and its forward's gather was slow at these shapes.
//! Upsampling is nearest x2 by broadcast + reshape. Every op on the training
//! path has a backward: the im2col kernel's own (col2im), `matmul`,
//! `broadcast_as`, `candle_nn::GroupNorm` (composed from elementary ops, not
//! a fused kernel), `silu`, `exp`. The gradient test in `tests/codec_vae.rs`
//! guards this.
//!
//! Weight names (under the prefix the caller gives `ConvVae::new`, by
//! convention [`CONV_VAE_PREFIX`] = `"vae"`):
//!
//! * `encoder.conv_in`, `encoder.down.{i}.res.{j}.{norm1,conv1,norm2,conv2,skip}`,
//!   `encoder.down.{i}.downsample`, `encoder.mid.*`, `encoder.norm_out`,
//!   `encoder.conv_out`;
//! * `decoder.conv_in`, `decoder.mid.*`, `decoder.up.{i}.res.{j}.*`,
//!   `decoder.up.{i}.upsample`, `decoder.norm_out`, `decoder.conv_out`;
//! * `latent_stats.mean`, `latent_stats.std` (`[latent_channels]`, not trained:
//!   set by [`ConvVae::set_latent_stats`] after fitting).
//!
//! Convs have `.weight` and `.bias`; GroupNorms `.weight` and `.bias`.

use std::path::Path;

use candle_core::{bail, DType, Device, Result, Tensor, Var, D};
use candle_nn::{Conv2d, Conv2dConfig, GroupNorm, Module, VarBuilder, VarMap};

use super::im2col::{im2col, Im2ColParams};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::FrameCodec;

/// [`FrameCodec::name`] of [`ConvVae`].
pub const CONV_VAE_NAME: &str = "worldfly-conv-vae";

/// Conventional VarBuilder prefix of the VAE's weights inside a model
/// directory's `model.safetensors` (so its tensors read `vae.encoder.*`,
/// `vae.decoder.*`, `vae.latent_stats.mean`, `vae.latent_stats.std`).
pub const CONV_VAE_PREFIX: &str = "vae";

/// Smallest per-channel latent std accepted when fitting statistics: a channel
/// the encoder left (nearly) constant must not blow up under normalisation.
pub const MIN_LATENT_STD: f32 = 1e-3;

/// Range the predicted log-variance is clamped to (as in diffusers'
/// `DiagonalGaussianDistribution`), so `exp(logvar)` cannot overflow early in
/// training.
const LOGVAR_RANGE: (f64, f64) = (-30.0, 20.0);

/// GroupNorm epsilon (the diffusers VAE value).
const NORM_EPS: f64 = 1e-6;

/// Reconstruction term of the VAE training loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReconLoss {
    /// Mean squared error per pixel value in `[0, 1]` (what PSNR measures).
    #[default]
    Mse,
    /// Mean absolute error per pixel value; sharper edges, slower start.
    L1,
}

/// Hyper-parameters of [`ConvVae`], stored in the model directory's
/// `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvVaeConfig {
    /// `[H, W]` of input frames; frames are resized to this before encoding.
    pub image_size: [usize; 2],
    /// Channels of the first level; level `i` has
    /// `base_channels * channel_multipliers[i]`.
    pub base_channels: usize,
    /// One entry per resolution level. A stride-2 downsample follows every
    /// level but the last, so the spatial factor is `2^(levels - 1)`.
    pub channel_multipliers: Vec<usize>,
    /// Residual blocks per level, in the encoder and in the decoder.
    pub num_res_blocks: usize,
    /// Channels of the latent (the encoder outputs twice that: mean, logvar).
    pub latent_channels: usize,
    /// GroupNorm groups; must divide every level's channel count.
    pub norm_groups: usize,
    /// Weight of the KL term (per latent element) against the reconstruction
    /// term (per pixel value). Small: the latent only needs to stay smooth
    /// and bounded for flow matching, not match a unit Gaussian.
    pub kl_weight: f64,
    /// Reconstruction loss.
    #[serde(default)]
    pub recon_loss: ReconLoss,
}

/// Why a [`ConvVaeConfig`] cannot build a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConvVaeConfigError {
    /// A size or count field is zero.
    #[error("conv VAE config: `{0}` must be positive")]
    Zero(&'static str),
    /// `channel_multipliers` is empty or contains a zero.
    #[error("conv VAE config: channel_multipliers must be non-empty and positive")]
    BadMultipliers,
    /// The image does not divide by the downsample factor.
    #[error("conv VAE config: image {h}x{w} is not divisible by the downsample factor {factor}")]
    ImageNotDivisible {
        /// Image height.
        h: usize,
        /// Image width.
        w: usize,
        /// `2^(levels - 1)`.
        factor: usize,
    },
    /// `norm_groups` does not divide some level's channel count.
    #[error("conv VAE config: norm_groups {groups} does not divide {channels} channels")]
    GroupsDontDivide {
        /// Configured groups.
        groups: usize,
        /// Offending channel count.
        channels: usize,
    },
    /// `kl_weight` is negative or not finite.
    #[error("conv VAE config: kl_weight {0} must be finite and >= 0")]
    BadKlWeight(f64),
}

impl ConvVaeConfig {
    /// Test preset: 32x32 frames -> 4 x 8 x 8 latents (factor 4). Channels
    /// 8/16/16, one res block per level: about 40 k parameters, so a
    /// forward+backward step on a handful of frames takes milliseconds and the
    /// overfit test finishes in seconds in a debug build.
    pub fn tiny() -> Self {
        Self {
            image_size: [32, 32],
            base_channels: 8,
            channel_multipliers: vec![1, 2, 2],
            num_res_blocks: 1,
            latent_channels: 4,
            norm_groups: 4,
            kl_weight: 1e-4,
            recon_loss: ReconLoss::Mse,
        }
    }

    /// Bundled-default preset: 64x64 frames -> 8 x 8 x 8 latents (factor 8).
    ///
    /// Why these sizes: 64x64 is enough to see streets, buildings and the sky
    /// line of simulator frames; an 8x8 latent patchified 2x2 gives 16 tokens
    /// per frame, 112 world tokens for 3 history + 4 future frames (the size
    /// the `small` world model is budgeted for). 8 latent channels keep the
    /// paper's compression ratio (LTX-Video: 128 x 7 x 7 for 224x224x3, 1/24;
    /// here 8x8x8 for 64x64x3, also 1/24). Channels 16/32/32/64 with one res
    /// block per level: the cost is dominated by the 64x64 level, so channels
    /// are kept low there (24 base channels measured ~2.3x slower).
    pub fn small() -> Self {
        Self {
            image_size: [64, 64],
            base_channels: 16,
            channel_multipliers: vec![1, 2, 2, 4],
            num_res_blocks: 1,
            latent_channels: 8,
            norm_groups: 8,
            kl_weight: 1e-4,
            recon_loss: ReconLoss::Mse,
        }
    }

    /// Spatial downsample factor `2^(levels - 1)`.
    pub fn downsample_factor(&self) -> usize {
        1usize << self.channel_multipliers.len().saturating_sub(1)
    }

    /// `(h, w)` of the latent for [`ConvVaeConfig::image_size`].
    pub fn latent_size(&self) -> (usize, usize) {
        let f = self.downsample_factor();
        (self.image_size[0] / f, self.image_size[1] / f)
    }

    /// Checks that the config builds a consistent model.
    pub fn validate(&self) -> std::result::Result<(), ConvVaeConfigError> {
        let [h, w] = self.image_size;
        for (name, v) in [
            ("image_size[0]", h),
            ("image_size[1]", w),
            ("base_channels", self.base_channels),
            ("latent_channels", self.latent_channels),
            ("norm_groups", self.norm_groups),
        ] {
            if v == 0 {
                return Err(ConvVaeConfigError::Zero(name));
            }
        }
        // At most 16 levels: the downsample factor 2^(levels - 1) must fit.
        if self.channel_multipliers.is_empty() || self.channel_multipliers.len() > 16 || self.channel_multipliers.contains(&0) {
            return Err(ConvVaeConfigError::BadMultipliers);
        }
        let factor = self.downsample_factor();
        if h % factor != 0 || w % factor != 0 {
            return Err(ConvVaeConfigError::ImageNotDivisible { h, w, factor });
        }
        for m in &self.channel_multipliers {
            let channels = self.base_channels * m;
            if channels % self.norm_groups != 0 {
                return Err(ConvVaeConfigError::GroupsDontDivide {
                    groups: self.norm_groups,
                    channels,
                });
            }
        }
        if !self.kl_weight.is_finite() || self.kl_weight < 0.0 {
            return Err(ConvVaeConfigError::BadKlWeight(self.kl_weight));
        }
        Ok(())
    }

    fn level_channels(&self, level: usize) -> usize {
        self.base_channels * self.channel_multipliers[level]
    }
}

/// Per-channel statistics of raw posterior means, used to normalise latents
/// to roughly zero mean and unit variance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatentStats {
    /// Mean of each latent channel.
    pub mean: Vec<f32>,
    /// Standard deviation of each latent channel (at least [`MIN_LATENT_STD`]).
    pub std: Vec<f32>,
}

impl LatentStats {
    /// The identity normalisation (mean 0, std 1) for `channels` channels;
    /// what a freshly initialised VAE uses until stats are fitted.
    pub fn identity(channels: usize) -> Self {
        Self {
            mean: vec![0.0; channels],
            std: vec![1.0; channels],
        }
    }
}

/// Scalar terms of one VAE training step (each a 0-dim tensor on the model's
/// device; call `total.backward()`).
#[derive(Debug, Clone)]
pub struct VaeLoss {
    /// `recon + kl_weight * kl`.
    pub total: Tensor,
    /// Reconstruction loss per pixel value ([`ReconLoss`]).
    pub recon: Tensor,
    /// KL(q(z|x) || N(0, I)) averaged per latent element.
    pub kl: Tensor,
}

fn conv(in_c: usize, out_c: usize, kernel: usize, stride: usize, vb: VarBuilder) -> Result<Conv> {
    let cfg = Conv2dConfig {
        padding: kernel / 2,
        stride,
        ..Default::default()
    };
    let inner = candle_nn::conv2d(in_c, out_c, kernel, cfg, vb)?;
    Ok(Conv {
        inner,
        kernel,
        stride,
    })
}

/// A `kernel x kernel` convolution ("same" padding, stride 1 or 2), run as
/// im2col ([`super::im2col`]) and one matmul with the flattened weight, for
/// training and inference alike. Why not candle's `conv2d`: its backward
/// goes through `conv_transpose2d`, whose CPU kernel made a training step
/// about 10x its forward, and its forward's im2col gather was most of the
/// encoder's time at these channel counts (see the `im2col` module docs).
#[derive(Debug, Clone)]
struct Conv {
    inner: Conv2d,
    kernel: usize,
    stride: usize,
}

impl Conv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let (k, s) = (self.kernel, self.stride);
        if h % s != 0 || w % s != 0 {
            bail!("conv: input {h}x{w} not divisible by stride {s}")
        }
        let (oh, ow) = (h / s, w / s);
        let weight = self.inner.weight();
        let o = weight.dim(0)?;
        let cols = if k == 1 && s == 1 {
            x.reshape((b, c, h * w))?
        } else {
            im2col(x, Im2ColParams { kernel: k, stride: s, padding: k / 2 })?
        };
        // [O, C*k*k] x [B, C*k*k, oh*ow] -> [B, O, oh*ow]: already NCHW.
        let wm = weight.reshape((o, c * k * k))?;
        let y = wm.broadcast_matmul(&cols)?.reshape((b, o, oh, ow))?;
        match self.inner.bias() {
            Some(bias) => y.broadcast_add(&bias.reshape((1, o, 1, 1))?),
            None => Ok(y),
        }
    }
}

/// Nearest-neighbour x2 upsampling as broadcast + reshape: differentiable
/// (the backward is a sum) and cheaper than candle's `upsample_nearest2d`,
/// whose backward runs a grouped conv with one group per channel.
fn upsample2x(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h, 1, w, 1))?
        .broadcast_as((b, c, h, 2, w, 2))?
        .reshape((b, c, 2 * h, 2 * w))
}

/// Pre-activation residual block: GroupNorm -> SiLU -> conv, twice, plus a
/// 1x1 conv on the skip path when the channel count changes.
#[derive(Debug, Clone)]
struct ResBlock {
    norm1: GroupNorm,
    conv1: Conv,
    norm2: GroupNorm,
    conv2: Conv,
    skip: Option<Conv>,
}

impl ResBlock {
    fn new(in_c: usize, out_c: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        let skip = if in_c != out_c {
            Some(conv(in_c, out_c, 1, 1, vb.pp("skip"))?)
        } else {
            None
        };
        Ok(Self {
            norm1: candle_nn::group_norm(groups, in_c, NORM_EPS, vb.pp("norm1"))?,
            conv1: conv(in_c, out_c, 3, 1, vb.pp("conv1"))?,
            norm2: candle_nn::group_norm(groups, out_c, NORM_EPS, vb.pp("norm2"))?,
            conv2: conv(out_c, out_c, 3, 1, vb.pp("conv2"))?,
            skip,
        })
    }
}

impl ResBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward(&self.norm1.forward(x)?.silu()?)?;
        let h = self.conv2.forward(&self.norm2.forward(&h)?.silu()?)?;
        match &self.skip {
            Some(skip) => skip.forward(x)? + h,
            None => x + h,
        }
    }
}

#[derive(Debug, Clone)]
struct Level {
    res: Vec<ResBlock>,
    /// Stride-2 conv (encoder) or nearest-x2 + conv (decoder); `None` at the
    /// level where the resolution does not change.
    resample: Option<Conv>,
}

#[derive(Debug, Clone)]
struct Encoder {
    conv_in: Conv,
    levels: Vec<Level>,
    mid: ResBlock,
    norm_out: GroupNorm,
    conv_out: Conv,
}

impl Encoder {
    fn new(cfg: &ConvVaeConfig, vb: VarBuilder) -> Result<Self> {
        let n = cfg.channel_multipliers.len();
        let conv_in = conv(3, cfg.level_channels(0), 3, 1, vb.pp("conv_in"))?;
        let mut levels = Vec::with_capacity(n);
        let mut ch = cfg.level_channels(0);
        for i in 0..n {
            let vbl = vb.pp("down").pp(i);
            let out_c = cfg.level_channels(i);
            let mut res = Vec::with_capacity(cfg.num_res_blocks);
            for j in 0..cfg.num_res_blocks {
                res.push(ResBlock::new(ch, out_c, cfg.norm_groups, vbl.pp("res").pp(j))?);
                ch = out_c;
            }
            // A level with zero res blocks still has to reach its width.
            let resample = if i + 1 < n {
                Some(conv(ch, ch, 3, 2, vbl.pp("downsample"))?)
            } else {
                None
            };
            levels.push(Level { res, resample });
        }
        let mid = ResBlock::new(ch, ch, cfg.norm_groups, vb.pp("mid"))?;
        let norm_out = candle_nn::group_norm(cfg.norm_groups, ch, NORM_EPS, vb.pp("norm_out"))?;
        let conv_out = conv(ch, 2 * cfg.latent_channels, 3, 1, vb.pp("conv_out"))?;
        Ok(Self {
            conv_in,
            levels,
            mid,
            norm_out,
            conv_out,
        })
    }

    /// `x` in `[-1, 1]` -> moments `[B, 2C, h, w]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.conv_in.forward(x)?;
        for level in &self.levels {
            for block in &level.res {
                h = block.forward(&h)?;
            }
            if let Some(down) = &level.resample {
                h = down.forward(&h)?;
            }
        }
        let h = self.mid.forward(&h)?;
        self.conv_out.forward(&self.norm_out.forward(&h)?.silu()?)
    }
}

#[derive(Debug, Clone)]
struct Decoder {
    conv_in: Conv,
    mid: ResBlock,
    /// Deepest level first (execution order).
    levels: Vec<Level>,
    norm_out: GroupNorm,
    conv_out: Conv,
}

impl Decoder {
    fn new(cfg: &ConvVaeConfig, vb: VarBuilder) -> Result<Self> {
        let n = cfg.channel_multipliers.len();
        let mut ch = cfg.level_channels(n - 1);
        let conv_in = conv(cfg.latent_channels, ch, 3, 1, vb.pp("conv_in"))?;
        let mid = ResBlock::new(ch, ch, cfg.norm_groups, vb.pp("mid"))?;
        let mut levels = Vec::with_capacity(n);
        for i in (0..n).rev() {
            let vbl = vb.pp("up").pp(i);
            let out_c = cfg.level_channels(i);
            let mut res = Vec::with_capacity(cfg.num_res_blocks);
            for j in 0..cfg.num_res_blocks {
                res.push(ResBlock::new(ch, out_c, cfg.norm_groups, vbl.pp("res").pp(j))?);
                ch = out_c;
            }
            let resample = if i > 0 {
                Some(conv(ch, ch, 3, 1, vbl.pp("upsample"))?)
            } else {
                None
            };
            levels.push(Level { res, resample });
        }
        let norm_out = candle_nn::group_norm(cfg.norm_groups, ch, NORM_EPS, vb.pp("norm_out"))?;
        let conv_out = conv(ch, 3, 3, 1, vb.pp("conv_out"))?;
        Ok(Self {
            conv_in,
            mid,
            levels,
            norm_out,
            conv_out,
        })
    }

    /// Raw latents `[B, C, h, w]` -> image in `[-1, 1]` (unclamped).
    fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let h = self.conv_in.forward(z)?;
        let mut h = self.mid.forward(&h)?;
        for level in &self.levels {
            for block in &level.res {
                h = block.forward(&h)?;
            }
            if let Some(up) = &level.resample {
                h = up.forward(&upsample2x(&h)?)?;
            }
        }
        self.conv_out.forward(&self.norm_out.forward(&h)?.silu()?)
    }
}

/// The WorldFly convolutional frame VAE (see the module docs).
#[derive(Debug, Clone)]
pub struct ConvVae {
    cfg: ConvVaeConfig,
    encoder: Encoder,
    decoder: Decoder,
    /// `[C]`; shares storage with the VarMap variable when built from one, so
    /// [`ConvVae::set_latent_stats`] updates it in place.
    latent_mean: Tensor,
    /// `[C]`, like `latent_mean`.
    latent_std: Tensor,
    /// Full VarBuilder names of the two stats tensors.
    stats_names: [String; 2],
    /// Prefix the model was built under (`""` for none).
    prefix: String,
    dtype: DType,
    device: Device,
}

impl ConvVae {
    /// Builds the VAE from `vb` (weights under `vb`'s prefix; by convention
    /// `vb.pp(CONV_VAE_PREFIX)`). With a `VarMap`-backed builder this creates
    /// fresh trainable variables plus the `latent_stats.*` buffers (identity
    /// normalisation); with a safetensors-backed one it loads them, and fails
    /// if any tensor, the stats included, is missing or has the wrong shape.
    pub fn new(cfg: ConvVaeConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let encoder = Encoder::new(&cfg, vb.pp("encoder"))?;
        let decoder = Decoder::new(&cfg, vb.pp("decoder"))?;
        let c = cfg.latent_channels;
        let vbs = vb.pp("latent_stats");
        let latent_mean = vbs.get_with_hints(c, "mean", candle_nn::Init::Const(0.0))?;
        let latent_std = vbs.get_with_hints(c, "std", candle_nn::Init::Const(1.0))?;
        let stats_names = [
            vbs.pp("mean").prefix(),
            vbs.pp("std").prefix(),
        ];
        Ok(Self {
            cfg,
            encoder,
            decoder,
            latent_mean,
            latent_std,
            stats_names,
            prefix: vb.prefix(),
            dtype: vb.dtype(),
            device: vb.device().clone(),
        })
    }

    /// Loads a VAE from safetensors files (memory-mapped), with its tensors
    /// under `prefix` (e.g. [`CONV_VAE_PREFIX`], or `""` for a VAE-only file).
    pub fn load<P: AsRef<Path>>(
        cfg: ConvVaeConfig,
        weights: &[P],
        prefix: &str,
        device: &Device,
    ) -> Result<Self> {
        let files: Vec<&Path> = weights.iter().map(|p| p.as_ref()).collect();
        // SAFETY: the files are mapped read-only; the caller must not modify
        // or truncate them while the VAE is alive (model directories are
        // immutable once written).
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&files, DType::F32, device)? };
        let vb = if prefix.is_empty() { vb } else { vb.pp(prefix) };
        Self::new(cfg, vb)
    }

    /// The configuration this VAE was built with.
    pub fn config(&self) -> &ConvVaeConfig {
        &self.cfg
    }

    /// Device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Full names of the two normalisation buffers
    /// (`<prefix>.latent_stats.mean`, `<prefix>.latent_stats.std`).
    pub fn latent_stats_names(&self) -> [&str; 2] {
        [&self.stats_names[0], &self.stats_names[1]]
    }

    /// The VAE's trainable variables in `varmap`: every variable under this
    /// VAE's prefix except the `latent_stats.*` buffers. Give these (not
    /// `varmap.all_vars()`) to the optimiser.
    pub fn trainable_vars(&self, varmap: &VarMap) -> Result<Vec<Var>> {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        let dotted = format!("{}.", self.prefix);
        let mut named: Vec<(&String, &Var)> = data
            .iter()
            .filter(|(name, _)| self.prefix.is_empty() || name.starts_with(&dotted))
            .filter(|(name, _)| !self.stats_names.contains(name))
            .collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        Ok(named.into_iter().map(|(_, v)| v.clone()).collect())
    }

    /// Current normalisation statistics.
    pub fn latent_stats(&self) -> Result<LatentStats> {
        Ok(LatentStats {
            mean: self.latent_mean.to_dtype(DType::F32)?.to_vec1()?,
            std: self.latent_std.to_dtype(DType::F32)?.to_vec1()?,
        })
    }

    fn check_stats(&self, stats: &LatentStats) -> Result<()> {
        let c = self.cfg.latent_channels;
        if stats.mean.len() != c || stats.std.len() != c {
            bail!(
                "latent stats have {} / {} channels, the VAE has {c}",
                stats.mean.len(),
                stats.std.len()
            )
        }
        if stats.mean.iter().any(|m| !m.is_finite())
            || stats.std.iter().any(|s| !s.is_finite() || *s <= 0.0)
        {
            bail!("latent stats must be finite with positive std")
        }
        Ok(())
    }

    /// Writes `stats` into the `latent_stats.*` variables of `varmap` (the one
    /// this VAE was built from), so `varmap.save(..)` stores them with the
    /// weights and this VAE uses them at once.
    pub fn set_latent_stats(&self, stats: &LatentStats, varmap: &VarMap) -> Result<()> {
        self.check_stats(stats)?;
        let data = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        let values = [&stats.mean, &stats.std];
        for (name, value) in self.stats_names.iter().zip(values) {
            let var = data.get(name).ok_or_else(|| {
                candle_core::Error::Msg(format!("VarMap has no variable `{name}`"))
            })?;
            let t = Tensor::from_slice(value, value.len(), &self.device)?.to_dtype(self.dtype)?;
            var.set(&t)?;
        }
        drop(data);
        // `var.set` writes in place into the storage our tensors share; check
        // that this VAE really was built from `varmap`.
        if self.latent_stats()? != *stats {
            bail!("set_latent_stats: this VAE was not built from the given VarMap")
        }
        Ok(())
    }

    /// Returns this VAE with `stats` as its normalisation (not persisted:
    /// for VAEs not backed by a VarMap, e.g. in tests or tools).
    pub fn with_latent_stats(mut self, stats: &LatentStats) -> Result<Self> {
        self.check_stats(stats)?;
        let c = stats.mean.len();
        self.latent_mean = Tensor::from_slice(&stats.mean, c, &self.device)?.to_dtype(self.dtype)?;
        self.latent_std = Tensor::from_slice(&stats.std, c, &self.device)?.to_dtype(self.dtype)?;
        Ok(self)
    }

    fn prepare_frames(&self, frames: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = frames.dims4()?;
        let [eh, ew] = self.cfg.image_size;
        if c != 3 || h != eh || w != ew {
            bail!("conv VAE expects frames [B, 3, {eh}, {ew}], got {:?}", frames.dims())
        }
        frames.to_dtype(self.dtype)?.affine(2.0, -1.0)
    }

    fn moments(&self, frames: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = self.prepare_frames(frames)?;
        let m = self.encoder.forward(&x)?;
        let c = self.cfg.latent_channels;
        let mean = m.narrow(1, 0, c)?;
        let logvar = m.narrow(1, c, c)?.clamp(LOGVAR_RANGE.0, LOGVAR_RANGE.1)?;
        Ok((mean, logvar))
    }

    /// Raw (un-normalised) posterior mean `[B, C, h, w]` of `frames`
    /// `[B, 3, H, W]` in `[0, 1]`.
    pub fn encode_raw(&self, frames: &Tensor) -> Result<Tensor> {
        let x = self.prepare_frames(frames)?;
        let m = self.encoder.forward(&x)?;
        m.narrow(1, 0, self.cfg.latent_channels)
    }

    /// Decodes raw (un-normalised) latents to frames, unclamped, in the
    /// `[0, 1]` scale.
    pub fn decode_raw(&self, z: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = z.dims4()?;
        let (lh, lw) = self.cfg.latent_size();
        if c != self.cfg.latent_channels || h != lh || w != lw {
            bail!(
                "conv VAE expects latents [B, {}, {lh}, {lw}], got {:?}",
                self.cfg.latent_channels,
                z.dims()
            )
        }
        self.decoder.forward(&z.to_dtype(self.dtype)?)?.affine(0.5, 0.5)
    }

    fn stats_4d(&self) -> Result<(Tensor, Tensor)> {
        let c = self.cfg.latent_channels;
        Ok((
            self.latent_mean.reshape((1, c, 1, 1))?,
            self.latent_std.reshape((1, c, 1, 1))?,
        ))
    }

    /// `(z - mean_c) / std_c`.
    pub fn normalise(&self, z: &Tensor) -> Result<Tensor> {
        let (m, s) = self.stats_4d()?;
        z.broadcast_sub(&m)?.broadcast_div(&s)
    }

    /// `z * std_c + mean_c`.
    pub fn denormalise(&self, z: &Tensor) -> Result<Tensor> {
        let (m, s) = self.stats_4d()?;
        z.broadcast_mul(&s)?.broadcast_add(&m)
    }

    /// Encode then decode (normalisation cancels): frames in `[0, 1]`.
    pub fn reconstruct(&self, frames: &Tensor) -> Result<Tensor> {
        self.decode_raw(&self.encode_raw(frames)?)?.clamp(0.0, 1.0)
    }

    /// Standard-normal noise of one batch's latent shape `[batch, C, h, w]`
    /// for [`ConvVae::training_loss`], drawn from `rng` (candle cannot seed its
    /// CPU generator, so the trainer's seeded RNG makes runs reproducible).
    pub fn sample_posterior_noise<R: Rng + ?Sized>(
        &self,
        batch: usize,
        rng: &mut R,
    ) -> Result<Tensor> {
        let (c, h, w) = self.latent_shape();
        let n = batch * c * h * w;
        let mut v = Vec::with_capacity(n + 1);
        while v.len() < n {
            // Box-Muller: two uniforms -> two independent normals.
            let u1: f32 = 1.0 - rng.random::<f32>(); // in (0, 1]
            let u2: f32 = rng.random::<f32>();
            let r = (-2.0 * u1.ln()).sqrt();
            let theta = 2.0 * std::f32::consts::PI * u2;
            v.push(r * theta.cos());
            v.push(r * theta.sin());
        }
        v.truncate(n);
        Tensor::from_vec(v, (batch, c, h, w), &self.device)?.to_dtype(self.dtype)
    }

    /// The VAE training loss on `frames` `[B, 3, H, W]` in `[0, 1]` with the
    /// reparameterisation trick: `z = mean + exp(logvar / 2) * noise`
    /// (`noise` `[B, C, h, w]`, standard normal, e.g. from
    /// [`ConvVae::sample_posterior_noise`]); `recon` compares the decoded `z`
    /// with `frames`; `kl` is the closed-form Gaussian KL.
    pub fn training_loss(&self, frames: &Tensor, noise: &Tensor) -> Result<VaeLoss> {
        let (mean, logvar) = self.moments(frames)?;
        if noise.dims() != mean.dims() {
            bail!("noise shape {:?} != latent shape {:?}", noise.dims(), mean.dims())
        }
        let std = (&logvar * 0.5)?.exp()?;
        let z = (&mean + (std * noise.to_dtype(self.dtype)?)?)?;
        let recon_frames = self.decoder.forward(&z)?.affine(0.5, 0.5)?;
        let target = frames.to_dtype(self.dtype)?;
        let diff = (recon_frames - target)?;
        let recon = match self.cfg.recon_loss {
            ReconLoss::Mse => diff.sqr()?.mean_all()?,
            ReconLoss::L1 => diff.abs()?.mean_all()?,
        };
        let kl_elems = ((mean.sqr()? + logvar.exp()?)? - 1.0)?.sub(&logvar)?;
        let kl = (kl_elems.mean_all()? * 0.5)?;
        let total = (&recon + (&kl * self.cfg.kl_weight)?)?;
        Ok(VaeLoss { total, recon, kl })
    }

    /// Per-channel mean and std of the raw posterior means of all frames in
    /// `batches` (each `[B, 3, H, W]` in `[0, 1]`), over every batch row and
    /// spatial position; std floored at [`MIN_LATENT_STD`]. Store the result
    /// with [`ConvVae::set_latent_stats`].
    pub fn fit_latent_stats<'a, I>(&self, batches: I) -> Result<LatentStats>
    where
        I: IntoIterator<Item = &'a Tensor>,
    {
        let c = self.cfg.latent_channels;
        let mut sum = vec![0f64; c];
        let mut sum_sq = vec![0f64; c];
        let mut count = 0usize;
        for frames in batches {
            let z = self.encode_raw(frames)?.to_dtype(DType::F32)?;
            let (b, _, h, w) = z.dims4()?;
            let per_channel = z.transpose(0, 1)?.flatten_from(1)?; // [C, B*h*w]
            let s: Vec<f32> = per_channel.sum(D::Minus1)?.to_vec1()?;
            let s2: Vec<f32> = per_channel.sqr()?.sum(D::Minus1)?.to_vec1()?;
            for k in 0..c {
                sum[k] += f64::from(s[k]);
                sum_sq[k] += f64::from(s2[k]);
            }
            count += b * h * w;
        }
        if count == 0 {
            bail!("fit_latent_stats: no frames")
        }
        let n = count as f64;
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std: Vec<f32> = sum
            .iter()
            .zip(&sum_sq)
            .map(|(s, s2)| {
                let m = s / n;
                ((s2 / n - m * m).max(0.0).sqrt() as f32).max(MIN_LATENT_STD)
            })
            .collect();
        Ok(LatentStats { mean, std })
    }
}

impl FrameCodec for ConvVae {
    fn name(&self) -> &str {
        CONV_VAE_NAME
    }

    fn input_size(&self) -> (usize, usize) {
        (self.cfg.image_size[0], self.cfg.image_size[1])
    }

    fn latent_shape(&self) -> (usize, usize, usize) {
        let (h, w) = self.cfg.latent_size();
        (self.cfg.latent_channels, h, w)
    }

    /// Posterior mean, normalised; detached, so a world-model loss built on
    /// these latents never trains the VAE.
    fn encode(&self, frames: &Tensor) -> Result<Tensor> {
        Ok(self.normalise(&self.encode_raw(frames)?)?.detach())
    }

    fn decode(&self, latents: &Tensor) -> Result<Tensor> {
        let z = self.denormalise(&latents.to_dtype(self.dtype)?)?;
        self.decode_raw(&z)?.clamp(0.0, 1.0)
    }
}
