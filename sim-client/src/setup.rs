//! What to simulate, as the command line names it: the opponent choices
//! (`--opponent`), the scenario they are put into, and the derivation of
//! episode seeds and ids shared by every subcommand.

use sim::opponents::{AdaptiveConfig, OpponentConfig, Tactic};
use sim::{Preset, ScenarioConfig};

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

    /// Parses `--opponent`: a tactic name, `adaptive`, `random-rule` (a tactic
    /// drawn per episode) or `all`; several may be given comma-separated.
    pub fn parse_list(s: &str) -> anyhow::Result<Vec<Opponent>> {
        let mut out = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            match part {
                "all" => out.extend(Opponent::all()),
                "random-rule" => out.push(Opponent {
                    name: "random-rule",
                    config: OpponentConfig::RandomRule,
                }),
                name => out.push(
                    Opponent::all()
                        .into_iter()
                        .find(|o| o.name == name)
                        .ok_or_else(|| {
                            anyhow::anyhow!(
                                "unknown opponent {name:?} (known: straight-charge, pack, \
                                 circle-patrol, decoy-flank, evasive-charge, adaptive, \
                                 random-rule, all)"
                            )
                        })?,
                ),
            }
        }
        anyhow::ensure!(!out.is_empty(), "no opponent given");
        Ok(out)
    }

    /// Whether this is one of the rule tactics (the calibration's "rule" mean).
    pub fn is_rule(&self) -> bool {
        matches!(self.config, OpponentConfig::Rule(_))
    }
}

/// The scenario of `preset` against `opponent`.
pub fn scenario(preset: Preset, opponent: &Opponent) -> ScenarioConfig {
    let mut cfg = preset.config();
    cfg.opponent = opponent.config;
    cfg
}

/// The seed of episode `k` (0-based) of a run with `base_seed`: SplitMix64 of
/// `(base_seed, k + 1)`, the derivation `sim::evaluate` uses, so that a
/// baseline `eval` reproduces the crate's calibration table episode for episode.
pub fn episode_seed(base_seed: u64, k: u64) -> u64 {
    let mut z = base_seed ^ (k + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A run id: unique enough to keep two runs against one service apart in its
/// session table (process id and start time).
pub fn run_id() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    format!(
        "{:x}{:05x}",
        std::process::id(),
        t.subsec_micros() ^ (t.as_secs() as u32 & 0xfffff)
    )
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
        assert!(Opponent::parse_list("").is_err());
    }

    #[test]
    fn seeds_match_sim_evaluate() {
        // sim::evaluate resets episode k to mix(base, k + 1); the episode's
        // summary records that seed.
        let cfg = sim::Preset::V2v2.config();
        let (_, eps) =
            sim::evaluate(&cfg, 2, 7, |s| sim::Baseline::NoEscorts.build(&cfg, s)).unwrap();
        assert_eq!(eps[0].seed, episode_seed(7, 0));
        assert_eq!(eps[1].seed, episode_seed(7, 1));
    }
}
