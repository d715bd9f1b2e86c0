//! The deterministic defensive posture: what answers when the model cannot
//! (the `FALLBACK` mode), and what the safety monitor and an operator force
//! (`DEFENSIVE_OVERRIDE`): one controller for all three, chosen by
//! [`DefenseConfig::posture`]. It needs nothing but the ticks themselves.
//!
//! - [`PostureKind::Doctrine`] (the default): the escort doctrine of
//!   [`domain::tactics`] (threats engaged by distance to the HVU, each taken
//!   by the closest free escort, double teams, a screen between the HVU and
//!   the threat axis), steered by the escorts' [`Helm`]. With the tuned
//!   doctrine it wins 91.8% of 4v3 episodes as a whole-episode controller
//!   (`sim-client/examples/fallback_compare.rs`); it keeps the doctrine's
//!   pursuit memory per swarm episode, so it lives in each swarm's
//!   [`Posture`].
//! - [`PostureKind::Ring`]: escorts take stations on a ring around the HVU,
//!   spread across the bearing of the nearest threat. Stateless and
//!   passive: it wins 0.1% of the same episodes, and is kept for fleets
//!   that want escorts never to leave the HVU's side.
//!
//! Station keeping (`OPERATOR_HOLD`) steers each escort back to an anchor
//! with the ring's [`steer`].

use domain::tactics::{Doctrine, DoctrineController, Helm, Platform};
use domain::{wrap_angle, Action, SwarmTick, Vec2};
use serde::Deserialize;

/// Which controller the defensive posture steers by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PostureKind {
    /// The escort doctrine ([`domain::tactics`]) with [`DefenseConfig::doctrine`].
    Doctrine,
    /// Stations on a ring around the HVU facing the nearest threat.
    Ring,
}

/// The defensive posture's settings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DefenseConfig {
    /// The controller.
    pub posture: PostureKind,
    /// The doctrine's ten constants (default: the tuned doctrine,
    /// [`Doctrine::tuned`]); all ten when given.
    pub doctrine: Doctrine,
    /// The escorts' top speed and intercept radius.
    pub platform: Platform,
    /// The escorts' steering law and the fleet's control period.
    pub helm: Helm,
}

impl Default for DefenseConfig {
    /// The tuned doctrine on the simulator's default escort (17 m/s,
    /// 1.5 m/s^2 ahead, 3 m/s^2 astern, 15 deg/s, 100 m intercept radius)
    /// at the fleet's 5 Hz (a test keeps these equal to the simulator's).
    fn default() -> Self {
        Self {
            posture: PostureKind::Doctrine,
            doctrine: Doctrine::tuned(),
            platform: policy::config::TacticsConfig::default().platform,
            helm: Helm {
                max_speed_mps: 17.0,
                accel_mps2: 1.5,
                brake_mps2: 3.0,
                max_turn_rate_dps: 15.0,
                period_s: 0.2,
            },
        }
    }
}

impl DefenseConfig {
    /// Checks the doctrine, platform and helm.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.doctrine
            .validate()
            .map_err(|e| anyhow::anyhow!("defense.{e}"))?;
        self.helm
            .validate()
            .map_err(|e| anyhow::anyhow!("defense.{e}"))?;
        let p = &self.platform;
        anyhow::ensure!(
            p.max_speed_mps.is_finite()
                && p.max_speed_mps > 0.0
                && p.intercept_radius_m.is_finite()
                && p.intercept_radius_m > 0.0,
            "defense.platform: max_speed_mps and intercept_radius_m must be finite and positive"
        );
        Ok(())
    }
}

/// One swarm episode's defensive posture (with the doctrine's memory).
#[derive(Debug, Clone)]
pub enum Posture {
    /// The escort doctrine.
    Doctrine(DoctrineController),
    /// The ring.
    Ring,
}

