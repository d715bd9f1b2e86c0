//! Prints the calibration table: a scenario preset (default the 4v3 benchmark)
//! against each rule tactic and the adaptive opponent, for the no-escorts,
//! random and scripted baselines, with 95% intervals.
//!
//! `cargo run --release -p sim --example calibrate -- [EPISODES] [PRESET] [--json FILE]`

use sim::opponents::{AdaptiveConfig, OpponentConfig, Tactic};
use sim::{evaluate, Baseline, MetricsSummary, Preset};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let episodes: u64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(1000);
    let preset = args
        .get(1)
        .filter(|a| !a.starts_with("--"))
        .map(|a| Preset::from_name(a).expect("preset"))
        .unwrap_or(Preset::V4v3);
    let json = args
        .iter()
        .position(|a| a == "--json")
        .and_then(|i| args.get(i + 1).cloned());
    let base = preset.config();
    let mut opponents: Vec<(String, OpponentConfig)> = Tactic::ALL
        .iter()
        .map(|t| (t.name().to_string(), OpponentConfig::Rule(*t)))
        .collect();
    opponents.push((
        "adaptive".to_string(),
        OpponentConfig::Adaptive(AdaptiveConfig::default()),
    ));
    println!(
        "# {} , {} episodes per cell (seeds 1..), 95% intervals\n",
        preset.name(),
        episodes
    );
    println!("| controller | opponent | win rate | avg HVU damage | friendly coll./100 steps | opp. destruction | double-team share | DT events/ep | steps/ep |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut rows: Vec<(String, String, MetricsSummary)> = Vec::new();
    let started = std::time::Instant::now();
    for baseline in Baseline::ALL {
        let mut wins = 0.0;
        for (name, opp) in &opponents {
            let mut cfg = base.clone();
            cfg.opponent = *opp;
            let (m, _) = evaluate(&cfg, episodes, 1, |seed| baseline.build(&cfg, seed))
                .expect("valid config");
            if name != "adaptive" {
                wins += m.win_rate.value;
            }
            println!(
                "| {} | {} | {:.1}% [{:.1}, {:.1}] | {:.1} [{:.1}, {:.1}] | {:.2} [{:.2}, {:.2}] | {:.1}% [{:.1}, {:.1}] | {:.1}% [{:.1}, {:.1}] | {:.2} | {:.0} |",
                baseline.name(),
                name,
                100.0 * m.win_rate.value,
                100.0 * m.win_rate.lo,
                100.0 * m.win_rate.hi,
                m.avg_hvu_damage.value,
                m.avg_hvu_damage.lo,
                m.avg_hvu_damage.hi,
                m.friendly_collisions_per_100_steps.value,
                m.friendly_collisions_per_100_steps.lo,
                m.friendly_collisions_per_100_steps.hi,
                100.0 * m.opponent_destruction_rate.value,
                100.0 * m.opponent_destruction_rate.lo,
                100.0 * m.opponent_destruction_rate.hi,
                100.0 * m.double_team_rate.value,
                100.0 * m.double_team_rate.lo,
                100.0 * m.double_team_rate.hi,
                m.double_team_events_per_episode.value,
                m.steps_per_episode.value,
            );
            rows.push((baseline.name().to_string(), name.clone(), m));
        }
        println!(
            "| **{}** | **mean of the 5 rule tactics** | **{:.1}%** | | | | | | |",
            baseline.name(),
            100.0 * wins / Tactic::ALL.len() as f64
        );
    }
    eprintln!("elapsed {:.1} s", started.elapsed().as_secs_f64());
    if let Some(path) = json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|(c, o, m)| serde_json::json!({"controller": c, "opponent": o, "metrics": m}))
            .collect();
        std::fs::write(&path, serde_json::to_string_pretty(&v).expect("json")).expect("write json");
    }
}
