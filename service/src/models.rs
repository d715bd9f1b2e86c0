//! The model registry and hot reload: the serving model (an `ArcSwap` every
//! new episode takes its version from), the last `keep_versions` versions
//! for rollback, and the load path: read and check the checkpoint
//! (`policy::checkpoint::load`: manifest schema, sha256 over the mapped
//! bytes, dtype, finiteness, exact tensor names and shapes), run a warm-up
//! forward within a time budget, and only then swap. A refused checkpoint
//! changes nothing.
//!
//! Versions are pinned per episode: a session keeps the [`Loaded`] its
//! episode started on (see `sessions`), so a swap decides only which
//! version *new* episodes get, and a checkpoint with another window,
//! temporal mode, doctrine or depth loads like any other: no live session
//! ever runs on weights its history was not kept for. A version leaves
//! memory when nothing holds it: neither the kept list nor a live session
//! (its `Drop` logs it and `picket_versions_loaded` counts what is left).
//! A superseded version that still has live episodes after
//! `version_drain_s` gives them up: they move to the serving version at
//! their next tick, their windows restarting (`Loaded::overdue`).
//!
//! Loads are serialized and run on a thread of their own at a lower CPU
//! priority (`reload_nice`), so hashing and the warm-up compete as little
//! as possible with the inference workers. The swap is one pointer store.
//!
//! The watcher (`server::serve` runs it) polls a directory for new checkpoints, as an alternative to
//! `LoadWeights`: it ignores hidden entries (where `checkpoint::save`
//! writes before its atomic rename) and loads a directory only once its
//! files have been the same size and modification time for two polls.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant, SystemTime};

use arc_swap::ArcSwap;
use domain::{
    AttackerKinematics, EscortObservation, FriendlyState, HvuState, Navigation, OpticalDetection,
    RadarTrack, SwarmTick, Vec2,
};
use policy::checkpoint::{MANIFEST_FILE, WEIGHTS_FILE};
use policy::state::{ActionMode, SwarmState};
use policy::Policy;

use crate::error::{AdminError, Refusal};
use wire::lock;
use wire::unix_ms;

/// Versions in memory now (every [`Loaded`] not yet dropped).
static IN_MEMORY: AtomicUsize = AtomicUsize::new(0);

/// A servable model: the weights and their version. The episodes that
/// started on it hold it (`Arc`) until they end.
#[derive(Debug)]
pub struct Loaded {
    /// The checkpoint version.
    pub version: String,
    /// The policy.
    pub policy: Policy,
    /// When another version took over new episodes (`None`: serving).
    retired: Mutex<Option<Instant>>,
    /// Whether `retired` is set: read on every tick of every episode, so
    /// that a serving version's ticks take no lock.
    is_retired: AtomicBool,
    /// Whether its drain bound has been announced.
    drain_announced: AtomicBool,
}

impl Loaded {
    /// `policy` as version `version`.
    pub fn new(version: String, policy: Policy) -> Self {
        let n = IN_MEMORY.fetch_add(1, Ordering::AcqRel) + 1;
        metrics::gauge!("picket_versions_loaded").set(n as f64);
        Self {
            version,
            policy,
            retired: Mutex::new(None),
            is_retired: AtomicBool::new(false),
            drain_announced: AtomicBool::new(false),
        }
    }

    /// Whether this version has served no new episode for longer than
    /// `bound` (so its remaining episodes should move); `bound` zero: never.
    pub fn overdue(&self, bound: Duration) -> bool {
        !bound.is_zero()
            && self.is_retired.load(Ordering::Acquire)
            && lock(&self.retired).is_some_and(|at| at.elapsed() > bound)
    }

    /// True the first time it is called: the caller announces the drain.
    pub fn announce_drain(&self) -> bool {
        !self.drain_announced.swap(true, Ordering::AcqRel)
    }

    fn set_serving(&self, serving: bool) {
        let mut r = lock(&self.retired);
        if serving {
            *r = None;
            self.drain_announced.store(false, Ordering::Release);
        } else if r.is_none() {
            *r = Some(Instant::now());
        }
        self.is_retired.store(r.is_some(), Ordering::Release);
    }
}

