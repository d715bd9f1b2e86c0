//! The ground truth of one episode: every boat's true state, the HVU's, the
//! map and the current ([`World`]). The environment steps it
//! ([`crate::env`]), the sensors observe it (`sensors`), and the
//! recorder, the plots and a centralized critic read it.

use domain::HvuState;
use parry2d::math::Vector as V2;

use crate::geometry::Map;

/// One boat's true kinematic state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BoatState {
    /// Position, m.
    pub position: V2,
    /// Heading, rad.
    pub heading: f32,
    /// Speed through the water, m/s.
    pub speed: f32,
    /// Velocity over ground (including current and noise), m/s.
    pub velocity: V2,
}

/// One attacker's true state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AttackerState {
    /// Kinematics.
    pub boat: BoatState,
    /// Not yet neutralized.
    pub alive: bool,
    /// Neutralization progress, 0..1 (1 = neutralized).
    pub progress: f32,
    /// Two escorts currently close on it from complementary angles.
    pub double_teamed: bool,
}

/// The HVU's true state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HvuTruth {
    /// Kinematics (on rails along the path).
    pub boat: BoatState,
    /// Arc length travelled along the path, m.
    pub path_s: f32,
    /// Cumulative damage, points.
    pub damage: f32,
}

/// The ground truth of one episode (for recording, plotting and a centralized critic).
#[derive(Debug, Clone)]
pub struct World {
    /// Obstacles and HVU path.
    pub map: Map,
    /// Escorts, in id order.
    pub escorts: Vec<BoatState>,
    /// Attackers.
    pub attackers: Vec<AttackerState>,
    /// The HVU.
    pub hvu: HvuTruth,
    /// The episode's ocean current, m/s.
    pub current: V2,
    /// Ticks stepped so far.
    pub tick: u64,
    /// Ticks after which the episode times out.
    pub max_ticks: u64,
}

pub(crate) fn dv(p: V2) -> domain::Vec2 {
    domain::Vec2::new(p.x, p.y)
}

pub(crate) fn hvu_state(h: &HvuTruth) -> HvuState {
    HvuState {
        position: dv(h.boat.position),
        heading: h.boat.heading,
        speed: h.boat.speed,
        damage: h.damage,
    }
}
