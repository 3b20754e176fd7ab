//! The LTX-Video VAE's layers, specialised to one frame.
//!
//! Every tensor here is `[B, C, H, W]`: diffusers' `[B, C, T, H, W]` with the
//! single frame `T = 1` dropped. Each layer documents why its single-frame
//! form is exactly diffusers' output for `T = 1`.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{init::DEFAULT_KAIMING_NORMAL, Init, Linear, VarBuilder};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// `LTXVideoCausalConv3d` on one frame, as a 2D convolution.
///
/// diffusers pads the time axis by replicating the first frame `k_t - 1`
/// times (causal) or the first and last frame `(k_t - 1) / 2` times each
/// (non-causal) and then runs `Conv3d` with no temporal padding. With a single
/// input frame every padded frame *is* that frame, so each output frame sees
/// `x` under all `k_t` temporal taps: `sum_t W[:, :, t] * x = (sum_t W[:, :, t]) * x`.
/// The padded length is `k_t`, so exactly one output frame is produced
/// whatever the temporal stride. Hence the 3D conv equals a 2D conv whose
/// kernel is the temporal sum of the 3D kernel, with diffusers' spatial
/// padding `k / 2` and spatial stride — bit for bit up to float summation order.
#[derive(Debug, Clone)]
pub struct FrameConv {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    padding: usize,
}

impl FrameConv {
    /// Loads `{vb}.weight` `[out, in, k, k, k]` and `{vb}.bias` `[out]` and sums
    /// the temporal taps. `vb` is the inner `nn.Conv3d` (diffusers' `...conv`).
    pub fn new(in_c: usize, out_c: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let w = vb.get_with_hints((out_c, in_c, k, k, k), "weight", DEFAULT_KAIMING_NORMAL)?;
        let bias = vb.get_with_hints(out_c, "bias", Init::Const(0.0))?;
        Ok(Self { weight: w.sum(2)?.contiguous()?, bias, stride, padding: k / 2 })
    }

    /// Output channels.
    pub fn out_channels(&self) -> Result<usize> {
        self.weight.dim(0)
    }

    /// The same convolution computing only output channels `rows` (used to
    /// skip outputs that single-frame execution throws away).
    pub fn select_outputs(&self, rows: &[u32]) -> Result<Self> {
        let idx = Tensor::new(rows, self.weight.device())?;
        Ok(Self {
            weight: self.weight.index_select(&idx, 0)?.contiguous()?,
            bias: self.bias.index_select(&idx, 0)?,
            stride: self.stride,
            padding: self.padding,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?;
        y.broadcast_add(&self.bias.reshape((1, (), 1, 1))?)
    }
}

/// diffusers `RMSNorm(C, eps=1e-8, elementwise_affine=False)` over channels.
pub fn rms_norm_channels(x: &Tensor, eps: f64) -> Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)
}

