//! The shared frame of work of a job: frames, tiles dealt to nodes, home
//! cells placed by rendezvous hashing, and phases.
//!
//! Invariants:
//! - every tile of every frame is owned by exactly one node (proptest);
//! - `Homes::home` is a pure function of (cell, live nodes, seed), and when a
//!   node leaves only the cells it was home to move (rendezvous hashing);
//! - a phase groups consecutive frames that share one front-to-back order
//!   (orthographic: one octant; perspective: one eye cell), so a ray front
//!   over all of them is valid.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::camera::{Camera, FrameGeometry, Projection};
use crate::cell::{CellGrid, CellId};
use crate::job::ResolvedJob;
use crate::render::{RenderError, RenderSettings};
use crate::schedule::auto::{PhaseInputs, plan_phases};
use crate::source::CellSource;
use crate::tf::{Lut, TransferFunction};
use crate::tile::{TileGrid, TileOrder, TileRect};

pub use crate::schedule::auto::Phase;
pub use crate::schedule::params::StripeAxis;
pub use crate::schedule::params::{AlgoParams, SchedulerKind};

/// A node (worker) of the cluster.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct NodeId(pub u32);

impl std::fmt::Display for NodeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "node {}", self.0)
    }
}

/// Home placement by rendezvous (highest-random-weight) hashing.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Homes {
    nodes: Vec<NodeId>,
    seed: u64,
}

/// A 64-bit mix (splitmix64 finaliser).
#[inline]
pub fn mix64(mut x: u64) -> u64 {
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

impl Homes {
    /// Places cells over `nodes` (live nodes, any order) with `seed`.
    pub fn new(nodes: &[NodeId], seed: u64) -> Homes {
        let mut nodes = nodes.to_vec();
        nodes.sort_unstable();
        nodes.dedup();
        Homes { nodes, seed }
    }

    /// The home node of a cell.
    pub fn home(&self, cell: CellId) -> NodeId {
        let base = mix64(self.seed ^ mix64(u64::from(cell.0)));
        *self
            .nodes
            .iter()
            .max_by_key(|n| {
                (
                    mix64(base ^ u64::from(n.0).wrapping_mul(0x9E37_79B9_7F4A_7C15)),
                    n.0,
                )
            })
            .expect("invariant: a cluster has at least one node")
    }

    /// The placement without `lost` (only its cells move).
    pub fn without(&self, lost: NodeId) -> Homes {
        let nodes: Vec<NodeId> = self.nodes.iter().copied().filter(|n| *n != lost).collect();
        Homes {
            nodes,
            seed: self.seed,
        }
    }

    /// The live nodes.
    pub fn nodes(&self) -> &[NodeId] {
        &self.nodes
    }
}

/// Screen regions (tiles, or stripes for CellFlow) and their owners.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TileAssignment {
    /// The regions, indexed by tile number.
    pub tiles: Vec<TileRect>,
    /// The owner of each region.
    pub owners: Vec<NodeId>,
}

impl TileAssignment {
    /// Square tiles dealt cyclically along a Hilbert curve over the tile
    /// grid (the interleaved order of §4.3.1): the tile at position `p` of
    /// the curve goes to node `(p / block) mod N`. Any `N * block`
    /// consecutive positions of the curve are a compact patch of the image
    /// in which every node has `block` tiles, so each node's tiles sample
    /// the whole image evenly. A centred subject therefore loads every node
    /// alike at any node count: no node owns a tile column, as the plain
    /// row-major deal does whenever the blocks per row are a multiple of
    /// the node count, nor a diagonal through the centre, as a row-skewed
    /// deal does. Tile counts differ by at most `block`.
    pub fn balanced(grid: &TileGrid, nodes: &[NodeId], block: u32) -> TileAssignment {
        let block = u64::from(block.max(1));
        let n = nodes.len().max(1) as u64;
        let tiles = grid.tiles();
        let mut owners = vec![nodes[0]; tiles.len()];
        for (p, id) in grid.order(TileOrder::Hilbert).into_iter().enumerate() {
            owners[id.0 as usize] = nodes[((p as u64 / block) % n) as usize];
        }
        TileAssignment { tiles, owners }
    }

