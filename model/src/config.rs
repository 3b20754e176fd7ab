//! `WorldFlyConfig`: the model directory's `config.json` (Hugging Face style:
//! one flat JSON object, nested only for the text encoder and the codec).
//!
//! Every value of the paper's "Model hyperparameters" table is a named field:
//!
//! | paper | field | `paper` preset |
//! |---|---|---|
//! | H, W | `image_height`, `image_width` | 224 x 224 |
//! | L_h | `history_length` | 3 |
//! | K | `chunk_length` | 4 |
//! | L_txt | `max_instruction_tokens` | 250 |
//! | D_txt | `text_dim` | 4096 |
//! | D_world | `d_world` | 2048 |
//! | D_act | `d_act` | 512 |
//! | N_layer | `num_layers` | 28 |
//! | N | `coupling_every` | 5 |
//! | m | `action_cache_size` | 4 |
//! | alpha | `action_vote_decay` | 0.2 |
//!
//! plus the paper's 50 denoising steps (`denoising_steps`), lambda = 1
//! (`lambda_action`), and the values the paper leaves open (heads, MLP
//! ratio, patch size, tau embedding width, latent grid), each documented on
//! its field. The action cache (m, alpha) is the paper's inference-time voting
//! over overlapping action chunks (its "WorldFly-Long" variant); the values
//! are stored for the client that runs that loop, the model itself does not
//! use them.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::codec::{ConvVaeConfig, LtxVaeConfig};
use crate::error::ModelError;
use crate::flow::{ActionNormalizer, ActionPrediction, TauSampling};
use crate::text::T5Config;
use crate::transformer::{DualBranchConfig, Variant};

/// Which frame codec the model uses, with its settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", content = "config")]
// The LTX variant carries diffusers' whole config (a few hundred bytes); a
// config is built once per model load, so boxing it would buy nothing.
#[allow(clippy::large_enum_variant)]
pub enum CodecConfig {
    /// The small convolutional VAE of `codec::conv_vae` (tiny and small presets).
    #[serde(rename = "worldfly-conv-vae")]
    ConvVae(ConvVaeConfig),
    /// The LTX-Video VAE of the paper (`codec::ltx`), with diffusers'
    /// `AutoencoderKLLTXVideo` config fields.
    #[serde(rename = "ltx-video-vae")]
    LtxVideo(LtxVaeConfig),
}

impl CodecConfig {
    /// `(C, h, w)` of one frame's latent for an `image_height x image_width` frame.
    pub fn latent_shape(&self, image_height: usize, image_width: usize) -> (usize, usize, usize) {
        match self {
            CodecConfig::ConvVae(c) => {
                let (h, w) = c.latent_size();
                (c.latent_channels, h, w)
            }
            CodecConfig::LtxVideo(c) => {
                let f = c.spatial_compression().max(1);
                (c.latent_channels, image_height / f, image_width / f)
            }
        }
    }

    /// Stable codec name (as `FrameCodec::name`).
    pub fn name(&self) -> &'static str {
        match self {
            CodecConfig::ConvVae(_) => crate::codec::CONV_VAE_NAME,
            CodecConfig::LtxVideo(_) => crate::codec::LTX_VAE_NAME,
        }
    }
}

fn one() -> f64 {
    1.0
}

fn default_model_type() -> String {
    "worldfly".into()
}

