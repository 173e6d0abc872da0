//! RayFront (§5.2, Fig. 5.4) on one node for one phase, and its
//! out-of-core form (ch. 6) when the node is alone and its cells come from
//! the bricked store.
//!
//! All rays of all frames of the phase over the node's tiles form one ray
//! front, kept as one [`RayQueues`] per (frame, tile) slot (a *ray group*)
//! so that a cell's activation can be cut into bounded chunks: a poll
//! advances a batch of the groups waiting at the active cell (on rayon),
//! within the poll's work budget, and the node handles its messages between
//! polls. The FTBL is the list of non-empty cells those rays can enter, in
//! front-to-back order, found by walking the rays (on rayon, in bounded
//! chunks). Planning (queueing the rays, walking the FTBL) is itself done in
//! bounded chunks, and the node plans phase p+1 while phase p runs
//! (double-buffered): once phase p has requested its last cell, the first
//! missing cells of phase p+1's FTBL are requested too, as far as the
//! budget has room, so the next phase starts with its cells on their way.
//!
//! Cells are requested in FTBL order while fewer than `W + 1` requested
//! cells are still missing (the prefetch window the seed lacked, §7.1,
//! counted in missing cells so that cells already held do not shorten the
//! look-ahead), and activated one at a time: every waiting ray of every
//! frame advances through the active cell, which then stays cached only
//! while the budget has room for it (least recently used first out).
//!
//! Invariants:
//! - thrashless: each FTBL cell is requested at most once per phase, so the
//!   cells fetched equal the distinct non-home cells the rays can enter that
//!   are not already held (exactly, without early termination) at any cache
//!   of `W + 1` cells or more; a cell requested ahead for the next phase is
//!   counted in the next phase's fetches and needs;
//! - at most `W + 1` requested cells are awaited at a time per phase, and
//!   the phases pin at most the budget's worth of cells, so memory stays
//!   bounded by the cache budget (the window shrinks to fit a budget below
//!   `W + 1` cells);
//! - activation order is the front's order, a valid front-to-back order for
//!   every frame of the phase (see `render::front`), and every group waiting
//!   at a cell advances through it before the next cell is activated; the
//!   groups share no ray, so how a cell's groups are batched (and on how
//!   many threads) never changes a sample.

use std::cmp::Reverse;
use std::collections::{BTreeSet, BinaryHeap};

use rayon::prelude::*;

use crate::cell::CellId;
use crate::render::front::{FtbOrder, RayQueues};
use crate::render::kernel::{KernelParams, MarchStats};
use crate::render::shading::FrameShading;
use crate::schedule::phase::{RAY_UNITS, WALK_UNITS};
use crate::schedule::{
    Action, Ctx, Phase, PhasePoll, TileSink, Work, background, tag, untag, walk_cells,
};

/// A group's rays waiting at the active cell are themselves split on rayon
/// from this many: a poll activates one cell for a few groups (as many as
/// its budget pays for), too few to keep every thread busy when their
/// costs differ (profiled: a 1-worker job left 15-20% of two cores idle).
const SPLIT_GROUP: usize = 64;

/// The RayFront state of one phase on one node.
#[derive(Debug)]
pub struct RayFrontPhase {
    frames: Vec<u32>,
    tiles: Vec<u32>,
    order: FtbOrder,
    sink: TileSink,
    /// The ray groups (one per (frame, tile) slot with rays).
    groups: Vec<RayQueues>,
    /// Frame index (in the phase) of each group's rays.
    group_frame: Vec<u32>,
    /// Rays of each group.
    group_rays: Vec<u32>,
    /// Groups by the cell they wait at next: (rank, cell, group).
    ready: BinaryHeap<Reverse<(u64, CellId, u32)>>,
    shading: Vec<Option<FrameShading>>,
    dt: f32,
    /// Planning: the next (frame, tile) slot to queue, the next group to
    /// walk, the cells seen by the walk, and whether the FTBL is built.
    setup_next: usize,
    walk_next: usize,
    seen: Vec<bool>,
    planned: bool,
    ftbl: Vec<CellId>,
    /// Whether the phase has begun (kept cells pinned, window sized).
    begun: bool,
    /// Index in the FTBL of the next cell to request.
    fetch_pos: usize,
    /// Index in the FTBL of the next cell to activate.
    act_pos: usize,
    pinned: BTreeSet<CellId>,
    /// Requested cells not yet held (the window's count).
    awaited: BTreeSet<CellId>,
    /// Cells requested for this phase before it began.
    prefetched: BTreeSet<CellId>,
    window: usize,
    /// Cells the budget holds.
    fits: usize,
    /// Non-home cells this phase asked for.
    fetched: u64,
}

