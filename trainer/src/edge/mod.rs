//! `trainer edge`: a boat's learner in federated training (issue 29). The
//! boat runs Flower's own SuperNode; its ClientApp
//! (`trainer/federated/picket_fed/client.py`) learns nothing itself: each
//! round it writes the global weights it received to a file, asks this
//! learner over a local Unix socket to do the round ([`RoundRequest`], one
//! JSON line), and sends back the update file's arrays ([`RoundReply`]).
//!
//! A round ([`Boat::round`]): the global weights replace the policy's
//! (every tensor by name, in its shape, finite: weights of another
//! architecture are refused), the episodes logged since the last round are
//! taken in, and the run goes on for `updates` updates of the trainer's own
//! recipe, driven by the one driver (`train::Run::drive`) through
//! [`RoundPlan`]: the preset's start phases (cloning, DAgger rounds where
//! the boat rolls out its own scenario) cut at the round's end and carried
//! over to the next round, then the method's own learning. The update
//! (local minus global, flat in [`codec::Layout`]) goes out encoded as the
//! request's [`codec::Compression`] says, with error feedback; its example
//! count is the boat's replay transitions, FedAvg's weight.
//!
//! What a boat keeps, under `--state DIR`: `run/`, a trainer run whose
//! checkpoint after every round holds the optimizer moments and counters
//! (a restarted boat resumes from it, `--resume` as `trainer train` does);
//! `residual.safetensors`, the error feedback's residual;
//! `global.safetensors`, the last round's global weights (the shore sends a
//! boat that took part in it only a compressed delta on them); `edge.json`, the
//! last round done and its reply, and `last-update.npz`, that reply's
//! arrays, sent again when the same round is asked again (a reply lost
//! with a cut link) rather than learned twice. A round older than the last
//! is refused as stale.
//!
//! A round that fails once it has begun to learn (the update not finite,
//! an episode file that cannot be read, a full disk) is not half kept: the
//! boat is opened again from its state, which holds the last round done
//! (checkpoints of later updates, an aborted round's, are moved to
//! `aborted/`), so the round can be asked again. A round's files are
//! written first and renamed into place after, `edge.json` last.

pub mod codec;
pub mod weights;

use std::collections::{HashMap, HashSet, VecDeque};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixListener;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::learner::actor::Proximal;
use crate::train::{self, Flow, Phase, Plan, Rollouts, Run, RunOptions};
use codec::{Compression, ErrorFeedback, Layout};

/// How a boat's learner runs.
#[derive(Debug, Clone)]
pub struct EdgeOptions {
    /// The run: its configuration (a fresh boat's), seed, rollouts.
    /// `out` and `resume` are set from `state`; `init_from` is the global
    /// checkpoint a fresh boat starts from (its architecture, doctrine and
    /// normalization, which every boat shares).
    pub run: RunOptions,
    /// The boat's state directory.
    pub state: PathBuf,
    /// The boat's logged episodes (`.mcap`), read again before every round
    /// for files that arrived since.
    pub episodes: Option<PathBuf>,
}

/// One round asked of the boat.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RoundRequest {
    /// The federation's round, from 1.
    pub round: u64,
    /// The round's global weights (`.npz`): with no `base_round`, whole
    /// (one `flat` array in the layout, or one array per policy tensor by
    /// name); with one, a delta encoded as updates are
    /// ([`codec::Encoded`]) on the weights of that round, which the boat
    /// must hold.
    pub global: PathBuf,
    /// The round whose weights `global` is a delta on (the shore sends a
    /// boat that took part in the last round only what changed since).
    #[serde(default)]
    pub base_round: Option<u64>,
    /// Where to write the update's arrays (`.npz`).
    pub out: PathBuf,
    /// Local updates to take.
    pub updates: u64,
    /// How to encode the update: `none`, `int8`, `topk:FRACTION`.
    pub compression: String,
    /// FedProx's proximal weight (0: plain FedAvg).
    #[serde(default)]
    pub proximal_mu: f64,
}

