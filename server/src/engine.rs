//! The WorldFly model behind the batcher's [`Backend`] trait, with the two
//! caches that make an episode cheap: an episode sends the same instruction
//! at every step, and each frame three times (as o_t, then o_{t-1}, then
//! o_{t-2}), so after the first step only one frame per Plan is new.
//!
//! - instruction cache: instruction text -> T5 embedding (LRU);
//! - frame cache: SHA-256 of the resized RGB frame -> normalised latent (LRU).
//!
//! Hits and misses are counted in `worldfly_cache_hits_total{cache}` /
//! `worldfly_cache_misses_total{cache}`. With several model workers
//! (`--model-workers`), every worker shares the same weights and the same two
//! caches (each behind a mutex held only for lookups and inserts), so an
//! episode whose steps land on different workers still hits.

use std::{
    num::NonZeroUsize,
    path::Path,
    sync::{Arc, Mutex, MutexGuard},
    time::Instant,
};

use anyhow::{bail, Context};
use candle_core::Device;
use image::RgbImage;
use lru::LruCache;
use sha2::{Digest, Sha256};
use worldfly_model::{
    plan::{FrameInput, FrameLatent, PreparedPlan, Rgb8Image, TextEmbedding, WorldFly},
    ModelError,
};
use worldfly_proto::{
    v1::{ActionDefinition, ActionPrimitive, InfoResponse},
    Odometry, Primitive,
};

use crate::{
    args::ServerArgs,
    batcher::{Backend, PlanResult},
    error::PlanError,
    metrics as m,
    validate::{Limits, PlanJob},
};

/// What Info reports and validation needs, read from the loaded model.
#[derive(Debug, Clone)]
pub struct ModelSummary {
    pub model_id: String,
    pub model_sha256: String,
    pub preset: String,
    pub variant: String,
    pub history_length: usize,
    pub chunk_length: usize,
    pub image_width: usize,
    pub image_height: usize,
    pub default_denoising_steps: usize,
    pub max_instruction_tokens: usize,
    pub frame_codec: String,
    pub device: String,
    pub supports_future_frames: bool,
    /// The sampler's action noise scale in use (after `--action-noise-scale`).
    pub action_noise_scale: f64,
    /// The model reads PlanRequest.odometry.
    pub odometry_conditioning: bool,
    /// The model reads Odometry.leg_distance_m too.
    pub odometry_leg: bool,
}

impl ModelSummary {
    pub fn info(&self, args: &ServerArgs) -> InfoResponse {
        InfoResponse {
            model_id: self.model_id.clone(),
            model_sha256: self.model_sha256.clone(),
            preset: self.preset.clone(),
            variant: self.variant.clone(),
            history_length: self.history_length as u32,
            chunk_length: self.chunk_length as u32,
            image_width: self.image_width as u32,
            image_height: self.image_height as u32,
            default_denoising_steps: self.default_steps(args),
            max_instruction_tokens: self.max_instruction_tokens as u32,
            max_batch_size: args.max_batch_size as u32,
            server_version: env!("CARGO_PKG_VERSION").to_string(),
            device: self.device.clone(),
            max_denoising_steps: args.max_denoising_steps,
            frame_codec: self.frame_codec.clone(),
            max_frame_side: args.max_frame_side,
            max_instruction_bytes: args.max_instruction_bytes as u32,
            action_space: Primitive::ALL
                .iter()
                .map(|p| ActionDefinition {
                    primitive: ActionPrimitive::from(*p) as i32,
                    vector: p.vector().to_vec(),
                    description: p.description().to_string(),
                })
                .collect(),
            max_queue: u32::try_from(args.max_queue).unwrap_or(u32::MAX),
            supports_future_frames: self.supports_future_frames,
            action_noise_scale: Some(self.action_noise_scale),
            odometry_conditioning: self.odometry_conditioning,
            odometry_leg: self.odometry_leg,
            max_message_bytes: u32::try_from(args.max_message_bytes()).unwrap_or(u32::MAX),
        }
    }

