//! The per-swarm safety state ([`SwarmGuard`]): the episode's bookkeeping
//! that every tick is validated against, the HVU-damage safety monitor
//! (estimate d(damage)/dt from the damage the requests report; above a
//! threshold, force the defensive posture until the rate has stayed below a
//! lower threshold for a minimum hold; optionally also engaged, before any
//! damage, by an attacker closing on the HVU with no escort on it: an
//! *unanswered threat*), the optional attacker-behaviour
//! anomaly flag, the defensive posture and the hold anchors of an operator
//! hold; beside it the swarm's last answer ([`LastAnswer`], what `GetSwarm`
//! reports).
//!
//! The rate estimator works in mission time (`sim_time` of the requests), so
//! it is indifferent to how regularly ticks arrive: it keeps the samples of
//! the last `window_s` seconds (decimated to at most [`MAX_SAMPLES`]) and
//! takes the Theil-Sen slope, the median of the pairwise slopes, which a
//! few noisy or outlying damage reports cannot move far. Samples whose time
//! does not advance are ignored; until the window holds `min_samples`
//! samples over at least `min_span_s` seconds the rate is unknown, and an
//! unknown rate neither engages nor counts towards a release.

use std::collections::VecDeque;

use domain::{Action, AttackerKinematics, SwarmMode, SwarmTick, Vec2};
use policy::encoding::FeatureStats;

use crate::defense::{hold_actions, DefenseConfig, Posture};
use crate::error::ServiceError;
use crate::operator::Order;
use serde::Deserialize;

/// Most samples the rate estimator keeps in its window.
pub const MAX_SAMPLES: usize = 48;

/// The safety monitor's settings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MonitorConfig {
    /// Whether the monitor may force the defensive posture at all.
    pub enabled: bool,
    /// Mission time over which the damage rate is estimated, s.
    pub window_s: f64,
    /// Above this damage rate (points per second of mission time) the
    /// swarm is forced into the defensive posture. The simulator's
    /// attackers deal 3 points/s each while in weapon range, so the
    /// default 4.5 is more than one attacker firing; a lone attacker is the
    /// leading trigger's (`threat_radius_m`). 1.5 (one attacker firing for
    /// half the window) also takes over from the tuned doctrine on 4% of
    /// its ticks (BENCHMARKS.md section 5).
    pub engage_rate: f64,
    /// The rate must stay below this for `hold_s` to release the swarm.
    pub release_rate: f64,
    /// Mission time the rate must stay below `release_rate`, s.
    pub hold_s: f64,
    /// Fewest samples in the window for the rate to be known.
    pub min_samples: usize,
    /// Shortest time the window's samples must span for the rate to be known, s.
    pub min_span_s: f64,
    /// The leading trigger: an attacker track closer than this to the HVU
    /// with no escort within `cover_radius_m` of it is an unanswered
    /// threat, which engages the monitor at once, before any damage, and
    /// holds it like a damage rate above `release_rate`. The default 1,000
    /// m is 400 m outside the simulator's weapon range. 0 turns it off, m.
    pub threat_radius_m: f64,
    /// An escort this close to an attacker counts as answering it, m.
    pub cover_radius_m: f64,
}

impl Default for MonitorConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            window_s: 4.0,
            engage_rate: 4.5,
            release_rate: 0.3,
            hold_s: 5.0,
            min_samples: 4,
            min_span_s: 1.0,
            threat_radius_m: 1000.0,
            cover_radius_m: 300.0,
        }
    }
}

