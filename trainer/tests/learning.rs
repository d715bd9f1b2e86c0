//! The learning step's correctness: every trainable tensor gets a gradient,
//! the GAT and the Q head agree with finite differences, losses fall on a
//! fixed batch, Polyak averaging, an exact resume from saved state, and the
//! training forward equals the service's acting path tick for tick, and
//! DAgger labels that are the scripted escort's answers on the policy's own
//! states.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use policy::encoding::TickEncoder;
use policy::nn::Pass;
use policy::state::{ActionMode, SwarmState};
use sim::Opponent;
use sim::{EscortController, Preset, ScriptedEscort};
use trainer::critic::{Critic, GatLayer};
use trainer::learner::actor_critic::ActorCritic;
use trainer::learner::qmix::Qmix;
use trainer::learner::{Batch, Learner, Step};
use trainer::replay::{Replay, Source, StoredEpisode};
use trainer::TrainConfig;

/// `ticks` steps of a scripted 4v3 episode against the pack tactic, recorded
/// as the trainer records rollouts.
fn scripted_episode(seed: u64, ticks: usize) -> (StoredEpisode, Vec<domain::SwarmTick>) {
    let opponent = Opponent::parse_list("pack").unwrap()[0];
    let cfg = opponent.scenario(Preset::V4v3);
    let mut env = sim::Env::new(cfg.clone(), seed).unwrap();
    let mut ctrl = ScriptedEscort::new(&cfg);
    let mut encoder = TickEncoder::new(&TrainConfig::preset("cpu").unwrap().model.tactics);
    let mut raw = vec![env.observation().clone()];
    let mut features = vec![encoder.encode(env.observation())];
    let (mut actions, mut rewards) = (Vec::new(), Vec::new());
    for _ in 0..ticks {
        let a = ctrl.act(env.observation());
        actions.extend(a.iter().flat_map(|a| [a.thrust, a.rudder]));
        let r = env.step(&a);
        rewards.push(r.reward);
        raw.push(env.observation().clone());
        features.push(encoder.encode(env.observation()));
        if r.done {
            break;
        }
    }
    let ep = StoredEpisode {
        ticks: features,
        actions,
        rewards,
        terminal: false,
        source: Source::Demonstration,
        escorts: cfg.num_escorts,
        labels: None,
    };
    (ep, raw)
}

fn small_config() -> TrainConfig {
    let mut cfg = TrainConfig::preset("cpu").unwrap();
    cfg.algorithm.batch = 32;
    cfg.algorithm.segment = 8;
    cfg
}

fn replay_of(episodes: usize, ticks: usize) -> Replay {
    let mut replay = Replay::new(1 << 20, 1 << 30);
    for k in 0..episodes {
        replay
            .push(scripted_episode(11 + k as u64, ticks).0)
            .unwrap();
    }
    replay
}

/// The actor-critic method of `l`'s run.
fn ac(l: &Learner) -> &ActorCritic {
    l.method::<ActorCritic>().expect("an actor-critic run")
}

fn learner(cfg: &TrainConfig, replay: &Replay) -> Learner {
    let init = policy::checkpoint::seeded_weights(&cfg.model, 3).unwrap();
    let norm =
        trainer::normalize::measure((0..replay.len()).flat_map(|i| replay.episode(i).ticks.iter()));
    Learner::new(cfg, 4, &init, norm, 3).unwrap()
}

fn fixed_batch<'a>(cfg: &TrainConfig, replay: &'a Replay) -> Batch<'a> {
    use rand::SeedableRng;
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let segs = replay.sample(
        &mut rng,
        cfg.segments_per_update(),
        cfg.algorithm.segment,
        cfg.burn_in(),
    );
    Batch::new(replay, &segs, &Device::Cpu).unwrap()
}

