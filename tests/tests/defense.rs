//! The service's defensive posture (what answers FALLBACK and what the
//! safety monitor and operators force) is, by default, the simulator's
//! tuned scripted escort: the same platform and steering law, and the same
//! actions over whole episodes, so the 91.8% it wins as `scripted-tuned`
//! is what a swarm gets whenever the model does not answer.

use domain::{Action, SwarmTick};
use service::config::ServiceConfig;
use service::defense::{DefenseConfig, Posture, PostureKind};
use sim::{Baseline, EscortController, ScenarioConfig};

/// The service's posture as an episode controller.
struct Served(Posture);

impl EscortController for Served {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        *out = self.0.actions(obs);
    }
}

#[test]
fn the_default_posture_knows_the_simulators_escort() {
    let d = ServiceConfig::default().defense;
    let s = ScenarioConfig::default();
    assert_eq!(d.posture, PostureKind::Doctrine);
    assert_eq!(d.helm, s.escort.helm(s.dt_s));
    assert_eq!(d.platform, sim::controllers::platform(&s));
    assert_eq!(d.doctrine, domain::tactics::Doctrine::tuned());
}

#[test]
fn over_whole_episodes_the_default_posture_plays_as_scripted_tuned() {
    let cfg = ScenarioConfig::default();
    let defense = ServiceConfig::default().defense;
    let (served, a) =
        sim::evaluate(&cfg, 4, 77, |_| Box::new(Served(Posture::new(&defense)))).unwrap();
    let (tuned, b) = sim::evaluate(&cfg, 4, 77, |seed| {
        Baseline::ScriptedTuned.build(&cfg, seed)
    })
    .unwrap();
    assert_eq!(a, b, "episode by episode");
    assert_eq!(served.win_rate.value, tuned.win_rate.value);
    // The ring is a different controller: it never leaves the HVU's side,
    // so it neutralizes nothing over the same episodes.
    let ring = DefenseConfig {
        posture: PostureKind::Ring,
        ..DefenseConfig::default()
    };
    let (r, _) = sim::evaluate(&cfg, 4, 77, |_| Box::new(Served(Posture::new(&ring)))).unwrap();
    assert!(
        r.opponent_destruction_rate.value < served.opponent_destruction_rate.value,
        "ring {:?} vs doctrine {:?}",
        r.opponent_destruction_rate,
        served.opponent_destruction_rate
    );
}

#[test]
fn a_service_config_names_its_posture_in_toml_and_bad_values_are_refused() {
    let dir = tests::TempDir::new("defense-config");
    let path = dir.join("service.toml");
    std::fs::write(&path, "[defense]\nposture = \"ring\"\n").unwrap();
    let cfg = ServiceConfig::from_file(&path).unwrap();
    assert_eq!(cfg.defense.posture, PostureKind::Ring);
    assert_eq!(cfg.defense.helm, DefenseConfig::default().helm);
    std::fs::write(
        &path,
        "[defense.helm]\nmax_speed_mps = 17.0\naccel_mps2 = 1.5\nbrake_mps2 = 3.0\n\
         max_turn_rate_dps = 15.0\nperiod_s = -0.2\n",
    )
    .unwrap();
    let e = ServiceConfig::from_file(&path)
        .unwrap()
        .validate()
        .unwrap_err()
        .to_string();
    assert!(e.contains("defense.helm period_s"), "{e}");
    std::fs::write(&path, "[defense]\nposture = \"circle\"\n").unwrap();
    let e = format!("{:#}", ServiceConfig::from_file(&path).unwrap_err());
    assert!(e.contains("circle"), "{e}");
}
