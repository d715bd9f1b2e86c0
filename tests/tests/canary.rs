//! The canary over real gRPC, with real episodes: the simulator's escorts
//! steered by the service's answers, each episode ended with its outcome. A
//! worse checkpoint (untrained weights) is rolled back by itself, and the
//! swarms outside its share never see it; a copy of the serving weights
//! under a new version is promoted; bad policies, a second canary and other
//! version changes while one runs are refused; a restart mid-canary serves
//! the configured checkpoint and runs no canary.

use std::collections::{BTreeSet, HashMap};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use proto::admin::v1 as admin;
use proto::policy::v1 as pb;
use service::config::ServiceConfig;
use tests::{admin_request, load_canary, load_path, start_with_admin, write_checkpoint, TempDir};
use tonic::Code;

const SHARE: f64 = 0.5;

/// One episode: the versions that answered it, and whether a canary was
/// running both before and after its first answer (so it began during it).
type Episode = (BTreeSet<String>, bool);

/// Episodes of one swarm.
type Episodes = Vec<Episode>;

fn canary_running(app: &service::app::App) -> bool {
    app.canary()
        .is_some_and(|r| r.phase == service::canary::Phase::Running)
}

/// Plays real 4v3 episodes on `swarms` swarms at once until `stop` is set
/// (checked between episodes) or `most` episodes each; every call must
/// succeed. Returns each swarm's episodes.
async fn play(
    svc: &tests::Running,
    swarms: usize,
    most: usize,
    stop: Arc<AtomicBool>,
) -> HashMap<String, Episodes> {
    let mut tasks = Vec::new();
    for s in 0..swarms {
        let mut c = svc.client().await;
        let stop = stop.clone();
        let app = svc.app.clone();
        tasks.push(tokio::spawn(async move {
            let swarm = format!("canary-swarm-{s}");
            let mut episodes = Vec::new();
            for e in 0..most {
                if stop.load(Ordering::Acquire) {
                    break;
                }
                let seed = sim::episode_seed(77, (s * 1000 + e) as u64);
                let mut seen = BTreeSet::new();
                let mut during = canary_running(&app);
                tests::play_episode(&mut c, &swarm, &format!("e{e}"), seed, |r| {
                    if seen.is_empty() {
                        during &= canary_running(&app);
                    }
                    seen.insert(r.model_version.clone());
                })
                .await;
                episodes.push((seen, during));
            }
            (swarm, episodes)
        }));
    }
    let mut out = HashMap::new();
    for t in tasks {
        let (swarm, episodes) = t.await.unwrap();
        out.insert(swarm, episodes);
    }
    out
}

fn policy(guards: &[(&str, f64)], min_episodes: u64) -> admin::CanaryPolicy {
    admin::CanaryPolicy {
        share: SHARE,
        min_episodes,
        guards: guards
            .iter()
            .map(|(m, d)| admin::CanaryGuard {
                metric: m.to_string(),
                max_degradation: *d,
            })
            .collect(),
        max_duration_s: 600.0,
        ..Default::default()
    }
}

async fn canary_status(svc: &tests::Running) -> Result<admin::CanaryStatus, tonic::Status> {
    svc.admin()
        .await
        .get_canary(admin_request(admin::GetCanaryRequest {}))
        .await
        .map(|r| r.into_inner())
}

