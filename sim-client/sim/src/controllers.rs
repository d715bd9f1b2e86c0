//! Escort controllers that need no model: the scripted baseline a fleet would
//! run instead of learning ([`ScriptedEscort`]: formation around the HVU,
//! threat assignment, lead-pursuit intercept and a double-team rule when escorts
//! outnumber threats), a random controller and a do-nothing baseline. Each acts
//! only on the `domain::SwarmTick` (the policy's own information) plus static
//! platform knowledge (its boats' speed and turn limits, the intercept radius).

use domain::tactics::{Doctrine, DoctrineController, Platform};
use domain::{Action, SwarmTick};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::config::ScenarioConfig;

/// Anything that turns one swarm observation into one action per escort.
pub trait EscortController {
    /// Writes one action per escort of `obs`, in the order of `obs.escorts`, into `out`.
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>);

    /// One action per escort, in the order of `obs.escorts`.
    fn act(&mut self, obs: &SwarmTick) -> Vec<Action> {
        let mut out = Vec::with_capacity(obs.escorts.len());
        self.act_into(obs, &mut out);
        out
    }
}

/// The baseline controllers, by name (what `eval --controller` selects).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Baseline {
    /// [`ScriptedEscort`] with the default doctrine.
    Scripted,
    /// [`ScriptedEscort`] with the tuned doctrine ([`Doctrine::tuned`]).
    ScriptedTuned,
    /// [`RandomEscort`].
    Random,
    /// [`HoldStill`]: the "no escorts" baseline.
    NoEscorts,
    /// [`ScriptedEscort`] with the tuned doctrine steering clear of charted
    /// obstacles ([`Doctrine::tuned_charted`]; the scenario's
    /// `sensors.chart` gives the chart).
    ScriptedTunedChart,
}

impl Baseline {
    /// All baselines.
    pub const ALL: [Baseline; 5] = [
        Baseline::NoEscorts,
        Baseline::Random,
        Baseline::Scripted,
        Baseline::ScriptedTuned,
        Baseline::ScriptedTunedChart,
    ];

    /// Short name.
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Scripted => "scripted",
            Baseline::ScriptedTuned => "scripted-tuned",
            Baseline::Random => "random",
            Baseline::NoEscorts => "no-escorts",
            Baseline::ScriptedTunedChart => "scripted-tuned-chart",
        }
    }

    /// Builds the controller for a scenario (`seed` drives the random one).
    pub fn build(self, cfg: &ScenarioConfig, seed: u64) -> Box<dyn EscortController + Send> {
        match self {
            Baseline::Scripted => Box::new(ScriptedEscort::new(cfg)),
            Baseline::ScriptedTuned => {
                Box::new(ScriptedEscort::with_doctrine(cfg, Doctrine::tuned()))
            }
            Baseline::ScriptedTunedChart => Box::new(ScriptedEscort::with_doctrine(
                cfg,
                Doctrine::tuned_charted(),
            )),
            Baseline::Random => Box::new(RandomEscort::new(seed)),
            Baseline::NoEscorts => Box::new(HoldStill),
        }
    }
}

/// Uniform random thrust and rudder in `[-1, 1]`, independently every tick.
#[derive(Debug, Clone)]
pub struct RandomEscort {
    rng: StdRng,
}

impl RandomEscort {
    /// A random controller drawing from `seed`.
    pub fn new(seed: u64) -> RandomEscort {
        RandomEscort {
            rng: StdRng::seed_from_u64(seed),
        }
    }
}

impl EscortController for RandomEscort {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        out.clear();
        for _ in &obs.escorts {
            out.push(Action {
                thrust: self.rng.random_range(-1.0..=1.0),
                rudder: self.rng.random_range(-1.0..=1.0),
            });
        }
    }
}

/// The "no escorts" baseline: every escort brakes to a stop where it starts and
/// stays there (full astern, rudder amidships). The escorts stay in the world
/// (so the observation and the scenario are the 4v3 ones) but defend nothing;
/// an attacker only gets neutralized if it happens to loiter next to one.
#[derive(Debug, Clone, Copy, Default)]
pub struct HoldStill;

impl EscortController for HoldStill {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        out.clear();
        out.extend(obs.escorts.iter().map(|_| Action {
            thrust: -1.0,
            rudder: 0.0,
        }));
    }
}

/// The scripted escort: the doctrine's tactical picture
/// ([`domain::tactics::picture`]), steered by the boat's steering law.
///
/// Each tick: threats (the fused attacker picture) within the engage radius
/// of the HVU are ranked by distance to it; each gets the closest free escort
/// (with a bias toward the escort that already pursued it); while escorts
/// outnumber threats, the closest threats get a second escort that closes
/// from the side opposite the first (the double team). Pursuers steer by
/// rendezvous guidance; the rest hold screen stations between the HVU and the
/// threat axis, taken in the order of their bearing around the HVU. The
/// picture is order-equivariant: reordering the escorts reorders the actions.
#[derive(Debug, Clone)]
pub struct ScriptedEscort(DoctrineController);

impl ScriptedEscort {
    /// The scripted escort with default doctrine for a scenario's platforms.
    pub fn new(scenario: &ScenarioConfig) -> ScriptedEscort {
        ScriptedEscort::with_doctrine(scenario, Doctrine::default())
    }

    /// The scripted escort with explicit doctrine.
    pub fn with_doctrine(scenario: &ScenarioConfig, doctrine: Doctrine) -> ScriptedEscort {
        ScriptedEscort(DoctrineController::new(
            doctrine,
            platform(scenario),
            scenario.escort.helm(scenario.dt_s),
        ))
    }

    /// The doctrine it follows.
    pub fn doctrine(&self) -> &Doctrine {
        self.0.doctrine()
    }

    /// Its doctrine controller (a planner sets its tasking through this).
    pub fn controller_mut(&mut self) -> &mut DoctrineController {
        &mut self.0
    }

    /// Its doctrine controller.
    pub fn controller(&self) -> &DoctrineController {
        &self.0
    }
}

/// What the doctrine knows of a scenario's escorts.
pub fn platform(scenario: &ScenarioConfig) -> Platform {
    Platform {
        max_speed_mps: scenario.escort.max_speed_mps,
        intercept_radius_m: scenario.engagement.intercept_radius_m,
    }
}

impl EscortController for ScriptedEscort {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        self.0.act_into(obs, out);
    }
}
