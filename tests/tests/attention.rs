//! The policy's attention over real gRPC: a fleet controller asks on some
//! ticks (`ActRequest.attention`) and gets, per escort, the modality
//! weights, the most weighted entities by id and the temporal attention,
//! equal to the candle reference recomputed in-process from the same ticks;
//! a tick that does not ask gets none; `GetSwarm` shows the latest; a bad
//! request is refused naming the field.

use domain::AttentionRequest;
use policy::state::{ActionMode, SwarmState};
use proto::admin::v1 as admin;
use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{admin_request, request, sim_ticks, start_with_admin, with_header};
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_answer_explains_itself_when_asked_and_only_then() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    let mut client = svc.client().await;
    let ck = policy::checkpoint::load(&tests::default_checkpoint(), &candle_core::Device::Cpu)
        .expect("the bundled checkpoint");
    let window = ck.policy.config().actor.window;
    let heads = ck.policy.config().actor.heads;
    let ticks = sim_ticks("eyes", "ep-1", 40, 7);
    let mut reference = SwarmState::new(&ck.policy, ticks[0].escorts.len());
    let asked = AttentionRequest {
        top_entities: 2,
        per_head: true,
    };
    let mut explained = 0;
    for (i, t) in ticks.iter().enumerate() {
        reference.observe(t).unwrap();
        ck.policy
            .act_batch(&mut [&mut reference], ActionMode::Deterministic)
            .unwrap();
        let mut req = request(t);
        let ask = i % 3 != 1;
        if ask {
            req.attention = Some(pb::AttentionRequest {
                top_entities: 2,
                per_head: i % 2 == 0,
            });
        }
        let resp = client.act(with_header(req)).await.unwrap().into_inner();
        assert_eq!(resp.mode, pb::SwarmMode::Normal as i32, "tick {i}");
        if !ask {
            assert!(resp.attention.is_empty(), "tick {i} did not ask");
            continue;
        }
        explained += 1;
        assert_eq!(resp.attention.len(), t.escorts.len());
        let want = ck.policy.attention_reference(&reference).unwrap();
        for ((got, escort), w) in resp.attention.iter().zip(&t.escorts).zip(&want) {
            let got = wire::convert::attention_from_proto(got);
            let mut want = w.summary(escort, &t.attackers, &asked);
            if i % 2 != 0 {
                want.temporal_heads.clear();
            }
            assert_eq!(got.escort_id, escort.escort_id);
            assert!((got.modalities.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            for (a, b) in got.modalities.iter().zip(&want.modalities) {
                assert!((a - b).abs() < 1e-5, "tick {i}: {got:?} vs {want:?}");
            }
            assert_eq!(got.temporal.len(), (i + 1).min(window));
            assert!((got.temporal.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            for (a, b) in got.temporal.iter().zip(&want.temporal) {
                assert!((a - b).abs() < 1e-5, "tick {i}");
            }
            assert_eq!(got.temporal_heads.len(), if i % 2 == 0 { heads } else { 0 });
            // The same entities by id, at most two per set, largest first.
            let key = |e: &domain::AttendedEntity| (e.kind, e.id);
            let got_ids: Vec<_> = got.entities.iter().map(key).collect();
            let want_ids: Vec<_> = want.entities.iter().map(key).collect();
            assert_eq!(got_ids, want_ids, "tick {i}");
            for (a, b) in got.entities.iter().zip(&want.entities) {
                assert!((a.weight - b.weight).abs() < 1e-5);
            }
            for e in got
                .entities
                .iter()
                .filter(|e| e.kind == domain::EntityKind::Threat)
            {
                assert!(t.attackers.iter().any(|a| a.track_id == e.id));
            }
        }
    }
    assert!(explained > 20);

    // GetSwarm shows the latest attention asked for, and its tick.
    let status = svc
        .admin()
        .await
        .get_swarm(admin_request(admin::GetSwarmRequest {
            swarm_id: "eyes".into(),
        }))
        .await
        .unwrap()
        .into_inner();
    let last_asked = (0..ticks.len()).rev().find(|i| i % 3 != 1).unwrap();
    assert_eq!(status.attention_tick, ticks[last_asked].tick);
    assert_eq!(status.attention.len(), ticks[0].escorts.len());

    // Too many entities per set: INVALID_ARGUMENT naming the field.
    let mut req = request(&sim_ticks("eyes-2", "e", 1, 8)[0]);
    req.attention = Some(pb::AttentionRequest {
        top_entities: 65,
        per_head: false,
    });
    let err = client.act(with_header(req)).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().contains("attention.top_entities") && err.message().contains("at most 64"),
        "{}",
        err.message()
    );
    svc.stop().await.unwrap();
}
