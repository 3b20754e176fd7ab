//! `sim-client --policy server` end to end: the real server (tiny random
//! model, in process) and the real sim-client CLI as a subprocess
//! (`sim-client-under-test`, the same `worldfly_sim::cli` as `sim-client`),
//! over gRPC on loopback.
//!
//! 1. the summary agrees with the per-episode file (and the Info checks
//!    refuse a bad request before any episode);
//! 2. a client killed midway and resumed writes the same `summary.json` as an
//!    uninterrupted run;
//! 3. a server shut down midway and restarted on the same port: the client
//!    retries and finishes without losing or duplicating an episode;
//! 4. `--consensus` beyond the server's queue waits for room instead of
//!    being refused.
//!
//! The random model's action vectors match no row of the action table, so its
//! episodes end as `invalid_action` after one Plan; that is fine for these
//! protocol tests (the step loop itself is tested in sim-client's unit tests).

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use worldfly_proto::v1::InfoRequest;
use worldfly_sim::eval::read_records;
use worldfly_sim::metrics::{EpisodeRecord, Summary};
use worldfly_tests::{client, start_server, tiny_model_dir};

const EPISODES: usize = 10;

/// The split cache shared by every subprocess of this file: generated once
/// (about 15 s in a debug build), then every run starts in about 2 s.
fn split_cache() -> &'static Path {
    static CACHE: OnceLock<PathBuf> = OnceLock::new();
    CACHE.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("eval-over-wire-splits");
        let out = sim_client(&dir, &["--split", "easy", "--policy", "expert", "--episodes", "1", "--max-steps", "1"])
            .output()
            .expect("run sim-client");
        assert!(out.status.success(), "warming the split cache failed: {}", String::from_utf8_lossy(&out.stderr));
        dir
    })
}

fn sim_client(cache: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sim-client-under-test"));
    c.args(args).env("WORLDFLY_CACHE_DIR", cache).env_remove("WORLDFLY_API_KEY").env_remove("WORLDFLY_SERVER");
    c
}

