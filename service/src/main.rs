//! `picket-service`: the policy service binary.
//!
//! ```text
//! picket-service serve [--config FILE] [--listen ADDR] [--checkpoint DIR] [--metrics-listen ADDR] ...
//! ```
//!
//! Precedence: flags, then environment variables (`PICKET_LISTEN`,
//! `PICKET_CHECKPOINT`, `PICKET_METRICS_LISTEN`, `PICKET_BUDGET_MS`,
//! `PICKET_IDLE_TIMEOUT_S`, `PICKET_MAX_SESSIONS`, `PICKET_INFERENCE_THREADS`,
//! `PICKET_BATCH_WINDOW_US`; `PICKET_CONFIG` for the file), then the TOML
//! file, then the defaults of `ServiceConfig`. `RUST_LOG` sets log filtering.
//! `RAYON_NUM_THREADS` sets candle's threads per forward; it defaults to 1
//! here, because each inference worker runs whole batches and small-batch
//! forwards are faster on one thread (the other core serves gRPC).

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use service::config::ServiceConfig;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "picket-service",
    version,
    about = "Serves the Adv-TransAC escort policy over gRPC"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve `PolicyService` until SIGINT/SIGTERM, then drain in-flight calls.
    Serve(ServeArgs),
}

#[derive(Parser)]
struct ServeArgs {
    /// TOML configuration file (fields of `ServiceConfig`).
    #[arg(long, env = "PICKET_CONFIG")]
    config: Option<PathBuf>,
    /// Listen address of the policy API.
    #[arg(long, env = "PICKET_LISTEN")]
    listen: Option<SocketAddr>,
    /// Checkpoint directory to serve.
    #[arg(long, env = "PICKET_CHECKPOINT")]
    checkpoint: Option<PathBuf>,
    /// Prometheus metrics HTTP listen address.
    #[arg(long, env = "PICKET_METRICS_LISTEN")]
    metrics_listen: Option<SocketAddr>,
    /// Server-side budget per Act, ms.
    #[arg(long, env = "PICKET_BUDGET_MS")]
    budget_ms: Option<u64>,
    /// Idle session timeout, s.
    #[arg(long, env = "PICKET_IDLE_TIMEOUT_S")]
    idle_timeout_s: Option<u64>,
    /// Most live sessions.
    #[arg(long, env = "PICKET_MAX_SESSIONS")]
    max_sessions: Option<usize>,
    /// Inference worker threads.
    #[arg(long, env = "PICKET_INFERENCE_THREADS")]
    inference_threads: Option<usize>,
    /// Wait for more swarms to batch, µs.
    #[arg(long, env = "PICKET_BATCH_WINDOW_US")]
    batch_window_us: Option<u64>,
}

impl ServeArgs {
    fn config(&self) -> anyhow::Result<ServiceConfig> {
        let mut cfg = match &self.config {
            Some(p) => ServiceConfig::from_file(p)?,
            None => ServiceConfig::default(),
        };
        if let Some(v) = self.listen {
            cfg.listen = v;
        }
        if let Some(v) = &self.checkpoint {
            cfg.checkpoint = v.clone();
        }
        if let Some(v) = self.metrics_listen {
            cfg.metrics_listen = Some(v);
        }
        if let Some(v) = self.budget_ms {
            cfg.budget_ms = v;
        }
        if let Some(v) = self.idle_timeout_s {
            cfg.idle_timeout_s = v;
        }
        if let Some(v) = self.max_sessions {
            cfg.max_sessions = v;
        }
        if let Some(v) = self.inference_threads {
            cfg.inference_threads = v;
        }
        if let Some(v) = self.batch_window_us {
            cfg.batch_window_us = v;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = ctrl_c.await;
                    return;
                }
            };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

fn install_metrics(addr: SocketAddr) -> anyhow::Result<()> {
    use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};
    let buckets = [
        0.0002, 0.0005, 0.001, 0.002, 0.003, 0.005, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.5,
    ];
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(Matcher::Full("picket_act_latency_seconds".into()), &buckets)?
        .set_buckets_for_metric(
            Matcher::Full("picket_batch_swarms".into()),
            &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0],
        )?
        .install()
        .context("cannot start the metrics listener")
}

fn main() -> anyhow::Result<()> {
    service::run_main(run())
}

async fn run() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let Command::Serve(args) = Cli::parse().command;
    let cfg = args.config()?;
    let model = service::load_model(&cfg.checkpoint)?;
    tracing::info!(version = %model.version, checkpoint = %cfg.checkpoint.display(), "model loaded");
    if let Some(addr) = cfg.metrics_listen {
        install_metrics(addr)?;
        tracing::info!(%addr, "metrics on http://{addr}/metrics");
    }
    let listener = tokio::net::TcpListener::bind(cfg.listen)
        .await
        .with_context(|| format!("cannot listen on {}", cfg.listen))?;
    tracing::info!(addr = %listener.local_addr()?, "serving picket.policy.v1.PolicyService");
    let drain = std::time::Duration::from_secs(cfg.drain_timeout_s);
    let shared = service::Shared::new(cfg, model)?;
    let serving = service::server::serve(shared, listener, shutdown_signal());
    tokio::pin!(serving);
    tokio::select! {
        r = &mut serving => r,
        _ = async { shutdown_signal().await; tokio::time::sleep(drain).await } => {
            anyhow::bail!("in-flight calls did not drain within {drain:?}")
        }
    }
}
