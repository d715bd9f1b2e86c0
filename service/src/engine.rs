//! The inference worker: swarm ticks queued by calls are batched into one
//! forward on a dedicated thread (never on the async runtime's threads), with
//! a bounded queue and an optional bounded wait for more swarms.
//!
//! Each job carries the model snapshot its call took when it started, and
//! the worker runs one forward per snapshot in a batch: a forward never
//! mixes two versions, and a call in flight during a hot swap finishes on
//! the weights it started with (the next tick takes the new ones and
//! rebuilds the swarm's cache from raw history). A job whose session has moved on (a newer tick
//! arrived) is skipped, and that session's cache is rebuilt from raw history
//! on its next tick. A job whose call has already given up is still
//! computed: a warm step now is far cheaper than the cold rebuild its session
//! would need otherwise, which under overload would spiral.
//!
//! Admission: the engine keeps a moving average of the cost per queued swarm;
//! [`Engine::admits`] refuses a tick whose expected wait exceeds the time its
//! call has left, so the caller can answer with the fallback at once,
//! without recording the tick, instead of queueing work that cannot finish
//! in time.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use domain::Action;
use policy::state::{ActionMode, SwarmState};
use tokio::sync::oneshot;

use crate::models::Loaded;
use crate::sessions::SessionRef;

/// What became of a job.
#[derive(Debug)]
pub enum Outcome {
    /// The model's actions, and the version that produced them.
    Actions(Vec<Action>, Arc<Loaded>),
    /// Not computed: the deadline passed before its turn, or a newer tick of
    /// the same session superseded it.
    Skipped,
    /// The forward failed.
    Failed(Failure),
}

/// Why a forward gave no answer for a job.
#[derive(Debug, Clone, thiserror::Error)]
pub enum Failure {
    /// The batched forward returned an error (shared by every job of the batch).
    #[error("batched forward failed: {0}")]
    Model(Arc<policy::Error>),
    /// The forward returned fewer answers than the batch had swarms.
    #[error("the batch returned {answers} answers for {swarms} swarms")]
    ShortBatch {
        /// Answers returned.
        answers: usize,
        /// Swarms in the batch.
        swarms: usize,
    },
}

struct Job {
    session: SessionRef,
    model: Arc<Loaded>,
    seq: u64,
    deadline: Instant,
    reply: oneshot::Sender<Outcome>,
}

/// Handle to the inference workers.
#[derive(Debug, Clone)]
pub struct Engine {
    tx: SyncSender<Job>,
    load: Arc<Load>,
}

/// What the admission check reads: queued jobs and the recent cost of one.
#[derive(Debug, Default)]
struct Load {
    queued: AtomicUsize,
    /// Exponential moving average of batch time per swarm, ns.
    cost_ns: AtomicU64,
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
    /// Starts the workers.
    pub fn start(cfg: BatchConfig) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::sync_channel(cfg.max_queued);
        let rx = Arc::new(std::sync::Mutex::new(rx));
        let load = Arc::new(Load::default());
        for i in 0..cfg.threads {
            let rx = rx.clone();
            let load = load.clone();
            std::thread::Builder::new()
                .name(format!("picket-inference-{i}"))
                .spawn(move || worker(&rx, &load, cfg))?;
        }
        Ok(Self { tx, load })
    }

    /// Whether a tick submitted now is expected to be answered within `left`:
    /// the queued work at the recent cost per swarm, shared by the workers.
    pub fn admits(&self, left: Duration, threads: usize) -> bool {
        let queued = (self.load.queued.load(Ordering::Relaxed) as u64).saturating_add(1);
        let cost = self.load.cost_ns.load(Ordering::Relaxed);
        let wait = Duration::from_nanos(queued.saturating_mul(cost) / threads.max(1) as u64);
        wait <= left
    }

    /// Queues the newest tick (`seq`) of `session`, to be computed with
    /// `model`; the answer arrives on the returned receiver.
    pub fn submit(
        &self,
        session: SessionRef,
        model: Arc<Loaded>,
        seq: u64,
        deadline: Instant,
    ) -> Result<oneshot::Receiver<Outcome>, SubmitError> {
        let (reply, rx) = oneshot::channel();
        let job = Job {
            session,
            model,
            seq,
            deadline,
            reply,
        };
        // Counted before the send: the worker may take the job (and
        // subtract it) before `try_send` returns.
        self.load.queued.fetch_add(1, Ordering::Relaxed);
        let sent = self.tx.try_send(job);
        if sent.is_err() {
            self.load.queued.fetch_sub(1, Ordering::Relaxed);
        }
        match sent {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(SubmitError::Full),
            Err(TrySendError::Disconnected(_)) => Err(SubmitError::Stopped),
        }
    }
}

fn next_batch(rx: &std::sync::Mutex<Receiver<Job>>, cfg: BatchConfig) -> Option<Vec<Job>> {
    let rx = wire::lock(rx);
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

fn worker(rx: &std::sync::Mutex<Receiver<Job>>, load: &Load, cfg: BatchConfig) {
    while let Some(mut jobs) = next_batch(rx, cfg) {
        load.queued.fetch_sub(jobs.len(), Ordering::Relaxed);
        let started = Instant::now();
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
        let late = jobs.iter().filter(|j| j.deadline <= started).count();
        if late > 0 {
            metrics::counter!("picket_inference_late_total").increment(late as u64);
        }
        let swarms = jobs.len().max(1) as u64;
        // One forward per model snapshot (more than one only around a swap);
        // the stable sort keeps each group in session-address order.
        jobs.sort_by_key(|j| Arc::as_ptr(&j.model) as usize);
        let mut rest = jobs;
        while !rest.is_empty() {
            let split = rest
                .iter()
                .position(|j| !Arc::ptr_eq(&j.model, &rest[0].model))
                .unwrap_or(rest.len());
            let tail = rest.split_off(split);
            run_group(rest);
            rest = tail;
        }
        let per_swarm = started.elapsed().as_nanos() as u64 / swarms;
        let old = load.cost_ns.load(Ordering::Relaxed);
        let ewma = if old == 0 {
            per_swarm
        } else {
            (old * 7 + per_swarm) / 8
        };
        load.cost_ns.store(ewma, Ordering::Relaxed);
    }
}

/// One forward over jobs that share a model snapshot, in session-address order.
fn run_group(live: Vec<Job>) {
    let loaded = live[0].model.clone();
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
    if result.is_ok() {
        for (g, fresh) in guards.iter_mut().zip(&current) {
            if *fresh {
                g.served_by = Some(loaded.clone());
            }
        }
    }
    drop(guards);
    match result {
        Ok(actions) => {
            let (answers, swarms) = (actions.len(), current.iter().filter(|f| **f).count());
            let mut actions = actions.into_iter();
            for (j, fresh) in live.into_iter().zip(current) {
                let outcome = if fresh {
                    match actions.next() {
                        Some(a) => Outcome::Actions(a, loaded.clone()),
                        None => Outcome::Failed(Failure::ShortBatch { answers, swarms }),
                    }
                } else {
                    Outcome::Skipped
                };
                let _ = j.reply.send(outcome);
            }
        }
        Err(e) => {
            tracing::error!(error = %e, "batched forward failed");
            let e = Failure::Model(Arc::new(e));
            for j in live {
                let _ = j.reply.send(Outcome::Failed(e.clone()));
            }
        }
    }
}
