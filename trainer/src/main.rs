//! `trainer`: learns the escort policy and writes checkpoints for the policy
//! service.
//!
//! - `trainer train --preset cpu --out DIR`: a training run (see
//!   `trainer::train` for what it writes); `--resume DIR/final` continues one.
//! - `trainer eval --checkpoint DIR`: the fixed-seed evaluation table of a
//!   checkpoint against the baselines.
//! - `trainer ingest DIR`: validates the MCAP episodes in a directory and
//!   reports what training would take from them.
//! - `trainer tables`: the paper's Tables 2-6 (see `trainer::tables`).
//! - `trainer init`: a checkpoint of seeded-initialization (untrained) weights.
//! - `trainer serve --out DIR --episodes-dir DIR --listen ADDR`: the
//!   long-running trainer (see `trainer::serve`): learns in cycles from
//!   episodes dropped into or uploaded to it, publishes checkpoints.
//! - `trainer upload --server URL FILE...` and `trainer status --server
//!   URL`: clients of a running `trainer serve`.
//!
//! `train` and `serve` take `--push URL --push-token-file PATH`: each
//! checkpoint is streamed to that policy service's admin API.

use std::path::PathBuf;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use policy::checkpoint::{save, seeded_weights, Manifest, Provenance};
use policy::{ModelConfig, TemporalMode};

