//! Running the tables: each learned variant trained under its budget
//! through `train::run` (resumed, or skipped when finished), each
//! (variant, scenario, class) cell evaluated unless its file exists.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use sim::{MetricsSummary, Preset};

use super::results::{
    last_evaluation, parameter_counts, read_json, write_json, CellResult, Training,
};
use super::{cell_order, variants, write_tables, Budget, Class, Escort, Variant};
use crate::eval::{evaluate, Plan};
use crate::rollout::Controller;
use crate::train::{self, Rollouts, RunLength, RunOptions};
use crate::TrainConfig;

/// What `trainer tables` does.
#[derive(Debug, Clone)]
pub struct Options {
    /// Where results go (committed): `trainer/results/tables`.
    pub out: PathBuf,
    /// Where training runs go (their checkpoints and replay-sized state).
    pub runs: PathBuf,
    /// The training budget.
    pub budget: Budget,
    /// Episodes per (variant, scenario, class).
    pub episodes: u64,
    /// The evaluation seed.
    pub seed: u64,
    /// Episodes in flight at once.
    pub capacity: usize,
    /// Only these variants (all when empty).
    pub only: Vec<String>,
    /// Only these cells (all of [`cell_order`] when empty).
    pub cells: Vec<(Preset, Class)>,
    /// Train, write the tables, evaluate nothing.
    pub train_only: bool,
    /// Progress bars.
    pub progress: bool,
}

