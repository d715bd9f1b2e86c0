//! `picket-service`: the policy service binary.
//!
//! ```text
//! picket-service serve [--config FILE] [--listen ADDR] [--checkpoint DIR] [--metrics-listen ADDR]
//!                      [--admin-listen ADDR] [--admin-token-file PATH] [--tls-cert PEM --tls-key PEM]
//!                      [--admin-tls-cert PEM --admin-tls-key PEM] [--watch-dir DIR] ...
//! picket-service admin [--server URL] [--admin-token-file PATH] [--ca-cert PEM]
//!                      load DIR | upload DIR | list | rollback [VERSION]
//!                      | override (--swarm ID | --all) defensive|hold|release | swarm ID | alerts
//! ```
//!
//! Precedence: flags, then environment variables (`PICKET_LISTEN`,
//! `PICKET_CHECKPOINT`, `PICKET_METRICS_LISTEN`, `PICKET_BUDGET_MS`,
//! `PICKET_IDLE_TIMEOUT_S`, `PICKET_MAX_SESSIONS`, `PICKET_INFERENCE_THREADS`,
//! `PICKET_BATCH_WINDOW_US`, `PICKET_ADMIN_LISTEN`, `PICKET_ADMIN_TOKEN_FILE`,
//! `PICKET_TLS_CERT`, `PICKET_TLS_KEY`, `PICKET_ADMIN_TLS_CERT`,
//! `PICKET_ADMIN_TLS_KEY`, `PICKET_WATCH_DIR`; `PICKET_CONFIG` for the
//! file), then the TOML file, then the defaults of `ServiceConfig`.
//!
//! The admin listener (default 127.0.0.1:50052) runs when a token is
//! configured: `--admin-token-file` / `PICKET_ADMIN_TOKEN_FILE` /
//! `admin_token_file`, or the token itself in `PICKET_ADMIN_TOKEN`. TLS:
//! `--tls-cert`/`--tls-key` for the policy listener; the admin listener
//! uses `--admin-tls-cert`/`--admin-tls-key`, or the policy pair when
//! those are not given. `RUST_LOG` sets log filtering.
//! `RAYON_NUM_THREADS` sets candle's threads per forward; it defaults to 1
//! here, because each inference worker runs whole batches and small-batch
//! forwards are faster on one thread (the other core serves gRPC).

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use service::admin::AdminToken;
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
    /// Serve `PolicyService` (and `PolicyAdmin` when a token is set) until
    /// SIGINT/SIGTERM, then drain in-flight calls.
    Serve(Box<ServeArgs>),
    /// Call the admin API of a running service.
    Admin(AdminArgs),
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
    /// Inference worker threads (0: one per core the process may use).
    #[arg(long, env = "PICKET_INFERENCE_THREADS")]
    inference_threads: Option<usize>,
    /// Wait for more swarms to batch, µs.
    #[arg(long, env = "PICKET_BATCH_WINDOW_US")]
    batch_window_us: Option<u64>,
    /// How the act step stores the model's weights: f32, bf16 or int8.
    #[arg(long, env = "PICKET_WEIGHT_PRECISION")]
    weight_precision: Option<policy::WeightPrecision>,
    /// Listen address of the admin API (default 127.0.0.1:50052).
    #[arg(long, env = "PICKET_ADMIN_LISTEN")]
    admin_listen: Option<SocketAddr>,
    /// File holding the admin bearer token (or set PICKET_ADMIN_TOKEN).
    #[arg(long, env = "PICKET_ADMIN_TOKEN_FILE")]
    admin_token_file: Option<PathBuf>,
    /// TLS certificate chain (PEM) of the policy listener.
    #[arg(long, env = "PICKET_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM) of the policy listener.
    #[arg(long, env = "PICKET_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// TLS certificate chain (PEM) of the admin listener (default: the policy pair).
    #[arg(long, env = "PICKET_ADMIN_TLS_CERT", requires = "admin_tls_key")]
    admin_tls_cert: Option<PathBuf>,
    /// TLS private key (PEM) of the admin listener.
    #[arg(long, env = "PICKET_ADMIN_TLS_KEY", requires = "admin_tls_cert")]
    admin_tls_key: Option<PathBuf>,
    /// Directory watched for new checkpoint directories.
    #[arg(long, env = "PICKET_WATCH_DIR")]
    watch_dir: Option<PathBuf>,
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
        if let Some(v) = self.weight_precision {
            cfg.weight_precision = v;
        }
        if let Some(v) = self.admin_listen {
            cfg.admin_listen = v;
        }
        if let Some(v) = &self.admin_token_file {
            cfg.admin_token_file = Some(v.clone());
        }
        if self.tls_cert.is_some() {
            cfg.tls_cert.clone_from(&self.tls_cert);
            cfg.tls_key.clone_from(&self.tls_key);
        }
        if self.admin_tls_cert.is_some() {
            cfg.admin_tls_cert.clone_from(&self.admin_tls_cert);
            cfg.admin_tls_key.clone_from(&self.admin_tls_key);
        }
        if let Some(v) = &self.watch_dir {
            cfg.watch_dir = Some(v.clone());
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// The admin token: the configured file, else `PICKET_ADMIN_TOKEN`.
fn admin_token(file: Option<&std::path::Path>) -> anyhow::Result<Option<AdminToken>> {
    match file {
        Some(p) => Ok(Some(AdminToken::from_file(p)?)),
        None => match std::env::var("PICKET_ADMIN_TOKEN") {
            Ok(t) => Ok(Some(AdminToken::new(&t).context("PICKET_ADMIN_TOKEN")?)),
            Err(_) => Ok(None),
        },
    }
}

#[derive(Parser)]
struct AdminArgs {
    /// The admin API, e.g. http://127.0.0.1:50052 (https:// with TLS).
    #[arg(
        long,
        env = "PICKET_ADMIN_URL",
        default_value = "http://127.0.0.1:50052"
    )]
    server: String,
    /// File holding the admin bearer token (or set PICKET_ADMIN_TOKEN).
    #[arg(long, env = "PICKET_ADMIN_TOKEN_FILE")]
    admin_token_file: Option<PathBuf>,
    /// CA certificate (PEM) to trust for an https:// server.
    #[arg(long)]
    ca_cert: Option<PathBuf>,
    #[command(subcommand)]
    call: AdminCall,
}

