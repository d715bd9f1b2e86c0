//! The `picket.trainer.v1.TrainerService` handlers of `trainer serve`
//! (upload, status, checkpoints) and the lines its clients print.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use proto::trainer::v1 as pb;
use proto::trainer::v1::trainer_service_server::TrainerService;
use tonic::{Request, Response, Status, Streaming};

use super::{Intake, ServeError, ServeOptions, ServeState, ServeStatus};
use crate::push::PushReport;
use crate::train;

/// The `TrainerService` implementation.
#[derive(Clone)]
pub struct TrainerApi {
    pub(super) shared: Arc<ServeState>,
    /// The episode directory uploads land in.
    pub(super) dir: PathBuf,
    /// The run's output directory (its checkpoints).
    pub(super) out: PathBuf,
    pub(super) intake: Intake,
    pub(super) max_upload_bytes: u64,
}

impl TrainerApi {
    /// The API of the run `opts` describes, sharing `shared` with its learner.
    pub(super) fn new(shared: Arc<ServeState>, opts: &ServeOptions, intake: Intake) -> Self {
        Self {
            shared,
            dir: opts.episodes_dir.clone(),
            out: opts.run.out.clone(),
            intake,
            max_upload_bytes: opts.max_upload_bytes,
        }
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