    /// Full-width horizontal stripes, `cyclicity` per node, dealt
    /// cyclically (§3.2.2): stripe `s` goes to node `s mod N` (cut into
    /// bands across the width when the rows are too few, see
    /// [`TileAssignment::cyclic_stripes`]).
    pub fn stripes(width: u32, height: u32, nodes: &[NodeId], cyclicity: u32) -> TileAssignment {
        TileAssignment::cyclic_stripes(height, width, nodes, cyclicity, |y0, h, x0, w| {
            (x0, y0, w, h)
        })
    }

    /// Full-height vertical stripes, `cyclicity` per node, dealt
    /// cyclically: stripe `s` (from the left) goes to node `s mod N`. The
    /// seed's 3-D CellFlow for a rotation about the screen's vertical axis
    /// (§3.3, Figs 3.3–3.4): the stripes are parallel to the axis, so as
    /// the view turns, rays of a stripe move into the cells of its ring
    /// neighbours' stripes and cells flow between neighbours. Cut into
    /// bands across the height when the columns are too few (see
    /// [`TileAssignment::cyclic_stripes`]).
    pub fn column_stripes(
        width: u32,
        height: u32,
        nodes: &[NodeId],
        cyclicity: u32,
    ) -> TileAssignment {
        TileAssignment::cyclic_stripes(width, height, nodes, cyclicity, |x0, w, y0, h| {
            (x0, y0, w, h)
        })
    }

    /// Cuts `extent` pixels into `nodes × cyclicity` near-equal stripes
    /// dealt cyclically; `rect(start, len, band_start, band_len)` places a
    /// stripe as (x, y, w, h), the band running along the stripe's length
    /// (`cross` pixels).
    ///
    /// When `extent` has fewer pixels than `nodes × cyclicity`, the stripes
    /// are one pixel wide and too few to balance the nodes (at 128 nodes on
    /// a 256-pixel image a node would own two whole columns). Each is then
    /// cut along its length into `B = ⌈BAND_PIECES × nodes × cyclicity /
    /// extent⌉` bands (at most `cross`), so a node gets about
    /// `BAND_PIECES × cyclicity` pieces. Band `b`'s stripes are dealt with
    /// the ring turned by [`golden_shift`]: stripe `s` of band `b` goes to
    /// node `(s + golden_shift(b, N)) mod N`. Within every band the node
    /// after the owner of stripe `s` owns stripe `s + 1`, so CellFlow's
    /// ring neighbours are the same in every band. The turns are a
    /// low-discrepancy sequence: over the bands, a node's pieces spread
    /// over the whole ring, where equal turns `b × N / B` would put them on
    /// one wrapped diagonal of the image, which an oblique edge of the
    /// subject can load unevenly. At most [`MAX_REGIONS`] regions
    /// (fewer bands where that would be passed).
    fn cyclic_stripes(
        extent: u32,
        cross: u32,
        nodes: &[NodeId],
        cyclicity: u32,
        rect: impl Fn(u32, u32, u32, u32) -> (u32, u32, u32, u32),
    ) -> TileAssignment {
        let n = nodes.len().max(1) as u64;
        let wanted = n * u64::from(cyclicity.max(1));
        let n_stripes = wanted.clamp(1, u64::from(extent.max(1)));
        let bands = if wanted > n_stripes {
            (BAND_PIECES * wanted).div_ceil(n_stripes)
        } else {
            1
        }
        .clamp(1, u64::from(cross.max(1)))
        .min((MAX_REGIONS / n_stripes).max(1));
        let mut tiles = Vec::with_capacity((n_stripes * bands) as usize);
        let mut owners = Vec::with_capacity((n_stripes * bands) as usize);
        for b in 0..bands {
            let c0 = (b * u64::from(cross) / bands) as u32;
            let c1 = ((b + 1) * u64::from(cross) / bands) as u32;
            let shift = golden_shift(b, n);
            for s in 0..n_stripes {
                let a = (s * u64::from(extent) / n_stripes) as u32;
                let e = ((s + 1) * u64::from(extent) / n_stripes) as u32;
                if e > a && c1 > c0 {
                    let (x, y, w, h) = rect(a, e - a, c0, c1 - c0);
                    tiles.push(TileRect {
                        id: crate::tile::TileId(tiles.len() as u32),
                        x,
                        y,
                        w,
                        h,
                    });
                    owners.push(nodes[((s + shift) % n) as usize]);
                }
            }
        }
        TileAssignment { tiles, owners }
    }

