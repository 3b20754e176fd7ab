//! `LtxVaeConfig`: diffusers' `AutoencoderKLLTXVideo` `config.json`, field for
//! field, with diffusers' defaults (the 0.9.0 layout), so a diffusers
//! `vae/config.json` deserialises as is (its `_class_name` /
//! `_diffusers_version` keys are ignored).

use serde::{Deserialize, Serialize};

/// Down block of the 0.9.0 / 0.9.1 encoder: resnets, a strided (2, 2, 2)
/// convolution, a resnet changing the width.
pub const DOWN_BLOCK_090: &str = "LTXVideoDownBlock3D";
/// Down block of the 0.9.5+ encoder: resnets, then a space-to-depth
/// downsampler that also changes the width.
pub const DOWN_BLOCK_095: &str = "LTXVideo095DownBlock3D";

/// diffusers `AutoencoderKLLTXVideo` hyper-parameters (same names and meaning),
/// plus [`LtxVaeConfig::decode_timestep`], which diffusers passes to `decode`
/// at call time rather than storing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LtxVaeConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub latent_channels: usize,
    pub block_out_channels: Vec<usize>,
    pub down_block_types: Vec<String>,
    pub decoder_block_out_channels: Vec<usize>,
    pub layers_per_block: Vec<usize>,
    pub decoder_layers_per_block: Vec<usize>,
    pub spatio_temporal_scaling: Vec<bool>,
    pub decoder_spatio_temporal_scaling: Vec<bool>,
    pub decoder_inject_noise: Vec<bool>,
    pub downsample_type: Vec<String>,
    pub upsample_residual: Vec<bool>,
    pub upsample_factor: Vec<usize>,
    pub timestep_conditioning: bool,
    pub patch_size: usize,
    pub patch_size_t: usize,
    pub resnet_norm_eps: f64,
    pub scaling_factor: f64,
    pub encoder_causal: bool,
    pub decoder_causal: bool,
    pub spatial_compression_ratio: Option<usize>,
    pub temporal_compression_ratio: Option<usize>,
    /// Timestep passed to a timestep-conditioned decoder (0.9.1+). Not a
    /// diffusers config key: the LTX pipelines take it as `decode_timestep`
    /// (default 0.0); Lightricks recommend 0.05 for 0.9.1, used here. Ignored
    /// by decoders without timestep conditioning.
    pub decode_timestep: f64,
}

impl Default for LtxVaeConfig {
    fn default() -> Self {
        Self::v0_9_0()
    }
}

impl LtxVaeConfig {
    /// Lightricks/LTX-Video 0.9.0 (diffusers' defaults).
    pub fn v0_9_0() -> Self {
        Self {
            in_channels: 3,
            out_channels: 3,
            latent_channels: 128,
            block_out_channels: vec![128, 256, 512, 512],
            down_block_types: vec![DOWN_BLOCK_090.into(); 4],
            decoder_block_out_channels: vec![128, 256, 512, 512],
            layers_per_block: vec![4, 3, 3, 3, 4],
            decoder_layers_per_block: vec![4, 3, 3, 3, 4],
            spatio_temporal_scaling: vec![true, true, true, false],
            decoder_spatio_temporal_scaling: vec![true, true, true, false],
            decoder_inject_noise: vec![false; 5],
            downsample_type: vec!["conv".into(); 4],
            upsample_residual: vec![false; 4],
            upsample_factor: vec![1; 4],
            timestep_conditioning: false,
            patch_size: 4,
            patch_size_t: 1,
            resnet_norm_eps: 1e-6,
            scaling_factor: 1.0,
            encoder_causal: true,
            decoder_causal: false,
            spatial_compression_ratio: None,
            temporal_compression_ratio: None,
            decode_timestep: 0.05,
        }
    }

