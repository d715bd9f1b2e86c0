//! The rollout planner over the doctrine's discrete decisions (issue 28):
//! which escort takes which threat, and where the double teams go.
//!
//! At a decision the planner lists the plans on the table ([`options`]:
//! the doctrine's own tasking, then each [`Candidate`] kind's, each a
//! [`domain::tactics::Tasking`] held for one period) and scores each by
//! rollouts on branched copies of the episode ([`Env`]'s `Clone` and
//! [`Env::reseed`]): the plan for one period, then the doctrine to the end
//! (or to a horizon), over futures shared by every plan (common random
//! numbers). It keeps the doctrine's own unless the best other beats it by
//! a margin ([`pick_over_doctrine`]).
//!
//! What the branches know of the raid is [`PlannerConfig`]'s choice: the
//! true attackers (the clairvoyant ceiling `trainer plan-eval` measures),
//! or the fleet's own fused tracks flying the model the planner picks
//! from the track history ([`Identifier`] over [`AttackerModel`]s: the rule
//! tactics, and with `identify_learned` the bundled learned attackers'
//! plans, which the planner on board weighs by default,
//! [`PlannerConfig::on_board`]): what a planner on board can roll.
//! [`OnBoard`] is that planner for one swarm's episode, as the fleet
//! controller runs it beside the policy service (`sim-client eval
//! --planner`): every period it decides, and every tick it gives the
//! tasking in force, which the fleet sends with its `Act` call so the
//! actor's tactical modality follows it.

use domain::tactics::{tasks_of, Doctrine, Task, Tasking};
use serde::{Deserialize, Serialize};

use crate::{
    episode_seed, AttackPlan, AttackerPolicy, ConfigError, Env, EpisodeSummary, EscortController,
    Outcome, PlannedAttack, RuleOpponent, ScenarioConfig, ScriptedEscort, Tactic,
};

/// Refuses planner settings: returns [`ConfigError::Planner`] with the
/// formatted reason unless `$ok` holds.
macro_rules! refuse_unless {
    ($ok:expr, $($why:tt)+) => {
        if !$ok {
            return Err(ConfigError::Planner(format!($($why)+)));
        }
    };
}

/// How the planner decides (also the `trainer plan-eval` options).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannerConfig {
    /// Ticks between decisions, D (25 ticks = 5 s at 5 Hz).
    pub period_ticks: u64,
    /// Futures each candidate is rolled over, M (shared by all candidates).
    pub reseeds: usize,
    /// The kinds of plan put against the doctrine.
    pub candidates: Vec<Candidate>,
    /// A candidate replaces the doctrine only when its mean score beats the
    /// doctrine's by more than this.
    pub margin: f64,
    /// Ticks a rollout runs past its decision at most (`None`: to the end).
    pub horizon_ticks: Option<u64>,
    /// A rollout's score is `win - damage_weight * damage / threshold`.
    pub damage_weight: f64,
    /// How well the planner knows the attackers: each branch starts with
    /// every live attacker's position, heading and speed perturbed by this
    /// many of the radar's 1-sigma errors (at the attacker's range from the
    /// nearest escort, times the scenario's noise multiplier), drawn per
    /// future. 0: the true state, the clairvoyant ceiling; 1: about what
    /// one radar return tells the fleet.
    #[serde(default)]
    pub state_noise: f64,
    /// What the branches' attackers do: `None`, the episode's own opponent
    /// with its hidden state (its tactic, timers and roles); or a rule
    /// tactic the planner assumes, knowing nothing of the real one (what a
    /// planner on board, with only the observation, could roll).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attacker_model: Option<Tactic>,
    /// The branches' attackers are the fleet's fused tracks at the
    /// decision (position and velocity as the escorts observe them), each
    /// put in the place of the nearest live attacker; an attacker no track
    /// stands for is left out of the branch. With an `attacker_model`, the
    /// branch holds only what a planner on board could know of the raid.
    #[serde(default)]
    pub from_tracks: bool,
    /// The branches' attackers fly the rule tactic that has best predicted
    /// the fleet's tracks so far this episode ([`Identifier`]), chosen
    /// afresh at every decision: the opponent model a planner on board
    /// picks from the track history. Needs `from_tracks`, and excludes a
    /// fixed `attacker_model`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub identify_attackers: bool,
    /// The identification also weighs each bundled learned attacker's plan
    /// ([`crate::attack_plan::learned`]), on either side, beside the rule
    /// tactics ([`AttackerModel::library`]): a library of the raids this
    /// project's attackers learned. Needs `identify_attackers`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub identify_learned: bool,
    /// The base doctrine, in the real episode and in every branch, steers
    /// clear of the chart ([`Doctrine::tuned_charted`]) rather than being
    /// the tuned doctrine alone.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub charted: bool,
}

impl PlannerConfig {
    /// The planner on board as `trainer plan-eval` measured it (BENCHMARKS
    /// section 7): a decision every 25 ticks (5 s), every candidate kind,
    /// three futures each, rolled to the end of the episode, the doctrine
    /// left by a margin of 0.05, branches from the fleet's fused tracks
    /// flying the attacker model identified over the whole library (the
    /// rule tactics and the bundled learned attackers' plans, each on
    /// either side: `identify_learned`, which served won as much against
    /// the rule tactics as the rule tactics alone and more against learned
    /// and searched-back attackers); the base doctrine the tuned one,
    /// steering clear of the chart when `charted`.
    pub fn on_board(charted: bool) -> PlannerConfig {
        PlannerConfig {
            period_ticks: 25,
            reseeds: 3,
            candidates: Candidate::ALL.to_vec(),
            margin: 0.05,
            horizon_ticks: None,
            damage_weight: 0.5,
            state_noise: 0.0,
            attacker_model: None,
            from_tracks: true,
            identify_attackers: true,
            identify_learned: true,
            charted,
        }
    }

