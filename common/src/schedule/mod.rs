//! The coherent algorithms as sans-IO state machines.
//!
//! A [`Node`] is one worker's share of a job. Its driver (the simulator in
//! `sim`, or the worker daemon) feeds it [`Event`]s (a message arrived, a
//! home cell finished loading) and calls [`Node::poll`] to do a bounded chunk
//! of rendering; both return [`Action`]s (send a message, load a home cell,
//! a tile is finished). A node never sleeps, spawns, reads a file or opens a
//! socket, so the very same code runs simulated and for real.
//!
//! Invariants:
//! - every algorithm renders every pixel with `render::kernel::march` on the
//!   same samples as the single-process renderer, so frames are bit-identical
//!   whatever the algorithm, node count, tile and cell size, cache or
//!   message timing (the oracle tests in `sim` check this);
//! - messages are handled between work chunks (§4.1: "messages handled
//!   between rays"), and handling never blocks;
//! - each module under `schedule` implements one algorithm over the shared
//!   cell layer in [`cells`].

pub mod activeray;
pub mod auto;
pub mod baseline;
pub mod cellflow;
pub mod cells;
pub mod local;
pub mod plan;
pub mod rayfront;

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::cell::CellId;
use crate::render::kernel::{MarchStats, Traversal};
use crate::render::sample::PreparedCell;
use crate::schedule::cells::{CellManager, CellStats};
pub use crate::schedule::plan::{AlgoParams, JobPlan, NodeId, Phase, SchedulerKind};

/// A message between nodes (§4.1's six kinds, plus return-to-home and the
/// neighbour requests of CellFlow).
#[derive(Clone, Debug)]
pub enum Msg {
    /// RQST: ask a cell's home for it.
    Rqst {
        /// The cell.
        cell: CellId,
        /// Who wants it.
        requester: NodeId,
        /// Whether the copy is tracked by the directory (ActiveRay).
        tracked: bool,
    },
    /// FRWD: the home asks a holder to send the cell to the requester.
    Frwd {
        /// The cell.
        cell: CellId,
        /// Who wants it.
        requester: NodeId,
    },
    /// DATA: a cell.
    Data {
        /// The cell.
        cell: Arc<PreparedCell>,
        /// Whether the copy is tracked.
        tracked: bool,
    },
    /// INVRQST: may I drop my copy?
    InvRqst {
        /// The cell.
        cell: CellId,
    },
    /// INV: yes, drop it.
    Inv {
        /// The cell.
        cell: CellId,
    },
    /// DINV: no, yours is the last copy.
    Dinv {
        /// The cell.
        cell: CellId,
    },
    /// Return a copy to its home (memory 95% full, §4.3.5).
    Return {
        /// The cell.
        cell: Arc<PreparedCell>,
    },
    /// The home has the returned copy.
    ReturnAck {
        /// The cell.
        cell: CellId,
    },
    /// CellFlow: ask a ring neighbour for a cell.
    NbrRqst {
        /// The cell.
        cell: CellId,
    },
    /// CellFlow: the neighbour has no copy.
    Miss {
        /// The cell.
        cell: CellId,
    },
}

/// Kinds of message, for counters.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MsgKind {
    /// RQST.
    Rqst,
    /// FRWD.
    Frwd,
    /// DATA.
    Data,
    /// INVRQST.
    InvRqst,
    /// INV.
    Inv,
    /// DINV.
    Dinv,
    /// RETURN.
    Return,
    /// RETURN-ACK.
    ReturnAck,
    /// Neighbour request.
    NbrRqst,
    /// Neighbour miss.
    Miss,
}

/// Every message kind.
pub const MSG_KINDS: [MsgKind; 10] = [
    MsgKind::Rqst,
    MsgKind::Frwd,
    MsgKind::Data,
    MsgKind::InvRqst,
    MsgKind::Inv,
    MsgKind::Dinv,
    MsgKind::Return,
    MsgKind::ReturnAck,
    MsgKind::NbrRqst,
    MsgKind::Miss,
];

