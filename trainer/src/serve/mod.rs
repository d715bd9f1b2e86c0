//! `trainer serve`, the long-running trainer: it watches an episode
//! directory and accepts MCAP episodes uploaded over its own gRPC API
//! (`picket.trainer.v1.TrainerService`), keeps learning in cycles as data
//! arrives, and publishes each cycle's checkpoint (evaluated, written
//! atomically by [`crate::train`]) to `OUT/checkpoints`, pushing it into a
//! running policy service when told to (`crate::push`).
//!
//! Durability: an upload is written to a hidden temporary file in the
//! episode directory, fsynced, validated by [`crate::ingest`], linked into
//! place under a name carrying its sha256, and the directory fsynced,
//! before it is acknowledged. The episode directory is the record of
//! every acknowledged episode; a restart resumes from the newest
//! checkpoint in `OUT` (trainer state included) and re-ingests every file
//! there, so nothing acknowledged is lost. The replay itself is not saved:
//! rollout experience since the start is regenerated, not restored.
//!
//! The directory is polled: only visible files (names not starting with
//! '.') ending in `.mcap` are read, and only once their size and mtime
//! were the same at two polls, so a file copied in non-atomically is not
//! read half-written. Writers should still write a hidden name and rename.
//!
//! The parts: `api` (the gRPC handlers), `store` (the durable episode
//! directory: uploads into it, the watcher out of it), `learn` (the
//! learning loop). Pushing a checkpoint into a service is `crate::push`,
//! shared with `trainer train --push`.
//!
//! Threads: the gRPC server runs on a small tokio runtime; learning runs
//! on one plain thread (`picket-learn`) that owns the [`Run`](crate::train::Run). The two
//! share only `ServeState`: the status, the names already taken in, and a
//! channel of uploaded episodes (which the learner takes without reading
//! the file again). Shutdown (SIGINT/SIGTERM) stops the server, then the
//! learner after its current update (or evaluation, or warm start), without
//! writing a checkpoint: work since the last checkpoint is lost, data is
//! not.

mod api;
mod learn;
mod store;

use std::collections::HashSet;
use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use proto::trainer::v1::trainer_service_server::TrainerServiceServer;
use tokio::net::TcpListener;
use tonic::Status;
use wire::lock;

use crate::push::PushReport;
use crate::replay::StoredEpisode;
use crate::train::{self, RunOptions};
use policy::config::TacticsConfig;
use wire::Limits;

pub use api::{code_name, describe_status, describe_upload, TrainerApi};
pub use store::check_name;

/// Default listen address of `trainer serve`.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50061";

/// Most bytes of one uploaded file, by default.
pub const DEFAULT_MAX_UPLOAD_BYTES: u64 = 512 << 20;

/// Most bytes of one gRPC message the server decodes.
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;

/// Longest accepted upload file name, bytes.
pub const MAX_NAME_BYTES: usize = 200;

/// How to serve.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// The run (configuration, output directory, seed, push target,
    /// rollouts). Its `resume` and `episodes_dir` are ignored: a restart
    /// resumes from the newest checkpoint in `run.out` by itself, and
    /// logged episodes come from `episodes_dir`.
    pub run: RunOptions,
    /// The watched episode directory (created), where uploads land too.
    pub episodes_dir: PathBuf,
    /// Updates per learning cycle; each cycle ends with a checkpoint.
    pub updates_per_cycle: u64,
    /// Stop after this many cycles (`None`: run until a signal).
    pub cycles: Option<u64>,
    /// Period of the episode directory poll.
    pub poll: Duration,
    /// Most bytes of one uploaded file.
    pub max_upload_bytes: u64,
}

/// Errors of the trainer API, each with its gRPC code.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A malformed request or an unusable file.
    #[error("{0}")]
    Invalid(String),
    /// An upload over the limit.
    #[error("upload larger than the limit of {0} bytes")]
    TooLarge(u64),
    /// A different file holds the stored name.
    #[error("{0}")]
    Exists(String),
    /// The same file is being stored by another upload now.
    #[error("{0}")]
    Busy(String),
    /// The disk or the runtime failed.
    #[error("{0}")]
    Internal(String),
}

impl ServeError {
    /// The gRPC status code of this error.
    pub fn code(&self) -> tonic::Code {
        match self {
            ServeError::Invalid(_) => tonic::Code::InvalidArgument,
            ServeError::TooLarge(_) => tonic::Code::ResourceExhausted,
            ServeError::Exists(_) => tonic::Code::AlreadyExists,
            ServeError::Busy(_) => tonic::Code::Aborted,
            ServeError::Internal(_) => tonic::Code::Internal,
        }
    }
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Self {
        Status::new(e.code(), e.to_string())
    }
}

pub(crate) fn internal(what: &str, path: &Path, e: impl std::fmt::Display) -> ServeError {
    ServeError::Internal(format!("cannot {what} {}: {e}", path.display()))
}

/// What the learning loop is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Phase {
    /// Reading the directory and starting (or resuming) the run.
    #[default]
    Starting,
    /// A fresh run with no data yet.
    WaitingForEpisodes,
    /// The cloning phases of a fresh run: behaviour cloning, then DAgger
    /// rounds when the run has the simulator (`train::Run::start_phases`).
    Pretraining,
    /// A learning cycle.
    Learning,
    /// Evaluating, writing and pushing a checkpoint.
    Evaluating,
    /// Shutting down.
    Stopping,
}

impl Phase {
    /// Its name in the API.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Starting => "starting",
            Phase::WaitingForEpisodes => "waiting for episodes",
            Phase::Pretraining => "pretraining",
            Phase::Learning => "learning",
            Phase::Evaluating => "evaluating",
            Phase::Stopping => "stopping",
        }
    }
}

