//! What a [`Run`] leaves behind: the periodic fixed-seed evaluation, the
//! checkpoint (with `best` and `final`), the push into a policy service,
//! the metrics files and the learning-curve PNGs.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use policy::checkpoint::{self, Manifest, Provenance};
use sim::Opponent;

use crate::eval;
use crate::rollout::Controller;

use super::{CurvePoint, Run, TrainerState, EVAL_SEED, STATE_JSON, STATE_TENSORS};

/// A run's checkpoint version: `{preset}-s{seed}-u{updates:07}-{digest}`,
/// the digest the first 8 hex digits of a SHA-256 over the actor's
/// weights (each variable's name, shape and `f32` values, by name). The
/// preset, seed and update say where it came from; the digest tells two
/// runs of one preset and seed apart (a rerun, an ablation), which name
/// different weights alike otherwise: the service refuses a second load of
/// a version it holds, and an episode log names its weights by version.
pub(super) fn version_name(
    preset: &str,
    seed: u64,
    updates: u64,
    weights: &candle_nn::VarMap,
) -> anyhow::Result<String> {
    use sha2::{Digest, Sha256};
    let data = weights
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("the weights' lock is poisoned"))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut h = Sha256::new();
    for name in names {
        let t = data[name].as_tensor();
        h.update(name.as_bytes());
        for d in t.dims() {
            h.update((*d as u64).to_le_bytes());
        }
        let values = t
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1::<f32>()?;
        h.update(
            values
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect::<Vec<u8>>(),
        );
    }
    let digest = format!("{:x}", h.finalize());
    Ok(format!("{preset}-s{seed}-u{updates:07}-{}", &digest[..8]))
}

/// The run's metrics files in its output directory, appended to (a
/// resumed run continues them).
pub(super) struct Files {
    /// `updates.csv`: losses every 25 updates.
    pub(super) updates: File,
    /// `episodes.csv`: every training episode.
    pub(super) episodes: File,
    /// `eval.jsonl`: every periodic evaluation.
    pub(super) eval: File,
    /// `curriculum.jsonl`: every curriculum advance.
    pub(super) curriculum: File,
    /// `ppo.csv`: every round of an on-policy run, opened on first use.
    ppo: Option<File>,
    out: PathBuf,
}

impl Files {
    /// Opens (creates, with their headers) the metrics files under `out`.
    pub(super) fn open(out: &Path) -> anyhow::Result<Self> {
        Ok(Self {
            updates: append(
                &out.join("updates.csv"),
                Some("update,env_steps,elapsed_s,critic_loss,actor_loss,bc_loss,q_policy,log_prob,grad_actor,grad_meta,grad_critic"),
            )?,
            episodes: append(
                &out.join("episodes.csv"),
                Some("episode,update,env_steps,controller,opponent,outcome,damage,steps,return"),
            )?,
            eval: append(&out.join("eval.jsonl"), None)?,
            curriculum: append(&out.join("curriculum.jsonl"), None)?,
            ppo: None,
            out: out.to_path_buf(),
        })
    }

    /// `ppo.csv`, created with its header by the first round.
    pub(super) fn ppo(&mut self) -> anyhow::Result<&mut File> {
        if self.ppo.is_none() {
            self.ppo = Some(append(
                &self.out.join("ppo.csv"),
                Some("update,env_steps,train_s,transitions,policy_loss,value_loss,entropy,approx_kl,clip_fraction,advantage_std,round_win_rate,update_s"),
            )?);
        }
        Ok(self.ppo.as_mut().expect("opened above"))
    }
}

fn append(path: &Path, header: Option<&str>) -> anyhow::Result<File> {
    let fresh = !path.exists();
    let mut f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    if let (true, Some(h)) = (fresh, header) {
        writeln!(f, "{h}")?;
    }
    Ok(f)
}