    /// The base doctrine the planner departs from.
    pub fn doctrine(&self) -> Doctrine {
        if self.charted {
            Doctrine::tuned_charted()
        } else {
            Doctrine::tuned()
        }
    }

    /// [`PlannerConfig::on_board`] on the base doctrine named `doctrine`
    /// (`tuned` or `tuned-charted`, as [`Doctrine::named`] names them).
    pub fn on_board_named(doctrine: &str) -> Result<PlannerConfig, ConfigError> {
        let on = |charted| Ok(PlannerConfig::on_board(charted));
        match doctrine {
            "tuned" => on(false),
            "tuned-charted" => on(true),
            other => Err(ConfigError::Planner(format!(
                "unknown base doctrine {other:?}: the planner rolls tuned or tuned-charted"
            ))),
        }
    }

    /// The base doctrine's name ([`Doctrine::named`]).
    pub fn doctrine_name(&self) -> &'static str {
        if self.charted {
            "tuned-charted"
        } else {
            "tuned"
        }
    }

    /// Refuses settings that cannot plan.
    pub fn validate(&self) -> Result<(), ConfigError> {
        refuse_unless!(
            self.period_ticks > 0,
            "period must be at least 1 tick (D = 0 would never let a plan act)"
        );
        refuse_unless!(
            self.reseeds > 0,
            "reseeds must be at least 1 (M = 0 rolls no future to score a plan by)"
        );
        refuse_unless!(
            !self.candidates.is_empty(),
            "no candidates (K = 0): give at least one of {}",
            Candidate::ALL.map(Candidate::name).join(", ")
        );
        refuse_unless!(
            self.margin.is_finite() && self.margin >= 0.0,
            "margin must be a finite number >= 0, not {}",
            self.margin
        );
        refuse_unless!(
            self.state_noise.is_finite() && self.state_noise >= 0.0,
            "state noise must be a finite number >= 0, not {}",
            self.state_noise
        );
        refuse_unless!(
            self.damage_weight.is_finite() && self.damage_weight >= 0.0,
            "damage weight must be a finite number >= 0, not {}",
            self.damage_weight
        );
        if self.identify_attackers {
            refuse_unless!(
                self.from_tracks,
                "identifying the attackers' tactic needs --from-tracks: the \
                 identification predicts the fleet's tracks"
            );
            refuse_unless!(
                self.attacker_model.is_none(),
                "identifying the attackers' tactic and a fixed attacker model \
                 exclude each other"
            );
        }
        refuse_unless!(
            !self.identify_learned || self.identify_attackers,
            "the learned plans are models the identification weighs: \
             identifying the learned plans needs identifying the attackers"
        );
        if let Some(h) = self.horizon_ticks {
            refuse_unless!(
                h >= self.period_ticks,
                "horizon ({h} ticks) must be at least the period ({} ticks)",
                self.period_ticks
            );
        }
        Ok(())
    }
}

/// A kind of plan the planner may put against the doctrine's own tasking.
/// At a decision each kind gives zero or more concrete taskings for the
/// tick's threats (a second on rank 2 needs three threats).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Candidate {
    /// Freeze the doctrine's current tasks for the period (no reassignment
    /// as the threats move).
    Hold,
    /// The second escort of the double team on the threat of this rank
    /// (1 or 2) instead of rank 0.
    SecondOn(usize),
    /// No double team: the free escort screens.
    NoSecond,
    /// Two double teams on ranks 0 and 1, the farther threats left to the
    /// screen (needs three threats).
    TwoTeams,
    /// Primaries on all but the farthest threat, seconds in rank order with
    /// the escort that frees (needs two threats).
    DropFarthest,
    /// Every swap of two primaries' threats, each held for the period.
    Swaps,
}

impl Candidate {
    /// Every kind, in the order `all` means.
    pub const ALL: [Candidate; 7] = [
        Candidate::Hold,
        Candidate::SecondOn(1),
        Candidate::SecondOn(2),
        Candidate::NoSecond,
        Candidate::TwoTeams,
        Candidate::DropFarthest,
        Candidate::Swaps,
    ];

    /// Its name on the command line and in results.
    pub fn name(self) -> String {
        match self {
            Candidate::Hold => "hold".into(),
            Candidate::SecondOn(r) => format!("second-rank{r}"),
            Candidate::NoSecond => "no-second".into(),
            Candidate::TwoTeams => "two-teams".into(),
            Candidate::DropFarthest => "drop-farthest".into(),
            Candidate::Swaps => "swap".into(),
        }
    }

    /// The kind of this name, [`Candidate::name`].
    pub fn named(name: &str) -> Option<Candidate> {
        Candidate::ALL.into_iter().find(|c| c.name() == name)
    }

