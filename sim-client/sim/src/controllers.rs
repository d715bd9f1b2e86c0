//! Escort controllers that need no model: the scripted baseline a fleet would
//! run instead of learning ([`ScriptedEscort`]: formation around the HVU,
//! threat assignment, lead-pursuit intercept and a double-team rule when escorts
//! outnumber threats), a random controller and a do-nothing baseline. Each acts
//! only on the `domain::SwarmTick` (the policy's own information) plus static
//! platform knowledge (its boats' speed and turn limits, the intercept radius).

use domain::{Action, SwarmTick, Vec2};
use parry2d::math::Vector as V2;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::config::{BoatConfig, ScenarioConfig};
use crate::opponents::steer;

/// Anything that turns one swarm observation into one action per escort.
pub trait EscortController {
    /// Writes one action per escort of `obs`, in the order of `obs.escorts`, into `out`.
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>);

    /// One action per escort, in the order of `obs.escorts`.
    fn act(&mut self, obs: &SwarmTick) -> Vec<Action> {
        let mut out = Vec::with_capacity(obs.escorts.len());
        self.act_into(obs, &mut out);
        out
    }
}

/// The baseline controllers, by name (what `eval --controller` selects).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Baseline {
    /// [`ScriptedEscort`].
    Scripted,
    /// [`RandomEscort`].
    Random,
    /// [`HoldStill`]: the "no escorts" baseline.
    NoEscorts,
}

impl Baseline {
    /// All baselines.
    pub const ALL: [Baseline; 3] = [Baseline::NoEscorts, Baseline::Random, Baseline::Scripted];

    /// Short name.
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Scripted => "scripted",
            Baseline::Random => "random",
            Baseline::NoEscorts => "no-escorts",
        }
    }

    /// Builds the controller for a scenario (`seed` drives the random one).
    pub fn build(self, cfg: &ScenarioConfig, seed: u64) -> Box<dyn EscortController + Send> {
        match self {
            Baseline::Scripted => Box::new(ScriptedEscort::new(cfg)),
            Baseline::Random => Box::new(RandomEscort::new(seed)),
            Baseline::NoEscorts => Box::new(HoldStill),
        }
    }
}

/// Uniform random thrust and rudder in `[-1, 1]`, independently every tick.
#[derive(Debug, Clone)]
pub struct RandomEscort {
    rng: StdRng,
}

impl RandomEscort {
    /// A random controller drawing from `seed`.
    pub fn new(seed: u64) -> RandomEscort {
        RandomEscort {
            rng: StdRng::seed_from_u64(seed),
        }
    }
}

impl EscortController for RandomEscort {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        out.clear();
        for _ in &obs.escorts {
            out.push(Action {
                thrust: self.rng.random_range(-1.0..=1.0),
                rudder: self.rng.random_range(-1.0..=1.0),
            });
        }
    }
}

/// The "no escorts" baseline: every escort brakes to a stop where it starts and
/// stays there (full astern, rudder amidships). The escorts stay in the world
/// (so the observation and the scenario are the 4v3 ones) but defend nothing;
/// an attacker only gets neutralized if it happens to loiter next to one.
#[derive(Debug, Clone, Copy, Default)]
pub struct HoldStill;

impl EscortController for HoldStill {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        out.clear();
        out.extend(obs.escorts.iter().map(|_| Action {
            thrust: -1.0,
            rudder: 0.0,
        }));
    }
}

/// Doctrine parameters of the scripted escort.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScriptedConfig {
    /// Radius of the screen around the HVU, m.
    pub formation_radius_m: f32,
    /// Threats closer than this to the HVU are engaged, m.
    pub engage_radius_m: f32,
    /// Pursuit is abandoned when the intercept point is farther than this from the HVU, m.
    pub leash_m: f32,
    /// Friendlies closer than this are steered away from, m.
    pub separation_m: f32,
    /// Bias (m) that keeps an escort on the threat it already pursues.
    pub stickiness_m: f32,
}

impl Default for ScriptedConfig {
    fn default() -> Self {
        ScriptedConfig {
            formation_radius_m: 350.0,
            engage_radius_m: 2_200.0,
            leash_m: 3_000.0,
            separation_m: 60.0,
            stickiness_m: 300.0,
        }
    }
}

/// The scripted escort: formation, threat assignment, intercept and double team.
///
/// Each tick: threats (the fused attacker picture) within `engage_radius_m` of
/// the HVU are ranked by distance to it; each gets the closest free escort
/// (with a bias toward the escort that already pursued it); while escorts
/// outnumber threats, the closest threats get a second escort that closes
/// from the side opposite the first (the double team). Pursuers steer by lead
/// pursuit and match the target's velocity once within the intercept radius;
/// the rest hold screen stations between the HVU and the threat axis.
///
/// Pursuit is rendezvous guidance: the desired velocity is the target's
/// velocity plus a proportional pull toward a point beside it (primary on one
/// side, second on the other, so a double team closes from opposite bearings).
/// From afar the pull dominates and the escort cuts the corner with a lead; up
/// close it turns and runs alongside instead of overshooting.
#[derive(Debug, Clone)]
pub struct ScriptedEscort {
    cfg: ScriptedConfig,
    boat: BoatConfig,
    dt: f32,
    intercept_radius: f32,
    episode: String,
    /// Track id each escort pursued last tick (0 = none).
    prev: Vec<u32>,
    threats: Vec<(u32, V2, V2, f32)>,
}

impl ScriptedEscort {
    /// The scripted escort with default doctrine for a scenario's platforms.
    pub fn new(scenario: &ScenarioConfig) -> ScriptedEscort {
        ScriptedEscort::with_config(scenario, ScriptedConfig::default())
    }

