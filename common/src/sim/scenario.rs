//! The simulator's scenarios: one simulated job described by plain values
//! (the seed's settings by default), turned into a [`JobSpec`], resolved
//! once and planned with [`JobPlan::for_job`] like every other front end.
//!
//! Invariants:
//! - a scenario's job goes through `JobSpec::resolve`, so its defaults and
//!   limits are the job model's; only what a spec cannot say (a path cut to
//!   its frame count, cells that travel raw) is applied after resolving;
//! - the serialised form of [`Scenario`] is part of `paravol sim figures`'
//!   JSON: its field names and order are stable.

use std::sync::Arc;

use serde::Serialize;

use crate::camera::{Axis, DEFAULT_ORBIT_DISTANCE, Keyframe, Projection, ViewPath};
use crate::cell::CellGrid;
use crate::job::{
    ByteSize, CameraSpec, DatasetSpec, ExecutionSpec, ImageSpec, JobSpec, ResolvedJob,
    SamplingSpec, TfSpec,
};
use crate::render::sample::Interp;
use crate::render::{DEFAULT_EARLY_TERMINATION, DEFAULT_STEP};
use crate::schedule::params::prepared_cell_bytes;
use crate::schedule::{JobPlan, NodeId, SchedulerKind};
use crate::sim::{CostModel, NetworkConfig, SimConfig, SimError, SimResult, simulate};
use crate::tf::TransferFunction;

/// Nanoseconds to copy one cell in memory on the development machine (the
/// load and receive cost of a scenario whose cells travel raw).
pub const CELL_COPY_NS: f64 = 2_000.0;

/// The zoom that shows one pixel per voxel when the image side is the
/// volume side (the default framing shows 1.02 volume sides), as the seed's
/// screens (Table 3.1).
pub const ONE_PIXEL_PER_VOXEL_ZOOM: f32 = 1.02;

/// The capsid/simple transfer function with opacity `alpha` per occupied
/// voxel, coloured from half `colour` (value 0) to `colour` (value 255).
pub fn seed_tf(alpha: f32, colour: [f32; 3]) -> TransferFunction {
    TransferFunction {
        opacity: vec![[0.0, 0.0], [40.0, 0.0], [128.0, alpha], [255.0, alpha]],
        color: vec![
            [0.0, colour[0] * 0.5, colour[1] * 0.5, colour[2] * 0.5],
            [255.0, colour[0], colour[1], colour[2]],
        ],
    }
}

/// One simulated job, described by plain values.
#[derive(Debug, Clone, Serialize)]
pub struct Scenario {
    /// Built-in scene.
    pub scene: String,
    /// Scene size, voxels along the longest axis.
    pub size: u32,
    /// Cell edge, voxels.
    pub cell: u32,
    /// Image side, pixels (square images).
    pub image: u32,
    /// Frames.
    pub frames: u32,
    /// Degrees between frames.
    pub step_deg: f32,
    /// Jump to a new view every this many frames (0: a smooth orbit).
    pub jump_every: u32,
    /// Opacity per occupied voxel.
    pub alpha: f32,
    /// Interpolation.
    pub interp: Interp,
    /// Gradient shading.
    pub shading: bool,
    /// Tile edge, pixels.
    pub tile: u32,
    /// The fewest tiles a node is dealt (`execution.tiles_per_node`: the
    /// edge is halved until each node has this many; 0 keeps `tile`).
    pub tiles_per_node: u32,
    /// Nodes.
    pub nodes: u32,
    /// Algorithm.
    pub algorithm: SchedulerKind,
    /// Frames per phase.
    pub frames_per_phase: u32,
    /// RayFront prefetch window.
    pub prefetch: u32,
    /// Cache per node, bytes.
    pub cache_bytes: u64,
    /// Network preset (see [`NetworkConfig::PRESETS`]).
    pub network: String,
    /// Multiplies every compute cost.
    pub slowdown: f64,
    /// Cells live in memory at their homes and travel raw, as in the seed:
    /// loading and receiving a cell cost a memory copy, not a store read and
    /// a decompression.
    pub copy_cells: bool,
}

