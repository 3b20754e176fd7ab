//! Tests of the convolutional frame VAE (`worldfly_model::codec::ConvVae`) on
//! the `tiny` config.

use candle_core::{DType, Device, Tensor, D};
use candle_nn::{Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::SeedableRng;
use worldfly_model::checkpoint::seeded_var_builder;
use rand_chacha::ChaCha8Rng;
use worldfly_model::codec::{
    psnr, ConvVae, ConvVaeConfig, ConvVaeConfigError, FrameCodec, LatentStats, CONV_VAE_NAME,
    CONV_VAE_PREFIX,
};

/// A fresh tiny VAE with its VarMap (weights under `vae.`).
fn fresh(cfg: ConvVaeConfig) -> (VarMap, ConvVae) {
    let varmap = VarMap::new();
    // Seeded: the overfit thresholds must not depend on candle's unseeded init.
    let vb = seeded_var_builder(&varmap, 3, &Device::Cpu);
    let vae = ConvVae::new(cfg, vb.pp(CONV_VAE_PREFIX)).expect("build VAE");
    (varmap, vae)
}

/// `n` structured 32x32-ish frames, simulator-like: a sky gradient over a
/// ground band with a horizon that moves, and a coloured "building" block
/// whose position, size and colour differ per frame.
fn synthetic_frames(n: usize, h: usize, w: usize) -> Tensor {
    let mut v = Vec::with_capacity(n * 3 * h * w);
    for k in 0..n {
        let horizon = h / 2 + (k % 3) * h / 10;
        let (bx0, bx1) = ((k * 5) % (w / 2), (k * 5) % (w / 2) + w / 4 + k % 4);
        let (by0, by1) = (horizon.saturating_sub(h / 4 + k % 5), horizon);
        let building = [
            0.2 + 0.1 * (k % 5) as f32,
            0.7 - 0.08 * (k % 6) as f32,
            0.3 + 0.07 * (k % 7) as f32,
        ];
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let in_building = x >= bx0 && x < bx1 && y >= by0 && y < by1;
                    let val = if in_building {
                        building[c]
                    } else if y < horizon {
                        let t = y as f32 / horizon as f32;
                        [0.45 + 0.3 * t, 0.6 + 0.2 * t, 0.95 - 0.1 * t][c]
                    } else {
                        let stripe = if (x / 4 + k) % 2 == 0 { 0.05 } else { 0.0 };
                        [0.35, 0.3, 0.25][c] + stripe
                    };
                    v.push(val);
                }
            }
        }
    }
    Tensor::from_vec(v, (n, 3, h, w), &Device::Cpu).expect("frames tensor")
}

#[test]
fn tiny_shapes_and_codec_metadata() {
    let cfg = ConvVaeConfig::tiny();
    let (_vm, vae) = fresh(cfg.clone());
    assert_eq!(vae.name(), CONV_VAE_NAME);
    assert_eq!(vae.input_size(), (32, 32));
    assert_eq!(vae.latent_shape(), (4, 8, 8));
    assert_eq!(cfg.downsample_factor(), 4);
    let frames = synthetic_frames(3, 32, 32);
    let z = vae.encode(&frames).unwrap();
    assert_eq!(z.dims(), &[3, 4, 8, 8]);
    let x = vae.decode(&z).unwrap();
    assert_eq!(x.dims(), &[3, 3, 32, 32]);

    // The small preset is consistent too (shape only: no forward pass here).
    let small = ConvVaeConfig::small();
    small.validate().unwrap();
    assert_eq!(small.latent_size(), (8, 8));

    // A boxed codec works (object safety).
    let boxed: Box<dyn FrameCodec> = Box::new(vae);
    assert_eq!(boxed.latent_shape(), (4, 8, 8));
}

#[test]
fn wrong_input_shapes_are_rejected() {
    let (_vm, vae) = fresh(ConvVaeConfig::tiny());
    let wrong_size = Tensor::zeros((1, 3, 16, 16), DType::F32, &Device::Cpu).unwrap();
    assert!(vae.encode(&wrong_size).is_err());
    let wrong_channels = Tensor::zeros((1, 1, 32, 32), DType::F32, &Device::Cpu).unwrap();
    assert!(vae.encode(&wrong_channels).is_err());
    let wrong_latent = Tensor::zeros((1, 4, 4, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(vae.decode(&wrong_latent).is_err());
}

#[test]
fn config_validation_and_serde() {
    let mut cfg = ConvVaeConfig::tiny();
    cfg.image_size = [30, 32];
    assert!(matches!(
        cfg.validate(),
        Err(ConvVaeConfigError::ImageNotDivisible { factor: 4, .. })
    ));
    let mut cfg = ConvVaeConfig::tiny();
    cfg.norm_groups = 3;
    assert!(matches!(cfg.validate(), Err(ConvVaeConfigError::GroupsDontDivide { .. })));
    let mut cfg = ConvVaeConfig::tiny();
    cfg.channel_multipliers.clear();
    assert_eq!(cfg.validate(), Err(ConvVaeConfigError::BadMultipliers));
    let vb = VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu);
    assert!(ConvVae::new(cfg, vb).is_err());

    let small = ConvVaeConfig::small();
    let json = serde_json::to_string(&small).unwrap();
    let back: ConvVaeConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, small);
    assert!(serde_json::from_str::<ConvVaeConfig>(&json.replace("kl_weight", "kl_wieght")).is_err());
}

