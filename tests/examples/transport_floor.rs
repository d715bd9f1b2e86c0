//! The floor that a client and the loopback transport put under every
//! `Act`: `grpc.health.v1.Health/Check` (answered by the service without
//! the model) paced at the fleet's rate and then back to back, from a Rust
//! tonic client on one HTTP/2 connection. `tests/python/grpc_client/paced.py`
//! measures the same floor from Python beside its `Act` rows; this one says
//! how much of it is the Python client's.
//!
//! `cargo run --release -p tests --example transport_floor -- URL [calls] [rate Hz]`
//! (a running `picket-service serve`; 300 calls per phase and 5 Hz by
//! default). Prints one Markdown row per phase; the first 20 calls of each
//! are dropped.

use std::time::{Duration, Instant};

use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

const SERVICE: &str = "picket.policy.v1.PolicyService";

fn percentile(sorted_ms: &[f64], p: f64) -> f64 {
    let i = ((sorted_ms.len() - 1) as f64 * p).round() as usize;
    sorted_ms[i.min(sorted_ms.len() - 1)]
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let url = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: transport_floor URL [calls] [rate Hz]"))?;
    let calls: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(300);
    let rate_hz: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(5.0);
    anyhow::ensure!(calls > 20, "calls must be more than the 20 dropped");
    anyhow::ensure!(
        rate_hz.is_finite() && rate_hz > 0.0,
        "rate must be a positive number of Hz"
    );
    let channel = tonic::transport::Endpoint::from_shared(url.clone())?
        .tcp_nodelay(true)
        .connect()
        .await?;
    let mut health = HealthClient::new(channel);
    let request = || HealthCheckRequest {
        service: SERVICE.into(),
    };
    let status = health.check(request()).await?.into_inner().status;
    anyhow::ensure!(
        status == ServingStatus::Serving as i32,
        "{url} does not report {SERVICE} serving (status {status})"
    );
    println!("| client | phase | calls | p50 ms | p90 ms | p99 ms | max ms |");
    println!("|---|---|---|---|---|---|---|");
    for (phase, period) in [
        (
            format!("Check {rate_hz} Hz"),
            Some(Duration::from_secs_f64(1.0 / rate_hz)),
        ),
        ("Check flat out".to_string(), None),
    ] {
        let mut next = Instant::now();
        let mut ms = Vec::with_capacity(calls);
        for _ in 0..calls {
            if let Some(period) = period {
                tokio::time::sleep_until(next.into()).await;
                next += period;
            }
            let start = Instant::now();
            health
                .check(tonic::Request::new(request()))
                .await
                .map_err(|s| anyhow::anyhow!("Check failed: {s}"))?;
            ms.push(start.elapsed().as_secs_f64() * 1e3);
        }
        let mut kept = ms.split_off(20);
        kept.sort_by(f64::total_cmp);
        println!(
            "| rust tonic | {phase} | {} | {:.2} | {:.2} | {:.2} | {:.2} |",
            kept.len(),
            percentile(&kept, 0.5),
            percentile(&kept, 0.9),
            percentile(&kept, 0.99),
            kept[kept.len() - 1]
        );
    }
    Ok(())
}
