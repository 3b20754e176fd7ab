//! The inference API the server calls: [`WorldFly`] bundles the config, the
//! tokenizer, the T5 text encoder, the frame codec and the denoiser, and plans
//! batches of requests.
//!
//! A plan is three separable steps so the server can cache the first two by
//! content hash (an episode sends the same instruction and two of the same
//! frames at every step):
//!
//! 1. [`WorldFly::encode_instruction`] -> [`TextEmbedding`] (T5 output of the
//!    unpadded instruction, once per distinct instruction);
//! 2. [`WorldFly::encode_frames`] -> one [`FrameLatent`] per frame;
//! 3. [`WorldFly::plan_with`] on [`PreparedPlan`]s: pads the instructions of
//!    the batch, computes every block's instruction keys/values *once*, embeds
//!    the clean history once, runs the S Euler steps for the whole batch, and
//!    decodes actions (and, when asked, future frames).
//!
//! [`WorldFly::plan`] does all three for raw [`PlanInput`]s.

use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::{self, CONFIG_FILE, TEXT_PREFIX, TOKENIZER_FILE, TRANSFORMER_PREFIX};
use crate::codec::{ConvVae, FrameCodec, LtxVideoVae, CONV_VAE_PREFIX, LTX_VAE_PREFIX};
use crate::config::{CodecConfig, WorldFlyConfig};
use crate::error::ModelError;
use crate::flow::{decode_actions, euler_sample, seeded_normal, PlannedAction};
use crate::text::{InstructionTokenizer, T5TextEncoder, TokenizedInstruction};
use crate::transformer::DualBranchTransformer;
use worldfly_proto::{odometry_feature_count, Odometry};

/// Sentences the tokenizer of an untrained model ([`WorldFly::write_untrained`])
/// is fitted on.
pub const UNTRAINED_CORPUS: &[&str] = &[
    "Fly forward past the red tower and turn left at the second intersection.",
    "Turn right at the glass rotunda, then continue straight to the end of the street.",
    "Go up and move forward until you reach the yellow building on your left.",
    "Follow the street, take the first right and stop near the tall tower.",
    "Head towards the blue landmark, turn left at the junction and land at the corner.",
];

/// Requests asking for more Euler steps than this are refused (a sanity cap;
/// the server applies its own, usually lower).
pub const MAX_DENOISING_STEPS: usize = 1000;

/// An 8-bit RGB image, row-major, `data.len() == 3 * width * height`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rgb8Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// One input frame at the model's resolution (`config.image_width x image_height`;
/// the server resizes before calling).
#[derive(Debug, Clone)]
pub enum FrameInput {
    /// 8-bit RGB.
    Rgb8(Rgb8Image),
    /// `[3, H, W]` f32 in [0, 1], on any device.
    Tensor(Tensor),
}

/// The instruction of a request.
#[derive(Debug, Clone)]
pub enum Instruction {
    /// Raw text, tokenised with the model's tokenizer (truncated to `max_instruction_tokens`).
    Text(String),
    /// Already tokenised (EOS included).
    Tokens(TokenizedInstruction),
}

/// One raw plan request.
#[derive(Debug, Clone)]
pub struct PlanInput {
    pub instruction: Instruction,
    /// `history_length` frames, oldest first (o_{t-2}, o_{t-1}, o_t).
    pub frames: Vec<FrameInput>,
    /// Euler steps; `None` = `config.denoising_steps`.
    pub denoising_steps: Option<usize>,
    /// Seed of the initial noise (ChaCha8; the same seed gives the same plan).
    pub seed: u64,
    /// Decode and return the K predicted future frames.
    pub return_future_frames: bool,
    /// Distance flown and yaw turned since the episode started; required by
    /// a model with `odometry_conditioning`, ignored otherwise.
    pub odometry: Option<Odometry>,
}

/// The encoded instruction: T5 output of the unpadded token sequence,
/// `[L, D_txt]`. Cheap to clone (tensors are reference counted); cache it by
/// instruction text.
#[derive(Debug, Clone)]
pub struct TextEmbedding {
    pub hidden: Tensor,
    /// L, tokens fed to the encoder (EOS included).
    pub tokens: usize,
    /// Whether the instruction was cut to `max_instruction_tokens`.
    pub truncated: bool,
    /// Token count before truncation.
    pub original_tokens: usize,
}

