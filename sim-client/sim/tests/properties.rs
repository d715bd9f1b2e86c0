//! The simulator's invariants as properties, checked by `proptest` over
//! scenarios (every preset, opponent kind and layout of
//! `common::scenario_for`), seeds and escort action programs it draws,
//! including programs that drive escorts at full power into the nearest
//! island:
//!
//! - determinism: the same seed and the same actions give the same
//!   episode, bit for bit;
//! - no boat ends a step inside an obstacle or outside the sea;
//! - the HVU's damage never decreases, and the observation reports it;
//! - the sensors never see through an island: an escort reports no more
//!   radar tracks than there are live attackers within radar range with a
//!   clear line of sight, and no more optical detections than there are
//!   boats within optical range and field of view with a clear line.

mod common;

use domain::{wrap_angle, Action, SwarmTick};
use proptest::prelude::*;
use sim::{Env, World};

/// What one escort does during one segment of the program.
#[derive(Debug, Clone, Copy)]
enum Order {
    /// A constant command.
    Hold(f32, f32),
    /// Full ahead at the nearest obstacle's centre (to provoke contacts).
    Ram,
}

fn order() -> impl Strategy<Value = Order> {
    prop_oneof![
        3 => (-1.0f32..=1.0, -1.0f32..=1.0).prop_map(|(t, r)| Order::Hold(t, r)),
        1 => Just(Order::Ram),
    ]
}

/// A program: segments of `ticks` ticks, one order per escort (at most 6).
fn program() -> impl Strategy<Value = Vec<(usize, Vec<Order>)>> {
    prop::collection::vec((5usize..60, prop::collection::vec(order(), 6)), 1..8)
}

fn actions(world: &World, orders: &[Order], n: usize) -> Vec<Action> {
    (0..n)
        .map(|i| match orders[i] {
            Order::Hold(thrust, rudder) => Action { thrust, rudder },
            Order::Ram => {
                let me = world.escorts[i];
                let target = world
                    .map
                    .obstacles
                    .iter()
                    .map(|o| o.center)
                    .min_by(|a, b| a.distance(me.position).total_cmp(&b.distance(me.position)))
                    .unwrap_or(me.position);
                let d = target - me.position;
                let err = wrap_angle(d.y.atan2(d.x) - me.heading);
                Action {
                    thrust: 1.0,
                    rudder: (2.0 * err).clamp(-1.0, 1.0),
                }
            }
        })
        .collect()
}

/// Plays the program; checks the per-step properties as it goes and
/// returns every observation and reward for the determinism check.
fn play(scenario: u64, seed: u64, program: &[(usize, Vec<Order>)]) -> (Vec<String>, Vec<u32>) {
    let cfg = common::scenario_for(scenario);
    let n = cfg.num_escorts;
    let mut env = Env::new(cfg.clone(), seed).unwrap();
    let mut seen = vec![format!("{:?}", env.observation())];
    let mut rewards = Vec::new();
    let mut damage = env.world().hvu.damage;
    'program: for (ticks, orders) in program {
        for _ in 0..*ticks {
            if env.outcome().is_some() {
                break 'program;
            }
            let a = actions(env.world(), orders, n);
            let r = env.step(&a);
            rewards.push(r.reward.to_bits());
            let (w, obs) = (env.world(), env.observation());
            inside_the_sea_and_out_of_the_obstacles(&cfg, w);
            assert!(
                w.hvu.damage >= damage,
                "tick {}: HVU damage fell from {damage} to {}",
                w.tick,
                w.hvu.damage
            );
            damage = w.hvu.damage;
            assert_eq!(obs.hvu.damage, w.hvu.damage);
            no_sight_through_islands(&cfg, w, obs);
            seen.push(format!("{obs:?}"));
        }
    }
    (seen, rewards)
}

fn inside_the_sea_and_out_of_the_obstacles(cfg: &sim::ScenarioConfig, w: &World) {
    let boats = w
        .escorts
        .iter()
        .map(|b| (b.position, cfg.escort.radius_m, "escort"))
        .chain(
            w.attackers
                .iter()
                .filter(|a| a.alive)
                .map(|a| (a.boat.position, cfg.attacker.radius_m, "attacker")),
        );
    for (p, radius, what) in boats {
        let c = w.map.clearance(p, radius);
        assert!(
            c >= -1e-3,
            "tick {}: {what} at {p:?} inside an obstacle by {c} m",
            w.tick
        );
        let s = cfg.sea_size_m;
        assert!(
            (0.0..=s).contains(&p.x) && (0.0..=s).contains(&p.y),
            "tick {}: {what} at {p:?} outside the sea",
            w.tick
        );
    }
}

fn at_most_what_is_in_sight(
    tick: u64,
    escort: usize,
    what: &str,
    reported: usize,
    in_sight: usize,
) {
    assert!(
        reported <= in_sight,
        "tick {tick}: escort {escort} reports {reported} {what}, with {in_sight} in clear sight"
    );
}

fn no_sight_through_islands(cfg: &sim::ScenarioConfig, w: &World, obs: &SwarmTick) {
    let radar = cfg.sensors.radar;
    let optical = cfg.sensors.optical;
    let cos_half_fov = optical.cos_half_fov();
    for (i, (me, eo)) in w.escorts.iter().zip(&obs.escorts).enumerate() {
        let clear = |p| !w.map.line_blocked(me.position, p);
        let radar_visible = w
            .attackers
            .iter()
            .filter(|a| {
                a.alive
                    && a.boat.position.distance(me.position) <= radar.range_m
                    && clear(a.boat.position)
            })
            .count();
        at_most_what_is_in_sight(
            w.tick,
            i,
            "radar tracks",
            eo.radar_tracks.len(),
            radar_visible,
        );
        let fwd = parry2d::math::Vector::from_angle(me.heading);
        let in_view = |p: parry2d::math::Vector| {
            let rel = p - me.position;
            let d = rel.length();
            d <= optical.range_m && d >= 1e-3 && rel.dot(fwd) >= cos_half_fov * d && clear(p)
        };
        let optical_visible = w
            .attackers
            .iter()
            .filter(|a| a.alive)
            .map(|a| a.boat.position)
            .chain(
                w.escorts
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| *k != i)
                    .map(|(_, b)| b.position),
            )
            .chain(std::iter::once(w.hvu.boat.position))
            .filter(|p| in_view(*p))
            .count();
        at_most_what_is_in_sight(
            w.tick,
            i,
            "optical detections",
            eo.optical_detections.len(),
            optical_visible,
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn the_simulator_keeps_its_invariants(
        scenario in 0u64..35,
        seed in any::<u64>(),
        program in program(),
    ) {
        let first = play(scenario, seed, &program);
        let again = play(scenario, seed, &program);
        prop_assert_eq!(&first.1, &again.1, "rewards differ");
        prop_assert!(first.0 == again.0, "observations differ");
    }
}
