//! zmpc-server: MPC sessions as a service over Zenoh, with an HTTP admin API and an
//! embedded store.
//!
//! # Layout
//! The modules are private; the crate's API is [`RunningServer`], [`run`],
//! [`ServerArgs`] and [`ServerConfig`], [`shutdown_signal`], [`init_tracing`],
//! [`parse_zenoh_cfg`] (for `zmpc-router`) and, with the feature `demo`, `run_demo`.
//! - `config`: flags and environment, validated into a `ServerConfig`.
//! - `registry`: the sessions, one `zmpc_control::Controller` each, shared by every
//!   interface: the map and quotas, config writes, the cluster views, the step's hot
//!   path, the admin views.
//! - `recorder`: each session's recording, a preallocated ring of wire bytes.
//! - `store`: the SQLite store of configurations, written before any reply.
//! - `bus`: the Zenoh queryables, subscribers and liveliness tokens; each session's
//!   keys are declared by the one server that claims it.
//! - `membership`: the live servers and rendezvous ownership of sessions (no IO).
//! - `claims`: which server answers a session right now: liveliness tokens per
//!   session, and the rule that makes a new owner wait for the old one.
//! - `cluster`: membership from liveliness, config replication, joining.
//! - `http`: the axum admin API, with the dashboard's routes merged in.
//! - `dashboard`: the pages, the login, the live view and the recording download.
//! - `auth`: the admin token, by header or cookie, and the middleware that guards
//!   `/api/v1`.
//! - `limits`: the session quota, the memory budget and the per-session step rate.
//! - `metrics`: counters for `GET /metrics`.
//! - `error`: `ServiceError`, each variant with its wire code, and `Refused`, an
//!   error with the seq it is about, as every interface answers it.
//! - `demo` (the default feature `demo`): the server plus an edge agent, for the
//!   README's first command.
//!
//! Shutdown follows mini-redis: [`run`] takes a shutdown future; when it resolves the
//! server stops taking work, finishes in-flight replies, flushes the store and closes
//! the zenoh session before returning.

#![warn(missing_docs)]
mod auth;
mod bus;
mod claims;
mod cluster;
mod config;
mod dashboard;
#[cfg(feature = "demo")]
mod demo;
mod error;
mod http;
mod limits;
mod membership;
mod metrics;
mod recorder;
mod registry;
mod store;

#[cfg(test)]
#[path = "../../control/tests/common/counting_allocator.rs"]
mod counting_allocator;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use tokio_util::sync::CancellationToken;

use cluster::Cluster;
pub use config::{ServerArgs, ServerConfig, parse_zenoh_cfg};
#[cfg(feature = "demo")]
pub use demo::run as run_demo;
use membership::Membership;
use metrics::Metrics;
use registry::Registry;
use store::Store;

/// Why the server could not start or stop cleanly.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The store could not be opened or restored.
    #[error("store: {0}")]
    Store(#[from] store::StoreError),
    /// Zenoh refused the configuration or could not open.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The HTTP address could not be bound.
    #[error("cannot listen on {address} for HTTP: {source}")]
    Http {
        /// The address.
        address: SocketAddr,
        /// The IO error.
        source: std::io::Error,
    },
}

/// A started server.
#[derive(Debug)]
pub struct RunningServer {
    /// The bound HTTP address (useful with port 0).
    http_addr: SocketAddr,
    /// The zenoh id of the server's session.
    zenoh_id: String,
    /// The sessions.
    registry: Arc<Registry>,
    /// The zenoh session.
    zenoh: zenoh::Session,
    /// The zenoh interface.
    bus: bus::Bus,
    /// The cluster's replication and membership.
    cluster: Arc<Cluster>,
    /// Stops the HTTP server.
    http_stop: CancellationToken,
    /// The HTTP server task.
    http_task: tokio::task::JoinHandle<()>,
    /// The store, flushed at shutdown.
    store: Arc<Store>,
}

