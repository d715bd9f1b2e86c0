//! The critic update step, timed: (a) the CPU preset's twin centralized
//! critics (GAT + causal transformer + Q head, `trainer::critic::Critic`)
//! on a batch shaped like a real update, and (b) a 2-layer d128 causal
//! transformer critic over 56 tokens at batch 256 with an MLP Q head, built
//! from `policy::nn`'s composed layers. Each step is forward, squared-error
//! loss, backward and a `trainer::adam::Adam` step. Prints a table of
//! medians; `trainer/benches/pytorch/critic.py` is the PyTorch twin and
//! `trainer/benches/pytorch/run.sh` runs both side by side.
//!
//! Inputs are synthetic (seeded uniform noise) with the real shapes:
//! (a) the `cpu` preset's 8 segments of 47 ticks (burn-in, 32 loss
//! ticks, the bootstrap tick), 4 escorts with the actor's d64 hidden states,
//! 1 to 6 tracked attackers per tick; the update as `Learner::update` does
//! it for the critics: both target critics' state and Q for the bootstrap
//! value, both online critics' state and Q, the summed TD loss, backward and
//! one Adam step over both critics' variables.
//!
//! `cargo bench -p trainer --bench critic_step [-- --reps N] [-- --only a|b]`
//! (`RAYON_NUM_THREADS` chooses candle's threads; the table says what was used).

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{VarBuilder, VarMap};
use policy::config::Activation;
use policy::encoding::{FeatureStats, SetBatch, ADVERSARY_FEATURES};
use policy::nn::{EncoderLayer, Kernels, LayerNorm, Linear, Mlp, Pass, MASKED};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use trainer::adam::Adam;
use trainer::critic::Critic;
use trainer::TrainConfig;

// The allocator the trainer binary uses.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

type Res<T> = anyhow::Result<T>;

fn uniform(rng: &mut StdRng, shape: &[usize], scale: f32) -> Res<Tensor> {
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-scale..scale)).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

