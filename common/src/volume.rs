//! The volume model: a regular grid of u8, u16 or f32 voxels with a spacing.
//!
//! Invariants:
//! - voxels are stored x fastest, then y, then z, in the narrowest type the
//!   data came in (a u8 file stays u8 in memory and on the wire);
//! - `data.len() == dims.x * dims.y * dims.z`, checked by [`Volume::new`];
//! - no voxel is NaN or infinite: non-finite f32 voxels are rejected when a
//!   volume is built, so every later stage may assume finite values (the rule
//!   documented in ARCHITECTURE.md);
//! - voxel (i, j, k) is centred at (i + 0.5, j + 0.5, k + 0.5) in voxel space,
//!   so the volume occupies the box `[0, dims]` on every axis.

use glam::{UVec3, Vec3};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Largest number of voxels any volume or scene may have (2^36, 64 Gi voxels).
///
/// This guards every allocation that a header could otherwise make absurd.
pub const MAX_VOXELS: u64 = 1 << 36;

/// Largest extent of one axis.
pub const MAX_AXIS: u32 = 1 << 16;

/// The storage type of a voxel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VoxelType {
    /// Unsigned 8-bit.
    U8,
    /// Unsigned 16-bit.
    U16,
    /// 32-bit IEEE float.
    F32,
}

impl VoxelType {
    /// Bytes per voxel.
    pub fn size_bytes(self) -> usize {
        match self {
            VoxelType::U8 => 1,
            VoxelType::U16 => 2,
            VoxelType::F32 => 4,
        }
    }

    /// The lowercase name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            VoxelType::U8 => "u8",
            VoxelType::U16 => "u16",
            VoxelType::F32 => "f32",
        }
    }

    /// Parses the names used by sidecars and the store (`u8`, `uint8`, ...).
    pub fn parse(name: &str) -> Option<VoxelType> {
        match name.to_ascii_lowercase().as_str() {
            "u8" | "uint8" | "uchar" | "unsigned char" => Some(VoxelType::U8),
            "u16" | "uint16" | "ushort" | "unsigned short" => Some(VoxelType::U16),
            "f32" | "float32" | "float" => Some(VoxelType::F32),
            _ => None,
        }
    }
}

/// Voxel values in their native type.
#[derive(Clone, Debug, PartialEq)]
pub enum VoxelData {
    /// Unsigned 8-bit voxels.
    U8(Vec<u8>),
    /// Unsigned 16-bit voxels.
    U16(Vec<u16>),
    /// 32-bit float voxels.
    F32(Vec<f32>),
}

impl VoxelData {
    /// A buffer of `len` zero voxels of type `ty`.
    pub fn zeros(ty: VoxelType, len: usize) -> VoxelData {
        match ty {
            VoxelType::U8 => VoxelData::U8(vec![0; len]),
            VoxelType::U16 => VoxelData::U16(vec![0; len]),
            VoxelType::F32 => VoxelData::F32(vec![0.0; len]),
        }
    }

    /// The voxel type.
    pub fn voxel_type(&self) -> VoxelType {
        match self {
            VoxelData::U8(_) => VoxelType::U8,
            VoxelData::U16(_) => VoxelType::U16,
            VoxelData::F32(_) => VoxelType::F32,
        }
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        match self {
            VoxelData::U8(v) => v.len(),
            VoxelData::U16(v) => v.len(),
            VoxelData::F32(v) => v.len(),
        }
    }

    /// True when there are no voxels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every voxel widened to f32, in order (the values of
    /// [`VoxelData::get_f32`]; one type dispatch for the whole buffer, so
    /// the conversion vectorises).
    pub fn to_f32_vec(&self) -> Vec<f32> {
        match self {
            VoxelData::U8(v) => v.iter().map(|&x| f32::from(x)).collect(),
            VoxelData::U16(v) => v.iter().map(|&x| f32::from(x)).collect(),
            VoxelData::F32(v) => v.clone(),
        }
    }

