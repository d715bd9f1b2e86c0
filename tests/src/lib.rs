//! Shared helpers of the end-to-end tests: start the real policy service
//! in-process on `127.0.0.1:0`, connect real tonic clients, and make
//! observations from the real simulator.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use domain::SwarmTick;
use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_client::PolicyServiceClient;
use service::config::ServiceConfig;
use tokio::sync::oneshot;
use tonic::transport::Channel;

/// The bundled default checkpoint.
pub fn default_checkpoint() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/default")
}

/// A running in-process service.
pub struct Running {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Its shared state (sessions, model).
    pub shared: Arc<service::Shared>,
    stop: Option<oneshot::Sender<()>>,
    /// Resolves when the server has drained and stopped.
    pub done: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl Running {
    /// Begins graceful shutdown.
    pub fn shutdown(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }

    /// A client with the default settings.
    pub async fn client(&self) -> PolicyServiceClient<Channel> {
        PolicyServiceClient::connect(format!("http://{}", self.addr))
            .await
            .expect("connect to the service")
    }
}

/// Starts the service with `cfg` (its checkpoint defaults to the bundled one).
pub async fn start(mut cfg: ServiceConfig) -> Running {
    if cfg.checkpoint == ServiceConfig::default().checkpoint {
        cfg.checkpoint = default_checkpoint();
    }
    let model = service::load_model(&cfg.checkpoint).expect("load checkpoint");
    let shared = service::Shared::new(cfg, model).expect("start service");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind loopback");
    let addr = listener.local_addr().expect("local addr");
    let (stop, stopped) = oneshot::channel::<()>();
    let done = tokio::spawn(service::server::serve(
        shared.clone(),
        listener,
        async move {
            let _ = stopped.await;
        },
    ));
    Running {
        addr,
        shared,
        stop: Some(stop),
        done,
    }
}

/// A simulated 4v3 benchmark episode's first `n` observations, labelled with
/// `swarm` and `episode`, escorts driven by the scripted controller.
pub fn sim_ticks(swarm: &str, episode: &str, n: usize, seed: u64) -> Vec<SwarmTick> {
    use sim::EscortController;
    let cfg = sim::Preset::V4v3.config();
    let mut env = sim::Env::new(cfg.clone(), seed).expect("valid preset");
    let mut ctrl = sim::ScriptedEscort::new(&cfg);
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut t = env.observation().clone();
        t.swarm_id = swarm.into();
        t.episode_id = episode.into();
        t.tick = i as u64;
        let actions = ctrl.act(&t);
        out.push(t);
        env.step(&actions);
    }
    out
}

/// The request for a tick.
pub fn request(t: &SwarmTick) -> pb::ActRequest {
    service::convert::request_from_tick(t)
}

/// A unary `Act` request carrying the routing header.
pub fn with_header(req: pb::ActRequest) -> tonic::Request<pb::ActRequest> {
    let swarm = req.swarm_id.clone();
    let mut r = tonic::Request::new(req);
    r.metadata_mut().insert(
        service::server::SWARM_HEADER,
        swarm.parse().expect("ascii swarm id"),
    );
    r
}

/// Polls `cond` every few milliseconds until it holds or `within` passes.
pub async fn eventually(within: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let until = Instant::now() + within;
    while Instant::now() < until {
        if cond() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    cond()
}
