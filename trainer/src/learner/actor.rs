//! The policy being trained, whatever the learning method: its variables
//! (what a checkpoint's `weights.safetensors` holds), the training-side
//! [`Policy`] built on them with composed kernels, the actor's Adam (two
//! groups: the fusion encoder, transformer and head at `lr_actor`; the
//! opponent encoder and hypernetwork at the meta-learning rate `lr_meta`),
//! the count of updates the run has taken, and behaviour cloning, the one
//! step that touches nothing but the actor (cloning pretraining and DAgger
//! rounds, before any method's own learning).

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use policy::encoding::Normalization;
use policy::nn::{Kernels, Pass};
use policy::Policy;
use rand::rngs::StdRng;
use rand::SeedableRng;

use super::{cloning_loss, copy_vars, is_meta, named_vars, Batch, UpdateStats};
use crate::adam::Adam;
use crate::config::TrainConfig;

/// The prefix of the actor's optimizer moments in a checkpoint's trainer state.
const ADAM: &str = "adam_actor";

/// The acting policy's parameters, their optimizer and the update count.
pub struct Actor {
    cfg: TrainConfig,
    escorts: usize,
    device: Device,
    vars: VarMap,
    policy: Policy,
    opt: Adam,
    updates: u64,
    seed: u64,
    proximal: Option<Proximal>,
}

/// FedProx's proximal term (Li et al. 2020): after every optimizer step the
/// weights are pulled towards `anchor` (the round's global weights) by
/// `lr * mu * (w - anchor)`, `lr` each group's current learning rate
/// ([`Adam::pull_towards`]), so that the moments a boat keeps between
/// rounds stay those of its own loss.
#[derive(Debug, Clone)]
pub struct Proximal {
    /// The term's weight.
    pub mu: f64,
    /// The weights the term pulls towards, by variable name.
    pub anchor: HashMap<String, Tensor>,
}

impl Actor {
    /// The policy of `cfg.model` for swarms of `escorts`, its weights
    /// copied from `init` (seeded or a parent checkpoint's).
    pub fn new(
        cfg: &TrainConfig,
        escorts: usize,
        init: &VarMap,
        normalization: Normalization,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let device = Device::Cpu;
        let vars = VarMap::new();
        let policy = Policy::with_kernels(
            &cfg.model,
            VarBuilder::from_varmap(&vars, DType::F32, &device),
            Kernels::Composed,
        )?
        .with_normalization(normalization)?;
        copy_vars(init, &vars)?;
        let (meta, actor): (Vec<_>, Vec<_>) =
            named_vars(&vars).into_iter().partition(|(n, _)| is_meta(n));
        let opt = Adam::new(vec![
            (cfg.algorithm.lr_actor, actor),
            (cfg.algorithm.lr_meta, meta),
        ])?;
        Ok(Self {
            cfg: cfg.clone(),
            escorts,
            device,
            vars,
            policy,
            opt,
            updates: 0,
            seed,
            proximal: None,
        })
    }

    /// The training-side policy (composed kernels, live weights).
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// The policy's variables.
    pub fn vars(&self) -> &VarMap {
        &self.vars
    }

    /// Escorts per swarm.
    pub fn escorts(&self) -> usize {
        self.escorts
    }

    /// The run's configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The device the networks live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Updates taken by the run (cloning and the method's own).
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Counts one update taken.
    pub fn count_update(&mut self) {
        self.updates += 1;
    }

    /// The generator of the current update's noise: a function of the
    /// run's seed and the update count, so a resumed run takes the same
    /// steps as an uninterrupted one.
    pub fn noise(&self) -> StdRng {
        StdRng::seed_from_u64(self.seed ^ self.updates.wrapping_mul(0x9e37_79b9_7f4a_7c15))
    }

    /// One Adam step of the actor's groups on `grads`, each clipped to a
    /// global norm of `clip`; returns the groups' norms before clipping.
    pub fn step(&mut self, grads: &GradStore, clip: f64) -> candle_core::Result<Vec<f64>> {
        let norms = self.opt.step(grads, clip)?;
        self.pull_to_anchor()?;
        Ok(norms)
    }

    /// Sets (or with `None` clears) the proximal term every later step adds.
    pub fn set_proximal(&mut self, proximal: Option<Proximal>) {
        self.proximal = proximal;
    }

    /// The proximal term's step, when one is set.
    fn pull_to_anchor(&mut self) -> candle_core::Result<()> {
        match &self.proximal {
            Some(p) => self.opt.pull_towards(&p.anchor, p.mu),
            None => Ok(()),
        }
    }

