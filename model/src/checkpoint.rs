//! Checkpoints: a trainer's `VarMap`s -> safetensors (atomic), safetensors ->
//! memory-mapped `VarBuilder` (same names), and the model directory's SHA-256.
//!
//! A model directory holds `config.json`, `tokenizer.json` and the weights:
//! either one `model.safetensors` with every tensor (`text.*` T5 encoder,
//! `transformer.*` denoiser, `vae.*` codec), or `model.safetensors` plus a
//! separate `vae.safetensors` with the `vae.*` tensors (the trainer fits the
//! VAE first and can keep its file untouched while the policy trains). Loading
//! maps every `*.safetensors` weight file it finds, so both layouts load the
//! same way.

use std::collections::{HashMap, HashSet};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};

use crate::error::ModelError;

/// Weight file with every tensor (or all but the codec's).
pub const MODEL_WEIGHTS: &str = "model.safetensors";
/// Optional separate codec weight file.
pub const VAE_WEIGHTS: &str = "vae.safetensors";
/// Model config file.
pub const CONFIG_FILE: &str = "config.json";
/// Tokenizer file.
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// Name prefix of the text encoder's tensors.
pub const TEXT_PREFIX: &str = "text";
/// Name prefix of the denoiser's tensors.
pub const TRANSFORMER_PREFIX: &str = "transformer";

/// Writes `bytes` to `path` through a temp file in the same directory and a
/// rename, so a reader never sees a half-written file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    let tmp = temp_path(path);
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        ModelError::file(path, e)
    })
}

/// The temporary sibling `.NAME.tmp-PID` that an atomic write of `path` goes
/// through before its rename.
pub(crate) fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Saves the variables of one or more `VarMap`s into one safetensors file,
/// atomically, under their VarMap names. Fails on a name present in two maps.
pub fn save_varmaps(path: &Path, varmaps: &[&VarMap]) -> Result<(), ModelError> {
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    for vm in varmaps {
        let data = vm.data().lock().map_err(|_| ModelError::file(path, "a VarMap lock was poisoned"))?;
        for (name, var) in data.iter() {
            if tensors.insert(name.clone(), var.as_tensor().clone()).is_some() {
                return Err(ModelError::file(path, format!("tensor {name} is in two VarMaps")));
            }
        }
    }
    save_tensors(path, &tensors)
}

/// Saves named tensors to a safetensors file atomically.
pub fn save_tensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<(), ModelError> {
    let tmp = temp_path(path);
    candle_core::safetensors::save(tensors, &tmp).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        ModelError::file(path, e)
    })?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        ModelError::file(path, e)
    })
}

/// The weight files of a model directory: `model.safetensors` (required) and
/// `vae.safetensors` when present.
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>, ModelError> {
    let model = dir.join(MODEL_WEIGHTS);
    if !model.is_file() {
        return Err(ModelError::file(model, "missing (every model directory needs its weights)"));
    }
    let mut files = vec![model];
    let vae = dir.join(VAE_WEIGHTS);
    if vae.is_file() {
        files.push(vae);
    }
    Ok(files)
}

/// The tensor names a [`mmap_tracked_var_builder`] was asked for, against
/// every name its files hold.
pub struct ReadTracker {
    stored: Vec<String>,
    read: Arc<Mutex<HashSet<String>>>,
}

impl ReadTracker {
    /// The stored tensors nothing has read so far, sorted. After a model is
    /// built, a non-empty list means the weights were written for another
    /// architecture than the config describes (e.g. `"variant":
    /// "no-coupling"` over WorldFly weights would load and silently drop the
    /// coupling blocks).
    pub fn unread(&self) -> Vec<String> {
        // A poisoned lock (a panic while reading) counts every tensor unread.
        let read = self.read.lock().ok();
        let mut unread: Vec<String> =
            self.stored.iter().filter(|n| !read.as_ref().is_some_and(|r| r.contains(*n))).cloned().collect();
        unread.sort();
        unread
    }
}

/// Memory-mapped safetensors that record which tensors were read.
struct TrackedSafetensors {
    inner: candle_core::safetensors::MmapedSafetensors,
    read: Arc<Mutex<HashSet<String>>>,
}

impl TrackedSafetensors {
    fn mark(&self, name: &str) {
        if let Ok(mut read) = self.read.lock() {
            read.insert(name.to_string());
        }
    }
}