/// The whole model's hyper-parameters (`config.json`). Unknown fields are
/// refused: a misspelt flag (`"pooled_txt"`) would otherwise read as its
/// default and the weights would load into another architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldFlyConfig {
    /// Always `"worldfly"` (HF `model_type`).
    #[serde(default = "default_model_type")]
    pub model_type: String,
    /// Preset the config was made from (`tiny`, `small`, `medium`, `paper`, `paper-reduced`, or custom).
    pub preset: String,
    /// `worldfly` | `no-coupling` | `action-only`.
    pub variant: Variant,
    /// H: frames are resized to this before encoding (the internal resolution).
    pub image_height: usize,
    /// W.
    pub image_width: usize,
    /// L_h: history frames o_{t-2}, o_{t-1}, o_t.
    pub history_length: usize,
    /// K: actions and future frames per plan.
    pub chunk_length: usize,
    /// L_txt: longer instructions are truncated (EOS kept) and the response says so.
    pub max_instruction_tokens: usize,
    /// D_txt: the text encoder's output width (must equal `text.d_model`).
    pub text_dim: usize,
    /// D_world.
    pub d_world: usize,
    /// D_act.
    pub d_act: usize,
    /// N_layer: layers of each branch.
    pub num_layers: usize,
    /// N: a Dual-Branch Coupling Block at layers N, 2N, ... (1-based).
    pub coupling_every: usize,
    /// Attention heads of the world branch (paper: unspecified; 128-dim heads).
    pub world_heads: usize,
    /// Attention heads of the action branch (paper: unspecified; 64-dim heads).
    pub act_heads: usize,
    /// MLP hidden width / model width (paper: unspecified; 4 as DiT).
    pub mlp_ratio: usize,
    /// Spatial patch size over the latent grid (paper: unspecified).
    pub patch_size: usize,
    /// Sinusoidal tau embedding width before the per-branch MLP (DiT: 256).
    pub time_embed_dim: usize,
    /// C of one latent frame (must match the codec).
    pub latent_channels: usize,
    /// h of one latent frame.
    pub latent_height: usize,
    /// w of one latent frame.
    pub latent_width: usize,
    /// Action vector width (8, the OpenFly encoding).
    pub action_dim: usize,
    /// m: size of the action-chunk cache for voting (client side).
    pub action_cache_size: usize,
    /// alpha: decay of the voting weights of older cached chunks (client side).
    pub action_vote_decay: f64,
    /// Default Euler steps S when a request does not choose (paper: 50).
    pub denoising_steps: usize,
    /// lambda in L = L_W + lambda L_A (paper: 1).
    pub lambda_action: f64,
    /// How training draws the flow time tau (`flow::TauSampling`; the paper
    /// does not say). A training choice, recorded so a model directory says
    /// how it was trained; inference does not read it.
    #[serde(default)]
    pub tau_sampling: TauSampling,
    /// What the action head predicts (`flow::ActionPrediction`): the
    /// velocity (the paper's, the default) or the clean action. Training and
    /// inference both read it.
    #[serde(default)]
    pub action_prediction: ActionPrediction,
    /// Condition every adaLN on the mean-pooled instruction encoding as
    /// well as on tau (`transformer::DualBranchConfig::pooled_text`; not the
    /// paper's, which reads the instruction only through cross-attention).
    /// Absent in configs written before 19 Dec: off. Changes the weights.
    #[serde(default)]
    pub pooled_text: bool,
    /// Condition every adaLN on a linear map of the flattened clean history
    /// as well (`transformer::DualBranchConfig::history_conditioning`; not
    /// the paper's). Absent in configs written before 19 Dec: off. Changes
    /// the weights.
    #[serde(default)]
    pub history_conditioning: bool,
    /// Condition every adaLN on the UAV's odometry as well: distance flown
    /// and yaw turned since the episode started
    /// (`transformer::DualBranchConfig::odometry_conditioning`; not the
    /// paper's, which sees only the frames and the instruction). Every plan
    /// request must then carry odometry. Absent in configs written before
    /// 20 Dec: off. Changes the weights.
    #[serde(default)]
    pub odometry_conditioning: bool,
    /// With `odometry_conditioning`, read the distance flown since the last
    /// turn too (`worldfly_proto::Odometry::leg_distance_m`;
    /// `transformer::DualBranchConfig::odometry_leg`; not the paper's).
    /// Every plan request's odometry must then carry it. Absent in configs
    /// written before 21 Dec, evening: off. Changes the weights.
    #[serde(default)]
    pub odometry_leg: bool,
    /// Standard deviation of the action noise the sampler starts from
    /// (tau = 1). 1 is the trained prior (the paper's sampler); below 1 is
    /// the "temperature" knob of flow / diffusion policies: samples move
    /// towards the mode the model predicts, trading diversity for fewer
    /// off-table vectors (an inference choice, not the paper's; reported
    /// separately when used). The world noise is never scaled.
    #[serde(default = "one")]
    pub action_noise_scale: f64,
    /// Normalisation of centred action vectors (see `flow::ActionNormalizer`).
    #[serde(default)]
    pub action_normalizer: ActionNormalizer,
    /// Text encoder (T5, HF field names).
    pub text: T5Config,
    /// Frame codec.
    pub codec: CodecConfig,
}

