//! The advancing ray front (§5.2, Fig. 5.4): rays queued at the cell they
//! are in, cells activated one at a time in front-to-back order, every
//! queued ray advanced through the active cell and queued at its next one.
//!
//! This is the engine of the single-process renderer (per tile, so a cell's
//! data stays hot while all the tile's rays cross it), of out-of-core
//! rendering (per phase, reading each cell once) and of the distributed
//! RayFront algorithm (per node and phase). The queues are [`RayQueues`];
//! "RayFront" names only the algorithm (`schedule::rayfront`).
//!
//! Invariants:
//! - [`FtbOrder`] ranks cells so that every ray of the phase visits cells in
//!   strictly increasing rank (proved in the module docs of each
//!   constructor, tested exhaustively on small grids);
//! - so when the lowest-ranked queued cell is activated, no ray will ever
//!   enter it again: each cell is activated at most once per front
//!   (thrashless), and each ray's samples are taken in order, so pixels equal
//!   the ray-by-ray renderer's bit for bit.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use glam::{IVec3, UVec3, Vec3};

use crate::camera::{FrameGeometry, Projection, RaySetup};
use crate::cell::{CellGrid, CellId};
use crate::render::cache::IdMap;
use crate::render::kernel::{KernelParams, MarchStats, RayState, Traversal, march};
use crate::render::sample::{PreparedCell, floor_ivec3};

/// Queues at least this long are advanced on rayon when many fronts run at
/// once ([`RayQueues::activate`]).
pub const PARALLEL_QUEUE: usize = 512;

/// A front-to-back rank of cells valid for a set of views.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FtbOrder {
    /// Parallel views whose directions share a sign on every axis (an
    /// octant): along each axis a ray's cell index only moves with the sign,
    /// so the per-axis key `c` (sign +) or `n - 1 - c` (sign -) never
    /// decreases and lexicographic (z, y, x) order of keys is a valid
    /// front-to-back order.
    Octant {
        /// True where the direction is negative.
        flip: [bool; 3],
    },
    /// Views from eyes in one cell slab per axis: a ray from the eye moves
    /// away from the eye's cell index on every axis, so the per-axis key
    /// `|c - e|` never decreases along a ray and their lexicographic order is
    /// valid. Cells mirrored about the eye tie, but no ray visits both.
    Eye {
        /// The eye's cell coordinates, clamped into the grid.
        eye: [u32; 3],
    },
}

impl FtbOrder {
    /// The order for one orthographic direction (voxel space).
    pub fn octant(dir: Vec3) -> FtbOrder {
        FtbOrder::Octant {
            flip: [dir.x < 0.0, dir.y < 0.0, dir.z < 0.0],
        }
    }

    /// The order for a perspective eye at voxel-space position `eye`.
    pub fn eye(eye: Vec3, grid: &CellGrid) -> FtbOrder {
        let c = grid.cell_of_voxel(floor_ivec3(
            eye.clamp(Vec3::splat(-1.0), grid.dims().as_vec3() + 1.0),
        ));
        FtbOrder::Eye { eye: c.to_array() }
    }

    /// The order for a frame.
    pub fn for_frame(geometry: &FrameGeometry, grid: &CellGrid) -> FtbOrder {
        match geometry.projection {
            Projection::Orthographic => FtbOrder::octant(geometry.voxel_forward()),
            Projection::Perspective => FtbOrder::eye(geometry.voxel_eye(), grid),
        }
    }

    /// The rank of cell `c`: smaller is nearer the viewer.
    #[inline]
    pub fn rank(&self, c: UVec3, grid: &CellGrid) -> u64 {
        let n = grid.counts();
        let key = match *self {
            FtbOrder::Octant { flip } => UVec3::new(
                if flip[0] { n.x - 1 - c.x } else { c.x },
                if flip[1] { n.y - 1 - c.y } else { c.y },
                if flip[2] { n.z - 1 - c.z } else { c.z },
            ),
            FtbOrder::Eye { eye } => (c.as_ivec3() - IVec3::from(eye.map(|e| e as i32)))
                .abs()
                .as_uvec3(),
        };
        (u64::from(key.z) * u64::from(n.y) + u64::from(key.y)) * u64::from(n.x) + u64::from(key.x)
    }

