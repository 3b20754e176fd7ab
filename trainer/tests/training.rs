//! End-to-end tests of the trainer on the tiny preset (seconds each).

mod common;

use std::path::Path;

use candle_core::Device;
use worldfly_model::flow::ActionPrediction;
use worldfly_model::plan::{FrameInput, Instruction, PlanInput, Rgb8Image, WorldFly};
use worldfly_model::transformer::Variant;
use worldfly_trainer::pipeline::{self, RunConfig};
use worldfly_trainer::report::{read_log, LogEntry};
use worldfly_trainer::TrainerError;

#[test]
fn short_run_lowers_the_loss_and_writes_a_complete_model_dir() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 6, 8);
    let val = tmp.path().join("val");
    common::make_dataset(&val, 2, 6);
    let mut rc = common::tiny_run(&data, tmp.path(), 40);
    rc.vae_steps = 10;
    rc.val_easy = Some(val.clone());
    let summary = pipeline::run(&rc, &Device::Cpu).expect("training run");
    assert!(!summary.halted);
    let log = read_log(&rc.work_dir.join("training_log.jsonl")).expect("log");
    assert_eq!(log.len(), 40);
    let mean = |xs: &[worldfly_trainer::report::LogEntry]| xs.iter().map(|e| e.loss).sum::<f64>() / xs.len() as f64;
    let (first, last) = (mean(&log[..8]), mean(&log[log.len() - 8..]));
    assert!(last < 0.7 * first, "loss did not fall enough: first 8 steps {first:.4}, last 8 steps {last:.4}");
    let out = summary.model_dir.expect("model dir");
    for f in ["config.json", "model.safetensors", "vae.safetensors", "tokenizer.json", "training_log.jsonl", "loss_curve.png", "validation.json"] {
        assert!(out.join(f).is_file(), "{f} missing from the model directory");
    }
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("validation.json")).expect("read")).expect("json");
    let easy = &v["sets"]["test-easy"];
    assert!(easy["flow_loss"].as_f64().is_some_and(f64::is_finite), "{v}");
    assert!(easy["action_accuracy_first"].as_f64().is_some(), "{v}");
    // The per-primitive table accounts for every sample exactly once.
    let by_expert = easy["first_action_by_expert"].as_object().expect("first_action_by_expert");
    let tallied: u64 = by_expert.values().map(|row| row["samples"].as_u64().expect("samples")).sum();
    assert_eq!(tallied, easy["samples"].as_u64().expect("samples"), "{v}");
    for row in by_expert.values() {
        let decoded: u64 = row["decoded"].as_object().expect("decoded").values().map(|c| c.as_u64().expect("count")).sum();
        assert_eq!(decoded, row["samples"].as_u64().unwrap(), "{row}");
    }
    assert!(easy["imagined_psnr_db"].as_f64().is_some_and(|p| p > 0.0), "{v}");
    assert!(v["sets"]["train-holdout"]["flow_loss"].as_f64().is_some(), "{v}");
    assert!(v["vae"]["reconstruction_psnr_db"].as_f64().is_some(), "{v}");
    // trainer.json says this run made the tokenizer and the VAE it shipped.
    let record: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("trainer.json")).expect("read")).expect("json");
    let stages = &record["stages"];
    assert_eq!((stages["tokenizer_trained_by_this_run"].as_bool(), stages["vae_fitted_by_this_run"].as_bool()), (Some(true), Some(true)), "{record}");
    let sha = |f: &str| worldfly_trainer::atomic::sha256_file(&out.join(f)).expect("sha");
    assert_eq!(stages["vae_sha256"], sha("vae.safetensors").as_str());
    assert_eq!(stages["tokenizer_sha256"], sha("tokenizer.json").as_str());
    // The loss curve is a real PNG.
    let img = image::open(out.join("loss_curve.png")).expect("png");
    assert_eq!((img.width(), img.height()), (960, 600));
    // The server's loader reads the directory and plans with it.
    let model = WorldFly::load(&out, &Device::Cpu).expect("WorldFly::load of the trained directory");
    let (h, w) = (model.config().image_height, model.config().image_width);
    let frame = FrameInput::Rgb8(Rgb8Image { width: w, height: h, data: vec![128; 3 * w * h] });
    let plans = model
        .plan(&[PlanInput {
            instruction: Instruction::Text("fly forward along the street".into()),
            frames: vec![frame.clone(), frame.clone(), frame],
            denoising_steps: Some(4),
            seed: 1,
            return_future_frames: true,
            odometry: None,
        }])
        .expect("plan");
    assert_eq!(plans[0].actions.len(), 4);
    assert_eq!(plans[0].future_frames.as_ref().map(|f| f.len()), Some(4));
    // Rerunning the same command is a no-op: the model directory is complete,
    // and settings that only say how the run is shown or kept do not count.
    let weights_before = std::fs::read(out.join("model.safetensors")).expect("weights");
    let again = pipeline::run(&rc, &Device::Cpu).expect("rerun");
    assert_eq!(again.model_dir.as_deref(), Some(out.as_path()));
    let mut shown_otherwise = rc.clone();
    shown_otherwise.log_every = 5;
    shown_otherwise.keep_checkpoints = 9;
    shown_otherwise.resume = true;
    pipeline::run(&shown_otherwise, &Device::Cpu).expect("rerun with other logging");
    // A run with other settings is refused by name, not taken for done.
    let refused = |change: &dyn Fn(&mut RunConfig), expect: &str| {
        let mut other = rc.clone();
        change(&mut other);
        let err = pipeline::run(&other, &Device::Cpu).expect_err("an --out of other settings must be refused");
        assert!(matches!(err, TrainerError::Config { field: "out", .. }) && err.to_string().contains(expect), "{err}");
    };
    refused(&|r| r.seed = 8, "seed: recorded 7, this run 8");
    refused(&|r| r.steps = 41, "steps: recorded 40, this run 41");
    refused(&|r| r.init_from = Some(tmp.path().join("elsewhere")), "init_from: recorded null");
    refused(
        &|r| {
            r.export_checkpoint = true;
            r.resume = true;
        },
        "an export writes a new one",
    );
    std::fs::remove_file(out.join("trainer.json")).expect("rm trainer.json");
    refused(&|_| {}, "no trainer.json");
    assert_eq!(std::fs::read(out.join("model.safetensors")).expect("weights"), weights_before, "a refused run touched the model");
}