#[test]
fn encode_is_deterministic_and_decode_is_in_unit_range() {
    let (_vm, vae) = fresh(ConvVaeConfig::tiny());
    let frames = synthetic_frames(4, 32, 32);
    let a: Vec<f32> = vae.encode(&frames).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = vae.encode(&frames).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(a, b, "posterior mean must not be sampled");
    // Batch composition must not change a frame's latent (per-frame codec).
    let single = vae.encode(&frames.narrow(0, 2, 1).unwrap()).unwrap();
    let in_batch = vae.encode(&frames).unwrap().narrow(0, 2, 1).unwrap();
    let diff = (single - in_batch).unwrap().abs().unwrap().max_all().unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);

    // Large latents push the raw decoder output far outside [0, 1].
    let z = (Tensor::randn(0f32, 1f32, (4, 4, 8, 8), &Device::Cpu).unwrap() * 50.0).unwrap();
    let raw = vae.decode_raw(&z).unwrap();
    let raw_min = raw.min_all().unwrap().to_scalar::<f32>().unwrap();
    let raw_max = raw.max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(raw_min < 0.0 || raw_max > 1.0, "test needs out-of-range raw output");
    let x = vae.decode(&z).unwrap();
    assert!(x.min_all().unwrap().to_scalar::<f32>().unwrap() >= 0.0);
    assert!(x.max_all().unwrap().to_scalar::<f32>().unwrap() <= 1.0);
}

#[test]
fn every_trainable_var_gets_a_finite_nonzero_gradient() {
    let (varmap, vae) = fresh(ConvVaeConfig::tiny());
    let vars = vae.trainable_vars(&varmap).unwrap();
    let all = varmap.all_vars().len();
    assert_eq!(vars.len() + 2, all, "all vars but latent_stats.{{mean,std}} are trainable");
    assert!(vars.len() > 20);
    let frames = synthetic_frames(4, 32, 32);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise = vae.sample_posterior_noise(4, &mut rng).unwrap();
    let loss = vae.training_loss(&frames, &noise).unwrap();
    let grads = loss.total.backward().unwrap();
    let names: Vec<(String, candle_core::Var)> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let mut checked = 0;
    for (name, var) in names {
        if vae.latent_stats_names().contains(&name.as_str()) {
            continue;
        }
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let abs_sum = g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(abs_sum.is_finite(), "non-finite gradient for {name}");
        assert!(abs_sum > 0.0, "zero gradient for {name}");
        checked += 1;
    }
    assert_eq!(checked, vars.len());
}