fn vars(vm: &VarMap) -> Vec<(String, Var)> {
    let data = vm.data().lock().unwrap();
    let mut v: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn norm_of(grads: &candle_core::backprop::GradStore, var: &Var) -> f32 {
    grads
        .get(var.as_tensor())
        .map(|g| {
            g.sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
        .unwrap_or(0.0)
}

#[test]
fn every_trainable_tensor_receives_a_gradient() {
    let cfg = small_config();
    // The learned empty-set embeddings only matter where a set is empty: a
    // 4-escort swarm always sees friendlies, and these episodes always track
    // attackers, so empty those sets at every tick of one episode.
    let mut replay = replay_of(1, 60);
    let (mut lonely, _) = scripted_episode(99, 60);
    for t in &mut lonely.ticks {
        t.adversary.clear();
        t.escorts.iter_mut().for_each(|e| {
            e.friendly.clear();
            e.threats.clear();
        });
    }
    replay.push(lonely).unwrap();
    let learner = learner(&cfg, &replay);
    let segments: Vec<_> = (0..replay.len())
        .map(|i| replay.segment_at(i, 59, cfg.algorithm.segment, cfg.burn_in()))
        .collect();
    let batch = Batch::new(&replay, &segments, &Device::Cpu).unwrap();
    let losses = ac(&learner).losses(learner.actor(), &batch, 0.5).unwrap();
    let actor = losses.actor.backward().unwrap();
    let critic = losses.critic.backward().unwrap();

    let policy_vars = vars(learner.policy_vars());
    // An attention pool's score bias shifts every element's score alike, and
    // a softmax does not see a shift: its gradient is zero in exact
    // arithmetic and only rounding noise here (sometimes exactly zero). It
    // must stay at noise level; every other tensor must receive a gradient.
    let shift_invariant = |name: &str| name.ends_with(".score.bias");
    for (name, v) in policy_vars.iter().filter(|(n, _)| shift_invariant(n)) {
        let bias = norm_of(&actor, v);
        let weight_name = name.replace(".score.bias", ".score.weight");
        let weight = policy_vars
            .iter()
            .find(|(n, _)| *n == weight_name)
            .map(|(_, w)| norm_of(&actor, w))
            .unwrap_or_else(|| panic!("{name} without {weight_name}"));
        assert!(
            bias <= 1e-3 * weight.max(f32::MIN_POSITIVE),
            "{name}: gradient {bias} is not rounding noise beside the weight's {weight}"
        );
    }
    let dead: Vec<&String> = policy_vars
        .iter()
        .filter(|(n, v)| !shift_invariant(n) && norm_of(&actor, v) == 0.0)
        .map(|(n, _)| n)
        .collect();
    assert!(
        dead.is_empty(),
        "policy tensors without a gradient: {dead:?}"
    );
    for part in [
        "fusion.",
        "actor.",
        "head.",
        "opponent.",
        "opponent_tokens.",
        "hyper.",
    ] {
        assert!(
            policy_vars.iter().any(|(n, _)| n.starts_with(part)),
            "no {part} tensors checked"
        );
    }
    let (_, critic_vars) = ac(&learner).critics();
    for (k, vm) in critic_vars.iter().enumerate() {
        let vs = vars(vm);
        assert!(vs.len() > 10, "critic {k} has {} tensors", vs.len());
        let dead: Vec<&String> = vs
            .iter()
            .filter(|(_, v)| norm_of(&critic, v) == 0.0)
            .map(|(n, _)| n)
            .collect();
        assert!(
            dead.is_empty(),
            "critic {k} tensors without a gradient: {dead:?}"
        );
    }
    println!(
        "{} policy and {} critic tensors all received gradients",
        policy_vars.len(),
        critic_vars.iter().map(|v| vars(v).len()).sum::<usize>()
    );
}

/// Central finite differences of `f` with respect to entries of `var`,
/// against the analytic gradient. An entry where `f` has a kink within the
/// step (a ReLU or leaky ReLU crossing zero: the inputs and initial weights
/// are random, so it happens now and then) has no derivative to compare; it
/// is recognized by its one-sided differences disagreeing and skipped, and
/// most entries must be smooth.
fn check_gradient(var: &Var, analytic: &Tensor, f: &dyn Fn() -> f64, entries: usize) {
    let h = 1e-6;
    let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
    let grad: Vec<f64> = analytic.flatten_all().unwrap().to_vec1().unwrap();
    let step = (base.len() / entries).max(1);
    let at = f();
    let (mut worst, mut checked, mut kinks) = (0f64, 0, 0);
    for i in (0..base.len()).step_by(step) {
        let mut v = base.clone();
        v[i] += h;
        var.set(&Tensor::from_vec(v.clone(), var.shape(), &Device::Cpu).unwrap())
            .unwrap();
        let up = f();
        v[i] -= 2.0 * h;
        var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu).unwrap())
            .unwrap();
        let down = f();
        let (forward, backward) = ((up - at) / h, (at - down) / h);
        if (forward - backward).abs() > 1e-3 * (1.0 + forward.abs()) {
            kinks += 1;
            continue;
        }
        let numeric = (up - down) / (2.0 * h);
        let err = (numeric - grad[i]).abs() / (1.0 + numeric.abs());
        worst = worst.max(err);
        checked += 1;
    }
    var.set(&Tensor::from_vec(base, var.shape(), &Device::Cpu).unwrap())
        .unwrap();
    assert!(
        checked > 2 * kinks,
        "{kinks} of {} entries sit on a kink",
        checked + kinks
    );
    assert!(
        worst < 1e-5,
        "finite differences disagree: worst relative error {worst:e} over {checked} entries"
    );
}

#[test]
fn gat_layer_matches_finite_differences() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let layer = GatLayer::new(8, 2, VarBuilder::from_varmap(&vm, DType::F64, &dev)).unwrap();
    let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (3, 5, 8), &dev).unwrap()).unwrap();
    // The last node of graph 1 and the last two of graph 2 are padding.
    let mask = Tensor::from_vec(
        vec![1f64, 1., 1., 1., 1., 1., 1., 1., 1., 0., 1., 1., 1., 0., 0.],
        (3, 5),
        &dev,
    )
    .unwrap();
    let weights = Tensor::randn(0f64, 1.0, (3, 5, 8), &dev).unwrap();
    let loss = || -> Tensor {
        (layer.forward(x.as_tensor(), &mask).unwrap() * &weights)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let grads = loss().backward().unwrap();
    let f = || loss().to_scalar::<f64>().unwrap();
    let mut checked = 0;
    for (name, var) in vars(&vm) {
        let g = grads
            .get(var.as_tensor())
            .expect("every GAT tensor has a gradient");
        check_gradient(&var, g, &f, 12);
        checked += 1;
        println!("GAT {name}: analytic gradient matches finite differences");
    }
    assert!(checked >= 4);
    check_gradient(&x, grads.get(x.as_tensor()).unwrap(), &f, 24);
}

