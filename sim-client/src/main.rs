//! `sim-client`: evaluate, load-test, record and plot the escort policy.
//!
//! ```text
//! sim-client eval   [--controller scripted|random|none|policy] [--server URL | --spawn] [--episodes N] [--opponent all] ...
//! sim-client record --out FILE.mcap [--episodes N] [--server URL | --spawn | --controller scripted] [--attention] ...
//! sim-client plot   FILE.mcap --out FILE.png [--episode N] [--attention [--ticks T-2,T-1,T] [--escort ID]]
//! sim-client load   (--server URL | --spawn) [--swarms S] [--rate-hz 5] [--duration-s 20] [--json F] [--plot F.png]
//! ```
//!
//! `--spawn` starts the real policy service in this process on
//! `127.0.0.1:0` serving `--checkpoint` (default `checkpoints/default`).
//! `RUST_LOG` sets log filtering (default `warn`).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Parser, Subcommand, ValueEnum};
use service::spawn::InProcess;
use sim::planner::PlannerConfig;
use sim::{Baseline, Scenario};
use sim_client::client::{default_checkpoint, PolicyClient};
use sim_client::runner::ControllerKind;
use sim_client::{eval, load, plot, record};
use wire::log as replay;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "sim-client",
    version,
    about = "Drives simulated escort missions through the Picket policy service"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Episodes against each opponent; the paper's Table 2 metrics with 95% intervals.
    Eval(EvalArgs),
    /// Episodes to an MCAP file (trainer-readable channels plus foxglove.SceneUpdate).
    Record(RecordArgs),
    /// A PNG of one recorded episode's trajectories (like the paper's Figure 10).
    Plot(PlotArgs),
    /// Many concurrent swarms at the control rate: latency, deadline misses, errors.
    Load(LoadArgs),
    /// Checks scenario files (or built-in names) and says what each holds,
    /// or exactly what is wrong and where.
    Scenario(ScenarioArgs),
}

#[derive(Args)]
struct ScenarioArgs {
    /// Scenario files or built-in names.
    #[arg(required = true)]
    scenarios: Vec<String>,
}

#[derive(Clone, Copy, ValueEnum)]
enum ControllerArg {
    /// The scripted escort (formation plus intercept), default doctrine.
    Scripted,
    /// The scripted escort with the tuned doctrine.
    ScriptedTuned,
    /// The tuned doctrine steering clear of charted obstacles.
    ScriptedTunedChart,
    /// Uniform random actions.
    Random,
    /// Escorts stop where they start.
    None,
    /// The learned policy over gRPC (needs --server or --spawn).
    Policy,
}

#[derive(Args, Clone)]
struct ServerArgs {
    /// The policy service to call, e.g. http://127.0.0.1:50051.
    #[arg(long, conflicts_with = "spawn")]
    server: Option<String>,
    /// Start the real policy service in this process on 127.0.0.1:0.
    #[arg(long)]
    spawn: bool,
    /// Checkpoint the spawned service serves.
    #[arg(long, default_value_os_t = default_checkpoint())]
    checkpoint: PathBuf,
    /// TOML configuration of the spawned service (fields of ServiceConfig).
    #[arg(long)]
    service_config: Option<PathBuf>,
    /// Per-call deadline, ms (sent as the gRPC timeout).
    #[arg(long, default_value_t = 200)]
    deadline_ms: u64,
}

impl ServerArgs {
    fn wanted(&self) -> bool {
        self.server.is_some() || self.spawn
    }

    /// Connects (`connections` HTTP/2 connections), starting the in-process service first if asked.
    async fn connect(
        &self,
        connections: usize,
    ) -> anyhow::Result<(Vec<PolicyClient>, Option<InProcess>)> {
        let deadline = Duration::from_millis(self.deadline_ms);
        let (url, spawned) = match (&self.server, self.spawn) {
            (Some(url), _) => (url.clone(), None),
            (None, true) => {
                let mut cfg = match &self.service_config {
                    Some(p) => service::config::ServiceConfig::from_file(p)?,
                    None => service::config::ServiceConfig::default(),
                };
                cfg.checkpoint.clone_from(&self.checkpoint);
                let s = InProcess::start(cfg, None)
                    .await
                    .context("cannot start the in-process service")?;
                eprintln!(
                    "spawned policy service on {} serving {} (version {})",
                    s.url(),
                    self.checkpoint.display(),
                    s.app.version()
                );
                (s.url(), Some(s))
            }
            (None, false) => anyhow::bail!("give --server URL or --spawn"),
        };
        let mut clients = Vec::with_capacity(connections);
        for _ in 0..connections.max(1) {
            clients.push(PolicyClient::connect(&url, deadline).await?);
        }
        Ok((clients, spawned))
    }
}

