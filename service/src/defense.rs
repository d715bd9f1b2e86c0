//! The deterministic defensive posture: escorts take stations on a ring
//! around the HVU, spread across the bearing of the nearest threat, and steer
//! there within the USV action limits. It answers when the model cannot (the
//! `FALLBACK` mode), and the same posture is what the safety monitor and an
//! operator force (`DEFENSIVE_OVERRIDE`): one controller for all three. It
//! needs nothing but the tick itself. Station keeping (`OPERATOR_HOLD`)
//! steers each escort back to an anchor with the same [`steer`].

use domain::{wrap_angle, Action, SwarmTick, Vec2};

/// Radius of the defensive ring around the HVU, m.
pub const RING_RADIUS: f32 = 250.0;
/// Half the arc the escorts spread over, centred on the threat bearing, rad.
pub const SPREAD: f32 = std::f32::consts::FRAC_PI_3;

/// The point the defensive posture places escort `index` of `count` at.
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

/// The defensive posture for every escort of the tick, in order.
pub fn defensive_actions(tick: &SwarmTick) -> Vec<Action> {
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
        let a = defensive_actions(&t);
        assert_eq!(a, defensive_actions(&t));
        assert!(a
            .iter()
            .all(|x| x.thrust.abs() <= 1.0 && x.rudder.abs() <= 1.0));
        // Escorts south of the HVU heading east must turn north (counter-clockwise).
        assert!(a.iter().all(|x| x.rudder > 0.0), "{a:?}");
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
