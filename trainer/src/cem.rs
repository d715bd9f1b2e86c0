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
//! bowl), not one across the box. With a progress file a search keeps where
//! it stands after every candidate it scores and, run again, resumes there
//! ([`Progress`]): a search against the planner on board outlasts a session.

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

/// Where a search stands, written after every candidate it scores when it
/// runs with a progress file ([`Search::run`]): what the search is and
/// every score so far, in the order the candidates were drawn. A resumed
/// search replays the sampler (its draws do not depend on the scores) with
/// these scores in place of scoring, so it draws, refits, reports and ends
/// exactly as if it had never stopped, and scores only what is left.
#[derive(Debug, Clone, Serialize)]
pub struct Progress<T> {
    /// What the search is: the sampler's settings, its start, and what the
    /// caller says shapes a candidate's score (escort, episodes, seeds).
    /// Only the same search resumes from this file. The iteration count is
    /// not part of it, so a finished search can be resumed with more.
    pub search: serde_json::Value,
    /// Every candidate's score so far, in draw order (`population` per
    /// iteration), written as decimal text: Rust reads that back to the
    /// bit, where a JSON number may come back a bit off.
    pub scores: Vec<String>,
    /// The finished iterations, for a reader (a resumed search recomputes
    /// them from the scores, and does not read them).
    pub course: Vec<Iteration<T>>,
}

/// What a resumed search reads of its progress file.
#[derive(Deserialize)]
struct Stored {
    search: serde_json::Value,
    scores: Vec<String>,
}

/// Whether two searches' settings are the same: equal, but for numbers
/// that agree to 12 significant digits (a JSON number is not always read
/// back to the last bit).
fn same_search(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value;
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => match (x.as_f64(), y.as_f64()) {
            (Some(x), Some(y)) => x == y || (x - y).abs() <= 1e-12 * x.abs().max(y.abs()),
            _ => x == y,
        },
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(x, y)| same_search(x, y))
        }
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(k, v)| y.get(k).is_some_and(|w| same_search(v, w)))
        }
        _ => a == b,
    }
}

impl<const N: usize> Search<'_, N> {
    fn clamp(&self, v: [f32; N]) -> [f32; N] {
        std::array::from_fn(|i| v[i].clamp(self.bounds[i].0, self.bounds[i].1))
    }

    /// What identifies this search in a progress file: the caller's
    /// `shape` with the sampler's settings and the start.
    fn identity(
        &self,
        start: [f32; N],
        share: f32,
        shape: &serde_json::Value,
    ) -> serde_json::Value {
        serde_json::json!({
            "population": self.population,
            "elites": self.elites,
            "seed": self.seed,
            "bounds": self.bounds.to_vec(),
            "start": start.to_vec(),
            "share": share,
            "scored_by": shape,
        })
    }

    /// Runs the search from `start` with a spread of `share` of each
    /// parameter's range. `score(iteration, candidate)` rates a candidate
    /// by a win rate (higher is better); `decode` turns numbers into what
    /// they parameterize; `on_iteration` hears each iteration (on a resumed
    /// search, the finished ones first). Returns the final mean, decoded,
    /// and the search's course.
    ///
    /// With `progress` (a path, and `shape`: what else decides a score),
    /// the search writes where it stands to that file after every scored
    /// candidate and, when the file is already there, resumes from it: it
    /// runs the search again with the file's scores in place of scoring
    /// ([`Progress`]) and scores only the rest. A file written by another
    /// search is refused, as is one further on than `iterations`.
    pub fn run<T: Clone + Serialize + serde::de::DeserializeOwned>(
        &self,
        start: [f32; N],
        share: f32,
        progress: Option<(&Path, serde_json::Value)>,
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
        let mut course: Vec<Iteration<T>> = Vec::with_capacity(self.iterations);
        let progress = progress.map(|(path, shape)| (path, self.identity(start, share, &shape)));
        // Every score so far, in draw order: the progress file's, then this
        // run's.
        let mut scores: Vec<f64> = Vec::new();
        if let Some((path, search)) = &progress {
            if let Some(p) = read_progress(path)? {
                anyhow::ensure!(
                    same_search(&p.search, search),
                    "{} holds the progress of a different search (its settings: {}; this \
                     one's: {}): delete it to start this search afresh, or write elsewhere",
                    path.display(),
                    p.search,
                    search
                );
                scores = p
                    .scores
                    .iter()
                    .map(|s| s.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .with_context(|| {
                        format!("{} holds a score that is not a number", path.display())
                    })?;
                anyhow::ensure!(
                    scores.len() <= self.iterations * self.population,
                    "{} has scored {} candidates, more than a search of {} iterations of {}",
                    path.display(),
                    scores.len(),
                    self.iterations,
                    self.population
                );
                eprintln!(
                    "resuming the search in {}: {} of {} iterations finished, {} of the next \
                     iteration's {} candidates scored",
                    path.display(),
                    scores.len() / self.population,
                    self.iterations,
                    scores.len() % self.population,
                    self.population
                );
            }
        }
        let known = scores.len();
        let save = |scores: &[f64], course: &[Iteration<T>]| -> anyhow::Result<()> {
            let Some((path, search)) = &progress else {
                return Ok(());
            };
            write_result(
                path,
                &Progress {
                    search: search.clone(),
                    scores: scores.iter().map(|s| s.to_string()).collect(),
                    course: course.to_vec(),
                },
            )
        };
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
                let n = it * self.population + c;
                let s = if n < known {
                    scores[n]
                } else {
                    let s = score(it, &x)?;
                    scores.push(s);
                    save(&scores, &course)?;
                    s
                };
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
            save(&scores, &course)?;
        }
        Ok((decode(mean), course))
    }
}

