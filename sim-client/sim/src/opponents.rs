//! The attackers' side: the observation an attacker policy sees
//! ([`AttackerObservation`]), the trait every attacker controller implements
//! ([`AttackerPolicy`], the hook for the trainer's learned opponents), the five
//! rule tactics ([`Tactic`]) and the adaptive opponent that switches tactic
//! within an episode when the current one stalls, and the controller that
//! flies a learned attack plan ([`PlannedAttack`], the plan itself in
//! [`crate::attack_plan`]).
//!
//! Rule tactics see ground truth (positions of every boat) and the chart: they
//! model a capable, well-informed adversary, and the simulator's fairness
//! question is about the escorts' information, not the attackers'.

use std::f32::consts::{PI, TAU};

use domain::{Action, HvuState};
use parry2d::math::Vector as V2;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::attack_plan::{learned, AttackPlan};
use crate::boat::BoatConfig;
use crate::geometry::Map;

/// Who drives the attackers in a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
pub enum OpponentConfig {
    /// One rule tactic for every episode.
    Rule(Tactic),
    /// A rule tactic drawn uniformly for each episode (from the episode seed).
    #[default]
    RandomRule,
    /// Starts with a random tactic and switches when it stalls.
    Adaptive(AdaptiveConfig),
    /// One attack plan flown every episode (a learned attacker, or a
    /// candidate of `trainer train-attackers`).
    Planned(AttackPlan),
    /// A learned attacker of the bundled population
    /// ([`crate::attack_plan::learned`]) drawn for each episode.
    Learned,
    /// An opponent drawn for each episode by weight: a scenario's expected
    /// threat.
    Mix(TacticMix),
}

/// Weights over the opponents an episode's is drawn from; the ones not
/// named weigh 0, and at least one must weigh more.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TacticMix {
    /// [`Tactic::StraightCharge`].
    pub straight_charge: f32,
    /// [`Tactic::Pack`].
    pub pack: f32,
    /// [`Tactic::CirclePatrol`].
    pub circle_patrol: f32,
    /// [`Tactic::DecoyFlank`].
    pub decoy_flank: f32,
    /// [`Tactic::EvasiveCharge`].
    pub evasive_charge: f32,
    /// The adaptive opponent with its default settings.
    pub adaptive: f32,
    /// A bundled learned attacker, itself drawn uniformly.
    pub learned: f32,
}

impl TacticMix {
    fn weights(&self) -> [f32; 7] {
        [
            self.straight_charge,
            self.pack,
            self.circle_patrol,
            self.decoy_flank,
            self.evasive_charge,
            self.adaptive,
            self.learned,
        ]
    }

    pub(crate) fn validate(&self) -> Result<(), crate::ConfigError> {
        let w = self.weights();
        if w.iter().any(|x| !(x.is_finite() && *x >= 0.0)) || w.iter().sum::<f32>() <= 0.0 {
            return Err(crate::ConfigError::Invalid {
                field: "opponent.Mix",
                reason: "weights must be finite, >= 0, and not all 0",
            });
        }
        Ok(())
    }
}

/// When the adaptive opponent gives up on its current tactic.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AdaptiveConfig {
    /// Never switch sooner than this after the last switch, s.
    pub min_dwell_s: f32,
    /// Switch when for this long no damage was dealt and no attacker got 200 m
    /// closer to the HVU (and at least `min_dwell_s` passed), s.
    pub stall_s: f32,
    /// Switch this long after losing an attacker if no damage was dealt since, s.
    pub loss_reaction_s: f32,
}

impl Default for AdaptiveConfig {
    fn default() -> Self {
        AdaptiveConfig {
            min_dwell_s: 20.0,
            stall_s: 50.0,
            loss_reaction_s: 10.0,
        }
    }
}

/// The five rule tactics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Tactic {
    /// Every attacker runs straight at the HVU (lead pursuit) and holds at stand-off range.
    StraightCharge,
    /// Attackers first rally into a tight pack, then charge together line abreast.
    Pack,
    /// Attackers hold a ring about 1.6 km around the HVU, spread over its threatened
    /// side, then dash in together from different bearings.
    CirclePatrol,
    /// One decoy charges the HVU's bow and dodges escorts; the others swing wide
    /// to its quarters and strike once the escorts are drawn to the decoy.
    DecoyFlank,
    /// Our own: a charge that dodges. Each attacker jinks (sinusoidal heading
    /// offset) once escorts are within 800 m and steers away from any escort
    /// closer than 350 m while still closing on the HVU, so a single pursuer
    /// struggles to stay within intercept radius and a double team pays off.
    EvasiveCharge,
}

