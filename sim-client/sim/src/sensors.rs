//! The escorts' sensors and the swarm picture: radar (long range, 360 degrees,
//! coarse position and velocity, no type, detection probability below 1, stable
//! per-escort track ids), optical (short range, field of view around own heading,
//! precise position, heading, speed and type), both needing line of sight past
//! the obstacles, the datalink (friendly states), and the fused attacker picture
//! written into `SwarmTick::attackers`.
//!
//! Radar returns are IFF-correlated: the radar picture carries only contacts
//! that answer no friendly interrogation (the attackers); escorts and the HVU
//! reach the swarm over the datalink instead. Association of measurements to
//! attackers is ideal (the simulator knows which boat produced a return); the
//! noise, missed scans, occlusion and track-id churn are what the policy has to
//! cope with. Rays are cast only for contacts already inside a sensor's range
//! (and field of view, for optical), which keeps the cost per tick small.

use domain::{
    ContactKind, EscortObservation, FriendlyState, Navigation, OpticalDetection, RadarTrack,
    SwarmTick,
};
use parry2d::math::Vector as V2;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use crate::config::ScenarioConfig;
use crate::world::{dv, hvu_state, World};

/// Sensor state carried across ticks (track ids) plus per-tick scratch space.
#[derive(Debug, Clone)]
pub(crate) struct Sensors {
    rng: StdRng,
    n: usize,
    m: usize,
    /// Radar track id per (escort, attacker); 0 = no track.
    radar_id: Vec<u32>,
    radar_miss: Vec<u32>,
    next_radar_id: Vec<u32>,
    fused_id: Vec<u32>,
    fused_miss: Vec<u32>,
    next_fused_id: u32,
    acc_pos: Vec<V2>,
    acc_vel: Vec<V2>,
    acc_n: Vec<u32>,
    optical: Vec<Option<(V2, V2)>>,
}

impl Sensors {
    pub(crate) fn new(n: usize, m: usize) -> Sensors {
        Sensors {
            rng: StdRng::seed_from_u64(0),
            n,
            m,
            radar_id: vec![0; n * m],
            radar_miss: vec![0; n * m],
            next_radar_id: vec![1; n],
            fused_id: vec![0; m],
            fused_miss: vec![0; m],
            next_fused_id: 1,
            acc_pos: vec![V2::ZERO; m],
            acc_vel: vec![V2::ZERO; m],
            acc_n: vec![0; m],
            optical: vec![None; m],
        }
    }

    pub(crate) fn reset(&mut self, seed: u64) {
        *self = Sensors {
            rng: StdRng::seed_from_u64(seed),
            ..Sensors::new(self.n, self.m)
        };
    }

    /// A new random stream for the noise and detections still to come;
    /// tracks and their ids are kept.
    pub(crate) fn reseed(&mut self, seed: u64) {
        self.rng = StdRng::seed_from_u64(seed);
    }

    fn gauss(&mut self) -> f32 {
        self.rng.sample(StandardNormal)
    }

