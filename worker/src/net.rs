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
//! - messages of another job or epoch are dropped on arrival, except
//!   control messages for the next epoch, held within byte bounds per
//!   sender and in all ([`Router`]); every drop is counted
//!   ([`RouterCounters`]) and refusals are logged with the claimed sender;
//! - every message is capped at the largest legal cell message: of any job
//!   on the gRPC service ([`max_any_peer_message_bytes`]), of the running
//!   epoch's grid for QUIC frames (checked before the frame is allocated)
//!   and for every message dispatched; cells are decompressed with a hard
//!   cap of one block (`proto`);
//! - peers are authenticated by `links`: mutual TLS under the cluster CA on
//!   both transports (or, `insecure`, QUIC pinning of the registered
//!   certificate and plain-text gRPC).

use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use paravol_common::cell::CellGrid;
use paravol_common::job::Transport;
use paravol_common::render::sample::PreparedCell;
use paravol_common::schedule::{Msg, NodeId};
use paravol_common::tf::Lut;
use paravol_common::volume::VoxelType;
use paravol_proto::pb::worker_client::WorkerClient;
use paravol_proto::pb::worker_server::{Worker, WorkerServer};
use paravol_proto::pb::{CellsReply, PeerMessage};
use paravol_proto::{Incoming, cell_message, decode_cell, decode_peer, encode_peer};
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

/// Early messages (for the next epoch, not started here yet) held per
/// claimed sender. Only control messages arrive early (nobody can answer a
/// request this worker has not made), and one is some 20 bytes, so this
/// holds tens of thousands of requests.
pub const EARLY_PEER_BYTES: u64 = 1 << 20;

/// Early messages held in all.
pub const EARLY_CAP_BYTES: u64 = 8 << 20;

/// The largest frame read before any epoch is running: a control message.
pub const CONTROL_FRAME_BYTES: usize = 1 << 10;

/// How long an early message is held before it is dropped.
pub const EARLY_TTL: Duration = Duration::from_secs(60);

/// Protobuf framing around a cell's compressed voxels (ids, flags, tags).
const PEER_MESSAGE_OVERHEAD: usize = 256;

/// zstd's worst case for `n` input bytes (`ZSTD_COMPRESSBOUND`).
const fn zstd_bound(n: usize) -> usize {
    let small = if n < (128 << 10) {
        ((128 << 10) - n) >> 11
    } else {
        0
    };
    n + (n >> 8) + small
}

/// The largest legal peer message of a job with this grid and voxel type:
/// one block, incompressible, with its framing.
pub fn max_peer_message_bytes(grid: &CellGrid, ty: VoxelType) -> usize {
    zstd_bound(grid.block_voxels() * ty.size_bytes()) + PEER_MESSAGE_OVERHEAD
}

/// The largest legal peer message of any job: a block of the largest cell
/// side in f32. The cell service's decoding limit.
pub fn max_any_peer_message_bytes() -> usize {
    let side =
        paravol_common::job::MAX_CELL_SIZE as usize + 2 * paravol_common::cell::APRON as usize;
    zstd_bound(side * side * side * VoxelType::F32.size_bytes()) + PEER_MESSAGE_OVERHEAD
}

/// What the router dropped, for counters and tests.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct RouterCounters {
    /// Messages of an epoch that already ran here (peers finishing late).
    pub stale: u64,
    /// Messages refused: malformed, oversized, for an epoch that is not the
    /// next of a known job, early cells, or over the early bounds.
    pub refused: u64,
}

#[derive(Debug)]
struct Early {
    pm: PeerMessage,
    bytes: u64,
    at: Instant,
}

#[derive(Debug, Default)]
struct RouterState {
    route: Option<Route>,
    /// The newest epoch ever installed; anything older is stale.
    newest: Option<EpochId>,
    /// In arrival order, so the oldest expire first.
    early: VecDeque<Early>,
    early_bytes: u64,
    early_by_peer: HashMap<u32, u64>,
    counters: RouterCounters,
}

