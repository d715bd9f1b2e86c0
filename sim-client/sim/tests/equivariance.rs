//! The scripted escort is order-equivariant: reordering the escorts of every
//! tick (and the friendlies each escort sees) reorders its actions and
//! changes nothing else, so a shared policy cloned from it never has to
//! guess an escort's index.

mod common;

use domain::{Action, SwarmTick};
use sim::{Env, EscortController, ScriptedEscort};

/// `tick` with its escorts in `order`, each escort's friendlies reversed too.
fn permuted(tick: &SwarmTick, order: &[usize]) -> SwarmTick {
    let mut t = tick.reordered(order);
    t.escorts.iter_mut().for_each(|e| e.friendlies.reverse());
    t
}

#[test]
fn permuting_escorts_permutes_the_scripted_actions_and_nothing_else() {
    let mut compared = 0usize;
    for seed in 0..15 {
        let cfg = common::scenario_for(seed);
        let n = cfg.num_escorts;
        // Reversed, rotated by one, and neighbours swapped.
        let orders: Vec<Vec<usize>> = vec![
            (0..n).rev().collect(),
            (0..n).map(|i| (i + 1) % n).collect(),
            (0..n)
                .map(|i| {
                    if i % 2 == 0 {
                        (i + 1).min(n - 1)
                    } else {
                        i - 1
                    }
                })
                .collect(),
        ];
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut reference = ScriptedEscort::new(&cfg);
        let mut others: Vec<ScriptedEscort> =
            orders.iter().map(|_| ScriptedEscort::new(&cfg)).collect();
        let mut actions: Vec<Action> = Vec::new();
        let mut other_actions: Vec<Action> = Vec::new();
        for _ in 0..600 {
            if env.outcome().is_some() {
                break;
            }
            let tick = env.observation().clone();
            reference.act_into(&tick, &mut actions);
            for (order, ctrl) in orders.iter().zip(&mut others) {
                ctrl.act_into(&permuted(&tick, order), &mut other_actions);
                for (slot, &i) in order.iter().enumerate() {
                    let (a, b) = (actions[i], other_actions[slot]);
                    assert!(
                        (a.thrust - b.thrust).abs() < 1e-4 && (a.rudder - b.rudder).abs() < 1e-4,
                        "seed {seed} tick {}: escort {i} got {a:?}, as slot {slot} of {order:?} {b:?}",
                        tick.tick
                    );
                    compared += 1;
                }
            }
            env.step(&actions);
        }
    }
    assert!(compared > 20_000, "only {compared} actions compared");
}
