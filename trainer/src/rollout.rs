//! In-process episodes of the simulator, many at once: a [`Fleet`] of slots,
//! each one episode driven by the learned policy or by a baseline. Every
//! tick, all policy-driven slots act in one batched forward
//! ([`Policy::act_batch`], the service's own code path), so training
//! rollouts and evaluation see exactly what the service would answer.
//!
//! A slot's escorts are driven by the policy or by any escort controller
//! ([`Escorts`]: a baseline, the teacher, later the planner). A slot can
//! record its episode for the replay buffer: the encoding's features of
//! every tick, the actions taken and the team rewards, and for a policy
//! episode optionally a labeller's answer to each of its observations
//! (DAgger labels: the expert queried on the states the learner reaches,
//! which plain cloning never shows it). The run's labeller is the teacher,
//! the scripted escort following the policy's own doctrine
//! (`ModelConfig::tactics`), the doctrine its tactical modality encodes.

use std::sync::Arc;

use domain::Action;
use policy::encoding::TickEncoder;
use policy::state::{ActionMode, SwarmState};
use policy::Policy;
use rand::rngs::StdRng;
use sim::Opponent;
use sim::{
    Baseline, Env, EpisodeSummary, EscortController, ScenarioConfig, ScenarioMix, ScriptedEscort,
};

use crate::replay::{Source, StoredEpisode};

/// An escort controller for rollouts, built afresh for each episode: a
/// doctrine, a baseline, the teacher, later the planner. Anything that is a
/// [`sim::EscortController`] can drive a slot's escorts through one, or
/// label a policy episode's ticks ([`EpisodeSpec::labeller`]).
pub trait Escorts: Send + Sync + std::fmt::Debug {
    /// Its name (in `episodes.csv` and the evaluation tables).
    fn name(&self) -> &str;

    /// The controller of one episode of `scenario` seeded `seed`, in a run
    /// whose policy is `policy`.
    fn build(
        &self,
        policy: &Policy,
        scenario: &ScenarioConfig,
        seed: u64,
    ) -> Box<dyn EscortController + Send>;
}

impl Escorts for Baseline {
    fn name(&self) -> &str {
        Baseline::name(*self)
    }

    fn build(
        &self,
        _policy: &Policy,
        scenario: &ScenarioConfig,
        seed: u64,
    ) -> Box<dyn EscortController + Send> {
        Baseline::build(*self, scenario, seed)
    }
}

/// The teacher: the scripted escort with the policy's own doctrine
/// ([`teacher`]), whose episodes are the demonstrations a run clones and
/// whose answers are its DAgger labels.
#[derive(Debug, Clone, Copy)]
pub struct Teacher;

impl Teacher {
    /// The teacher as a labeller ([`EpisodeSpec::labeller`]).
    pub fn labeller() -> Arc<dyn Escorts> {
        Arc::new(Teacher)
    }
}

impl Escorts for Teacher {
    fn name(&self) -> &str {
        "teacher"
    }

    fn build(
        &self,
        policy: &Policy,
        scenario: &ScenarioConfig,
        _seed: u64,
    ) -> Box<dyn EscortController + Send> {
        teacher(policy, scenario)
    }
}

/// Who drives a slot's escorts.
#[derive(Debug, Clone)]
pub enum Controller {
    /// The policy being trained or evaluated, all its swarms in one
    /// batched forward.
    Policy,
    /// An escort controller of its own ([`Escorts`]); its episodes are
    /// demonstrations in the replay.
    Escorts(Arc<dyn Escorts>),
}

impl Controller {
    /// The teacher ([`Teacher`]).
    pub fn teacher() -> Self {
        Controller::Escorts(Arc::new(Teacher))
    }

    /// An in-process baseline (scripted, random, none).
    pub fn baseline(b: Baseline) -> Self {
        Controller::Escorts(Arc::new(b))
    }

    /// Whether the policy drives.
    pub fn is_policy(&self) -> bool {
        matches!(self, Controller::Policy)
    }

    /// Its name in tables: `policy`, or the controller's own.
    pub fn name(&self) -> &str {
        match self {
            Controller::Policy => "policy",
            Controller::Escorts(e) => e.name(),
        }
    }
}

/// Two controllers are the same when their names are.
impl PartialEq for Controller {
    fn eq(&self, other: &Self) -> bool {
        self.name() == other.name()
    }
}

