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

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use policy::{Ablation, Part};
use serde::{Deserialize, Serialize};
use sim::{Baseline, MetricsSummary, Opponent, Preset};

use crate::config::Progression;
use crate::eval::{evaluate, Plan};
use crate::rollout::Controller;
use crate::train::{self, Rollouts, RunLength, RunOptions};
use crate::TrainConfig;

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

/// Who drives the escorts in a row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Escort {
    /// A policy trained by this trainer with `ablation` switched off and
    /// its opponents ordered by the `progression`.
    Learned(Ablation, Progression),
    /// A baseline learner: the training preset of that name
    /// (`TrainConfig::preset`), its architecture and algorithm, under its
    /// own budget (`trainer/presets/_baseline-budget.toml`).
    Baseline(&'static str),
    /// A scripted escort, not trained.
    Scripted(Baseline),
}

/// One row of the tables.
#[derive(Debug, Clone, PartialEq)]
pub struct Variant {
    /// Its directory and command-line name.
    pub name: String,
    /// Its label in the tables.
    pub label: String,
    /// What drives the escorts.
    pub escort: Escort,
    /// The paper's row it stands beside (Table 4's name), if any.
    pub paper: Option<&'static str>,
}

/// Every row: the full model, each architecture ablation, the curriculum's
/// ablation (`no-curriculum`), the MLP actor, the baseline learners
/// (MAPPO, MADDPG, GNN-AC, QMIX), the two scripted escorts.
pub fn variants() -> Vec<Variant> {
    let mut v = vec![Variant {
        name: "adv-transac".into(),
        label: "Adv-TransAC (full model)".into(),
        escort: Escort::Learned(Ablation::default(), Progression::Staged),
        paper: Some("Adv-TransAC (Full model)"),
    }];
    for part in Part::ALL {
        let paper = match part {
            Part::Fusion => Some("w/o Multi-modal Attention"),
            Part::Temporal => Some("w/o Transformer"),
            Part::OpponentEncoder => Some("w/o Opponent Encoder"),
            Part::Tactics | Part::EntityAttention => None,
        };
        v.push(Variant {
            name: format!("no-{part}"),
            label: format!("w/o {}", part_label(part)),
            escort: Escort::Learned(Ablation::default().without(part), Progression::Staged),
            paper,
        });
    }
    v.push(Variant {
        name: "no-curriculum".into(),
        label: "w/o adversarial curriculum (the last stage's opponents throughout)".into(),
        escort: Escort::Learned(Ablation::default(), Progression::FinalStage),
        paper: Some("w/o Adversarial Curriculum"),
    });
    v.push(Variant {
        name: "mlp-actor".into(),
        label: "MLP actor (fusion, temporal and opponent encoder off)".into(),
        escort: Escort::Learned(Ablation::mlp_actor(), Progression::Staged),
        paper: None,
    });
    v.push(Variant {
        name: "mappo".into(),
        label: "MAPPO (PPO, MLP actor, centralized value)".into(),
        escort: Escort::Baseline("mappo"),
        paper: None,
    });
    v.push(Variant {
        name: "maddpg".into(),
        label: "MADDPG (deterministic actors, MLP joint critic)".into(),
        escort: Escort::Baseline("maddpg"),
        paper: Some("MADDPG"),
    });
    v.push(Variant {
        name: "gnn-ac".into(),
        label: "GNN-AC (graph attention, off-policy actor-critic)".into(),
        escort: Escort::Baseline("gnn-ac"),
        paper: Some("GNN-AC (Ablation)"),
    });
    v.push(Variant {
        name: "qmix".into(),
        label: "QMIX (monotonic mixing, 3 x 5 discrete thrust x rudder)".into(),
        escort: Escort::Baseline("qmix"),
        paper: Some("QMIX"),
    });
    for b in [Baseline::Scripted, Baseline::ScriptedTuned] {
        v.push(Variant {
            name: b.name().into(),
            label: match b {
                Baseline::ScriptedTuned => "scripted escort, tuned doctrine".into(),
                _ => "scripted escort, default doctrine".into(),
            },
            escort: Escort::Scripted(b),
            paper: None,
        });
    }
    v
}