#[test]
fn critic_q_head_matches_finite_differences() {
    let dev = Device::Cpu;
    let cfg = TrainConfig::preset("cpu").unwrap();
    let vm = VarMap::new();
    let critic = Critic::new(
        &cfg.method.actor_critic().unwrap().critic,
        cfg.activation(),
        cfg.model.actor.d_model,
        4,
        VarBuilder::from_varmap(&vm, DType::F64, &dev),
    )
    .unwrap();
    let state = Var::from_tensor(
        &Tensor::randn(
            0f64,
            1.0,
            (2, 3, cfg.method.actor_critic().unwrap().critic.d_model),
            &dev,
        )
        .unwrap(),
    )
    .unwrap();
    let actions = Var::from_tensor(&Tensor::randn(0f64, 0.5, (2, 3, 8), &dev).unwrap()).unwrap();
    let loss = || -> Tensor {
        critic
            .q(state.as_tensor(), actions.as_tensor())
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let grads = loss().backward().unwrap();
    let f = || loss().to_scalar::<f64>().unwrap();
    let q_vars: Vec<(String, Var)> = vars(&vm)
        .into_iter()
        .filter(|(n, _)| n.starts_with("q."))
        .collect();
    assert_eq!(q_vars.len(), 4, "fc1 and fc2 weights and biases");
    for (_, var) in &q_vars {
        check_gradient(var, grads.get(var.as_tensor()).unwrap(), &f, 16);
    }
    for v in [&state, &actions] {
        check_gradient(v, grads.get(v.as_tensor()).unwrap(), &f, 16);
    }
}

#[test]
fn losses_fall_on_a_fixed_batch() {
    let mut cfg = small_config();
    cfg.algorithm.lr_critic = 1e-3;
    let replay = replay_of(2, 60);
    // Cloning alone: the likelihood of the teacher's actions rises (the
    // negative log-likelihood falls by more than a nat per escort-tick).
    let mut cloning = learner(&cfg, &replay);
    let batch = fixed_batch(&cfg, &replay);
    let first = cloning.update(&batch, Step::Clone).unwrap();
    let mut last = first;
    for _ in 0..40 {
        last = cloning.update(&batch, Step::Clone).unwrap();
    }
    assert_eq!(last.critic_loss, 0.0, "cloning does no critic work");
    // Actor-critic: the critics' TD error falls.
    let mut ac = learner(&cfg, &replay);
    let first_ac = ac.update(&batch, Step::Learn { bc_weight: 1.0 }).unwrap();
    let mut last_ac = first_ac;
    for _ in 0..40 {
        last_ac = ac.update(&batch, Step::Learn { bc_weight: 1.0 }).unwrap();
    }
    println!(
        "critic {:.4} -> {:.4}, cloning {:.4} -> {:.4}",
        first_ac.critic_loss, last_ac.critic_loss, first.bc_loss, last.bc_loss
    );
    assert!(
        last_ac.critic_loss < 0.5 * first_ac.critic_loss,
        "{first_ac:?} -> {last_ac:?}"
    );
    assert!(last.bc_loss < first.bc_loss - 4.0, "{first:?} -> {last:?}");
}

#[test]
fn polyak_moves_targets_by_tau() {
    let cfg = small_config();
    let replay = replay_of(1, 40);
    let mut learner = learner(&cfg, &replay);
    let batch = fixed_batch(&cfg, &replay);
    learner
        .update(&batch, Step::Learn { bc_weight: 0.5 })
        .unwrap();
    let (_, online) = ac(&learner).critics();
    let snapshot = |vm: &VarMap| -> HashMap<String, Vec<f32>> {
        vars(vm)
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()))
            .collect()
    };
    let before = snapshot(&ac(&learner).target_vars()[0]);
    let on = snapshot(&online[0]);
    ac(&learner).polyak(0.25).unwrap();
    let after = snapshot(&ac(&learner).target_vars()[0]);
    let mut moved = 0;
    for (name, t0) in &before {
        for ((a, b), o) in after[name].iter().zip(t0).zip(&on[name]) {
            let want = 0.75 * b + 0.25 * o;
            assert!((a - want).abs() < 1e-6, "{name}: {a} != {want}");
            moved += usize::from((a - b).abs() > 0.0);
        }
    }
    assert!(moved > 0, "targets and critics were identical");
}

