//! The adversarial curriculum (3.4.2): the escorts first face the rule
//! tactics, then the learned attackers (attack plans this trainer learned
//! with the roles swapped, `trainer train-attackers`, bundled in the
//! simulator as opponent `learned`), then the adaptive attacker that
//! switches tactics against them. A stage is passed when the policy's win
//! rate over the last `window` training episodes of that stage reaches the
//! threshold; every advance is returned to the caller, which logs it. Later
//! stages keep drawing a third of their episodes from the earlier ones so
//! that what was learned is not forgotten. Under
//! [`Progression::FinalStage`] (the paper's "w/o Adversarial Curriculum"
//! ablation) a run starts in the last stage and stays there.

use std::collections::VecDeque;

use rand::Rng;
use serde::{Deserialize, Serialize};
use sim::opponents::{AdaptiveConfig, OpponentConfig};
use sim::Opponent;

use crate::config::Progression;

/// A curriculum stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// A rule tactic drawn per episode.
    Rules,
    /// A learned attacker drawn per episode (with rule tactics mixed in).
    Learned,
    /// The adaptive attacker (with the earlier stages mixed in).
    Adaptive,
}

impl Stage {
    /// Stage order.
    pub const ORDER: [Stage; 3] = [Stage::Rules, Stage::Learned, Stage::Adaptive];

    /// The stage's name in logs.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Rules => "rules",
            Stage::Learned => "learned",
            Stage::Adaptive => "adaptive",
        }
    }
}

/// One logged advance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Advance {
    /// Stage left.
    pub from: Stage,
    /// Stage entered.
    pub to: Stage,
    /// Win rate over the window when it happened.
    pub win_rate: f64,
    /// Training episodes of the stage behind that rate.
    pub episodes: usize,
}

/// The curriculum's state (saved with the trainer state).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Curriculum {
    stage: usize,
    threshold: f64,
    window: usize,
    recent: VecDeque<bool>,
    /// Every advance so far.
    pub advances: Vec<Advance>,
}

fn rule() -> Opponent {
    Opponent {
        name: "random-rule",
        config: OpponentConfig::RandomRule,
    }
}

fn learned() -> Opponent {
    Opponent {
        name: "learned",
        config: OpponentConfig::Learned,
    }
}

fn adaptive() -> Opponent {
    Opponent {
        name: "adaptive",
        config: OpponentConfig::Adaptive(AdaptiveConfig::default()),
    }
}

impl Curriculum {
    /// Starts at the first stage, or at the last under
    /// [`Progression::FinalStage`] (where it stays: the last stage never
    /// advances).
    pub fn new(threshold: f64, window: usize, progression: Progression) -> Self {
        Self {
            stage: match progression {
                Progression::Staged => 0,
                Progression::FinalStage => Stage::ORDER.len() - 1,
            },
            threshold,
            window: window.max(1),
            recent: VecDeque::new(),
            advances: Vec::new(),
        }
    }

    /// The current stage.
    pub fn stage(&self) -> Stage {
        Stage::ORDER[self.stage]
    }

    /// The win rate over the current window, if it is full.
    pub fn window_rate(&self) -> Option<f64> {
        (self.recent.len() == self.window)
            .then(|| self.recent.iter().filter(|w| **w).count() as f64 / self.window as f64)
    }

    /// The opponent of the next training episode.
    pub fn opponent(&self, rng: &mut impl Rng) -> Opponent {
        // Keep a third of the episodes on the earlier stages.
        let earlier = self.stage > 0 && rng.random_bool(1.0 / 3.0);
        match self.stage() {
            Stage::Rules => rule(),
            Stage::Learned if earlier => rule(),
            Stage::Learned => learned(),
            Stage::Adaptive if earlier && rng.random_bool(0.5) => rule(),
            Stage::Adaptive if earlier => learned(),
            Stage::Adaptive => adaptive(),
        }
    }