    /// Writes the swarm's observation of `world` into `obs` (reusing its buffers).
    pub(crate) fn observe(&mut self, cfg: &ScenarioConfig, world: &World, obs: &mut SwarmTick) {
        let (n, m) = (self.n, self.m);
        obs.tick = world.tick;
        obs.sim_time = world.tick as f64 * cfg.dt_s as f64;
        obs.hvu = hvu_state(&world.hvu);
        if obs.escorts.len() != n {
            obs.escorts.resize_with(n, EscortObservation::default);
        }
        let mult = cfg.sensors.noise_multiplier;
        let radar = cfg.sensors.radar;
        let opt = cfg.sensors.optical;
        let cos_half_fov = opt.cos_half_fov();
        let map = &world.map;
        for j in 0..m {
            self.acc_pos[j] = V2::ZERO;
            self.acc_vel[j] = V2::ZERO;
            self.acc_n[j] = 0;
            self.optical[j] = None;
        }

        for e in 0..n {
            let me = world.escorts[e];
            let mut eo = std::mem::take(&mut obs.escorts[e]);
            eo.escort_id = e as u32;
            eo.nav = Navigation {
                position: dv(me.position),
                heading: me.heading,
                speed: me.velocity.length(),
            };
            eo.friendlies.clear();
            eo.friendlies.extend(
                world
                    .escorts
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| *k != e)
                    .map(|(k, f)| FriendlyState {
                        escort_id: k as u32,
                        position: dv(f.position),
                        velocity: dv(f.velocity),
                    }),
            );

            // The chart: exact, no random draw.
            let chart = cfg.sensors.chart;
            if chart.rays > 0 {
                let c = eo.clearance.get_or_insert_with(Default::default);
                c.range_m = chart.range_m;
                map.clearance_scan(
                    me.position,
                    me.heading,
                    chart.rays as usize,
                    chart.range_m,
                    &mut c.distances_m,
                );
            } else {
                eo.clearance = None;
            }

            // Radar.
            eo.radar_tracks.clear();
            for (j, at) in world.attackers.iter().enumerate() {
                let slot = e * m + j;
                if !at.alive {
                    self.radar_id[slot] = 0;
                    continue;
                }
                let rel = at.boat.position - me.position;
                let d = rel.length();
                let seen = d <= radar.range_m
                    && !map.line_blocked(me.position, at.boat.position)
                    && self.rng.random::<f32>() < radar.detection_probability;
                if !seen {
                    if self.radar_id[slot] != 0 {
                        self.radar_miss[slot] += 1;
                        if self.radar_miss[slot] > radar.coast_scans {
                            self.radar_id[slot] = 0;
                        }
                    }
                    continue;
                }
                if self.radar_id[slot] == 0 {
                    self.radar_id[slot] = self.next_radar_id[e];
                    self.next_radar_id[e] += 1;
                }
                self.radar_miss[slot] = 0;
                let sp = (radar.position_sigma_m + radar.position_sigma_per_m * d) * mult;
                let sv = radar.velocity_sigma_mps * mult;
                let p = at.boat.position + V2::new(self.gauss(), self.gauss()) * sp;
                let v = at.boat.velocity + V2::new(self.gauss(), self.gauss()) * sv;
                self.acc_pos[j] += p;
                self.acc_vel[j] += v;
                self.acc_n[j] += 1;
                eo.radar_tracks.push(RadarTrack {
                    track_id: self.radar_id[slot],
                    position: dv(p),
                    velocity: dv(v),
                });
            }

            // Optical: attackers, other escorts, the HVU.
            eo.optical_detections.clear();
            let fwd = V2::from_angle(me.heading);
            let targets = world
                .attackers
                .iter()
                .enumerate()
                .filter(|(_, a)| a.alive)
                .map(|(j, a)| (a.boat, ContactKind::Attacker, Some(j)))
                .chain(
                    world
                        .escorts
                        .iter()
                        .enumerate()
                        .filter(|(k, _)| *k != e)
                        .map(|(_, b)| (*b, ContactKind::Escort, None)),
                )
                .chain(std::iter::once((world.hvu.boat, ContactKind::Hvu, None)));
            for (b, kind, attacker) in targets {
                let rel = b.position - me.position;
                let d = rel.length();
                if d > opt.range_m || d < 1e-3 || rel.dot(fwd) < cos_half_fov * d {
                    continue;
                }
                if map.line_blocked(me.position, b.position) {
                    continue;
                }
                let p = b.position
                    + V2::new(self.gauss(), self.gauss()) * (opt.position_sigma_m * mult);
                let heading = domain::wrap_angle(
                    b.heading + self.gauss() * opt.heading_sigma_deg.to_radians() * mult,
                );
                let speed = (b.speed + self.gauss() * opt.speed_sigma_mps * mult).max(0.0);
                if let Some(j) = attacker {
                    if self.optical[j].is_none() {
                        self.optical[j] = Some((p, V2::from_angle(heading) * speed));
                    }
                }
                eo.optical_detections.push(OpticalDetection {
                    position: dv(p),
                    heading,
                    speed,
                    kind,
                });
            }
            obs.escorts[e] = eo;
        }

        // The fused picture: optical where any escort has it, else the mean of the
        // radar returns; stable fused ids that survive short gaps.
        obs.attackers.clear();
        for (j, at) in world.attackers.iter().enumerate() {
            if !at.alive {
                self.fused_id[j] = 0;
                continue;
            }
            let est = if let Some(o) = self.optical[j] {
                Some(o)
            } else if self.acc_n[j] > 0 {
                let k = self.acc_n[j] as f32;
                Some((self.acc_pos[j] / k, self.acc_vel[j] / k))
            } else {
                None
            };
            match est {
                Some((p, v)) => {
                    if self.fused_id[j] == 0 {
                        self.fused_id[j] = self.next_fused_id;
                        self.next_fused_id += 1;
                    }
                    self.fused_miss[j] = 0;
                    obs.attackers.push(domain::AttackerKinematics {
                        track_id: self.fused_id[j],
                        position: dv(p),
                        velocity: dv(v),
                    });
                }
                None => {
                    if self.fused_id[j] != 0 {
                        self.fused_miss[j] += 1;
                        if self.fused_miss[j] > radar.coast_scans {
                            self.fused_id[j] = 0;
                        }
                    }
                }
            }
        }
    }
}
