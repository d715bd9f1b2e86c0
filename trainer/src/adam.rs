//! Adam with parameter groups and a state that can be saved and restored.
//!
//! candle-nn's `AdamW` keeps its moments private, so a resumed run would
//! restart them from zero; this one exposes them as named tensors that go
//! into the checkpoint's trainer state. The update is the standard bias
//! corrected Adam (Kingma and Ba), with an optional global gradient-norm clip
//! per group.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

/// One group of variables sharing a learning rate.
struct Group {
    lr: f64,
    params: Vec<Param>,
}

struct Param {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// Adam over named parameter groups.
pub struct Adam {
    groups: Vec<Group>,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: u64,
    /// Factor on every group's learning rate (a schedule's current value).
    lr_scale: f64,
}

impl Adam {
    /// An optimizer over `groups`: (learning rate, named variables).
    pub fn new(groups: Vec<(f64, Vec<(String, Var)>)>) -> Result<Self> {
        let groups = groups
            .into_iter()
            .map(|(lr, vars)| {
                let params = vars
                    .into_iter()
                    .map(|(name, var)| {
                        Ok(Param {
                            m: var.as_tensor().zeros_like()?,
                            v: var.as_tensor().zeros_like()?,
                            name,
                            var,
                        })
                    })
                    .collect::<Result<_>>()?;
                Ok(Group { lr, params })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            groups,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            lr_scale: 1.0,
        })
    }

    /// Scales every group's learning rate by `factor` from the next step on
    /// (1 restores the configured rates).
    pub fn set_lr_scale(&mut self, factor: f64) {
        self.lr_scale = factor;
    }

    /// Updates taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// One update from `grads`; variables without a gradient are left alone.
    /// Each group's gradients are scaled down to a global norm of at most
    /// `clip` (0 for no clip). Returns each group's gradient norm before
    /// clipping.
    pub fn step(&mut self, grads: &GradStore, clip: f64) -> Result<Vec<f64>> {
        self.step += 1;
        let t = self.step as i32;
        let c1 = 1.0 - self.beta1.powi(t);
        let c2 = 1.0 - self.beta2.powi(t);
        let mut norms = Vec::with_capacity(self.groups.len());
        for group in &mut self.groups {
            let mut sq = 0.0f64;
            for p in &group.params {
                if let Some(g) = grads.get(p.var.as_tensor()) {
                    sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
                }
            }
            let norm = sq.sqrt();
            norms.push(norm);
            let scale = if clip > 0.0 && norm > clip {
                clip / norm
            } else {
                1.0
            };
            for p in &mut group.params {
                let Some(g) = grads.get(p.var.as_tensor()) else {
                    continue;
                };
                let g = if scale < 1.0 { (g * scale)? } else { g.clone() };
                p.m = ((&p.m * self.beta1)? + (&g * (1.0 - self.beta1))?)?;
                p.v = ((&p.v * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
                let m_hat = (&p.m / c1)?;
                let v_hat = (&p.v / c2)?;
                let delta = (m_hat / (v_hat.sqrt()? + self.eps)?)?;
                p.var
                    .set(&(p.var.as_tensor() - (delta * (group.lr * self.lr_scale))?)?)?;
            }
        }
        Ok(norms)
    }

    /// Pulls every variable towards `anchor`'s tensor of its name by
    /// `rate * (w - anchor)`, `rate` its group's current learning rate
    /// (schedule included) times `mu`, at most 1 (all the way): the step of a
    /// proximal term `mu/2 |w - anchor|^2` taken beside Adam's rather than
    /// through its moments, as AdamW takes weight decay. Variables without
    /// an anchor are left alone.
    pub fn pull_towards(&mut self, anchor: &HashMap<String, Tensor>, mu: f64) -> Result<()> {
        for group in &self.groups {
            let rate = (group.lr * self.lr_scale * mu).min(1.0);
            for p in &group.params {
                if let Some(a) = anchor.get(&p.name) {
                    let w = p.var.as_tensor();
                    p.var.set(&(w - ((w - a)? * rate)?)?)?;
                }
            }
        }
        Ok(())
    }

    /// The moments as named tensors (`m.NAME`, `v.NAME`), for saving.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for p in self.groups.iter().flat_map(|g| &g.params) {
            out.insert(format!("m.{}", p.name), p.m.clone());
            out.insert(format!("v.{}", p.name), p.v.clone());
        }
        out
    }

    /// Restores moments saved by [`Adam::state`] and the step count. Every
    /// variable must have both moments with its own shape.
    pub fn restore(&mut self, state: &HashMap<String, Tensor>, step: u64) -> anyhow::Result<()> {
        for p in self.groups.iter_mut().flat_map(|g| &mut g.params) {
            for (kind, slot) in [("m", &mut p.m), ("v", &mut p.v)] {
                let key = format!("{kind}.{}", p.name);
                let t = state
                    .get(&key)
                    .ok_or_else(|| anyhow::anyhow!("optimizer state lacks {key}"))?;
                anyhow::ensure!(
                    t.dims() == p.var.dims(),
                    "optimizer state {key} has shape {:?}, the variable {:?}",
                    t.dims(),
                    p.var.dims()
                );
                *slot = t.clone();
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn minimizes_a_quadratic_and_restores_exactly() {
        let x = Var::new(&[3.0f32, -2.0], &Device::Cpu).unwrap();
        let mut opt = Adam::new(vec![(0.1, vec![("x".into(), x.clone())])]).unwrap();
        for _ in 0..300 {
            let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap(), 0.0).unwrap();
        }
        let v = x.as_tensor().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|e| e.abs() < 0.05), "{v:?}");

        // A copy restored from the state takes the same next step.
        let y = Var::new(&x.as_tensor().to_vec1::<f32>().unwrap()[..], &Device::Cpu).unwrap();
        let mut copy = Adam::new(vec![(0.1, vec![("x".into(), y.clone())])]).unwrap();
        copy.restore(&opt.state(), opt.steps()).unwrap();
        for (var, o) in [(&x, &mut opt), (&y, &mut copy)] {
            let loss = var.as_tensor().sqr().unwrap().sum_all().unwrap();
            o.step(&loss.backward().unwrap(), 0.0).unwrap();
        }
        assert_eq!(
            x.as_tensor().to_vec1::<f32>().unwrap(),
            y.as_tensor().to_vec1::<f32>().unwrap()
        );
    }

    #[test]
    fn clipping_bounds_the_step() {
        let x = Var::new(&[1000.0f32], &Device::Cpu).unwrap();
        let mut opt = Adam::new(vec![(0.1, vec![("x".into(), x.clone())])]).unwrap();
        let loss = (x.as_tensor().sqr().unwrap() * 1000.0)
            .unwrap()
            .sum_all()
            .unwrap();
        let norms = opt.step(&loss.backward().unwrap(), 1.0).unwrap();
        assert!(norms[0] > 1.0);
        assert!((x.as_tensor().to_vec1::<f32>().unwrap()[0] - 999.9).abs() < 1e-3);
    }
}