impl RouterState {
    /// Whether messages for `k` may be held until it starts: the next epoch
    /// of the newest job, or an epoch of a job not seen here yet (a worker
    /// learns of a job only when its epoch starts).
    fn is_next(&self, k: (u64, u64)) -> bool {
        match self.newest {
            None => true,
            Some(n) => (k.0 == n.job && k.1 == n.epoch + 1) || k.0 > n.job,
        }
    }

    fn forget(&mut self, e: &Early) {
        self.early_bytes -= e.bytes;
        if let Some(b) = self.early_by_peer.get_mut(&e.pm.from) {
            *b -= e.bytes;
            if *b == 0 {
                self.early_by_peer.remove(&e.pm.from);
            }
        }
    }

    /// Drops early messages for epochs no longer next (after a new epoch
    /// is installed: `is_next` changes only then).
    fn prune(&mut self) {
        let early = std::mem::take(&mut self.early);
        for e in early {
            if self.is_next((e.pm.job_id, e.pm.epoch)) {
                self.early.push_back(e);
            } else {
                self.forget(&e);
                self.counters.refused += 1;
            }
        }
    }

    /// Drops early messages held longer than [`EARLY_TTL`] (the oldest are
    /// first, so this costs one look when nothing expired).
    fn expire(&mut self, now: Instant) {
        while let Some(e) = self.early.front()
            && now.duration_since(e.at) > EARLY_TTL
        {
            if let Some(e) = self.early.pop_front() {
                self.forget(&e);
                self.counters.refused += 1;
            }
        }
    }

    fn refuse(&mut self, pm: &PeerMessage, bytes: u64, why: &str) {
        self.counters.refused += 1;
        let n = self.counters.refused;
        if n <= 16 || n.is_power_of_two() {
            tracing::warn!(
                peer = pm.from,
                job = pm.job_id,
                epoch = pm.epoch,
                bytes,
                refused = n,
                "refused a peer message: {why}"
            );
        }
    }
}

/// Routes messages to the current epoch's driver.
///
/// Invariants: a message is dispatched only to the epoch it names; held
/// early messages are control messages for the next epoch of a known job
/// (or a job not seen yet), at most [`EARLY_PEER_BYTES`] per claimed sender
/// and [`EARLY_CAP_BYTES`] in all, for at most [`EARLY_TTL`].
#[derive(Debug, Default)]
pub struct Router {
    state: std::sync::Mutex<RouterState>,
}

fn key(e: EpochId) -> (u64, u64) {
    (e.job, e.epoch)
}

fn carries_cell(pm: &PeerMessage) -> bool {
    use paravol_proto::pb::peer_message::Msg as M;
    matches!(pm.msg, Some(M::Data(_) | M::Ret(_)))
}

impl Router {
    fn lock(&self) -> std::sync::MutexGuard<'_, RouterState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// What was dropped so far.
    pub fn counters(&self) -> RouterCounters {
        self.lock().counters
    }

    /// Bytes of early messages held now.
    pub fn early_bytes(&self) -> u64 {
        self.lock().early_bytes
    }

    /// The largest frame worth reading now: the current epoch's largest
    /// legal message, or a control message when no epoch runs (cells never
    /// arrive early). Readers refuse larger frames before allocating.
    pub fn max_frame_bytes(&self) -> usize {
        match &self.lock().route {
            Some(r) => max_peer_message_bytes(&r.grid, r.voxel_type).max(CONTROL_FRAME_BYTES),
            None => CONTROL_FRAME_BYTES,
        }
    }

