//! The `picket.admin.v1.PolicyAdmin` service on its own listener: thin
//! handlers over [`App`] (load, list, rollback, overrides, alerts, swarm
//! status), every call authenticated by a bearer token compared in
//! constant time, optional TLS, a message size bound, health, and the same
//! graceful shutdown as the policy listener. The policy listener never
//! serves this API.
//!
//! `LoadWeights` takes either a server-side checkpoint path or the
//! checkpoint's two files streamed in chunks; an upload is staged in a
//! hidden directory (which a watcher of the same directory ignores),
//! loaded through the same validation as any checkpoint, and removed.

use std::future::Future;
use std::path::Path;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use policy::checkpoint::{MANIFEST_FILE, WEIGHTS_FILE};
use proto::admin::v1 as pb;
use proto::admin::v1::policy_admin_server::{PolicyAdmin, PolicyAdminServer};
use sha2::{Digest, Sha256};
use tokio::net::TcpListener;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::app::{App, CanaryOrder};
use crate::canary::{CanaryPolicy, Guard, Metric, Phase, Report};
use crate::error::AdminError;
use crate::operator::{Alert, AlertKind, Order, Target};
use crate::server::with_tls;
use wire::convert::{mode_to_proto, MAX_ID_BYTES};
use wire::net::incoming;
use wire::upload::{staging_name, Spool, SpoolError, Staged};

/// Shortest accepted admin token, bytes.
pub const MIN_TOKEN_BYTES: usize = 16;
/// Most bytes of a streamed `manifest.json`.
pub const MAX_MANIFEST_BYTES: u64 = 1 << 20;

/// The admin bearer token, kept only as its SHA-256.
#[derive(Clone)]
pub struct AdminToken {
    digest: [u8; 32],
}

impl std::fmt::Debug for AdminToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("AdminToken(..)")
    }
}

impl AdminToken {
    /// A token from its text (surrounding whitespace ignored).
    pub fn new(token: &str) -> anyhow::Result<Self> {
        let t = token.trim();
        anyhow::ensure!(
            t.len() >= MIN_TOKEN_BYTES,
            "the admin token must be at least {MIN_TOKEN_BYTES} bytes"
        );
        anyhow::ensure!(
            t.bytes().all(|b| b.is_ascii_graphic()),
            "the admin token must be printable ASCII without spaces (it travels in a header)"
        );
        Ok(Self {
            digest: Sha256::digest(t.as_bytes()).into(),
        })
    }

    /// A token from a file.
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the admin token file {}", path.display()))?;
        Self::new(&text).with_context(|| format!("admin token file {}", path.display()))
    }

    /// Whether `presented` is the token. Both sides are hashed first, so the
    /// comparison takes the same time whatever the presented length, and the
    /// digests are compared without an early exit.
    pub fn matches(&self, presented: &[u8]) -> bool {
        let d: [u8; 32] = Sha256::digest(presented).into();
        let diff = d
            .iter()
            .zip(&self.digest)
            .fold(0u8, |acc, (a, b)| acc | (a ^ b));
        std::hint::black_box(diff) == 0
    }
}

/// The interceptor that refuses calls without the right bearer token.
#[derive(Clone, Debug)]
pub struct Auth(AdminToken);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(v) = req.metadata().get("authorization") else {
            metrics::counter!("picket_admin_unauthenticated_total").increment(1);
            return Err(
                AdminError::Unauthenticated("missing authorization: Bearer <token>").into(),
            );
        };
        let bytes = v.as_bytes();
        let token = bytes
            .strip_prefix(b"Bearer ")
            .or_else(|| bytes.strip_prefix(b"bearer "));
        match token {
            Some(t) if self.0.matches(t) => Ok(req),
            _ => {
                metrics::counter!("picket_admin_unauthenticated_total").increment(1);
                Err(AdminError::Unauthenticated("invalid admin token").into())
            }
        }
    }
}

/// The `PolicyAdmin` implementation.
#[derive(Debug, Clone)]
pub struct AdminApi {
    app: Arc<App>,
}

fn order_to_proto(o: Option<Order>) -> pb::OverrideAction {
    match o {
        None => pb::OverrideAction::Unspecified,
        Some(Order::Defensive) => pb::OverrideAction::Defensive,
        Some(Order::Hold) => pb::OverrideAction::Hold,
    }
}

