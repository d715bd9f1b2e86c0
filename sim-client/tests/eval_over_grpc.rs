//! `eval` and `record` with the learned policy, end to end through the real
//! policy service started in-process on `127.0.0.1:0`: every tick is answered
//! over gRPC with the served model version, the metrics come out, episodes
//! end their sessions, and a recording carries the served actions.

use std::path::PathBuf;
use std::time::Duration;

use service::spawn::InProcess;
use sim::Opponent;
use sim_client::client::PolicyClient;
use sim_client::eval::{self, EvalConfig};
use sim_client::runner::ControllerKind;

fn checkpoint() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/default")
}

async fn service() -> (InProcess, PolicyClient) {
    let cfg = service::config::ServiceConfig {
        checkpoint: checkpoint(),
        ..Default::default()
    };
    let svc = InProcess::start(cfg, None)
        .await
        .expect("start the policy service");
    // A generous deadline: this test checks answers, not speed, and debug
    // builds on a busy 2-core machine are slow.
    let client = PolicyClient::connect(&svc.url(), Duration::from_secs(30))
        .await
        .expect("connect");
    (svc, client)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eval_drives_episodes_through_the_service() {
    let (svc, client) = service().await;
    let version = svc.app.version();
    let cfg = EvalConfig {
        scenario: sim::Scenario::resolve(sim::Preset::V4v3.name()).unwrap(),
        opponents: Opponent::parse_list("straight-charge,adaptive").unwrap(),
        episodes: 3,
        first_episode: 0,
        seed: 5,
        controller: ControllerKind::Policy,
        max_ticks: Some(40),
        concurrency: 4,
        progress: false,
        planner: None,
    };
    let r = eval::run(&cfg, Some(client)).await.expect("eval over gRPC");
    let ticks = 2 * 3 * 40;
    assert_eq!(r.controller, "policy");
    assert_eq!(r.rows.len(), 2);
    for row in &r.rows {
        assert_eq!(row.metrics.episodes, 3);
        assert_eq!(row.truncated, 3);
        assert_eq!(row.metrics.steps_per_episode.value, 40.0);
        // Table 2's columns are there, each with an interval around it.
        for i in [
            &row.metrics.win_rate,
            &row.metrics.avg_hvu_damage,
            &row.metrics.friendly_collisions_per_100_steps,
            &row.metrics.opponent_destruction_rate,
        ] {
            assert!(i.lo <= i.value + 1e-9 && i.value <= i.hi + 1e-9, "{i:?}");
        }
    }
    assert_eq!(r.pooled.episodes, 6);
    // Every episode in job order, on the run's seeds, for paired comparisons.
    assert_eq!(r.episodes.len(), 6);
    for (i, e) in r.episodes.iter().enumerate() {
        assert_eq!(e.k, i as u64 % 3);
        assert_eq!(e.summary.seed, sim::episode_seed(5, e.k));
        assert_eq!(e.modes.values().sum::<u64>(), 40);
    }
    assert_eq!(r.episodes[3].opponent, "adaptive");
    assert_eq!(r.ticks, ticks);
    assert!(r.errors.is_empty(), "errors: {:?}", r.errors);
    // Every answer carried the served model's version.
    assert_eq!(r.missing_model_version, 0);
    assert_eq!(r.model_versions.len(), 1, "{:?}", r.model_versions);
    assert_eq!(r.model_versions.get(&version), Some(&ticks));
    assert_eq!(r.modes.values().sum::<u64>(), ticks);
    assert!(r.modes.contains_key("NORMAL") || r.modes.contains_key("FALLBACK"));
    assert_eq!(r.act_latency.count, ticks);
    // EndEpisode freed every session.
    assert_eq!(svc.app.live_sessions(), 0);
    let text = eval::render(&r);
    assert!(text.contains(&version), "{text}");
    assert!(text.contains("| straight-charge |"), "{text}");
    let json = serde_json::to_value(&r).unwrap();
    assert!(json["rows"][0]["metrics"]["win_rate"]["hi"].is_number());
    svc.shutdown().await.unwrap();
}

/// `eval --planner`: the planner on board decides beside the service and
/// every `Act` carries its tasking; the service answers every tick with
/// the policy, and the report says what the planner did.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eval_with_the_planner_on_board_sends_its_tasking() {
    let (svc, client) = service().await;
    // Cheap settings (a debug build): one future, rollouts cut 50 ticks
    // past the period.
    let planner = sim::planner::PlannerConfig {
        reseeds: 1,
        horizon_ticks: Some(75),
        ..sim::planner::PlannerConfig::on_board(false)
    };
    let cfg = EvalConfig {
        scenario: sim::Scenario::resolve(sim::Preset::V4v3.name()).unwrap(),
        opponents: Opponent::parse_list("decoy-flank").unwrap(),
        episodes: 2,
        first_episode: 0,
        seed: 8,
        controller: ControllerKind::Policy,
        max_ticks: Some(400),
        concurrency: 2,
        progress: false,
        planner: Some(planner),
    };
    let r = eval::run(&cfg, Some(client)).await.expect("eval over gRPC");
    assert!(r.errors.is_empty(), "errors: {:?}", r.errors);
    assert_eq!(r.missing_model_version, 0);
    let p = r
        .planner
        .as_ref()
        .expect("the report says what the planner did");
    assert_eq!(p.doctrine, "tuned");
    assert!(p.decisions > 0, "no decision in 2 x 400 ticks: {p:?}");
    assert!(p.departures <= p.decisions);
    // One identification per decision tick (every 25 ticks of each episode).
    let identified: u64 = p.identified.values().sum();
    assert!(identified >= p.decisions && identified <= 2 * 16, "{p:?}");
    let text = eval::render(&r);
    assert!(
        text.contains("following the planner on board (tuned)"),
        "{text}"
    );
    assert!(text.contains("planner on board:"), "{text}");
    assert_eq!(svc.app.live_sessions(), 0);
    svc.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_carries_the_served_actions() {
    let (svc, client) = service().await;
    let version = svc.app.version();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.mcap");
    let cfg = sim_client::record::RecordConfig {
        scenario: sim::Scenario::resolve(sim::Preset::V2v2.name()).unwrap(),
        opponents: Opponent::parse_list("pack").unwrap(),
        episodes: 1,
        seed: 3,
        controller: ControllerKind::Policy,
        max_ticks: Some(25),
        progress: false,
        attention: None,
        planner: None,
    };
    let done = sim_client::record::run(&cfg, &path, Some(client))
        .await
        .unwrap();
    assert_eq!(done[0].tally.errors.len(), 0, "{:?}", done[0].tally.errors);
    let rec = wire::log::read_file(&path, wire::log::Decode::WithoutScenes).unwrap();
    let ep = &rec.episodes[0];
    assert_eq!(ep.start.controller, "policy");
    assert_eq!(ep.actions.len(), 25);
    for (obs, act) in ep.observations.iter().zip(&ep.actions) {
        assert_eq!(act.model_version, version);
        assert_eq!(act.swarm_id, obs.swarm_id);
        assert_eq!(act.tick, obs.tick);
        assert_eq!(act.actions.len(), 2);
        for a in &act.actions {
            assert!((-1.0..=1.0).contains(&a.thrust) && (-1.0..=1.0).contains(&a.rudder));
        }
    }
    assert_eq!(ep.end.as_ref().unwrap().model_versions, vec![version]);
    assert_eq!(svc.app.live_sessions(), 0);
    svc.shutdown().await.unwrap();
}

/// `record --attention`: every served answer carries its escorts'
/// attention into the file, the scene draws it (an `attention/{id}` entity
/// per escort, living one tick), and `plot --attention` draws three ticks
/// of one escort; a tick without attention is refused by name.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_with_attention_is_drawn_in_the_scene_and_the_plot() {
    let (svc, client) = service().await;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("attention.mcap");
    let cfg = sim_client::record::RecordConfig {
        scenario: sim::Scenario::resolve(sim::Preset::V4v3.name()).unwrap(),
        opponents: Opponent::parse_list("straight-charge").unwrap(),
        episodes: 1,
        seed: 4,
        controller: ControllerKind::Policy,
        max_ticks: Some(30),
        progress: false,
        attention: Some(proto::policy::v1::AttentionRequest {
            top_entities: 3,
            per_head: true,
        }),
        planner: None,
    };
    sim_client::record::run(&cfg, &path, Some(client))
        .await
        .unwrap();
    let rec = wire::log::read_file(&path, wire::log::Decode::All).unwrap();
    let ep = &rec.episodes[0];
    let normal = proto::policy::v1::SwarmMode::Normal as i32;
    let mut explained = 0;
    for (obs, act) in ep.observations.iter().zip(&ep.actions) {
        if act.mode != normal {
            assert!(act.attention.is_empty());
            continue;
        }
        explained += 1;
        assert_eq!(act.attention.len(), obs.escorts.len());
        for a in &act.attention {
            let m = sim_client::attention::modality_weights(a);
            assert!((m.iter().sum::<f32>() - 1.0).abs() < 1e-4, "{m:?}");
            assert!(!a.temporal_heads.is_empty());
            // Every reported entity is somewhere in the observation it weighs.
            for e in &wire::convert::attention_from_proto(a).entities {
                assert!(
                    sim_client::attention::locate(obs, a.escort_id, e).is_some(),
                    "{e:?} of escort {} not in tick {}",
                    a.escort_id,
                    obs.tick
                );
            }
        }
    }
    assert!(explained >= 20, "{explained} explained ticks");
    let drawn: Vec<_> = ep
        .scenes
        .iter()
        .flat_map(|s| &s.entities)
        .filter(|e| e.id.starts_with("attention/"))
        .collect();
    assert_eq!(drawn.len(), 4 * explained);
    assert!(drawn
        .iter()
        .all(|e| e.lifetime.is_some() && !e.texts.is_empty()));
    assert!(drawn.iter().any(|e| !e.lines.is_empty()));

    let png = dir.path().join("attention.png");
    let ticks: Vec<u64> = sim_client::attention::explained(ep)
        .into_iter()
        .rev()
        .take(3)
        .rev()
        .collect();
    sim_client::attention::plot(ep, 0, &ticks, &png, 900).unwrap();
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(
        bytes.len() > 20_000,
        "a drawn picture: {} bytes",
        bytes.len()
    );
    let err = sim_client::attention::plot(ep, 0, &[10_000], &png, 900).unwrap_err();
    assert!(err.to_string().contains("no tick 10000"), "{err}");
    svc.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_reports_latency_modes_and_no_errors() {
    let (svc, client) = service().await;
    let cfg = sim_client::load::LoadConfig {
        scenario: sim::Scenario::resolve(sim::Preset::V4v3.name()).unwrap(),
        opponent: Opponent::parse_list("random-rule").unwrap()[0],
        swarms: 3,
        rate_hz: 0.0,
        duration: Duration::from_millis(300),
        deadline: Duration::from_secs(30),
        seed: 1,
    };
    let (r, h) = sim_client::load::run(&cfg, &[client]).await.unwrap();
    assert!(r.answered > 0);
    assert_eq!(r.calls, r.answered, "errors: {:?}", r.errors);
    assert!(r.errors.is_empty());
    assert_eq!(h.raw.len(), r.answered);
    // Flat out there is no expected interval, so nothing is synthesized.
    assert_eq!(h.corrected.len(), h.raw.len());
    assert_eq!(r.modes.values().sum::<u64>(), r.answered);
    assert_eq!(r.model_versions.get(&svc.app.version()), Some(&r.answered));
    assert!(r.latency.p50_ms <= r.latency.p99_ms && r.latency.p99_ms <= r.latency.max_ms);
    svc.shutdown().await.unwrap();
}
