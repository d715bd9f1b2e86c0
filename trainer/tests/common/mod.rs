//! Helpers shared by the trainer's integration tests.

use std::path::Path;

use sim::Baseline;
use sim_client::record::McapRecorder;
use sim_client::runner::{run_episode, ControllerKind, Driver};

/// Records `episodes` scripted 4v3 episodes of at most `ticks` ticks into
/// the MCAP file `path` (seeds `seed..`, episode ids `{label}-{seed}-{k}`),
/// as `sim-client record` writes them.
pub async fn record(path: &Path, episodes: u64, ticks: u64, seed: u64, label: &str) {
    let mut rec = McapRecorder::create(path).unwrap();
    let cfg = sim::Preset::V4v3.config();
    let mut env = sim::Env::new(cfg.clone(), seed).unwrap();
    for k in 0..episodes {
        env.reset(seed + k);
        let info = sim_client::convert::EpisodeInfo {
            index: k,
            seed: seed + k,
            swarm_id: label.into(),
            episode_id: format!("{label}-{seed}-{k}"),
            opponent: "random-rule".into(),
            controller: "scripted".into(),
        };
        let mut driver =
            Driver::new(ControllerKind::Baseline(Baseline::Scripted), &cfg, k, None).unwrap();
        run_episode(&mut env, &mut driver, info, Some(ticks), &mut rec)
            .await
            .unwrap();
    }
    rec.finish().unwrap();
}