#[test]
fn kill_and_resume_reproduces_the_uninterrupted_run() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 4, 6);

    // Uninterrupted reference: 12 steps, checkpoints every 5.
    let ref_root = tmp.path().join("ref");
    let mut reference = common::tiny_run(&data, &ref_root, 12);
    reference.vae_steps = 4;
    pipeline::run(&reference, &Device::Cpu).expect("reference run");
    let ref_log = read_log(&reference.work_dir.join("training_log.jsonl")).expect("log");

    // Interrupted: same stages (copied, so they are skipped), killed after
    // 8 updates (last checkpoint at 5), then resumed.
    let run_root = tmp.path().join("run");
    let mut rc = common::tiny_run(&data, &run_root, 12);
    rc.vae_steps = 4;
    common::copy_stages(&reference.work_dir, &rc.work_dir);
    rc.halt_after_step = Some(8);
    let halted = pipeline::run(&rc, &Device::Cpu).expect("halted run");
    assert!(halted.halted && halted.step == 8 && halted.model_dir.is_none());
    assert!(!rc.out.exists(), "no model directory after a kill");
    assert_eq!(read_log(&rc.work_dir.join("training_log.jsonl")).expect("log").len(), 8);

    // Without --resume the existing checkpoints are not silently overwritten.
    rc.halt_after_step = None;
    let refused = pipeline::run(&rc, &Device::Cpu);
    assert!(matches!(refused, Err(TrainerError::Run(ref m)) if m.contains("--resume")), "{refused:?}");

    // A different schedule is refused on resume.
    rc.resume = true;
    let mut other = rc.clone();
    other.lr *= 2.0;
    assert!(matches!(pipeline::run(&other, &Device::Cpu), Err(TrainerError::Config { .. })));

    let resumed = pipeline::run(&rc, &Device::Cpu).expect("resumed run");
    assert_eq!(resumed.step, 12);
    let log = read_log(&rc.work_dir.join("training_log.jsonl")).expect("log");
    assert_eq!(log.len(), ref_log.len(), "step count");
    for (a, b) in log.iter().zip(&ref_log) {
        assert_eq!(a.step, b.step);
        assert_eq!(a.lr, b.lr, "schedule differs at step {}", a.step);
        assert_eq!(a.loss, b.loss, "loss differs at step {}", a.step);
        assert_eq!(a.grad_norm, b.grad_norm, "grad norm differs at step {}", a.step);
    }
    // The resumed model equals the uninterrupted one bit for bit.
    assert_eq!(max_weight_difference(&rc.out.join("model.safetensors"), &reference.out.join("model.safetensors")), 0.0, "the resumed weights differ");
}

#[test]
fn truncated_checkpoint_is_refused_with_a_clear_error() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let mut rc = common::tiny_run(&data, tmp.path(), 10);
    rc.vae_steps = 2;
    rc.halt_after_step = Some(6);
    pipeline::run(&rc, &Device::Cpu).expect("run");
    let ckpt = rc.work_dir.join("checkpoints").join("step-00000005");
    let weights = ckpt.join("model.safetensors");
    let len = std::fs::metadata(&weights).expect("meta").len();
    let f = std::fs::OpenOptions::new().write(true).open(&weights).expect("open");
    f.set_len(len / 2).expect("truncate");
    rc.halt_after_step = None;
    rc.resume = true;
    let err = pipeline::run(&rc, &Device::Cpu).expect_err("a truncated checkpoint must be refused");
    let msg = err.to_string();
    assert!(matches!(err, TrainerError::CorruptCheckpoint { .. }), "{msg}");
    assert!(msg.contains("model.safetensors") && msg.contains("truncated"), "{msg}");
    assert!(!rc.out.exists());
}

