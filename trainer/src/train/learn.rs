//! The learning steps of a [`Run`], which its driver (`drive.rs`) runs
//! phase by phase: behaviour-cloning updates, DAgger rounds, a replay
//! method's learning (rollouts and updates interleaved) and an on-policy
//! method's rounds, each finished episode logged and fed to the curriculum.

use std::io::Write;
use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use sim::episode_seed;
use sim::Outcome;

use crate::learner::{Batch, Step, UpdateStats};
use crate::rollout::{Controller, EpisodeSpec, Finished, Fleet, Teacher};

use super::{Collect, Flow, Rollouts, Run};

impl Run {
    pub(super) fn sample_update(&mut self, step: Step) -> anyhow::Result<UpdateStats> {
        let a = &self.cfg.algorithm;
        let segments = self.replay.sample(
            &mut self.rng,
            self.cfg.segments_per_update(),
            a.segment,
            self.cfg.burn_in(),
        );
        let batch = Batch::new(&self.replay, &segments, &candle_core::Device::Cpu)?;
        self.learner.update(&batch, step)
    }

    pub(super) fn log_update(&mut self, s: &UpdateStats) -> anyhow::Result<()> {
        writeln!(
            self.files.updates,
            "{},{},{:.1},{:.5},{:.5},{:.5},{:.4},{:.3},{:.3},{:.3},{:.3}",
            self.learner.updates(),
            self.env_steps,
            self.started.elapsed().as_secs_f64(),
            s.critic_loss,
            s.actor_loss,
            s.bc_loss,
            s.q_policy,
            s.log_prob,
            s.grad_norms[0],
            s.grad_norms[1],
            s.grad_norms[2]
        )?;
        Ok(())
    }

    /// Seconds of training over every invocation of the run.
    pub(super) fn train_s(&self) -> f64 {
        self.train_s_before + self.started.elapsed().as_secs_f64()
    }

    /// Whether the run's budget is spent ([`ScheduleConfig::spent`]).
    ///
    /// [`ScheduleConfig::spent`]: crate::config::ScheduleConfig::spent
    pub(super) fn budget_spent(&self) -> bool {
        self.cfg
            .schedule
            .spent(self.learner.updates(), self.env_steps, self.train_s())
    }

    /// Whether this invocation's wall-clock limit is reached.
    pub(super) fn out_of_time(&self) -> bool {
        let limit = self.cfg.schedule.time_limit_s;
        limit > 0 && self.started.elapsed().as_secs() >= limit
    }

    /// Up to `updates` behaviour-cloning updates on the replay,
    /// `observer` asked after each whether to go on.
    pub(super) fn pretrain(
        &mut self,
        updates: u64,
        mut observer: impl FnMut(&Run) -> Flow,
    ) -> anyhow::Result<()> {
        for _ in 0..updates {
            let s = self.sample_update(Step::Clone)?;
            if self.learner.updates().is_multiple_of(25) {
                self.log_update(&s)?;
                self.progress.set_message(format!(
                    "pretrain (cloning) bc {:.4} critic {:.4}",
                    s.bc_loss, s.critic_loss
                ));
            }
            self.progress.set_position(self.learner.updates());
            if observer(self) == Flow::Stop {
                break;
            }
        }
        Ok(())
    }

    /// One DAgger round: `data.dagger_episodes` episodes of the current
    /// policy (deterministic, as it is evaluated and served), each tick
    /// labelled with the scripted escort's answer, logged and added to the
    /// replay, so the next cloning updates correct the policy on the states
    /// it reaches itself rather than only on the scripted escort's.
    pub(super) fn dagger_round(&mut self, round: u32) -> anyhow::Result<()> {
        let n = self.cfg.data.dagger_episodes;
        self.progress.set_message(format!(
            "DAgger round {}: {n} labelled policy episodes",
            round + 1
        ));
        let specs: Vec<EpisodeSpec> = (0..n)
            .map(|_| self.next_episode(Controller::Policy, true))
            .collect();
        let policy = self.learner.snapshot()?;
        let mut fleet = Fleet::over(self.scenarios.clone(), self.cfg.data.envs.max(8));
        let mut finished = Vec::with_capacity(n);
        fleet.run_all(specs, &policy, |f| finished.push(f))?;
        self.env_steps += fleet.env_steps();
        let wins = finished
            .iter()
            .filter(|f| f.summary.outcome == Some(Outcome::Success))
            .count();
        tracing::info!(
            round = round + 1,
            episodes = n,
            wins,
            "DAgger round collected"
        );
        for f in finished {
            self.finish_episode(f)?;
        }
        Ok(())
    }

