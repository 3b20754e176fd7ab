//! `worldfly-server`: see `worldfly-server --help` and the README.

use clap::Parser;
use worldfly_server::{init_logging, start, ServerArgs};

fn main() -> anyhow::Result<()> {
    let args = ServerArgs::parse();
    // Before any thread exists: it sets an environment variable.
    worldfly_model::preprocess::pin_cpu_threads(args.matmul_threads);
    tokio::runtime::Builder::new_multi_thread().enable_all().build()?.block_on(serve(args))
}

async fn serve(args: ServerArgs) -> anyhow::Result<()> {
    init_logging(args.log_format);
    let server = start(args).await?;
    // Scripts and tests read these lines to find the bound ports.
    println!("worldfly-server listening on {} (metrics on http://{}/metrics)", server.grpc_addr, server.metrics_addr);
    tracing::info!(grpc = %server.grpc_addr, metrics = %server.metrics_addr, "listening; loading model");

    let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        r = server.ready() => {
            if let Err(e) = r {
                tracing::error!(error = %e, "model failed to load");
                return Err(e);
            }
            println!("worldfly-server ready");
        }
        _ = tokio::signal::ctrl_c() => { server.shutdown(); return server.wait().await; }
        _ = sigterm.recv() => { server.shutdown(); return server.wait().await; }
    }
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT"),
        _ = sigterm.recv() => tracing::info!("SIGTERM"),
    }
    server.shutdown();
    // A second signal during the grace period or the drain exits at once.
    tokio::spawn(async move {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = sigterm.recv() => {}
        }
        tracing::warn!("second signal: exiting without draining");
        std::process::exit(130);
    });
    server.wait().await?;
    tracing::info!("drained; bye");
    Ok(())
}