#[test]
fn a_restored_learner_takes_the_same_step() {
    let cfg = small_config();
    let replay = replay_of(2, 50);
    let batch = fixed_batch(&cfg, &replay);
    let mut a = learner(&cfg, &replay);
    for _ in 0..3 {
        a.update(&batch, Step::Learn { bc_weight: 0.5 }).unwrap();
    }
    // Save policy weights and trainer state as a checkpoint does, restore into a fresh learner.
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    a.policy_vars().save(&weights).unwrap();
    let state_path = dir.path().join("s.safetensors");
    candle_core::safetensors::save(&a.state_tensors(), &state_path).unwrap();
    let mut b = learner(&cfg, &replay);
    b.load_policy_weights(&weights).unwrap();
    let state = candle_core::safetensors::load(&state_path, &Device::Cpu).unwrap();
    b.restore(&state, a.updates(), a.optimizer_steps()).unwrap();

    let sa = a.update(&batch, Step::Learn { bc_weight: 0.5 }).unwrap();
    let sb = b.update(&batch, Step::Learn { bc_weight: 0.5 }).unwrap();
    assert_eq!(sa.critic_loss, sb.critic_loss);
    assert_eq!(sa.actor_loss, sb.actor_loss);
    for ((n, va), (_, vb)) in vars(a.policy_vars())
        .iter()
        .zip(vars(b.policy_vars()).iter())
    {
        let x: Vec<f32> = va.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = vb.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(x, y, "{n} differs after the same step");
    }
}

/// For the full model and with each part switched off (an ablation must
/// train the network it serves).
#[test]
fn the_training_forward_equals_the_acting_path_at_every_tick() {
    let full = small_config();
    let ablations = policy::Part::ALL.into_iter().map(|part| {
        let mut cfg = small_config();
        cfg.model.ablation = cfg.model.ablation.without(part);
        cfg
    });
    for cfg in std::iter::once(full).chain(ablations) {
        training_and_acting_agree(&cfg);
    }
}

fn training_and_acting_agree(cfg: &TrainConfig) {
    let (ep, raw) = scripted_episode(5, 40);
    let mut replay = Replay::new(1 << 20, 1 << 30);
    replay.push(ep).unwrap();
    let learner = learner(cfg, &replay);
    let acting = learner.snapshot().unwrap();
    let training = learner.policy();
    let mut state = SwarmState::new(&acting, 4);
    let out = training
        .forward_sequences(&[&replay.episode(0).ticks[..]], Pass::Inference)
        .unwrap();
    let head = out.head.squeeze(0).unwrap().to_vec3::<f32>().unwrap(); // [E][T][4]
    let mut worst: f32 = 0.0;
    for (t, tick) in raw.iter().enumerate() {
        state.observe(tick).unwrap();
        let acts = acting
            .act_batch(&mut [&mut state], ActionMode::Deterministic)
            .unwrap()
            .remove(0);
        for (e, a) in acts.iter().enumerate() {
            let m = &head[e][t];
            worst = worst
                .max((m[0].tanh() - a.thrust).abs())
                .max((m[1].tanh() - a.rudder).abs());
        }
    }
    let parts = cfg.model.ablation.parts();
    println!(
        "{parts:?}: {} ticks: worst action difference {worst:e}",
        raw.len()
    );
    assert!(worst < 1e-4, "{parts:?}: worst difference {worst}");
}