/// What the boat answers.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
pub struct RoundReply {
    /// The round done.
    pub round: u64,
    /// FedAvg's weight: transitions in the boat's replay.
    pub examples: u64,
    /// Local updates taken this round.
    pub updates: u64,
    /// The boat's updates over every round.
    pub total_updates: u64,
    /// The encoding, as the request named it.
    pub compression: String,
    /// Entries of the flat update.
    pub entries: usize,
    /// Bytes of the encoded arrays' contents.
    pub payload_bytes: usize,
    /// The round's update's L2 norm (before the residual is added and it
    /// is encoded).
    pub update_norm: f64,
    /// Episodes in the boat's replay.
    pub episodes: u64,
    /// Seconds the round took.
    pub seconds: f64,
    /// The file holding the update's arrays.
    pub update: PathBuf,
}

/// `edge.json`: the last round done.
#[derive(Debug, Clone, Deserialize, Serialize)]
struct EdgeState {
    reply: RoundReply,
}

const EDGE_JSON: &str = "edge.json";
const RESIDUAL: &str = "residual.safetensors";
/// The global weights of the last round done, flat (what a delta applies to).
const GLOBAL: &str = "global.safetensors";
const LAST_UPDATE: &str = "last-update.npz";
/// Where the checkpoints of an aborted round are moved.
const ABORTED: &str = "aborted";

/// A boat's learner: its run and what it carries between rounds.
pub struct Boat {
    /// What the boat was opened with (it is opened again after a failed
    /// round).
    opts: EdgeOptions,
    run: Run,
    state: PathBuf,
    episodes: Option<PathBuf>,
    /// The `.mcap` files already in the replay.
    ingested: HashSet<PathBuf>,
    /// The start phases not done yet (carried over round boundaries).
    start: VecDeque<Phase>,
    layout: Layout,
    feedback: ErrorFeedback,
    last: Option<RoundReply>,
    /// The last round's global weights, flat.
    global: Option<Vec<f32>>,
    /// Why the boat could not be opened again after a failed round: it
    /// refuses every later round (its process should be restarted).
    broken: Option<String>,
}

