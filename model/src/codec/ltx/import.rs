//! Bringing a diffusers LTX-Video VAE (a `vae/` folder of a Lightricks
//! LTX-Video repository, or any `AutoencoderKLLTXVideo.save_pretrained`
//! output) into a WorldFly model directory.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use super::{LtxVaeConfig, LtxVideoVae, DIFFUSERS_WEIGHTS, LTX_VAE_PREFIX};
use crate::checkpoint::{save_tensors, CONFIG_FILE, MODEL_WEIGHTS, VAE_WEIGHTS};
use crate::config::{CodecConfig, WorldFlyConfig};
use crate::error::ModelError;

/// Writes the diffusers VAE in `diffusers_dir` into `model_dir` as the
/// model's codec:
///
/// * `vae.safetensors` with every diffusers tensor under `vae.` (dtype kept;
///   the loader converts to f32);
/// * `model.safetensors` rewritten without `vae.*` tensors if it had any (a
///   random-init model carries its own), so no name is in two files;
/// * `config.json` with `codec` set to the diffusers config (keeping the
///   current `decode_timestep` when the codec was already an LTX VAE).
///
/// The VAE is built from the written file before `config.json` is replaced,
/// so a mismatching checkpoint leaves the directory loadable as before
/// except for `vae.safetensors`.
pub fn import_diffusers_vae(diffusers_dir: &Path, model_dir: &Path) -> Result<(), ModelError> {
    let src_cfg_path = diffusers_dir.join("config.json");
    let bytes = std::fs::read(&src_cfg_path).map_err(|e| ModelError::file(&src_cfg_path, e))?;
    let mut vae_cfg: LtxVaeConfig = serde_json::from_slice(&bytes).map_err(|e| ModelError::file(&src_cfg_path, e))?;
    let cfg_path = model_dir.join(CONFIG_FILE);
    let mut cfg = WorldFlyConfig::from_file(&cfg_path)?;
    if let CodecConfig::LtxVideo(old) = &cfg.codec {
        vae_cfg.decode_timestep = old.decode_timestep;
    }
    cfg.codec = CodecConfig::LtxVideo(vae_cfg.clone());
    cfg.validate().map_err(|e| ModelError::file(&src_cfg_path, e))?;

    let src = diffusers_dir.join(DIFFUSERS_WEIGHTS);
    let tensors = candle_core::safetensors::load(&src, &Device::Cpu).map_err(|e| ModelError::file(&src, e))?;
    let prefixed: HashMap<String, Tensor> =
        tensors.into_iter().map(|(k, v)| (format!("{LTX_VAE_PREFIX}.{k}"), v)).collect();
    let vae_path = model_dir.join(VAE_WEIGHTS);
    save_tensors(&vae_path, &prefixed)?;
    drop(prefixed);
    // Check the written file builds the codec before touching the rest.
    LtxVideoVae::from_prefixed_file(&vae_path, vae_cfg, (cfg.image_height, cfg.image_width))?;

    let model_path = model_dir.join(MODEL_WEIGHTS);
    // SAFETY: mapped read-only; the file is replaced by rename, not written in place.
    let st = unsafe { candle_core::safetensors::MmapedSafetensors::new(&model_path) }
        .map_err(|e| ModelError::file(&model_path, e))?;
    let prefix = format!("{LTX_VAE_PREFIX}.");
    let names: Vec<String> = st.tensors().into_iter().map(|(n, _)| n).collect();
    if names.iter().any(|n| n.starts_with(&prefix)) {
        let mut kept = HashMap::new();
        for n in names.into_iter().filter(|n| !n.starts_with(&prefix)) {
            let t = st.load(&n, &Device::Cpu).map_err(|e| ModelError::file(&model_path, e))?;
            kept.insert(n, t);
        }
        drop(st);
        save_tensors(&model_path, &kept)?;
    }
    cfg.save(&cfg_path)
}