/// DAgger labels are the scripted escort's answers on the states the policy
/// itself reached: replaying the episode's recorded actions from the same
/// seed and asking a fresh scripted escort at every tick gives the labels
/// back exactly. Labelling does not change what is played, and a batch
/// clones toward a demonstration's own actions and a labelled episode's
/// labels, never toward an unlabelled policy episode.
#[test]
fn dagger_labels_are_the_scripted_answers_on_the_policys_own_states() {
    use domain::Action;
    use trainer::rollout::{Controller, EpisodeSpec, Fleet, Teacher};

    let cfg = small_config();
    let opponent = Opponent::parse_list("pack").unwrap()[0];
    let sc = opponent.scenario(Preset::V4v3);
    let e = sc.num_escorts;
    let policy = learner(&cfg, &replay_of(1, 20)).snapshot().unwrap();
    let spec = |label| EpisodeSpec {
        opponent,
        seed: 77,
        controller: Controller::Policy,
        record: true,
        labeller: if label {
            Some(Teacher::labeller())
        } else {
            None
        },
    };
    let mut eps = Vec::new();
    Fleet::new(&Preset::V4v3.config(), 2)
        .run_all(vec![spec(true), spec(false)], &policy, |f| {
            eps.push(f.stored.unwrap())
        })
        .unwrap();
    let labelled = eps.iter().find(|ep| ep.labels.is_some()).unwrap();
    let plain = eps.iter().find(|ep| ep.labels.is_none()).unwrap();
    assert_eq!(
        labelled.actions, plain.actions,
        "labelling changed the play"
    );
    labelled.validate().unwrap();

    let labels = labelled.labels.as_ref().unwrap();
    let mut env = sim::Env::new(sc.clone(), 77).unwrap();
    // The teacher: the scripted escort with the policy's own doctrine.
    let mut teacher = ScriptedEscort::with_doctrine(&sc, cfg.model.tactics.doctrine);
    for j in 0..labelled.transitions() {
        let want: Vec<f32> = teacher
            .act(env.observation())
            .iter()
            .flat_map(|a| [a.thrust, a.rudder])
            .collect();
        assert_eq!(&labels[j * 2 * e..(j + 1) * 2 * e], &want[..], "tick {j}");
        let played: Vec<Action> = labelled.actions[j * 2 * e..(j + 1) * 2 * e]
            .chunks(2)
            .map(|a| Action {
                thrust: a[0],
                rudder: a[1],
            })
            .collect();
        env.step(&played);
    }
    let differ = labels
        .iter()
        .zip(&labelled.actions)
        .filter(|(l, a)| (*l - *a).abs() > 0.1)
        .count();
    assert!(
        differ > labels.len() / 10,
        "an untrained policy plays like the scripted escort?"
    );

    // Rows: the labelled episode, the unlabelled one, a demonstration.
    let mut replay = Replay::new(1 << 20, 1 << 30);
    let demo = scripted_episode(5, 40).0;
    for ep in [labelled.clone(), plain.clone(), demo.clone()] {
        replay.push(ep).unwrap();
    }
    let (loss, burn) = (cfg.algorithm.segment, cfg.burn_in());
    let segs: Vec<_> = (0..3)
        .map(|i| replay.segment_at(i, 30, loss, burn))
        .collect();
    let batch = Batch::new(&replay, &segs, &Device::Cpu).unwrap();
    let mask = batch.label_mask.to_vec2::<f32>().unwrap();
    let targets = batch.labels.to_vec3::<f32>().unwrap();
    let t = mask[0].len();
    let none = vec![0.0; 2 * e];
    for (row, (s, source)) in segs
        .iter()
        .zip([&labels[..], &[][..], &demo.actions[..]])
        .enumerate()
    {
        let pad = t - s.len();
        for j in s.start..s.end {
            let p = pad + j - s.start;
            let loss_tick = j >= s.lo;
            let has = loss_tick && !source.is_empty();
            assert_eq!(
                mask[row][p],
                if has { 1.0 } else { 0.0 },
                "row {row} tick {j}"
            );
            let want = if has {
                &source[j * 2 * e..(j + 1) * 2 * e]
            } else {
                &none[..]
            };
            assert_eq!(&targets[row][p][..], want, "row {row} tick {j}");
        }
    }
    assert_eq!(batch.label_count, 2.0 * loss as f64);
}