impl Scenario {
    /// The seed's setting for a scene (Table 3.1): nearest, no shading,
    /// opacity 0.01, one pixel per voxel, 8x8 tiles.
    pub fn seed(scene: &str, size: u32, cell: u32) -> Scenario {
        Scenario {
            scene: scene.to_string(),
            size,
            cell,
            image: size,
            frames: 30,
            step_deg: 1.0,
            jump_every: 0,
            alpha: 0.01,
            interp: Interp::Nearest,
            shading: false,
            tile: 8,
            tiles_per_node: crate::schedule::params::DEFAULT_TILES_PER_NODE,
            nodes: 1,
            algorithm: SchedulerKind::RayFront,
            frames_per_phase: 10,
            prefetch: 4,
            cache_bytes: 1 << 30,
            network: "t3d".into(),
            slowdown: 1.0,
            copy_cells: true,
        }
    }

    /// The scenario's transfer function: opacity `alpha` above value 128.
    pub fn tf(&self) -> TransferFunction {
        TransferFunction {
            opacity: vec![
                [0.0, 0.0],
                [40.0, 0.0],
                [128.0, self.alpha],
                [255.0, self.alpha],
            ],
            color: vec![[0.0, 0.3, 0.5, 1.0], [255.0, 1.0, 1.0, 1.0]],
        }
    }

    /// The camera path: an orbit about y from 5°, or smooth runs of
    /// `jump_every` frames each from a new direction (a path of at least
    /// `frames` frames; [`Scenario::resolve`] cuts it).
    pub fn path(&self) -> ViewPath {
        if self.jump_every == 0 {
            return ViewPath::Orbit {
                axis: Axis::Y,
                start_deg: 5.0,
                step_deg: self.step_deg,
                frames: self.frames,
                distance: DEFAULT_ORBIT_DISTANCE,
                elevation_deg: 0.0,
            };
        }
        let mut keys = Vec::new();
        let mut frames_left = self.frames;
        let mut k = 0u32;
        while frames_left > 0 {
            let run = self.jump_every.min(frames_left);
            let a = (37.0 + 113.0 * k as f32).to_radians();
            let b = (f32::from((k % 5) as u8) * 13.0 - 20.0).to_radians();
            let eye = |t: f32| {
                let a = a + (self.step_deg * t).to_radians();
                [
                    a.sin() * b.cos() * DEFAULT_ORBIT_DISTANCE,
                    b.sin() * DEFAULT_ORBIT_DISTANCE,
                    a.cos() * b.cos() * DEFAULT_ORBIT_DISTANCE,
                ]
            };
            keys.push(Keyframe {
                eye: eye(0.0),
                target: [0.0; 3],
                up: [0.0, 1.0, 0.0],
                frames: run.max(2) - 1,
                jump: false,
            });
            keys.push(Keyframe {
                eye: eye((run.max(2) - 1) as f32),
                target: [0.0; 3],
                up: [0.0, 1.0, 0.0],
                frames: 1,
                jump: true,
            });
            frames_left -= run;
            k += 1;
        }
        ViewPath::Keyframes { keys }
    }

    /// The scenario as a job spec.
    pub fn spec(&self) -> JobSpec {
        let tf = self.tf();
        JobSpec {
            name: None,
            dataset: DatasetSpec {
                scene: Some(self.scene.clone()),
                size: Some(self.size),
                store: None,
                file: None,
            },
            transfer_function: Some(TfSpec {
                preset: None,
                opacity: Some(tf.opacity),
                color: Some(tf.color),
            }),
            image: ImageSpec {
                width: self.image,
                height: self.image,
            },
            camera: CameraSpec {
                projection: Projection::Orthographic,
                zoom: ONE_PIXEL_PER_VOXEL_ZOOM,
                // One pixel per voxel, the view the figures were measured in.
                framing: crate::camera::Framing::HalfExtent,
            },
            path: self.path(),
            sampling: SamplingSpec {
                interp: self.interp,
                step: DEFAULT_STEP,
                shading: self.shading,
                early_termination: DEFAULT_EARLY_TERMINATION,
                quality: crate::render::Quality::Exact,
            },
            execution: ExecutionSpec {
                algorithm: self.algorithm,
                tile_size: self.tile,
                tiles_per_node: self.tiles_per_node,
                cell_size: Some(self.cell),
                cache_per_worker: ByteSize(self.cache_bytes),
                frames_per_phase: self.frames_per_phase,
                prefetch_window: self.prefetch,
                ..ExecutionSpec::default()
            },
        }
    }

