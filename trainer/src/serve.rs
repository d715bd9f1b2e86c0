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
//! Threads: the gRPC server runs on a small tokio runtime; learning runs
//! on one plain thread (`picket-learn`) that owns the [`Run`]. The two
//! share only [`Shared`]: the status, the names already taken in, and a
//! channel of uploaded episodes (which the learner takes without reading
//! the file again). Shutdown (SIGINT/SIGTERM) stops the server, then the
//! learner after its current update (or evaluation, or warm start), without
//! writing a checkpoint: work since the last checkpoint is lost, data is
//! not.

use std::collections::{HashMap, HashSet};
use std::fmt::Write as _;
use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

use anyhow::Context;
use proto::trainer::v1 as pb;
use proto::trainer::v1::trainer_service_server::{TrainerService, TrainerServiceServer};
use sha2::{Digest, Sha256};
use tokio::net::TcpListener;
use tonic::{Request, Response, Status, Streaming};

use crate::ingest::{self, IngestReport};
use crate::push::PushReport;
use crate::replay::StoredEpisode;
use crate::train::{self, Flow, Run, RunOptions, TrainerState};
use policy::config::TacticsConfig;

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

fn internal(what: &str, path: &Path, e: impl std::fmt::Display) -> ServeError {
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
    /// Behaviour-cloning pretraining of a fresh run.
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

/// Episodes of a file taken in by an upload, handed to the learner.
#[derive(Debug)]
struct Uploaded {
    name: String,
    episodes: Vec<StoredEpisode>,
}

enum Event {
    Uploaded(Uploaded),
    Stop,
}

/// What the server and the learner share.
struct Shared {
    status: Mutex<ServeStatus>,
    /// Episode file names taken in (by the watcher or an upload) or being
    /// stored by an upload now: the watcher skips them.
    known: Mutex<HashSet<String>>,
    events: Mutex<mpsc::Sender<Event>>,
    stop: AtomicBool,
}

impl Shared {
    fn status(&self) -> std::sync::MutexGuard<'_, ServeStatus> {
        self.status.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn known(&self) -> std::sync::MutexGuard<'_, HashSet<String>> {
        self.known.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn send(&self, e: Event) -> bool {
        self.events
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .send(e)
            .is_ok()
    }
}

/// Checks an upload's file name and returns its stem.
pub fn check_name(name: &str) -> Result<&str, ServeError> {
    let bad = |why: &str| ServeError::Invalid(format!("header.file_name {name:?}: {why}"));
    if name.is_empty() || name.len() > MAX_NAME_BYTES {
        return Err(bad(&format!("must be 1 to {MAX_NAME_BYTES} bytes")));
    }
    if name.starts_with('.') {
        return Err(bad("must not start with '.'"));
    }
    if !name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
    {
        return Err(bad("only A-Z a-z 0-9 . _ - are allowed"));
    }
    match name.strip_suffix(".mcap") {
        Some(stem) if !stem.is_empty() => Ok(stem),
        _ => Err(bad("must end in .mcap")),
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(hex(&h.finalize()))
}

fn sync_dir(dir: &Path) -> Result<(), ServeError> {
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(|e| internal("sync", dir, e))
}

/// What an episode must fit to be learned from, and how it is encoded.
#[derive(Debug, Clone, Copy)]
struct Intake {
    /// The run's scenario's escort count.
    escorts: usize,
    /// The run's model's doctrine (its tactical modality).
    tactics: TacticsConfig,
}

/// Reads `path` as an episode file for the run's swarm: the usable
/// episodes, and the report's warnings with `path` shown as `shown`.
fn read_episodes(
    path: &Path,
    shown: &str,
    intake: &Intake,
) -> (IngestReport, Vec<StoredEpisode>, Vec<String>) {
    let escorts = intake.escorts;
    let mut report = IngestReport::default();
    ingest::file(path, &intake.tactics, &mut report);
    let at = path.display().to_string();
    let mut warnings: Vec<String> = report
        .warnings
        .iter()
        .map(|w| w.replace(&at, shown))
        .collect();
    let mut usable = Vec::new();
    for (i, ep) in std::mem::take(&mut report.episodes).into_iter().enumerate() {
        if ep.escorts == escorts {
            usable.push(ep);
        } else {
            warnings.push(format!(
                "skipped episode {i} of {shown}: {} escorts, this trainer's scenario has {escorts}",
                ep.escorts
            ));
        }
    }
    (report, usable, warnings)
}

/// A temporary upload file, removed when dropped.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// A claim on a stored name in [`Shared::known`], released when dropped
/// unless kept.
struct Claim<'a> {
    shared: &'a Shared,
    name: String,
    keep: bool,
}

impl Drop for Claim<'_> {
    fn drop(&mut self) {
        if !self.keep {
            self.shared.known().remove(&self.name);
        }
    }
}

