//! `trainer`: produces checkpoints for the policy service.
//!
//! Today it has one command, `trainer init`, which writes a checkpoint of
//! seeded-initialization weights (a pure function of preset and seed) with a
//! manifest that records the exact command. The bundled default checkpoint
//! `checkpoints/default` is made this way; it is untrained. Learning (critic,
//! replay, curriculum) is issue 4 and not built yet.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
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
        /// Version string for the manifest.
        #[arg(long)]
        version: Option<String>,
        /// Output checkpoint directory (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Init {
            preset,
            temporal,
            seed,
            version,
            out,
        } => {
            let temporal = match temporal.as_str() {
                "streaming" => TemporalMode::Streaming,
                "full-window" => TemporalMode::FullWindow,
                other => anyhow::bail!("unknown --temporal {other:?} (streaming or full-window)"),
            };
            let cfg = ModelConfig::preset(&preset)?.with_temporal(temporal);
            let weights = seeded_weights(&cfg, seed)?;
            let mut manifest = Manifest::new(
                version.unwrap_or_else(|| format!("{preset}-init-s{seed}")),
                cfg,
            );
            manifest.provenance = Provenance {
                command: std::env::args().collect::<Vec<_>>().join(" "),
                seed,
            };
            let m = save(&out, manifest, &weights)
                .with_context(|| format!("cannot write checkpoint {}", out.display()))?;
            println!(
                "wrote {} (version {}, sha256 {})",
                out.display(),
                m.version,
                m.weights_sha256
            );
            Ok(())
        }
    }
}