impl MonitorConfig {
    /// Checks the ranges (the release threshold below the engage one: hysteresis).
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.window_s.is_finite() && self.window_s > 0.0,
            "monitor.window_s must be positive"
        );
        anyhow::ensure!(
            self.engage_rate.is_finite() && self.release_rate.is_finite(),
            "monitor rates must be finite"
        );
        anyhow::ensure!(
            self.release_rate < self.engage_rate,
            "monitor.release_rate must be below monitor.engage_rate (hysteresis)"
        );
        anyhow::ensure!(
            self.hold_s.is_finite() && self.hold_s >= 0.0,
            "monitor.hold_s must be >= 0"
        );
        anyhow::ensure!(self.min_samples >= 2, "monitor.min_samples must be >= 2");
        anyhow::ensure!(
            self.min_span_s.is_finite()
                && self.min_span_s > 0.0
                && self.min_span_s <= self.window_s,
            "monitor.min_span_s must be in (0, window_s]"
        );
        anyhow::ensure!(
            self.threat_radius_m.is_finite() && self.threat_radius_m >= 0.0,
            "monitor.threat_radius_m must be >= 0 (0: no leading trigger)"
        );
        anyhow::ensure!(
            self.cover_radius_m.is_finite() && self.cover_radius_m > 0.0,
            "monitor.cover_radius_m must be positive"
        );
        Ok(())
    }
}

/// The anomaly flag's settings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnomalyConfig {
    /// Whether the flag is computed (it needs the checkpoint's adversary
    /// statistics; with identity statistics, i.e. none, it stays down).
    pub enabled: bool,
    /// A tick is unusual when some attacker feature is more than this many
    /// standard deviations from the checkpoint's mean.
    pub sigma: f32,
    /// Mission time over which unusual ticks are counted, s.
    pub window_s: f64,
    /// The flag rises when more than this share of the window's ticks are unusual.
    pub share: f64,
}

impl Default for AnomalyConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            sigma: 3.0,
            window_s: 5.0,
            share: 0.5,
        }
    }
}

impl AnomalyConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.sigma.is_finite() && self.sigma > 0.0,
            "anomaly.sigma must be positive"
        );
        anyhow::ensure!(
            self.window_s.is_finite() && self.window_s > 0.0,
            "anomaly.window_s must be positive"
        );
        anyhow::ensure!(
            (0.0..1.0).contains(&self.share),
            "anomaly.share must be in [0, 1)"
        );
        Ok(())
    }
}

/// A robust estimate of d(damage)/dt over a sliding window of mission time.
#[derive(Debug, Clone)]
pub struct DamageRate {
    window_s: f64,
    min_samples: usize,
    min_span_s: f64,
    samples: VecDeque<(f64, f64)>,
}

impl DamageRate {
    /// An empty estimator.
    pub fn new(cfg: &MonitorConfig) -> Self {
        Self {
            window_s: cfg.window_s,
            min_samples: cfg.min_samples,
            min_span_s: cfg.min_span_s,
            samples: VecDeque::with_capacity(MAX_SAMPLES + 1),
        }
    }

    /// Adds the damage reported at mission time `t`. A sample whose time
    /// does not advance is ignored; samples older than the window are dropped.
    pub fn push(&mut self, t: f64, damage: f64) {
        if !t.is_finite() || !damage.is_finite() {
            return;
        }
        if let Some(&(last, _)) = self.samples.back() {
            if t <= last {
                return;
            }
            // Decimate: ticks closer than window / MAX_SAMPLES replace the
            // newest sample rather than adding one.
            let spacing = self.window_s / MAX_SAMPLES as f64;
            if self.samples.len() >= 2 {
                let before = self.samples[self.samples.len() - 2].0;
                if t - before < spacing {
                    self.samples.pop_back();
                }
            }
        }
        self.samples.push_back((t, damage));
        while let Some(&(first, _)) = self.samples.front() {
            if t - first > self.window_s {
                self.samples.pop_front();
            } else {
                break;
            }
        }
        while self.samples.len() > MAX_SAMPLES {
            self.samples.pop_front();
        }
    }

    /// The rate, points per second, or `None` while the window holds too
    /// few samples or too short a span.
    pub fn rate(&self) -> Option<f64> {
        let n = self.samples.len();
        if n < self.min_samples {
            return None;
        }
        let span = self.samples[n - 1].0 - self.samples[0].0;
        if span < self.min_span_s {
            return None;
        }
        // Pairs closer than a fifth of the span amplify noise the most; the
        // median of the rest is the Theil-Sen slope over well-separated pairs.
        let min_dt = span / 5.0;
        let mut slopes = Vec::with_capacity(n * (n - 1) / 2);
        for i in 0..n {
            let (ti, di) = self.samples[i];
            for j in i + 1..n {
                let (tj, dj) = self.samples[j];
                if tj - ti >= min_dt {
                    slopes.push((dj - di) / (tj - ti));
                }
            }
        }
        if slopes.is_empty() {
            return None;
        }
        let mid = slopes.len() / 2;
        let (_, m, _) = slopes.select_nth_unstable_by(mid, f64::total_cmp);
        let mut median = *m;
        if slopes.len() % 2 == 0 {
            let lower = slopes[..mid].iter().copied().fold(f64::MIN, f64::max);
            median = 0.5 * (median + lower);
        }
        Some(median)
    }
}