#[derive(Args, Clone)]
struct EpisodeArgs {
    /// Scenario: a built-in name (2v2, 4v3, 6v5, 4v4, 4v3-noise) or the
    /// path of a scenario file (sim-client/scenarios/, README "Your own waters").
    #[arg(long, default_value = "4v3")]
    scenario: String,
    /// Base seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Who drives the escorts (default: policy when --server/--spawn is given, else scripted).
    #[arg(long, value_enum)]
    controller: Option<ControllerArg>,
    /// Stop each episode after this many ticks (quick runs; counted as not won).
    #[arg(long)]
    max_ticks: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
    /// Run the planner on board beside the service (the policy controller
    /// only): every 5 s it rolls the simulator from the fleet's picture
    /// (its own boats, the chart, and the attackers only as its fused
    /// tracks, flying the raid's model identified from the track history: a
    /// rule tactic or a bundled learned attacker's plan) over the
    /// doctrine's decisions, and every `Act` carries the tasking it chose,
    /// which the actor follows. The value is the base doctrine its
    /// rollouts fly, the one the served checkpoint's actor imitates (its
    /// manifest's `tactics.doctrine`): `tuned` or `tuned-charted` (the
    /// bundled checkpoint's).
    #[arg(long, value_name = "DOCTRINE")]
    planner: Option<String>,
    /// With `--planner`: the identification picks the raid's model from
    /// the rule tactics alone, as the planner on board did until
    /// 2026-12-25. By default it also weighs the bundled learned attackers'
    /// plans, each on either side (BENCHMARKS.md 7: as good against the
    /// rule tactics, better against the learned and searched-back attackers).
    #[arg(long, requires = "planner")]
    planner_rule_models: bool,
    #[command(flatten)]
    server: ServerArgs,
}

impl EpisodeArgs {
    fn scenario(&self) -> anyhow::Result<Scenario> {
        load_scenario(&self.scenario, &self.server)
    }

    /// The planner on board of `--planner DOCTRINE`, for the policy
    /// controller only.
    fn planner(&self, controller: ControllerKind) -> anyhow::Result<Option<PlannerConfig>> {
        let Some(doctrine) = &self.planner else {
            return Ok(None);
        };
        anyhow::ensure!(
            controller == ControllerKind::Policy,
            "--planner needs the policy controller (--server URL or --spawn): the planner's \
             tasking goes to the service with each Act"
        );
        let p = PlannerConfig::on_board_named(doctrine)
            .context("--planner names the doctrine the served checkpoint imitates")?;
        Ok(Some(PlannerConfig {
            identify_learned: !self.planner_rule_models,
            ..p
        }))
    }

    fn controller(&self) -> anyhow::Result<ControllerKind> {
        let c = self.controller.unwrap_or(if self.server.wanted() {
            ControllerArg::Policy
        } else {
            ControllerArg::Scripted
        });
        let kind = match c {
            ControllerArg::Scripted => ControllerKind::Baseline(Baseline::Scripted),
            ControllerArg::ScriptedTuned => ControllerKind::Baseline(Baseline::ScriptedTuned),
            ControllerArg::ScriptedTunedChart => {
                ControllerKind::Baseline(Baseline::ScriptedTunedChart)
            }
            ControllerArg::Random => ControllerKind::Baseline(Baseline::Random),
            ControllerArg::None => ControllerKind::Baseline(Baseline::NoEscorts),
            ControllerArg::Policy => ControllerKind::Policy,
        };
        if kind == ControllerKind::Policy {
            anyhow::ensure!(
                self.server.wanted(),
                "--controller policy needs --server URL or --spawn"
            );
        } else {
            anyhow::ensure!(
                !self.server.wanted(),
                "--controller {} runs in-process; drop --server/--spawn",
                kind.name()
            );
        }
        Ok(kind)
    }
}

