//! Shared helpers of the end-to-end tests: start the real policy service
//! in-process on `127.0.0.1:0`, connect real tonic clients, and make
//! observations from the real simulator.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use domain::SwarmTick;
use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_client::PolicyServiceClient;
use service::config::ServiceConfig;
use service::spawn::InProcess;
use tonic::transport::Channel;

/// The bundled default checkpoint.
pub fn default_checkpoint() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/default")
}

/// The admin token the tests' services accept.
pub const ADMIN_TOKEN: &str = "test-admin-token-0123456789";

/// A running in-process service (`service::spawn::InProcess`: its `addr`,
/// `admin_addr`, `app` and `begin_shutdown` through `Deref`) with the
/// tests' client helpers.
pub struct Running(InProcess);

impl std::ops::Deref for Running {
    type Target = InProcess;

    fn deref(&self) -> &InProcess {
        &self.0
    }
}

impl Running {
    /// Shuts down and waits for the drain; the server's own result.
    pub async fn stop(self) -> anyhow::Result<()> {
        self.0.shutdown().await
    }

    /// An admin client (no token attached; see [`admin_request`]).
    pub async fn admin(&self) -> proto::admin::v1::policy_admin_client::PolicyAdminClient<Channel> {
        let addr = self.admin_addr.expect("started with the admin API");
        proto::admin::v1::policy_admin_client::PolicyAdminClient::connect(format!("http://{addr}"))
            .await
            .expect("connect to the admin API")
    }

    /// What `ListVersions` lists now.
    pub async fn versions(&self) -> Vec<proto::admin::v1::VersionInfo> {
        self.admin()
            .await
            .list_versions(admin_request(proto::admin::v1::ListVersionsRequest {}))
            .await
            .expect("ListVersions answers")
            .into_inner()
            .versions
    }

    /// A client with the default settings.
    pub async fn client(&self) -> PolicyServiceClient<Channel> {
        PolicyServiceClient::connect(format!("http://{}", self.addr))
            .await
            .expect("connect to the service")
    }
}

/// Starts the service with `cfg` (its checkpoint defaults to the bundled one).
pub async fn start(cfg: ServiceConfig) -> Running {
    start_with(cfg, None).await
}

/// Starts the service with its admin API on a second loopback listener,
/// accepting [`ADMIN_TOKEN`].
pub async fn start_with_admin(cfg: ServiceConfig) -> Running {
    let token = service::admin::AdminToken::new(ADMIN_TOKEN).expect("valid token");
    start_with(cfg, Some(token)).await
}

async fn start_with(mut cfg: ServiceConfig, token: Option<service::admin::AdminToken>) -> Running {
    if cfg.checkpoint == ServiceConfig::default().checkpoint {
        cfg.checkpoint = default_checkpoint();
    }
    Running(
        InProcess::start(cfg, token)
            .await
            .expect("start the service"),
    )
}

/// The `LoadWeights` requests that stream the checkpoint at `dir` in
/// chunks of at most `chunk` bytes (as `picket-service admin upload` does).
pub fn checkpoint_upload(
    dir: &std::path::Path,
    chunk: usize,
) -> Vec<proto::admin::v1::LoadWeightsRequest> {
    use policy::checkpoint::{MANIFEST_FILE, WEIGHTS_FILE};
    wire::upload::checkpoint_requests(dir, &[MANIFEST_FILE, WEIGHTS_FILE], chunk)
        .expect("read the checkpoint")
}

/// A request carrying the tests' admin token.
pub fn admin_request<T>(msg: T) -> tonic::Request<T> {
    wire::net::authorized(msg, ADMIN_TOKEN).expect("valid header")
}

/// A directory under the system's temporary directory, removed when dropped.
pub struct TempDir(pub PathBuf);

