//! Which controller should answer when the model cannot: the service's
//! defensive ring (`service::defense::defensive_actions`, what `FALLBACK`
//! and `DEFENSIVE_OVERRIDE` steer by today) or the scripted escort with the
//! tuned doctrine (`scripted-tuned`)? Both play the same fixed-seed episodes
//! of every opponent (the evaluation tables' seeds, 2026) as whole-episode
//! controllers, beside the default doctrine, and the table says which one
//! protects the HVU better.
//!
//! `cargo run --release -p sim-client --example fallback_compare -- [episodes per opponent]`

use domain::{Action, SwarmTick};
use sim::{Baseline, EscortController, MetricsSummary, Preset};
use sim_client::setup::{scenario, Opponent};

/// The service's defensive posture as an episode controller.
struct DefensiveRing;

impl EscortController for DefensiveRing {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        *out = service::defense::defensive_actions(obs);
    }
}

fn main() -> anyhow::Result<()> {
    let episodes: u64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(1000);
    let opponents = Opponent::parse_list("all")?;
    println!("| controller | win % [95% CI] | HVU damage | attackers neutralized % | episodes |");
    println!("|---|---|---|---|---|");
    for name in ["defensive-ring", "scripted", "scripted-tuned"] {
        let mut all = Vec::new();
        for o in &opponents {
            let cfg = scenario(Preset::V4v3, o);
            let (_, eps) = sim::evaluate(&cfg, episodes, 2026, |seed| match name {
                "defensive-ring" => Box::new(DefensiveRing) as Box<dyn EscortController + Send>,
                "scripted" => Baseline::Scripted.build(&cfg, seed),
                _ => Baseline::ScriptedTuned.build(&cfg, seed),
            })?;
            all.extend(eps);
        }
        let m = MetricsSummary::from_episodes(&all);
        let w = m.win_rate;
        let d = m.avg_hvu_damage;
        let k = m.opponent_destruction_rate;
        println!(
            "| {name} | {:.1} [{:.1}, {:.1}] | {:.1} [{:.1}, {:.1}] | {:.1} | {} |",
            100.0 * w.value,
            100.0 * w.lo,
            100.0 * w.hi,
            d.value,
            d.lo,
            d.hi,
            100.0 * k.value,
            m.episodes
        );
    }
    Ok(())
}
