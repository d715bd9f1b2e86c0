//! Every hyperparameter of a training run in one typed configuration. What
//! every method shares is in [`AlgorithmConfig`], [`DataConfig`] and
//! [`ScheduleConfig`]; the learning method and the settings only it reads
//! are one tagged [`MethodConfig`] (`method.kind`: `actor-critic`, `ppo`,
//! `qmix`). Presets are data, TOML files under `trainer/presets/`, each may
//! `extend` others ([`crate::presets`]); a run's configuration is written
//! into its output directory and into each checkpoint's trainer state, so
//! `--resume` continues with exactly the same settings.
//!
//! Configurations written before the method was one tagged field (with
//! `critic`, `ppo` and `qmix` at the top and the actor-critic's settings in
//! `algorithm`) load through [`upgrade`], and `--set` takes their dotted
//! paths too ([`TrainConfig::set`]).

use policy::config::{Activation, TransformerConfig};
use policy::{ModelConfig, TemporalMode};
use serde::{Deserialize, Serialize};

/// The centralized critic's architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticConfig {
    /// Width of the GAT node embeddings and of the temporal transformer.
    pub d_model: usize,
    /// GAT attention heads (concatenated to `d_model`).
    pub gat_heads: usize,
    /// GAT layers.
    pub gat_layers: usize,
    /// The transformer over the last `window` GAT snapshots.
    pub temporal: TransformerConfig,
    /// Hidden width of the Q head (state summary joined with the joint action).
    pub q_hidden: usize,
    /// How the critic summarizes a tick's state.
    #[serde(default)]
    pub kind: CriticKind,
}

/// The critic's state summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticKind {
    /// Graph attention over escort and attacker nodes per tick, then a
    /// causal transformer over the snapshots (3.4.2).
    #[default]
    Gat,
    /// Every escort's hidden state at the tick, concatenated, through a
    /// two-layer perceptron (MADDPG's critic on the joint observation; no
    /// graph, no history).
    Mlp,
}

/// What every learning method shares: the discount, learning rates,
/// batches, gradient clip and the reward the method learns from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlgorithmConfig {
    /// Discount.
    pub gamma: f64,
    /// Adam learning rate of the actor (fusion encoder, transformer, head).
    pub lr_actor: f64,
    /// Adam learning rate of the method's own networks (the critics, the
    /// value head, the mixer).
    pub lr_critic: f64,
    /// Meta-learning rate (beta) of the hypernetwork and the opponent encoder.
    pub lr_meta: f64,
    /// Transitions per update (segments x loss ticks per segment).
    pub batch: usize,
    /// Loss ticks per sampled segment; the segment also carries the burn-in
    /// ticks the streaming actor needs for exact context.
    pub segment: usize,
    /// Gradient norm clip (0 for none).
    pub grad_clip: f64,
    /// Reward scale applied before learning.
    pub reward_scale: f64,
    /// Weight `w` of the potential-based shaping on the attackers' distance
    /// to the HVU (`learner::threat_potential`; Ng, Harada and Russell
    /// 1999): methods learn from `r + w (gamma phi(s') - phi(s))`,
    /// which leaves the optimal policy unchanged and gives the return a
    /// signal at every tick of an approach (0: none).
    #[serde(default)]
    pub threat_shaping: f64,
}

/// The entropy-regularized off-policy actor-critic (3.4.2, Algorithm 1)
/// that Adv-TransAC, GNN-AC and MADDPG share: its critics, targets, entropy
/// weight, the cloning anchor toward the teacher, and a deterministic
/// actor's settings (MADDPG).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorCriticConfig {
    /// The twin centralized critics' architecture.
    pub critic: CriticConfig,
    /// Polyak factor of the target critics.
    pub tau: f64,
    /// Entropy regularization weight (lambda).
    pub entropy: f64,
    /// Weight of the behaviour-cloning term on demonstration episodes
    /// (scripted escorts, logged fleets) at the start of RL.
    pub bc_weight: f64,
    /// Updates over which `bc_weight` decays linearly to `bc_floor`.
    pub bc_decay_updates: u64,
    /// The behaviour-cloning weight after the decay.
    pub bc_floor: f64,
    /// Actor-critic updates at the start of learning that train the
    /// critics alone: a fresh critic scores actions at random, and its
    /// gradient would walk a cloned actor away from what it learned before
    /// the critic knows anything (0: the actor learns from the first update).
    #[serde(default)]
    pub critic_warmup_updates: u64,
    /// A deterministic actor (MADDPG): the actor loss and the targets read
    /// `tanh(mean)`, with no entropy term (set `entropy` to 0), and rollouts
    /// explore with this fixed pre-squash Gaussian noise around it. `None`:
    /// the stochastic, entropy-regularized actor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deterministic_noise: Option<f64>,
    /// Weight of the penalty on the squared pre-squash action means in the
    /// actor loss (MADDPG's reference code has 1e-3 on its policy's
    /// outputs): a deterministic actor pushed by `dQ/da` otherwise runs its
    /// means into the squash's flat ends, where its gradient dies (0: none).
    #[serde(default)]
    pub action_l2: f64,
}