impl Boat {
    /// Opens the boat at `opts.state`: resumes its run from the newest
    /// checkpoint there, or starts a fresh one from `opts.run.init_from`,
    /// on the logged episodes of `opts.episodes`. Fails, naming the files
    /// and why, when it would have nothing to learn from.
    pub fn open(given: EdgeOptions) -> anyhow::Result<Self> {
        let mut opts = given.clone();
        std::fs::create_dir_all(&opts.state)
            .with_context(|| format!("cannot create {}", opts.state.display()))?;
        let last = match std::fs::read(opts.state.join(EDGE_JSON)) {
            Ok(b) => Some(
                serde_json::from_slice::<EdgeState>(&b)
                    .with_context(|| format!("{} is not a boat's state", EDGE_JSON))?
                    .reply,
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(e).context(EDGE_JSON),
        };
        opts.run.out = opts.state.join("run");
        set_aside_checkpoints_after(
            &opts.run.out,
            last.as_ref().map_or(0, |r| r.total_updates),
            &opts.state.join(ABORTED),
        )?;
        opts.run.resume = train::latest_checkpoint(&opts.run.out)?;
        if opts.run.resume.is_some() {
            opts.run.init_from = None;
        } else {
            anyhow::ensure!(
                opts.run.init_from.is_some(),
                "a fresh boat needs the global checkpoint it starts from (--init)"
            );
        }
        // The shore evaluates the global policy; a boat's checkpoints are
        // its state only. A boat without compute for the simulator learns
        // from its logs alone: no scripted warm start either.
        opts.run.config.schedule.eval_episodes = 0;
        if opts.run.rollouts == Rollouts::LoggedOnly {
            opts.run.config.data.warmup_episodes = 0;
        }
        let (cfg, _) = opts.run.resolve()?;
        let mut ingested = HashSet::new();
        let mut logged = Vec::new();
        let mut skipped = Vec::new();
        if let Some(dir) = &opts.episodes {
            let (eps, files, warnings) = ingest_new(dir, &cfg, &mut ingested)?;
            logged = eps;
            skipped = warnings;
            tracing::info!(files, episodes = logged.len(), dir = %dir.display(), "logged episodes");
        }
        let simulates = opts.run.rollouts == Rollouts::Simulator;
        let warm = cfg.data.warmup_episodes > 0 && simulates;
        if logged.is_empty() && !warm && opts.run.resume.is_none() {
            let dir = opts
                .episodes
                .as_ref()
                .map_or("no --episodes directory".to_string(), |d| {
                    d.display().to_string()
                });
            let why = if skipped.is_empty() {
                "it holds no .mcap episode".to_string()
            } else {
                skipped.join("; ")
            };
            anyhow::bail!(
                "nothing to learn from: {dir}: {why} (and no simulator warm start: \
                 --rollouts simulator with data.warmup_episodes > 0 gives one)"
            );
        }
        let run = Run::start(opts.run, logged, indicatif::ProgressBar::hidden())?;
        let weights = run.policy_weights()?;
        let layout = Layout::of(&weights);
        let feedback = match read_flat(&opts.state.join(RESIDUAL), layout.len())? {
            Some(r) => ErrorFeedback { residual: r },
            None => ErrorFeedback::new(layout.len()),
        };
        let global = read_flat(&opts.state.join(GLOBAL), layout.len())?;
        let start = run.start_phases(false).into();
        Ok(Self {
            opts: given,
            run,
            state: opts.state,
            episodes: opts.episodes,
            ingested,
            start,
            layout,
            feedback,
            last,
            global,
            broken: None,
        })
    }

    /// The round's global weights, flat: read whole, or a delta applied to
    /// the last round's (which must be the one it is on). Nothing is kept
    /// until the round is done.
    fn receive(&self, req: &RoundRequest) -> anyhow::Result<Vec<f32>> {
        let arrays = read_weights(&req.global)?;
        let Some(base) = req.base_round else {
            return match arrays.get("flat") {
                Some(flat) if arrays.len() == 1 => {
                    let flat = flat.to_vec1::<f32>()?;
                    anyhow::ensure!(
                        flat.len() == self.layout.len(),
                        "{} holds {} weights, this policy {}",
                        req.global.display(),
                        flat.len(),
                        self.layout.len()
                    );
                    Ok(flat)
                }
                _ => self.layout.flatten(&arrays),
            };
        };
        let held = self.last_round();
        let global = self.global.as_ref().filter(|_| held == Some(base));
        let Some(global) = global else {
            anyhow::bail!(
                "the round's weights are a delta on round {base}'s, and this boat holds {}: \
                 send it the whole weights",
                held.map_or("none".to_string(), |r| format!("round {r}'s"))
            );
        };
        let delta = codec::Encoded::from_arrays(&arrays)?.decode(&self.layout)?;
        Ok(global.iter().zip(&delta).map(|(g, d)| g + d).collect())
    }

    /// The last round this boat did.
    pub fn last_round(&self) -> Option<u64> {
        self.last.as_ref().map(|r| r.round)
    }

    /// Does round `req` ([`Boat`]'s docs): learn from the global weights,
    /// write the encoded update to `req.out`, keep the state. A round that
    /// fails once learning has begun leaves the boat as its last round
    /// left it.
    pub fn round(&mut self, req: &RoundRequest) -> anyhow::Result<RoundReply> {
        if let Some(why) = &self.broken {
            anyhow::bail!(
                "this boat's state could not be opened again after a failed round ({why}): \
                 restart its learner"
            );
        }
        let compression: Compression = req.compression.parse()?;
        anyhow::ensure!(req.updates > 0, "a round of 0 updates");
        anyhow::ensure!(
            req.proximal_mu.is_finite() && req.proximal_mu >= 0.0,
            "proximal_mu {} is not a weight >= 0",
            req.proximal_mu
        );
        if let Some(last) = &self.last {
            anyhow::ensure!(
                req.round >= last.round,
                "stale round {}: this boat has done round {} already",
                req.round,
                last.round
            );
            if req.round == last.round {
                // The reply was lost: send it again rather than learn twice.
                let mut reply = last.clone();
                copy_file(&self.state.join(LAST_UPDATE), &req.out)?;
                reply.update.clone_from(&req.out);
                tracing::info!(
                    round = req.round,
                    "round asked again: its update sent again"
                );
                return Ok(reply);
            }
        }
        let t0 = Instant::now();
        let global_flat = self
            .receive(req)
            .with_context(|| format!("the global weights {}", req.global.display()))?;
        let global = self.layout.unflatten(&global_flat)?;
        // All or nothing: refused weights leave the policy as it was.
        self.run
            .set_policy_weights(&global)
            .with_context(|| format!("the global weights {}", req.global.display()))?;
        match self.learn(req, compression, global, global_flat, t0) {
            Ok(reply) => Ok(reply),
            Err(e) => {
                let done = self.last_round();
                tracing::warn!(
                    round = req.round,
                    "round failed while learning: opening the boat again at its last round \
                     ({done:?}): {e:#}"
                );
                match Self::open(self.opts.clone()) {
                    Ok(boat) => *self = boat,
                    Err(reopen) => self.broken = Some(format!("{reopen:#}")),
                }
                Err(e)
            }
        }
    }

    /// Whether a failed round left the boat unable to go on (its process
    /// should exit and be restarted).
    pub fn is_broken(&self) -> bool {
        self.broken.is_some()
    }

    /// The part of a round that changes the boat: its episodes, its run's
    /// optimizer and counters, the residual; then its files.
    fn learn(
        &mut self,
        req: &RoundRequest,
        compression: Compression,
        global: HashMap<String, Tensor>,
        global_flat: Vec<f32>,
        t0: Instant,
    ) -> anyhow::Result<RoundReply> {
        self.take_in_new_episodes()?;
        self.run
            .set_proximal((req.proximal_mu > 0.0).then(|| Proximal {
                mu: req.proximal_mu,
                anchor: global,
            }));
        let until = self.run.counters().updates + req.updates;
        let mut plan = RoundPlan {
            start: &mut self.start,
            until,
            checkpointed: false,
        };
        let driven = self.run.drive(&mut plan);
        self.run.set_proximal(None);
        driven?;

        let local = self.layout.flatten(&self.run.policy_weights()?)?;
        let update: Vec<f32> = local.iter().zip(&global_flat).map(|(l, g)| l - g).collect();
        if let Some(i) = update.iter().position(|u| !u.is_finite()) {
            let name = self.layout.name_of(i).unwrap_or("?");
            anyhow::bail!(
                "the round's update is not finite ({name} first): learning diverged from \
                 the global weights {}; nothing is sent",
                req.global.display()
            );
        }
        let encoded = self.feedback.compress(compression, &update, &self.layout)?;
        let update_norm = update
            .iter()
            .map(|u| f64::from(*u) * f64::from(*u))
            .sum::<f64>()
            .sqrt();
        let counters = self.run.counters();
        let reply = RoundReply {
            round: req.round,
            examples: counters.replay_transitions as u64,
            updates: req.updates,
            total_updates: counters.updates,
            compression: compression.to_string(),
            entries: self.layout.len(),
            payload_bytes: encoded.payload_bytes(),
            update_norm,
            episodes: counters.replay_episodes as u64,
            seconds: t0.elapsed().as_secs_f64(),
            update: req.out.clone(),
        };
        // Every file written first, then renamed into place, edge.json last:
        // a failure before the renames leaves the last round's state whole.
        let staged = [
            (
                LAST_UPDATE,
                self.stage(LAST_UPDATE, |p| {
                    Ok(Tensor::write_npz(&encoded.arrays()?, p)?)
                })?,
            ),
            (
                RESIDUAL,
                self.stage(RESIDUAL, |p| write_flat(p, &self.feedback.residual))?,
            ),
            (GLOBAL, self.stage(GLOBAL, |p| write_flat(p, &global_flat))?),
            (
                EDGE_JSON,
                self.stage(EDGE_JSON, |p| {
                    let state = EdgeState {
                        reply: reply.clone(),
                    };
                    Ok(std::fs::write(p, serde_json::to_vec_pretty(&state)?)?)
                })?,
            ),
        ];
        for (name, tmp) in staged {
            std::fs::rename(&tmp, self.state.join(name))
                .with_context(|| format!("cannot rename {} into place", tmp.display()))?;
        }
        self.global = Some(global_flat);
        self.last = Some(reply.clone());
        copy_file(&self.state.join(LAST_UPDATE), &req.out)?;
        tracing::info!(
            round = reply.round,
            updates = reply.total_updates,
            examples = reply.examples,
            payload_bytes = reply.payload_bytes,
            seconds = reply.seconds,
            "round done"
        );
        Ok(reply)
    }

    /// Writes the state file `name` to a temporary beside it with `write`;
    /// returns the temporary's path.
    fn stage(
        &self,
        name: &str,
        write: impl FnOnce(&Path) -> anyhow::Result<()>,
    ) -> anyhow::Result<PathBuf> {
        let tmp = self.state.join(format!(".{name}.tmp"));
        write(&tmp).with_context(|| format!("cannot write {}", tmp.display()))?;
        Ok(tmp)
    }

    /// Adds the episodes logged since the last look to the replay.
    fn take_in_new_episodes(&mut self) -> anyhow::Result<()> {
        let Some(dir) = self.episodes.clone() else {
            return Ok(());
        };
        let (eps, files, warnings) = ingest_new(&dir, self.run.config(), &mut self.ingested)?;
        for w in warnings {
            tracing::warn!("{w}");
        }
        if !eps.is_empty() {
            let n = self.run.add_logged(eps)?;
            tracing::info!(files, episodes = n, "new logged episodes in the replay");
        }
        Ok(())
    }

    /// Answers rounds on the Unix socket `path` (one JSON request per line,
    /// one JSON reply line each: the [`RoundReply`] with `"ok": true`, or
    /// `{"ok": false, "error": ...}`), one connection at a time, until the
    /// process is stopped. A stale socket file is replaced.
    pub fn serve(mut self, path: &Path) -> anyhow::Result<()> {
        if path.exists() {
            std::fs::remove_file(path)
                .with_context(|| format!("cannot replace {}", path.display()))?;
        }
        let listener =
            UnixListener::bind(path).with_context(|| format!("cannot bind {}", path.display()))?;
        tracing::info!(socket = %path.display(), last_round = ?self.last_round(), "boat ready");
        for conn in listener.incoming() {
            let conn = match conn {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!("accept: {e}");
                    continue;
                }
            };
            let mut writer = conn.try_clone()?;
            for line in BufReader::new(conn).lines() {
                let Ok(line) = line else { break };
                if line.trim().is_empty() {
                    continue;
                }
                let answer = match serde_json::from_str::<RoundRequest>(&line) {
                    Err(e) => {
                        serde_json::json!({"ok": false, "error": format!("not a round request: {e}")})
                    }
                    Ok(req) => match self.round(&req) {
                        Ok(reply) => {
                            let mut v = serde_json::to_value(&reply)?;
                            v["ok"] = true.into();
                            v
                        }
                        Err(e) => {
                            tracing::warn!(round = req.round, "round refused: {e:#}");
                            serde_json::json!({"ok": false, "error": format!("{e:#}")})
                        }
                    },
                };
                if writeln!(writer, "{answer}").is_err() {
                    break;
                }
                if let Some(why) = &self.broken {
                    anyhow::bail!("the boat cannot go on after a failed round: {why}");
                }
            }
        }
        Ok(())
    }
}