    /// Sets (or clears) the current epoch; messages that arrived early for
    /// it are delivered now, in arrival order, and those no longer for the
    /// next epoch are dropped.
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
        let mut held = VecDeque::new();
        for e in early {
            if (e.pm.job_id, e.pm.epoch) == key(route.epoch) {
                st.forget(&e);
                route.traffic.add_received(e.bytes);
                let (from, cell) = (e.pm.from, carries_cell(&e.pm));
                if dispatch(&route, e.pm) {
                    route.traffic.add_received_from(from, e.bytes, cell);
                } else {
                    st.counters.refused += 1;
                }
            } else {
                held.push_back(e);
            }
        }
        st.early = held;
        st.prune();
        st.expire(Instant::now());
    }

    /// Hands a message to the current epoch's driver (cells decoded and
    /// prepared on rayon first); holds it if it is for the next epoch;
    /// drops and counts anything else.
    pub fn deliver(&self, pm: PeerMessage, wire_bytes: u64) {
        let mut st = self.lock();
        let k = (pm.job_id, pm.epoch);
        if let Some(route) = &st.route
            && k == key(route.epoch)
        {
            if wire_bytes > max_peer_message_bytes(&route.grid, route.voxel_type) as u64 {
                st.refuse(&pm, wire_bytes, "larger than the epoch's largest cell");
                return;
            }
            route.traffic.add_received(wire_bytes);
            let (from, cell) = (pm.from, carries_cell(&pm));
            if dispatch(route, pm) {
                route.traffic.add_received_from(from, wire_bytes, cell);
            } else {
                st.counters.refused += 1;
            }
            return;
        }
        if st.newest.is_some_and(|n| k <= key(n)) {
            st.counters.stale += 1; // an epoch that ran here already
            return;
        }
        if !st.is_next(k) {
            st.refuse(&pm, wire_bytes, "not for the next epoch of a known job");
            return;
        }
        if carries_cell(&pm) {
            st.refuse(&pm, wire_bytes, "a cell for an epoch not started here");
            return;
        }
        st.expire(Instant::now());
        let peer = st.early_by_peer.get(&pm.from).copied().unwrap_or(0);
        if peer + wire_bytes > EARLY_PEER_BYTES || st.early_bytes + wire_bytes > EARLY_CAP_BYTES {
            st.refuse(&pm, wire_bytes, "the early buffer is full");
            return;
        }
        st.early_bytes += wire_bytes;
        *st.early_by_peer.entry(pm.from).or_default() += wire_bytes;
        st.early.push_back(Early {
            pm,
            bytes: wire_bytes,
            at: Instant::now(),
        });
    }
}

/// Decodes one message of the route's epoch and hands it to the driver;
/// false when it is malformed (a corrupt cell is found later, on rayon,
/// and only logged).
fn dispatch(route: &Route, pm: PeerMessage) -> bool {
    let peer = pm.from;
    match decode_peer(pm, route.grid.n_cells()) {
        Err(e) => {
            tracing::warn!(peer, error = %e, "refused a malformed peer message");
            return false;
        }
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
                    Err(e) => tracing::warn!(error = %e, peer = %from, "refused a corrupt cell"),
                }
            });
        }
    }
    true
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
        .max_decoding_message_size(max_any_peer_message_bytes())
        .max_encoding_message_size(max_any_peer_message_bytes())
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

/// A peer of the epoch this worker cannot reach: no connection for the
/// peer timeout, or an established one whose keepalive went unanswered
/// for that long. The worker reports it to the coordinator, which decides
/// whom to drop (it needs two reporters, or a reporter cut off from a
/// majority); the transport keeps trying to reconnect meanwhile.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unreachable {
    /// The epoch.
    pub epoch: EpochId,
    /// The peer.
    pub peer: NodeId,
    /// What timed out, as a sentence naming the peer and its address.
    pub cause: String,
}

/// How the epoch's lanes watch their peers.
#[derive(Debug, Clone)]
pub struct PeerWatch {
    /// The peer timeout: connect, keepalive and write deadlines.
    pub timeout: Duration,
    /// Where unreachable peers are reported.
    pub report: mpsc::UnboundedSender<Unreachable>,
}

