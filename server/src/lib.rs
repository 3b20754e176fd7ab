//! `worldfly-server`: the long-running gRPC planner.
//!
//! Module map:
//! - [`args`]: flags (each also an environment variable).
//! - [`validate`]: wire request -> validated job (frames decoded by
//!   `worldfly_proto::frame`), errors naming the field.
//! - [`batcher`]: bounded queue + the dedicated model thread that runs batches.
//! - [`engine`]: the WorldFly model behind the batcher's `Backend` trait, with
//!   the instruction-embedding and frame-latent caches.
//! - [`service`]: the `worldfly.v1.Planner` tonic service.
//! - [`auth`], [`metrics`], [`error`]: API key, Prometheus, gRPC status mapping.
//!
//! Lifecycle: bind -> health NOT_SERVING -> load model + warm up -> SERVING ->
//! (SIGTERM/SIGINT or [`RunningServer::shutdown`]) -> NOT_SERVING, stop
//! accepting, finish in-flight Plans within the drain timeout -> exit.

pub mod args;
pub mod auth;
pub mod batcher;
pub mod engine;
pub mod error;
pub mod metrics;
pub mod service;
pub mod validate;

use std::{net::SocketAddr, sync::Arc, time::Duration};

use anyhow::Context;
use tokio::sync::watch;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use worldfly_proto::v1::planner_server::PlannerServer;

pub use args::{ServerArgs, DEFAULT_MODEL_DIR};
use batcher::{BatchConfig, Batcher};
use service::{PlannerService, ReadyState};