/// The teacher of `policy` on a scenario: the scripted escort following the
/// doctrine the policy's tactical modality encodes.
pub fn teacher(policy: &Policy, cfg: &ScenarioConfig) -> Box<dyn EscortController + Send> {
    Box::new(ScriptedEscort::with_doctrine(
        cfg,
        policy.config().tactics.doctrine,
    ))
}

/// One episode to run.
#[derive(Debug, Clone)]
pub struct EpisodeSpec {
    /// The attackers.
    pub opponent: Opponent,
    /// The episode seed.
    pub seed: u64,
    /// Who drives the escorts.
    pub controller: Controller,
    /// Keep the episode for the replay buffer.
    pub record: bool,
    /// With `record`, and for a policy episode: the controller asked at
    /// every tick (the teacher, for DAgger), its actions recorded as the
    /// episode's labels.
    pub labeller: Option<Arc<dyn Escorts>>,
}

/// An episode that ended.
#[derive(Debug)]
pub struct Finished {
    /// What was run.
    pub spec: EpisodeSpec,
    /// The simulator's summary (outcome, damage, ...).
    pub summary: EpisodeSummary,
    /// The recorded episode, if asked for.
    pub stored: Option<StoredEpisode>,
}

struct Recorder {
    ticks: Vec<policy::encoding::TickFeatures>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    encoder: TickEncoder,
    /// The labeller asked at every tick, and its answers.
    labeller: Option<(Box<dyn EscortController + Send>, Vec<f32>)>,
}

impl Recorder {
    fn observe(&mut self, tick: &domain::SwarmTick) {
        self.ticks.push(self.encoder.encode(tick));
    }
}

struct Slot {
    spec: EpisodeSpec,
    env: Env,
    baseline: Option<Box<dyn EscortController + Send>>,
    state: Option<SwarmState>,
    recorder: Option<Recorder>,
    actions: Vec<Action>,
}

/// How a fleet's policy slots explore when it is stepped with a generator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Exploration {
    /// Draws from the policy head's own distribution.
    Policy,
    /// The deterministic action plus this fixed Gaussian noise before the
    /// squash (MADDPG), not draws from the head's own deviations.
    Noise(f32),
    /// Epsilon-greedy (QMIX): a uniform action with this probability.
    Epsilon(f32),
}

/// Episodes in flight, stepped together.
pub struct Fleet {
    scenarios: ScenarioMix,
    slots: Vec<Option<Slot>>,
    env_steps: u64,
    exploration: Exploration,
}

impl Fleet {
    /// `capacity` slots of `scenario` (each episode against its spec's opponent).
    pub fn new(scenario: &ScenarioConfig, capacity: usize) -> Self {
        Self::over(ScenarioMix::one(scenario.clone()), capacity)
    }

    /// `capacity` slots, each episode in the scenario of `scenarios` its
    /// seed draws ([`ScenarioMix::pick`]).
    pub fn over(scenarios: ScenarioMix, capacity: usize) -> Self {
        Self {
            scenarios,
            slots: (0..capacity).map(|_| None).collect(),
            env_steps: 0,
            exploration: Exploration::Policy,
        }
    }

    /// How the policy explores from the next step on (the policy's own
    /// sampling until set).
    pub fn set_exploration(&mut self, exploration: Exploration) {
        self.exploration = exploration;
    }

    /// Slots with no episode.
    pub fn free(&self) -> usize {
        self.slots.iter().filter(|s| s.is_none()).count()
    }

    /// Episodes in flight.
    pub fn running(&self) -> usize {
        self.slots.len() - self.free()
    }

