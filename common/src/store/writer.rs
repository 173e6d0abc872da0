//! Writing a store from any [`CellSource`].
//!
//! Invariants:
//! - cells are pulled from the source in bounded batches (at most
//!   [`BATCH_BYTES`] of blocks at a time), so converting a huge procedural
//!   scene never holds more than one batch of blocks;
//! - the output depends only on the source's cells: batches are compressed in
//!   parallel but written in cell order, with a fixed zstd level, so the same
//!   source always gives byte-identical files whatever the thread count;
//! - the file is written under a temporary name in the target's directory
//!   and renamed over the target only once complete and synced, so the final
//!   path never holds a half-written store; on failure the temporary file is
//!   removed.

use std::cell::RefCell;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;
use zstd::bulk::Compressor;

use super::layout::{
    CellKind, ENTRY_BYTES, HEADER_BYTES, IndexEntry, RawEntry, RawHeader, checksum,
};
use super::{MAX_BLOCK_BYTES, MAX_NAME_BYTES, StoreError, StoreSummary, ZSTD_LEVEL, display};
use crate::cell::{APRON, CellGrid, CellId, footprint_range};
use crate::source::CellSource;
use crate::volume::{ValueRange, VoxelType, check_dims};

/// Most bytes of uncompressed blocks held at once by one batch.
const BATCH_BYTES: usize = 64 << 20;

/// Most cells in one batch (enough to keep every core busy).
const BATCH_CELLS: usize = 512;

/// Writes `source` as a store at `path`, pulling its cells in bounded
/// batches and calling `progress(done, total)` after each batch.
///
/// Cells whose whole block (apron included) is one value are recorded in the
/// index by that value alone; every other cell is stored zstd-compressed.
/// The file appears at `path` only when complete.
pub fn write_store(
    source: &dyn CellSource,
    path: &Path,
    progress: &mut dyn FnMut(u32, u32),
) -> Result<StoreSummary, StoreError> {
    let shown = display(path);
    let grid = checked_grid(source, &shown)?;
    let temp = temp_path(path, &shown)?;
    let file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&temp)
        .map_err(|e| StoreError::Io {
            path: display(&temp),
            action: "creating the temporary file".into(),
            source: e,
        })?;
    let result = write_body(source, grid, file, &shown, progress).and_then(|summary| {
        std::fs::rename(&temp, path).map_err(|e| StoreError::Io {
            path: shown.clone(),
            action: format!("renaming {} into place", display(&temp)),
            source: e,
        })?;
        Ok(summary)
    });
    if result.is_err() {
        // Best effort: the write already failed, and that error is the one
        // worth reporting.
        let _ = std::fs::remove_file(&temp);
    }
    result
}

/// The source's grid after checking that a store can hold it.
fn checked_grid(source: &dyn CellSource, path: &str) -> Result<CellGrid, StoreError> {
    let invalid = |message: String| StoreError::InvalidSource {
        path: path.to_string(),
        message,
    };
    let grid = source.grid();
    let d = grid.dims();
    check_dims(u64::from(d.x), u64::from(d.y), u64::from(d.z))
        .map_err(|e| invalid(e.to_string()))?;
    let n_cells = super::cell_count(d, grid.cell_size())
        .ok_or_else(|| invalid("the grid has more than 2^32 - 1 cells".into()))?;
    debug_assert_eq!(n_cells, grid.n_cells());
    let block_bytes = grid.block_voxels() as u64 * source.voxel_type().size_bytes() as u64;
    if block_bytes > MAX_BLOCK_BYTES {
        return Err(invalid(format!(
            "a block of cell size {} is {block_bytes} bytes, more than the store's limit of {MAX_BLOCK_BYTES}",
            grid.cell_size()
        )));
    }
    let spacing = source.spacing();
    if !(spacing.is_finite() && spacing.min_element() > 0.0) {
        return Err(invalid(format!(
            "spacing {:?} is not positive and finite",
            spacing.to_array()
        )));
    }
    Ok(grid)
}