/// The trainer's status as the API reports it.
#[derive(Debug, Clone, Default)]
pub struct ServeStatus {
    /// The learning loop's phase.
    pub phase: Phase,
    /// The run's counters.
    pub counters: train::Counters,
    /// Logged episodes taken into the replay by this process.
    pub episodes_ingested: u64,
    /// Episode files taken in by this process.
    pub files_ingested: u64,
    /// The last checkpoint published (directory, manifest).
    pub last_checkpoint: Option<(PathBuf, policy::checkpoint::Manifest)>,
    /// The last push.
    pub last_push: Option<PushReport>,
    /// Cycles finished by this process.
    pub cycles: u64,
    /// The checkpoint this process resumed from.
    pub resumed_from: Option<PathBuf>,
}

/// What an episode must fit to be learned from, and how it is encoded.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Intake {
    /// The run's scenario's escort count.
    pub(crate) escorts: usize,
    /// The run's model's doctrine (its tactical modality).
    pub(crate) tactics: TacticsConfig,
    /// What one logged observation may hold (the run's `[limits]`).
    pub(crate) limits: Limits,
}

/// Episodes of a file taken in by an upload, handed to the learner.
#[derive(Debug)]
pub(crate) struct Uploaded {
    name: String,
    episodes: Vec<StoredEpisode>,
}

pub(crate) enum Event {
    Uploaded(Uploaded),
    Stop,
}

/// What the server and the learner share.
pub(crate) struct ServeState {
    status: Mutex<ServeStatus>,
    /// Episode file names taken in (by the watcher or an upload) or being
    /// stored by an upload now: the watcher skips them.
    known: Mutex<HashSet<String>>,
    events: Mutex<mpsc::Sender<Event>>,
    stop: AtomicBool,
}

impl ServeState {
    fn status(&self) -> std::sync::MutexGuard<'_, ServeStatus> {
        lock(&self.status)
    }

    fn known(&self) -> std::sync::MutexGuard<'_, HashSet<String>> {
        lock(&self.known)
    }

    fn send(&self, e: Event) -> bool {
        lock(&self.events).send(e).is_ok()
    }
}

/// Serves the trainer API on `listener` and learns until `shutdown`
/// resolves (or the learner ends: its cycles are done, or it failed), then
/// drains the server and stops the learner.
pub async fn serve(
    opts: ServeOptions,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    anyhow::ensure!(
        opts.updates_per_cycle > 0,
        "--updates-per-cycle must be positive"
    );
    anyhow::ensure!(
        crate::learner::experience_of(&opts.run.config) == crate::learner::Experience::Replay,
        "trainer serve runs the off-policy learning loop (cloning, then actor-critic or QMIX \
         updates on its replay of uploaded and simulated episodes); the on-policy preset {:?} \
         (PPO, MAPPO's) needs whole rounds of the current policy's own episodes, which uploaded \
         logs are not: train it with `trainer train --preset {}`",
        opts.run.config.name,
        opts.run.config.name
    );
    std::fs::create_dir_all(&opts.episodes_dir)
        .with_context(|| format!("cannot create {}", opts.episodes_dir.display()))?;
    std::fs::create_dir_all(opts.run.out.join("checkpoints"))
        .with_context(|| format!("cannot create {}", opts.run.out.display()))?;
    store::clean_temporaries(&opts.episodes_dir)?;
    let intake = learn::intake_of(&opts)?;
    let (tx, rx) = mpsc::channel();
    let shared = Arc::new(ServeState {
        status: Mutex::new(ServeStatus::default()),
        known: Mutex::new(HashSet::new()),
        events: Mutex::new(tx),
        stop: AtomicBool::new(false),
    });
    let api = TrainerApi::new(shared.clone(), &opts, intake);
    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
    let watcher = store::Watcher::new(opts.episodes_dir.clone(), intake);
    let learner = learn::LearnLoop::new(opts, shared.clone(), rx, watcher);
    let handle = std::thread::Builder::new()
        .name("picket-learn".into())
        .spawn(move || {
            let r = learner.run();
            if let Err(e) = &r {
                tracing::error!("learning failed: {e:#}");
            }
            let _ = done_tx.send(());
            r
        })
        .context("cannot start the learning thread")?;

    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<TrainerServiceServer<TrainerApi>>()
        .await;
    let server = TrainerServiceServer::new(api).max_decoding_message_size(MAX_MESSAGE_BYTES);
    let signal = async move {
        tokio::select! {
            () = shutdown => tracing::info!("shutdown requested"),
            _ = done_rx => {}
        }
        health
            .set_not_serving::<TrainerServiceServer<TrainerApi>>()
            .await;
    };
    let served = tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(server)
        .serve_with_incoming_shutdown(wire::net::incoming(listener), signal)
        .await
        .context("trainer gRPC server failed");
    shared.stop.store(true, Ordering::Relaxed);
    shared.send(Event::Stop);
    let learned = tokio::task::spawn_blocking(move || handle.join())
        .await
        .context("cannot join the learning thread")?
        .map_err(|_| anyhow::anyhow!("the learning thread panicked"))?;
    served?;
    learned
}

/// `trainer serve`: binds `listen`, serves until SIGINT or SIGTERM.
pub fn run(opts: ServeOptions, listen: SocketAddr) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the runtime")?;
    rt.block_on(async move {
        let shutdown = wire::net::shutdown_signal()?;
        let listener = TcpListener::bind(listen)
            .await
            .with_context(|| format!("cannot listen on {listen}"))?;
        tracing::info!(
            listen = %listener.local_addr()?,
            episodes = %opts.episodes_dir.display(),
            out = %opts.run.out.display(),
            "trainer serving"
        );
        serve(opts, listener, shutdown).await
    })
}
