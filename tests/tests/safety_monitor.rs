//! The HVU-damage safety monitor and operator overrides end to end: a
//! rising damage rate forces DEFENSIVE_OVERRIDE (with an alert and the
//! swarm's status), a calm spell longer than the hold releases it; an
//! attacker closing on the HVU with no escort on it forces it before any
//! damage; operator
//! overrides force DEFENSIVE_OVERRIDE or OPERATOR_HOLD and persist across
//! reloads until released.

use domain::SwarmTick;
use proto::admin::v1 as admin;
use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{
    admin_request, load_path, request, sim_ticks, start_with_admin, write_checkpoint, TempDir,
};

/// `n` ticks of one episode at 5 Hz whose HVU damage follows `damage(t)`.
fn ticks(swarm: &str, n: usize, damage: impl Fn(f64) -> f32) -> Vec<SwarmTick> {
    sim_ticks(swarm, "e", n, 4)
        .into_iter()
        .enumerate()
        .map(|(i, mut t)| {
            t.sim_time = i as f64 * 0.2;
            t.hvu.damage = damage(t.sim_time);
            t
        })
        .collect()
}

/// The service under `cfg`, an admin client and its alert stream.
async fn watched(
    cfg: ServiceConfig,
) -> (
    tests::Running,
    admin::policy_admin_client::PolicyAdminClient<tonic::transport::Channel>,
    tonic::Streaming<admin::Alert>,
) {
    let svc = start_with_admin(cfg).await;
    let mut a = svc.admin().await;
    let alerts = a
        .watch_alerts(admin_request(admin::WatchAlertsRequest {}))
        .await
        .unwrap()
        .into_inner();
    (svc, a, alerts)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damage_surge_forces_the_defensive_posture_until_the_rate_falls_back() {
    // The paper-style threshold, one attacker firing for half the window
    // (the default, 4.5, engages on the same surge about a second later).
    let mut cfg = ServiceConfig::default();
    cfg.monitor.engage_rate = 1.5;
    let (svc, mut a, mut alerts) = watched(cfg).await;
    let mut c = svc.client().await;
    // Calm for 4 s, 6 points/s from 4 s to 10 s, then calm again.
    let damage = |t: f64| (6.0 * (t.clamp(4.0, 10.0) - 4.0)) as f32;
    let mut modes = Vec::new();
    // The forced posture is the configured deterministic controller (the
    // doctrine), fed the ticks it answered, in order.
    let mut posture = service::defense::Posture::new(&ServiceConfig::default().defense);
    for t in ticks("m", 150, damage) {
        let r = c.act(request(&t)).await.unwrap().into_inner();
        if r.mode == pb::SwarmMode::DefensiveOverride as i32 {
            let want = posture.actions(&t);
            let got: Vec<_> = r.actions.iter().map(|x| (x.thrust, x.rudder)).collect();
            let want: Vec<_> = want.iter().map(|x| (x.thrust, x.rudder)).collect();
            assert_eq!(got, want);
        }
        assert_eq!(r.model_version, tests::default_version());
        modes.push((t.sim_time, r.mode));
        if t.sim_time == 8.0 {
            let s = a
                .get_swarm(admin_request(admin::GetSwarmRequest {
                    swarm_id: "m".into(),
                }))
                .await
                .unwrap()
                .into_inner();
            assert!(s.monitor_engaged);
            assert!(
                s.damage_rate_known && (s.damage_rate - 6.0).abs() < 1.0,
                "{s:?}"
            );
            assert_eq!(s.mode, pb::SwarmMode::DefensiveOverride as i32);
        }
    }
    let defensive = |m: i32| m == pb::SwarmMode::DefensiveOverride as i32;
    let on = modes
        .iter()
        .find(|(_, m)| defensive(*m))
        .expect("engaged")
        .0;
    assert!((4.0..6.0).contains(&on), "engaged at {on}");
    let off = modes
        .iter()
        .skip_while(|(_, m)| !defensive(*m))
        .find(|(_, m)| !defensive(*m))
        .expect("released")
        .0;
    assert!(off >= 15.0, "released at {off}, before the 5 s hold");
    // Every answer after the release is the model's again.
    assert!(modes
        .iter()
        .filter(|(t, _)| *t >= off)
        .all(|(_, m)| *m == pb::SwarmMode::Normal as i32));
    let a1 = alerts.message().await.unwrap().unwrap();
    assert_eq!(a1.kind, admin::AlertKind::MonitorEngaged as i32);
    assert_eq!(a1.swarm_id, "m");
    let a2 = alerts.message().await.unwrap().unwrap();
    assert_eq!(a2.kind, admin::AlertKind::MonitorReleased as i32);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_attacker_closing_with_no_escort_on_it_forces_the_defensive_posture_before_damage() {
    let (svc, _admin, mut alerts) = watched(ServiceConfig::default()).await;
    let mut c = svc.client().await;
    // No damage at all; from 4 s on, one attacker 900 m east of the HVU,
    // every escort more than 300 m from it (the defaults: 1,000 m and 300 m).
    let mut modes = Vec::new();
    for mut t in ticks("lead", 40, |_| 0.0) {
        t.attackers.clear();
        if t.sim_time >= 4.0 {
            let hvu = t.hvu.position;
            t.attackers.push(domain::AttackerKinematics {
                track_id: 1,
                position: domain::Vec2::new(hvu.x + 900.0, hvu.y),
                velocity: domain::Vec2::new(-8.0, 0.0),
            });
            for e in &mut t.escorts {
                e.nav.position = domain::Vec2::new(hvu.x - 100.0, hvu.y);
            }
        }
        let r = c.act(request(&t)).await.unwrap().into_inner();
        modes.push((t.sim_time, r.mode));
    }
    let defensive = |m: i32| m == pb::SwarmMode::DefensiveOverride as i32;
    assert!(modes
        .iter()
        .filter(|(t, _)| *t < 4.0)
        .all(|(_, m)| !defensive(*m)));
    assert!(modes
        .iter()
        .filter(|(t, _)| *t >= 4.0)
        .all(|(_, m)| defensive(*m)));
    let alert = alerts.message().await.unwrap().unwrap();
    assert_eq!(alert.kind, admin::AlertKind::MonitorEngaged as i32);
    assert!(
        alert
            .message
            .contains("900 m from the HVU with no escort within 300 m"),
        "{}",
        alert.message
    );
}

async fn set(
    svc: &tests::Running,
    target: admin::set_override_request::Target,
    action: admin::OverrideAction,
) {
    svc.admin()
        .await
        .set_override(admin_request(admin::SetOverrideRequest {
            target: Some(target),
            action: action as i32,
            reason: "test".into(),
        }))
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operator_overrides_persist_across_reloads_until_released() {
    use admin::set_override_request::Target;
    let svc = start_with_admin(ServiceConfig::default()).await;
    let tmp = TempDir::new("overrides");
    let mut c = svc.client().await;
    let ts = ticks("o", 12, |_| 0.0);
    let other = ticks("p", 12, |_| 0.0);
    let mode = |r: &pb::ActResponse| pb::SwarmMode::try_from(r.mode).unwrap();
    set(
        &svc,
        Target::SwarmId("o".into()),
        admin::OverrideAction::Defensive,
    )
    .await;
    let r = c.act(request(&ts[0])).await.unwrap().into_inner();
    assert_eq!(mode(&r), pb::SwarmMode::DefensiveOverride);
    let r = c.act(request(&other[0])).await.unwrap().into_inner();
    assert_eq!(mode(&r), pb::SwarmMode::Normal, "other swarms unaffected");
    // A reload changes the version new episodes start on, not the override
    // (the episode keeps its version).
    let d = tmp.join("v2");
    write_checkpoint(&d, "v2", 2);
    load_path(&svc, &d).await.unwrap();
    let r = c.act(request(&ts[1])).await.unwrap().into_inner();
    assert_eq!(mode(&r), pb::SwarmMode::DefensiveOverride);
    assert_eq!(r.model_version, tests::default_version());
    // Hold for everyone: station keeping at where the escorts were.
    set(&svc, Target::All(true), admin::OverrideAction::Hold).await;
    let r = c.act(request(&other[1])).await.unwrap().into_inner();
    assert_eq!(mode(&r), pb::SwarmMode::OperatorHold);
    let anchors: Vec<_> = other[1].escorts.iter().map(|e| e.nav.position).collect();
    let want = service::defense::hold_actions(&other[2], &anchors);
    let r = c.act(request(&other[2])).await.unwrap().into_inner();
    let got: Vec<_> = r.actions.iter().map(|x| (x.thrust, x.rudder)).collect();
    let want: Vec<_> = want.iter().map(|x| (x.thrust, x.rudder)).collect();
    assert_eq!(got, want);
    // The swarm's own override wins over the all-swarms one.
    let r = c.act(request(&ts[2])).await.unwrap().into_inner();
    assert_eq!(mode(&r), pb::SwarmMode::DefensiveOverride);
    // Another reload; both overrides still hold.
    let d3 = tmp.join("v3");
    write_checkpoint(&d3, "v3", 3);
    load_path(&svc, &d3).await.unwrap();
    let r = c.act(request(&other[3])).await.unwrap().into_inner();
    assert_eq!(
        (mode(&r), r.model_version.as_str()),
        (
            pb::SwarmMode::OperatorHold,
            tests::default_version().as_str()
        )
    );
    // Releasing all clears both; the model answers again, with the ticks
    // recorded during the overrides in its window.
    set(&svc, Target::All(true), admin::OverrideAction::Release).await;
    let r = c.act(request(&ts[3])).await.unwrap().into_inner();
    assert_eq!(mode(&r), pb::SwarmMode::Normal);
    assert_eq!(r.window_fill, 4);
    let r = c.act(request(&other[4])).await.unwrap().into_inner();
    assert_eq!(mode(&r), pb::SwarmMode::Normal);
}

async fn swarm_status(svc: &tests::Running, swarm: &str) -> admin::SwarmStatus {
    svc.admin()
        .await
        .get_swarm(admin_request(admin::GetSwarmRequest {
            swarm_id: swarm.into(),
        }))
        .await
        .unwrap()
        .into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refused_tick_does_not_reach_the_safety_monitor() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    let mut c = svc.client().await;
    let ts = ticks("r", 12, |_| 0.0);
    for t in &ts[..10] {
        c.act(request(t)).await.unwrap();
    }
    let before = swarm_status(&svc, "r").await;
    assert_eq!(before.last_tick, ts[9].tick);
    // Two ticks the episode refuses, each claiming the HVU is nearly
    // destroyed: one not after the last tick, one with other escorts.
    let mut stale = ts[10].clone();
    stale.tick = ts[9].tick;
    stale.hvu.damage = 90.0;
    let mut strangers = ts[10].clone();
    strangers.escorts[0].escort_id += 100;
    strangers.hvu.damage = 90.0;
    for bad in [&stale, &strangers] {
        let e = c.act(request(bad)).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    }
    let after = swarm_status(&svc, "r").await;
    assert_eq!(
        after.last_tick, before.last_tick,
        "refused ticks move nothing"
    );
    assert_eq!(after.hvu_damage, 0.0);
    assert_eq!(
        (after.damage_rate, after.monitor_engaged),
        (before.damage_rate, false)
    );
    // The episode goes on: the next valid tick is the model's.
    let r = c.act(request(&ts[10])).await.unwrap().into_inner();
    assert_eq!(r.mode, pb::SwarmMode::Normal as i32);
    assert_eq!(swarm_status(&svc, "r").await.last_tick, ts[10].tick);
}
