//! The checks of a job spec that need no file: ranges, names, the shape of
//! the transfer function and the path, the dataset path's shape.
//!
//! Invariants:
//! - each check names the field path in its error;
//! - the limits come from the parent module's and [`crate::camera`]'s
//!   constants, never from literals here;
//! - nothing here touches the file system: whether a dataset path stays
//!   inside a data root once links are followed is the
//!   [`DatasetOpener`](super::DatasetOpener)'s job.

use std::path::{Component, Path};

use glam::UVec3;

use super::spec::JobSpec;
use super::toml_error::shape_error;
use super::{
    ByteSize, DEFAULT_SCENE_SIZE, JobError, MAX_CACHE_BYTES, MAX_CELL_SIZE, MAX_CELLS, MAX_FRAMES,
    MAX_FRAMES_PER_PHASE, MAX_IMAGE_SIDE, MAX_NAME_CHARS, MAX_PREFETCH_WINDOW, MAX_SCENE_SIZE,
    MAX_SPEC_BYTES, MAX_TILE_SIZE, MAX_TILES_PER_NODE, MAX_ZOOM, dims_text, invalid,
    prepared_cell_bytes_for,
};
use crate::camera::{CameraError, ViewPath};
use crate::cell::{APRON, DEFAULT_CELL_SIZE};
use crate::format::FileFormat;
use crate::render::Quality;
use crate::scene::SCENES;
use crate::tf::{PRESETS, TfError, TransferFunction};

impl JobSpec {
    /// Every check that needs no file.
    pub(super) fn check_static(&self, store_path: StorePathCheck<'_>) -> Result<(), JobError> {
        if let Some(name) = &self.name {
            let chars = name.chars().count();
            if name.trim().is_empty() || chars > MAX_NAME_CHARS {
                return Err(invalid(
                    "name",
                    format!("must have 1 to {MAX_NAME_CHARS} characters, not only spaces"),
                ));
            }
            if name.chars().any(char::is_control) {
                return Err(invalid("name", "must not contain control characters"));
            }
        }
        self.check_dataset(store_path)?;
        self.check_tf()?;
        check_range("image.width", self.image.width, 1, MAX_IMAGE_SIDE)?;
        check_range("image.height", self.image.height, 1, MAX_IMAGE_SIDE)?;
        let zoom = self.camera.zoom;
        if !(zoom.is_finite() && zoom > 0.0 && zoom < MAX_ZOOM) {
            return Err(invalid(
                "camera.zoom",
                format!("{zoom} must be a finite number above 0 and below {MAX_ZOOM}"),
            ));
        }
        check_path(&self.path)?;
        let step = self.sampling.step;
        if !(step.is_finite() && (0.01..=64.0).contains(&step)) {
            return Err(invalid(
                "sampling.step",
                format!("{step} must be a finite number between 0.01 and 64 voxels"),
            ));
        }
        let et = self.sampling.early_termination;
        if !(et.is_finite() && et > 0.0) {
            return Err(invalid(
                "sampling.early_termination",
                format!("{et} must be a finite number above 0 (1 or more turns it off)"),
            ));
        }
        let ex = &self.execution;
        check_range("execution.tile_size", ex.tile_size, 1, MAX_TILE_SIZE)?;
        check_range(
            "execution.tiles_per_node",
            ex.tiles_per_node,
            0,
            MAX_TILES_PER_NODE,
        )?;
        if let Some(cell) = ex.cell_size {
            check_range("execution.cell_size", cell, 1, MAX_CELL_SIZE)?;
        }
        check_range(
            "execution.frames_per_phase",
            ex.frames_per_phase,
            1,
            MAX_FRAMES_PER_PHASE,
        )?;
        check_range(
            "execution.prefetch_window",
            ex.prefetch_window,
            0,
            MAX_PREFETCH_WINDOW,
        )?;
        if ex.cache_per_worker.0 > MAX_CACHE_BYTES {
            return Err(invalid(
                "execution.cache_per_worker",
                format!(
                    "{} is more than {}",
                    ex.cache_per_worker,
                    ByteSize(MAX_CACHE_BYTES)
                ),
            ));
        }
        // A store's cell size is known only once it is opened; scenes and
        // volume files are cut into the asked (or default) cell size.
        let cell = match (&self.dataset.store, ex.cell_size) {
            (None, cell) => Some(cell.unwrap_or(DEFAULT_CELL_SIZE)),
            (Some(_), cell) => cell,
        };
        if let Some(cell) = cell {
            check_cache(ex.cache_per_worker, cell)?;
            check_quality_cache(self.sampling.quality, ex.cache_per_worker, cell)?;
        }
        Ok(())
    }