impl Msg {
    /// The message's kind.
    pub fn kind(&self) -> MsgKind {
        match self {
            Msg::Rqst { .. } => MsgKind::Rqst,
            Msg::Frwd { .. } => MsgKind::Frwd,
            Msg::Data { .. } => MsgKind::Data,
            Msg::InvRqst { .. } => MsgKind::InvRqst,
            Msg::Inv { .. } => MsgKind::Inv,
            Msg::Dinv { .. } => MsgKind::Dinv,
            Msg::Return { .. } => MsgKind::Return,
            Msg::ReturnAck { .. } => MsgKind::ReturnAck,
            Msg::NbrRqst { .. } => MsgKind::NbrRqst,
            Msg::Miss { .. } => MsgKind::Miss,
        }
    }

    /// The cell the message is about.
    pub fn cell(&self) -> CellId {
        match self {
            Msg::Rqst { cell, .. }
            | Msg::Frwd { cell, .. }
            | Msg::InvRqst { cell }
            | Msg::Inv { cell }
            | Msg::Dinv { cell }
            | Msg::ReturnAck { cell }
            | Msg::NbrRqst { cell }
            | Msg::Miss { cell } => *cell,
            Msg::Data { cell, .. } | Msg::Return { cell } => cell.id,
        }
    }

    /// Whether it carries a cell's voxels.
    pub fn carries_cell(&self) -> bool {
        matches!(self, Msg::Data { .. } | Msg::Return { .. })
    }
}

/// Something that happened to a node.
#[derive(Clone, Debug)]
pub enum Event {
    /// A message arrived.
    Message {
        /// The sender.
        from: NodeId,
        /// The message.
        msg: Msg,
    },
    /// A home cell this node asked to load is ready.
    HomeLoaded {
        /// The cell, prepared.
        cell: Arc<PreparedCell>,
    },
}

/// Something a node asks its driver to do.
#[derive(Clone, Debug)]
pub enum Action {
    /// Send a message.
    Send {
        /// Recipient.
        to: NodeId,
        /// The message.
        msg: Msg,
    },
    /// Load (read and decompress, or make) one of this node's home cells
    /// and hand it back as [`Event::HomeLoaded`].
    LoadHome {
        /// The cell.
        cell: CellId,
    },
    /// A tile of a frame is finished.
    TileDone {
        /// Frame number.
        frame: u32,
        /// Tile number in the algorithm's regions.
        tile: u32,
        /// Which regions the tile number refers to.
        stripes: bool,
        /// Row-major pixels of the tile.
        pixels: Vec<[f32; 4]>,
    },
}

/// The work one poll did, for the simulator's cost model.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Work {
    /// Kernel counters.
    pub march: MarchStats,
    /// Rays set up.
    pub rays: u64,
    /// Ray-cell steps walked to plan fetches (FTBL, padding), without sampling.
    pub walked: u64,
}

impl Work {
    /// Adds another amount of work.
    pub fn add(&mut self, o: &Work) {
        self.march.add(&o.march);
        self.rays += o.rays;
        self.walked += o.walked;
    }
}

/// What a poll achieved.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Poll {
    /// Some work was done.
    Worked(Work),
    /// Nothing can proceed until a message or a home cell arrives.
    Blocked,
    /// Every phase is finished.
    Done,
}

/// Per-node counters (issue #3's list).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct NodeStats {
    /// Cell traffic.
    pub cells: CellStats,
    /// Kernel counters.
    pub work: Work,
    /// Passes over the ray list (ActiveRay) or cell activations (RayFront).
    pub ray_list_passes: u64,
    /// Rays postponed for a missing cell.
    pub postponed_rays: u64,
    /// Cells fetched (requested) per phase.
    pub fetched_per_phase: Vec<u64>,
    /// Distinct non-home cells each phase needed (RayFront's FTBL).
    pub needed_per_phase: Vec<u64>,
    /// Distinct cells (home or not) of each phase's FTBL not held when the
    /// phase started: what it must fetch or load (RayFront).
    pub ftbl_per_phase: Vec<u64>,
    /// Cells fetched on demand inside a phase (CellFlow: must be 0 on a
    /// smooth path).
    pub demand_fetches: u64,
    /// Cells fetched per frame (ActiveRay, which renders frame by frame).
    pub fetched_per_frame: Vec<u64>,
    /// Algorithm of each phase.
    pub algorithms: Vec<SchedulerKind>,
}

