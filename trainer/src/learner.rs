//! Learning: the policy being trained ([`actor::Actor`]) and the learning
//! method that improves it, behind one seam ([`Method`]); [`Learner`] holds
//! the two and is what a run drives.
//!
//! A method owns its own networks and optimizers, says what experience it
//! learns from ([`Experience`]: batches of the run's replay, or whole rounds
//! of the current policy's episodes), takes one step of learning and
//! returns what it measured, and saves and restores its named state (a
//! checkpoint's `trainer.safetensors`, beside the actor's optimizer). One
//! file each:
//!
//! - [`actor_critic`]: the entropy-regularized off-policy actor-critic
//!   (3.4.2, Algorithm 1) that Adv-TransAC, GNN-AC and MADDPG share, with
//!   twin centralized critics and their targets (the only place critics
//!   live);
//! - [`ppo`]: MAPPO's on-policy rounds with a centralized value head;
//! - [`qmix`]: QMIX's value-based update of a discrete head through a
//!   monotonic mixer;
//! - [`dagger`]: DAgger carried on to the run's budget, every update a
//!   cloning update on the aggregated, labelled replay (no networks of its
//!   own).
//!
//! Behaviour cloning (pretraining and DAgger rounds) is the actor's own
//! step ([`actor::Actor::clone_update`]), run before the method's learning
//! by whichever methods clone ([`Method::clones`]).
//!
//! Every method learns from the same shaped reward ([`Shaping`]):
//! `r + w (gamma phi(s') - phi(s))`, `phi` from the attackers' distance to
//! the HVU ([`threat_potential`]; Ng, Harada and Russell 1999), times the
//! reward scale.
//!
//! To add a method: a file here with its state and `impl Method`, its
//! configuration in `crate::config`, and its line in [`Learner::new`]'s
//! choice of method (ARCHITECTURE.md, "Adding a learning method").

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor, Var, D};
use candle_nn::VarMap;
use policy::encoding::{Normalization, SetBatch, TickFeatures, ADVERSARY_FEATURES};
use policy::Policy;
use rand::rngs::StdRng;

use crate::adam::Adam;
use crate::config::{AlgorithmConfig, MethodConfig, TrainConfig};
use crate::replay::{Replay, Segment, StoredEpisode};

pub mod actor;
pub mod actor_critic;
pub mod dagger;
pub mod ppo;
pub mod qmix;

use actor::Actor;

/// What one update measured (a replay method's row of `updates.csv`).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct UpdateStats {
    /// Mean squared TD error of the two critics (summed).
    pub critic_loss: f64,
    /// The actor's entropy-regularized loss (without the cloning term).
    pub actor_loss: f64,
    /// Behaviour-cloning loss on labelled ticks (0 if none sampled).
    pub bc_loss: f64,
    /// Mean `min_k Q_k(s, a)` of the policy's actions.
    pub q_policy: f64,
    /// Mean log-probability of the policy's sampled joint actions.
    pub log_prob: f64,
    /// Gradient norms before clipping: actor, meta, critics.
    pub grad_norms: [f64; 3],
}

/// What one on-policy round measured (means over its minibatch updates; a
/// row of `ppo.csv`).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct RoundStats {
    /// Minibatch updates taken.
    pub updates: u64,
    /// The clipped surrogate loss (negated objective).
    pub policy_loss: f64,
    /// Mean squared error of the value head on the returns.
    pub value_loss: f64,
    /// Mean Gaussian entropy per escort, nats.
    pub entropy: f64,
    /// Mean `log pi_old - log pi_new` on the minibatches (the KL estimate).
    pub approx_kl: f64,
    /// Fraction of (escort, tick) ratios outside the clip range.
    pub clip_fraction: f64,
    /// Loss transitions in the round.
    pub transitions: u64,
    /// Standard deviation of the raw advantages (before normalizing).
    pub advantage_std: f64,
}

