//! The gRPC side of the sim client: a `PolicyService` client that sends the
//! `x-swarm-id` routing header and a per-call deadline. (`--spawn` starts
//! the real service in this process with `service::spawn::InProcess`.)

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use proto::policy::v1 as pb;
use proto::policy::v1::policy_service_client::PolicyServiceClient;
use tonic::transport::{Channel, Endpoint};
use wire::net::SWARM_HEADER;

/// A cheap-to-clone client of one policy service (one HTTP/2 connection).
#[derive(Clone)]
pub struct PolicyClient {
    inner: PolicyServiceClient<Channel>,
    deadline: Duration,
}

impl PolicyClient {
    /// Connects to `url` (e.g. `http://127.0.0.1:50051`); every `Act` carries
    /// `deadline` as its gRPC timeout.
    pub async fn connect(url: &str, deadline: Duration) -> anyhow::Result<PolicyClient> {
        let channel = Endpoint::from_shared(url.to_string())
            .with_context(|| format!("bad server url {url:?}"))?
            .tcp_nodelay(true)
            .connect_timeout(Duration::from_secs(10))
            .connect()
            .await
            .with_context(|| format!("cannot connect to {url}"))?;
        Ok(PolicyClient {
            inner: PolicyServiceClient::new(channel),
            deadline,
        })
    }

    /// The per-call deadline.
    pub fn deadline(&self) -> Duration {
        self.deadline
    }

    /// One tick: `Act` with the routing header and the deadline.
    pub async fn act(&mut self, req: pb::ActRequest) -> Result<pb::ActResponse, tonic::Status> {
        let swarm = tonic::metadata::MetadataValue::try_from(req.swarm_id.as_str())
            .map_err(|_| tonic::Status::invalid_argument("swarm_id is not a valid header value"))?;
        let mut r = tonic::Request::new(req);
        r.metadata_mut().insert(SWARM_HEADER, swarm);
        r.set_timeout(self.deadline);
        Ok(self.inner.act(r).await?.into_inner())
    }

    /// Frees the episode's session on the service.
    pub async fn end_episode(
        &mut self,
        swarm_id: &str,
        episode_id: &str,
        outcome: pb::EpisodeOutcome,
    ) -> Result<pb::EndEpisodeResponse, tonic::Status> {
        let mut r = tonic::Request::new(pb::EndEpisodeRequest {
            swarm_id: swarm_id.to_string(),
            episode_id: episode_id.to_string(),
            outcome: outcome as i32,
        });
        if let Ok(v) = tonic::metadata::MetadataValue::try_from(swarm_id) {
            r.metadata_mut().insert(SWARM_HEADER, v);
        }
        r.set_timeout(Duration::from_secs(5));
        Ok(self.inner.end_episode(r).await?.into_inner())
    }
}

/// The bundled, seeded (untrained) checkpoint, relative to the repository root.
pub fn default_checkpoint() -> PathBuf {
    PathBuf::from("checkpoints/default")
}
