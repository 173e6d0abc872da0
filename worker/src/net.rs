//! Cell traffic between workers, over gRPC or QUIC.
//!
//! gRPC: one client stream per ordered pair of workers carries every
//! message in order. QUIC: one long-lived stream per pair carries the
//! control messages in order, and every cell travels on a stream of its own,
//! so a large cell never holds up a request behind it (no head-of-line
//! blocking). Cells may then overtake control messages; the protocol allows
//! that (a holder defers a FRWD for a cell still on its way, see
//! `schedule::cells`).
//!
//! Invariants:
//! - messages of another job or epoch are dropped on arrival;
//! - every frame is length-prefixed and capped at `MAX_MESSAGE_BYTES`;
//!   cells are decompressed with a hard cap of one block (`proto`);
//! - peers are authenticated by `links`: mutual TLS under the cluster CA on
//!   both transports (or, `insecure`, QUIC pinning of the registered
//!   certificate and plain-text gRPC).

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use paravol_common::cell::CellGrid;
use paravol_common::job::Transport;
use paravol_common::render::sample::PreparedCell;
use paravol_common::schedule::{Msg, NodeId};
use paravol_common::tf::Lut;
use paravol_common::volume::VoxelType;
use paravol_daemon::backoff::{Backoff, connect_forever};
use paravol_proto::pb::worker_client::WorkerClient;
use paravol_proto::pb::worker_server::{Worker, WorkerServer};
use paravol_proto::pb::{CellsReply, PeerMessage};
use paravol_proto::{
    Incoming, MAX_MESSAGE_BYTES, cell_message, decode_cell, decode_peer, encode_peer,
};
use prost::Message;
use tokio::sync::mpsc;
use tokio_stream::wrappers::UnboundedReceiverStream;

use crate::epoch::{EpochId, Inbound, Traffic};

/// Where arriving messages of the current epoch go.
#[derive(Debug, Clone)]
pub struct Route {
    /// The epoch accepted.
    pub epoch: EpochId,
    /// The driver.
    pub inbound: std::sync::mpsc::Sender<Inbound>,
    /// The job's grid (to check and decode cells).
    pub grid: CellGrid,
    /// Voxel type of cells.
    pub voxel_type: VoxelType,
    /// Lookup table to prepare cells with.
    pub lut: Arc<Lut>,
    /// The epoch's byte counters.
    pub traffic: Arc<Traffic>,
}

/// Messages that arrived for an epoch this worker has not started yet are
/// held, up to this many bytes, and handed over when it starts (a peer may
/// get its assignment first and ask for cells at once).
const EARLY_CAP_BYTES: u64 = 256 << 20;

#[derive(Debug, Default)]
struct RouterState {
    route: Option<Route>,
    /// The newest epoch ever installed; anything older is stale.
    newest: Option<EpochId>,
    early: Vec<(PeerMessage, u64)>,
    early_bytes: u64,
}

/// Routes messages to the current epoch's driver.
#[derive(Debug, Default)]
pub struct Router {
    state: std::sync::Mutex<RouterState>,
}

fn key(e: EpochId) -> (u64, u64) {
    (e.job, e.epoch)
}

impl Router {
    fn lock(&self) -> std::sync::MutexGuard<'_, RouterState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Sets (or clears) the current epoch; messages that arrived early for
    /// it are delivered now, in arrival order.
    pub fn set(&self, route: Option<Route>) {
        let mut st = self.lock();
        if let Some(r) = &route
            && st.newest.is_none_or(|n| key(n) < key(r.epoch))
        {
            st.newest = Some(r.epoch);
        }
        st.route = route.clone();
        let Some(route) = route else { return };
        let early = std::mem::take(&mut st.early);
        st.early_bytes = 0;
        for (pm, bytes) in early {
            let k = (pm.job_id, pm.epoch);
            if k == key(route.epoch) {
                route.traffic.add_received(bytes);
                dispatch(&route, pm);
            } else if k > key(route.epoch) {
                st.early_bytes += bytes;
                st.early.push((pm, bytes));
            }
        }
    }

    /// Hands a message to the current epoch's driver (cells decoded and
    /// prepared on rayon first); holds it if it is for an epoch not started
    /// yet; drops it if it is stale.
    pub fn deliver(&self, pm: PeerMessage, wire_bytes: u64) {
        let mut st = self.lock();
        let k = (pm.job_id, pm.epoch);
        if let Some(route) = &st.route
            && k == key(route.epoch)
        {
            route.traffic.add_received(wire_bytes);
            dispatch(route, pm);
            return;
        }
        if st.newest.is_some_and(|n| k <= key(n)) {
            return; // stale: an epoch that ran here already
        }
        if st.early_bytes + wire_bytes > EARLY_CAP_BYTES {
            tracing::warn!(
                job = pm.job_id,
                epoch = pm.epoch,
                "dropping a message for an epoch not started here: the early buffer is full"
            );
            return;
        }
        st.early_bytes += wire_bytes;
        st.early.push((pm, wire_bytes));
    }
}