#[test]
fn tiny_vae_overfits_a_handful_of_frames() {
    let (varmap, vae) = fresh(ConvVaeConfig::tiny());
    let frames = synthetic_frames(8, 32, 32);
    let mut opt = candle_nn::AdamW::new(
        vae.trainable_vars(&varmap).unwrap(),
        ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let start = std::time::Instant::now();
    let mut recon_hist = Vec::new();
    let steps = 150;
    for _ in 0..steps {
        let noise = vae.sample_posterior_noise(8, &mut rng).unwrap();
        let loss = vae.training_loss(&frames, &noise).unwrap();
        recon_hist.push(loss.recon.to_scalar::<f32>().unwrap());
        opt.backward_step(&loss.total).unwrap();
    }
    let first: f32 = recon_hist[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = recon_hist[steps - 5..].iter().sum::<f32>() / 5.0;
    let ratio = first / last;
    let rec = vae.reconstruct(&frames).unwrap();
    let p = psnr(&rec, &frames).unwrap();
    println!(
        "overfit: recon {first:.5} -> {last:.5} (ratio {ratio:.1}x), PSNR {p:.2} dB, {steps} steps in {:.1}s",
        start.elapsed().as_secs_f32()
    );
    assert!(ratio >= 5.0, "recon loss fell only {ratio:.2}x");
    assert!(p > 20.0, "reconstruction PSNR {p:.2} dB");
}

#[test]
fn save_then_load_gives_identical_latents_and_stats() {
    let (varmap, vae) = fresh(ConvVaeConfig::tiny());
    let frames = synthetic_frames(4, 32, 32);
    let stats = vae.fit_latent_stats([&frames]).unwrap();
    vae.set_latent_stats(&stats, &varmap).unwrap();
    let before: Vec<f32> = vae.encode(&frames).unwrap().flatten_all().unwrap().to_vec1().unwrap();

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    varmap.save(&path).unwrap();
    let names = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    assert!(names.contains_key("vae.latent_stats.mean"));
    assert!(names.contains_key("vae.latent_stats.std"));
    assert!(names.contains_key("vae.encoder.conv_in.weight"));
    assert!(names.contains_key("vae.decoder.conv_out.bias"));

    let loaded =
        ConvVae::load(ConvVaeConfig::tiny(), &[&path], CONV_VAE_PREFIX, &Device::Cpu).unwrap();
    assert_eq!(loaded.latent_stats().unwrap(), stats);
    let after: Vec<f32> = loaded.encode(&frames).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(before, after);
    let z = vae.encode(&frames).unwrap();
    let d0: Vec<f32> = vae.decode(&z).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let d1: Vec<f32> = loaded.decode(&z).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(d0, d1);

    // A config that does not match the file fails to load.
    let mut other = ConvVaeConfig::tiny();
    other.base_channels = 16;
    assert!(ConvVae::load(other, &[&path], CONV_VAE_PREFIX, &Device::Cpu).is_err());
}

#[test]
fn latent_stats_normalise_to_zero_mean_unit_std() {
    let (varmap, vae) = fresh(ConvVaeConfig::tiny());
    let frames = synthetic_frames(8, 32, 32);
    assert_eq!(vae.latent_stats().unwrap(), LatentStats::identity(4));
    let stats = vae
        .fit_latent_stats([&frames.narrow(0, 0, 3).unwrap(), &frames.narrow(0, 3, 5).unwrap()])
        .unwrap();
    // Before: raw latents of a random-init encoder are not standardised.
    vae.set_latent_stats(&stats, &varmap).unwrap();
    let z = vae.encode(&frames).unwrap();
    let per_channel = z.transpose(0, 1).unwrap().flatten_from(1).unwrap(); // [C, N]
    let mean: Vec<f32> = per_channel.mean(D::Minus1).unwrap().to_vec1().unwrap();
    let centred = per_channel.broadcast_sub(&per_channel.mean_keepdim(D::Minus1).unwrap()).unwrap();
    let std: Vec<f32> = centred.sqr().unwrap().mean(D::Minus1).unwrap().sqrt().unwrap().to_vec1().unwrap();
    for c in 0..4 {
        assert!(mean[c].abs() < 1e-3, "channel {c} mean {}", mean[c]);
        assert!((std[c] - 1.0).abs() < 1e-3, "channel {c} std {}", std[c]);
    }
    // Decoding normalised latents undoes the normalisation.
    let rec_a = vae.decode(&z).unwrap();
    let rec_b = vae.reconstruct(&frames).unwrap();
    let diff = (rec_a - rec_b).unwrap().abs().unwrap().max_all().unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() < 1e-4);

    // Stats that do not match the VAE, or a foreign VarMap, are rejected.
    assert!(vae.set_latent_stats(&LatentStats::identity(3), &varmap).is_err());
    assert!(vae.set_latent_stats(&stats, &VarMap::new()).is_err());
    let bad = LatentStats { mean: vec![0.0; 4], std: vec![0.0; 4] };
    assert!(vae.set_latent_stats(&bad, &varmap).is_err());
}

#[test]
fn training_path_matches_inference_path() {
    // With zero noise the training loss decodes the posterior mean through the
    // im2col training convolutions; it must equal the MSE of the inference
    // path (candle's conv2d kernel) on the same weights.
    let (_vm, vae) = fresh(ConvVaeConfig::tiny());
    let frames = synthetic_frames(3, 32, 32);
    let zero = Tensor::zeros((3, 4, 8, 8), DType::F32, &Device::Cpu).unwrap();
    let loss = vae.training_loss(&frames, &zero).unwrap();
    let recon_train = loss.recon.to_scalar::<f32>().unwrap();
    let raw = vae.decode_raw(&vae.encode_raw(&frames).unwrap()).unwrap();
    let recon_infer = (raw - &frames).unwrap().sqr().unwrap().mean_all().unwrap();
    let recon_infer = recon_infer.to_scalar::<f32>().unwrap();
    assert!(
        (recon_train - recon_infer).abs() <= 1e-5 * recon_infer.max(1e-3),
        "train {recon_train} vs inference {recon_infer}"
    );
}
