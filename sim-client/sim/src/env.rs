//! One environment: the ground-truth world ([`World`]), its step (USV
//! kinematics with ocean disturbance, obstacle and boat contacts, weapons and
//! interception, termination, the three reward terms) and the observation it
//! hands the escorts after every step (a `domain::SwarmTick`, built by
//! `sensors`).
//!
//! Determinism: every random draw comes from two `StdRng` streams (world and
//! sensors) seeded from the episode seed; nothing iterates a hash map; so the
//! same seed and the same actions give the same episode, bit for bit.
//!
//! Branching: an `Env` is `Clone` (the attacker policy through
//! [`AttackerPolicy::box_clone`]), so a planner can try several decisions
//! from one state; [`Env::reseed`] gives a branch its own future noise
//! (ocean, sensors, the opponent's draws) while keeping the state, so a
//! branch does not replay the original episode's future, and branches
//! given the same reseed share their random numbers.

use domain::{Action, SwarmTick};
use parry2d::math::Vector as V2;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::boat::BoatConfig;
use crate::config::ScenarioConfig;
use crate::error::ConfigError;
use crate::geometry::{bounds, point_in_polygon, points, LayoutConfig, Map};
use crate::opponents::{
    build_opponent, AttackerObservation, AttackerPolicy, AttackerSelf, BoatTruth, Tactic,
};
use crate::sensors::Sensors;
use crate::world::{dv, hvu_state, AttackerState, BoatState, HvuTruth, World};

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Outcome {
    /// The HVU reached the end of its path in time with damage under the threshold.
    Success,
    /// Damage reached the threshold.
    HvuDestroyed,
    /// The time limit passed before the HVU reached the end of its path.
    Timeout,
}

/// The three reward terms of one step, before weighting (shared by the team).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RewardComponents {
    /// Damage taken (negative), attackers neutralized (positive), outcome (+-terminal).
    pub task: f32,
    /// Friendly collisions and obstacle contacts (negative).
    pub safe: f32,
    /// Mean effort over escorts, `-(thrust^2 + rudder^2) / 2` (negative).
    pub energy: f32,
}

/// What happened in one step (counts).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StepEvents {
    /// New friendly-friendly contacts (escort-escort or escort-HVU).
    pub friendly_collisions: u32,
    /// New escort-obstacle contacts.
    pub obstacle_contacts: u32,
    /// Attackers neutralized this step.
    pub neutralized: u32,
    /// Of those, neutralized while double-teamed.
    pub double_team_kills: u32,
    /// New double-team engagements (an attacker became double-teamed).
    pub double_team_onsets: u32,
    /// Damage dealt to the HVU this step, points.
    pub damage: f32,
}

/// The result of one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepResult {
    /// `alpha task + beta safe + gamma energy`.
    pub reward: f32,
    /// The unweighted terms.
    pub components: RewardComponents,
    /// Events of this step.
    pub events: StepEvents,
    /// The episode is over; call `reset` before stepping again.
    pub done: bool,
    /// How it ended, when `done`.
    pub outcome: Option<Outcome>,
}

/// One episode's outcome and counts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// The episode seed.
    pub seed: u64,
    /// How it ended (`None` if it was cut short).
    pub outcome: Option<Outcome>,
    /// Control ticks stepped.
    pub steps: u64,
    /// Final cumulative HVU damage, points.
    pub damage: f32,
    /// Friendly-friendly collision events.
    pub friendly_collisions: u32,
    /// Escort-obstacle contact events.
    pub obstacle_contacts: u32,
    /// Attackers in the scenario.
    pub attackers: u32,
    /// Attackers neutralized.
    pub neutralized: u32,
    /// Attackers neutralized while double-teamed.
    pub double_team_kills: u32,
    /// Double-team engagements begun.
    pub double_team_onsets: u32,
    /// Tactic switches of an adaptive opponent.
    pub tactic_switches: u32,
    /// Sum of each reward term over the episode (unweighted).
    pub return_components: RewardComponents,
    /// Sum of the weighted reward over the episode.
    pub episode_return: f32,
}

/// Per-episode tallies behind [`EpisodeSummary`].
#[derive(Debug, Clone, Copy, Default)]
struct Tally {
    friendly_collisions: u32,
    obstacle_contacts: u32,
    neutralized: u32,
    double_team_kills: u32,
    double_team_onsets: u32,
    ret: RewardComponents,
    reward: f32,
}