impl RayFrontPhase {
    /// A phase to plan: nothing is computed yet; [`RayFrontPhase::plan_step`]
    /// (or the first polls) queue its rays and build its FTBL in bounded
    /// chunks.
    pub fn new(phase: &Phase, ctx: &mut Ctx<'_>) -> RayFrontPhase {
        let plan = ctx.plan;
        let frames = phase.frames.clone();
        let tiles = plan.tiles.tiles_of(ctx.me);
        let order = phase
            .order
            .unwrap_or_else(|| FtbOrder::for_frame(&plan.frames[frames[0] as usize], &plan.grid));
        let sink = TileSink::new(frames.clone(), tiles.clone(), false, plan, background(plan));
        let dt = plan.frames.first().map_or(1.0, |g| g.dt);
        let shading = frames
            .iter()
            .map(|&f| {
                plan.settings
                    .shading
                    .as_ref()
                    .map(|s| FrameShading::new(s, &plan.frames[f as usize], plan.spacing))
            })
            .collect();
        RayFrontPhase {
            frames,
            tiles,
            order,
            sink,
            groups: Vec::new(),
            group_frame: Vec::new(),
            group_rays: Vec::new(),
            ready: BinaryHeap::new(),
            shading,
            dt,
            setup_next: 0,
            walk_next: 0,
            seen: vec![false; plan.grid.n_cells() as usize],
            planned: false,
            ftbl: Vec::new(),
            begun: false,
            fetch_pos: 0,
            act_pos: 0,
            pinned: BTreeSet::new(),
            awaited: BTreeSet::new(),
            prefetched: BTreeSet::new(),
            window: 0,
            fits: 1,
            fetched: 0,
        }
    }

    /// The FTBL of this phase (empty until planned).
    pub fn ftbl(&self) -> &[CellId] {
        &self.ftbl
    }

    /// Whether the rays are queued and the FTBL is built.
    pub fn is_planned(&self) -> bool {
        self.planned
    }

    /// Non-home cells this phase asked for (ahead of it included).
    pub fn fetched(&self) -> u64 {
        self.fetched
    }

    /// Whether `id` was requested ahead of this phase.
    pub fn was_prefetched(&self, id: CellId) -> bool {
        self.prefetched.contains(&id)
    }

    /// Cells this phase holds pinned.
    pub fn pinned_count(&self) -> usize {
        self.pinned.len()
    }

    /// Whether every FTBL cell has been requested (the phase will pin no
    /// more cells).
    pub fn all_requested(&self) -> bool {
        self.begun && self.fetch_pos >= self.ftbl.len()
    }

    /// The FTBL cells this phase has yet to activate.
    pub fn remaining(&self) -> &[CellId] {
        &self.ftbl[self.act_pos.min(self.ftbl.len())..]
    }