/// Why the monitor engaged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cause {
    /// The damage rate rose above the engage threshold (the rate, points/s).
    DamageRate(f64),
    /// An attacker closed on the HVU with no escort on it.
    UnansweredThreat {
        /// The attacker's fused track id.
        track_id: u32,
        /// Its distance to the HVU, m.
        distance_m: f64,
    },
}

/// A change of the monitor's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Transition {
    /// The monitor engaged.
    Engaged(Cause),
    /// The rate stayed below the release threshold, with no unanswered
    /// threat, for the hold (the rate).
    Released(f64),
}

/// The attacker nearest the HVU among those closer than `threat_radius_m`
/// with no escort within `cover_radius_m`: `(track id, distance)`.
pub fn unanswered_threat(
    tick: &SwarmTick,
    threat_radius_m: f64,
    cover_radius_m: f64,
) -> Option<(u32, f64)> {
    let hvu = tick.hvu.position;
    tick.attackers
        .iter()
        .filter_map(|a| {
            let d = f64::from(a.position.sub(hvu).norm());
            let covered = tick
                .escorts
                .iter()
                .any(|e| f64::from(e.nav.position.sub(a.position).norm()) <= cover_radius_m);
            (d < threat_radius_m && !covered).then_some((a.track_id, d))
        })
        .min_by(|x, y| x.1.total_cmp(&y.1))
}

/// The HVU-damage safety monitor of one swarm episode, with hysteresis.
#[derive(Debug, Clone)]
pub struct Monitor {
    cfg: MonitorConfig,
    rate: DamageRate,
    /// The rate estimate after the last tick (estimated once per tick).
    last_rate: Option<f64>,
    engaged: bool,
    below_since: Option<f64>,
}

impl Monitor {
    /// A monitor that has seen nothing.
    pub fn new(cfg: &MonitorConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            rate: DamageRate::new(cfg),
            last_rate: None,
            engaged: false,
            below_since: None,
        }
    }

    /// Takes one tick (its time, the HVU's damage and, for the leading
    /// trigger, the attackers and escorts); returns the change of state, if any.
    pub fn observe_tick(&mut self, tick: &SwarmTick) -> Option<Transition> {
        self.rate.push(tick.sim_time, f64::from(tick.hvu.damage));
        self.last_rate = self.rate.rate();
        if !self.cfg.enabled {
            return None;
        }
        let t = tick.sim_time;
        let rate = self.last_rate;
        let threat = (self.cfg.threat_radius_m > 0.0)
            .then(|| unanswered_threat(tick, self.cfg.threat_radius_m, self.cfg.cover_radius_m))
            .flatten();
        if !self.engaged {
            let cause = match (rate, threat) {
                (Some(r), _) if r > self.cfg.engage_rate => Cause::DamageRate(r),
                (_, Some((track_id, distance_m))) => Cause::UnansweredThreat {
                    track_id,
                    distance_m,
                },
                _ => return None,
            };
            self.engaged = true;
            self.below_since = None;
            return Some(Transition::Engaged(cause));
        }
        // An unknown rate does not count towards a release.
        let rate = rate?;
        if rate < self.cfg.release_rate && threat.is_none() {
            let since = *self.below_since.get_or_insert(t);
            if t - since >= self.cfg.hold_s {
                self.engaged = false;
                self.below_since = None;
                return Some(Transition::Released(rate));
            }
        } else {
            self.below_since = None;
        }
        None
    }

    /// Whether the defensive posture is forced.
    pub fn engaged(&self) -> bool {
        self.engaged
    }

    /// The rate estimate after the last tick.
    pub fn rate(&self) -> Option<f64> {
        self.last_rate
    }
}

