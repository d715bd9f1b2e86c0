//! Rollout throughput: policy episodes stepped together in one `Fleet`,
//! the bundled checkpoint acting through `Policy::act_batch`, on the
//! packed path beside candle (`Policy::unpacked`) in one run, at several
//! fleet sizes. What a DAgger round or an evaluation spends its time on.
//!
//! `RAYON_NUM_THREADS=1 cargo run --release -p trainer --example rollout_speed [-- SECONDS]`
//! (SECONDS per cell, default 20). Prints a Markdown table of env-steps/s.

use std::time::Instant;

use sim::{episode_seed, Opponent, Preset};
use trainer::rollout::{Controller, EpisodeSpec, Fleet, Teacher};

/// Env steps per second of `envs` policy episodes (DAgger-labelled when
/// `label`) run for `seconds` on `policy`.
fn throughput(policy: &policy::Policy, envs: usize, label: bool, seconds: f64) -> f64 {
    let mut fleet = Fleet::new(&Preset::V4v3.config(), envs);
    let opponents = Opponent::all();
    let mut k = 0u64;
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < seconds {
        while fleet.free() > 0 {
            let spec = EpisodeSpec {
                opponent: opponents[k as usize % opponents.len()],
                seed: episode_seed(11, k),
                controller: Controller::Policy,
                record: label,
                labeller: label.then(Teacher::labeller),
            };
            fleet.start(spec, policy).expect("start");
            k += 1;
        }
        fleet.step(policy, None).expect("step");
    }
    fleet.env_steps() as f64 / t0.elapsed().as_secs_f64()
}

fn main() -> anyhow::Result<()> {
    let seconds: f64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(20.0);
    let ck = policy::checkpoint::load("checkpoints/default".as_ref(), &candle_core::Device::Cpu)?;
    let packed = ck.policy;
    let candle = packed.clone().unpacked();
    println!(
        "checkpoint {} ({}), {seconds} s per cell, RAYON_NUM_THREADS={}",
        ck.manifest.version,
        packed.config().name,
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into())
    );
    println!("| envs | DAgger labels | packed env-steps/s | candle env-steps/s | ratio |");
    println!("|---|---|---|---|---|");
    for (envs, label) in [(8, false), (8, true), (32, false), (64, false), (64, true)] {
        let p = throughput(&packed, envs, label, seconds);
        let c = throughput(&candle, envs, label, seconds);
        println!(
            "| {envs} | {} | {p:.0} | {c:.0} | {:.2}x |",
            if label { "yes" } else { "no" },
            p / c
        );
    }
    Ok(())
}
