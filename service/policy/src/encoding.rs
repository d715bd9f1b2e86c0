//! The one observation-to-feature encoding, used by the service for inference
//! and by the trainer for learning: a [`TickEncoder`] turns each
//! [`domain::SwarmTick`] of an episode into per-escort modality features
//! (ego, radar, optical, friendly, threats, tactical) and one swarm-level
//! adversary token set, then padded batches with masks.
//!
//! Escort features are egocentric: world vectors are rotated into the
//! escort's heading frame and no absolute coordinate is kept, so the policy is
//! invariant to the world's orientation and position, and every escort
//! feature is computed the same way for every escort (reordering the escorts
//! reorders the features). The `threats` set is the swarm's fused attacker
//! picture seen from the escort; the `tactical` vector is the doctrine's
//! picture ([`domain::tactics`]) for this escort: its role, the threat or
//! station it is given, the heading and speed the doctrine orders (and the
//! error of its own speed against that order) and its nearest friend. Adversary features are in the HVU's frame. Every feature is
//! scaled to order one (km, tens of m/s) here; standardizing with the
//! checkpoint's [`Normalization`] statistics happens when a batch is built,
//! so a swarm's stored history stays valid across weight versions.

use candle_core::{Device, Tensor};
use domain::tactics::{self, Intent, Pursuits, Role, Tasking};
use domain::{AttackerKinematics, ContactKind, EscortObservation, HvuState, SwarmTick, Vec2};
use serde::{Deserialize, Serialize};

use crate::config::TacticsConfig;
use crate::{Error, Result};

/// Features of the ego modality: own state and the HVU relative to it.
pub const EGO_FEATURES: usize = 9;
/// Features of one radar track.
pub const RADAR_FEATURES: usize = 7;
/// Features of one optical detection.
pub const OPTICAL_FEATURES: usize = 10;
/// Features of one friendly escort.
pub const FRIENDLY_FEATURES: usize = 5;
/// Features of one attacker of the fused picture, seen from an escort.
pub const THREAT_FEATURES: usize = 8;
/// Features of the tactical modality: the doctrine's picture for one escort.
pub const TACTICAL_FEATURES: usize = 18;
/// Features of one attacker in the adversary history.
pub const ADVERSARY_FEATURES: usize = 7;

