//! Reading a store: [`StoreSource`] validates the header and index on open
//! and then reads one cell per request with positioned reads.
//!
//! Invariants:
//! - `open` reads only the header, the name and the index, and checks every
//!   field before any allocation sized by it (the index allocation is bounded
//!   by the file's size, a block's by [`MAX_BLOCK_BYTES`]);
//! - `load_cell` reads exactly one cell's frame, decompresses it into a
//!   buffer of exactly the block size (a frame that would produce more fails
//!   without growing it), and verifies the checksum before decoding;
//! - constant cells are materialised from the index without any I/O.

use std::cell::RefCell;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use glam::{UVec3, Vec3};
use zstd::bulk::Decompressor;

use super::layout::{
    CellKind, ENTRY_BYTES, HEADER_BYTES, IndexEntry, MAGIC, RawEntry, RawHeader, checksum,
    header_checksum, voxel_type_from_code,
};
use super::{FORMAT_VERSION, MAX_BLOCK_BYTES, MAX_NAME_BYTES, StoreError, display};
use crate::cell::{APRON, CellData, CellGrid, CellId};
use crate::source::{CellSource, SourceError};
use crate::volume::{ValueRange, Volume, VoxelData, VoxelType, check_dims, voxel_count};

/// Cells read from a store file, one at a time.
///
/// Shareable between threads: reads are positioned (`pread`), so no lock is
/// held while one thread reads and another decompresses.
pub struct StoreSource {
    path: PathBuf,
    shown: String,
    file: File,
    file_bytes: u64,
    grid: CellGrid,
    voxel_type: VoxelType,
    spacing: Vec3,
    name: String,
    value_range: ValueRange,
    entries: Vec<IndexEntry>,
    cells_stored: u32,
    block_bytes: usize,
}

impl std::fmt::Debug for StoreSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The index can hold millions of entries; show a summary instead.
        f.debug_struct("StoreSource")
            .field("path", &self.path)
            .field("name", &self.name)
            .field("grid", &self.grid)
            .field("voxel_type", &self.voxel_type)
            .field("cells_stored", &self.cells_stored)
            .field("file_bytes", &self.file_bytes)
            .finish_non_exhaustive()
    }
}

