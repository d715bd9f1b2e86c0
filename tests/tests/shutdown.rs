//! Graceful shutdown drains calls in flight: every call already accepted is
//! answered by the model before the server stops.

use std::time::Duration;

use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{eventually, request, sim_ticks, start};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_in_flight_calls() {
    // A long batch window holds accepted calls in the inference queue.
    let svc = start(ServiceConfig {
        batch_window_us: 400_000,
        max_batch_swarms: 64,
        budget_ms: 5_000,
        ..ServiceConfig::default()
    })
    .await;
    let mut calls = Vec::new();
    for s in 0..8 {
        let mut c = svc.client().await;
        calls.push(tokio::spawn(async move {
            let t = &sim_ticks(&format!("d{s}"), "e", 1, s)[0];
            c.act(request(t)).await
        }));
    }
    // Every call has opened its session, so all are in flight.
    assert!(eventually(Duration::from_secs(10), || svc.app.live_sessions() == 8).await);
    svc.begin_shutdown();
    for c in calls {
        let resp = c
            .await
            .unwrap()
            .expect("in-flight call answered")
            .into_inner();
        assert_eq!(resp.mode, pb::SwarmMode::Normal as i32);
    }
    let addr = svc.addr;
    svc.stop().await.unwrap();
    // After shutdown no new call is served.
    let after =
        pb::policy_service_client::PolicyServiceClient::connect(format!("http://{addr}")).await;
    assert!(after.is_err());
}
