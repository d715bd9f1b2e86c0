//! The cross-entropy method over a box of parameters, the one search behind
//! `trainer tune-doctrine` (the escorts' doctrine, on their win rate) and
//! `trainer train-attackers` (the attackers' plan, on theirs). Each
//! iteration draws a population around the current mean (the mean itself is
//! always a candidate, so the search never loses it), scores every candidate
//! through the caller (who plays them on the same fresh episodes: common
//! random numbers), and refits mean and spread to the elites, smoothed, with
//! a floor on the spread of 2% of each range so the search keeps exploring
//! while it narrows. The spread about halves each iteration, so a search
//! refines around its start more than it travels: it finds an optimum
//! within about a quarter of each range of where it starts (the unit test's
//! bowl), not one across the box.

use std::path::Path;

use anyhow::Context;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// How a search runs.
#[derive(Debug, Clone, Copy)]
pub struct Search<'a, const N: usize> {
    /// Lower and upper bound of each parameter.
    pub bounds: &'a [(f32, f32); N],
    /// Candidates per iteration.
    pub population: usize,
    /// Candidates kept to refit the distribution.
    pub elites: usize,
    /// Iterations.
    pub iterations: usize,
    /// Seed of the sampler.
    pub seed: u64,
}

/// One iteration of a search, as its result file records it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Iteration<T> {
    /// 1-based.
    pub iteration: usize,
    /// The best candidate's score on this iteration's episodes: the win
    /// rate of the side searched (less the damage term of
    /// `tune-doctrine --damage-weight`, when set).
    pub best_win_rate: f64,
    /// The elites' mean score.
    pub elite_win_rate: f64,
    /// The refitted mean.
    pub mean: T,
}

impl<const N: usize> Search<'_, N> {
    fn clamp(&self, v: [f32; N]) -> [f32; N] {
        std::array::from_fn(|i| v[i].clamp(self.bounds[i].0, self.bounds[i].1))
    }

    /// Runs the search from `start` with a spread of `share` of each
    /// parameter's range. `score(iteration, candidate)` rates a candidate
    /// by a win rate (higher is better); `decode` turns numbers into what
    /// they parameterize; `on_iteration` hears each iteration. Returns the
    /// final mean, decoded, and the search's course.
    pub fn run<T: Clone>(
        &self,
        start: [f32; N],
        share: f32,
        mut score: impl FnMut(usize, &[f32; N]) -> anyhow::Result<f64>,
        decode: impl Fn([f32; N]) -> T,
        mut on_iteration: impl FnMut(&Iteration<T>),
    ) -> anyhow::Result<(T, Vec<Iteration<T>>)> {
        anyhow::ensure!(
            self.population >= 2 && self.elites >= 1 && self.elites < self.population,
            "need a population of at least 2 and 1 <= elites < population"
        );
        let range = |i: usize| self.bounds[i].1 - self.bounds[i].0;
        let mut rng = StdRng::seed_from_u64(self.seed);
        let mut mean = self.clamp(start);
        let mut spread: [f32; N] = std::array::from_fn(|i| range(i) * share);
        let mut course = Vec::with_capacity(self.iterations);
        for it in 0..self.iterations {
            let mut scored: Vec<([f32; N], f64)> = Vec::with_capacity(self.population);
            for c in 0..self.population {
                let x = if c == 0 {
                    mean
                } else {
                    self.clamp(std::array::from_fn(|i| {
                        let n: f32 = rng.sample(rand_distr::StandardNormal);
                        mean[i] + spread[i] * n
                    }))
                };
                let s = score(it, &x)?;
                scored.push((x, s));
            }
            scored.sort_by(|a, b| b.1.total_cmp(&a.1));
            let elites = &scored[..self.elites];
            let k = elites.len() as f32;
            let fit_mean: [f32; N] =
                std::array::from_fn(|i| elites.iter().map(|(x, _)| x[i]).sum::<f32>() / k);
            let fit_spread: [f32; N] = std::array::from_fn(|i| {
                (elites
                    .iter()
                    .map(|(x, _)| (x[i] - fit_mean[i]).powi(2))
                    .sum::<f32>()
                    / k)
                    .sqrt()
            });
            for i in 0..N {
                mean[i] = 0.3 * mean[i] + 0.7 * fit_mean[i];
                spread[i] = (0.3 * spread[i] + 0.7 * fit_spread[i]).max(range(i) * 0.02);
            }
            mean = self.clamp(mean);
            let report = Iteration {
                iteration: it + 1,
                best_win_rate: scored[0].1,
                elite_win_rate: elites.iter().map(|(_, s)| s).sum::<f64>() / f64::from(k),
                mean: decode(mean),
            };
            on_iteration(&report);
            course.push(report);
        }
        Ok((decode(mean), course))
    }
}

/// Writes a search's result file (a doctrine file, an attacker file) as
/// pretty JSON at `path`, creating its directory.
pub fn write_result(path: &Path, file: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    // Written beside, then renamed: a run stopped mid-write leaves the old
    // file or none, never half of one (resumable commands skip what exists).
    let name = path
        .file_name()
        .with_context(|| format!("{} names no file", path.display()))?;
    let tmp = path.with_file_name(format!(".{}.tmp", name.to_string_lossy()));
    std::fs::write(&tmp, serde_json::to_vec_pretty(file)?)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_peak_of_a_bowl_inside_its_bounds() {
        let bounds = [(-10.0, 10.0), (0.0, 100.0)];
        let search = Search {
            bounds: &bounds,
            population: 24,
            elites: 6,
            iterations: 25,
            seed: 3,
        };
        let mut steps = 0;
        let (best, course) = search
            .run(
                [-2.0, 45.0],
                0.25,
                // A bowl, equally steep across each parameter's range.
                |_, x| {
                    Ok(-f64::from(
                        ((x[0] - 3.0) / 20.0).powi(2) + ((x[1] - 20.0) / 100.0).powi(2),
                    ))
                },
                |x| x,
                |_| steps += 1,
            )
            .unwrap();
        assert_eq!(steps, 25);
        assert_eq!(course.len(), 25);
        assert_eq!(course[24].iteration, 25);
        // Within 5% of each range of the peak.
        assert!((best[0] - 3.0).abs() < 1.0, "{best:?}");
        assert!((best[1] - 20.0).abs() < 5.0, "{best:?}");
    }

    #[test]
    fn refuses_a_population_without_room_for_elites() {
        let bounds = [(0.0, 1.0)];
        let search = Search {
            bounds: &bounds,
            population: 4,
            elites: 4,
            iterations: 1,
            seed: 1,
        };
        assert!(search
            .run([0.5], 0.25, |_, _| Ok(0.0), |x| x, |_| ())
            .is_err());
    }
}
