//! Session lifecycle: sessions of vanished clients are freed by the idle
//! timeout, and the session bound evicts the longest idle session.

use std::time::Duration;

use service::config::ServiceConfig;
use tests::{eventually, request, sim_ticks, start};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_sessions_are_freed_after_the_timeout() {
    let svc = start(ServiceConfig {
        idle_timeout_s: 1,
        ..ServiceConfig::default()
    })
    .await;
    let mut c = svc.client().await;
    for s in 0..5 {
        let t = &sim_ticks(&format!("swarm-{s}"), "e", 1, s)[0];
        c.act(request(t)).await.unwrap();
    }
    assert_eq!(svc.app.live_sessions(), 5);
    // The clients vanish without EndEpisode.
    drop(c);
    assert!(
        eventually(Duration::from_secs(5), || svc.app.live_sessions() == 0).await,
        "sessions left: {}",
        svc.app.live_sessions()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_the_bound_a_new_swarm_evicts_the_longest_idle_session() {
    let svc = start(ServiceConfig {
        max_sessions: 2,
        ..ServiceConfig::default()
    })
    .await;
    let mut c = svc.client().await;
    let a = sim_ticks("a", "e", 2, 1);
    let b = sim_ticks("b", "e", 2, 2);
    let d = sim_ticks("d", "e", 1, 3);
    c.act(request(&a[0])).await.unwrap();
    c.act(request(&b[0])).await.unwrap();
    c.act(request(&b[1])).await.unwrap(); // a is now the longest idle
    c.act(request(&d[0])).await.unwrap();
    assert_eq!(svc.app.live_sessions(), 2);
    // b kept its window; a lost its session and starts over.
    let rb = c
        .act(request(&sim_ticks("b", "e", 3, 2)[2]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(rb.window_fill, 3);
    let ra = c.act(request(&a[1])).await.unwrap().into_inner();
    assert_eq!(ra.window_fill, 1);
}