impl Tactic {
    /// All tactics.
    pub const ALL: [Tactic; 5] = [
        Tactic::StraightCharge,
        Tactic::Pack,
        Tactic::CirclePatrol,
        Tactic::DecoyFlank,
        Tactic::EvasiveCharge,
    ];

    /// Short name.
    pub fn name(self) -> &'static str {
        match self {
            Tactic::StraightCharge => "straight-charge",
            Tactic::Pack => "pack",
            Tactic::CirclePatrol => "circle-patrol",
            Tactic::DecoyFlank => "decoy-flank",
            Tactic::EvasiveCharge => "evasive-charge",
        }
    }
}

/// One attacker's own state, as its controller sees it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct AttackerSelf {
    /// Still in the fight (not neutralized).
    pub alive: bool,
    /// Position, m.
    pub position: domain::Vec2,
    /// Heading, rad.
    pub heading: f32,
    /// Speed through the water, m/s.
    pub speed: f32,
    /// Neutralization progress the escorts have built up on it, 0..1.
    pub neutralization: f32,
}

/// A boat seen by the attackers (ground truth).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BoatTruth {
    /// Position, m.
    pub position: domain::Vec2,
    /// Velocity over ground, m/s.
    pub velocity: domain::Vec2,
    /// Heading, rad.
    pub heading: f32,
}

/// What an attacker controller observes each tick.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct AttackerObservation {
    /// Tick number within the episode.
    pub tick: u64,
    /// Mission time, s.
    pub sim_time: f64,
    /// Control period, s.
    pub dt_s: f32,
    /// Every attacker, alive or not, in a fixed order.
    pub attackers: Vec<AttackerSelf>,
    /// Every escort (ground truth).
    pub escorts: Vec<BoatTruth>,
    /// The HVU, with its cumulative damage.
    pub hvu: HvuState,
    /// Attackers damage the HVU within this range, m.
    pub weapon_range_m: f32,
    /// Escorts neutralize attackers within this radius, m.
    pub intercept_radius_m: f32,
    /// Attacker kinematic limits.
    pub boat: BoatConfig,
}

/// Drives every attacker of one environment; implemented by the rule tactics,
/// the adaptive opponent and (in the trainer) learned opponents.
pub trait AttackerPolicy: Send {
    /// Starts a new episode with `num_attackers` attackers on `map`.
    fn reset(&mut self, map: &Map, num_attackers: usize, seed: u64);
    /// Writes one action per attacker into `out` (`out.len() == obs.attackers.len()`;
    /// actions of neutralized attackers are ignored).
    fn act(&mut self, obs: &AttackerObservation, map: &Map, out: &mut [Action]);
    /// The rule tactic currently in use, if the policy is rule-based.
    fn current_tactic(&self) -> Option<Tactic> {
        None
    }
    /// Number of tactic switches this episode (adaptive opponents).
    fn switches(&self) -> u32 {
        0
    }
    /// A copy of this policy in its current state (what [`crate::Env`]'s
    /// `Clone` uses to branch an episode).
    fn box_clone(&self) -> Box<dyn AttackerPolicy>;
    /// Replaces the random stream of its future draws with one seeded by
    /// `seed`, keeping every other part of its state: a branched episode
    /// then draws its own future (wait times, tactic switches, jinks)
    /// instead of replaying the original's.
    fn reseed(&mut self, seed: u64);
}

impl Clone for Box<dyn AttackerPolicy> {
    fn clone(&self) -> Self {
        self.box_clone()
    }
}

fn to_v(p: domain::Vec2) -> V2 {
    V2::new(p.x, p.y)
}

