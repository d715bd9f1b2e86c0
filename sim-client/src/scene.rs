//! The Foxglove view of an episode: `foxglove.SceneUpdate` messages for the
//! 3D panel, in the `world` frame (x east, y north, metres, z up). The chart
//! (obstacles, HVU route) is sent once per episode; every tick replaces the
//! boats (heading arrows, the attackers' weapon range around the HVU, escort
//! optical wedges and radar footprints, attackers greyed when neutralized)
//! and a status label; every two seconds, the boats' recent trails.

use std::collections::VecDeque;

use proto::foxglove as fg;
use proto::policy::v1 as pb;
use proto::sim::v1 as rec;

/// The frame every entity is drawn in.
pub const FRAME: &str = "world";

/// Ticks between trail points (trails are re-sent only then).
const TRAIL_EVERY: u64 = 10;
/// Trail points kept per boat (with `TRAIL_EVERY` 10 at 5 Hz: the last 60 s).
const TRAIL_LEN: usize = 30;

fn ts(ns: u64) -> Option<prost_types::Timestamp> {
    Some(prost_types::Timestamp {
        seconds: (ns / 1_000_000_000) as i64,
        nanos: (ns % 1_000_000_000) as i32,
    })
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<fg::Color> {
    Some(fg::Color { r, g, b, a })
}

fn pose(x: f32, y: f32, z: f64, heading: f32) -> Option<fg::Pose> {
    let h = heading as f64 / 2.0;
    Some(fg::Pose {
        position: Some(fg::Vector3 {
            x: x as f64,
            y: y as f64,
            z,
        }),
        orientation: Some(fg::Quaternion {
            x: 0.0,
            y: 0.0,
            z: h.sin(),
            w: h.cos(),
        }),
    })
}

/// Where the episode's attackers could spawn (`sim::scenario::spawn_area`),
/// from the scenario recorded with it; nothing for a file written before
/// the scenario was recorded.
pub(crate) fn spawn_area(s: &rec::EpisodeStart) -> Vec<Vec<[f32; 2]>> {
    let Ok(cfg) = serde_json::from_str::<sim::ScenarioConfig>(&s.scenario_config_json) else {
        return Vec::new();
    };
    let (Some(first), Some(last)) = (s.hvu_path.first(), s.hvu_path.last()) else {
        return Vec::new();
    };
    let travel = (last.y - first.y).atan2(last.x - first.x);
    sim::scenario::spawn_area(&cfg, [first.x, first.y], travel)
}

fn p3(x: f32, y: f32, z: f64) -> fg::Point3 {
    fg::Point3 {
        x: x as f64,
        y: y as f64,
        z,
    }
}

fn xy(p: &Option<rec::Point>) -> (f32, f32) {
    p.as_ref().map_or((0.0, 0.0), |p| (p.x, p.y))
}

fn line(
    kind: fg::line_primitive::Type,
    points: Vec<fg::Point3>,
    thickness: f64,
    c: Option<fg::Color>,
) -> fg::LinePrimitive {
    fg::LinePrimitive {
        r#type: kind as i32,
        pose: pose(0.0, 0.0, 0.0, 0.0),
        thickness,
        scale_invariant: true,
        points,
        color: c,
        colors: Vec::new(),
        indices: Vec::new(),
    }
}

/// A flat translucent disc of radius `r` (a range footprint): one cylinder,
/// far smaller on the wire than a ring of line points.
fn disc(cx: f32, cy: f32, r: f32, z: f64, c: Option<fg::Color>) -> fg::CylinderPrimitive {
    fg::CylinderPrimitive {
        pose: pose(cx, cy, z, 0.0),
        size: Some(fg::Vector3 {
            x: 2.0 * r as f64,
            y: 2.0 * r as f64,
            z: 0.2,
        }),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: c,
    }
}

fn wedge(cx: f32, cy: f32, heading: f32, r: f32, fov_deg: f32) -> Vec<fg::Point3> {
    let half = fov_deg.to_radians() / 2.0;
    let mut pts = vec![p3(cx, cy, 0.0)];
    for i in 0..=12 {
        let a = heading - half + 2.0 * half * i as f32 / 12.0;
        pts.push(p3(cx + r * a.cos(), cy + r * a.sin(), 0.0));
    }
    pts
}

fn arrow(x: f32, y: f32, heading: f32, len: f64, c: Option<fg::Color>) -> fg::ArrowPrimitive {
    fg::ArrowPrimitive {
        pose: pose(x, y, 2.0, heading),
        shaft_length: len * 0.6,
        shaft_diameter: len * 0.15,
        head_length: len * 0.4,
        head_diameter: len * 0.4,
        color: c,
    }
}

fn text(x: f32, y: f32, s: String, c: Option<fg::Color>) -> fg::TextPrimitive {
    fg::TextPrimitive {
        pose: pose(x, y, 5.0, 0.0),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: c,
        text: s,
    }
}

fn entity(id: String, stamp: u64) -> fg::SceneEntity {
    fg::SceneEntity {
        timestamp: ts(stamp),
        frame_id: FRAME.to_string(),
        id,
        lifetime: None,
        frame_locked: false,
        ..Default::default()
    }
}

/// Builds one episode's scene updates; keeps the boats' recent trails.
pub struct SceneBuilder {
    start: rec::EpisodeStart,
    trails: Vec<VecDeque<fg::Point3>>,
}

impl SceneBuilder {
    /// A builder for the episode that `start` describes.
    pub fn new(start: rec::EpisodeStart) -> SceneBuilder {
        let boats = 1 + start.num_escorts as usize + start.num_attackers as usize;
        SceneBuilder {
            start,
            trails: vec![VecDeque::new(); boats],
        }
    }

    /// The first update of the episode: clears the previous episode's
    /// entities and draws the chart (obstacles and the HVU route).
    pub fn chart(&self, stamp: u64) -> fg::SceneUpdate {
        let s = &self.start;
        let mut chart = entity("chart".to_string(), stamp);
        chart.metadata = vec![
            fg::KeyValuePair {
                key: "episode_id".into(),
                value: s.episode_id.clone(),
            },
            fg::KeyValuePair {
                key: "opponent".into(),
                value: s.opponent.clone(),
            },
            fg::KeyValuePair {
                key: "controller".into(),
                value: s.controller.clone(),
            },
        ];
        let land = color(0.55, 0.45, 0.3, 1.0);
        for o in &s.obstacles {
            let (cx, cy) = xy(&o.center);
            if o.polygon.is_empty() {
                chart.cylinders.push(fg::CylinderPrimitive {
                    pose: pose(cx, cy, 0.0, 0.0),
                    size: Some(fg::Vector3 {
                        x: 2.0 * o.radius_m as f64,
                        y: 2.0 * o.radius_m as f64,
                        z: 4.0,
                    }),
                    bottom_scale: 1.0,
                    top_scale: 1.0,
                    color: land,
                });
            } else {
                let pts = o.polygon.iter().map(|p| p3(p.x, p.y, 0.0)).collect();
                chart
                    .lines
                    .push(line(fg::line_primitive::Type::LineLoop, pts, 3.0, land));
            }
        }
        for ring in spawn_area(s) {
            let pts = ring.iter().map(|p| p3(p[0], p[1], 0.0)).collect();
            chart.lines.push(line(
                fg::line_primitive::Type::LineLoop,
                pts,
                1.0,
                color(0.85, 0.2, 0.2, 0.6),
            ));
        }
        let route = s.hvu_path.iter().map(|p| p3(p.x, p.y, 0.0)).collect();
        chart.lines.push(line(
            fg::line_primitive::Type::LineStrip,
            route,
            1.5,
            color(0.4, 0.4, 0.8, 0.8),
        ));
        fg::SceneUpdate {
            deletions: vec![fg::SceneEntityDeletion {
                timestamp: ts(stamp),
                r#type: fg::scene_entity_deletion::Type::All as i32,
                id: String::new(),
            }],
            entities: vec![chart],
        }
    }

    /// The policy's attention behind an answer, over the observation
    /// `req` it weighed (`None` when the answer carries none): per escort
    /// an `attention/{id}` entity of lines from the escort to each entity
    /// it weighs, width and opacity by its share of the escort's attention
    /// (weight within its set times the set's modality weight; radar
    /// amber, optical cyan, friendly green, threat magenta), and its
    /// modality weights as text. Each lives one tick, so a tick without
    /// attention leaves none drawn.
    pub fn attention(
        &self,
        req: &pb::ActRequest,
        resp: &pb::ActResponse,
        stamp: u64,
    ) -> Option<fg::SceneUpdate> {
        if resp.attention.is_empty() {
            return None;
        }
        let tick_ns = (f64::from(self.start.dt_s) * 1e9).round() as u64;
        let mut entities = Vec::new();
        for a in &resp.attention {
            let Some(me) = req
                .escorts
                .iter()
                .find(|e| e.escort_id == a.escort_id)
                .and_then(|e| e.nav.as_ref()?.position)
            else {
                continue;
            };
            let mut e = entity(format!("attention/{}", a.escort_id), stamp);
            e.lifetime = Some(prost_types::Duration {
                seconds: (tick_ns / 1_000_000_000) as i64,
                nanos: (tick_ns % 1_000_000_000) as i32,
            });
            let shares = crate::attention::shares(a);
            let top = shares
                .iter()
                .map(|(_, s)| *s)
                .fold(f32::MIN_POSITIVE, f32::max);
            for (entity, share) in &shares {
                let Some((x, y)) = crate::attention::locate(req, a.escort_id, entity) else {
                    continue;
                };
                let rel = f64::from(share / top);
                let (r, g, b) = crate::attention::entity_rgb(entity.kind);
                e.lines.push(line(
                    fg::line_primitive::Type::LineStrip,
                    vec![p3(me.x, me.y, 1.5), p3(x, y, 1.5)],
                    1.0 + 5.0 * rel,
                    color(
                        f64::from(r) / 255.0,
                        f64::from(g) / 255.0,
                        f64::from(b) / 255.0,
                        0.2 + 0.8 * rel,
                    ),
                ));
            }
            let m = crate::attention::modality_weights(a);
            let label = domain::MODALITY_NAMES
                .iter()
                .zip(m)
                .map(|(name, w)| format!("{name} {w:.2}"))
                .collect::<Vec<_>>()
                .join("  ");
            e.texts
                .push(text(me.x, me.y - 60.0, label, color(0.85, 0.85, 0.85, 1.0)));
            entities.push(e);
        }
        Some(fg::SceneUpdate {
            deletions: Vec::new(),
            entities,
        })
    }

    /// The boats at one tick; every `TRAIL_EVERY` ticks also their trails
    /// (separate entities, so the other ticks stay small).
    pub fn tick(&mut self, t: &rec::WorldTruth, stamp: u64) -> fg::SceneUpdate {
        let s = &self.start;
        let sensors = s.sensors.unwrap_or_default();
        let mut entities = Vec::new();
        let mut boats: Vec<(String, f32, f32, Option<fg::Color>)> = Vec::new();

        // HVU: hull, the attackers' weapon range around it, a status label.
        let hvu = t.hvu.unwrap_or_default();
        let (hx, hy) = xy(&hvu.position);
        let blue = color(0.15, 0.35, 0.9, 1.0);
        let mut e = entity("hvu".into(), stamp);
        e.cubes.push(fg::CubePrimitive {
            pose: pose(hx, hy, 3.0, hvu.heading),
            size: Some(fg::Vector3 {
                x: 60.0,
                y: 20.0,
                z: 6.0,
            }),
            color: blue,
        });
        e.cylinders.push(disc(
            hx,
            hy,
            s.weapon_range_m,
            0.2,
            color(0.9, 0.2, 0.2, 0.15),
        ));
        e.texts.push(text(
            hx,
            hy + 80.0,
            format!(
                "HVU damage {:.0}/{:.0}  t={:.1}s",
                t.hvu_damage, s.damage_threshold, t.sim_time
            ),
            color(1.0, 1.0, 1.0, 1.0),
        ));
        entities.push(e);
        boats.push(("hvu".into(), hx, hy, blue));

        // Escorts: heading arrow, optical wedge, radar footprint.
        let green = color(0.1, 0.75, 0.3, 1.0);
        for (i, b) in t.escorts.iter().enumerate() {
            let (x, y) = xy(&b.position);
            let mut e = entity(format!("escort/{i}"), stamp);
            e.arrows.push(arrow(x, y, b.heading, 60.0, green));
            e.lines.push(line(
                fg::line_primitive::Type::LineLoop,
                wedge(
                    x,
                    y,
                    b.heading,
                    sensors.optical_range_m,
                    sensors.optical_fov_deg,
                ),
                1.0,
                color(0.1, 0.75, 0.3, 0.5),
            ));
            e.cylinders.push(disc(
                x,
                y,
                sensors.radar_range_m,
                0.1,
                color(0.1, 0.75, 0.3, 0.04),
            ));
            entities.push(e);
            boats.push((format!("escort/{i}"), x, y, green));
        }

        // Attackers: red, orange while double-teamed, grey once neutralized.
        for (j, a) in t.attackers.iter().enumerate() {
            let b = a.boat.unwrap_or_default();
            let (x, y) = xy(&b.position);
            let c = if !a.alive {
                color(0.5, 0.5, 0.5, 0.8)
            } else if a.double_teamed {
                color(1.0, 0.6, 0.0, 1.0)
            } else {
                color(0.9, 0.15, 0.15, 1.0)
            };
            let mut e = entity(format!("attacker/{j}"), stamp);
            e.arrows.push(arrow(x, y, b.heading, 60.0, c));
            let label = if a.alive {
                format!("A{j} {:.0}%", 100.0 * a.progress)
            } else {
                format!("A{j} neutralized")
            };
            e.texts.push(text(x, y + 50.0, label, c));
            entities.push(e);
            boats.push((format!("attacker/{j}"), x, y, color(0.9, 0.15, 0.15, 1.0)));
        }

        if t.tick.is_multiple_of(TRAIL_EVERY) {
            for (k, (id, x, y, c)) in boats.into_iter().enumerate() {
                let Some(tr) = self.trails.get_mut(k) else {
                    break;
                };
                tr.push_back(p3(x, y, 0.0));
                if tr.len() > TRAIL_LEN {
                    tr.pop_front();
                }
                let mut e = entity(format!("trail/{id}"), stamp);
                e.lines.push(line(
                    fg::line_primitive::Type::LineStrip,
                    tr.iter().cloned().collect(),
                    1.5,
                    c,
                ));
                entities.push(e);
            }
        }
        fg::SceneUpdate {
            deletions: Vec::new(),
            entities,
        }
    }
}