/// `nn.LayerNorm(C, eps)` with affine weight and bias, over channels.
#[derive(Debug, Clone)]
struct ChannelLayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl ChannelLayerNorm {
    fn new(c: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(c, "weight", Init::Const(1.0))?.reshape((1, c, 1, 1))?,
            bias: vb.get_with_hints(c, "bias", Init::Const(0.0))?.reshape((1, c, 1, 1))?,
            eps,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(1)?;
        xc.broadcast_div(&(var + self.eps)?.sqrt()?)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// Spatial noise for the decoder's noise injection (0.9.1). diffusers draws
/// `torch.randn(H, W)` per resnet call; that stream cannot be reproduced
/// outside torch, so this draws from a ChaCha8 stream seeded once per decode
/// call: a decode is deterministic, and the noise has the same law (standard
/// normal, shared by channels, frames and batch rows, scaled per channel by
/// the learned `per_channel_scale*`).
pub struct NoiseSource {
    rng: ChaCha8Rng,
}

impl NoiseSource {
    pub fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// `x + scale * n` with fresh noise `n` `[1, 1, H, W]` and `scale` `[1, C, 1, 1]`.
    fn add_scaled(&mut self, x: &Tensor, scale: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let v: Vec<f32> = (0..h * w).map(|_| StandardNormal.sample(&mut self.rng)).collect();
        let n = Tensor::from_vec(v, (1, 1, h, w), &Device::Cpu)?.to_device(x.device())?;
        x.broadcast_add(&n.broadcast_mul(scale)?)
    }
}

/// `LTXVideoResnetBlock3d`: RMSNorm, (timestep scale/shift), SiLU, conv, (noise),
/// RMSNorm, (scale/shift), SiLU, conv, plus the (LayerNorm + 1x1 conv) shortcut.
#[derive(Debug, Clone)]
pub struct ResnetBlock {
    conv1: FrameConv,
    conv2: FrameConv,
    shortcut: Option<(ChannelLayerNorm, FrameConv)>,
    /// `per_channel_scale1`, `per_channel_scale2` as `[1, C, 1, 1]`.
    noise_scales: Option<(Tensor, Tensor)>,
    /// `scale_shift_table` `[4, C]`.
    scale_shift_table: Option<Tensor>,
    in_c: usize,
}

impl ResnetBlock {
    pub fn new(
        in_c: usize,
        out_c: usize,
        eps: f64,
        inject_noise: bool,
        timestep_conditioning: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv1 = FrameConv::new(in_c, out_c, 3, 1, vb.pp("conv1").pp("conv"))?;
        let conv2 = FrameConv::new(out_c, out_c, 3, 1, vb.pp("conv2").pp("conv"))?;
        let shortcut = if in_c != out_c {
            Some((
                ChannelLayerNorm::new(in_c, eps, vb.pp("norm3"))?,
                FrameConv::new(in_c, out_c, 1, 1, vb.pp("conv_shortcut").pp("conv"))?,
            ))
        } else {
            None
        };
        let noise_scales = if inject_noise {
            if in_c != out_c {
                candle_core::bail!("{}: noise injection needs equal in/out widths, got {in_c} -> {out_c}", vb.prefix());
            }
            let s1 = vb.get_with_hints((in_c, 1, 1), "per_channel_scale1", Init::Const(0.0))?;
            let s2 = vb.get_with_hints((in_c, 1, 1), "per_channel_scale2", Init::Const(0.0))?;
            Some((s1.reshape((1, in_c, 1, 1))?, s2.reshape((1, in_c, 1, 1))?))
        } else {
            None
        };
        let scale_shift_table = if timestep_conditioning {
            let std = 1.0 / (in_c as f64).sqrt();
            Some(vb.get_with_hints((4, in_c), "scale_shift_table", Init::Randn { mean: 0.0, stdev: std })?)
        } else {
            None
        };
        Ok(Self { conv1, conv2, shortcut, noise_scales, scale_shift_table, in_c })
    }

    /// `temb`: the block's timestep embedding `[B, 4 * in_c]` (required when
    /// the block is timestep conditioned).
    pub fn forward(&self, x: &Tensor, temb: Option<&Tensor>, noise: &mut NoiseSource) -> Result<Tensor> {
        let mut h = rms_norm_channels(x, 1e-8)?;
        let mods = match &self.scale_shift_table {
            Some(table) => {
                let temb = temb.ok_or_else(|| candle_core::Error::Msg("a timestep-conditioned resnet got no timestep embedding".into()))?;
                let b = temb.dim(0)?;
                // [B, 4, C] + table: shift_1, scale_1, shift_2, scale_2.
                let t = temb.reshape((b, 4, self.in_c))?.broadcast_add(&table.unsqueeze(0)?)?;
                let part = |i: usize| t.narrow(1, i, 1)?.reshape((b, self.in_c, 1, 1));
                Some((part(0)?, part(1)?, part(2)?, part(3)?))
            }
            None => None,
        };
        if let Some((shift1, scale1, _, _)) = &mods {
            h = h.broadcast_mul(&(scale1 + 1.0)?)?.broadcast_add(shift1)?;
        }
        h = self.conv1.forward(&candle_nn::ops::silu(&h)?)?;
        if let Some((s1, _)) = &self.noise_scales {
            h = noise.add_scaled(&h, s1)?;
        }
        h = rms_norm_channels(&h, 1e-8)?;
        if let Some((_, _, shift2, scale2)) = &mods {
            h = h.broadcast_mul(&(scale2 + 1.0)?)?.broadcast_add(shift2)?;
        }
        h = self.conv2.forward(&candle_nn::ops::silu(&h)?)?;
        if let Some((_, s2)) = &self.noise_scales {
            h = noise.add_scaled(&h, s2)?;
        }
        let skip = match &self.shortcut {
            Some((norm, conv)) => conv.forward(&norm.forward(x)?)?,
            None => x.clone(),
        };
        h + skip
    }
}

/// Space-to-depth with diffusers' channel order `c * (sh * sw) + ih * sw + iw`
/// (the order of `LTXVideoDownsampler3d`'s permute for the spatial factors).
pub fn space_to_depth(x: &Tensor, sh: usize, sw: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h / sh, sh, w / sw, sw))?
        .permute((0, 1, 3, 5, 2, 4))?
        .reshape((b, c * sh * sw, h / sh, w / sw))
}