impl Drop for Loaded {
    fn drop(&mut self) {
        let n = IN_MEMORY.fetch_sub(1, Ordering::AcqRel) - 1;
        metrics::gauge!("picket_versions_loaded").set(n as f64);
        tracing::info!(version = %self.version, in_memory = n, "version unloaded: no kept slot and no live episode holds it");
    }
}

/// Versions in memory in this process now: kept for rollback, serving, or
/// held by live episodes (`picket_versions_loaded`).
pub fn versions_in_memory() -> usize {
    IN_MEMORY.load(Ordering::Acquire)
}

/// What is known about a kept version.
#[derive(Debug, Clone, PartialEq)]
pub struct VersionMeta {
    /// The checkpoint version.
    pub version: String,
    /// Its parent version.
    pub parent: Option<String>,
    /// Training steps behind it.
    pub step: u64,
    /// sha256 of its weights.
    pub weights_sha256: String,
    /// Bytes of its weights file.
    pub weights_bytes: u64,
    /// Where it came from.
    pub source: String,
    /// When it was loaded, ms since the Unix epoch.
    pub loaded_unix_ms: u64,
    /// Its architecture preset name.
    pub architecture: String,
}

/// What a successful load did.
#[derive(Debug, Clone)]
pub struct LoadReport {
    /// The new version's metadata.
    pub meta: VersionMeta,
    /// The version that served before.
    pub previous: String,
    /// Reading and checking, ms.
    pub load_ms: f64,
    /// Warm-up forward, ms.
    pub warmup_ms: f64,
}

struct Kept {
    loaded: Arc<Loaded>,
    meta: VersionMeta,
}

/// Load settings.
#[derive(Debug, Clone, Copy)]
pub struct ReloadConfig {
    /// Versions kept in memory, the serving one included (>= 1).
    pub keep: usize,
    /// Longest a warm-up forward may take.
    pub warmup_budget: Duration,
    /// Nice value of the loading thread (0: as the service).
    pub nice: i32,
}

/// One row of [`Models::list`].
#[derive(Debug, Clone, PartialEq)]
pub struct Listed {
    /// What is known about the version.
    pub meta: VersionMeta,
    /// Whether new episodes start on it.
    pub serving: bool,
    /// Whether it is kept for `Rollback` (false: in memory only until its
    /// last episode ends).
    pub kept: bool,
}

/// The serving model, the versions kept for rollback, and the versions
/// that fell out of the kept list while episodes still hold them.
pub struct Models {
    current: Arc<ArcSwap<Loaded>>,
    /// Newest first.
    kept: Mutex<Vec<Kept>>,
    /// Dropped from `kept`, alive while some episode holds them.
    draining: Mutex<Vec<(Weak<Loaded>, VersionMeta)>>,
    loading: tokio::sync::Mutex<()>,
    cfg: ReloadConfig,
}

impl std::fmt::Debug for Models {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Models")
            .field("serving", &self.current.load().version)
            .finish_non_exhaustive()
    }
}

/// Metadata of a checkpoint loaded at start-up or by a reload.
pub fn meta_of(manifest: &policy::checkpoint::Manifest, dir: &Path, source: String) -> VersionMeta {
    VersionMeta {
        version: manifest.version.clone(),
        parent: manifest.parent.clone(),
        step: manifest.step,
        weights_sha256: manifest.weights_sha256.clone(),
        weights_bytes: std::fs::metadata(dir.join(WEIGHTS_FILE)).map_or(0, |m| m.len()),
        source,
        loaded_unix_ms: unix_ms(),
        architecture: manifest.config.name.clone(),
    }
}

impl Models {
    /// A registry serving `initial`.
    pub fn new(initial: Loaded, meta: VersionMeta, cfg: ReloadConfig) -> Self {
        let loaded = Arc::new(initial);
        Self {
            current: Arc::new(ArcSwap::new(loaded.clone())),
            kept: Mutex::new(vec![Kept { loaded, meta }]),
            draining: Mutex::new(Vec::new()),
            loading: tokio::sync::Mutex::new(()),
            cfg,
        }
    }