impl Run {
    /// Evaluates the policy on fixed seeds against every opponent
    /// (`schedule.eval_episodes` each; none when 0, and the manifest then
    /// carries no metrics), writes the checkpoint atomically, points
    /// `final` (and `best`, when it is the best evaluated) at it, and
    /// pushes it to the policy service if the run has a push target.
    /// Returns the checkpoint's directory.
    pub fn evaluate_and_checkpoint(&mut self) -> anyhow::Result<PathBuf> {
        let episodes = self.cfg.schedule.eval_episodes;
        let mut metrics = std::collections::BTreeMap::new();
        if episodes > 0 {
            self.progress.set_message("evaluating");
            let policy = self.learner.snapshot()?;
            let opponents = Opponent::all();
            let plan = eval::Plan {
                scenario: &self.scenarios.first().config,
                controllers: &[Controller::Policy],
                opponents: &opponents,
                episodes,
                seed: EVAL_SEED,
                capacity: (opponents.len() * episodes as usize).min(64),
            };
            let cells = eval::evaluate(&policy, &plan, || {})?;
            metrics = eval::manifest_metrics(&cells);
            let line = serde_json::json!({
                "update": self.learner.updates(),
                "env_steps": self.env_steps,
                "elapsed_s": self.started.elapsed().as_secs_f64(),
                "stage": self.curriculum.stage().name(),
                "metrics": metrics,
            });
            writeln!(self.files.eval, "{line}")?;
            tracing::info!(
                update = self.learner.updates(),
                win_rate = metrics.get("win_rate.overall").copied().unwrap_or(0.0),
                "evaluation"
            );
            self.curve.push(CurvePoint {
                env_steps: self.env_steps,
                elapsed_s: self.started.elapsed().as_secs_f64(),
                win_rates: cells
                    .iter()
                    .map(|c| (c.opponent.clone(), c.metrics.win_rate.value))
                    .collect(),
            });
            self.plot()?;
        }
        let overall = metrics.get("win_rate.overall").copied();
        let dir = self.checkpoint(metrics)?;
        let link = |name: &str| -> anyhow::Result<()> {
            let path = self.opts.out.join(name);
            let tmp = self.opts.out.join(format!(".{name}.tmp"));
            let _ = std::fs::remove_file(&tmp);
            std::os::unix::fs::symlink(dir.strip_prefix(&self.opts.out).unwrap_or(&dir), &tmp)?;
            std::fs::rename(&tmp, &path)?;
            Ok(())
        };
        link("final")?;
        if let Some(overall) = overall.filter(|o| *o > self.best) {
            self.best = overall;
            link("best")?;
        }
        self.push(&dir);
        Ok(dir)
    }

    /// Pushes the checkpoint at `dir` if the run has a push target and that
    /// version was not pushed successfully already. A failure is logged
    /// and kept for [`Run::last_push`]; it never stops the run.
    pub(super) fn push(&mut self, dir: &Path) {
        let Some(pusher) = &mut self.pusher else {
            return;
        };
        let Some((_, manifest)) = &self.last_checkpoint else {
            return;
        };
        if self
            .last_push
            .as_ref()
            .is_some_and(|p| p.ok() && p.version == manifest.version)
        {
            return;
        }
        self.progress.set_message("pushing");
        let report = pusher.push(dir, &manifest.version);
        self.last_push = Some(report);
    }

    pub(super) fn checkpoint(
        &mut self,
        eval: std::collections::BTreeMap<String, f64>,
    ) -> anyhow::Result<PathBuf> {
        let dir = self
            .opts
            .out
            .join("checkpoints")
            .join(format!("step-{:07}", self.learner.updates()));
        if dir.exists() {
            self.last_checkpoint = Some((dir.clone(), checkpoint::read_manifest(&dir)?));
            return Ok(dir);
        }
        let version = version_name(
            &self.cfg.name,
            self.opts.seed,
            self.learner.updates(),
            self.learner.policy_vars(),
        )?;
        let mut manifest = Manifest::new(version.clone(), self.cfg.model.clone());
        manifest.parent = self.parent.clone();
        manifest.step = self.learner.updates();
        manifest.normalization = self.learner.policy().normalization().clone();
        manifest.eval = eval;
        manifest.provenance = Provenance {
            command: self.opts.command.clone(),
            seed: self.opts.seed,
            scenarios: self
                .scenarios
                .parts
                .iter()
                .map(|(s, weight)| policy::checkpoint::TrainedOn {
                    name: s.name().to_string(),
                    source: s.source.clone(),
                    sha256: s.sha256.clone(),
                    weight: *weight,
                })
                .collect(),
        };
        let state = TrainerState {
            config: self.cfg.clone(),
            updates: self.learner.updates(),
            optimizer_steps: self.learner.optimizer_steps(),
            env_steps: self.env_steps,
            episodes: self.episodes,
            curriculum: self.curriculum.clone(),
            seed: self.opts.seed,
            train_s: self.train_s(),
        };
        let tensors_tmp = self.opts.out.join(format!(".{STATE_TENSORS}.tmp"));
        candle_core::safetensors::save(&self.learner.state_tensors(), &tensors_tmp)?;
        let tensor_bytes = std::fs::read(&tensors_tmp)?;
        std::fs::remove_file(&tensors_tmp)?;
        let json = serde_json::to_vec_pretty(&state)?;
        let written = checkpoint::save_with(
            &dir,
            manifest,
            self.learner.policy_vars(),
            &[(STATE_JSON, &json), (STATE_TENSORS, &tensor_bytes)],
        )?;
        self.parent = Some(version);
        self.last_checkpoint = Some((dir.clone(), written));
        Ok(dir)
    }

