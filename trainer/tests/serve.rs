//! `trainer serve` over real gRPC on loopback with real files: an upload is
//! acknowledged only once it is on disk and valid; corrupt, empty and
//! malformed uploads are refused with INVALID_ARGUMENT and leave nothing
//! in the episode directory; a restarted trainer resumes from its
//! checkpoint and sees every acknowledged episode; a pushed checkpoint is
//! served by a real policy service (its version in `ActResponse`), and a
//! push with a wrong token is refused and reported. `trainer train --push`
//! pushes its checkpoints too.
//!
//! Settings are tiny (no warm start, no pretraining, a few updates of a
//! 32-transition batch, no evaluation) so each test takes seconds.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use proto::trainer::v1 as pb;
use proto::trainer::v1::trainer_service_client::TrainerServiceClient;
use sha2::Digest;
use tonic::transport::Channel;
use trainer::push::PushTarget;
use trainer::serve::ServeOptions;
use trainer::train::{Rollouts, RunOptions};

mod common;

/// Records `episodes` scripted 4v3 episodes of at most `ticks` ticks.
async fn record(path: &Path, episodes: u64, ticks: u64, seed: u64) {
    common::record(path, episodes, ticks, seed, "serve").await;
}

fn tiny_config() -> trainer::TrainConfig {
    let mut cfg = trainer::TrainConfig::preset("cpu").unwrap();
    cfg.algorithm.batch = 32;
    cfg.algorithm.segment = 8;
    cfg.data.warmup_episodes = 0;
    cfg.data.pretrain_updates = 0;
    cfg.data.dagger_rounds = 0;
    cfg.schedule.eval_episodes = 0;
    cfg
}

fn options(root: &Path, push: Option<PushTarget>) -> ServeOptions {
    ServeOptions {
        run: RunOptions {
            config: tiny_config(),
            out: root.join("out"),
            seed: 5,
            resume: None,
            init_from: None,
            episodes_dir: None,
            command: "trainer serve (test)".into(),
            progress: false,
            push,
            rollouts: Rollouts::LoggedOnly,
            length: trainer::train::RunLength::default(),
        },
        episodes_dir: root.join("episodes"),
        updates_per_cycle: 2,
        cycles: None,
        poll: Duration::from_millis(50),
        max_upload_bytes: 64 << 20,
    }
}

/// A trainer serving on loopback.
struct Trainer {
    addr: SocketAddr,
    stop: tokio::sync::watch::Sender<bool>,
    done: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl Trainer {
    async fn start(opts: ServeOptions) -> Trainer {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, mut rx) = tokio::sync::watch::channel(false);
        let done = tokio::spawn(trainer::serve::serve(opts, listener, async move {
            let _ = rx.wait_for(|v| *v).await;
        }));
        Trainer { addr, stop, done }
    }

    async fn client(&self) -> TrainerServiceClient<Channel> {
        TrainerServiceClient::connect(format!("http://{}", self.addr))
            .await
            .unwrap()
    }

    async fn status(&self) -> pb::StatusResponse {
        self.client()
            .await
            .status(pb::StatusRequest {})
            .await
            .unwrap()
            .into_inner()
    }