/// The learning method and the settings only it reads, named by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum MethodConfig {
    /// The entropy-regularized off-policy actor-critic (Adv-TransAC,
    /// GNN-AC, MADDPG), after any cloning and DAgger rounds.
    ActorCritic(ActorCriticConfig),
    /// MAPPO's on-policy rounds.
    Ppo(PpoConfig),
    /// QMIX's value-based update of a discrete head.
    Qmix(QmixConfig),
    /// DAgger carried on to the budget: cloning updates on the aggregated,
    /// labelled replay.
    Dagger(DaggerConfig),
}

impl MethodConfig {
    /// The method's name, as `kind` writes it.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::ActorCritic(_) => "actor-critic",
            Self::Ppo(_) => "ppo",
            Self::Qmix(_) => "qmix",
            Self::Dagger(_) => "dagger",
        }
    }

    /// The actor-critic's settings, if it is the method.
    pub fn actor_critic(&self) -> Option<&ActorCriticConfig> {
        match self {
            Self::ActorCritic(c) => Some(c),
            _ => None,
        }
    }

    /// The same, to change them.
    pub fn actor_critic_mut(&mut self) -> Option<&mut ActorCriticConfig> {
        match self {
            Self::ActorCritic(c) => Some(c),
            _ => None,
        }
    }

    /// PPO's settings, if it is the method.
    pub fn ppo(&self) -> Option<&PpoConfig> {
        match self {
            Self::Ppo(p) => Some(p),
            _ => None,
        }
    }

    /// The same, to change them.
    pub fn ppo_mut(&mut self) -> Option<&mut PpoConfig> {
        match self {
            Self::Ppo(p) => Some(p),
            _ => None,
        }
    }

    /// QMIX's settings, if it is the method.
    pub fn qmix(&self) -> Option<&QmixConfig> {
        match self {
            Self::Qmix(q) => Some(q),
            _ => None,
        }
    }

    /// The same, to change them.
    pub fn qmix_mut(&mut self) -> Option<&mut QmixConfig> {
        match self {
            Self::Qmix(q) => Some(q),
            _ => None,
        }
    }
}

/// The fields of `algorithm` that were the actor-critic's before the
/// method was one tagged field (moved into `method` by [`upgrade`]).
const ACTOR_CRITIC_FIELDS: [&str; 8] = [
    "tau",
    "entropy",
    "bc_weight",
    "bc_decay_updates",
    "bc_floor",
    "critic_warmup_updates",
    "deterministic_noise",
    "action_l2",
];

/// Rewrites a configuration written before the method was one tagged
/// field into today's form, in place: `ppo` or `qmix` at the top becomes
/// `method` of that kind; otherwise the top-level `critic` and the
/// actor-critic's fields of `algorithm` become an `actor-critic` method.
/// A configuration with a `method` is left alone. Refused, as no method
/// of today can run them: both `ppo` and `qmix` (the older trainer refused
/// them too), and `ppo` with `algorithm.deterministic_noise` (PPO explores
/// by its own policy's draws).
pub fn upgrade(doc: &mut serde_json::Value) -> anyhow::Result<()> {
    use serde_json::{Map, Value};
    let Some(top) = doc.as_object_mut() else {
        return Ok(());
    };
    if top.contains_key("method") {
        return Ok(());
    }
    let present = |v: &Option<Value>| v.as_ref().is_some_and(|v| !v.is_null());
    let critic = top.remove("critic");
    let ppo = top.remove("ppo");
    let qmix = top.remove("qmix");
    anyhow::ensure!(
        !(present(&ppo) && present(&qmix)),
        "an older configuration with both ppo and qmix: they are two learning methods, and no trainer ran both"
    );
    let noise = top
        .get("algorithm")
        .and_then(|a| a.get("deterministic_noise"))
        .is_some_and(|n| !n.is_null());
    anyhow::ensure!(
        !(present(&ppo) && noise),
        "an older configuration with ppo and algorithm.deterministic_noise: today's PPO explores by its own policy's draws, so it cannot run as written"
    );
    let mut actor_critic = Map::new();
    if let Some(algorithm) = top.get_mut("algorithm").and_then(Value::as_object_mut) {
        for field in ACTOR_CRITIC_FIELDS {
            if let Some(v) = algorithm.remove(field) {
                actor_critic.insert(field.into(), v);
            }
        }
    }
    let (kind, mut method) = match (ppo, qmix) {
        (Some(Value::Object(p)), _) => ("ppo", p),
        (_, Some(Value::Object(q))) => ("qmix", q),
        _ => {
            if let Some(c) = critic {
                actor_critic.insert("critic".into(), c);
            }
            ("actor-critic", actor_critic)
        }
    };
    method.insert("kind".into(), Value::String(kind.into()));
    top.insert("method".into(), Value::Object(method));
    Ok(())
}

