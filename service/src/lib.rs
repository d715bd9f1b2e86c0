//! The Picket policy service: fleet controllers call `Act` every control tick
//! and get one action per escort from the Adv-TransAC actor.
//!
//! A call flows through [`server`] (thin gRPC adapters, health, reflection,
//! overload layers, shutdown) into [`convert`] (protobuf to validated domain
//! types), [`sessions`] (one live episode per swarm: window, cache,
//! adversary history), then [`engine`] (the inference worker that batches
//! swarms into one forward off the async threads). When the model cannot
//! answer within the deadline, [`defense`] answers with the deterministic
//! defensive posture, marked `FALLBACK`. [`config`] is the typed configuration.
//!
//! Start one in-process (tests and benchmarks do this on `127.0.0.1:0`):
//!
//! ```no_run
//! # async fn run() -> anyhow::Result<()> {
//! let cfg = service::config::ServiceConfig::default();
//! let shared = service::Shared::new(cfg.clone(), service::load_model(&cfg.checkpoint)?)?;
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
//! service::server::serve(shared, listener, std::future::pending()).await
//! # }
//! ```

pub mod config;
pub mod convert;
pub mod defense;
pub mod engine;
pub mod error;
pub mod server;
pub mod sessions;

pub use engine::Loaded;
pub use server::Shared;

/// Makes candle run each forward on one thread unless `RAYON_NUM_THREADS`
/// says otherwise: each inference worker runs whole batches, small-batch
/// forwards are faster on one thread, and the other core serves gRPC. Call
/// at the top of `main`, before any thread starts (candle reads the variable
/// on every matmul).
pub fn default_candle_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
}

/// Loads the checkpoint at `dir` for serving (CPU).
pub fn load_model(dir: &std::path::Path) -> anyhow::Result<Loaded> {
    use anyhow::Context;
    let ck = policy::checkpoint::load(dir, &candle_core::Device::Cpu)
        .with_context(|| format!("cannot load checkpoint {}", dir.display()))?;
    Ok(Loaded {
        version: ck.manifest.version,
        policy: ck.policy,
    })
}
