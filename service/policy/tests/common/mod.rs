//! Helpers shared by the model's behaviour tests: seeded policies, a varied
//! episode, and the distance between two action lists.

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use domain::{
    AttackerKinematics, EscortObservation, FriendlyState, HvuState, Navigation, OpticalDetection,
    RadarTrack, SwarmTick, Vec2,
};
use policy::checkpoint::seeded_weights;
use policy::{ModelConfig, Policy};
use rand::{Rng, SeedableRng};

pub fn policy(cfg: &ModelConfig, seed: u64) -> Policy {
    let vm = seeded_weights(cfg, seed).unwrap();
    Policy::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap()
}

/// A plausible, varied episode: 4 escorts around a moving HVU, 3 attackers
/// closing in, tracks appearing and disappearing.
pub fn episode(ticks: usize, seed: u64) -> Vec<SwarmTick> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut out = Vec::new();
    for t in 0..ticks {
        let hvu = HvuState {
            position: Vec2::new(1000.0 + 5.0 * t as f32, 2000.0),
            heading: 0.1,
            speed: 5.0,
            damage: t as f32 * 0.3,
        };
        let present: Vec<u32> = (0..3).filter(|_| rng.random_bool(0.8)).collect();
        let attackers: Vec<AttackerKinematics> = present
            .into_iter()
            .map(|i| AttackerKinematics {
                track_id: i,
                position: Vec2::new(
                    3000.0 - 10.0 * t as f32 + rng.random_range(-20.0..20.0),
                    1500.0 + 400.0 * i as f32,
                ),
                velocity: Vec2::new(-12.0 + rng.random_range(-1.0..1.0), 0.5),
            })
            .collect();
        let escorts = (0..4u32)
            .map(|e| {
                let a = e as f32 * 1.57;
                let pos = hvu
                    .position
                    .add(Vec2::new(300.0 * a.cos(), 300.0 * a.sin()));
                EscortObservation {
                    escort_id: e,
                    nav: Navigation {
                        position: pos,
                        heading: a + rng.random_range(-0.2..0.2),
                        speed: rng.random_range(3.0..12.0),
                    },
                    radar_tracks: attackers
                        .iter()
                        .map(|k| RadarTrack {
                            track_id: k.track_id,
                            position: k
                                .position
                                .add(Vec2::new(rng.random_range(-30.0..30.0), 0.0)),
                            velocity: k.velocity,
                        })
                        .collect(),
                    optical_detections: attackers
                        .iter()
                        .take(usize::from(rng.random_bool(0.5)))
                        .map(|k| OpticalDetection {
                            position: k.position,
                            heading: 3.1,
                            speed: 12.0,
                            kind: domain::ContactKind::Attacker,
                        })
                        .collect(),
                    friendlies: (0..4u32)
                        .filter(|f| *f != e)
                        .map(|f| FriendlyState {
                            escort_id: f,
                            position: Vec2::new(f as f32 * 10.0, 0.0),
                            velocity: Vec2::new(1.0, 0.0),
                        })
                        .collect(),
                    clearance: None,
                }
            })
            .collect();
        out.push(SwarmTick {
            swarm_id: "s".into(),
            episode_id: "e".into(),
            tick: t as u64,
            sim_time: t as f64 * 0.2,
            escorts,
            hvu,
            attackers,
        });
    }
    out
}

pub fn max_diff(a: &[domain::Action], b: &[domain::Action]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x.thrust - y.thrust).abs().max((x.rudder - y.rudder).abs()))
        .fold(0.0, f32::max)
}
