//! RayFront (§5.2, Fig. 5.4) on one node for one phase, and its
//! out-of-core form (ch. 6) when the node is alone and its cells come from
//! the bricked store.
//!
//! All rays of all frames of the phase over the node's tiles form one ray
//! front. The FTBL is the list of non-empty cells those rays can enter, in
//! front-to-back order. Cells are requested in FTBL order while fewer than
//! `W + 1` requested cells are still missing (the prefetch window the seed
//! lacked, §7.1, counted in missing cells so that cells already held do not
//! shorten the look-ahead), and
//! activated one at a time: every waiting ray of every frame advances
//! through the active cell, which then stays cached only while the budget
//! has room for it (least recently used first out).
//!
//! Invariants:
//! - thrashless: each FTBL cell is requested at most once per phase, so the
//!   cells fetched equal the distinct non-home cells the rays can enter that
//!   are not already held (exactly, without early termination) at any cache
//!   of `W + 1` cells or more;
//! - at most `W + 1` requested cells are awaited at a time, and the phase
//!   pins at most the budget's worth of cells, so memory stays bounded by
//!   the cache budget (the window shrinks to fit a budget below `W + 1`
//!   cells);
//! - activation order is the front's order, a valid front-to-back order for
//!   every frame of the phase (see `render::front`).

use std::collections::BTreeSet;

use crate::camera::RaySetup;
use crate::cell::CellId;
use crate::render::front::{FtbOrder, RayQueues};
use crate::render::kernel::{FrameShading, KernelParams, MarchStats};
use crate::schedule::{
    Action, Ctx, Phase, PhasePoll, TileSink, Work, background, tag, untag, walk_cells,
};

/// The RayFront state of one phase on one node.
#[derive(Debug)]
pub struct RayFrontPhase {
    order: FtbOrder,
    front: RayQueues,
    sink: TileSink,
    /// Frame index (in the phase) of each slot.
    slot_frame: Vec<usize>,
    shading: Vec<Option<FrameShading>>,
    dt: f32,
    ftbl: Vec<CellId>,
    /// Index in the FTBL of the next cell to request.
    fetch_pos: usize,
    /// Index in the FTBL of the next cell to activate.
    act_pos: usize,
    pinned: BTreeSet<CellId>,
    /// Requested cells not yet held (the window's count).
    awaited: BTreeSet<CellId>,
    window: usize,
    /// Cells the budget holds.
    fits: usize,
    started: bool,
    setup_work: Work,
}

