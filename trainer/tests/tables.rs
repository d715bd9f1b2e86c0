//! `trainer tables` end to end on the scripted rows (no training): a cell
//! is evaluated on real simulator episodes, written as JSON and shown in
//! the tables with its interval, every cell not run shown as `—`; a second
//! run skips what is there; a bad variant is refused by name.

use sim::Preset;
use trainer::tables::{run, Budget, CellResult, Class, Options};

fn options(out: &std::path::Path) -> Options {
    Options {
        out: out.to_path_buf(),
        runs: out.join("runs"),
        budget: Budget::default(),
        episodes: 10,
        seed: 2026,
        capacity: 16,
        only: vec!["scripted".into(), "scripted-tuned".into()],
        cells: vec![(Preset::V4v3, Class::Learned), (Preset::V2v2, Class::Rule)],
        train_only: false,
        progress: false,
    }
}

#[test]
fn scripted_rows_are_evaluated_once_and_tabled() {
    let dir = tempfile::tempdir().unwrap();
    let opts = options(dir.path());
    let md = run(&opts).unwrap();

    let cell_path = dir.path().join("scripted/4v3-learned.json");
    let cell: CellResult = serde_json::from_slice(&std::fs::read(&cell_path).unwrap()).unwrap();
    assert_eq!(cell.metrics.episodes, 10);
    assert_eq!(
        (cell.scenario.as_str(), cell.class),
        ("4v3", Class::Learned)
    );
    assert!(cell.checkpoint.is_none());
    // The rule class pools its five tactics, two episodes each.
    let rule: CellResult = serde_json::from_slice(
        &std::fs::read(dir.path().join("scripted-tuned/2v2-rule.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(rule.metrics.episodes, 10);
    assert_eq!(rule.per_opponent.len(), 5);

    let text = std::fs::read_to_string(&md).unwrap();
    let w = &cell.metrics.win_rate;
    let shown = format!(
        "{:.1} [{:.1}, {:.1}]",
        100.0 * w.value,
        100.0 * w.lo,
        100.0 * w.hi
    );
    let row = text
        .lines()
        .find(|l| l.starts_with("| scripted escort, default doctrine |") && l.contains(&shown))
        .unwrap_or_else(|| panic!("no Table 2 row with {shown}:\n{text}"));
    assert!(row.contains('—'), "cells not run are shown as such: {row}");
    assert!(text.contains("## Table 4"), "{text}");
    assert!(dir.path().join("tables.json").is_file());

    // A second run evaluates nothing again.
    let before = std::fs::metadata(&cell_path).unwrap().modified().unwrap();
    run(&opts).unwrap();
    let after = std::fs::metadata(&cell_path).unwrap().modified().unwrap();
    assert_eq!(before, after, "an evaluated cell was run again");
}

#[test]
fn an_unknown_variant_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = options(dir.path());
    // Not a row (the paper's w/o Parameter Sharing is not built): refused
    // before anything trains.
    opts.only = vec!["no-parameter-sharing".into()];
    let err = run(&opts).unwrap_err().to_string();
    assert!(
        err.contains("unknown variant \"no-parameter-sharing\""),
        "{err}"
    );
    assert!(err.contains("adv-transac"), "{err}");
}
