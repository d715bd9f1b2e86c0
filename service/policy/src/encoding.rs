//! The one observation-to-feature encoding, used by the service for inference
//! and by the trainer for learning: a [`domain::SwarmTick`] becomes per-escort
//! modality features (ego, radar, optical, friendly) and one swarm-level
//! adversary token set, then padded batches with masks.
//!
//! Escort features are egocentric: world vectors are rotated into the
//! escort's heading frame, so the policy is invariant to the world's
//! orientation. Adversary features are in the HVU's frame. Every feature is
//! scaled to order one (km, tens of m/s) here; standardizing with the
//! checkpoint's [`Normalization`] statistics happens when a batch is built,
//! so a swarm's stored history stays valid across weight versions.

use candle_core::{Device, Tensor};
use domain::{AttackerKinematics, ContactKind, EscortObservation, HvuState, SwarmTick, Vec2};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Features of the ego modality: own state and the HVU relative to it.
pub const EGO_FEATURES: usize = 11;
/// Features of one radar track.
pub const RADAR_FEATURES: usize = 7;
/// Features of one optical detection.
pub const OPTICAL_FEATURES: usize = 10;
/// Features of one friendly escort.
pub const FRIENDLY_FEATURES: usize = 5;
/// Features of one attacker in the adversary history.
pub const ADVERSARY_FEATURES: usize = 7;

const KM: f32 = 1.0 / 1000.0;
const SPEED: f32 = 1.0 / 10.0;
const WORLD: f32 = 1.0 / 5000.0;

/// Mean and standard deviation of one modality's features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureStats {
    /// Per-feature mean.
    pub mean: Vec<f32>,
    /// Per-feature standard deviation (> 0).
    pub std: Vec<f32>,
}

impl FeatureStats {
    /// Zero mean, unit deviation for `n` features.
    pub fn identity(n: usize) -> Self {
        Self {
            mean: vec![0.0; n],
            std: vec![1.0; n],
        }
    }

    fn check(&self, what: &str, n: usize) -> Result<()> {
        if self.mean.len() != n || self.std.len() != n {
            return Err(Error::Config(format!(
                "normalization of {what} has {} means and {} deviations, expected {n}",
                self.mean.len(),
                self.std.len()
            )));
        }
        if self.mean.iter().chain(&self.std).any(|v| !v.is_finite())
            || self.std.iter().any(|s| *s <= 0.0)
        {
            return Err(Error::Config(format!(
                "normalization of {what} must be finite with positive deviations"
            )));
        }
        Ok(())
    }

    fn apply(&self, f: &mut [f32]) {
        for ((v, m), s) in f.iter_mut().zip(&self.mean).zip(&self.std) {
            *v = (*v - m) / s;
        }
    }
}

/// Observation normalization statistics, stored in the checkpoint manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// Ego features.
    pub ego: FeatureStats,
    /// Radar track features.
    pub radar: FeatureStats,
    /// Optical detection features.
    pub optical: FeatureStats,
    /// Friendly features.
    pub friendly: FeatureStats,
    /// Adversary features; also the reference for the anomaly flag.
    pub adversary: FeatureStats,
}

impl Default for Normalization {
    fn default() -> Self {
        Self {
            ego: FeatureStats::identity(EGO_FEATURES),
            radar: FeatureStats::identity(RADAR_FEATURES),
            optical: FeatureStats::identity(OPTICAL_FEATURES),
            friendly: FeatureStats::identity(FRIENDLY_FEATURES),
            adversary: FeatureStats::identity(ADVERSARY_FEATURES),
        }
    }
}

impl Normalization {
    /// Checks lengths and values.
    pub fn validate(&self) -> Result<()> {
        self.ego.check("ego", EGO_FEATURES)?;
        self.radar.check("radar", RADAR_FEATURES)?;
        self.optical.check("optical", OPTICAL_FEATURES)?;
        self.friendly.check("friendly", FRIENDLY_FEATURES)?;
        self.adversary.check("adversary", ADVERSARY_FEATURES)
    }
}

/// One escort's features for one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct EscortFeatures {
    /// Own state and the HVU relative to it.
    pub ego: [f32; EGO_FEATURES],
    /// One row per radar track.
    pub radar: Vec<[f32; RADAR_FEATURES]>,
    /// One row per optical detection.
    pub optical: Vec<[f32; OPTICAL_FEATURES]>,
    /// One row per friendly escort.
    pub friendly: Vec<[f32; FRIENDLY_FEATURES]>,
}

