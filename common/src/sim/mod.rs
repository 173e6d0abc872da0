//! The simulated cluster: the very `schedule::Node` state machines the
//! worker daemons run, driven for N virtual nodes over a deterministic
//! discrete-event network.
//!
//! Each node alternates between handling the messages that reached it
//! (each costs the start-up time) and one bounded chunk of work from
//! [`Node::poll`] (the node's poll budget, [`poll_budget`]: about 1 ms of
//! the simulated node's own time), whose cost comes from a [`CostModel`]
//! calibrated on the real kernel. Home cells load from the source after `ns_per_cell_load`.
//! Frames are assembled from the tiles the nodes emit.
//!
//! Invariants:
//! - deterministic: the same plan, source and configuration give the same
//!   results, byte for byte in JSON (no wall clock, no thread timing; events
//!   are ordered by time, then by a sequence number);
//! - the frames are exactly the frames the algorithms rendered, so they can
//!   be compared bit for bit with the single-process renderer;
//! - with `check_invariants`, the directory invariants of `schedule::cells`
//!   are checked after every event, accounting for messages in flight.

pub mod cow;
pub mod fit;
pub mod net;
pub mod scenario;

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap, HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};

use crate::cell::CellId;
use crate::image::Image;
use crate::render::kernel::Traversal;
use crate::render::sample::PreparedCell;
use crate::schedule::{
    ActionHandler, Event, JobPlan, MSG_KINDS, Msg, MsgKind, Node, NodeId, NodeStats, Poll, Work,
    dispatch,
};
use crate::source::{CellSource, SourceError};
pub use net::{Medium, Network, NetworkConfig};

/// Bytes of a message that carries no cell (ids and a header).
pub const SMALL_MESSAGE_BYTES: u64 = 48;

/// Nanoseconds per unit of work: the compute model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CostModel {
    /// Per sample position in a non-empty cell.
    pub ns_per_sample: f64,
    /// Per sample that read voxels.
    pub ns_per_read: f64,
    /// Per sample shaded and composited.
    pub ns_per_composited: f64,
    /// Per ray-cell segment through a non-empty cell.
    pub ns_per_segment: f64,
    /// Per leap over empty cells.
    #[serde(default)]
    pub ns_per_empty_segment: f64,
    /// Per ray set up.
    pub ns_per_ray: f64,
    /// Per planning step (walking a ray's cells without sampling).
    pub ns_per_walk: f64,
    /// Loading one home cell (read + decompress, or make).
    pub ns_per_cell_load: f64,
    /// Receiving one cell (decompress + prepare).
    pub ns_per_cell_receive: f64,
    /// Multiplies every compute cost (e.g. 60 to model the seed's 150 MHz
    /// Alpha against this machine).
    pub slowdown: f64,
}

impl Default for CostModel {
    /// Measured on the development machine (2-core Xeon, one thread) by
    /// `paravol sim calibrate` on 2026-12-14, the same values as
    /// docs/sim/calibration.json; see docs/simulation.md.
    fn default() -> CostModel {
        // `paravol sim calibrate --write docs/sim/calibration.json`,
        // 2026-12-14, quiet machine: every term fitted (non-negative least
        // squares over 48 frames of 8 configurations); relative error
        // median 11.2%, worst 26.6%. Planning walks and cell costs are
        // measured directly.
        CostModel {
            ns_per_sample: 9.062,
            ns_per_read: 0.0,
            ns_per_composited: 35.268,
            ns_per_segment: 36.535,
            ns_per_empty_segment: 0.0,
            ns_per_ray: 150.985,
            ns_per_walk: 93.285,
            ns_per_cell_load: 93_944.6,
            ns_per_cell_receive: 68_372.3,
            slowdown: 1.0,
        }
    }
}

impl CostModel {
    /// Nanoseconds for a chunk of work.
    pub fn work_ns(&self, w: &Work) -> u64 {
        let m = &w.march;
        let ns = m.samples as f64 * self.ns_per_sample
            + m.samples_read as f64 * self.ns_per_read
            + m.samples_composited as f64 * self.ns_per_composited
            + m.segments as f64 * self.ns_per_segment
            + m.empty_segments as f64 * self.ns_per_empty_segment
            + w.rays as f64 * self.ns_per_ray
            + w.walked as f64 * self.ns_per_walk;
        (ns * self.slowdown).ceil() as u64
    }
}