#[test]
fn lambda_action_weights_the_loss_and_is_checked_on_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);

    // A bad weight is refused, naming the field, before any stage runs.
    refused_before_any_stage(tmp.path(), &data, |bad| bad.lambda_action = Some(-1.0), "lambda_action");

    let mut rc = common::tiny_run(&data, tmp.path(), 8);
    rc.vae_steps = 2;
    rc.lambda_action = Some(3.0);
    rc.halt_after_step = Some(6);
    pipeline::run(&rc, &Device::Cpu).expect("halted run");
    // The logged total is L_W + 3 L_A.
    for e in read_log(&rc.work_dir.join("training_log.jsonl")).expect("log") {
        let world = e.loss_world.expect("worldfly logs L_W");
        let expect = world + 3.0 * e.loss_action;
        assert!((e.loss - expect).abs() <= 1e-4 * expect.abs().max(1.0), "step {}: {} vs {expect}", e.step, e.loss);
    }

    // Resuming with the preset's weight would change the objective mid-run.
    let cfg = refused_with_other_setting_then_finished(&rc, |o| o.lambda_action = None, "--lambda-action 3");
    assert_eq!(cfg["lambda_action"], 3.0);
}

/// Every setting that needs no stage output is judged before the first
/// stage: a bad one found later cost the tokenizer, the VAE fit and the
/// latent cache (or, for --out, the whole run).
#[test]
fn bad_settings_are_refused_before_any_stage() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let t = tmp.path();
    refused_before_any_stage(t, &data, |r| r.steps = 0, "steps");
    refused_before_any_stage(t, &data, |r| r.lr = 0.0, "lr");
    refused_before_any_stage(t, &data, |r| r.warmup_steps = r.steps + 1, "warmup_steps");
    refused_before_any_stage(t, &data, |r| r.batch_size = 0, "batch_size");
    refused_before_any_stage(t, &data, |r| r.vae_steps = 0, "vae_steps");
    refused_before_any_stage(t, &data, |r| r.vae_batch_size = 0, "vae_batch_size");
    refused_before_any_stage(t, &data, |r| r.vae_lr = -1e-3, "vae_lr");
    refused_before_any_stage(t, &data, |r| r.weight_decay = f64::NAN, "weight_decay");
    refused_before_any_stage(t, &data, |r| r.clip_norm = -1.0, "clip_norm");
    refused_before_any_stage(t, &data, |r| r.holdout_fraction = 5.0, "holdout_fraction");
    refused_before_any_stage(t, &data, |r| r.out = r.work_dir.clone(), "is the work directory too");
    // An existing --out that is no model directory (the final rename would refuse it after training).
    refused_before_any_stage(t, &data, |r| std::fs::create_dir_all(&r.out).expect("mkdir out"), "holds no model directory");
}

/// A `vae/` without its weights is refused at once, not fitted into for
/// minutes and then refused by the directory write.
#[test]
fn a_vae_dir_without_weights_is_refused_before_fitting() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let rc = common::tiny_run(&data, tmp.path(), 4);
    std::fs::create_dir_all(rc.work_dir.join("vae")).expect("mkdir vae");
    let err = pipeline::run(&rc, &Device::Cpu).expect_err("an empty vae/ must be refused");
    assert!(matches!(err, TrainerError::Artefact { .. }) && err.to_string().contains("vae.safetensors"), "{err}");
    assert!(!rc.work_dir.join("latents").exists(), "no stage after (b) ran");
}

/// Clipping, weight decay and the holdout shape every update after the
/// checkpoint too, so a resume with others is refused.
#[test]
fn clip_norm_weight_decay_and_holdout_are_checked_on_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let mut rc = common::tiny_run(&data, tmp.path(), 8);
    rc.vae_steps = 2;
    rc.halt_after_step = Some(6);
    pipeline::run(&rc, &Device::Cpu).expect("halted run");
    let mut resume = rc.clone();
    resume.halt_after_step = None;
    resume.resume = true;
    for (change, expect) in [
        (&(|r: &mut RunConfig| r.weight_decay = 0.1) as &dyn Fn(&mut RunConfig), "--weight-decay 0.01"),
        (&|r: &mut RunConfig| r.holdout_fraction = 0.4, "--holdout-fraction 0.2"),
    ] {
        let mut other = resume.clone();
        change(&mut other);
        let err = pipeline::run(&other, &Device::Cpu).expect_err("another setting must be refused on resume");
        assert!(matches!(err, TrainerError::Config { .. }) && err.to_string().contains(expect), "{err}");
    }
    refused_with_other_setting_then_finished(&rc, |o| o.clip_norm = 0.5, "--clip-norm 1");
}

