//! What a user's waters cost: loading and checking a scenario file with a
//! 10,000-vertex coastline, and the simulator's step per tick on it beside
//! the 4v3 benchmark's procedural layout and the harbour example, the
//! three interleaved round by round so the machine's noise falls on all.
//!
//! `cargo run --release -p sim --example scenario_cost [ROUNDS]` (the coast:
//! `tests/data/long-coast.toml`, which the `scenario_files` test loads too)

use std::time::{Duration, Instant};

use sim::{Baseline, Env, Scenario, ScenarioConfig};

/// Seconds of `Env::step` per tick over `episodes` scripted episodes.
fn step_cost(cfg: &ScenarioConfig, episodes: u64, seed: u64) -> (Duration, u64) {
    let mut spent = Duration::ZERO;
    let mut ticks = 0;
    let mut actions = Vec::new();
    for k in 0..episodes {
        let seed = sim::episode_seed(seed, k);
        let mut env = Env::new(cfg.clone(), seed).expect("a valid scenario");
        let mut ctrl = Baseline::Scripted.build(cfg, seed);
        while env.outcome().is_none() && env.world().tick < 1_500 {
            ctrl.act_into(env.observation(), &mut actions);
            let t = Instant::now();
            env.step(&actions);
            spent += t.elapsed();
            ticks += 1;
        }
    }
    (spent, ticks)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(5);
    let dir = sim::scenario::built_in_dir().join("examples");
    let coast = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/long-coast.toml");
    let text = std::fs::read_to_string(&coast).expect("tests/data/long-coast.toml");
    let mut load_ms = Vec::new();
    let mut big = None;
    for _ in 0..rounds.max(5) * 4 {
        let t = Instant::now();
        let s = Scenario::parse(&text, "long-coast.toml", coast.parent().expect("a folder"))
            .expect("the long coast loads");
        load_ms.push(t.elapsed().as_secs_f64() * 1e3);
        big = Some(s);
    }
    let big = big.expect("loaded");
    let vertices: usize = match &big.config.layout {
        sim::LayoutConfig::Fixed(f) => f.islands.iter().map(|i| i.points.len()).sum(),
        _ => 0,
    };
    let harbour = Scenario::load(&dir.join("harbour.toml")).expect("the harbour");
    let benchmark = Scenario::resolve("4v3").expect("4v3");
    let cases = [
        ("4v3 benchmark (procedural)", &benchmark.config),
        ("harbour example (393 vertices)", &harbour.config),
        (
            "harbour + 10,000-vertex coast (tests/data/long-coast.toml)",
            &big.config,
        ),
    ];
    let mut per_tick: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
    for round in 0..rounds {
        for (i, (_, cfg)) in cases.iter().enumerate() {
            let (spent, ticks) = step_cost(cfg, 4, 100 + round as u64);
            per_tick[i].push(spent.as_secs_f64() * 1e6 / ticks as f64);
        }
    }
    println!(
        "loading and checking a scenario file with {vertices} island vertices \
         ({} runs): median {:.1} ms, max {:.1} ms\n",
        load_ms.len(),
        median(load_ms.clone()),
        load_ms.iter().copied().fold(0.0, f64::max)
    );
    println!(
        "| layout | Env::step per tick, median of {rounds} rounds, us | ratio to the benchmark |"
    );
    println!("|---|---|---|");
    let base = median(per_tick[0].clone());
    for ((name, _), v) in cases.iter().zip(per_tick) {
        let m = median(v);
        println!("| {name} | {m:.2} | {:.2}x |", m / base);
    }
}
