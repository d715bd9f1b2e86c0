//! The learning loop of `trainer serve`: start or resume the run, take in
//! what arrived (uploads first, then the watched directory), learn a
//! cycle, evaluate and publish its checkpoint, repeat until stopped.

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

    fn observer(shared: &ServeState) -> impl FnMut(&Run) -> Flow + '_ {
        move |run: &Run| {
            shared.status().counters = run.counters();
            Flow::stop_if(shared.stop.load(Ordering::Relaxed))
        }
    }

    fn publish(&self, run: &Run, cycles: u64) {
        let mut s = self.shared.status();
        s.counters = run.counters();
        s.last_checkpoint = run.last_checkpoint().cloned();
        s.last_push = run.last_push().cloned();
        s.cycles = cycles;
    }

    /// Starts or resumes the run, then learns in cycles until stopped.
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
        if resume.is_none() {
            self.set_phase(Phase::Pretraining);
            run.cloning_phases(Self::observer(&self.shared), false)?;
        }
        let logged_only = self.opts.run.rollouts == train::Rollouts::LoggedOnly;
        let mut fresh_data = true;
        let mut cycles = 0u64;
        while !self.stopped() {
            let new = self.collect(Duration::ZERO);
            if !new.is_empty() {
                let n = run.add_logged(new)?;
                tracing::info!(episodes = n, "new logged episodes in the replay");
                fresh_data = true;
            }
            if logged_only && !fresh_data {
                // Nothing new to learn from: wait for episodes.
                self.set_phase(Phase::WaitingForEpisodes);
                let new = self.collect(self.opts.poll);
                if !new.is_empty() {
                    run.add_logged(new)?;
                    fresh_data = true;
                }
                continue;
            }
            fresh_data = false;
            self.set_phase(Phase::Learning);
            let until = run.counters().updates + self.opts.updates_per_cycle;
            run.learn(until, Self::observer(&self.shared))?;
            if self.stopped() {
                break;
            }
            self.set_phase(Phase::Evaluating);
            let dir = run.evaluate_and_checkpoint()?;
            cycles += 1;
            self.publish(&run, cycles);
            tracing::info!(cycle = cycles, checkpoint = %dir.display(), "cycle done");
            if self.opts.cycles.is_some_and(|c| cycles >= c) {
                tracing::info!("{cycles} cycles done; stopping");
                break;
            }
        }
        self.set_phase(Phase::Stopping);
        Ok(())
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
