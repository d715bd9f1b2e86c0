//! In-process actor forward: the time of one tick's `Policy::act_batch` at
//! paper size and at the CPU preset, for 1, 4 and 64 escort rows, in
//! streaming and full-window modes. Prints a table of medians and p90s.
//!
//! `cargo bench -p tests --bench actor_forward` (set `RAYON_NUM_THREADS` to
//! choose candle's thread count; the table says what was used;
//! `BENCH_ONLY=paper/streaming` runs one preset/mode, e.g. for `perf record`).

use std::time::Instant;

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use domain::SwarmTick;
use policy::checkpoint::seeded_weights;
use policy::state::{ActionMode, SwarmState};
use policy::{ModelConfig, Policy, TemporalMode};

// The allocator the service binary uses.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn policy(cfg: &ModelConfig) -> Policy {
    let vm = seeded_weights(cfg, 1).expect("weights");
    Policy::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).expect("policy")
}

/// `swarms` episodes of `escorts` escorts each, from the simulator.
fn episodes(swarms: usize, escorts: usize, ticks: usize) -> Vec<Vec<SwarmTick>> {
    (0..swarms)
        .map(|s| {
            tests::sim_ticks(&format!("s{s}"), "e", ticks, s as u64)
                .into_iter()
                .map(|mut t| {
                    t.escorts.truncate(escorts);
                    t
                })
                .collect()
        })
        .collect()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default (2)".into());
    println!("candle threads: {threads}");
    println!(
        "| preset | mode | escort rows | swarms | median ms | p90 ms | rows/s |\n|---|---|---|---|---|---|---|"
    );
    let warm = 40;
    let reps = 200;
    for preset in ["paper", "cpu"] {
        for mode in [TemporalMode::Streaming, TemporalMode::FullWindow] {
            let label = match mode {
                TemporalMode::Streaming => "streaming",
                TemporalMode::FullWindow => "full-window",
            };
            if let Ok(only) = std::env::var("BENCH_ONLY") {
                if only != format!("{preset}/{label}") {
                    continue;
                }
            }
            let cfg = ModelConfig::preset(preset)
                .expect("preset")
                .with_temporal(mode);
            let p = policy(&cfg);
            for (swarms, escorts) in [(1, 1), (1, 4), (16, 4)] {
                let eps = episodes(swarms, escorts, warm + reps);
                let mut states: Vec<SwarmState> =
                    (0..swarms).map(|_| SwarmState::new(&p, escorts)).collect();
                let mut times = Vec::with_capacity(reps);
                for t in 0..warm + reps {
                    for (s, ep) in states.iter_mut().zip(&eps) {
                        s.observe(&ep[t]).expect("observe");
                    }
                    let start = Instant::now();
                    let mut refs: Vec<&mut SwarmState> = states.iter_mut().collect();
                    p.act_batch(&mut refs, ActionMode::Deterministic)
                        .expect("act");
                    if t >= warm {
                        times.push(start.elapsed().as_secs_f64() * 1e3);
                    }
                }
                times.sort_by(f64::total_cmp);
                let med = percentile(&times, 0.5);
                println!(
                    "| {preset} | {label} | {} | {swarms} | {med:.3} | {:.3} | {:.0} |",
                    swarms * escorts,
                    percentile(&times, 0.9),
                    (swarms * escorts) as f64 / (med / 1e3),
                );
            }
        }
    }
}
