//! The observation and action domain types of Picket: the one definition of what
//! a swarm sees in one control tick and what it is told to do.
//!
//! The simulator (`sim`) produces these types, the policy service decodes gRPC
//! requests into them, and the model crate (`policy`) encodes them into tensors,
//! so the same observation reaches the policy from the simulator and from a
//! fleet. This crate depends on nothing but `serde`: it must never pull in
//! candle, tokio, tonic or protobuf (see `ARCHITECTURE.md`).
//!
//! [`tactics`] holds the escort doctrine's picture of a tick (threat ranking,
//! assignment, screen stations, desired velocities) and the steering law
//! that follows it: the scripted escort and the service's defensive posture
//! steer by it and the policy encodes it, so all three read one definition.
//!
//! Conventions, everywhere in Picket:
//! - positions are metres in a local east-north world frame (`x` east, `y` north);
//! - headings are radians, counter-clockwise from east (`atan2(vy, vx)`);
//! - speeds are metres per second, times are seconds;
//! - damage is cumulative HVU damage in points (0 = intact; the scenario sets
//!   the threshold at which the HVU is lost).

use serde::{Deserialize, Serialize};

pub mod tactics;

/// A point or vector in the world frame, metres (or metres per second).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vec2 {
    /// East component.
    pub x: f32,
    /// North component.
    pub y: f32,
}

impl Vec2 {
    /// The vector `(x, y)`.
    pub const fn new(x: f32, y: f32) -> Self {
        Self { x, y }
    }
    /// Euclidean length.
    pub fn norm(self) -> f32 {
        self.x.hypot(self.y)
    }
    /// `self - other`.
    #[allow(clippy::should_implement_trait)] // a method reads better than `std::ops` in formulas here
    pub fn sub(self, other: Vec2) -> Vec2 {
        Vec2::new(self.x - other.x, self.y - other.y)
    }
    /// `self + other`.
    #[allow(clippy::should_implement_trait)]
    pub fn add(self, other: Vec2) -> Vec2 {
        Vec2::new(self.x + other.x, self.y + other.y)
    }
    /// `self * k`.
    pub fn scale(self, k: f32) -> Vec2 {
        Vec2::new(self.x * k, self.y * k)
    }
    /// Both components are finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }
    /// The velocity of a boat moving at `speed` along `heading`.
    pub fn from_heading(heading: f32, speed: f32) -> Vec2 {
        Vec2::new(heading.cos() * speed, heading.sin() * speed)
    }
}

/// Own-ship navigation of one escort (GNSS/INS solution).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Navigation {
    /// Position, world frame, m.
    pub position: Vec2,
    /// Heading, rad.
    pub heading: f32,
    /// Speed over ground, m/s.
    pub speed: f32,
}

impl Navigation {
    /// Velocity vector, m/s.
    pub fn velocity(&self) -> Vec2 {
        Vec2::from_heading(self.heading, self.speed)
    }
}

/// One radar track: coarse position and velocity, no type (radar cannot classify).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RadarTrack {
    /// Track number, unique within one escort's radar picture.
    pub track_id: u32,
    /// Estimated position, world frame, m.
    pub position: Vec2,
    /// Estimated velocity, world frame, m/s.
    pub velocity: Vec2,
}

/// What an optical sensor classified a contact as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum ContactKind {
    /// Not classified.
    #[default]
    Unknown,
    /// A hostile attacking boat.
    Attacker,
    /// A friendly escort.
    Escort,
    /// The high-value unit.
    Hvu,
}

impl ContactKind {
    /// All kinds, in encoding order.
    pub const ALL: [ContactKind; 4] = [
        ContactKind::Unknown,
        ContactKind::Attacker,
        ContactKind::Escort,
        ContactKind::Hvu,
    ];
}

/// One optical detection: precise position, heading and type, line of sight only.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct OpticalDetection {
    /// Position, world frame, m.
    pub position: Vec2,
    /// Heading of the contact, rad.
    pub heading: f32,
    /// Speed of the contact, m/s.
    pub speed: f32,
    /// Classification.
    pub kind: ContactKind,
}

/// The shared state of another escort of the same swarm (datalink).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FriendlyState {
    /// The other escort's id.
    pub escort_id: u32,
    /// Its position, m.
    pub position: Vec2,
    /// Its velocity, m/s.
    pub velocity: Vec2,
}

