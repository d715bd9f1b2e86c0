//! [`Run::start`]: a run's configuration (the resumed checkpoint's, if
//! any), its warm start (teacher episodes, then logged ones), its learner
//! (normalization measured on that data, or the checkpoint's) and its
//! metrics files.

use std::time::Instant;

use anyhow::Context;
use indicatif::ProgressBar;
use policy::checkpoint;
use policy::encoding::Normalization;
use rand::rngs::StdRng;
use rand::SeedableRng;
use sim::episode_seed;
use sim::ScenarioMix;

use crate::curriculum::Curriculum;
use crate::learner::Learner;
use crate::push::Pusher;
use crate::replay::{Replay, StoredEpisode};
use crate::rollout::{Controller, EpisodeSpec, Fleet};

use super::{Files, Run, RunOptions, STATE_TENSORS};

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
        let scenarios = ScenarioMix::parse(&cfg.scenario)?;
        let escorts = scenarios.first().config.num_escorts;
        let seed = resumed.as_ref().map_or(opts.seed, |s| s.seed);
        let mut rng = StdRng::seed_from_u64(seed ^ resumed.as_ref().map_or(0, |s| s.updates));
        let mut replay = Replay::new(cfg.data.replay_transitions, cfg.data.replay_bytes);

        // Warm start: the scripted escort against the first stage's
        // opponents (and the adaptive one), plus any logged episodes.
        let curriculum = resumed
            .as_ref()
            .map(|s| s.curriculum.clone())
            .unwrap_or_else(|| {
                Curriculum::new(
                    cfg.schedule.advance_threshold,
                    cfg.schedule.advance_window,
                    cfg.schedule.progression,
                )
            });
        let init = policy::checkpoint::seeded_weights(&cfg.model, seed)?;
        let bootstrap =
            Learner::new(&cfg, escorts, &init, Normalization::default(), seed)?.snapshot()?;
        let mut fleet = Fleet::over(scenarios.clone(), cfg.data.envs.max(8));
        let warm: Vec<EpisodeSpec> = (0..cfg.data.warmup_episodes as u64)
            .map(|k| EpisodeSpec {
                opponent: curriculum.opponent(&mut rng),
                seed: episode_seed(seed ^ 0x5eed, k),
                controller: Controller::teacher(),
                record: true,
                labeller: None,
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

        let (normalization, init_vars, parent) =
            match opts.resume.as_ref().or(opts.init_from.as_ref()) {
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
        if let Some(dir) = &opts.init_from {
            learner.load_policy_weights(&dir.join(checkpoint::WEIGHTS_FILE))?;
            tracing::info!(from = %dir.display(), "policy weights from a checkpoint");
        }
        // A resumed run's `best` stays the best of all its evaluations,
        // those before the resume included.
        let best = match &opts.resume {
            Some(_) => checkpoint::read_manifest(&opts.out.join("best"))
                .ok()
                .and_then(|m| m.eval.get("win_rate.overall").copied())
                .unwrap_or(f64::NEG_INFINITY),
            None => f64::NEG_INFINITY,
        };
        let files = Files::open(&opts.out)?;
        let pusher = opts.push.clone().map(Pusher::new);
        Ok(Self {
            progress,
            collect: None,
            pusher,
            last_push: None,
            // A resumed run's last checkpoint is the one it resumed from,
            // so that it is not written (and evaluated) again.
            last_checkpoint: match &opts.resume {
                Some(dir) => Some((dir.clone(), checkpoint::read_manifest(dir)?)),
                None => None,
            },
            resumed_from: opts.resume.clone(),
            // A fresh run's steps start with its warm-start demonstrations.
            env_steps: resumed.as_ref().map_or(fleet.env_steps(), |s| s.env_steps),
            episodes: resumed.as_ref().map_or(0, |s| s.episodes),
            next_seed: resumed.as_ref().map_or(0, |s| s.episodes) + 1_000_000,
            curriculum,
            opts,
            cfg,
            scenarios,
            learner,
            replay,
            rng,
            files,
            parent,
            best,
            curve: Vec::new(),
            started: Instant::now(),
            train_s_before: resumed.as_ref().map_or(0.0, |s| s.train_s),
        })
    }
}
