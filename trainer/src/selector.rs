//! The learned plan selector (issue 28, step 3): at every decision the
//! doctrine's candidate plans ([`crate::plans::options`]) are scored by a
//! small network from what the escorts' observation shows, and the best is
//! held for the next period, or the doctrine's own unless the best beats it
//! by a margin. It is distilled from the rollout planner's decisions
//! (`trainer plan-eval --labels`): soft targets over each decision's
//! options from their rollout values (softmax at temperature `tau`), so it
//! learns how much better an option is, not only which.
//!
//! The planner branches the true world; the selector sees only the
//! observation the service gets (tracks, escorts, HVU), through
//! [`features`]: per option its kind, and per threat (ranked by distance
//! to the HVU, as the doctrine ranks them) where it is, how fast it
//! closes, and who the option sends after it and from how far.
//!
//! `trainer plan-fit` trains one ([`fit`]) and writes it as
//! `selector.safetensors` plus `selector.json`; `trainer plan-eval
//! --selector DIR` plays it against the tuned doctrine on paired episodes.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context};
use candle_core::{DType, Device, Tensor, D};
use candle_nn::{linear, Linear, Module, Optimizer, VarBuilder, VarMap};
use domain::tactics::Tasking;
use domain::SwarmTick;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sim::ScriptedEscort;

use crate::plans::{features, options, Candidate, Label, PlanOption, FEATURES};

/// The selector's network: a score per option.
#[derive(Debug, Clone)]
struct Scorer {
    layers: Vec<Linear>,
}

impl Scorer {
    fn new(vb: VarBuilder, hidden: &[usize]) -> candle_core::Result<Scorer> {
        let mut layers = Vec::new();
        let mut width = FEATURES;
        for (i, &h) in hidden.iter().chain([1].iter()).enumerate() {
            layers.push(linear(width, h, vb.pp(format!("layer{i}")))?);
            width = h;
        }
        Ok(Scorer { layers })
    }

    /// Scores of `x` `[.., FEATURES]`, `[..]`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        h.squeeze(D::Minus1)
    }
}

/// What the selector is trained to minimise over a decision's options.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum FitLoss {
    /// Cross-entropy to the soft targets `softmax(mean / tau)`.
    Soft,
    /// The expected regret of the selector's softmax policy, `sum_i p_i
    /// (best mean - mean_i)`: cost-sensitive classification as in
    /// classification-based policy iteration (Lagoudakis and Parr 2003),
    /// so a decision weighs by how much is at stake in it.
    Regret,
}

/// How a selector is trained, and how it decides.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitConfig {
    /// What it minimises.
    pub loss: FitLoss,
    /// Hidden layer widths.
    pub hidden: Vec<usize>,
    /// Temperature of the soft targets over an option's rollout means.
    pub tau: f64,
    /// Passes over the training decisions.
    pub epochs: usize,
    /// Decisions per step.
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// AdamW's weight decay.
    pub weight_decay: f64,
    /// Share of the episodes (by seed) held out to pick the epoch.
    pub holdout: f64,
    /// Seed of the weights and the shuffling.
    pub seed: u64,
    /// Ticks between decisions (the planner's D).
    pub period_ticks: u64,
    /// The candidate kinds it chooses among (the planner's).
    pub candidates: Vec<Candidate>,
    /// A plan replaces the doctrine's own only when its score beats the
    /// doctrine's by more than this (logits).
    pub margin: f32,
}

/// What a training run measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Decisions read.
    pub decisions: usize,
    /// Decisions with a preference, train and held out.
    pub train: usize,
    /// Held-out decisions.
    pub holdout: usize,
    /// Cross-entropy to the soft targets per epoch, train and held out.
    pub loss: Vec<(f64, f64)>,
    /// The epoch kept (lowest held-out loss).
    pub best_epoch: usize,
    /// On held-out decisions with a preference: share where the selector's
    /// argmax is an option with the best rollout mean.
    pub holdout_top1: f64,
    /// Mean rollout value the selector's argmax gets above the doctrine's
    /// own, held out (the planner's pick gets `holdout_oracle_gain`).
    pub holdout_gain: f64,
    /// The best option's mean above the doctrine's, held out.
    pub holdout_oracle_gain: f64,
    /// The label files it learned from, with their SHA-256.
    pub labels: Vec<(String, String)>,
}

