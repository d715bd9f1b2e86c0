//! The Cooperative Escort and Defense simulator (paper 4.1): a 10 km x 10 km
//! sea with parry2d obstacles, an HVU on a waypoint path, N escort USVs and M
//! attacking USVs, radar and optical sensors, interception with double teams,
//! rule, adaptive, learned (attack plans) and policy-driven opponents, scripted baselines, vectorized
//! stepping and the paper's metrics. Deterministic for a seed; no async, no ML,
//! no protobuf: the service, the trainer and the sim client all drive it
//! through [`Env`]/[`VecEnv`] and the `domain` types.
//!
//! Calibration (4v3 benchmark; numbers, method and reasoning in the crate's
//! `CALIBRATION.md`, table from `examples/calibrate.rs`): escorts 17 m/s,
//! attackers 16 m/s, HVU 6 m/s on a 1.5 km route (250 s nominal, 1.2x time
//! limit = 1500 ticks at 5 Hz); weapon range 600 m at 3 points/s per attacker
//! against a 100-point threshold; intercept radius 100 m, 45 s to neutralize
//! alone, 8 s with a double team. The scripted escort wins about two thirds
//! of 4v3 episodes, random and absent escorts almost none.
//!
//! Entry points: [`Env`] (one episode at a time), [`VecEnv`] (many, auto-reset),
//! [`Preset`] / [`ScenarioConfig`] / [`Opponent`] (what to simulate; [`episode_seed`]
//! numbers a run's episodes), [`Baseline`] and
//! [`EscortController`] (who drives the escorts), [`AttackerPolicy`] (who drives
//! the attackers, for learned opponents), [`evaluate`] / [`MetricsSummary`]
//! (the paper's metrics with 95% intervals).

pub mod attack_plan;
pub mod boat;
pub mod config;
pub mod controllers;
pub mod env;
pub mod error;
pub mod geometry;
pub mod metrics;
pub mod opponents;
pub mod planner;
pub mod scenario;
mod sensors;
pub mod setup;
pub mod vec_env;
pub mod world;

pub use attack_plan::{AttackPlan, LearnedAttacker};
pub use boat::BoatConfig;
pub use config::{Preset, ScenarioConfig};
pub use controllers::{Baseline, EscortController, HoldStill, RandomEscort, ScriptedEscort};
pub use env::{Env, EpisodeSummary, Outcome, RewardComponents, StepEvents, StepResult};
pub use error::ConfigError;
pub use geometry::{FixedLayout, LayoutConfig, Map, NamedLayout, ProceduralLayout};
pub use metrics::{evaluate, run_episode, Interval, MetricsSummary};
pub use opponents::{
    AdaptiveConfig, AdaptiveOpponent, AttackerObservation, AttackerPolicy, OpponentConfig,
    PlannedAttack, RuleOpponent, Tactic, TacticMix,
};
pub use scenario::{Scenario, ScenarioError, ScenarioId, ScenarioMix};
pub use setup::{episode_seed, Opponent};
pub use vec_env::VecEnv;
pub use world::{AttackerState, BoatState, HvuTruth, World};
