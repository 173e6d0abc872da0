//! Procedural scenes: volumes defined by a function of the voxel
//! coordinate, so any cell can be made on demand at any resolution without
//! building the whole volume.
//!
//! Invariants:
//! - [`Scene::value`] is a pure function of `(x, y, z)` and returns a value
//!   exactly representable in the scene's voxel type, so every cell (and every
//!   worker) that makes a shared voxel makes the same bits;
//! - [`Scene::range_in_box`] is conservative: every voxel value in the box lies
//!   inside it, and it is computed from geometry alone, never by evaluating
//!   the voxels, so empty cells cost nothing.

mod capsid;
mod density;
mod head;
mod shapes;
mod simple;

use std::fmt::Debug;
use std::sync::Arc;

use glam::{IVec3, UVec3, Vec3};

use crate::cell::{CellData, CellError, CellGrid, CellId, build_cell};
use crate::source::{CellSource, SourceError};
use crate::tf::TransferFunction;
use crate::volume::{ValueRange, Volume, VoxelData, VoxelType, check_dims, voxel_count};

pub use capsid::Capsid;
pub use density::Density;
pub use head::Head;
pub use simple::Simple;

/// Names of the built-in scenes.
pub const SCENES: &[&str] = &["simple", "capsid", "density", "head"];

/// Errors making a scene.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum SceneError {
    /// No scene has this name.
    #[error("unknown scene `{0}` (known: simple, capsid, density, head)")]
    Unknown(String),
    /// The size is unusable.
    #[error("scene size {0} is invalid: it must be between 1 and 16384 voxels")]
    BadSize(u32),
    /// The cell grid is unusable.
    #[error(transparent)]
    Cell(#[from] CellError),
}

/// A volume defined procedurally.
pub trait Scene: Send + Sync + Debug {
    /// The scene's name.
    fn name(&self) -> &'static str;
    /// Grid dimensions.
    fn dims(&self) -> UVec3;
    /// Voxel type.
    fn voxel_type(&self) -> VoxelType;
    /// Voxel spacing.
    fn spacing(&self) -> Vec3 {
        Vec3::ONE
    }
    /// Value of voxel `(x, y, z)` (inside the grid).
    fn value(&self, x: u32, y: u32, z: u32) -> f32;
    /// Conservative range of the voxel values in the inclusive box
    /// `[lo, hi]` (inside the grid).
    fn range_in_box(&self, lo: UVec3, hi: UVec3) -> ValueRange;
    /// The scene's transfer-function preset.
    fn preset(&self) -> TransferFunction;
}

/// Makes a scene by name at `size` voxels along its longest axis.
pub fn make_scene(name: &str, size: u32) -> Result<Arc<dyn Scene>, SceneError> {
    if size == 0 || size > 16384 {
        return Err(SceneError::BadSize(size));
    }
    Ok(match name {
        "simple" => Arc::new(Simple::new(size)),
        "capsid" => Arc::new(Capsid::new(size)),
        "density" => Arc::new(Density::new(size)),
        "head" => Arc::new(Head::new(size)),
        _ => return Err(SceneError::Unknown(name.to_string())),
    })
}

/// Builds the whole volume of a scene (for tests and small sizes).
pub fn scene_volume(scene: &dyn Scene) -> Volume {
    let dims = scene.dims();
    let n = voxel_count(dims);
    let mut values = Vec::with_capacity(n);
    for z in 0..dims.z {
        for y in 0..dims.y {
            for x in 0..dims.x {
                values.push(scene.value(x, y, z));
            }
        }
    }
    let data = match scene.voxel_type() {
        VoxelType::U8 => VoxelData::U8(values.iter().map(|&v| v as u8).collect()),
        VoxelType::U16 => VoxelData::U16(values.iter().map(|&v| v as u16).collect()),
        VoxelType::F32 => VoxelData::F32(values),
    };
    Volume::new(dims, scene.spacing(), data)
        .expect("invariant: scenes have valid dims and finite values")
}

/// Cells of a scene made on demand.
#[derive(Debug, Clone)]
pub struct SceneSource {
    scene: Arc<dyn Scene>,
    grid: CellGrid,
}

impl SceneSource {
    /// Cuts `scene` into cells of `cell_size`.
    pub fn new(scene: Arc<dyn Scene>, cell_size: u32) -> Result<SceneSource, SceneError> {
        let d = scene.dims();
        check_dims(u64::from(d.x), u64::from(d.y), u64::from(d.z))
            .map_err(|_| SceneError::BadSize(d.max_element()))?;
        let grid = CellGrid::new(d, cell_size)?;
        Ok(SceneSource { scene, grid })
    }

    /// The scene.
    pub fn scene(&self) -> &Arc<dyn Scene> {
        &self.scene
    }
}

impl CellSource for SceneSource {
    fn grid(&self) -> CellGrid {
        self.grid
    }

    fn voxel_type(&self) -> VoxelType {
        self.scene.voxel_type()
    }

    fn spacing(&self) -> Vec3 {
        self.scene.spacing()
    }

    fn cell_range(&self, id: CellId) -> ValueRange {
        let base = self.grid.base(self.grid.coords(id));
        let s = self.grid.cell_size() as i32;
        let max = self.grid.dims().as_ivec3() - IVec3::ONE;
        let lo = (base - IVec3::ONE).clamp(IVec3::ZERO, max).as_uvec3();
        let hi = (base + IVec3::splat(s)).clamp(IVec3::ZERO, max).as_uvec3();
        self.scene.range_in_box(lo, hi)
    }

    fn load_cell(&self, id: CellId) -> Result<CellData, SourceError> {
        self.grid.check(id)?;
        let scene = &self.scene;
        Ok(build_cell(&self.grid, id, scene.voxel_type(), |x, y, z| {
            scene.value(x, y, z)
        }))
    }

    fn describe(&self) -> String {
        let d = self.grid.dims();
        format!(
            "{} {}x{}x{} {}",
            self.scene.name(),
            d.x,
            d.y,
            d.z,
            self.scene.voxel_type().name()
        )
    }
}
