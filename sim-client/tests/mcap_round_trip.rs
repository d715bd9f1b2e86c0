//! `record` round trip: episodes written to MCAP come back, through the
//! `mcap` crate's reader and protobuf decoding, with the declared channels and
//! self-contained schemas, the right message counts, consistent content that
//! matches the simulator, one chunk per episode, and a crashed file that keeps
//! every episode finished before the crash.

use std::collections::BTreeMap;
use std::io::{Cursor, Seek, SeekFrom, Write};
use std::sync::{Arc, Mutex};

use prost::Message;
use prost_types::FileDescriptorSet;
use proto::foxglove as fg;
use proto::policy::v1 as pb;
use proto::sim::v1 as rec;
use sim::Baseline;
use sim::Opponent;
use sim_client::record::{self, RecordConfig};
use sim_client::runner::ControllerKind;
use wire::log::CHANNELS;
use wire::log::{self as replay, Decode};

const TICKS: u64 = 60;

fn config(episodes: u64) -> RecordConfig {
    RecordConfig {
        scenario: sim::Scenario::resolve(sim::Preset::V4v3.name()).unwrap(),
        opponents: Opponent::parse_list("straight-charge,pack").unwrap(),
        episodes,
        seed: 11,
        controller: ControllerKind::Baseline(Baseline::Scripted),
        max_ticks: Some(TICKS),
        progress: false,
        attention: None,
        planner: None,
    }
}

async fn record_two() -> (
    tempfile::TempDir,
    std::path::PathBuf,
    Vec<sim_client::runner::Finished>,
) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("two.mcap");
    let done = record::run(&config(2), &path, None).await.unwrap();
    (dir, path, done)
}

#[tokio::test]
async fn channels_and_schemas_are_declared_and_self_contained() {
    let (_dir, path, _) = record_two().await;
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a summary section");
    let mut by_topic = BTreeMap::new();
    for ch in summary.channels.values() {
        let schema = ch.schema.as_ref().expect("every channel has a schema");
        assert_eq!(ch.message_encoding, "protobuf", "{}", ch.topic);
        assert_eq!(schema.encoding, "protobuf", "{}", ch.topic);
        by_topic.insert(ch.topic.clone(), schema.clone());
    }
    assert_eq!(by_topic.len(), CHANNELS.len());
    for (topic, name) in CHANNELS {
        let schema = &by_topic[topic];
        assert_eq!(schema.name, name, "{topic}");
        // The schema data is a FileDescriptorSet holding the message and
        // every file it imports.
        let set = FileDescriptorSet::decode(&schema.data[..]).unwrap();
        let (package, message) = name.rsplit_once('.').unwrap();
        assert!(
            set.file
                .iter()
                .any(|f| f.package() == package
                    && f.message_type.iter().any(|m| m.name() == message)),
            "{name} not defined in its schema"
        );
        let names: Vec<&str> = set.file.iter().map(|f| f.name()).collect();
        for f in &set.file {
            for dep in &f.dependency {
                assert!(names.contains(&dep.as_str()), "{name}: {dep} missing");
            }
        }
    }
    assert_eq!(by_topic["/scene"].name, "foxglove.SceneUpdate");
    // The recording's settings are in a metadata record.
    assert_eq!(summary.metadata_indexes.len(), 1);
    let meta = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap();
    assert_eq!(meta.name, "picket.recording");
    assert_eq!(meta.metadata["controller"], "scripted");
}

