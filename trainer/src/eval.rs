//! Evaluation on fixed seeds: the learned policy and the baselines against
//! each opponent, the paper's metrics with 95% intervals. Episode `k` of
//! every cell uses [`sim::episode_seed`]`(seed, k)`, the seeds
//! `sim-client eval` uses, so every controller meets the same episodes.

use std::collections::BTreeMap;

use policy::Policy;
use serde::Serialize;
use sim::{episode_seed, Opponent};
use sim::{EpisodeSummary, MetricsSummary, ScenarioConfig};

use crate::rollout::{Controller, EpisodeSpec, Fleet};

/// One cell of the table: a controller against an opponent.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    /// `policy`, `scripted`, `random`, ...
    pub controller: String,
    /// The opponent's name, or `overall` for all opponents pooled.
    pub opponent: String,
    /// The metrics.
    pub metrics: MetricsSummary,
}

/// What `trainer eval --json` writes: the cells and what they were run on.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The scenario's name, source and hash.
    pub scenario: sim::ScenarioId,
    /// The checkpoint's version.
    pub checkpoint_version: String,
    /// Base seed of the episodes.
    pub seed: u64,
    /// Episodes per cell.
    pub episodes: u64,
    /// One cell per (controller, opponent), plus `overall` per controller.
    pub cells: Vec<Cell>,
}

/// The controller a table name means (the inverse of [`Controller::name`]):
/// `policy` or a baseline's name.
pub fn controller_by_name(name: &str) -> anyhow::Result<Controller> {
    match name {
        "policy" => Ok(Controller::Policy),
        other => sim::Baseline::ALL
            .into_iter()
            .find(|b| b.name() == other)
            .map(Controller::baseline)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "unknown controller {other:?} (policy, scripted, scripted-tuned, scripted-tuned-chart, random, no-escorts)"
                )
            }),
    }
}

/// What an evaluation runs: `episodes` episodes per opponent for each
/// controller, `capacity` episodes at a time.
#[derive(Debug, Clone, Copy)]
pub struct Plan<'a> {
    /// The scenario (its opponent is replaced by each of `opponents`).
    pub scenario: &'a ScenarioConfig,
    /// Who drives the escorts.
    pub controllers: &'a [Controller],
    /// The attackers.
    pub opponents: &'a [Opponent],
    /// Episodes per (controller, opponent) cell.
    pub episodes: u64,
    /// Base seed of the episodes.
    pub seed: u64,
    /// Episodes in flight at once (policy episodes act in one batched forward).
    pub capacity: usize,
}

/// Runs `plan` and returns one cell per (controller, opponent) plus an
/// `overall` cell per controller. `on_episode` is called as episodes end
/// (for progress).
pub fn evaluate(
    policy: &Policy,
    plan: &Plan<'_>,
    mut on_episode: impl FnMut(),
) -> anyhow::Result<Vec<Cell>> {
    let Plan {
        scenario,
        controllers,
        opponents,
        episodes,
        seed,
        capacity,
    } = *plan;
    let mut cells = Vec::new();
    for controller in controllers {
        let specs: Vec<EpisodeSpec> = opponents
            .iter()
            .flat_map(|o| {
                (0..episodes).map(move |k| EpisodeSpec {
                    opponent: *o,
                    seed: episode_seed(seed, k),
                    controller: controller.clone(),
                    record: false,
                    labeller: None,
                })
            })
            .collect();
        let mut by_opponent: BTreeMap<&str, Vec<EpisodeSummary>> = BTreeMap::new();
        let mut fleet = Fleet::new(scenario, capacity);
        fleet.run_all(specs, policy, |f| {
            by_opponent
                .entry(f.spec.opponent.name)
                .or_default()
                .push(f.summary);
            on_episode();
        })?;
        let mut all = Vec::new();
        for o in opponents {
            let mut eps = by_opponent.remove(o.name).unwrap_or_default();
            eps.sort_by_key(|e| e.seed);
            cells.push(Cell {
                controller: controller.name().into(),
                opponent: o.name.into(),
                metrics: MetricsSummary::from_episodes(&eps),
            });
            all.extend(eps);
        }
        cells.push(Cell {
            controller: controller.name().into(),
            opponent: "overall".into(),
            metrics: MetricsSummary::from_episodes(&all),
        });
    }
    Ok(cells)
}

/// A Markdown table: one row per opponent, win rate and HVU damage per controller.
pub fn render(cells: &[Cell]) -> String {
    let mut controllers: Vec<&str> = Vec::new();
    let mut opponents: Vec<&str> = Vec::new();
    for c in cells {
        if !controllers.contains(&c.controller.as_str()) {
            controllers.push(&c.controller);
        }
        if !opponents.contains(&c.opponent.as_str()) {
            opponents.push(&c.opponent);
        }
    }
    let mut s = String::from("| opponent |");
    for c in &controllers {
        s += &format!(" {c} win % [95% CI] | {c} HVU damage |");
    }
    s += "\n|---|";
    s += &"---|---|".repeat(controllers.len());
    s += "\n";
    for o in &opponents {
        s += &format!("| {o} |");
        for c in &controllers {
            match cells
                .iter()
                .find(|x| x.controller == *c && x.opponent == *o)
            {
                Some(x) => {
                    let w = &x.metrics.win_rate;
                    let d = &x.metrics.avg_hvu_damage;
                    s += &format!(
                        " {:.1} [{:.1}, {:.1}] (n={}) | {:.1} [{:.1}, {:.1}] |",
                        100.0 * w.value,
                        100.0 * w.lo,
                        100.0 * w.hi,
                        w.n,
                        d.value,
                        d.lo,
                        d.hi
                    );
                }
                None => s += " - | - |",
            }
        }
        s += "\n";
    }
    s
}

/// Manifest metrics of a policy evaluation: `win_rate.OPPONENT`,
/// `hvu_damage.OPPONENT` (and `.overall`).
pub fn manifest_metrics(cells: &[Cell]) -> BTreeMap<String, f64> {
    let mut m = BTreeMap::new();
    for c in cells.iter().filter(|c| c.controller == "policy") {
        m.insert(format!("win_rate.{}", c.opponent), c.metrics.win_rate.value);
        m.insert(
            format!("hvu_damage.{}", c.opponent),
            c.metrics.avg_hvu_damage.value,
        );
    }
    m
}