fn kind_to_proto(k: AlertKind) -> pb::AlertKind {
    match k {
        AlertKind::MonitorEngaged => pb::AlertKind::MonitorEngaged,
        AlertKind::MonitorReleased => pb::AlertKind::MonitorReleased,
        AlertKind::Anomaly => pb::AlertKind::Anomaly,
        AlertKind::Override => pb::AlertKind::Override,
        AlertKind::VersionChanged => pb::AlertKind::VersionChanged,
        AlertKind::LoadFailed => pb::AlertKind::LoadFailed,
        AlertKind::VersionDrained => pb::AlertKind::VersionDrained,
        AlertKind::Canary => pb::AlertKind::Canary,
    }
}

fn alert_to_proto(a: Alert) -> pb::Alert {
    pb::Alert {
        kind: kind_to_proto(a.kind) as i32,
        swarm_id: a.swarm_id,
        model_version: a.model_version,
        damage_rate: a.damage_rate,
        message: a.message,
        unix_ms: a.unix_ms,
        count: 0,
    }
}

fn bad(why: impl Into<String>) -> AdminError {
    AdminError::BadRequest(why.into())
}

/// A request's canary policy, its zeros given their documented defaults,
/// validated (the error names the field).
fn canary_policy(p: pb::CanaryPolicy) -> Result<CanaryPolicy, AdminError> {
    let or = |v: f64, d: f64| if v == 0.0 { d } else { v };
    let guards = if p.guards.is_empty() {
        CanaryPolicy::default_guards()
    } else {
        p.guards
            .iter()
            .enumerate()
            .map(|(i, g)| {
                Ok(Guard {
                    metric: Metric::parse(&g.metric)
                        .map_err(|e| bad(format!("canary.guards[{i}].metric: {e}")))?,
                    max_degradation: g.max_degradation,
                })
            })
            .collect::<Result<_, AdminError>>()?
    };
    let max_s = or(p.max_duration_s, 7200.0);
    if !(max_s > 0.0 && max_s.is_finite()) {
        return Err(bad(format!(
            "canary.max_duration_s: {max_s} is not positive"
        )));
    }
    let policy = CanaryPolicy {
        share: p.share,
        min_episodes: if p.min_episodes == 0 {
            30
        } else {
            p.min_episodes
        },
        min_ticks: p.min_ticks,
        guards,
        max_duration: Duration::from_secs_f64(max_s),
        alpha: or(p.alpha, 0.05),
        beta: or(p.beta, 0.05),
    };
    policy.validate().map_err(AdminError::BadRequest)?;
    Ok(policy)
}

/// A canary's state as `GetCanary` and `ControlCanary` return it.
fn canary_status(r: Report) -> pb::CanaryStatus {
    let finite = |x: f64| if x.is_finite() { x } else { 0.0 };
    pb::CanaryStatus {
        candidate_version: r.candidate,
        incumbent_version: r.incumbent,
        phase: match r.phase {
            Phase::Running => pb::CanaryPhase::Running,
            Phase::Promoted => pb::CanaryPhase::Promoted,
            Phase::RolledBack => pb::CanaryPhase::RolledBack,
            Phase::Aborted => pb::CanaryPhase::Aborted,
        } as i32,
        reason: r.reason,
        policy: Some(pb::CanaryPolicy {
            share: r.policy.share,
            min_episodes: r.policy.min_episodes,
            min_ticks: r.policy.min_ticks,
            guards: r
                .policy
                .guards
                .iter()
                .map(|g| pb::CanaryGuard {
                    metric: g.metric.name().into(),
                    max_degradation: g.max_degradation,
                })
                .collect(),
            max_duration_s: r.policy.max_duration.as_secs_f64(),
            alpha: r.policy.alpha,
            beta: r.policy.beta,
        }),
        elapsed_s: r.elapsed.as_secs_f64(),
        left_s: r.left.as_secs_f64(),
        incumbent_episodes: r.episodes[0],
        candidate_episodes: r.episodes[1],
        incumbent_ticks: r.ticks[0],
        candidate_ticks: r.ticks[1],
        guards: r
            .guards
            .into_iter()
            .map(|g| pb::CanaryGuardStatus {
                metric: g.guard.metric.name().into(),
                max_degradation: g.guard.max_degradation,
                incumbent_episodes: g.n[0],
                candidate_episodes: g.n[1],
                incumbent_mean: g.mean[0],
                candidate_mean: g.mean[1],
                difference: g.difference,
                // No value yet: an unbounded interval, sent as 0 with no episodes.
                lower: finite(g.lower),
                upper: finite(g.upper),
            })
            .collect(),
    }
}