/// Everything one escort observes in one tick.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct EscortObservation {
    /// The escort's id, unique within the swarm and fixed for an episode.
    pub escort_id: u32,
    /// Own navigation.
    pub nav: Navigation,
    /// Radar tracks (long range, 360 degrees, coarse, no type).
    pub radar_tracks: Vec<RadarTrack>,
    /// Optical detections (short range, limited field of view, precise, typed).
    pub optical_detections: Vec<OpticalDetection>,
    /// Other escorts of the swarm, as shared over the datalink.
    pub friendlies: Vec<FriendlyState>,
    /// The electronic chart around the escort (`None`: the fleet sends no
    /// chart, and everything that reads it acts as without one).
    #[serde(default)]
    pub clearance: Option<Clearance>,
}

/// The electronic chart around one escort as a polar clearance scan: the
/// distance to the nearest charted obstacle (island, rock, coastline) along
/// rays at equal bearings, the first along the escort's heading, then
/// counter-clockwise (ray `i` at `heading + i * 2 pi / rays`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Clearance {
    /// How far each ray looks, m; a ray that meets nothing reads this.
    pub range_m: f32,
    /// Distance along each ray, m, in `[0, range_m]`.
    pub distances_m: Vec<f32>,
}

impl Clearance {
    /// The most rays a scan may have (one a degree).
    pub const MAX_RAYS: usize = 360;

    /// The clear distance toward `bearing` (radians from the escort's
    /// heading, counter-clockwise): the least of the ray nearest that
    /// bearing and its two neighbours, so a gap narrower than two rays'
    /// spacing does not read as open water. `range_m` without rays.
    pub fn toward(&self, bearing: f32) -> f32 {
        let n = self.distances_m.len();
        if n == 0 {
            return self.range_m;
        }
        let step = std::f32::consts::TAU / n as f32;
        let i = (bearing.rem_euclid(std::f32::consts::TAU) / step).round() as usize % n;
        [n - 1, 0, 1]
            .iter()
            .map(|k| self.distances_m[(i + k) % n])
            .fold(f32::INFINITY, f32::min)
    }
}

/// The high-value unit being escorted.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct HvuState {
    /// Position, m.
    pub position: Vec2,
    /// Heading, rad.
    pub heading: f32,
    /// Speed, m/s.
    pub speed: f32,
    /// Cumulative damage taken so far, points (never decreases within an episode).
    pub damage: f32,
}

impl HvuState {
    /// Velocity vector, m/s.
    pub fn velocity(&self) -> Vec2 {
        Vec2::from_heading(self.heading, self.speed)
    }
}

/// Kinematics of one attacker as the swarm's fused picture observes it; the
/// history of these is the opponent encoder's input.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct AttackerKinematics {
    /// Fused track id, stable across ticks while the attacker is tracked.
    pub track_id: u32,
    /// Position, m.
    pub position: Vec2,
    /// Velocity, m/s.
    pub velocity: Vec2,
}

/// One swarm's observation for one control tick: the unit of work of `Act`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SwarmTick {
    /// The swarm this tick belongs to.
    pub swarm_id: String,
    /// The episode (mission) within the swarm; a new id starts a new session.
    pub episode_id: String,
    /// Tick number, strictly increasing within an episode.
    pub tick: u64,
    /// Mission time, s.
    pub sim_time: f64,
    /// One observation per escort, each escort once.
    pub escorts: Vec<EscortObservation>,
    /// The HVU's state and cumulative damage.
    pub hvu: HvuState,
    /// Observed attacker kinematics (the swarm's fused picture).
    pub attackers: Vec<AttackerKinematics>,
}

impl SwarmTick {
    /// The same tick with its escorts in another order: escort `order[i]`
    /// of `self` becomes escort `i`. Nothing Picket computes from a tick may
    /// depend on this order beyond reordering its output the same way.
    pub fn reordered(&self, order: &[usize]) -> SwarmTick {
        SwarmTick {
            escorts: order.iter().map(|&i| self.escorts[i].clone()).collect(),
            ..self.clone()
        }
    }
}

/// One escort's command: both components in `[-1, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Action {
    /// Thrust: -1 full astern/brake, +1 full ahead.
    pub thrust: f32,
    /// Rudder: -1 full starboard (clockwise), +1 full port (counter-clockwise).
    pub rudder: f32,
}

