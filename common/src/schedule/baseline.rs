//! The baselines of seed Fig. 5.8: each node renders its tiles ray by ray,
//! pixels within a tile in scan-line, spiral or Hilbert order, fetching a
//! missing cell on demand and waiting for it (no latency hiding), with an
//! LRU software cache.
//!
//! Invariant: the same tiles and the same kernel as every other algorithm,
//! so only the order of work (and so the cache traffic) differs.

use crate::render::kernel::{FrameShading, MarchStats};
use crate::schedule::cells::Policy;
use crate::schedule::{
    Action, Ctx, LocalRay, Phase, PhasePoll, RayOutcome, SchedulerKind, TileSink, Work, background,
    frame_params, frame_rays, kernel_params,
};
use crate::tile::TileOrder;

/// A baseline's state for one phase on one node.
#[derive(Debug)]
pub struct BaselinePhase {
    frames: Vec<u32>,
    frame_i: usize,
    tiles: Vec<u32>,
    order: TileOrder,
    sink: TileSink,
    rays: Vec<LocalRay>,
    next: usize,
    frame: Option<(f32, Option<FrameShading>)>,
    waiting: Option<crate::cell::CellId>,
}

impl BaselinePhase {
    /// Sets up the phase.
    pub fn new(
        phase: &Phase,
        kind: SchedulerKind,
        ctx: &mut Ctx<'_>,
        _out: &mut [Action],
    ) -> BaselinePhase {
        ctx.cells.set_policy(Policy::Lru);
        let tiles = ctx.plan.tiles.tiles_of(ctx.me);
        let order = match kind {
            SchedulerKind::Spiral => TileOrder::Spiral,
            SchedulerKind::Hilbert => TileOrder::Hilbert,
            _ => TileOrder::Scanline,
        };
        BaselinePhase {
            frames: phase.frames.clone(),
            frame_i: 0,
            sink: TileSink::new(
                phase.frames.clone(),
                tiles.clone(),
                false,
                ctx.plan,
                background(ctx.plan),
            ),
            tiles,
            order,
            rays: Vec::new(),
            next: 0,
            frame: None,
            waiting: None,
        }
    }

    /// Advances up to `rays_per_chunk` rays, or waits for a missing cell.
    pub fn poll(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> PhasePoll {
        let plan = ctx.plan;
        let Some((dt, shade)) = self.frame else {
            if self.frame_i >= self.frames.len() {
                return PhasePoll::Finished;
            }
            let f = self.frames[self.frame_i];
            self.frame = Some(frame_params(plan, f));
            self.rays = frame_rays(
                plan,
                f,
                self.frame_i,
                &self.tiles,
                false,
                Some(self.order),
                &mut self.sink,
            );
            self.next = 0;
            self.sink.flush_empty(Some(self.frame_i), out);
            return PhasePoll::Worked(Work {
                rays: self.rays.len() as u64,
                ..Work::default()
            });
        };
        let params = kernel_params(plan, dt, shade);
        let mut march = MarchStats::default();
        let bg = glam::Vec3::from(plan.settings.background);
        for _ in 0..plan.params.rays_per_chunk.max(1) {
            let Some(ray) = self.rays.get_mut(self.next) else {
                self.frame = None;
                self.frame_i += 1;
                break;
            };
            match ray.advance(ctx.cells, ctx.traversal, &params, &mut march) {
                RayOutcome::Finished => {
                    if let Some(w) = self.waiting.take() {
                        ctx.cells.unpin(w);
                    }
                    self.sink.finish(
                        ray.slot as usize,
                        ray.pixel as usize,
                        ray.state.pixel(bg),
                        out,
                    );
                    self.next += 1;
                }
                RayOutcome::Needs(cell) => {
                    if self.waiting != Some(cell) {
                        // Pinned until the ray has used it.
                        if let Some(w) = self.waiting.replace(cell) {
                            ctx.cells.unpin(w);
                        }
                        ctx.cells.pin(cell);
                        ctx.stats.postponed_rays += 1;
                    }
                    ctx.cells.request(cell, false, out);
                    if march.samples == 0 && march.segments == 0 {
                        return PhasePoll::Blocked;
                    }
                    break;
                }
            }
        }
        PhasePoll::Worked(Work {
            march,
            ..Work::default()
        })
    }
}
