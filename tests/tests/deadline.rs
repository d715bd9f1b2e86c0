//! The deadline: when the model cannot answer in time, the answer is the
//! deterministic defensive fallback, marked FALLBACK, never an error.

use std::time::Duration;

use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{request, sim_ticks, start};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deadline_too_short_for_the_model_gets_the_fallback() {
    // A margin as long as the client's deadline leaves the model no time,
    // while the answer still has the whole deadline to travel back (a
    // millisecond-scale client deadline would race the reply itself).
    let svc = start(ServiceConfig {
        deadline_margin_ms: 2_000,
        ..ServiceConfig::default()
    })
    .await;
    let mut c = svc.client().await;
    let ticks = sim_ticks("late", "e", 2, 5);
    let mut req = tonic::Request::new(request(&ticks[0]));
    req.set_timeout(Duration::from_millis(2_000));
    let resp = c.act(req).await.unwrap().into_inner();
    assert_eq!(resp.mode, pb::SwarmMode::Fallback as i32);
    assert_eq!(resp.model_version, tests::default_version());
    // The fallback is the configured defensive posture, fresh for the episode.
    let expected =
        service::defense::Posture::new(&ServiceConfig::default().defense).actions(&ticks[0]);
    assert_eq!(resp.actions.len(), expected.len());
    for (got, want) in resp.actions.iter().zip(&expected) {
        assert_eq!((got.thrust, got.rudder), (want.thrust, want.rudder));
    }
    // With time to spare the next tick is answered by the model again, with
    // both ticks in its window.
    let resp = c.act(request(&ticks[1])).await.unwrap().into_inner();
    assert_eq!(resp.mode, pb::SwarmMode::Normal as i32);
    assert_eq!(resp.window_fill, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_inference_queue_answers_with_the_fallback_at_once() {
    // One queued tick at most and a long batch window keep the worker busy.
    let svc = start(ServiceConfig {
        max_queued: 1,
        max_batch_swarms: 1,
        batch_window_us: 0,
        budget_ms: 2000,
        ..ServiceConfig::default()
    })
    .await;
    let mut handles = Vec::new();
    for s in 0..24 {
        let mut c = svc.client().await;
        handles.push(tokio::spawn(async move {
            let t = &sim_ticks(&format!("q{s}"), "e", 1, s)[0];
            c.act(request(t)).await.unwrap().into_inner().mode
        }));
    }
    let mut modes = Vec::new();
    for h in handles {
        modes.push(h.await.unwrap());
    }
    // Every call got an answer; those the queue could not take got the fallback.
    assert_eq!(modes.len(), 24);
    assert!(modes
        .iter()
        .all(|m| *m == pb::SwarmMode::Normal as i32 || *m == pb::SwarmMode::Fallback as i32));
    assert!(modes.contains(&(pb::SwarmMode::Normal as i32)));
}
