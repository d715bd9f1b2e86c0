//! The replay buffer: whole episodes stored compactly per tick (the
//! encoding's un-normalized features, the escorts' actions, the team
//! reward, and for relabelled policy episodes the scripted escort's
//! actions on the same observations), bounded in transitions and in bytes
//! (the oldest episodes go first), sampled as segments rebuilt by index that
//! never cross an episode boundary.
//!
//! A segment is the run of ticks `[start, end]` of one episode: its loss
//! transitions are `lo..end` (each from tick `j` to `j + 1`), and the ticks
//! before `lo` are burn-in, so that a segment that starts mid-episode still
//! gives the streaming actor its whole receptive field.

use std::collections::VecDeque;

use policy::encoding::TickFeatures;
use rand::Rng;

/// Where an episode came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The policy being trained (with exploration).
    Policy,
    /// A demonstration: the scripted escort, or a logged fleet episode.
    Demonstration,
}

/// One stored episode of `n` transitions.
#[derive(Debug, Clone)]
pub struct StoredEpisode {
    /// Features of ticks `0..=n` (the last is the observation after the final step).
    pub ticks: Vec<TickFeatures>,
    /// `n * escorts * 2` actions (thrust, rudder), tick-major.
    pub actions: Vec<f32>,
    /// `n` team rewards.
    pub rewards: Vec<f32>,
    /// The episode ended by its outcome (no bootstrap after the last step);
    /// false when it was cut short (a truncated log).
    pub terminal: bool,
    /// Who drove the escorts.
    pub source: Source,
    /// Escorts in the swarm.
    pub escorts: usize,
    /// DAgger labels of a policy episode: what the scripted escort would
    /// have done at each of its observations, laid out like `actions`.
    /// Demonstrations need none (their actions are the labels).
    pub labels: Option<Vec<f32>>,
}

fn tick_bytes(t: &TickFeatures) -> usize {
    let f = std::mem::size_of::<f32>();
    t.adversary.len() * policy::encoding::ADVERSARY_FEATURES * f
        + t.escorts
            .iter()
            .map(|e| {
                (e.ego.len()
                    + e.tactical.len()
                    + e.threats.len() * policy::encoding::THREAT_FEATURES
                    + e.radar.len() * policy::encoding::RADAR_FEATURES
                    + e.optical.len() * policy::encoding::OPTICAL_FEATURES
                    + e.friendly.len() * policy::encoding::FRIENDLY_FEATURES)
                    * f
                    + 5 * std::mem::size_of::<Vec<f32>>()
            })
            .sum::<usize>()
        + std::mem::size_of::<TickFeatures>()
}

impl StoredEpisode {
    /// Transitions in the episode.
    pub fn transitions(&self) -> usize {
        self.rewards.len()
    }

    /// The behaviour-cloning targets of the episode's transitions, laid
    /// out like `actions`: a demonstration's own actions, or a policy
    /// episode's DAgger labels; `None` for an unlabelled policy episode.
    pub fn cloning_targets(&self) -> Option<&[f32]> {
        match self.source {
            Source::Demonstration => Some(&self.actions),
            Source::Policy => self.labels.as_deref(),
        }
    }

    /// Checks the lengths agree.
    pub fn validate(&self) -> anyhow::Result<()> {
        let n = self.rewards.len();
        anyhow::ensure!(n > 0, "an episode needs at least one transition");
        anyhow::ensure!(
            self.ticks.len() == n + 1,
            "{} ticks for {n} transitions (expected n + 1)",
            self.ticks.len()
        );
        anyhow::ensure!(
            self.actions.len() == n * self.escorts * 2,
            "{} action values for {n} transitions of {} escorts",
            self.actions.len(),
            self.escorts
        );
        anyhow::ensure!(
            self.ticks.iter().all(|t| t.escorts.len() == self.escorts),
            "a tick's escort count differs from the episode's {}",
            self.escorts
        );
        if let Some(labels) = &self.labels {
            anyhow::ensure!(
                labels.len() == self.actions.len(),
                "{} label values for {} action values",
                labels.len(),
                self.actions.len()
            );
        }
        anyhow::ensure!(
            self.rewards
                .iter()
                .chain(&self.actions)
                .chain(self.labels.iter().flatten())
                .all(|v| v.is_finite()),
            "non-finite reward, action or label"
        );
        Ok(())
    }

