//! How large a request the deployment accepts: the bounds every decoded
//! `ActRequest` is checked against, wherever it comes from (a fleet
//! controller's call, a logged episode the trainer ingests).

use serde::{Deserialize, Serialize};

/// The size limits of one swarm tick on the wire (`[limits]` in the
/// service's TOML and in the trainer's run configuration).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Most escorts in one request.
    pub max_escorts: usize,
    /// Most radar tracks or optical detections per escort, and attackers
    /// per request.
    pub max_tracks: usize,
    /// Largest accepted request message, bytes.
    pub max_message_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_escorts: 16,
            max_tracks: 16,
            max_message_bytes: 256 * 1024,
        }
    }
}

/// A limit that cannot work, named.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("limits.{field} must be {rule}")]
pub struct BadLimit {
    /// The limit's name.
    pub field: &'static str,
    /// What it must be.
    pub rule: &'static str,
}

impl Limits {
    /// Checks the limits are usable.
    pub fn validate(&self) -> Result<(), BadLimit> {
        let bad = |field, rule| Err(BadLimit { field, rule });
        if self.max_escorts == 0 {
            return bad("max_escorts", "positive");
        }
        if self.max_tracks == 0 {
            return bad("max_tracks", "positive");
        }
        if self.max_message_bytes < 1024 {
            return bad("max_message_bytes", "at least 1024");
        }
        Ok(())
    }
}