    /// Polls the status until `cond` holds (panics after `within`).
    async fn until(
        &self,
        within: Duration,
        what: &str,
        cond: impl Fn(&pb::StatusResponse) -> bool,
    ) -> pb::StatusResponse {
        let end = Instant::now() + within;
        loop {
            let s = self.status().await;
            if cond(&s) {
                return s;
            }
            assert!(Instant::now() < end, "timed out waiting for {what}: {s:?}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    async fn shutdown(self) {
        let _ = self.stop.send(true);
        self.done.await.unwrap().unwrap();
    }
}

async fn upload(
    t: &Trainer,
    reqs: Vec<pb::UploadEpisodesRequest>,
) -> Result<pb::UploadEpisodesResponse, tonic::Status> {
    t.client()
        .await
        .upload_episodes(tokio_stream::iter(reqs))
        .await
        .map(tonic::Response::into_inner)
}

fn header(name: &str) -> pb::UploadEpisodesRequest {
    pb::UploadEpisodesRequest {
        item: Some(pb::upload_episodes_request::Item::Header(
            pb::UploadHeader {
                file_name: name.into(),
                size: 0,
                sha256: String::new(),
            },
        )),
    }
}

fn chunk(data: &[u8]) -> pb::UploadEpisodesRequest {
    pb::UploadEpisodesRequest {
        item: Some(pb::upload_episodes_request::Item::Chunk(data.to_vec())),
    }
}

/// Every entry of `dir`, hidden ones included.
fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn sha256_hex(bytes: &[u8]) -> String {
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_is_acknowledged_once_on_disk_and_valid() {
    let root = tempfile::tempdir().unwrap();
    let src = root.path().join("fleet-a.mcap");
    record(&src, 2, 40, 100).await;
    let bytes = std::fs::read(&src).unwrap();
    let t = Trainer::start(options(root.path(), None)).await;

    let reqs = wire::upload::episode_requests(&src, 4096).unwrap();
    assert!(reqs.len() > 2, "streamed in several chunks");
    let ack = upload(&t, reqs.clone()).await.unwrap();
    // At the moment of the answer the file is in place, complete, readable
    // by the trainer's ingestion, and nothing temporary is left.
    let sha = sha256_hex(&bytes);
    assert_eq!(ack.stored_name, format!("fleet-a.{}.mcap", &sha[..16]));
    assert_eq!(
        (ack.sha256.as_str(), ack.bytes),
        (sha.as_str(), bytes.len() as u64)
    );
    let dir = root.path().join("episodes");
    assert_eq!(entries(&dir), vec![ack.stored_name.clone()]);
    assert_eq!(std::fs::read(dir.join(&ack.stored_name)).unwrap(), bytes);
    let report = trainer::ingest::directory(
        &dir,
        &policy::config::TacticsConfig::default(),
        &wire::Limits::default(),
    )
    .unwrap();
    assert_eq!(report.episodes.len(), 2);
    assert_eq!(ack.episodes, 2);
    let transitions: usize = report.episodes.iter().map(|e| e.transitions()).sum();
    assert_eq!(ack.transitions, transitions as u64);
    assert!(!ack.truncated && !ack.duplicate, "{ack:?}");

    // The learner takes exactly those episodes, once, and learns a cycle.
    let s = t
        .until(Duration::from_secs(120), "a cycle", |s| s.cycles >= 1)
        .await;
    assert_eq!((s.episodes_ingested, s.files_ingested), (2, 1));
    assert_eq!(s.replay_transitions, transitions as u64);
    let ck = s.last_checkpoint.expect("a checkpoint");
    assert!(Path::new(&ck.path).join("manifest.json").is_file());
    let listed = t
        .client()
        .await
        .list_checkpoints(pb::ListCheckpointsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(listed.checkpoints.iter().any(|c| c.version == ck.version));

    // The same bytes again: acknowledged as a duplicate, stored once.
    let again = upload(&t, reqs).await.unwrap();
    assert!(again.duplicate);
    assert_eq!(again.stored_name, ack.stored_name);
    assert_eq!(entries(&dir).len(), 1);
    assert_eq!(t.status().await.episodes_ingested, 2);
    t.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corrupt_empty_and_malformed_uploads_are_refused_and_leave_nothing() {
    let root = tempfile::tempdir().unwrap();
    let src = root.path().join("good.mcap");
    record(&src, 1, 30, 7).await;
    let good = std::fs::read(&src).unwrap();
    let t = Trainer::start(options(root.path(), None)).await;
    let refused = |r: Result<pb::UploadEpisodesResponse, tonic::Status>| {
        let s = r.expect_err("refused");
        assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
        s.message().to_string()
    };

    let m = refused(
        upload(
            &t,
            vec![header("junk.mcap"), chunk(b"not an mcap file at all")],
        )
        .await,
    );
    assert!(m.contains("junk.mcap has no usable episode"), "{m}");
    let m = refused(upload(&t, vec![header("empty.mcap")]).await);
    assert!(m.contains("empty"), "{m}");
    // Cut inside the first episode's chunk: readable MCAP framing, no episode.
    let m = refused(upload(&t, vec![header("cut.mcap"), chunk(&good[..good.len() / 3])]).await);
    assert!(m.contains("no usable episode"), "{m}");
    let m = refused(upload(&t, vec![header("../escape.mcap"), chunk(&good)]).await);
    assert!(m.contains("file_name"), "{m}");
    let m = refused(upload(&t, vec![header(".hidden.mcap"), chunk(&good)]).await);
    assert!(m.contains("must not start with '.'"), "{m}");
    let m = refused(upload(&t, vec![chunk(&good)]).await);
    assert!(m.contains("header"), "{m}");
    let mut bad_sha = wire::upload::episode_requests(&src, 1 << 20).unwrap();
    if let Some(pb::upload_episodes_request::Item::Header(h)) = &mut bad_sha[0].item {
        h.sha256 = "0".repeat(64);
    }
    let m = refused(upload(&t, bad_sha).await);
    assert!(m.contains("sha256"), "{m}");

    let dir = root.path().join("episodes");
    assert!(entries(&dir).is_empty(), "{:?}", entries(&dir));
    let s = t.status().await;
    assert_eq!((s.episodes_ingested, s.files_ingested), (0, 0));
    // The learner thread may still be starting; it must settle on waiting.
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut phase = s.phase;
    while phase != "waiting for episodes" && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
        phase = t.status().await.phase;
    }
    assert_eq!(phase, "waiting for episodes");
    let s = t.status().await;
    assert_eq!((s.episodes_ingested, s.files_ingested), (0, 0));
    t.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_resumes_and_sees_every_acknowledged_episode() {
    let root = tempfile::tempdir().unwrap();
    let (a, b) = (root.path().join("a.mcap"), root.path().join("b.mcap"));
    record(&a, 2, 30, 1).await;
    record(&b, 3, 30, 50).await;
    let t = Trainer::start(options(root.path(), None)).await;
    let mut acked = 0;
    for f in [&a, &b] {
        let r = upload(&t, wire::upload::episode_requests(f, 1 << 20).unwrap())
            .await
            .unwrap();
        acked += u64::from(r.episodes);
    }
    // A file dropped into the directory the way writers should: hidden, then renamed.
    let dir = root.path().join("episodes");
    let dropped = root.path().join("dropped.mcap");
    record(&dropped, 1, 30, 77).await;
    std::fs::copy(&dropped, dir.join(".dropped.mcap.part")).unwrap();
    std::fs::rename(dir.join(".dropped.mcap.part"), dir.join("dropped.mcap")).unwrap();
    let total = acked + 1;
    let s = t
        .until(Duration::from_secs(120), "every episode and a cycle", |s| {
            s.episodes_ingested == total && s.cycles >= 1
        })
        .await;
    let before = s.last_checkpoint.expect("a checkpoint");
    t.shutdown().await;

    let t = Trainer::start(options(root.path(), None)).await;
    let s = t
        .until(
            Duration::from_secs(120),
            "the re-ingest and the resume",
            |s| s.episodes_ingested == total && s.phase != "starting",
        )
        .await;
    assert_eq!(s.files_ingested, 3);
    assert!(
        s.resumed_from
            .ends_with(&format!("step-{:07}", before.step)),
        "{s:?}"
    );
    assert!(s.updates >= before.step, "resumed counters: {s:?}");
    let s = t
        .until(Duration::from_secs(120), "a resumed cycle", |s| {
            s.cycles >= 1
        })
        .await;
    let after = s.last_checkpoint.unwrap();
    assert_eq!(after.step, before.step + 2);
    assert_eq!(after.parent, before.version);
    t.shutdown().await;
}

fn token_file(dir: &Path, token: &str) -> PathBuf {
    let p = dir.join("token");
    std::fs::write(&p, format!("{token}\n")).unwrap();
    p
}

/// A real policy service with its admin API, serving seeded weights of the
/// trainer's architecture.
async fn policy_service(root: &Path) -> tests::Running {
    let dir = root.join("initial");
    let model = tiny_config().model;
    let weights = policy::checkpoint::seeded_weights(&model, 7).unwrap();
    policy::checkpoint::save(
        &dir,
        policy::checkpoint::Manifest::new("initial", model),
        &weights,
    )
    .unwrap();
    let cfg = service::config::ServiceConfig {
        checkpoint: dir,
        ..Default::default()
    };
    tests::start_with_admin(cfg).await
}

async fn served_version(svc: &tests::Running, swarm: &str) -> String {
    let ticks = tests::sim_ticks(swarm, "e1", 1, 3);
    svc.client()
        .await
        .act(tests::with_header(tests::request(&ticks[0])))
        .await
        .unwrap()
        .into_inner()
        .model_version
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pushed_checkpoint_is_served_and_a_wrong_token_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let svc = policy_service(root.path()).await;
    let admin = format!("http://{}", svc.admin_addr.unwrap());
    let initial = served_version(&svc, "before").await;
    let src = root.path().join("fleet.mcap");
    record(&src, 2, 40, 9).await;

    // A wrong token: refused by the service, reported, and training goes on.
    let wrong_root = root.path().join("wrong");
    std::fs::create_dir_all(&wrong_root).unwrap();
    let wrong = PushTarget::from_file(
        &admin,
        &token_file(&wrong_root, "not-the-admin-token-0123"),
        None,
    )
    .unwrap();
    let t = Trainer::start(options(&wrong_root, Some(wrong))).await;
    upload(&t, wire::upload::episode_requests(&src, 1 << 20).unwrap())
        .await
        .unwrap();
    let s = t
        .until(Duration::from_secs(120), "a refused push", |s| {
            s.last_push.is_some()
        })
        .await;
    let p = s.last_push.unwrap();
    assert!(!p.ok, "{p:?}");
    assert_eq!(p.code, "UNAUTHENTICATED", "{p:?}");
    assert_eq!((p.succeeded, p.failed), (0, 1));
    assert_eq!(p.version, s.last_checkpoint.unwrap().version);
    assert_eq!(served_version(&svc, "after-wrong").await, initial);
    // Still learning after the failed push: new episodes, a new cycle, a new refusal.
    let more = root.path().join("more.mcap");
    record(&more, 1, 40, 90).await;
    upload(&t, wire::upload::episode_requests(&more, 1 << 20).unwrap())
        .await
        .unwrap();
    let s = t
        .until(Duration::from_secs(120), "a second cycle", |s| {
            s.last_push.as_ref().is_some_and(|p| p.failed == 2)
        })
        .await;
    assert_eq!(s.cycles, 2);
    t.shutdown().await;

    // The right token: the service serves the pushed version.
    let right =
        PushTarget::from_file(&admin, &token_file(root.path(), tests::ADMIN_TOKEN), None).unwrap();
    let t = Trainer::start(options(root.path(), Some(right))).await;
    upload(&t, wire::upload::episode_requests(&src, 1 << 20).unwrap())
        .await
        .unwrap();
    let s = t
        .until(Duration::from_secs(120), "a push", |s| {
            s.last_push.is_some()
        })
        .await;
    let p = s.last_push.unwrap();
    assert!(p.ok, "{p:?}");
    assert_eq!(
        (p.code.as_str(), p.message.as_str()),
        ("OK", initial.as_str())
    );
    assert_eq!(served_version(&svc, "after-push").await, p.version);
    t.shutdown().await;
}

#[test]
fn trainer_train_pushes_its_checkpoints() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let root = tempfile::tempdir().unwrap();
    let svc = rt.block_on(policy_service(root.path()));
    let mut cfg = tiny_config();
    cfg.data.warmup_episodes = 1;
    cfg.data.pretrain_updates = 1;
    cfg.data.dagger_rounds = 1;
    cfg.data.dagger_episodes = 1;
    cfg.data.dagger_updates = 1;
    cfg.data.envs = 2;
    cfg.schedule.updates = 3;
    let target = PushTarget::from_file(
        &format!("http://{}", svc.admin_addr.unwrap()),
        &token_file(root.path(), tests::ADMIN_TOKEN),
        None,
    )
    .unwrap();
    let last = trainer::train::run(RunOptions {
        config: cfg,
        out: root.path().join("out"),
        seed: 3,
        resume: None,
        init_from: None,
        episodes_dir: None,
        command: "trainer train (test)".into(),
        progress: false,
        push: Some(target),
        rollouts: Rollouts::Simulator,
        length: trainer::train::RunLength::default(),
    })
    .unwrap();
    let last = policy::checkpoint::read_manifest(&last).unwrap();
    assert_eq!(last.step, 3);
    // The DAgger round: one labelled policy episode after the cloning update.
    let episodes = std::fs::read_to_string(root.path().join("out/episodes.csv")).unwrap();
    assert!(
        episodes
            .lines()
            .any(|l| l.split(',').nth(1) == Some("1") && l.split(',').nth(3) == Some("policy")),
        "{episodes}"
    );
    let versions: Vec<(String, bool)> = svc
        .app
        .models()
        .list()
        .into_iter()
        .map(|l| (l.meta.version, l.serving))
        .collect();
    // After cloning and DAgger (2 updates) and at the end (3): both pushed,
    // the last serving.
    assert!(
        versions.contains(&(last.version.clone(), true)),
        "{versions:?}"
    );
    assert!(
        versions.iter().any(|(v, _)| v.contains("-u0000002-")),
        "{versions:?}"
    );
    assert_eq!(rt.block_on(served_version(&svc, "train")), last.version);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_on_policy_preset_is_refused_with_what_to_run_instead() {
    let root = tempfile::tempdir().unwrap();
    let mut opts = options(root.path(), None);
    opts.run.config = trainer::TrainConfig::preset("mappo").unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let err = trainer::serve::serve(opts, listener, std::future::pending())
        .await
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("on-policy") && err.contains("trainer train --preset mappo"),
        "{err}"
    );
}

/// `trainer serve` walks the start phases `trainer train` walks
/// (`Run::start_phases`, driven by `Run::drive`): with the simulator, cloning on the warm start,
/// then its DAgger rounds (the policy's own episodes, labelled, logged at
/// the update where cloning ended), then its cycles; its first checkpoint
/// is the first cycle's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_runs_the_dagger_rounds_of_its_preset_before_its_cycles() {
    let root = tempfile::tempdir().unwrap();
    let mut opts = options(root.path(), None);
    let c = &mut opts.run.config;
    c.data.warmup_episodes = 2;
    c.data.envs = 2;
    c.data.pretrain_updates = 3;
    c.data.dagger_rounds = 1;
    c.data.dagger_episodes = 2;
    c.data.dagger_updates = 2;
    opts.run.rollouts = Rollouts::Simulator;
    let t = Trainer::start(opts).await;
    let s = t
        .until(
            Duration::from_secs(600),
            "a cycle after cloning and DAgger",
            |s| s.cycles >= 1,
        )
        .await;
    t.shutdown().await;
    // 3 cloning updates, 2 more after the round, 2 in the cycle.
    let step = s.last_checkpoint.as_ref().expect("a checkpoint").step;
    assert_eq!(step, 7, "{s:?}");
    let out = root.path().join("out");
    // No checkpoint of a half clone: a restart while cloning clones again,
    // and the fleet is never pushed one.
    let steps: Vec<String> = std::fs::read_dir(out.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(steps, ["step-0000007"], "{steps:?}");
    let episodes = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let dagger = episodes
        .lines()
        .filter(|l| {
            let f: Vec<&str> = l.split(',').collect();
            f.len() > 3 && f[1] == "3" && f[3] == "policy"
        })
        .count();
    assert_eq!(dagger, 2, "the round's two policy episodes:\n{episodes}");
}