/// A canary policy for `load` and `upload` (see `picket.admin.v1.CanaryPolicy`;
/// zeros take its defaults).
#[derive(clap::Args)]
struct CanaryArgs {
    /// Load the checkpoint as a canary serving this share of the swarms'
    /// new episodes, in (0, 1] (default: serve it to every new episode).
    #[arg(long)]
    canary_share: Option<f64>,
    /// A guard, `METRIC=MAX_DEGRADATION` (repeatable; default: the service's).
    #[arg(long = "guard", value_name = "METRIC=MAX")]
    guards: Vec<String>,
    /// Finished episodes each arm needs before a promotion (0: 30).
    #[arg(long, default_value_t = 0)]
    min_episodes: u64,
    /// Answered ticks each arm needs before a promotion.
    #[arg(long, default_value_t = 0)]
    min_ticks: u64,
    /// Time limit, s (0: 7200).
    #[arg(long, default_value_t = 0.0)]
    max_duration_s: f64,
    /// Bound on a false rollback (0: 0.05).
    #[arg(long, default_value_t = 0.0)]
    alpha: f64,
    /// Bound on a false promotion (0: 0.05).
    #[arg(long, default_value_t = 0.0)]
    beta: f64,
}

impl CanaryArgs {
    fn policy(&self) -> anyhow::Result<Option<proto::admin::v1::CanaryPolicy>> {
        let Some(share) = self.canary_share else {
            anyhow::ensure!(
                self.guards.is_empty(),
                "--guard needs --canary-share (it judges a canary)"
            );
            return Ok(None);
        };
        let guards = self
            .guards
            .iter()
            .map(|g| {
                let (metric, max) = g
                    .split_once('=')
                    .with_context(|| format!("--guard {g:?}: METRIC=MAX_DEGRADATION"))?;
                Ok(proto::admin::v1::CanaryGuard {
                    metric: metric.to_string(),
                    max_degradation: max
                        .parse()
                        .with_context(|| format!("--guard {g:?}: {max:?} is not a number"))?,
                })
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(Some(proto::admin::v1::CanaryPolicy {
            share,
            min_episodes: self.min_episodes,
            min_ticks: self.min_ticks,
            guards,
            max_duration_s: self.max_duration_s,
            alpha: self.alpha,
            beta: self.beta,
        }))
    }
}

#[derive(Subcommand)]
enum AdminCall {
    /// LoadWeights from a checkpoint directory on the server's filesystem.
    Load {
        dir: PathBuf,
        #[command(flatten)]
        canary: CanaryArgs,
    },
    /// LoadWeights streaming a local checkpoint directory.
    Upload {
        dir: PathBuf,
        /// Bytes per chunk.
        #[arg(long, default_value_t = 1 << 20)]
        chunk_bytes: usize,
        #[command(flatten)]
        canary: CanaryArgs,
    },
    /// GetCanary, or with an action ControlCanary: promote, abort, extend.
    Canary {
        /// status (default), promote, abort or extend.
        #[arg(default_value = "status")]
        action: String,
        /// For extend: seconds to add.
        #[arg(long, default_value_t = 0.0)]
        by_s: f64,
        /// Why (for the alert).
        #[arg(long, default_value = "")]
        reason: String,
    },
    /// ListVersions.
    List,
    /// Rollback (default: to the version before the serving one).
    Rollback { version: Option<String> },
    /// SetOverride.
    Override {
        /// One swarm.
        #[arg(long, conflicts_with = "all", required_unless_present = "all")]
        swarm: Option<String>,
        /// Every swarm.
        #[arg(long)]
        all: bool,
        /// defensive, hold or release.
        action: String,
        /// Why (for the alert).
        #[arg(long, default_value = "")]
        reason: String,
    },
    /// GetSwarm.
    Swarm { swarm_id: String },
    /// WatchAlerts until interrupted.
    Alerts,
}

fn unix_us() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros())
}

