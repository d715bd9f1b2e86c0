//! The streaming actor equals the full recompute of the same causal model,
//! and batching swarms together never changes a swarm's actions.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{episode, max_diff, policy};
use policy::nn::{KeyValues, Pass};
use policy::state::{ActionMode, SwarmState};
use policy::{ModelConfig, TemporalMode};
use rand::SeedableRng;

#[test]
fn streaming_steps_equal_the_banded_recompute_over_a_long_sequence() {
    let cfg = ModelConfig::paper();
    let p = policy(&cfg, 1);
    let enc = &p.actor;
    let (w, layers, d) = (cfg.actor.window, cfg.actor.layers, cfg.actor.d_model);
    let t = 3 * w + 5; // the window wraps around several times
    let x = Tensor::randn(0f32, 1.0, (2, t, d), &Device::Cpu).unwrap();
    let valid = Tensor::ones((2, t), DType::F32, &Device::Cpu).unwrap();
    let (full, _) = enc.forward_banded(&x, &valid, Pass::Inference).unwrap();

    let mut past: Vec<Option<KeyValues>> = vec![None; layers];
    let mut worst = 0f32;
    for i in 0..t {
        let xi = x.narrow(1, i, 1).unwrap();
        let kvs: Vec<KeyValues> = past.iter().flatten().cloned().collect();
        let n = kvs.first().map_or(0, |kv| kv.k.dim(2).unwrap());
        let pv = (n > 0).then(|| Tensor::ones((2, n), DType::F32, &Device::Cpu).unwrap());
        let (out, news) = enc.step(&xi, &kvs, pv.as_ref()).unwrap();
        for (l, new) in news.into_iter().enumerate() {
            let joined = match &past[l] {
                Some(p) => KeyValues {
                    k: Tensor::cat(&[&p.k, &new.k], 2).unwrap(),
                    v: Tensor::cat(&[&p.v, &new.v], 2).unwrap(),
                },
                None => new,
            };
            let len = joined.k.dim(2).unwrap();
            let keep = len.min(w - 1);
            past[l] = Some(KeyValues {
                k: joined.k.narrow(2, len - keep, keep).unwrap(),
                v: joined.v.narrow(2, len - keep, keep).unwrap(),
            });
        }
        let reference = full.narrow(1, i, 1).unwrap();
        let diff = (out - reference)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        worst = worst.max(diff);
    }
    assert!(
        worst < 1e-4,
        "streaming differs from full recompute by {worst}"
    );
}

#[test]
fn a_warm_session_acts_like_a_cold_rebuild_at_every_tick() {
    for cfg in [
        ModelConfig::cpu(),
        ModelConfig::cpu().with_temporal(TemporalMode::FullWindow),
        // Paper size: the actor reaches 46 ticks back, the opponent 94, so
        // the oldest ticks of the history keep no escort features.
        ModelConfig::paper(),
    ] {
        let mode = cfg.temporal;
        let p = policy(&cfg, 2);
        let ticks = episode(p.history_needed() + 12, 3); // raw history wraps
        assert!(ticks.len() > p.history_needed());
        let mut warm = SwarmState::new(&p, 4);
        let mut worst = 0f32;
        for (i, tick) in ticks.iter().enumerate() {
            warm.observe(tick).unwrap();
            let a = p
                .act_batch(&mut [&mut warm], ActionMode::Deterministic)
                .unwrap();
            // A fresh session fed the whole prefix rebuilds in one forward.
            let mut cold = SwarmState::new(&p, 4);
            for t in &ticks[..=i] {
                cold.observe(t).unwrap();
            }
            let b = p
                .act_batch(&mut [&mut cold], ActionMode::Deterministic)
                .unwrap();
            worst = worst.max(max_diff(&a[0], &b[0]));
        }
        assert!(worst < 1e-4, "{mode:?}: warm and cold differ by {worst}");
    }
}

#[test]
fn batching_swarms_together_does_not_change_their_actions() {
    let cfg = ModelConfig::cpu();
    let p = policy(&cfg, 4);
    let long = episode(30, 5);
    let short = episode(7, 6);
    let mut alone_long = SwarmState::new(&p, 4);
    let mut alone_short = SwarmState::new(&p, 4);
    let mut both_long = SwarmState::new(&p, 4);
    let mut both_short = SwarmState::new(&p, 4);
    for (i, tick) in long.iter().enumerate() {
        alone_long.observe(tick).unwrap();
        both_long.observe(tick).unwrap();
        let a = p
            .act_batch(&mut [&mut alone_long], ActionMode::Deterministic)
            .unwrap();
        if let Some(s) = short.get(i) {
            alone_short.observe(s).unwrap();
            both_short.observe(s).unwrap();
            let b = p
                .act_batch(&mut [&mut alone_short], ActionMode::Deterministic)
                .unwrap();
            let ab = p
                .act_batch(
                    &mut [&mut both_long, &mut both_short],
                    ActionMode::Deterministic,
                )
                .unwrap();
            assert!(max_diff(&a[0], &ab[0]) < 1e-5);
            assert!(max_diff(&b[0], &ab[1]) < 1e-5);
        } else {
            let ab = p
                .act_batch(&mut [&mut both_long], ActionMode::Deterministic)
                .unwrap();
            assert!(max_diff(&a[0], &ab[0]) < 1e-5);
        }
    }
}

#[test]
fn actions_stay_in_range_and_sampling_is_seeded() {
    let cfg = ModelConfig::cpu();
    let p = policy(&cfg, 9);
    let ticks = episode(5, 1);
    let run = |seed: u64| {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut s = SwarmState::new(&p, 4);
        let mut all = Vec::new();
        for t in &ticks {
            s.observe(t).unwrap();
            all.extend(
                p.act_batch(&mut [&mut s], ActionMode::Sampled(&mut rng))
                    .unwrap()
                    .remove(0),
            );
        }
        all
    };
    let a = run(1);
    assert_eq!(a, run(1));
    assert_ne!(a, run(2));
    assert!(a
        .iter()
        .all(|x| (-1.0..=1.0).contains(&x.thrust) && (-1.0..=1.0).contains(&x.rudder)));
}

#[test]
fn a_new_weight_instance_rebuilds_the_cache_instead_of_mixing_versions() {
    let cfg = ModelConfig::cpu();
    let old = policy(&cfg, 10);
    let new = policy(&cfg, 11);
    let ticks = episode(25, 7);
    let mut s = SwarmState::new(&old, 4);
    let mut fresh = SwarmState::new(&new, 4);
    for t in &ticks[..24] {
        s.observe(t).unwrap();
        fresh.observe(t).unwrap();
        old.act_batch(&mut [&mut s], ActionMode::Deterministic)
            .unwrap();
    }
    s.observe(&ticks[24]).unwrap();
    fresh.observe(&ticks[24]).unwrap();
    let swapped = new
        .act_batch(&mut [&mut s], ActionMode::Deterministic)
        .unwrap();
    let reference = new
        .act_batch(&mut [&mut fresh], ActionMode::Deterministic)
        .unwrap();
    assert!(max_diff(&swapped[0], &reference[0]) < 1e-5);
}
