//! One kind of boat (escort or attacker USV): its kinematic limits, and the
//! steering law they give ([`BoatConfig::helm`]).

use serde::{Deserialize, Serialize};

/// Kinematic limits of one kind of boat (escort or attacker USV).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BoatConfig {
    /// Top speed through the water, m/s.
    pub max_speed_mps: f32,
    /// Acceleration at full thrust (+1), m/s^2.
    pub accel_mps2: f32,
    /// Deceleration at full astern (-1), m/s^2; speed never goes below zero.
    pub brake_mps2: f32,
    /// Turn rate at full rudder, deg/s, reached at or above `full_turn_speed_mps`.
    pub max_turn_rate_dps: f32,
    /// Below this speed the turn rate scales down linearly (no steerage at rest), m/s.
    pub full_turn_speed_mps: f32,
    /// Hull radius used for contacts, m.
    pub radius_m: f32,
}

impl BoatConfig {
    /// The steering law of this boat at a control period of `dt_s`.
    pub fn helm(&self, dt_s: f32) -> domain::tactics::Helm {
        domain::tactics::Helm {
            max_speed_mps: self.max_speed_mps,
            accel_mps2: self.accel_mps2,
            brake_mps2: self.brake_mps2,
            max_turn_rate_dps: self.max_turn_rate_dps,
            period_s: dt_s,
        }
    }
}
