//! The coordinator daemon: the job store (SQLite), the worker registry
//! with leases, block-cyclic assignment through job epochs, frame assembly
//! (PNG frames and the animated GIF), and the gRPC API for workers and the
//! CLI.
//!
//! Rooms: `service` (domain logic: queue, epochs, assembly, watch) over
//! `job_store` (SQLite) and `registry` (leases); `grpc` (the thin adapter,
//! with `grpc::convert` the one place wire types meet domain types);
//! `files` (PNG and GIF writing); `dashboard` (the web dashboard and
//! `/metrics` over the service, on `listen_http`); `config`.
//!
//! Invariants:
//! - `service`, `registry` and `job_store` see no `pb::` or `tonic` types
//!   and take time as an argument; `grpc` is a thin adapter;
//! - `run` takes its configuration as values and a shutdown future;
//! - file writes run on blocking threads, never on the runtime's threads;
//!   epochs are planned on the planner thread, never under the lock;
//! - the API server sends HTTP/2 keepalives, so a peer that vanished is
//!   found even on an idle stream.
//! - the API is served with TLS (client certificates verified against the
//!   cluster CA) unless the configuration says `insecure`; `auth` checks
//!   the caller of every RPC.

pub mod auth;
pub mod config;
pub mod dashboard;
pub mod files;
pub mod grpc;
pub mod health;
pub mod job_store;
pub mod registry;
pub mod service;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use paravol_proto::pb::coordinator_server::CoordinatorServer;

use crate::config::Settings;
use crate::job_store::JobStore;
use crate::service::{Service, Shared};

/// The addresses the coordinator bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bound {
    /// The gRPC API.
    pub grpc: SocketAddr,
    /// The web dashboard and `/metrics` (when `listen_http` is set).
    pub http: Option<SocketAddr>,
}

/// Runs the coordinator until `shutdown` completes. `ready` is told the
/// bound gRPC address once it listens.
pub async fn run(
    settings: Settings,
    shutdown: impl Future<Output = ()> + Send + 'static,
    ready: Option<tokio::sync::oneshot::Sender<SocketAddr>>,
) -> Result<()> {
    let (tx, rx) = tokio::sync::oneshot::channel::<Bound>();
    if let Some(ready) = ready {
        tokio::spawn(async move {
            if let Ok(bound) = rx.await {
                let _ = ready.send(bound.grpc);
            }
        });
    }
    serve(settings, shutdown, Some(tx)).await
}