impl RayFrontPhase {
    /// Sets up the phase: rays queued, FTBL computed.
    pub fn new(phase: &Phase, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> RayFrontPhase {
        let plan = ctx.plan;
        let frames = phase.frames.clone();
        let tiles = plan.tiles.tiles_of(ctx.me);
        let order = phase
            .order
            .unwrap_or_else(|| FtbOrder::for_frame(&plan.frames[frames[0] as usize], &plan.grid));
        let bg = background(plan);
        let mut sink = TileSink::new(frames.clone(), tiles.clone(), false, plan, bg);
        let mut front = RayQueues::new();
        let mut march = MarchStats::default();
        let mut slot_frame = Vec::new();
        let mut rays: Vec<(RaySetup, usize, usize)> = Vec::new();
        for (fi, &f) in frames.iter().enumerate() {
            let geometry = &plan.frames[f as usize];
            for (ti, &t) in tiles.iter().enumerate() {
                let slot = sink.slot(fi, ti);
                if slot_frame.len() <= slot {
                    slot_frame.resize(slot + 1, 0);
                }
                slot_frame[slot] = fi;
                for (pi, (x, y)) in plan.tiles.tiles[t as usize].pixels().enumerate() {
                    if let Some(setup) = geometry.ray(x, y) {
                        sink.expect(slot);
                        rays.push((setup, slot, pi));
                    }
                }
            }
        }
        let dt = plan.frames.first().map_or(1.0, |g| g.dt);
        let mut done_now = Vec::new();
        for (setup, slot, pi) in &rays {
            if !front.add(
                *setup,
                tag(*slot, *pi),
                &order,
                ctx.traversal,
                dt,
                &mut march,
            ) {
                done_now.push((*slot, *pi));
            }
        }
        for (slot, pi) in done_now {
            sink.finish(slot, pi, bg, out);
        }
        sink.flush_empty(None, out);
        // The FTBL: every non-empty cell a queued ray can enter, in FTB
        // order. The walk runs on rayon (rays are independent; the result is
        // a set, so it does not depend on how the rays were split).
        let (seen, walked) = {
            use rayon::prelude::*;
            let n = plan.grid.n_cells() as usize;
            let traversal = ctx.traversal;
            front
                .rays()
                .par_chunks(2048)
                .map(|chunk| {
                    let mut seen = vec![false; n];
                    let mut walked = 0;
                    for ray in chunk {
                        walked += walk_cells(&ray.setup, traversal, dt, |id, _| {
                            seen[id.0 as usize] = true;
                        });
                    }
                    (seen, walked)
                })
                .reduce(
                    || (vec![false; n], 0),
                    |(mut a, wa), (b, wb)| {
                        for (x, y) in a.iter_mut().zip(b) {
                            *x |= y;
                        }
                        (a, wa + wb)
                    },
                )
        };
        let mut cells: Vec<(u64, CellId)> = plan
            .grid
            .ids()
            .filter(|id| seen[id.0 as usize])
            .map(|id| (order.rank(plan.grid.coords(id), &plan.grid), id))
            .collect();
        cells.sort_unstable();
        let ftbl: Vec<CellId> = cells.into_iter().map(|(_, id)| id).collect();
        let per_cell = ctx.cells.cell_bytes().max(1);
        let fits = (ctx.cells.budget() / per_cell).max(1) as usize;
        let window = (plan.params.prefetch_window as usize).min(fits - 1);
        // Cells still cached from earlier phases are kept, pinned until
        // their turn, as far as the budget leaves room beside the window;
        // the others are dropped now. So the phase fetches exactly the FTBL
        // cells it does not keep, each once.
        let mut pinned = BTreeSet::new();
        let room = fits.saturating_sub(window + 1);
        for &id in &ftbl {
            if !ctx.cells.has(id) {
                continue;
            }
            if pinned.len() < room || ctx.cells.is_tracked(id) {
                ctx.cells.pin(id);
                pinned.insert(id);
            } else {
                ctx.cells.drop_cell(id);
            }
        }
        let needed = ftbl
            .iter()
            .filter(|id| ctx.cells.home(**id) != ctx.me && !pinned.contains(*id))
            .count() as u64;
        ctx.stats.needed_per_phase.push(needed);
        ctx.stats
            .ftbl_per_phase
            .push(ftbl.iter().filter(|id| !pinned.contains(*id)).count() as u64);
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
            order,
            front,
            sink,
            slot_frame,
            shading,
            dt,
            ftbl,
            fetch_pos: 0,
            act_pos: 0,
            pinned,
            awaited: BTreeSet::new(),
            window,
            fits,
            started: false,
            setup_work: Work {
                march,
                rays: rays.len() as u64,
                walked,
            },
        }
    }

    /// The FTBL of this phase.
    pub fn ftbl(&self) -> &[CellId] {
        &self.ftbl
    }

    /// Advances the phase by one cell activation.
    pub fn poll(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> PhasePoll {
        if !self.started {
            self.started = true;
            self.top_up(ctx, out);
            return PhasePoll::Worked(std::mem::take(&mut self.setup_work));
        }
        self.top_up(ctx, out);
        let Some(next) = self.front.peek() else {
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
        let mut march = MarchStats::default();
        let mut finished = Vec::new();
        let slot_frame = &self.slot_frame;
        self.front.activate(
            &cell,
            &self.order,
            ctx.traversal,
            &params,
            |t| slot_frame[untag(t).0],
            &mut march,
            &mut finished,
        );
        ctx.stats.ray_list_passes += 1;
        let bg = glam::Vec3::from(plan.settings.background);
        for r in finished {
            let ray = &self.front.rays()[r as usize];
            let (slot, pixel) = untag(ray.tag);
            self.sink.finish(slot, pixel, ray.state.pixel(bg), out);
        }
        self.release(next, ctx);
        self.act_pos += 1;
        self.top_up(ctx, out);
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
            }
            ctx.cells.request(id, false, out);
            self.fetch_pos += 1;
        }
    }
}
