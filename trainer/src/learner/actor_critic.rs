//! The entropy-regularized off-policy actor-critic (3.4.2, Algorithm 1)
//! that Adv-TransAC, GNN-AC and MADDPG share, and the only place critics
//! live: twin centralized critics score the joint action, targets follow
//! them by Polyak averaging.
//!
//! - critics: `y = r + gamma (1 - done) (min_k Q'_k(s', a') - lambda log pi(a'|s'))`,
//!   `a' ~ pi(s')`, squared error for both critics (double Q with the minimum
//!   of the twin targets); `r` is the batch's shaped reward
//!   ([`Batch::shaped_rewards`]);
//! - actor: minimize `lambda log pi(a|s) - min_k Q_k(s, a)` with the
//!   reparameterized `a ~ pi(s)` (the advantage `Q - V` up to the baseline
//!   `V`, which does not change the gradient), plus a behaviour-cloning term
//!   toward the scripted escort that decays over the first updates, on
//!   demonstrations and on DAgger-labelled policy episodes;
//! - targets follow the critics by Polyak averaging with `tau`.
//!
//! A deterministic actor (MADDPG, `method.deterministic_noise`) acts at
//! its mean with no entropy term; `method.action_l2` penalizes its
//! pre-squash means.

use std::collections::HashMap;

use candle_core::{DType, Tensor, Var, D};
use candle_nn::VarMap;
use rand::Rng;

use super::actor::Actor;
use super::{
    cloning_loss, copy_vars, gaussian_log_prob, masked_mean, named_vars, next_tick, Batch,
    Experience, Method, Step, UpdateStats,
};
use crate::adam::Adam;
use crate::config::{ActorCriticConfig, TrainConfig};
use crate::critic::Critic;
use policy::nn::Pass;

/// The losses of one batch, before any step (for [`ActorCritic::update`] and tests).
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

/// Twin critics, their targets and their optimizer.
pub struct ActorCritic {
    cfg: TrainConfig,
    ac: ActorCriticConfig,
    critic_vars: [VarMap; 2],
    critics: [Critic; 2],
    target_vars: [VarMap; 2],
    targets: [Critic; 2],
    opt: Adam,
}

impl ActorCritic {
    /// Fresh twin critics (seeded by `seed`) for `actor`'s swarms, the
    /// targets equal to them.
    pub fn new(
        cfg: &TrainConfig,
        ac: &ActorCriticConfig,
        actor: &Actor,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let device = actor.device();
        let build = |vm: &VarMap, network: &str| {
            Critic::new(
                &ac.critic,
                cfg.activation(),
                cfg.model.actor.d_model,
                actor.escorts(),
                crate::init::var_builder(vm, seed, network, device),
            )
        };
        let critic_vars = [VarMap::new(), VarMap::new()];
        let critics = [
            build(&critic_vars[0], "critic0")?,
            build(&critic_vars[1], "critic1")?,
        ];
        let target_vars = [VarMap::new(), VarMap::new()];
        let targets = [
            build(&target_vars[0], "target0")?,
            build(&target_vars[1], "target1")?,
        ];
        for k in 0..2 {
            copy_vars(&critic_vars[k], &target_vars[k])?;
        }
        let params: Vec<(String, Var)> = (0..2)
            .flat_map(|k| {
                named_vars(&critic_vars[k])
                    .into_iter()
                    .map(move |(n, v)| (format!("critic{k}.{n}"), v))
            })
            .collect();
        let opt = Adam::new(vec![(cfg.algorithm.lr_critic, params)])?;
        Ok(Self {
            cfg: cfg.clone(),
            ac: ac.clone(),
            critic_vars,
            critics,
            target_vars,
            targets,
            opt,
        })
    }

    /// The critics (online) and their variables, for tests.
    pub fn critics(&self) -> (&[Critic; 2], &[VarMap; 2]) {
        (&self.critics, &self.critic_vars)
    }

    /// The target critics' variables, for tests.
    pub fn target_vars(&self) -> &[VarMap; 2] {
        &self.target_vars
    }

    /// The behaviour-cloning weight after `rl_updates` actor updates.
    pub fn bc_weight(&self, rl_updates: u64) -> f64 {
        let a = &self.ac;
        let f = (rl_updates as f64 / a.bc_decay_updates.max(1) as f64).min(1.0);
        a.bc_weight + (a.bc_floor - a.bc_weight) * f
    }

