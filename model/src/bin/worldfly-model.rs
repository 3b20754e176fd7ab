//! `worldfly-model`: parameter counts and CPU benchmarks of the model presets.
//!
//! ```text
//! worldfly-model params --preset paper            # parameters per branch (analytic, nothing allocated)
//! worldfly-model bench  --preset small            # step / plan timings and GFLOP/s vs matmul GFLOP/s
//! worldfly-model config --preset small            # print the preset's config.json
//! worldfly-model bench-codec --ltx-version 0.9.1  # LTX-Video VAE encode / decode ms per 224x224 frame
//! worldfly-model init --preset paper-reduced --out DIR   # a loadable model directory, random weights
//! worldfly-model plan-once --model DIR            # load DIR as the server does, one Plan with imagined frames
//! worldfly-model import-ltx-vae --diffusers VAE_DIR --model DIR   # real LTX-Video VAE weights into DIR
//! worldfly-model average --models A B [C ...] --out DIR   # a weight average ("model soup") of fine-tuned models
//! ```
//!
//! `bench-codec` builds the LTX-Video VAE at its real widths with seeded random
//! weights (timings do not depend on the values) and times single-frame
//! encodes and decodes, as a Plan runs them.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use clap::{Parser, Subcommand};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use worldfly_model::flow::{flow_matching_loss, seeded_normal, ActionNormalizer, FlowNoise, FlowTargets};
use worldfly_model::text::{T5TextEncoder, TokenizedInstruction};
use worldfly_model::transformer::DualBranchTransformer;
use worldfly_model::{FrameInput, Instruction, PlanInput, Rgb8Image, Variant, WorldFly, WorldFlyConfig};
use worldfly_proto::action::Primitive;
use worldfly_proto::Odometry;

/// Odometry of the bench requests (read only by models with odometry_conditioning).
const BENCH_ODOMETRY: Odometry = Odometry { distance_m: 60.0, turned_deg: 90.0, leg_distance_m: Some(18.0) };

/// [`BENCH_ODOMETRY`]'s features as the model reads them, repeated `[b, F]`.
fn bench_odometry(cfg: &WorldFlyConfig, b: usize, dev: &Device) -> candle_core::Result<Tensor> {
    let features = BENCH_ODOMETRY.features(cfg.odometry_leg).expect("BENCH_ODOMETRY has every feature");
    Tensor::new(features.as_slice(), dev)?.unsqueeze(0)?.repeat((b, 1))
}

#[derive(Parser)]
#[command(about = "WorldFly model presets: parameter counts and CPU benchmarks")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the parameter count of each part of a preset (computed analytically).
    Params {
        #[arg(long, default_value = "paper")]
        preset: String,
        #[arg(long, default_value = "worldfly")]
        variant: String,
    },
    /// Print a preset's config.json.
    Config {
        #[arg(long, default_value = "small")]
        preset: String,
    },
    /// Time the denoiser, full plans and a training step on this machine.
    Bench {
        #[arg(long, default_value = "small")]
        preset: String,
        #[arg(long, default_value = "worldfly")]
        variant: String,
        /// Repetitions of each timed measurement (the median is reported).
        #[arg(long, default_value_t = 5)]
        iters: usize,
        /// Batch size of the batched-plan and training-step measurements.
        #[arg(long, default_value_t = 8)]
        batch: usize,
    },
    /// Write a model directory of a preset with seeded random weights and a
    /// tokenizer trained on a few sentences (loadable by the server; it has
    /// learned nothing).
    Init {
        #[arg(long)]
        preset: String,
        /// worldfly, no-coupling or action-only.
        #[arg(long, default_value = "worldfly")]
        variant: String,
        #[arg(long)]
        out: std::path::PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Load a model directory as the server does and run one Plan (three
    /// synthetic history frames, future frames decoded), printing its timings.
    PlanOnce {
        #[arg(long)]
        model: std::path::PathBuf,
        /// Euler steps (default: the model config's).
        #[arg(long)]
        denoising_steps: Option<usize>,
    },
    /// Make a diffusers LTX-Video VAE (`vae/config.json` +
    /// `vae/diffusion_pytorch_model.safetensors`) the codec of a model
    /// directory: writes `vae.safetensors`, drops `vae.*` from
    /// `model.safetensors`, sets `codec` in `config.json`.
    ImportLtxVae {
        #[arg(long)]
        diffusers: std::path::PathBuf,
        #[arg(long)]
        model: std::path::PathBuf,
    },
    /// Average the weights of models fine-tuned from the same start (a
    /// "model soup"): one config, tokenizer and codec; writes a new model
    /// directory with `average.json` naming its sources.
    Average {
        /// The model directories (at least two).
        #[arg(long, num_args = 1.., required = true)]
        models: Vec<std::path::PathBuf>,
        /// One weight per model, comma-separated (default: equal weights).
        #[arg(long, value_delimiter = ',')]
        weights: Option<Vec<f64>>,
        /// A new or empty directory.
        #[arg(long)]
        out: std::path::PathBuf,
    },
    /// Time the LTX-Video VAE (the paper preset's codec) at its real widths,
    /// random weights: encode and decode ms per frame.
    BenchCodec {
        /// LTX-Video VAE layout: 0.9.0, 0.9.1 (the paper preset's) or 0.9.5.
        #[arg(long, default_value = "0.9.1")]
        ltx_version: String,
        /// Frame height and width (a multiple of 32).
        #[arg(long, default_value_t = 224)]
        size: usize,
        /// Frames per encode / decode call (4 = one Plan's imagined frames).
        #[arg(long, default_value_t = 1)]
        batch: usize,
        /// Repetitions of each timed measurement (the median is reported).
        #[arg(long, default_value_t = 3)]
        iters: usize,
    },
}

fn millions(n: usize) -> String {
    format!("{:.2} M", n as f64 / 1e6)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time_it<F: FnMut() -> Result<()>>(iters: usize, mut f: F) -> Result<f64> {
    f()?; // warm-up
    let mut v = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64());
    }
    Ok(median(v))
}