    /// The concrete taskings of this kind for a tick with `threats` engaged
    /// threats, whose doctrine tasks are `current`.
    fn taskings(self, current: &[Task], threats: usize) -> Vec<Tasking> {
        match self {
            Candidate::Hold if !current.is_empty() => vec![Tasking::Held(current.to_vec())],
            Candidate::Hold => vec![],
            Candidate::SecondOn(r) if r < threats => vec![Tasking::Ranks {
                engage: threats,
                seconds: vec![r],
            }],
            Candidate::SecondOn(_) => vec![],
            Candidate::NoSecond => vec![Tasking::Ranks {
                engage: threats,
                seconds: vec![],
            }],
            Candidate::TwoTeams if threats >= 3 => vec![Tasking::Ranks {
                engage: 2,
                seconds: vec![0, 1],
            }],
            Candidate::TwoTeams => vec![],
            Candidate::DropFarthest if threats >= 2 => vec![Tasking::Ranks {
                engage: threats - 1,
                seconds: (0..threats - 1).collect(),
            }],
            Candidate::DropFarthest => vec![],
            Candidate::Swaps => {
                let primaries: Vec<usize> =
                    (0..current.len()).filter(|&i| !current[i].second).collect();
                let mut out = Vec::new();
                for (a, &i) in primaries.iter().enumerate() {
                    for &j in &primaries[a + 1..] {
                        let mut swapped = current.to_vec();
                        swapped[i].track_id = current[j].track_id;
                        swapped[j].track_id = current[i].track_id;
                        out.push(Tasking::Held(swapped));
                    }
                }
                out
            }
        }
    }
}

/// The engaged threats of a tick: tracks within the doctrine's engage radius.
pub fn engaged(obs: &domain::SwarmTick, doctrine: &Doctrine) -> usize {
    obs.attackers
        .iter()
        .filter(|a| a.position.sub(obs.hvu.position).norm() <= doctrine.engage_radius_m)
        .count()
}

/// Tasks sorted, so two taskings are compared by what they do at a tick.
fn sorted(mut v: Vec<Task>) -> Vec<Task> {
    v.sort_by_key(|k| (k.escort_id, k.track_id, k.second));
    v
}

/// The plans on the table at a tick: the doctrine's own first, then each
/// candidate kind's taskings, a tasking that does the same as an earlier
/// one at this tick dropped (a Hold does the doctrine's tasks now by
/// construction, and differs only later). Each comes with the picture it
/// gives now. Empty when no threat is engaged.
pub fn options(
    obs: &domain::SwarmTick,
    escort: &ScriptedEscort,
    candidates: &[Candidate],
) -> Vec<PlanOption> {
    let doctrine = escort.doctrine();
    let threats = engaged(obs, doctrine);
    if threats == 0 {
        return Vec::new();
    }
    let picture = escort.controller().preview(obs, &Tasking::Doctrine);
    let current = sorted(tasks_of(obs, &picture));
    let mut out = vec![PlanOption {
        tasking: Tasking::Doctrine,
        kind: None,
        picture,
    }];
    let mut seen = vec![current.clone()];
    for &kind in candidates {
        for t in kind.taskings(&current, threats) {
            let picture = escort.controller().preview(obs, &t);
            if kind != Candidate::Hold {
                let now = sorted(tasks_of(obs, &picture));
                if seen.contains(&now) {
                    continue;
                }
                seen.push(now);
            }
            out.push(PlanOption {
                tasking: t,
                kind: Some(kind),
                picture,
            });
        }
    }
    out
}

/// One plan on the table at a decision.
#[derive(Debug, Clone)]
pub struct PlanOption {
    /// How it tasks the escorts.
    pub tasking: Tasking,
    /// Its kind (`None`: the doctrine's own).
    pub kind: Option<Candidate>,
    /// The picture it gives at the decision's tick.
    pub picture: Vec<domain::tactics::Intent>,
}

/// The option to take given each option's value (the doctrine's own
/// first): the best of the others (ties to the earlier) when it beats the
/// doctrine's by more than `margin`, else the doctrine's.
pub fn pick_over_doctrine(values: &[f64], margin: f64) -> usize {
    let best = values
        .iter()
        .copied()
        .enumerate()
        .skip(1)
        .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)));
    match best {
        Some((i, v)) if v - values[0] > margin => i,
        _ => 0,
    }
}

/// The planner's rollout score of an ended (or cut) branch.
fn score(summary: &EpisodeSummary, cfg: &ScenarioConfig, damage_weight: f64) -> f64 {
    let win = f64::from(u8::from(summary.outcome == Some(Outcome::Success)));
    win - damage_weight * f64::from(summary.damage / cfg.engagement.damage_threshold)
}

/// Perturbs every live attacker of `env` by `k` radar sigmas (position at
/// its range from the nearest escort; heading and speed by the radar's
/// velocity sigma), drawn from `seed`, and rebuilds the observations.
pub fn blur_attackers(env: &mut Env, k: f32, seed: u64) {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let sensors = &env.config().sensors;
    let radar = sensors.radar;
    let k = k * sensors.noise_multiplier;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0x5eed_b1a7);
    let mut n = move || -> f32 { StandardNormal.sample(&mut rng) };
    let w = env.world_mut();
    let escorts: Vec<_> = w.escorts.iter().map(|e| e.position).collect();
    for a in w.attackers.iter_mut().filter(|a| a.alive) {
        let range = escorts
            .iter()
            .map(|e| e.distance(a.boat.position))
            .fold(f32::INFINITY, f32::min);
        let sp = k * (radar.position_sigma_m + radar.position_sigma_per_m * range);
        let sv = k * radar.velocity_sigma_mps;
        a.boat.position.x += sp * n();
        a.boat.position.y += sp * n();
        a.boat.speed = (a.boat.speed + sv * n()).max(0.0);
        a.boat.heading += sv * n() / a.boat.speed.max(1.0);
    }
    env.refresh_observation();
}