impl Posture {
    /// A fresh posture for a new episode.
    pub fn new(cfg: &DefenseConfig) -> Posture {
        match cfg.posture {
            PostureKind::Doctrine => Posture::Doctrine(DoctrineController::new(
                cfg.doctrine,
                cfg.platform,
                cfg.helm,
            )),
            PostureKind::Ring => Posture::Ring,
        }
    }

    /// The posture's action for every escort of the tick, in order.
    pub fn actions(&mut self, tick: &SwarmTick) -> Vec<Action> {
        match self {
            Posture::Doctrine(c) => c.act(tick),
            Posture::Ring => ring_actions(tick),
        }
    }
}

/// Radius of the defensive ring around the HVU, m.
pub const RING_RADIUS: f32 = 250.0;
/// Half the arc the escorts spread over, centred on the threat bearing, rad.
pub const SPREAD: f32 = std::f32::consts::FRAC_PI_3;

/// The point the ring places escort `index` of `count` at.
pub fn station(tick: &SwarmTick, index: usize, count: usize) -> Vec2 {
    let hvu = tick.hvu.position;
    // The nearest threat to the HVU: fused attackers first, else any radar track.
    let threat = tick
        .attackers
        .iter()
        .map(|a| a.position)
        .chain(
            tick.escorts
                .iter()
                .flat_map(|e| e.radar_tracks.iter().map(|t| t.position)),
        )
        .min_by(|a, b| a.sub(hvu).norm().total_cmp(&b.sub(hvu).norm()));
    let bearing = match threat {
        Some(p) if p.sub(hvu).norm() > 1.0 => {
            let d = p.sub(hvu);
            d.y.atan2(d.x)
        }
        _ => tick.hvu.heading,
    };
    let offset = if count <= 1 {
        0.0
    } else {
        -SPREAD + 2.0 * SPREAD * index as f32 / (count - 1) as f32
    };
    let a = bearing + offset;
    hvu.add(Vec2::new(RING_RADIUS * a.cos(), RING_RADIUS * a.sin()))
}

/// Steers from own navigation towards `target`, matching `cruise` speed
/// near it: rudder proportional to the heading error, thrust to the distance.
pub fn steer(position: Vec2, heading: f32, target: Vec2, cruise_thrust: f32) -> Action {
    let d = target.sub(position);
    let dist = d.norm();
    if dist < 1e-3 {
        return Action {
            thrust: cruise_thrust,
            rudder: 0.0,
        };
    }
    let error = wrap_angle(d.y.atan2(d.x) - heading);
    let rudder = (2.0 * error / std::f32::consts::PI).clamp(-1.0, 1.0);
    // Slow down for sharp turns; close in at full thrust when far.
    let turn = 1.0 - 0.7 * (error.abs() / std::f32::consts::PI);
    let thrust = ((dist / 150.0).min(1.0) * turn).max(cruise_thrust.min(0.3));
    Action { thrust, rudder }.clamped()
}

/// The ring posture for every escort of the tick, in order.
pub fn ring_actions(tick: &SwarmTick) -> Vec<Action> {
    // Stations are assigned by escort id order so the assignment does not
    // depend on the order escorts appear in a request.
    let mut order: Vec<usize> = (0..tick.escorts.len()).collect();
    order.sort_by_key(|&i| tick.escorts[i].escort_id);
    let mut actions = vec![Action::default(); tick.escorts.len()];
    let cruise = (tick.hvu.speed / 15.0).clamp(0.0, 1.0);
    for (rank, &i) in order.iter().enumerate() {
        let e = &tick.escorts[i];
        let target = station(tick, rank, order.len());
        actions[i] = steer(e.nav.position, e.nav.heading, target, cruise);
    }
    actions
}