/// Deflects a desired heading around obstacles on the chart: a compact
/// obstacle (a rock, a convex island) by the tangent to its inflated
/// bounding circle, then an outline (a coast, a bay, an island that is not
/// convex, whose bounding circle may span the sea) by the nearest heading
/// its shape leaves clear.
pub(crate) fn avoid(
    map: &Map,
    pos: V2,
    cur: f32,
    heading: f32,
    lookahead: f32,
    margin: f32,
) -> f32 {
    let mut h = heading;
    for _ in 0..2 {
        let d = V2::from_angle(h);
        let mut best: Option<(f32, V2, f32)> = None;
        for o in map.obstacles.iter().filter(|o| o.is_compact()) {
            let rel = o.center - pos;
            let r = o.bound_radius + margin;
            let t = rel.dot(d);
            if t < -r || t > lookahead + r {
                continue;
            }
            let perp = rel.perp_dot(d).abs();
            if perp >= r {
                continue;
            }
            if best.is_none_or(|(bt, _, _)| t < bt) {
                best = Some((t, rel, r));
            }
        }
        let Some((_, rel, r)) = best else { break };
        let dist = rel.length().max(1e-3);
        let to_c = rel.y.atan2(rel.x);
        let off = if dist > r {
            (r / dist).asin()
        } else {
            PI / 2.0
        } + 0.05;
        // Of the two tangents, take the one nearer the current heading (no dithering).
        h = nearer_first(cur, to_c + off, to_c - off)[0];
    }
    clear_of_outlines(map, pos, cur, h, lookahead, margin)
}

/// `left` and `right`, the one nearer the current heading `cur` first.
fn nearer_first(cur: f32, left: f32, right: f32) -> [f32; 2] {
    if domain::wrap_angle(left - cur).abs() <= domain::wrap_angle(right - cur).abs() {
        [left, right]
    } else {
        [right, left]
    }
}

/// The heading nearest `heading` (in 10 degree steps, the side nearer the
/// current heading `cur` first) along which no outline lies within
/// `lookahead` of a boat `margin` wide each side; `heading` itself when
/// none is clear.
fn clear_of_outlines(
    map: &Map,
    pos: V2,
    cur: f32,
    heading: f32,
    lookahead: f32,
    margin: f32,
) -> f32 {
    // No allocation: this runs for every attacker on every tick.
    let near = |o: &&crate::geometry::Obstacle| {
        !o.is_compact()
            && pos.distance_squared(o.center) <= (o.bound_radius + lookahead + margin).powi(2)
    };
    if !map.obstacles.iter().any(|o| near(&o)) {
        return heading;
    }
    let blocked = |h: f32| {
        let d = V2::from_angle(h);
        let side = d.perp() * margin;
        [V2::ZERO, side, -side].iter().any(|off| {
            map.obstacles
                .iter()
                .filter(near)
                .any(|o| o.ray_distance(pos + *off, d, lookahead).is_some())
        })
    };
    if !blocked(heading) {
        return heading;
    }
    let step = 10f32.to_radians();
    for k in 1..=18 {
        let pair = nearer_first(cur, heading + k as f32 * step, heading - k as f32 * step);
        if let Some(h) = pair.into_iter().find(|h| !blocked(*h)) {
            return h;
        }
    }
    heading
}

/// The rule tactics (one per episode or swapped in by [`AdaptiveOpponent`]).
#[derive(Debug, Clone)]
pub struct RuleOpponent {
    tactic: Tactic,
    rng: StdRng,
    /// Mission time at which the tactic (re)started, s (set on the first `act`).
    started: Option<f64>,
    /// Circle patrol: dwell before the dash; decoy-flank: latest strike time, s.
    wait_s: f32,
    /// Pack: the pack has rallied; circle/flank: the dash has begun.
    committed: bool,
    /// Per attacker phase offsets (jinking, ring slots).
    phase: Vec<f32>,
    /// Bearing (from the HVU) the ring or flanks are centred on, rad.
    axis: f32,
    /// The tactic's timers read the mission clock (as if it began at time
    /// 0) rather than starting at the first `act`.
    mission_clock: bool,
}

impl RuleOpponent {
    /// A rule opponent running `tactic`.
    pub fn new(tactic: Tactic) -> RuleOpponent {
        RuleOpponent {
            tactic,
            rng: StdRng::seed_from_u64(0),
            started: None,
            wait_s: 0.0,
            committed: false,
            phase: Vec::new(),
            axis: 0.0,
            mission_clock: false,
        }
    }

