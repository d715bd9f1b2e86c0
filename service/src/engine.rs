//! The inference workers: swarm ticks queued by calls are batched into one
//! forward on a dedicated thread (never on the async runtime's threads),
//! with a bounded queue per worker and an optional bounded wait for more
//! swarms.
//!
//! **Every core serving, each swarm on one worker.** There is one worker
//! per core the process may use (or as configured), each with its own
//! queue. A swarm is pinned to a worker by a hash of its id, so its cache
//! stays in that core's caches and its ticks are computed in order. A batch
//! is whatever the worker's queue holds when it wakes (up to
//! `max_batch_swarms`): one swarm alone at low load, many at high load.
//!
//! Each job carries the model snapshot its call took when it started, and
//! the worker runs one forward per snapshot in a batch: a forward never
//! mixes two versions, and a call in flight during a hot swap finishes on
//! the weights it started with (the next tick takes the new ones and
//! rebuilds the swarm's cache from raw history). A job whose session has moved on (a newer tick
//! arrived) is skipped, and on its next tick that session's cache catches
//! up on the ticks it missed (a few warm steps in one pass, see
//! `policy::packed`), not a rebuild from raw history. A job whose call has already given up is still
//! computed: a warm step now is far cheaper than the cold rebuild its session
//! would need otherwise, which under overload would spiral.
//!
//! **Admission counts the batch.** A reply arrives only when its whole
//! batch ends, so [`Engine::admit`] expects a new tick to wait for the batch
//! running now (its expected end) plus the next batch (everything queued,
//! and this tick, at the recent cost per swarm); a tick that cannot be
//! answered in the time its call has left is refused at once, not recorded,
//! and its call answers with the fallback. The cost per swarm is a
//! moving average ([`CostEstimate`]) that leaves out a worker's first batch
//! on a version (its thread-local buffers allocated, the weights read in:
//! 28 ms for one swarm against 35 us warm, measured on the 2-core machine,
//! which made the next burst of a just-started service fall back) and
//! takes a batch at most [`COST_OUTLIER`] times the estimate (a stall of
//! the shared core is not the next batch's cost). Before the engine starts
//! serving, each worker runs the start-up version on its own thread, one
//! swarm and a full batch ([`warm_worker`]), and its estimate starts from
//! that warm step's time: a fleet's first ticks meet warm workers, and a
//! first batch slowed by the rest of a start (17-28 ms for one swarm on
//! the 2-core machine) enters as an outlier, not as the estimate. A version
//! loaded later is warmed on the loading thread, and its first batch on
//! each worker is left out of the estimate.
//!
//! **Hot at the fleet's cadence.** A fleet ticks each swarm at 5 Hz, so at
//! low load a worker idles about 200 ms between ticks, long enough for its
//! thread to park and the weights to leave its caches. A worker that sees a
//! steady cadence wakes [`PREWARM_LEAD`] before the next expected tick,
//! reads the weights back in ([`PREWARM_PASSES`] passes of
//! `PackedPolicy::prefetch`) and spins for the
//! tick up to [`PREWARM_SPIN`] before parking again.
//!
//! **Overload degrades by swarm, not by tick.** Each swarm has a fixed
//! priority (a second hash of its id). Each worker keeps a share of the
//! priority range it serves: a tick that waited longer than
//! `overload_wait` (half the server's budget) shrinks the share by a tenth
//! (at most once per [`SHRINK_EVERY`]); a batch whose ticks all waited
//! less than half that grows it by a hundredth (at most once per the same
//! period). Growth reads the queue, not how busy the worker is: a client
//! calling flat out keeps a worker busy without overloading it. The signal is the worker's own queueing, never a call's
//! deadline, so a client asking for impossible deadlines sheds only itself.
//! Swarms outside the share get the fallback on every tick
//! (`picket_act_shed_total{reason="capacity"}`, and the gauge
//! `picket_model_share`), so under overload the same swarms keep the model
//! on every tick instead of every swarm flipping between model and fallback.

use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Weak};
use std::time::{Duration, Instant};

use domain::Action;
use policy::attention::AttentionWeights;
use policy::state::{ActionMode, SwarmState};
use tokio::sync::oneshot;

use crate::models::Loaded;
use crate::sessions::SessionRef;