/// What one update trains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step {
    /// Behaviour cloning of the actor alone (no method's networks).
    Clone,
    /// The method's value side alone: an actor-critic's critics during the
    /// warm-up of a run that starts from a cloned actor, so the actor's
    /// first policy gradients come from a critic that has seen its actions.
    Critic,
    /// The method's own whole step: for the actor-critic, critics and
    /// actor, the entropy-regularized policy gradient plus `bc_weight` times
    /// the cloning term.
    Learn {
        /// Weight of the cloning term.
        bc_weight: f64,
    },
}

/// The experience a method learns from, which the run collects for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Experience {
    /// Batches of segments sampled from the run's replay (off-policy: the
    /// teacher's, the policy's and logged fleets' episodes), one per update,
    /// with rollouts stepping between updates.
    Replay,
    /// Whole rounds of `episodes` episodes of the current policy, collected
    /// at once, learned from once and dropped (on-policy).
    Rounds {
        /// Episodes per round.
        episodes: usize,
    },
}

/// A learning method: its own networks and optimizers, improving the
/// [`Actor`] it is handed.
pub trait Method: Send {
    /// What experience the method learns from.
    fn experience(&self) -> Experience;

    /// Whether a run of this method clones the teacher first (pretraining
    /// and DAgger rounds, [`Actor::clone_update`]).
    fn clones(&self) -> bool;

    /// The kind of step after `rl_updates` of the method's own updates (a
    /// warm-up, a decaying cloning weight).
    fn step_at(&self, _rl_updates: u64) -> Step {
        Step::Learn { bc_weight: 0.0 }
    }

    /// One update on a replay `batch` ([`Experience::Replay`]).
    fn update(
        &mut self,
        actor: &mut Actor,
        batch: &Batch<'_>,
        step: Step,
    ) -> anyhow::Result<UpdateStats>;

    /// One round on `round`, the current policy's own episodes
    /// ([`Experience::Rounds`]), minibatches drawn by `rng`.
    fn round(
        &mut self,
        _actor: &mut Actor,
        _round: &Replay,
        _rng: &mut StdRng,
    ) -> anyhow::Result<RoundStats> {
        anyhow::bail!("this method learns from replay batches, not from rounds of episodes")
    }

    /// The method's networks a checkpoint keeps, each under its name
    /// (`critic0`, `value`, `mixer`...: the prefix of its tensors in
    /// `trainer.safetensors`).
    fn networks(&self) -> Vec<(String, &VarMap)>;

    /// The optimizer of the method's networks (none for a method without
    /// networks of its own).
    fn optimizer(&self) -> Option<&Adam>;

    /// The same, to restore it.
    fn optimizer_mut(&mut self) -> Option<&mut Adam>;

    /// The method's state as named tensors: its networks, its optimizer's
    /// moments under `adam_critic` (the name older checkpoints use), and
    /// whatever [`Method::save_more`] adds.
    fn save(&self, out: &mut HashMap<String, Tensor>) {
        for (prefix, vm) in self.networks() {
            save_vars(out, &prefix, vm);
        }
        if let Some(opt) = self.optimizer() {
            save_adam(out, METHOD_ADAM, opt);
        }
        self.save_more(out);
    }

    /// State beyond networks and optimizer (none by default).
    fn save_more(&self, _out: &mut HashMap<String, Tensor>) {}

    /// Restores what [`Method::save`] saved; `optimizer_steps` of its optimizer.
    fn restore(
        &mut self,
        state: &HashMap<String, Tensor>,
        optimizer_steps: u64,
    ) -> anyhow::Result<()> {
        for (prefix, vm) in self.networks() {
            restore_vars(state, &prefix, vm)?;
        }
        if let Some(opt) = self.optimizer_mut() {
            opt.restore(&under(state, METHOD_ADAM), optimizer_steps)?;
        }
        self.restore_more(state)
    }

    /// Restores what [`Method::save_more`] saved.
    fn restore_more(&mut self, _state: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        Ok(())
    }

    /// The method as `Any`, for [`Learner::method`].
    fn as_any(&self) -> &dyn std::any::Any;
}

/// The prefix of a method's optimizer moments in a checkpoint's trainer
/// state: the critics' optimizer's name, which the value head and the mixer
/// shared before each method had its own, so older checkpoints resume.
const METHOD_ADAM: &str = "adam_critic";

