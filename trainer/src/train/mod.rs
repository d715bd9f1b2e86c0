//! A training run, `trainer train`: warm start from scripted (and optionally
//! logged) episodes, behaviour-cloning pretraining, DAgger rounds (the
//! policy's own episodes labelled by the scripted escort, then more
//! cloning), then rollouts and updates interleaved, with periodic evaluation
//! on fixed seeds, metrics files, a learning-curve PNG and checkpoints that
//! can be resumed.
//!
//! Output directory layout:
//! - `config.json`: the run's [`TrainConfig`];
//! - `updates.csv`: losses every 25 updates; `episodes.csv`: every training
//!   episode; `eval.jsonl`: every periodic evaluation; `curriculum.jsonl`:
//!   every curriculum advance;
//! - `learning_curve.png`: evaluation win rate per opponent against
//!   environment steps (the paper's Figure 9), and `learning_curve_wall.png`
//!   against wall-clock minutes;
//! - `checkpoints/step-NNNNNNN/`: a servable checkpoint (manifest with
//!   provenance and evaluation metrics, weights) plus `trainer.safetensors`
//!   (the method's networks, optimizer moments) and `trainer.json` (the
//!   configuration, counters) for `--resume`;
//! - `final` -> the last checkpoint written, `best` -> the best evaluated.
//!
//! A run is a [`Run`] ([`Run::start`]) walked through its [`Phase`]s by
//! one driver, [`Run::drive`] (`drive.rs`): cloning, DAgger rounds, the
//! method's learning, checkpoints, in the order a [`Plan`] hands them out.
//! [`run`] drives [`TrainPlan`] for `trainer train` (and `trainer
//! tables`); `trainer serve` (`crate::serve`) drives its cycles, taking in
//! episodes as they arrive ([`Run::add_logged`]) between them. The steps
//! live by job: [`start`](Run::start) in `start.rs`, the phases' learning
//! steps in `learn.rs`, evaluation, checkpoints, push and plots in
//! `publish.rs`. Each checkpoint is pushed to the policy service when
//! [`RunOptions::push`] says where (`crate::push`); a failed push is
//! logged and reported, never fatal.

mod drive;
mod learn;
mod publish;
mod start;

pub use drive::{Phase, Plan, TrainPlan};

use publish::Files;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use policy::checkpoint::{self, Manifest};
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};
use sim::ScenarioMix;

use crate::config::{ScheduleConfig, TrainConfig};
use crate::curriculum::Curriculum;
use crate::learner::Learner;
use crate::push::{PushReport, PushTarget, Pusher};
use crate::replay::{Replay, StoredEpisode};
use crate::rollout::Fleet;

/// The trainer's own state in a checkpoint (`trainer.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainerState {
    /// The run's configuration (one written before the method was one
    /// tagged field is read through `config::upgrade`).
    #[serde(deserialize_with = "crate::config::upgraded")]
    pub config: TrainConfig,
    /// Gradient updates done.
    pub updates: u64,
    /// Optimizer steps (actor, critic).
    pub optimizer_steps: (u64, u64),
    /// Environment steps taken.
    pub env_steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// The curriculum.
    pub curriculum: Curriculum,
    /// The run's seed.
    pub seed: u64,
    /// Seconds of training over every invocation of the run (the budget of
    /// an on-policy run; 0 in states written before it was kept).
    #[serde(default)]
    pub train_s: f64,
}

impl TrainerState {
    /// Whether the run this state was saved from has spent its budget.
    pub fn finished(&self) -> bool {
        self.config
            .schedule
            .spent(self.updates, self.env_steps, self.train_s)
    }
}

/// File names of the trainer state inside a checkpoint directory.
pub const STATE_JSON: &str = "trainer.json";
/// The method's networks and the optimizers' moments.
pub const STATE_TENSORS: &str = "trainer.safetensors";

/// How to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The configuration (on resume the checkpoint's is used, with `length` applied).
    pub config: TrainConfig,
    /// Output directory.
    pub out: PathBuf,
    /// Seed of everything random in the run.
    pub seed: u64,
    /// Resume from this checkpoint (written by a run's `--out`).
    pub resume: Option<PathBuf>,
    /// A fresh run whose policy starts from this servable checkpoint (its
    /// architecture, doctrine, normalization and weights; the critics start
    /// fresh): how the actor-critic phase (`cpu-rl`) improves a clone.
    pub init_from: Option<PathBuf>,
    /// Also warm-start from the logged episodes in this directory.
    pub episodes_dir: Option<PathBuf>,
    /// The command line, for provenance.
    pub command: String,
    /// Draw a progress bar.
    pub progress: bool,
    /// Push each checkpoint to this policy service.
    pub push: Option<PushTarget>,
    /// Where new experience comes from besides logged episodes.
    pub rollouts: Rollouts,
    /// The run's length as given on the command line: it applies on resume
    /// too, so a finished run can be continued for more updates.
    pub length: RunLength,
}

