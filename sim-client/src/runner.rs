//! Who drives the escorts ([`Driver`]: a scripted/random/no-escort baseline
//! in-process, or the policy service over gRPC, its tasking decided by the
//! planner on board when there is one) and the loop that runs one
//! episode with it ([`run_episode`]), telling an [`Observer`] (the MCAP
//! recorder, or nothing) every observation, action and transition, and
//! tallying what the service answered ([`ServiceTally`]).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use domain::Action;
use sim::planner::OnBoard;
use sim::{Baseline, Env, EpisodeSummary, EscortController, StepResult};

use crate::client::PolicyClient;
use crate::convert::EpisodeInfo;
use proto::policy::v1 as pb;
use wire::convert;

/// Which controller an `eval`/`record` run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControllerKind {
    /// An in-process baseline.
    Baseline(Baseline),
    /// The learned policy, served over gRPC.
    Policy,
}

impl ControllerKind {
    /// Label for reports and recordings.
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Baseline(b) => b.name(),
            ControllerKind::Policy => "policy",
        }
    }
}

/// Drives one swarm's escorts, one tick at a time.
pub enum Driver {
    /// An in-process baseline controller.
    Local {
        /// The controller (rebuilt per episode, as `sim::evaluate` does).
        ctrl: Box<dyn EscortController + Send>,
        /// Its name (reported as the "model version").
        name: &'static str,
    },
    /// The policy service; every `Act` asks for the policy's attention
    /// when `attention` is set, and carries the tasking of the planner on
    /// board when there is one.
    Remote {
        /// The client.
        client: PolicyClient,
        /// What each call asks of the policy's attention.
        attention: Option<pb::AttentionRequest>,
        /// The fleet's planner for this episode ([`sim::planner::OnBoard`]):
        /// every tick's `Act` sends the tasking it has in force.
        planner: Option<Box<OnBoard>>,
    },
}