    /// Voxel `idx` widened to f32 (exact for u8 and u16).
    #[inline]
    pub fn get_f32(&self, idx: usize) -> f32 {
        match self {
            VoxelData::U8(v) => f32::from(v[idx]),
            VoxelData::U16(v) => f32::from(v[idx]),
            VoxelData::F32(v) => v[idx],
        }
    }

    /// Copies voxel `src_idx` of `src` into voxel `dst_idx` of `self`.
    ///
    /// Both buffers must have the same type; this is an invariant of the
    /// callers (cell cutting copies within one volume).
    #[inline]
    pub fn copy_from(&mut self, dst_idx: usize, src: &VoxelData, src_idx: usize) {
        match (self, src) {
            (VoxelData::U8(d), VoxelData::U8(s)) => d[dst_idx] = s[src_idx],
            (VoxelData::U16(d), VoxelData::U16(s)) => d[dst_idx] = s[src_idx],
            (VoxelData::F32(d), VoxelData::F32(s)) => d[dst_idx] = s[src_idx],
            _ => panic!("invariant: copy_from between voxel buffers of one type"),
        }
    }

    /// Little-endian bytes of the voxels, in order.
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match self {
            VoxelData::U8(v) => v.clone(),
            VoxelData::U16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            VoxelData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    /// Decodes little-endian bytes; `bytes.len()` must be a multiple of the
    /// voxel size (`None` otherwise).
    pub fn from_le_bytes(ty: VoxelType, bytes: &[u8]) -> Option<VoxelData> {
        if !bytes.len().is_multiple_of(ty.size_bytes()) {
            return None;
        }
        Some(match ty {
            VoxelType::U8 => VoxelData::U8(bytes.to_vec()),
            VoxelType::U16 => VoxelData::U16(
                bytes
                    .chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]]))
                    .collect(),
            ),
            VoxelType::F32 => VoxelData::F32(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ),
        })
    }

    /// Index of the first voxel that is NaN or infinite, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        match self {
            VoxelData::F32(v) => v.iter().position(|x| !x.is_finite()),
            _ => None,
        }
    }

    /// Smallest and largest value (an empty buffer gives `[0, 0]`).
    pub fn range(&self) -> ValueRange {
        fn fold<T: Copy + Into<f32>>(v: &[T]) -> ValueRange {
            let mut it = v.iter().map(|&x| x.into());
            match it.next() {
                None => ValueRange::new(0.0, 0.0),
                Some(first) => it.fold(ValueRange::new(first, first), |r, x| {
                    ValueRange::new(r.min.min(x), r.max.max(x))
                }),
            }
        }
        match self {
            VoxelData::U8(v) => fold(v),
            VoxelData::U16(v) => fold(v),
            VoxelData::F32(v) => fold(v),
        }
    }

    /// Approximate heap size in bytes.
    pub fn size_bytes(&self) -> usize {
        self.len() * self.voxel_type().size_bytes()
    }
}

/// A closed interval of voxel values.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValueRange {
    /// Smallest value.
    pub min: f32,
    /// Largest value.
    pub max: f32,
}

impl ValueRange {
    /// The interval `[min, max]`.
    pub fn new(min: f32, max: f32) -> ValueRange {
        ValueRange { min, max }
    }

    /// The smallest interval holding both.
    pub fn union(self, other: ValueRange) -> ValueRange {
        ValueRange::new(self.min.min(other.min), self.max.max(other.max))
    }
}

