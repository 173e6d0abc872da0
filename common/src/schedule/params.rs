//! The knobs of the scheduling algorithms: which algorithm ([`SchedulerKind`])
//! and its parameters ([`AlgoParams`]). A leaf module: the job model and the
//! planner both read it, and it reads neither.
//!
//! Invariant: no parameter changes a pixel; they change only the order of
//! work, where cells live and what travels.

use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::cell::CellGrid;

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

/// The default of [`AlgoParams::tiles_per_node`]. Measured in the simulator
/// (`paravol sim run --seed-setting --tile <t> --tiles-per-node 0`, ms per
/// frame, docs/simulation.md): at 128 nodes capsid256's ActiveRay frame was
/// fastest with 4-pixel tiles and simple128's with 2-pixel ones (32 a node
/// each; capsid256's 2-pixel tiles took 4.7x as long, every node then
/// needing most of the volume); at 64 nodes simple128 took 20.3 ms with
/// 2-pixel tiles (64 a node) against 24.2 with 4, and capsid256 210.3 with
/// 4-pixel tiles (64 a node) against 207.2 with 8 (16 a node).
pub const DEFAULT_TILES_PER_NODE: u32 = 32;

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
    /// Consecutive tiles of the Hilbert curve dealt to one node (the
    /// block of the cyclic deal, `TileAssignment::balanced`).
    pub tile_block: u32,
    /// The fewest square tiles a node should be dealt: the plan halves the
    /// job's tile edge (down to one pixel) while the image has fewer tiles
    /// than this many per node (`plan::dealt_tile_size`). 0 deals the job's
    /// tiles as they are.
    pub tiles_per_node: u32,
    /// CellFlow stripes per node.
    pub stripe_cyclicity: u32,
    /// The most rays a lane marches in one batch of owned rays (ActiveRay,
    /// CellFlow, the baselines); a batch is as large as the poll budget left
    /// pays for, up to this (`rays::batch_len`).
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
            tiles_per_node: DEFAULT_TILES_PER_NODE,
            stripe_cyclicity: 4,
            rays_per_chunk: 64,
            jump_degrees: 15.0,
            seed: 0x5eed,
        }
    }
}

/// Bytes a node keeps per prepared cell of `grid` (the f32 block with its
/// apron, plus bookkeeping): the unit of `AlgoParams::cache_bytes`.
pub fn prepared_cell_bytes(grid: &CellGrid) -> u64 {
    let side = u64::from(grid.block_side());
    side * side * side * 4 + 256
}

/// Which way CellFlow's stripes run: parallel to the axis the view turns
/// about (§3.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StripeAxis {
    /// Full-width rows: the view turns about the screen's horizontal axis
    /// (or does not turn, or rolls about the view direction).
    Rows,
    /// Full-height columns: the view turns about the screen's vertical
    /// axis (an orbit about y with y up).
    Columns,
}

impl StripeAxis {
    /// The orientation for a path: the rotation axis of each pair of
    /// consecutive view directions (their cross product) is compared with
    /// the first camera's screen axes; columns when it lies mostly along
    /// the screen's vertical, rows otherwise.
    pub fn of_path(cameras: &[Camera]) -> StripeAxis {
        let (mut along_up, mut along_right) = (0.0f32, 0.0f32);
        for pair in cameras.windows(2) {
            let (f0, right, up) = pair[0].basis();
            let (f1, _, _) = pair[1].basis();
            let axis = f0.cross(f1);
            along_up += axis.dot(up).abs();
            along_right += axis.dot(right).abs();
        }
        if along_up > along_right {
            StripeAxis::Columns
        } else {
            StripeAxis::Rows
        }
    }

    /// Why this orientation, for `auto`'s reason.
    pub fn why(self) -> &'static str {
        match self {
            StripeAxis::Columns => {
                "the view turns about the screen's vertical axis, so the stripes are vertical and cells flow between ring neighbours"
            }
            StripeAxis::Rows => {
                "the view turns about the screen's horizontal axis (or not at all), so row stripes are parallel to it"
            }
        }
    }
}