    /// The serving model: the version a new episode starts on.
    pub fn current(&self) -> Arc<Loaded> {
        self.current.load_full()
    }

    /// The versions in memory: the kept ones newest first, then those only
    /// live episodes still hold, newest first.
    pub fn list(&self) -> Vec<Listed> {
        let serving = self.current();
        let mut rows: Vec<Listed> = lock(&self.kept)
            .iter()
            .map(|k| Listed {
                meta: k.meta.clone(),
                serving: Arc::ptr_eq(&k.loaded, &serving),
                kept: true,
            })
            .collect();
        let mut draining = lock(&self.draining);
        draining.retain(|(w, _)| w.strong_count() > 0);
        rows.extend(draining.iter().map(|(_, meta)| Listed {
            meta: meta.clone(),
            serving: false,
            kept: false,
        }));
        rows
    }

    /// Loads and validates the checkpoint at `dir` and keeps it; with
    /// `serve`, swaps it in for new episodes, else it is a canary's
    /// candidate, kept beside the serving one. Returns the report and the
    /// loaded version.
    pub async fn load_dir(
        &self,
        dir: &Path,
        source: String,
        serve: bool,
    ) -> Result<(LoadReport, Arc<Loaded>), AdminError> {
        let _one_at_a_time = self.loading.lock().await;
        let serving = self.current();
        let manifest = policy::checkpoint::read_manifest(dir).map_err(Refusal::from)?;
        if self.holds(&manifest.version) {
            return Err(AdminError::Exists(manifest.version));
        }
        let (tx, rx) = tokio::sync::oneshot::channel();
        let dir_owned = dir.to_path_buf();
        let cfg = self.cfg;
        std::thread::Builder::new()
            .name("picket-reload".into())
            .spawn(move || {
                lower_priority(cfg.nice);
                let _ = tx.send(prepare(&dir_owned, &serving.policy, cfg.warmup_budget));
            })
            .map_err(|e| AdminError::Internal(format!("cannot start the load thread: {e}")))?;
        let prepared = rx
            .await
            .map_err(|_| AdminError::Internal("the load thread died".into()))??;
        let meta = meta_of(&prepared.manifest, dir, source);
        let loaded = Arc::new(Loaded::new(
            prepared.manifest.version.clone(),
            prepared.policy,
        ));
        let previous = self.install(loaded.clone(), meta.clone(), serve);
        Ok((
            LoadReport {
                meta,
                previous,
                load_ms: prepared.load_ms,
                warmup_ms: prepared.warmup_ms,
            },
            loaded,
        ))
    }

    /// Serves `loaded` (a kept version: a promoted canary) to new episodes;
    /// returns the version that served before.
    pub fn promote(&self, loaded: &Arc<Loaded>) -> String {
        self.serve(loaded.clone()).version.clone()
    }

    /// Withdraws `loaded` (a rolled-back canary) from the kept versions: it
    /// stays in memory only while its live episodes hold it.
    pub fn withdraw(&self, loaded: &Arc<Loaded>) {
        let mut kept = lock(&self.kept);
        if let Some(i) = kept.iter().position(|k| Arc::ptr_eq(&k.loaded, loaded)) {
            let k = kept.remove(i);
            k.loaded.set_serving(false);
            lock(&self.draining).insert(0, (Arc::downgrade(&k.loaded), k.meta));
        }
    }

    /// Whether `version` is in memory: kept, or held by a live episode.
    fn holds(&self, version: &str) -> bool {
        lock(&self.kept).iter().any(|k| k.meta.version == version)
            || lock(&self.draining)
                .iter()
                .any(|(w, m)| m.version == version && w.strong_count() > 0)
    }