/// One frame's normalised latent, `[C, h, w]`; cache it by frame content.
#[derive(Debug, Clone)]
pub struct FrameLatent(pub Tensor);

/// A request whose instruction and frames are already encoded.
#[derive(Debug, Clone)]
pub struct PreparedPlan {
    pub text: TextEmbedding,
    /// `history_length` latents, oldest first.
    pub history: Vec<FrameLatent>,
    pub denoising_steps: Option<usize>,
    pub seed: u64,
    pub return_future_frames: bool,
    /// See [`PlanInput::odometry`].
    pub odometry: Option<Odometry>,
}

/// Wall-clock milliseconds per stage. `denoise_ms` and `decode_ms` are those
/// of the whole batch the request ran in (shared work); `text_ms` and
/// `encode_ms` are this request's own (0 when precomputed).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanTimings {
    pub text_ms: f64,
    pub encode_ms: f64,
    pub denoise_ms: f64,
    pub decode_ms: f64,
}

/// The answer to one request.
#[derive(Debug, Clone)]
pub struct PlanOutput {
    /// K actions: the un-normalised vector and its floor decoding.
    pub actions: Vec<PlannedAction>,
    /// How many of them matched no table row (invalid Stops).
    pub invalid_actions: usize,
    /// K decoded future frames at the model resolution, when asked and the
    /// model has a world branch.
    pub future_frames: Option<Vec<Rgb8Image>>,
    pub timings: PlanTimings,
    pub instruction_truncated: bool,
    pub instruction_tokens: usize,
    /// Euler steps used.
    pub denoising_steps: usize,
}

/// The whole model.
pub struct WorldFly {
    cfg: WorldFlyConfig,
    tokenizer: InstructionTokenizer,
    text_encoder: T5TextEncoder,
    codec: Box<dyn FrameCodec>,
    transformer: DualBranchTransformer,
    device: Device,
    /// Owned variables when built by [`WorldFly::random_init`] (so it can be saved).
    varmap: Option<VarMap>,
}

impl std::fmt::Debug for WorldFly {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorldFly")
            .field("preset", &self.cfg.preset)
            .field("variant", &self.cfg.variant)
            .field("codec", &self.codec.name())
            .field("device", &self.device)
            .finish()
    }
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