    pub fn limits(&self, args: &ServerArgs) -> Limits {
        Limits {
            history_length: self.history_length,
            max_frame_side: args.max_frame_side,
            max_instruction_bytes: args.max_instruction_bytes,
            default_denoising_steps: self.default_steps(args),
            max_denoising_steps: args.max_denoising_steps,
            model_width: self.image_width as u32,
            model_height: self.image_height as u32,
            odometry_required: self.odometry_conditioning,
            odometry_leg_required: self.odometry_leg,
            supports_future_frames: self.supports_future_frames,
        }
    }

    fn default_steps(&self, args: &ServerArgs) -> u32 {
        // An explicit --denoising-steps is within range (`ServerArgs::check`);
        // the model config's default is capped rather than refused, so a
        // server started with a small --max-denoising-steps still serves it.
        args.denoising_steps.unwrap_or(self.default_denoising_steps as u32).min(args.max_denoising_steps)
    }
}

/// A loaded, warmed-up model ready for the batcher: one backend per model
/// worker, all sharing the weights and caches.
pub struct Loaded {
    pub backends: Vec<ModelBackend>,
    pub summary: ModelSummary,
}

/// `--model-workers`, with 0 resolved: on a CPU, one worker per group of
/// `--matmul-threads` cores (so the cores are all busy when several batches
/// are ready), on a GPU one (batches already fill it).
pub fn model_workers(args: &ServerArgs) -> usize {
    if args.model_workers > 0 {
        return args.model_workers;
    }
    if args.device != "cpu" {
        return 1;
    }
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let per_worker = if args.matmul_threads == 0 { cores } else { args.matmul_threads };
    (cores / per_worker.max(1)).max(1)
}

/// Check `--device`'s syntax: `None` for the CPU, `Some(N)` for `cuda:N`
/// (`cuda` alone is `cuda:0`). A CUDA device in a build without the `cuda`
/// feature is refused here too, so that [`ServerArgs::check`] catches it
/// before the server binds.
pub fn device_ordinal(spec: &str) -> anyhow::Result<Option<usize>> {
    match spec {
        "cpu" => Ok(None),
        s if s.starts_with("cuda") => {
            let ordinal: usize = match s.strip_prefix("cuda:") {
                Some(n) => n.parse().with_context(|| format!("--device {s}: expected cuda:N"))?,
                None if s == "cuda" => 0,
                None => bail!("--device {s}: expected cpu or cuda:N"),
            };
            if !cfg!(feature = "cuda") {
                bail!("--device {s}: this binary was built without CUDA; rebuild with `--features cuda`");
            }
            Ok(Some(ordinal))
        }
        s => bail!("--device {s}: expected cpu or cuda:N"),
    }
}

/// Parse `--device` and open it.
pub fn parse_device(spec: &str) -> anyhow::Result<Device> {
    match device_ordinal(spec)? {
        None => Ok(Device::Cpu),
        Some(ordinal) => Device::new_cuda(ordinal).with_context(|| format!("--device {spec}")),
    }
}