/// The progress file at `path`, or `None` when there is none yet.
fn read_progress(path: &Path) -> anyhow::Result<Option<Stored>> {
    match std::fs::read(path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .with_context(|| format!("{} is not a search's progress file", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

/// Where a search writing its result to `out` keeps its progress:
/// `NAME.search.json` beside `NAME.json`.
pub fn progress_path(out: &Path) -> std::path::PathBuf {
    out.with_extension("search.json")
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
                None,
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

    /// The bowl of the test above, and a search of it.
    fn bowl(x: &[f32; 2]) -> f64 {
        -f64::from(((x[0] - 3.0) / 20.0).powi(2) + ((x[1] - 20.0) / 100.0).powi(2))
    }

    const BOWL: [(f32, f32); 2] = [(-10.0, 10.0), (0.0, 100.0)];

    fn bowl_search(iterations: usize, seed: u64) -> Search<'static, 2> {
        Search {
            bounds: &BOWL,
            population: 6,
            elites: 2,
            iterations,
            seed,
        }
    }

    type Run = anyhow::Result<([f32; 2], Vec<Iteration<[f32; 2]>>)>;

    /// Runs `search` with a progress file at `path`, stopping (an error
    /// from the score, as a stopped process) after `stop_after` scores;
    /// returns the result and the candidates it scored.
    fn run_until(search: &Search<'_, 2>, path: &Path, stop_after: usize) -> (Run, Vec<[f32; 2]>) {
        let mut scored = Vec::new();
        let shape = serde_json::json!({"scored_on": "the bowl"});
        let result = search.run(
            // 1.904685_f32 is 1.9046850204467773 as a JSON number, which
            // serde_json reads back as 1.9046850204467771.
            [1.904_685, 45.0],
            0.25,
            Some((path, shape)),
            |_, x| {
                anyhow::ensure!(scored.len() < stop_after, "stopped");
                scored.push(*x);
                // As train-attackers scores: one less the escorts' win
                // rate over 48 episodes. So scores tie, and some (such as
                // 0.27083333333333337) JSON does not read back exactly.
                let escorts_won = (48.0 * -bowl(x)).round().min(48.0);
                Ok(1.0 - escorts_won / 48.0)
            },
            |x| x,
            |_| (),
        );
        (result, scored)
    }

    #[test]
    fn a_stopped_search_resumes_from_its_progress_file_as_if_it_never_stopped() {
        let dir = tempfile::tempdir().unwrap();
        let whole = dir.path().join("whole.search.json");
        let (once, all) = run_until(&bowl_search(4, 5), &whole, usize::MAX);
        let (once, course) = once.unwrap();
        assert_eq!(all.len(), 4 * 6);
        // Stopped twice: inside an iteration, then between two.
        let path = dir.path().join("stopped.search.json");
        let (first, a) = run_until(&bowl_search(4, 5), &path, 9);
        assert!(first.is_err());
        let (second, b) = run_until(&bowl_search(4, 5), &path, 9);
        assert!(second.is_err());
        let (last, c) = run_until(&bowl_search(4, 5), &path, usize::MAX);
        let (resumed, resumed_course) = last.unwrap();
        // Each candidate scored once, the same candidates in the same order.
        assert_eq!([a, b, c].concat(), all);
        assert_eq!(resumed, once);
        assert_eq!(
            serde_json::to_value(&resumed_course).unwrap(),
            serde_json::to_value(&course).unwrap()
        );
        // A finished search resumed with more iterations goes on from its
        // end, drawing what a longer search would have drawn.
        let (longer, all6) = run_until(&bowl_search(6, 5), &dir.path().join("six"), usize::MAX);
        let (more, extra) = run_until(&bowl_search(6, 5), &path, usize::MAX);
        assert_eq!([all, extra].concat(), all6);
        assert_eq!(more.unwrap().0, longer.unwrap().0);
    }

    #[test]
    fn a_progress_file_resumes_only_its_own_search() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.search.json");
        let (done, _) = run_until(&bowl_search(3, 5), &path, usize::MAX);
        done.unwrap();
        // Another sampler seed is another search.
        let (other, scored) = run_until(&bowl_search(3, 6), &path, usize::MAX);
        let err = other.unwrap_err().to_string();
        assert!(err.contains("progress of a different search"), "{err}");
        assert!(err.contains("delete it"), "{err}");
        assert!(scored.is_empty());
        // So is another score.
        let err = bowl_search(3, 5)
            .run(
                [1.904_685, 45.0],
                0.25,
                Some((&path, serde_json::json!({"scored_on": "a ridge"}))),
                |_, x| Ok(bowl(x)),
                |x| x,
                |_| (),
            )
            .unwrap_err()
            .to_string();
        assert!(err.contains("different search"), "{err}");
        // Fewer iterations than it has finished.
        let (short, _) = run_until(&bowl_search(2, 5), &path, usize::MAX);
        let err = short.unwrap_err().to_string();
        assert!(err.contains("has scored 18 candidates"), "{err}");
        // Not a progress file.
        std::fs::write(&path, "{}").unwrap();
        let (junk, _) = run_until(&bowl_search(3, 5), &path, usize::MAX);
        let err = format!("{:#}", junk.unwrap_err());
        assert!(err.contains("is not a search's progress file"), "{err}");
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
            .run([0.5], 0.25, None, |_, _| Ok(0.0), |x| x, |_| ())
            .is_err());
    }
}
