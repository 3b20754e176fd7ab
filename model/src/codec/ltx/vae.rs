//! `LTXVideoEncoder3d` and `LTXVideoDecoder3d` on one frame (see `blocks`).

use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::blocks::{rms_norm_channels, DepthToSpaceUp, FrameConv, NoiseSource, ResnetBlock, SpaceToDepthDown, TimeEmbedder};
use super::config::{LtxVaeConfig, DOWN_BLOCK_095};

/// diffusers' encoder patchify: `[B, C, H, W]` -> `[B, C p^2, H/p, W/p]` with
/// channel `c p^2 + iw p + ih` (diffusers permutes the width offset before the
/// height offset).
pub fn patchify(x: &Tensor, p: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h / p, p, w / p, p))?.permute((0, 1, 5, 3, 2, 4))?.reshape((b, c * p * p, h / p, w / p))
}

/// Inverse of [`patchify`] (diffusers' decoder unpatchify uses the same order).
pub fn unpatchify(x: &Tensor, p: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let co = c / (p * p);
    x.reshape((b, co, p, p, h, w))?.permute((0, 1, 4, 3, 5, 2))?.reshape((b, co, h * p, w * p))
}

enum Downsampler {
    /// 0.9.0: `LTXVideoCausalConv3d` with stride (2, 2, 2).
    Conv(FrameConv),
    /// 0.9.5: `LTXVideoDownsampler3d`.
    SpaceToDepth(SpaceToDepthDown),
}

struct DownBlock {
    resnets: Vec<ResnetBlock>,
    downsampler: Option<Downsampler>,
    /// 0.9.0 only: a resnet changing the width after the downsampler.
    conv_out: Option<ResnetBlock>,
}

impl DownBlock {
    fn forward(&self, x: &Tensor, noise: &mut NoiseSource) -> Result<Tensor> {
        let mut h = x.clone();
        for r in &self.resnets {
            h = r.forward(&h, None, noise)?;
        }
        match &self.downsampler {
            Some(Downsampler::Conv(c)) => h = c.forward(&h)?,
            Some(Downsampler::SpaceToDepth(d)) => h = d.forward(&h)?,
            None => {}
        }
        if let Some(c) = &self.conv_out {
            h = c.forward(&h, None, noise)?;
        }
        Ok(h)
    }
}

/// `LTXVideoMidBlock3d`: an optional time embedder and resnets. An up block's
/// resnets and time embedder have the same structure and names below the
/// block, so [`UpBlock`] holds one too.
struct MidBlock {
    time_embedder: Option<TimeEmbedder>,
    resnets: Vec<ResnetBlock>,
}

impl MidBlock {
    #[allow(clippy::too_many_arguments)]
    fn new(c: usize, layers: usize, eps: f64, noise: bool, timestep: bool, vb: VarBuilder) -> Result<Self> {
        let time_embedder = if timestep { Some(TimeEmbedder::new(c * 4, vb.pp("time_embedder"))?) } else { None };
        let resnets = (0..layers)
            .map(|i| ResnetBlock::new(c, c, eps, noise, timestep, vb.pp("resnets").pp(i)))
            .collect::<Result<_>>()?;
        Ok(Self { time_embedder, resnets })
    }

    fn forward(&self, x: &Tensor, t: Option<&Tensor>, noise: &mut NoiseSource) -> Result<Tensor> {
        let temb = match (&self.time_embedder, t) {
            (Some(e), Some(t)) => Some(e.forward(t)?),
            _ => None,
        };
        let mut h = x.clone();
        for r in &self.resnets {
            h = r.forward(&h, temb.as_ref(), noise)?;
        }
        Ok(h)
    }
}

/// The encoder: patchify, `conv_in`, down blocks, mid block, RMSNorm, SiLU,
/// `conv_out` restricted to the posterior mean's channels.
pub struct Encoder {
    patch_size: usize,
    conv_in: FrameConv,
    down_blocks: Vec<DownBlock>,
    mid_block: MidBlock,
    /// diffusers' `conv_out` has `latent_channels + 1` outputs (mean, one
    /// shared log-variance); the posterior mean is the first
    /// `latent_channels`, so only those rows are kept.
    conv_out: FrameConv,
}

