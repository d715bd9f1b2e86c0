//! Every hyperparameter of a training run in one typed configuration: the
//! paper's values (Table 1, 3.4.2) as the `paper` preset and a `cpu` preset
//! that trains on a 2-core machine in under two hours. A run's configuration
//! is written into its output directory and into each checkpoint's trainer
//! state, so `--resume` continues with exactly the same settings.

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

/// The learning algorithm (3.4.2, Algorithm 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlgorithmConfig {
    /// Discount.
    pub gamma: f64,
    /// Polyak factor of the target critics.
    pub tau: f64,
    /// Entropy regularization weight (lambda).
    pub entropy: f64,
    /// Adam learning rate of the actor (fusion encoder, transformer, head).
    pub lr_actor: f64,
    /// Adam learning rate of the critics.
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
    /// Weight of the behaviour-cloning term on demonstration episodes
    /// (scripted escorts, logged fleets) at the start of RL.
    pub bc_weight: f64,
    /// Updates over which `bc_weight` decays linearly to `bc_floor`.
    pub bc_decay_updates: u64,
    /// The behaviour-cloning weight after the decay.
    pub bc_floor: f64,
    /// Reward scale applied before learning.
    pub reward_scale: f64,
    /// Actor-critic updates at the start of learning that train the
    /// critics alone: a fresh critic scores actions at random, and its
    /// gradient would walk a cloned actor away from what it learned before
    /// the critic knows anything (0: the actor learns from the first update).
    #[serde(default)]
    pub critic_warmup_updates: u64,
    /// Weight `w` of the potential-based shaping on the attackers' distance
    /// to the HVU (`learner::threat_potential`; Ng, Harada and Russell
    /// 1999): the critics learn from `r + w (gamma phi(s') - phi(s))`,
    /// which leaves the optimal policy unchanged and gives the return a
    /// signal at every tick of an approach (0: none).
    #[serde(default)]
    pub threat_shaping: f64,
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
    /// The critic's architecture (trainer only).
    pub critic: CriticConfig,
    /// The algorithm.
    pub algorithm: AlgorithmConfig,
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
    /// The on-policy learner (the MAPPO baseline) in place of cloning and
    /// actor-critic learning; `None` for Adv-TransAC's recipe.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ppo: Option<PpoConfig>,
    /// The value-based learner (the QMIX baseline) in place of the
    /// actor-critic update; `None` for every actor-critic recipe.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qmix: Option<QmixConfig>,
}

impl TrainConfig {
    /// The paper's hyperparameters (Table 1): replay 10^6, batch 256, Adam
    /// 1e-4, gamma 0.99, tau 0.005, lambda 0.01, beta 1e-3, a 6-layer d512
    /// critic. Far too slow for a CPU; here for GPU machines and reference.
    pub fn paper() -> Self {
        Self {
            name: "paper".into(),
            model: ModelConfig::paper(),
            critic: CriticConfig {
                d_model: 512,
                gat_heads: 8,
                gat_layers: 2,
                temporal: TransformerConfig {
                    layers: 6,
                    d_model: 512,
                    heads: 8,
                    d_ff: 2048,
                    window: 16,
                    dropout: 0.1,
                },
                q_hidden: 512,
                kind: CriticKind::Gat,
            },
            algorithm: AlgorithmConfig {
                gamma: 0.99,
                tau: 0.005,
                entropy: 0.01,
                lr_actor: 1e-4,
                lr_critic: 1e-4,
                lr_meta: 1e-3,
                batch: 256,
                segment: 16,
                grad_clip: 10.0,
                bc_weight: 1.0,
                bc_decay_updates: 50_000,
                bc_floor: 0.0,
                reward_scale: 1.0,
                critic_warmup_updates: 0,
                threat_shaping: 0.0,
                deterministic_noise: None,
                action_l2: 0.0,
            },
            data: DataConfig {
                replay_transitions: 1_000_000,
                replay_bytes: 16 << 30,
                envs: 64,
                warmup_episodes: 256,
                pretrain_updates: 5_000,
                steps_per_update: 1,
                demo_fraction: 0.1,
                dagger_rounds: 0,
                dagger_episodes: 0,
                dagger_updates: 0,
                dagger_lr_floor: 1.0,
                label_rollouts: false,
            },
            schedule: ScheduleConfig {
                advance_threshold: 0.75,
                advance_window: 100,
                progression: Progression::Staged,
                eval_every: 5_000,
                eval_episodes: 50,
                updates: 1_000_000,
                time_limit_s: 0,
                env_steps: 0,
                train_s: 0.0,
            },
            scenario: "4v3".into(),
            limits: wire::Limits::default(),
            ppo: None,
            qmix: None,
        }
    }

