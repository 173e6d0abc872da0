//! ActiveRay (§4.1–4.3) on one node for one phase: cache-only memory with
//! the distributed directory, a ray list in which a ray that needs a
//! missing cell goes inactive while the node moves on, and messages handled
//! between bounded polls. A poll marches batches of rays on rayon; the
//! outcomes are applied in batch order, so the node's state does not
//! depend on the thread count.
//!
//! Frames are rendered one after another; the cache persists across frames
//! (temporal coherence). Rays waiting for a cell are parked on that cell and
//! return to the ray list when it arrives, so a pass over the ray list only
//! visits rays that can move.
//!
//! Invariants:
//! - a node asks for a missing cell once, and every ray waiting for it is
//!   reactivated when it arrives, so no ray waits forever;
//! - serving, forwarding and invalidation are message handling, which never
//!   blocks, so no cycle of waiting nodes can form (no deadlock), even with a
//!   cache smaller than one frame's working set: cells then come and go
//!   (LRU from 80%, return-to-home from 95%) but each arrival lets its
//!   waiting rays advance at least one cell.

use std::collections::VecDeque;

use crate::cell::CellId;
use crate::render::cache::IdMap;
use crate::render::kernel::MarchStats;
use crate::render::shading::FrameShading;
use crate::schedule::cells::Policy;
use crate::schedule::phase::RAY_UNITS;
use crate::schedule::{
    Action, Ctx, OwnedRay, Phase, PhasePoll, RayCost, RayOutcome, TileSink, Work, advance_batch,
    background, batch_len, frame_params, frame_rays_from, kernel_params,
};

/// Rays set up ahead of the ray list: a frame's tiles are set up in bounded
/// batches while fewer rays than this are runnable.
const SET_UP_AHEAD: usize = 4096;

/// The ActiveRay state of one phase on one node.
#[derive(Debug)]
pub struct ActiveRayPhase {
    frames: Vec<u32>,
    frame_i: usize,
    tiles: Vec<u32>,
    sink: TileSink,
    rays: Vec<OwnedRay>,
    runnable: VecDeque<(u32, Option<CellId>)>,
    waiting: IdMap<CellId, Vec<u32>>,
    /// Cells pinned until the rays their arrival reactivated have run.
    reactivated: IdMap<CellId, u32>,
    left: usize,
    pass_left: usize,
    /// The next of the frame's tiles whose rays to set up.
    setup_tile: usize,
    frame: Option<(f32, Option<FrameShading>)>,
    /// What a ray of the frame cost so far.
    cost: RayCost,
}

impl ActiveRayPhase {
    /// Sets up the phase.
    pub fn new(phase: &Phase, ctx: &mut Ctx<'_>, _out: &mut [Action]) -> ActiveRayPhase {
        ctx.cells.set_policy(Policy::Directory);
        let tiles = ctx.plan.tiles.tiles_of(ctx.me);
        let sink = TileSink::new(
            phase.frames.clone(),
            tiles.clone(),
            false,
            ctx.plan,
            background(ctx.plan),
        );
        ActiveRayPhase {
            frames: phase.frames.clone(),
            frame_i: 0,
            tiles,
            sink,
            rays: Vec::new(),
            runnable: VecDeque::new(),
            waiting: IdMap::default(),
            reactivated: IdMap::default(),
            left: 0,
            pass_left: 0,
            setup_tile: 0,
            frame: None,
            cost: RayCost::default(),
        }
    }

    /// Cells arrived: their waiting rays become active again, and the cell
    /// stays pinned until each of them has run (so every arrival lets its
    /// rays advance, however small the cache: no livelock).
    pub fn cells_arrived(
        &mut self,
        cells: &[CellId],
        manager: &mut crate::schedule::cells::CellManager,
    ) {
        for id in cells {
            if let Some(rays) = self.waiting.remove(id) {
                *self.reactivated.entry(*id).or_default() += rays.len() as u32;
                manager.pin(*id);
                self.runnable
                    .extend(rays.into_iter().map(|r| (r, Some(*id))));
            }
        }
    }

