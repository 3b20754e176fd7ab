//! `worldfly-health`: a `grpc.health.v1` probe for scripts and container
//! health checks (what `grpc_health_probe` does, without another download).
//!
//! Exits 0 as soon as the service reports SERVING; with `--wait`, keeps
//! polling (connection refused, NOT_SERVING while the model loads) until the
//! deadline, then exits 1 with the last status it saw.

use std::time::{Duration, Instant};

use clap::Parser;
use tonic::transport::Channel;
use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};

#[derive(Parser, Debug)]
#[command(name = "worldfly-health", version, about = "Wait until a worldfly-server reports SERVING (grpc.health.v1)")]
struct Args {
    /// Server URL.
    #[arg(long, env = "WORLDFLY_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Service name to check ("" is the whole server).
    #[arg(long, default_value = "worldfly.v1.Planner")]
    service: String,
    /// Keep polling for up to this many seconds (0: check once).
    #[arg(long, default_value_t = 0.0)]
    wait: f64,
    /// Seconds between polls.
    #[arg(long, default_value_t = 0.5)]
    interval: f64,
}

/// One health check: the status, or why there is none.
async fn check(server: &str, service: &str) -> Result<ServingStatus, String> {
    let endpoint = Channel::from_shared(server.to_string()).map_err(|e| format!("--server {server:?}: {e}"))?;
    let channel = endpoint
        .connect_timeout(Duration::from_secs(2))
        .timeout(Duration::from_secs(5))
        .connect()
        .await
        .map_err(|e| format!("cannot connect to {server}: {e}"))?;
    let resp = HealthClient::new(channel)
        .check(HealthCheckRequest { service: service.to_string() })
        .await
        .map_err(|s| format!("health check failed: {:?}: {}", s.code(), s.message()))?;
    Ok(ServingStatus::try_from(resp.into_inner().status).unwrap_or(ServingStatus::Unknown))
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let args = Args::parse();
    if !(args.wait >= 0.0 && args.wait.is_finite()) || !(args.interval > 0.0 && args.interval.is_finite()) {
        eprintln!("worldfly-health: --wait must be >= 0 and --interval > 0 (seconds)");
        std::process::exit(2);
    }
    let deadline = Instant::now() + Duration::from_secs_f64(args.wait);
    loop {
        let last = match check(&args.server, &args.service).await {
            Ok(ServingStatus::Serving) => {
                println!("{} at {}: SERVING", display_service(&args.service), args.server);
                return;
            }
            Ok(other) => format!("{}: {}", display_service(&args.service), other.as_str_name()),
            Err(e) => e,
        };
        if Instant::now() >= deadline {
            eprintln!("worldfly-health: not serving after {:.0} s: {last}", args.wait);
            std::process::exit(1);
        }
        tokio::time::sleep(Duration::from_secs_f64(args.interval)).await;
    }
}

fn display_service(s: &str) -> &str {
    if s.is_empty() {
        "server"
    } else {
        s
    }
}
