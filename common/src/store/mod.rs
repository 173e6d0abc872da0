//! The bricked store: paravol's on-disk form of a volume, one `.pvs` file
//! holding a header, each non-constant cell's apron'd block compressed with
//! zstd, and a cell index. Workers read their home cells from it and
//! out-of-core rendering reads cells from it one at a time.
//!
//! [`write_store`] converts any [`CellSource`](crate::source::CellSource)
//! (a volume, a procedural scene, another store) pulling cells in bounded
//! batches; [`StoreSource`] is itself a `CellSource` that reads one cell per
//! request.
//!
//! # Empty and constant cells
//!
//! A cell whose whole block (apron included) is one value, bit for bit, is
//! *constant*: the index records that value and no block is stored, read or
//! decompressed; the reader materialises the block by filling it. Every other
//! cell is stored. Transfer-function emptiness is not decided here: it
//! depends on the transfer function, so the renderer decides it at render
//! time from the per-cell footprint range in the index
//! ([`CellSource::cell_range`](crate::source::CellSource::cell_range), no
//! I/O) and never asks for a cell its transfer function makes transparent.
//!
//! # File layout
//!
//! All integers and floats are little-endian. The file is, in order: the
//! 96-byte header, the name, the cell data region (zstd frames, one per
//! stored cell), and the index, which ends the file.
//!
//! Header:
//!
//! | offset | bytes | field |
//! |-------:|------:|-------|
//! | 0  | 8 | magic `PARAVOLS` |
//! | 8  | 4 | format version, u32 ([`FORMAT_VERSION`]) |
//! | 12 | 4 | fixed header size, u32 (96) |
//! | 16 | 12 | dims x, y, z, u32 each |
//! | 28 | 12 | spacing x, y, z, f32 each |
//! | 40 | 4 | voxel type, u32: 1 = u8, 2 = u16, 3 = f32 |
//! | 44 | 4 | cell size S, u32 |
//! | 48 | 4 | apron, u32 (must equal [`APRON`](crate::cell::APRON)) |
//! | 52 | 4 | number of cells N, u32 (must match dims and S) |
//! | 56 | 8 | byte offset of the index, u64 |
//! | 64 | 8 | whole-volume value range min, max, f32 each |
//! | 72 | 4 | name length L in bytes, u32 (at most [`MAX_NAME_BYTES`]) |
//! | 76 | 4 | reserved, zero |
//! | 80 | 8 | xxh3-64 checksum of the index bytes |
//! | 88 | 8 | xxh3-64 checksum of header bytes 0..88 followed by the name |
//! | 96 | L | name: UTF-8 description of the source |
//!
//! Index: N entries of 40 bytes, in cell-id order (x fastest):
//!
//! | offset | bytes | field |
//! |-------:|------:|-------|
//! | 0  | 8 | byte offset of the cell's zstd frame, u64 (0 if constant) |
//! | 8  | 4 | frame length in bytes, u32 (0 if constant) |
//! | 12 | 4 | kind, u32: 0 = stored, 1 = constant |
//! | 16 | 8 | footprint value range min, max, f32 each |
//! | 24 | 8 | xxh3-64 checksum of the decompressed block (0 if constant) |
//! | 32 | 4 | constant value: native little-endian bits zero-extended (0 if stored) |
//! | 36 | 4 | reserved, zero |
//!
//! A stored block decompresses to exactly `(S + 2*APRON)^3` voxels of the
//! voxel type, x fastest, starting at voxel `coords * S - APRON`, the same
//! block [`CellData::voxels`](crate::cell::CellData) holds.
//!
//! # Invariants
//!
//! - the final path only ever holds a complete store: the writer writes a
//!   temporary file beside it and renames it into place;
//! - the same source always gives a byte-identical file (for one zstd
//!   version), whatever the thread count;
//! - every stored frame lies inside the data region, frames do not overlap,
//!   and each is at most `zstd::compress_bound(block bytes)` long;
//! - each index range is the exact footprint range of the cell's block, and
//!   the header's range is their union;
//! - no voxel is NaN or infinite;
//! - bad input gives a [`StoreError`] naming the file and, for a cell, the
//!   cell; no allocation is sized by an unchecked field: the index is bounded
//!   by the file size, a block by [`MAX_BLOCK_BYTES`], and decompression never
//!   writes past the block size.

mod layout;
mod reader;
mod writer;

use std::path::Path;

use glam::UVec3;

use crate::cell::{CellError, CellId};
use crate::source::SourceError;
use crate::volume::VolumeError;

pub use reader::{StoreSource, read_whole_volume};
pub use writer::write_store;

/// The store format version this build reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// The conventional file extension of a store.
pub const EXTENSION: &str = "pvs";

/// Longest name (source description) a store records, in bytes.
pub const MAX_NAME_BYTES: usize = 4096;

/// Largest uncompressed block a store holds (1 GiB), so no header can make
/// a reader allocate more for one cell.
pub const MAX_BLOCK_BYTES: u64 = 1 << 30;

/// The zstd level the writer uses.
pub const ZSTD_LEVEL: i32 = 3;