impl WorldFlyConfig {
    /// Test preset: a whole Plan in well under a second on CPU. 32x32 frames,
    /// 4 x 8 x 8 latents, patch 2: 16 tokens per frame, 112 world tokens.
    pub fn tiny() -> Self {
        let codec = ConvVaeConfig::tiny();
        let text = T5Config::tiny();
        Self {
            model_type: default_model_type(),
            preset: "tiny".into(),
            variant: Variant::WorldFly,
            image_height: codec.image_size[0],
            image_width: codec.image_size[1],
            history_length: 3,
            chunk_length: 4,
            max_instruction_tokens: 64,
            text_dim: text.d_model,
            d_world: 32,
            d_act: 16,
            num_layers: 2,
            coupling_every: 2,
            world_heads: 2,
            act_heads: 2,
            mlp_ratio: 2,
            patch_size: 2,
            time_embed_dim: 32,
            latent_channels: codec.latent_channels,
            latent_height: codec.latent_size().0,
            latent_width: codec.latent_size().1,
            action_dim: worldfly_proto::action::ACTION_DIM,
            action_cache_size: 4,
            action_vote_decay: 0.2,
            denoising_steps: 50,
            lambda_action: 1.0,
            tau_sampling: TauSampling::Uniform,
            action_prediction: ActionPrediction::Velocity,
            pooled_text: false,
            history_conditioning: false,
            odometry_conditioning: false,
            odometry_leg: false,
            action_noise_scale: 1.0,
            action_normalizer: ActionNormalizer::from_table(),
            text,
            codec: CodecConfig::ConvVae(codec),
        }
    }

    /// The bundled default: 64x64 internal resolution (frames resized on
    /// input), 8 x 8 x 8 latents, patch 2: 16 tokens per frame, 112 world
    /// tokens; D_world 192 (3 heads of 64), D_act 128 (2 heads of 64),
    /// 8 layers with a coupling block every 4 (two couplings, as the paper's
    /// 28 / 5 gives five), T5 small (128-dim) trained from scratch:
    /// 9.9 M denoiser parameters, 1.3 GFLOP per denoising step. A first cut
    /// at D_world 256 / 10 layers (18 M, 2.6 GFLOP per step) measured
    /// 130-190 ms per step on the shared 2-core machine, far over the
    /// 0.2-0.4 s budget of a 10-step plan.
    pub fn small() -> Self {
        let codec = ConvVaeConfig::small();
        let text = T5Config::small();
        Self {
            model_type: default_model_type(),
            preset: "small".into(),
            variant: Variant::WorldFly,
            image_height: codec.image_size[0],
            image_width: codec.image_size[1],
            history_length: 3,
            chunk_length: 4,
            max_instruction_tokens: 250,
            text_dim: text.d_model,
            d_world: 192,
            d_act: 128,
            num_layers: 8,
            coupling_every: 4,
            world_heads: 3,
            act_heads: 2,
            mlp_ratio: 4,
            patch_size: 2,
            time_embed_dim: 128,
            latent_channels: codec.latent_channels,
            latent_height: codec.latent_size().0,
            latent_width: codec.latent_size().1,
            action_dim: worldfly_proto::action::ACTION_DIM,
            action_cache_size: 4,
            action_vote_decay: 0.2,
            // 10 Euler steps instead of the paper's 50: on 2 CPU cores a 50-step
            // plan takes seconds; the sampler is a config value, so
            // `--denoising-steps` (server, sim-client) can ask for more.
            denoising_steps: 10,
            lambda_action: 1.0,
            tau_sampling: TauSampling::Uniform,
            action_prediction: ActionPrediction::Velocity,
            pooled_text: false,
            history_conditioning: false,
            odometry_conditioning: false,
            odometry_leg: false,
            action_noise_scale: 1.0,
            action_normalizer: ActionNormalizer::from_table(),
            text,
            codec: CodecConfig::ConvVae(codec),
        }
    }