static UPLOADS: AtomicU64 = AtomicU64::new(0);

/// The `TrainerService` implementation.
#[derive(Clone)]
pub struct TrainerApi {
    shared: Arc<Shared>,
    dir: PathBuf,
    out: PathBuf,
    intake: Intake,
    max_upload_bytes: u64,
}

impl TrainerApi {
    /// Stores an uploaded file whose header was `header`: the bytes to a
    /// hidden temporary file, fsync, validation, link into place, directory
    /// fsync; hands the episodes to the learner.
    async fn store(
        &self,
        header: pb::UploadHeader,
        stream: &mut Streaming<pb::UploadEpisodesRequest>,
    ) -> Result<pb::UploadEpisodesResponse, Status> {
        use tokio::io::AsyncWriteExt;
        let stem = check_name(&header.file_name)?.to_string();
        let want_sha = header.sha256.to_ascii_lowercase();
        if !want_sha.is_empty()
            && (want_sha.len() != 64 || !want_sha.bytes().all(|b| b.is_ascii_hexdigit()))
        {
            return Err(ServeError::Invalid("header.sha256: 64 hex digits or empty".into()).into());
        }
        if header.size > self.max_upload_bytes {
            return Err(ServeError::TooLarge(self.max_upload_bytes).into());
        }
        let tmp = TempFile(self.dir.join(format!(
            ".upload-{}-{}.tmp",
            std::process::id(),
            UPLOADS.fetch_add(1, Ordering::Relaxed)
        )));
        let mut file = tokio::fs::File::create(&tmp.0)
            .await
            .map_err(|e| internal("create", &tmp.0, e))?;
        let mut hasher = Sha256::new();
        let mut size = 0u64;
        while let Some(msg) = stream.message().await? {
            let data = match msg.item {
                Some(pb::upload_episodes_request::Item::Chunk(d)) => d,
                Some(pb::upload_episodes_request::Item::Header(_)) => {
                    return Err(ServeError::Invalid(
                        "a second header: one file per UploadEpisodes stream".into(),
                    )
                    .into())
                }
                None => return Err(ServeError::Invalid("an empty message".into()).into()),
            };
            size += data.len() as u64;
            if size > self.max_upload_bytes {
                return Err(ServeError::TooLarge(self.max_upload_bytes).into());
            }
            hasher.update(&data);
            file.write_all(&data)
                .await
                .map_err(|e| internal("write", &tmp.0, e))?;
        }
        file.flush()
            .await
            .map_err(|e| internal("write", &tmp.0, e))?;
        file.sync_all()
            .await
            .map_err(|e| internal("sync", &tmp.0, e))?;
        drop(file);
        let sha = hex(&hasher.finalize());
        if size == 0 {
            return Err(
                ServeError::Invalid(format!("{}: the file is empty", header.file_name)).into(),
            );
        }
        if header.size != 0 && header.size != size {
            return Err(ServeError::Invalid(format!(
                "header.size says {} bytes, {size} arrived",
                header.size
            ))
            .into());
        }
        if !want_sha.is_empty() && want_sha != sha {
            return Err(ServeError::Invalid(format!(
                "header.sha256 is {want_sha}, the bytes that arrived hash to {sha}"
            ))
            .into());
        }
        let stored_name = format!("{stem}.{}.mcap", &sha[..16]);
        let api = self.clone();
        let shown = header.file_name.clone();
        tokio::task::spawn_blocking(move || api.commit(tmp, &shown, stored_name, size, sha))
            .await
            .map_err(|e| ServeError::Internal(format!("the upload task failed: {e}")))?
            .map_err(Status::from)
    }

