//! Dumps a golden episode for the PyTorch side-by-side check
//! (`service/benches/pytorch/`): a paper-size checkpoint per temporal mode, a
//! deterministic synthetic 4v3 episode, the exact normalized padded inputs
//! that [`FusionInput`] and [`SetBatch`] build for every tick, Picket's
//! intermediate tensors and actions, and in-process timings of the same
//! forward that the PyTorch script times.
//!
//! ```text
//! cargo run --release -p policy --example golden -- --out-dir DIR [--checkpoint CK]... [--reps N]
//! ```
//!
//! Without `--checkpoint`, the checkpoints are `DIR/checkpoints/{full_window,streaming}`,
//! made on first use: `seeded_weights` (seed 2026) with every bias and layer
//! norm parameter then moved off its initial value (a zero bias or an identity
//! norm would hide a wrong bias or norm in the reimplementation), and seeded
//! non-identity normalization statistics. Writes `DIR/golden-{mode}.json` per
//! checkpoint. Threads: candle reads `RAYON_NUM_THREADS` (default: all cores).

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, D};
use domain::{
    AttackerKinematics, ContactKind, EscortObservation, FriendlyState, HvuState, Navigation,
    OpticalDetection, RadarTrack, SwarmTick, Vec2,
};
use policy::checkpoint::{self, Manifest, Provenance};
use policy::encoding::{FeatureStats, FusionInput, Normalization, SetBatch, TickEncoder};
use policy::nn::Pass;
use policy::state::{ActionMode, SwarmState};
use policy::{ModelConfig, Policy, TemporalMode};
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

const SEED: u64 = 2026;
const ESCORTS: usize = 4;
const ATTACKERS: u32 = 3;
const TICKS: usize = 50;

fn mode_name(mode: TemporalMode) -> &'static str {
    match mode {
        TemporalMode::FullWindow => "full_window",
        TemporalMode::Streaming => "streaming",
    }
}

/// Moves every bias and layer-norm parameter off its initial value, seeded.
fn perturb(vm: &candle_nn::VarMap, seed: u64) -> Result<()> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let data = vm.data().lock().map_err(|_| "var map poisoned")?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let is_norm = name.contains(".ln1.") || name.contains(".ln2.") || name.contains("norm.");
        if !(is_norm || name.ends_with("bias")) {
            continue;
        }
        let base = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        let values: Vec<f32> = base
            .iter()
            .map(|b| b + rng.random_range(-0.2f32..0.2))
            .collect();
        var.set(&Tensor::from_vec(values, var.dims(), &Device::Cpu)?)?;
    }
    Ok(())
}

fn seeded_stats(n: usize, rng: &mut impl Rng) -> FeatureStats {
    FeatureStats {
        mean: (0..n).map(|_| rng.random_range(-0.3f32..0.3)).collect(),
        std: (0..n).map(|_| rng.random_range(0.5f32..2.0)).collect(),
    }
}

fn seeded_normalization(seed: u64) -> Normalization {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let d = Normalization::default();
    Normalization {
        ego: seeded_stats(d.ego.mean.len(), &mut rng),
        radar: seeded_stats(d.radar.mean.len(), &mut rng),
        optical: seeded_stats(d.optical.mean.len(), &mut rng),
        friendly: seeded_stats(d.friendly.mean.len(), &mut rng),
        threats: seeded_stats(d.threats.mean.len(), &mut rng),
        tactical: seeded_stats(d.tactical.mean.len(), &mut rng),
        adversary: seeded_stats(d.adversary.mean.len(), &mut rng),
    }
}

fn make_checkpoint(dir: &Path, mode: TemporalMode) -> Result<()> {
    let cfg = ModelConfig::paper().with_temporal(mode);
    let vm = checkpoint::seeded_weights(&cfg, SEED)?;
    perturb(&vm, SEED + 1)?;
    let mut manifest = Manifest::new(format!("golden-paper-{}-s{SEED}", mode_name(mode)), cfg);
    manifest.normalization = seeded_normalization(SEED + 2);
    manifest.provenance = Provenance {
        command: "cargo run --release -p policy --example golden".into(),
        seed: SEED,
        scenarios: Vec::new(),
    };
    checkpoint::save(dir, manifest, &vm)?;
    Ok(())
}