    /// [`WorldFlyConfig::small`] made wider at the same depth: D_world 256
    /// (4 heads of 64, small has 192), D_act 256 (4 heads of 64, small has
    /// 128), 8 layers, a coupling block every 4; the same 64x64 frames, VAE
    /// and T5, so a `small` run's tokenizer, VAE and latent cache serve it
    /// unchanged. For asking whether the small policies are short of
    /// capacity: action-only grows from 3.0 M to 11.3 M denoiser
    /// parameters (a training step of 16 takes 2.4 times as long), WorldFly
    /// from 9.9 M to 23.7 M (2.8 GFLOP per denoising step). Not bundled: a
    /// plan costs 2.5-3 times the small one's.
    pub fn medium() -> Self {
        Self {
            preset: "medium".into(),
            d_world: 256,
            d_act: 256,
            world_heads: 4,
            act_heads: 4,
            ..Self::small()
        }
    }

    /// The paper's model: 224x224, LTX-Video latents 128 x 7 x 7 (patch 1: 49
    /// tokens per frame, 343 world tokens), T5 v1.1 XXL (4096-dim, 250
    /// tokens), D_world 2048 (16 heads), D_act 512 (8 heads), 28 layers,
    /// coupling every 5.
    pub fn paper() -> Self {
        let text = T5Config::v1_1_xxl();
        // LTX-Video 0.9.1's VAE (the paper names no version; every 0.9.x VAE
        // gives the same 128 x 7 x 7 latents, `LtxVaeConfig::version` has the others).
        let codec = CodecConfig::LtxVideo(LtxVaeConfig::v0_9_1());
        Self {
            model_type: default_model_type(),
            preset: "paper".into(),
            variant: Variant::WorldFly,
            image_height: 224,
            image_width: 224,
            history_length: 3,
            chunk_length: 4,
            max_instruction_tokens: 250,
            text_dim: text.d_model,
            d_world: 2048,
            d_act: 512,
            num_layers: 28,
            coupling_every: 5,
            world_heads: 16,
            act_heads: 8,
            mlp_ratio: 4,
            patch_size: 1,
            time_embed_dim: 256,
            latent_channels: 128,
            latent_height: 7,
            latent_width: 7,
            action_dim: worldfly_proto::action::ACTION_DIM,
            action_cache_size: 4,
            action_vote_decay: 0.2,
            denoising_steps: 50,
            lambda_action: 1.0,
            tau_sampling: TauSampling::Uniform,
            action_prediction: ActionPrediction::Velocity,
            pooled_text: false,
            history_conditioning: false,
            odometry_conditioning: false,
            odometry_leg: false,
            action_noise_scale: 1.0,
            action_normalizer: ActionNormalizer::from_table(),
            text,
            codec,
        }
    }

