//! The durable episode directory of `trainer serve`: uploads are spooled
//! to a hidden temporary file, fsynced, validated by `crate::ingest`,
//! linked into place under a name carrying their sha256 and the directory
//! fsynced before they are acknowledged; the [`Watcher`] takes in files
//! other writers put there once they stop changing.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::Context;
use proto::trainer::v1 as pb;
use sha2::{Digest, Sha256};
use tonic::{Status, Streaming};
use wire::upload::{staging_name, Spool, SpoolError, Spooled, Staged, STAGING_PREFIX};

use super::api::TrainerApi;
use super::{internal, Event, Intake, ServeError, ServeState, Uploaded, MAX_NAME_BYTES};
use crate::ingest::{self, IngestReport};
use crate::replay::StoredEpisode;

impl From<SpoolError> for ServeError {
    fn from(e: SpoolError) -> Self {
        match e {
            SpoolError::TooLarge(n) => ServeError::TooLarge(n),
            e @ SpoolError::Io { .. } => ServeError::Internal(e.to_string()),
        }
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

fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(format!("{:x}", h.finalize()))
}

/// Reads `path` as an episode file for the run's swarm: the usable
/// episodes, and the report's warnings with `path` shown as `shown`.
pub(super) fn read_episodes(
    path: &Path,
    shown: &str,
    intake: &Intake,
) -> (IngestReport, Vec<StoredEpisode>, Vec<String>) {
    let escorts = intake.escorts;
    let mut report = IngestReport::default();
    ingest::file(path, &intake.tactics, &intake.limits, &mut report);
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

/// A claim on a stored name in [`ServeState::known`], released when dropped
/// unless kept.
struct Claim<'a> {
    shared: &'a ServeState,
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

impl TrainerApi {
    /// Stores an uploaded file whose header was `header`: the bytes to a
    /// hidden temporary file, fsync, validation, link into place, directory
    /// fsync; hands the episodes to the learner.
    pub(super) async fn store(
        &self,
        header: pb::UploadHeader,
        stream: &mut Streaming<pb::UploadEpisodesRequest>,
    ) -> Result<pb::UploadEpisodesResponse, Status> {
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
        let mut spool = Spool::create(
            self.dir.join(format!("{}.tmp", staging_name())),
            self.max_upload_bytes,
        )
        .await
        .map_err(ServeError::from)?;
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
            spool.append(&data).await.map_err(ServeError::from)?;
        }
        let Spooled {
            staged: tmp,
            size,
            sha256: sha,
        } = spool.finish(true).await.map_err(ServeError::from)?;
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
        tmp: Staged,
        shown: &str,
        stored_name: String,
        size: u64,
        sha: String,
    ) -> Result<pb::UploadEpisodesResponse, ServeError> {
        let (report, usable, warnings) = read_episodes(tmp.path(), shown, &self.intake);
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
        match std::fs::hard_link(tmp.path(), &target) {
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
        policy::checkpoint::sync_dir(&self.dir).map_err(|e| internal("sync", &self.dir, e))?;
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

/// The episode directory poll: files seen once with a size and mtime, and
/// taken in when they are unchanged at the next poll.
pub(super) struct Watcher {
    dir: PathBuf,
    pending: HashMap<String, (u64, Option<SystemTime>)>,
    intake: Intake,
}

impl Watcher {
    /// Watches `dir` for files to read with `intake`.
    pub(super) fn new(dir: PathBuf, intake: Intake) -> Self {
        Self {
            dir,
            pending: HashMap::new(),
            intake,
        }
    }

    /// New complete files since the last poll, read: (name, episodes).
    pub(super) fn poll(&mut self, shared: &ServeState) -> Vec<(String, Vec<StoredEpisode>)> {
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

/// Removes upload temporaries left by a trainer that died mid-upload.
pub(super) fn clean_temporaries(dir: &Path) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))? {
        let path = entry?.path();
        let ours = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with(STAGING_PREFIX) && n.ends_with(".tmp"));
        if ours {
            std::fs::remove_file(&path)
                .with_context(|| format!("cannot remove {}", path.display()))?;
        }
    }
    Ok(())
}
