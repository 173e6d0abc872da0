//! Rendering: sampling, the ray-casting kernel, the single-process frame
//! renderer and the f64 reference renderer.
//!
//! Invariants:
//! - a frame's pixels depend only on the source's voxels, the transfer
//!   function, the camera and [`RenderSettings`]; tile size, cell size, cache
//!   budget and thread count are execution parameters that never change a
//!   bit (the determinism tests check this);
//! - ray casting runs on rayon, one tile per task.

pub mod cache;
pub mod front;
pub mod kernel;
pub mod normals;
pub mod reference;
pub mod sample;
pub mod shading;

use std::sync::Arc;

use glam::{UVec3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, CameraError, FrameGeometry};
use crate::cell::CellId;
use crate::image::Image;
use crate::render::cache::{CacheStats, CellCache};
use crate::render::front::{FtbOrder, RayQueues};
use crate::render::kernel::{KernelParams, MarchStats, RayState, Traversal};
use crate::render::sample::Interp;
use crate::render::shading::{FrameShading, Shading};
use crate::source::{CellSource, SourceError};
use crate::tf::{Lut, TfError, TransferFunction};
use crate::tile::{TileGrid, TileOrder, TileRect};

/// Default early-termination threshold.
pub const DEFAULT_EARLY_TERMINATION: f32 = 0.99;

/// Default sampling step in voxels.
pub const DEFAULT_STEP: f32 = 1.0;

/// The settings that, with the volume, transfer function and camera,
/// determine every pixel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderSettings {
    /// Interpolation.
    #[serde(default)]
    pub interp: Interp,
    /// Step between samples in voxels (of the smallest spacing).
    #[serde(default = "default_step")]
    pub step_voxels: f32,
    /// Phong shading, or none.
    #[serde(default)]
    pub shading: Option<Shading>,
    /// Early ray termination threshold; 1.0 or more turns it off.
    #[serde(default = "default_threshold")]
    pub early_termination: f32,
    /// Background colour.
    #[serde(default)]
    pub background: [f32; 3],
    /// How samples are classified and shaded (see [`Quality`]).
    #[serde(default)]
    pub quality: Quality,
}

pub use crate::tf::Quality;

impl Lut {
    /// The table of a render: `tf` for `settings`' step and quality.
    pub fn for_settings(tf: &TransferFunction, settings: &RenderSettings) -> Lut {
        Lut::new(tf, settings.step_voxels).with_quality(settings.quality)
    }
}

fn default_step() -> f32 {
    DEFAULT_STEP
}

fn default_threshold() -> f32 {
    DEFAULT_EARLY_TERMINATION
}

impl Default for RenderSettings {
    fn default() -> RenderSettings {
        RenderSettings {
            interp: Interp::Trilinear,
            step_voxels: DEFAULT_STEP,
            shading: Some(Shading::default()),
            early_termination: DEFAULT_EARLY_TERMINATION,
            background: [0.0, 0.0, 0.0],
            quality: Quality::Exact,
        }
    }
}

impl RenderSettings {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), RenderError> {
        if !(self.step_voxels.is_finite() && (0.01..=64.0).contains(&self.step_voxels)) {
            return Err(RenderError::Settings(format!(
                "step {} must lie in [0.01, 64] voxels",
                self.step_voxels
            )));
        }
        if !(self.early_termination.is_finite() && self.early_termination > 0.0) {
            return Err(RenderError::Settings(format!(
                "early termination {} must be positive (1.0 turns it off)",
                self.early_termination
            )));
        }
        if !self
            .background
            .iter()
            .all(|c| c.is_finite() && (0.0..=1.0).contains(c))
        {
            return Err(RenderError::Settings(
                "background components must lie in [0, 1]".into(),
            ));
        }
        if let Some(s) = &self.shading {
            s.validate().map_err(RenderError::Settings)?;
        }
        Ok(())
    }

    /// The threshold the kernel compares against (infinite when off).
    pub fn kernel_threshold(&self) -> f32 {
        if self.early_termination >= 1.0 {
            f32::INFINITY
        } else {
            self.early_termination
        }
    }
}

/// Errors rendering a frame.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RenderError {
    /// The camera or image size is unusable.
    #[error(transparent)]
    Camera(#[from] CameraError),
    /// The transfer function is invalid.
    #[error(transparent)]
    Tf(#[from] TfError),
    /// A cell could not be loaded.
    #[error(transparent)]
    Source(#[from] SourceError),
    /// A render setting is invalid.
    #[error("render settings: {0}")]
    Settings(String),
}

/// The per-frame counters of a render.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameStats {
    /// Kernel counters.
    pub march: MarchStats,
    /// Rays cast (pixels whose ray meets the volume).
    pub rays: u64,
    /// Cell requests (tile-local distinct non-empty cells).
    pub cell_requests: u64,
}

/// Everything per frame the kernel needs: geometry, lut and shading.
#[derive(Debug)]
pub struct FrameContext<'a> {
    /// Ray geometry.
    pub geometry: FrameGeometry,
    /// Kernel constants.
    pub params: KernelParams<'a>,
    /// Background colour.
    pub background: Vec3,
}

