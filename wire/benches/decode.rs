//! The wire's part of every `Act` call: a request decoded from bytes by
//! prost (the peer: work the service cannot avoid), then validated into a
//! `SwarmTick` by `wire::convert::tick_from_request`, and the answer
//! encoded by `wire::convert::response`. Requests are real simulator
//! observations (4v3 and 6v5, many ticks of one episode each). Prints a
//! table of medians over rounds, in microseconds per call.
//!
//! `cargo bench -p wire --bench decode`

use std::hint::black_box;
use std::time::Instant;

use domain::{Action, SwarmMode};
use prost::Message;
use proto::policy::v1 as pb;
use wire::convert::{request_from_tick, response, tick_from_request};
use wire::Limits;

// The allocator the service binary uses.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `ticks` observations of one episode of `preset`, as encoded requests.
fn requests(preset: sim::Preset, ticks: usize) -> Vec<Vec<u8>> {
    let cfg = preset.config();
    let escorts = cfg.num_escorts;
    let mut env = sim::Env::new(cfg, 7).expect("scenario");
    let mut ctrl = sim::Baseline::Scripted.build(env.config(), 7);
    (0..ticks)
        .map(|_| {
            let mut req = request_from_tick(env.observation());
            req.swarm_id = "bench".into();
            req.episode_id = "e".into();
            let actions = ctrl.act(env.observation());
            assert_eq!(actions.len(), escorts);
            if env.step(&actions).done {
                env.reset(8);
            }
            req.encode_to_vec()
        })
        .collect()
}

/// Median over `rounds` of the mean time per item of `f` over `items`, µs.
fn median_us<T>(items: &[T], rounds: usize, mut f: impl FnMut(&T)) -> f64 {
    let mut per: Vec<f64> = (0..rounds)
        .map(|_| {
            let t0 = Instant::now();
            for it in items {
                f(it);
            }
            t0.elapsed().as_secs_f64() * 1e6 / items.len() as f64
        })
        .collect();
    per.sort_by(f64::total_cmp);
    per[rounds / 2]
}

fn main() {
    let limits = Limits::default();
    let rounds = 15;
    println!("| scenario | tracks per escort (mean) | prost decode, µs | tick_from_request, µs | response encode, µs |");
    println!("|---|---|---|---|---|");
    for (name, preset) in [("4v3", sim::Preset::V4v3), ("6v5", sim::Preset::V6v5)] {
        let bytes = requests(preset, 600);
        let reqs: Vec<pb::ActRequest> = bytes
            .iter()
            .map(|b| pb::ActRequest::decode(b.as_slice()).expect("decodes"))
            .collect();
        let ticks: Vec<_> = reqs
            .iter()
            .map(|r| tick_from_request(r, &limits).expect("valid"))
            .collect();
        let tracks: f64 = ticks
            .iter()
            .flat_map(|t| t.escorts.iter())
            .map(|e| {
                (e.radar_tracks.len() + e.optical_detections.len() + e.friendlies.len()) as f64
            })
            .sum::<f64>()
            / ticks.iter().map(|t| t.escorts.len()).sum::<usize>() as f64;
        let decode = median_us(&bytes, rounds, |b| {
            black_box(pb::ActRequest::decode(b.as_slice()).unwrap());
        });
        let validate = median_us(&reqs, rounds, |r| {
            black_box(tick_from_request(r, &limits).unwrap());
        });
        let actions = vec![Action::default(); ticks[0].escorts.len()];
        let encode = median_us(&ticks, rounds, |t| {
            black_box(response(t, &actions, SwarmMode::Normal, "v1", 10, 16).encode_to_vec());
        });
        println!("| {name} | {tracks:.1} | {decode:.2} | {validate:.2} | {encode:.2} |");
    }
    println!(
        "\n{} rounds of 600 calls each; median of the rounds' means; one thread; \
         `nproc` = {}",
        rounds,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
}
