//! A training run, `trainer train`: warm start from scripted (and optionally
//! logged) episodes, behaviour-cloning pretraining, then rollouts and
//! updates interleaved, with periodic evaluation on fixed seeds, metrics
//! files, a learning-curve PNG and checkpoints that can be resumed.
//!
//! Output directory layout:
//! - `config.json`: the run's [`TrainConfig`];
//! - `updates.csv`: losses every 25 updates; `episodes.csv`: every training
//!   episode; `eval.jsonl`: every periodic evaluation; `curriculum.jsonl`:
//!   every curriculum advance;
//! - `learning_curve.png`: evaluation win rate per opponent against
//!   environment steps (the paper's Figure 9);
//! - `checkpoints/step-NNNNNNN/`: a servable checkpoint (manifest with
//!   provenance and evaluation metrics, weights) plus `trainer.safetensors`
//!   and `trainer.json` (critics, optimizer moments, counters) for `--resume`;
//! - `final` -> the last checkpoint written, `best` -> the best evaluated.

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
use sim::{Baseline, Outcome, Preset};
use sim_client::setup::{episode_seed, Opponent};

use crate::config::TrainConfig;
use crate::curriculum::Curriculum;
use crate::eval;
use crate::learner::{Batch, Learner, UpdateStats};
use crate::replay::Replay;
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
    /// The configuration (ignored on resume: the checkpoint's is used).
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

/// Everything a run carries between steps.
struct Run {
    opts: RunOptions,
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
    curve: Vec<(u64, Vec<(String, f64)>)>,
    started: Instant,
}

/// Runs training as `opts` says; returns the last checkpoint's directory.
pub fn run(opts: RunOptions) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(opts.out.join("checkpoints"))
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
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
    let mut run = Run::start(opts, &progress)?;
    run.train(&progress)?;
    progress.finish_and_clear();
    Ok(run.opts.out.join("final"))
}

