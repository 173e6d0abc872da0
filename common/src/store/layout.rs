//! The byte layout of a store file: the fixed header and the fixed-size
//! index entries, encoded and decoded at the offsets tabulated in the parent
//! module's docs.
//!
//! Invariant: this module only converts between bytes and raw field values;
//! it judges nothing. Every check of a decoded value happens in the reader,
//! which knows the file's path and size and so can say what is wrong.

use glam::{UVec3, Vec3};
use xxhash_rust::xxh3::xxh3_64;

use crate::volume::{ValueRange, VoxelType};

/// The first eight bytes of every store.
pub(super) const MAGIC: [u8; 8] = *b"PARAVOLS";

/// Bytes of the fixed header (the name follows it).
pub(super) const HEADER_BYTES: usize = 96;

/// Bytes of the header covered by the header checksum (everything before
/// the checksum itself); the name is hashed after them.
const HEADER_HASHED_BYTES: usize = 88;

/// Bytes of one index entry.
pub(super) const ENTRY_BYTES: usize = 40;

/// `kind` of an index entry whose block is stored compressed.
const KIND_STORED: u32 = 0;

/// `kind` of an index entry whose block is one repeated value.
const KIND_CONSTANT: u32 = 1;

/// The 64-bit checksum used for blocks, the index and the header.
pub(super) fn checksum(bytes: &[u8]) -> u64 {
    xxh3_64(bytes)
}

/// The code of a voxel type in the header.
pub(super) fn voxel_type_code(ty: VoxelType) -> u32 {
    match ty {
        VoxelType::U8 => 1,
        VoxelType::U16 => 2,
        VoxelType::F32 => 3,
    }
}

/// The voxel type of a header code, if the code is known.
pub(super) fn voxel_type_from_code(code: u32) -> Option<VoxelType> {
    match code {
        1 => Some(VoxelType::U8),
        2 => Some(VoxelType::U16),
        3 => Some(VoxelType::F32),
        _ => None,
    }
}

/// The header's fields exactly as stored, before any validation.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct RawHeader {
    /// The first eight bytes.
    pub magic: [u8; 8],
    /// Format version.
    pub version: u32,
    /// Size of the fixed header as recorded.
    pub header_bytes: u32,
    /// Grid dimensions.
    pub dims: [u32; 3],
    /// Voxel spacing.
    pub spacing: [f32; 3],
    /// Voxel type code (see [`voxel_type_code`]).
    pub voxel_type: u32,
    /// Cell edge in voxels.
    pub cell_size: u32,
    /// Apron width in voxels.
    pub apron: u32,
    /// Number of cells.
    pub n_cells: u32,
    /// Byte offset of the index.
    pub index_offset: u64,
    /// Whole-volume value range.
    pub value_range: [f32; 2],
    /// Length of the name in bytes.
    pub name_bytes: u32,
    /// Must be zero.
    pub reserved: u32,
    /// Checksum of the index bytes.
    pub index_checksum: u64,
    /// Checksum of the first 88 header bytes followed by the name.
    pub header_checksum: u64,
}

impl RawHeader {
    /// The header for a store with these properties; `header_checksum` is
    /// filled in by [`RawHeader::encode`].
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dims: UVec3,
        spacing: Vec3,
        voxel_type: VoxelType,
        cell_size: u32,
        apron: u32,
        n_cells: u32,
        index_offset: u64,
        value_range: ValueRange,
        name_bytes: u32,
        index_checksum: u64,
    ) -> RawHeader {
        RawHeader {
            magic: MAGIC,
            version: super::FORMAT_VERSION,
            header_bytes: HEADER_BYTES as u32,
            dims: dims.to_array(),
            spacing: spacing.to_array(),
            voxel_type: voxel_type_code(voxel_type),
            cell_size,
            apron,
            n_cells,
            index_offset,
            value_range: [value_range.min, value_range.max],
            name_bytes,
            reserved: 0,
            index_checksum,
            header_checksum: 0,
        }
    }

    /// The header's bytes, with the header checksum computed over them and
    /// `name`.
    pub fn encode(&self, name: &[u8]) -> [u8; HEADER_BYTES] {
        let mut out = Vec::with_capacity(HEADER_BYTES);
        out.extend_from_slice(&self.magic);
        out.extend_from_slice(&self.version.to_le_bytes());
        out.extend_from_slice(&self.header_bytes.to_le_bytes());
        for d in self.dims {
            out.extend_from_slice(&d.to_le_bytes());
        }
        for s in self.spacing {
            out.extend_from_slice(&s.to_le_bytes());
        }
        out.extend_from_slice(&self.voxel_type.to_le_bytes());
        out.extend_from_slice(&self.cell_size.to_le_bytes());
        out.extend_from_slice(&self.apron.to_le_bytes());
        out.extend_from_slice(&self.n_cells.to_le_bytes());
        out.extend_from_slice(&self.index_offset.to_le_bytes());
        out.extend_from_slice(&self.value_range[0].to_le_bytes());
        out.extend_from_slice(&self.value_range[1].to_le_bytes());
        out.extend_from_slice(&self.name_bytes.to_le_bytes());
        out.extend_from_slice(&self.reserved.to_le_bytes());
        out.extend_from_slice(&self.index_checksum.to_le_bytes());
        debug_assert_eq!(out.len(), HEADER_HASHED_BYTES);
        let hash = header_checksum(&out, name);
        out.extend_from_slice(&hash.to_le_bytes());
        out.try_into()
            .expect("invariant: the header fields add up to HEADER_BYTES")
    }

    /// Splits fixed header bytes into fields.
    pub fn decode(bytes: &[u8; HEADER_BYTES]) -> RawHeader {
        let mut r = Reader { bytes, pos: 0 };
        RawHeader {
            magic: r.array8(),
            version: r.u32(),
            header_bytes: r.u32(),
            dims: [r.u32(), r.u32(), r.u32()],
            spacing: [r.f32(), r.f32(), r.f32()],
            voxel_type: r.u32(),
            cell_size: r.u32(),
            apron: r.u32(),
            n_cells: r.u32(),
            index_offset: r.u64(),
            value_range: [r.f32(), r.f32()],
            name_bytes: r.u32(),
            reserved: r.u32(),
            index_checksum: r.u64(),
            header_checksum: r.u64(),
        }
    }
}

