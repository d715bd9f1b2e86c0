//! Per-swarm sessions: one live episode per swarm, holding the model state
//! (observation window, attention cache, adversary history) and, outside
//! it, the episode's [`SwarmGuard`] that validates each tick against the
//! episode so far.
//!
//! Rules, in one place:
//! - the first tick of a `(swarm_id, episode_id)` opens a session; a tick with
//!   a new `episode_id` for the same swarm ends the old episode and opens a new one;
//! - a session is pinned to the model version serving when it opened: every
//!   tick of the episode is validated, recorded and computed with that
//!   [`Loaded`], whatever is loaded meanwhile, so a swarm never mixes two
//!   versions within an episode and a version with another window or
//!   doctrine can load while episodes are live; the one exception is a
//!   version superseded for longer than `version_drain_s`
//!   ([`Loaded::overdue`]): its sessions move to the serving version at
//!   their next tick, model state restarting from an empty window, the
//!   guard (episode validation, safety monitor) kept;
//! - within an episode the tick number strictly increases and the escorts
//!   are the same ids in the same order as in the first tick;
//! - a session not ticked for `idle_timeout` is freed by the sweeper;
//! - at `max_sessions`, opening a session evicts the longest idle one.
//!
//! Each entry holds the episode's [`SwarmGuard`] (episode validation, safety
//! monitor, anomaly flag, defensive posture, hold anchors) and its
//! [`LastAnswer`], each behind a small lock of its own, outside the
//! session's async mutex: every valid tick reaches the monitor at once,
//! even one the model has no time for.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use domain::tactics::Tasking;
use domain::SwarmTick;
use policy::state::SwarmState;

use crate::canary::EpisodeTally;
use crate::defense::DefenseConfig;
use crate::error::ServiceError;
use crate::models::Loaded;
use crate::monitor::{AnomalyConfig, LastAnswer, MonitorConfig, SwarmGuard};
use wire::lock;

/// One swarm's live episode: what the inference worker needs.
#[derive(Debug)]
pub struct Session {
    /// The last tick recorded.
    pub last_tick: u64,
    /// The model-side state, shaped for the episode's version.
    pub state: SwarmState,
}

impl Session {
    fn new(model: &Loaded, escorts: usize) -> SessionRef {
        Arc::new(tokio::sync::Mutex::new(Self {
            last_tick: 0,
            state: SwarmState::new(&model.policy, escorts),
        }))
    }
}

/// A session shared between a call and the inference worker. An async
/// mutex: a call waiting for a session the worker is computing on yields
/// its runtime thread instead of blocking it; the worker takes it with
/// `blocking_lock`.
pub type SessionRef = Arc<tokio::sync::Mutex<Session>>;

/// A swarm episode's safety state, shared by its calls (held only briefly).
pub type GuardRef = Arc<Mutex<SwarmGuard>>;

/// A swarm episode's last answer.
pub type AnswerRef = Arc<Mutex<LastAnswer>>;

/// A table entry: the bookkeeping the table itself needs, kept outside the
/// session's lock so table operations never wait on a forward pass.
#[derive(Debug)]
struct Entry {
    episode_id: String,
    last_seen: Instant,
    /// The version the episode is pinned to.
    model: Arc<Loaded>,
    session: SessionRef,
    guard: GuardRef,
    answer: AnswerRef,
}

/// What `GetSwarm` reads of a live swarm.
#[derive(Debug, Clone)]
pub struct Status {
    /// The episode being served.
    pub episode_id: String,
    /// The version it is pinned to.
    pub version: String,
    /// Its safety state.
    pub guard: GuardRef,
    /// Its last answer.
    pub answer: AnswerRef,
}

/// The table of live sessions.
#[derive(Debug)]
pub struct Sessions {
    table: Mutex<HashMap<String, Entry>>,
    max_sessions: usize,
    drain: Duration,
    monitor: MonitorConfig,
    anomaly: AnomalyConfig,
    defense: DefenseConfig,
}