    /// A rule opponent running `tactic` as if it had run since the
    /// mission's start: its phase timers (the pack's rally, the ring's
    /// dwell, the flank's strike) read the mission clock, while its ring
    /// axis and phases are set from the raid as it first sees it. What a
    /// planner rolls when it takes over a raid already under way.
    pub fn on_mission_clock(tactic: Tactic) -> RuleOpponent {
        RuleOpponent {
            mission_clock: true,
            ..RuleOpponent::new(tactic)
        }
    }

    fn restart(&mut self, tactic: Tactic) {
        self.tactic = tactic;
        self.started = None;
        self.committed = false;
    }

    fn begin(&mut self, obs: &AttackerObservation) {
        self.started = Some(if self.mission_clock {
            0.0
        } else {
            obs.sim_time
        });
        self.committed = false;
        let hvu = to_v(obs.hvu.position);
        let alive: Vec<V2> = obs
            .attackers
            .iter()
            .filter(|a| a.alive)
            .map(|a| to_v(a.position))
            .collect();
        let centroid = if alive.is_empty() {
            hvu + V2::X
        } else {
            alive.iter().fold(V2::ZERO, |s, p| s + *p) / alive.len() as f32
        };
        let rel = centroid - hvu;
        self.axis = rel.y.atan2(rel.x);
        self.phase = (0..obs.attackers.len())
            .map(|_| self.rng.random_range(0.0..TAU))
            .collect();
        self.wait_s = match self.tactic {
            Tactic::CirclePatrol => self.rng.random_range(50.0..90.0),
            Tactic::DecoyFlank => self.rng.random_range(80.0..110.0),
            _ => 0.0,
        };
    }

    fn elapsed(&self, obs: &AttackerObservation) -> f32 {
        (obs.sim_time - self.started.unwrap_or(obs.sim_time)) as f32
    }
}

/// Heading and speed of a plain attack run on the HVU: lead pursuit from afar,
/// then a slow orbit at stand-off range (`standoff` of weapon range).
fn attack_run(obs: &AttackerObservation, p: V2, standoff: f32) -> (f32, f32) {
    let hvu = to_v(obs.hvu.position);
    let hv = V2::from_angle(obs.hvu.heading) * obs.hvu.speed;
    let rel = p - hvu;
    let d = rel.length();
    let vmax = obs.boat.max_speed_mps;
    let standoff = standoff * obs.weapon_range_m;
    if d > 1.3 * obs.weapon_range_m {
        let t = (d / vmax).min(60.0);
        let aim = hvu + hv * t - p;
        (aim.y.atan2(aim.x), vmax)
    } else {
        let ang = rel.y.atan2(rel.x) + 0.35;
        let aim = hvu + V2::from_angle(ang) * standoff + hv * 5.0 - p;
        let speed = (obs.hvu.speed + (d - standoff).max(0.0) * 0.1).clamp(4.0, vmax);
        (aim.y.atan2(aim.x), speed)
    }
}

/// The rule tactics' stand-off range, as a share of weapon range.
const RULE_STANDOFF: f32 = 0.6;

/// Escorts within this range set off an attacker's jink, m.
const JINK_RANGE_M: f32 = 800.0;

/// Adds dodging away from escorts closer than `radius` to a desired heading.
fn dodge(obs: &AttackerObservation, p: V2, heading: f32, radius: f32, weight: f32) -> f32 {
    let mut dir = V2::from_angle(heading);
    for e in &obs.escorts {
        let away = p - to_v(e.position);
        let d = away.length();
        if d < radius && d > 1e-3 {
            dir += away / d * (weight * (1.0 - d / radius));
        }
    }
    dir.y.atan2(dir.x)
}

impl AttackerPolicy for RuleOpponent {
    fn box_clone(&self) -> Box<dyn AttackerPolicy> {
        Box::new(self.clone())
    }

    fn reseed(&mut self, seed: u64) {
        self.rng = StdRng::seed_from_u64(seed);
    }

    fn reset(&mut self, _map: &Map, num_attackers: usize, seed: u64) {
        self.rng = StdRng::seed_from_u64(seed);
        self.started = None;
        self.committed = false;
        self.phase = vec![0.0; num_attackers];
    }

