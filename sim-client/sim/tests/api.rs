//! The public API's contracts: rewards, configs, the attacker-policy hook,
//! the adaptive opponent and the metrics table.

mod common;

use domain::Action;
use sim::opponents::{AdaptiveConfig, AttackerObservation, OpponentConfig};
use sim::{AttackerPolicy, Baseline, ConfigError, Env, Map, Preset, ScenarioConfig};

#[test]
fn reward_is_the_weighted_sum_of_its_components() {
    let mut cfg = Preset::V4v3.config();
    cfg.reward.alpha = 2.0;
    cfg.reward.beta = 0.25;
    cfg.reward.gamma = 0.5;
    let mut env = Env::new(cfg.clone(), 8).unwrap();
    let mut random = common::RandomActions::new(8);
    let mut actions = Vec::new();
    let mut total = 0.0f64;
    let mut saw_energy = false;
    while env.outcome().is_none() {
        random.fill(&mut actions, cfg.num_escorts);
        let r = env.step(&actions);
        let c = r.components;
        let expect = 2.0 * c.task + 0.25 * c.safe + 0.5 * c.energy;
        assert!((r.reward - expect).abs() < 1e-5);
        assert!(c.energy <= 0.0 && c.energy >= -1.0 && c.safe <= 0.0);
        saw_energy |= c.energy < 0.0;
        total += r.reward as f64;
    }
    assert!(saw_energy);
    let s = env.summary();
    assert!((s.episode_return as f64 - total).abs() < 1e-2);
}

#[test]
fn configs_round_trip_through_json_and_bad_ones_are_refused() {
    for p in Preset::ALL {
        let cfg = p.config();
        let json = serde_json::to_string(&cfg).unwrap();
        let back: ScenarioConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, cfg);
        assert_eq!(Preset::from_name(p.name()).unwrap(), p);
    }
    let mut bad = Preset::V4v3.config();
    bad.sensors.radar.detection_probability = 1.5;
    assert!(matches!(Env::new(bad, 0), Err(ConfigError::Invalid { .. })));
    let unknown = r#"{"name": "x", "bogus": 1}"#;
    assert!(serde_json::from_str::<ScenarioConfig>(unknown).is_err());
    assert_eq!(Preset::V4v3Noise.config().sensors.noise_multiplier, 3.0);
    assert!(Preset::from_name("9v9").is_err());
}

/// A learned-opponent stand-in: every attacker stops dead.
struct Anchored {
    calls: usize,
}

impl AttackerPolicy for Anchored {
    fn box_clone(&self) -> Box<dyn AttackerPolicy> {
        Box::new(Anchored { calls: self.calls })
    }
    fn reseed(&mut self, _seed: u64) {}
    fn reset(&mut self, _map: &Map, _num_attackers: usize, _seed: u64) {}
    fn act(&mut self, obs: &AttackerObservation, _map: &Map, out: &mut [Action]) {
        assert_eq!(out.len(), obs.attackers.len());
        self.calls += 1;
        out.fill(Action {
            thrust: -1.0,
            rudder: 0.0,
        });
    }
}

#[test]
fn a_policy_driven_opponent_is_obeyed() {
    let cfg = Preset::V4v3.config();
    let mut env = Env::new(cfg.clone(), 5).unwrap();
    env.set_attacker_policy(Box::new(Anchored { calls: 0 }));
    let start: Vec<_> = env
        .world()
        .attackers
        .iter()
        .map(|a| a.boat.position)
        .collect();
    let mut ctrl = Baseline::NoEscorts.build(&cfg, 5);
    let s = sim::run_episode(&mut env, ctrl.as_mut());
    // Anchored 2+ km out, nobody reaches weapon range: the HVU gets through.
    assert_eq!(s.outcome, Some(sim::Outcome::Success));
    assert_eq!(s.damage, 0.0);
    for (a, p0) in env.world().attackers.iter().zip(start) {
        // Only drift (current and noise) moves them.
        assert!(
            a.boat.position.distance(p0) < 0.1 * 1_500.0,
            "attacker moved under its own power"
        );
    }
    assert!(env.current_tactic().is_none());
}

#[test]
fn the_adaptive_opponent_switches_tactics_within_an_episode() {
    let mut cfg = Preset::V4v3.config();
    cfg.opponent = OpponentConfig::Adaptive(AdaptiveConfig::default());
    let (m, eps) = sim::evaluate(&cfg, 20, 3, |seed| Baseline::Scripted.build(&cfg, seed)).unwrap();
    let switched = eps.iter().filter(|e| e.tactic_switches > 0).count();
    assert!(switched >= 5, "only {switched} of 20 episodes switched");
    assert_eq!(m.episodes, 20);
}

#[test]
fn metrics_summary_serializes_with_intervals() {
    let cfg = Preset::V2v2.config();
    let (m, _) = sim::evaluate(&cfg, 10, 1, |seed| Baseline::Scripted.build(&cfg, seed)).unwrap();
    assert!(m.win_rate.lo <= m.win_rate.value && m.win_rate.value <= m.win_rate.hi);
    let json = serde_json::to_value(&m).unwrap();
    assert!(json["win_rate"]["hi"].is_number());
    assert!(json["double_team_rate"].is_object());
}
