//! Typed, documented configuration of one scenario (world, boats, sensors,
//! engagement rules, reward weights, opponents) and the named presets of the
//! paper's experiments: 2v2, 4v3 (the benchmark), 6v5, 4v4 (unseen scale) and
//! 4v3 with increased sensor noise. Every number that shapes the benchmark's
//! difficulty lives here; `BENCHMARKS.md`/the crate docs say how they were tuned.

use serde::{Deserialize, Serialize};

use crate::boat::BoatConfig;
use crate::error::ConfigError;
use crate::geometry::LayoutConfig;
use crate::opponents::OpponentConfig;

/// The high-value unit and its route.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HvuConfig {
    /// Cruise speed along the path, m/s.
    pub speed_mps: f32,
    /// Hull radius used for contacts, m.
    pub radius_m: f32,
    /// Acceleration back to cruise speed after a contact stopped it, m/s^2.
    pub accel_mps2: f32,
    /// Time limit as a multiple of the nominal path time (length / speed).
    pub time_limit_factor: f32,
    /// A time limit in seconds instead (a convoy's schedule); when set,
    /// `time_limit_factor` is not used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_limit_s: Option<f32>,
}

impl HvuConfig {
    /// Seconds the HVU has to run a route of `length_m`.
    pub fn time_limit(&self, length_m: f32) -> f32 {
        self.time_limit_s
            .unwrap_or(length_m / self.speed_mps * self.time_limit_factor)
    }
}

/// Ocean disturbance: a per-episode current plus per-boat noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct OceanConfig {
    /// The current's speed is drawn uniformly in `[0, max_current_mps]`, direction uniform.
    pub max_current_mps: f32,
    /// Standard deviation of the per-tick velocity noise on every boat, m/s.
    pub noise_mps: f32,
}

/// Radar: long range, 360 degrees, coarse, untyped, detection probability below 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RadarConfig {
    /// Instrumented range, m.
    pub range_m: f32,
    /// Probability that a contact in range and line of sight is detected in one scan.
    pub detection_probability: f32,
    /// Position noise (per axis, 1 sigma) at zero range, m.
    pub position_sigma_m: f32,
    /// Extra position noise per metre of range (1 sigma), m/m.
    pub position_sigma_per_m: f32,
    /// Velocity noise (per axis, 1 sigma), m/s.
    pub velocity_sigma_mps: f32,
    /// Consecutive missed scans after which a track (and its id) is dropped.
    pub coast_scans: u32,
}

/// Optical (EO/IR): short range, limited field of view, line of sight, precise and typed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct OpticalConfig {
    /// Range, m.
    pub range_m: f32,
    /// Full field of view centred on own heading, deg.
    pub fov_deg: f32,
    /// Position noise (per axis, 1 sigma), m.
    pub position_sigma_m: f32,
    /// Heading noise (1 sigma), deg.
    pub heading_sigma_deg: f32,
    /// Speed noise (1 sigma), m/s.
    pub speed_sigma_mps: f32,
}

impl OpticalConfig {
    /// The cosine of half the field of view (-1 for all round): a contact
    /// at `rel` from the sensor, `d` away, is in view when
    /// `rel.dot(forward) >= cos_half_fov * d`.
    pub fn cos_half_fov(&self) -> f32 {
        if self.fov_deg >= 360.0 {
            -1.0
        } else {
            (self.fov_deg.to_radians() / 2.0).cos()
        }
    }
}

/// Both sensors plus the noise multiplier of the "increased sensor noise" condition.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Radar parameters.
    pub radar: RadarConfig,
    /// Optical parameters.
    pub optical: OpticalConfig,
    /// Multiplies every noise sigma (1 = nominal; Table 5's condition uses 3).
    pub noise_multiplier: f32,
    /// The electronic chart each escort carries (`domain::Clearance`);
    /// absent from scenario files written before it: no chart.
    #[serde(default)]
    pub chart: ChartConfig,
}

/// The escorts' electronic chart, read as a polar clearance scan around
/// each escort (`domain::Clearance`): exact (a chart is surveyed, not
/// sensed), no noise and no random draw, so it changes no episode's
/// random stream.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ChartConfig {
    /// Rays of the scan, at equal bearings from the escort's heading (0:
    /// no chart).
    pub rays: u32,
    /// How far each ray looks, m.
    pub range_m: f32,
}

impl ChartConfig {
    /// The presets' chart: 32 rays (11.25 degrees apart) out to 500 m.
    pub const STANDARD: ChartConfig = ChartConfig {
        rays: 32,
        range_m: 500.0,
    };
}

