//! The inference API on the `tiny` preset: shapes, determinism, batching,
//! precomputed embeddings, save -> load.

use candle_core::Device;
use worldfly_model::text::InstructionTokenizer;
use worldfly_model::{FrameInput, Instruction, PlanInput, PreparedPlan, Rgb8Image, Variant, WorldFly, WorldFlyConfig};
use worldfly_proto::Odometry;

fn tokenizer() -> InstructionTokenizer {
    let corpus: Vec<String> = [
        "fly forward along the street and turn left at the second intersection",
        "go up above the red building then move right",
        "turn right at the crossing and stop near the tall tower",
        "move down and follow the road until the park",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    InstructionTokenizer::train(&corpus, 120, 0).unwrap()
}

fn frame(cfg: &WorldFlyConfig, shade: u8) -> FrameInput {
    let (w, h) = (cfg.image_width, cfg.image_height);
    let data = (0..w * h * 3).map(|i| ((i * 7) as u8).wrapping_add(shade)).collect();
    FrameInput::Rgb8(Rgb8Image { width: w, height: h, data })
}

fn request(cfg: &WorldFlyConfig, text: &str, seed: u64, steps: usize, frames: bool) -> PlanInput {
    PlanInput {
        instruction: Instruction::Text(text.into()),
        frames: vec![frame(cfg, 0), frame(cfg, 40), frame(cfg, 80)],
        denoising_steps: Some(steps),
        seed,
        return_future_frames: frames,
        odometry: None,
    }
}

fn vectors(o: &worldfly_model::PlanOutput) -> Vec<[f32; 8]> {
    o.actions.iter().map(|a| a.vector).collect()
}

fn max_diff(a: &[[f32; 8]], b: &[[f32; 8]]) -> f32 {
    a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn plan_shapes_determinism_and_batching() {
    let cfg = WorldFlyConfig::tiny();
    let model = WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 7).unwrap();
    let a = request(&cfg, "fly forward along the street and turn left", 1, 10, true);
    let b = request(&cfg, "go up above the red building then move right at the park and stop", 2, 10, false);

    let t = std::time::Instant::now();
    let single = model.plan(std::slice::from_ref(&a)).unwrap();
    eprintln!("tiny plan, 10 steps, batch 1: {:?} ({:?})", t.elapsed(), single[0].timings);
    let o = &single[0];
    assert_eq!(o.actions.len(), cfg.chunk_length);
    assert_eq!(o.invalid_actions, o.actions.iter().filter(|x| !x.decoded.valid).count());
    assert_eq!(o.denoising_steps, 10);
    let frames = o.future_frames.as_ref().unwrap();
    assert_eq!(frames.len(), cfg.chunk_length);
    for f in frames {
        assert_eq!((f.width, f.height, f.data.len()), (cfg.image_width, cfg.image_height, 3 * cfg.image_width * cfg.image_height));
    }
    assert!(!o.instruction_truncated);
    assert!(o.instruction_tokens >= 2);

    // Same seed, same answer; another seed, another answer.
    let again = model.plan(std::slice::from_ref(&a)).unwrap();
    assert_eq!(vectors(&again[0]), vectors(o));
    assert_eq!(again[0].future_frames, o.future_frames);
    let mut other = a.clone();
    other.seed = 99;
    assert_ne!(vectors(&model.plan(&[other]).unwrap()[0]), vectors(o));

    // A batch gives each request what it gets alone (up to float rounding),
    // whatever the other request's instruction length or step count.
    let c = request(&cfg, "stop", 3, 5, false);
    let batch = model.plan(&[a.clone(), b.clone(), c.clone()]).unwrap();
    let alone_b = model.plan(std::slice::from_ref(&b)).unwrap();
    let alone_c = model.plan(std::slice::from_ref(&c)).unwrap();
    assert!(max_diff(&vectors(&batch[0]), &vectors(o)) < 1e-4);
    assert!(max_diff(&vectors(&batch[1]), &vectors(&alone_b[0])) < 1e-4);
    assert!(max_diff(&vectors(&batch[2]), &vectors(&alone_c[0])) < 1e-4);
    assert_eq!(batch[2].denoising_steps, 5);
    assert!(batch[1].future_frames.is_none());

    // Precomputed instruction embedding and frame latents give the same plan.
    let text = model.encode_instruction("fly forward along the street and turn left").unwrap();
    let history = model.encode_frames(&a.frames).unwrap();
    let prepared = PreparedPlan { text, history, denoising_steps: Some(10), seed: 1, return_future_frames: false, odometry: None };
    let p = model.plan_with(std::slice::from_ref(&prepared)).unwrap();
    assert_eq!(vectors(&p[0]), vectors(o));
    // An embedding whose token count disagrees with its rows is refused, not a panic.
    let mut bad = prepared.clone();
    bad.text.tokens += 3;
    let err = model.plan_with(&[bad]).unwrap_err();
    assert!(matches!(err, worldfly_model::ModelError::Input { field: "instruction", .. }), "{err}");
}

#[test]
fn long_instructions_are_truncated_and_bad_inputs_are_named() {
    let cfg = WorldFlyConfig::tiny();
    let model = WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 3).unwrap();
    let long = "fly forward along the street ".repeat(40);
    let o = model.plan(&[request(&cfg, &long, 1, 2, false)]).unwrap();
    assert!(o[0].instruction_truncated);
    assert_eq!(o[0].instruction_tokens, cfg.max_instruction_tokens);

    let mut r = request(&cfg, "go", 1, 2, false);
    r.frames.pop();
    let err = model.plan(&[r]).unwrap_err().to_string();
    assert!(err.contains("frames"), "{err}");
    let mut r = request(&cfg, "go", 1, 2, false);
    r.frames[0] = FrameInput::Rgb8(Rgb8Image { width: 5, height: 5, data: vec![0; 75] });
    assert!(model.plan(&[r]).unwrap_err().to_string().contains("frames"));
    let r = request(&cfg, "go", 1, 0, false);
    assert!(model.plan(&[r]).unwrap_err().to_string().contains("denoising_steps"));
    let r = request(&cfg, "   ", 1, 2, false);
    assert!(model.plan(&[r]).unwrap_err().to_string().contains("instruction"));
}

