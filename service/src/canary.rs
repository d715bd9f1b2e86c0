//! The canary: a candidate version served to the new episodes of a share of
//! the swarms, judged against the incumbent on what matters at sea, and
//! promoted or rolled back by itself.
//!
//! - **Arms.** A swarm is in the candidate's arm when a stable hash of its
//!   id falls below the share ([`in_canary`]); versions are pinned per
//!   episode, so a swarm never switches version within an episode, and a
//!   swarm outside the share is never served by the candidate.
//! - **Evidence.** Each episode the service sees end (`EndEpisode`, a new
//!   episode of the swarm, an idle or bound eviction) gives one value in
//!   `[0, 1]` per guard [`Metric`], larger is worse, tallied from the same
//!   ticks the service answered ([`EpisodeTally`]); the outcome guards use
//!   only episodes whose client reported an outcome at `EndEpisode`.
//!   Episodes are the unit because they are independent; ticks within one
//!   are not.
//! - **The test.** Per guard, the difference `candidate - incumbent` of the
//!   arms' means gets an always-valid confidence interval, the normal
//!   mixture sequential probability ratio test's (Johari, Koomen, Pekelis
//!   and Walsh, "Always valid inference: continuous monitoring of A/B
//!   tests", Operations Research 2022): valid at every episode, so judging
//!   after each one does not inflate the error rates. The mixing variance is
//!   the guard's allowed degradation squared; each arm's variance is the
//!   sample variance with one pseudo-observation of the largest variance a
//!   `[0, 1]` value can have, so a few identical episodes do not claim
//!   certainty. With `G` guards: **roll back** as soon as some guard's
//!   interval at level `alpha / G` lies above its allowed degradation (the
//!   candidate is worse than allowed; `alpha` bounds rolling back a
//!   candidate that is not); **promote** once both arms have the minimum
//!   evidence and every guard's interval at level `beta / G` lies below its
//!   allowed degradation (`beta` bounds promoting one that is worse than
//!   allowed); at the time limit without either, roll back (no evidence of
//!   safety is not a reason to serve everyone).
//! - **Not persisted.** The state lives in the process: a service restarted
//!   mid-canary serves its configured checkpoint to every swarm and runs no
//!   canary (it never promotes across a restart).

use std::sync::Arc;
use std::time::{Duration, Instant};

use domain::SwarmMode;

use crate::models::Loaded;

/// A guard metric: one value in `[0, 1]` per finished episode, larger is worse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Metric {
    /// Share of the episode's ticks the safety monitor held in the defensive posture.
    MonitorEngaged,
    /// Share of the episode's ticks answered by the fallback.
    Fallback,
    /// Share of the HVU's 100 points of health lost during the episode.
    HvuDamage,
    /// 1 when the client reported a loss (HVU destroyed or time out), 0 for a win.
    EpisodeLost,
    /// 1 when the client reported the HVU destroyed.
    HvuDestroyed,
    /// Share of the episode's answers that took more than half the server's budget.
    Slow,
}

impl Metric {
    /// Every guard metric.
    pub const ALL: [Metric; 6] = [
        Metric::MonitorEngaged,
        Metric::Fallback,
        Metric::HvuDamage,
        Metric::EpisodeLost,
        Metric::HvuDestroyed,
        Metric::Slow,
    ];

