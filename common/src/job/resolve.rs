//! Resolution: a checked [`JobSpec`] and the dataset it names become a
//! [`ResolvedJob`] of plain typed values (cameras, settings, transfer
//! function, algorithm parameters).
//!
//! Datasets come through a [`DatasetOpener`]: `common` never decides where a
//! file may be, it only reads what the opener hands it. The daemons and the
//! one-process front ends pass `paravol_daemon::DataRoot`, which confines
//! every path to its data root; the readers (`StoreSource::open`,
//! `format::read_volume`) stay here.
//!
//! Invariants:
//! - resolution is deterministic (same spec, same files: identical job,
//!   cameras bit for bit);
//! - a store's cells are never read here (header and index only); a volume
//!   file is read whole, once, and [`JobSpec::resolve_with_source`] hands
//!   the opened cells on so a one-process render reads it only once;
//! - [`ResolvedJob::open_source`] refuses a dataset that no longer matches
//!   what was resolved.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use glam::{UVec3, Vec3};
use serde::{Deserialize, Serialize};

use super::check::{StorePathCheck, camera_reason, check_cache, check_cell_count, tf_error};
use super::spec::JobSpec;
use super::{DEFAULT_SCENE_SIZE, JobError, Transport, bits3, dims_text, invalid};
use crate::camera::{Camera, FrameGeometry};
use crate::cell::DEFAULT_CELL_SIZE;
use crate::format;
use crate::render::RenderSettings;
use crate::render::shading::Shading;
use crate::scene::{SceneSource, make_scene};
use crate::schedule::params::AlgoParams;
use crate::source::{CellSource, VolumeSource};
use crate::store::StoreSource;
use crate::tf::{TransferFunction, preset};
use crate::volume::Volume;

/// Where a job's files may come from. `common` asks; the implementor
/// decides which path a job's relative name means and whether it may be
/// opened at all (`paravol_daemon::DataRoot` confines it to a data root).
pub trait DatasetOpener {
    /// The canonical path of the file `rel` names for the job key `field`
    /// (`dataset.store` or `dataset.file`). `rel` has passed the static
    /// checks: relative, no `..`.
    fn locate(&self, field: &str, rel: &Path) -> Result<PathBuf, JobError>;

    /// The data root, named in errors when known.
    fn root(&self) -> Option<&Path> {
        None
    }

    /// Opens the store `rel` names (header and index only).
    fn open_store(&self, rel: &Path) -> Result<(PathBuf, StoreSource), JobError> {
        let path = self.locate("dataset.store", rel)?;
        let store = StoreSource::open(&path).map_err(JobError::Store)?;
        Ok((path, store))
    }

    /// Reads the volume file `rel` names.
    fn open_file(&self, rel: &Path) -> Result<(PathBuf, Volume), JobError> {
        let path = self.locate("dataset.file", rel)?;
        let volume = format::read_volume(&path).map_err(|e| invalid("dataset.file", e))?;
        Ok((path, volume))
    }
}

/// The opener of callers that render built-in scenes only (benchmarks, the
/// simulator, tests): it refuses every dataset path, since nothing would
/// confine it. Callers that open files pass a `paravol_daemon::DataRoot`.
#[derive(Clone, Copy, Debug, Default)]
pub struct ScenesOnly;

impl DatasetOpener for ScenesOnly {
    fn locate(&self, field: &str, rel: &Path) -> Result<PathBuf, JobError> {
        Err(invalid(
            field,
            format!(
                "{} cannot be opened here: this caller resolves built-in scenes only (files need a data root)",
                rel.display()
            ),
        ))
    }
}

