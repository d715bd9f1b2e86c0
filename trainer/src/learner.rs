//! The learning step (3.4.2, Algorithm 1): centralized training, decentralized
//! execution. The shared actor (with its opponent encoder and hypernetwork)
//! runs over sampled segments in one sequence forward; twin centralized
//! critics score the joint action; the update is entropy-regularized
//! off-policy actor-critic:
//!
//! - critics: `y = r + gamma (1 - done) (min_k Q'_k(s', a') - lambda log pi(a'|s'))`,
//!   `a' ~ pi(s')`, squared error for both critics (double Q with the minimum
//!   of the twin targets); `r` optionally carries potential-based shaping,
//!   `w (gamma phi(s') - phi(s))` with `phi` from the attackers' distance to
//!   the HVU ([`threat_potential`]), which leaves the optimal policy as it is;
//! - actor: minimize `lambda log pi(a|s) - min_k Q_k(s, a)` with the
//!   reparameterized `a ~ pi(s)` (the advantage `Q - V` up to the baseline
//!   `V`, which does not change the gradient), plus a behaviour-cloning term
//!   toward the scripted escort that decays over the first updates, on
//!   demonstrations and on DAgger-labelled policy episodes (the scripted
//!   escort's answer to the states the policy itself reached);
//! - targets follow the critics by Polyak averaging with `tau`.
//!
//! Each update is one [`Step`]: cloning alone (pretraining and DAgger
//! rounds), the critics alone (the warm-up of a run that starts from a
//! cloned actor, so the actor's first policy gradients come from a critic
//! that has seen its actions), or both.
//!
//! The actor's parameters are in two Adam groups: the fusion encoder,
//! transformer and head at `lr_actor`; the opponent encoder and
//! hypernetwork at the meta-learning rate `lr_meta` (beta), trained end to
//! end through the same loss.
//!
//! Two baselines learn otherwise, each in its own module: [`ppo`] (MAPPO's
//! on-policy rounds, `Learner::ppo_round`) and [`qmix`] (QMIX's
//! value-based update of a discrete head through a monotonic mixer, which
//! [`Learner::update`] runs in place of every step of a run configured
//! with it).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{VarBuilder, VarMap};
use policy::encoding::{Normalization, SetBatch, TickFeatures, ADVERSARY_FEATURES};
use policy::nn::{Kernels, Pass};
use policy::Policy;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::adam::Adam;
use crate::config::TrainConfig;
use crate::critic::Critic;
use crate::replay::{Replay, Segment};

pub mod ppo;
pub mod qmix;

/// What one update measured.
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

/// What one update trains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step {
    /// Behaviour cloning of the actor alone (no critic work).
    Clone,
    /// The critics alone (the actor's forward pass, no actor step).
    Critic,
    /// Critics and actor: the entropy-regularized policy gradient plus
    /// `bc_weight` times the cloning term.
    ActorCritic {
        /// Weight of the cloning term.
        bc_weight: f64,
    },
}

/// The networks being trained and their optimizers.
pub struct Learner {
    cfg: TrainConfig,
    escorts: usize,
    device: Device,
    /// The policy's variables (what a checkpoint's `weights.safetensors` holds).
    pub policy_vars: VarMap,
    policy: Policy,
    critic_vars: [VarMap; 2],
    critics: [Critic; 2],
    target_vars: [VarMap; 2],
    targets: [Critic; 2],
    /// The centralized value head of an on-policy run (`TrainConfig::ppo`):
    /// every escort's hidden state at a tick, joined, to `V(s)`.
    value: Option<policy::nn::Mlp>,
    value_vars: VarMap,
    /// The value head's target normalization (MAPPO's value
    /// normalization): the returns' running mean and mean square, averaged
    /// over the rounds so far, and the rounds counted.
    value_norm: [f64; 3],
    opt_actor: Adam,
    /// The critics' optimizer (and the value head's, in an on-policy run;
    /// the mixer's, in a QMIX run).
    opt_critic: Adam,
    /// The mixer and target networks of a value-based run (`TrainConfig::qmix`).
    qmix: Option<qmix::Qmix>,
    updates: u64,
    seed: u64,
}

/// The losses of one batch, before any step (for [`Learner::update`] and tests).
pub struct Losses {
    /// Both critics' TD loss.
    pub critic: Tensor,
    /// What the actor minimizes: the policy loss plus the weighted cloning term.
    pub actor: Tensor,
    /// The entropy-regularized policy loss.
    pub sac: Tensor,
    /// The behaviour-cloning loss, if the batch has labelled ticks.
    pub bc: Option<Tensor>,
    /// `min_k Q_k(s, a~pi)` per tick.
    pub q_policy: Tensor,
    /// Joint log-probability per tick.
    pub log_prob: Tensor,
}