/// A temporary name beside `path`, unique within this process.
fn temp_path(path: &Path, shown: &str) -> Result<PathBuf, StoreError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = path
        .file_name()
        .ok_or_else(|| StoreError::InvalidSource {
            path: shown.to_string(),
            message: "the path names no file".into(),
        })?
        .to_string_lossy();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    Ok(path.with_file_name(format!(".{name}.{}-{n}.tmp", std::process::id())))
}

/// One cell, ready to write.
enum Prepared {
    /// A constant block.
    Constant { bits: u32, range: ValueRange },
    /// A compressed block.
    Stored {
        frame: Vec<u8>,
        checksum: u64,
        range: ValueRange,
    },
}

/// Streams the header placeholder, the cell frames and the index into
/// `file`, then fills in the header and syncs.
fn write_body(
    source: &dyn CellSource,
    grid: CellGrid,
    file: File,
    path: &str,
    progress: &mut dyn FnMut(u32, u32),
) -> Result<StoreSummary, StoreError> {
    let io = |action: &str| {
        let action = action.to_string();
        move |source| StoreError::Io {
            path: path.to_string(),
            action,
            source,
        }
    };
    let voxel_type = source.voxel_type();
    let name = truncated_name(&source.describe());
    let n_cells = grid.n_cells();
    let block_bytes = grid.block_voxels() * voxel_type.size_bytes();
    let mut out = BufWriter::with_capacity(1 << 20, file);
    out.write_all(&[0u8; HEADER_BYTES])
        .and_then(|()| out.write_all(name.as_bytes()))
        .map_err(io("writing the header"))?;
    let mut offset = (HEADER_BYTES + name.len()) as u64;

    let mut summary = StoreSummary {
        cells_total: n_cells,
        cells_stored: 0,
        cells_constant: 0,
        raw_bytes: 0,
        compressed_bytes: 0,
        volume_bytes: crate::volume::voxel_count(grid.dims()) as u64
            * voxel_type.size_bytes() as u64,
        file_bytes: 0,
        ratio: 1.0,
    };
    let mut entries: Vec<IndexEntry> = Vec::with_capacity(n_cells as usize);
    let mut value_range: Option<ValueRange> = None;
    let batch_cells = (BATCH_BYTES / block_bytes).clamp(1, BATCH_CELLS) as u32;
    let mut start = 0u32;
    while start < n_cells {
        let end = start.saturating_add(batch_cells).min(n_cells);
        let batch: Vec<Prepared> = (start..end)
            .into_par_iter()
            .map(|i| prepare(source, &grid, voxel_type, CellId(i), path))
            .collect::<Result<_, _>>()?;
        for prepared in batch {
            let entry = match prepared {
                Prepared::Constant { bits, range } => {
                    summary.cells_constant += 1;
                    IndexEntry {
                        kind: CellKind::Constant { bits },
                        range,
                    }
                }
                Prepared::Stored {
                    frame,
                    checksum,
                    range,
                } => {
                    out.write_all(&frame).map_err(io("writing cell data"))?;
                    let compressed_bytes = u32::try_from(frame.len())
                        .expect("invariant: a frame of a block within MAX_BLOCK_BYTES fits u32");
                    let entry = IndexEntry {
                        kind: CellKind::Stored {
                            offset,
                            compressed_bytes,
                            checksum,
                        },
                        range,
                    };
                    offset += frame.len() as u64;
                    summary.cells_stored += 1;
                    summary.raw_bytes += block_bytes as u64;
                    summary.compressed_bytes += frame.len() as u64;
                    entry
                }
            };
            value_range = Some(value_range.map_or(entry.range, |r| r.union(entry.range)));
            entries.push(entry);
        }
        progress(end, n_cells);
        start = end;
    }

    let mut index = Vec::with_capacity(entries.len() * ENTRY_BYTES);
    for entry in &entries {
        RawEntry::from_entry(entry).encode_into(&mut index);
    }
    out.write_all(&index).map_err(io("writing the index"))?;
    let file = out
        .into_inner()
        .map_err(|e| io("writing the index")(e.into_error()))?;
    let header = RawHeader::new(
        grid.dims(),
        source.spacing(),
        voxel_type,
        grid.cell_size(),
        APRON,
        n_cells,
        offset,
        value_range.expect("invariant: a grid has at least one cell"),
        name.len() as u32,
        checksum(&index),
    );
    file.write_all_at(&header.encode(name.as_bytes()), 0)
        .map_err(io("writing the header"))?;
    file.sync_all().map_err(io("syncing the file"))?;

    summary.file_bytes = offset + index.len() as u64;
    if summary.compressed_bytes > 0 {
        summary.ratio = summary.raw_bytes as f64 / summary.compressed_bytes as f64;
    }
    Ok(summary)
}

