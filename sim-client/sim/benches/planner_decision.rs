//! The planner on board, timed where its time goes: one decision of
//! [`sim::planner::OnBoard`] (every candidate plan rolled over its futures
//! to the end of the episode), and the two geometric queries its rollouts
//! spend most of their steps in, the chart's clearance scan
//! ([`Map::clearance_scan`]) and line of sight ([`Map::line_blocked`]).
//!
//! It plays fixed-seed 4v3 episodes with the tuned-charted doctrine
//! following the planner on board (`PlannerConfig::on_board(true)`, what
//! `sim-client eval --planner tuned-charted` runs beside the service), one
//! per opponent of `all`, and times each tick's `OnBoard::tasking` (a
//! decision tick holds the whole decision). At every tick it keeps the
//! escorts' positions and headings and the escort-to-attacker sight lines,
//! and after the episodes it times the clearance scan and the sight-line
//! test over all of them, so both queries see the scenes a rollout sees.
//!
//! The last line is a fingerprint of everything the episodes decided
//! (outcomes, damage, decisions, departures) and of every scan distance
//! and sight-line answer: two builds that print the same fingerprint
//! played the same episodes decision for decision, so a faster query that
//! changes an answer shows here. Compare builds of one toolchain: the
//! fingerprint is `DefaultHasher`'s, which Rust may change between
//! releases.
//!
//! `cargo bench -p sim --bench planner_decision` (`BENCH_EPISODES=N` plays
//! N episodes per opponent, default 1; `BENCH_SEED` the base seed, default
//! 4242, the choice seeds; `BENCH_RULE_MODELS=1` identifies the raid over
//! the rule tactics alone, `sim-client eval --planner-rule-models`, the
//! planner on board until 2026-12-25, whose fingerprint BENCHMARKS.md 4
//! records). One thread.

use std::hash::{Hash, Hasher};
use std::time::{Duration, Instant};

use parry2d::math::Vector as V2;
use sim::planner::{OnBoard, PlannerConfig};
use sim::{episode_seed, Env, EscortController, Map, Opponent, Preset, ScriptedEscort};

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn quantile(sorted: &[Duration], q: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// What one episode leaves for the query timings: its map, every tick's
/// escort poses and the sight lines from each escort to each live attacker.
struct Scenes {
    map: Map,
    poses: Vec<(V2, f32)>,
    sight_lines: Vec<(V2, V2)>,
}

fn main() {
    let episodes = env_u64("BENCH_EPISODES", 1);
    let base = env_u64("BENCH_SEED", 4242);
    let planner = PlannerConfig {
        identify_learned: env_u64("BENCH_RULE_MODELS", 0) == 0,
        ..PlannerConfig::on_board(true)
    };
    let mut decision_times = Vec::new();
    let mut other_ticks = Duration::ZERO;
    let mut ticks = 0u64;
    let mut fingerprint = std::collections::hash_map::DefaultHasher::new();
    let mut scenes = Vec::new();
    let started = Instant::now();
    for opponent in Opponent::all() {
        let cfg = opponent.scenario(Preset::V4v3);
        for k in 0..episodes {
            let seed = episode_seed(base, k);
            let mut env = Env::new(cfg.clone(), seed).expect("the 4v3 preset builds");
            let mut on_board = OnBoard::new(&cfg, planner.clone()).expect("on-board settings");
            let mut escort = ScriptedEscort::with_doctrine(&cfg, planner.doctrine());
            let mut actions = Vec::new();
            let mut scene = Scenes {
                map: env.world().map.clone(),
                poses: Vec::new(),
                sight_lines: Vec::new(),
            };
            let mut decisions_before = 0;
            while env.outcome().is_none() {
                let world = env.world();
                scene
                    .poses
                    .extend(world.escorts.iter().map(|b| (b.position, b.heading)));
                for e in &world.escorts {
                    for a in world.attackers.iter().filter(|a| a.alive) {
                        scene.sight_lines.push((e.position, a.boat.position));
                    }
                }
                let t = Instant::now();
                let tasking = on_board.tasking(&env).clone();
                let took = t.elapsed();
                if on_board.decisions() > decisions_before {
                    decisions_before = on_board.decisions();
                    decision_times.push(took);
                } else {
                    other_ticks += took;
                }
                escort.controller_mut().set_tasking(tasking);
                escort.act_into(env.observation(), &mut actions);
                env.step(&actions);
                ticks += 1;
            }
            let s = env.summary();
            format!("{:?}", s.outcome).hash(&mut fingerprint);
            (
                s.steps,
                s.damage.to_bits(),
                s.neutralized,
                s.obstacle_contacts,
            )
                .hash(&mut fingerprint);
            (on_board.decisions(), on_board.departures()).hash(&mut fingerprint);
            scenes.push(scene);
        }
    }
    let played = started.elapsed();
    decision_times.sort();

    // The queries over every tick's scene, three passes, the fastest kept.
    let chart = Preset::V4v3.config().sensors.chart;
    let mut distances = Vec::new();
    let (mut scans, mut scan_time) = (0u64, Duration::MAX);
    let (mut lines, mut line_time) = (0u64, Duration::MAX);
    for pass in 0..3 {
        let (mut n, t) = (0u64, Instant::now());
        for s in &scenes {
            for &(p, h) in &s.poses {
                s.map
                    .clearance_scan(p, h, chart.rays as usize, chart.range_m, &mut distances);
                if pass == 0 {
                    for d in &distances {
                        d.to_bits().hash(&mut fingerprint);
                    }
                }
                n += 1;
            }
        }
        scan_time = scan_time.min(t.elapsed());
        scans = n;
        let (mut n, mut blocked, t) = (0u64, 0u64, Instant::now());
        for s in &scenes {
            for &(a, b) in &s.sight_lines {
                let hit = s.map.line_blocked(a, b);
                blocked += hit as u64;
                if pass == 0 {
                    hit.hash(&mut fingerprint);
                }
                n += 1;
            }
        }
        line_time = line_time.min(t.elapsed());
        lines = n;
        std::hint::black_box(blocked);
    }

    println!(
        "planner on board, 4v3, tuned-charted, {} episode(s) per opponent (seeds {base}), one thread",
        episodes
    );
    println!();
    println!("| what | count | median | p90 | max | total |");
    println!("|---|---|---|---|---|---|");
    let total: Duration = decision_times.iter().sum();
    println!(
        "| a decision (`OnBoard::tasking` on its tick) | {} | {:.1} ms | {:.1} ms | {:.1} ms | {:.2} s |",
        decision_times.len(),
        ms(quantile(&decision_times, 0.5)),
        ms(quantile(&decision_times, 0.9)),
        ms(quantile(&decision_times, 1.0)),
        total.as_secs_f64()
    );
    println!(
        "| the other ticks' `tasking` | {} | | | | {:.3} s |",
        ticks - decision_times.len() as u64,
        other_ticks.as_secs_f64()
    );
    println!(
        "| clearance scan ({} rays, {} m) | {} | {:.0} ns each | | | {:.3} s |",
        chart.rays,
        chart.range_m,
        scans,
        scan_time.as_nanos() as f64 / scans.max(1) as f64,
        scan_time.as_secs_f64()
    );
    println!(
        "| line of sight, escort to attacker | {} | {:.0} ns each | | | {:.3} s |",
        lines,
        line_time.as_nanos() as f64 / lines.max(1) as f64,
        line_time.as_secs_f64()
    );
    println!();
    println!(
        "episodes played in {:.1} s ({ticks} ticks); fingerprint {:016x}",
        played.as_secs_f64(),
        fingerprint.finish()
    );
}