    fn check_dataset(&self, store_path: StorePathCheck<'_>) -> Result<(), JobError> {
        let ds = &self.dataset;
        if ds.file.is_some() && (ds.scene.is_some() || ds.store.is_some()) {
            return Err(invalid(
                "dataset",
                "give exactly one of `scene`, `store` and `file`, not several",
            ));
        }
        if let Some(file) = &ds.file {
            if ds.size.is_some() {
                return Err(invalid(
                    "dataset.size",
                    "applies only to a scene (a volume file has its own dims)",
                ));
            }
            return match store_path {
                StorePathCheck::Later => Ok(()),
                StorePathCheck::WithoutRoot => check_file_path(Path::new(file), None),
                StorePathCheck::Root(root) => check_file_path(Path::new(file), Some(root)),
            };
        }
        match (&ds.scene, &ds.store) {
            (Some(_), Some(_)) => Err(invalid(
                "dataset",
                "give exactly one of `scene` and `store`, not both",
            )),
            (None, None) => Err(invalid(
                "dataset",
                "give a built-in `scene`, a `store` path or a volume `file`",
            )),
            (Some(scene), None) => {
                if !SCENES.contains(&scene.as_str()) {
                    return Err(invalid(
                        "dataset.scene",
                        format!("unknown scene \"{scene}\" (known: {})", SCENES.join(", ")),
                    ));
                }
                check_range(
                    "dataset.size",
                    ds.size.unwrap_or(DEFAULT_SCENE_SIZE),
                    1,
                    MAX_SCENE_SIZE,
                )
            }
            (None, Some(store)) => {
                if ds.size.is_some() {
                    return Err(invalid(
                        "dataset.size",
                        "applies only to a scene (a store has its own dims)",
                    ));
                }
                match store_path {
                    StorePathCheck::Later => Ok(()),
                    StorePathCheck::WithoutRoot => check_store_path(Path::new(store), None),
                    StorePathCheck::Root(root) => check_store_path(Path::new(store), Some(root)),
                }
            }
        }
    }

    fn check_tf(&self) -> Result<(), JobError> {
        let Some(spec) = &self.transfer_function else {
            return Ok(());
        };
        match (&spec.preset, &spec.opacity, &spec.color) {
            (Some(_), Some(_), _) | (Some(_), _, Some(_)) => Err(invalid(
                "transfer_function",
                "give either `preset` or inline `opacity` and `color`, not both",
            )),
            (Some(name), None, None) => {
                if PRESETS.contains(&name.as_str()) {
                    Ok(())
                } else {
                    Err(invalid(
                        "transfer_function.preset",
                        format!("unknown preset \"{name}\" (known: {})", PRESETS.join(", ")),
                    ))
                }
            }
            (None, Some(opacity), Some(color)) => TransferFunction {
                opacity: opacity.clone(),
                color: color.clone(),
            }
            .validate()
            .map_err(|e| tf_error("transfer_function", e)),
            (None, Some(_), None) => Err(invalid(
                "transfer_function.color",
                "missing: an inline transfer function needs both `opacity` and `color`",
            )),
            (None, None, Some(_)) => Err(invalid(
                "transfer_function.opacity",
                "missing: an inline transfer function needs both `opacity` and `color`",
            )),
            (None, None, None) => Err(invalid(
                "transfer_function",
                "give a `preset` or inline `opacity` and `color` (or leave the table out for the default)",
            )),
        }
    }
}

