//! The plans on the table at a decision as the trainer uses them, shared
//! by `trainer plan-eval` (`planner`) and the learned plan selector
//! (`selector`). The candidate kinds ([`Candidate`]), the concrete options
//! of a tick ([`options`], the doctrine's own first) and the rule for
//! leaving the doctrine's own ([`pick_over_doctrine`]) are the simulator's
//! planner's (`sim::planner`, which the fleet controller runs on board
//! too); here: `--candidates` parsed ([`parse_candidates`]), the features
//! an option shows to the escorts' observation ([`features`]) and a
//! planner decision as a training example ([`Label`], [`read_labels`]).

use std::path::Path;

use anyhow::{bail, ensure};
use domain::tactics::{Doctrine, Intent, Role};
use domain::SwarmTick;
use serde::{Deserialize, Serialize};
pub use sim::planner::{engaged, options, pick_over_doctrine, Candidate, PlanOption};

/// Parses `--candidates`: `all`, or comma-separated names.
pub fn parse_candidates(s: &str) -> anyhow::Result<Vec<Candidate>> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if part == "all" {
            out.extend(Candidate::ALL);
            continue;
        }
        match Candidate::named(part) {
            Some(c) => out.push(c),
            None => bail!(
                "unknown candidate {part:?}: expected all or some of {}",
                Candidate::ALL.map(Candidate::name).join(", ")
            ),
        }
    }
    ensure!(
        !out.is_empty(),
        "no candidates: give at least one of {} (or all)",
        Candidate::ALL.map(Candidate::name).join(", ")
    );
    out.dedup();
    Ok(out)
}

/// One decision the planner made, as the plan selector learns from it:
/// each option's features (what the escorts' observation shows, no hidden
/// state) and its mean rollout score over the decision's shared futures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Label {
    /// The episode's seed.
    pub seed: u64,
    /// The decision's tick.
    pub tick: u64,
    /// Each option's kind (`None`: the doctrine's own, always first).
    pub kinds: Vec<Option<Candidate>>,
    /// Each option's features, [`features`].
    pub features: Vec<Vec<f32>>,
    /// Each option's mean score over the futures.
    pub means: Vec<f64>,
}

/// Reads the decisions of a labels file written by `trainer plan-eval --labels`.
pub fn read_labels(path: &Path) -> anyhow::Result<Vec<Label>> {
    crate::jsonl::read(path, "a planner decision")
}

/// Threats described per option, closest to the HVU first (4v4's four).
const SLOTS: usize = 4;
/// Features per threat slot.
const PER_SLOT: usize = 11;
/// Option kinds: the doctrine's own, then [`Candidate::ALL`].
const KINDS: usize = 1 + Candidate::ALL.len();
/// Features of the tick, the same for every option.
const CONTEXT: usize = 5;
/// Features of the option as a whole.
const PER_OPTION: usize = KINDS + 3;
/// Features per option.
pub const FEATURES: usize = CONTEXT + PER_OPTION + SLOTS * PER_SLOT;

fn kind_index(kind: Option<Candidate>) -> usize {
    match kind {
        None => 0,
        Some(k) => 1 + Candidate::ALL.iter().position(|c| *c == k).unwrap_or(0),
    }
}

/// The features of `option` at `obs`, beside the doctrine's own picture
/// `current`: everything from the observation the service receives.
pub fn features(
    obs: &SwarmTick,
    doctrine: &Doctrine,
    current: &[Intent],
    option: &PlanOption,
) -> Vec<f32> {
    let hvu = obs.hvu.position;
    let mut threats: Vec<&domain::AttackerKinematics> = obs
        .attackers
        .iter()
        .filter(|a| a.position.sub(hvu).norm() <= doctrine.engage_radius_m)
        .collect();
    threats.sort_by(|x, y| {
        x.position
            .sub(hvu)
            .norm()
            .total_cmp(&y.position.sub(hvu).norm())
            .then(x.track_id.cmp(&y.track_id))
    });
    let mut f = Vec::with_capacity(FEATURES);
    // The tick.
    f.push(threats.len() as f32 / 4.0);
    f.push(obs.attackers.len() as f32 / 4.0);
    f.push(obs.escorts.len() as f32 / 4.0);
    f.push((obs.hvu.damage / 100.0).min(2.0));
    f.push((obs.sim_time as f32 / 300.0).min(2.0));
    // The option.
    let mut kind = [0.0f32; KINDS];
    kind[kind_index(option.kind)] = 1.0;
    f.extend(kind);
    let screens = option
        .picture
        .iter()
        .filter(|i| i.role == Role::Screen)
        .count();
    let changed = option
        .picture
        .iter()
        .zip(current)
        .filter(|(a, b)| a.role != b.role || a.track_id != b.track_id)
        .count();
    let pursuit: f32 = option
        .picture
        .iter()
        .zip(&obs.escorts)
        .filter(|(i, _)| i.role != Role::Screen)
        .map(|(i, e)| e.nav.position.sub(i.point).norm())
        .sum();
    f.push(screens as f32 / 4.0);
    f.push(changed as f32 / 4.0);
    f.push(pursuit / 4000.0);
    // Each threat, and who the option sends after it.
    let heading = obs.hvu.heading;
    for r in 0..SLOTS {
        let Some(t) = threats.get(r) else {
            f.extend([0.0; PER_SLOT]);
            continue;
        };
        let rel = t.position.sub(hvu);
        let d = rel.norm();
        let toward = if d > 1e-3 {
            -(t.velocity.x * rel.x + t.velocity.y * rel.y) / d
        } else {
            0.0
        };
        let b = rel.y.atan2(rel.x) - heading;
        let on = |picture: &[Intent], role: Role| {
            picture
                .iter()
                .filter(|i| i.role == role && i.track_id == t.track_id)
                .count() as f32
        };
        let dists: Vec<f32> = option
            .picture
            .iter()
            .zip(&obs.escorts)
            .filter(|(i, _)| i.role != Role::Screen && i.track_id == t.track_id)
            .map(|(_, e)| e.nav.position.sub(t.position).norm())
            .collect();
        let nearest_any = obs
            .escorts
            .iter()
            .map(|e| e.nav.position.sub(t.position).norm())
            .fold(f32::INFINITY, f32::min);
        f.extend([
            1.0,
            d / 1000.0,
            toward / 10.0,
            b.cos(),
            b.sin(),
            on(&option.picture, Role::Primary),
            on(&option.picture, Role::Second),
            dists
                .iter()
                .copied()
                .fold(f32::INFINITY, f32::min)
                .min(5000.0)
                / 1000.0
                * f32::from(u8::from(!dists.is_empty())),
            dists.iter().copied().fold(0.0, f32::max) / 1000.0,
            on(current, Role::Primary) + on(current, Role::Second),
            nearest_any.min(5000.0) / 1000.0,
        ]);
    }
    debug_assert_eq!(f.len(), FEATURES);
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidate_lists_parse_and_refuse_unknown_names() {
        assert_eq!(parse_candidates("all").unwrap().len(), 7);
        assert_eq!(
            parse_candidates("swap, second-rank1").unwrap(),
            vec![Candidate::Swaps, Candidate::SecondOn(1)]
        );
        let e = parse_candidates("hold,flank").unwrap_err().to_string();
        assert!(e.contains("unknown candidate \"flank\""), "{e}");
        let e = parse_candidates(" , ").unwrap_err().to_string();
        assert!(e.contains("no candidates"), "{e}");
    }
}
