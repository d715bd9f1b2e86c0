//! The real service started inside another process on loopback: what the
//! sim client's `--spawn`, the end-to-end tests and the benchmarks run.
//! The same [`App`], listeners and graceful drain as `picket-service`,
//! bound to `127.0.0.1:0`.

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::admin::{self, AdminToken};
use crate::config::ServiceConfig;
use crate::{server, App};

/// A policy service running inside this process. Dropping it begins a
/// graceful shutdown; [`InProcess::shutdown`] also waits for the drain.
pub struct InProcess {
    /// Where the `PolicyService` listens.
    pub addr: SocketAddr,
    /// Where the `PolicyAdmin` API listens, when started with a token.
    pub admin_addr: Option<SocketAddr>,
    /// The application core (sessions, model, guards).
    pub app: Arc<App>,
    stop: watch::Sender<bool>,
    done: Option<JoinHandle<anyhow::Result<()>>>,
}

impl InProcess {
    /// Validates `cfg`, loads its checkpoint and serves it on
    /// `127.0.0.1:0`; with `admin`, the admin API too, on a second loopback
    /// listener accepting that token. Must be called inside a tokio runtime.
    pub async fn start(cfg: ServiceConfig, admin: Option<AdminToken>) -> anyhow::Result<Self> {
        cfg.validate()?;
        let model = crate::load_model(&cfg.checkpoint, cfg.cache_precision, cfg.weight_precision)?;
        let app = App::new(cfg, model)?;
        let (stop, stopped) = watch::channel(false);
        let signal = |mut rx: watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|v| *v).await;
        };
        let mut admin_addr = None;
        if let Some(token) = admin {
            let l = bind().await?;
            admin_addr = Some(l.local_addr()?);
            tokio::spawn(admin::serve(app.clone(), l, token, signal(stopped.clone())));
        }
        let listener = bind().await?;
        let addr = listener.local_addr()?;
        let done = tokio::spawn(server::serve(app.clone(), listener, signal(stopped)));
        Ok(Self {
            addr,
            admin_addr,
            app,
            stop,
            done: Some(done),
        })
    }

    /// `http://ADDR` of the `PolicyService`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Begins the graceful shutdown of both listeners (in-flight calls drain).
    pub fn begin_shutdown(&self) {
        let _ = self.stop.send(true);
    }

    /// Shuts down and waits until the server has drained and stopped; the
    /// server's own error, if it failed.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        self.begin_shutdown();
        match self.done.take() {
            Some(h) => h.await.context("the service task panicked")?,
            None => Ok(()),
        }
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        self.begin_shutdown();
    }
}

async fn bind() -> anyhow::Result<TcpListener> {
    TcpListener::bind("127.0.0.1:0")
        .await
        .context("cannot bind 127.0.0.1:0")
}
