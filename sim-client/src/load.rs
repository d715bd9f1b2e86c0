//! `sim-client load`: S concurrent swarms, each stepping its own simulated
//! world and calling `Act` at the control rate (or flat out), against a
//! running service. End-to-end latency goes into an HdrHistogram; at a fixed
//! rate it is corrected for coordinated omission (`record_correct` with the
//! tick interval: a call that stalls past the next tick also accounts for the
//! ticks it kept from being sent, and the swarm then skips them rather than
//! bursting to catch up). Reported: p50/p90/p99/p99.9/max, deadline misses,
//! errors by status code, modes, model versions.
//!
//! With the environment variable `SIM_CLIENT_LOAD_SAMPLES=FILE`, every call
//! is also written to FILE as CSV (`start_unix_us,latency_us,outcome`, the
//! outcome a mode label or `error:<code>`), so latency can be lined up with
//! events on the server such as hot reloads (`tests/benches/reload/`).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use domain::Action;
use hdrhistogram::Histogram;
use serde::Serialize;
use sim::{Env, Scenario};

use crate::client::PolicyClient;
use crate::setup;
use sim::Opponent;
use wire::convert;

/// What a load test runs.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// The scenario of every swarm's world.
    pub scenario: Scenario,
    /// Opponent of every swarm's world.
    pub opponent: Opponent,
    /// Concurrent swarms.
    pub swarms: usize,
    /// Ticks per second per swarm; 0: flat out (next call as soon as the last answered).
    pub rate_hz: f64,
    /// How long to run.
    pub duration: Duration,
    /// Per-call deadline (sent as the gRPC timeout) and the miss threshold.
    pub deadline: Duration,
    /// Base seed of the worlds.
    pub seed: u64,
}

/// Latency percentiles, milliseconds.
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    /// Samples (for the corrected histogram: including synthesized ones).
    pub count: u64,
    /// Median.
    pub p50_ms: f64,
    /// 90th.
    pub p90_ms: f64,
    /// 99th.
    pub p99_ms: f64,
    /// 99.9th.
    pub p999_ms: f64,
    /// Maximum.
    pub max_ms: f64,
    /// Mean.
    pub mean_ms: f64,
}

impl Percentiles {
    /// From a histogram of microseconds.
    pub fn of(h: &Histogram<u64>) -> Percentiles {
        let ms = |us: u64| us as f64 / 1000.0;
        Percentiles {
            count: h.len(),
            p50_ms: ms(h.value_at_quantile(0.5)),
            p90_ms: ms(h.value_at_quantile(0.9)),
            p99_ms: ms(h.value_at_quantile(0.99)),
            p999_ms: ms(h.value_at_quantile(0.999)),
            max_ms: ms(h.max()),
            mean_ms: h.mean() / 1000.0,
        }
    }
}

/// The result of a load test (also its JSON form).
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    /// Scenario name.
    pub scenario: String,
    /// SHA-256 of the scenario's file (with its GeoJSON), hex.
    pub scenario_sha256: String,
    /// Concurrent swarms.
    pub swarms: usize,
    /// Target rate per swarm (0: flat out).
    pub rate_hz: f64,
    /// Run time, s.
    pub duration_s: f64,
    /// Deadline, ms.
    pub deadline_ms: f64,
    /// Calls sent.
    pub calls: u64,
    /// Calls answered.
    pub answered: u64,
    /// Achieved answered calls per second, all swarms.
    pub calls_per_s: f64,
    /// Answered calls slower than the deadline (measured).
    pub deadline_misses: u64,
    /// Ticks over the deadline in the corrected histogram (measured plus the
    /// ticks a stalled call held back); at a fixed rate, the share a fleet would feel.
    pub deadline_misses_corrected: u64,
    /// Share of calls that failed or missed the deadline.
    pub miss_or_error_rate: f64,
    /// Failed calls per status code.
    pub errors: BTreeMap<String, u64>,
    /// Answers per mode.
    pub modes: BTreeMap<String, u64>,
    /// Answers per model version.
    pub model_versions: BTreeMap<String, u64>,
    /// Episodes begun during the run, by the version that answered their
    /// first tick.
    pub episodes_by_version: BTreeMap<String, u64>,
    /// Episodes answered by more than one version (the service pins each
    /// episode to one; nonzero only past its `version_drain_s`).
    pub episodes_with_two_versions: u64,
    /// Answers per mode, per model version.
    pub modes_by_version: BTreeMap<String, BTreeMap<String, u64>>,
    /// Swarms each model version answered at least once.
    pub swarms_by_version: BTreeMap<String, u64>,
    /// End-to-end latency, corrected for coordinated omission (equal to `latency_raw` when flat out).
    pub latency: Percentiles,
    /// End-to-end latency as measured.
    pub latency_raw: Percentiles,
    /// Server-side compute time reported in the answers.
    pub server_compute: Percentiles,
    /// Episodes the swarms finished during the run.
    pub episodes_finished: u64,
    /// How the model's answers spread over the swarms.
    pub model_share: ModelShare,
    /// Wall-clock time, s.
    pub wall_s: f64,
}

