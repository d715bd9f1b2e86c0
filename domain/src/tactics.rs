//! The escort doctrine's tactical picture of one swarm tick: which threats
//! are engaged, which escort takes which threat (primary or second of a
//! double team) or which screen station, and the velocity the doctrine wants
//! each escort to make good. Pure geometry over a [`SwarmTick`].
//!
//! Three users share it, so they can never disagree about the picture: the
//! [`DoctrineController`] steers toward [`Intent::heading`] and
//! [`Intent::speed`] with the boat's [`Helm`] (the simulator's scripted
//! escort, and the service's defensive posture, what answers when the model
//! does not), and the policy's tactical modality encodes the same intents as
//! features, so the learned actor sees what the doctrine decides.
//!
//! The picture is **order-equivariant**: reordering the tick's escorts
//! reorders the intents and changes nothing else. Ties are broken by
//! `escort_id`, never by position in the list, and free escorts take screen
//! slots in the order of their bearing around the HVU (a slot's angle grows
//! with the bearing of the escort that takes it, so escorts do not cross).

use serde::{Deserialize, Serialize};

use crate::{wrap_angle, Action, SwarmTick, Vec2};

/// The ten constants of the escort doctrine. The defaults are the hand-set
/// doctrine the scripted escort has always used; `trainer tune-doctrine`
/// searches them on win rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Doctrine {
    /// Threats closer than this to the HVU are engaged, m.
    pub engage_radius_m: f32,
    /// Rendezvous pull toward the aim point, (m/s) per m of offset.
    pub pursuit_gain: f32,
    /// Lateral offset of the aim point beside the target, as a fraction of
    /// the intercept radius (primary on one side, second on the other).
    pub side_offset: f32,
    /// Distance to the target beyond which the aim point leads it, m.
    pub lead_offset_m: f32,
    /// Radius of the screen around the HVU, m.
    pub formation_radius_m: f32,
    /// Aim points farther than this from the HVU are pulled back onto it, m.
    pub leash_m: f32,
    /// Bias (m) that keeps an escort on the threat it already pursues.
    pub stickiness_m: f32,
    /// Friendlies closer than this are steered away from, m (twice this for the HVU).
    pub separation_m: f32,
    /// Angle the screen stations span, centred on the threat axis, rad.
    pub spread_rad: f32,
    /// Screen stations lead the HVU by its velocity times this, s.
    pub hvu_lead_s: f32,
    /// Clear water the ordered heading must have ahead on the escort's
    /// chart ([`crate::Clearance`]), m: a heading with less is turned to
    /// the nearest bearing with this much, the side nearer the boat's own
    /// heading first ([`steer_clear`]). 0 (the default, and what every
    /// doctrine before the chart had) ignores the chart. Not one of the ten
    /// constants `trainer tune-doctrine` searches: it keeps the start
    /// doctrine's.
    #[serde(default)]
    pub chart_lookahead_m: f32,
}

impl Default for Doctrine {
    fn default() -> Self {
        Doctrine {
            engage_radius_m: 2_200.0,
            pursuit_gain: 0.1,
            side_offset: 0.4,
            lead_offset_m: 600.0,
            formation_radius_m: 350.0,
            leash_m: 3_000.0,
            stickiness_m: 300.0,
            separation_m: 60.0,
            spread_rad: std::f32::consts::PI * 1.2,
            hvu_lead_s: 8.0,
            chart_lookahead_m: 0.0,
        }
    }
}

impl Doctrine {
    /// The doctrine tuned on win rate: `trainer tune-doctrine` with its
    /// defaults (the cross-entropy method over the ten constants at 4v3,
    /// search seeds disjoint from the evaluation seeds), as written in
    /// `trainer/results/doctrine/tuned.json` with its evaluation (a test
    /// keeps the two equal). It engages earlier and farther out (3 km engage
    /// radius, 3.4 km leash), pulls harder (gain 0.15), rides closer beside
    /// the target (side offset 0.11) and spreads the screen less.
    pub fn tuned() -> Doctrine {
        Doctrine {
            engage_radius_m: 3011.1685,
            pursuit_gain: 0.15170145,
            side_offset: 0.11219968,
            lead_offset_m: 526.43353,
            formation_radius_m: 299.15155,
            leash_m: 3438.7637,
            stickiness_m: 355.18427,
            separation_m: 62.478046,
            spread_rad: 2.9052796,
            hvu_lead_s: 9.701948,
            chart_lookahead_m: 0.0,
        }
    }

    /// The tuned doctrine steering clear of charted obstacles: its ordered
    /// headings keep [`CHART_LOOKAHEAD_M`] of clear water ahead where the
    /// escort has a chart (`BENCHMARKS.md` 7: obstacle contacts fall from
    /// about six per episode to almost none, wins unchanged).
    pub fn tuned_charted() -> Doctrine {
        Doctrine {
            chart_lookahead_m: CHART_LOOKAHEAD_M,
            ..Doctrine::tuned()
        }
    }