    /// Sized to train on two cores in well under an hour: the `cpu` model
    /// preset with the tuned doctrine as its tactical picture and teacher,
    /// 1,000 teacher episodes, cloning by likelihood on 32 short segments per
    /// batch, then DAgger rounds (the policy's own episodes labelled by the
    /// teacher). Its `updates` end with the last DAgger round: actor-critic
    /// learning (a 1-layer d64 critic over 8 snapshots) runs only when a
    /// run is given more updates (`--updates`) or resumed. Each round's
    /// clone is evaluated on 300 fixed-seed episodes (50 per opponent).
    pub fn cpu() -> Self {
        let mut model = ModelConfig::cpu();
        model.tactics.doctrine = domain::tactics::Doctrine::tuned();
        Self {
            name: "cpu".into(),
            model,
            critic: CriticConfig {
                d_model: 64,
                gat_heads: 4,
                gat_layers: 1,
                temporal: TransformerConfig {
                    layers: 1,
                    d_model: 64,
                    heads: 4,
                    d_ff: 128,
                    window: 8,
                    dropout: 0.0,
                },
                q_hidden: 128,
                kind: CriticKind::Gat,
            },
            algorithm: AlgorithmConfig {
                gamma: 0.99,
                tau: 0.005,
                entropy: 0.01,
                lr_actor: 1e-3,
                lr_critic: 3e-4,
                lr_meta: 1e-3,
                batch: 256,
                segment: 8,
                grad_clip: 10.0,
                bc_weight: 1.0,
                bc_decay_updates: 4_000,
                bc_floor: 0.25,
                reward_scale: 1.0,
                critic_warmup_updates: 0,
                threat_shaping: 0.0,
                deterministic_noise: None,
                action_l2: 0.0,
            },
            data: DataConfig {
                replay_transitions: 1_000_000,
                replay_bytes: 3 << 30,
                envs: 8,
                warmup_episodes: 1_000,
                pretrain_updates: 2_500,
                steps_per_update: 4,
                demo_fraction: 0.125,
                dagger_rounds: 10,
                dagger_episodes: 64,
                dagger_updates: 400,
                // 16 rounds falling to 0.1 (`--dagger-rounds 16
                // --dagger-lr-floor 0.1 --updates 8900`) steadied the rounds'
                // evaluations but ended where these rounds do (BENCHMARKS 7).
                dagger_lr_floor: 1.0,
                label_rollouts: true,
            },
            schedule: ScheduleConfig {
                advance_threshold: 0.75,
                advance_window: 40,
                progression: Progression::Staged,
                eval_every: 1_000,
                eval_episodes: 50,
                updates: 6_500,
                time_limit_s: 3_300,
                env_steps: 0,
                train_s: 0.0,
            },
            scenario: "4v3".into(),
            limits: wire::Limits::default(),
            ppo: None,
            qmix: None,
        }
    }

