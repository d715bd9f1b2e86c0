//! The watched checkpoint directory: only completely written checkpoints
//! are loaded. A save in progress (or one whose writer was killed, leaving
//! its hidden temporary directory behind) and a directory still being
//! copied in are never loaded; a complete checkpoint is.

use std::time::Duration;

use policy::checkpoint::{MANIFEST_FILE, WEIGHTS_FILE};
use service::config::ServiceConfig;
use tests::{eventually, start, write_checkpoint, TempDir};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_completely_written_checkpoints_are_loaded() {
    let tmp = TempDir::new("watch");
    let root = tmp.join("watched");
    std::fs::create_dir(&root).unwrap();
    let svc = start(ServiceConfig {
        watch_dir: Some(root.clone()),
        watch_interval_ms: 20,
        ..ServiceConfig::default()
    })
    .await;
    let good = tmp.join("source");
    write_checkpoint(&good, "w2", 2);
    let weights = std::fs::read(good.join(WEIGHTS_FILE)).unwrap();
    let manifest = std::fs::read(good.join(MANIFEST_FILE)).unwrap();

    // A writer killed mid-save leaves only its hidden temporary directory
    // (`checkpoint::save` writes there before its atomic rename).
    let killed = root.join(".w3.tmp-4242-1");
    std::fs::create_dir(&killed).unwrap();
    std::fs::write(killed.join(WEIGHTS_FILE), &weights[..weights.len() / 3]).unwrap();
    // A hidden directory that is complete is ignored as well.
    write_checkpoint(&root.join(".w4.tmp-4242-2"), "w4", 4);
    // A checkpoint being copied in (`cp -r`, not a rename): the manifest is
    // there, the weights only partly.
    let partial = root.join("w5");
    std::fs::create_dir(&partial).unwrap();
    std::fs::write(partial.join(MANIFEST_FILE), &manifest).unwrap();
    std::fs::write(partial.join(WEIGHTS_FILE), &weights[..weights.len() / 2]).unwrap();

    // Five whole polls later the old version still serves: none of them
    // loaded (the count is the watcher's own, so a watcher that never
    // polled fails here instead of passing).
    let polled = svc.app.watch_polls();
    assert!(
        eventually(Duration::from_secs(20), || svc.app.watch_polls()
            >= polled + 5)
        .await,
        "the watcher polled {} times",
        svc.app.watch_polls() - polled
    );
    assert_eq!(svc.app.version(), tests::default_version());
    let versions: Vec<_> = svc
        .app
        .models()
        .list()
        .into_iter()
        .map(|l| l.meta.version)
        .collect();
    assert_eq!(versions, vec![tests::default_version()]);

    // When the copy completes, the checkpoint is loaded.
    std::fs::write(partial.join(WEIGHTS_FILE), &weights).unwrap();
    assert!(
        eventually(Duration::from_secs(20), || svc.app.version() == "w2").await,
        "serving {}",
        svc.app.version()
    );
    // A complete checkpoint renamed into place is loaded too.
    write_checkpoint(&root.join("w6"), "w6", 6);
    assert!(eventually(Duration::from_secs(20), || svc.app.version() == "w6").await);
}
