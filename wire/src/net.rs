//! What every Picket listener and client does the same way: accept with
//! `TCP_NODELAY`, present the bearer token, stop on SIGINT or SIGTERM.

use anyhow::Context;
use tokio::net::TcpListener;
use tonic::Request;

/// The routing header: clients send the swarm id in it so a router can hash
/// on it; the service refuses a request whose header and body disagree.
pub const SWARM_HEADER: &str = "x-swarm-id";

/// The accepted connections of `listener`, each with `TCP_NODELAY` set.
/// Serving a bound listener through tonic's `serve_with_incoming*` skips
/// the server builder's own `tcp_nodelay`, and with Nagle's algorithm on an
/// accepted socket a small reply can wait for the client's delayed ACK
/// (about 40 ms here): the one-swarm flat-out p99.9 of `Act` went from
/// 43 ms to 14 ms with it off (BENCHMARKS.md, section 3). Every Picket
/// listener (policy, admin, trainer) accepts through this.
pub fn incoming(listener: TcpListener) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// A request carrying `authorization: Bearer <token>` (surrounding
/// whitespace of the token ignored).
pub fn authorized<T>(msg: T, token: &str) -> anyhow::Result<Request<T>> {
    let mut r = Request::new(msg);
    r.metadata_mut().insert(
        "authorization",
        format!("Bearer {}", token.trim())
            .parse()
            .context("the token is not a valid header value")?,
    );
    Ok(r)
}

/// Installs the SIGINT (Ctrl-C) and, on Unix, SIGTERM handlers now, and
/// returns what resolves at the first of them: what a binary's servers
/// drain on. Call it before anything slow at start-up (loading a
/// checkpoint, warming the inference workers): until a handler is
/// installed, a SIGTERM kills the process with the default action (exit
/// 143) instead of draining it, and an orchestrator sends one whenever it
/// likes.
pub fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()> + Send> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut int = signal(SignalKind::interrupt()).context("cannot handle SIGINT")?;
        let mut term = signal(SignalKind::terminate()).context("cannot handle SIGTERM")?;
        Ok(async move {
            tokio::select! {
                _ = int.recv() => {}
                _ = term.recv() => {}
            }
        })
    }
    #[cfg(not(unix))]
    Ok(async {
        let _ = tokio::signal::ctrl_c().await;
    })
}