/// Replaces the live attackers of `env` by its escorts' fused tracks:
/// each track, closest first, takes the place of the nearest live attacker
/// not yet taken (its position, and heading and speed through the water
/// from the track's velocity less the current); a live attacker no track
/// stands for is left out (marked sunk in the branch). Returns which
/// attacker each track became, as (track id, attacker index).
pub fn attackers_from_tracks(env: &mut Env) -> Vec<(u32, usize)> {
    let tracks = env.observation().attackers.clone();
    let w = env.world_mut();
    let current = w.current;
    let mut taken = vec![false; w.attackers.len()];
    let mut became = Vec::with_capacity(tracks.len());
    for t in &tracks {
        let nearest = w
            .attackers
            .iter()
            .enumerate()
            .filter(|(j, a)| a.alive && !taken[*j])
            .min_by(|(_, a), (_, b)| {
                let da = (a.boat.position.x - t.position.x).hypot(a.boat.position.y - t.position.y);
                let db = (b.boat.position.x - t.position.x).hypot(b.boat.position.y - t.position.y);
                da.total_cmp(&db)
            })
            .map(|(j, _)| j);
        let Some(j) = nearest else { continue };
        taken[j] = true;
        became.push((t.track_id, j));
        let b = &mut w.attackers[j].boat;
        b.position.x = t.position.x;
        b.position.y = t.position.y;
        b.velocity.x = t.velocity.x;
        b.velocity.y = t.velocity.y;
        let (wx, wy) = (t.velocity.x - current.x, t.velocity.y - current.y);
        b.heading = wy.atan2(wx);
        b.speed = wx.hypot(wy);
    }
    for (a, seen) in w.attackers.iter_mut().zip(&taken) {
        if a.alive && !seen {
            a.alive = false;
        }
    }
    env.refresh_observation();
    became
}

/// Steps `env` with `escort` for `ticks` ticks, or to the episode's end.
pub fn advance(env: &mut Env, escort: &mut ScriptedEscort, ticks: u64) {
    let mut actions = Vec::new();
    for _ in 0..ticks {
        if env.outcome().is_some() {
            return;
        }
        escort.act_into(env.observation(), &mut actions);
        env.step(&actions);
    }
}

/// What a branch's attackers fly, on the mission clock: a rule tactic
/// ([`RuleOpponent::on_mission_clock`]) or a learned attacker's plan on one
/// side ([`PlannedAttack::on_mission_clock`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AttackerModel {
    /// One of the rule tactics.
    Rule(Tactic),
    /// A bundled learned attacker's plan.
    Plan {
        /// The attacker's `--opponent` name.
        name: &'static str,
        /// Its plan.
        plan: AttackPlan,
        /// Flown on the mirror side (its bearings clockwise).
        mirrored: bool,
    },
}

impl AttackerModel {
    /// Its name in results: the tactic's, or the learned attacker's with
    /// `/mirrored` for the mirror side.
    pub fn name(&self) -> String {
        match self {
            AttackerModel::Rule(t) => t.name().to_string(),
            AttackerModel::Plan { name, mirrored, .. } if *mirrored => format!("{name}/mirrored"),
            AttackerModel::Plan { name, .. } => name.to_string(),
        }
    }

    /// The attackers' controller a branch flies under this model.
    pub fn policy(&self) -> Box<dyn AttackerPolicy> {
        match *self {
            AttackerModel::Rule(t) => Box::new(RuleOpponent::on_mission_clock(t)),
            AttackerModel::Plan { plan, mirrored, .. } => {
                Box::new(PlannedAttack::on_mission_clock(plan, mirrored))
            }
        }
    }

    /// The models an identification weighs: the rule tactics in
    /// [`Tactic::ALL`]'s order, then, with `learned`, every bundled learned
    /// attacker on its side and mirrored.
    pub fn library(learned: bool) -> Vec<AttackerModel> {
        let rules = Tactic::ALL.iter().map(|&t| AttackerModel::Rule(t));
        let plans = crate::attack_plan::learned()
            .iter()
            .filter(|_| learned)
            .flat_map(|a| {
                [false, true].map(|mirrored| AttackerModel::Plan {
                    name: a.name,
                    plan: a.plan,
                    mirrored,
                })
            });
        rules.chain(plans).collect()
    }
}

/// How much of a tactic's past prediction errors a decision keeps: the
/// errors of about the last five periods count, so an opponent that
/// switches tactic (the adaptive one) is followed.
const IDENTIFY_MEMORY: f64 = 0.8;

/// A prediction further off than this counts as this far, m (a track
/// re-associated or an attacker the branch lost does not swamp the rest).
const IDENTIFY_MISS_M: f32 = 300.0;

