//! `trainer tune-doctrine`: the cross-entropy method ([`crate::cem`]) over
//! the scripted escort's ten doctrine constants
//! ([`domain::tactics::Doctrine`]) on win rate, optionally less a weight
//! times the HVU's mean damage ([`TuneOptions::damage_weight`]). Each iteration plays every
//! candidate on the same fresh search episodes (common random numbers, so
//! candidates are compared on equal footing). Search seeds come from `search_seed` and never meet the
//! evaluation seeds; the result is then evaluated beside the default doctrine
//! on `eval_seed`, episode for episode, and written as a doctrine file.

use std::path::Path;

use anyhow::Context;
use domain::tactics::Doctrine;
use serde::{Deserialize, Serialize};
use sim::Opponent;
use sim::{EscortController, MetricsSummary, Scenario, ScriptedEscort};

use crate::cem::{Iteration, Search};

/// Lower and upper bounds of each parameter (order of [`Doctrine::NAMES`]).
const BOUNDS: [(f32, f32); 10] = [
    (800.0, 5_000.0),   // engage radius
    (0.02, 0.5),        // pursuit gain
    (0.0, 1.5),         // side offset
    (0.0, 2_000.0),     // lead offset
    (150.0, 1_200.0),   // formation radius
    (1_000.0, 6_000.0), // leash
    (0.0, 1_500.0),     // stickiness
    (20.0, 200.0),      // separation
    (0.5, 6.2),         // spread
    (0.0, 30.0),        // HVU lead
];

/// What a search runs (also the `trainer tune-doctrine` options).
#[derive(Debug, Clone, Serialize, Deserialize, clap::Args)]
pub struct TuneOptions {
    /// Scenario the doctrine is tuned on: a built-in name or a scenario
    /// file (`--opponent scenario` plays the file's own opponent).
    #[arg(long, default_value = "4v3")]
    pub scenario: String,
    /// Opponents the doctrine is tuned and evaluated against (`all`, or a
    /// comma-separated list of `--opponent` names: one name tunes a
    /// doctrine for that opponent alone).
    #[arg(long, default_value = "all")]
    #[serde(default = "all_opponents")]
    pub opponent: String,
    /// A doctrine file (this command's output) whose doctrine the search
    /// starts from, with a tenth of each parameter's range as its spread
    /// instead of a quarter around the default doctrine.
    #[arg(long)]
    #[serde(default)]
    pub start: Option<std::path::PathBuf>,
    /// Candidates per iteration.
    #[arg(long, default_value_t = 24)]
    pub population: usize,
    /// Candidates kept to refit the distribution.
    #[arg(long, default_value_t = 6)]
    pub elites: usize,
    /// Iterations.
    #[arg(long, default_value_t = 15)]
    pub iterations: usize,
    /// Search episodes per opponent for each candidate, per iteration.
    #[arg(long, default_value_t = 16)]
    pub episodes_per_opponent: u64,
    /// Base of the search seeds (iteration `i` plays `episode_seed(search_seed + i, k)`),
    /// disjoint from the evaluation's.
    #[arg(long, default_value_t = 7_000_000)]
    pub search_seed: u64,
    /// Episodes per opponent of the final evaluation.
    #[arg(long, default_value_t = 1000)]
    pub eval_episodes: u64,
    /// Base seed of the final evaluation (`trainer eval`'s default, 2026).
    #[arg(long, default_value_t = 2026)]
    pub eval_seed: u64,
    /// Seed of the sampler.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Weight of the HVU's mean damage in a candidate's score, per 100
    /// points: the score is `win rate - damage_weight * mean damage / 100`.
    /// 0 tunes on win rate alone; above 0 the search also prefers the
    /// doctrine that lets fewer attackers fire on the HVU in the episodes
    /// it wins (the damage rate the safety monitor engages on).
    #[arg(long, default_value_t = 0.0)]
    #[serde(default)]
    pub damage_weight: f64,
}

fn all_opponents() -> String {
    "all".into()
}

/// One row of the final evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Evaluated {
    /// `scripted` (default doctrine) or `scripted-tuned`.
    pub controller: String,
    /// The opponent, or `overall`.
    pub opponent: String,
    /// Win rate with its 95% Wilson interval, and the rest of the metrics.
    pub metrics: MetricsSummary,
}

