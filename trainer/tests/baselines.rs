//! The baseline learners of `trainer tables` as whole runs of `train::run`,
//! shrunk: MAPPO (on-policy PPO rounds), GNN-AC and MADDPG (off-policy
//! actor-critic from seeded weights) and QMIX (value-based, a discrete head)
//! each train, stop at their budget, leave a servable checkpoint of their
//! architecture, and a run resumed trains on from where it stopped (a
//! finished one no further).

use trainer::train::{self, Rollouts, RunLength, RunOptions, TrainerState};
use trainer::TrainConfig;

fn options(config: TrainConfig, out: &std::path::Path) -> RunOptions {
    RunOptions {
        config,
        out: out.to_path_buf(),
        seed: 7,
        resume: None,
        init_from: None,
        episodes_dir: None,
        command: "trainer train (baselines test)".into(),
        progress: false,
        push: None,
        rollouts: Rollouts::Simulator,
        length: RunLength::default(),
    }
}

/// An off-policy preset shrunk to seconds: 2 warm-start episodes, 2 envs,
/// batches of 4 segments of 8 ticks, 1 evaluation episode.
fn shrunk(preset: &str) -> TrainConfig {
    let mut cfg = TrainConfig::preset(preset).unwrap();
    cfg.data.warmup_episodes = 2;
    cfg.data.envs = 2;
    cfg.algorithm.batch = 32;
    cfg.algorithm.segment = 8;
    cfg.schedule.eval_episodes = 1;
    cfg
}

/// The update count of each evaluation in a run's `eval.jsonl`, in order.
fn evaluated_updates(out: &std::path::Path) -> Vec<u64> {
    std::fs::read_to_string(out.join("eval.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["update"]
                .as_u64()
                .unwrap()
        })
        .collect()
}

fn state(ck: &std::path::Path) -> TrainerState {
    serde_json::from_slice(&std::fs::read(ck.join(train::STATE_JSON)).unwrap()).unwrap()
}

#[test]
fn mappo_runs_rounds_until_its_env_steps_are_spent_and_resumes_finished() {
    let root = tempfile::tempdir().unwrap();
    let mut cfg = TrainConfig::preset("mappo").unwrap();
    cfg.data.warmup_episodes = 2;
    cfg.schedule.eval_episodes = 1;
    cfg.schedule.eval_every = 1_000_000;
    let p = cfg.method.ppo_mut().unwrap();
    p.episodes_per_round = 2;
    p.epochs = 1;
    p.minibatch_segments = 8;
    // Past the warm start's two episodes: at least one round.
    cfg.schedule.env_steps = 3_000;
    let out = root.path().join("mappo");
    let last = train::run(options(cfg.clone(), &out)).unwrap();
    let s = state(&last);
    assert!(s.finished(), "{s:?}");
    assert!(s.env_steps >= 3_000 && s.updates > 0, "{s:?}");
    assert!(s.train_s > 0.0);
    let manifest = policy::checkpoint::read_manifest(&last).unwrap();
    assert_eq!(manifest.config.ablation, cfg.model.ablation);
    assert!(
        manifest.version.starts_with("mappo-"),
        "{}",
        manifest.version
    );
    policy::checkpoint::load(&last, &candle_core::Device::Cpu).unwrap();

    let rounds = std::fs::read_to_string(out.join("ppo.csv")).unwrap();
    let rows: Vec<Vec<f64>> = rounds
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert!(!rows.is_empty(), "{rounds}");
    for r in &rows {
        // policy loss, value loss, entropy, kl, clip fraction all finite;
        // one epoch of PPO starts at ratio 1 and stays near it.
        assert!(r[4..10].iter().all(|x| x.is_finite()), "{r:?}");
        assert!(r[7].abs() < 0.05 && (0.0..=1.0).contains(&r[8]), "{r:?}");
    }
    // Every training episode is the policy's (no demonstrations, no labels).
    let episodes = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    assert!(
        episodes
            .lines()
            .skip(1)
            .all(|l| l.split(',').nth(3) == Some("policy")),
        "{episodes}"
    );

    let before = evaluated_updates(&out);
    let mut again = options(cfg, &out);
    again.resume = Some(last.clone());
    let resumed = train::run(again).unwrap();
    assert_eq!(
        state(&resumed).updates,
        s.updates,
        "a finished run trained on"
    );
    // The checkpoint it resumed from is not evaluated (or written) again.
    assert_eq!(evaluated_updates(&out), before);
}

