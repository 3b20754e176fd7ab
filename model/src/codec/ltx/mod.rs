//! The LTX-Video VAE (diffusers `AutoencoderKLLTXVideo`) on single frames: the
//! `paper` preset's frame codec (`"ltx-video-vae"`).
//!
//! # What is ported
//!
//! The encoder and decoder of the 0.9.x layouts, read from diffusers'
//! safetensors key names (`encoder.*`, `decoder.*`, `latents_mean`,
//! `latents_std`) and `config.json` ([`LtxVaeConfig`]):
//!
//! * **0.9.0**: `LTXVideoDownBlock3D` encoder (strided (2, 2, 2) conv
//!   downsamplers, width-changing `conv_out` resnets), plain decoder;
//! * **0.9.1**: the same encoder; timestep-conditioned decoder
//!   (`PixArtAlphaCombinedTimestepSizeEmbeddings`, per-resnet and final
//!   `scale_shift_table`s, `timestep_scale_multiplier`), residual
//!   depth-to-space upsamplers with `upsample_factor` 2, noise injection;
//! * **0.9.5** (the 0.9.7 / 0.9.8 VAEs share it): `LTXVideo095DownBlock3D`
//!   encoder with spatial / temporal / spatiotemporal space-to-depth
//!   downsamplers, the 0.9.1-style decoder.
//!
//! Verified against diffusers 0.43.0 (`model/tests/ltx_vae_parity.rs`, one
//! tiny random model per layout; fixtures made by
//! `model/scripts/make_ltx_vae_fixture.py`).
//!
//! # Single frames only
//!
//! WorldFly encodes and decodes each frame on its own (see `codec`), so every
//! layer here runs the `T = 1` case of diffusers' 3D layers on `[B, C, H, W]`
//! tensors, which is exact (each layer in `blocks` says why): a causal (or
//! symmetric) 3D convolution pads time by replicating the one frame, so its
//! temporal taps all multiply the same input and collapse into one 2D kernel
//! (their sum); temporal strides then leave exactly one frame; the temporal
//! part of space-to-depth folds copies of the same frame; the decoder's
//! depth-to-space keeps only its last temporal sub-frame. A clip of several
//! frames is *not* supported (a batch row is always one frame).
//!
//! Differences from diffusers, by design:
//!
//! * noise injection (0.9.1 decoder) draws its standard normal spatial noise
//!   from a ChaCha8 stream seeded identically on every decode call (torch's
//!   `randn` stream cannot be reproduced), so decoding is deterministic;
//! * the decode timestep is [`LtxVaeConfig::decode_timestep`] (a config value,
//!   0.05 by default) rather than a call argument; the pipeline's
//!   `decode_noise_scale` mixing of noise into latents is not applied.
//!
//! # Normalisation
//!
//! [`FrameCodec::encode`] takes frames in `[0, 1]`, maps them to diffusers'
//! `[-1, 1]`, and returns the posterior mean normalised as the LTX pipelines
//! do: `(z - latents_mean) * scaling_factor / latents_std`;
//! [`FrameCodec::decode`] inverts that and maps the output back to `[0, 1]`
//! (clamped).

pub mod blocks;
pub mod config;
pub mod import;
pub mod vae;

pub use config::LtxVaeConfig;
pub use import::import_diffusers_vae;

use std::path::Path;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use self::blocks::NoiseSource;
use self::vae::{Decoder, Encoder};
use super::FrameCodec;
use crate::error::ModelError;

/// [`FrameCodec::name`] of the LTX-Video VAE.
pub const LTX_VAE_NAME: &str = "ltx-video-vae";
/// Name prefix of its tensors inside a WorldFly model directory (the same
/// `vae.*` as the ConvVae); the names below it are diffusers'.
pub const LTX_VAE_PREFIX: &str = "vae";
/// diffusers' weight file name in a `vae/` directory.
pub const DIFFUSERS_WEIGHTS: &str = "diffusion_pytorch_model.safetensors";
/// Seed of the decoder's noise-injection stream (see the module docs).
pub const DECODE_NOISE_SEED: u64 = 0;