/// Inserts every variable of `vm` into `out` as `{prefix}.{name}`.
fn save_vars(out: &mut HashMap<String, Tensor>, prefix: &str, vm: &VarMap) {
    for (n, v) in named_vars(vm) {
        out.insert(format!("{prefix}.{n}"), v.as_tensor().clone());
    }
}

/// Inserts the moments of `opt` into `out` as `{prefix}.{m,v}.{name}`.
fn save_adam(out: &mut HashMap<String, Tensor>, prefix: &str, opt: &Adam) {
    for (n, t) in opt.state() {
        out.insert(format!("{prefix}.{n}"), t);
    }
}

/// The entries of `state` under `prefix.`, the prefix stripped.
fn under(state: &HashMap<String, Tensor>, prefix: &str) -> HashMap<String, Tensor> {
    state
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix(prefix)
                .and_then(|r| r.strip_prefix('.'))
                .map(|r| (r.to_string(), v.clone()))
        })
        .collect()
}

/// `name -> Var` of a var map, sorted by name.
pub(crate) fn named_vars(vm: &VarMap) -> Vec<(String, Var)> {
    let data = vm.data().lock().expect("var map lock");
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Whether a policy variable belongs to the meta-learned part (opponent
/// encoder and hypernetwork, learning rate beta).
pub fn is_meta(name: &str) -> bool {
    name.starts_with("opponent.")
        || name.starts_with("opponent_tokens.")
        || name.starts_with("hyper.")
}

/// Sets every variable of `vm` from `state`'s `{prefix}.{name}`, which must
/// be there with its shape.
fn restore_vars(state: &HashMap<String, Tensor>, prefix: &str, vm: &VarMap) -> anyhow::Result<()> {
    for (n, v) in named_vars(vm) {
        let key = format!("{prefix}.{n}");
        let t = state
            .get(&key)
            .ok_or_else(|| anyhow::anyhow!("trainer state lacks {key}"))?;
        anyhow::ensure!(
            t.dims() == v.dims(),
            "trainer state {key} has the wrong shape"
        );
        v.set(t)?;
    }
    Ok(())
}

fn copy_vars(from: &VarMap, to: &VarMap) -> candle_core::Result<()> {
    let src = named_vars(from);
    let dst: HashMap<String, Var> = named_vars(to).into_iter().collect();
    for (name, v) in src {
        if let Some(d) = dst.get(&name) {
            d.set(v.as_tensor())?;
        }
    }
    Ok(())
}

/// `log N(x; mean, exp(log_std))` summed over the last dimension.
fn gaussian_log_prob(eps: &Tensor, log_std: &Tensor) -> candle_core::Result<Tensor> {
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    ((eps.sqr()? * -0.5)? - log_std)?
        .affine(1.0, -half_log_2pi)?
        .sum(D::Minus1)
}

/// Labels are clipped to this before `atanh`: a label at the bound (full
/// thrust, hard rudder) becomes a finite pre-squash target of about 2.65.
const LABEL_CLIP: f64 = 0.99;

/// The behaviour-cloning loss: the negative log-likelihood of the teacher's
/// actions under the policy's Gaussian *before* the tanh squash, the labels
/// mapped back through `atanh`. A squared error on `tanh(mean)` vanishes
/// where most labels sit (at the bounds, where tanh is flat) and leaves the
/// mean shrunk toward zero; the likelihood keeps a gradient there, and it
/// fits `log_std` too, so exploration starts from the clone's own
/// uncertainty. Summed over escorts and outputs, averaged over labelled
/// ticks; `None` when the batch has no label. `mean`, `log_std`: `[B, E, T, 2]`.
fn cloning_loss(
    mean: &Tensor,
    log_std: &Tensor,
    batch: &Batch<'_>,
    escorts: usize,
) -> candle_core::Result<Option<Tensor>> {
    if batch.label_count <= 0.0 {
        return Ok(None);
    }
    let (b, _, t, _) = mean.dims4()?;
    let label = batch
        .labels
        .reshape((b, t, escorts, 2))?
        .transpose(1, 2)?
        .contiguous()?
        .clamp(-LABEL_CLIP, LABEL_CLIP)?; // [B, E, T, 2]
                                          // atanh(x) = ln((1 + x) / (1 - x)) / 2
    let target = (((&label + 1.0)?.log()? - (label.neg()? + 1.0)?.log()?)? * 0.5)?;
    let z = ((target - mean)? * log_std.neg()?.exp()?)?;
    let nll = ((z.sqr()? * 0.5)? + log_std)?.sum(D::Minus1)?.sum(1)?; // [B, T]
    Ok(Some(masked_mean(
        &nll,
        &batch.label_mask,
        batch.label_count,
    )?))
}

/// A batch rebuilt from sampled segments, left-padded to `T` ticks.
pub struct Batch<'a> {
    /// The segments' ticks.
    pub ticks: Vec<&'a [TickFeatures]>,
    /// `[B, T, 2E]` replayed actions at each transition's source tick.
    pub actions: Tensor,
    /// `[B, T]` rewards.
    pub rewards: Tensor,
    /// `[B, T]` 0 where the transition ends the episode.
    pub not_done: Tensor,
    /// `[B, T]` 1 at loss transitions.
    pub loss_mask: Tensor,
    /// `[B, T, 2E]` behaviour-cloning targets (the scripted escort's
    /// actions: a demonstration's own, or a policy episode's DAgger
    /// labels), 0 where a transition has none.
    pub labels: Tensor,
    /// `[B, T]` 1 at loss transitions that have a cloning target.
    pub label_mask: Tensor,
    /// `[B, T]` the shaping potential ([`threat_potential`]) of each
    /// transition's source tick, and `[B, T]` of the tick it leads to
    /// (0 after the episode's last step: a terminal state has no potential).
    pub potential: Tensor,
    pub potential_next: Tensor,
    /// Loss transitions.
    pub count: f64,
    /// Loss transitions with a cloning target.
    pub label_count: f64,
}

impl<'a> Batch<'a> {
    /// Gathers `segments` of `replay`.
    pub fn new(replay: &'a Replay, segments: &[Segment], device: &Device) -> anyhow::Result<Self> {
        let b = segments.len();
        anyhow::ensure!(b > 0, "no segments");
        let t = segments.iter().map(Segment::len).max().unwrap_or(0);
        let e = replay.episode(segments[0].episode).escorts;
        let mut actions = vec![0f32; b * t * 2 * e];
        let mut labels = vec![0f32; b * t * 2 * e];
        let mut rewards = vec![0f32; b * t];
        let mut not_done = vec![1f32; b * t];
        let mut loss = vec![0f32; b * t];
        let mut labelled = vec![0f32; b * t];
        let mut potential = vec![0f32; b * t];
        let mut potential_next = vec![0f32; b * t];
        let mut ticks = Vec::with_capacity(b);
        for (row, s) in segments.iter().enumerate() {
            let ep = replay.episode(s.episode);
            anyhow::ensure!(ep.escorts == e, "a batch mixes escort counts");
            ticks.push(&ep.ticks[s.start..=s.end]);
            let n = ep.transitions();
            let targets = ep.cloning_targets();
            for j in s.lo..s.end {
                let p = row * t + s.position(t, j);
                let (at, from) = (p * 2 * e..(p + 1) * 2 * e, j * 2 * e..(j + 1) * 2 * e);
                actions[at.clone()].copy_from_slice(&ep.actions[from.clone()]);
                if let Some(targets) = targets {
                    labels[at].copy_from_slice(&targets[from]);
                    labelled[p] = 1.0;
                }
                rewards[p] = ep.rewards[j];
                potential[p] = threat_potential(&ep.ticks[j]);
                if j + 1 == n && ep.terminal {
                    not_done[p] = 0.0;
                } else {
                    potential_next[p] = threat_potential(&ep.ticks[j + 1]);
                }
                loss[p] = 1.0;
            }
        }
        let count = loss.iter().sum::<f32>() as f64;
        let label_count = labelled.iter().sum::<f32>() as f64;
        Ok(Self {
            ticks,
            actions: Tensor::from_vec(actions, (b, t, 2 * e), device)?,
            rewards: Tensor::from_vec(rewards, (b, t), device)?,
            not_done: Tensor::from_vec(not_done, (b, t), device)?,
            loss_mask: Tensor::from_vec(loss, (b, t), device)?,
            labels: Tensor::from_vec(labels, (b, t, 2 * e), device)?,
            label_mask: Tensor::from_vec(labelled, (b, t), device)?,
            potential: Tensor::from_vec(potential, (b, t), device)?,
            potential_next: Tensor::from_vec(potential_next, (b, t), device)?,
            count,
            label_count,
        })
    }

    /// The tracked-attacker sets of every padded tick, (segment, tick) order.
    fn attackers(&self, norm: &Normalization, device: &Device) -> anyhow::Result<SetBatch> {
        let t = self.ticks.iter().map(|s| s.len()).max().unwrap_or(0);
        let sets: Vec<&[[f32; ADVERSARY_FEATURES]]> = self
            .ticks
            .iter()
            .flat_map(|s| (0..t).map(move |j| &s[j.saturating_sub(t - s.len())].adversary[..]))
            .collect();
        Ok(SetBatch::new(&sets, &norm.adversary, device)?)
    }
}

/// Distance from the HVU, km, inside which an attacker lowers the shaping
/// potential: the scenarios spawn attackers 2.2-3.2 km out, so the
/// potential falls through a whole approach.
pub const SHAPING_RADIUS_KM: f32 = 3.0;

/// The shaping potential of a tick: `-sum over tracked attackers of
/// max(0, 1 - d / SHAPING_RADIUS_KM)`, `d` each attacker's distance to the
/// HVU (the adversary token's last feature, km). 0 with no attacker inside
/// the radius, -1 per attacker at the HVU; an attacker neutralized or
/// driven off raises it. A function of what the swarm observes, so logged
/// episodes are shaped like simulator ones.
pub fn threat_potential(tick: &TickFeatures) -> f32 {
    -tick
        .adversary
        .iter()
        .map(|a| (1.0 - a[ADVERSARY_FEATURES - 1] / SHAPING_RADIUS_KM).max(0.0))
        .sum::<f32>()
}

/// The tracked-attacker sets of a batch's ticks, standardized by `norm`
/// (the critic's attacker nodes).
pub fn attackers_of(batch: &Batch<'_>, norm: &Normalization) -> anyhow::Result<SetBatch> {
    batch.attackers(norm, &Device::Cpu)
}

/// Shifts `[B, T]` one tick left (`out[:, p] = x[:, p + 1]`, zero at the end).
fn next_tick(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, t) = x.dims2()?;
    Tensor::cat(
        &[&x.narrow(1, 1, t - 1)?, &x.zeros_like()?.narrow(1, 0, 1)?],
        1,
    )
    .and_then(|y| y.reshape((b, t)))
}