    /// The name operators use (in `CanaryPolicy.guards`, metrics and alerts).
    pub fn name(self) -> &'static str {
        match self {
            Metric::MonitorEngaged => "monitor_engaged_share",
            Metric::Fallback => "fallback_share",
            Metric::HvuDamage => "hvu_damage",
            Metric::EpisodeLost => "episode_lost",
            Metric::HvuDestroyed => "hvu_destroyed",
            Metric::Slow => "slow_share",
        }
    }

    /// The metric called `name`; the error lists the names there are.
    pub fn parse(name: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == name)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|m| m.name()).collect();
                format!(
                    "unknown guard metric {name:?} (one of {})",
                    names.join(", ")
                )
            })
    }

    /// Its value for one finished episode; `None` when the episode says
    /// nothing about it (no tick, or no outcome reported).
    pub fn value(self, t: &EpisodeTally) -> Option<f64> {
        let share = |k: u64| (t.ticks > 0).then(|| k as f64 / t.ticks as f64);
        match self {
            Metric::MonitorEngaged => share(t.engaged),
            Metric::Fallback => share(t.fallback),
            Metric::Slow => share(t.slow),
            Metric::HvuDamage => t
                .damage_first
                .map(|first| (f64::from(t.damage_last - first) / 100.0).clamp(0.0, 1.0)),
            Metric::EpisodeLost => t.outcome.map(|o| f64::from(u8::from(o != Outcome::Won))),
            Metric::HvuDestroyed => t
                .outcome
                .map(|o| f64::from(u8::from(o == Outcome::HvuDestroyed))),
        }
    }
}

/// How an episode ended, as its client reported at `EndEpisode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The HVU reached its goal.
    Won,
    /// The HVU was destroyed.
    HvuDestroyed,
    /// Time ran out.
    Timeout,
}

/// One episode as the service answered it: what the guards are computed from.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeTally {
    /// Ticks answered.
    pub ticks: u64,
    /// Of them, held in the defensive posture by the safety monitor.
    pub engaged: u64,
    /// Of them, answered by the fallback.
    pub fallback: u64,
    /// Of them, answered after more than half the server's budget.
    pub slow: u64,
    /// The HVU's damage at the first tick answered.
    pub damage_first: Option<f32>,
    /// The HVU's damage at the last tick answered.
    pub damage_last: f32,
    /// What the client reported at `EndEpisode`, if it did.
    pub outcome: Option<Outcome>,
}

impl EpisodeTally {
    /// Counts one answered tick.
    pub fn record(&mut self, mode: SwarmMode, by_monitor: bool, hvu_damage: f32, slow: bool) {
        self.ticks += 1;
        self.engaged += u64::from(by_monitor && mode == SwarmMode::DefensiveOverride);
        self.fallback += u64::from(mode == SwarmMode::Fallback);
        self.slow += u64::from(slow);
        self.damage_first.get_or_insert(hvu_damage);
        self.damage_last = hvu_damage;
    }
}

/// One guard: a metric and how much worse the candidate may be on it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guard {
    /// The metric.
    pub metric: Metric,
    /// The largest allowed `candidate - incumbent` difference of its mean, in `[0, 1]`.
    pub max_degradation: f64,
}

/// What an operator asks of a canary.
#[derive(Debug, Clone, PartialEq)]
pub struct CanaryPolicy {
    /// Share of the swarms whose new episodes the candidate serves, in `(0, 1]`.
    pub share: f64,
    /// Finished episodes each arm needs before a promotion.
    pub min_episodes: u64,
    /// Answered ticks each arm needs before a promotion.
    pub min_ticks: u64,
    /// The guards (at least one, each metric once).
    pub guards: Vec<Guard>,
    /// Longest the canary may run before it is rolled back undecided.
    pub max_duration: Duration,
    /// Bound on rolling back a candidate no worse than allowed, in `(0, 0.5)`.
    pub alpha: f64,
    /// Bound on promoting a candidate worse than allowed, in `(0, 0.5)`.
    pub beta: f64,
}

impl CanaryPolicy {
    /// The guards a canary gets when its request names none. The
    /// allowance sets how long a promotion takes: showing a difference
    /// below `d` on a metric whose per-episode standard deviation is `s`
    /// takes about `25 s^2 / d^2` episodes per arm (HVU damage varies by
    /// about 0.3 an episode, so +0.1 takes about 200); a much worse
    /// candidate is rolled back after a handful whatever the allowance.
    pub fn default_guards() -> Vec<Guard> {
        [
            (Metric::MonitorEngaged, 0.05),
            (Metric::Fallback, 0.02),
            (Metric::HvuDamage, 0.1),
            (Metric::EpisodeLost, 0.1),
        ]
        .into_iter()
        .map(|(metric, max_degradation)| Guard {
            metric,
            max_degradation,
        })
        .collect()
    }