/// The planner's opponent model on board: which of its models
/// ([`AttackerModel::library`]: the rule tactics, and with
/// `identify_learned` the learned plans) the raid flies, judged by
/// prediction. At each decision it takes the world it
/// kept at the previous one, replaces the attackers by that decision's
/// tracks, rolls each model (on the mission clock) for the period just past
/// with the escorts under the tasking they were given, and compares where
/// each put the tracked attackers with where the tracks are now (squared
/// distance per track, capped at [`IDENTIFY_MISS_M`]). The errors add up
/// over the episode, older ones discounted by [`IDENTIFY_MEMORY`]; the
/// model with the least is the model. Only the fleet's own tracks and
/// orders enter, never the attackers' truth.
#[derive(Clone)]
pub struct Identifier {
    /// The episode at the last decision and the escort as tasked then.
    last: Option<(Env, ScriptedEscort)>,
    /// The models it weighs.
    models: Vec<AttackerModel>,
    /// Per model, the discounted squared error.
    error: Vec<f64>,
}

impl Default for Identifier {
    /// The identifier over the rule tactics.
    fn default() -> Identifier {
        Identifier::over(AttackerModel::library(false))
    }
}

impl Identifier {
    /// The identifier over `models` (the first is the model until any
    /// evidence).
    pub fn over(models: Vec<AttackerModel>) -> Identifier {
        Identifier {
            last: None,
            error: vec![0.0; models.len()],
            models,
        }
    }

    /// The identifier `config` asks for: over the rule tactics, and the
    /// learned plans with `identify_learned`.
    pub fn for_config(config: &PlannerConfig) -> Identifier {
        Identifier::over(AttackerModel::library(config.identify_learned))
    }

    /// The models it weighs, in the order of [`Identifier::identified_index`].
    pub fn models(&self) -> &[AttackerModel] {
        &self.models
    }

    /// Scores every model on the period since the last decision.
    fn update(&mut self, env: &Env) {
        let Some((then, escort)) = self.last.take() else {
            return;
        };
        let ticks = env.world().tick - then.world().tick;
        let seen = &env.observation().attackers;
        let future = episode_seed(env.seed() ^ 0x1de7_71f1, then.world().tick);
        for (k, model) in self.models.iter().enumerate() {
            let mut branch = then.clone();
            branch.reseed(future);
            branch.set_attacker_policy(model.policy());
            let became = attackers_from_tracks(&mut branch);
            advance(&mut branch, &mut escort.clone(), ticks);
            let (mut sum, mut n) = (0.0, 0u32);
            for (id, j) in became {
                let a = &branch.world().attackers[j];
                let Some(t) = seen.iter().find(|t| t.track_id == id) else {
                    continue;
                };
                if a.alive {
                    let miss = (a.boat.position.x - t.position.x)
                        .hypot(a.boat.position.y - t.position.y)
                        .min(IDENTIFY_MISS_M);
                    sum += f64::from(miss * miss);
                    n += 1;
                }
            }
            let error = if n > 0 { sum / f64::from(n) } else { 0.0 };
            self.error[k] = IDENTIFY_MEMORY * self.error[k] + error;
        }
    }

    /// The index in [`Identifier::models`] of the model that has predicted
    /// the tracks best (the first, straight-charge, until any evidence).
    pub fn identified_index(&self) -> usize {
        (0..self.error.len())
            .min_by(|&a, &b| self.error[a].total_cmp(&self.error[b]))
            .unwrap_or(0)
    }

    /// The model that has predicted the tracks best.
    pub fn identified(&self) -> AttackerModel {
        self.models[self.identified_index()]
    }

    /// The model a decision at the current tick of `env` has its branches
    /// fly: with `identify_attackers`, the one that has predicted the
    /// tracks best once the period just past is scored (call it once per
    /// decision); else the fixed tactic, or `None` for the episode's own
    /// opponent.
    pub fn model(&mut self, config: &PlannerConfig, env: &Env) -> Option<AttackerModel> {
        if config.identify_attackers {
            self.update(env);
            Some(self.identified())
        } else {
            config.attacker_model.map(AttackerModel::Rule)
        }
    }

    /// Keeps the episode as it is at a decision, with the escort as it has
    /// just been tasked, for the next decision's scoring.
    pub fn remember(&mut self, env: &Env, escort: &ScriptedEscort) {
        self.last = Some((env.clone(), escort.clone()));
    }
}

/// Rolls `tasking` for one period on a branch of `env`, then the doctrine,
/// and scores the end.
/// `model`: what the branch's attackers fly (on the mission clock), or
/// `None` for the episode's own opponent.
pub fn rollout(
    env: &Env,
    escort: &ScriptedEscort,
    tasking: &Tasking,
    future: u64,
    planner: &PlannerConfig,
    model: Option<AttackerModel>,
) -> f64 {
    let mut branch = env.clone();
    branch.reseed(future);
    if let Some(m) = model {
        branch.set_attacker_policy(m.policy());
    }
    if planner.from_tracks {
        attackers_from_tracks(&mut branch);
    }
    if planner.state_noise > 0.0 {
        blur_attackers(&mut branch, planner.state_noise as f32, future);
    }
    let mut ctrl = escort.clone();
    ctrl.controller_mut().set_tasking(tasking.clone());
    let start = branch.world().tick;
    let stop = planner.horizon_ticks.map_or(u64::MAX, |h| start + h);
    let mut actions = Vec::new();
    while branch.outcome().is_none() && branch.world().tick < stop {
        if branch.world().tick == start + planner.period_ticks {
            ctrl.controller_mut().set_tasking(Tasking::Doctrine);
        }
        ctrl.act_into(branch.observation(), &mut actions);
        branch.step(&actions);
    }
    score(&branch.summary(), env.config(), planner.damage_weight)
}

