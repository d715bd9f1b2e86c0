//! `picket.policy.v1` and the domain, both ways: decodes and validates an
//! `ActRequest` into a [`domain::SwarmTick`] against the [`Limits`] (every
//! problem is an [`Invalid`] naming the field) and the fleet's tasking
//! beside it ([`tasking_request`]), encodes ticks and answers
//! back, and reads answers into domain actions (what clients apply).

use std::collections::HashSet;

use domain::tactics::{Task, Tasking};
use domain::{
    Action, AttackerKinematics, AttendedEntity, AttentionRequest, Clearance, ContactKind,
    EntityKind, EscortAttention, EscortObservation, FriendlyState, HvuState, Navigation,
    OpticalDetection, RadarTrack, SwarmMode, SwarmTick, Vec2,
};
use proto::policy::v1 as pb;

use crate::Limits;

/// A request that is malformed: the offending field and what is wrong with
/// it. INVALID_ARGUMENT on the wire.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct Invalid {
    /// Path of the field, e.g. `escorts[2].nav.heading`.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

impl Invalid {
    /// `field` is wrong for `reason`.
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// The gRPC status code of a malformed request.
    pub fn code(&self) -> tonic::Code {
        tonic::Code::InvalidArgument
    }
}

impl From<Invalid> for tonic::Status {
    fn from(e: Invalid) -> Self {
        tonic::Status::new(e.code(), e.to_string())
    }
}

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

type Result<T> = std::result::Result<T, Invalid>;

/// The path of a field (`escorts[2].nav.heading`), built only when an error
/// names it: a valid request formats no string.
type Field<'a> = &'a dyn Fn() -> String;

fn finite(field: Field, v: f32) -> Result<f32> {
    bounded(field, v, MAX_MAGNITUDE)
}

fn bounded(field: Field, v: f32, max: f32) -> Result<f32> {
    if !v.is_finite() {
        return Err(Invalid::new(field(), format!("must be finite, got {v}")));
    }
    if v.abs() > max {
        return Err(Invalid::new(
            field(),
            format!("must be within +-{max:e}, got {v:e}"),
        ));
    }
    Ok(v)
}

fn heading(field: Field, v: f32) -> Result<f32> {
    bounded(field, v, MAX_HEADING)
}

fn non_negative(field: Field, v: f32) -> Result<f32> {
    let v = finite(field, v)?;
    if v < 0.0 {
        return Err(Invalid::new(field(), format!("must be >= 0, got {v}")));
    }
    Ok(v)
}

fn vec2(field: Field, v: Option<&pb::Vec2>) -> Result<Vec2> {
    let v = v.ok_or_else(|| Invalid::new(field(), "is required"))?;
    Ok(Vec2::new(
        finite(&|| format!("{}.x", field()), v.x)?,
        finite(&|| format!("{}.y", field()), v.y)?,
    ))
}

fn id(field: &str, v: &str) -> Result<String> {
    if v.is_empty() {
        return Err(Invalid::new(field, "must not be empty"));
    }
    if v.len() > MAX_ID_BYTES {
        return Err(Invalid::new(
            field,
            format!("is {} bytes, at most {MAX_ID_BYTES} allowed", v.len()),
        ));
    }
    Ok(v.to_string())
}

fn at_most(field: Field, len: usize, max: usize) -> Result<()> {
    if len > max {
        return Err(Invalid::new(
            field(),
            format!("has {len} entries, at most {max} allowed"),
        ));
    }
    Ok(())
}

fn kind(field: Field, k: i32) -> Result<ContactKind> {
    Ok(match pb::ContactKind::try_from(k) {
        Ok(pb::ContactKind::Unknown) => ContactKind::Unknown,
        Ok(pb::ContactKind::Attacker) => ContactKind::Attacker,
        Ok(pb::ContactKind::Escort) => ContactKind::Escort,
        Ok(pb::ContactKind::Hvu) => ContactKind::Hvu,
        Err(_) => return Err(Invalid::new(field(), format!("unknown contact kind {k}"))),
    })
}

/// A fixed field name.
fn named(name: &'static str) -> impl Fn() -> String {
    move || name.to_string()
}

