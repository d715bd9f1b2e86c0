//! The application core: what the service does with a tick, on domain types
//! only. The gRPC adapters (`server` for `PolicyService`, `admin` for
//! `PolicyAdmin`) decode a request, make one call here and encode the
//! result; nothing here knows protobuf.
//!
//! [`App::act`] runs one tick in this order, one step after the other:
//!
//! 1. the swarm's session is found or opened (`Sessions::open`), pinned to
//!    the version that served when its episode began: every later step of
//!    the tick uses that version, whatever was loaded since;
//! 2. under one lock of the swarm's guard ([`SwarmGuard::step`]): the tick
//!    is validated against the episode (a refused tick stops here and moves
//!    nothing), then the safety monitor and anomaly flag take it, then the
//!    operator's override is applied, and a forced answer computed (the
//!    defensive posture, or station keeping for a hold);
//! 3. forced: the tick is recorded in the session's window and the forced
//!    answer goes out (`OPERATOR_HOLD` or `DEFENSIVE_OVERRIDE`), no forward;
//! 4. else, if the engine admits it in the time left, the tick is recorded
//!    and the model answers (`NORMAL`), or, when it cannot in time, the
//!    defensive posture does (`FALLBACK`; the one path that takes the
//!    guard's lock a second time);
//! 5. the answer is kept as the swarm's last ([`LastAnswer`], for `GetSwarm`).
//!
//! [`LastAnswer`]: crate::monitor::LastAnswer
//!
//! [`SwarmGuard::step`]: crate::monitor::SwarmGuard::step

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use domain::tactics::Tasking;
use domain::{Action, AttentionRequest, EscortAttention, SwarmMode, SwarmTick};

use crate::canary::{Canary, CanaryPolicy, Outcome as EpisodeOutcome, Phase, Report};
use crate::config::ServiceConfig;
use crate::engine::{BatchConfig, Engine, Outcome};
use crate::error::{AdminError, ServiceError};
use crate::models::{meta_of, LoadReport, Loaded, Models, ReloadConfig, VersionMeta};
use crate::monitor::{Cause, Transition};
use crate::operator::{Alert, AlertKind, Alerts, Order, Overrides, Target};
use crate::sessions::{Ended, Eviction, Opened, Sessions};
use wire::lock;
use wire::unix_ms;

/// The service's application state, shared by every call: sessions, the
/// inference engine, the model registry, operator overrides and alerts.
#[derive(Debug)]
pub struct App {
    cfg: ServiceConfig,
    sessions: Sessions,
    engine: Engine,
    models: Models,
    overrides: Overrides,
    alerts: Alerts,
    watch_polls: AtomicU64,
    /// The running canary, or the last one (its report).
    canary: std::sync::Mutex<Option<Canary>>,
    /// Loads, rollbacks and canary starts, one at a time.
    version_changes: tokio::sync::Mutex<()>,
}

/// What an operator orders a running canary to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CanaryOrder {
    /// Serve the candidate to every new episode now.
    Promote,
    /// Withdraw the candidate now.
    Abort,
    /// Add this much to the time limit.
    Extend(Duration),
}

/// The answer to one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// One action per escort, in the tick's order.
    pub actions: Vec<Action>,
    /// The mode the swarm was answered in.
    pub mode: SwarmMode,
    /// The model version that produced it (or that was serving, for a
    /// deterministic answer).
    pub version: String,
    /// Ticks in the actor's window after this one (0: not recorded).
    pub window_fill: u32,
    /// Per escort, the policy's attention behind the actions, when the
    /// call asked and the model answered; empty otherwise.
    pub attention: Vec<EscortAttention>,
}

