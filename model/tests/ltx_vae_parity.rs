//! Parity of `codec::LtxVideoVae` with diffusers' `AutoencoderKLLTXVideo`.
//!
//! `tests/fixtures/ltx_vae_tiny/{v0_9_0,v0_9_1,v0_9_5}/` are made by
//! `scripts/make_ltx_vae_fixture.py` (diffusers 0.43.0, CPU torch): a tiny
//! random model per 0.9.x layout saved with `save_pretrained`, and its
//! posterior means and reconstructions of three 64x64 frames. This test needs
//! no Python.
//!
//! Tolerance: max abs error <= 1e-5 x max(1, max |reference|) in f32 on
//! posterior means, normalised latents and decoder outputs (measured with
//! diffusers 0.43.0: 5e-7 to 2.3e-6).

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use worldfly_model::codec::{FrameCodec, LtxVaeConfig, LtxVideoVae, LTX_VAE_NAME};

const REL_TOLERANCE: f32 = 1e-5;
const LAYOUTS: [&str; 3] = ["v0_9_0", "v0_9_1", "v0_9_5"];

fn fixture_dir(layout: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ltx_vae_tiny").join(layout)
}

fn expected(layout: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture_dir(layout).join("expected.safetensors"), &Device::Cpu)
        .expect("expected.safetensors loads")
}