fn masked_mean(x: &Tensor, mask: &Tensor, count: f64) -> candle_core::Result<Tensor> {
    (x * mask)?.sum_all()? / count.max(1.0)
}

/// The shaped reward every method learns from: `(r + w (gamma phi(s') -
/// phi(s))) * scale`, `phi` the [`threat_potential`] (0 past a terminal
/// step: a terminal state has no potential), `w` the configuration's
/// `threat_shaping`, `scale` its `reward_scale`. Potential-based shaping
/// leaves the optimal policy unchanged and gives the return a signal at
/// every tick of an approach.
#[derive(Debug, Clone, Copy)]
pub struct Shaping {
    gamma: f64,
    weight: f64,
    scale: f64,
}

impl Shaping {
    /// The shaping `algorithm` configures.
    pub fn of(algorithm: &AlgorithmConfig) -> Self {
        Self {
            gamma: algorithm.gamma,
            weight: algorithm.threat_shaping,
            scale: algorithm.reward_scale,
        }
    }

    /// `[B, T]` shaped rewards of a batch's transitions.
    pub fn batch(&self, batch: &Batch<'_>) -> candle_core::Result<Tensor> {
        let shaping = (((&batch.potential_next * self.gamma)? - &batch.potential)? * self.weight)?;
        (&batch.rewards + shaping)? * self.scale
    }