impl StoreSource {
    /// Opens a store, reading and validating its header and index (not its
    /// cells).
    pub fn open(path: &Path) -> Result<StoreSource, StoreError> {
        let shown = display(path);
        let io = |action: &str, source| StoreError::Io {
            path: shown.clone(),
            action: action.to_string(),
            source,
        };
        let file = File::open(path).map_err(|e| io("opening the store", e))?;
        let file_bytes = file
            .metadata()
            .map_err(|e| io("reading the file's metadata", e))?
            .len();
        let truncated = |what: &str, needed: u64| StoreError::Truncated {
            path: shown.clone(),
            what: what.to_string(),
            needed,
            file_bytes,
        };
        let bad_header = |message: String| StoreError::BadHeader {
            path: shown.clone(),
            message,
        };
        let bad_index = |message: String| StoreError::BadIndex {
            path: shown.clone(),
            message,
        };

        // Magic and version come first, so a file of another kind or a
        // newer version is named as such rather than as corrupt.
        let mut fixed = [0u8; HEADER_BYTES];
        let have = file_bytes.min(HEADER_BYTES as u64) as usize;
        read_exact_at(&file, &mut fixed[..have], 0).map_err(|e| io("reading the header", e))?;
        if have < MAGIC.len() || fixed[..MAGIC.len()] != MAGIC {
            return Err(StoreError::BadMagic {
                path: shown.clone(),
                found: fixed[..have.min(MAGIC.len())].to_vec(),
            });
        }
        if have >= 12 {
            let version = u32::from_le_bytes([fixed[8], fixed[9], fixed[10], fixed[11]]);
            if version != FORMAT_VERSION {
                return Err(StoreError::UnsupportedVersion {
                    path: shown.clone(),
                    found: version,
                    supported: FORMAT_VERSION,
                });
            }
        }
        if have < HEADER_BYTES {
            return Err(truncated("the header", HEADER_BYTES as u64));
        }
        let raw = RawHeader::decode(&fixed);
        if raw.header_bytes as usize != HEADER_BYTES {
            return Err(bad_header(format!(
                "header size {} is not {HEADER_BYTES}",
                raw.header_bytes
            )));
        }
        if raw.name_bytes as usize > MAX_NAME_BYTES {
            return Err(bad_header(format!(
                "name length {} is more than the limit {MAX_NAME_BYTES}",
                raw.name_bytes
            )));
        }
        let data_start = (HEADER_BYTES + raw.name_bytes as usize) as u64;
        if file_bytes < data_start {
            return Err(truncated("the name", data_start));
        }
        let mut name = vec![0u8; raw.name_bytes as usize];
        read_exact_at(&file, &mut name, HEADER_BYTES as u64)
            .map_err(|e| io("reading the name", e))?;
        let computed = header_checksum(&fixed, &name);
        if computed != raw.header_checksum {
            return Err(StoreError::Checksum {
                path: shown.clone(),
                what: "the header".into(),
                stored: raw.header_checksum,
                computed,
            });
        }
        let name =
            String::from_utf8(name).map_err(|_| bad_header("the name is not UTF-8".into()))?;
        if raw.reserved != 0 {
            return Err(bad_header(format!(
                "reserved field is {} instead of 0",
                raw.reserved
            )));
        }

        let [x, y, z] = raw.dims;
        let dims = check_dims(u64::from(x), u64::from(y), u64::from(z))
            .map_err(|e| bad_header(e.to_string()))?;
        let spacing = Vec3::from_array(raw.spacing);
        if !(spacing.is_finite() && spacing.min_element() > 0.0) {
            return Err(bad_header(format!(
                "spacing {:?} is not positive and finite",
                raw.spacing
            )));
        }
        let voxel_type = voxel_type_from_code(raw.voxel_type)
            .ok_or_else(|| bad_header(format!("unknown voxel type code {}", raw.voxel_type)))?;
        if raw.apron != APRON {
            return Err(bad_header(format!(
                "apron {} differs from the {APRON} this build uses",
                raw.apron
            )));
        }
        let grid = CellGrid::new(dims, raw.cell_size).map_err(|e| bad_header(e.to_string()))?;
        match super::cell_count(dims, raw.cell_size) {
            Some(n) if n == raw.n_cells => {}
            expected => {
                return Err(bad_header(format!(
                    "the header says {} cells, but {x}x{y}x{z} voxels in cells of {} make {}",
                    raw.n_cells,
                    raw.cell_size,
                    expected.map_or_else(|| "more than 2^32 - 1".to_string(), |n| n.to_string())
                )));
            }
        }
        let block_bytes_u64 = grid.block_voxels() as u64 * voxel_type.size_bytes() as u64;
        if block_bytes_u64 > MAX_BLOCK_BYTES {
            return Err(bad_header(format!(
                "a block of cell size {} is {block_bytes_u64} bytes, more than the limit {MAX_BLOCK_BYTES}",
                raw.cell_size
            )));
        }
        let block_bytes = block_bytes_u64 as usize;
        let value_range = ValueRange::new(raw.value_range[0], raw.value_range[1]);
        check_range(value_range, voxel_type)
            .map_err(|m| bad_header(format!("whole-volume value range: {m}")))?;

        // The index: its bytes lie between the cell data and the end of the
        // file, so its allocation is bounded by the file's size.
        let index_bytes = u64::from(raw.n_cells) * ENTRY_BYTES as u64;
        if raw.index_offset < data_start {
            return Err(bad_index(format!(
                "index offset {} lies inside the header (which ends at {data_start})",
                raw.index_offset
            )));
        }
        let index_end = raw
            .index_offset
            .checked_add(index_bytes)
            .ok_or_else(|| bad_index(format!("index offset {} is absurd", raw.index_offset)))?;
        if index_end > file_bytes {
            return Err(truncated("the cell index", index_end));
        }
        if index_end < file_bytes {
            return Err(bad_index(format!(
                "{} trailing bytes after the index, which should end the file",
                file_bytes - index_end
            )));
        }
        let mut index = vec![0u8; index_bytes as usize];
        read_exact_at(&file, &mut index, raw.index_offset)
            .map_err(|e| io("reading the cell index", e))?;
        let computed = checksum(&index);
        if computed != raw.index_checksum {
            return Err(StoreError::Checksum {
                path: shown.clone(),
                what: "the cell index".into(),
                stored: raw.index_checksum,
                computed,
            });
        }

        let max_frame = zstd::compress_bound(block_bytes) as u64;
        let data_end = raw.index_offset;
        let mut entries = Vec::with_capacity(raw.n_cells as usize);
        let mut frames: Vec<(u64, u64, u32)> = Vec::new();
        let mut union: Option<ValueRange> = None;
        for (i, chunk) in index.chunks_exact(ENTRY_BYTES).enumerate() {
            let id = CellId(i as u32);
            let bytes: &[u8; ENTRY_BYTES] = chunk
                .try_into()
                .expect("invariant: chunks_exact yields ENTRY_BYTES");
            let entry = RawEntry::decode(bytes)
                .to_entry()
                .map_err(|m| bad_index(format!("{id}: {m}")))?;
            check_range(entry.range, voxel_type)
                .map_err(|m| bad_index(format!("{id}: footprint value range: {m}")))?;
            match entry.kind {
                CellKind::Stored {
                    offset,
                    compressed_bytes,
                    ..
                } => {
                    let len = u64::from(compressed_bytes);
                    if len == 0 || len > max_frame {
                        return Err(bad_index(format!(
                            "{id}: compressed length {len} is absurd for a {block_bytes}-byte block (at most {max_frame})"
                        )));
                    }
                    let end = offset.saturating_add(len);
                    if offset < data_start || end > data_end {
                        let place = if end > file_bytes {
                            "outside the file"
                        } else {
                            "outside the cell data region"
                        };
                        return Err(bad_index(format!(
                            "{id}: data at bytes {offset}..{end} lies {place} (cell data is {data_start}..{data_end}, the file has {file_bytes} bytes)"
                        )));
                    }
                    frames.push((offset, end, id.0));
                }
                CellKind::Constant { bits } => {
                    let value = constant_value(voxel_type, bits).ok_or_else(|| {
                        bad_index(format!(
                            "{id}: constant bits {bits:#x} are not a valid {} value",
                            voxel_type.name()
                        ))
                    })?;
                    if entry.range != ValueRange::new(value, value) {
                        return Err(bad_index(format!(
                            "{id}: a constant cell of value {value} has range [{}, {}]",
                            entry.range.min, entry.range.max
                        )));
                    }
                }
            }
            union = Some(union.map_or(entry.range, |r| r.union(entry.range)));
            entries.push(entry);
        }
        frames.sort_unstable();
        for pair in frames.windows(2) {
            let ((_, a_end, a), (b_start, _, b)) = (pair[0], pair[1]);
            if b_start < a_end {
                return Err(bad_index(format!(
                    "the data of cell {a} and cell {b} overlap"
                )));
            }
        }
        let union = union.expect("invariant: a grid has at least one cell");
        if union != value_range {
            return Err(bad_header(format!(
                "whole-volume value range [{}, {}] differs from the cells' union [{}, {}]",
                value_range.min, value_range.max, union.min, union.max
            )));
        }
        Ok(StoreSource {
            path: path.to_path_buf(),
            shown,
            file,
            file_bytes,
            grid,
            voxel_type,
            spacing,
            name,
            value_range,
            entries,
            cells_stored: frames.len() as u32,
            block_bytes,
        })
    }

