//! The gRPC server: `PolicyService` handlers (thin adapters: decode the
//! request into a [`SwarmTick`] and its deadline, one call of
//! [`App::act`], encode the answer), health, reflection, metrics, the
//! overload layers, TLS, the idle sweeper, the checkpoint watcher and
//! graceful shutdown. What a tick does is in [`crate::app`].

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use domain::{SwarmMode, SwarmTick};
use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use tokio::net::TcpListener;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::server::NamedService;
use tonic::{Request, Response, Status};

use crate::app::{Answer, App};
use crate::error::ServiceError;
use crate::models::WatchState;
use wire::convert;
use wire::net::SWARM_HEADER;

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

/// The `PolicyService` implementation.
#[derive(Debug, Clone)]
pub struct PolicyApi {
    app: Arc<App>,
}

impl PolicyApi {
    /// One `Act`: decode, act, encode, with the latency histogram and the
    /// error counter. `header_swarm` is the `x-swarm-id` header,
    /// `client_timeout` the client's deadline, both if sent.
    async fn act_once(
        &self,
        req: pb::ActRequest,
        header_swarm: Option<&str>,
        client_timeout: Option<Duration>,
    ) -> Result<pb::ActResponse, Status> {
        let start = Instant::now();
        let result = self
            .decode_and_act(req, header_swarm, client_timeout, start)
            .await;
        match result {
            Ok((tick, answer)) => {
                let elapsed = start.elapsed();
                metrics::histogram!(
                    "picket_act_latency_seconds",
                    "version" => answer.version.clone(),
                    "mode" => mode_label(answer.mode),
                )
                .record(elapsed.as_secs_f64());
                let us = elapsed.as_micros().min(u128::from(u32::MAX)) as u32;
                let mut resp = convert::response(
                    &tick,
                    &answer.actions,
                    answer.mode,
                    &answer.version,
                    us,
                    answer.window_fill,
                );
                resp.attention = answer
                    .attention
                    .iter()
                    .map(convert::attention_to_proto)
                    .collect();
                Ok(resp)
            }
            Err(status) => {
                count_error(status.code());
                Err(status)
            }
        }
    }

    async fn decode_and_act(
        &self,
        req: pb::ActRequest,
        header_swarm: Option<&str>,
        client_timeout: Option<Duration>,
        start: Instant,
    ) -> Result<(SwarmTick, Answer), Status> {
        if let Some(h) = header_swarm {
            if h != req.swarm_id {
                return Err(ServiceError::invalid(
                    "swarm_id",
                    format!(
                        "the body says {:?} but the {SWARM_HEADER} header says {h:?}",
                        req.swarm_id
                    ),
                )
                .into());
            }
        }
        let cfg = self.app.config();
        let tick = convert::tick_from_request(&req, &cfg.limits)?;
        let mut budget = cfg.budget();
        if let Some(t) = client_timeout {
            budget = budget.min(t.saturating_sub(Duration::from_millis(cfg.deadline_margin_ms)));
        }
        let attention = convert::attention_request(&req)?;
        let tasking = convert::tasking_request(&req, &tick, &cfg.limits)?;
        let answer = self
            .app
            .act(&tick, start + budget, attention, tasking)
            .await?;
        Ok((tick, answer))
    }
}