    /// The scripted escort with explicit doctrine.
    pub fn with_config(scenario: &ScenarioConfig, cfg: ScriptedConfig) -> ScriptedEscort {
        ScriptedEscort {
            cfg,
            boat: scenario.escort,
            dt: scenario.dt_s,
            intercept_radius: scenario.engagement.intercept_radius_m,
            episode: String::new(),
            prev: Vec::new(),
            threats: Vec::new(),
        }
    }
}

fn v(p: Vec2) -> V2 {
    V2::new(p.x, p.y)
}

fn angle(d: V2) -> f32 {
    d.y.atan2(d.x)
}

impl EscortController for ScriptedEscort {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        let n = obs.escorts.len();
        if self.episode != obs.episode_id || self.prev.len() != n {
            self.episode.clone_from(&obs.episode_id);
            self.prev = vec![0; n];
        }
        let hvu = v(obs.hvu.position);
        let hvu_vel = v(obs.hvu.velocity());
        let vmax = self.boat.max_speed_mps;

        // Threats in engagement range, closest to the HVU first.
        self.threats.clear();
        for a in &obs.attackers {
            let p = v(a.position);
            let d = p.distance(hvu);
            if d <= self.cfg.engage_radius_m {
                self.threats.push((a.track_id, p, v(a.velocity), d));
            }
        }
        self.threats
            .sort_by(|x, y| x.3.total_cmp(&y.3).then(x.0.cmp(&y.0)));

        // Assignment: a primary per threat, then second escorts while any are free.
        let mut role: Vec<Option<(usize, bool)>> = vec![None; n];
        let passes = if n > self.threats.len() { 2 } else { 1 };
        for pass in 0..passes {
            for (ti, &(id, p, _, _)) in self.threats.iter().enumerate() {
                let best = (0..n)
                    .filter(|&e| role[e].is_none())
                    .map(|e| {
                        let d = v(obs.escorts[e].nav.position).distance(p);
                        let bias = if self.prev[e] == id {
                            self.cfg.stickiness_m
                        } else {
                            0.0
                        };
                        (e, d - bias)
                    })
                    .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
                if let Some((e, _)) = best {
                    role[e] = Some((ti, pass == 1));
                }
            }
        }

        // Screen stations for the rest, centred on the threat axis (or ahead).
        let axis = if let Some(&(_, p, _, _)) = self.threats.first() {
            angle(p - hvu)
        } else if let Some(a) = obs.attackers.first() {
            angle(v(a.position) - hvu)
        } else {
            obs.hvu.heading
        };
        let free: Vec<usize> = (0..n).filter(|&e| role[e].is_none()).collect();
        let k = free.len();

        out.clear();
        for (e, eo) in obs.escorts.iter().enumerate() {
            let me = &eo.nav;
            let pos = v(me.position);
            let (mut dir, speed) = match role[e] {
                Some((ti, second)) => {
                    let (id, p, tv, _) = self.threats[ti];
                    self.prev[e] = id;
                    let d = pos.distance(p);
                    // Rendezvous guidance: desired velocity = target velocity plus a
                    // pull toward a point beside the target, so a pursuer that meets
                    // an attacker head-on turns and runs alongside it instead of
                    // flashing past. Primary and second take opposite sides (180
                    // degrees apart: a double team).
                    let along = if tv.length() > 1.0 {
                        tv.normalize()
                    } else {
                        (hvu - p).normalize_or(V2::X)
                    };
                    let side = if second { -1.0 } else { 1.0 };
                    let beside = along.perp() * (side * 0.4 * self.intercept_radius);
                    // Cut the corner from afar; no lead once close (the velocity term leads).
                    let lead = tv * ((d - 600.0) / vmax).clamp(0.0, 30.0);
                    let mut aim = p + beside + lead;
                    if aim.distance(hvu) > self.cfg.leash_m {
                        aim = hvu + (aim - hvu).normalize_or(V2::X) * self.cfg.leash_m;
                    }
                    let gain = 0.1;
                    let mut want = tv + (aim - pos) * gain;
                    if want.length() > vmax {
                        want = want.normalize() * vmax;
                    }
                    (want, want.length())
                }
                None => {
                    self.prev[e] = 0;
                    let slot = free.iter().position(|&f| f == e).unwrap_or(0);
                    let spread = std::f32::consts::PI * 1.2;
                    let ang = if k > 1 {
                        axis - spread / 2.0 + spread * slot as f32 / (k - 1) as f32
                    } else {
                        axis
                    };
                    let station =
                        hvu + V2::from_angle(ang) * self.cfg.formation_radius_m + hvu_vel * 8.0;
                    let d = station - pos;
                    let speed = (obs.hvu.speed + d.length() * 0.05).clamp(0.0, vmax);
                    (d, speed)
                }
            };
            // Separation from friendlies and the HVU.
            let mut push = V2::ZERO;
            for f in &eo.friendlies {
                let away = pos - v(f.position);
                let d = away.length();
                if d < self.cfg.separation_m && d > 1e-3 {
                    push += away / d * (1.0 - d / self.cfg.separation_m) * 3.0;
                }
            }
            let away = pos - hvu;
            let dh = away.length();
            let hvu_sep = 2.0 * self.cfg.separation_m;
            if dh < hvu_sep && dh > 1e-3 {
                push += away / dh * (1.0 - dh / hvu_sep) * 3.0;
            }
            dir = dir.normalize_or(V2::from_angle(me.heading)) + push;
            out.push(steer(
                me.heading,
                me.speed,
                angle(dir),
                speed,
                &self.boat,
                self.dt,
            ));
        }
    }
}