/// Whether and how [`JobSpec::check_static`] checks the store path.
#[derive(Clone, Copy)]
pub(super) enum StorePathCheck<'a> {
    /// Not yet: `resolve` will, naming the data root.
    Later,
    /// Its shape, with no data root to name.
    WithoutRoot,
    /// Its shape, naming this data root.
    Root(&'a Path),
}

/// The path's frame count in u64, so no key list can overflow it.
pub(super) fn path_frames(path: &ViewPath) -> u64 {
    match path {
        ViewPath::Orbit { frames, .. } => u64::from(*frames),
        ViewPath::Keyframes { keys } => match keys.split_last() {
            None => 0,
            Some((_, rest)) => rest
                .iter()
                .map(|k| {
                    if k.jump {
                        1
                    } else {
                        u64::from(k.frames.max(1))
                    }
                })
                .fold(1u64, u64::saturating_add),
        },
    }
}

fn check_path(path: &ViewPath) -> Result<(), JobError> {
    match path {
        ViewPath::Orbit { frames, .. } => check_range("path.frames", *frames, 1, MAX_FRAMES)?,
        ViewPath::Keyframes { keys } => {
            if keys.is_empty() {
                return Err(invalid(
                    "path.keys",
                    "a keyframe path needs at least one key",
                ));
            }
            for (i, k) in keys.iter().enumerate() {
                check_range(&format!("path.keys[{i}].frames"), k.frames, 0, MAX_FRAMES)?;
            }
            let total = path_frames(path);
            if total > u64::from(MAX_FRAMES) {
                return Err(invalid(
                    "path.keys",
                    format!("the keyframes make {total} frames; at most {MAX_FRAMES} are allowed"),
                ));
            }
        }
    }
    path.validate()
        .map_err(|e| invalid("path", camera_reason(e)))
}

/// A camera error's reason without its generic prefix.
pub(super) fn camera_reason(e: CameraError) -> String {
    match e {
        CameraError::Bad(reason) => reason,
        other => other.to_string(),
    }
}

/// A transfer-function error under `prefix`, naming the list and point.
pub(super) fn tf_error(prefix: &str, e: TfError) -> JobError {
    match e {
        TfError::BadPoint {
            field,
            index,
            reason,
        } => invalid(
            &format!("{prefix}.{field}"),
            format!("point {index}: {reason}"),
        ),
        TfError::Empty(field) => invalid(
            &format!("{prefix}.{field}"),
            "needs at least one control point",
        ),
        other => invalid(prefix, other),
    }
}

/// The cache must hold at least one prepared cell.
pub(super) fn check_cache(cache: ByteSize, cell_size: u32) -> Result<(), JobError> {
    let needed = prepared_cell_bytes_for(cell_size);
    if cache.0 < needed {
        return Err(invalid(
            "execution.cache_per_worker",
            format!(
                "{cache} cannot hold one cell (one {cell_size}³ cell needs {})",
                ByteSize(needed)
            ),
        ));
    }
    Ok(())
}

/// Bytes of the preclassified records a prepared cell of `cell_size` holds
/// besides its values ([`Quality::Preclassified`]: 32 per block voxel;
/// [`Quality::Quantised`]: 34, with the quantised normals).
pub(super) fn quality_record_bytes(quality: Quality, cell_size: u32) -> u64 {
    match quality {
        Quality::Exact => 0,
        Quality::Preclassified => (u64::from(cell_size) + 2 * u64::from(APRON)).pow(3) * 32,
        Quality::Quantised => (u64::from(cell_size) + 2 * u64::from(APRON)).pow(3) * 34,
    }
}

/// A preclassified cell is about nine times the size of an exact one; the
/// cache must still hold one.
pub(super) fn check_quality_cache(
    quality: Quality,
    cache: ByteSize,
    cell_size: u32,
) -> Result<(), JobError> {
    let needed = prepared_cell_bytes_for(cell_size) + quality_record_bytes(quality, cell_size);
    if cache.0 < needed {
        return Err(invalid(
            "sampling.quality",
            format!(
                "{} cells need {} each (one {cell_size}³ cell); execution.cache_per_worker {cache} cannot hold one",
                quality.name(),
                ByteSize(needed)
            ),
        ));
    }
    Ok(())
}