    /// Actor-critic learning until `until` updates are done: with
    /// [`Rollouts::Simulator`], simulator episodes (the policy with
    /// exploration, snapshotted every 50 updates, and scripted
    /// demonstrations) step between updates and land in the replay; with
    /// [`Rollouts::LoggedOnly`], updates only. `observer` is asked after
    /// each update whether to go on. The rollouts in flight carry over to
    /// the next call.
    pub(super) fn learn(
        &mut self,
        until: u64,
        mut observer: impl FnMut(&Run) -> Flow,
    ) -> anyhow::Result<()> {
        let mut c = match self.collect.take() {
            Some(c) => c,
            None => Collect {
                policy: self.learner.snapshot()?,
                fleet: Fleet::over(self.scenarios.clone(), self.cfg.data.envs),
                explore: StdRng::seed_from_u64(self.opts.seed ^ 0xe4b1),
                steps_since: 0,
                t0: Instant::now(),
                steps0: self.env_steps,
                updates0: self.learner.updates(),
                rl_start: self.learner.updates(),
            },
        };
        c.fleet
            .set_exploration(self.cfg.exploration(self.learner.updates()));
        while self.learner.updates() < until {
            if self.opts.rollouts == Rollouts::Simulator {
                while c.fleet.free() > 0 {
                    let demo = self.rng.random_bool(self.cfg.data.demo_fraction);
                    let controller = if demo {
                        Controller::teacher()
                    } else {
                        Controller::Policy
                    };
                    let spec = self.next_episode(controller, self.cfg.data.label_rollouts);
                    c.fleet.start(spec, &c.policy)?;
                }
                let finished = c.fleet.step(&c.policy, Some(&mut c.explore))?;
                self.env_steps += c.fleet.running() as u64 + finished.len() as u64;
                for f in finished {
                    self.finish_episode(f)?;
                }
                c.steps_since += 1;
                if c.steps_since < self.cfg.data.steps_per_update {
                    continue;
                }
                c.steps_since = 0;
            }
            let rl = self.learner.updates() - c.rl_start;
            let s = self.sample_update(self.learner.rl_step(rl))?;
            if self.learner.updates().is_multiple_of(25) {
                self.log_update(&s)?;
                let dt = c.t0.elapsed().as_secs_f64().max(1e-9);
                self.progress.set_message(format!(
                    "{} | {:.0} env-steps/s {:.2} updates/s | critic {:.4} q {:.3} bc {:.4} | replay {}",
                    self.curriculum.stage().name(),
                    (self.env_steps - c.steps0) as f64 / dt,
                    (self.learner.updates() - c.updates0) as f64 / dt,
                    s.critic_loss,
                    s.q_policy,
                    s.bc_loss,
                    self.replay.transitions()
                ));
            }
            self.progress.set_position(self.learner.updates());
            if self.opts.rollouts == Rollouts::Simulator
                && self.learner.updates().is_multiple_of(50)
            {
                c.policy = self.learner.snapshot()?;
                c.fleet
                    .set_exploration(self.cfg.exploration(self.learner.updates()));
            }
            if observer(self) == Flow::Stop {
                break;
            }
        }
        self.collect = Some(c);
        Ok(())
    }