/// An edge round's plan: the start phases left, the cloning among them cut
/// at the round's end (the rest stays for the next round), then the
/// method's learning to the round's end, and a checkpoint (the boat's
/// state; no evaluation).
pub struct RoundPlan<'a> {
    start: &'a mut VecDeque<Phase>,
    until: u64,
    checkpointed: bool,
}

impl Plan for RoundPlan<'_> {
    fn next(&mut self, run: &mut Run) -> anyhow::Result<Option<Phase>> {
        let now = run.counters().updates;
        if now >= self.until {
            if self.checkpointed {
                return Ok(None);
            }
            self.checkpointed = true;
            return Ok(Some(Phase::Checkpoint));
        }
        if let Some(phase) = self.start.pop_front() {
            if let Phase::Cloning { updates, lr_scale } = phase {
                let left = self.until - now;
                if updates > left {
                    self.start.push_front(Phase::Cloning {
                        updates: updates - left,
                        lr_scale,
                    });
                    return Ok(Some(Phase::Cloning {
                        updates: left,
                        lr_scale,
                    }));
                }
            }
            return Ok(Some(phase));
        }
        Ok(Some(Phase::Learning { until: self.until }))
    }

    fn go_on(&mut self, _run: &Run, _phase: &Phase) -> Flow {
        Flow::Continue
    }
}