    /// Environment steps (one swarm tick each) taken so far.
    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }

    /// Starts `spec` in a free slot.
    pub fn start(&mut self, spec: EpisodeSpec, policy: &Policy) -> anyhow::Result<()> {
        let i = self
            .slots
            .iter()
            .position(Option::is_none)
            .ok_or_else(|| anyhow::anyhow!("no free slot"))?;
        let mut cfg = self.scenarios.pick(spec.seed).clone();
        cfg.opponent = spec.opponent.config;
        let env = Env::new(cfg.clone(), spec.seed)?;
        let escorts = cfg.num_escorts;
        let (baseline, state) = match &spec.controller {
            Controller::Policy => (None, Some(SwarmState::new(policy, escorts))),
            Controller::Escorts(e) => (Some(e.build(policy, &cfg, spec.seed)), None),
        };
        let labeller = spec
            .labeller
            .as_ref()
            .filter(|_| spec.controller.is_policy());
        let mut recorder = spec.record.then(|| Recorder {
            ticks: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            encoder: TickEncoder::new(&policy.config().tactics),
            labeller: labeller.map(|l| (l.build(policy, &cfg, spec.seed), Vec::new())),
        });
        if let Some(r) = recorder.as_mut() {
            r.observe(env.observation());
        }
        self.slots[i] = Some(Slot {
            spec,
            env,
            baseline,
            state,
            recorder,
            actions: Vec::with_capacity(escorts),
        });
        Ok(())
    }

    /// Advances every running episode by one tick: policy slots act in one
    /// batched forward (sampled with `rng`, or deterministic without),
    /// baselines act on their own. Returns the episodes that ended (their
    /// slots are free again).
    pub fn step(
        &mut self,
        policy: &Policy,
        rng: Option<&mut StdRng>,
    ) -> anyhow::Result<Vec<Finished>> {
        // The policy's swarms, in slot order.
        let mut idx = Vec::new();
        let mut states: Vec<&mut SwarmState> = Vec::new();
        for (i, slot) in self.slots.iter_mut().enumerate() {
            if let Some(s) = slot.as_mut() {
                if let Some(state) = s.state.as_mut() {
                    state.observe(s.env.observation())?;
                    idx.push(i);
                    states.push(state);
                }
            }
        }
        let answers = if states.is_empty() {
            Vec::new()
        } else {
            let mode = match (rng, self.exploration) {
                (Some(r), Exploration::Noise(noise)) => ActionMode::Noisy(r, noise),
                (Some(r), Exploration::Epsilon(epsilon)) => ActionMode::EpsilonGreedy(r, epsilon),
                (Some(r), Exploration::Policy) => ActionMode::Sampled(r),
                (None, _) => ActionMode::Deterministic,
            };
            policy.act_batch(&mut states, mode)?
        };
        for (i, a) in idx.into_iter().zip(answers) {
            if let Some(s) = self.slots[i].as_mut() {
                s.actions = a;
            }
        }

        let mut finished = Vec::new();
        for slot in &mut self.slots {
            let Some(s) = slot.as_mut() else { continue };
            if let Some(b) = s.baseline.as_mut() {
                b.act_into(s.env.observation(), &mut s.actions);
            }
            if let Some((labeller, labels)) = s.recorder.as_mut().and_then(|r| r.labeller.as_mut())
            {
                let mut answer = Vec::with_capacity(s.actions.len());
                labeller.act_into(s.env.observation(), &mut answer);
                labels.extend(answer.iter().flat_map(|a| [a.thrust, a.rudder]));
            }
            let result = s.env.step(&s.actions);
            self.env_steps += 1;
            if let Some(r) = s.recorder.as_mut() {
                r.actions
                    .extend(s.actions.iter().flat_map(|a| [a.thrust, a.rudder]));
                r.rewards.push(result.reward);
                r.observe(s.env.observation());
            }
            if result.done {
                let s = slot.take().expect("checked above");
                let escorts = s.env.config().num_escorts;
                let source = match s.spec.controller {
                    Controller::Policy => Source::Policy,
                    Controller::Escorts(_) => Source::Demonstration,
                };
                finished.push(Finished {
                    summary: s.env.summary(),
                    stored: s.recorder.map(|r| StoredEpisode {
                        ticks: r.ticks,
                        actions: r.actions,
                        rewards: r.rewards,
                        terminal: true,
                        source,
                        escorts,
                        labels: r.labeller.map(|(_, labels)| labels),
                    }),
                    spec: s.spec,
                });
            }
        }
        Ok(finished)
    }

    /// Runs `specs` to completion, `self`'s capacity at a time, calling
    /// `done` with each episode as it ends. Deterministic policy actions.
    pub fn run_all(
        &mut self,
        specs: Vec<EpisodeSpec>,
        policy: &Policy,
        mut done: impl FnMut(Finished),
    ) -> anyhow::Result<()> {
        let mut queue = specs.into_iter();
        loop {
            while self.free() > 0 {
                match queue.next() {
                    Some(spec) => self.start(spec, policy)?,
                    None => break,
                }
            }
            if self.running() == 0 {
                return Ok(());
            }
            for f in self.step(policy, None)? {
                done(f);
            }
        }
    }
}
