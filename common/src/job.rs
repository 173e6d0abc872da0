//! Animation job specs: the TOML a user submits, checked and turned into
//! plain typed values ([`ResolvedJob`]) before anything runs.
//!
//! ```toml
//! name = "capsid rotation"
//! [dataset]
//! scene = "capsid"          # or: store = "volumes/head.pvs" (relative to the data root)
//! size = 256
//! [image]
//! width = 256
//! height = 256
//! [path]
//! kind = "orbit"
//! axis = "y"
//! start_deg = 0.0
//! step_deg = 1.0
//! frames = 120
//! distance = 2.5
//! ```
//!
//! [`JobSpec::from_toml`] parses and checks everything that needs no file;
//! [`JobSpec::resolve`] also opens the dataset's header (a scene's geometry
//! or a store's header and index, never its cells) and derives the cameras.
//!
//! Invariants:
//! - every table of the spec denies unknown keys, so a typo is an error that
//!   names the key;
//! - every [`JobError`] names the field path (`image.width`,
//!   `dataset.store`) and the reason;
//! - nothing here panics on any input (proptest at the end of the file);
//! - a store path is confined to the data root: it is relative, has no `..`
//!   component, and its canonical form (symbolic links resolved) lies inside
//!   the canonical data root;
//! - resolution is deterministic: the same spec and the same files give an
//!   identical [`ResolvedJob`], cameras bit for bit, so the coordinator and
//!   every worker (each resolving with its own data root) agree on every
//!   frame.

use std::fmt;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use glam::{UVec3, Vec3};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::camera::{Axis, Camera, CameraError, FrameGeometry, Keyframe, Projection, ViewPath};
use crate::cell::{APRON, DEFAULT_CELL_SIZE};
use crate::render::RenderSettings;
use crate::render::kernel::Shading;
use crate::render::sample::Interp;
use crate::scene::{SCENES, SceneSource, make_scene};
use crate::schedule::plan::{AlgoParams, SchedulerKind};
use crate::source::CellSource;
use crate::store::{StoreError, StoreSource};
use crate::tf::{PRESETS, TfError, TransferFunction, preset};

/// Largest job spec accepted, in bytes.
pub const MAX_SPEC_BYTES: usize = 1 << 20;
/// Largest scene size, voxels along the longest axis.
pub const MAX_SCENE_SIZE: u32 = 4096;
/// Default scene size.
pub const DEFAULT_SCENE_SIZE: u32 = 256;
pub use crate::camera::{MAX_FRAMES, MAX_IMAGE_SIDE, MAX_ZOOM};
/// Default image side, pixels.
pub const DEFAULT_IMAGE_SIDE: u32 = 256;
/// Largest tile edge, pixels.
pub const MAX_TILE_SIZE: u32 = 1024;
/// Default tile edge, pixels.
pub const DEFAULT_TILE_SIZE: u32 = 16;
/// Largest cell edge a job may ask for, voxels.
pub const MAX_CELL_SIZE: u32 = 256;
/// Most cells a job's grid may have (a 4096³ volume in 16³ cells).
pub const MAX_CELLS: u64 = 1 << 24;
/// Most frames per phase.
pub const MAX_FRAMES_PER_PHASE: u32 = 1000;
/// Largest RayFront prefetch window.
pub const MAX_PREFETCH_WINDOW: u32 = 1024;
/// Largest cache per worker, bytes (1 TiB).
pub const MAX_CACHE_BYTES: u64 = 1 << 40;
/// Default cache per worker, bytes (256 MiB).
pub const DEFAULT_CACHE_BYTES: u64 = 256 << 20;
/// Longest job name, characters.
pub const MAX_NAME_CHARS: usize = 200;

/// Errors in a job spec. Every message names the field path and the reason.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum JobError {
    /// The text is not TOML at all.
    #[error("the job spec is not valid TOML: {0}")]
    Toml(String),
    /// The text is longer than [`MAX_SPEC_BYTES`].
    #[error("the job spec is {0} bytes long; at most {MAX_SPEC_BYTES} bytes are accepted")]
    TooLarge(usize),
    /// A field is missing, unknown, of the wrong type or out of range.
    #[error("{field}: {reason}")]
    Invalid {
        /// Dotted path of the field (`image.width`, `path.keys[2].eye`).
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// The store path leaves the data root.
    #[error(
        "dataset.store: \"{path}\" is outside the data root{} ({why})",
        root.as_ref().map(|r| format!(" {}", r.display())).unwrap_or_default()
    )]
    OutsideDataRoot {
        /// The path as given.
        path: String,
        /// The data root, when known.
        root: Option<PathBuf>,
        /// How it leaves the root.
        why: String,
    },
    /// The store path names no file under the data root.
    #[error("dataset.store: {path} does not exist under the data root")]
    NotFound {
        /// The path as given.
        path: String,
    },
    /// The store exists but cannot be opened.
    #[error("dataset.store: {0}")]
    Store(#[source] StoreError),
}

/// Bytes a worker keeps per prepared cell of edge `cell_size`: the f32 block
/// with its apron plus bookkeeping (the arithmetic of
/// [`prepared_cell_bytes`](crate::schedule::auto::prepared_cell_bytes)).
pub fn prepared_cell_bytes_for(cell_size: u32) -> u64 {
    let side = u64::from(cell_size) + 2 * u64::from(APRON);
    side * side * side * 4 + 256
}

/// The spec of the demo job (`paravol demo`): the capsid scene at 256³,
/// 256 x 256 pixels, 120 frames orbiting the y axis in 1° steps, `auto`.
pub fn demo_spec() -> JobSpec {
    JobSpec::demo_spec()
}

impl JobSpec {
    /// The demo job's spec (see [`demo_spec`]).
    pub fn demo_spec() -> JobSpec {
        JobSpec {
            name: Some("capsid rotation".into()),
            dataset: DatasetSpec {
                scene: Some("capsid".into()),
                size: Some(DEFAULT_SCENE_SIZE),
                store: None,
            },
            transfer_function: None,
            image: ImageSpec::default(),
            camera: CameraSpec::default(),
            path: ViewPath::orbit(Axis::Y, 0.0, 1.0, 120),
            sampling: SamplingSpec::default(),
            execution: ExecutionSpec::default(),
        }
    }
}

/// An animation job as submitted (the TOML form).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    /// Name shown in listings; default: derived from the dataset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// What to render.
    pub dataset: DatasetSpec,
    /// Transfer function; default: the scene's preset, or preset `soft`
    /// scaled to the store's value range.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transfer_function: Option<TfSpec>,
    /// Image size.
    #[serde(default)]
    pub image: ImageSpec,
    /// Projection and zoom.
    #[serde(default)]
    pub camera: CameraSpec,
    /// The camera path, in [`ViewPath`]'s serde form (unknown keys are
    /// errors here too).
    #[serde(deserialize_with = "strict_path")]
    pub path: ViewPath,
    /// Sampling settings.
    #[serde(default)]
    pub sampling: SamplingSpec,
    /// How the cluster renders it.
    #[serde(default)]
    pub execution: ExecutionSpec,
}

/// `[dataset]`: exactly one of a built-in scene and a store.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetSpec {
    /// Built-in scene name (see [`SCENES`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    /// Scene size in voxels along its longest axis; default 256.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub size: Option<u32>,
    /// Bricked store (`.pvs`), relative to the data root.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub store: Option<String>,
}

/// `[transfer_function]`: a preset, or inline control points.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TfSpec {
    /// Preset name (see [`PRESETS`]), scaled to the data's value range.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// Inline `[value, opacity]` points (with `color`).
    #[serde(
        skip_serializing_if = "Option::is_none",
        deserialize_with = "exact_points"
    )]
    pub opacity: Option<Vec<[f32; 2]>>,
    /// Inline `[value, r, g, b]` points (with `opacity`).
    #[serde(
        skip_serializing_if = "Option::is_none",
        deserialize_with = "exact_points"
    )]
    pub color: Option<Vec<[f32; 4]>>,
}

/// `[image]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageSpec {
    /// Width in pixels; default 256.
    pub width: u32,
    /// Height in pixels; default 256.
    pub height: u32,
}

impl Default for ImageSpec {
    fn default() -> ImageSpec {
        ImageSpec {
            width: DEFAULT_IMAGE_SIDE,
            height: DEFAULT_IMAGE_SIDE,
        }
    }
}

/// `[camera]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraSpec {
    /// Projection; default orthographic.
    pub projection: Projection,
    /// Zoom (below 1 widens the view); default 1.
    pub zoom: f32,
}