    fn act(&mut self, obs: &AttackerObservation, map: &Map, out: &mut [Action]) {
        if self.started.is_none() {
            self.begin(obs);
        }
        let t = self.elapsed(obs);
        let hvu = to_v(obs.hvu.position);
        let n_alive = obs.attackers.iter().filter(|a| a.alive).count().max(1);
        let centroid = obs
            .attackers
            .iter()
            .filter(|a| a.alive)
            .fold(V2::ZERO, |s, a| s + to_v(a.position))
            / n_alive as f32;
        let vmax = obs.boat.max_speed_mps;
        let dt = obs.dt_s;

        // Tactic-level phase changes.
        match self.tactic {
            Tactic::Pack if !self.committed => {
                let spread = obs
                    .attackers
                    .iter()
                    .filter(|a| a.alive)
                    .map(|a| to_v(a.position).distance(centroid))
                    .fold(0.0, f32::max);
                if spread < 150.0 || t > 40.0 {
                    self.committed = true;
                }
            }
            Tactic::CirclePatrol if !self.committed && t > self.wait_s => {
                self.committed = true;
            }
            Tactic::DecoyFlank if !self.committed => {
                let decoy = obs.attackers.iter().position(|a| a.alive);
                let decoy_close =
                    decoy.is_some_and(|i| to_v(obs.attackers[i].position).distance(hvu) < 900.0);
                let decoy_lost = !obs.attackers.first().is_some_and(|a| a.alive);
                if (decoy_close && t > 45.0) || decoy_lost || t > self.wait_s {
                    self.committed = true;
                }
            }
            _ => {}
        }

        let mut slot = 0usize;
        for (i, a) in obs.attackers.iter().enumerate() {
            if !a.alive {
                out[i] = Action::default();
                continue;
            }
            let p = to_v(a.position);
            let (mut heading, mut speed) = attack_run(obs, p, RULE_STANDOFF);
            match self.tactic {
                Tactic::StraightCharge => {}
                Tactic::Pack => {
                    let to_hvu = hvu - centroid;
                    let axis = to_hvu.normalize_or(V2::X);
                    let lateral = (slot as f32 - (n_alive as f32 - 1.0) / 2.0) * 60.0;
                    let ahead = (p - centroid).dot(axis);
                    if !self.committed {
                        // A moving rally point ahead of the pack's centroid.
                        let aim = centroid + axis.perp() * lateral + axis * 300.0 - p;
                        heading = aim.y.atan2(aim.x);
                        speed = (0.75 * vmax - ahead * 0.05).clamp(0.4 * vmax, vmax);
                    } else if p.distance(hvu) > 1.5 * obs.weapon_range_m {
                        let lead = V2::from_angle(obs.hvu.heading)
                            * (obs.hvu.speed * (p.distance(hvu) / vmax).min(60.0));
                        let aim = hvu + lead + axis.perp() * lateral - p;
                        heading = aim.y.atan2(aim.x);
                        speed = (0.95 * vmax - ahead * 0.05).clamp(0.6 * vmax, vmax);
                    }
                }
                Tactic::CirclePatrol if !self.committed => {
                    let n = n_alive as f32;
                    let spread = PI * 0.9;
                    let rel_slot = if n > 1.0 {
                        -spread / 2.0 + spread * slot as f32 / (n - 1.0)
                    } else {
                        0.0
                    };
                    let ang = self.axis + rel_slot + 0.004 * t;
                    let ring = 1_600.0;
                    let target = hvu + V2::from_angle(ang) * ring - p;
                    heading = target.y.atan2(target.x);
                    speed = (target.length() * 0.05 + 4.0).clamp(4.0, vmax);
                }
                Tactic::CirclePatrol => {}
                Tactic::DecoyFlank => {
                    let is_decoy = slot == 0;
                    if is_decoy {
                        // Heads for the HVU's bow, dodges escorts hard.
                        if p.distance(hvu) > 700.0 {
                            let bow = hvu + V2::from_angle(obs.hvu.heading) * 600.0 - p;
                            heading = bow.y.atan2(bow.x);
                        }
                        heading = dodge(obs, p, heading, 400.0, 2.0);
                    } else if !self.committed {
                        let side = if slot % 2 == 1 { 1.0 } else { -1.0 };
                        let ang = obs.hvu.heading + side * (2.0 + 0.15 * (slot / 2) as f32);
                        let wp = hvu + V2::from_angle(ang) * 1_400.0 - p;
                        heading = wp.y.atan2(wp.x);
                        speed = (wp.length() * 0.05 + 5.0).clamp(5.0, vmax);
                    }
                }
                Tactic::EvasiveCharge => {
                    let near = obs
                        .escorts
                        .iter()
                        .map(|e| to_v(e.position).distance(p))
                        .fold(f32::INFINITY, f32::min);
                    if near < JINK_RANGE_M {
                        heading += 0.4 * (0.6 * obs.sim_time as f32 + self.phase[i]).sin();
                    }
                    let w = if p.distance(hvu) < obs.weapon_range_m {
                        0.8
                    } else {
                        1.6
                    };
                    heading = dodge(obs, p, heading, 350.0, w);
                }
            }
            heading = avoid(map, p, a.heading, heading, 400.0, 40.0);
            out[i] = obs.boat.helm(dt).order(a.heading, a.speed, heading, speed);
            slot += 1;
        }
    }