/// Simulator configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// The network.
    pub network: NetworkConfig,
    /// The compute model.
    pub cost: CostModel,
    /// Check the directory invariants after every event (slow; tests).
    pub check_invariants: bool,
    /// Threads each node marches its rays on ([`Node::set_lanes`]): 1, the
    /// seed's one CPU a node, unless a test asks for more. A poll's work is
    /// charged as if its lanes shared it evenly.
    #[serde(default = "one_lane")]
    pub lanes: u32,
}

fn one_lane() -> u32 {
    1
}

/// Errors of a simulation.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A cell could not be loaded.
    #[error(transparent)]
    Source(#[from] SourceError),
    /// The scenario's job spec does not resolve.
    #[error(transparent)]
    Job(#[from] crate::job::JobError),
    /// The job cannot be planned.
    #[error(transparent)]
    Plan(#[from] crate::render::RenderError),
    /// The scenario names a network that has no preset.
    #[error("unknown network `{name}` (known: {known})")]
    UnknownNetwork {
        /// The name given.
        name: String,
        /// The presets.
        known: String,
    },
    /// The scenario is inconsistent.
    #[error("scenario: {detail}")]
    Scenario {
        /// What is wrong.
        detail: String,
    },
    /// The run stopped making progress.
    #[error("the simulation stalled at {time_ns} ns: {detail}")]
    Stalled {
        /// When.
        time_ns: u64,
        /// Which nodes wait for what.
        detail: String,
    },
    /// An invariant of the cell protocol broke.
    #[error("invariant broken at {time_ns} ns: {detail}")]
    Invariant {
        /// When.
        time_ns: u64,
        /// What.
        detail: String,
    },
}

/// What one node did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NodeReport {
    /// The node.
    pub node: u32,
    /// Its counters.
    pub stats: NodeStats,
    /// Time computing (work chunks and message handling), ns.
    pub busy_ns: u64,
    /// Time blocked waiting for a cell, ns.
    pub blocked_ns: u64,
    /// When it finished its last phase, ns.
    pub finished_ns: u64,
    /// Bytes it sent.
    pub bytes_sent: u64,
    /// Bytes it received.
    pub bytes_received: u64,
    /// Messages it sent, by kind.
    pub messages_sent: BTreeMap<MsgKind, u64>,
    /// Bytes it sent to each other node (the traffic matrix row).
    pub bytes_to: Vec<u64>,
    /// Polls that did work.
    #[serde(default)]
    pub polls: u64,
    /// The largest poll, in work units (`Work::units`): the longest a node
    /// went without handling its messages is this poll's cost.
    #[serde(default)]
    pub max_poll_units: u64,
}

/// One frame's timing.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FrameReport {
    /// Frame number.
    pub frame: u32,
    /// Phase number.
    pub phase: u32,
    /// When its last tile finished, ns.
    pub done_ns: u64,
}

/// The result of a simulation.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SimResult {
    /// Nodes simulated.
    pub nodes: u32,
    /// Total simulated time, ns.
    pub total_ns: u64,
    /// Per frame.
    pub frames: Vec<FrameReport>,
    /// Per node.
    pub per_node: Vec<NodeReport>,
    /// Each phase's algorithm and why.
    pub phases: Vec<PhaseReport>,
    /// Cells loaded from the source in all (decompressions).
    pub cell_loads: u64,
    /// The frames (not serialised).
    #[serde(skip)]
    pub images: Vec<Image>,
}

/// A phase's summary.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PhaseReport {
    /// Phase number.
    pub index: u32,
    /// Frames in the phase.
    pub frames: u32,
    /// Algorithm.
    pub algorithm: String,
    /// Why.
    pub reason: String,
}