    /// The shaped reward of every transition of `ep`, in order.
    pub fn episode(&self, ep: &StoredEpisode) -> Vec<f32> {
        let n = ep.transitions();
        (0..n)
            .map(|j| {
                let next = if j + 1 == n && ep.terminal {
                    0.0
                } else {
                    f64::from(threat_potential(&ep.ticks[j + 1]))
                };
                let shaping =
                    self.weight * (self.gamma * next - f64::from(threat_potential(&ep.ticks[j])));
                ((f64::from(ep.rewards[j]) + shaping) * self.scale) as f32
            })
            .collect()
    }
}

impl Batch<'_> {
    /// `[B, T]` the transitions' shaped rewards under `algorithm`'s
    /// [`Shaping`].
    pub fn shaped_rewards(&self, algorithm: &AlgorithmConfig) -> candle_core::Result<Tensor> {
        Shaping::of(algorithm).batch(self)
    }
}

/// The experience the method that `cfg` configures learns from (what
/// [`Method::experience`] of [`Learner::new`]'s method says), known before
/// any network is built: `trainer serve` refuses a method whose experience
/// it cannot collect before it starts.
pub fn experience_of(cfg: &TrainConfig) -> Experience {
    match &cfg.method {
        MethodConfig::Ppo(p) => Experience::Rounds {
            episodes: p.episodes_per_round,
        },
        MethodConfig::ActorCritic(_) | MethodConfig::Qmix(_) | MethodConfig::Dagger(_) => {
            Experience::Replay
        }
    }
}

