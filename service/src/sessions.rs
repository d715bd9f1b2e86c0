//! Per-swarm sessions: one live episode per swarm, holding the model state
//! (observation window, attention cache, adversary history) and the
//! bookkeeping that validates each tick against the episode so far.
//!
//! Rules, in one place:
//! - the first tick of a `(swarm_id, episode_id)` opens a session; a tick with
//!   a new `episode_id` for the same swarm ends the old episode and opens a new one;
//! - within an episode the tick number strictly increases and the escorts
//!   are the same ids in the same order as in the first tick;
//! - a session not ticked for `idle_timeout` is freed by the sweeper;
//! - at `max_sessions`, opening a session evicts the longest idle one.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use domain::SwarmTick;
use policy::state::SwarmState;
use policy::Policy;

use crate::error::ServiceError;

/// One swarm's live episode.
#[derive(Debug)]
pub struct Session {
    /// The episode.
    pub episode_id: String,
    /// Escort ids in the order of the first tick.
    pub escort_ids: Vec<u32>,
    /// The last tick accepted.
    pub last_tick: u64,
    /// The model-side state.
    pub state: SwarmState,
    /// When the last tick arrived.
    pub last_seen: Instant,
}

/// A session shared between a call and the inference worker.
pub type SessionRef = Arc<Mutex<Session>>;

/// The table of live sessions.
#[derive(Debug)]
pub struct Sessions {
    table: Mutex<HashMap<String, SessionRef>>,
    max_sessions: usize,
}

/// Why a session was freed without `EndEpisode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Eviction {
    /// Idle longer than the timeout.
    Idle,
    /// The session bound was reached and it was the longest idle.
    Bound,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while holding a session lock cannot leave it half-updated in a
    // way later ticks rely on (the model state rebuilds from raw history).
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Sessions {
    /// An empty table bounded to `max_sessions`.
    pub fn new(max_sessions: usize) -> Self {
        Self {
            table: Mutex::new(HashMap::new()),
            max_sessions,
        }
    }

    /// Live sessions.
    pub fn len(&self) -> usize {
        lock(&self.table).len()
    }

    /// True when no session is live.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Validates `tick` against its episode and records it. Returns the
    /// session and the tick's sequence number within the episode (what the
    /// inference worker checks it is acting on), and an eviction if opening
    /// the session evicted another.
    pub fn observe(
        &self,
        tick: &SwarmTick,
        policy: &Policy,
    ) -> Result<(SessionRef, u64, Option<Eviction>), ServiceError> {
        let now = Instant::now();
        let mut evicted = None;
        let session = {
            let mut table = lock(&self.table);
            let current = table
                .get(&tick.swarm_id)
                .filter(|s| lock(s).episode_id == tick.episode_id)
                .cloned();
            match current {
                Some(s) => s,
                None => {
                    if !table.contains_key(&tick.swarm_id) && table.len() >= self.max_sessions {
                        let oldest = table
                            .iter()
                            .min_by_key(|(_, s)| lock(s).last_seen)
                            .map(|(k, _)| k.clone());
                        if let Some(k) = oldest {
                            table.remove(&k);
                            evicted = Some(Eviction::Bound);
                        }
                    }
                    let s = Arc::new(Mutex::new(Session {
                        episode_id: tick.episode_id.clone(),
                        escort_ids: tick.escorts.iter().map(|e| e.escort_id).collect(),
                        last_tick: 0,
                        state: SwarmState::new(policy, tick.escorts.len()),
                        last_seen: now,
                    }));
                    table.insert(tick.swarm_id.clone(), s.clone());
                    s
                }
            }
        };
        let seq = {
            let mut s = lock(&session);
            if s.state.ticks() > 0 && tick.tick <= s.last_tick {
                return Err(ServiceError::invalid(
                    "tick",
                    format!(
                        "{} is not after the episode's last tick {}",
                        tick.tick, s.last_tick
                    ),
                ));
            }
            let ids = tick.escorts.iter().map(|e| e.escort_id);
            if !ids.eq(s.escort_ids.iter().copied()) {
                return Err(ServiceError::invalid(
                    "escorts",
                    format!(
                        "escort ids {:?} differ from the episode's {:?} (the same ids in the \
                         same order for a whole episode; start a new episode_id to change them)",
                        tick.escorts.iter().map(|e| e.escort_id).collect::<Vec<_>>(),
                        s.escort_ids
                    ),
                ));
            }
            s.state.observe(tick)?;
            s.last_tick = tick.tick;
            s.last_seen = now;
            s.state.ticks()
        };
        Ok((session, seq, evicted))
    }

    /// Ends `episode_id` of `swarm_id`; returns the ticks it served, or
    /// `None` when that episode has no session.
    pub fn end(&self, swarm_id: &str, episode_id: &str) -> Option<u64> {
        let mut table = lock(&self.table);
        let matches = table
            .get(swarm_id)
            .is_some_and(|s| lock(s).episode_id == episode_id);
        if !matches {
            return None;
        }
        table.remove(swarm_id).map(|s| lock(&s).state.ticks())
    }

    /// Frees every session idle for longer than `timeout`; returns how many.
    pub fn sweep(&self, timeout: Duration) -> usize {
        let now = Instant::now();
        let mut table = lock(&self.table);
        let before = table.len();
        table.retain(|_, s| now.duration_since(lock(s).last_seen) < timeout);
        before - table.len()
    }
}

/// Locks a session (poison-tolerant).
pub fn lock_session(s: &SessionRef) -> std::sync::MutexGuard<'_, Session> {
    lock(s)
}
