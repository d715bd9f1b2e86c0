//! Pushing a checkpoint into a running policy service: the checkpoint's
//! two files streamed to `picket.admin.v1.PolicyAdmin/LoadWeights` with the
//! admin bearer token (`--push URL --push-token-file PATH`), the outcome
//! logged and kept as a [`PushReport`]. A push that fails (refused by the
//! service's validation, a wrong token, the service down) is reported and
//! never stops training. With [`PushTarget::canary`] (`--push-canary-share`)
//! each checkpoint goes in as a canary the service promotes or rolls back by
//! itself; a push while the previous canary still runs is refused
//! (FAILED_PRECONDITION) and the next checkpoint is pushed at the next
//! publication.
//!
//! A push blocks its caller until the service answered (it validates and
//! warms the checkpoint up before answering) or [`PushTarget::timeout`]
//! passed. It runs on a thread of its own with its own small runtime, so
//! callers may be plain threads (the training loop) or tokio tasks alike.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use policy::checkpoint::{MANIFEST_FILE, WEIGHTS_FILE};
use proto::admin::v1 as pb;
use proto::admin::v1::policy_admin_client::PolicyAdminClient;

/// Bytes per streamed chunk (the admin API's recommended size).
pub const CHUNK_BYTES: usize = 1 << 20;

/// Where and how to push.
#[derive(Clone)]
pub struct PushTarget {
    /// The policy service's admin URL, e.g. `http://127.0.0.1:50052`
    /// (`https://` with TLS).
    pub url: String,
    /// CA certificate (PEM) to trust for an `https://` URL.
    pub ca_cert: Option<PathBuf>,
    /// Longest wait for one push, connection included.
    pub timeout: Duration,
    /// Push each checkpoint as a canary with this policy (`None`: serve it
    /// to every new episode).
    pub canary: Option<pb::CanaryPolicy>,
    token: String,
}

impl std::fmt::Debug for PushTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PushTarget")
            .field("url", &self.url)
            .field("ca_cert", &self.ca_cert)
            .field("timeout", &self.timeout)
            .field("canary", &self.canary)
            .field("token", &"..")
            .finish()
    }
}

impl PushTarget {
    /// A target with the token `token` (surrounding whitespace ignored).
    pub fn new(url: &str, token: &str, ca_cert: Option<PathBuf>) -> anyhow::Result<Self> {
        tonic::transport::Endpoint::from_shared(url.to_string())
            .with_context(|| format!("--push: bad URL {url:?}"))?;
        let token = token.trim().to_string();
        anyhow::ensure!(!token.is_empty(), "the push token is empty");
        // It travels in a header: check now rather than at the first push.
        wire::net::authorized((), &token).context("the push token")?;
        Ok(Self {
            url: url.to_string(),
            ca_cert,
            timeout: Duration::from_secs(120),
            canary: None,
            token,
        })
    }

    /// A target whose token is read from `token_file`.
    pub fn from_file(
        url: &str,
        token_file: &Path,
        ca_cert: Option<PathBuf>,
    ) -> anyhow::Result<Self> {
        let token = std::fs::read_to_string(token_file)
            .with_context(|| format!("cannot read the push token file {}", token_file.display()))?;
        Self::new(url, &token, ca_cert)
            .with_context(|| format!("push token file {}", token_file.display()))
    }
}

/// What the service answered to a push that it took.
#[derive(Debug, Clone, PartialEq)]
pub struct Served {
    /// The version that served before.
    pub previous_version: String,
    /// The service's load (read, hash and shape checks), ms.
    pub load_ms: f64,
    /// The service's warm-up forward, ms.
    pub warmup_ms: f64,
}

/// Why a push did not take.
#[derive(Debug, Clone, PartialEq)]
pub struct Refused {
    /// The gRPC status (UNAVAILABLE when the service could not be reached,
    /// DEADLINE_EXCEEDED after [`PushTarget::timeout`]).
    pub code: tonic::Code,
    /// The service's (or the connection's) reason.
    pub message: String,
}

/// One push and what came of it.
#[derive(Debug, Clone, PartialEq)]
pub struct PushReport {
    /// The admin URL pushed to.
    pub target: String,
    /// The checkpoint version pushed.
    pub version: String,
    /// The outcome.
    pub result: Result<Served, Refused>,
    /// When it finished, ms since the Unix epoch.
    pub unix_ms: u64,
    /// Pushes that succeeded so far (this one included).
    pub succeeded: u64,
    /// Pushes that failed so far (this one included).
    pub failed: u64,
}