#[tokio::test]
async fn messages_round_trip_with_counts_and_content() {
    let (_dir, path, done) = record_two().await;
    let bytes = std::fs::read(&path).unwrap();

    // Raw pass with the mcap crate: counts per topic, log times never go back
    // within a topic.
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut last_time: BTreeMap<String, u64> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let t = &m.channel.topic;
        *counts.entry(t.clone()).or_default() += 1;
        let prev = last_time.insert(t.clone(), m.log_time).unwrap_or(0);
        assert!(m.log_time >= prev, "{t}: time went back");
        if t == "/scene" {
            fg::SceneUpdate::decode(&m.data[..]).unwrap();
        }
    }
    let steps: u64 = done.iter().map(|f| f.summary.steps).sum();
    assert_eq!(steps, 2 * TICKS, "both episodes cut at {TICKS} ticks");
    assert_eq!(counts["/picket/episode"], 2);
    assert_eq!(counts["/picket/episode_end"], 2);
    assert_eq!(counts["/picket/action"], steps);
    assert_eq!(counts["/picket/step"], steps);
    assert_eq!(
        counts["/picket/observation"],
        steps + 2,
        "plus each terminal observation"
    );
    assert_eq!(counts["/picket/truth"], steps + 2, "plus each tick 0");
    assert_eq!(counts["/scene"], steps + 4, "plus each chart and tick 0");

    // Decoded pass.
    let r = replay::read(&bytes, Decode::All).unwrap();
    assert!(!r.truncated);
    assert_eq!(r.episodes.len(), 2);
    for (k, (ep, f)) in r.episodes.iter().zip(&done).enumerate() {
        let s = &ep.start;
        assert_eq!(s.episode_index as usize, k);
        assert_eq!(s.episode_id, f.info.episode_id);
        assert_eq!(s.seed, f.info.seed);
        assert_eq!(s.opponent, ["straight-charge", "pack"][k]);
        assert_eq!(s.controller, "scripted");
        assert_eq!((s.num_escorts, s.num_attackers), (4, 3));
        assert!(!s.hvu_path.is_empty());
        assert!(s.sensors.as_ref().unwrap().radar_range_m > 0.0);
        let cfg: sim::ScenarioConfig = serde_json::from_str(&s.scenario_config_json).unwrap();
        assert_eq!(cfg.num_escorts, 4);

        // The first observation is the simulator's own for that seed.
        let mut env = sim::Env::new(cfg, s.seed).unwrap();
        let expect = wire::convert::act_request(env.observation(), &s.swarm_id, &s.episode_id);
        assert_eq!(ep.observations[0], expect);
        assert_eq!(s.obstacles.len(), env.world().map.obstacles.len());

        // Ticks line up across the channels.
        assert_eq!(ep.observations.len() as u64, TICKS + 1);
        for (t, ((obs, act), st)) in ep
            .observations
            .iter()
            .zip(&ep.actions)
            .zip(&ep.steps)
            .enumerate()
        {
            let t = t as u64;
            assert_eq!((obs.tick, act.tick, st.tick), (t, t, t));
            assert_eq!(obs.episode_id, s.episode_id);
            assert_eq!(obs.swarm_id, s.swarm_id);
            assert_eq!(act.actions.len(), 4);
            assert_eq!(act.model_version, "scripted");
            assert_eq!(act.mode, pb::SwarmMode::Normal as i32);
            assert_eq!(st.done, t == TICKS - 1, "done only on the last step");
            assert!(st.components.is_some() && st.events.is_some());
        }
        let last = ep.steps.last().unwrap();
        assert_eq!(last.outcome, rec::Outcome::Truncated as i32);
        for (t, w) in ep.truth.iter().enumerate() {
            assert_eq!(w.tick, t as u64);
            assert_eq!(w.escorts.len(), 4);
            assert_eq!(w.attackers.len(), 3);
        }
        // Replaying the recorded actions reproduces the recorded rewards and truth.
        for (act, st) in ep.actions.iter().zip(&ep.steps) {
            let tick = env.observation().clone();
            let actions = wire::convert::actions_from_response(act, &tick).unwrap();
            let r = env.step(&actions);
            assert_eq!(r.reward, st.reward);
            assert_eq!(r.events.damage, st.events.as_ref().unwrap().damage);
        }
        let w = env.world();
        let final_truth = ep.truth.last().unwrap();
        assert_eq!(final_truth.hvu_damage, w.hvu.damage);
        let p = final_truth.escorts[0].position.as_ref().unwrap();
        assert_eq!(
            (p.x, p.y),
            (w.escorts[0].position.x, w.escorts[0].position.y)
        );

        let end = ep.end.as_ref().expect("episode end");
        assert_eq!(end.steps, TICKS);
        assert_eq!(end.outcome, rec::Outcome::Truncated as i32);
        assert_eq!(end.model_versions, vec!["scripted".to_string()]);
        let returns: f32 = ep.steps.iter().map(|s| s.reward).sum();
        assert!((end.episode_return - returns).abs() < 1e-3);

        // The scene: a chart that clears the last episode, then boats every tick.
        let chart = &ep.scenes[0];
        assert_eq!(chart.deletions.len(), 1);
        assert_eq!(chart.entities[0].id, "chart");
        let boats = &ep.scenes[1];
        let ids: Vec<&str> = boats.entities.iter().map(|e| e.id.as_str()).collect();
        for id in ["hvu", "escort/0", "escort/3", "attacker/2"] {
            assert!(ids.contains(&id), "{id} missing from {ids:?}");
        }
        assert!(boats.entities.iter().all(|e| e.frame_id == "world"));
    }
}

#[tokio::test]
async fn each_episode_is_its_own_chunk() {
    let (_dir, path, _) = record_two().await;
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let r = replay::read(&bytes, Decode::WithoutScenes).unwrap();
    // Episode k's log times lie in [first, last]; no chunk may straddle two.
    let spans: Vec<(u64, u64)> = {
        let mut spans = Vec::new();
        let mut cur: Option<(u64, u64)> = None;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == "/picket/episode" {
                spans.extend(cur.take());
                cur = Some((m.log_time, m.log_time));
            }
            if let Some(c) = cur.as_mut() {
                c.1 = m.log_time;
            }
        }
        spans.extend(cur);
        spans
    };
    assert_eq!(spans.len(), r.episodes.len());
    assert!(spans[0].1 < spans[1].0, "episodes do not overlap in time");
    assert!(summary.chunk_indexes.len() >= 2);
    for c in &summary.chunk_indexes {
        assert!(
            spans
                .iter()
                .any(|(a, b)| *a <= c.message_start_time && c.message_end_time <= *b),
            "chunk [{}, {}] spans episodes {spans:?}",
            c.message_start_time,
            c.message_end_time
        );
    }
}

