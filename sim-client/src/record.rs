//! `sim-client record`: episodes to an MCAP file that a trainer can learn
//! from and Foxglove can open, in the layout of `wire::log` (its topics,
//! schemas and reader).
//!
//! Log times are simulated time: episode `i` starts one second after episode
//! `i - 1` ended, and tick `t` is logged at `start + t * dt`. Each episode is
//! closed with its own chunk and flushed to disk, so a crash loses at most
//! the episode in progress.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use anyhow::Context;
use prost::Message;
use sim::{Env, StepResult};

use proto::policy::v1 as pb;
use wire::log::CHANNELS;

use crate::convert::{self, EpisodeInfo};
use crate::runner::{Finished, Observer};
use crate::scene::SceneBuilder;

const NS: u64 = 1_000_000_000;

/// Writes episodes to MCAP as an [`Observer`] of [`crate::runner::run_episode`].
pub struct McapRecorder<W: Write + Seek> {
    writer: mcap::Writer<W>,
    /// Channel ids, in the order of [`CHANNELS`].
    channels: [u16; 7],
    sequence: u32,
    /// Log time of the current episode's tick 0, ns.
    base_ns: u64,
    /// Log time after the last episode, ns.
    next_base_ns: u64,
    dt_ns: u64,
    episode_id: String,
    scene: Option<SceneBuilder>,
    /// The tick's observation, which the answer's attention refers to.
    observed: pb::ActRequest,
    episodes: u64,
    buf: Vec<u8>,
}

impl McapRecorder<BufWriter<File>> {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> anyhow::Result<Self> {
        let f = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        Self::new(BufWriter::new(f))
    }
}

impl<W: Write + Seek> McapRecorder<W> {
    /// A recorder writing to `w`: header, schemas and channels now.
    pub fn new(w: W) -> anyhow::Result<Self> {
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("picket-sim-client/", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Lz4))
            .create(w)
            .context("cannot start the MCAP file")?;
        let mut channels = [0u16; 7];
        for (i, (topic, schema)) in CHANNELS.iter().enumerate() {
            let data = proto::schema_for(schema)
                .ok_or_else(|| anyhow::anyhow!("no descriptor for {schema}"))?;
            let sid = writer.add_schema(schema, "protobuf", &data)?;
            channels[i] = writer.add_channel(sid, topic, "protobuf", &BTreeMap::new())?;
        }
        Ok(McapRecorder {
            writer,
            channels,
            sequence: 0,
            base_ns: 0,
            next_base_ns: 0,
            dt_ns: 0,
            episode_id: String::new(),
            scene: None,
            observed: pb::ActRequest::default(),
            episodes: 0,
            buf: Vec::with_capacity(16 * 1024),
        })
    }

    /// Writes a metadata record (e.g. the run's command line settings).
    pub fn metadata(
        &mut self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> anyhow::Result<()> {
        self.writer.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata: entries,
        })?;
        Ok(())
    }

    /// Episodes completely written so far.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    fn put(&mut self, channel: usize, ns: u64, msg: &impl Message) -> anyhow::Result<()> {
        self.buf.clear();
        msg.encode(&mut self.buf)?;
        self.sequence = self.sequence.wrapping_add(1);
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: self.channels[channel],
                sequence: self.sequence,
                log_time: ns,
                publish_time: ns,
            },
            &self.buf,
        )?;
        Ok(())
    }

    fn at(&self, tick: u64) -> u64 {
        self.base_ns + tick * self.dt_ns
    }

    fn truth_and_scene(&mut self, env: &Env) -> anyhow::Result<()> {
        let w = env.world();
        let ns = self.at(w.tick);
        let truth = convert::world_truth(w, &self.episode_id, env.config().dt_s);
        self.put(4, ns, &truth)?;
        let scene = self
            .scene
            .as_mut()
            .expect("start() comes first")
            .tick(&truth, ns);
        self.put(6, ns, &scene)
    }

    /// Writes the summary section and footer; returns the inner writer.
    pub fn finish(mut self) -> anyhow::Result<W> {
        self.writer
            .finish()
            .context("cannot finish the MCAP file")?;
        Ok(self.writer.into_inner())
    }
}

impl<W: Write + Seek> Observer for McapRecorder<W> {
    fn start(&mut self, env: &Env, info: &EpisodeInfo) -> anyhow::Result<()> {
        self.base_ns = self.next_base_ns;
        self.dt_ns = (env.config().dt_s as f64 * NS as f64).round() as u64;
        self.episode_id.clone_from(&info.episode_id);
        let start = convert::episode_start(env, info);
        self.put(0, self.base_ns, &start)?;
        let scene = SceneBuilder::new(start);
        let chart = scene.chart(self.base_ns);
        self.scene = Some(scene);
        self.put(6, self.base_ns, &chart)?;
        self.truth_and_scene(env)
    }

    fn observation(&mut self, env: &Env, req: &pb::ActRequest) -> anyhow::Result<()> {
        self.observed.clone_from(req);
        self.put(1, self.at(env.world().tick), req)
    }

