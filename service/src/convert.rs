//! The edge between protobuf and the domain: decodes and validates an
//! `ActRequest` into a [`domain::SwarmTick`] (every problem is an
//! INVALID_ARGUMENT naming the field) and encodes answers back.

use std::collections::HashSet;

use domain::{
    Action, AttackerKinematics, ContactKind, EscortObservation, FriendlyState, HvuState,
    Navigation, OpticalDetection, RadarTrack, SwarmMode, SwarmTick, Vec2,
};
use proto::policy::v1 as pb;

use crate::config::ServiceConfig;
use crate::error::ServiceError;

/// Longest accepted swarm or episode id, bytes.
pub const MAX_ID_BYTES: usize = 128;
/// Largest accepted magnitude of a position or velocity component, and of a
/// speed or damage (m, m/s, points): far beyond any real value, small enough
/// that differences, norms and squared norms of accepted values stay finite
/// in f32 (two finite positions near `f32::MAX` apart would overflow to
/// infinity in the encoding's relative positions and distances).
pub const MAX_MAGNITUDE: f32 = 1.0e7;
/// Largest accepted magnitude of a heading, rad (unwrapped headings are fine).
pub const MAX_HEADING: f32 = 1.0e4;

type Result<T> = std::result::Result<T, ServiceError>;

fn finite(field: &str, v: f32) -> Result<f32> {
    bounded(field, v, MAX_MAGNITUDE)
}

fn bounded(field: &str, v: f32, max: f32) -> Result<f32> {
    if !v.is_finite() {
        return Err(ServiceError::invalid(
            field,
            format!("must be finite, got {v}"),
        ));
    }
    if v.abs() > max {
        return Err(ServiceError::invalid(
            field,
            format!("must be within +-{max:e}, got {v:e}"),
        ));
    }
    Ok(v)
}

fn heading(field: &str, v: f32) -> Result<f32> {
    bounded(field, v, MAX_HEADING)
}

fn non_negative(field: &str, v: f32) -> Result<f32> {
    let v = finite(field, v)?;
    if v < 0.0 {
        return Err(ServiceError::invalid(
            field,
            format!("must be >= 0, got {v}"),
        ));
    }
    Ok(v)
}

fn vec2(field: &str, v: Option<&pb::Vec2>) -> Result<Vec2> {
    let v = v.ok_or_else(|| ServiceError::invalid(field, "is required"))?;
    Ok(Vec2::new(
        finite(&format!("{field}.x"), v.x)?,
        finite(&format!("{field}.y"), v.y)?,
    ))
}

fn id(field: &str, v: &str) -> Result<String> {
    if v.is_empty() {
        return Err(ServiceError::invalid(field, "must not be empty"));
    }
    if v.len() > MAX_ID_BYTES {
        return Err(ServiceError::invalid(
            field,
            format!("is {} bytes, at most {MAX_ID_BYTES} allowed", v.len()),
        ));
    }
    Ok(v.to_string())
}

fn at_most(field: &str, len: usize, max: usize) -> Result<()> {
    if len > max {
        return Err(ServiceError::invalid(
            field,
            format!("has {len} entries, at most {max} allowed"),
        ));
    }
    Ok(())
}

fn kind(field: &str, k: i32) -> Result<ContactKind> {
    Ok(match pb::ContactKind::try_from(k) {
        Ok(pb::ContactKind::Unknown) => ContactKind::Unknown,
        Ok(pb::ContactKind::Attacker) => ContactKind::Attacker,
        Ok(pb::ContactKind::Escort) => ContactKind::Escort,
        Ok(pb::ContactKind::Hvu) => ContactKind::Hvu,
        Err(_) => {
            return Err(ServiceError::invalid(
                field,
                format!("unknown contact kind {k}"),
            ))
        }
    })
}