    /// Records a finished policy episode against `opponent`; returns the
    /// advance it caused, if any. Episodes of an earlier stage's opponent
    /// (mixed in) do not count toward the current stage.
    pub fn record(&mut self, opponent: &Opponent, won: bool) -> Option<Advance> {
        let counts = match self.stage() {
            Stage::Rules => opponent.name == "random-rule",
            Stage::Learned => opponent.name == "learned",
            Stage::Adaptive => opponent.name == "adaptive",
        };
        if !counts {
            return None;
        }
        self.recent.push_back(won);
        if self.recent.len() > self.window {
            self.recent.pop_front();
        }
        let rate = self.window_rate()?;
        if rate < self.threshold || self.stage + 1 >= Stage::ORDER.len() {
            return None;
        }
        let advance = Advance {
            from: self.stage(),
            to: Stage::ORDER[self.stage + 1],
            win_rate: rate,
            episodes: self.window,
        };
        self.stage += 1;
        self.recent.clear();
        self.advances.push(advance.clone());
        Some(advance)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn advances_only_on_a_full_window_over_the_threshold() {
        let mut c = Curriculum::new(0.75, 4, Progression::Staged);
        let r = rule();
        // Three wins: the window is not full yet.
        for _ in 0..3 {
            assert_eq!(c.record(&r, true), None);
        }
        // A loss fills it at 3/4 = 0.75: that passes.
        let adv = c.record(&r, false).expect("0.75 reaches the threshold");
        assert_eq!((adv.from, adv.to), (Stage::Rules, Stage::Learned));
        assert_eq!(c.stage(), Stage::Learned);
        // Rule episodes mixed into the learned stage do not count toward it.
        for _ in 0..10 {
            assert_eq!(c.record(&r, true), None);
        }
        assert_eq!(c.window_rate(), None);
        for _ in 0..3 {
            assert_eq!(c.record(&learned(), true), None);
        }
        let adv = c.record(&learned(), true).expect("4/4 passes");
        assert_eq!((adv.from, adv.to), (Stage::Learned, Stage::Adaptive));
        // Neither earlier stage counts toward the adaptive one, and the last
        // stage never advances.
        for _ in 0..10 {
            assert_eq!(c.record(&r, true), None);
            assert_eq!(c.record(&learned(), true), None);
        }
        assert_eq!(c.window_rate(), None);
        for _ in 0..10 {
            assert_eq!(c.record(&adaptive(), true), None);
        }
        assert_eq!(c.advances.len(), 2);
    }

    #[test]
    fn each_stage_draws_its_own_opponent_and_a_third_from_earlier_ones() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut c = Curriculum::new(0.5, 1, Progression::Staged);
        let draw = |c: &Curriculum, rng: &mut rand::rngs::StdRng| {
            let mut names = std::collections::BTreeMap::<&str, usize>::new();
            for _ in 0..3000 {
                *names.entry(c.opponent(rng).name).or_default() += 1;
            }
            names
        };
        assert_eq!(draw(&c, &mut rng).get("random-rule"), Some(&3000));
        c.record(&rule(), true).expect("advances to learned");
        let learned_stage = draw(&c, &mut rng);
        assert!(
            (1850..2150).contains(&learned_stage["learned"]),
            "{learned_stage:?}"
        );
        c.record(&learned(), true).expect("advances to adaptive");
        let adaptive_stage = draw(&c, &mut rng);
        assert!(
            (1850..2150).contains(&adaptive_stage["adaptive"]),
            "{adaptive_stage:?}"
        );
        assert!(adaptive_stage["learned"] > 350 && adaptive_stage["random-rule"] > 350);
    }

    #[test]
    fn without_progression_every_episode_is_drawn_from_the_last_stage() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let mut c = Curriculum::new(0.75, 4, Progression::FinalStage);
        assert_eq!(c.stage(), Stage::Adaptive);
        let mut names = std::collections::BTreeMap::<&str, usize>::new();
        for _ in 0..3000 {
            *names.entry(c.opponent(&mut rng).name).or_default() += 1;
        }
        assert!((1850..2150).contains(&names["adaptive"]), "{names:?}");
        assert!(names["learned"] > 350 && names["random-rule"] > 350);
        // Winning every episode changes nothing: there is no stage to pass.
        for _ in 0..10 {
            assert_eq!(c.record(&adaptive(), true), None);
        }
        assert_eq!(c.stage(), Stage::Adaptive);
        assert!(c.advances.is_empty());
    }

    #[test]
    fn a_window_below_the_threshold_keeps_the_stage() {
        let mut c = Curriculum::new(0.75, 4, Progression::Staged);
        for won in [true, false, true, false, true, false, true, false] {
            assert_eq!(c.record(&rule(), won), None);
        }
        assert_eq!(c.window_rate(), Some(0.5));
        assert_eq!(c.stage(), Stage::Rules);
    }
}
