//! paravol's pure core: volumes, cells, scenes, transfer functions, cameras,
//! ray casting, images and metrics.
//!
//! Invariants:
//! - no networking and no async runtime: this crate knows no tokio, tonic,
//!   quinn or prost; file I/O lives only in `format` and `store`;
//! - a frame's pixels depend only on the volume, the transfer function, the
//!   camera and the sampling settings (see `render`).
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod camera;
pub mod cell;
pub mod format;
pub mod image;
pub mod job;
pub mod render;
pub mod scene;
pub mod schedule;
pub mod sim;
pub mod source;
pub mod stats;
pub mod store;
pub mod tf;
pub mod tile;
pub mod units;
pub mod volume;