/// Station keeping: each escort steers back to its anchor (its position
/// when the hold began, in the order of the tick's escorts), stopping on it.
pub fn hold_actions(tick: &SwarmTick, anchors: &[Vec2]) -> Vec<Action> {
    tick.escorts
        .iter()
        .zip(anchors)
        .map(|(e, &a)| steer(e.nav.position, e.nav.heading, a, 0.0))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use domain::{AttackerKinematics, EscortObservation, HvuState, Navigation};

    fn tick() -> SwarmTick {
        SwarmTick {
            escorts: (0..4)
                .map(|i| EscortObservation {
                    escort_id: 10 - i,
                    nav: Navigation {
                        position: Vec2::new(i as f32 * 50.0, -500.0),
                        heading: 0.0,
                        speed: 5.0,
                    },
                    ..Default::default()
                })
                .collect(),
            hvu: HvuState {
                speed: 5.0,
                ..Default::default()
            },
            attackers: vec![AttackerKinematics {
                track_id: 1,
                position: Vec2::new(0.0, 2000.0),
                velocity: Vec2::default(),
            }],
            ..Default::default()
        }
    }

    #[test]
    fn stations_sit_between_the_hvu_and_the_threat() {
        let t = tick();
        for i in 0..4 {
            let s = station(&t, i, 4);
            assert!((s.norm() - RING_RADIUS).abs() < 1e-3);
            assert!(s.y > 0.0, "station {i} at {s:?} is on the threat's side");
        }
    }

    #[test]
    fn actions_are_deterministic_and_within_limits() {
        let t = tick();
        let a = ring_actions(&t);
        assert_eq!(a, ring_actions(&t));
        assert!(a
            .iter()
            .all(|x| x.thrust.abs() <= 1.0 && x.rudder.abs() <= 1.0));
        // Escorts south of the HVU heading east must turn north (counter-clockwise).
        assert!(a.iter().all(|x| x.rudder > 0.0), "{a:?}");
    }

    #[test]
    fn the_doctrine_posture_sends_an_escort_at_the_threat_and_keeps_its_memory_per_episode() {
        let cfg = DefenseConfig::default();
        assert!(cfg.validate().is_ok());
        let t = tick();
        let mut posture = Posture::new(&cfg);
        let a = posture.actions(&t);
        assert_eq!(a.len(), 4);
        assert!(a
            .iter()
            .all(|x| x.thrust.abs() <= 1.0 && x.rudder.abs() <= 1.0));
        // The threat is 2 km north of the HVU, the escorts 500 m south and
        // heading east: every one of them turns north (to the threat or to
        // the screen on its axis), and at least one goes at full thrust.
        assert!(a.iter().all(|x| x.rudder > 0.0), "{a:?}");
        assert!(a.iter().any(|x| x.thrust == 1.0), "{a:?}");
        // It is the doctrine controller: same ticks, same answers.
        let mut twin = DoctrineController::new(cfg.doctrine, cfg.platform, cfg.helm);
        assert_eq!(a, twin.act(&t));
        assert_ne!(a, ring_actions(&t), "the doctrine is not the ring");
        let ring = DefenseConfig {
            posture: PostureKind::Ring,
            ..DefenseConfig::default()
        };
        assert_eq!(Posture::new(&ring).actions(&t), ring_actions(&t));
        let bad = DefenseConfig {
            helm: Helm {
                max_turn_rate_dps: f32::NAN,
                ..cfg.helm
            },
            ..DefenseConfig::default()
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("defense.helm max_turn_rate_dps"), "{e}");
    }

    #[test]
    fn hold_stops_on_the_anchor_and_steers_back_to_it() {
        let t = tick();
        let here: Vec<Vec2> = t.escorts.iter().map(|e| e.nav.position).collect();
        for a in hold_actions(&t, &here) {
            assert_eq!((a.thrust, a.rudder), (0.0, 0.0));
        }
        // Anchors 100 m north: turn north, some thrust, within limits.
        let north: Vec<Vec2> = here.iter().map(|p| p.add(Vec2::new(0.0, 100.0))).collect();
        for a in hold_actions(&t, &north) {
            assert!(a.rudder > 0.0 && a.thrust > 0.0 && a.thrust <= 1.0, "{a:?}");
        }
    }
}