impl Encoder {
    pub fn new(cfg: &LtxVaeConfig, vb: VarBuilder) -> Result<Self> {
        let eps = cfg.resnet_norm_eps;
        let p = cfg.patch_size;
        let mut out_c = cfg.block_out_channels[0];
        let conv_in = FrameConv::new(cfg.in_channels * p * p, out_c, 3, 1, vb.pp("conv_in").pp("conv"))?;
        let is_095 = cfg.is_095_encoder();
        let n = cfg.num_down_blocks();
        let mut down_blocks = Vec::with_capacity(n);
        for i in 0..n {
            let vbi = vb.pp("down_blocks").pp(i);
            let in_c = out_c;
            // The same width arithmetic as diffusers' LTXVideoEncoder3d.
            out_c = if is_095 || i + 1 < n { cfg.block_out_channels[i + 1] } else { cfg.block_out_channels[i] };
            let resnets = (0..cfg.layers_per_block[i])
                .map(|j| ResnetBlock::new(in_c, in_c, eps, false, false, vbi.pp("resnets").pp(j)))
                .collect::<Result<Vec<_>>>()?;
            let block = if cfg.down_block_types[i] == DOWN_BLOCK_095 {
                let downsampler = if cfg.spatio_temporal_scaling[i] {
                    let vbd = vbi.pp("downsamplers").pp(0);
                    Some(match cfg.downsample_type[i].as_str() {
                        "conv" => Downsampler::Conv(FrameConv::new(in_c, in_c, 3, 2, vbd.pp("conv"))?),
                        "spatial" => Downsampler::SpaceToDepth(SpaceToDepthDown::new(in_c, out_c, (1, 2, 2), vbd)?),
                        "temporal" => Downsampler::SpaceToDepth(SpaceToDepthDown::new(in_c, out_c, (2, 1, 1), vbd)?),
                        "spatiotemporal" => {
                            Downsampler::SpaceToDepth(SpaceToDepthDown::new(in_c, out_c, (2, 2, 2), vbd)?)
                        }
                        other => candle_core::bail!("downsample_type[{i}]: unknown downsampler {other:?}"),
                    })
                } else {
                    None
                };
                // diffusers' 0.9.5 block has no width-changing resnet: a "conv"
                // downsampler or none keeps the width, so it must already match.
                let keeps_width = !matches!(downsampler, Some(Downsampler::SpaceToDepth(_)));
                if keeps_width && in_c != out_c {
                    candle_core::bail!("down_blocks.{i}: a {DOWN_BLOCK_095} without a space-to-depth downsampler cannot change the width {in_c} -> {out_c}");
                }
                DownBlock { resnets, downsampler, conv_out: None }
            } else {
                let downsampler = if cfg.spatio_temporal_scaling[i] {
                    Some(Downsampler::Conv(FrameConv::new(in_c, in_c, 3, 2, vbi.pp("downsamplers").pp(0).pp("conv"))?))
                } else {
                    None
                };
                let conv_out =
                    if in_c != out_c { Some(ResnetBlock::new(in_c, out_c, eps, false, false, vbi.pp("conv_out"))?) } else { None };
                DownBlock { resnets, downsampler, conv_out }
            };
            down_blocks.push(block);
        }
        let mid_block = MidBlock::new(out_c, cfg.layers_per_block[n], eps, false, false, vb.pp("mid_block"))?;
        let lc = cfg.latent_channels;
        let conv_out_full = FrameConv::new(out_c, lc + 1, 3, 1, vb.pp("conv_out").pp("conv"))?;
        let rows: Vec<u32> = (0..lc as u32).collect();
        let conv_out = conv_out_full.select_outputs(&rows)?;
        Ok(Self { patch_size: p, conv_in, down_blocks, mid_block, conv_out })
    }

    /// `x`: `[B, 3, H, W]` in `[-1, 1]` -> posterior mean `[B, C, H/32, W/32]`
    /// (un-normalised).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut noise = NoiseSource::new(0); // the encoder injects no noise
        let mut h = self.conv_in.forward(&patchify(x, self.patch_size)?)?;
        for b in &self.down_blocks {
            h = b.forward(&h, &mut noise)?;
        }
        h = self.mid_block.forward(&h, None, &mut noise)?;
        h = candle_nn::ops::silu(&rms_norm_channels(&h, 1e-8)?)?;
        self.conv_out.forward(&h)
    }
}

/// `LTXVideoUpBlock3d`: width-changing resnet, upsampler, then (time
/// embedder +) resnets.
struct UpBlock {
    conv_in: Option<ResnetBlock>,
    upsampler: Option<DepthToSpaceUp>,
    resnets: MidBlock,
}

impl UpBlock {
    fn forward(&self, x: &Tensor, t: Option<&Tensor>, noise: &mut NoiseSource) -> Result<Tensor> {
        let mut h = x.clone();
        if let Some(c) = &self.conv_in {
            // Never timestep conditioned: the config check refuses that
            // combination, which diffusers itself cannot run.
            h = c.forward(&h, None, noise)?;
        }
        if let Some(u) = &self.upsampler {
            h = u.forward(&h)?;
        }
        self.resnets.forward(&h, t, noise)
    }
}

/// The decoder: `conv_in`, mid block, up blocks, RMSNorm, (timestep
/// scale/shift), SiLU, `conv_out`, unpatchify.
pub struct Decoder {
    patch_size: usize,
    conv_in: FrameConv,
    mid_block: MidBlock,
    up_blocks: Vec<UpBlock>,
    conv_out: FrameConv,
    /// `timestep_scale_multiplier` (a scalar parameter), `time_embedder`,
    /// `scale_shift_table` `[2, C]` of timestep-conditioned decoders.
    timestep: Option<(f64, TimeEmbedder, Tensor)>,
    out_width: usize,
}