    /// Checks every setting; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.share > 0.0 && self.share <= 1.0) {
            return Err(format!("canary.share: {} is not in (0, 1]", self.share));
        }
        for (name, v) in [("alpha", self.alpha), ("beta", self.beta)] {
            if !(v > 0.0 && v < 0.5) {
                return Err(format!("canary.{name}: {v} is not in (0, 0.5)"));
            }
        }
        if self.min_episodes < 2 {
            return Err(format!(
                "canary.min_episodes: {} is below 2 (a variance needs two episodes)",
                self.min_episodes
            ));
        }
        if self.max_duration.is_zero() {
            return Err("canary.max_duration_s: must be positive".into());
        }
        if self.guards.is_empty() {
            return Err("canary.guards: at least one guard".into());
        }
        for (i, g) in self.guards.iter().enumerate() {
            if !(g.max_degradation >= 0.0 && g.max_degradation <= 1.0) {
                return Err(format!(
                    "canary.guards[{i}].max_degradation: {} is not in [0, 1]",
                    g.max_degradation
                ));
            }
            if self.guards[..i].iter().any(|h| h.metric == g.metric) {
                return Err(format!(
                    "canary.guards[{i}].metric: {} is guarded twice",
                    g.metric.name()
                ));
            }
        }
        Ok(())
    }
}

/// Whether `swarm_id` is in the candidate's arm of a canary at `share`: a
/// stable hash of the id (SipHash with fixed keys, the same in every
/// process of a build), so a swarm stays in its arm.
pub fn in_canary(swarm_id: &str, share: f64) -> bool {
    use std::hash::{Hash, Hasher};
    let mut h = std::hash::DefaultHasher::new();
    ("picket-canary", swarm_id).hash(&mut h);
    (h.finish() >> 11) as f64 / (1u64 << 53) as f64 >= 1.0 - share
}

/// Where a canary is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Serving its share, gathering evidence.
    Running,
    /// It serves everyone now.
    Promoted,
    /// Withdrawn: its swarms go back to the incumbent at their next episode.
    RolledBack,
    /// Stopped by an operator; the incumbent serves everyone.
    Aborted,
}

impl Phase {
    /// The name used in metrics, alerts and `GetCanary`.
    pub fn label(self) -> &'static str {
        match self {
            Phase::Running => "running",
            Phase::Promoted => "promoted",
            Phase::RolledBack => "rolled_back",
            Phase::Aborted => "aborted",
        }
    }
}

/// Running mean and sum of squared deviations (Welford).
#[derive(Debug, Clone, Copy, Default)]
struct Moments {
    n: u64,
    mean: f64,
    m2: f64,
}

impl Moments {
    fn push(&mut self, x: f64) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
    }

    /// Variance of the mean: the sample variance with one pseudo-observation
    /// of a `[0, 1]` value's largest variance (1/4), over `n`.
    fn variance_of_mean(&self) -> f64 {
        (self.m2 + 0.25) / self.n as f64 / self.n as f64
    }
}

/// One arm's evidence.
#[derive(Debug, Clone, Default)]
struct Arm {
    episodes: u64,
    ticks: u64,
    guards: Vec<Moments>,
}

/// Half-width of the always-valid `1 - level` interval of a difference of
/// means whose variance is `v`, under a normal mixture of variance `tau2`
/// (Johari et al. 2022): `sqrt(v (v + tau2) / tau2 * ln((v + tau2) / (v level^2)))`.
pub fn always_valid_half_width(v: f64, tau2: f64, level: f64) -> f64 {
    (v * (v + tau2) / tau2 * ((v + tau2) / (v * level * level)).ln()).sqrt()
}

/// One guard's evidence now.
#[derive(Debug, Clone, PartialEq)]
pub struct GuardReport {
    /// The guard.
    pub guard: Guard,
    /// Episodes that gave a value, incumbent and candidate.
    pub n: [u64; 2],
    /// The arms' means, incumbent and candidate.
    pub mean: [f64; 2],
    /// `candidate - incumbent`.
    pub difference: f64,
    /// Lower end of its always-valid interval at `alpha / G` (rolled back above the allowed degradation).
    pub lower: f64,
    /// Upper end of its always-valid interval at `beta / G` (promotable below it).
    pub upper: f64,
}

