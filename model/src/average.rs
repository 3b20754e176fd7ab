//! Weight averaging of model directories (a "model soup": Wortsman et al.,
//! 2022, *Model soups: averaging weights of multiple fine-tuned models
//! improves accuracy without increasing inference time*).
//!
//! Fine-tuning runs that start from the same weights and differ only in
//! their seed (data order, flow noise) usually stay in one basin of the
//! loss, where the mean of their weights is a model of its own that can be
//! better than each of them, at the inference cost of one. The mean is
//! taken tensor by tensor over `model.safetensors` (in f32, stored in each
//! tensor's own dtype). Averaging is only meaningful between models that
//! read the same inputs the same way, so every source must have the same
//! `config.json` (as JSON), a byte-identical `tokenizer.json`, and a
//! byte-identical `vae.safetensors` if any has one, equal `vae.*` tensors
//! where the codec is stored inside `model.safetensors` (the codec is
//! copied, never averaged: the policy was trained on that codec's
//! latents), and the same tensor names, shapes and dtypes.
//!
//! The output is a model directory written whole or not at all
//! ([`crate::plan::write_model_dir`]), with `average.json` saying which
//! directories were averaged with which weights (and their SHA-256).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::Serialize;

use crate::checkpoint::{self, CONFIG_FILE, MODEL_WEIGHTS, TOKENIZER_FILE, VAE_WEIGHTS};
use crate::error::ModelError;

/// Name prefix of codec tensors stored inside `model.safetensors` (copied
/// from the first model, required equal in all).
const CODEC_PREFIX: &str = "vae.";

/// The record written next to an averaged model.
pub const AVERAGE_RECORD: &str = "average.json";

/// One averaged directory in [`AverageRecord`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AveragedSource {
    pub model: PathBuf,
    /// Normalised weight (the weights sum to 1).
    pub weight: f64,
    /// [`checkpoint::model_sha256`] of the directory.
    pub model_sha256: String,
}

/// What `average.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AverageRecord {
    pub method: &'static str,
    pub sources: Vec<AveragedSource>,
    /// Tensors averaged (the policy's).
    pub tensors: usize,
    /// Codec tensors inside `model.safetensors`, equal in every source and
    /// copied (0 when the codec is a separate `vae.safetensors`).
    pub codec_tensors_copied: usize,
}

/// The normalised weights of `n` sources: uniform when `weights` is `None`,
/// otherwise one finite positive weight per source, scaled to sum to 1.
pub fn normalised_weights(n: usize, weights: Option<&[f64]>) -> Result<Vec<f64>, ModelError> {
    let Some(w) = weights else { return Ok(vec![1.0 / n as f64; n]) };
    if w.len() != n {
        return Err(ModelError::config("weights", format!("{} weights for {n} models; give one per model", w.len())));
    }
    if let Some(bad) = w.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
        return Err(ModelError::config("weights", format!("{bad} is not a finite positive number")));
    }
    let sum: f64 = w.iter().sum();
    Ok(w.iter().map(|v| v / sum).collect())
}

/// Whether two tensors of one shape hold the same values.
fn same_values(a: &Tensor, b: &Tensor) -> Result<bool, ModelError> {
    Ok(a.ne(b)?.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()? == 0.0)
}

fn read(path: &Path) -> Result<Vec<u8>, ModelError> {
    std::fs::read(path).map_err(|e| ModelError::file(path, e))
}

