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
    // No time left at all: refused at admission (each worker's cost
    // estimate starts from its warm-up), so the tick is not recorded.
    assert_eq!(resp.window_fill, 0);
    // The fallback is the configured defensive posture, fresh for the episode.
    let expected =
        service::defense::Posture::new(&ServiceConfig::default().defense).actions(&ticks[0]);
    assert_eq!(resp.actions.len(), expected.len());
    for (got, want) in resp.actions.iter().zip(&expected) {
        assert_eq!((got.thrust, got.rudder), (want.thrust, want.rudder));
    }
    // With time to spare the next tick is answered by the model again, the
    // only tick in its window.
    let resp = c.act(request(&ticks[1])).await.unwrap().into_inner();
    assert_eq!(resp.mode, pb::SwarmMode::Normal as i32);
    assert_eq!(resp.window_fill, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_inference_queue_answers_with_the_fallback_at_once() {
    // One queued tick at most and one swarm per forward: while the worker
    // computes one swarm and one more waits, every other call finds the
    // queue full. The calls are released together from a barrier, so most
    // of them arrive while the worker is busy.
    let swarms = 48;
    let svc = start(ServiceConfig {
        max_queued: 1,
        max_batch_swarms: 1,
        budget_ms: 2000,
        ..ServiceConfig::default()
    })
    .await;
    let barrier = std::sync::Arc::new(tokio::sync::Barrier::new(swarms));
    let mut handles = Vec::new();
    for s in 0..swarms {
        let mut c = svc.client().await;
        let barrier = barrier.clone();
        handles.push(tokio::spawn(async move {
            let t = &sim_ticks(&format!("q{s}"), "e", 1, s as u64)[0];
            barrier.wait().await;
            let started = std::time::Instant::now();
            let mode = c.act(request(t)).await.unwrap().into_inner().mode;
            (mode, started.elapsed())
        }));
    }
    let mut answers = Vec::new();
    for h in handles {
        answers.push(h.await.unwrap());
    }
    // Every call got an answer: the model's, or the fallback, and the
    // fallback at once (long before the 2 s budget), not after waiting.
    assert_eq!(answers.len(), swarms);
    let normal = pb::SwarmMode::Normal as i32;
    let fallback = pb::SwarmMode::Fallback as i32;
    assert!(answers.iter().all(|(m, _)| *m == normal || *m == fallback));
    assert!(
        answers.iter().any(|(m, _)| *m == normal),
        "the model answered some"
    );
    let refused: Vec<_> = answers.iter().filter(|(m, _)| *m == fallback).collect();
    assert!(
        !refused.is_empty(),
        "a full queue answered no call with the fallback"
    );
    assert!(
        refused
            .iter()
            .all(|(_, took)| *took < Duration::from_millis(1000)),
        "{refused:?}"
    );
}
