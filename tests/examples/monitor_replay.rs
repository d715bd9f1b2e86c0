//! How often would the HVU-damage safety monitor take over from the best
//! scripted escort? The scripted escort with its default and tuned doctrines
//! plays fixed-seed 4v3 episodes (the evaluation tables' seeds 2026 unless
//! told otherwise, every opponent) while the service's own monitor (`service::monitor::Monitor`)
//! watches every tick's reported HVU damage at each engage threshold, and
//! the table gives the share of ticks it would spend engaged.
//!
//! For `scripted-tuned` this is exactly the override share the service would
//! report serving it: the monitor's forced posture is the same tuned doctrine
//! (`[defense] posture = "doctrine"`), so a takeover changes no action and no
//! trajectory. For the default doctrine a takeover would change the episode
//! from the first engagement on, so its row counts the monitor observing,
//! not acting.
//!
//! `cargo run --release -p tests --example monitor_replay -- [episodes per opponent] [seed]`
//! (seed 2026 by default; `sim-client eval`'s default is 1)

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use domain::{Action, SwarmTick};
use service::monitor::{Monitor, MonitorConfig};
use sim::Opponent;
use sim::{Baseline, EscortController, MetricsSummary, Preset};

/// Ticks seen and ticks with the monitor engaged, over all episodes.
#[derive(Default)]
struct Counts {
    ticks: AtomicU64,
    engaged: AtomicU64,
}

/// A controller under the monitor's eye: it acts as `inner` and feeds every
/// tick's damage to `monitor`.
struct Watched {
    inner: Box<dyn EscortController + Send>,
    monitor: Monitor,
    counts: Arc<Counts>,
}

impl EscortController for Watched {
    fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
        self.monitor
            .observe(obs.sim_time, f64::from(obs.hvu.damage));
        self.counts.ticks.fetch_add(1, Ordering::Relaxed);
        if self.monitor.engaged() {
            self.counts.engaged.fetch_add(1, Ordering::Relaxed);
        }
        self.inner.act_into(obs, out);
    }
}

fn main() -> anyhow::Result<()> {
    let episodes: u64 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(1000);
    let seed: u64 = std::env::args()
        .nth(2)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(2026);
    let opponents = Opponent::parse_list("all")?;
    println!("| controller | engage_rate, points/s | win % [95% CI] | HVU damage | ticks with the monitor engaged | episodes |");
    println!("|---|---|---|---|---|---|");
    for (name, baseline) in [
        ("scripted-tuned", Baseline::ScriptedTuned),
        ("scripted", Baseline::Scripted),
    ] {
        for engage_rate in [1.5, 3.0, 4.5] {
            let cfg = MonitorConfig {
                engage_rate,
                ..MonitorConfig::default()
            };
            let counts = Arc::new(Counts::default());
            let mut all = Vec::new();
            for o in &opponents {
                let scenario = o.scenario(Preset::V4v3);
                let (_, eps) = sim::evaluate(&scenario, episodes, seed, |episode| {
                    Box::new(Watched {
                        inner: baseline.build(&scenario, episode),
                        monitor: Monitor::new(&cfg),
                        counts: counts.clone(),
                    })
                })?;
                all.extend(eps);
            }
            let m = MetricsSummary::from_episodes(&all);
            let (w, d) = (m.win_rate, m.avg_hvu_damage);
            let ticks = counts.ticks.load(Ordering::Relaxed);
            let engaged = counts.engaged.load(Ordering::Relaxed);
            println!(
                "| {name} | {engage_rate} | {:.1} [{:.1}, {:.1}] | {:.1} | {:.1}% ({engaged} of {ticks}) | {} |",
                100.0 * w.value,
                100.0 * w.lo,
                100.0 * w.hi,
                d.value,
                100.0 * engaged as f64 / ticks.max(1) as f64,
                m.episodes
            );
        }
    }
    Ok(())
}