#[derive(Args)]
struct EvalArgs {
    /// Episodes per opponent.
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    /// The index of each opponent's first episode (seed
    /// `episode_seed(seed, index)`): with it a run extends an earlier one
    /// on the same seeds, e.g. `--episodes 300` then `--first-episode 300
    /// --episodes 700` covers the first 1,000 of each opponent.
    #[arg(long, default_value_t = 0)]
    first_episode: u64,
    /// Opponents: straight-charge, pack, circle-patrol, decoy-flank,
    /// evasive-charge, adaptive, random-rule, all (the five tactics and
    /// adaptive), learned (a learned attacker drawn per episode) or one
    /// learned attacker by name (learned-vs-scripted,
    /// learned-decoy-vs-scripted, learned-vs-tuned, learned-vs-policy) or
    /// scenario (the scenario file's own opponent, e.g. its tactic mix); a
    /// comma-separated list is allowed.
    #[arg(long, default_value = "all")]
    opponent: String,
    /// Episodes in flight at once, each its own swarm (default: 64 with the policy, 2 in-process).
    #[arg(long)]
    concurrency: Option<usize>,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    #[command(flatten)]
    ep: EpisodeArgs,
}

#[derive(Args)]
struct RecordArgs {
    /// The MCAP file to write.
    #[arg(long)]
    out: PathBuf,
    /// Episodes to record.
    #[arg(long, default_value_t = 2)]
    episodes: u64,
    /// Opponents, cycled over the episodes (as for eval).
    #[arg(long, default_value = "straight-charge")]
    opponent: String,
    /// Ask the policy for its attention on every tick (the policy
    /// controller only): recorded in each answer on `/picket/action` and
    /// drawn in the Foxglove scene; `plot --attention` draws it.
    #[arg(long)]
    attention: bool,
    /// With --attention: the most weighted entities recorded per set.
    #[arg(long, default_value_t = 4, requires = "attention")]
    attention_top: u32,
    #[command(flatten)]
    ep: EpisodeArgs,
}

#[derive(Args)]
struct PlotArgs {
    /// The MCAP file (from `sim-client record`).
    file: PathBuf,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// Which episode of the file (0-based).
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// Image width in pixels.
    #[arg(long, default_value_t = 1100)]
    size: u32,
    /// Draw the policy's attention instead of the trajectories (a file
    /// from `record --attention`): one escort over successive ticks, as the
    /// paper's Figure 11.
    #[arg(long)]
    attention: bool,
    /// With --attention: the ticks, comma-separated (default: the three
    /// ticks before the first interception, else mid-episode).
    #[arg(long, value_delimiter = ',', requires = "attention")]
    ticks: Vec<u64>,
    /// With --attention: the escort (default: the first of the tick).
    #[arg(long, requires = "attention")]
    escort: Option<u32>,
}

#[derive(Args)]
struct LoadArgs {
    /// Concurrent swarms.
    #[arg(long, default_value_t = 16)]
    swarms: usize,
    /// Ticks per second per swarm; 0 = flat out.
    #[arg(long, default_value_t = 5.0)]
    rate_hz: f64,
    /// Run time, seconds.
    #[arg(long, default_value_t = 20.0)]
    duration_s: f64,
    /// HTTP/2 connections shared by the swarms (default: one per 64 swarms).
    #[arg(long)]
    connections: Option<usize>,
    /// Scenario of the swarms' worlds: a built-in name or a scenario file.
    #[arg(long, default_value = "4v3")]
    scenario: String,
    /// Opponent of the swarms' worlds.
    #[arg(long, default_value = "random-rule")]
    opponent: String,
    /// Base seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the latency percentile plot here (PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
    #[command(flatten)]
    server: ServerArgs,
}

fn cmd_scenario(a: ScenarioArgs) -> anyhow::Result<()> {
    let mut failed = 0;
    for name in &a.scenarios {
        match Scenario::resolve(name) {
            Ok(s) => println!("{}", s.describe()),
            Err(e) => {
                eprintln!("{e}");
                failed += 1;
            }
        }
    }
    anyhow::ensure!(
        failed == 0,
        "{failed} of {} scenarios refused",
        a.scenarios.len()
    );
    Ok(())
}