/// An in-memory file whose bytes can be looked at while it is being written.
#[derive(Clone, Default)]
struct SharedFile(Arc<Mutex<Cursor<Vec<u8>>>>);

impl Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Seek for SharedFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.0.lock().unwrap().seek(pos)
    }
}

#[tokio::test]
async fn a_crash_loses_only_the_episode_in_progress() {
    use sim_client::runner::{run_episode, Driver, Observer};
    let file = SharedFile::default();
    let mut rec = record::McapRecorder::new(file.clone()).unwrap();
    let cfg = sim::Preset::V2v2.config();
    let info = |k: u64| sim_client::convert::EpisodeInfo {
        index: k,
        seed: k,
        swarm_id: "crash".into(),
        episode_id: format!("crash-{k}"),
        opponent: "random-rule".into(),
        controller: "scripted".into(),
    };
    let mut env = sim::Env::new(cfg.clone(), 0).unwrap();
    let mut driver =
        Driver::new(ControllerKind::Baseline(Baseline::Scripted), &cfg, 0, None).unwrap();
    run_episode(&mut env, &mut driver, info(0), Some(40), &mut rec)
        .await
        .unwrap();
    // The second episode gets going, then the process "dies": no more writes,
    // no finish. What is in the file is what a crash leaves on disk.
    env.reset(1);
    rec.start(&env, &info(1)).unwrap();
    for _ in 0..10 {
        let req = wire::convert::act_request(env.observation(), "crash", "crash-1");
        rec.observation(&env, &req).unwrap();
        let actions = vec![domain::Action::default(); 2];
        let t = env.world().tick;
        let r = env.step(&actions);
        rec.step(&env, t, &r, false).unwrap();
    }
    let on_disk = file.0.lock().unwrap().get_ref().clone();
    drop(rec);

    let r = replay::read(&on_disk, Decode::All).unwrap();
    assert!(r.truncated, "no footer: the file is marked cut short");
    assert_eq!(
        r.episodes.len(),
        1,
        "the episode in progress is lost, the first is not"
    );
    let ep = &r.episodes[0];
    assert_eq!(ep.start.episode_id, "crash-0");
    assert_eq!(ep.steps.len(), 40);
    assert_eq!(ep.observations.len(), 41);
    assert!(ep.end.is_some());
}

#[tokio::test]
async fn a_scenario_file_s_waters_are_in_the_recorded_scene_and_the_plot() {
    let harbour = sim::scenario::built_in_dir().join("examples/harbour.toml");
    let scenario = sim::Scenario::load(&harbour).unwrap();
    let mut cfg = config(1);
    cfg.opponents = scenario.opponents("scenario").unwrap();
    cfg.scenario = scenario;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("harbour.mcap");
    record::run(&cfg, &path, None).await.unwrap();
    let r = replay::read_file(&path, Decode::All).unwrap();
    let ep = &r.episodes[0];
    // The start record carries the scenario: its obstacles, the mainland
    // from the GeoJSON among them, and its route.
    let start = &ep.start;
    assert_eq!(start.obstacles.len(), 4 + 2, "four islands and two rocks");
    assert!(start.obstacles.iter().any(|o| o.polygon.len() > 200));
    assert_eq!(start.hvu_path.len(), 3);
    let recorded: sim::ScenarioConfig = serde_json::from_str(&start.scenario_config_json).unwrap();
    assert_eq!(recorded.name, "harbour-approach");
    // The chart drawn in the Foxglove scene: the coast, the islands and the
    // breakwater as line loops, the rocks as cylinders, the spawn area's
    // ring and the route.
    let chart = &ep.scenes[0].entities[0];
    assert_eq!(chart.id, "chart");
    assert_eq!(chart.cylinders.len(), 2);
    assert_eq!(chart.lines.len(), 4 + 1 + 1);
    assert!(chart.lines.iter().any(|l| l.points.len() > 200));
    // The metadata names the scenario and its hash.
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let meta = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap();
    assert_eq!(meta.metadata["scenario"], "harbour-approach");
    assert_eq!(meta.metadata["scenario_sha256"], cfg.scenario.sha256);
    // And the plot draws it.
    let png = dir.path().join("harbour.png");
    sim_client::plot::trajectories(ep, &png, 600).unwrap();
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000);
}
