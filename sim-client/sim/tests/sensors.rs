//! Sensor invariants: optical needs range, field of view and line of sight;
//! radar reports only (untyped) attackers, at a detection probability below 1.

mod common;

use domain::ContactKind;
use parry2d::math::Vector as V2;
use sim::{Baseline, Env, LayoutConfig, NamedLayout, Preset};

fn v(p: domain::Vec2) -> V2 {
    V2::new(p.x, p.y)
}

#[test]
fn optical_detections_have_a_source_in_range_in_view_and_in_sight() {
    let mut detections = 0;
    for seed in 0..30 {
        let cfg = common::scenario_for(seed);
        let opt = cfg.sensors.optical;
        let tol = 6.0 * opt.position_sigma_m * cfg.sensors.noise_multiplier + 1.0;
        let half_fov = opt.fov_deg.to_radians() / 2.0;
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut ctrl = Baseline::ALL[(seed % 3) as usize].build(&cfg, seed);
        let mut actions = Vec::new();
        while env.outcome().is_none() {
            ctrl.act_into(env.observation(), &mut actions);
            env.step(&actions);
            let w = env.world();
            for (e, eo) in env.observation().escorts.iter().enumerate() {
                let me = w.escorts[e];
                for det in &eo.optical_detections {
                    detections += 1;
                    let sources: Vec<V2> = match det.kind {
                        ContactKind::Attacker => w
                            .attackers
                            .iter()
                            .filter(|a| a.alive)
                            .map(|a| a.boat.position)
                            .collect(),
                        ContactKind::Escort => w
                            .escorts
                            .iter()
                            .enumerate()
                            .filter(|(k, _)| *k != e)
                            .map(|(_, b)| b.position)
                            .collect(),
                        ContactKind::Hvu => vec![w.hvu.boat.position],
                        ContactKind::Unknown => panic!("optical always classifies"),
                    };
                    let ok = sources.iter().any(|&p| {
                        let rel = p - me.position;
                        let bearing = domain::wrap_angle(rel.y.atan2(rel.x) - me.heading);
                        p.distance(v(det.position)) <= tol
                            && rel.length() <= opt.range_m
                            && bearing.abs() <= half_fov + 1e-4
                            && !w.map.line_blocked(me.position, p)
                    });
                    assert!(
                        ok,
                        "seed {seed} tick {}: escort {e} saw {det:?} with no valid source",
                        w.tick
                    );
                }
            }
        }
    }
    assert!(detections > 1000, "only {detections} optical detections");
}

/// Escort 0 at `at` heading `heading`, attacker 0 at `target`, the rest far away or dead.
fn place(env: &mut Env, at: V2, heading: f32, target: V2) {
    let w = env.world_mut();
    w.escorts[0].position = at;
    w.escorts[0].heading = heading;
    w.attackers[0].boat.position = target;
    for a in w.attackers.iter_mut().skip(1) {
        a.alive = false;
    }
    env.refresh_observation();
}

fn sees_attacker_near(env: &Env, p: V2) -> bool {
    env.observation().escorts[0]
        .optical_detections
        .iter()
        .any(|d| d.kind == ContactKind::Attacker && v(d.position).distance(p) < 20.0)
}

#[test]
fn a_rock_hides_an_attacker_from_optical_and_radar() {
    let mut cfg = Preset::V4v3.config();
    cfg.layout = LayoutConfig::Named(NamedLayout::Archipelago);
    let mut env = Env::new(cfg, 1).unwrap();
    let c = 5_000.0;
    // The Archipelago has a 25 m rock at (c - 1300, c + 300).
    let me = V2::new(c - 1_300.0, c + 150.0);
    let hidden = V2::new(c - 1_300.0, c + 450.0);
    let visible = V2::new(c - 1_200.0, c + 450.0);
    let north = std::f32::consts::FRAC_PI_2;
    for _ in 0..20 {
        place(&mut env, me, north, hidden);
        assert!(
            !sees_attacker_near(&env, hidden),
            "optical saw through the rock"
        );
        assert!(
            env.observation().escorts[0].radar_tracks.is_empty(),
            "radar saw through the rock"
        );
    }
    place(&mut env, me, north, visible);
    assert!(
        sees_attacker_near(&env, visible),
        "clear line of sight but no detection"
    );
}