/// Why a session was freed without `EndEpisode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Eviction {
    /// Idle longer than the timeout.
    Idle,
    /// The session bound was reached and it was the longest idle.
    Bound,
}

/// An episode that ended: its version and how it was answered (what a
/// canary takes). Dropping it may free its version's weights, so it is
/// handed out of the table's lock.
#[derive(Debug)]
pub struct Ended {
    /// The version it was pinned to.
    pub model: Arc<Loaded>,
    /// Its answers.
    pub tally: EpisodeTally,
}

impl Ended {
    fn of(e: Entry) -> Self {
        let tally = std::mem::take(&mut lock(&e.answer).tally);
        Self {
            model: e.model,
            tally,
        }
    }
}

/// The session a tick belongs to, opened if new.
#[derive(Debug)]
pub struct Opened {
    /// The version the episode is pinned to: the one to compute with.
    pub model: Arc<Loaded>,
    /// The session.
    pub session: SessionRef,
    /// Its safety state.
    pub guard: GuardRef,
    /// Its last answer.
    pub answer: AnswerRef,
    /// Whether opening the session evicted another.
    pub evicted: Option<Eviction>,
    /// The overdue version the episode was just moved off (its drain bound
    /// passed), if it was.
    pub moved_from: Option<Arc<Loaded>>,
    /// The episodes opening this one ended: the swarm's previous one, or
    /// the one evicted at the bound.
    pub ended: Vec<Ended>,
}

/// What recording a tick gave.
#[derive(Debug, Clone)]
pub struct Recorded {
    /// The tick's sequence number within the episode (what the inference
    /// worker checks it is acting on).
    pub seq: u64,
    /// Ticks of context in the actor's window now.
    pub window_fill: usize,
}

impl Sessions {
    /// An empty table bounded to `max_sessions`; new episodes get a guard
    /// with these monitor, anomaly and defensive-posture settings; episodes
    /// on a version superseded for longer than `drain` move (zero: never).
    pub fn new(
        max_sessions: usize,
        drain: Duration,
        monitor: MonitorConfig,
        anomaly: AnomalyConfig,
        defense: DefenseConfig,
    ) -> Self {
        Self {
            table: Mutex::new(HashMap::new()),
            max_sessions,
            drain,
            monitor,
            anomaly,
            defense,
        }
    }

    /// The episode, safety state and last answer of `swarm_id`'s live session.
    pub fn status(&self, swarm_id: &str) -> Option<Status> {
        lock(&self.table).get(swarm_id).map(|e| Status {
            episode_id: e.episode_id.clone(),
            version: e.model.version.clone(),
            guard: e.guard.clone(),
            answer: e.answer.clone(),
        })
    }

    /// Live sessions.
    pub fn len(&self) -> usize {
        lock(&self.table).len()
    }

    /// True when no session is live.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Live sessions per version, by version name.
    pub fn per_version(&self) -> HashMap<String, usize> {
        let mut n = HashMap::new();
        for e in lock(&self.table).values() {
            *n.entry(e.model.version.clone()).or_default() += 1;
        }
        n
    }

