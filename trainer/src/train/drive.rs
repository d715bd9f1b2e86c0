//! The one driver of a run ([`Run::drive`]): it walks the [`Phase`]s a
//! [`Plan`] hands it, one after another, and runs each the same way
//! whichever command asked. `trainer train` (and `trainer tables`, which
//! trains through it) walks [`TrainPlan`]; `trainer serve` walks its cycles
//! (`crate::serve`'s plan, which takes in uploaded episodes between them).
//! Both start with the phases the run's configuration lists
//! ([`Run::start_phases`]).
//!
//! The demonstrations a run starts from are [`Run::start`]'s warm start
//! (the normalization is measured on them, so they come before the
//! learner); a method's own schedule inside its learning (the actor-critic's
//! critic warm-up, its decaying cloning weight) is the method's
//! ([`crate::learner::Method::step_at`]).

use std::collections::VecDeque;

use crate::learner::Experience;

use super::{Flow, Rollouts, Run};

/// One phase of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    /// `updates` behaviour-cloning updates on the replay, the actor's
    /// learning rate scaled by `lr_scale` (1 for pretraining, falling over
    /// the DAgger rounds as `data.dagger_lr_floor` says).
    Cloning {
        /// Updates to take.
        updates: u64,
        /// Factor on the actor's learning rate during the phase.
        lr_scale: f64,
    },
    /// DAgger round `round`: `data.dagger_episodes` episodes of the current
    /// policy, each tick labelled with the teacher's answer, into the replay.
    Dagger {
        /// The round, from 0.
        round: u32,
    },
    /// The method's own learning until the run has taken `until` updates,
    /// from the experience the method asks for ([`Experience`]): replay
    /// batches with simulator rollouts stepping between them, or whole
    /// rounds of the current policy's episodes.
    Learning {
        /// The run's update count at which the phase ends.
        until: u64,
    },
    /// Evaluation on the fixed seeds and a checkpoint
    /// ([`Run::evaluate_and_checkpoint`]); skipped when the run's last
    /// checkpoint is at this update count already (one checkpoint, and one
    /// evaluation, per update count).
    Checkpoint,
}

/// What a command makes of a run: the phases in its order, and when to stop
/// inside one.
pub trait Plan {
    /// The next phase, or `None` when the run is over. `run` is as the last
    /// phase left it; a plan may take in new experience here.
    fn next(&mut self, run: &mut Run) -> anyhow::Result<Option<Phase>>;

    /// Asked inside `phase` after each update (and before each on-policy
    /// round): whether to go on.
    fn go_on(&mut self, run: &Run, phase: &Phase) -> Flow;
}

impl Run {
    /// `trainer train`: the run driven through [`TrainPlan`].
    pub(super) fn train(&mut self) -> anyhow::Result<()> {
        match self.learner.experience() {
            Experience::Replay => {
                self.progress.set_length(self.cfg.schedule.updates);
                self.progress.set_position(self.learner.updates());
            }
            Experience::Rounds { .. } => self.progress.set_length(self.cfg.schedule.env_steps),
        }
        let mut plan = TrainPlan::new(self);
        self.drive(&mut plan)?;
        if let Some(c) = &self.collect {
            let dt = c.t0.elapsed().as_secs_f64().max(1e-9);
            tracing::info!(
                env_steps_per_s = (self.env_steps - c.steps0) as f64 / dt,
                updates_per_s = (self.learner.updates() - c.updates0) as f64 / dt,
                "training loop finished"
            );
        }
        Ok(())
    }

    /// Runs the phases `plan` hands out until it has none left.
    pub fn drive(&mut self, plan: &mut dyn Plan) -> anyhow::Result<()> {
        while let Some(phase) = plan.next(self)? {
            let mut go_on = |run: &Run| plan.go_on(run, &phase);
            match phase {
                Phase::Cloning { updates, lr_scale } => {
                    tracing::info!(updates, lr_scale, "cloning");
                    self.learner.set_actor_lr_scale(lr_scale);
                    self.pretrain(updates, &mut go_on)?;
                    self.learner.set_actor_lr_scale(1.0);
                }
                Phase::Dagger { round } => self.dagger_round(round)?,
                Phase::Learning { until } => match self.learner.experience() {
                    Experience::Replay => self.learn(until, go_on)?,
                    Experience::Rounds { episodes } => {
                        while self.learner.updates() < until && go_on(self) == Flow::Continue {
                            self.round(episodes)?;
                        }
                    }
                },
                Phase::Checkpoint => {
                    let updates = self.learner.updates();
                    if self
                        .last_checkpoint
                        .as_ref()
                        .is_none_or(|(_, m)| m.step != updates)
                    {
                        self.evaluate_and_checkpoint()?;
                    }
                }
            }
        }
        Ok(())
    }