async fn admin(a: AdminArgs) -> anyhow::Result<()> {
    use policy::checkpoint::{MANIFEST_FILE, WEIGHTS_FILE};
    use proto::admin::v1 as pb;
    use wire::net::authorized;
    use wire::upload::checkpoint_requests;
    let token = match &a.admin_token_file {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?
        }
        None => std::env::var("PICKET_ADMIN_TOKEN")
            .context("give --admin-token-file or set PICKET_ADMIN_TOKEN")?,
    };
    let mut endpoint = tonic::transport::Endpoint::from_shared(a.server.clone())
        .with_context(|| format!("bad url {:?}", a.server))?;
    if let Some(ca) = &a.ca_cert {
        let pem = std::fs::read(ca).with_context(|| format!("cannot read {}", ca.display()))?;
        endpoint = endpoint.tls_config(
            tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(pem)),
        )?;
    }
    let channel = endpoint
        .connect()
        .await
        .with_context(|| format!("cannot connect to {}", a.server))?;
    let mut c = pb::policy_admin_client::PolicyAdminClient::new(channel)
        .max_decoding_message_size(16 << 20);
    let started = unix_us();
    match a.call {
        AdminCall::Load { dir, canary } => {
            let req = pb::LoadWeightsRequest {
                item: Some(pb::load_weights_request::Item::Path(
                    dir.display().to_string(),
                )),
                canary: canary.policy()?,
            };
            let r = c
                .load_weights(authorized(tokio_stream::iter(vec![req]), &token)?)
                .await?
                .into_inner();
            println!("{}", load_line(&r, started));
        }
        AdminCall::Upload {
            dir,
            chunk_bytes,
            canary,
        } => {
            let mut reqs = checkpoint_requests(&dir, &[MANIFEST_FILE, WEIGHTS_FILE], chunk_bytes)?;
            if let Some(first) = reqs.first_mut() {
                first.canary = canary.policy()?;
            }
            let r = c
                .load_weights(authorized(tokio_stream::iter(reqs), &token)?)
                .await?
                .into_inner();
            println!("{}", load_line(&r, started));
        }
        AdminCall::List => {
            let r = c
                .list_versions(authorized(pb::ListVersionsRequest {}, &token)?)
                .await?
                .into_inner();
            for v in r.versions {
                println!(
                    "{} {} live_sessions={} kept={} parent={} step={} sha256={} weights_bytes={} \
                     source={} loaded_unix_ms={} architecture={}",
                    if v.serving {
                        "*"
                    } else if v.canary_candidate {
                        "c"
                    } else {
                        " "
                    },
                    v.version,
                    v.live_sessions,
                    v.kept,
                    v.parent,
                    v.step,
                    v.weights_sha256,
                    v.weights_bytes,
                    v.source,
                    v.loaded_unix_ms,
                    v.architecture
                );
            }
        }
        AdminCall::Canary {
            action,
            by_s,
            reason,
        } => {
            let action = match action.as_str() {
                "status" => None,
                "promote" => Some(pb::CanaryAction::Promote),
                "abort" => Some(pb::CanaryAction::Abort),
                "extend" => Some(pb::CanaryAction::Extend),
                other => anyhow::bail!(
                    "unknown canary action {other:?}: status, promote, abort or extend"
                ),
            };
            let r = match action {
                None => {
                    c.get_canary(authorized(pb::GetCanaryRequest {}, &token)?)
                        .await?
                }
                Some(a) => {
                    c.control_canary(authorized(
                        pb::ControlCanaryRequest {
                            action: a as i32,
                            extend_s: by_s,
                            reason,
                        },
                        &token,
                    )?)
                    .await?
                }
            }
            .into_inner();
            println!("{}", canary_lines(&r));
        }
        AdminCall::Rollback { version } => {
            let r = c
                .rollback(authorized(
                    pb::RollbackRequest {
                        version: version.unwrap_or_default(),
                    },
                    &token,
                )?)
                .await?
                .into_inner();
            println!("serving {} (was {})", r.version, r.previous_version);
        }
        AdminCall::Override {
            swarm,
            all,
            action,
            reason,
        } => {
            let action = match action.as_str() {
                "defensive" => pb::OverrideAction::Defensive,
                "hold" => pb::OverrideAction::Hold,
                "release" => pb::OverrideAction::Release,
                other => anyhow::bail!("unknown action {other:?}: defensive, hold or release"),
            };
            let target = match swarm {
                Some(s) => pb::set_override_request::Target::SwarmId(s),
                None => pb::set_override_request::Target::All(all),
            };
            let r = c
                .set_override(authorized(
                    pb::SetOverrideRequest {
                        target: Some(target),
                        action: action as i32,
                        reason,
                    },
                    &token,
                )?)
                .await?
                .into_inner();
            println!(
                "swarm overrides {}, all-swarms override {:?}",
                r.swarm_overrides,
                pb::OverrideAction::try_from(r.all).unwrap_or_default()
            );
        }
        AdminCall::Swarm { swarm_id } => {
            let r = c
                .get_swarm(authorized(pb::GetSwarmRequest { swarm_id }, &token)?)
                .await?
                .into_inner();
            println!("{r:?}");
        }
        AdminCall::Alerts => {
            let mut s = c
                .watch_alerts(authorized(pb::WatchAlertsRequest {}, &token)?)
                .await?
                .into_inner();
            while let Some(a) = s.message().await? {
                println!(
                    "{} {:?} swarm={} version={} rate={:.3} {}",
                    a.unix_ms,
                    pb::AlertKind::try_from(a.kind).unwrap_or_default(),
                    a.swarm_id,
                    a.model_version,
                    a.damage_rate,
                    a.message
                );
            }
        }
    }
    Ok(())
}