/// The first loss a run reports is step 1's, whether it ran through or was
/// killed and resumed, also when steps are logged every few; and an export
/// of a checkpoint with no log line is refused before validation.
#[test]
fn first_loss_is_the_same_after_a_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let mut reference = common::tiny_run(&data, &tmp.path().join("ref"), 12);
    reference.vae_steps = 2;
    reference.log_every = 5;
    let whole = pipeline::run(&reference, &Device::Cpu).expect("reference run");
    let mut rc = common::tiny_run(&data, &tmp.path().join("run"), 12);
    rc.vae_steps = 2;
    rc.log_every = 5;
    common::copy_stages(&reference.work_dir, &rc.work_dir);
    rc.halt_after_step = Some(8);
    pipeline::run(&rc, &Device::Cpu).expect("halted run");
    rc.halt_after_step = None;
    rc.resume = true;
    let resumed = pipeline::run(&rc, &Device::Cpu).expect("resumed run");
    assert!(whole.first_loss.is_some());
    assert_eq!(resumed.first_loss, whole.first_loss);
    // Its stages were copied in, and trainer.json says so.
    let record: serde_json::Value = serde_json::from_slice(&std::fs::read(rc.out.join("trainer.json")).expect("read")).expect("json");
    assert_eq!(record["stages"]["tokenizer_trained_by_this_run"], false, "{record}");
    assert_eq!(record["stages"]["vae_fitted_by_this_run"], false, "{record}");
    let steps: Vec<u64> = read_log(&rc.work_dir.join("training_log.jsonl")).expect("log").iter().map(|e| e.step).collect();
    assert_eq!(steps, [1, 5, 10, 12]);

    std::fs::remove_file(rc.work_dir.join("training_log.jsonl")).expect("rm log");
    let mut export = rc.clone();
    export.export_checkpoint = true;
    export.out = tmp.path().join("export");
    let err = pipeline::run(&export, &Device::Cpu).expect_err("nothing logged to plot");
    assert!(err.to_string().contains("training_log.jsonl"), "{err}");
    assert!(!export.out.exists());
}

/// A run with `bad` applied is refused, its error naming `field`, before
/// any stage builds anything.
fn refused_before_any_stage(tmp: &Path, data: &Path, bad: impl Fn(&mut RunConfig), field: &str) {
    let mut rc = common::tiny_run(data, &tmp.join("bad"), 4);
    bad(&mut rc);
    let err = pipeline::run(&rc, &Device::Cpu).expect_err("the setting must be refused");
    assert!(err.to_string().contains(field), "{err}");
    assert!(!rc.work_dir.exists(), "nothing is built for a refused run");
}

/// The tiny run's first update with the defaults, and the same run (same
/// stages, seed and batches) with `change` applied, halted after 6 of 8
/// steps: the first log lines of both, and the changed run's config.
fn first_update_with_and_without(tmp: &Path, data: &Path, change: impl Fn(&mut RunConfig)) -> (LogEntry, LogEntry, RunConfig) {
    first_update_between(tmp, data, |_| {}, change)
}

/// [`first_update_with_and_without`] from a base run with `base_change` applied
/// (to both runs) instead of the defaults.
fn first_update_between(tmp: &Path, data: &Path, base_change: impl Fn(&mut RunConfig), change: impl Fn(&mut RunConfig)) -> (LogEntry, LogEntry, RunConfig) {
    let mut base = common::tiny_run(data, &tmp.join("default"), 8);
    base_change(&mut base);
    base.vae_steps = 2;
    base.halt_after_step = Some(1);
    pipeline::run(&base, &Device::Cpu).expect("run with the defaults");
    let mut rc = common::tiny_run(data, &tmp.join("changed"), 8);
    common::copy_stages(&base.work_dir, &rc.work_dir);
    rc.vae_steps = 2;
    base_change(&mut rc);
    change(&mut rc);
    rc.halt_after_step = Some(6);
    pipeline::run(&rc, &Device::Cpu).expect("halted run with the setting changed");
    let first = |dir: &Path| read_log(&dir.join("training_log.jsonl")).expect("log")[0].clone();
    let (a, b) = (first(&base.work_dir), first(&rc.work_dir));
    assert_eq!((a.step, b.step), (1, 1));
    (a, b, rc)
}

/// Resumes the halted run `rc` once with `other` applied (which must be
/// refused as a config error containing `expect_in_error`), then as it was to
/// the end (8 steps); returns the finished model's config.json.
fn refused_with_other_setting_then_finished(rc: &RunConfig, other: impl Fn(&mut RunConfig), expect_in_error: &str) -> serde_json::Value {
    let mut rc = rc.clone();
    rc.halt_after_step = None;
    rc.resume = true;
    let mut changed = rc.clone();
    other(&mut changed);
    let err = pipeline::run(&changed, &Device::Cpu).expect_err("another setting must be refused on resume");
    assert!(matches!(err, TrainerError::Config { .. }) && err.to_string().contains(expect_in_error), "{err}");

    let done = pipeline::run(&rc, &Device::Cpu).expect("resumed run");
    assert_eq!(done.step, 8);
    serde_json::from_slice(&std::fs::read(rc.out.join("config.json")).expect("cfg")).expect("json")
}

#[test]
fn tau_beta_changes_the_noise_draw_and_is_checked_on_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);

    // A bad shape is refused, naming the field, before any stage runs.
    refused_before_any_stage(tmp.path(), &data, |bad| bad.tau_beta = Some(0.0), "tau_sampling");

    // The same seed, uniform and Beta(3, 1): same weights and batches at
    // step 1, so a different loss can only come from the tau draw.
    let (u, b, rc) = first_update_with_and_without(tmp.path(), &data, |rc| rc.tau_beta = Some(3.0));
    assert_ne!(u.loss, b.loss, "--tau-beta must change what tau the first update draws");

    // Resuming with uniform tau would change the objective mid-run.
    let cfg = refused_with_other_setting_then_finished(&rc, |o| o.tau_beta = None, "Beta");
    assert_eq!(cfg["tau_sampling"], serde_json::json!({"kind": "beta", "a": 3.0}));
}