    /// Approximate bytes held.
    pub fn bytes(&self) -> usize {
        self.ticks.iter().map(tick_bytes).sum::<usize>()
            + (self.actions.len() + self.rewards.len() + self.labels.as_ref().map_or(0, Vec::len))
                * std::mem::size_of::<f32>()
    }
}

/// A sampled segment, by index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    /// Index into [`Replay::episode`] at sampling time.
    pub episode: usize,
    /// First tick (burn-in starts here).
    pub start: usize,
    /// First loss transition.
    pub lo: usize,
    /// Last tick (the next state of the last loss transition).
    pub end: usize,
}

impl Segment {
    /// Ticks in the segment.
    pub fn len(&self) -> usize {
        self.end - self.start + 1
    }

    /// Where tick `j` of the segment sits in its row of a batch whose
    /// segments are left-padded to `t` ticks (`learner::Batch`).
    pub fn position(&self, t: usize, j: usize) -> usize {
        t - self.len() + (j - self.start)
    }

    /// Whether it holds no tick (never, for a sampled segment).
    pub fn is_empty(&self) -> bool {
        self.end < self.start
    }
}

/// The bounded episode store.
#[derive(Debug, Default)]
pub struct Replay {
    episodes: VecDeque<(StoredEpisode, usize)>,
    /// Cumulative transitions before each episode (for uniform sampling).
    offsets: Vec<usize>,
    transitions: usize,
    bytes: usize,
    max_transitions: usize,
    max_bytes: usize,
    added: u64,
    evicted: u64,
}

impl Replay {
    /// An empty buffer holding at most `max_transitions` transitions and
    /// `max_bytes` bytes of features.
    pub fn new(max_transitions: usize, max_bytes: usize) -> Self {
        Self {
            max_transitions,
            max_bytes,
            ..Self::default()
        }
    }

    /// Adds an episode (validated), evicting the oldest ones while either
    /// bound is exceeded; an episode alone over a bound is refused.
    pub fn push(&mut self, ep: StoredEpisode) -> anyhow::Result<()> {
        ep.validate()?;
        let bytes = ep.bytes();
        anyhow::ensure!(
            ep.transitions() <= self.max_transitions && bytes <= self.max_bytes,
            "an episode of {} transitions and {bytes} bytes exceeds the replay bounds",
            ep.transitions()
        );
        self.transitions += ep.transitions();
        self.bytes += bytes;
        self.episodes.push_back((ep, bytes));
        self.added += 1;
        while self.transitions > self.max_transitions || self.bytes > self.max_bytes {
            let (old, b) = self
                .episodes
                .pop_front()
                .expect("over a bound means not empty");
            self.transitions -= old.transitions();
            self.bytes -= b;
            self.evicted += 1;
        }
        self.offsets.clear();
        let mut at = 0;
        for (e, _) in &self.episodes {
            self.offsets.push(at);
            at += e.transitions();
        }
        Ok(())
    }

