//! The paper's evaluation metrics (4.3) over many episodes, each with a 95%
//! interval: Wilson score intervals for rates, bootstrap percentile intervals
//! for means (episodes resampled, so an interval stays inside what the
//! quantity can be: a mean of damages or contacts is never below zero, where
//! a t interval over a skewed sample near zero went negative). [`EpisodeSummary`] is one episode's tally; [`MetricsSummary`] the
//! serializable table row; [`evaluate`] runs a controller for E episodes.

use serde::{Deserialize, Serialize};

use crate::config::ScenarioConfig;
use crate::controllers::EscortController;
use crate::env::{mix, Env, EpisodeSummary, Outcome};
use crate::error::ConfigError;
use crate::setup::episode_seed;

/// A point estimate with its 95% interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// Point estimate.
    pub value: f64,
    /// Lower bound of the 95% interval.
    pub lo: f64,
    /// Upper bound of the 95% interval.
    pub hi: f64,
    /// Number of observations (episodes, or attackers/kills for pooled rates).
    pub n: u64,
}

impl std::fmt::Display for Interval {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.3} [{:.3}, {:.3}]", self.value, self.lo, self.hi)
    }
}

const Z95: f64 = 1.959_963_984_540_054;

/// Wilson score 95% interval for `k` successes in `n` trials.
pub fn wilson(k: u64, n: u64) -> Interval {
    if n == 0 {
        return Interval {
            value: 0.0,
            lo: 0.0,
            hi: 1.0,
            n,
        };
    }
    let nf = n as f64;
    let p = k as f64 / nf;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = Z95 * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt() / denom;
    Interval {
        value: p,
        lo: (centre - half).max(0.0),
        hi: (centre + half).min(1.0),
        n,
    }
}

/// Resamples behind a bootstrap interval.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;

