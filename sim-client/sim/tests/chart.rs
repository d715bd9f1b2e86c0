//! The escorts' electronic chart: each escort's polar clearance scan reads
//! the distance to the charted obstacles ray by ray, and the chart draws no
//! random number, so an episode is the same with or without it.

use domain::tactics::Doctrine;
use parry2d::math::Vector as V2;
use sim::config::ChartConfig;
use sim::geometry::Obstacle;
use sim::{Env, EscortController, Map, Opponent, Preset, ScriptedEscort};

#[test]
fn a_scan_reads_the_distance_to_a_rock_ray_by_ray() {
    let map = Map::new(
        10_000.0,
        vec![Obstacle::rock(V2::new(1_000.0, 1_000.0), 50.0)],
        vec![V2::new(0.0, 0.0), V2::new(100.0, 0.0)],
    );
    let mut out = Vec::new();
    // 200 m west of the rock's centre, heading east: ray 0 meets it at 150 m,
    // ray 8 (astern) meets nothing within 500 m.
    map.clearance_scan(V2::new(800.0, 1_000.0), 0.0, 16, 500.0, &mut out);
    assert_eq!(out.len(), 16);
    assert!((out[0] - 150.0).abs() < 1e-3, "{out:?}");
    assert_eq!(out[8], 500.0);
    // Heading north, the rock is to starboard: ray 12 (270 degrees).
    map.clearance_scan(
        V2::new(800.0, 1_000.0),
        std::f32::consts::FRAC_PI_2,
        16,
        500.0,
        &mut out,
    );
    assert!((out[12] - 150.0).abs() < 1e-3, "{out:?}");
    assert_eq!(out[0], 500.0);
    // Out of range of everything: open water all round.
    map.clearance_scan(V2::new(5_000.0, 5_000.0), 0.3, 16, 500.0, &mut out);
    assert!(out.iter().all(|d| *d == 500.0));
}

#[test]
fn every_scan_of_an_episode_agrees_with_the_obstacles() {
    let mut obstacle_rays = 0;
    for (k, o) in Opponent::all().into_iter().enumerate() {
        let cfg = o.scenario(Preset::V4v3);
        assert_eq!(cfg.sensors.chart, ChartConfig::STANDARD);
        let mut env = Env::new(cfg.clone(), 300 + k as u64).unwrap();
        let mut escort = ScriptedEscort::with_doctrine(&cfg, Doctrine::tuned());
        let mut actions = Vec::new();
        for _ in 0..600 {
            if env.outcome().is_some() {
                break;
            }
            let obs = env.observation().clone();
            let map = &env.world().map;
            for e in &obs.escorts {
                let c = e.clearance.as_ref().expect("the presets carry a chart");
                assert_eq!(c.range_m, 500.0);
                assert_eq!(c.distances_m.len(), 32);
                let p = V2::new(e.nav.position.x, e.nav.position.y);
                for (i, &d) in c.distances_m.iter().enumerate() {
                    assert!((0.0..=500.0).contains(&d));
                    let dir =
                        V2::from_angle(e.nav.heading + i as f32 * std::f32::consts::TAU / 32.0);
                    // Open water short of the reading...
                    if d > 2.0 {
                        assert!(map.clearance(p + dir * (d - 2.0), 0.0) > 0.0);
                    }
                    // ...and an obstacle at it, when it reads one.
                    if d < 500.0 {
                        obstacle_rays += 1;
                        assert!(map.clearance(p + dir * (d + 1.0), 0.0) <= 1.0);
                    }
                }
            }
            escort.act_into(&obs, &mut actions);
            env.step(&actions);
        }
    }
    assert!(
        obstacle_rays > 100,
        "rays met obstacles {obstacle_rays} times"
    );
}

#[test]
fn the_chart_changes_no_episode_of_a_doctrine_that_ignores_it() {
    for (k, o) in Opponent::all().into_iter().enumerate() {
        let charted = o.scenario(Preset::V4v3);
        let mut bare = charted.clone();
        bare.sensors.chart = ChartConfig::default();
        let seed = 500 + k as u64;
        let play = |cfg: &sim::ScenarioConfig| {
            let mut env = Env::new(cfg.clone(), seed).unwrap();
            let mut escort = ScriptedEscort::with_doctrine(cfg, Doctrine::tuned());
            sim::run_episode(&mut env, &mut escort)
        };
        assert_eq!(play(&charted), play(&bare), "opponent {k}");
        let mut env = Env::new(bare.clone(), seed).unwrap();
        assert!(env.observation().escorts[0].clearance.is_none());
        // The charted doctrine with no chart to read plays the tuned one.
        let mut escort = ScriptedEscort::with_doctrine(&bare, Doctrine::tuned_charted());
        assert_eq!(sim::run_episode(&mut env, &mut escort), play(&bare));
    }
}