/// Reads `--scenario` and, where a service answers the swarms, refuses
/// more boats than its limits take (the spawned service's configured
/// limits; a remote service's are taken to be the defaults).
fn load_scenario(name_or_path: &str, server: &ServerArgs) -> anyhow::Result<Scenario> {
    let scenario = Scenario::resolve(name_or_path)?;
    if server.wanted() {
        let limits = match &server.service_config {
            Some(p) => service::config::ServiceConfig::from_file(p)?.limits,
            None => wire::Limits::default(),
        };
        scenario.check_limits(limits.max_escorts, limits.max_tracks)?;
    }
    Ok(scenario)
}

fn write_json(path: &std::path::Path, v: &impl serde::Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    std::fs::write(path, text + "\n").with_context(|| format!("cannot write {}", path.display()))
}

async fn cmd_eval(a: EvalArgs) -> anyhow::Result<()> {
    let controller = a.ep.controller()?;
    let planner = a.ep.planner(controller)?;
    let (clients, spawned) = if controller == ControllerKind::Policy {
        let (c, s) = a.ep.server.connect(1).await?;
        (c, s)
    } else {
        (Vec::new(), None)
    };
    let scenario = a.ep.scenario()?;
    let cfg = eval::EvalConfig {
        opponents: scenario.opponents(&a.opponent)?,
        scenario,
        episodes: a.episodes,
        first_episode: a.first_episode,
        seed: a.ep.seed,
        controller,
        max_ticks: a.ep.max_ticks,
        concurrency: a
            .concurrency
            .unwrap_or(if controller == ControllerKind::Policy {
                64
            } else {
                std::thread::available_parallelism().map_or(2, |n| n.get())
            }),
        progress: !a.ep.no_progress,
        planner,
    };
    let report = eval::run(&cfg, clients.into_iter().next()).await?;
    print!("{}", eval::render(&report));
    if let Some(p) = &a.json {
        write_json(p, &report)?;
        println!("wrote {}", p.display());
    }
    if let Some(s) = spawned {
        s.shutdown().await?;
    }
    Ok(())
}

async fn cmd_record(a: RecordArgs) -> anyhow::Result<()> {
    let controller = a.ep.controller()?;
    anyhow::ensure!(
        !a.attention || controller == ControllerKind::Policy,
        "--attention needs the policy controller (--controller policy): a scripted escort has no attention to record"
    );
    let planner = a.ep.planner(controller)?;
    let (clients, spawned) = if controller == ControllerKind::Policy {
        a.ep.server.connect(1).await?
    } else {
        (Vec::new(), None)
    };
    let scenario = a.ep.scenario()?;
    let cfg = record::RecordConfig {
        opponents: scenario.opponents(&a.opponent)?,
        scenario,
        episodes: a.episodes,
        seed: a.ep.seed,
        controller,
        max_ticks: a.ep.max_ticks,
        progress: !a.ep.no_progress,
        attention: a.attention.then_some(proto::policy::v1::AttentionRequest {
            top_entities: a.attention_top,
            per_head: true,
        }),
        planner,
    };
    let done = record::run(&cfg, &a.out, clients.into_iter().next()).await?;
    for f in &done {
        println!(
            "episode {} ({}): {} ticks, outcome {:?}{}, HVU damage {:.1}, {}/{} neutralized, model versions {:?}",
            f.info.episode_id,
            f.info.opponent,
            f.summary.steps,
            f.summary.outcome,
            if f.truncated { " (cut short)" } else { "" },
            f.summary.damage,
            f.summary.neutralized,
            f.summary.attackers,
            f.model_versions()
        );
    }
    let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    println!(
        "wrote {} ({} episodes, {} bytes)",
        a.out.display(),
        done.len(),
        size
    );
    if let Some(s) = spawned {
        s.shutdown().await?;
    }
    Ok(())
}

fn cmd_plot(a: PlotArgs) -> anyhow::Result<()> {
    let rec = replay::read_file(&a.file, replay::Decode::WithoutScenes)?;
    let n = rec.episodes.len();
    let ep = rec.episodes.get(a.episode).ok_or_else(|| {
        anyhow::anyhow!(
            "{} has {n} episodes; no episode {}",
            a.file.display(),
            a.episode
        )
    })?;
    if a.attention {
        return plot_attention(&a, ep);
    }
    plot::trajectories(ep, &a.out, a.size)?;
    println!(
        "wrote {} (episode {} of {n}: {}, {} ticks, {} interceptions)",
        a.out.display(),
        a.episode,
        ep.start.episode_id,
        ep.steps.len(),
        plot::interceptions(ep).len()
    );
    Ok(())
}