/// Inverse of [`space_to_depth`]: channel `c * (sh * sw) + ih * sw + iw` goes
/// to pixel `(y * sh + ih, x * sw + iw)` of channel `c`.
pub fn depth_to_space(x: &Tensor, sh: usize, sw: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let co = c / (sh * sw);
    x.reshape((b, co, sh, sw, h, w))?.permute((0, 1, 4, 2, 5, 3))?.reshape((b, co, h * sh, w * sw))
}

/// The temporal part of diffusers' space-to-depth for one frame: `x` holds
/// spatially folded channels `c * n + j` (`n = sh * sw`); the result has
/// `c * st * n + it * n + j` for every `it < st`, each a copy of `c * n + j`
/// (the `st` folded frames are all the one input frame).
fn repeat_temporal(x: &Tensor, st: usize, n: usize) -> Result<Tensor> {
    if st == 1 {
        return Ok(x.clone());
    }
    let (b, c, h, w) = x.dims4()?;
    let groups = c / n;
    x.reshape((b, groups, 1, n, h, w))?
        .broadcast_as((b, groups, st, n, h, w))?
        .contiguous()?
        .reshape((b, groups * st * n, h, w))
}

/// `LTXVideoDownsampler3d` (0.9.5 encoder): a causal conv to `out / (st*sh*sw)`
/// channels, space-to-depth by `(st, sh, sw)`, plus the input folded the same
/// way and averaged over groups of `in * st*sh*sw / out` channels.
///
/// Single frame: diffusers first prepends `st - 1` copies of the first frame,
/// so the `st` frames folded into channels are all the input frame; the causal
/// conv gives the same output for each (every window holds only that frame).
/// The temporal fold therefore repeats each spatially folded channel block `st`
/// times, which [`repeat_temporal`] does in diffusers' channel order.
#[derive(Debug, Clone)]
pub struct SpaceToDepthDown {
    conv: FrameConv,
    stride: (usize, usize, usize),
    group_size: usize,
}

impl SpaceToDepthDown {
    pub fn new(in_c: usize, out_c: usize, stride: (usize, usize, usize), vb: VarBuilder) -> Result<Self> {
        let prod = stride.0 * stride.1 * stride.2;
        if !out_c.is_multiple_of(prod) || !(in_c * prod).is_multiple_of(out_c) {
            candle_core::bail!("{}: widths {in_c} -> {out_c} do not divide by the stride volume {prod}", vb.prefix());
        }
        let conv = FrameConv::new(in_c, out_c / prod, 3, 1, vb.pp("conv").pp("conv"))?;
        Ok(Self { conv, stride, group_size: in_c * prod / out_c })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (st, sh, sw) = self.stride;
        let n = sh * sw;
        let fold = |t: &Tensor| -> Result<Tensor> { repeat_temporal(&space_to_depth(t, sh, sw)?, st, n) };
        let residual = fold(x)?;
        let (b, c, h, w) = residual.dims4()?;
        let residual = residual.reshape((b, c / self.group_size, self.group_size, h, w))?.mean(2)?;
        fold(&self.conv.forward(x)?)? + residual
    }
}