/// What became of a job.
#[derive(Debug)]
pub enum Outcome {
    /// The model's actions, the version that produced them, and the
    /// escorts' attention when the job asked for it.
    Actions(Vec<Action>, Arc<Loaded>, Option<Vec<AttentionWeights>>),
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
    queued_at: Instant,
    session: SessionRef,
    model: Arc<Loaded>,
    seq: u64,
    deadline: Instant,
    /// Record the escorts' attention for this swarm.
    attend: bool,
    reply: oneshot::Sender<Outcome>,
}

/// Handle to the inference workers.
#[derive(Debug, Clone)]
pub struct Engine {
    workers: Arc<[Worker]>,
    epoch: Instant,
}

#[derive(Debug)]
struct Worker {
    tx: SyncSender<Job>,
    load: Arc<Load>,
}

/// What admission reads of one worker; written by the worker.
#[derive(Debug)]
struct Load {
    queued: AtomicUsize,
    /// The worker's [`CostEstimate`] of batch time per swarm, ns (0: none yet).
    cost_ns: AtomicU64,
    /// When the batch running now is expected to end, ns since the
    /// engine's epoch (0: idle).
    busy_until_ns: AtomicU64,
    /// Swarms with a priority below this are served by the model.
    share: AtomicU32,
    /// When the share last shrank, ns since the epoch.
    shrunk_ns: AtomicU64,
    /// When it last grew (written by the worker only).
    grown_ns: AtomicU64,
}

impl Load {
    fn new() -> Self {
        Self {
            queued: AtomicUsize::new(0),
            cost_ns: AtomicU64::new(0),
            busy_until_ns: AtomicU64::new(0),
            share: AtomicU32::new(u32::MAX),
            shrunk_ns: AtomicU64::new(0),
            grown_ns: AtomicU64::new(0),
        }
    }

    /// Serves a tenth fewer swarms, at most once per [`SHRINK_EVERY`].
    fn shrink(&self, now_ns: u64, worker: usize) {
        let last = self.shrunk_ns.load(Ordering::Relaxed);
        if last != 0 && now_ns.saturating_sub(last) < SHRINK_EVERY.as_nanos() as u64 {
            return;
        }
        if self
            .shrunk_ns
            .compare_exchange(last, now_ns.max(1), Ordering::Relaxed, Ordering::Relaxed)
            .is_err()
        {
            return;
        }
        let share = self.share.load(Ordering::Relaxed);
        let smaller = (share - share / 10).max(MIN_SHARE);
        self.share.store(smaller, Ordering::Relaxed);
        publish_share(worker, smaller);
    }

    /// Serves a hundredth of the swarms more, at most once per
    /// [`SHRINK_EVERY`] (so the share climbs back over seconds, not in a
    /// burst of fast batches that would overshoot).
    fn grow(&self, now_ns: u64, worker: usize) {
        let share = self.share.load(Ordering::Relaxed);
        if share == u32::MAX {
            return;
        }
        let last = self.grown_ns.load(Ordering::Relaxed);
        if now_ns.saturating_sub(last) < SHRINK_EVERY.as_nanos() as u64 {
            return;
        }
        self.grown_ns.store(now_ns, Ordering::Relaxed);
        let larger = share.saturating_add(u32::MAX / 100);
        self.share.store(larger, Ordering::Relaxed);
        publish_share(worker, larger);
    }
}

fn publish_share(worker: usize, share: u32) {
    metrics::gauge!("picket_model_share", "worker" => worker.to_string())
        .set(f64::from(share) / f64::from(u32::MAX));
}

/// A batch per swarm slower than this many times the estimate enters the
/// estimate as this many times it.
pub const COST_OUTLIER: u64 = 4;

/// A worker's estimate of batch time per swarm, what admission multiplies
/// by the queue: a moving average (an eighth per batch) of measured batches,
/// leaving out the worker's first batch on each version (cold: its buffers
/// first allocated, the weights first read into its caches, costing
/// hundreds of warm steps) and capping a batch at [`COST_OUTLIER`] times the
/// estimate (a stall of the shared core). A real rise in cost still
/// raises it by more than a third per batch.
#[derive(Debug, Default)]
struct CostEstimate {
    /// ns per swarm, 0 before the first batch that counts.
    per_swarm_ns: u64,
    /// The versions this worker has run (weak, so a retired version is
    /// freed with its last episode as before; two live around a swap, while
    /// pinned episodes finish on the old one).
    warm_on: Vec<Weak<Loaded>>,
}