impl Default for CameraSpec {
    fn default() -> CameraSpec {
        CameraSpec {
            projection: Projection::Orthographic,
            zoom: 1.0,
        }
    }
}

/// `[sampling]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplingSpec {
    /// Interpolation; default trilinear.
    pub interp: Interp,
    /// Step between samples in voxels; default 1.
    pub step: f32,
    /// Phong shading with the default lights; default on.
    pub shading: bool,
    /// Early ray termination threshold (1 or more turns it off); default 0.99.
    pub early_termination: f32,
}

impl Default for SamplingSpec {
    fn default() -> SamplingSpec {
        SamplingSpec {
            interp: Interp::Trilinear,
            step: crate::render::DEFAULT_STEP,
            shading: true,
            early_termination: crate::render::DEFAULT_EARLY_TERMINATION,
        }
    }
}

/// `[execution]`: parameters that never change a pixel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExecutionSpec {
    /// Scheduling algorithm; default auto.
    pub algorithm: SchedulerKind,
    /// Tile edge in pixels; default 16.
    pub tile_size: u32,
    /// Cell edge in voxels for scenes (default 16); a store keeps its own,
    /// and a different value here is an error.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cell_size: Option<u32>,
    /// Cell cache per worker; default 256 MiB.
    pub cache_per_worker: ByteSize,
    /// Most frames per phase; default 10.
    pub frames_per_phase: u32,
    /// RayFront prefetch window in cells; default 4.
    pub prefetch_window: u32,
    /// How workers exchange cells; default gRPC.
    pub transport: Transport,
}

impl Default for ExecutionSpec {
    fn default() -> ExecutionSpec {
        let params = AlgoParams::default();
        ExecutionSpec {
            algorithm: SchedulerKind::Auto,
            tile_size: DEFAULT_TILE_SIZE,
            cell_size: None,
            cache_per_worker: ByteSize(DEFAULT_CACHE_BYTES),
            frames_per_phase: params.frames_per_phase,
            prefetch_window: params.prefetch_window,
            transport: Transport::Grpc,
        }
    }
}

/// How workers exchange cells.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// gRPC streams.
    #[default]
    Grpc,
    /// QUIC, one stream per request.
    Quic,
}

impl Transport {
    /// The lowercase name.
    pub fn name(self) -> &'static str {
        match self {
            Transport::Grpc => "grpc",
            Transport::Quic => "quic",
        }
    }
}

/// A byte count, written in TOML as an integer or a string with a binary
/// unit (`"256MiB"`, `"1 GiB"`, `"4096"`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ByteSize(pub u64);

impl ByteSize {
    /// Parses `"<integer>[ ]<unit>"` with unit B, KiB, MiB, GiB or TiB (or
    /// none: bytes).
    pub fn parse(text: &str) -> Result<ByteSize, String> {
        let trimmed = text.trim();
        let digits = trimmed
            .find(|c: char| !c.is_ascii_digit())
            .unwrap_or(trimmed.len());
        let (number, unit) = trimmed.split_at(digits);
        let unit = unit.trim_start();
        let usage =
            "write bytes as an integer or a string like \"256MiB\" (units B, KiB, MiB, GiB, TiB)";
        if number.is_empty() {
            return Err(format!("\"{text}\" is not a byte size: {usage}"));
        }
        let n: u64 = number
            .parse()
            .map_err(|_| format!("\"{text}\" is too large a byte size"))?;
        let scale = match unit {
            "" | "B" => 1,
            _ => match UNITS.iter().find(|(name, _)| *name == unit) {
                Some((_, scale)) => *scale,
                None if ["K", "KB", "M", "MB", "G", "GB", "T", "TB", "k", "kB"].contains(&unit) => {
                    return Err(format!(
                        "\"{text}\": the unit \"{unit}\" is ambiguous; use KiB, MiB, GiB or TiB (powers of 1024)"
                    ));
                }
                None => return Err(format!("\"{text}\" is not a byte size: {usage}")),
            },
        };
        n.checked_mul(scale)
            .map(ByteSize)
            .ok_or_else(|| format!("\"{text}\" is too large a byte size"))
    }

    /// The compact TOML form: `"256MiB"` when a unit divides it, else the
    /// bare number.
    fn compact(self) -> String {
        match UNITS
            .iter()
            .find(|(_, s)| self.0 != 0 && self.0.is_multiple_of(*s))
        {
            Some((name, s)) => format!("{}{name}", self.0 / s),
            None => self.0.to_string(),
        }
    }
}

impl fmt::Display for ByteSize {
    /// Human form: `256 MiB`, `31.5 KiB`, `100 B`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match UNITS.iter().find(|(_, s)| self.0 >= *s) {
            Some((name, s)) if self.0.is_multiple_of(*s) => write!(f, "{} {name}", self.0 / s),
            Some((name, s)) => write!(f, "{:.1} {name}", self.0 as f64 / *s as f64),
            None => write!(f, "{} B", self.0),
        }
    }
}

impl Serialize for ByteSize {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.compact())
    }
}

impl<'de> Deserialize<'de> for ByteSize {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<ByteSize, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = ByteSize;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("bytes as an integer or a string like \"256MiB\"")
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<ByteSize, E> {
                u64::try_from(v)
                    .map(ByteSize)
                    .map_err(|_| E::custom(format!("{v} bytes is negative")))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<ByteSize, E> {
                Ok(ByteSize(v))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<ByteSize, E> {
                ByteSize::parse(v).map_err(E::custom)
            }
        }
        deserializer.deserialize_any(Visitor)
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
}

impl ResolvedJob {
    /// Number of frames.
    pub fn frames(&self) -> u32 {
        self.cameras.len() as u32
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
        }
    }
}

impl JobSpec {
    /// Parses and checks a spec: every field that needs no file, except the
    /// store path, which [`JobSpec::resolve`] checks against the data root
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

    /// Checks every field that needs no file, the store path's shape
    /// included.
    pub fn validate(&self) -> Result<(), JobError> {
        self.check_static(StorePathCheck::WithoutRoot)
    }

    /// Checks the spec, opens the dataset under `data_root` (a store's
    /// header and index only) and derives every typed value.
    pub fn resolve(&self, data_root: &Path) -> Result<ResolvedJob, JobError> {
        self.check_static(StorePathCheck::Root(data_root))?;
        let (dataset, source, default_tf) = self.open_dataset(data_root)?;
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
        };
        settings
            .validate()
            .map_err(|e| invalid("sampling", e.to_string()))?;