#[test]
fn x0_action_prediction_changes_the_loss_and_is_checked_on_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);

    // Same seed, same tau and noise draws: only the action head's target
    // differs, so the first update's action loss must too.
    let (v, x, rc) = first_update_with_and_without(tmp.path(), &data, |rc| rc.action_prediction = Some(ActionPrediction::X0));
    assert_eq!(v.loss_world, x.loss_world, "the world branch's target is unchanged");
    assert_ne!(v.loss_action, x.loss_action, "--action-prediction x0 must change what the action head is trained on");

    // Resuming with the velocity head would change the objective mid-run;
    // the finished run (validation sampled through the x0 head) records it.
    let cfg = refused_with_other_setting_then_finished(&rc, |o| o.action_prediction = None, "--action-prediction x0");
    assert_eq!(cfg["action_prediction"], "x0");
    let model = WorldFly::load(&rc.out, &Device::Cpu).expect("WorldFly::load of the x0 directory");
    assert_eq!(model.config().action_prediction, ActionPrediction::X0, "the server's loader reads the head kind");
}

#[test]
fn pooled_text_adds_the_instruction_map_and_is_checked_on_resume() {
    global_conditioning_is_trained_recorded_and_checked("pooled_text", "text_pool", |rc, on| rc.pooled_text = on, |m| m.config().pooled_text);
}

#[test]
fn history_conditioning_adds_the_frames_map_and_is_checked_on_resume() {
    global_conditioning_is_trained_recorded_and_checked("history_conditioning", "history_pool", |rc, on| rc.history_conditioning = on, |m| {
        m.config().history_conditioning
    });
}

#[test]
fn odometry_conditioning_adds_the_odometry_mlp_and_is_checked_on_resume() {
    global_conditioning_is_trained_recorded_and_checked("odometry_conditioning", "odometry_fc1", |rc, on| rc.odometry_conditioning = on, |m| {
        m.config().odometry_conditioning
    });
}

#[test]
fn odometry_leg_adds_the_leg_feature_and_is_checked_on_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);

    // The leg distance is an odometry feature: alone it is refused by name.
    refused_before_any_stage(tmp.path(), &data, |bad| bad.odometry_leg = true, "odometry_leg");

    let odometry = |rc: &mut RunConfig| rc.odometry_conditioning = true;
    let (off, on, rc) = first_update_between(tmp.path(), &data, odometry, |rc| rc.odometry_leg = true);
    assert_ne!(off.loss_action, on.loss_action, "the leg distance must change what conditions the action expert");
    let cfg = refused_with_other_setting_then_finished(&rc, |o| o.odometry_leg = false, "--odometry-leg");
    assert_eq!((cfg["odometry_conditioning"].clone(), cfg["odometry_leg"].clone()), (serde_json::json!(true), serde_json::json!(true)));
    let model = WorldFly::load(&rc.out, &Device::Cpu).expect("WorldFly::load");
    let dual = model.config().dual_branch();
    assert!(dual.odometry_leg, "the server's loader reads odometry_leg");
    let tensors = candle_core::safetensors::load(rc.out.join("model.safetensors"), &Device::Cpu).expect("weights");
    let fc1 = &tensors["transformer.action.time.odometry_fc1.weight"];
    assert_eq!(fc1.dim(1).expect("dims"), 3 * dual.time_embed_dim, "three odometry features, one sinusoid block each");
}

/// A global adaLN conditioning switched on by `set(rc, true)` (config key and
/// CLI flag `field`, weights `transformer.{world,action}.time.{weights}`)
/// changes the first update's action loss, is refused when a resume drops
/// it, and lands in the finished, loadable model directory.
fn global_conditioning_is_trained_recorded_and_checked(
    field: &str,
    weights: &str,
    set: impl Fn(&mut RunConfig, bool),
    loaded: impl Fn(&WorldFly) -> bool,
) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);

    let (off, on, rc) = first_update_with_and_without(tmp.path(), &data, |rc| set(rc, true));
    assert_ne!(off.loss_action, on.loss_action, "{field} must change what conditions the action expert");

    let flag = format!("--{}", field.replace('_', "-"));
    let cfg = refused_with_other_setting_then_finished(&rc, |o| set(o, false), &flag);
    assert_eq!(cfg[field], true);
    let tensors = candle_core::safetensors::load(rc.out.join("model.safetensors"), &Device::Cpu).expect("weights");
    for branch in ["world", "action"] {
        let name = format!("transformer.{branch}.time.{weights}.weight");
        assert!(tensors.contains_key(&name), "{name} missing from the model directory");
    }
    let model = WorldFly::load(&rc.out, &Device::Cpu).expect("WorldFly::load");
    assert!(loaded(&model), "the server's loader reads {field}");
}