/// The episodes of the `.mcap` files in `dir` not in `seen` (added to it),
/// the count of files read, and one line per file or episode skipped,
/// naming it and why.
fn ingest_new(
    dir: &Path,
    cfg: &crate::TrainConfig,
    seen: &mut HashSet<PathBuf>,
) -> anyhow::Result<(Vec<crate::replay::StoredEpisode>, usize, Vec<String>)> {
    let mut report = crate::ingest::IngestReport::default();
    for path in crate::ingest::mcap_files(dir)? {
        if seen.insert(path.clone()) {
            crate::ingest::file(&path, &cfg.model.tactics, &cfg.limits, &mut report);
        }
    }
    for w in &report.warnings {
        tracing::warn!("{w}");
    }
    Ok((report.episodes, report.files, report.warnings))
}

/// Moves the checkpoints of `out` past update `done` (a round's that did
/// not finish) into `aside`, so that the run resumes at the last round done.
fn set_aside_checkpoints_after(out: &Path, done: u64, aside: &Path) -> anyhow::Result<()> {
    for (path, manifest) in train::checkpoints(out)? {
        if manifest.step <= done {
            continue;
        }
        std::fs::create_dir_all(aside)
            .with_context(|| format!("cannot create {}", aside.display()))?;
        let to = aside.join(path.file_name().unwrap_or_default());
        if to.exists() {
            std::fs::remove_dir_all(&to)
                .with_context(|| format!("cannot replace {}", to.display()))?;
        }
        std::fs::rename(&path, &to)
            .with_context(|| format!("cannot move {} aside", path.display()))?;
        tracing::warn!(
            checkpoint = %path.display(),
            step = manifest.step,
            last_round_updates = done,
            "a checkpoint past the last round done (an aborted round's) moved to {}",
            to.display()
        );
    }
    Ok(())
}