/// Context handed to a phase's algorithm.
#[derive(Debug)]
pub struct Ctx<'a> {
    /// This node.
    pub me: NodeId,
    /// The job.
    pub plan: &'a JobPlan,
    /// Ray traversal tables.
    pub traversal: &'a Traversal,
    /// Cells.
    pub cells: &'a mut CellManager,
    /// Counters.
    pub stats: &'a mut NodeStats,
}

/// Collects finished rays into tiles and emits tiles when complete.
#[derive(Debug)]
pub struct TileSink {
    frames: Vec<u32>,
    tiles: Vec<u32>,
    stripes: bool,
    buffers: Vec<Vec<[f32; 4]>>,
    remaining: Vec<u32>,
}

impl TileSink {
    /// Buffers for every (frame, tile) pair; `rays[f][t]` rays will arrive
    /// for slot `f * tiles + t`.
    pub fn new(
        frames: Vec<u32>,
        tiles: Vec<u32>,
        stripes: bool,
        plan: &JobPlan,
        background: [f32; 4],
    ) -> TileSink {
        let regions = if stripes { &plan.stripes } else { &plan.tiles };
        let mut buffers = Vec::with_capacity(frames.len() * tiles.len());
        for _ in &frames {
            for &t in &tiles {
                buffers.push(vec![background; regions.tiles[t as usize].n_pixels()]);
            }
        }
        let n = buffers.len();
        TileSink {
            frames,
            tiles,
            stripes,
            buffers,
            remaining: vec![0; n],
        }
    }

    /// Slot of (frame index in phase, tile index in my tiles).
    pub fn slot(&self, frame_i: usize, tile_i: usize) -> usize {
        frame_i * self.tiles.len() + tile_i
    }

    /// One more ray will arrive for `slot`.
    pub fn expect(&mut self, slot: usize) {
        self.remaining[slot] += 1;
    }

    /// A ray finished.
    pub fn finish(&mut self, slot: usize, pixel: usize, value: [f32; 4], out: &mut Vec<Action>) {
        self.buffers[slot][pixel] = value;
        self.remaining[slot] -= 1;
        if self.remaining[slot] == 0 {
            self.emit(slot, out);
        }
    }

    fn emit(&mut self, slot: usize, out: &mut Vec<Action>) {
        let f = slot / self.tiles.len();
        let t = slot % self.tiles.len();
        out.push(Action::TileDone {
            frame: self.frames[f],
            tile: self.tiles[t],
            stripes: self.stripes,
            pixels: std::mem::take(&mut self.buffers[slot]),
        });
    }

    /// Emits every tile of frame `frame_i` (index in the phase) no ray was
    /// expected for (all background); `None` flushes every frame.
    pub fn flush_empty(&mut self, frame_i: Option<usize>, out: &mut Vec<Action>) {
        let n = self.tiles.len();
        let slots = match frame_i {
            Some(f) => f * n..(f + 1) * n,
            None => 0..self.remaining.len(),
        };
        for slot in slots {
            if self.remaining[slot] == 0 && !self.buffers[slot].is_empty() {
                self.emit(slot, out);
            }
        }
    }
}

/// Encodes a ray's tag: slot and pixel.
pub fn tag(slot: usize, pixel: usize) -> u64 {
    ((slot as u64) << 24) | pixel as u64
}

/// Decodes a ray's tag.
pub fn untag(tag: u64) -> (usize, usize) {
    ((tag >> 24) as usize, (tag & 0xFF_FFFF) as usize)
}

enum Algo {
    RayFront(rayfront::RayFrontPhase),
    ActiveRay(activeray::ActiveRayPhase),
    CellFlow(cellflow::CellFlowPhase),
    Baseline(baseline::BaselinePhase),
}

impl std::fmt::Debug for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Algo::RayFront(_) => "RayFront",
            Algo::ActiveRay(_) => "ActiveRay",
            Algo::CellFlow(_) => "CellFlow",
            Algo::Baseline(_) => "Baseline",
        })
    }
}

/// What a phase's algorithm reports from a poll.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PhasePoll {
    /// Work was done.
    Worked(Work),
    /// Waiting for cells.
    Blocked,
    /// The phase is finished on this node.
    Finished,
}

