//! Timing of the conv VAE for the `tiny` and `small` presets (ignored by
//! default; numbers are only meaningful in release on an idle machine):
//!
//! ```text
//! cargo test --release -p worldfly-model --test codec_bench -- --ignored --nocapture
//! ```
//!
//! Prints ms per frame for encoding one frame (the per-Plan cost: only the
//! newest frame is new), decoding 4 future frames, and one training step.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use worldfly_model::codec::{ConvVae, ConvVaeConfig, FrameCodec, CONV_VAE_PREFIX};

/// Median of `reps` timed runs of `f`, in ms, after two warm-up runs.
fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[reps / 2]
}

fn bench(label: &str, cfg: ConvVaeConfig, train_batch: usize) {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let vae = ConvVae::new(cfg.clone(), vb.pp(CONV_VAE_PREFIX)).unwrap();
    let params: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    let [h, w] = cfg.image_size;
    let one = Tensor::rand(0f32, 1f32, (1, 3, h, w), &Device::Cpu).unwrap();
    let (c, lh, lw) = vae.latent_shape();
    let four = Tensor::randn(0f32, 1f32, (4, c, lh, lw), &Device::Cpu).unwrap();
    let enc = median_ms(21, || {
        vae.encode(&one).unwrap();
    });
    let dec4 = median_ms(11, || {
        vae.decode(&four).unwrap();
    });
    let batch = Tensor::rand(0f32, 1f32, (train_batch, 3, h, w), &Device::Cpu).unwrap();
    let mut opt = candle_nn::AdamW::new(
        vae.trainable_vars(&varmap).unwrap(),
        ParamsAdamW::default(),
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut fwd_ms = 0.0;
    let step = median_ms(5, || {
        let s = Instant::now();
        let noise = vae.sample_posterior_noise(train_batch, &mut rng).unwrap();
        let loss = vae.training_loss(&batch, &noise).unwrap();
        fwd_ms = s.elapsed().as_secs_f64() * 1e3;
        opt.backward_step(&loss.total).unwrap();
    });
    println!(
        "{label}: {params} params, {h}x{w} -> {c}x{lh}x{lw}; encode 1 frame {enc:.2} ms; \
         decode 4 frames {dec4:.2} ms ({:.2} ms/frame); train step batch {train_batch}: \
         {step:.1} ms (last forward {fwd_ms:.1} ms), {:.1} frames/s",
        dec4 / 4.0,
        train_batch as f64 / (step / 1e3)
    );
}

#[test]
#[ignore = "timing; run in release with --ignored --nocapture"]
fn conv_vae_timings() {
    bench("tiny", ConvVaeConfig::tiny(), 8);
    bench("small", ConvVaeConfig::small(), 16);
}