/// An `Act` that produced no usable answer.
#[derive(Debug, thiserror::Error)]
pub enum ActError {
    /// The call failed with this status.
    #[error("act failed: {0}")]
    Status(#[from] tonic::Status),
    /// The answer could not be applied.
    #[error(transparent)]
    BadResponse(#[from] convert::BadResponse),
}

impl ActError {
    /// A label to count errors by: the gRPC code name, or `BAD_RESPONSE`.
    pub fn label(&self) -> String {
        match self {
            ActError::Status(s) => format!("{:?}", s.code()),
            ActError::BadResponse(_) => "BadResponse".to_string(),
        }
    }
}

impl Driver {
    /// The driver for `kind`: a fresh baseline for the episode of `seed`, or
    /// a clone of `client` (which must then be given).
    pub fn new(
        kind: ControllerKind,
        cfg: &sim::ScenarioConfig,
        seed: u64,
        client: Option<&PolicyClient>,
    ) -> anyhow::Result<Driver> {
        Ok(match kind {
            ControllerKind::Baseline(b) => Driver::Local {
                ctrl: b.build(cfg, seed),
                name: b.name(),
            },
            ControllerKind::Policy => Driver::Remote {
                client: client
                    .ok_or_else(|| anyhow::anyhow!("the policy controller needs a server"))?
                    .clone(),
                attention: None,
                planner: None,
            },
        })
    }

    /// The same driver with the planner on board deciding the escorts'
    /// tasking (a local controller follows its own doctrine: refused).
    pub fn planning(mut self, planner: OnBoard) -> anyhow::Result<Driver> {
        match &mut self {
            Driver::Remote { planner: p, .. } => *p = Some(Box::new(planner)),
            Driver::Local { name, .. } => anyhow::bail!(
                "the planner on board sends its tasking with each Act to the policy \
                 service; the in-process {name} controller cannot follow it"
            ),
        }
        Ok(self)
    }

    /// The planner on board, if this driver has one.
    pub fn planner(&self) -> Option<&OnBoard> {
        match self {
            Driver::Remote { planner, .. } => planner.as_deref(),
            Driver::Local { .. } => None,
        }
    }

    /// The tasking this tick's `Act` carries: the planner's in force at the
    /// current tick of `env` (deciding first when a decision is due, on
    /// this thread: a decision rolls the simulator for about 0.2 s of one
    /// core, so it runs where blocking is allowed), or none.
    pub fn tasking(&mut self, env: &Env) -> Option<pb::Tasking> {
        let Driver::Remote {
            planner: Some(p), ..
        } = self
        else {
            return None;
        };
        let mut decide = || p.tasking(env).clone();
        let t = match tokio::runtime::Handle::current().runtime_flavor() {
            tokio::runtime::RuntimeFlavor::CurrentThread => decide(),
            _ => tokio::task::block_in_place(decide),
        };
        convert::tasking_to_proto(&t)
    }

    /// The same driver, asking for the policy's attention with every `Act`
    /// (a local controller has none to give: unchanged).
    pub fn asking_attention(mut self, request: Option<pb::AttentionRequest>) -> Driver {
        if let Driver::Remote { attention, .. } = &mut self {
            *attention = request;
        }
        self
    }

    /// The answer to one tick, with the actions in escort order.
    pub async fn decide(
        &mut self,
        req: pb::ActRequest,
        tick: &domain::SwarmTick,
    ) -> Result<(pb::ActResponse, Vec<Action>), ActError> {
        match self {
            Driver::Local { ctrl, name } => {
                let t0 = Instant::now();
                let actions = ctrl.act(tick);
                let us = t0.elapsed().as_micros().min(u32::MAX as u128) as u32;
                let resp = convert::local_response(tick, &req.swarm_id, &actions, name, us);
                Ok((resp, actions))
            }
            Driver::Remote {
                client, attention, ..
            } => {
                let mut req = req;
                req.attention = *attention;
                let resp = client.act(req).await?;
                let actions = convert::actions_from_response(&resp, tick)?;
                Ok((resp, actions))
            }
        }
    }

    /// Frees the episode's server session, reporting how it ended (no-op
    /// for a local controller).
    pub async fn end_episode(
        &mut self,
        swarm_id: &str,
        episode_id: &str,
        outcome: Option<sim::Outcome>,
    ) -> Result<(), ActError> {
        if let Driver::Remote { client: c, .. } = self {
            c.end_episode(swarm_id, episode_id, crate::convert::end_outcome(outcome))
                .await?;
        }
        Ok(())
    }
}

/// What the controller answered over a run: model versions, modes, errors,
/// client-side `Act` latency.
#[derive(Debug, Clone)]
pub struct ServiceTally {
    /// Answers per model version.
    pub versions: BTreeMap<String, u64>,
    /// Answers per mode label (`NORMAL`, `FALLBACK`, ...).
    pub modes: BTreeMap<String, u64>,
    /// Failed ticks per error label (gRPC code, or `BadResponse`).
    pub errors: BTreeMap<String, u64>,
    /// Answers with no model version.
    pub missing_version: u64,
    /// Round-trip latency of each answered tick, µs.
    pub latency_us: hdrhistogram::Histogram<u64>,
}

impl Default for ServiceTally {
    fn default() -> Self {
        ServiceTally {
            versions: BTreeMap::new(),
            modes: BTreeMap::new(),
            errors: BTreeMap::new(),
            missing_version: 0,
            latency_us: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000, 3)
                .expect("valid histogram bounds"),
        }
    }
}

impl ServiceTally {
    /// Counts one answer.
    pub fn answer(&mut self, resp: &pb::ActResponse, latency: Duration) {
        if resp.model_version.is_empty() {
            self.missing_version += 1;
        } else if let Some(n) = self.versions.get_mut(&resp.model_version) {
            *n += 1;
        } else {
            self.versions.insert(resp.model_version.clone(), 1);
        }
        *self
            .modes
            .entry(convert::mode_label(resp.mode))
            .or_default() += 1;
        self.latency_us
            .saturating_record(latency.as_micros().max(1) as u64);
    }

    /// Counts one failed tick.
    pub fn error(&mut self, e: &ActError) {
        *self.errors.entry(e.label()).or_default() += 1;
    }

    /// Answers in FALLBACK mode.
    pub fn fallbacks(&self) -> u64 {
        self.modes.get("FALLBACK").copied().unwrap_or(0)
    }