impl TempDir {
    /// A new empty directory named after `name` (unique per process and call).
    pub fn new(name: &str) -> TempDir {
        use std::sync::atomic::{AtomicU64, Ordering};
        static N: AtomicU64 = AtomicU64::new(0);
        let p = std::env::temp_dir().join(format!(
            "picket-test-{name}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&p).expect("create temp dir");
        TempDir(p)
    }

    /// A path inside it.
    pub fn join(&self, p: &str) -> PathBuf {
        self.0.join(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The bundled checkpoint's version.
pub fn default_version() -> String {
    policy::checkpoint::read_manifest(&default_checkpoint())
        .expect("bundled manifest")
        .version
}

/// The bundled checkpoint's architecture.
pub fn default_config() -> policy::ModelConfig {
    policy::checkpoint::read_manifest(&default_checkpoint())
        .expect("bundled manifest")
        .config
}

/// Writes a seeded checkpoint of the bundled checkpoint's architecture as
/// `version` at `dir`.
pub fn write_checkpoint(dir: &std::path::Path, version: &str, seed: u64) {
    let cfg = default_config();
    let vm = policy::checkpoint::seeded_weights(&cfg, seed).expect("seeded weights");
    policy::checkpoint::save(dir, policy::checkpoint::Manifest::new(version, cfg), &vm)
        .expect("save checkpoint");
}

/// LoadWeights of the server-side directory `dir`.
pub async fn load_path(
    svc: &Running,
    dir: &std::path::Path,
) -> Result<proto::admin::v1::LoadWeightsResponse, tonic::Status> {
    load_canary(svc, dir, None).await
}

/// LoadWeights of the server-side directory `dir`, as a canary with `canary`.
pub async fn load_canary(
    svc: &Running,
    dir: &std::path::Path,
    canary: Option<proto::admin::v1::CanaryPolicy>,
) -> Result<proto::admin::v1::LoadWeightsResponse, tonic::Status> {
    let req = proto::admin::v1::LoadWeightsRequest {
        item: Some(proto::admin::v1::load_weights_request::Item::Path(
            dir.display().to_string(),
        )),
        canary,
    };
    svc.admin()
        .await
        .load_weights(admin_request(tokio_stream::iter(vec![req])))
        .await
        .map(|r| r.into_inner())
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
    wire::convert::request_from_tick(t)
}

/// A unary `Act` request carrying the routing header.
pub fn with_header(req: pb::ActRequest) -> tonic::Request<pb::ActRequest> {
    let swarm = req.swarm_id.clone();
    let mut r = tonic::Request::new(req);
    r.metadata_mut().insert(
        wire::net::SWARM_HEADER,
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

/// The bundled checkpoint's weights under version `version`, written at
/// `dir` (a candidate exactly as good as the serving one).
pub fn copy_bundled_as(dir: &std::path::Path, version: &str) {
    use policy::checkpoint::{MANIFEST_FILE, WEIGHTS_FILE};
    let src = default_checkpoint();
    std::fs::create_dir_all(dir).expect("checkpoint directory");
    std::fs::copy(src.join(WEIGHTS_FILE), dir.join(WEIGHTS_FILE)).expect("copy the weights");
    let text = std::fs::read_to_string(src.join(MANIFEST_FILE)).expect("bundled manifest");
    let mut manifest: serde_json::Value = serde_json::from_str(&text).expect("manifest JSON");
    manifest["version"] = version.into();
    std::fs::write(
        dir.join(MANIFEST_FILE),
        serde_json::to_string_pretty(&manifest).expect("manifest JSON"),
    )
    .expect("write the manifest");
}

/// Plays one real 4v3 episode (seed `seed`) as `swarm`/`episode`, the
/// simulator's escorts steered by the service's answers (every call must
/// succeed; `on_answer` sees each), then ends it with its outcome.
pub async fn play_episode(
    c: &mut PolicyServiceClient<Channel>,
    swarm: &str,
    episode: &str,
    seed: u64,
    mut on_answer: impl FnMut(&pb::ActResponse),
) {
    let mut env = sim::Env::new(sim::Preset::V4v3.config(), seed).expect("preset");
    loop {
        let mut tick = env.observation().clone();
        tick.swarm_id = swarm.into();
        tick.episode_id = episode.into();
        let r = c
            .act(request(&tick))
            .await
            .expect("no call fails")
            .into_inner();
        on_answer(&r);
        let actions = wire::convert::actions_from_response(&r, &tick).expect("actions");
        if env.step(&actions).done {
            break;
        }
    }
    let outcome = match env.summary().outcome {
        Some(sim::Outcome::Success) => pb::EpisodeOutcome::Won,
        Some(sim::Outcome::HvuDestroyed) => pb::EpisodeOutcome::HvuDestroyed,
        Some(sim::Outcome::Timeout) => pb::EpisodeOutcome::Timeout,
        None => pb::EpisodeOutcome::Unspecified,
    };
    let ended = c
        .end_episode(pb::EndEpisodeRequest {
            swarm_id: swarm.into(),
            episode_id: episode.into(),
            outcome: outcome as i32,
        })
        .await
        .expect("EndEpisode")
        .into_inner();
    assert!(ended.ended, "{swarm} {episode} had a session");
}
