//! Branching an episode: a clone of an `Env` stepped with the same actions
//! is the original, tick for tick; a reseeded clone keeps the state and
//! draws only its noise anew (what a rollout planner relies on).

mod common;

use domain::{Action, SwarmTick};
use sim::opponents::OpponentConfig;
use sim::planner::advance;
use sim::{Env, EscortController, Opponent, Preset, ScriptedEscort, StepResult};

/// Everything of the ground truth a test can compare: the boats, the HVU
/// and the tick.
fn truth(env: &Env) -> String {
    let w = env.world();
    format!("{:?} {:?} {:?} {}", w.escorts, w.attackers, w.hvu, w.tick)
}

/// The opponents of every kind: the five rule tactics, the adaptive one and
/// each bundled learned attacker.
fn opponents() -> Vec<OpponentConfig> {
    Opponent::all()
        .into_iter()
        .chain(Opponent::learned())
        .map(|o| o.config)
        .collect()
}

/// Steps both with the actions `escort` gives for `a`'s observation, and
/// returns each side's ticks and step results.
fn twin_steps(
    a: &mut Env,
    b: &mut Env,
    escort: &mut ScriptedEscort,
    ticks: usize,
) -> Vec<((SwarmTick, StepResult), (SwarmTick, StepResult))> {
    let mut actions: Vec<Action> = Vec::new();
    let mut out = Vec::new();
    for _ in 0..ticks {
        if a.outcome().is_some() || b.outcome().is_some() {
            break;
        }
        escort.act_into(a.observation(), &mut actions);
        let ra = a.step(&actions);
        let rb = b.step(&actions);
        out.push(((a.observation().clone(), ra), (b.observation().clone(), rb)));
    }
    out
}

#[test]
fn a_clone_stepped_with_the_same_actions_is_the_original_tick_for_tick() {
    for (k, opponent) in opponents().into_iter().enumerate() {
        let mut cfg = Preset::V4v3.config();
        cfg.opponent = opponent;
        let seed = 40 + k as u64;
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut escort = ScriptedEscort::with_doctrine(&cfg, domain::tactics::Doctrine::tuned());
        advance(&mut env, &mut escort, (150 + 37 * k) as u64);
        let mut branch = env.clone();
        assert_eq!(truth(&branch), truth(&env));
        assert_eq!(branch.observation(), env.observation());
        let steps = twin_steps(&mut env, &mut branch, &mut escort, 400);
        assert!(!steps.is_empty(), "opponent {k}: the episode ended early");
        for (t, (a, b)) in steps.iter().enumerate() {
            assert_eq!(a.0, b.0, "opponent {k}: observations differ at step {t}");
            assert_eq!(a.1, b.1, "opponent {k}: step results differ at step {t}");
        }
        assert_eq!(truth(&branch), truth(&env), "opponent {k}");
        assert_eq!(branch.summary(), env.summary(), "opponent {k}");
        assert_eq!(branch.current_tactic(), env.current_tactic());
    }
}

#[test]
fn a_clone_plays_on_to_the_same_end_in_every_scenario() {
    for seed in 0..14 {
        let cfg = common::scenario_for(seed);
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut escort = ScriptedEscort::new(&cfg);
        advance(&mut env, &mut escort, 90);
        let mut branch = env.clone();
        let mut branch_escort = escort.clone();
        let a = sim::run_episode(&mut env, &mut escort);
        let b = sim::run_episode(&mut branch, &mut branch_escort);
        assert_eq!(a, b, "seed {seed}");
    }
}

#[test]
fn a_reseeded_clone_keeps_the_state_and_differs_in_noise_only() {
    for (k, opponent) in opponents().into_iter().enumerate() {
        let mut cfg = Preset::V4v3.config();
        cfg.opponent = opponent;
        let seed = 70 + k as u64;
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut escort = ScriptedEscort::with_doctrine(&cfg, domain::tactics::Doctrine::tuned());
        advance(&mut env, &mut escort, 120);
        let mut a = env.clone();
        let mut b = env.clone();
        a.reseed(9);
        b.reseed(9);
        // The state is untouched, the episode keeps its identity.
        assert_eq!(truth(&a), truth(&env));
        assert_eq!(a.observation(), env.observation());
        assert_eq!(a.seed(), env.seed());
        assert_eq!(a.summary(), env.summary());

        // One step with the same actions: the boats move by the same
        // orders, apart by the ocean's noise alone (0.15 m/s at most a few
        // sigma, for 0.2 s: centimetres).
        let mut actions = Vec::new();
        escort.clone().act_into(env.observation(), &mut actions);
        let mut original = env.clone();
        original.step(&actions);
        a.step(&actions);
        let w0 = original.world();
        let w1 = a.world();
        let gaps: Vec<f32> = w0
            .escorts
            .iter()
            .zip(&w1.escorts)
            .map(|(x, y)| x.position.distance(y.position))
            .collect();
        assert!(
            gaps.iter().any(|g| *g > 0.0),
            "opponent {k}: the reseeded step drew the original's noise"
        );
        assert!(
            gaps.iter().all(|g| *g < 1.0),
            "opponent {k}: a reseed moved a boat by more than noise: {gaps:?}"
        );
        assert_eq!(w0.tick, w1.tick);
        assert_eq!(w0.hvu.path_s, w1.hvu.path_s, "the HVU is on rails");

        // Branches with the same reseed share their random numbers.
        b.step(&actions);
        let mut ea = escort.clone();
        let steps = twin_steps(&mut a, &mut b, &mut ea, 300);
        for (t, (x, y)) in steps.iter().enumerate() {
            assert_eq!(x.0, y.0, "opponent {k}: same reseed, step {t} differs");
        }
    }
}

#[test]
fn branches_with_other_reseeds_draw_other_futures() {
    let mut cfg = Preset::V4v3.config();
    cfg.opponent = OpponentConfig::Adaptive(sim::AdaptiveConfig::default());
    let mut env = Env::new(cfg.clone(), 3).unwrap();
    let mut escort = ScriptedEscort::new(&cfg);
    advance(&mut env, &mut escort, 100);
    let ends: Vec<sim::EpisodeSummary> = (0..4)
        .map(|r| {
            let mut branch = env.clone();
            branch.reseed(r);
            sim::run_episode(&mut branch, &mut escort.clone())
        })
        .collect();
    let distinct = ends
        .iter()
        .map(|s| (s.steps, s.damage.to_bits()))
        .collect::<std::collections::BTreeSet<_>>();
    assert!(
        distinct.len() > 1,
        "four reseeds played one future: {ends:?}"
    );
}
