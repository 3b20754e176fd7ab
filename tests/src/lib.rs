//! Shared fixtures for the end-to-end tests in `tests/tests/`: a tiny
//! random-weight model directory, an in-process server on ephemeral ports, a
//! tonic client, test frames and a minimal HTTP GET.

use std::{net::SocketAddr, path::Path, time::Duration};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::transport::Channel;
use worldfly_proto::v1::{planner_client::PlannerClient, Frame, FrameEncoding};
use worldfly_server::{RunningServer, ServerArgs};

pub use tonic_health::pb::health_check_response::ServingStatus;


/// A `tiny`-preset WorldFly model (`variant`) with random weights (seeded) and
/// a tokenizer trained on a few sentences, written to a temporary directory
/// with the same files the trainer writes.
pub fn tiny_model_dir_with(variant: worldfly_model::Variant) -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("temp dir");
    write_random_model_dir(dir.path(), "tiny", variant, 7).expect("write tiny model dir");
    dir
}

/// Write a model directory of `preset` with seeded random weights
/// ([`worldfly_model::plan::WorldFly::write_untrained`]).
pub fn write_random_model_dir(
    dir: &Path,
    preset: &str,
    variant: worldfly_model::Variant,
    seed: u64,
) -> Result<(), Box<dyn std::error::Error>> {
    let cfg = worldfly_model::WorldFlyConfig::preset(preset)?.with_variant(variant);
    worldfly_model::plan::WorldFly::write_untrained(dir, cfg, seed)?;
    Ok(())
}

/// [`tiny_model_dir_with`] for the full WorldFly variant.
pub fn tiny_model_dir() -> tempfile::TempDir {
    tiny_model_dir_with(worldfly_model::Variant::WorldFly)
}

/// Start the real server on ephemeral loopback ports and wait for SERVING.
/// `configure` adjusts the flags (queue sizes, API key...).
pub async fn start_server(model: &Path, configure: impl FnOnce(&mut ServerArgs)) -> RunningServer {
    let mut args = ServerArgs::for_model(model);
    args.addr = "127.0.0.1:0".parse().unwrap();
    args.metrics_addr = "127.0.0.1:0".parse().unwrap();
    args.shutdown_grace = 0.0;
    configure(&mut args);
    let server = worldfly_server::start(args).await.expect("server starts");
    tokio::time::timeout(Duration::from_secs(120), server.ready())
        .await
        .expect("model loads within 2 minutes")
        .expect("model loads");
    server
}

pub async fn client(addr: SocketAddr) -> PlannerClient<Channel> {
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.expect("connect");
    PlannerClient::new(channel).max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20)
}

/// `grpc.health.v1` status of the Planner service.
pub async fn health_status(addr: SocketAddr) -> Result<ServingStatus, tonic::Status> {
    let channel = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let resp = health
        .check(tonic_health::pb::HealthCheckRequest { service: "worldfly.v1.Planner".into() })
        .await?
        .into_inner();
    Ok(ServingStatus::try_from(resp.status).unwrap_or(ServingStatus::Unknown))
}

/// `n` distinct RGB8 frames of `w` x `h` with some structure.
pub fn rgb8_frames(w: u32, h: u32, n: usize) -> Vec<Frame> {
    (0..n)
        .map(|i| Frame {
            width: w,
            height: h,
            encoding: FrameEncoding::Rgb8 as i32,
            data: (0..w * h * 3).map(|j| ((j / 3 % w) * 5 + (j / 3 / w) * 3 + i as u32 * 40) as u8).collect(),
        })
        .collect()
}

/// Body of an HTTP/1.0 GET (enough for `/metrics`).
pub async fn http_get(addr: SocketAddr, path: &str) -> String {
    let mut stream = tokio::net::TcpStream::connect(addr).await.expect("connect metrics");
    stream
        .write_all(format!("GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").as_bytes())
        .await
        .expect("write request");
    let mut out = String::new();
    stream.read_to_string(&mut out).await.expect("read response");
    out.split_once("\r\n\r\n").map(|(_, body)| body.to_string()).unwrap_or(out)
}
