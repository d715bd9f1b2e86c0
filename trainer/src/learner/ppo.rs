//! The on-policy method of the MAPPO baseline ([`crate::config::PpoConfig`]):
//! [`Ppo`], its centralized value head and the head's optimizer, learning
//! from one [`Method::round`] of freshly collected episodes at a time.
//!
//! 1. The round's episodes are cut into segments of `segment` loss ticks
//!    (each tick in exactly one segment, with the actor's burn-in before).
//! 2. One pass of the policy as it collected them gives, at every tick, the
//!    log-probability of each escort's executed action (the Gaussian before
//!    the tanh squash, at `atanh` of the action: the squash's Jacobian is
//!    the same for old and new policy and leaves the ratio alone) and the
//!    value `V(s)` of the centralized head.
//! 3. GAE (Schulman et al. 2016) on the team reward (with the run's
//!    shaped reward, [`Shaping::episode`]), per episode, `V = 0` past its terminal tick; advantages normalized over the round; the
//!    returns `A + V` are the value targets.
//! 4. `epochs` passes over the segments in shuffled minibatches, each one
//!    step of `-L_clip + c_v (V - R)^2 - c_e H`, the clipped surrogate
//!    averaged over escorts (every escort shares the team's advantage, as
//!    MAPPO does with a shared reward).

use std::collections::HashMap;

use candle_core::{DType, Tensor, D};
use candle_nn::VarMap;
use policy::nn::{Kernels, Mlp, Pass};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use super::actor::Actor;
use super::{
    gaussian_log_prob, masked_mean, named_vars, Batch, Experience, Method, RoundStats, Shaping,
    Step, UpdateStats,
};
use crate::adam::Adam;
use crate::config::{PpoConfig, TrainConfig};
use crate::replay::{Replay, Segment};

/// Executed actions are clipped to this before `atanh` (a sampled action
/// can round to the bound in `f32`).
const ACTION_CLIP: f64 = 0.99999;

/// Per-episode quantities of a round, indexed by transition.
struct Targets {
    /// `[n * E]`: log-probability of escort `e`'s action at transition `j` at `j * E + e`.
    old_log_prob: Vec<Vec<f32>>,
    /// `[n]` normalized advantages.
    advantage: Vec<Vec<f32>>,
    /// `[n]` value targets, standardized by the value normalization.
    returns: Vec<Vec<f32>>,
}

/// Gaussian log-density per escort and tick, `[B, E, T]`, of the executed
/// actions `[B, T, 2E]` before the squash.
fn action_log_prob(
    mean: &Tensor,
    log_std: &Tensor,
    actions: &Tensor,
    escorts: usize,
) -> candle_core::Result<Tensor> {
    let (b, _, t, _) = mean.dims4()?;
    let a = actions
        .reshape((b, t, escorts, 2))?
        .transpose(1, 2)?
        .contiguous()?
        .clamp(-ACTION_CLIP, ACTION_CLIP)?;
    let u = (((&a + 1.0)?.log()? - (a.neg()? + 1.0)?.log()?)? * 0.5)?;
    let z = ((u - mean)? * log_std.neg()?.exp()?)?;
    gaussian_log_prob(&z, log_std)
}