    /// The actor-critic phase after cloning, on the `cpu` architecture: a
    /// run that starts from a cloned checkpoint (`trainer train --preset
    /// cpu-rl --init-from DIR`) and improves it by the paper's
    /// entropy-regularized actor-critic, with what a 20 s horizon in
    /// 150-250 s episodes needs (issue 10): a per-tick discount of 0.995
    /// (a 40 s horizon, one engagement), potential-based shaping on the
    /// attackers' distance to the HVU, an entropy weight scaled to those
    /// rewards, 1,000 critic-only updates before the actor moves, the actor
    /// at 3% of the cloning rate, and a cloning
    /// anchor toward the teacher (on its demonstrations and on the policy's
    /// own rollouts, DAgger-labelled) that decays from 1 to 0.25 and stays.
    /// 200 teacher episodes seed the replay; no cloning or DAgger of its own.
    pub fn cpu_rl() -> Self {
        let mut cfg = Self::cpu();
        cfg.name = "cpu-rl".into();
        let a = &mut cfg.algorithm;
        a.gamma = 0.995;
        // The clone's joint log-probability is about +30 nats per tick (its
        // fitted standard deviations are small): at the paper's lambda of
        // 0.01 the entropy term is 0.3 per tick, against task and shaping
        // rewards of about 1e-3 per tick, and the critics learn the entropy
        // and nothing else (a first run at 0.01 fell from 90.7% to 87.0% in
        // 500 actor updates). At 1e-5 the two are of a size.
        a.entropy = 1e-5;
        a.lr_actor = 3e-5;
        a.lr_meta = 3e-5;
        a.bc_weight = 1.0;
        a.bc_floor = 0.25;
        a.bc_decay_updates = 3_000;
        a.critic_warmup_updates = 1_000;
        a.threat_shaping = 0.5;
        let d = &mut cfg.data;
        d.warmup_episodes = 200;
        d.pretrain_updates = 0;
        d.dagger_rounds = 0;
        d.label_rollouts = true;
        let s = &mut cfg.schedule;
        s.updates = 6_000;
        s.eval_every = 500;
        cfg
    }

    /// The MAPPO baseline (Yu et al. 2022) on the `cpu` preset's encoding
    /// (the tactical modality with the tuned doctrine included) and
    /// compute: its actor is the MAPPO paper's MLP over the current tick
    /// (the modalities concatenated, no temporal transformer, no opponent
    /// encoder: `Ablation` fusion, temporal and opponent encoder off), one
    /// network shared by every escort, learning by [`PpoConfig`] from
    /// seeded weights with the paper's settings (clip 0.2, GAE lambda 0.95,
    /// Adam 5e-4, gradient clip 10) and PPO's for continuous control
    /// (no entropy bonus: a first run at MAPPO's 0.01 widened the
    /// deviations, entropy 2.8 to 4.2 nats per escort, and won no training
    /// episode in 3,400 updates), with what this repository's actor-critic phase (`cpu-rl`) found
    /// 150-250 s episodes need: a per-tick discount of 0.995 and the
    /// potential-based shaping on the attackers' distance to the HVU. It
    /// runs 4 epochs per round where the paper runs 5-15 (the compute
    /// budget), and the value head shares the actor's trunk (one backward
    /// per minibatch) where the paper trains a separate network. The budget
    /// is [`TrainConfig::baseline_budget`].
    pub fn mappo() -> Self {
        let mut cfg = Self::cpu();
        cfg.name = "mappo".into();
        cfg.model.ablation = policy::Ablation::mlp_actor();
        cfg.baseline_budget();
        let a = &mut cfg.algorithm;
        a.gamma = 0.995;
        a.threat_shaping = 0.5;
        a.lr_actor = 5e-4;
        a.lr_meta = 5e-4;
        a.lr_critic = 5e-4;
        a.grad_clip = 10.0;
        a.bc_weight = 0.0;
        a.bc_floor = 0.0;
        let d = &mut cfg.data;
        // Teacher episodes measure the normalization; PPO never learns from them.
        d.warmup_episodes = 32;
        d.demo_fraction = 0.0;
        cfg.ppo = Some(PpoConfig {
            episodes_per_round: 8,
            epochs: 4,
            segment: 32,
            minibatch_segments: 16,
            clip: 0.2,
            gae_lambda: 0.95,
            value_coef: 0.5,
            entropy_coef: 0.0,
            value_hidden: 128,
        });
        cfg
    }

