//! Where cells come from: a whole volume in memory, a procedural scene, or
//! the bricked store.
//!
//! Invariants:
//! - `cell_range` is conservative and cheap: it never materialises voxels
//!   beyond what the source already holds, and every value a sample in the
//!   cell can read lies inside it, so a cell it proves transparent is never
//!   loaded;
//! - `load_cell` returns the same voxels for a cell whichever source kind
//!   produced them for the same volume, so the image never depends on it.

use std::fmt::Debug;
use std::sync::Arc;

use glam::Vec3;
use rayon::prelude::*;

use crate::cell::{CellData, CellError, CellGrid, CellId, cut_cell};
use crate::volume::{ValueRange, Volume, VoxelType};

/// Errors loading a cell.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SourceError {
    /// The cell is not part of the grid.
    #[error(transparent)]
    Cell(#[from] CellError),
    /// The backing store could not produce the cell.
    #[error("{path}: {message}")]
    Store {
        /// The store's path.
        path: String,
        /// What went wrong, naming the cell.
        message: String,
    },
}

/// Anything that can hand out cells of one volume.
pub trait CellSource: Send + Sync + Debug {
    /// The cell grid (dims and cell size).
    fn grid(&self) -> CellGrid;
    /// Voxel type of every cell.
    fn voxel_type(&self) -> VoxelType;
    /// Voxel spacing in world units.
    fn spacing(&self) -> Vec3;
    /// A conservative range of the cell's footprint values.
    fn cell_range(&self, id: CellId) -> ValueRange;
    /// The cell's voxels with apron.
    fn load_cell(&self, id: CellId) -> Result<CellData, SourceError>;
    /// A short human description ("capsid 256^3", "store head.pvs").
    fn describe(&self) -> String;

    /// A conservative range of the whole volume.
    fn value_range(&self) -> ValueRange {
        let grid = self.grid();
        grid.ids()
            .map(|id| self.cell_range(id))
            .reduce(ValueRange::union)
            .unwrap_or(ValueRange::new(0.0, 0.0))
    }
}

/// Cells cut on demand from a whole volume held in memory.
#[derive(Debug, Clone)]
pub struct VolumeSource {
    volume: Arc<Volume>,
    grid: CellGrid,
    ranges: Arc<Vec<ValueRange>>,
    name: String,
}

impl VolumeSource {
    /// Wraps a volume, cut into cells of `cell_size`; computes every cell's
    /// footprint range up front (one pass over the volume).
    pub fn new(volume: Arc<Volume>, cell_size: u32, name: &str) -> Result<VolumeSource, CellError> {
        let grid = CellGrid::new(volume.dims(), cell_size)?;
        let ranges: Vec<ValueRange> = (0..grid.n_cells())
            .into_par_iter()
            .map(|i| footprint_range_in_volume(&volume, &grid, CellId(i)))
            .collect();
        Ok(VolumeSource {
            volume,
            grid,
            ranges: Arc::new(ranges),
            name: name.to_string(),
        })
    }

    /// The wrapped volume.
    pub fn volume(&self) -> &Arc<Volume> {
        &self.volume
    }
}

/// Value range over a cell's footprint read straight from the volume.
fn footprint_range_in_volume(volume: &Volume, grid: &CellGrid, id: CellId) -> ValueRange {
    let base = grid.base(grid.coords(id));
    let s = grid.cell_size() as i32;
    let mut lo = f32::INFINITY;
    let mut hi = f32::NEG_INFINITY;
    for z in base.z - 1..=base.z + s {
        for y in base.y - 1..=base.y + s {
            for x in base.x - 1..=base.x + s {
                let v = volume.value_clamped(i64::from(x), i64::from(y), i64::from(z));
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    ValueRange::new(lo, hi)
}

impl CellSource for VolumeSource {
    fn grid(&self) -> CellGrid {
        self.grid
    }

    fn voxel_type(&self) -> VoxelType {
        self.volume.voxel_type()
    }

    fn spacing(&self) -> Vec3 {
        self.volume.spacing()
    }

    fn cell_range(&self, id: CellId) -> ValueRange {
        self.ranges[id.0 as usize]
    }

    fn load_cell(&self, id: CellId) -> Result<CellData, SourceError> {
        self.grid.check(id)?;
        Ok(cut_cell(&self.volume, &self.grid, id))
    }

    fn describe(&self) -> String {
        let d = self.volume.dims();
        format!(
            "{} {}x{}x{} {}",
            self.name,
            d.x,
            d.y,
            d.z,
            self.volume.voxel_type().name()
        )
    }

    fn value_range(&self) -> ValueRange {
        self.volume.value_range()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::VoxelData;
    use glam::UVec3;

    #[test]
    fn ranges_match_loaded_cells() {
        let dims = UVec3::new(11, 6, 9);
        let n = crate::volume::voxel_count(dims);
        let data = VoxelData::U8((0..n).map(|i| ((i * 31) % 251) as u8).collect());
        let vol = Arc::new(Volume::new(dims, Vec3::ONE, data).unwrap());
        let src = VolumeSource::new(vol, 4, "test").unwrap();
        for id in src.grid().ids() {
            assert_eq!(src.cell_range(id), src.load_cell(id).unwrap().range);
        }
        assert!(src.load_cell(CellId(10_000)).is_err());
    }
}
