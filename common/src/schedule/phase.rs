//! What a phase's algorithm sees and reports: its [`Ctx`] (the node, the
//! plan, the cell layer, the counters), the [`Work`] a chunk did, and the
//! per-node counters.
//!
//! Invariant: an algorithm reaches cells only through `Ctx::cells`, so the
//! cell layer's budget and directory hold whatever the algorithm does.

use serde::{Deserialize, Serialize};

use crate::render::kernel::{MarchStats, Traversal};
use crate::schedule::cells::{CellManager, CellStats};
use crate::schedule::params::SchedulerKind;
use crate::schedule::plan::{JobPlan, NodeId};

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
    /// Cells fetched on demand inside a phase (CellFlow: must be 0 on a
    /// smooth path).
    pub demand_fetches: u64,
    /// Cells fetched per frame (ActiveRay, which renders frame by frame).
    pub fetched_per_frame: Vec<u64>,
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
}