    /// GNN-AC (graph-attention actor-critic without the temporal
    /// transformer; the paper's baseline, after the GNN-based MARL of
    /// Jiang et al. 2020, "Graph Convolutional Reinforcement Learning"), as
    /// this trainer builds it: the actor reads the current tick through the
    /// attention-pooling entity encoders and the fusion attention (temporal
    /// transformer and opponent encoder off), the critic is the `cpu`
    /// preset's GAT critic, and it learns by the entropy-regularized
    /// off-policy actor-critic from seeded weights, with no cloning term:
    /// the `cpu` preset's 1,000 teacher episodes and its share of
    /// demonstration rollouts reach it only as off-policy experience. The
    /// RL settings are `cpu-rl`'s (gamma 0.995, shaping 0.5, 1,000
    /// critic-only updates first), the actor at 3e-4 and the entropy weight
    /// at 1e-4: `cpu-rl`'s 1e-5 suits a clone, and from seeded weights it
    /// let the deviations collapse to their floor within 1,800 updates
    /// (joint log-probability +69 per tick, no exploration left); at 1e-4
    /// the entropy term of a policy with unit deviations (-11 nats per
    /// tick) is of the size of the shaped reward. The budget is
    /// [`TrainConfig::baseline_budget`].
    pub fn gnn_ac() -> Self {
        let mut cfg = Self::cpu_rl();
        cfg.name = "gnn-ac".into();
        cfg.model.ablation = policy::Ablation::default()
            .without(policy::Part::Temporal)
            .without(policy::Part::OpponentEncoder);
        cfg.baseline_budget();
        let a = &mut cfg.algorithm;
        a.lr_actor = 3e-4;
        a.lr_meta = 3e-4;
        a.entropy = 1e-4;
        a.bc_weight = 0.0;
        a.bc_floor = 0.0;
        let d = &mut cfg.data;
        d.warmup_episodes = 1_000;
        d.label_rollouts = false;
        cfg
    }

    /// MADDPG (Lowe et al. 2017, "Multi-Agent Actor-Critic for Mixed
    /// Cooperative-Competitive Environments") as this trainer builds it:
    /// deterministic actors (one MLP over the current tick shared by every
    /// escort, as MAPPO's: fusion, temporal and opponent encoder off),
    /// exploring with a fixed Gaussian noise of 0.2 before the squash; twin
    /// centralized critics on the joint observation and action (every
    /// escort's hidden state concatenated through an MLP, no graph, no
    /// history: [`CriticKind::Mlp`]); the actor ascends `Q(s, mu(s))`, no
    /// entropy, no cloning term, and the reference code's 1e-3 penalty on the
    /// squared action means. Lowe et al.'s Adam rate of 0.01 is for 64-unit
    /// networks; here 1e-3 for the critics and 1e-4 for the actor (at 1e-3
    /// its means ran into the squash's flat ends within 125 updates of the
    /// critic warm-up's end, and its gradient died), their tau of 0.01; the
    /// discount and shaping are `cpu-rl`'s (0.995, 0.5), and so are the
    /// 1,000 critic-only updates first. Deviations: the next action of a
    /// target comes from the current actor (no target actor, as in this
    /// trainer's soft actor-critic), and the twin critics' minimum (TD3's)
    /// where MADDPG has one. Data and budget as GNN-AC's: the `cpu`
    /// preset's teacher episodes and demonstration share as off-policy
    /// experience, [`TrainConfig::baseline_budget`].
    pub fn maddpg() -> Self {
        let mut cfg = Self::gnn_ac();
        cfg.name = "maddpg".into();
        cfg.model.ablation = policy::Ablation::mlp_actor();
        cfg.critic.kind = CriticKind::Mlp;
        let a = &mut cfg.algorithm;
        a.entropy = 0.0;
        a.deterministic_noise = Some(0.2);
        a.action_l2 = 1e-3;
        a.lr_actor = 1e-4;
        a.lr_meta = 1e-4;
        a.lr_critic = 1e-3;
        a.tau = 0.01;
        cfg
    }