    /// Keeps a validated model (and with `serve` swaps it in), drops the
    /// oldest kept versions beyond the bound (each stays in memory while an
    /// episode holds it; the serving one is never dropped); returns the
    /// version that served before.
    fn install(&self, loaded: Arc<Loaded>, meta: VersionMeta, serve: bool) -> String {
        let mut kept = lock(&self.kept);
        kept.insert(
            0,
            Kept {
                loaded: loaded.clone(),
                meta,
            },
        );
        let old = if serve {
            self.serve(loaded)
        } else {
            self.current()
        };
        let mut draining = lock(&self.draining);
        let serving = self.current();
        while kept.len() > self.cfg.keep.max(1) {
            // The oldest that is neither the one just kept nor the serving one.
            let Some(i) = (1..kept.len())
                .rev()
                .find(|&i| !Arc::ptr_eq(&kept[i].loaded, &serving))
            else {
                break;
            };
            let k = kept.remove(i);
            draining.insert(0, (Arc::downgrade(&k.loaded), k.meta));
        }
        draining.retain(|(w, _)| w.strong_count() > 0);
        old.version.clone()
    }

    /// Makes `loaded` the version new episodes start on; returns the one
    /// before, its retirement clock started.
    fn serve(&self, loaded: Arc<Loaded>) -> Arc<Loaded> {
        loaded.set_serving(true);
        let old = self.current.swap(loaded.clone());
        if !Arc::ptr_eq(&old, &loaded) {
            old.set_serving(false);
        }
        old
    }

    /// Serves a kept version again (`None`: the next older than the serving
    /// one) to new episodes; live episodes finish on theirs. Returns (now
    /// serving, served before).
    pub async fn rollback(&self, version: Option<&str>) -> Result<(String, String), AdminError> {
        let _one_at_a_time = self.loading.lock().await;
        let kept = lock(&self.kept);
        let serving = self.current();
        let at = kept.iter().position(|k| Arc::ptr_eq(&k.loaded, &serving));
        let target = match version {
            Some(v) => kept
                .iter()
                .find(|k| k.meta.version == v)
                .ok_or_else(|| AdminError::NotFound(format!("version {v} is not kept")))?,
            None => at
                .and_then(|i| kept.get(i + 1))
                .ok_or_else(|| AdminError::NotFound("no older version is kept".into()))?,
        };
        let old = self.serve(target.loaded.clone());
        Ok((target.meta.version.clone(), old.version.clone()))
    }
}

/// Lower-case hex SHA-256 of `bytes`: what a manifest's `weights_sha256`
/// holds (for clients and tests that build or check checkpoints).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Lowers this thread's CPU priority (Linux: nice applies per thread).
fn lower_priority(nice: i32) {
    if nice <= 0 {
        return;
    }
    #[cfg(target_os = "linux")]
    // SAFETY: `gettid` and `setpriority` take plain integers and touch no
    // memory of ours; failure only leaves the priority as it was.
    #[allow(unsafe_code)]
    unsafe {
        let tid = libc::gettid();
        let _ = libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice);
    }
}

struct Prepared {
    manifest: policy::checkpoint::Manifest,
    policy: Policy,
    load_ms: f64,
    warmup_ms: f64,
}

/// Reads, checks and warms up the checkpoint at `dir`, stored at the
/// serving policy's precisions. Nothing else of the serving version binds
/// it: its episodes keep their own version.
fn prepare(dir: &Path, serving: &Policy, budget: Duration) -> Result<Prepared, AdminError> {
    let t0 = Instant::now();
    let mut ck = policy::checkpoint::load(dir, &candle_core::Device::Cpu).map_err(Refusal::from)?;
    // A new version stores its swarm caches and its packed weights as the
    // serving one does.
    ck.policy = ck
        .policy
        .with_cache_precision(serving.cache_precision())
        .with_weight_precision(serving.weight_precision())
        .map_err(Refusal::from)?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    warm_up(&ck.policy, 1)?;
    let warm = t1.elapsed();
    if warm > budget {
        return Err(Refusal::WarmUpSlow {
            took_ms: warm.as_secs_f64() * 1e3,
            budget_ms: budget.as_millis(),
        }
        .into());
    }
    Ok(Prepared {
        manifest: ck.manifest,
        policy: ck.policy,
        load_ms,
        warmup_ms: warm.as_secs_f64() * 1e3,
    })
}