/// The histograms behind a report (for plotting).
pub struct LoadHistograms {
    /// Corrected end-to-end latency, µs.
    pub corrected: Histogram<u64>,
    /// Measured end-to-end latency, µs.
    pub raw: Histogram<u64>,
    /// Server compute, µs.
    pub server: Histogram<u64>,
}

fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 120_000_000, 3).expect("valid histogram bounds")
}

/// How the model's answers (any mode but `FALLBACK`) spread over the
/// swarms: under overload a service that sheds by swarm gives some swarms
/// every answer and others none, one that sheds by tick flips every
/// swarm between the two.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ModelShare {
    /// Swarms answered by the model on at least 99% of their ticks.
    pub swarms_all: usize,
    /// Swarms answered by the model on at most 1% of their ticks.
    pub swarms_none: usize,
    /// The rest.
    pub swarms_mixed: usize,
    /// Changes between a model answer and `FALLBACK` from one tick to the
    /// next, per swarm: the median.
    pub flips_median: u64,
    /// ... and the most.
    pub flips_max: u64,
}

impl ModelShare {
    fn of(per_swarm: &[(u64, u64, u64)]) -> Self {
        let mut flips: Vec<u64> = per_swarm.iter().map(|s| s.2).collect();
        flips.sort_unstable();
        let share = |&(model, answered, _): &(u64, u64, u64)| model as f64 / answered.max(1) as f64;
        let all = per_swarm.iter().filter(|s| share(s) >= 0.99).count();
        let none = per_swarm.iter().filter(|s| share(s) <= 0.01).count();
        Self {
            swarms_all: all,
            swarms_none: none,
            swarms_mixed: per_swarm.len() - all - none,
            flips_median: flips.get(flips.len() / 2).copied().unwrap_or(0),
            flips_max: flips.last().copied().unwrap_or(0),
        }
    }
}

/// One call, for the samples file.
struct Sample {
    start_unix_us: u64,
    latency_us: u64,
    outcome: String,
}

fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

struct SwarmResult {
    samples: Vec<Sample>,
    h: LoadHistograms,
    calls: u64,
    answered: u64,
    misses: u64,
    errors: BTreeMap<String, u64>,
    modes: BTreeMap<String, u64>,
    versions: BTreeMap<String, u64>,
    episodes: u64,
    episodes_by_version: BTreeMap<String, u64>,
    mixed: u64,
    modes_by_version: BTreeMap<String, BTreeMap<String, u64>>,
    /// Answers by the model (not `FALLBACK`), and changes between a model
    /// answer and `FALLBACK` from one answer to the next.
    model: u64,
    flips: u64,
}