/// Load the model directory named by `--model`, then warm it up with one
/// Plan (so the first real request does not pay for lazy initialisation).
/// `args` are checked by the caller ([`crate::start`] runs
/// [`ServerArgs::check`] before it binds).
pub fn load(args: &ServerArgs) -> anyhow::Result<Loaded> {
    let device = parse_device(&args.device)?;
    let dir = &args.model;
    if !dir.is_dir() {
        bail!(
            "--model {}: no such model directory (train one with `trainer`, or pass --model DIR)",
            dir.display()
        );
    }
    let started = Instant::now();
    let mut model = WorldFly::load(dir, &device).with_context(|| format!("--model {}", dir.display()))?;
    if let Some(scale) = args.action_noise_scale {
        model.set_action_noise_scale(scale).map_err(|e| anyhow::anyhow!("--action-noise-scale {scale}: {e}"))?;
    }
    let sha = worldfly_model::plan::model_sha256(dir).with_context(|| format!("hashing {}", dir.display()))?;
    let cfg = model.config();
    let largest = args.largest_admitted_plan_bytes(cfg.history_length);
    if largest > args.max_message_bytes() {
        tracing::warn!(
            "--max-message-mib {} is below the largest Plan the other limits admit ({} raw RGB8 frames at \
             --max-frame-side {} and --max-instruction-bytes {}: {:.1} MiB); such a Plan fails with OUT_OF_RANGE \
             before validation (PNG frames are smaller; or raise --max-message-mib)",
            args.max_message_mib,
            cfg.history_length,
            args.max_frame_side,
            args.max_instruction_bytes,
            largest as f64 / (1 << 20) as f64
        );
    }
    let summary = ModelSummary {
        model_id: model_id(dir),
        model_sha256: sha,
        preset: cfg.preset.clone(),
        variant: cfg.variant.to_string(),
        history_length: cfg.history_length,
        chunk_length: cfg.chunk_length,
        image_width: cfg.image_width,
        image_height: cfg.image_height,
        default_denoising_steps: cfg.denoising_steps,
        max_instruction_tokens: cfg.max_instruction_tokens,
        frame_codec: model.codec().name().to_string(),
        device: args.device.clone(),
        supports_future_frames: cfg.variant.has_world_branch(),
        action_noise_scale: cfg.action_noise_scale,
        odometry_conditioning: cfg.odometry_conditioning,
        odometry_leg: cfg.odometry_leg,
    };
    let mut backend = ModelBackend::new(model, args.text_cache_size, args.frame_cache_size);
    tracing::info!(model = %summary.model_id, sha256 = %summary.model_sha256, action_noise_scale = summary.action_noise_scale, load_ms = started.elapsed().as_millis() as u64, "model loaded");
    if !args.no_warmup {
        let warm = Instant::now();
        backend.warm_up().context("warm-up plan")?;
        tracing::info!(warmup_ms = warm.elapsed().as_millis() as u64, "warm-up plan done");
    }
    let workers = model_workers(args);
    let backends: Vec<ModelBackend> = (0..workers).map(|_| backend.another_worker()).collect();
    tracing::info!(workers, matmul_threads = args.matmul_threads, "model workers");
    Ok(Loaded { backends, summary })
}

fn model_id(dir: &Path) -> String {
    dir.canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| dir.display().to_string())
}

/// One model worker: shared weights, shared caches.
pub struct ModelBackend {
    model: Arc<WorldFly>,
    text_cache: Arc<Mutex<LruCache<String, TextEmbedding>>>,
    frame_cache: Arc<Mutex<LruCache<[u8; 32], FrameLatent>>>,
}

