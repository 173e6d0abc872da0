//! Cutting a volume into cubic cells with aprons.
//!
//! A cell of size S covers voxels `[c*S, c*S + S)` on each axis (the last cell
//! of an axis may be partial). Its stored block is `(S + 2*APRON)^3` voxels
//! starting at `c*S - APRON`, with voxels outside the volume filled by
//! clamp-to-edge, exactly as whole-volume sampling clamps.
//!
//! Invariants:
//! - a sample whose position `p` has `floor(p)` inside the cell reads trilinear
//!   corners in `[c*S - 1, c*S + S]` and their central-difference neighbours in
//!   `[c*S - 2, c*S + S + 1]`, all inside the stored block, so sampling a cell
//!   is bit-identical to sampling the whole volume (tested by proptest);
//! - a cell's value range covers its *footprint* `[c*S - 1, c*S + S]`, every
//!   voxel a value sample in the cell can read, so "the range maps to zero
//!   opacity" proves every sample in the cell is transparent;
//! - every block is full size, even for partial cells, so indexing is uniform.

use glam::{IVec3, UVec3};
use serde::{Deserialize, Serialize};

use crate::volume::{ValueRange, Volume, VoxelData, VoxelType};

/// Voxels of neighbour data stored on each side of a cell.
pub const APRON: u32 = 2;

/// Default cell edge in voxels. §4.4.4 and Table 6.2 found 16–32 best; on
/// this kernel 32 renders the same pixels about 10% faster than 16 (capsid
/// 256³: 73 against 81 ms/frame, `paravol render --cell 16|32`, and every
/// scene of `paravol bench accuracy`), so 32 is the default.
pub const DEFAULT_CELL_SIZE: u32 = 32;

/// Identifies a cell: its linear index in the grid, x fastest.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, Default,
)]
pub struct CellId(pub u32);

impl std::fmt::Display for CellId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "cell {}", self.0)
    }
}

/// Errors describing a cell grid.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum CellError {
    /// The cell size is zero or too large.
    #[error("cell size {0} is invalid: it must be between 1 and 1024 voxels")]
    BadCellSize(u32),
    /// A cell id is outside the grid.
    #[error("{id} is outside the grid of {count} cells")]
    NoSuchCell {
        /// The id asked for.
        id: CellId,
        /// Cells in the grid.
        count: u32,
    },
}

/// The division of a volume's grid into cubic cells.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CellGrid {
    dims: UVec3,
    cell_size: u32,
    counts: UVec3,
}

impl CellGrid {
    /// Cuts `dims` voxels into cells of `cell_size`.
    pub fn new(dims: UVec3, cell_size: u32) -> Result<CellGrid, CellError> {
        if cell_size == 0 || cell_size > 1024 {
            return Err(CellError::BadCellSize(cell_size));
        }
        let counts = (dims + UVec3::splat(cell_size - 1)) / cell_size;
        Ok(CellGrid {
            dims,
            cell_size,
            counts,
        })
    }

    /// Volume dimensions in voxels.
    pub fn dims(&self) -> UVec3 {
        self.dims
    }

    /// Cell edge in voxels.
    pub fn cell_size(&self) -> u32 {
        self.cell_size
    }

    /// Cells along each axis.
    pub fn counts(&self) -> UVec3 {
        self.counts
    }

    /// Total number of cells.
    pub fn n_cells(&self) -> u32 {
        self.counts.x * self.counts.y * self.counts.z
    }

    /// Edge of a stored block, apron included.
    pub fn block_side(&self) -> u32 {
        self.cell_size + 2 * APRON
    }

    /// Voxels in a stored block.
    pub fn block_voxels(&self) -> usize {
        let s = self.block_side() as usize;
        s * s * s
    }

    /// Grid coordinates of a cell.
    #[inline]
    pub fn coords(&self, id: CellId) -> UVec3 {
        let i = id.0;
        let cx = self.counts.x;
        let cy = self.counts.y;
        UVec3::new(i % cx, (i / cx) % cy, i / (cx * cy))
    }

    /// The cell at grid coordinates `c` (must be in range).
    #[inline]
    pub fn id(&self, c: UVec3) -> CellId {
        CellId((c.z * self.counts.y + c.y) * self.counts.x + c.x)
    }

