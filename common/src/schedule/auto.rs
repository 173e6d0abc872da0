//! Phases and the `auto` choice of algorithm per phase (§7.1).
//!
//! A new phase starts when the front-to-back order changes, when the camera
//! jumps (the view direction turns by more than `jump_degrees` between two
//! frames, or the eye moves by more than a quarter of the bounding radius),
//! or when `frames_per_phase` frames are collected.
//!
//! `auto` picks, per phase, from the path and the memory, as §7.1 suggests:
//! - the working set of a node is larger than its cache → RayFront, which
//!   is thrashless whatever the cache;
//! - the phase starts with a jump → ActiveRay, whose ray list hides the
//!   latency of the unexpected cells;
//! - a smooth known path whose padding fits the cache → CellFlow;
//! - otherwise RayFront.
//!
//! Invariant: the choice never changes a pixel; it is logged with its reason
//! and recorded in the phase.

use serde::{Deserialize, Serialize};

use crate::camera::{Camera, FrameGeometry, Projection};
use crate::cell::CellGrid;
use crate::render::front::FtbOrder;
use crate::schedule::params::{AlgoParams, SchedulerKind};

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

/// What the phase planner reads of a job (the parts of a plan that exist
/// before its phases).
#[derive(Clone, Copy, Debug)]
pub struct PhaseInputs<'a> {
    /// The cell grid.
    pub grid: &'a CellGrid,
    /// Voxel spacing.
    pub spacing: glam::Vec3,
    /// Cameras of every frame.
    pub cameras: &'a [Camera],
    /// Ray geometry of every frame.
    pub frames: &'a [FrameGeometry],
    /// Per-cell emptiness for the transfer function.
    pub empty: &'a [bool],
    /// Number of nodes.
    pub n_nodes: usize,
    /// Algorithm parameters.
    pub params: &'a AlgoParams,
}

/// Splits the frames into phases and chooses each phase's algorithm.
pub fn plan_phases(plan: &PhaseInputs<'_>) -> Vec<Phase> {
    let params = plan.params;
    let fpp = params.frames_per_phase.max(1) as usize;
    let radius = crate::camera::bounding_radius(plan.grid.dims(), plan.spacing);
    let mut phases: Vec<Phase> = Vec::new();
    let mut current: Vec<u32> = Vec::new();
    let mut current_order: Option<FtbOrder> = None;
    let mut current_jump = false;
    for (i, g) in plan.frames.iter().enumerate() {
        let order = FtbOrder::for_frame(g, plan.grid);
        let jump = i > 0 && {
            let prev = &plan.cameras[i - 1];
            let cam = &plan.cameras[i];
            let a = (prev.target - prev.eye).normalize_or_zero();
            let b = (cam.target - cam.eye).normalize_or_zero();
            let angle = a.dot(b).clamp(-1.0, 1.0).acos().to_degrees();
            angle > params.jump_degrees || prev.eye.distance(cam.eye) > 0.25 * radius * 2.5
        };
        let split = current_order.is_some_and(|o| o != order) || current.len() >= fpp || jump;
        if split && !current.is_empty() {
            phases.push(Phase {
                index: phases.len() as u32,
                frames: std::mem::take(&mut current),
                order: current_order,
                algorithm: params.kind,
                reason: String::new(),
                jump: current_jump,
            });
            current_jump = jump;
        } else if current.is_empty() {
            current_jump = jump;
        }
        current.push(i as u32);
        current_order = Some(order);
    }
    if !current.is_empty() {
        phases.push(Phase {
            index: phases.len() as u32,
            frames: current,
            order: current_order,
            algorithm: params.kind,
            reason: String::new(),
            jump: current_jump,
        });
    }
    let non_empty = plan.empty.iter().filter(|e| !**e).count() as u64;
    let cell_bytes = crate::schedule::params::prepared_cell_bytes(plan.grid);
    // With tiles dealt cyclically every node sees nearly every visible cell.
    let working_set = non_empty * cell_bytes;
    let padding = working_set.div_ceil(plan.n_nodes as u64).saturating_mul(2);
    let budget = params.cache_bytes;
    let projection = plan
        .frames
        .first()
        .map_or(Projection::Orthographic, |f| f.projection);
    for phase in &mut phases {
        if params.kind == SchedulerKind::CellFlow {
            phase.reason = format!(
                "chosen by the job; {}",
                crate::schedule::params::StripeAxis::of_path(plan.cameras).why()
            );
            continue;
        }
        if params.kind != SchedulerKind::Auto {
            phase.reason = "chosen by the job".into();
            continue;
        }
        let (algorithm, reason) = if working_set > budget {
            (
                SchedulerKind::RayFront,
                format!(
                    "working set {:.1} MiB exceeds the {:.1} MiB cache: RayFront stays thrashless",
                    working_set as f64 / 1048576.0,
                    budget as f64 / 1048576.0
                ),
            )
        } else if phase.jump {
            (
                SchedulerKind::ActiveRay,
                "the camera jumps into this phase: ActiveRay hides the latency of unexpected cells"
                    .into(),
            )
        } else if padding <= budget && projection == Projection::Orthographic {
            (
                SchedulerKind::CellFlow,
                format!(
                    "smooth known path and the padding ({:.1} MiB) fits the cache: CellFlow prefetches from neighbours; {}",
                    padding as f64 / 1048576.0,
                    crate::schedule::params::StripeAxis::of_path(plan.cameras).why()
                ),
            )
        } else {
            (
                SchedulerKind::RayFront,
                "smooth path: RayFront prefetches in front-to-back order".into(),
            )
        };
        tracing::info!(phase = phase.index, frames = phase.frames.len(), algorithm = algorithm.name(), %reason, "auto chose");
        phase.algorithm = algorithm;
        phase.reason = reason;
    }
    phases
}