impl CostEstimate {
    /// The estimate of a worker that has just run a warm step of one swarm
    /// in `step`: its first batches, slowed by everything else a start
    /// does on a shared core (17-28 ms for one swarm, measured right after
    /// a start of the README's main command, against about 0.1 ms), enter
    /// as at most [`COST_OUTLIER`] times it, not as the estimate.
    fn from_warm_up(step: Duration) -> Self {
        Self {
            per_swarm_ns: (step.as_nanos() as u64).max(1),
            warm_on: Vec::new(),
        }
    }

    /// Whether a batch on `model` would be this worker's first on it.
    fn is_cold(&self, model: &Arc<Loaded>) -> bool {
        !self
            .warm_on
            .iter()
            .any(|w| std::ptr::eq(w.as_ptr(), Arc::as_ptr(model)))
    }

    /// Marks `model` as run by this worker; whether this was its first
    /// batch on it.
    fn first_on(&mut self, model: &Arc<Loaded>) -> bool {
        let cold = self.is_cold(model);
        if cold {
            self.warm_on.retain(|w| w.strong_count() > 0);
            self.warm_on.push(Arc::downgrade(model));
        }
        cold
    }

    /// Takes one batch that cost `per_swarm_ns` per swarm, `cold` when it
    /// was the worker's first on one of its versions; the estimate after it.
    fn observe(&mut self, cold: bool, per_swarm_ns: u64) -> u64 {
        if !cold {
            self.per_swarm_ns = self.next(per_swarm_ns);
        }
        self.per_swarm_ns
    }

    /// The moving average after a warm batch of `sample` ns per swarm.
    fn next(&self, sample: u64) -> u64 {
        let old = self.per_swarm_ns;
        if old == 0 {
            return sample;
        }
        let sample = sample.min(old.saturating_mul(COST_OUTLIER));
        (old * 7 + sample) / 8
    }
}

/// The shortest time between two shrinks of a worker's share: one control
/// period of a fleet at 5 Hz, so one overloaded tick costs one step.
pub const SHRINK_EVERY: Duration = Duration::from_millis(200);

/// The share never falls below a thousandth of the swarms.
const MIN_SHARE: u32 = u32::MAX / 1000;

/// Why a tick was not admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shed {
    /// The swarm is outside the share its worker serves under this load.
    Capacity,
    /// Its worker's queue would answer after the call's deadline.
    Deadline,
}

impl Shed {
    /// The metric label.
    pub fn label(self) -> &'static str {
        match self {
            Self::Capacity => "capacity",
            Self::Deadline => "deadline",
        }
    }
}

/// A tick the engine has room for, on its swarm's worker.
#[derive(Debug, Clone, Copy)]
pub struct Admitted {
    worker: usize,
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
    /// Queue bound, over all workers.
    pub max_queued: usize,
    /// Worker threads; 0: one per core the process may use.
    pub threads: usize,
    /// A tick waiting longer than this for its answer means its worker is
    /// overloaded (its share shrinks).
    pub overload_wait: Duration,
}

impl BatchConfig {
    /// The worker count `threads` stands for.
    pub fn workers(&self) -> usize {
        match self.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }
}

/// Two independent, stable hashes of a swarm id: its worker and its priority.
fn swarm_hashes(swarm_id: &str) -> (u64, u32) {
    use std::hash::{Hash, Hasher};
    // SipHash with fixed keys: the same swarm maps the same way in every
    // process of a build, as the router's ring hash on `x-swarm-id` does.
    let mut h = std::hash::DefaultHasher::new();
    swarm_id.hash(&mut h);
    let v = h.finish();
    (v & 0xffff_ffff, (v >> 32) as u32)
}