    /// Checks that `id` names a cell of this grid.
    pub fn check(&self, id: CellId) -> Result<(), CellError> {
        if id.0 < self.n_cells() {
            Ok(())
        } else {
            Err(CellError::NoSuchCell {
                id,
                count: self.n_cells(),
            })
        }
    }

    /// First voxel of a cell (its lowest corner).
    #[inline]
    pub fn base(&self, c: UVec3) -> IVec3 {
        (c * self.cell_size).as_ivec3()
    }

    /// The cell holding integer voxel coordinate `v` (clamped into the grid,
    /// so positions rounded just outside the box land in the border cell).
    #[inline]
    pub fn cell_of_voxel(&self, v: IVec3) -> UVec3 {
        let max = self.dims.as_ivec3() - IVec3::ONE;
        let clamped = v.clamp(IVec3::ZERO, max).as_uvec3();
        clamped / self.cell_size
    }

    /// All cell ids, in index order.
    pub fn ids(&self) -> impl Iterator<Item = CellId> + use<> {
        (0..self.n_cells()).map(CellId)
    }

    /// Number of voxels of the volume that lie inside the cell (its core).
    pub fn core_voxels(&self, c: UVec3) -> u64 {
        let base = c * self.cell_size;
        let end = (base + UVec3::splat(self.cell_size)).min(self.dims);
        let e = end - base;
        u64::from(e.x) * u64::from(e.y) * u64::from(e.z)
    }
}

/// One cell's voxels with their apron, in the volume's native type.
#[derive(Clone, Debug, PartialEq)]
pub struct CellData {
    /// Which cell.
    pub id: CellId,
    /// Its grid coordinates.
    pub coords: UVec3,
    /// Cell edge without apron.
    pub cell_size: u32,
    /// `(cell_size + 2*APRON)^3` voxels, x fastest, starting at
    /// `coords * cell_size - APRON`.
    pub voxels: VoxelData,
    /// Value range over the footprint (see the module docs).
    pub range: ValueRange,
}

impl CellData {
    /// Edge of the stored block.
    pub fn side(&self) -> u32 {
        self.cell_size + 2 * APRON
    }

    /// Voxel coordinate of the block's first voxel.
    pub fn origin(&self) -> IVec3 {
        (self.coords * self.cell_size).as_ivec3() - IVec3::splat(APRON as i32)
    }

    /// Value of block voxel (x, y, z) as f32.
    #[inline]
    pub fn local_f32(&self, x: u32, y: u32, z: u32) -> f32 {
        let s = self.side() as usize;
        self.voxels
            .get_f32((z as usize * s + y as usize) * s + x as usize)
    }

    /// Bytes of voxel data held.
    pub fn size_bytes(&self) -> usize {
        self.voxels.size_bytes()
    }

    /// Builds a cell from a block already filled by the caller, computing
    /// the footprint range.
    pub fn from_block(id: CellId, coords: UVec3, cell_size: u32, voxels: VoxelData) -> CellData {
        let mut cell = CellData {
            id,
            coords,
            cell_size,
            voxels,
            range: ValueRange::new(0.0, 0.0),
        };
        cell.range = footprint_range(&cell);
        cell
    }
}

/// Value range of the footprint `[APRON-1, APRON+S]` of a block.
pub fn footprint_range(cell: &CellData) -> ValueRange {
    let lo = APRON - 1;
    let hi = APRON + cell.cell_size; // inclusive
    let mut range: Option<ValueRange> = None;
    for z in lo..=hi {
        for y in lo..=hi {
            for x in lo..=hi {
                let v = cell.local_f32(x, y, z);
                range = Some(match range {
                    None => ValueRange::new(v, v),
                    Some(r) => ValueRange::new(r.min.min(v), r.max.max(v)),
                });
            }
        }
    }
    range.expect("invariant: a footprint has at least one voxel")
}

/// Cuts one cell out of a whole volume, filling the apron by clamp-to-edge.
pub fn cut_cell(volume: &Volume, grid: &CellGrid, id: CellId) -> CellData {
    let coords = grid.coords(id);
    let side = grid.block_side();
    let origin = grid.base(coords) - IVec3::splat(APRON as i32);
    let mut voxels = VoxelData::zeros(volume.voxel_type(), grid.block_voxels());
    let mut dst = 0usize;
    for z in 0..side as i32 {
        for y in 0..side as i32 {
            for x in 0..side as i32 {
                let src = volume.clamped_index(
                    i64::from(origin.x + x),
                    i64::from(origin.y + y),
                    i64::from(origin.z + z),
                );
                voxels.copy_from(dst, volume.data(), src);
                dst += 1;
            }
        }
    }
    CellData::from_block(id, coords, grid.cell_size(), voxels)
}