    fn current_tactic(&self) -> Option<Tactic> {
        Some(self.tactic)
    }
}

/// An opponent that switches rule tactic within an episode when the current one
/// stalls (no damage dealt for a while) or right after losing an attacker.
#[derive(Debug, Clone)]
pub struct AdaptiveOpponent {
    cfg: AdaptiveConfig,
    inner: RuleOpponent,
    rng: StdRng,
    last_switch: f64,
    last_damage_time: f64,
    last_damage: f32,
    /// Closest approach of any attacker to the HVU at the last progress mark, m.
    ref_dist: f32,
    ref_time: f64,
    alive_at_switch: usize,
    loss_time: Option<f64>,
    switches: u32,
}

impl AdaptiveOpponent {
    /// An adaptive opponent with the given switching rules.
    pub fn new(cfg: AdaptiveConfig) -> AdaptiveOpponent {
        AdaptiveOpponent {
            cfg,
            inner: RuleOpponent::new(Tactic::StraightCharge),
            rng: StdRng::seed_from_u64(0),
            last_switch: 0.0,
            last_damage_time: 0.0,
            last_damage: 0.0,
            ref_dist: f32::INFINITY,
            ref_time: 0.0,
            alive_at_switch: 0,
            loss_time: None,
            switches: 0,
        }
    }
}

impl AttackerPolicy for AdaptiveOpponent {
    fn box_clone(&self) -> Box<dyn AttackerPolicy> {
        Box::new(self.clone())
    }

    fn reseed(&mut self, seed: u64) {
        self.rng = StdRng::seed_from_u64(seed ^ 0xada9_71fe);
        self.inner.reseed(seed);
    }

    fn reset(&mut self, map: &Map, num_attackers: usize, seed: u64) {
        self.rng = StdRng::seed_from_u64(seed ^ 0xada9_71fe);
        let first = Tactic::ALL[self.rng.random_range(0..Tactic::ALL.len())];
        self.inner = RuleOpponent::new(first);
        self.inner.reset(map, num_attackers, seed);
        self.last_switch = 0.0;
        self.last_damage_time = 0.0;
        self.last_damage = 0.0;
        self.ref_dist = f32::INFINITY;
        self.ref_time = 0.0;
        self.alive_at_switch = num_attackers;
        self.loss_time = None;
        self.switches = 0;
    }

    fn act(&mut self, obs: &AttackerObservation, map: &Map, out: &mut [Action]) {
        let now = obs.sim_time;
        if obs.hvu.damage > self.last_damage {
            self.last_damage = obs.hvu.damage;
            self.last_damage_time = now;
        }
        let hvu = to_v(obs.hvu.position);
        let closest = obs
            .attackers
            .iter()
            .filter(|a| a.alive)
            .map(|a| to_v(a.position).distance(hvu))
            .fold(f32::INFINITY, f32::min);
        // Closing in counts as progress, so a long approach is not a stall.
        if closest < self.ref_dist - 200.0 {
            self.ref_dist = closest;
            self.ref_time = now;
        }
        let alive = obs.attackers.iter().filter(|a| a.alive).count();
        if alive < self.alive_at_switch && self.loss_time.is_none() {
            self.loss_time = Some(now);
        }
        let since_switch = (now - self.last_switch) as f32;
        let since_damage = (now
            - self
                .last_damage_time
                .max(self.last_switch)
                .max(self.ref_time)) as f32;
        let loss_stall = self.loss_time.is_some_and(|lt| {
            (now - lt) as f32 > self.cfg.loss_reaction_s && self.last_damage_time < lt
        });
        if alive > 0
            && since_switch > self.cfg.min_dwell_s
            && (since_damage > self.cfg.stall_s || loss_stall)
        {
            let cur = self.inner.tactic;
            let k = self.rng.random_range(0..Tactic::ALL.len() - 1);
            let next = Tactic::ALL
                .into_iter()
                .filter(|t| *t != cur)
                .nth(k)
                .unwrap_or(cur);
            self.inner.restart(next);
            self.last_switch = now;
            self.alive_at_switch = alive;
            self.loss_time = None;
            self.ref_dist = closest;
            self.ref_time = now;
            self.switches += 1;
        }
        self.inner.act(obs, map, out);
    }

