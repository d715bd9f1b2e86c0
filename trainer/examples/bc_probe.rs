//! How well a checkpoint imitates the scripted escort: the mean squared
//! error of its deterministic actions against the scripted escort's on
//! scripted episodes, next to the error of always answering the scripted
//! escort's mean action (the trivial predictor).
//!
//! `cargo run --release -p trainer --example bc_probe -- CHECKPOINT [EPISODES]`

use candle_core::Device;
use policy::nn::Pass;
use sim::{episode_seed, Opponent};
use sim::{Baseline, Preset};
use trainer::rollout::{Controller, EpisodeSpec, Fleet};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: bc_probe CHECKPOINT [EPISODES]"))?;
    let episodes: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(6);
    let ck = policy::checkpoint::load(dir.as_ref(), &Device::Cpu)?;
    let specs = (0..episodes)
        .map(|k| EpisodeSpec {
            opponent: Opponent::all()[(k % 6) as usize],
            seed: episode_seed(4242, k),
            controller: Controller::baseline(Baseline::Scripted),
            record: true,
            labeller: None,
        })
        .collect();
    let mut eps = Vec::new();
    Fleet::new(&Preset::V4v3.config(), 8).run_all(specs, &ck.policy, |f| eps.extend(f.stored))?;
    let (mut n, mut sum, mut sq, mut err) = (0f64, [0f64; 2], [0f64; 2], [0f64; 2]);
    for ep in &eps {
        let t = ep.transitions().min(400);
        let out = ck
            .policy
            .forward_sequences(&[&ep.ticks[..t]], Pass::Inference)?;
        let head = out.head.squeeze(0)?.to_vec3::<f32>()?; // [E][T][4]
        for j in 0..t {
            for (e, h) in head.iter().enumerate() {
                let a = &ep.actions[(j * ep.escorts + e) * 2..(j * ep.escorts + e) * 2 + 2];
                n += 1.0;
                for d in 0..2 {
                    let y = f64::from(a[d]);
                    sum[d] += y;
                    sq[d] += y * y;
                    err[d] += (f64::from(h[j][d].tanh()) - y).powi(2);
                }
            }
        }
    }
    for (d, name) in ["thrust", "rudder"].iter().enumerate() {
        let mean = sum[d] / n;
        println!(
            "{name}: scripted mean {mean:+.3}, trivial-predictor MSE {:.4}, checkpoint MSE {:.4}",
            sq[d] / n - mean * mean,
            err[d] / n
        );
    }
    println!("{} escort-ticks from {} scripted episodes", n, eps.len());
    Ok(())
}