    /// QMIX (Rashid et al. 2018) as this trainer builds it: the agent
    /// network is MAPPO's and MADDPG's MLP over the current tick (fusion,
    /// temporal and opponent encoder off; QMIX's agents are recurrent, a
    /// GRU over the history), shared by every escort, with a discrete head
    /// over 3 thrusts x 5 rudders (`{-1, 0, 1} x {-1, -0.5, 0, 0.5, 1}`,
    /// 15 actions: the doctrine's helm mostly sits at full or no thrust);
    /// the mixer's state is the joint observation (every escort's hidden
    /// state concatenated, as MADDPG's critic reads it; this simulator has
    /// no global state apart from what the escorts see). QMIX's settings:
    /// mixing width 32, hypernetwork width 64, epsilon 1.0 to 0.05 over
    /// 50,000 env steps, targets copied every 200 updates, learning rate
    /// 5e-4 (Adam here, RMSprop there), gradient clip 10; the discount and
    /// shaping are `cpu-rl`'s (0.995, 0.5). Data and budget as the other
    /// off-policy baselines': the `cpu` preset's 1,000 teacher episodes and
    /// its demonstration share as experience (a teacher's continuous action
    /// counts as its nearest grid action), [`TrainConfig::baseline_budget`].
    pub fn qmix() -> Self {
        let mut cfg = Self::maddpg();
        cfg.name = "qmix".into();
        cfg.model.action_head = policy::config::ActionHead::Discrete {
            thrust_levels: 3,
            rudder_levels: 5,
        };
        let a = &mut cfg.algorithm;
        a.deterministic_noise = None;
        a.action_l2 = 0.0;
        a.entropy = 0.0;
        a.critic_warmup_updates = 0;
        a.lr_actor = 5e-4;
        a.lr_meta = 5e-4;
        a.lr_critic = 5e-4;
        a.grad_clip = 10.0;
        cfg.qmix = Some(QmixConfig {
            mixing_embed: 32,
            hyper_hidden: 64,
            epsilon_start: 1.0,
            epsilon_end: 0.05,
            epsilon_env_steps: 50_000,
            target_every: 200,
        });
        cfg
    }

    /// How rollouts explore after `updates` learning updates: epsilon-greedy
    /// (QMIX), a fixed noise around a deterministic actor (MADDPG), or the
    /// policy's own distribution. Epsilon's env steps are the rollouts'
    /// since learning began, `updates x envs x steps_per_update` (not the
    /// warm start's teacher episodes), so a resumed run explores as an
    /// uninterrupted one.
    pub fn exploration(&self, updates: u64) -> crate::rollout::Exploration {
        use crate::rollout::Exploration;
        let env_steps = updates * (self.data.envs * self.data.steps_per_update) as u64;
        match (&self.qmix, self.algorithm.deterministic_noise) {
            (Some(q), _) => Exploration::Epsilon(q.epsilon(env_steps) as f32),
            (None, Some(noise)) => Exploration::Noise(noise as f32),
            (None, None) => Exploration::Policy,
        }
    }

    /// The compute budget of a baseline learner: what the `cpu` preset's
    /// full model took under `trainer tables` (1,983,718 env steps, 1,677 s
    /// of training on one core), as 2.0 M env steps and 1,700 s, whichever
    /// is spent first; no cloning, no DAgger; an evaluation every 1,000
    /// updates.
    pub fn baseline_budget(&mut self) {
        let d = &mut self.data;
        d.pretrain_updates = 0;
        d.dagger_rounds = 0;
        d.label_rollouts = false;
        let s = &mut self.schedule;
        s.updates = 1_000_000;
        s.eval_every = 1_000;
        s.env_steps = 2_000_000;
        s.train_s = 1_700.0;
    }

