//! The learning side of `trainer serve`: start or resume the run, then
//! drive it (`train::Run::drive`, the driver `trainer train` uses too)
//! through its start phases and its cycles: take in what arrived (uploads
//! first, then the watched directory), learn a cycle, evaluate and publish
//! its checkpoint, repeat until stopped.

use std::collections::VecDeque;
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use super::store::Watcher;
use super::{Event, Intake, Phase, ServeOptions, ServeState};
use crate::replay::StoredEpisode;
use crate::train::{self, Flow, Run, TrainerState};

/// The learner thread's side: owns the [`Run`].
pub(super) struct LearnLoop {
    opts: ServeOptions,
    shared: Arc<ServeState>,
    events: mpsc::Receiver<Event>,
    watcher: Watcher,
    stopping: bool,
}

impl LearnLoop {
    /// The loop of the run `opts`, taking uploads from `events` and the
    /// directory's files from `watcher`.
    pub(super) fn new(
        opts: ServeOptions,
        shared: Arc<ServeState>,
        events: mpsc::Receiver<Event>,
        watcher: Watcher,
    ) -> Self {
        Self {
            opts,
            shared,
            events,
            watcher,
            stopping: false,
        }
    }

    fn stopped(&self) -> bool {
        self.stopping || self.shared.stop.load(Ordering::Relaxed)
    }

    fn set_phase(&self, phase: Phase) {
        self.shared.status().phase = phase;
    }

    /// Everything that arrived (uploads first, then the directory), as
    /// episodes; waits up to `wait` for the first upload when nothing did.
    fn collect(&mut self, wait: Duration) -> Vec<StoredEpisode> {
        let mut files: Vec<(String, Vec<StoredEpisode>)> = Vec::new();
        let first = if wait.is_zero() {
            self.events.try_recv().ok()
        } else {
            self.events.recv_timeout(wait).ok()
        };
        let mut next = first;
        while let Some(e) = next.take() {
            match e {
                Event::Uploaded(u) => files.push((u.name, u.episodes)),
                Event::Stop => self.stopping = true,
            }
            next = self.events.try_recv().ok();
        }
        files.extend(self.watcher.poll(&self.shared));
        let mut status = self.shared.status();
        let mut out = Vec::new();
        for (_, eps) in files {
            status.files_ingested += 1;
            status.episodes_ingested += eps.len() as u64;
            out.extend(eps);
        }
        out
    }

    fn publish(&self, run: &Run, cycles: u64) {
        let mut s = self.shared.status();
        s.counters = run.counters();
        s.last_checkpoint = run.last_checkpoint().cloned();
        s.last_push = run.last_push().cloned();
        s.cycles = cycles;
    }

    /// Starts or resumes the run, then drives it ([`Run::drive`]) through
    /// its start phases and its cycles ([`Cycles`]) until stopped.
    pub(super) fn run(mut self) -> anyhow::Result<()> {
        let out = self.opts.run.out.clone();
        let resume = train::latest_checkpoint(&out)?;
        self.shared.status().resumed_from.clone_from(&resume);
        // Two polls, so that every file already on disk is taken in.
        let mut logged = self.collect(Duration::ZERO);
        logged.extend(self.collect(self.opts.poll));
        let warm = self.opts.run.config.data.warmup_episodes > 0;
        if resume.is_none() && !warm {
            self.set_phase(Phase::WaitingForEpisodes);
            while logged.is_empty() && !self.stopped() {
                logged.extend(self.collect(self.opts.poll));
            }
        }
        if self.stopped() {
            return Ok(());
        }
        self.set_phase(Phase::Starting);
        match &resume {
            Some(dir) => tracing::info!("resuming from {}", dir.display()),
            None => tracing::info!("starting a fresh run"),
        }
        let mut opts = self.opts.run.clone();
        opts.resume.clone_from(&resume);
        opts.episodes_dir = None;
        let mut run = Run::start(opts, logged, indicatif::ProgressBar::hidden())?;
        self.shared.status().counters = run.counters();
        let mut cycles = Cycles {
            start: run.start_phases(false).into(),
            logged_only: self.opts.run.rollouts == train::Rollouts::LoggedOnly,
            fresh_data: true,
            last: None,
            cycles: 0,
            serve: self,
        };
        run.drive(&mut cycles)?;
        cycles.serve.set_phase(Phase::Stopping);
        Ok(())
    }
}