        let (width, height) = (self.image.width, self.image.height);
        let cameras = self
            .path
            .cameras(dims, spacing, self.camera.projection, self.camera.zoom);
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
                DatasetRef::Store { .. } => self
                    .dataset
                    .store
                    .as_deref()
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
            ..AlgoParams::default()
        };
        Ok(ResolvedJob {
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
        })
    }

    /// Every check that needs no file.
    fn check_static(&self, store_path: StorePathCheck<'_>) -> Result<(), JobError> {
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
        // A store's cell size is known only once it is opened.
        let cell = match (&self.dataset.store, ex.cell_size) {
            (None, cell) => Some(cell.unwrap_or(DEFAULT_CELL_SIZE)),
            (Some(_), cell) => cell,
        };
        if let Some(cell) = cell {
            check_cache(ex.cache_per_worker, cell)?;
        }
        Ok(())
    }

    fn check_dataset(&self, store_path: StorePathCheck<'_>) -> Result<(), JobError> {
        let ds = &self.dataset;
        match (&ds.scene, &ds.store) {
            (Some(_), Some(_)) => Err(invalid(
                "dataset",
                "give exactly one of `scene` and `store`, not both",
            )),
            (None, None) => Err(invalid(
                "dataset",
                "give a built-in `scene` or a `store` path",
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

    /// Opens the dataset: its reference, its cells (nothing loaded) and its
    /// default transfer function.
    fn open_dataset(
        &self,
        data_root: &Path,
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
        let Some(rel) = &self.dataset.store else {
            return Err(invalid(
                "dataset",
                "give a built-in `scene` or a `store` path",
            ));
        };
        let path = confine(Path::new(rel), data_root)?;
        let store = StoreSource::open(&path).map_err(JobError::Store)?;
        let grid = store.grid();
        check_cell_count(grid.dims(), grid.cell_size())?;
        let default_tf =
            preset("soft", store.value_range()).map_err(|e| tf_error("transfer_function", e))?;
        Ok((DatasetRef::Store { path }, Arc::new(store), default_tf))
    }
}

/// The binary units, largest first.
const UNITS: [(&str, u64); 4] = [
    ("TiB", 1 << 40),
    ("GiB", 1 << 30),
    ("MiB", 1 << 20),
    ("KiB", 1 << 10),
];

/// Whether and how [`JobSpec::check_static`] checks the store path.
#[derive(Clone, Copy)]
enum StorePathCheck<'a> {
    /// Not yet: `resolve` will, naming the data root.
    Later,
    /// Its shape, with no data root to name.
    WithoutRoot,
    /// Its shape, naming this data root.
    Root(&'a Path),
}

/// The path's frame count in u64, so no key list can overflow it.
fn path_frames(path: &ViewPath) -> u64 {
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
fn camera_reason(e: CameraError) -> String {
    match e {
        CameraError::Bad(reason) => reason,
        other => other.to_string(),
    }
}

/// A transfer-function error under `prefix`, naming the list and point.
fn tf_error(prefix: &str, e: TfError) -> JobError {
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
fn check_cache(cache: ByteSize, cell_size: u32) -> Result<(), JobError> {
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

fn check_cell_count(dims: UVec3, cell_size: u32) -> Result<(), JobError> {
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
fn check_store_path(rel: &Path, root: Option<&Path>) -> Result<(), JobError> {
    let outside = |why: &str| JobError::OutsideDataRoot {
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

/// The canonical path of `rel` under the canonical `data_root`, refusing
/// anything that leaves it (symbolic links included).
fn confine(rel: &Path, data_root: &Path) -> Result<PathBuf, JobError> {
    check_store_path(rel, Some(data_root))?;
    let root = data_root.canonicalize().map_err(|e| {
        invalid(
            "dataset.store",
            format!("the data root {} cannot be used: {e}", data_root.display()),
        )
    })?;
    let joined = root.join(rel);
    let canonical = match joined.canonicalize() {
        Ok(path) => path,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(JobError::NotFound {
                path: rel.display().to_string(),
            });
        }
        Err(e) => {
            return Err(invalid(
                "dataset.store",
                format!(
                    "{} cannot be resolved under the data root: {e}",
                    rel.display()
                ),
            ));
        }
    };
    if !canonical.starts_with(&root) {
        return Err(JobError::OutsideDataRoot {
            path: rel.display().to_string(),
            root: Some(data_root.to_path_buf()),
            why: format!(
                "it leads to {} through a symbolic link",
                canonical.display()
            ),
        });
    }
    if !canonical.is_file() {
        return Err(invalid(
            "dataset.store",
            format!("{} is not a file", rel.display()),
        ));
    }
    Ok(canonical)
}

fn check_range(field: &str, value: u32, lo: u32, hi: u32) -> Result<(), JobError> {
    if value < lo || value > hi {
        return Err(invalid(
            field,
            format!("{value} must be between {lo} and {hi}"),
        ));
    }
    Ok(())
}

fn invalid(field: &str, reason: impl fmt::Display) -> JobError {
    JobError::Invalid {
        field: field.to_string(),
        reason: reason.to_string(),
    }
}

fn dims_text(d: UVec3) -> String {
    format!("{}x{}x{}", d.x, d.y, d.z)
}

fn bits3(v: Vec3) -> [u32; 3] {
    v.to_array().map(f32::to_bits)
}

/// Turns a deserialisation error into a [`JobError`]: text that is not TOML
/// at all is [`JobError::Toml`]; otherwise the error is about the spec's
/// shape and is reported against the field its span points into.
fn shape_error(text: &str, e: &toml::de::Error) -> JobError {
    let Ok(doc) = toml::de::DeTable::parse(text) else {
        return JobError::Toml(e.to_string().trim_end().to_string());
    };
    let mut reason = e.message().trim_end().to_string();
    let located = e
        .span()
        .and_then(|span| Some((field_at(doc.get_ref(), &span)?, span)));
    let field = match located {
        Some((path, span)) => {
            let (line, column) = line_column(text, span.start);
            reason.push_str(&format!(" (line {line}, column {column})"));
            path.join(".")
        }
        // The whole document: a missing top-level table.
        None => "job spec".to_string(),
    };
    JobError::Invalid { field, reason }
}

/// The dotted key path of the innermost key or value whose span holds
/// `span` whole.
fn field_at(table: &toml::de::DeTable<'_>, span: &std::ops::Range<usize>) -> Option<Vec<String>> {
    let holds = |s: std::ops::Range<usize>| s.start <= span.start && span.end <= s.end;
    for (key, value) in table {
        let name = key.get_ref().to_string();
        if holds(key.span()) {
            return Some(vec![name]);
        }
        if let Some(mut inner) = value_field_at(value.get_ref(), span) {
            if let Some(first) = inner.first_mut()
                && first.starts_with('[')
            {
                // An array index joins its key: `keys[2]`.
                let index = std::mem::take(first);
                inner[0] = format!("{name}{index}");
            } else {
                inner.insert(0, name);
            }
            return Some(inner);
        }
        if holds(value.span()) {
            return Some(vec![name]);
        }
    }
    None
}

fn value_field_at(
    value: &toml::de::DeValue<'_>,
    span: &std::ops::Range<usize>,
) -> Option<Vec<String>> {
    match value {
        toml::de::DeValue::Table(table) => field_at(table, span),
        toml::de::DeValue::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                let s = item.span();
                let inner = value_field_at(item.get_ref(), span);
                if inner.is_some() || (s.start <= span.start && span.end <= s.end) {
                    let mut path = inner.unwrap_or_default();
                    match path.first_mut() {
                        Some(first) if first.starts_with('[') => {
                            *first = format!("[{i}]{first}");
                        }
                        _ => path.insert(0, format!("[{i}]")),
                    }
                    return Some(path);
                }
            }
            None
        }
        _ => None,
    }
}

/// 1-based line and column (in characters) of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let mut offset = offset.min(text.len());
    while !text.is_char_boundary(offset) {
        offset -= 1;
    }
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

/// [`ViewPath`]'s serde form with unknown keys denied (the camera module's
/// own form ignores them).
#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
enum StrictPath {
    Orbit {
        axis: Axis,
        #[serde(default)]
        start_deg: f32,
        step_deg: f32,
        frames: u32,
        #[serde(default = "default_orbit_distance")]
        distance: f32,
        #[serde(default)]
        elevation_deg: f32,
    },
    Keyframes {
        keys: Vec<StrictKey>,
    },
}

fn default_orbit_distance() -> f32 {
    crate::camera::DEFAULT_ORBIT_DISTANCE
}

/// [`Keyframe`]'s serde form with unknown keys denied.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StrictKey {
    eye: Exact<3>,
    #[serde(default)]
    target: Exact<3>,
    #[serde(default = "default_up")]
    up: Exact<3>,
    #[serde(default = "default_key_frames")]
    frames: u32,
    #[serde(default)]
    jump: bool,
}

fn default_up() -> Exact<3> {
    Exact([0.0, 1.0, 0.0])
}

/// `N` numbers, no more and no fewer (serde's own arrays ignore extra
/// elements in TOML, so `[0, 0.5, 7]` would silently lose the 7).
#[derive(Clone, Copy)]
struct Exact<const N: usize>([f32; N]);

impl<const N: usize> Default for Exact<N> {
    fn default() -> Exact<N> {
        Exact([0.0; N])
    }
}

impl<'de, const N: usize> Deserialize<'de> for Exact<N> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Exact<N>, D::Error> {
        let numbers = Vec::<f32>::deserialize(deserializer)?;
        <[f32; N]>::try_from(numbers.as_slice())
            .map(Exact)
            .map_err(|_| {
                serde::de::Error::custom(format!("expected {N} numbers, found {}", numbers.len()))
            })
    }
}

/// A list of control points of exactly `N` numbers each.
fn exact_points<'de, D: Deserializer<'de>, const N: usize>(
    deserializer: D,
) -> Result<Option<Vec<[f32; N]>>, D::Error> {
    let points = Vec::<Exact<N>>::deserialize(deserializer)?;
    Ok(Some(points.into_iter().map(|p| p.0).collect()))
}

fn default_key_frames() -> u32 {
    10
}

fn strict_path<'de, D: Deserializer<'de>>(deserializer: D) -> Result<ViewPath, D::Error> {
    Ok(match StrictPath::deserialize(deserializer)? {
        StrictPath::Orbit {
            axis,
            start_deg,
            step_deg,
            frames,
            distance,
            elevation_deg,
        } => ViewPath::Orbit {
            axis,
            start_deg,
            step_deg,
            frames,
            distance,
            elevation_deg,
        },
        StrictPath::Keyframes { keys } => ViewPath::Keyframes {
            keys: keys
                .into_iter()
                .map(|k| Keyframe {
                    eye: k.eye.0,
                    target: k.target.0,
                    up: k.up.0,
                    frames: k.frames,
                    jump: k.jump,
                })
                .collect(),
        },
    })
}

#[cfg(test)]
mod tests {
    use expect_test::{Expect, expect};
    use proptest::prelude::*;
    use proptest::test_runner::{Config, TestRunner};

    use super::*;
    use crate::format::test_util::{TempDir, temp_dir};
    use crate::store::write_store;

    /// A small scene job.
    const BASE: &str = r#"
[dataset]
scene = "simple"
size = 32
[path]
kind = "orbit"
axis = "y"
start_deg = 0.0
step_deg = 1.0
frames = 4
distance = 2.5
"#;

    /// A small store job (the store made by [`data_root`]).
    const STORE_BASE: &str = r#"
[dataset]
store = "volumes/small.pvs"
[path]
kind = "orbit"
axis = "x"
start_deg = 10.0
step_deg = 2.0
frames = 3
distance = 3.0
"#;

    /// The example of the job-spec documentation, every field given.
    const FULL: &str = r#"
name = "capsid rotation"            # optional, default derived from dataset
[dataset]
scene = "capsid"                    # built-in scene name
size = 256
[transfer_function]
preset = "capsid"
[image]
width = 256                         # default 256
height = 256
[camera]
projection = "orthographic"         # or "perspective"
zoom = 1.0
[path]
kind = "orbit"
axis = "y"
start_deg = 0.0
step_deg = 1.0
frames = 120
distance = 2.5
[sampling]
interp = "trilinear"                # or "nearest"
step = 1.0                          # voxels
shading = true
early_termination = 0.99
[execution]
algorithm = "auto"
tile_size = 16
cell_size = 16
cache_per_worker = "256MiB"
frames_per_phase = 10
prefetch_window = 4
transport = "grpc"
"#;

    /// A keyframed store job with an inline transfer function.
    const KEYED: &str = r#"
name = "fly-by"
[dataset]
store = "./volumes/small.pvs"
[transfer_function]
opacity = [[0, 0.0], [40, 0.0], [200, 0.5]]
color = [[0, 1.0, 0.5, 0.2], [255, 1.0, 1.0, 1.0]]
[image]
width = 40
height = 30
[camera]
projection = "perspective"
zoom = 1.5
[[path.keys]]
eye = [0.0, 0.0, 2.5]
frames = 3
[[path.keys]]
eye = [2.5, 0.0, 0.0]
jump = true
[[path.keys]]
eye = [0.0, 2.5, 0.5]
up = [0.0, 0.0, 1.0]
[path]
kind = "keyframes"
[sampling]
interp = "nearest"
step = 0.5
shading = false
early_termination = 1.0
[execution]
algorithm = "rayfront"
cache_per_worker = 1048576
transport = "quic"
"#;

    /// A data root holding `volumes/small.pvs`: the simple scene, 24³ in 8³
    /// cells.
    fn data_root() -> TempDir {
        let dir = temp_dir("job");
        std::fs::create_dir_all(dir.join("volumes")).unwrap();
        let source = SceneSource::new(make_scene("simple", 24).unwrap(), 8).unwrap();
        write_store(&source, &dir.join("volumes/small.pvs"), &mut |_, _| {}).unwrap();
        dir
    }

    /// What parsing and resolving `text` under `root` gives, with the root
    /// written as `<root>`.
    fn outcome(text: &str, root: &Path) -> String {
        match JobSpec::from_toml(text).and_then(|s| s.resolve(root)) {
            Ok(job) => format!(
                "ok: {:?} {} frames {}x{} cell {} cache {} {:?} {}",
                job.name,
                job.frames(),
                job.width,
                job.height,
                job.cell_size,
                ByteSize(job.params.cache_bytes),
                job.params.kind,
                job.transport.name()
            ),
            Err(e) => {
                let canonical = root.canonicalize().unwrap();
                e.to_string()
                    .replace(&canonical.display().to_string(), "<root>")
                    .replace(&root.display().to_string(), "<root>")
            }
        }
    }

    fn check(text: &str, expect: Expect) {
        let root = data_root();
        expect.assert_eq(&outcome(text, &root));
    }

    /// `base` with the first `from` replaced by `to`.
    fn edit(base: &str, from: &str, to: &str) -> String {
        assert!(base.contains(from), "{from:?} is not in the spec");
        base.replacen(from, to, 1)
    }

    #[test]
    fn accepts_the_documented_examples() {
        check(
            FULL,
            expect![[
                r#"ok: "capsid rotation" 120 frames 256x256 cell 16 cache 256 MiB Auto grpc"#
            ]],
        );
        check(
            BASE,
            expect![[r#"ok: "simple 32" 4 frames 256x256 cell 32 cache 256 MiB Auto grpc"#]],
        );
        check(
            STORE_BASE,
            expect![[r#"ok: "small" 3 frames 256x256 cell 8 cache 256 MiB Auto grpc"#]],
        );
        check(
            KEYED,
            expect![[r#"ok: "fly-by" 5 frames 40x30 cell 8 cache 1 MiB RayFront quic"#]],
        );
    }

    #[test]
    fn resolves_typed_values() {
        let root = data_root();
        let job = JobSpec::from_toml(KEYED).unwrap().resolve(&root).unwrap();
        let store_path = root.canonicalize().unwrap().join("volumes/small.pvs");
        assert_eq!(job.dataset, DatasetRef::Store { path: store_path });
        assert_eq!(job.dims, UVec3::splat(24));
        assert_eq!(job.settings.interp, Interp::Nearest);
        assert_eq!(job.settings.step_voxels, 0.5);
        assert_eq!(job.settings.shading, None);
        assert_eq!(job.settings.early_termination, 1.0);
        assert_eq!(job.tf.opacity, vec![[0.0, 0.0], [40.0, 0.0], [200.0, 0.5]]);
        assert!(
            job.cameras
                .iter()
                .all(|c| c.projection == Projection::Perspective)
        );
        assert_eq!(job.params.kind, SchedulerKind::RayFront);
        assert_eq!(job.params.cache_bytes, 1 << 20);
        assert_eq!(job.params.seed, AlgoParams::default().seed);

        let demo = demo_spec().resolve(Path::new("/nonexistent")).unwrap();
        assert_eq!(demo.frames(), 120);
        assert_eq!(demo_spec().frames(), 120);
        assert_eq!(
            demo.dataset,
            DatasetRef::Scene {
                name: "capsid".into(),
                size: 256
            }
        );
        assert_eq!(demo.tf, make_scene("capsid", 256).unwrap().preset());
        assert_eq!(demo.settings.shading, Some(Shading::default()));
        assert_eq!(demo.params.kind, SchedulerKind::Auto);
        assert_eq!(demo.transport, Transport::Grpc);
        // The cameras are the path's, around the scene's dims and spacing.
        let expected = ViewPath::orbit(Axis::Y, 0.0, 1.0, 120).cameras(
            demo.dims,
            demo.spacing,
            Projection::Orthographic,
            1.0,
        );
        assert_eq!(demo.cameras, expected);
    }

    #[test]
    fn default_transfer_functions() {
        let root = data_root();
        let store = StoreSource::open(&root.join("volumes/small.pvs")).unwrap();
        let job = JobSpec::from_toml(STORE_BASE)
            .unwrap()
            .resolve(&root)
            .unwrap();
        assert_eq!(job.tf, preset("soft", store.value_range()).unwrap());
        let named = edit(
            STORE_BASE,
            "[path]",
            "[transfer_function]\npreset = \"bone\"\n[path]",
        );
        let job = JobSpec::from_toml(&named).unwrap().resolve(&root).unwrap();
        assert_eq!(job.tf, preset("bone", store.value_range()).unwrap());
        let job = JobSpec::from_toml(BASE).unwrap().resolve(&root).unwrap();
        assert_eq!(job.tf, make_scene("simple", 32).unwrap().preset());
    }

    #[test]
    fn to_toml_round_trips() {
        for text in [FULL, BASE, STORE_BASE, KEYED] {
            let spec = JobSpec::from_toml(text).unwrap();
            let again = JobSpec::from_toml(&spec.to_toml()).unwrap();
            assert_eq!(again, spec, "{}", spec.to_toml());
        }
        let demo = demo_spec();
        assert_eq!(JobSpec::from_toml(&demo.to_toml()).unwrap(), demo);
        expect![[r#"
            name = "capsid rotation"

            [dataset]
            scene = "capsid"
            size = 256

            [image]
            width = 256
            height = 256

            [camera]
            projection = "orthographic"
            zoom = 1.0

            [path]
            kind = "orbit"
            axis = "y"
            start_deg = 0.0
            step_deg = 1.0
            frames = 120
            distance = 2.5
            elevation_deg = 0.0

            [sampling]
            interp = "trilinear"
            step = 1.0
            shading = true
            early_termination = 0.99

            [execution]
            algorithm = "auto"
            tile_size = 16
            cache_per_worker = "256MiB"
            frames_per_phase = 10
            prefetch_window = 4
            transport = "grpc"
        "#]]
        .assert_eq(&demo.to_toml());
    }

    #[test]
    fn resolution_is_deterministic() {
        // Two data roots holding the same file, as on two workers.
        let (a, b) = (data_root(), data_root());
        for text in [FULL, KEYED, STORE_BASE] {
            let spec = JobSpec::from_toml(text).unwrap();
            let (ja, jb) = (spec.resolve(&a).unwrap(), spec.resolve(&b).unwrap());
            let bits = |job: &ResolvedJob| -> Vec<[u32; 11]> {
                job.cameras
                    .iter()
                    .map(|c| {
                        let [e0, e1, e2] = bits3(c.eye);
                        let [t0, t1, t2] = bits3(c.target);
                        let [u0, u1, u2] = bits3(c.up);
                        [
                            e0,
                            e1,
                            e2,
                            t0,
                            t1,
                            t2,
                            u0,
                            u1,
                            u2,
                            c.fov_y_deg.to_bits(),
                            c.ortho_height.to_bits(),
                        ]
                    })
                    .collect()
            };
            assert_eq!(bits(&ja), bits(&jb));
            assert_eq!(bits(&ja), bits(&spec.resolve(&a).unwrap()));
            // Everything but the store's own path is identical.
            let strip = |mut job: ResolvedJob| {
                job.dataset = DatasetRef::Scene {
                    name: String::new(),
                    size: 0,
                };
                job
            };
            assert_eq!(strip(ja), strip(jb));
        }
    }

    #[test]
    fn open_source_opens_the_resolved_dataset() {
        let root = data_root();
        let job = JobSpec::from_toml(STORE_BASE)
            .unwrap()
            .resolve(&root)
            .unwrap();
        let source = job.open_source().unwrap();
        assert_eq!(source.grid().dims(), job.dims);
        assert_eq!(source.grid().cell_size(), 8);
        assert!(
            source.describe().contains("small.pvs"),
            "{}",
            source.describe()
        );

        let scene = JobSpec::from_toml(&edit(BASE, "[path]", "[path]"))
            .unwrap()
            .resolve(&root)
            .unwrap();
        let source = scene.open_source().unwrap();
        assert_eq!(source.grid().cell_size(), DEFAULT_CELL_SIZE);
        assert_eq!(source.grid().dims(), scene.dims);

        // A store replaced after resolution is refused, not silently used.
        let other = SceneSource::new(make_scene("simple", 24).unwrap(), 12).unwrap();
        let path = root.join("volumes/small.pvs");
        std::fs::remove_file(&path).unwrap();
        write_store(&other, &path, &mut |_, _| {}).unwrap();
        let err = job.open_source().unwrap_err().to_string();
        assert!(err.starts_with("dataset.store: "), "{err}");
        assert!(err.contains("changed since the job was resolved"), "{err}");
    }

    #[test]
    fn rejects_bad_datasets() {
        check(
            &edit(BASE, "scene = \"simple\"", "scene = \"blob\""),
            expect![[
                r#"dataset.scene: unknown scene "blob" (known: simple, capsid, density, head)"#
            ]],
        );
        check(
            &edit(BASE, "size = 32", "size = 0"),
            expect![[r#"dataset.size: 0 must be between 1 and 4096"#]],
        );
        check(
            &edit(BASE, "size = 32", "size = 4097"),
            expect![[r#"dataset.size: 4097 must be between 1 and 4096"#]],
        );
        check(
            &edit(BASE, "size = 32", "store = \"volumes/small.pvs\""),
            expect![[r#"dataset: give exactly one of `scene` and `store`, not both"#]],
        );
        check(
            &edit(BASE, "scene = \"simple\"\nsize = 32", ""),
            expect![[r#"dataset: give a built-in `scene` or a `store` path"#]],
        );
        check(
            &edit(STORE_BASE, "[path]", "[execution]\ncell_size = 16\n[path]"),
            expect![[
                r#"execution.cell_size: 16 differs from the store's cell size 8: a store keeps the cell size it was written with (leave cell_size out, or convert again with --cell 16)"#
            ]],
        );
        check(
            &edit(STORE_BASE, "[path]", "[execution]\ncell_size = 8\n[path]"),
            expect![[r#"ok: "small" 3 frames 256x256 cell 8 cache 256 MiB Auto grpc"#]],
        );
        check(
            &edit(STORE_BASE, "[dataset]", "[dataset]\nsize = 24"),
            expect![[r#"dataset.size: applies only to a scene (a store has its own dims)"#]],
        );
        check(
            &edit(
                &edit(BASE, "size = 32", "size = 4096"),
                "[path]",
                "[execution]\ncell_size = 1\n[path]",
            ),
            expect![[
                r#"execution.cell_size: 1 cuts the 4096x4096x4096 volume into 68719476736 cells; at most 16777216 are allowed (use larger cells)"#
            ]],
        );
    }

    #[test]
    fn confines_store_paths_to_the_data_root() {
        let store = |path: &str| edit(STORE_BASE, "volumes/small.pvs", path);
        check(
            &store("/etc/passwd.pvs"),
            expect![[
                r#"dataset.store: "/etc/passwd.pvs" is outside the data root <root> (it is absolute; give a path relative to the data root)"#
            ]],
        );
        check(
            &store("../../etc/passwd.pvs"),
            expect![[
                r#"dataset.store: "../../etc/passwd.pvs" is outside the data root <root> (it has a `..` component)"#
            ]],
        );
        check(
            &store("../../etc/passwd"),
            expect![[
                r#"dataset.store: "../../etc/passwd" is outside the data root <root> (it has a `..` component)"#
            ]],
        );
        check(
            &store("volumes/../volumes/small.pvs"),
            expect![[
                r#"dataset.store: "volumes/../volumes/small.pvs" is outside the data root <root> (it has a `..` component)"#
            ]],
        );
        check(
            &store("volumes/x.pvs"),
            expect![[r#"dataset.store: volumes/x.pvs does not exist under the data root"#]],
        );
        check(
            &store("volumes/head.raw"),
            expect![[
                r#"dataset.store: "volumes/head.raw" is not a bricked store: its name must end in .pvs (convert a volume with `paravol convert`)"#
            ]],
        );
        check(
            &store(""),
            expect![[
                r#"dataset.store: "" is not a bricked store: its name must end in .pvs (convert a volume with `paravol convert`)"#
            ]],
        );
        // from_toml leaves the store path to resolve, which names the root;
        // validate checks its shape without one.
        let spec = JobSpec::from_toml(&store("../x.pvs")).unwrap();
        let err = spec.validate().unwrap_err();
        expect![[
            r#"dataset.store: "../x.pvs" is outside the data root (it has a `..` component)"#
        ]]
        .assert_eq(&err.to_string());

        let root = data_root();
        std::fs::create_dir_all(root.join("dir.pvs")).unwrap();
        std::fs::write(root.join("volumes/bad.pvs"), b"not a store at all").unwrap();
        expect![[r#"dataset.store: dir.pvs is not a file"#]]
            .assert_eq(&outcome(&store("dir.pvs"), &root));
        expect![[r#"dataset.store: <root>/volumes/bad.pvs: not a paravol store (it starts with [6e, 6f, 74, 20, 61, 20, 73, 74], not the magic "PARAVOLS")"#]]
            .assert_eq(&outcome(&store("volumes/bad.pvs"), &root));
        let missing_root = root.join("no-such-root");
        let err = JobSpec::from_toml(STORE_BASE)
            .unwrap()
            .resolve(&missing_root)
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("dataset.store: the data root") && err.contains("no-such-root"),
            "{err}"
        );
    }

    #[cfg(unix)]
    #[test]
    fn symbolic_links_may_not_escape() {
        use std::os::unix::fs::symlink;
        let outside = data_root();
        let root = data_root();
        let store = |path: &str| edit(STORE_BASE, "volumes/small.pvs", path);
        let target = outside.join("volumes/small.pvs");
        symlink(&target, root.join("volumes/link.pvs")).unwrap();
        symlink(outside.join("volumes"), root.join("elsewhere")).unwrap();
        symlink(root.join("volumes/small.pvs"), root.join("inside.pvs")).unwrap();
        for path in ["volumes/link.pvs", "elsewhere/small.pvs"] {
            let err = JobSpec::from_toml(&store(path))
                .unwrap()
                .resolve(&root)
                .unwrap_err();
            assert!(
                matches!(err, JobError::OutsideDataRoot { .. }),
                "{path}: {err}"
            );
            let text = err.to_string();
            assert!(
                text.starts_with(&format!(
                    "dataset.store: \"{path}\" is outside the data root {}",
                    root.display()
                )) && text.contains("through a symbolic link"),
                "{text}"
            );
        }
        // A link that stays inside the root is fine.
        let job = JobSpec::from_toml(&store("inside.pvs"))
            .unwrap()
            .resolve(&root)
            .unwrap();
        let canonical = root.canonicalize().unwrap().join("volumes/small.pvs");
        assert_eq!(job.dataset, DatasetRef::Store { path: canonical });
        // A dangling link is a missing file.
        symlink(root.join("gone.pvs"), root.join("dangling.pvs")).unwrap();
        expect![[r#"dataset.store: dangling.pvs does not exist under the data root"#]]
            .assert_eq(&outcome(&store("dangling.pvs"), &root));
    }

    #[test]
    fn rejects_out_of_range_numbers() {
        let with = |table: &str| format!("{BASE}{table}\n");
        check(
            &with("[image]\nwidth = 0"),
            expect![[r#"image.width: 0 must be between 1 and 16384"#]],
        );
        check(
            &with("[image]\nheight = 16385"),
            expect![[r#"image.height: 16385 must be between 1 and 16384"#]],
        );
        check(
            &with("[image]\nwidth = -3"),
            expect![[
                r#"image.width: invalid value: integer `-3`, expected u32 (line 13, column 9)"#
            ]],
        );
        check(
            &with("[image]\nwidth = \"wide\""),
            expect![[
                r#"image.width: invalid type: string "wide", expected u32 (line 13, column 9)"#
            ]],
        );
        check(
            &with("[execution]\ntile_size = 0"),
            expect![[r#"execution.tile_size: 0 must be between 1 and 1024"#]],
        );
        check(
            &with("[execution]\ntile_size = 1025"),
            expect![[r#"execution.tile_size: 1025 must be between 1 and 1024"#]],
        );
        check(
            &with("[execution]\ncell_size = 0"),
            expect![[r#"execution.cell_size: 0 must be between 1 and 256"#]],
        );
        check(
            &with("[execution]\ncell_size = 257"),
            expect![[r#"execution.cell_size: 257 must be between 1 and 256"#]],
        );
        check(
            &with("[sampling]\nstep = 0.001"),
            expect![[r#"sampling.step: 0.001 must be a finite number between 0.01 and 64 voxels"#]],
        );
        check(
            &with("[sampling]\nstep = 65"),
            expect![[r#"sampling.step: 65 must be a finite number between 0.01 and 64 voxels"#]],
        );
        check(
            &with("[sampling]\nstep = nan"),
            expect![[r#"sampling.step: NaN must be a finite number between 0.01 and 64 voxels"#]],
        );
        check(
            &with("[sampling]\nearly_termination = 0"),
            expect![[
                r#"sampling.early_termination: 0 must be a finite number above 0 (1 or more turns it off)"#
            ]],
        );
        check(
            &with("[sampling]\nearly_termination = -0.5"),
            expect![[
                r#"sampling.early_termination: -0.5 must be a finite number above 0 (1 or more turns it off)"#
            ]],
        );
        check(
            &with("[sampling]\nearly_termination = nan"),
            expect![[
                r#"sampling.early_termination: NaN must be a finite number above 0 (1 or more turns it off)"#
            ]],
        );
        check(
            &with("[camera]\nzoom = 0"),
            expect![[r#"camera.zoom: 0 must be a finite number above 0 and below 10000"#]],
        );
        check(
            &with("[camera]\nzoom = -2"),
            expect![[r#"camera.zoom: -2 must be a finite number above 0 and below 10000"#]],
        );
        check(
            &with("[camera]\nzoom = inf"),
            expect![[r#"camera.zoom: inf must be a finite number above 0 and below 10000"#]],
        );
        check(
            &with("[camera]\nzoom = nan"),
            expect![[r#"camera.zoom: NaN must be a finite number above 0 and below 10000"#]],
        );
        check(
            &with("[execution]\nframes_per_phase = 0"),
            expect![[r#"execution.frames_per_phase: 0 must be between 1 and 1000"#]],
        );
        check(
            &with("[execution]\nframes_per_phase = 1001"),
            expect![[r#"execution.frames_per_phase: 1001 must be between 1 and 1000"#]],
        );
        check(
            &with("[execution]\nprefetch_window = 1025"),
            expect![[r#"execution.prefetch_window: 1025 must be between 0 and 1024"#]],
        );
        check(
            &with("[execution]\nprefetch_window = 0"),
            expect![[r#"ok: "simple 32" 4 frames 256x256 cell 32 cache 256 MiB Auto grpc"#]],
        );
    }

    #[test]
    fn rejects_bad_cache_sizes() {
        let with = |cache: &str| format!("{BASE}[execution]\ncache_per_worker = {cache}\n");
        check(
            &with("\"1KiB\""),
            expect![
                "execution.cache_per_worker: 1 KiB cannot hold one cell (one 32³ cell needs 182.5 KiB)"
            ],
        );
        check(
            &with("32255"),
            expect![
                "execution.cache_per_worker: 31.5 KiB cannot hold one cell (one 32³ cell needs 182.5 KiB)"
            ],
        );
        check(
            &with("32256"),
            expect![
                "execution.cache_per_worker: 31.5 KiB cannot hold one cell (one 32³ cell needs 182.5 KiB)"
            ],
        );
        check(
            &format!("{BASE}[execution]\ncell_size = 64\ncache_per_worker = \"1MiB\"\n"),
            expect![
                "execution.cache_per_worker: 1 MiB cannot hold one cell (one 64³ cell needs 1.2 MiB)"
            ],
        );
        check(
            &with("\"2TiB\""),
            expect![[r#"execution.cache_per_worker: 2 TiB is more than 1 TiB"#]],
        );
        check(
            &with("\"1 TiB\""),
            expect![[r#"ok: "simple 32" 4 frames 256x256 cell 32 cache 1 TiB Auto grpc"#]],
        );
        check(
            &with("-5"),
            expect![[r#"execution.cache_per_worker: -5 bytes is negative (line 13, column 20)"#]],
        );
        check(
            &with("\"256MB\""),
            expect![[
                r#"execution.cache_per_worker: "256MB": the unit "MB" is ambiguous; use KiB, MiB, GiB or TiB (powers of 1024) (line 13, column 20)"#
            ]],
        );
        check(
            &with("\"lots\""),
            expect![[
                r#"execution.cache_per_worker: "lots" is not a byte size: write bytes as an integer or a string like "256MiB" (units B, KiB, MiB, GiB, TiB) (line 13, column 20)"#
            ]],
        );
        check(
            &with("\"99999999999999GiB\""),
            expect![[
                r#"execution.cache_per_worker: "99999999999999GiB" is too large a byte size (line 13, column 20)"#
            ]],
        );
        check(
            &with("1.5"),
            expect![[
                r#"execution.cache_per_worker: invalid type: floating point `1.5`, expected bytes as an integer or a string like "256MiB" (line 13, column 20)"#
            ]],
        );
        // A store's own cell size decides how much one cell needs.
        check(
            &format!("{STORE_BASE}[execution]\ncache_per_worker = 7000\n"),
            expect![
                "execution.cache_per_worker: 6.8 KiB cannot hold one cell (one 8³ cell needs 7 KiB)"
            ],
        );
    }

    #[test]
    fn rejects_unknown_names() {
        let with = |table: &str| format!("{BASE}{table}\n");
        check(
            &with("[execution]\nalgorithm = \"fastest\""),
            expect![[
                r#"execution.algorithm: unknown variant `fastest`, expected one of `auto`, `cellflow`, `activeray`, `rayfront`, `scanline`, `spiral`, `hilbert` (line 13, column 13)"#
            ]],
        );
        check(
            &with("[execution]\ntransport = \"tcp\""),
            expect![[
                r#"execution.transport: unknown variant `tcp`, expected `grpc` or `quic` (line 13, column 13)"#
            ]],
        );
        check(
            &with("[sampling]\ninterp = \"cubic\""),
            expect![[
                r#"sampling.interp: unknown variant `cubic`, expected `nearest` or `trilinear` (line 13, column 10)"#
            ]],
        );
        check(
            &with("[camera]\nprojection = \"ortho\""),
            expect![[
                r#"camera.projection: unknown variant `ortho`, expected `orthographic` or `perspective` (line 13, column 14)"#
            ]],
        );
        check(
            &edit(BASE, "axis = \"y\"", "axis = \"w\""),
            expect!["path: unknown variant `w`, expected one of `x`, `y`, `z` (line 5, column 1)"],
        );
        check(
            &edit(BASE, "kind = \"orbit\"", "kind = \"spiral\""),
            expect![
                "path.kind: unknown variant `spiral`, expected `orbit` or `keyframes` (line 6, column 8)"
            ],
        );
        check(
            &with("[transfer_function]\npreset = \"rainbow\""),
            expect![[
                r#"transfer_function.preset: unknown preset "rainbow" (known: simple, capsid, density, head, bone, soft)"#
            ]],
        );
    }

    #[test]
    fn rejects_bad_transfer_functions() {
        let with = |table: &str| format!("{BASE}[transfer_function]\n{table}\n");
        check(
            &with("opacity = [[10, 0.0], [0, 0.5]]\ncolor = [[0, 1, 1, 1]]"),
            expect![[r#"transfer_function.opacity: point 1: points must be sorted by value"#]],
        );
        check(
            &with("opacity = [[0, 2.0]]\ncolor = [[0, 1, 1, 1]]"),
            expect![[r#"transfer_function.opacity: point 0: opacity must lie in [0, 1]"#]],
        );
        check(
            &with("opacity = [[0, 0.5]]\ncolor = [[0, 1, nan, 1]]"),
            expect![[r#"transfer_function.color: point 0: values must be finite"#]],
        );
        check(
            &with("opacity = []\ncolor = [[0, 1, 1, 1]]"),
            expect![[r#"transfer_function.opacity: needs at least one control point"#]],
        );
        check(
            &with("opacity = [[0, 0.5]]"),
            expect![[
                r#"transfer_function.color: missing: an inline transfer function needs both `opacity` and `color`"#
            ]],
        );
        check(
            &with("preset = \"bone\"\nopacity = [[0, 0.5]]"),
            expect![[
                r#"transfer_function: give either `preset` or inline `opacity` and `color`, not both"#
            ]],
        );
        check(
            &with(""),
            expect![[
                r#"transfer_function: give a `preset` or inline `opacity` and `color` (or leave the table out for the default)"#
            ]],
        );
        check(
            &with("opacity = [[0, 0.5], [1, 0.5, 7]]\ncolor = [[0, 1, 1, 1]]"),
            expect!["transfer_function.opacity: expected 2 numbers, found 3 (line 13, column 11)"],
        );
    }

    #[test]
    fn rejects_bad_paths() {
        check(
            &edit(BASE, "frames = 4", "frames = 0"),
            expect![[r#"path.frames: 0 must be between 1 and 100000"#]],
        );
        check(
            &edit(BASE, "frames = 4", "frames = 100001"),
            expect![[r#"path.frames: 100001 must be between 1 and 100000"#]],
        );
        check(
            &edit(BASE, "distance = 2.5", "distance = -1"),
            expect![[r#"path: orbit distance -1: must be positive"#]],
        );
        check(
            &edit(BASE, "step_deg = 1.0", "step_deg = inf"),
            expect![[r#"path: orbit angles must be finite"#]],
        );
        check(
            &edit(BASE, "step_deg = 1.0", "step_deg = 3e38"),
            expect![[r#"path: frame 2: eye and target must be finite and distinct"#]],
        );
        check(
            &edit(BASE, "step_deg = 1.0\n", ""),
            expect!["path: missing field `step_deg` (line 5, column 1)"],
        );
        let keyed = |keys: &str| {
            format!(
                "[dataset]\nscene = \"simple\"\nsize = 16\n[path]\nkind = \"keyframes\"\n{keys}"
            )
        };
        check(
            &keyed("keys = []"),
            expect![[r#"path.keys: a keyframe path needs at least one key"#]],
        );
        check(
            &keyed("[[path.keys]]\neye = [1, 0]"),
            expect!["path: expected 3 numbers, found 2 (line 4, column 1)"],
        );
        check(
            &keyed("[[path.keys]]\neye = [1, 0, 0]\ntarget = [1, 0, 0]"),
            expect![[r#"path: keyframe 0: eye equals target"#]],
        );
        check(
            &keyed(
                "[[path.keys]]\neye = [1, 0, 0]\nframes = 100001\n[[path.keys]]\neye = [0, 1, 0]",
            ),
            expect![[r#"path.keys[0].frames: 100001 must be between 0 and 100000"#]],
        );
        check(
            &keyed(&"[[path.keys]]\neye = [1, 0, 0]\nframes = 60000\n".repeat(3)),
            expect![[r#"path.keys: the keyframes make 120001 frames; at most 100000 are allowed"#]],
        );
        check(
            &keyed(
                "[[path.keys]]\neye = [1, 0, 0]\nframes = 4000000000\n[[path.keys]]\neye = [0, 1, 0]",
            ),
            expect![[r#"path.keys[0].frames: 4000000000 must be between 0 and 100000"#]],
        );
    }

    #[test]
    fn rejects_unknown_fields_naming_the_key() {
        check(
            &format!("nmae = \"x\"\n{BASE}"),
            expect![[
                r#"nmae: unknown field `nmae`, expected one of `name`, `dataset`, `transfer_function`, `image`, `camera`, `path`, `sampling`, `execution` (line 1, column 1)"#
            ]],
        );
        check(
            &edit(BASE, "size = 32", "sise = 32"),
            expect![[
                r#"dataset.sise: unknown field `sise`, expected one of `scene`, `size`, `store` (line 4, column 1)"#
            ]],
        );
        check(
            &format!("{BASE}[image]\nwidht = 3\n"),
            expect![[
                r#"image.widht: unknown field `widht`, expected `width` or `height` (line 13, column 1)"#
            ]],
        );
        check(
            &format!("{BASE}[execution]\ncellsize = 3\n"),
            expect![[
                r#"execution.cellsize: unknown field `cellsize`, expected one of `algorithm`, `tile_size`, `cell_size`, `cache_per_worker`, `frames_per_phase`, `prefetch_window`, `transport` (line 13, column 1)"#
            ]],
        );
        check(
            &format!("{BASE}[sampling]\nshade = true\n"),
            expect![[
                r#"sampling.shade: unknown field `shade`, expected one of `interp`, `step`, `shading`, `early_termination` (line 13, column 1)"#
            ]],
        );
        check(
            &format!("{BASE}[camera]\nfov = 30\n"),
            expect![[
                r#"camera.fov: unknown field `fov`, expected `projection` or `zoom` (line 13, column 1)"#
            ]],
        );
        check(
            &format!("{BASE}[transfer_function]\npresets = \"bone\"\n"),
            expect![[
                r#"transfer_function.presets: unknown field `presets`, expected one of `preset`, `opacity`, `color` (line 13, column 1)"#
            ]],
        );
        check(
            &edit(BASE, "distance = 2.5", "distance = 2.5\nelevaton_deg = 5"),
            expect![
                "path: unknown field `elevaton_deg`, expected one of `axis`, `start_deg`, `step_deg`, `frames`, `distance`, `elevation_deg` (line 5, column 1)"
            ],
        );
        check(
            "[dataset]\nscene = \"simple\"\n[path]\nkind = \"keyframes\"\n[[path.keys]]\neyes = [1, 0, 0]\n",
            expect![[
                r#"path: unknown field `eyes`, expected one of `eye`, `target`, `up`, `frames`, `jump` (line 3, column 1)"#
            ]],
        );
        check(
            &edit(BASE, "[dataset]\nscene = \"simple\"\nsize = 32\n", ""),
            expect!["job spec: missing field `dataset`"],
        );
    }

    #[test]
    fn rejects_malformed_toml_and_bad_names() {
        check(
            "[dataset\nscene = 1",
            expect![[r#"
                the job spec is not valid TOML: TOML parse error at line 1, column 9
                  |
                1 | [dataset
                  |         ^
                unclosed table, expected `]`"#]],
        );
        check(
            &format!("{BASE}[image]\nwidth = 3\nwidth = 4\n"),
            expect![[r#"
                the job spec is not valid TOML: TOML parse error at line 14, column 1
                   |
                14 | width = 4
                   | ^^^^^
                duplicate key"#]],
        );
        check(
            &format!("name = \"\"\n{BASE}"),
            expect![[r#"name: must have 1 to 200 characters, not only spaces"#]],
        );
        check(
            &format!("name = \"a\\u0007b\"\n{BASE}"),
            expect![[r#"name: must not contain control characters"#]],
        );
        let huge = format!("{BASE}# {}\n", "x".repeat(MAX_SPEC_BYTES));
        check(
            &huge,
            expect!["the job spec is 1048707 bytes long; at most 1048576 bytes are accepted"],
        );
    }

    #[test]
    fn byte_sizes() {
        let parse = |s: &str| ByteSize::parse(s).map(|b| b.0);
        assert_eq!(parse("4096"), Ok(4096));
        assert_eq!(parse("1KiB"), Ok(1024));
        assert_eq!(parse(" 3 MiB "), Ok(3 << 20));
        assert_eq!(parse("2GiB"), Ok(2 << 30));
        assert_eq!(parse("1TiB"), Ok(1 << 40));
        assert_eq!(parse("7B"), Ok(7));
        assert!(parse("").is_err());
        assert!(parse("MiB").is_err());
        assert!(parse("1.5GiB").is_err());
        assert!(parse("20000000TiB").is_err());
        assert!(parse("-1").is_err());
        assert_eq!(ByteSize(256 << 20).to_string(), "256 MiB");
        assert_eq!(ByteSize(32256).to_string(), "31.5 KiB");
        assert_eq!(ByteSize(100).to_string(), "100 B");
        assert_eq!(ByteSize(0).compact(), "0");
        assert_eq!(ByteSize(3 << 30).compact(), "3GiB");
        assert_eq!(ByteSize(1000).compact(), "1000");
    }

    #[test]
    fn prepared_cell_bytes_match_the_planner() {
        assert_eq!(prepared_cell_bytes_for(16), 20 * 20 * 20 * 4 + 256);
        let source = SceneSource::new(make_scene("simple", 16).unwrap(), 8).unwrap();
        let grid = source.grid();
        let tf = make_scene("simple", 16).unwrap().preset();
        let cameras = ViewPath::orbit(Axis::Y, 0.0, 1.0, 1).cameras(
            grid.dims(),
            source.spacing(),
            Projection::Orthographic,
            1.0,
        );
        let plan = crate::schedule::plan::JobPlan::new(
            grid,
            source.spacing(),
            &|id| source.cell_range(id),
            &tf,
            &RenderSettings::default(),
            &cameras,
            8,
            8,
            4,
            &[crate::schedule::plan::NodeId(0)],
            AlgoParams::default(),
        )
        .unwrap();
        assert_eq!(
            crate::schedule::auto::prepared_cell_bytes(&plan),
            prepared_cell_bytes_for(8)
        );
    }

    /// Texts spliced into specs by the mutation proptest.
    const TOKENS: &[&str] = &[
        "0",
        "-1",
        "1e40",
        "nan",
        "inf",
        "4096",
        "100001",
        "\"",
        "'",
        "[",
        "]",
        "[[",
        "=",
        ".",
        "..",
        "/",
        "\n",
        "#",
        "{",
        "}",
        ",",
        "true",
        "\"../x.pvs\"",
        "\"/etc/x.pvs\"",
        "kind = \"keyframes\"\n",
        "[path]\n",
        "[[path.keys]]\neye = [0, 0, 0]\n",
        "x",
        "é",
        "\u{0}",
        "3e38",
        "\"1KiB\"",
        "frames = 0\n",
        "preset = \"soft\"\n",
        "\"volumes/small.pvs\"",
        "\"volumes/link.pvs\"",
        "\"dir.pvs\"",
        "scene",
        "store",
    ];

    /// Values put in place of a line's value by the mutation proptest.
    const VALUES: &[&str] = &[
        "0",
        "-1",
        "1",
        "2",
        "64",
        "257",
        "1000",
        "1024",
        "4096",
        "16385",
        "100001",
        "4294967296",
        "1e40",
        "3e38",
        "0.001",
        "nan",
        "inf",
        "-inf",
        "true",
        "\"\"",
        "\"x\"",
        "[]",
        "[0]",
        "[1, 2, 3]",
        "[[0, 0.5, 1]]",
        "[[0, 0.5]]",
        "\"../x.pvs\"",
        "\"/etc/x.pvs\"",
        "\"volumes/link.pvs\"",
        "\"dir.pvs\"",
        "\"volumes/small.pvs\"",
        "\"1KiB\"",
        "\"1TiB\"",
        "\"soft\"",
        "\"keyframes\"",
        "\"orbit\"",
        "\"perspective\"",
        "\"nearest\"",
        "\"quic\"",
        "\"cellflow\"",
        "\"density\"",
        "\"head\"",
    ];

    /// Applies `(op, position, token, length)` edits to `base`: splices on
    /// chars, or a line's value replaced by one of [`VALUES`].
    fn mutate(base: &str, edits: &[(u8, usize, usize, usize)]) -> String {
        let mut chars: Vec<char> = base.chars().collect();
        for &(op, pos, token, len) in edits {
            if op % 5 >= 3 {
                let text: String = chars.iter().collect();
                let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
                let n = lines.len().max(1);
                if let Some(line) = lines.get_mut(pos % n)
                    && let Some(eq) = line.find(" = ")
                {
                    line.truncate(eq + 3);
                    line.push_str(VALUES[token % VALUES.len()]);
                }
                chars = lines.join("\n").chars().collect();
                continue;
            }
            let pos = pos % (chars.len() + 1);
            let token: Vec<char> = TOKENS[token % TOKENS.len()].chars().collect();
            match op % 5 {
                0 => {
                    chars.splice(pos..pos, token);
                }
                1 => {
                    let end = (pos + len % 12).min(chars.len());
                    chars.drain(pos..end);
                }
                _ => {
                    let end = (pos + 1).min(chars.len());
                    chars.splice(pos..end, token);
                }
            }
        }
        chars.into_iter().collect()
    }

    /// Parsing, resolving and re-serialising never panic, and whatever
    /// parses round-trips through `to_toml`.
    fn never_panics(text: &str, root: &Path) {
        if let Ok(spec) = JobSpec::from_toml(text) {
            let again = JobSpec::from_toml(&spec.to_toml());
            assert_eq!(again.ok().as_ref(), Some(&spec), "{text}");
            let _ = spec.frames();
            if let Ok(job) = spec.resolve(root) {
                let _ = job.open_source();
            }
        }
    }

    /// Runs `cases` cases of `strategy` through [`never_panics`] on a fresh
    /// runner (a runner counts its successes across runs).
    fn run_cases<S: Strategy>(cases: u32, strategy: S, text: impl Fn(S::Value) -> String)
    where
        S::Value: std::fmt::Debug,
    {
        let root = data_root();
        #[cfg(unix)]
        {
            let outside = data_root();
            std::os::unix::fs::symlink(
                outside.join("volumes/small.pvs"),
                root.join("volumes/link.pvs"),
            )
            .unwrap();
        }
        std::fs::create_dir_all(root.join("dir.pvs")).unwrap();
        let mut runner = TestRunner::new(Config {
            cases,
            failure_persistence: None,
            ..Config::default()
        });
        runner
            .run(&strategy, |value| {
                never_panics(&text(value), &root);
                Ok(())
            })
            .unwrap();
    }

    #[test]
    fn mutated_specs_never_panic() {
        let edit = (any::<u8>(), any::<usize>(), any::<usize>(), any::<usize>());
        let base = |i: usize| [FULL, BASE, STORE_BASE, KEYED][i];
        // Any edits, mostly breaking the syntax...
        run_cases(
            600,
            (0..4usize, proptest::collection::vec(edit, 1..6)),
            |(i, edits)| mutate(base(i), &edits),
        );
        // ...and values replaced, which mostly keep valid TOML and so reach
        // the checks and the resolution.
        let value_edit = (3u8..5, any::<usize>(), any::<usize>(), any::<usize>());
        run_cases(
            600,
            (0..4usize, proptest::collection::vec(value_edit, 1..3)),
            |(i, edits)| mutate(base(i), &edits),
        );
    }

    #[test]
    fn random_bytes_never_panic() {
        run_cases(
            400,
            proptest::collection::vec(any::<u8>(), 0..400),
            |bytes| String::from_utf8_lossy(&bytes).into_owned(),
        );
        // Plain ASCII reaches the parser's deeper states more often.
        run_cases(400, "[ -~\n]{0,300}", |text: String| text);
    }
}