    /// A preset by name.
    pub fn preset(name: &str) -> anyhow::Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            "cpu-rl" => Ok(Self::cpu_rl()),
            "mappo" => Ok(Self::mappo()),
            "gnn-ac" => Ok(Self::gnn_ac()),
            "maddpg" => Ok(Self::maddpg()),
            "qmix" => Ok(Self::qmix()),
            other => {
                anyhow::bail!(
                    "unknown training preset {other:?} (expected \"cpu\", \"cpu-rl\", \"mappo\", \"gnn-ac\", \"maddpg\", \"qmix\" or \"paper\")"
                )
            }
        }
    }

    /// Checks what the trainer relies on.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.model.validate()?;
        anyhow::ensure!(
            self.model.temporal == TemporalMode::Streaming,
            "training needs the streaming temporal mode (its sequence form trains every tick at once)"
        );
        let c = &self.critic;
        anyhow::ensure!(
            c.d_model > 0 && c.gat_heads > 0 && c.d_model.is_multiple_of(c.gat_heads),
            "critic gat_heads ({}) must divide d_model ({})",
            c.gat_heads,
            c.d_model
        );
        anyhow::ensure!(
            c.temporal.d_model == c.d_model,
            "critic temporal d_model must equal the critic d_model"
        );
        anyhow::ensure!(
            c.gat_layers > 0 && c.q_hidden > 0,
            "critic sizes must be positive"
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
        anyhow::ensure!(a.tau > 0.0 && a.tau <= 1.0, "tau must be in (0, 1]");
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
        if let Some(p) = &self.ppo {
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
        let discrete = !self.model.action_head.is_gaussian();
        anyhow::ensure!(
            discrete == self.qmix.is_some(),
            "a discrete action head (model.action_head) is learned by the value-based learner (qmix) and only by it"
        );
        if let Some(q) = &self.qmix {
            anyhow::ensure!(self.ppo.is_none(), "qmix and ppo are two learners: set one");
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
            anyhow::ensure!(
                a.deterministic_noise.is_none(),
                "qmix explores by epsilon: algorithm.deterministic_noise must be unset"
            );
        }
        if let Some(noise) = a.deterministic_noise {
            anyhow::ensure!(
                noise.is_finite() && noise > 0.0,
                "algorithm.deterministic_noise must be positive, not {noise}"
            );
            anyhow::ensure!(
                a.entropy == 0.0,
                "a deterministic actor (algorithm.deterministic_noise) has no entropy term: set algorithm.entropy to 0"
            );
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
        let mut at = &mut doc;
        for key in path.split('.') {
            at = at
                .as_object_mut()
                .and_then(|o| o.get_mut(key))
                .ok_or_else(|| {
                    anyhow::anyhow!("the training configuration has no field {path:?}")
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

    #[test]
    fn presets_validate_and_round_trip() {
        for cfg in [
            TrainConfig::cpu(),
            TrainConfig::cpu_rl(),
            TrainConfig::mappo(),
            TrainConfig::gnn_ac(),
            TrainConfig::maddpg(),
            TrainConfig::qmix(),
            TrainConfig::paper(),
        ] {
            cfg.validate().unwrap();
            let back: TrainConfig =
                serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
            assert_eq!(back, cfg);
        }
        let p = TrainConfig::paper();
        assert_eq!(p.algorithm.batch, 256);
        assert_eq!(p.data.replay_transitions, 1_000_000);
        assert_eq!((p.algorithm.gamma, p.algorithm.tau), (0.99, 0.005));
        assert_eq!((p.algorithm.entropy, p.algorithm.lr_meta), (0.01, 1e-3));
    }

    #[test]
    fn a_field_is_set_by_its_dotted_path_and_a_wrong_one_is_named() {
        let mut cfg = TrainConfig::cpu_rl();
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
        assert_eq!(cfg.data.envs, TrainConfig::cpu_rl().data.envs);
    }

    #[test]
    fn a_tactical_platform_other_than_the_scenarios_is_refused() {
        let mut cfg = TrainConfig::cpu();
        cfg.model.tactics.platform.max_speed_mps = 25.0;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("model.tactics.platform"), "{err}");
    }

    #[test]
    fn a_full_window_model_is_refused() {
        let mut cfg = TrainConfig::cpu();
        cfg.model.temporal = TemporalMode::FullWindow;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("streaming"), "{err}");
    }

    #[test]
    fn dagger_rounds_clone_at_a_rate_falling_from_one_to_the_floor() {
        let mut d = TrainConfig::cpu().data;
        d.dagger_rounds = 16;
        d.dagger_lr_floor = 0.1;
        let factors: Vec<f64> = (0..d.dagger_rounds)
            .map(|r| d.dagger_lr_factor(r))
            .collect();
        assert_eq!(factors[0], 1.0);
        assert!((factors[factors.len() - 1] - d.dagger_lr_floor).abs() < 1e-12);
        assert!(factors.windows(2).all(|w| w[1] < w[0]), "{factors:?}");
        // A configuration written before the floor existed keeps full rates.
        let mut old = serde_json::to_value(TrainConfig::cpu()).unwrap();
        old["data"]
            .as_object_mut()
            .unwrap()
            .remove("dagger_lr_floor");
        let old: TrainConfig = serde_json::from_value(old).unwrap();
        assert_eq!(old.data.dagger_lr_factor(5), 1.0);
        let mut bad = TrainConfig::cpu();
        bad.data.dagger_lr_floor = 0.0;
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("dagger_lr_floor"));
    }
}