    /// Names of the parameters, in the order of [`Doctrine::to_array`].
    pub const NAMES: [&'static str; 10] = [
        "engage_radius_m",
        "pursuit_gain",
        "side_offset",
        "lead_offset_m",
        "formation_radius_m",
        "leash_m",
        "stickiness_m",
        "separation_m",
        "spread_rad",
        "hvu_lead_s",
    ];

    /// The names a command line picks a doctrine by, in the order
    /// [`Doctrine::named`] knows them.
    pub const NAMED: [&'static str; 3] = ["default", "tuned", "tuned-charted"];

    /// The doctrine a name of [`Doctrine::NAMED`] stands for.
    pub fn named(name: &str) -> Option<Doctrine> {
        match name {
            "default" => Some(Doctrine::default()),
            "tuned" => Some(Doctrine::tuned()),
            "tuned-charted" => Some(Doctrine::tuned_charted()),
            _ => None,
        }
    }

    /// This doctrine's name, if it is one of [`Doctrine::NAMED`].
    pub fn name(&self) -> Option<&'static str> {
        Doctrine::NAMED
            .into_iter()
            .find(|n| Doctrine::named(n).as_ref() == Some(self))
    }

    /// The parameters as one vector (for a search over them).
    pub fn to_array(&self) -> [f32; 10] {
        [
            self.engage_radius_m,
            self.pursuit_gain,
            self.side_offset,
            self.lead_offset_m,
            self.formation_radius_m,
            self.leash_m,
            self.stickiness_m,
            self.separation_m,
            self.spread_rad,
            self.hvu_lead_s,
        ]
    }

    /// The doctrine with the parameters of `v` (order of [`Doctrine::NAMES`]),
    /// the chart ignored.
    pub fn from_array(v: [f32; 10]) -> Doctrine {
        Doctrine {
            engage_radius_m: v[0],
            pursuit_gain: v[1],
            side_offset: v[2],
            lead_offset_m: v[3],
            formation_radius_m: v[4],
            leash_m: v[5],
            stickiness_m: v[6],
            separation_m: v[7],
            spread_rad: v[8],
            hvu_lead_s: v[9],
            chart_lookahead_m: 0.0,
        }
    }

    /// Checks that every parameter is finite and in its physical range.
    pub fn validate(&self) -> Result<(), String> {
        let v = self.to_array();
        if let Some(i) = v.iter().position(|x| !x.is_finite() || *x < 0.0) {
            return Err(format!(
                "doctrine {} must be finite and non-negative, got {}",
                Self::NAMES[i],
                v[i]
            ));
        }
        if !(self.chart_lookahead_m.is_finite() && self.chart_lookahead_m >= 0.0) {
            return Err(format!(
                "doctrine chart_lookahead_m must be finite and non-negative, got {}",
                self.chart_lookahead_m
            ));
        }
        if self.spread_rad > std::f32::consts::TAU {
            return Err(format!(
                "doctrine spread_rad must be at most 2 pi, got {}",
                self.spread_rad
            ));
        }
        Ok(())
    }
}

/// The clear water [`Doctrine::tuned_charted`] keeps ahead, m (picked on
/// the choice seeds among 150-400 m: `BENCHMARKS.md` 7).
pub const CHART_LOOKAHEAD_M: f32 = 300.0;

/// The heading nearest `want` (absolute, rad) with at least `lookahead`
/// of clear water on `chart` for a boat heading `own` (rad): `want` itself
/// when it has; else the nearest ray bearing that has, trying both sides
/// at each step, the side nearer `own` first (so a boat turning away does
/// not dither); else the clearest ray. A chart shorter than `lookahead`
/// asks for its whole range.
pub fn steer_clear(chart: &crate::Clearance, own: f32, want: f32, lookahead: f32) -> f32 {
    let n = chart.distances_m.len();
    if n == 0 || lookahead <= 0.0 {
        return want;
    }
    let need = lookahead.min(chart.range_m);
    let rel = wrap_angle(want - own);
    if chart.toward(rel) >= need {
        return want;
    }
    let step = std::f32::consts::TAU / n as f32;
    let base = (rel / step).round();
    // Which way is nearer the own heading (relative bearing 0).
    let toward_own = if rel > 0.0 { -1.0 } else { 1.0 };
    for k in 1..=n / 2 {
        for side in [toward_own, -toward_own] {
            let b = (base + side * k as f32) * step;
            if chart.toward(b) >= need {
                return wrap_angle(own + b);
            }
        }
    }
    let best = (0..n)
        .max_by(|&a, &b| {
            chart
                .toward(a as f32 * step)
                .total_cmp(&chart.toward(b as f32 * step))
                .then(b.cmp(&a))
        })
        .unwrap_or(0);
    wrap_angle(own + best as f32 * step)
}

/// What the doctrine needs to know of the escorts' platform.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Platform {
    /// An escort's top speed, m/s.
    pub max_speed_mps: f32,
    /// Range at which an escort neutralizes an attacker, m.
    pub intercept_radius_m: f32,
}

/// An escort's task in the picture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// First escort on a threat.
    Primary,
    /// Second escort on a threat (the double team), closing from the other side.
    Second,
    /// Holding a screen station around the HVU.
    Screen,
}

