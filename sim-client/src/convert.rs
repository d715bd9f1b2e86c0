//! The simulator's own records as `picket.sim.v1` messages: episode start
//! and end, ground truth, transitions (what [`crate::record`] logs). The
//! policy protocol's requests and answers go through `wire::convert`;
//! the Foxglove scene is [`crate::scene`].

use parry2d::math::Vector as V2;
use sim::geometry::ObstacleKind;
use sim::world::BoatState;
use sim::{Env, EpisodeSummary, Outcome, RewardComponents, StepEvents, StepResult, World};

use proto::sim::v1 as rec;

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

/// The outcome an `EndEpisode` reports (unspecified while the episode has none).
pub fn end_outcome(outcome: Option<Outcome>) -> proto::policy::v1::EpisodeOutcome {
    use proto::policy::v1::EpisodeOutcome as E;
    match outcome {
        Some(Outcome::Success) => E::Won,
        Some(Outcome::HvuDestroyed) => E::HvuDestroyed,
        Some(Outcome::Timeout) => E::Timeout,
        None => E::Unspecified,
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