    /// Adds another tally into this one.
    pub fn merge(&mut self, other: &ServiceTally) {
        for (k, v) in &other.versions {
            *self.versions.entry(k.clone()).or_default() += v;
        }
        for (k, v) in &other.modes {
            *self.modes.entry(k.clone()).or_default() += v;
        }
        for (k, v) in &other.errors {
            *self.errors.entry(k.clone()).or_default() += v;
        }
        self.missing_version += other.missing_version;
        self.latency_us
            .add(&other.latency_us)
            .expect("same histogram bounds");
    }
}

/// Watches an episode as it runs (the MCAP recorder implements this).
pub trait Observer {
    /// The episode was reset; `env` shows its first state.
    fn start(&mut self, env: &Env, info: &EpisodeInfo) -> anyhow::Result<()>;
    /// The observation of the current tick (also called once after the last step).
    fn observation(&mut self, env: &Env, req: &pb::ActRequest) -> anyhow::Result<()>;
    /// The action taken on it (what was applied: on an error, the hold action).
    fn action(&mut self, env: &Env, resp: &pb::ActResponse) -> anyhow::Result<()>;
    /// The step answering the observation of `tick` has been taken; `env` shows its result.
    fn step(&mut self, env: &Env, tick: u64, r: &StepResult, truncated: bool)
        -> anyhow::Result<()>;
    /// The episode is over.
    fn end(&mut self, env: &Env, done: &Finished) -> anyhow::Result<()>;
}

/// Watches nothing.
pub struct NoObserver;

impl Observer for NoObserver {
    fn start(&mut self, _: &Env, _: &EpisodeInfo) -> anyhow::Result<()> {
        Ok(())
    }
    fn observation(&mut self, _: &Env, _: &pb::ActRequest) -> anyhow::Result<()> {
        Ok(())
    }
    fn action(&mut self, _: &Env, _: &pb::ActResponse) -> anyhow::Result<()> {
        Ok(())
    }
    fn step(&mut self, _: &Env, _: u64, _: &StepResult, _: bool) -> anyhow::Result<()> {
        Ok(())
    }
    fn end(&mut self, _: &Env, _: &Finished) -> anyhow::Result<()> {
        Ok(())
    }
}

/// One finished episode.
#[derive(Debug, Clone)]
pub struct Finished {
    /// Its identity.
    pub info: EpisodeInfo,
    /// The simulator's summary (`outcome` is `None` when truncated).
    pub summary: EpisodeSummary,
    /// Stopped at the tick limit before a terminal state.
    pub truncated: bool,
    /// What the controller answered.
    pub tally: ServiceTally,
}

impl Finished {
    /// Model versions in this episode's answers.
    pub fn model_versions(&self) -> Vec<String> {
        self.tally.versions.keys().cloned().collect()
    }
}

/// Runs `env`'s current episode (already reset to `info.seed`) to its end,
/// or to `max_ticks` ticks, under `driver`. A tick whose `Act` fails is
/// counted and answered with the hold action (thrust and rudder 0), so a
/// flaky service shows up in the tally rather than ending the run.
pub async fn run_episode<O: Observer + ?Sized>(
    env: &mut Env,
    driver: &mut Driver,
    info: EpisodeInfo,
    max_ticks: Option<u64>,
    observer: &mut O,
) -> anyhow::Result<Finished> {
    let mut tally = ServiceTally::default();
    observer.start(env, &info)?;
    let n = env.config().num_escorts;
    let mut truncated = false;
    loop {
        let mut req = convert::act_request(env.observation(), &info.swarm_id, &info.episode_id);
        req.tasking = driver.tasking(env);
        observer.observation(env, &req)?;
        let tick = env.observation();
        let t0 = Instant::now();
        let (resp, actions) = match driver.decide(req, tick).await {
            Ok((resp, actions)) => {
                tally.answer(&resp, t0.elapsed());
                (resp, actions)
            }
            Err(e) => {
                tally.error(&e);
                let hold = vec![Action::default(); n];
                let mut resp = convert::local_response(tick, &info.swarm_id, &hold, "", 0);
                resp.mode = proto::policy::v1::SwarmMode::Unspecified as i32;
                (resp, hold)
            }
        };
        observer.action(env, &resp)?;
        let t = env.world().tick;
        let r = env.step(&actions);
        if !r.done && max_ticks.is_some_and(|m| env.world().tick >= m) {
            truncated = true;
        }
        observer.step(env, t, &r, truncated)?;
        if r.done || truncated {
            break;
        }
    }
    // The terminal observation, so that every transition has its next state.
    let last = convert::act_request(env.observation(), &info.swarm_id, &info.episode_id);
    observer.observation(env, &last)?;
    if let Err(e) = driver
        .end_episode(&info.swarm_id, &info.episode_id, env.summary().outcome)
        .await
    {
        tally.error(&e);
    }
    let done = Finished {
        summary: env.summary(),
        info,
        truncated,
        tally,
    };
    observer.end(env, &done)?;
    Ok(done)
}
