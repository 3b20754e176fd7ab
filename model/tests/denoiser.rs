//! The dual-branch denoiser and the flow-matching loss/sampler on the `tiny` preset.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use worldfly_model::flow::{
    decode_actions, euler_sample, flow_matching_loss, seeded_normal, ActionNormalizer, ActionPrediction, FlowNoise,
    FlowTargets,
};
use worldfly_model::text::{T5TextEncoder, TokenizedInstruction};
use worldfly_model::transformer::{DualBranchTransformer, Variant};
use worldfly_model::checkpoint::seeded_var_builder;
use worldfly_model::WorldFlyConfig;
use worldfly_proto::action::Primitive;

fn env_or(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}
const VARIANTS: [Variant; 3] = [Variant::WorldFly, Variant::NoCoupling, Variant::ActionOnly];

/// Every variant, without and with each global adaLN conditioning (pooled
/// instruction, flattened history, odometry) and the first two together.
fn tiny_configs() -> Vec<WorldFlyConfig> {
    let mut out = Vec::new();
    for variant in VARIANTS {
        for (pooled_text, history_conditioning, odometry_conditioning) in
            [(false, false, false), (true, false, false), (false, true, false), (true, true, false), (false, false, true)]
        {
            out.push(WorldFlyConfig {
                pooled_text,
                history_conditioning,
                odometry_conditioning,
                ..WorldFlyConfig::tiny().with_variant(variant)
            });
        }
    }
    out
}

fn describe(cfg: &WorldFlyConfig) -> String {
    format!(
        "{} pooled_text={} history_conditioning={} odometry_conditioning={}",
        cfg.variant, cfg.pooled_text, cfg.history_conditioning, cfg.odometry_conditioning
    )
}

/// `[b, 2]` odometry features, different per row.
fn odometry(b: usize, scale: f32) -> Tensor {
    let v: Vec<f32> = (0..b).flat_map(|i| [scale * (20.0 + 35.0 * i as f32), scale * 30.0 * i as f32]).collect();
    Tensor::from_vec(v, (b, 2), &Device::Cpu).unwrap()
}

fn targets(cfg: &WorldFlyConfig, b: usize, seed: u64) -> FlowTargets {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (c, h, w) = (cfg.latent_channels, cfg.latent_height, cfg.latent_width);
    let history = seeded_normal(&mut rng, &[b, cfg.history_length, c, h, w], &dev).unwrap();
    let future = cfg
        .variant
        .has_world_branch()
        .then(|| seeded_normal(&mut rng, &[b, cfg.chunk_length, c, h, w], &dev).unwrap());
    let chunks: Vec<Vec<Primitive>> = (0..b)
        .map(|i| (0..cfg.chunk_length).map(|j| Primitive::ALL[(i * 3 + j) % 10]).collect())
        .collect();
    let actions = ActionNormalizer::from_table().targets_tensor(&chunks, &dev).unwrap();
    let odometry = cfg.odometry_conditioning.then(|| odometry(b, 1.0));
    FlowTargets { history, future, actions, odometry }
}

/// Token ids for a batch with different lengths, so the mask matters.
fn text_batch(cfg: &WorldFlyConfig, b: usize) -> (Tensor, Tensor) {
    let batch: Vec<TokenizedInstruction> = (0..b)
        .map(|i| TokenizedInstruction {
            ids: (0..(3 + 2 * i) as u32).map(|t| 3 + (t * 7 + i as u32) % (cfg.text.vocab_size as u32 - 3)).collect(),
            truncated: false,
            original_len: 3 + 2 * i,
        })
        .collect();
    worldfly_model::text::pad_batch(&batch, 0, &Device::Cpu).unwrap()
}

