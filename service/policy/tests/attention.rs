//! The attention the act step records ([`policy::attention`]) equals the
//! candle reference recomputed from the raw history
//! ([`Policy::attention_reference`]) to 1e-5 at every tick of an episode,
//! for the swarms that ask and only for them; its weights sum to 1 where
//! they should; asking changes no action; every ablation records what it
//! computes.

mod common;

use common::{episode, max_diff, policy};
use domain::{AttentionRequest, EntityKind};
use policy::attention::AttentionWeights;
use policy::state::{ActionMode, SwarmState};
use policy::{Ablation, ModelConfig, Policy};

const TOLERANCE: f32 = 1e-5;

fn worst(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The largest difference between two escorts' attention.
fn diff(a: &AttentionWeights, b: &AttentionWeights) -> f32 {
    let mut d = worst(&a.modalities, &b.modalities);
    for set in EntityKind::ALL {
        d = d.max(worst(a.entity(set), b.entity(set)));
    }
    assert_eq!(a.temporal.len(), b.temporal.len());
    for (x, y) in a.temporal.iter().zip(&b.temporal) {
        d = d.max(worst(x, y));
    }
    d
}

/// Every distribution sums to 1 (a set's only when it has elements), and
/// the temporal attention spans the window the tick sees.
fn assert_distributions(a: &AttentionWeights, window: usize, heads: usize) {
    let sum = |w: &[f32]| w.iter().sum::<f32>();
    assert!((sum(&a.modalities) - 1.0).abs() < 1e-5, "{a:?}");
    for set in EntityKind::ALL {
        let w = a.entity(set);
        if !w.is_empty() {
            assert!((sum(w) - 1.0).abs() < 1e-5, "{}: {w:?}", set.name());
            assert!(w.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }
    if heads > 0 {
        assert_eq!(a.temporal.len(), heads);
    }
    for head in &a.temporal {
        assert_eq!(head.len(), window);
        assert!((sum(head) - 1.0).abs() < 1e-5, "{head:?}");
    }
    if let Some(first) = a.temporal.first() {
        assert!((sum(&a.temporal_mean()) - 1.0).abs() < 1e-5);
        assert_eq!(a.temporal_mean().len(), first.len());
    }
}

/// Two swarms acting together, only the first asking, tick by tick past
/// the history's capacity: the packed recording against the reference.
/// Returns the worst difference.
fn compare(p: &Policy, ticks: usize) -> f32 {
    let (asking_ticks, quiet_ticks) = (episode(ticks, 31), episode(ticks, 32));
    let mut asking = SwarmState::new(p, 4);
    let mut quiet = SwarmState::new(p, 4);
    // The same two swarms acting together without asking.
    let (mut plain, mut plain_quiet) = (SwarmState::new(p, 4), SwarmState::new(p, 4));
    let cfg = p.config();
    let heads = if cfg.ablation.no_temporal {
        0
    } else {
        cfg.actor.heads
    };
    let mut worst_seen = 0f32;
    for (i, (a, q)) in asking_ticks.iter().zip(&quiet_ticks).enumerate() {
        asking.observe(a).unwrap();
        quiet.observe(q).unwrap();
        plain.observe(a).unwrap();
        plain_quiet.observe(q).unwrap();
        let (actions, attention) = p
            .act_batch_attending(
                &mut [&mut asking, &mut quiet],
                ActionMode::Deterministic,
                &[true, false],
            )
            .unwrap();
        assert!(
            attention[1].is_none(),
            "the swarm that did not ask got attention"
        );
        let recorded = attention[0].as_ref().expect("the asking swarm's attention");
        // Asking changes no action.
        let unasked = p
            .act_batch(
                &mut [&mut plain, &mut plain_quiet],
                ActionMode::Deterministic,
            )
            .unwrap();
        for (a, b) in actions.iter().zip(&unasked) {
            assert_eq!(max_diff(a, b), 0.0, "tick {i}");
        }
        let reference = p.attention_reference(&asking).unwrap();
        assert_eq!(recorded.len(), 4);
        let window = if heads == 0 {
            0
        } else {
            (i + 1).min(cfg.actor.window)
        };
        for (r, e) in recorded.iter().zip(&reference) {
            assert_distributions(r, window, heads);
            worst_seen = worst_seen.max(diff(r, e));
        }
        // Each set's weights line up with the observation's elements, and
        // the summary names the most weighted of them by id.
        let tick = &asking_ticks[i];
        let request = AttentionRequest {
            top_entities: 2,
            per_head: true,
        };
        for (r, escort) in recorded.iter().zip(&tick.escorts) {
            let summary = r.summary(escort, &tick.attackers, &request);
            assert_eq!(summary.escort_id, escort.escort_id);
            assert_eq!(summary.temporal, r.temporal_mean());
            assert_eq!(summary.temporal_heads, r.temporal);
            for kind in EntityKind::ALL {
                let named: Vec<_> = summary.entities.iter().filter(|e| e.kind == kind).collect();
                let weights = r.entity(kind);
                assert_eq!(named.len(), weights.len().min(2));
                assert!(named.windows(2).all(|w| w[0].weight >= w[1].weight));
                if let Some(top) = named.first() {
                    let max = weights.iter().copied().fold(f32::MIN, f32::max);
                    assert_eq!(top.weight, max);
                }
            }
            for e in summary
                .entities
                .iter()
                .filter(|e| e.kind == EntityKind::Radar)
            {
                assert!(escort.radar_tracks.iter().any(|t| t.track_id == e.id));
            }
            for e in summary
                .entities
                .iter()
                .filter(|e| e.kind == EntityKind::Threat)
            {
                assert!(tick.attackers.iter().any(|t| t.track_id == e.id));
            }
            assert_eq!(r.entity(EntityKind::Radar).len(), escort.radar_tracks.len());
            assert_eq!(
                r.entity(EntityKind::Optical).len(),
                escort.optical_detections.len()
            );
            assert_eq!(
                r.entity(EntityKind::Friendly).len(),
                escort.friendlies.len()
            );
            assert_eq!(r.entity(EntityKind::Threat).len(), tick.attackers.len());
        }
    }
    worst_seen
}

#[test]
fn the_recorded_attention_equals_the_candle_reference_at_every_tick() {
    for (cfg, seed) in [(ModelConfig::cpu(), 1), (ModelConfig::paper(), 2)] {
        let p = policy(&cfg, seed);
        let ticks = p.history_needed() + 10;
        let w = compare(&p, ticks);
        assert!(
            w < TOLERANCE,
            "{}: recorded differs from the reference by {w}",
            cfg.name
        );
    }
}

#[test]
fn each_ablation_records_what_it_computes() {
    for ablation in policy::Part::ALL.map(|part| Ablation::default().without(part)) {
        let mut cfg = ModelConfig::cpu();
        cfg.ablation = ablation;
        let p = policy(&cfg, 3);
        let w = compare(&p, 30);
        assert!(w < TOLERANCE, "{ablation:?}: {w}");
    }
    // Mean pooling weighs a set's elements alike; concatenated modalities alike.
    let mut cfg = ModelConfig::cpu();
    cfg.ablation = Ablation::default()
        .without(policy::Part::EntityAttention)
        .without(policy::Part::Fusion);
    let p = policy(&cfg, 3);
    let mut state = SwarmState::new(&p, 4);
    let tick = &episode(3, 31)[2];
    state.observe(tick).unwrap();
    let (_, attention) = p
        .act_batch_attending(&mut [&mut state], ActionMode::Deterministic, &[true])
        .unwrap();
    for a in attention[0].as_ref().unwrap() {
        assert!(
            a.modalities.iter().all(|m| (m - 1.0 / 6.0).abs() < 1e-6),
            "{a:?}"
        );
        let radar = a.entity(EntityKind::Radar);
        assert!(radar
            .iter()
            .all(|w| (w - 1.0 / radar.len() as f32).abs() < 1e-6));
    }
}

#[test]
fn the_candle_path_answers_with_the_reference_and_the_bundled_checkpoint_agrees() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../checkpoints/default");
    let ck = policy::checkpoint::load(&dir, &candle_core::Device::Cpu).unwrap();
    let p = ck.policy;
    let w = compare(&p, p.history_needed() + 5);
    assert!(w < TOLERANCE, "bundled: {w}");
    // The candle path (no packed weights) answers with the reference itself.
    let candle = p.clone().unpacked();
    let mut state = SwarmState::new(&candle, 4);
    for tick in episode(12, 33) {
        state.observe(&tick).unwrap();
        let (_, attention) = candle
            .act_batch_attending(&mut [&mut state], ActionMode::Deterministic, &[true])
            .unwrap();
        assert_eq!(
            attention[0].as_ref().unwrap(),
            &candle.attention_reference(&state).unwrap()
        );
    }
    // A request list that does not match the batch is refused.
    let err = candle
        .act_batch_attending(&mut [&mut state], ActionMode::Deterministic, &[])
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("0 attention requests for 1 swarms"),
        "{err}"
    );
}