/// Deserializes a [`TrainConfig`] of today's form or an older one
/// ([`upgrade`]): `#[serde(deserialize_with)]` where one is embedded.
pub fn upgraded<'de, D: serde::Deserializer<'de>>(d: D) -> Result<TrainConfig, D::Error> {
    let mut doc = serde_json::Value::deserialize(d)?;
    upgrade(&mut doc).map_err(serde::de::Error::custom)?;
    serde_json::from_value(doc).map_err(serde::de::Error::custom)
}

/// Where a dotted path of a configuration written before the method was
/// one tagged field lives today (`algorithm.tau` -> `method.tau`,
/// `critic.d_model` -> `method.critic.d_model`, `ppo.epochs` ->
/// `method.epochs`), or `None` when it did not move.
fn moved_path(path: &str) -> Option<String> {
    let (head, rest) = path.split_once('.')?;
    match head {
        "critic" => Some(format!("method.critic.{rest}")),
        "ppo" | "qmix" if rest != "kind" => Some(format!("method.{rest}")),
        "algorithm" if ACTOR_CRITIC_FIELDS.contains(&rest) => Some(format!("method.{rest}")),
        _ => None,
    }
}

/// Replay bounds and data collection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Most transitions kept (paper: 10^6).
    pub replay_transitions: usize,
    /// Most bytes the stored features may take.
    pub replay_bytes: usize,
    /// Simulator episodes run in parallel for rollouts.
    pub envs: usize,
    /// Episodes of the scripted escort collected before learning (warm start).
    pub warmup_episodes: usize,
    /// Behaviour-cloning updates on the warm-start data before RL.
    pub pretrain_updates: u64,
    /// Environment steps (per env) between updates.
    pub steps_per_update: usize,
    /// Fraction of rollout episodes driven by the scripted escort (keeps
    /// demonstrations flowing while the policy learns).
    pub demo_fraction: f64,
    /// DAgger rounds after cloning (fresh runs): each runs
    /// `dagger_episodes` episodes of the current policy, labels every tick
    /// with the scripted escort's answer, adds them to the replay and
    /// clones for `dagger_updates` more updates.
    #[serde(default)]
    pub dagger_rounds: u32,
    /// Policy episodes collected per DAgger round.
    #[serde(default)]
    pub dagger_episodes: usize,
    /// Cloning updates per DAgger round.
    #[serde(default)]
    pub dagger_updates: u64,
    /// The actor's learning-rate factor in the last DAgger round: the
    /// rounds' factors fall geometrically from 1 in the first to this in
    /// the last (1: every round at the configured rate). Late rounds add
    /// little new data, and at the full rate each round's clone moves as
    /// far as the first did, so its win rate swings from round to round.
    #[serde(default = "no_decay")]
    pub dagger_lr_floor: f64,
    /// Label the policy's own rollouts during actor-critic learning too,
    /// so the cloning term keeps seeing the states the policy reaches.
    #[serde(default)]
    pub label_rollouts: bool,
}

/// Serde's default for [`DataConfig::dagger_lr_floor`]: configurations
/// written before it existed ran every round at the full rate.
fn no_decay() -> f64 {
    1.0
}

impl DataConfig {
    /// The actor's learning-rate factor in DAgger round `round` (0-based):
    /// geometric from 1 in the first round to `dagger_lr_floor` in the last.
    pub fn dagger_lr_factor(&self, round: u32) -> f64 {
        if self.dagger_rounds <= 1 {
            return 1.0;
        }
        let t = f64::from(round.min(self.dagger_rounds - 1)) / f64::from(self.dagger_rounds - 1);
        self.dagger_lr_floor.powf(t)
    }
}

/// How the escorts' training opponents are ordered (3.4.2).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Progression {
    /// Rule tactics, then the learned attackers, then the adaptive
    /// attacker, each stage passed at `advance_threshold` (the paper's
    /// adversarial curriculum).
    #[default]
    Staged,
    /// The last stage's opponents from the first episode to the end (the
    /// adaptive attacker, with the earlier stages' opponents mixed in as
    /// that stage mixes them): the paper's "w/o Adversarial Curriculum",
    /// which "always trains with the final, strongest learning opponent".
    FinalStage,
}