/// One line per load, with the call's start and end (µs since the epoch),
/// for people and for the reload benchmark's script.
/// A canary's state, one line and one line per guard.
fn canary_lines(r: &proto::admin::v1::CanaryStatus) -> String {
    let phase =
        proto::admin::v1::CanaryPhase::try_from(r.phase).map_or("unknown", |p| p.as_str_name());
    let mut s = format!(
        "canary {} against {}: {phase} after {:.0} s ({:.0} s left), episodes {} / {} (candidate / incumbent), ticks {} / {}: {}",
        r.candidate_version,
        r.incumbent_version,
        r.elapsed_s,
        r.left_s,
        r.candidate_episodes,
        r.incumbent_episodes,
        r.candidate_ticks,
        r.incumbent_ticks,
        r.reason
    );
    for g in &r.guards {
        s.push_str(&format!(
            "\n  {} allowed +{}: candidate {:.4} ({} episodes), incumbent {:.4} ({}), difference {:+.4} in [{:+.4}, {:+.4}]",
            g.metric,
            g.max_degradation,
            g.candidate_mean,
            g.candidate_episodes,
            g.incumbent_mean,
            g.incumbent_episodes,
            g.difference,
            g.lower,
            g.upper
        ));
    }
    s
}

fn load_line(r: &proto::admin::v1::LoadWeightsResponse, started: u128) -> String {
    format!(
        "loaded version={} previous={} canary={} sha256={} bytes={} load_ms={:.1} warmup_ms={:.1} start_unix_us={} end_unix_us={}",
        r.version,
        r.previous_version,
        r.canary,
        r.weights_sha256,
        r.weights_bytes,
        r.load_ms,
        r.warmup_ms,
        started,
        unix_us()
    )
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
    let args = match Cli::parse().command {
        Command::Serve(args) => *args,
        Command::Admin(a) => return admin(a).await,
    };
    let cfg = args.config()?;
    let token = admin_token(cfg.admin_token_file.as_deref())?;
    // Before the slow part of the start (the load, each worker's warm-up):
    // a SIGTERM then drains an empty service instead of killing it.
    let shutdown = wire::net::shutdown_signal()?;
    let model = service::load_model(&cfg.checkpoint, cfg.cache_precision, cfg.weight_precision)?;
    tracing::info!(
        version = %model.version,
        checkpoint = %cfg.checkpoint.display(),
        weights = %cfg.weight_precision,
        "model loaded"
    );
    if let Some(addr) = cfg.metrics_listen {
        install_metrics(addr)?;
        tracing::info!(%addr, "metrics on http://{addr}/metrics");
    }
    let listener = tokio::net::TcpListener::bind(cfg.listen)
        .await
        .with_context(|| format!("cannot listen on {}", cfg.listen))?;
    let admin_listener = match &token {
        Some(_) => {
            let l = tokio::net::TcpListener::bind(cfg.admin_listen)
                .await
                .with_context(|| format!("cannot listen on {}", cfg.admin_listen))?;
            let addr = l.local_addr()?;
            if cfg.admin_tls().is_none() && !addr.ip().is_loopback() {
                tracing::warn!(%addr, "the admin API listens beyond loopback without TLS: the token travels in clear");
            }
            Some(l)
        }
        None => {
            tracing::info!("no admin token configured: the admin API is off");
            None
        }
    };
    let drain = std::time::Duration::from_secs(cfg.drain_timeout_s);
    let policy_addr = listener.local_addr()?;
    let policy_tls = cfg.policy_tls().is_some();
    let admin_tls = cfg.admin_tls().is_some();
    // The engine's workers are warm once this returns, so the "serving"
    // lines below (what a deploy check or a supervisor waits for) mean ready.
    let app = service::App::new(cfg, model)?;
    tracing::info!(addr = %policy_addr, tls = policy_tls, "serving picket.policy.v1.PolicyService");
    if let Some(l) = &admin_listener {
        tracing::info!(addr = %l.local_addr()?, tls = admin_tls, "serving picket.admin.v1.PolicyAdmin");
    }
    // One signal for both listeners.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    tokio::spawn(async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    });
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|v| *v).await;
    };
    let serving = service::server::serve(app.clone(), listener, stopped(stop_rx.clone()));
    let admin_serving = async {
        match (admin_listener, token) {
            (Some(l), Some(t)) => {
                service::admin::serve(app.clone(), l, t, stopped(stop_rx.clone())).await
            }
            _ => Ok(()),
        }
    };
    let both = async { tokio::try_join!(serving, admin_serving).map(|_| ()) };
    tokio::pin!(both);
    tokio::select! {
        r = &mut both => r,
        _ = async { stopped(stop_rx.clone()).await; tokio::time::sleep(drain).await } => {
            anyhow::bail!("in-flight calls did not drain within {drain:?}")
        }
    }
}
