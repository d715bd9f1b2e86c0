//! Reading recordings back: an MCAP file written by [`crate::record`] as
//! decoded episodes (start, observations, actions, transitions, ground
//! truth, end). `plot` reads through this, the round-trip test checks it,
//! and it is the shape a trainer-side reader wants.

use std::path::Path;

use anyhow::Context;
use prost::Message;

use crate::pb::foxglove as fg;
use crate::pb::policy as pb;
use crate::pb::sim as rec;
use crate::record;

/// One recorded episode, decoded.
#[derive(Debug, Clone, Default)]
pub struct Episode {
    /// The static setting.
    pub start: rec::EpisodeStart,
    /// Observations, one per tick plus the terminal one.
    pub observations: Vec<pb::ActRequest>,
    /// Actions, one per tick.
    pub actions: Vec<pb::ActResponse>,
    /// Transitions, one per tick.
    pub steps: Vec<rec::Step>,
    /// Ground truth at tick 0 and after every step.
    pub truth: Vec<rec::WorldTruth>,
    /// Scene updates.
    pub scenes: Vec<fg::SceneUpdate>,
    /// The summary; `None` if the file ends inside the episode.
    pub end: Option<rec::EpisodeEnd>,
}

/// A recording, decoded.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// Episodes in file order.
    pub episodes: Vec<Episode>,
    /// Schema name of each topic, as the file declares it.
    pub schemas: std::collections::BTreeMap<String, (String, String)>,
    /// Messages per topic.
    pub counts: std::collections::BTreeMap<String, u64>,
    /// The file ends without its summary and footer (the writer stopped
    /// early, e.g. crashed): everything up to the last complete chunk was read.
    pub truncated: bool,
}

/// Which parts of the episodes to decode (scenes are the bulk of a file).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decode {
    /// Everything.
    All,
    /// Everything except the Foxglove scene updates.
    WithoutScenes,
}

/// Decodes the recording in `bytes`. A file cut short (no footer: its
/// writer died) is read up to its last complete chunk and marked `truncated`.
pub fn read(bytes: &[u8], what: Decode) -> anyhow::Result<Recording> {
    let mut out = Recording::default();
    anyhow::ensure!(
        bytes.starts_with(mcap::MAGIC),
        "not an MCAP file (it does not start with the MCAP magic)"
    );
    let complete = bytes.ends_with(mcap::MAGIC);
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())?;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) if !complete => {
                tracing::warn!("recording ends mid-record ({e}): reading what was complete");
                out.truncated = true;
                break;
            }
            Err(e) => return Err(e).context("corrupt MCAP record"),
        };
        let topic = m.channel.topic.as_str();
        *out.counts.entry(topic.to_string()).or_default() += 1;
        if !out.schemas.contains_key(topic) {
            let (name, enc) = m
                .channel
                .schema
                .as_ref()
                .map(|s| (s.name.clone(), s.encoding.clone()))
                .unwrap_or_default();
            out.schemas.insert(topic.to_string(), (name, enc));
        }
        let data: &[u8] = &m.data;
        let cur = || {
            anyhow::anyhow!(
                "a {topic} message before the first {}",
                record::TOPIC_EPISODE
            )
        };
        match topic {
            record::TOPIC_EPISODE => out.episodes.push(Episode {
                start: rec::EpisodeStart::decode(data)?,
                ..Default::default()
            }),
            record::TOPIC_OBSERVATION => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .observations
                .push(pb::ActRequest::decode(data)?),
            record::TOPIC_ACTION => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .actions
                .push(pb::ActResponse::decode(data)?),
            record::TOPIC_STEP => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .steps
                .push(rec::Step::decode(data)?),
            record::TOPIC_TRUTH => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .truth
                .push(rec::WorldTruth::decode(data)?),
            record::TOPIC_EPISODE_END => {
                out.episodes.last_mut().ok_or_else(cur)?.end = Some(rec::EpisodeEnd::decode(data)?)
            }
            record::TOPIC_SCENE if what == Decode::All => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .scenes
                .push(fg::SceneUpdate::decode(data)?),
            _ => {}
        }
    }
    out.truncated |= !complete;
    Ok(out)
}

/// Reads and decodes the recording at `path`.
pub fn read_file(path: &Path, what: Decode) -> anyhow::Result<Recording> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    read(&bytes, what).with_context(|| format!("cannot decode {}", path.display()))
}
