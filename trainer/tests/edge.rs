//! `trainer edge`, a boat's learner in federated training, on real files:
//! a round from the global weights sends back the encoded update with what
//! error feedback kept exactly making up the difference between the boat's
//! weights and the global ones; the same round asked again is answered
//! with the same update, an older one is refused as stale, global weights
//! of another shape or not finite are refused naming the tensor; a
//! restarted boat resumes its run, its residual and its last round; the
//! proximal term keeps a round's update closer to the global weights; a
//! round that diverges is refused and leaves the boat exactly where its last
//! round left it; and a boat with nothing to learn from says which file and
//! why.
//!
//! Settings are tiny (no warm start, a 32-transition batch, a few updates)
//! so each test takes seconds.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use trainer::edge::codec::{Encoded, Layout};
use trainer::edge::{Boat, EdgeOptions, RoundRequest};
use trainer::train::{Rollouts, RunOptions};

mod common;

fn default_checkpoint() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/default")
}

fn options(root: &Path, episodes: &Path, seed: u64) -> EdgeOptions {
    let mut cfg = trainer::TrainConfig::preset("cpu").unwrap();
    cfg.algorithm.batch = 32;
    cfg.algorithm.segment = 8;
    cfg.data.pretrain_updates = 6;
    EdgeOptions {
        run: RunOptions {
            config: cfg,
            out: PathBuf::new(),
            seed,
            resume: None,
            init_from: Some(default_checkpoint()),
            episodes_dir: None,
            command: "trainer edge (test)".into(),
            progress: false,
            push: None,
            rollouts: Rollouts::LoggedOnly,
            length: trainer::train::RunLength::default(),
        },
        state: root.join("state"),
        episodes: Some(episodes.to_path_buf()),
    }
}

fn request(root: &Path, round: u64, compression: &str, mu: f64) -> RoundRequest {
    RoundRequest {
        round,
        global: root.join("global.npz"),
        out: root.join(format!("update-{round}.npz")),
        base_round: None,
        updates: 4,
        compression: compression.into(),
        proximal_mu: mu,
    }
}

async fn setup(root: &Path) -> PathBuf {
    let episodes = root.join("episodes");
    std::fs::create_dir_all(&episodes).unwrap();
    common::record(&episodes.join("a.mcap"), 2, 60, 11, "edge").await;
    trainer::edge::weights::export(&default_checkpoint(), &root.join("global.npz")).unwrap();
    episodes
}

fn read(path: &Path) -> HashMap<String, Tensor> {
    Tensor::read_npz(path).unwrap().into_iter().collect()
}

fn encoded(path: &Path) -> Encoded {
    Encoded::from_arrays(&read(path)).unwrap()
}

