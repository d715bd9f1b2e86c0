//! The plans on the table at a decision, shared by the rollout planner
//! (`planner`) and the learned plan selector (`selector`): the candidate
//! kinds ([`Candidate`]), the concrete options of a tick ([`options`], the
//! doctrine's own first), the features an option shows to the escorts'
//! observation ([`features`]), the rule for leaving the doctrine's own
//! ([`pick_over_doctrine`]) and a planner decision as a training example
//! ([`Label`], [`read_labels`]).

use std::path::Path;

use anyhow::{bail, ensure};
use domain::tactics::{tasks_of, Doctrine, Intent, Role, Task, Tasking};
use domain::SwarmTick;
use serde::{Deserialize, Serialize};
use sim::ScriptedEscort;

/// A kind of plan the planner may put against the doctrine's own tasking.
/// At a decision each kind gives zero or more concrete taskings for the
/// tick's threats (a second on rank 2 needs three threats).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Candidate {
    /// Freeze the doctrine's current tasks for the period (no reassignment
    /// as the threats move).
    Hold,
    /// The second escort of the double team on the threat of this rank
    /// (1 or 2) instead of rank 0.
    SecondOn(usize),
    /// No double team: the free escort screens.
    NoSecond,
    /// Two double teams on ranks 0 and 1, the farther threats left to the
    /// screen (needs three threats).
    TwoTeams,
    /// Primaries on all but the farthest threat, seconds in rank order with
    /// the escort that frees (needs two threats).
    DropFarthest,
    /// Every swap of two primaries' threats, each held for the period.
    Swaps,
}

impl Candidate {
    /// Every kind, in the order `all` means.
    pub const ALL: [Candidate; 7] = [
        Candidate::Hold,
        Candidate::SecondOn(1),
        Candidate::SecondOn(2),
        Candidate::NoSecond,
        Candidate::TwoTeams,
        Candidate::DropFarthest,
        Candidate::Swaps,
    ];

    /// Its name on the command line and in results.
    pub fn name(self) -> String {
        match self {
            Candidate::Hold => "hold".into(),
            Candidate::SecondOn(r) => format!("second-rank{r}"),
            Candidate::NoSecond => "no-second".into(),
            Candidate::TwoTeams => "two-teams".into(),
            Candidate::DropFarthest => "drop-farthest".into(),
            Candidate::Swaps => "swap".into(),
        }
    }

