//! Stage (c): every frame of a dataset encoded once by the fitted VAE into
//! normalised latents, stored as safetensors shards plus `index.json`.
//!
//! The index records the SHA-256 of the VAE weight file and the dataset
//! fingerprint; a cache made by another VAE or from another dataset is stale
//! and rebuilt, never used. The cache directory is written atomically, so a
//! killed encode leaves no half cache behind.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use worldfly_model::codec::FrameCodec;

use crate::atomic;
use worldfly_model::preprocess::rgb8_to_tensor;
use crate::data::{load_frame, Dataset};
use crate::error::{Result, TrainerError};

/// Frames per shard file.
pub const FRAMES_PER_SHARD: usize = 4096;
/// Name of the latent tensor in every shard.
const TENSOR: &str = "latents";

/// `index.json` of a latent cache.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CacheIndex {
    pub vae_sha256: String,
    pub dataset_fingerprint: String,
    pub image_size: [usize; 2],
    /// `[C, h, w]` of one latent.
    pub latent_shape: [usize; 3],
    pub total_frames: usize,
    pub shards: Vec<String>,
}

/// All latents of one dataset in memory: frame `i` is
/// `data[i * frame_len .. (i + 1) * frame_len]`.
#[derive(Debug, Clone)]
pub struct LatentStore {
    pub shape: [usize; 3],
    pub data: Vec<f32>,
}

impl LatentStore {
    fn frame_len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.data.len() / self.frame_len().max(1)
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Append `other`'s frames (the store of a dataset joined with
    /// `Dataset::append`).
    pub fn append(&mut self, other: LatentStore) -> Result<()> {
        if other.shape != self.shape {
            return Err(TrainerError::Run(format!("latent shapes differ: {:?} and {:?} (caches of different VAEs)", self.shape, other.shape)));
        }
        self.data.extend(other.data);
        Ok(())
    }

    /// `[B, F, C, h, w]` of the given frames (`frames[b]` has F entries).
    pub fn gather(&self, frames: &[Vec<usize>], device: &Device) -> Result<Tensor> {
        let b = frames.len();
        let f = frames.first().map(|v| v.len()).unwrap_or(0);
        let n = self.frame_len();
        let mut out = Vec::with_capacity(b * f * n);
        for row in frames {
            for &i in row {
                let chunk = self
                    .data
                    .get(i * n..(i + 1) * n)
                    .ok_or_else(|| TrainerError::Run(format!("latent frame {i} is outside the cache ({} frames)", self.len())))?;
                out.extend_from_slice(chunk);
            }
        }
        let [c, h, w] = self.shape;
        Ok(Tensor::from_vec(out, (b, f, c, h, w), &Device::Cpu)?.to_device(device)?)
    }
}

/// Loads the cache at `dir` if it is complete and matches `vae_sha256` and
/// the dataset; otherwise (re)builds it with `codec`. Returns the latents and
/// whether they were rebuilt.
pub fn load_or_build(
    dir: &Path,
    dataset: &Dataset,
    codec: &dyn FrameCodec,
    vae_sha256: &str,
    device: &Device,
    batch_size: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<(LatentStore, bool)> {
    let index_path = dir.join("index.json");
    let (h, w) = codec.input_size();
    if index_path.is_file() {
        let index: CacheIndex = atomic::read_json(&index_path)?;
        let fresh = index.vae_sha256 == vae_sha256
            && index.dataset_fingerprint == dataset.fingerprint
            && index.image_size == [h, w]
            && index.total_frames == dataset.total_frames;
        if fresh {
            return Ok((read(dir, &index, device)?, false));
        }
        tracing::info!(cache = %dir.display(), "latent cache is stale (other VAE or dataset): rebuilding");
        std::fs::remove_dir_all(dir).map_err(|e| TrainerError::io(dir, e))?;
    } else if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|e| TrainerError::io(dir, e))?;
    }
    let (c, lh, lw) = codec.latent_shape();
    let shape = [c, lh, lw];
    let mut data = Vec::with_capacity(dataset.total_frames * c * lh * lw);
    let all: Vec<PathBuf> = dataset.episodes.iter().flat_map(|e| e.frames.iter().cloned()).collect();
    let batch_size = batch_size.max(1);
    for (b, chunk) in all.chunks(batch_size).enumerate() {
        let mut bytes = Vec::with_capacity(chunk.len() * h * w * 3);
        for p in chunk {
            bytes.extend(load_frame(p, h, w)?);
        }
        let frames = rgb8_to_tensor(&bytes, chunk.len(), h, w, device)?;
        let z = codec.encode(&frames)?.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<f32>()?;
        data.extend(z);
        progress((b * batch_size + chunk.len()).min(all.len()), all.len());
    }
    let store = LatentStore { shape, data };
    let frame_len = c * lh * lw;
    atomic::write_dir(dir, |tmp| {
        let mut shards = Vec::new();
        for (i, part) in store.data.chunks(FRAMES_PER_SHARD * frame_len).enumerate() {
            let name = format!("latents-{i:05}.safetensors");
            let n = part.len() / frame_len;
            let t = Tensor::from_slice(part, (n, c, lh, lw), &Device::Cpu)?;
            t.save_safetensors(TENSOR, tmp.join(&name))?;
            shards.push(name);
        }
        let index = CacheIndex {
            vae_sha256: vae_sha256.to_string(),
            dataset_fingerprint: dataset.fingerprint.clone(),
            image_size: [h, w],
            latent_shape: shape,
            total_frames: dataset.total_frames,
            shards,
        };
        atomic::write_json(&tmp.join("index.json"), &index)
    })?;
    Ok((store, true))
}

fn read(dir: &Path, index: &CacheIndex, device: &Device) -> Result<LatentStore> {
    let _ = device;
    let frame_len: usize = index.latent_shape.iter().product();
    let mut data = Vec::with_capacity(index.total_frames * frame_len);
    for name in &index.shards {
        let path = dir.join(name);
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu)
            .map_err(|e| TrainerError::artefact(&path, format!("unreadable latent shard ({e}); delete {} to rebuild", dir.display())))?;
        let t = tensors
            .get(TENSOR)
            .ok_or_else(|| TrainerError::artefact(&path, format!("no `{TENSOR}` tensor; delete {} to rebuild", dir.display())))?;
        data.extend(t.flatten_all()?.to_vec1::<f32>()?);
    }
    if data.len() != index.total_frames * frame_len {
        return Err(TrainerError::artefact(dir, format!("holds {} values, expected {}; delete it to rebuild", data.len(), index.total_frames * frame_len)));
    }
    Ok(LatentStore { shape: index.latent_shape, data })
}