fn part_label(part: Part) -> &'static str {
    match part {
        Part::Fusion => "multi-modal attention (modalities concatenated)",
        Part::Temporal => "temporal transformer (current tick only)",
        Part::OpponentEncoder => "opponent encoder + hypernetwork",
        Part::Tactics => "tactical encoding",
        Part::EntityAttention => "entity attention (mean pooling)",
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

/// One evaluated cell, as written to `<variant>/<scenario>-<class>.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CellResult {
    /// The variant.
    pub variant: String,
    /// The scenario's name.
    pub scenario: String,
    /// The class.
    pub class: Class,
    /// The evaluation seed.
    pub seed: u64,
    /// The checkpoint's version (`None` for a scripted escort).
    pub checkpoint: Option<String>,
    /// The pooled metrics over the class's episodes.
    pub metrics: MetricsSummary,
    /// Per opponent of the class (the rule class's five tactics).
    pub per_opponent: BTreeMap<String, MetricsSummary>,
    /// Seconds the evaluation took.
    pub wall_s: f64,
}

/// A trained variant's record, `<variant>/training.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Training {
    /// The budget it was trained under.
    pub budget: Budget,
    /// The final checkpoint's version and weights hash.
    pub version: String,
    /// Its weights' sha256.
    pub weights_sha256: String,
    /// Updates done.
    pub updates: u64,
    /// Environment steps and wall-clock seconds at the last evaluation of
    /// the run (the run's own `eval.jsonl`).
    pub env_steps: u64,
    /// Seconds of training to that point.
    pub wall_s: f64,
    /// Parameters in the checkpoint.
    pub parameters: u64,
    /// Parameters the architecture reads (an ablation's dead weights left out).
    pub live_parameters: u64,
}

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
    let all = variants();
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
fn training_plan(v: &Variant, base: &Budget) -> anyhow::Result<(Budget, TrainConfig)> {
    match v.escort {
        Escort::Learned(ablation, progression) => {
            let mut config = TrainConfig::preset(&base.preset)?;
            config.model.ablation = ablation;
            config.schedule.progression = progression;
            Ok((base.clone(), config))
        }
        Escort::Baseline(preset) => {
            let config = TrainConfig::preset(preset)?;
            let budget = Budget {
                preset: preset.into(),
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

/// Environment steps and seconds at a run's last periodic evaluation.
fn last_evaluation(path: &Path) -> anyhow::Result<(u64, f64)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let last: serde_json::Value = text
        .lines()
        .rfind(|l| !l.trim().is_empty())
        .map(serde_json::from_str)
        .transpose()?
        .with_context(|| format!("{} is empty", path.display()))?;
    Ok((
        last["env_steps"].as_u64().unwrap_or(0),
        last["elapsed_s"].as_f64().unwrap_or(0.0),
    ))
}

/// Parameters in a checkpoint's weights, and those its architecture reads.
pub fn parameter_counts(dir: &Path, cfg: &policy::ModelConfig) -> anyhow::Result<(u64, u64)> {
    let bytes = std::fs::read(dir.join("weights.safetensors"))?;
    let tensors = safetensors::SafeTensors::deserialize(&bytes)?;
    let (mut all, mut live) = (0u64, 0u64);
    for (name, view) in tensors.tensors() {
        let n: u64 = view.shape().iter().map(|&d| d as u64).product();
        all += n;
        if !cfg.is_dead_weight(&name) {
            live += n;
        }
    }
    Ok((all, live))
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
    let (policy, checkpoint, controller) = match v.escort {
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
                Controller::Baseline(b),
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

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let bytes = std::fs::read(path)?;
    serde_json::from_slice(&bytes).with_context(|| format!("cannot parse {}", path.display()))
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension(format!("{}.tmp", std::process::id()));
    std::fs::write(&tmp, serde_json::to_vec_pretty(value)?)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Everything under `out` the tables are made of.
#[derive(Debug, Default, Serialize)]
pub struct Collected {
    /// Per variant: its training record, if trained.
    pub training: BTreeMap<String, Training>,
    /// Per variant, scenario and class: the evaluated cell.
    pub cells: BTreeMap<String, BTreeMap<String, BTreeMap<String, CellResult>>>,
    /// Per variant: Act latency through the service, if measured
    /// (`<variant>/latency.json`, written by `tests/benches/tables/run.sh`).
    pub latency: BTreeMap<String, serde_json::Value>,
}

/// Reads what `out` holds for `variants`.
pub fn collect(out: &Path, variants: &[Variant]) -> anyhow::Result<Collected> {
    let mut c = Collected::default();
    for v in variants {
        let dir = out.join(&v.name);
        if let Ok(t) = read_json::<Training>(&dir.join("training.json")) {
            c.training.insert(v.name.clone(), t);
        }
        if let Ok(l) = read_json::<serde_json::Value>(&dir.join("latency.json")) {
            c.latency.insert(v.name.clone(), l);
        }
        for (preset, class) in cell_order() {
            let path = dir.join(format!("{}-{}.json", preset.name(), class.name()));
            if path.is_file() {
                let cell: CellResult = read_json(&path)?;
                c.cells
                    .entry(v.name.clone())
                    .or_default()
                    .entry(preset.name().into())
                    .or_default()
                    .insert(class.name().into(), cell);
            }
        }
    }
    Ok(c)
}

/// The paper's numbers the tables stand beside (Tables 2-6).
mod paper {
    /// Table 2: (algorithm, win % rule-based, win % learning, HVU damage rule, learning).
    pub const TABLE2: [(&str, f64, f64, f64, f64); 4] = [
        ("QMIX", 65.4, 38.2, 125.8, 210.5),
        ("MADDPG", 81.0, 59.5, 90.1, 148.3),
        ("GNN-AC (Ablation)", 85.5, 67.5, 68.2, 110.6),
        ("Adv-TransAC (Ours)", 92.5, 78.5, 48.5, 75.4),
    ];
    /// Table 3: (algorithm, parameters M, inference ms per step).
    pub const TABLE3: [(&str, f64, f64); 4] = [
        ("QMIX", 1.2, 3.5),
        ("MADDPG", 2.5, 6.8),
        ("GNN-AC (Ablation)", 4.1, 11.2),
        ("Adv-TransAC (Ours)", 5.7, 18.6),
    ];
    /// Table 4 (learning opponents, 4v3): (variant, win %, HVU damage).
    pub const TABLE4: [(&str, f64, f64); 7] = [
        ("Adv-TransAC (Full model)", 78.5, 74.4),
        ("w/o Transformer", 67.0, 112.4),
        ("w/o GAT", 71.3, 98.6),
        ("w/o Multi-modal Attention", 74.8, 88.9),
        ("w/o Adversarial Curriculum", 70.2, 105.7),
        ("w/o Opponent Encoder", 72.5, 95.2),
        ("w/o Parameter Sharing", 63.1, 130.5),
    ];
    /// Table 5: (algorithm, 4v3 %, 4v3 noise %, 4v4 %).
    pub const TABLE5: [(&str, f64, f64, f64); 3] = [
        ("MADDPG", 59.5, 35.2, 28.1),
        ("GNN-AC (Ablation)", 67.5, 48.9, 41.5),
        ("Adv-TransAC (Ours)", 78.5, 65.3, 59.8),
    ];
    /// Table 6: (scale, MADDPG %, Adv-TransAC %).
    pub const TABLE6: [(&str, f64, f64); 3] = [
        ("2v2", 91.2, 96.8),
        ("4v3", 59.5, 78.5),
        ("6v5", 35.1, 68.5),
    ];
}

/// A win rate with its interval, in percent, or `—` when not run.
fn win(cell: Option<&CellResult>) -> String {
    cell.map(|c| {
        let w = &c.metrics.win_rate;
        format!(
            "{:.1} [{:.1}, {:.1}]",
            100.0 * w.value,
            100.0 * w.lo,
            100.0 * w.hi
        )
    })
    .unwrap_or_else(|| "—".into())
}

fn damage(cell: Option<&CellResult>) -> String {
    cell.map(|c| format!("{:.1}", c.metrics.avg_hvu_damage.value))
        .unwrap_or_else(|| "—".into())
}

/// The difference of two win rates in points with a 95% interval (normal
/// approximation of the difference of two independent proportions).
fn difference(a: &CellResult, b: &CellResult) -> String {
    let (p, q) = (a.metrics.win_rate.value, b.metrics.win_rate.value);
    let (n, m) = (a.metrics.episodes as f64, b.metrics.episodes as f64);
    let se = (p * (1.0 - p) / n + q * (1.0 - q) / m).sqrt();
    let d = p - q;
    format!(
        "{:+.1} [{:+.1}, {:+.1}]",
        100.0 * d,
        100.0 * (d - 1.96 * se),
        100.0 * (d + 1.96 * se)
    )
}

/// One row per variant of its win rates against the learned attackers in
/// `scenarios`, and with `changes` each later scenario's change from the
/// first with its interval.
fn by_scenario<'a>(
    variants: &[Variant],
    cell: &dyn Fn(&str, &str, Class) -> Option<&'a CellResult>,
    scenarios: &[&str],
    changes: bool,
) -> Vec<String> {
    variants
        .iter()
        .map(|v| {
            let cells: Vec<Option<&CellResult>> = scenarios
                .iter()
                .map(|s| cell(&v.name, s, Class::Learned))
                .collect();
            let mut row = format!("| {} |", v.label);
            for c in &cells {
                row.push_str(&format!(" {} |", win(*c)));
            }
            if changes {
                for c in &cells[1..] {
                    let change = match (c, cells[0]) {
                        (Some(a), Some(b)) => difference(a, b),
                        _ => "—".into(),
                    };
                    row.push_str(&format!(" {change} |"));
                }
            }
            row
        })
        .collect()
}

/// Writes `tables.md`, `tables.json` and `learning_curves.png` from what
/// `out` holds; returns the Markdown's path.
pub fn write_tables(out: &Path, variants: &[Variant]) -> anyhow::Result<PathBuf> {
    let c = collect(out, variants)?;
    let cell = |v: &str, scenario: &str, class: Class| {
        c.cells
            .get(v)
            .and_then(|s| s.get(scenario))
            .and_then(|k| k.get(class.name()))
    };
    let mut md = String::new();
    let mut line = |s: String| {
        md.push_str(&s);
        md.push('\n');
    };
    line("# Tables 2-6, reproduced (`trainer tables`)".into());
    line(String::new());
    line(
        "Escorts' win % [95% interval] over fixed-seed episodes (seed and episodes in each \
         cell's JSON), the final checkpoint of each variant's run. `—`: not run yet. \
         The baselines MAPPO, MADDPG, GNN-AC and QMIX are learners of this trainer (presets \
         `mappo`, `maddpg`, `gnn-ac`, `qmix`) under the full model's compute; the paper's \
         numbers are listed beside ours."
            .into(),
    );
    line(String::new());
    let budgets: Vec<String> = c
        .training
        .iter()
        .map(|(v, t)| {
            format!(
                "| {v} | {} | {} | {} | {:.0} | {} | {} | {} |",
                t.budget.preset,
                t.updates,
                t.env_steps,
                t.wall_s,
                t.version,
                &t.weights_sha256[..t.weights_sha256.len().min(12)],
                t.live_parameters
            )
        })
        .collect();
    line("## Training (the `cpu` budget for the full model and its ablations; the baselines under the same env steps and seconds)".into());
    line(String::new());
    line("| variant | preset | updates | env-steps | train s | checkpoint | weights sha256 | parameters read |".into());
    line("|---|---|---|---|---|---|---|---|".into());
    budgets.into_iter().for_each(&mut line);
    line(String::new());
    let train_s: f64 = c.training.values().map(|t| t.wall_s).sum();
    let cells: Vec<&CellResult> = c
        .cells
        .values()
        .flat_map(|s| s.values().flat_map(|k| k.values()))
        .collect();
    let eval_s: f64 = cells.iter().map(|x| x.wall_s).sum();
    line(format!(
        "Compute so far: {:.1} h of training ({} variants) and {:.1} h of evaluation ({} cells, {} episodes), \
         each job on one core (`RAYON_NUM_THREADS=1`).",
        train_s / 3600.0,
        c.training.len(),
        eval_s / 3600.0,
        cells.len(),
        cells.iter().map(|x| x.metrics.episodes).sum::<u64>()
    ));
    line(String::new());

    line("## Table 2: against rule-based, learned and adaptive attackers (4v3)".into());
    line(String::new());
    line("| escort | rule-based win % | learned win % | adaptive win % | HVU damage (rule / learned) | paper: rule / learned |".into());
    line("|---|---|---|---|---|---|".into());
    for v in variants
        .iter()
        .filter(|v| v.name == "adv-transac" || !matches!(v.escort, Escort::Learned(..)))
    {
        let paper = paper::TABLE2
            .iter()
            .find(|r| {
                let name = if v.name == "adv-transac" {
                    Some("Adv-TransAC (Ours)")
                } else {
                    v.paper
                };
                Some(r.0) == name
            })
            .map(|r| format!("{:.1} / {:.1}", r.1, r.2))
            .unwrap_or_else(|| "—".into());
        line(format!(
            "| {} | {} | {} | {} | {} / {} | {paper} |",
            v.label,
            win(cell(&v.name, "4v3", Class::Rule)),
            win(cell(&v.name, "4v3", Class::Learned)),
            win(cell(&v.name, "4v3", Class::Adaptive)),
            damage(cell(&v.name, "4v3", Class::Rule)),
            damage(cell(&v.name, "4v3", Class::Learned)),
        ));
    }
    for (name, rule, learned, dr, dl) in paper::TABLE2 {
        line(format!(
            "| paper: {name} | {rule:.1} | {learned:.1} | — | {dr:.1} / {dl:.1} | |"
        ));
    }
    line(String::new());
    line(
        "Learned attackers against the default scripted escort beside the rule attackers: \
         the row `scripted escort, default doctrine` (a lower escort win rate is a stronger attacker)."
            .into(),
    );
    line(String::new());

    line("## Table 3: parameters and `Act` latency".into());
    line(String::new());
    line(
        "| variant | parameters (checkpoint) | parameters read | Act p50 ms | Act p99 ms |".into(),
    );
    line("|---|---|---|---|---|".into());
    for v in variants {
        if let Some(t) = c.training.get(&v.name) {
            let (p50, p99) = c
                .latency
                .get(&v.name)
                .map(|l| {
                    (
                        format!("{:.2}", l["p50_ms"].as_f64().unwrap_or(f64::NAN)),
                        format!("{:.2}", l["p99_ms"].as_f64().unwrap_or(f64::NAN)),
                    )
                })
                .unwrap_or(("—".into(), "—".into()));
            line(format!(
                "| {} | {} | {} | {p50} | {p99} |",
                v.label, t.parameters, t.live_parameters
            ));
        }
    }
    for (name, m, ms) in paper::TABLE3 {
        line(format!(
            "| paper: {name} | {m:.1} M | | {ms:.1} (per step) | |"
        ));
    }
    line(String::new());

    line("## Table 4: ablations (learned attackers, 4v3)".into());
    line(String::new());
    line("| variant | win % | change from the full model, points | HVU damage | destruction % | paper (win %, HVU damage) |".into());
    line("|---|---|---|---|---|---|".into());
    let full = cell("adv-transac", "4v3", Class::Learned);
    for v in variants
        .iter()
        .filter(|v| !matches!(v.escort, Escort::Baseline(_)))
    {
        let mine = cell(&v.name, "4v3", Class::Learned);
        let change = match (mine, full) {
            (Some(a), Some(b)) if v.name != "adv-transac" => difference(a, b),
            _ => "—".into(),
        };
        let destroyed = mine
            .map(|c| format!("{:.1}", 100.0 * c.metrics.opponent_destruction_rate.value))
            .unwrap_or_else(|| "—".into());
        let paper = v
            .paper
            .and_then(|p| paper::TABLE4.iter().find(|r| r.0 == p))
            .map(|r| format!("{:.1}, {:.1}", r.1, r.2))
            .unwrap_or_else(|| "not in the paper".into());
        line(format!(
            "| {} | {} | {change} | {} | {destroyed} | {paper} |",
            v.label,
            win(mine),
            damage(mine)
        ));
    }
    for (name, why) in [
        (
            "w/o GAT",
            "not run: under this budget (cloning and DAgger) no update reads the critic, \
             so the MLP critic (`method.critic.kind = mlp`, MADDPG's) gives the same checkpoint, \
             byte for byte (test `under_the_cloning_recipe_the_critic_kind_leaves_the_policy_unchanged`)",
        ),
        (
            "w/o Parameter Sharing",
            "not built: one actor per escort changes the policy's structure (both act paths, \
             the caches, the checkpoint) and needs a rule for escorts past the trained count",
        ),
    ] {
        let paper = paper::TABLE4
            .iter()
            .find(|r| r.0 == name)
            .map(|r| format!("{:.1}, {:.1}", r.1, r.2))
            .unwrap_or_default();
        line(format!("| {name}: {why} | — | — | — | — | {paper} |"));
    }
    line(String::new());

    line("## Table 5: robustness and zero-shot scale (learned attackers)".into());
    line(String::new());
    line("| escort | 4v3 | 4v3, sensor noise tripled | 4v4 (unseen scale) | change to noise, points | change to 4v4, points |".into());
    line("|---|---|---|---|---|---|".into());
    for row in by_scenario(variants, &cell, &["4v3", "4v3-noise", "4v4"], true) {
        line(row);
    }
    for (name, a, b, d) in paper::TABLE5 {
        line(format!(
            "| paper: {name} | {a:.1} | {b:.1} | {d:.1} | {:+.1} | {:+.1} |",
            b - a,
            d - a
        ));
    }
    line(String::new());

    line("## Table 6: scale (learned attackers)".into());
    line(String::new());
    line("| escort | 2v2 | 4v3 | 6v5 |".into());
    line("|---|---|---|---|".into());
    for row in by_scenario(variants, &cell, &["2v2", "4v3", "6v5"], false) {
        line(row);
    }
    for (scale, maddpg, ours) in paper::TABLE6 {
        line(format!(
            "| paper {scale}: MADDPG {maddpg:.1}, Adv-TransAC {ours:.1} | | | |"
        ));
    }
    line(String::new());

    line("## Every cell".into());
    line(String::new());
    line("| variant | scenario | class | win % | HVU damage | collisions / 100 steps | destruction % | episodes |".into());
    line("|---|---|---|---|---|---|---|---|".into());
    for v in variants {
        for (preset, class) in cell_order() {
            if let Some(x) = cell(&v.name, preset.name(), class) {
                let m = &x.metrics;
                line(format!(
                    "| {} | {} | {} | {} | {:.1} | {:.2} | {:.1} | {} |",
                    v.name,
                    preset.name(),
                    class.name(),
                    win(Some(x)),
                    m.avg_hvu_damage.value,
                    m.friendly_collisions_per_100_steps.value,
                    100.0 * m.opponent_destruction_rate.value,
                    m.episodes
                ));
            }
        }
    }
    let path = out.join("tables.md");
    let tmp = out.join(format!(".tables.md.{}", std::process::id()));
    std::fs::write(&tmp, md)?;
    std::fs::rename(&tmp, &path)?;
    write_json(&out.join("tables.json"), &c)?;
    learning_curves(out, variants, &c)?;
    Ok(path)
}

/// Every trained variant's periodic evaluations (overall win rate) against
/// environment steps, one chart.
fn learning_curves(out: &Path, variants: &[Variant], c: &Collected) -> anyhow::Result<()> {
    let mut curves = Vec::new();
    for v in variants.iter().filter(|v| c.training.contains_key(&v.name)) {
        let path = out.join(&v.name).join("training/eval.jsonl");
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let points = text
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter_map(|e| {
                Some((
                    e["env_steps"].as_f64()?,
                    100.0 * e["metrics"]["win_rate.overall"].as_f64()?,
                ))
            })
            .collect();
        curves.push(charts::Curve {
            label: v.label.clone(),
            points,
            dashed: false,
        });
    }
    if curves.is_empty() {
        return Ok(());
    }
    charts::curves(
        &curves,
        "Learning curves under one budget (periodic evaluations, all opponents)",
        "environment steps",
        "escorts' win %",
        0.0..100.0,
        &out.join("learning_curves.png"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_ablation_is_a_row_and_names_are_unique() {
        let v = variants();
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
