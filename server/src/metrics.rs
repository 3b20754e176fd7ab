//! Prometheus metrics: stable names, explicit buckets, and the `/metrics`
//! HTTP endpoint.
//!
//! Every name the server records is a constant here, so the dashboard and
//! alert rules in `deploy/` have one place to check against.

use std::{net::SocketAddr, sync::OnceLock, time::Duration};

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

/// End-to-end Plan latency per step (histogram, seconds): what a dashboard shows.
pub const PLAN_DURATION: &str = "worldfly_plan_duration_seconds";
pub const QUEUE_DURATION: &str = "worldfly_queue_duration_seconds";
pub const TEXT_ENCODE_DURATION: &str = "worldfly_text_encode_duration_seconds";
pub const FRAME_ENCODE_DURATION: &str = "worldfly_frame_encode_duration_seconds";
pub const DENOISE_DURATION: &str = "worldfly_denoise_duration_seconds";
pub const FRAME_DECODE_DURATION: &str = "worldfly_frame_decode_duration_seconds";
/// Jobs per model batch (histogram).
pub const BATCH_SIZE: &str = "worldfly_batch_size";
/// Plan/Info calls by gRPC status code name (`code` label).
pub const REQUESTS_TOTAL: &str = "worldfly_requests_total";
pub const QUEUE_DEPTH: &str = "worldfly_queue_depth";
/// Cache lookups by `cache` label (`instruction`, `frame`).
pub const CACHE_HITS_TOTAL: &str = "worldfly_cache_hits_total";
pub const CACHE_MISSES_TOTAL: &str = "worldfly_cache_misses_total";
/// Jobs dropped before compute, by `reason` (`client_gone`, `deadline`).
pub const DROPPED_TOTAL: &str = "worldfly_dropped_total";
/// Decoded actions that matched no row of the action table.
pub const INVALID_ACTIONS_TOTAL: &str = "worldfly_invalid_actions_total";
/// Constant 1, labelled with the model id, sha, preset, variant, device, codec.
pub const MODEL_INFO: &str = "worldfly_model_info";
/// 1 while the Planner reports SERVING.
pub const SERVING: &str = "worldfly_serving";

/// Latency buckets from 1 ms to 60 s.
pub const LATENCY_BUCKETS: &[f64] =
    &[0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];
pub const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0, 64.0];

static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
/// Held while installing: two servers starting at the same time in one
/// process (parallel tests) would otherwise race between one installing the
/// recorder and publishing its handle, and the other would fail.
static INSTALLING: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Install the global recorder once per process (tests start several servers
/// in one process; they share it) and return its handle.
pub fn install() -> anyhow::Result<PrometheusHandle> {
    let _installing = INSTALLING.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(h) = HANDLE.get() {
        return Ok(h.clone());
    }
    let handle = PrometheusBuilder::new()
        .set_buckets_for_metric(Matcher::Suffix("_duration_seconds".into()), LATENCY_BUCKETS)?
        .set_buckets_for_metric(Matcher::Full(BATCH_SIZE.into()), BATCH_BUCKETS)?
        .install_recorder()
        .or_else(|e| HANDLE.get().cloned().ok_or(e))?;
    describe();
    let _ = HANDLE.set(handle.clone());
    Ok(HANDLE.get().cloned().unwrap_or(handle))
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_histogram!(PLAN_DURATION, Unit::Seconds, "Plan latency per step, receipt to response");
    describe_histogram!(QUEUE_DURATION, Unit::Seconds, "Time a Plan waited for the model thread");
    describe_histogram!(TEXT_ENCODE_DURATION, Unit::Seconds, "Tokenising + text encoder per request (0 on an instruction-cache hit)");
    describe_histogram!(FRAME_ENCODE_DURATION, Unit::Seconds, "Frame VAE encoding per request");
    describe_histogram!(DENOISE_DURATION, Unit::Seconds, "All Euler steps of the sampler per batch");
    describe_histogram!(FRAME_DECODE_DURATION, Unit::Seconds, "VAE decoding of imagined frames per request");
    describe_histogram!(BATCH_SIZE, Unit::Count, "Plans computed together in one model batch");
    describe_counter!(REQUESTS_TOTAL, Unit::Count, "Planner calls by gRPC status code");
    describe_gauge!(QUEUE_DEPTH, Unit::Count, "Plans waiting for the model thread");
    describe_counter!(CACHE_HITS_TOTAL, Unit::Count, "Cache hits by cache");
    describe_counter!(CACHE_MISSES_TOTAL, Unit::Count, "Cache misses by cache");
    describe_counter!(DROPPED_TOTAL, Unit::Count, "Plans dropped before compute by reason");
    describe_counter!(INVALID_ACTIONS_TOTAL, Unit::Count, "Predicted action vectors matching no table row");
    describe_gauge!(MODEL_INFO, Unit::Count, "Loaded model (labels), constant 1");
    describe_gauge!(SERVING, Unit::Count, "1 while the Planner service reports SERVING");
}

/// Serve `GET /metrics` on `listener` until `shutdown` resolves; also runs the
/// recorder's periodic upkeep.
pub async fn serve(
    listener: tokio::net::TcpListener,
    handle: PrometheusHandle,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let upkeep = handle.clone();
    let upkeep_task = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tick.tick().await;
            upkeep.run_upkeep();
        }
    });
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let handle = handle.clone();
            async move { handle.render() }
        }),
    );
    let result = axum::serve(listener, app).with_graceful_shutdown(shutdown).await;
    upkeep_task.abort();
    result
}

/// Bind the metrics listener (port 0 picks a free port).
pub async fn bind(addr: SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr).await
}

/// A duration in milliseconds (the unit of the Plan response's timings).
pub fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}