/// Averages the models in `sources` (at least two) with `weights` (see
/// [`normalised_weights`]) into the new or empty directory `out`. Refuses,
/// naming the file and the difference, sources that do not read their
/// inputs the same way (see the [module docs](self)).
pub fn average_model_dirs(sources: &[PathBuf], weights: Option<&[f64]>, out: &Path) -> Result<AverageRecord, ModelError> {
    if sources.len() < 2 {
        return Err(ModelError::config("models", format!("{} model given; averaging needs at least two", sources.len())));
    }
    let weights = normalised_weights(sources.len(), weights)?;
    let first = &sources[0];
    let config_bytes = read(&first.join(CONFIG_FILE))?;
    let config: serde_json::Value = serde_json::from_slice(&config_bytes).map_err(|e| ModelError::file(first.join(CONFIG_FILE), e))?;
    let tokenizer = read(&first.join(TOKENIZER_FILE))?;
    let vae = first.join(VAE_WEIGHTS);
    let vae = if vae.is_file() { Some(read(&vae)?) } else { None };
    for dir in &sources[1..] {
        let c: serde_json::Value = serde_json::from_slice(&read(&dir.join(CONFIG_FILE))?).map_err(|e| ModelError::file(dir.join(CONFIG_FILE), e))?;
        if c != config {
            return Err(ModelError::file(dir.join(CONFIG_FILE), format!("differs from {}: only models of one config can be averaged", first.join(CONFIG_FILE).display())));
        }
        if read(&dir.join(TOKENIZER_FILE))? != tokenizer {
            return Err(ModelError::file(dir.join(TOKENIZER_FILE), format!("differs from {}: the models must share their tokenizer", first.join(TOKENIZER_FILE).display())));
        }
        let v = dir.join(VAE_WEIGHTS);
        let v = if v.is_file() { Some(read(&v)?) } else { None };
        if v != vae {
            return Err(ModelError::file(v.map_or(dir.clone(), |_| dir.join(VAE_WEIGHTS)), format!("the frame codec differs from {}'s: the models must share their vae.safetensors", first.display())));
        }
    }

    let mut sum: HashMap<String, Tensor> = HashMap::new();
    let mut dtypes: HashMap<String, DType> = HashMap::new();
    for (k, (dir, &w)) in sources.iter().zip(&weights).enumerate() {
        let path = dir.join(MODEL_WEIGHTS);
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu).map_err(|e| ModelError::file(&path, e))?;
        if k > 0 && tensors.len() != sum.len() {
            return Err(ModelError::file(&path, format!("has {} tensors, {} has {}", tensors.len(), first.join(MODEL_WEIGHTS).display(), sum.len())));
        }
        for (name, t) in tensors {
            let codec = name.starts_with(CODEC_PREFIX);
            if k == 0 {
                dtypes.insert(name.clone(), t.dtype());
                let start = if codec { t } else { (t.to_dtype(DType::F32)? * w)? };
                sum.insert(name, start);
                continue;
            }
            let Some(acc) = sum.get_mut(&name) else {
                return Err(ModelError::file(&path, format!("tensor {name} is not in {}", first.join(MODEL_WEIGHTS).display())));
            };
            if acc.shape() != t.shape() || dtypes[&name] != t.dtype() {
                return Err(ModelError::file(
                    &path,
                    format!("tensor {name} is {:?} {:?}, in {} {:?} {:?}", t.dtype(), t.dims(), first.display(), dtypes[&name], acc.dims()),
                ));
            }
            if codec {
                if !same_values(acc, &t)? {
                    return Err(ModelError::file(&path, format!("codec tensor {name} differs from {}'s: the models must share their frame codec", first.display())));
                }
                continue;
            }
            *acc = (&*acc + (t.to_dtype(DType::F32)? * w)?)?;
        }
    }
    let averaged: HashMap<String, Tensor> =
        sum.into_iter().map(|(name, t)| t.to_dtype(dtypes[&name]).map(|t| (name, t))).collect::<Result<_, _>>()?;

    let record = AverageRecord {
        method: "weighted mean of model.safetensors, tensor by tensor (f32); config, tokenizer and codec copied from the first model",
        sources: sources
            .iter()
            .zip(&weights)
            .map(|(dir, &weight)| Ok(AveragedSource { model: dir.clone(), weight, model_sha256: checkpoint::model_sha256(dir)? }))
            .collect::<Result<_, ModelError>>()?,
        tensors: averaged.keys().filter(|n| !n.starts_with(CODEC_PREFIX)).count(),
        codec_tensors_copied: averaged.keys().filter(|n| n.starts_with(CODEC_PREFIX)).count(),
    };
    let record_json = serde_json::to_vec_pretty(&record).map_err(|e| ModelError::file(out.join(AVERAGE_RECORD), e))?;
    crate::plan::write_model_dir(out, |tmp| {
        let mut files = vec![(CONFIG_FILE, config_bytes.clone()), (TOKENIZER_FILE, tokenizer.clone()), (AVERAGE_RECORD, record_json.clone())];
        if let Some(v) = &vae {
            files.push((VAE_WEIGHTS, v.clone()));
        }
        for (name, bytes) in files {
            checkpoint::write_atomic(&tmp.join(name), &bytes)?;
        }
        checkpoint::save_tensors(&tmp.join(MODEL_WEIGHTS), &averaged)?;
        let weights_file = tmp.join(MODEL_WEIGHTS);
        std::fs::File::open(&weights_file).and_then(|f| f.sync_all()).map_err(|e| ModelError::file(&weights_file, e))
    })?;
    Ok(record)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Variant, WorldFly, WorldFlyConfig};

    fn tiny(dir: &Path, seed: u64) {
        WorldFly::write_untrained(dir, WorldFlyConfig::preset("tiny").unwrap(), seed).unwrap();
    }

    fn weights(dir: &Path) -> HashMap<String, Tensor> {
        candle_core::safetensors::load(dir.join(MODEL_WEIGHTS), &Device::Cpu).unwrap()
    }

    /// A copy of the model `from` at `to` whose policy tensors (not the
    /// codec's) are `f` of the original's: a "fine-tuned" sibling.
    fn sibling(from: &Path, to: &Path, f: impl Fn(&Tensor) -> Tensor) {
        std::fs::create_dir(to).unwrap();
        for file in [CONFIG_FILE, TOKENIZER_FILE] {
            std::fs::copy(from.join(file), to.join(file)).unwrap();
        }
        let changed: HashMap<String, Tensor> =
            weights(from).into_iter().map(|(n, t)| if n.starts_with(CODEC_PREFIX) { (n, t) } else { let u = f(&t); (n, u) }).collect();
        checkpoint::save_tensors(&to.join(MODEL_WEIGHTS), &changed).unwrap();
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn the_average_is_the_weighted_mean_of_every_policy_tensor_and_loads() {
        let t = tempfile::tempdir().unwrap();
        let (a, b, out) = (t.path().join("a"), t.path().join("b"), t.path().join("avg"));
        tiny(&a, 1);
        sibling(&a, &b, |t| (t.to_dtype(DType::F32).unwrap() * 3.0).unwrap().affine(1.0, 1.0).unwrap());
        let record = average_model_dirs(&[a.clone(), b.clone()], Some(&[3.0, 1.0]), &out).unwrap();
        assert_eq!(record.sources.iter().map(|s| s.weight).collect::<Vec<_>>(), vec![0.75, 0.25]);
        let (wa, wb, wo) = (weights(&a), weights(&b), weights(&out));
        assert_eq!(wo.len(), wa.len());
        let codec = wa.keys().filter(|n| n.starts_with(CODEC_PREFIX)).count();
        assert_eq!((record.tensors, record.codec_tensors_copied), (wa.len() - codec, codec));
        let mut policy = 0;
        for (name, o) in &wo {
            let expected = if name.starts_with(CODEC_PREFIX) {
                wa[name].clone()
            } else {
                policy += 1;
                ((&wa[name] * 0.75).unwrap() + (&wb[name] * 0.25).unwrap()).unwrap()
            };
            let err = max_abs_diff(o, &expected);
            assert!(err < 1e-5, "{name}: off by {err}");
        }
        assert!(policy > 0 && policy < wo.len(), "both policy and codec tensors are checked");
        // It is a model directory the server can load, with its record.
        WorldFly::load(&out, &Device::Cpu).unwrap();
        let json: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join(AVERAGE_RECORD)).unwrap()).unwrap();
        assert_eq!(json["sources"][1]["model"], serde_json::json!(b));
        assert_eq!(std::fs::read(out.join(TOKENIZER_FILE)).unwrap(), std::fs::read(a.join(TOKENIZER_FILE)).unwrap());
    }

    /// `sibling`'s weights with `edit` applied to the tensor map.
    fn edited(from: &Path, to: &Path, edit: impl Fn(&mut HashMap<String, Tensor>)) {
        sibling(from, to, |t| t.clone());
        let mut w = weights(to);
        edit(&mut w);
        checkpoint::save_tensors(&to.join(MODEL_WEIGHTS), &w).unwrap();
    }

    #[test]
    fn tensors_that_do_not_match_by_name_shape_or_dtype_are_refused_and_dtypes_are_kept() {
        let t = tempfile::tempdir().unwrap();
        let a = t.path().join("a");
        tiny(&a, 1);
        let name = weights(&a).keys().filter(|n| n.starts_with("transformer.")).min().unwrap().clone();
        let out = t.path().join("out");
        let cases: [(&str, Box<dyn Fn(&mut HashMap<String, Tensor>)>, &str); 3] = [
            ("renamed", Box::new(|w| {
                let v = w.remove(&name).unwrap();
                w.insert(format!("{name}.renamed"), v);
            }), "is not in"),
            ("reshaped", Box::new(|w| {
                let v = w[&name].unsqueeze(0).unwrap();
                w.insert(name.clone(), v);
            }), "tensor transformer."),
            ("f16", Box::new(|w| {
                let v = w[&name].to_dtype(DType::F16).unwrap();
                w.insert(name.clone(), v);
            }), "F16"),
        ];
        for (label, edit, expect) in cases {
            let b = t.path().join(label);
            edited(&a, &b, edit);
            let err = average_model_dirs(&[a.clone(), b.clone()], None, &out).unwrap_err().to_string();
            assert!(err.contains(expect) && err.contains(MODEL_WEIGHTS), "{label}: {err}");
            assert!(!out.exists(), "{label}: nothing written");
        }
        // Two models whose policy is stored in f16 average to f16.
        let (h1, h2) = (t.path().join("h1"), t.path().join("h2"));
        sibling(&a, &h1, |t| t.to_dtype(DType::F16).unwrap());
        sibling(&a, &h2, |t| (t.to_dtype(DType::F32).unwrap() + 1.0).unwrap().to_dtype(DType::F16).unwrap());
        average_model_dirs(&[h1.clone(), h2.clone()], None, &out).unwrap();
        let (w1, wo) = (weights(&h1), weights(&out));
        assert_eq!(wo[&name].dtype(), DType::F16);
        let expected = (w1[&name].to_dtype(DType::F32).unwrap() + 0.5).unwrap();
        assert!(max_abs_diff(&wo[&name].to_dtype(DType::F32).unwrap(), &expected) < 1e-2);
    }

    #[test]
    fn models_that_read_their_inputs_differently_are_refused_by_file() {
        let t = tempfile::tempdir().unwrap();
        let (a, b, c, d) = (t.path().join("a"), t.path().join("b"), t.path().join("c"), t.path().join("d"));
        tiny(&a, 1);
        WorldFly::write_untrained(&c, WorldFlyConfig::preset("tiny").unwrap().with_variant(Variant::ActionOnly), 1).unwrap();
        let out = t.path().join("out");
        let err = average_model_dirs(&[a.clone(), c], None, &out).unwrap_err().to_string();
        assert!(err.contains("config.json") && err.contains("one config"), "{err}");
        // Another seed: the same config and tokenizer, another codec.
        tiny(&d, 2);
        let err = average_model_dirs(&[a.clone(), d], None, &out).unwrap_err().to_string();
        assert!(err.contains("codec tensor vae.") && err.contains("share their frame codec"), "{err}");
        // Another tokenizer.
        sibling(&a, &b, |t| t.clone());
        std::fs::write(b.join(TOKENIZER_FILE), std::fs::read(a.join(TOKENIZER_FILE)).unwrap().into_iter().chain(*b" ").collect::<Vec<u8>>()).unwrap();
        let err = average_model_dirs(&[a.clone(), b.clone()], None, &out).unwrap_err().to_string();
        assert!(err.contains("tokenizer.json") && err.contains("share their tokenizer"), "{err}");
        // Bad weights and too few models, named.
        let err = average_model_dirs(&[a.clone(), a.clone()], Some(&[1.0]), &out).unwrap_err().to_string();
        assert!(err.contains("weights") && err.contains("one per model"), "{err}");
        let err = average_model_dirs(&[a.clone(), a.clone()], Some(&[1.0, -1.0]), &out).unwrap_err().to_string();
        assert!(err.contains("weights") && err.contains("positive"), "{err}");
        let err = average_model_dirs(std::slice::from_ref(&a), None, &out).unwrap_err().to_string();
        assert!(err.contains("at least two"), "{err}");
        // Nothing was written for any refusal.
        assert!(!out.exists());
        // A non-empty output is refused, never overwritten.
        let err = average_model_dirs(&[a.clone(), a.clone()], None, &b).unwrap_err().to_string();
        assert!(err.contains("not empty"), "{err}");
    }
}