/// One worker's share of a job.
#[derive(Debug)]
pub struct Node {
    me: NodeId,
    plan: Arc<JobPlan>,
    traversal: Arc<Traversal>,
    cells: CellManager,
    stats: NodeStats,
    phase: usize,
    algo: Option<Algo>,
    /// CellFlow's prefetch for the next phase, started during this one.
    next_padding: Option<Vec<CellId>>,
}

impl Node {
    /// Node `me` of `plan`; `traversal` is shared by all nodes of the job.
    pub fn new(me: NodeId, plan: Arc<JobPlan>, traversal: Arc<Traversal>) -> Node {
        let cell_bytes = auto::prepared_cell_bytes(&plan);
        let cells = CellManager::new(me, plan.homes.clone(), plan.params.cache_bytes, cell_bytes);
        Node {
            me,
            plan,
            traversal,
            cells,
            stats: NodeStats::default(),
            phase: 0,
            algo: None,
            next_padding: None,
        }
    }

    /// This node.
    pub fn id(&self) -> NodeId {
        self.me
    }

    /// Counters so far.
    pub fn stats(&self) -> NodeStats {
        let mut s = self.stats.clone();
        s.cells = self.cells.stats.clone();
        s
    }

    /// The cell layer (for invariant checks).
    pub fn cells(&self) -> &CellManager {
        &self.cells
    }

    /// The phase being rendered (or the number of phases when done).
    pub fn phase(&self) -> usize {
        self.phase
    }

    /// Handles an event; never blocks.
    pub fn handle(&mut self, event: Event, out: &mut Vec<Action>) {
        match event {
            Event::Message { from, msg } => self.cells.handle(from, msg, out),
            Event::HomeLoaded { cell } => self.cells.home_loaded(cell, out),
        }
        let arrived = self.cells.take_arrived();
        if arrived.is_empty() {
            return;
        }
        if let Some(Algo::ActiveRay(a)) = self.algo.as_mut() {
            a.cells_arrived(&arrived, &mut self.cells);
        }
    }

    /// Does a bounded chunk of work.
    pub fn poll(&mut self, out: &mut Vec<Action>) -> Poll {
        loop {
            if self.algo.is_none() {
                if self.phase >= self.plan.phases.len() {
                    return Poll::Done;
                }
                self.start_phase(out);
            }
            let mut ctx = Ctx {
                me: self.me,
                plan: &self.plan,
                traversal: &self.traversal,
                cells: &mut self.cells,
                stats: &mut self.stats,
            };
            let result = match self.algo.as_mut().expect("invariant: a phase is running") {
                Algo::RayFront(a) => a.poll(&mut ctx, out),
                Algo::ActiveRay(a) => a.poll(&mut ctx, out),
                Algo::CellFlow(a) => a.poll(&mut ctx, out),
                Algo::Baseline(a) => a.poll(&mut ctx, out),
            };
            match result {
                PhasePoll::Worked(w) => {
                    self.stats.work.add(&w);
                    return Poll::Worked(w);
                }
                PhasePoll::Blocked => return Poll::Blocked,
                PhasePoll::Finished => {
                    let fetched = self.cells.stats.requested_remote;
                    let before: u64 = self.stats.fetched_per_phase.iter().sum();
                    self.stats.fetched_per_phase.push(fetched - before);
                    if let Some(Algo::CellFlow(a)) = self.algo.take() {
                        self.next_padding = a.into_next_padding();
                    }
                    self.algo = None;
                    self.phase += 1;
                }
            }
        }
    }

    fn start_phase(&mut self, out: &mut Vec<Action>) {
        let phase = self.plan.phases[self.phase].clone();
        self.stats.algorithms.push(phase.algorithm);
        let next = self.plan.phases.get(self.phase + 1).cloned();
        let mut ctx = Ctx {
            me: self.me,
            plan: &self.plan,
            traversal: &self.traversal,
            cells: &mut self.cells,
            stats: &mut self.stats,
        };
        let padding = self.next_padding.take();
        self.algo = Some(match phase.algorithm {
            SchedulerKind::RayFront | SchedulerKind::Auto => {
                Algo::RayFront(rayfront::RayFrontPhase::new(&phase, &mut ctx, out))
            }
            SchedulerKind::ActiveRay => {
                Algo::ActiveRay(activeray::ActiveRayPhase::new(&phase, &mut ctx, out))
            }
            SchedulerKind::CellFlow => Algo::CellFlow(cellflow::CellFlowPhase::new(
                &phase,
                next.as_ref(),
                padding,
                &mut ctx,
                out,
            )),
            kind @ (SchedulerKind::Scanline | SchedulerKind::Spiral | SchedulerKind::Hilbert) => {
                Algo::Baseline(baseline::BaselinePhase::new(&phase, kind, &mut ctx, out))
            }
        });
    }
}