impl SimResult {
    /// CellFlow's neighbour traffic over all nodes: (cells received from a
    /// ring neighbour, requests a neighbour could not answer).
    pub fn neighbour_totals(&self) -> (u64, u64) {
        self.per_node.iter().fold((0, 0), |(f, m), n| {
            (
                f + n.stats.cells.from_neighbours,
                m + n.stats.cells.neighbour_misses,
            )
        })
    }

    /// Mean time per frame, ms.
    pub fn ms_per_frame(&self) -> f64 {
        self.total_ns as f64 / 1e6 / self.frames.len().max(1) as f64
    }

    /// When the initial distribution ends, ns: the time the last frame of
    /// the first phase is done. The first phase is where every cell a node
    /// needs is first loaded from the source and moved to it (the seed's
    /// preprocessing stage, which its tables leave out); later phases move
    /// only what the view change needs. `None` for a single-phase job.
    pub fn distribution_ns(&self) -> Option<u64> {
        if !self.frames.iter().any(|f| f.phase > 0) {
            return None;
        }
        self.frames
            .iter()
            .filter(|f| f.phase == 0)
            .map(|f| f.done_ns)
            .max()
    }

    /// Mean time per frame after the initial distribution, ms: the frames
    /// of the phases after the first over the time from the end of the
    /// first phase to the end of the job. The same as
    /// [`ms_per_frame`](Self::ms_per_frame) for a single-phase job.
    pub fn ms_per_frame_after_distribution(&self) -> f64 {
        match self.distribution_ns() {
            Some(end) => {
                let later = self.frames.iter().filter(|f| f.phase > 0).count();
                self.total_ns.saturating_sub(end) as f64 / 1e6 / later.max(1) as f64
            }
            None => self.ms_per_frame(),
        }
    }

    /// Cells received by all nodes.
    pub fn cells_received(&self) -> u64 {
        self.per_node.iter().map(|n| n.stats.cells.received).sum()
    }

    /// Fraction of node time spent blocked on cells.
    pub fn blocked_fraction(&self) -> f64 {
        let blocked: u64 = self.per_node.iter().map(|n| n.blocked_ns).sum();
        let total = self.total_ns as f64 * self.per_node.len() as f64;
        if total == 0.0 {
            0.0
        } else {
            blocked as f64 / total
        }
    }
}

/// Cells shared by all simulated nodes: one prepared copy per cell, and
/// its compressed wire size.
#[derive(Debug)]
pub struct SharedCells<'a> {
    source: &'a dyn CellSource,
    lut: Arc<crate::tf::Lut>,
    cells: Mutex<HashMap<CellId, (Arc<PreparedCell>, u64)>>,
}

