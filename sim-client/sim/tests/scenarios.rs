//! Scenario tests: the world's basic balance holds.

use sim::opponents::{OpponentConfig, Tactic};
use sim::{run_episode, Baseline, Env, Outcome, Preset};

#[test]
fn an_undefended_straight_charge_destroys_the_hvu() {
    let mut cfg = Preset::V4v3.config();
    cfg.opponent = OpponentConfig::Rule(Tactic::StraightCharge);
    for seed in 0..20 {
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut ctrl = Baseline::NoEscorts.build(&cfg, seed);
        let s = run_episode(&mut env, ctrl.as_mut());
        assert_eq!(s.outcome, Some(Outcome::HvuDestroyed), "seed {seed}: {s:?}");
        assert!(s.damage >= cfg.engagement.damage_threshold);
    }
}

#[test]
fn scripted_escorts_intercept_a_lone_straight_charge() {
    let mut cfg = Preset::V4v3.config();
    cfg.num_attackers = 1;
    cfg.opponent = OpponentConfig::Rule(Tactic::StraightCharge);
    let mut double_teams = 0;
    for seed in 0..20 {
        let mut env = Env::new(cfg.clone(), seed).unwrap();
        let mut ctrl = Baseline::Scripted.build(&cfg, seed);
        let s = run_episode(&mut env, ctrl.as_mut());
        assert_eq!(s.neutralized, 1, "seed {seed}: {s:?}");
        assert_eq!(s.outcome, Some(Outcome::Success), "seed {seed}: {s:?}");
        double_teams += s.double_team_kills;
    }
    // With four escorts on one threat the double-team rule applies.
    assert!(double_teams >= 15, "only {double_teams} double-team kills");
}

#[test]
fn random_escorts_rarely_win_at_4v3() {
    let cfg = Preset::V4v3.config();
    let (m, _) = sim::evaluate(&cfg, 40, 9, |seed| Baseline::Random.build(&cfg, seed)).unwrap();
    assert!(m.win_rate.value < 0.15, "{:?}", m.win_rate);
}
