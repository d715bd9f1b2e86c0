//! Logged MCAP episodes into replay episodes: a complete file, a file cut
//! short by a dying writer (read up to its last complete chunk), and a file
//! that is not MCAP at all (skipped with a warning naming it).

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

    let report =
        trainer::ingest::directory(dir.path(), &policy::config::TacticsConfig::default()).unwrap();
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