/// A fixed 4-escort tick with tracks, detections, friendlies and attackers:
/// what the warm-up forward runs on.
pub fn warmup_tick(i: u64) -> SwarmTick {
    let t = i as f32;
    let escorts = (0..4u32)
        .map(|e| {
            let p = Vec2::new(100.0 * e as f32 + t, -200.0);
            EscortObservation {
                escort_id: e,
                nav: Navigation {
                    position: p,
                    heading: 0.3 * e as f32,
                    speed: 6.0,
                },
                radar_tracks: (0..2)
                    .map(|k| RadarTrack {
                        track_id: k,
                        position: Vec2::new(1500.0 - 10.0 * t, 800.0 * k as f32),
                        velocity: Vec2::new(-8.0, 0.5),
                    })
                    .collect(),
                optical_detections: vec![OpticalDetection {
                    position: Vec2::new(900.0, 100.0),
                    heading: 3.0,
                    speed: 9.0,
                    kind: domain::ContactKind::Attacker,
                }],
                friendlies: (0..4u32)
                    .filter(|f| *f != e)
                    .map(|f| FriendlyState {
                        escort_id: f,
                        position: Vec2::new(100.0 * f as f32, -200.0),
                        velocity: Vec2::new(6.0, 0.0),
                    })
                    .collect(),
                // The policy does not read the chart; a request may carry one.
                clearance: None,
            }
        })
        .collect();
    SwarmTick {
        swarm_id: "warm-up".into(),
        episode_id: "warm-up".into(),
        tick: i,
        sim_time: 0.2 * i as f64,
        escorts,
        hvu: HvuState {
            position: Vec2::new(0.0, 0.0),
            heading: 0.0,
            speed: 5.0,
            damage: 0.0,
        },
        attackers: (0..3)
            .map(|k| AttackerKinematics {
                track_id: k,
                position: Vec2::new(1500.0 - 10.0 * t, 500.0 * k as f32),
                velocity: Vec2::new(-8.0, 0.0),
            })
            .collect(),
    }
}

/// Runs the serving path (a cold rebuild, then two warm steps) on
/// `swarms` swarms of the warm-up tick in one batch and checks every action
/// is finite and within the limits; the faster warm step's time.
pub fn warm_up(policy: &Policy, swarms: usize) -> Result<Duration, Refusal> {
    let mut states: Vec<SwarmState> = (0..swarms).map(|_| SwarmState::new(policy, 4)).collect();
    let mut fastest = Duration::MAX;
    for i in 0..3 {
        for state in &mut states {
            state
                .observe(&warmup_tick(i))
                .map_err(|source| Refusal::WarmUp {
                    step: "observe",
                    source,
                })?;
        }
        let mut batch: Vec<&mut SwarmState> = states.iter_mut().collect();
        let started = Instant::now();
        let actions = policy
            .act_batch(&mut batch, ActionMode::Deterministic)
            .map_err(|source| Refusal::WarmUp {
                step: "forward",
                source,
            })?;
        if i > 0 {
            fastest = fastest.min(started.elapsed());
        }
        let ok = actions.len() == swarms
            && actions.iter().all(|escorts| {
                escorts.len() == 4
                    && escorts.iter().all(|a| {
                        a.thrust.is_finite()
                            && a.rudder.is_finite()
                            && a.thrust.abs() <= 1.0
                            && a.rudder.abs() <= 1.0
                    })
            });
        if !ok {
            return Err(Refusal::WarmUpActions(format!("{actions:?}")));
        }
    }
    Ok(fastest)
}

/// A directory's identity for the watcher: its files' sizes and mtimes.
type Signature = Vec<(u64, Option<SystemTime>)>;

fn signature(dir: &Path) -> Option<Signature> {
    let mut sig = Vec::with_capacity(2);
    for f in [MANIFEST_FILE, WEIGHTS_FILE] {
        let m = std::fs::metadata(dir.join(f)).ok()?;
        if !m.is_file() {
            return None;
        }
        sig.push((m.len(), m.modified().ok()));
    }
    Some(sig)
}