fn params(preset: &str, variant: &str) -> Result<()> {
    let cfg = WorldFlyConfig::preset(preset)?.with_variant(variant.parse()?);
    let (text, world, action) = cfg.parameter_counts();
    let db = cfg.dual_branch();
    println!("preset {preset}, variant {}", cfg.variant);
    println!(
        "  world branch  (D_world {}, {} layers, {} tokens): {}",
        cfg.d_world,
        cfg.num_layers,
        db.world_tokens(),
        millions(world)
    );
    println!(
        "  action branch (D_act {}, {} layers, {} tokens): {}",
        cfg.d_act,
        cfg.num_layers,
        db.action_branch_tokens(),
        millions(action)
    );
    println!("  denoiser total: {}", millions(world + action));
    println!("  text encoder (T5, d_model {}, {} layers): {}", cfg.text.d_model, cfg.text.num_layers, millions(text));
    println!("  total without the frame codec: {}", millions(text + world + action));
    let coupling: Vec<usize> = (0..cfg.num_layers).filter(|&i| db.is_coupling_layer(i)).map(|i| i + 1).collect();
    println!("  coupling layers (1-based): {coupling:?}");
    println!("  denoiser matmul GFLOP per step (batch 1, 32 text tokens): {:.2}", db.matmul_flops_per_step(1, 32) / 1e9);
    Ok(())
}

fn matmul_gflops(n: usize, iters: usize) -> Result<f64> {
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let t = time_it(iters, || {
        a.matmul(&b)?;
        Ok(())
    })?;
    Ok(2.0 * (n as f64).powi(3) / t / 1e9)
}

