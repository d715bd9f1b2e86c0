//! No boat ever ends a step inside an obstacle, and the sea keeps its boats.

mod common;

use domain::Action;
use sim::{Env, EscortController, LayoutConfig, NamedLayout, Preset, ScriptedEscort};

fn assert_clear(env: &Env, seed: u64) {
    let w = env.world();
    let cfg = env.config();
    let size = cfg.sea_size_m;
    for (i, e) in w.escorts.iter().enumerate() {
        let c = w.map.clearance(e.position, cfg.escort.radius_m);
        assert!(
            c >= -1e-3,
            "seed {seed} tick {}: escort {i} inside an obstacle by {c} m",
            w.tick
        );
        assert!(
            e.position.x >= 0.0
                && e.position.y >= 0.0
                && e.position.x <= size
                && e.position.y <= size
        );
    }
    for (j, a) in w.attackers.iter().enumerate() {
        let c = w.map.clearance(a.boat.position, cfg.attacker.radius_m);
        assert!(
            c >= -1e-3,
            "seed {seed} tick {}: attacker {j} inside an obstacle by {c} m",
            w.tick
        );
    }
}

#[test]
fn no_boat_inside_an_obstacle_after_any_step() {
    for seed in 0..40 {
        let cfg = common::scenario_for(seed);
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut scripted = ScriptedEscort::new(&cfg);
        let mut random = common::RandomActions::new(seed);
        let mut actions = Vec::new();
        assert_clear(&env, seed);
        while env.outcome().is_none() {
            if seed.is_multiple_of(2) {
                scripted.act_into(env.observation(), &mut actions);
            } else {
                random.fill(&mut actions, cfg.num_escorts);
            }
            env.step(&actions);
            assert_clear(&env, seed);
        }
    }
}

#[test]
fn boats_driven_into_an_island_are_stopped_at_its_shore() {
    // In the Strait layout the north island's shore is 700 m north of the path.
    let mut cfg = Preset::V4v3.config();
    cfg.layout = LayoutConfig::Named(NamedLayout::Strait);
    let mut env = Env::new(cfg.clone(), 3).unwrap();
    for e in env.world_mut().escorts.iter_mut() {
        e.heading = std::f32::consts::FRAC_PI_2; // due north
        e.speed = cfg.escort.max_speed_mps;
    }
    env.refresh_observation();
    let full = vec![
        Action {
            thrust: 1.0,
            rudder: 0.0
        };
        cfg.num_escorts
    ];
    let mut contacts = 0;
    for _ in 0..600 {
        let r = env.step(&full);
        contacts += r.events.obstacle_contacts;
        assert_clear(&env, 3);
        if r.done {
            break;
        }
    }
    assert!(contacts >= 1, "no escort reached the island");
    let north = env.world().map.obstacles[0].center;
    assert!(env
        .world()
        .escorts
        .iter()
        .any(|e| e.position.distance(north) < 1_200.0));
}
