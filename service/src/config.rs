//! The service's typed configuration: defaults, overridden by a TOML file
//! (`--config`), overridden by flags and environment variables (see
//! `main.rs`). Validated once at start-up.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;

use crate::defense::DefenseConfig;
use crate::monitor::{AnomalyConfig, MonitorConfig};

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
    /// How large a request may be (`[limits]`: escorts, tracks, message bytes).
    pub limits: wire::Limits,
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
    /// How swarm caches store their attention keys, values and outputs:
    /// `"f32"` (exact, the default) or `"f16"` (half the bytes per live
    /// swarm; BENCHMARKS.md section 1 gives its error and its win rate).
    pub cache_precision: policy::CachePrecision,
    /// How the packed act step stores the model's weights: `"f32"` (exact,
    /// the default), `"bf16"` or `"int8"` (half or a quarter of the bytes a
    /// tick reads; BENCHMARKS.md section 1 gives their error, speed and
    /// win rate). Every version a reload brings keeps it.
    pub weight_precision: policy::WeightPrecision,
    /// Inference worker threads, each with its own queue and its own
    /// swarms (pinned by a hash of the swarm id); 0: one per core the
    /// process may use (its CPU affinity and cgroup quota).
    pub inference_threads: usize,
    /// How long shutdown waits for in-flight calls, seconds.
    pub drain_timeout_s: u64,
    /// TLS certificate chain (PEM) of the policy listener; with `tls_key`,
    /// the listener speaks TLS only.
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM) of the policy listener.
    pub tls_key: Option<PathBuf>,
    /// Address of the `PolicyAdmin` listener. It runs only when an admin
    /// token is configured (`admin_token_file`, or the environment).
    pub admin_listen: SocketAddr,
    /// File holding the admin bearer token (surrounding whitespace ignored).
    pub admin_token_file: Option<PathBuf>,
    /// TLS certificate chain (PEM) of the admin listener; when neither
    /// `admin_tls_cert` nor `admin_tls_key` is set, the admin listener
    /// uses the policy listener's pair, if any.
    pub admin_tls_cert: Option<PathBuf>,
    /// TLS private key (PEM) of the admin listener.
    pub admin_tls_key: Option<PathBuf>,
    /// Largest admin request message (one `LoadWeights` chunk), bytes.
    pub admin_max_message_bytes: usize,
    /// Largest checkpoint a `LoadWeights` upload may stream, bytes (both files).
    pub max_upload_bytes: u64,
    /// Where uploads are staged before loading (`None`: the system's temporary directory).
    pub upload_dir: Option<PathBuf>,
    /// Versions kept in memory for `Rollback`, the serving one included.
    pub keep_versions: usize,
    /// Longest the warm-up forward of a new checkpoint may take, ms.
    pub warmup_budget_ms: u64,
    /// Nice value of the thread that loads and validates a checkpoint (0-19).
    pub reload_nice: i32,
    /// Longest a superseded version keeps serving the live episodes that
    /// began on it, s: versions are pinned per episode (a swap decides what
    /// new episodes start on), and an episode still on a version this long
    /// after it stopped taking new episodes moves to the serving one at its
    /// next tick, its window restarting, with a `VERSION_DRAINED` alert.
    /// 0: never (such episodes keep their version until they end or idle out).
    pub version_drain_s: f64,
    /// Gone: the paced moves of swarms onto a new version it set are
    /// replaced by versions pinned per episode (`version_drain_s`). Kept
    /// only so that a file naming it is refused with that explanation.
    pub reload_rebuilds_per_s: Option<f64>,
    /// A directory watched for new checkpoint directories (`None`: no watching).
    pub watch_dir: Option<PathBuf>,
    /// How often the watched directory is polled, ms.
    pub watch_interval_ms: u64,
    /// Alerts buffered per `WatchAlerts` watcher.
    pub alert_buffer: usize,
    /// The HVU-damage safety monitor.
    pub monitor: MonitorConfig,
    /// The attacker-behaviour anomaly flag.
    pub anomaly: AnomalyConfig,
    /// The defensive posture (fallback, monitor and operator override).
    pub defense: DefenseConfig,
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
            limits: wire::Limits::default(),
            max_batch_swarms: 64,
            batch_window_us: 0,
            max_queued: 4096,
            max_in_flight_per_connection: 1024,
            cache_precision: policy::CachePrecision::F32,
            weight_precision: policy::WeightPrecision::F32,
            inference_threads: 0,
            drain_timeout_s: 10,
            tls_cert: None,
            tls_key: None,
            admin_listen: SocketAddr::from(([127, 0, 0, 1], 50052)),
            admin_token_file: None,
            admin_tls_cert: None,
            admin_tls_key: None,
            admin_max_message_bytes: 4 * 1024 * 1024,
            max_upload_bytes: 1 << 30,
            upload_dir: None,
            keep_versions: 5,
            warmup_budget_ms: 2_000,
            reload_nice: 10,
            version_drain_s: 3600.0,
            reload_rebuilds_per_s: None,
            watch_dir: None,
            watch_interval_ms: 1_000,
            alert_buffer: 1024,
            monitor: MonitorConfig::default(),
            anomaly: AnomalyConfig::default(),
            defense: DefenseConfig::default(),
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
        self.limits.validate()?;
        anyhow::ensure!(
            self.max_batch_swarms > 0,
            "max_batch_swarms must be positive"
        );
        anyhow::ensure!(self.max_queued > 0, "max_queued must be positive");
        anyhow::ensure!(self.idle_timeout_s > 0, "idle_timeout_s must be positive");
        anyhow::ensure!(
            self.tls_cert.is_some() == self.tls_key.is_some(),
            "tls_cert and tls_key go together"
        );
        anyhow::ensure!(
            self.admin_tls_cert.is_some() == self.admin_tls_key.is_some(),
            "admin_tls_cert and admin_tls_key go together"
        );
        anyhow::ensure!(
            self.admin_max_message_bytes >= 64 * 1024,
            "admin_max_message_bytes must be at least 65536"
        );
        anyhow::ensure!(self.keep_versions > 0, "keep_versions must be positive");
        anyhow::ensure!(
            self.warmup_budget_ms > 0,
            "warmup_budget_ms must be positive"
        );
        anyhow::ensure!(
            (0..=19).contains(&self.reload_nice),
            "reload_nice must be in 0..=19"
        );
        anyhow::ensure!(
            self.reload_rebuilds_per_s.is_none(),
            "reload_rebuilds_per_s is no longer a setting: versions are pinned per episode \
             (live episodes finish on the version they began on, new ones start on the \
             serving one); delete the line, and see version_drain_s"
        );
        anyhow::ensure!(
            self.version_drain_s.is_finite() && self.version_drain_s >= 0.0,
            "version_drain_s must be >= 0 (0: never move an episode off its version)"
        );
        anyhow::ensure!(
            self.watch_interval_ms > 0,
            "watch_interval_ms must be positive"
        );
        anyhow::ensure!(self.alert_buffer > 0, "alert_buffer must be positive");
        self.monitor.validate()?;
        self.anomaly.validate()?;
        self.defense.validate()
    }

    /// The admin listener's TLS pair: its own, else the policy listener's.
    pub fn admin_tls(&self) -> Option<(PathBuf, PathBuf)> {
        match (&self.admin_tls_cert, &self.admin_tls_key) {
            (Some(c), Some(k)) => Some((c.clone(), k.clone())),
            _ => self.policy_tls(),
        }
    }

    /// The policy listener's TLS pair.
    pub fn policy_tls(&self) -> Option<(PathBuf, PathBuf)> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Some((c.clone(), k.clone())),
            _ => None,
        }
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
        // Every setting it writes out has its default value.
        let d = ServiceConfig::default();
        assert_eq!(cfg.admin_listen, d.admin_listen);
        assert_eq!(cfg.keep_versions, d.keep_versions);
        assert_eq!(cfg.max_upload_bytes, d.max_upload_bytes);
        assert_eq!(cfg.admin_max_message_bytes, d.admin_max_message_bytes);
        assert_eq!(cfg.warmup_budget_ms, d.warmup_budget_ms);
        assert_eq!(cfg.reload_nice, d.reload_nice);
        assert_eq!(cfg.version_drain_s, d.version_drain_s);
        assert_eq!(cfg.watch_interval_ms, d.watch_interval_ms);
        assert_eq!(cfg.alert_buffer, d.alert_buffer);
        assert_eq!(cfg.monitor, d.monitor);
        assert_eq!(cfg.anomaly, d.anomaly);
        assert_eq!(cfg.defense, d.defense);
        assert_eq!(cfg.limits, d.limits);
        assert_eq!(cfg.cache_precision, d.cache_precision);
        assert_eq!(cfg.weight_precision, d.weight_precision);
        assert_eq!(cfg.admin_tls(), None);
    }

    #[test]
    fn the_cache_precision_is_f32_or_f16_and_nothing_else() {
        let cfg = toml::from_str::<ServiceConfig>("cache_precision = \"f16\"").unwrap();
        assert_eq!(cfg.cache_precision, policy::CachePrecision::F16);
        let err = toml::from_str::<ServiceConfig>("cache_precision = \"bf16\"")
            .unwrap_err()
            .to_string();
        assert!(err.contains("bf16") && err.contains("f16"), "{err}");
    }

    #[test]
    fn the_weight_precision_is_f32_bf16_or_int8() {
        for (name, p) in [
            ("f32", policy::WeightPrecision::F32),
            ("bf16", policy::WeightPrecision::Bf16),
            ("int8", policy::WeightPrecision::Int8),
        ] {
            let cfg =
                toml::from_str::<ServiceConfig>(&format!("weight_precision = \"{name}\"")).unwrap();
            assert_eq!(cfg.weight_precision, p);
        }
        let err = toml::from_str::<ServiceConfig>("weight_precision = \"f16\"")
            .unwrap_err()
            .to_string();
        assert!(err.contains("f16") && err.contains("int8"), "{err}");
    }

    #[test]
    fn the_admin_listener_falls_back_to_the_policy_tls_pair() {
        let mut cfg = ServiceConfig {
            tls_cert: Some("p.crt".into()),
            tls_key: Some("p.key".into()),
            ..ServiceConfig::default()
        };
        cfg.validate().unwrap();
        assert_eq!(cfg.admin_tls(), Some(("p.crt".into(), "p.key".into())));
        cfg.admin_tls_cert = Some("a.crt".into());
        assert!(cfg.validate().is_err(), "half a pair");
        cfg.admin_tls_key = Some("a.key".into());
        assert_eq!(cfg.admin_tls(), Some(("a.crt".into(), "a.key".into())));
    }

    #[test]
    fn unknown_fields_are_refused() {
        let err = toml::from_str::<ServiceConfig>("budget = 3").unwrap_err();
        assert!(err.to_string().contains("unknown field"), "{err}");
    }

    #[test]
    fn the_retired_rebuild_rate_is_refused_with_what_replaced_it() {
        let cfg = toml::from_str::<ServiceConfig>("reload_rebuilds_per_s = 5.0").unwrap();
        let err = cfg.validate().unwrap_err().to_string();
        assert!(
            err.contains("pinned per episode") && err.contains("version_drain_s"),
            "{err}"
        );
        let cfg = toml::from_str::<ServiceConfig>("version_drain_s = -1.0").unwrap();
        assert!(cfg.validate().is_err());
    }
}
