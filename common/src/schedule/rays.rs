//! The per-ray helpers every algorithm shares: rays owned whole by one
//! node ([`OwnedRay`]), a frame's rays rendered in order ([`InOrderRays`],
//! [`InOrderFrames`]), the tile buffers they finish into ([`TileSink`]), ray
//! tags, fetch-planning walks and a frame's kernel parameters.
//!
//! Invariant: every pixel is marched with `render::kernel::march` on the
//! same samples as the single-process renderer; these helpers only decide
//! when, never how.

use crate::cell::CellId;
use crate::render::kernel::{MarchStats, Traversal};
use crate::render::shading::FrameShading;
use crate::schedule::cells::CellManager;
use crate::schedule::phase::{Ctx, PhasePoll, RAY_UNITS, Work};
use crate::schedule::plan::JobPlan;
use crate::schedule::protocol::Action;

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

    /// Emits the tile of `slot` if no ray is expected for it any more and it
    /// has not been emitted (all its rays finished, or it had none).
    pub fn flush_slot(&mut self, slot: usize, out: &mut Vec<Action>) {
        if self.remaining[slot] == 0 && !self.buffers[slot].is_empty() {
            self.emit(slot, out);
        }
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
pub struct OwnedRay {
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

/// What advancing an owned ray led to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RayOutcome {
    /// The ray is finished.
    Finished,
    /// The ray waits for this cell.
    Needs(CellId),
}

impl OwnedRay {
    /// A fresh ray.
    pub fn new(setup: crate::camera::RaySetup, slot: usize, pixel: usize) -> OwnedRay {
        OwnedRay {
            setup,
            state: crate::render::kernel::RayState::start(&setup),
            at: None,
            slot: slot as u32,
            pixel: pixel as u32,
        }
    }

    /// Marches through every cell `cells` holds until the ray ends or
    /// needs one it does not hold. Every cell looked up, held or not, is
    /// pushed to `looked`, in order, so that the cache's recency can be
    /// replayed ([`advance_batch`]).
    pub fn advance(
        &mut self,
        cells: &CellManager,
        traversal: &Traversal,
        params: &crate::render::kernel::KernelParams<'_>,
        stats: &mut MarchStats,
        looked: &mut Vec<CellId>,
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
            looked.push(id);
            let Some(cell) = cells.peek(id) else {
                return RayOutcome::Needs(id);
            };
            if !crate::render::kernel::march(
                &mut self.state,
                &self.setup,
                c,
                cell,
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

/// How many rays the next batch of a poll takes: one a lane at first, then
/// about as many as the budget left pays for at what the rays before cost
/// ([`RayCost`]), from one to `rays_per_chunk` a lane. So a poll overshoots
/// its budget by about one ray a lane, and a batch gives every lane work.
/// Counters decide it, never the clock or the thread count, so the
/// simulator's runs stay deterministic.
pub fn batch_len(ctx: &Ctx<'_>, left: u64, cost: &RayCost) -> usize {
    let lanes = u64::from(ctx.lanes.max(1));
    let most = u64::from(ctx.plan.params.rays_per_chunk.max(1)) * lanes;
    match cost.units() {
        Some(per_ray) => (left / per_ray.max(1)).clamp(lanes, most.max(lanes)) as usize,
        None => lanes as usize,
    }
}

/// The work units a ray of a batch cost, on average, so far.
#[derive(Clone, Copy, Debug, Default)]
pub struct RayCost {
    units: u64,
    rays: u64,
}

impl RayCost {
    /// Units a ray cost, on average; `None` before any ray has run.
    pub fn units(&self) -> Option<u64> {
        (self.rays > 0).then(|| self.units / self.rays)
    }

    /// Counts a batch of `rays` rays that marched `march`.
    pub fn add(&mut self, rays: usize, march: &MarchStats) {
        self.units += march.samples + march.segments;
        self.rays += rays as u64;
    }
}

/// Advances a batch of rays on rayon, each through every cell the node
/// holds until it ends or needs a missing one, and returns their outcomes in
/// batch order; their work is added to `cost` and `march`. Nothing changes
/// the cells while the batch runs; afterwards the cells the rays looked up
/// are marked recently used as advancing the rays one after another would
/// have left the cache ([`touch_in_order`]). Each ray's samples are its own,
/// so the pixels do not depend on the batch or the thread count.
///
/// The rays run in contiguous chunks, a few per thread, each with one list
/// of looked-up cells and one set of counters (a list per ray was an
/// allocation per ray); the chunks are joined in batch order, so the
/// outcomes, counters and recency are those of one ray after another.
pub fn advance_batch(
    cells: &mut CellManager,
    traversal: &Traversal,
    params: &crate::render::kernel::KernelParams<'_>,
    batch: &mut [OwnedRay],
    cost: &mut RayCost,
    march: &mut MarchStats,
) -> Vec<RayOutcome> {
    use rayon::prelude::*;
    let held: &CellManager = cells;
    let run = |rays: &mut [OwnedRay]| {
        let mut stats = MarchStats::default();
        let mut looked = Vec::new();
        let outcomes: Vec<RayOutcome> = rays
            .iter_mut()
            .map(|ray| ray.advance(held, traversal, params, &mut stats, &mut looked))
            .collect();
        (outcomes, stats, looked)
    };
    let threads = rayon::current_num_threads().max(1);
    let chunks: Vec<(Vec<RayOutcome>, MarchStats, Vec<CellId>)> = if threads == 1 {
        // One render thread: march here rather than hand the batch to it
        // and wait (each hand-over wakes a sleeping thread twice).
        vec![run(batch)]
    } else {
        let chunk = batch.len().div_ceil(4 * threads).max(1);
        batch.par_chunks_mut(chunk).map(run).collect()
    };
    let mut outcomes = Vec::with_capacity(batch.len());
    let mut looked = Vec::new();
    let mut stats = MarchStats::default();
    for (o, s, l) in chunks {
        outcomes.extend(o);
        stats.add(&s);
        looked.extend(l);
    }
    cost.add(batch.len(), &stats);
    march.add(&stats);
    touch_in_order(cells, &looked);
    outcomes
}

/// Marks `looked` recently used in order, as touching each in turn would:
/// a cache's recency order after a sequence of touches is the order of
/// each cell's last touch, so only last touches are replayed (one lookup
/// per entry instead of an update of the recency list per entry).
fn touch_in_order(cells: &mut CellManager, looked: &[CellId]) {
    let mut seen: crate::render::cache::IdMap<CellId, ()> = Default::default();
    let mut last: Vec<CellId> = looked
        .iter()
        .rev()
        .filter(|id| seen.insert(**id, ()).is_none())
        .copied()
        .collect();
    last.reverse();
    for id in last {
        cells.touch(id);
    }
}

/// Kernel parameters of one frame of a plan.
pub fn frame_params(
    plan: &JobPlan,
    frame: u32,
) -> (f32, Option<crate::render::shading::FrameShading>) {
    let g = &plan.frames[frame as usize];
    let shade = plan
        .settings
        .shading
        .as_ref()
        .map(|s| crate::render::shading::FrameShading::new(s, g, plan.spacing));
    (g.dt, shade)
}

/// Builds the kernel parameters from [`frame_params`].
pub fn kernel_params(
    plan: &JobPlan,
    dt: f32,
    shade: Option<crate::render::shading::FrameShading>,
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

/// One frame's rays rendered in order, waiting on the first missing cell
/// (CellFlow and the baselines). They advance in batches on rayon
/// ([`advance_batch`]); a ray later in a batch may finish before an earlier
/// one that waits, and is then skipped. The cell the first unfinished ray
/// waits for is pinned until that ray has used it, so other arrivals cannot
/// push it out first.
#[derive(Debug, Default)]
pub struct InOrderRays {
    /// The frame's rays.
    pub rays: Vec<OwnedRay>,
    /// The first unfinished ray.
    pub next: usize,
    /// The pinned cell the next ray waits for.
    pub waiting: Option<CellId>,
    /// Which rays have finished (those before `next` all have).
    done: Vec<bool>,
    /// What a ray of the frame cost so far.
    cost: RayCost,
}

impl InOrderRays {
    /// Starts a frame.
    pub fn start(&mut self, rays: Vec<OwnedRay>) {
        self.rays = rays;
        self.next = 0;
        self.done.clear();
        self.cost = RayCost::default();
    }

    /// Unpins the cell waited for, if any.
    pub fn release(&mut self, cells: &mut CellManager) {
        if let Some(w) = self.waiting.take() {
            cells.unpin(w);
        }
    }

    /// Advances batches of rays ([`batch_len`]) until the poll budget is
    /// spent or the first unfinished ray waits for a cell; finished pixels
    /// go to `sink`. `count_demand` counts requests for cells nobody had
    /// asked for yet (CellFlow's fetches outside its padding).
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
        let budget = ctx.budget.max(1);
        self.done.resize(self.rays.len(), false);
        while march.samples + march.segments < budget {
            while self.next < self.rays.len() && self.done[self.next] {
                self.next += 1;
            }
            if self.next >= self.rays.len() {
                return InOrderEnd::FrameDone;
            }
            let used = march.samples + march.segments;
            let n = batch_len(ctx, budget - used, &self.cost);
            let picked: Vec<usize> = (self.next..self.rays.len())
                .filter(|&i| !self.done[i])
                .take(n)
                .collect();
            let mut batch: Vec<OwnedRay> = picked.iter().map(|&i| self.rays[i]).collect();
            let outcomes = advance_batch(
                ctx.cells,
                ctx.traversal,
                params,
                &mut batch,
                &mut self.cost,
                march,
            );
            // The batch holds the first unfinished rays, so the first of
            // them that waits is the first unfinished ray of the frame.
            let mut blocked = None;
            for ((&i, ray), outcome) in picked.iter().zip(batch).zip(outcomes) {
                self.rays[i] = ray;
                match outcome {
                    RayOutcome::Finished => {
                        self.done[i] = true;
                        sink.finish(
                            ray.slot as usize,
                            ray.pixel as usize,
                            ray.state.pixel(bg),
                            out,
                        );
                    }
                    RayOutcome::Needs(cell) => {
                        blocked.get_or_insert(cell);
                    }
                }
            }
            let Some(cell) = blocked else {
                // Every ray of the batch is done, the one that waited too.
                if let Some(w) = self.waiting.take() {
                    ctx.cells.unpin(w);
                }
                continue;
            };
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
        InOrderEnd::Worked
    }
}

/// Sets up the rays of a batch of one frame's regions and returns them,
/// `first` being the
/// index of `regions[0]` among the sink's regions, (`frame`, `frame_i`) the
/// frame and its index in the phase and (`stripes`, `order`) the regions'
/// kind and pixel order; each region no ray of which meets the volume is
/// emitted at once (all background).
pub fn frame_rays_from(
    plan: &JobPlan,
    (frame, frame_i): (u32, usize),
    first: usize,
    regions: &[u32],
    (stripes, order): (bool, Option<crate::tile::TileOrder>),
    sink: &mut TileSink,
    out: &mut Vec<Action>,
) -> Vec<OwnedRay> {
    use rayon::prelude::*;
    let geometry = &plan.frames[frame as usize];
    let assignment = if stripes { &plan.stripes } else { &plan.tiles };
    // Each region's rays are set up on rayon (a ray's set-up is its own, so
    // this changes no bit); the sink learns of them in region order.
    let per_region: Vec<Vec<(u32, crate::camera::RaySetup)>> = regions
        .par_iter()
        .map(|&t| {
            let rect = assignment.tiles[t as usize];
            let ray = |p: u32| {
                let (x, y) = (rect.x + p % rect.w, rect.y + p / rect.w);
                geometry.ray(x, y).map(|setup| (p, setup))
            };
            match order {
                None | Some(crate::tile::TileOrder::Scanline) => {
                    (0..rect.n_pixels() as u32).filter_map(ray).collect()
                }
                Some(o) => crate::tile::TileGrid::new(rect.w, rect.h, 1)
                    .order(o)
                    .into_iter()
                    .filter_map(|t| ray(t.0))
                    .collect(),
            }
        })
        .collect();
    let mut rays = Vec::with_capacity(per_region.iter().map(Vec::len).sum());
    for (ti, setups) in per_region.into_iter().enumerate() {
        let slot = sink.slot(frame_i, first + ti);
        for (p, setup) in setups {
            sink.expect(slot);
            rays.push(OwnedRay::new(setup, slot, p as usize));
        }
        sink.flush_slot(slot, out);
    }
    rays
}

/// Rays set up ahead of the next one to render: a frame's regions are set
/// up in bounded batches while fewer rays than this wait their turn.
const SET_UP_AHEAD: usize = 4096;

/// A phase's frames over some regions, rendered one after another with
/// [`InOrderRays`] (CellFlow and the baselines): the shared tail of their
/// polls.
#[derive(Debug)]
pub struct InOrderFrames {
    frames: Vec<u32>,
    frame_i: usize,
    regions: Vec<u32>,
    stripes: bool,
    order: Option<crate::tile::TileOrder>,
    sink: TileSink,
    rays: InOrderRays,
    frame: Option<(f32, Option<FrameShading>)>,
    /// The next of the frame's regions whose rays to set up.
    setup_region: usize,
}

impl InOrderFrames {
    /// The frames of a phase over `regions` (stripes or tiles), pixels of a
    /// region in `order` (scan-line when `None`).
    pub fn new(
        frames: Vec<u32>,
        regions: Vec<u32>,
        stripes: bool,
        order: Option<crate::tile::TileOrder>,
        plan: &JobPlan,
    ) -> InOrderFrames {
        InOrderFrames {
            sink: TileSink::new(
                frames.clone(),
                regions.clone(),
                stripes,
                plan,
                background(plan),
            ),
            frames,
            frame_i: 0,
            regions,
            stripes,
            order,
            rays: InOrderRays::default(),
            frame: None,
            setup_region: 0,
        }
    }

    /// The frames, in order.
    pub fn frames(&self) -> &[u32] {
        &self.frames
    }

    /// The index (in the phase) of the frame being rendered.
    pub fn frame_index(&self) -> usize {
        self.frame_i
    }

    /// Whether the first frame's rays are set up.
    pub fn started(&self) -> bool {
        self.frame.is_some() || self.frame_i > 0 || !self.rays.rays.is_empty()
    }

    /// Sets up the next frame's rays, or advances up to `rays_per_chunk`
    /// rays, or waits for a missing cell; `Finished` once every frame is
    /// done. `count_demand` as in [`InOrderRays::advance`].
    pub fn poll(
        &mut self,
        ctx: &mut Ctx<'_>,
        count_demand: bool,
        out: &mut Vec<Action>,
    ) -> PhasePoll {
        let plan = ctx.plan;
        if self.frame.is_none() {
            if self.frame_i >= self.frames.len() {
                return PhasePoll::Finished;
            }
            self.frame = Some(frame_params(plan, self.frames[self.frame_i]));
            self.rays.start(Vec::new());
            self.setup_region = 0;
        }
        let (dt, shade) = self.frame.expect("invariant: a frame is running");
        let ahead = self.rays.rays.len() - self.rays.next;
        if self.setup_region < self.regions.len() && ahead < SET_UP_AHEAD {
            // Set up the rays of a bounded batch of regions; they render in
            // order after the ones set up before.
            let budget = ctx.budget.max(1);
            let regions_of = if self.stripes {
                &plan.stripes
            } else {
                &plan.tiles
            };
            let first = self.setup_region;
            let mut est = 0u64;
            while self.setup_region < self.regions.len()
                && (self.setup_region == first || est < budget)
            {
                let t = self.regions[self.setup_region];
                est += RAY_UNITS * regions_of.tiles[t as usize].n_pixels() as u64;
                self.setup_region += 1;
            }
            let mut rays = frame_rays_from(
                plan,
                (self.frames[self.frame_i], self.frame_i),
                first,
                &self.regions[first..self.setup_region],
                (self.stripes, self.order),
                &mut self.sink,
                out,
            );
            let n = rays.len() as u64;
            self.rays.rays.append(&mut rays);
            return PhasePoll::Worked(Work {
                rays: n,
                ..Work::default()
            });
        }
        let params = kernel_params(plan, dt, shade);
        let mut march = MarchStats::default();
        match self
            .rays
            .advance(ctx, &mut self.sink, &params, count_demand, &mut march, out)
        {
            InOrderEnd::Blocked => return PhasePoll::Blocked,
            InOrderEnd::FrameDone if self.setup_region < self.regions.len() => {}
            InOrderEnd::FrameDone => {
                self.frame = None;
                self.frame_i += 1;
            }
            InOrderEnd::Worked => {}
        }
        PhasePoll::Worked(Work {
            march,
            ..Work::default()
        })
    }

    /// Unpins the cell the next ray waits for, if any.
    pub fn release(&mut self, cells: &mut CellManager) {
        self.rays.release(cells);
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::cell::{CellData, CellGrid};
    use crate::render::sample::PreparedCell;
    use crate::schedule::plan::{Homes, NodeId};
    use crate::volume::VoxelData;

    /// A node holding cells 0..8 of a 2x2x2 grid, loaded in id order.
    fn holding_eight() -> CellManager {
        let grid = CellGrid::new(glam::UVec3::splat(8), 4).unwrap();
        let mut m = CellManager::new(NodeId(0), Homes::new(&[NodeId(0)], 7), 1 << 30, 1000);
        m.set_grid(grid);
        let mut out = Vec::new();
        for id in grid.ids() {
            let voxels = VoxelData::U8(vec![id.0 as u8; grid.block_voxels()]);
            let data = CellData::from_block(id, grid.coords(id), grid.cell_size(), voxels);
            m.home_loaded(Arc::new(PreparedCell::new(&data, None)), &mut out);
        }
        m
    }

    #[test]
    fn replaying_last_touches_leaves_the_recency_of_every_touch() {
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        for round in 0..200 {
            let len = round % 40;
            // Cells 0..10: 8 and 9 are not held, as a ray's look-ups may be.
            let looked: Vec<CellId> = (0..len)
                .map(|_| {
                    rng = rng
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(1_442_695_040_888_963_407);
                    CellId(((rng >> 33) % 10) as u32)
                })
                .collect();
            let mut one_by_one = holding_eight();
            let mut replayed = holding_eight();
            assert_eq!(one_by_one.recency().len(), 8);
            for id in &looked {
                one_by_one.touch(*id);
            }
            touch_in_order(&mut replayed, &looked);
            assert_eq!(one_by_one.recency(), replayed.recency(), "{looked:?}");
        }
    }
}