    /// LTX-Video 0.9.1: the 0.9.0 encoder, a wider timestep-conditioned
    /// decoder with residual upsamplers and noise injection.
    pub fn v0_9_1() -> Self {
        Self {
            decoder_block_out_channels: vec![256, 512, 1024],
            decoder_layers_per_block: vec![5, 6, 7, 8],
            decoder_spatio_temporal_scaling: vec![true, true, true],
            decoder_inject_noise: vec![true, true, true, false],
            upsample_residual: vec![true, true, true],
            upsample_factor: vec![2, 2, 2],
            timestep_conditioning: true,
            ..Self::v0_9_0()
        }
    }

    /// LTX-Video 0.9.5 (also the layout of 0.9.7 / 0.9.8 VAEs): space-to-depth
    /// encoder downsamplers up to 2048 channels, a 0.9.1-style decoder
    /// without noise injection.
    pub fn v0_9_5() -> Self {
        Self {
            block_out_channels: vec![128, 256, 512, 1024, 2048],
            down_block_types: vec![DOWN_BLOCK_095.into(); 4],
            downsample_type: vec!["spatial".into(), "temporal".into(), "spatiotemporal".into(), "spatiotemporal".into()],
            layers_per_block: vec![4, 6, 6, 2, 2],
            spatio_temporal_scaling: vec![true, true, true, true],
            decoder_block_out_channels: vec![256, 512, 1024],
            decoder_layers_per_block: vec![5, 5, 5, 5],
            decoder_spatio_temporal_scaling: vec![true, true, true],
            decoder_inject_noise: vec![false; 4],
            upsample_residual: vec![true, true, true],
            upsample_factor: vec![2, 2, 2],
            timestep_conditioning: true,
            spatial_compression_ratio: Some(32),
            temporal_compression_ratio: Some(8),
            ..Self::v0_9_0()
        }
    }

    /// A layout by version name (`0.9.0`, `0.9.1`, `0.9.5`).
    pub fn version(name: &str) -> Option<Self> {
        match name {
            "0.9.0" => Some(Self::v0_9_0()),
            "0.9.1" => Some(Self::v0_9_1()),
            "0.9.5" | "0.9.7" | "0.9.8" => Some(Self::v0_9_5()),
            _ => None,
        }
    }

    /// True for the 0.9.5+ encoder (diffusers keys this on the last down block type).
    pub fn is_095_encoder(&self) -> bool {
        self.down_block_types.last().map(String::as_str) == Some(DOWN_BLOCK_095)
    }

    /// Number of encoder down blocks (diffusers: one per width for 0.9.0, one
    /// per width transition for 0.9.5).
    pub fn num_down_blocks(&self) -> usize {
        self.block_out_channels.len() - usize::from(self.is_095_encoder())
    }

    /// Whether down block `i` halves height and width.
    pub fn down_block_is_spatial(&self, i: usize) -> bool {
        if !self.spatio_temporal_scaling[i] {
            return false;
        }
        if self.is_095_encoder() && self.down_block_types[i] == DOWN_BLOCK_095 {
            self.downsample_type[i] != "temporal"
        } else {
            true
        }
    }

    /// Spatial compression of the encoder as built: the patch size times 2 per
    /// spatially downsampling block (diffusers' `spatial_compression_ratio`
    /// default counts every scaling block, which is wrong for 0.9.5's
    /// temporal-only block; that config states 32 explicitly).
    pub fn spatial_compression(&self) -> usize {
        let downs = (0..self.num_down_blocks()).filter(|&i| self.down_block_is_spatial(i)).count();
        self.patch_size << downs
    }