impl App {
    /// Builds the shared state and starts the inference workers, warmed up
    /// on `model`, the checkpoint at `cfg.checkpoint`.
    pub fn new(cfg: ServiceConfig, model: Loaded) -> anyhow::Result<Arc<Self>> {
        let source = cfg.checkpoint.display().to_string();
        let meta = match policy::checkpoint::read_manifest(&cfg.checkpoint) {
            Ok(m) if m.version == model.version => meta_of(&m, &cfg.checkpoint, source),
            _ => VersionMeta {
                version: model.version.clone(),
                parent: None,
                step: 0,
                weights_sha256: String::new(),
                weights_bytes: 0,
                source,
                loaded_unix_ms: unix_ms(),
                architecture: model.policy.config().name.clone(),
            },
        };
        metrics::gauge!("picket_model_info", "version" => model.version.clone()).set(1.0);
        // The start-up version was loaded before the metrics recorder existed.
        metrics::gauge!("picket_versions_loaded").set(crate::models::versions_in_memory() as f64);
        let models = Models::new(
            model,
            meta,
            ReloadConfig {
                keep: cfg.keep_versions,
                warmup_budget: Duration::from_millis(cfg.warmup_budget_ms),
                nice: cfg.reload_nice,
            },
        );
        let engine = Engine::start(
            BatchConfig {
                max_swarms: cfg.max_batch_swarms,
                window: Duration::from_micros(cfg.batch_window_us),
                max_queued: cfg.max_queued,
                threads: cfg.inference_threads,
                overload_wait: Duration::from_millis(cfg.budget_ms) / 2,
            },
            &models.current(),
        )
        .context("cannot start inference workers")?;
        Ok(Arc::new(Self {
            sessions: Sessions::new(
                cfg.max_sessions,
                Duration::from_secs_f64(cfg.version_drain_s),
                cfg.monitor.clone(),
                cfg.anomaly.clone(),
                cfg.defense.clone(),
            ),
            alerts: Alerts::new(cfg.alert_buffer),
            overrides: Overrides::default(),
            cfg,
            engine,
            models,
            watch_polls: AtomicU64::new(0),
            canary: std::sync::Mutex::new(None),
            version_changes: tokio::sync::Mutex::new(()),
        }))
    }

    /// Live sessions.
    pub fn live_sessions(&self) -> usize {
        self.sessions.len()
    }

    /// The version new episodes start on.
    pub fn version(&self) -> String {
        self.models.current().version.clone()
    }

    /// The configuration.
    pub fn config(&self) -> &ServiceConfig {
        &self.cfg
    }

    /// The model registry.
    pub fn models(&self) -> &Models {
        &self.models
    }

    /// The alert hub.
    pub fn alerts(&self) -> &Alerts {
        &self.alerts
    }

    /// The sessions.
    pub fn sessions(&self) -> &Sessions {
        &self.sessions
    }

    /// Polls of the watched checkpoint directory completed so far (0 when
    /// nothing is watched); also `picket_watch_polls_total`.
    pub fn watch_polls(&self) -> u64 {
        self.watch_polls.load(Ordering::Acquire)
    }

    /// Counts one completed poll of the watched directory (its loads done).
    pub(crate) fn watch_polled(&self) {
        self.watch_polls.fetch_add(1, Ordering::AcqRel);
        metrics::counter!("picket_watch_polls_total").increment(1);
    }

    /// The operator override in force for `swarm`.
    pub fn override_for(&self, swarm: &str) -> Option<Order> {
        self.overrides.get(swarm)
    }

    fn alert(&self, kind: AlertKind, swarm_id: &str, damage_rate: f64, message: String) {
        self.alerts.raise(Alert {
            kind,
            swarm_id: swarm_id.to_string(),
            model_version: self.version(),
            damage_rate,
            message,
            unix_ms: unix_ms(),
        });
    }