    fn current_tactic(&self) -> Option<Tactic> {
        Some(self.inner.tactic)
    }

    fn switches(&self) -> u32 {
        self.switches
    }
}

/// Flies one [`AttackPlan`]: the decoys and the main group gather on their
/// ring stations (moving along the ring to reach them, never across it) and
/// strike at their times (or as soon as an escort comes
/// within `commit_range_m`), then make the rule tactics' attack run at the
/// plan's stand-off, jinking and dodging as the plan says.
#[derive(Debug, Clone)]
pub struct PlannedAttack {
    plan: AttackPlan,
    rng: StdRng,
    /// Mission time of the first `act`, s.
    started: Option<f64>,
    /// The main group's bearing from the HVU in the world frame, rad.
    axis: f32,
    /// +1 or -1: the side the plan's bearings are taken to this episode.
    side: f32,
    /// Per attacker: has left its station to strike.
    striking: Vec<bool>,
    /// Per attacker jink phase.
    phase: Vec<f32>,
    /// Taken over under way ([`PlannedAttack::on_mission_clock`]): the
    /// side it is flown on, fixed rather than drawn.
    resumed_side: Option<f32>,
}

impl PlannedAttack {
    /// A controller flying `plan`.
    pub fn new(plan: AttackPlan) -> PlannedAttack {
        PlannedAttack {
            plan,
            rng: StdRng::seed_from_u64(0),
            started: None,
            axis: 0.0,
            side: 1.0,
            striking: Vec::new(),
            phase: Vec::new(),
            resumed_side: None,
        }
    }

    /// A controller flying `plan` as if it had flown it since the
    /// mission's start, on the side `mirrored` says (the plan's bearings
    /// taken clockwise instead of anticlockwise): its strike times read
    /// the mission clock, and its axis comes from the HVU's heading at the
    /// start of its path (the route is the fleet's own), not from the
    /// first `act`. What a planner rolls when it models a raid under way
    /// as this plan. Which attackers strike is read each tick from the
    /// clock and the escorts' range, as the plan reads it, so one an
    /// escort set off earlier and has since left is taken to be gathering.
    pub fn on_mission_clock(plan: AttackPlan, mirrored: bool) -> PlannedAttack {
        PlannedAttack {
            resumed_side: Some(if mirrored { -1.0 } else { 1.0 }),
            ..PlannedAttack::new(plan)
        }
    }
}

impl AttackerPolicy for PlannedAttack {
    fn box_clone(&self) -> Box<dyn AttackerPolicy> {
        Box::new(self.clone())
    }

    fn reseed(&mut self, seed: u64) {
        self.rng = StdRng::seed_from_u64(seed ^ 0x91a4_77ac);
    }

    fn reset(&mut self, map: &Map, num_attackers: usize, seed: u64) {
        self.rng = StdRng::seed_from_u64(seed ^ 0x91a4_77ac);
        self.started = None;
        self.side = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        self.striking = vec![false; num_attackers];
        self.phase = (0..num_attackers)
            .map(|_| self.rng.random_range(0.0..TAU))
            .collect();
        if let Some(side) = self.resumed_side {
            // The HVU starts its path on the path's first heading.
            self.side = side;
            self.started = Some(0.0);
            self.axis = map.path_point(0.0).1 + side * self.plan.axis_rad;
        }
    }