    /// Every cell of the grid in front-to-back order (ties by id).
    pub fn sorted_cells(&self, grid: &CellGrid) -> Vec<CellId> {
        let mut ids: Vec<(u64, CellId)> = grid
            .ids()
            .map(|id| (self.rank(grid.coords(id), grid), id))
            .collect();
        ids.sort_unstable();
        ids.into_iter().map(|(_, id)| id).collect()
    }
}

/// One ray of a front.
#[derive(Clone, Copy, Debug)]
pub struct FrontRay {
    /// Geometry.
    pub setup: RaySetup,
    /// Compositing state.
    pub state: RayState,
    /// Caller's tag (pixel index, frame, ...).
    pub tag: u64,
}

/// Rays waiting at cells, activated in front-to-back order.
#[derive(Debug, Default)]
pub struct RayQueues {
    rays: Vec<FrontRay>,
    queues: IdMap<CellId, Vec<u32>>,
    heap: BinaryHeap<Reverse<(u64, CellId)>>,
    spare: Vec<Vec<u32>>,
    /// Ray-list passes: cells activated so far.
    pub activations: u64,
}

impl RayQueues {
    /// An empty front.
    pub fn new() -> RayQueues {
        RayQueues::default()
    }

    /// Adds a ray; it is queued at its first non-empty cell and `true` is
    /// returned, or it is finished at once (it meets no non-empty cell) and
    /// `false` is returned.
    pub fn add(
        &mut self,
        setup: RaySetup,
        tag: u64,
        order: &FtbOrder,
        traversal: &Traversal,
        dt: f32,
        stats: &mut MarchStats,
    ) -> bool {
        let mut state = RayState::start(&setup);
        let idx = self.rays.len() as u32;
        let next = traversal.next_cell(&mut state, &setup, dt, stats);
        self.rays.push(FrontRay { setup, state, tag });
        match next {
            Some((c, id)) => {
                self.enqueue(idx, c, id, order, traversal.grid());
                true
            }
            None => false,
        }
    }

    fn enqueue(&mut self, ray: u32, c: UVec3, id: CellId, order: &FtbOrder, grid: &CellGrid) {
        let queue = self.queues.entry(id).or_insert_with(|| {
            self.heap.push(Reverse((order.rank(c, grid), id)));
            self.spare.pop().unwrap_or_default()
        });
        queue.push(ray);
    }

    /// The next cell to activate (the lowest-ranked cell with rays), without
    /// removing it.
    pub fn peek(&self) -> Option<CellId> {
        self.heap.peek().map(|Reverse((_, id))| *id)
    }

    /// Number of cells with rays waiting.
    pub fn pending_cells(&self) -> usize {
        self.heap.len()
    }

    /// The queued cells in activation order (for prefetching).
    pub fn upcoming(&self, n: usize) -> Vec<CellId> {
        let mut v: Vec<(u64, CellId)> = self.heap.iter().map(|Reverse(x)| *x).collect();
        v.sort_unstable();
        v.into_iter().take(n).map(|(_, id)| id).collect()
    }

    /// Rays waiting at `id`.
    pub fn waiting_at(&self, id: CellId) -> usize {
        self.queues.get(&id).map_or(0, Vec::len)
    }