    /// The blocking half of [`TrainerApi::store`].
    fn commit(
        &self,
        tmp: TempFile,
        shown: &str,
        stored_name: String,
        size: u64,
        sha: String,
    ) -> Result<pb::UploadEpisodesResponse, ServeError> {
        let (report, usable, warnings) = read_episodes(&tmp.0, shown, &self.intake);
        if usable.is_empty() {
            let why = if warnings.is_empty() {
                "it holds no episode".to_string()
            } else {
                warnings.join("; ")
            };
            return Err(ServeError::Invalid(format!(
                "{shown} has no usable episode: {why}"
            )));
        }
        let transitions: usize = usable.iter().map(StoredEpisode::transitions).sum();
        let mut response = pb::UploadEpisodesResponse {
            stored_name: stored_name.clone(),
            episodes: usable.len() as u32,
            transitions: transitions as u64,
            bytes: size,
            sha256: sha.clone(),
            truncated: report.truncated_files > 0,
            duplicate: false,
            warnings,
        };
        let target = self.dir.join(&stored_name);
        let fresh = self.shared.known().insert(stored_name.clone());
        if !fresh {
            if !target.is_file() {
                return Err(ServeError::Busy(format!(
                    "{stored_name} is being stored by another upload; retry"
                )));
            }
            let theirs = sha256_file(&target).map_err(|e| internal("read", &target, e))?;
            if theirs != sha {
                return Err(ServeError::Exists(format!(
                    "{stored_name} exists with other content (sha256 {theirs})"
                )));
            }
            response.duplicate = true;
            return Ok(response);
        }
        let mut claim = Claim {
            shared: &self.shared,
            name: stored_name.clone(),
            keep: false,
        };
        // A hard link never replaces: it fails if the name is taken.
        match std::fs::hard_link(&tmp.0, &target) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                let theirs = sha256_file(&target).map_err(|e| internal("read", &target, e))?;
                if theirs != sha {
                    return Err(ServeError::Exists(format!(
                        "{stored_name} exists with other content (sha256 {theirs})"
                    )));
                }
                claim.keep = true;
                response.duplicate = true;
                return Ok(response);
            }
            Err(e) => return Err(internal("link", &target, e)),
        }
        drop(tmp);
        sync_dir(&self.dir)?;
        claim.keep = true;
        tracing::info!(
            file = %stored_name,
            episodes = usable.len(),
            transitions,
            bytes = size,
            "stored uploaded episodes"
        );
        if !self.shared.send(Event::Uploaded(Uploaded {
            name: stored_name,
            episodes: usable,
        })) {
            // The learner is gone (shutting down): the file is on disk and
            // the next start reads it.
            tracing::warn!("the learner has stopped; the stored file is read at the next start");
        }
        Ok(response)
    }
}

fn checkpoint_to_proto(dir: &Path, m: &policy::checkpoint::Manifest) -> pb::CheckpointInfo {
    pb::CheckpointInfo {
        version: m.version.clone(),
        parent: m.parent.clone().unwrap_or_default(),
        step: m.step,
        eval: m.eval.iter().map(|(k, v)| (k.clone(), *v)).collect(),
        path: dir.display().to_string(),
        weights_sha256: m.weights_sha256.clone(),
        created_unix_s: m.created_unix_s,
    }
}

fn push_to_proto(p: &PushReport) -> pb::PushResult {
    let (code, message) = match &p.result {
        Ok(s) => (tonic::Code::Ok, s.previous_version.clone()),
        Err(r) => (r.code, r.message.clone()),
    };
    pb::PushResult {
        target: p.target.clone(),
        version: p.version.clone(),
        ok: p.ok(),
        code: code_name(code).into(),
        message,
        unix_ms: p.unix_ms,
        succeeded: p.succeeded,
        failed: p.failed,
    }
}