impl<'a> SharedCells<'a> {
    /// Cells of `source` prepared for `lut`.
    pub fn new(source: &'a dyn CellSource, lut: Arc<crate::tf::Lut>) -> SharedCells<'a> {
        SharedCells {
            source,
            lut,
            cells: Mutex::new(HashMap::new()),
        }
    }

    /// The prepared cell and its wire bytes.
    pub fn get(&self, id: CellId) -> Result<(Arc<PreparedCell>, u64), SourceError> {
        if let Some(c) = self
            .cells
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&id)
        {
            return Ok(c.clone());
        }
        let raw = self.source.load_cell(id)?;
        let bytes = raw.voxels.to_le_bytes();
        let wire = zstd::bulk::compress(&bytes, 1).map_or(bytes.len(), |c| c.len()) as u64
            + SMALL_MESSAGE_BYTES;
        let cell = Arc::new(PreparedCell::new(&raw, Some(&self.lut)));
        let entry = (cell, wire);
        self.cells
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, entry.clone());
        Ok(entry)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Kind {
    Ready,
    Deliver,
    Loaded,
}

#[derive(Debug)]
enum Payload {
    Msg { from: NodeId, msg: Msg, bytes: u64 },
    Loaded(Arc<PreparedCell>),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NodeState {
    Idle,
    Scheduled,
    Blocked(u64),
    Done,
}

/// The fewest work units a simulated poll does.
pub const MIN_POLL_WORK: u64 = 32;

/// The work units of one simulated poll: the real default (about 1 ms of
/// work on this machine) divided by the slowdown, so that a simulated
/// node's chunk also lasts about 1 ms of its own time and it answers its
/// messages as often as a real node does.
pub fn poll_budget(cost: &CostModel) -> u64 {
    let units = crate::schedule::phase::DEFAULT_POLL_WORK as f64 / cost.slowdown.max(1e-9);
    (units.round() as u64).max(MIN_POLL_WORK)
}

/// Runs a job on a simulated cluster of `plan.nodes`.
pub fn simulate(
    plan: Arc<JobPlan>,
    source: &dyn CellSource,
    config: &SimConfig,
) -> Result<SimResult, SimError> {
    let traversal = Arc::new(Traversal::new(plan.grid, plan.empty.as_ref().clone()));
    let shared = SharedCells::new(source, Arc::clone(&plan.lut));
    let n = plan.nodes.len();
    let index_of: HashMap<NodeId, usize> = plan
        .nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (*n, i))
        .collect();
    let budget = poll_budget(&config.cost);
    let mut nodes: Vec<Node> = plan
        .nodes
        .iter()
        .map(|&id| {
            let mut node = Node::new(id, Arc::clone(&plan), Arc::clone(&traversal));
            node.set_poll_budget(budget);
            node.set_lanes(config.lanes);
            node
        })
        .collect();
    let mut network = Network::new(config.network.clone(), n);
    let mut queue = EventQueue::default();
    let mut inbox: Vec<VecDeque<(Event, u64)>> = (0..n).map(|_| VecDeque::new()).collect();
    let mut state = vec![NodeState::Idle; n];
    let mut free_at = vec![0u64; n];
    let mut reports: Vec<NodeReport> = plan
        .nodes
        .iter()
        .map(|id| NodeReport {
            node: id.0,
            stats: NodeStats::default(),
            busy_ns: 0,
            blocked_ns: 0,
            finished_ns: 0,
            bytes_sent: 0,
            bytes_received: 0,
            messages_sent: MSG_KINDS.iter().map(|k| (*k, 0)).collect(),
            bytes_to: vec![0; n],
            polls: 0,
            max_poll_units: 0,
        })
        .collect();
    let mut assembly = Assembly::new(&plan);
    let mut in_flight = InFlight::default();
    let mut cell_loads = 0u64;