/// Runs the coordinator, and its dashboard when `listen_http` is set,
/// until `shutdown` completes. `ready` is told both addresses once bound.
pub async fn serve(
    settings: Settings,
    shutdown: impl Future<Output = ()> + Send + 'static,
    ready: Option<tokio::sync::oneshot::Sender<Bound>>,
) -> Result<()> {
    let cfg = &settings.config;
    std::fs::create_dir_all(&cfg.state_dir)
        .with_context(|| format!("creating {}", cfg.state_dir.display()))?;
    let db = cfg.state_dir.join("jobs.sqlite");
    let store =
        JobStore::open(&db).with_context(|| format!("opening the job store {}", db.display()))?;
    let mut service = Service::new(
        store,
        cfg.data_root.clone(),
        cfg.state_dir.clone(),
        cfg.lease_ms,
        settings
            .secrets
            .token
            .as_ref()
            .map(|t| t.expose().to_string()),
    )
    .with_policy(cfg.policy());
    let resumed = service
        .resume(service::unix_now_ms())
        .context("resuming unfinished jobs")?;
    if resumed > 0 {
        tracing::info!(
            jobs = resumed,
            "resuming unfinished jobs once workers register"
        );
    }
    let metrics = service.metrics();
    let shared = start_service(service)?;
    // Leases: check often enough that a lost worker is found within the
    // lease plus a quarter second.
    {
        let shared = shared.clone();
        tokio::spawn(async move {
            let mut every = tokio::time::interval(Duration::from_millis(100));
            loop {
                every.tick().await;
                let now = shared.now_ms();
                shared.lock().tick(now);
            }
        });
    }
    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .with_context(|| format!("binding {}", settings.listen))?;
    let addr = listener.local_addr()?;
    tracing::info!(listen = %addr, state = %cfg.state_dir.display(), data_root = %cfg.data_root.display(), "coordinator listening");
    let (http_stop_tx, http_stop_rx) = tokio::sync::oneshot::channel::<()>();
    let http = match settings.listen_http {
        Some(http_addr) => {
            let listener = tokio::net::TcpListener::bind(http_addr)
                .await
                .with_context(|| format!("binding the dashboard address {http_addr}"))?;
            let bound = listener.local_addr()?;
            tracing::info!(listen_http = %bound, "dashboard listening");
            let read_token = settings
                .secrets
                .read_token
                .as_ref()
                .map(|t| t.expose().to_string());
            if read_token.is_none() && !cfg.open_reads && settings.tls.is_some() {
                anyhow::bail!(
                    "the dashboard ({http_addr}) would be open to anyone: set read_token_file (or the credential read_token), or open_reads = true"
                );
            }
            let backend = Arc::new(dashboard::CoordinatorBackend::new(
                shared.clone(),
                read_token,
            ));
            tokio::spawn(async move {
                let stop = async move {
                    let _ = http_stop_rx.await;
                };
                if let Err(e) = paravol_dashboard::serve(listener, backend, metrics, stop).await {
                    tracing::error!(error = %e, "the dashboard stopped");
                }
            });
            Some(bound)
        }
        None => None,
    };
    let (health, health_service) = health::service().await;
    if let Some(tx) = ready {
        let _ = tx.send(Bound { grpc: addr, http });
    }
    // On shutdown, end the open streams first (workers register again with
    // the next coordinator; watchers are told why), then stop serving.
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    {
        let shared = shared.clone();
        let health = health.clone();
        tokio::spawn(async move {
            shutdown.await;
            health.stopping().await;
            tracing::info!("shutting down: closing worker and watcher streams");
            shared.lock().shut_down();
            let _ = http_stop_tx.send(());
            let _ = stop_tx.send(());
        });
    }
    let shutdown = async move {
        let _ = stop_rx.await;
    };
    let auth = Arc::new(auth::Auth::new(&settings).with_metrics(shared.lock().metrics()));
    let service = CoordinatorServer::new(shared)
        .max_decoding_message_size(paravol_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(paravol_proto::MAX_MESSAGE_BYTES);
    let service = tonic::service::interceptor::InterceptedService::new(service, auth::layer(auth));
    let mut server = server_builder();
    if let Some(tls) = &settings.tls {
        // Client certificates are verified against the CA when presented,
        // and optional at the handshake: `JoinCluster` and token-carrying
        // users come without one; `auth` decides per RPC.
        // The chain carries the CA after the leaf, so a worker that has
        // only the CA's hash (`ca_cert_hash`) can find it and check it.
        let chain = format!("{}\n{}", tls.cert_pem.trim_end(), tls.ca_pem);
        let config = tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(chain, tls.key_pem()))
            .client_ca_root(tonic::transport::Certificate::from_pem(&tls.ca_pem))
            .client_auth_optional(true);
        server = server
            .tls_config(config)
            .context("the coordinator's TLS configuration")?;
        tracing::info!(identity = %tls.identity, "mutual TLS on the coordinator API");
    } else {
        tracing::warn!(listen = %addr, "INSECURE: the coordinator API is plain text and trusts every client; for loopback experiments only");
    }
    health.serving(addr).await;
    server
        .add_service(health_service)
        .add_service(service)
        .serve_with_incoming_shutdown(
            tokio_stream::wrappers::TcpListenerStream::new(listener),
            shutdown,
        )
        .await
        .context("serving the coordinator API")?;
    Ok(())
}

/// The service behind its lock, with its planner thread started and the
/// animations a resume found due handed to the file writers.
fn start_service(mut service: Service) -> Result<Shared> {
    let due = service.take_due_gifs();
    let shared = Shared::new(service);
    service::planner::spawn(&shared).context("starting the planner thread")?;
    for gif in due {
        tracing::info!(
            job = gif.job,
            "every frame was written before the restart: writing the animation"
        );
        files::write_gif(shared.clone(), gif);
    }
    Ok(shared)
}

/// How long the API server waits for a keepalive answer, and how often it
/// asks.
const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);

/// The API server's transport settings: HTTP/2 and TCP keepalive, so a
/// worker or watcher that vanished is noticed on an idle stream too.
fn server_builder() -> tonic::transport::Server {
    tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .tcp_keepalive(Some(KEEPALIVE_INTERVAL))
}