impl Action {
    /// The action with both components clamped into `[-1, 1]` (NaN becomes 0).
    pub fn clamped(self) -> Action {
        let c = |v: f32| if v.is_nan() { 0.0 } else { v.clamp(-1.0, 1.0) };
        Action {
            thrust: c(self.thrust),
            rudder: c(self.rudder),
        }
    }
}

/// The mode a swarm's actions were produced in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum SwarmMode {
    /// The learned policy.
    #[default]
    Normal,
    /// The HVU-damage safety monitor (or an operator) forced the defensive posture.
    DefensiveOverride,
    /// An operator ordered station keeping.
    OperatorHold,
    /// The model could not answer in time or failed; the defensive fallback answered.
    Fallback,
}

/// The modalities an escort's observation is fused from, in the order of
/// [`EscortAttention::modalities`].
pub const MODALITY_NAMES: [&str; 6] =
    ["ego", "radar", "optical", "friendly", "threats", "tactical"];

/// The entity sets of an escort's observation, each pooled by attention.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum EntityKind {
    /// One of the escort's radar tracks (id: its `track_id`).
    Radar,
    /// One of its optical detections (no id of their own: the id is the
    /// detection's index in the escort's observation).
    Optical,
    /// Another escort (id: its `escort_id`).
    Friendly,
    /// An attacker of the swarm's fused picture (id: its `track_id`).
    Threat,
}

impl EntityKind {
    /// Every set, in the order the policy's set encoders run.
    pub const ALL: [EntityKind; 4] = [
        EntityKind::Radar,
        EntityKind::Optical,
        EntityKind::Friendly,
        EntityKind::Threat,
    ];

    /// Its name in logs and files.
    pub fn name(self) -> &'static str {
        match self {
            EntityKind::Radar => "radar",
            EntityKind::Optical => "optical",
            EntityKind::Friendly => "friendly",
            EntityKind::Threat => "threat",
        }
    }
}

/// What a caller asks to be told of the policy's attention with its answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct AttentionRequest {
    /// Entities reported per set, largest weight first.
    pub top_entities: usize,
    /// Report the temporal attention of every head, not only their mean.
    pub per_head: bool,
}

impl AttentionRequest {
    /// Entities per set when the caller names no number.
    pub const DEFAULT_TOP_ENTITIES: usize = 3;
    /// The most entities per set a caller may ask for.
    pub const MAX_TOP_ENTITIES: usize = 64;
}

/// One entity an escort's policy weighed, and its weight within its set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AttendedEntity {
    /// Which set it is in.
    pub kind: EntityKind,
    /// Its id within the set (see [`EntityKind`]).
    pub id: u32,
    /// Its pooling weight: a set's weights over all of its elements sum to 1.
    pub weight: f32,
}

/// Why one escort's action is what it is, as far as attention tells (the
/// paper's Figure 11): what its policy weighed on the tick it acted on.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct EscortAttention {
    /// The escort.
    pub escort_id: u32,
    /// The fusion's weights over the modalities, in [`MODALITY_NAMES`]'
    /// order; they sum to 1.
    pub modalities: [f32; 6],
    /// Per set, its most weighted entities, largest first (at most the
    /// request's `top_entities` per set).
    pub entities: Vec<AttendedEntity>,
    /// The actor's last layer, mean over heads: the tick's weight on each
    /// tick of its window, oldest first and itself last; they sum to 1.
    /// Empty for a policy without the temporal transformer.
    pub temporal: Vec<f32>,
    /// The same per head, when the request asked.
    pub temporal_heads: Vec<Vec<f32>>,
}

/// Wraps an angle into `(-pi, pi]`.
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut r = (a + std::f32::consts::PI).rem_euclid(two_pi) - std::f32::consts::PI;
    if r <= -std::f32::consts::PI {
        r += two_pi;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_stays_in_range() {
        for i in -100..100 {
            let a = i as f32 * 0.37;
            let w = wrap_angle(a);
            assert!(w > -std::f32::consts::PI - 1e-6 && w <= std::f32::consts::PI + 1e-6);
            let turns = (a - w) / std::f32::consts::TAU;
            assert!((turns - turns.round()).abs() < 1e-4, "{a} wrapped to {w}");
        }
    }

    #[test]
    fn clamped_action_is_in_range_and_nan_free() {
        let a = Action {
            thrust: 3.0,
            rudder: f32::NAN,
        }
        .clamped();
        assert_eq!(
            a,
            Action {
                thrust: 1.0,
                rudder: 0.0
            }
        );
    }
}
