//! CellFlow (§3.1–3.4) on one node for one phase, generalised from
//! y-rotation to any view path known ahead.
//!
//! The screen is cut into stripes dealt cyclically, parallel to the axis
//! the view turns about ([`StripeAxis`](crate::schedule::plan::StripeAxis)):
//! vertical for an orbit about y (the seed's 3-D extrusion, §3.3), so cells
//! flow between ring neighbours from phase to phase; rows for a turn about
//! the screen's horizontal axis. A node's *padding* for a phase is the
//! skewed-X cross-section of Fig. 3.3b: every non-empty cell whose
//! projection meets one of its stripes in some frame of the phase (for
//! orthographic views: each cell's box is projected
//! onto the screen, a column of cells at a time so that columns far from
//! the stripes cost one test; for perspective views, the cells its stripes'
//! rays enter, by walking them). Both are computed in bounded chunks. During
//! phase p the node computes phase p+1's padding and asks, paced over the
//! frames of phase p (the seed sends "some of the requested cells ... at
//! the end of each frame", §3.4), for the cells it lacks: each from the
//! ring neighbour whose stripe the cell projects into now (that neighbour
//! holds it for its own padding), or from the home when neither neighbour
//! does; a neighbour without the cell answers MISS and the node asks the
//! home. At the end of the phase, cells that leave the padding are
//! discarded. A phase that starts with a jump is not anticipated (as in the
//! seed, the look-ahead follows smooth motion): its rays fetch missing cells
//! on demand and wait.
//!
//! Invariants:
//! - the padding holds every cell a ray of the node's stripes enters in the
//!   phase (the projection is conservative: a ray through a pixel centre
//!   meets a cell only if the centre lies in the cell's projection), so on a
//!   smooth path no fetch happens inside a phase (tested: the node's demand
//!   fetches stay 0);
//! - on any path the images are the same as every other algorithm's.

use std::collections::BTreeSet;

use glam::{UVec3, Vec3};

use crate::camera::Projection;
use crate::cell::CellId;
use crate::schedule::cells::Policy;
use crate::schedule::plan::JobPlan;
use crate::schedule::{Action, Ctx, InOrderFrames, NodeId, Phase, PhasePoll, Work, walk_cells};
use crate::tile::TileRect;

/// CellFlow's state for one phase on one node.
#[derive(Debug)]
pub struct CellFlowPhase {
    frames: InOrderFrames,
    n_frames: usize,
    /// This phase's padding, computed (or prefetched) before it renders.
    own: PaddingPlan,
    padding: BTreeSet<CellId>,
    /// Whether the padding was requested (or left to demand fetches).
    requested: bool,
    /// A phase entered by a jump fetches on demand.
    jump: bool,
    first: bool,
    pinned: Vec<CellId>,
    /// The next phase's padding, computed during this one.
    next: Option<PaddingPlan>,
    /// The next phase's cells not in this padding, with where to ask.
    to_fetch: Vec<(CellId, Option<NodeId>)>,
    /// The same cells, to look up.
    for_next: BTreeSet<CellId>,
    /// How many of them were asked for.
    fetch_sent: usize,
    /// Alternates planning chunks with rendering chunks.
    plan_turn: bool,
}

/// A padding computed in bounded chunks.
#[derive(Debug)]
struct PaddingPlan {
    frames: Vec<u32>,
    stripes: Vec<u32>,
    /// The next frame (projection) or (frame, stripe) pair (walk) to do.
    cursor: usize,
    cells: BTreeSet<CellId>,
    done: bool,
}

impl PaddingPlan {
    fn new(frames: Vec<u32>, stripes: Vec<u32>) -> PaddingPlan {
        PaddingPlan {
            frames,
            stripes,
            cursor: 0,
            cells: BTreeSet::new(),
            done: false,
        }
    }

    fn ready(cells: Vec<CellId>) -> PaddingPlan {
        PaddingPlan {
            frames: Vec::new(),
            stripes: Vec::new(),
            cursor: 0,
            cells: cells.into_iter().collect(),
            done: true,
        }
    }