/// Arguments of a `--policy server` run of the first [`EPISODES`] TEST-EASY
/// episodes (8 denoising steps unless `extra` says otherwise).
fn eval_args(server: &str, out: &Path, extra: &[&str]) -> Vec<String> {
    let steps = if extra.contains(&"--denoising-steps") { &[][..] } else { &["--denoising-steps", "8"][..] };
    let mut a: Vec<String> = [
        "--split", "easy", "--episodes", &EPISODES.to_string(), "--max-steps", "6", "--server", server, "--concurrency", "2",
        "--out", &out.display().to_string(),
    ]
    .iter()
    .chain(steps)
    .map(|s| s.to_string())
    .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// Run sim-client to its end on a blocking thread (the in-process server
/// keeps the async workers), with extra environment variables.
async fn run(args: Vec<String>, env: &[(&str, &str)]) -> Output {
    let env: Vec<(String, String)> = env.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    tokio::task::spawn_blocking(move || {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        sim_client(split_cache(), &refs).envs(env).output().expect("run sim-client")
    })
    .await
    .unwrap()
}

async fn run_to_end(args: Vec<String>) -> Output {
    let shown = format!("{args:?}");
    let out = run(args, &[]).await;
    assert!(
        out.status.success(),
        "sim-client {shown} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Start sim-client (call [`split_cache`] off the async workers first).
fn spawn(args: &[String]) -> Child {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    sim_client(split_cache(), &refs).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().expect("spawn sim-client")
}

/// Complete lines in `episodes.jsonl` so far.
fn lines(out: &Path) -> usize {
    std::fs::read_to_string(out.join("episodes.jsonl")).map(|t| t.matches('\n').count()).unwrap_or(0)
}

/// Wait (async, so the in-process server keeps serving) until `n` episodes are recorded.
async fn wait_for_lines(out: &Path, n: usize, child: &mut Child) {
    let start = Instant::now();
    while lines(out) < n {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("sim-client exited ({status}) before recording {n} episodes");
        }
        assert!(start.elapsed() < Duration::from_secs(60), "no {n} episodes recorded within 60 s");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

fn summary(out: &Path) -> (String, Summary) {
    let text = std::fs::read_to_string(out.join("summary.json")).expect("summary.json");
    let s = serde_json::from_str(&text).expect("summary.json parses");
    (text, s)
}

/// Every episode once, and `summary.json` exactly the aggregate of the file.
fn check_consistent(out: &Path) -> Vec<EpisodeRecord> {
    let records = read_records(&out.join("episodes.jsonl")).unwrap();
    let ids: HashSet<&str> = records.iter().map(|r| r.id.as_str()).collect();
    assert_eq!(ids.len(), records.len(), "an episode was recorded twice");
    assert_eq!(records.len(), EPISODES, "an episode is missing");
    assert!(ids.iter().all(|id| id.starts_with("easy-")), "{ids:?}");
    let (_, on_disk) = summary(out);
    let mut recomputed = Summary::from_records(&on_disk.split, &on_disk.policy, on_disk.success_radius, &records);
    recomputed.model = on_disk.model.clone();
    recomputed.settings = on_disk.settings.clone();
    assert_eq!(recomputed, on_disk);
    assert_eq!(on_disk.episodes, EPISODES);
    records
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_summary_is_the_aggregate_of_the_episode_file() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |a| a.api_key = Some("e2e-key".into())).await;
    let url = format!("http://{}", server.grpc_addr);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");

    // A request the server would refuse is refused before the first episode,
    // naming the flag; so is a missing API key.
    let bad = run(eval_args(&url, &out, &["--api-key", "e2e-key", "--denoising-steps", "100000"]), &[]).await;
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("--denoising-steps 100000"), "{}", stderr(&bad));
    let no_key = run(eval_args(&url, &out, &[]), &[]).await;
    assert!(!no_key.status.success());
    assert!(stderr(&no_key).contains("Unauthenticated"), "{}", stderr(&no_key));
    assert_eq!(lines(&out), 0);

    let key = [("WORLDFLY_API_KEY", "e2e-key")];
    let mut args = eval_args(&url, &out, &["--imagination-metrics", "--action-voting"]);
    let first = run(args.clone(), &key).await;
    assert!(first.status.success(), "{}", stderr(&first));
    let stdout = String::from_utf8_lossy(&first.stdout);
    assert!(stdout.contains("SR (%)") && stdout.contains("policy server:"), "{stdout}");
    let records = check_consistent(&out);
    assert!(records.iter().all(|r| r.imagination.is_some()), "--imagination-metrics scores every episode");

    let (before, s) = summary(&out);
    let info = {
        let mut c = client(server.grpc_addr).await;
        let mut r = tonic::Request::new(InfoRequest {});
        r.metadata_mut().insert("authorization", "Bearer e2e-key".parse().unwrap());
        c.info(r).await.unwrap().into_inner()
    };
    assert_eq!(s.policy, format!("server:{}", info.model_id));
    let m = s.model.expect("summary.json records the model");
    assert_eq!((m.model_sha256.as_str(), m.preset.as_str(), m.variant.as_str()), (info.model_sha256.as_str(), "tiny", "worldfly"));
    assert_eq!((m.denoising_steps, m.action_voting), (8, Some((4, 0.2))));

    // Resuming a finished run plays nothing and keeps the summary; resuming
    // with other settings is refused instead of mixing two policies.
    args.push("--resume".into());
    let again = run(args, &key).await;
    assert!(again.status.success(), "{}", stderr(&again));
    assert_eq!(summary(&out).0, before);
    let other = run(eval_args(&url, &out, &["--denoising-steps", "3", "--action-voting", "--resume"]), &key).await;
    assert!(!other.status.success());
    assert!(stderr(&other).contains("--resume") && stderr(&other).contains("--denoising-steps 8 (this run: 3)"), "{}", stderr(&other));
    assert!(stderr(&other).contains("--imagination-metrics true (this run: false)"), "{}", stderr(&other));
    assert_eq!(summary(&out).0, before);
    server.shutdown();
    server.wait().await.unwrap();
}

/// `--consensus 8` with 2 episodes in flight sends 16 Plans at once; a server with a
/// queue of 1 and batches of 1 admits 1 to 3 of them. The client bounds its
/// own Plans in flight by the server's Info, so the run finishes without a
/// single RESOURCE_EXHAUSTED, even with retries off.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn consensus_beyond_the_servers_queue_waits_instead_of_being_refused() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |a| {
        a.max_queue = 1;
        a.max_batch_size = 1;
    })
    .await;
    let url = format!("http://{}", server.grpc_addr);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let finished = run(eval_args(&url, &out, &["--consensus", "8", "--retry-limit", "0"]), &[]).await;
    assert!(finished.status.success(), "{}", stderr(&finished));
    assert!(!stderr(&finished).contains("ResourceExhausted"), "{}", stderr(&finished));
    check_consistent(&out);
    server.shutdown();
    server.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_killed_midway_resumes_to_the_same_summary() {
    let model = tiny_model_dir();
    // One request per model batch: batched and unbatched maths may differ in
    // the last bits, and this test compares two runs exactly.
    let server = start_server(model.path(), |a| a.max_batch_size = 1).await;
    let url = format!("http://{}", server.grpc_addr);
    let dir = tempfile::tempdir().unwrap();
    let (whole, killed) = (dir.path().join("whole"), dir.path().join("killed"));

    run_to_end(eval_args(&url, &whole, &[])).await;
    check_consistent(&whole);

    let mut child = spawn(&eval_args(&url, &killed, &[]));
    wait_for_lines(&killed, 2, &mut child).await;
    child.kill().unwrap(); // SIGKILL: no chance to clean up
    child.wait().unwrap();
    let recorded = lines(&killed);
    assert!(recorded < EPISODES, "the client finished before it was killed ({recorded} episodes)");

    run_to_end(eval_args(&url, &killed, &["--resume"])).await;
    check_consistent(&killed);
    assert_eq!(summary(&killed).0, summary(&whole).0, "resumed summary.json differs from the uninterrupted one");
    server.shutdown();
    server.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_restarted_midway_loses_and_duplicates_no_episode() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |_| {}).await;
    let addr = server.grpc_addr;
    let url = format!("http://{addr}");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");

    tokio::task::spawn_blocking(split_cache).await.unwrap();
    let mut child = spawn(&eval_args(
        &url,
        &out,
        &["--retry-limit", "40", "--retry-initial-backoff", "0.05", "--retry-max-backoff", "0.5"],
    ));
    wait_for_lines(&out, 2, &mut child).await;
    server.shutdown();
    server.wait().await.unwrap();
    let during = lines(&out);
    assert!(during < EPISODES, "the client finished before the server went away");
    // Down for a while: the client's calls fail with UNAVAILABLE and back off.
    tokio::time::sleep(Duration::from_millis(800)).await;
    let restarted = start_server(model.path(), |a| a.addr = addr).await;

    let output = tokio::task::spawn_blocking(move || child.wait_with_output()).await.unwrap().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(stderr.contains("retrying with backoff"), "the client never saw the server go away:\n{stderr}");
    check_consistent(&out);
    restarted.shutdown();
    restarted.wait().await.unwrap();
}
