//! The packed act step ([`policy::packed`]) equals the candle reference
//! ([`Policy::unpacked`]) at every tick of an episode: warm ticks, cold
//! rebuilds past the history's capacity, batches of swarms at different
//! points of their episodes, both action modes, one cache shared by the two
//! paths, a weight swap, and the bundled checkpoint.

mod common;

use common::{episode, max_diff, policy};
use domain::{Action, SwarmTick};
use policy::state::{ActionMode, SwarmState};
use policy::{ModelConfig, Policy};
use rand::SeedableRng;

/// The tolerance the issue sets for the f32 packed path.
const TOLERANCE: f32 = 1e-5;

/// Actions of `swarms` on `p`, deterministic or sampled from `rng`.
fn act(
    p: &Policy,
    swarms: &mut [&mut SwarmState],
    rng: Option<&mut rand::rngs::StdRng>,
) -> Vec<Vec<Action>> {
    let mode = match rng {
        Some(r) => ActionMode::Sampled(r),
        None => ActionMode::Deterministic,
    };
    p.act_batch(swarms, mode).unwrap()
}

/// A comparison means something only if the actions are not all saturated.
fn assert_informative(actions: &[Action]) {
    assert!(
        actions
            .iter()
            .any(|a| a.thrust.abs() < 0.99 && a.rudder.abs() < 0.99),
        "every action saturated: {actions:?}"
    );
}

/// Two swarms, the second joining later, through both paths tick by tick.
/// Returns the worst difference over every tick and escort.
fn compare(packed: &Policy, sampled: bool, ticks: usize) -> f32 {
    let reference = packed.clone().unpacked();
    assert!(packed.packed().is_some() && reference.packed().is_none());
    let long = episode(ticks, 21);
    let late = episode(ticks / 2, 22);
    let mut p_states = [SwarmState::new(packed, 4), SwarmState::new(packed, 4)];
    let mut r_states = [SwarmState::new(packed, 4), SwarmState::new(packed, 4)];
    let mut p_rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut r_rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut worst = 0f32;
    for (i, tick) in long.iter().enumerate() {
        let joined = i >= ticks - late.len();
        let feed = |states: &mut [SwarmState; 2]| {
            states[0].observe(tick).unwrap();
            if joined {
                states[1].observe(&late[i - (ticks - late.len())]).unwrap();
            }
        };
        feed(&mut p_states);
        feed(&mut r_states);
        let (a, b) = {
            let [p0, p1] = &mut p_states;
            let [r0, r1] = &mut r_states;
            let (mut ps, mut rs): (Vec<&mut SwarmState>, Vec<&mut SwarmState>) = match joined {
                true => (vec![p0, p1], vec![r0, r1]),
                false => (vec![p0], vec![r0]),
            };
            let a = act(packed, &mut ps, sampled.then_some(&mut p_rng));
            let b = act(&reference, &mut rs, sampled.then_some(&mut r_rng));
            (a, b)
        };
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.len(), y.len());
            worst = worst.max(max_diff(x, y));
        }
        // A discrete head's actions are grid points, saturated or not.
        if i == ticks - 1 && packed.config().action_head.is_gaussian() {
            assert_informative(&b[0]);
        }
    }
    eprintln!("packed against candle over {ticks} ticks (sampled: {sampled}): worst {worst:.2e}");
    worst
}

#[test]
fn the_packed_step_equals_candle_at_every_tick_of_an_episode() {
    for (cfg, seed) in [(ModelConfig::cpu(), 1), (ModelConfig::paper(), 2)] {
        let p = policy(&cfg, seed);
        // Past the raw history's capacity, so the ring buffers wrap.
        let ticks = p.history_needed() + 20;
        for sampled in [false, true] {
            let worst = compare(&p, sampled, ticks);
            assert!(
                worst < TOLERANCE,
                "{} sampled={sampled}: packed differs from candle by {worst}",
                cfg.name
            );
        }
    }
}

#[test]
fn each_ablation_acts_the_same_on_both_paths_and_changes_the_actions() {
    use policy::Ablation;
    let full = policy(&ModelConfig::cpu(), 3);
    let ticks = 30;
    let last = |p: &Policy| {
        let mut state = SwarmState::new(p, 4);
        run(p, &mut state, &episode(ticks, 21))
    };
    let full_actions = last(&full);
    for ablation in policy::Part::ALL.map(|part| Ablation::default().without(part)) {
        let mut cfg = ModelConfig::cpu();
        cfg.ablation = ablation;
        // The same weights: only the switched-off part differs.
        let p = policy(&cfg, 3);
        for sampled in [false, true] {
            let worst = compare(&p, sampled, ticks);
            assert!(worst < TOLERANCE, "{ablation:?} sampled={sampled}: {worst}");
        }
        // Seeded attention scores are small, so attention pooling starts near
        // the mean: a small move, but far above the paths' 1e-7 agreement.
        let moved = max_diff(&last(&p), &full_actions);
        assert!(
            moved > 1e-4,
            "{ablation:?} left the actions unchanged ({moved})"
        );
    }
}