async fn swarm(
    i: usize,
    cfg: LoadConfig,
    mut client: PolicyClient,
    run_id: String,
    start: Instant,
) -> anyhow::Result<SwarmResult> {
    let swarm_id = format!("load-{run_id}-{i}");
    let mut scenario = cfg.scenario.against(&cfg.opponent);
    scenario.swarm_id.clone_from(&swarm_id);
    let mut k = 0u64;
    let seed_of = |k: u64| sim::episode_seed(cfg.seed, (i as u64) << 32 | k);
    let mut env = Env::new(scenario, seed_of(k))?;
    let mut episode_id = format!("load-{i}-{k}");
    let n = env.config().num_escorts;
    let end = start + cfg.duration;
    let interval = (cfg.rate_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / cfg.rate_hz));
    let interval_us = interval.map(|d| d.as_micros().max(1) as u64);
    // Spread the swarms' first ticks over one interval.
    let mut next =
        start + interval.map_or(Duration::ZERO, |d| d.mul_f64(i as f64 / cfg.swarms as f64));
    let keep_samples = std::env::var_os("SIM_CLIENT_LOAD_SAMPLES").is_some();
    let mut r = SwarmResult {
        samples: Vec::new(),
        h: LoadHistograms {
            corrected: hist(),
            raw: hist(),
            server: hist(),
        },
        calls: 0,
        answered: 0,
        misses: 0,
        errors: BTreeMap::new(),
        modes: BTreeMap::new(),
        versions: BTreeMap::new(),
        episodes: 0,
        episodes_by_version: BTreeMap::new(),
        mixed: 0,
        modes_by_version: BTreeMap::new(),
        model: 0,
        flips: 0,
    };
    let mut last_by_model: Option<bool> = None;
    // The version of this episode's first answer, and whether another one
    // answered it since.
    let mut episode_version: Option<String> = None;
    let mut episode_mixed = false;
    let cap = r.h.raw.high();
    loop {
        if interval.is_some() {
            tokio::time::sleep_until(next.into()).await;
        }
        if Instant::now() >= end {
            break;
        }
        let req = convert::act_request(env.observation(), &swarm_id, &episode_id);
        let t0 = Instant::now();
        let sent_unix_us = if keep_samples { unix_us() } else { 0 };
        let answer = client.act(req).await;
        let lat = t0.elapsed();
        r.calls += 1;
        if keep_samples {
            r.samples.push(Sample {
                start_unix_us: sent_unix_us,
                latency_us: lat.as_micros() as u64,
                outcome: match &answer {
                    Ok(resp) => convert::mode_label(resp.mode),
                    Err(status) => format!("error:{:?}", status.code()),
                },
            });
        }
        let us = (lat.as_micros() as u64).clamp(1, cap);
        let actions = match answer {
            Ok(resp) => {
                r.answered += 1;
                r.h.raw.saturating_record(us);
                match interval_us {
                    Some(iv) => r.h.corrected.record_correct(us, iv)?,
                    None => r.h.corrected.saturating_record(us),
                }
                r.h.server
                    .saturating_record(u64::from(resp.server_compute_us).max(1));
                if lat > cfg.deadline {
                    r.misses += 1;
                }
                *r.modes.entry(convert::mode_label(resp.mode)).or_default() += 1;
                let by_model = resp.mode != proto::policy::v1::SwarmMode::Fallback as i32;
                r.model += u64::from(by_model);
                if last_by_model.is_some_and(|last| last != by_model) {
                    r.flips += 1;
                }
                last_by_model = Some(by_model);
                *r.versions.entry(resp.model_version.clone()).or_default() += 1;
                *r.modes_by_version
                    .entry(resp.model_version.clone())
                    .or_default()
                    .entry(convert::mode_label(resp.mode))
                    .or_default() += 1;
                match &episode_version {
                    None => {
                        *r.episodes_by_version
                            .entry(resp.model_version.clone())
                            .or_default() += 1;
                        episode_version = Some(resp.model_version.clone());
                    }
                    Some(v) if *v != resp.model_version && !episode_mixed => {
                        episode_mixed = true;
                        r.mixed += 1;
                    }
                    Some(_) => {}
                }
                convert::actions_from_response(&resp, env.observation()).unwrap_or_else(|e| {
                    *r.errors.entry(format!("BadResponse: {e}")).or_default() += 1;
                    vec![Action::default(); n]
                })
            }
            Err(status) => {
                tracing::debug!(swarm = %swarm_id, code = ?status.code(), message = status.message(), "Act failed");
                *r.errors.entry(format!("{:?}", status.code())).or_default() += 1;
                vec![Action::default(); n]
            }
        };
        if env.step(&actions).done {
            let outcome = crate::convert::end_outcome(env.summary().outcome);
            let _ = client.end_episode(&swarm_id, &episode_id, outcome).await;
            r.episodes += 1;
            k += 1;
            env.reset(seed_of(k));
            episode_id = format!("load-{i}-{k}");
            episode_version = None;
            episode_mixed = false;
        }
        if let Some(iv) = interval {
            // The next tick slot still ahead: missed slots are skipped (the
            // corrected histogram has accounted for them).
            let now = Instant::now();
            next += iv;
            while next <= now {
                next += iv;
            }
        }
    }
    let _ = client
        .end_episode(
            &swarm_id,
            &episode_id,
            proto::policy::v1::EpisodeOutcome::Unspecified,
        )
        .await;
    Ok(r)
}

