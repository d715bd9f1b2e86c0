//! Prints one episode as text every N ticks: HVU damage, each attacker's
//! distance to the HVU and neutralization progress, each escort's distance to
//! the HVU, to the nearest live attacker, and its speed.
//!
//! `cargo run --release -p sim --example trace -- [SEED] [TACTIC] [CONTROLLER] [EVERY] [ATTACKERS]`

use sim::opponents::{OpponentConfig, Tactic};
use sim::{Baseline, Env, Preset};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seed: u64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(1);
    let tactic = args
        .get(1)
        .and_then(|n| Tactic::ALL.into_iter().find(|t| t.name() == n))
        .unwrap_or(Tactic::StraightCharge);
    let baseline = args
        .get(2)
        .and_then(|n| Baseline::ALL.into_iter().find(|b| b.name() == n))
        .unwrap_or(Baseline::Scripted);
    let every: u64 = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(50);
    let mut cfg = Preset::V4v3.config();
    cfg.opponent = OpponentConfig::Rule(tactic);
    if let Some(m) = args.get(4).and_then(|a| a.parse().ok()) {
        cfg.num_attackers = m;
    }
    let mut env = Env::new(cfg.clone(), seed).expect("config");
    let mut ctrl = baseline.build(&cfg, seed);
    let mut actions = Vec::new();
    loop {
        let w = env.world();
        if w.tick.is_multiple_of(every) || env.outcome().is_some() {
            let h = w.hvu.boat.position;
            let att: Vec<String> = w
                .attackers
                .iter()
                .map(|a| {
                    if a.alive {
                        format!("{:5.0}m/{:.2}", a.boat.position.distance(h), a.progress)
                    } else {
                        "  dead    ".to_string()
                    }
                })
                .collect();
            let esc: Vec<String> = w
                .escorts
                .iter()
                .map(|e| {
                    let near = w
                        .attackers
                        .iter()
                        .filter(|a| a.alive)
                        .map(|a| a.boat.position.distance(e.position))
                        .fold(f32::INFINITY, f32::min);
                    format!(
                        "{:4.0}/{:4.0}/{:4.1}",
                        e.position.distance(h),
                        near,
                        e.speed
                    )
                })
                .collect();
            println!(
                "t={:5} dmg={:5.1} att=[{}] esc=[{}] tracks={}",
                w.tick,
                w.hvu.damage,
                att.join(" "),
                esc.join(" "),
                env.observation().attackers.len()
            );
        }
        if let Some(o) = env.outcome() {
            println!("{o:?} {:?}", env.summary());
            break;
        }
        ctrl.act_into(env.observation(), &mut actions);
        env.step(&actions);
    }
}