fn bench(preset: &str, variant: &str, iters: usize, batch: usize) -> Result<()> {
    let cfg = WorldFlyConfig::preset(preset)?.with_variant(variant.parse::<Variant>()?);
    let dev = Device::Cpu;
    println!(
        "bench preset {preset}, variant {}, threads {}",
        cfg.variant,
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into())
    );
    let mm1 = matmul_gflops(1024, iters)?;
    let mm2 = matmul_gflops(2048, iters.min(3))?;
    let mm = mm1.max(mm2);
    println!("matmul f32: 1024^3 {mm1:.1} GFLOP/s, 2048^3 {mm2:.1} GFLOP/s (reference: {mm:.1})");
    // The shapes the world branch actually multiplies: tokens x D @ D x 4D
    // (weights stored [out, in] and used transposed, as candle-nn's Linear).
    {
        let tokens = cfg.dual_branch().world_tokens().max(1);
        let d = cfg.d_world.max(1);
        let x = Tensor::randn(0f32, 1.0, (tokens, d), &dev)?;
        let w = Tensor::randn(0f32, 1.0, (4 * d, d), &dev)?;
        let wt = w.t()?.contiguous()?;
        let f = 2.0 * tokens as f64 * d as f64 * 4.0 * d as f64;
        let t_t = time_it(iters * 20, || {
            x.matmul(&w.t()?)?;
            Ok(())
        })?;
        let t_c = time_it(iters * 20, || {
            x.matmul(&wt)?;
            Ok(())
        })?;
        println!(
            "matmul at the model's shape {tokens}x{d} @ {d}x{}: {:.1} GFLOP/s (transposed weight), {:.1} GFLOP/s (contiguous)",
            4 * d,
            f / t_t / 1e9,
            f / t_c / 1e9
        );
    }

    // Benchmark what the server runs: a model loaded from a directory (frozen
    // weights, which keep the contiguous transposed copies of `Linear`).
    let dir = std::env::temp_dir().join(format!("worldfly-bench-{}", std::process::id()));
    WorldFly::write_untrained(&dir, cfg.clone(), 0)?;
    let model = WorldFly::load(&dir, &dev)?;
    let _ = std::fs::remove_dir_all(&dir);
    // Instructions as long as the training corpus's under the trainer's BPE
    // tokenizer (trainer/README.md, "Tokenizer"): 40 tokens on average, EOS
    // included, and 65 for the longest of a batch of 16, which is what the
    // trainer pads a batch to. Synthetic ids, since this model's tokenizer
    // was fitted on a few sentences only and would split corpus words.
    let tokens = |n: usize| {
        let vocab = model.tokenizer().vocab_size() as u32;
        let mut ids: Vec<u32> = (0..n - 1).map(|i| 3 + i as u32 % (vocab - 3)).collect();
        ids.push(model.tokenizer().eos_id());
        TokenizedInstruction { ids, truncated: false, original_len: n }
    };
    let (plan_tokens, batch_longest_tokens) = (40.min(cfg.max_instruction_tokens), 65.min(cfg.max_instruction_tokens));
    let (w, h) = (cfg.image_width, cfg.image_height);
    let frame = |s: u8| {
        FrameInput::Rgb8(Rgb8Image { width: w, height: h, data: (0..w * h * 3).map(|i| (i as u8).wrapping_mul(s)).collect() })
    };
    let request = |steps: usize, frames: bool| PlanInput {
        instruction: Instruction::Tokens(tokens(plan_tokens)),
        frames: vec![frame(1), frame(3), frame(5)],
        denoising_steps: Some(steps),
        seed: 1,
        return_future_frames: frames,
        odometry: Some(BENCH_ODOMETRY),
    };

    // One denoiser evaluation at batch 1 and at `batch`.
    let db = cfg.dual_branch();
    let text = model.encode_tokens(&tokens(plan_tokens))?;
    println!("instruction of the plan and step measurements: {plan_tokens} tokens; training batch padded to {batch_longest_tokens}");
    let history = model.encode_frames(&request(1, false).frames)?;
    let tm = model.transformer();
    for b in [1usize, batch] {
        let hidden = text.hidden.unsqueeze(0)?.repeat((b, 1, 1))?;
        let mask = Tensor::ones((b, text.tokens), DType::F32, &dev)?;
        let tctx = tm.prepare_text(&hidden, &mask)?;
        let hist = Tensor::stack(&history.iter().map(|z| z.0.clone()).collect::<Vec<_>>(), 0)?.unsqueeze(0)?.repeat((b, 1, 1, 1, 1))?;
        let odometry = bench_odometry(&cfg, b, &dev)?;
        let hctx = tm.prepare_observation(&hist, Some(&odometry))?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let fut = seeded_normal(&mut rng, &[b, cfg.chunk_length, cfg.latent_channels, cfg.latent_height, cfg.latent_width], &dev)?;
        let act = seeded_normal(&mut rng, &[b, cfg.chunk_length, cfg.action_dim], &dev)?;
        let tau = Tensor::full(0.5f32, b, &dev)?;
        let fut_opt = cfg.variant.has_world_branch().then_some(&fut);
        let t_step = time_it(iters * 4, || {
            tm.forward(&hctx, &tctx, fut_opt, &act, &tau)?;
            Ok(())
        })?;
        let flops = db.matmul_flops_per_step(b, text.tokens);
        println!(
            "denoising step, batch {b}: {:.2} ms; {:.2} GFLOP -> {:.1} GFLOP/s ({:.0}% of matmul)",
            t_step * 1e3,
            flops / 1e9,
            flops / t_step / 1e9,
            100.0 * flops / t_step / 1e9 / mm
        );
    }

    // Full plans (text + encode + S steps + decode) at batch 1.
    for steps in [10usize, 50] {
        for frames in [false, true] {
            let r = request(steps, frames);
            let mut last = None;
            let t = time_it(iters, || {
                last = Some(model.plan(std::slice::from_ref(&r))?);
                Ok(())
            })?;
            let timings = last.context("no plan")?[0].timings;
            println!(
                "full plan, {steps} steps, batch 1{}: {:.1} ms (text {:.1}, encode {:.1}, denoise {:.1}, decode {:.1})",
                if frames { ", with future frames" } else { "" },
                t * 1e3,
                timings.text_ms,
                timings.encode_ms,
                timings.denoise_ms,
                timings.decode_ms
            );
        }
    }
    let rs: Vec<PlanInput> = (0..batch).map(|_| request(10, false)).collect();
    let t = time_it(iters.min(3), || {
        model.plan(&rs)?;
        Ok(())
    })?;
    println!("full plan, 10 steps, batch {batch}: {:.1} ms ({:.1} ms per request)", t * 1e3, t * 1e3 / batch as f64);
    let per_plan = model.plan(std::slice::from_ref(&request(10, false)))?;
    let _ = per_plan;

    // One training step (T5 + denoiser forward, backward, AdamW) at `batch`.
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let t5 = T5TextEncoder::new(&cfg.text, vb.pp("text"))?;
    let den = DualBranchTransformer::new(&db, vb.pp("transformer"))?;
    let mut opt = candle_nn::AdamW::new(vm.all_vars(), candle_nn::ParamsAdamW { lr: 1e-4, ..Default::default() })?;
    let mut batch_tok = vec![tokens(plan_tokens); batch];
    batch_tok[0] = tokens(batch_longest_tokens);
    let (ids, mask) = worldfly_model::text::pad_batch(&batch_tok, model.tokenizer().pad_id(), &dev)?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (c, lh, lw) = (cfg.latent_channels, cfg.latent_height, cfg.latent_width);
    let targets = FlowTargets {
        history: seeded_normal(&mut rng, &[batch, cfg.history_length, c, lh, lw], &dev)?,
        future: cfg.variant.has_world_branch().then(|| seeded_normal(&mut rng, &[batch, cfg.chunk_length, c, lh, lw], &dev)).transpose()?,
        actions: ActionNormalizer::from_table().targets_tensor(&vec![vec![Primitive::Forward3m; cfg.chunk_length]; batch], &dev)?,
        odometry: Some(bench_odometry(&cfg, batch, &dev)?),
    };
    let t = time_it(iters.min(3), || {
        let e = t5.forward(&ids, &mask)?;
        let tctx = den.prepare_text(&e, &mask)?;
        let noise = FlowNoise::sample(&targets, cfg.tau_sampling, &mut rng)?;
        let loss = flow_matching_loss(&den, &tctx, &targets, &noise, cfg.lambda_action, cfg.action_prediction)?;
        opt.backward_step(&loss.total)?;
        Ok(())
    })?;
    println!(
        "training step (T5 + denoiser fwd/bwd + AdamW), batch {batch}, text padded to {} tokens: {:.0} ms",
        ids.dim(1)?,
        t * 1e3
    );
    let (tp, wp, ap) = cfg.parameter_counts();
    println!("parameters: text {}, world {}, action {}", millions(tp), millions(wp), millions(ap));
    Ok(())
}

