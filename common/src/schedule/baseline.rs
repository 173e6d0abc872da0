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
    Action, Ctx, InOrderEnd, InOrderRays, Phase, PhasePoll, SchedulerKind, TileSink, Work,
    background, frame_params, frame_rays, kernel_params,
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
    rays: InOrderRays,
    frame: Option<(f32, Option<FrameShading>)>,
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
            rays: InOrderRays::default(),
            frame: None,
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
            self.rays.start(frame_rays(
                plan,
                f,
                self.frame_i,
                &self.tiles,
                false,
                Some(self.order),
                &mut self.sink,
            ));
            self.sink.flush_empty(Some(self.frame_i), out);
            return PhasePoll::Worked(Work {
                rays: self.rays.rays.len() as u64,
                ..Work::default()
            });
        };
        let params = kernel_params(plan, dt, shade);
        let mut march = MarchStats::default();
        match self
            .rays
            .advance(ctx, &mut self.sink, &params, false, &mut march, out)
        {
            InOrderEnd::Blocked => return PhasePoll::Blocked,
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
}