/// One swarm's features for one tick: escorts in request order, plus the
/// adversary token set for the opponent encoder.
#[derive(Debug, Clone, PartialEq)]
pub struct TickFeatures {
    /// Per escort, in the order of the tick's escorts.
    pub escorts: Vec<EscortFeatures>,
    /// One row per observed attacker.
    pub adversary: Vec<[f32; ADVERSARY_FEATURES]>,
}

/// Rotates a world vector into the frame whose x axis points along `heading`.
fn rotate(v: Vec2, heading: f32) -> Vec2 {
    let (s, c) = heading.sin_cos();
    Vec2::new(c * v.x + s * v.y, -s * v.x + c * v.y)
}

fn encode_escort(e: &EscortObservation, hvu: &HvuState) -> EscortFeatures {
    let own = e.nav.position;
    let own_vel = e.nav.velocity();
    let h = e.nav.heading;
    let hvu_rel = rotate(hvu.position.sub(own), h);
    let hvu_vel = rotate(hvu.velocity().sub(own_vel), h);
    let (rel_s, rel_c) = (hvu.heading - h).sin_cos();
    let ego = [
        e.nav.speed * SPEED,
        hvu_rel.x * KM,
        hvu_rel.y * KM,
        hvu_rel.norm() * KM,
        hvu_vel.x * SPEED,
        hvu_vel.y * SPEED,
        rel_s,
        rel_c,
        hvu.damage / 100.0,
        own.x * WORLD,
        own.y * WORLD,
    ];

    let radar = e
        .radar_tracks
        .iter()
        .map(|t| {
            let rel = rotate(t.position.sub(own), h);
            let vel = rotate(t.velocity.sub(own_vel), h);
            let from_hvu = rotate(t.position.sub(hvu.position), h);
            [
                rel.x * KM,
                rel.y * KM,
                vel.x * SPEED,
                vel.y * SPEED,
                rel.norm() * KM,
                from_hvu.x * KM,
                from_hvu.y * KM,
            ]
        })
        .collect();

    let optical = e
        .optical_detections
        .iter()
        .map(|d| {
            let rel = rotate(d.position.sub(own), h);
            let (s, c) = (d.heading - h).sin_cos();
            let kind = |k: ContactKind| f32::from(u8::from(d.kind == k));
            [
                rel.x * KM,
                rel.y * KM,
                rel.norm() * KM,
                s,
                c,
                d.speed * SPEED,
                kind(ContactKind::ALL[0]),
                kind(ContactKind::ALL[1]),
                kind(ContactKind::ALL[2]),
                kind(ContactKind::ALL[3]),
            ]
        })
        .collect();

    let friendly = e
        .friendlies
        .iter()
        .map(|f| {
            let rel = rotate(f.position.sub(own), h);
            let vel = rotate(f.velocity.sub(own_vel), h);
            [
                rel.x * KM,
                rel.y * KM,
                vel.x * SPEED,
                vel.y * SPEED,
                rel.norm() * KM,
            ]
        })
        .collect();

    EscortFeatures {
        ego,
        radar,
        optical,
        friendly,
    }
}

/// Encodes one swarm tick. `previous` is the previous tick's attacker
/// kinematics of the same episode (empty on the first tick): the adversary
/// token carries each attacker's velocity change since then, matched by track id.
pub fn encode_tick(tick: &SwarmTick, previous: &[AttackerKinematics]) -> TickFeatures {
    let escorts = tick
        .escorts
        .iter()
        .map(|e| encode_escort(e, &tick.hvu))
        .collect();
    let hvu = &tick.hvu;
    let adversary = tick
        .attackers
        .iter()
        .map(|a| {
            let rel = rotate(a.position.sub(hvu.position), hvu.heading);
            let vel = rotate(a.velocity, hvu.heading);
            let dv = previous
                .iter()
                .find(|p| p.track_id == a.track_id)
                .map(|p| rotate(a.velocity.sub(p.velocity), hvu.heading))
                .unwrap_or_default();
            [
                rel.x * KM,
                rel.y * KM,
                vel.x * SPEED,
                vel.y * SPEED,
                dv.x,
                dv.y,
                rel.norm() * KM,
            ]
        })
        .collect();
    TickFeatures { escorts, adversary }
}

/// A padded batch of variable-size sets: `features: [rows, max_len, F]`,
/// `mask: [rows, max_len]` with 1.0 for real elements. `max_len >= 1`, so an
/// all-empty batch still has a shape; its mask is all zeros.
#[derive(Debug, Clone)]
pub struct SetBatch {
    /// Element features.
    pub features: Tensor,
    /// Validity of each element.
    pub mask: Tensor,
}