/// Mean with a 95% bootstrap percentile interval: the 2.5th and 97.5th
/// percentiles of the means of [`BOOTSTRAP_RESAMPLES`] resamples of the
/// observations with replacement, drawn from a fixed seed (the same
/// observations always give the same interval). It lies within the
/// observations' range, so a quantity that cannot be negative never gets a
/// negative bound.
pub fn mean_interval(xs: impl IntoIterator<Item = f64>) -> Interval {
    use rand::{Rng, SeedableRng};
    let xs: Vec<f64> = xs.into_iter().collect();
    let n = xs.len() as u64;
    if n == 0 {
        return Interval {
            value: 0.0,
            lo: 0.0,
            hi: 0.0,
            n,
        };
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if xs.iter().all(|x| *x == xs[0]) {
        return Interval {
            value: mean,
            lo: mean,
            hi: mean,
            n,
        };
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(0xB007_5712 ^ n);
    let mut means: Vec<f64> = (0..BOOTSTRAP_RESAMPLES)
        .map(|_| {
            (0..xs.len())
                .map(|_| xs[rng.random_range(0..xs.len())])
                .sum::<f64>()
                / n as f64
        })
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[(q * (BOOTSTRAP_RESAMPLES - 1) as f64).round() as usize];
    Interval {
        value: mean,
        lo: at(0.025).min(mean),
        hi: at(0.975).max(mean),
        n,
    }
}

/// The paper's Table 2 columns (plus a few more), each with a 95% interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsSummary {
    /// Episodes.
    pub episodes: u64,
    /// Share of episodes won (Wilson).
    pub win_rate: Interval,
    /// Mean final HVU damage, points (bootstrap).
    pub avg_hvu_damage: Interval,
    /// Friendly collision events per 100 steps, mean over episodes (bootstrap).
    pub friendly_collisions_per_100_steps: Interval,
    /// Share of all attackers neutralized (Wilson over attackers).
    pub opponent_destruction_rate: Interval,
    /// Share of neutralizations made by a double team (Wilson over neutralizations).
    pub double_team_rate: Interval,
    /// Double-team engagements begun per episode (bootstrap).
    pub double_team_events_per_episode: Interval,
    /// Escort-obstacle contacts per episode (bootstrap).
    pub obstacle_contacts_per_episode: Interval,
    /// Episode length, ticks (bootstrap).
    pub steps_per_episode: Interval,
    /// Weighted episode return (bootstrap).
    pub episode_return: Interval,
    /// Episodes ended by the HVU's destruction.
    pub hvu_destroyed: u64,
    /// Episodes ended by the time limit.
    pub timeouts: u64,
}

impl MetricsSummary {
    /// Aggregates episode summaries.
    pub fn from_episodes(eps: &[EpisodeSummary]) -> MetricsSummary {
        let n = eps.len() as u64;
        let wins = eps
            .iter()
            .filter(|e| e.outcome == Some(Outcome::Success))
            .count() as u64;
        let attackers: u64 = eps.iter().map(|e| e.attackers as u64).sum();
        let killed: u64 = eps.iter().map(|e| e.neutralized as u64).sum();
        let dt_kills: u64 = eps.iter().map(|e| e.double_team_kills as u64).sum();
        MetricsSummary {
            episodes: n,
            win_rate: wilson(wins, n),
            avg_hvu_damage: mean_interval(eps.iter().map(|e| e.damage as f64)),
            friendly_collisions_per_100_steps: mean_interval(
                eps.iter()
                    .map(|e| 100.0 * e.friendly_collisions as f64 / e.steps.max(1) as f64),
            ),
            opponent_destruction_rate: wilson(killed, attackers),
            double_team_rate: wilson(dt_kills, killed),
            double_team_events_per_episode: mean_interval(
                eps.iter().map(|e| e.double_team_onsets as f64),
            ),
            obstacle_contacts_per_episode: mean_interval(
                eps.iter().map(|e| e.obstacle_contacts as f64),
            ),
            steps_per_episode: mean_interval(eps.iter().map(|e| e.steps as f64)),
            episode_return: mean_interval(eps.iter().map(|e| e.episode_return as f64)),
            hvu_destroyed: eps
                .iter()
                .filter(|e| e.outcome == Some(Outcome::HvuDestroyed))
                .count() as u64,
            timeouts: eps
                .iter()
                .filter(|e| e.outcome == Some(Outcome::Timeout))
                .count() as u64,
        }
    }
}

/// Runs `env`'s current episode to its end under `ctrl` and summarizes it.
pub fn run_episode(env: &mut Env, ctrl: &mut dyn EscortController) -> EpisodeSummary {
    let mut actions = Vec::with_capacity(env.config().num_escorts);
    while env.outcome().is_none() {
        ctrl.act_into(env.observation(), &mut actions);
        env.step(&actions);
    }
    env.summary()
}

/// Runs `episodes` episodes of `cfg` (seeds derived from `base_seed`) with the
/// controller `make` builds for each episode's seed, and aggregates them.
pub fn evaluate(
    cfg: &ScenarioConfig,
    episodes: u64,
    base_seed: u64,
    mut make: impl FnMut(u64) -> Box<dyn EscortController + Send>,
) -> Result<(MetricsSummary, Vec<EpisodeSummary>), ConfigError> {
    let mut env = Env::new(cfg.clone(), mix(base_seed, 0))?;
    let mut eps = Vec::with_capacity(episodes as usize);
    for k in 0..episodes {
        let seed = episode_seed(base_seed, k);
        env.reset(seed);
        let mut ctrl = make(seed);
        eps.push(run_episode(&mut env, ctrl.as_mut()));
    }
    Ok((MetricsSummary::from_episodes(&eps), eps))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_a_known_value() {
        // 8 of 10: Wilson 95% is about [0.490, 0.943].
        let w = wilson(8, 10);
        assert!((w.lo - 0.490).abs() < 2e-3, "{w:?}");
        assert!((w.hi - 0.943).abs() < 2e-3, "{w:?}");
        let z = wilson(0, 1000);
        assert!(z.lo.abs() < 1e-12);
        assert!(z.hi > 0.0 && z.hi < 0.005);
    }

    #[test]
    fn the_bootstrap_interval_covers_like_t_on_a_symmetric_sample() {
        // 200 draws of a symmetric sample: the bootstrap and the normal
        // interval nearly agree (se = sd / sqrt(n)).
        let xs: Vec<f64> = (0..200).map(|i| (i % 10) as f64).collect();
        let m = mean_interval(xs.iter().copied());
        let sd = (xs.iter().map(|x| (x - 4.5f64).powi(2)).sum::<f64>() / 199.0).sqrt();
        let half = 1.96 * sd / 200f64.sqrt();
        assert!((m.value - 4.5).abs() < 1e-12);
        assert!((m.lo - (4.5 - half)).abs() < 0.1 * half, "{m:?} vs ±{half}");
        assert!((m.hi - (4.5 + half)).abs() < 0.1 * half, "{m:?} vs ±{half}");
        assert_eq!(m, mean_interval(xs.iter().copied()), "reproducible");
    }

    #[test]
    fn a_skewed_non_negative_sample_gets_no_negative_bound() {
        // 97 episodes without a contact and 3 with many: the t interval
        // (0.36 ± 0.43) went below zero.
        let xs = (0..100).map(|i| if i < 97 { 0.0 } else { 12.0 });
        let m = mean_interval(xs);
        assert!((m.value - 0.36).abs() < 1e-12);
        assert!(m.lo >= 0.0 && m.lo < m.value && m.hi > m.value, "{m:?}");
        let one = mean_interval([5.0]);
        assert_eq!((one.lo, one.hi), (5.0, 5.0));
    }
}