fn residual(state: &Path) -> Vec<f32> {
    candle_core::safetensors::load(state.join("residual.safetensors"), &Device::Cpu).unwrap()
        ["flat"]
        .to_vec1::<f32>()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn a_boat_learns_rounds_from_the_global_weights_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let episodes = setup(root).await;
    let global = read(&root.join("global.npz"));
    let layout = Layout::of(&global);

    let mut boat = Boat::open(options(root, &episodes, 3)).unwrap();
    let r1 = boat.round(&request(root, 1, "topk:0.1", 0.0)).unwrap();
    assert_eq!((r1.round, r1.updates, r1.total_updates), (1, 4, 4));
    assert_eq!(r1.entries, layout.len());
    assert!(r1.examples > 100, "{r1:?}");
    let sent = encoded(&r1.update);
    let Encoded::Sparse { idx, .. } = &sent else {
        panic!("not top-k")
    };
    assert_eq!(idx.len(), (layout.len() as f64 * 0.1).ceil() as usize);
    assert_eq!(r1.payload_bytes, 8 * idx.len());
    // What was sent plus what the boat kept is what it learned.
    let local = candle_core::safetensors::load(
        root.join("state/run/checkpoints/step-0000004/weights.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let (local, global_flat) = (
        layout.flatten(&local).unwrap(),
        layout.flatten(&global).unwrap(),
    );
    let decoded = sent.decode(&layout).unwrap();
    let kept = residual(&root.join("state"));
    let mut moved = 0;
    for i in 0..layout.len() {
        let learned = local[i] - global_flat[i];
        assert!((decoded[i] + kept[i] - learned).abs() < 1e-6, "entry {i}");
        moved += usize::from(learned != 0.0);
    }
    assert!(moved > layout.len() / 2, "the round moved {moved} weights");

    // The same round again: the same update, nothing learned twice.
    let again = boat.round(&request(root, 1, "topk:0.1", 0.0)).unwrap();
    assert_eq!(again.total_updates, 4);
    assert_eq!(
        std::fs::read(&again.update).unwrap(),
        std::fs::read(&r1.update).unwrap()
    );
    let stale = boat.round(&request(root, 0, "topk:0.1", 0.0)).unwrap_err();
    assert!(format!("{stale:#}").contains("stale round 0"), "{stale:#}");

    // Global weights of another shape, or not finite, are refused by name.
    let mut names: Vec<&String> = global.keys().collect();
    names.sort();
    let name = names[0].clone();
    for (what, bad) in [
        (
            "shape",
            Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
        ),
        (
            "finite",
            Tensor::full(f32::NAN, global[&name].dims(), &Device::Cpu).unwrap(),
        ),
    ] {
        let mut w = global.clone();
        w.insert(name.clone(), bad);
        let p = root.join(format!("bad-{what}.npz"));
        let named: Vec<(&str, &Tensor)> = w.iter().map(|(n, t)| (n.as_str(), t)).collect();
        Tensor::write_npz(&named, &p).unwrap();
        let mut req = request(root, 2, "int8", 0.0);
        req.global = p;
        let e = format!("{:#}", boat.round(&req).unwrap_err());
        assert!(e.contains(&name), "{what}: {e}");
    }
    for bad in ["gzip", "topk:2"] {
        assert!(boat.round(&request(root, 2, bad, 0.0)).is_err(), "{bad}");
    }
    drop(boat);

    // A restarted boat: its run, residual and last round as they were.
    let mut boat = Boat::open(options(root, &episodes, 3)).unwrap();
    assert_eq!(boat.last_round(), Some(1));
    let r2 = boat.round(&request(root, 2, "int8", 0.0)).unwrap();
    assert_eq!((r2.round, r2.total_updates), (2, 8));
    assert_eq!(r2.payload_bytes, layout.len() + 4 * layout.tensors.len());
    let Encoded::Int8 { q, .. } = encoded(&r2.update) else {
        panic!("not int8")
    };
    assert_eq!(q.len(), layout.len());
    let again = boat.round(&request(root, 1, "int8", 0.0)).unwrap_err();
    assert!(format!("{again:#}").contains("stale"), "{again:#}");

    // Round 3's weights as a delta on round 2's: refused on another base,
    // applied on the right one.
    let change: Vec<f32> = (0..layout.len())
        .map(|i| if i % 1000 == 0 { 0.01 } else { 0.0 })
        .collect();
    let delta = Encoded::encode(
        trainer::edge::codec::Compression::TopK { fraction: 0.001 },
        &change,
        &layout,
    );
    let arrays = delta.arrays().unwrap();
    let p = root.join("delta-3.npz");
    Tensor::write_npz(&arrays, &p).unwrap();
    let mut req = request(root, 3, "none", 0.0);
    req.global = p;
    req.base_round = Some(1);
    let e = format!("{:#}", boat.round(&req).unwrap_err());
    assert!(
        e.contains("delta on round 1") && e.contains("round 2's"),
        "{e}"
    );
    req.base_round = Some(2);
    let r3 = boat.round(&req).unwrap();
    assert_eq!(r3.total_updates, 12);
    let held = candle_core::safetensors::load(root.join("state/global.safetensors"), &Device::Cpu)
        .unwrap()["flat"]
        .to_vec1::<f32>()
        .unwrap();
    let applied = delta.decode(&layout).unwrap();
    for i in 0..layout.len() {
        assert_eq!(held[i], global_flat[i] + applied[i], "entry {i}");
    }
}

/// FedProx's term pulls the boat's weights towards the global ones: the
/// same round from the same state moves them less with it.
#[tokio::test(flavor = "multi_thread")]
async fn the_proximal_term_keeps_a_round_near_the_global_weights() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let episodes = setup(root).await;
    let mut norms = Vec::new();
    for (k, mu) in [0.0, 200.0].into_iter().enumerate() {
        let boat_dir = root.join(format!("boat-{k}"));
        let mut boat = Boat::open(options(&boat_dir, &episodes, 3)).unwrap();
        let mut req = request(root, 1, "none", mu);
        req.out = boat_dir.join("update.npz");
        norms.push(boat.round(&req).unwrap().update_norm);
    }
    assert!(norms[1] < 0.9 * norms[0], "{norms:?}");
}

