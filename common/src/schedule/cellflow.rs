//! CellFlow (§3.1–3.4) on one node for one phase, generalised from
//! y-rotation to any view path known ahead.
//!
//! The screen is cut into stripes dealt cyclically, parallel to the axis
//! the view turns about ([`StripeAxis`](crate::schedule::plan::StripeAxis)):
//! vertical for an orbit about y (the seed's 3-D extrusion, §3.3), so cells
//! flow between ring neighbours from phase to phase; rows for a turn about
//! the screen's horizontal axis. A node's
//! *padding* for a phase is every non-empty cell its stripes' rays enter in
//! any frame of the phase (computed exactly by walking the rays). During
//! phase p the node asks its ring neighbours (whose stripes border its own)
//! for the cells of phase p+1's padding it lacks; a neighbour without the
//! cell answers MISS and the node asks the cell's home. At the end of the
//! phase, cells that leave the padding are discarded. A phase that starts
//! with a jump is not anticipated (as in the seed, the look-ahead follows
//! smooth motion): its rays fetch missing cells on demand and wait.
//!
//! Invariants:
//! - on a smooth path every cell a ray enters is already held when the ray
//!   gets there, so no fetch happens inside a phase (tested: the node's
//!   demand fetches stay 0);
//! - on any path the images are the same as every other algorithm's.

use std::collections::BTreeSet;

use crate::cell::CellId;
use crate::schedule::cells::Policy;
use crate::schedule::{Action, Ctx, InOrderFrames, NodeId, Phase, PhasePoll, Work, walk_cells};

/// CellFlow's state for one phase on one node.
#[derive(Debug)]
pub struct CellFlowPhase {
    frames: InOrderFrames,
    padding: BTreeSet<CellId>,
    pinned: Vec<CellId>,
    next_padding: Option<Vec<CellId>>,
    setup_work: Option<Work>,
}

/// The cells a node's stripes need for some frames.
fn padding_of(
    ctx: &Ctx<'_>,
    frames: &[u32],
    stripes: &[u32],
    walked: &mut u64,
) -> BTreeSet<CellId> {
    let mut cells = BTreeSet::new();
    for &f in frames {
        let g = &ctx.plan.frames[f as usize];
        for &s in stripes {
            for (x, y) in ctx.plan.stripes.tiles[s as usize].pixels() {
                if let Some(setup) = g.ray(x, y) {
                    *walked += walk_cells(&setup, ctx.traversal, g.dt, |id, _| {
                        cells.insert(id);
                    });
                }
            }
        }
    }
    cells
}

impl CellFlowPhase {
    /// Sets up the phase: the padding (prefetched during the previous phase
    /// when the path was smooth), and the prefetch of the next phase.
    pub fn new(
        phase: &Phase,
        next: Option<&Phase>,
        prefetched: Option<Vec<CellId>>,
        ctx: &mut Ctx<'_>,
        out: &mut Vec<Action>,
    ) -> CellFlowPhase {
        ctx.cells.set_policy(Policy::Lru);
        let stripes = ctx.plan.stripes.tiles_of(ctx.me);
        let mut walked = 0;
        let padding: BTreeSet<CellId> = match prefetched {
            Some(cells) => cells.into_iter().collect(),
            None => padding_of(ctx, &phase.frames, &stripes, &mut walked),
        };
        // The first phase loads its padding up front (the initial
        // distribution); later phases find it prefetched. A phase entered by
        // a jump was not anticipated: its rays fetch on demand.
        let fits = (ctx.cells.budget() / ctx.cells.cell_bytes().max(1)) as usize;
        let mut pinned = Vec::new();
        if phase.index == 0 || !phase.jump {
            for &id in padding.iter().take(fits) {
                ctx.cells.pin(id);
                pinned.push(id);
                ctx.cells.request(id, false, out);
            }
        }
        // Look ahead: the next phase's padding, from the ring neighbours.
        let next_padding = next
            .filter(|p| !p.jump && p.algorithm == phase.algorithm)
            .map(|p| {
                let cells = padding_of(ctx, &p.frames, &stripes, &mut walked);
                let (left, right) = ring_neighbours(&ctx.plan.nodes, ctx.me);
                for (i, &id) in cells.iter().filter(|id| !padding.contains(id)).enumerate() {
                    if pinned.len() >= fits {
                        break;
                    }
                    ctx.cells.pin(id);
                    pinned.push(id);
                    let neighbour = if i % 2 == 0 { left } else { right };
                    ctx.cells.request_from_neighbour(id, neighbour, out);
                }
                cells.into_iter().collect::<Vec<_>>()
            });
        CellFlowPhase {
            frames: InOrderFrames::new(phase.frames.clone(), stripes, true, None, ctx.plan),
            padding,
            pinned,
            next_padding,
            setup_work: Some(Work {
                walked,
                ..Work::default()
            }),
        }
    }

    /// The next phase's padding, prefetched during this one.
    pub fn into_next_padding(self) -> Option<Vec<CellId>> {
        self.next_padding
    }

    /// Renders rays of the phase's frames; waits only for cells a ray needs
    /// that were not anticipated.
    pub fn poll(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> PhasePoll {
        if let Some(w) = self.setup_work.take() {
            return PhasePoll::Worked(w);
        }
        // The padding must be in place before the phase renders.
        if !self.frames.started() {
            let missing = self
                .pinned
                .iter()
                .any(|id| self.padding.contains(id) && !ctx.cells.has(*id));
            if missing {
                return PhasePoll::Blocked;
            }
        }
        let result = self.frames.poll(ctx, true, out);
        if result == PhasePoll::Finished {
            self.finish(ctx);
        }
        result
    }

    /// Releases the padding; cells that leave it are discarded.
    fn finish(&mut self, ctx: &mut Ctx<'_>) {
        self.frames.release(ctx.cells);
        let keep: BTreeSet<CellId> = self.next_padding.iter().flatten().copied().collect();
        for id in std::mem::take(&mut self.pinned) {
            ctx.cells.unpin(id);
        }
        for id in ctx.cells.held() {
            if !keep.contains(&id) {
                ctx.cells.drop_cell(id);
            }
        }
    }
}

/// The nodes before and after `me` on the ring of stripes, which are dealt
/// by position in `nodes` (stripe s to `nodes[s % n]`). Node ids are any
/// u32 (the coordinator never reuses one), so the ring is by position, not
/// by id; a node outside `nodes` is its own neighbour.
fn ring_neighbours(nodes: &[NodeId], me: NodeId) -> (NodeId, NodeId) {
    let n = nodes.len();
    match nodes.iter().position(|&x| x == me) {
        Some(i) if n > 0 => (nodes[(i + n - 1) % n], nodes[(i + 1) % n]),
        _ => (me, me),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_neighbours_go_by_position_not_by_id() {
        // Ids as a coordinator deals them: from 1, with gaps (never reused).
        let nodes = [NodeId(3), NodeId(7), NodeId(12)];
        assert_eq!(ring_neighbours(&nodes, NodeId(3)), (NodeId(12), NodeId(7)));
        assert_eq!(ring_neighbours(&nodes, NodeId(7)), (NodeId(3), NodeId(12)));
        assert_eq!(ring_neighbours(&nodes, NodeId(12)), (NodeId(7), NodeId(3)));
        // Two nodes are each other's neighbours on both sides.
        let pair = [NodeId(1), NodeId(2)];
        assert_eq!(ring_neighbours(&pair, NodeId(1)), (NodeId(2), NodeId(2)));
    }
}