/// Weapons and interception.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EngagementConfig {
    /// An attacker within this distance of the HVU damages it, m.
    pub weapon_range_m: f32,
    /// Damage per attacker in range, points per second.
    pub damage_per_s: f32,
    /// The HVU is lost when cumulative damage reaches this, points.
    pub damage_threshold: f32,
    /// An escort within this distance of an attacker works on neutralizing it, m.
    pub intercept_radius_m: f32,
    /// Seconds of continuous single-escort interception to neutralize an attacker.
    pub single_neutralize_s: f32,
    /// Seconds to neutralize with a double team (two escorts from complementary angles).
    pub double_neutralize_s: f32,
    /// Two escorts form a double team when their bearings from the attacker differ by more than this, deg.
    pub double_team_angle_deg: f32,
    /// Neutralization progress lost per second while no escort is in range (fraction of 1).
    pub progress_decay_per_s: f32,
}

/// Reward weights: `R = alpha R_task + beta R_safe + gamma R_energy` (shared by the team).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    /// Weight of the task term (damage taken, attackers neutralized, outcome).
    pub alpha: f32,
    /// Weight of the safety term (friendly collisions, obstacle contacts).
    pub beta: f32,
    /// Weight of the energy term (mean squared thrust and rudder).
    pub gamma: f32,
    /// Task reward at success (and minus this at failure).
    pub terminal: f32,
    /// Task reward per attacker neutralized (divided by the number of attackers).
    pub neutralize_bonus: f32,
    /// Safety penalty per obstacle contact onset, relative to a friendly collision (1).
    pub obstacle_contact_penalty: f32,
}

/// Where the attackers appear, relative to the HVU's start, and where the
/// escorts start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SpawnConfig {
    /// Minimum spawn distance from the HVU, m.
    pub attacker_min_range_m: f32,
    /// Maximum spawn distance from the HVU, m.
    pub attacker_max_range_m: f32,
    /// Attackers spawn within +- this of a random main bearing, deg.
    pub attacker_sector_deg: f32,
    /// Where the main bearing is drawn: `[min, max]` compass degrees
    /// (clockwise from north) from the HVU's start, uniformly; absent:
    /// within 90 degrees of the HVU's overall direction of travel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attacker_bearing_deg: Option<[f32; 2]>,
    /// A polygon (local metres, as a fixed layout's) the attackers spawn
    /// in, uniformly over its water, in place of the ranges and bearings
    /// above; empty: those.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub attacker_area: Vec<[f32; 2]>,
    /// Where each escort starts relative to the HVU, m, in the HVU's frame
    /// (x ahead, y to port), in escort order; escorts past the list start
    /// on the formation ring.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub escort_offsets_m: Vec<[f32; 2]>,
    /// Radius of the escorts' formation around the HVU at start, m.
    pub escort_formation_m: f32,
}

/// Values drawn anew for each episode (domain randomization), each
/// uniformly from its `[min, max]`; what is not given keeps the scenario's
/// own value. Drawn from a stream of their own, so a scenario without them
/// plays exactly as before.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RandomizeConfig {
    /// How many attackers (in place of `num_attackers`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_attackers: Option<[usize; 2]>,
    /// The attackers' top speed, m/s (in place of `attacker.max_speed_mps`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attacker_max_speed_mps: Option<[f32; 2]>,
    /// The HVU's cruise speed, m/s (in place of `hvu.speed_mps`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hvu_speed_mps: Option<[f32; 2]>,
    /// The current's speed, m/s (in place of `[0, ocean.max_current_mps]`;
    /// its direction stays uniform).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub current_mps: Option<[f32; 2]>,
}

impl RandomizeConfig {
    /// Whether nothing is drawn.
    pub fn is_none(&self) -> bool {
        *self == RandomizeConfig::default()
    }

