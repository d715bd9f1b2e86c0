//! Helpers shared by the behaviour tests: scenario variety and seeded action sources.

#![allow(dead_code)]

use domain::Action;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use sim::opponents::{AdaptiveConfig, OpponentConfig, Tactic};
use sim::{LayoutConfig, NamedLayout, Preset, ScenarioConfig};

/// A spread of scenarios: every preset, every opponent kind, named and procedural layouts.
pub fn scenario_for(seed: u64) -> ScenarioConfig {
    let mut cfg = Preset::ALL[(seed % 5) as usize].config();
    let k = (seed / 5) % 7;
    cfg.opponent = match k {
        0..=4 => OpponentConfig::Rule(Tactic::ALL[k as usize]),
        5 => OpponentConfig::Adaptive(AdaptiveConfig::default()),
        _ => OpponentConfig::RandomRule,
    };
    if seed % 3 == 1 {
        cfg.layout = LayoutConfig::Named(
            [NamedLayout::Archipelago, NamedLayout::Strait][(seed % 2) as usize],
        );
    }
    cfg
}

/// Uniform random actions from a seeded stream.
pub struct RandomActions(StdRng);

impl RandomActions {
    pub fn new(seed: u64) -> Self {
        RandomActions(StdRng::seed_from_u64(seed))
    }
    pub fn fill(&mut self, out: &mut Vec<Action>, n: usize) {
        out.clear();
        for _ in 0..n {
            out.push(Action {
                thrust: self.0.random_range(-1.0..=1.0),
                rudder: self.0.random_range(-1.0..=1.0),
            });
        }
    }
}