/// Runs the load test over `clients` (swarm `i` uses `clients[i % len]`).
pub async fn run(
    cfg: &LoadConfig,
    clients: &[PolicyClient],
) -> anyhow::Result<(LoadReport, LoadHistograms)> {
    anyhow::ensure!(cfg.swarms > 0, "--swarms must be positive");
    anyhow::ensure!(!clients.is_empty(), "no client");
    anyhow::ensure!(
        cfg.rate_hz >= 0.0 && cfg.rate_hz.is_finite(),
        "--rate-hz must be >= 0"
    );
    let run_id = setup::run_id();
    let start = Instant::now() + Duration::from_millis(50);
    let mut tasks = Vec::with_capacity(cfg.swarms);
    for i in 0..cfg.swarms {
        tasks.push(tokio::spawn(swarm(
            i,
            cfg.clone(),
            clients[i % clients.len()].clone(),
            run_id.clone(),
            start,
        )));
    }
    let mut total = LoadHistograms {
        corrected: hist(),
        raw: hist(),
        server: hist(),
    };
    let (mut calls, mut answered, mut misses, mut episodes) = (0, 0, 0, 0);
    let mut errors = BTreeMap::new();
    let mut modes = BTreeMap::new();
    let mut versions = BTreeMap::new();
    let mut episodes_by_version = BTreeMap::new();
    let mut mixed = 0;
    let mut modes_by_version: BTreeMap<String, BTreeMap<String, u64>> = BTreeMap::new();
    let mut swarms_by_version = BTreeMap::new();
    let samples_path = std::env::var_os("SIM_CLIENT_LOAD_SAMPLES");
    let mut samples = Vec::new();
    let mut per_swarm = Vec::with_capacity(cfg.swarms);
    for t in tasks {
        let mut r = t.await??;
        per_swarm.push((r.model, r.answered, r.flips));
        samples.append(&mut r.samples);
        total.corrected.add(&r.h.corrected)?;
        total.raw.add(&r.h.raw)?;
        total.server.add(&r.h.server)?;
        calls += r.calls;
        answered += r.answered;
        misses += r.misses;
        episodes += r.episodes;
        for (k, v) in r.errors {
            *errors.entry(k).or_insert(0) += v;
        }
        for (k, v) in r.modes {
            *modes.entry(k).or_insert(0) += v;
        }
        for (k, v) in r.versions {
            *versions.entry(k).or_insert(0) += v;
        }
        for (k, v) in r.episodes_by_version {
            *episodes_by_version.entry(k).or_insert(0) += v;
        }
        mixed += r.mixed;
        for (v, modes) in r.modes_by_version {
            *swarms_by_version.entry(v.clone()).or_insert(0) += 1;
            let into = modes_by_version.entry(v).or_default();
            for (m, n) in modes {
                *into.entry(m).or_insert(0) += n;
            }
        }
    }
    let wall = start.elapsed().as_secs_f64();
    if let Some(path) = samples_path {
        write_samples(std::path::Path::new(&path), &mut samples)?;
    }
    let deadline_us = cfg.deadline.as_micros() as u64;
    let corrected_misses = total.corrected.len() - total.corrected.count_between(0, deadline_us);
    let failed: u64 = errors.values().sum();
    let report = LoadReport {
        scenario: cfg.scenario.name().to_string(),
        scenario_sha256: cfg.scenario.sha256.clone(),
        swarms: cfg.swarms,
        rate_hz: cfg.rate_hz,
        duration_s: cfg.duration.as_secs_f64(),
        deadline_ms: cfg.deadline.as_secs_f64() * 1000.0,
        calls,
        answered,
        calls_per_s: answered as f64 / cfg.duration.as_secs_f64().max(1e-9),
        deadline_misses: misses,
        deadline_misses_corrected: corrected_misses,
        miss_or_error_rate: (misses + failed) as f64 / calls.max(1) as f64,
        errors,
        modes,
        model_versions: versions,
        episodes_by_version,
        episodes_with_two_versions: mixed,
        modes_by_version,
        swarms_by_version,
        latency: Percentiles::of(&total.corrected),
        latency_raw: Percentiles::of(&total.raw),
        server_compute: Percentiles::of(&total.server),
        episodes_finished: episodes,
        model_share: ModelShare::of(&per_swarm),
        wall_s: wall,
    };
    Ok((report, total))
}