    fn action(&mut self, env: &Env, resp: &pb::ActResponse) -> anyhow::Result<()> {
        let ns = self.at(env.world().tick);
        self.put(2, ns, resp)?;
        // The attention behind the answer, drawn over the observation it weighed.
        let scene =
            self.scene
                .as_ref()
                .expect("start() comes first")
                .attention(&self.observed, resp, ns);
        match scene {
            Some(scene) => self.put(6, ns, &scene),
            None => Ok(()),
        }
    }

    fn step(
        &mut self,
        env: &Env,
        tick: u64,
        r: &StepResult,
        truncated: bool,
    ) -> anyhow::Result<()> {
        let msg = convert::step(&self.episode_id, tick, r, truncated);
        self.put(3, self.at(tick + 1), &msg)?;
        self.truth_and_scene(env)
    }

    fn end(&mut self, env: &Env, done: &Finished) -> anyhow::Result<()> {
        let end_ns = self.at(env.world().tick);
        let msg = convert::episode_end(
            &self.episode_id,
            &done.summary,
            done.truncated,
            &done.model_versions(),
            done.tally.fallbacks(),
        );
        self.put(5, end_ns, &msg)?;
        // One chunk per episode, on disk before the next one starts.
        self.writer.flush().context("cannot flush the MCAP file")?;
        self.next_base_ns = end_ns + NS;
        self.scene = None;
        self.episodes += 1;
        Ok(())
    }
}

/// What a `record` run records.
#[derive(Debug, Clone)]
pub struct RecordConfig {
    /// The scenario (a built-in one or a file).
    pub scenario: sim::Scenario,
    /// Opponents, cycled over the episodes.
    pub opponents: Vec<sim::Opponent>,
    /// Episodes to record.
    pub episodes: u64,
    /// Base seed (episode k uses [`sim::episode_seed`]`(seed, k)`).
    pub seed: u64,
    /// Who drives the escorts.
    pub controller: crate::runner::ControllerKind,
    /// Stop episodes after this many ticks.
    pub max_ticks: Option<u64>,
    /// Draw a progress bar on a terminal.
    pub progress: bool,
    /// Ask the policy for its attention on every tick: it is recorded in
    /// each `/picket/action` answer and drawn in the scene.
    pub attention: Option<pb::AttentionRequest>,
    /// The planner on board (the policy controller only): every recorded
    /// `/picket/observation` carries the tasking its `Act` sent.
    pub planner: Option<sim::planner::PlannerConfig>,
}

/// Records `cfg.episodes` episodes to `path`, one after another as one
/// swarm; returns the finished episodes.
pub async fn run(
    cfg: &RecordConfig,
    path: &Path,
    client: Option<crate::client::PolicyClient>,
) -> anyhow::Result<Vec<Finished>> {
    anyhow::ensure!(!cfg.opponents.is_empty(), "no opponent");
    let mut rec = McapRecorder::create(path)?;
    let mut meta = BTreeMap::new();
    meta.insert("scenario".to_string(), cfg.scenario.name().to_string());
    meta.insert("scenario_sha256".to_string(), cfg.scenario.sha256.clone());
    meta.insert("controller".to_string(), cfg.controller.name().to_string());
    meta.insert("seed".to_string(), cfg.seed.to_string());
    meta.insert("episodes".to_string(), cfg.episodes.to_string());
    meta.insert("attention".to_string(), cfg.attention.is_some().to_string());
    if let Some(p) = &cfg.planner {
        meta.insert("planner".to_string(), p.doctrine_name().to_string());
    }
    let names: Vec<&str> = cfg.opponents.iter().map(|o| o.name).collect();
    meta.insert("opponents".to_string(), names.join(","));
    rec.metadata("picket.recording", meta)?;
    let swarm_id = format!("record-{}", crate::setup::run_id());
    let bar = crate::progress::bar(cfg.episodes, "episodes", cfg.progress);
    let mut out = Vec::new();
    for k in 0..cfg.episodes {
        let opp = cfg.opponents[(k as usize) % cfg.opponents.len()];
        let mut scenario = cfg.scenario.against(&opp);
        scenario.swarm_id.clone_from(&swarm_id);
        let seed = sim::episode_seed(cfg.seed, k);
        let mut env = Env::new(scenario.clone(), seed)?;
        let mut driver =
            crate::runner::Driver::new(cfg.controller, &scenario, seed, client.as_ref())?
                .asking_attention(cfg.attention);
        if let Some(p) = &cfg.planner {
            driver = driver.planning(sim::planner::OnBoard::new(&scenario, p.clone())?)?;
        }
        let info = EpisodeInfo {
            index: k,
            seed,
            swarm_id: swarm_id.clone(),
            episode_id: format!("{}-{}-{k}-{seed:016x}", cfg.scenario.name(), opp.name),
            opponent: opp.name.to_string(),
            controller: cfg.controller.name().to_string(),
        };
        let f = crate::runner::run_episode(&mut env, &mut driver, info, cfg.max_ticks, &mut rec)
            .await?;
        bar.inc(1);
        out.push(f);
    }
    bar.finish_and_clear();
    let mut w = rec.finish()?;
    w.flush()?;
    Ok(out)
}
