//! Every class of bad input is refused with INVALID_ARGUMENT naming the
//! field (never a panic, never a hang), and oversized messages by size limit.

use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{request, sim_ticks, start, with_header};
use tonic::Code;

async fn refused(
    client: &mut pb::policy_service_client::PolicyServiceClient<tonic::transport::Channel>,
    req: tonic::Request<pb::ActRequest>,
    code: Code,
    needle: &str,
) {
    let err = client.act(req).await.expect_err("must be refused");
    assert_eq!(err.code(), code, "{err:?}");
    assert!(
        err.message().contains(needle),
        "{needle:?} not in {:?}",
        err.message()
    );
}

fn base(swarm: &str) -> pb::ActRequest {
    request(&sim_ticks(swarm, "e", 1, 3)[0])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_requests_name_the_field() {
    let svc = start(ServiceConfig::default()).await;
    let mut c = svc.client().await;
    let bad = Code::InvalidArgument;

    let mut r = base("s1");
    r.escorts[2].nav.as_mut().unwrap().heading = f32::NAN;
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts[2].nav.heading",
    )
    .await;

    let mut r = base("s2");
    r.hvu.as_mut().unwrap().position.as_mut().unwrap().y = f32::INFINITY;
    refused(&mut c, tonic::Request::new(r), bad, "hvu.position.y").await;

    let mut r = base("s3");
    r.escorts[1].escort_id = r.escorts[0].escort_id;
    refused(&mut c, tonic::Request::new(r), bad, "duplicate escort id").await;

    let mut r = base("s4");
    let e = r.escorts[0].clone();
    r.escorts = (0..17)
        .map(|i| {
            let mut e = e.clone();
            e.escort_id = i;
            e
        })
        .collect();
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts: has 17 entries, at most 16",
    )
    .await;

    let mut r = base("s5");
    let t = pb::RadarTrack {
        track_id: 1,
        position: Some(pb::Vec2 { x: 1.0, y: 1.0 }),
        velocity: Some(pb::Vec2 { x: 0.0, y: 0.0 }),
    };
    r.escorts[0].radar_tracks = vec![t; 17];
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts[0].radar_tracks",
    )
    .await;

    let mut r = base("s6");
    r.swarm_id = String::new();
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "swarm_id: must not be empty",
    )
    .await;

    let mut r = base("s7");
    r.swarm_id = "x".repeat(129);
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "swarm_id: is 129 bytes",
    )
    .await;

    let mut r = base("s8");
    r.escorts.clear();
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts: must hold at least one",
    )
    .await;

    let mut r = base("s9");
    r.hvu = None;
    refused(&mut c, tonic::Request::new(r), bad, "hvu: is required").await;

    let mut r = base("s10");
    r.escorts[3].nav.as_mut().unwrap().speed = -1.0;
    refused(&mut c, tonic::Request::new(r), bad, "escorts[3].nav.speed").await;

    // The chart: the simulator sends one (32 rays out to 500 m); a broken
    // one is refused by the field, ray by ray.
    let r = base("s13");
    assert_eq!(
        r.escorts[0].clearance.as_ref().map(|c| c.distances_m.len()),
        Some(32)
    );
    let mut r = base("s14");
    r.escorts[1].clearance.as_mut().unwrap().distances_m[5] = f32::NAN;
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts[1].clearance.distances_m[5]: must be finite",
    )
    .await;
    let mut r = base("s15");
    r.escorts[0].clearance.as_mut().unwrap().distances_m = vec![100.0; 361];
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts[0].clearance.distances_m: has 361 entries, at most 360",
    )
    .await;
    let mut r = base("s16");
    r.escorts[2].clearance.as_mut().unwrap().distances_m[0] = 501.0;
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts[2].clearance.distances_m[0]: must be finite and in [0, range_m = 500]",
    )
    .await;
    let mut r = base("s17");
    r.escorts[3].clearance.as_mut().unwrap().range_m = 0.0;
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts[3].clearance.range_m",
    )
    .await;
    let mut r = base("s18");
    r.escorts[0].clearance.as_mut().unwrap().distances_m.clear();
    refused(
        &mut c,
        tonic::Request::new(r),
        bad,
        "escorts[0].clearance.distances_m: must have at least one ray",
    )
    .await;

    // The routing header must agree with the body.
    let mut req = with_header(base("s11"));
    req.get_mut().swarm_id = "s12".into();
    refused(&mut c, req, bad, "x-swarm-id").await;

    // Nothing above opened a session.
    assert_eq!(svc.app.live_sessions(), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn episode_rules_hold_tick_order_and_escort_set() {
    let svc = start(ServiceConfig::default()).await;
    let mut c = svc.client().await;
    let ticks = sim_ticks("order", "e", 3, 4);
    c.act(request(&ticks[0])).await.unwrap();
    c.act(request(&ticks[1])).await.unwrap();
    // Backwards and repeated ticks.
    for t in [&ticks[0], &ticks[1]] {
        let err = c.act(request(t)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(err.message().contains("tick: "), "{}", err.message());
    }
    // The escort set must not change within an episode.
    let mut r = request(&ticks[2]);
    r.escorts.pop();
    let err = c.act(r).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().contains("escorts: escort ids"),
        "{}",
        err.message()
    );
    // The episode still serves the next good tick.
    let ok = c.act(request(&ticks[2])).await.unwrap().into_inner();
    assert_eq!(ok.window_fill, 3);
    // A new episode id starts over.
    let mut fresh = request(&ticks[0]);
    fresh.episode_id = "e2".into();
    fresh.escorts.pop();
    let r = c.act(fresh).await.unwrap().into_inner();
    assert_eq!(r.window_fill, 1);
    assert_eq!(r.actions.len(), 3);
    assert_eq!(svc.app.live_sessions(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_messages_are_refused_by_the_size_limit() {
    let svc = start(ServiceConfig {
        limits: wire::Limits {
            max_message_bytes: 4096,
            ..wire::Limits::default()
        },
        ..ServiceConfig::default()
    })
    .await;
    let mut c = svc.client().await;
    let mut r = base("big");
    r.episode_id = "e".repeat(8000);
    let err = c.act(r).await.unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
    assert!(
        err.message().contains("message length too large"),
        "{}",
        err.message()
    );
    // The service keeps serving.
    c.act(base("small")).await.unwrap();
}