impl Engine {
    /// Starts the workers, each warmed up on `serving` on its own thread
    /// ([`warm_worker`]) before this returns.
    pub fn start(cfg: BatchConfig, serving: &Arc<Loaded>) -> std::io::Result<Self> {
        let n = cfg.workers();
        let epoch = Instant::now();
        let per_worker = cfg.max_queued.div_ceil(n).max(1);
        let mut workers = Vec::with_capacity(n);
        let (ready_tx, ready) = mpsc::channel();
        for i in 0..n {
            let (tx, rx) = mpsc::sync_channel(per_worker);
            let load = Arc::new(Load::new());
            publish_share(i, u32::MAX);
            let state = load.clone();
            let (serving, ready_tx) = (serving.clone(), ready_tx.clone());
            std::thread::Builder::new()
                .name(format!("picket-inference-{i}"))
                .spawn(move || {
                    let cost = warm_worker(i, &serving, cfg.max_swarms);
                    state.cost_ns.store(cost.per_swarm_ns, Ordering::Relaxed);
                    drop(serving);
                    // Only `start`, gone after an error, reads it.
                    let _ = ready_tx.send(());
                    drop(ready_tx);
                    worker(i, &rx, &state, cfg, epoch, cost)
                })?;
            workers.push(Worker { tx, load });
        }
        drop(ready_tx);
        for _ in 0..n {
            ready
                .recv()
                .map_err(|_| std::io::Error::other("an inference worker stopped in its warm-up"))?;
        }
        Ok(Self {
            workers: workers.into(),
            epoch,
        })
    }

    /// Worker threads running.
    pub fn workers(&self) -> usize {
        self.workers.len()
    }

    fn now_ns(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }

    /// Whether a tick of `swarm_id` submitted now is to be computed: its
    /// swarm inside its worker's share, and an answer expected within
    /// `left` (the batch running now, then the next one with everything
    /// queued and this tick). Only the worker's measured waits move the
    /// share: an estimate inflated by one slow batch (a first tick's page
    /// faults, a stall of the shared core) sheds this tick, not a tenth of
    /// the swarms for seconds.
    pub fn admit(&self, swarm_id: &str, left: Duration) -> Result<Admitted, Shed> {
        let (which, priority) = swarm_hashes(swarm_id);
        let worker = (which % self.workers.len() as u64) as usize;
        let load = &self.workers[worker].load;
        if priority > load.share.load(Ordering::Relaxed) {
            return Err(Shed::Capacity);
        }
        let now = self.now_ns();
        let running = load
            .busy_until_ns
            .load(Ordering::Relaxed)
            .saturating_sub(now);
        let queued = (load.queued.load(Ordering::Relaxed) as u64).saturating_add(1);
        let next = queued.saturating_mul(load.cost_ns.load(Ordering::Relaxed));
        let wait = Duration::from_nanos(running.saturating_add(next));
        if wait > left {
            return Err(Shed::Deadline);
        }
        Ok(Admitted { worker })
    }

    /// Queues the newest tick (`seq`) of `session` on the worker that
    /// admitted it, to be computed with `model` (recording the escorts'
    /// attention when `attend`); the answer arrives on the returned receiver.
    pub fn submit(
        &self,
        admitted: Admitted,
        session: SessionRef,
        model: Arc<Loaded>,
        seq: u64,
        deadline: Instant,
        attend: bool,
    ) -> Result<oneshot::Receiver<Outcome>, SubmitError> {
        let (reply, rx) = oneshot::channel();
        let job = Job {
            queued_at: Instant::now(),
            session,
            model,
            seq,
            deadline,
            attend,
            reply,
        };
        let w = &self.workers[admitted.worker];
        // Counted before the send: the worker may take the job (and
        // subtract it) before `try_send` returns.
        w.load.queued.fetch_add(1, Ordering::Relaxed);
        let sent = w.tx.try_send(job);
        if sent.is_err() {
            w.load.queued.fetch_sub(1, Ordering::Relaxed);
        }
        match sent {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(SubmitError::Full),
            Err(TrySendError::Disconnected(_)) => Err(SubmitError::Stopped),
        }
    }
}

/// How long before a swarm's expected tick an idle worker wakes to bring
/// the weights back into its caches and wait for the tick spinning: room
/// for [`PREWARM_PASSES`] passes (about 1.3 ms for the first at paper size,
/// from memory, 0.65 ms for each after it).
pub const PREWARM_LEAD: Duration = Duration::from_millis(4);

/// Passes over the weights a prewarm makes. One is not enough on a shared
/// host: lines read once in a stream do not stay in the shared L3 (one pass
/// left a paced paper-size tick at 2.8 ms against 0.83 ms flat out; three
/// to four passes brought it to 1.2-1.4 ms, measured with
/// `examples/paced_probe`-style ticks 200 ms apart, BENCHMARKS section 3).
pub const PREWARM_PASSES: usize = 3;

