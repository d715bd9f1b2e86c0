//! `sim-client eval`: E episodes per opponent under one controller (an
//! in-process baseline, or the policy service over gRPC with many swarms in
//! flight at once), aggregated into the paper's Table 2 columns with 95%
//! intervals, plus what the service answered (model versions, modes, errors,
//! round-trip latency).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use serde::Serialize;
use sim::planner::{OnBoard, PlannerConfig};
use sim::{Env, EpisodeSummary, MetricsSummary, Scenario};
use wire::lock;

use crate::client::PolicyClient;
use crate::convert::EpisodeInfo;
use crate::runner::{run_episode, ControllerKind, Driver, NoObserver, ServiceTally};
use crate::setup;
use sim::Opponent;

/// What an evaluation runs.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// The scenario (a built-in one or a file).
    pub scenario: Scenario,
    /// Opponents, each evaluated for `episodes` episodes.
    pub opponents: Vec<Opponent>,
    /// Episodes per opponent.
    pub episodes: u64,
    /// The index of each opponent's first episode: episodes
    /// `first_episode..first_episode + episodes` run, so a later run can
    /// extend an earlier one on the same seeds without repeating it.
    pub first_episode: u64,
    /// Base seed (episode k uses [`sim::episode_seed`]`(seed, k)`, the same
    /// episodes for every opponent and controller).
    pub seed: u64,
    /// Who drives the escorts.
    pub controller: ControllerKind,
    /// Stop episodes after this many ticks (counted as not won), for quick runs.
    pub max_ticks: Option<u64>,
    /// Episodes in flight at once (each its own swarm).
    pub concurrency: usize,
    /// Draw a progress bar on a terminal.
    pub progress: bool,
    /// The planner on board, deciding the escorts' tasking that every `Act`
    /// carries (the policy controller only).
    pub planner: Option<PlannerConfig>,
}

/// What the planner on board did over an evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerSummary {
    /// Its base doctrine (the one its branches roll, which the served
    /// actor must imitate).
    pub doctrine: String,
    /// Ticks between decisions.
    pub period_ticks: u64,
    /// Decisions made (more than the doctrine's own plan on the table).
    pub decisions: u64,
    /// Decisions that left the doctrine's own plan.
    pub departures: u64,
    /// Decision ticks per model the planner identified from the tracks.
    pub identified: BTreeMap<String, u64>,
}

impl PlannerSummary {
    fn add(&mut self, p: &OnBoard) {
        self.decisions += u64::from(p.decisions());
        self.departures += u64::from(p.departures());
        for (model, n) in p.identified_counts() {
            *self.identified.entry(model).or_default() += u64::from(n);
        }
    }
}

/// One opponent's row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct EvalRow {
    /// Opponent name.
    pub opponent: String,
    /// The metrics over its episodes.
    pub metrics: MetricsSummary,
    /// Episodes cut at the tick limit.
    pub truncated: u64,
}

/// Latency summary, milliseconds.
#[derive(Debug, Clone, Serialize)]
pub struct LatencySummary {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Maximum.
    pub max_ms: f64,
}

impl LatencySummary {
    /// From a histogram of microseconds.
    pub fn from_us(h: &hdrhistogram::Histogram<u64>) -> LatencySummary {
        let ms = |us: u64| us as f64 / 1000.0;
        LatencySummary {
            count: h.len(),
            p50_ms: ms(h.value_at_quantile(0.5)),
            p99_ms: ms(h.value_at_quantile(0.99)),
            max_ms: ms(h.max()),
        }
    }
}

