//! The value-based method of the QMIX baseline ([`crate::config::QmixConfig`],
//! Rashid et al. 2018): [`Qmix`], the mixer, the targets and the mixer's
//! optimizer, learning by one [`Method::update`] per replay batch of a run
//! whose policy has a discrete head.
//!
//! 1. The policy's sequence forward gives every escort's utilities
//!    `Q_e(o_e, .)` over the action grid at every tick of the sampled
//!    segments; `Q_e(o_e, a_e)` is read at the replayed action's grid index
//!    (a teacher's continuous action at its nearest grid point).
//! 2. The [`Mixer`] sums them into `Q_tot(s, a)`, its weights made
//!    non-negative by `abs` from the joint state `s`, so `Q_tot` is
//!    monotonic in every `Q_e` and each escort's greedy action is the joint
//!    greedy action (what lets the escorts act alone when served).
//! 3. Target `y = r + gamma (1 - done) Q_tot'(s', a*)`, `a*_e = argmax
//!    Q_e(o'_e, .)` of the online utilities, valued by the target utilities
//!    and target mixer (double Q); `r` is the batch's shaped reward
//!    ([`Batch::shaped_rewards`]), as every method's here.
//! 4. One Adam step of `(Q_tot - y)^2` on the utilities (the actor's
//!    groups) and the mixer (its own optimizer); the targets are copies,
//!    refreshed every `target_every` updates.

use candle_core::{Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use policy::nn::{Kernels, Linear, Mlp, Pass};
use policy::Policy;

use super::actor::Actor;
use super::{
    copy_vars, masked_mean, named_vars, next_tick, Batch, Experience, Method, Step, UpdateStats,
};
use crate::adam::Adam;
use crate::config::{QmixConfig, TrainConfig};

/// The mixing network: `Q_tot = elu(q W1(s) + b1(s)) W2(s) + V(s)`, with
/// `W1 = |hyper_w1(s)|` and `W2 = |hyper_w2(s)|` (two-layer hypernetworks),
/// `b1` linear in `s` and `V` a two-layer perceptron, as in QMIX.
pub struct Mixer {
    hyper_w1: Mlp,
    hyper_b1: Linear,
    hyper_w2: Mlp,
    value: Mlp,
    escorts: usize,
    embed: usize,
}

impl Mixer {
    /// A mixer over `escorts` utilities for a joint state of `state` features.
    pub fn new(
        cfg: &QmixConfig,
        activation: policy::config::Activation,
        state: usize,
        escorts: usize,
        vb: VarBuilder,
    ) -> anyhow::Result<Self> {
        let k = Kernels::Composed;
        let mlp = |out: usize, hidden: usize, name: &str| {
            Mlp::new(state, hidden, out, activation, vb.pp(name), k)
        };
        let m = cfg.mixing_embed;
        Ok(Self {
            hyper_w1: mlp(escorts * m, cfg.hyper_hidden, "hyper_w1")?,
            hyper_b1: Linear::new(state, m, vb.pp("hyper_b1"), k)?,
            hyper_w2: mlp(m, cfg.hyper_hidden, "hyper_w2")?,
            value: mlp(1, m, "value")?,
            escorts,
            embed: m,
        })
    }

    /// `q: [N, E]` utilities, `state: [N, S]` -> `Q_tot: [N]`.
    pub fn forward(&self, q: &Tensor, state: &Tensor) -> anyhow::Result<Tensor> {
        let n = q.dim(0)?;
        let (e, m) = (self.escorts, self.embed);
        let w1 = self.hyper_w1.forward(state)?.abs()?.reshape((n, e, m))?;
        let b1 = self.hyper_b1.forward(state)?.reshape((n, 1, m))?;
        let hidden = q
            .reshape((n, 1, e))?
            .matmul(&w1)?
            .broadcast_add(&b1)?
            .elu(1.0)?;
        let w2 = self.hyper_w2.forward(state)?.abs()?.reshape((n, m, 1))?;
        let v = self.value.forward(state)?.reshape((n, 1, 1))?;
        Ok(hidden.matmul(&w2)?.broadcast_add(&v)?.reshape(n)?)
    }
}

/// QMIX's networks besides the online utilities (the policy itself): the
/// mixer, the targets of both, and the mixer's optimizer.
pub struct Qmix {
    cfg: TrainConfig,
    qmix: QmixConfig,
    /// The mixer's variables (trained by the method's own optimizer).
    mixer_vars: VarMap,
    mixer: Mixer,
    target_mixer_vars: VarMap,
    target_mixer: Mixer,
    target_policy_vars: VarMap,
    target_policy: Policy,
    opt: Adam,
}

impl Qmix {
    /// Fresh mixers (seeded by `seed`) over `actor`'s escorts, and a target
    /// copy of its policy.
    pub fn new(
        cfg: &TrainConfig,
        q: &QmixConfig,
        actor: &Actor,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let device = actor.device();
        let escorts = actor.escorts();
        let state = escorts * cfg.model.actor.d_model;
        let build = |vm: &VarMap, network: &str| {
            Mixer::new(
                q,
                cfg.activation(),
                state,
                escorts,
                crate::init::var_builder(vm, seed, network, device),
            )
        };
        let (mixer_vars, target_mixer_vars) = (VarMap::new(), VarMap::new());
        let (mixer, target_mixer) = (
            build(&mixer_vars, "mixer")?,
            build(&target_mixer_vars, "target_mixer")?,
        );
        copy_vars(&mixer_vars, &target_mixer_vars)?;
        let target_policy_vars = VarMap::new();
        let target_policy = Policy::with_kernels(
            &cfg.model,
            VarBuilder::from_varmap(&target_policy_vars, candle_core::DType::F32, device),
            Kernels::Composed,
        )?
        .with_normalization(actor.policy().normalization().clone())?;
        copy_vars(actor.vars(), &target_policy_vars)?;
        let params = named_vars(&mixer_vars)
            .into_iter()
            .map(|(n, v)| (format!("mixer.{n}"), v))
            .collect();
        let opt = Adam::new(vec![(cfg.algorithm.lr_critic, params)])?;
        Ok(Self {
            cfg: cfg.clone(),
            qmix: q.clone(),
            mixer_vars,
            mixer,
            target_mixer_vars,
            target_mixer,
            target_policy_vars,
            target_policy,
            opt,
        })
    }

    /// Copies the online utilities and mixer into the targets.
    fn refresh_targets(&self, policy_vars: &VarMap) -> candle_core::Result<()> {
        copy_vars(policy_vars, &self.target_policy_vars)?;
        copy_vars(&self.mixer_vars, &self.target_mixer_vars)
    }
}

/// The grid index of every escort's replayed action, `[B, E, T, 1]`, from
/// `actions: [B, T, 2E]`.
fn grid_indices(
    actions: &Tensor,
    head: policy::config::ActionHead,
    escorts: usize,
) -> anyhow::Result<Tensor> {
    let (b, t, _) = actions.dims3()?;
    let a = actions.to_vec3::<f32>()?;
    let mut idx = Vec::with_capacity(b * escorts * t);
    for row in &a {
        for e in 0..escorts {
            for tick in row {
                let i = head
                    .grid_index(tick[2 * e], tick[2 * e + 1])
                    .ok_or_else(|| anyhow::anyhow!("QMIX needs a discrete action head"))?;
                idx.push(i as u32);
            }
        }
    }
    Ok(Tensor::from_vec(idx, (b, escorts, t, 1), actions.device())?)
}

/// The joint state of every tick, `[B * T, E * d]`, from the escorts'
/// hidden states `[B, E, T, d]` (detached: the state is the mixer's input,
/// not a path for the utilities' gradient).
fn joint_state(hidden: &Tensor) -> candle_core::Result<Tensor> {
    let (b, e, t, d) = hidden.dims4()?;
    hidden
        .detach()
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b * t, e * d))
}