/// The file of a trained selector beside its weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SelectorFile {
    /// How it was trained and decides.
    pub config: FitConfig,
    /// What its training measured.
    pub report: FitReport,
}

/// A trained plan selector.
#[derive(Debug, Clone)]
pub struct Selector {
    scorer: Scorer,
    config: FitConfig,
    source: String,
}

impl Selector {
    /// Ticks between its decisions.
    pub fn period_ticks(&self) -> u64 {
        self.config.period_ticks
    }

    /// Its settings.
    pub fn config(&self) -> &FitConfig {
        &self.config
    }

    /// The same selector deciding with another margin.
    pub fn with_margin(mut self, margin: f32) -> Selector {
        self.config.margin = margin;
        self
    }

    /// What it is, for result files: its directory, weights' hash and margin.
    pub fn describe(&self) -> String {
        format!("{} margin {}", self.source, self.config.margin)
    }

    /// Scores of each option at `obs` (the doctrine's own first).
    pub fn scores(
        &self,
        obs: &SwarmTick,
        escort: &ScriptedEscort,
        options: &[PlanOption],
    ) -> candle_core::Result<Vec<f32>> {
        let rows: Vec<f32> = options
            .iter()
            .flat_map(|o| features(obs, escort.doctrine(), &options[0].picture, o))
            .collect();
        let x = Tensor::from_vec(rows, (options.len(), FEATURES), &Device::Cpu)?;
        self.scorer.forward(&x)?.to_vec1::<f32>()
    }

    /// One decision: the tasking for the next period and its kind, or
    /// `None` when nothing but the doctrine is on the table.
    pub fn choose(
        &self,
        obs: &SwarmTick,
        escort: &ScriptedEscort,
    ) -> Option<(Tasking, Option<Candidate>)> {
        let mut opts = options(obs, escort, &self.config.candidates);
        if opts.len() <= 1 {
            return None;
        }
        // The network is a few small products on finite features; should it
        // fail, the doctrine's own plan is the safe answer whatever the margin.
        let pick = match self.scores(obs, escort, &opts) {
            Ok(s) => {
                let s: Vec<f64> = s.into_iter().map(f64::from).collect();
                crate::plans::pick_over_doctrine(&s, f64::from(self.config.margin))
            }
            Err(_) => 0,
        };
        let o = opts.swap_remove(pick);
        Some((o.tasking, o.kind))
    }

    /// Reads a selector written by [`fit`] from `dir`.
    pub fn load(dir: &Path) -> anyhow::Result<Selector> {
        let meta = dir.join("selector.json");
        let file: SelectorFile = serde_json::from_slice(
            &std::fs::read(&meta).with_context(|| format!("cannot read {}", meta.display()))?,
        )
        .with_context(|| format!("{} is not a plan selector's file", meta.display()))?;
        let weights = dir.join("selector.safetensors");
        let bytes = std::fs::read(&weights)
            .with_context(|| format!("cannot read {}", weights.display()))?;
        let vb = VarBuilder::from_buffered_safetensors(bytes.clone(), DType::F32, &Device::Cpu)
            .with_context(|| format!("{} is not a safetensors file", weights.display()))?;
        let scorer = Scorer::new(vb, &file.config.hidden).with_context(|| {
            format!(
                "{}: the weights do not match the selector's layers {:?} over {FEATURES} features",
                weights.display(),
                file.config.hidden
            )
        })?;
        Ok(Selector {
            scorer,
            source: format!("{} ({})", dir.display(), &sha256_hex(&bytes)[..12]),
            config: file.config,
        })
    }
}

