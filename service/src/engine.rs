//! The inference worker: swarm ticks queued by calls are batched into one
//! forward on a dedicated thread (never on the async runtime's threads), with
//! a bounded queue and an optional bounded wait for more swarms.
//!
//! Each batch takes one snapshot of the current model, so a forward never
//! mixes two versions; a job whose call has already given up (deadline past)
//! or whose session has moved on (a newer tick arrived) is skipped, and the
//! session's cache is rebuilt from raw history on its next tick.

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use arc_swap::ArcSwap;
use domain::Action;
use policy::state::{ActionMode, SwarmState};
use policy::Policy;
use tokio::sync::oneshot;

use crate::sessions::SessionRef;

/// A servable model: the weights and their version.
#[derive(Debug)]
pub struct Loaded {
    /// The checkpoint version.
    pub version: String,
    /// The policy.
    pub policy: Policy,
}

/// What became of a job.
#[derive(Debug)]
pub enum Outcome {
    /// The model's actions, and the version that produced them.
    Actions(Vec<Action>, Arc<Loaded>),
    /// Not computed: the deadline passed before its turn, or a newer tick of
    /// the same session superseded it.
    Skipped,
    /// The forward failed.
    Failed(String),
}

struct Job {
    session: SessionRef,
    seq: u64,
    deadline: Instant,
    reply: oneshot::Sender<Outcome>,
}

/// Handle to the inference workers.
#[derive(Debug, Clone)]
pub struct Engine {
    tx: SyncSender<Job>,
}

/// Why a job was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubmitError {
    /// The queue is full.
    Full,
    /// The workers have stopped.
    Stopped,
}

/// Batching parameters.
#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    /// Most swarms in one forward.
    pub max_swarms: usize,
    /// Wait this long for more swarms once one is queued.
    pub window: Duration,
    /// Queue bound.
    pub max_queued: usize,
    /// Worker threads.
    pub threads: usize,
}

impl Engine {
    /// Starts the workers serving `model`.
    pub fn start(model: Arc<ArcSwap<Loaded>>, cfg: BatchConfig) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::sync_channel(cfg.max_queued);
        let rx = Arc::new(std::sync::Mutex::new(rx));
        for i in 0..cfg.threads {
            let rx = rx.clone();
            let model = model.clone();
            std::thread::Builder::new()
                .name(format!("picket-inference-{i}"))
                .spawn(move || worker(&rx, &model, cfg))?;
        }
        Ok(Self { tx })
    }

    /// Queues the newest tick (`seq`) of `session`; the answer arrives on the
    /// returned receiver.
    pub fn submit(
        &self,
        session: SessionRef,
        seq: u64,
        deadline: Instant,
    ) -> Result<oneshot::Receiver<Outcome>, SubmitError> {
        let (reply, rx) = oneshot::channel();
        let job = Job {
            session,
            seq,
            deadline,
            reply,
        };
        match self.tx.try_send(job) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(SubmitError::Full),
            Err(TrySendError::Disconnected(_)) => Err(SubmitError::Stopped),
        }
    }
}

fn next_batch(rx: &std::sync::Mutex<Receiver<Job>>, cfg: BatchConfig) -> Option<Vec<Job>> {
    let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
    let first = rx.recv().ok()?;
    let mut jobs = vec![first];
    let until = Instant::now() + cfg.window;
    while jobs.len() < cfg.max_swarms {
        match rx.try_recv() {
            Ok(j) => jobs.push(j),
            Err(_) if cfg.window.is_zero() => break,
            Err(_) => match rx.recv_timeout(until.saturating_duration_since(Instant::now())) {
                Ok(j) => jobs.push(j),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
            },
        }
    }
    Some(jobs)
}

fn worker(rx: &std::sync::Mutex<Receiver<Job>>, model: &ArcSwap<Loaded>, cfg: BatchConfig) {
    while let Some(mut jobs) = next_batch(rx, cfg) {
        let now = Instant::now();
        // Lock sessions in address order: two workers never deadlock.
        jobs.sort_by_key(|j| Arc::as_ptr(&j.session) as usize);
        jobs.dedup_by(|later, earlier| {
            // The same session twice: only its newest tick can be acted on.
            if Arc::ptr_eq(&later.session, &earlier.session) {
                std::mem::swap(later, earlier);
                true
            } else {
                false
            }
        });
        let (live, expired): (Vec<Job>, Vec<Job>) = jobs
            .into_iter()
            .partition(|j| j.deadline > now && !j.reply.is_closed());
        for j in expired {
            let _ = j.reply.send(Outcome::Skipped);
        }
        if live.is_empty() {
            continue;
        }
        let loaded = model.load_full();
        let mut guards: Vec<_> = live.iter().map(|j| j.session.blocking_lock()).collect();
        let mut current = Vec::with_capacity(live.len());
        let mut states: Vec<&mut SwarmState> = Vec::with_capacity(live.len());
        for (j, g) in live.iter().zip(guards.iter_mut()) {
            let fresh = g.state.ticks() == j.seq;
            current.push(fresh);
            if fresh {
                states.push(&mut g.state);
            }
        }
        metrics::histogram!("picket_batch_swarms").record(states.len() as f64);
        let result = if states.is_empty() {
            Ok(Vec::new())
        } else {
            loaded
                .policy
                .act_batch(&mut states, ActionMode::Deterministic)
        };
        drop(states);
        drop(guards);
        match result {
            Ok(actions) => {
                let mut actions = actions.into_iter();
                for (j, fresh) in live.into_iter().zip(current) {
                    let outcome = if fresh {
                        match actions.next() {
                            Some(a) => Outcome::Actions(a, loaded.clone()),
                            None => Outcome::Failed("batch returned too few answers".into()),
                        }
                    } else {
                        Outcome::Skipped
                    };
                    let _ = j.reply.send(outcome);
                }
            }
            Err(e) => {
                tracing::error!(error = %e, "batched forward failed");
                for j in live {
                    let _ = j.reply.send(Outcome::Failed(e.to_string()));
                }
            }
        }
    }
}