    /// One bounded chunk: one frame projected, or one (frame, stripe) pair
    /// walked.
    fn step(&mut self, ctx: &Ctx<'_>) -> Work {
        let plan = ctx.plan;
        let orthographic = self
            .frames
            .iter()
            .all(|&f| plan.frames[f as usize].projection == Projection::Orthographic);
        let mut walked = 0;
        if orthographic {
            if let Some(&f) = self.frames.get(self.cursor) {
                let rects: Vec<TileRect> = self
                    .stripes
                    .iter()
                    .map(|&s| plan.stripes.tiles[s as usize])
                    .collect();
                walked = project_padding(plan, f, &rects, &mut self.cells);
                self.cursor += 1;
            }
            self.done = self.cursor >= self.frames.len();
        } else {
            let pairs = self.frames.len() * self.stripes.len();
            if self.cursor < pairs {
                let f = self.frames[self.cursor / self.stripes.len()];
                let s = self.stripes[self.cursor % self.stripes.len()];
                let g = &plan.frames[f as usize];
                for (x, y) in plan.stripes.tiles[s as usize].pixels() {
                    if let Some(setup) = g.ray(x, y) {
                        walked += walk_cells(&setup, ctx.traversal, g.dt, |id, _| {
                            self.cells.insert(id);
                        });
                    }
                }
                self.cursor += 1;
            }
            self.done = self.cursor >= pairs;
        }
        Work {
            walked,
            ..Work::default()
        }
    }
}

/// Pixels and voxels a projected box is widened by, against rounding (the
/// map below and the frame's rays round differently in the last bits).
const MARGIN: f32 = 0.05;

/// [`project_padding`] for a caller outside the phase: adds to `cells` the
/// non-empty cells that orthographic frame `frame` projects onto `rects`
/// and returns the boxes tested (`paravol sim calibrate` times it).
pub fn padding_box_tests(
    plan: &JobPlan,
    frame: u32,
    rects: &[TileRect],
    cells: &mut BTreeSet<CellId>,
) -> u64 {
    debug_assert_eq!(
        plan.frames[frame as usize].projection,
        Projection::Orthographic,
        "the padding is projected for orthographic frames only"
    );
    project_padding(plan, frame, rects, cells)
}

/// An orthographic frame's map from voxel space to pixel coordinates (the
/// ray of pixel (x, y) passes through (x + 0.5, y + 0.5)), the inverse of
/// `FrameGeometry`'s pixel rays.
struct Projector {
    target: Vec3,
    right: Vec3,
    up: Vec3,
    inv_px: f32,
    half_w: f32,
    half_h: f32,
    half_dims: Vec3,
    spacing: Vec3,
}

impl Projector {
    fn new(plan: &JobPlan, frame: u32) -> Projector {
        let cam = &plan.cameras[frame as usize];
        let g = &plan.frames[frame as usize];
        let (_, right, up) = cam.basis();
        Projector {
            target: cam.target,
            right,
            up,
            inv_px: g.height as f32 / cam.ortho_height,
            half_w: g.width as f32 * 0.5,
            half_h: g.height as f32 * 0.5,
            half_dims: g.dims.as_vec3() * 0.5,
            spacing: plan.spacing,
        }
    }

    /// Pixel coordinates of a voxel-space point.
    fn screen(&self, v: Vec3) -> (f32, f32) {
        let w = (v - self.half_dims) * self.spacing - self.target;
        (
            w.dot(self.right) * self.inv_px + self.half_w,
            self.half_h - w.dot(self.up) * self.inv_px,
        )
    }