    /// The session of `tick`'s episode, opened if new on the version
    /// `version_for_new` gives (ending the swarm's previous episode, or
    /// evicting the longest idle session at the bound); an episode on an
    /// overdue version moves to that version too (asked only then).
    pub fn open(&self, tick: &SwarmTick, version_for_new: impl FnOnce() -> Arc<Loaded>) -> Opened {
        let now = Instant::now();
        let mut table = lock(&self.table);
        if let Some(e) = table.get_mut(&tick.swarm_id) {
            if e.episode_id == tick.episode_id {
                e.last_seen = now;
                let mut moved_from = None;
                if e.model.overdue(self.drain) {
                    let to = version_for_new();
                    if !Arc::ptr_eq(&e.model, &to) {
                        e.session = Session::new(&to, tick.escorts.len());
                        lock(&e.answer).tally = EpisodeTally::default();
                        moved_from = Some(std::mem::replace(&mut e.model, to));
                    }
                }
                return Opened {
                    model: e.model.clone(),
                    session: e.session.clone(),
                    guard: e.guard.clone(),
                    answer: e.answer.clone(),
                    evicted: None,
                    moved_from,
                    ended: Vec::new(),
                };
            }
        }
        let mut ended = Vec::new();
        let mut evicted = None;
        if !table.contains_key(&tick.swarm_id) && table.len() >= self.max_sessions {
            let oldest = table
                .iter()
                .min_by_key(|(_, e)| e.last_seen)
                .map(|(k, _)| k.clone());
            if let Some(k) = oldest {
                ended.extend(table.remove(&k).map(Ended::of));
                evicted = Some(Eviction::Bound);
            }
        }
        let model = version_for_new();
        let session = Session::new(&model, tick.escorts.len());
        let guard = Arc::new(Mutex::new(SwarmGuard::new(
            &self.monitor,
            &self.anomaly,
            &self.defense,
            tick.escorts.iter().map(|e| e.escort_id).collect(),
        )));
        let answer = AnswerRef::default();
        let previous = table.insert(
            tick.swarm_id.clone(),
            Entry {
                episode_id: tick.episode_id.clone(),
                last_seen: now,
                model: model.clone(),
                session: session.clone(),
                guard: guard.clone(),
                answer: answer.clone(),
            },
        );
        drop(table);
        ended.extend(previous.map(Ended::of));
        Opened {
            model,
            session,
            guard,
            answer,
            evicted,
            moved_from: None,
            ended,
        }
    }

    /// Records `tick` (validated against its episode by the guard) in the
    /// session's model state, its tactical modality drawn under the fleet's
    /// `tasking` ([`SwarmState::set_tasking`]). Waits for the session at most until
    /// `deadline` (the worker may be computing on it); `Ok(None)` means the
    /// deadline passed first and nothing was recorded. A tick not after the
    /// last one recorded is refused with `Conflict`: only concurrent calls
    /// for one swarm, racing past each other, can cause it.
    pub async fn record(
        &self,
        tick: &SwarmTick,
        tasking: Tasking,
        session: &SessionRef,
        deadline: Instant,
    ) -> Result<Option<Recorded>, ServiceError> {
        let Ok(mut s) = tokio::time::timeout_at(deadline.into(), session.lock()).await else {
            return Ok(None);
        };
        if s.state.ticks() > 0 && tick.tick <= s.last_tick {
            return Err(ServiceError::Conflict(format!(
                "tick {} arrived after tick {} of the same episode was recorded: one \
                 swarm's calls must not overlap",
                tick.tick, s.last_tick
            )));
        }
        s.state.set_tasking(tasking);
        s.state.observe(tick)?;
        s.last_tick = tick.tick;
        let seq = s.state.ticks();
        let window_fill = s.state.window_fill();
        Ok(Some(Recorded { seq, window_fill }))
    }

    /// Ends `episode_id` of `swarm_id`; returns the ticks it served and the
    /// ended episode, or `None` when that episode has no session.
    pub async fn end(&self, swarm_id: &str, episode_id: &str) -> Option<(u64, Ended)> {
        let removed = {
            let mut table = lock(&self.table);
            let matches = table
                .get(swarm_id)
                .is_some_and(|e| e.episode_id == episode_id);
            if !matches {
                return None;
            }
            table.remove(swarm_id)
        }?;
        let ticks = removed.session.lock().await.state.ticks();
        Some((ticks, Ended::of(removed)))
    }

    /// Frees every session idle for longer than `timeout`; returns them.
    pub fn sweep(&self, timeout: Duration) -> Vec<Ended> {
        let now = Instant::now();
        let mut table = lock(&self.table);
        let idle: Vec<String> = table
            .iter()
            .filter(|(_, e)| now.duration_since(e.last_seen) >= timeout)
            .map(|(k, _)| k.clone())
            .collect();
        let freed: Vec<Entry> = idle.iter().filter_map(|k| table.remove(k)).collect();
        drop(table);
        freed.into_iter().map(Ended::of).collect()
    }
}