/// GAE advantages (before normalizing) and returns of one episode:
/// `rewards[j]` of transition `j`, `values[j]` of tick `j` (`n + 1` of
/// them), `terminal`: no value past the last tick.
pub(crate) fn gae(
    rewards: &[f32],
    values: &[f32],
    terminal: bool,
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    let mut adv = vec![0f32; n];
    let mut next_adv = 0f64;
    for j in (0..n).rev() {
        let last = j + 1 == n;
        let v_next = if last && terminal {
            0.0
        } else {
            f64::from(values[j + 1])
        };
        let delta = f64::from(rewards[j]) + gamma * v_next - f64::from(values[j]);
        let carry = if last { 0.0 } else { next_adv };
        next_adv = delta + gamma * lambda * carry;
        adv[j] = next_adv as f32;
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// The log-density, per escort and tick `[B, E, T]`, of the actions
/// `batch` holds under `actor`'s current policy (before the squash, as
/// PPO's ratio reads it).
pub fn action_log_probs(actor: &Actor, batch: &Batch<'_>) -> anyhow::Result<Tensor> {
    let out = actor
        .policy()
        .forward_sequences(&batch.ticks, Pass::Inference)?;
    let mean = out.head.narrow(D::Minus1, 0, 2)?;
    let log_std = out.head.narrow(D::Minus1, 2, 2)?.clamp(-5.0, 1.0)?;
    Ok(action_log_prob(
        &mean,
        &log_std,
        &batch.actions,
        actor.escorts(),
    )?)
}

/// MAPPO's centralized value head (every escort's hidden state at a tick,
/// joined, to `V(s)`), its target normalization and its optimizer.
pub struct Ppo {
    cfg: TrainConfig,
    ppo: PpoConfig,
    value_vars: VarMap,
    value: Mlp,
    /// The value head's target normalization (MAPPO's value
    /// normalization): the returns' running mean and mean square, averaged
    /// over the rounds so far, and the rounds counted.
    value_norm: [f64; 3],
    opt: Adam,
}

impl Ppo {
    /// A fresh value head (seeded by `seed`) over `actor`'s hidden states.
    pub fn new(
        cfg: &TrainConfig,
        ppo: &PpoConfig,
        actor: &Actor,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let value_vars = VarMap::new();
        let value = Mlp::new(
            actor.escorts() * cfg.model.actor.d_model,
            ppo.value_hidden,
            1,
            cfg.activation(),
            crate::init::var_builder(&value_vars, seed, "value", actor.device()),
            Kernels::Composed,
        )?;
        let params = named_vars(&value_vars)
            .into_iter()
            .map(|(n, v)| (format!("value.{n}"), v))
            .collect();
        let opt = Adam::new(vec![(cfg.algorithm.lr_critic, params)])?;
        Ok(Self {
            cfg: cfg.clone(),
            ppo: ppo.clone(),
            value_vars,
            value,
            value_norm: [0.0; 3],
            opt,
        })
    }

    /// The returns' running mean and deviation (0 and 1 before any round).
    fn value_scale(&self) -> (f64, f64) {
        let [sum, sum_sq, rounds] = self.value_norm;
        if rounds < 1.0 {
            return (0.0, 1.0);
        }
        let mean = sum / rounds;
        let var = (sum_sq / rounds - mean * mean).max(0.0);
        (mean, var.sqrt().max(1e-4))
    }

    /// The policy's head (mean, clamped log deviation) and the value head's
    /// `V` `[B, T]` over `batch`.
    fn policy_and_value(
        &self,
        actor: &Actor,
        batch: &Batch<'_>,
        pass: Pass,
    ) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
        let out = actor.policy().forward_sequences(&batch.ticks, pass)?;
        let mean = out.head.narrow(D::Minus1, 0, 2)?;
        let log_std = out.head.narrow(D::Minus1, 2, 2)?.clamp(-5.0, 1.0)?;
        let (b, e, t, d) = out.hidden.dims4()?;
        let joined = out
            .hidden
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, t, e * d))?;
        let v = self.value.forward(&joined)?.squeeze(D::Minus1)?;
        Ok((mean, log_std, v))
    }

    /// One round of PPO on `replay` (the round's episodes, collected by
    /// `actor`'s current weights), minibatches shuffled by `rng`.
    fn ppo_round(
        &mut self,
        actor: &mut Actor,
        replay: &Replay,
        rng: &mut StdRng,
    ) -> anyhow::Result<RoundStats> {
        let p = self.ppo.clone();
        let (gamma, e) = (self.cfg.algorithm.gamma, actor.escorts());
        let burn_in = self.cfg.burn_in();
        let mut segments = Vec::new();
        for i in 0..replay.len() {
            let n = replay.episode(i).transitions();
            for lo in (0..n).step_by(p.segment) {
                segments.push(Segment {
                    episode: i,
                    start: lo.saturating_sub(burn_in),
                    lo,
                    end: (lo + p.segment).min(n),
                });
            }
        }
        anyhow::ensure!(!segments.is_empty(), "a PPO round without transitions");

        // The collecting policy's log-probabilities and values.
        let mut old_log_prob: Vec<Vec<f32>> = (0..replay.len())
            .map(|i| vec![0.0; replay.episode(i).transitions() * e])
            .collect();
        let mut values: Vec<Vec<f32>> = (0..replay.len())
            .map(|i| vec![0.0; replay.episode(i).transitions() + 1])
            .collect();
        let (v_mean, v_std) = self.value_scale();
        for chunk in segments.chunks(p.minibatch_segments) {
            let batch = Batch::new(replay, chunk, actor.device())?;
            let (mean, log_std, v) = self.policy_and_value(actor, &batch, Pass::Inference)?;
            let lp = action_log_prob(&mean, &log_std, &batch.actions, e)?.to_vec3::<f32>()?;
            let v: Vec<Vec<f32>> = v
                .to_vec2::<f32>()?
                .into_iter()
                .map(|row| {
                    row.into_iter()
                        .map(|x| (f64::from(x) * v_std + v_mean) as f32)
                        .collect()
                })
                .collect();
            let t = v.first().map_or(0, Vec::len);
            for (row, s) in chunk.iter().enumerate() {
                for j in s.lo..s.end {
                    let at = s.position(t, j);
                    for k in 0..e {
                        old_log_prob[s.episode][j * e + k] = lp[row][k][at];
                    }
                }
                for j in s.lo..=s.end {
                    values[s.episode][j] = v[row][s.position(t, j)];
                }
            }
        }
        let (mut advantage, mut returns) = (Vec::new(), Vec::new());
        let shaping = Shaping::of(&self.cfg.algorithm);
        for (i, v) in values.iter().enumerate() {
            let ep = replay.episode(i);
            let rewards = shaping.episode(ep);
            let (a, r) = gae(&rewards, v, ep.terminal, gamma, p.gae_lambda);
            advantage.push(a);
            returns.push(r);
        }
        let all: Vec<f64> = advantage.iter().flatten().map(|&a| f64::from(a)).collect();
        let mean_a = all.iter().sum::<f64>() / all.len() as f64;
        let std_a =
            (all.iter().map(|a| (a - mean_a).powi(2)).sum::<f64>() / all.len() as f64).sqrt();
        for a in advantage.iter_mut().flatten() {
            *a = ((f64::from(*a) - mean_a) / (std_a + 1e-8)) as f32;
        }
        // The value normalization takes this round's returns, then
        // standardizes them as the value head's targets.
        let flat: Vec<f64> = returns.iter().flatten().map(|&r| f64::from(r)).collect();
        let n = flat.len() as f64;
        self.value_norm[0] += flat.iter().sum::<f64>() / n;
        self.value_norm[1] += flat.iter().map(|r| r * r).sum::<f64>() / n;
        self.value_norm[2] += 1.0;
        let (v_mean, v_std) = self.value_scale();
        for r in returns.iter_mut().flatten() {
            *r = ((f64::from(*r) - v_mean) / v_std) as f32;
        }
        let targets = Targets {
            old_log_prob,
            advantage,
            returns,
        };

        let mut stats = RoundStats {
            transitions: all.len() as u64,
            advantage_std: std_a,
            ..RoundStats::default()
        };
        for _ in 0..p.epochs {
            segments.shuffle(rng);
            for chunk in segments.chunks(p.minibatch_segments) {
                let s = self.ppo_update(actor, replay, chunk, &targets)?;
                stats.updates += 1;
                stats.policy_loss += s[0];
                stats.value_loss += s[1];
                stats.entropy += s[2];
                stats.approx_kl += s[3];
                stats.clip_fraction += s[4];
            }
        }
        let k = stats.updates.max(1) as f64;
        for x in [
            &mut stats.policy_loss,
            &mut stats.value_loss,
            &mut stats.entropy,
            &mut stats.approx_kl,
            &mut stats.clip_fraction,
        ] {
            *x /= k;
        }
        Ok(stats)
    }

    /// One minibatch step; returns policy loss, value loss, entropy,
    /// approximate KL and clip fraction.
    fn ppo_update(
        &mut self,
        actor: &mut Actor,
        replay: &Replay,
        segments: &[Segment],
        targets: &Targets,
    ) -> anyhow::Result<[f64; 5]> {
        let p = &self.ppo;
        let (clip, e, device) = (p.clip, actor.escorts(), actor.device().clone());
        let batch = Batch::new(replay, segments, &device)?;
        let (b, t) = batch.loss_mask.dims2()?;
        let mut old = vec![0f32; b * e * t];
        let mut adv = vec![0f32; b * t];
        let mut ret = vec![0f32; b * t];
        for (row, s) in segments.iter().enumerate() {
            for j in s.lo..s.end {
                let at = s.position(t, j);
                for k in 0..e {
                    old[(row * e + k) * t + at] = targets.old_log_prob[s.episode][j * e + k];
                }
                adv[row * t + at] = targets.advantage[s.episode][j];
                ret[row * t + at] = targets.returns[s.episode][j];
            }
        }
        let old = Tensor::from_vec(old, (b, e, t), &device)?;
        let adv = Tensor::from_vec(adv, (b, t), &device)?;
        let ret = Tensor::from_vec(ret, (b, t), &device)?;

        let (mean, log_std, v) = self.policy_and_value(actor, &batch, Pass::Training)?;
        let lp = action_log_prob(&mean, &log_std, &batch.actions, e)?;
        // Clamped so a padded tick's ratio stays finite under its zero mask.
        let log_ratio = (&lp - &old)?.clamp(-20.0, 20.0)?;
        let ratio = log_ratio.exp()?;
        let adv_e = adv.unsqueeze(1)?.broadcast_as((b, e, t))?;
        let surrogate =
            (&ratio * &adv_e)?.minimum(&(ratio.clamp(1.0 - clip, 1.0 + clip)? * &adv_e)?)?;
        let policy_loss = masked_mean(&surrogate.mean(1)?.neg()?, &batch.loss_mask, batch.count)?;
        let value_loss = masked_mean(&(&v - &ret)?.sqr()?, &batch.loss_mask, batch.count)?;
        let half_log_2pi_e = 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln());
        let entropy_tick = log_std
            .affine(1.0, half_log_2pi_e)?
            .sum(D::Minus1)?
            .mean(1)?;
        let entropy = masked_mean(&entropy_tick, &batch.loss_mask, batch.count)?;
        let loss =
            ((&policy_loss + (&value_loss * p.value_coef)?)? - (&entropy * p.entropy_coef)?)?;
        let grads = loss.backward()?;
        let clip_norm = self.cfg.algorithm.grad_clip;
        actor.step(&grads, clip_norm)?;
        self.opt.step(&grads, clip_norm)?;
        actor.count_update();

        let kl = masked_mean(&log_ratio.neg()?.mean(1)?, &batch.loss_mask, batch.count)?;
        let outside = ((&ratio - 1.0)?.abs()?.gt(clip)?.to_dtype(DType::F32)?).mean(1)?;
        let clipped = masked_mean(&outside, &batch.loss_mask, batch.count)?;
        let scalar = |x: &Tensor| -> anyhow::Result<f64> { Ok(f64::from(x.to_scalar::<f32>()?)) };
        Ok([
            scalar(&policy_loss)?,
            scalar(&value_loss)?,
            scalar(&entropy)?,
            scalar(&kl)?,
            scalar(&clipped)?,
        ])
    }
}