/// The LTX-Video VAE as a [`FrameCodec`].
pub struct LtxVideoVae {
    cfg: LtxVaeConfig,
    encoder: Encoder,
    decoder: Decoder,
    /// `latents_mean`, `latents_std` as `[1, C, 1, 1]`.
    latents_mean: Tensor,
    latents_std: Tensor,
    input_size: (usize, usize),
}

impl std::fmt::Debug for LtxVideoVae {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LtxVideoVae").field("input_size", &self.input_size).field("cfg", &self.cfg).finish()
    }
}

impl LtxVideoVae {
    /// Builds the VAE from `vb` (diffusers names directly below it) for frames
    /// of `input_size = (H, W)`, which must be multiples of the spatial
    /// compression (32 for LTX-Video).
    pub fn new(cfg: LtxVaeConfig, input_size: (usize, usize), vb: VarBuilder) -> std::result::Result<Self, ModelError> {
        cfg.validate().map_err(|e| ModelError::config("codec", e))?;
        let f = cfg.spatial_compression();
        if input_size.0 == 0 || !input_size.0.is_multiple_of(f) || input_size.1 == 0 || !input_size.1.is_multiple_of(f) {
            return Err(ModelError::config(
                "image_height",
                format!("frames of {}x{} are not a positive multiple of the codec's {f}x spatial compression", input_size.0, input_size.1),
            ));
        }
        let c = cfg.latent_channels;
        // diffusers registers these buffers with zeros / ones and keeps those
        // values when a checkpoint lacks them (some 0.9.0 conversions do); do
        // the same, loudly.
        let stat = |name: &str, init: f64| -> Result<Tensor> {
            if vb.contains_tensor(name) || !vb.contains_tensor("encoder.conv_in.conv.weight") {
                // Present, or a fresh (random-init) builder that creates it.
                vb.get_with_hints(c, name, Init::Const(init))
            } else {
                tracing::warn!("ltx-video-vae: checkpoint has no {name}; using {init} as diffusers does");
                Tensor::full(init as f32, c, vb.device())
            }
        };
        let latents_mean = stat("latents_mean", 0.0)?.reshape((1, c, 1, 1))?;
        let latents_std = stat("latents_std", 1.0)?.reshape((1, c, 1, 1))?;
        // Built after the statistics: `stat` tells a fresh builder from a
        // checkpoint by the encoder's first weight.
        let encoder = Encoder::new(&cfg, vb.pp("encoder"))?;
        let decoder = Decoder::new(&cfg, vb.pp("decoder"))?;
        if latents_std.min_keepdim(1)?.flatten_all()?.to_vec1::<f32>()?[0] <= 0.0 {
            return Err(ModelError::config("codec", "latents_std has a non-positive entry"));
        }
        Ok(Self { cfg, encoder, decoder, latents_mean, latents_std, input_size })
    }