pub(super) fn check_cell_count(dims: UVec3, cell_size: u32) -> Result<(), JobError> {
    let cell = u64::from(cell_size.max(1));
    let n: u64 = dims
        .to_array()
        .iter()
        .map(|&d| u64::from(d).div_ceil(cell))
        .product();
    if n > MAX_CELLS {
        return Err(invalid(
            "execution.cell_size",
            format!(
                "{cell_size} cuts the {} volume into {n} cells; at most {MAX_CELLS} are allowed (use larger cells)",
                dims_text(dims)
            ),
        ));
    }
    Ok(())
}

/// The static checks of a store path: a relative `.pvs` path without `..`.
pub(super) fn check_store_path(rel: &Path, root: Option<&Path>) -> Result<(), JobError> {
    check_relative("dataset.store", rel, root)?;
    if rel.extension().is_none_or(|e| e != "pvs") {
        return Err(invalid(
            "dataset.store",
            format!(
                "\"{}\" is not a bricked store: its name must end in .pvs (convert a volume with `paravol convert`)",
                rel.display()
            ),
        ));
    }
    Ok(())
}

pub(super) fn check_range(field: &str, value: u32, lo: u32, hi: u32) -> Result<(), JobError> {
    if value < lo || value > hi {
        return Err(invalid(
            field,
            format!("{value} must be between {lo} and {hi}"),
        ));
    }
    Ok(())
}

/// The static checks of a volume file's path: relative, without `..`, in a
/// format [`crate::format`] reads.
pub(super) fn check_file_path(rel: &Path, root: Option<&Path>) -> Result<(), JobError> {
    check_relative("dataset.file", rel, root)?;
    if rel.extension().is_some_and(|e| e == "pvs") {
        return Err(invalid(
            "dataset.file",
            format!(
                "\"{}\" is a bricked store: give it as `store`, not `file`",
                rel.display()
            ),
        ));
    }
    if FileFormat::from_path(rel).is_none() {
        return Err(invalid(
            "dataset.file",
            format!(
                "\"{}\": unknown volume file extension (expected .raw, .json, .nii, .nii.gz, .mrc, .map, .ccp4, .nrrd or .nhdr)",
                rel.display()
            ),
        ));
    }
    Ok(())
}

/// A dataset path must be relative to the data root and have no `..`
/// component; `field` names the job key in the error and `root`, when
/// known, the data root. Pure: it looks at the path's components only.
pub fn check_relative(field: &str, rel: &Path, root: Option<&Path>) -> Result<(), JobError> {
    let outside = |why: &str| JobError::OutsideDataRoot {
        field: field.to_string(),
        path: rel.display().to_string(),
        root: root.map(Path::to_path_buf),
        why: why.to_string(),
    };
    for component in rel.components() {
        match component {
            Component::Prefix(_) | Component::RootDir => {
                return Err(outside(
                    "it is absolute; give a path relative to the data root",
                ));
            }
            Component::ParentDir => return Err(outside("it has a `..` component")),
            Component::CurDir | Component::Normal(_) => {}
        }
    }
    Ok(())
}

impl JobSpec {
    /// Parses and checks a spec: every field that needs no file, except the
    /// dataset path, which [`JobSpec::resolve`] checks against the data root
    /// (so its error can name the root).
    pub fn from_toml(text: &str) -> Result<JobSpec, JobError> {
        if text.len() > MAX_SPEC_BYTES {
            return Err(JobError::TooLarge(text.len()));
        }
        let spec: JobSpec = toml::from_str(text).map_err(|e| shape_error(text, &e))?;
        spec.check_static(StorePathCheck::Later)?;
        Ok(spec)
    }

    /// The TOML form; [`JobSpec::from_toml`] reads it back to an equal spec.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("invariant: a job spec serialises to TOML")
    }

    /// Number of frames on the path (saturating).
    pub fn frames(&self) -> u32 {
        u32::try_from(path_frames(&self.path)).unwrap_or(u32::MAX)
    }

    /// Checks every field that needs no file, the dataset path's shape
    /// included.
    pub fn validate(&self) -> Result<(), JobError> {
        self.check_static(StorePathCheck::WithoutRoot)
    }
}