/// How long it spins for the tick after that, at most, before parking.
pub const PREWARM_SPIN: Duration = Duration::from_millis(5);

/// Ticks spaced less than this apart keep the worker busy (and its caches
/// hot) without help; more than [`PREWARM_MAX_GAP`] apart is no cadence.
const PREWARM_MIN_GAP: Duration = Duration::from_millis(20);
const PREWARM_MAX_GAP: Duration = Duration::from_secs(2);

/// An idle worker's expectation of its next job: when, and the model it
/// will most likely run.
struct Expected {
    at: Instant,
    model: Arc<Loaded>,
}

/// The first job of the next batch. With an expectation, the worker sleeps
/// until [`PREWARM_LEAD`] before it, reads the model's weights back into its
/// caches and spins up to [`PREWARM_SPIN`] for the job: a tick arriving on
/// its fleet's cadence meets a running worker with its weights in cache
/// (no thread wake-up, no cold weights). Then, or without one, it parks.
fn first_job(rx: &Receiver<Job>, expected: Option<&Expected>) -> Option<Job> {
    if let Some(e) = expected {
        let wake = e.at.checked_sub(PREWARM_LEAD).unwrap_or(e.at);
        match rx.recv_timeout(wake.saturating_duration_since(Instant::now())) {
            Ok(j) => return Some(j),
            Err(RecvTimeoutError::Disconnected) => return None,
            Err(RecvTimeoutError::Timeout) => {}
        }
        if let Some(p) = e.model.policy.packed() {
            // A tick arriving between passes is served at once.
            for _ in 0..PREWARM_PASSES {
                std::hint::black_box(p.prefetch());
                match rx.try_recv() {
                    Ok(j) => return Some(j),
                    Err(TryRecvError::Disconnected) => return None,
                    Err(TryRecvError::Empty) => {}
                }
            }
        }
        let until = Instant::now() + PREWARM_SPIN;
        while Instant::now() < until {
            match rx.try_recv() {
                Ok(j) => return Some(j),
                Err(TryRecvError::Disconnected) => return None,
                Err(TryRecvError::Empty) => std::hint::spin_loop(),
            }
        }
    }
    rx.recv().ok()
}

