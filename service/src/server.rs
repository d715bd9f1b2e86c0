//! The gRPC server: `PolicyService` handlers (thin adapters: decode, call
//! [`Shared::act`], encode), health, reflection, metrics, the overload
//! layers, TLS, the idle sweeper, the checkpoint watcher and graceful
//! shutdown. [`Shared`] is the state every call sees: sessions, the
//! inference engine, the model registry, overrides and alerts.
//!
//! The mode of an answer, in order: an operator hold (`OPERATOR_HOLD`), an
//! operator's or the safety monitor's defensive posture
//! (`DEFENSIVE_OVERRIDE`), else the model (`NORMAL`) or, when it cannot
//! answer in time, the fallback (`FALLBACK`). Forced answers still record
//! the tick in the session, so the window is current when the swarm is
//! released; they run no forward.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use domain::{SwarmMode, SwarmTick};
use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use tokio::net::TcpListener;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tokio_stream::{Stream, StreamExt};
use tonic::server::NamedService;
use tonic::{Request, Response, Status};

use crate::config::ServiceConfig;
use crate::convert;
use crate::defense::hold_actions;
use crate::engine::{BatchConfig, Engine, Loaded, Outcome};
use crate::error::AdminError;
use crate::models::{meta_of, LoadReport, Models, ReloadConfig, VersionMeta, WatchState};
use crate::monitor::Transition;
use crate::operator::{unix_ms, Alert, AlertKind, Alerts, Order, Overrides, Target};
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
    models: Models,
    overrides: Overrides,
    alerts: Alerts,
}

fn mode_label(mode: SwarmMode) -> &'static str {
    match mode {
        SwarmMode::Normal => "normal",
        SwarmMode::DefensiveOverride => "defensive_override",
        SwarmMode::OperatorHold => "operator_hold",
        SwarmMode::Fallback => "fallback",
    }
}

fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // Guard state holds no invariant a panicking holder could break halfway.
    m.lock().unwrap_or_else(|e| e.into_inner())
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
    /// Builds the shared state and starts the inference workers. `model`
    /// is the checkpoint at `cfg.checkpoint`.
    pub fn new(cfg: ServiceConfig, model: Loaded) -> anyhow::Result<Arc<Self>> {
        let engine = Engine::start(BatchConfig {
            max_swarms: cfg.max_batch_swarms,
            window: Duration::from_micros(cfg.batch_window_us),
            max_queued: cfg.max_queued,
            threads: cfg.inference_threads,
        })
        .context("cannot start inference workers")?;
        let source = cfg.checkpoint.display().to_string();
        let meta = match policy::checkpoint::read_manifest(&cfg.checkpoint) {
            Ok(m) if m.version == model.version => meta_of(&m, &cfg.checkpoint, source),
            _ => VersionMeta {
                version: model.version.clone(),
                parent: None,
                step: 0,
                weights_sha256: String::new(),
                weights_bytes: 0,
                source,
                loaded_unix_ms: unix_ms(),
                architecture: model.policy.config().name.clone(),
            },
        };
        metrics::gauge!("picket_model_info", "version" => model.version.clone()).set(1.0);
        let models = Models::new(
            model,
            meta,
            ReloadConfig {
                keep: cfg.keep_versions,
                warmup_budget: Duration::from_millis(cfg.warmup_budget_ms),
                nice: cfg.reload_nice,
                rebuilds_per_s: cfg.reload_rebuilds_per_s,
            },
        );
        Ok(Arc::new(Self {
            sessions: Sessions::new(
                cfg.max_sessions,
                cfg.monitor.clone(),
                cfg.anomaly.clone(),
                cfg.defense.clone(),
            ),
            alerts: Alerts::new(cfg.alert_buffer),
            overrides: Overrides::default(),
            cfg,
            engine,
            models,
        }))
    }

    /// Live sessions.
    pub fn live_sessions(&self) -> usize {
        self.sessions.len()
    }

    /// The version being served.
    pub fn version(&self) -> String {
        self.models.current().version.clone()
    }

    /// The configuration.
    pub fn config(&self) -> &ServiceConfig {
        &self.cfg
    }

    /// The model registry.
    pub fn models(&self) -> &Models {
        &self.models
    }

    /// The alert hub.
    pub fn alerts(&self) -> &Alerts {
        &self.alerts
    }

    /// The sessions.
    pub fn sessions(&self) -> &Sessions {
        &self.sessions
    }

    /// The operator override in force for `swarm`.
    pub fn override_for(&self, swarm: &str) -> Option<Order> {
        self.overrides.get(swarm)
    }

    fn alert(&self, kind: AlertKind, swarm_id: &str, damage_rate: f64, message: String) {
        self.alerts.raise(Alert {
            kind,
            swarm_id: swarm_id.to_string(),
            model_version: self.version(),
            damage_rate,
            message,
            unix_ms: unix_ms(),
        });
    }

    /// Loads, validates and swaps in the checkpoint at `dir`, with alerts
    /// and metrics either way.
    pub async fn load_dir(
        &self,
        dir: &std::path::Path,
        source: String,
    ) -> Result<LoadReport, AdminError> {
        let started = Instant::now();
        let result = self.models.load_dir(dir, source.clone()).await;
        match &result {
            Ok(r) => {
                metrics::counter!("picket_reloads_total", "result" => "ok").increment(1);
                metrics::histogram!("picket_reload_seconds")
                    .record(started.elapsed().as_secs_f64());
                metrics::gauge!("picket_model_info", "version" => r.previous.clone()).set(0.0);
                metrics::gauge!("picket_model_info", "version" => r.meta.version.clone()).set(1.0);
                self.alert(
                    AlertKind::VersionChanged,
                    "",
                    0.0,
                    format!(
                        "serving {} (was {}) from {source}: load {:.0} ms, warm-up {:.0} ms",
                        r.meta.version, r.previous, r.load_ms, r.warmup_ms
                    ),
                );
            }
            Err(e) => {
                metrics::counter!("picket_reloads_total", "result" => "refused").increment(1);
                self.alert(
                    AlertKind::LoadFailed,
                    "",
                    0.0,
                    format!("{source}: {e}; still serving {}", self.version()),
                );
            }
        }
        result
    }

    /// Serves a kept version again.
    pub async fn rollback(&self, version: Option<&str>) -> Result<(String, String), AdminError> {
        let (now, before) = self.models.rollback(version).await?;
        metrics::counter!("picket_rollbacks_total").increment(1);
        metrics::gauge!("picket_model_info", "version" => before.clone()).set(0.0);
        metrics::gauge!("picket_model_info", "version" => now.clone()).set(1.0);
        self.alert(
            AlertKind::VersionChanged,
            "",
            0.0,
            format!("rolled back: serving {now} (was {before})"),
        );
        Ok((now, before))
    }

    /// Sets or releases an operator override.
    pub fn set_override(
        &self,
        target: &Target,
        order: Option<Order>,
        reason: &str,
    ) -> (usize, Option<Order>) {
        let result = self.overrides.set(target, order);
        let (swarm, whom) = match target {
            Target::Swarm(s) => (s.as_str(), format!("swarm {s}")),
            Target::All => ("", "all swarms".to_string()),
        };
        let what = match order {
            Some(Order::Defensive) => "defensive posture",
            Some(Order::Hold) => "hold",
            None => "release",
        };
        self.alert(
            AlertKind::Override,
            swarm,
            0.0,
            format!("operator override for {whom}: {what} ({reason})"),
        );
        result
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
        // One snapshot for the whole call: the forward runs on it even if a
        // new version is swapped in meanwhile.
        let model = self.models.current();
        let opened = self.sessions.open(&tick, &model.policy);
        if opened.evicted == Some(Eviction::Bound) {
            metrics::counter!("picket_sessions_evicted_total", "reason" => "bound").increment(1);
        }
        metrics::gauge!("picket_sessions_live").set(self.sessions.len() as f64);
        let verdict = lock(&opened.guard).observe(&tick, &model.policy.normalization().adversary);
        self.report_verdict(&tick, &verdict);
        let forced = match (self.overrides.get(&tick.swarm_id), verdict.engaged) {
            (Some(Order::Hold), _) => Some(SwarmMode::OperatorHold),
            (Some(Order::Defensive), _) | (None, true) => Some(SwarmMode::DefensiveOverride),
            (None, false) => None,
        };
        let (actions, mode, version, window_fill) = if let Some(mode) = forced {
            // The tick goes into the window, no forward runs.
            let fill = self
                .sessions
                .record(&tick, &opened.session, deadline)
                .await?
                .map_or(0, |r| r.window_fill as u32);
            let actions = {
                let mut g = lock(&opened.guard);
                if mode == SwarmMode::OperatorHold {
                    let anchors = g.hold_anchors(&tick).to_vec();
                    hold_actions(&tick, &anchors)
                } else {
                    g.end_hold();
                    g.defensive_actions(&tick)
                }
            };
            (actions, mode, model.version.clone(), fill)
        } else {
            lock(&opened.guard).end_hold();
            let left = deadline.saturating_duration_since(Instant::now());
            let recorded = if self.engine.admits(left, self.cfg.inference_threads) {
                self.sessions
                    .record(&tick, &opened.session, deadline)
                    .await?
            } else {
                metrics::counter!("picket_act_shed_total").increment(1);
                None
            };
            let (outcome, window_fill) = match recorded {
                None => {
                    tracing::debug!(swarm = %tick.swarm_id, "no time left for the model; fallback, tick not recorded");
                    (Outcome::Skipped, 0)
                }
                Some(r) => {
                    let model = self.models.for_swarm(&model, r.served_by.as_ref());
                    let outcome = match self.engine.submit(
                        opened.session.clone(),
                        model,
                        r.seq,
                        deadline,
                    ) {
                        Ok(rx) => match tokio::time::timeout_at(deadline.into(), rx).await {
                            Ok(Ok(outcome)) => outcome,
                            Ok(Err(_)) | Err(_) => Outcome::Skipped,
                        },
                        Err(e) => {
                            tracing::warn!(swarm = %tick.swarm_id, reason = ?e, "inference queue refused the tick");
                            Outcome::Skipped
                        }
                    };
                    (outcome, r.window_fill as u32)
                }
            };
            match outcome {
                Outcome::Actions(a, loaded) => {
                    (a, SwarmMode::Normal, loaded.version.clone(), window_fill)
                }
                Outcome::Skipped => (
                    lock(&opened.guard).defensive_actions(&tick),
                    SwarmMode::Fallback,
                    model.version.clone(),
                    window_fill,
                ),
                Outcome::Failed(why) => {
                    tracing::error!(swarm = %tick.swarm_id, %why, "model failed; answering with the fallback");
                    (
                        lock(&opened.guard).defensive_actions(&tick),
                        SwarmMode::Fallback,
                        model.version.clone(),
                        window_fill,
                    )
                }
            }
        };
        {
            let mut g = lock(&opened.guard);
            g.last_mode = Some(mode);
            g.last_version.clone_from(&version);
            if window_fill > 0 {
                g.window_fill = window_fill;
            }
        }
        let us = start.elapsed().as_micros().min(u128::from(u32::MAX)) as u32;
        let resp = convert::response(&tick, &actions, mode, &version, us, window_fill);
        Ok((resp, mode, version))
    }

    fn report_verdict(&self, tick: &SwarmTick, v: &crate::monitor::Verdict) {
        match v.transition {
            Some(Transition::Engaged(rate)) => self.alert(
                AlertKind::MonitorEngaged,
                &tick.swarm_id,
                rate,
                format!(
                    "HVU damage rate {rate:.2}/s above {:.2}/s at tick {}: defensive posture forced",
                    self.cfg.monitor.engage_rate, tick.tick
                ),
            ),
            Some(Transition::Released(rate)) => self.alert(
                AlertKind::MonitorReleased,
                &tick.swarm_id,
                rate,
                format!(
                    "HVU damage rate {rate:.2}/s below {:.2}/s for {:.1} s at tick {}: released",
                    self.cfg.monitor.release_rate, self.cfg.monitor.hold_s, tick.tick
                ),
            ),
            None => {}
        }
        if let Some(raised) = v.anomaly {
            self.alert(
                AlertKind::Anomaly,
                &tick.swarm_id,
                v.rate.unwrap_or(0.0),
                if raised {
                    format!(
                        "attacker behaviour beyond {} sigma of the checkpoint's statistics",
                        self.cfg.anomaly.sigma
                    )
                } else {
                    "attacker behaviour back within the checkpoint's statistics".to_string()
                },
            );
        }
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
            // The episodes this stream served: freed when it ends, however
            // it ends (closed, reset, or the client vanished).
            let mut served: Vec<(String, String)> = Vec::new();
            while let Some(msg) = inbound.next().await {
                let answer = match msg {
                    Ok(r) => {
                        let key = (r.swarm_id.clone(), r.episode_id.clone());
                        let answer = shared.act(r, header.as_deref(), None).await;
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
                if shared.sessions.end(&swarm, &episode).await.is_some() {
                    metrics::counter!("picket_sessions_evicted_total", "reason" => "stream_closed")
                        .increment(1);
                }
            }
            metrics::gauge!("picket_sessions_live").set(shared.sessions.len() as f64);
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

    let watcher = cfg
        .watch_dir
        .clone()
        .map(|dir| tokio::spawn(watch(shared.clone(), dir)));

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
        .layer(layers)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(api)
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), signal)
        .await;
    sweeper.abort();
    if let Some(w) = watcher {
        w.abort();
    }
    result.context("gRPC server failed")
}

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
async fn watch(shared: Arc<Shared>, dir: std::path::PathBuf) {
    let every = Duration::from_millis(shared.cfg.watch_interval_ms);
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
            if let Err(e) = shared.load_dir(newest, source).await {
                tracing::warn!(dir = %newest.display(), error = %e, "watched checkpoint not loaded");
            }
            for older in &ready[1..] {
                tracing::info!(dir = %older.display(), "passed over: a newer checkpoint appeared in the same poll");
            }
        }
        for d in &ready {
            state.handled(d);
        }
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
