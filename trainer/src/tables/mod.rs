//! `trainer tables`: the paper's evidence (Tables 2-6) from one command.
//!
//! Every variant of [`variants`] is trained under one [`Budget`] (the same
//! preset, seed, updates, teacher and DAgger episodes, so the same
//! env-steps to within episode lengths), then evaluated on the same
//! fixed-seed episodes, 1,000 per opponent class ([`Class`]: the five rule
//! tactics pooled, the learned attackers, the adaptive attacker) in each
//! scenario. The scripted escorts (default and tuned doctrine) are rows
//! too, evaluated without training.
//!
//! The run is resumable at two grains: a variant's training resumes from
//! its newest checkpoint under `--runs` (a finished one is skipped), and
//! each (scenario, class) evaluation is its own JSON file under `--out`,
//! skipped when present. So the full run can span sessions; the tables are
//! rewritten from whatever is there after every step, a cell not run yet
//! shown as `—`. Results under `--out/<variant>/`: `training.json` and the
//! run's own files under `training/`, the final `checkpoint/`, and
//! `<scenario>-<class>.json`; `tables.md`, `tables.json` and
//! `learning_curves.png` beside them.
//!
//! The final checkpoint of each run is evaluated (no choice among a run's
//! checkpoints, so nothing is chosen on the seeds it is reported on).
//!
//! By job, one file each: `variants` (the rows, as data:
//! `variants.toml`), `runner` (training each variant, evaluating each
//! cell), `results` (the typed reader and writer of what a run and an
//! evaluation leave on disk), `render` (the Markdown, JSON and chart the
//! tables are written as).

mod render;
mod results;
mod runner;
mod variants;

pub use render::write_tables;
pub use results::{
    collect, parameter_counts, CellResult, Collected, Evaluation, Latency, LatencyRound, Training,
};
pub use runner::{run, Options};
pub use variants::{variants, Escort, PaperRows, Variant};

use serde::{Deserialize, Serialize};
use sim::{Opponent, Preset};

/// The compute every learned variant gets: the same training preset, seed
/// and length (updates; a wall-clock limit only as a guard).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Budget {
    /// The training preset (`cpu`).
    pub preset: String,
    /// The run seed.
    pub seed: u64,
    /// Total updates. The preset's pretraining and DAgger rounds always
    /// run whole (2,500 + 10 x 400 = 6,500 for `cpu`); updates past them
    /// are actor-critic learning.
    pub updates: u64,
    /// Wall-clock guard of one training invocation, seconds (0: none).
    pub time_limit_s: u64,
}

impl Default for Budget {
    /// The `cpu` preset as it is, the bundled checkpoint's recipe: 2,500
    /// cloning updates on 1,000 teacher episodes, then ten DAgger rounds
    /// (64 policy episodes labelled by the teacher, 400 updates each),
    /// through the curriculum: about 25 minutes on one core here.
    fn default() -> Self {
        Self {
            preset: "cpu".into(),
            seed: 1,
            updates: 6_500,
            time_limit_s: 3_300,
        }
    }
}

/// An opponent class: what a column of the tables pools.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Class {
    /// The five rule tactics, an equal share of the episodes each.
    Rule,
    /// The bundled learned attackers, one drawn per episode.
    Learned,
    /// The adaptive attacker.
    Adaptive,
}

impl Class {
    /// Every class, in column order.
    pub const ALL: [Class; 3] = [Class::Rule, Class::Learned, Class::Adaptive];

    /// Its name in file names and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Class::Rule => "rule",
            Class::Learned => "learned",
            Class::Adaptive => "adaptive",
        }
    }

    /// Its opponents and the episodes each gets, `episodes` in all.
    fn opponents(self, episodes: u64) -> anyhow::Result<(Vec<Opponent>, u64)> {
        let list = match self {
            Class::Rule => Opponent::all()
                .into_iter()
                .filter(|o| o.is_rule())
                .collect(),
            Class::Learned => Opponent::parse_list("learned")?,
            Class::Adaptive => Opponent::parse_list("adaptive")?,
        };
        let each = episodes.div_ceil(list.len() as u64);
        Ok((list, each))
    }
}

/// The (scenario, class) cells in the order they are run: what Tables 2
/// and 4 need first (4v3, every class), then Tables 5 and 6 (the learned
/// attackers in the other scenarios), then the rest.
pub fn cell_order() -> Vec<(Preset, Class)> {
    let others = [Preset::V4v3Noise, Preset::V4v4, Preset::V2v2, Preset::V6v5];
    let mut order: Vec<(Preset, Class)> = Class::ALL.iter().map(|&c| (Preset::V4v3, c)).collect();
    order.extend(others.iter().map(|&p| (p, Class::Learned)));
    for c in [Class::Rule, Class::Adaptive] {
        order.extend(others.iter().map(|&p| (p, c)));
    }
    order
}

#[cfg(test)]
mod tests {
    use super::runner::training_plan;
    use super::*;
    use crate::config::Progression;
    use policy::{Ablation, Part};

    #[test]
    fn every_ablation_is_a_row_and_names_are_unique() {
        let v = variants().unwrap();
        let names: std::collections::BTreeSet<&str> = v.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(names.len(), v.len());
        for part in Part::ALL {
            assert!(names.contains(format!("no-{part}").as_str()), "{part}");
        }
        assert!(names.contains("scripted") && names.contains("scripted-tuned"));
        // The curriculum's ablation trains the full model from the last stage.
        let base = Budget::default();
        let no_curriculum = v.iter().find(|v| v.name == "no-curriculum").unwrap();
        let (budget, config) = training_plan(no_curriculum, &base).unwrap();
        assert_eq!(budget, base);
        assert_eq!(config.schedule.progression, Progression::FinalStage);
        assert_eq!(config.model.ablation, Ablation::default());
        let full = v.iter().find(|v| v.name == "adv-transac").unwrap();
        assert!(full.reference);
        assert_eq!(
            v.iter().filter(|v| v.reference).count(),
            1,
            "one full model"
        );
        let (_, config) = training_plan(full, &base).unwrap();
        assert_eq!(config.schedule.progression, Progression::Staged);
        // Every baseline learner is a preset, trained under its own schedule.
        for v in v.iter().filter(|v| matches!(v.escort, Escort::Baseline(_))) {
            let (budget, config) = training_plan(v, &base).unwrap();
            assert_eq!(budget.preset, config.name, "{}", v.name);
            assert_eq!(budget.updates, config.schedule.updates);
            assert!(config.schedule.env_steps > 0 && config.schedule.train_s > 0.0);
            assert_eq!(
                config.data.pretrain_updates + u64::from(config.data.dagger_rounds),
                0
            );
        }
        assert!(["mappo", "maddpg", "gnn-ac", "qmix"]
            .iter()
            .all(|n| names.contains(n)));
    }

    #[test]
    fn the_cells_cover_every_scenario_and_class_once_4v3_first() {
        let order = cell_order();
        assert_eq!(order.len(), Preset::ALL.len() * Class::ALL.len());
        let unique: std::collections::BTreeSet<(&str, Class)> =
            order.iter().map(|(p, c)| (p.name(), *c)).collect();
        assert_eq!(unique.len(), order.len());
        assert!(order[..3].iter().all(|(p, _)| *p == Preset::V4v3));
    }

    #[test]
    fn a_class_splits_its_episodes_over_its_opponents() {
        let (rule, each) = Class::Rule.opponents(1000).unwrap();
        assert_eq!((rule.len(), each), (5, 200));
        let (learned, each) = Class::Learned.opponents(1000).unwrap();
        assert_eq!((learned.len(), each), (1, 1000));
    }
}
