//! `trainer plan-eval`: the rollout planner over the doctrine's discrete
//! decisions, and the ceiling probe it measures (issue 28, step 1).
//!
//! The base policy is the scripted escort with the tuned doctrine. Every
//! `period_ticks` ticks of a real episode the planner lists candidate
//! plans ([`Candidate`]: each a [`domain::tactics::Tasking`] held for the
//! next period, the doctrine's guidance, screen and separation unchanged),
//! and scores each by rollouts on branched copies of the simulator
//! ([`sim::Env`]'s `Clone` and [`sim::Env::reseed`]): the plan for one
//! period, then the doctrine to the end of the episode (or to a horizon),
//! over `reseeds` futures shared by every candidate (common random
//! numbers). It keeps the doctrine unless the best candidate's mean score
//! beats the doctrine's by more than `margin` on those same futures.
//!
//! The planner sees the simulator's hidden state (it branches the true
//! world), so what it wins is an upper bound on what a policy can learn
//! from these choices, not a policy. Each episode is played twice on the
//! same seed, by the doctrine alone and by the planner, so the two are
//! compared episode for episode (McNemar's exact test on the discordant
//! pairs). Each play also records its leak: the first attacker to come
//! within weapon range of the HVU, from where, with what around it, and
//! what every escort was tasked with at that tick (the loss taxonomy).
//!
//! Results are one JSON file per (scenario, opponent) under the output
//! directory, skipped when present with the same options (so a stopped run
//! resumes), and a `ceiling.md` rendered from what is there.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::{ensure, Context};

use crate::plans::{Candidate, Label};
use domain::tactics::{Doctrine, Role, Tasking};
use serde::{Deserialize, Serialize};
use sim::metrics::{mean_interval, wilson};
pub use sim::planner::{AttackerModel, Identifier, PlannerConfig};
use sim::{
    episode_seed, Env, EpisodeSummary, Opponent, Outcome, Preset, ScenarioConfig, ScriptedEscort,
};

/// How far before a leak the taxonomy looks at the tasks, ticks (10 s):
/// at the leak itself the leaker is the closest threat, so the doctrine
/// has just put its double team on it.
pub const LOOKBACK_TICKS: usize = 50;

/// The first attacker to reach weapon range of the HVU in a play.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Leak {
    /// Its index among the scenario's attackers.
    pub attacker: usize,
    /// The tick it came within weapon range.
    pub tick: u64,
    /// Its bearing from the HVU relative to the HVU's heading, degrees
    /// (0 ahead, 90 to port, -90 to starboard, 180 astern).
    pub bearing_deg: f32,
    /// Attackers alive at that tick (itself included).
    pub alive: usize,
    /// Escorts tasked on its track at that tick (0, 1, or 2 for a double team).
    pub pursuers: usize,
    /// Distance from it to the nearest escort, m.
    pub nearest_escort_m: f32,
    /// What each escort was doing: `primary`/`second` with the rank of its
    /// threat (`primary:r0`), or `screen`.
    pub escorts: Vec<String>,
    /// Escorts tasked on it [`LOOKBACK_TICKS`] earlier (or at the first
    /// tick, if the leak came sooner).
    pub pursuers_before: usize,
    /// Its distance to the HVU then, m.
    pub distance_before_m: f32,
    /// Its rank among the threats then (`None`: not yet within the engage
    /// radius, or not tracked).
    pub rank_before: Option<usize>,
    /// What each escort was doing then.
    pub escorts_before: Vec<String>,
}

/// One tick of a play as the taxonomy needs it: the picture acted on, the
/// fused tracks, and where each attacker truly was.
#[derive(Debug, Clone)]
struct Snapshot {
    intents: Vec<domain::tactics::Intent>,
    tracks: Vec<domain::AttackerKinematics>,
    truth: Vec<(bool, domain::Vec2)>,
    hvu: domain::Vec2,
}

impl Snapshot {
    fn of(env: &Env, intents: Vec<domain::tactics::Intent>) -> Snapshot {
        let w = env.world();
        Snapshot {
            intents,
            tracks: env.observation().attackers.clone(),
            truth: w
                .attackers
                .iter()
                .map(|a| {
                    (
                        a.alive,
                        domain::Vec2::new(a.boat.position.x, a.boat.position.y),
                    )
                })
                .collect(),
            hvu: domain::Vec2::new(w.hvu.boat.position.x, w.hvu.boat.position.y),
        }
    }

    /// The track standing for attacker `j`: the fused track nearest its
    /// true position.
    fn track_of(&self, j: usize) -> Option<u32> {
        let p = self.truth[j].1;
        self.tracks
            .iter()
            .min_by(|x, y| {
                x.position
                    .sub(p)
                    .norm()
                    .total_cmp(&y.position.sub(p).norm())
            })
            .map(|t| t.track_id)
    }