#[test]
fn an_odometry_conditioned_model_needs_odometry_and_plans_by_it() {
    let cfg = WorldFlyConfig { odometry_conditioning: true, ..WorldFlyConfig::tiny() };
    let model = WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 7).unwrap();
    let r = request(&cfg, "fly forward for about 60 meters and stop", 1, 4, false);
    let err = model.plan(std::slice::from_ref(&r)).unwrap_err();
    assert!(matches!(err, worldfly_model::ModelError::Input { field: "odometry", .. }), "{err}");
    let with = |distance_m: f32| PlanInput { odometry: Some(Odometry { distance_m, turned_deg: 90.0, leg_distance_m: None }), ..r.clone() };
    // Values the server would refuse are refused by the library too.
    for bad in [f32::NAN, -1.0, f32::INFINITY] {
        let err = model.plan(&[with(bad)]).unwrap_err();
        assert!(err.to_string().contains("odometry.distance_m"), "{bad}: {err}");
    }
    let (near, far) = (model.plan(&[with(10.0)]).unwrap(), model.plan(&[with(150.0)]).unwrap());
    assert!(max_diff(&vectors(&near[0]), &vectors(&far[0])) > 1e-5);
    // In a batch each request keeps its own odometry.
    let both = model.plan(&[with(10.0), with(150.0)]).unwrap();
    assert!(max_diff(&vectors(&both[0]), &vectors(&near[0])) < 1e-4);
    assert!(max_diff(&vectors(&both[1]), &vectors(&far[0])) < 1e-4);
    // A model without the option ignores it.
    let plain = WorldFly::random_init(WorldFlyConfig::tiny(), tokenizer(), &Device::Cpu, 7).unwrap();
    assert_eq!(vectors(&plain.plan(&[with(10.0)]).unwrap()[0]), vectors(&plain.plan(&[r]).unwrap()[0]));
}