/// Errors building a volume from parts.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum VolumeError {
    /// An axis is zero or the voxel count is beyond [`MAX_VOXELS`].
    #[error("invalid dimensions {x} x {y} x {z}: {reason}")]
    BadDims {
        /// x extent.
        x: u64,
        /// y extent.
        y: u64,
        /// z extent.
        z: u64,
        /// What is wrong.
        reason: String,
    },
    /// The buffer length does not match the dimensions.
    #[error("voxel buffer holds {got} voxels but the dimensions need {want}")]
    LengthMismatch {
        /// Voxels needed.
        want: u64,
        /// Voxels present.
        got: u64,
    },
    /// A spacing component is not a positive finite number.
    #[error("invalid spacing {0:?}: every component must be positive and finite")]
    BadSpacing([f32; 3]),
    /// A voxel is NaN or infinite.
    #[error("voxel {index} (x {x}, y {y}, z {z}) is {value}: NaN and infinite voxels are rejected")]
    NonFinite {
        /// Linear index.
        index: u64,
        /// x coordinate.
        x: u64,
        /// y coordinate.
        y: u64,
        /// z coordinate.
        z: u64,
        /// The value found.
        value: f32,
    },
}

/// Checks dimensions before anything is allocated for them.
///
/// Every reader calls this on header values, so an absurd header fails here
/// instead of in the allocator.
pub fn check_dims(x: u64, y: u64, z: u64) -> Result<UVec3, VolumeError> {
    let bad = |reason: String| VolumeError::BadDims { x, y, z, reason };
    if x == 0 || y == 0 || z == 0 {
        return Err(bad("every axis must be at least 1".into()));
    }
    let max_axis = u64::from(MAX_AXIS);
    if x > max_axis || y > max_axis || z > max_axis {
        return Err(bad(format!("an axis is longer than {max_axis}")));
    }
    let n = x.saturating_mul(y).saturating_mul(z);
    if n > MAX_VOXELS {
        return Err(bad(format!(
            "{n} voxels is more than the limit {MAX_VOXELS}"
        )));
    }
    // Each axis is at most 2^16, so the casts are exact.
    Ok(UVec3::new(x as u32, y as u32, z as u32))
}

/// Number of voxels of a grid, as usize.
pub fn voxel_count(dims: UVec3) -> usize {
    dims.x as usize * dims.y as usize * dims.z as usize
}

/// A regular grid of voxels.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    dims: UVec3,
    spacing: Vec3,
    data: VoxelData,
}

impl Volume {
    /// Builds a volume, checking dims, spacing, length and finiteness.
    pub fn new(dims: UVec3, spacing: Vec3, data: VoxelData) -> Result<Volume, VolumeError> {
        check_dims(u64::from(dims.x), u64::from(dims.y), u64::from(dims.z))?;
        if !(spacing.is_finite() && spacing.min_element() > 0.0) {
            return Err(VolumeError::BadSpacing(spacing.to_array()));
        }
        let want = voxel_count(dims) as u64;
        if data.len() as u64 != want {
            return Err(VolumeError::LengthMismatch {
                want,
                got: data.len() as u64,
            });
        }
        if let Some(index) = data.first_non_finite() {
            let i = index as u64;
            let (dx, dy) = (u64::from(dims.x), u64::from(dims.y));
            return Err(VolumeError::NonFinite {
                index: i,
                x: i % dx,
                y: (i / dx) % dy,
                z: i / (dx * dy),
                value: data.get_f32(index),
            });
        }
        Ok(Volume {
            dims,
            spacing,
            data,
        })
    }

    /// Grid dimensions.
    pub fn dims(&self) -> UVec3 {
        self.dims
    }

    /// Voxel spacing in world units.
    pub fn spacing(&self) -> Vec3 {
        self.spacing
    }

    /// Voxel values.
    pub fn data(&self) -> &VoxelData {
        &self.data
    }

    /// Takes the voxel values out.
    pub fn into_data(self) -> VoxelData {
        self.data
    }

    /// Voxel type.
    pub fn voxel_type(&self) -> VoxelType {
        self.data.voxel_type()
    }

    /// Linear index of an in-range voxel.
    #[inline]
    pub fn index(&self, x: u32, y: u32, z: u32) -> usize {
        (z as usize * self.dims.y as usize + y as usize) * self.dims.x as usize + x as usize
    }