    /// Escorts tasked on attacker `j`, the rank of its threat (if any
    /// escort has it), and every escort's task.
    fn tasks_on(&self, j: usize) -> (usize, Option<usize>, Vec<String>) {
        let track = self.track_of(j);
        let on: Vec<&domain::tactics::Intent> = self
            .intents
            .iter()
            .filter(|i| i.role != Role::Screen && Some(i.track_id) == track)
            .collect();
        let roles = self
            .intents
            .iter()
            .map(|i| match i.role {
                Role::Primary => format!("primary:r{}", i.rank),
                Role::Second => format!("second:r{}", i.rank),
                Role::Screen => "screen".into(),
            })
            .collect();
        (on.len(), on.first().map(|i| i.rank), roles)
    }
}

/// The leak of this tick, if an attacker is within weapon range now;
/// `before` is the snapshot [`LOOKBACK_TICKS`] earlier.
fn leak_now(env: &Env, now: &Snapshot, before: &Snapshot) -> Option<Leak> {
    let w = env.world();
    let cfg = env.config();
    let hvu = w.hvu.boat.position;
    let wr = cfg.engagement.weapon_range_m;
    let (attacker, a) = w
        .attackers
        .iter()
        .enumerate()
        .find(|(_, a)| a.alive && a.boat.position.distance(hvu) <= wr)?;
    let rel = a.boat.position - hvu;
    let bearing = domain::wrap_angle(rel.y.atan2(rel.x) - w.hvu.boat.heading);
    let (pursuers, _, escorts) = now.tasks_on(attacker);
    let (pursuers_before, rank_before, escorts_before) = before.tasks_on(attacker);
    Some(Leak {
        attacker,
        tick: w.tick,
        bearing_deg: bearing.to_degrees(),
        alive: w.attackers.iter().filter(|x| x.alive).count(),
        pursuers,
        nearest_escort_m: w
            .escorts
            .iter()
            .map(|e| e.position.distance(a.boat.position))
            .fold(f32::INFINITY, f32::min),
        escorts,
        pursuers_before,
        distance_before_m: before.truth[attacker].1.sub(before.hvu).norm(),
        rank_before,
        escorts_before,
    })
}

/// One play of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Play {
    /// The episode's outcome and counts.
    pub summary: EpisodeSummary,
    /// Decisions at which more than the doctrine was on the table.
    pub decisions: u32,
    /// Of those, how many chose a plan other than the doctrine, by kind.
    pub chosen: BTreeMap<String, u32>,
    /// The first attacker within weapon range, if any came.
    pub leak: Option<Leak>,
    /// With `identify_attackers`: the tactic the planner's branches flew at
    /// each decision, counted by name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub identified: BTreeMap<String, u32>,
}

impl Play {
    fn won(&self) -> bool {
        self.summary.outcome == Some(Outcome::Success)
    }
}

/// One episode, played by the doctrine alone and by the planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The episode's seed.
    pub seed: u64,
    /// The tuned doctrine alone.
    pub doctrine: Play,
    /// The planner over the tuned doctrine.
    pub planner: Play,
}

/// The result file of one (scenario, opponent).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CellFile {
    /// Scenario preset.
    pub scenario: String,
    /// Opponent name.
    pub opponent: String,
    /// Base seed of the episodes (`episode_seed(seed, k)`).
    pub seed: u64,
    /// The learned plan selector that played instead of the planner, if
    /// one did (its file and hash).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selector: Option<String>,
    /// The checkpoint whose actor steered the escorts of both plays (its
    /// directory and version), if one did; else the scripted escort.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// The planner's settings.
    pub planner: PlannerConfig,
    /// Wall-clock seconds it took.
    pub wall_s: f64,
    /// The episodes.
    pub episodes: Vec<EpisodeRecord>,
}

/// What chooses the tasking at each decision of a play.
pub enum Chooser<'a> {
    /// The tuned doctrine alone: no decisions.
    Doctrine,
    /// The rollout planner (it branches the true state), its decisions
    /// written to `labels` when given.
    Planner {
        /// How it plans.
        config: &'a PlannerConfig,
        /// Where each decision goes, as the selector learns from it.
        labels: Option<&'a mut Vec<Label>>,
        /// Its opponent model, with `identify_attackers`.
        identifier: Identifier,
    },
    /// The learned plan selector (the escorts' observation only).
    Selector(&'a crate::selector::Selector),
    /// The selector plays, and the planner labels every decision of the
    /// selector's own episodes (a DAgger round: the states the selector
    /// reaches, with the planner's values).
    Dagger {
        /// The selector that acts.
        selector: &'a crate::selector::Selector,
        /// The planner that labels.
        config: &'a PlannerConfig,
        /// Where each decision goes.
        labels: &'a mut Vec<Label>,
        /// The labelling planner's opponent model, with `identify_attackers`.
        identifier: Identifier,
    },
}