#[test]
fn a_leg_odometry_model_needs_the_leg_distance_and_plans_by_it() {
    let cfg = WorldFlyConfig { odometry_conditioning: true, odometry_leg: true, ..WorldFlyConfig::tiny() };
    let model = WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 7).unwrap();
    let r = request(&cfg, "fly forward for about 60 meters, turn left and stop", 1, 4, false);
    let with = |leg_distance_m: Option<f32>| PlanInput { odometry: Some(Odometry { distance_m: 150.0, turned_deg: 90.0, leg_distance_m }), ..r.clone() };
    let err = model.plan(&[with(None)]).unwrap_err();
    assert!(matches!(err, worldfly_model::ModelError::Input { field: "odometry.leg_distance_m", .. }), "{err}");
    // Same path and yaw, another leg: another plan.
    let (start, along) = (model.plan(&[with(Some(0.0))]).unwrap(), model.plan(&[with(Some(60.0))]).unwrap());
    assert!(max_diff(&vectors(&start[0]), &vectors(&along[0])) > 1e-5);
    // The first layer reads three sinusoid blocks, and the option is checked.
    let params = |c: &WorldFlyConfig| c.dual_branch().action_params();
    assert!(params(&cfg) > params(&WorldFlyConfig { odometry_leg: false, ..cfg.clone() }));
    let err = WorldFlyConfig { odometry_conditioning: false, ..cfg }.validate().unwrap_err();
    assert!(err.to_string().contains("odometry_leg"), "{err}");
}

/// A config that still builds but describes another model than the weights
/// (WorldFly weights under `"variant": "no-coupling"`, or with fewer layers)
/// is refused naming the weights file, instead of dropping tensors silently.
#[test]
fn weights_the_config_does_not_use_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = WorldFlyConfig::tiny();
    WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 3).unwrap().save(dir.path()).unwrap();
    WorldFly::load(dir.path(), &Device::Cpu).unwrap();
    let config = dir.path().join("config.json");
    let original = std::fs::read_to_string(&config).unwrap();
    for other in [cfg.clone().with_variant(Variant::NoCoupling), cfg.clone().with_variant(Variant::ActionOnly)] {
        std::fs::write(&config, serde_json::to_string(&other).unwrap()).unwrap();
        let err = WorldFly::load(dir.path(), &Device::Cpu).err().expect("a mismatched config must not load").to_string();
        assert!(err.contains("model.safetensors") && err.contains("not part of the model"), "{}: {err}", other.variant);
    }
    std::fs::write(&config, original).unwrap();
    WorldFly::load(dir.path(), &Device::Cpu).unwrap();
}

/// A tensor stored in both weight files is refused, naming both: candle's
/// multi-file loader would keep either copy silently.
#[test]
fn a_tensor_stored_in_both_weight_files_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    WorldFly::random_init(WorldFlyConfig::tiny(), tokenizer(), &Device::Cpu, 3).unwrap().save(dir.path()).unwrap();
    let (model_file, vae_file) = (dir.path().join("model.safetensors"), dir.path().join("vae.safetensors"));
    let model_tensors = candle_core::safetensors::load(&model_file, &Device::Cpu).unwrap();
    let mut vae_tensors =
        if vae_file.is_file() { candle_core::safetensors::load(&vae_file, &Device::Cpu).unwrap() } else { Default::default() };
    let (name, tensor) = model_tensors.iter().min_by_key(|(n, _)| n.as_str()).map(|(n, t)| (n.clone(), t.clone())).unwrap();
    vae_tensors.insert(name.clone(), tensor);
    candle_core::safetensors::save(&vae_tensors, &vae_file).unwrap();
    let err = WorldFly::load(dir.path(), &Device::Cpu).err().expect("a tensor stored twice must not load").to_string();
    assert!(err.contains(&name) && err.contains("vae.safetensors") && err.contains("model.safetensors"), "{err}");
    assert!(err.contains("also stored"), "{err}");
}

