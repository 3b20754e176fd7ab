//! `worldfly-health` against a real server: exit 0 once SERVING, 1 when the
//! server is gone (what the main-job script and container checks rely on).

use std::process::Command;
use std::time::Duration;

use worldfly_model::{plan::WorldFly, Variant, WorldFlyConfig};
use worldfly_server::ServerArgs;

fn probe(url: &str, wait: &str) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_worldfly-health"))
        .args(["--server", url, "--wait", wait, "--interval", "0.1"])
        .output()
        .expect("run worldfly-health")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn probe_reports_serving_then_gone() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = WorldFlyConfig::preset("tiny").unwrap().with_variant(Variant::ActionOnly);
    WorldFly::write_untrained(dir.path(), cfg, 1).unwrap();

    let mut args = ServerArgs::for_model(dir.path());
    args.addr = "127.0.0.1:0".parse().unwrap();
    args.metrics_addr = "127.0.0.1:0".parse().unwrap();
    args.shutdown_grace = 0.0;
    let server = worldfly_server::start(args).await.unwrap();
    let url = format!("http://{}", server.grpc_addr);

    // Polls through NOT_SERVING (model loading) until SERVING.
    let out = tokio::task::spawn_blocking({
        let url = url.clone();
        move || probe(&url, "120")
    })
    .await
    .unwrap();
    assert!(out.status.success(), "probe failed: {}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("SERVING"));

    server.shutdown();
    tokio::time::timeout(Duration::from_secs(30), server.wait()).await.unwrap().unwrap();
    let out = tokio::task::spawn_blocking(move || probe(&url, "0.3")).await.unwrap();
    assert_eq!(out.status.code(), Some(1), "stdout {}", String::from_utf8_lossy(&out.stdout));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not serving"));
}