    /// One bounded chunk of planning: queue the rays of some slots, or walk
    /// some groups for the FTBL, or build the FTBL. Rays that meet no
    /// non-empty cell finish at once (their tiles may be emitted).
    pub fn plan_step(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> Work {
        let plan = ctx.plan;
        let n_slots = self.frames.len() * self.tiles.len();
        let budget = ctx.budget.max(1);
        if self.setup_next < n_slots {
            // A batch of slots, sized by its ray count.
            let mut batch = Vec::new();
            let mut est = 0u64;
            while self.setup_next < n_slots && (batch.is_empty() || est < budget) {
                let slot = self.setup_next;
                let t = self.tiles[slot % self.tiles.len()];
                est += RAY_UNITS * plan.tiles.tiles[t as usize].n_pixels() as u64;
                batch.push(slot);
                self.setup_next += 1;
            }
            let order = self.order;
            let (frames, tiles, dt, traversal) =
                (&self.frames, &self.tiles, self.dt, ctx.traversal);
            type Queued = (usize, RayQueues, Vec<usize>, u32, MarchStats);
            let made: Vec<Queued> = batch
                .par_iter()
                .map(|&slot| {
                    let (fi, ti) = (slot / tiles.len(), slot % tiles.len());
                    let geometry = &plan.frames[frames[fi] as usize];
                    let mut queues = RayQueues::new();
                    let mut march = MarchStats::default();
                    let mut done_now = Vec::new();
                    let mut rays = 0u32;
                    for (pi, (x, y)) in plan.tiles.tiles[tiles[ti] as usize].pixels().enumerate() {
                        if let Some(setup) = geometry.ray(x, y) {
                            rays += 1;
                            if !queues.add(setup, tag(slot, pi), &order, traversal, dt, &mut march)
                            {
                                done_now.push(pi);
                            }
                        }
                    }
                    (slot, queues, done_now, rays, march)
                })
                .collect();
            let mut work = Work::default();
            let bg = background(plan);
            for (slot, queues, done_now, rays, march) in made {
                work.march.add(&march);
                work.rays += u64::from(rays);
                for _ in 0..rays {
                    self.sink.expect(slot);
                }
                for pi in done_now {
                    self.sink.finish(slot, pi, bg, out);
                }
                self.sink.flush_slot(slot, out);
                if let Some(id) = queues.peek() {
                    let g = self.groups.len() as u32;
                    let rank = self.order.rank(plan.grid.coords(id), &plan.grid);
                    self.ready.push(Reverse((rank, id, g)));
                    self.group_frame.push((slot / self.tiles.len()) as u32);
                    self.group_rays.push(rays);
                    self.groups.push(queues);
                }
            }
            return work;
        }
        if self.walk_next < self.groups.len() {
            // The FTBL: every non-empty cell a queued ray can enter. The
            // walk runs on rayon; the result is a set, so it does not
            // depend on how the groups were split.
            let first = self.walk_next;
            let mut est = 0u64;
            while self.walk_next < self.groups.len() && (self.walk_next == first || est < budget) {
                est += WALK_UNITS * 8 * u64::from(self.group_rays[self.walk_next]);
                self.walk_next += 1;
            }
            let (traversal, dt) = (ctx.traversal, self.dt);
            let (cells, walked) = self.groups[first..self.walk_next]
                .par_iter()
                .map(|g| {
                    let mut cells = Vec::new();
                    let mut walked = 0;
                    for ray in g.rays() {
                        walked += walk_cells(&ray.setup, traversal, dt, |id, _| cells.push(id));
                    }
                    cells.sort_unstable();
                    cells.dedup();
                    (cells, walked)
                })
                .reduce(
                    || (Vec::new(), 0),
                    |(mut a, wa), (b, wb)| {
                        a.extend(b);
                        (a, wa + wb)
                    },
                );
            for id in cells {
                self.seen[id.0 as usize] = true;
            }
            return Work {
                walked,
                ..Work::default()
            };
        }
        let grid = &plan.grid;
        let mut cells: Vec<(u64, CellId)> = grid
            .ids()
            .filter(|id| self.seen[id.0 as usize])
            .map(|id| (self.order.rank(grid.coords(id), grid), id))
            .collect();
        cells.sort_unstable();
        self.ftbl = cells.into_iter().map(|(_, id)| id).collect();
        self.seen = Vec::new();
        self.planned = true;
        Work {
            walked: self.ftbl.len() as u64,
            ..Work::default()
        }
    }

    /// Requests, ahead of the phase, the first cells of its FTBL that are
    /// neither held nor asked for and that `busy` does not name (cells the
    /// running phase still needs), at most `W + 1` and at most `room`; each
    /// is pinned until used. Returns how many were requested.
    pub fn prefetch(
        &mut self,
        ctx: &mut Ctx<'_>,
        room: usize,
        busy: impl Fn(CellId) -> bool,
        out: &mut Vec<Action>,
    ) -> usize {
        let limit = room.min(window_of(ctx) + 1);
        let mut n = 0;
        for &id in &self.ftbl {
            if n >= limit {
                break;
            }
            if ctx.cells.has(id) || ctx.cells.is_requested(id) || busy(id) {
                continue;
            }
            if ctx.cells.home(id) != ctx.me {
                self.fetched += 1;
            }
            ctx.cells.pin(id);
            self.prefetched.insert(id);
            ctx.cells.request(id, false, out);
            n += 1;
        }
        n
    }

    /// Starts the phase: cells still cached from earlier phases are kept,
    /// pinned until their turn, as far as the budget leaves room beside the
    /// window; the others are dropped now. So the phase fetches exactly the
    /// FTBL cells it does not keep, each once.
    fn begin(&mut self, ctx: &mut Ctx<'_>) {
        self.begun = true;
        let per_cell = ctx.cells.cell_bytes().max(1);
        self.fits = (ctx.cells.budget() / per_cell).max(1) as usize;
        self.window = window_of(ctx);
        self.pinned = self.prefetched.clone();
        let room = self.fits.saturating_sub(self.window + 1);
        let mut kept = BTreeSet::new();
        for &id in &self.ftbl {
            if !ctx.cells.has(id) || self.prefetched.contains(&id) {
                continue;
            }
            if kept.len() < room || ctx.cells.is_tracked(id) {
                ctx.cells.pin(id);
                self.pinned.insert(id);
                kept.insert(id);
            } else {
                ctx.cells.drop_cell(id);
            }
        }
        for &id in &self.prefetched {
            if !ctx.cells.has(id) {
                self.awaited.insert(id);
            }
        }
        let needed = self
            .ftbl
            .iter()
            .filter(|id| ctx.cells.home(**id) != ctx.me && !kept.contains(*id))
            .count() as u64;
        ctx.stats.needed_per_phase.push(needed);
        ctx.stats
            .ftbl_per_phase
            .push(self.ftbl.iter().filter(|id| !kept.contains(*id)).count() as u64);
    }

    /// Plans (bounded chunks) until planned, then advances the front by one
    /// bounded batch of ray groups through the active cell.
    pub fn poll(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> PhasePoll {
        if !self.planned {
            return PhasePoll::Worked(self.plan_step(ctx, out));
        }
        if !self.begun {
            self.begin(ctx);
        }
        self.top_up(ctx, out);
        let Some(&Reverse((_, next, _))) = self.ready.peek() else {
            for id in std::mem::take(&mut self.pinned) {
                ctx.cells.unpin(id);
            }
            return PhasePoll::Finished;
        };
        // Cells the front passed over (all their rays ended early) are dropped.
        let mut skipped_any = false;
        while self.act_pos < self.ftbl.len() && self.ftbl[self.act_pos] != next {
            let skipped = self.ftbl[self.act_pos];
            self.release(skipped, ctx);
            self.act_pos += 1;
            skipped_any = true;
        }
        if skipped_any {
            // The window moves with the front: the next cell is requested
            // now if it had not been yet.
            self.fetch_pos = self.fetch_pos.max(self.act_pos);
            self.top_up(ctx, out);
        }
        let Some(cell) = ctx.cells.get(next) else {
            return PhasePoll::Blocked;
        };
        // A batch of the groups waiting at this cell, within the budget
        // (estimated from their ray counts, so the batch is the same on any
        // thread count).
        // A ray crosses a cell in at most its diagonal over the step in
        // samples, plus one segment: so a batch stays within the budget
        // but for its last group.
        let step = ctx.plan.settings.step_voxels.max(0.01);
        let diagonal = 3f32.sqrt() * ctx.plan.grid.cell_size() as f32;
        let per_ray = (diagonal / step).ceil() as u64 + 1;
        let budget = ctx.budget.max(1);
        let mut batch: Vec<u32> = Vec::new();
        let mut est = 0u64;
        while let Some(&Reverse((_, c, g))) = self.ready.peek() {
            if c != next || (!batch.is_empty() && est >= budget) {
                break;
            }
            self.ready.pop();
            // The rays of the group that wait at this cell.
            est += per_ray * self.groups[g as usize].waiting_at(next).max(1) as u64;
            batch.push(g);
        }
        let plan = ctx.plan;
        let params: Vec<KernelParams<'_>> = self
            .shading
            .iter()
            .map(|shade| KernelParams {
                lut: &plan.lut,
                dt: self.dt,
                interp: plan.settings.interp,
                threshold: plan.settings.kernel_threshold(),
                shade: *shade,
            })
            .collect();
        let mut taken: Vec<(u32, RayQueues)> = batch
            .iter()
            .map(|&g| (g, std::mem::take(&mut self.groups[g as usize])))
            .collect();
        let (order, traversal, group_frame) = (&self.order, ctx.traversal, &self.group_frame);
        // A one-thread pool (a one-thread worker): march here, as handing
        // each group to it and waiting costs two wake-ups a group and buys
        // nothing. Which path runs changes no bit and no counter.
        let one_lane = rayon::current_num_threads() <= 1;
        let split = if one_lane { usize::MAX } else { SPLIT_GROUP };
        let advance = |(g, queues): &mut (u32, RayQueues)| {
            let fi = group_frame[*g as usize] as usize;
            let mut march = MarchStats::default();
            let mut finished = Vec::new();
            queues.activate(
                &cell,
                order,
                traversal,
                &params,
                |_| fi,
                &mut march,
                &mut finished,
                split,
            );
            (march, finished)
        };
        let results: Vec<(MarchStats, Vec<u32>)> = if one_lane {
            taken.iter_mut().map(advance).collect()
        } else {
            taken.par_iter_mut().map(advance).collect()
        };
        let mut march = MarchStats::default();
        let bg = glam::Vec3::from(plan.settings.background);
        for ((g, queues), (m, finished)) in taken.into_iter().zip(results) {
            march.add(&m);
            for r in finished {
                let ray = &queues.rays()[r as usize];
                let (slot, pixel) = untag(ray.tag);
                self.sink.finish(slot, pixel, ray.state.pixel(bg), out);
            }
            if let Some(id) = queues.peek() {
                let rank = self.order.rank(plan.grid.coords(id), &plan.grid);
                self.ready.push(Reverse((rank, id, g)));
            }
            self.groups[g as usize] = queues;
        }
        let cell_done = self
            .ready
            .peek()
            .is_none_or(|Reverse((_, c, _))| *c != next);
        if cell_done {
            ctx.stats.ray_list_passes += 1;
            self.release(next, ctx);
            self.act_pos += 1;
            self.top_up(ctx, out);
        }
        PhasePoll::Worked(Work {
            march,
            ..Work::default()
        })
    }

    /// Done with a cell for this phase: it stays cached, least recently
    /// used, while the budget has room (a later phase may need it).
    fn release(&mut self, id: CellId, ctx: &mut Ctx<'_>) {
        self.awaited.remove(&id);
        if self.pinned.remove(&id) {
            ctx.cells.unpin(id);
        }
        let mut out = Vec::new();
        ctx.cells.make_room(&mut out);
        debug_assert!(out.is_empty(), "untracked eviction sends nothing");
    }

    /// Requests cells while fewer than `W + 1` requested cells are missing
    /// and the budget has room for one more pinned cell; each is pinned so
    /// it stays until used.
    fn top_up(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) {
        self.awaited.retain(|id| !ctx.cells.has(*id));
        while self.fetch_pos < self.ftbl.len()
            && self.awaited.len() < self.window + 1
            && (self.pinned.len() < self.fits || self.fetch_pos == self.act_pos)
        {
            let id = self.ftbl[self.fetch_pos];
            if self.pinned.insert(id) {
                ctx.cells.pin(id);
            }
            if !ctx.cells.has(id) {
                self.awaited.insert(id);
                if !ctx.cells.is_requested(id) && ctx.cells.home(id) != ctx.me {
                    self.fetched += 1;
                }
            }
            ctx.cells.request(id, false, out);
            self.fetch_pos += 1;
        }
    }
}

/// The prefetch window for this node's budget: `W`, shrunk so that `W + 1`
/// cells fit.
fn window_of(ctx: &Ctx<'_>) -> usize {
    let per_cell = ctx.cells.cell_bytes().max(1);
    let fits = (ctx.cells.budget() / per_cell).max(1) as usize;
    (ctx.plan.params.prefetch_window as usize).min(fits - 1)
}