/// GNN-AC and MADDPG: the off-policy actor-critic from seeded weights
/// (MADDPG's deterministic actor exploring with fixed noise, its critics
/// MLPs on the joint observation), no cloning phase before it.
#[test]
fn off_policy_baselines_learn_without_cloning_until_their_updates_are_spent() {
    for preset in ["gnn-ac", "maddpg"] {
        let root = tempfile::tempdir().unwrap();
        let mut cfg = shrunk(preset);
        cfg.method.actor_critic_mut().unwrap().critic_warmup_updates = 2;
        cfg.schedule.updates = 4;
        let out = root.path().join(preset);
        let last = train::run(options(cfg.clone(), &out)).unwrap();
        let s = state(&last);
        assert!(s.finished() && s.updates == 4, "{preset}: {s:?}");
        let manifest = policy::checkpoint::read_manifest(&last).unwrap();
        assert_eq!(manifest.config.ablation, cfg.model.ablation);
        policy::checkpoint::load(&last, &candle_core::Device::Cpu).unwrap();
        let evals = std::fs::read_to_string(out.join("eval.jsonl")).unwrap();
        let first: serde_json::Value = serde_json::from_str(evals.lines().next().unwrap()).unwrap();
        assert_eq!(first["update"], 0, "{preset}: {evals}");
        // The actor moved after the critics' warm-up.
        let weights = |dir: &std::path::Path| {
            std::fs::read(dir.join(policy::checkpoint::WEIGHTS_FILE)).unwrap()
        };
        let first = out.join("checkpoints").join("step-0000000");
        assert_ne!(
            weights(&first),
            weights(&last),
            "{preset}: the actor never moved"
        );
        let critic = candle_core::safetensors::load(
            last.join(train::STATE_TENSORS),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let joint = critic.keys().any(|k| k.starts_with("critic0.joint."));
        assert_eq!(
            joint,
            preset == "maddpg",
            "{preset}: the critic's state encoder"
        );
    }
}

/// QMIX: the policy's discrete head learned by TD on the mixed utilities,
/// from seeded weights; the checkpoint acts at grid points, and the
/// trainer state carries the mixer and both targets, which a resumed run
/// reads back.
#[test]
fn qmix_learns_a_discrete_head_and_resumes_its_mixer_and_targets() {
    let root = tempfile::tempdir().unwrap();
    let mut cfg = shrunk("qmix");
    cfg.schedule.updates = 6;
    cfg.schedule.eval_every = 3;
    cfg.method.qmix_mut().unwrap().target_every = 2;
    let out = root.path().join("qmix");
    let last = train::run(options(cfg.clone(), &out)).unwrap();
    let s = state(&last);
    assert!(s.finished() && s.updates == 6, "{s:?}");
    let manifest = policy::checkpoint::read_manifest(&last).unwrap();
    assert_eq!(manifest.config.action_head, cfg.model.action_head);
    assert!(
        manifest.version.starts_with("qmix-"),
        "{}",
        manifest.version
    );

    // The checkpoint serves: its deterministic actions are grid points.
    let ck = policy::checkpoint::load(&last, &candle_core::Device::Cpu).unwrap();
    let scenario = sim::Preset::from_name(&cfg.scenario).unwrap().config();
    let env = sim::env::Env::new(scenario, 3).unwrap();
    let mut swarm = policy::state::SwarmState::new(&ck.policy, env.observation().escorts.len());
    swarm.observe(env.observation()).unwrap();
    let actions = ck
        .policy
        .act_batch(&mut [&mut swarm], policy::state::ActionMode::Deterministic)
        .unwrap()
        .remove(0);
    let head = cfg.model.action_head;
    for a in &actions {
        let i = head.grid_index(a.thrust, a.rudder).unwrap();
        assert_eq!(head.grid_action(i), Some((a.thrust, a.rudder)), "{a:?}");
    }

    // The utilities moved; the targets were refreshed at update 6.
    let weights = candle_core::safetensors::load(
        last.join(policy::checkpoint::WEIGHTS_FILE),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let first = candle_core::safetensors::load(
        out.join("checkpoints")
            .join("step-0000000")
            .join(policy::checkpoint::WEIGHTS_FILE),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let trainer_state =
        candle_core::safetensors::load(last.join(train::STATE_TENSORS), &candle_core::Device::Cpu)
            .unwrap();
    let differ = |a: &candle_core::Tensor, b: &candle_core::Tensor| {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let moved = weights
        .iter()
        .map(|(k, w)| differ(w, &first[k]))
        .fold(0f32, f32::max);
    assert!(moved > 0.0, "the utilities never moved");
    for (k, w) in &weights {
        let target = &trainer_state[&format!("target_policy.{k}")];
        assert_eq!(differ(w, target), 0.0, "target_policy.{k} is stale");
    }
    for prefix in ["mixer.", "target_mixer."] {
        assert!(
            trainer_state.keys().any(|k| k.starts_with(prefix)),
            "the trainer state lacks {prefix}*"
        );
    }

    // Resumed from the middle, it trains on to its budget.
    let mut again = options(cfg, &out);
    again.resume = Some(out.join("checkpoints").join("step-0000003"));
    let resumed = train::run(again).unwrap();
    assert_eq!(state(&resumed).updates, 6);
}

/// Why Table 4 has no "w/o GAT" row: under the `cpu` recipe (cloning, then
/// DAgger rounds, its updates ending with the last round) no update reads
/// the critic, so an MLP critic in place of the GAT one trains the same
/// policy, byte for byte.
#[test]
fn under_the_cloning_recipe_the_critic_kind_leaves_the_policy_unchanged() {
    let root = tempfile::tempdir().unwrap();
    let mut weights = Vec::new();
    for kind in [
        trainer::config::CriticKind::Gat,
        trainer::config::CriticKind::Mlp,
    ] {
        let mut cfg = shrunk("cpu");
        cfg.method.actor_critic_mut().unwrap().critic.kind = kind;
        cfg.data.pretrain_updates = 3;
        cfg.data.dagger_rounds = 1;
        cfg.data.dagger_episodes = 1;
        cfg.data.dagger_updates = 2;
        cfg.schedule.updates = 5;
        let out = root.path().join(format!("{kind:?}"));
        let last = train::run(options(cfg, &out)).unwrap();
        assert_eq!(state(&last).updates, 5, "{kind:?}");
        weights.push(std::fs::read(last.join(policy::checkpoint::WEIGHTS_FILE)).unwrap());
    }
    assert!(
        weights[0] == weights[1],
        "the critic's kind changed the policy"
    );
}

/// The `dagger` method (a method added through the seam, with no edit to
/// the driver): the cloning phases, then more cloning updates on the
/// aggregated replay while the policy's labelled rollouts keep landing in
/// it, to the budget; one evaluation per update count; its checkpoint
/// holds the actor's state only, since the method has no networks.
#[test]
fn dagger_clones_on_its_own_labelled_rollouts_to_its_budget() {
    let root = tempfile::tempdir().unwrap();
    let mut cfg = shrunk("dagger");
    cfg.data.pretrain_updates = 10;
    cfg.data.dagger_rounds = 1;
    cfg.data.dagger_episodes = 2;
    cfg.data.dagger_updates = 5;
    // Long enough steps between updates for learning-phase episodes to end.
    cfg.data.steps_per_update = 40;
    cfg.schedule.updates = 60;
    cfg.schedule.eval_every = 30;
    let out = root.path().join("dagger");
    let last = train::run(options(cfg, &out)).unwrap();
    let s = state(&last);
    assert!(s.finished() && s.updates == 60, "{s:?}");
    policy::checkpoint::load(&last, &candle_core::Device::Cpu).unwrap();

    // Checkpoints before the round, after its cloning, then every 30.
    assert_eq!(evaluated_updates(&out), [10, 15, 30, 60]);

    // Policy episodes kept arriving after the round's (update 15 on), and
    // the updates there were cloning updates (no critic).
    let episodes = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let later_policy = episodes
        .lines()
        .skip(1)
        .filter(|l| {
            let f: Vec<&str> = l.split(',').collect();
            f[1].parse::<u64>().unwrap() > 15 && f[3] == "policy"
        })
        .count();
    assert!(later_policy > 0, "{episodes}");
    let updates = std::fs::read_to_string(out.join("updates.csv")).unwrap();
    let row: Vec<f64> = updates
        .lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .map(|x| x.parse().unwrap())
                .collect::<Vec<f64>>()
        })
        .find(|r| r[0] == 50.0)
        .unwrap_or_else(|| panic!("no row at update 50: {updates}"));
    // A cloning loss (a likelihood, so of either sign), no critic loss.
    assert!(
        row[5] != 0.0 && row[5].is_finite() && row[3] == 0.0,
        "{row:?}"
    );

    let tensors =
        candle_core::safetensors::load(last.join(train::STATE_TENSORS), &candle_core::Device::Cpu)
            .unwrap();
    assert!(!tensors.is_empty());
    assert!(
        tensors.keys().all(|k| k.starts_with("adam_actor.")),
        "{:?}",
        tensors.keys().collect::<Vec<_>>()
    );
    assert_eq!(s.optimizer_steps.1, 0, "{s:?}");
}

/// A cloning run stopped in its DAgger rounds (here: resumed from the
/// checkpoint before its first round) plays and clones the rounds it had
/// not finished, then stops at its budget, rather than spending the rest
/// of its updates on the method's own learning.
#[test]
fn a_run_resumed_in_its_dagger_rounds_finishes_them() {
    let root = tempfile::tempdir().unwrap();
    let mut cfg = shrunk("cpu");
    cfg.data.pretrain_updates = 10;
    cfg.data.dagger_rounds = 2;
    cfg.data.dagger_episodes = 2;
    cfg.data.dagger_updates = 5;
    cfg.schedule.updates = 20;
    cfg.schedule.eval_every = 1000;
    let whole = root.path().join("whole");
    train::run(options(cfg.clone(), &whole)).unwrap();
    assert_eq!(evaluated_updates(&whole), [10, 15, 20]);

    // The checkpoint before the first round, in a run directory of its own.
    let cut = root.path().join("cut");
    let step = cut.join("checkpoints").join("step-0000010");
    std::fs::create_dir_all(&step).unwrap();
    for e in std::fs::read_dir(whole.join("checkpoints").join("step-0000010")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), step.join(e.file_name())).unwrap();
    }
    std::os::unix::fs::symlink("checkpoints/step-0000010", cut.join("best")).unwrap();
    let mut again = options(cfg, &cut);
    again.resume = Some(step.clone());
    let last = train::run(again).unwrap();
    assert!(state(&last).finished());
    assert_eq!(state(&last).updates, 20);
    assert_eq!(
        evaluated_updates(&cut),
        [15, 20],
        "checkpoints after each round's cloning"
    );
    // Its episodes are the two rounds' labelled policy episodes, played at
    // updates 10 and 15: no teacher rollouts of the method's learning.
    let episodes = std::fs::read_to_string(cut.join("episodes.csv")).unwrap();
    let played: Vec<(String, String)> = episodes
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[1].to_string(), f[3].to_string())
        })
        .collect();
    let want: Vec<(String, String)> = ["10", "10", "15", "15"]
        .iter()
        .map(|u| (u.to_string(), "policy".to_string()))
        .collect();
    assert_eq!(played, want, "{episodes}");

    // `best` is the best of every evaluation, the one before the resume
    // included (the first of equals).
    let overall = |dir: &std::path::Path| {
        policy::checkpoint::read_manifest(dir).unwrap().eval["win_rate.overall"]
    };
    let mut expected = (10, overall(&step));
    for u in [15u64, 20] {
        let w = overall(&cut.join("checkpoints").join(format!("step-{u:07}")));
        if w > expected.1 {
            expected = (u, w);
        }
    }
    assert_eq!(
        std::fs::read_link(cut.join("best")).unwrap(),
        std::path::PathBuf::from(format!("checkpoints/step-{:07}", expected.0))
    );
}