    /// The screen box of a voxel box, widened by [`MARGIN`] pixels.
    fn bbox(&self, lo: Vec3, hi: Vec3) -> [f32; 4] {
        let mut b = [
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        for i in 0..8 {
            let p = Vec3::new(
                if i & 1 == 0 { lo.x } else { hi.x },
                if i & 2 == 0 { lo.y } else { hi.y },
                if i & 4 == 0 { lo.z } else { hi.z },
            );
            let (x, y) = self.screen(p);
            b = [b[0].min(x), b[1].max(x), b[2].min(y), b[3].max(y)];
        }
        [b[0] - MARGIN, b[1] + MARGIN, b[2] - MARGIN, b[3] + MARGIN]
    }
}

/// Whether a screen box holds the centre of a pixel of `rect`.
fn meets(b: &[f32; 4], rect: &TileRect) -> bool {
    let (x0, x1) = (rect.x as f32 + 0.5, (rect.x + rect.w) as f32 - 0.5);
    let (y0, y1) = (rect.y as f32 + 0.5, (rect.y + rect.h) as f32 - 0.5);
    x0 <= b[1] && x1 >= b[0] && y0 <= b[3] && y1 >= b[2]
}

/// Adds to `cells` every non-empty cell whose box (the voxels whose samples
/// it takes, widened by [`MARGIN`])
/// projects onto a pixel centre of `rects` in orthographic frame `frame`;
/// returns the boxes tested. Columns of cells along y are tested first.
fn project_padding(
    plan: &JobPlan,
    frame: u32,
    rects: &[TileRect],
    cells: &mut BTreeSet<CellId>,
) -> u64 {
    let p = Projector::new(plan, frame);
    let grid = &plan.grid;
    let n = grid.counts();
    let cs = grid.cell_size() as f32;
    let dims = grid.dims().as_vec3();
    let mut tests = 0;
    for cz in 0..n.z {
        for cx in 0..n.x {
            let lo = Vec3::new(cx as f32 * cs, 0.0, cz as f32 * cs) - MARGIN;
            let hi = Vec3::new((cx + 1) as f32 * cs, dims.y, (cz + 1) as f32 * cs) + MARGIN;
            tests += 1;
            let column = p.bbox(lo, hi);
            if !rects.iter().any(|r| meets(&column, r)) {
                continue;
            }
            for cy in 0..n.y {
                let id = grid.id(UVec3::new(cx, cy, cz));
                if plan.empty[id.0 as usize] || cells.contains(&id) {
                    continue;
                }
                let lo = Vec3::new(lo.x, cy as f32 * cs - MARGIN, lo.z);
                let hi = Vec3::new(hi.x, (cy + 1) as f32 * cs + MARGIN, hi.z);
                tests += 1;
                let b = p.bbox(lo, hi);
                if rects.iter().any(|r| meets(&b, r)) {
                    cells.insert(id);
                }
            }
        }
    }
    tests
}

impl CellFlowPhase {
    /// Sets up the phase: its padding (prefetched during the previous phase
    /// when the path was smooth, else computed by the first polls), and the
    /// plan of the next phase's prefetch.
    pub fn new(
        phase: &Phase,
        next: Option<&Phase>,
        prefetched: Option<Vec<CellId>>,
        ctx: &mut Ctx<'_>,
        _out: &mut Vec<Action>,
    ) -> CellFlowPhase {
        ctx.cells.set_policy(Policy::Lru);
        let stripes = ctx.plan.stripes.tiles_of(ctx.me);
        let own = match prefetched {
            Some(cells) => PaddingPlan::ready(cells),
            None => PaddingPlan::new(phase.frames.clone(), stripes.clone()),
        };
        let next = next
            .filter(|p| !p.jump && p.algorithm == phase.algorithm)
            .map(|p| PaddingPlan::new(p.frames.clone(), stripes.clone()));
        CellFlowPhase {
            frames: InOrderFrames::new(phase.frames.clone(), stripes, true, None, ctx.plan),
            n_frames: phase.frames.len(),
            own,
            padding: BTreeSet::new(),
            requested: false,
            jump: phase.jump,
            first: phase.index == 0,
            pinned: Vec::new(),
            next,
            to_fetch: Vec::new(),
            for_next: BTreeSet::new(),
            fetch_sent: 0,
            plan_turn: false,
        }
    }

    /// Whether `id` is a cell asked for the next phase.
    pub fn fetches_for_next(&self, id: CellId) -> bool {
        self.for_next.contains(&id)
    }

    /// The next phase's padding, prefetched during this one.
    pub fn into_next_padding(self) -> Option<Vec<CellId>> {
        self.next
            .filter(|n| n.done)
            .map(|n| n.cells.into_iter().collect())
    }

    /// Renders rays of the phase's frames, in bounded chunks alternating
    /// with chunks of the next phase's padding; waits only for cells a ray
    /// needs that were not anticipated.
    pub fn poll(&mut self, ctx: &mut Ctx<'_>, out: &mut Vec<Action>) -> PhasePoll {
        if !self.own.done {
            return PhasePoll::Worked(self.own.step(ctx));
        }
        let fits = (ctx.cells.budget() / ctx.cells.cell_bytes().max(1)) as usize;
        if !self.requested {
            self.requested = true;
            self.padding = std::mem::take(&mut self.own.cells);
            // The first phase loads its padding up front (the initial
            // distribution); later phases find it prefetched. A phase
            // entered by a jump was not anticipated: its rays fetch on
            // demand.
            if self.first || !self.jump {
                for &id in self.padding.iter().take(fits) {
                    ctx.cells.pin(id);
                    self.pinned.push(id);
                    ctx.cells.request(id, false, out);
                }
            }
        }
        // Plan the next phase's padding alongside the rendering.
        let turn = std::mem::take(&mut self.plan_turn) || self.frames_blocked(ctx);
        if let Some(next) = self.next.as_mut()
            && !next.done
            && turn
        {
            let w = next.step(ctx);
            if next.done {
                self.plan_fetches(ctx);
            }
            return PhasePoll::Worked(w);
        }
        self.pace_fetches(ctx, fits, out);
        // Rendering starts while the padding arrives: every padding cell is
        // asked for already, so a ray that reaches one still on its way
        // waits for that cell alone (and is no demand fetch), and loading
        // overlaps marching.
        let result = self.frames.poll(ctx, true, out);
        match result {
            PhasePoll::Finished => self.finish(ctx),
            PhasePoll::Worked(_) => self.plan_turn = true,
            PhasePoll::Blocked => {}
        }
        result
    }