/// Global weights that are finite but make learning diverge: the round is
/// refused (nothing sent), its checkpoint set aside, and the boat's next
/// round is byte for byte the one a boat restarted after round 1 learns.
#[tokio::test(flavor = "multi_thread")]
async fn a_round_that_diverges_leaves_the_boat_at_its_last_round() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let episodes = setup(root).await;
    let global = read(&root.join("global.npz"));
    let huge: Vec<(String, Tensor)> = global
        .iter()
        .map(|(n, t)| (n.clone(), (t * 1e30).unwrap()))
        .collect();
    let huge_path = root.join("huge.npz");
    Tensor::write_npz(&huge, &huge_path).unwrap();

    let mut updates = Vec::new();
    for (k, diverge) in [false, true].into_iter().enumerate() {
        let boat_dir = root.join(format!("boat-{k}"));
        let mut req = request(root, 1, "int8", 0.0);
        req.out = boat_dir.join("update-1.npz");
        Boat::open(options(&boat_dir, &episodes, 3))
            .unwrap()
            .round(&req)
            .unwrap();
        let mut boat = Boat::open(options(&boat_dir, &episodes, 3)).unwrap();
        let mut req = request(root, 2, "int8", 0.0);
        req.out = boat_dir.join("update-2.npz");
        if diverge {
            let mut bad = req.clone();
            bad.global.clone_from(&huge_path);
            let e = format!("{:#}", boat.round(&bad).unwrap_err());
            assert!(e.contains("not finite") && e.contains("huge.npz"), "{e}");
            assert!(!bad.out.exists(), "an update was written");
            assert!(!boat.is_broken());
            assert_eq!(boat.last_round(), Some(1));
            let state = boat_dir.join("state");
            assert!(state.join("aborted/step-0000008").is_dir());
            assert!(!state.join("run/checkpoints/step-0000008").exists());
        }
        let r2 = boat.round(&req).unwrap();
        assert_eq!((r2.round, r2.total_updates), (2, 8));
        updates.push(std::fs::read(&r2.update).unwrap());
    }
    assert!(
        updates[0] == updates[1],
        "the rolled-back boat learned another round 2"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_boat_with_nothing_to_learn_from_says_which_file_and_why() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let episodes = root.join("episodes");
    std::fs::create_dir_all(&episodes).unwrap();
    let e = format!(
        "{:#}",
        Boat::open(options(root, &episodes, 1)).err().unwrap()
    );
    assert!(e.contains("holds no .mcap episode"), "{e}");
    std::fs::write(episodes.join("broken.mcap"), b"not an mcap file").unwrap();
    let e = format!(
        "{:#}",
        Boat::open(options(root, &episodes, 1)).err().unwrap()
    );
    assert!(e.contains("broken.mcap"), "{e}");
}