fn sha256_hex(bytes: &[u8]) -> String {
    format!("{:x}", Sha256::digest(bytes))
}

/// One decision as a training example.
struct Example {
    features: Vec<f32>,
    targets: Vec<f32>,
    regrets: Vec<f32>,
    means: Vec<f64>,
}

fn example(l: &Label, tau: f64) -> Option<Example> {
    let hi = l.means.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let lo = l.means.iter().copied().fold(f64::INFINITY, f64::min);
    if hi - lo < 1e-9 || l.features.len() != l.means.len() {
        return None;
    }
    let w: Vec<f64> = l.means.iter().map(|m| ((m - hi) / tau).exp()).collect();
    let z: f64 = w.iter().sum();
    Some(Example {
        features: l.features.iter().flatten().copied().collect(),
        targets: w.iter().map(|x| (x / z) as f32).collect(),
        regrets: l.means.iter().map(|m| (hi - m) as f32).collect(),
        means: l.means.clone(),
    })
}

/// A batch padded to its widest decision: features `[B, K, F]`, targets
/// `[B, K]` (soft targets or regrets, as `loss` needs), and a mask `[B, K]`
/// of 0 on options and a large negative number on padding.
fn batch(ex: &[&Example], loss: FitLoss) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let k = ex.iter().map(|e| e.targets.len()).max().unwrap_or(1);
    let b = ex.len();
    let mut x = vec![0.0f32; b * k * FEATURES];
    let mut t = vec![0.0f32; b * k];
    let mut m = vec![-1e4f32; b * k];
    for (i, e) in ex.iter().enumerate() {
        let n = e.targets.len();
        x[i * k * FEATURES..i * k * FEATURES + n * FEATURES].copy_from_slice(&e.features);
        t[i * k..i * k + n].copy_from_slice(match loss {
            FitLoss::Soft => &e.targets,
            FitLoss::Regret => &e.regrets,
        });
        m[i * k..i * k + n].fill(0.0);
    }
    let dev = Device::Cpu;
    Ok((
        Tensor::from_vec(x, (b, k, FEATURES), &dev)?,
        Tensor::from_vec(t, (b, k), &dev)?,
        Tensor::from_vec(m, (b, k), &dev)?,
    ))
}

/// The loss of the masked scores, mean over the batch: cross-entropy of
/// their softmax to soft targets, or its expected regret (log-softmax and
/// softmax from elementary ops, which all have a backward).
fn loss(
    scorer: &Scorer,
    kind: FitLoss,
    x: &Tensor,
    t: &Tensor,
    m: &Tensor,
) -> candle_core::Result<Tensor> {
    let s = (scorer.forward(x)? + m)?;
    let max = s.max_keepdim(1)?.detach();
    let shifted = s.broadcast_sub(&max)?;
    let lse = shifted.exp()?.sum_keepdim(1)?.log()?;
    let logp = shifted.broadcast_sub(&lse)?;
    let per = match kind {
        FitLoss::Soft => (t * logp)?.sum_all()?.neg()?,
        FitLoss::Regret => (t * logp.exp()?)?.sum_all()?,
    };
    per / x.dim(0)? as f64
}

/// The weights of the epoch with the lowest held-out loss so far.
struct Kept {
    loss: f64,
    epoch: usize,
    weights: Vec<(String, Tensor)>,
}