    /// Activates the next cell with its data: every ray waiting there is
    /// advanced through it with `params[param_of(tag)]` and queued at its
    /// next non-empty cell; rays that finish are pushed to `finished`.
    /// Returns the activated cell, or `None` when the front is done.
    ///
    /// The rays are marched on rayon when at least `parallel_at` wait at
    /// the cell: [`PARALLEL_QUEUE`] for callers that run many fronts at once
    /// (a frame's tiles), fewer for callers that run few (RayFront's batch
    /// of groups), so that one long queue does not leave threads idle. The
    /// front's state and every bit are the same either way.
    #[allow(clippy::too_many_arguments)]
    pub fn activate(
        &mut self,
        cell: &PreparedCell,
        order: &FtbOrder,
        traversal: &Traversal,
        params: &[KernelParams<'_>],
        param_of: impl Fn(u64) -> usize + Sync,
        stats: &mut MarchStats,
        finished: &mut Vec<u32>,
        parallel_at: usize,
    ) -> Option<CellId> {
        let Reverse((_, id)) = self.heap.pop()?;
        debug_assert_eq!(id, cell.id, "activate must be given the peeked cell");
        let mut queue = self.queues.remove(&id).unwrap_or_default();
        self.activations += 1;
        let c = traversal.grid().coords(id);
        if queue.len() >= parallel_at.max(1) {
            self.activate_parallel(
                &queue, c, cell, order, traversal, params, &param_of, stats, finished,
            );
            queue.clear();
            self.spare.push(queue);
            return Some(id);
        }
        for &r in &queue {
            let ray = &mut self.rays[r as usize];
            let setup = ray.setup;
            let p = &params[param_of(ray.tag)];
            if !march(&mut ray.state, &setup, c, cell, traversal, p, stats) {
                finished.push(r);
                continue;
            }
            match traversal.next_cell(&mut ray.state, &setup, p.dt, stats) {
                Some((nc, nid)) => {
                    debug_assert!(
                        order.rank(nc, traversal.grid()) > order.rank(c, traversal.grid())
                    );
                    self.enqueue(r, nc, nid, order, traversal.grid());
                }
                None => finished.push(r),
            }
        }
        queue.clear();
        self.spare.push(queue);
        Some(id)
    }

    /// Advances a long queue on rayon: every ray is independent inside the
    /// cell; re-queueing stays sequential, in queue order, so the front's
    /// state is the same as the sequential path's.
    #[allow(clippy::too_many_arguments)]
    fn activate_parallel(
        &mut self,
        queue: &[u32],
        c: UVec3,
        cell: &PreparedCell,
        order: &FtbOrder,
        traversal: &Traversal,
        params: &[KernelParams<'_>],
        param_of: &(impl Fn(u64) -> usize + Sync),
        stats: &mut MarchStats,
        finished: &mut Vec<u32>,
    ) {
        use rayon::prelude::*;
        let rays = &self.rays;
        type Advanced = (u32, RayState, Option<(UVec3, CellId)>, MarchStats);
        let results: Vec<Advanced> = queue
            .par_iter()
            .map(|&r| {
                let ray = rays[r as usize];
                let mut state = ray.state;
                let mut local = MarchStats::default();
                let p = &params[param_of(ray.tag)];
                let next = if march(&mut state, &ray.setup, c, cell, traversal, p, &mut local) {
                    traversal.next_cell(&mut state, &ray.setup, p.dt, &mut local)
                } else {
                    None
                };
                (r, state, next, local)
            })
            .collect();
        for (r, state, next, local) in results {
            stats.add(&local);
            self.rays[r as usize].state = state;
            match next {
                Some((nc, nid)) => self.enqueue(r, nc, nid, order, traversal.grid()),
                None => finished.push(r),
            }
        }
    }

    /// True when no ray waits at any cell.
    pub fn is_done(&self) -> bool {
        self.heap.is_empty()
    }

    /// All rays, finished or not, in the order added.
    pub fn rays(&self) -> &[FrontRay] {
        &self.rays
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Axis, ViewPath};
    use crate::render::kernel::Traversal;

    /// Every ray of many views visits cells in strictly increasing rank.
    #[test]
    fn ftb_orders_are_valid_for_every_ray() {
        let dims = UVec3::new(40, 33, 27);
        for cell in [4, 7, 16] {
            let grid = CellGrid::new(dims, cell).unwrap();
            let trav = Traversal::new(grid, vec![false; grid.n_cells() as usize]);
            for projection in [Projection::Orthographic, Projection::Perspective] {
                for distance in [0.3f32, 0.9, 2.5] {
                    let path = ViewPath::Orbit {
                        axis: Axis::Y,
                        start_deg: 3.0,
                        step_deg: 37.0,
                        frames: 10,
                        distance,
                        elevation_deg: 29.0,
                    };
                    for cam in path.cameras(dims, Vec3::ONE, projection, 1.0) {
                        let g = FrameGeometry::new(&cam, 23, 19, dims, Vec3::ONE, 0.7).unwrap();
                        let order = FtbOrder::for_frame(&g, &grid);
                        for y in 0..19 {
                            for x in 0..23 {
                                let Some(r) = g.ray(x, y) else { continue };
                                let mut last: Option<(UVec3, u64)> = None;
                                for k in r.k_first..r.k_end {
                                    let c = trav.cell_at(&r, k, g.dt);
                                    let rank = order.rank(c, &grid);
                                    if let Some((lc, lr)) = last
                                        && lc != c
                                    {
                                        assert!(
                                            rank > lr,
                                            "{projection:?} d{distance} cell {cell}: {lc} -> {c}"
                                        );
                                    }
                                    last = Some((c, rank));
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
