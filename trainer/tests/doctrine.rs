//! The tuned doctrine the simulator ships (`Doctrine::tuned`, the
//! `scripted-tuned` baseline and the `cpu` preset's teacher) is the one
//! `trainer tune-doctrine` wrote with its evaluation, and a short search
//! runs end to end: it never returns a doctrine that loses to its start on
//! the search episodes, and its evaluation compares it with the default;
//! one for a single opponent, started from a doctrine file, plays and
//! reports only that opponent.

use domain::tactics::Doctrine;
use trainer::doctrine::{tune, DoctrineFile, TuneOptions};

#[test]
fn the_shipped_tuned_doctrine_is_the_searched_one() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/results/doctrine/tuned.json");
    let file: DoctrineFile = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    assert_eq!(file.doctrine, Doctrine::tuned());
    let win = |c: &str| {
        file.evaluation
            .iter()
            .find(|e| e.controller == c && e.opponent == "overall")
            .unwrap()
            .metrics
            .win_rate
    };
    // The file's own evaluation: tuned beats default with disjoint intervals.
    assert!(win("scripted-tuned").lo > win("scripted").hi);
}

#[test]
fn a_short_search_runs_and_evaluates_beside_the_default() {
    let opts = TuneOptions {
        scenario: "2v2".into(),
        opponent: "all".into(),
        start: None,
        population: 4,
        elites: 2,
        iterations: 2,
        episodes_per_opponent: 1,
        search_seed: 7_000_000,
        eval_episodes: 2,
        eval_seed: 2026,
        seed: 3,
        damage_weight: 0.0,
    };
    let mut seen = Vec::new();
    let file = tune(&opts, None, |it| seen.push(it.iteration)).unwrap();
    assert_eq!(seen, vec![1, 2]);
    file.doctrine.validate().unwrap();
    assert_ne!(file.doctrine, Doctrine::default(), "the search moved");
    // Six opponents plus the pooled row, for each of the two doctrines.
    assert_eq!(file.evaluation.len(), 14);
    assert!(file.evaluation.iter().all(|e| e.metrics.episodes > 0));
}

#[test]
fn a_search_for_one_opponent_starts_from_a_doctrine_file() {
    let start = std::path::PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/results/doctrine/tuned.json"
    ));
    let opts = TuneOptions {
        scenario: "2v2".into(),
        opponent: "pack".into(),
        start: Some(start),
        population: 3,
        elites: 1,
        iterations: 1,
        episodes_per_opponent: 1,
        search_seed: 7_000_000,
        eval_episodes: 1,
        eval_seed: 2026,
        seed: 4,
        damage_weight: 0.5,
    };
    let file = tune(&opts, None, |_| {}).unwrap();
    file.doctrine.validate().unwrap();
    let opponents: Vec<&str> = file
        .evaluation
        .iter()
        .map(|e| e.opponent.as_str())
        .collect();
    assert_eq!(opponents, ["pack", "overall", "pack", "overall"]);
    let unknown = TuneOptions {
        opponent: "pirates".into(),
        ..opts.clone()
    };
    let err = tune(&unknown, None, |_| {}).unwrap_err().to_string();
    assert!(err.contains("pirates"), "{err}");
    let missing = TuneOptions {
        start: Some("no/such/doctrine.json".into()),
        ..opts
    };
    let err = format!("{:#}", tune(&missing, None, |_| {}).unwrap_err());
    assert!(err.contains("no/such/doctrine.json"), "{err}");
}

#[test]
fn a_damage_weight_scores_a_candidate_below_its_win_rate_and_a_bad_one_is_refused() {
    let opts = TuneOptions {
        scenario: "2v2".into(),
        opponent: "straight-charge".into(),
        start: None,
        population: 3,
        elites: 1,
        iterations: 1,
        episodes_per_opponent: 2,
        search_seed: 7_000_000,
        eval_episodes: 1,
        eval_seed: 2026,
        seed: 5,
        damage_weight: 0.0,
    };
    let by_win = tune(&opts, None, |_| {}).unwrap();
    let weighted = TuneOptions {
        damage_weight: 1.0,
        ..opts.clone()
    };
    let by_both = tune(&weighted, None, |_| {}).unwrap();
    // The same candidates on the same episodes (same sampler seed): each
    // score is its win rate less its mean damage / 100, and every 2v2
    // episode leaves the HVU with some damage.
    let (w, b) = (&by_win.iterations[0], &by_both.iterations[0]);
    assert!(b.best_win_rate < w.best_win_rate, "{b:?} vs {w:?}");
    assert!(b.best_win_rate >= w.best_win_rate - 1.01, "{b:?} vs {w:?}");
    for bad in [-0.5, f64::NAN] {
        let refused = TuneOptions {
            damage_weight: bad,
            ..opts.clone()
        };
        let err = tune(&refused, None, |_| {}).unwrap_err().to_string();
        assert!(err.contains("damage_weight"), "{err}");
    }
}