impl RunOptions {
    /// The configuration the run uses, validated: the resumed checkpoint's
    /// (with `length` applied) and its trainer state, or `config` for a fresh run.
    pub fn resolve(&self) -> anyhow::Result<(TrainConfig, Option<TrainerState>)> {
        let (cfg, resumed) = match &self.resume {
            Some(dir) => {
                let s: TrainerState = serde_json::from_slice(
                    &std::fs::read(dir.join(STATE_JSON))
                        .with_context(|| format!("{} has no trainer state", dir.display()))?,
                )?;
                let mut cfg = s.config.clone();
                self.length.apply(&mut cfg.schedule);
                (cfg, Some(s))
            }
            None => {
                let mut cfg = self.config.clone();
                if let Some(dir) = &self.init_from {
                    cfg.model = checkpoint::read_manifest(dir)
                        .with_context(|| format!("--init-from {}", dir.display()))?
                        .config;
                }
                (cfg, None)
            }
        };
        anyhow::ensure!(
            self.resume.is_none() || self.init_from.is_none(),
            "--resume continues a run and --init-from starts one: give one of them"
        );
        cfg.validate()?;
        Ok((cfg, resumed))
    }
}

/// Run length overrides (`--updates`, `--time-limit-s`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunLength {
    /// Total updates of the run.
    pub updates: Option<u64>,
    /// Wall-clock limit of this invocation, seconds (0 for none).
    pub time_limit_s: Option<u64>,
}

impl RunLength {
    /// Writes the overrides into `schedule`.
    pub fn apply(&self, schedule: &mut ScheduleConfig) {
        if let Some(u) = self.updates {
            schedule.updates = u;
        }
        if let Some(t) = self.time_limit_s {
            schedule.time_limit_s = t;
        }
    }
}

/// Whether a run also collects experience by rolling out the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rollouts {
    /// In-process simulator episodes (the policy with exploration, and a
    /// fraction of scripted demonstrations) interleaved with the updates.
    Simulator,
    /// Only what is in the replay: the warm start and logged episodes.
    LoggedOnly,
}

/// What a step of the run should do next, as its observer says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Go on.
    Continue,
    /// Stop after the update just done.
    Stop,
}

impl Flow {
    /// `Stop` when `stop`, else `Continue`.
    pub fn stop_if(stop: bool) -> Self {
        if stop {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

/// Seed base of periodic evaluations (fixed, separate from training seeds).
const EVAL_SEED: u64 = 0xE7A1;

/// The rollout side of a replay method's learning, kept from one learning
/// phase to the next.
struct Collect {
    policy: policy::Policy,
    fleet: Fleet,
    explore: StdRng,
    steps_since: usize,
    t0: Instant,
    steps0: u64,
    updates0: u64,
    rl_start: u64,
}

/// Everything a run carries between steps.
pub struct Run {
    opts: RunOptions,
    progress: ProgressBar,
    cfg: TrainConfig,
    /// What the run's episodes play (`TrainConfig::scenario`).
    scenarios: ScenarioMix,
    learner: Learner,
    replay: Replay,
    curriculum: Curriculum,
    rng: StdRng,
    files: Files,
    env_steps: u64,
    episodes: u64,
    next_seed: u64,
    parent: Option<String>,
    best: f64,
    /// The evaluations so far, for the learning curves.
    curve: Vec<CurvePoint>,
    started: Instant,
    /// Seconds of training before this invocation (a resumed run's).
    train_s_before: f64,
    collect: Option<Collect>,
    pusher: Option<Pusher>,
    last_push: Option<PushReport>,
    last_checkpoint: Option<(PathBuf, Manifest)>,
    resumed_from: Option<PathBuf>,
}

/// One evaluation on the learning curves.
struct CurvePoint {
    env_steps: u64,
    elapsed_s: f64,
    /// Win rate per opponent (and `overall`).
    win_rates: Vec<(String, f64)>,
}

/// Runs training as `opts` says; returns the last checkpoint's directory.
pub fn run(opts: RunOptions) -> anyhow::Result<PathBuf> {
    let progress = if opts.progress {
        ProgressBar::new(0)
    } else {
        ProgressBar::hidden()
    };
    progress.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} updates {msg}",
        )
        .expect("a valid template"),
    );
    let logged = match &opts.episodes_dir {
        Some(dir) => {
            // Encoded with the doctrine of the model they will train (the
            // resumed checkpoint's on resume).
            let (cfg, _) = opts.resolve()?;
            let report = crate::ingest::directory(dir, &cfg.model.tactics, &cfg.limits)?;
            for w in &report.warnings {
                tracing::warn!("{w}");
            }
            tracing::info!(
                files = report.files,
                episodes = report.episodes.len(),
                "ingested logged episodes"
            );
            report.episodes
        }
        None => Vec::new(),
    };
    let mut run = Run::start(opts, logged, progress.clone())?;
    run.train()?;
    progress.finish_and_clear();
    Ok(run.opts.out.join("final"))
}

