//! Logged episodes (MCAP files written by `sim-client record` or by a fleet)
//! into replay episodes. Every observation is validated exactly as the
//! policy service validates an `ActRequest` (`wire::convert`, against the
//! run's `[limits]`), then encoded with the one encoding, the tactical
//! modality drawn under the tasking the fleet sent with the tick (`sim-client
//! record --planner`), as the service drew it. A file that cannot be read is skipped with
//! a warning that says why; a truncated file (its writer died) is read up to
//! its last complete chunk, and an episode cut short is kept without a
//! terminal flag, so learning bootstraps past its last step.

use std::path::{Path, PathBuf};

use domain::Action;
use policy::config::TacticsConfig;
use policy::encoding::TickEncoder;
use proto::sim::v1 as rec;
use wire::log::{self as replay, Decode, Episode};
use wire::Limits;

use crate::replay::{Source, StoredEpisode};

/// What ingesting a directory found.
#[derive(Debug, Default)]
pub struct IngestReport {
    /// Files read (fully or up to a truncation).
    pub files: usize,
    /// Files that ended without a footer and were read up to their last chunk.
    pub truncated_files: usize,
    /// Episodes turned into replay episodes.
    pub episodes: Vec<StoredEpisode>,
    /// Problems, one line each: skipped files and episodes with the reason.
    pub warnings: Vec<String>,
}

/// One recorded episode as a replay episode. Fails with the reason when
/// the episode is unusable (no step, an invalid observation, actions that
/// do not match the escorts). `tactics` is the doctrine of the model the
/// episode will train (its tactical modality); `limits` what a request may
/// hold.
pub fn episode(
    ep: &Episode,
    tactics: &TacticsConfig,
    limits: &Limits,
) -> anyhow::Result<StoredEpisode> {
    let n = ep.steps.len().min(ep.actions.len());
    anyhow::ensure!(n > 0, "no complete step");
    anyhow::ensure!(
        ep.observations.len() > n,
        "{} observations for {n} steps (one more is needed: the state after the last step)",
        ep.observations.len()
    );
    let mut ticks = Vec::with_capacity(n + 1);
    let mut encoder = TickEncoder::new(tactics);
    let mut escorts = None;
    for (t, req) in ep.observations.iter().take(n + 1).enumerate() {
        let tick = wire::convert::tick_from_request(req, limits)
            .map_err(|e| anyhow::anyhow!("observation {t}: {e}"))?;
        // The tactical modality as the service drew it: under the tasking
        // the fleet's planner sent with this tick, if any.
        let tasking = wire::convert::tasking_request(req, &tick, limits)
            .map_err(|e| anyhow::anyhow!("observation {t}: {e}"))?;
        encoder.set_tasking(tasking);
        let e = *escorts.get_or_insert(tick.escorts.len());
        anyhow::ensure!(
            tick.escorts.len() == e,
            "observation {t} has {} escorts, the episode {e}",
            tick.escorts.len()
        );
        ticks.push(encoder.encode(&tick));
    }
    let e = escorts.unwrap_or(0);
    let mut actions = Vec::with_capacity(n * e * 2);
    for (t, resp) in ep.actions.iter().take(n).enumerate() {
        anyhow::ensure!(
            resp.actions.len() == e,
            "answer {t} has {} actions for {e} escorts",
            resp.actions.len()
        );
        for a in &resp.actions {
            let a = Action {
                thrust: a.thrust,
                rudder: a.rudder,
            }
            .clamped();
            actions.extend([a.thrust, a.rudder]);
        }
    }
    let rewards: Vec<f32> = ep.steps.iter().take(n).map(|s| s.reward).collect();
    let last = &ep.steps[n - 1];
    let terminal = last.done && last.outcome != rec::Outcome::Truncated as i32;
    let source = if ep.start.controller == "policy" {
        Source::Policy
    } else {
        Source::Demonstration
    };
    let stored = StoredEpisode {
        ticks,
        actions,
        rewards,
        terminal,
        source,
        escorts: e,
        labels: None,
    };
    stored.validate()?;
    Ok(stored)
}

/// The `.mcap` files directly in `dir`, sorted.
pub fn mcap_files(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap") && p.is_file())
        .collect();
    files.sort();
    Ok(files)
}

/// Ingests one file into `report`, encoded for a model with `tactics`.
pub fn file(path: &Path, tactics: &TacticsConfig, limits: &Limits, report: &mut IngestReport) {
    let recording = match replay::read_file(path, Decode::WithoutScenes) {
        Ok(r) => r,
        Err(e) => {
            report
                .warnings
                .push(format!("skipped {}: {e:#}", path.display()));
            return;
        }
    };
    report.files += 1;
    if recording.truncated {
        report.truncated_files += 1;
        report.warnings.push(format!(
            "{} is truncated (no footer): read up to its last complete chunk",
            path.display()
        ));
    }
    for (i, ep) in recording.episodes.iter().enumerate() {
        match episode(ep, tactics, limits) {
            Ok(s) => report.episodes.push(s),
            Err(e) => report.warnings.push(format!(
                "skipped episode {i} ({}) of {}: {e:#}",
                ep.start.episode_id,
                path.display()
            )),
        }
    }
}

/// Ingests every `.mcap` file in `dir`, encoded for a model with `tactics`.
pub fn directory(
    dir: &Path,
    tactics: &TacticsConfig,
    limits: &Limits,
) -> anyhow::Result<IngestReport> {
    let mut report = IngestReport::default();
    for path in mcap_files(dir)? {
        file(&path, tactics, limits, &mut report);
    }
    Ok(report)
}
