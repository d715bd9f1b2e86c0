//! The simulator's one error: a scenario configuration that cannot run
//! (a field out of range, an unknown preset or opponent name), or planner
//! settings that cannot plan.

/// A configuration that cannot run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A field is out of its allowed range.
    #[error("invalid scenario config: {field} {reason}")]
    Invalid {
        /// The offending field, dotted path.
        field: &'static str,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A part of a fixed layout that cannot run (its place named).
    #[error("invalid scenario config: {field} {reason}")]
    Layout {
        /// The offending field, dotted path with indices.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// No preset by that name.
    #[error("unknown scenario preset {0:?} (known: 2v2, 4v3, 6v5, 4v4, 4v3-noise)")]
    UnknownPreset(String),
    /// No opponent by that name.
    #[error(
        "unknown opponent {0:?} (known: straight-charge, pack, circle-patrol, decoy-flank, \
         evasive-charge, adaptive, random-rule, all, learned, scenario)"
    )]
    UnknownOpponent(String),
    /// Planner settings that cannot plan ([`crate::planner::PlannerConfig`]).
    #[error("invalid planner settings: {0}")]
    Planner(String),
    /// An opponent list that names none.
    #[error("no opponent given")]
    NoOpponent,
}
