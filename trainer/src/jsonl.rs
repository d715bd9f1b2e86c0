//! JSON Lines files (one JSON value per line), as the trainer writes its
//! logs of evaluations and of planner decisions.

use std::path::Path;

use anyhow::Context;
use serde::de::DeserializeOwned;

/// Every non-blank line of the file at `path` as a `T`; a line that is not
/// one is an error naming the file, the line and `what` a line should be.
pub fn read<T: DeserializeOwned>(path: &Path, what: &str) -> anyhow::Result<Vec<T>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not {what}", path.display(), i + 1))
        })
        .collect()
}