/// The policy being trained and the method training it.
pub struct Learner {
    actor: Actor,
    method: Box<dyn Method>,
}

impl Learner {
    /// Fresh networks for swarms of `escorts` escorts; policy weights from
    /// `init` (seeded initialization or a parent checkpoint's); the method
    /// the configuration names, its networks seeded by `seed`.
    pub fn new(
        cfg: &TrainConfig,
        escorts: usize,
        init: &VarMap,
        normalization: Normalization,
        seed: u64,
    ) -> anyhow::Result<Self> {
        cfg.validate()?;
        let actor = Actor::new(cfg, escorts, init, normalization, seed)?;
        let method: Box<dyn Method> = match &cfg.method {
            MethodConfig::ActorCritic(ac) => {
                Box::new(actor_critic::ActorCritic::new(cfg, ac, &actor, seed)?)
            }
            MethodConfig::Ppo(p) => Box::new(ppo::Ppo::new(cfg, p, &actor, seed)?),
            MethodConfig::Qmix(q) => Box::new(qmix::Qmix::new(cfg, q, &actor, seed)?),
            MethodConfig::Dagger(_) => Box::new(dagger::Dagger),
        };
        Ok(Self { actor, method })
    }

    /// The policy being trained.
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// The method, if it is an `M` (tests reach its networks this way).
    pub fn method<M: Method + 'static>(&self) -> Option<&M> {
        self.method.as_any().downcast_ref()
    }

    /// What experience the method learns from.
    pub fn experience(&self) -> Experience {
        self.method.experience()
    }

    /// Whether the run clones the teacher before the method learns.
    pub fn clones(&self) -> bool {
        self.method.clones()
    }

    /// The policy's variables (what a checkpoint's `weights.safetensors` holds).
    pub fn policy_vars(&self) -> &VarMap {
        self.actor.vars()
    }

    /// Scales the actor's (and the opponent encoder's) learning rates by
    /// `factor` from the next update on; 1 restores the configured rates.
    pub fn set_actor_lr_scale(&mut self, factor: f64) {
        self.actor.set_lr_scale(factor);
    }

    /// Updates taken.
    pub fn updates(&self) -> u64 {
        self.actor.updates()
    }

    /// The training configuration.
    pub fn config(&self) -> &TrainConfig {
        self.actor.config()
    }

    /// Escorts per swarm.
    pub fn escorts(&self) -> usize {
        self.actor.escorts()
    }

    /// The training-side policy (composed kernels, live weights).
    pub fn policy(&self) -> &Policy {
        self.actor.policy()
    }

    /// An inference copy of the current policy ([`Actor::snapshot`]).
    pub fn snapshot(&self) -> anyhow::Result<Policy> {
        self.actor.snapshot()
    }

    /// The kind of the method's update after `rl_updates` of them
    /// ([`Method::step_at`]).
    pub fn rl_step(&self, rl_updates: u64) -> Step {
        self.method.step_at(rl_updates)
    }

    /// One update on `batch`, of the kind `step` says: cloning by the
    /// actor alone, anything else by the method.
    pub fn update(&mut self, batch: &Batch<'_>, step: Step) -> anyhow::Result<UpdateStats> {
        if step == Step::Clone {
            anyhow::ensure!(
                self.method.clones(),
                "this run's learning method does not clone"
            );
            return self.actor.clone_update(batch);
        }
        self.method.update(&mut self.actor, batch, step)
    }

    /// One on-policy round on `round` ([`Method::round`]).
    pub fn round(&mut self, round: &Replay, rng: &mut StdRng) -> anyhow::Result<RoundStats> {
        self.method.round(&mut self.actor, round, rng)
    }

    /// The trainer state that is not in the policy weights: the method's
    /// networks and the optimizers' moments, as named tensors.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        self.method.save(&mut out);
        self.actor.save(&mut out);
        out
    }

    /// Optimizer steps per optimizer (actor, method).
    pub fn optimizer_steps(&self) -> (u64, u64) {
        (
            self.actor.optimizer_steps(),
            self.method.optimizer().map_or(0, Adam::steps),
        )
    }

    /// Restores what [`Learner::state_tensors`] saved, plus counters.
    pub fn restore(
        &mut self,
        state: &HashMap<String, Tensor>,
        updates: u64,
        optimizer_steps: (u64, u64),
    ) -> anyhow::Result<()> {
        self.method.restore(state, optimizer_steps.1)?;
        self.actor.restore(state, updates, optimizer_steps.0)
    }

    /// Loads policy weights from a safetensors file into the live variables.
    pub fn load_policy_weights(&mut self, path: &Path) -> anyhow::Result<()> {
        self.actor.load_weights(path)
    }

    /// Sets the policy's weights ([`Actor::set_weights`]: every one, in its
    /// shape, finite).
    pub fn set_policy_weights(&mut self, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        self.actor.set_weights(tensors)
    }

    /// The policy's weights, by name.
    pub fn policy_weights(&self) -> anyhow::Result<HashMap<String, Tensor>> {
        self.actor.weights()
    }

    /// Sets (or clears) the proximal term of the actor's steps
    /// ([`actor::Proximal`]).
    pub fn set_proximal(&mut self, proximal: Option<actor::Proximal>) {
        self.actor.set_proximal(proximal);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What `trainer serve` reads before it builds anything is what the
    /// built learner's method says, for every preset.
    #[test]
    fn the_experience_known_before_a_run_is_its_method_s() {
        for name in crate::presets::names().filter(|&n| n != "paper") {
            let cfg = TrainConfig::preset(name).unwrap();
            let init = policy::checkpoint::seeded_weights(&cfg.model, 1).unwrap();
            let l = Learner::new(&cfg, 4, &init, Normalization::default(), 1).unwrap();
            assert_eq!(l.experience(), experience_of(&cfg), "{name}");
            let critics = l.method::<actor_critic::ActorCritic>().is_some();
            assert_eq!(
                critics,
                cfg.method.actor_critic().is_some(),
                "{name}: only the actor-critic has critics"
            );
            // A method's state and the actor's moments are all a checkpoint
            // holds, and the critics appear only where they are trained.
            let state = l.state_tensors();
            assert!(state.keys().any(|k| k.starts_with("adam_actor.")), "{name}");
            assert_eq!(
                state.keys().any(|k| k.starts_with("critic0.")),
                critics,
                "{name}"
            );
        }
    }
}