fn plan_once(dir: &std::path::Path, steps: Option<usize>) -> Result<()> {
    let t = Instant::now();
    let model = WorldFly::load(dir, &Device::Cpu)?;
    let cfg = model.config().clone();
    println!(
        "loaded {} (preset {}, codec {}) in {:.1} s",
        dir.display(),
        cfg.preset,
        model.codec().name(),
        t.elapsed().as_secs_f64()
    );
    let (w, h) = (cfg.image_width, cfg.image_height);
    let frame = |s: u8| {
        FrameInput::Rgb8(Rgb8Image { width: w, height: h, data: (0..w * h * 3).map(|i| (i as u8).wrapping_mul(s)).collect() })
    };
    let input = PlanInput {
        instruction: Instruction::Text("fly forward along the street and turn left at the second intersection".into()),
        frames: vec![frame(1), frame(3), frame(5)],
        denoising_steps: steps,
        seed: 1,
        return_future_frames: true,
        odometry: Some(BENCH_ODOMETRY),
    };
    let t = Instant::now();
    let out = model.plan(std::slice::from_ref(&input))?.pop().context("no plan output")?;
    let tm = out.timings;
    let frames = out.future_frames.as_ref().map(|f| f.len()).unwrap_or(0);
    let size = out.future_frames.as_ref().and_then(|f| f.first()).map(|f| (f.width, f.height));
    println!(
        "plan: {} actions, {frames} future frames {size:?}, {} steps, {:.0} ms (text {:.0}, encode {:.0}, denoise {:.0}, decode {:.0})",
        out.actions.len(),
        out.denoising_steps,
        t.elapsed().as_secs_f64() * 1e3,
        tm.text_ms,
        tm.encode_ms,
        tm.denoise_ms,
        tm.decode_ms
    );
    if frames != cfg.chunk_length {
        bail!("expected {} decoded future frames, got {frames}", cfg.chunk_length);
    }
    Ok(())
}