    /// CellFlow's stripes for a path: parallel to its rotation axis
    /// ([`StripeAxis::of_path`]).
    pub fn stripes_for(
        axis: StripeAxis,
        width: u32,
        height: u32,
        nodes: &[NodeId],
        cyclicity: u32,
    ) -> TileAssignment {
        match axis {
            StripeAxis::Rows => TileAssignment::stripes(width, height, nodes, cyclicity),
            StripeAxis::Columns => TileAssignment::column_stripes(width, height, nodes, cyclicity),
        }
    }

    /// Indices of the tiles a node owns, in order.
    pub fn tiles_of(&self, node: NodeId) -> Vec<u32> {
        (0..self.tiles.len() as u32)
            .filter(|&i| self.owners[i as usize] == node)
            .collect()
    }

    /// The same regions with `lost`'s tiles dealt cyclically to the others.
    pub fn without(&self, lost: NodeId, live: &[NodeId]) -> TileAssignment {
        let mut next = 0usize;
        let owners = self
            .owners
            .iter()
            .map(|&o| {
                if o == lost {
                    let n = live[next % live.len()];
                    next += 1;
                    n
                } else {
                    o
                }
            })
            .collect();
        TileAssignment {
            tiles: self.tiles.clone(),
            owners,
        }
    }
}

/// Everything every node of a job agrees on.
#[derive(Clone, Debug)]
pub struct JobPlan {
    /// The cell grid.
    pub grid: CellGrid,
    /// Voxel spacing.
    pub spacing: glam::Vec3,
    /// Transfer function.
    pub tf: TransferFunction,
    /// Its lookup table for the job's step.
    pub lut: Arc<Lut>,
    /// Sampling settings.
    pub settings: RenderSettings,
    /// Per-cell emptiness for the transfer function.
    pub empty: Arc<Vec<bool>>,
    /// Cameras of every frame.
    pub cameras: Vec<Camera>,
    /// Ray geometry of every frame.
    pub frames: Vec<FrameGeometry>,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// The edge of the square tiles dealt: the job's tile edge, halved
    /// while the nodes would have too few ([`dealt_tile_size`]).
    pub tile_size: u32,
    /// The nodes, in order.
    pub nodes: Vec<NodeId>,
    /// Home placement.
    pub homes: Homes,
    /// Algorithm parameters.
    pub params: AlgoParams,
    /// Phases in order.
    pub phases: Vec<Phase>,
    /// Square tiles dealt to nodes (ActiveRay, RayFront, baselines).
    pub tiles: TileAssignment,
    /// Stripes dealt to nodes (CellFlow).
    pub stripes: TileAssignment,
}

impl JobPlan {
    /// Plans a resolved job over `nodes`, the cells from `source` (each
    /// cell's conservative value range decides emptiness without loading
    /// voxels). The source must be the job's dataset: a grid of other dims
    /// is an error.
    pub fn for_job(
        job: &ResolvedJob,
        source: &dyn CellSource,
        nodes: &[NodeId],
    ) -> Result<JobPlan, RenderError> {
        let grid = source.grid();
        if grid.dims() != job.dims {
            return Err(RenderError::Settings(format!(
                "the source ({}) has {}x{}x{} voxels but the job was resolved for {}x{}x{}",
                source.describe(),
                grid.dims().x,
                grid.dims().y,
                grid.dims().z,
                job.dims.x,
                job.dims.y,
                job.dims.z
            )));
        }
        JobPlan::new(
            grid,
            job.spacing,
            &|id| source.cell_range(id),
            &job.tf,
            &job.settings,
            &job.cameras,
            job.width,
            job.height,
            job.tile_size,
            nodes,
            job.params.clone(),
        )
    }

