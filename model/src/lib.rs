//! The WorldFly model in candle (issue 4): config presets, text encoder,
//! frame codec, the dual-branch coupled flow-matching transformer, the loss and
//! sampler, checkpoints and the batched inference API the server calls.
//!
//! Module map:
//! * [`config`]: `WorldFlyConfig` (the model directory's `config.json`) and presets.
//! * `text`: T5 text encoder with padding mask and the instruction tokenizer.
//! * `codec`: per-frame codecs (`FrameCodec`, the small `ConvVae`, the LTX-Video VAE).
//! * [`transformer`]: the dual-branch denoiser (world-model + action-expert branches).
//! * [`flow`]: flow-matching loss, Euler sampler, action normalisation and decoding.
//! * [`plan`]: `WorldFly`, the bundled model, and its batched `plan` API.
//! * [`checkpoint`]: save a `VarMap` to safetensors atomically, load with mmap, directory SHA-256.
pub mod average;
pub mod codec;
pub mod text;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod flow;
pub mod kernels;
pub mod plan;
pub mod preprocess;
pub mod transformer;

pub use config::{CodecConfig, WorldFlyConfig};
pub use error::{ModelError, ModelResult};
pub use plan::{
    model_sha256, save_model_dir, FrameInput, FrameLatent, Instruction, PlanInput, PlanOutput, PlanTimings, PreparedPlan,
    Rgb8Image, TextEmbedding, WorldFly,
};
pub use transformer::{DualBranchConfig, DualBranchTransformer, Variant};
