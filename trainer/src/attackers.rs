//! `trainer train-attackers`: the learned opponents, the paper's middle
//! curriculum stage, trained by this trainer with the roles swapped. The
//! attackers' plan ([`sim::AttackPlan`], twelve numbers that say where they
//! gather, when and from which bearings they strike, how many go in first as
//! decoys and how they dodge) is searched with the cross-entropy method
//! ([`crate::cem`]) on the attackers' win rate against one escort: the
//! current escort policy (a checkpoint, acting through the service's own
//! batched path; with `--planner`, that actor following the planner on
//! board, the fleet's whole policy, [`crate::planner::evaluate_on_board`])
//! or a scripted escort. Every candidate plays the same fresh
//! search episodes; search seeds never meet the evaluation seeds. The result
//! is an attacker file (the plan, this search, and the plan beside the rule
//! tactics against the escort it learned against and against the default
//! scripted escort); bundled in `sim-client/sim/attackers/`, it is an
//! `--opponent` of every binary.
//!
//! Why a plan and not a network: the escort side showed (BENCHMARKS.md
//! section 7) that per-tick actor-critic learning cannot resolve one tick's
//! action here, while a search over a few numbers that each change a whole
//! engagement learns in minutes. The attackers learn what their side of the
//! game depends on: the shape and timing of the raid.

use std::path::{Path, PathBuf};

use anyhow::Context;
use policy::Policy;
use serde::{Deserialize, Serialize};
use sim::opponents::OpponentConfig;
use sim::{AttackPlan, Baseline, Opponent, Scenario};

use crate::cem::{Iteration, Search};
use crate::eval::{controller_by_name, evaluate, Cell, Plan};
use crate::planner::PlannerConfig;
use crate::rollout::Controller;

fn quarter() -> f32 {
    0.25
}

/// What a search runs (also the `trainer train-attackers` options).
#[derive(Debug, Clone, Serialize, Deserialize, clap::Args)]
pub struct TrainOptions {
    /// The learned attacker's name (its `--opponent` name once bundled).
    #[arg(long)]
    pub name: String,
    /// The escort the attackers learn against: `policy` (the checkpoint)
    /// or a baseline by its `trainer eval` name (`scripted`,
    /// `scripted-tuned`, ...).
    #[arg(long, default_value = "policy")]
    pub escort: String,
    /// The escort policy's checkpoint (with `--escort policy`).
    #[arg(long, default_value = "checkpoints/default")]
    pub checkpoint: PathBuf,
    /// With `--escort policy`: the checkpoint's actor follows the planner on
    /// board rolling this doctrine (`tuned` or `tuned-charted`, the one the
    /// checkpoint encodes), the fleet's whole policy as `sim-client eval
    /// --planner` serves it, played in-process as `trainer plan-eval
    /// --policy` plays it. Each episode then costs the planner's rollouts
    /// (about 2 core-seconds at 4v3, against milliseconds without).
    #[arg(long)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planner: Option<String>,
    /// With `--planner`: its identification picks the raid's model from the
    /// rule tactics alone, as `sim-client eval --planner-rule-models`
    /// serves it (the planner on board until 2026-12-25); by default it
    /// also weighs the bundled learned attackers' plans, each on either
    /// side, and the attackers learn against the planner with that library.
    #[arg(long, requires = "planner")]
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub planner_rule_models: bool,
    /// An attacker file (this command's output) whose plan the search starts
    /// from, instead of the plain charge ([`AttackPlan::default`]); with
    /// `--iterations 0` this evaluates that plan.
    #[arg(long)]
    #[serde(default)]
    pub start: Option<PathBuf>,
    /// The search's first spread, as a share of each parameter's range.
    #[arg(long, default_value_t = 0.25)]
    #[serde(default = "quarter")]
    pub spread: f32,
    /// Scenario the attackers train on: a built-in name or a scenario file.
    #[arg(long, default_value = "4v3")]
    pub scenario: String,
    /// Candidates per iteration.
    #[arg(long, default_value_t = 16)]
    pub population: usize,
    /// Candidates kept to refit the distribution.
    #[arg(long, default_value_t = 4)]
    pub elites: usize,
    /// Iterations.
    #[arg(long, default_value_t = 10)]
    pub iterations: usize,
    /// Search episodes for each candidate, per iteration.
    #[arg(long, default_value_t = 48)]
    pub episodes: u64,
    /// Base of the search seeds (iteration `i` plays `episode_seed(search_seed + i, k)`),
    /// disjoint from the evaluation's.
    #[arg(long, default_value_t = 8_000_000)]
    pub search_seed: u64,
    /// Episodes per opponent of the final evaluation.
    #[arg(long, default_value_t = 300)]
    pub eval_episodes: u64,
    /// The final evaluation plays the plan only, not also the rule and
    /// adaptive attackers (with a costly escort, `--planner`, those are
    /// measured by `trainer plan-eval` or `sim-client eval --planner`).
    #[arg(long)]
    #[serde(default)]
    pub eval_plan_only: bool,
    /// Base seed of the final evaluation (`trainer eval`'s default, 2026).
    #[arg(long, default_value_t = 2026)]
    pub eval_seed: u64,
    /// Seed of the sampler.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Episodes in flight at once.
    #[arg(long, default_value_t = 64)]
    pub concurrency: usize,
}