impl RunningServer {
    /// Opens the store and zenoh, restores the sessions, joins the cluster (aligning
    /// the store with the live servers'), and starts the bus and the HTTP API.
    pub async fn start(config: &ServerConfig) -> Result<Self, ServerError> {
        let store = Arc::new(Store::open(&config.data_dir)?);
        tracing::info!(path = %store.path().display(), "store opened");
        let zenoh_config = config
            .zenoh_config()
            .map_err(|error| ServerError::Zenoh(error.to_string()))?;
        let client_mode = zenoh_config.get_json("mode").is_ok_and(|mode| mode.contains("client"));
        let zenoh = zenoh::open(zenoh_config)
            .await
            .map_err(|error| ServerError::Zenoh(error.to_string()))?;
        let zenoh_id = zenoh.zid().to_string();
        let registry = Arc::new(Registry::restore(
            Arc::clone(&store),
            Arc::new(Metrics::default()),
            config.limits.clone(),
            Arc::new(if client_mode {
                Membership::new(zenoh_id.clone()).confirming_isolation()
            } else {
                Membership::new(zenoh_id.clone())
            }),
        )?);
        let cluster = Arc::new(
            Cluster::join(zenoh.clone(), config.keys.clone(), Arc::clone(&registry))
                .await
                .map_err(|error| ServerError::Zenoh(error.to_string()))?,
        );
        let bus = bus::start(zenoh.clone(), config.keys.clone(), Arc::clone(&cluster))
            .await
            .map_err(|error| ServerError::Zenoh(error.to_string()))?;
        tracing::info!(zenoh_id = %zenoh_id, listen = ?config.listen, prefix = config.keys.prefix(), "zenoh ready");

        let listener = tokio::net::TcpListener::bind(config.http)
            .await
            .map_err(|source| ServerError::Http {
                address: config.http,
                source,
            })?;
        let http_addr = listener.local_addr().map_err(|source| ServerError::Http {
            address: config.http,
            source,
        })?;
        let http_stop = CancellationToken::new();
        let app = http::router(
            Arc::clone(&cluster),
            auth::AdminToken::new(config.admin_token.as_deref()),
            dashboard::LiveViews::new(http_stop.clone()),
        );
        let stop = http_stop.clone();
        let http_task = tokio::spawn(async move {
            if let Err(error) = axum::serve(listener, app)
                .with_graceful_shutdown(stop.cancelled_owned())
                .await
            {
                tracing::error!(%error, "HTTP server failed");
            }
        });
        tracing::info!(%http_addr, auth = config.admin_token.is_some(), "HTTP admin API ready");
        Ok(Self {
            http_addr,
            zenoh_id,
            registry,
            zenoh,
            bus,
            cluster,
            http_stop,
            http_task,
            store,
        })
    }

    /// The bound HTTP address.
    pub fn http_addr(&self) -> SocketAddr {
        self.http_addr
    }

    /// The zenoh id of the server's session.
    pub fn zenoh_id(&self) -> &str {
        &self.zenoh_id
    }

    /// Session `id`'s config, counters and owner, as `GET /api/v1/sessions/{id}`
    /// answers them; `None` without such a session.
    pub fn session_status(&self, id: &str) -> Option<zmpc_proto::SessionStatus> {
        self.registry.status(id).ok()
    }

    /// Whether session `id`'s steps and preparations run on the blocking pool (its
    /// worst-case step is heavy, or it is a nonlinear session on a model) rather than on
    /// zenoh's or an async worker's thread; `None` without such a session.
    pub fn steps_on_blocking_pool(&self, id: &str) -> Option<bool> {
        self.registry.hosted(id).ok().map(|hosted| hosted.is_heavy())
    }

    /// Stops taking work, finishes in-flight replies, flushes the store and closes the
    /// zenoh session.
    pub async fn shutdown(self) {
        self.bus.stop().await;
        self.http_stop.cancel();
        if let Err(error) = self.http_task.await {
            tracing::error!(%error, "HTTP server task failed");
        }
        match Arc::try_unwrap(self.cluster) {
            Ok(cluster) => cluster.leave().await,
            Err(_) => tracing::warn!("the cluster is still referenced at shutdown"),
        }
        let store = Arc::clone(&self.store);
        match tokio::task::spawn_blocking(move || store.checkpoint()).await {
            Ok(Ok(())) => {}
            Ok(Err(error)) => tracing::error!(%error, "store checkpoint failed"),
            Err(error) => tracing::error!(%error, "store checkpoint task failed"),
        }
        if let Err(error) = self.zenoh.close().await {
            tracing::error!(%error, "closing the zenoh session failed");
        }
        tracing::info!("server stopped");
    }
}

/// Runs the server until `shutdown` resolves, then shuts it down cleanly.
pub async fn run(config: &ServerConfig, shutdown: impl Future<Output = ()>) -> Result<(), ServerError> {
    let server = RunningServer::start(config).await?;
    shutdown.await;
    tracing::info!("shutting down");
    server.shutdown().await;
    Ok(())
}

/// Logs to stderr, filtered by `RUST_LOG` (default `info,zenoh=warn`): the binaries'
/// one tracing setup.
pub fn init_tracing() {
    use tracing_subscriber::EnvFilter;
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn")))
        .with_writer(std::io::stderr)
        .init();
}

/// Resolves on SIGINT (ctrl-c) or SIGTERM.
pub async fn shutdown_signal() {
    let interrupt = async {
        if let Err(error) = tokio::signal::ctrl_c().await {
            tracing::error!(%error, "cannot listen for ctrl-c");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(error) => {
                tracing::error!(%error, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => {}
        () = terminate => {}
    }
}