/// The watcher's memory between polls.
#[derive(Debug, Default)]
pub struct WatchState {
    /// Signature seen at the last poll, per directory.
    seen: HashMap<PathBuf, Signature>,
    /// Signature acted on (loaded, refused or passed over), per directory.
    done: HashMap<PathBuf, Signature>,
}

impl WatchState {
    /// Remembers every checkpoint directory already in `root` as handled
    /// (the service was started with the one it should serve).
    pub fn starting_at(root: &Path) -> Self {
        let mut s = Self::default();
        for (dir, sig) in candidates(root) {
            s.seen.insert(dir.clone(), sig.clone());
            s.done.insert(dir, sig);
        }
        s
    }

    /// One poll: the directories that are complete and stable and not yet
    /// handled, newest first by weights mtime (the caller loads the first
    /// and marks all of them handled).
    pub fn poll(&mut self, root: &Path) -> Vec<PathBuf> {
        let now = candidates(root);
        let mut ready = Vec::new();
        let mut next_seen = HashMap::new();
        for (dir, sig) in now {
            let stable = self.seen.get(&dir) == Some(&sig);
            if stable && self.done.get(&dir) != Some(&sig) {
                ready.push((sig.last().and_then(|s| s.1), dir.clone()));
            }
            next_seen.insert(dir, sig);
        }
        self.seen = next_seen;
        ready.sort_by_key(|r| std::cmp::Reverse(r.0));
        ready.into_iter().map(|(_, d)| d).collect()
    }

    /// Marks `dir` handled at its current signature.
    pub fn handled(&mut self, dir: &Path) {
        if let Some(sig) = self.seen.get(dir) {
            self.done.insert(dir.to_path_buf(), sig.clone());
        }
    }
}

/// Visible subdirectories of `root` holding both checkpoint files.
fn candidates(root: &Path) -> Vec<(PathBuf, Signature)> {
    let Ok(entries) = std::fs::read_dir(root) else {
        return Vec::new();
    };
    entries
        .filter_map(|e| e.ok())
        .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter_map(|e| {
            let p = e.path();
            signature(&p).map(|s| (p, s))
        })
        .collect()
}

