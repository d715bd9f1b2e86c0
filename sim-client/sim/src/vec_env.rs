//! Many environments stepped together on one thread: a `Vec` of [`Env`] with a
//! flat action buffer and automatic reset of finished episodes, the form a
//! trainer's rollout loop wants. (Each `Env` keeps its state in small dense
//! arrays already; a struct-of-arrays across environments measured no faster,
//! see `examples/speed.rs`.)

use domain::{Action, SwarmTick};

use crate::config::ScenarioConfig;
use crate::env::EpisodeSummary;
use crate::env::{mix, Env, StepResult};
use crate::error::ConfigError;

/// `num_envs` environments of one scenario, reset automatically when done.
pub struct VecEnv {
    envs: Vec<Env>,
    base_seed: u64,
    next_episode: u64,
    results: Vec<StepResult>,
    finished: Vec<EpisodeSummary>,
}

impl VecEnv {
    /// `num_envs` environments; episode `k` (counted across all of them in the
    /// order they start) uses the seed `mix(base_seed, k)`, so a run is reproducible.
    pub fn new(
        cfg: &ScenarioConfig,
        num_envs: usize,
        base_seed: u64,
    ) -> Result<VecEnv, ConfigError> {
        let mut envs = Vec::with_capacity(num_envs);
        for k in 0..num_envs as u64 {
            envs.push(Env::new(cfg.clone(), mix(base_seed, k))?);
        }
        Ok(VecEnv {
            envs,
            base_seed,
            next_episode: num_envs as u64,
            results: Vec::with_capacity(num_envs),
            finished: Vec::new(),
        })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether there are no environments.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Escorts per environment.
    pub fn num_escorts(&self) -> usize {
        self.envs.first().map_or(0, |e| e.config().num_escorts)
    }

    /// Environment `i`.
    pub fn env(&self, i: usize) -> &Env {
        &self.envs[i]
    }

    /// Environment `i`, mutably (e.g. to install an attacker policy).
    pub fn env_mut(&mut self, i: usize) -> &mut Env {
        &mut self.envs[i]
    }

    /// The current observation of environment `i` (after an auto-reset: the new episode's first).
    pub fn observation(&self, i: usize) -> &SwarmTick {
        self.envs[i].observation()
    }

    /// Steps every environment; `actions` is `[env][escort]` flattened
    /// (`len() * num_escorts()` actions). Environments whose episode ended are
    /// summarized (see [`VecEnv::drain_finished`]) and reset; the returned
    /// results are those of the step that ended them.
    pub fn step(&mut self, actions: &[Action]) -> &[StepResult] {
        let n = self.num_escorts();
        assert_eq!(
            actions.len(),
            self.envs.len() * n,
            "one action per escort per env"
        );
        self.results.clear();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let r = env.step(&actions[i * n..(i + 1) * n]);
            if r.done {
                self.finished.push(env.summary());
                env.reset(mix(self.base_seed, self.next_episode));
                self.next_episode += 1;
            }
            self.results.push(r);
        }
        &self.results
    }

    /// Summaries of the episodes finished since the last call.
    pub fn drain_finished(&mut self) -> Vec<EpisodeSummary> {
        std::mem::take(&mut self.finished)
    }
}
