//! The baselines of seed Fig. 5.8: each node renders its tiles ray by ray,
//! pixels within a tile in scan-line, spiral or Hilbert order, fetching a
//! missing cell on demand and waiting for it (no latency hiding), with an
//! LRU software cache.
//!
//! Invariant: the same tiles and the same kernel as every other algorithm,
//! so only the order of work (and so the cache traffic) differs.

use crate::schedule::cells::Policy;
use crate::schedule::{Action, Ctx, InOrderFrames, Phase, PhasePoll, SchedulerKind};
use crate::tile::TileOrder;

/// A baseline's state for one phase on one node.
#[derive(Debug)]
pub struct BaselinePhase {
    frames: InOrderFrames,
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
            frames: InOrderFrames::new(phase.frames.clone(), tiles, false, Some(order), ctx.plan),
        }
    }

    /// Advances up to `rays_per_chunk` rays, or waits for a missing cell.
    pub fn poll(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> PhasePoll {
        self.frames.poll(ctx, false, out)
    }
}
