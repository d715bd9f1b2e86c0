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
//! `SETTINGS="1.5 4.5/1500/300" cargo run --release -p tests --example monitor_replay -- [episodes per opponent] [seed] [NAME=DOCTRINE_FILE...]`
//! (seed 2026 by default; `sim-client eval`'s default is 1). Each
//! `NAME=DOCTRINE_FILE` (a `trainer tune-doctrine` output) adds the
//! scripted escort with that doctrine as a row, observed like the default
//! doctrine's.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use domain::tactics::Doctrine;
use domain::{Action, SwarmTick};
use service::monitor::{Monitor, MonitorConfig};
use sim::Opponent;
use sim::{EscortController, MetricsSummary, Preset, ScriptedEscort};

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
        self.monitor.observe_tick(obs);
        self.counts.ticks.fetch_add(1, Ordering::Relaxed);
        if self.monitor.engaged() {
            self.counts.engaged.fetch_add(1, Ordering::Relaxed);
        }
        self.inner.act_into(obs, out);
    }
}

/// The monitor settings to replay, from `SETTINGS` (space-separated; each
/// `RATE`, the rate trigger alone at that engage rate in points/s, or
/// `RATE/THREAT_RADIUS_M/COVER_RADIUS_M`, with the leading trigger's radii;
/// default `1.5 4.5 4.5/1000/300`, the last the service's default).
fn monitor_settings() -> anyhow::Result<Vec<(String, MonitorConfig)>> {
    let spec = std::env::var("SETTINGS").unwrap_or_else(|_| "1.5 4.5 4.5/1000/300".into());
    spec.split_whitespace()
        .map(|item| {
            let parts: Vec<f64> = item
                .split('/')
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|e| anyhow::anyhow!("bad setting {item:?}: {e}"))?;
            let mut cfg = MonitorConfig {
                engage_rate: parts[0],
                threat_radius_m: 0.0,
                ..MonitorConfig::default()
            };
            match parts[1..] {
                [] => {}
                [threat, cover] => {
                    cfg.threat_radius_m = threat;
                    cfg.cover_radius_m = cover;
                }
                _ => anyhow::bail!("bad setting {item:?}: RATE or RATE/THREAT_M/COVER_M"),
            }
            cfg.validate()?;
            Ok((item.to_string(), cfg))
        })
        .collect()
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
    let mut controllers: Vec<(String, Doctrine)> = vec![
        ("scripted-tuned".into(), Doctrine::tuned()),
        ("scripted".into(), Doctrine::default()),
    ];
    for arg in std::env::args().skip(3) {
        let (name, path) = arg
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("expected NAME=DOCTRINE_FILE, got {arg:?}"))?;
        let file = trainer::doctrine::read(std::path::Path::new(path))?;
        controllers.push((name.into(), file.doctrine));
    }
    let settings = monitor_settings()?;
    let opponents = Opponent::parse_list("all")?;
    println!("| controller | monitor setting | win % [95% CI] | HVU damage | ticks with the monitor engaged | episodes |");
    println!("|---|---|---|---|---|---|");
    for (name, doctrine) in &controllers {
        for setting in &settings {
            let cfg = setting.1.clone();
            let counts = Arc::new(Counts::default());
            let mut all = Vec::new();
            for o in &opponents {
                let scenario = o.scenario(Preset::V4v3);
                let (_, eps) = sim::evaluate(&scenario, episodes, seed, |_| {
                    Box::new(Watched {
                        inner: Box::new(ScriptedEscort::with_doctrine(&scenario, *doctrine)),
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
                "| {name} | {} | {:.1} [{:.1}, {:.1}] | {:.1} | {:.1}% ({engaged} of {ticks}) | {} |",
                setting.0,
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
