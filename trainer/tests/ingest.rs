//! Logged MCAP episodes into replay episodes: a complete file, a file cut
//! short by a dying writer (read up to its last complete chunk), and a file
//! that is not MCAP at all (skipped with a warning naming it); and the
//! configured request limits applied to every logged observation.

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
