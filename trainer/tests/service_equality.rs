//! The same checkpoint gives the same action in the trainer's evaluation and
//! through the service's `Act` for the same observation history: the
//! trainer's evaluation path (`policy::checkpoint::load`, `SwarmState`,
//! `Policy::act_batch`, deterministic, as `trainer eval` and `rollout::Fleet`
//! run it) drives a simulator episode, and every tick is also sent to a real
//! policy service over loopback gRPC serving the same checkpoint directory.

use policy::checkpoint::{self, Manifest};
use policy::state::{ActionMode, SwarmState};
use sim::Opponent;
use trainer::TrainConfig;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trainer_evaluation_and_service_act_agree() {
    // A checkpoint as the trainer writes it: weights plus non-trivial
    // normalization statistics measured on real episodes.
    let cfg = TrainConfig::preset("cpu").unwrap();
    let opponent = Opponent::parse_list("decoy-flank").unwrap()[0];
    let scen = opponent.scenario(sim::Preset::V4v3);
    let mut env = sim::Env::new(scen.clone(), 77).unwrap();
    let mut seen = Vec::new();
    let mut encoder = policy::encoding::TickEncoder::new(&cfg.model.tactics);
    for _ in 0..30 {
        seen.push(encoder.encode(env.observation()));
        env.step(&[domain::Action::default(); 4]);
    }
    let dir = tempfile::tempdir().unwrap();
    let ck_dir = dir.path().join("ck");
    let mut manifest = Manifest::new("equality-1", cfg.model.clone());
    manifest.normalization = trainer::normalize::measure(seen.iter());
    let vm = checkpoint::seeded_weights(&cfg.model, 21).unwrap();
    checkpoint::save(&ck_dir, manifest, &vm).unwrap();

    let service_cfg = service::config::ServiceConfig {
        checkpoint: ck_dir.clone(),
        ..Default::default()
    };
    let svc = tests::start(service_cfg).await;
    let mut client = svc.client().await;

    let ck = checkpoint::load(&ck_dir, &candle_core::Device::Cpu).unwrap();
    let mut state = SwarmState::new(&ck.policy, 4);
    let mut env = sim::Env::new(scen, 78).unwrap();
    let mut worst: f32 = 0.0;
    let ticks = 60;
    for i in 0..ticks {
        let mut tick = env.observation().clone();
        tick.swarm_id = "equality".into();
        tick.episode_id = "equality-ep".into();
        tick.tick = i;
        state.observe(&tick).unwrap();
        let ours = ck
            .policy
            .act_batch(&mut [&mut state], ActionMode::Deterministic)
            .unwrap()
            .remove(0);
        let resp = client
            .act(tests::with_header(tests::request(&tick)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            resp.mode,
            proto::policy::v1::SwarmMode::Normal as i32,
            "tick {i}: the model answered"
        );
        assert_eq!(resp.model_version, "equality-1");
        for (a, b) in ours.iter().zip(&resp.actions) {
            worst = worst
                .max((a.thrust - b.thrust).abs())
                .max((a.rudder - b.rudder).abs());
        }
        env.step(&ours);
    }
    println!("{ticks} ticks: worst |trainer - service| action difference {worst:e}");
    assert!(worst < 1e-5, "worst difference {worst}");
}