impl PushReport {
    /// Whether the service serves the pushed version now.
    pub fn ok(&self) -> bool {
        self.result.is_ok()
    }
}

/// Pushes checkpoints to one target, counting outcomes.
#[derive(Debug)]
pub struct Pusher {
    target: PushTarget,
    succeeded: u64,
    failed: u64,
}

impl Pusher {
    /// A pusher to `target`.
    pub fn new(target: PushTarget) -> Self {
        Self {
            target,
            succeeded: 0,
            failed: 0,
        }
    }

    /// Streams the checkpoint at `dir` (of version `version`) to the
    /// service and waits for its answer; logs and returns the outcome.
    pub fn push(&mut self, dir: &Path, version: &str) -> PushReport {
        let target = self.target.clone();
        let result = std::thread::scope(|s| {
            s.spawn(|| {
                let rt = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .map_err(|e| Refused {
                        code: tonic::Code::Internal,
                        message: format!("cannot start the push runtime: {e}"),
                    })?;
                rt.block_on(async {
                    match tokio::time::timeout(target.timeout, load_weights(&target, dir)).await {
                        Ok(r) => r,
                        Err(_) => Err(Refused {
                            code: tonic::Code::DeadlineExceeded,
                            message: format!("no answer within {:?}", target.timeout),
                        }),
                    }
                })
            })
            .join()
            .unwrap_or_else(|_| {
                Err(Refused {
                    code: tonic::Code::Internal,
                    message: "the push thread panicked".into(),
                })
            })
        });
        let result = result.and_then(|r| {
            if r.version == version {
                Ok(Served {
                    previous_version: r.previous_version,
                    load_ms: r.load_ms,
                    warmup_ms: r.warmup_ms,
                })
            } else {
                Err(Refused {
                    code: tonic::Code::Unknown,
                    message: format!("the service answered version {:?}", r.version),
                })
            }
        });
        match &result {
            Ok(s) => {
                self.succeeded += 1;
                tracing::info!(
                    target = %self.target.url,
                    version,
                    previous = %s.previous_version,
                    load_ms = s.load_ms,
                    warmup_ms = s.warmup_ms,
                    "pushed checkpoint: the policy service serves it"
                );
            }
            Err(r) => {
                self.failed += 1;
                tracing::warn!(
                    target = %self.target.url,
                    version,
                    code = ?r.code,
                    reason = %r.message,
                    "push refused; training goes on"
                );
            }
        }
        PushReport {
            target: self.target.url.clone(),
            version: version.to_string(),
            result,
            unix_ms: wire::unix_ms(),
            succeeded: self.succeeded,
            failed: self.failed,
        }
    }
}

fn refused(code: tonic::Code, message: impl Into<String>) -> Refused {
    Refused {
        code,
        message: message.into(),
    }
}

/// One `LoadWeights` call streaming `dir`.
async fn load_weights(target: &PushTarget, dir: &Path) -> Result<pb::LoadWeightsResponse, Refused> {
    let mut requests =
        wire::upload::checkpoint_requests(dir, &[MANIFEST_FILE, WEIGHTS_FILE], CHUNK_BYTES)
            .map_err(|e| refused(tonic::Code::Internal, format!("{e:#}")))?;
    if let Some(first) = requests.first_mut() {
        first.canary.clone_from(&target.canary);
    }
    let mut endpoint = tonic::transport::Endpoint::from_shared(target.url.clone())
        .map_err(|e| refused(tonic::Code::InvalidArgument, format!("bad URL: {e}")))?
        .connect_timeout(Duration::from_secs(10));
    if let Some(ca) = &target.ca_cert {
        let pem = std::fs::read(ca).map_err(|e| {
            refused(
                tonic::Code::Internal,
                format!("cannot read {}: {e}", ca.display()),
            )
        })?;
        endpoint = endpoint
            .tls_config(
                tonic::transport::ClientTlsConfig::new()
                    .ca_certificate(tonic::transport::Certificate::from_pem(pem)),
            )
            .map_err(|e| refused(tonic::Code::InvalidArgument, format!("TLS: {e}")))?;
    }
    let channel = endpoint.connect().await.map_err(|e| {
        refused(
            tonic::Code::Unavailable,
            format!("cannot connect to {}: {e}", target.url),
        )
    })?;
    let request = wire::net::authorized(tokio_stream::iter(requests), &target.token)
        .map_err(|e| refused(tonic::Code::InvalidArgument, format!("{e:#}")))?;
    PolicyAdminClient::new(channel)
        .load_weights(request)
        .await
        .map(tonic::Response::into_inner)
        .map_err(|s| refused(s.code(), s.message()))
}
