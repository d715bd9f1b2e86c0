//! Streamed uploads: a file sent as ordered chunks (a checkpoint's two
//! files to `PolicyAdmin.LoadWeights`, an episode log to
//! `TrainerService.UploadEpisodes`).
//!
//! The sending side cuts a file into [`chunks`]. The receiving side writes
//! what arrives into a [`Spool`]: a file that is removed again unless the
//! upload completes and the receiver keeps it, that refuses to grow past
//! its limit, and that hashes what it writes (sha256), so a receiver never
//! leaves a half-written upload behind nor reads the bytes twice.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::Context;
use proto::admin::v1 as admin;
use proto::trainer::v1 as trainer;
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

/// The pieces of `bytes`, at most `chunk` bytes each, with their offsets.
pub fn chunks(bytes: &[u8], chunk: usize) -> impl Iterator<Item = (u64, &[u8])> {
    bytes.chunks(chunk.max(1)).scan(0u64, |offset, piece| {
        let at = *offset;
        *offset += piece.len() as u64;
        Some((at, piece))
    })
}

/// Reads `path` for sending: its bytes and its file name.
fn read_file(path: &Path) -> anyhow::Result<(Vec<u8>, String)> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| anyhow::anyhow!("{} has no file name", path.display()))?
        .to_string();
    Ok((bytes, name))
}

/// The `LoadWeights` requests that stream the files `names` of the
/// checkpoint directory `dir` (its manifest and weights) in chunks of at
/// most `chunk` bytes: what `picket-service admin upload`, the trainer's
/// push and the tests send.
pub fn checkpoint_requests(
    dir: &Path,
    names: &[&str],
    chunk: usize,
) -> anyhow::Result<Vec<admin::LoadWeightsRequest>> {
    let mut out = Vec::new();
    for name in names {
        let (bytes, _) = read_file(&dir.join(name))?;
        out.extend(
            chunks(&bytes, chunk).map(|(offset, piece)| admin::LoadWeightsRequest {
                item: Some(admin::load_weights_request::Item::Chunk(admin::FileChunk {
                    name: name.to_string(),
                    offset,
                    data: piece.to_vec(),
                })),
                canary: None,
            }),
        );
    }
    Ok(out)
}

/// The `UploadEpisodes` requests that upload the episode log at `path`:
/// its header (name, size, sha256), then chunks of at most `chunk` bytes.
/// What `trainer upload` and the tests send.
pub fn episode_requests(
    path: &Path,
    chunk: usize,
) -> anyhow::Result<Vec<trainer::UploadEpisodesRequest>> {
    let (bytes, file_name) = read_file(path)?;
    let mut out = vec![trainer::UploadEpisodesRequest {
        item: Some(trainer::upload_episodes_request::Item::Header(
            trainer::UploadHeader {
                file_name,
                size: bytes.len() as u64,
                sha256: format!("{:x}", Sha256::digest(&bytes)),
            },
        )),
    }];
    out.extend(
        chunks(&bytes, chunk).map(|(_, piece)| trainer::UploadEpisodesRequest {
            item: Some(trainer::upload_episodes_request::Item::Chunk(
                piece.to_vec(),
            )),
        }),
    );
    Ok(out)
}

/// The prefix of every staging name: hidden (a watcher of the directory
/// skips it) and recognizable (a restart removes what a dead process left).
pub const STAGING_PREFIX: &str = ".upload-";

/// A name no other upload of any process uses at the same time, for a
/// staging file or directory: `.upload-<pid>-<n>`.
pub fn staging_name() -> String {
    static UPLOADS: AtomicU64 = AtomicU64::new(0);
    format!(
        "{STAGING_PREFIX}{}-{}",
        std::process::id(),
        UPLOADS.fetch_add(1, Ordering::Relaxed)
    )
}

