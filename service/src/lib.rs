//! The Picket policy service: fleet controllers call `Act` every control tick
//! and get one action per escort from the Adv-TransAC actor.
//!
//! A call flows through [`server`] (thin gRPC adapters, health, reflection,
//! overload layers, shutdown) and `wire::convert` (protobuf to validated
//! domain types) into [`app`], the application core on domain types: [`sessions`]
//! (one live episode per swarm: window, cache, adversary history, and its
//! safety state from [`monitor`]), then [`engine`] (the inference worker
//! that batches swarms into one forward off the async threads). When the
//! model cannot answer within the deadline, [`defense`] answers with the
//! deterministic defensive posture, marked `FALLBACK`. [`config`] is the
//! typed configuration.
//!
//! Around the call path: [`models`] (the serving model, kept versions, hot
//! reload with validation and warm-up, the checkpoint watcher), [`canary`]
//! (a candidate version on a share of the swarms, judged on the episodes it
//! serves and promoted or rolled back by itself), [`monitor`]
//! (the per-swarm HVU-damage safety monitor and anomaly flag), [`operator`]
//! (operator overrides and the alert hub) and [`admin`] (the authenticated
//! `PolicyAdmin` API on its own listener).
//!
//! Start one in-process with [`spawn::InProcess`] (the sim client's
//! `--spawn`, the tests and the benchmarks do this on `127.0.0.1:0`):
//!
//! ```no_run
//! # async fn run() -> anyhow::Result<()> {
//! let cfg = service::config::ServiceConfig::default();
//! let svc = service::spawn::InProcess::start(cfg, None).await?;
//! println!("serving on {}", svc.url());
//! svc.shutdown().await
//! # }
//! ```

pub mod admin;
pub mod app;
pub mod canary;
pub mod config;
pub mod defense;
pub mod engine;
pub mod error;
pub mod models;
pub mod monitor;
pub mod operator;
pub mod server;
pub mod sessions;
pub mod spawn;

pub use app::App;
pub use models::Loaded;

/// Runs a binary's async `main` the way the service wants its process:
/// candle on one thread per forward unless `RAYON_NUM_THREADS` says
/// otherwise (each inference worker runs whole batches, small-batch forwards
/// are faster on one thread, and the other core serves gRPC; candle reads the
/// variable on every matmul, so it is set before any thread starts), then a
/// multi-threaded tokio runtime. `picket-service` and `sim-client` (whose
/// `--spawn` serves in-process) both start this way.
pub fn run_main<F>(main: F) -> anyhow::Result<()>
where
    F: std::future::Future<Output = anyhow::Result<()>>,
{
    use anyhow::Context;
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?
        .block_on(main)
}

/// Loads the checkpoint at `dir` for serving (CPU), its swarm caches
/// stored at `cache_precision` and its packed weights at
/// `weight_precision` (every later version loaded by a reload
/// keeps the serving one's), and runs and checks its warm-up forward
/// ([`models::warm_up`]) as a reload does: a start-up checkpoint whose
/// actions are not finite is refused, and the serving path's code and
/// weights are read in before the first tick.
pub fn load_model(
    dir: &std::path::Path,
    cache_precision: policy::CachePrecision,
    weight_precision: policy::WeightPrecision,
) -> anyhow::Result<Loaded> {
    use anyhow::Context;
    let ck = policy::checkpoint::load(dir, &candle_core::Device::Cpu)
        .with_context(|| format!("cannot load checkpoint {}", dir.display()))?;
    let policy = ck
        .policy
        .with_cache_precision(cache_precision)
        .with_weight_precision(weight_precision)
        .with_context(|| format!("cannot pack {} at {weight_precision}", dir.display()))?;
    models::warm_up(&policy, 1)
        .with_context(|| format!("the warm-up forward of {} failed", dir.display()))?;
    Ok(Loaded::new(ck.manifest.version, policy))
}