/// A job ready to run: plain typed values, every field checked.
#[derive(Clone, Debug, PartialEq)]
pub struct ResolvedJob {
    /// Name shown in listings.
    pub name: String,
    /// What is rendered.
    pub dataset: DatasetRef,
    /// Volume dims in voxels.
    pub dims: UVec3,
    /// Voxel spacing.
    pub spacing: Vec3,
    /// The transfer function.
    pub tf: TransferFunction,
    /// Sampling settings.
    pub settings: RenderSettings,
    /// One camera per frame.
    pub cameras: Vec<Camera>,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Tile edge, pixels.
    pub tile_size: u32,
    /// Effective cell edge, voxels (a store's own).
    pub cell_size: u32,
    /// Algorithm parameters.
    pub params: AlgoParams,
    /// How workers exchange cells.
    pub transport: Transport,
    /// One-process renders stream cells out of core (see
    /// [`ExecutionSpec::out_of_core`](super::ExecutionSpec::out_of_core)).
    pub out_of_core: bool,
}

/// Where a resolved job's voxels come from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DatasetRef {
    /// A built-in scene.
    Scene {
        /// Scene name.
        name: String,
        /// Size in voxels along the longest axis.
        size: u32,
    },
    /// A bricked store.
    Store {
        /// Canonical absolute path, inside the data root it was resolved with.
        path: PathBuf,
    },
    /// A volume file, read whole and cut into `cell_size` cells.
    File {
        /// Canonical absolute path, inside the data root it was resolved with.
        path: PathBuf,
    },
}

impl ResolvedJob {
    /// Number of frames.
    pub fn frames(&self) -> u32 {
        self.cameras.len() as u32
    }

