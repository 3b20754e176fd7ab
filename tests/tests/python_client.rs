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