    for (i, st) in state.iter_mut().enumerate() {
        queue.push(0, Kind::Ready, i);
        *st = NodeState::Scheduled;
    }
    let mut now = 0u64;
    let mut events = 0u64;
    while let Some(Reverse((t, s, kind, i))) = queue.heap.pop() {
        now = t;
        events += 1;
        match kind {
            Kind::Deliver | Kind::Loaded => {
                let event = match queue.payloads.remove(&s) {
                    Some(Payload::Msg { from, msg, bytes }) => {
                        reports[i].bytes_received += bytes;
                        Event::Message { from, msg }
                    }
                    Some(Payload::Loaded(cell)) => Event::HomeLoaded { cell },
                    _ => continue,
                };
                inbox[i].push_back((event, t));
                wake(&mut state, &mut queue, &mut reports, &free_at, i, t);
            }
            Kind::Ready => {
                if free_at[i] > t {
                    queue.push(free_at[i], Kind::Ready, i);
                    continue;
                }
                let mut clock = t;
                let mut out = Vec::new();
                while let Some((event, _)) = inbox[i].pop_front() {
                    if let Event::Message { msg, .. } = &event {
                        in_flight.arrive(msg, plan.nodes[i]);
                    }
                    let cost = match &event {
                        Event::Message { msg, .. } => {
                            config.network.startup_ns
                                + if msg.carries_cell() {
                                    (config.cost.ns_per_cell_receive * config.cost.slowdown) as u64
                                } else {
                                    0
                                }
                        }
                        Event::HomeLoaded { .. } => 0,
                    };
                    clock += cost;
                    nodes[i].handle(event, &mut out);
                }
                let poll = nodes[i].poll(&mut out);
                let work_ns = match poll {
                    Poll::Worked(w) => {
                        reports[i].polls += 1;
                        reports[i].max_poll_units = reports[i].max_poll_units.max(w.units());
                        config.cost.work_ns(&w) / u64::from(config.lanes.max(1))
                    }
                    _ => 0,
                };
                clock += work_ns;
                // Dispatch what the node asked for, at the end of its chunk.
                dispatch(
                    out,
                    &mut SimActions {
                        i,
                        clock: &mut clock,
                        plan: &plan,
                        config,
                        shared: &shared,
                        index_of: &index_of,
                        network: &mut network,
                        queue: &mut queue,
                        reports: &mut reports,
                        in_flight: &mut in_flight,
                        assembly: &mut assembly,
                        cell_loads: &mut cell_loads,
                    },
                )?;
                reports[i].busy_ns += clock - t;
                free_at[i] = clock;
                match poll {
                    Poll::Worked(_) => {
                        queue.push(clock, Kind::Ready, i);
                        state[i] = NodeState::Scheduled;
                    }
                    Poll::Blocked => {
                        if inbox[i].is_empty() {
                            state[i] = NodeState::Blocked(clock);
                        } else {
                            queue.push(clock, Kind::Ready, i);
                            state[i] = NodeState::Scheduled;
                        }
                    }
                    Poll::Done => {
                        if state[i] != NodeState::Done {
                            reports[i].finished_ns = clock;
                        }
                        state[i] = if inbox[i].is_empty() {
                            NodeState::Done
                        } else {
                            queue.push(clock, Kind::Ready, i);
                            NodeState::Scheduled
                        };
                        if state[i] == NodeState::Done {
                            reports[i].finished_ns = reports[i].finished_ns.max(clock);
                        }
                    }
                }
                if config.check_invariants {
                    check_directory(&plan, &nodes, &in_flight).map_err(|detail| {
                        SimError::Invariant {
                            time_ns: now,
                            detail,
                        }
                    })?;
                }
            }
        }
        if events > 2_000_000_000 {
            break;
        }
    }
    // Everyone must be done.
    let stuck: Vec<String> = (0..n)
        .filter(|&i| !matches!(state[i], NodeState::Done))
        .map(|i| {
            format!(
                "{} in phase {} ({:?})",
                plan.nodes[i],
                nodes[i].phase(),
                state[i]
            )
        })
        .collect();
    if !stuck.is_empty() || assembly.tiles_left.iter().any(|&t| t > 0) {
        return Err(SimError::Stalled {
            time_ns: now,
            detail: if stuck.is_empty() {
                "frames are missing tiles".into()
            } else {
                stuck.join(", ")
            },
        });
    }
    for (i, node) in nodes.iter().enumerate() {
        reports[i].stats = node.stats();
    }
    let total_ns = reports.iter().map(|r| r.finished_ns).max().unwrap_or(0);
    Ok(SimResult {
        nodes: n as u32,
        total_ns,
        frames: (0..plan.frames.len())
            .map(|f| FrameReport {
                frame: f as u32,
                phase: assembly.frame_of_phase[f],
                done_ns: assembly.frame_done[f],
            })
            .collect(),
        per_node: reports,
        phases: plan
            .phases
            .iter()
            .map(|p| PhaseReport {
                index: p.index,
                frames: p.frames.len() as u32,
                algorithm: p.algorithm.name().to_string(),
                reason: p.reason.clone(),
            })
            .collect(),
        cell_loads,
        images: assembly.images,
    })
}

/// The simulator's events in time order (ties by sequence number), with
/// the payloads of deliveries and loads by sequence number.
#[derive(Debug, Default)]
struct EventQueue {
    heap: BinaryHeap<Reverse<(u64, u64, Kind, usize)>>,
    seq: u64,
    payloads: HashMap<u64, Payload>,
}

impl EventQueue {
    /// Schedules an event for node `i` at `t`; returns its sequence number.
    fn push(&mut self, t: u64, kind: Kind, i: usize) -> u64 {
        self.seq += 1;
        self.heap.push(Reverse((t, self.seq, kind, i)));
        self.seq
    }

