//! An independent client not written in Rust: Python `grpcio` with stubs
//! generated from `proto/worldfly/v1/planner.proto` calls Health, Info and Plan.
//! `.ci/run` installs `tests/python/requirements.txt`.

use std::process::Command;

use worldfly_tests::{start_server, tiny_model_dir};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_grpcio_client_calls_health_info_and_plan() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |_| {}).await;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/python/client.py");
    let addr = server.grpc_addr.to_string();
    let output = tokio::task::spawn_blocking(move || Command::new("python3").args([script, "--addr", &addr]).output())
        .await
        .unwrap()
        .expect("python3 runs (install tests/python/requirements.txt)");
    assert!(
        output.status.success(),
        "python client failed:\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(String::from_utf8_lossy(&output.stdout).contains("health, info, plan ok"));
    server.shutdown();
    server.wait().await.unwrap();
}

/// A dataset directory shaped like `sim-client datagen`'s: `easy.json` and
/// `images/<id>/<k>.png`, three short episodes with different instructions.
fn write_tiny_dataset(dir: &std::path::Path) {
    let instructions = ["Fly forward to the red tower.", "Turn left at the crossing.", "Go up and stop near the park."];
    let mut index = Vec::new();
    for (e, instruction) in instructions.iter().enumerate() {
        let id = format!("easy-{e:04}");
        let folder = dir.join("images").join(&id);
        std::fs::create_dir_all(&folder).unwrap();
        let actions = [9, 2, 0];
        // Poses before each action: 9 m forward, then a 30 degree left turn.
        let (pos, yaw) = (poses_of_tiny_episode(e), [0.0, 0.0, std::f64::consts::FRAC_PI_6]);
        for k in 0..actions.len() {
            let img = image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([(x * 8) as u8, (y * 8) as u8, (40 * (e + k)) as u8]));
            img.save(folder.join(format!("{k:03}.png"))).unwrap();
        }
        index.push(serde_json::json!({
            "id": id, "image_path": format!("images/{id}"), "gpt_instruction": instruction,
            "action": actions, "index_list": (0..actions.len()).map(|k| k.to_string()).collect::<Vec<_>>(),
            "pos": pos, "yaw": yaw,
        }));
    }
    std::fs::write(dir.join("easy.json"), serde_json::to_string(&index).unwrap()).unwrap();
}

fn poses_of_tiny_episode(e: usize) -> [[f64; 3]; 3] {
    let (x, z) = (10.0 * e as f64, 9.5);
    [[x, 0.0, z], [x + 9.0, 0.0, z], [x + 9.0, 0.0, z]]
}

/// `trainer/scripts/input_ablation.py` (the issue-5 diagnostic) runs against a
/// real server: four conditions, accuracies in [0, 1], the true condition
/// unchanged against itself, and a bad `--samples` refused by name; against
/// a model trained with odometry too (which refuses a Plan without it), and
/// one trained with the leg distance as well.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn input_ablation_script_reports_every_condition() {
    let plain = tiny_model_dir();
    input_ablation_against(plain.path()).await;
    let odometry = tempfile::tempdir().unwrap();
    let cfg = worldfly_model::WorldFlyConfig { odometry_conditioning: true, ..worldfly_model::WorldFlyConfig::tiny() };
    worldfly_model::plan::WorldFly::write_untrained(odometry.path(), cfg.clone(), 7).unwrap();
    input_ablation_against(odometry.path()).await;
    let leg = tempfile::tempdir().unwrap();
    worldfly_model::plan::WorldFly::write_untrained(leg.path(), worldfly_model::WorldFlyConfig { odometry_leg: true, ..cfg }, 7).unwrap();
    input_ablation_against(leg.path()).await;
}

/// The script's odometry is the sim-client's: `odometry_of` on a dataset
/// episode's poses equals `worldfly_proto::Odometry::from_poses`, the leg
/// distance included.
#[test]
fn input_ablation_odometry_matches_the_sim_client() {
    let pos = poses_of_tiny_episode(1);
    // No turn, then one across the +-pi seam: the leg is the whole path at
    // step 1 and restarts at 0 m at step 2.
    let yaw = [3.0, 3.0, -3.0];
    let scripts = concat!(env!("CARGO_MANIFEST_DIR"), "/../trainer/scripts");
    let program = format!(
        "import sys; sys.path.insert(0, {scripts:?}); import input_ablation as a\n\
         class Pb:\n    Odometry = staticmethod(lambda **kw: kw)\n\
         ep = {{'pos': {pos:?}, 'yaw': {yaw:?}}}\n\
         for t in range(3):\n    o = a.odometry_of(Pb, ep, t); print(o['distance_m'], o['turned_deg'], o['leg_distance_m'])"
    );
    let output = Command::new("python3").args(["-c", &program]).output().expect("python3 runs");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let lines: Vec<String> = String::from_utf8_lossy(&output.stdout).lines().map(str::to_string).collect();
    assert_eq!(lines.len(), 3, "{lines:?}");
    for (t, line) in lines.iter().enumerate() {
        let got: Vec<f64> = line.split(' ').map(|v| v.parse().unwrap()).collect();
        let want = worldfly_proto::Odometry::from_poses(&pos[..=t], &yaw[..=t]);
        assert!((got[0] - want.distance_m as f64).abs() < 1e-3, "step {t}: {got:?} vs {want:?}");
        assert!((got[1] - want.turned_deg as f64).abs() < 1e-3, "step {t}: {got:?} vs {want:?}");
        assert!((got[2] - want.leg_distance_m.unwrap() as f64).abs() < 1e-3, "step {t}: {got:?} vs {want:?}");
    }
}