#[test]
fn every_variable_of_every_variant_gets_a_finite_nonzero_gradient() {
    for cfg in tiny_configs() {
        let variant = describe(&cfg);
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 5, &Device::Cpu);
        let text_encoder = T5TextEncoder::new(&cfg.text, vb.pp("text")).unwrap();
        let model = DualBranchTransformer::new(&cfg.dual_branch(), vb.pp("transformer")).unwrap();
        let b = 3;
        let (ids, mask) = text_batch(&cfg, b);
        let e = text_encoder.forward(&ids, &mask).unwrap();
        let text = model.prepare_text(&e, &mask).unwrap();
        let t = targets(&cfg, b, 1);
        let noise = FlowNoise::sample(&t, cfg.tau_sampling, &mut ChaCha8Rng::seed_from_u64(2)).unwrap();
        let loss = flow_matching_loss(&model, &text, &t, &noise, cfg.lambda_action, cfg.action_prediction).unwrap();
        assert_eq!(loss.world.is_some(), cfg.variant.has_world_branch());
        let grads = loss.total.backward().unwrap();
        let data = vm.data().lock().unwrap();
        assert!(!data.is_empty());
        let mut bad = Vec::new();
        for (name, var) in data.iter() {
            match grads.get(var.as_tensor()) {
                None => bad.push(format!("{name}: no gradient")),
                Some(g) => {
                    let v: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
                    if v.iter().any(|x| !x.is_finite()) {
                        bad.push(format!("{name}: non-finite gradient"));
                    } else if v.iter().all(|x| *x == 0.0) {
                        bad.push(format!("{name}: zero gradient"));
                    }
                }
            }
        }
        assert!(bad.is_empty(), "{variant}: {bad:#?}");
        // Each global conditioning adds its maps (weight and bias each) to every branch, which the checks above saw learn.
        let branches = if cfg.variant.has_world_branch() { 2 } else { 1 };
        for (name, on, tensors) in
            [("text_pool", cfg.pooled_text, 2), ("history_pool", cfg.history_conditioning, 2), ("odometry_fc", cfg.odometry_conditioning, 4)]
        {
            let maps = data.keys().filter(|n| n.contains(name)).count();
            assert_eq!(maps, if on { tensors * branches } else { 0 }, "{variant}: {name}");
        }
        // The analytic parameter count matches the built model.
        let built: usize = data.iter().filter(|(n, _)| n.starts_with("transformer.")).map(|(_, v)| v.elem_count()).sum();
        let db = cfg.dual_branch();
        assert_eq!(built, db.world_params() + db.action_params(), "{variant}");
        let text_built: usize = data.iter().filter(|(n, _)| n.starts_with("text.")).map(|(_, v)| v.elem_count()).sum();
        assert_eq!(text_built, cfg.text.num_parameters(), "{variant}");
    }
}

#[test]
fn output_shapes_and_masked_text_padding() {
    for cfg in tiny_configs() {
        let variant = describe(&cfg);
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 5, &Device::Cpu);
        let model = DualBranchTransformer::new(&cfg.dual_branch(), vb).unwrap();
        let b = 2;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let e = seeded_normal(&mut rng, &[b, 6, cfg.text_dim], &Device::Cpu).unwrap();
        let mask = Tensor::new(&[[1f32, 1., 1., 1., 1., 1.], [1., 1., 1., 0., 0., 0.]], &Device::Cpu).unwrap();
        let text = model.prepare_text(&e, &mask).unwrap();
        let t = targets(&cfg, b, 3);
        let hist = model.prepare_observation(&t.history, t.odometry.as_ref()).unwrap();
        let tau = Tensor::new(&[0.3f32, 0.9], &Device::Cpu).unwrap();
        let v = model.forward(&hist, &text, t.future.as_ref(), &t.actions, &tau).unwrap();
        assert_eq!(v.action.dims(), &[b, cfg.chunk_length, 8]);
        match v.world {
            Some(w) => assert_eq!(w.dims(), &[b, cfg.chunk_length, cfg.latent_channels, cfg.latent_height, cfg.latent_width]),
            None => assert_eq!(cfg.variant, Variant::ActionOnly),
        }
        // Padding is masked: changing a padded text position changes nothing.
        let e2 = e.slice_assign(&[1..2, 4..5, 0..cfg.text_dim], &Tensor::ones((1, 1, cfg.text_dim), DType::F32, &Device::Cpu).unwrap()).unwrap();
        let text2 = model.prepare_text(&e2, &mask).unwrap();
        let a1 = model.forward(&hist, &text, t.future.as_ref(), &t.actions, &tau).unwrap().action;
        let a2 = model.forward(&hist, &text2, t.future.as_ref(), &t.actions, &tau).unwrap().action;
        let diff = (a1 - a2).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-6, "{variant}: padding leaked {diff}");
    }
}