    /// The phases the configuration lists before the method's own learning,
    /// for a run whose method clones ([`crate::learner::Method::clones`];
    /// none for another method): behaviour cloning on the warm start, then
    /// per DAgger round (`data.dagger_rounds`, none without the simulator,
    /// whose episodes they are) the round and its cloning updates at a
    /// falling rate. With `checkpoints`, each cloning is followed by a
    /// checkpoint: the learning curve of the cloning phase, and `best`
    /// among its clones.
    ///
    /// A resumed run lists what its updates have not done yet: the cloning
    /// phases it finished are left out, one it was stopped in (by the time
    /// limit) is resumed for its remaining updates after its DAgger round
    /// is played again (the replay is not kept in a checkpoint, so the
    /// round's episodes are gone), and the rest follow. So a `cpu` run cut
    /// short in its rounds finishes them rather than spending the rest of
    /// its budget on the method's own updates. `trainer serve` lists them
    /// without checkpoints: a serve stopped while cloning has no checkpoint
    /// and clones again from the start when it restarts (a checkpoint would
    /// push a half clone to the fleet).
    pub fn start_phases(&self, checkpoints: bool) -> Vec<Phase> {
        let mut phases = Vec::new();
        if !self.learner.clones() {
            return phases;
        }
        let data = &self.cfg.data;
        let rounds = match self.opts.rollouts {
            Rollouts::Simulator => data.dagger_rounds,
            Rollouts::LoggedOnly => 0,
        };
        // Each cloning with what comes before it: (lead-in, updates, rate).
        let mut steps = vec![(Vec::new(), data.pretrain_updates, 1.0)];
        for round in 0..rounds {
            let mut lead = Vec::new();
            if checkpoints {
                lead.push(Phase::Checkpoint);
            }
            lead.push(Phase::Dagger { round });
            steps.push((lead, data.dagger_updates, data.dagger_lr_factor(round)));
        }
        let mut done = match self.opts.resume {
            Some(_) => self.learner.updates(),
            None => 0,
        };
        for (lead, updates, lr_scale) in steps {
            if self.opts.resume.is_some() && done >= updates {
                done -= updates;
                continue;
            }
            phases.extend(lead);
            phases.push(Phase::Cloning {
                updates: updates - done,
                lr_scale,
            });
            done = 0;
        }
        phases
    }
}

/// The plan of `trainer train` (and of `trainer tables`' variants): the
/// start phases with their checkpoints and a checkpoint after them, then
/// the method's learning in phases of `schedule.eval_every` updates, each
/// followed by a checkpoint, until the budget is spent or this
/// invocation's time limit is reached, and a last checkpoint. When the
/// time limit comes during the start phases, the rest of them is skipped.
pub struct TrainPlan {
    start: VecDeque<Phase>,
    every: u64,
    /// The end of the learning phase handed out last, until it is followed up.
    learning: Option<u64>,
    done: bool,
}

impl TrainPlan {
    /// The plan of `run`.
    pub fn new(run: &Run) -> Self {
        let mut start: VecDeque<Phase> = run.start_phases(true).into();
        start.push_back(Phase::Checkpoint);
        Self {
            start,
            every: run.cfg.schedule.eval_every.max(1),
            learning: None,
            done: false,
        }
    }
}

impl Plan for TrainPlan {
    fn next(&mut self, run: &mut Run) -> anyhow::Result<Option<Phase>> {
        if self.done {
            return Ok(None);
        }
        if run.out_of_time() {
            self.start.clear();
        }
        if let Some(phase) = self.start.pop_front() {
            return Ok(Some(phase));
        }
        let updates = run.learner.updates();
        if let Some(until) = self.learning.take() {
            if updates >= until && until.is_multiple_of(self.every) {
                return Ok(Some(Phase::Checkpoint));
            }
        }
        if !run.budget_spent() && !run.out_of_time() {
            let until = ((updates / self.every + 1) * self.every).min(run.cfg.schedule.updates);
            self.learning = Some(until);
            return Ok(Some(Phase::Learning { until }));
        }
        self.done = true;
        Ok(Some(Phase::Checkpoint))
    }

    fn go_on(&mut self, run: &Run, phase: &Phase) -> Flow {
        match phase {
            Phase::Learning { .. } => Flow::stop_if(run.out_of_time() || run.budget_spent()),
            _ => Flow::stop_if(run.out_of_time()),
        }
    }
}