fn escort(i: usize, e: &pb::EscortObservation, cfg: &ServiceConfig) -> Result<EscortObservation> {
    let f = |s: &str| format!("escorts[{i}].{s}");
    let nav = e
        .nav
        .as_ref()
        .ok_or_else(|| ServiceError::invalid(f("nav"), "is required"))?;
    at_most(&f("radar_tracks"), e.radar_tracks.len(), cfg.max_tracks)?;
    at_most(
        &f("optical_detections"),
        e.optical_detections.len(),
        cfg.max_tracks,
    )?;
    at_most(
        &f("friendlies"),
        e.friendlies.len(),
        cfg.max_escorts.saturating_sub(1),
    )?;
    Ok(EscortObservation {
        escort_id: e.escort_id,
        nav: Navigation {
            position: vec2(&f("nav.position"), nav.position.as_ref())?,
            heading: heading(&f("nav.heading"), nav.heading)?,
            speed: non_negative(&f("nav.speed"), nav.speed)?,
        },
        radar_tracks: e
            .radar_tracks
            .iter()
            .enumerate()
            .map(|(j, t)| {
                Ok(RadarTrack {
                    track_id: t.track_id,
                    position: vec2(
                        &f(&format!("radar_tracks[{j}].position")),
                        t.position.as_ref(),
                    )?,
                    velocity: vec2(
                        &f(&format!("radar_tracks[{j}].velocity")),
                        t.velocity.as_ref(),
                    )?,
                })
            })
            .collect::<Result<_>>()?,
        optical_detections: e
            .optical_detections
            .iter()
            .enumerate()
            .map(|(j, d)| {
                let g = |s: &str| f(&format!("optical_detections[{j}].{s}"));
                Ok(OpticalDetection {
                    position: vec2(&g("position"), d.position.as_ref())?,
                    heading: heading(&g("heading"), d.heading)?,
                    speed: non_negative(&g("speed"), d.speed)?,
                    kind: kind(&g("kind"), d.kind)?,
                })
            })
            .collect::<Result<_>>()?,
        friendlies: e
            .friendlies
            .iter()
            .enumerate()
            .map(|(j, fr)| {
                Ok(FriendlyState {
                    escort_id: fr.escort_id,
                    position: vec2(
                        &f(&format!("friendlies[{j}].position")),
                        fr.position.as_ref(),
                    )?,
                    velocity: vec2(
                        &f(&format!("friendlies[{j}].velocity")),
                        fr.velocity.as_ref(),
                    )?,
                })
            })
            .collect::<Result<_>>()?,
    })
}

/// Decodes and validates one request against the configured limits.
pub fn tick_from_request(req: &pb::ActRequest, cfg: &ServiceConfig) -> Result<SwarmTick> {
    let swarm_id = id("swarm_id", &req.swarm_id)?;
    let episode_id = id("episode_id", &req.episode_id)?;
    if !req.sim_time.is_finite() || req.sim_time < 0.0 {
        return Err(ServiceError::invalid(
            "sim_time",
            format!("must be finite and >= 0, got {}", req.sim_time),
        ));
    }
    if req.escorts.is_empty() {
        return Err(ServiceError::invalid(
            "escorts",
            "must hold at least one escort",
        ));
    }
    at_most("escorts", req.escorts.len(), cfg.max_escorts)?;
    at_most("attackers", req.attackers.len(), cfg.max_tracks)?;
    let mut seen = HashSet::with_capacity(req.escorts.len());
    for (i, e) in req.escorts.iter().enumerate() {
        if !seen.insert(e.escort_id) {
            return Err(ServiceError::invalid(
                format!("escorts[{i}].escort_id"),
                format!("duplicate escort id {}", e.escort_id),
            ));
        }
    }
    let escorts = req
        .escorts
        .iter()
        .enumerate()
        .map(|(i, e)| escort(i, e, cfg))
        .collect::<Result<_>>()?;
    let hvu = req
        .hvu
        .as_ref()
        .ok_or_else(|| ServiceError::invalid("hvu", "is required"))?;
    let hvu = HvuState {
        position: vec2("hvu.position", hvu.position.as_ref())?,
        heading: heading("hvu.heading", hvu.heading)?,
        speed: non_negative("hvu.speed", hvu.speed)?,
        damage: non_negative("hvu.damage", hvu.damage)?,
    };
    let attackers = req
        .attackers
        .iter()
        .enumerate()
        .map(|(i, a)| {
            Ok(AttackerKinematics {
                track_id: a.track_id,
                position: vec2(&format!("attackers[{i}].position"), a.position.as_ref())?,
                velocity: vec2(&format!("attackers[{i}].velocity"), a.velocity.as_ref())?,
            })
        })
        .collect::<Result<_>>()?;
    Ok(SwarmTick {
        swarm_id,
        episode_id,
        tick: req.tick,
        sim_time: req.sim_time,
        escorts,
        hvu,
        attackers,
    })
}