impl Decoder {
    pub fn new(cfg: &LtxVaeConfig, vb: VarBuilder) -> Result<Self> {
        let eps = cfg.resnet_norm_eps;
        let p = cfg.patch_size;
        let tc = cfg.timestep_conditioning;
        let rev = |v: &[usize]| v.iter().rev().copied().collect::<Vec<_>>();
        let revb = |v: &[bool]| v.iter().rev().copied().collect::<Vec<_>>();
        let nu = cfg.decoder_block_out_channels.len();
        // diffusers reverses every per-block list as given (whatever its length).
        let widths = rev(&cfg.decoder_block_out_channels);
        let scaling = revb(&cfg.decoder_spatio_temporal_scaling);
        let layers = rev(&cfg.decoder_layers_per_block);
        let inject = revb(&cfg.decoder_inject_noise);
        let residual = revb(&cfg.upsample_residual);
        let factor = rev(&cfg.upsample_factor);
        let mut out_c = widths[0];
        let conv_in = FrameConv::new(cfg.latent_channels, out_c, 3, 1, vb.pp("conv_in").pp("conv"))?;
        let mid_block = MidBlock::new(out_c, layers[0], eps, inject[0], tc, vb.pp("mid_block"))?;
        let mut up_blocks = Vec::with_capacity(nu);
        for i in 0..nu {
            let vbi = vb.pp("up_blocks").pp(i);
            let in_c = out_c / factor[i];
            out_c = widths[i] / factor[i];
            let conv_in = if in_c != out_c {
                if tc {
                    candle_core::bail!("up_blocks.{i}: a timestep-conditioned decoder cannot change the width {in_c} -> {out_c} in conv_in (diffusers passes it no embedding)");
                }
                Some(ResnetBlock::new(in_c, out_c, eps, inject[i + 1], false, vbi.pp("conv_in"))?)
            } else {
                None
            };
            let upsampler = if scaling[i] {
                Some(DepthToSpaceUp::new(out_c * factor[i], residual[i], factor[i], vbi.pp("upsamplers").pp(0))?)
            } else {
                None
            };
            // diffusers sizes the up block's time embedder by its in_channels;
            // with timestep conditioning in_c == out_c (checked above).
            let resnets = MidBlock::new(out_c, layers[i + 1], eps, inject[i + 1], tc, vbi.clone())?;
            up_blocks.push(UpBlock { conv_in, upsampler, resnets });
        }
        let out_width = cfg.out_channels * p * p;
        let conv_out = FrameConv::new(out_c, out_width, 3, 1, vb.pp("conv_out").pp("conv"))?;
        let timestep = if tc {
            let mult = vb.get_with_hints((), "timestep_scale_multiplier", Init::Const(1000.0))?.to_scalar::<f32>()? as f64;
            let embed = TimeEmbedder::new(out_c * 2, vb.pp("time_embedder"))?;
            let std = 1.0 / (out_c as f64).sqrt();
            let table = vb.get_with_hints((2, out_c), "scale_shift_table", Init::Randn { mean: 0.0, stdev: std })?;
            Some((mult, embed, table))
        } else {
            None
        };
        Ok(Self { patch_size: p, conv_in, mid_block, up_blocks, conv_out, timestep, out_width })
    }

    /// `z`: `[B, C, h, w]` un-normalised latents; `timestep` the decode
    /// timestep (ignored without timestep conditioning); `noise` the noise
    /// injection stream. -> `[B, 3, 32 h, 32 w]` on diffusers' `[-1, 1]` scale.
    pub fn forward(&self, z: &Tensor, timestep: f64, noise: &mut NoiseSource) -> Result<Tensor> {
        let b = z.dim(0)?;
        let t = match &self.timestep {
            Some((mult, _, _)) => Some(Tensor::full((timestep * mult) as f32, b, z.device())?),
            None => None,
        };
        let mut h = self.conv_in.forward(z)?;
        h = self.mid_block.forward(&h, t.as_ref(), noise)?;
        for u in &self.up_blocks {
            h = u.forward(&h, t.as_ref(), noise)?;
        }
        h = rms_norm_channels(&h, 1e-8)?;
        if let (Some((_, embed, table)), Some(t)) = (&self.timestep, &t) {
            let c = table.dim(1)?;
            let e = embed.forward(t)?.reshape((b, 2, c))?.broadcast_add(&table.unsqueeze(0)?)?;
            let shift = e.narrow(1, 0, 1)?.reshape((b, c, 1, 1))?;
            let scale = e.narrow(1, 1, 1)?.reshape((b, c, 1, 1))?;
            h = h.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(&shift)?;
        }
        h = self.conv_out.forward(&candle_nn::ops::silu(&h)?)?;
        debug_assert_eq!(h.dim(1).ok(), Some(self.out_width));
        unpatchify(&h, self.patch_size)
    }
}
