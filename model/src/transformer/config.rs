//! The numbers the dual-branch transformer needs, separated from the full
//! [`crate::config::WorldFlyConfig`] so that the denoiser can be built and
//! tested without a text encoder or a frame codec.

use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// Which model the config builds (the paper's main model and its two comparisons).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Full WorldFly: world-model branch + action-expert branch, coupled every N layers.
    #[serde(rename = "worldfly")]
    WorldFly,
    /// The paper's "w/o DB" ablation: the same two branches, but the coupling
    /// blocks lose their cross-branch attention (each branch sees only its own
    /// tokens, the clean history and the instruction).
    NoCoupling,
    /// A single-stream flow-matching policy like Pi-0-UAV: only the action
    /// branch (conditioned on the history latents and the instruction), no
    /// world branch, no future frames.
    ActionOnly,
}

impl Variant {
    /// The name used in `config.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::WorldFly => "worldfly",
            Variant::NoCoupling => "no-coupling",
            Variant::ActionOnly => "action-only",
        }
    }

    /// True when the model has a world-model branch (and predicts future frames).
    pub fn has_world_branch(self) -> bool {
        !matches!(self, Variant::ActionOnly)
    }

    /// True when the coupling blocks carry cross-branch attention.
    pub fn has_coupling(self) -> bool {
        matches!(self, Variant::WorldFly)
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Variant {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "worldfly" => Ok(Variant::WorldFly),
            "no-coupling" => Ok(Variant::NoCoupling),
            "action-only" => Ok(Variant::ActionOnly),
            other => Err(ModelError::Config {
                field: "variant",
                reason: format!("unknown variant {other:?} (expected worldfly, no-coupling or action-only)"),
            }),
        }
    }
}

/// Shape of the denoiser. All widths are model widths (not head dims).
#[derive(Debug, Clone, PartialEq)]
pub struct DualBranchConfig {
    pub variant: Variant,
    /// L_h: clean history frames.
    pub history_length: usize,
    /// K: future frames and actions predicted per call.
    pub chunk_length: usize,
    /// C, h, w of one normalised frame latent.
    pub latent_channels: usize,
    pub latent_height: usize,
    pub latent_width: usize,
    /// Spatial patch size over the latent grid (tokens per frame = (h/p)(w/p)).
    pub patch_size: usize,
    /// D_txt: width of the text encoder's output E_I.
    pub text_dim: usize,
    pub d_world: usize,
    pub d_act: usize,
    pub world_heads: usize,
    pub act_heads: usize,
    pub num_layers: usize,
    /// N: layer i (1-based) with i % N == 0 is a Dual-Branch Coupling Block.
    pub coupling_every: usize,
    /// MLP hidden width = mlp_ratio * width.
    pub mlp_ratio: usize,
    /// Width of the sinusoidal embedding of tau before the per-branch MLP.
    pub time_embed_dim: usize,
    /// Action vector width (8).
    pub action_dim: usize,
    /// Add a projection of the mean-pooled instruction encoding to the flow
    /// time embedding that drives every adaLN of both branches (SD3 / FLUX
    /// add their pooled text vector the same way). Off in the paper, which
    /// reads the instruction only through cross-attention.
    pub pooled_text: bool,
    /// Add a linear map of the whole clean history (all L_h latents,
    /// flattened) to the same adaLN conditioning of both branches: a global
    /// view of the frames next to their patch tokens, like Diffusion
    /// Policy's FiLM conditioning on the observation. Off in the paper.
    pub history_conditioning: bool,
    /// Add an MLP of the sinusoidal embeddings of the odometry (distance
    /// flown, yaw turned: `worldfly_proto::Odometry::features`) to the same
    /// adaLN conditioning of both branches, the way tau enters: the progress
    /// along the instruction that three frames cannot show. Off in the paper.
    pub odometry_conditioning: bool,
    /// With `odometry_conditioning`, read the distance flown along the
    /// current straight leg too (`Odometry::leg_distance_m`): the
    /// instructions give each leg's length, which the distance since the
    /// start only shows summed over the legs before. Off in the paper.
    pub odometry_leg: bool,
}