fn max_abs(t: &Tensor) -> f32 {
    t.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// Max abs error relative to max(1, max |want|).
fn rel_err(got: &Tensor, want: &Tensor) -> f32 {
    assert_eq!(got.dims(), want.dims(), "shape mismatch");
    max_abs(&(got - want).unwrap()) / max_abs(want).max(1.0)
}

fn load(layout: &str) -> (LtxVideoVae, HashMap<String, Tensor>) {
    let exp = expected(layout);
    let mut vae = LtxVideoVae::from_diffusers_dir(&fixture_dir(layout), (64, 64), &Device::Cpu).unwrap();
    let t = exp["decode_timestep"].to_vec1::<f32>().unwrap()[0] as f64;
    if vae.config().timestep_conditioning {
        // The fixture's decode timestep (the script passes it to `decode`).
        let mut cfg = vae.config().clone();
        cfg.decode_timestep = t;
        vae = rebuild(layout, cfg);
    }
    (vae, exp)
}

fn rebuild(layout: &str, cfg: LtxVaeConfig) -> LtxVideoVae {
    let w = fixture_dir(layout).join("diffusion_pytorch_model.safetensors");
    let vb = unsafe { candle_nn::VarBuilder::from_mmaped_safetensors(&[w], candle_core::DType::F32, &Device::Cpu) }.unwrap();
    LtxVideoVae::new(cfg, (64, 64), vb).unwrap()
}

#[test]
fn posterior_means_match_diffusers() {
    for layout in LAYOUTS {
        let (vae, exp) = load(layout);
        let x = ((&exp["images"] * 2.0).unwrap() - 1.0).unwrap();
        let got = vae.encode_raw(&x).unwrap();
        let err = rel_err(&got, &exp["latent_mean"]);
        println!("{layout}: posterior mean rel error {err:e}");
        assert!(err <= REL_TOLERANCE, "{layout}: posterior mean error {err} > {REL_TOLERANCE}");
    }
}

#[test]
fn decoder_outputs_match_diffusers() {
    for layout in LAYOUTS {
        let (vae, exp) = load(layout);
        for (input, output) in [("decode_in", "decode_out"), ("latent_mean", "recon")] {
            let got = vae.decode_raw(&exp[input]).unwrap();
            let err = rel_err(&got, &exp[output]);
            println!("{layout}: decode({input}) rel error {err:e}");
            assert!(err <= REL_TOLERANCE, "{layout}: decode({input}) error {err} > {REL_TOLERANCE}");
        }
    }
}

#[test]
fn frame_codec_normalises_with_the_stored_statistics() {
    for layout in LAYOUTS {
        let (vae, exp) = load(layout);
        assert_eq!(vae.name(), LTX_VAE_NAME);
        assert_eq!(vae.input_size(), (64, 64));
        assert_eq!(vae.latent_shape(), (16, 2, 2));
        // encode = (mean - latents_mean) * scaling_factor / latents_std, from frames in [0, 1].
        let z = vae.encode(&exp["images"]).unwrap();
        let want = vae.normalise(&exp["latent_mean"]).unwrap();
        let err = rel_err(&z, &want);
        assert!(err <= REL_TOLERANCE, "{layout}: normalised latents error {err}");
        // The statistics are not the identity in the fixture, so this checks they are read.
        assert!(max_abs(&(&z - &exp["latent_mean"]).unwrap()) > 1e-2, "{layout}: latents_mean/std look unused");
        // decode inverts the normalisation and maps [-1, 1] to [0, 1] (clamped).
        let frames = vae.decode(&z).unwrap();
        let want = ((&exp["recon"] + 1.0).unwrap() * 0.5).unwrap().clamp(0f32, 1f32).unwrap();
        let err = rel_err(&frames, &want);
        assert!(err <= REL_TOLERANCE, "{layout}: decoded frames error {err}");
    }
}

#[test]
fn loading_errors_name_the_file_or_field() {
    let dir = tempfile::tempdir().unwrap();
    let err = LtxVideoVae::from_diffusers_dir(dir.path(), (64, 64), &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("config.json"), "{err}");
    std::fs::copy(fixture_dir("v0_9_1").join("config.json"), dir.path().join("config.json")).unwrap();
    let err = LtxVideoVae::from_diffusers_dir(dir.path(), (64, 64), &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("diffusion_pytorch_model.safetensors"), "{err}");
    // Weights of another layout: a shape mismatch naming the tensor.
    std::fs::copy(
        fixture_dir("v0_9_0").join("diffusion_pytorch_model.safetensors"),
        dir.path().join("diffusion_pytorch_model.safetensors"),
    )
    .unwrap();
    let err = LtxVideoVae::from_diffusers_dir(dir.path(), (64, 64), &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("decoder."), "{err}");
    // Frames that are not a multiple of the 32x compression.
    let err = LtxVideoVae::from_diffusers_dir(&fixture_dir("v0_9_1"), (48, 64), &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("32x"), "{err}");
}

fn fixture_weights(layout: &str) -> (LtxVaeConfig, HashMap<String, Tensor>) {
    let dir = fixture_dir(layout);
    let cfg = serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let w = candle_core::safetensors::load(dir.join("diffusion_pytorch_model.safetensors"), &Device::Cpu).unwrap();
    (cfg, w)
}

#[test]
fn noise_injection_is_used_and_deterministic() {
    // The fixture keeps the 0.9.1 noise scales at zero (torch's noise stream
    // cannot be matched); with non-zero scales the noise must change the
    // output, identically on every call.
    let (cfg, mut w) = fixture_weights("v0_9_1");
    let names: Vec<String> = w.keys().filter(|k| k.contains("per_channel_scale")).cloned().collect();
    assert!(!names.is_empty(), "the 0.9.1 fixture has noise-injection parameters");
    for n in &names {
        let t = (w[n].ones_like().unwrap() * 0.5).unwrap();
        w.insert(n.clone(), t);
    }
    let vae = LtxVideoVae::new(cfg, (64, 64), candle_nn::VarBuilder::from_tensors(w, candle_core::DType::F32, &Device::Cpu)).unwrap();
    let exp = expected("v0_9_1");
    let a = vae.decode_raw(&exp["decode_in"]).unwrap();
    let b = vae.decode_raw(&exp["decode_in"]).unwrap();
    assert_eq!(max_abs(&(&a - &b).unwrap()), 0.0, "decoding is deterministic");
    assert!(rel_err(&a, &exp["decode_out"]) > 1e-3, "non-zero noise scales change the output");
}

#[test]
fn missing_latent_statistics_default_to_identity_as_in_diffusers() {
    let (cfg, mut w) = fixture_weights("v0_9_0");
    w.remove("latents_mean");
    w.remove("latents_std");
    let vae = LtxVideoVae::new(cfg, (64, 64), candle_nn::VarBuilder::from_tensors(w, candle_core::DType::F32, &Device::Cpu)).unwrap();
    let exp = expected("v0_9_0");
    let z = &exp["latent_mean"];
    assert_eq!(max_abs(&(vae.normalise(z).unwrap() - z).unwrap()), 0.0);
}