impl WorldFly {
    /// Loads a model directory: `config.json`, `tokenizer.json`,
    /// `model.safetensors` (+ optional `vae.safetensors`), memory-mapped.
    /// Every stored tensor must be part of the model `config.json` describes
    /// (an imported LTX VAE's excepted): leftovers mean config and weights
    /// belong to different models (a wrong variant, coupling_every or
    /// num_layers that still builds), an error naming the weights file.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let cfg = WorldFlyConfig::from_file(&dir.join(CONFIG_FILE))?;
        let tok_path = dir.join(TOKENIZER_FILE);
        let tokenizer = InstructionTokenizer::from_file(&tok_path).map_err(|e| ModelError::file(&tok_path, e))?;
        let files = checkpoint::weight_files(dir)?;
        let (vb, tracker) = checkpoint::mmap_tracked_var_builder(&files, device)?;
        let model = Self::build(cfg, tokenizer, vb, device).map_err(|e| match e {
            ModelError::Candle(err) => ModelError::file(dir.join(checkpoint::MODEL_WEIGHTS), err),
            other => other,
        })?;
        // An imported diffusers LTX VAE is exempt: its file is a third
        // party's, and a checkpoint may carry tensors the single-frame port
        // has no use for.
        let ltx = matches!(model.cfg.codec, CodecConfig::LtxVideo(_));
        let ltx_prefix = format!("{LTX_VAE_PREFIX}.");
        let unread: Vec<String> = tracker.unread().into_iter().filter(|n| !(ltx && n.starts_with(&ltx_prefix))).collect();
        if !unread.is_empty() {
            let shown: Vec<&str> = unread.iter().take(3).map(String::as_str).collect();
            return Err(ModelError::file(
                dir.join(checkpoint::MODEL_WEIGHTS),
                format!(
                    "{} stored tensors are not part of the model config.json describes (e.g. {}): the config and the weights belong to different models",
                    unread.len(),
                    shown.join(", ")
                ),
            ));
        }
        Ok(model)
    }

    /// Builds every part from `vb` (`text.*`, `vae.*`, `transformer.*`). With a
    /// VarMap-backed builder this creates fresh variables (what the trainer does).
    pub fn build(
        cfg: WorldFlyConfig,
        tokenizer: InstructionTokenizer,
        vb: VarBuilder,
        device: &Device,
    ) -> Result<Self, ModelError> {
        cfg.validate()?;
        if tokenizer.vocab_size() > cfg.text.vocab_size {
            return Err(ModelError::config(
                "text",
                format!("tokenizer has {} ids but text.vocab_size is {}", tokenizer.vocab_size(), cfg.text.vocab_size),
            ));
        }
        let text_encoder = T5TextEncoder::new(&cfg.text, vb.pp(TEXT_PREFIX))?;
        let codec: Box<dyn FrameCodec> = match &cfg.codec {
            CodecConfig::ConvVae(c) => Box::new(ConvVae::new(c.clone(), vb.pp(CONV_VAE_PREFIX))?),
            CodecConfig::LtxVideo(c) => Box::new(LtxVideoVae::new(
                c.clone(),
                (cfg.image_height, cfg.image_width),
                vb.pp(LTX_VAE_PREFIX),
            )?),
        };
        let transformer = DualBranchTransformer::new(&cfg.dual_branch(), vb.pp(TRANSFORMER_PREFIX))?;
        Ok(Self { cfg, tokenizer, text_encoder, codec, transformer, device: device.clone(), varmap: None })
    }

    /// A randomly initialised model (tests, benches), deterministic in `seed`
    /// (see [`checkpoint::seeded_var_builder`]).
    pub fn random_init(
        cfg: WorldFlyConfig,
        tokenizer: InstructionTokenizer,
        device: &Device,
        seed: u64,
    ) -> Result<Self, ModelError> {
        let varmap = VarMap::new();
        let vb = checkpoint::seeded_var_builder(&varmap, seed, device);
        let mut model = Self::build(cfg, tokenizer, vb, device)?;
        model.varmap = Some(varmap);
        Ok(model)
    }

    /// Writes a loadable model directory of `cfg` with seeded random weights
    /// ([`WorldFly::random_init`]) and a tokenizer fitted on a few
    /// instruction-like sentences ([`UNTRAINED_CORPUS`]): a real model that
    /// has learned nothing. What `worldfly-model init`, the benchmarks, the
    /// deploy checks and the end-to-end tests serve.
    pub fn write_untrained(dir: &Path, mut cfg: WorldFlyConfig, seed: u64) -> Result<(), ModelError> {
        let corpus: Vec<String> = UNTRAINED_CORPUS.iter().map(|s| s.to_string()).collect();
        let tokenizer = InstructionTokenizer::train(&corpus, 120, 0).map_err(|e| ModelError::file(dir.join(TOKENIZER_FILE), e))?;
        cfg.text.vocab_size = cfg.text.vocab_size.max(tokenizer.vocab_size());
        Self::random_init(cfg, tokenizer, &Device::Cpu, seed)?.save(dir)
    }

    /// Writes a model directory (`config.json`, `tokenizer.json`,
    /// `model.safetensors` with every tensor) whole or not at all, into a new
    /// or empty `dir` ([`save_model_dir`]). Only for models that own their
    /// variables ([`WorldFly::random_init`]); the trainer assembles its model
    /// directories itself (`trainer/src/atomic.rs`).
    pub fn save(&self, dir: &Path) -> Result<(), ModelError> {
        let varmap = self
            .varmap
            .as_ref()
            .ok_or_else(|| ModelError::file(dir, "this model was loaded from files; copy its directory instead"))?;
        save_model_dir(dir, &self.cfg, &self.tokenizer, &[varmap])
    }

    pub fn config(&self) -> &WorldFlyConfig {
        &self.cfg
    }

    /// Overrides the config's `action_noise_scale` (the sampler's action
    /// temperature; see [`WorldFlyConfig::action_noise_scale`]) for every
    /// later plan. Refuses what [`WorldFlyConfig::validate`] refuses
    /// (negative or non-finite values).
    pub fn set_action_noise_scale(&mut self, scale: f64) -> Result<(), ModelError> {
        let cfg = WorldFlyConfig { action_noise_scale: scale, ..self.cfg.clone() };
        cfg.validate()?;
        self.cfg = cfg;
        Ok(())
    }
    pub fn tokenizer(&self) -> &InstructionTokenizer {
        &self.tokenizer
    }
    pub fn text_encoder(&self) -> &T5TextEncoder {
        &self.text_encoder
    }
    pub fn codec(&self) -> &dyn FrameCodec {
        self.codec.as_ref()
    }
    pub fn transformer(&self) -> &DualBranchTransformer {
        &self.transformer
    }
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Tokenises (truncating to `max_instruction_tokens`, EOS kept) and encodes one instruction.
    pub fn encode_instruction(&self, text: &str) -> Result<TextEmbedding, ModelError> {
        let tokens = self
            .tokenizer
            .encode(text, self.cfg.max_instruction_tokens)
            .map_err(|e| ModelError::input("instruction", e.to_string()))?;
        self.encode_tokens(&tokens)
    }

    /// Encodes an already tokenised instruction (cut to `max_instruction_tokens` if longer).
    pub fn encode_tokens(&self, tokens: &TokenizedInstruction) -> Result<TextEmbedding, ModelError> {
        if tokens.ids.is_empty() {
            return Err(ModelError::input("instruction", "no tokens"));
        }
        let max = self.cfg.max_instruction_tokens;
        let mut ids = tokens.ids.clone();
        let mut truncated = tokens.truncated;
        if ids.len() > max {
            let eos = *ids.last().unwrap_or(&self.tokenizer.eos_id());
            ids.truncate(max - 1);
            ids.push(eos);
            truncated = true;
        }
        let vocab = self.cfg.text.vocab_size as u32;
        if let Some(bad) = ids.iter().find(|&&i| i >= vocab) {
            return Err(ModelError::input("instruction", format!("token id {bad} is outside the vocabulary ({vocab})")));
        }
        let l = ids.len();
        let ids_t = Tensor::from_vec(ids, (1, l), &self.device)?;
        let mask = Tensor::ones((1, l), DType::F32, &self.device)?;
        let hidden = self.text_encoder.forward(&ids_t, &mask)?.squeeze(0)?;
        Ok(TextEmbedding {
            hidden,
            tokens: l,
            truncated,
            original_tokens: tokens.original_len.max(tokens.ids.len()),
        })
    }

    fn frame_tensor(&self, frame: &FrameInput) -> Result<Tensor, ModelError> {
        let (h, w) = (self.cfg.image_height, self.cfg.image_width);
        match frame {
            FrameInput::Rgb8(img) => {
                if img.width != w || img.height != h {
                    return Err(ModelError::input(
                        "frames",
                        format!("frame is {}x{}, the model takes {w}x{h} (resize first)", img.width, img.height),
                    ));
                }
                if img.data.len() != 3 * w * h {
                    return Err(ModelError::input(
                        "frames",
                        format!("RGB8 data has {} bytes, expected {}", img.data.len(), 3 * w * h),
                    ));
                }
                Ok(crate::preprocess::rgb8_to_tensor(&img.data, 1, h, w, &self.device)?.squeeze(0)?)
            }
            FrameInput::Tensor(t) => {
                if t.dims() != [3, h, w] {
                    return Err(ModelError::input("frames", format!("tensor frame {:?}, expected [3, {h}, {w}]", t.dims())));
                }
                Ok(t.to_dtype(DType::F32)?.to_device(&self.device)?)
            }
        }
    }

    /// Encodes frames (one codec batch) to normalised latents, one per frame.
    pub fn encode_frames(&self, frames: &[FrameInput]) -> Result<Vec<FrameLatent>, ModelError> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let ts = frames.iter().map(|f| self.frame_tensor(f)).collect::<Result<Vec<_>, _>>()?;
        let batch = Tensor::stack(&ts, 0)?;
        let z = self.codec.encode(&batch)?;
        (0..frames.len()).map(|i| Ok(FrameLatent(z.get(i)?))).collect()
    }

    /// Plans raw requests: encodes instructions and frames, then [`WorldFly::plan_with`].
    pub fn plan(&self, requests: &[PlanInput]) -> Result<Vec<PlanOutput>, ModelError> {
        let mut prepared = Vec::with_capacity(requests.len());
        let mut own = Vec::with_capacity(requests.len());
        for r in requests {
            if r.frames.len() != self.cfg.history_length {
                return Err(ModelError::input(
                    "frames",
                    format!("{} frames, the model takes {}", r.frames.len(), self.cfg.history_length),
                ));
            }
            let t0 = Instant::now();
            let text = match &r.instruction {
                Instruction::Text(s) => self.encode_instruction(s)?,
                Instruction::Tokens(t) => self.encode_tokens(t)?,
            };
            let text_ms = ms(t0);
            let t1 = Instant::now();
            let history = self.encode_frames(&r.frames)?;
            own.push((text_ms, ms(t1)));
            prepared.push(PreparedPlan {
                text,
                history,
                denoising_steps: r.denoising_steps,
                seed: r.seed,
                return_future_frames: r.return_future_frames,
                odometry: r.odometry,
            });
        }
        let mut out = self.plan_with(&prepared)?;
        for (o, (text_ms, encode_ms)) in out.iter_mut().zip(own) {
            o.timings.text_ms = text_ms;
            o.timings.encode_ms = encode_ms;
        }
        Ok(out)
    }

    /// Plans prepared requests. Requests with different step counts are run
    /// as separate batches (the server groups them so this rarely happens);
    /// the outputs keep the input order.
    pub fn plan_with(&self, requests: &[PreparedPlan]) -> Result<Vec<PlanOutput>, ModelError> {
        let mut steps_of = Vec::with_capacity(requests.len());
        for r in requests {
            let s = r.denoising_steps.unwrap_or(self.cfg.denoising_steps);
            if s == 0 || s > MAX_DENOISING_STEPS {
                return Err(ModelError::input(
                    "denoising_steps",
                    format!("{s} is outside 1..={MAX_DENOISING_STEPS}"),
                ));
            }
            if r.history.len() != self.cfg.history_length {
                return Err(ModelError::input(
                    "frames",
                    format!("{} history latents, the model takes {}", r.history.len(), self.cfg.history_length),
                ));
            }
            if self.cfg.odometry_conditioning {
                match r.odometry {
                    None => return Err(ModelError::input("odometry", "required: the model was trained with odometry_conditioning")),
                    Some(o) if self.cfg.odometry_leg && o.leg_distance_m.is_none() => {
                        return Err(ModelError::input(
                            "odometry.leg_distance_m",
                            "required: the model was trained with odometry_leg (the distance flown since the last turn)",
                        ))
                    }
                    Some(o) => {
                        // The server checks the wire message; a library caller
                        // gets the same check: a NaN here would turn every
                        // velocity NaN and every action into an invalid Stop.
                        o.validate("odometry").map_err(|e| ModelError::input("odometry", e.to_string()))?;
                    }
                }
            }
            let rows = r.text.hidden.dims2().map(|(l, _)| l).unwrap_or(0);
            if rows == 0 || rows != r.text.tokens {
                return Err(ModelError::input(
                    "instruction",
                    format!("the embedding has {rows} rows for {} tokens (a TextEmbedding from another model?)", r.text.tokens),
                ));
            }
            steps_of.push(s);
        }
        let mut outputs: Vec<Option<PlanOutput>> = vec![None; requests.len()];
        let mut groups: Vec<usize> = steps_of.clone();
        groups.sort_unstable();
        groups.dedup();
        for steps in groups {
            let idx: Vec<usize> = (0..requests.len()).filter(|&i| steps_of[i] == steps).collect();
            let batch: Vec<&PreparedPlan> = idx.iter().map(|&i| &requests[i]).collect();
            for (i, o) in idx.into_iter().zip(self.plan_group(&batch, steps)?) {
                outputs[i] = Some(o);
            }
        }
        outputs
            .into_iter()
            .map(|o| o.ok_or_else(|| ModelError::input("requests", "internal: a request was not planned")))
            .collect()
    }

    fn plan_group(&self, batch: &[&PreparedPlan], steps: usize) -> Result<Vec<PlanOutput>, ModelError> {
        let cfg = &self.cfg;
        let dev = &self.device;
        let b = batch.len();
        let t0 = Instant::now();
        // Instruction: pad to the longest in the batch, mask the rest.
        let lmax = batch.iter().map(|r| r.text.tokens).max().unwrap_or(1);
        let mut hidden = Vec::with_capacity(b);
        let mut mask = Vec::with_capacity(b * lmax);
        for r in batch {
            let (l, d) = r.text.hidden.dims2()?;
            if d != cfg.text_dim {
                return Err(ModelError::input("instruction", format!("embedding width {d}, expected {}", cfg.text_dim)));
            }
            let h = if l < lmax { r.text.hidden.pad_with_zeros(0, 0, lmax - l)? } else { r.text.hidden.clone() };
            hidden.push(h);
            mask.extend(std::iter::repeat_n(1f32, l));
            mask.extend(std::iter::repeat_n(0f32, lmax - l));
        }
        let hidden = Tensor::stack(&hidden, 0)?;
        let mask = Tensor::from_vec(mask, (b, lmax), dev)?;
        let text = self.transformer.prepare_text(&hidden, &mask)?;
        // Clean history, [B, L_h, C, h, w].
        let mut hist = Vec::with_capacity(b);
        for r in batch {
            let frames: Vec<Tensor> = r.history.iter().map(|z| z.0.clone()).collect();
            let stacked = Tensor::stack(&frames, 0)?;
            let want = [cfg.history_length, cfg.latent_channels, cfg.latent_height, cfg.latent_width];
            if stacked.dims() != want {
                return Err(ModelError::input("frames", format!("history latents {:?}, expected {want:?}", stacked.dims())));
            }
            hist.push(stacked);
        }
        let odometry = if cfg.odometry_conditioning {
            let n = odometry_feature_count(cfg.odometry_leg);
            let mut features = Vec::with_capacity(b * n);
            for r in batch {
                // Presence was checked per request in `plan`.
                let f = r.odometry.and_then(|o| o.features(cfg.odometry_leg));
                features.extend(f.ok_or_else(|| ModelError::input("odometry", "internal: missing after validation"))?);
            }
            Some(Tensor::from_vec(features, (b, n), dev)?)
        } else {
            None
        };
        let history = self.transformer.prepare_observation(&Tensor::stack(&hist, 0)?, odometry.as_ref())?;
        // Seeded noise, per request: world noise first, then action noise.
        let (k, c, h, w) = (cfg.chunk_length, cfg.latent_channels, cfg.latent_height, cfg.latent_width);
        let mut wn = Vec::with_capacity(b);
        let mut an = Vec::with_capacity(b);
        for r in batch {
            let mut rng = ChaCha8Rng::seed_from_u64(r.seed);
            if cfg.variant.has_world_branch() {
                wn.push(seeded_normal(&mut rng, &[k, c, h, w], dev)?);
            }
            an.push((seeded_normal(&mut rng, &[k, cfg.action_dim], dev)? * cfg.action_noise_scale)?);
        }
        let world_noise = if wn.is_empty() { None } else { Some(Tensor::stack(&wn, 0)?) };
        let sample = euler_sample(&self.transformer, &history, &text, world_noise, Tensor::stack(&an, 0)?, steps, cfg.action_prediction)?;
        let plans = decode_actions(&sample.actions, &cfg.action_normalizer)?;
        let denoise_ms = ms(t0);

        // Future frames, only for the requests that asked.
        let t1 = Instant::now();
        let mut frames: Vec<Option<Vec<Rgb8Image>>> = vec![None; b];
        if let Some(future) = &sample.future {
            let want: Vec<usize> = (0..b).filter(|&i| batch[i].return_future_frames).collect();
            if !want.is_empty() {
                let idx = Tensor::from_vec(want.iter().map(|&i| i as u32).collect::<Vec<_>>(), want.len(), dev)?;
                let z = future.index_select(&idx, 0)?.reshape((want.len() * k, c, h, w))?;
                let images = self.codec.decode(&z)?;
                let rgb = (images.clamp(0.0, 1.0)? * 255.0)?
                    .round()?
                    .to_dtype(DType::U8)?
                    .permute((0, 2, 3, 1))?
                    .to_device(&Device::Cpu)?;
                let (_, ih, iw, _) = rgb.dims4()?;
                for (j, &i) in want.iter().enumerate() {
                    let mut list = Vec::with_capacity(k);
                    for f in 0..k {
                        let data = rgb.get(j * k + f)?.flatten_all()?.to_vec1::<u8>()?;
                        list.push(Rgb8Image { width: iw, height: ih, data });
                    }
                    frames[i] = Some(list);
                }
            }
        }
        let decode_ms = ms(t1);

        Ok(batch
            .iter()
            .zip(plans)
            .zip(frames)
            .map(|((r, actions), future_frames)| PlanOutput {
                invalid_actions: actions.iter().filter(|a| !a.decoded.valid).count(),
                actions,
                future_frames,
                timings: PlanTimings { text_ms: 0.0, encode_ms: 0.0, denoise_ms, decode_ms },
                instruction_truncated: r.text.truncated,
                instruction_tokens: r.text.tokens,
                denoising_steps: steps,
            })
            .collect())
    }
}