    /// Schedules the arrival of `payload` at node `i` at `t`.
    fn push_payload(&mut self, t: u64, kind: Kind, i: usize, payload: Payload) {
        let id = self.push(t, kind, i);
        self.payloads.insert(id, payload);
    }
}

/// Frames assembled from the tiles the nodes emit.
#[derive(Debug)]
struct Assembly {
    images: Vec<Image>,
    frame_of_phase: Vec<u32>,
    tiles_left: Vec<usize>,
    frame_done: Vec<u64>,
}

impl Assembly {
    fn new(plan: &JobPlan) -> Assembly {
        let bg = crate::schedule::background(plan);
        let images = plan
            .frames
            .iter()
            .map(|_| Image::new(plan.width, plan.height, bg))
            .collect();
        let mut frame_of_phase = vec![0u32; plan.frames.len()];
        for p in &plan.phases {
            for &f in &p.frames {
                frame_of_phase[f as usize] = p.index;
            }
        }
        let tiles_left = frame_of_phase
            .iter()
            .map(|&p| plan.regions(plan.phases[p as usize].algorithm).tiles.len())
            .collect();
        Assembly {
            images,
            frame_of_phase,
            tiles_left,
            frame_done: vec![0u64; plan.frames.len()],
        }
    }
}

/// Carries out one node's actions at the end of its work chunk: sends go
/// on the virtual network, loads complete after the load cost, tiles go
/// into the frames.
struct SimActions<'s, 'a> {
    i: usize,
    clock: &'s mut u64,
    plan: &'s JobPlan,
    config: &'s SimConfig,
    shared: &'s SharedCells<'a>,
    index_of: &'s HashMap<NodeId, usize>,
    network: &'s mut Network,
    queue: &'s mut EventQueue,
    reports: &'s mut [NodeReport],
    in_flight: &'s mut InFlight,
    assembly: &'s mut Assembly,
    cell_loads: &'s mut u64,
}

impl ActionHandler for SimActions<'_, '_> {
    type Error = SimError;

    fn send(&mut self, to: NodeId, msg: Msg) -> Result<(), SimError> {
        let (i, j) = (self.i, self.index_of[&to]);
        let bytes = if msg.carries_cell() {
            self.shared.get(msg.cell())?.1
        } else {
            SMALL_MESSAGE_BYTES
        };
        *self.clock += self.config.network.startup_ns;
        let arrival = self.network.send(i, j, bytes, *self.clock);
        let r = &mut self.reports[i];
        r.bytes_sent += bytes;
        r.bytes_to[j] += bytes;
        *r.messages_sent.entry(msg.kind()).or_default() += 1;
        self.in_flight.depart(&msg, to);
        let from = self.plan.nodes[i];
        self.queue
            .push_payload(arrival, Kind::Deliver, j, Payload::Msg { from, msg, bytes });
        Ok(())
    }

    fn load_home(&mut self, cell: CellId) -> Result<(), SimError> {
        *self.cell_loads += 1;
        let (c, _) = self.shared.get(cell)?;
        let cost = &self.config.cost;
        let at = *self.clock + (cost.ns_per_cell_load * cost.slowdown) as u64;
        self.queue
            .push_payload(at, Kind::Loaded, self.i, Payload::Loaded(c));
        Ok(())
    }

