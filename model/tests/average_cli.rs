//! `worldfly-model average` end to end: the subcommand writes a loadable
//! weight average and refuses, by name, models it cannot average.

use std::path::Path;
use std::process::Command;

use candle_core::Device;

fn worldfly_model(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_worldfly-model")).args(args).output().expect("worldfly-model runs")
}

fn init_tiny(dir: &Path, seed: u64) {
    let out = worldfly_model(&["init", "--preset", "tiny", "--out", dir.to_str().unwrap(), "--seed", &seed.to_string()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn average_writes_a_loadable_model_and_refuses_mismatched_ones_by_name() {
    let t = tempfile::tempdir().unwrap();
    let (a, b, out) = (t.path().join("a"), t.path().join("b"), t.path().join("avg"));
    init_tiny(&a, 1);
    init_tiny(&b, 2);
    let s = |p: &Path| p.to_str().unwrap().to_string();

    // A model averaged with itself, at any weights, is itself.
    let ok = worldfly_model(&["average", "--models", &s(&a), &s(&a), "--weights", "1,3", "--out", &s(&out)]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("tensors averaged"));
    let load = |d: &Path| candle_core::safetensors::load(d.join("model.safetensors"), &Device::Cpu).unwrap();
    let (wa, wo) = (load(&a), load(&out));
    assert_eq!(wa.len(), wo.len());
    for (name, t) in &wa {
        let diff = (t - &wo[name]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-6, "{name}: {diff}");
    }
    worldfly_model::WorldFly::load(&out, &Device::Cpu).unwrap();
    assert!(out.join("average.json").is_file());

    // Another seed has another codec: refused, and nothing written.
    let other = t.path().join("other");
    let bad = worldfly_model(&["average", "--models", &s(&a), &s(&b), "--out", &s(&other)]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("codec tensor vae.") && err.contains("model.safetensors"), "{err}");
    assert!(!other.exists());
    // A weight count that does not match the models, named.
    let bad = worldfly_model(&["average", "--models", &s(&a), &s(&a), "--weights", "1", "--out", &s(&other)]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("weights") && err.contains("one per model"), "{err}");
}