/// Curriculum and evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Advance when the win rate over the last `window` training episodes
    /// of the current stage passes this (the paper's text says 0.75).
    pub advance_threshold: f64,
    /// Episodes in the curriculum's evaluation window.
    pub advance_window: usize,
    /// Whether the opponents progress through the curriculum's stages or
    /// start at its last (the paper's "w/o Adversarial Curriculum").
    #[serde(default)]
    pub progression: Progression,
    /// Updates between periodic evaluations and checkpoints.
    pub eval_every: u64,
    /// Episodes per opponent in a periodic evaluation (fixed seeds).
    pub eval_episodes: u64,
    /// Total updates of the run.
    pub updates: u64,
    /// Wall-clock limit of the run in seconds (0 for none).
    pub time_limit_s: u64,
    /// Environment steps of the run's budget, the warm start included (0
    /// for none).
    #[serde(default)]
    pub env_steps: u64,
    /// Seconds of training of the run's budget, over every invocation, so a
    /// resumed run stops where an uninterrupted one would (0 for none).
    #[serde(default)]
    pub train_s: f64,
}

impl ScheduleConfig {
    /// Whether a run at these counters has spent its budget: its updates,
    /// environment steps or seconds of training, whichever comes first.
    pub fn spent(&self, updates: u64, env_steps: u64, train_s: f64) -> bool {
        updates >= self.updates
            || (self.env_steps > 0 && env_steps >= self.env_steps)
            || (self.train_s > 0.0 && train_s >= self.train_s)
    }
}

/// The on-policy learner of the MAPPO baseline (Yu et al. 2022, "The
/// Surprising Effectiveness of PPO in Cooperative Multi-Agent Games"):
/// rounds of `episodes_per_round` whole episodes of the current policy
/// (sampled actions), then `epochs` passes of PPO's clipped surrogate
/// (Schulman et al. 2017) over them in minibatches, advantages by GAE on the
/// team reward shared by every escort, normalized per round; a centralized
/// value head over every escort's hidden state at the tick, trained with
/// the actor in one loss (`L_clip - c_v L_value + c_e H`, PPO's own form).
/// With it, a run has no cloning, no DAgger and no demonstrations in its
/// rollouts: the teacher's episodes only measure the feature normalization.
/// Its length is the run's budget ([`ScheduleConfig::spent`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Policy episodes collected per round (all in flight at once).
    pub episodes_per_round: usize,
    /// Passes over a round's transitions.
    pub epochs: usize,
    /// Loss ticks per segment (a round's episodes are cut into segments).
    pub segment: usize,
    /// Segments per minibatch update.
    pub minibatch_segments: usize,
    /// PPO's clip on the probability ratio.
    pub clip: f64,
    /// GAE's lambda.
    pub gae_lambda: f64,
    /// Weight of the value loss.
    pub value_coef: f64,
    /// Weight of the policy's Gaussian entropy (per escort).
    pub entropy_coef: f64,
    /// Hidden width of the value head.
    pub value_hidden: usize,
}

/// DAgger (Ross, Gordon and Bagnell 2011) as the method of a run, not
/// only its first rounds: after the cloning phases, the policy keeps
/// rolling out (a `data.demo_fraction` of the episodes the teacher's own),
/// every tick of its episodes labelled with the teacher's answer
/// (`data.label_rollouts`), all of it aggregated in the replay, and every
/// update is a cloning update on a replay batch. What the actor-critic
/// presets' fixed rounds do, carried on to the run's budget on a stream.
/// Its rollouts explore by the policy's own draws (the clone's Gaussian,
/// fitted by likelihood), or with `noise` by fixed Gaussian noise on the
/// deterministic action, DART's disturbance (Laskey et al. 2017), so the
/// labels cover the states a noisy execution drifts into.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaggerConfig {
    /// Gaussian noise of the rollouts before the squash (DART), or none
    /// for the policy's own draws.
    #[serde(default)]
    pub noise: Option<f64>,
}

/// The value-based learner of the QMIX baseline (Rashid et al. 2018,
/// "QMIX: Monotonic Value Function Factorisation for Deep Multi-Agent
/// Reinforcement Learning"), in place of the actor-critic update: the
/// policy network, with a discrete head (`model.action_head`), gives each
/// escort's utilities `Q_e(o_e, .)` over the grid of actions; a mixing
/// network whose weights a hypernetwork makes non-negative from the joint
/// state sums them into `Q_tot`, monotonic in every `Q_e`, so each escort's
/// greedy action is the joint greedy action. Learned by one-step TD on
/// `Q_tot` with target networks copied every `target_every` updates
/// (double Q: the online utilities pick the next action, the targets value
/// it) and epsilon-greedy rollouts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QmixConfig {
    /// Width of the mixing network's hidden layer (QMIX: 32).
    pub mixing_embed: usize,
    /// Hidden width of the hypernetworks that make the mixer's weights (QMIX: 64).
    pub hyper_hidden: usize,
    /// Exploration: epsilon falls linearly from `epsilon_start` to
    /// `epsilon_end` over the run's first `epsilon_env_steps` env steps
    /// (QMIX: 1.0 to 0.05 over 50,000 steps).
    pub epsilon_start: f64,
    /// Epsilon after the fall.
    pub epsilon_end: f64,
    /// Env steps of the fall.
    pub epsilon_env_steps: u64,
    /// Updates between copies of the online utilities and mixer into
    /// their targets (QMIX: every 200 episodes).
    pub target_every: u64,
}