/// A started server. Dropping it does not stop it; call [`shutdown`](Self::shutdown).
pub struct RunningServer {
    /// The bound gRPC address (useful with port 0).
    pub grpc_addr: SocketAddr,
    /// The bound `/metrics` address.
    pub metrics_addr: SocketAddr,
    shutdown_tx: watch::Sender<bool>,
    ready_rx: watch::Receiver<Option<Result<(), String>>>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl RunningServer {
    /// Wait until the model is loaded and warmed up (health SERVING), or fail
    /// with the loading error.
    pub async fn ready(&self) -> anyhow::Result<()> {
        let mut rx = self.ready_rx.clone();
        let state = rx.wait_for(|s| s.is_some()).await.context("server task ended before the model loaded")?;
        match state.as_ref() {
            Some(Ok(())) => Ok(()),
            Some(Err(e)) => Err(anyhow::anyhow!("{e}")),
            None => unreachable!("wait_for returned on Some"),
        }
    }

    /// Begin a graceful shutdown: health NOT_SERVING, stop accepting, drain.
    pub fn shutdown(&self) {
        let _ = self.shutdown_tx.send(true);
    }

    /// Wait for the server to stop (after `shutdown`, or a fatal error).
    pub async fn wait(self) -> anyhow::Result<()> {
        self.task.await.context("server task panicked")?
    }
}

/// Bind both listeners and start serving; the model loads in the background
/// while health says NOT_SERVING. Await [`RunningServer::ready`] for SERVING.
pub async fn start(args: ServerArgs) -> anyhow::Result<RunningServer> {
    args.check()?;
    let prometheus = metrics::install()?;
    let grpc_listener = tokio::net::TcpListener::bind(args.addr)
        .await
        .with_context(|| format!("--addr {}: cannot bind", args.addr))?;
    let metrics_listener = metrics::bind(args.metrics_addr)
        .await
        .with_context(|| format!("--metrics-addr {}: cannot bind", args.metrics_addr))?;
    let grpc_addr = grpc_listener.local_addr()?;
    let metrics_addr = metrics_listener.local_addr()?;

    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => {
            let cert = std::fs::read(cert).with_context(|| format!("--tls-cert {}", cert.display()))?;
            let key = std::fs::read(key).with_context(|| format!("--tls-key {}", key.display()))?;
            Some(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
        }
        _ => None,
    };

    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let (ready_tx, ready_rx) = watch::channel(None);
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_not_serving::<PlannerServer<PlannerService>>().await;
    ::metrics::gauge!(metrics::SERVING).set(0.0);

    let ready_state = Arc::new(ReadyState::default());
    let planner = PlannerService::new(ready_state.clone());
    let max_message = args.max_message_bytes();
    let planner = tonic::service::interceptor::InterceptedService::new(
        PlannerServer::new(planner).max_decoding_message_size(max_message).max_encoding_message_size(max_message),
        auth::ApiKeyAuth::new(args.api_key.as_deref()),
    );
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(worldfly_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;

    // In range and finite: `args.check()` above.
    let drain = Duration::from_secs_f64(args.drain_timeout);
    let grace = Duration::from_secs_f64(args.shutdown_grace);
    let task = tokio::spawn(async move {
        // Model loading and warm-up run on a blocking thread; health flips to
        // SERVING only once a warm-up Plan succeeded.
        let loader_args = args.clone();
        let loader_state = ready_state.clone();
        let loader_health = health.clone();
        let mut loader_shutdown = shutdown_rx.clone();
        let loader = tokio::spawn(async move {
            let loaded = tokio::task::spawn_blocking(move || engine::load(&loader_args)).await;
            let result = match loaded {
                Ok(Ok(loaded)) => install_model(loaded, &args, &loader_state),
                Ok(Err(e)) => Err(format!("loading model {}: {e:#}", args.model.display())),
                Err(e) => Err(format!("model loader panicked: {e}")),
            };
            if result.is_ok() && !*loader_shutdown.borrow_and_update() {
                loader_health.set_serving::<PlannerServer<PlannerService>>().await;
                ::metrics::gauge!(metrics::SERVING).set(1.0);
                tracing::info!("model ready: SERVING");
            }
            let failed = result.as_ref().err().cloned();
            let _ = ready_tx.send(Some(result));
            failed
        });

        let mut signal_rx = shutdown_rx.clone();
        let signal_health = health.clone();
        let signal_state = ready_state.clone();
        let shutdown_signal = async move {
            let _ = signal_rx.wait_for(|stop| *stop).await;
            // Tell load balancers first, then stop accepting.
            signal_health.set_not_serving::<PlannerServer<PlannerService>>().await;
            ::metrics::gauge!(metrics::SERVING).set(0.0);
            tracing::info!(grace_s = grace.as_secs_f64(), "shutting down: NOT_SERVING");
            tokio::time::sleep(grace).await;
            signal_state.begin_drain();
            tracing::info!(drain_timeout_s = drain.as_secs_f64(), "refusing new calls, draining in-flight ones");
        };

        // `/metrics` stays up through the grace period and the drain, so that
        // Prometheus scrapes `worldfly_serving 0` and the drained Plans'
        // latencies; the task is aborted once serving has ended (below).
        let metrics_task = tokio::spawn(metrics::serve(metrics_listener, prometheus, std::future::pending()));

        let mut builder = Server::builder();
        if let Some(tls) = tls {
            builder = builder.tls_config(tls)?;
        }
        let serve = builder
            .add_service(health_service)
            .add_service(reflection)
            .add_service(planner)
            .serve_with_incoming_shutdown(TcpListenerStream::new(grpc_listener), shutdown_signal);
        tokio::pin!(serve);

        // Serve while the model loads; a failed load ends the server.
        let loaded = tokio::select! {
            r = &mut serve => Some(r.map_err(anyhow::Error::from)),
            failed = loader => match failed {
                Ok(Some(e)) => Some(Err(anyhow::anyhow!(e))),
                Ok(None) => None,
                Err(e) => Some(Err(anyhow::anyhow!("model loader task failed: {e}"))),
            },
        };
        let outcome = match loaded {
            Some(outcome) => outcome,
            // Loaded: keep serving until shutdown, then allow grace + drain.
            None => {
                let mut drain_rx = shutdown_rx.clone();
                let deadline = async move {
                    let _ = drain_rx.wait_for(|stop| *stop).await;
                    tokio::time::sleep(grace + drain).await;
                };
                tokio::select! {
                    r = &mut serve => r.map_err(anyhow::Error::from),
                    // Plans were cut off: say so in the exit status too.
                    _ = deadline => Err(anyhow::anyhow!(
                        "--drain-timeout {} s passed with Plans still in flight; exiting without them",
                        drain.as_secs_f64()
                    )),
                }
            }
        };
        ready_state.close();
        metrics_task.abort();
        outcome
    });

    Ok(RunningServer { grpc_addr, metrics_addr, shutdown_tx, ready_rx, task })
}

/// Start the model thread for a loaded model and publish it to the service.
fn install_model(loaded: engine::Loaded, args: &ServerArgs, state: &ReadyState) -> Result<(), String> {
    let engine::Loaded { backends, summary } = loaded;
    let info = summary.info(args);
    let limits = summary.limits(args);
    ::metrics::gauge!(
        metrics::MODEL_INFO,
        "model_id" => info.model_id.clone(),
        "model_sha256" => info.model_sha256.clone(),
        "preset" => info.preset.clone(),
        "variant" => info.variant.clone(),
        "device" => info.device.clone(),
        "frame_codec" => info.frame_codec.clone()
    )
    .set(1.0);
    let config = BatchConfig {
        max_batch_size: args.max_batch_size,
        max_queue: args.max_queue,
        batch_wait: Duration::from_millis(args.batch_wait_ms),
    };
    let (batcher, _threads) = Batcher::start(backends, config).map_err(|e| format!("starting the model threads: {e}"))?;
    state.set(batcher, limits, info);
    Ok(())
}

/// Initialise `tracing` for the binary.
pub fn init_logging(format: args::LogFormat) {
    use tracing_subscriber::{fmt, EnvFilter};
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    // Colour codes only on a terminal: redirected to a file (main-job.sh's
    // server.log, systemd's journal) they are noise around every field.
    use std::io::IsTerminal;
    let ansi = std::io::stderr().is_terminal();
    let builder = fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    let _ = match format {
        args::LogFormat::Text => builder.try_init(),
        args::LogFormat::Json => builder.json().flatten_event(true).with_current_span(true).try_init(),
    };
}
