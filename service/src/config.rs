//! The service's typed configuration: defaults, overridden by a TOML file
//! (`--config`), overridden by flags and environment variables (see
//! `main.rs`). Validated once at start-up.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;

/// Everything the policy service can be configured with.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceConfig {
    /// Address of the `PolicyService` listener.
    pub listen: SocketAddr,
    /// Address of the Prometheus `/metrics` HTTP listener; `None` disables it.
    pub metrics_listen: Option<SocketAddr>,
    /// The checkpoint directory to serve.
    pub checkpoint: PathBuf,
    /// Server-side budget per `Act`, milliseconds (of the 200 ms tick). A
    /// client deadline shorter than this wins.
    pub budget_ms: u64,
    /// Time kept back from the client's deadline for the answer to travel, ms.
    pub deadline_margin_ms: u64,
    /// A session not ticked for this long is freed, seconds.
    pub idle_timeout_s: u64,
    /// Most live sessions. At the bound, a new session evicts the longest
    /// idle one (counted in `picket_sessions_evicted_total`).
    pub max_sessions: usize,
    /// Most escorts in one request.
    pub max_escorts: usize,
    /// Most radar tracks or optical detections per escort, and attackers per request.
    pub max_tracks: usize,
    /// Largest accepted request message, bytes.
    pub max_message_bytes: usize,
    /// Most swarms in one batched forward.
    pub max_batch_swarms: usize,
    /// How long the inference worker waits for more swarms to join a batch
    /// once one is queued, microseconds (0: take what is queued, no wait).
    pub batch_window_us: u64,
    /// Swarm ticks queued for inference at most; beyond it `Act` answers
    /// with the fallback at once instead of queueing.
    pub max_queued: usize,
    /// Concurrent requests at most per connection; beyond it RESOURCE_EXHAUSTED.
    pub max_in_flight_per_connection: usize,
    /// Inference worker threads (each runs whole batches).
    pub inference_threads: usize,
    /// How long shutdown waits for in-flight calls, seconds.
    pub drain_timeout_s: u64,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_listen: None,
            checkpoint: PathBuf::from("checkpoints/default"),
            budget_ms: 150,
            deadline_margin_ms: 5,
            idle_timeout_s: 60,
            max_sessions: 10_000,
            max_escorts: 16,
            max_tracks: 16,
            max_message_bytes: 256 * 1024,
            max_batch_swarms: 64,
            batch_window_us: 0,
            max_queued: 4096,
            max_in_flight_per_connection: 1024,
            inference_threads: 1,
            drain_timeout_s: 10,
        }
    }
}

impl ServiceConfig {
    /// Reads a TOML file over the defaults.
    pub fn from_file(path: &std::path::Path) -> anyhow::Result<Self> {
        use anyhow::Context;
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("invalid config {}", path.display()))
    }

    /// Checks value ranges once.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.budget_ms > 0, "budget_ms must be positive");
        anyhow::ensure!(self.max_sessions > 0, "max_sessions must be positive");
        anyhow::ensure!(self.max_escorts > 0, "max_escorts must be positive");
        anyhow::ensure!(
            self.max_batch_swarms > 0,
            "max_batch_swarms must be positive"
        );
        anyhow::ensure!(self.max_queued > 0, "max_queued must be positive");
        anyhow::ensure!(
            self.inference_threads > 0,
            "inference_threads must be positive"
        );
        anyhow::ensure!(self.idle_timeout_s > 0, "idle_timeout_s must be positive");
        anyhow::ensure!(
            self.max_message_bytes >= 1024,
            "max_message_bytes must be at least 1024"
        );
        Ok(())
    }

    /// The server-side budget.
    pub fn budget(&self) -> Duration {
        Duration::from_millis(self.budget_ms)
    }

    /// The idle timeout.
    pub fn idle_timeout(&self) -> Duration {
        Duration::from_secs(self.idle_timeout_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_example_config_parses_and_validates() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/service.example.toml");
        let cfg = ServiceConfig::from_file(&path).unwrap();
        cfg.validate().unwrap();
        assert_eq!(
            cfg.metrics_listen,
            Some(SocketAddr::from(([127, 0, 0, 1], 9464)))
        );
    }

    #[test]
    fn unknown_fields_are_refused() {
        let err = toml::from_str::<ServiceConfig>("budget = 3").unwrap_err();
        assert!(err.to_string().contains("unknown field"), "{err}");
    }
}
