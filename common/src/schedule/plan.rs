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
use crate::render::front::FtbOrder;
use crate::render::{RenderError, RenderSettings};
use crate::tf::{Lut, TransferFunction};
use crate::tile::{TileGrid, TileRect};

/// A node (worker) of the cluster.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct NodeId(pub u32);

impl std::fmt::Display for NodeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "node {}", self.0)
    }
}

/// Which scheduling algorithm renders a phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SchedulerKind {
    /// Choose per phase (§7.1).
    #[default]
    Auto,
    /// CellFlow (§3): stripes, padding, ring-neighbour prefetch.
    CellFlow,
    /// ActiveRay (§4): cache-only memory with a distributed directory.
    ActiveRay,
    /// RayFront (§5): thrashless front-to-back cell activation.
    RayFront,
    /// Baseline: scan-line pixel order with an LRU demand cache.
    Scanline,
    /// Baseline: spiral pixel order with an LRU demand cache.
    Spiral,
    /// Baseline: Hilbert pixel order with an LRU demand cache.
    Hilbert,
}

impl SchedulerKind {
    /// The lowercase name.
    pub fn name(self) -> &'static str {
        match self {
            SchedulerKind::Auto => "auto",
            SchedulerKind::CellFlow => "cellflow",
            SchedulerKind::ActiveRay => "activeray",
            SchedulerKind::RayFront => "rayfront",
            SchedulerKind::Scanline => "scanline",
            SchedulerKind::Spiral => "spiral",
            SchedulerKind::Hilbert => "hilbert",
        }
    }

    /// Parses a name.
    pub fn parse(s: &str) -> Option<SchedulerKind> {
        [
            SchedulerKind::Auto,
            SchedulerKind::CellFlow,
            SchedulerKind::ActiveRay,
            SchedulerKind::RayFront,
            SchedulerKind::Scanline,
            SchedulerKind::Spiral,
            SchedulerKind::Hilbert,
        ]
        .into_iter()
        .find(|k| k.name() == s)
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
    /// Square tiles dealt block-cyclically: runs of `block` consecutive
    /// tiles (row-major) go to one node, nodes taken in turn (§4.3.1).
    pub fn block_cyclic(grid: &TileGrid, nodes: &[NodeId], block: u32) -> TileAssignment {
        let block = block.max(1) as usize;
        let tiles = grid.tiles();
        let owners = (0..tiles.len())
            .map(|i| nodes[(i / block) % nodes.len()])
            .collect();
        TileAssignment { tiles, owners }
    }

    /// Full-width horizontal stripes, `cyclicity` per node, dealt
    /// cyclically (§3.2.2): stripe `s` goes to node `s mod N`.
    pub fn stripes(width: u32, height: u32, nodes: &[NodeId], cyclicity: u32) -> TileAssignment {
        let n_stripes = (nodes.len() as u32 * cyclicity.max(1)).clamp(1, height.max(1));
        let mut tiles = Vec::with_capacity(n_stripes as usize);
        let mut owners = Vec::with_capacity(n_stripes as usize);
        for s in 0..n_stripes {
            let y0 = (u64::from(s) * u64::from(height) / u64::from(n_stripes)) as u32;
            let y1 = (u64::from(s + 1) * u64::from(height) / u64::from(n_stripes)) as u32;
            if y1 > y0 {
                tiles.push(TileRect {
                    id: crate::tile::TileId(tiles.len() as u32),
                    x: 0,
                    y: y0,
                    w: width,
                    h: y1 - y0,
                });
                owners.push(nodes[s as usize % nodes.len()]);
            }
        }
        TileAssignment { tiles, owners }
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

/// Consecutive frames rendered together.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Phase {
    /// Phase number.
    pub index: u32,
    /// Frame numbers, ascending.
    pub frames: Vec<u32>,
    /// The front-to-back order every frame of the phase shares.
    #[serde(skip)]
    pub order: Option<FtbOrder>,
    /// The algorithm that renders it.
    pub algorithm: SchedulerKind,
    /// Why that algorithm (for `auto`).
    pub reason: String,
    /// True when the phase starts with an abrupt jump of the camera.
    pub jump: bool,
}

/// Parameters of the algorithms.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlgoParams {
    /// Algorithm (or auto).
    pub kind: SchedulerKind,
    /// Most frames rendered in one phase.
    pub frames_per_phase: u32,
    /// RayFront prefetch window: non-home cells requested ahead.
    pub prefetch_window: u32,
    /// Cache budget per node, bytes.
    pub cache_bytes: u64,
    /// Tiles per block of the block-cyclic deal.
    pub tile_block: u32,
    /// CellFlow stripes per node.
    pub stripe_cyclicity: u32,
    /// Rays per ActiveRay work chunk (messages are handled between chunks).
    pub rays_per_chunk: u32,
    /// Angle between consecutive view directions (degrees) above which the
    /// camera is said to jump.
    pub jump_degrees: f32,
    /// Seed of the home placement.
    pub seed: u64,
}

impl Default for AlgoParams {
    fn default() -> AlgoParams {
        AlgoParams {
            kind: SchedulerKind::Auto,
            frames_per_phase: 10,
            prefetch_window: 4,
            cache_bytes: 64 << 20,
            tile_block: 1,
            stripe_cyclicity: 4,
            rays_per_chunk: 16,
            jump_degrees: 15.0,
            seed: 0x5eed,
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
    /// Tile edge.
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
    /// Plans a job. `cell_range` gives each cell's conservative value range
    /// (from the source) so emptiness is known without loading voxels.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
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
        let lut = Arc::new(Lut::new(tf, settings.step_voxels));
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
        let tile_grid = TileGrid::new(width, height, tile_size.max(1));
        let tiles = TileAssignment::block_cyclic(&tile_grid, nodes, params.tile_block);
        let stripes = TileAssignment::stripes(width, height, nodes, params.stripe_cyclicity);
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
            tile_size: tile_size.max(1),
            nodes: nodes.to_vec(),
            homes,
            params,
            phases: Vec::new(),
            tiles,
            stripes,
        };
        plan.phases = super::auto::plan_phases(&plan);
        Ok(plan)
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
                TileAssignment::block_cyclic(&TileGrid::new(w, h, t), &nodes, block),
                TileAssignment::stripes(w, h, &nodes, cyc),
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