#[test]
fn a_critic_step_moves_the_critics_and_leaves_the_actor_where_it_was() {
    let cfg = small_config();
    let replay = replay_of(2, 50);
    let batch = fixed_batch(&cfg, &replay);
    let mut l = learner(&cfg, &replay);
    let flat = |vm: &VarMap| -> Vec<Vec<f32>> {
        vars(vm)
            .into_iter()
            .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
            .collect()
    };
    let (actor0, critic0) = (flat(l.policy_vars()), flat(&ac(&l).critics().1[0]));
    let s = l.update(&batch, Step::Critic).unwrap();
    assert!(s.critic_loss > 0.0, "{s:?}");
    assert_eq!(s.grad_norms[..2], [0.0, 0.0], "the actor took no step");
    assert_eq!(
        flat(l.policy_vars()),
        actor0,
        "a critic step moved the actor"
    );
    assert_ne!(
        flat(&ac(&l).critics().1[0]),
        critic0,
        "a critic step left the critic"
    );
    l.update(&batch, Step::Learn { bc_weight: 0.5 }).unwrap();
    assert_ne!(
        flat(l.policy_vars()),
        actor0,
        "an actor-critic step left the actor"
    );
}

#[test]
fn the_actor_waits_for_the_critic_warmup_then_its_cloning_anchor_decays() {
    let mut cfg = small_config();
    cfg.method.actor_critic_mut().unwrap().critic_warmup_updates = 10;
    cfg.method.actor_critic_mut().unwrap().bc_weight = 1.0;
    cfg.method.actor_critic_mut().unwrap().bc_floor = 0.25;
    cfg.method.actor_critic_mut().unwrap().bc_decay_updates = 100;
    let replay = replay_of(1, 40);
    let l = learner(&cfg, &replay);
    assert_eq!(l.rl_step(0), Step::Critic);
    assert_eq!(l.rl_step(9), Step::Critic);
    assert_eq!(l.rl_step(10), Step::Learn { bc_weight: 1.0 });
    assert_eq!(l.rl_step(60), Step::Learn { bc_weight: 0.625 });
    assert_eq!(l.rl_step(10_000), Step::Learn { bc_weight: 0.25 });
}

#[test]
fn threat_shaping_adds_the_discounted_change_of_potential_to_the_targets() {
    // The same batch and weights with and without shaping: the critics'
    // targets differ by exactly w (gamma phi(s') - phi(s)), so the TD loss
    // differs, and phi is 0 past the terminal step.
    let mut cfg = small_config();
    let replay = replay_of(2, 60);
    let batch = fixed_batch(&cfg, &replay);
    let phi: Vec<Vec<f32>> = batch.potential.to_vec2().unwrap();
    assert!(
        phi.iter().flatten().any(|&p| p < 0.0),
        "no attacker inside the shaping radius in the whole batch"
    );
    assert!(phi.iter().flatten().all(|&p| p <= 0.0));
    let plain_learner = learner(&cfg, &replay);
    let plain = ac(&plain_learner)
        .losses(plain_learner.actor(), &batch, 0.5)
        .unwrap();
    cfg.algorithm.threat_shaping = 0.5;
    let shaped_learner = learner(&cfg, &replay);
    let shaped = ac(&shaped_learner)
        .losses(shaped_learner.actor(), &batch, 0.5)
        .unwrap();
    let (a, b) = (
        plain.critic.to_scalar::<f32>().unwrap(),
        shaped.critic.to_scalar::<f32>().unwrap(),
    );
    assert!((a - b).abs() > 1e-6, "shaping changed nothing: {a} vs {b}");
    let not_done: Vec<Vec<f32>> = batch.not_done.to_vec2().unwrap();
    let next: Vec<Vec<f32>> = batch.potential_next.to_vec2().unwrap();
    for (nd, pn) in not_done.iter().flatten().zip(next.iter().flatten()) {
        if *nd == 0.0 {
            assert_eq!(*pn, 0.0, "a terminal step's next state has a potential");
        }
    }
}