fn escort(i: usize, e: &pb::EscortObservation, limits: &Limits) -> Result<EscortObservation> {
    let f = |s: &'static str| move || format!("escorts[{i}].{s}");
    let nav = e
        .nav
        .as_ref()
        .ok_or_else(|| Invalid::new(f("nav")(), "is required"))?;
    at_most(&f("radar_tracks"), e.radar_tracks.len(), limits.max_tracks)?;
    at_most(
        &f("optical_detections"),
        e.optical_detections.len(),
        limits.max_tracks,
    )?;
    at_most(
        &f("friendlies"),
        e.friendlies.len(),
        limits.max_escorts.saturating_sub(1),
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
                let g = |s: &'static str| move || format!("escorts[{i}].radar_tracks[{j}].{s}");
                Ok(RadarTrack {
                    track_id: t.track_id,
                    position: vec2(&g("position"), t.position.as_ref())?,
                    velocity: vec2(&g("velocity"), t.velocity.as_ref())?,
                })
            })
            .collect::<Result<_>>()?,
        optical_detections: e
            .optical_detections
            .iter()
            .enumerate()
            .map(|(j, d)| {
                let g =
                    |s: &'static str| move || format!("escorts[{i}].optical_detections[{j}].{s}");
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
                let g = |s: &'static str| move || format!("escorts[{i}].friendlies[{j}].{s}");
                Ok(FriendlyState {
                    escort_id: fr.escort_id,
                    position: vec2(&g("position"), fr.position.as_ref())?,
                    velocity: vec2(&g("velocity"), fr.velocity.as_ref())?,
                })
            })
            .collect::<Result<_>>()?,
        clearance: e.clearance.as_ref().map(|c| clearance(i, c)).transpose()?,
    })
}

/// Longest accepted chart ray, m.
pub const MAX_CLEARANCE_RANGE_M: f32 = 10_000.0;

/// One escort's chart: 1 to `domain::Clearance::MAX_RAYS` rays, a finite
/// range in (0, 10 km], every distance finite and in `[0, range_m]`.
fn clearance(i: usize, c: &pb::Clearance) -> Result<Clearance> {
    let range = c.range_m;
    if !(range.is_finite() && range > 0.0 && range <= MAX_CLEARANCE_RANGE_M) {
        return Err(Invalid::new(
            format!("escorts[{i}].clearance.range_m"),
            format!("must be finite and in (0, {MAX_CLEARANCE_RANGE_M}], got {range}"),
        ));
    }
    if c.distances_m.is_empty() {
        return Err(Invalid::new(
            format!("escorts[{i}].clearance.distances_m"),
            "must have at least one ray (send no clearance for no chart)",
        ));
    }
    at_most(
        &|| format!("escorts[{i}].clearance.distances_m"),
        c.distances_m.len(),
        Clearance::MAX_RAYS,
    )?;
    for (j, &d) in c.distances_m.iter().enumerate() {
        if !(d.is_finite() && (0.0..=range).contains(&d)) {
            return Err(Invalid::new(
                format!("escorts[{i}].clearance.distances_m[{j}]"),
                format!("must be finite and in [0, range_m = {range}], got {d}"),
            ));
        }
    }
    Ok(Clearance {
        range_m: range,
        distances_m: c.distances_m.clone(),
    })
}