impl Chooser<'_> {
    fn period(&self) -> Option<u64> {
        match self {
            Chooser::Doctrine => None,
            Chooser::Planner { config, .. } => Some(config.period_ticks),
            Chooser::Selector(s) | Chooser::Dagger { selector: s, .. } => Some(s.period_ticks()),
        }
    }

    /// One decision at the current tick of `env`: the tasking for the
    /// next period and the kind that won (`None`: the doctrine's own), or
    /// `None` overall when nothing but the doctrine was on the table.
    fn decide(
        &mut self,
        env: &Env,
        escort: &ScriptedEscort,
    ) -> Option<(Tasking, Option<Candidate>)> {
        match self {
            Chooser::Doctrine => None,
            Chooser::Planner {
                config,
                labels,
                identifier,
            } => {
                let model = identifier.model(config, env);
                plan(env, escort, config, model, labels.as_deref_mut())
            }
            Chooser::Selector(s) => s.choose(env.observation(), escort),
            Chooser::Dagger {
                selector,
                config,
                labels,
                identifier,
            } => {
                let model = identifier.model(config, env);
                plan(env, escort, config, model, Some(labels));
                selector.choose(env.observation(), escort)
            }
        }
    }

    /// The opponent model its planner identified at the last decision, if
    /// it identifies one.
    fn identified(&self) -> Option<AttackerModel> {
        match self {
            Chooser::Planner {
                config, identifier, ..
            }
            | Chooser::Dagger {
                config, identifier, ..
            } if config.identify_attackers => Some(identifier.identified()),
            _ => None,
        }
    }

    /// Called once the decision's tasking is set on `escort`.
    fn decided(&mut self, env: &Env, escort: &ScriptedEscort) {
        if let Chooser::Planner {
            config, identifier, ..
        }
        | Chooser::Dagger {
            config, identifier, ..
        } = self
        {
            if config.identify_attackers {
                identifier.remember(env, escort);
            }
        }
    }
}

/// The planner's decision ([`sim::planner::decide`]), written to `labels`
/// when given.
fn plan(
    env: &Env,
    escort: &ScriptedEscort,
    planner: &PlannerConfig,
    model: Option<AttackerModel>,
    labels: Option<&mut Vec<Label>>,
) -> Option<(Tasking, Option<Candidate>)> {
    let d = sim::planner::decide(env, escort, planner, model)?;
    if let Some(labels) = labels {
        let obs = env.observation();
        labels.push(Label {
            seed: env.seed(),
            tick: env.world().tick,
            kinds: d.options.iter().map(|o| o.kind).collect(),
            features: d
                .options
                .iter()
                .map(|o| crate::plans::features(obs, escort.doctrine(), &d.options[0].picture, o))
                .collect(),
            means: d.means.clone(),
        });
    }
    let o = d.plan();
    Some((o.tasking.clone(), o.kind))
}

/// Who steers the escorts of a play.
#[derive(Clone, Copy)]
pub enum Steering<'a> {
    /// The scripted escort: the doctrine's picture steered by its helm.
    Doctrine,
    /// A checkpoint's actor, deterministic, its tactical modality drawn
    /// under the tasking chosen ([`policy::state::SwarmState::set_tasking`]): the
    /// learned policy following the planner. The doctrine's picture is
    /// still drawn beside it, for the planner's branches (which roll the
    /// doctrine the actor imitates) and for the taxonomy.
    Policy(&'a policy::Policy),
}

/// Plays the episode of `seed`: the escorts on `doctrine`, steered by
/// `steering`, their tasking chosen by `chooser` every period.
pub fn play(
    cfg: &ScenarioConfig,
    seed: u64,
    doctrine: Doctrine,
    steering: Steering,
    mut chooser: Chooser,
) -> anyhow::Result<Play> {
    let mut env = Env::new(cfg.clone(), seed)?;
    let mut escort = ScriptedEscort::with_doctrine(cfg, doctrine);
    let mut actor = match steering {
        Steering::Policy(p) => Some((p, policy::state::SwarmState::new(p, cfg.num_escorts))),
        Steering::Doctrine => None,
    };
    let mut actions = Vec::new();
    let mut next_decision = 0;
    let mut decisions = 0;
    let mut chosen = BTreeMap::new();
    let mut identified = BTreeMap::new();
    let mut leak = None;
    let mut lookback = std::collections::VecDeque::with_capacity(LOOKBACK_TICKS);
    let period = chooser.period();
    while env.outcome().is_none() {
        let tick = env.world().tick;
        if let Some(p) = period.filter(|_| tick >= next_decision) {
            next_decision = tick + p;
            let decision = chooser.decide(&env, &escort);
            if decision.is_some() {
                decisions += 1;
            }
            let (tasking, kind) = decision.unwrap_or((Tasking::Doctrine, None));
            if let Some(kind) = kind {
                *chosen.entry(kind.name()).or_insert(0) += 1;
            }
            if let Some(t) = chooser.identified() {
                *identified.entry(t.name()).or_insert(0) += 1;
            }
            if let Some((_, state)) = &mut actor {
                state.set_tasking(tasking.clone());
            }
            escort.controller_mut().set_tasking(tasking);
            chooser.decided(&env, &escort);
        }
        // The picture acted on, kept for the taxonomy's look back.
        let intents = escort.controller_mut().intents(env.observation());
        if leak.is_none() {
            if lookback.len() == LOOKBACK_TICKS {
                lookback.pop_front();
            }
            lookback.push_back(Snapshot::of(&env, intents.clone()));
            let now = lookback.back().expect("just pushed");
            let before = lookback.front().expect("not empty");
            leak = leak_now(&env, now, before);
        }
        if let Some((policy, state)) = &mut actor {
            state.observe(env.observation())?;
            actions = policy
                .act_batch(&mut [state], policy::state::ActionMode::Deterministic)?
                .swap_remove(0);
        } else {
            let helm = escort.controller().helm();
            actions.clear();
            actions.extend(
                env.observation()
                    .escorts
                    .iter()
                    .zip(&intents)
                    .map(|(e, i)| helm.order(e.nav.heading, e.nav.speed, i.heading, i.speed)),
            );
        }
        env.step(&actions);
    }
    Ok(Play {
        summary: env.summary(),
        decisions,
        chosen,
        leak,
        identified,
    })
}