fn plot_attention(a: &PlotArgs, ep: &replay::Episode) -> anyhow::Result<()> {
    let explained = sim_client::attention::explained(ep);
    anyhow::ensure!(
        !explained.is_empty(),
        "{} holds no attention in episode {}: record it with `sim-client record --controller \
         policy --attention`",
        a.file.display(),
        a.episode
    );
    let ticks = if a.ticks.is_empty() {
        let at = plot::interceptions(ep)
            .first()
            .map_or(explained[explained.len() / 2], |c| c.tick);
        let end = explained
            .iter()
            .copied()
            .filter(|t| *t <= at)
            .max()
            .unwrap_or(explained[0]);
        (end.saturating_sub(2)..=end).collect()
    } else {
        a.ticks.clone()
    };
    anyhow::ensure!(
        ticks.len() <= 6,
        "at most 6 ticks side by side, got {}",
        ticks.len()
    );
    let first = ep
        .actions
        .iter()
        .find(|r| r.tick == ticks[0])
        .and_then(|r| r.attention.first())
        .map(|x| x.escort_id);
    let escort = a
        .escort
        .or(first)
        .ok_or_else(|| anyhow::anyhow!("tick {} carries no attention", ticks[0]))?;
    sim_client::attention::plot(ep, escort, &ticks, &a.out, a.size)?;
    println!(
        "wrote {} (episode {}: {}, escort {escort}, ticks {ticks:?})",
        a.out.display(),
        a.episode,
        ep.start.episode_id
    );
    print!("{}", sim_client::attention::describe(ep, escort, &ticks));
    Ok(())
}

async fn cmd_load(a: LoadArgs) -> anyhow::Result<()> {
    let scenario = load_scenario(&a.scenario, &a.server)?;
    let opponents = scenario.opponents(&a.opponent)?;
    anyhow::ensure!(opponents.len() == 1, "load takes one --opponent");
    anyhow::ensure!(a.duration_s > 0.0, "--duration-s must be positive");
    let connections = a.connections.unwrap_or(a.swarms.div_ceil(64)).max(1);
    let (clients, spawned) = a.server.connect(connections).await?;
    let cfg = load::LoadConfig {
        scenario,
        opponent: opponents[0],
        swarms: a.swarms,
        rate_hz: a.rate_hz,
        duration: Duration::from_secs_f64(a.duration_s),
        deadline: Duration::from_millis(a.server.deadline_ms),
        seed: a.seed,
    };
    let (report, h) = load::run(&cfg, &clients).await?;
    print!("{}", load::render(&report));
    if let Some(p) = &a.json {
        write_json(p, &report)?;
        println!("wrote {}", p.display());
    }
    if let Some(p) = &a.plot {
        let rate = if a.rate_hz > 0.0 {
            format!("{} Hz", a.rate_hz)
        } else {
            "flat out".to_string()
        };
        let title = format!(
            "Act latency: {} swarms at {rate}, {:.0} s, {} calls",
            a.swarms, a.duration_s, report.calls
        );
        let mut series = vec![charts::LatencySeries {
            label: "end to end, measured".into(),
            hist: &h.raw,
        }];
        if a.rate_hz > 0.0 {
            series.push(charts::LatencySeries {
                label: "end to end, corrected for coordinated omission".into(),
                hist: &h.corrected,
            });
        }
        series.push(charts::LatencySeries {
            label: "server compute".into(),
            hist: &h.server,
        });
        charts::latency(&series, report.deadline_ms, &title, p)?;
        println!("wrote {}", p.display());
    }
    drop(clients);
    if let Some(s) = spawned {
        s.shutdown().await?;
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    // `--spawn` serves in this process: the same candle threading as picket-service.
    service::run_main(run())
}

async fn run() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    match Cli::parse().command {
        Command::Eval(a) => cmd_eval(a).await,
        Command::Record(a) => cmd_record(a).await,
        Command::Plot(a) => cmd_plot(a),
        Command::Load(a) => cmd_load(a).await,
        Command::Scenario(a) => cmd_scenario(a),
    }
}