    /// The paper's frame pipeline with a CPU-sized denoiser: everything of
    /// [`WorldFlyConfig::paper`] that touches frames (224x224, the real
    /// LTX-Video 0.9.1 VAE at full width, 128 x 7 x 7 latents, patch 1,
    /// L_h = 3, K = 4) but the `small` preset's T5 and a 2-layer denoiser
    /// (D_world 256, D_act 128) instead of T5 XXL and 28 layers at 2048
    /// (about 12 B parameters with T5, which do not fit a 24 GiB machine in
    /// f32). For end-to-end runs of the paper's codec through the server.
    pub fn paper_reduced() -> Self {
        let text = T5Config::small();
        Self {
            preset: "paper-reduced".into(),
            text_dim: text.d_model,
            text,
            d_world: 256,
            d_act: 128,
            num_layers: 2,
            coupling_every: 2,
            world_heads: 2,
            act_heads: 2,
            time_embed_dim: 128,
            denoising_steps: 10,
            ..Self::paper()
        }
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self, ModelError> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "medium" => Ok(Self::medium()),
            "paper" => Ok(Self::paper()),
            "paper-reduced" => Ok(Self::paper_reduced()),
            other => Err(ModelError::config(
                "preset",
                format!("unknown preset {other:?} (tiny, small, medium, paper, paper-reduced)"),
            )),
        }
    }

    /// The same config with another variant.
    pub fn with_variant(mut self, variant: Variant) -> Self {
        self.variant = variant;
        self
    }

    /// The denoiser's shape.
    pub fn dual_branch(&self) -> DualBranchConfig {
        DualBranchConfig {
            variant: self.variant,
            history_length: self.history_length,
            chunk_length: self.chunk_length,
            latent_channels: self.latent_channels,
            latent_height: self.latent_height,
            latent_width: self.latent_width,
            patch_size: self.patch_size,
            text_dim: self.text_dim,
            d_world: self.d_world,
            d_act: self.d_act,
            world_heads: self.world_heads,
            act_heads: self.act_heads,
            num_layers: self.num_layers,
            coupling_every: self.coupling_every,
            mlp_ratio: self.mlp_ratio,
            time_embed_dim: self.time_embed_dim,
            action_dim: self.action_dim,
            pooled_text: self.pooled_text,
            history_conditioning: self.history_conditioning,
            odometry_conditioning: self.odometry_conditioning,
            odometry_leg: self.odometry_leg,
        }
    }

    /// Checks every cross-field constraint, naming the field at fault.
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.model_type != "worldfly" {
            return Err(ModelError::config("model_type", format!("expected \"worldfly\", got {:?}", self.model_type)));
        }
        if self.action_dim != worldfly_proto::action::ACTION_DIM {
            return Err(ModelError::config(
                "action_dim",
                format!("must be {} (the action table), got {}", worldfly_proto::action::ACTION_DIM, self.action_dim),
            ));
        }
        if self.text_dim != self.text.d_model {
            return Err(ModelError::config(
                "text_dim",
                format!("{} differs from text.d_model {}", self.text_dim, self.text.d_model),
            ));
        }
        if self.max_instruction_tokens < 2 {
            return Err(ModelError::config("max_instruction_tokens", "must be at least 2 (a piece and the EOS)"));
        }
        if self.denoising_steps == 0 || self.denoising_steps > crate::plan::MAX_DENOISING_STEPS {
            return Err(ModelError::config(
                "denoising_steps",
                format!("must be in 1..={}, got {}", crate::plan::MAX_DENOISING_STEPS, self.denoising_steps),
            ));
        }
        self.text.validate().map_err(|e| ModelError::config("text", e))?;
        if !self.action_noise_scale.is_finite() || self.action_noise_scale < 0.0 {
            return Err(ModelError::config("action_noise_scale", "must be a finite number >= 0"));
        }
        if self.odometry_leg && !self.odometry_conditioning {
            return Err(ModelError::config("odometry_leg", "needs odometry_conditioning: the leg distance is one of the odometry features"));
        }
        if !self.lambda_action.is_finite() || self.lambda_action < 0.0 {
            return Err(ModelError::config("lambda_action", "must be finite and >= 0"));
        }
        self.tau_sampling.validate().map_err(|e| ModelError::config("tau_sampling", e))?;
        if self.image_height == 0 || self.image_width == 0 {
            return Err(ModelError::config("image_height", "image size must be positive"));
        }
        if let CodecConfig::ConvVae(c) = &self.codec {
            c.validate().map_err(|e| ModelError::config("codec", e.to_string()))?;
            if c.image_size != [self.image_height, self.image_width] {
                return Err(ModelError::config(
                    "codec",
                    format!(
                        "codec image_size {:?} differs from image_height x image_width {}x{}",
                        c.image_size, self.image_height, self.image_width
                    ),
                ));
            }
        }
        if let CodecConfig::LtxVideo(c) = &self.codec {
            c.validate().map_err(|e| ModelError::config("codec", e))?;
            let f = c.spatial_compression();
            if !self.image_height.is_multiple_of(f) || !self.image_width.is_multiple_of(f) {
                return Err(ModelError::config(
                    "image_height",
                    format!("{}x{} is not a multiple of the LTX VAE's {f}x compression", self.image_height, self.image_width),
                ));
            }
        }
        let shape = self.codec.latent_shape(self.image_height, self.image_width);
        if shape != (self.latent_channels, self.latent_height, self.latent_width) {
            return Err(ModelError::config(
                "latent_channels",
                format!(
                    "latent C x h x w {}x{}x{} differs from the codec's {}x{}x{}",
                    self.latent_channels, self.latent_height, self.latent_width, shape.0, shape.1, shape.2
                ),
            ));
        }
        self.action_normalizer.validate().map_err(|e| ModelError::config("action_normalizer", e))?;
        self.dual_branch().validate()
    }

    /// Reads and validates a `config.json`.
    pub fn from_file(path: &Path) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path).map_err(|e| ModelError::file(path, e))?;
        let cfg: Self = serde_json::from_slice(&bytes).map_err(|e| ModelError::file(path, e))?;
        cfg.validate().map_err(|e| ModelError::file(path, e))?;
        Ok(cfg)
    }

    /// Writes `config.json` (pretty, atomically: temp file then rename).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let json = serde_json::to_vec_pretty(self).map_err(|e| ModelError::file(path, e))?;
        crate::checkpoint::write_atomic(path, &json)
    }

    /// Parameters per part: (text encoder, world branch, action branch).
    pub fn parameter_counts(&self) -> (usize, usize, usize) {
        let db = self.dual_branch();
        (self.text.num_parameters(), db.world_params(), db.action_params())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_through_json() {
        for name in ["tiny", "small", "medium", "paper", "paper-reduced"] {
            let cfg = WorldFlyConfig::preset(name).unwrap();
            cfg.validate().unwrap();
            let json = serde_json::to_string_pretty(&cfg).unwrap();
            let back: WorldFlyConfig = serde_json::from_str(&json).unwrap();
            assert_eq!(back, cfg, "{name}");
        }
        let json = serde_json::to_value(WorldFlyConfig::tiny().with_variant(Variant::NoCoupling)).unwrap();
        assert_eq!(json["variant"], "no-coupling");
        assert_eq!(json["codec"]["kind"], "worldfly-conv-vae");
    }

    #[test]
    fn paper_preset_has_the_table_values() {
        let p = WorldFlyConfig::paper();
        assert_eq!((p.image_height, p.image_width, p.history_length, p.chunk_length), (224, 224, 3, 4));
        assert_eq!((p.max_instruction_tokens, p.text_dim), (250, 4096));
        assert_eq!((p.d_world, p.d_act, p.num_layers, p.coupling_every), (2048, 512, 28, 5));
        assert_eq!((p.action_cache_size, p.action_vote_decay), (4, 0.2));
        assert_eq!((p.denoising_steps, p.lambda_action), (50, 1.0));
        assert_eq!(p.dual_branch().world_tokens(), 7 * 49);
        assert_eq!(WorldFlyConfig::small().dual_branch().world_tokens(), 112);
    }

    #[test]
    fn medium_is_small_made_wider_on_the_same_frames() {
        let (small, medium) = (WorldFlyConfig::small(), WorldFlyConfig::medium());
        assert_eq!((medium.d_world, medium.d_act, medium.num_layers, medium.coupling_every), (256, 256, small.num_layers, small.coupling_every));
        // 64-dim heads in both branches, as in small.
        assert_eq!((medium.d_world / medium.world_heads, medium.d_act / medium.act_heads), (64, 64));
        // Everything a small run's work directory holds (tokenizer, VAE, latent cache) fits it unchanged.
        assert_eq!((&medium.text, &medium.codec, medium.image_height, medium.image_width), (&small.text, &small.codec, small.image_height, small.image_width));
        assert_eq!(medium.dual_branch().world_tokens(), small.dual_branch().world_tokens());
        let widths_only = WorldFlyConfig { preset: "small".into(), d_world: small.d_world, d_act: small.d_act, world_heads: small.world_heads, act_heads: small.act_heads, ..medium.clone() };
        assert_eq!(widths_only, small);
        assert_eq!(WorldFlyConfig::preset("medium").unwrap(), medium);
    }

    #[test]
    fn inconsistent_fields_are_named() {
        let mut cfg = WorldFlyConfig::tiny();
        cfg.text_dim += 1;
        assert!(matches!(cfg.validate(), Err(ModelError::Config { field: "text_dim", .. })));
        let mut cfg = WorldFlyConfig::tiny();
        cfg.patch_size = 3;
        assert!(matches!(cfg.validate(), Err(ModelError::Config { field: "patch_size", .. })));
        let mut cfg = WorldFlyConfig::tiny();
        cfg.latent_channels = 5;
        assert!(matches!(cfg.validate(), Err(ModelError::Config { field: "latent_channels", .. })));
    }

    /// Values that would build another architecture than named, or panic or
    /// abort while building, are refused naming the field.
    #[test]
    fn out_of_range_values_are_refused() {
        let field = |cfg: WorldFlyConfig| match cfg.validate() {
            Err(ModelError::Config { field, .. }) => field,
            other => panic!("expected a config error, got {other:?}"),
        };
        let tiny = WorldFlyConfig::tiny;
        assert_eq!(field(WorldFlyConfig { coupling_every: 0, ..tiny() }), "coupling_every");
        assert_eq!(field(WorldFlyConfig { coupling_every: tiny().num_layers + 1, ..tiny() }), "coupling_every");
        // The ablation builds no coupling block whatever the value.
        WorldFlyConfig { coupling_every: 0, ..tiny().with_variant(Variant::NoCoupling) }.validate().unwrap();
        assert_eq!(field(WorldFlyConfig { denoising_steps: 1001, ..tiny() }), "denoising_steps");
        assert_eq!(field(WorldFlyConfig { num_layers: 100_000_000_000, ..tiny() }), "num_layers");
        assert_eq!(field(WorldFlyConfig { num_layers: 0, ..tiny() }), "num_layers");
        assert_eq!(field(WorldFlyConfig { chunk_length: 1000, ..tiny() }), "chunk_length");
        let mut cfg = tiny();
        cfg.text.relative_attention_max_distance = cfg.text.relative_attention_num_buckets / 4;
        assert_eq!(field(cfg), "text");
        if let CodecConfig::ConvVae(c) = &tiny().codec {
            let many = ConvVaeConfig { channel_multipliers: vec![1; 65], ..c.clone() };
            assert!(many.validate().is_err(), "65 levels would overflow the downsample factor");
        }
    }

    #[test]
    fn a_misspelt_field_is_refused() {
        let mut json = serde_json::to_value(WorldFlyConfig::tiny()).unwrap();
        json.as_object_mut().unwrap().insert("pooled_txt".into(), true.into());
        let err = serde_json::from_value::<WorldFlyConfig>(json).unwrap_err().to_string();
        assert!(err.contains("pooled_txt"), "{err}");
    }
}