fn named_vars(vm: &VarMap) -> Vec<(String, Var)> {
    let data = vm.data().lock().expect("var map lock");
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn param_count(vms: &[&VarMap]) -> usize {
    vms.iter()
        .flat_map(|vm| named_vars(vm))
        .map(|(_, v)| v.elem_count())
        .sum()
}

/// (a) The CPU preset's twin critics and their targets on one batch.
struct PresetStep {
    critics: Vec<Critic>,
    targets: Vec<Critic>,
    vars: Vec<VarMap>,
    opt: Adam,
    hidden: Tensor,
    attackers: SetBatch,
    valid: Tensor,
    actions: Tensor,
    next_actions: Tensor,
    rewards: Tensor,
    loss_mask: Tensor,
    count: f64,
    gamma: f64,
    clip: f64,
}

impl PresetStep {
    fn new() -> Res<Self> {
        let cfg = TrainConfig::preset("cpu").unwrap();
        let escorts = 4;
        let b = cfg.segments_per_update();
        let loss_ticks = cfg.algorithm.segment;
        let t = cfg.burn_in() + loss_ticks + 1;
        let d_actor = cfg.model.actor.d_model;
        let dev = Device::Cpu;
        let build = |vm: &VarMap| {
            Critic::new(
                &cfg.method.actor_critic().unwrap().critic,
                cfg.activation(),
                d_actor,
                escorts,
                VarBuilder::from_varmap(vm, DType::F32, &dev),
            )
        };
        let vars: Vec<VarMap> = (0..4).map(|_| VarMap::new()).collect();
        let mut nets = vars
            .iter()
            .map(build)
            .collect::<candle_core::Result<Vec<_>>>()?;
        let targets = nets.split_off(2);
        let params = (0..2)
            .flat_map(|k| {
                named_vars(&vars[k])
                    .into_iter()
                    .map(move |(n, v)| (format!("critic{k}.{n}"), v))
            })
            .collect();
        let opt = Adam::new(vec![(cfg.algorithm.lr_critic, params)])?;

        let mut rng = StdRng::seed_from_u64(7);
        // Every segment full length except two shorter ones (left-padded).
        let lens: Vec<usize> = (0..b)
            .map(|i| if i < 2 { t - 9 * (i + 1) } else { t })
            .collect();
        let mut valid = vec![0f32; b * t];
        let mut loss = vec![0f32; b * t];
        for (i, &len) in lens.iter().enumerate() {
            for p in t - len..t {
                valid[i * t + p] = 1.0;
            }
            for p in t - loss_ticks.min(len - 1) - 1..t - 1 {
                loss[i * t + p] = 1.0;
            }
        }
        let count = f64::from(loss.iter().sum::<f32>());
        let max_attackers = 6;
        let sets: Vec<Vec<[f32; ADVERSARY_FEATURES]>> = (0..b * t)
            .map(|_| {
                (0..rng.random_range(1..=max_attackers))
                    .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                    .collect()
            })
            .collect();
        let rows: Vec<&[[f32; ADVERSARY_FEATURES]]> = sets.iter().map(|s| &s[..]).collect();
        let attackers = SetBatch::new(&rows, &FeatureStats::identity(ADVERSARY_FEATURES), &dev)?;
        Ok(Self {
            critics: nets,
            targets,
            vars,
            opt,
            hidden: uniform(&mut rng, &[b, escorts, t, d_actor], 1.0)?,
            attackers,
            valid: Tensor::from_vec(valid, (b, t), &dev)?,
            actions: uniform(&mut rng, &[b, t, 2 * escorts], 1.0)?,
            next_actions: uniform(&mut rng, &[b, t, 2 * escorts], 1.0)?,
            rewards: uniform(&mut rng, &[b, t], 1.0)?,
            loss_mask: Tensor::from_vec(loss, (b, t), &dev)?,
            count,
            gamma: cfg.algorithm.gamma,
            clip: cfg.algorithm.grad_clip,
        })
    }

    fn describe(&self) -> Res<String> {
        let (b, e, t, d) = self.hidden.dims4()?;
        let (_, s, _) = self.attackers.features.dims3()?;
        Ok(format!(
            "(a) cpu preset twin critics: {b} segments x {t} ticks, {e} escorts (d_actor {d}) + up to {s} attackers, {} loss ticks, {} params per critic",
            self.count,
            param_count(&[&self.vars[0]])
        ))
    }

    fn step(&mut self) -> Res<f32> {
        let (h, a, v) = (&self.hidden, &self.attackers, &self.valid);
        let y = {
            let mut q_next: Option<Tensor> = None;
            for target in &self.targets {
                let s = target.state(h, a, v)?.detach();
                let q = target.q(&s, &self.next_actions)?.detach();
                q_next = Some(match q_next {
                    None => q,
                    Some(p) => p.minimum(&q)?,
                });
            }
            let q_next = q_next.expect("two targets");
            let (b, t) = q_next.dims2()?;
            let shifted = Tensor::cat(
                &[
                    &q_next.narrow(1, 1, t - 1)?,
                    &Tensor::zeros((b, 1), DType::F32, &Device::Cpu)?,
                ],
                1,
            )?;
            (&self.rewards + (shifted * self.gamma)?)?.detach()
        };
        let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu)?;
        for critic in &self.critics {
            let s = critic.state(h, a, v)?;
            let q = critic.q(&s, &self.actions)?;
            let l = (((q - &y)?.sqr()? * &self.loss_mask)?.sum_all()? / self.count)?;
            loss = (loss + l)?;
        }
        let grads = loss.backward()?;
        self.opt.step(&grads, self.clip)?;
        Ok(loss.to_scalar::<f32>()?)
    }
}

/// (b) A 2-layer d128 causal transformer critic over 56 tokens with an MLP
/// Q head on each token's state joined with its action.
struct TransformerStep {
    embed: Linear,
    layers: Vec<EncoderLayer>,
    norm: LayerNorm,
    q: Mlp,
    vars: VarMap,
    opt: Adam,
    tokens: Tensor,
    actions: Tensor,
    targets: Tensor,
    bias: Tensor,
}

/// The shapes of (b); `critic.py` has the same constants.
const B_BATCH: usize = 256;
const B_TOKENS: usize = 56;
const B_FEATURES: usize = 32;
const B_ACTIONS: usize = 8;
const B_D: usize = 128;
const B_HEADS: usize = 4;
const B_FF: usize = 512;
const B_LAYERS: usize = 2;
const B_Q_HIDDEN: usize = 256;