/// Writes a model directory from variables: `config.json`, `tokenizer.json`,
/// and one `model.safetensors` with the tensors of all `varmaps` (e.g. the
/// VAE's VarMap with `vae.*` names and the policy's with `text.*` /
/// `transformer.*`), whole or not at all ([`write_model_dir`]).
pub fn save_model_dir(
    dir: &Path,
    cfg: &WorldFlyConfig,
    tokenizer: &InstructionTokenizer,
    varmaps: &[&VarMap],
) -> Result<(), ModelError> {
    cfg.validate()?;
    write_model_dir(dir, |tmp| {
        cfg.save(&tmp.join(CONFIG_FILE))?;
        let tok = tmp.join(TOKENIZER_FILE);
        tokenizer.save(&tok).map_err(|e| ModelError::file(dir.join(TOKENIZER_FILE), e))?;
        checkpoint::save_varmaps(&tmp.join(checkpoint::MODEL_WEIGHTS), varmaps)?;
        for file in [tok, tmp.join(checkpoint::MODEL_WEIGHTS)] {
            std::fs::File::open(&file).and_then(|f| f.sync_all()).map_err(|e| ModelError::file(&file, e))?;
        }
        Ok(())
    })
}

/// Creates the directory `dir` with what `fill` writes into the empty
/// temporary directory it is handed, whole or not at all: `fill` writes into
/// a temporary sibling (`.NAME.tmp-PID`), which is then renamed to `dir`, so
/// a kill or a failed write never leaves a directory that looks like a
/// model but misses a file (the sibling is removed on failure). `dir` must
/// not exist or be empty; a directory that holds anything is refused, never
/// overwritten in place. `fill` should sync the files it writes.
pub fn write_model_dir(dir: &Path, fill: impl FnOnce(&Path) -> Result<(), ModelError>) -> Result<(), ModelError> {
    if dir.file_name().is_none() {
        return Err(ModelError::file(dir, "a model directory needs a name (not `.`, `..` or `/`)"));
    }
    let existing_entries = match std::fs::read_dir(dir) {
        Ok(entries) => Some(entries.count()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(ModelError::file(dir, e)),
    };
    if existing_entries.is_some_and(|n| n > 0) {
        return Err(ModelError::file(dir, "is not empty; a model directory is written whole into a new or empty directory (remove it or choose another path)"));
    }
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| ModelError::file(&parent, e))?;
    let tmp = checkpoint::temp_path(dir);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| ModelError::file(&tmp, e))?;
    }
    std::fs::create_dir(&tmp).map_err(|e| ModelError::file(&tmp, e))?;
    let written = fill(&tmp).and_then(|()| {
        if existing_entries.is_some() {
            // An empty directory (e.g. a test's tempdir): replace it.
            std::fs::remove_dir(dir).map_err(|e| ModelError::file(dir, e))?;
        }
        std::fs::rename(&tmp, dir).map_err(|e| ModelError::file(dir, e))
    });
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written
}

/// SHA-256 of a model directory (see [`checkpoint::model_sha256`]).
pub fn model_sha256(dir: &Path) -> Result<String, ModelError> {
    checkpoint::model_sha256(dir)
}
