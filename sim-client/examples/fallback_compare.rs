//! Which controller should answer when the model cannot? The service's two
//! defensive postures (`service::defense::Posture`, what `FALLBACK` and
//! `DEFENSIVE_OVERRIDE` steer by: the ring, and the doctrine posture, its
//! default) play the same fixed-seed episodes of every opponent (the
//! evaluation tables' seeds, 2026) as whole-episode controllers, beside the
//! scripted escort with its default and tuned doctrines, and the table says
//! which one protects the HVU better. The doctrine posture's row must equal
//! `scripted-tuned`'s: it is the same controller.
//!
//! `cargo run --release -p sim-client --example fallback_compare -- [episodes per opponent]`

use domain::{Action, SwarmTick};
use service::defense::{DefenseConfig, Posture, PostureKind};
use sim::Opponent;
use sim::{Baseline, EscortController, MetricsSummary, Preset};

/// One of the service's defensive postures as an episode controller.
struct Served(Posture);

impl EscortController for Served {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        *out = self.0.actions(obs);
    }
}

fn posture(kind: PostureKind) -> Box<dyn EscortController + Send> {
    Box::new(Served(Posture::new(&DefenseConfig {
        posture: kind,
        ..DefenseConfig::default()
    })))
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
    for name in [
        "service posture: ring",
        "service posture: doctrine (default)",
        "scripted",
        "scripted-tuned",
    ] {
        let mut all = Vec::new();
        for o in &opponents {
            let cfg = o.scenario(Preset::V4v3);
            let (_, eps) = sim::evaluate(&cfg, episodes, 2026, |seed| match name {
                "service posture: ring" => posture(PostureKind::Ring),
                "service posture: doctrine (default)" => posture(PostureKind::Doctrine),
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
