//! What the tables are made of, as types: a variant's training record and
//! its evaluated cells (written by the runner), its run's periodic
//! evaluations (`eval.jsonl`, written by the trainer) and its measured
//! `Act` latency (`latency.json`, written by `tests/benches/tables/run.sh`),
//! read back by [`collect`].

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use sim::MetricsSummary;

use super::{cell_order, Budget, Class, Variant};

/// One evaluated cell, as written to `<variant>/<scenario>-<class>.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CellResult {
    /// The variant.
    pub variant: String,
    /// The scenario's name.
    pub scenario: String,
    /// The class.
    pub class: Class,
    /// The evaluation seed.
    pub seed: u64,
    /// The checkpoint's version (`None` for a scripted escort).
    pub checkpoint: Option<String>,
    /// The pooled metrics over the class's episodes.
    pub metrics: MetricsSummary,
    /// Per opponent of the class (the rule class's five tactics).
    pub per_opponent: BTreeMap<String, MetricsSummary>,
    /// Seconds the evaluation took.
    pub wall_s: f64,
}

/// A trained variant's record, `<variant>/training.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Training {
    /// The budget it was trained under.
    pub budget: Budget,
    /// The final checkpoint's version and weights hash.
    pub version: String,
    /// Its weights' sha256.
    pub weights_sha256: String,
    /// Updates done.
    pub updates: u64,
    /// Environment steps and wall-clock seconds at the last evaluation of
    /// the run (the run's own `eval.jsonl`).
    pub env_steps: u64,
    /// Seconds of training to that point.
    pub wall_s: f64,
    /// Parameters in the checkpoint.
    pub parameters: u64,
    /// Parameters the architecture reads (an ablation's dead weights left out).
    pub live_parameters: u64,
}

/// One periodic evaluation of a run, a line of its `eval.jsonl`.
#[derive(Debug, Clone, Deserialize)]
pub struct Evaluation {
    /// Updates done.
    pub update: u64,
    /// Environment steps taken.
    pub env_steps: u64,
    /// Seconds since this invocation of the run started.
    pub elapsed_s: f64,
    /// The evaluation's metrics (`win_rate.overall`...; none when the run
    /// evaluates no episodes).
    pub metrics: BTreeMap<String, f64>,
}

/// A run's periodic evaluations, in order.
pub(super) fn evaluations(path: &Path) -> anyhow::Result<Vec<Evaluation>> {
    crate::jsonl::read(path, "an evaluation")
}

/// Environment steps and seconds at a run's last periodic evaluation.
pub(super) fn last_evaluation(path: &Path) -> anyhow::Result<(u64, f64)> {
    let last = evaluations(path)?
        .pop()
        .with_context(|| format!("{} is empty", path.display()))?;
    Ok((last.env_steps, last.elapsed_s))
}

/// `Act` latency of a variant's checkpoint through the service
/// (`<variant>/latency.json`). Fields in name order, as `tables.json` has
/// always listed them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Latency {
    /// Calls measured.
    pub calls: u64,
    /// When.
    pub date: String,
    /// Seconds of each round.
    pub duration_s_per_round: u64,
    /// On what.
    pub machine: String,
    /// Answers per mode (`NORMAL`, `FALLBACK`...).
    pub modes: BTreeMap<String, u64>,
    /// Median end-to-end latency, ms (the best round's).
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Each round's figures.
    pub rounds: Vec<LatencyRound>,
    /// Median of the server's own compute, ms.
    pub server_compute_p50_ms: f64,
    /// What was measured, in words.
    pub what: String,
}

/// One round of a latency measurement.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LatencyRound {
    /// Median, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Median of the server's own compute, ms.
    pub server_compute_p50_ms: f64,
}

/// Parameters in a checkpoint's weights, and those its architecture reads.
pub fn parameter_counts(dir: &Path, cfg: &policy::ModelConfig) -> anyhow::Result<(u64, u64)> {
    let bytes = std::fs::read(dir.join("weights.safetensors"))?;
    let tensors = safetensors::SafeTensors::deserialize(&bytes)?;
    let (mut all, mut live) = (0u64, 0u64);
    for (name, view) in tensors.tensors() {
        let n: u64 = view.shape().iter().map(|&d| d as u64).product();
        all += n;
        if !cfg.is_dead_weight(&name) {
            live += n;
        }
    }
    Ok((all, live))
}

pub(super) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let bytes = std::fs::read(path)?;
    serde_json::from_slice(&bytes).with_context(|| format!("cannot parse {}", path.display()))
}

pub(super) fn write_json<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension(format!("{}.tmp", std::process::id()));
    std::fs::write(&tmp, serde_json::to_vec_pretty(value)?)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Everything under `out` the tables are made of.
#[derive(Debug, Default, Serialize)]
pub struct Collected {
    /// Per variant: its training record, if trained.
    pub training: BTreeMap<String, Training>,
    /// Per variant, scenario and class: the evaluated cell.
    pub cells: BTreeMap<String, BTreeMap<String, BTreeMap<String, CellResult>>>,
    /// Per variant: Act latency through the service, if measured
    /// (`<variant>/latency.json`, written by `tests/benches/tables/run.sh`).
    pub latency: BTreeMap<String, Latency>,
}

/// Reads what `out` holds for `variants`.
pub fn collect(out: &Path, variants: &[Variant]) -> anyhow::Result<Collected> {
    let mut c = Collected::default();
    for v in variants {
        let dir = out.join(&v.name);
        if let Ok(t) = read_json::<Training>(&dir.join("training.json")) {
            c.training.insert(v.name.clone(), t);
        }
        let latency = dir.join("latency.json");
        if latency.is_file() {
            c.latency.insert(v.name.clone(), read_json(&latency)?);
        }
        for (preset, class) in cell_order() {
            let path = dir.join(format!("{}-{}.json", preset.name(), class.name()));
            if path.is_file() {
                let cell: CellResult = read_json(&path)?;
                c.cells
                    .entry(v.name.clone())
                    .or_default()
                    .entry(preset.name().into())
                    .or_default()
                    .insert(class.name().into(), cell);
            }
        }
    }
    Ok(c)
}