/// Sends the epoch's messages: opens a lane to every peer at once (so an
/// unreachable peer is found within the peer timeout, before any cell is
/// asked of it), then reads the driver's sends and writes them to the
/// per-peer lanes until the channel closes.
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
    watch: PeerWatch,
) {
    let mut lanes: HashMap<NodeId, mpsc::UnboundedSender<(PeerMessage, bool)>> = HashMap::new();
    for peer in peers.into_iter().filter(|p| p.id != me) {
        let id = peer.id;
        let (tx, rx) = mpsc::unbounded_channel();
        let lane = Lane {
            epoch,
            peer,
            rx,
            links: links.clone(),
            watch: watch.clone(),
        };
        match kind {
            Transport::Grpc => {
                tokio::spawn(grpc_lane(lane));
            }
            Transport::Quic => match quic.clone() {
                Some(endpoint) => {
                    tokio::spawn(quic_lane(endpoint, lane));
                }
                None => tracing::error!(peer = %lane.peer.id, "no QUIC endpoint"),
            },
        }
        lanes.insert(id, tx);
    }
    while let Some((to, msg)) = sends.recv().await {
        let carries_cell = msg.carries_cell();
        let pm = encode_peer(epoch.job, epoch.epoch, me, &msg, voxel_type);
        traffic.add_sent(to.0, pm.encoded_len() as u64, carries_cell);
        match lanes.get(&to) {
            Some(lane) => {
                let _ = lane.send((pm, carries_cell));
            }
            None => tracing::error!(%to, "message for a node outside the epoch"),
        }
    }
}

/// One peer's lane: the epoch, the peer, the messages for it.
struct Lane {
    epoch: EpochId,
    peer: PeerAddr,
    rx: mpsc::UnboundedReceiver<(PeerMessage, bool)>,
    links: crate::links::Links,
    watch: PeerWatch,
}

impl Lane {
    /// Waits out a failed connection attempt, keeping what the driver
    /// sends meanwhile; false when the epoch ended (the driver is gone).
    async fn backoff(
        &mut self,
        delay: Duration,
        pending: &mut VecDeque<(PeerMessage, bool)>,
    ) -> bool {
        let sleep = tokio::time::sleep(delay);
        tokio::pin!(sleep);
        loop {
            tokio::select! {
                () = &mut sleep => return true,
                m = self.rx.recv() => match m {
                    Some(m) => pending.push_back(m),
                    None => return false,
                },
            }
        }
    }

    /// Reports the peer once per outage (again only after it was reached).
    fn report(&self, reported: &mut bool, cause: String) {
        if *reported {
            return;
        }
        *reported = true;
        tracing::warn!(job = self.epoch.job, epoch = self.epoch.epoch, peer = %self.peer.id, %cause, "peer unreachable");
        let _ = self.watch.report.send(Unreachable {
            epoch: self.epoch,
            peer: self.peer.id,
            cause,
        });
    }
}

/// One ordered gRPC stream to a peer over a channel with HTTP/2 and TCP
/// keepalive and a connect deadline (the peer timeout). A peer not
/// reached for the peer timeout, or a stream that breaks (keepalive
/// unanswered), is reported; the lane reconnects until the epoch ends.
/// Messages queued while it is down are sent once it is up; those in a
/// stream that broke are lost (the coordinator re-deals the epoch).
async fn grpc_lane(mut lane: Lane) {
    let timeout = lane.watch.timeout;
    let endpoint = match lane.links.peer_grpc(&lane.peer) {
        Ok(e) => e
            .connect_timeout(timeout)
            .http2_keep_alive_interval(timeout / 2)
            .keep_alive_timeout(timeout)
            .keep_alive_while_idle(true)
            .tcp_keepalive(Some(timeout / 2)),
        Err(e) => {
            tracing::error!(peer = %lane.peer.id, error = %e, "cannot reach the peer");
            return;
        }
    };
    let mut pending: VecDeque<(PeerMessage, bool)> = VecDeque::new();
    let mut down_since = Instant::now();
    let mut reported = false;
    let mut delay = Duration::from_millis(50);
    loop {
        let channel = match tokio::time::timeout(timeout, endpoint.connect()).await {
            Ok(Ok(c)) => c,
            Ok(Err(e)) => {
                if down_since.elapsed() >= timeout {
                    let cause = format!(
                        "cannot connect to peer {} at {} for {} ms: {e}",
                        lane.peer.id,
                        lane.peer.grpc,
                        down_since.elapsed().as_millis()
                    );
                    lane.report(&mut reported, cause);
                }
                if !lane.backoff(delay, &mut pending).await {
                    return;
                }
                delay = (delay * 2).min(Duration::from_secs(1));
                continue;
            }
            Err(_) => {
                let cause = format!(
                    "no connection to peer {} at {} within {} ms",
                    lane.peer.id,
                    lane.peer.grpc,
                    timeout.as_millis()
                );
                lane.report(&mut reported, cause);
                if !lane.backoff(delay, &mut pending).await {
                    return;
                }
                continue;
            }
        };
        reported = false;
        delay = Duration::from_millis(50);
        let mut client = WorkerClient::new(channel)
            .max_decoding_message_size(max_any_peer_message_bytes())
            .max_encoding_message_size(max_any_peer_message_bytes());
        let (tx, stream_rx) = mpsc::unbounded_channel::<PeerMessage>();
        for (pm, _) in pending.drain(..) {
            let _ = tx.send(pm);
        }
        let call = client.cells(UnboundedReceiverStream::new(stream_rx));
        tokio::pin!(call);
        let ended = loop {
            tokio::select! {
                m = lane.rx.recv() => match m {
                    Some((pm, _)) => {
                        let _ = tx.send(pm);
                    }
                    None => {
                        // The epoch ended here: finish the stream.
                        drop(tx);
                        let _ = tokio::time::timeout(timeout, &mut call).await;
                        return;
                    }
                },
                r = &mut call => break r,
            }
        };
        down_since = Instant::now();
        let why = match ended {
            Ok(_) => "the peer ended the stream".to_string(),
            Err(e) => e.to_string(),
        };
        let cause = format!(
            "the stream to peer {} at {} broke: {why}",
            lane.peer.id, lane.peer.grpc
        );
        lane.report(&mut reported, cause);
        if !lane.backoff(delay, &mut pending).await {
            return;
        }
    }
}