/// `trainer serve`'s plan: the run's start phases (cloning and DAgger
/// rounds, no checkpoint among them), then cycles of
/// `--updates-per-cycle` updates of learning and a checkpoint, the
/// episodes that arrived taken in before each cycle; a run that learns
/// from logged episodes only waits for new ones between cycles. Over when
/// stopped, or after `--cycles`.
struct Cycles {
    serve: LearnLoop,
    start: VecDeque<train::Phase>,
    logged_only: bool,
    /// Whether episodes arrived since the last cycle began.
    fresh_data: bool,
    last: Option<train::Phase>,
    cycles: u64,
}

impl Cycles {
    /// Takes in what arrived; `wait` for it at most.
    fn intake(&mut self, run: &mut Run, wait: Duration) -> anyhow::Result<()> {
        let new = self.serve.collect(wait);
        if !new.is_empty() {
            let n = run.add_logged(new)?;
            tracing::info!(episodes = n, "new logged episodes in the replay");
            self.fresh_data = true;
        }
        Ok(())
    }
}

impl train::Plan for Cycles {
    fn next(&mut self, run: &mut Run) -> anyhow::Result<Option<train::Phase>> {
        let last = self.last.take();
        if self.serve.stopped() {
            return Ok(None);
        }
        match last {
            Some(train::Phase::Learning { .. }) => {
                self.serve.set_phase(Phase::Evaluating);
                self.last = Some(train::Phase::Checkpoint);
                return Ok(self.last);
            }
            Some(train::Phase::Checkpoint) => {
                self.cycles += 1;
                self.serve.publish(run, self.cycles);
                if let Some((dir, _)) = run.last_checkpoint() {
                    tracing::info!(cycle = self.cycles, checkpoint = %dir.display(), "cycle done");
                }
                if self.serve.opts.cycles.is_some_and(|c| self.cycles >= c) {
                    tracing::info!("{} cycles done; stopping", self.cycles);
                    return Ok(None);
                }
            }
            _ => {}
        }
        if let Some(phase) = self.start.pop_front() {
            self.serve.set_phase(Phase::Pretraining);
            return Ok(Some(phase));
        }
        self.intake(run, Duration::ZERO)?;
        while self.logged_only && !self.fresh_data {
            // Nothing new to learn from: wait for episodes.
            self.serve.set_phase(Phase::WaitingForEpisodes);
            self.intake(run, self.serve.opts.poll)?;
            if self.serve.stopped() {
                return Ok(None);
            }
        }
        self.fresh_data = false;
        self.serve.set_phase(Phase::Learning);
        self.last = Some(train::Phase::Learning {
            until: run.counters().updates + self.serve.opts.updates_per_cycle,
        });
        Ok(self.last)
    }

    fn go_on(&mut self, run: &Run, _phase: &train::Phase) -> Flow {
        self.serve.shared.status().counters = run.counters();
        Flow::stop_if(self.serve.shared.stop.load(Ordering::Relaxed))
    }
}

/// The escort count and doctrine of the run `opts` would start or resume.
pub(super) fn intake_of(opts: &ServeOptions) -> anyhow::Result<Intake> {
    let cfg = match train::latest_checkpoint(&opts.run.out)? {
        Some(dir) => {
            let path = dir.join(train::STATE_JSON);
            let s: TrainerState = serde_json::from_slice(
                &std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?,
            )
            .with_context(|| format!("{} is not trainer state", path.display()))?;
            s.config
        }
        None => opts.run.config.clone(),
    };
    cfg.validate()?;
    Ok(Intake {
        escorts: sim::ScenarioMix::parse(&cfg.scenario)?
            .first()
            .config
            .num_escorts,
        tactics: cfg.model.tactics,
        limits: cfg.limits,
    })
}