#[test]
fn optical_sees_nothing_behind_its_field_of_view_but_radar_does() {
    let mut env = Env::new(Preset::V4v3.config(), 2).unwrap();
    let me = V2::new(5_000.0, 5_000.0);
    let behind = V2::new(4_700.0, 5_000.0);
    let mut radar_hits = 0;
    for _ in 0..40 {
        // Heading east; the attacker is 300 m due west.
        place(&mut env, me, 0.0, behind);
        assert!(
            !sees_attacker_near(&env, behind),
            "optical saw behind itself"
        );
        radar_hits += env.observation().escorts[0].radar_tracks.len();
    }
    assert!(
        radar_hits > 20,
        "radar (360 degrees) missed the attacker: {radar_hits} of 40"
    );
    assert!(
        radar_hits < 40,
        "radar detection probability should be below 1"
    );
    place(&mut env, me, std::f32::consts::PI, behind);
    assert!(
        sees_attacker_near(&env, behind),
        "facing the attacker, optical should see it"
    );
}

#[test]
fn radar_reports_only_attackers_never_friendlies() {
    let mut env = Env::new(Preset::V4v3.config(), 4).unwrap();
    for a in env.world_mut().attackers.iter_mut() {
        a.alive = false;
    }
    env.refresh_observation();
    for eo in &env.observation().escorts {
        // Other escorts and the HVU are well within radar range.
        assert!(
            eo.radar_tracks.is_empty(),
            "radar reported a friendly: {:?}",
            eo.radar_tracks
        );
        assert_eq!(eo.friendlies.len(), 3, "friendlies come over the datalink");
    }
    assert!(env.observation().attackers.is_empty());
}

#[test]
fn radar_tracks_are_near_attackers_with_stable_ids_and_detection_below_one() {
    let cfg = Preset::V4v3.config();
    let radar = cfg.sensors.radar;
    let (mut possible, mut detected) = (0u32, 0u32);
    let mut id_changes = 0u32;
    let mut id_keeps = 0u32;
    for seed in 0..10 {
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut ctrl = Baseline::Scripted.build(&cfg, seed);
        let mut actions = Vec::new();
        let mut prev: Vec<Vec<(u32, V2)>> = vec![Vec::new(); cfg.num_escorts];
        while env.outcome().is_none() {
            ctrl.act_into(env.observation(), &mut actions);
            env.step(&actions);
            let w = env.world();
            for (e, eo) in env.observation().escorts.iter().enumerate() {
                let me = w.escorts[e].position;
                for a in w.attackers.iter().filter(|a| a.alive) {
                    if a.boat.position.distance(me) <= radar.range_m
                        && !w.map.line_blocked(me, a.boat.position)
                    {
                        possible += 1;
                    }
                }
                for t in &eo.radar_tracks {
                    detected += 1;
                    let p = v(t.position);
                    let sigma = radar.position_sigma_m + radar.position_sigma_per_m * radar.range_m;
                    assert!(
                        w.attackers
                            .iter()
                            .any(|a| a.alive && a.boat.position.distance(p) < 6.0 * sigma),
                        "radar track far from every attacker"
                    );
                    // The same track id one tick later is the same contact (within a tick's travel + noise).
                    if let Some((_, q)) = prev[e].iter().find(|(id, _)| *id == t.track_id) {
                        if q.distance(p) < 12.0 * sigma {
                            id_keeps += 1;
                        } else {
                            id_changes += 1;
                        }
                    }
                }
                prev[e] = eo
                    .radar_tracks
                    .iter()
                    .map(|t| (t.track_id, v(t.position)))
                    .collect();
            }
        }
    }
    let pd = detected as f32 / possible as f32;
    assert!(
        (pd - radar.detection_probability).abs() < 0.03,
        "measured Pd {pd}"
    );
    assert!(
        id_keeps > 1000 && id_changes == 0,
        "track ids jumped: {id_changes} of {id_keeps}"
    );
}
