//! A client that drops its `ActStream` frees the sessions the stream
//! served, without waiting for the idle timeout.

use std::time::Duration;

use service::config::ServiceConfig;
use tests::{eventually, request, sim_ticks, start};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dropping_an_act_stream_frees_its_sessions() {
    // An idle timeout far beyond the test: only the drop can free them.
    let svc = start(ServiceConfig {
        idle_timeout_s: 3_600,
        ..ServiceConfig::default()
    })
    .await;
    let mut c = svc.client().await;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut answers = c
        .act_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    for swarm in ["a", "b"] {
        for t in sim_ticks(swarm, "e", 2, 1) {
            tx.send(request(&t)).await.unwrap();
            answers.message().await.unwrap().unwrap();
        }
    }
    // A unary swarm beside the stream is not the stream's.
    c.act(request(&sim_ticks("unary", "e", 1, 2)[0]))
        .await
        .unwrap();
    assert_eq!(svc.app.live_sessions(), 3);
    // The client vanishes: its end of the stream and the connection go away.
    drop(tx);
    drop(answers);
    drop(c);
    assert!(
        eventually(Duration::from_secs(10), || svc.app.live_sessions() == 1).await,
        "sessions left: {}",
        svc.app.live_sessions()
    );
}