/// One escort's part of the picture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intent {
    /// Its task.
    pub role: Role,
    /// Track id of the threat it takes (0 when screening).
    pub track_id: u32,
    /// Rank of that threat by distance to the HVU (0 = closest), or the
    /// screen slot (0 = first by bearing).
    pub rank: usize,
    /// The threat's position, or the screen station.
    pub point: Vec2,
    /// The threat's velocity, or the HVU's.
    pub point_velocity: Vec2,
    /// The heading the doctrine orders, separation included, rad.
    pub heading: f32,
    /// The speed the doctrine orders, m/s.
    pub speed: f32,
}

/// Memory the doctrine keeps from one tick to the next: the track each
/// escort (by `escort_id`) pursued. Empty memory is a valid start.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Pursuits {
    by_escort: Vec<(u32, u32)>,
}

impl Pursuits {
    fn of(&self, escort_id: u32) -> u32 {
        self.by_escort
            .iter()
            .find(|(e, _)| *e == escort_id)
            .map_or(0, |(_, t)| *t)
    }
}

fn perp(a: Vec2) -> Vec2 {
    Vec2::new(-a.y, a.x)
}

fn unit_or(a: Vec2, fallback: Vec2) -> Vec2 {
    let n = a.norm();
    if n > 1e-6 && n.is_finite() {
        a.scale(1.0 / n)
    } else {
        fallback
    }
}

fn bearing(a: Vec2) -> f32 {
    a.y.atan2(a.x)
}

/// How the picture's discrete decision, which escort takes which threat,
/// is made: the doctrine's greedy rule, or a plan a planner chose (and
/// holds for some ticks, re-applied at every tick).
///
/// Threats are the tracks within the engage radius, ranked by distance to
/// the HVU (rank 0 closest). Whatever the tasking, an escort left without a
/// task takes a screen station.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Tasking {
    /// The doctrine's rule: each threat in rank order gets the closest free
    /// escort (biased toward the one that pursued it last tick); while
    /// escorts outnumber threats, a second pass gives the threats in rank
    /// order a second escort.
    #[default]
    Doctrine,
    /// Primaries on the first `engage` threats (in rank order, by the
    /// doctrine's closest-free rule), then a second escort on each rank of
    /// `seconds` in that order while free escorts remain and the rank has
    /// a primary. `engage` below the threat count leaves the farthest
    /// threats to the screen.
    Ranks {
        /// How many threats, closest first, get a primary.
        engage: usize,
        /// The ranks that get a second escort, in order of preference.
        seconds: Vec<usize>,
    },
    /// Escort-by-escort tasks held as given (an escort keeps its track
    /// while that track is still a threat); the escorts whose task is gone,
    /// or who have none, are assigned by the doctrine's rule among the
    /// threats left: primaries for the threats nobody takes, then seconds.
    Held(Vec<Task>),
}

/// One escort's task in a [`Tasking::Held`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Task {
    /// The escort, by `escort_id`.
    pub escort_id: u32,
    /// The threat it takes, by track id.
    pub track_id: u32,
    /// Whether it is the second of a double team.
    pub second: bool,
}

/// The tasks of a picture: one per escort that pursues a threat (screens
/// have none), in the order of `tick.escorts`.
pub fn tasks_of(tick: &SwarmTick, intents: &[Intent]) -> Vec<Task> {
    tick.escorts
        .iter()
        .zip(intents)
        .filter(|(_, i)| i.role != Role::Screen)
        .map(|(e, i)| Task {
            escort_id: e.escort_id,
            track_id: i.track_id,
            second: i.role == Role::Second,
        })
        .collect()
}

/// The escort of `tick` the doctrine's rule gives `t`: the closest free one,
/// less the stickiness bias for the one that pursued it, ties to the lower
/// `escort_id`.
fn closest_free(
    tick: &SwarmTick,
    doctrine: &Doctrine,
    memory: &Pursuits,
    role: &[Option<(usize, bool)>],
    t: &Threat,
) -> Option<usize> {
    (0..tick.escorts.len())
        .filter(|&e| role[e].is_none())
        .map(|e| {
            let eo = &tick.escorts[e];
            let d = eo.nav.position.sub(t.position).norm();
            let bias = if memory.of(eo.escort_id) == t.track_id {
                doctrine.stickiness_m
            } else {
                0.0
            };
            (e, d - bias)
        })
        .min_by(|a, b| {
            a.1.total_cmp(&b.1).then(
                tick.escorts[a.0]
                    .escort_id
                    .cmp(&tick.escorts[b.0].escort_id),
            )
        })
        .map(|(e, _)| e)
}