#[test]
fn save_then_load_gives_identical_plans_for_every_variant() {
    for variant in [Variant::WorldFly, Variant::NoCoupling, Variant::ActionOnly] {
        let cfg = WorldFlyConfig::tiny().with_variant(variant);
        let model = WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 11).unwrap();
        let dir = tempfile::tempdir().unwrap();
        model.save(dir.path()).unwrap();
        let sha = worldfly_model::model_sha256(dir.path()).unwrap();
        assert_eq!(sha, worldfly_model::model_sha256(dir.path()).unwrap());
        let loaded = WorldFly::load(dir.path(), &Device::Cpu).unwrap();
        assert_eq!(loaded.config(), model.config());
        let r = request(&cfg, "turn right at the crossing", 5, 4, true);
        let (x, y) = (model.plan(std::slice::from_ref(&r)).unwrap(), loaded.plan(&[r]).unwrap());
        // The loaded model runs its frozen weights through contiguous
        // transposed copies (another gemm summation order): equal to 1e-5.
        assert!(max_diff(&vectors(&x[0]), &vectors(&y[0])) < 1e-5, "{variant}");
        if let (Some(fx), Some(fy)) = (&x[0].future_frames, &y[0].future_frames) {
            for (a, b) in fx.iter().zip(fy) {
                assert!(a.data.iter().zip(&b.data).all(|(p, q)| p.abs_diff(*q) <= 1), "{variant}");
            }
        }
        // Two loads of the same directory are bit-identical.
        let loaded2 = WorldFly::load(dir.path(), &Device::Cpu).unwrap();
        let z = loaded2.plan(&[request(&cfg, "turn right at the crossing", 5, 4, true)]).unwrap();
        assert_eq!(vectors(&z[0]), vectors(&y[0]), "{variant}");
        assert_eq!(z[0].future_frames, y[0].future_frames, "{variant}");
        assert_eq!(x[0].future_frames.is_some(), variant.has_world_branch());
        // Random init is deterministic in its seed.
        let again = WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 11).unwrap();
        let dir2 = tempfile::tempdir().unwrap();
        again.save(dir2.path()).unwrap();
        assert_eq!(worldfly_model::model_sha256(dir2.path()).unwrap(), sha, "{variant}");
    }
}

#[test]
fn action_noise_scale_zero_makes_actions_seed_independent() {
    // action-only: the world noise (never scaled) cannot leak into the actions.
    let mut cfg = WorldFlyConfig::tiny().with_variant(Variant::ActionOnly);
    let text = "fly forward along the street and turn left";
    let seeded = WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 7).unwrap();
    let a = seeded.plan(&[request(&cfg, text, 1, 6, false)]).unwrap();
    let b = seeded.plan(&[request(&cfg, text, 2, 6, false)]).unwrap();
    assert!(max_diff(&vectors(&a[0]), &vectors(&b[0])) > 1e-4, "seeds must matter at scale 1");

    cfg.action_noise_scale = 0.0;
    let zero = WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 7).unwrap();
    let a = zero.plan(&[request(&cfg, text, 1, 6, false)]).unwrap();
    let b = zero.plan(&[request(&cfg, text, 2, 6, false)]).unwrap();
    assert_eq!(max_diff(&vectors(&a[0]), &vectors(&b[0])), 0.0);

    cfg.action_noise_scale = -1.0;
    let err = cfg.validate().unwrap_err().to_string();
    assert!(err.contains("action_noise_scale"), "{err}");
}

/// A model directory is written whole or not at all: a save that fails
/// half-way (here at the weights, after the config and the tokenizer) leaves
/// neither the directory nor its temporary sibling behind, and a directory
/// that already holds something is refused by name, not overwritten.
#[test]
fn a_model_directory_appears_whole_or_not_at_all() {
    let parent = tempfile::tempdir().unwrap();
    let dir = parent.path().join("model");
    let cfg = WorldFlyConfig::tiny();
    let clash = candle_nn::VarMap::new();
    clash.get((2,), "text.shared", candle_nn::Init::Const(0.0), candle_core::DType::F32, &Device::Cpu).unwrap();
    let twice = [&clash, &clash];
    let err = worldfly_model::save_model_dir(&dir, &cfg, &tokenizer(), &twice).err().expect("a name in two VarMaps must fail");
    assert!(err.to_string().contains("two VarMaps"), "{err}");
    let left: Vec<_> = std::fs::read_dir(parent.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.is_empty(), "a failed save left {left:?}");

    WorldFly::random_init(cfg.clone(), tokenizer(), &Device::Cpu, 3).unwrap().save(&dir).unwrap();
    let left: Vec<_> = std::fs::read_dir(parent.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left, vec![std::ffi::OsString::from("model")], "only the model directory, no temporary");
    let sha = worldfly_model::model_sha256(&dir).unwrap();
    let err = WorldFly::random_init(cfg, tokenizer(), &Device::Cpu, 4).unwrap().save(&dir).err().expect("a full directory is refused");
    assert!(err.to_string().contains("not empty") && err.to_string().contains("model"), "{err}");
    assert_eq!(worldfly_model::model_sha256(&dir).unwrap(), sha, "the refused save changed nothing");
    WorldFly::load(&dir, &Device::Cpu).unwrap();
}
