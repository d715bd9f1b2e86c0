//! Repeated canaries end to end: the real service on loopback, real 4v3
//! episodes played flat out by `SWARMS` concurrent swarms (the simulator's
//! escorts steered by the service's answers, each episode ended with its
//! outcome), one canary after another until each is decided.
//!
//! - `equal`: `REPEATS` canaries of the serving weights under a new version
//!   (a candidate no worse than the incumbent): how many were promoted, how
//!   many rolled back (false alarms, to be read against `alpha`), and the
//!   episodes and time each took;
//! - `better`: the service starts on an untrained checkpoint and the bundled
//!   one is the candidate;
//! - `worse`: the other way round.
//!
//! `cargo run --release -p tests --example canary_repeats -- [REPEATS [SWARMS]]`
//! prints one row per canary and a summary table (BENCHMARKS.md, section 5).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use proto::admin::v1 as admin;
use service::canary::Phase;
use service::config::ServiceConfig;
use tests::{load_canary, start_with_admin, write_checkpoint, TempDir};

/// The guards every canary here runs with (looser than the service's
/// defaults, so that a decision takes a few hundred episodes, not thousands).
fn policy() -> admin::CanaryPolicy {
    let guard = |metric: &str, max_degradation: f64| admin::CanaryGuard {
        metric: metric.into(),
        max_degradation,
    };
    admin::CanaryPolicy {
        share: 0.5,
        min_episodes: 30,
        guards: vec![
            guard("monitor_engaged_share", 0.1),
            guard("hvu_damage", 0.15),
            guard("episode_lost", 0.2),
            guard("fallback_share", 0.05),
        ],
        max_duration_s: 1800.0,
        alpha: 0.05,
        beta: 0.05,
        ..Default::default()
    }
}

/// Plays episodes on `swarms` swarms until the canary is decided.
async fn play_until_decided(svc: &tests::Running, swarms: usize, round: usize) {
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    for s in 0..swarms {
        let mut c = svc.client().await;
        let stop = stop.clone();
        tasks.push(tokio::spawn(async move {
            let swarm = format!("repeat-swarm-{s}");
            let mut e = 0u64;
            while !stop.load(Ordering::Acquire) {
                let seed = sim::episode_seed(round as u64, (s as u64) << 32 | e);
                tests::play_episode(&mut c, &swarm, &format!("r{round}-e{e}"), seed, |_| {}).await;
                e += 1;
            }
        }));
    }
    while svc.app.canary().is_some_and(|r| r.phase == Phase::Running) {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    stop.store(true, Ordering::Release);
    for t in tasks {
        t.await.expect("swarm task");
    }
}

/// Runs one canary of `candidate` and prints its row; returns its phase.
async fn one(
    svc: &tests::Running,
    case: &str,
    candidate: &std::path::Path,
    swarms: usize,
    round: usize,
) -> Phase {
    let t0 = Instant::now();
    load_canary(svc, candidate, Some(policy()))
        .await
        .expect("canary starts");
    play_until_decided(svc, swarms, round).await;
    let r = svc.app.canary().expect("a canary ran");
    println!(
        "| {case} | {round} | {} | {} / {} | {:.1} | {} |",
        r.phase.label(),
        r.episodes[1],
        r.episodes[0],
        t0.elapsed().as_secs_f64(),
        r.reason
    );
    r.phase
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let mut args = std::env::args().skip(1);
    let repeats: usize = args.next().map_or(20, |a| a.parse().expect("REPEATS"));
    let swarms: usize = args.next().map_or(8, |a| a.parse().expect("SWARMS"));
    let tmp = TempDir::new("canary-repeats");
    println!("| case | round | outcome | episodes (candidate / incumbent) | s | reason |");
    println!("|---|---|---|---|---|---|");
    let svc = start_with_admin(ServiceConfig::default()).await;
    let mut promoted = 0;
    let mut rolled_back = 0;
    for k in 0..repeats {
        let dir = tmp.join(&format!("same-{k}"));
        tests::copy_bundled_as(&dir, &format!("same-{k}"));
        match one(&svc, "equal", &dir, swarms, k).await {
            Phase::Promoted => promoted += 1,
            Phase::RolledBack => rolled_back += 1,
            _ => {}
        }
    }
    svc.stop().await.expect("stop");
    // Better and worse: the untrained checkpoint against the bundled one.
    let untrained = tmp.join("untrained");
    write_checkpoint(&untrained, "untrained", 3);
    let svc = start_with_admin(ServiceConfig {
        checkpoint: untrained.clone(),
        ..ServiceConfig::default()
    })
    .await;
    let better = tmp.join("bundled");
    tests::copy_bundled_as(&better, "bundled");
    let b = one(&svc, "better", &better, swarms, 1000).await;
    svc.stop().await.expect("stop");
    let svc = start_with_admin(ServiceConfig::default()).await;
    let w = one(&svc, "worse", &untrained, swarms, 2000).await;
    svc.stop().await.expect("stop");
    println!(
        "\nequal: {promoted} promoted, {rolled_back} rolled back of {repeats} (alpha 0.05 bounds the \
         rate of rolling back a candidate no worse than allowed); better: {}; worse: {}",
        b.label(),
        w.label()
    );
}