impl Method for Ppo {
    fn experience(&self) -> Experience {
        Experience::Rounds {
            episodes: self.ppo.episodes_per_round,
        }
    }

    fn clones(&self) -> bool {
        false
    }

    fn update(
        &mut self,
        _actor: &mut Actor,
        _batch: &Batch<'_>,
        _step: Step,
    ) -> anyhow::Result<UpdateStats> {
        anyhow::bail!(
            "PPO learns from whole rounds of the current policy's episodes, not from replay batches"
        )
    }

    fn round(
        &mut self,
        actor: &mut Actor,
        round: &Replay,
        rng: &mut StdRng,
    ) -> anyhow::Result<RoundStats> {
        self.ppo_round(actor, round, rng)
    }

    fn networks(&self) -> Vec<(String, &VarMap)> {
        vec![("value".into(), &self.value_vars)]
    }

    fn optimizer(&self) -> Option<&Adam> {
        Some(&self.opt)
    }

    fn optimizer_mut(&mut self) -> Option<&mut Adam> {
        Some(&mut self.opt)
    }

    /// The value normalization, in f64, so a resumed run normalizes as an
    /// uninterrupted one would.
    fn save_more(&self, out: &mut HashMap<String, Tensor>) {
        let norm = Tensor::from_vec(self.value_norm.to_vec(), 3, &candle_core::Device::Cpu)
            .expect("three values make a tensor of shape 3");
        out.insert("value_norm".into(), norm);
    }

