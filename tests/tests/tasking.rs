//! The fleet's tasking over real gRPC (`ActRequest.tasking`): a planner on
//! the fleet's side decides which escort takes which threat, and the served
//! actor follows it. Its answers equal the in-process policy's given the
//! same ticks and the same tasking (`SwarmState::set_tasking`); a tasking
//! that changes the picture changes the answers; a request with no tasking
//! is answered as before the field existed; a bad tasking is refused with
//! INVALID_ARGUMENT naming the field.

use domain::tactics::{Task, Tasking};
use policy::state::{ActionMode, SwarmState};
use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{request, sim_ticks, start, with_header};
use tonic::Code;

/// The served actions of `ticks` for swarm `swarm`, each tick sent with
/// `tasking(i)`, beside the in-process policy's under the same tasking.
async fn served_and_reference(
    client: &mut pb::policy_service_client::PolicyServiceClient<tonic::transport::Channel>,
    policy: &policy::Policy,
    swarm: &str,
    tasking: impl Fn(usize) -> Tasking,
) -> (Vec<Vec<domain::Action>>, Vec<Vec<domain::Action>>) {
    let ticks = sim_ticks(swarm, "ep", 120, 9);
    let mut reference = SwarmState::new(policy, ticks[0].escorts.len());
    let (mut served, mut local) = (Vec::new(), Vec::new());
    for (i, t) in ticks.iter().enumerate() {
        reference.set_tasking(tasking(i));
        reference.observe(t).unwrap();
        local.push(
            policy
                .act_batch(&mut [&mut reference], ActionMode::Deterministic)
                .unwrap()
                .swap_remove(0),
        );
        let mut req = request(t);
        req.tasking = wire::convert::tasking_to_proto(&tasking(i));
        let resp = client.act(with_header(req)).await.unwrap().into_inner();
        assert_eq!(resp.mode, pb::SwarmMode::Normal as i32, "tick {i}");
        served.push(wire::convert::actions_from_response(&resp, t).unwrap());
    }
    (served, local)
}

fn close(a: &[Vec<domain::Action>], b: &[Vec<domain::Action>]) -> bool {
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .all(|(x, y)| (x.thrust - y.thrust).abs() < 1e-4 && (x.rudder - y.rudder).abs() < 1e-4)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_served_actor_follows_the_fleets_tasking() {
    let svc = start(ServiceConfig::default()).await;
    let mut client = svc.client().await;
    let ck = policy::checkpoint::load(&tests::default_checkpoint(), &candle_core::Device::Cpu)
        .expect("the bundled checkpoint");
    let p = &ck.policy;

    // No tasking: the doctrine's own rule, as before the field existed.
    let (plain, plain_ref) =
        served_and_reference(&mut client, p, "plain", |_| Tasking::Doctrine).await;
    assert!(
        close(&plain, &plain_ref),
        "untasked answers differ from the policy's"
    );

    // Every escort on the screen from tick 40 on: a picture the doctrine
    // never draws once threats are engaged, so the actor acts otherwise.
    let screen = |i: usize| {
        if i < 40 {
            Tasking::Doctrine
        } else {
            Tasking::Ranks {
                engage: 0,
                seconds: vec![],
            }
        }
    };
    let (tasked, tasked_ref) = served_and_reference(&mut client, p, "tasked", screen).await;
    assert!(
        close(&tasked, &tasked_ref),
        "tasked answers differ from the policy's under the same tasking"
    );
    assert!(
        close(&tasked[..40], &plain[..40]),
        "the same ticks before the tasking changed"
    );
    assert!(
        !close(&tasked[40..], &plain[40..]),
        "the tasking changed nothing the actor did"
    );

    // Tasks held escort by escort, naming tracks the tick holds.
    let ticks = sim_ticks("held", "ep", 1, 9);
    let t = &ticks[0];
    let held = Tasking::Held(
        t.escorts
            .iter()
            .zip(&t.attackers)
            .map(|(e, a)| Task {
                escort_id: e.escort_id,
                track_id: a.track_id,
                second: false,
            })
            .collect(),
    );
    let mut req = request(t);
    req.tasking = wire::convert::tasking_to_proto(&held);
    let resp = client.act(with_header(req)).await.unwrap().into_inner();
    assert_eq!(resp.actions.len(), t.escorts.len());
    svc.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_tasking_is_refused_naming_the_field() {
    let svc = start(ServiceConfig::default()).await;
    let mut client = svc.client().await;
    let t = &sim_ticks("bad", "ep", 1, 3)[0];
    let task = |escort_id, second| pb::EscortTask {
        escort_id,
        track_id: 7,
        second,
    };
    let held = |tasks| pb::Tasking {
        plan: Some(pb::tasking::Plan::Held(pb::HeldTasking { tasks })),
    };
    let ranks = |engage, seconds| pb::Tasking {
        plan: Some(pb::tasking::Plan::Ranks(pb::RankTasking {
            engage,
            seconds,
        })),
    };
    let first = t.escorts[0].escort_id;
    let cases = [
        (
            held(vec![task(9999, false)]),
            "tasking.held.tasks[0].escort_id",
        ),
        (
            held(vec![task(first, false), task(first, true)]),
            "tasking.held.tasks[1].escort_id",
        ),
        (
            held((0..5).map(|_| task(first, false)).collect()),
            "tasking.held.tasks",
        ),
        (ranks(17, vec![]), "tasking.ranks.engage"),
        (ranks(3, vec![0, 16]), "tasking.ranks.seconds[1]"),
        (ranks(3, vec![1, 1]), "tasking.ranks.seconds[1]"),
    ];
    for (i, (tasking, field)) in cases.into_iter().enumerate() {
        let mut req = request(t);
        req.swarm_id = format!("bad-{i}");
        req.tasking = Some(tasking);
        let err = client.act(with_header(req)).await.expect_err(field);
        assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
        assert!(
            err.message().contains(field),
            "{field:?} not in {:?}",
            err.message()
        );
    }
    // A tasking message with no plan is the doctrine's own rule.
    let mut req = request(t);
    req.tasking = Some(pb::Tasking { plan: None });
    let resp = client.act(with_header(req)).await.unwrap().into_inner();
    assert_eq!(resp.actions.len(), t.escorts.len());
    svc.stop().await.unwrap();
}
