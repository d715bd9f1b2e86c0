//! Hot reload through the admin API: broken checkpoints are refused while
//! the old version serves, good ones swap in without failing a call, calls
//! in flight finish on the weights they started with, every answer names
//! its version, and versions can be listed and rolled back. Versions are
//! pinned per episode: a checkpoint with another window and doctrine loads
//! while episodes are live, they finish on their version, new episodes
//! start on the new one, and the old one leaves memory with its last
//! episode (or, past `version_drain_s`, its episodes move).

use std::time::Duration;

use candle_core::{DType, Device, Tensor};
use policy::checkpoint::{Manifest, MANIFEST_FILE, WEIGHTS_FILE};
use proto::admin::v1 as admin;
use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{
    admin_request, default_config, eventually, load_path, request, sim_ticks, start_with_admin,
    write_checkpoint, TempDir,
};
use tonic::Code;

/// The version the tests' services start with: the bundled checkpoint's.
fn serving() -> String {
    tests::default_version()
}

/// Asks for an action and checks the old version answered it.
async fn still_serving(svc: &tests::Running, swarm: &str, version: &str) {
    let mut c = svc.client().await;
    let t = &sim_ticks(swarm, "e", 1, 3)[0];
    let r = c.act(request(t)).await.expect("act").into_inner();
    assert_eq!(r.mode, pb::SwarmMode::Normal as i32);
    assert_eq!(r.model_version, version);
}

/// Rewrites the manifest's `weights_sha256` to `hex`.
fn set_manifest_hash(dir: &std::path::Path, hex: &str) {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path).unwrap();
    let key = "\"weights_sha256\": \"";
    let at = text.find(key).expect("hash field") + key.len();
    let new = format!("{}{hex}{}", &text[..at], &text[at + 64..]);
    std::fs::write(&path, new).unwrap();
}

fn rehash(dir: &std::path::Path) {
    let bytes = std::fs::read(dir.join(WEIGHTS_FILE)).unwrap();
    set_manifest_hash(dir, &service::models::sha256_hex(&bytes));
}

/// A checkpoint whose tensor `name` is replaced by `t` (saved normally, so
/// its hash is right).
fn with_tensor(dir: &std::path::Path, version: &str, edit: impl FnOnce(&candle_nn::VarMap)) {
    let cfg = default_config();
    let vm = policy::checkpoint::seeded_weights(&cfg, 11).unwrap();
    edit(&vm);
    policy::checkpoint::save(dir, Manifest::new(version, cfg), &vm).unwrap();
}