/// `--extra-data`: a takeover-style dataset (samples from `expert_from`)
/// gets its own latent cache, joins the batches, and a resume without it is
/// refused as another dataset.
#[test]
fn extra_data_is_cached_apart_trained_on_and_checked_on_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let extra = tmp.path().join("takeover");
    worldfly_trainer::synthetic::write_dataset(&extra, "takeover", 2, 6, 48).expect("extra dataset");
    let index = extra.join("takeover.json");
    let mut records: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&index).expect("index")).expect("json");
    for r in &mut records {
        r["expert_from"] = serde_json::json!(3);
    }
    std::fs::write(&index, serde_json::to_vec(&records).expect("json")).expect("write");

    let (off, on, rc) = first_update_with_and_without(tmp.path(), &data, |rc| rc.extra_data = vec![extra.clone()]);
    assert_ne!(off.loss, on.loss, "the extra samples must join the batches");
    let cache: serde_json::Value = serde_json::from_slice(&std::fs::read(rc.work_dir.join("latents/extra-0/index.json")).expect("extra cache")).expect("json");
    assert_eq!(cache["total_frames"], 12, "every frame of the extra data is cached, the policy's steps included");
    refused_with_other_setting_then_finished(&rc, |o| o.extra_data.clear(), "--extra-data");
}

/// `--onset-oversample` changes the batches (more of the decision onsets),
/// is recorded, checked on resume and refused out of range; validation
/// reports the first-action accuracy at the onsets.
#[test]
fn onset_oversample_changes_the_batches_and_is_checked_on_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    refused_before_any_stage(tmp.path(), &data, |bad| bad.onset_oversample = 0, "onset_oversample");
    refused_before_any_stage(tmp.path(), &data, |bad| bad.onset_oversample = 101, "onset_oversample");
    let (off, on, rc) = first_update_with_and_without(tmp.path(), &data, |rc| rc.onset_oversample = 4);
    assert_ne!(off.loss, on.loss, "oversampled onsets must change the batches");
    refused_with_other_setting_then_finished(&rc, |o| o.onset_oversample = 1, "--onset-oversample 4");
    let record: serde_json::Value = serde_json::from_slice(&std::fs::read(rc.out.join("trainer.json")).expect("read")).expect("json");
    assert_eq!(record["run"]["onset_oversample"], 4, "{record}");
    // Records and checkpoints written before the flag existed read as 1 (every sample once).
    let mut old_run = record["run"].clone();
    old_run.as_object_mut().expect("run object").remove("onset_oversample");
    let old_run: RunConfig = serde_json::from_value(old_run).expect("a record without the field");
    assert_eq!(old_run.onset_oversample, 1);
    let (_, ckpt) = worldfly_trainer::checkpoint::latest(&rc.work_dir.join("checkpoints")).expect("list").expect("a checkpoint");
    let mut old_state: serde_json::Value = serde_json::from_slice(&std::fs::read(ckpt.join("state.json")).expect("state")).expect("json");
    assert_eq!(old_state["onset_oversample"], 4);
    old_state.as_object_mut().expect("state object").remove("onset_oversample");
    let old_state: pipeline::TrainState = serde_json::from_value(old_state).expect("a state without the field");
    assert_eq!(old_state.onset_oversample, 1);
    let validation: serde_json::Value = serde_json::from_slice(&std::fs::read(rc.out.join("validation.json")).expect("read")).expect("json");
    let holdout = &validation["sets"]["train-holdout"];
    let onsets = holdout["onset_samples"].as_u64().expect("onset_samples");
    assert!(onsets >= 1, "every episode ends with a stop, an onset: {holdout}");
    let acc = holdout["action_accuracy_onset"].as_f64().expect("onset accuracy");
    assert!((0.0..=1.0).contains(&acc), "{holdout}");
}

#[test]
fn action_only_variant_trains_from_the_same_command() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let mut rc = common::tiny_run(&data, tmp.path(), 6);
    rc.variant = Variant::ActionOnly;
    rc.vae_steps = 2;
    let s = pipeline::run(&rc, &Device::Cpu).expect("action-only run");
    let v = s.validation.expect("validation");
    assert!(v["sets"]["train-holdout"]["imagined_psnr_db"].is_null(), "action-only imagines no frames: {v}");
    let cfg: serde_json::Value = serde_json::from_slice(&std::fs::read(rc.out.join("config.json")).expect("cfg")).expect("json");
    assert_eq!(cfg["variant"], "action-only");
}