/// One decision: the plans that were on the table, each one's mean score
/// over the decision's shared futures, and the one taken.
#[derive(Debug, Clone)]
pub struct Decision {
    /// The options, the doctrine's own first ([`options`]).
    pub options: Vec<PlanOption>,
    /// Each option's mean rollout score.
    pub means: Vec<f64>,
    /// The index of the option taken ([`pick_over_doctrine`]).
    pub taken: usize,
}

impl Decision {
    /// The plan taken.
    pub fn plan(&self) -> &PlanOption {
        &self.options[self.taken]
    }
}

/// The planner's decision at the current tick of `env`: every option
/// rolled over the same `planner.reseeds` futures, the branches' attackers
/// flying `model` (`None`: the episode's own opponent). `None` when
/// nothing but the doctrine's own is on the table (no threat engaged, or
/// no candidate applies).
pub fn decide(
    env: &Env,
    escort: &ScriptedEscort,
    planner: &PlannerConfig,
    model: Option<AttackerModel>,
) -> Option<Decision> {
    let options = options(env.observation(), escort, &planner.candidates);
    if options.len() <= 1 {
        return None;
    }
    let tick = env.world().tick;
    let futures: Vec<u64> = (0..planner.reseeds as u64)
        .map(|m| episode_seed(env.seed() ^ tick.wrapping_mul(0x9e37_79b9_7f4a_7c15), m))
        .collect();
    let means: Vec<f64> = options
        .iter()
        .map(|o| {
            futures
                .iter()
                .map(|&f| rollout(env, escort, &o.tasking, f, planner, model))
                .sum::<f64>()
                / futures.len() as f64
        })
        .collect();
    let taken = pick_over_doctrine(&means, planner.margin);
    Some(Decision {
        options,
        means,
        taken,
    })
}

/// The planner on board for one swarm's episode, as the fleet controller
/// runs it: it keeps its own copy of the escorts' doctrine (the branches
/// roll the doctrine the actor imitates, with its pursuit memory), decides
/// every `period_ticks` ticks, and gives the tasking in force at every
/// tick. What it reads of the episode is the fleet's: the escorts, the
/// HVU, the chart and the current, and the attackers only as the fleet's
/// tracks (its configuration must say `from_tracks`).
#[derive(Clone)]
pub struct OnBoard {
    config: PlannerConfig,
    escort: ScriptedEscort,
    identifier: Identifier,
    tasking: Tasking,
    next_decision: u64,
    decisions: u32,
    departures: u32,
    /// Decision ticks per model of the identifier's.
    identified: Vec<u32>,
}

impl OnBoard {
    /// The planner for an episode of `scenario`, deciding as `config` says.
    /// Refuses settings that cannot plan, and a planner that would read
    /// the attackers' truth (`from_tracks` unset).
    pub fn new(scenario: &ScenarioConfig, config: PlannerConfig) -> Result<OnBoard, ConfigError> {
        config.validate()?;
        refuse_unless!(
            config.from_tracks,
            "a planner on board knows the attackers only as the fleet's tracks: \
             from_tracks must be set"
        );
        let escort = ScriptedEscort::with_doctrine(scenario, config.doctrine());
        let identifier = Identifier::for_config(&config);
        Ok(OnBoard {
            identified: vec![0; identifier.models().len()],
            config,
            escort,
            identifier,
            tasking: Tasking::Doctrine,
            next_decision: 0,
            decisions: 0,
            departures: 0,
        })
    }

    /// The tasking in force at the current tick of `env`, deciding first
    /// when a decision is due. Call it once per tick, in order: between
    /// decisions it keeps the doctrine's pursuit memory as the escorts'.
    pub fn tasking(&mut self, env: &Env) -> &Tasking {
        let tick = env.world().tick;
        if tick >= self.next_decision {
            self.next_decision = tick + self.config.period_ticks;
            let model = self.identifier.model(&self.config, env);
            if self.config.identify_attackers {
                self.identified[self.identifier.identified_index()] += 1;
            }
            self.tasking = match decide(env, &self.escort, &self.config, model) {
                Some(d) => {
                    self.decisions += 1;
                    if d.taken != 0 {
                        self.departures += 1;
                    }
                    d.plan().tasking.clone()
                }
                None => Tasking::Doctrine,
            };
            self.escort
                .controller_mut()
                .set_tasking(self.tasking.clone());
            if self.config.identify_attackers {
                self.identifier.remember(env, &self.escort);
            }
        }
        self.escort.controller_mut().intents(env.observation());
        &self.tasking
    }

    /// Decisions made so far (ticks where more than the doctrine's own
    /// plan was on the table).
    pub fn decisions(&self) -> u32 {
        self.decisions
    }

    /// Decisions that left the doctrine's own plan.
    pub fn departures(&self) -> u32 {
        self.departures
    }

    /// The model the planner's branches fly now, when it identifies one.
    pub fn identified(&self) -> Option<AttackerModel> {
        self.config
            .identify_attackers
            .then(|| self.identifier.identified())
    }