/// A discrete head (QMIX's per-agent utilities) acts at the same grid
/// points on both paths, greedy and sampled, and its actions vary.
#[test]
fn a_discrete_head_acts_the_same_on_both_paths() {
    let mut cfg = ModelConfig::cpu();
    cfg.action_head = policy::config::ActionHead::Discrete {
        thrust_levels: 3,
        rudder_levels: 5,
    };
    let p = policy(&cfg, 4);
    let ticks = p.history_needed() + 20;
    for sampled in [false, true] {
        assert_eq!(compare(&p, sampled, ticks), 0.0, "sampled={sampled}");
    }
    let mut state = SwarmState::new(&p, 4);
    let mut seen = std::collections::HashSet::new();
    for tick in episode(ticks, 21) {
        state.observe(&tick).unwrap();
        for a in p
            .act_batch(&mut [&mut state], ActionMode::Deterministic)
            .unwrap()
            .remove(0)
        {
            let i = cfg.action_head.grid_index(a.thrust, a.rudder).unwrap();
            assert_eq!(cfg.action_head.grid_action(i), Some((a.thrust, a.rudder)));
            seen.insert(i);
        }
    }
    assert!(seen.len() > 1, "one action everywhere: {seen:?}");
}

#[test]
fn the_bundled_checkpoint_acts_the_same_on_both_paths() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../checkpoints/default");
    let ck = policy::checkpoint::load(&dir, &candle_core::Device::Cpu).unwrap();
    for sampled in [false, true] {
        let worst = compare(&ck.policy, sampled, ck.policy.history_needed() + 10);
        assert!(worst < TOLERANCE, "sampled={sampled}: {worst}");
    }
}

/// Feeds `ticks` to `state`, acting on each with `p`; returns the last
/// tick's actions.
fn run(p: &Policy, state: &mut SwarmState, ticks: &[SwarmTick]) -> Vec<Action> {
    let mut last = Vec::new();
    for t in ticks {
        state.observe(t).unwrap();
        last = act(p, &mut [&mut *state], None).remove(0);
    }
    last
}

#[test]
fn both_paths_read_and_write_one_cache() {
    let p = policy(&ModelConfig::paper(), 3);
    let reference = p.clone().unpacked();
    let ticks = episode(40, 23);
    let mut alternating = SwarmState::new(&p, 4);
    let mut candle_only = SwarmState::new(&p, 4);
    for i in 0..ticks.len() {
        // Packed on even ticks, candle on odd ones, one cache.
        let by = if i % 2 == 0 { &p } else { &reference };
        let a = run(by, &mut alternating, &ticks[i..=i]);
        let b = run(&reference, &mut candle_only, &ticks[i..=i]);
        let diff = max_diff(&a, &b);
        assert!(diff < TOLERANCE, "tick {i}: {diff}");
    }
}

#[test]
fn a_weight_swap_rebuilds_on_the_packed_path_as_candle_does() {
    let cfg = ModelConfig::paper();
    let old = policy(&cfg, 4);
    let new = policy(&cfg, 5);
    let ticks = episode(old.history_needed() + 15, 24);
    let (before, after) = ticks.split_at(ticks.len() - 6);
    let mut packed = SwarmState::new(&old, 4);
    let mut reference = SwarmState::new(&old, 4);
    run(&old, &mut packed, before);
    run(&old.clone().unpacked(), &mut reference, before);
    // The swap: the first tick on `new` is a cold rebuild from the raw
    // history, the next ones warm steps on the rebuilt cache.
    let new_reference = new.clone().unpacked();
    for t in after {
        let a = run(&new, &mut packed, std::slice::from_ref(t));
        let b = run(&new_reference, &mut reference, std::slice::from_ref(t));
        let diff = max_diff(&a, &b);
        assert!(diff < TOLERANCE, "after the swap: {diff}");
    }
}

