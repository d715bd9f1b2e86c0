//! Learned attackers: an attack plan flies as its numbers say (the plain
//! plan is exactly the straight charge, a held raid stays on its ring until
//! its strike time, decoys go in ahead of the main group), and the bundled
//! population is reachable by name and drawn per episode deterministically.

use domain::Action;
use sim::opponents::{OpponentConfig, Tactic};
use sim::{AttackPlan, Env, HoldStill, Opponent, Preset};

/// Steps `cfg`'s episode of `seed` with escorts holding still, calling
/// `each` with the env after every tick, for at most `ticks` ticks.
fn fly(cfg: sim::ScenarioConfig, seed: u64, ticks: usize, mut each: impl FnMut(&Env)) {
    let mut env = Env::new(cfg.clone(), seed).unwrap();
    let hold = vec![Action::default(); cfg.num_escorts];
    for _ in 0..ticks {
        if env.outcome().is_some() {
            break;
        }
        env.step(&hold);
        each(&env);
    }
}

fn distances_to_hvu(env: &Env) -> Vec<f32> {
    let w = env.world();
    w.attackers
        .iter()
        .map(|a| (a.boat.position - w.hvu.boat.position).length())
        .collect()
}

#[test]
fn the_plain_plan_is_the_straight_charge() {
    let mut planned = Preset::V4v3.config();
    planned.opponent = OpponentConfig::Planned(AttackPlan::default());
    let mut charge = Preset::V4v3.config();
    charge.opponent = OpponentConfig::Rule(Tactic::StraightCharge);
    for seed in [1, 2, 3] {
        let a = sim::evaluate(&planned, 1, seed, |_| Box::new(HoldStill))
            .unwrap()
            .1;
        let b = sim::evaluate(&charge, 1, seed, |_| Box::new(HoldStill))
            .unwrap()
            .1;
        assert_eq!(a[0].outcome, b[0].outcome);
        assert_eq!(a[0].steps, b[0].steps);
        assert_eq!(a[0].damage, b[0].damage);
    }
}

#[test]
fn a_held_raid_stays_on_its_ring_until_its_strike_time() {
    let plan = AttackPlan {
        hold_s: 120.0,
        ring_m: 2_500.0,
        ..AttackPlan::default()
    };
    let mut cfg = Preset::V4v3.config();
    cfg.opponent = OpponentConfig::Planned(plan);
    let dt = cfg.dt_s;
    let mut closest_while_held = f32::INFINITY;
    let mut closest_after = f32::INFINITY;
    let mut damage_while_held = 0.0f32;
    fly(cfg, 11, 1_100, |env| {
        let t = env.world().tick as f32 * dt;
        let d = distances_to_hvu(env)
            .into_iter()
            .fold(f32::INFINITY, f32::min);
        if (60.0..120.0).contains(&t) {
            closest_while_held = closest_while_held.min(d);
            damage_while_held = env.world().hvu.damage;
        } else if t > 120.0 {
            closest_after = closest_after.min(d);
        }
    });
    // On the ring (within the helm's overshoot), out of weapon range.
    assert!(closest_while_held > 2_000.0, "{closest_while_held}");
    assert_eq!(damage_while_held, 0.0);
    // Then they strike: inside weapon range.
    assert!(closest_after < 600.0, "{closest_after}");
}

#[test]
fn decoys_go_in_ahead_of_the_main_group() {
    let plan = AttackPlan {
        hold_s: 150.0,
        ring_m: 2_500.0,
        decoys: 0.5,
        decoy_lead: 0.0,
        ..AttackPlan::default()
    };
    assert_eq!(plan.decoy_count(3), 1);
    let mut cfg = Preset::V4v3.config();
    cfg.opponent = OpponentConfig::Planned(plan);
    let mut last = Vec::new();
    fly(cfg, 5, 700, |env| last = distances_to_hvu(env));
    // At 140 s the decoy (attacker 0) is in weapon range, the others on the ring.
    assert!(last[0] < 700.0, "{last:?}");
    assert!(last[1] > 2_000.0 && last[2] > 2_000.0, "{last:?}");
}

#[test]
fn the_bundled_population_is_named_and_drawn_per_episode() {
    let learned = Opponent::learned();
    assert!(learned.len() >= 3, "a population of at least three");
    for o in &learned {
        let one = Opponent::parse_list(o.name).unwrap();
        assert_eq!(one[0].config, o.config);
    }
    let mut cfg = Preset::V4v3.config();
    cfg.opponent = OpponentConfig::Learned;
    let runs: Vec<_> = (0..2)
        .map(|_| {
            sim::evaluate(&cfg, 6, 9, |_| Box::new(HoldStill))
                .unwrap()
                .1
                .iter()
                .map(|e| (e.steps, e.damage.to_bits()))
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(runs[0], runs[1], "same seeds, same episodes");
}