    /// Adam steps taken.
    pub fn optimizer_steps(&self) -> u64 {
        self.opt.steps()
    }

    /// Scales the actor's (and the opponent encoder's) learning rates by
    /// `factor` from the next update on; 1 restores the configured rates.
    pub fn set_lr_scale(&mut self, factor: f64) {
        self.opt.set_lr_scale(factor);
    }

    /// One behaviour-cloning update of the actor alone: the actor's
    /// sequence forward and the cloning loss, no other network.
    pub fn clone_update(&mut self, batch: &Batch<'_>) -> anyhow::Result<UpdateStats> {
        let out = self
            .policy
            .forward_sequences(&batch.ticks, Pass::Training)?;
        let mean = out.head.narrow(D::Minus1, 0, 2)?;
        let log_std = out.head.narrow(D::Minus1, 2, 2)?.clamp(-5.0, 1.0)?;
        let bc = cloning_loss(&mean, &log_std, batch, self.escorts)?
            .ok_or_else(|| anyhow::anyhow!("a cloning batch without labelled ticks"))?;
        let grads = bc.backward()?;
        let norms = self.step(&grads, self.cfg.algorithm.grad_clip)?;
        self.updates += 1;
        Ok(UpdateStats {
            bc_loss: f64::from(bc.to_scalar::<f32>()?),
            grad_norms: [norms[0], norms[1], 0.0],
            ..UpdateStats::default()
        })
    }

    /// An inference copy of the current policy (fused kernels, its own
    /// instance, so caches built with older weights are rebuilt).
    pub fn snapshot(&self) -> anyhow::Result<Policy> {
        let tensors: HashMap<String, Tensor> = named_vars(&self.vars)
            .into_iter()
            .map(|(n, v)| Ok((n, v.as_tensor().copy()?)))
            .collect::<candle_core::Result<_>>()?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &self.device);
        Ok(Policy::new(&self.cfg.model, vb)?
            .with_normalization(self.policy.normalization().clone())?)
    }

    /// Loads policy weights from a safetensors file into the live variables.
    pub fn load_weights(&mut self, path: &Path) -> anyhow::Result<()> {
        let tensors = candle_core::safetensors::load(path, &self.device)?;
        self.set_weights(&tensors)
            .with_context(|| format!("weights of {}", path.display()))
    }

    /// Sets the live variables from `tensors`, which must hold every one of
    /// them, by name, in its shape and finite (weights of another
    /// architecture are refused, naming the first difference); names the
    /// policy does not have are refused too. All or nothing: a refused set
    /// leaves every variable as it was.
    pub fn set_weights(&mut self, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        let vars = named_vars(&self.vars);
        for (name, var) in &vars {
            let t = tensors
                .get(name)
                .ok_or_else(|| anyhow::anyhow!("no tensor {name}"))?;
            anyhow::ensure!(
                t.dims() == var.dims(),
                "{name} is {:?}, the policy's {:?}",
                t.dims(),
                var.dims()
            );
            let finite = t
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .all(|x| x.is_finite());
            anyhow::ensure!(finite, "{name} holds a value that is not finite");
        }
        if let Some(extra) = tensors.keys().find(|k| !vars.iter().any(|(n, _)| n == *k)) {
            anyhow::bail!("{extra} is not a weight of this policy");
        }
        for (name, var) in &vars {
            var.set(&tensors[name].to_dtype(DType::F32)?)?;
        }
        Ok(())
    }

    /// The live variables' values, by name.
    pub fn weights(&self) -> anyhow::Result<HashMap<String, Tensor>> {
        named_vars(&self.vars)
            .into_iter()
            .map(|(n, v)| Ok((n, v.as_tensor().copy()?)))
            .collect()
    }

    /// The optimizer's moments, as `adam_actor.{m,v}.NAME`.
    pub fn save(&self, out: &mut HashMap<String, Tensor>) {
        super::save_adam(out, ADAM, &self.opt);
    }

    /// Restores what [`Actor::save`] saved, and the counters.
    pub fn restore(
        &mut self,
        state: &HashMap<String, Tensor>,
        updates: u64,
        optimizer_steps: u64,
    ) -> anyhow::Result<()> {
        self.opt
            .restore(&super::under(state, ADAM), optimizer_steps)?;
        self.updates = updates;
        Ok(())
    }
}