    /// Draws this block's values into `cfg` (the current's speed is
    /// drawn by the episode's reset from `current_mps`). Every value it sets
    /// is redrawn each time, so drawing into the last episode's scenario
    /// is drawing into the scenario as given.
    pub(crate) fn draw_into(&self, cfg: &mut ScenarioConfig, rng: &mut impl rand::Rng) {
        if let Some([lo, hi]) = self.num_attackers {
            cfg.num_attackers = rng.random_range(lo..=hi);
        }
        let mut uniform = |r: [f32; 2]| {
            if r[1] > r[0] {
                rng.random_range(r[0]..=r[1])
            } else {
                r[0]
            }
        };
        if let Some(r) = self.attacker_max_speed_mps {
            cfg.attacker.max_speed_mps = uniform(r);
        }
        if let Some(r) = self.hvu_speed_mps {
            cfg.hvu.speed_mps = uniform(r);
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, reason| Err(ConfigError::Invalid { field, reason });
        if let Some([lo, hi]) = self.num_attackers {
            if !(1 <= lo && lo <= hi && hi <= 32) {
                return bad(
                    "randomize.num_attackers",
                    "must be [min, max] with 1 <= min <= max <= 32",
                );
            }
        }
        for (field, r) in [
            (
                "randomize.attacker_max_speed_mps",
                self.attacker_max_speed_mps,
            ),
            ("randomize.hvu_speed_mps", self.hvu_speed_mps),
        ] {
            if let Some([lo, hi]) = r {
                if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
                    return bad(field, "must be [min, max] with 0 < min <= max");
                }
            }
        }
        if let Some([lo, hi]) = self.current_mps {
            if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && lo <= hi) {
                return bad(
                    "randomize.current_mps",
                    "must be [min, max] with 0 <= min <= max",
                );
            }
        }
        Ok(())
    }
}

/// Everything needed to build an [`crate::Env`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ScenarioConfig {
    /// Human-readable scenario name (e.g. `4v3`).
    pub name: String,
    /// Swarm id written into every `SwarmTick`.
    pub swarm_id: String,
    /// Number of escorts (N).
    pub num_escorts: usize,
    /// Number of attackers (M).
    pub num_attackers: usize,
    /// Side of the square sea, m.
    pub sea_size_m: f32,
    /// Control tick, s (5 Hz).
    pub dt_s: f32,
    /// Physics substeps per control tick.
    pub substeps: u32,
    /// Obstacles and HVU route.
    pub layout: LayoutConfig,
    /// Who drives the attackers.
    pub opponent: OpponentConfig,
    /// Escort kinematics.
    pub escort: BoatConfig,
    /// Attacker kinematics.
    pub attacker: BoatConfig,
    /// HVU.
    pub hvu: HvuConfig,
    /// Ocean disturbance.
    pub ocean: OceanConfig,
    /// Sensors.
    pub sensors: SensorConfig,
    /// Weapons and interception.
    pub engagement: EngagementConfig,
    /// Reward weights.
    pub reward: RewardConfig,
    /// Spawn geometry.
    pub spawn: SpawnConfig,
    /// Values drawn per episode (absent: none).
    #[serde(default, skip_serializing_if = "RandomizeConfig::is_none")]
    pub randomize: RandomizeConfig,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self::benchmark_4v3()
    }
}

/// The scenario presets of the paper's experiments.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Preset {
    /// 2 escorts vs 2 attackers.
    V2v2,
    /// 4 escorts vs 3 attackers: the benchmark.
    V4v3,
    /// 6 escorts vs 5 attackers.
    V6v5,
    /// 4 escorts vs 4 attackers: the unseen scale of Table 5.
    V4v4,
    /// 4v3 with every sensor sigma tripled: Table 5's increased sensor noise.
    V4v3Noise,
}

impl Preset {
    /// All presets, in the order above.
    pub const ALL: [Preset; 5] = [
        Preset::V2v2,
        Preset::V4v3,
        Preset::V6v5,
        Preset::V4v4,
        Preset::V4v3Noise,
    ];

    /// The short name (`2v2`, `4v3`, `6v5`, `4v4`, `4v3-noise`).
    pub fn name(self) -> &'static str {
        match self {
            Preset::V2v2 => "2v2",
            Preset::V4v3 => "4v3",
            Preset::V6v5 => "6v5",
            Preset::V4v4 => "4v4",
            Preset::V4v3Noise => "4v3-noise",
        }
    }

    /// Parses a short name.
    pub fn from_name(name: &str) -> Result<Preset, ConfigError> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| ConfigError::UnknownPreset(name.to_string()))
    }

    /// The scenario of this preset.
    pub fn config(self) -> ScenarioConfig {
        let mut c = ScenarioConfig::benchmark_4v3();
        let (n, m) = match self {
            Preset::V2v2 => (2, 2),
            Preset::V4v3 | Preset::V4v3Noise => (4, 3),
            Preset::V6v5 => (6, 5),
            Preset::V4v4 => (4, 4),
        };
        c.num_escorts = n;
        c.num_attackers = m;
        if self == Preset::V4v3Noise {
            c.sensors.noise_multiplier = 3.0;
        }
        c.name = self.name().to_string();
        c
    }
}

