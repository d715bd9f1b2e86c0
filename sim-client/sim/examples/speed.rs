//! Simulator throughput at 4v3 on one thread: env-steps/s for a single `Env`
//! and for a `VecEnv` of 1024 environments, with uniformly random escort
//! actions, rule-tactic attackers, and the full `SwarmTick` observation built
//! every step. Agent-steps/s counts the 4 controlled escorts per env-step.
//!
//! `cargo run --release -p sim --example speed -- [SECONDS_PER_CASE]`

use std::time::Instant;

use domain::Action;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use sim::{Env, Preset, VecEnv};

fn random_actions(rng: &mut StdRng, out: &mut [Action]) {
    for a in out.iter_mut() {
        *a = Action {
            thrust: rng.random_range(-1.0..=1.0),
            rudder: rng.random_range(-1.0..=1.0),
        };
    }
}

fn main() {
    let secs: f64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(5.0);
    let cfg = Preset::V4v3.config();
    let n = cfg.num_escorts;
    let mut rng = StdRng::seed_from_u64(7);

    // Single environment.
    let mut env = Env::new(cfg.clone(), 1).expect("config");
    let mut actions = vec![Action::default(); n];
    let mut steps = 0u64;
    let mut episodes = 0u64;
    let mut checksum = 0.0f64;
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < secs {
        for _ in 0..1000 {
            random_actions(&mut rng, &mut actions);
            let r = env.step(&actions);
            checksum += r.reward as f64 + env.observation().escorts[0].radar_tracks.len() as f64;
            steps += 1;
            if r.done {
                episodes += 1;
                env.reset(1 + episodes);
            }
        }
    }
    let single = steps as f64 / t0.elapsed().as_secs_f64();

    // 1024 environments.
    let num_envs = 1024;
    let mut venv = VecEnv::new(&cfg, num_envs, 1).expect("config");
    let mut flat = vec![Action::default(); num_envs * n];
    let mut vsteps = 0u64;
    let t1 = Instant::now();
    while t1.elapsed().as_secs_f64() < secs {
        random_actions(&mut rng, &mut flat);
        let rs = venv.step(&flat);
        checksum += rs.iter().map(|r| r.reward as f64).sum::<f64>();
        checksum += venv.observation(0).attackers.len() as f64;
        vsteps += num_envs as u64;
    }
    let vec_rate = vsteps as f64 / t1.elapsed().as_secs_f64();
    let finished = venv.drain_finished().len();

    println!("# sim speed, 4v3, random escort actions, observations built every step, 1 thread");
    println!("| case | env-steps/s | agent-steps/s (x{n} escorts) |");
    println!("|---|---|---|");
    println!(
        "| single env ({steps} steps, {episodes} episodes) | {single:.0} | {:.0} |",
        single * n as f64
    );
    println!(
        "| VecEnv x{num_envs} ({vsteps} steps, {finished} episodes) | {vec_rate:.0} | {:.0} |",
        vec_rate * n as f64
    );
    eprintln!("checksum {checksum:.3}");
}