#[test]
fn odometry_reaches_both_branches_only_when_conditioned_on_and_is_required_then() {
    for on in [false, true] {
        let cfg = WorldFlyConfig { odometry_conditioning: on, ..WorldFlyConfig::tiny() };
        let vm = VarMap::new();
        let model = DualBranchTransformer::new(&cfg.dual_branch(), seeded_var_builder(&vm, 5, &Device::Cpu)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let e = seeded_normal(&mut rng, &[2, 4, cfg.text_dim], &Device::Cpu).unwrap();
        let text = model.prepare_text(&e, &Tensor::ones((2, 4), DType::F32, &Device::Cpu).unwrap()).unwrap();
        let t = targets(&WorldFlyConfig { odometry_conditioning: false, ..cfg.clone() }, 2, 4);
        let tau = Tensor::new(&[0.5f32, 0.2], &Device::Cpu).unwrap();
        let run = |scale: f32| {
            let hist = model.prepare_observation(&t.history, Some(&odometry(2, scale))).unwrap();
            model.forward(&hist, &text, t.future.as_ref(), &t.actions, &tau).unwrap()
        };
        let (near, far) = (run(1.0), run(3.0));
        let max_diff = |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(max_diff(&near.action, &far.action) > 1e-6, on, "actions, odometry_conditioning={on}");
        assert_eq!(max_diff(near.world.as_ref().unwrap(), far.world.as_ref().unwrap()) > 1e-6, on, "world, odometry_conditioning={on}");
        let without = model.prepare_history(&t.history).unwrap();
        let r = model.forward(&without, &text, t.future.as_ref(), &t.actions, &tau);
        assert_eq!(r.is_err(), on, "odometry_conditioning={on}");
        if on {
            assert!(r.unwrap_err().to_string().contains("odometry"));
            assert!(model.prepare_observation(&t.history, Some(&odometry(3, 1.0))).is_err(), "a wrong batch size is refused");
        }
    }
}

#[test]
fn coupling_carries_information_between_branches_only_in_worldfly() {
    // Changing the noisy future changes the actions only through coupling.
    for (variant, coupled) in [(Variant::WorldFly, true), (Variant::NoCoupling, false)] {
        let cfg = WorldFlyConfig::tiny().with_variant(variant);
        let vm = VarMap::new();
        let model = DualBranchTransformer::new(&cfg.dual_branch(), seeded_var_builder(&vm, 5, &Device::Cpu)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let e = seeded_normal(&mut rng, &[1, 4, cfg.text_dim], &Device::Cpu).unwrap();
        let text = model.prepare_text(&e, &Tensor::ones((1, 4), DType::F32, &Device::Cpu).unwrap()).unwrap();
        let t = targets(&cfg, 1, 4);
        let hist = model.prepare_history(&t.history).unwrap();
        let tau = Tensor::new(&[0.5f32], &Device::Cpu).unwrap();
        let f1 = t.future.clone().unwrap();
        let f2 = (&f1 + 1.0).unwrap();
        let a1 = model.forward(&hist, &text, Some(&f1), &t.actions, &tau).unwrap().action;
        let a2 = model.forward(&hist, &text, Some(&f2), &t.actions, &tau).unwrap().action;
        let diff = (a1 - a2).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff > 1e-6, coupled, "{variant}: {diff}");
    }
}

/// A tiny model overfits four samples: the loss falls by at least 8x and the
/// sampler, run on the trained model, returns the training primitives.
#[test]
fn tiny_model_overfits_and_sampler_recovers_the_training_actions() {
    overfit_and_sample(WorldFlyConfig::tiny());
}

/// The same with the action head predicting the clean action
/// (`action_prediction: x0`): its loss and its sampler path agree, so the
/// sampled chunks decode to the training primitives too.
#[test]
fn x0_action_head_overfits_and_sampler_recovers_the_training_actions() {
    overfit_and_sample(WorldFlyConfig { action_prediction: ActionPrediction::X0, ..WorldFlyConfig::tiny() });
}

fn overfit_and_sample(cfg: WorldFlyConfig) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    // Seeded init: candle's own initialisers are unseeded, and an unlucky
    // draw once left 2 of 16 actions unlearned in 300 steps on CI.
    let init_seed = env_or("OVERFIT_SEED", 5.0) as u64;
    let model = DualBranchTransformer::new(&cfg.dual_branch(), seeded_var_builder(&vm, init_seed, &dev)).unwrap();
    let n = 4;
    // Distinct instructions (as fixed embeddings) and distinct histories; a static
    // scene: the future latents repeat the newest history latent.
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (c, h, w) = (cfg.latent_channels, cfg.latent_height, cfg.latent_width);
    let history = seeded_normal(&mut rng, &[n, cfg.history_length, c, h, w], &dev).unwrap();
    let future = history.narrow(1, cfg.history_length - 1, 1).unwrap().repeat((1, cfg.chunk_length, 1, 1, 1)).unwrap();
    let chunks = vec![
        vec![Primitive::Forward3m, Primitive::Forward3m, Primitive::TurnLeft30, Primitive::Forward6m],
        vec![Primitive::TurnRight30, Primitive::Forward9m, Primitive::Up3m, Primitive::Stop],
        vec![Primitive::Down3m, Primitive::Left3m, Primitive::Right3m, Primitive::Forward3m],
        vec![Primitive::Stop, Primitive::Stop, Primitive::Stop, Primitive::Stop],
    ];
    let norm = ActionNormalizer::from_table();
    let actions = norm.targets_tensor(&chunks, &dev).unwrap();
    let text_e = seeded_normal(&mut rng, &[n, 5, cfg.text_dim], &dev).unwrap();
    let mask = Tensor::ones((n, 5), DType::F32, &dev).unwrap();
    // Each step sees every sample `rep` times with independent (tau, noise).
    let rep = env_or("OVERFIT_REP", 2.0) as usize;
    let big = |t: &Tensor| t.repeat(&[rep, 1, 1, 1, 1][..t.rank()]).unwrap();
    let targets = FlowTargets { history: big(&history), future: Some(big(&future)), actions: big(&actions), odometry: None };
    let text_big = big(&text_e);
    let mask_big = mask.repeat((rep, 1)).unwrap();

    let eval = |seed: u64| -> f32 {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let text = model.prepare_text(&text_big, &mask_big).unwrap();
        let mut sum = 0.0;
        for _ in 0..4 {
            let noise = FlowNoise::sample(&targets, cfg.tau_sampling, &mut r).unwrap();
            sum += flow_matching_loss(&model, &text, &targets, &noise, 1.0, cfg.action_prediction).unwrap().total.to_scalar::<f32>().unwrap();
        }
        sum / 4.0
    };
    let before = eval(100);
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW { lr: env_or("OVERFIT_LR", 5e-3), weight_decay: 0.0, ..Default::default() },
    )
    .unwrap();
    let mut r = ChaCha8Rng::seed_from_u64(12);
    let t_train = std::time::Instant::now();
    for _ in 0..env_or("OVERFIT_STEPS", 300.0) as usize {
        let text = model.prepare_text(&text_big, &mask_big).unwrap();
        let noise = FlowNoise::sample(&targets, cfg.tau_sampling, &mut r).unwrap();
        let loss = flow_matching_loss(&model, &text, &targets, &noise, 1.0, cfg.action_prediction).unwrap();
        opt.backward_step(&loss.total).unwrap();
    }
    eprintln!("train time {:?}", t_train.elapsed());
    let after = eval(100);
    eprintln!("overfit: loss {before:.4} -> {after:.4} ({:.1}x)", before / after);
    // A broken gradient path leaves the ratio near 1; seeds 5-7 give 11-13x.
    assert!(before / after >= 8.0, "loss fell only {before} -> {after}");

    // Sampling from fresh noise recovers the training chunks.
    let text = model.prepare_text(&text_e, &mask).unwrap();
    let hist = model.prepare_history(&history).unwrap();
    let mut r = ChaCha8Rng::seed_from_u64(77);
    let wn = seeded_normal(&mut r, &[n, cfg.chunk_length, c, h, w], &dev).unwrap();
    let an = seeded_normal(&mut r, &[n, cfg.chunk_length, 8], &dev).unwrap();
    let s = euler_sample(&model, &hist, &text, Some(wn), an, 20, cfg.action_prediction).unwrap();
    let plans = decode_actions(&s.actions, &norm).unwrap();
    let mut correct = 0;
    for (plan, chunk) in plans.iter().zip(&chunks) {
        for (a, p) in plan.iter().zip(chunk) {
            if a.decoded.valid && a.decoded.primitive == *p {
                correct += 1;
            }
        }
    }
    eprintln!("sampled actions matching the training primitives: {correct}/16");
    // Seeds 5-7 give 15/16 (one action of a chunk not yet separated from its
    // neighbours after 300 steps); a broken sampler or decoder gives a handful.
    assert!(correct >= 14, "only {correct}/16 sampled actions decode to the training primitives: {plans:?}");
    // The world branch learned the static scene: sampled future ~ newest history.
    let err = (s.future.unwrap() - &future).unwrap().sqr().unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
    eprintln!("sampled future latent MSE {err:.4}");
    assert!(err < 0.5, "future latent mse {err}");
}