/// The canonical upper-case name of a gRPC status code.
pub fn code_name(c: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match c {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

fn status_to_proto(s: &ServeStatus) -> pb::StatusResponse {
    pb::StatusResponse {
        phase: s.phase.name().into(),
        updates: s.counters.updates,
        env_steps: s.counters.env_steps,
        episodes_ingested: s.episodes_ingested,
        files_ingested: s.files_ingested,
        replay_episodes: s.counters.replay_episodes as u64,
        replay_transitions: s.counters.replay_transitions as u64,
        curriculum_stage: s.counters.stage.into(),
        last_checkpoint: s
            .last_checkpoint
            .as_ref()
            .map(|(d, m)| checkpoint_to_proto(d, m)),
        last_push: s.last_push.as_ref().map(push_to_proto),
        cycles: s.cycles,
        resumed_from: s
            .resumed_from
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_default(),
    }
}

#[tonic::async_trait]
impl TrainerService for TrainerApi {
    async fn upload_episodes(
        &self,
        req: Request<Streaming<pb::UploadEpisodesRequest>>,
    ) -> Result<Response<pb::UploadEpisodesResponse>, Status> {
        let mut stream = req.into_inner();
        let header = match stream.message().await?.and_then(|m| m.item) {
            Some(pb::upload_episodes_request::Item::Header(h)) => h,
            Some(pb::upload_episodes_request::Item::Chunk(_)) => {
                return Err(
                    ServeError::Invalid("the first message must be the header".into()).into(),
                )
            }
            None => return Err(ServeError::Invalid("an empty UploadEpisodes stream".into()).into()),
        };
        self.store(header, &mut stream).await.map(Response::new)
    }

    async fn status(
        &self,
        _req: Request<pb::StatusRequest>,
    ) -> Result<Response<pb::StatusResponse>, Status> {
        Ok(Response::new(status_to_proto(&self.shared.status())))
    }

    async fn list_checkpoints(
        &self,
        _req: Request<pb::ListCheckpointsRequest>,
    ) -> Result<Response<pb::ListCheckpointsResponse>, Status> {
        let out = self.out.clone();
        let found = tokio::task::spawn_blocking(move || train::checkpoints(&out))
            .await
            .map_err(|e| ServeError::Internal(format!("the listing task failed: {e}")))?
            .map_err(|e| ServeError::Internal(format!("{e:#}")))?;
        Ok(Response::new(pb::ListCheckpointsResponse {
            checkpoints: found
                .iter()
                .map(|(d, m)| checkpoint_to_proto(d, m))
                .collect(),
        }))
    }
}

/// The episode directory poll: files seen once with a size and mtime, and
/// taken in when they are unchanged at the next poll.
struct Watcher {
    dir: PathBuf,
    pending: HashMap<String, (u64, Option<SystemTime>)>,
    intake: Intake,
}

impl Watcher {
    /// New complete files since the last poll, read: (name, episodes).
    fn poll(&mut self, shared: &Shared) -> Vec<(String, Vec<StoredEpisode>)> {
        let files = match ingest::mcap_files(&self.dir) {
            Ok(f) => f,
            Err(e) => {
                tracing::warn!("{e:#}");
                return Vec::new();
            }
        };
        let mut ready = Vec::new();
        let mut seen = HashMap::new();
        for path in files {
            let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            if name.starts_with('.') || shared.known().contains(name) {
                continue;
            }
            let Ok(meta) = std::fs::metadata(&path) else {
                continue;
            };
            let stamp = (meta.len(), meta.modified().ok());
            if self.pending.get(name) == Some(&stamp) {
                ready.push((name.to_string(), path));
            } else {
                seen.insert(name.to_string(), stamp);
            }
        }
        self.pending = seen;
        let mut out = Vec::new();
        for (name, path) in ready {
            if !shared.known().insert(name.clone()) {
                continue; // an upload took it meanwhile
            }
            let (report, usable, warnings) =
                read_episodes(&path, &path.display().to_string(), &self.intake);
            for w in &warnings {
                tracing::warn!("{w}");
            }
            tracing::info!(
                file = %name,
                episodes = usable.len(),
                truncated = report.truncated_files > 0,
                "read episode file"
            );
            out.push((name, usable));
        }
        out
    }
}

/// The learner thread's side.
struct Learner {
    opts: ServeOptions,
    shared: Arc<Shared>,
    events: mpsc::Receiver<Event>,
    watcher: Watcher,
    stopping: bool,
}

impl Learner {
    fn stopped(&self) -> bool {
        self.stopping || self.shared.stop.load(Ordering::Relaxed)
    }

    fn set_phase(&self, phase: Phase) {
        self.shared.status().phase = phase;
    }

    /// Everything that arrived (uploads first, then the directory), as
    /// episodes; waits up to `wait` for the first upload when nothing did.
    fn collect(&mut self, wait: Duration) -> Vec<StoredEpisode> {
        let mut files: Vec<(String, Vec<StoredEpisode>)> = Vec::new();
        let first = if wait.is_zero() {
            self.events.try_recv().ok()
        } else {
            self.events.recv_timeout(wait).ok()
        };
        let mut next = first;
        while let Some(e) = next.take() {
            match e {
                Event::Uploaded(u) => files.push((u.name, u.episodes)),
                Event::Stop => self.stopping = true,
            }
            next = self.events.try_recv().ok();
        }
        files.extend(self.watcher.poll(&self.shared));
        let mut status = self.shared.status();
        let mut out = Vec::new();
        for (_, eps) in files {
            status.files_ingested += 1;
            status.episodes_ingested += eps.len() as u64;
            out.extend(eps);
        }
        out
    }

    fn observer(shared: &Shared) -> impl FnMut(&Run) -> Flow + '_ {
        move |run: &Run| {
            shared.status().counters = run.counters();
            if shared.stop.load(Ordering::Relaxed) {
                Flow::Stop
            } else {
                Flow::Continue
            }
        }
    }

    fn publish(&self, run: &Run, cycles: u64) {
        let mut s = self.shared.status();
        s.counters = run.counters();
        s.last_checkpoint = run.last_checkpoint().cloned();
        s.last_push = run.last_push().cloned();
        s.cycles = cycles;
    }

    fn run(mut self) -> anyhow::Result<()> {
        let out = self.opts.run.out.clone();
        let resume = train::latest_checkpoint(&out)?;
        self.shared.status().resumed_from.clone_from(&resume);
        // Two polls, so that every file already on disk is taken in.
        let mut logged = self.collect(Duration::ZERO);
        logged.extend(self.collect(self.opts.poll));
        let warm = self.opts.run.config.data.warmup_episodes > 0;
        if resume.is_none() && !warm {
            self.set_phase(Phase::WaitingForEpisodes);
            while logged.is_empty() && !self.stopped() {
                logged.extend(self.collect(self.opts.poll));
            }
        }
        if self.stopped() {
            return Ok(());
        }
        self.set_phase(Phase::Starting);
        match &resume {
            Some(dir) => tracing::info!("resuming from {}", dir.display()),
            None => tracing::info!("starting a fresh run"),
        }
        let mut opts = self.opts.run.clone();
        opts.resume.clone_from(&resume);
        opts.episodes_dir = None;
        let mut run = Run::start(opts, logged, indicatif::ProgressBar::hidden())?;
        self.shared.status().counters = run.counters();
        if resume.is_none() {
            self.set_phase(Phase::Pretraining);
            let n = run.config().data.pretrain_updates;
            run.pretrain(n, Self::observer(&self.shared))?;
        }
        let logged_only = self.opts.run.rollouts == train::Rollouts::LoggedOnly;
        let mut fresh_data = true;
        let mut cycles = 0u64;
        while !self.stopped() {
            let new = self.collect(Duration::ZERO);
            if !new.is_empty() {
                let n = run.add_logged(new)?;
                tracing::info!(episodes = n, "new logged episodes in the replay");
                fresh_data = true;
            }
            if logged_only && !fresh_data {
                // Nothing new to learn from: wait for episodes.
                self.set_phase(Phase::WaitingForEpisodes);
                let new = self.collect(self.opts.poll);
                if !new.is_empty() {
                    run.add_logged(new)?;
                    fresh_data = true;
                }
                continue;
            }
            fresh_data = false;
            self.set_phase(Phase::Learning);
            let until = run.counters().updates + self.opts.updates_per_cycle;
            run.learn(until, Self::observer(&self.shared))?;
            if self.stopped() {
                break;
            }
            self.set_phase(Phase::Evaluating);
            let dir = run.evaluate_and_checkpoint()?;
            cycles += 1;
            self.publish(&run, cycles);
            tracing::info!(cycle = cycles, checkpoint = %dir.display(), "cycle done");
            if self.opts.cycles.is_some_and(|c| cycles >= c) {
                tracing::info!("{cycles} cycles done; stopping");
                break;
            }
        }
        self.set_phase(Phase::Stopping);
        Ok(())
    }
}

/// Removes upload temporaries left by a trainer that died mid-upload.
fn clean_temporaries(dir: &Path) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))? {
        let path = entry?.path();
        let ours = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with(".upload-") && n.ends_with(".tmp"));
        if ours {
            std::fs::remove_file(&path)
                .with_context(|| format!("cannot remove {}", path.display()))?;
        }
    }
    Ok(())
}