/// A canary's state, for `GetCanary` and alerts.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// The candidate's version.
    pub candidate: String,
    /// The incumbent's version.
    pub incumbent: String,
    /// Where it is.
    pub phase: Phase,
    /// Why it is there (the deciding guard, the time limit, the operator).
    pub reason: String,
    /// Its settings.
    pub policy: CanaryPolicy,
    /// Time since it started.
    pub elapsed: Duration,
    /// Time left before the limit (zero once decided).
    pub left: Duration,
    /// Finished episodes, incumbent and candidate.
    pub episodes: [u64; 2],
    /// Answered ticks of those episodes, incumbent and candidate.
    pub ticks: [u64; 2],
    /// Per guard.
    pub guards: Vec<GuardReport>,
}

/// A canary: its two versions, its evidence and where it is.
#[derive(Debug)]
pub struct Canary {
    candidate: Arc<Loaded>,
    incumbent: Arc<Loaded>,
    policy: CanaryPolicy,
    started: Instant,
    deadline: Instant,
    arms: [Arm; 2],
    phase: Phase,
    reason: String,
}

impl Canary {
    /// A running canary of `candidate` against `incumbent` (`policy` validated).
    pub fn new(candidate: Arc<Loaded>, incumbent: Arc<Loaded>, policy: CanaryPolicy) -> Self {
        let now = Instant::now();
        let arm = || Arm {
            guards: vec![Moments::default(); policy.guards.len()],
            ..Arm::default()
        };
        Self {
            candidate,
            incumbent,
            deadline: now + policy.max_duration,
            started: now,
            arms: [arm(), arm()],
            phase: Phase::Running,
            reason: "gathering evidence".into(),
            policy,
        }
    }

    /// The candidate.
    pub fn candidate(&self) -> &Arc<Loaded> {
        &self.candidate
    }

    /// The incumbent.
    pub fn incumbent(&self) -> &Arc<Loaded> {
        &self.incumbent
    }

    /// Its settings.
    pub fn policy(&self) -> &CanaryPolicy {
        &self.policy
    }

    /// Where it is.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The version a new episode of `swarm_id` starts on while it runs.
    pub fn pick(&self, swarm_id: &str) -> &Arc<Loaded> {
        if in_canary(swarm_id, self.policy.share) {
            &self.candidate
        } else {
            &self.incumbent
        }
    }

    /// Takes one finished episode of `version` (ignored unless it is one of
    /// the arms and the canary is running).
    pub fn observe(&mut self, version: &Arc<Loaded>, tally: &EpisodeTally) {
        if self.phase != Phase::Running || tally.ticks == 0 {
            return;
        }
        let i = if Arc::ptr_eq(version, &self.candidate) {
            1
        } else if Arc::ptr_eq(version, &self.incumbent) {
            0
        } else {
            return;
        };
        let arm = &mut self.arms[i];
        let label = if i == 1 { "candidate" } else { "incumbent" };
        arm.episodes += 1;
        arm.ticks += tally.ticks;
        for (g, m) in self.policy.guards.iter().zip(arm.guards.iter_mut()) {
            if let Some(x) = g.metric.value(tally) {
                m.push(x);
                metrics::gauge!("picket_canary_guard_mean", "arm" => label, "metric" => g.metric.name())
                    .set(m.mean);
            }
        }
        metrics::counter!("picket_canary_episodes_total", "arm" => label).increment(1);
    }