/// The optional anomaly flag: attacker behaviour far from the statistics
/// the serving checkpoint was trained on.
#[derive(Debug, Clone)]
pub struct Anomaly {
    cfg: AnomalyConfig,
    previous: Vec<AttackerKinematics>,
    ticks: VecDeque<(f64, bool)>,
    raised: bool,
}

/// Whether `stats` carry information (not the identity placeholder an
/// untrained checkpoint has).
fn informative(stats: &FeatureStats) -> bool {
    stats.mean.iter().any(|m| *m != 0.0) || stats.std.iter().any(|s| *s != 1.0)
}

impl Anomaly {
    /// A flag that is down.
    pub fn new(cfg: &AnomalyConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            previous: Vec::new(),
            ticks: VecDeque::new(),
            raised: false,
        }
    }

    /// Takes one tick; returns the flag's new value when it changes.
    pub fn observe(&mut self, tick: &SwarmTick, stats: &FeatureStats) -> Option<bool> {
        if !self.cfg.enabled || !informative(stats) {
            self.previous.clone_from(&tick.attackers);
            return None;
        }
        // The one encoding the model uses, so the comparison is with exactly
        // the features the statistics were computed over.
        let adversary = policy::encoding::encode_adversary(tick, &self.previous);
        self.previous.clone_from(&tick.attackers);
        let unusual = adversary.iter().any(|row| {
            row.iter()
                .zip(stats.mean.iter().zip(&stats.std))
                .any(|(x, (m, s))| ((x - m) / s.max(1e-6)).abs() > self.cfg.sigma)
        });
        let t = tick.sim_time;
        if self.ticks.back().is_some_and(|&(last, _)| t <= last) {
            return None;
        }
        self.ticks.push_back((t, unusual));
        while self
            .ticks
            .front()
            .is_some_and(|&(first, _)| t - first > self.cfg.window_s)
        {
            self.ticks.pop_front();
        }
        let share =
            self.ticks.iter().filter(|(_, u)| *u).count() as f64 / self.ticks.len().max(1) as f64;
        let raised = self.ticks.len() >= 3 && share > self.cfg.share;
        (raised != self.raised).then(|| {
            self.raised = raised;
            raised
        })
    }

    /// Whether the flag is up.
    pub fn raised(&self) -> bool {
        self.raised
    }
}

/// What the safety state says about one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// The monitor forces the defensive posture.
    pub engaged: bool,
    /// The monitor changed state with this tick.
    pub transition: Option<Transition>,
    /// The anomaly flag changed with this tick (its new value).
    pub anomaly: Option<bool>,
    /// The rate estimate after this tick.
    pub rate: Option<f64>,
}

/// One swarm episode's safety state: the episode's tick and escort
/// bookkeeping (what a tick is validated against), the safety monitor, the
/// anomaly flag, the defensive posture and the hold anchors. A call takes
/// its lock once ([`SwarmGuard::step`]), so everything it decides for a
/// tick is decided on one consistent state.
#[derive(Debug, Clone)]
pub struct SwarmGuard {
    escort_ids: Vec<u32>,
    monitor: Monitor,
    anomaly: Anomaly,
    posture: Posture,
    hold_anchors: Option<Vec<Vec2>>,
    /// Last tick accepted (`None` before the first).
    pub last_tick: Option<u64>,
    /// HVU damage of the last tick accepted.
    pub hvu_damage: f32,
}

/// What the guard decided for one tick.
#[derive(Debug, Clone)]
pub struct Step {
    /// The safety monitor's and anomaly flag's reading.
    pub verdict: Verdict,
    /// The mode forced on the swarm (an operator hold, or an operator's or
    /// the monitor's defensive posture) and its actions; `None`: the model
    /// answers.
    pub forced: Option<(SwarmMode, Vec<Action>)>,
}

