//! The Picket sim client: drives simulated escort missions through the policy
//! service and turns them into what evaluators and ML engineers need.
//!
//! - [`eval`]: E episodes per opponent (in-process baseline, or the policy
//!   over gRPC with many swarms in flight), the paper's Table 2 metrics with
//!   95% intervals, and what the service answered.
//! - [`record`]: episodes to MCAP in the layout of `wire::log` (protobuf
//!   channels a trainer learns from, plus `foxglove.SceneUpdate` for
//!   Foxglove); `wire::log` reads them back.
//! - [`plot`]: an episode's trajectories as a PNG (the paper's Figure 10);
//!   latency percentile plots come from `charts`.
//! - [`attention`]: the policy's recorded attention (`record --attention`)
//!   for one escort over successive ticks as a PNG (the paper's Figure 11).
//! - [`load`]: many concurrent swarms at the control rate, latency with
//!   coordinated-omission correction, deadline misses, errors.
//!
//! Underneath: [`runner`] (who drives the escorts, the episode loop),
//! [`client`] (gRPC client with the routing header), [`convert`] (the
//! simulator's records as `picket.sim.v1`), [`scene`] (the Foxglove view),
//! [`setup`] (run ids). Requests and answers convert through
//! `wire::convert`; opponents and seeds are `sim::setup`; `--spawn` starts
//! `service::spawn::InProcess`.

pub mod attention;
pub mod client;
pub mod convert;
pub mod eval;
pub mod load;
pub mod plot;
pub mod progress;
pub mod record;
pub mod runner;
pub mod scene;
pub mod setup;