/// Per escort: the rank of the threat it takes and whether as second.
fn assign(
    tick: &SwarmTick,
    doctrine: &Doctrine,
    threats: &[Threat],
    memory: &Pursuits,
    tasking: &Tasking,
) -> Vec<Option<(usize, bool)>> {
    let n = tick.escorts.len();
    let mut role: Vec<Option<(usize, bool)>> = vec![None; n];
    // The doctrine's rule over the threats that `open` admits: a primary
    // for each, then, while escorts outnumber the threats, seconds.
    let greedy = |role: &mut Vec<Option<(usize, bool)>>, open: &dyn Fn(usize, bool) -> bool| {
        let passes = if n > threats.len() { 2 } else { 1 };
        for pass in 0..passes {
            for (ti, t) in threats.iter().enumerate() {
                if !open(ti, pass == 1) {
                    continue;
                }
                if let Some(e) = closest_free(tick, doctrine, memory, role, t) {
                    role[e] = Some((ti, pass == 1));
                }
            }
        }
    };
    match tasking {
        Tasking::Doctrine => greedy(&mut role, &|_, _| true),
        Tasking::Ranks { engage, seconds } => {
            for (ti, t) in threats.iter().enumerate().take(*engage) {
                if let Some(e) = closest_free(tick, doctrine, memory, &role, t) {
                    role[e] = Some((ti, false));
                }
            }
            for &r in seconds {
                let has_primary = role.contains(&Some((r, false)));
                let has_second = role.contains(&Some((r, true)));
                if let (Some(t), true, false) = (threats.get(r), has_primary, has_second) {
                    if let Some(e) = closest_free(tick, doctrine, memory, &role, t) {
                        role[e] = Some((r, true));
                    }
                }
            }
        }
        Tasking::Held(tasks) => {
            for task in tasks {
                let e = tick
                    .escorts
                    .iter()
                    .position(|x| x.escort_id == task.escort_id);
                let ti = threats.iter().position(|t| t.track_id == task.track_id);
                if let (Some(e), Some(ti)) = (e, ti) {
                    let taken = role.contains(&Some((ti, task.second)));
                    if role[e].is_none() && !taken {
                        role[e] = Some((ti, task.second));
                    }
                }
            }
            let held = role.clone();
            greedy(&mut role, &|ti, second| !held.contains(&Some((ti, second))));
        }
    }
    role
}

/// One threat in engagement range.
#[derive(Debug, Clone, Copy)]
struct Threat {
    track_id: u32,
    position: Vec2,
    velocity: Vec2,
    to_hvu: f32,
}

/// The doctrine's picture of `tick`: one intent per escort, in the order of
/// `tick.escorts`. `memory` holds last tick's pursuits and is updated.
pub fn picture(
    tick: &SwarmTick,
    doctrine: &Doctrine,
    platform: &Platform,
    memory: &mut Pursuits,
) -> Vec<Intent> {
    picture_tasked(tick, doctrine, platform, memory, &Tasking::Doctrine)
}

