//! A WorldFly model whose frame codec is the LTX-Video VAE (the `paper`
//! preset's codec) plans end to end: random init, save, load as the server
//! does, encode history frames, denoise, decode imagined frames. Uses the
//! tiny 0.9.1 layout of the parity fixture (64x64 frames, 16 x 2 x 2 latents)
//! so it runs in a second; `worldfly-model init --preset paper-reduced` +
//! `plan-once` run the same path at the real widths (see the README).

use candle_core::Device;
use worldfly_model::codec::{LtxVaeConfig, LTX_VAE_NAME};
use worldfly_model::text::InstructionTokenizer;
use worldfly_model::{CodecConfig, FrameInput, Instruction, PlanInput, Rgb8Image, WorldFly, WorldFlyConfig};

fn tiny_ltx_config() -> WorldFlyConfig {
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ltx_vae_tiny/v0_9_1");
    let vae: LtxVaeConfig = serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let mut cfg = WorldFlyConfig::tiny();
    cfg.image_height = 64;
    cfg.image_width = 64;
    cfg.latent_channels = vae.latent_channels;
    cfg.latent_height = 2;
    cfg.latent_width = 2;
    cfg.patch_size = 1;
    cfg.codec = CodecConfig::LtxVideo(vae);
    cfg
}

#[test]
fn ltx_codec_model_saves_loads_and_plans_with_imagined_frames() {
    let cfg = tiny_ltx_config();
    cfg.validate().unwrap();
    let corpus: Vec<String> = ["fly forward along the street", "turn left at the tall tower and stop"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let tokenizer = InstructionTokenizer::train(&corpus, 60, 0).unwrap();
    let dir = tempfile::tempdir().unwrap();
    WorldFly::random_init(cfg.clone(), tokenizer, &Device::Cpu, 3).unwrap().save(dir.path()).unwrap();
    let model = WorldFly::load(dir.path(), &Device::Cpu).unwrap();
    assert_eq!(model.codec().name(), LTX_VAE_NAME);
    assert_eq!(model.codec().latent_shape(), (16, 2, 2));

    let frame = |s: u8| {
        FrameInput::Rgb8(Rgb8Image { width: 64, height: 64, data: (0..64 * 64 * 3).map(|i| ((i * 7) as u8).wrapping_add(s)).collect() })
    };
    let input = PlanInput {
        instruction: Instruction::Text("fly forward along the street".into()),
        frames: vec![frame(0), frame(40), frame(80)],
        denoising_steps: Some(3),
        seed: 1,
        return_future_frames: true,
        odometry: None,
    };
    let a = model.plan(std::slice::from_ref(&input)).unwrap().pop().unwrap();
    let frames = a.future_frames.as_ref().unwrap();
    assert_eq!(frames.len(), cfg.chunk_length);
    assert!(frames.iter().all(|f| f.width == 64 && f.height == 64 && f.data.len() == 64 * 64 * 3));
    // Deterministic, noise injection included.
    let b = model.plan(std::slice::from_ref(&input)).unwrap().pop().unwrap();
    assert_eq!(a.future_frames.unwrap()[0].data, b.future_frames.unwrap()[0].data);

    // Latents of a frame do not depend on the batch it is encoded in.
    let one = model.encode_frames(&input.frames[..1]).unwrap();
    let three = model.encode_frames(&input.frames).unwrap();
    let d = (&one[0].0 - &three[0].0).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(d < 1e-5, "batch-dependent latents: {d}");
}

#[test]
fn imported_diffusers_vae_runs_inside_the_model_with_parity() {
    use worldfly_model::codec::{import_diffusers_vae, LtxVideoVae};
    let fixture = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ltx_vae_tiny/v0_9_1");
    let cfg = tiny_ltx_config();
    let corpus: Vec<String> = ["fly forward along the street", "turn left and stop"].iter().map(|s| s.to_string()).collect();
    let tokenizer = InstructionTokenizer::train(&corpus, 60, 0).unwrap();
    let dir = tempfile::tempdir().unwrap();
    WorldFly::random_init(cfg, tokenizer, &Device::Cpu, 5).unwrap().save(dir.path()).unwrap();
    import_diffusers_vae(&fixture, dir.path()).unwrap();
    assert!(dir.path().join("vae.safetensors").is_file());
    let model = WorldFly::load(dir.path(), &Device::Cpu).unwrap();

    let reference = LtxVideoVae::from_diffusers_dir(&fixture, (64, 64), &Device::Cpu).unwrap();
    let exp = candle_core::safetensors::load(fixture.join("expected.safetensors"), &Device::Cpu).unwrap();
    let frames: Vec<FrameInput> = (0..3).map(|i| FrameInput::Tensor(exp["images"].get(i).unwrap())).collect();
    let z = model.encode_frames(&frames).unwrap();
    let z = candle_core::Tensor::stack(&z.iter().map(|l| l.0.clone()).collect::<Vec<_>>(), 0).unwrap();
    let want = reference.normalise(&exp["latent_mean"]).unwrap();
    let err = (&z - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(err < 1e-4, "imported VAE latents differ from diffusers' by {err}");
    let decoded = model.codec().decode(&z).unwrap();
    let want = ((&exp["recon"] + 1.0).unwrap() * 0.5).unwrap().clamp(0f32, 1f32).unwrap();
    let err = (&decoded - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(err < 1e-4, "imported VAE reconstructions differ from diffusers' by {err}");

    // A checkpoint of another geometry is refused, naming the config at fault.
    let other = fixture.parent().unwrap().join("v0_9_0");
    let mut bad = serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(other.join("config.json")).unwrap()).unwrap();
    bad["latent_channels"] = serde_json::json!(8);
    let bad_dir = tempfile::tempdir().unwrap();
    std::fs::write(bad_dir.path().join("config.json"), bad.to_string()).unwrap();
    let err = import_diffusers_vae(bad_dir.path(), dir.path()).unwrap_err().to_string();
    assert!(err.contains("config.json") && err.contains("latent"), "{err}");
}