    /// The store's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The name recorded by the writer (its source's description).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Size of the store file in bytes.
    pub fn file_bytes(&self) -> u64 {
        self.file_bytes
    }

    /// Number of cells kept as compressed blocks (the rest are constant).
    pub fn cells_stored(&self) -> u32 {
        self.cells_stored
    }

    /// The value of a constant cell, or `None` for a stored cell or an id
    /// outside the grid.
    pub fn constant_value(&self, id: CellId) -> Option<f32> {
        match self.entries.get(id.0 as usize)?.kind {
            CellKind::Constant { bits } => constant_value(self.voxel_type, bits),
            CellKind::Stored { .. } => None,
        }
    }

    /// Reads one cell, with errors as [`StoreError`].
    pub fn read_cell(&self, id: CellId) -> Result<CellData, StoreError> {
        self.grid.check(id).map_err(|e| StoreError::Cell {
            path: self.shown.clone(),
            source: e,
        })?;
        let entry = self.entries[id.0 as usize];
        let bad_cell = |message: String| StoreError::BadCell {
            path: self.shown.clone(),
            cell: id,
            message,
        };
        let n = self.grid.block_voxels();
        let voxels = match entry.kind {
            CellKind::Constant { bits } => match self.voxel_type {
                // The low bytes of `bits` are the native value (checked on
                // open), so these casts are exact.
                VoxelType::U8 => VoxelData::U8(vec![bits as u8; n]),
                VoxelType::U16 => VoxelData::U16(vec![bits as u16; n]),
                VoxelType::F32 => VoxelData::F32(vec![f32::from_bits(bits); n]),
            },
            CellKind::Stored {
                offset,
                compressed_bytes,
                checksum: stored,
            } => {
                let mut frame = vec![0u8; compressed_bytes as usize];
                read_exact_at(&self.file, &mut frame, offset).map_err(|e| {
                    if e.kind() == std::io::ErrorKind::UnexpectedEof {
                        StoreError::Truncated {
                            path: self.shown.clone(),
                            what: format!("the data of {id}"),
                            needed: offset + u64::from(compressed_bytes),
                            file_bytes: self.file.metadata().map_or(0, |m| m.len()),
                        }
                    } else {
                        StoreError::Io {
                            path: self.shown.clone(),
                            action: format!("reading {id}"),
                            source: e,
                        }
                    }
                })?;
                let block = decompress_block(&frame, self.block_bytes).map_err(bad_cell)?;
                let computed = checksum(&block);
                if computed != stored {
                    return Err(StoreError::Checksum {
                        path: self.shown.clone(),
                        what: id.to_string(),
                        stored,
                        computed,
                    });
                }
                let voxels = VoxelData::from_le_bytes(self.voxel_type, &block)
                    .expect("invariant: a block is a whole number of voxels");
                if let Some(i) = voxels.first_non_finite() {
                    return Err(bad_cell(format!(
                        "block voxel {i} is {}: NaN and infinite voxels are rejected",
                        voxels.get_f32(i)
                    )));
                }
                voxels
            }
        };
        let coords = self.grid.coords(id);
        let cell = CellData::from_block(id, coords, self.grid.cell_size(), voxels);
        if cell.range != entry.range {
            return Err(bad_cell(format!(
                "footprint range [{}, {}] differs from the index's [{}, {}]",
                cell.range.min, cell.range.max, entry.range.min, entry.range.max
            )));
        }
        Ok(cell)
    }
}