/// [`picture`] with the escorts tasked by `tasking` instead of the
/// doctrine's own assignment; everything after the assignment (guidance,
/// screen stations, separation) is the doctrine's.
pub fn picture_tasked(
    tick: &SwarmTick,
    doctrine: &Doctrine,
    platform: &Platform,
    memory: &mut Pursuits,
    tasking: &Tasking,
) -> Vec<Intent> {
    let n = tick.escorts.len();
    let hvu = tick.hvu.position;
    let hvu_vel = tick.hvu.velocity();
    let vmax = platform.max_speed_mps;

    // Threats in engagement range, closest to the HVU first.
    let mut threats: Vec<Threat> = tick
        .attackers
        .iter()
        .map(|a| Threat {
            track_id: a.track_id,
            position: a.position,
            velocity: a.velocity,
            to_hvu: a.position.sub(hvu).norm(),
        })
        .filter(|t| t.to_hvu <= doctrine.engage_radius_m)
        .collect();
    threats.sort_by(|x, y| {
        x.to_hvu
            .total_cmp(&y.to_hvu)
            .then(x.track_id.cmp(&y.track_id))
    });

    let role = assign(tick, doctrine, &threats, memory, tasking);

    // Screen stations for the rest, centred on the threat axis (or ahead),
    // taken in the order of the free escorts' bearings around the HVU.
    let axis = if let Some(t) = threats.first() {
        bearing(t.position.sub(hvu))
    } else if let Some(a) = tick.attackers.first() {
        bearing(a.position.sub(hvu))
    } else {
        tick.hvu.heading
    };
    let mut free: Vec<(usize, f32)> = (0..n)
        .filter(|&e| role[e].is_none())
        .map(|e| {
            let rel = tick.escorts[e].nav.position.sub(hvu);
            (e, wrap_angle(bearing(rel) - axis))
        })
        .collect();
    free.sort_by(|a, b| {
        a.1.total_cmp(&b.1).then(
            tick.escorts[a.0]
                .escort_id
                .cmp(&tick.escorts[b.0].escort_id),
        )
    });
    let k = free.len();

    memory.by_escort.clear();
    let mut out = Vec::with_capacity(n);
    for (e, eo) in tick.escorts.iter().enumerate() {
        let me = &eo.nav;
        let pos = me.position;
        // The intent, and the direction the doctrine wants before separation.
        let (mut intent, want_dir) = match role[e] {
            Some((ti, second)) => {
                let t = threats[ti];
                memory.by_escort.push((eo.escort_id, t.track_id));
                let d = pos.sub(t.position).norm();
                // Rendezvous guidance: desired velocity = target velocity plus a
                // pull toward a point beside the target, so a pursuer that meets
                // an attacker head-on turns and runs alongside it instead of
                // flashing past. Primary and second take opposite sides.
                let along = if t.velocity.norm() > 1.0 {
                    unit_or(t.velocity, Vec2::new(1.0, 0.0))
                } else {
                    unit_or(hvu.sub(t.position), Vec2::new(1.0, 0.0))
                };
                let side = if second { -1.0 } else { 1.0 };
                let beside =
                    perp(along).scale(side * doctrine.side_offset * platform.intercept_radius_m);
                // Cut the corner from afar; no lead once close (the velocity term leads).
                let lead = t
                    .velocity
                    .scale(((d - doctrine.lead_offset_m) / vmax).clamp(0.0, 30.0));
                let mut aim = t.position.add(beside).add(lead);
                if aim.sub(hvu).norm() > doctrine.leash_m {
                    aim =
                        hvu.add(unit_or(aim.sub(hvu), Vec2::new(1.0, 0.0)).scale(doctrine.leash_m));
                }
                let mut want = t.velocity.add(aim.sub(pos).scale(doctrine.pursuit_gain));
                if want.norm() > vmax {
                    want = unit_or(want, Vec2::new(1.0, 0.0)).scale(vmax);
                }
                let intent = Intent {
                    role: if second { Role::Second } else { Role::Primary },
                    track_id: t.track_id,
                    rank: ti,
                    point: t.position,
                    point_velocity: t.velocity,
                    heading: me.heading,
                    speed: want.norm(),
                };
                (intent, want)
            }
            None => {
                let slot = free.iter().position(|&(f, _)| f == e).unwrap_or(0);
                let spread = doctrine.spread_rad;
                let ang = if k > 1 {
                    axis - spread / 2.0 + spread * slot as f32 / (k - 1) as f32
                } else {
                    axis
                };
                let station = hvu
                    .add(Vec2::from_heading(ang, doctrine.formation_radius_m))
                    .add(hvu_vel.scale(doctrine.hvu_lead_s));
                let d = station.sub(pos);
                let speed = (tick.hvu.speed + d.norm() * 0.05).clamp(0.0, vmax);
                let intent = Intent {
                    role: Role::Screen,
                    track_id: 0,
                    rank: slot,
                    point: station,
                    point_velocity: hvu_vel,
                    heading: me.heading,
                    speed,
                };
                (intent, d)
            }
        };
        // Separation from friendlies and the HVU.
        let mut push = Vec2::default();
        let sep = doctrine.separation_m;
        for f in &eo.friendlies {
            let away = pos.sub(f.position);
            let d = away.norm();
            if d < sep && d > 1e-3 {
                push = push.add(away.scale((1.0 - d / sep) * 3.0 / d));
            }
        }
        let away = pos.sub(hvu);
        let dh = away.norm();
        let hvu_sep = 2.0 * sep;
        if dh < hvu_sep && dh > 1e-3 {
            push = push.add(away.scale((1.0 - dh / hvu_sep) * 3.0 / dh));
        }
        let dir = unit_or(want_dir, Vec2::from_heading(me.heading, 1.0)).add(push);
        intent.heading = bearing(dir);
        if let Some(chart) = eo
            .clearance
            .as_ref()
            .filter(|_| doctrine.chart_lookahead_m > 0.0)
        {
            intent.heading = steer_clear(
                chart,
                me.heading,
                intent.heading,
                doctrine.chart_lookahead_m,
            );
        }
        out.push(intent);
    }
    out
}

/// A boat's steering law: the thrust and rudder that bring it from its
/// heading and speed to an ordered heading and speed, within its limits,
/// over one control period. The simulator's boats and the service's
/// defensive posture steer by this one law.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Helm {
    /// Top speed through the water (full thrust holds it), m/s.
    pub max_speed_mps: f32,
    /// Acceleration at full thrust, m/s^2.
    pub accel_mps2: f32,
    /// Deceleration at full astern, m/s^2.
    pub brake_mps2: f32,
    /// Turn rate at full rudder, deg/s.
    pub max_turn_rate_dps: f32,
    /// Time until the next command (the control tick), s.
    pub period_s: f32,
}

impl Helm {
    /// The command that makes good `ordered_heading` at `ordered_speed`
    /// from `heading` at `speed`: rudder proportional to the heading error
    /// (full rudder from twice the turn one period at full rudder makes),
    /// thrust as feed-forward against hull drag plus a term that closes the
    /// speed error in about one period.
    pub fn order(
        &self,
        heading: f32,
        speed: f32,
        ordered_heading: f32,
        ordered_speed: f32,
    ) -> Action {
        let err = wrap_angle(ordered_heading - heading);
        let max_turn = self.max_turn_rate_dps.to_radians() * self.period_s;
        let rudder = err / (2.0 * max_turn);
        let target = ordered_speed.clamp(0.0, self.max_speed_mps);
        let dv = target - speed;
        let hold = target / self.max_speed_mps;
        let thrust = if dv >= 0.0 {
            hold + dv / (self.accel_mps2 * self.period_s)
        } else {
            hold + dv / (self.brake_mps2 * self.period_s)
        };
        Action { thrust, rudder }.clamped()
    }

