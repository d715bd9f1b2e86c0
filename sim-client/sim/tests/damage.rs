//! HVU damage never decreases, and the observation reports the true damage.

mod common;

use sim::{Baseline, Env};

#[test]
fn damage_never_decreases_and_is_reported_exactly() {
    let mut saw_damage = false;
    for seed in 0..30 {
        let cfg = common::scenario_for(seed);
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut ctrl = Baseline::ALL[(seed % 3) as usize].build(&cfg, seed);
        let mut actions = Vec::new();
        let mut last = 0.0f32;
        while env.outcome().is_none() {
            ctrl.act_into(env.observation(), &mut actions);
            let r = env.step(&actions);
            let d = env.world().hvu.damage;
            assert!(d >= last, "seed {seed}: damage fell from {last} to {d}");
            assert!((d - last - r.events.damage).abs() < 1e-4);
            assert_eq!(env.observation().hvu.damage, d);
            saw_damage |= d > 0.0;
            last = d;
        }
        if env.outcome() == Some(sim::Outcome::HvuDestroyed) {
            assert!(last >= cfg.engagement.damage_threshold);
        }
    }
    assert!(saw_damage, "no episode dealt any damage");
}