impl CellSource for StoreSource {
    fn grid(&self) -> CellGrid {
        self.grid
    }

    fn voxel_type(&self) -> VoxelType {
        self.voxel_type
    }

    fn spacing(&self) -> Vec3 {
        self.spacing
    }

    fn cell_range(&self, id: CellId) -> ValueRange {
        self.entries[id.0 as usize].range
    }

    fn load_cell(&self, id: CellId) -> Result<CellData, SourceError> {
        Ok(self.read_cell(id)?)
    }

    fn describe(&self) -> String {
        let file = self
            .path
            .file_name()
            .map_or_else(|| self.shown.clone(), |f| f.to_string_lossy().into_owned());
        format!("store {file} ({})", self.name)
    }

    fn value_range(&self) -> ValueRange {
        self.value_range
    }
}

/// Reassembles the whole volume's core voxels from a store (for
/// verification after `paravol convert`, and tests; it allocates the whole
/// volume).
pub fn read_whole_volume(store: &StoreSource) -> Result<Volume, StoreError> {
    let grid = store.grid;
    let dims = grid.dims();
    let mut data = VoxelData::zeros(store.voxel_type, voxel_count(dims));
    let side = grid.block_side() as usize;
    let apron = APRON as usize;
    for id in grid.ids() {
        let cell = store.read_cell(id)?;
        let base = grid.base(cell.coords).as_uvec3();
        let end = (base + UVec3::splat(grid.cell_size())).min(dims);
        let row = (end.x - base.x) as usize;
        for z in base.z..end.z {
            for y in base.y..end.y {
                let dst =
                    (z as usize * dims.y as usize + y as usize) * dims.x as usize + base.x as usize;
                let lz = (z - base.z) as usize + apron;
                let ly = (y - base.y) as usize + apron;
                let src = (lz * side + ly) * side + apron;
                copy_row(&mut data, dst, &cell.voxels, src, row);
            }
        }
    }
    Volume::new(dims, store.spacing, data).map_err(|e| StoreError::Volume {
        path: store.shown.clone(),
        source: e,
    })
}