    /// Checks that every limit is finite and positive.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("max_speed_mps", self.max_speed_mps),
            ("accel_mps2", self.accel_mps2),
            ("brake_mps2", self.brake_mps2),
            ("max_turn_rate_dps", self.max_turn_rate_dps),
            ("period_s", self.period_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("helm {name} must be finite and positive, got {v}"));
            }
        }
        Ok(())
    }
}

/// The doctrine as a controller: each tick's [`picture`], steered by the
/// [`Helm`], with the pursuit memory of the episode (forgotten when the
/// tick's `episode_id` changes). This is the scripted escort. Its
/// [`Tasking`] is the doctrine's own unless a planner sets another
/// ([`DoctrineController::set_tasking`]), which holds until it is set again.
#[derive(Debug, Clone)]
pub struct DoctrineController {
    doctrine: Doctrine,
    platform: Platform,
    helm: Helm,
    episode: String,
    memory: Pursuits,
    tasking: Tasking,
}

impl DoctrineController {
    /// A controller with empty memory.
    pub fn new(doctrine: Doctrine, platform: Platform, helm: Helm) -> DoctrineController {
        DoctrineController {
            doctrine,
            platform,
            helm,
            episode: String::new(),
            memory: Pursuits::default(),
            tasking: Tasking::Doctrine,
        }
    }

    /// The doctrine it follows.
    pub fn doctrine(&self) -> &Doctrine {
        &self.doctrine
    }

    /// How it tasks the escorts from the next tick on.
    pub fn set_tasking(&mut self, tasking: Tasking) {
        self.tasking = tasking;
    }

    /// How it tasks the escorts now.
    pub fn tasking(&self) -> &Tasking {
        &self.tasking
    }

    /// The picture it would act on for `tick` under `tasking`, leaving its
    /// memory as it is (what a planner compares candidates by).
    pub fn preview(&self, tick: &SwarmTick, tasking: &Tasking) -> Vec<Intent> {
        let mut memory = if self.episode == tick.episode_id {
            self.memory.clone()
        } else {
            Pursuits::default()
        };
        picture_tasked(tick, &self.doctrine, &self.platform, &mut memory, tasking)
    }

    /// The boat's steering law it orders by.
    pub fn helm(&self) -> &Helm {
        &self.helm
    }

    /// This tick's picture under its tasking, its memory updated: what
    /// [`DoctrineController::act_into`] steers by.
    pub fn intents(&mut self, tick: &SwarmTick) -> Vec<Intent> {
        if self.episode != tick.episode_id {
            self.episode.clone_from(&tick.episode_id);
            self.memory = Pursuits::default();
        }
        picture_tasked(
            tick,
            &self.doctrine,
            &self.platform,
            &mut self.memory,
            &self.tasking,
        )
    }

    /// One action per escort of `tick`, in its order, written into `out`.
    pub fn act_into(&mut self, tick: &SwarmTick, out: &mut Vec<Action>) {
        let intents = self.intents(tick);
        out.clear();
        out.extend(tick.escorts.iter().zip(&intents).map(|(e, intent)| {
            self.helm
                .order(e.nav.heading, e.nav.speed, intent.heading, intent.speed)
        }));
    }