/// The result of an evaluation (also its JSON form).
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Scenario name.
    pub scenario: String,
    /// SHA-256 of the scenario's file (with its GeoJSON), hex.
    pub scenario_sha256: String,
    /// Controller name.
    pub controller: String,
    /// Base seed.
    pub seed: u64,
    /// Episodes per opponent.
    pub episodes_per_opponent: u64,
    /// Each opponent's first episode index.
    pub first_episode: u64,
    /// Tick limit, if any.
    pub max_ticks: Option<u64>,
    /// One row per opponent.
    pub rows: Vec<EvalRow>,
    /// All episodes together.
    pub pooled: MetricsSummary,
    /// Mean win rate over the rule-tactic rows (the calibration's headline), if any.
    pub rule_mean_win_rate: Option<f64>,
    /// Answers per model version.
    pub model_versions: BTreeMap<String, u64>,
    /// Answers with an empty model version.
    pub missing_model_version: u64,
    /// Answers per mode.
    pub modes: BTreeMap<String, u64>,
    /// Answers in FALLBACK mode.
    pub fallback: u64,
    /// Failed calls per error label.
    pub errors: BTreeMap<String, u64>,
    /// Client-side round trip per tick.
    pub act_latency: LatencySummary,
    /// Ticks stepped in all.
    pub ticks: u64,
    /// Wall-clock time, s.
    pub wall_s: f64,
    /// What the planner on board did, when one decided the tasking.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub planner: Option<PlannerSummary>,
    /// Every episode, in job order (opponent, then index): what a paired
    /// comparison of two controllers on the same seeds reads.
    pub episodes: Vec<EpisodeRecord>,
}

/// One episode of an evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRecord {
    /// Its opponent.
    pub opponent: String,
    /// Its index within the opponent's episodes (seed `episode_seed(seed, k)`).
    pub k: u64,
    /// The simulator's summary (seed, outcome, damage, contacts, ...).
    pub summary: EpisodeSummary,
    /// Answers per mode in this episode.
    pub modes: BTreeMap<String, u64>,
}

struct Job {
    opponent: usize,
    k: u64,
}

