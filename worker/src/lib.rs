//! The worker daemon: registers with the coordinator and holds a lease,
//! owns its home cells (from a bricked store it can see, or made by a
//! procedural scene), keeps a software cache, serves cells to peers over
//! gRPC and QUIC, and renders the tiles it is given by running the
//! `schedule::Node` state machine (see `runner`).
//!
//! Rooms: `epoch` (what an epoch is: id, driver events, byte counters),
//! `runner` (the node driver, domain types only), `net`/`quic` (cell
//! traffic), `links` (mutual TLS under the cluster CA on every link, the
//! join with a bootstrap token, or `insecure` plain text), `grpc` (the one
//! adapter between the coordinator's messages and domain types), `config`. With `listen_http` it serves its own
//! Prometheus `/metrics` (crate `paravol-dashboard`), fed from the same
//! counters its heartbeats carry.
//!
//! Invariants:
//! - rendering and cell preparation run on rayon or the node thread, never
//!   on the async runtime's threads;
//! - one job epoch runs at a time; a new assignment stops the previous one,
//!   and messages and tiles of other epochs are dropped or refused;
//! - `run` takes its configuration as values and a shutdown future, so
//!   tests run workers with their own settings; it needs tokio's
//!   multi-thread runtime (job set-up runs in `block_in_place`);
//! - drain (the shutdown future completed: SIGTERM): the worker turns
//!   NOT_SERVING, asks the coordinator to drain it (`Leave` with `drain`),
//!   registers no more, keeps rendering its current epoch until the
//!   coordinator releases it (ends that epoch at the job's next written
//!   frame and re-deals its tiles) or `drain_timeout_ms` passes, then
//!   leaves; with nothing running it leaves at once;
//! - a peer of the epoch not reached within `peer_timeout_ms` is reported
//!   to the coordinator (`ReportEpochFailure` with `unreachable_peers`),
//!   which decides whom to drop (`net::Unreachable`).

pub mod config;
pub mod epoch;
pub mod grpc;
pub mod health;
pub mod links;
pub mod net;
pub mod quic;
pub mod runner;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use paravol_common::job::Transport;
use paravol_common::schedule::{JobPlan, NodeId};
use paravol_daemon::backoff::{Backoff, connect_forever};
use paravol_daemon::counters::WorkerCounters;
use paravol_proto::pb;
use paravol_proto::pb::coordinator_client::CoordinatorClient;
use tokio::sync::{Notify, mpsc};
use tokio_stream::StreamExt;
use tonic::transport::Channel;

use crate::config::Settings;
use crate::epoch::EpochId;
use crate::grpc::{EpochStart, Order};
use crate::net::{PeerWatch, Route, Router, Unreachable};
use crate::runner::{EpochFailed, Outputs, Runner, TileOut};

/// The deadline of each unary call to the coordinator.
const RPC_DEADLINE: Duration = Duration::from_secs(10);

/// The channel to the coordinator: bounded connect time, and HTTP/2 and
/// TCP keepalive so a coordinator that vanished is noticed on idle
/// streams too.
async fn coordinator_channel(
    endpoint: tonic::transport::Endpoint,
) -> Result<Channel, tonic::transport::Error> {
    endpoint
        .connect_timeout(RPC_DEADLINE)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20))
        .keep_alive_while_idle(true)
        .tcp_keepalive(Some(Duration::from_secs(10)))
        .connect()
        .await
}

/// `request` with the unary deadline.
fn deadline<T>(request: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(request);
    r.set_timeout(RPC_DEADLINE);
    r
}

/// Where a running worker can be reached (for tests and the demo).
#[derive(Debug, Clone)]
pub struct Bound {
    /// The gRPC cell service.
    pub grpc: SocketAddr,
    /// The QUIC endpoint.
    pub quic: SocketAddr,
    /// `/metrics` and `/healthz` (when `listen_http` is set).
    pub http: Option<SocketAddr>,
}