    /// Plans a job from its parts: the crate's own tests and the out-of-core
    /// driver's re-planning; everything else plans with [`JobPlan::for_job`].
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        grid: CellGrid,
        spacing: glam::Vec3,
        cell_range: &dyn Fn(CellId) -> crate::volume::ValueRange,
        tf: &TransferFunction,
        settings: &RenderSettings,
        cameras: &[Camera],
        width: u32,
        height: u32,
        tile_size: u32,
        nodes: &[NodeId],
        params: AlgoParams,
    ) -> Result<JobPlan, RenderError> {
        tf.validate()?;
        settings.validate()?;
        if nodes.is_empty() {
            return Err(RenderError::Settings(
                "a job needs at least one node".into(),
            ));
        }
        let lut = Arc::new(Lut::for_settings(tf, settings));
        let empty: Vec<bool> = grid
            .ids()
            .map(|id| lut.is_transparent(cell_range(id)))
            .collect();
        let frames = cameras
            .iter()
            .map(|c| {
                FrameGeometry::new(c, width, height, grid.dims(), spacing, settings.step_voxels)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let tile_size =
            dealt_tile_size(width, height, tile_size, nodes.len(), params.tiles_per_node);
        let tile_grid = TileGrid::new(width, height, tile_size);
        let tiles = TileAssignment::balanced(&tile_grid, nodes, params.tile_block);
        let stripes = TileAssignment::stripes_for(
            StripeAxis::of_path(cameras),
            width,
            height,
            nodes,
            params.stripe_cyclicity,
        );
        let homes = Homes::new(nodes, params.seed);
        let mut plan = JobPlan {
            grid,
            spacing,
            tf: tf.clone(),
            lut,
            settings: settings.clone(),
            empty: Arc::new(empty),
            cameras: cameras.to_vec(),
            frames,
            width,
            height,
            tile_size,
            nodes: nodes.to_vec(),
            homes,
            params,
            phases: Vec::new(),
            tiles,
            stripes,
        };
        plan.phases = plan_phases(&PhaseInputs {
            grid: &plan.grid,
            spacing: plan.spacing,
            cameras: &plan.cameras,
            frames: &plan.frames,
            empty: &plan.empty,
            n_nodes: plan.nodes.len(),
            params: &plan.params,
        });
        Ok(plan)
    }

    /// Bytes a node keeps per prepared cell of this job.
    pub fn cell_bytes(&self) -> u64 {
        crate::schedule::params::prepared_cell_bytes(&self.grid)
    }

    /// The region a finished tile covers: tile `tile` of the stripes or of
    /// the square tiles (as [`Action::TileDone`](crate::schedule::Action) names it).
    pub fn region(&self, stripes: bool, tile: u32) -> TileRect {
        let regions = if stripes { &self.stripes } else { &self.tiles };
        regions.tiles[tile as usize]
    }

    /// The regions an algorithm renders.
    pub fn regions(&self, kind: SchedulerKind) -> &TileAssignment {
        match kind {
            SchedulerKind::CellFlow => &self.stripes,
            _ => &self.tiles,
        }
    }

    /// Whether a cell is empty for the transfer function.
    pub fn is_empty(&self, cell: CellId) -> bool {
        self.empty[cell.0 as usize]
    }

    /// The projection of the job's frames.
    pub fn projection(&self) -> Projection {
        self.frames
            .first()
            .map_or(Projection::Orthographic, |f| f.projection)
    }
}

/// The edge of the square tiles a plan deals to `nodes` nodes: the job's
/// `tile_size` (at least 1), halved down to one pixel while the image has
/// fewer than `per_node` tiles a node and the halved tiles number at most
/// [`MAX_REGIONS`]. With two tiles a node (128 nodes, a 128² image
/// in 8-pixel tiles) one busy tile decides a node's time; the job's tile
/// edge is the coarsest the deal uses, never a finer one it is cut back
/// from. `per_node` 0 keeps the job's edge.
pub fn dealt_tile_size(
    width: u32,
    height: u32,
    tile_size: u32,
    nodes: usize,
    per_node: u32,
) -> u32 {
    let tiles = |t: u32| u64::from(width.div_ceil(t)) * u64::from(height.div_ceil(t));
    let wanted = u64::from(per_node).saturating_mul(nodes as u64);
    let mut t = tile_size.max(1);
    while t > 1 && tiles(t) < wanted && tiles(t / 2) <= MAX_REGIONS {
        t /= 2;
    }
    t
}

/// The most regions a layout makes: [`TileAssignment::cyclic_stripes`]'s
/// bands and [`dealt_tile_size`]'s halvings stop short of it, so a job's
/// cyclicity or tiles per node (bounded on the wire) and its image size
/// cannot make a layout of millions of regions.
pub const MAX_REGIONS: u64 = 1 << 16;

/// Bands each one-pixel stripe is cut into, per stripe a node would have
/// had beyond the pixels there are ([`TileAssignment::cyclic_stripes`]).
/// Measured in the simulator at 128 nodes (`paravol sim run --nodes 128
/// --algorithm cellflow`, docs/simulation.md): with 1, 2, 4 and 8 the
/// nodes' mean busy time over the run was 0.62, 0.82, 0.83 and 0.79 of it
/// on simple128, and 0.84, 0.85, 0.88 and 0.89 on capsid256 (1, 2 and 8
/// with the turn rounded to 0.618 n); with 8, simple128's nodes spent more
/// on padding, whose cells and box tests grow as a node's pieces spread,
/// than they gained in balance.
const BAND_PIECES: u64 = 4;

/// The turn of band `b`'s ring of stripes among `n` nodes: `⌊frac(b / φ)
/// × n⌋`, in 64-bit fixed point so every platform deals alike. Successive
/// turns of the golden ratio's sequence fill `0..n` evenly whatever the
/// number of bands (a low-discrepancy sequence).
fn golden_shift(b: u64, n: u64) -> u64 {
    const INV_PHI: u128 = 0x9E37_79B9_7F4A_7C15;
    let frac = (u128::from(b) * INV_PHI) & u128::from(u64::MAX);
    ((frac * u128::from(n)) >> 64) as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Every tile is assigned exactly once, whatever the deal.
        #[test]
        fn every_tile_owned_once(w in 1u32..200, h in 1u32..200, t in 1u32..40, n in 1u32..9, block in 1u32..5, cyc in 1u32..5) {
            let nodes: Vec<NodeId> = (0..n).map(NodeId).collect();
            for assignment in [
                TileAssignment::balanced(&TileGrid::new(w, h, t), &nodes, block),
                TileAssignment::stripes(w, h, &nodes, cyc),
                TileAssignment::column_stripes(w, h, &nodes, cyc),
            ] {
                let mut seen = vec![0u8; (w * h) as usize];
                for node in &nodes {
                    for i in assignment.tiles_of(*node) {
                        for (x, y) in assignment.tiles[i as usize].pixels() {
                            seen[(y * w + x) as usize] += 1;
                        }
                    }
                }
                prop_assert!(seen.iter().all(|&c| c == 1));
            }
        }

        /// With blocks of one tile the balanced deal never gives a node a
        /// whole tile column (at least two nodes), and node tile counts
        /// differ by at most one block. With larger blocks a node can own a
        /// column: an exhaustive check over this test's ranges found 72
        /// grids with blocks of 2 (the first found 7 x 5 tiles, 2 nodes) and
        /// one with blocks of 3, none with blocks of 1, so the column
        /// property is asserted for blocks of 1 (the default) only.
        #[test]
        fn balanced_deal_owns_no_column(cols in 1u32..40, extra_rows in 1u32..32, n in 2u32..130, block in 1u32..4) {
            let rows = 2 * block + extra_rows;
            let t = 8;
            let grid = TileGrid::new(cols * t, rows * t, t);
            let nodes: Vec<NodeId> = (0..n).map(NodeId).collect();
            let deal = TileAssignment::balanced(&grid, &nodes, block);
            prop_assert_eq!(deal.owners.len(), (cols * rows) as usize);
            for c in 0..cols {
                let first = deal.owners[c as usize];
                let whole = (0..rows).all(|r| deal.owners[(r * cols + c) as usize] == first);
                prop_assert!(block > 1 || !whole, "node {} owns column {}", first.0, c);
            }
            let mut count = vec![0u32; n as usize];
            for o in &deal.owners {
                count[o.0 as usize] += 1;
            }
            let (lo, hi) = (count.iter().min().copied().unwrap_or(0), count.iter().max().copied().unwrap_or(0));
            prop_assert!(hi - lo <= block, "counts {lo}..{hi}");
        }
    }

    /// The dealt tile edge is the job's, halved while the nodes would have
    /// fewer than `per_node` tiles each, never below one pixel nor past
    /// `MAX_REGIONS` tiles; 0 keeps it, and 1 halves only while there are
    /// fewer tiles than nodes.
    #[test]
    fn tiles_are_halved_until_every_node_has_enough() {
        // (width, height, tile, nodes, per node) -> edge
        for (case, edge) in [
            ((128, 128, 8, 128, 16), 2), // 256 tiles, then 1024, then 4096
            ((256, 256, 8, 128, 16), 4), // 1024, then 4096: 32 a node
            ((256, 256, 8, 64, 16), 8),  // 1024: 16 a node already
            ((256, 256, 16, 4, 16), 16),
            ((128, 128, 8, 128, 0), 8),
            ((128, 128, 8, 128, 1), 8), // 256 tiles for 128 nodes
            ((16, 16, 8, 128, 1), 1),   // 4 tiles, then 16, then 64, then 256
            ((30, 20, 7, 8, 16), 1),    // odd edges: 7, 3, 1
            ((4, 4, 8, 100, 16), 1),    // one pixel is the floor
            ((100, 60, 0, 1, 16), 1),
            ((4096, 4096, 64, 1024, 1024), 16), // 65,536 tiles; 8 would make 262,144
        ] {
            let (w, h, t, n, k) = case;
            assert_eq!(dealt_tile_size(w, h, t, n, k), edge, "{case:?}");
        }
        // The halved tiles still cover every pixel once and deal evenly.
        let nodes: Vec<NodeId> = (0..128).map(NodeId).collect();
        let t = dealt_tile_size(128, 128, 8, nodes.len(), 16);
        let deal = TileAssignment::balanced(&TileGrid::new(128, 128, t), &nodes, 1);
        for node in &nodes {
            assert_eq!(deal.tiles_of(*node).len(), 32, "{node}");
        }
    }

    /// One-pixel stripes too few for the nodes are cut into bands: every
    /// node gets about `BAND_PIECES × cyclicity` pieces, and within each
    /// band the owner of stripe `s + 1` is the ring successor of the owner
    /// of stripe `s` (CellFlow's neighbours), for columns and for rows.
    #[test]
    fn narrow_stripes_are_banded_and_keep_the_ring() {
        // Gapped ids: the ring goes by position.
        let nodes: Vec<NodeId> = (0..128).map(|i| NodeId(3 * i + 1)).collect();
        let pos = |id: NodeId| nodes.iter().position(|&x| x == id).unwrap();
        for deal in [
            TileAssignment::column_stripes(256, 200, &nodes, 4),
            TileAssignment::stripes(200, 256, &nodes, 4),
        ] {
            // 256 one-pixel stripes, 8 bands of 25 pixels.
            assert_eq!(deal.tiles.len(), 256 * 8);
            for node in &nodes {
                assert_eq!(deal.tiles_of(*node).len(), 16, "{node}");
            }
            for band in deal.tiles.chunks(256) {
                assert!(band.iter().all(|r| r.w.min(r.h) == 1 && r.w.max(r.h) == 25));
            }
            for (i, pair) in deal
                .owners
                .chunks(256)
                .flat_map(|b| b.windows(2))
                .enumerate()
            {
                assert_eq!((pos(pair[0]) + 1) % 128, pos(pair[1]), "pair {i}");
            }
        }
        // Enough pixels: whole stripes, dealt s mod N as before.
        let deal = TileAssignment::column_stripes(256, 200, &nodes[..64], 4);
        assert_eq!(deal.tiles.len(), 256);
        assert!(deal.tiles.iter().all(|r| r.h == 200));
        assert!((0..256).all(|s| deal.owners[s] == nodes[s % 64]));
    }

    /// A centred subject (a ball, each pixel weighted by its chord) loads
    /// every node alike under CellFlow's column stripes, also where the
    /// pixels are too few for whole stripes: the mean load over the largest
    /// is at least 0.92 up to 128 nodes on a 256-pixel-wide image (0.935 at
    /// 128). Whole one-pixel columns (the deal before bands) gave 0.896 at
    /// 100 nodes and 0.876 at 128, and bands with equal turns `b × N / B`
    /// 0.874 at 128.
    #[test]
    fn column_stripes_load_every_node_alike_for_a_centred_subject() {
        let side = 256u32;
        let (c, r) = (side as f64 / 2.0, 0.4 * side as f64);
        let weight = |x: u32, y: u32| {
            let (x, y) = (x as f64 + 0.5 - c, y as f64 + 0.5 - c);
            let d2 = x * x + y * y;
            if d2 < r * r {
                2.0 * (r * r - d2).sqrt()
            } else {
                0.05
            }
        };
        for n in [2u32, 3, 8, 16, 64, 100, 128] {
            let nodes: Vec<NodeId> = (0..n).map(NodeId).collect();
            let deal = TileAssignment::column_stripes(side, side, &nodes, 4);
            let mut load = vec![0.0f64; n as usize];
            for (rect, o) in deal.tiles.iter().zip(&deal.owners) {
                load[o.0 as usize] += rect.pixels().map(|(x, y)| weight(x, y)).sum::<f64>();
            }
            let mean = load.iter().sum::<f64>() / f64::from(n);
            let max = load.iter().copied().fold(0.0, f64::max);
            assert!(
                mean / max >= 0.92,
                "{n} nodes: mean/max load {:.3}",
                mean / max
            );
        }
    }

    /// However many nodes and however large the cyclicity a peer sends,
    /// the stripes make at most `MAX_REGIONS` regions, and still
    /// cover every pixel once.
    #[test]
    fn stripe_regions_are_bounded() {
        let nodes: Vec<NodeId> = (0..4096).map(NodeId).collect();
        let deal = TileAssignment::column_stripes(4096, 4096, &nodes, 100_000);
        assert!(deal.tiles.len() as u64 <= MAX_REGIONS);
        let pixels: u64 = deal
            .tiles
            .iter()
            .map(|r| u64::from(r.w) * u64::from(r.h))
            .sum();
        assert_eq!(pixels, 4096 * 4096);
    }

    /// The band turns are the golden ratio's sequence: the first are 0,
    /// 0.618 n, 0.236 n, 0.854 n, always below n.
    #[test]
    fn golden_shift_spreads_the_turns() {
        assert_eq!(
            (0..5).map(|b| golden_shift(b, 1000)).collect::<Vec<_>>(),
            [0, 618, 236, 854, 472]
        );
        assert!((0..10_000).all(|b| golden_shift(b, 7) < 7));
    }

    /// Issue 11: a centred subject (a ball, each tile weighted by its chord
    /// through it) loads every node alike: the mean load over the largest
    /// is at least 0.9 on a 32 x 32 tile grid up to 32 nodes, and at least
    /// 0.85 up to 128. The row-skewed deal this replaced gave 0.75 at 32
    /// nodes (a node owned a diagonal through the centre).
    #[test]
    fn balanced_deal_loads_every_node_alike_for_a_centred_subject() {
        let side = 32u32;
        let grid = TileGrid::new(side * 8, side * 8, 8);
        let (c, r) = (side as f64 / 2.0, 0.4 * side as f64);
        let weight = |i: usize| {
            let (x, y) = (
                (i as u32 % side) as f64 + 0.5 - c,
                (i as u32 / side) as f64 + 0.5 - c,
            );
            let d2 = x * x + y * y;
            if d2 < r * r {
                2.0 * (r * r - d2).sqrt()
            } else {
                0.05
            }
        };
        for n in [2u32, 3, 4, 7, 8, 16, 24, 32, 64, 128] {
            let nodes: Vec<NodeId> = (0..n).map(NodeId).collect();
            let deal = TileAssignment::balanced(&grid, &nodes, 1);
            let mut load = vec![0.0f64; n as usize];
            for (i, o) in deal.owners.iter().enumerate() {
                load[o.0 as usize] += weight(i);
            }
            let mean = load.iter().sum::<f64>() / f64::from(n);
            let max = load.iter().copied().fold(0.0, f64::max);
            let want = if n <= 32 { 0.9 } else { 0.85 };
            assert!(
                mean / max >= want,
                "{n} nodes: mean/max load {:.3}",
                mean / max
            );
        }
    }

    /// A plan from a resolved job is the plan of its parts; a source that
    /// is not the job's dataset is refused.
    #[test]
    fn for_job_plans_the_resolved_values() {
        let spec = crate::job::JobSpec::from_toml(
            r#"
[dataset]
scene = "simple"
size = 24
[image]
width = 30
height = 20
[path]
kind = "orbit"
axis = "y"
start_deg = 10.0
step_deg = 40.0
frames = 4
distance = 2.5
[execution]
algorithm = "auto"
tile_size = 8
cell_size = 8
frames_per_phase = 2
"#,
        )
        .unwrap();
        let job = spec.resolve(&crate::job::ScenesOnly).unwrap();
        let source = job.open_source().unwrap();
        let nodes = [NodeId(0), NodeId(1)];
        let plan = JobPlan::for_job(&job, source.as_ref(), &nodes).unwrap();
        let by_parts = JobPlan::new(
            source.grid(),
            job.spacing,
            &|id| source.cell_range(id),
            &job.tf,
            &job.settings,
            &job.cameras,
            job.width,
            job.height,
            job.tile_size,
            &nodes,
            job.params.clone(),
        )
        .unwrap();
        assert_eq!(plan.phases, by_parts.phases);
        assert_eq!(plan.tiles, by_parts.tiles);
        assert_eq!(plan.stripes, by_parts.stripes);
        assert_eq!(plan.empty, by_parts.empty);
        // 12 tiles of 8 pixels are 6 a node, below the default 32: the
        // plan deals 2-pixel tiles (150, 75 a node; 4-pixel tiles would be
        // 40); 0 keeps the job's edge.
        assert_eq!((plan.width, plan.height, plan.tile_size), (30, 20, 2));
        assert_eq!(plan.tiles.tiles.len(), 150);
        let mut exact = job.clone();
        exact.params.tiles_per_node = 0;
        let exact = JobPlan::for_job(&exact, source.as_ref(), &nodes).unwrap();
        assert_eq!((exact.tile_size, exact.tiles.tiles.len()), (8, 12));
        assert_eq!(plan.cameras, job.cameras);
        assert!(plan.phases.iter().all(|p| p.frames.len() <= 2));

        let other =
            crate::scene::SceneSource::new(crate::scene::make_scene("simple", 32).unwrap(), 8)
                .unwrap();
        let e = JobPlan::for_job(&job, &other, &nodes)
            .unwrap_err()
            .to_string();
        assert!(e.contains("was resolved for"), "{e}");
    }

    #[test]
    fn rendezvous_moves_only_the_lost_nodes_cells() {
        let nodes: Vec<NodeId> = (0..7).map(NodeId).collect();
        let homes = Homes::new(&nodes, 42);
        let after = homes.without(NodeId(3));
        let mut per_node = [0u32; 7];
        for c in 0..5000 {
            let id = CellId(c);
            let h = homes.home(id);
            per_node[h.0 as usize] += 1;
            if h != NodeId(3) {
                assert_eq!(after.home(id), h, "a cell of a live node moved");
            } else {
                assert_ne!(after.home(id), NodeId(3));
            }
        }
        // Pseudo-random placement is roughly even.
        assert!(
            per_node.iter().all(|&c| (500..930).contains(&c)),
            "{per_node:?}"
        );
    }
}