impl SwarmGuard {
    /// Fresh state for a new episode whose escorts are `escort_ids` (in
    /// the order every tick of the episode must keep).
    pub fn new(
        monitor: &MonitorConfig,
        anomaly: &AnomalyConfig,
        defense: &DefenseConfig,
        escort_ids: Vec<u32>,
    ) -> Self {
        Self {
            escort_ids,
            monitor: Monitor::new(monitor),
            anomaly: Anomaly::new(anomaly),
            posture: Posture::new(defense),
            hold_anchors: None,
            last_tick: None,
            hvu_damage: 0.0,
        }
    }

    /// One tick, in order: validated against the episode (the tick number
    /// strictly increases, the escorts are the episode's ids in its order;
    /// a refused tick changes nothing here), then the safety monitor and
    /// the anomaly flag, then the operator's `order`, and the forced
    /// answer if any.
    pub fn step(
        &mut self,
        tick: &SwarmTick,
        adversary: &FeatureStats,
        order: Option<Order>,
    ) -> Result<Step, ServiceError> {
        if let Some(last) = self.last_tick.filter(|&last| tick.tick <= last) {
            return Err(ServiceError::invalid(
                "tick",
                format!("{} is not after the episode's last tick {last}", tick.tick),
            ));
        }
        if !tick
            .escorts
            .iter()
            .map(|e| e.escort_id)
            .eq(self.escort_ids.iter().copied())
        {
            return Err(ServiceError::invalid(
                "escorts",
                format!(
                    "escort ids {:?} differ from the episode's {:?} (the same ids in the \
                     same order for a whole episode; start a new episode_id to change them)",
                    tick.escorts.iter().map(|e| e.escort_id).collect::<Vec<_>>(),
                    self.escort_ids
                ),
            ));
        }
        self.last_tick = Some(tick.tick);
        self.hvu_damage = tick.hvu.damage;
        let transition = self.monitor.observe_tick(tick);
        let anomaly = self.anomaly.observe(tick, adversary);
        let verdict = Verdict {
            engaged: self.monitor.engaged(),
            transition,
            anomaly,
            rate: self.monitor.rate(),
        };
        let forced = match (order, verdict.engaged) {
            (Some(Order::Hold), _) => {
                let anchors = self
                    .hold_anchors
                    .get_or_insert_with(|| tick.escorts.iter().map(|e| e.nav.position).collect());
                Some((SwarmMode::OperatorHold, hold_actions(tick, anchors)))
            }
            (Some(Order::Defensive), _) | (None, true) => {
                self.hold_anchors = None;
                Some((SwarmMode::DefensiveOverride, self.posture.actions(tick)))
            }
            (None, false) => {
                self.hold_anchors = None;
                None
            }
        };
        Ok(Step { verdict, forced })
    }

    /// The defensive posture's actions for `tick` (the fallback, when the
    /// model cannot answer it).
    pub fn defensive_actions(&mut self, tick: &SwarmTick) -> Vec<Action> {
        self.posture.actions(tick)
    }

    /// Whether the monitor forces the defensive posture.
    pub fn engaged(&self) -> bool {
        self.monitor.engaged()
    }

    /// The rate estimate.
    pub fn rate(&self) -> Option<f64> {
        self.monitor.rate()
    }

    /// Whether the anomaly flag is up.
    pub fn anomalous(&self) -> bool {
        self.anomaly.raised()
    }
}

/// A swarm episode's answers, beside its guard: the last one (what
/// `GetSwarm` reports) and the tally of all of them (what a canary judges
/// the episode by when it ends).
#[derive(Debug, Clone, Default)]
pub struct LastAnswer {
    /// Mode of the last answer.
    pub mode: Option<SwarmMode>,
    /// Model version of the last answer.
    pub version: String,
    /// Window fill of the last answer (0 until the model's window holds a tick).
    pub window_fill: u32,
    /// Every answer of the episode so far.
    pub tally: crate::canary::EpisodeTally,
    /// The latest attention the swarm asked for in this episode (empty: none).
    pub attention: Vec<domain::EscortAttention>,
    /// The tick that attention is of.
    pub attention_tick: u64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Feeds `m` a tick at mission time `t` reporting `damage` and nothing
    /// else (no attackers, no escorts).
    fn feed(m: &mut Monitor, t: f64, damage: f64) -> Option<Transition> {
        m.observe_tick(&SwarmTick {
            sim_time: t,
            hvu: domain::HvuState {
                damage: damage as f32,
                ..Default::default()
            },
            ..Default::default()
        })
    }

