//! Learned attackers: the attack plan, a typed set of twelve numbers that
//! says how the raid is flown (where the attackers gather, when and from
//! which bearings they strike, how many go in first as decoys, how they
//! dodge), and the bundled population of plans that `trainer
//! train-attackers` learned against escorts (the paper's learning opponents,
//! the curriculum's middle stage).
//!
//! A plan is pure data; [`crate::opponents::PlannedAttack`] flies it. Its
//! twelve numbers are what the trainer searches (the cross-entropy method on
//! the attackers' win rate, roles swapped from `trainer tune-doctrine`), so
//! each has bounds ([`AttackPlan::BOUNDS`]) and the search moves inside
//! them. A learned attacker is one JSON file in `attackers/` beside this
//! crate (the trainer's output: the plan, the escort it was trained against,
//! the search's course and its evaluation); the files are compiled in, so
//! `--opponent learned` means the same attackers in every binary.

use std::f32::consts::PI;
use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

/// How a learned raid is flown. The attackers split into a decoy group (the
/// first [`AttackPlan::decoy_count`] of them) and a main group; each group
/// gathers on a ring around the HVU, spread over its own bearing, and strikes
/// at its own time; an attacker that meets an escort while gathering strikes
/// at once. Bearings are relative to the HVU's heading when the raid starts,
/// mirrored to either side at random per episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AttackPlan {
    /// When the main group leaves the ring and strikes, s after the start.
    pub hold_s: f32,
    /// Radius of the gathering ring around the HVU, m.
    pub ring_m: f32,
    /// Bearing of the main group's station from the HVU, relative to its
    /// heading at the start (0 = ahead), rad.
    pub axis_rad: f32,
    /// Angular spread of a group's attackers over its bearing, rad.
    pub spread_rad: f32,
    /// Share of the attackers (of all but one) sent as decoys, 0..1.
    pub decoys: f32,
    /// The decoys' bearing relative to the main group's, rad.
    pub decoy_axis_rad: f32,
    /// When the decoys strike, as a share of `hold_s` (0 = at once).
    pub decoy_lead: f32,
    /// An attacker gathering with an escort closer than this strikes at
    /// once, m (0 = never).
    pub commit_range_m: f32,
    /// Escorts closer than this push the attacker's heading away, m.
    pub dodge_radius_m: f32,
    /// How hard they push (0 = no dodging).
    pub dodge_weight: f32,
    /// Amplitude of the heading jink once escorts are within 800 m, rad.
    pub jink_rad: f32,
    /// Stand-off range of the attack orbit, as a share of weapon range.
    pub standoff: f32,
}

/// One learned attacker of the bundled population.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearnedAttacker {
    /// Its `--opponent` name.
    pub name: &'static str,
    /// The plan it flies.
    pub plan: AttackPlan,
}

/// The part of an attacker file the simulator reads (the trainer's file
/// carries more: how the plan was found and how it plays).
#[derive(Deserialize)]
struct AttackerFile {
    plan: AttackPlan,
}

/// The bundled attacker files, by `--opponent` name (each trained by
/// `trainer train-attackers` against the escort its name gives; the
/// `decoy` one searched from a decoy raid, the others from the plain charge).
const BUNDLED: [(&str, &str); 4] = [
    (
        "learned-vs-scripted",
        include_str!("../attackers/learned-vs-scripted.json"),
    ),
    (
        "learned-decoy-vs-scripted",
        include_str!("../attackers/learned-decoy-vs-scripted.json"),
    ),
    (
        "learned-vs-tuned",
        include_str!("../attackers/learned-vs-tuned.json"),
    ),
    (
        "learned-vs-policy",
        include_str!("../attackers/learned-vs-policy.json"),
    ),
];

impl AttackPlan {
    /// Parameter names, in [`AttackPlan::to_array`] order.
    pub const NAMES: [&'static str; 12] = [
        "hold_s",
        "ring_m",
        "axis_rad",
        "spread_rad",
        "decoys",
        "decoy_axis_rad",
        "decoy_lead",
        "commit_range_m",
        "dodge_radius_m",
        "dodge_weight",
        "jink_rad",
        "standoff",
    ];

    /// Lower and upper bound of each parameter, in [`AttackPlan::to_array`] order.
    pub const BOUNDS: [(f32, f32); 12] = [
        (0.0, 150.0),
        (1_000.0, 3_500.0),
        (-PI, PI),
        (0.0, PI),
        (0.0, 1.0),
        (-PI, PI),
        (0.0, 1.0),
        (0.0, 1_500.0),
        (0.0, 700.0),
        (0.0, 3.0),
        (0.0, 0.8),
        (0.3, 0.95),
    ];