    /// The actor-critic losses of `batch` at `actor`'s current weights,
    /// the cloning term weighted by `bc_weight`. The exploration noise is
    /// [`Actor::noise`]'s.
    pub fn losses(
        &self,
        actor: &Actor,
        batch: &Batch<'_>,
        bc_weight: f64,
    ) -> anyhow::Result<Losses> {
        let (a, ac) = (&self.cfg.algorithm, &self.ac);
        let mut rng = actor.noise();
        let (e, device) = (actor.escorts(), actor.device());
        let out = actor
            .policy()
            .forward_sequences(&batch.ticks, Pass::Training)?;
        let (b, _, t, _) = out.head.dims4()?;
        let mean = out.head.narrow(D::Minus1, 0, 2)?;
        let log_std = out.head.narrow(D::Minus1, 2, 2)?.clamp(-5.0, 1.0)?;
        // Exploration noise from the learner's seeded generator (candle's
        // own is not seedable per run), so a run is reproducible.
        // A deterministic actor (MADDPG) acts at its mean: no noise.
        let noise: Vec<f32> = if ac.deterministic_noise.is_some() {
            vec![0.0; mean.elem_count()]
        } else {
            (0..mean.elem_count())
                .map(|_| rng.sample(rand_distr::StandardNormal))
                .collect()
        };
        let eps = Tensor::from_vec(noise, mean.shape(), device)?;
        let u = (&mean + (log_std.exp()? * &eps)?)?;
        let act = u.tanh()?; // [B, E, T, 2]
        let squash = (act.sqr()?.neg()? + (1.0 + 1e-6))?.log()?.sum(D::Minus1)?;
        let log_prob = (gaussian_log_prob(&eps, &log_std)? - squash)?.sum(1)?; // [B, T]
        let joint = act.transpose(1, 2)?.contiguous()?.reshape((b, t, 2 * e))?;

        let hidden = out.hidden.detach();
        let attackers = batch.attackers(actor.policy().normalization(), device)?;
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
            let v = (q_next.expect("two targets") - (log_prob.detach() * ac.entropy)?)?;
            let v_next = next_tick(&v)?;
            (batch.shaped_rewards(a)? + ((v_next * &batch.not_done)? * a.gamma)?)?.detach()
        };

        // Critics.
        let mut critic_loss = Tensor::zeros((), DType::F32, device)?;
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
            &((&log_prob * ac.entropy)? - &q_pi)?,
            &batch.loss_mask,
            batch.count,
        )?;
        let bc = cloning_loss(&mean, &log_std, batch, e)?;
        let mut actor_loss = match &bc {
            Some(bc) => (&sac + (bc * bc_weight)?)?,
            None => sac.clone(),
        };
        if ac.action_l2 > 0.0 {
            let penalty = masked_mean(
                &mean.sqr()?.sum(D::Minus1)?.mean(1)?,
                &batch.loss_mask,
                batch.count,
            )?;
            actor_loss = (actor_loss + (penalty * ac.action_l2)?)?;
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
}

impl Method for ActorCritic {
    fn experience(&self) -> Experience {
        Experience::Replay
    }

    fn clones(&self) -> bool {
        true
    }

    /// The critics alone for the first `critic_warmup_updates`, then both,
    /// the cloning weight decaying from the end of the warm-up.
    fn step_at(&self, rl_updates: u64) -> Step {
        let warmup = self.ac.critic_warmup_updates;
        if rl_updates < warmup {
            Step::Critic
        } else {
            Step::Learn {
                bc_weight: self.bc_weight(rl_updates - warmup),
            }
        }
    }

    fn update(
        &mut self,
        actor: &mut Actor,
        batch: &Batch<'_>,
        step: Step,
    ) -> anyhow::Result<UpdateStats> {
        let bc_weight = match step {
            Step::Clone => return actor.clone_update(batch),
            Step::Critic => 0.0,
            Step::Learn { bc_weight } => bc_weight,
        };
        let (clip, tau) = (self.cfg.algorithm.grad_clip, self.ac.tau);
        let l = self.losses(actor, batch, bc_weight)?;
        let critic_grads = l.critic.backward()?;
        let norms_c = self.opt.step(&critic_grads, clip)?;
        let norms_a = match step {
            Step::Critic => vec![0.0; 2],
            _ => {
                let actor_grads = l.actor.backward()?;
                actor.step(&actor_grads, clip)?
            }
        };
        self.polyak(tau)?;
        actor.count_update();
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

    fn networks(&self) -> Vec<(String, &VarMap)> {
        (0..2)
            .flat_map(|k| {
                [
                    (format!("critic{k}"), &self.critic_vars[k]),
                    (format!("target{k}"), &self.target_vars[k]),
                ]
            })
            .collect()
    }

    fn optimizer(&self) -> Option<&Adam> {
        Some(&self.opt)
    }

    fn optimizer_mut(&mut self) -> Option<&mut Adam> {
        Some(&mut self.opt)
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}
