//! The gRPC server: `PolicyService` handlers (thin adapters: decode, call
//! [`Shared::act`], encode), health, reflection, metrics, the overload
//! layers, the idle sweeper and graceful shutdown.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use arc_swap::ArcSwap;
use domain::SwarmMode;
use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use tokio::net::TcpListener;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use crate::config::ServiceConfig;
use crate::convert;
use crate::defense::defensive_actions;
use crate::engine::{BatchConfig, Engine, Loaded, Outcome};
use crate::sessions::{Eviction, Sessions};

/// The routing header: clients send the swarm id in it so a router can hash
/// on it; the service refuses a request whose header and body disagree.
pub const SWARM_HEADER: &str = "x-swarm-id";

/// State shared by every call.
#[derive(Debug)]
pub struct Shared {
    cfg: ServiceConfig,
    sessions: Sessions,
    engine: Engine,
    model: Arc<ArcSwap<Loaded>>,
}

fn mode_label(mode: SwarmMode) -> &'static str {
    match mode {
        SwarmMode::Normal => "normal",
        SwarmMode::DefensiveOverride => "defensive_override",
        SwarmMode::OperatorHold => "operator_hold",
        SwarmMode::Fallback => "fallback",
    }
}

fn count_error(code: tonic::Code) {
    metrics::counter!("picket_act_errors_total", "code" => format!("{code:?}")).increment(1);
}

/// Parses a `grpc-timeout` header value (`"150m"`, `"2S"`, ...).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.checked_mul(3600)?),
        "M" => Duration::from_secs(n.checked_mul(60)?),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

impl Shared {
    /// Builds the shared state and starts the inference workers.
    pub fn new(cfg: ServiceConfig, model: Loaded) -> anyhow::Result<Arc<Self>> {
        let model = Arc::new(ArcSwap::from_pointee(model));
        let engine = Engine::start(
            model.clone(),
            BatchConfig {
                max_swarms: cfg.max_batch_swarms,
                window: Duration::from_micros(cfg.batch_window_us),
                max_queued: cfg.max_queued,
                threads: cfg.inference_threads,
            },
        )
        .context("cannot start inference workers")?;
        Ok(Arc::new(Self {
            sessions: Sessions::new(cfg.max_sessions),
            cfg,
            engine,
            model,
        }))
    }

    /// Live sessions.
    pub fn live_sessions(&self) -> usize {
        self.sessions.len()
    }

    /// The version being served.
    pub fn version(&self) -> String {
        self.model.load().version.clone()
    }

    /// One tick: validate, record in the session, act within the deadline.
    /// `header_swarm` is the `x-swarm-id` header, `client_timeout` the
    /// client's deadline, both if sent.
    pub async fn act(
        &self,
        req: pb::ActRequest,
        header_swarm: Option<&str>,
        client_timeout: Option<Duration>,
    ) -> Result<pb::ActResponse, Status> {
        let start = Instant::now();
        let result = self
            .act_inner(req, header_swarm, client_timeout, start)
            .await;
        match &result {
            Ok((resp, mode, version)) => {
                metrics::histogram!(
                    "picket_act_latency_seconds",
                    "version" => version.clone(),
                    "mode" => mode_label(*mode),
                )
                .record(start.elapsed().as_secs_f64());
                let _ = resp;
            }
            Err(status) => count_error(status.code()),
        }
        result.map(|(resp, _, _)| resp)
    }

    async fn act_inner(
        &self,
        req: pb::ActRequest,
        header_swarm: Option<&str>,
        client_timeout: Option<Duration>,
        start: Instant,
    ) -> Result<(pb::ActResponse, SwarmMode, String), Status> {
        if let Some(h) = header_swarm {
            if h != req.swarm_id {
                return Err(Status::invalid_argument(format!(
                    "swarm_id: the body says {:?} but the {SWARM_HEADER} header says {h:?}",
                    req.swarm_id
                )));
            }
        }
        let tick = convert::tick_from_request(&req, &self.cfg)?;
        let mut budget = self.cfg.budget();
        if let Some(t) = client_timeout {
            budget =
                budget.min(t.saturating_sub(Duration::from_millis(self.cfg.deadline_margin_ms)));
        }
        let deadline = start + budget;
        let model = self.model.load_full();
        let left = deadline.saturating_duration_since(Instant::now());
        let observed = if self.engine.admits(left, self.cfg.inference_threads) {
            self.sessions
                .observe(&tick, &model.policy, deadline)
                .await?
        } else {
            metrics::counter!("picket_act_shed_total").increment(1);
            None
        };
        let (outcome, window_fill) = match observed {
            None => {
                tracing::debug!(swarm = %tick.swarm_id, "no time left for the model; fallback, tick not recorded");
                (Outcome::Skipped, 0)
            }
            Some(o) => {
                if o.evicted == Some(Eviction::Bound) {
                    metrics::counter!("picket_sessions_evicted_total", "reason" => "bound")
                        .increment(1);
                }
                metrics::gauge!("picket_sessions_live").set(self.sessions.len() as f64);
                let outcome = match self.engine.submit(o.session, o.seq, deadline) {
                    Ok(rx) => match tokio::time::timeout_at(deadline.into(), rx).await {
                        Ok(Ok(outcome)) => outcome,
                        Ok(Err(_)) | Err(_) => Outcome::Skipped,
                    },
                    Err(e) => {
                        tracing::warn!(swarm = %tick.swarm_id, reason = ?e, "inference queue refused the tick");
                        Outcome::Skipped
                    }
                };
                (outcome, o.window_fill as u32)
            }
        };
        let (actions, mode, version) = match outcome {
            Outcome::Actions(a, loaded) => (a, SwarmMode::Normal, loaded.version.clone()),
            Outcome::Skipped => (
                defensive_actions(&tick),
                SwarmMode::Fallback,
                model.version.clone(),
            ),
            Outcome::Failed(why) => {
                tracing::error!(swarm = %tick.swarm_id, %why, "model failed; answering with the fallback");
                (
                    defensive_actions(&tick),
                    SwarmMode::Fallback,
                    model.version.clone(),
                )
            }
        };
        let us = start.elapsed().as_micros().min(u128::from(u32::MAX)) as u32;
        let resp = convert::response(&tick, &actions, mode, &version, us, window_fill);
        Ok((resp, mode, version))
    }