/// Decodes one message of the route's epoch and hands it to the driver.
fn dispatch(route: &Route, pm: PeerMessage) {
    match decode_peer(pm, route.grid.n_cells()) {
        Err(e) => tracing::warn!(error = %e, "dropping a malformed peer message"),
        Ok((from, Incoming::Control(msg))) => {
            let _ = route.inbound.send(Inbound::Peer { from, msg });
        }
        Ok((
            from,
            Incoming::Cell {
                cell,
                tracked,
                is_return,
                voxels_zstd,
            },
        )) => {
            let route = route.clone();
            rayon::spawn(move || {
                match decode_cell(cell, &voxels_zstd, &route.grid, route.voxel_type) {
                    Ok(raw) => {
                        let prepared = Arc::new(PreparedCell::new(&raw, Some(&route.lut)));
                        let _ = route.inbound.send(Inbound::Peer {
                            from,
                            msg: cell_message(prepared, tracked, is_return),
                        });
                    }
                    Err(e) => tracing::warn!(error = %e, %from, "dropping a corrupt cell"),
                }
            });
        }
    }
}

/// The gRPC cell service.
#[derive(Debug, Clone)]
pub struct CellService {
    router: Arc<Router>,
}

#[tonic::async_trait]
impl Worker for CellService {
    async fn cells(
        &self,
        request: tonic::Request<tonic::Streaming<PeerMessage>>,
    ) -> Result<tonic::Response<CellsReply>, tonic::Status> {
        let mut stream = request.into_inner();
        let mut received = 0u64;
        while let Some(pm) = stream.message().await? {
            received += 1;
            let bytes = pm.encoded_len() as u64;
            self.router.deliver(pm, bytes);
        }
        Ok(tonic::Response::new(CellsReply { received }))
    }
}

