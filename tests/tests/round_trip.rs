//! A fleet controller's view: Act, ActStream and EndEpisode over real gRPC on
//! loopback, health and reflection.

use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{request, sim_ticks, start, with_header};
use tokio_stream::StreamExt;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_episode_of_act_calls_gets_one_valid_action_per_escort() {
    let svc = start(ServiceConfig::default()).await;
    let mut client = svc.client().await;
    let ticks = sim_ticks("alpha", "ep-1", 30, 1);
    for (i, t) in ticks.iter().enumerate() {
        let resp = client
            .act(with_header(request(t)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(resp.swarm_id, "alpha");
        assert_eq!(resp.tick, t.tick);
        assert_eq!(resp.mode, pb::SwarmMode::Normal as i32, "tick {i}");
        assert_eq!(resp.model_version, tests::default_version());
        assert_eq!(
            resp.window_fill as usize,
            (i + 1).min(tests::default_config().actor.window)
        );
        let ids: Vec<u32> = resp.actions.iter().map(|a| a.escort_id).collect();
        let want: Vec<u32> = t.escorts.iter().map(|e| e.escort_id).collect();
        assert_eq!(ids, want);
        for a in &resp.actions {
            assert!((-1.0..=1.0).contains(&a.thrust) && (-1.0..=1.0).contains(&a.rudder));
        }
        assert!(resp.server_compute_us > 0);
    }
    assert_eq!(svc.app.live_sessions(), 1);
    let end = client
        .end_episode(pb::EndEpisodeRequest {
            swarm_id: "alpha".into(),
            episode_id: "ep-1".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(end.ended);
    assert_eq!(end.ticks, 30);
    assert_eq!(svc.app.live_sessions(), 0);
    let again = client
        .end_episode(pb::EndEpisodeRequest {
            swarm_id: "alpha".into(),
            episode_id: "ep-1".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(!again.ended);
    svc.stop().await.unwrap();
}

/// A checkpoint with a discrete head (the QMIX baseline's) is served like
/// any other: every escort's action is a point of its thrust x rudder grid.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_discrete_head_checkpoint_answers_with_grid_actions() {
    let dir = tests::TempDir::new("discrete-head");
    let mut model = tests::default_config();
    model.action_head = policy::config::ActionHead::Discrete {
        thrust_levels: 3,
        rudder_levels: 5,
    };
    let vm = policy::checkpoint::seeded_weights(&model, 9).unwrap();
    let ck = dir.join("qmix");
    policy::checkpoint::save(
        &ck,
        policy::checkpoint::Manifest::new("qmix-seeded", model.clone()),
        &vm,
    )
    .unwrap();
    let svc = start(ServiceConfig {
        checkpoint: ck,
        ..ServiceConfig::default()
    })
    .await;
    let mut client = svc.client().await;
    let mut seen = std::collections::HashSet::new();
    for t in &sim_ticks("grid", "ep-1", 30, 2) {
        let resp = client
            .act(with_header(request(t)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(resp.model_version, "qmix-seeded");
        assert_eq!(resp.mode, pb::SwarmMode::Normal as i32);
        assert_eq!(resp.actions.len(), t.escorts.len());
        for a in &resp.actions {
            let i = model.action_head.grid_index(a.thrust, a.rudder).unwrap();
            assert_eq!(
                model.action_head.grid_action(i),
                Some((a.thrust, a.rudder)),
                "off the grid: {a:?}"
            );
            seen.insert(i);
        }
    }
    assert!(seen.len() > 1, "one action throughout: {seen:?}");
    svc.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stream_answers_like_unary_calls_one_response_per_request_in_order() {
    let svc = start(ServiceConfig::default()).await;
    let mut client = svc.client().await;
    let ticks = sim_ticks("s-stream", "e", 20, 2);
    let unary: Vec<pb::ActResponse> = {
        let mut out = Vec::new();
        for t in &ticks {
            let mut t = t.clone();
            t.swarm_id = "s-unary".into();
            out.push(client.act(request(&t)).await.unwrap().into_inner());
        }
        out
    };
    let reqs: Vec<pb::ActRequest> = ticks.iter().map(request).collect();
    let mut stream = client
        .act_stream(tokio_stream::iter(reqs))
        .await
        .unwrap()
        .into_inner();
    let mut got = Vec::new();
    while let Some(r) = stream.next().await {
        got.push(r.unwrap());
    }
    assert_eq!(got.len(), ticks.len());
    for (s, u) in got.iter().zip(&unary) {
        assert_eq!(s.tick, u.tick);
        assert_eq!(s.mode, pb::SwarmMode::Normal as i32);
        for (a, b) in s.actions.iter().zip(&u.actions) {
            assert!((a.thrust - b.thrust).abs() < 1e-6 && (a.rudder - b.rudder).abs() < 1e-6);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reports_serving_and_reflection_lists_the_service() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    let svc = start(ServiceConfig::default()).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", svc.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let status = HealthClient::new(channel.clone())
        .check(HealthCheckRequest {
            service: "picket.policy.v1.PolicyService".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = ServerReflectionClient::new(channel)
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let msg = resp.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("unexpected reflection answer {msg:?}");
    };
    let mut names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    names.sort();
    // Exactly what this listener serves: not the admin API (its own
    // listener) nor the trainer's (its own binary).
    assert_eq!(
        names,
        [
            "grpc.health.v1.Health",
            "grpc.reflection.v1.ServerReflection",
            "grpc.reflection.v1alpha.ServerReflection",
            "picket.policy.v1.PolicyService"
        ],
        "the Act listener advertises what it does not serve"
    );
}