    /// The plan as numbers.
    pub fn to_array(&self) -> [f32; 12] {
        [
            self.hold_s,
            self.ring_m,
            self.axis_rad,
            self.spread_rad,
            self.decoys,
            self.decoy_axis_rad,
            self.decoy_lead,
            self.commit_range_m,
            self.dodge_radius_m,
            self.dodge_weight,
            self.jink_rad,
            self.standoff,
        ]
    }

    /// The plan of `v` (in [`AttackPlan::to_array`] order), clamped into bounds.
    pub fn from_array(v: [f32; 12]) -> AttackPlan {
        let v: [f32; 12] =
            std::array::from_fn(|i| v[i].clamp(Self::BOUNDS[i].0, Self::BOUNDS[i].1));
        AttackPlan {
            hold_s: v[0],
            ring_m: v[1],
            axis_rad: v[2],
            spread_rad: v[3],
            decoys: v[4],
            decoy_axis_rad: v[5],
            decoy_lead: v[6],
            commit_range_m: v[7],
            dodge_radius_m: v[8],
            dodge_weight: v[9],
            jink_rad: v[10],
            standoff: v[11],
        }
    }

    /// Every parameter finite and inside its bounds.
    pub fn validate(&self) -> Result<(), String> {
        for ((name, v), (lo, hi)) in Self::NAMES.iter().zip(self.to_array()).zip(Self::BOUNDS) {
            if !v.is_finite() || v < lo || v > hi {
                return Err(format!("attack plan {name} = {v} is outside [{lo}, {hi}]"));
            }
        }
        Ok(())
    }

    /// How many of `attackers` are decoys: `decoys` of all but one, rounded,
    /// so the main group is never empty.
    pub fn decoy_count(&self, attackers: usize) -> usize {
        let spare = attackers.saturating_sub(1);
        ((self.decoys * spare as f32).round() as usize).min(spare)
    }

    /// Reads a plan from an attacker file's JSON (the trainer's output).
    pub fn from_attacker_file(json: &str) -> Result<AttackPlan, String> {
        let file: AttackerFile =
            serde_json::from_str(json).map_err(|e| format!("not an attacker file: {e}"))?;
        file.plan.validate()?;
        Ok(file.plan)
    }
}

impl Default for AttackPlan {
    /// A plain charge: no gathering, no decoys, no dodging, the rule tactics'
    /// stand-off. The search starts here.
    fn default() -> Self {
        AttackPlan {
            hold_s: 0.0,
            ring_m: 2_000.0,
            axis_rad: 0.0,
            spread_rad: 1.5,
            decoys: 0.0,
            decoy_axis_rad: 0.0,
            decoy_lead: 0.0,
            commit_range_m: 0.0,
            dodge_radius_m: 0.0,
            dodge_weight: 0.0,
            jink_rad: 0.0,
            standoff: 0.6,
        }
    }
}

/// The bundled learned attackers, in a fixed order (parsed once; a file that
/// does not parse is left out, and the crate's test fails on it).
pub fn learned() -> &'static [LearnedAttacker] {
    static POPULATION: OnceLock<Vec<LearnedAttacker>> = OnceLock::new();
    POPULATION.get_or_init(|| {
        BUNDLED
            .iter()
            .filter_map(|(name, json)| {
                AttackPlan::from_attacker_file(json)
                    .ok()
                    .map(|plan| LearnedAttacker { name, plan })
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bundled_attacker_parses_and_is_in_bounds() {
        for (name, json) in BUNDLED {
            let plan =
                AttackPlan::from_attacker_file(json).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(plan, AttackPlan::from_array(plan.to_array()), "{name}");
        }
        assert_eq!(learned().len(), BUNDLED.len());
    }

    #[test]
    fn arrays_round_trip_and_clamp() {
        let p = AttackPlan::default();
        assert_eq!(AttackPlan::from_array(p.to_array()), p);
        let wild = AttackPlan::from_array([1e9; 12]);
        assert!(wild.validate().is_ok());
        assert_eq!(wild.hold_s, 150.0);
        let mut bad = p;
        bad.ring_m = f32::NAN;
        assert!(bad.validate().unwrap_err().contains("ring_m"));
    }

    #[test]
    fn the_main_group_is_never_empty() {
        let mut p = AttackPlan {
            decoys: 1.0,
            ..AttackPlan::default()
        };
        assert_eq!(p.decoy_count(3), 2);
        assert_eq!(p.decoy_count(1), 0);
        p.decoys = 0.4;
        assert_eq!(p.decoy_count(3), 1);
        assert_eq!(p.decoy_count(0), 0);
    }
}
