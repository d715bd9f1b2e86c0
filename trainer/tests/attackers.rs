//! The learned attackers the simulator ships are the ones `trainer
//! train-attackers` wrote (each file's plan is the plan the simulator
//! flies, and by the file's own evaluation it beats the rule and adaptive
//! attackers against the escort it learned against), and a short search
//! runs end to end, against a scripted escort or the policy following the
//! planner on board, and refuses bad options with a message.

use std::path::PathBuf;

use sim::{AttackPlan, Opponent};
use trainer::attackers::{train, TrainOptions};

fn options(escort: &str) -> TrainOptions {
    TrainOptions {
        name: "test-raid".into(),
        escort: escort.into(),
        checkpoint: PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../checkpoints/default"
        )),
        start: None,
        spread: 0.25,
        scenario: "2v2".into(),
        population: 4,
        elites: 1,
        iterations: 2,
        episodes: 2,
        search_seed: 8_000_000,
        eval_episodes: 2,
        eval_plan_only: false,
        eval_seed: 2026,
        seed: 3,
        concurrency: 8,
        planner: None,
        planner_rule_models: false,
    }
}

#[test]
fn the_bundled_attackers_are_the_trainers_files_and_beat_the_rule_attackers() {
    let learned = Opponent::learned();
    assert!(learned.len() >= 3);
    for o in learned {
        let path = format!(
            "{}/../sim-client/sim/attackers/{}.json",
            env!("CARGO_MANIFEST_DIR"),
            o.name
        );
        let file: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        assert_eq!(file["name"], o.name, "{path}");
        let plan: AttackPlan = serde_json::from_value(file["plan"].clone()).unwrap();
        assert_eq!(
            o.config,
            sim::opponents::OpponentConfig::Planned(plan),
            "{path}"
        );
        // The escorts' win rate against the plan, and against each rule or
        // adaptive attacker, for the escort the plan learned against.
        let escort = file["options"]["escort"].as_str().unwrap();
        let win = |opponent: &str| {
            file["evaluation"]
                .as_array()
                .unwrap()
                .iter()
                .find(|c| c["controller"] == escort && c["opponent"] == opponent)
                .map(|c| c["metrics"]["win_rate"]["value"].as_f64().unwrap())
                .unwrap_or_else(|| panic!("{path}: no cell {escort} / {opponent}"))
        };
        let rules: Vec<f64> = Opponent::all().iter().map(|r| win(r.name)).collect();
        let pooled = rules.iter().sum::<f64>() / rules.len() as f64;
        assert!(
            win("plan") < pooled,
            "{path}: the escort wins {} against the plan, {pooled} against the rule attackers",
            win("plan")
        );
    }
}

#[test]
fn a_short_search_runs_against_a_scripted_escort() {
    let opts = options("scripted");
    let mut seen = Vec::new();
    let file = train(&opts, None, |it| {
        assert!((0.0..=1.0).contains(&it.best_win_rate));
        assert!(it.elite_win_rate <= it.best_win_rate);
        seen.push(it.iteration);
    })
    .unwrap();
    assert_eq!(seen, vec![1, 2]);
    file.plan.validate().unwrap();
    assert_ne!(file.plan, AttackPlan::default(), "the search moved");
    // One escort (the default scripted one): the plan, the six rule and
    // adaptive attackers, and the pooled row.
    let opponents: Vec<&str> = file
        .evaluation
        .iter()
        .map(|c| c.opponent.as_str())
        .collect();
    assert_eq!(opponents.first(), Some(&"plan"));
    assert_eq!(opponents.last(), Some(&"overall"));
    assert_eq!(file.evaluation.len(), 8);
    assert!(file.evaluation.iter().all(|c| c.controller == "scripted"));
    assert_eq!(
        file.escort_checkpoint, None,
        "a scripted escort has no checkpoint"
    );
}

/// A search with a progress file (what `trainer train-attackers` keeps
/// beside its output) run again resumes from it rather than searching
/// afresh, and a different search is refused that file.
#[test]
fn a_search_with_a_progress_file_resumes_from_it() {
    let dir = tempfile::tempdir().unwrap();
    let progress = dir.path().join("test-raid.search.json");
    let opts = options("scripted");
    let first = train(&opts, Some(&progress), |_| ()).unwrap();
    let kept: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&progress).unwrap()).unwrap();
    assert_eq!(kept["course"].as_array().unwrap().len(), 2);
    // Every candidate's score: 2 iterations of 4.
    assert_eq!(kept["scores"].as_array().unwrap().len(), 8);
    // Run again: the finished iterations are heard again, none is searched,
    // and the file is the same.
    let mut heard = Vec::new();
    let again = train(&opts, Some(&progress), |it| heard.push(it.iteration)).unwrap();
    assert_eq!(heard, vec![1, 2]);
    assert_eq!(
        serde_json::to_value(&again).unwrap(),
        serde_json::to_value(&first).unwrap()
    );
    // One more iteration goes on from the second.
    let longer = TrainOptions {
        iterations: 3,
        ..options("scripted")
    };
    let third = train(&longer, Some(&progress), |_| ()).unwrap();
    assert_eq!(third.iterations.len(), 3);
    assert_eq!(
        serde_json::to_value(&third.iterations[..2]).unwrap(),
        serde_json::to_value(&first.iterations).unwrap()
    );
    // Against another escort it is another search.
    let err = train(&options("scripted-tuned"), Some(&progress), |_| ())
        .unwrap_err()
        .to_string();
    assert!(err.contains("progress of a different search"), "{err}");
    assert!(err.contains("test-raid.search.json"), "{err}");
}