/// `LTXVideoUpsampler3d` with stride (2, 2, 2): a conv to `in * 8 / u`
/// channels, depth-to-space over (t, h, w), the first output frame dropped,
/// plus (residual variant) the input unfolded the same way and tiled `8 / u`
/// times over channels.
///
/// Single frame: depth-to-space gives `st = 2` frames and diffusers keeps
/// frames `st - 1..`, i.e. only temporal sub-index `it = st - 1`. So only the
/// conv outputs (and residual input channels) with `it = st - 1` survive; the
/// conv is built with just those rows, which halves its cost.
#[derive(Debug, Clone)]
pub struct DepthToSpaceUp {
    conv: FrameConv,
    residual: bool,
    /// Input channel indices with `it = st - 1`, for the residual.
    residual_rows: Tensor,
    repeats: usize,
    stride: (usize, usize, usize),
}

impl DepthToSpaceUp {
    pub fn new(in_c: usize, residual: bool, upscale_factor: usize, vb: VarBuilder) -> Result<Self> {
        let stride = (2usize, 2usize, 2usize);
        let prod = stride.0 * stride.1 * stride.2;
        if !(in_c * prod).is_multiple_of(upscale_factor) || (residual && !in_c.is_multiple_of(prod)) {
            candle_core::bail!("{}: width {in_c} does not fit stride volume {prod} and upscale factor {upscale_factor}", vb.prefix());
        }
        let out_c = in_c * prod / upscale_factor;
        let full = FrameConv::new(in_c, out_c, 3, 1, vb.pp("conv").pp("conv"))?;
        let n = stride.1 * stride.2;
        let keep = |channels: usize| -> Vec<u32> {
            (0..channels / prod)
                .flat_map(|c| (0..n).map(move |j| (c * prod + (stride.0 - 1) * n + j) as u32))
                .collect()
        };
        let conv = full.select_outputs(&keep(out_c))?;
        let residual_rows = Tensor::new(keep(in_c).as_slice(), vb.device())?;
        Ok(Self { conv, residual, residual_rows, repeats: prod / upscale_factor, stride })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, sh, sw) = self.stride;
        let y = depth_to_space(&self.conv.forward(x)?, sh, sw)?;
        if !self.residual {
            return Ok(y);
        }
        let r = depth_to_space(&x.index_select(&self.residual_rows, 1)?, sh, sw)?;
        // torch `repeat(1, k, 1, 1, 1)`: k copies of the whole channel axis.
        y + r.repeat((1, self.repeats, 1, 1))?
    }
}

/// diffusers `PixArtAlphaCombinedTimestepSizeEmbeddings(dim, 0)`: a 256-wide
/// sinusoidal timestep projection (cos first, `downscale_freq_shift = 0`) and
/// `linear_1`, SiLU, `linear_2`.
#[derive(Debug, Clone)]
pub struct TimeEmbedder {
    linear_1: Linear,
    linear_2: Linear,
}

const TIME_PROJ_DIM: usize = 256;

impl TimeEmbedder {
    /// `vb` is the `time_embedder` module.
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("timestep_embedder");
        let lin = |i: usize, o: usize, vb: VarBuilder| -> Result<Linear> {
            let bound = 1.0 / (i as f64).sqrt();
            let w = vb.get_with_hints((o, i), "weight", Init::Uniform { lo: -bound, up: bound })?;
            let b = vb.get_with_hints(o, "bias", Init::Uniform { lo: -bound, up: bound })?;
            Ok(Linear::new(w, Some(b)))
        };
        Ok(Self { linear_1: lin(TIME_PROJ_DIM, dim, vb.pp("linear_1"))?, linear_2: lin(dim, dim, vb.pp("linear_2"))? })
    }

    /// `t`: `[B]` timesteps (already multiplied by the decoder's
    /// `timestep_scale_multiplier`) -> `[B, dim]`.
    pub fn forward(&self, t: &Tensor) -> Result<Tensor> {
        let half = TIME_PROJ_DIM / 2;
        let freqs: Vec<f32> =
            (0..half).map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp() as f32).collect();
        let freqs = Tensor::from_vec(freqs, (1, half), t.device())?;
        let args = t.to_dtype(DType::F32)?.unsqueeze(1)?.broadcast_mul(&freqs)?;
        let proj = Tensor::cat(&[args.cos()?, args.sin()?], D::Minus1)?;
        let h = candle_nn::ops::silu(&self.linear_1.forward(&proj)?)?;
        self.linear_2.forward(&h)
    }
}