/// A doctrine file: the tuned doctrine, how it was found and how it plays.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DoctrineFile {
    /// The tuned doctrine.
    pub doctrine: Doctrine,
    /// The search that found it.
    pub options: TuneOptions,
    /// The scenario it was tuned on, with its file's hash (absent from
    /// files written before scenario files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<sim::ScenarioId>,
    /// The search's course.
    pub iterations: Vec<Iteration<Doctrine>>,
    /// Tuned and default doctrines on the evaluation seeds.
    pub evaluation: Vec<Evaluated>,
}

/// Episodes of `doctrine` against each opponent, pooled and per opponent.
fn play(
    scenario: &Scenario,
    doctrine: Doctrine,
    opponents: &[Opponent],
    episodes: u64,
    base_seed: u64,
) -> anyhow::Result<(MetricsSummary, Vec<(String, MetricsSummary)>)> {
    let mut all = Vec::new();
    let mut per = Vec::new();
    for o in opponents {
        let cfg = scenario.against(o);
        let (m, eps) = sim::evaluate(&cfg, episodes, base_seed, |_| {
            Box::new(ScriptedEscort::with_doctrine(&cfg, doctrine))
                as Box<dyn EscortController + Send>
        })?;
        per.push((o.name.to_string(), m));
        all.extend(eps);
    }
    Ok((MetricsSummary::from_episodes(&all), per))
}

/// Runs the search, reporting each iteration to `on_iteration`; with
/// `progress`, resumable from that file ([`crate::attackers::train`]).
pub fn tune(
    opts: &TuneOptions,
    progress: Option<&std::path::Path>,
    on_iteration: impl FnMut(&Iteration<Doctrine>),
) -> anyhow::Result<DoctrineFile> {
    anyhow::ensure!(
        opts.damage_weight.is_finite() && opts.damage_weight >= 0.0,
        "damage_weight must be a finite number >= 0, not {}",
        opts.damage_weight
    );
    let scenario = Scenario::resolve(&opts.scenario)?;
    let opponents = scenario.opponents(&opts.opponent)?;
    // From the default doctrine with a spread of a quarter of each
    // parameter's range, or from a tuned one with a tenth.
    let (start, share) = match &opts.start {
        Some(path) => (read(path)?.doctrine, 0.1),
        None => (Doctrine::default(), 0.25),
    };
    let search = Search {
        bounds: &BOUNDS,
        population: opts.population,
        elites: opts.elites,
        iterations: opts.iterations,
        seed: opts.seed,
    };
    // What decides a candidate's score besides its doctrine: a progress
    // file resumes only the same search.
    let shape = serde_json::json!({
        "scenario": [&scenario.config.name, &scenario.sha256],
        "opponents": opponents.iter().map(|o| o.name).collect::<Vec<_>>(),
        "episodes_per_opponent": opts.episodes_per_opponent,
        "search_seed": opts.search_seed,
        "damage_weight": opts.damage_weight,
    });
    let (doctrine, iterations) = search.run(
        start.to_array(),
        share,
        progress.map(|p| (p, shape)),
        |it, x| {
            let search_seed = opts.search_seed + it as u64;
            let (m, _) = play(
                &scenario,
                Doctrine::from_array(*x),
                &opponents,
                opts.episodes_per_opponent,
                search_seed,
            )?;
            Ok(m.win_rate.value - opts.damage_weight * m.avg_hvu_damage.value / 100.0)
        },
        Doctrine::from_array,
        on_iteration,
    )?;
    doctrine.validate().map_err(|e| anyhow::anyhow!(e))?;
    let mut evaluation = Vec::new();
    for (name, d) in [
        ("scripted-tuned", doctrine),
        ("scripted", Doctrine::default()),
    ] {
        let (overall, per) = play(&scenario, d, &opponents, opts.eval_episodes, opts.eval_seed)?;
        for (opponent, metrics) in per {
            evaluation.push(Evaluated {
                controller: name.into(),
                opponent,
                metrics,
            });
        }
        evaluation.push(Evaluated {
            controller: name.into(),
            opponent: "overall".into(),
            metrics: overall,
        });
    }
    Ok(DoctrineFile {
        doctrine,
        options: opts.clone(),
        scenario: Some(scenario.id()),
        iterations,
        evaluation,
    })
}

/// Reads a doctrine file written by [`write`].
pub fn read(path: &Path) -> anyhow::Result<DoctrineFile> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_slice(&bytes)
        .with_context(|| format!("{} is not a doctrine file", path.display()))
}