/// Fills a block from a function of global voxel coordinates (already
/// clamped into the volume), for procedural scenes. `f` must be a pure
/// function of its coordinates so every cell agrees on shared voxels.
pub fn build_cell<F>(grid: &CellGrid, id: CellId, ty: VoxelType, f: F) -> CellData
where
    F: Fn(u32, u32, u32) -> f32,
{
    let coords = grid.coords(id);
    let side = grid.block_side() as i32;
    let origin = grid.base(coords) - IVec3::splat(APRON as i32);
    let max = grid.dims().as_ivec3() - IVec3::ONE;
    let n = grid.block_voxels();
    // Each row of the block repeats clamped x coordinates, so evaluate the
    // distinct voxels of a row once.
    let xs: Vec<u32> = (0..side)
        .map(|x| (origin.x + x).clamp(0, max.x) as u32)
        .collect();
    let mut values = Vec::with_capacity(n);
    for z in 0..side {
        let gz = (origin.z + z).clamp(0, max.z) as u32;
        for y in 0..side {
            let gy = (origin.y + y).clamp(0, max.y) as u32;
            for &gx in &xs {
                values.push(f(gx, gy, gz));
            }
        }
    }
    let voxels = match ty {
        VoxelType::U8 => VoxelData::U8(values.iter().map(|&v| v as u8).collect()),
        VoxelType::U16 => VoxelData::U16(values.iter().map(|&v| v as u16).collect()),
        VoxelType::F32 => VoxelData::F32(values),
    };
    CellData::from_block(id, coords, grid.cell_size(), voxels)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn ramp(dims: UVec3) -> Volume {
        let n = crate::volume::voxel_count(dims);
        let data = VoxelData::U16((0..n).map(|i| (i * 7 % 1000) as u16).collect());
        Volume::new(dims, Vec3::ONE, data).unwrap()
    }

    #[test]
    fn grid_counts_cover_non_multiple_dims() {
        let g = CellGrid::new(UVec3::new(33, 16, 1), 16).unwrap();
        assert_eq!(g.counts(), UVec3::new(3, 1, 1));
        assert_eq!(g.core_voxels(UVec3::new(2, 0, 0)), 16);
        let id = g.id(UVec3::new(2, 0, 0));
        assert_eq!(g.coords(id), UVec3::new(2, 0, 0));
        assert!(CellGrid::new(UVec3::ONE, 0).is_err());
        assert_eq!(g.cell_of_voxel(IVec3::new(-3, 40, 0)), UVec3::new(0, 0, 0));
        assert_eq!(g.cell_of_voxel(IVec3::new(40, 0, 0)), UVec3::new(2, 0, 0));
    }

    #[test]
    fn apron_copies_neighbours_and_clamps_at_edges() {
        let vol = ramp(UVec3::new(20, 9, 5));
        let grid = CellGrid::new(vol.dims(), 8).unwrap();
        for id in grid.ids() {
            let cell = cut_cell(&vol, &grid, id);
            let o = cell.origin();
            for z in 0..cell.side() {
                for y in 0..cell.side() {
                    for x in 0..cell.side() {
                        let want = vol.value_clamped(
                            i64::from(o.x + x as i32),
                            i64::from(o.y + y as i32),
                            i64::from(o.z + z as i32),
                        );
                        assert_eq!(cell.local_f32(x, y, z), want);
                    }
                }
            }
        }
    }

    #[test]
    fn build_cell_matches_cut_cell() {
        let vol = ramp(UVec3::new(13, 7, 6));
        let grid = CellGrid::new(vol.dims(), 4).unwrap();
        for id in grid.ids() {
            let built = build_cell(&grid, id, VoxelType::U16, |x, y, z| {
                vol.value_clamped(i64::from(x), i64::from(y), i64::from(z))
            });
            assert_eq!(built, cut_cell(&vol, &grid, id));
        }
    }
}