/// Against the fleet's whole policy: the bundled checkpoint's actor
/// following the planner on board over the doctrine it encodes.
#[test]
fn a_short_search_runs_against_the_policy_following_the_planner() {
    let opts = TrainOptions {
        planner: Some("tuned-charted".into()),
        population: 2,
        iterations: 1,
        episodes: 1,
        eval_episodes: 1,
        ..options("policy")
    };
    let file = train(&opts, None, |it| {
        assert!((0.0..=1.0).contains(&it.best_win_rate))
    })
    .unwrap();
    file.plan.validate().unwrap();
    assert_eq!(file.iterations.len(), 1);
    // The escort it learned against, the same actor alone, and the
    // default scripted escort: each the plan, six attackers and the pool.
    let controllers: Vec<&str> = file
        .evaluation
        .iter()
        .map(|c| c.controller.as_str())
        .collect();
    assert_eq!(file.evaluation.len(), 24, "{controllers:?}");
    for (i, want) in ["policy+planner", "policy", "scripted"].iter().enumerate() {
        let mine = &file.evaluation[8 * i..8 * (i + 1)];
        assert!(
            mine.iter().all(|c| c.controller == *want),
            "{controllers:?}"
        );
        assert_eq!(mine[0].opponent, "plan");
        assert_eq!(mine[7].opponent, "overall");
        assert_eq!(mine[7].metrics.episodes, 7);
    }
    assert!(file.escort_checkpoint.is_some());
    let json = serde_json::to_value(&file).unwrap();
    assert_eq!(json["options"]["planner"], "tuned-charted");
    // With --eval-plan-only, each escort meets the plan alone.
    let only = train(
        &TrainOptions {
            iterations: 0,
            eval_plan_only: true,
            ..opts
        },
        None,
        |_| (),
    )
    .unwrap();
    let cells: Vec<(&str, &str)> = only
        .evaluation
        .iter()
        .map(|c| (c.controller.as_str(), c.opponent.as_str()))
        .collect();
    assert_eq!(
        cells,
        [
            ("policy+planner", "plan"),
            ("policy+planner", "overall"),
            ("policy", "plan"),
            ("policy", "overall"),
            ("scripted", "plan"),
            ("scripted", "overall")
        ]
    );
}

#[test]
fn bad_options_are_refused_with_a_message() {
    let err = train(&options("pirate"), None, |_| ())
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown controller \"pirate\""), "{err}");
    let mut named = options("scripted");
    named.name = "no spaces/please".into();
    let err = train(&named, None, |_| ()).unwrap_err().to_string();
    assert!(err.contains("letters, digits and '-'"), "{err}");
    let mut missing = options("policy");
    missing.checkpoint = PathBuf::from("/nonexistent/checkpoint");
    let err = format!("{:#}", train(&missing, None, |_| ()).unwrap_err());
    assert!(err.contains("cannot load the escort checkpoint"), "{err}");
    // The planner steers a checkpoint's actor, over the doctrine it encodes.
    let scripted = TrainOptions {
        planner: Some("tuned-charted".into()),
        ..options("scripted")
    };
    let err = train(&scripted, None, |_| ()).unwrap_err().to_string();
    assert!(err.contains("give --escort policy"), "{err}");
    let other = TrainOptions {
        planner: Some("tuned".into()),
        ..options("policy")
    };
    let err = train(&other, None, |_| ()).unwrap_err().to_string();
    assert!(err.contains("not the planner's base"), "{err}");
    let unknown = TrainOptions {
        planner: Some("charted".into()),
        ..options("policy")
    };
    let err = train(&unknown, None, |_| ()).unwrap_err().to_string();
    assert!(err.contains("unknown base doctrine"), "{err}");
    let rules_alone = TrainOptions {
        planner_rule_models: true,
        ..options("policy")
    };
    let err = train(&rules_alone, None, |_| ()).unwrap_err().to_string();
    assert!(err.contains("give --planner too"), "{err}");
}
