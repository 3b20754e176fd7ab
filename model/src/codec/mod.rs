//! Frame codecs: per-frame image <-> latent maps used by the world-model branch.
//!
//! The paper ("Video Encoding") encodes every frame on its own, history and
//! future alike, because each motion primitive moves the camera so far that
//! temporal compression would throw away the spatial context the policy needs.
//! So a codec here is a *per-frame* map: the batch dimension of every tensor
//! is frames, never time inside one sample.
//!
//! [`FrameCodec`] is the seam between the model and a concrete codec. Two
//! implementations:
//!
//! * [`ConvVae`] (`"worldfly-conv-vae"`): a small convolutional VAE the trainer
//!   fits on simulator frames on a 2-core CPU (the `tiny` and `small` presets);
//! * [`LtxVideoVae`] (`"ltx-video-vae"`): the LTX-Video VAE (diffusers
//!   `AutoencoderKLLTXVideo`, 0.9.x layouts) on single frames, for the `paper` preset.
//!
//! Every codec returns the posterior *mean* (deterministic: the same frame
//! always gives the same latent, so latents can be cached by content hash) and
//! normalises it per channel with statistics stored next to the weights, so the
//! flow-matching model always sees latents of roughly zero mean and unit
//! variance whatever codec produced them.

pub mod conv_vae;
pub mod im2col;
pub mod ltx;
pub mod metrics;

pub use conv_vae::{
    ConvVae, ConvVaeConfig, ConvVaeConfigError, LatentStats, ReconLoss, VaeLoss, CONV_VAE_NAME,
    CONV_VAE_PREFIX,
};
pub use ltx::{import_diffusers_vae, LtxVaeConfig, LtxVideoVae, LTX_VAE_NAME, LTX_VAE_PREFIX};
pub use metrics::{psnr, ssim};

use candle_core::{Result, Tensor};

/// A per-frame image codec: RGB frames in `[0, 1]` <-> normalised latents.
///
/// Object safe, so the model can hold a `Box<dyn FrameCodec>` and the server
/// can report [`FrameCodec::name`] in its Info response.
pub trait FrameCodec: Send + Sync {
    /// Stable identifier of the codec family, e.g. `"worldfly-conv-vae"` or
    /// `"ltx-video-vae"`; reported by the server and written in model cards.
    fn name(&self) -> &str;

    /// `(H, W)` of the frames this codec is configured for. Callers resize
    /// frames to this size before [`FrameCodec::encode`]; codecs do not resize.
    fn input_size(&self) -> (usize, usize);

    /// `(C, h, w)` of one frame's latent for [`FrameCodec::input_size`].
    fn latent_shape(&self) -> (usize, usize, usize);

    /// Encodes `frames` (`[B, 3, H, W]`, f32 in `[0, 1]`, one frame per batch
    /// row) to normalised latents `[B, C, h, w]`: the posterior mean, then
    /// `(z - mean_c) / std_c` with the stored per-channel statistics.
    fn encode(&self, frames: &Tensor) -> Result<Tensor>;

    /// Decodes normalised latents `[B, C, h, w]` to frames `[B, 3, H, W]` in
    /// `[0, 1]` (clamped).
    fn decode(&self, latents: &Tensor) -> Result<Tensor>;
}