impl QmixConfig {
    /// Epsilon after `env_steps` env steps.
    pub fn epsilon(&self, env_steps: u64) -> f64 {
        let f = (env_steps as f64 / self.epsilon_env_steps.max(1) as f64).min(1.0);
        self.epsilon_start + (self.epsilon_end - self.epsilon_start) * f
    }
}

/// A whole training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Preset name this started from.
    pub name: String,
    /// The policy's architecture (what the service serves).
    pub model: ModelConfig,
    /// What every learning method shares.
    pub algorithm: AlgorithmConfig,
    /// The learning method and its own settings.
    pub method: MethodConfig,
    /// Replay and collection.
    pub data: DataConfig,
    /// Curriculum, evaluation and length.
    pub schedule: ScheduleConfig,
    /// What the episodes play: a built-in scenario (`4v3`, ...), a
    /// scenario file, or a mix `NAME|PATH:WEIGHT,...` drawn per episode
    /// ([`sim::ScenarioMix`]; the run's own evaluations play the first).
    pub scenario: String,
    /// The size limits logged episodes are validated against on ingest,
    /// as the service validates a call (`[limits]`; keep them equal to the
    /// service's).
    #[serde(default)]
    pub limits: wire::Limits,
}

impl TrainConfig {
    /// How rollouts explore after `updates` learning updates: epsilon-greedy
    /// (QMIX), a fixed noise around a deterministic actor (MADDPG), or the
    /// policy's own distribution. Epsilon's env steps are the rollouts'
    /// since learning began, `updates x envs x steps_per_update` (not the
    /// warm start's teacher episodes), so a resumed run explores as an
    /// uninterrupted one.
    pub fn exploration(&self, updates: u64) -> crate::rollout::Exploration {
        use crate::rollout::Exploration;
        let env_steps = updates * (self.data.envs * self.data.steps_per_update) as u64;
        match &self.method {
            MethodConfig::Qmix(q) => Exploration::Epsilon(q.epsilon(env_steps) as f32),
            MethodConfig::ActorCritic(ActorCriticConfig {
                deterministic_noise: Some(noise),
                ..
            })
            | MethodConfig::Dagger(DaggerConfig { noise: Some(noise) }) => {
                Exploration::Noise(*noise as f32)
            }
            _ => Exploration::Policy,
        }
    }

    /// A configuration from JSON in today's form or an older one
    /// ([`upgrade`]): a run's `config.json`.
    pub fn from_json(bytes: &[u8]) -> anyhow::Result<Self> {
        let mut doc: serde_json::Value = serde_json::from_slice(bytes)?;
        upgrade(&mut doc)?;
        Ok(serde_json::from_value(doc)?)
    }