/// A poisoned cache lock only means a worker panicked mid-lookup; an LRU map
/// is still consistent after any single get/put.
fn locked<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl ModelBackend {
    pub fn new(model: WorldFly, text_cache: usize, frame_cache: usize) -> Self {
        let size = |n: usize| NonZeroUsize::new(n.max(1)).unwrap_or(NonZeroUsize::MIN);
        ModelBackend {
            model: Arc::new(model),
            text_cache: Arc::new(Mutex::new(LruCache::new(size(text_cache)))),
            frame_cache: Arc::new(Mutex::new(LruCache::new(size(frame_cache)))),
        }
    }

    /// Another worker over the same weights and caches.
    pub fn another_worker(&self) -> Self {
        ModelBackend { model: self.model.clone(), text_cache: self.text_cache.clone(), frame_cache: self.frame_cache.clone() }
    }

    /// One full plan on grey frames, bypassing (and not filling) the caches.
    fn warm_up(&mut self) -> Result<(), ModelError> {
        let cfg = self.model.config();
        let frame = Rgb8Image {
            width: cfg.image_width,
            height: cfg.image_height,
            data: vec![128; 3 * cfg.image_width * cfg.image_height],
        };
        let frames = vec![FrameInput::Rgb8(frame); cfg.history_length];
        let history = self.model.encode_frames(&frames)?;
        let text = self.model.encode_instruction("warm up")?;
        self.model.plan_with(&[PreparedPlan {
            text,
            history,
            denoising_steps: Some(1),
            seed: 0,
            return_future_frames: cfg.variant.has_world_branch(),
            odometry: Some(Odometry::AT_START),
        }])?;
        Ok(())
    }

    fn embed_instruction(&mut self, instruction: &str) -> Result<(TextEmbedding, f64), PlanError> {
        if let Some(hit) = locked(&self.text_cache).get(instruction).cloned() {
            metrics::counter!(m::CACHE_HITS_TOTAL, "cache" => "instruction").increment(1);
            return Ok((hit, 0.0));
        }
        metrics::counter!(m::CACHE_MISSES_TOTAL, "cache" => "instruction").increment(1);
        let t = Instant::now();
        let embedding = self.model.encode_instruction(instruction).map_err(model_error)?;
        locked(&self.text_cache).put(instruction.to_string(), embedding.clone());
        Ok((embedding, t.elapsed().as_secs_f64() * 1e3))
    }

    /// Latents for every job's frames: cache hits first, then all misses of
    /// the batch in one codec call. Returns per-job latents and, per job, the
    /// encode time it waited for (0 when all its frames were cached).
    fn encode_history(&mut self, jobs: &[&PlanJob]) -> Result<(Vec<Vec<FrameLatent>>, Vec<f64>), PlanError> {
        let keys: Vec<Vec<[u8; 32]>> = jobs.iter().map(|j| j.frames.iter().map(frame_key).collect()).collect();
        let mut missing: Vec<[u8; 32]> = Vec::new();
        let mut missing_frames: Vec<FrameInput> = Vec::new();
        // Latents found now are kept, so another worker evicting them while
        // this batch encodes its misses cannot make them vanish.
        let mut found: Vec<([u8; 32], FrameLatent)> = Vec::new();
        let mut cache = locked(&self.frame_cache);
        for (job, job_keys) in jobs.iter().zip(&keys) {
            for (frame, key) in job.frames.iter().zip(job_keys) {
                if found.iter().any(|(k, _)| k == key) {
                    metrics::counter!(m::CACHE_HITS_TOTAL, "cache" => "frame").increment(1);
                } else if let Some(latent) = cache.get(key) {
                    found.push((*key, latent.clone()));
                    metrics::counter!(m::CACHE_HITS_TOTAL, "cache" => "frame").increment(1);
                } else if !missing.contains(key) {
                    metrics::counter!(m::CACHE_MISSES_TOTAL, "cache" => "frame").increment(1);
                    missing.push(*key);
                    missing_frames.push(FrameInput::Rgb8(Rgb8Image {
                        width: frame.width() as usize,
                        height: frame.height() as usize,
                        data: frame.as_raw().clone(),
                    }));
                }
            }
        }
        drop(cache);
        let mut encode_ms = 0.0;
        let mut fresh: Vec<([u8; 32], FrameLatent)> = Vec::new();
        if !missing_frames.is_empty() {
            let t = Instant::now();
            let latents = self.model.encode_frames(&missing_frames).map_err(model_error)?;
            encode_ms = t.elapsed().as_secs_f64() * 1e3;
            fresh = missing.iter().copied().zip(latents).collect();
            let mut cache = locked(&self.frame_cache);
            for (key, latent) in &fresh {
                cache.put(*key, latent.clone());
            }
        }
        let mut per_job = Vec::with_capacity(jobs.len());
        let mut per_job_ms = Vec::with_capacity(jobs.len());
        for job_keys in &keys {
            let mut latents = Vec::with_capacity(job_keys.len());
            let mut waited = false;
            for key in job_keys {
                // From this batch's own lookups and encodes, never from the
                // cache again (it may be smaller than one batch's frames).
                let latent = match fresh.iter().find(|(k, _)| k == key) {
                    Some((_, l)) => {
                        waited = true;
                        l.clone()
                    }
                    None => found
                        .iter()
                        .find(|(k, _)| k == key)
                        .map(|(_, l)| l.clone())
                        .ok_or_else(|| PlanError::Internal("frame latent missing from its batch".into()))?,
                };
                latents.push(latent);
            }
            per_job.push(latents);
            per_job_ms.push(if waited { encode_ms } else { 0.0 });
        }
        Ok((per_job, per_job_ms))
    }

    fn prepare(&mut self, jobs: &[&PlanJob]) -> Result<(Vec<PreparedPlan>, Vec<(f64, f64)>), PlanError> {
        let (histories, encode_ms) = self.encode_history(jobs)?;
        let mut prepared = Vec::with_capacity(jobs.len());
        let mut own_ms = Vec::with_capacity(jobs.len());
        for ((job, history), enc) in jobs.iter().zip(histories).zip(encode_ms) {
            let (text, text_ms) = self.embed_instruction(&job.instruction)?;
            prepared.push(PreparedPlan {
                text,
                history,
                denoising_steps: Some(job.denoising_steps as usize),
                seed: job.seed,
                return_future_frames: job.return_future_frames,
                odometry: job.odometry,
            });
            own_ms.push((text_ms, enc));
        }
        Ok((prepared, own_ms))
    }

    fn run(&mut self, jobs: &[&PlanJob]) -> Result<Vec<PlanResult>, PlanError> {
        let (prepared, own_ms) = self.prepare(jobs)?;
        let outputs = self.model.plan_with(&prepared).map_err(model_error)?;
        Ok(outputs
            .into_iter()
            .zip(own_ms)
            .map(|(o, (text_ms, encode_ms))| PlanResult {
                actions: o.actions.iter().map(|a| a.vector).collect(),
                future_frames: o
                    .future_frames
                    .unwrap_or_default()
                    .into_iter()
                    .filter_map(|f| RgbImage::from_raw(f.width as u32, f.height as u32, f.data))
                    .collect(),
                text_ms,
                encode_ms,
                denoise_ms: o.timings.denoise_ms,
                decode_ms: o.timings.decode_ms,
                instruction_truncated: o.instruction_truncated,
                instruction_tokens: o.instruction_tokens as u32,
            })
            .collect())
    }
}