impl ScenarioConfig {
    /// The 4v3 benchmark (see the crate docs for how its numbers were calibrated).
    pub fn benchmark_4v3() -> Self {
        ScenarioConfig {
            name: "4v3".to_string(),
            swarm_id: "sim-swarm".to_string(),
            num_escorts: 4,
            num_attackers: 3,
            sea_size_m: 10_000.0,
            dt_s: 0.2,
            substeps: 1,
            layout: LayoutConfig::default(),
            opponent: OpponentConfig::default(),
            escort: BoatConfig {
                max_speed_mps: 17.0,
                accel_mps2: 1.5,
                brake_mps2: 3.0,
                max_turn_rate_dps: 15.0,
                full_turn_speed_mps: 3.0,
                radius_m: 6.0,
            },
            attacker: BoatConfig {
                max_speed_mps: 16.0,
                accel_mps2: 1.5,
                brake_mps2: 3.0,
                max_turn_rate_dps: 20.0,
                full_turn_speed_mps: 3.0,
                radius_m: 5.0,
            },
            hvu: HvuConfig {
                speed_mps: 6.0,
                radius_m: 25.0,
                accel_mps2: 0.3,
                time_limit_factor: 1.2,
                time_limit_s: None,
            },
            ocean: OceanConfig {
                max_current_mps: 0.6,
                noise_mps: 0.15,
            },
            sensors: SensorConfig {
                radar: RadarConfig {
                    range_m: 3_500.0,
                    detection_probability: 0.85,
                    position_sigma_m: 15.0,
                    position_sigma_per_m: 0.01,
                    velocity_sigma_mps: 1.5,
                    coast_scans: 10,
                },
                optical: OpticalConfig {
                    range_m: 800.0,
                    fov_deg: 120.0,
                    position_sigma_m: 2.0,
                    heading_sigma_deg: 2.0,
                    speed_sigma_mps: 0.3,
                },
                noise_multiplier: 1.0,
                chart: ChartConfig::STANDARD,
            },
            engagement: EngagementConfig {
                weapon_range_m: 600.0,
                damage_per_s: 3.0,
                damage_threshold: 100.0,
                intercept_radius_m: 100.0,
                single_neutralize_s: 45.0,
                double_neutralize_s: 8.0,
                double_team_angle_deg: 90.0,
                progress_decay_per_s: 0.1,
            },
            reward: RewardConfig {
                alpha: 1.0,
                beta: 0.5,
                gamma: 0.001,
                terminal: 1.0,
                neutralize_bonus: 0.5,
                obstacle_contact_penalty: 0.1,
            },
            spawn: SpawnConfig {
                attacker_min_range_m: 2_200.0,
                attacker_max_range_m: 3_200.0,
                attacker_sector_deg: 70.0,
                attacker_bearing_deg: None,
                attacker_area: Vec::new(),
                escort_offsets_m: Vec::new(),
                escort_formation_m: 350.0,
            },
            randomize: RandomizeConfig::default(),
        }
    }

