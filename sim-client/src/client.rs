//! The gRPC side of the sim client: a `PolicyService` client that sends the
//! `x-swarm-id` routing header and a per-call deadline, and an in-process
//! policy service started on `127.0.0.1:0` for `--spawn` runs and tests.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_client::PolicyServiceClient;
use tonic::transport::{Channel, Endpoint};

/// The routing header the service checks against `ActRequest.swarm_id`.
pub const SWARM_HEADER: &str = "x-swarm-id";

/// A cheap-to-clone client of one policy service (one HTTP/2 connection).
#[derive(Clone)]
pub struct PolicyClient {
    inner: PolicyServiceClient<Channel>,
    deadline: Duration,
}

impl PolicyClient {
    /// Connects to `url` (e.g. `http://127.0.0.1:50051`); every `Act` carries
    /// `deadline` as its gRPC timeout.
    pub async fn connect(url: &str, deadline: Duration) -> anyhow::Result<PolicyClient> {
        let channel = Endpoint::from_shared(url.to_string())
            .with_context(|| format!("bad server url {url:?}"))?
            .tcp_nodelay(true)
            .connect_timeout(Duration::from_secs(10))
            .connect()
            .await
            .with_context(|| format!("cannot connect to {url}"))?;
        Ok(PolicyClient {
            inner: PolicyServiceClient::new(channel),
            deadline,
        })
    }

    /// The per-call deadline.
    pub fn deadline(&self) -> Duration {
        self.deadline
    }

    /// One tick: `Act` with the routing header and the deadline.
    pub async fn act(&mut self, req: pb::ActRequest) -> Result<pb::ActResponse, tonic::Status> {
        let swarm = tonic::metadata::MetadataValue::try_from(req.swarm_id.as_str())
            .map_err(|_| tonic::Status::invalid_argument("swarm_id is not a valid header value"))?;
        let mut r = tonic::Request::new(req);
        r.metadata_mut().insert(SWARM_HEADER, swarm);
        r.set_timeout(self.deadline);
        Ok(self.inner.act(r).await?.into_inner())
    }

    /// Frees the episode's session on the service.
    pub async fn end_episode(
        &mut self,
        swarm_id: &str,
        episode_id: &str,
    ) -> Result<pb::EndEpisodeResponse, tonic::Status> {
        let mut r = tonic::Request::new(pb::EndEpisodeRequest {
            swarm_id: swarm_id.to_string(),
            episode_id: episode_id.to_string(),
        });
        if let Ok(v) = tonic::metadata::MetadataValue::try_from(swarm_id) {
            r.metadata_mut().insert(SWARM_HEADER, v);
        }
        r.set_timeout(Duration::from_secs(5));
        Ok(self.inner.end_episode(r).await?.into_inner())
    }
}

/// The bundled, seeded (untrained) checkpoint, relative to the repository root.
pub fn default_checkpoint() -> PathBuf {
    PathBuf::from("checkpoints/default")
}

/// A policy service running inside this process on loopback.
pub struct SpawnedService {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Its application state (sessions, model).
    pub app: Arc<service::App>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    done: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

impl SpawnedService {
    /// Starts the real service with `cfg` (its `checkpoint` is loaded) on
    /// `127.0.0.1:0`. Must be called inside a tokio runtime.
    pub async fn start(cfg: service::config::ServiceConfig) -> anyhow::Result<SpawnedService> {
        cfg.validate()?;
        let model = service::load_model(&cfg.checkpoint)?;
        let app = service::App::new(cfg, model)?;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .context("cannot bind 127.0.0.1:0")?;
        let addr = listener.local_addr()?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let done = tokio::spawn(service::server::serve(app.clone(), listener, async move {
            let _ = stopped.await;
        }));
        Ok(SpawnedService {
            addr,
            app,
            stop: Some(stop),
            done: Some(done),
        })
    }

    /// Starts the service with default settings serving `checkpoint`.
    pub async fn start_with_checkpoint(checkpoint: &Path) -> anyhow::Result<SpawnedService> {
        let cfg = service::config::ServiceConfig {
            checkpoint: checkpoint.to_path_buf(),
            ..Default::default()
        };
        Self::start(cfg).await
    }

    /// `http://ADDR`, for [`PolicyClient::connect`].
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Stops accepting, drains in-flight calls, and waits for the server to end.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.done.take() {
            Some(h) => h.await.context("service task panicked")?,
            None => Ok(()),
        }
    }
}

impl Drop for SpawnedService {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}
