//! The MCAP episode log: the layout `sim-client record` writes and fleets
//! log in, and its reader. Every channel is protobuf-encoded, and every
//! schema record carries a self-contained `FileDescriptorSet`
//! ([`proto::schema_for`]):
//!
//! | topic | schema | when |
//! |---|---|---|
//! | `/picket/episode` | `picket.sim.v1.EpisodeStart` | once, first (chart, ranges, config) |
//! | `/picket/observation` | `picket.policy.v1.ActRequest` | every tick, and the terminal one |
//! | `/picket/action` | `picket.policy.v1.ActResponse` | every tick (what was applied) |
//! | `/picket/step` | `picket.sim.v1.Step` | every tick: reward terms, events, done, outcome |
//! | `/picket/truth` | `picket.sim.v1.WorldTruth` | tick 0 and after every step |
//! | `/picket/episode_end` | `picket.sim.v1.EpisodeEnd` | once, last |
//! | `/scene` | `foxglove.SceneUpdate` | tick 0 (chart) and every tick (boats) |
//!
//! [`read`] decodes a file into episodes (start, observations, actions,
//! transitions, ground truth, end): the trainer's ingest and
//! `sim-client plot` read through it, and a file whose writer died is read
//! up to its last complete chunk.

use std::path::Path;

use anyhow::Context;
use prost::Message;
use proto::foxglove as fg;
use proto::policy::v1 as pb;
use proto::sim::v1 as rec;

/// Topic of [`proto::sim::v1::EpisodeStart`].
pub const TOPIC_EPISODE: &str = "/picket/episode";
/// Topic of the observations (`picket.policy.v1.ActRequest`).
pub const TOPIC_OBSERVATION: &str = "/picket/observation";
/// Topic of the actions (`picket.policy.v1.ActResponse`).
pub const TOPIC_ACTION: &str = "/picket/action";
/// Topic of the transitions ([`proto::sim::v1::Step`]).
pub const TOPIC_STEP: &str = "/picket/step";
/// Topic of the ground truth ([`proto::sim::v1::WorldTruth`]).
pub const TOPIC_TRUTH: &str = "/picket/truth";
/// Topic of [`proto::sim::v1::EpisodeEnd`].
pub const TOPIC_EPISODE_END: &str = "/picket/episode_end";
/// Topic of the Foxglove scene (`foxglove.SceneUpdate`).
pub const TOPIC_SCENE: &str = "/scene";

/// Every topic with its schema's full name, in the order above.
pub const CHANNELS: [(&str, &str); 7] = [
    (TOPIC_EPISODE, "picket.sim.v1.EpisodeStart"),
    (TOPIC_OBSERVATION, "picket.policy.v1.ActRequest"),
    (TOPIC_ACTION, "picket.policy.v1.ActResponse"),
    (TOPIC_STEP, "picket.sim.v1.Step"),
    (TOPIC_TRUTH, "picket.sim.v1.WorldTruth"),
    (TOPIC_EPISODE_END, "picket.sim.v1.EpisodeEnd"),
    (TOPIC_SCENE, "foxglove.SceneUpdate"),
];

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
        let cur = || anyhow::anyhow!("a {topic} message before the first {}", TOPIC_EPISODE);
        match topic {
            TOPIC_EPISODE => out.episodes.push(Episode {
                start: rec::EpisodeStart::decode(data)?,
                ..Default::default()
            }),
            TOPIC_OBSERVATION => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .observations
                .push(pb::ActRequest::decode(data)?),
            TOPIC_ACTION => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .actions
                .push(pb::ActResponse::decode(data)?),
            TOPIC_STEP => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .steps
                .push(rec::Step::decode(data)?),
            TOPIC_TRUTH => out
                .episodes
                .last_mut()
                .ok_or_else(cur)?
                .truth
                .push(rec::WorldTruth::decode(data)?),
            TOPIC_EPISODE_END => {
                out.episodes.last_mut().ok_or_else(cur)?.end = Some(rec::EpisodeEnd::decode(data)?)
            }
            TOPIC_SCENE if what == Decode::All => out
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