impl SetBatch {
    /// Pads `rows` (each a list of feature rows) into one batch, standardized by `stats`.
    pub fn new<const F: usize>(
        rows: &[&[[f32; F]]],
        stats: &FeatureStats,
        device: &Device,
    ) -> Result<Self> {
        let max_len = rows.iter().map(|r| r.len()).max().unwrap_or(0).max(1);
        let mut features = vec![0f32; rows.len() * max_len * F];
        let mut mask = vec![0f32; rows.len() * max_len];
        for (i, row) in rows.iter().enumerate() {
            for (j, el) in row.iter().enumerate() {
                let at = (i * max_len + j) * F;
                features[at..at + F].copy_from_slice(el);
                stats.apply(&mut features[at..at + F]);
                mask[i * max_len + j] = 1.0;
            }
        }
        Ok(Self {
            features: Tensor::from_vec(features, (rows.len(), max_len, F), device)?,
            mask: Tensor::from_vec(mask, (rows.len(), max_len), device)?,
        })
    }
}

/// The fusion encoder's input for a batch of escort-ticks.
#[derive(Debug, Clone)]
pub struct FusionInput {
    /// `[rows, EGO_FEATURES]`.
    pub ego: Tensor,
    /// Radar tracks.
    pub radar: SetBatch,
    /// Optical detections.
    pub optical: SetBatch,
    /// Friendly escorts.
    pub friendly: SetBatch,
}

impl FusionInput {
    /// Batches escort features, one row each, standardized by `norm`.
    pub fn new(rows: &[&EscortFeatures], norm: &Normalization, device: &Device) -> Result<Self> {
        let mut ego: Vec<f32> = rows.iter().flat_map(|r| r.ego).collect();
        for row in ego.chunks_mut(EGO_FEATURES) {
            norm.ego.apply(row);
        }
        let radar: Vec<&[[f32; RADAR_FEATURES]]> = rows.iter().map(|r| &r.radar[..]).collect();
        let optical: Vec<&[[f32; OPTICAL_FEATURES]]> =
            rows.iter().map(|r| &r.optical[..]).collect();
        let friendly: Vec<&[[f32; FRIENDLY_FEATURES]]> =
            rows.iter().map(|r| &r.friendly[..]).collect();
        Ok(Self {
            ego: Tensor::from_vec(ego, (rows.len(), EGO_FEATURES), device)?,
            radar: SetBatch::new(&radar, &norm.radar, device)?,
            optical: SetBatch::new(&optical, &norm.optical, device)?,
            friendly: SetBatch::new(&friendly, &norm.friendly, device)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use domain::{Navigation, RadarTrack};

    fn tick(heading: f32) -> SwarmTick {
        // The same geometry, the whole world rotated by `heading`.
        let r = |v: Vec2| {
            let (s, c) = heading.sin_cos();
            Vec2::new(c * v.x - s * v.y, s * v.x + c * v.y)
        };
        SwarmTick {
            escorts: vec![EscortObservation {
                escort_id: 1,
                nav: Navigation {
                    position: r(Vec2::new(100.0, 0.0)),
                    heading,
                    speed: 8.0,
                },
                radar_tracks: vec![RadarTrack {
                    track_id: 4,
                    position: r(Vec2::new(1100.0, 500.0)),
                    velocity: r(Vec2::new(-10.0, 0.0)),
                }],
                ..Default::default()
            }],
            hvu: HvuState {
                heading,
                speed: 5.0,
                ..Default::default()
            },
            ..Default::default()
        }
    }

    #[test]
    fn escort_features_are_rotation_invariant_except_world_position() {
        let a = encode_tick(&tick(0.0), &[]);
        let b = encode_tick(&tick(1.3), &[]);
        for (x, y) in a.escorts[0].ego[..9].iter().zip(&b.escorts[0].ego[..9]) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
        for (x, y) in a.escorts[0].radar[0].iter().zip(&b.escorts[0].radar[0]) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
    }

    #[test]
    fn empty_sets_batch_with_a_zero_mask() {
        let n = Normalization::default();
        let f = encode_tick(&tick(0.0), &[]);
        let input = FusionInput::new(&[&f.escorts[0]], &n, &Device::Cpu).unwrap();
        assert_eq!(input.optical.features.dims(), &[1, 1, OPTICAL_FEATURES]);
        assert_eq!(
            input.optical.mask.to_vec2::<f32>().unwrap(),
            vec![vec![0.0]]
        );
        assert_eq!(input.radar.mask.to_vec2::<f32>().unwrap(), vec![vec![1.0]]);
    }
}