    /// One action per escort of `tick`, in its order.
    pub fn act(&mut self, tick: &SwarmTick) -> Vec<Action> {
        let mut out = Vec::with_capacity(tick.escorts.len());
        self.act_into(tick, &mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn helm() -> Helm {
        Helm {
            max_speed_mps: 17.0,
            accel_mps2: 1.5,
            brake_mps2: 3.0,
            max_turn_rate_dps: 15.0,
            period_s: 0.2,
        }
    }

    #[test]
    fn the_helm_holds_course_and_speed_and_saturates_large_errors() {
        let h = helm();
        let hold = h.order(0.3, 10.0, 0.3, 10.0);
        assert_eq!(hold.rudder, 0.0);
        assert!((hold.thrust - 10.0 / 17.0).abs() < 1e-6);
        // A right-angle turn to port at rest: full port rudder, full ahead.
        let turn = h.order(0.0, 0.0, std::f32::consts::FRAC_PI_2, 17.0);
        assert_eq!((turn.thrust, turn.rudder), (1.0, 1.0));
        // Ordered to stop from top speed: full astern, and the wrap of the
        // heading error picks the short way round (starboard here).
        let stop = h.order(3.0, 17.0, -3.0, 0.0);
        assert_eq!(stop.thrust, -1.0);
        assert!(
            stop.rudder > 0.0,
            "3.0 -> -3.0 rad is a left turn of 0.28 rad"
        );
        assert!(h.validate().is_ok());
        let bad = Helm { period_s: 0.0, ..h };
        assert!(bad.validate().unwrap_err().contains("period_s"));
    }

    #[test]
    fn every_named_doctrine_is_found_by_its_name_and_no_other() {
        for n in Doctrine::NAMED {
            let d = Doctrine::named(n).unwrap();
            assert_eq!(d.name(), Some(n));
        }
        assert_eq!(Doctrine::named("charted"), None);
        let own = Doctrine {
            leash_m: 1.0,
            ..Doctrine::tuned()
        };
        assert_eq!(own.name(), None);
    }

    fn platform() -> Platform {
        Platform {
            max_speed_mps: 17.0,
            intercept_radius_m: 100.0,
        }
    }

    /// A tick with the HVU at the origin, escorts at `escorts` (ids 1..)
    /// and attackers at `attackers` (track ids 11..), all at rest.
    fn tick(escorts: &[(f32, f32)], attackers: &[(f32, f32)]) -> SwarmTick {
        SwarmTick {
            episode_id: "e".into(),
            escorts: escorts
                .iter()
                .enumerate()
                .map(|(i, &(x, y))| crate::EscortObservation {
                    escort_id: i as u32 + 1,
                    nav: crate::Navigation {
                        position: Vec2::new(x, y),
                        heading: 0.0,
                        speed: 5.0,
                    },
                    ..Default::default()
                })
                .collect(),
            attackers: attackers
                .iter()
                .enumerate()
                .map(|(i, &(x, y))| crate::AttackerKinematics {
                    track_id: i as u32 + 11,
                    position: Vec2::new(x, y),
                    velocity: Vec2::default(),
                })
                .collect(),
            ..Default::default()
        }
    }

    /// (escort id, track id, second) of every pursuer, sorted.
    fn tasked(t: &SwarmTick, tasking: &Tasking) -> Vec<(u32, u32, bool)> {
        let mut memory = Pursuits::default();
        let intents = picture_tasked(t, &Doctrine::tuned(), &platform(), &mut memory, tasking);
        let mut v: Vec<_> = tasks_of(t, &intents)
            .into_iter()
            .map(|k| (k.escort_id, k.track_id, k.second))
            .collect();
        v.sort();
        v
    }

    /// Four escorts near the HVU, three threats at 500, 1,000 and 1,500 m
    /// (ranks 0, 1, 2; tracks 11, 12, 13).
    fn four_v_three() -> SwarmTick {
        tick(
            &[(100.0, 0.0), (0.0, 100.0), (-100.0, 0.0), (0.0, -100.0)],
            &[(500.0, 0.0), (0.0, 1000.0), (-1500.0, 0.0)],
        )
    }

    #[test]
    fn the_doctrine_doubles_the_closest_threat_and_ranks_can_say_so_too() {
        let t = four_v_three();
        let doctrine = tasked(&t, &Tasking::Doctrine);
        // Primaries to the nearest escorts, the free one doubles rank 0.
        assert_eq!(
            doctrine,
            vec![
                (1, 11, false),
                (2, 12, false),
                (3, 13, false),
                (4, 11, true)
            ]
        );
        let same = Tasking::Ranks {
            engage: 3,
            seconds: vec![0, 1, 2],
        };
        assert_eq!(tasked(&t, &same), doctrine);
        let mut memory = Pursuits::default();
        let d = picture(&t, &Doctrine::tuned(), &platform(), &mut memory);
        let mut memory = Pursuits::default();
        let r = picture_tasked(&t, &Doctrine::tuned(), &platform(), &mut memory, &same);
        assert_eq!(d, r, "same tasks, same intents");
    }

    #[test]
    fn ranks_move_the_second_or_leave_a_threat_to_the_screen() {
        let t = four_v_three();
        let on_rank_2 = Tasking::Ranks {
            engage: 3,
            seconds: vec![2],
        };
        let v = tasked(&t, &on_rank_2);
        assert!(v.contains(&(4, 13, true)), "{v:?}");
        assert_eq!(v.iter().filter(|x| x.2).count(), 1);
        let none = Tasking::Ranks {
            engage: 3,
            seconds: vec![],
        };
        assert_eq!(tasked(&t, &none).len(), 3, "the free escort screens");
        let two_teams = Tasking::Ranks {
            engage: 2,
            seconds: vec![0, 1],
        };
        let v = tasked(&t, &two_teams);
        assert_eq!(v.len(), 4);
        assert!(
            v.iter().all(|x| x.1 != 13),
            "rank 2 left to the screen: {v:?}"
        );
        // A second on a rank with no primary is not given.
        let orphan = Tasking::Ranks {
            engage: 1,
            seconds: vec![2],
        };
        assert_eq!(tasked(&t, &orphan), vec![(1, 11, false)]);
    }

    #[test]
    fn held_tasks_stay_and_the_rest_fall_back_to_the_doctrine() {
        let t = four_v_three();
        // Escorts 1 and 2 swap their primaries; 3 and 4 are not held.
        let swap = Tasking::Held(vec![
            Task {
                escort_id: 1,
                track_id: 12,
                second: false,
            },
            Task {
                escort_id: 2,
                track_id: 11,
                second: false,
            },
        ]);
        assert_eq!(
            tasked(&t, &swap),
            vec![
                (1, 12, false),
                (2, 11, false),
                (3, 13, false),
                (4, 11, true)
            ]
        );
        // Track 12 is gone: escort 1's task lapses and the doctrine gives
        // it what is left (the second on rank 0, track 11).
        let gone = tick(
            &[(100.0, 0.0), (0.0, 100.0), (-100.0, 0.0), (0.0, -100.0)],
            &[(500.0, 0.0)],
        );
        let v = tasked(&gone, &swap);
        assert_eq!(v.len(), 2, "{v:?}");
        assert!(v.contains(&(2, 11, false)), "{v:?}");
        assert!(v.iter().any(|x| x.1 == 11 && x.2), "{v:?}");
        // Holding the doctrine's own tasks is the doctrine.
        let own = {
            let mut memory = Pursuits::default();
            let intents = picture(&t, &Doctrine::tuned(), &platform(), &mut memory);
            Tasking::Held(tasks_of(&t, &intents))
        };
        assert_eq!(tasked(&t, &own), tasked(&t, &Tasking::Doctrine));
    }

    /// A 16-ray chart with a wall `wall_m` ahead spanning rays -2..=2
    /// (about +-45 degrees), open water elsewhere.
    fn walled(wall_m: f32) -> crate::Clearance {
        let mut d = vec![500.0; 16];
        for k in [14, 15, 0, 1, 2] {
            d[k] = wall_m;
        }
        crate::Clearance {
            range_m: 500.0,
            distances_m: d,
        }
    }

    #[test]
    fn a_chart_reads_the_least_of_a_ray_and_its_neighbours() {
        let c = walled(100.0);
        assert_eq!(c.toward(0.0), 100.0);
        let step = std::f32::consts::TAU / 16.0;
        // Ray 3 is open but its neighbour 2 is the wall; ray 4 is open water.
        assert_eq!(c.toward(3.0 * step), 100.0);
        assert_eq!(c.toward(4.0 * step), 500.0);
        assert_eq!(c.toward(-4.0 * step), 500.0);
        assert_eq!(c.toward(std::f32::consts::PI), 500.0);
        let empty = crate::Clearance {
            range_m: 300.0,
            distances_m: vec![],
        };
        assert_eq!(empty.toward(1.0), 300.0);
    }

    #[test]
    fn steering_clear_keeps_an_open_heading_and_turns_off_a_wall() {
        let step = std::f32::consts::TAU / 16.0;
        let own = 0.5;
        // Open water ahead of the wanted heading: unchanged, bit for bit.
        let open = walled(500.0);
        assert_eq!(steer_clear(&open, own, own + 0.1, 300.0), own + 0.1);
        // A wall 100 m ahead: the nearest open bearing is 4 rays off; the
        // wanted heading is a little to port, so port (the side the boat
        // is not turning from) is tried second: starboard first because
        // the own heading is to starboard of the wanted one.
        let wall = walled(100.0);
        let h = steer_clear(&wall, own, own + 0.1, 300.0);
        assert!((wrap_angle(h - own) + 4.0 * step).abs() < 1e-5, "{h}");
        let h = steer_clear(&wall, own, own - 0.1, 300.0);
        assert!((wrap_angle(h - own) - 4.0 * step).abs() < 1e-5, "{h}");
        // Boxed in: the clearest ray.
        let mut boxed = walled(100.0);
        boxed.distances_m.iter_mut().for_each(|d| *d = 50.0);
        boxed.distances_m[8] = 120.0;
        boxed.distances_m[7] = 120.0;
        boxed.distances_m[9] = 120.0;
        let h = steer_clear(&boxed, own, own, 300.0);
        assert!(
            (wrap_angle(h - own - std::f32::consts::PI)).abs() < 1e-5,
            "{h}"
        );
        // Lookahead 0 ignores the chart.
        assert_eq!(steer_clear(&wall, own, own, 0.0), own);
    }

    #[test]
    fn the_doctrine_reads_the_chart_only_with_a_lookahead() {
        let mut t = four_v_three();
        for e in &mut t.escorts {
            e.clearance = Some(walled(50.0));
        }
        let plain = {
            let mut m = Pursuits::default();
            picture(&t, &Doctrine::tuned(), &platform(), &mut m)
        };
        let mut bare = t.clone();
        bare.escorts.iter_mut().for_each(|e| e.clearance = None);
        let mut m = Pursuits::default();
        assert_eq!(
            plain,
            picture(&bare, &Doctrine::tuned(), &platform(), &mut m),
            "without a lookahead the chart changes nothing"
        );
        let mut m = Pursuits::default();
        let charted = picture(&t, &Doctrine::tuned_charted(), &platform(), &mut m);
        for (p, c) in plain.iter().zip(&charted) {
            assert_eq!((p.role, p.track_id, p.speed), (c.role, c.track_id, c.speed));
        }
        // Escort 1 heads along +x (its own heading 0) at the threat ahead,
        // into the wall: the charted doctrine turns it off the wall.
        let step = std::f32::consts::TAU / 16.0;
        assert!(plain[0].heading.abs() < 0.2);
        assert!(charted[0].heading.abs() >= 4.0 * step - 1e-5, "{charted:?}");
        assert!(Doctrine::tuned_charted().validate().is_ok());
        let bad = Doctrine {
            chart_lookahead_m: f32::NAN,
            ..Doctrine::tuned()
        };
        assert!(bad.validate().unwrap_err().contains("chart_lookahead_m"));
    }
}