/// Runs a worker until `shutdown` completes, then drains. `ready` is told
/// the bound addresses once the listeners are up.
pub async fn run(
    settings: Settings,
    shutdown: impl Future<Output = ()>,
    ready: Option<tokio::sync::oneshot::Sender<Bound>>,
) -> Result<()> {
    if settings.config.threads > 0 {
        // A second worker in one process (tests) finds the pool built.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(settings.config.threads)
            .build_global();
    }
    let links = links::Links::establish(&settings).await?;
    let router = Arc::new(Router::default());
    let refusals = Arc::new(paravol_daemon::counters::PeerRefusals::default());
    // The gRPC cell service: TLS callers must hold a worker certificate,
    // whose identity the handler finds in the request's extensions.
    let listener = tokio::net::TcpListener::bind(settings.grpc)
        .await
        .with_context(|| format!("binding the gRPC cell service on {}", settings.grpc))?;
    let grpc_addr = listener.local_addr()?;
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
    let service = tonic::service::interceptor::InterceptedService::new(
        net::grpc_service(Arc::clone(&router)),
        links::cell_service_gate(matches!(links, links::Links::Tls(_)), Arc::clone(&refusals)),
    );
    let mut server = tonic::transport::Server::builder();
    if let Some(tls) = links.grpc_server_tls() {
        server = server
            .tls_config(tls)
            .context("the cell service's TLS configuration")?;
    }
    let (health, health_service) = health::service().await;
    tokio::spawn(async move {
        if let Err(e) = server
            .add_service(health_service)
            .add_service(service)
            .serve_with_incoming(incoming)
            .await
        {
            tracing::error!(error = %e, "the gRPC cell service stopped");
        }
    });
    // The QUIC endpoint.
    let endpoint = links.quic_endpoint(settings.quic)?;
    let quic_addr = endpoint.local_addr()?;
    tokio::spawn(net::quic_accept_loop(endpoint.clone(), Arc::clone(&router)));
    tracing::info!(grpc = %grpc_addr, quic = %quic_addr, "cell service listening");
    let metrics = Arc::new(paravol_dashboard::Metrics::new());
    // Dropped when `run` returns, which ends the metrics server.
    let (_http_stop, http_stop_rx) = tokio::sync::oneshot::channel::<()>();
    let http_addr = match settings.http {
        Some(addr) => {
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("binding the metrics address {addr}"))?;
            let bound = listener.local_addr()?;
            tracing::info!(listen_http = %bound, "metrics listening");
            let metrics = Arc::clone(&metrics);
            tokio::spawn(async move {
                let stop = async move {
                    let _ = http_stop_rx.await;
                };
                if let Err(e) =
                    paravol_dashboard::serve_metrics(listener, metrics, None, stop).await
                {
                    tracing::error!(error = %e, "the metrics server stopped");
                }
            });
            Some(bound)
        }
        None => None,
    };
    if let Some(tx) = ready {
        let _ = tx.send(Bound {
            grpc: grpc_addr,
            quic: quic_addr,
            http: http_addr,
        });
    }
    for (what, bound, advertised) in [
        ("grpc", grpc_addr, &settings.config.advertise_grpc),
        ("quic", quic_addr, &settings.config.advertise_quic),
    ] {
        if bound.ip().is_unspecified() && advertised.is_none() {
            tracing::warn!(
                transport = what,
                %bound,
                "listening on all interfaces without an advertised address: peers on other hosts cannot reach {bound}; set advertise_{what}"
            );
        }
    }
    let advertise_grpc = settings
        .config
        .advertise_grpc
        .clone()
        .unwrap_or_else(|| grpc_addr.to_string());
    let advertise_quic = settings
        .config
        .advertise_quic
        .clone()
        .unwrap_or_else(|| quic_addr.to_string());
    let worker = Worker {
        draining: std::sync::atomic::AtomicBool::new(false),
        running: tokio::sync::watch::Sender::new(None),
        settings: settings.clone(),
        router,
        endpoint,
        links,
        advertise_grpc,
        advertise_quic,
        registered: std::sync::Mutex::new(None),
        metrics,
        health,
        refusals,
    };
    let serve = worker.serve();
    tokio::pin!(serve);
    tokio::select! {
        r = &mut serve => return r,
        () = shutdown => {}
    }
    // Drain: keep serving the session while the current epoch finishes.
    worker.health.draining().await;
    tokio::select! {
        r = &mut serve => {
            if let Err(e) = r {
                tracing::warn!(error = %e, "the coordinator session ended while draining");
            }
        }
        () = worker.drain() => {}
    }
    worker.leave().await;
    Ok(())
}

