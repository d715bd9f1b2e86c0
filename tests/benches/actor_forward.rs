//! In-process act step: one tick's `Policy::act_batch` on the packed path
//! (what the service and the rollouts run) beside the candle reference
//! (`Policy::unpacked`), in one run, at paper size and at the CPU preset.
//!
//! Per case it prints the median and p90 of a warm tick with the weights in
//! cache (back to back), the median with the caches flushed before each tick
//! (what a swarm paced at 5 Hz meets: the weights have left the cache
//! between its ticks), heap allocations per tick, and the cold rebuild of
//! one swarm from its whole raw history (a reload or an eviction). The two
//! paths alternate tick by tick, so noise from the shared machine lands on
//! both. Then the packed path with `f32`, `bf16` and `int8` weights
//! (`Policy::with_weight_precision`) side by side, with the bytes a tick
//! reads and the largest action change against `f32`; the `f32` and `f16`
//! caches side by side; the packed path asked for no attention, for every
//! swarm's and for one swarm's (`Policy::act_batch_attending`) side by
//! side; the full-window mode (the paper's recompute, candle only).
//!
//! `cargo bench -p tests --bench actor_forward` (set `RAYON_NUM_THREADS=1`,
//! what the service's inference workers use; the table says what was used;
//! `BENCH_ONLY=paper` or `BENCH_ONLY=cpu` runs one preset, `BENCH_SECTION=`
//! `streaming`, `weights`, `cache`, `attention` or `full-window` one table).

use std::alloc::{GlobalAlloc, Layout};
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::Instant;

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use domain::SwarmTick;
use policy::checkpoint::seeded_weights;
use policy::state::{ActionMode, SwarmState};
use policy::{ModelConfig, Policy, TemporalMode};

/// The service binary's allocator, counting allocations.
struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static LIVE_BYTES: AtomicI64 = AtomicI64::new(0);