/// The escort count and doctrine of the run `opts` would start or resume.
fn intake_of(opts: &ServeOptions) -> anyhow::Result<Intake> {
    let cfg = match train::latest_checkpoint(&opts.run.out)? {
        Some(dir) => {
            let path = dir.join(train::STATE_JSON);
            let s: TrainerState = serde_json::from_slice(
                &std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?,
            )
            .with_context(|| format!("{} is not trainer state", path.display()))?;
            s.config
        }
        None => opts.run.config.clone(),
    };
    cfg.validate()?;
    Ok(Intake {
        escorts: sim::Preset::from_name(&cfg.scenario)?.config().num_escorts,
        tactics: cfg.model.tactics,
    })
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
    std::fs::create_dir_all(&opts.episodes_dir)
        .with_context(|| format!("cannot create {}", opts.episodes_dir.display()))?;
    std::fs::create_dir_all(opts.run.out.join("checkpoints"))
        .with_context(|| format!("cannot create {}", opts.run.out.display()))?;
    clean_temporaries(&opts.episodes_dir)?;
    let intake = intake_of(&opts)?;
    let (tx, rx) = mpsc::channel();
    let shared = Arc::new(Shared {
        status: Mutex::new(ServeStatus::default()),
        known: Mutex::new(HashSet::new()),
        events: Mutex::new(tx),
        stop: AtomicBool::new(false),
    });
    let api = TrainerApi {
        shared: shared.clone(),
        dir: opts.episodes_dir.clone(),
        out: opts.run.out.clone(),
        intake,
        max_upload_bytes: opts.max_upload_bytes,
    };
    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
    let learner = Learner {
        watcher: Watcher {
            dir: opts.episodes_dir.clone(),
            pending: HashMap::new(),
            intake,
        },
        opts,
        shared: shared.clone(),
        events: rx,
        stopping: false,
    };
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
        .serve_with_incoming_shutdown(service::server::incoming(listener), signal)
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
        let listener = TcpListener::bind(listen)
            .await
            .with_context(|| format!("cannot listen on {listen}"))?;
        tracing::info!(
            listen = %listener.local_addr()?,
            episodes = %opts.episodes_dir.display(),
            out = %opts.run.out.display(),
            "trainer serving"
        );
        serve(opts, listener, signal()).await
    })
}