/// What `trainer plan-eval` runs.
#[derive(Debug, Clone)]
pub struct PlanEval {
    /// Scenario preset.
    pub scenario: String,
    /// Opponents (`--opponent` names).
    pub opponents: String,
    /// Episodes per opponent.
    pub episodes: u64,
    /// Base seed of the episodes.
    pub seed: u64,
    /// The planner.
    pub planner: PlannerConfig,
    /// Episodes played at once.
    pub threads: usize,
    /// Results directory.
    pub out: PathBuf,
    /// Also write each cell's decisions (`{scenario}-{opponent}.labels.jsonl`)
    /// for the plan selector to learn from: the planner's own, or with a
    /// selector the planner's labels on the selector's episodes (DAgger).
    pub labels: bool,
    /// Play the learned plan selector instead of the planner.
    pub selector: Option<crate::selector::Selector>,
    /// The escorts are this checkpoint's actor (deterministic), following
    /// each decision's tasking; the paired play is the actor alone. Its
    /// description (directory and version) goes in the result files.
    pub policy: Option<(policy::Policy, String)>,
}

fn cell_path(out: &Path, scenario: &str, opponent: &str) -> PathBuf {
    out.join(format!("{scenario}-{opponent}.json"))
}

fn labels_path(out: &Path, scenario: &str, opponent: &str) -> PathBuf {
    out.join(format!("{scenario}-{opponent}.labels.jsonl"))
}

