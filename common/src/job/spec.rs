//! The job spec's schema: the serde form of every table, with its defaults.
//!
//! Invariants:
//! - every table denies unknown keys;
//! - each default is written once, as a constant in the parent module or in
//!   [`crate::camera`], [`crate::render`] or [`AlgoParams`], and the
//!   `Default` impls here use them; front ends (`paravol render` flags)
//!   start from these defaults rather than keeping their own;
//! - [`JobSpec::to_toml`] and [`JobSpec::from_toml`] round-trip: parsing the
//!   printed form gives an equal spec.

use serde::{Deserialize, Serialize};

use super::strict::{exact_points, strict_path};
use super::{
    ByteSize, DEFAULT_CACHE_BYTES, DEFAULT_IMAGE_SIDE, DEFAULT_ORBIT_FRAMES,
    DEFAULT_ORBIT_STEP_DEG, DEFAULT_SCENE, DEFAULT_SCENE_SIZE, DEFAULT_TILE_SIZE,
};
use crate::camera::{Axis, Framing, Projection, ViewPath};
use crate::render::Quality;
use crate::render::sample::Interp;
use crate::schedule::params::{AlgoParams, SchedulerKind};

impl JobSpec {
    /// The demo job's spec (see [`demo_spec`](super::demo_spec)): the
    /// default scene at the default size on the default orbit, every other
    /// table at its default.
    pub fn demo_spec() -> JobSpec {
        JobSpec {
            name: Some("capsid rotation".into()),
            dataset: DatasetSpec {
                scene: Some(DEFAULT_SCENE.into()),
                size: Some(DEFAULT_SCENE_SIZE),
                ..DatasetSpec::default()
            },
            transfer_function: None,
            image: ImageSpec::default(),
            camera: CameraSpec::default(),
            path: default_path(),
            sampling: SamplingSpec::default(),
            execution: ExecutionSpec::default(),
        }
    }
}

/// The default camera path: [`DEFAULT_ORBIT_FRAMES`] frames around the y
/// axis, [`DEFAULT_ORBIT_STEP_DEG`] apart, starting at 0°, at the default
/// distance and elevation.
pub fn default_path() -> ViewPath {
    ViewPath::orbit(Axis::Y, 0.0, DEFAULT_ORBIT_STEP_DEG, DEFAULT_ORBIT_FRAMES)
}

impl JobSpec {
    /// A spec of `dataset` with every other table at its default (the
    /// default orbit, no name): what a bare `paravol render` starts from.
    pub fn with_dataset(dataset: DatasetSpec) -> JobSpec {
        JobSpec {
            name: None,
            dataset,
            ..JobSpec::demo_spec()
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

/// `[dataset]`: exactly one of a built-in scene, a store and a volume file.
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
    /// Volume file (raw+JSON, NIfTI, MRC/CCP4, NRRD), relative to the data
    /// root, read whole through [`crate::format`] and cut into
    /// `execution.cell_size` cells.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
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
    /// What the view fits before zoom: `"sphere"` (default, the bounding
    /// sphere: the whole volume shows at every angle) or `"extent"` (half
    /// the largest side: one pixel per voxel face-on at zoom 1.02, for
    /// benchmarks). See docs/conventions.md.
    #[serde(skip_serializing_if = "is_default_framing")]
    pub framing: Framing,
}

fn is_default_framing(framing: &Framing) -> bool {
    *framing == Framing::default()
}

impl Default for CameraSpec {
    fn default() -> CameraSpec {
        CameraSpec {
            projection: Projection::Orthographic,
            zoom: 1.0,
            framing: Framing::default(),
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
    /// How samples are classified: `"exact"` (default),
    /// `"preclassified"` (classify voxels once per job, interpolate the
    /// classified colour and opacity; faster, changes pixels where the
    /// transfer function bends) or `"quantised"` (preclassified, shaded through
    /// quantised normals and a per-frame table). See docs/conventions.md.
    #[serde(skip_serializing_if = "is_default_quality")]
    pub quality: Quality,
}

fn is_default_quality(quality: &Quality) -> bool {
    *quality == Quality::default()
}

impl Default for SamplingSpec {
    fn default() -> SamplingSpec {
        SamplingSpec {
            interp: Interp::Trilinear,
            step: crate::render::DEFAULT_STEP,
            shading: true,
            early_termination: crate::render::DEFAULT_EARLY_TERMINATION,
            quality: Quality::Exact,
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
    /// The fewest tiles a worker should be dealt: with many workers the
    /// tile edge is halved (down to one pixel) until each has this many;
    /// default 32, 0 deals `tile_size` tiles as they are.
    pub tiles_per_node: u32,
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
    /// One-process renders (`paravol render --job`) stream cells through
    /// the out-of-core RayFront within `cache_per_worker`, reading each once
    /// per phase; a cluster ignores it (its workers always keep within their
    /// cache). Default off. It never changes a pixel.
    #[serde(skip_serializing_if = "is_false")]
    pub out_of_core: bool,
}

fn is_false(value: &bool) -> bool {
    !*value
}

impl Default for ExecutionSpec {
    fn default() -> ExecutionSpec {
        let params = AlgoParams::default();
        ExecutionSpec {
            algorithm: SchedulerKind::Auto,
            tile_size: DEFAULT_TILE_SIZE,
            tiles_per_node: params.tiles_per_node,
            cell_size: None,
            cache_per_worker: ByteSize(DEFAULT_CACHE_BYTES),
            frames_per_phase: params.frames_per_phase,
            prefetch_window: params.prefetch_window,
            transport: Transport::Grpc,
            out_of_core: false,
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