    /// Checks what the trainer relies on.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.model.validate()?;
        anyhow::ensure!(
            self.model.temporal == TemporalMode::Streaming,
            "training needs the streaming temporal mode (its sequence form trains every tick at once)"
        );
        let d = &self.data;
        anyhow::ensure!(
            d.dagger_rounds == 0 || d.dagger_episodes > 0,
            "{} DAgger rounds of 0 episodes each",
            d.dagger_rounds
        );
        anyhow::ensure!(
            d.dagger_lr_floor > 0.0 && d.dagger_lr_floor <= 1.0,
            "dagger_lr_floor must be in (0, 1], not {}",
            d.dagger_lr_floor
        );
        let a = &self.algorithm;
        anyhow::ensure!((0.0..1.0).contains(&a.gamma), "gamma must be in [0, 1)");
        anyhow::ensure!(
            a.threat_shaping.is_finite() && a.threat_shaping >= 0.0,
            "threat_shaping must be finite and not negative, not {}",
            a.threat_shaping
        );
        anyhow::ensure!(
            a.segment > 0 && a.batch >= a.segment,
            "batch ({}) must be at least one segment ({})",
            a.batch,
            a.segment
        );
        anyhow::ensure!(
            a.lr_actor > 0.0 && a.lr_critic > 0.0 && a.lr_meta > 0.0,
            "learning rates must be positive"
        );
        anyhow::ensure!(
            self.data.envs > 0 && self.data.replay_transitions > 0,
            "envs and replay size must be positive"
        );
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.data.demo_fraction),
            "demo_fraction must be in [0, 1]"
        );
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.schedule.advance_threshold),
            "advance_threshold must be in [0, 1]"
        );
        let discrete = !self.model.action_head.is_gaussian();
        anyhow::ensure!(
            discrete == matches!(self.method, MethodConfig::Qmix(_)),
            "a discrete action head (model.action_head) is learned by the value-based method (method.kind = \"qmix\") and only by it"
        );
        match &self.method {
            MethodConfig::ActorCritic(m) => {
                let c = &m.critic;
                anyhow::ensure!(
                    c.d_model > 0 && c.gat_heads > 0 && c.d_model.is_multiple_of(c.gat_heads),
                    "method.critic.gat_heads ({}) must divide method.critic.d_model ({})",
                    c.gat_heads,
                    c.d_model
                );
                anyhow::ensure!(
                    c.temporal.d_model == c.d_model,
                    "method.critic.temporal.d_model must equal method.critic.d_model"
                );
                anyhow::ensure!(
                    c.gat_layers > 0 && c.q_hidden > 0,
                    "method.critic sizes must be positive"
                );
                anyhow::ensure!(m.tau > 0.0 && m.tau <= 1.0, "method.tau must be in (0, 1]");
                if let Some(noise) = m.deterministic_noise {
                    anyhow::ensure!(
                        noise.is_finite() && noise > 0.0,
                        "method.deterministic_noise must be positive, not {noise}"
                    );
                    anyhow::ensure!(
                        m.entropy == 0.0,
                        "a deterministic actor (method.deterministic_noise) has no entropy term: set method.entropy to 0"
                    );
                }
            }
            MethodConfig::Ppo(p) => {
                anyhow::ensure!(
                    p.episodes_per_round > 0
                        && p.epochs > 0
                        && p.segment > 0
                        && p.minibatch_segments > 0
                        && p.value_hidden > 0,
                    "ppo: episodes_per_round, epochs, segment, minibatch_segments and value_hidden must be positive"
                );
                anyhow::ensure!(
                    p.clip > 0.0 && (0.0..=1.0).contains(&p.gae_lambda),
                    "ppo: clip must be positive and gae_lambda in [0, 1]"
                );
                anyhow::ensure!(
                    p.value_coef >= 0.0 && p.entropy_coef >= 0.0,
                    "ppo: value_coef and entropy_coef must not be negative"
                );
            }
            MethodConfig::Dagger(g) => {
                anyhow::ensure!(
                    d.label_rollouts,
                    "dagger learns from the teacher's labels on the policy's own episodes: set data.label_rollouts = true"
                );
                if let Some(noise) = g.noise {
                    anyhow::ensure!(
                        noise.is_finite() && noise > 0.0,
                        "method.noise must be positive, not {noise}"
                    );
                }
            }
            MethodConfig::Qmix(q) => {
                anyhow::ensure!(
                    d.pretrain_updates == 0 && d.dagger_rounds == 0 && !d.label_rollouts,
                    "qmix does not clone: data.pretrain_updates, dagger_rounds and label_rollouts must be off"
                );
                anyhow::ensure!(
                    q.mixing_embed > 0 && q.hyper_hidden > 0 && q.target_every > 0,
                    "qmix: mixing_embed, hyper_hidden and target_every must be positive"
                );
                anyhow::ensure!(
                    (0.0..=1.0).contains(&q.epsilon_start) && (0.0..=1.0).contains(&q.epsilon_end),
                    "qmix: epsilon_start and epsilon_end must be in [0, 1]"
                );
            }
        }
        anyhow::ensure!(
            self.schedule.train_s.is_finite() && self.schedule.train_s >= 0.0,
            "schedule.train_s must be finite and not negative"
        );
        let scenarios = sim::ScenarioMix::parse(&self.scenario)
            .map_err(|e| anyhow::anyhow!("scenario {:?}: {e}", self.scenario))?;
        // The tactical modality must see the platform the teacher steers.
        for (scenario, _) in &scenarios.parts {
            let platform = sim::controllers::platform(&scenario.config);
            anyhow::ensure!(
                self.model.tactics.platform == platform,
                "model.tactics.platform {:?} is not the {} scenario's escorts {platform:?}",
                self.model.tactics.platform,
                scenario.name()
            );
        }
        Ok(())
    }

    /// Sets one field by its dotted path (`algorithm.lr_actor`,
    /// `data.envs`, `model.actor.layers`) to `value`, read as JSON (a
    /// number, `true`, a quoted string; a bare word is taken as a string):
    /// `trainer train --set FIELD=VALUE` for a setting with no flag of its
    /// own. A path that names no field, or a value of the wrong type, is
    /// an error that says which.
    pub fn set(&mut self, path: &str, value: &str) -> anyhow::Result<()> {
        let mut doc = serde_json::to_value(&*self)?;
        let find = |doc: &serde_json::Value, path: &str| {
            path.split('.')
                .try_fold(doc, |at, key| at.as_object().and_then(|o| o.get(key)))
                .is_some()
        };
        // A path of the older form (`algorithm.tau`, `critic.d_model`,
        // `ppo.epochs`) names the field where it lives now.
        let moved = moved_path(path).filter(|p| !find(&doc, path) && find(&doc, p));
        let path = moved.as_deref().unwrap_or(path);
        let mut at = &mut doc;
        for key in path.split('.') {
            at = at
                .as_object_mut()
                .and_then(|o| o.get_mut(key))
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "the training configuration (method {}) has no field {path:?}",
                        self.method.kind()
                    )
                })?;
        }
        *at = serde_json::from_str(value)
            .unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
        *self =
            serde_json::from_value(doc).map_err(|e| anyhow::anyhow!("{path} = {value}: {e}"))?;
        Ok(())
    }

    /// [`TrainConfig::set`] from `FIELD=VALUE` (`--set`'s argument).
    pub fn assign(&mut self, assignment: &str) -> anyhow::Result<()> {
        let (path, value) = assignment
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--set {assignment:?}: expected FIELD=VALUE"))?;
        self.set(path.trim(), value.trim())
    }

    /// Segments per update.
    pub fn segments_per_update(&self) -> usize {
        self.algorithm.batch.div_ceil(self.algorithm.segment)
    }

    /// Ticks of burn-in before the first loss tick of a segment that starts
    /// mid-episode: the actor's and opponent encoder's receptive field.
    pub fn burn_in(&self) -> usize {
        let m = &self.model;
        if m.ablation.current_tick_only() {
            return 0;
        }
        let actor = m.actor.receptive_field(m.temporal);
        let opp = m.opponent.receptive_field(m.temporal) + m.opponent.window - 1;
        actor.max(opp) - 1
    }

    /// The critic's activation (the policy's).
    pub fn activation(&self) -> Activation {
        self.model.activation
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn preset(name: &str) -> TrainConfig {
        TrainConfig::preset(name).unwrap()
    }

    #[test]
    fn the_paper_preset_has_the_paper_s_values() {
        let p = preset("paper");
        assert_eq!(p.model, ModelConfig::paper());
        assert_eq!(p.algorithm.batch, 256);
        assert_eq!(p.data.replay_transitions, 1_000_000);
        let ac = p.method.actor_critic().unwrap();
        assert_eq!((p.algorithm.gamma, ac.tau), (0.99, 0.005));
        assert_eq!((ac.entropy, p.algorithm.lr_meta), (0.01, 1e-3));
    }

    /// The presets' models are the policy crate's and their doctrine the
    /// tuned one: the files repeat them as data, and this keeps the copies
    /// true.
    #[test]
    fn the_cpu_presets_model_is_the_policy_s_with_the_tuned_doctrine() {
        let mut model = ModelConfig::cpu();
        model.tactics.doctrine = domain::tactics::Doctrine::tuned();
        let cpu = preset("cpu");
        assert_eq!(cpu.model, model);
        for name in ["cpu-rl", "mappo", "gnn-ac", "maddpg", "qmix"] {
            assert_eq!(
                preset(name).model.tactics,
                model.tactics,
                "{name} reads the tuned doctrine"
            );
        }
    }

    /// A configuration of the older form (the method spread over `critic`,
    /// `ppo`, `qmix` and `algorithm`), as the trainer wrote it before the
    /// method was one tagged field: each preset of that time's, and every
    /// `config.json` of the committed results, loads as today's.
    #[test]
    fn configurations_of_the_older_form_load_as_today_s() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/legacy");
        // `dagger` and `cpu-chart` came after: they have no older form.
        for name in crate::presets::names().filter(|&n| !["dagger", "cpu-chart"].contains(&n)) {
            let path = dir.join(format!("{name}.json"));
            let old = TrainConfig::from_json(&std::fs::read(&path).unwrap())
                .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert_eq!(
                old,
                preset(name),
                "{name}: the file preset is the code preset it replaced"
            );
        }
        let results = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("results");
        let mut loaded = 0;
        let mut stack = vec![results];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.file_name().is_some_and(|n| n == "config.json") {
                    let bytes = std::fs::read(&p).unwrap();
                    // Two runs of early December predate the tactical
                    // modality (`model.tactics`), which no trainer since
                    // has read without: not this shim's business.
                    let doc: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                    if doc["model"].get("tactics").is_none() {
                        continue;
                    }
                    // Parsed, not validated: a run's scenario files are
                    // named relative to where it ran.
                    let cfg = TrainConfig::from_json(&bytes)
                        .unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
                    assert!(cfg.model.validate().is_ok(), "{}", p.display());
                    loaded += 1;
                }
            }
        }
        assert!(loaded >= 20, "only {loaded} committed configurations");
        // Trainer states of the older form (the identity harness's shrunk
        // runs, written before the method was one tagged field) read their
        // configuration through the shim.
        for (file, kind) in [
            ("mappo-shrunk.trainer.json", "ppo"),
            ("qmix-shrunk.trainer.json", "qmix"),
            ("cpu-rl-shrunk.trainer.json", "actor-critic"),
        ] {
            let state: crate::train::TrainerState =
                serde_json::from_slice(&std::fs::read(dir.join(file)).unwrap())
                    .unwrap_or_else(|e| panic!("{file}: {e}"));
            assert_eq!(state.config.method.kind(), kind, "{file}");
            assert!(state.updates > 0, "{file}");
        }
        let state: crate::train::TrainerState =
            serde_json::from_slice(&std::fs::read(dir.join("cpu-rl-shrunk.trainer.json")).unwrap())
                .unwrap();
        let ac = state.config.method.actor_critic().unwrap();
        assert_eq!(
            ac.critic_warmup_updates, 100,
            "the run's own --set survives"
        );
        // What no method of today can run is refused, naming why.
        let mut both: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("mappo.json")).unwrap()).unwrap();
        let qmix: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("qmix.json")).unwrap()).unwrap();
        both["qmix"] = qmix["qmix"].clone();
        let err = upgrade(&mut both.clone()).unwrap_err().to_string();
        assert!(err.contains("both ppo and qmix"), "{err}");
        both.as_object_mut().unwrap().remove("qmix");
        both["algorithm"]["deterministic_noise"] = serde_json::json!(0.2);
        let err = TrainConfig::from_json(&serde_json::to_vec(&both).unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("deterministic_noise"), "{err}");
        // The older form's dotted paths still set the field where it lives now.
        let mut cfg = preset("cpu-rl");
        cfg.set("algorithm.critic_warmup_updates", "7").unwrap();
        cfg.set("critic.d_model", "32").unwrap();
        cfg.set("critic.temporal.d_model", "32").unwrap();
        let ac = cfg.method.actor_critic().unwrap();
        assert_eq!((ac.critic_warmup_updates, ac.critic.d_model), (7, 32));
        let mut cfg = preset("mappo");
        cfg.set("ppo.epochs", "2").unwrap();
        assert_eq!(cfg.method.ppo().unwrap().epochs, 2);
        let err = cfg.set("qmix.target_every", "2").unwrap_err().to_string();
        assert!(
            err.contains("method ppo") && err.contains("qmix.target_every"),
            "{err}"
        );
    }

    #[test]
    fn a_field_is_set_by_its_dotted_path_and_a_wrong_one_is_named() {
        let mut cfg = preset("cpu-rl");
        cfg.set("algorithm.lr_actor", "1e-4").unwrap();
        cfg.set("data.label_rollouts", "false").unwrap();
        cfg.set("scenario", "4v4").unwrap();
        cfg.set("schedule.progression", "final-stage").unwrap();
        assert_eq!(cfg.schedule.progression, Progression::FinalStage);
        assert!(cfg.set("schedule.progression", "backwards").is_err());
        assert_eq!(cfg.algorithm.lr_actor, 1e-4);
        assert!(!cfg.data.label_rollouts);
        assert_eq!(cfg.scenario, "4v4");
        let err = cfg
            .set("algorithm.lr_actr", "1e-4")
            .unwrap_err()
            .to_string();
        assert!(err.contains("no field \"algorithm.lr_actr\""), "{err}");
        let err = cfg.set("data.envs", "many").unwrap_err().to_string();
        assert!(err.contains("data.envs = many"), "{err}");
        assert_eq!(cfg.data.envs, preset("cpu-rl").data.envs);
    }

    #[test]
    fn a_tactical_platform_other_than_the_scenarios_is_refused() {
        let mut cfg = preset("cpu");
        cfg.model.tactics.platform.max_speed_mps = 25.0;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("model.tactics.platform"), "{err}");
    }

    #[test]
    fn a_full_window_model_is_refused() {
        let mut cfg = preset("cpu");
        cfg.model.temporal = TemporalMode::FullWindow;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("streaming"), "{err}");
    }

    #[test]
    fn dagger_rounds_clone_at_a_rate_falling_from_one_to_the_floor() {
        let mut d = preset("cpu").data;
        d.dagger_rounds = 16;
        d.dagger_lr_floor = 0.1;
        let factors: Vec<f64> = (0..d.dagger_rounds)
            .map(|r| d.dagger_lr_factor(r))
            .collect();
        assert_eq!(factors[0], 1.0);
        assert!((factors[factors.len() - 1] - d.dagger_lr_floor).abs() < 1e-12);
        assert!(factors.windows(2).all(|w| w[1] < w[0]), "{factors:?}");
        // A configuration written before the floor existed keeps full rates.
        let mut old = serde_json::to_value(preset("cpu")).unwrap();
        old["data"]
            .as_object_mut()
            .unwrap()
            .remove("dagger_lr_floor");
        let old: TrainConfig = serde_json::from_value(old).unwrap();
        assert_eq!(old.data.dagger_lr_factor(5), 1.0);
        let mut bad = preset("cpu");
        bad.data.dagger_lr_floor = 0.0;
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("dagger_lr_floor"));
    }
}