#[derive(Parser)]
#[command(name = "trainer", version, about = "Produces Picket checkpoints")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train the escort policy (warm start, cloning, actor-critic, curriculum).
    Train {
        /// Training preset: `cpu` (trains here), `cpu-rl` (the actor-critic
        /// phase, with `--init-from` a cloned checkpoint), the baseline
        /// learners of `trainer tables` from seeded weights (`mappo`,
        /// `gnn-ac`, `maddpg`, `qmix`) or `paper` (Table 1 sizes): the
        /// files of `trainer/presets/`; or a preset file's path (`.toml`)
        /// that `extends` one of them.
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// Output directory (created; reused when resuming).
        #[arg(long)]
        out: PathBuf,
        /// Random seed of the run.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Resume from a checkpoint written by a run (its config is used).
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Start a fresh run from a servable checkpoint's policy (its
        /// architecture and weights; fresh critics), e.g. `--preset cpu-rl
        /// --init-from checkpoints/default`.
        #[arg(long, conflicts_with = "resume")]
        init_from: Option<PathBuf>,
        /// Also learn from the logged MCAP episodes in this directory.
        #[arg(long)]
        episodes: Option<PathBuf>,
        /// Override the number of updates.
        #[arg(long)]
        updates: Option<u64>,
        /// Override the wall-clock limit, seconds.
        #[arg(long)]
        time_limit_s: Option<u64>,
        /// Override the evaluation period, updates.
        #[arg(long)]
        eval_every: Option<u64>,
        #[command(flatten)]
        overrides: Overrides,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        #[command(flatten)]
        push: PushArgs,
    },
    /// The long-running trainer: learns from episodes as they arrive.
    Serve {
        /// Training preset of a fresh run, as `train --preset` (its method
        /// must learn from a replay: `mappo`'s rounds are refused).
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// Output directory (checkpoints, metrics); a restart resumes from
        /// its newest checkpoint.
        #[arg(long)]
        out: PathBuf,
        /// The watched episode directory (uploads land here too).
        #[arg(long)]
        episodes_dir: PathBuf,
        /// Listen address of the trainer API.
        #[arg(long, default_value = trainer::serve::DEFAULT_LISTEN)]
        listen: std::net::SocketAddr,
        /// Random seed of the run.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Updates per learning cycle (each cycle ends with a checkpoint).
        #[arg(long, default_value_t = 500)]
        updates_per_cycle: u64,
        /// Stop after this many cycles (default: run until SIGINT/SIGTERM).
        #[arg(long)]
        cycles: Option<u64>,
        /// Experience besides logged episodes: `simulator` (in-process
        /// rollouts between updates) or `logged-only` (a cycle runs when
        /// new episodes arrived).
        #[arg(long, default_value = "simulator")]
        rollouts: String,
        /// Episode directory poll period, ms.
        #[arg(long, default_value_t = 1000)]
        poll_ms: u64,
        /// Most bytes of one uploaded file.
        #[arg(long, default_value_t = trainer::serve::DEFAULT_MAX_UPLOAD_BYTES)]
        max_upload_bytes: u64,
        #[command(flatten)]
        overrides: Overrides,
        #[command(flatten)]
        push: PushArgs,
    },
    /// The paper's Tables 2-6: trains the full model and each ablation
    /// under one budget, evaluates them and the scripted escorts on the
    /// same fixed-seed episodes, writes the tables (resumable: what is
    /// done is skipped).
    Tables {
        /// Results directory (committed).
        #[arg(long, default_value = "trainer/results/tables")]
        out: PathBuf,
        /// Training runs' directory (checkpoints with trainer state).
        #[arg(long, default_value = "target/tables-runs")]
        runs: PathBuf,
        /// Episodes per (variant, scenario, opponent class).
        #[arg(long, default_value_t = 1000)]
        episodes: u64,
        /// Evaluation seed (training never uses it).
        #[arg(long, default_value_t = 2026)]
        seed: u64,
        /// Updates of every learned variant's training.
        #[arg(long, default_value_t = trainer::tables::Budget::default().updates)]
        updates: u64,
        /// Seed of every training run.
        #[arg(long, default_value_t = 1)]
        train_seed: u64,
        /// Only these variants (comma-separated; default all).
        #[arg(long, value_delimiter = ',')]
        variants: Vec<String>,
        /// Only these cells, `SCENARIO:CLASS` (comma-separated, e.g.
        /// `4v3:learned`; default all, 4v3 first).
        #[arg(long, value_delimiter = ',')]
        cells: Vec<String>,
        /// Train the variants and stop.
        #[arg(long)]
        train_only: bool,
        /// Episodes in flight at once.
        #[arg(long, default_value_t = 64)]
        concurrency: usize,
        /// No progress bars.
        #[arg(long)]
        quiet: bool,
    },
    /// Print a training preset's whole configuration as JSON (what a run
    /// started from it writes to its `config.json`), after `--set`.
    Preset {
        /// The preset: a name of `trainer/presets/` or a preset file's path.
        name: String,
        /// Set any field by its dotted path (repeatable), as `train --set`.
        #[arg(long = "set", value_name = "FIELD=VALUE")]
        set: Vec<String>,
    },
    /// Upload MCAP episode files to a running `trainer serve`.
    Upload {
        /// The trainer API, e.g. http://127.0.0.1:50061.
        #[arg(long, default_value = "http://127.0.0.1:50061")]
        server: String,
        /// The files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// The status of a running `trainer serve`.
    Status {
        /// The trainer API, e.g. http://127.0.0.1:50061.
        #[arg(long, default_value = "http://127.0.0.1:50061")]
        server: String,
        /// Also list the published checkpoints.
        #[arg(long)]
        checkpoints: bool,
    },
    /// Evaluate a checkpoint and the baselines on fixed seeds.
    Eval {
        /// The checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Episodes per opponent and controller.
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        /// Opponents (`all`, `scenario` for a scenario file's own, or names
        /// as `sim-client eval --opponent` takes them).
        #[arg(long, default_value = "all")]
        opponent: String,
        /// Controllers, comma-separated: `policy`, `scripted`, `scripted-tuned`,
        /// `scripted-tuned-chart` (the tuned doctrine steering clear of charted obstacles),
        /// `random`, `no-escorts`.
        #[arg(long, default_value = "policy,scripted,scripted-tuned,random")]
        controllers: String,
        /// Scenario: a built-in name (`2v2`, `4v3`, `4v4`, `6v5`,
        /// `4v3-noise`) or a scenario file's path; a policy trained at one
        /// size serves any swarm size.
        #[arg(long, default_value = "4v3")]
        scenario: String,
        /// Base seed of the episodes.
        #[arg(long, default_value_t = 2026)]
        seed: u64,
        /// Episodes in flight at once.
        #[arg(long, default_value_t = 64)]
        concurrency: usize,
        /// How the policy's swarm caches store their vectors: `f32` or
        /// `f16` (the service's `cache_precision`).
        #[arg(long, default_value = "f32")]
        cache_precision: policy::CachePrecision,
        /// How the policy's act step stores its weights: `f32`, `bf16` or
        /// `int8` (the service's `weight_precision`).
        #[arg(long, default_value = "f32")]
        weight_precision: policy::WeightPrecision,
        /// Write the cells as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Tune the scripted escort's doctrine on win rate (cross-entropy method)
    /// and write it, with its evaluation beside the default doctrine.
    TuneDoctrine {
        /// Where to write the doctrine file (JSON).
        #[arg(long, default_value = "trainer/results/doctrine/tuned.json")]
        out: PathBuf,
        /// The search.
        #[command(flatten)]
        opts: trainer::doctrine::TuneOptions,
    },
    /// Train a learned attacker: search an attack plan on the attackers' win
    /// rate against an escort (the roles of `tune-doctrine` swapped) and
    /// write it as an attacker file, with its evaluation beside the rule
    /// tactics.
    TrainAttackers {
        /// Where to write the attacker file (JSON); bundle it by copying it to
        /// `sim-client/sim/attackers/NAME.json`.
        #[arg(long)]
        out: PathBuf,
        /// The search.
        #[command(flatten)]
        opts: trainer::attackers::TrainOptions,
    },
    /// The rollout planner over the tuned doctrine's decisions (which
    /// escort takes which threat, double teams), played beside the
    /// doctrine on the same episodes: how many of the doctrine's losses
    /// better decisions could rescue. The planner branches the true
    /// simulator state, so this is a ceiling, not a policy. Resumable:
    /// finished (scenario, opponent) files are skipped.
    PlanEval {
        /// Scenario preset (`2v2`, `4v3`, `4v4`, `6v5`, `4v3-noise`).
        #[arg(long, default_value = "4v3")]
        scenario: String,
        /// Opponents (`all`, or names as `--opponent` takes them).
        #[arg(long, default_value = "all")]
        opponent: String,
        /// Episodes per opponent.
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        /// Base seed of the episodes (4242: the choice seeds, never the
        /// evaluation's 2026).
        #[arg(long, default_value_t = 4242)]
        seed: u64,
        /// Ticks between decisions, D.
        #[arg(long, default_value_t = 25)]
        period: u64,
        /// Futures each candidate is rolled over, M.
        #[arg(long, default_value_t = 3)]
        reseeds: usize,
        /// Candidate plans: `all`, or comma-separated of `hold`,
        /// `second-rank1`, `second-rank2`, `no-second`, `two-teams`,
        /// `drop-farthest`, `swap`.
        #[arg(long, default_value = "all")]
        candidates: String,
        /// A candidate replaces the doctrine only when its mean score beats
        /// the doctrine's by more than this.
        #[arg(long, default_value_t = 0.05)]
        margin: f64,
        /// Ticks a rollout runs past its decision at most (default: to the
        /// end of the episode).
        #[arg(long)]
        horizon: Option<u64>,
        /// A rollout scores `win - W * damage / threshold`.
        #[arg(long, default_value_t = 0.5)]
        damage_weight: f64,
        /// Each branch starts with the attackers perturbed by this many radar
        /// sigmas (0: the true state, the clairvoyant ceiling; 1: about
        /// what one radar return tells the fleet).
        #[arg(long, default_value_t = 0.0)]
        state_noise: f64,
        /// The branches' attackers fly this rule tactic (`straight-charge`,
        /// `pack`, `circle-patrol`, `decoy-flank`, `evasive-charge`) instead
        /// of the episode's own opponent with its hidden state; `identify`
        /// (with `--from-tracks`): the rule tactic that has best predicted
        /// the fleet's tracks so far this episode, chosen at each decision;
        /// `identify-learned`: the same over the rule tactics and every
        /// bundled learned attacker's plan, on either side.
        #[arg(long)]
        attacker_model: Option<String>,
        /// The base doctrine, the real episode's and every branch's:
        /// `tuned`, or `tuned-charted` (steering clear of the chart).
        #[arg(long, default_value = "tuned")]
        doctrine: String,
        /// The branches' attackers are the escorts' fused tracks, not the
        /// true attackers (an untracked attacker is left out): with
        /// `--attacker-model`, what a planner on board could roll.
        #[arg(long)]
        from_tracks: bool,
        /// Episodes played at once (default: the machine's cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Results directory: one JSON file per (scenario, opponent) and
        /// `ceiling.md`.
        #[arg(long, default_value = "trainer/results/planner")]
        out: PathBuf,
        /// Also write every decision of the planner, with each option's
        /// features and rollout mean, as `{scenario}-{opponent}.labels.jsonl`
        /// (what `trainer plan-fit` learns from). With `--selector`, the
        /// selector plays and the planner labels its decisions (a DAgger
        /// round).
        #[arg(long)]
        labels: bool,
        /// Play the learned plan selector of this directory (written by
        /// `trainer plan-fit`) instead of the planner: no rollouts, the
        /// escorts' observation only.
        #[arg(long)]
        selector: Option<PathBuf>,
        /// The selector's margin (logits) instead of the one it was trained
        /// with.
        #[arg(long, requires = "selector")]
        selector_margin: Option<f32>,
        /// The escorts are this checkpoint's actor instead of the scripted
        /// escort, following each decision's tasking through its tactical
        /// modality; the paired play is the actor alone. Its doctrine must
        /// be the base `--doctrine`.
        #[arg(long, conflicts_with = "selector")]
        policy: Option<PathBuf>,
    },
    /// Train the plan selector on the planner's decisions (`plan-eval --labels`).
    PlanFit {
        /// Label files (`*.labels.jsonl`), or directories holding them.
        #[arg(long = "labels", required = true, num_args = 1..)]
        labels: Vec<PathBuf>,
        /// What it minimises: `regret` (the expected regret of its softmax
        /// over the options' rollout means) or `soft` (cross-entropy to
        /// soft targets at temperature `--tau`).
        #[arg(long, value_enum, default_value_t = trainer::selector::FitLoss::Regret)]
        loss: trainer::selector::FitLoss,
        /// Hidden layer widths, comma-separated.
        #[arg(long, default_value = "64,64", value_delimiter = ',')]
        hidden: Vec<usize>,
        /// Temperature of the soft targets over the options' rollout means.
        #[arg(long, default_value_t = 0.1)]
        tau: f64,
        /// Passes over the decisions.
        #[arg(long, default_value_t = 40)]
        epochs: usize,
        /// Decisions per step.
        #[arg(long, default_value_t = 128)]
        batch: usize,
        /// Learning rate.
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// Weight decay.
        #[arg(long, default_value_t = 1e-4)]
        weight_decay: f64,
        /// Share of the episodes held out to pick the epoch.
        #[arg(long, default_value_t = 0.15)]
        holdout: f64,
        /// Seed of the weights and the shuffling.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Ticks between decisions (the planner's D).
        #[arg(long, default_value_t = 25)]
        period: u64,
        /// Candidate plans it chooses among (as `plan-eval --candidates`).
        #[arg(long, default_value = "all")]
        candidates: String,
        /// A plan replaces the doctrine's own only when its score beats the
        /// doctrine's by more than this (logits).
        #[arg(long, default_value_t = 0.0)]
        margin: f32,
        /// Output directory (`selector.safetensors`, `selector.json`).
        #[arg(long)]
        out: PathBuf,
    },
    /// Validate the MCAP episodes in a directory and report what training would use.
    Ingest {
        /// Directory of `.mcap` files.
        dir: PathBuf,
        #[command(flatten)]
        limits: LimitArgs,
    },
    /// A boat's learner in federated training (`trainer/federated/`):
    /// answers the Flower ClientApp's rounds on a local Unix socket, each
    /// round the trainer's own recipe for the asked updates from the
    /// global weights on the boat's own episodes, the update sent back
    /// compressed with error feedback; its state (run, optimizer moments,
    /// residual, last round) under `--state`, resumed on restart.
    Edge {
        /// The boat's state directory (created; a restart resumes from it).
        #[arg(long)]
        state: PathBuf,
        /// The global checkpoint a fresh boat starts from (its architecture,
        /// doctrine and normalization); not needed to resume.
        #[arg(long)]
        init: Option<PathBuf>,
        /// Training preset, as `train --preset`: the recipe of each round.
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// The boat's logged episodes (`.mcap`), read again before each round.
        #[arg(long)]
        episodes: Option<PathBuf>,
        /// The Unix socket to answer rounds on.
        #[arg(long)]
        socket: PathBuf,
        /// Random seed of the boat's run.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Experience besides logged episodes: `logged-only`, or
        /// `simulator` where the boat has compute for rollouts of its own
        /// scenario (warm start, DAgger rounds, the method's rollouts).
        #[arg(long, default_value = "logged-only")]
        rollouts: String,
        #[command(flatten)]
        overrides: Overrides,
    },
    /// Write a checkpoint's weights as `.npz`, one array per tensor (the
    /// federated ServerApp's global weights).
    ExportWeights {
        /// The checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// The `.npz` file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write `.npz` weights as a servable checkpoint with another
    /// checkpoint's manifest (architecture, doctrine, normalization),
    /// refusing weights of another architecture or not finite.
    ImportWeights {
        /// The checkpoint whose manifest the new one takes (its parent).
        #[arg(long)]
        like: PathBuf,
        /// The `.npz` weights.
        #[arg(long)]
        weights: PathBuf,
        /// The new checkpoint's version.
        #[arg(long)]
        version: String,
        /// Updates behind the weights, for the manifest.
        #[arg(long, default_value_t = 0)]
        step: u64,
        /// The checkpoint directory to write (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a checkpoint of seeded-initialization (untrained) weights.
    Init {
        /// Architecture preset: `cpu` or `paper`.
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// Temporal attention: `streaming` or `full-window`.
        #[arg(long, default_value = "streaming")]
        temporal: String,
        /// Random seed of the initialization.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// The actor's window, ticks (default: the preset's).
        #[arg(long)]
        window: Option<usize>,
        /// The doctrine the tactical modality encodes: `default`, `tuned`
        /// or `tuned-charted` (default: the preset's).
        #[arg(long)]
        doctrine: Option<String>,
        /// Version string for the manifest.
        #[arg(long)]
        version: Option<String>,
        /// Output checkpoint directory (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
}

/// Settings of a fresh run's configuration that both `train` and `serve`
/// override (a resumed run keeps its checkpoint's).
#[derive(clap::Args)]
struct Overrides {
    /// Override the warm-start (scripted) episodes.
    #[arg(long)]
    warmup_episodes: Option<usize>,
    /// Override the behaviour-cloning pretraining updates.
    #[arg(long)]
    pretrain_updates: Option<u64>,
    /// Override the episodes per opponent of each evaluation (0: none).
    #[arg(long)]
    eval_episodes: Option<u64>,
    /// Override the DAgger rounds after cloning (0: none).
    #[arg(long)]
    dagger_rounds: Option<u32>,
    /// Override the policy episodes collected per DAgger round.
    #[arg(long)]
    dagger_episodes: Option<usize>,
    /// Override the cloning updates per DAgger round.
    #[arg(long)]
    dagger_updates: Option<u64>,
    /// Override the actor's learning-rate factor in the last DAgger round.
    #[arg(long)]
    dagger_lr_floor: Option<f64>,
    /// Switch a part of the architecture off (repeatable), to measure what
    /// it earns (`policy::Ablation`): `fusion` (modalities concatenated),
    /// `temporal` (the current tick only), `opponent-encoder` (no opponent
    /// encoder or hypernetwork), `tactics` (the tactical modality sees
    /// zeros), `entity-attention` (set encoders pool by the mean).
    #[arg(long, value_parser = |s: &str| s.parse::<policy::Part>())]
    ablate: Vec<policy::Part>,
    /// Override whether actor-critic rollouts get DAgger labels too.
    #[arg(long)]
    label_rollouts: Option<bool>,
    /// What the episodes play: a built-in scenario (`4v3`), a scenario file,
    /// or a mix drawn per episode by weight, repeatable or comma-separated
    /// (`--scenario 4v3:3 --scenario waters.toml:1`); the run's own
    /// evaluations play the first.
    #[arg(long, value_name = "NAME|PATH[:WEIGHT]")]
    scenario: Vec<String>,
    /// Set any field of the training configuration by its dotted path
    /// (repeatable, applied last), e.g. `--set algorithm.lr_actor=1e-4`.
    #[arg(long = "set", value_name = "FIELD=VALUE")]
    set: Vec<String>,
    #[command(flatten)]
    limits: LimitArgs,
}

/// The request limits logged episodes are validated against, as the
/// service's `[limits]` (defaults: the service's defaults).
#[derive(Args, Clone, Debug)]
struct LimitArgs {
    /// Most escorts in one logged observation.
    #[arg(long)]
    max_escorts: Option<usize>,
    /// Most radar tracks or detections per escort, and attackers, in one
    /// logged observation.
    #[arg(long)]
    max_tracks: Option<usize>,
}

impl LimitArgs {
    fn apply(&self, limits: &mut wire::Limits) -> anyhow::Result<()> {
        if let Some(e) = self.max_escorts {
            limits.max_escorts = e;
        }
        if let Some(t) = self.max_tracks {
            limits.max_tracks = t;
        }
        Ok(limits.validate()?)
    }
}

impl Overrides {
    fn apply(&self, config: &mut trainer::TrainConfig) -> anyhow::Result<()> {
        if let Some(w) = self.warmup_episodes {
            config.data.warmup_episodes = w;
        }
        if let Some(p) = self.pretrain_updates {
            config.data.pretrain_updates = p;
        }
        if let Some(e) = self.eval_episodes {
            config.schedule.eval_episodes = e;
        }
        if let Some(r) = self.dagger_rounds {
            config.data.dagger_rounds = r;
        }
        if let Some(e) = self.dagger_episodes {
            config.data.dagger_episodes = e;
        }
        if let Some(u) = self.dagger_updates {
            config.data.dagger_updates = u;
        }
        if let Some(f) = self.dagger_lr_floor {
            config.data.dagger_lr_floor = f;
        }
        for &part in &self.ablate {
            config.model.ablation = config.model.ablation.without(part);
        }
        if let Some(l) = self.label_rollouts {
            config.data.label_rollouts = l;
        }
        self.limits.apply(&mut config.limits)?;
        if !self.scenario.is_empty() {
            config.scenario = self.scenario.join(",");
        }
        for field in &self.set {
            config.assign(field)?;
        }
        Ok(())
    }
}

/// Where to push checkpoints.
#[derive(clap::Args)]
struct PushArgs {
    /// Push each checkpoint to this policy service's admin API, e.g.
    /// http://127.0.0.1:50052 (a failed push is logged, never fatal).
    #[arg(long, requires = "push_token_file")]
    push: Option<String>,
    /// File holding the policy service's admin bearer token.
    #[arg(long, requires = "push")]
    push_token_file: Option<PathBuf>,
    /// CA certificate (PEM) to trust for an https:// push URL.
    #[arg(long, requires = "push")]
    push_ca_cert: Option<PathBuf>,
    /// Push each checkpoint as a canary serving this share of the swarms'
    /// new episodes, in (0, 1], judged on the service's default guards and
    /// promoted or rolled back by the service (see `picket-service admin
    /// canary`).
    #[arg(long, requires = "push")]
    push_canary_share: Option<f64>,
}

impl PushArgs {
    fn target(self) -> anyhow::Result<Option<trainer::push::PushTarget>> {
        match (self.push, self.push_token_file) {
            (Some(url), Some(file)) => {
                let mut t = trainer::push::PushTarget::from_file(&url, &file, self.push_ca_cert)?;
                if let Some(share) = self.push_canary_share {
                    anyhow::ensure!(
                        share > 0.0 && share <= 1.0,
                        "--push-canary-share: {share} is not in (0, 1]"
                    );
                    t.canary = Some(proto::admin::v1::CanaryPolicy {
                        share,
                        ..Default::default()
                    });
                }
                Ok(Some(t))
            }
            _ => Ok(None),
        }
    }
}

/// The line a command that wrote a checkpoint ends with.
fn print_written(dir: &std::path::Path, m: &policy::checkpoint::Manifest) {
    println!(
        "wrote {} (version {}, sha256 {})",
        dir.display(),
        m.version,
        m.weights_sha256
    );
}

/// `--rollouts`.
fn rollouts_of(s: &str) -> anyhow::Result<trainer::train::Rollouts> {
    match s {
        "simulator" => Ok(trainer::train::Rollouts::Simulator),
        "logged-only" => Ok(trainer::train::Rollouts::LoggedOnly),
        other => anyhow::bail!("unknown --rollouts {other:?} (simulator or logged-only)"),
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the runtime")
}

async fn trainer_client(
    server: &str,
) -> anyhow::Result<
    proto::trainer::v1::trainer_service_client::TrainerServiceClient<tonic::transport::Channel>,
> {
    proto::trainer::v1::trainer_service_client::TrainerServiceClient::connect(server.to_string())
        .await
        .with_context(|| format!("cannot connect to {server}"))
}

fn main() -> anyhow::Result<()> {
    // candle's thread pool: one thread unless told otherwise. On two shared
    // cores, two threads made a training update 1.2-4x slower (BENCHMARKS.md).
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Train {
            preset,
            out,
            seed,
            resume,
            init_from,
            episodes,
            updates,
            time_limit_s,
            eval_every,
            overrides,
            quiet,
            push,
        } => {
            let mut config = trainer::TrainConfig::preset(&preset)?;
            let length = trainer::train::RunLength {
                updates,
                time_limit_s,
            };
            length.apply(&mut config.schedule);
            if let Some(e) = eval_every {
                config.schedule.eval_every = e.max(1);
            }
            overrides.apply(&mut config)?;
            let last = trainer::train::run(trainer::train::RunOptions {
                config,
                out,
                seed,
                resume,
                init_from,
                episodes_dir: episodes,
                command: std::env::args().collect::<Vec<_>>().join(" "),
                progress: !quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
                push: push.target()?,
                rollouts: trainer::train::Rollouts::Simulator,
                length,
            })?;
            println!("last checkpoint: {}", last.display());
            Ok(())
        }
        Command::Serve {
            preset,
            out,
            episodes_dir,
            listen,
            seed,
            updates_per_cycle,
            cycles,
            rollouts,
            poll_ms,
            max_upload_bytes,
            overrides,
            push,
        } => {
            let mut config = trainer::TrainConfig::preset(&preset)?;
            overrides.apply(&mut config)?;
            let rollouts = rollouts_of(&rollouts)?;
            let opts = trainer::serve::ServeOptions {
                run: trainer::train::RunOptions {
                    config,
                    out,
                    seed,
                    resume: None,
                    init_from: None,
                    episodes_dir: None,
                    command: std::env::args().collect::<Vec<_>>().join(" "),
                    progress: false,
                    push: push.target()?,
                    rollouts,
                    length: trainer::train::RunLength::default(),
                },
                episodes_dir,
                updates_per_cycle,
                cycles,
                poll: std::time::Duration::from_millis(poll_ms.max(1)),
                max_upload_bytes,
            };
            trainer::serve::run(opts, listen)
        }
        Command::Edge {
            state,
            init,
            preset,
            episodes,
            socket,
            seed,
            rollouts,
            overrides,
        } => {
            let mut config = trainer::TrainConfig::preset(&preset)?;
            overrides.apply(&mut config)?;
            let boat = trainer::edge::Boat::open(trainer::edge::EdgeOptions {
                run: trainer::train::RunOptions {
                    config,
                    out: state.join("run"),
                    seed,
                    resume: None,
                    init_from: init,
                    episodes_dir: None,
                    command: std::env::args().collect::<Vec<_>>().join(" "),
                    progress: false,
                    push: None,
                    rollouts: rollouts_of(&rollouts)?,
                    length: trainer::train::RunLength::default(),
                },
                state,
                episodes,
            })?;
            boat.serve(&socket)
        }
        Command::ExportWeights { checkpoint, out } => {
            let n = trainer::edge::weights::export(&checkpoint, &out)?;
            println!("wrote {} ({n} tensors)", out.display());
            Ok(())
        }
        Command::ImportWeights {
            like,
            weights,
            version,
            step,
            out,
        } => {
            let m = trainer::edge::weights::import(
                &like,
                &weights,
                &out,
                &trainer::edge::weights::Imported {
                    version: &version,
                    step,
                    command: std::env::args().collect::<Vec<_>>().join(" "),
                },
            )?;
            print_written(&out, &m);
            Ok(())
        }
        Command::Preset { name, set } => {
            let mut config = trainer::TrainConfig::preset(&name)?;
            for field in &set {
                config.assign(field)?;
            }
            config.validate()?;
            println!("{}", serde_json::to_string_pretty(&config)?);
            Ok(())
        }
        Command::Upload { server, files } => runtime()?.block_on(async {
            let mut c = trainer_client(&server).await?;
            for f in &files {
                let reqs = wire::upload::episode_requests(f, trainer::push::CHUNK_BYTES)?;
                let r = c
                    .upload_episodes(tokio_stream::iter(reqs))
                    .await
                    .with_context(|| format!("upload of {} refused", f.display()))?
                    .into_inner();
                println!("{}: {}", f.display(), trainer::serve::describe_upload(&r));
            }
            Ok(())
        }),
        Command::Status {
            server,
            checkpoints,
        } => runtime()?.block_on(async {
            let mut c = trainer_client(&server).await?;
            let s = c
                .status(proto::trainer::v1::StatusRequest {})
                .await?
                .into_inner();
            println!("{}", trainer::serve::describe_status(&s));
            if checkpoints {
                let l = c
                    .list_checkpoints(proto::trainer::v1::ListCheckpointsRequest {})
                    .await?
                    .into_inner();
                for ck in l.checkpoints {
                    println!(
                        "{} step={} win_rate.overall={} path={}",
                        ck.version,
                        ck.step,
                        ck.eval
                            .get("win_rate.overall")
                            .map_or("-".to_string(), |w| format!("{w:.3}")),
                        ck.path
                    );
                }
            }
            Ok(())
        }),
        Command::Eval {
            checkpoint,
            episodes,
            opponent,
            controllers,
            scenario,
            seed,
            concurrency,
            cache_precision,
            weight_precision,
            json,
        } => {
            let scenario = sim::Scenario::resolve(&scenario)?;
            let mut ck = policy::checkpoint::load(&checkpoint, &candle_core::Device::Cpu)
                .with_context(|| format!("cannot load {}", checkpoint.display()))?;
            ck.policy = ck
                .policy
                .with_cache_precision(cache_precision)
                .with_weight_precision(weight_precision)?;
            let opponents = scenario.opponents(&opponent)?;
            let controllers = controllers
                .split(',')
                .map(|c| trainer::eval::controller_by_name(c.trim()))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let total = episodes * opponents.len() as u64 * controllers.len() as u64;
            let bar = indicatif::ProgressBar::new(total);
            let t0 = std::time::Instant::now();
            let plan = trainer::eval::Plan {
                scenario: &scenario.config,
                controllers: &controllers,
                opponents: &opponents,
                episodes,
                seed,
                capacity: concurrency,
            };
            let cells = trainer::eval::evaluate(&ck.policy, &plan, || bar.inc(1))?;
            bar.finish_and_clear();
            println!(
                "checkpoint {} (version {}), scenario {} ({}, sha256 {}), {episodes} episodes \
                 per cell, seed {seed}, {:.0} s\n",
                checkpoint.display(),
                ck.manifest.version,
                scenario.name(),
                scenario.source,
                &scenario.sha256[..12],
                t0.elapsed().as_secs_f64()
            );
            print!("{}", trainer::eval::render(&cells));
            if let Some(path) = json {
                let report = trainer::eval::Report {
                    scenario: scenario.id(),
                    checkpoint_version: ck.manifest.version.clone(),
                    seed,
                    episodes,
                    cells,
                };
                std::fs::write(&path, serde_json::to_vec_pretty(&report)?)?;
            }
            Ok(())
        }
        Command::Tables {
            out,
            runs,
            episodes,
            seed,
            updates,
            train_seed,
            variants,
            cells,
            train_only,
            concurrency,
            quiet,
        } => {
            let cells = cells
                .iter()
                .map(|c| {
                    let (scenario, class) = c.split_once(':').ok_or_else(|| {
                        anyhow::anyhow!("--cells {c:?}: expected SCENARIO:CLASS, e.g. 4v3:learned")
                    })?;
                    let class = trainer::tables::Class::ALL
                        .into_iter()
                        .find(|k| k.name() == class)
                        .ok_or_else(|| {
                            anyhow::anyhow!("--cells {c:?}: class is rule, learned or adaptive")
                        })?;
                    Ok((sim::Preset::from_name(scenario)?, class))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let t0 = std::time::Instant::now();
            let path = trainer::tables::run(&trainer::tables::Options {
                out,
                runs,
                budget: trainer::tables::Budget {
                    updates,
                    seed: train_seed,
                    ..trainer::tables::Budget::default()
                },
                episodes,
                seed,
                capacity: concurrency,
                only: variants,
                cells,
                train_only,
                progress: !quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
            })?;
            println!(
                "tables written to {} ({:.0} s)",
                path.display(),
                t0.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Command::TuneDoctrine { out, opts } => {
            let bar = iteration_bar(opts.iterations);
            let progress = trainer::cem::progress_path(&out);
            let file = trainer::doctrine::tune(&opts, Some(&progress), |it| {
                report_iteration(
                    &bar,
                    format!(
                        "iteration {:>2}: best {:.3}, elites {:.3}",
                        it.iteration, it.best_win_rate, it.elite_win_rate
                    ),
                );
            })?;
            bar.finish_and_clear();
            trainer::cem::write_result(&out, &file)?;
            println!("doctrine: {}", serde_json::to_string(&file.doctrine)?);
            for e in file.evaluation.iter().filter(|e| e.opponent == "overall") {
                println!(
                    "{:<15} win rate {}, HVU damage {} over {} episodes",
                    e.controller, e.metrics.win_rate, e.metrics.avg_hvu_damage, e.metrics.episodes
                );
            }
            println!("written to {}", out.display());
            Ok(())
        }
        Command::PlanEval {
            scenario,
            opponent,
            episodes,
            seed,
            period,
            reseeds,
            candidates,
            margin,
            horizon,
            damage_weight,
            state_noise,
            attacker_model,
            doctrine,
            from_tracks,
            threads,
            out,
            labels,
            selector,
            selector_margin,
            policy,
        } => {
            let policy = match policy {
                Some(dir) => {
                    let ck = policy::checkpoint::load(&dir, &candle_core::Device::Cpu)
                        .with_context(|| format!("cannot load {}", dir.display()))?;
                    let describe = format!("{} ({})", dir.display(), ck.manifest.version);
                    Some((ck.policy, describe))
                }
                None => None,
            };
            let selector = match selector {
                Some(dir) => {
                    let s = trainer::selector::Selector::load(&dir)?;
                    Some(match selector_margin {
                        Some(m) => s.with_margin(m),
                        None => s,
                    })
                }
                None => None,
            };
            let opts = trainer::planner::PlanEval {
                scenario,
                opponents: opponent,
                episodes,
                seed,
                planner: trainer::planner::PlannerConfig {
                    period_ticks: period,
                    reseeds,
                    candidates: trainer::plans::parse_candidates(&candidates)?,
                    margin,
                    horizon_ticks: horizon,
                    damage_weight,
                    state_noise,
                    identify_attackers: matches!(
                        attacker_model.as_deref(),
                        Some("identify" | "identify-learned")
                    ),
                    identify_learned: attacker_model.as_deref() == Some("identify-learned"),
                    charted: sim::planner::PlannerConfig::on_board_named(&doctrine)
                        .context("--doctrine")?
                        .charted,
                    attacker_model: attacker_model
                        .filter(|name| !matches!(name.as_str(), "identify" | "identify-learned"))
                        .map(|name| {
                            sim::Tactic::ALL
                                .into_iter()
                                .find(|t| t.name() == name)
                                .with_context(|| {
                                    format!(
                                        "unknown attacker model {name:?}: expected identify, identify-learned or one of {}",
                                        sim::Tactic::ALL.map(sim::Tactic::name).join(", ")
                                    )
                                })
                        })
                        .transpose()?,
                    from_tracks,
                },
                threads: threads
                    .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
                out,
                labels,
                selector,
                policy,
            };
            let cells = trainer::planner::run(&opts, |cell| {
                let recs: Vec<_> = cell.episodes.iter().collect();
                let r = trainer::planner::ceiling_row(&cell.opponent, &recs);
                println!(
                    "{} {}: doctrine {}, planner {}, rescued {} of {} losses, broken {}, {:.0} s",
                    cell.scenario,
                    cell.opponent,
                    r.doctrine,
                    r.planner,
                    r.rescued,
                    r.doctrine_losses,
                    r.broken,
                    cell.wall_s
                );
            })?;
            // The table covers every cell in the directory, this run's and
            // earlier ones (other scenarios).
            let mut all = Vec::new();
            for entry in std::fs::read_dir(&opts.out)? {
                let path = entry?.path();
                let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
                if path.extension().is_some_and(|e| e == "json")
                    && !name.is_some_and(|n| n.starts_with('.'))
                {
                    all.push(trainer::planner::read_cell(&path)?);
                }
            }
            all.sort_by(|a, b| (&a.scenario, &a.opponent).cmp(&(&b.scenario, &b.opponent)));
            let table = trainer::planner::render(&all);
            let (md, title) = if opts.selector.is_some() {
                (
                    opts.out.join("selector.md"),
                    "The learned plan selector against the tuned doctrine",
                )
            } else {
                (opts.out.join("ceiling.md"), "The planner's ceiling")
            };
            std::fs::write(&md, format!("# {title}\n\nWritten by `trainer plan-eval`; every cell file in this directory.\n\n{table}"))
                .with_context(|| format!("cannot write {}", md.display()))?;
            print!("{}", trainer::planner::render(&cells));
            println!("written to {}", md.display());
            Ok(())
        }
        Command::PlanFit {
            labels,
            loss,
            hidden,
            tau,
            epochs,
            batch,
            lr,
            weight_decay,
            holdout,
            seed,
            period,
            candidates,
            margin,
            out,
        } => {
            let mut files = Vec::new();
            for p in labels {
                if p.is_dir() {
                    let mut inside: Vec<PathBuf> = std::fs::read_dir(&p)
                        .with_context(|| format!("cannot read {}", p.display()))?
                        .filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|f| f.to_string_lossy().ends_with(".labels.jsonl"))
                        .collect();
                    inside.sort();
                    files.extend(inside);
                } else {
                    files.push(p);
                }
            }
            let config = trainer::selector::FitConfig {
                loss,
                hidden,
                tau,
                epochs,
                batch,
                lr,
                weight_decay,
                holdout,
                seed,
                period_ticks: period,
                candidates: trainer::plans::parse_candidates(&candidates)?,
                margin,
            };
            let r = trainer::selector::fit(&files, config, &out)?;
            println!(
                "{} decisions, {} with a preference ({} train, {} held out); best epoch {} of {}: \
                 held-out loss {:.4}; held-out top-1 {:.1}%, value over the doctrine's own {:.4} \
                 (the planner's pick {:.4})",
                r.decisions,
                r.train + r.holdout,
                r.train,
                r.holdout,
                r.best_epoch + 1,
                r.loss.len(),
                r.loss[r.best_epoch].1,
                100.0 * r.holdout_top1,
                r.holdout_gain,
                r.holdout_oracle_gain
            );
            println!("written to {}", out.display());
            Ok(())
        }
        Command::TrainAttackers { out, opts } => {
            let bar = iteration_bar(opts.iterations);
            let progress = trainer::cem::progress_path(&out);
            let file = trainer::attackers::train(&opts, Some(&progress), |it| {
                report_iteration(
                    &bar,
                    format!(
                        "iteration {:>2}: attackers' win rate best {:.3}, elites {:.3}",
                        it.iteration, it.best_win_rate, it.elite_win_rate
                    ),
                );
            })?;
            bar.finish_and_clear();
            trainer::cem::write_result(&out, &file)?;
            println!("plan: {}", serde_json::to_string(&file.plan)?);
            print!("{}", trainer::eval::render(&file.evaluation));
            println!("written to {}", out.display());
            Ok(())
        }
        Command::Ingest { dir, limits } => {
            let mut checked = wire::Limits::default();
            limits.apply(&mut checked)?;
            let report = trainer::ingest::directory(
                &dir,
                &policy::config::TacticsConfig::default(),
                &checked,
            )?;
            for w in &report.warnings {
                eprintln!("warning: {w}");
            }
            let transitions: usize = report.episodes.iter().map(|e| e.transitions()).sum();
            println!(
                "{} files read ({} truncated), {} episodes, {transitions} transitions usable",
                report.files,
                report.truncated_files,
                report.episodes.len()
            );
            Ok(())
        }
        Command::Init {
            preset,
            temporal,
            seed,
            window,
            doctrine,
            version,
            out,
        } => {
            let temporal = match temporal.as_str() {
                "streaming" => TemporalMode::Streaming,
                "full-window" => TemporalMode::FullWindow,
                other => anyhow::bail!("unknown --temporal {other:?} (streaming or full-window)"),
            };
            let mut cfg = ModelConfig::preset(&preset)?.with_temporal(temporal);
            if let Some(w) = window {
                cfg.actor.window = w;
            }
            if let Some(d) = doctrine {
                cfg.tactics.doctrine = domain::tactics::Doctrine::named(&d).with_context(|| {
                    format!(
                        "unknown --doctrine {d:?} (one of {})",
                        domain::tactics::Doctrine::NAMED.join(", ")
                    )
                })?;
            }
            cfg.validate()?;
            let weights = seeded_weights(&cfg, seed)?;
            let mut manifest = Manifest::new(
                version.unwrap_or_else(|| format!("{preset}-init-s{seed}")),
                cfg,
            );
            manifest.provenance = Provenance {
                command: std::env::args().collect::<Vec<_>>().join(" "),
                seed,
                scenarios: Vec::new(),
            };
            let m = save(&out, manifest, &weights)
                .with_context(|| format!("cannot write checkpoint {}", out.display()))?;
            print_written(&out, &m);
            Ok(())
        }
    }
}

/// The progress bar of a search (`tune-doctrine`, `train-attackers`).
fn iteration_bar(iterations: usize) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(iterations as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} iterations {msg}",
        )
        .expect("a valid template"),
    );
    bar
}

/// Reports one iteration of a search on its bar, or on stderr when the bar
/// is hidden (no terminal: a log file), where a hidden bar prints nothing.
fn report_iteration(bar: &indicatif::ProgressBar, line: String) {
    bar.inc(1);
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}