/// An attacker file: the plan, how it was found and how it plays (the
/// simulator reads `plan`; the rest is the record).
#[derive(Debug, Clone, Serialize)]
pub struct AttackerFile {
    /// The learned attacker's name.
    pub name: String,
    /// The plan.
    pub plan: AttackPlan,
    /// The search that found it.
    pub options: TrainOptions,
    /// The scenario it was trained on, with its file's hash (absent from
    /// files written before scenario files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<sim::ScenarioId>,
    /// The escort checkpoint's version and weights hash, when the escort
    /// was a checkpoint's policy (what `options.checkpoint` held then).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub escort_checkpoint: Option<String>,
    /// The search's course.
    pub iterations: Vec<Iteration<AttackPlan>>,
    /// The escorts' side of the evaluation: the plan (opponent `plan`) and
    /// the rule and adaptive attackers against the trained-against escort
    /// and the default scripted escort, on the evaluation seeds.
    pub evaluation: Vec<Cell>,
}

/// The opponent flying `plan`, named `plan` in tables.
fn planned(plan: AttackPlan) -> Opponent {
    Opponent {
        name: "plan",
        config: OpponentConfig::Planned(plan),
    }
}

/// Runs the search, reporting each iteration to `on_iteration`. With
/// `progress` (`trainer train-attackers` gives [`crate::cem::progress_path`]
/// of its output) the search keeps where it stands in that file after every
/// candidate and resumes from it when it is there: a search against the
/// planner takes hours, longer than a session.
pub fn train(
    opts: &TrainOptions,
    progress: Option<&Path>,
    on_iteration: impl FnMut(&Iteration<AttackPlan>),
) -> anyhow::Result<AttackerFile> {
    anyhow::ensure!(
        !opts.name.is_empty()
            && opts
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-'),
        "the attacker's name must be letters, digits and '-', got {:?}",
        opts.name
    );
    anyhow::ensure!(
        opts.spread > 0.0 && opts.spread <= 1.0,
        "--spread must be in (0, 1], got {}",
        opts.spread
    );
    let scenario = Scenario::resolve(&opts.scenario)?;
    let controller = controller_by_name(&opts.escort)?;
    let (policy, version) = load_policy(&opts.checkpoint)?;
    anyhow::ensure!(
        opts.planner.is_some() || !opts.planner_rule_models,
        "--planner-rule-models narrows the planner's identification: give --planner too"
    );
    let on_board = match &opts.planner {
        None => None,
        Some(doctrine) => {
            anyhow::ensure!(
                controller.is_policy(),
                "--planner steers a checkpoint's actor: give --escort policy, not {:?}",
                opts.escort
            );
            let p = PlannerConfig {
                identify_learned: !opts.planner_rule_models,
                ..PlannerConfig::on_board_named(doctrine)?
            };
            crate::planner::ensure_follows(&policy, &version, &p)?;
            Some(p)
        }
    };
    let escort_checkpoint = controller.is_policy().then_some(version);
    // The escort's cells over `episodes` episodes per opponent.
    let escort_cells = |opponents: &[Opponent], episodes: u64, seed: u64| match &on_board {
        Some(p) => crate::planner::evaluate_on_board(
            &policy,
            p,
            &scenario.config,
            opponents,
            episodes,
            seed,
            threads(),
        ),
        None => evaluate(
            &policy,
            &Plan {
                scenario: &scenario.config,
                controllers: std::slice::from_ref(&controller),
                opponents,
                episodes,
                seed,
                capacity: opts.concurrency,
            },
            || (),
        ),
    };
    let search = Search {
        bounds: &AttackPlan::BOUNDS,
        population: opts.population,
        elites: opts.elites,
        iterations: opts.iterations,
        seed: opts.seed,
    };
    let start = match &opts.start {
        Some(path) => read_plan(path)?,
        None => AttackPlan::default(),
    };
    // What decides a candidate's score besides its plan: a progress file
    // resumes only the same search.
    let shape = serde_json::json!({
        "escort": opts.escort,
        "escort_checkpoint": escort_checkpoint,
        "planner": on_board,
        "scenario": [&scenario.config.name, &scenario.sha256],
        "episodes": opts.episodes,
        "search_seed": opts.search_seed,
    });
    let (plan, iterations) = search.run(
        start.to_array(),
        opts.spread,
        progress.map(|p| (p, shape)),
        |it, x| {
            let cells = escort_cells(
                &[planned(AttackPlan::from_array(*x))],
                opts.episodes,
                opts.search_seed + it as u64,
            )?;
            Ok(1.0 - overall(&cells)?)
        },
        AttackPlan::from_array,
        on_iteration,
    )?;
    plan.validate().map_err(|e| anyhow::anyhow!(e))?;
    let mut opponents = vec![planned(plan)];
    if !opts.eval_plan_only {
        opponents.extend(Opponent::all());
    }
    // The escort it learned against, then (in one batched pass) the policy
    // alone when that escort was the policy with the planner, and the
    // default scripted escort.
    let mut evaluation = match &on_board {
        Some(_) => escort_cells(&opponents, opts.eval_episodes, opts.eval_seed)?,
        None => Vec::new(),
    };
    let mut controllers = vec![controller.clone()];
    if controller != Controller::baseline(Baseline::Scripted) {
        controllers.push(Controller::baseline(Baseline::Scripted));
    }
    evaluation.extend(evaluate(
        &policy,
        &Plan {
            scenario: &scenario.config,
            controllers: &controllers,
            opponents: &opponents,
            episodes: opts.eval_episodes,
            seed: opts.eval_seed,
            capacity: opts.concurrency,
        },
        || (),
    )?);
    Ok(AttackerFile {
        name: opts.name.clone(),
        plan,
        options: opts.clone(),
        scenario: Some(scenario.id()),
        escort_checkpoint,
        iterations,
        evaluation,
    })
}

/// Episodes the planner's plays run at once: one per core.
fn threads() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// The escorts' pooled win rate of an evaluation of one controller.
fn overall(cells: &[Cell]) -> anyhow::Result<f64> {
    cells
        .iter()
        .find(|c| c.opponent == "overall")
        .map(|c| c.metrics.win_rate.value)
        .context("an evaluation without its overall cell")
}

/// The plan of an attacker file.
fn read_plan(path: &Path) -> anyhow::Result<AttackPlan> {
    let json =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    AttackPlan::from_attacker_file(&json).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// The checkpoint's policy, and `version (sha256 WEIGHTS)` to record it by.
fn load_policy(dir: &Path) -> anyhow::Result<(Policy, String)> {
    let ck = policy::checkpoint::load(dir, &candle_core::Device::Cpu)
        .with_context(|| format!("cannot load the escort checkpoint {}", dir.display()))?;
    let id = format!(
        "{} (sha256 {})",
        ck.manifest.version, ck.manifest.weights_sha256
    );
    Ok((ck.policy, id))
}