/// A deterministic 4v3 episode: escorts on a ring around a moving HVU, three
/// attackers closing in and always in the fused picture; radar tracks drop
/// out now and then, optical detections come and go (empty sets included).
fn episode() -> Vec<SwarmTick> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(SEED + 3);
    (0..TICKS)
        .map(|t| {
            let tf = t as f32;
            let hvu = HvuState {
                position: Vec2::new(1000.0 + 5.0 * tf, 2000.0 + 1.0 * tf),
                heading: 0.1 + 0.01 * tf,
                speed: 5.0,
                damage: 0.4 * tf,
            };
            let attackers: Vec<AttackerKinematics> = (0..ATTACKERS)
                .map(|i| AttackerKinematics {
                    track_id: 7 + i,
                    position: Vec2::new(
                        3200.0 - 14.0 * tf + rng.random_range(-20.0..20.0),
                        1500.0 + 450.0 * i as f32 - 3.0 * tf,
                    ),
                    velocity: Vec2::new(
                        -14.0 + rng.random_range(-1.5..1.5),
                        -3.0 + rng.random_range(-1.0..1.0),
                    ),
                })
                .collect();
            let ring = |e: u32| {
                let a = e as f32 * 1.57 + 0.02 * tf;
                (
                    a,
                    hvu.position
                        .add(Vec2::new(350.0 * a.cos(), 350.0 * a.sin())),
                )
            };
            let mut escorts = Vec::with_capacity(ESCORTS);
            for e in 0..ESCORTS as u32 {
                let (a, position) = ring(e);
                let nav = Navigation {
                    position,
                    heading: a + 1.57 + rng.random_range(-0.3..0.3),
                    speed: rng.random_range(3.0..12.0),
                };
                let mut radar_tracks = Vec::new();
                let mut optical_detections = Vec::new();
                for k in &attackers {
                    if rng.random_bool(0.85) {
                        let jitter =
                            Vec2::new(rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0));
                        radar_tracks.push(RadarTrack {
                            track_id: k.track_id,
                            position: k.position.add(jitter),
                            velocity: k.velocity.add(Vec2::new(rng.random_range(-1.0..1.0), 0.0)),
                        });
                    }
                    if rng.random_bool(0.4) {
                        let kind = if rng.random_bool(0.8) {
                            ContactKind::Attacker
                        } else {
                            ContactKind::Unknown
                        };
                        optical_detections.push(OpticalDetection {
                            position: k.position,
                            heading: k.velocity.y.atan2(k.velocity.x),
                            speed: k.velocity.norm(),
                            kind,
                        });
                    }
                }
                let mut friendlies = Vec::new();
                for f in (0..ESCORTS as u32).filter(|f| *f != e) {
                    if rng.random_bool(0.9) {
                        let (b, position) = ring(f);
                        friendlies.push(FriendlyState {
                            escort_id: 20 + f,
                            position,
                            velocity: Vec2::from_heading(b + 1.57, 5.0),
                        });
                    }
                }
                escorts.push(EscortObservation {
                    escort_id: 20 + e,
                    nav,
                    radar_tracks,
                    optical_detections,
                    friendlies,
                    clearance: None,
                });
            }
            SwarmTick {
                swarm_id: "golden".into(),
                episode_id: "golden-1".into(),
                tick: t as u64,
                sim_time: t as f64 * 0.2,
                escorts,
                hvu,
                attackers,
            }
        })
        .collect()
}

fn v2(t: &Tensor) -> Result<Value> {
    Ok(serde_json::to_value(t.to_vec2::<f32>()?)?)
}

fn v3(t: &Tensor) -> Result<Value> {
    Ok(serde_json::to_value(t.to_vec3::<f32>()?)?)
}

fn set_json(s: &SetBatch) -> Result<Value> {
    Ok(json!({ "features": v3(&s.features)?, "mask": v2(&s.mask)? }))
}

/// Swarms per batch the serving path is timed at (the issue's 1 / 4 / 16 /
/// 64 / 256).
const SWARM_COUNTS: [usize; 5] = [1, 4, 16, 64, 256];