#[test]
fn export_checkpoint_writes_a_model_dir_and_leaves_the_run_untouched() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let mut rc = common::tiny_run(&data, tmp.path(), 12);
    rc.vae_steps = 2;
    rc.export_checkpoint = true;
    rc.resume = true;
    // Nothing to export yet: refused by name, before any stage is built.
    let err = pipeline::run(&rc, &Device::Cpu).expect_err("no checkpoint yet");
    assert!(matches!(err, TrainerError::Config { field: "export_checkpoint", .. }), "{err}");
    assert!(!rc.work_dir.join("tokenizer.json").exists(), "stages built for a refused export");

    // A run killed after 8 updates (checkpoints at 5, and the log up to 8).
    let mut train = rc.clone();
    train.export_checkpoint = false;
    train.resume = false;
    train.halt_after_step = Some(8);
    pipeline::run(&train, &Device::Cpu).expect("halted run");
    let log_path = rc.work_dir.join("training_log.jsonl");
    let log_before = std::fs::read(&log_path).expect("log");

    // Without --resume the flag is refused.
    let mut no_resume = rc.clone();
    no_resume.resume = false;
    assert!(matches!(pipeline::run(&no_resume, &Device::Cpu), Err(TrainerError::Config { field: "export_checkpoint", .. })));

    let exported = pipeline::run(&rc, &Device::Cpu).expect("export");
    assert_eq!(exported.step, 5);
    let out = exported.model_dir.expect("model dir");
    let v = exported.validation.expect("validation");
    assert_eq!(v["steps"], 5);
    assert_eq!(read_log(&out.join("training_log.jsonl")).expect("log").iter().map(|e| e.step).max(), Some(5));
    // The exported weights are the checkpoint's, and the server's loader plans with them.
    let a = std::fs::read(out.join("model.safetensors")).expect("weights");
    let b = std::fs::read(rc.work_dir.join("checkpoints/step-00000005/model.safetensors")).expect("checkpoint");
    assert_eq!(a, b, "exported weights differ from the checkpoint's");
    WorldFly::load(&out, &Device::Cpu).expect("WorldFly::load of the exported directory");
    // The run's own files are untouched, and it resumes and finishes as before.
    assert_eq!(std::fs::read(&log_path).expect("log"), log_before);
    let mut resume = train.clone();
    resume.halt_after_step = None;
    resume.resume = true;
    resume.out = tmp.path().join("final");
    assert_eq!(pipeline::run(&resume, &Device::Cpu).expect("resumed run").step, 12);
}

/// `--init-from MODEL_DIR` starts from a trained model's weights (at a
/// vanishing lr the fine-tuned weights equal them), is recorded in the
/// checkpoints (a resume without it is refused), and refuses a directory of
/// another model or tokenizer, naming the field and the difference.
#[test]
fn init_from_starts_from_a_trained_model_and_refuses_another_one() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 3, 5);
    let mut base = common::tiny_run(&data, &tmp.path().join("base"), 20);
    base.vae_steps = 2;
    pipeline::run(&base, &Device::Cpu).expect("base run");
    let base_log = read_log(&base.work_dir.join("training_log.jsonl")).expect("log");

    let mut fine = common::tiny_run(&data, &tmp.path().join("fine"), 5);
    common::copy_stages(&base.work_dir, &fine.work_dir);
    fine.init_from = Some(base.out.clone());
    fine.lr = 1e-12;
    fine.warmup_steps = 0;
    pipeline::run(&fine, &Device::Cpu).expect("fine-tuning run");
    let weights = |dir: &Path| candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).expect("weights");
    let (a, b) = (weights(&base.out), weights(&fine.out));
    assert_eq!(a.len(), b.len());
    for (name, t) in &a {
        let diff = (t - &b[name]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-6, "{name} moved by {diff} at lr 1e-12: the run did not start from the --init-from weights");
    }
    let fine_log = read_log(&fine.work_dir.join("training_log.jsonl")).expect("log");
    assert!(fine_log[0].loss < base_log[0].loss, "a trained start must begin below a fresh one: {} vs {}", fine_log[0].loss, base_log[0].loss);

    // A halted fine-tuning run cannot be resumed as a fresh one.
    let mut halted = common::tiny_run(&data, &tmp.path().join("halted"), 8);
    common::copy_stages(&base.work_dir, &halted.work_dir);
    halted.init_from = Some(base.out.clone());
    halted.halt_after_step = Some(6);
    pipeline::run(&halted, &Device::Cpu).expect("halted run");
    halted.halt_after_step = None;
    halted.resume = true;
    let mut fresh = halted.clone();
    fresh.init_from = None;
    let err = pipeline::run(&fresh, &Device::Cpu).expect_err("resume without --init-from must be refused");
    assert!(matches!(err, TrainerError::Config { .. }) && err.to_string().contains("init_from"), "{err}");
    assert_eq!(pipeline::run(&halted, &Device::Cpu).expect("resumed fine-tuning").step, 8);

    // Another model's directory: another conditioning, another tokenizer.
    let other = tmp.path().join("other-model");
    std::fs::create_dir_all(&other).unwrap();
    for f in ["config.json", "model.safetensors", "vae.safetensors", "tokenizer.json"] {
        std::fs::copy(base.out.join(f), other.join(f)).unwrap();
    }
    let mut cfg: serde_json::Value = serde_json::from_slice(&std::fs::read(other.join("config.json")).unwrap()).unwrap();
    cfg["history_conditioning"] = true.into();
    // Training and sampling settings may differ: not named as a difference.
    cfg["lambda_action"] = 0.25.into();
    cfg["denoising_steps"] = 3.into();
    std::fs::write(other.join("config.json"), serde_json::to_vec(&cfg).unwrap()).unwrap();
    let mut wrong = common::tiny_run(&data, &tmp.path().join("wrong"), 5);
    common::copy_stages(&base.work_dir, &wrong.work_dir);
    wrong.init_from = Some(other.clone());
    let err = pipeline::run(&wrong, &Device::Cpu).expect_err("another architecture must be refused");
    assert!(err.to_string().contains("init_from") && err.to_string().contains("history_conditioning: recorded true, this run false"), "{err}");
    assert!(!err.to_string().contains("lambda_action") && !err.to_string().contains("denoising_steps"), "{err}");
    std::fs::copy(base.out.join("config.json"), other.join("config.json")).unwrap();
    std::fs::write(other.join("tokenizer.json"), b"{}").unwrap();
    let err = pipeline::run(&wrong, &Device::Cpu).expect_err("another tokenizer must be refused");
    assert!(err.to_string().contains("init_from") && err.to_string().contains("tokenizer.json"), "{err}");
}