    /// Whether the padding is still on its way before the phase's first
    /// ray has run (a turn to plan the next phase while waiting).
    fn frames_blocked(&self, ctx: &Ctx<'_>) -> bool {
        !self.frames.started()
            && self
                .pinned
                .iter()
                .any(|id| self.padding.contains(id) && !ctx.cells.has(*id))
    }

    /// The next phase's cells this padding lacks, each with the ring
    /// neighbour to ask: the one whose stripe the cell's centre projects
    /// into in this phase's last frame, if either does.
    fn plan_fetches(&mut self, ctx: &Ctx<'_>) {
        let Some(next) = self.next.as_ref() else {
            return;
        };
        let plan = ctx.plan;
        let (left, right) = ring_neighbours(&plan.nodes, ctx.me);
        let last = self.frames.frames().last().copied();
        let orthographic =
            last.is_some_and(|f| plan.frames[f as usize].projection == Projection::Orthographic);
        let projector = last
            .filter(|_| orthographic)
            .map(|f| Projector::new(plan, f));
        let cs = plan.grid.cell_size() as f32;
        let regions = RegionLookup::new(&plan.stripes.tiles);
        self.to_fetch = next
            .cells
            .iter()
            .filter(|id| !self.padding.contains(id))
            .map(|&id| {
                let holder = projector.as_ref().and_then(|p| {
                    let centre = (plan.grid.coords(id).as_vec3() + 0.5) * cs;
                    let (x, y) = p.screen(centre);
                    let stripe = regions.find(x.floor(), y.floor())?;
                    let owner = plan.stripes.owners[stripe];
                    (owner != ctx.me && (owner == left || owner == right)).then_some(owner)
                });
                (id, holder)
            })
            .collect();
        self.for_next = self.to_fetch.iter().map(|(id, _)| *id).collect();
    }

    /// Asks for the next phase's cells, paced over this phase's frames: by
    /// the start of frame i, (i + 1) / F of them.
    fn pace_fetches(&mut self, ctx: &mut Ctx<'_>, fits: usize, out: &mut Vec<Action>) {
        if self.fetch_sent >= self.to_fetch.len() {
            return;
        }
        let frame = self
            .frames
            .frame_index()
            .min(self.n_frames.saturating_sub(1));
        let due = (self.to_fetch.len() * (frame + 1)).div_ceil(self.n_frames.max(1));
        while self.fetch_sent < due.min(self.to_fetch.len()) && self.pinned.len() < fits {
            let (id, holder) = self.to_fetch[self.fetch_sent];
            self.fetch_sent += 1;
            if ctx.cells.has(id) || ctx.cells.is_requested(id) {
                continue;
            }
            ctx.cells.pin(id);
            self.pinned.push(id);
            match holder {
                Some(n) => ctx.cells.request_from_neighbour(id, n, out),
                None => ctx.cells.request(id, false, out),
            }
        }
    }