    /// The evidence per guard now.
    pub fn guards(&self) -> Vec<GuardReport> {
        let g = self.policy.guards.len() as f64;
        self.policy
            .guards
            .iter()
            .enumerate()
            .map(|(k, guard)| {
                let (a, b) = (self.arms[0].guards[k], self.arms[1].guards[k]);
                let difference = b.mean - a.mean;
                let (lower, upper) = if a.n == 0 || b.n == 0 {
                    (f64::NEG_INFINITY, f64::INFINITY)
                } else {
                    let v = a.variance_of_mean() + b.variance_of_mean();
                    let tau2 = guard.max_degradation.max(0.01).powi(2);
                    (
                        difference - always_valid_half_width(v, tau2, self.policy.alpha / g),
                        difference + always_valid_half_width(v, tau2, self.policy.beta / g),
                    )
                };
                GuardReport {
                    guard: *guard,
                    n: [a.n, b.n],
                    mean: [a.mean, b.mean],
                    difference,
                    lower,
                    upper,
                }
            })
            .collect()
    }

    /// Decides if the evidence (or the clock at `now`) allows it: the new
    /// phase, when it changed.
    pub fn judge(&mut self, now: Instant) -> Option<Phase> {
        if self.phase != Phase::Running {
            return None;
        }
        let guards = self.guards();
        let worse = guards.iter().find(|r| r.lower > r.guard.max_degradation);
        let enough = self
            .arms
            .iter()
            .all(|a| a.episodes >= self.policy.min_episodes && a.ticks >= self.policy.min_ticks);
        if let Some(r) = worse {
            self.phase = Phase::RolledBack;
            self.reason = format!(
                "{}: candidate {:.4} against incumbent {:.4} over {} and {} episodes; \
                 the difference's always-valid lower bound {:.4} is above the allowed {:.4}",
                r.guard.metric.name(),
                r.mean[1],
                r.mean[0],
                r.n[1],
                r.n[0],
                r.lower,
                r.guard.max_degradation
            );
        } else if enough && guards.iter().all(|r| r.upper < r.guard.max_degradation) {
            self.phase = Phase::Promoted;
            self.reason = format!(
                "every guard's always-valid upper bound is below its allowed degradation \
                 after {} and {} episodes ({})",
                self.arms[1].episodes,
                self.arms[0].episodes,
                guards
                    .iter()
                    .map(|r| format!(
                        "{} {:+.4} < {:.4}",
                        r.guard.metric.name(),
                        r.upper,
                        r.guard.max_degradation
                    ))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        } else if now >= self.deadline {
            self.phase = Phase::RolledBack;
            self.reason = format!(
                "time limit of {:.0} s reached undecided after {} and {} episodes",
                self.policy.max_duration.as_secs_f64(),
                self.arms[1].episodes,
                self.arms[0].episodes
            );
        } else {
            return None;
        }
        Some(self.phase)
    }

    /// An operator's decision: promote or abort now.
    pub fn decide_by_hand(&mut self, phase: Phase, reason: String) {
        self.phase = phase;
        self.reason = reason;
    }

    /// An operator's extension of the time limit.
    pub fn extend(&mut self, by: Duration) {
        self.deadline += by;
        self.policy.max_duration += by;
    }

    /// The state for `GetCanary` and alerts.
    pub fn report(&self) -> Report {
        let now = Instant::now();
        Report {
            candidate: self.candidate.version.clone(),
            incumbent: self.incumbent.version.clone(),
            phase: self.phase,
            reason: self.reason.clone(),
            policy: self.policy.clone(),
            elapsed: now.duration_since(self.started),
            left: if self.phase == Phase::Running {
                self.deadline.saturating_duration_since(now)
            } else {
                Duration::ZERO
            },
            episodes: [self.arms[0].episodes, self.arms[1].episodes],
            ticks: [self.arms[0].ticks, self.arms[1].ticks],
            guards: self.guards(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn loaded(version: &str) -> Arc<Loaded> {
        Arc::new(crate::models::seeded(version, 1))
    }

    fn policy() -> CanaryPolicy {
        CanaryPolicy {
            share: 0.5,
            min_episodes: 20,
            min_ticks: 0,
            guards: vec![
                Guard {
                    metric: Metric::EpisodeLost,
                    max_degradation: 0.1,
                },
                Guard {
                    metric: Metric::MonitorEngaged,
                    max_degradation: 0.05,
                },
            ],
            max_duration: Duration::from_secs(3600),
            alpha: 0.05,
            beta: 0.05,
        }
    }

    /// An episode that is lost with probability `p_lost` and engaged for a
    /// share around `engaged`.
    fn episode(rng: &mut impl Rng, p_lost: f64, engaged: f64) -> EpisodeTally {
        let ticks = 100;
        let e = ((engaged + rng.random_range(-0.05..0.05)).clamp(0.0, 1.0) * ticks as f64) as u64;
        EpisodeTally {
            ticks,
            engaged: e,
            outcome: Some(if rng.random_bool(p_lost) {
                Outcome::HvuDestroyed
            } else {
                Outcome::Won
            }),
            ..EpisodeTally::default()
        }
    }

    /// Runs a canary of a candidate losing `cand_lost` of its episodes
    /// against an incumbent losing `inc_lost`; the phase it ends in and the
    /// episodes it took.
    fn run(seed: u64, inc_lost: f64, cand_lost: f64) -> (Phase, u64) {
        let (a, b) = (loaded("a"), loaded("b"));
        let mut c = Canary::new(b.clone(), a.clone(), policy());
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        for n in 1..=4000 {
            c.observe(&a, &episode(&mut rng, inc_lost, 0.1));
            c.observe(&b, &episode(&mut rng, cand_lost, 0.1));
            if let Some(p) = c.judge(Instant::now()) {
                return (p, n);
            }
        }
        (c.phase(), 4000)
    }

    #[test]
    fn a_worse_candidate_is_rolled_back_and_an_equal_one_promoted() {
        let (p, n) = run(1, 0.1, 0.9);
        assert_eq!(p, Phase::RolledBack);
        assert!(n < 20, "a much worse candidate is pulled fast: {n}");
        let (p, n) = run(2, 0.1, 0.1);
        assert_eq!(p, Phase::Promoted, "after {n}");
        let (p, _) = run(3, 0.3, 0.1);
        assert_eq!(p, Phase::Promoted, "a better one too");
    }

    #[test]
    fn false_rollbacks_of_an_equal_candidate_stay_under_alpha() {
        let rollbacks = (0..200)
            .filter(|s| run(100 + s, 0.1, 0.1).0 == Phase::RolledBack)
            .count();
        assert!(rollbacks <= 10, "{rollbacks} of 200 (alpha 0.05)");
    }

    #[test]
    fn the_time_limit_rolls_back_an_undecided_canary() {
        let (a, b) = (loaded("a"), loaded("b"));
        let mut c = Canary::new(b, a, policy());
        assert_eq!(c.judge(Instant::now()), None);
        let later = Instant::now() + Duration::from_secs(3601);
        assert_eq!(c.judge(later), Some(Phase::RolledBack));
        assert!(
            c.report().reason.contains("time limit"),
            "{}",
            c.report().reason
        );
    }

    #[test]
    fn the_arms_are_stable_and_near_the_share() {
        let ids: Vec<String> = (0..10_000).map(|i| format!("swarm-{i}")).collect();
        let inside = ids.iter().filter(|s| in_canary(s, 0.1)).count();
        assert!((900..1100).contains(&inside), "{inside}");
        assert!(ids.iter().all(|s| in_canary(s, 1.0)));
        // A larger share keeps every swarm of a smaller one.
        assert!(ids
            .iter()
            .filter(|s| in_canary(s, 0.1))
            .all(|s| in_canary(s, 0.3)));
    }

    #[test]
    fn bad_policies_are_refused_naming_the_field() {
        let mut p = policy();
        p.share = 0.0;
        assert!(p.validate().unwrap_err().contains("share"));
        let mut p = policy();
        p.alpha = 0.5;
        assert!(p.validate().unwrap_err().contains("alpha"));
        let mut p = policy();
        p.guards.push(p.guards[0]);
        assert!(p.validate().unwrap_err().contains("twice"));
        assert!(Metric::parse("nope")
            .unwrap_err()
            .contains("monitor_engaged_share"));
        policy().validate().unwrap();
    }
}