const KM: f32 = 1.0 / 1000.0;
const SPEED: f32 = 1.0 / 10.0;
/// Distance feature of a missing nearest friend, km (farther than any real one that matters).
const NO_FRIEND_KM: f32 = 5.0;
/// Scale of the tactical modality's speed-error feature, m/s. An escort's
/// helm closes a speed error in about one tick, so its thrust goes from full
/// astern to full ahead across well under a metre per second of error
/// (0.3 m/s accelerating, 0.6 braking, for the scenarios' escorts): at the
/// `SPEED` scale that is 0.03, too fine for the actor to resolve from the
/// ordered and own speeds (its clone answered the wrong sign of thrust on
/// 14% of full-thrust ticks). Measured in this unit and clipped to +-2, the
/// error's sign and saturation are plain.
const SPEED_ERROR_MPS: f32 = 0.5;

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

    pub(crate) fn apply(&self, f: &mut [f32]) {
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
    /// Fused attacker picture features, per escort.
    pub threats: FeatureStats,
    /// Tactical features.
    pub tactical: FeatureStats,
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
            threats: FeatureStats::identity(THREAT_FEATURES),
            tactical: FeatureStats::identity(TACTICAL_FEATURES),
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
        self.threats.check("threats", THREAT_FEATURES)?;
        self.tactical.check("tactical", TACTICAL_FEATURES)?;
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
    /// One row per attacker of the swarm's fused picture.
    pub threats: Vec<[f32; THREAT_FEATURES]>,
    /// The doctrine's picture for this escort.
    pub tactical: [f32; TACTICAL_FEATURES],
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

fn encode_escort(
    e: &EscortObservation,
    hvu: &HvuState,
    attackers: &[AttackerKinematics],
    intent: &Intent,
) -> EscortFeatures {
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

    let threats = attackers
        .iter()
        .map(|a| {
            let rel = rotate(a.position.sub(own), h);
            let vel = rotate(a.velocity.sub(own_vel), h);
            let from_hvu = a.position.sub(hvu.position);
            let from_hvu_own = rotate(from_hvu, h);
            [
                rel.x * KM,
                rel.y * KM,
                vel.x * SPEED,
                vel.y * SPEED,
                rel.norm() * KM,
                from_hvu_own.x * KM,
                from_hvu_own.y * KM,
                from_hvu.norm() * KM,
            ]
        })
        .collect();

    EscortFeatures {
        ego,
        radar,
        optical,
        friendly,
        threats,
        tactical: tactical_features(e, intent, attackers.len()),
    }
}

/// The doctrine's picture for one escort, in its own frame.
fn tactical_features(
    e: &EscortObservation,
    intent: &Intent,
    attackers: usize,
) -> [f32; TACTICAL_FEATURES] {
    let own = e.nav.position;
    let own_vel = e.nav.velocity();
    let h = e.nav.heading;
    let point = rotate(intent.point.sub(own), h);
    let point_vel = rotate(intent.point_velocity.sub(own_vel), h);
    let (turn_s, turn_c) = (intent.heading - h).sin_cos();
    let role = |r: Role| f32::from(u8::from(intent.role == r));
    // Ties (a symmetric formation) go to the lower escort id, never to list order.
    let nearest = e
        .friendlies
        .iter()
        .map(|f| (f.position.sub(own), f.velocity.sub(own_vel), f.escort_id))
        .min_by(|a, b| a.0.norm().total_cmp(&b.0.norm()).then(a.2.cmp(&b.2)));
    let (friend, closing) = match nearest {
        Some((rel, vel, _)) => {
            let d = rel.norm().max(1e-3);
            // Positive when the friend and the escort close on each other.
            let closing = -(rel.x * vel.x + rel.y * vel.y) / d;
            (rotate(rel, h), closing)
        }
        None => (Vec2::new(NO_FRIEND_KM / KM, 0.0), 0.0),
    };
    [
        role(Role::Primary),
        role(Role::Second),
        role(Role::Screen),
        1.0 / (1.0 + intent.rank as f32),
        attackers as f32 / 4.0,
        point.x * KM,
        point.y * KM,
        point.norm() * KM,
        point_vel.x * SPEED,
        point_vel.y * SPEED,
        turn_s,
        turn_c,
        intent.speed * SPEED,
        ((intent.speed - e.nav.speed) / SPEED_ERROR_MPS).clamp(-2.0, 2.0),
        friend.x * KM,
        friend.y * KM,
        friend.norm() * KM,
        closing * SPEED,
    ]
}

/// Encodes the ticks of one episode, in order. It keeps what the encoding
/// needs from earlier ticks: the previous attacker kinematics (the adversary
/// token carries each attacker's velocity change, matched by track id) and
/// the doctrine's pursuit memory (which escort pursued which threat), and
/// the tasking the doctrine's picture is drawn under (the doctrine's own
/// rule unless a planner set another, [`TickEncoder::set_tasking`]).
#[derive(Debug, Clone)]
pub struct TickEncoder {
    tactics: TacticsConfig,
    previous: Vec<AttackerKinematics>,
    pursuits: Pursuits,
    tasking: Tasking,
}

impl TickEncoder {
    /// An encoder at the start of an episode, with the checkpoint's doctrine.
    pub fn new(tactics: &TacticsConfig) -> Self {
        Self {
            tactics: *tactics,
            previous: Vec::new(),
            pursuits: Pursuits::default(),
            tasking: Tasking::Doctrine,
        }
    }

    /// How the tactical modality's picture assigns escorts to threats from
    /// the next tick on, until set again: a planner's plan, which the actor
    /// then follows as it follows the doctrine's own.
    pub fn set_tasking(&mut self, tasking: Tasking) {
        self.tasking = tasking;
    }

    /// Encodes the next tick of the episode.
    pub fn encode(&mut self, tick: &SwarmTick) -> TickFeatures {
        let intents = tactics::picture_tasked(
            tick,
            &self.tactics.doctrine,
            &self.tactics.platform,
            &mut self.pursuits,
            &self.tasking,
        );
        let escorts = tick
            .escorts
            .iter()
            .zip(&intents)
            .map(|(e, intent)| encode_escort(e, &tick.hvu, &tick.attackers, intent))
            .collect();
        let adversary = encode_adversary(tick, &self.previous);
        self.previous.clone_from(&tick.attackers);
        TickFeatures { escorts, adversary }
    }
}

/// The adversary token set of one tick, in the HVU's frame. `previous` is the
/// previous tick's attacker kinematics of the same episode (empty on the
/// first tick).
pub fn encode_adversary(
    tick: &SwarmTick,
    previous: &[AttackerKinematics],
) -> Vec<[f32; ADVERSARY_FEATURES]> {
    let hvu = &tick.hvu;
    tick.attackers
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
        .collect()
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

/// One fixed-width feature vector per row, standardized by `stats`: `[rows, F]`.
fn fixed_rows<'a, const F: usize>(
    rows: impl ExactSizeIterator<Item = &'a [f32; F]>,
    stats: &FeatureStats,
    device: &Device,
) -> Result<Tensor> {
    let n = rows.len();
    let mut data: Vec<f32> = Vec::with_capacity(n * F);
    for row in rows {
        let at = data.len();
        data.extend_from_slice(row);
        stats.apply(&mut data[at..]);
    }
    Ok(Tensor::from_vec(data, (n, F), device)?)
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
    /// The fused attacker picture, per escort.
    pub threats: SetBatch,
    /// `[rows, TACTICAL_FEATURES]`.
    pub tactical: Tensor,
}

impl FusionInput {
    /// Batches escort features, one row each, standardized by `norm`.
    pub fn new(rows: &[&EscortFeatures], norm: &Normalization, device: &Device) -> Result<Self> {
        let radar: Vec<&[[f32; RADAR_FEATURES]]> = rows.iter().map(|r| &r.radar[..]).collect();
        let optical: Vec<&[[f32; OPTICAL_FEATURES]]> =
            rows.iter().map(|r| &r.optical[..]).collect();
        let friendly: Vec<&[[f32; FRIENDLY_FEATURES]]> =
            rows.iter().map(|r| &r.friendly[..]).collect();
        let threats: Vec<&[[f32; THREAT_FEATURES]]> = rows.iter().map(|r| &r.threats[..]).collect();
        Ok(Self {
            ego: fixed_rows(rows.iter().map(|r| &r.ego), &norm.ego, device)?,
            radar: SetBatch::new(&radar, &norm.radar, device)?,
            optical: SetBatch::new(&optical, &norm.optical, device)?,
            friendly: SetBatch::new(&friendly, &norm.friendly, device)?,
            threats: SetBatch::new(&threats, &norm.threats, device)?,
            tactical: fixed_rows(rows.iter().map(|r| &r.tactical), &norm.tactical, device)?,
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
            attackers: vec![AttackerKinematics {
                track_id: 4,
                position: r(Vec2::new(1100.0, 500.0)),
                velocity: r(Vec2::new(-10.0, 0.0)),
            }],
            ..Default::default()
        }
    }

    #[test]
    fn escort_features_are_rotation_invariant() {
        let enc = || TickEncoder::new(&TacticsConfig::default());
        let a = enc().encode(&tick(0.0));
        let b = enc().encode(&tick(1.3));
        let (ea, eb) = (&a.escorts[0], &b.escorts[0]);
        let pairs = ea
            .ego
            .iter()
            .zip(&eb.ego)
            .chain(ea.radar[0].iter().zip(&eb.radar[0]))
            .chain(ea.threats[0].iter().zip(&eb.threats[0]))
            .chain(ea.tactical.iter().zip(&eb.tactical));
        for (x, y) in pairs {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
    }

    #[test]
    fn the_tactical_modality_names_the_threat_the_doctrine_assigns() {
        let f = TickEncoder::new(&TacticsConfig::default()).encode(&tick(0.0));
        let tac = f.escorts[0].tactical;
        assert_eq!(&tac[..3], &[1.0, 0.0, 0.0], "the lone escort is primary");
        // The threat is 1 km ahead and 0.5 km to port of the escort (heading east).
        assert!(
            (tac[5] - 1.0).abs() < 1e-5 && (tac[6] - 0.5).abs() < 1e-5,
            "{tac:?}"
        );
        assert_eq!(f.escorts[0].threats.len(), 1);
    }

    #[test]
    fn the_tactical_modality_follows_the_tasking_a_planner_sets() {
        let mut planned = TickEncoder::new(&TacticsConfig::default());
        // Nobody engages: the lone escort takes a screen station.
        planned.set_tasking(Tasking::Ranks {
            engage: 0,
            seconds: vec![],
        });
        let screen = planned.encode(&tick(0.0)).escorts[0].tactical;
        assert_eq!(&screen[..3], &[0.0, 0.0, 1.0], "{screen:?}");
        // Set back to the doctrine's rule, the next tick is the doctrine's.
        planned.set_tasking(Tasking::Doctrine);
        let again = planned.encode(&tick(0.0)).escorts[0].tactical;
        let own = TickEncoder::new(&TacticsConfig::default())
            .encode(&tick(0.0))
            .escorts[0]
            .tactical;
        assert_eq!(&again[..3], &[1.0, 0.0, 0.0]);
        assert_eq!(again[3..], own[3..]);
    }

    #[test]
    fn empty_sets_batch_with_a_zero_mask() {
        let n = Normalization::default();
        let f = TickEncoder::new(&TacticsConfig::default()).encode(&tick(0.0));
        let input = FusionInput::new(&[&f.escorts[0]], &n, &Device::Cpu).unwrap();
        assert_eq!(input.optical.features.dims(), &[1, 1, OPTICAL_FEATURES]);
        assert_eq!(
            input.optical.mask.to_vec2::<f32>().unwrap(),
            vec![vec![0.0]]
        );
        assert_eq!(input.radar.mask.to_vec2::<f32>().unwrap(), vec![vec![1.0]]);
    }
}
