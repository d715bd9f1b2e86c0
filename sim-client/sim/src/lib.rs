//! The Cooperative Escort and Defense simulator (paper 4.1): a 10 km x 10 km
//! sea with parry2d obstacles, an HVU on a waypoint path, N escort USVs and M
//! attacking USVs, radar and optical sensors, interception with double teams,
//! rule, adaptive and policy-driven opponents, scripted baselines, vectorized
//! stepping and the paper's metrics. Deterministic for a seed; no async, no ML,
//! no protobuf: the service, the trainer and the sim client all drive it
//! through [`Env`]/[`VecEnv`] and the `domain` types.
//!
//! Calibration (4v3 benchmark, see `examples/calibrate.rs` and the crate's
//! `CALIBRATION.md`): escorts 18 m/s, attackers 15 m/s, HVU 6 m/s on a 1.5 km
//! route (250 s nominal, 1.25x time limit); weapon range 400 m at 1 point/s
//! per attacker against a 100-point threshold; intercept radius 120 m, 15 s to
//! neutralize alone and 4 s with a double team.

pub mod config;
pub mod controllers;
pub mod env;
pub mod geometry;
pub mod metrics;
pub mod opponents;
mod sensors;
pub mod vec_env;

pub use config::{ConfigError, Preset, ScenarioConfig};
pub use controllers::{Baseline, EscortController, HoldStill, RandomEscort, ScriptedEscort};
pub use env::{Env, Outcome, RewardComponents, StepEvents, StepResult, World};
pub use geometry::{LayoutConfig, Map, NamedLayout, ProceduralLayout};
pub use metrics::{evaluate, run_episode, EpisodeSummary, Interval, MetricsSummary};
pub use opponents::{
    AdaptiveConfig, AdaptiveOpponent, AttackerObservation, AttackerPolicy, OpponentConfig,
    RuleOpponent, Tactic,
};
pub use vec_env::VecEnv;