    /// Releases the padding; cells that leave it are discarded.
    fn finish(&mut self, ctx: &mut Ctx<'_>) {
        self.frames.release(ctx.cells);
        let keep: BTreeSet<CellId> = self
            .next
            .iter()
            .filter(|n| n.done)
            .flat_map(|n| n.cells.iter().copied())
            .collect();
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

/// Which of a layout's regions holds a pixel, found in O(log regions) when
/// the regions form a grid (one region at every pair of a distinct left
/// edge and a distinct top edge, each reaching the next edge, as the
/// stripes and their bands do), else by a scan. Either way the answer is
/// the region whose pixels hold the point, as a scan over all of them would
/// find it: a planning step asks it once per next-phase cell, also for
/// cells that project off the image, and a layout has up to `MAX_REGIONS`
/// regions.
struct RegionLookup<'a> {
    rects: &'a [TileRect],
    /// Distinct left edges, distinct top edges, and the region at each
    /// (left, top) pair, row-major; empty when the regions are no grid.
    xs: Vec<u32>,
    ys: Vec<u32>,
    at: Vec<usize>,
}

impl<'a> RegionLookup<'a> {
    fn new(rects: &'a [TileRect]) -> RegionLookup<'a> {
        let mut xs: Vec<u32> = rects.iter().map(|r| r.x).collect();
        let mut ys: Vec<u32> = rects.iter().map(|r| r.y).collect();
        xs.sort_unstable();
        xs.dedup();
        ys.sort_unstable();
        ys.dedup();
        let mut at = vec![usize::MAX; xs.len() * ys.len()];
        let grid = at.len() == rects.len()
            && rects.iter().enumerate().all(|(i, r)| {
                let (Ok(ix), Ok(iy)) = (xs.binary_search(&r.x), ys.binary_search(&r.y)) else {
                    return false;
                };
                // Each region reaches the next edge of its row and column,
                // so the one at the edges below a point is the only
                // candidate.
                let reaches = |edges: &[u32], i: usize, start: u32, len: u32| {
                    edges.get(i + 1).is_none_or(|&next| start + len == next)
                };
                let slot = &mut at[iy * xs.len() + ix];
                let free = *slot == usize::MAX;
                *slot = i;
                free && reaches(&xs, ix, r.x, r.w) && reaches(&ys, iy, r.y, r.h)
            });
        if !grid {
            return RegionLookup {
                rects,
                xs: Vec::new(),
                ys: Vec::new(),
                at: Vec::new(),
            };
        }
        RegionLookup { rects, xs, ys, at }
    }

    /// The region holding pixel coordinates (`x`, `y`), already floored.
    fn find(&self, x: f32, y: f32) -> Option<usize> {
        let holds = |r: &TileRect| {
            x >= r.x as f32 && x < (r.x + r.w) as f32 && y >= r.y as f32 && y < (r.y + r.h) as f32
        };
        if self.at.is_empty() {
            return self.rects.iter().position(holds);
        }
        // In a grid only the region at the edges below the point can hold
        // it (a NaN, a negative point or one past the last edge: none).
        let ix = self.xs.partition_point(|&e| e as f32 <= x).checked_sub(1)?;
        let iy = self.ys.partition_point(|&e| e as f32 <= y).checked_sub(1)?;
        let i = self.at[iy * self.xs.len() + ix];
        holds(&self.rects[i]).then_some(i)
    }
}

/// The nodes before and after `me` on the ring of stripes, which are dealt
/// by position in `nodes` (stripe s to `nodes[s % n]`, or, in band b of
/// banded stripes, to `nodes[(s + turn_b) % n]`: the same ring). Node ids are any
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

    /// The grid look-up finds the region a scan finds, for whole stripes,
    /// banded stripes and square tiles, at points inside, on edges and
    /// outside the image.
    #[test]
    fn region_lookup_agrees_with_a_scan() {
        use crate::schedule::plan::TileAssignment;
        use crate::tile::TileGrid;
        let nodes: Vec<NodeId> = (0..8).map(NodeId).collect();
        for layout in [
            TileAssignment::column_stripes(30, 22, &nodes, 4),
            TileAssignment::column_stripes(64, 22, &nodes, 4),
            TileAssignment::stripes(30, 22, &nodes, 4),
            TileAssignment::balanced(&TileGrid::new(30, 22, 8), &nodes, 1),
        ] {
            let lookup = RegionLookup::new(&layout.tiles);
            assert!(!lookup.at.is_empty(), "these layouts are grids");
            for y in -3..26 {
                for x in -3..68 {
                    let (x, y) = (x as f32, y as f32);
                    let scan = layout.tiles.iter().position(|r| {
                        x >= r.x as f32
                            && x < (r.x + r.w) as f32
                            && y >= r.y as f32
                            && y < (r.y + r.h) as f32
                    });
                    assert_eq!(lookup.find(x, y), scan, "({x}, {y})");
                }
            }
            assert_eq!(lookup.find(f32::NAN, 1.0), None);
            assert_eq!(lookup.find(1e12, 1.0), None);
        }
        // Regions that are no grid (a gap between columns) go by the scan.
        let r = |id, x, w| TileRect {
            id: crate::tile::TileId(id),
            x,
            y: 0,
            w,
            h: 4,
        };
        let gapped = [r(0, 0, 2), r(1, 3, 2)];
        let lookup = RegionLookup::new(&gapped);
        assert!(lookup.at.is_empty(), "a gap is no grid");
        assert_eq!(
            [0.0, 2.0, 3.0, 5.0].map(|x| lookup.find(x, 1.0)),
            [Some(0), None, Some(1), None]
        );
    }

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
