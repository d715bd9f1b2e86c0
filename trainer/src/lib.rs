//! The Picket trainer: learns the Adv-TransAC escort policy (paper 3.4.2,
//! Algorithm 1) from in-process simulator rollouts and logged MCAP episodes,
//! and writes checkpoints the policy service serves.
//!
//! - [`config`]: every hyperparameter; the learning method as one tagged
//!   field; the shim that reads older configurations.
//! - [`presets`]: the presets as data (`trainer/presets/*.toml`, each
//!   extending others), looked up by name or path.
//! - [`critic`]: the centralized critic (GAT over agents per tick, a
//!   transformer over the snapshots, Q head on the joint action).
//! - [`learner`]: the seam of a learning method (`learner::Method`), the
//!   actor every method improves, and one file per method: the
//!   actor-critic (twin critics with targets), PPO, QMIX.
//! - [`init`]: seeded initialization of the trainer's own networks.
//! - [`adam`]: Adam with a savable state, for `--resume`.
//! - [`replay`]: the bounded episode store, segments rebuilt by index.
//! - [`rollout`]: many simulator episodes stepped together, the policy
//!   acting through the service's own batched code path.
//! - [`curriculum`]: rule tactics, then the learned attackers, then the
//!   adaptive attacker.
//! - [`cem`]: the cross-entropy method both searches below share.
//! - [`doctrine`]: `trainer tune-doctrine`, the cross-entropy method over
//!   the scripted escort's doctrine on win rate.
//! - [`attackers`]: `trainer train-attackers`, the same search with the
//!   roles swapped: an attack plan on the attackers' win rate against an
//!   escort (the learned opponents).
//! - [`planner`]: `trainer plan-eval`, the rollout planner over the
//!   doctrine's discrete decisions on branched simulator states, played
//!   beside the doctrine episode for episode (the ceiling probe).
//! - [`plans`]: the plans on the table at a decision (candidate kinds,
//!   options, their features, the planner's decisions as labels), shared
//!   by the planner and the selector.
//! - [`selector`]: the learned plan selector (`trainer plan-fit`).
//! - [`ingest`]: MCAP episodes into replay episodes.
//! - [`eval`]: fixed-seed evaluation tables with 95% intervals.
//! - [`train`]: the run (`trainer train`): warm start, pretraining,
//!   DAgger rounds, interleaved rollouts and updates, evaluation, checkpoints, curves; its
//!   steps are reused by `serve`.
//! - [`serve`]: `trainer serve`, the long-running form: the
//!   `picket.trainer.v1` API (episode uploads, status, checkpoints), a
//!   watched episode directory, learning in cycles, restart without loss.
//! - [`tables`]: `trainer tables`, the paper's Tables 2-6: every variant
//!   (the full model, each ablation) trained under one budget and
//!   evaluated with the scripted escorts on the same episodes, resumable.
//! - [`edge`]: `trainer edge`, a boat's learner in federated training on
//!   Flower (`trainer/federated/`): rounds from the global weights on the
//!   boat's own episodes, updates compressed with error feedback; and the
//!   shore's `.npz` weights in and out of checkpoints.
//! - [`push`]: each checkpoint streamed to the policy service's
//!   `PolicyAdmin/LoadWeights`.
//!
//! The policy itself (networks, encoding, checkpoints) is the `policy`
//! crate's, the same code the service runs: training builds it with
//! composed kernels (candle's fused ones have no backward pass), acting
//! with fused ones.

pub mod adam;
pub mod attackers;
pub mod cem;
pub mod config;
pub mod critic;
pub mod curriculum;
pub mod doctrine;
pub mod edge;
pub mod eval;
pub mod ingest;
pub mod init;
pub mod jsonl;
pub mod learner;
pub mod normalize;
pub mod planner;
pub mod plans;
pub mod presets;
pub mod push;
pub mod replay;
pub mod rollout;
pub mod selector;
pub mod serve;
pub mod tables;
pub mod train;

pub use config::TrainConfig;