/// The header checksum: the first 88 header bytes, then the name.
pub(super) fn header_checksum(hashed_header: &[u8], name: &[u8]) -> u64 {
    let mut bytes = Vec::with_capacity(hashed_header.len() + name.len());
    bytes.extend_from_slice(&hashed_header[..HEADER_HASHED_BYTES]);
    bytes.extend_from_slice(name);
    checksum(&bytes)
}

/// How a cell's block is kept.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum CellKind {
    /// A zstd frame in the data region.
    Stored {
        /// Byte offset of the frame.
        offset: u64,
        /// Length of the frame in bytes.
        compressed_bytes: u32,
        /// Checksum of the decompressed block.
        checksum: u64,
    },
    /// Every voxel of the block (apron included) has these bits: the
    /// native little-endian value zero-extended to 32 bits.
    Constant {
        /// The value's bits.
        bits: u32,
    },
}

/// One cell's index entry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct IndexEntry {
    /// Where the block is.
    pub kind: CellKind,
    /// Footprint value range.
    pub range: ValueRange,
}

/// An index entry's fields exactly as stored.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct RawEntry {
    /// Byte offset of the frame (0 for a constant cell).
    pub offset: u64,
    /// Frame length (0 for a constant cell).
    pub compressed_bytes: u32,
    /// [`KIND_STORED`] or [`KIND_CONSTANT`].
    pub kind: u32,
    /// Footprint range minimum.
    pub range_min: f32,
    /// Footprint range maximum.
    pub range_max: f32,
    /// Block checksum (0 for a constant cell).
    pub checksum: u64,
    /// Constant value bits (0 for a stored cell).
    pub constant_bits: u32,
    /// Must be zero.
    pub reserved: u32,
}

impl RawEntry {
    /// The stored form of an entry.
    pub fn from_entry(entry: &IndexEntry) -> RawEntry {
        let (offset, compressed_bytes, kind, checksum, constant_bits) = match entry.kind {
            CellKind::Stored {
                offset,
                compressed_bytes,
                checksum,
            } => (offset, compressed_bytes, KIND_STORED, checksum, 0),
            CellKind::Constant { bits } => (0, 0, KIND_CONSTANT, 0, bits),
        };
        RawEntry {
            offset,
            compressed_bytes,
            kind,
            range_min: entry.range.min,
            range_max: entry.range.max,
            checksum,
            constant_bits,
            reserved: 0,
        }
    }

    /// The entry, if the kind is known and the fields unused by that kind
    /// are zero; otherwise a description of what is wrong.
    pub fn to_entry(self) -> Result<IndexEntry, String> {
        if self.reserved != 0 {
            return Err(format!("reserved field is {} instead of 0", self.reserved));
        }
        let range = ValueRange::new(self.range_min, self.range_max);
        let kind = match self.kind {
            KIND_STORED => {
                if self.constant_bits != 0 {
                    return Err("a stored cell has a constant value".into());
                }
                CellKind::Stored {
                    offset: self.offset,
                    compressed_bytes: self.compressed_bytes,
                    checksum: self.checksum,
                }
            }
            KIND_CONSTANT => {
                if self.offset != 0 || self.compressed_bytes != 0 || self.checksum != 0 {
                    return Err("a constant cell has an offset, length or checksum".into());
                }
                CellKind::Constant {
                    bits: self.constant_bits,
                }
            }
            other => return Err(format!("unknown cell kind {other}")),
        };
        Ok(IndexEntry { kind, range })
    }

    /// Appends the entry's bytes.
    pub fn encode_into(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.offset.to_le_bytes());
        out.extend_from_slice(&self.compressed_bytes.to_le_bytes());
        out.extend_from_slice(&self.kind.to_le_bytes());
        out.extend_from_slice(&self.range_min.to_le_bytes());
        out.extend_from_slice(&self.range_max.to_le_bytes());
        out.extend_from_slice(&self.checksum.to_le_bytes());
        out.extend_from_slice(&self.constant_bits.to_le_bytes());
        out.extend_from_slice(&self.reserved.to_le_bytes());
    }

    /// Splits one entry's bytes into fields.
    pub fn decode(bytes: &[u8; ENTRY_BYTES]) -> RawEntry {
        let mut r = Reader { bytes, pos: 0 };
        RawEntry {
            offset: r.u64(),
            compressed_bytes: r.u32(),
            kind: r.u32(),
            range_min: r.f32(),
            range_max: r.f32(),
            checksum: r.u64(),
            constant_bits: r.u32(),
            reserved: r.u32(),
        }
    }
}

/// Reads little-endian fields from a fixed-size buffer in order.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let field: [u8; N] = self.bytes[self.pos..self.pos + N]
            .try_into()
            .expect("invariant: fixed layouts are read within their buffer");
        self.pos += N;
        field
    }

    fn array8(&mut self) -> [u8; 8] {
        self.take::<8>()
    }

    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take::<4>())
    }

    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take::<8>())
    }

    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take::<4>())
    }
}