/// Median, 10th and 90th percentile of `f`'s wall time over `reps` runs, µs.
fn time_us(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<Value> {
    for _ in 0..reps.div_ceil(10).max(3) {
        f()?;
    }
    let mut us = Vec::with_capacity(reps);
    for _ in 0..reps {
        let start = Instant::now();
        f()?;
        us.push(start.elapsed().as_secs_f64() * 1e6);
    }
    us.sort_by(f64::total_cmp);
    let q = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
    Ok(json!({ "median": q(0.5), "p10": q(0.1), "p90": q(0.9), "reps": reps }))
}

/// Hypernetwork deltas for one swarm (`z_adv: [1, d_opp]`) applied to its
/// escorts' hidden states `h: [E, d]`: the head outputs `[E, 4]`.
fn head(p: &Policy, h: &Tensor, z_adv: &Tensor) -> Result<Tensor> {
    let owner = Tensor::zeros(h.dim(0)?, DType::U32, h.device())?;
    let deltas = p.hyper.forward(z_adv)?;
    let deltas = [deltas[0].select(&owner)?, deltas[1].select(&owner)?];
    Ok(p.head.forward(h, &deltas)?)
}

fn mean_rows(t: &Tensor) -> Result<Tensor> {
    Ok(t.mean(1)?) // [B, T, d] -> [B, d]
}

fn run(ck_dir: &Path, out: &Path, reps: usize) -> Result<()> {
    let dev = Device::Cpu;
    let ck = checkpoint::load(ck_dir, &dev)?;
    let p = &ck.policy;
    let cfg = p.config().clone();
    let mode = cfg.temporal;
    let norm = p.normalization().clone();
    let ticks = episode();

    // Picket's serving path: one warm SwarmState through the episode.
    let mut state = SwarmState::new(p, ESCORTS);
    let mut actions = Vec::with_capacity(TICKS);
    let mut states_before_last = None;
    for (i, tick) in ticks.iter().enumerate() {
        if i + 1 == TICKS {
            states_before_last = Some(state.clone());
        }
        state.observe(tick)?;
        let a = p.act_batch(&mut [&mut state], ActionMode::Deterministic)?;
        actions.push(a.into_iter().next().ok_or("no actions")?);
    }

    // The same episode through the public pieces, keeping every input and
    // intermediate tensor.
    let mut encoder = TickEncoder::new(&cfg.tactics);
    let mut inputs = Vec::with_capacity(TICKS);
    let mut fused = Vec::with_capacity(TICKS);
    let mut tokens = Vec::with_capacity(TICKS);
    let mut steps = Vec::with_capacity(TICKS);
    for tick in &ticks {
        let features = encoder.encode(tick);
        let rows: Vec<_> = features.escorts.iter().collect();
        let fusion_input = FusionInput::new(&rows, &norm, &dev)?;
        let adversary = SetBatch::new(&[&features.adversary[..]], &norm.adversary, &dev)?;
        let (z, alpha) = p.fusion.forward(&fusion_input)?; // [E, d], [E, MODALITIES]
        let token = p.adversary_tokens.forward(&adversary)?; // [1, d_opp]
        steps.push(json!({
            "tick": tick.tick,
            "observation": serde_json::to_value(tick)?,
            "raw": {
                "escorts": features.escorts.iter().map(|e| json!({
                    "ego": e.ego, "radar": e.radar, "optical": e.optical, "friendly": e.friendly,
                    "threats": e.threats, "tactical": e.tactical,
                })).collect::<Vec<_>>(),
                "adversary": features.adversary,
            },
            "fusion_input": {
                "ego": v2(&fusion_input.ego)?,
                "radar": set_json(&fusion_input.radar)?,
                "optical": set_json(&fusion_input.optical)?,
                "friendly": set_json(&fusion_input.friendly)?,
                "threats": set_json(&fusion_input.threats)?,
                "tactical": v2(&fusion_input.tactical)?,
            },
            "adversary_input": set_json(&adversary)?,
            "fused": v2(&z)?,
            "alpha": v2(&alpha)?,
            "adversary_token": v2(&token)?,
        }));
        inputs.push((fusion_input, adversary));
        fused.push(z.unsqueeze(1)?);
        tokens.push(token.unsqueeze(1)?);
    }
    let z_all = Tensor::cat(&fused, 1)?; // [E, T, d]
    let tok_all = Tensor::cat(&tokens, 1)?; // [1, T, d_opp]
    let (wa, wo) = (cfg.actor.window, cfg.opponent.window);
    let banded = match mode {
        TemporalMode::Streaming => {
            let ones = |b| Tensor::ones((b, TICKS), DType::F32, &dev);
            Some((
                p.actor
                    .forward_banded(&z_all, &ones(ESCORTS)?, Pass::Inference)?
                    .0,
                p.opponent
                    .forward_banded(&tok_all, &ones(1)?, Pass::Inference)?
                    .0,
            ))
        }
        TemporalMode::FullWindow => None,
    };
    let mut worst = 0f32;
    for i in 0..TICKS {
        let (na, no) = ((i + 1).min(wa), (i + 1).min(wo));
        let (h, z_adv) = match &banded {
            None => {
                let x = z_all.narrow(1, i + 1 - na, na)?;
                let h = p.actor.forward_window(
                    &x,
                    &Tensor::ones((ESCORTS, na), DType::F32, &dev)?,
                    Pass::Inference,
                )?;
                let o = p.opponent.forward_window(
                    &tok_all.narrow(1, i + 1 - no, no)?,
                    &Tensor::ones((1, no), DType::F32, &dev)?,
                    Pass::Inference,
                )?;
                (h.narrow(1, na - 1, 1)?.squeeze(1)?, mean_rows(&o)?)
            }
            Some((actor, opponent)) => (
                actor.narrow(1, i, 1)?.squeeze(1)?,
                mean_rows(&opponent.narrow(1, i + 1 - no, no)?)?,
            ),
        };
        let out = head(p, &h, &z_adv)?;
        let means = out.narrow(1, 0, 2)?.tanh()?.to_vec2::<f32>()?;
        for (m, a) in means.iter().zip(&actions[i]) {
            worst = worst
                .max((m[0] - a.thrust).abs())
                .max((m[1] - a.rudder).abs());
        }
        let step = steps[i].as_object_mut().ok_or("step is an object")?;
        step.insert("hidden".into(), v2(&h)?);
        step.insert("z_adv".into(), v2(&z_adv)?);
        step.insert("head".into(), v2(&out)?);
        step.insert(
            "actions".into(),
            json!(actions[i]
                .iter()
                .map(|a| [a.thrust, a.rudder])
                .collect::<Vec<_>>()),
        );
    }
    println!(
        "golden {}: act_batch vs the public-API forward over {TICKS} ticks: max abs diff {worst:.3e}",
        mode_name(mode)
    );
    if worst > 1e-4 {
        return Err(format!("Picket's serving path and its own layers disagree by {worst}").into());
    }

    // Timings, all for the episode's last tick, window full.
    let threads = candle_core::utils::get_num_threads();
    let mut timing = serde_json::Map::new();
    timing.insert("threads".into(), json!(threads));
    let last = TICKS - 1;
    if mode == TemporalMode::FullWindow {
        // The actor transformer alone over the window: [E, 16, d].
        let x = z_all.narrow(1, TICKS - wa, wa)?.contiguous()?;
        let valid = Tensor::ones((ESCORTS, wa), DType::F32, &dev)?;
        timing.insert(
            "actor_window".into(),
            time_us(reps, || {
                let h = p.actor.forward_window(&x, &valid, Pass::Inference)?;
                h.narrow(1, wa - 1, 1)?.to_vec3::<f32>()?;
                Ok(())
            })?,
        );
        // One whole full-window tick from the newest tick's encoded inputs and
        // the previous ticks' fused embeddings and adversary tokens: fusion,
        // actor over the window, adversary token, opponent encoder over its
        // window, hypernetwork, head. What act_batch computes for a warm
        // full-window swarm, less its bookkeeping.
        let (fusion_input, adversary) = &inputs[last];
        let z_prev = z_all.narrow(1, TICKS - wa, wa - 1)?.contiguous()?; // [E, 15, d]
        let tok_prev = tok_all.narrow(1, TICKS - wo, wo - 1)?.contiguous()?; // [1, 31, d_opp]
        let valid_o = Tensor::ones((1, wo), DType::F32, &dev)?;
        timing.insert(
            "tick_forward".into(),
            time_us(reps, || {
                let (z, _) = p.fusion.forward(fusion_input)?;
                let x = Tensor::cat(&[&z_prev, &z.unsqueeze(1)?], 1)?;
                let h = p.actor.forward_window(&x, &valid, Pass::Inference)?;
                let h = h.narrow(1, wa - 1, 1)?.squeeze(1)?;
                let tok = p.adversary_tokens.forward(adversary)?;
                let xo = Tensor::cat(&[&tok_prev, &tok.unsqueeze(1)?], 1)?;
                let o = p.opponent.forward_window(&xo, &valid_o, Pass::Inference)?;
                let out = head(p, &h, &o.mean(D::Minus2)?)?;
                out.to_vec2::<f32>()?;
                Ok(())
            })?,
        );
    }
    // The serving path: a warm swarm observes its newest tick and acts
    // (encoding, batching, cache update included; fresh state copies made
    // outside the timed region).
    let before = states_before_last.ok_or("episode has a last tick")?;
    let warm_reps = reps + reps.div_ceil(10).max(3);
    let mut copies: Vec<SwarmState> = (0..warm_reps).map(|_| before.clone()).collect();
    timing.insert(
        "act_batch_warm".into(),
        time_us(reps, || {
            let mut s = copies.pop().ok_or("out of state copies")?;
            s.observe(&ticks[last])?;
            p.act_batch(&mut [&mut s], ActionMode::Deterministic)?;
            Ok(())
        })?,
    );
    // The serving path at fleet sizes: `n` warm swarms (copies of this
    // one) observe a tick and act in one batch, as one engine worker runs
    // them. Each rep feeds the episode's last tick again, so the caches stay
    // warm and no copies pile up.
    if mode == TemporalMode::Streaming {
        for n in SWARM_COUNTS {
            let mut swarms: Vec<SwarmState> = (0..n).map(|_| before.clone()).collect();
            timing.insert(
                format!("act_batch_warm_x{n}"),
                time_us((reps / n).max(20), || {
                    for s in &mut swarms {
                        s.observe(&ticks[last])?;
                    }
                    let mut refs: Vec<&mut SwarmState> = swarms.iter_mut().collect();
                    p.act_batch(&mut refs, ActionMode::Deterministic)?;
                    Ok(())
                })?,
            );
        }
    }
    for (k, v) in &timing {
        println!("golden {} timing {k}: {v}", mode_name(mode));
    }

    let doc = json!({
        "format": 1,
        "checkpoint": std::fs::canonicalize(ck_dir)?.display().to_string(),
        "version": ck.manifest.version,
        "temporal": mode_name(mode),
        "config": serde_json::to_value(&cfg)?,
        "normalization": serde_json::to_value(&norm)?,
        "escorts": ESCORTS,
        "ticks": TICKS,
        "self_check_max_abs_diff": worst,
        "timing_us": timing,
        "steps": steps,
    });
    std::fs::write(out, serde_json::to_vec(&doc)?)?;
    println!("golden {}: wrote {}", mode_name(mode), out.display());
    Ok(())
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let mut out_dir: Option<PathBuf> = None;
    let mut checkpoints: Vec<PathBuf> = Vec::new();
    let mut reps = 300usize;
    while let Some(a) = args.next() {
        let mut value = || args.next().ok_or(format!("{a} needs a value"));
        match a.as_str() {
            "--out-dir" => out_dir = Some(value()?.into()),
            "--checkpoint" => checkpoints.push(value()?.into()),
            "--reps" => reps = value()?.parse()?,
            other => {
                return Err(format!(
                    "unknown argument {other:?}; usage: golden --out-dir DIR [--checkpoint CK]... [--reps N]"
                )
                .into())
            }
        }
    }
    let out_dir = out_dir.ok_or("--out-dir DIR is required")?;
    std::fs::create_dir_all(&out_dir)?;
    if checkpoints.is_empty() {
        for mode in [TemporalMode::FullWindow, TemporalMode::Streaming] {
            let dir = out_dir.join("checkpoints").join(mode_name(mode));
            if !dir.exists() {
                make_checkpoint(&dir, mode)?;
            }
            checkpoints.push(dir);
        }
    }
    for ck in &checkpoints {
        let mode = checkpoint::read_manifest(ck)?.config.temporal;
        run(
            ck,
            &out_dir.join(format!("golden-{}.json", mode_name(mode))),
            reps,
        )?;
    }
    Ok(())
}
