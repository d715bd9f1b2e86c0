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
//!   and `trainer.json` (critics, optimizer moments, counters) for `--resume`;
//! - `final` -> the last checkpoint written, `best` -> the best evaluated.
//!
//! The run is a [`Run`] of reusable steps ([`Run::start`],
//! [`Run::pretrain`], [`Run::learn`], [`Run::evaluate_and_checkpoint`],
//! [`Run::add_logged`]): [`run`] strings them together for `trainer train`,
//! and `trainer serve` (`crate::serve`) runs them in cycles as episodes
//! arrive. Each checkpoint is pushed to the policy service when
//! [`RunOptions::push`] says where (`crate::push`); a failed push is
//! logged and reported, never fatal.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use policy::checkpoint::{self, Manifest, Provenance};
use policy::encoding::Normalization;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use sim::{episode_seed, Opponent};
use sim::{Outcome, Preset};

use crate::config::{ScheduleConfig, TrainConfig};
use crate::curriculum::Curriculum;
use crate::eval;
use crate::learner::{Batch, Learner, UpdateStats};
use crate::push::{PushReport, PushTarget, Pusher};
use crate::replay::{Replay, StoredEpisode};
use crate::rollout::{Controller, EpisodeSpec, Finished, Fleet};

/// The trainer's own state in a checkpoint (`trainer.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainerState {
    /// The run's configuration.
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
}

/// File names of the trainer state inside a checkpoint directory.
pub const STATE_JSON: &str = "trainer.json";
/// Critics and optimizer moments.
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
            None => (self.config.clone(), None),
        };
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

/// Seed base of periodic evaluations (fixed, separate from training seeds).
const EVAL_SEED: u64 = 0xE7A1;

struct Files {
    updates: File,
    episodes: File,
    eval: File,
    curriculum: File,
}

fn append(path: &Path, header: Option<&str>) -> anyhow::Result<File> {
    let fresh = !path.exists();
    let mut f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    if let (true, Some(h)) = (fresh, header) {
        writeln!(f, "{h}")?;
    }
    Ok(f)
}

