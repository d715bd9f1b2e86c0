//! Same seed, same episode, bit for bit; different seeds, different episodes.

mod common;

use domain::{Action, SwarmTick};
use sim::{Env, EscortController, ScriptedEscort, VecEnv};

fn rollout(seed: u64, steps: usize) -> (Vec<SwarmTick>, Vec<u32>, sim::EpisodeSummary) {
    let cfg = common::scenario_for(seed);
    let mut env = Env::new(cfg.clone(), seed).unwrap();
    let mut scripted = ScriptedEscort::new(&cfg);
    let mut random = common::RandomActions::new(seed);
    let mut actions = Vec::new();
    let mut ticks = vec![env.observation().clone()];
    let mut rewards = Vec::new();
    for k in 0..steps {
        if env.outcome().is_some() {
            break;
        }
        // Alternate controllers in blocks so both code paths are covered.
        if (k / 50).is_multiple_of(2) {
            scripted.act_into(env.observation(), &mut actions);
        } else {
            random.fill(&mut actions, cfg.num_escorts);
        }
        let r = env.step(&actions);
        rewards.push(r.reward.to_bits());
        ticks.push(env.observation().clone());
    }
    (ticks, rewards, env.summary())
}

#[test]
fn same_seed_gives_the_same_episode_bit_for_bit() {
    for seed in 0..35 {
        let a = rollout(seed, 400);
        let b = rollout(seed, 400);
        assert_eq!(a.1, b.1, "rewards differ for seed {seed}");
        assert_eq!(
            format!("{:?}", a.0),
            format!("{:?}", b.0),
            "observations differ for seed {seed}"
        );
        assert_eq!(format!("{:?}", a.2), format!("{:?}", b.2));
    }
}

#[test]
fn different_seeds_give_different_episodes() {
    let a = rollout(3, 100);
    let b = rollout(3 + 35, 100);
    assert_ne!(format!("{:?}", a.0[50]), format!("{:?}", b.0[50]));
}

#[test]
fn reset_reproduces_a_fresh_env() {
    let cfg = common::scenario_for(12);
    let mut fresh = Env::new(cfg.clone(), 99).unwrap();
    let mut reused = Env::new(cfg.clone(), 5).unwrap();
    let zero = vec![
        Action {
            thrust: 0.5,
            rudder: 0.1
        };
        cfg.num_escorts
    ];
    for _ in 0..200 {
        reused.step(&zero);
    }
    reused.reset(99);
    assert_eq!(
        format!("{:?}", fresh.observation()),
        format!("{:?}", reused.observation())
    );
    for _ in 0..300 {
        let a = fresh.step(&zero);
        let b = reused.step(&zero);
        assert_eq!(a.reward.to_bits(), b.reward.to_bits());
    }
    assert_eq!(
        format!("{:?}", fresh.observation()),
        format!("{:?}", reused.observation())
    );
}

#[test]
fn vec_env_is_reproducible_and_resets_finished_episodes() {
    let cfg = sim::Preset::V2v2.config();
    let run = || {
        let mut v = VecEnv::new(&cfg, 8, 42).unwrap();
        let mut random = common::RandomActions::new(1);
        let mut actions = Vec::new();
        let mut bits = Vec::new();
        for _ in 0..1600 {
            random.fill(&mut actions, 8 * cfg.num_escorts);
            bits.extend(v.step(&actions).iter().map(|r| r.reward.to_bits()));
        }
        (bits, v.drain_finished())
    };
    let (a, fa) = run();
    let (b, fb) = run();
    assert_eq!(a, b);
    assert_eq!(format!("{fa:?}"), format!("{fb:?}"));
    // The time limit is under 1600 ticks, so every env finished at least once.
    assert!(fa.len() >= 8, "only {} episodes finished", fa.len());
    assert!(fa.iter().all(|s| s.outcome.is_some()));
}
