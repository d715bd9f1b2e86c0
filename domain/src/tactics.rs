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

    /// The doctrine with the parameters of `v` (order of [`Doctrine::NAMES`]).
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
        if self.spread_rad > std::f32::consts::TAU {
            return Err(format!(
                "doctrine spread_rad must be at most 2 pi, got {}",
                self.spread_rad
            ));
        }
        Ok(())
    }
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

    // Assignment: a primary per threat, then second escorts while any are free.
    let mut role: Vec<Option<(usize, bool)>> = vec![None; n];
    let passes = if n > threats.len() { 2 } else { 1 };
    for pass in 0..passes {
        for (ti, t) in threats.iter().enumerate() {
            let best = (0..n)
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
                });
            if let Some((e, _)) = best {
                role[e] = Some((ti, pass == 1));
            }
        }
    }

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
/// tick's `episode_id` changes). This is the scripted escort.
#[derive(Debug, Clone)]
pub struct DoctrineController {
    doctrine: Doctrine,
    platform: Platform,
    helm: Helm,
    episode: String,
    memory: Pursuits,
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
        }
    }

    /// The doctrine it follows.
    pub fn doctrine(&self) -> &Doctrine {
        &self.doctrine
    }

    /// One action per escort of `tick`, in its order, written into `out`.
    pub fn act_into(&mut self, tick: &SwarmTick, out: &mut Vec<Action>) {
        if self.episode != tick.episode_id {
            self.episode.clone_from(&tick.episode_id);
            self.memory = Pursuits::default();
        }
        let intents = picture(tick, &self.doctrine, &self.platform, &mut self.memory);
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
}