#[test]
fn a_swarm_behind_by_a_few_ticks_catches_up_as_a_rebuild_would() {
    let p = policy(&ModelConfig::paper(), 6);
    let reference = p.clone().unpacked();
    let ticks = episode(70, 25);
    let mut behind = SwarmState::new(&p, 4);
    let mut cold = SwarmState::new(&p, 4);
    let mut worst = 0f32;
    for (i, t) in ticks.iter().enumerate() {
        behind.observe(t).unwrap();
        cold.observe(t).unwrap();
        // Act on one tick in four: the three before it were observed and
        // not acted on, as when the service skips superseded ticks.
        if i % 4 == 3 {
            let a = act(&p, &mut [&mut behind], None).remove(0);
            // Candle rebuilds from the raw history (its cache is always stale here).
            let mut fresh = cold.clone();
            let b = act(&reference, &mut [&mut fresh], None).remove(0);
            worst = worst.max(max_diff(&a, &b));
        }
    }
    assert!(
        worst < TOLERANCE,
        "catch-up differs from a rebuild by {worst}"
    );
}

/// An `f16` cache: both paths read and write the same rounded vectors, so
/// they still agree closely (rounding can fall either side of a half-ulp
/// where their `f32` keys differ by 1e-7); against the exact `f32` cache
/// the actions move by the rounding's effect, which is stated here.
#[test]
fn an_f16_cache_acts_the_same_on_both_paths_and_close_to_f32() {
    use policy::CachePrecision;
    for (cfg, seed) in [(ModelConfig::cpu(), 7), (ModelConfig::paper(), 8)] {
        let exact = policy(&cfg, seed);
        let half = exact.clone().with_cache_precision(CachePrecision::F16);
        assert_eq!(half.cache_precision(), CachePrecision::F16);
        let ticks = half.history_needed() + 20;
        for sampled in [false, true] {
            let worst = compare(&half, sampled, ticks);
            assert!(
                worst < 1e-3,
                "{} sampled={sampled}: f16 packed differs from f16 candle by {worst}",
                cfg.name
            );
        }
        let episode = episode(ticks, 26);
        let mut a = SwarmState::new(&exact, 4);
        let mut b = SwarmState::new(&half, 4);
        let mut worst = 0f32;
        for t in &episode {
            let x = run(&exact, &mut a, std::slice::from_ref(t));
            let y = run(&half, &mut b, std::slice::from_ref(t));
            worst = worst.max(max_diff(&x, &y));
        }
        eprintln!(
            "{}: f16 cache against f32 over {ticks} ticks: worst {worst:.2e}",
            cfg.name
        );
        assert!(worst > 0.0, "{}: the f16 cache changed nothing", cfg.name);
        assert!(
            worst < 1e-2,
            "{}: the f16 cache moved an action by {worst}",
            cfg.name
        );
        // Half the bytes for the cache, the raw history unchanged.
        let (full, halved) = (a.approx_bytes(), b.approx_bytes());
        assert!(
            halved < full && halved * 2 > full,
            "{}: {full} -> {halved}",
            cfg.name
        );
    }
}

#[test]
fn switching_the_cache_precision_rebuilds_the_cache() {
    use policy::CachePrecision;
    let exact = policy(&ModelConfig::cpu(), 9);
    let half = exact.clone().with_cache_precision(CachePrecision::F16);
    let ticks = episode(30, 27);
    let mut state = SwarmState::new(&exact, 4);
    run(&exact, &mut state, &ticks[..20]);
    let before = state.approx_bytes();
    // The f16 policy is another instance: its first tick rebuilds the
    // cache at its precision instead of writing f16 into f32 rings.
    let a = run(&half, &mut state, &ticks[20..]);
    let mut fresh = SwarmState::new(&half, 4);
    let b = run(&half, &mut fresh, &ticks);
    assert!(state.approx_bytes() < before);
    let diff = max_diff(&a, &b);
    assert!(diff < 1e-3, "after the switch: {diff}");
}