/// One simulated episode at a time; `reset` starts the next. A clone is an
/// independent copy of the episode at this tick (see the module's
/// "Branching").
#[derive(Clone)]
pub struct Env {
    /// The scenario of the current episode: the scenario as given, with
    /// its `randomize` values drawn for this episode.
    cfg: ScenarioConfig,
    world: World,
    seed: u64,
    world_rng: StdRng,
    sensors: Sensors,
    opponent: Box<dyn AttackerPolicy>,
    external_opponent: bool,
    att_obs: AttackerObservation,
    att_actions: Vec<Action>,
    obs: SwarmTick,
    /// Friendly pair contact state (pair index of `pair(i, j)` over escorts + HVU).
    in_contact: Vec<bool>,
    obstacle_contact: Vec<bool>,
    done: Option<Outcome>,
    tally: Tally,
}

/// SplitMix64: derives independent stream seeds from one episode seed.
pub(crate) fn mix(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn boat_step(b: &mut BoatState, a: Action, cfg: &BoatConfig, h: f32, drift: V2) {
    let accel = if a.thrust >= 0.0 {
        a.thrust * cfg.accel_mps2
    } else {
        a.thrust * cfg.brake_mps2
    };
    // Linear hull drag sized so that full thrust holds exactly top speed.
    let drag = cfg.accel_mps2 / cfg.max_speed_mps;
    b.speed = (b.speed + (accel - drag * b.speed) * h).clamp(0.0, cfg.max_speed_mps);
    let steerage = (b.speed / cfg.full_turn_speed_mps).min(1.0);
    let rate = a.rudder * cfg.max_turn_rate_dps.to_radians() * steerage;
    b.heading = domain::wrap_angle(b.heading + rate * h);
    b.velocity = V2::from_angle(b.heading) * b.speed + drift;
    b.position += b.velocity * h;
}

impl Env {
    /// Builds an environment and resets it to the episode of `seed`.
    pub fn new(cfg: ScenarioConfig, seed: u64) -> Result<Env, ConfigError> {
        cfg.validate()?;
        let n = cfg.num_escorts;
        let m = cfg.num_attackers;
        let mut boot = StdRng::seed_from_u64(mix(seed, 1));
        let map = Map::generate(&cfg.layout, cfg.sea_size_m, &mut boot);
        let opponent = build_opponent(&cfg.opponent, &mut boot);
        let mut env = Env {
            world: World {
                map,
                escorts: vec![BoatState::default(); n],
                attackers: vec![AttackerState::default(); m],
                hvu: HvuTruth::default(),
                current: V2::ZERO,
                tick: 0,
                max_ticks: 0,
            },
            seed,
            world_rng: StdRng::seed_from_u64(seed),
            sensors: Sensors::new(n, m),
            opponent,
            external_opponent: false,
            att_obs: AttackerObservation::default(),
            att_actions: vec![Action::default(); m],
            obs: SwarmTick::default(),
            in_contact: vec![false; (n + 1) * (n + 1)],
            obstacle_contact: vec![false; n],
            done: None,
            tally: Tally::default(),
            cfg,
        };
        env.reset(seed);
        Ok(env)
    }

    /// Replaces the configured opponent with a policy-driven one (kept across resets).
    pub fn set_attacker_policy(&mut self, policy: Box<dyn AttackerPolicy>) {
        self.opponent = policy;
        self.external_opponent = true;
        self.opponent
            .reset(&self.world.map, self.cfg.num_attackers, mix(self.seed, 4));
    }

    /// Replaces the random streams of the episode's future (ocean noise,
    /// sensor noise and detections, the opponent's draws) with streams
    /// derived from `seed`, keeping the state of the world, the tracks and
    /// the opponent: the same tick, another draw of what comes next. The
    /// episode's seed (and so its id) is unchanged.
    pub fn reseed(&mut self, seed: u64) {
        self.world_rng = StdRng::seed_from_u64(mix(seed, 3));
        self.opponent.reseed(mix(seed, 4));
        self.sensors.reseed(mix(seed, 5));
    }

    /// The scenario.
    pub fn config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    /// The seed of the current episode.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Ground truth.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Ground truth, mutably: for setting up test situations and scripted
    /// scenarios. Call [`Env::refresh_observation`] afterwards so the observations
    /// match the edited world; the step keeps every invariant from then on.
    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    /// Rebuilds both observations from the current world (after [`Env::world_mut`]).
    pub fn refresh_observation(&mut self) {
        self.fill_attacker_obs();
        self.sensors.observe(&self.cfg, &self.world, &mut self.obs);
    }

    /// The escorts' observation after the last reset or step.
    pub fn observation(&self) -> &SwarmTick {
        &self.obs
    }

    /// The attackers' observation of the last step (ground truth).
    pub fn attacker_observation(&self) -> &AttackerObservation {
        &self.att_obs
    }

    /// How the episode ended, if it has.
    pub fn outcome(&self) -> Option<Outcome> {
        self.done
    }

    /// The rule tactic the opponent is using now, if it is rule-based.
    pub fn current_tactic(&self) -> Option<Tactic> {
        self.opponent.current_tactic()
    }

    /// Starts the episode of `seed` (same seed, same episode) and returns its first observation.
    pub fn reset(&mut self, seed: u64) -> &SwarmTick {
        self.seed = seed;
        let randomize = self.cfg.randomize;
        if !randomize.is_none() {
            let mut rng = StdRng::seed_from_u64(mix(seed, 6));
            randomize.draw_into(&mut self.cfg, &mut rng);
            let (n, m) = (self.cfg.num_escorts, self.cfg.num_attackers);
            if m != self.world.attackers.len() {
                self.world.attackers = vec![AttackerState::default(); m];
                self.att_actions = vec![Action::default(); m];
                self.sensors = Sensors::new(n, m);
            }
        }
        let cfg = &self.cfg;
        let n = cfg.num_escorts;
        // A fixed layout's map (perhaps a 10,000-vertex coastline) is built
        // once, in `new`; the others are drawn (or rebuilt) per episode.
        if !matches!(cfg.layout, LayoutConfig::Fixed(_)) {
            let mut map_rng = StdRng::seed_from_u64(mix(seed, 1));
            self.world.map = Map::generate(&cfg.layout, cfg.sea_size_m, &mut map_rng);
        }
        let mut opp_rng = StdRng::seed_from_u64(mix(seed, 2));
        if !self.external_opponent {
            self.opponent = build_opponent(&cfg.opponent, &mut opp_rng);
        }
        self.world_rng = StdRng::seed_from_u64(mix(seed, 3));
        let rng = &mut self.world_rng;
        let map = &self.world.map;

        // Ocean current.
        let u = rng.random_range(0.0..=1.0f32);
        let cur_speed = match cfg.randomize.current_mps {
            Some([lo, hi]) => lo + u * (hi - lo),
            None => u * cfg.ocean.max_current_mps,
        };
        let cur_dir: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        self.world.current = V2::from_angle(cur_dir) * cur_speed;

        // HVU at the start of its path.
        let (p0, h0) = map.path_point(0.0);
        self.world.hvu = HvuTruth {
            boat: BoatState {
                position: p0,
                heading: h0,
                speed: cfg.hvu.speed_mps,
                velocity: V2::from_angle(h0) * cfg.hvu.speed_mps,
            },
            path_s: 0.0,
            damage: 0.0,
        };
        self.world.max_ticks = (cfg.hvu.time_limit(map.path_length()) / cfg.dt_s).ceil() as u64;

        // Escorts on a ring around the HVU, heading with it.
        for (i, e) in self.world.escorts.iter_mut().enumerate() {
            let ang = h0 + (i as f32 + 0.5) * std::f32::consts::TAU / n as f32;
            let mut p = match cfg.spawn.escort_offsets_m.get(i) {
                Some(&[ahead, port]) => p0 + V2::from_angle(h0).rotate(V2::new(ahead, port)),
                None => p0 + V2::from_angle(ang) * cfg.spawn.escort_formation_m,
            };
            map.push_out(&mut p, cfg.escort.radius_m + 1.0);
            *e = BoatState {
                position: p,
                heading: h0,
                speed: cfg.hvu.speed_mps,
                velocity: V2::from_angle(h0) * cfg.hvu.speed_mps,
            };
        }

        // Attackers in a sector ahead of or abeam the HVU's overall direction of travel.
        let end = *map.path.last().expect("path");
        let travel = end - p0;
        let travel_dir = travel.y.atan2(travel.x);
        let area = points(&cfg.spawn.attacker_area);
        let (area_lo, area_hi) = bounds(&area);
        let main = match cfg.spawn.attacker_bearing_deg {
            _ if !area.is_empty() => 0.0,
            Some([lo, hi]) => (90.0 - rng.random_range(lo..=hi)).to_radians(),
            None => travel_dir + rng.random_range(-90.0f32..=90.0).to_radians(),
        };
        let sector = cfg.spawn.attacker_sector_deg.to_radians();
        let sea = cfg.sea_size_m;
        let margin = 100.0;
        for a in self.world.attackers.iter_mut() {
            let mut pos = p0;
            for _ in 0..if area.is_empty() { 50 } else { 500 } {
                pos = if area.is_empty() {
                    let b = main + rng.random_range(-sector..=sector);
                    let d = rng.random_range(
                        cfg.spawn.attacker_min_range_m..=cfg.spawn.attacker_max_range_m,
                    );
                    p0 + V2::from_angle(b) * d
                } else {
                    // Uniform over the area: a point of its bounding box, kept if inside.
                    let p = V2::new(
                        rng.random_range(area_lo.x..=area_hi.x),
                        rng.random_range(area_lo.y..=area_hi.y),
                    );
                    if !point_in_polygon(p, &area) {
                        continue;
                    }
                    p
                };
                pos = pos.clamp(V2::splat(margin), V2::splat(sea - margin));
                if map.clearance(pos, cfg.attacker.radius_m) > 30.0 {
                    break;
                }
            }
            map.push_out(&mut pos, cfg.attacker.radius_m + 1.0);
            let to = p0 - pos;
            let heading = to.y.atan2(to.x);
            let speed = 0.5 * cfg.attacker.max_speed_mps;
            *a = AttackerState {
                boat: BoatState {
                    position: pos,
                    heading,
                    speed,
                    velocity: V2::from_angle(heading) * speed,
                },
                alive: true,
                progress: 0.0,
                double_teamed: false,
            };
        }
        self.world.tick = 0;
        self.in_contact.iter_mut().for_each(|c| *c = false);
        self.obstacle_contact.iter_mut().for_each(|c| *c = false);
        self.done = None;
        self.tally = Tally::default();
        self.opponent
            .reset(&self.world.map, cfg.num_attackers, mix(seed, 4));
        self.sensors.reset(mix(seed, 5));
        self.obs.swarm_id.clone_from(&cfg.swarm_id);
        self.obs.episode_id = format!("{}-{seed:016x}", cfg.name);
        self.fill_attacker_obs();
        self.sensors.observe(&self.cfg, &self.world, &mut self.obs);
        &self.obs
    }

    fn fill_attacker_obs(&mut self) {
        let w = &self.world;
        let o = &mut self.att_obs;
        o.tick = w.tick;
        o.sim_time = w.tick as f64 * self.cfg.dt_s as f64;
        o.dt_s = self.cfg.dt_s;
        o.weapon_range_m = self.cfg.engagement.weapon_range_m;
        o.intercept_radius_m = self.cfg.engagement.intercept_radius_m;
        o.boat = self.cfg.attacker;
        o.hvu = hvu_state(&w.hvu);
        o.attackers.clear();
        o.attackers.extend(w.attackers.iter().map(|a| AttackerSelf {
            alive: a.alive,
            position: dv(a.boat.position),
            heading: a.boat.heading,
            speed: a.boat.speed,
            neutralization: a.progress,
        }));
        o.escorts.clear();
        o.escorts.extend(w.escorts.iter().map(|e| BoatTruth {
            position: dv(e.position),
            velocity: dv(e.velocity),
            heading: e.heading,
        }));
    }

    /// Advances one control tick with one action per escort (in escort id order).
    ///
    /// # Panics
    /// If `actions.len()` is not the number of escorts.
    pub fn step(&mut self, actions: &[Action]) -> StepResult {
        let n = self.cfg.num_escorts;
        assert_eq!(actions.len(), n, "one action per escort");
        if let Some(outcome) = self.done {
            return StepResult {
                reward: 0.0,
                components: RewardComponents::default(),
                events: StepEvents::default(),
                done: true,
                outcome: Some(outcome),
            };
        }
        let cfg = &self.cfg;
        let dt = cfg.dt_s;

        // Attackers decide on last tick's truth.
        self.opponent
            .act(&self.att_obs, &self.world.map, &mut self.att_actions);

        // Ocean noise, drawn once per boat per tick (escorts first, then attackers).
        let w = &mut self.world;
        let rng = &mut self.world_rng;
        let noise = cfg.ocean.noise_mps;
        let mut energy = 0.0;
        let substeps = cfg.substeps;
        let h = dt / substeps as f32;
        let mut events = StepEvents::default();
        for (i, e) in w.escorts.iter_mut().enumerate() {
            let a = actions[i].clamped();
            energy += 0.5 * (a.thrust * a.thrust + a.rudder * a.rudder);
            let drift = w.current + gauss2(rng) * noise;
            let mut touched = false;
            for _ in 0..substeps {
                boat_step(e, a, &cfg.escort, h, drift);
                touched |= settle(&w.map, e, cfg.escort.radius_m, cfg.sea_size_m);
            }
            if touched && !self.obstacle_contact[i] {
                events.obstacle_contacts += 1;
            }
            self.obstacle_contact[i] = touched;
        }
        for (j, at) in w.attackers.iter_mut().enumerate() {
            let drift = w.current + gauss2(rng) * noise;
            if !at.alive {
                at.boat.speed = 0.0;
                at.boat.velocity = V2::ZERO;
                continue;
            }
            let a = self.att_actions[j].clamped();
            for _ in 0..substeps {
                boat_step(&mut at.boat, a, &cfg.attacker, h, drift);
                settle(&w.map, &mut at.boat, cfg.attacker.radius_m, cfg.sea_size_m);
            }
        }

        // HVU on rails, recovering cruise speed after a contact slowed it.
        let hv = &mut w.hvu;
        hv.boat.speed = (hv.boat.speed + cfg.hvu.accel_mps2 * dt).min(cfg.hvu.speed_mps);
        hv.path_s = (hv.path_s + hv.boat.speed * dt).min(w.map.path_length());
        let (hp, hh) = w.map.path_point(hv.path_s);
        hv.boat.position = hp;
        hv.boat.heading = hh;
        hv.boat.velocity = V2::from_angle(hh) * hv.boat.speed;

        // Boat-boat contacts: discs pushed apart; friendly onsets are collision events.
        let hvu_r = cfg.hvu.radius_m;
        let er = cfg.escort.radius_m;
        for i in 0..n {
            for j in (i + 1)..=n {
                let (pi, pj, rj) = if j < n {
                    (w.escorts[i].position, w.escorts[j].position, er)
                } else {
                    (w.escorts[i].position, w.hvu.boat.position, hvu_r)
                };
                let d = pi.distance(pj);
                let touching = d < er + rj;
                let k = i * (n + 1) + j;
                if touching {
                    if !self.in_contact[k] {
                        events.friendly_collisions += 1;
                    }
                    let nrm = if d > 1e-6 { (pi - pj) / d } else { V2::X };
                    let overlap = er + rj - d;
                    if j < n {
                        w.escorts[i].position += nrm * (overlap / 2.0 + 0.01);
                        w.escorts[j].position -= nrm * (overlap / 2.0 + 0.01);
                        w.escorts[i].speed *= 0.5;
                        w.escorts[j].speed *= 0.5;
                        settle(&w.map, &mut w.escorts[j], er, cfg.sea_size_m);
                    } else {
                        w.escorts[i].position += nrm * (overlap + 0.01);
                        w.escorts[i].speed *= 0.5;
                        w.hvu.boat.speed *= 0.5;
                    }
                    settle(&w.map, &mut w.escorts[i], er, cfg.sea_size_m);
                }
                self.in_contact[k] = touching;
            }
        }
        // Attackers are pushed off escorts and the HVU (no event: interception is by proximity).
        let ar = cfg.attacker.radius_m;
        for at in w.attackers.iter_mut().filter(|a| a.alive) {
            let others = w
                .escorts
                .iter()
                .map(|e| (e.position, er))
                .chain(std::iter::once((w.hvu.boat.position, hvu_r)));
            for (q, rq) in others {
                let d = at.boat.position.distance(q);
                if d < ar + rq {
                    let nrm = if d > 1e-6 {
                        (at.boat.position - q) / d
                    } else {
                        V2::Y
                    };
                    at.boat.position = q + nrm * (ar + rq + 0.01);
                    at.boat.speed *= 0.5;
                }
            }
            settle(&w.map, &mut at.boat, ar, cfg.sea_size_m);
        }

        // Weapons: every live attacker in range damages the HVU.
        let eng = &cfg.engagement;
        let wr2 = eng.weapon_range_m * eng.weapon_range_m;
        let in_range = w
            .attackers
            .iter()
            .filter(|a| a.alive && a.boat.position.distance_squared(w.hvu.boat.position) <= wr2)
            .count();
        let dmg = in_range as f32 * eng.damage_per_s * dt;
        w.hvu.damage += dmg;
        events.damage = dmg;

        // Interception: progress per attacker, much faster for a double team.
        let ir2 = eng.intercept_radius_m * eng.intercept_radius_m;
        let cos_dt = eng.double_team_angle_deg.to_radians().cos();
        for at in w.attackers.iter_mut().filter(|a| a.alive) {
            let mut count = 0;
            let mut double = false;
            let mut dirs = [V2::ZERO; 32];
            for e in &w.escorts {
                let rel = e.position - at.boat.position;
                if rel.length_squared() <= ir2 {
                    let u = rel.normalize_or(V2::X);
                    double |= dirs[..count].iter().any(|d| d.dot(u) < cos_dt);
                    dirs[count] = u;
                    count += 1;
                }
            }
            let rate = if double {
                1.0 / eng.double_neutralize_s
            } else if count > 0 {
                1.0 / eng.single_neutralize_s
            } else {
                -eng.progress_decay_per_s
            };
            if double && !at.double_teamed {
                events.double_team_onsets += 1;
            }
            at.double_teamed = double;
            at.progress = (at.progress + rate * dt).max(0.0);
            if at.progress >= 1.0 {
                at.progress = 1.0;
                at.alive = false;
                at.boat.speed = 0.0;
                at.boat.velocity = V2::ZERO;
                events.neutralized += 1;
                if double {
                    events.double_team_kills += 1;
                }
            }
        }

        // Termination.
        w.tick += 1;
        let outcome = if w.hvu.damage >= eng.damage_threshold {
            Some(Outcome::HvuDestroyed)
        } else if w.hvu.path_s >= w.map.path_length() {
            Some(Outcome::Success)
        } else if w.tick >= w.max_ticks {
            Some(Outcome::Timeout)
        } else {
            None
        };
        self.done = outcome;

        // Reward.
        let r = &cfg.reward;
        let mut task = -dmg / eng.damage_threshold
            + r.neutralize_bonus * events.neutralized as f32 / cfg.num_attackers as f32;
        match outcome {
            Some(Outcome::Success) => task += r.terminal,
            Some(_) => task -= r.terminal,
            None => {}
        }
        let safe = -(events.friendly_collisions as f32)
            - r.obstacle_contact_penalty * events.obstacle_contacts as f32;
        let components = RewardComponents {
            task,
            safe,
            energy: -energy / n as f32,
        };
        let reward =
            r.alpha * components.task + r.beta * components.safe + r.gamma * components.energy;

        let t = &mut self.tally;
        t.friendly_collisions += events.friendly_collisions;
        t.obstacle_contacts += events.obstacle_contacts;
        t.neutralized += events.neutralized;
        t.double_team_kills += events.double_team_kills;
        t.double_team_onsets += events.double_team_onsets;
        t.ret.task += components.task;
        t.ret.safe += components.safe;
        t.ret.energy += components.energy;
        t.reward += reward;

        self.fill_attacker_obs();
        self.sensors.observe(&self.cfg, &self.world, &mut self.obs);
        StepResult {
            reward,
            components,
            events,
            done: outcome.is_some(),
            outcome,
        }
    }

    /// The summary of the episode so far (complete once `outcome()` is `Some`).
    pub fn summary(&self) -> EpisodeSummary {
        let w = &self.world;
        let t = &self.tally;
        EpisodeSummary {
            seed: self.seed,
            outcome: self.done,
            steps: w.tick,
            damage: w.hvu.damage,
            friendly_collisions: t.friendly_collisions,
            obstacle_contacts: t.obstacle_contacts,
            attackers: self.cfg.num_attackers as u32,
            neutralized: t.neutralized,
            double_team_kills: t.double_team_kills,
            double_team_onsets: t.double_team_onsets,
            tactic_switches: self.opponent.switches(),
            return_components: t.ret,
            episode_return: t.reward,
        }
    }
}

/// Keeps a boat out of obstacles and inside the sea; true on obstacle contact.
fn settle(map: &Map, b: &mut BoatState, radius: f32, sea: f32) -> bool {
    let hit = map.push_out(&mut b.position, radius).is_some();
    if hit {
        // Hitting a shore costs most of the way on.
        b.speed *= 0.5;
    }
    b.position = b.position.clamp(V2::splat(radius), V2::splat(sea - radius));
    hit
}

fn gauss2(rng: &mut StdRng) -> V2 {
    V2::new(rng.sample(StandardNormal), rng.sample(StandardNormal))
}