impl From<SpoolError> for AdminError {
    fn from(e: SpoolError) -> Self {
        match e {
            SpoolError::TooLarge(n) => AdminError::TooLarge(n),
            e @ SpoolError::Io { .. } => AdminError::Internal(e.to_string()),
        }
    }
}

impl AdminApi {
    /// Receives a streamed checkpoint into a staging directory (removed
    /// when the returned guard drops).
    async fn receive(
        &self,
        first: pb::FileChunk,
        stream: &mut Streaming<pb::LoadWeightsRequest>,
    ) -> Result<Staged, Status> {
        let cfg = self.app.config();
        let root = cfg
            .upload_dir
            .clone()
            .unwrap_or_else(|| std::env::temp_dir().join("picket-uploads"));
        tokio::fs::create_dir_all(&root)
            .await
            .map_err(|e| AdminError::Internal(format!("cannot create {}: {e}", root.display())))?;
        let staging = Staged::new(root.join(staging_name()));
        tokio::fs::create_dir(staging.path()).await.map_err(|e| {
            AdminError::Internal(format!("cannot create {}: {e}", staging.path().display()))
        })?;
        let mut files: [Option<Spool>; 2] = [None, None];
        let mut total = 0u64;
        let mut next = Some(first);
        while let Some(chunk) = next.take() {
            let (slot, limit) = match chunk.name.as_str() {
                MANIFEST_FILE => (0, MAX_MANIFEST_BYTES),
                WEIGHTS_FILE => (1, cfg.max_upload_bytes),
                other => {
                    return Err(bad(format!(
                        "chunk.name: {other:?} is not {MANIFEST_FILE} or {WEIGHTS_FILE}"
                    ))
                    .into())
                }
            };
            let file = match &mut files[slot] {
                Some(f) => f,
                empty => empty.insert(
                    Spool::create(staging.path().join(&chunk.name), limit)
                        .await
                        .map_err(AdminError::from)?,
                ),
            };
            if chunk.offset != file.written() {
                return Err(bad(format!(
                    "chunk.offset: {} for {}, but {} bytes of it were received (chunks in order)",
                    chunk.offset,
                    chunk.name,
                    file.written()
                ))
                .into());
            }
            total += chunk.data.len() as u64;
            if total > cfg.max_upload_bytes {
                return Err(AdminError::TooLarge(cfg.max_upload_bytes).into());
            }
            file.append(&chunk.data).await.map_err(AdminError::from)?;
            // A transport error (e.g. a message over the size limit) keeps its own status.
            next = match stream.message().await? {
                None => None,
                Some(pb::LoadWeightsRequest {
                    item: Some(pb::load_weights_request::Item::Chunk(c)),
                    canary: None,
                }) => Some(c),
                Some(pb::LoadWeightsRequest {
                    canary: Some(_), ..
                }) => return Err(bad("canary: only on the stream's first message").into()),
                Some(_) => return Err(bad("a streamed checkpoint is chunks only").into()),
            };
        }
        for (file, name) in files.into_iter().zip([MANIFEST_FILE, WEIGHTS_FILE]) {
            let Some(f) = file else {
                return Err(bad(format!("the upload has no {name}")).into());
            };
            // The files stay until the staging directory goes.
            f.finish(false)
                .await
                .map_err(AdminError::from)?
                .staged
                .keep();
        }
        Ok(staging)
    }
}

#[tonic::async_trait]
impl PolicyAdmin for AdminApi {
    async fn load_weights(
        &self,
        req: Request<Streaming<pb::LoadWeightsRequest>>,
    ) -> Result<Response<pb::LoadWeightsResponse>, Status> {
        let mut stream = req.into_inner();
        let first = stream
            .message()
            .await?
            .ok_or_else(|| bad("an empty LoadWeights stream"))?;
        // Checked before any byte is staged or loaded.
        let canary = first.canary.map(canary_policy).transpose()?;
        let is_canary = canary.is_some();
        let first = first
            .item
            .ok_or_else(|| bad("item: the first message holds a path or a chunk"))?;
        let report = match first {
            pb::load_weights_request::Item::Path(p) => {
                if stream.message().await?.is_some() {
                    return Err(bad("a LoadWeights path request is exactly one message").into());
                }
                if p.is_empty() {
                    return Err(bad("path: must not be empty").into());
                }
                self.app.load_dir(Path::new(&p), p.clone(), canary).await?
            }
            pb::load_weights_request::Item::Chunk(c) => {
                let staging = self.receive(c, &mut stream).await?;
                let r = self
                    .app
                    .load_dir(staging.path(), "upload".into(), canary)
                    .await?;
                drop(staging);
                r
            }
        };
        Ok(Response::new(pb::LoadWeightsResponse {
            version: report.meta.version,
            previous_version: report.previous,
            weights_sha256: report.meta.weights_sha256,
            weights_bytes: report.meta.weights_bytes,
            load_ms: report.load_ms,
            warmup_ms: report.warmup_ms,
            canary: is_canary,
        }))
    }