/// Decodes and validates one request against the configured limits.
pub fn tick_from_request(req: &pb::ActRequest, limits: &Limits) -> Result<SwarmTick> {
    let swarm_id = id("swarm_id", &req.swarm_id)?;
    let episode_id = id("episode_id", &req.episode_id)?;
    if !req.sim_time.is_finite() || req.sim_time < 0.0 {
        return Err(Invalid::new(
            "sim_time",
            format!("must be finite and >= 0, got {}", req.sim_time),
        ));
    }
    if req.escorts.is_empty() {
        return Err(Invalid::new("escorts", "must hold at least one escort"));
    }
    at_most(&named("escorts"), req.escorts.len(), limits.max_escorts)?;
    at_most(&named("attackers"), req.attackers.len(), limits.max_tracks)?;
    let mut seen = HashSet::with_capacity(req.escorts.len());
    for (i, e) in req.escorts.iter().enumerate() {
        if !seen.insert(e.escort_id) {
            return Err(Invalid::new(
                format!("escorts[{i}].escort_id"),
                format!("duplicate escort id {}", e.escort_id),
            ));
        }
    }
    let escorts = req
        .escorts
        .iter()
        .enumerate()
        .map(|(i, e)| escort(i, e, limits))
        .collect::<Result<_>>()?;
    let hvu = req
        .hvu
        .as_ref()
        .ok_or_else(|| Invalid::new("hvu", "is required"))?;
    let hvu = HvuState {
        position: vec2(&named("hvu.position"), hvu.position.as_ref())?,
        heading: heading(&named("hvu.heading"), hvu.heading)?,
        speed: non_negative(&named("hvu.speed"), hvu.speed)?,
        damage: non_negative(&named("hvu.damage"), hvu.damage)?,
    };
    let attackers = req
        .attackers
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let g = |s: &'static str| move || format!("attackers[{i}].{s}");
            Ok(AttackerKinematics {
                track_id: a.track_id,
                position: vec2(&g("position"), a.position.as_ref())?,
                velocity: vec2(&g("velocity"), a.velocity.as_ref())?,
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

/// What the request asks to be told of the policy's attention (`None`:
/// nothing). `top_entities` 0 is [`AttentionRequest::DEFAULT_TOP_ENTITIES`];
/// above [`AttentionRequest::MAX_TOP_ENTITIES`] the request is invalid.
pub fn attention_request(req: &pb::ActRequest) -> Result<Option<AttentionRequest>> {
    let Some(a) = &req.attention else {
        return Ok(None);
    };
    let top = match a.top_entities as usize {
        0 => AttentionRequest::DEFAULT_TOP_ENTITIES,
        n if n > AttentionRequest::MAX_TOP_ENTITIES => {
            return Err(Invalid::new(
                "attention.top_entities",
                format!(
                    "{n} entities per set asked, at most {} (0 for {})",
                    AttentionRequest::MAX_TOP_ENTITIES,
                    AttentionRequest::DEFAULT_TOP_ENTITIES
                ),
            ))
        }
        n => n,
    };
    Ok(Some(AttentionRequest {
        top_entities: top,
        per_head: a.per_head,
    }))
}

/// The fleet's tasking in force at `tick` (already validated by
/// [`tick_from_request`]): [`Tasking::Doctrine`] when the request sends
/// none, or one with no plan. Every rank must be below `max_tracks`, every
/// held task must name one of the tick's escorts, each once.
pub fn tasking_request(req: &pb::ActRequest, tick: &SwarmTick, limits: &Limits) -> Result<Tasking> {
    use pb::tasking::Plan;
    let Some(plan) = req.tasking.as_ref().and_then(|t| t.plan.as_ref()) else {
        return Ok(Tasking::Doctrine);
    };
    match plan {
        Plan::Ranks(r) => {
            let engage = r.engage as usize;
            if engage > limits.max_tracks {
                return Err(Invalid::new(
                    "tasking.ranks.engage",
                    format!(
                        "{engage} threats to engage, more than max_tracks ({})",
                        limits.max_tracks
                    ),
                ));
            }
            at_most(
                &named("tasking.ranks.seconds"),
                r.seconds.len(),
                limits.max_escorts,
            )?;
            let mut seconds = Vec::with_capacity(r.seconds.len());
            for (i, &rank) in r.seconds.iter().enumerate() {
                let rank = rank as usize;
                if rank >= limits.max_tracks {
                    return Err(Invalid::new(
                        format!("tasking.ranks.seconds[{i}]"),
                        format!(
                            "rank {rank} is past the last threat rank ({})",
                            limits.max_tracks - 1
                        ),
                    ));
                }
                if seconds.contains(&rank) {
                    return Err(Invalid::new(
                        format!("tasking.ranks.seconds[{i}]"),
                        format!("rank {rank} is given a second twice"),
                    ));
                }
                seconds.push(rank);
            }
            Ok(Tasking::Ranks { engage, seconds })
        }
        Plan::Held(h) => {
            at_most(
                &named("tasking.held.tasks"),
                h.tasks.len(),
                tick.escorts.len(),
            )?;
            let mut tasks: Vec<Task> = Vec::with_capacity(h.tasks.len());
            for (i, t) in h.tasks.iter().enumerate() {
                if !tick.escorts.iter().any(|e| e.escort_id == t.escort_id) {
                    return Err(Invalid::new(
                        format!("tasking.held.tasks[{i}].escort_id"),
                        format!("escort {} is not among the request's escorts", t.escort_id),
                    ));
                }
                if tasks.iter().any(|k| k.escort_id == t.escort_id) {
                    return Err(Invalid::new(
                        format!("tasking.held.tasks[{i}].escort_id"),
                        format!("escort {} is given two tasks", t.escort_id),
                    ));
                }
                tasks.push(Task {
                    escort_id: t.escort_id,
                    track_id: t.track_id,
                    second: t.second,
                });
            }
            Ok(Tasking::Held(tasks))
        }
    }
}

/// The protobuf form of a tasking, as a fleet sends it (`None` for the
/// doctrine's own rule: the field left unset).
pub fn tasking_to_proto(t: &Tasking) -> Option<pb::Tasking> {
    use pb::tasking::Plan;
    let plan = match t {
        Tasking::Doctrine => return None,
        Tasking::Ranks { engage, seconds } => Plan::Ranks(pb::RankTasking {
            engage: *engage as u32,
            seconds: seconds.iter().map(|&r| r as u32).collect(),
        }),
        Tasking::Held(tasks) => Plan::Held(pb::HeldTasking {
            tasks: tasks
                .iter()
                .map(|k| pb::EscortTask {
                    escort_id: k.escort_id,
                    track_id: k.track_id,
                    second: k.second,
                })
                .collect(),
        }),
    };
    Some(pb::Tasking { plan: Some(plan) })
}

fn entity_kind_to_proto(k: EntityKind) -> pb::EntityKind {
    match k {
        EntityKind::Radar => pb::EntityKind::Radar,
        EntityKind::Optical => pb::EntityKind::Optical,
        EntityKind::Friendly => pb::EntityKind::Friendly,
        EntityKind::Threat => pb::EntityKind::Threat,
    }
}

/// The protobuf form of one escort's attention.
pub fn attention_to_proto(a: &EscortAttention) -> pb::EscortAttention {
    let [ego, radar, optical, friendly, threats, tactical] = a.modalities;
    pb::EscortAttention {
        escort_id: a.escort_id,
        modalities: Some(pb::ModalityWeights {
            ego,
            radar,
            optical,
            friendly,
            threats,
            tactical,
        }),
        entities: a
            .entities
            .iter()
            .map(|e| pb::AttendedEntity {
                kind: entity_kind_to_proto(e.kind) as i32,
                id: e.id,
                weight: e.weight,
            })
            .collect(),
        temporal: a.temporal.clone(),
        temporal_heads: a
            .temporal_heads
            .iter()
            .map(|w| pb::TemporalAttention { weights: w.clone() })
            .collect(),
    }
}

/// The domain form of an answer's attention for one escort, as a client
/// (or a recording's reader) gets it; entities of an unknown kind are left
/// out.
pub fn attention_from_proto(a: &pb::EscortAttention) -> EscortAttention {
    let m = a.modalities.unwrap_or_default();
    EscortAttention {
        escort_id: a.escort_id,
        modalities: [m.ego, m.radar, m.optical, m.friendly, m.threats, m.tactical],
        entities: a
            .entities
            .iter()
            .filter_map(|e| {
                let kind = match pb::EntityKind::try_from(e.kind).ok()? {
                    pb::EntityKind::Unspecified => return None,
                    pb::EntityKind::Radar => EntityKind::Radar,
                    pb::EntityKind::Optical => EntityKind::Optical,
                    pb::EntityKind::Friendly => EntityKind::Friendly,
                    pb::EntityKind::Threat => EntityKind::Threat,
                };
                Some(AttendedEntity {
                    kind,
                    id: e.id,
                    weight: e.weight,
                })
            })
            .collect(),
        temporal: a.temporal.clone(),
        temporal_heads: a.temporal_heads.iter().map(|h| h.weights.clone()).collect(),
    }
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
        attention: Vec::new(),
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
                clearance: e.clearance.as_ref().map(|c| pb::Clearance {
                    range_m: c.range_m,
                    distances_m: c.distances_m.clone(),
                }),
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
        attention: None,
        tasking: None,
    }
}

/// The observation of one tick as an `Act` request, under the given ids.
pub fn act_request(tick: &SwarmTick, swarm_id: &str, episode_id: &str) -> pb::ActRequest {
    let mut req = request_from_tick(tick);
    req.swarm_id = swarm_id.to_string();
    req.episode_id = episode_id.to_string();
    req
}

/// Why an `Act` answer cannot be applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BadResponse {
    /// The answer is for another tick.
    #[error("response is for tick {got}, not {want}")]
    WrongTick {
        /// The tick asked for.
        want: u64,
        /// The tick answered.
        got: u64,
    },
    /// The answer does not hold one action per escort, in request order.
    #[error("response actions do not match the request's escorts: {0}")]
    Escorts(String),
}

/// The answer's actions in the order of `tick.escorts`, clamped into `[-1, 1]`.
pub fn actions_from_response(
    resp: &pb::ActResponse,
    tick: &SwarmTick,
) -> std::result::Result<Vec<Action>, BadResponse> {
    if resp.tick != tick.tick {
        return Err(BadResponse::WrongTick {
            want: tick.tick,
            got: resp.tick,
        });
    }
    if resp.actions.len() != tick.escorts.len() {
        return Err(BadResponse::Escorts(format!(
            "{} actions for {} escorts",
            resp.actions.len(),
            tick.escorts.len()
        )));
    }
    tick.escorts
        .iter()
        .zip(&resp.actions)
        .map(|(e, a)| {
            if a.escort_id != e.escort_id {
                return Err(BadResponse::Escorts(format!(
                    "action for escort {} where escort {} was asked",
                    a.escort_id, e.escort_id
                )));
            }
            Ok(Action {
                thrust: a.thrust,
                rudder: a.rudder,
            }
            .clamped())
        })
        .collect()
}

/// A locally computed answer in the service's form, so that recordings and
/// statistics treat scripted and served actions alike: [`response`] with
/// mode NORMAL, the controller's name as the model version, under
/// `swarm_id` (a simulator tick carries its scenario's id, not the run's).
pub fn local_response(
    tick: &SwarmTick,
    swarm_id: &str,
    actions: &[Action],
    controller: &str,
    compute_us: u32,
) -> pb::ActResponse {
    let mut resp = response(tick, actions, SwarmMode::Normal, controller, compute_us, 0);
    swarm_id.clone_into(&mut resp.swarm_id);
    resp
}

/// The domain mode of an answer (`None` for UNSPECIFIED or an unknown value).
pub fn mode_from_proto(mode: i32) -> Option<SwarmMode> {
    match pb::SwarmMode::try_from(mode).ok()? {
        pb::SwarmMode::Unspecified => None,
        pb::SwarmMode::Normal => Some(SwarmMode::Normal),
        pb::SwarmMode::DefensiveOverride => Some(SwarmMode::DefensiveOverride),
        pb::SwarmMode::OperatorHold => Some(SwarmMode::OperatorHold),
        pb::SwarmMode::Fallback => Some(SwarmMode::Fallback),
    }
}

/// A short, stable label of a mode value (for reports): `NORMAL`, `FALLBACK`, ...
pub fn mode_label(mode: i32) -> String {
    match pb::SwarmMode::try_from(mode) {
        Ok(m) => m
            .as_str_name()
            .trim_start_matches("SWARM_MODE_")
            .to_string(),
        Err(_) => format!("UNKNOWN({mode})"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use domain::{EscortObservation, HvuState, Navigation, RadarTrack, Vec2};

    /// A 4-escort tick with one radar track.
    fn tick() -> SwarmTick {
        SwarmTick {
            swarm_id: "s".into(),
            episode_id: "e".into(),
            tick: 7,
            sim_time: 1.4,
            escorts: (0..4)
                .map(|i| EscortObservation {
                    escort_id: 10 + i,
                    nav: Navigation {
                        position: Vec2::new(i as f32 * 100.0, -50.0),
                        heading: 0.3,
                        speed: 12.0,
                    },
                    radar_tracks: vec![RadarTrack {
                        track_id: 1,
                        position: Vec2::new(900.0, 40.0),
                        velocity: Vec2::new(-15.0, 0.0),
                    }],
                    ..Default::default()
                })
                .collect(),
            hvu: HvuState {
                position: Vec2::new(0.0, 0.0),
                heading: 1.0,
                speed: 6.0,
                damage: 2.5,
            },
            attackers: Vec::new(),
        }
    }

    #[test]
    fn a_tick_survives_the_round_trip() {
        let t = tick();
        let back = tick_from_request(&request_from_tick(&t), &Limits::default()).unwrap();
        assert_eq!(back, t);
    }

    #[test]
    fn requests_over_the_limits_name_the_field() {
        let req = request_from_tick(&tick());
        let tight = Limits {
            max_escorts: 3,
            ..Limits::default()
        };
        let e = tick_from_request(&req, &tight).unwrap_err();
        assert_eq!(e.field, "escorts");
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        let mut bad = req.clone();
        bad.escorts[2].nav.as_mut().unwrap().heading = f32::NAN;
        let e = tick_from_request(&bad, &Limits::default()).unwrap_err();
        assert_eq!(e.field, "escorts[2].nav.heading");
        let mut bad = req.clone();
        bad.escorts[1].radar_tracks[0].velocity.as_mut().unwrap().y = f32::INFINITY;
        let e = tick_from_request(&bad, &Limits::default()).unwrap_err();
        assert_eq!(e.field, "escorts[1].radar_tracks[0].velocity.y");
        assert_eq!(e.reason, "must be finite, got inf");
        let mut bad = req.clone();
        bad.hvu.as_mut().unwrap().position = None;
        let e = tick_from_request(&bad, &Limits::default()).unwrap_err();
        assert_eq!(e.to_string(), "hvu.position: is required");
    }

    #[test]
    fn served_actions_come_back_in_escort_order_and_clamped() {
        let t = tick();
        let actions: Vec<Action> = (0..t.escorts.len())
            .map(|i| Action {
                thrust: i as f32,
                rudder: -0.5,
            })
            .collect();
        let resp = local_response(&t, "s", &actions, "scripted", 1);
        let back = actions_from_response(&resp, &t).unwrap();
        assert_eq!(back.len(), t.escorts.len());
        assert_eq!(back[0].thrust, 0.0);
        assert_eq!(back[2].thrust, 1.0, "clamped");
        assert_eq!(back[1].rudder, -0.5);
    }

    #[test]
    fn mismatched_answers_are_refused() {
        let t = tick();
        let mut resp = local_response(&t, "s", &[Action::default(); 4], "x", 0);
        resp.tick += 1;
        assert!(matches!(
            actions_from_response(&resp, &t),
            Err(BadResponse::WrongTick { .. })
        ));
        resp.tick -= 1;
        resp.actions.swap(0, 1);
        assert!(matches!(
            actions_from_response(&resp, &t),
            Err(BadResponse::Escorts(_))
        ));
        resp.actions.pop();
        assert!(actions_from_response(&resp, &t).is_err());
    }

    #[test]
    fn mode_labels_are_short() {
        assert_eq!(mode_label(pb::SwarmMode::Fallback as i32), "FALLBACK");
        assert_eq!(mode_label(99), "UNKNOWN(99)");
        assert_eq!(mode_from_proto(0), None);
    }

    #[test]
    fn a_tasking_goes_to_the_wire_and_back_unchanged() {
        let t = tick();
        let limits = Limits::default();
        let plans = [
            Tasking::Doctrine,
            Tasking::Ranks {
                engage: 2,
                seconds: vec![1, 0],
            },
            Tasking::Held(vec![
                Task {
                    escort_id: 12,
                    track_id: 1,
                    second: false,
                },
                Task {
                    escort_id: 10,
                    track_id: 1,
                    second: true,
                },
            ]),
        ];
        for plan in plans {
            let mut req = request_from_tick(&t);
            req.tasking = tasking_to_proto(&plan);
            assert_eq!(tasking_request(&req, &t, &limits).unwrap(), plan);
        }
        let mut req = request_from_tick(&t);
        req.tasking = Some(pb::Tasking { plan: None });
        assert_eq!(
            tasking_request(&req, &t, &limits).unwrap(),
            Tasking::Doctrine
        );
        // An escort the tick does not hold is refused by its place.
        req.tasking = tasking_to_proto(&Tasking::Held(vec![Task {
            escort_id: 99,
            track_id: 1,
            second: false,
        }]));
        let e = tasking_request(&req, &t, &limits).unwrap_err();
        assert_eq!(e.field, "tasking.held.tasks[0].escort_id");
        assert!(e.reason.contains("escort 99"), "{e}");
    }
}