impl Backend for ModelBackend {
    fn run_batch(&mut self, jobs: &[PlanJob]) -> Vec<Result<PlanResult, PlanError>> {
        let all: Vec<&PlanJob> = jobs.iter().collect();
        match self.run(&all) {
            Ok(results) => results.into_iter().map(Ok).collect(),
            // One bad job must not fail its batch-mates: retry each alone.
            Err(_) if jobs.len() > 1 => jobs
                .iter()
                .map(|job| self.run(&[job]).and_then(|mut r| r.pop().ok_or_else(|| PlanError::Internal("no result".into()))))
                .collect(),
            Err(e) => vec![Err(e)],
        }
    }
}

/// The cache key of a resized frame: its size and bytes.
fn frame_key(frame: &RgbImage) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(frame.width().to_le_bytes());
    h.update(frame.height().to_le_bytes());
    h.update(frame.as_raw());
    h.finalize().into()
}

/// Input errors the model finds are the client's (INVALID_ARGUMENT); the rest
/// are ours (INTERNAL, for this request only).
fn model_error(e: ModelError) -> PlanError {
    match e {
        ModelError::Input { field, reason } => PlanError::invalid(field, reason),
        other => PlanError::Internal(other.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_workers_auto_fills_the_cores_on_cpu_and_is_one_on_gpu() {
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let mut args = ServerArgs::for_model("m");
        args.model_workers = 0;
        args.matmul_threads = 1;
        assert_eq!(model_workers(&args), cores);
        args.matmul_threads = 0; // every core per matmul: one worker
        assert_eq!(model_workers(&args), 1);
        args.matmul_threads = cores + 5; // more threads than cores: still one
        assert_eq!(model_workers(&args), 1);
        args.device = "cuda:0".into();
        args.matmul_threads = 1;
        assert_eq!(model_workers(&args), 1);
        args.model_workers = 3; // explicit wins
        assert_eq!(model_workers(&args), 3);
    }
}