/// Runs the evaluation. `client` is needed for the policy controller.
pub async fn run(cfg: &EvalConfig, client: Option<PolicyClient>) -> anyhow::Result<EvalReport> {
    anyhow::ensure!(cfg.episodes > 0, "--episodes must be positive");
    anyhow::ensure!(cfg.concurrency > 0, "--concurrency must be positive");
    let t0 = Instant::now();
    let jobs: Arc<Vec<Job>> = Arc::new(
        (0..cfg.opponents.len())
            .flat_map(|o| {
                (cfg.first_episode..cfg.first_episode + cfg.episodes)
                    .map(move |k| Job { opponent: o, k })
            })
            .collect(),
    );
    let next = Arc::new(AtomicU64::new(0));
    let bar = crate::progress::bar(jobs.len() as u64, "episodes", cfg.progress);
    let run_id = setup::run_id();
    let workers = cfg.concurrency.min(jobs.len());
    let planned = cfg.planner.as_ref().map(|p| {
        Arc::new(Mutex::new(PlannerSummary {
            doctrine: p.doctrine_name().to_string(),
            period_ticks: p.period_ticks,
            decisions: 0,
            departures: 0,
            identified: BTreeMap::new(),
        }))
    });
    let mut handles = Vec::with_capacity(workers);
    for w in 0..workers {
        let jobs = jobs.clone();
        let next = next.clone();
        let cfg = cfg.clone();
        let client = client.clone();
        let bar = bar.clone();
        let planned = planned.clone();
        let swarm_id = format!("eval-{run_id}-{w}");
        handles.push(tokio::spawn(async move {
            let mut envs: BTreeMap<usize, Env> = BTreeMap::new();
            let mut done = Vec::new();
            loop {
                let j = next.fetch_add(1, Ordering::Relaxed) as usize;
                let Some(job) = jobs.get(j) else { break };
                let opp = cfg.opponents[job.opponent];
                let mut scenario = cfg.scenario.against(&opp);
                scenario.swarm_id.clone_from(&swarm_id);
                let seed = sim::episode_seed(cfg.seed, job.k);
                let env = match envs.entry(job.opponent) {
                    std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                    std::collections::btree_map::Entry::Vacant(v) => {
                        v.insert(Env::new(scenario.clone(), seed)?)
                    }
                };
                env.reset(seed);
                let mut driver = Driver::new(cfg.controller, &scenario, seed, client.as_ref())?;
                if let Some(p) = &cfg.planner {
                    driver = driver.planning(OnBoard::new(&scenario, p.clone())?)?;
                }
                let info = EpisodeInfo {
                    index: j as u64,
                    seed,
                    swarm_id: swarm_id.clone(),
                    episode_id: format!(
                        "{}-{}-{}-{seed:016x}",
                        cfg.scenario.name(),
                        opp.name,
                        job.k
                    ),
                    opponent: opp.name.to_string(),
                    controller: cfg.controller.name().to_string(),
                };
                let f = run_episode(env, &mut driver, info, cfg.max_ticks, &mut NoObserver).await?;
                bar.inc(1);
                if let (Some(p), Some(s)) = (driver.planner(), &planned) {
                    lock(s).add(p);
                }
                done.push((job.opponent, job.k, f));
            }
            anyhow::Ok(done)
        }));
    }
    let mut finished = Vec::with_capacity(jobs.len());
    for h in handles {
        finished.extend(h.await??);
    }
    bar.finish_and_clear();
    // Aggregate in job order, so the report does not depend on scheduling.
    finished.sort_by_key(|(o, k, _)| (*o, *k));
    let mut tally = ServiceTally::default();
    let mut rows = Vec::new();
    let mut all: Vec<EpisodeSummary> = Vec::new();
    let mut ticks = 0;
    let episodes = finished
        .iter()
        .map(|(o, k, f)| EpisodeRecord {
            opponent: cfg.opponents[*o].name.to_string(),
            k: *k,
            summary: f.summary,
            modes: f.tally.modes.clone(),
        })
        .collect();
    for (o, opp) in cfg.opponents.iter().enumerate() {
        let mine: Vec<_> = finished.iter().filter(|(x, _, _)| *x == o).collect();
        let eps: Vec<EpisodeSummary> = mine.iter().map(|(_, _, f)| f.summary).collect();
        for (_, _, f) in &mine {
            tally.merge(&f.tally);
            ticks += f.summary.steps;
        }
        all.extend(&eps);
        rows.push(EvalRow {
            opponent: opp.name.to_string(),
            metrics: MetricsSummary::from_episodes(&eps),
            truncated: mine.iter().filter(|(_, _, f)| f.truncated).count() as u64,
        });
    }
    let rule: Vec<f64> = rows
        .iter()
        .zip(&cfg.opponents)
        .filter(|(_, o)| o.is_rule())
        .map(|(r, _)| r.metrics.win_rate.value)
        .collect();
    Ok(EvalReport {
        scenario: cfg.scenario.name().to_string(),
        scenario_sha256: cfg.scenario.sha256.clone(),
        controller: cfg.controller.name().to_string(),
        seed: cfg.seed,
        episodes_per_opponent: cfg.episodes,
        first_episode: cfg.first_episode,
        max_ticks: cfg.max_ticks,
        rows,
        pooled: MetricsSummary::from_episodes(&all),
        rule_mean_win_rate: (!rule.is_empty())
            .then(|| rule.iter().sum::<f64>() / rule.len() as f64),
        fallback: tally.fallbacks(),
        model_versions: tally.versions.clone(),
        missing_model_version: tally.missing_version,
        modes: tally.modes.clone(),
        errors: tally.errors.clone(),
        act_latency: LatencySummary::from_us(&tally.latency_us),
        ticks,
        wall_s: t0.elapsed().as_secs_f64(),
        planner: planned.map(|p| lock(&p).clone()),
        episodes,
    })
}

fn pct(i: &sim::Interval) -> String {
    format!(
        "{:5.1}% [{:5.1}, {:5.1}]",
        100.0 * i.value,
        100.0 * i.lo,
        100.0 * i.hi
    )
}

fn num(i: &sim::Interval, prec: usize) -> String {
    format!("{:.p$} [{:.p$}, {:.p$}]", i.value, i.lo, i.hi, p = prec)
}