/// Why a spool refused or failed.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// The upload is larger than its limit.
    #[error("upload larger than the limit of {0} bytes")]
    TooLarge(u64),
    /// The disk failed.
    #[error("cannot {what} {path}: {source}")]
    Io {
        /// What was being done (create, write, sync).
        what: &'static str,
        /// The spool file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// A path removed when dropped (a file, or a directory with what is in
/// it), unless [`Staged::keep`] was called.
#[derive(Debug)]
pub struct Staged {
    path: PathBuf,
    keep: bool,
}

impl Staged {
    /// Guards `path`.
    pub fn new(path: PathBuf) -> Self {
        Self { path, keep: false }
    }

    /// The guarded path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Leaves the path in place when dropped.
    pub fn keep(mut self) -> PathBuf {
        self.keep = true;
        std::mem::take(&mut self.path)
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if self.keep {
            return;
        }
        if self.path.is_dir() {
            let _ = std::fs::remove_dir_all(&self.path);
        } else {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// A file receiving an upload.
#[derive(Debug)]
pub struct Spool {
    file: tokio::fs::File,
    staged: Staged,
    written: u64,
    limit: u64,
    hasher: Sha256,
}

/// A complete upload: the file (removed when dropped unless kept), its
/// size and its sha256 in lower-case hex.
#[derive(Debug)]
pub struct Spooled {
    /// The file.
    pub staged: Staged,
    /// Bytes written.
    pub size: u64,
    /// sha256 of the bytes, lower-case hex.
    pub sha256: String,
}

impl Spool {
    /// Creates (truncates) `path` to receive at most `limit` bytes.
    pub async fn create(path: PathBuf, limit: u64) -> Result<Spool, SpoolError> {
        let file = tokio::fs::File::create(&path)
            .await
            .map_err(|source| SpoolError::Io {
                what: "create",
                path: path.clone(),
                source,
            })?;
        Ok(Spool {
            file,
            staged: Staged::new(path),
            written: 0,
            limit,
            hasher: Sha256::new(),
        })
    }

    /// Bytes written so far: the offset the next chunk must start at.
    pub fn written(&self) -> u64 {
        self.written
    }

    /// Appends `data`, refusing to pass the limit.
    pub async fn append(&mut self, data: &[u8]) -> Result<(), SpoolError> {
        if self.written + data.len() as u64 > self.limit {
            return Err(SpoolError::TooLarge(self.limit));
        }
        self.file
            .write_all(data)
            .await
            .map_err(|e| self.io("write", e))?;
        self.hasher.update(data);
        self.written += data.len() as u64;
        Ok(())
    }

    /// Flushes the file and, with `durable`, fsyncs it: the upload is
    /// complete.
    pub async fn finish(mut self, durable: bool) -> Result<Spooled, SpoolError> {
        self.file.flush().await.map_err(|e| self.io("write", e))?;
        if durable {
            self.file.sync_all().await.map_err(|e| self.io("sync", e))?;
        }
        Ok(Spooled {
            staged: self.staged,
            size: self.written,
            sha256: format!("{:x}", self.hasher.finalize()),
        })
    }

    fn io(&self, what: &'static str, source: std::io::Error) -> SpoolError {
        SpoolError::Io {
            what,
            path: self.staged.path.clone(),
            source,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_the_bytes_in_order() {
        let bytes: Vec<u8> = (0..10).collect();
        let got: Vec<(u64, Vec<u8>)> = chunks(&bytes, 4).map(|(o, p)| (o, p.to_vec())).collect();
        assert_eq!(
            got,
            vec![
                (0, vec![0, 1, 2, 3]),
                (4, vec![4, 5, 6, 7]),
                (8, vec![8, 9])
            ]
        );
        assert_eq!(chunks(&[], 4).count(), 0);
    }

    #[tokio::test]
    async fn a_spool_hashes_limits_and_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("up.tmp");
        let mut s = Spool::create(path.clone(), 5).await.unwrap();
        s.append(b"abc").await.unwrap();
        assert!(matches!(
            s.append(b"def").await,
            Err(SpoolError::TooLarge(5))
        ));
        assert_eq!(s.written(), 3);
        let done = s.finish(true).await.unwrap();
        assert_eq!(done.size, 3);
        assert_eq!(
            done.sha256,
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert!(path.is_file());
        drop(done);
        assert!(!path.exists(), "an upload not kept is removed");
        let s = Spool::create(path.clone(), 5).await.unwrap();
        drop(s);
        assert!(!path.exists(), "an unfinished upload is removed");
        let s = Spool::create(path.clone(), 5).await.unwrap();
        let kept = s.finish(false).await.unwrap().staged.keep();
        assert!(kept.is_file());
    }
}