    /// Loads, validates and swaps in the checkpoint at `dir` (with a
    /// canary policy: loads it as the candidate of a canary instead), with
    /// alerts and metrics either way.
    pub async fn load_dir(
        &self,
        dir: &std::path::Path,
        source: String,
        canary: Option<CanaryPolicy>,
    ) -> Result<LoadReport, AdminError> {
        let _one = self.version_changes.lock().await;
        self.no_canary_running()?;
        if let Some(p) = &canary {
            p.validate().map_err(AdminError::BadRequest)?;
        }
        let started = Instant::now();
        let result = self
            .models
            .load_dir(dir, source.clone(), canary.is_none())
            .await;
        match &result {
            Ok((r, loaded)) => {
                metrics::counter!("picket_reloads_total", "result" => "ok").increment(1);
                metrics::histogram!("picket_reload_seconds")
                    .record(started.elapsed().as_secs_f64());
                match canary {
                    None => {
                        metrics::gauge!("picket_model_info", "version" => r.previous.clone())
                            .set(0.0);
                        metrics::gauge!("picket_model_info", "version" => r.meta.version.clone())
                            .set(1.0);
                        self.alert(
                            AlertKind::VersionChanged,
                            "",
                            0.0,
                            format!(
                                "serving {} (was {}) from {source}: load {:.0} ms, warm-up {:.0} ms",
                                r.meta.version, r.previous, r.load_ms, r.warmup_ms
                            ),
                        );
                    }
                    Some(policy) => {
                        let c = Canary::new(loaded.clone(), self.models.current(), policy);
                        let p = c.policy();
                        let message = format!(
                            "canary started: {} serves the new episodes of {:.1}% of the swarms, {} \
                             the rest, from {source}; guards {}; at least {} episodes an arm, at \
                             most {:.0} s, alpha {}, beta {}",
                            r.meta.version,
                            100.0 * p.share,
                            r.previous,
                            p.guards
                                .iter()
                                .map(|g| format!("{} +{}", g.metric.name(), g.max_degradation))
                                .collect::<Vec<_>>()
                                .join(", "),
                            p.min_episodes,
                            p.max_duration.as_secs_f64(),
                            p.alpha,
                            p.beta
                        );
                        *lock(&self.canary) = Some(c);
                        metrics::gauge!("picket_canary_running").set(1.0);
                        self.alert(AlertKind::Canary, "", 0.0, message);
                    }
                }
            }
            Err(e) => {
                metrics::counter!("picket_reloads_total", "result" => "refused").increment(1);
                self.alert(
                    AlertKind::LoadFailed,
                    "",
                    0.0,
                    format!("{source}: {e}; still serving {}", self.version()),
                );
            }
        }
        result.map(|(r, _)| r)
    }

    /// Refuses a version change while a canary runs.
    fn no_canary_running(&self) -> Result<(), AdminError> {
        match lock(&self.canary).as_ref() {
            Some(c) if c.phase() == Phase::Running => Err(AdminError::Conflict(format!(
                "a canary of {} against {} is running: promote or abort it first (ControlCanary)",
                c.candidate().version,
                c.incumbent().version
            ))),
            _ => Ok(()),
        }
    }

    /// Serves a kept version again.
    pub async fn rollback(&self, version: Option<&str>) -> Result<(String, String), AdminError> {
        let _one = self.version_changes.lock().await;
        self.no_canary_running()?;
        let (now, before) = self.models.rollback(version).await?;
        metrics::counter!("picket_rollbacks_total").increment(1);
        metrics::gauge!("picket_model_info", "version" => before.clone()).set(0.0);
        metrics::gauge!("picket_model_info", "version" => now.clone()).set(1.0);
        self.alert(
            AlertKind::VersionChanged,
            "",
            0.0,
            format!("rolled back: serving {now} (was {before})"),
        );
        Ok((now, before))
    }

    /// The version a new episode of `swarm_id` starts on: the canary's
    /// pick while one runs, else the serving one.
    fn version_for(&self, swarm_id: &str) -> Arc<Loaded> {
        match lock(&self.canary).as_ref() {
            Some(c) if c.phase() == Phase::Running => c.pick(swarm_id).clone(),
            _ => self.models.current(),
        }
    }

    /// The running canary's state, or the last one's.
    pub fn canary(&self) -> Option<Report> {
        lock(&self.canary).as_ref().map(Canary::report)
    }

    /// An operator's order to the running canary.
    pub async fn control_canary(
        &self,
        order: CanaryOrder,
        reason: &str,
    ) -> Result<Report, AdminError> {
        let _one = self.version_changes.lock().await;
        let mut slot = lock(&self.canary);
        let Some(c) = slot.as_mut().filter(|c| c.phase() == Phase::Running) else {
            return Err(AdminError::Conflict("no canary is running".into()));
        };
        let why = if reason.is_empty() {
            "no reason given".to_string()
        } else {
            reason.to_string()
        };
        match order {
            CanaryOrder::Promote => {
                c.decide_by_hand(Phase::Promoted, format!("promoted by an operator: {why}"));
                self.apply(c);
            }
            CanaryOrder::Abort => {
                c.decide_by_hand(Phase::Aborted, format!("aborted by an operator: {why}"));
                self.apply(c);
            }
            CanaryOrder::Extend(by) => {
                c.extend(by);
                self.alert(
                    AlertKind::Canary,
                    "",
                    0.0,
                    format!(
                        "canary of {} extended by {:.0} s by an operator: {why}",
                        c.candidate().version,
                        by.as_secs_f64()
                    ),
                );
            }
        }
        Ok(c.report())
    }