    async fn get_canary(
        &self,
        _req: Request<pb::GetCanaryRequest>,
    ) -> Result<Response<pb::CanaryStatus>, Status> {
        let r = self.app.canary().ok_or_else(|| {
            AdminError::NotFound("no canary has run since the service started".into())
        })?;
        Ok(Response::new(canary_status(r)))
    }

    async fn control_canary(
        &self,
        req: Request<pb::ControlCanaryRequest>,
    ) -> Result<Response<pb::CanaryStatus>, Status> {
        let req = req.into_inner();
        let order = match pb::CanaryAction::try_from(req.action) {
            Ok(pb::CanaryAction::Promote) => CanaryOrder::Promote,
            Ok(pb::CanaryAction::Abort) => CanaryOrder::Abort,
            Ok(pb::CanaryAction::Extend) => {
                if !(req.extend_s > 0.0 && req.extend_s.is_finite()) {
                    return Err(bad(format!("extend_s: {} is not positive", req.extend_s)).into());
                }
                CanaryOrder::Extend(Duration::from_secs_f64(req.extend_s))
            }
            _ => {
                return Err(bad(format!(
                    "action: {} is not PROMOTE, ABORT or EXTEND",
                    req.action
                ))
                .into())
            }
        };
        let r = self.app.control_canary(order, &req.reason).await?;
        Ok(Response::new(canary_status(r)))
    }

    async fn list_versions(
        &self,
        _req: Request<pb::ListVersionsRequest>,
    ) -> Result<Response<pb::ListVersionsResponse>, Status> {
        let live = self.app.sessions().per_version();
        let candidate = self
            .app
            .canary()
            .filter(|r| r.phase == Phase::Running)
            .map(|r| r.candidate);
        let versions = self
            .app
            .models()
            .list()
            .into_iter()
            .map(|l| pb::VersionInfo {
                live_sessions: live.get(&l.meta.version).copied().unwrap_or(0) as u64,
                canary_candidate: candidate.as_deref() == Some(l.meta.version.as_str()),
                version: l.meta.version,
                parent: l.meta.parent.unwrap_or_default(),
                step: l.meta.step,
                weights_sha256: l.meta.weights_sha256,
                source: l.meta.source,
                loaded_unix_ms: l.meta.loaded_unix_ms,
                serving: l.serving,
                architecture: l.meta.architecture,
                kept: l.kept,
                weights_bytes: l.meta.weights_bytes,
            })
            .collect();
        Ok(Response::new(pb::ListVersionsResponse { versions }))
    }

    async fn rollback(
        &self,
        req: Request<pb::RollbackRequest>,
    ) -> Result<Response<pb::RollbackResponse>, Status> {
        let v = req.into_inner().version;
        let (version, previous_version) = self
            .app
            .rollback((!v.is_empty()).then_some(v.as_str()))
            .await?;
        Ok(Response::new(pb::RollbackResponse {
            version,
            previous_version,
        }))
    }

    async fn set_override(
        &self,
        req: Request<pb::SetOverrideRequest>,
    ) -> Result<Response<pb::SetOverrideResponse>, Status> {
        let r = req.into_inner();
        let target = match r.target {
            Some(pb::set_override_request::Target::SwarmId(s)) => {
                if s.is_empty() || s.len() > MAX_ID_BYTES {
                    return Err(AdminError::BadRequest(format!(
                        "swarm_id: must be 1 to {} bytes",
                        MAX_ID_BYTES
                    ))
                    .into());
                }
                Target::Swarm(s)
            }
            Some(pb::set_override_request::Target::All(true)) => Target::All,
            _ => {
                return Err(
                    AdminError::BadRequest("target: give swarm_id or all = true".into()).into(),
                )
            }
        };
        let order = match pb::OverrideAction::try_from(r.action) {
            Ok(pb::OverrideAction::Defensive) => Some(Order::Defensive),
            Ok(pb::OverrideAction::Hold) => Some(Order::Hold),
            Ok(pb::OverrideAction::Release) => None,
            _ => {
                return Err(
                    AdminError::BadRequest("action: DEFENSIVE, HOLD or RELEASE".into()).into(),
                )
            }
        };
        let (n, all) = self.app.set_override(&target, order, &r.reason);
        Ok(Response::new(pb::SetOverrideResponse {
            swarm_overrides: n as u32,
            all: order_to_proto(all) as i32,
        }))
    }

