//! What a phase's algorithm sees and reports: its [`Ctx`] (the node, the
//! plan, the cell layer, the counters), the [`Work`] a chunk did, and the
//! per-node counters.
//!
//! Invariants:
//! - an algorithm reaches cells only through `Ctx::cells`, so the cell
//!   layer's budget and directory hold whatever the algorithm does;
//! - a poll does about `Ctx::budget` units of [`Work::units`] and then
//!   returns (it may overshoot by one indivisible step: one ray through its
//!   held cells, one ray group through one cell), so a node handles its
//!   messages at least once per bounded chunk.

use serde::{Deserialize, Serialize};

use crate::render::kernel::{MarchStats, Traversal};
use crate::schedule::cells::{CellManager, CellStats};
use crate::schedule::params::SchedulerKind;
use crate::schedule::plan::{JobPlan, NodeId};

/// Work units per poll by default: about 1 ms of marching on the
/// development machine (a composited sample costs ~45 ns, `sim calibrate`).
pub const DEFAULT_POLL_WORK: u64 = 16_384;

/// Work units one ray set-up counts as (151 ns against ~45 ns a sample).
pub const RAY_UNITS: u64 = 4;

/// Work units one planning-walk step counts as (93 ns).
pub const WALK_UNITS: u64 = 2;

/// The work one poll did, for the simulator's cost model.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Work {
    /// Kernel counters.
    pub march: MarchStats,
    /// Rays set up.
    pub rays: u64,
    /// Ray-cell steps walked to plan fetches (FTBL, padding), without sampling.
    pub walked: u64,
}

impl Work {
    /// The size of this work in budget units (about one sample each): what
    /// bounds a poll.
    pub fn units(&self) -> u64 {
        self.march.samples + self.march.segments + RAY_UNITS * self.rays + WALK_UNITS * self.walked
    }

    /// Adds another amount of work.
    pub fn add(&mut self, o: &Work) {
        self.march.add(&o.march);
        self.rays += o.rays;
        self.walked += o.walked;
    }
}

/// What a phase's algorithm reports from a poll.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PhasePoll {
    /// Work was done.
    Worked(Work),
    /// Waiting for cells.
    Blocked,
    /// The phase is finished on this node.
    Finished,
}

/// Per-node counters (issue #3's list).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct NodeStats {
    /// Cell traffic.
    pub cells: CellStats,
    /// Kernel counters.
    pub work: Work,
    /// Passes over the ray list (ActiveRay) or cell activations (RayFront).
    pub ray_list_passes: u64,
    /// Rays postponed for a missing cell.
    pub postponed_rays: u64,
    /// Cells fetched (requested) per phase.
    pub fetched_per_phase: Vec<u64>,
    /// Distinct non-home cells each phase needed (RayFront's FTBL).
    pub needed_per_phase: Vec<u64>,
    /// Distinct cells (home or not) of each phase's FTBL not held when the
    /// phase started: what it must fetch or load (RayFront).
    pub ftbl_per_phase: Vec<u64>,
    /// Cells received for each phase (from homes and ring neighbours; a cell
    /// asked for ahead of its phase counts for that phase).
    #[serde(default)]
    pub received_per_phase: Vec<u64>,
    /// Cells fetched on demand inside a phase (CellFlow: must be 0 on a
    /// smooth path).
    pub demand_fetches: u64,
    /// Remote cells asked for by each frame's rays (ActiveRay), in the
    /// order the frames finished (oldest first).
    pub fetched_per_frame: Vec<u64>,
    /// Frames ActiveRay opened while an older frame's rays were still
    /// waiting for cells (its look-ahead).
    #[serde(default)]
    pub frames_opened_early: u64,
    /// Algorithm of each phase.
    pub algorithms: Vec<SchedulerKind>,
}

/// Context handed to a phase's algorithm.
#[derive(Debug)]
pub struct Ctx<'a> {
    /// This node.
    pub me: NodeId,
    /// The job.
    pub plan: &'a JobPlan,
    /// Ray traversal tables.
    pub traversal: &'a Traversal,
    /// Cells.
    pub cells: &'a mut CellManager,
    /// Counters.
    pub stats: &'a mut NodeStats,
    /// Work units a poll may do ([`Work::units`]), over every lane.
    pub budget: u64,
    /// Threads marching this node's rays: batches of rays are this many
    /// times `rays_per_chunk`.
    pub lanes: u32,
}