/// The rollout side of learning, kept across [`Run::learn`] calls.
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
    preset: Preset,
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
    /// Starts a run: configuration (the resumed checkpoint's, if any),
    /// the warm start (teacher episodes), then `logged` episodes (those
    /// with another escort count than the scenario's are left out), the
    /// learner (normalization measured on that data for a fresh run, the
    /// checkpoint's on resume) and the metrics files.
    pub fn start(
        opts: RunOptions,
        logged: Vec<StoredEpisode>,
        progress: ProgressBar,
    ) -> anyhow::Result<Self> {
        std::fs::create_dir_all(opts.out.join("checkpoints"))
            .with_context(|| format!("cannot create {}", opts.out.display()))?;
        let (cfg, resumed) = opts.resolve()?;
        let config_path = opts.out.join("config.json");
        std::fs::write(&config_path, serde_json::to_vec_pretty(&cfg)?)?;
        let preset = Preset::from_name(&cfg.scenario)?;
        let escorts = preset.config().num_escorts;
        let seed = resumed.as_ref().map_or(opts.seed, |s| s.seed);
        let mut rng = StdRng::seed_from_u64(seed ^ resumed.as_ref().map_or(0, |s| s.updates));
        let mut replay = Replay::new(cfg.data.replay_transitions, cfg.data.replay_bytes);

        // Warm start: the scripted escort against the first stage's
        // opponents (and the adaptive one), plus any logged episodes.
        let curriculum = resumed
            .as_ref()
            .map(|s| s.curriculum.clone())
            .unwrap_or_else(|| {
                Curriculum::new(cfg.schedule.advance_threshold, cfg.schedule.advance_window)
            });
        let init = policy::checkpoint::seeded_weights(&cfg.model, seed)?;
        let bootstrap =
            Learner::new(&cfg, escorts, &init, Normalization::default(), seed)?.snapshot()?;
        let mut fleet = Fleet::new(preset, cfg.data.envs.max(8));
        let warm: Vec<EpisodeSpec> = (0..cfg.data.warmup_episodes as u64)
            .map(|k| EpisodeSpec {
                opponent: curriculum.opponent(&mut rng),
                seed: episode_seed(seed ^ 0x5eed, k),
                controller: Controller::Teacher,
                record: true,
                label: false,
            })
            .collect();
        progress.set_message(format!("warm start: {} teacher episodes", warm.len()));
        let mut pushed = Ok(());
        fleet.run_all(warm, &bootstrap, |f| {
            if let Some(ep) = f.stored {
                if pushed.is_ok() {
                    pushed = replay.push(ep);
                }
            }
        })?;
        pushed?;
        for ep in logged.into_iter().filter(|e| e.escorts == escorts) {
            replay.push(ep)?;
        }

        let (normalization, init_vars, parent) = match &opts.resume {
            Some(dir) => {
                let m = checkpoint::read_manifest(dir)?;
                (m.normalization.clone(), init, Some(m.version.clone()))
            }
            None => (
                crate::normalize::measure(
                    (0..replay.len()).flat_map(|i| replay.episode(i).ticks.iter()),
                ),
                init,
                None,
            ),
        };
        let mut learner = Learner::new(&cfg, escorts, &init_vars, normalization, seed)?;
        if let (Some(dir), Some(s)) = (&opts.resume, &resumed) {
            learner.load_policy_weights(&dir.join(checkpoint::WEIGHTS_FILE))?;
            let state =
                candle_core::safetensors::load(dir.join(STATE_TENSORS), &candle_core::Device::Cpu)?;
            learner.restore(&state, s.updates, s.optimizer_steps)?;
        }
        let files = Files {
            updates: append(
                &opts.out.join("updates.csv"),
                Some("update,env_steps,elapsed_s,critic_loss,actor_loss,bc_loss,q_policy,log_prob,grad_actor,grad_meta,grad_critic"),
            )?,
            episodes: append(
                &opts.out.join("episodes.csv"),
                Some("episode,update,env_steps,controller,opponent,outcome,damage,steps,return"),
            )?,
            eval: append(&opts.out.join("eval.jsonl"), None)?,
            curriculum: append(&opts.out.join("curriculum.jsonl"), None)?,
        };
        let pusher = opts.push.clone().map(Pusher::new);
        Ok(Self {
            progress,
            collect: None,
            pusher,
            last_push: None,
            last_checkpoint: None,
            resumed_from: opts.resume.clone(),
            // A fresh run's steps start with its warm-start demonstrations.
            env_steps: resumed.as_ref().map_or(fleet.env_steps(), |s| s.env_steps),
            episodes: resumed.as_ref().map_or(0, |s| s.episodes),
            next_seed: resumed.as_ref().map_or(0, |s| s.episodes) + 1_000_000,
            curriculum,
            opts,
            cfg,
            preset,
            learner,
            replay,
            rng,
            files,
            parent,
            best: f64::NEG_INFINITY,
            curve: Vec::new(),
            started: Instant::now(),
        })
    }

    fn sample_update(&mut self, pretrain: bool, rl_updates: u64) -> anyhow::Result<UpdateStats> {
        let a = &self.cfg.algorithm;
        let segments = self.replay.sample(
            &mut self.rng,
            self.cfg.segments_per_update(),
            a.segment,
            self.cfg.burn_in(),
        );
        let batch = Batch::new(&self.replay, &segments, &candle_core::Device::Cpu)?;
        let bc = self.learner.bc_weight(rl_updates);
        self.learner.update(&batch, pretrain, bc)
    }

    fn log_update(&mut self, s: &UpdateStats) -> anyhow::Result<()> {
        writeln!(
            self.files.updates,
            "{},{},{:.1},{:.5},{:.5},{:.5},{:.4},{:.3},{:.3},{:.3},{:.3}",
            self.learner.updates(),
            self.env_steps,
            self.started.elapsed().as_secs_f64(),
            s.critic_loss,
            s.actor_loss,
            s.bc_loss,
            s.q_policy,
            s.log_prob,
            s.grad_norms[0],
            s.grad_norms[1],
            s.grad_norms[2]
        )?;
        Ok(())
    }

    fn out_of_time(&self) -> bool {
        let limit = self.cfg.schedule.time_limit_s;
        limit > 0 && self.started.elapsed().as_secs() >= limit
    }

    /// `trainer train`: cloning pretraining (fresh runs), a checkpoint,
    /// then learning with a checkpoint every `eval_every` updates until the
    /// run's updates or time are spent, and a last checkpoint.
    fn train(&mut self) -> anyhow::Result<()> {
        let total = self.cfg.schedule.updates;
        self.progress.set_length(total);
        self.progress.set_position(self.learner.updates());
        let in_time = |r: &Run| {
            if r.out_of_time() {
                Flow::Stop
            } else {
                Flow::Continue
            }
        };
        // Behaviour cloning, then the DAgger rounds (fresh runs only).
        if self.opts.resume.is_none() {
            self.pretrain(self.cfg.data.pretrain_updates, in_time)?;
            for round in 0..self.cfg.data.dagger_rounds {
                if self.out_of_time() {
                    break;
                }
                // Each round's clone evaluated and checkpointed: the
                // learning curve of the cloning phase, and `best` among them.
                self.evaluate_and_checkpoint()?;
                self.dagger_round(round)?;
                self.pretrain(self.cfg.data.dagger_updates, in_time)?;
            }
        }
        self.evaluate_and_checkpoint()?;
        let every = self.cfg.schedule.eval_every;
        while self.learner.updates() < total && !self.out_of_time() {
            let next = ((self.learner.updates() / every + 1) * every).min(total);
            self.learn(next, in_time)?;
            if self.learner.updates().is_multiple_of(every) {
                self.evaluate_and_checkpoint()?;
            }
        }
        if let Some(c) = &self.collect {
            let dt = c.t0.elapsed().as_secs_f64().max(1e-9);
            tracing::info!(
                env_steps_per_s = (self.env_steps - c.steps0) as f64 / dt,
                updates_per_s = (self.learner.updates() - c.updates0) as f64 / dt,
                "training loop finished"
            );
        }
        self.evaluate_and_checkpoint()?;
        Ok(())
    }

    /// Up to `updates` behaviour-cloning updates on the replay (the critic
    /// learns too), `observer` asked after each whether to go on.
    pub fn pretrain(
        &mut self,
        updates: u64,
        mut observer: impl FnMut(&Run) -> Flow,
    ) -> anyhow::Result<()> {
        for _ in 0..updates {
            let s = self.sample_update(true, 0)?;
            if self.learner.updates().is_multiple_of(25) {
                self.log_update(&s)?;
                self.progress.set_message(format!(
                    "pretrain (cloning) bc {:.4} critic {:.4}",
                    s.bc_loss, s.critic_loss
                ));
            }
            self.progress.set_position(self.learner.updates());
            if observer(self) == Flow::Stop {
                break;
            }
        }
        Ok(())
    }

    /// One DAgger round: `data.dagger_episodes` episodes of the current
    /// policy (deterministic, as it is evaluated and served), each tick
    /// labelled with the scripted escort's answer, logged and added to the
    /// replay, so the next cloning updates correct the policy on the states
    /// it reaches itself rather than only on the scripted escort's.
    pub fn dagger_round(&mut self, round: u32) -> anyhow::Result<()> {
        let n = self.cfg.data.dagger_episodes;
        self.progress.set_message(format!(
            "DAgger round {}: {n} labelled policy episodes",
            round + 1
        ));
        let specs: Vec<EpisodeSpec> = (0..n)
            .map(|_| {
                let spec = EpisodeSpec {
                    opponent: self.curriculum.opponent(&mut self.rng),
                    seed: episode_seed(self.opts.seed, self.next_seed),
                    controller: Controller::Policy,
                    record: true,
                    label: true,
                };
                self.next_seed += 1;
                spec
            })
            .collect();
        let policy = self.learner.snapshot()?;
        let mut fleet = Fleet::new(self.preset, self.cfg.data.envs.max(8));
        let mut finished = Vec::with_capacity(n);
        fleet.run_all(specs, &policy, |f| finished.push(f))?;
        self.env_steps += fleet.env_steps();
        let wins = finished
            .iter()
            .filter(|f| f.summary.outcome == Some(Outcome::Success))
            .count();
        tracing::info!(
            round = round + 1,
            episodes = n,
            wins,
            "DAgger round collected"
        );
        for f in finished {
            self.finish_episode(f)?;
        }
        Ok(())
    }

    /// Actor-critic learning until `until` updates are done: with
    /// [`Rollouts::Simulator`], simulator episodes (the policy with
    /// exploration, snapshotted every 50 updates, and scripted
    /// demonstrations) step between updates and land in the replay; with
    /// [`Rollouts::LoggedOnly`], updates only. `observer` is asked after
    /// each update whether to go on. The rollouts in flight carry over to
    /// the next call.
    pub fn learn(
        &mut self,
        until: u64,
        mut observer: impl FnMut(&Run) -> Flow,
    ) -> anyhow::Result<()> {
        let mut c = match self.collect.take() {
            Some(c) => c,
            None => Collect {
                policy: self.learner.snapshot()?,
                fleet: Fleet::new(self.preset, self.cfg.data.envs),
                explore: StdRng::seed_from_u64(self.opts.seed ^ 0xe4b1),
                steps_since: 0,
                t0: Instant::now(),
                steps0: self.env_steps,
                updates0: self.learner.updates(),
                rl_start: self.learner.updates(),
            },
        };
        while self.learner.updates() < until {
            if self.opts.rollouts == Rollouts::Simulator {
                while c.fleet.free() > 0 {
                    let demo = self.rng.random_bool(self.cfg.data.demo_fraction);
                    let spec = EpisodeSpec {
                        opponent: self.curriculum.opponent(&mut self.rng),
                        seed: episode_seed(self.opts.seed, self.next_seed),
                        controller: if demo {
                            Controller::Teacher
                        } else {
                            Controller::Policy
                        },
                        record: true,
                        label: self.cfg.data.label_rollouts,
                    };
                    self.next_seed += 1;
                    c.fleet.start(spec, &c.policy)?;
                }
                let finished = c.fleet.step(&c.policy, Some(&mut c.explore))?;
                self.env_steps += c.fleet.running() as u64 + finished.len() as u64;
                for f in finished {
                    self.finish_episode(f)?;
                }
                c.steps_since += 1;
                if c.steps_since < self.cfg.data.steps_per_update {
                    continue;
                }
                c.steps_since = 0;
            }
            let rl = self.learner.updates() - c.rl_start;
            let s = self.sample_update(false, rl)?;
            if self.learner.updates().is_multiple_of(25) {
                self.log_update(&s)?;
                let dt = c.t0.elapsed().as_secs_f64().max(1e-9);
                self.progress.set_message(format!(
                    "{} | {:.0} env-steps/s {:.2} updates/s | critic {:.4} q {:.3} bc {:.4} | replay {}",
                    self.curriculum.stage().name(),
                    (self.env_steps - c.steps0) as f64 / dt,
                    (self.learner.updates() - c.updates0) as f64 / dt,
                    s.critic_loss,
                    s.q_policy,
                    s.bc_loss,
                    self.replay.transitions()
                ));
            }
            self.progress.set_position(self.learner.updates());
            if self.opts.rollouts == Rollouts::Simulator
                && self.learner.updates().is_multiple_of(50)
            {
                c.policy = self.learner.snapshot()?;
            }
            if observer(self) == Flow::Stop {
                break;
            }
        }
        self.collect = Some(c);
        Ok(())
    }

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

    fn finish_episode(&mut self, f: Finished) -> anyhow::Result<()> {
        let won = f.summary.outcome == Some(Outcome::Success);
        self.episodes += 1;
        writeln!(
            self.files.episodes,
            "{},{},{},{},{},{:?},{:.2},{},{:.3}",
            self.episodes,
            self.learner.updates(),
            self.env_steps,
            eval::controller_name(f.spec.controller),
            f.spec.opponent.name,
            f.summary.outcome,
            f.summary.damage,
            f.summary.steps,
            f.summary.episode_return
        )?;
        if f.spec.controller == Controller::Policy {
            if let Some(adv) = self.curriculum.record(&f.spec.opponent, won) {
                tracing::info!(
                    from = adv.from.name(),
                    to = adv.to.name(),
                    win_rate = adv.win_rate,
                    "curriculum advance"
                );
                let line = serde_json::json!({
                    "update": self.learner.updates(),
                    "env_steps": self.env_steps,
                    "advance": adv,
                });
                writeln!(self.files.curriculum, "{line}")?;
            }
        }
        if let Some(ep) = f.stored {
            self.replay.push(ep)?;
        }
        Ok(())
    }

    /// Evaluates the policy on fixed seeds against every opponent
    /// (`schedule.eval_episodes` each; none when 0, and the manifest then
    /// carries no metrics), writes the checkpoint atomically, points
    /// `final` (and `best`, when it is the best evaluated) at it, and
    /// pushes it to the policy service if the run has a push target.
    /// Returns the checkpoint's directory.
    pub fn evaluate_and_checkpoint(&mut self) -> anyhow::Result<PathBuf> {
        let episodes = self.cfg.schedule.eval_episodes;
        let mut metrics = std::collections::BTreeMap::new();
        if episodes > 0 {
            self.progress.set_message("evaluating");
            let policy = self.learner.snapshot()?;
            let opponents = Opponent::all();
            let plan = eval::Plan {
                preset: self.preset,
                controllers: &[Controller::Policy],
                opponents: &opponents,
                episodes,
                seed: EVAL_SEED,
                capacity: (opponents.len() * episodes as usize).min(64),
            };
            let cells = eval::evaluate(&policy, &plan, || {})?;
            metrics = eval::manifest_metrics(&cells);
            let line = serde_json::json!({
                "update": self.learner.updates(),
                "env_steps": self.env_steps,
                "elapsed_s": self.started.elapsed().as_secs_f64(),
                "stage": self.curriculum.stage().name(),
                "metrics": metrics,
            });
            writeln!(self.files.eval, "{line}")?;
            tracing::info!(
                update = self.learner.updates(),
                win_rate = metrics.get("win_rate.overall").copied().unwrap_or(0.0),
                "evaluation"
            );
            self.curve.push(CurvePoint {
                env_steps: self.env_steps,
                elapsed_s: self.started.elapsed().as_secs_f64(),
                win_rates: cells
                    .iter()
                    .map(|c| (c.opponent.clone(), c.metrics.win_rate.value))
                    .collect(),
            });
            self.plot()?;
        }
        let overall = metrics.get("win_rate.overall").copied();
        let dir = self.checkpoint(metrics)?;
        let link = |name: &str| -> anyhow::Result<()> {
            let path = self.opts.out.join(name);
            let tmp = self.opts.out.join(format!(".{name}.tmp"));
            let _ = std::fs::remove_file(&tmp);
            std::os::unix::fs::symlink(dir.strip_prefix(&self.opts.out).unwrap_or(&dir), &tmp)?;
            std::fs::rename(&tmp, &path)?;
            Ok(())
        };
        link("final")?;
        if let Some(overall) = overall.filter(|o| *o > self.best) {
            self.best = overall;
            link("best")?;
        }
        self.push(&dir);
        Ok(dir)
    }

    /// Pushes the checkpoint at `dir` if the run has a push target and that
    /// version was not pushed successfully already. A failure is logged
    /// and kept for [`Run::last_push`]; it never stops the run.
    fn push(&mut self, dir: &Path) {
        let Some(pusher) = &mut self.pusher else {
            return;
        };
        let Some((_, manifest)) = &self.last_checkpoint else {
            return;
        };
        if self
            .last_push
            .as_ref()
            .is_some_and(|p| p.ok() && p.version == manifest.version)
        {
            return;
        }
        self.progress.set_message("pushing");
        let report = pusher.push(dir, &manifest.version);
        self.last_push = Some(report);
    }

    fn checkpoint(
        &mut self,
        eval: std::collections::BTreeMap<String, f64>,
    ) -> anyhow::Result<PathBuf> {
        let version = format!(
            "{}-s{}-u{:07}",
            self.cfg.name,
            self.opts.seed,
            self.learner.updates()
        );
        let dir = self
            .opts
            .out
            .join("checkpoints")
            .join(format!("step-{:07}", self.learner.updates()));
        if dir.exists() {
            self.last_checkpoint = Some((dir.clone(), checkpoint::read_manifest(&dir)?));
            return Ok(dir);
        }
        let mut manifest = Manifest::new(version.clone(), self.cfg.model.clone());
        manifest.parent = self.parent.clone();
        manifest.step = self.learner.updates();
        manifest.normalization = self.learner.policy().normalization().clone();
        manifest.eval = eval;
        manifest.provenance = Provenance {
            command: self.opts.command.clone(),
            seed: self.opts.seed,
        };
        let state = TrainerState {
            config: self.cfg.clone(),
            updates: self.learner.updates(),
            optimizer_steps: self.learner.optimizer_steps(),
            env_steps: self.env_steps,
            episodes: self.episodes,
            curriculum: self.curriculum.clone(),
            seed: self.opts.seed,
        };
        let tensors_tmp = self.opts.out.join(format!(".{STATE_TENSORS}.tmp"));
        candle_core::safetensors::save(&self.learner.state_tensors(), &tensors_tmp)?;
        let tensor_bytes = std::fs::read(&tensors_tmp)?;
        std::fs::remove_file(&tensors_tmp)?;
        let json = serde_json::to_vec_pretty(&state)?;
        let written = checkpoint::save_with(
            &dir,
            manifest,
            &self.learner.policy_vars,
            &[(STATE_JSON, &json), (STATE_TENSORS, &tensor_bytes)],
        )?;
        self.parent = Some(version);
        self.last_checkpoint = Some((dir.clone(), written));
        Ok(dir)
    }

    /// `learning_curve.png` (win rate against environment steps) and
    /// `learning_curve_wall.png` (against wall-clock minutes).
    fn plot(&self) -> anyhow::Result<()> {
        let mut names: Vec<String> = Vec::new();
        for p in &self.curve {
            for (n, _) in &p.win_rates {
                if !names.contains(n) {
                    names.push(n.clone());
                }
            }
        }
        let title = format!(
            "{}: evaluation win rate ({} episodes per opponent, fixed seeds)",
            self.cfg.name, self.cfg.schedule.eval_episodes
        );
        type XOf = fn(&CurvePoint) -> f64;
        let axes: [(&str, &str, XOf); 2] = [
            ("learning_curve.png", "environment steps", |p| {
                p.env_steps as f64
            }),
            ("learning_curve_wall.png", "wall clock, minutes", |p| {
                p.elapsed_s / 60.0
            }),
        ];
        for (file, x_desc, x_of) in axes {
            let curves: Vec<charts::Curve> = names
                .iter()
                .map(|n| charts::Curve {
                    label: n.clone(),
                    points: self
                        .curve
                        .iter()
                        .filter_map(|p| {
                            p.win_rates
                                .iter()
                                .find(|(m, _)| m == n)
                                .map(|(_, y)| (x_of(p), *y))
                        })
                        .collect(),
                    dashed: false,
                })
                .collect();
            charts::curves(
                &curves,
                &title,
                x_desc,
                "win rate",
                0.0..1.0,
                &self.opts.out.join(file),
            )?;
        }
        Ok(())
    }
}
