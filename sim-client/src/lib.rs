//! The Picket sim client: drives simulated escort missions through the policy
//! service and turns them into what evaluators and ML engineers need.
//!
//! - [`eval`]: E episodes per opponent (in-process baseline, or the policy
//!   over gRPC with many swarms in flight), the paper's Table 2 metrics with
//!   95% intervals, and what the service answered.
//! - [`record`]: episodes to MCAP (protobuf channels a trainer learns from,
//!   plus `foxglove.SceneUpdate` for Foxglove); [`replay`] reads them back.
//! - [`plot`]: an episode's trajectories as a PNG (the paper's Figure 10),
//!   and latency percentile plots.
//! - [`load`]: many concurrent swarms at the control rate, latency with
//!   coordinated-omission correction, deadline misses, errors.
//!
//! Underneath: [`runner`] (who drives the escorts, the episode loop),
//! [`client`] (gRPC client with the routing header; the in-process service),
//! [`convert`] (the one protobuf edge), [`scene`] (the Foxglove view),
//! [`setup`] (opponents, seeds, ids), [`pb`] (generated messages and schemas).

pub mod client;
pub mod convert;
pub mod eval;
pub mod load;
pub mod pb;
pub mod plot;
pub mod progress;
pub mod record;
pub mod replay;
pub mod runner;
pub mod scene;
pub mod setup;