    /// The job restricted to job frames `frames`, in that order: frame `i`
    /// of the result has the camera of job frame `frames[i]`, and every
    /// other value (settings, transfer function, parameters) is this job's.
    /// An epoch plans and renders exactly this (its frames still to
    /// render), so the coordinator and every worker make the same plan.
    /// A frame past the job's last is an error naming it.
    pub fn for_frames(&self, frames: &[u32]) -> Result<ResolvedJob, JobError> {
        let cameras = frames
            .iter()
            .map(|&f| {
                self.cameras
                    .get(f as usize)
                    .copied()
                    .ok_or_else(|| JobError::Invalid {
                        field: "frames".into(),
                        reason: format!(
                            "frame {f} is beyond the job's {} frames",
                            self.cameras.len()
                        ),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ResolvedJob {
            cameras,
            ..self.clone()
        })
    }

    /// Opens the dataset's cells: the scene cut into `cell_size` cells, or
    /// the store (header and index only). A store that no longer matches what
    /// was resolved (dims, spacing, cell size) is an error.
    pub fn open_source(&self) -> Result<Arc<dyn CellSource>, JobError> {
        match &self.dataset {
            DatasetRef::Scene { name, size } => {
                let scene = make_scene(name, *size).map_err(|e| invalid("dataset.scene", e))?;
                let source = SceneSource::new(scene, self.cell_size)
                    .map_err(|e| invalid("execution.cell_size", e))?;
                Ok(Arc::new(source))
            }
            DatasetRef::Store { path } => {
                let store = StoreSource::open(path).map_err(JobError::Store)?;
                let grid = store.grid();
                let same = grid.dims() == self.dims
                    && grid.cell_size() == self.cell_size
                    && bits3(store.spacing()) == bits3(self.spacing);
                if !same {
                    return Err(invalid(
                        "dataset.store",
                        format!(
                            "{} changed since the job was resolved (now {} voxels in {}³ cells, spacing {}; the job has {} in {}³ cells, spacing {})",
                            path.display(),
                            dims_text(grid.dims()),
                            grid.cell_size(),
                            store.spacing(),
                            dims_text(self.dims),
                            self.cell_size,
                            self.spacing
                        ),
                    ));
                }
                Ok(Arc::new(store))
            }
            DatasetRef::File { path } => {
                let volume = format::read_volume(path).map_err(|e| invalid("dataset.file", e))?;
                let source = file_source(volume, path, self.cell_size)?;
                let same = source.grid().dims() == self.dims
                    && bits3(source.spacing()) == bits3(self.spacing);
                if !same {
                    return Err(invalid(
                        "dataset.file",
                        format!(
                            "{} changed since the job was resolved (now {} voxels, spacing {}; the job has {}, spacing {})",
                            path.display(),
                            dims_text(source.grid().dims()),
                            source.spacing(),
                            dims_text(self.dims),
                            self.spacing
                        ),
                    ));
                }
                Ok(Arc::new(source))
            }
        }
    }
}

/// The name a volume file's cells are described by: its file name up to
/// the first dot (`head` for `head.nii.gz`).
pub fn volume_name(path: &Path) -> String {
    path.file_name()
        .and_then(|n| n.to_string_lossy().split('.').next().map(str::to_string))
        .filter(|n| !n.is_empty())
        .unwrap_or_else(|| "volume".into())
}

/// A volume file's cells.
fn file_source(volume: Volume, path: &Path, cell_size: u32) -> Result<VolumeSource, JobError> {
    VolumeSource::new(Arc::new(volume), cell_size, &volume_name(path))
        .map_err(|e| invalid("execution.cell_size", e))
}

impl JobSpec {
    /// Checks the spec, opens the dataset through `datasets` (a store's
    /// header and index only) and derives every typed value.
    pub fn resolve<O: DatasetOpener + ?Sized>(
        &self,
        datasets: &O,
    ) -> Result<ResolvedJob, JobError> {
        self.resolve_with_source(datasets).map(|(job, _)| job)
    }

    /// [`JobSpec::resolve`], also handing on the dataset's cells as opened
    /// (so a one-process render reads a volume file once).
    pub fn resolve_with_source<O: DatasetOpener + ?Sized>(
        &self,
        datasets: &O,
    ) -> Result<(ResolvedJob, Arc<dyn CellSource>), JobError> {
        let check = match datasets.root() {
            Some(root) => StorePathCheck::Root(root),
            None => StorePathCheck::WithoutRoot,
        };
        self.check_static(check)?;
        let (dataset, source, default_tf) = self.open_dataset(datasets)?;
        let grid = source.grid();
        let (dims, spacing, cell_size) = (grid.dims(), source.spacing(), grid.cell_size());
        if let (Some(asked), DatasetRef::Store { .. }) = (self.execution.cell_size, &dataset)
            && asked != cell_size
        {
            return Err(invalid(
                "execution.cell_size",
                format!(
                    "{asked} differs from the store's cell size {cell_size}: a store keeps the cell size it was written with (leave cell_size out, or convert again with --cell {asked})"
                ),
            ));
        }
        check_cache(self.execution.cache_per_worker, cell_size)?;

        let tf = match &self.transfer_function {
            None => default_tf,
            Some(spec) => match (&spec.preset, &spec.opacity, &spec.color) {
                (Some(name), _, _) => preset(name, source.value_range())
                    .map_err(|e| tf_error("transfer_function", e))?,
                (None, Some(opacity), Some(color)) => TransferFunction {
                    opacity: opacity.clone(),
                    color: color.clone(),
                },
                // check_static rejected the other combinations.
                _ => default_tf,
            },
        };
        tf.validate()
            .map_err(|e| tf_error("transfer_function", e))?;

        let settings = RenderSettings {
            interp: self.sampling.interp,
            step_voxels: self.sampling.step,
            shading: self.sampling.shading.then(Shading::default),
            early_termination: self.sampling.early_termination,
            background: [0.0, 0.0, 0.0],
            quality: self.sampling.quality,
        };
        settings
            .validate()
            .map_err(|e| invalid("sampling", e.to_string()))?;

        let (width, height) = (self.image.width, self.image.height);
        let cameras = self.path.cameras_framed(
            dims,
            spacing,
            self.camera.projection,
            self.camera.zoom,
            self.camera.framing,
        );
        for (i, camera) in cameras.iter().enumerate() {
            let usable = [camera.fov_y_deg, camera.ortho_height]
                .iter()
                .all(|x| x.is_finite());
            if !usable {
                return Err(invalid(
                    "path",
                    format!("frame {i}: the camera's field of view is not finite"),
                ));
            }
            FrameGeometry::new(camera, width, height, dims, spacing, settings.step_voxels)
                .map_err(|e| invalid("path", format!("frame {i}: {}", camera_reason(e))))?;
        }

        let name = match &self.name {
            Some(name) => name.clone(),
            None => match &dataset {
                DatasetRef::Scene { name, size } => format!("{name} {size}"),
                DatasetRef::Store { .. } | DatasetRef::File { .. } => self
                    .dataset
                    .store
                    .as_deref()
                    .or(self.dataset.file.as_deref())
                    .map(Path::new)
                    .and_then(Path::file_stem)
                    .map_or_else(|| "store".into(), |s| s.to_string_lossy().into_owned()),
            },
        };
        let params = AlgoParams {
            kind: self.execution.algorithm,
            frames_per_phase: self.execution.frames_per_phase,
            prefetch_window: self.execution.prefetch_window,
            cache_bytes: self.execution.cache_per_worker.0,
            tiles_per_node: self.execution.tiles_per_node,
            ..AlgoParams::default()
        };
        let job = ResolvedJob {
            name,
            dataset,
            dims,
            spacing,
            tf,
            settings,
            cameras,
            width,
            height,
            tile_size: self.execution.tile_size,
            cell_size,
            params,
            transport: self.execution.transport,
            out_of_core: self.execution.out_of_core,
        };
        Ok((job, source))
    }

    /// Opens the dataset: its reference, its cells (nothing loaded) and its
    /// default transfer function.
    fn open_dataset<O: DatasetOpener + ?Sized>(
        &self,
        datasets: &O,
    ) -> Result<(DatasetRef, Arc<dyn CellSource>, TransferFunction), JobError> {
        if let Some(scene_name) = &self.dataset.scene {
            let size = self.dataset.size.unwrap_or(DEFAULT_SCENE_SIZE);
            let cell = self.execution.cell_size.unwrap_or(DEFAULT_CELL_SIZE);
            let scene = make_scene(scene_name, size).map_err(|e| invalid("dataset.scene", e))?;
            check_cell_count(scene.dims(), cell)?;
            let default_tf = scene.preset();
            let source =
                SceneSource::new(scene, cell).map_err(|e| invalid("execution.cell_size", e))?;
            let dataset = DatasetRef::Scene {
                name: scene_name.clone(),
                size,
            };
            return Ok((dataset, Arc::new(source), default_tf));
        }
        if let Some(rel) = &self.dataset.file {
            let (path, volume) = datasets.open_file(Path::new(rel))?;
            let cell = self.execution.cell_size.unwrap_or(DEFAULT_CELL_SIZE);
            check_cell_count(volume.dims(), cell)?;
            let source = file_source(volume, &path, cell)?;
            let default_tf = preset("soft", source.value_range())
                .map_err(|e| tf_error("transfer_function", e))?;
            return Ok((DatasetRef::File { path }, Arc::new(source), default_tf));
        }
        let Some(rel) = &self.dataset.store else {
            return Err(invalid(
                "dataset",
                "give a built-in `scene`, a `store` path or a volume `file`",
            ));
        };
        let (path, store) = datasets.open_store(Path::new(rel))?;
        let grid = store.grid();
        check_cell_count(grid.dims(), grid.cell_size())?;
        let default_tf =
            preset("soft", store.value_range()).map_err(|e| tf_error("transfer_function", e))?;
        Ok((DatasetRef::Store { path }, Arc::new(store), default_tf))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn for_frames_keeps_exactly_the_cameras_asked_for_in_order() {
        let job = super::super::demo_spec().resolve(&ScenesOnly).unwrap();
        let part = job.for_frames(&[7, 2, 119]).unwrap();
        assert_eq!(part.frames(), 3);
        assert_eq!(
            part.cameras,
            vec![job.cameras[7], job.cameras[2], job.cameras[119]]
        );
        // Everything else is the job's own.
        assert_eq!(
            ResolvedJob {
                cameras: job.cameras.clone(),
                ..part.clone()
            },
            job
        );
        assert_eq!(job.for_frames(&[]).unwrap().frames(), 0);
        let e = job.for_frames(&[3, 120]).unwrap_err().to_string();
        assert_eq!(e, "frames: frame 120 is beyond the job's 120 frames");
    }
}