fn bench_codec(version: &str, size: usize, batch: usize, iters: usize) -> Result<()> {
    use worldfly_model::codec::{FrameCodec, LtxVaeConfig, LtxVideoVae};
    let cfg = LtxVaeConfig::version(version).with_context(|| format!("unknown LTX-Video VAE version {version:?} (0.9.0, 0.9.1, 0.9.5)"))?;
    let dev = Device::Cpu;
    println!(
        "bench-codec ltx-video-vae {version}, {size}x{size}, batch {batch}, threads {}",
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into())
    );
    let t0 = Instant::now();
    let varmap = VarMap::new();
    let vb = worldfly_model::checkpoint::seeded_var_builder(&varmap, 0, &dev);
    let vae = LtxVideoVae::new(cfg, (size, size), vb)?;
    let n: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    let enc: usize = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("VarMap lock poisoned"))?
        .iter()
        .filter(|(k, _)| k.starts_with("encoder."))
        .map(|(_, v)| v.elem_count())
        .sum();
    println!(
        "parameters: {} (encoder {}, decoder {}), random init {:.1} s",
        millions(n),
        millions(enc),
        millions(n - enc),
        t0.elapsed().as_secs_f64()
    );
    let frames = Tensor::rand(0f32, 1f32, (batch, 3, size, size), &dev)?;
    let mut z = vae.encode(&frames)?;
    let t_enc = time_it(iters, || {
        z = vae.encode(&frames)?;
        Ok(())
    })?;
    println!("latents {:?}", z.dims());
    let t_dec = time_it(iters, || {
        vae.decode(&z)?;
        Ok(())
    })?;
    let per = |t: f64| t * 1e3 / batch as f64;
    println!("encode: {:.0} ms per frame ({:.0} ms per call of {batch})", per(t_enc), t_enc * 1e3);
    println!("decode: {:.0} ms per frame ({:.0} ms per call of {batch})", per(t_dec), t_dec * 1e3);
    Ok(())
}

fn main() -> Result<()> {
    worldfly_model::preprocess::pin_cpu_threads(worldfly_model::preprocess::matmul_threads_from_env(0));
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Params { preset, variant } => params(&preset, &variant),
        Cmd::Config { preset } => {
            let cfg = WorldFlyConfig::preset(&preset)?;
            println!("{}", serde_json::to_string_pretty(&cfg)?);
            Ok(())
        }
        Cmd::Bench { preset, variant, iters, batch } => {
            if iters == 0 || batch == 0 {
                bail!("--iters and --batch must be positive");
            }
            bench(&preset, &variant, iters, batch)
        }
        Cmd::Init { preset, variant, out, seed } => {
            let t = Instant::now();
            let cfg = WorldFlyConfig::preset(&preset)?.with_variant(variant.parse()?);
            WorldFly::write_untrained(&out, cfg, seed)?;
            println!("wrote {} (preset {preset}, variant {variant}, seed {seed}) in {:.1} s", out.display(), t.elapsed().as_secs_f64());
            Ok(())
        }
        Cmd::ImportLtxVae { diffusers, model } => {
            let t = Instant::now();
            worldfly_model::codec::import_diffusers_vae(&diffusers, &model)?;
            println!("imported {} into {} in {:.1} s", diffusers.display(), model.display(), t.elapsed().as_secs_f64());
            Ok(())
        }
        Cmd::Average { models, weights, out } => {
            let t = Instant::now();
            let record = worldfly_model::average::average_model_dirs(&models, weights.as_deref(), &out)?;
            let w: Vec<String> = record.sources.iter().map(|s| format!("{} x {:.3}", s.model.display(), s.weight)).collect();
            let codec = if record.codec_tensors_copied > 0 { format!(" ({} codec tensors copied)", record.codec_tensors_copied) } else { String::new() };
            println!("wrote {}: {} tensors averaged{codec} over {} in {:.1} s", out.display(), record.tensors, w.join(", "), t.elapsed().as_secs_f64());
            Ok(())
        }
        Cmd::PlanOnce { model, denoising_steps } => plan_once(&model, denoising_steps),
        Cmd::BenchCodec { ltx_version, size, batch, iters } => {
            if iters == 0 || batch == 0 || size == 0 {
                bail!("--iters, --batch and --size must be positive");
            }
            bench_codec(&ltx_version, size, batch, iters)
        }
    }
}