/// Trains a selector on the decisions of `label_files`, writing it to `out`.
pub fn fit(label_files: &[PathBuf], config: FitConfig, out: &Path) -> anyhow::Result<FitReport> {
    ensure!(
        !label_files.is_empty(),
        "no label files: give at least one --labels FILE"
    );
    ensure!(
        config.tau > 0.0 && config.tau.is_finite(),
        "tau must be a positive number"
    );
    ensure!(
        config.epochs > 0 && config.batch > 0,
        "epochs and batch must be at least 1"
    );
    ensure!(
        (0.0..1.0).contains(&config.holdout),
        "holdout must be in [0, 1), not {}",
        config.holdout
    );
    let mut labels = Vec::new();
    let mut sources = Vec::new();
    for f in label_files {
        let bytes = std::fs::read(f).with_context(|| format!("cannot read {}", f.display()))?;
        sources.push((f.display().to_string(), sha256_hex(&bytes)));
        labels.extend(crate::plans::read_labels(f)?);
    }
    for l in &labels {
        ensure!(
            l.features.iter().all(|f| f.len() == FEATURES),
            "seed {} tick {}: features of another length than {FEATURES} (labels from another version)",
            l.seed,
            l.tick
        );
    }
    // Held out by episode, so no decision of a held-out episode trains.
    let held = |seed: u64| {
        let h = (seed ^ config.seed).wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 11;
        (h as f64 / (1u64 << 53) as f64) < config.holdout
    };
    let (mut train, mut valid) = (Vec::new(), Vec::new());
    for l in &labels {
        if let Some(e) = example(l, config.tau) {
            if held(l.seed) {
                valid.push(e);
            } else {
                train.push(e);
            }
        }
    }
    ensure!(
        !train.is_empty(),
        "none of the {} decisions carries a preference (every option scored the same)",
        labels.len()
    );
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let scorer = Scorer::new(vb, &config.hidden)?;
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: config.lr,
            weight_decay: config.weight_decay,
            ..Default::default()
        },
    )?;
    let mut order: Vec<usize> = (0..train.len()).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
    let mut history = Vec::new();
    let mut best: Option<Kept> = None;
    let eval_loss = |set: &[Example]| -> candle_core::Result<f64> {
        let mut total = 0.0;
        for chunk in set.chunks(1024) {
            let refs: Vec<&Example> = chunk.iter().collect();
            let (x, t, m) = batch(&refs, config.loss)?;
            total += f64::from(loss(&scorer, config.loss, &x, &t, &m)?.to_scalar::<f32>()?)
                * chunk.len() as f64;
        }
        Ok(total / set.len().max(1) as f64)
    };
    for epoch in 0..config.epochs {
        order.shuffle(&mut rng);
        for chunk in order.chunks(config.batch) {
            let refs: Vec<&Example> = chunk.iter().map(|&i| &train[i]).collect();
            let (x, t, m) = batch(&refs, config.loss)?;
            opt.backward_step(&loss(&scorer, config.loss, &x, &t, &m)?)?;
        }
        let (tl, vl) = (eval_loss(&train)?, eval_loss(&valid)?);
        history.push((tl, vl));
        let key = if valid.is_empty() { tl } else { vl };
        if best.as_ref().is_none_or(|b| key < b.loss) {
            let weights = wire::lock(varmap.data())
                .iter()
                .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
                .collect::<candle_core::Result<Vec<_>>>()?;
            best = Some(Kept {
                loss: key,
                epoch,
                weights,
            });
        }
        tracing::info!(epoch, train = tl, holdout = vl, "plan selector epoch");
    }
    let Kept {
        epoch: best_epoch,
        weights,
        ..
    } = best.expect("at least one epoch");
    for (k, v) in &weights {
        wire::lock(varmap.data())
            .get(k)
            .expect("the snapshot's own name")
            .set(v)?;
    }
    // How its picks do on the held-out decisions.
    let (mut top1, mut gain, mut oracle) = (0.0, 0.0, 0.0);
    for e in &valid {
        let k = e.means.len();
        let x = Tensor::from_vec(e.features.clone(), (k, FEATURES), &Device::Cpu)?;
        let s = scorer.forward(&x)?.to_vec1::<f32>()?;
        let pick = (0..k).max_by(|&a, &b| s[a].total_cmp(&s[b])).unwrap_or(0);
        let hi = e.means.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        top1 += f64::from(u8::from(e.means[pick] >= hi - 1e-12));
        gain += e.means[pick] - e.means[0];
        oracle += hi - e.means[0];
    }
    let n = valid.len().max(1) as f64;
    let report = FitReport {
        decisions: labels.len(),
        train: train.len(),
        holdout: valid.len(),
        loss: history,
        best_epoch,
        holdout_top1: top1 / n,
        holdout_gain: gain / n,
        holdout_oracle_gain: oracle / n,
        labels: sources,
    };
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    varmap
        .save(out.join("selector.safetensors"))
        .with_context(|| format!("cannot write {}", out.display()))?;
    crate::cem::write_result(
        &out.join("selector.json"),
        &SelectorFile {
            config,
            report: report.clone(),
        },
    )?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(epochs: usize) -> FitConfig {
        FitConfig {
            loss: FitLoss::Soft,
            hidden: vec![16],
            tau: 0.1,
            epochs,
            batch: 32,
            lr: 1e-2,
            weight_decay: 0.0,
            holdout: 0.2,
            seed: 3,
            period_ticks: 25,
            candidates: Candidate::ALL.to_vec(),
            margin: 0.0,
        }
    }

    /// Decisions where the option whose feature 7 is largest scores 1 and
    /// the others 0: a rule the selector can only find by reading features.
    fn synthetic(n: u64) -> Vec<Label> {
        (0..n)
            .map(|seed| {
                let k = 2 + (seed % 4) as usize;
                let best = (seed as usize * 7) % k;
                let features = (0..k)
                    .map(|i| {
                        let mut f = vec![0.1f32; FEATURES];
                        f[7] = if i == best { 1.0 } else { -1.0 };
                        f[20] = (seed % 5) as f32 / 5.0;
                        f
                    })
                    .collect();
                Label {
                    seed,
                    tick: 0,
                    kinds: (0..k).map(|i| (i > 0).then_some(Candidate::Hold)).collect(),
                    features,
                    means: (0..k).map(|i| f64::from(u8::from(i == best))).collect(),
                }
            })
            .collect()
    }

    fn write(dir: &Path, labels: &[Label]) -> PathBuf {
        let p = dir.join("x.labels.jsonl");
        let text: String = labels
            .iter()
            .map(|l| serde_json::to_string(l).unwrap() + "\n")
            .collect();
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn it_learns_which_option_rolls_out_best_and_reloads_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let file = write(dir.path(), &synthetic(400));
        let out = dir.path().join("sel");
        let r = fit(&[file], config(30), &out).unwrap();
        assert!(r.holdout > 20 && r.train > 250, "{r:?}");
        assert!(r.holdout_top1 > 0.95, "held-out top-1 {}", r.holdout_top1);
        assert!(
            r.loss[r.best_epoch].1 < r.loss[0].1,
            "the held-out loss fell: {:?}",
            r.loss
        );
        assert!((r.holdout_gain - r.holdout_oracle_gain).abs() < 0.05);
        // The saved selector scores as the trained one picked.
        let s = Selector::load(&out).unwrap();
        assert!(s.describe().contains("margin 0"));
        let l = &synthetic(401)[400];
        let k = l.means.len();
        let x = Tensor::from_vec(l.features.concat(), (k, FEATURES), &Device::Cpu).unwrap();
        let scores = s.scorer.forward(&x).unwrap().to_vec1::<f32>().unwrap();
        let pick = (0..k)
            .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
            .unwrap();
        assert_eq!(l.means[pick], 1.0);
    }

    #[test]
    fn labels_without_a_preference_or_of_another_length_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut flat = synthetic(10);
        for l in &mut flat {
            l.means.iter_mut().for_each(|m| *m = 1.0);
        }
        let e = fit(
            &[write(dir.path(), &flat)],
            config(1),
            &dir.path().join("a"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("carries a preference"), "{e}");
        let mut short = synthetic(10);
        short[3].features[0].pop();
        let e = fit(
            &[write(dir.path(), &short)],
            config(1),
            &dir.path().join("b"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("another length"), "{e}");
        let e = Selector::load(&dir.path().join("missing"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("cannot read"), "{e}");
    }
}