    /// Carries out a canary's decision: the candidate serves everyone, or
    /// it is withdrawn (its live episodes finish on it); alert and metrics.
    fn apply(&self, c: &Canary) {
        let r = c.report();
        match r.phase {
            Phase::Promoted => {
                self.models.promote(c.candidate());
                metrics::gauge!("picket_model_info", "version" => r.incumbent.clone()).set(0.0);
                metrics::gauge!("picket_model_info", "version" => r.candidate.clone()).set(1.0);
            }
            Phase::RolledBack | Phase::Aborted => self.models.withdraw(c.candidate()),
            Phase::Running => return,
        }
        metrics::counter!("picket_canary_decisions_total", "outcome" => r.phase.label())
            .increment(1);
        metrics::gauge!("picket_canary_running").set(0.0);
        let serving = if r.phase == Phase::Promoted {
            &r.candidate
        } else {
            &r.incumbent
        };
        self.alert(
            AlertKind::Canary,
            "",
            0.0,
            format!(
                "canary of {} against {} {} after {:.0} s ({} and {} episodes): {}; new episodes \
                 start on {serving}",
                r.candidate,
                r.incumbent,
                r.phase.label().replace('_', " "),
                r.elapsed.as_secs_f64(),
                r.episodes[1],
                r.episodes[0],
                r.reason
            ),
        );
    }

    /// Hands ended episodes to the running canary and lets it judge; drops
    /// them after every lock is released (the last episode of a version
    /// frees its weights).
    fn episodes_ended(&self, ended: Vec<Ended>) {
        // Most calls end no episode: no lock for them.
        if ended.is_empty() {
            return;
        }
        let mut slot = lock(&self.canary);
        if let Some(c) = slot.as_mut().filter(|c| c.phase() == Phase::Running) {
            for e in &ended {
                c.observe(&e.model, &e.tally);
            }
            if c.judge(Instant::now()).is_some() {
                self.apply(c);
            }
        }
        drop(slot);
        drop(ended);
    }

    /// Sets or releases an operator override.
    pub fn set_override(
        &self,
        target: &Target,
        order: Option<Order>,
        reason: &str,
    ) -> (usize, Option<Order>) {
        let result = self.overrides.set(target, order);
        let (swarm, whom) = match target {
            Target::Swarm(s) => (s.as_str(), format!("swarm {s}")),
            Target::All => ("", "all swarms".to_string()),
        };
        let what = match order {
            Some(Order::Defensive) => "defensive posture",
            Some(Order::Hold) => "hold",
            None => "release",
        };
        self.alert(
            AlertKind::Override,
            swarm,
            0.0,
            format!("operator override for {whom}: {what} ({reason})"),
        );
        result
    }