    /// Linear index of the voxel nearest to (x, y, z), clamping each
    /// coordinate into the grid (clamp-to-edge, the border rule every sampler
    /// and every cell apron uses).
    #[inline]
    pub fn clamped_index(&self, x: i64, y: i64, z: i64) -> usize {
        let cx = x.clamp(0, i64::from(self.dims.x) - 1) as u32;
        let cy = y.clamp(0, i64::from(self.dims.y) - 1) as u32;
        let cz = z.clamp(0, i64::from(self.dims.z) - 1) as u32;
        self.index(cx, cy, cz)
    }

    /// Value of the voxel nearest to (x, y, z) under clamp-to-edge, as f32.
    #[inline]
    pub fn value_clamped(&self, x: i64, y: i64, z: i64) -> f32 {
        self.data.get_f32(self.clamped_index(x, y, z))
    }

    /// Smallest and largest voxel value.
    pub fn value_range(&self) -> ValueRange {
        self.data.range()
    }

    /// SHA-256 of the voxels as little-endian bytes, x fastest, in hex.
    pub fn sha256_hex(&self) -> String {
        let mut hasher = Sha256::new();
        match &self.data {
            VoxelData::U8(v) => hasher.update(v),
            VoxelData::U16(v) => {
                for chunk in v.chunks(65536) {
                    let bytes: Vec<u8> = chunk.iter().flat_map(|x| x.to_le_bytes()).collect();
                    hasher.update(&bytes);
                }
            }
            VoxelData::F32(v) => {
                for chunk in v.chunks(65536) {
                    let bytes: Vec<u8> = chunk.iter().flat_map(|x| x.to_le_bytes()).collect();
                    hasher.update(&bytes);
                }
            }
        }
        hex(&hasher.finalize())
    }
}

/// Lowercase hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(s, "{b:02x}");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_absurd_dims_without_allocating() {
        let err = check_dims(1_000_000, 1_000_000, 1_000_000).unwrap_err();
        assert!(err.to_string().contains("longer than"), "{err}");
        let err = check_dims(65536, 65536, 65536).unwrap_err();
        assert!(err.to_string().contains("limit"), "{err}");
        assert!(check_dims(0, 4, 4).is_err());
        assert_eq!(check_dims(3, 4, 5).unwrap(), UVec3::new(3, 4, 5));
    }

    #[test]
    fn rejects_length_mismatch_and_non_finite() {
        let dims = UVec3::new(2, 2, 2);
        let err = Volume::new(dims, Vec3::ONE, VoxelData::U8(vec![0; 7])).unwrap_err();
        assert_eq!(err, VolumeError::LengthMismatch { want: 8, got: 7 });
        let mut v = vec![0.0f32; 8];
        v[5] = f32::NAN;
        let err = Volume::new(dims, Vec3::ONE, VoxelData::F32(v)).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("voxel 5 (x 1, y 0, z 1)"), "{text}");
        let mut v = vec![0.0f32; 8];
        v[0] = f32::INFINITY;
        assert!(Volume::new(dims, Vec3::ONE, VoxelData::F32(v)).is_err());
        let err = Volume::new(dims, Vec3::new(1.0, 0.0, 1.0), VoxelData::U8(vec![0; 8]));
        assert!(matches!(err, Err(VolumeError::BadSpacing(_))));
    }

    #[test]
    fn clamps_to_edge_and_hashes_little_endian() {
        let data = VoxelData::U16((0..24).collect());
        let vol = Volume::new(UVec3::new(2, 3, 4), Vec3::ONE, data).unwrap();
        assert_eq!(vol.value_clamped(-5, 0, 0), 0.0);
        assert_eq!(vol.value_clamped(9, 9, 9), 23.0);
        assert_eq!(vol.value_range(), ValueRange::new(0.0, 23.0));
        let bytes = vol.data().to_le_bytes();
        assert_eq!(&bytes[..4], &[0, 0, 1, 0]);
        assert_eq!(vol.sha256_hex(), hex(&Sha256::digest(&bytes)));
        let back = VoxelData::from_le_bytes(VoxelType::U16, &bytes).unwrap();
        assert_eq!(&back, vol.data());
    }
}