    /// Checks the lengths and the options this single-frame port supports,
    /// naming the field at fault.
    pub fn validate(&self) -> Result<(), String> {
        let need = |ok: bool, field: &str, why: String| if ok { Ok(()) } else { Err(format!("{field}: {why}")) };
        need(self.in_channels > 0 && self.out_channels > 0, "in_channels", "channel counts must be positive".into())?;
        need(self.latent_channels > 0, "latent_channels", "must be positive".into())?;
        need(self.patch_size > 0, "patch_size", "must be positive".into())?;
        need(
            self.patch_size_t == 1,
            "patch_size_t",
            format!("{} is not supported: one frame is encoded at a time, so temporal patches must be 1", self.patch_size_t),
        )?;
        need(!self.block_out_channels.is_empty(), "block_out_channels", "is empty".into())?;
        need(self.block_out_channels.iter().all(|&c| c > 0), "block_out_channels", "widths must be positive".into())?;
        let nd = self.num_down_blocks();
        need(nd >= 1, "block_out_channels", "a 0.9.5 encoder needs at least two widths".into())?;
        need(
            self.down_block_types.len() >= nd,
            "down_block_types",
            format!("has {} entries, {nd} down blocks need one each", self.down_block_types.len()),
        )?;
        for t in &self.down_block_types[..nd] {
            need(
                t == DOWN_BLOCK_090 || t == DOWN_BLOCK_095,
                "down_block_types",
                format!("unknown block type {t:?} ({DOWN_BLOCK_090}, {DOWN_BLOCK_095})"),
            )?;
        }
        need(
            self.layers_per_block.len() == nd + 1,
            "layers_per_block",
            format!("has {} entries, expected {} (one per down block and the mid block)", self.layers_per_block.len(), nd + 1),
        )?;
        need(
            self.spatio_temporal_scaling.len() >= nd,
            "spatio_temporal_scaling",
            format!("has {} entries, expected {nd}", self.spatio_temporal_scaling.len()),
        )?;
        if self.is_095_encoder() {
            need(
                self.downsample_type.len() >= nd,
                "downsample_type",
                format!("has {} entries, expected {nd}", self.downsample_type.len()),
            )?;
            for t in &self.downsample_type[..nd] {
                need(
                    ["conv", "spatial", "temporal", "spatiotemporal"].contains(&t.as_str()),
                    "downsample_type",
                    format!("unknown downsampler {t:?} (conv, spatial, temporal, spatiotemporal)"),
                )?;
            }
        }
        let nu = self.decoder_block_out_channels.len();
        need(nu >= 1, "decoder_block_out_channels", "is empty".into())?;
        need(
            self.decoder_layers_per_block.len() == nu + 1,
            "decoder_layers_per_block",
            format!("has {} entries, expected {} (mid block and one per up block)", self.decoder_layers_per_block.len(), nu + 1),
        )?;
        for (field, len) in [
            ("decoder_spatio_temporal_scaling", self.decoder_spatio_temporal_scaling.len()),
            ("upsample_residual", self.upsample_residual.len()),
            ("upsample_factor", self.upsample_factor.len()),
        ] {
            need(len >= nu, field, format!("has {len} entries, expected {nu} (one per up block)"))?;
        }
        need(
            self.decoder_inject_noise.len() > nu,
            "decoder_inject_noise",
            format!("has {} entries, expected {}", self.decoder_inject_noise.len(), nu + 1),
        )?;
        need(self.upsample_factor.iter().all(|&f| f > 0), "upsample_factor", "factors must be positive".into())?;
        need(
            self.scaling_factor.is_finite() && self.scaling_factor > 0.0,
            "scaling_factor",
            "must be finite and positive".into(),
        )?;
        need(self.decode_timestep.is_finite(), "decode_timestep", "must be finite".into())?;
        if let Some(r) = self.spatial_compression_ratio {
            need(
                r == self.spatial_compression(),
                "spatial_compression_ratio",
                format!("{r} differs from the {} the blocks give", self.spatial_compression()),
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_validate_and_compress_32x() {
        for v in ["0.9.0", "0.9.1", "0.9.5"] {
            let c = LtxVaeConfig::version(v).unwrap();
            c.validate().unwrap();
            assert_eq!(c.spatial_compression(), 32, "{v}");
        }
    }

    #[test]
    fn errors_name_the_field() {
        let mut c = LtxVaeConfig::v0_9_1();
        c.decoder_layers_per_block.pop();
        assert!(c.validate().unwrap_err().starts_with("decoder_layers_per_block"));
        let mut c = LtxVaeConfig::v0_9_0();
        c.patch_size_t = 2;
        assert!(c.validate().unwrap_err().starts_with("patch_size_t"));
    }
}