/// Weights from an `.npz` file, one array per tensor by name.
pub fn read_weights(path: &Path) -> anyhow::Result<HashMap<String, Tensor>> {
    let arrays =
        Tensor::read_npz(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(arrays.into_iter().collect())
}

/// A flat vector of the boat's state (`flat` in a safetensors file), if
/// the file is there; it must have `n` entries.
fn read_flat(path: &Path, n: usize) -> anyhow::Result<Option<Vec<f32>>> {
    if !path.exists() {
        return Ok(None);
    }
    let t = candle_core::safetensors::load(path, &Device::Cpu)?;
    let r = t
        .get("flat")
        .ok_or_else(|| anyhow::anyhow!("{} holds no flat vector", path.display()))?
        .to_vec1::<f32>()?;
    anyhow::ensure!(
        r.len() == n,
        "{}: {} entries for a policy of {n}",
        path.display(),
        r.len()
    );
    Ok(Some(r))
}

/// Writes `v` where [`read_flat`] reads it, atomically.
fn write_flat(path: &Path, v: &[f32]) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    let t = Tensor::from_slice(v, v.len(), &Device::Cpu)?;
    candle_core::safetensors::save(&HashMap::from([("flat".to_string(), t)]), &tmp)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

fn copy_file(from: &Path, to: &Path) -> anyhow::Result<()> {
    if from == to {
        return Ok(());
    }
    std::fs::copy(from, to)
        .with_context(|| format!("cannot write {}", to.display()))
        .map(|_| ())
}