async fn signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        () = term => {}
    }
}

/// The requests that upload the file at `path` (header, then chunks of
/// `chunk` bytes): what `trainer upload` and the tests send.
pub fn upload_requests(
    path: &Path,
    chunk: usize,
) -> anyhow::Result<Vec<pb::UploadEpisodesRequest>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let file_name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| anyhow::anyhow!("{} has no file name", path.display()))?
        .to_string();
    let mut out = vec![pb::UploadEpisodesRequest {
        item: Some(pb::upload_episodes_request::Item::Header(
            pb::UploadHeader {
                file_name,
                size: bytes.len() as u64,
                sha256: hex(&Sha256::digest(&bytes)),
            },
        )),
    }];
    out.extend(
        bytes
            .chunks(chunk.max(1))
            .map(|c| pb::UploadEpisodesRequest {
                item: Some(pb::upload_episodes_request::Item::Chunk(c.to_vec())),
            }),
    );
    Ok(out)
}

/// One line describing an acknowledged upload, for people.
pub fn describe_upload(r: &pb::UploadEpisodesResponse) -> String {
    let mut line = format!(
        "stored {} ({} episodes, {} transitions, {} bytes, sha256 {}{}{})",
        r.stored_name,
        r.episodes,
        r.transitions,
        r.bytes,
        r.sha256,
        if r.truncated { ", truncated" } else { "" },
        if r.duplicate { ", duplicate" } else { "" },
    );
    for w in &r.warnings {
        let _ = write!(line, "\n  warning: {w}");
    }
    line
}

/// One line describing the status, for people.
pub fn describe_status(s: &pb::StatusResponse) -> String {
    let mut line = format!(
        "phase={:?} updates={} env_steps={} episodes_ingested={} files_ingested={} replay={}ep/{}tr stage={} cycles={}",
        s.phase,
        s.updates,
        s.env_steps,
        s.episodes_ingested,
        s.files_ingested,
        s.replay_episodes,
        s.replay_transitions,
        s.curriculum_stage,
        s.cycles
    );
    if let Some(c) = &s.last_checkpoint {
        let _ = write!(line, " checkpoint={}@{}", c.version, c.step);
    }
    if let Some(p) = &s.last_push {
        let _ = write!(
            line,
            " push={} {} {} ({})",
            p.version, p.code, p.target, p.message
        );
    }
    line
}
