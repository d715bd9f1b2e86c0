//! The policy is order-equivariant over escorts: serving a swarm whose
//! escorts (and each escort's friendlies) come in another order gives the
//! same actions in that order, tick after tick of a real episode, through
//! the service's own streaming path (`Policy::act_batch`). Nothing in the
//! encoding or the model may depend on an escort's position in the list.

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use domain::SwarmTick;
use policy::checkpoint::seeded_weights;
use policy::state::{ActionMode, SwarmState};
use policy::Policy;
use sim::Opponent;
use sim::{EscortController, Preset, ScriptedEscort};

/// `tick` with its escorts in `order`, each escort's friendlies reversed too.
fn permuted(tick: &SwarmTick, order: &[usize]) -> SwarmTick {
    let mut t = tick.reordered(order);
    t.escorts.iter_mut().for_each(|e| e.friendlies.reverse());
    t
}

#[test]
fn permuting_escorts_permutes_the_policys_actions() {
    let cfg = trainer::TrainConfig::preset("cpu").unwrap().model;
    let vm = seeded_weights(&cfg, 5).unwrap();
    let policy = Policy::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let opponent = Opponent::parse_list("pack").unwrap()[0];
    let scen = opponent.scenario(Preset::V4v3);
    let mut env = sim::Env::new(scen.clone(), 11).unwrap();
    let mut driver = ScriptedEscort::new(&scen);
    let order = [2usize, 0, 3, 1];
    let mut reference = SwarmState::new(&policy, 4);
    let mut other = SwarmState::new(&policy, 4);
    let mut worst = 0f32;
    for _ in 0..120 {
        let tick = env.observation().clone();
        reference.observe(&tick).unwrap();
        other.observe(&permuted(&tick, &order)).unwrap();
        let out = policy
            .act_batch(&mut [&mut reference, &mut other], ActionMode::Deterministic)
            .unwrap();
        for (slot, &i) in order.iter().enumerate() {
            let (a, b) = (out[0][i], out[1][slot]);
            worst = worst
                .max((a.thrust - b.thrust).abs())
                .max((a.rudder - b.rudder).abs());
        }
        env.step(&driver.act(&tick));
    }
    assert!(
        worst < 1e-4,
        "actions differ by up to {worst} under a permutation"
    );
}