    /// Ends an episode.
    pub async fn end_episode(
        &self,
        req: &pb::EndEpisodeRequest,
    ) -> Result<pb::EndEpisodeResponse, Status> {
        if req.swarm_id.is_empty() {
            return Err(Status::invalid_argument("swarm_id: must not be empty"));
        }
        let ended = self.sessions.end(&req.swarm_id, &req.episode_id).await;
        metrics::gauge!("picket_sessions_live").set(self.sessions.len() as f64);
        Ok(pb::EndEpisodeResponse {
            ended: ended.is_some(),
            ticks: ended.unwrap_or(0),
        })
    }

    /// Frees idle sessions.
    pub fn sweep(&self) -> usize {
        let n = self.sessions.sweep(self.cfg.idle_timeout());
        if n > 0 {
            metrics::counter!("picket_sessions_evicted_total", "reason" => "idle")
                .increment(n as u64);
            tracing::info!(freed = n, "idle sessions freed");
        }
        metrics::gauge!("picket_sessions_live").set(self.sessions.len() as f64);
        n
    }
}

/// The `PolicyService` implementation.
#[derive(Debug, Clone)]
pub struct PolicyApi {
    shared: Arc<Shared>,
}

fn header_swarm<T>(req: &Request<T>) -> Result<Option<String>, Status> {
    match req.metadata().get(SWARM_HEADER) {
        None => Ok(None),
        Some(v) => v
            .to_str()
            .map(|s| Some(s.to_string()))
            .map_err(|_| Status::invalid_argument(format!("{SWARM_HEADER}: not valid ASCII"))),
    }
}

fn client_timeout<T>(req: &Request<T>) -> Option<Duration> {
    req.metadata()
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout)
}

#[tonic::async_trait]
impl PolicyService for PolicyApi {
    #[tracing::instrument(skip_all, fields(swarm = %req.get_ref().swarm_id, tick = req.get_ref().tick))]
    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActResponse>, Status> {
        let header = header_swarm(&req)?;
        let timeout = client_timeout(&req);
        let resp = self
            .shared
            .act(req.into_inner(), header.as_deref(), timeout)
            .await?;
        Ok(Response::new(resp))
    }

    type ActStreamStream = Pin<Box<dyn Stream<Item = Result<pb::ActResponse, Status>> + Send>>;

    #[tracing::instrument(skip_all)]
    async fn act_stream(
        &self,
        req: Request<tonic::Streaming<pb::ActRequest>>,
    ) -> Result<Response<Self::ActStreamStream>, Status> {
        let header = header_swarm(&req)?;
        let mut inbound = req.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let shared = self.shared.clone();
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let answer = match msg {
                    Ok(r) => shared.act(r, header.as_deref(), None).await,
                    Err(status) => Err(status),
                };
                let stop = answer.is_err();
                if tx.send(answer).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    #[tracing::instrument(skip_all, fields(swarm = %req.get_ref().swarm_id))]
    async fn end_episode(
        &self,
        req: Request<pb::EndEpisodeRequest>,
    ) -> Result<Response<pb::EndEpisodeResponse>, Status> {
        Ok(Response::new(self.shared.end_episode(req.get_ref()).await?))
    }
}

/// Serves on `listener` until `shutdown` resolves, then stops accepting,
/// reports NOT_SERVING and drains in-flight calls.
pub async fn serve(
    shared: Arc<Shared>,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let cfg = shared.cfg.clone();
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<PolicyServiceServer<PolicyApi>>().await;
    // Both reflection versions: grpcurl 1.8 and many tools still speak v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection()
        .build_v1()
        .context("cannot build reflection service")?;
    let reflection_v1alpha = reflection()
        .build_v1alpha()
        .context("cannot build reflection service")?;
    let api = PolicyServiceServer::new(PolicyApi {
        shared: shared.clone(),
    })
    .max_decoding_message_size(cfg.max_message_bytes);

    let sweeper = {
        let shared = shared.clone();
        let every = (cfg.idle_timeout() / 4).max(Duration::from_millis(50));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tick.tick().await;
                shared.sweep();
            }
        })
    };

    let layers = tower::ServiceBuilder::new()
        .load_shed()
        .concurrency_limit(cfg.max_in_flight_per_connection)
        .into_inner();
    let signal = async move {
        shutdown.await;
        tracing::info!("shutting down: draining in-flight calls");
        health
            .set_not_serving::<PolicyServiceServer<PolicyApi>>()
            .await;
    };
    let result = tonic::transport::Server::builder()
        .layer(layers)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(api)
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), signal)
        .await;
    sweeper.abort();
    result.context("gRPC server failed")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse() {
        assert_eq!(parse_grpc_timeout("150m"), Some(Duration::from_millis(150)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("10"), None);
        assert_eq!(parse_grpc_timeout("x"), None);
    }
}
