//! Times the trainer's inner steps for a preset on random inputs:
//! `cargo run --release -p worldfly-trainer --example step_bench -- PRESET BATCH [VAE_BATCH]`.
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use worldfly_model::codec::{ConvVae, CONV_VAE_PREFIX};
use worldfly_model::config::CodecConfig;
use worldfly_model::flow::{flow_matching_loss, FlowNoise, FlowTargets};
use worldfly_trainer::data::{rng_for, Stream};
use worldfly_trainer::init::seeded_var_builder;
use worldfly_trainer::pipeline::{model_config, Policy};

fn rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .unwrap_or(0.0)
        / 1024.0
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset = args.first().cloned().unwrap_or_else(|| "small".into());
    let batch: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(16);
    let vae_batch: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(16);
    let dev = Device::Cpu;
    let cfg = model_config(&preset, worldfly_model::transformer::Variant::WorldFly)?;
    if let CodecConfig::ConvVae(vc) = cfg.codec.clone() {
        let vm = VarMap::new();
        let vae = ConvVae::new(vc.clone(), seeded_var_builder(&vm, 1, &dev).pp(CONV_VAE_PREFIX))?;
        let [h, w] = vc.image_size;
        let frames = Tensor::rand(0f32, 1f32, (vae_batch, 3, h, w), &dev)?;
        for i in 0..3 {
            let t = Instant::now();
            let noise = vae.sample_posterior_noise(vae_batch, &mut rng_for(0, Stream::Vae, i))?;
            let loss = vae.training_loss(&frames, &noise)?;
            let t_fwd = t.elapsed();
            let _g = loss.total.backward()?;
            println!("vae step {i}: fwd {:?} total {:?} (batch {vae_batch}) peak RSS {:.0} MB", t_fwd, t.elapsed(), rss_mb());
        }
        let t = Instant::now();
        let _z = worldfly_model::codec::FrameCodec::encode(&vae, &frames)?;
        println!("vae encode of {vae_batch} frames: {:?}", t.elapsed());
    }
    let policy = Policy::new(&cfg, &dev, 0)?;
    let (c, lh, lw) = (cfg.latent_channels, cfg.latent_height, cfg.latent_width);
    let ids = Tensor::ones((batch, 24), DType::U32, &dev)?;
    let mask = Tensor::ones((batch, 24), DType::F32, &dev)?;
    let targets = FlowTargets {
        history: Tensor::randn(0f32, 1f32, (batch, cfg.history_length, c, lh, lw), &dev)?,
        future: Some(Tensor::randn(0f32, 1f32, (batch, cfg.chunk_length, c, lh, lw), &dev)?),
        actions: Tensor::randn(0f32, 1f32, (batch, cfg.chunk_length, 8), &dev)?,
        odometry: cfg.odometry_conditioning.then(|| Tensor::ones((batch, 2), DType::F32, &dev)).transpose()?,
    };
    let flops = cfg.dual_branch().matmul_flops_per_step(batch, 24);
    println!("denoiser matmul FLOPs per forward at batch {batch}: {:.2} GFLOP (x3 for fwd+bwd)", flops / 1e9);
    for i in 0..4 {
        let t = Instant::now();
        let text = policy.text.forward(&ids, &mask)?;
        let ctx = policy.denoiser.prepare_text(&text, &mask)?;
        let noise = FlowNoise::sample(&targets, cfg.tau_sampling, &mut rng_for(0, Stream::Noise, i))?;
        let loss = flow_matching_loss(&policy.denoiser, &ctx, &targets, &noise, 1.0, cfg.action_prediction)?;
        let t_fwd = t.elapsed();
        let _g = loss.total.backward()?;
        let dt = t.elapsed();
        println!(
            "policy step {i}: fwd {t_fwd:?} ({:.1} GFLOP/s) fwd+bwd {dt:?} = {:.1} samples/s (batch {batch}) peak RSS {:.0} MB",
            flops / 1e9 / t_fwd.as_secs_f64(),
            batch as f64 / dt.as_secs_f64(),
            rss_mb()
        );
    }
    Ok(())
}