    /// `learning_curve.png` (win rate against environment steps) and
    /// `learning_curve_wall.png` (against wall-clock minutes).
    pub(super) fn plot(&self) -> anyhow::Result<()> {
        let mut names: Vec<String> = Vec::new();
        for p in &self.curve {
            for (n, _) in &p.win_rates {
                if !names.contains(n) {
                    names.push(n.clone());
                }
            }
        }
        let title = format!(
            "{}: evaluation win rate ({} episodes per opponent, fixed seeds)",
            self.cfg.name, self.cfg.schedule.eval_episodes
        );
        type XOf = fn(&CurvePoint) -> f64;
        let axes: [(&str, &str, XOf); 2] = [
            ("learning_curve.png", "environment steps", |p| {
                p.env_steps as f64
            }),
            ("learning_curve_wall.png", "wall clock, minutes", |p| {
                p.elapsed_s / 60.0
            }),
        ];
        for (file, x_desc, x_of) in axes {
            let curves: Vec<charts::Curve> = names
                .iter()
                .map(|n| charts::Curve {
                    label: n.clone(),
                    points: self
                        .curve
                        .iter()
                        .filter_map(|p| {
                            p.win_rates
                                .iter()
                                .find(|(m, _)| m == n)
                                .map(|(_, y)| (x_of(p), *y))
                        })
                        .collect(),
                    dashed: false,
                })
                .collect();
            charts::curves(
                &curves,
                &title,
                x_desc,
                "win rate",
                0.0..1.0,
                &self.opts.out.join(file),
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::version_name;
    use candle_core::{DType, Device, Tensor};
    use candle_nn::{Init, VarMap};

    fn weights(values: &[f32]) -> VarMap {
        let vm = VarMap::new();
        vm.get(
            (2, 2),
            "head.weight",
            Init::Const(0.0),
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        vm.get(3, "head.bias", Init::Const(0.5), DType::F32, &Device::Cpu)
            .unwrap();
        let t = Tensor::from_slice(values, (2, 2), &Device::Cpu).unwrap();
        vm.data().lock().unwrap()["head.weight"].set(&t).unwrap();
        vm
    }

    #[test]
    fn a_version_names_its_run_and_its_weights() {
        let a = version_name("cpu-chart", 1, 6500, &weights(&[1.0, 2.0, 3.0, 4.0])).unwrap();
        assert!(a.starts_with("cpu-chart-s1-u0006500-"), "{a}");
        assert_eq!(a.len(), "cpu-chart-s1-u0006500-".len() + 8);
        // The same weights, built again: the same version.
        let again = version_name("cpu-chart", 1, 6500, &weights(&[1.0, 2.0, 3.0, 4.0])).unwrap();
        assert_eq!(a, again);
        // Another run of the same preset, seed and update with other
        // weights (one value moved by an ulp): another version.
        let other = version_name(
            "cpu-chart",
            1,
            6500,
            &weights(&[1.0, 2.0, 3.0, f32::from_bits(4.0f32.to_bits() + 1)]),
        )
        .unwrap();
        assert_ne!(a, other);
    }
}