/// The published checkpoints under `out/checkpoints` (visible directories
/// with a readable manifest; hidden ones are being written), oldest first.
pub fn checkpoints(out: &Path) -> anyhow::Result<Vec<(PathBuf, Manifest)>> {
    let dir = out.join("checkpoints");
    let entries = match std::fs::read_dir(&dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", dir.display())),
    };
    let mut found = Vec::new();
    for entry in entries {
        let path = entry?.path();
        let visible = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| !n.starts_with('.'));
        if !visible || !path.is_dir() {
            continue;
        }
        match checkpoint::read_manifest(&path) {
            Ok(m) => found.push((path, m)),
            Err(e) => tracing::warn!("ignoring {}: {e}", path.display()),
        }
    }
    found.sort_by(|a, b| (a.1.step, &a.0).cmp(&(b.1.step, &b.0)));
    Ok(found)
}

/// The newest checkpoint under `out/checkpoints` that holds trainer state
/// (highest step).
pub fn latest_checkpoint(out: &Path) -> anyhow::Result<Option<PathBuf>> {
    Ok(checkpoints(out)?
        .into_iter()
        .rev()
        .map(|(p, _)| p)
        .find(|p| p.join(STATE_JSON).is_file()))
}

/// Counters of a run, for status reports.
#[derive(Debug, Clone, Default)]
pub struct Counters {
    /// Gradient updates done.
    pub updates: u64,
    /// Environment steps of rollouts.
    pub env_steps: u64,
    /// Rollout episodes finished.
    pub episodes: u64,
    /// Episodes in the replay.
    pub replay_episodes: usize,
    /// Transitions in the replay.
    pub replay_transitions: usize,
    /// The curriculum stage's name.
    pub stage: &'static str,
}

impl Run {
    /// Adds logged episodes to the replay; those with another escort count
    /// than the scenario's are left out. Returns how many were added.
    pub fn add_logged(&mut self, episodes: Vec<StoredEpisode>) -> anyhow::Result<usize> {
        let escorts = self.learner.escorts();
        let mut added = 0;
        for ep in episodes.into_iter().filter(|e| e.escorts == escorts) {
            self.replay.push(ep)?;
            added += 1;
        }
        Ok(added)
    }

    /// The run's counters now.
    pub fn counters(&self) -> Counters {
        Counters {
            updates: self.learner.updates(),
            env_steps: self.env_steps,
            episodes: self.episodes,
            replay_episodes: self.replay.len(),
            replay_transitions: self.replay.transitions(),
            stage: self.curriculum.stage().name(),
        }
    }

    /// The escorts of the run's scenario.
    pub fn escorts(&self) -> usize {
        self.learner.escorts()
    }

    /// The run's configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The last checkpoint this process wrote (its directory and manifest).
    pub fn last_checkpoint(&self) -> Option<&(PathBuf, Manifest)> {
        self.last_checkpoint.as_ref()
    }

    /// The last push to the policy service, if any.
    pub fn last_push(&self) -> Option<&PushReport> {
        self.last_push.as_ref()
    }

    /// The checkpoint the run resumed from.
    pub fn resumed_from(&self) -> Option<&Path> {
        self.resumed_from.as_deref()
    }

    /// The policy's weights, by name.
    pub fn policy_weights(&self) -> anyhow::Result<HashMap<String, candle_core::Tensor>> {
        self.learner.policy_weights()
    }

    /// Sets the policy's weights (every one, in its shape, finite): a
    /// federated round starts from the global weights (`crate::edge`).
    pub fn set_policy_weights(
        &mut self,
        tensors: &HashMap<String, candle_core::Tensor>,
    ) -> anyhow::Result<()> {
        self.learner.set_policy_weights(tensors)
    }

    /// Sets (or clears) the proximal term of the actor's steps.
    pub fn set_proximal(&mut self, proximal: Option<crate::learner::actor::Proximal>) {
        self.learner.set_proximal(proximal);
    }
}