/// `name -> Var` of a var map, sorted by name.
fn named_vars(vm: &VarMap) -> Vec<(String, Var)> {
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

impl Learner {
    /// Fresh networks for swarms of `escorts` escorts; policy weights from
    /// `init` (seeded initialization or a parent checkpoint's).
    pub fn new(
        cfg: &TrainConfig,
        escorts: usize,
        init: &VarMap,
        normalization: Normalization,
        seed: u64,
    ) -> anyhow::Result<Self> {
        cfg.validate()?;
        let device = Device::Cpu;
        let policy_vars = VarMap::new();
        let policy = Policy::with_kernels(
            &cfg.model,
            VarBuilder::from_varmap(&policy_vars, DType::F32, &device),
            Kernels::Composed,
        )?
        .with_normalization(normalization)?;
        copy_vars(init, &policy_vars)?;
        let build = |vm: &VarMap| {
            Critic::new(
                &cfg.critic,
                cfg.activation(),
                cfg.model.actor.d_model,
                escorts,
                VarBuilder::from_varmap(vm, DType::F32, &device),
            )
        };
        let critic_vars = [VarMap::new(), VarMap::new()];
        let critics = [build(&critic_vars[0])?, build(&critic_vars[1])?];
        let target_vars = [VarMap::new(), VarMap::new()];
        let targets = [build(&target_vars[0])?, build(&target_vars[1])?];
        for k in 0..2 {
            copy_vars(&critic_vars[k], &target_vars[k])?;
        }
        let (meta, actor): (Vec<_>, Vec<_>) = named_vars(&policy_vars)
            .into_iter()
            .partition(|(n, _)| is_meta(n));
        let opt_actor = Adam::new(vec![
            (cfg.algorithm.lr_actor, actor),
            (cfg.algorithm.lr_meta, meta),
        ])?;
        let value_vars = VarMap::new();
        let value = cfg
            .ppo
            .as_ref()
            .map(|p| {
                policy::nn::Mlp::new(
                    escorts * cfg.model.actor.d_model,
                    p.value_hidden,
                    1,
                    cfg.activation(),
                    VarBuilder::from_varmap(&value_vars, DType::F32, &device),
                    Kernels::Composed,
                )
            })
            .transpose()?;
        let qmix = cfg
            .qmix
            .as_ref()
            .map(|q| qmix::Qmix::new(cfg, q, escorts, &policy, &policy_vars))
            .transpose()?;
        let critic_params: Vec<(String, Var)> = (0..2)
            .flat_map(|k| {
                named_vars(&critic_vars[k])
                    .into_iter()
                    .map(move |(n, v)| (format!("critic{k}.{n}"), v))
            })
            .chain(
                named_vars(&value_vars)
                    .into_iter()
                    .map(|(n, v)| (format!("value.{n}"), v)),
            )
            .chain(qmix.iter().flat_map(|q| {
                named_vars(&q.mixer_vars)
                    .into_iter()
                    .map(|(n, v)| (format!("mixer.{n}"), v))
            }))
            .collect();
        let opt_critic = Adam::new(vec![(cfg.algorithm.lr_critic, critic_params)])?;
        Ok(Self {
            cfg: cfg.clone(),
            escorts,
            device,
            policy_vars,
            policy,
            critic_vars,
            critics,
            target_vars,
            targets,
            value,
            value_vars,
            value_norm: [0.0; 3],
            opt_actor,
            opt_critic,
            qmix,
            updates: 0,
            seed,
        })
    }

    /// Scales the actor's (and the opponent encoder's) learning rates by
    /// `factor` from the next update on; 1 restores the configured rates.
    pub fn set_actor_lr_scale(&mut self, factor: f64) {
        self.opt_actor.set_lr_scale(factor);
    }

    /// Updates taken.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The training configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Escorts per swarm.
    pub fn escorts(&self) -> usize {
        self.escorts
    }

    /// The training-side policy (composed kernels, live weights).
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// The critics (online) and their variables, for tests.
    pub fn critics(&self) -> (&[Critic; 2], &[VarMap; 2]) {
        (&self.critics, &self.critic_vars)
    }

    /// The target critics' variables, for tests.
    pub fn target_vars(&self) -> &[VarMap; 2] {
        &self.target_vars
    }

    /// An inference copy of the current policy (fused kernels, its own
    /// instance, so caches built with older weights are rebuilt).
    pub fn snapshot(&self) -> anyhow::Result<Policy> {
        let tensors: HashMap<String, Tensor> = named_vars(&self.policy_vars)
            .into_iter()
            .map(|(n, v)| Ok((n, v.as_tensor().copy()?)))
            .collect::<candle_core::Result<_>>()?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &self.device);
        Ok(Policy::new(&self.cfg.model, vb)?
            .with_normalization(self.policy.normalization().clone())?)
    }

    /// The behaviour-cloning weight at the current update (after pretraining).
    pub fn bc_weight(&self, rl_updates: u64) -> f64 {
        let a = &self.cfg.algorithm;
        let f = (rl_updates as f64 / a.bc_decay_updates.max(1) as f64).min(1.0);
        a.bc_weight + (a.bc_floor - a.bc_weight) * f
    }

    /// The kind of the actor-critic update after `rl_updates` of them: the
    /// critics alone for the first `critic_warmup_updates`, then both, the
    /// cloning weight decaying from the end of the warm-up.
    pub fn rl_step(&self, rl_updates: u64) -> Step {
        let warmup = self.cfg.algorithm.critic_warmup_updates;
        if rl_updates < warmup {
            Step::Critic
        } else {
            Step::ActorCritic {
                bc_weight: self.bc_weight(rl_updates - warmup),
            }
        }
    }

    /// One update on `batch`, of the kind `step` says.
    pub fn update(&mut self, batch: &Batch<'_>, step: Step) -> anyhow::Result<UpdateStats> {
        if self.qmix.is_some() {
            anyhow::ensure!(step != Step::Clone, "a QMIX run does not clone");
            return self.qmix_update(batch);
        }
        let bc_weight = match step {
            Step::Clone => return self.clone_update(batch),
            Step::Critic => 0.0,
            Step::ActorCritic { bc_weight } => bc_weight,
        };
        let a = self.cfg.algorithm.clone();
        let l = self.losses(batch, bc_weight)?;
        let critic_grads = l.critic.backward()?;
        let norms_c = self.opt_critic.step(&critic_grads, a.grad_clip)?;
        let norms_a = match step {
            Step::Critic => vec![0.0; 2],
            _ => {
                let actor_grads = l.actor.backward()?;
                self.opt_actor.step(&actor_grads, a.grad_clip)?
            }
        };
        self.polyak(a.tau)?;
        self.updates += 1;
        let scalar = |x: &Tensor| -> anyhow::Result<f64> { Ok(f64::from(x.to_scalar::<f32>()?)) };
        Ok(UpdateStats {
            critic_loss: scalar(&l.critic)?,
            actor_loss: scalar(&l.sac)?,
            bc_loss: l.bc.as_ref().map(scalar).transpose()?.unwrap_or(0.0),
            q_policy: scalar(&masked_mean(&l.q_policy, &batch.loss_mask, batch.count)?)?,
            log_prob: scalar(&masked_mean(&l.log_prob, &batch.loss_mask, batch.count)?)?,
            grad_norms: [norms_a[0], norms_a[1], norms_c[0]],
        })
    }

    /// One behaviour-cloning update of the actor alone: the actor's
    /// sequence forward and [`cloning_loss`], no critic work (a few times
    /// cheaper than an actor-critic update; the critics start learning with RL).
    fn clone_update(&mut self, batch: &Batch<'_>) -> anyhow::Result<UpdateStats> {
        let a = self.cfg.algorithm.clone();
        let out = self
            .policy
            .forward_sequences(&batch.ticks, Pass::Training)?;
        let mean = out.head.narrow(D::Minus1, 0, 2)?;
        let log_std = out.head.narrow(D::Minus1, 2, 2)?.clamp(-5.0, 1.0)?;
        let bc = cloning_loss(&mean, &log_std, batch, self.escorts)?
            .ok_or_else(|| anyhow::anyhow!("a cloning batch without labelled ticks"))?;
        let grads = bc.backward()?;
        let norms = self.opt_actor.step(&grads, a.grad_clip)?;
        self.updates += 1;
        Ok(UpdateStats {
            bc_loss: f64::from(bc.to_scalar::<f32>()?),
            grad_norms: [norms[0], norms[1], 0.0],
            ..UpdateStats::default()
        })
    }

    /// The actor-critic losses of `batch` at the current weights (see
    /// [`Learner::update`]; cloning alone is `Learner::clone_update`).
    /// The exploration noise is a function of the run's seed and the update
    /// count, so a resumed run takes the same steps as an uninterrupted one.
    pub fn losses(&self, batch: &Batch<'_>, bc_weight: f64) -> anyhow::Result<Losses> {
        let a = self.cfg.algorithm.clone();
        let mut rng =
            StdRng::seed_from_u64(self.seed ^ self.updates.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let e = self.escorts;
        let out = self
            .policy
            .forward_sequences(&batch.ticks, Pass::Training)?;
        let (b, _, t, _) = out.head.dims4()?;
        let mean = out.head.narrow(D::Minus1, 0, 2)?;
        let log_std = out.head.narrow(D::Minus1, 2, 2)?.clamp(-5.0, 1.0)?;
        // Exploration noise from the learner's seeded generator (candle's
        // own is not seedable per run), so a run is reproducible.
        // A deterministic actor (MADDPG) acts at its mean: no noise.
        let noise: Vec<f32> = if a.deterministic_noise.is_some() {
            vec![0.0; mean.elem_count()]
        } else {
            (0..mean.elem_count())
                .map(|_| rng.sample(rand_distr::StandardNormal))
                .collect()
        };
        let eps = Tensor::from_vec(noise, mean.shape(), &self.device)?;
        let u = (&mean + (log_std.exp()? * &eps)?)?;
        let act = u.tanh()?; // [B, E, T, 2]
        let squash = (act.sqr()?.neg()? + (1.0 + 1e-6))?.log()?.sum(D::Minus1)?;
        let log_prob = (gaussian_log_prob(&eps, &log_std)? - squash)?.sum(1)?; // [B, T]
        let joint = act.transpose(1, 2)?.contiguous()?.reshape((b, t, 2 * e))?;

        let hidden = out.hidden.detach();
        let attackers = batch.attackers(self.policy.normalization(), &self.device)?;
        let valid = &out.valid;

        // Targets: the next tick's soft value under the target critics.
        let y = {
            let joint_d = joint.detach();
            let mut q_next: Option<Tensor> = None;
            for target in &self.targets {
                let s = target.state(&hidden, &attackers, valid)?.detach();
                let q = target.q(&s, &joint_d)?.detach();
                q_next = Some(match q_next {
                    None => q,
                    Some(p) => p.minimum(&q)?,
                });
            }
            let v = (q_next.expect("two targets") - (log_prob.detach() * a.entropy)?)?;
            let v_next = next_tick(&v)?;
            // r + w (gamma phi(s') - phi(s)); phi(s') is 0 past a terminal step.
            let shaping =
                (((&batch.potential_next * a.gamma)? - &batch.potential)? * a.threat_shaping)?;
            let reward = ((&batch.rewards + shaping)? * a.reward_scale)?;
            (reward + ((v_next * &batch.not_done)? * a.gamma)?)?.detach()
        };

        // Critics.
        let mut critic_loss = Tensor::zeros((), DType::F32, &self.device)?;
        let mut states = Vec::with_capacity(2);
        for critic in &self.critics {
            let s = critic.state(&hidden, &attackers, valid)?;
            let q = critic.q(&s, &batch.actions)?;
            critic_loss =
                (critic_loss + masked_mean(&(q - &y)?.sqr()?, &batch.loss_mask, batch.count)?)?;
            states.push(s);
        }

        // Actor.
        let q_pi = {
            let q0 = self.critics[0].q(&states[0].detach(), &joint)?;
            let q1 = self.critics[1].q(&states[1].detach(), &joint)?;
            q0.minimum(&q1)?
        };
        let sac = masked_mean(
            &((&log_prob * a.entropy)? - &q_pi)?,
            &batch.loss_mask,
            batch.count,
        )?;
        let bc = cloning_loss(&mean, &log_std, batch, e)?;
        let mut actor_loss = match &bc {
            Some(bc) => (&sac + (bc * bc_weight)?)?,
            None => sac.clone(),
        };
        if a.action_l2 > 0.0 {
            let penalty = masked_mean(
                &mean.sqr()?.sum(D::Minus1)?.mean(1)?,
                &batch.loss_mask,
                batch.count,
            )?;
            actor_loss = (actor_loss + (penalty * a.action_l2)?)?;
        }

        Ok(Losses {
            critic: critic_loss,
            actor: actor_loss,
            sac,
            bc,
            q_policy: q_pi,
            log_prob,
        })
    }

    /// `target = (1 - tau) target + tau online` for both critics.
    pub fn polyak(&self, tau: f64) -> candle_core::Result<()> {
        for k in 0..2 {
            let online: HashMap<String, Var> =
                named_vars(&self.critic_vars[k]).into_iter().collect();
            for (name, target) in named_vars(&self.target_vars[k]) {
                let src = &online[&name];
                let mixed = ((target.as_tensor() * (1.0 - tau))? + (src.as_tensor() * tau)?)?;
                target.set(&mixed)?;
            }
        }
        Ok(())
    }

    /// The trainer state that is not in the policy weights: critics, target
    /// critics, the value head (an on-policy run) and both optimizers'
    /// moments, as named tensors.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (n, v) in named_vars(&self.value_vars) {
            out.insert(format!("value.{n}"), v.as_tensor().clone());
        }
        if self.value.is_some() {
            // f64, so a resumed run normalizes as an uninterrupted one would.
            let norm = Tensor::from_vec(self.value_norm.to_vec(), 3, &self.device)
                .expect("three values make a tensor of shape 3");
            out.insert("value_norm".into(), norm);
        }
        for k in 0..2 {
            for (prefix, vm) in [
                ("critic", &self.critic_vars[k]),
                ("target", &self.target_vars[k]),
            ] {
                for (n, v) in named_vars(vm) {
                    out.insert(format!("{prefix}{k}.{n}"), v.as_tensor().clone());
                }
            }
        }
        for (prefix, vm) in self.qmix.iter().flat_map(qmix::Qmix::saved) {
            for (n, v) in named_vars(vm) {
                out.insert(format!("{prefix}.{n}"), v.as_tensor().clone());
            }
        }
        for (prefix, opt) in [
            ("adam_actor", &self.opt_actor),
            ("adam_critic", &self.opt_critic),
        ] {
            for (n, t) in opt.state() {
                out.insert(format!("{prefix}.{n}"), t);
            }
        }
        out
    }

    /// Optimizer steps per optimizer (actor, critic).
    pub fn optimizer_steps(&self) -> (u64, u64) {
        (self.opt_actor.steps(), self.opt_critic.steps())
    }

    /// Restores what [`Learner::state_tensors`] saved, plus counters.
    pub fn restore(
        &mut self,
        state: &HashMap<String, Tensor>,
        updates: u64,
        optimizer_steps: (u64, u64),
    ) -> anyhow::Result<()> {
        for k in 0..2 {
            for (prefix, vm) in [
                ("critic", &self.critic_vars[k]),
                ("target", &self.target_vars[k]),
            ] {
                restore_vars(state, &format!("{prefix}{k}"), vm)?;
            }
        }
        restore_vars(state, "value", &self.value_vars)?;
        for (prefix, vm) in self.qmix.iter().flat_map(qmix::Qmix::saved) {
            restore_vars(state, prefix, vm)?;
        }
        if self.value.is_some() {
            let t = state
                .get("value_norm")
                .ok_or_else(|| anyhow::anyhow!("trainer state lacks value_norm"))?;
            let v = t.to_dtype(DType::F64)?.to_vec1::<f64>()?;
            self.value_norm = v
                .try_into()
                .map_err(|_| anyhow::anyhow!("trainer state value_norm has the wrong shape"))?;
        }
        let sub = |prefix: &str| -> HashMap<String, Tensor> {
            state
                .iter()
                .filter_map(|(k, v)| {
                    k.strip_prefix(prefix)
                        .and_then(|r| r.strip_prefix('.'))
                        .map(|r| (r.to_string(), v.clone()))
                })
                .collect()
        };
        self.opt_actor
            .restore(&sub("adam_actor"), optimizer_steps.0)?;
        self.opt_critic
            .restore(&sub("adam_critic"), optimizer_steps.1)?;
        self.updates = updates;
        Ok(())
    }

    /// Loads policy weights from a safetensors file into the live variables.
    pub fn load_policy_weights(&mut self, path: &Path) -> anyhow::Result<()> {
        let tensors = candle_core::safetensors::load(path, &self.device)?;
        for (name, var) in named_vars(&self.policy_vars) {
            let t = tensors
                .get(&name)
                .ok_or_else(|| anyhow::anyhow!("{} lacks {name}", path.display()))?;
            var.set(t)?;
        }
        Ok(())
    }
}