    fn act(&mut self, obs: &AttackerObservation, map: &Map, out: &mut [Action]) {
        let plan = self.plan;
        if self.started.is_none() {
            self.started = Some(obs.sim_time);
            self.axis = obs.hvu.heading + self.side * plan.axis_rad;
        }
        let n = obs.attackers.len();
        self.striking.resize(n, false);
        self.phase.resize(n, 0.0);
        let t = (obs.sim_time - self.started.unwrap_or(obs.sim_time)) as f32;
        let hvu = to_v(obs.hvu.position);
        let vmax = obs.boat.max_speed_mps;
        let decoys = plan.decoy_count(n);
        for (i, a) in obs.attackers.iter().enumerate() {
            if !a.alive {
                out[i] = Action::default();
                continue;
            }
            let p = to_v(a.position);
            let near = obs
                .escorts
                .iter()
                .map(|e| to_v(e.position).distance(p))
                .fold(f32::INFINITY, f32::min);
            let decoy = i < decoys;
            let (bearing, strike_at, group, slot) = if decoy {
                let bearing = self.axis + self.side * plan.decoy_axis_rad;
                (bearing, plan.hold_s * plan.decoy_lead, decoys, i)
            } else {
                (self.axis, plan.hold_s, n - decoys, i - decoys)
            };
            if t >= strike_at || near < plan.commit_range_m {
                self.striking[i] = true;
            }
            let (mut heading, speed) = if self.striking[i] {
                attack_run(obs, p, plan.standoff)
            } else {
                let offset = if group > 1 {
                    plan.spread_rad * (slot as f32 / (group - 1) as f32 - 0.5)
                } else {
                    0.0
                };
                // To the ring first, then along it toward the station, never
                // across it: aim at ring radius around where the HVU will be
                // in 10 s, at most half a radian of bearing ahead (a tenth
                // while off the ring by more than 300 m).
                let centre = hvu + V2::from_angle(obs.hvu.heading) * (obs.hvu.speed * 10.0);
                let rel = p - centre;
                let here = rel.y.atan2(rel.x);
                let reach = if (rel.length() - plan.ring_m).abs() > 300.0 {
                    0.1
                } else {
                    0.5
                };
                let turn = domain::wrap_angle(bearing + offset - here).clamp(-reach, reach);
                let aim = centre + V2::from_angle(here + turn) * plan.ring_m - p;
                let speed = (aim.length() * 0.05 + 4.0).clamp(4.0, vmax);
                (aim.y.atan2(aim.x), speed)
            };
            if near < JINK_RANGE_M {
                heading += plan.jink_rad * (0.6 * obs.sim_time as f32 + self.phase[i]).sin();
            }
            if plan.dodge_weight > 0.0 && plan.dodge_radius_m > 0.0 {
                heading = dodge(obs, p, heading, plan.dodge_radius_m, plan.dodge_weight);
            }
            heading = avoid(map, p, a.heading, heading, 400.0, 40.0);
            out[i] = obs
                .boat
                .helm(obs.dt_s)
                .order(a.heading, a.speed, heading, speed);
        }
    }
}

/// Builds the opponent of a config for one episode (`RandomRule` draws from `rng`).
pub(crate) fn build_opponent(cfg: &OpponentConfig, rng: &mut impl Rng) -> Box<dyn AttackerPolicy> {
    match cfg {
        OpponentConfig::Rule(t) => Box::new(RuleOpponent::new(*t)),
        OpponentConfig::RandomRule => Box::new(RuleOpponent::new(
            Tactic::ALL[rng.random_range(0..Tactic::ALL.len())],
        )),
        OpponentConfig::Adaptive(a) => Box::new(AdaptiveOpponent::new(*a)),
        OpponentConfig::Planned(plan) => Box::new(PlannedAttack::new(*plan)),
        OpponentConfig::Learned => {
            let population = learned();
            let plan = if population.is_empty() {
                AttackPlan::default()
            } else {
                population[rng.random_range(0..population.len())].plan
            };
            Box::new(PlannedAttack::new(plan))
        }
        OpponentConfig::Mix(mix) => {
            let w = mix.weights();
            let mut u = rng.random_range(0.0..w.iter().sum::<f32>());
            let k = w
                .iter()
                .position(|x| {
                    u -= x;
                    u < 0.0
                })
                .unwrap_or_else(|| w.iter().rposition(|x| *x > 0.0).unwrap_or(0));
            let drawn = match k {
                0..=4 => OpponentConfig::Rule(Tactic::ALL[k]),
                5 => OpponentConfig::Adaptive(AdaptiveConfig::default()),
                _ => OpponentConfig::Learned,
            };
            build_opponent(&drawn, rng)
        }
    }
}
