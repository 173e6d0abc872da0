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

/// Frames whose rays are live beyond the oldest unfinished one. While the
/// oldest frame's last rays wait for cells, the next frame's rays march, so
/// a node with few rays a frame (many nodes, small images) is not blocked
/// at every frame's tail; the oldest frame's rays always go first.
const FRAMES_AHEAD: usize = 2;

/// The rays of one frame of the phase.
#[derive(Debug)]
struct FrameRays {
    /// Index of the frame in the phase.
    frame_i: usize,
    params: (f32, Option<FrameShading>),
    rays: Vec<OwnedRay>,
    runnable: VecDeque<(u32, Option<CellId>)>,
    waiting: IdMap<CellId, Vec<u32>>,
    left: usize,
    pass_left: usize,
    /// The next of the node's tiles whose rays to set up.
    setup_tile: usize,
    /// What a ray of the frame cost so far.
    cost: RayCost,
    /// Remote cells its rays asked for.
    fetched: u64,
}

/// The ActiveRay state of one phase on one node.
#[derive(Debug)]
pub struct ActiveRayPhase {
    frames: Vec<u32>,
    /// The next frame (index in the phase) to open.
    next_frame: usize,
    tiles: Vec<u32>,
    sink: TileSink,
    /// The open frames, oldest first (at most `1 + FRAMES_AHEAD`).
    live: VecDeque<FrameRays>,
    /// Cells pinned until the rays their arrival reactivated have run.
    reactivated: IdMap<CellId, u32>,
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
            next_frame: 0,
            tiles,
            sink,
            live: VecDeque::new(),
            reactivated: IdMap::default(),
        }
    }

    /// Cells arrived: their waiting rays (of every open frame) become
    /// active again, and the cell stays pinned until each of them has run
    /// (so every arrival lets its rays advance, however small the cache: no
    /// livelock).
    pub fn cells_arrived(
        &mut self,
        cells: &[CellId],
        manager: &mut crate::schedule::cells::CellManager,
    ) {
        for id in cells {
            let mut woken = 0u32;
            for f in &mut self.live {
                if let Some(rays) = f.waiting.remove(id) {
                    woken += rays.len() as u32;
                    f.runnable.extend(rays.into_iter().map(|r| (r, Some(*id))));
                }
            }
            if woken > 0 {
                *self.reactivated.entry(*id).or_default() += woken;
                manager.pin(*id);
            }
        }
    }

    /// Opens the next frame of the phase (its rays are set up by later
    /// polls, in bounded batches).
    fn open_frame(&mut self, ctx: &mut Ctx<'_>) {
        if !self.live.is_empty() {
            ctx.stats.frames_opened_early += 1;
        }
        let f = self.frames[self.next_frame];
        self.live.push_back(FrameRays {
            frame_i: self.next_frame,
            params: frame_params(ctx.plan, f),
            rays: Vec::new(),
            runnable: VecDeque::new(),
            waiting: IdMap::default(),
            left: 0,
            pass_left: 0,
            setup_tile: 0,
            cost: RayCost::default(),
            fetched: 0,
        });
        self.next_frame += 1;
        ctx.stats.ray_list_passes += 1;
    }

    /// Advances batches of rays on rayon ([`advance_batch`], sized by
    /// [`batch_len`]) until the poll budget is spent or no ray can
    /// move, or sets up a bounded batch of a frame's tiles. The oldest
    /// open frame's rays go first; the next frame opens when no open
    /// frame's ray can move and every open frame is set up.
    pub fn poll(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> PhasePoll {
        // Retire finished frames, oldest first.
        while let Some(f) = self.live.front()
            && f.left == 0
            && f.setup_tile >= self.tiles.len()
        {
            ctx.stats.fetched_per_frame.push(f.fetched);
            self.live.pop_front();
        }
        if self.live.is_empty() {
            if self.next_frame >= self.frames.len() {
                return PhasePoll::Finished;
            }
            self.open_frame(ctx);
        }
        let plan = ctx.plan;
        // The frame being set up (only the newest can be part set up)
        // gets its next batch while few rays are runnable, and only once
        // every older frame's runnable rays have run: the oldest go first.
        let runnable: usize = self.live.iter().map(|f| f.runnable.len()).sum();
        let setting_up = self
            .live
            .iter()
            .position(|f| f.setup_tile < self.tiles.len())
            .filter(|&i| self.live.iter().take(i).all(|f| f.runnable.is_empty()));
        if let Some(i) = setting_up
            && runnable < SET_UP_AHEAD
        {
            let f = &mut self.live[i];
            // Set up the rays of a bounded batch of tiles; the ray list
            // starts with them while later tiles wait their turn.
            let frame = self.frames[f.frame_i];
            let budget = ctx.budget.max(1);
            let mut regions = Vec::new();
            let mut est = 0u64;
            let first = f.setup_tile;
            while f.setup_tile < self.tiles.len() && (regions.is_empty() || est < budget) {
                let t = self.tiles[f.setup_tile];
                est += RAY_UNITS * plan.tiles.tiles[t as usize].n_pixels() as u64;
                regions.push(t);
                f.setup_tile += 1;
            }
            let mut rays = frame_rays_from(
                plan,
                (frame, f.frame_i),
                first,
                &regions,
                (false, None),
                &mut self.sink,
                out,
            );
            let n = rays.len();
            let base = f.rays.len() as u32;
            f.rays.append(&mut rays);
            f.runnable
                .extend((base..base + n as u32).map(|r| (r, None)));
            f.left += n;
            f.pass_left += n;
            return PhasePoll::Worked(Work {
                rays: n as u64,
                ..Work::default()
            });
        }
        let bg = glam::Vec3::from(plan.settings.background);
        let budget = ctx.budget.max(1);
        let mut march = MarchStats::default();
        let mut done_any = false;
        for f in &mut self.live {
            let (dt, shade) = f.params;
            let params = kernel_params(plan, dt, shade);
            while march.samples + march.segments < budget {
                let n = batch_len(ctx, budget - march.samples - march.segments, &f.cost);
                let mut picked: Vec<(u32, Option<CellId>)> =
                    Vec::with_capacity(n.min(f.runnable.len()));
                while picked.len() < n {
                    let Some(next) = f.runnable.pop_front() else {
                        break;
                    };
                    if f.pass_left == 0 {
                        ctx.stats.ray_list_passes += 1;
                        f.pass_left = f.runnable.len() + 1;
                    }
                    f.pass_left -= 1;
                    picked.push(next);
                }
                if picked.is_empty() {
                    break;
                }
                done_any = true;
                let mut batch: Vec<OwnedRay> =
                    picked.iter().map(|&(r, _)| f.rays[r as usize]).collect();
                let outcomes = advance_batch(
                    ctx.cells,
                    ctx.traversal,
                    &params,
                    &mut batch,
                    &mut f.cost,
                    &mut march,
                );
                for ((&(r, woken_by), ray), outcome) in picked.iter().zip(batch).zip(outcomes) {
                    f.rays[r as usize] = ray;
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
                            f.left -= 1;
                            self.sink.finish(
                                ray.slot as usize,
                                ray.pixel as usize,
                                ray.state.pixel(bg),
                                out,
                            );
                        }
                        RayOutcome::Needs(cell) => {
                            ctx.stats.postponed_rays += 1;
                            f.waiting.entry(cell).or_default().push(r);
                            // Asked once however many rays wait; a tracked
                            // request for a cell held only as a serving
                            // copy elsewhere may be answered at once.
                            let before = ctx.cells.stats.requested_remote;
                            ctx.cells.request(cell, true, out);
                            f.fetched += ctx.cells.stats.requested_remote - before;
                        }
                    }
                }
            }
            if march.samples + march.segments >= budget {
                break;
            }
        }
        if done_any {
            return PhasePoll::Worked(Work {
                march,
                ..Work::default()
            });
        }
        let finished_front = self
            .live
            .front()
            .is_some_and(|f| f.left == 0 && f.setup_tile >= self.tiles.len());
        if finished_front {
            return self.poll(ctx, out);
        }
        if self.live.len() <= FRAMES_AHEAD && self.next_frame < self.frames.len() {
            // Every open frame's rays wait for cells: open the next frame.
            self.open_frame(ctx);
            return self.poll(ctx, out);
        }
        PhasePoll::Blocked
    }
}