/// The report as a Markdown table (Table 2's columns) plus the service tally.
pub fn render(r: &EvalReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# eval: {} scenario, controller {}{}, {} episodes per opponent{}, seed {}{}; 95% intervals",
        r.scenario,
        r.controller,
        r.planner
            .as_ref()
            .map(|p| format!(" following the planner on board ({})", p.doctrine))
            .unwrap_or_default(),
        r.episodes_per_opponent,
        if r.first_episode > 0 {
            format!(
                " (indices {}..{})",
                r.first_episode,
                r.first_episode + r.episodes_per_opponent
            )
        } else {
            String::new()
        },
        r.seed,
        r.max_ticks
            .map(|m| format!(", cut at {m} ticks"))
            .unwrap_or_default()
    );
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "| opponent | win rate | avg HVU damage | friendly coll./100 steps | opp. destruction | double-team rate | steps/ep |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    let line = |s: &mut String, name: &str, m: &MetricsSummary| {
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {} | {} | {:.0} |",
            pct(&m.win_rate),
            num(&m.avg_hvu_damage, 1),
            num(&m.friendly_collisions_per_100_steps, 3),
            pct(&m.opponent_destruction_rate),
            pct(&m.double_team_rate),
            m.steps_per_episode.value
        );
    };
    for row in &r.rows {
        line(&mut s, &row.opponent, &row.metrics);
    }
    if r.rows.len() > 1 {
        line(&mut s, "**pooled**", &r.pooled);
    }
    if let (Some(m), true) = (r.rule_mean_win_rate, r.rows.len() > 1) {
        let _ = writeln!(
            s,
            "\nmean win rate over the rule tactics: {:.1}%",
            100.0 * m
        );
    }
    let _ = writeln!(s);
    let versions: Vec<String> = r
        .model_versions
        .iter()
        .map(|(v, n)| format!("{v} ({n} answers)"))
        .collect();
    let _ = writeln!(s, "model versions: {}", versions.join(", "));
    let modes: Vec<String> = r.modes.iter().map(|(m, n)| format!("{m} {n}")).collect();
    let _ = writeln!(
        s,
        "modes: {}; FALLBACK answers: {}; answers without a model version: {}",
        modes.join(", "),
        r.fallback,
        r.missing_model_version
    );
    if r.errors.is_empty() {
        let _ = writeln!(s, "errors: none");
    } else {
        let errs: Vec<String> = r.errors.iter().map(|(e, n)| format!("{e} {n}")).collect();
        let _ = writeln!(s, "errors: {}", errs.join(", "));
    }
    if let Some(p) = &r.planner {
        let named: Vec<String> = p
            .identified
            .iter()
            .filter(|(_, n)| **n > 0)
            .map(|(t, n)| format!("{t} {n}"))
            .collect();
        let _ = writeln!(
            s,
            "planner on board: {} decisions (one every {} ticks while a threat is engaged), {} \
             leaving the doctrine's own plan; tactic identified from the tracks at decision \
             ticks: {}",
            p.decisions,
            p.period_ticks,
            p.departures,
            named.join(", ")
        );
    }
    let _ = writeln!(
        s,
        "act round trip: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms over {} ticks; {} ticks in {:.1} s ({:.0} ticks/s)",
        r.act_latency.p50_ms,
        r.act_latency.p99_ms,
        r.act_latency.max_ms,
        r.act_latency.count,
        r.ticks,
        r.wall_s,
        r.ticks as f64 / r.wall_s.max(1e-9)
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::Baseline;

    fn eval(first_episode: u64, episodes: u64) -> EvalReport {
        let cfg = EvalConfig {
            scenario: Scenario::resolve(sim::Preset::V4v3.name()).unwrap(),
            opponents: Opponent::parse_list("decoy-flank,pack").unwrap(),
            episodes,
            first_episode,
            seed: 11,
            controller: ControllerKind::Baseline(Baseline::ScriptedTuned),
            max_ticks: Some(300),
            concurrency: 2,
            progress: false,
            planner: None,
        };
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(run(&cfg, None)).expect("in-process eval")
    }

    /// `--first-episode` runs the later indices of the same seeds, so two
    /// runs together are the one longer run, episode for episode.
    #[test]
    fn a_run_from_a_first_episode_extends_an_earlier_one() {
        let whole = eval(0, 3);
        let rest = eval(2, 1);
        assert_eq!(rest.first_episode, 2);
        assert_eq!(rest.episodes.len(), 2);
        for e in &rest.episodes {
            assert_eq!(e.k, 2);
            let same = whole
                .episodes
                .iter()
                .find(|w| w.opponent == e.opponent && w.k == 2)
                .expect("the longer run has index 2");
            assert_eq!(e.summary, same.summary, "{}", e.opponent);
        }
        assert!(
            render(&rest).contains("(indices 2..3)"),
            "{}",
            render(&rest)
        );
    }
}