/// Two episodes over the same states: in one every escort holds thrust
/// +0.5 and the team is rewarded at every tick, in the other -0.5 and it is
/// punished. The value head cannot tell them apart (their states are the
/// same), so the advantages have the reward's sign, and one PPO round must
/// raise the first episode's actions' likelihood against the second's.
#[test]
fn a_ppo_round_raises_the_likelihood_of_advantaged_actions_against_the_rest() {
    use rand::SeedableRng;
    let mut cfg = TrainConfig::preset("mappo").unwrap();
    let p = cfg.method.ppo_mut().unwrap();
    p.segment = 16;
    p.minibatch_segments = 4;
    p.epochs = 8;
    // No entropy bonus: it widens the policy and lowers every likelihood.
    p.entropy_coef = 0.0;
    cfg.algorithm.threat_shaping = 0.0;
    let (base, _) = scripted_episode(21, 64);
    let with = |thrust: f32, reward: f32| {
        let mut ep = base.clone();
        for pair in ep.actions.chunks_mut(2) {
            pair[0] = thrust;
        }
        ep.rewards.iter_mut().for_each(|r| *r = reward);
        ep.terminal = true;
        ep.source = Source::Policy;
        ep
    };
    let mut replay = Replay::new(1 << 20, 1 << 30);
    replay.push(with(0.5, 1.0)).unwrap();
    replay.push(with(-0.5, -1.0)).unwrap();
    let mut l = learner(&cfg, &replay);
    let whole = |i: usize| trainer::replay::Segment {
        episode: i,
        start: 0,
        lo: 0,
        end: replay.episode(i).transitions(),
    };
    let mean_log_prob = |l: &Learner, i: usize| -> f32 {
        let batch = Batch::new(&replay, &[whole(i)], &Device::Cpu).unwrap();
        trainer::learner::ppo::action_log_probs(l.actor(), &batch)
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let before = [mean_log_prob(&l, 0), mean_log_prob(&l, 1)];
    let mut rng = rand::rngs::StdRng::seed_from_u64(4);
    let stats = l.round(&replay, &mut rng).unwrap();
    let after = [mean_log_prob(&l, 0), mean_log_prob(&l, 1)];
    // Both can fall (a wider policy lowers the punished actions' likelihood
    // more than the rewarded ones'); the gap between them is what the
    // advantages' signs decide.
    let gap = |x: [f32; 2]| x[0] - x[1];
    assert!(
        gap(after) > gap(before) + 0.03,
        "rewarded minus punished: {before:?} -> {after:?}"
    );
    assert_eq!(stats.transitions, 128);
    assert_eq!(stats.updates, 8 * 2, "{stats:?}");
    assert!(
        stats.value_loss.is_finite() && stats.entropy.is_finite(),
        "{stats:?}"
    );
    assert!((0.0..=1.0).contains(&stats.clip_fraction), "{stats:?}");
}

/// A run's budget ends it at whichever of updates, env steps and seconds
/// of training is spent first; unset parts do not end it.
#[test]
fn a_run_ends_at_the_first_part_of_its_budget_spent() {
    let mut s = TrainConfig::preset("mappo").unwrap().schedule;
    s.updates = 100;
    s.env_steps = 1_000;
    s.train_s = 60.0;
    assert!(!s.spent(99, 999, 59.0));
    assert!(s.spent(100, 0, 0.0));
    assert!(s.spent(0, 1_000, 0.0));
    assert!(s.spent(0, 0, 60.0));
    s.env_steps = 0;
    s.train_s = 0.0;
    assert!(!s.spent(99, u64::MAX, f64::MAX));
}

/// QMIX's TD error on `Q_tot` falls on a fixed batch (the targets held
/// still between copies), and the utilities and the mixer both learn.
#[test]
fn qmix_td_error_falls_on_a_fixed_batch() {
    let mut cfg = TrainConfig::preset("qmix").unwrap();
    cfg.algorithm.batch = 32;
    cfg.algorithm.segment = 8;
    cfg.method.qmix_mut().unwrap().target_every = 1_000;
    let replay = replay_of(2, 60);
    let mut l = learner(&cfg, &replay);
    let batch = fixed_batch(&cfg, &replay);
    let (loss0, _) = l
        .method::<Qmix>()
        .expect("a QMIX run")
        .loss(l.actor(), &batch)
        .unwrap();
    let loss0 = loss0.to_scalar::<f32>().unwrap();
    let first = l.update(&batch, Step::Critic).unwrap();
    let mut last = first;
    for _ in 0..60 {
        last = l.update(&batch, Step::Critic).unwrap();
    }
    println!("qmix TD {loss0:.5} -> {:.5}", last.critic_loss);
    assert!((f64::from(loss0) - first.critic_loss).abs() < 1e-6);
    assert!(
        last.critic_loss < 0.5 * first.critic_loss,
        "{first:?} -> {last:?}"
    );
    // Gradient norms: [utilities, meta (off here), mixer].
    assert!(
        first.grad_norms[0] > 0.0 && first.grad_norms[2] > 0.0,
        "{first:?}"
    );
    // QMIX never clones.
    let err = l.update(&batch, Step::Clone).unwrap_err().to_string();
    assert!(err.contains("does not clone"), "{err}");
}

/// The shaped reward is one formula in two forms: per batch (the
/// actor-critic's and QMIX's targets) and per episode (PPO's advantages)
/// give the same value at every transition, terminal steps included.
#[test]
fn the_batch_and_episode_forms_of_the_shaped_reward_agree() {
    let mut cfg = TrainConfig::preset("cpu-rl").unwrap();
    cfg.algorithm.threat_shaping = 0.5;
    cfg.algorithm.reward_scale = 2.0;
    let replay = replay_of(2, 60);
    let shaping = trainer::learner::Shaping::of(&cfg.algorithm);
    let mut compared = 0;
    for i in 0..replay.len() {
        let ep = replay.episode(i);
        let n = ep.transitions();
        let whole = trainer::replay::Segment {
            episode: i,
            start: 0,
            lo: 0,
            end: n,
        };
        let batch = Batch::new(&replay, &[whole], &Device::Cpu).unwrap();
        let from_batch: Vec<f32> = batch
            .shaped_rewards(&cfg.algorithm)
            .unwrap()
            .to_vec2()
            .unwrap()[0]
            .clone();
        let from_episode = shaping.episode(ep);
        assert_eq!(from_episode.len(), n);
        let t = from_batch.len();
        for (j, r) in from_episode.iter().enumerate() {
            let b = from_batch[whole.position(t, j)];
            assert!(
                (r - b).abs() < 1e-5,
                "episode {i} transition {j}: {r} against {b}"
            );
            compared += 1;
        }
        let raw: f32 = ep.rewards.iter().sum();
        let shaped: f32 = from_episode.iter().sum();
        assert!(
            (shaped - 2.0 * raw).abs() > 1e-6,
            "the shaping added nothing"
        );
    }
    assert!(compared > 100, "{compared}");
}

/// Any escort controller drives a rollout or labels one through
/// `rollout::Escorts`: a controller of the test's own (full ahead, rudder
/// by escort index) plays an episode that lands in the replay as a
/// demonstration with its own actions, and labels a policy episode with
/// its answers at every tick, the policy's play unchanged.
#[test]
fn any_escort_controller_drives_or_labels_a_rollout() {
    use domain::{Action, SwarmTick};
    use sim::EscortController;
    use std::sync::Arc;
    use trainer::replay::Source;
    use trainer::rollout::{Controller, EpisodeSpec, Escorts, Fleet};

    #[derive(Debug)]
    struct Steady;
    struct SteadyEscorts;
    impl EscortController for SteadyEscorts {
        fn act_into(&mut self, obs: &SwarmTick, out: &mut Vec<Action>) {
            out.clear();
            out.extend((0..obs.escorts.len()).map(|i| Action {
                thrust: 1.0,
                rudder: 0.1 * i as f32,
            }));
        }
    }
    impl Escorts for Steady {
        fn name(&self) -> &str {
            "steady"
        }
        fn build(
            &self,
            _policy: &policy::Policy,
            _scenario: &sim::ScenarioConfig,
            _seed: u64,
        ) -> Box<dyn EscortController + Send> {
            Box::new(SteadyEscorts)
        }
    }

    let cfg = small_config();
    let opponent = Opponent::parse_list("pack").unwrap()[0];
    let e = opponent.scenario(Preset::V4v3).num_escorts;
    let policy = learner(&cfg, &replay_of(1, 20)).snapshot().unwrap();
    let steady: Arc<dyn Escorts> = Arc::new(Steady);
    let spec = |controller, labeller| EpisodeSpec {
        opponent,
        seed: 78,
        controller,
        record: true,
        labeller,
    };
    let answer: Vec<f32> = (0..e).flat_map(|i| [1.0, 0.1 * i as f32]).collect();
    let mut finished = Vec::new();
    Fleet::new(&Preset::V4v3.config(), 3)
        .run_all(
            vec![
                spec(Controller::Escorts(steady.clone()), None),
                spec(Controller::Policy, Some(steady.clone())),
                spec(Controller::Policy, None),
            ],
            &policy,
            |f| finished.push(f),
        )
        .unwrap();
    let driven = finished
        .iter()
        .find(|f| !f.spec.controller.is_policy())
        .unwrap();
    assert_eq!(driven.spec.controller.name(), "steady");
    let ep = driven.stored.as_ref().unwrap();
    assert_eq!(ep.source, Source::Demonstration);
    assert!(ep.actions.chunks(2 * e).all(|a| a == &answer[..]));
    assert_eq!(ep.cloning_targets(), Some(&ep.actions[..]));

    let policy_eps: Vec<_> = finished
        .iter()
        .filter(|f| f.spec.controller.is_policy())
        .map(|f| f.stored.as_ref().unwrap())
        .collect();
    let labelled = policy_eps.iter().find(|ep| ep.labels.is_some()).unwrap();
    let plain = policy_eps.iter().find(|ep| ep.labels.is_none()).unwrap();
    assert_eq!(
        labelled.actions, plain.actions,
        "labelling changed the play"
    );
    let labels = labelled.labels.as_ref().unwrap();
    assert_eq!(labels.len(), labelled.actions.len());
    assert!(labels.chunks(2 * e).all(|a| a == &answer[..]));
}