/// The background pixel of a job.
pub fn background(plan: &JobPlan) -> [f32; 4] {
    let b = plan.settings.background;
    [b[0], b[1], b[2], 0.0]
}

/// Walks a ray's non-empty cells without sampling (for fetch planning),
/// calling `f` for each; returns the number of steps.
pub fn walk_cells(
    setup: &crate::camera::RaySetup,
    traversal: &Traversal,
    dt: f32,
    mut f: impl FnMut(CellId, glam::UVec3),
) -> u64 {
    let mut state = crate::render::kernel::RayState::start(setup);
    let mut scratch = MarchStats::default();
    let mut steps = 0;
    while let Some((c, id)) = traversal.next_cell(&mut state, setup, dt, &mut scratch) {
        f(id, c);
        steps += 1;
        state.k = traversal.segment_end(setup, state.k, c, dt);
    }
    steps
}

/// A ray owned whole by one node, advanced until it needs a cell the node
/// does not hold (ActiveRay, CellFlow, the baselines).
#[derive(Clone, Copy, Debug)]
pub struct LocalRay {
    /// Geometry.
    pub setup: crate::camera::RaySetup,
    /// Compositing state.
    pub state: crate::render::kernel::RayState,
    /// The non-empty cell the ray is in, once found.
    pub at: Option<(glam::UVec3, CellId)>,
    /// Output slot.
    pub slot: u32,
    /// Pixel in the slot's tile.
    pub pixel: u32,
}

/// What advancing a local ray led to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RayOutcome {
    /// The ray is finished.
    Finished,
    /// The ray waits for this cell.
    Needs(CellId),
}

impl LocalRay {
    /// A fresh ray.
    pub fn new(setup: crate::camera::RaySetup, slot: usize, pixel: usize) -> LocalRay {
        LocalRay {
            setup,
            state: crate::render::kernel::RayState::start(&setup),
            at: None,
            slot: slot as u32,
            pixel: pixel as u32,
        }
    }

    /// Marches through every held cell until the ray ends or needs a cell.
    pub fn advance(
        &mut self,
        cells: &mut CellManager,
        traversal: &Traversal,
        params: &crate::render::kernel::KernelParams<'_>,
        stats: &mut MarchStats,
    ) -> RayOutcome {
        loop {
            let (c, id) = match self.at {
                Some(at) => at,
                None => match traversal.next_cell(&mut self.state, &self.setup, params.dt, stats) {
                    Some(at) => at,
                    None => return RayOutcome::Finished,
                },
            };
            self.at = Some((c, id));
            let Some(cell) = cells.get(id) else {
                return RayOutcome::Needs(id);
            };
            if !crate::render::kernel::march(
                &mut self.state,
                &self.setup,
                c,
                &cell,
                traversal,
                params,
                stats,
            ) {
                return RayOutcome::Finished;
            }
            self.at = None;
        }
    }
}

/// Kernel parameters of one frame of a plan.
pub fn frame_params(
    plan: &JobPlan,
    frame: u32,
) -> (f32, Option<crate::render::kernel::FrameShading>) {
    let g = &plan.frames[frame as usize];
    let shade = plan
        .settings
        .shading
        .as_ref()
        .map(|s| crate::render::kernel::FrameShading::new(s, g, plan.spacing));
    (g.dt, shade)
}

/// Builds the kernel parameters from [`frame_params`].
pub fn kernel_params(
    plan: &JobPlan,
    dt: f32,
    shade: Option<crate::render::kernel::FrameShading>,
) -> crate::render::kernel::KernelParams<'_> {
    crate::render::kernel::KernelParams {
        lut: &plan.lut,
        dt,
        interp: plan.settings.interp,
        threshold: plan.settings.kernel_threshold(),
        shade,
    }
}

/// How a chunk of [`InOrderRays::advance`] ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InOrderEnd {
    /// Rays advanced; some of the frame's are left.
    Worked,
    /// The frame's last ray finished (or it had none left).
    FrameDone,
    /// The next ray waits for a cell and nothing was done.
    Blocked,
}