/// Copies `len` voxels between buffers of one type.
fn copy_row(dst: &mut VoxelData, dst_start: usize, src: &VoxelData, src_start: usize, len: usize) {
    let (d, s) = (dst_start..dst_start + len, src_start..src_start + len);
    match (dst, src) {
        (VoxelData::U8(a), VoxelData::U8(b)) => a[d].copy_from_slice(&b[s]),
        (VoxelData::U16(a), VoxelData::U16(b)) => a[d].copy_from_slice(&b[s]),
        (VoxelData::F32(a), VoxelData::F32(b)) => a[d].copy_from_slice(&b[s]),
        _ => panic!("invariant: a store's cells share its voxel type"),
    }
}

/// The value of constant-cell bits, if they are a valid value of the type.
fn constant_value(ty: VoxelType, bits: u32) -> Option<f32> {
    match ty {
        VoxelType::U8 => u8::try_from(bits).ok().map(f32::from),
        VoxelType::U16 => u16::try_from(bits).ok().map(f32::from),
        VoxelType::F32 => Some(f32::from_bits(bits)).filter(|v| v.is_finite()),
    }
}

/// Checks that a value range is ordered and finite.
fn check_range(range: ValueRange, ty: VoxelType) -> Result<(), String> {
    let (lo, hi) = match ty {
        VoxelType::U8 => (0.0, f32::from(u8::MAX)),
        VoxelType::U16 => (0.0, f32::from(u16::MAX)),
        VoxelType::F32 => (f32::MIN, f32::MAX),
    };
    // Written so that NaN fails every comparison and is rejected.
    if range.min <= range.max && range.min >= lo && range.max <= hi {
        Ok(())
    } else {
        Err(format!(
            "[{}, {}] is not an ordered range of finite {} values",
            range.min,
            range.max,
            ty.name()
        ))
    }
}

/// Decompresses one frame into exactly `block_bytes` bytes.
///
/// The output buffer has capacity `block_bytes` and zstd never grows it, so
/// a frame that expands further (a "zstd bomb") fails after writing at most
/// that much.
fn decompress_block(frame: &[u8], block_bytes: usize) -> Result<Vec<u8>, String> {
    thread_local! {
        static DECOMPRESSOR: RefCell<Option<Decompressor<'static>>> = const { RefCell::new(None) };
    }
    match zstd::zstd_safe::get_frame_content_size(frame) {
        Ok(Some(declared)) if declared != block_bytes as u64 => {
            return Err(format!(
                "its zstd frame declares {declared} bytes but a block is {block_bytes} bytes"
            ));
        }
        Ok(_) => {}
        Err(_) => return Err("its data does not start with a zstd frame header".into()),
    }
    let mut block = Vec::with_capacity(block_bytes);
    DECOMPRESSOR
        .with(|slot| {
            let mut slot = slot.borrow_mut();
            if slot.is_none() {
                *slot = Some(Decompressor::new()?);
            }
            slot.as_mut()
                .expect("invariant: the decompressor was just created")
                .decompress_to_buffer(frame, &mut block)
        })
        .map_err(|e| {
            format!(
                "its zstd data is corrupt or expands past the {block_bytes}-byte block (zstd: {e})"
            )
        })?;
    if block.len() != block_bytes {
        return Err(format!(
            "it decompresses to {} bytes but a block is {block_bytes} bytes",
            block.len()
        ));
    }
    Ok(block)
}

/// `read_exact_at` that also works for an empty buffer.
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    if buf.is_empty() {
        return Ok(());
    }
    file.read_exact_at(buf, offset)
}