    fn restore_more(&mut self, state: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        let t = state
            .get("value_norm")
            .ok_or_else(|| anyhow::anyhow!("trainer state lacks value_norm"))?;
        let v = t.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        self.value_norm = v
            .try_into()
            .map_err(|_| anyhow::anyhow!("trainer state value_norm has the wrong shape"))?;
        Ok(())
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

#[cfg(test)]
mod tests {
    use super::gae;

    #[test]
    fn gae_matches_the_recursion_by_hand() {
        // gamma 0.5, lambda 0.5, values 1, 2, 3 and a terminal after two steps.
        let (adv, ret) = gae(&[1.0, 2.0], &[1.0, 2.0, 3.0], true, 0.5, 0.5);
        // delta_1 = 2 + 0 - 2 = 0; delta_0 = 1 + 0.5 * 2 - 1 = 1.
        // A_1 = 0; A_0 = 1 + 0.25 * 0 = 1.
        assert_eq!(adv, vec![1.0, 0.0]);
        assert_eq!(ret, vec![2.0, 2.0]);
        // Not terminal: the last tick's value is bootstrapped.
        let (adv, _) = gae(&[1.0, 2.0], &[1.0, 2.0, 3.0], false, 0.5, 0.5);
        // delta_1 = 2 + 1.5 - 2 = 1.5; A_0 = 1 + 0.25 * 1.5 = 1.375.
        assert_eq!(adv, vec![1.375, 1.5]);
        // lambda 1 is the discounted return minus the value.
        let (adv, _) = gae(&[1.0, 1.0, 1.0], &[0.0; 4], true, 0.9, 1.0);
        assert!((adv[0] - (1.0 + 0.9 + 0.81)).abs() < 1e-6, "{adv:?}");
    }
}