/// The source's description cut to at most [`MAX_NAME_BYTES`] at a
/// character boundary.
fn truncated_name(name: &str) -> String {
    let mut end = name.len().min(MAX_NAME_BYTES);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    name[..end].to_string()
}

/// Loads one cell from the source, checks it, and compresses it unless it
/// is constant.
fn prepare(
    source: &dyn CellSource,
    grid: &CellGrid,
    voxel_type: VoxelType,
    id: CellId,
    path: &str,
) -> Result<Prepared, StoreError> {
    let invalid = |message: String| StoreError::InvalidSource {
        path: path.to_string(),
        message: format!("{id}: {message}"),
    };
    let cell = source.load_cell(id).map_err(|e| StoreError::Source {
        path: path.to_string(),
        cell: id,
        source: e,
    })?;
    if cell.id != id || cell.coords != grid.coords(id) || cell.cell_size != grid.cell_size() {
        return Err(invalid(format!(
            "the source returned {} at {:?} with cell size {}",
            cell.id, cell.coords, cell.cell_size
        )));
    }
    if cell.voxels.voxel_type() != voxel_type || cell.voxels.len() != grid.block_voxels() {
        return Err(invalid(format!(
            "the source returned {} {} voxels instead of {} {}",
            cell.voxels.len(),
            cell.voxels.voxel_type().name(),
            grid.block_voxels(),
            voxel_type.name()
        )));
    }
    if let Some(i) = cell.voxels.first_non_finite() {
        return Err(invalid(format!(
            "block voxel {i} is {}: NaN and infinite voxels are rejected",
            cell.voxels.get_f32(i)
        )));
    }
    // Recomputed rather than trusted, so the index always matches the data.
    let range = footprint_range(&cell);
    let bytes = cell.voxels.to_le_bytes();
    let size = voxel_type.size_bytes();
    let first = &bytes[..size];
    if bytes.chunks_exact(size).all(|v| v == first) {
        let mut bits = [0u8; 4];
        bits[..size].copy_from_slice(first);
        return Ok(Prepared::Constant {
            bits: u32::from_le_bytes(bits),
            range,
        });
    }
    let frame = compress(&bytes).map_err(|e| StoreError::Io {
        path: path.to_string(),
        action: format!("compressing {id}"),
        source: e,
    })?;
    Ok(Prepared::Stored {
        frame,
        checksum: checksum(&bytes),
        range,
    })
}

/// Compresses a block with this thread's reusable compressor.
fn compress(bytes: &[u8]) -> std::io::Result<Vec<u8>> {
    thread_local! {
        static COMPRESSOR: RefCell<Option<Compressor<'static>>> = const { RefCell::new(None) };
    }
    COMPRESSOR.with(|slot| {
        let mut slot = slot.borrow_mut();
        if slot.is_none() {
            *slot = Some(Compressor::new(ZSTD_LEVEL)?);
        }
        slot.as_mut()
            .expect("invariant: the compressor was just created")
            .compress(bytes)
    })
}