    /// The rate trigger alone, at one attacker firing for half the window
    /// (what the rate estimator's and hysteresis' tests are written for).
    fn cfg() -> MonitorConfig {
        MonitorConfig {
            engage_rate: 1.5,
            threat_radius_m: 0.0,
            ..MonitorConfig::default()
        }
    }

    /// Irregular tick times: nominal 0.2 s, jittered by +-50%, with dropped
    /// ticks and bursts.
    fn times(seed: u64, until: f64) -> Vec<f64> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut t = 0.0;
        let mut out = Vec::new();
        while t < until {
            out.push(t);
            let r: f64 = rng.random();
            t += if r < 0.1 {
                0.6 + rng.random::<f64>() // a gap: dropped ticks
            } else if r < 0.2 {
                0.01 // a burst
            } else {
                0.1 + 0.2 * rng.random::<f64>()
            };
        }
        out
    }

    #[test]
    fn the_rate_is_recovered_from_noisy_irregular_ticks() {
        for seed in 0..20 {
            let mut rng = rand::rngs::StdRng::seed_from_u64(100 + seed);
            let mut est = DamageRate::new(&cfg());
            for t in times(seed, 30.0) {
                // 2 points/s, reported with +-0.5 point of noise and, in
                // one tick of 20, a wild outlier.
                let noise = if rng.random::<f64>() < 0.05 {
                    40.0
                } else {
                    rng.random_range(-0.5..0.5)
                };
                est.push(t, 2.0 * t + noise);
            }
            let r = est.rate().expect("known after 30 s");
            assert!((r - 2.0).abs() < 0.6, "seed {seed}: rate {r}");
        }
    }

    #[test]
    fn too_few_or_stuck_samples_leave_the_rate_unknown() {
        let mut est = DamageRate::new(&cfg());
        est.push(0.0, 0.0);
        est.push(0.2, 1.0);
        est.push(0.4, 2.0);
        assert_eq!(est.rate(), None, "three samples over 0.4 s");
        // Time that does not advance adds nothing.
        for _ in 0..10 {
            est.push(0.4, 50.0);
        }
        assert_eq!(est.rate(), None);
        // A gap longer than the window drops the old samples.
        est.push(10.0, 3.0);
        assert_eq!(est.rate(), None);
    }

    /// Feeds damage that grows at `rate(t)` with noise at irregular ticks;
    /// returns (time, engaged) after each tick.
    fn run(seed: u64, until: f64, rate: impl Fn(f64) -> f64, noise: f64) -> Vec<(f64, bool)> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut m = Monitor::new(&cfg());
        let mut damage = 0.0;
        let mut last = 0.0;
        let mut out = Vec::new();
        for t in times(seed, until) {
            damage += rate(t) * (t - last);
            last = t;
            let reported = damage + rng.random_range(-noise..=noise);
            feed(&mut m, t, reported);
            out.push((t, m.engaged()));
        }
        out
    }

    #[test]
    fn noise_without_damage_never_engages() {
        for seed in 0..20 {
            let trace = run(seed, 120.0, |_| 0.0, 0.8);
            assert!(trace.iter().all(|(_, e)| !e), "seed {seed} engaged");
        }
    }

    #[test]
    fn sustained_damage_engages_quickly_and_releases_only_after_the_hold() {
        for seed in 0..20 {
            // Two attackers in range (6 points/s) from 10 s to 20 s.
            let trace = run(
                seed,
                60.0,
                |t| if (10.0..20.0).contains(&t) { 6.0 } else { 0.0 },
                0.3,
            );
            let on = trace.iter().find(|(_, e)| *e).expect("engaged").0;
            assert!((10.0..12.5).contains(&on), "seed {seed}: engaged at {on}");
            let off = trace
                .iter()
                .skip_while(|(_, e)| !e)
                .find(|(_, e)| !e)
                .expect("released")
                .0;
            // Never before the hold has run; the estimate falls below the
            // release rate within about a window of the damage stopping,
            // then the hold runs. Noise can push the estimate back over the
            // release rate now and then, which restarts the hold: release
            // errs late, never early.
            assert!(
                off >= 20.0 + cfg().hold_s && off <= 20.0 + cfg().window_s + cfg().hold_s + 4.0,
                "seed {seed}: released at {off}"
            );
            // No chattering: one engagement, one release.
            let flips = trace.windows(2).filter(|w| w[0].1 != w[1].1).count();
            assert_eq!(flips, 2, "seed {seed}");
        }
    }

    #[test]
    fn a_rate_between_the_thresholds_keeps_the_state_hysteresis() {
        for seed in 0..10 {
            // Engage with a burst, then hover between release and engage.
            let mid = 0.5 * (cfg().release_rate + cfg().engage_rate);
            let trace = run(seed, 90.0, |t| if t < 8.0 { 6.0 } else { mid }, 0.2);
            let after: Vec<_> = trace.iter().filter(|(t, _)| *t > 12.0).collect();
            assert!(
                after.iter().all(|(_, e)| *e),
                "seed {seed}: released mid-band"
            );
        }
        // And from the released state the same middle rate never engages.
        for seed in 0..10 {
            let mid = 0.5 * (cfg().release_rate + cfg().engage_rate);
            let trace = run(seed, 90.0, |_| mid, 0.2);
            assert!(
                trace.iter().all(|(_, e)| !e),
                "seed {seed}: engaged mid-band"
            );
        }
    }

    #[test]
    fn a_lull_shorter_than_the_hold_does_not_release() {
        // Damage on, a 3 s lull (shorter than the 5 s hold), damage on again.
        let trace = run(
            7,
            40.0,
            |t| {
                if (5.0..15.0).contains(&t) || (18.0..28.0).contains(&t) {
                    6.0
                } else {
                    0.0
                }
            },
            0.3,
        );
        let first_on = trace.iter().find(|(_, e)| *e).unwrap().0;
        let during: Vec<_> = trace
            .iter()
            .filter(|(t, _)| *t > first_on && *t < 28.0)
            .collect();
        assert!(during.iter().all(|(_, e)| *e));
    }

    #[test]
    fn a_disabled_monitor_estimates_but_never_engages() {
        let mut m = Monitor::new(&MonitorConfig {
            enabled: false,
            ..cfg()
        });
        for i in 0..100 {
            let t = i as f64 * 0.2;
            assert_eq!(feed(&mut m, t, 10.0 * t), None);
        }
        assert!(!m.engaged());
        assert!((m.rate().unwrap() - 10.0).abs() < 1e-6);
    }

    #[test]
    fn the_default_configs_validate_and_inverted_thresholds_do_not() {
        cfg().validate().unwrap();
        MonitorConfig::default().validate().unwrap();
        AnomalyConfig::default().validate().unwrap();
        let bad = MonitorConfig {
            release_rate: 2.0,
            engage_rate: 1.0,
            ..cfg()
        };
        assert!(bad.validate().is_err());
        for (threat_radius_m, cover_radius_m) in [(-1.0, 300.0), (1000.0, 0.0), (f64::NAN, 300.0)] {
            let bad = MonitorConfig {
                threat_radius_m,
                cover_radius_m,
                ..cfg()
            };
            assert!(
                bad.validate().is_err(),
                "{threat_radius_m} / {cover_radius_m}"
            );
        }
    }

    /// A tick at `i` x 0.2 s: the HVU at the origin with `damage`, one
    /// attacker (track 7) at `attacker_x` m east, one escort at `escort_x`.
    fn threat_tick(i: u64, damage: f32, attacker_x: f32, escort_x: f32) -> SwarmTick {
        use domain::{EscortObservation, HvuState, Navigation};
        SwarmTick {
            tick: i,
            sim_time: i as f64 * 0.2,
            hvu: HvuState {
                damage,
                ..HvuState::default()
            },
            attackers: vec![AttackerKinematics {
                track_id: 7,
                position: Vec2::new(attacker_x, 0.0),
                velocity: Vec2::new(-10.0, 0.0),
            }],
            escorts: vec![EscortObservation {
                escort_id: 1,
                nav: Navigation {
                    position: Vec2::new(escort_x, 0.0),
                    ..Navigation::default()
                },
                ..EscortObservation::default()
            }],
            ..Default::default()
        }
    }

    #[test]
    fn an_unanswered_attacker_engages_before_any_damage_and_an_escort_on_it_releases() {
        let lead = MonitorConfig {
            threat_radius_m: 1000.0,
            cover_radius_m: 300.0,
            ..cfg()
        };
        let mut m = Monitor::new(&lead);
        // Outside the threat radius, uncovered: nothing.
        for i in 0..10 {
            assert_eq!(m.observe_tick(&threat_tick(i, 0.0, 1500.0, -500.0)), None);
        }
        // Inside it with the escort 400 m away: engaged at once, no damage.
        let engaged = m.observe_tick(&threat_tick(10, 0.0, 900.0, 500.0));
        assert_eq!(
            engaged,
            Some(Transition::Engaged(Cause::UnansweredThreat {
                track_id: 7,
                distance_m: 900.0
            }))
        );
        // Held while the threat stays unanswered, though no damage comes.
        for i in 11..60 {
            assert_eq!(m.observe_tick(&threat_tick(i, 0.0, 900.0, 500.0)), None);
        }
        assert!(m.engaged());
        // An escort 100 m from it answers it: released after the hold (5 s).
        let released: Vec<(u64, Transition)> = (60..100)
            .filter_map(|i| {
                m.observe_tick(&threat_tick(i, 0.0, 800.0, 700.0))
                    .map(|t| (i, t))
            })
            .collect();
        assert_eq!(released.len(), 1, "{released:?}");
        let (at, transition) = released[0];
        assert!(matches!(transition, Transition::Released(_)));
        assert!((60 + 25..=60 + 26).contains(&at), "released at tick {at}");
        // The same ticks with the trigger off never engage.
        let mut off = Monitor::new(&cfg());
        assert!((0..60).all(|i| off
            .observe_tick(&threat_tick(i, 0.0, 900.0, 500.0))
            .is_none()));
        // The damage rate still engages with the trigger on.
        let mut both = Monitor::new(&lead);
        let first = (0..40)
            .find_map(|i| both.observe_tick(&threat_tick(i, 3.0 * 0.2 * i as f32, 3000.0, 0.0)));
        assert!(matches!(first, Some(Transition::Engaged(Cause::DamageRate(r))) if r > 1.5));
    }

    #[test]
    fn the_anomaly_flag_rises_for_attackers_far_from_the_statistics() {
        use domain::{AttackerKinematics, HvuState};
        let n = policy::encoding::ADVERSARY_FEATURES;
        let stats = FeatureStats {
            mean: vec![0.0; n],
            std: vec![0.5; n],
        };
        let tick = |i: u64, x: f32| SwarmTick {
            tick: i,
            sim_time: i as f64 * 0.2,
            hvu: HvuState::default(),
            attackers: vec![AttackerKinematics {
                track_id: 1,
                position: Vec2::new(x, 0.0),
                velocity: Vec2::default(),
            }],
            ..Default::default()
        };
        let mut a = Anomaly::new(&AnomalyConfig::default());
        // Attackers within a kilometre: inside 3 sigma of 0.5 km.
        for i in 0..20 {
            assert_eq!(a.observe(&tick(i, 500.0), &stats), None);
        }
        // Attackers at 5 km: 10 sigma.
        let changes: Vec<_> = (20..40)
            .filter_map(|i| a.observe(&tick(i, 5000.0), &stats))
            .collect();
        assert_eq!(changes, vec![true]);
        assert!(a.raised());
        // Identity statistics (an untrained checkpoint) never raise it.
        let mut b = Anomaly::new(&AnomalyConfig::default());
        let identity = FeatureStats::identity(n);
        assert!((0..40).all(|i| b.observe(&tick(i, 50_000.0), &identity).is_none()));
    }
}