    /// Loads a diffusers `AutoencoderKLLTXVideo` directory (`config.json`,
    /// `diffusion_pytorch_model.safetensors`, as `save_pretrained` writes it
    /// and as the `vae/` folder of the LTX-Video repositories holds it), f32.
    pub fn from_diffusers_dir(dir: &Path, input_size: (usize, usize), device: &Device) -> std::result::Result<Self, ModelError> {
        let cfg_path = dir.join("config.json");
        let bytes = std::fs::read(&cfg_path).map_err(|e| ModelError::file(&cfg_path, e))?;
        let cfg: LtxVaeConfig = serde_json::from_slice(&bytes).map_err(|e| ModelError::file(&cfg_path, e))?;
        let weights = dir.join(DIFFUSERS_WEIGHTS);
        if !weights.is_file() {
            return Err(ModelError::file(weights, "missing (diffusers' VAE weight file)"));
        }
        // SAFETY: mapped read-only; weight files are not modified in place.
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&weights], DType::F32, device) }
            .map_err(|e| ModelError::file(&weights, e))?;
        Self::new(cfg, input_size, vb).map_err(|e| match e {
            ModelError::Candle(err) => ModelError::file(&weights, err),
            other => other,
        })
    }

    /// Builds the VAE from a safetensors file holding it under `vae.` (a
    /// WorldFly `vae.safetensors`).
    pub fn from_prefixed_file(
        weights: &Path,
        cfg: LtxVaeConfig,
        input_size: (usize, usize),
    ) -> std::result::Result<Self, ModelError> {
        // SAFETY: mapped read-only; weight files are not modified in place.
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[weights], DType::F32, &Device::Cpu) }
            .map_err(|e| ModelError::file(weights, e))?;
        Self::new(cfg, input_size, vb.pp(LTX_VAE_PREFIX)).map_err(|e| match e {
            ModelError::Candle(err) => ModelError::file(weights, err),
            other => other,
        })
    }

    pub fn config(&self) -> &LtxVaeConfig {
        &self.cfg
    }

    /// Posterior mean (un-normalised) of frames already on diffusers' `[-1, 1]`
    /// scale, `[B, 3, H, W]` -> `[B, C, H/32, W/32]`.
    pub fn encode_raw(&self, x: &Tensor) -> Result<Tensor> {
        self.encoder.forward(x)
    }

    /// Decoder output on diffusers' `[-1, 1]` scale (not clamped) of
    /// un-normalised latents, with the configured decode timestep.
    pub fn decode_raw(&self, z: &Tensor) -> Result<Tensor> {
        let mut noise = NoiseSource::new(DECODE_NOISE_SEED);
        self.decoder.forward(z, self.cfg.decode_timestep, &mut noise)
    }

    /// `(z - mean) * scaling_factor / std`.
    pub fn normalise(&self, z: &Tensor) -> Result<Tensor> {
        (z.broadcast_sub(&self.latents_mean)? * self.cfg.scaling_factor)?.broadcast_div(&self.latents_std)
    }

    /// `z * std / scaling_factor + mean`.
    pub fn denormalise(&self, z: &Tensor) -> Result<Tensor> {
        (z.broadcast_mul(&self.latents_std)? / self.cfg.scaling_factor)?.broadcast_add(&self.latents_mean)
    }

    fn check_frames(&self, frames: &Tensor) -> Result<()> {
        let (_, c, h, w) = frames.dims4()?;
        if c != self.cfg.in_channels || (h, w) != self.input_size {
            candle_core::bail!(
                "ltx-video-vae: frames are [{c}, {h}, {w}], the codec takes [{}, {}, {}]",
                self.cfg.in_channels,
                self.input_size.0,
                self.input_size.1
            );
        }
        Ok(())
    }
}

impl FrameCodec for LtxVideoVae {
    fn name(&self) -> &str {
        LTX_VAE_NAME
    }

    fn input_size(&self) -> (usize, usize) {
        self.input_size
    }

    fn latent_shape(&self) -> (usize, usize, usize) {
        let f = self.cfg.spatial_compression();
        (self.cfg.latent_channels, self.input_size.0 / f, self.input_size.1 / f)
    }

    fn encode(&self, frames: &Tensor) -> Result<Tensor> {
        self.check_frames(frames)?;
        let x = ((frames.to_dtype(DType::F32)? * 2.0)? - 1.0)?;
        self.normalise(&self.encode_raw(&x)?)
    }

    fn decode(&self, latents: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = latents.dims4()?;
        let want = self.latent_shape();
        if (c, h, w) != want {
            candle_core::bail!("ltx-video-vae: latents are [{c}, {h}, {w}], the codec's are {want:?}");
        }
        let y = self.decode_raw(&self.denormalise(latents)?)?;
        ((y + 1.0)? * 0.5)?.clamp(0f32, 1f32)
    }
}
