//! Where the time of one training update goes: the policy's sequence
//! forward, the critics' state encoders, the Q heads, and the backward
//! passes, on a batch sampled from real scripted episodes.
//!
//! `cargo run --release -p trainer --example step_profile [-- SEGMENTS]`

use std::time::Instant;

use candle_core::Device;
use policy::nn::Pass;
use sim::{episode_seed, Opponent};
use sim::{Baseline, Preset};
use trainer::learner::{Batch, Learner, Step};
use trainer::replay::Replay;
use trainer::rollout::{Controller, EpisodeSpec, Fleet};
use trainer::TrainConfig;

fn time<T>(label: &str, reps: usize, mut f: impl FnMut() -> T) -> T {
    let mut out = None;
    let mut times = Vec::new();
    for _ in 0..reps {
        let t0 = Instant::now();
        out = Some(f());
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    println!("{label:<40} median {:>8.1} ms", times[times.len() / 2]);
    out.expect("at least one repetition")
}

fn main() -> anyhow::Result<()> {
    let cfg = TrainConfig::preset("cpu").unwrap();
    let segments: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(cfg.segments_per_update());
    let init = policy::checkpoint::seeded_weights(&cfg.model, 1)?;
    let mut learner = Learner::new(&cfg, 4, &init, Default::default(), 1)?;
    let snapshot = learner.snapshot()?;
    let mut replay = Replay::new(1 << 20, 1 << 32);
    let specs = (0..4)
        .map(|k| EpisodeSpec {
            opponent: Opponent::all()[0],
            seed: episode_seed(3, k),
            controller: Controller::baseline(Baseline::Scripted),
            record: true,
            labeller: None,
        })
        .collect();
    let mut eps = Vec::new();
    Fleet::new(&Preset::V4v3.config(), 4).run_all(specs, &snapshot, |f| eps.extend(f.stored))?;
    for e in eps {
        replay.push(e)?;
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    use rand::SeedableRng;
    let segs = replay.sample(&mut rng, segments, cfg.algorithm.segment, cfg.burn_in());
    let batch = Batch::new(&replay, &segs, &Device::Cpu)?;
    println!(
        "{segments} segments of up to {} ticks, 4 escorts ({} loss transitions)",
        cfg.burn_in() + cfg.algorithm.segment + 1,
        batch.count
    );
    let policy = learner.policy().clone();
    let out = time("policy forward_sequences", 5, || {
        policy
            .forward_sequences(&batch.ticks, Pass::Training)
            .unwrap()
    });
    time("policy forward + backward (sum of head)", 5, || {
        let o = policy
            .forward_sequences(&batch.ticks, Pass::Training)
            .unwrap();
        o.head.sum_all().unwrap().backward().unwrap()
    });
    let ac = learner
        .method::<trainer::learner::actor_critic::ActorCritic>()
        .expect("the cpu preset learns by the actor-critic");
    let (critics, _) = ac.critics();
    let critic = critics[0].clone();
    let hidden = out.hidden.detach();
    let attackers = trainer::learner::attackers_of(&batch, policy.normalization())?;
    let s = time("critic state (GAT + transformer)", 5, || {
        critic.state(&hidden, &attackers, &out.valid).unwrap()
    });
    time("critic state + q + backward", 5, || {
        let s = critic.state(&hidden, &attackers, &out.valid).unwrap();
        critic
            .q(&s, &batch.actions)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    });
    time("critic q head", 5, || critic.q(&s, &batch.actions).unwrap());
    let l = time("losses (forward, no backward)", 5, || {
        ac.losses(learner.actor(), &batch, 0.5).unwrap()
    });
    time("critic loss backward", 5, || l.critic.backward().unwrap());
    time("actor loss backward", 5, || l.actor.backward().unwrap());
    time("actor sac term backward", 5, || l.sac.backward().unwrap());
    if let Some(bc) = &l.bc {
        time("actor cloning term backward", 5, || bc.backward().unwrap());
    }
    time("cloning update (Step::Clone)", 5, || {
        learner.update(&batch, Step::Clone).unwrap()
    });
    time("critics-only update (Step::Critic)", 5, || {
        learner.update(&batch, Step::Critic).unwrap()
    });
    time("whole update (Step::Learn)", 5, || {
        learner
            .update(&batch, Step::Learn { bc_weight: 0.5 })
            .unwrap()
    });
    Ok(())
}