fn header_swarm<T>(req: &Request<T>) -> Result<Option<String>, Status> {
    match req.metadata().get(SWARM_HEADER) {
        None => Ok(None),
        Some(v) => v
            .to_str()
            .map(|s| Some(s.to_string()))
            .map_err(|_| ServiceError::invalid(SWARM_HEADER, "not valid ASCII").into()),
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
    // A DEBUG span: at the default INFO filter the per-call span costs
    // nothing; the warnings inside name their swarm themselves.
    #[tracing::instrument(level = "debug", skip_all, fields(swarm = %req.get_ref().swarm_id, tick = req.get_ref().tick))]
    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActResponse>, Status> {
        let header = header_swarm(&req)?;
        let timeout = client_timeout(&req);
        let resp = self
            .act_once(req.into_inner(), header.as_deref(), timeout)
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
        let api = self.clone();
        tokio::spawn(async move {
            // The episodes this stream served: freed when it ends, however
            // it ends (closed, reset, or the client vanished).
            let mut served: Vec<(String, String)> = Vec::new();
            while let Some(msg) = inbound.next().await {
                let answer = match msg {
                    Ok(r) => {
                        let key = (r.swarm_id.clone(), r.episode_id.clone());
                        let answer = api.act_once(r, header.as_deref(), None).await;
                        if answer.is_ok() && !served.contains(&key) {
                            served.push(key);
                        }
                        answer
                    }
                    Err(status) => Err(status),
                };
                let stop = answer.is_err();
                if tx.send(answer).await.is_err() || stop {
                    break;
                }
            }
            for (swarm, episode) in served {
                if api.app.end_episode(&swarm, &episode, None).await.is_some() {
                    metrics::counter!("picket_sessions_evicted_total", "reason" => "stream_closed")
                        .increment(1);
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
        let req = req.into_inner();
        if req.swarm_id.is_empty() {
            return Err(ServiceError::invalid("swarm_id", "must not be empty").into());
        }
        use crate::canary::Outcome;
        let outcome = match pb::EpisodeOutcome::try_from(req.outcome) {
            Ok(pb::EpisodeOutcome::Unspecified) => None,
            Ok(pb::EpisodeOutcome::Won) => Some(Outcome::Won),
            Ok(pb::EpisodeOutcome::HvuDestroyed) => Some(Outcome::HvuDestroyed),
            Ok(pb::EpisodeOutcome::Timeout) => Some(Outcome::Timeout),
            Err(_) => {
                return Err(ServiceError::invalid(
                    "outcome",
                    format!("{} is not an EpisodeOutcome", req.outcome),
                )
                .into())
            }
        };
        let ended = self
            .app
            .end_episode(&req.swarm_id, &req.episode_id, outcome)
            .await;
        Ok(Response::new(pb::EndEpisodeResponse {
            ended: ended.is_some(),
            ticks: ended.unwrap_or(0),
        }))
    }
}

/// Serves on `listener` until `shutdown` resolves, then stops accepting,
/// reports NOT_SERVING and drains in-flight calls.
pub async fn serve(
    app: Arc<App>,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let cfg = app.config().clone();
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<PolicyServiceServer<PolicyApi>>().await;
    // Both reflection versions: grpcurl 1.8 and many tools still speak v1alpha.
    // The descriptor set holds every Picket protocol; this listener advertises
    // only what it serves (the admin API has its own listener, the trainer
    // API its own binary).
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .with_service_name(<PolicyServiceServer<PolicyApi> as NamedService>::NAME)
            .with_service_name("grpc.health.v1.Health")
            .with_service_name("grpc.reflection.v1.ServerReflection")
            .with_service_name("grpc.reflection.v1alpha.ServerReflection")
    };
    let reflection_v1 = reflection()
        .build_v1()
        .context("cannot build reflection service")?;
    let reflection_v1alpha = reflection()
        .build_v1alpha()
        .context("cannot build reflection service")?;
    let api = PolicyServiceServer::new(PolicyApi { app: app.clone() })
        .max_decoding_message_size(cfg.limits.max_message_bytes);

    let sweeper = {
        let app = app.clone();
        let every = (cfg.idle_timeout() / 4).max(Duration::from_millis(50));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tick.tick().await;
                app.sweep();
            }
        })
    };

    let watcher = cfg
        .watch_dir
        .clone()
        .map(|dir| tokio::spawn(watch(app.clone(), dir)));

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
    let result = with_tls(tonic::transport::Server::builder(), cfg.policy_tls())?
        .http2_max_pending_accept_reset_streams(Some(MAX_PENDING_ACCEPT_RESETS))
        .layer(layers)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(api)
        .serve_with_incoming_shutdown(wire::net::incoming(listener), signal)
        .await;
    sweeper.abort();
    if let Some(w) = watcher {
        w.abort();
    }
    result.context("gRPC server failed")
}

/// Streams of one HTTP/2 connection that the client may reset before the
/// server has accepted them, before h2 closes the connection with
/// `ENHANCE_YOUR_CALM` (its guard against rapid-reset floods; h2's default
/// is 20). A fleet controller cancels a call at its deadline, and under
/// overload more than 20 of a connection's calls can time out while they
/// wait to be accepted: h2 then closed the whole connection, failing every
/// other swarm's call on it (`ResourceExhausted` "h2 protocol error",
/// `Unknown` "transport error"; 46 and 176 such calls in a minute at 1,024
/// swarms, BENCHMARKS section 3). The guard stays, at a bound no honest
/// client's deadlines reach.
pub const MAX_PENDING_ACCEPT_RESETS: usize = 1024;

/// The server builder with TLS from a PEM certificate chain and key, if given.
pub fn with_tls(
    builder: tonic::transport::Server,
    pair: Option<(std::path::PathBuf, std::path::PathBuf)>,
) -> anyhow::Result<tonic::transport::Server> {
    let Some((cert, key)) = pair else {
        return Ok(builder);
    };
    let cert_pem = std::fs::read(&cert)
        .with_context(|| format!("cannot read TLS certificate {}", cert.display()))?;
    let key_pem =
        std::fs::read(&key).with_context(|| format!("cannot read TLS key {}", key.display()))?;
    let identity = tonic::transport::Identity::from_pem(cert_pem, key_pem);
    builder
        .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
        .context("invalid TLS certificate or key")
}

/// Polls `dir` for new complete checkpoint directories and loads the
/// newest of each poll (see [`WatchState`]).
async fn watch(app: Arc<App>, dir: std::path::PathBuf) {
    let every = Duration::from_millis(app.config().watch_interval_ms);
    let mut state = {
        let d = dir.clone();
        tokio::task::spawn_blocking(move || WatchState::starting_at(&d))
            .await
            .unwrap_or_default()
    };
    tracing::info!(dir = %dir.display(), "watching for new checkpoints");
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let (s, d) = (std::mem::take(&mut state), dir.clone());
        let (s, ready) = tokio::task::spawn_blocking(move || {
            let mut s = s;
            let ready = s.poll(&d);
            (s, ready)
        })
        .await
        .unwrap_or_default();
        state = s;
        if let Some(newest) = ready.first() {
            let source = format!("watch:{}", newest.display());
            if let Err(e) = app.load_dir(newest, source, None).await {
                tracing::warn!(dir = %newest.display(), error = %e, "watched checkpoint not loaded");
            }
            for older in &ready[1..] {
                tracing::info!(dir = %older.display(), "passed over: a newer checkpoint appeared in the same poll");
            }
        }
        for d in &ready {
            state.handled(d);
        }
        app.watch_polled();
    }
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