impl<'a> FrameContext<'a> {
    /// Resolves a camera for a source's grid.
    pub fn new(
        camera: &Camera,
        width: u32,
        height: u32,
        dims: UVec3,
        spacing: Vec3,
        settings: &RenderSettings,
        lut: &'a Lut,
    ) -> Result<FrameContext<'a>, RenderError> {
        let geometry =
            FrameGeometry::new(camera, width, height, dims, spacing, settings.step_voxels)?;
        let shade = settings
            .shading
            .as_ref()
            .map(|s| FrameShading::new(s, &geometry, spacing));
        Ok(FrameContext {
            params: KernelParams {
                lut,
                dt: geometry.dt,
                interp: settings.interp,
                threshold: settings.kernel_threshold(),
                shade,
            },
            geometry,
            background: Vec3::from(settings.background),
        })
    }

    /// The pixel of a ray that misses the volume.
    pub fn background_pixel(&self) -> [f32; 4] {
        RayState::default().pixel(self.background)
    }
}

/// Which cells of a source are empty for a transfer function.
pub fn empty_cells(source: &dyn CellSource, lut: &Lut) -> Vec<bool> {
    let grid = source.grid();
    (0..grid.n_cells())
        .into_par_iter()
        .map(|i| lut.is_transparent(source.cell_range(CellId(i))))
        .collect()
}

/// Renders whole frames in one process: tiles in parallel on rayon, cells
/// from a shared cache.
#[derive(Debug)]
pub struct FrameRenderer {
    source: Arc<dyn CellSource>,
    settings: RenderSettings,
    lut: Arc<Lut>,
    traversal: Traversal,
    cache: CellCache,
    tile_size: u32,
    order: TileOrder,
}

impl FrameRenderer {
    /// A renderer of `source` with `tf` and `settings`, cutting frames into
    /// tiles of `tile_size` and caching at most `cache_bytes` of cells.
    pub fn new(
        source: Arc<dyn CellSource>,
        tf: &TransferFunction,
        settings: RenderSettings,
        tile_size: u32,
        cache_bytes: usize,
    ) -> Result<FrameRenderer, RenderError> {
        tf.validate()?;
        settings.validate()?;
        let lut = Arc::new(Lut::for_settings(tf, &settings));
        let cache = CellCache::new(cache_bytes, Some(Arc::clone(&lut)));
        let traversal = Traversal::new(source.grid(), empty_cells(source.as_ref(), &lut));
        Ok(FrameRenderer {
            source,
            settings,
            lut,
            traversal,
            cache,
            tile_size: tile_size.max(1),
            order: TileOrder::Hilbert,
        })
    }

    /// The source rendered.
    pub fn source(&self) -> &Arc<dyn CellSource> {
        &self.source
    }

    /// The settings.
    pub fn settings(&self) -> &RenderSettings {
        &self.settings
    }

    /// Per-cell emptiness for the transfer function.
    pub fn empty_mask(&self) -> &[bool] {
        self.traversal.empty_mask()
    }

    /// Cache counters so far.
    pub fn cache_stats(&self) -> CacheStats {
        self.cache.stats()
    }

    /// Renders one frame.
    pub fn render(
        &self,
        camera: &Camera,
        width: u32,
        height: u32,
    ) -> Result<(Image, FrameStats), RenderError> {
        let grid = self.source.grid();
        let ctx = FrameContext::new(
            camera,
            width,
            height,
            grid.dims(),
            self.source.spacing(),
            &self.settings,
            &self.lut,
        )?;
        let tiles = TileGrid::new(width, height, self.tile_size);
        let order = tiles.order(self.order);
        let results: Vec<(TileRect, Vec<[f32; 4]>, FrameStats)> = order
            .par_iter()
            .map(|&id| {
                let rect = tiles.rect(id);
                let (pixels, stats) = self.render_tile(&ctx, &rect)?;
                Ok((rect, pixels, stats))
            })
            .collect::<Result<_, RenderError>>()?;
        let mut image = Image::new(width, height, ctx.background_pixel());
        let mut stats = FrameStats::default();
        for (rect, pixels, s) in results {
            image.put_tile(&rect, &pixels);
            stats.march.add(&s.march);
            stats.rays += s.rays;
            stats.cell_requests += s.cell_requests;
        }
        Ok((image, stats))
    }

    fn render_tile(
        &self,
        ctx: &FrameContext<'_>,
        rect: &TileRect,
    ) -> Result<(Vec<[f32; 4]>, FrameStats), RenderError> {
        let grid = self.traversal.grid();
        let order = FtbOrder::for_frame(&ctx.geometry, grid);
        let mut stats = FrameStats::default();
        let mut front = RayQueues::new();
        for (i, (x, y)) in rect.pixels().enumerate() {
            if let Some(setup) = ctx.geometry.ray(x, y) {
                stats.rays += 1;
                front.add(
                    setup,
                    i as u64,
                    &order,
                    &self.traversal,
                    ctx.params.dt,
                    &mut stats.march,
                );
            }
        }
        // Cells front to back: each is fetched once per tile and stays hot
        // while every ray of the tile crosses it.
        let mut finished = Vec::new();
        while let Some(id) = front.peek() {
            let cell = self.cache.get(self.source.as_ref(), id)?;
            stats.cell_requests += 1;
            finished.clear();
            front.activate(
                &cell,
                &order,
                &self.traversal,
                std::slice::from_ref(&ctx.params),
                |_| 0,
                &mut stats.march,
                &mut finished,
                crate::render::front::PARALLEL_QUEUE,
            );
        }
        let mut pixels = vec![ctx.background_pixel(); rect.n_pixels()];
        for ray in front.rays() {
            pixels[ray.tag as usize] = ray.state.pixel(ctx.background);
        }
        Ok((pixels, stats))
    }
}

#[cfg(test)]
mod tests;