/// `[B, E, T]` -> `[B * T, E]`.
fn per_tick(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, e, t) = x.dims3()?;
    x.transpose(1, 2)?.contiguous()?.reshape((b * t, e))
}

impl Qmix {
    /// The QMIX TD loss of `batch` at `actor`'s current weights and the
    /// mean `Q_tot` of the replayed actions on its loss ticks.
    pub fn loss(&self, actor: &Actor, batch: &Batch<'_>) -> anyhow::Result<(Tensor, Tensor)> {
        let a = &self.cfg.algorithm;
        let e = actor.escorts();
        let out = actor
            .policy()
            .forward_sequences(&batch.ticks, Pass::Training)?;
        let (b, _, t, _) = out.head.dims4()?;
        let idx = grid_indices(&batch.actions, self.cfg.model.action_head, e)?;
        let taken = out.head.gather(&idx, D::Minus1)?.squeeze(D::Minus1)?; // [B, E, T]
        let q_tot = self
            .mixer
            .forward(&per_tick(&taken)?, &joint_state(&out.hidden)?)?
            .reshape((b, t))?;
        let y = {
            let target = self
                .target_policy
                .forward_sequences(&batch.ticks, Pass::Inference)?;
            let greedy = out.head.detach().argmax_keepdim(D::Minus1)?; // [B, E, T, 1]
            let next = target.head.gather(&greedy, D::Minus1)?.squeeze(D::Minus1)?;
            let tot = self
                .target_mixer
                .forward(&per_tick(&next)?, &joint_state(&target.hidden)?)?
                .reshape((b, t))?;
            let v_next = next_tick(&tot)?;
            (batch.shaped_rewards(a)? + ((v_next * &batch.not_done)? * a.gamma)?)?.detach()
        };
        let loss = masked_mean(&(&q_tot - y)?.sqr()?, &batch.loss_mask, batch.count)?;
        let mean_q = masked_mean(&q_tot, &batch.loss_mask, batch.count)?;
        Ok((loss, mean_q))
    }
}