/// bf16 and int8 weights (`Policy::with_weight_precision`) change the
/// actions only by their rounding: against candle's `f32` at every tick of
/// an episode, both action modes, the largest change is stated here and
/// bounded. The products themselves equal `gemm` on the rounded weights
/// (the unit tests of `policy::matrix`).
#[test]
fn narrow_weights_act_close_to_f32_at_every_tick() {
    use policy::WeightPrecision;
    for (cfg, seed) in [(ModelConfig::cpu(), 11), (ModelConfig::paper(), 12)] {
        let exact = policy(&cfg, seed);
        let full = exact.packed().unwrap().weight_bytes();
        for (precision, bound, fraction) in [
            (WeightPrecision::Bf16, 1e-2, 2),
            (WeightPrecision::Int8, 2e-2, 4),
        ] {
            let narrow = exact.clone().with_weight_precision(precision).unwrap();
            assert_eq!(narrow.weight_precision(), precision);
            // The weights shrink to a half or a quarter; the biases and
            // int8's scales stay f32.
            let bytes = narrow.packed().unwrap().weight_bytes();
            assert!(
                bytes * fraction < full * 5 / 4,
                "{} {precision}: {bytes} of {full} bytes",
                cfg.name
            );
            let ticks = narrow.history_needed() + 20;
            for sampled in [false, true] {
                let worst = compare(&narrow, sampled, ticks);
                eprintln!(
                    "{} {precision} (sampled: {sampled}): worst action change {worst:.2e}",
                    cfg.name
                );
                assert!(
                    worst > 0.0,
                    "{} {precision}: rounding changed nothing",
                    cfg.name
                );
                assert!(
                    worst < bound,
                    "{} {precision} sampled={sampled}: an action moved by {worst}",
                    cfg.name
                );
            }
        }
    }
}

/// A policy repacked at another precision is another instance (its caches
/// hold other keys and values), and repacked back at `f32` it is exact again.
#[test]
fn switching_the_weight_precision_rebuilds_the_cache() {
    use policy::WeightPrecision;
    let exact = policy(&ModelConfig::cpu(), 13);
    let same = exact
        .clone()
        .with_weight_precision(WeightPrecision::F32)
        .unwrap();
    assert_eq!(
        same.instance(),
        exact.instance(),
        "f32 to f32 repacks nothing"
    );
    let narrow = exact
        .clone()
        .with_weight_precision(WeightPrecision::Int8)
        .unwrap();
    assert_ne!(narrow.instance(), exact.instance());
    let back = narrow
        .clone()
        .with_weight_precision(WeightPrecision::F32)
        .unwrap();
    assert_eq!(back.weight_precision(), WeightPrecision::F32);
    let ticks = episode(40, 28);
    let mut state = SwarmState::new(&narrow, 4);
    run(&narrow, &mut state, &ticks[..20]);
    let a = run(&back, &mut state, &ticks[20..]);
    let mut fresh = SwarmState::new(&exact, 4);
    let b = run(&exact, &mut fresh, &ticks);
    let diff = max_diff(&a, &b);
    assert!(diff < TOLERANCE, "after switching back to f32: {diff}");
}

/// Without the temporal transformer and the opponent encoder the policy
/// sees the current tick only: two swarms whose histories differ in every
/// tick but the last act the same at it, on both paths, while the full
/// model tells them apart.
#[test]
fn without_temporal_and_opponent_the_policy_sees_only_the_current_tick() {
    let ticks = 30;
    let (a, b) = (episode(ticks, 21), episode(ticks, 22));
    let mut spliced: Vec<SwarmTick> = b[..ticks - 1].to_vec();
    let mut last = a[ticks - 1].clone();
    last.tick = spliced.last().unwrap().tick + 1;
    spliced.push(last);
    let newest = |p: &Policy, ticks: &[SwarmTick]| {
        let mut state = SwarmState::new(p, 4);
        run(p, &mut state, ticks)
    };
    let mut cfg = ModelConfig::cpu();
    cfg.ablation = cfg
        .ablation
        .without(policy::Part::Temporal)
        .without(policy::Part::OpponentEncoder);
    // What `Ablation::current_tick_only` promises (the trainer's burn-in).
    assert!(cfg.ablation.current_tick_only());
    assert!(!ModelConfig::cpu().ablation.current_tick_only());
    let ablated = policy(&cfg, 3);
    for p in [ablated.clone(), ablated.clone().unpacked()] {
        let gap = max_diff(&newest(&p, &a), &newest(&p, &spliced));
        assert!(gap < TOLERANCE, "history changed the action by {gap}");
    }
    let full = policy(&ModelConfig::cpu(), 3);
    let gap = max_diff(&newest(&full, &a), &newest(&full, &spliced));
    assert!(gap > 1e-4, "the full model ignored the history ({gap})");
    // The switched-off parts are not run: the packed step reads only the
    // fusion encoder and the head (no transformer, no opponent encoder,
    // no hypernetwork).
    let bytes = |p: &Policy| p.packed().unwrap().weight_bytes();
    assert!(
        bytes(&ablated) * 2 < bytes(&full),
        "{} of {} bytes read",
        bytes(&ablated),
        bytes(&full)
    );
}
