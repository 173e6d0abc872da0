//! Animation job specs: the TOML a user submits, checked and turned into
//! plain typed values ([`ResolvedJob`]) before anything runs. Every front
//! end (`paravol render` flags, job files, `demo`, `bench cluster`) builds a
//! [`JobSpec`] and resolves it once.
//!
//! ```toml
//! name = "capsid rotation"
//! [dataset]
//! scene = "capsid"          # or: store = "volumes/head.pvs", or
//!                           #     file = "volumes/head.nii" (relative to the data root)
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
//! The module is split by concern: `spec.rs` holds the schema and its
//! defaults (`spec.rs`), `check.rs` the checks that need no file,
//! `resolve.rs` the resolution against a [`DatasetOpener`], `toml_error.rs`
//! the error locations, `strict.rs` the serde forms of camera types that deny
//! unknown keys. Byte sizes live in [`crate::units`].
//!
//! [`JobSpec::from_toml`] parses and checks everything that needs no file;
//! [`JobSpec::resolve`] also opens the dataset's header (a scene's geometry,
//! a store's header and index, never its cells; a volume file is read) and
//! derives the cameras.
//!
//! Invariants:
//! - every default and every limit of a job is written once, here or in
//!   [`crate::camera`] (image side, zoom, frames, orbit distance);
//! - every table of the spec denies unknown keys, so a typo is an error that
//!   names the key;
//! - every [`JobError`] names the field path (`image.width`,
//!   `dataset.store`) and the reason;
//! - nothing here panics on any input (proptest in `tests.rs`);
//! - a dataset path is relative and has no `..` component (checked here);
//!   that its canonical form lies inside the data root is the
//!   [`DatasetOpener`]'s job (`paravol_daemon::DataRoot`), because that
//!   needs the file system and `common` opens files only in its format and
//!   store modules;
//! - resolution is deterministic: the same spec and the same files give an
//!   identical [`ResolvedJob`], cameras bit for bit, so the coordinator and
//!   every worker (each resolving with its own data root) agree on every
//!   frame.

use std::fmt;
use std::path::PathBuf;

use glam::{UVec3, Vec3};

use crate::cell::APRON;
use crate::store::StoreError;

mod check;
mod resolve;
mod spec;
mod strict;
mod toml_error;

#[cfg(test)]
mod tests;

pub use crate::camera::{DEFAULT_ORBIT_DISTANCE, MAX_FRAMES, MAX_IMAGE_SIDE, MAX_ZOOM};
pub use crate::tile::DEFAULT_TILE_SIZE;
pub use crate::units::ByteSize;
pub use check::check_relative;
pub use resolve::{DatasetOpener, DatasetRef, ResolvedJob, ScenesOnly, volume_name};
pub use spec::{
    CameraSpec, DatasetSpec, ExecutionSpec, ImageSpec, JobSpec, SamplingSpec, TfSpec, Transport,
    default_path,
};

/// The scene a front end renders when given no dataset.
pub const DEFAULT_SCENE: &str = "capsid";
/// Frames of the default orbit.
pub const DEFAULT_ORBIT_FRAMES: u32 = 120;
/// Degrees between frames of the default orbit.
pub const DEFAULT_ORBIT_STEP_DEG: f32 = 1.0;
/// Eye elevation above the orbit plane, degrees, when a path gives none
/// (the job's, the seed's and, since issue 9, `paravol render`'s).
pub const DEFAULT_ELEVATION_DEG: f32 = 0.0;

/// Largest job spec accepted, in bytes.
pub const MAX_SPEC_BYTES: usize = 1 << 20;
/// Largest scene size, voxels along the longest axis.
pub const MAX_SCENE_SIZE: u32 = 4096;
/// Default scene size.
pub const DEFAULT_SCENE_SIZE: u32 = 256;
/// Default image side, pixels.
pub const DEFAULT_IMAGE_SIDE: u32 = 256;
/// Largest tile edge, pixels.
pub const MAX_TILE_SIZE: u32 = 1024;
/// Largest `execution.tiles_per_node` (a layout's regions are bounded
/// anyway, by `schedule::plan::MAX_REGIONS`).
pub const MAX_TILES_PER_NODE: u32 = 1024;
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
    /// A dataset path leaves the data root.
    #[error(
        "{field}: \"{path}\" is outside the data root{} ({why})",
        root.as_ref().map(|r| format!(" {}", r.display())).unwrap_or_default()
    )]
    OutsideDataRoot {
        /// The job key (`dataset.store`, `dataset.file`).
        field: String,
        /// The path as given.
        path: String,
        /// The data root, when known.
        root: Option<PathBuf>,
        /// How it leaves the root.
        why: String,
    },
    /// A dataset path names no file under the data root.
    #[error("{field}: {path} does not exist under the data root")]
    NotFound {
        /// The job key (`dataset.store`, `dataset.file`).
        field: String,
        /// The path as given.
        path: String,
    },
    /// The store exists but cannot be opened.
    #[error("dataset.store: {0}")]
    Store(#[source] StoreError),
}

/// Bytes a worker keeps per prepared cell of edge `cell_size`: the f32 block
/// with its apron plus bookkeeping (the arithmetic of
/// [`prepared_cell_bytes`](crate::schedule::params::prepared_cell_bytes)).
pub fn prepared_cell_bytes_for(cell_size: u32) -> u64 {
    let side = u64::from(cell_size) + 2 * u64::from(APRON);
    side * side * side * 4 + 256
}

/// An [`JobError::Invalid`] for `field`.
pub(crate) fn invalid(field: &str, reason: impl fmt::Display) -> JobError {
    JobError::Invalid {
        field: field.to_string(),
        reason: reason.to_string(),
    }
}

/// `XxYxZ`.
fn dims_text(d: UVec3) -> String {
    format!("{}x{}x{}", d.x, d.y, d.z)
}

/// The bit patterns of a vector, for exact comparisons.
fn bits3(v: Vec3) -> [u32; 3] {
    v.to_array().map(f32::to_bits)
}

/// The spec of the demo job (`paravol demo`): the capsid scene at 256³,
/// 256 x 256 pixels, 120 frames orbiting the y axis in 1° steps, `auto`.
pub fn demo_spec() -> JobSpec {
    JobSpec::demo_spec()
}