    /// The resolved job (a built-in scene: no data root is read).
    pub fn resolve(&self) -> Result<ResolvedJob, SimError> {
        let mut job = self.spec().resolve(&crate::job::ScenesOnly)?;
        job.cameras.truncate(self.frames as usize);
        Ok(job)
    }

    /// Simulates the scenario with the compute model `cost` (its cell costs
    /// replaced by [`CELL_COPY_NS`] when cells travel raw).
    pub fn run(&self, cost: &CostModel) -> Result<SimResult, SimError> {
        let job = self.resolve()?;
        let source = job.open_source()?;
        let nodes: Vec<NodeId> = (0..self.nodes).map(NodeId).collect();
        let plan = JobPlan::for_job(&job, source.as_ref(), &nodes)?;
        let network =
            NetworkConfig::preset(&self.network).ok_or_else(|| SimError::UnknownNetwork {
                name: self.network.clone(),
                known: NetworkConfig::PRESETS.join(", "),
            })?;
        let cell_cost = |measured: f64| {
            if self.copy_cells {
                CELL_COPY_NS
            } else {
                measured
            }
        };
        let config = SimConfig {
            network,
            cost: CostModel {
                slowdown: self.slowdown,
                ns_per_cell_load: cell_cost(cost.ns_per_cell_load),
                ns_per_cell_receive: cell_cost(cost.ns_per_cell_receive),
                ..cost.clone()
            },
            check_invariants: false,
            lanes: 1,
        };
        simulate(Arc::new(plan), source.as_ref(), &config)
    }

    /// Bytes of the whole volume as nodes hold cells (every cell, empty
    /// or not, as the seed's CS counts it: CS = total cache / volume).
    pub fn volume_bytes(&self) -> Result<u64, SimError> {
        let job = self.resolve()?;
        let grid = CellGrid::new(job.dims, job.cell_size).map_err(|e| SimError::Scenario {
            detail: e.to_string(),
        })?;
        Ok(u64::from(grid.n_cells()) * prepared_cell_bytes(&grid))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scenario's job keeps every value the scenario states.
    #[test]
    fn a_scenario_resolves_to_its_values() {
        let sc = Scenario {
            frames: 7,
            jump_every: 3,
            nodes: 2,
            cache_bytes: 3 << 20,
            ..Scenario::seed("simple", 32, 8)
        };
        let job = sc.resolve().unwrap();
        assert_eq!(job.cameras.len(), 7);
        assert_eq!(
            (job.width, job.height, job.tile_size, job.cell_size),
            (32, 32, 8, 8)
        );
        assert_eq!(job.tf, sc.tf());
        assert_eq!(job.settings.interp, Interp::Nearest);
        assert!(job.settings.shading.is_none());
        assert_eq!(job.params.cache_bytes, 3 << 20);
        assert_eq!(job.params.kind, SchedulerKind::RayFront);
        let r = sc.run(&CostModel::default()).unwrap();
        assert_eq!((r.nodes, r.frames.len()), (2, 7));
    }

    #[test]
    fn an_unknown_network_is_named() {
        let sc = Scenario {
            frames: 2,
            network: "carrier-pigeon".into(),
            ..Scenario::seed("simple", 16, 8)
        };
        let e = sc.run(&CostModel::default()).unwrap_err().to_string();
        assert!(e.contains("carrier-pigeon") && e.contains("t3d"), "{e}");
    }
}