/// Every tensor of two safetensors files, compared by name: the largest
/// absolute difference over all of them (and the names must match).
fn max_weight_difference(a: &Path, b: &Path) -> f32 {
    let wa = candle_core::safetensors::load(a, &Device::Cpu).expect("weights a");
    let wb = candle_core::safetensors::load(b, &Device::Cpu).expect("weights b");
    let mut names_a: Vec<_> = wa.keys().collect();
    let mut names_b: Vec<_> = wb.keys().collect();
    names_a.sort();
    names_b.sort();
    assert_eq!(names_a, names_b, "{} and {} hold other tensors", a.display(), b.display());
    wa.iter()
        .map(|(name, ta)| (ta - &wb[name]).and_then(|d| d.abs()).and_then(|d| d.max_all()).and_then(|d| d.to_scalar::<f32>()).expect("diff"))
        .fold(0.0, f32::max)
}

/// `--ema-decay` ships the weight average and leaves training alone: the
/// losses and the last iterate (in the checkpoint) equal a run without it,
/// the model directory's weights are the average, a kill and resume averages
/// exactly as the uninterrupted run, an export ships the checkpoint's
/// average, and a resume with another setting is refused by name.
#[test]
fn ema_decay_ships_the_weight_average_and_resumes_exactly() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 4, 6);
    let mut plain = common::tiny_run(&data, &tmp.path().join("plain"), 12);
    plain.vae_steps = 4;
    pipeline::run(&plain, &Device::Cpu).expect("run without the average");
    let averaged_run = |name: &str| {
        let mut rc = common::tiny_run(&data, &tmp.path().join(name), 12);
        rc.vae_steps = 4;
        rc.ema_decay = Some(0.9);
        common::copy_stages(&plain.work_dir, &rc.work_dir);
        rc
    };
    let whole = averaged_run("whole");
    pipeline::run(&whole, &Device::Cpu).expect("run with the average");

    let log = |rc: &RunConfig| read_log(&rc.work_dir.join("training_log.jsonl")).expect("log");
    let (a, b) = (log(&plain), log(&whole));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!((x.loss, x.grad_norm), (y.loss, y.grad_norm), "training changed at step {}", x.step);
    }
    let last_checkpoint = |rc: &RunConfig, file: &str| rc.work_dir.join("checkpoints/step-00000012").join(file);
    assert_eq!(max_weight_difference(&last_checkpoint(&whole, "model.safetensors"), &plain.out.join("model.safetensors")), 0.0, "the last iterate changed");
    assert_eq!(max_weight_difference(&whole.out.join("model.safetensors"), &last_checkpoint(&whole, "ema.safetensors")), 0.0, "the model directory does not hold the average");
    assert!(max_weight_difference(&whole.out.join("model.safetensors"), &plain.out.join("model.safetensors")) > 0.0, "the average equals the last iterate");
    WorldFly::load(&whole.out, &Device::Cpu).expect("WorldFly::load of the averaged model");

    // Killed after 8 updates (last checkpoint at 5), exported, then resumed.
    let mut killed = averaged_run("killed");
    killed.halt_after_step = Some(8);
    pipeline::run(&killed, &Device::Cpu).expect("halted run");
    killed.halt_after_step = None;
    killed.resume = true;
    let mut export = killed.clone();
    export.export_checkpoint = true;
    export.out = tmp.path().join("exported");
    pipeline::run(&export, &Device::Cpu).expect("export");
    let step5 = killed.work_dir.join("checkpoints/step-00000005/ema.safetensors");
    assert_eq!(max_weight_difference(&export.out.join("model.safetensors"), &step5), 0.0, "an export ships the checkpoint's average");
    for other in [None, Some(0.99)] {
        let mut changed = killed.clone();
        changed.ema_decay = other;
        let err = pipeline::run(&changed, &Device::Cpu).expect_err("another --ema-decay must be refused on resume");
        assert!(matches!(err, TrainerError::Config { field: "ema_decay", .. }) && err.to_string().contains("--ema-decay 0.9"), "{err}");
    }
    assert_eq!(pipeline::run(&killed, &Device::Cpu).expect("resumed run").step, 12);
    assert_eq!(max_weight_difference(&killed.out.join("model.safetensors"), &whole.out.join("model.safetensors")), 0.0, "the resumed average differs");

    // A decay outside (0, 1) is refused before any stage.
    refused_before_any_stage(tmp.path(), &data, |r| r.ema_decay = Some(1.0), "ema_decay");
}
