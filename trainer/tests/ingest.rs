//! Logged MCAP episodes into replay episodes: a complete file, a file cut
//! short by a dying writer (read up to its last complete chunk), and a file
//! that is not MCAP at all (skipped with a warning naming it); and the
//! configured request limits applied to every logged observation; and a
//! logged tasking (a fleet planner's, `ActRequest.tasking`) encoded into
//! the tactical modality as the service drew it, a bad one refused.

mod common;

#[tokio::test]
async fn complete_truncated_and_corrupt_files() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("a-full.mcap");
    common::record(&full, 3, 50, 100, "ingest").await;
    let bytes = std::fs::read(&full).unwrap();
    // A writer that died two thirds of the way through: no summary, no footer.
    std::fs::write(dir.path().join("b-cut.mcap"), &bytes[..bytes.len() * 2 / 3]).unwrap();
    std::fs::write(
        dir.path().join("c-garbage.mcap"),
        b"not an mcap file at all",
    )
    .unwrap();
    std::fs::write(dir.path().join("notes.txt"), b"ignored: not .mcap").unwrap();

    let report = trainer::ingest::directory(
        dir.path(),
        &policy::config::TacticsConfig::default(),
        &wire::Limits::default(),
    )
    .unwrap();
    for w in &report.warnings {
        println!("warning: {w}");
    }
    assert_eq!(report.files, 2, "the full and the cut file are read");
    assert_eq!(report.truncated_files, 1);
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("c-garbage.mcap") && w.starts_with("skipped")),
        "{:?}",
        report.warnings
    );
    assert!(report
        .warnings
        .iter()
        .any(|w| w.contains("b-cut.mcap") && w.contains("truncated")));
    let from_full = 3;
    let from_cut = report.episodes.len() - from_full;
    assert!(
        (1..3).contains(&from_cut),
        "the cut file keeps its complete episodes only, got {from_cut}"
    );
    for ep in &report.episodes {
        ep.validate().unwrap();
        assert_eq!(ep.transitions(), 50);
        assert_eq!(ep.ticks.len(), 51);
        assert_eq!(ep.escorts, 4);
        assert!(
            !ep.terminal,
            "a recording stopped at its tick limit is not a terminal state"
        );
        assert_eq!(ep.source, trainer::replay::Source::Demonstration);
    }
}

#[tokio::test]
async fn observations_over_the_configured_limits_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    common::record(&dir.path().join("four.mcap"), 1, 20, 100, "limits").await;
    let tactics = policy::config::TacticsConfig::default();
    let roomy = trainer::ingest::directory(dir.path(), &tactics, &wire::Limits::default()).unwrap();
    assert_eq!(roomy.episodes.len(), 1, "{:?}", roomy.warnings);
    // A deployment that accepts at most 3 escorts per request: the 4-escort
    // episode is skipped, and the warning names the field and the limit.
    let tight = wire::Limits {
        max_escorts: 3,
        ..wire::Limits::default()
    };
    let report = trainer::ingest::directory(dir.path(), &tactics, &tight).unwrap();
    assert!(report.episodes.is_empty());
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("observation 0: escorts: has 4 entries, at most 3 allowed")),
        "{:?}",
        report.warnings
    );
}

#[tokio::test]
async fn a_logged_tasking_is_encoded_as_the_service_drew_it() {
    use domain::tactics::Tasking;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tasked.mcap");
    common::record(&path, 1, 300, 100, "tasked").await;
    let rec = wire::log::read_file(&path, wire::log::Decode::WithoutScenes).unwrap();
    let plain = &rec.episodes[0];
    let tactics = policy::config::TacticsConfig::default();
    let limits = wire::Limits::default();
    // Every escort on the screen from tick 100 on.
    let screen = Tasking::Ranks {
        engage: 0,
        seconds: vec![],
    };
    let mut tasked = plain.clone();
    for req in tasked.observations.iter_mut().skip(100) {
        req.tasking = wire::convert::tasking_to_proto(&screen);
    }
    let a = trainer::ingest::episode(plain, &tactics, &limits).unwrap();
    let b = trainer::ingest::episode(&tasked, &tactics, &limits).unwrap();
    let tactical = |ep: &trainer::replay::StoredEpisode,
                    t: usize|
     -> Vec<[f32; policy::encoding::TACTICAL_FEATURES]> {
        ep.ticks[t].escorts.iter().map(|e| e.tactical).collect()
    };
    assert!((0..100).all(|t| tactical(&a, t) == tactical(&b, t)));
    assert!(
        (100..a.ticks.len()).any(|t| tactical(&a, t) != tactical(&b, t)),
        "the tasking changed no tactical feature"
    );
    // The same features the encoder gives under that tasking.
    let mut encoder = policy::encoding::TickEncoder::new(&tactics);
    for (t, req) in tasked.observations.iter().enumerate().take(a.ticks.len()) {
        let tick = wire::convert::tick_from_request(req, &limits).unwrap();
        encoder.set_tasking(if t < 100 {
            Tasking::Doctrine
        } else {
            screen.clone()
        });
        let want: Vec<_> = encoder
            .encode(&tick)
            .escorts
            .iter()
            .map(|e| e.tactical)
            .collect();
        assert_eq!(tactical(&b, t), want, "tick {t}");
    }
    // A tasking the service would refuse is refused here, by its place.
    let mut bad = plain.clone();
    bad.observations[7].tasking = Some(proto::policy::v1::Tasking {
        plan: Some(proto::policy::v1::tasking::Plan::Ranks(
            proto::policy::v1::RankTasking {
                engage: 99,
                seconds: vec![],
            },
        )),
    });
    let e = trainer::ingest::episode(&bad, &tactics, &limits)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("observation 7") && e.contains("tasking.ranks.engage"),
        "{e}"
    );
}
