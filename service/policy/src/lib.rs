//! The Adv-TransAC model (paper 3.4.1-3.4.2), one implementation for the
//! policy service's inference and the trainer's learning.
//!
//! - [`config`]: the typed architecture, with `paper` and `cpu` presets.
//! - [`encoding`]: the one observation-to-feature encoding of a [`domain::SwarmTick`].
//! - [`nn`], [`temporal`], [`model`]: the networks (fusion encoder, actor,
//!   opponent encoder, hypernetwork) built on candle.
//! - [`packed`]: the act step on packed weights and in-place caches, what
//!   [`Policy::act_batch`] runs for a streaming inference policy; its
//!   weights are `f32`, or `bf16` / `int8` as a load option
//!   ([`WeightPrecision`], `matrix`).
//! - [`state`]: per-swarm model state (raw history plus a version-bound
//!   attention cache) and the batched act step.
//! - [`attention`]: what the policy attended to when it acted (modality,
//!   entity and temporal weights per escort), recorded by the act step
//!   for the swarms that ask, with a candle reference.
//! - [`checkpoint`]: checkpoint directories (manifest plus safetensors),
//!   written atomically, loaded memory-mapped and hash-checked.
//!
//! This crate knows nothing of tokio, tonic or protobuf.
//!
//! ```no_run
//! # fn main() -> policy::Result<()> {
//! let ck = policy::checkpoint::load("checkpoints/default".as_ref(), &candle_core::Device::Cpu)?;
//! let mut swarm = policy::state::SwarmState::new(&ck.policy, 4);
//! # let tick = domain::SwarmTick::default();
//! swarm.observe(&tick)?;
//! let actions = ck.policy.act_batch(&mut [&mut swarm], policy::state::ActionMode::Deterministic)?;
//! # Ok(()) }
//! ```

pub mod attention;
mod cache;
pub mod checkpoint;
pub mod config;
pub mod encoding;
mod matrix;
pub mod model;
pub mod nn;
pub mod packed;
pub mod sequence;
pub mod state;
pub mod temporal;

pub use cache::CachePrecision;
pub use config::{Ablation, ModelConfig, Part, TemporalMode};
pub use matrix::WeightPrecision;
pub use model::Policy;

/// Everything that can go wrong in the model crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
    /// A configuration is invalid.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Inputs have the wrong shape.
    #[error("shape error: {0}")]
    Shape(String),
    /// A checkpoint cannot be written or loaded.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;