    /// How many decision ticks identified each of its models, by name
    /// ([`AttackerModel::name`]), in the identifier's order.
    pub fn identified_counts(&self) -> Vec<(String, u32)> {
        self.identifier
            .models()
            .iter()
            .zip(&self.identified)
            .map(|(m, &n)| (m.name(), n))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Preset;

    /// The tactic the identifier settles on over the first `ticks` of the
    /// episode of `seed` against `tactic`, the escorts on the tuned
    /// doctrine, a decision every 25 ticks.
    fn identify(tactic: Tactic, seed: u64, ticks: u64) -> Tactic {
        let mut cfg = Preset::V4v3.config();
        cfg.opponent = crate::OpponentConfig::Rule(tactic);
        match identified_after(&cfg, seed, ticks, Identifier::default()).identified() {
            AttackerModel::Rule(t) => t,
            other => panic!("a rule identifier named {other:?}"),
        }
    }

    /// `identifier` after the first `ticks` of the episode of `cfg` and
    /// `seed`, the escorts on the tuned doctrine, a decision every 25 ticks.
    fn identified_after(
        cfg: &ScenarioConfig,
        seed: u64,
        ticks: u64,
        mut identifier: Identifier,
    ) -> Identifier {
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut escort = ScriptedEscort::with_doctrine(cfg, Doctrine::tuned());
        let mut actions = Vec::new();
        while env.world().tick < ticks && env.outcome().is_none() {
            if env.world().tick.is_multiple_of(25) {
                identifier.update(&env);
                identifier.remember(&env, &escort);
            }
            escort.act_into(env.observation(), &mut actions);
            env.step(&actions);
        }
        identifier
    }

    #[test]
    fn the_identifier_tells_the_ring_and_the_dodging_charge_from_a_straight_charge() {
        // 40 s in, a ring holding 1.6 km out and a straight charge differ
        // by hundreds of metres a period; the dodging charge only shows
        // once escorts come near, a minute and a half in.
        assert_eq!(
            identify(Tactic::CirclePatrol, 21, 200),
            Tactic::CirclePatrol
        );
        assert_eq!(
            identify(Tactic::EvasiveCharge, 22, 450),
            Tactic::EvasiveCharge
        );
        let straight = identify(Tactic::StraightCharge, 23, 450);
        assert!(
            matches!(straight, Tactic::StraightCharge | Tactic::Pack),
            "a straight charge was taken for {straight:?}"
        );
    }

    #[test]
    fn a_learned_plan_resumed_on_the_drawn_side_flies_the_episodes_raid_tick_for_tick() {
        let plan = crate::attack_plan::learned()
            .iter()
            .max_by(|a, b| a.plan.hold_s.total_cmp(&b.plan.hold_s))
            .expect("the bundled population")
            .plan;
        let mut cfg = Preset::V4v3.config();
        cfg.opponent = crate::OpponentConfig::Planned(plan);
        let env = Env::new(cfg.clone(), 41).unwrap();
        let escort = ScriptedEscort::with_doctrine(&cfg, Doctrine::tuned());
        let fly = |model: Option<bool>| {
            let mut branch = env.clone();
            if let Some(mirrored) = model {
                branch
                    .set_attacker_policy(Box::new(PlannedAttack::on_mission_clock(plan, mirrored)));
            }
            advance(&mut branch, &mut escort.clone(), 300);
            branch.world().attackers.clone()
        };
        let real = fly(None);
        let sides = [fly(Some(false)), fly(Some(true))];
        // One side is the episode's draw: the same raid, bit for bit, its
        // clock and axis taken from the mission's start. (The other is its
        // mirror image, often the same raid: attackers far off the ring
        // turn toward it at the same capped rate on either side.)
        assert!(sides.contains(&real));
    }

    #[test]
    fn the_identifier_over_the_library_finds_a_learned_raid_among_the_rule_tactics() {
        let library = AttackerModel::library(true);
        let learned = crate::attack_plan::learned();
        assert_eq!(library.len(), Tactic::ALL.len() + 2 * learned.len());
        let names: std::collections::BTreeSet<String> = library.iter().map(|m| m.name()).collect();
        assert_eq!(names.len(), library.len(), "every model has its own name");
        let rules = AttackerModel::library(false);
        assert_eq!(rules.len(), Tactic::ALL.len());
        assert!(
            library.starts_with(&rules),
            "the rule tactics first, in order"
        );

        // With exact tracks (no sensor noise) the raid's own plan predicts
        // them exactly, and no other model does.
        for (k, a) in learned.iter().enumerate() {
            let mut cfg = Preset::V4v3.config();
            cfg.sensors.noise_multiplier = 0.0;
            cfg.opponent = crate::OpponentConfig::Planned(a.plan);
            let identifier =
                identified_after(&cfg, 50 + k as u64, 400, Identifier::over(library.clone()));
            match identifier.identified() {
                AttackerModel::Plan { name, .. } => assert_eq!(name, a.name),
                other => panic!("{} taken for {}", a.name, other.name()),
            }
        }
    }

    #[test]
    fn a_blurred_branch_moves_every_live_attacker_by_about_a_radar_sigma() {
        let cfg = Preset::V4v3.config();
        let mut env = Env::new(cfg.clone(), 11).unwrap();
        let mut escort = ScriptedEscort::with_doctrine(&cfg, Doctrine::tuned());
        advance(&mut env, &mut escort, 100);
        env.world_mut().attackers[0].alive = false;
        let before = env.world().attackers.clone();
        let mut branch = env.clone();
        blur_attackers(&mut branch, 1.0, 5);
        let radar = cfg.sensors.radar;
        for (a, b) in before.iter().zip(&branch.world().attackers) {
            let moved = a.boat.position.distance(b.boat.position);
            if a.alive {
                // Two axes of at most 15 m + 1% of some kilometres, 1 sigma each.
                assert!(
                    moved > 0.0 && moved < 8.0 * (radar.position_sigma_m + 40.0),
                    "{moved}"
                );
            } else {
                assert_eq!(moved, 0.0, "a neutralized attacker stays where it sank");
            }
        }
        // The same seed blurs the same way; the episode itself is untouched.
        let mut again = env.clone();
        blur_attackers(&mut again, 1.0, 5);
        assert_eq!(again.world().attackers, branch.world().attackers);
        assert_eq!(env.world().attackers, before);
    }

    #[test]
    fn a_branch_from_the_tracks_holds_the_tracked_attackers_where_the_escorts_see_them() {
        let cfg = Preset::V4v3.config();
        let mut env = Env::new(cfg.clone(), 12).unwrap();
        let mut escort = ScriptedEscort::with_doctrine(&cfg, Doctrine::tuned());
        advance(&mut env, &mut escort, 150);
        let tracks = env.observation().attackers.clone();
        assert!(!tracks.is_empty(), "the raid is tracked by now");
        let truth = env.world().attackers.clone();
        let mut branch = env.clone();
        attackers_from_tracks(&mut branch);
        let live: Vec<_> = branch
            .world()
            .attackers
            .iter()
            .filter(|a| a.alive)
            .collect();
        assert!(live.len() <= tracks.len());
        for a in &live {
            assert!(
                tracks.iter().any(|t| t.position.x == a.boat.position.x
                    && t.position.y == a.boat.position.y),
                "a live attacker of the branch stands where a track is"
            );
        }
        // The branch holds the tracks, not the truth; the episode keeps the truth.
        assert_ne!(branch.world().attackers, truth);
        assert_eq!(env.world().attackers, truth);
    }

    #[test]
    fn swaps_exchange_two_primaries_and_keep_the_second() {
        let t = |e, k, s| Task {
            escort_id: e,
            track_id: k,
            second: s,
        };
        let current = vec![
            t(1, 11, false),
            t(2, 12, false),
            t(3, 13, false),
            t(4, 11, true),
        ];
        let swaps = Candidate::Swaps.taskings(&current, 3);
        assert_eq!(swaps.len(), 3);
        assert_eq!(
            swaps[0],
            Tasking::Held(vec![
                t(1, 12, false),
                t(2, 11, false),
                t(3, 13, false),
                t(4, 11, true)
            ])
        );
        assert!(Candidate::TwoTeams.taskings(&current, 2).is_empty());
        assert!(Candidate::SecondOn(2).taskings(&current, 2).is_empty());
    }

    #[test]
    fn the_planner_on_board_reads_only_the_tracks_and_holds_its_tasking_between_decisions() {
        let mut cfg = Preset::V4v3.config();
        cfg.opponent = crate::OpponentConfig::Rule(Tactic::DecoyFlank);
        let clairvoyant = PlannerConfig {
            from_tracks: false,
            identify_attackers: false,
            identify_learned: false,
            ..PlannerConfig::on_board(false)
        };
        let e = OnBoard::new(&cfg, clairvoyant).err().unwrap().to_string();
        assert!(e.contains("from_tracks"), "{e}");
        let zero_d = PlannerConfig {
            period_ticks: 0,
            ..PlannerConfig::on_board(false)
        };
        assert!(OnBoard::new(&cfg, zero_d).is_err());
        let learned_alone = PlannerConfig {
            identify_attackers: false,
            identify_learned: true,
            ..PlannerConfig::on_board(false)
        };
        let e = learned_alone.validate().unwrap_err().to_string();
        assert!(e.contains("identifying the attackers"), "{e}");

        // Cheap settings: one future, rollouts cut 50 ticks past the period.
        let config = PlannerConfig {
            reseeds: 1,
            horizon_ticks: Some(75),
            ..PlannerConfig::on_board(false)
        };
        let mut planner = OnBoard::new(&cfg, config).unwrap();
        let mut env = Env::new(cfg.clone(), 31).unwrap();
        let mut escort = ScriptedEscort::with_doctrine(&cfg, Doctrine::tuned());
        let mut actions = Vec::new();
        let mut changes = Vec::new();
        let mut last = Tasking::Doctrine;
        while env.world().tick < 400 && env.outcome().is_none() {
            let t = planner.tasking(&env).clone();
            if t != last {
                changes.push(env.world().tick);
                last = t.clone();
            }
            escort.controller_mut().set_tasking(t);
            escort.act_into(env.observation(), &mut actions);
            env.step(&actions);
        }
        assert!(planner.decisions() > 0, "no threat was ever engaged");
        assert!(
            changes.iter().all(|t| t % 25 == 0),
            "the tasking changed between decisions: {changes:?}"
        );
        assert!(planner.identified().is_some());
    }
}