/// The gRPC server for the cell service.
pub fn grpc_service(router: Arc<Router>) -> WorkerServer<CellService> {
    WorkerServer::new(CellService { router })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// How a peer is reached.
#[derive(Debug, Clone)]
pub struct PeerAddr {
    /// Its worker id.
    pub id: NodeId,
    /// gRPC address.
    pub grpc: String,
    /// QUIC address.
    pub quic: Option<SocketAddr>,
    /// Its QUIC certificate (DER).
    pub cert: Vec<u8>,
}

/// A peer's QUIC address: `IP:port` or `host:port` (resolved once, at the
/// start of the epoch). `None`, with a warning, when it does not resolve.
pub fn resolve(addr: &str) -> Option<SocketAddr> {
    use std::net::ToSocketAddrs;
    if let Ok(a) = addr.parse() {
        return Some(a);
    }
    match addr.to_socket_addrs() {
        Ok(mut list) => list.next(),
        Err(e) => {
            tracing::warn!(addr, error = %e, "a peer's QUIC address does not resolve");
            None
        }
    }
}

/// Sends the epoch's messages: reads the driver's sends and writes them to
/// per-peer connections until the channel closes.
#[allow(clippy::too_many_arguments)]
pub async fn send_loop(
    kind: Transport,
    epoch: EpochId,
    me: NodeId,
    voxel_type: VoxelType,
    peers: Vec<PeerAddr>,
    mut sends: mpsc::UnboundedReceiver<(NodeId, Msg)>,
    traffic: Arc<Traffic>,
    quic: Option<quinn::Endpoint>,
    links: crate::links::Links,
) {
    let mut lanes: HashMap<NodeId, mpsc::UnboundedSender<(PeerMessage, bool)>> = HashMap::new();
    let by_id: HashMap<NodeId, PeerAddr> = peers.into_iter().map(|p| (p.id, p)).collect();
    while let Some((to, msg)) = sends.recv().await {
        let carries_cell = msg.carries_cell();
        let pm = encode_peer(epoch.job, epoch.epoch, me, &msg, voxel_type);
        traffic.add_sent(to.0, pm.encoded_len() as u64);
        let lane = lanes.entry(to).or_insert_with(|| {
            let (tx, rx) = mpsc::unbounded_channel();
            match by_id.get(&to).cloned() {
                Some(peer) => match kind {
                    Transport::Grpc => {
                        tokio::spawn(grpc_lane(peer, rx, links.clone()));
                    }
                    Transport::Quic => match quic.clone() {
                        Some(endpoint) => {
                            tokio::spawn(quic_lane(endpoint, peer, rx, links.clone()));
                        }
                        None => tracing::error!(%to, "no QUIC endpoint"),
                    },
                },
                None => tracing::error!(%to, "message for a node outside the epoch"),
            }
            tx
        });
        let _ = lane.send((pm, carries_cell));
    }
}

/// One ordered gRPC stream to a peer, reconnecting until it succeeds.
async fn grpc_lane(
    peer: PeerAddr,
    rx: mpsc::UnboundedReceiver<(PeerMessage, bool)>,
    links: crate::links::Links,
) {
    let endpoint = match links.peer_grpc(&peer) {
        Ok(e) => e,
        Err(e) => {
            tracing::error!(peer = %peer.id, error = %e, "cannot reach the peer");
            return;
        }
    };
    let policy = Backoff::new(Duration::from_millis(50), Duration::from_secs(1));
    let client = connect_forever("a peer's cell service", policy, || {
        let endpoint = endpoint.clone();
        async move { endpoint.connect().await.map(WorkerClient::new) }
    })
    .await;
    let mut client = client
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let stream = UnboundedReceiverStream::new(rx);
    let messages = tokio_stream::StreamExt::map(stream, |(pm, _)| pm);
    if let Err(e) = client.cells(messages).await {
        tracing::debug!(peer = %peer.id, error = %e, "peer stream ended");
    }
}

/// QUIC to a peer: one ordered stream for control messages, one stream per cell.
async fn quic_lane(
    endpoint: quinn::Endpoint,
    peer: PeerAddr,
    mut rx: mpsc::UnboundedReceiver<(PeerMessage, bool)>,
    links: crate::links::Links,
) {
    let Some(addr) = peer.quic else {
        tracing::error!(peer = %peer.id, "the peer has no QUIC address");
        return;
    };
    let (config, server_name) = match links.peer_quic(&peer) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!(peer = %peer.id, error = %e, "QUIC client configuration");
            return;
        }
    };
    let mut delay = std::time::Duration::from_millis(50);
    let conn = loop {
        match endpoint.connect_with(config.clone(), addr, &server_name) {
            Ok(connecting) => match connecting.await {
                Ok(c) => break c,
                Err(e) => tracing::debug!(peer = %peer.id, error = %e, "QUIC connect"),
            },
            Err(e) => tracing::debug!(peer = %peer.id, error = %e, "QUIC connect"),
        }
        tokio::time::sleep(delay).await;
        delay = (delay * 2).min(std::time::Duration::from_secs(1));
    };
    let mut control = match conn.open_uni().await {
        Ok(s) => s,
        Err(e) => {
            tracing::debug!(peer = %peer.id, error = %e, "QUIC control stream");
            return;
        }
    };
    while let Some((pm, carries_cell)) = rx.recv().await {
        let frame = frame(&pm);
        if carries_cell {
            let conn = conn.clone();
            tokio::spawn(async move {
                if let Ok(mut s) = conn.open_uni().await {
                    let _ = s.write_all(&frame).await;
                    let _ = s.finish();
                }
            });
        } else if control.write_all(&frame).await.is_err() {
            return;
        }
    }
    let _ = control.finish();
}

/// A length-prefixed frame.
fn frame(pm: &PeerMessage) -> Vec<u8> {
    let mut buf = Vec::with_capacity(pm.encoded_len() + 4);
    buf.extend_from_slice(&(pm.encoded_len() as u32).to_le_bytes());
    pm.encode(&mut buf).expect("invariant: a Vec grows to fit");
    buf
}

/// Accepts QUIC connections and delivers their frames to the router.
pub async fn quic_accept_loop(endpoint: quinn::Endpoint, router: Arc<Router>) {
    while let Some(incoming) = endpoint.accept().await {
        let router = Arc::clone(&router);
        tokio::spawn(async move {
            let Ok(conn) = incoming.await else { return };
            while let Ok(mut stream) = conn.accept_uni().await {
                let router = Arc::clone(&router);
                tokio::spawn(async move {
                    loop {
                        let mut len = [0u8; 4];
                        if stream.read_exact(&mut len).await.is_err() {
                            return;
                        }
                        let n = u32::from_le_bytes(len) as usize;
                        if n > MAX_MESSAGE_BYTES {
                            tracing::warn!(bytes = n, "dropping an oversized QUIC stream");
                            return;
                        }
                        let mut buf = vec![0u8; n];
                        if stream.read_exact(&mut buf).await.is_err() {
                            return;
                        }
                        match PeerMessage::decode(buf.as_slice()) {
                            Ok(pm) => router.deliver(pm, n as u64 + 4),
                            Err(e) => {
                                tracing::warn!(error = %e, "dropping an undecodable QUIC frame");
                                return;
                            }
                        }
                    }
                });
            }
        });
    }
}