fn write_samples(path: &std::path::Path, samples: &mut [Sample]) -> anyhow::Result<()> {
    use anyhow::Context;
    use std::io::Write;
    samples.sort_by_key(|s| s.start_unix_us);
    let f =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut w = std::io::BufWriter::new(f);
    writeln!(w, "start_unix_us,latency_us,outcome")?;
    for s in samples.iter() {
        writeln!(w, "{},{},{}", s.start_unix_us, s.latency_us, s.outcome)?;
    }
    w.flush()
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The report as text.
pub fn render(r: &LoadReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let rate = if r.rate_hz > 0.0 {
        format!("{} Hz each", r.rate_hz)
    } else {
        "flat out".to_string()
    };
    let _ = writeln!(
        s,
        "# load: {} swarms ({} scenario), {rate}, {:.0} s; deadline {:.0} ms",
        r.swarms, r.scenario, r.duration_s, r.deadline_ms
    );
    let _ = writeln!(
        s,
        "calls {} answered {} ({:.0}/s), episodes finished {}",
        r.calls, r.answered, r.calls_per_s, r.episodes_finished
    );
    let _ = writeln!(
        s,
        "\n| latency, ms | p50 | p90 | p99 | p99.9 | max | mean | n |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for (name, p) in [
        ("end to end, CO-corrected", &r.latency),
        ("end to end, measured", &r.latency_raw),
        ("server compute", &r.server_compute),
    ] {
        let _ = writeln!(
            s,
            "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} |",
            p.p50_ms, p.p90_ms, p.p99_ms, p.p999_ms, p.max_ms, p.mean_ms, p.count
        );
    }
    let _ = writeln!(
        s,
        "\ndeadline misses: {} measured, {} corrected; misses + errors: {:.4}% of calls",
        r.deadline_misses,
        r.deadline_misses_corrected,
        100.0 * r.miss_or_error_rate
    );
    let fmt = |m: &BTreeMap<String, u64>| {
        if m.is_empty() {
            "none".to_string()
        } else {
            m.iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    let _ = writeln!(s, "errors: {}", fmt(&r.errors));
    let _ = writeln!(s, "modes: {}", fmt(&r.modes));
    let m = &r.model_share;
    let _ = writeln!(
        s,
        "swarms by model share: {} all (>= 99% of ticks), {} none (<= 1%), {} mixed; model/FALLBACK flips per swarm: median {}, max {}",
        m.swarms_all, m.swarms_none, m.swarms_mixed, m.flips_median, m.flips_max
    );
    let _ = writeln!(s, "model versions: {}", fmt(&r.model_versions));
    let _ = writeln!(
        s,
        "episodes begun, by version: {}; episodes answered by two versions: {}",
        fmt(&r.episodes_by_version),
        r.episodes_with_two_versions
    );
    for (v, modes) in &r.modes_by_version {
        let _ = writeln!(
            s,
            "version {v}: {} swarms; modes {}",
            r.swarms_by_version.get(v).copied().unwrap_or(0),
            fmt(modes)
        );
    }
    s
}