/// Writes a cell's decisions, one JSON line each, episode by episode
/// (atomically: a stopped run leaves no half file).
fn write_labels(path: &Path, episodes: Vec<Vec<Label>>) -> anyhow::Result<()> {
    let mut text = String::new();
    for label in episodes.iter().flatten() {
        text += &serde_json::to_string(label)?;
        text.push('\n');
    }
    let tmp = path.with_extension("jsonl.tmp");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// Runs every (scenario, opponent) cell not yet on disk, reporting each
/// finished one to `on_cell`, and returns every cell of the run.
pub fn run(opts: &PlanEval, mut on_cell: impl FnMut(&CellFile)) -> anyhow::Result<Vec<CellFile>> {
    opts.planner.validate()?;
    ensure!(opts.episodes > 0, "episodes must be at least 1");
    ensure!(opts.threads > 0, "threads must be at least 1");
    if let Some((p, d)) = &opts.policy {
        ensure_follows(p, d, &opts.planner)?;
    }
    let preset = Preset::from_name(&opts.scenario)?;
    let opponents = Opponent::parse_list(&opts.opponents)?;
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let mut cells = Vec::new();
    for o in &opponents {
        let path = cell_path(&opts.out, &opts.scenario, o.name);
        if path.exists() {
            let cell = read_cell(&path)?;
            ensure!(
                cell.planner == opts.planner
                    && cell.selector == opts.selector.as_ref().map(|s| s.describe())
                    && cell.policy == opts.policy.as_ref().map(|(_, d)| d.clone())
                    && cell.seed == opts.seed
                    && cell.episodes.len() as u64 == opts.episodes,
                "{} was run with other settings (planner, seed or episodes): \
                 move it away or give the same options",
                path.display()
            );
            cells.push(cell);
            continue;
        }
        let cfg = o.scenario(preset);
        let started = std::time::Instant::now();
        let played = play_all(opts.episodes as usize, opts.threads, |k| {
            let seed = episode_seed(opts.seed, k as u64);
            let mut mine = Vec::new();
            let chooser = match &opts.selector {
                Some(s) if opts.labels => Chooser::Dagger {
                    selector: s,
                    config: &opts.planner,
                    labels: &mut mine,
                    identifier: Identifier::for_config(&opts.planner),
                },
                Some(s) => Chooser::Selector(s),
                None => Chooser::Planner {
                    config: &opts.planner,
                    labels: opts.labels.then_some(&mut mine),
                    identifier: Identifier::for_config(&opts.planner),
                },
            };
            let base = opts.planner.doctrine();
            let steering = match &opts.policy {
                Some((p, _)) => Steering::Policy(p),
                None => Steering::Doctrine,
            };
            let doctrine = play(&cfg, seed, base, steering, Chooser::Doctrine)?;
            let planner = play(&cfg, seed, base, steering, chooser)?;
            Ok((
                EpisodeRecord {
                    seed,
                    doctrine,
                    planner,
                },
                mine,
            ))
        })?;
        let (episodes, labels): (Vec<EpisodeRecord>, Vec<Vec<Label>>) = played.into_iter().unzip();
        if opts.labels {
            write_labels(&labels_path(&opts.out, &opts.scenario, o.name), labels)?;
        }
        let cell = CellFile {
            scenario: opts.scenario.clone(),
            opponent: o.name.to_string(),
            seed: opts.seed,
            selector: opts.selector.as_ref().map(|s| s.describe()),
            policy: opts.policy.as_ref().map(|(_, d)| d.clone()),
            planner: opts.planner.clone(),
            wall_s: started.elapsed().as_secs_f64(),
            episodes,
        };
        crate::cem::write_result(&path, &cell)?;
        on_cell(&cell);
        cells.push(cell);
    }
    Ok(cells)
}

/// Runs `job(0..jobs)` on `threads` threads, each taking the next job
/// as it finishes one, and returns the results in job order; the first
/// error stops the others from starting new jobs and is returned.
fn play_all<T: Send>(
    jobs: usize,
    threads: usize,
    job: impl Fn(usize) -> anyhow::Result<T> + Sync,
) -> anyhow::Result<Vec<T>> {
    let next = AtomicUsize::new(0);
    let done: Mutex<Vec<Option<T>>> = Mutex::new((0..jobs).map(|_| None).collect());
    let failure: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..threads.min(jobs) {
            s.spawn(|| loop {
                let j = next.fetch_add(1, Ordering::Relaxed);
                if j >= jobs || wire::lock(&failure).is_some() {
                    return;
                }
                match job(j) {
                    Ok(r) => wire::lock(&done)[j] = Some(r),
                    Err(e) => {
                        *wire::lock(&failure) = Some(e);
                        return;
                    }
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(e);
    }
    Ok(done
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .into_iter()
        .map(|r| r.expect("every job played"))
        .collect())
}

/// Refuses an actor that cannot follow `planner`: the checkpoint
/// (`described` by its directory and version) must encode in its tactical
/// modality the doctrine the planner's branches roll.
pub fn ensure_follows(
    policy: &policy::Policy,
    described: &str,
    planner: &PlannerConfig,
) -> anyhow::Result<()> {
    let encoded = policy.config().tactics.doctrine;
    let name = |doctrine: Doctrine| match doctrine.name() {
        Some(n) => format!("the doctrine {n}"),
        None => format!("a doctrine of its own ({doctrine:?})"),
    };
    ensure!(
        encoded == planner.doctrine(),
        "the checkpoint {described} encodes {} in its tactical modality, not the planner's \
         base, {}: the actor must follow the doctrine the branches roll",
        name(encoded),
        name(planner.doctrine())
    );
    Ok(())
}

/// The name the checkpoint's actor following the planner on board goes by
/// in tables.
pub const ON_BOARD: &str = "policy+planner";

/// The checkpoint's actor following the planner on board (`config`), over
/// `episodes` episodes per opponent of `scenario` on the seeds
/// `episode_seed(seed, k)`, `threads` episodes at once: one cell per
/// opponent plus `overall`, as [`crate::eval::evaluate`] gives them, the
/// controller named [`ON_BOARD`]. This is what `sim-client eval --planner`
/// serves, played in-process as plan-eval plays it (so without the
/// service's safety monitor): what the learned attackers train against
/// when they train against the fleet's whole policy.
pub fn evaluate_on_board(
    policy: &policy::Policy,
    config: &PlannerConfig,
    scenario: &ScenarioConfig,
    opponents: &[Opponent],
    episodes: u64,
    seed: u64,
    threads: usize,
) -> anyhow::Result<Vec<crate::eval::Cell>> {
    config.validate()?;
    ensure!(threads > 0, "threads must be at least 1");
    ensure!(episodes > 0, "episodes must be at least 1");
    let jobs: Vec<(usize, u64)> = (0..opponents.len())
        .flat_map(|o| (0..episodes).map(move |k| (o, k)))
        .collect();
    let done = play_all(jobs.len(), threads, |j| {
        let (o, k) = jobs[j];
        let mut cfg = scenario.clone();
        cfg.opponent = opponents[o].config;
        let chooser = Chooser::Planner {
            config,
            labels: None,
            identifier: Identifier::for_config(config),
        };
        let steering = Steering::Policy(policy);
        let p = play(
            &cfg,
            episode_seed(seed, k),
            config.doctrine(),
            steering,
            chooser,
        )?;
        Ok(p.summary)
    })?;
    let cell = |opponent: &str, eps: &[EpisodeSummary]| crate::eval::Cell {
        controller: ON_BOARD.into(),
        opponent: opponent.into(),
        metrics: sim::MetricsSummary::from_episodes(eps),
    };
    let mut cells: Vec<_> = opponents
        .iter()
        .zip(done.chunks(episodes as usize))
        .map(|(o, eps)| cell(o.name, eps))
        .collect();
    cells.push(cell("overall", &done));
    Ok(cells)
}

/// Reads a cell file written by [`run`].
pub fn read_cell(path: &Path) -> anyhow::Result<CellFile> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_slice(&bytes)
        .with_context(|| format!("{} is not a plan-eval result", path.display()))
}

/// McNemar's exact two-sided p-value for `b` and `c` discordant pairs.
pub fn mcnemar_exact(b: u64, c: u64) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // 2 * P(X <= k), X ~ Binomial(n, 1/2), summed in log space.
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_choose = 0.0f64;
    let mut tail = 0.0f64;
    for i in 0..=k {
        if i > 0 {
            ln_choose += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_choose + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// How the planner's branches know the attackers' state, in words.
fn knowledge(p: &PlannerConfig) -> String {
    match (p.from_tracks, p.state_noise > 0.0) {
        (true, true) => format!(
            "from the fused tracks, blurred by {} radar sigmas",
            p.state_noise
        ),
        (true, false) => "from the fused tracks".into(),
        (false, true) => format!("known to {} radar sigmas", p.state_noise),
        (false, false) => "as they are".into(),
    }
}

/// One row of the ceiling table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CeilingRow {
    /// Opponent, or `pooled`.
    pub opponent: String,
    /// Episodes.
    pub episodes: u64,
    /// The tuned doctrine's wins, Wilson 95%.
    pub doctrine: sim::Interval,
    /// The planner's wins, Wilson 95%.
    pub planner: sim::Interval,
    /// Episodes the doctrine lost and the planner won.
    pub rescued: u64,
    /// Episodes the doctrine won and the planner lost.
    pub broken: u64,
    /// The doctrine's losses.
    pub doctrine_losses: u64,
    /// McNemar's exact p on (rescued, broken).
    pub p_value: f64,
    /// Obstacle contacts per episode: doctrine, planner.
    pub obstacle_contacts: (f64, f64),
    /// Decisions with candidates on the table, and departures from the
    /// doctrine, per episode.
    pub decisions_per_episode: f64,
    /// Departures from the doctrine per episode.
    pub departures_per_episode: f64,
}

/// The ceiling table over `records` (one opponent, or pooled).
pub fn ceiling_row(opponent: &str, records: &[&EpisodeRecord]) -> CeilingRow {
    let n = records.len() as u64;
    let dw = records.iter().filter(|r| r.doctrine.won()).count() as u64;
    let pw = records.iter().filter(|r| r.planner.won()).count() as u64;
    let rescued = records
        .iter()
        .filter(|r| !r.doctrine.won() && r.planner.won())
        .count() as u64;
    let broken = records
        .iter()
        .filter(|r| r.doctrine.won() && !r.planner.won())
        .count() as u64;
    let per = |f: &dyn Fn(&EpisodeRecord) -> f64| mean_interval(records.iter().map(|r| f(r))).value;
    CeilingRow {
        opponent: opponent.into(),
        episodes: n,
        doctrine: wilson(dw, n),
        planner: wilson(pw, n),
        rescued,
        broken,
        doctrine_losses: n - dw,
        p_value: mcnemar_exact(rescued, broken),
        obstacle_contacts: (
            per(&|r| f64::from(r.doctrine.summary.obstacle_contacts)),
            per(&|r| f64::from(r.planner.summary.obstacle_contacts)),
        ),
        decisions_per_episode: per(&|r| f64::from(r.planner.decisions)),
        departures_per_episode: per(&|r| f64::from(r.planner.chosen.values().sum::<u32>())),
    }
}

/// The loss taxonomy of the losses of one side: counts by what the escorts
/// were doing about the leaker 10 s before it reached weapon range, by how
/// many attackers were alive, and where it came from.
fn taxonomy(plays: &[&Play]) -> String {
    let losses: Vec<&&Play> = plays.iter().filter(|p| !p.won()).collect();
    if losses.is_empty() {
        return "no losses".into();
    }
    let mut before = BTreeMap::<String, u32>::new();
    let mut by_alive = BTreeMap::<String, u32>::new();
    let mut by_sector = BTreeMap::<String, u32>::new();
    let mut outcome = BTreeMap::<String, u32>::new();
    let mut first_s = Vec::new();
    let mut distance_before = Vec::new();
    let count = |m: &mut BTreeMap<String, u32>, k: String| *m.entry(k).or_insert(0) += 1;
    for p in &losses {
        count(
            &mut outcome,
            format!("{:?}", p.summary.outcome.expect("ended")),
        );
        let Some(l) = &p.leak else {
            count(&mut before, "no leak".into());
            continue;
        };
        let key = match (l.pursuers_before, l.rank_before) {
            (0, _) => "unpursued".to_string(),
            (1, Some(r)) => format!("chased alone (rank {r})"),
            (k, Some(r)) => format!("{k} escorts (rank {r})"),
            (k, None) => format!("{k} escorts"),
        };
        count(&mut before, key);
        count(&mut by_alive, l.alive.to_string());
        let b = l.bearing_deg.abs();
        let sector = if b < 45.0 {
            "ahead"
        } else if b < 135.0 {
            "abeam"
        } else {
            "astern"
        };
        count(&mut by_sector, sector.into());
        first_s.push(l.tick as f64 / 5.0);
        distance_before.push(f64::from(l.distance_before_m));
    }
    let fmt = |m: &BTreeMap<String, u32>| {
        m.iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    format!(
        "{} losses ({}); {} s before the leak the leaker was {} (at {:.0} m from the HVU, mean); attackers alive at the leak: {}; leak from {}; first leak at {:.0} s, mean",
        losses.len(),
        fmt(&outcome),
        LOOKBACK_TICKS / 5,
        fmt(&before),
        mean_interval(distance_before.iter().copied()).value,
        fmt(&by_alive),
        fmt(&by_sector),
        mean_interval(first_s.iter().copied()).value,
    )
}

/// The ceiling tables and loss taxonomies of `cells`, as markdown.
pub fn render(cells: &[CellFile]) -> String {
    let mut by_scenario: BTreeMap<&str, Vec<&CellFile>> = BTreeMap::new();
    for c in cells {
        by_scenario.entry(&c.scenario).or_default().push(c);
    }
    let mut s = String::new();
    for (scenario, cells) in by_scenario {
        let p = &cells[0].planner;
        let mut who = match &cells[0].selector {
            Some(sel) => format!("the learned plan selector {sel}, trained on the planner"),
            None => "the planner".into(),
        };
        if let Some(ck) = &cells[0].policy {
            who += &format!(", the escorts steered by the actor of {ck}");
        }
        let base = if p.charted {
            "the tuned doctrine steering by the chart"
        } else {
            "the tuned doctrine"
        };
        s += &format!(
            "## {scenario}: {who} over {base} (D = {} ticks, M = {} futures, margin {}, {}, {}, candidates {})\n\n",
            p.period_ticks,
            p.reseeds,
            p.margin,
            p.horizon_ticks
                .map_or("rollouts to the end".into(), |h| format!("horizon {h} ticks")),
            match (p.state_noise > 0.0 || p.from_tracks, p.attacker_model) {
                _ if p.identify_attackers => format!(
                    "attackers {}, flying the rule tactic that best predicted the tracks so far",
                    knowledge(p)
                ),
                (false, None) => "the true state".to_string(),
                (true, None) => format!("attackers {}, their own policy", knowledge(p)),
                (_, Some(t)) => format!(
                    "attackers {}, assumed to fly {}",
                    knowledge(p),
                    t.name()
                ),
            },
            p.candidates
                .iter()
                .map(|c| c.name())
                .collect::<Vec<_>>()
                .join(", ")
        );
        let (alone, col) = match (&cells[0].policy, cells[0].selector.is_some()) {
            (Some(_), _) => ("actor alone", "actor + planner"),
            (None, true) => (base, "selector"),
            (None, false) => (base, "planner"),
        };
        s += &format!("| opponent | episodes | {alone} | {col} | rescued / doctrine's losses | broken | McNemar p | obstacle contacts (doctrine, {col}) | decisions / departures per episode | wall s |\n");
        s += "|---|---|---|---|---|---|---|---|---|---|\n";
        let mut all: Vec<&EpisodeRecord> = Vec::new();
        let mut wall = 0.0;
        let row = |r: &CeilingRow, wall: f64| {
            format!(
                "| {} | {} | {:.1}% [{:.1}, {:.1}] | {:.1}% [{:.1}, {:.1}] | {} / {} ({:.0}%) | {} | {:.2e} | {:.2}, {:.2} | {:.1} / {:.1} | {:.0} |\n",
                r.opponent,
                r.episodes,
                100.0 * r.doctrine.value,
                100.0 * r.doctrine.lo,
                100.0 * r.doctrine.hi,
                100.0 * r.planner.value,
                100.0 * r.planner.lo,
                100.0 * r.planner.hi,
                r.rescued,
                r.doctrine_losses,
                100.0 * r.rescued as f64 / r.doctrine_losses.max(1) as f64,
                r.broken,
                r.p_value,
                r.obstacle_contacts.0,
                r.obstacle_contacts.1,
                r.decisions_per_episode,
                r.departures_per_episode,
                wall,
            )
        };
        for c in &cells {
            let recs: Vec<&EpisodeRecord> = c.episodes.iter().collect();
            s += &row(&ceiling_row(&c.opponent, &recs), c.wall_s);
            all.extend(recs);
            wall += c.wall_s;
        }
        s += &row(&ceiling_row("pooled", &all), wall);
        let mut kinds = BTreeMap::<&str, u32>::new();
        for r in &all {
            for (k, v) in &r.planner.chosen {
                *kinds.entry(k).or_insert(0) += v;
            }
        }
        s += &format!(
            "\nPlans chosen over the doctrine, all episodes: {}.\n\n",
            kinds
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        if p.identify_attackers {
            s += "Opponent model at the decisions (share of decisions), by the real opponent:\n\n";
            for c in &cells {
                let mut counts = BTreeMap::<&str, u32>::new();
                for r in &c.episodes {
                    for (k, v) in &r.planner.identified {
                        *counts.entry(k).or_insert(0) += v;
                    }
                }
                let total = counts.values().sum::<u32>().max(1);
                s += &format!(
                    "- {}: {}\n",
                    c.opponent,
                    counts
                        .iter()
                        .map(|(k, v)| format!(
                            "{k} {:.0}%",
                            100.0 * f64::from(*v) / f64::from(total)
                        ))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            s += "\n";
        }
        let doctrine: Vec<&Play> = all.iter().map(|r| &r.doctrine).collect();
        let planner: Vec<&Play> = all.iter().map(|r| &r.planner).collect();
        s += &format!("Loss taxonomy, {alone}: {}.\n\n", taxonomy(&doctrine));
        s += &format!("Loss taxonomy, {col}: {}.\n\n", taxonomy(&planner));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::EscortController;

    #[test]
    fn mcnemar_matches_known_values() {
        // 10 vs 2 discordant pairs: 2 * P(X <= 2 | n 12) = 2 * 79 / 4096.
        assert!((mcnemar_exact(10, 2) - 158.0 / 4096.0).abs() < 1e-12);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(3, 3), 1.0);
        assert!(mcnemar_exact(0, 30) < 2e-8);
    }

    fn config() -> PlannerConfig {
        PlannerConfig {
            reseeds: 2,
            from_tracks: false,
            identify_attackers: false,
            identify_learned: false,
            ..PlannerConfig::on_board(false)
        }
    }

    fn refusal(c: &PlannerConfig) -> String {
        c.validate().unwrap_err().to_string()
    }

    #[test]
    fn settings_that_cannot_plan_are_refused() {
        assert!(config().validate().is_ok());
        let zero_d = PlannerConfig {
            period_ticks: 0,
            ..config()
        };
        assert!(refusal(&zero_d).contains("period"));
        let zero_k = PlannerConfig {
            candidates: vec![],
            ..config()
        };
        assert!(refusal(&zero_k).contains("K = 0"));
        let zero_m = PlannerConfig {
            reseeds: 0,
            ..config()
        };
        assert!(refusal(&zero_m).contains("reseeds"));
        let blind = PlannerConfig {
            state_noise: -1.0,
            ..config()
        };
        assert!(refusal(&blind).contains("state noise"));
        let short = PlannerConfig {
            horizon_ticks: Some(10),
            ..config()
        };
        assert!(refusal(&short).contains("horizon"));
        let clairvoyant = PlannerConfig {
            identify_attackers: true,
            ..config()
        };
        assert!(refusal(&clairvoyant).contains("--from-tracks"));
        let both = PlannerConfig {
            identify_attackers: true,
            from_tracks: true,
            attacker_model: Some(sim::Tactic::Pack),
            ..config()
        };
        assert!(refusal(&both).contains("exclude"));
    }

    #[test]
    fn with_no_candidate_that_wins_the_planner_plays_the_doctrine() {
        // An infinite margin never departs: the planner's play is the
        // doctrine's, tick for tick, whatever it considered.
        let mut cfg = Preset::V4v3.config();
        cfg.opponent = sim::OpponentConfig::Rule(sim::Tactic::ALL[0]);
        let never = PlannerConfig {
            margin: f64::MAX,
            reseeds: 1,
            ..config()
        };
        for seed in [3, 4] {
            let doctrine = play(
                &cfg,
                seed,
                Doctrine::tuned(),
                Steering::Doctrine,
                Chooser::Doctrine,
            )
            .unwrap();
            let mut labels = Vec::new();
            let planner = play(
                &cfg,
                seed,
                Doctrine::tuned(),
                Steering::Doctrine,
                Chooser::Planner {
                    config: &never,
                    labels: Some(&mut labels),
                    identifier: Identifier::default(),
                },
            )
            .unwrap();
            assert_eq!(labels.len() as u32, planner.decisions);
            for l in &labels {
                assert_eq!(l.kinds[0], None, "the doctrine's own comes first");
                assert_eq!(l.kinds.len(), l.means.len());
                assert!(l
                    .features
                    .iter()
                    .all(|f| f.len() == crate::plans::FEATURES && f.iter().all(|x| x.is_finite())));
            }
            assert_eq!(planner.summary, doctrine.summary);
            assert!(planner.chosen.is_empty());
            assert!(planner.decisions > 0, "nothing was ever considered");
        }
    }

    #[test]
    fn the_planner_on_board_plays_what_plan_eval_measures() {
        // The fleet's planner (`sim::planner::OnBoard`, what `sim-client
        // eval --planner` runs beside the service) and plan-eval's planner
        // from the tracks with the tactic identified are one planner: the
        // same episode, decision for decision. Cheap settings.
        let mut cfg = Preset::V4v3.config();
        cfg.opponent = sim::OpponentConfig::Rule(sim::Tactic::DecoyFlank);
        let config = PlannerConfig {
            reseeds: 1,
            horizon_ticks: Some(75),
            ..PlannerConfig::on_board(false)
        };
        for seed in [5, 6] {
            let measured = play(
                &cfg,
                seed,
                Doctrine::tuned(),
                Steering::Doctrine,
                Chooser::Planner {
                    config: &config,
                    labels: None,
                    identifier: Identifier::default(),
                },
            )
            .unwrap();
            let mut env = Env::new(cfg.clone(), seed).unwrap();
            let mut planner = sim::planner::OnBoard::new(&cfg, config.clone()).unwrap();
            let mut escort = ScriptedEscort::with_doctrine(&cfg, Doctrine::tuned());
            let mut actions = Vec::new();
            while env.outcome().is_none() {
                let t = planner.tasking(&env).clone();
                escort.controller_mut().set_tasking(t);
                escort.act_into(env.observation(), &mut actions);
                env.step(&actions);
            }
            assert_eq!(env.summary(), measured.summary, "seed {seed}");
            assert_eq!(planner.decisions(), measured.decisions, "seed {seed}");
            assert!(planner.decisions() > 0);
        }
    }
}