fn first_tensor_name(vm: &candle_nn::VarMap) -> String {
    let data = vm.data().lock().unwrap();
    let mut names: Vec<_> = data.keys().cloned().collect();
    names.sort();
    names[0].clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn broken_checkpoints_are_refused_while_the_old_version_serves() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    let tmp = TempDir::new("refused");

    // Bit-flipped weights: the sha256 no longer matches.
    let d = tmp.join("flipped");
    write_checkpoint(&d, "flipped", 1);
    let mut w = std::fs::read(d.join(WEIGHTS_FILE)).unwrap();
    let mid = w.len() / 2;
    w[mid] ^= 0x01;
    std::fs::write(d.join(WEIGHTS_FILE), &w).unwrap();
    // Truncated weights, once with the stale hash and once re-hashed (so
    // the safetensors parser itself must refuse them).
    let t1 = tmp.join("truncated");
    write_checkpoint(&t1, "truncated", 2);
    let w = std::fs::read(t1.join(WEIGHTS_FILE)).unwrap();
    std::fs::write(t1.join(WEIGHTS_FILE), &w[..w.len() / 2]).unwrap();
    let t2 = tmp.join("truncated-rehashed");
    write_checkpoint(&t2, "truncated-rehashed", 3);
    let w = std::fs::read(t2.join(WEIGHTS_FILE)).unwrap();
    std::fs::write(t2.join(WEIGHTS_FILE), &w[..w.len() - 100]).unwrap();
    rehash(&t2);
    // NaN-filled: a correct hash over weights that hold NaN.
    let nan = tmp.join("nan");
    with_tensor(&nan, "nan", |vm| {
        let name = first_tensor_name(vm);
        let data = vm.data().lock().unwrap();
        let v = &data[&name];
        let n = v.elem_count();
        v.set(&Tensor::from_vec(vec![f32::NAN; n], v.dims(), &Device::Cpu).unwrap())
            .unwrap();
    });
    // Wrong shape: one tensor one row longer than the architecture says.
    let shape = tmp.join("shape");
    with_tensor(&shape, "shape", |vm| {
        let name = first_tensor_name(vm);
        let mut data = vm.data().lock().unwrap();
        let mut dims = data[&name].dims().to_vec();
        dims[0] += 1;
        let t = Tensor::zeros(dims, DType::F32, &Device::Cpu).unwrap();
        data.insert(name, candle_core::Var::from_tensor(&t).unwrap());
    });
    // Hash-mismatched: intact weights, a manifest naming another digest.
    let hash = tmp.join("hash");
    write_checkpoint(&hash, "hash", 4);
    set_manifest_hash(&hash, &"0".repeat(64));

    let cases = [
        (&d, "hash mismatch"),
        (&t1, "hash mismatch"),
        (&t2, "safetensors"),
        (&nan, "NaN"),
        (&shape, "shape"),
        (&hash, "hash mismatch"),
    ];
    let mut alerts = svc
        .admin()
        .await
        .watch_alerts(admin_request(admin::WatchAlertsRequest {}))
        .await
        .unwrap()
        .into_inner();
    for (i, (dir, why)) in cases.into_iter().enumerate() {
        let err = load_path(&svc, dir).await.expect_err("refused");
        assert_eq!(err.code(), Code::FailedPrecondition, "{dir:?}: {err:?}");
        assert!(err.message().contains(why), "{dir:?}: {}", err.message());
        still_serving(&svc, &format!("s{i}"), &serving()).await;
        let a = alerts.message().await.unwrap().unwrap();
        assert_eq!(a.kind, admin::AlertKind::LoadFailed as i32);
        assert!(a.message.contains(&serving()), "{}", a.message);
    }
    assert_eq!(svc.app.version(), serving());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_streamed_checkpoint_swaps_in_and_versions_list_and_roll_back() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    let tmp = TempDir::new("upload");
    let dir = tmp.join("v2");
    write_checkpoint(&dir, "v2", 2);
    let mut a = svc.admin().await;
    // Small chunks, so the stream has many messages.
    let reqs = tests::checkpoint_upload(&dir, 64 * 1024);
    assert!(reqs.len() > 3);
    let r = a
        .load_weights(admin_request(tokio_stream::iter(reqs)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (r.version.as_str(), r.previous_version.as_str()),
        ("v2", serving().as_str())
    );
    assert_eq!(
        r.weights_bytes,
        std::fs::metadata(dir.join(WEIGHTS_FILE)).unwrap().len()
    );
    still_serving(&svc, "s", "v2").await;
    // The same version again is refused; the old one is a rollback away.
    let again = load_path(&svc, &dir).await.unwrap_err();
    assert_eq!(again.code(), Code::AlreadyExists);
    let list = svc.versions().await;
    let names: Vec<_> = list
        .iter()
        .map(|v| (v.version.as_str(), v.serving))
        .collect();
    let serving = serving();
    assert_eq!(names, vec![("v2", true), (serving.as_str(), false)]);
    assert_eq!(list[0].source, "upload");
    let rb = a
        .rollback(admin_request(admin::RollbackRequest::default()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (rb.version.as_str(), rb.previous_version.as_str()),
        (serving.as_str(), "v2")
    );
    still_serving(&svc, "s2", &serving).await;
    let missing = a
        .rollback(admin_request(admin::RollbackRequest {
            version: "nope".into(),
        }))
        .await
        .unwrap_err();
    assert_eq!(missing.code(), Code::NotFound);
    // An upload missing its weights is malformed.
    let only_manifest: Vec<_> = tests::checkpoint_upload(&dir, 1 << 20)
        .into_iter()
        .filter(|r| {
            matches!(&r.item, Some(admin::load_weights_request::Item::Chunk(c)) if c.name == MANIFEST_FILE)
        })
        .collect();
    let err = a
        .load_weights(admin_request(tokio_stream::iter(only_manifest)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_in_flight_during_a_swap_finish_on_the_old_weights() {
    // A long batch window holds accepted calls in the inference queue while
    // the swap happens.
    let svc = start_with_admin(ServiceConfig {
        batch_window_us: 3_000_000,
        budget_ms: 20_000,
        ..ServiceConfig::default()
    })
    .await;
    let tmp = TempDir::new("inflight");
    let dir = tmp.join("v2");
    write_checkpoint(&dir, "v2", 2);
    let mut calls = Vec::new();
    for s in 0..4 {
        let mut c = svc.client().await;
        calls.push(tokio::spawn(async move {
            let t = &sim_ticks(&format!("f{s}"), "e", 1, s)[0];
            c.act(request(t)).await.unwrap().into_inner()
        }));
    }
    assert!(eventually(Duration::from_secs(10), || svc.app.live_sessions() == 4).await);
    let r = load_path(&svc, &dir).await.unwrap();
    assert_eq!(r.version, "v2");
    for c in calls {
        let resp = c.await.unwrap();
        assert_eq!(resp.mode, pb::SwarmMode::Normal as i32);
        assert_eq!(resp.model_version, serving(), "started before the swap");
    }
    // The episode goes on on the version it began on; the swarm's next
    // episode starts on the new one.
    let mut c = svc.client().await;
    let t = &sim_ticks("f0", "e", 2, 0)[1];
    let resp = c.act(request(t)).await.unwrap().into_inner();
    assert_eq!(resp.model_version, serving(), "pinned to its episode");
    assert_eq!(resp.mode, pb::SwarmMode::Normal as i32);
    assert_eq!(resp.window_fill, 2);
    let t = &sim_ticks("f0", "e2", 1, 0)[0];
    let resp = c.act(request(t)).await.unwrap().into_inner();
    assert_eq!(resp.model_version, "v2");
    assert_eq!(resp.window_fill, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_answer_names_its_version_across_reloads_and_none_fails() {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::Arc;
    let svc = start_with_admin(ServiceConfig::default()).await;
    let tmp = TempDir::new("every");
    let dirs: Vec<_> = (0..3)
        .map(|i| {
            let d = tmp.join(&format!("v{i}"));
            write_checkpoint(&d, &format!("r{i}"), 20 + i);
            d
        })
        .collect();
    let mut c = svc.client().await;
    // Short episodes, so new ones keep starting on whatever serves.
    let ticks: Vec<_> = sim_ticks("every", "e", 3000, 9)
        .into_iter()
        .map(|mut t| {
            t.episode_id = format!("e{}", t.tick / 20);
            t.tick %= 20;
            t
        })
        .collect();
    // The driver calls back to back until the loads are done (and twice
    // more); `loading` is up while a load is in progress, and the calls
    // that start while it is up are counted, so overlap is measured, not
    // hoped for.
    let loading = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicBool::new(false));
    let overlapped = Arc::new(AtomicUsize::new(0));
    let (first_tx, first_rx) = tokio::sync::oneshot::channel();
    let driver = {
        let (loading, done, overlapped) = (loading.clone(), done.clone(), overlapped.clone());
        tokio::spawn(async move {
            let mut seen = Vec::new();
            let mut first = Some(first_tx);
            let mut after = 0;
            for t in &ticks {
                let during = loading.load(Ordering::Acquire);
                let r = c.act(request(t)).await.expect("no call fails").into_inner();
                if during {
                    overlapped.fetch_add(1, Ordering::AcqRel);
                }
                assert!(!r.model_version.is_empty());
                seen.push(r.model_version);
                if let Some(tx) = first.take() {
                    let _ = tx.send(());
                }
                if done.load(Ordering::Acquire) {
                    after += 1;
                    if after > 2 {
                        return seen;
                    }
                }
            }
            panic!("the loads outlasted {} calls", ticks.len());
        })
    };
    first_rx.await.unwrap();
    for d in &dirs {
        loading.store(true, Ordering::Release);
        load_path(&svc, d).await.unwrap();
        loading.store(false, Ordering::Release);
    }
    done.store(true, Ordering::Release);
    let seen = driver.await.unwrap();
    let serving = serving();
    let allowed = [serving.as_str(), "r0", "r1", "r2"];
    assert!(
        seen.iter().all(|v| allowed.contains(&v.as_str())),
        "{seen:?}"
    );
    // Versions only move forward along the loads.
    let order: Vec<usize> = seen
        .iter()
        .map(|v| allowed.iter().position(|a| a == v).unwrap())
        .collect();
    assert!(order.windows(2).all(|w| w[0] <= w[1]), "{seen:?}");
    assert_eq!(seen.first().map(String::as_str), Some(serving.as_str()));
    assert!(
        overlapped.load(Ordering::Acquire) > 0,
        "no call started while a load was in progress ({} calls)",
        seen.len()
    );
    assert_eq!(svc.app.version(), "r2");
}

/// The bundled architecture with half its window and the default doctrine
/// in place of the tuned one: a new encoding for the live sessions.
fn other_encoding(dir: &std::path::Path, version: &str) {
    let mut cfg = default_config();
    cfg.actor.window /= 2;
    assert_ne!(cfg.tactics.doctrine, domain::tactics::Doctrine::default());
    cfg.tactics.doctrine = domain::tactics::Doctrine::default();
    let vm = policy::checkpoint::seeded_weights(&cfg, 5).unwrap();
    policy::checkpoint::save(dir, Manifest::new(version, cfg), &vm).unwrap();
}

/// A service with `cfg` and, beside it, a checkpoint of another encoding
/// ("half-window") ready to load.
async fn with_another_encoding(
    cfg: ServiceConfig,
    tag: &str,
) -> (tests::Running, TempDir, std::path::PathBuf) {
    let svc = start_with_admin(cfg).await;
    let tmp = TempDir::new(tag);
    let dir = tmp.join("half");
    other_encoding(&dir, "half-window");
    (svc, tmp, dir)
}

async fn versions(svc: &tests::Running) -> Vec<(String, bool, bool, u64)> {
    svc.versions()
        .await
        .into_iter()
        .map(|v| (v.version, v.serving, v.kept, v.live_sessions))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_window_and_doctrine_load_while_episodes_run_on_their_own_version() {
    // One version kept: the old one stays in memory only for its episodes.
    let cfg = ServiceConfig {
        keep_versions: 1,
        ..ServiceConfig::default()
    };
    let (svc, _tmp, dir) = with_another_encoding(cfg, "encoding").await;
    let (old, window) = (serving(), default_config().actor.window);
    let mut c = svc.client().await;
    let episodes: Vec<_> = (0..6)
        .map(|s| sim_ticks(&format!("live{s}"), "e", 3 * window, s))
        .collect();
    for ticks in &episodes {
        for t in &ticks[..window] {
            let r = c.act(request(t)).await.unwrap().into_inner();
            assert_eq!(r.mode, pb::SwarmMode::Normal as i32);
        }
    }
    let r = load_path(&svc, &dir).await.expect("a new encoding loads");
    assert_eq!(
        (r.version.as_str(), r.previous_version.as_str()),
        ("half-window", old.as_str())
    );
    assert_eq!(
        versions(&svc).await,
        vec![
            ("half-window".into(), true, true, 0),
            (old.clone(), false, false, 6)
        ]
    );
    // The live episodes finish on their version, the window full; a new
    // episode starts on the new one, within its window.
    for ticks in &episodes {
        for t in &ticks[window..] {
            let r = c.act(request(t)).await.expect("no call fails").into_inner();
            assert_eq!(r.mode, pb::SwarmMode::Normal as i32);
            assert_eq!(r.model_version, old, "pinned to its episode");
            assert_eq!(r.window_fill as usize, window);
        }
    }
    let fresh = sim_ticks("new", "e", window, 9);
    for t in &fresh {
        let r = c.act(request(t)).await.unwrap().into_inner();
        assert_eq!(r.model_version, "half-window");
        assert!(r.window_fill as usize <= window / 2, "{}", r.window_fill);
    }
    // A swarm's next episode takes the new version.
    let next = &sim_ticks("live0", "e2", 1, 0)[0];
    let r = c.act(request(next)).await.unwrap().into_inner();
    assert_eq!(r.model_version, "half-window");
    // The old version leaves memory with its last episode.
    for s in 1..6 {
        let r = c
            .end_episode(pb::EndEpisodeRequest {
                swarm_id: format!("live{s}"),
                episode_id: "e".into(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.ticks as usize, 3 * window);
        let left = versions(&svc).await;
        if s < 5 {
            assert_eq!(left[1], (old.clone(), false, false, 5 - s as u64));
        } else {
            assert_eq!(left, vec![("half-window".into(), true, true, 2)]);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_the_drain_bound_episodes_move_to_the_serving_version_with_an_alert() {
    let cfg = ServiceConfig {
        version_drain_s: 0.3,
        ..ServiceConfig::default()
    };
    let (svc, _tmp, dir) = with_another_encoding(cfg, "drain").await;
    let (old, window) = (serving(), default_config().actor.window);
    let mut alerts = svc
        .admin()
        .await
        .watch_alerts(admin_request(admin::WatchAlertsRequest {}))
        .await
        .unwrap()
        .into_inner();
    let mut c = svc.client().await;
    let ticks = sim_ticks("slow", "e", 2 * window, 4);
    for t in &ticks[..window] {
        c.act(request(t)).await.unwrap();
    }
    load_path(&svc, &dir).await.unwrap();
    let a = alerts.message().await.unwrap().unwrap();
    assert_eq!(a.kind, admin::AlertKind::VersionChanged as i32);
    let r = c.act(request(&ticks[window])).await.unwrap().into_inner();
    assert_eq!(r.model_version, old, "within the bound");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let r = c
        .act(request(&ticks[window + 1]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (r.model_version.as_str(), r.mode, r.window_fill),
        ("half-window", pb::SwarmMode::Normal as i32, 1),
        "moved, its window restarted"
    );
    let a = alerts.message().await.unwrap().unwrap();
    assert_eq!(a.kind, admin::AlertKind::VersionDrained as i32);
    assert!(
        a.message.contains(&old) && a.message.contains("half-window"),
        "{}",
        a.message
    );
    // The episode's guard was kept: its tick numbers must still increase.
    let err = c.act(request(&ticks[0])).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    let r = c
        .act(request(&ticks[window + 2]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (r.model_version.as_str(), r.window_fill),
        ("half-window", 2)
    );
    assert_eq!(
        versions(&svc).await[1],
        (old, false, true, 0),
        "kept for rollback, no episode on it"
    );
}