impl SimpleBackend for TrackedSafetensors {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.mark(name);
        SimpleBackend::get(&self.inner, s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.mark(name);
        SimpleBackend::get_unchecked(&self.inner, name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        SimpleBackend::contains_tensor(&self.inner, name)
    }
}

/// Refuses a tensor name stored in two of the files: candle's multi-file
/// loader would keep one of the two silently, so which weights a model ran
/// with would depend on the loader, not on the directory.
fn refuse_tensors_stored_twice(files: &[PathBuf]) -> Result<(), ModelError> {
    let mut seen: HashMap<String, &PathBuf> = HashMap::new();
    for file in files {
        // SAFETY: as in mmap_tracked_var_builder; only the header is read here.
        let one = unsafe { candle_core::safetensors::MmapedSafetensors::new(file) }.map_err(|e| ModelError::file(file, e))?;
        let mut names: Vec<String> = one.tensors().into_iter().map(|(name, _)| name).collect();
        names.sort();
        for name in names {
            if let Some(earlier) = seen.insert(name.clone(), file) {
                return Err(ModelError::file(
                    file,
                    format!("tensor `{name}` is also stored in {} (a model directory stores each tensor once)", earlier.display()),
                ));
            }
        }
    }
    Ok(())
}

/// Memory-maps weight files into a `VarBuilder` (f32) that reports which
/// stored tensors were read (see [`ReadTracker::unread`]).
pub fn mmap_tracked_var_builder(files: &[PathBuf], device: &Device) -> Result<(VarBuilder<'static>, ReadTracker), ModelError> {
    refuse_tensors_stored_twice(files)?;
    let first = files.first().cloned().unwrap_or_default();
    // SAFETY: the files are mapped read-only; model directories are immutable
    // once written (the trainer writes new ones atomically, never in place).
    let inner = unsafe { candle_core::safetensors::MmapedSafetensors::multi(files) }.map_err(|e| ModelError::file(&first, e))?;
    let stored = inner.tensors().into_iter().map(|(name, _)| name).collect();
    let read = Arc::new(Mutex::new(HashSet::new()));
    let backend = TrackedSafetensors { inner, read: Arc::clone(&read) };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
    Ok((vb, ReadTracker { stored, read }))
}


/// SHA-256 over a model directory: for every regular file (recursively, in
/// byte order of the relative path, hidden temp files skipped; a symlink to a
/// file counts as that file, a symlink to a directory is refused) its
/// relative path, a NUL, its length (u64 LE) and its bytes. Identifies the model in the
/// server's Info response and in reports.
pub fn model_sha256(dir: &Path) -> Result<String, ModelError> {
    let mut files = Vec::new();
    collect_files(dir, dir, &mut files)?;
    files.sort();
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    for rel in files {
        let path = dir.join(&rel);
        let mut f = std::fs::File::open(&path).map_err(|e| ModelError::file(&path, e))?;
        let len = f.metadata().map_err(|e| ModelError::file(&path, e))?.len();
        hasher.update(rel.as_bytes());
        hasher.update([0u8]);
        hasher.update(len.to_le_bytes());
        loop {
            let n = f.read(&mut buf).map_err(|e| ModelError::file(&path, e))?;
            if n == 0 {
                break;
            }
            hasher.update(&buf[..n]);
        }
    }
    Ok(hex::encode(hasher.finalize()))
}

fn collect_files(root: &Path, dir: &Path, out: &mut Vec<String>) -> Result<(), ModelError> {
    let entries = std::fs::read_dir(dir).map_err(|e| ModelError::file(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| ModelError::file(dir, e))?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let mut kind = entry.file_type().map_err(|e| ModelError::file(&path, e))?;
        if kind.is_symlink() {
            // A linked weights file is part of the model like a copy would
            // be (skipping it left the weights out of the hash); a linked
            // directory could loop, and no model directory needs one.
            kind = std::fs::metadata(&path).map_err(|e| ModelError::file(&path, e))?.file_type();
            if kind.is_dir() {
                return Err(ModelError::file(&path, "a symlink to a directory (link or copy the files instead)"));
            }
        }
        if kind.is_dir() {
            collect_files(root, &path, out)?;
        } else if kind.is_file() {
            let rel = path.strip_prefix(root).map_err(|e| ModelError::file(&path, e))?;
            out.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
    Ok(())
}

/// A `VarMap` whose new variables are drawn from seeded ChaCha8 streams
/// (candle's own initialisers use the CPU's unseeded generator), so a model
/// built through [`seeded_var_builder`] has the same weights on every run and
/// every machine. Each variable's values come from the base generator moved to
/// the stream numbered by the first 8 bytes of the SHA-256 of its name, so the
/// order in which modules are built does not matter and adding a layer does
/// not change the others. Honours every `candle_nn::Init` exactly as candle
/// defines it (constant, uniform, normal, Kaiming); normals by Box-Muller.
struct SeededVarMap {
    varmap: VarMap,
    base: ChaCha8Rng,
}

fn seeded_init(init: &Init, shape: &Shape, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n = shape.elem_count();
    let normal = |rng: &mut ChaCha8Rng| -> f64 {
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    };
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| lo + (up - lo) * rng.random::<f64>();
    match *init {
        Init::Const(c) => vec![c as f32; n],
        Init::Randn { mean, stdev } => (0..n).map(|_| (mean + stdev * normal(rng)) as f32).collect(),
        Init::Uniform { lo, up } => (0..n).map(|_| uniform(rng, lo, up) as f32).collect(),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    (0..n).map(|_| uniform(rng, -bound, bound) as f32).collect()
                }
                NormalOrUniform::Normal => (0..n).map(|_| (std * normal(rng)) as f32).collect(),
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut data = self.varmap.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let digest = Sha256::digest(name.as_bytes());
        let mut key = [0u8; 8];
        key.copy_from_slice(&digest[..8]);
        let mut rng = self.base.clone();
        rng.set_stream(u64::from_le_bytes(key));
        let values = seeded_init(&h, &s, &mut rng);
        let var = Var::from_tensor(&Tensor::from_vec(values, s, &Device::Cpu)?.to_dtype(dtype)?.to_device(dev)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("{name}: a fresh VarMap has no tensor to read without a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().map(|d| d.contains_key(name)).unwrap_or(false)
    }
}

/// A `VarBuilder` that creates its f32 variables in `varmap` with seeded,
/// reproducible initial values (the tests' and benchmarks' deterministic init).
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, device: &Device) -> VarBuilder<'static> {
    seeded_var_builder_from(varmap, ChaCha8Rng::seed_from_u64(seed), device)
}

/// [`seeded_var_builder`] with the base generator given (the trainer derives
/// it from its run seed and a purpose stream).
pub fn seeded_var_builder_from(varmap: &VarMap, base: ChaCha8Rng, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(SeededVarMap { varmap: varmap.clone(), base }), DType::F32, device.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha_changes_with_content_and_ignores_temp_files() {
        let dir = tempfile::tempdir().unwrap();
        write_atomic(&dir.path().join("a.json"), b"{}").unwrap();
        let h1 = model_sha256(dir.path()).unwrap();
        std::fs::write(dir.path().join(".a.json.tmp-1"), b"junk").unwrap();
        assert_eq!(model_sha256(dir.path()).unwrap(), h1);
        write_atomic(&dir.path().join("a.json"), b"{ }").unwrap();
        assert_ne!(model_sha256(dir.path()).unwrap(), h1);
        assert_eq!(h1.len(), 64);
    }

    /// A directory of symlinks to a model's files hashes as the model (the
    /// links were skipped, so every such directory hashed alike), follows
    /// its targets' content, and a link to a directory is refused.
    #[cfg(unix)]
    #[test]
    fn sha_follows_file_symlinks_and_refuses_directory_links() {
        let (real, linked) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        write_atomic(&real.path().join("model.safetensors"), b"weights").unwrap();
        std::os::unix::fs::symlink(real.path().join("model.safetensors"), linked.path().join("model.safetensors")).unwrap();
        let h = model_sha256(real.path()).unwrap();
        assert_eq!(model_sha256(linked.path()).unwrap(), h);
        write_atomic(&real.path().join("model.safetensors"), b"other weights").unwrap();
        assert_ne!(model_sha256(linked.path()).unwrap(), h, "the link's target is hashed");
        std::os::unix::fs::symlink(real.path(), linked.path().join("sub")).unwrap();
        let e = model_sha256(linked.path()).unwrap_err().to_string();
        assert!(e.contains("sub") && e.contains("symlink to a directory"), "{e}");
    }

    #[test]
    fn varmaps_save_and_load_with_the_same_names() {
        let dir = tempfile::tempdir().unwrap();
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let w = vb.pp("x").get_with_hints((2, 3), "w", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
        let path = dir.path().join(MODEL_WEIGHTS);
        save_varmaps(&path, &[&vm]).unwrap();
        let (loaded, _) = mmap_tracked_var_builder(&weight_files(dir.path()).unwrap(), &Device::Cpu).unwrap();
        let back = loaded.pp("x").get((2, 3), "w").unwrap();
        assert_eq!(w.to_vec2::<f32>().unwrap(), back.to_vec2::<f32>().unwrap());
        // A name in two maps is refused.
        assert!(save_varmaps(&path, &[&vm, &vm]).is_err());
    }
}