#[allow(unsafe_code)]
// SAFETY: forwards every call unchanged to mimalloc, only counting.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        LIVE_BYTES.fetch_add(layout.size() as i64, Ordering::Relaxed);
        // SAFETY: the caller's contract is passed on as is.
        unsafe { mimalloc::MiMalloc.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE_BYTES.fetch_sub(layout.size() as i64, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { mimalloc::MiMalloc.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        LIVE_BYTES.fetch_add(new_size as i64 - layout.size() as i64, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { mimalloc::MiMalloc.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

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

fn median(v: &mut [f64]) -> f64 {
    percentile(v, 0.5)
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Streams through more memory than the last-level cache holds.
struct Flush(Vec<u64>);

impl Flush {
    fn new() -> Self {
        Self(vec![1; 64 << 17]) // 64 MiB
    }
    fn run(&mut self) -> u64 {
        self.0.iter_mut().step_by(8).fold(0, |acc, v| {
            *v = v.wrapping_add(1);
            acc ^ *v
        })
    }
}

/// One path's figures for one case.
#[derive(Default)]
struct Figures {
    warm: Vec<f64>,
    flushed: Vec<f64>,
    allocations: Vec<f64>,
    rebuild: Vec<f64>,
}

impl Figures {
    /// One timed tick: flushed, or warm with its allocations.
    fn record(&mut self, flushed: bool, ms: f64, allocations: f64) {
        if flushed {
            self.flushed.push(ms);
        } else {
            self.warm.push(ms);
            self.allocations.push(allocations);
        }
    }
}

/// Heap bytes one swarm's model state holds once its history is full
/// (observed and acted on every tick of `episode`; the inference thread's
/// buffers are already grown by then).
fn session_bytes(p: &Policy, episode: &[SwarmTick]) -> usize {
    let before = LIVE_BYTES.load(Ordering::Relaxed);
    let mut state = SwarmState::new(p, episode[0].escorts.len());
    for t in &episode[..p.history_needed() + 5] {
        state.observe(t).expect("observe");
        p.act_batch(&mut [&mut state], ActionMode::Deterministic)
            .expect("act");
    }
    let bytes = LIVE_BYTES.load(Ordering::Relaxed) - before;
    drop(state);
    bytes.max(0) as usize
}

/// The packed path with its swarm caches in f32 and in f16, side by side.
fn cache_precisions(preset: &str, flush: &mut Flush) {
    let cfg = ModelConfig::preset(preset).expect("preset");
    let exact = policy(&cfg);
    let half = exact
        .clone()
        .with_cache_precision(policy::CachePrecision::F16);
    let warmup = exact.history_needed() + 5;
    let (reps, flushed_reps) = (120, 30);
    // One swarm's state with its history full: the same at every batch size.
    let one = episodes(1, 4, warmup);
    let (sa, sb) = (
        session_bytes(&exact, &one[0]) as f64 / 1024.0,
        session_bytes(&half, &one[0]) as f64 / 1024.0,
    );
    for swarms in [1, 16, 64] {
        let eps = episodes(swarms, 4, warmup + reps + flushed_reps);
        let mut states: [Vec<SwarmState>; 2] =
            std::array::from_fn(|_| (0..swarms).map(|_| SwarmState::new(&exact, 4)).collect());
        let mut figures = [Figures::default(), Figures::default()];
        for t in 0..warmup + reps + flushed_reps {
            for (k, p) in [&exact, &half].into_iter().enumerate() {
                for (s, ep) in states[k].iter_mut().zip(&eps) {
                    s.observe(&ep[t]).expect("observe");
                }
                let flushed = t >= warmup + reps;
                if flushed {
                    std::hint::black_box(flush.run());
                }
                let (ms, _) = tick(p, &mut states[k]);
                if t >= warmup {
                    let f = &mut figures[k];
                    if flushed { &mut f.flushed } else { &mut f.warm }.push(ms);
                }
            }
        }
        let [mut a, mut b] = figures;
        println!(
            "| {preset} | {swarms} | {:.3} / {:.3} | {:.3} / {:.3} | {sa:.0} / {sb:.0} |",
            median(&mut a.warm),
            median(&mut b.warm),
            median(&mut a.flushed),
            median(&mut b.flushed),
        );
    }
}

/// The packed path with its weights in f32, bf16 and int8
/// (`Policy::with_weight_precision`), the three alternating tick by tick,
/// each on its own swarm states fed the same observations; the action
/// error is against the f32 path's actions on the same tick.
fn weight_precisions(preset: &str, flush: &mut Flush) {
    use policy::WeightPrecision;
    let cfg = ModelConfig::preset(preset).expect("preset");
    let exact = policy(&cfg);
    let policies: Vec<Policy> = [
        WeightPrecision::F32,
        WeightPrecision::Bf16,
        WeightPrecision::Int8,
    ]
    .into_iter()
    .map(|p| exact.clone().with_weight_precision(p).expect("pack"))
    .collect();
    let mb: Vec<f64> = policies
        .iter()
        .map(|p| p.packed().expect("packed").weight_bytes() as f64 / 1e6)
        .collect();
    let warmup = exact.history_needed() + 5;
    let (reps, flushed_reps) = (120, 30);
    for swarms in [1, 4, 16, 64] {
        let eps = episodes(swarms, 4, warmup + reps + flushed_reps);
        let mut states: Vec<Vec<SwarmState>> = policies
            .iter()
            .map(|p| (0..swarms).map(|_| SwarmState::new(p, 4)).collect())
            .collect();
        let mut figures: Vec<Figures> = policies.iter().map(|_| Figures::default()).collect();
        let mut error = [0f32; 3];
        for t in 0..warmup + reps + flushed_reps {
            let mut actions = Vec::new();
            for (k, p) in policies.iter().enumerate() {
                let flushed = t >= warmup + reps;
                let mut refs = next_tick(&mut states[k], &eps, t, flushed, flush);
                let start = Instant::now();
                let a = p
                    .act_batch(&mut refs, ActionMode::Deterministic)
                    .expect("act");
                let ms = start.elapsed().as_secs_f64() * 1e3;
                if t >= warmup {
                    let f = &mut figures[k];
                    if flushed { &mut f.flushed } else { &mut f.warm }.push(ms);
                }
                actions.push(a);
            }
            for k in 1..policies.len() {
                for (x, y) in actions[k].iter().flatten().zip(actions[0].iter().flatten()) {
                    let e = (x.thrust - y.thrust).abs().max((x.rudder - y.rudder).abs());
                    error[k] = error[k].max(e);
                }
            }
        }
        let warm: Vec<f64> = figures.iter_mut().map(|f| median(&mut f.warm)).collect();
        let flushed: Vec<f64> = figures.iter_mut().map(|f| median(&mut f.flushed)).collect();
        println!(
            "| {preset} | {swarms} | {:.2} / {:.2} / {:.2} | {:.3} / {:.3} / {:.3} | {:.2}x / {:.2}x | {:.3} / {:.3} / {:.3} | {:.2}x / {:.2}x | {:.0} / {:.0} / {:.0} | {:.1e} / {:.1e} |",
            mb[0], mb[1], mb[2],
            warm[0], warm[1], warm[2],
            warm[0] / warm[1], warm[0] / warm[2],
            flushed[0], flushed[1], flushed[2],
            flushed[0] / flushed[1], flushed[0] / flushed[2],
            swarms as f64 / (warm[0] / 1e3),
            swarms as f64 / (warm[1] / 1e3),
            swarms as f64 / (warm[2] / 1e3),
            error[1], error[2],
        );
    }
}

/// Feeds tick `t` of `eps` to `states` (one episode each) and, on a
/// flushed tick, flushes the caches; the states to act on.
fn next_tick<'a>(
    states: &'a mut [SwarmState],
    eps: &[Vec<SwarmTick>],
    t: usize,
    flushed: bool,
    flush: &mut Flush,
) -> Vec<&'a mut SwarmState> {
    for (s, ep) in states.iter_mut().zip(eps) {
        s.observe(&ep[t]).expect("observe");
    }
    if flushed {
        std::hint::black_box(flush.run());
    }
    states.iter_mut().collect()
}

/// The packed path asked for no attention (`act_batch`), for every swarm's,
/// and for the first swarm's only, alternating tick by tick.
fn attention(preset: &str, flush: &mut Flush) {
    let cfg = ModelConfig::preset(preset).expect("preset");
    let p = policy(&cfg);
    let warmup = p.history_needed() + 5;
    let (reps, flushed_reps) = (150, 40);
    for swarms in [1, 16, 64] {
        let eps = episodes(swarms, 4, warmup + reps + flushed_reps);
        let arms: [Option<Vec<bool>>; 3] = [
            None,
            Some(vec![true; swarms]),
            Some((0..swarms).map(|i| i == 0).collect()),
        ];
        let mut states: Vec<Vec<SwarmState>> = arms
            .iter()
            .map(|_| (0..swarms).map(|_| SwarmState::new(&p, 4)).collect())
            .collect();
        let mut figures: Vec<Figures> = arms.iter().map(|_| Figures::default()).collect();
        for t in 0..warmup + reps + flushed_reps {
            for (k, asked) in arms.iter().enumerate() {
                let flushed = t >= warmup + reps;
                let mut refs = next_tick(&mut states[k], &eps, t, flushed, flush);
                let before = ALLOCATIONS.load(Ordering::Relaxed);
                let start = Instant::now();
                match asked {
                    None => {
                        std::hint::black_box(
                            p.act_batch(&mut refs, ActionMode::Deterministic)
                                .expect("act"),
                        );
                    }
                    Some(asked) => {
                        std::hint::black_box(
                            p.act_batch_attending(&mut refs, ActionMode::Deterministic, asked)
                                .expect("act"),
                        );
                    }
                }
                let ms = start.elapsed().as_secs_f64() * 1e3;
                let allocs = (ALLOCATIONS.load(Ordering::Relaxed) - before) as f64;
                if t >= warmup {
                    figures[k].record(flushed, ms, allocs);
                }
            }
        }
        let warm: Vec<f64> = figures.iter_mut().map(|f| median(&mut f.warm)).collect();
        let flushed: Vec<f64> = figures.iter_mut().map(|f| median(&mut f.flushed)).collect();
        let allocs: Vec<f64> = figures
            .iter_mut()
            .map(|f| median(&mut f.allocations))
            .collect();
        println!(
            "| {preset} | {swarms} | {:.3} / {:.3} / {:.3} | {:+.3} / {:+.3} | {:.3} / {:.3} / {:.3} | {:.0} / {:.0} / {:.0} |",
            warm[0], warm[1], warm[2],
            warm[1] - warm[0], warm[2] - warm[0],
            flushed[0], flushed[1], flushed[2],
            allocs[0], allocs[1], allocs[2],
        );
    }
}

/// Times one `act_batch` of `states` on `p`, in ms, and counts its allocations.
fn tick(p: &Policy, states: &mut [SwarmState]) -> (f64, f64) {
    let mut refs: Vec<&mut SwarmState> = states.iter_mut().collect();
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let start = Instant::now();
    p.act_batch(&mut refs, ActionMode::Deterministic)
        .expect("act");
    let ms = start.elapsed().as_secs_f64() * 1e3;
    (ms, (ALLOCATIONS.load(Ordering::Relaxed) - before) as f64)
}

fn streaming(preset: &str, flush: &mut Flush, sessions: &mut Vec<(String, usize)>) {
    let cfg = ModelConfig::preset(preset).expect("preset");
    let packed = policy(&cfg);
    let candle = packed.clone().unpacked();
    let warmup = packed.history_needed() + 5;
    let reps = 120;
    let flushed_reps = 30;
    for (swarms, escorts) in [(1, 1), (1, 4), (16, 4), (64, 4)] {
        let eps = episodes(swarms, escorts, warmup + reps + flushed_reps);
        let fresh = || -> Vec<SwarmState> {
            (0..swarms)
                .map(|_| SwarmState::new(&packed, escorts))
                .collect()
        };
        let (mut on_packed, mut on_candle) = (fresh(), fresh());
        let mut figures = [Figures::default(), Figures::default()];
        for t in 0..warmup + reps + flushed_reps {
            for states in [&mut on_packed, &mut on_candle] {
                for (s, ep) in states.iter_mut().zip(&eps) {
                    s.observe(&ep[t]).expect("observe");
                }
            }
            for (k, (p, states)) in [(&packed, &mut on_packed), (&candle, &mut on_candle)]
                .into_iter()
                .enumerate()
            {
                let flushed = t >= warmup + reps;
                if flushed {
                    std::hint::black_box(flush.run());
                }
                let (ms, allocs) = tick(p, states);
                if t >= warmup {
                    figures[k].record(flushed, ms, allocs);
                }
            }
        }
        // Cold rebuilds: a new weight instance (a reload) finds every cache stale.
        for _ in 0..3 {
            let reloaded = policy(&cfg);
            let reloaded_candle = reloaded.clone().unpacked();
            for (k, (p, states)) in [
                (&reloaded, &mut on_packed),
                (&reloaded_candle, &mut on_candle),
            ]
            .into_iter()
            .enumerate()
            {
                let (ms, _) = tick(p, &mut states[..1]);
                figures[k].rebuild.push(ms);
            }
        }
        if swarms == 1 && escorts == 4 {
            sessions.push((preset.to_string(), session_bytes(&packed, &eps[0])));
        }
        let [mut fp, mut fc] = figures;
        let (wp, wc) = (median(&mut fp.warm), median(&mut fc.warm));
        let (xp, xc) = (median(&mut fp.flushed), median(&mut fc.flushed));
        let (rp, rc) = (median(&mut fp.rebuild), median(&mut fc.rebuild));
        println!(
            "| {preset} | {} | {swarms} | {wp:.3} / {wc:.3} | **{:.2}x** | {:.3} / {:.3} | {xp:.3} / {xc:.3} | **{:.2}x** | {:.0} / {:.0} | {:.0} / {:.0} | {rp:.1} / {rc:.1} |",
            swarms * escorts,
            wc / wp,
            percentile(&mut fp.warm, 0.9),
            percentile(&mut fc.warm, 0.9),
            xc / xp,
            median(&mut fp.allocations),
            median(&mut fc.allocations),
            swarms as f64 / (wp / 1e3),
            swarms as f64 / (wc / 1e3),
        );
    }
}

fn full_window(preset: &str) {
    let cfg = ModelConfig::preset(preset)
        .expect("preset")
        .with_temporal(TemporalMode::FullWindow);
    let p = policy(&cfg);
    assert!(p.packed().is_none(), "full window acts through candle");
    let (warmup, reps) = (40, 100);
    for (swarms, escorts) in [(1, 4), (16, 4)] {
        let eps = episodes(swarms, escorts, warmup + reps);
        let mut states: Vec<SwarmState> =
            (0..swarms).map(|_| SwarmState::new(&p, escorts)).collect();
        let mut times = Vec::new();
        for t in 0..warmup + reps {
            for (s, ep) in states.iter_mut().zip(&eps) {
                s.observe(&ep[t]).expect("observe");
            }
            let (ms, _) = tick(&p, &mut states);
            if t >= warmup {
                times.push(ms);
            }
        }
        println!(
            "| {preset} | {} | {swarms} | {:.3} | {:.3} |",
            swarms * escorts,
            median(&mut times),
            percentile(&mut times, 0.9)
        );
    }
}

fn main() {
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default (2)".into());
    let only = std::env::var("BENCH_ONLY").ok();
    let presets: Vec<&str> = ["paper", "cpu"]
        .into_iter()
        .filter(|p| only.as_deref().is_none_or(|o| o == *p))
        .collect();
    let section = std::env::var("BENCH_SECTION").ok();
    let run = |name: &str| section.as_deref().is_none_or(|s| s == name);
    println!("candle threads: {threads}; packed path: one thread");
    let mut flush = Flush::new();
    if run("streaming") {
        println!("\nStreaming, packed / candle (ratio = candle time / packed time):\n");
        println!(
            "| preset | escort rows | swarms | warm median ms | ratio | warm p90 ms | caches flushed median ms | ratio | allocations per tick | swarm-ticks/s | cold rebuild of 1 swarm, ms |\n|---|---|---|---|---|---|---|---|---|---|---|"
        );
        let mut sessions = Vec::new();
        for preset in &presets {
            streaming(preset, &mut flush, &mut sessions);
        }
        println!("\nA 4-escort swarm's model state with its history full (heap bytes, counted):\n");
        println!("| preset | KiB |\n|---|---|");
        for (preset, bytes) in sessions {
            println!("| {preset} | {:.0} |", bytes as f64 / 1024.0);
        }
    }
    if run("weights") {
        println!(
            "\nThe packed path with f32 / bf16 / int8 weights (`Policy::with_weight_precision`), alternating tick by tick (speed-up = f32 time / its time; action error = largest |thrust or rudder - f32's| over every tick):\n"
        );
        println!(
            "| preset | swarms of 4 | weights MB | warm median ms | speed-up bf16 / int8 | caches flushed median ms | speed-up bf16 / int8 | swarm-ticks/s (warm) | action error bf16 / int8 |\n|---|---|---|---|---|---|---|---|---|"
        );
        for preset in &presets {
            weight_precisions(preset, &mut flush);
        }
    }
    if run("cache") {
        println!(
            "\nThe packed path with an f32 cache / an f16 cache (`Policy::with_cache_precision`), alternating tick by tick:\n"
        );
        println!(
            "| preset | swarms of 4 | warm median ms | caches flushed median ms | session KiB (history full) |\n|---|---|---|---|---|"
        );
        for preset in &presets {
            cache_precisions(preset, &mut flush);
        }
    }
    if run("attention") {
        println!(
            "\nThe packed path asked for no attention / for every swarm's / for the first swarm's only (`Policy::act_batch_attending`), alternating tick by tick:\n"
        );
        println!(
            "| preset | swarms of 4 | warm median ms | added ms, every / one | caches flushed median ms | allocations per tick |\n|---|---|---|---|---|---|"
        );
        for preset in &presets {
            attention(preset, &mut flush);
        }
    }
    if run("full-window") {
        println!("\nFull window (the paper's recompute; candle):\n");
        println!("| preset | escort rows | swarms | median ms | p90 ms |\n|---|---|---|---|---|");
        for preset in &presets {
            full_window(preset);
        }
    }
}