    /// Advances batches of rays on rayon ([`advance_batch`], sized by
    /// [`batch_len`]) until the poll budget is spent or no ray can
    /// move, or sets up a bounded batch of the frame's tiles.
    pub fn poll(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> PhasePoll {
        let plan = ctx.plan;
        if self.frame.is_none() {
            if self.frame_i >= self.frames.len() {
                return PhasePoll::Finished;
            }
            let f = self.frames[self.frame_i];
            self.frame = Some(frame_params(plan, f));
            self.rays.clear();
            self.runnable.clear();
            self.left = 0;
            self.pass_left = 0;
            self.setup_tile = 0;
            self.waiting.clear();
            self.cost = RayCost::default();
            ctx.stats.ray_list_passes += 1;
        }
        if self.setup_tile < self.tiles.len() && self.runnable.len() < SET_UP_AHEAD {
            // Set up the rays of a bounded batch of tiles; the ray list
            // starts with them while later tiles wait their turn.
            let f = self.frames[self.frame_i];
            let budget = ctx.budget.max(1);
            let mut regions = Vec::new();
            let mut est = 0u64;
            let first = self.setup_tile;
            while self.setup_tile < self.tiles.len() && (regions.is_empty() || est < budget) {
                let t = self.tiles[self.setup_tile];
                est += RAY_UNITS * plan.tiles.tiles[t as usize].n_pixels() as u64;
                regions.push(t);
                self.setup_tile += 1;
            }
            let mut rays = frame_rays_from(
                plan,
                (f, self.frame_i),
                first,
                &regions,
                (false, None),
                &mut self.sink,
                out,
            );
            let n = rays.len();
            let base = self.rays.len() as u32;
            self.rays.append(&mut rays);
            self.runnable
                .extend((base..base + n as u32).map(|r| (r, None)));
            self.left += n;
            self.pass_left += n;
            return PhasePoll::Worked(Work {
                rays: n as u64,
                ..Work::default()
            });
        }
        if self.left == 0 && self.setup_tile >= self.tiles.len() {
            let total = ctx.cells.stats.requested_remote;
            let before: u64 = ctx.stats.fetched_per_frame.iter().sum();
            ctx.stats.fetched_per_frame.push(total - before);
            self.frame = None;
            self.frame_i += 1;
            return self.poll(ctx, out);
        }
        let Some((dt, shade)) = self.frame else {
            return PhasePoll::Blocked;
        };
        let params = kernel_params(plan, dt, shade);
        let mut march = MarchStats::default();
        let bg = glam::Vec3::from(plan.settings.background);
        let mut done_any = false;
        let budget = ctx.budget.max(1);
        while march.samples + march.segments < budget {
            let n = batch_len(ctx, budget - march.samples - march.segments, &self.cost);
            let mut picked: Vec<(u32, Option<CellId>)> =
                Vec::with_capacity(n.min(self.runnable.len()));
            while picked.len() < n {
                let Some(next) = self.runnable.pop_front() else {
                    break;
                };
                if self.pass_left == 0 {
                    ctx.stats.ray_list_passes += 1;
                    self.pass_left = self.runnable.len() + 1;
                }
                self.pass_left -= 1;
                picked.push(next);
            }
            if picked.is_empty() {
                break;
            }
            done_any = true;
            let mut batch: Vec<OwnedRay> =
                picked.iter().map(|&(r, _)| self.rays[r as usize]).collect();
            let outcomes = advance_batch(
                ctx.cells,
                ctx.traversal,
                &params,
                &mut batch,
                &mut self.cost,
                &mut march,
            );
            for ((&(r, woken_by), ray), outcome) in picked.iter().zip(batch).zip(outcomes) {
                self.rays[r as usize] = ray;
                if let Some(cell) = woken_by
                    && let Some(count) = self.reactivated.get_mut(&cell)
                {
                    *count -= 1;
                    if *count == 0 {
                        self.reactivated.remove(&cell);
                        ctx.cells.unpin(cell);
                    }
                }
                match outcome {
                    RayOutcome::Finished => {
                        self.left -= 1;
                        self.sink.finish(
                            ray.slot as usize,
                            ray.pixel as usize,
                            ray.state.pixel(bg),
                            out,
                        );
                    }
                    RayOutcome::Needs(cell) => {
                        ctx.stats.postponed_rays += 1;
                        self.waiting.entry(cell).or_default().push(r);
                        ctx.cells.request(cell, true, out);
                        // A tracked request for a cell held only as a
                        // serving copy elsewhere may be answered at once;
                        // nothing to do here.
                    }
                }
            }
        }
        if !done_any {
            return PhasePoll::Blocked;
        }
        PhasePoll::Worked(Work {
            march,
            ..Work::default()
        })
    }
}