    fn tile_done(
        &mut self,
        frame: u32,
        tile: u32,
        stripes: bool,
        pixels: Vec<[f32; 4]>,
    ) -> Result<(), SimError> {
        let f = frame as usize;
        let a = &mut *self.assembly;
        a.images[f].put_tile(&self.plan.region(stripes, tile), &pixels);
        a.tiles_left[f] -= 1;
        if a.tiles_left[f] == 0 {
            a.frame_done[f] = *self.clock;
        }
        Ok(())
    }
}

fn wake(
    state: &mut [NodeState],
    queue: &mut EventQueue,
    reports: &mut [NodeReport],
    free_at: &[u64],
    i: usize,
    t: u64,
) {
    match state[i] {
        NodeState::Scheduled => {}
        NodeState::Blocked(since) => {
            let at = t.max(free_at[i]);
            reports[i].blocked_ns += at.saturating_sub(since);
            queue.push(at, Kind::Ready, i);
            state[i] = NodeState::Scheduled;
        }
        NodeState::Idle | NodeState::Done => {
            queue.push(t.max(free_at[i]), Kind::Ready, i);
            state[i] = NodeState::Scheduled;
        }
    }
}

/// Tracked-copy messages in flight, for the directory invariant.
#[derive(Debug, Default)]
struct InFlight {
    /// (cell, node) → tracked DATA or FRWD on its way that will give `node` a copy.
    incoming: HashMap<(CellId, NodeId), u32>,
    /// (cell, node) → INV or RETURN-ACK on its way that will end `node`'s copy.
    ending: HashMap<(CellId, NodeId), u32>,
}

impl InFlight {
    fn key(msg: &Msg, to: NodeId) -> Option<(bool, CellId, NodeId)> {
        match msg {
            Msg::Data {
                cell,
                tracked: true,
            } => Some((true, cell.id, to)),
            Msg::Frwd { cell, requester } => Some((true, *cell, *requester)),
            Msg::Inv { cell } | Msg::ReturnAck { cell } => Some((false, *cell, to)),
            _ => None,
        }
    }

    fn depart(&mut self, msg: &Msg, to: NodeId) {
        if let Some((incoming, cell, node)) = InFlight::key(msg, to) {
            let map = if incoming {
                &mut self.incoming
            } else {
                &mut self.ending
            };
            *map.entry((cell, node)).or_default() += 1;
        }
    }

    fn arrive(&mut self, msg: &Msg, to: NodeId) {
        // Counted when the recipient handles the message, so a FRWD turns
        // into its DATA within one step.
        if let Some((incoming, cell, node)) = InFlight::key(msg, to) {
            let map = if incoming {
                &mut self.incoming
            } else {
                &mut self.ending
            };
            if let Some(c) = map.get_mut(&(cell, node)) {
                *c -= 1;
                if *c == 0 {
                    map.remove(&(cell, node));
                }
            }
        }
    }
}

/// Every home's directory lists exactly the nodes with a tracked copy or
/// one on its way, minus those whose copy is being ended.
fn check_directory(plan: &JobPlan, nodes: &[Node], in_flight: &InFlight) -> Result<(), String> {
    let mut holders: HashMap<CellId, Vec<NodeId>> = HashMap::new();
    for node in nodes {
        for cell in node.cells().tracked() {
            if !in_flight.ending.contains_key(&(cell, node.id())) {
                holders.entry(cell).or_default().push(node.id());
            }
        }
    }
    let deferred: Vec<(CellId, NodeId)> = nodes
        .iter()
        .flat_map(|n| n.cells().deferred_forwards())
        .collect();
    for &(cell, node) in in_flight.incoming.keys().chain(deferred.iter()) {
        let h = holders.entry(cell).or_default();
        if !h.contains(&node) {
            h.push(node);
        }
    }
    let by_id: HashMap<NodeId, &Node> = nodes.iter().map(|n| (n.id(), n)).collect();
    let mut cells: Vec<CellId> = holders.keys().copied().collect();
    for node in nodes {
        for id in plan.grid.ids() {
            if plan.homes.home(id) == node.id() && !node.cells().holders(id).is_empty() {
                cells.push(id);
            }
        }
    }
    cells.sort_unstable();
    cells.dedup();
    for cell in cells {
        let home = by_id[&plan.homes.home(cell)];
        let mut listed: Vec<NodeId> = home.cells().holders(cell).to_vec();
        listed.sort_unstable();
        let mut actual = holders.get(&cell).cloned().unwrap_or_default();
        actual.sort_unstable();
        if listed != actual {
            return Err(format!(
                "{cell}: the directory at {} lists {listed:?} but the holders are {actual:?}",
                home.id()
            ));
        }
    }
    for node in nodes {
        if node.cells().stats.anomalies > 0 {
            return Err(format!(
                "{} received a forward for a cell it does not hold",
                node.id()
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests;
