//! The sim client's one protobuf edge: simulator and domain types to the
//! messages it sends and records (`picket.policy.v1`, `picket.sim.v1`), and
//! the service's answers back to domain actions. Nothing else in the crate
//! builds or picks apart protobuf messages, except the Foxglove scene
//! ([`crate::scene`]) and the reader of recordings ([`crate::replay`]).

use domain::{Action, SwarmMode, SwarmTick};
use parry2d::math::Vector as V2;
use sim::geometry::ObstacleKind;
use sim::world::BoatState;
use sim::{Env, EpisodeSummary, Outcome, RewardComponents, StepEvents, StepResult, World};

use crate::pb::policy as pb;
use crate::pb::sim as rec;

/// The observation of one tick as an `Act` request, under the given ids.
pub fn act_request(tick: &SwarmTick, swarm_id: &str, episode_id: &str) -> pb::ActRequest {
    let mut req = service::convert::request_from_tick(tick);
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
) -> Result<Vec<Action>, BadResponse> {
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
/// statistics treat scripted and served actions alike: mode NORMAL, the
/// controller's name as the model version.
pub fn local_response(
    tick: &SwarmTick,
    swarm_id: &str,
    actions: &[Action],
    controller: &str,
    compute_us: u32,
) -> pb::ActResponse {
    pb::ActResponse {
        swarm_id: swarm_id.to_string(),
        tick: tick.tick,
        actions: tick
            .escorts
            .iter()
            .zip(actions)
            .map(|(e, a)| pb::EscortAction {
                escort_id: e.escort_id,
                thrust: a.thrust,
                rudder: a.rudder,
            })
            .collect(),
        mode: pb::SwarmMode::Normal as i32,
        model_version: controller.to_string(),
        server_compute_us: compute_us,
        window_fill: 0,
    }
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

fn pt(v: V2) -> Option<rec::Point> {
    Some(rec::Point { x: v.x, y: v.y })
}

fn boat(b: &BoatState) -> rec::BoatTruth {
    rec::BoatTruth {
        position: pt(b.position),
        heading: b.heading,
        speed: b.speed,
        velocity: pt(b.velocity),
    }
}

/// The recording's outcome of an episode (`truncated`: stopped by the recorder).
pub fn outcome_to_proto(outcome: Option<Outcome>, truncated: bool) -> rec::Outcome {
    match outcome {
        Some(Outcome::Success) => rec::Outcome::Success,
        Some(Outcome::HvuDestroyed) => rec::Outcome::HvuDestroyed,
        Some(Outcome::Timeout) => rec::Outcome::Timeout,
        None if truncated => rec::Outcome::Truncated,
        None => rec::Outcome::Unspecified,
    }
}

/// Identity and provenance of one episode.
#[derive(Debug, Clone)]
pub struct EpisodeInfo {
    /// Position in its run (0-based).
    pub index: u64,
    /// Simulator seed.
    pub seed: u64,
    /// Swarm id sent to the service.
    pub swarm_id: String,
    /// Episode id sent to the service.
    pub episode_id: String,
    /// Opponent label.
    pub opponent: String,
    /// Controller label.
    pub controller: String,
}

/// The episode's static setting, from its freshly reset environment.
pub fn episode_start(env: &Env, info: &EpisodeInfo) -> rec::EpisodeStart {
    let cfg = env.config();
    let w = env.world();
    rec::EpisodeStart {
        swarm_id: info.swarm_id.clone(),
        episode_id: info.episode_id.clone(),
        seed: info.seed,
        episode_index: info.index as u32,
        scenario: cfg.name.clone(),
        opponent: info.opponent.clone(),
        controller: info.controller.clone(),
        num_escorts: cfg.num_escorts as u32,
        num_attackers: cfg.num_attackers as u32,
        dt_s: cfg.dt_s,
        max_ticks: w.max_ticks,
        sea_size_m: cfg.sea_size_m,
        obstacles: w
            .map
            .obstacles
            .iter()
            .map(|o| rec::Obstacle {
                kind: match o.kind {
                    ObstacleKind::Rock => rec::obstacle::Kind::Rock,
                    ObstacleKind::Island => rec::obstacle::Kind::Island,
                } as i32,
                center: pt(o.center),
                radius_m: o.bound_radius,
                polygon: o
                    .polygon()
                    .unwrap_or(&[])
                    .iter()
                    .map(|p| rec::Point { x: p.x, y: p.y })
                    .collect(),
            })
            .collect(),
        hvu_path: w
            .map
            .path
            .iter()
            .map(|p| rec::Point { x: p.x, y: p.y })
            .collect(),
        sensors: Some(rec::SensorRanges {
            radar_range_m: cfg.sensors.radar.range_m,
            optical_range_m: cfg.sensors.optical.range_m,
            optical_fov_deg: cfg.sensors.optical.fov_deg,
        }),
        weapon_range_m: cfg.engagement.weapon_range_m,
        intercept_radius_m: cfg.engagement.intercept_radius_m,
        damage_threshold: cfg.engagement.damage_threshold,
        scenario_config_json: serde_json::to_string(cfg).unwrap_or_default(),
        reward_weights: Some(rec::RewardWeights {
            alpha: cfg.reward.alpha,
            beta: cfg.reward.beta,
            gamma: cfg.reward.gamma,
        }),
    }
}

/// Ground truth of the world now.
pub fn world_truth(world: &World, episode_id: &str, dt_s: f32) -> rec::WorldTruth {
    rec::WorldTruth {
        episode_id: episode_id.to_string(),
        tick: world.tick,
        sim_time: world.tick as f64 * dt_s as f64,
        escorts: world.escorts.iter().map(boat).collect(),
        attackers: world
            .attackers
            .iter()
            .map(|a| rec::AttackerTruth {
                boat: Some(boat(&a.boat)),
                alive: a.alive,
                progress: a.progress,
                double_teamed: a.double_teamed,
            })
            .collect(),
        hvu: Some(boat(&world.hvu.boat)),
        hvu_damage: world.hvu.damage,
        hvu_path_s: world.hvu.path_s,
    }
}

fn components(c: &RewardComponents) -> rec::RewardComponents {
    rec::RewardComponents {
        task: c.task,
        safe: c.safe,
        energy: c.energy,
    }
}

fn events(e: &StepEvents) -> rec::StepEvents {
    rec::StepEvents {
        friendly_collisions: e.friendly_collisions,
        obstacle_contacts: e.obstacle_contacts,
        neutralized: e.neutralized,
        double_team_kills: e.double_team_kills,
        double_team_onsets: e.double_team_onsets,
        damage: e.damage,
    }
}

/// The transition that answered the observation of `tick`.
pub fn step(episode_id: &str, tick: u64, r: &StepResult, truncated: bool) -> rec::Step {
    rec::Step {
        episode_id: episode_id.to_string(),
        tick,
        reward: r.reward,
        components: Some(components(&r.components)),
        events: Some(events(&r.events)),
        done: r.done || truncated,
        outcome: outcome_to_proto(r.outcome, truncated) as i32,
    }
}

/// The episode's summary record.
pub fn episode_end(
    episode_id: &str,
    s: &EpisodeSummary,
    truncated: bool,
    model_versions: &[String],
    fallback_ticks: u64,
) -> rec::EpisodeEnd {
    rec::EpisodeEnd {
        episode_id: episode_id.to_string(),
        seed: s.seed,
        outcome: outcome_to_proto(s.outcome, truncated) as i32,
        steps: s.steps,
        damage: s.damage,
        friendly_collisions: s.friendly_collisions,
        obstacle_contacts: s.obstacle_contacts,
        attackers: s.attackers,
        neutralized: s.neutralized,
        double_team_kills: s.double_team_kills,
        double_team_onsets: s.double_team_onsets,
        tactic_switches: s.tactic_switches,
        return_components: Some(components(&s.return_components)),
        episode_return: s.episode_return,
        model_versions: model_versions.to_vec(),
        fallback_ticks,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick() -> SwarmTick {
        let cfg = sim::Preset::V4v3.config();
        sim::Env::new(cfg, 3).unwrap().observation().clone()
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
}