impl Method for Qmix {
    fn experience(&self) -> Experience {
        Experience::Replay
    }

    fn clones(&self) -> bool {
        false
    }

    /// One QMIX update on `batch` (every update of the run is one: no
    /// cloning, no critic warm-up, so `step` says nothing).
    fn update(
        &mut self,
        actor: &mut Actor,
        batch: &Batch<'_>,
        step: Step,
    ) -> anyhow::Result<UpdateStats> {
        anyhow::ensure!(step != Step::Clone, "a QMIX run does not clone");
        let clip = self.cfg.algorithm.grad_clip;
        let (loss, mean_q) = self.loss(actor, batch)?;
        let grads = loss.backward()?;
        let norms_a = actor.step(&grads, clip)?;
        let norms_c = self.opt.step(&grads, clip)?;
        actor.count_update();
        if actor.updates().is_multiple_of(self.qmix.target_every) {
            self.refresh_targets(actor.vars())?;
        }
        Ok(UpdateStats {
            critic_loss: f64::from(loss.to_scalar::<f32>()?),
            q_policy: f64::from(mean_q.to_scalar::<f32>()?),
            grad_norms: [norms_a[0], norms_a[1], norms_c[0]],
            ..UpdateStats::default()
        })
    }

    fn networks(&self) -> Vec<(String, &VarMap)> {
        vec![
            ("mixer".into(), &self.mixer_vars),
            ("target_mixer".into(), &self.target_mixer_vars),
            ("target_policy".into(), &self.target_policy_vars),
        ]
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    fn mixer(escorts: usize, state: usize) -> (VarMap, Mixer) {
        let vm = VarMap::new();
        let cfg = crate::config::TrainConfig::preset("qmix").unwrap();
        let m = Mixer::new(
            cfg.method.qmix().unwrap(),
            cfg.activation(),
            state,
            escorts,
            crate::init::var_builder(&vm, 1, "mixer", &Device::Cpu),
        )
        .unwrap();
        (vm, m)
    }

    /// QMIX's one structural promise: `Q_tot` never falls when one
    /// escort's utility rises, whatever the state.
    #[test]
    fn the_mixer_is_monotonic_in_every_escorts_utility() {
        let (_vm, m) = mixer(4, 12);
        let mut rng = StdRng::seed_from_u64(3);
        let n = 256;
        let draw = |rng: &mut StdRng, len: usize, scale: f32| -> Vec<f32> {
            (0..len)
                .map(|_| scale * rng.sample::<f32, _>(rand_distr::StandardNormal))
                .collect()
        };
        let state = Tensor::from_vec(draw(&mut rng, n * 12, 3.0), (n, 12), &Device::Cpu).unwrap();
        let q = draw(&mut rng, n * 4, 2.0);
        let base = m
            .forward(
                &Tensor::from_vec(q.clone(), (n, 4), &Device::Cpu).unwrap(),
                &state,
            )
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let mut moved = 0f32;
        for e in 0..4 {
            let mut up = q.clone();
            (0..n).for_each(|i| up[i * 4 + e] += 0.5);
            let higher = m
                .forward(&Tensor::from_vec(up, (n, 4), &Device::Cpu).unwrap(), &state)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for (h, b) in higher.iter().zip(&base) {
                assert!(h >= b, "escort {e}: {h} < {b}");
                moved = moved.max(h - b);
            }
        }
        assert!(moved > 1e-3, "the mixer ignores the utilities ({moved})");
    }

    #[test]
    fn replayed_actions_are_read_at_their_grid_index() {
        let head = policy::config::ActionHead::Discrete {
            thrust_levels: 3,
            rudder_levels: 5,
        };
        // One segment, two ticks, two escorts: (thrust, rudder) per escort.
        let actions = Tensor::from_vec(
            vec![1.0f32, -1.0, 0.0, 0.5, -1.0, 1.0, 0.9, 0.2],
            (1, 2, 4),
            &Device::Cpu,
        )
        .unwrap();
        let idx = grid_indices(&actions, head, 2).unwrap();
        assert_eq!(idx.dims(), &[1, 2, 2, 1]);
        let got: Vec<u32> = idx.flatten_all().unwrap().to_vec1().unwrap();
        // Escort 0 at ticks 0, 1; then escort 1 at ticks 0, 1.
        assert_eq!(got, vec![10, 4, 8, 12]);
    }
}