    /// One tick, answered by `deadline` (see the module doc for the order),
    /// the actor's tactical modality drawn under the fleet's `tasking`.
    /// Errors only for a tick its episode refuses, or overlapping calls
    /// for one swarm; everything else is an answer.
    pub async fn act(
        &self,
        tick: &SwarmTick,
        deadline: Instant,
        attention: Option<AttentionRequest>,
        tasking: Tasking,
    ) -> Result<Answer, ServiceError> {
        // The episode's version for the whole call: a new episode takes the
        // serving one, a live episode keeps the one it began on.
        let started = Instant::now();
        let mut opened = self
            .sessions
            .open(tick, || self.version_for(&tick.swarm_id));
        self.episodes_ended(std::mem::take(&mut opened.ended));
        let model = opened.model.clone();
        if opened.evicted == Some(Eviction::Bound) {
            metrics::counter!("picket_sessions_evicted_total", "reason" => "bound").increment(1);
        }
        if let Some(from) = &opened.moved_from {
            metrics::counter!("picket_sessions_moved_total").increment(1);
            if from.announce_drain() {
                self.alert(
                    AlertKind::VersionDrained,
                    "",
                    0.0,
                    format!(
                        "version {} has served no new episode for more than {:.0} s: its live \
                         episodes move to {} at their next tick, their windows restarting \
                         (first: swarm {})",
                        from.version, self.cfg.version_drain_s, model.version, tick.swarm_id
                    ),
                );
            }
        }
        metrics::gauge!("picket_sessions_live").set(self.sessions.len() as f64);
        let order = self.overrides.get(&tick.swarm_id);
        let step =
            lock(&opened.guard).step(tick, &model.policy.normalization().adversary, order)?;
        self.report_verdict(tick, &step.verdict);
        let answer = match step.forced {
            Some((mode, actions)) => {
                // The tick goes into the window, no forward runs.
                let window_fill = self
                    .sessions
                    .record(tick, tasking, &opened.session, deadline)
                    .await?
                    .map_or(0, |r| r.window_fill as u32);
                Answer {
                    actions,
                    mode,
                    version: model.version.clone(),
                    window_fill,
                    attention: Vec::new(),
                }
            }
            None => {
                let attend = attention.is_some();
                let (outcome, window_fill) =
                    self.infer(tick, tasking, &opened, deadline, attend).await?;
                if let Outcome::Failed(why) = &outcome {
                    tracing::error!(swarm = %tick.swarm_id, %why, "model failed; answering with the fallback");
                }
                match outcome {
                    Outcome::Actions(actions, loaded, weights) => Answer {
                        actions,
                        mode: SwarmMode::Normal,
                        version: loaded.version.clone(),
                        window_fill,
                        attention: match (weights, &attention) {
                            (Some(w), Some(request)) => tick
                                .escorts
                                .iter()
                                .zip(&w)
                                .map(|(e, w)| w.summary(e, &tick.attackers, request))
                                .collect(),
                            _ => Vec::new(),
                        },
                    },
                    Outcome::Skipped | Outcome::Failed(_) => Answer {
                        actions: lock(&opened.guard).defensive_actions(tick),
                        mode: SwarmMode::Fallback,
                        version: model.version.clone(),
                        window_fill,
                        attention: Vec::new(),
                    },
                }
            }
        };
        {
            let slow = started.elapsed() > Duration::from_millis(self.cfg.budget_ms) / 2;
            let mut last = lock(&opened.answer);
            last.mode = Some(answer.mode);
            last.version.clone_from(&answer.version);
            if answer.window_fill > 0 {
                last.window_fill = answer.window_fill;
            }
            if !answer.attention.is_empty() {
                last.attention.clone_from(&answer.attention);
                last.attention_tick = tick.tick;
            }
            last.tally
                .record(answer.mode, order.is_none(), tick.hvu.damage, slow);
        }
        Ok(answer)
    }

    /// The model's part of a tick, on the episode's version: admission (is there time for it?),
    /// recording in the window, the engine, the wait until `deadline`.
    /// `Skipped` when there is no time; the window fill either way (0 when
    /// the tick could not be recorded).
    async fn infer(
        &self,
        tick: &SwarmTick,
        tasking: Tasking,
        opened: &Opened,
        deadline: Instant,
        attend: bool,
    ) -> Result<(Outcome, u32), ServiceError> {
        let left = deadline.saturating_duration_since(Instant::now());
        let admitted = match self.engine.admit(&tick.swarm_id, left) {
            Ok(a) => a,
            Err(shed) => {
                metrics::counter!("picket_act_shed_total", "reason" => shed.label()).increment(1);
                tracing::debug!(swarm = %tick.swarm_id, reason = shed.label(), "no room for the model; fallback, tick not recorded");
                return Ok((Outcome::Skipped, 0));
            }
        };
        let Some(r) = self
            .sessions
            .record(tick, tasking, &opened.session, deadline)
            .await?
        else {
            tracing::debug!(swarm = %tick.swarm_id, "session busy past the deadline; fallback, tick not recorded");
            return Ok((Outcome::Skipped, 0));
        };
        let outcome = match self.engine.submit(
            admitted,
            opened.session.clone(),
            opened.model.clone(),
            r.seq,
            deadline,
            attend,
        ) {
            // An answer that is ready only after the deadline is not used
            // (`timeout_at` hands over a ready value even past it): the
            // call was promised its answer by then, and a fast worker can
            // finish a job whose deadline had already passed at submission.
            Ok(rx) => match tokio::time::timeout_at(deadline.into(), rx).await {
                Ok(Ok(outcome)) if Instant::now() <= deadline => outcome,
                Ok(Ok(_)) | Ok(Err(_)) | Err(_) => Outcome::Skipped,
            },
            Err(e) => {
                tracing::warn!(swarm = %tick.swarm_id, reason = ?e, "inference queue refused the tick");
                Outcome::Skipped
            }
        };
        Ok((outcome, r.window_fill as u32))
    }