async fn input_ablation_against(model: &std::path::Path) {
    let server = start_server(model, |_| {}).await;
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("easy");
    write_tiny_dataset(&data);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../trainer/scripts/input_ablation.py");
    let json = work.path().join("ablation.json");
    let run = |samples: &str| {
        let (addr, data, json) = (server.grpc_addr.to_string(), data.clone(), json.clone());
        let samples = samples.to_string();
        tokio::task::spawn_blocking(move || {
            Command::new("python3")
                .args([script, "--addr", &addr, "--data"])
                .arg(&data)
                .args(["--samples", &samples, "--denoising-steps", "2", "--json"])
                .arg(&json)
                .output()
        })
    };
    let output = run("6").await.unwrap().expect("python3 runs (install tests/python/requirements.txt)");
    assert!(
        output.status.success(),
        "input_ablation.py failed:\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(report["samples"], 6);
    let conditions = report["conditions"].as_object().unwrap();
    let names: Vec<&str> = conditions.keys().map(String::as_str).collect();
    for name in ["true", "other instruction", "other frames", "other both"] {
        assert!(names.contains(&name), "condition {name} missing: {names:?}");
        let c = &conditions[name];
        for field in ["first_action_accuracy", "chunk_accuracy", "first_action_invalid", "first_action_changed_vs_true"] {
            let v = c[field].as_f64().unwrap_or_else(|| panic!("{name}.{field} is not a number: {c}"));
            assert!((0.0..=1.0).contains(&v), "{name}.{field} = {v}");
        }
    }
    assert_eq!(conditions["true"]["first_action_changed_vs_true"], 0.0);

    let bad = run("1").await.unwrap().unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--samples"), "{}", String::from_utf8_lossy(&bad.stderr));
    server.shutdown();
    server.wait().await.unwrap();
}

/// `trainer/scripts/consensus_probe.py` runs against a real server: its
/// figures are shares in [0, 1], the mode is the sim-client's (ties to the
/// first drawn, off-table draws cast no vote), and a bad `--draws` is refused
/// by name.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn consensus_probe_script_reports_single_and_consensus_accuracy() {
    let scripts = concat!(env!("CARGO_MANIFEST_DIR"), "/../trainer/scripts");
    let program = format!(
        "import sys; sys.path.insert(0, {scripts:?}); from consensus_probe import mode_of\n\
         print(mode_of([None, 2, 3, 3, 2]), mode_of([None, 9, 3, 3]), mode_of([None, None]))"
    );
    let output = Command::new("python3").args(["-c", &program]).output().expect("python3 runs");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(String::from_utf8_lossy(&output.stdout).trim(), "2 3 None");

    let model = tiny_model_dir();
    let server = start_server(model.path(), |_| {}).await;
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("easy");
    write_tiny_dataset(&data);
    let json = work.path().join("consensus.json");
    let run = |draws: &str| {
        let (addr, data, json) = (server.grpc_addr.to_string(), data.clone(), json.clone());
        let draws = draws.to_string();
        tokio::task::spawn_blocking(move || {
            Command::new("python3")
                .arg(format!("{scripts}/consensus_probe.py"))
                .args(["--addr", &addr, "--data"])
                .arg(&data)
                .args(["--samples", "4", "--draws", &draws, "--denoising-steps", "2", "--json"])
                .arg(&json)
                .output()
        })
    };
    let output = run("3").await.unwrap().unwrap();
    assert!(
        output.status.success(),
        "consensus_probe.py failed:\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!((report["samples"].as_u64(), report["draws"].as_u64()), (Some(4), Some(3)));
    for field in ["single_first_action_accuracy", "consensus_first_action_accuracy", "mode_agreement", "off_table_draws", "samples_all_off_table"] {
        let v = report[field].as_f64().unwrap_or_else(|| panic!("{field} is not a number: {report}"));
        assert!((0.0..=1.0).contains(&v), "{field} = {v}");
    }
    let bad = run("1").await.unwrap().unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--draws"), "{}", String::from_utf8_lossy(&bad.stderr));

    // --at-fork: a takeover dataset (train.json with expert_from) is probed
    // once per takeover episode, at its fork.
    let takeover = work.path().join("takeover");
    write_tiny_dataset(&takeover);
    let mut index: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(takeover.join("easy.json")).unwrap()).unwrap();
    for e in &mut index {
        e["expert_from"] = 1.into();
    }
    std::fs::write(takeover.join("train.json"), serde_json::to_string(&index).unwrap()).unwrap();
    let (addr, json_at_fork) = (server.grpc_addr.to_string(), work.path().join("at-fork.json"));
    let at_fork = json_at_fork.clone();
    let output = tokio::task::spawn_blocking(move || {
        Command::new("python3")
            .arg(format!("{scripts}/consensus_probe.py"))
            .args(["--addr", &addr, "--at-fork", "--data"])
            .arg(&takeover)
            .args(["--samples", "10", "--draws", "2", "--denoising-steps", "2", "--json"])
            .arg(&at_fork)
            .output()
    })
    .await
    .unwrap()
    .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json_at_fork).unwrap()).unwrap();
    assert_eq!((report["samples"].as_u64(), report["at_fork"].as_bool()), (Some(3), Some(true)), "{report}");
    server.shutdown();
    server.wait().await.unwrap();
}