    /// Transitions held.
    pub fn transitions(&self) -> usize {
        self.transitions
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// Episodes held.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// Whether it is empty.
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Episodes added and evicted since creation.
    pub fn counts(&self) -> (u64, u64) {
        (self.added, self.evicted)
    }

    /// The episode at `i` (oldest first).
    pub fn episode(&self, i: usize) -> &StoredEpisode {
        &self.episodes[i].0
    }

    /// The segment whose last loss transition is transition `j` of episode
    /// `episode` (or the episode's last, near its end), with `loss` loss
    /// transitions at most and `burn_in` ticks before them, all inside the
    /// episode.
    pub fn segment_at(&self, episode: usize, j: usize, loss: usize, burn_in: usize) -> Segment {
        let n = self.episode(episode).transitions();
        let end = (j + 1).clamp(loss.min(n), n);
        let lo = end.saturating_sub(loss);
        Segment {
            episode,
            start: lo.saturating_sub(burn_in),
            lo,
            end,
        }
    }

    /// `count` segments, their last loss transition drawn uniformly over all
    /// transitions held.
    pub fn sample(
        &self,
        rng: &mut impl Rng,
        count: usize,
        loss: usize,
        burn_in: usize,
    ) -> Vec<Segment> {
        if self.transitions == 0 {
            return Vec::new();
        }
        (0..count)
            .map(|_| {
                let u = rng.random_range(0..self.transitions);
                let episode = self.offsets.partition_point(|&o| o <= u) - 1;
                self.segment_at(episode, u - self.offsets[episode], loss, burn_in)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::encoding::EscortFeatures;
    use rand::SeedableRng;

    /// An episode of `n` transitions whose tick `t` carries `id * 1000 + t`
    /// in its first ego feature, so a segment shows where it came from.
    fn episode(id: usize, n: usize) -> StoredEpisode {
        let tick = |t: usize| TickFeatures {
            escorts: vec![EscortFeatures {
                ego: [(id * 1000 + t) as f32; policy::encoding::EGO_FEATURES],
                radar: vec![],
                optical: vec![],
                friendly: vec![],
                threats: vec![],
                tactical: [0.0; policy::encoding::TACTICAL_FEATURES],
            }],
            adversary: vec![],
        };
        StoredEpisode {
            ticks: (0..=n).map(tick).collect(),
            actions: vec![0.5; n * 2],
            rewards: vec![1.0; n],
            terminal: true,
            source: Source::Policy,
            escorts: 1,
            labels: None,
        }
    }

    #[test]
    fn segments_stay_inside_their_episode_with_burn_in_clipped_at_the_start() {
        let mut r = Replay::new(10_000, 1 << 30);
        for (id, n) in [(1, 5), (2, 40), (3, 12)] {
            r.push(episode(id, n)).unwrap();
        }
        // Near the start: no burn-in before tick 0, at least `loss` transitions when there are.
        let s = r.segment_at(1, 2, 8, 14);
        assert_eq!((s.start, s.lo, s.end), (0, 0, 8));
        // Mid-episode: full burn-in before the loss transitions.
        let s = r.segment_at(1, 30, 8, 14);
        assert_eq!((s.start, s.lo, s.end), (9, 23, 31));
        // A short episode: everything it has, never past its last tick.
        let s = r.segment_at(0, 4, 8, 14);
        assert_eq!((s.start, s.lo, s.end), (0, 0, 5));
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        for s in r.sample(&mut rng, 2000, 8, 14) {
            let ep = r.episode(s.episode);
            assert!(
                s.start <= s.lo && s.lo < s.end && s.end <= ep.transitions(),
                "{s:?}"
            );
            assert!(s.lo - s.start <= 14 && s.end - s.lo <= 8, "{s:?}");
            let id = ep.ticks[0].escorts[0].ego[0] as usize / 1000;
            for (k, t) in ep.ticks[s.start..=s.end].iter().enumerate() {
                // Rebuilt by index: consecutive ticks of one episode.
                assert_eq!(t.escorts[0].ego[0] as usize, id * 1000 + s.start + k);
            }
        }
    }

    #[test]
    fn bounds_in_transitions_and_bytes_evict_the_oldest() {
        let mut r = Replay::new(100, 1 << 30);
        for id in 0..5 {
            r.push(episode(id, 30)).unwrap();
        }
        assert_eq!(r.transitions(), 90, "the oldest two went");
        assert_eq!(r.counts(), (5, 2));
        assert_eq!(r.episode(0).ticks[0].escorts[0].ego[0], 2000.0);

        let one = episode(0, 30).bytes();
        let mut r = Replay::new(1_000_000, 2 * one + one / 2);
        for id in 0..4 {
            r.push(episode(id, 30)).unwrap();
        }
        assert_eq!(r.len(), 2);
        assert!(r.bytes() <= 2 * one + one / 2);
        // An episode alone over a bound is refused, not stored.
        let mut small = Replay::new(10, 1 << 30);
        assert!(small.push(episode(0, 30)).is_err());
        assert!(small.is_empty());
    }

    #[test]
    fn inconsistent_episodes_are_refused() {
        let mut r = Replay::new(1000, 1 << 30);
        let mut e = episode(0, 10);
        e.rewards.pop();
        assert!(r
            .push(e)
            .unwrap_err()
            .to_string()
            .contains("ticks for 9 transitions"));
        let mut e = episode(0, 10);
        e.actions[3] = f32::NAN;
        assert!(r.push(e).is_err());
    }
}