/// One frame's rays rendered one after another, waiting on the first
/// missing cell (CellFlow and the baselines). The cell a ray waits for is
/// pinned until the ray has used it, so other arrivals cannot push it out
/// first.
#[derive(Debug, Default)]
pub struct InOrderRays {
    /// The frame's rays.
    pub rays: Vec<LocalRay>,
    /// The next ray to advance.
    pub next: usize,
    /// The pinned cell the next ray waits for.
    pub waiting: Option<CellId>,
}

impl InOrderRays {
    /// Starts a frame.
    pub fn start(&mut self, rays: Vec<LocalRay>) {
        self.rays = rays;
        self.next = 0;
    }

    /// Unpins the cell waited for, if any.
    pub fn release(&mut self, cells: &mut CellManager) {
        if let Some(w) = self.waiting.take() {
            cells.unpin(w);
        }
    }

    /// Advances up to `rays_per_chunk` rays; finished pixels go to `sink`.
    /// `count_demand` counts requests for cells nobody had asked for yet
    /// (CellFlow's fetches outside its padding).
    #[allow(clippy::too_many_arguments)]
    pub fn advance(
        &mut self,
        ctx: &mut Ctx<'_>,
        sink: &mut TileSink,
        params: &crate::render::kernel::KernelParams<'_>,
        count_demand: bool,
        march: &mut MarchStats,
        out: &mut Vec<Action>,
    ) -> InOrderEnd {
        let bg = glam::Vec3::from(ctx.plan.settings.background);
        for _ in 0..ctx.plan.params.rays_per_chunk.max(1) {
            let Some(ray) = self.rays.get_mut(self.next) else {
                return InOrderEnd::FrameDone;
            };
            match ray.advance(ctx.cells, ctx.traversal, params, march) {
                RayOutcome::Finished => {
                    if let Some(w) = self.waiting.take() {
                        ctx.cells.unpin(w);
                    }
                    sink.finish(
                        ray.slot as usize,
                        ray.pixel as usize,
                        ray.state.pixel(bg),
                        out,
                    );
                    self.next += 1;
                }
                RayOutcome::Needs(cell) => {
                    if self.waiting != Some(cell) {
                        if let Some(w) = self.waiting.replace(cell) {
                            ctx.cells.unpin(w);
                        }
                        ctx.cells.pin(cell);
                        ctx.stats.postponed_rays += 1;
                        if count_demand && !ctx.cells.is_requested(cell) {
                            ctx.stats.demand_fetches += 1;
                        }
                    }
                    ctx.cells.request(cell, false, out);
                    if march.samples == 0 && march.segments == 0 {
                        return InOrderEnd::Blocked;
                    }
                    return InOrderEnd::Worked;
                }
            }
        }
        InOrderEnd::Worked
    }
}

/// Sets up the rays of one frame over some regions: returns the rays to
/// trace and finishes (into `sink`) the tiles no ray of which meets the
/// volume.
pub fn frame_rays(
    plan: &JobPlan,
    frame: u32,
    frame_i: usize,
    regions: &[u32],
    stripes: bool,
    order: Option<crate::tile::TileOrder>,
    sink: &mut TileSink,
) -> Vec<LocalRay> {
    let geometry = &plan.frames[frame as usize];
    let assignment = if stripes { &plan.stripes } else { &plan.tiles };
    let mut rays = Vec::new();
    for (ti, &t) in regions.iter().enumerate() {
        let rect = assignment.tiles[t as usize];
        let slot = sink.slot(frame_i, ti);
        let pixels: Vec<u32> = match order {
            None | Some(crate::tile::TileOrder::Scanline) => (0..rect.n_pixels() as u32).collect(),
            Some(o) => crate::tile::TileGrid::new(rect.w, rect.h, 1)
                .order(o)
                .into_iter()
                .map(|t| t.0)
                .collect(),
        };
        for p in pixels {
            let (x, y) = (rect.x + p % rect.w, rect.y + p / rect.w);
            if let Some(setup) = geometry.ray(x, y) {
                sink.expect(slot);
                rays.push(LocalRay::new(setup, slot, p as usize));
            }
        }
    }
    rays
}
