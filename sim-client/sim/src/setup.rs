//! What to simulate, as the command lines name it: the opponent choices
//! (`--opponent`), the scenario they are put into, and the derivation of
//! episode seeds every evaluation shares (the sim client's, the trainer's
//! and [`crate::evaluate`]), so a seed set means the same episodes
//! everywhere.

use crate::attack_plan::learned;
use crate::config::{Preset, ScenarioConfig};
use crate::env::mix;
use crate::error::ConfigError;
use crate::opponents::{AdaptiveConfig, OpponentConfig, Tactic};

/// One opponent a run can be evaluated against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Opponent {
    /// Its name on the command line and in reports.
    pub name: &'static str,
    /// What it configures.
    pub config: OpponentConfig,
}

impl Opponent {
    /// The five rule tactics, then the adaptive opponent: what `all` means.
    pub fn all() -> Vec<Opponent> {
        let mut v: Vec<Opponent> = Tactic::ALL
            .iter()
            .map(|t| Opponent {
                name: t.name(),
                config: OpponentConfig::Rule(*t),
            })
            .collect();
        v.push(Opponent {
            name: "adaptive",
            config: OpponentConfig::Adaptive(AdaptiveConfig::default()),
        });
        v
    }

    /// The bundled learned attackers, each by its name
    /// (`learned-vs-scripted`, ...; [`crate::attack_plan::learned`]).
    pub fn learned() -> Vec<Opponent> {
        learned()
            .iter()
            .map(|a| Opponent {
                name: a.name,
                config: OpponentConfig::Planned(a.plan),
            })
            .collect()
    }

    /// Parses `--opponent`: a tactic name, `adaptive`, `random-rule` (a tactic
    /// drawn per episode), `all` (the five tactics and `adaptive`), `learned`
    /// (a bundled learned attacker drawn per episode) or one learned attacker
    /// by name; several may be given comma-separated.
    pub fn parse_list(s: &str) -> Result<Vec<Opponent>, ConfigError> {
        let mut out = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            match part {
                "all" => out.extend(Opponent::all()),
                "random-rule" => out.push(Opponent {
                    name: "random-rule",
                    config: OpponentConfig::RandomRule,
                }),
                "learned" => out.push(Opponent {
                    name: "learned",
                    config: OpponentConfig::Learned,
                }),
                name => out.push(
                    Opponent::all()
                        .into_iter()
                        .chain(Opponent::learned())
                        .find(|o| o.name == name)
                        .ok_or_else(|| ConfigError::UnknownOpponent(name.to_string()))?,
                ),
            }
        }
        if out.is_empty() {
            return Err(ConfigError::NoOpponent);
        }
        Ok(out)
    }

    /// Whether this is one of the rule tactics (the calibration's "rule" mean).
    pub fn is_rule(&self) -> bool {
        matches!(self.config, OpponentConfig::Rule(_))
    }

    /// The scenario of `preset` against this opponent.
    pub fn scenario(&self, preset: Preset) -> ScenarioConfig {
        let mut cfg = preset.config();
        cfg.opponent = self.config;
        cfg
    }
}

/// The seed of episode `k` (0-based) of a run with `base_seed`: SplitMix64 of
/// `(base_seed, k + 1)`, the derivation [`crate::evaluate`] uses, so that a
/// baseline `eval` reproduces the crate's calibration table episode for episode.
pub fn episode_seed(base_seed: u64, k: u64) -> u64 {
    mix(base_seed, k + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opponent_lists_parse() {
        assert_eq!(Opponent::parse_list("all").unwrap().len(), 6);
        let two = Opponent::parse_list("pack, adaptive").unwrap();
        assert_eq!(two[0].name, "pack");
        assert!(two[0].is_rule() && !two[1].is_rule());
        assert!(Opponent::parse_list("kamikaze").is_err());
        let learned = Opponent::parse_list("learned,learned-vs-policy").unwrap();
        assert_eq!(learned[0].config, OpponentConfig::Learned);
        assert!(matches!(learned[1].config, OpponentConfig::Planned(_)));
        assert!(!learned[0].is_rule());
        assert!(Opponent::parse_list("").is_err());
    }

    #[test]
    fn seeds_match_sim_evaluate() {
        // sim::evaluate resets episode k to mix(base, k + 1); the episode's
        // summary records that seed.
        let cfg = Preset::V2v2.config();
        let (_, eps) =
            crate::evaluate(&cfg, 2, 7, |s| crate::Baseline::NoEscorts.build(&cfg, s)).unwrap();
        assert_eq!(eps[0].seed, episode_seed(7, 0));
        assert_eq!(eps[1].seed, episode_seed(7, 1));
    }
}