impl DualBranchConfig {
    /// Tokens per latent frame.
    pub fn tokens_per_frame(&self) -> usize {
        (self.latent_height / self.patch_size) * (self.latent_width / self.patch_size)
    }

    /// Numbers in the flattened clean history (L_h C h w), the input of
    /// `history_conditioning`.
    pub fn flat_history_len(&self) -> usize {
        self.history_length * self.latent_channels * self.latent_height * self.latent_width
    }

    /// Odometry values per sample (`worldfly_proto::odometry_feature_count`),
    /// the input of `odometry_conditioning`.
    pub fn odometry_features(&self) -> usize {
        worldfly_proto::odometry_feature_count(self.odometry_leg)
    }

    /// Frames in the world branch (history + future).
    pub fn num_frames(&self) -> usize {
        self.history_length + self.chunk_length
    }

    /// Length of one patch token before embedding (C p p).
    pub fn patch_dim(&self) -> usize {
        self.latent_channels * self.patch_size * self.patch_size
    }

    /// Tokens in the world branch.
    pub fn world_tokens(&self) -> usize {
        self.num_frames() * self.tokens_per_frame()
    }

    /// Tokens in the action branch: the projected clean history patches, then K action tokens.
    pub fn action_branch_tokens(&self) -> usize {
        self.history_length * self.tokens_per_frame() + self.chunk_length
    }

    /// Whether layer `index` (0-based) is a Dual-Branch Coupling Block
    /// (the paper inserts one every N layers: layers N, 2N, ... counted from 1).
    pub fn is_coupling_layer(&self, index: usize) -> bool {
        self.coupling_every > 0 && (index + 1) % self.coupling_every == 0
    }

    /// Checks the shape constraints; names the offending field.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |field: &'static str, reason: String| Err(ModelError::Config { field, reason });
        // Upper bounds far above any real model, so that a corrupt config
        // is an error rather than an allocation that aborts the process.
        for (field, value, cap) in [
            ("history_length", self.history_length, 64),
            ("chunk_length", self.chunk_length, 64),
            ("num_layers", self.num_layers, 1024),
        ] {
            if value == 0 {
                return bad(field, "must be at least 1".into());
            }
            if value > cap {
                return bad(field, format!("{value} is above the limit of {cap}"));
            }
        }
        if self.patch_size == 0 || self.latent_height % self.patch_size != 0 || self.latent_width % self.patch_size != 0 {
            return bad(
                "patch_size",
                format!("{} must divide the latent grid {}x{}", self.patch_size, self.latent_height, self.latent_width),
            );
        }
        if self.latent_channels == 0 {
            return bad("latent_channels", "must be at least 1".into());
        }
        if self.variant == Variant::WorldFly && !(1..=self.num_layers).contains(&self.coupling_every) {
            // 0 or more than the layers would build no coupling block: the
            // no-coupling ablation under the worldfly name.
            return bad(
                "coupling_every",
                format!("must be in 1..={} (num_layers) for the worldfly variant, got {}", self.num_layers, self.coupling_every),
            );
        }
        if self.variant.has_world_branch() && (self.world_heads == 0 || self.d_world % self.world_heads != 0) {
            return bad("world_heads", format!("{} must divide d_world {}", self.world_heads, self.d_world));
        }
        if self.act_heads == 0 || self.d_act % self.act_heads != 0 {
            return bad("act_heads", format!("{} must divide d_act {}", self.act_heads, self.d_act));
        }
        if self.time_embed_dim == 0 || self.time_embed_dim % 2 != 0 {
            return bad("time_embed_dim", "must be a positive even number".into());
        }
        if self.mlp_ratio == 0 {
            return bad("mlp_ratio", "must be at least 1".into());
        }
        if self.text_dim == 0 {
            return bad("text_dim", "must be at least 1".into());
        }
        Ok(())
    }
}