fn next_batch(
    rx: &Receiver<Job>,
    cfg: BatchConfig,
    expected: Option<&Expected>,
) -> Option<Vec<Job>> {
    let first = first_job(rx, expected)?;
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

/// Runs the serving path on this worker's thread before its first tick,
/// one swarm and then a full batch of `max_swarms`: its thread's buffers
/// grown to a full batch, the code and the weights in its core's caches.
/// Without it a worker's first batch after a start cost 2-3 ms against
/// about 0.1 ms warm (the binary and the checkpoint first evicted from the
/// page cache). The start-up version has already passed its checked
/// warm-up in [`crate::load_model`]. Returns the worker's cost estimate
/// starting from the one-swarm warm step's time.
fn warm_worker(index: usize, serving: &Arc<Loaded>, max_swarms: usize) -> CostEstimate {
    let started = Instant::now();
    let mut cost = CostEstimate::default();
    for swarms in [1, max_swarms] {
        match crate::models::warm_up(&serving.policy, swarms) {
            Ok(step) if swarms == 1 => cost = CostEstimate::from_warm_up(step),
            Ok(_) => {}
            Err(e) => {
                tracing::warn!(worker = index, swarms, error = %e, "the inference worker's warm-up failed");
            }
        }
    }
    cost.first_on(serving);
    tracing::debug!(
        worker = index,
        took_us = started.elapsed().as_micros() as u64,
        per_swarm_ns = cost.per_swarm_ns,
        "inference worker warmed up"
    );
    cost
}

/// One worker's loop: batches from `rx` until the engine is dropped, its
/// cost estimate starting from `cost` (the versions it has warmed up on).
fn worker(
    index: usize,
    rx: &Receiver<Job>,
    load: &Load,
    cfg: BatchConfig,
    epoch: Instant,
    mut cost: CostEstimate,
) {
    let ns = |t: Instant| t.duration_since(epoch).as_nanos() as u64;
    // The cadence of this worker's batches: when the last one's first job
    // arrived, and the moving average of the gap between them.
    let mut last_arrival: Option<Instant> = None;
    let mut gap: Option<Duration> = None;
    let mut expected: Option<Expected> = None;
    while let Some(mut jobs) = next_batch(rx, cfg, expected.as_ref()) {
        load.queued.fetch_sub(jobs.len(), Ordering::Relaxed);
        let started = Instant::now();
        let batch_ns = (jobs.len() as u64).saturating_mul(load.cost_ns.load(Ordering::Relaxed));
        load.busy_until_ns
            .store(ns(started).saturating_add(batch_ns), Ordering::Relaxed);
        // The same session twice: only its newest tick can be acted on.
        jobs.sort_by_key(|j| Arc::as_ptr(&j.session) as usize);
        jobs.dedup_by(|later, earlier| {
            if Arc::ptr_eq(&later.session, &earlier.session) {
                std::mem::swap(later, earlier);
                true
            } else {
                false
            }
        });
        let swarms = jobs.len().max(1) as u64;
        let late = jobs.iter().filter(|j| j.deadline <= started).count();
        let first_queued = jobs.iter().map(|j| j.queued_at).min().unwrap_or(started);
        if let Some(last) = last_arrival {
            let g = first_queued.saturating_duration_since(last);
            gap = Some(gap.map_or(g, |old| (old * 3 + g) / 4));
        }
        last_arrival = Some(first_queued);
        let model = jobs[0].model.clone();
        // One forward per model snapshot (more than one only around a swap);
        // the stable sort keeps each group in session-address order.
        jobs.sort_by_key(|j| Arc::as_ptr(&j.model) as usize);
        let mut rest = jobs;
        let mut cold = false;
        while !rest.is_empty() {
            let split = rest
                .iter()
                .position(|j| !Arc::ptr_eq(&j.model, &rest[0].model))
                .unwrap_or(rest.len());
            let tail = rest.split_off(split);
            // A worker's first batch on a version is cold (cost estimate).
            cold |= cost.first_on(&rest[0].model);
            run_group(rest);
            rest = tail;
        }
        let ended = Instant::now();
        load.busy_until_ns.store(0, Ordering::Relaxed);
        let busy = ended - started;
        let per_swarm = busy.as_nanos() as u64 / swarms;
        let estimate = cost.observe(cold, per_swarm);
        load.cost_ns.store(estimate, Ordering::Relaxed);
        expected = gap
            .filter(|g| (PREWARM_MIN_GAP..=PREWARM_MAX_GAP).contains(g))
            .map(|g| Expected {
                at: first_queued + g,
                model,
            });
        if late > 0 {
            metrics::counter!("picket_inference_late_total").increment(late as u64);
        }
        if ended - first_queued > cfg.overload_wait {
            load.shrink(ns(ended), index);
        } else if ended - first_queued <= cfg.overload_wait / 2 {
            load.grow(ns(ended), index);
        }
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
    // Attention only when a swarm of the batch asks: otherwise the plain
    // step, which records nothing.
    let attending = live
        .iter()
        .zip(&current)
        .any(|(j, &fresh)| fresh && j.attend);
    let result = if states.is_empty() {
        Ok((Vec::new(), Vec::new()))
    } else if attending {
        let asked: Vec<bool> = live
            .iter()
            .zip(&current)
            .filter(|(_, &fresh)| fresh)
            .map(|(j, _)| j.attend)
            .collect();
        loaded
            .policy
            .act_batch_attending(&mut states, ActionMode::Deterministic, &asked)
    } else {
        loaded
            .policy
            .act_batch(&mut states, ActionMode::Deterministic)
            .map(|actions| (actions, Vec::new()))
    };
    drop(states);
    drop(guards);
    match result {
        Ok((actions, attention)) => {
            let (answers, swarms) = (actions.len(), current.iter().filter(|f| **f).count());
            let mut actions = actions.into_iter();
            let mut attention = attention.into_iter();
            for (j, fresh) in live.into_iter().zip(current) {
                let outcome = if fresh {
                    match actions.next() {
                        Some(a) => Outcome::Actions(a, loaded.clone(), attention.next().flatten()),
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

#[cfg(test)]
mod tests {
    use super::*;

    fn engine(threads: usize) -> Engine {
        engine_on(threads, &Arc::new(crate::models::seeded("warm-up", 9)))
    }

    fn engine_on(threads: usize, serving: &Arc<Loaded>) -> Engine {
        Engine::start(
            BatchConfig {
                max_swarms: 64,
                window: Duration::ZERO,
                max_queued: 64,
                threads,
                overload_wait: Duration::from_millis(75),
            },
            serving,
        )
        .unwrap()
    }

    /// Swarm ids whose priority is below (`true`) or above the half share.
    fn swarms(low: bool, n: usize) -> Vec<String> {
        (0..)
            .map(|i| format!("swarm-{i}"))
            .filter(|id| (swarm_hashes(id).1 < u32::MAX / 2) == low)
            .take(n)
            .collect()
    }

    #[test]
    fn a_first_batch_on_a_version_does_not_enter_the_cost_estimate() {
        let (a, b) = (
            Arc::new(crate::models::seeded("a", 1)),
            Arc::new(crate::models::seeded("b", 2)),
        );
        let mut cost = CostEstimate::default();
        // Measured on the 2-core machine: a worker's first batch, one swarm,
        // 28 ms; warm steps about 35 us.
        let mut batch = |on: &[&Arc<Loaded>], ns| {
            let cold = on.iter().fold(false, |c, m| cost.first_on(m) | c);
            cost.observe(cold, ns)
        };
        assert_eq!(batch(&[&a], 28_000_000), 0, "cold: no estimate yet");
        assert_eq!(batch(&[&a], 35_000), 35_000);
        assert_eq!(batch(&[&b], 9_000_000), 35_000, "cold on b");
        assert_eq!(batch(&[&a, &b], 43_000), 36_000, "both warm now");
        assert!(!cost.is_cold(&a) && !cost.is_cold(&b));
    }

    #[test]
    fn a_started_engines_workers_are_warm_and_their_estimate_is_their_warm_step() {
        let model = Arc::new(crate::models::seeded("a", 4));
        let e = engine_on(1, &model);
        let load = &e.workers[0].load;
        let warm = load.cost_ns.load(Ordering::Relaxed);
        // A warm step of one swarm: well under a millisecond on any core
        // that can serve, not zero (no estimate) nor a first batch's cost.
        assert!(warm > 0 && warm < 5_000_000, "{warm} ns");
        let mut state = SwarmState::new(&model.policy, 4);
        state.observe(&crate::models::warmup_tick(0)).unwrap();
        let seq = state.ticks();
        let session = Arc::new(tokio::sync::Mutex::new(crate::sessions::Session {
            last_tick: 0,
            state,
        }));
        let left = Duration::from_secs(5);
        let admitted = e.admit("swarm-0", left).unwrap();
        let answer = e
            .submit(admitted, session, model, seq, Instant::now() + left, false)
            .unwrap();
        assert!(matches!(
            answer.blocking_recv().unwrap(),
            Outcome::Actions(..)
        ));
        // The first batch counts (the version is warm), at most 4x the
        // warm step; it is stored just after the replies are sent.
        let until = Instant::now() + left;
        while load.cost_ns.load(Ordering::Relaxed) == warm && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(1));
        }
        let after = load.cost_ns.load(Ordering::Relaxed);
        assert!(
            after <= warm * (7 + COST_OUTLIER) / 8 + 1,
            "{warm} -> {after}"
        );
    }

    #[test]
    fn a_stalled_first_batch_after_the_warm_up_enters_as_an_outlier() {
        // Measured right after a start of the README's main command: the
        // first batch, one swarm, 17 ms, where the warm step took 0.1 ms.
        let mut cost = CostEstimate::from_warm_up(Duration::from_micros(100));
        let after = cost.observe(false, 17_000_000);
        assert_eq!(after, (100_000 * 7 + 100_000 * COST_OUTLIER) / 8);
        // 20 swarms queued behind it are expected in 3 ms, not 340.
        assert!(21 * after < 3_000_000, "{after}");
    }

    #[test]
    fn a_stalled_batch_moves_the_estimate_a_little_and_a_real_rise_fully() {
        let mut cost = CostEstimate::default();
        cost.observe(true, 1);
        cost.observe(false, 35_000);
        // One stall of the shared core: 28 ms for one swarm enters as 4x.
        let after = cost.observe(false, 28_000_000);
        assert_eq!(after, (35_000 * 7 + 35_000 * COST_OUTLIER) / 8);
        // Admission with a full queue of 32 would still expect 2 ms, not 115.
        assert!(33 * after < 2_000_000, "{after}");
        // The cost really grows tenfold (a larger model): within 30
        // batches (milliseconds each) the estimate follows it.
        let risen = (0..30).fold(0, |_, _| cost.observe(false, 350_000));
        assert!(risen > 330_000, "{risen}");
    }

    #[test]
    fn under_a_reduced_share_the_same_swarms_keep_the_model_on_every_tick() {
        let e = engine(1);
        e.workers[0]
            .load
            .share
            .store(u32::MAX / 2, Ordering::Relaxed);
        let left = Duration::from_millis(150);
        for _tick in 0..10 {
            for id in swarms(true, 20) {
                assert!(e.admit(&id, left).is_ok(), "{id} lost the model");
            }
            for id in swarms(false, 20) {
                assert_eq!(e.admit(&id, left).unwrap_err(), Shed::Capacity, "{id}");
            }
        }
    }

    #[test]
    fn a_long_expected_wait_sheds_the_tick_and_only_measured_waits_move_the_share() {
        let e = engine(1);
        let load = &e.workers[0].load;
        // 20 queued swarms at 10 ms each: 210 ms until this tick's answer.
        load.cost_ns.store(10_000_000, Ordering::Relaxed);
        load.queued.store(20, Ordering::Relaxed);
        let id = &swarms(true, 1)[0];
        assert_eq!(
            e.admit(id, Duration::from_millis(150)).unwrap_err(),
            Shed::Deadline
        );
        // An estimate sheds the tick but leaves the share to measured waits.
        assert_eq!(load.share.load(Ordering::Relaxed), u32::MAX);
        // A measured overload shrinks it by a tenth, once per control period.
        let period = SHRINK_EVERY.as_nanos() as u64;
        load.shrink(period, 0);
        let once = load.share.load(Ordering::Relaxed);
        assert_eq!(once, u32::MAX - u32::MAX / 10);
        load.shrink(period + 1, 0);
        assert_eq!(load.share.load(Ordering::Relaxed), once);
        // A call with time enough is admitted.
        load.queued.store(0, Ordering::Relaxed);
        assert!(e.admit(id, Duration::from_millis(150)).is_ok());
        // Growth, a hundredth per control period, up to every swarm.
        load.grow(period, 0);
        load.grow(period + 1, 0); // the same period: no second step
        assert_eq!(
            load.share.load(Ordering::Relaxed),
            once.saturating_add(u32::MAX / 100)
        );
        for k in 2..20 {
            load.grow(k * period, 0);
        }
        assert_eq!(load.share.load(Ordering::Relaxed), u32::MAX);
    }

    #[test]
    fn a_short_deadline_alone_does_not_shrink_the_share() {
        let e = engine(1);
        let load = &e.workers[0].load;
        load.cost_ns.store(2_000_000, Ordering::Relaxed);
        let id = &swarms(true, 1)[0];
        // 2 ms expected, 1 ms left: this call is shed, nobody else.
        assert_eq!(
            e.admit(id, Duration::from_millis(1)).unwrap_err(),
            Shed::Deadline
        );
        assert_eq!(load.share.load(Ordering::Relaxed), u32::MAX);
    }

    #[test]
    fn swarms_spread_over_the_workers_and_stay_on_theirs() {
        let e = engine(2);
        assert_eq!(e.workers(), 2);
        let left = Duration::from_millis(150);
        let on_first = (0..1000)
            .filter(|i| e.admit(&format!("s{i}"), left).unwrap().worker == 0)
            .count();
        assert!((400..600).contains(&on_first), "{on_first} of 1000");
        for i in 0..50 {
            let id = format!("s{i}");
            let w = e.admit(&id, left).unwrap().worker;
            assert!((0..5).all(|_| e.admit(&id, left).unwrap().worker == w));
        }
    }

    #[test]
    fn zero_threads_means_one_worker_per_core() {
        let cores = std::thread::available_parallelism().unwrap().get();
        assert_eq!(engine(0).workers(), cores);
    }
}