/// A `cpu`-preset policy with weights seeded by `seed`, as version
/// `version`: what the service's unit tests serve.
#[cfg(test)]
pub(crate) fn seeded(version: &str, seed: u64) -> Loaded {
    let cfg = policy::ModelConfig::cpu();
    let vm = policy::checkpoint::seeded_weights(&cfg, seed).unwrap();
    let vb =
        candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &candle_core::Device::Cpu);
    Loaded::new(version.into(), Policy::new(&cfg, vb).unwrap())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, version: &str, seed: u64) {
        let cfg = policy::ModelConfig::cpu();
        let vm = policy::checkpoint::seeded_weights(&cfg, seed).unwrap();
        policy::checkpoint::save(dir, policy::checkpoint::Manifest::new(version, cfg), &vm)
            .unwrap();
    }

    #[test]
    fn the_watcher_loads_only_stable_visible_complete_directories() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path();
        write(&root.join("v1"), "v1", 1);
        let mut w = WatchState::starting_at(root);
        assert!(
            w.poll(root).is_empty(),
            "what was there at start is handled"
        );
        // A hidden directory (a save in progress) and one missing its weights.
        write(&root.join(".v2.tmp-1-2"), "v2", 2);
        std::fs::create_dir(root.join("v3")).unwrap();
        std::fs::write(root.join("v3").join(MANIFEST_FILE), "{}").unwrap();
        assert!(w.poll(root).is_empty());
        assert!(w.poll(root).is_empty());
        // A complete one is ready on the second poll that sees it unchanged.
        write(&root.join("v4"), "v4", 4);
        assert!(w.poll(root).is_empty(), "first sighting");
        let ready = w.poll(root);
        assert_eq!(ready, vec![root.join("v4")]);
        w.handled(&ready[0]);
        assert!(w.poll(root).is_empty(), "handled once");
    }

    fn meta(version: &str) -> VersionMeta {
        VersionMeta {
            version: version.into(),
            parent: None,
            step: 0,
            weights_sha256: String::new(),
            weights_bytes: 0,
            source: "test".into(),
            loaded_unix_ms: 0,
            architecture: "cpu".into(),
        }
    }

    fn models() -> Models {
        Models::new(
            seeded("a", 1),
            meta("a"),
            ReloadConfig {
                keep: 2,
                warmup_budget: Duration::from_secs(60),
                nice: 0,
            },
        )
    }

    #[test]
    fn the_kept_versions_are_bounded_and_rollback_serves_an_older_one() {
        let m = models();
        m.install(Arc::new(seeded("b", 3)), meta("b"), true);
        m.install(Arc::new(seeded("c", 4)), meta("c"), true);
        let names: Vec<_> = m
            .list()
            .into_iter()
            .map(|l| (l.meta.version, l.serving, l.kept))
            .collect();
        assert_eq!(
            names,
            vec![
                ("c".to_string(), true, true),
                ("b".to_string(), false, true)
            ],
            "a fell out of the kept list and nothing holds it"
        );
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        let (now, before) = rt.block_on(m.rollback(None)).unwrap();
        assert_eq!((now.as_str(), before.as_str()), ("b", "c"));
        assert!(rt.block_on(m.rollback(Some("a"))).is_err(), "a was dropped");
    }

    #[test]
    fn a_version_an_episode_holds_stays_in_memory_until_it_lets_go() {
        let m = models();
        // An episode started on "a" holds it while two newer versions load.
        let episode = m.current();
        let weak = Arc::downgrade(&episode);
        m.install(Arc::new(seeded("b", 3)), meta("b"), true);
        m.install(Arc::new(seeded("c", 4)), meta("c"), true);
        let rows: Vec<_> = m
            .list()
            .into_iter()
            .map(|l| (l.meta.version, l.serving, l.kept))
            .collect();
        assert_eq!(
            rows,
            vec![
                ("c".to_string(), true, true),
                ("b".to_string(), false, true),
                ("a".to_string(), false, false),
            ]
        );
        drop(episode);
        assert!(weak.upgrade().is_none(), "unloaded with its last episode");
        assert_eq!(m.list().len(), 2);
    }

    #[test]
    fn a_superseded_version_is_overdue_only_after_the_drain_bound() {
        let m = models();
        let a = m.current();
        let bound = Duration::from_millis(30);
        assert!(!a.overdue(bound), "serving");
        m.install(Arc::new(seeded("b", 3)), meta("b"), true);
        assert!(!a.overdue(bound), "just superseded");
        assert!(!a.overdue(Duration::ZERO), "no bound: never");
        std::thread::sleep(bound * 2);
        assert!(a.overdue(bound));
        assert!(a.announce_drain() && !a.announce_drain(), "announced once");
        // Serving again (a rollback) stops the clock.
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        rt.block_on(m.rollback(Some("a"))).unwrap();
        assert!(!a.overdue(bound));
        assert!(!m.current().overdue(bound));
    }

    #[test]
    fn the_warm_up_runs_on_the_cpu_preset_alone_and_in_a_batch() {
        let m = seeded("warm-up", 3);
        warm_up(&m.policy, 1).unwrap();
        warm_up(&m.policy, 3).unwrap();
    }

    #[test]
    fn a_reloaded_version_keeps_the_serving_precisions() {
        use policy::{CachePrecision, WeightPrecision};
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/default");
        for (cache, weights) in [
            (CachePrecision::F16, WeightPrecision::Bf16),
            (CachePrecision::F32, WeightPrecision::Int8),
            (CachePrecision::F32, WeightPrecision::F32),
        ] {
            let serving = crate::load_model(&dir, cache, weights).unwrap();
            assert_eq!(serving.policy.cache_precision(), cache);
            assert_eq!(serving.policy.weight_precision(), weights);
            let new = prepare(&dir, &serving.policy, Duration::from_secs(60)).unwrap();
            assert_eq!(new.policy.cache_precision(), cache);
            assert_eq!(new.policy.weight_precision(), weights);
        }
    }
}