/// Runs what is missing and rewrites the tables; returns the tables' path.
pub fn run(opts: &Options) -> anyhow::Result<PathBuf> {
    let all = variants()?;
    for name in &opts.only {
        anyhow::ensure!(
            all.iter().any(|v| &v.name == name),
            "unknown variant {name:?} (expected one of {})",
            all.iter()
                .map(|v| v.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let chosen: Vec<&Variant> = all
        .iter()
        .filter(|v| opts.only.is_empty() || opts.only.contains(&v.name))
        .collect();
    std::fs::create_dir_all(&opts.out)?;
    for v in &chosen {
        if !matches!(v.escort, Escort::Scripted(_)) {
            trained(opts, v)?;
            write_tables(&opts.out, &all)?;
        }
    }
    if !opts.train_only {
        let cells = if opts.cells.is_empty() {
            cell_order()
        } else {
            opts.cells.clone()
        };
        for (preset, class) in cells {
            for v in &chosen {
                evaluated(opts, v, preset, class)?;
            }
            write_tables(&opts.out, &all)?;
        }
    }
    write_tables(&opts.out, &all)
}

/// A learned variant's budget and configuration: the full model and its
/// ablations under `base`, a baseline under its own preset's schedule
/// (with `base`'s seed and time limit).
pub(super) fn training_plan(v: &Variant, base: &Budget) -> anyhow::Result<(Budget, TrainConfig)> {
    match &v.escort {
        &Escort::Learned(ablation, progression) => {
            let mut config = TrainConfig::preset(&base.preset)?;
            config.model.ablation = ablation;
            config.schedule.progression = progression;
            Ok((base.clone(), config))
        }
        Escort::Baseline(preset) => {
            let config = TrainConfig::preset(preset)?;
            let budget = Budget {
                preset: preset.clone(),
                updates: config.schedule.updates,
                ..base.clone()
            };
            Ok((budget, config))
        }
        Escort::Scripted(_) => anyhow::bail!("{} is not trained", v.name),
    }
}

/// Whether the run that wrote checkpoint `ck` had spent its budget.
fn run_finished(ck: &Path) -> anyhow::Result<bool> {
    let path = ck.join(train::STATE_JSON);
    let state: train::TrainerState = serde_json::from_slice(
        &std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?,
    )?;
    Ok(state.finished())
}

/// The variant trained under its budget: its run resumed or started, its
/// final checkpoint and files copied into the results.
fn trained(opts: &Options, v: &Variant) -> anyhow::Result<Training> {
    let (budget, mut config) = training_plan(v, &opts.budget)?;
    let ablation = config.model.ablation;
    let progression = config.schedule.progression;
    let results = opts.out.join(&v.name);
    let record = results.join("training.json");
    if let Ok(t) = read_json::<Training>(&record) {
        anyhow::ensure!(
            t.budget == budget,
            "{} was trained under {:?}, not {:?}: move {} away to retrain",
            v.name,
            t.budget,
            budget,
            results.display()
        );
        return Ok(t);
    }
    let dir = opts.runs.join(&v.name);
    let resume = train::latest_checkpoint(&dir)?;
    let done = match &resume {
        Some(ck) => run_finished(ck)?,
        None => false,
    };
    if !done {
        let length = RunLength {
            updates: Some(budget.updates),
            time_limit_s: Some(budget.time_limit_s),
        };
        length.apply(&mut config.schedule);
        let parts: Vec<String> = ablation.parts().iter().map(|p| p.to_string()).collect();
        tracing::info!(variant = %v.name, ablated = ?parts, resume = ?resume, "training");
        train::run(RunOptions {
            config,
            out: dir.clone(),
            seed: budget.seed,
            resume: resume.clone(),
            init_from: None,
            episodes_dir: None,
            command: format!(
                "trainer tables (variant {}, preset {}, ablate [{}])",
                v.name,
                budget.preset,
                parts.join(", ")
            ),
            progress: opts.progress,
            push: None,
            rollouts: Rollouts::Simulator,
            length,
        })?;
    }
    let last = train::latest_checkpoint(&dir)?
        .with_context(|| format!("{} wrote no checkpoint", dir.display()))?;
    let manifest = policy::checkpoint::read_manifest(&last)?;
    let config_path = dir.join("config.json");
    let run_config = TrainConfig::from_json(&std::fs::read(&config_path)?)
        .with_context(|| format!("cannot parse {}", config_path.display()))?;
    anyhow::ensure!(
        run_config.schedule.progression == progression,
        "{} holds a run with progression {:?}, not {:?}",
        dir.display(),
        run_config.schedule.progression,
        progression
    );
    anyhow::ensure!(
        manifest.config.ablation == ablation,
        "{} holds a run with {:?} switched off, not {:?}",
        dir.display(),
        manifest.config.ablation.parts(),
        ablation.parts()
    );
    anyhow::ensure!(
        run_finished(&last)?,
        "{} stopped at update {} before its budget was spent (its time limit?); run again to resume",
        v.name,
        manifest.step
    );
    std::fs::create_dir_all(results.join("training"))?;
    for file in [
        "config.json",
        "updates.csv",
        "eval.jsonl",
        "curriculum.jsonl",
        "episodes.csv",
        "ppo.csv",
    ] {
        let from = dir.join(file);
        if from.is_file() {
            std::fs::copy(&from, results.join("training").join(file))?;
        }
    }
    let ck = results.join("checkpoint");
    std::fs::create_dir_all(&ck)?;
    for file in ["manifest.json", "weights.safetensors"] {
        std::fs::copy(last.join(file), ck.join(file))?;
    }
    let (env_steps, wall_s) = last_evaluation(&dir.join("eval.jsonl"))?;
    let (parameters, live_parameters) = parameter_counts(&ck, &manifest.config)?;
    let t = Training {
        budget,
        version: manifest.version.clone(),
        weights_sha256: manifest.weights_sha256.clone(),
        updates: manifest.step,
        env_steps,
        wall_s,
        parameters,
        live_parameters,
    };
    write_json(&record, &t)?;
    Ok(t)
}

/// One (variant, scenario, class) cell, evaluated unless its file exists.
fn evaluated(opts: &Options, v: &Variant, preset: Preset, class: Class) -> anyhow::Result<()> {
    let path = opts
        .out
        .join(&v.name)
        .join(format!("{}-{}.json", preset.name(), class.name()));
    if path.is_file() {
        return Ok(());
    }
    let (policy, checkpoint, controller) = match &v.escort {
        Escort::Learned(..) | Escort::Baseline(_) => {
            let dir = opts.out.join(&v.name).join("checkpoint");
            let ck = policy::checkpoint::load(&dir, &candle_core::Device::Cpu)
                .with_context(|| format!("cannot load {} (train it first)", dir.display()))?;
            (ck.policy, Some(ck.manifest.version), Controller::Policy)
        }
        Escort::Scripted(b) => {
            // A scripted escort acts without the policy; evaluate takes one.
            let cfg = policy::ModelConfig::cpu();
            let weights = policy::checkpoint::seeded_weights(&cfg, 0)?;
            let vb = candle_nn::VarBuilder::from_varmap(
                &weights,
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            );
            (
                policy::Policy::new(&cfg, vb)?,
                None,
                Controller::baseline(*b),
            )
        }
    };
    let (opponents, each) = class.opponents(opts.episodes)?;
    let bar = if opts.progress {
        indicatif::ProgressBar::new(each * opponents.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_message(format!("{} {} {}", v.name, preset.name(), class.name()));
    let t0 = Instant::now();
    let cells = evaluate(
        &policy,
        &Plan {
            scenario: &preset.config(),
            controllers: &[controller],
            opponents: &opponents,
            episodes: each,
            seed: opts.seed,
            capacity: opts.capacity,
        },
        || bar.inc(1),
    )?;
    bar.finish_and_clear();
    let mut per_opponent: BTreeMap<String, MetricsSummary> =
        cells.into_iter().map(|c| (c.opponent, c.metrics)).collect();
    let metrics = per_opponent
        .remove("overall")
        .context("evaluate gives an overall cell")?;
    let cell = CellResult {
        variant: v.name.clone(),
        scenario: preset.name().into(),
        class,
        seed: opts.seed,
        checkpoint,
        metrics,
        per_opponent,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    tracing::info!(
        variant = %v.name,
        scenario = preset.name(),
        class = class.name(),
        win_rate = cell.metrics.win_rate.value,
        wall_s = cell.wall_s,
        "evaluated"
    );
    write_json(&path, &cell)
}