/// The protobuf form of a mode.
pub fn mode_to_proto(mode: SwarmMode) -> pb::SwarmMode {
    match mode {
        SwarmMode::Normal => pb::SwarmMode::Normal,
        SwarmMode::DefensiveOverride => pb::SwarmMode::DefensiveOverride,
        SwarmMode::OperatorHold => pb::SwarmMode::OperatorHold,
        SwarmMode::Fallback => pb::SwarmMode::Fallback,
    }
}

/// Encodes one answer.
pub fn response(
    tick: &SwarmTick,
    actions: &[Action],
    mode: SwarmMode,
    model_version: &str,
    server_compute_us: u32,
    window_fill: u32,
) -> pb::ActResponse {
    pb::ActResponse {
        swarm_id: tick.swarm_id.clone(),
        tick: tick.tick,
        actions: tick
            .escorts
            .iter()
            .zip(actions)
            .map(|(e, a)| {
                let a = a.clamped();
                pb::EscortAction {
                    escort_id: e.escort_id,
                    thrust: a.thrust,
                    rudder: a.rudder,
                }
            })
            .collect(),
        mode: mode_to_proto(mode) as i32,
        model_version: model_version.to_string(),
        server_compute_us,
        window_fill,
    }
}

/// The domain form of a request, encoded back to protobuf (used by clients
/// that start from simulator observations).
pub fn request_from_tick(t: &SwarmTick) -> pb::ActRequest {
    let v = |v: Vec2| Some(pb::Vec2 { x: v.x, y: v.y });
    pb::ActRequest {
        swarm_id: t.swarm_id.clone(),
        episode_id: t.episode_id.clone(),
        tick: t.tick,
        sim_time: t.sim_time,
        escorts: t
            .escorts
            .iter()
            .map(|e| pb::EscortObservation {
                escort_id: e.escort_id,
                nav: Some(pb::Navigation {
                    position: v(e.nav.position),
                    heading: e.nav.heading,
                    speed: e.nav.speed,
                }),
                radar_tracks: e
                    .radar_tracks
                    .iter()
                    .map(|r| pb::RadarTrack {
                        track_id: r.track_id,
                        position: v(r.position),
                        velocity: v(r.velocity),
                    })
                    .collect(),
                optical_detections: e
                    .optical_detections
                    .iter()
                    .map(|d| pb::OpticalDetection {
                        position: v(d.position),
                        heading: d.heading,
                        speed: d.speed,
                        kind: match d.kind {
                            ContactKind::Unknown => pb::ContactKind::Unknown,
                            ContactKind::Attacker => pb::ContactKind::Attacker,
                            ContactKind::Escort => pb::ContactKind::Escort,
                            ContactKind::Hvu => pb::ContactKind::Hvu,
                        } as i32,
                    })
                    .collect(),
                friendlies: e
                    .friendlies
                    .iter()
                    .map(|f| pb::FriendlyState {
                        escort_id: f.escort_id,
                        position: v(f.position),
                        velocity: v(f.velocity),
                    })
                    .collect(),
            })
            .collect(),
        hvu: Some(pb::HvuState {
            position: v(t.hvu.position),
            heading: t.hvu.heading,
            speed: t.hvu.speed,
            damage: t.hvu.damage,
        }),
        attackers: t
            .attackers
            .iter()
            .map(|a| pb::AttackerKinematics {
                track_id: a.track_id,
                position: v(a.position),
                velocity: v(a.velocity),
            })
            .collect(),
    }
}