/// Plays until the canary is decided (polled every 200 ms), then returns
/// the status and what the swarms saw.
async fn until_decided(
    svc: &tests::Running,
    swarms: usize,
) -> (admin::CanaryStatus, HashMap<String, Episodes>) {
    let stop = Arc::new(AtomicBool::new(false));
    let watcher = {
        let stop = stop.clone();
        let app = svc.app.clone();
        tokio::spawn(async move {
            while canary_running(&app) {
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            stop.store(true, Ordering::Release);
        })
    };
    let seen = play(svc, swarms, 400, stop).await;
    watcher.abort();
    (canary_status(svc).await.unwrap(), seen)
}

/// Every episode answered by one version; of those begun while the canary
/// ran, the swarms outside the share's only by `incumbent` and those inside
/// only by `candidate`; those begun after, by `decided`.
fn check_arms(seen: &HashMap<String, Episodes>, incumbent: &str, candidate: &str, decided: &str) {
    let mut during = [0, 0];
    for (swarm, episodes) in seen {
        let inside = service::canary::in_canary(swarm, SHARE);
        for (i, (versions, began_during)) in episodes.iter().enumerate() {
            assert_eq!(versions.len(), 1, "{swarm} episode {i}: {versions:?}");
            let v = versions.first().unwrap().as_str();
            if *began_during {
                let want = if inside { candidate } else { incumbent };
                assert_eq!(v, want, "{swarm} (inside the share: {inside}) episode {i}");
                during[usize::from(inside)] += 1;
            } else if i > 0 && !episodes[i - 1].1 {
                assert_eq!(v, decided, "{swarm} episode {i}, after the decision");
            }
        }
    }
    assert!(
        during[0] > 0 && during[1] > 0,
        "episodes during the canary: {during:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worse_checkpoint_is_rolled_back_by_itself_and_only_its_share_saw_it() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    let incumbent = tests::default_version();
    let tmp = TempDir::new("canary-worse");
    let worse = tmp.join("worse");
    write_checkpoint(&worse, "untrained", 3);
    let r = load_canary(
        &svc,
        &worse,
        Some(policy(&[("episode_lost", 0.1), ("hvu_damage", 0.1)], 6)),
    )
    .await
    .unwrap();
    assert!(r.canary);
    assert_eq!(svc.app.version(), incumbent, "the incumbent still serves");
    let (status, seen) = until_decided(&svc, 8).await;
    assert_eq!(
        status.phase,
        admin::CanaryPhase::RolledBack as i32,
        "{status:?}"
    );
    assert!(
        status.reason.contains("lower bound") && status.candidate_episodes >= 1,
        "{}",
        status.reason
    );
    check_arms(&seen, &incumbent, "untrained", &incumbent);
    assert_eq!(svc.app.version(), incumbent);
    // Withdrawn: the next episodes are the incumbent's, whatever the swarm.
    let again = play(&svc, 4, 1, Arc::new(AtomicBool::new(false))).await;
    for episodes in again.values() {
        assert_eq!(episodes[0].0, BTreeSet::from([incumbent.clone()]));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_serving_weights_under_a_new_version_are_promoted() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    let incumbent = tests::default_version();
    let tmp = TempDir::new("canary-equal");
    let same = tmp.join("same");
    tests::copy_bundled_as(&same, "same-weights");
    load_canary(
        &svc,
        &same,
        Some(policy(&[("episode_lost", 0.4), ("fallback_share", 0.2)], 8)),
    )
    .await
    .unwrap();
    let (status, seen) = until_decided(&svc, 8).await;
    assert_eq!(
        status.phase,
        admin::CanaryPhase::Promoted as i32,
        "{status:?}"
    );
    assert!(status.candidate_episodes >= 8 && status.incumbent_episodes >= 8);
    check_arms(&seen, &incumbent, "same-weights", "same-weights");
    assert_eq!(svc.app.version(), "same-weights", "serves everyone now");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_policies_and_changes_during_a_canary_are_refused_and_a_restart_drops_it() {
    let cfg = ServiceConfig::default();
    let svc = start_with_admin(cfg.clone()).await;
    let tmp = TempDir::new("canary-refused");
    let cand = tmp.join("cand");
    write_checkpoint(&cand, "cand", 4);
    let other = tmp.join("other");
    write_checkpoint(&other, "other", 5);
    let good = policy(&[("episode_lost", 0.1)], 10);
    for (p, field) in [
        (
            admin::CanaryPolicy {
                share: 0.0,
                ..good.clone()
            },
            "canary.share",
        ),
        (
            admin::CanaryPolicy {
                share: 1.5,
                ..good.clone()
            },
            "canary.share",
        ),
        (
            admin::CanaryPolicy {
                alpha: 0.5,
                ..good.clone()
            },
            "canary.alpha",
        ),
        (
            admin::CanaryPolicy {
                beta: -0.1,
                ..good.clone()
            },
            "canary.beta",
        ),
        (
            policy(&[("latency_p99", 0.1)], 10),
            "canary.guards[0].metric",
        ),
        (policy(&[("episode_lost", 1.5)], 10), "max_degradation"),
    ] {
        let err = load_canary(&svc, &cand, Some(p)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(err.message().contains(field), "{field}: {}", err.message());
    }
    let mut a = svc.admin().await;
    let none = a
        .control_canary(admin_request(admin::ControlCanaryRequest {
            action: admin::CanaryAction::Promote as i32,
            ..Default::default()
        }))
        .await
        .unwrap_err();
    assert_eq!(none.code(), Code::FailedPrecondition, "{none:?}");
    assert_eq!(
        canary_status(&svc).await.unwrap_err().code(),
        Code::NotFound
    );

    load_canary(&svc, &cand, Some(good.clone())).await.unwrap();
    let listed: Vec<_> = svc
        .versions()
        .await
        .into_iter()
        .map(|v| (v.version, v.serving, v.canary_candidate))
        .collect();
    assert_eq!(
        listed,
        vec![
            ("cand".to_string(), false, true),
            (tests::default_version(), true, false)
        ]
    );
    for (what, err) in [
        (
            "a second canary",
            load_canary(&svc, &other, Some(good.clone()))
                .await
                .unwrap_err(),
        ),
        ("a load", load_path(&svc, &other).await.unwrap_err()),
        (
            "a rollback",
            a.rollback(admin_request(admin::RollbackRequest::default()))
                .await
                .unwrap_err(),
        ),
    ] {
        assert_eq!(err.code(), Code::FailedPrecondition, "{what}: {err:?}");
        assert!(
            err.message().contains("canary of cand"),
            "{what}: {}",
            err.message()
        );
    }
    let bad_outcome = svc
        .client()
        .await
        .end_episode(pb::EndEpisodeRequest {
            swarm_id: "s".into(),
            episode_id: "e".into(),
            outcome: 9,
        })
        .await
        .unwrap_err();
    assert_eq!(bad_outcome.code(), Code::InvalidArgument);
    assert!(bad_outcome.message().contains("outcome"));
    let extended = a
        .control_canary(admin_request(admin::ControlCanaryRequest {
            action: admin::CanaryAction::Extend as i32,
            extend_s: 60.0,
            reason: "more evidence".into(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert!(extended.left_s > 600.0, "{extended:?}");

    // A restart mid-canary: the configured checkpoint serves every swarm
    // and no canary runs (the state is not persisted).
    svc.stop().await.unwrap();
    let svc = start_with_admin(cfg).await;
    assert_eq!(svc.app.version(), tests::default_version());
    assert_eq!(
        canary_status(&svc).await.unwrap_err().code(),
        Code::NotFound
    );
    let seen = play(&svc, 4, 1, Arc::new(AtomicBool::new(false))).await;
    for episodes in seen.values() {
        assert_eq!(episodes[0].0, BTreeSet::from([tests::default_version()]));
    }
    // An operator's abort: the candidate is withdrawn.
    load_canary(&svc, &cand, Some(good)).await.unwrap();
    let aborted = svc
        .admin()
        .await
        .control_canary(admin_request(admin::ControlCanaryRequest {
            action: admin::CanaryAction::Abort as i32,
            extend_s: 0.0,
            reason: "by hand".into(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(aborted.phase, admin::CanaryPhase::Aborted as i32);
    assert!(aborted.reason.contains("by hand"));
    assert_eq!(svc.app.version(), tests::default_version());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_trainers_push_can_go_in_as_a_canary() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    let tmp = TempDir::new("canary-push");
    let dir = tmp.join("pushed");
    write_checkpoint(&dir, "pushed", 6);
    let mut target = trainer::push::PushTarget::new(
        &format!("http://{}", svc.admin_addr.unwrap()),
        tests::ADMIN_TOKEN,
        None,
    )
    .unwrap();
    target.canary = Some(admin::CanaryPolicy {
        share: 0.25,
        ..Default::default()
    });
    let mut pusher = trainer::push::Pusher::new(target);
    let report = tokio::task::spawn_blocking(move || pusher.push(&dir, "pushed"))
        .await
        .unwrap();
    assert!(report.ok(), "{report:?}");
    let status = canary_status(&svc).await.unwrap();
    assert_eq!(
        (
            status.candidate_version.as_str(),
            status.phase,
            status.policy.unwrap().share
        ),
        ("pushed", admin::CanaryPhase::Running as i32, 0.25)
    );
    assert_eq!(svc.app.version(), tests::default_version());
}