impl Run {
    fn start(opts: RunOptions, progress: &ProgressBar) -> anyhow::Result<Self> {
        let (cfg, resumed) = match &opts.resume {
            Some(dir) => {
                let s: TrainerState = serde_json::from_slice(
                    &std::fs::read(dir.join(STATE_JSON))
                        .with_context(|| format!("{} has no trainer state", dir.display()))?,
                )?;
                (s.config.clone(), Some(s))
            }
            None => (opts.config.clone(), None),
        };
        cfg.validate()?;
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
                controller: Controller::Baseline(Baseline::Scripted),
                record: true,
            })
            .collect();
        progress.set_message(format!("warm start: {} scripted episodes", warm.len()));
        let mut pushed = Ok(());
        fleet.run_all(warm, &bootstrap, |f| {
            if let Some(ep) = f.stored {
                if pushed.is_ok() {
                    pushed = replay.push(ep);
                }
            }
        })?;
        pushed?;
        if let Some(dir) = &opts.episodes_dir {
            let report = crate::ingest::directory(dir)?;
            for w in &report.warnings {
                tracing::warn!("{w}");
            }
            let n = report.episodes.len();
            for ep in report.episodes.into_iter().filter(|e| e.escorts == escorts) {
                replay.push(ep)?;
            }
            tracing::info!(
                files = report.files,
                episodes = n,
                "ingested logged episodes"
            );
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
        Ok(Self {
            env_steps: resumed.as_ref().map_or(0, |s| s.env_steps),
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

    fn train(&mut self, progress: &ProgressBar) -> anyhow::Result<()> {
        let total = self.cfg.schedule.updates;
        progress.set_length(total);
        progress.set_position(self.learner.updates());
        // Behaviour-cloning pretraining (fresh runs only).
        let pretrain = if self.opts.resume.is_some() {
            0
        } else {
            self.cfg.data.pretrain_updates
        };
        for _ in 0..pretrain {
            let s = self.sample_update(true, 0)?;
            if self.learner.updates() % 25 == 0 {
                self.log_update(&s)?;
                progress.set_message(format!(
                    "pretrain (cloning) bc {:.4} critic {:.4}",
                    s.bc_loss, s.critic_loss
                ));
            }
            progress.set_position(self.learner.updates());
            if self.out_of_time() {
                break;
            }
        }
        self.evaluate_and_checkpoint(progress)?;

        let rl_start = self.learner.updates();
        let mut policy = self.learner.snapshot()?;
        let mut fleet = Fleet::new(self.preset, self.cfg.data.envs);
        let mut explore = StdRng::seed_from_u64(self.opts.seed ^ 0xe4b1);
        let mut steps_since = 0usize;
        let t0 = Instant::now();
        let steps0 = self.env_steps;
        let updates0 = self.learner.updates();
        while self.learner.updates() < total && !self.out_of_time() {
            while fleet.free() > 0 {
                let demo = self.rng.random_bool(self.cfg.data.demo_fraction);
                let spec = EpisodeSpec {
                    opponent: self.curriculum.opponent(&mut self.rng),
                    seed: episode_seed(self.opts.seed, self.next_seed),
                    controller: if demo {
                        Controller::Baseline(Baseline::Scripted)
                    } else {
                        Controller::Policy
                    },
                    record: true,
                };
                self.next_seed += 1;
                fleet.start(spec, &policy)?;
            }
            let finished = fleet.step(&policy, Some(&mut explore))?;
            self.env_steps += fleet.running() as u64 + finished.len() as u64;
            for f in finished {
                self.finish_episode(f)?;
            }
            steps_since += 1;
            if steps_since < self.cfg.data.steps_per_update {
                continue;
            }
            steps_since = 0;
            let rl = self.learner.updates() - rl_start;
            let s = self.sample_update(false, rl)?;
            if self.learner.updates() % 25 == 0 {
                self.log_update(&s)?;
                let dt = t0.elapsed().as_secs_f64().max(1e-9);
                progress.set_message(format!(
                    "{} | {:.0} env-steps/s {:.2} updates/s | critic {:.4} q {:.3} bc {:.4} | replay {}",
                    self.curriculum.stage().name(),
                    (self.env_steps - steps0) as f64 / dt,
                    (self.learner.updates() - updates0) as f64 / dt,
                    s.critic_loss,
                    s.q_policy,
                    s.bc_loss,
                    self.replay.transitions()
                ));
            }
            progress.set_position(self.learner.updates());
            if self.learner.updates() % 50 == 0 {
                policy = self.learner.snapshot()?;
            }
            if self.learner.updates() % self.cfg.schedule.eval_every == 0 {
                self.evaluate_and_checkpoint(progress)?;
            }
        }
        let dt = t0.elapsed().as_secs_f64().max(1e-9);
        tracing::info!(
            env_steps_per_s = (self.env_steps - steps0) as f64 / dt,
            updates_per_s = (self.learner.updates() - updates0) as f64 / dt,
            "training loop finished"
        );
        self.evaluate_and_checkpoint(progress)?;
        Ok(())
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

    fn evaluate_and_checkpoint(&mut self, progress: &ProgressBar) -> anyhow::Result<()> {
        progress.set_message("evaluating");
        let policy = self.learner.snapshot()?;
        let opponents = Opponent::all();
        let cells = eval::evaluate(
            &policy,
            self.preset,
            &[Controller::Policy],
            &opponents,
            self.cfg.schedule.eval_episodes,
            EVAL_SEED,
            (opponents.len() * self.cfg.schedule.eval_episodes as usize).min(64),
            || {},
        )?;
        let metrics = eval::manifest_metrics(&cells);
        let overall = metrics.get("win_rate.overall").copied().unwrap_or(0.0);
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
            win_rate = overall,
            "evaluation"
        );
        self.curve.push((
            self.env_steps,
            cells
                .iter()
                .map(|c| (c.opponent.clone(), c.metrics.win_rate.value))
                .collect(),
        ));
        self.plot()?;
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
        if overall > self.best {
            self.best = overall;
            link("best")?;
        }
        Ok(())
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
        checkpoint::save_with(
            &dir,
            manifest,
            &self.learner.policy_vars,
            &[(STATE_JSON, &json), (STATE_TENSORS, &tensor_bytes)],
        )?;
        self.parent = Some(version);
        Ok(dir)
    }

    fn plot(&self) -> anyhow::Result<()> {
        let mut names: Vec<String> = Vec::new();
        for (_, row) in &self.curve {
            for (n, _) in row {
                if !names.contains(n) {
                    names.push(n.clone());
                }
            }
        }
        let curves: Vec<sim_client::plot::Curve> = names
            .iter()
            .map(|n| sim_client::plot::Curve {
                label: n.clone(),
                points: self
                    .curve
                    .iter()
                    .filter_map(|(x, row)| {
                        row.iter()
                            .find(|(m, _)| m == n)
                            .map(|(_, y)| (*x as f64, *y))
                    })
                    .collect(),
                dashed: false,
            })
            .collect();
        sim_client::plot::curves(
            &curves,
            &format!(
                "{}: evaluation win rate ({} episodes per opponent, fixed seeds)",
                self.cfg.name, self.cfg.schedule.eval_episodes
            ),
            "environment steps",
            "win rate",
            0.0..1.0,
            &self.opts.out.join("learning_curve.png"),
        )
    }
}