/// QUIC to a peer: one ordered stream for control messages, one stream per
/// cell; connect, idle (keepalive) and write deadlines of the peer
/// timeout. Like the gRPC lane it reports a peer it cannot reach and
/// reconnects until the epoch ends.
async fn quic_lane(endpoint: quinn::Endpoint, mut lane: Lane) {
    let timeout = lane.watch.timeout;
    let Some(addr) = lane.peer.quic else {
        tracing::error!(peer = %lane.peer.id, "the peer has no QUIC address");
        return;
    };
    let (mut config, server_name) = match lane.links.peer_quic(&lane.peer) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!(peer = %lane.peer.id, error = %e, "QUIC client configuration");
            return;
        }
    };
    config.transport_config(crate::quic::peer_transport(timeout));
    let mut pending: VecDeque<(PeerMessage, bool)> = VecDeque::new();
    let mut down_since = Instant::now();
    let mut reported = false;
    let mut delay = Duration::from_millis(50);
    loop {
        let attempt = async {
            let connecting = endpoint
                .connect_with(config.clone(), addr, &server_name)
                .map_err(|e| e.to_string())?;
            let conn = connecting.await.map_err(|e| e.to_string())?;
            let control = conn.open_uni().await.map_err(|e| e.to_string())?;
            Ok::<_, String>((conn, control))
        };
        let (conn, mut control) = match tokio::time::timeout(timeout, attempt).await {
            Ok(Ok(c)) => c,
            failed => {
                let why = match failed {
                    Ok(Err(e)) => e,
                    _ => format!("no answer within {} ms", timeout.as_millis()),
                };
                if down_since.elapsed() >= timeout || why.starts_with("no answer") {
                    let cause = format!(
                        "cannot connect to peer {} at {addr} (QUIC) for {} ms: {why}",
                        lane.peer.id,
                        down_since.elapsed().as_millis()
                    );
                    lane.report(&mut reported, cause);
                }
                if !lane.backoff(delay, &mut pending).await {
                    return;
                }
                delay = (delay * 2).min(Duration::from_secs(1));
                continue;
            }
        };
        reported = false;
        delay = Duration::from_millis(50);
        let why = 'connected: loop {
            let next = match pending.pop_front() {
                Some(m) => Some(m),
                None => tokio::select! {
                    m = lane.rx.recv() => m,
                    e = conn.closed() => break 'connected e.to_string(),
                },
            };
            let Some((pm, carries_cell)) = next else {
                let _ = control.finish();
                return;
            };
            let frame = frame(&pm);
            if carries_cell {
                let conn = conn.clone();
                tokio::spawn(async move {
                    if let Ok(mut s) = conn.open_uni().await {
                        let _ = tokio::time::timeout(timeout * 4, s.write_all(&frame)).await;
                        let _ = s.finish();
                    }
                });
            } else {
                match tokio::time::timeout(timeout, control.write_all(&frame)).await {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => break e.to_string(),
                    Err(_) => break format!("a write blocked for {} ms", timeout.as_millis()),
                }
            }
        };
        conn.close(0u32.into(), b"unreachable");
        down_since = Instant::now();
        let cause = format!(
            "the QUIC connection to peer {} at {addr} broke: {why}",
            lane.peer.id
        );
        lane.report(&mut reported, cause);
        if !lane.backoff(delay, &mut pending).await {
            return;
        }
    }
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
                        // Checked before allocating: at most the running
                        // epoch's largest cell, a control message otherwise.
                        if n > router.max_frame_bytes() {
                            router.lock().counters.refused += 1;
                            tracing::warn!(bytes = n, "refused an oversized QUIC frame");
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

#[cfg(test)]
mod tests {
    use super::*;
    use paravol_common::schedule::Msg;
    use paravol_common::tf::TransferFunction;
    use paravol_proto::pb;
    use pb::peer_message::Msg as M;

    /// 16³ voxels in 8³ cells (built through serde: this crate has no glam).
    fn grid_16_in_8() -> CellGrid {
        let grid: CellGrid =
            serde_json::from_str(r#"{"dims":[16,16,16],"cell_size":8,"counts":[2,2,2]}"#).unwrap();
        assert_eq!(grid.n_cells(), 8);
        assert_eq!(grid.block_side(), 12);
        grid
    }

    fn route(job: u64, epoch: u64) -> (Route, std::sync::mpsc::Receiver<Inbound>) {
        let (tx, rx) = std::sync::mpsc::channel();
        let tf = TransferFunction::ramp(0.0, 1.0, 1.0, [1.0; 3]);
        let route = Route {
            epoch: EpochId { job, epoch },
            inbound: tx,
            grid: grid_16_in_8(),
            voxel_type: VoxelType::U8,
            lut: Arc::new(Lut::new(&tf, 1.0)),
            traffic: Arc::new(Traffic::default()),
        };
        (route, rx)
    }

    fn rqst(job: u64, epoch: u64, from: u32, cell: u32) -> PeerMessage {
        PeerMessage {
            job_id: job,
            epoch,
            from,
            msg: Some(M::Rqst(pb::Rqst {
                cell,
                requester: from,
                tracked: false,
            })),
        }
    }

    fn data(job: u64, epoch: u64, from: u32, bytes: usize) -> PeerMessage {
        PeerMessage {
            job_id: job,
            epoch,
            from,
            msg: Some(M::Data(pb::CellData {
                cell: 0,
                tracked: false,
                voxels_zstd: vec![7; bytes],
            })),
        }
    }

    fn deliver(r: &Router, pm: PeerMessage) {
        let n = pm.encoded_len() as u64;
        r.deliver(pm, n);
    }

    #[test]
    fn far_future_and_early_cell_messages_are_refused_not_held() {
        let r = Router::default();
        let (cur, _rx) = route(3, 2);
        r.set(Some(cur));
        // The probe: five 60 MiB messages for far-future epochs.
        for i in 0..5 {
            deliver(&r, data(3, 1000 + i, 9, 60 << 20));
        }
        assert_eq!(r.early_bytes(), 0);
        assert_eq!(r.counters().refused, 5);
        // Even for the next epoch a cell is not held: nobody asked for it.
        deliver(&r, data(3, 3, 1, 1000));
        assert_eq!(r.early_bytes(), 0);
        assert_eq!(r.counters().refused, 6);
        // Stale messages are counted apart.
        deliver(&r, rqst(3, 1, 1, 0));
        deliver(&r, rqst(2, 9, 1, 0));
        assert_eq!(r.counters().stale, 2);
    }

    #[test]
    fn next_epoch_control_messages_are_held_per_peer_and_delivered_in_order() {
        let r = Router::default();
        let (cur, _rx) = route(3, 2);
        r.set(Some(cur));
        r.set(None);
        deliver(&r, rqst(3, 3, 1, 5));
        deliver(&r, rqst(3, 3, 1, 6));
        deliver(&r, rqst(3, 4, 1, 7)); // two epochs ahead: refused
        assert_eq!(r.counters().refused, 1);
        let held = r.early_bytes();
        assert!(held > 0);
        // One peer fills its share; another still gets in.
        let one = rqst(3, 3, 2, 1).encoded_len() as u64;
        let fits = (EARLY_PEER_BYTES - held) / one;
        for _ in 0..fits + 10 {
            deliver(&r, rqst(3, 3, 1, 1));
        }
        assert!(r.early_bytes() <= EARLY_PEER_BYTES);
        assert!(r.counters().refused >= 10);
        deliver(&r, rqst(3, 3, 2, 7));
        assert!(r.early_bytes() > EARLY_PEER_BYTES - one);
        let (next, rx) = route(3, 3);
        r.set(Some(next));
        assert_eq!(r.early_bytes(), 0);
        let cells: Vec<u32> = rx
            .try_iter()
            .filter_map(|m| match m {
                Inbound::Peer {
                    msg: Msg::Rqst { cell, .. },
                    ..
                } => Some(cell.0),
                _ => None,
            })
            .collect();
        assert_eq!(&cells[..2], &[5, 6]);
        assert_eq!(*cells.last().unwrap(), 7);
    }

    #[test]
    fn the_early_buffer_is_bounded_in_all_across_claimed_senders() {
        let r = Router::default();
        for from in 0..4_000u32 {
            for cell in 0..200 {
                deliver(&r, rqst(1, 1, from, cell));
            }
        }
        assert!(r.early_bytes() <= EARLY_CAP_BYTES);
        assert!(r.counters().refused > 0);
        // A new epoch drops what is no longer for the next one.
        let (cur, _rx) = route(1, 5);
        r.set(Some(cur));
        assert_eq!(r.early_bytes(), 0);
    }

    #[test]
    fn message_limits_are_the_largest_legal_cell_message() {
        let (cur, _rx) = route(1, 1);
        let legal = max_peer_message_bytes(&cur.grid, cur.voxel_type);
        // A 12³ u8 block, incompressible, with framing, fits.
        let block = cur.grid.block_voxels();
        let noise: Vec<u8> = (0..block as u64)
            .map(|i| (paravol_common::schedule::plan::mix64(i) & 0xff) as u8)
            .collect();
        let z = zstd::bulk::compress(&noise, paravol_proto::WIRE_ZSTD_LEVEL).unwrap();
        let pm = PeerMessage {
            job_id: u64::MAX,
            epoch: u64::MAX,
            from: u32::MAX,
            msg: Some(M::Data(pb::CellData {
                cell: u32::MAX,
                tracked: true,
                voxels_zstd: z,
            })),
        };
        assert!(pm.encoded_len() <= legal, "{} > {legal}", pm.encoded_len());
        assert!(legal < 2 * block + 4096);
        let r = Router::default();
        assert_eq!(r.max_frame_bytes(), CONTROL_FRAME_BYTES);
        r.set(Some(cur));
        assert_eq!(r.max_frame_bytes(), legal.max(CONTROL_FRAME_BYTES));
        // A message above the epoch's bound is refused.
        let big = data(1, 1, 2, legal);
        deliver(&r, big);
        assert_eq!(r.counters().refused, 1);
        // The service limit admits the largest cell of any job, and no more
        // than a little over it.
        let side = (paravol_common::job::MAX_CELL_SIZE + 4) as usize;
        let largest = side * side * side * 4;
        assert!(max_any_peer_message_bytes() > largest);
        assert!(max_any_peer_message_bytes() < largest + largest / 100);
    }
}