/// What [`write_store`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct StoreSummary {
    /// Cells in the grid.
    pub cells_total: u32,
    /// Cells stored as compressed blocks.
    pub cells_stored: u32,
    /// Cells recorded by their constant value alone.
    pub cells_constant: u32,
    /// Uncompressed bytes of the stored blocks (aprons included).
    pub raw_bytes: u64,
    /// Compressed bytes of the stored blocks.
    pub compressed_bytes: u64,
    /// Bytes of the volume's voxels alone (what a raw file would take).
    pub volume_bytes: u64,
    /// Size of the store file.
    pub file_bytes: u64,
    /// `raw_bytes / compressed_bytes`, the zstd ratio over stored blocks
    /// (1.0 when no block is stored).
    pub ratio: f64,
}

/// Errors writing or reading a store. Each names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// The operating system refused an operation.
    #[error("{path}: {action}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What was being done.
        action: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file does not start with the store's magic bytes.
    #[error(
        "{path}: not a paravol store (it starts with {found:02x?}, not the magic \"PARAVOLS\")"
    )]
    BadMagic {
        /// The file.
        path: String,
        /// The first bytes found (up to eight).
        found: Vec<u8>,
    },
    /// The format version is not one this build reads.
    #[error(
        "{path}: store format version {found} is not supported (this build reads version {supported})"
    )]
    UnsupportedVersion {
        /// The file.
        path: String,
        /// The version in the file.
        found: u32,
        /// The version this build reads.
        supported: u32,
    },
    /// The file ends before something it must contain.
    #[error(
        "{path}: truncated: {what} needs the file to reach byte {needed}, but it has {file_bytes} bytes"
    )]
    Truncated {
        /// The file.
        path: String,
        /// What is cut off.
        what: String,
        /// The file length needed.
        needed: u64,
        /// The file length found.
        file_bytes: u64,
    },
    /// A header field is invalid.
    #[error("{path}: bad header: {message}")]
    BadHeader {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// An index entry is invalid.
    #[error("{path}: bad cell index: {message}")]
    BadIndex {
        /// The file.
        path: String,
        /// What is wrong, naming the cell.
        message: String,
    },
    /// A cell's data is invalid.
    #[error("{path}: {cell}: {message}")]
    BadCell {
        /// The file.
        path: String,
        /// The cell.
        cell: CellId,
        /// What is wrong.
        message: String,
    },
    /// Bytes do not match their checksum.
    #[error("{path}: checksum mismatch in {what}: stored {stored:016x}, computed {computed:016x}")]
    Checksum {
        /// The file.
        path: String,
        /// What was checked ("the header", "the cell index", "cell 12").
        what: String,
        /// The checksum in the file.
        stored: u64,
        /// The checksum of the bytes read.
        computed: u64,
    },
    /// A cell id is outside the store's grid.
    #[error("{path}: {source}")]
    Cell {
        /// The file.
        path: String,
        /// The grid error.
        source: CellError,
    },
    /// The source being written cannot be stored.
    #[error("{path}: cannot store this source: {message}")]
    InvalidSource {
        /// The file being written.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// The source being written failed to produce a cell.
    #[error("{path}: the source failed to produce {cell}: {source}")]
    Source {
        /// The file being written.
        path: String,
        /// The cell.
        cell: CellId,
        /// The source's error.
        source: SourceError,
    },
    /// The reassembled voxels do not form a valid volume.
    #[error("{path}: {source}")]
    Volume {
        /// The file.
        path: String,
        /// The volume error.
        source: VolumeError,
    },
}

impl StoreError {
    /// The file the error is about.
    pub fn path(&self) -> &str {
        match self {
            StoreError::Io { path, .. }
            | StoreError::BadMagic { path, .. }
            | StoreError::UnsupportedVersion { path, .. }
            | StoreError::Truncated { path, .. }
            | StoreError::BadHeader { path, .. }
            | StoreError::BadIndex { path, .. }
            | StoreError::BadCell { path, .. }
            | StoreError::Checksum { path, .. }
            | StoreError::Cell { path, .. }
            | StoreError::InvalidSource { path, .. }
            | StoreError::Source { path, .. }
            | StoreError::Volume { path, .. } => path,
        }
    }
}

impl From<StoreError> for SourceError {
    /// A grid error stays a grid error; anything else becomes
    /// [`SourceError::Store`] with the message after the path.
    fn from(err: StoreError) -> SourceError {
        match err {
            StoreError::Cell { source, .. } => SourceError::Cell(source),
            other => {
                let path = other.path().to_string();
                let full = other.to_string();
                let message = full
                    .strip_prefix(path.as_str())
                    .and_then(|rest| rest.strip_prefix(": "))
                    .map_or_else(|| full.clone(), str::to_string);
                SourceError::Store { path, message }
            }
        }
    }
}

/// Number of cells of `dims` in cells of `cell_size`, if it fits in u32
/// (computed in u64, since `CellGrid::n_cells` would overflow).
fn cell_count(dims: UVec3, cell_size: u32) -> Option<u32> {
    if cell_size == 0 {
        return None;
    }
    let s = u64::from(cell_size);
    let per_axis = |d: u32| u64::from(d).div_ceil(s);
    u32::try_from(per_axis(dims.x) * per_axis(dims.y) * per_axis(dims.z)).ok()
}

/// A path as shown in errors.
fn display(path: &Path) -> String {
    path.display().to_string()
}

#[cfg(test)]
mod tests;
