//! `deploy/` checked for real (issue 8): the shipped Prometheus config and
//! alert rules pass `promtool`, and Debian's `prometheus` binary scrapes the
//! real `worldfly-server` binary and answers `worldfly_plan_duration_seconds`
//! queries over its HTTP API (`deploy/scripts/prometheus-roundtrip.sh`).
//!
//! These tests FAIL, never skip, when `prometheus` / `promtool` are missing:
//! `.ci/run` installs them with `deploy/scripts/install-ci-deps.sh`, so a CI
//! run without the round trip must not pass.
//!
//! The server binary: `WORLDFLY_SERVER_BIN` if set, else
//! `cargo build -p worldfly-server --bin worldfly-server` (a no-op when it is
//! fresh; `cargo test` does not build another crate's binaries).

use std::{
    path::{Path, PathBuf},
    process::{Command, Output},
};

use worldfly_tests::tiny_model_dir;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

fn show(output: &Output) -> String {
    format!(
        "status: {}\n--- stdout\n{}\n--- stderr\n{}",
        output.status,
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    )
}

/// Panics (the test fails) when a tool the deploy checks need is not installed.
fn require_tools() {
    for tool in ["prometheus", "promtool"] {
        let found = Command::new(tool).arg("--version").output().map(|o| o.status.success()).unwrap_or(false);
        assert!(
            found,
            "`{tool}` is not on PATH. The deploy round-trip test needs Debian's `prometheus` package: \
             run deploy/scripts/install-ci-deps.sh (what .ci/run does). This test fails rather than skips on purpose."
        );
    }
}

fn run(cmd: &mut Command) -> Output {
    let output = cmd.output().unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    assert!(output.status.success(), "{cmd:?} failed\n{}", show(&output));
    output
}

/// Path of the `worldfly-server` binary (built with this test's profile).
fn server_binary(root: &Path) -> PathBuf {
    if let Some(bin) = std::env::var_os("WORLDFLY_SERVER_BIN") {
        let bin = PathBuf::from(bin);
        assert!(bin.is_file(), "WORLDFLY_SERVER_BIN={} is not a file", bin.display());
        return bin;
    }
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let output = run(Command::new(cargo)
        .current_dir(root)
        .args(["build", "--locked", "-p", "worldfly-server", "--bin", "worldfly-server", "--message-format=json"]));
    // The last compiler-artifact message with an executable is the binary.
    let stdout = String::from_utf8_lossy(&output.stdout);
    let executable = stdout
        .lines()
        .filter(|l| l.contains("\"reason\":\"compiler-artifact\"") && l.contains("\"executable\":\""))
        .filter_map(|l| l.split("\"executable\":\"").nth(1)?.split('"').next().map(str::to_owned))
        .filter(|p| p.ends_with("/worldfly-server"))
        .last()
        .unwrap_or_else(|| panic!("cargo build printed no worldfly-server executable\n{}", show(&output)));
    let bin = PathBuf::from(executable);
    assert!(bin.is_file(), "{} missing after cargo build", bin.display());
    bin
}

#[test]
fn shipped_prometheus_config_and_alert_rules_pass_promtool() {
    require_tools();
    let root = repo_root();
    let prom = root.join("deploy/prometheus");
    let out = run(Command::new("promtool").arg("check").arg("config").arg(prom.join("prometheus.yml")));
    assert!(String::from_utf8_lossy(&out.stdout).contains("SUCCESS"), "{}", show(&out));
    let out = run(Command::new("promtool").arg("check").arg("rules").arg(prom.join("alerts.yml")));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(text.contains("SUCCESS") && !text.contains(" 0 rules found"), "{text}");
    // Unit tests of the alerts: each fires on its condition and not otherwise.
    let out = run(Command::new("promtool").current_dir(&prom).args(["test", "rules", "alerts_test.yml"]));
    assert!(String::from_utf8_lossy(&out.stdout).contains("SUCCESS"), "{}", show(&out));
    // The dashboard parses, and every metric it and the alerts name is a
    // constant in server/src/metrics.rs.
    let helper = root.join("deploy/scripts/promcheck.py");
    let dashboard = root.join("deploy/grafana/worldfly.json");
    run(Command::new("python3").arg(&helper).arg("dashboard").arg(&dashboard));
    run(Command::new("python3")
        .arg(&helper)
        .arg("declared")
        .arg(root.join("server/src/metrics.rs"))
        .arg(&dashboard)
        .arg(prom.join("alerts.yml")));
}

#[test]
fn prometheus_scrapes_the_live_server_and_reads_plan_latency_back() {
    require_tools();
    let root = repo_root();
    let server = server_binary(&root);
    let model = tiny_model_dir();
    let output = Command::new("bash")
        .current_dir(&root)
        .arg(root.join("deploy/scripts/prometheus-roundtrip.sh"))
        .arg(&server)
        .arg(model.path())
        .env("ROUNDTRIP_READY_TIMEOUT", "180")
        .output()
        .expect("bash runs deploy/scripts/prometheus-roundtrip.sh");
    let report = show(&output);
    assert!(output.status.success(), "Prometheus round trip failed\n{report}");
    assert!(report.contains("== roundtrip: PASS"), "{report}");
    // Echo the evidence into the test log (`cargo test -- --nocapture`).
    println!("{report}");
}