    /// Parses `--candidates`: `all`, or comma-separated names.
    pub fn parse_list(s: &str) -> anyhow::Result<Vec<Candidate>> {
        let mut out = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            if part == "all" {
                out.extend(Candidate::ALL);
                continue;
            }
            match Candidate::ALL.iter().find(|c| c.name() == part) {
                Some(c) => out.push(*c),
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

    /// The concrete taskings of this kind for a tick with `threats` engaged
    /// threats, whose doctrine tasks are `current`.
    fn taskings(self, current: &[Task], threats: usize) -> Vec<Tasking> {
        match self {
            Candidate::Hold if !current.is_empty() => vec![Tasking::Held(current.to_vec())],
            Candidate::Hold => vec![],
            Candidate::SecondOn(r) if r < threats => vec![Tasking::Ranks {
                engage: threats,
                seconds: vec![r],
            }],
            Candidate::SecondOn(_) => vec![],
            Candidate::NoSecond => vec![Tasking::Ranks {
                engage: threats,
                seconds: vec![],
            }],
            Candidate::TwoTeams if threats >= 3 => vec![Tasking::Ranks {
                engage: 2,
                seconds: vec![0, 1],
            }],
            Candidate::TwoTeams => vec![],
            Candidate::DropFarthest if threats >= 2 => vec![Tasking::Ranks {
                engage: threats - 1,
                seconds: (0..threats - 1).collect(),
            }],
            Candidate::DropFarthest => vec![],
            Candidate::Swaps => {
                let primaries: Vec<usize> =
                    (0..current.len()).filter(|&i| !current[i].second).collect();
                let mut out = Vec::new();
                for (a, &i) in primaries.iter().enumerate() {
                    for &j in &primaries[a + 1..] {
                        let mut swapped = current.to_vec();
                        swapped[i].track_id = current[j].track_id;
                        swapped[j].track_id = current[i].track_id;
                        out.push(Tasking::Held(swapped));
                    }
                }
                out
            }
        }
    }
}

/// The engaged threats of a tick: tracks within the doctrine's engage radius.
pub fn engaged(obs: &domain::SwarmTick, doctrine: &Doctrine) -> usize {
    obs.attackers
        .iter()
        .filter(|a| a.position.sub(obs.hvu.position).norm() <= doctrine.engage_radius_m)
        .count()
}

/// Tasks sorted, so two taskings are compared by what they do at a tick.
fn sorted(mut v: Vec<Task>) -> Vec<Task> {
    v.sort_by_key(|k| (k.escort_id, k.track_id, k.second));
    v
}

/// The plans on the table at a tick: the doctrine's own first, then each
/// candidate kind's taskings, a tasking that does the same as an earlier
/// one at this tick dropped (a Hold does the doctrine's tasks now by
/// construction, and differs only later). Each comes with the picture it
/// gives now. Empty when no threat is engaged.
pub fn options(
    obs: &domain::SwarmTick,
    escort: &ScriptedEscort,
    candidates: &[Candidate],
) -> Vec<PlanOption> {
    let doctrine = escort.doctrine();
    let threats = engaged(obs, doctrine);
    if threats == 0 {
        return Vec::new();
    }
    let picture = escort.controller().preview(obs, &Tasking::Doctrine);
    let current = sorted(tasks_of(obs, &picture));
    let mut out = vec![PlanOption {
        tasking: Tasking::Doctrine,
        kind: None,
        picture,
    }];
    let mut seen = vec![current.clone()];
    for &kind in candidates {
        for t in kind.taskings(&current, threats) {
            let picture = escort.controller().preview(obs, &t);
            if kind != Candidate::Hold {
                let now = sorted(tasks_of(obs, &picture));
                if seen.contains(&now) {
                    continue;
                }
                seen.push(now);
            }
            out.push(PlanOption {
                tasking: t,
                kind: Some(kind),
                picture,
            });
        }
    }
    out
}

/// One plan on the table at a decision.
#[derive(Debug, Clone)]
pub struct PlanOption {
    /// How it tasks the escorts.
    pub tasking: Tasking,
    /// Its kind (`None`: the doctrine's own).
    pub kind: Option<Candidate>,
    /// The picture it gives at the decision's tick.
    pub picture: Vec<domain::tactics::Intent>,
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

/// The option to take given each option's value (the doctrine's own
/// first): the best of the others (ties to the earlier) when it beats the
/// doctrine's by more than `margin`, else the doctrine's.
pub fn pick_over_doctrine(values: &[f64], margin: f64) -> usize {
    let best = values
        .iter()
        .copied()
        .enumerate()
        .skip(1)
        .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)));
    match best {
        Some((i, v)) if v - values[0] > margin => i,
        _ => 0,
    }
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
        assert_eq!(Candidate::parse_list("all").unwrap().len(), 7);
        assert_eq!(
            Candidate::parse_list("swap, second-rank1").unwrap(),
            vec![Candidate::Swaps, Candidate::SecondOn(1)]
        );
        let e = Candidate::parse_list("hold,flank").unwrap_err().to_string();
        assert!(e.contains("unknown candidate \"flank\""), "{e}");
        let e = Candidate::parse_list(" , ").unwrap_err().to_string();
        assert!(e.contains("no candidates"), "{e}");
    }

    #[test]
    fn swaps_exchange_two_primaries_and_keep_the_second() {
        let t = |e, k, s| Task {
            escort_id: e,
            track_id: k,
            second: s,
        };
        let current = vec![
            t(1, 11, false),
            t(2, 12, false),
            t(3, 13, false),
            t(4, 11, true),
        ];
        let swaps = Candidate::Swaps.taskings(&current, 3);
        assert_eq!(swaps.len(), 3);
        assert_eq!(
            swaps[0],
            Tasking::Held(vec![
                t(1, 12, false),
                t(2, 11, false),
                t(3, 13, false),
                t(4, 11, true)
            ])
        );
        assert!(Candidate::TwoTeams.taskings(&current, 2).is_empty());
        assert!(Candidate::SecondOn(2).taskings(&current, 2).is_empty());
    }
}