struct Worker {
    /// SIGTERM came: take no new registration, leave once released.
    draining: std::sync::atomic::AtomicBool,
    /// The epoch running now (none between epochs), for the drain.
    running: tokio::sync::watch::Sender<Option<EpochId>>,
    settings: Settings,
    router: Arc<Router>,
    endpoint: quinn::Endpoint,
    links: links::Links,
    advertise_grpc: String,
    advertise_quic: String,
    /// The current registration, to leave with on shutdown.
    registered: std::sync::Mutex<Option<Registration>>,
    /// This worker's own metrics (served with `listen_http`).
    metrics: Arc<paravol_dashboard::Metrics>,
    /// Its gRPC health statuses and systemd readiness.
    health: health::Health,
    /// Peer traffic refused outside the cell layer (heartbeat counters).
    refusals: Arc<paravol_daemon::counters::PeerRefusals>,
}

/// The registration of this worker.
#[derive(Debug, Clone, Copy)]
struct Registration {
    id: u32,
    incarnation: u128,
}

impl Worker {
    async fn connect(&self) -> Result<CoordinatorClient<Channel>> {
        let endpoint = self.links.coordinator(&self.settings.config.coordinator)?;
        let policy = Backoff::new(Duration::from_millis(100), Duration::from_secs(2));
        let channel = connect_forever("the coordinator", policy, || {
            coordinator_channel(endpoint.clone())
        })
        .await;
        Ok(CoordinatorClient::new(channel)
            .max_decoding_message_size(paravol_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(paravol_proto::MAX_MESSAGE_BYTES))
    }

    async fn register(&self, client: &mut CoordinatorClient<Channel>) -> Result<Registration> {
        let reply = client
            .register(deadline(grpc::register_request(&grpc::Hello {
                name: self.links.name(&self.settings.config.name),
                grpc_addr: self.advertise_grpc.clone(),
                quic_addr: self.advertise_quic.clone(),
                quic_cert: self.links.registered_cert(),
                threads: rayon::current_num_threads() as u32,
            })))
            .await
            .context("registering with the coordinator")?
            .into_inner();
        let ours = env!("CARGO_PKG_VERSION");
        if !reply.coordinator_version.is_empty() && reply.coordinator_version != ours {
            tracing::error!(
                coordinator = %reply.coordinator_version,
                worker = ours,
                "version mismatch: the coordinator runs another paravol version; run the same version on every host"
            );
        }
        tracing::info!(
            worker = reply.worker_id,
            lease_ms = reply.lease_ms,
            "registered"
        );
        let reg = Registration {
            id: reply.worker_id,
            incarnation: paravol_proto::incarnation_from_wire(
                reply.incarnation,
                reply.incarnation_hi,
            ),
        };
        *self.registered.lock().unwrap_or_else(|e| e.into_inner()) = Some(reg);
        self.health.registered(reg.id).await;
        Ok(reg)
    }

    fn is_draining(&self) -> bool {
        self.draining.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Draining: asks the coordinator to give this worker no new epoch and
    /// waits, at most `drain_timeout_ms`, until it releases it (its epoch
    /// ends). Returns at once when nothing runs here or the coordinator
    /// cannot be told; the tiles not delivered by then are re-dealt.
    async fn drain(&self) {
        self.draining
            .store(true, std::sync::atomic::Ordering::SeqCst);
        let limit = self.settings.drain_timeout;
        let reg = *self.registered.lock().unwrap_or_else(|e| e.into_inner());
        let mut running = self.running.subscribe();
        let Some(reg) = reg else { return };
        let Some(epoch) = *running.borrow() else {
            tracing::info!("draining: no epoch runs here; leaving");
            return;
        };
        if limit.is_zero() {
            return;
        }
        let started = std::time::Instant::now();
        let endpoint = self
            .links
            .coordinator(&self.settings.config.coordinator)
            .ok();
        let asked = tokio::time::timeout(limit.min(RPC_DEADLINE), async {
            let mut client = CoordinatorClient::new(coordinator_channel(endpoint?).await.ok()?);
            let (incarnation, incarnation_hi) = paravol_proto::incarnation_to_wire(reg.incarnation);
            let r = client
                .leave(deadline(pb::LeaveRequest {
                    worker_id: reg.id,
                    incarnation,
                    incarnation_hi,
                    drain: true,
                }))
                .await
                .ok()?
                .into_inner();
            Some((r.ok, r.released))
        })
        .await;
        match asked {
            Ok(Some((true, true))) => {
                tracing::info!(
                    job = epoch.job,
                    epoch = epoch.epoch,
                    "draining: released at once"
                );
                return;
            }
            Ok(Some((true, false))) => {}
            _ => {
                tracing::warn!("draining: the coordinator did not take the drain; leaving now");
                return;
            }
        }
        tracing::info!(
            job = epoch.job,
            epoch = epoch.epoch,
            drain_timeout_ms = limit.as_millis() as u64,
            "draining: finishing the current epoch until the coordinator releases this worker"
        );
        let wait = limit.saturating_sub(started.elapsed());
        match tokio::time::timeout(wait, running.wait_for(Option::is_none)).await {
            Ok(_) => tracing::info!(
                drained_ms = started.elapsed().as_millis() as u64,
                "drained: the coordinator released this worker"
            ),
            Err(_) => tracing::warn!(
                drain_timeout_ms = limit.as_millis() as u64,
                "the drain timeout passed; leaving (the coordinator re-deals the rest)"
            ),
        }
    }

    /// Shutting down: tells the coordinator this worker leaves, so its work
    /// moves to the others at once (waiting at most the drain time); if the
    /// coordinator cannot be told, its lease lapses instead.
    async fn leave(&self) {
        let reg = *self.registered.lock().unwrap_or_else(|e| e.into_inner());
        let Some(reg) = reg else {
            tracing::info!("shutting down (never registered)");
            return;
        };
        let endpoint = self
            .links
            .coordinator(&self.settings.config.coordinator)
            .ok();
        let told = tokio::time::timeout(self.settings.drain, async {
            let mut client = CoordinatorClient::new(coordinator_channel(endpoint?).await.ok()?);
            let (incarnation, incarnation_hi) = paravol_proto::incarnation_to_wire(reg.incarnation);
            client
                .leave(deadline(pb::LeaveRequest {
                    worker_id: reg.id,
                    incarnation,
                    incarnation_hi,
                    drain: false,
                }))
                .await
                .ok()
                .map(|r| r.into_inner().ok)
        })
        .await;
        match told {
            Ok(Some(true)) => tracing::info!(worker = reg.id, "left the cluster; shutting down"),
            _ => tracing::warn!(
                worker = reg.id,
                drain_ms = self.settings.drain.as_millis() as u64,
                "could not tell the coordinator; its lease will lapse"
            ),
        }
    }

    /// Registers, then follows assignments; registers again whenever the
    /// coordinator forgets this worker (a coordinator restart, a lapsed lease).
    async fn serve(&self) -> Result<()> {
        loop {
            if self.is_draining() {
                // A drained worker registers no more; `run` leaves.
                return Ok(());
            }
            let mut client = self.connect().await?;
            let reg = match self.register(&mut client).await {
                Ok(r) => r,
                // The coordinator refuses this worker's version: retrying
                // cannot help, so the worker stops with the reason.
                Err(e) if health::is_version_refusal(&e) => return Err(e),
                Err(e) => {
                    tracing::warn!(error = %e, "registration failed; retrying");
                    tokio::time::sleep(Duration::from_millis(300)).await;
                    continue;
                }
            };
            if let Err(e) = self.session(client, reg).await {
                tracing::warn!(error = %e, "lost the coordinator session; registering again");
            }
            if self.is_draining() {
                return Ok(());
            }
            self.health.unregistered().await;
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    async fn session(&self, client: CoordinatorClient<Channel>, reg: Registration) -> Result<()> {
        let (tiles_tx, tiles_rx) = mpsc::unbounded_channel::<TileOut>();
        let current = Arc::new(Current::default());
        // Heartbeats: the lease, and the counters (the only way they
        // travel), at once when the runner asks for a report.
        let mut hb = {
            let mut client = client.clone();
            let current = Arc::clone(&current);
            let every = self.settings.heartbeat;
            let metrics = Arc::clone(&self.metrics);
            let name = self.settings.config.name.clone();
            let refusals = Arc::clone(&self.refusals);
            let router = Arc::clone(&self.router);
            tokio::spawn(async move {
                loop {
                    let mut counters = current.counters();
                    refusals.set_router_refused(router.counters().refused);
                    refusals.stamp(&mut counters);
                    metrics.worker_report(&name, &totals(&counters));
                    metrics.worker_refusals(&name, &grpc::refusal_totals(&counters));
                    let request = grpc::heartbeat(reg.id, reg.incarnation, counters);
                    match client.heartbeat(deadline(request)).await {
                        Ok(r) if r.get_ref().ok => metrics.lease_renewal(),
                        Ok(r) => {
                            return format!(
                                "the coordinator refused the heartbeat: {}",
                                r.into_inner().reason
                            );
                        }
                        Err(e) => tracing::warn!(error = %e, "heartbeat failed"),
                    }
                    tokio::select! {
                        () = tokio::time::sleep(every) => {}
                        () = current.report.notified() => {}
                    }
                }
            })
        };
        // Tiles to the coordinator.
        let uplink = {
            let mut client = client.clone();
            tokio::spawn(async move {
                let stream = tokio_stream::wrappers::UnboundedReceiverStream::new(tiles_rx)
                    .map(move |t: TileOut| grpc::tile(t, reg.id, reg.incarnation));
                client.submit_tiles(stream).await.map(|r| r.into_inner())
            })
        };
        // Failures of epochs, reported as they happen.
        let (failures_tx, mut failures_rx) = mpsc::unbounded_channel::<EpochFailed>();
        let reporter = {
            let mut client = client.clone();
            tokio::spawn(async move {
                while let Some(f) = failures_rx.recv().await {
                    let (epoch, causes) = (f.epoch, f.causes.join(": "));
                    let request = grpc::epoch_failure(f, reg.id, reg.incarnation);
                    match client.report_epoch_failure(deadline(request)).await {
                        Ok(r) => {
                            tracing::info!(job = epoch.job, epoch = epoch.epoch, accepted = r.get_ref().accepted, %causes, "told the coordinator why the epoch failed here")
                        }
                        Err(e) => {
                            tracing::warn!(job = epoch.job, epoch = epoch.epoch, error = %e, %causes, "could not report the epoch's failure")
                        }
                    }
                }
            })
        };
        // Peers this worker cannot reach, reported as found.
        let (unreachable_tx, mut unreachable_rx) = mpsc::unbounded_channel::<Unreachable>();
        let peer_reporter = {
            let mut client = client.clone();
            tokio::spawn(async move {
                while let Some(u) = unreachable_rx.recv().await {
                    let failed = EpochFailed {
                        epoch: u.epoch,
                        causes: vec![u.cause.clone()],
                    };
                    let mut request = grpc::epoch_failure(failed, reg.id, reg.incarnation);
                    request.unreachable_peers = vec![u.peer.0];
                    match client.report_epoch_failure(deadline(request)).await {
                        Ok(r) => {
                            tracing::info!(job = u.epoch.job, epoch = u.epoch.epoch, peer = %u.peer, accepted = r.get_ref().accepted, "told the coordinator a peer is unreachable")
                        }
                        Err(e) => {
                            tracing::warn!(peer = %u.peer, error = %e, "could not report an unreachable peer")
                        }
                    }
                }
            })
        };
        let watch = PeerWatch {
            timeout: self.settings.peer_timeout,
            report: unreachable_tx,
        };
        let (incarnation, incarnation_hi) = paravol_proto::incarnation_to_wire(reg.incarnation);
        let mut assignments = client
            .clone()
            .assignments(pb::AssignmentsRequest {
                worker_id: reg.id,
                incarnation,
                incarnation_hi,
            })
            .await
            .context("opening the assignment stream")?
            .into_inner();
        let data_root = paravol_daemon::DataRoot::new(&self.settings.config.data_root);
        let result = loop {
            tokio::select! {
                msg = assignments.message() => match msg {
                    Ok(Some(a)) => {
                        let named = grpc::assignment_epoch(&a);
                        match grpc::order(a, &data_root) {
                            Ok(order) => self.follow(order, reg, &current, &tiles_tx, &failures_tx, &watch),
                            Err(e) => {
                                tracing::error!(error = format!("{e:#}"), "cannot take the assignment");
                                // A start this worker cannot run: say why.
                                if let Some(epoch) = named {
                                    self.stop_current(&current);
                                    let causes = e.chain().map(ToString::to_string).collect();
                                    let _ = failures_tx.send(EpochFailed { epoch, causes });
                                }
                            }
                        }
                    }
                    Ok(None) => break Ok(()),
                    Err(e) => break Err(anyhow::anyhow!("assignment stream: {e}")),
                },
                reason = &mut hb => {
                    break Err(anyhow::anyhow!("{}", reason.unwrap_or_else(|e| e.to_string())));
                }
            }
        };
        self.stop_current(&current);
        hb.abort();
        uplink.abort();
        reporter.abort();
        peer_reporter.abort();
        result
    }

    fn stop_current(&self, current: &Current) {
        // Until the final counters are in, heartbeats carry the stopping
        // epoch's latest ones, not the epoch before it (a report of another
        // epoch in between used to make the coordinator count this one's
        // totals twice).
        let stopping = current.lock().as_ref().map(Runner::counters);
        if let Some(c) = stopping {
            *current.last.lock().unwrap_or_else(|e| e.into_inner()) = Some(c);
        }
        let old = current.lock().take();
        self.router.set(None);
        self.running.send_replace(None);
        if let Some(r) = old {
            let last = r.stop();
            *current.last.lock().unwrap_or_else(|e| e.into_inner()) = Some(last);
            current.report.notify_one();
        }
    }

    fn follow(
        &self,
        order: Order,
        reg: Registration,
        current: &Current,
        tiles: &mpsc::UnboundedSender<TileOut>,
        failures: &mpsc::UnboundedSender<EpochFailed>,
        watch: &PeerWatch,
    ) {
        match order {
            Order::Start(start) => {
                self.stop_current(current);
                // Resolving the job, opening its dataset and planning it
                // are blocking work: keep them off the runtime's other tasks.
                let report = Arc::clone(&current.report);
                let epoch = start.epoch;
                match tokio::task::block_in_place(|| {
                    self.start(start, reg, tiles, failures, report, watch)
                }) {
                    Ok(runner) => {
                        self.running.send_replace(Some(runner.epoch));
                        *current.lock() = Some(runner);
                    }
                    Err(e) => {
                        tracing::error!(error = format!("{e:#}"), "cannot start the job");
                        let causes = e.chain().map(ToString::to_string).collect();
                        let _ = failures.send(EpochFailed { epoch, causes });
                    }
                }
            }
            Order::Abort(abort) => {
                let running = current.lock().as_ref().map(|r| r.epoch);
                if running.is_some_and(|e| e.job == abort.job && e.epoch <= abort.epoch) {
                    tracing::info!(
                        job = abort.job,
                        epoch = abort.epoch,
                        "epoch ended by the coordinator"
                    );
                    self.stop_current(current);
                }
            }
        }
    }

    fn start(
        &self,
        start: EpochStart,
        reg: Registration,
        tiles: &mpsc::UnboundedSender<TileOut>,
        failures: &mpsc::UnboundedSender<EpochFailed>,
        report: Arc<Notify>,
        watch: &PeerWatch,
    ) -> Result<Runner> {
        let epoch = start.epoch;
        let resolved = &start.job;
        let source = resolved.open_source().context("opening the dataset")?;
        let nodes: Vec<NodeId> = start.peers.iter().map(|p| p.id).collect();
        let me = NodeId(reg.id);
        if !nodes.contains(&me) {
            bail!("this worker ({me}) is not among the epoch's nodes");
        }
        // This epoch plans the frames still to render only.
        let epoch_job = resolved
            .for_frames(&start.frames)
            .context("the epoch's frames")?;
        let plan =
            JobPlan::for_job(&epoch_job, source.as_ref(), &nodes).context("planning the job")?;
        let layout = (plan.tiles.tiles.len(), plan.stripes.tiles.len());
        if layout != (start.plan.tiles as usize, start.plan.stripes as usize) {
            bail!(
                "this worker's plan has {} tiles and {} stripes, the coordinator's {} and {}: refusing the epoch rather than send tiles it would assemble wrongly",
                layout.0,
                layout.1,
                start.plan.tiles,
                start.plan.stripes
            );
        }
        let plan = Arc::new(plan);
        // The coordinator's word on the transport; the spec says the same.
        let kind = start.transport;
        if kind != resolved.transport {
            tracing::warn!(
                assigned = kind.name(),
                spec = resolved.transport.name(),
                "the assignment's transport differs from the job spec's; using the assignment's"
            );
        }
        let (sends_tx, sends_rx) = mpsc::unbounded_channel();
        let runner = Runner::start(
            epoch,
            Arc::clone(&plan),
            start.frames.clone(),
            me,
            source.clone(),
            Outputs {
                failures: failures.clone(),
                sends: sends_tx,
                tiles: tiles.clone(),
                report,
            },
        );
        self.router.set(Some(Route {
            epoch,
            inbound: runner.inbound.clone(),
            grid: plan.grid,
            voxel_type: source.voxel_type(),
            lut: Arc::clone(&plan.lut),
            traffic: Arc::clone(&runner.traffic),
        }));
        tokio::spawn(net::send_loop(
            kind,
            epoch,
            me,
            source.voxel_type(),
            start.peers,
            sends_rx,
            Arc::clone(&runner.traffic),
            (kind == Transport::Quic).then(|| self.endpoint.clone()),
            self.links.clone(),
            watch.clone(),
        ));
        tracing::info!(
            job = epoch.job,
            epoch = epoch.epoch,
            frames = start.frames.len(),
            nodes = nodes.len(),
            transport = kind.name(),
            "job epoch assigned"
        );
        Ok(runner)
    }
}

/// The epoch running in a session, the final counters of the last one
/// that stopped, and the nudge that brings a heartbeat forward.
#[derive(Debug, Default)]
struct Current {
    runner: std::sync::Mutex<Option<Runner>>,
    last: std::sync::Mutex<Option<WorkerCounters>>,
    report: Arc<Notify>,
}

impl Current {
    fn lock(&self) -> std::sync::MutexGuard<'_, Option<Runner>> {
        self.runner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The running epoch's counters, else the last stopped epoch's final
    /// ones (so a report made as an epoch ends still arrives).
    fn counters(&self) -> WorkerCounters {
        if let Some(r) = self.lock().as_ref() {
            return r.counters();
        }
        self.last
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .unwrap_or_default()
    }
}

/// Per-peer figures labelled `worker-ID` (a worker knows its peers by id;
/// the ids come from its own epoch's membership).
fn labelled(per_peer: &std::collections::BTreeMap<u32, u64>) -> Vec<(String, u64)> {
    per_peer
        .iter()
        .map(|(id, n)| (format!("worker-{id}"), *n))
        .collect()
}

/// The counters as metric totals; peers are labelled `worker-<id>`, the
/// ids the coordinator gave them (a worker does not know their names).
fn totals(c: &WorkerCounters) -> paravol_dashboard::WorkerTotals {
    paravol_dashboard::WorkerTotals {
        job: c.job,
        epoch: c.epoch,
        cache_hits: c.cache_hits,
        cache_misses: c.cache_misses,
        cache_evictions: c.cells_evicted,
        blocked_ms: c.blocked_ms,
        bytes_to: labelled(&c.bytes_to),
        cells_to: labelled(&c.cells_to),
        bytes_from: labelled(&c.bytes_from),
        cells_from: labelled(&c.cells_from),
    }
}