    type WatchAlertsStream = Pin<Box<dyn Stream<Item = Result<pb::Alert, Status>> + Send>>;

    async fn watch_alerts(
        &self,
        _req: Request<pb::WatchAlertsRequest>,
    ) -> Result<Response<Self::WatchAlertsStream>, Status> {
        use tokio::sync::broadcast::error::RecvError;
        let mut rx = self.app.alerts().subscribe();
        let (tx, out) = tokio::sync::mpsc::channel(64);
        tokio::spawn(async move {
            loop {
                let item = match rx.recv().await {
                    Ok(a) => alert_to_proto(a),
                    Err(RecvError::Lagged(n)) => pb::Alert {
                        kind: pb::AlertKind::Lagged as i32,
                        message: format!("this watcher missed {n} alerts"),
                        unix_ms: wire::unix_ms(),
                        count: n,
                        ..Default::default()
                    },
                    Err(RecvError::Closed) => break,
                };
                if tx.send(Ok(item)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn get_swarm(
        &self,
        req: Request<pb::GetSwarmRequest>,
    ) -> Result<Response<pb::SwarmStatus>, Status> {
        let swarm_id = req.into_inner().swarm_id;
        let Some(status) = self.app.sessions().status(&swarm_id) else {
            return Err(AdminError::NotFound(format!("swarm {swarm_id:?} has no session")).into());
        };
        let episode_id = status.episode_id;
        let (engaged, anomalous, rate, last_tick, hvu_damage) = {
            let g = wire::lock(&status.guard);
            (
                g.engaged(),
                g.anomalous(),
                g.rate(),
                g.last_tick.unwrap_or(0),
                g.hvu_damage,
            )
        };
        let last = wire::lock(&status.answer).clone();
        Ok(Response::new(pb::SwarmStatus {
            operator_override: order_to_proto(self.app.override_for(&swarm_id)) as i32,
            swarm_id,
            episode_id,
            mode: last.mode.map_or(0, |m| mode_to_proto(m) as i32),
            damage_rate: rate.unwrap_or(0.0),
            damage_rate_known: rate.is_some(),
            monitor_engaged: engaged,
            anomalous,
            model_version: last.version,
            window_fill: last.window_fill,
            last_tick,
            hvu_damage: f64::from(hvu_damage),
            attention: last
                .attention
                .iter()
                .map(wire::convert::attention_to_proto)
                .collect(),
            attention_tick: last.attention_tick,
        }))
    }
}

/// Serves `PolicyAdmin` (and health) on `listener` until `shutdown`
/// resolves, then drains.
pub async fn serve(
    app: Arc<App>,
    listener: TcpListener,
    token: AdminToken,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let cfg = app.config().clone();
    let (health, health_service) = tonic_health::server::health_reporter();
    type Server =
        PolicyAdminServer<tonic::service::interceptor::InterceptedService<AdminApi, Auth>>;
    health.set_serving::<Server>().await;
    let api = PolicyAdminServer::new(AdminApi { app })
        .max_decoding_message_size(cfg.admin_max_message_bytes);
    let api = tonic::service::interceptor::InterceptedService::new(api, Auth(token));
    let signal = async move {
        shutdown.await;
        health.set_not_serving::<Server>().await;
    };
    with_tls(tonic::transport::Server::builder(), cfg.admin_tls())?
        .add_service(health_service)
        .add_service(api)
        .serve_with_incoming_shutdown(incoming(listener), signal)
        .await
        .context("admin gRPC server failed")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_match_only_themselves() {
        let t = AdminToken::new("  correct-horse-battery-staple\n").unwrap();
        assert!(t.matches(b"correct-horse-battery-staple"));
        assert!(!t.matches(b"correct-horse-battery-stapl"));
        assert!(!t.matches(b""));
        assert!(AdminToken::new("short").is_err());
        assert!(AdminToken::new("has a space in the middle").is_err());
    }
}