    fn report_verdict(&self, tick: &SwarmTick, v: &crate::monitor::Verdict) {
        match v.transition {
            Some(Transition::Engaged(Cause::DamageRate(rate))) => self.alert(
                AlertKind::MonitorEngaged,
                &tick.swarm_id,
                rate,
                format!(
                    "HVU damage rate {rate:.2}/s above {:.2}/s at tick {}: defensive posture forced",
                    self.cfg.monitor.engage_rate, tick.tick
                ),
            ),
            Some(Transition::Engaged(Cause::UnansweredThreat {
                track_id,
                distance_m,
            })) => self.alert(
                AlertKind::MonitorEngaged,
                &tick.swarm_id,
                v.rate.unwrap_or(0.0),
                format!(
                    "attacker track {track_id} {distance_m:.0} m from the HVU with no escort \
                     within {:.0} m at tick {}: defensive posture forced",
                    self.cfg.monitor.cover_radius_m, tick.tick
                ),
            ),
            Some(Transition::Released(rate)) => self.alert(
                AlertKind::MonitorReleased,
                &tick.swarm_id,
                rate,
                format!(
                    "HVU damage rate {rate:.2}/s below {:.2}/s{} for {:.1} s at tick {}: released",
                    self.cfg.monitor.release_rate,
                    if self.cfg.monitor.threat_radius_m > 0.0 {
                        ", with no unanswered attacker,"
                    } else {
                        ""
                    },
                    self.cfg.monitor.hold_s,
                    tick.tick
                ),
            ),
            None => {}
        }
        if let Some(raised) = v.anomaly {
            self.alert(
                AlertKind::Anomaly,
                &tick.swarm_id,
                v.rate.unwrap_or(0.0),
                if raised {
                    format!(
                        "attacker behaviour beyond {} sigma of the checkpoint's statistics",
                        self.cfg.anomaly.sigma
                    )
                } else {
                    "attacker behaviour back within the checkpoint's statistics".to_string()
                },
            );
        }
    }

    /// Ends `episode_id` of `swarm_id` (with the outcome its client
    /// reported, if it did): the ticks it served, or `None` when that
    /// episode has no session.
    pub async fn end_episode(
        &self,
        swarm_id: &str,
        episode_id: &str,
        outcome: Option<EpisodeOutcome>,
    ) -> Option<u64> {
        let (ticks, mut ended) = self.sessions.end(swarm_id, episode_id).await?;
        metrics::gauge!("picket_sessions_live").set(self.sessions.len() as f64);
        ended.tally.outcome = outcome;
        self.episodes_ended(vec![ended]);
        Some(ticks)
    }

    /// Frees idle sessions (a canary takes their episodes) and lets a
    /// running canary check its time limit; returns how many were freed.
    pub fn sweep(&self) -> usize {
        let ended = self.sessions.sweep(self.cfg.idle_timeout());
        let n = ended.len();
        if n > 0 {
            metrics::counter!("picket_sessions_evicted_total", "reason" => "idle")
                .increment(n as u64);
            tracing::info!(freed = n, "idle sessions freed");
        }
        metrics::gauge!("picket_sessions_live").set(self.sessions.len() as f64);
        self.episodes_ended(ended);
        n
    }
}