    /// Checks every field once; [`crate::Env::new`] calls this.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn pos(field: &'static str, v: f32) -> Result<(), ConfigError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::Invalid {
                    field,
                    reason: "must be finite and > 0",
                })
            }
        }
        fn nonneg(field: &'static str, v: f32) -> Result<(), ConfigError> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(ConfigError::Invalid {
                    field,
                    reason: "must be finite and >= 0",
                })
            }
        }
        if self.num_escorts == 0 || self.num_escorts > 32 {
            return Err(ConfigError::Invalid {
                field: "num_escorts",
                reason: "must be in 1..=32",
            });
        }
        if self.num_attackers == 0 || self.num_attackers > 32 {
            return Err(ConfigError::Invalid {
                field: "num_attackers",
                reason: "must be in 1..=32",
            });
        }
        if self.substeps == 0 || self.substeps > 16 {
            return Err(ConfigError::Invalid {
                field: "substeps",
                reason: "must be in 1..=16",
            });
        }
        pos("sea_size_m", self.sea_size_m)?;
        pos("dt_s", self.dt_s)?;
        for (fields, b) in [
            (
                [
                    "escort.max_speed_mps",
                    "escort.accel_mps2",
                    "escort.brake_mps2",
                    "escort.max_turn_rate_dps",
                    "escort.full_turn_speed_mps",
                    "escort.radius_m",
                ],
                &self.escort,
            ),
            (
                [
                    "attacker.max_speed_mps",
                    "attacker.accel_mps2",
                    "attacker.brake_mps2",
                    "attacker.max_turn_rate_dps",
                    "attacker.full_turn_speed_mps",
                    "attacker.radius_m",
                ],
                &self.attacker,
            ),
        ] {
            let values = [
                b.max_speed_mps,
                b.accel_mps2,
                b.brake_mps2,
                b.max_turn_rate_dps,
                b.full_turn_speed_mps,
                b.radius_m,
            ];
            for (field, v) in fields.into_iter().zip(values) {
                pos(field, v)?;
            }
        }
        pos("hvu.speed_mps", self.hvu.speed_mps)?;
        pos("hvu.radius_m", self.hvu.radius_m)?;
        pos("hvu.accel_mps2", self.hvu.accel_mps2)?;
        if self.hvu.time_limit_factor.is_nan() || self.hvu.time_limit_factor < 1.0 {
            return Err(ConfigError::Invalid {
                field: "hvu.time_limit_factor",
                reason: "must be >= 1",
            });
        }
        if let Some(t) = self.hvu.time_limit_s {
            pos("hvu.time_limit_s", t)?;
        }
        if let Some([lo, hi]) = self.spawn.attacker_bearing_deg {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi && hi - lo <= 360.0) {
                return Err(ConfigError::Invalid {
                    field: "spawn.attacker_bearing_deg",
                    reason: "must be [min, max] with min <= max <= min + 360",
                });
            }
        }
        nonneg("ocean.max_current_mps", self.ocean.max_current_mps)?;
        nonneg("ocean.noise_mps", self.ocean.noise_mps)?;
        let chart = &self.sensors.chart;
        if chart.rays as usize > domain::Clearance::MAX_RAYS {
            return Err(ConfigError::Invalid {
                field: "sensors.chart.rays",
                reason: "must be at most domain::Clearance::MAX_RAYS (360)",
            });
        }
        if chart.rays > 0 {
            pos("sensors.chart.range_m", chart.range_m)?;
        }
        let r = &self.sensors.radar;
        pos("sensors.radar.range_m", r.range_m)?;
        if !(r.detection_probability > 0.0 && r.detection_probability <= 1.0) {
            return Err(ConfigError::Invalid {
                field: "sensors.radar.detection_probability",
                reason: "must be in (0, 1]",
            });
        }
        nonneg("sensors.radar.position_sigma_m", r.position_sigma_m)?;
        nonneg("sensors.radar.position_sigma_per_m", r.position_sigma_per_m)?;
        nonneg("sensors.radar.velocity_sigma_mps", r.velocity_sigma_mps)?;
        let o = &self.sensors.optical;
        pos("sensors.optical.range_m", o.range_m)?;
        if !(o.fov_deg > 0.0 && o.fov_deg <= 360.0) {
            return Err(ConfigError::Invalid {
                field: "sensors.optical.fov_deg",
                reason: "must be in (0, 360]",
            });
        }
        nonneg("sensors.optical.position_sigma_m", o.position_sigma_m)?;
        nonneg("sensors.optical.heading_sigma_deg", o.heading_sigma_deg)?;
        nonneg("sensors.optical.speed_sigma_mps", o.speed_sigma_mps)?;
        nonneg("sensors.noise_multiplier", self.sensors.noise_multiplier)?;
        let e = &self.engagement;
        pos("engagement.weapon_range_m", e.weapon_range_m)?;
        nonneg("engagement.damage_per_s", e.damage_per_s)?;
        pos("engagement.damage_threshold", e.damage_threshold)?;
        pos("engagement.intercept_radius_m", e.intercept_radius_m)?;
        pos("engagement.single_neutralize_s", e.single_neutralize_s)?;
        pos("engagement.double_neutralize_s", e.double_neutralize_s)?;
        nonneg("engagement.double_team_angle_deg", e.double_team_angle_deg)?;
        nonneg("engagement.progress_decay_per_s", e.progress_decay_per_s)?;
        let s = &self.spawn;
        pos("spawn.attacker_min_range_m", s.attacker_min_range_m)?;
        if s.attacker_max_range_m < s.attacker_min_range_m {
            return Err(ConfigError::Invalid {
                field: "spawn.attacker_max_range_m",
                reason: "must be >= attacker_min_range_m",
            });
        }
        pos("spawn.escort_formation_m", s.escort_formation_m)?;
        for (field, v) in [
            ("reward.alpha", self.reward.alpha),
            ("reward.beta", self.reward.beta),
            ("reward.gamma", self.reward.gamma),
            ("reward.terminal", self.reward.terminal),
            ("reward.neutralize_bonus", self.reward.neutralize_bonus),
            (
                "reward.obstacle_contact_penalty",
                self.reward.obstacle_contact_penalty,
            ),
        ] {
            if !v.is_finite() {
                return Err(ConfigError::Invalid {
                    field,
                    reason: "must be finite",
                });
            }
        }
        if let crate::opponents::OpponentConfig::Mix(mix) = &self.opponent {
            mix.validate()?;
        }
        self.randomize.validate()?;
        self.layout.validate()?;
        Ok(())
    }
}