impl TransformerStep {
    fn new(activation: Activation) -> Res<Self> {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let k = Kernels::Composed;
        let embed = Linear::new(B_FEATURES, B_D, vb.pp("embed"), k)?;
        let layers = (0..B_LAYERS)
            .map(|i| {
                EncoderLayer::new(
                    B_D,
                    B_HEADS,
                    B_FF,
                    0.0,
                    activation,
                    vb.pp(format!("layers.{i}")),
                    k,
                )
            })
            .collect::<policy::Result<Vec<_>>>()?;
        let norm = LayerNorm::new(B_D, vb.pp("norm"), k)?;
        let q = Mlp::new(B_D + B_ACTIONS, B_Q_HIDDEN, 1, activation, vb.pp("q"), k)?;
        let opt = Adam::new(vec![(3e-4, named_vars(&vars))])?;
        let mut rng = StdRng::seed_from_u64(11);
        let t = B_TOKENS;
        let mut causal = vec![0f32; t * t];
        for i in 0..t {
            for j in i + 1..t {
                causal[i * t + j] = MASKED;
            }
        }
        Ok(Self {
            embed,
            layers,
            norm,
            q,
            opt,
            tokens: uniform(&mut rng, &[B_BATCH, t, B_FEATURES], 1.0)?,
            actions: uniform(&mut rng, &[B_BATCH, t, B_ACTIONS], 1.0)?,
            targets: uniform(&mut rng, &[B_BATCH, t], 1.0)?,
            bias: Tensor::from_vec(causal, (1, 1, t, t), &dev)?,
            vars,
        })
    }

    fn describe(&self, activation: Activation) -> String {
        format!(
            "(b) transformer critic: {B_LAYERS} layers d{B_D} {B_HEADS} heads ff{B_FF} {activation:?}, {B_TOKENS} tokens, batch {B_BATCH}, Q head {B_Q_HIDDEN}, {} params",
            param_count(&[&self.vars])
        )
    }

    fn step(&mut self) -> Res<f32> {
        let mut h = self.embed.forward(&self.tokens)?; // [B, T, d]
        for layer in &self.layers {
            h = layer.forward(&h, &self.bias, Pass::Training)?.0;
        }
        let s = self.norm.forward(&h)?;
        let x = Tensor::cat(&[&s, &self.actions], D::Minus1)?;
        let q = self.q.forward(&x)?.squeeze(D::Minus1)?; // [B, T]
        let loss = (q - &self.targets)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        self.opt.step(&grads, 0.0)?;
        Ok(loss.to_scalar::<f32>()?)
    }
}

fn median(times: &mut [f64]) -> f64 {
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn time(label: &str, warm: usize, reps: usize, mut f: impl FnMut() -> Res<f32>) -> Res<()> {
    let mut loss = 0.0;
    for _ in 0..warm {
        loss = f()?;
    }
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = Instant::now();
        loss = f()?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    anyhow::ensure!(loss.is_finite(), "{label}: loss {loss}");
    let min = times.iter().copied().fold(f64::INFINITY, f64::min);
    let max = times.iter().copied().fold(0.0, f64::max);
    println!(
        "| candle | {label} | {reps} | {:.1} | {min:.1} | {max:.1} |",
        median(&mut times)
    );
    Ok(())
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let reps: usize = flag("--reps").map(|s| s.parse()).transpose()?.unwrap_or(10);
    let only = flag("--only");
    let run = |which: &str| only.as_deref().is_none_or(|o| o == which);
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    println!("candle threads: {threads}");
    let mut described = Vec::new();
    let mut rows = Vec::new();
    if run("a") {
        let mut a = PresetStep::new()?;
        described.push(a.describe()?);
        rows.push((
            "a cpu-preset twin critics",
            2,
            reps,
            Box::new(move || a.step()) as Box<dyn FnMut() -> Res<f32>>,
        ));
    }
    for (key, act) in [("b", Activation::Gelu), ("b-relu", Activation::Relu)] {
        if run(key) {
            let mut b = TransformerStep::new(act)?;
            described.push(b.describe(act));
            let label = match act {
                Activation::Gelu => "b 2L d128 56tok b256 gelu",
                Activation::Relu => "b 2L d128 56tok b256 relu",
            };
            rows.push((label, 1, reps.div_ceil(2), Box::new(move || b.step())));
        }
    }
    for d in described {
        println!("{d}");
    }
    println!("| side | step | reps | median ms | min ms | max ms |\n|---|---|---|---|---|---|");
    for (label, warm, reps, mut f) in rows {
        time(label, warm, reps, &mut f)?;
    }
    Ok(())
}