    /// One round: `episodes` policy episodes with sampled actions, all at
    /// once, then the method's round on them (and only them).
    pub(super) fn round(&mut self, episodes: usize) -> anyhow::Result<()> {
        let policy = self.learner.snapshot()?;
        let mut fleet = Fleet::over(self.scenarios.clone(), episodes);
        for _ in 0..episodes {
            let spec = self.next_episode(Controller::Policy, false);
            fleet.start(spec, &policy)?;
        }
        // Seeded by the episodes so far, so a resumed run draws what an
        // uninterrupted one would.
        let mut explore = StdRng::seed_from_u64(self.opts.seed ^ 0xe4b1 ^ (self.episodes << 20));
        let mut round = crate::replay::Replay::new(
            self.cfg.data.replay_transitions,
            self.cfg.data.replay_bytes,
        );
        let (mut wins, mut played) = (0u32, 0u32);
        while fleet.running() > 0 {
            let finished = fleet.step(&policy, Some(&mut explore))?;
            self.env_steps += fleet.running() as u64 + finished.len() as u64;
            for mut f in finished {
                played += 1;
                wins += u32::from(f.summary.outcome == Some(Outcome::Success));
                if let Some(ep) = f.stored.take() {
                    round.push(ep)?;
                }
                self.finish_episode(f)?;
            }
        }
        let t0 = Instant::now();
        let s = self.learner.round(&round, &mut self.rng)?;
        let (updates, env_steps, train_s) =
            (self.learner.updates(), self.env_steps, self.train_s());
        writeln!(
            self.files.ppo()?,
            "{},{},{:.1},{},{:.5},{:.5},{:.4},{:.5},{:.4},{:.5},{:.3},{:.1}",
            updates,
            env_steps,
            train_s,
            s.transitions,
            s.policy_loss,
            s.value_loss,
            s.entropy,
            s.approx_kl,
            s.clip_fraction,
            s.advantage_std,
            f64::from(wins) / f64::from(played.max(1)),
            t0.elapsed().as_secs_f64()
        )?;
        self.progress.set_position(self.env_steps);
        self.progress.set_message(format!(
            "{} | round won {wins}/{played} | kl {:.4} clip {:.3} entropy {:.2} value {:.5} | {} updates",
            self.curriculum.stage().name(),
            s.approx_kl,
            s.clip_fraction,
            s.entropy,
            s.value_loss,
            self.learner.updates()
        ));
        Ok(())
    }

    /// The run's next training episode, recorded for the replay: its
    /// opponent drawn from the curriculum, its seed the next of the run's,
    /// driven by `controller`, with the teacher's DAgger labels when `label`.
    fn next_episode(&mut self, controller: Controller, label: bool) -> EpisodeSpec {
        let spec = EpisodeSpec {
            opponent: self.curriculum.opponent(&mut self.rng),
            seed: episode_seed(self.opts.seed, self.next_seed),
            controller,
            record: true,
            labeller: label.then(Teacher::labeller),
        };
        self.next_seed += 1;
        spec
    }

    pub(super) fn finish_episode(&mut self, f: Finished) -> anyhow::Result<()> {
        let won = f.summary.outcome == Some(Outcome::Success);
        self.episodes += 1;
        writeln!(
            self.files.episodes,
            "{},{},{},{},{},{:?},{:.2},{},{:.3}",
            self.episodes,
            self.learner.updates(),
            self.env_steps,
            f.spec.controller.name(),
            f.spec.opponent.name,
            f.summary.outcome,
            f.summary.damage,
            f.summary.steps,
            f.summary.episode_return
        )?;
        if f.spec.controller.is_policy() {
            if let Some(adv) = self.curriculum.record(&f.spec.opponent, won) {
                tracing::info!(
                    from = adv.from.name(),
                    to = adv.to.name(),
                    win_rate = adv.win_rate,
                    "curriculum advance"
                );
                let line = serde_json::json!({
                    "update": self.learner.updates(),
                    "env_steps": self.env_steps,
                    "advance": adv,
                });
                writeln!(self.files.curriculum, "{line}")?;
            }
        }
        if let Some(ep) = f.stored {
            self.replay.push(ep)?;
        }
        Ok(())
    }
}
