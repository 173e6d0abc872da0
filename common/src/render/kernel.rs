//! The ray-casting kernel: advance one ray through the samples that fall in
//! one cell, front to back.
//!
//! Every algorithm (single process, RayFront, ActiveRay, CellFlow, the
//! baselines) renders by calling [`march`] with the cell its ray is in, so the
//! arithmetic per sample is one piece of code.
//!
//! Invariants:
//! - the samples of a ray inside cell `c` are exactly the contiguous run of
//!   `k` whose voxel `floor(p_k)` lies in `c` ([`segment_end`] finds its end
//!   with the same predicate, never by accumulation), so how a ray is split
//!   into cells never changes which samples it takes or their order;
//! - an empty cell's samples have opacity exactly 0 (see `tf`), so skipping
//!   them leaves the ray's state bit-identical;
//! - compositing is front to back in f32: `w = (1 - A) a; C += w c; A += w`,
//!   stopping at the first sample where `A >= threshold` (a threshold of 1 or
//!   more never stops early).

use glam::{IVec3, UVec3, Vec3};
use serde::{Deserialize, Serialize};

use crate::camera::{FrameGeometry, RaySetup};
use crate::cell::{CellGrid, CellId};
use crate::render::sample::{Interp, PreparedCell, floor_i32};
use crate::tf::Lut;

/// Phong shading with up to three directional lights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shading {
    /// Ambient coefficient.
    pub ambient: f32,
    /// Diffuse coefficient.
    pub diffuse: f32,
    /// Specular coefficient.
    pub specular: f32,
    /// Specular exponent.
    pub shininess: i32,
    /// Light directions in camera space (x right, y up, z towards the
    /// viewer), pointing towards the lights; at most three.
    pub lights: Vec<[f32; 3]>,
}

impl Default for Shading {
    fn default() -> Shading {
        Shading {
            ambient: 0.25,
            diffuse: 0.6,
            specular: 0.3,
            shininess: 16,
            lights: vec![[0.0, 0.0, 1.0], [-0.6, 0.6, 0.5], [0.7, 0.2, 0.4]],
        }
    }
}

impl Shading {
    /// Checks the coefficients and lights.
    pub fn validate(&self) -> Result<(), String> {
        if self.lights.is_empty() || self.lights.len() > 3 {
            return Err(format!(
                "shading needs 1 to 3 lights, got {}",
                self.lights.len()
            ));
        }
        let coeffs = [self.ambient, self.diffuse, self.specular];
        if !coeffs
            .iter()
            .all(|c| c.is_finite() && (0.0..=4.0).contains(c))
        {
            return Err("shading coefficients must lie in [0, 4]".into());
        }
        if !(1..=256).contains(&self.shininess) {
            return Err("shininess must be between 1 and 256".into());
        }
        for (i, l) in self.lights.iter().enumerate() {
            let v = Vec3::from(*l);
            if !v.is_finite() || v.length() < 1e-6 {
                return Err(format!("light {i} must be a non-zero finite direction"));
            }
        }
        Ok(())
    }
}

/// Per-frame constants of the kernel.
#[derive(Clone, Debug)]
pub struct KernelParams<'a> {
    /// Transfer function sampled for this step.
    pub lut: &'a Lut,
    /// Step between samples (world units).
    pub dt: f32,
    /// Interpolation.
    pub interp: Interp,
    /// Early-termination threshold.
    pub threshold: f32,
    /// Shading, resolved for the frame.
    pub shade: Option<FrameShading>,
}

/// Shading resolved for one frame: world light and halfway vectors.
#[derive(Clone, Copy, Debug)]
pub struct FrameShading {
    ambient: f32,
    diffuse: f32,
    specular: f32,
    shininess: i32,
    n_lights: usize,
    lights: [Vec3; 3],
    halfway: [Vec3; 3],
    inv_spacing: Vec3,
}

impl FrameShading {
    /// Resolves camera-space lights for a frame.
    pub fn new(shading: &Shading, geometry: &FrameGeometry, spacing: Vec3) -> FrameShading {
        let mut lights = [Vec3::ZERO; 3];
        let mut halfway = [Vec3::ZERO; 3];
        let to_viewer = -geometry.view_dir;
        for (i, l) in shading.lights.iter().take(3).enumerate() {
            let w =
                (geometry.right * l[0] + geometry.up * l[1] + to_viewer * l[2]).normalize_or_zero();
            lights[i] = w;
            halfway[i] = (w + to_viewer).normalize_or_zero();
        }
        FrameShading {
            ambient: shading.ambient,
            diffuse: shading.diffuse,
            specular: shading.specular,
            shininess: shading.shininess,
            n_lights: shading.lights.len().min(3),
            lights,
            halfway,
            inv_spacing: spacing.recip(),
        }
    }

    /// Shaded colour of a sample with base colour `rgb` and voxel-space
    /// gradient `g` (two-sided lighting).
    #[inline(always)]
    pub fn shade(&self, rgb: Vec3, g: Vec3) -> Vec3 {
        let g = g * self.inv_spacing;
        let len2 = g.length_squared();
        if len2 < 1e-12 {
            return rgb * self.ambient;
        }
        let n = g * len2.sqrt().recip();
        let mut diff = 0.0;
        let mut spec = 0.0;
        for i in 0..self.n_lights {
            diff += n.dot(self.lights[i]).abs();
            spec += powi(n.dot(self.halfway[i]).abs(), self.shininess);
        }
        rgb * (self.ambient + self.diffuse * diff) + Vec3::splat(self.specular * spec)
    }
}

/// `x^n` by repeated squaring (no library call; the same operations on
/// every machine).
#[inline(always)]
pub fn powi(mut x: f32, mut n: i32) -> f32 {
    let mut acc = 1.0f32;
    while n > 0 {
        if n & 1 == 1 {
            acc *= x;
        }
        x *= x;
        n >>= 1;
    }
    acc
}

/// The compositing state of one ray.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct RayState {
    /// Next sample index.
    pub k: u32,
    /// Accumulated colour (premultiplied).
    pub rgb: Vec3,
    /// Accumulated opacity.
    pub alpha: f32,
    /// Stopped by early termination.
    pub terminated: bool,
}

impl RayState {
    /// A fresh ray at its first sample.
    pub fn start(setup: &RaySetup) -> RayState {
        RayState {
            k: setup.k_first,
            ..RayState::default()
        }
    }

    /// The pixel value over `background`: RGB and the ray's opacity.
    pub fn pixel(&self, background: Vec3) -> [f32; 4] {
        let c = self.rgb + background * (1.0 - self.alpha);
        [c.x, c.y, c.z, self.alpha]
    }
}

/// Work counters of the kernel.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MarchStats {
    /// Sample positions taken in non-empty cells.
    pub samples: u64,
    /// Of those, samples that read voxels (not in a transparent sub-block).
    pub samples_read: u64,
    /// Of those, samples with non-zero opacity (shaded and composited).
    pub samples_composited: u64,
    /// Samples stepped over in empty cells.
    pub samples_skipped: u64,
    /// Ray segments through non-empty cells.
    pub segments: u64,
    /// Ray segments stepped over in empty cells.
    pub empty_segments: u64,
}

impl MarchStats {
    /// Adds another set of counters.
    pub fn add(&mut self, o: &MarchStats) {
        self.samples += o.samples;
        self.samples_read += o.samples_read;
        self.samples_composited += o.samples_composited;
        self.samples_skipped += o.samples_skipped;
        self.segments += o.segments;
        self.empty_segments += o.empty_segments;
    }
}

/// How a ray finds its cells: voxel-to-cell tables, per-cell emptiness for
/// the transfer function, and a Chebyshev distance field over the cell grid
/// that lets rays leap across empty space.
#[derive(Clone, Debug)]
pub struct Traversal {
    grid: CellGrid,
    to_cell: [Vec<u32>; 3],
    empty: Vec<bool>,
    /// Chebyshev distance, in cells, to the nearest non-empty cell (0 for a
    /// non-empty cell, `u16::MAX` when every cell is empty).
    distance: Vec<u16>,
}

impl Traversal {
    /// Builds the tables for `grid` with per-cell emptiness `empty`.
    pub fn new(grid: CellGrid, empty: Vec<bool>) -> Traversal {
        let dims = grid.dims();
        let s = grid.cell_size();
        let to_cell = [0, 1, 2].map(|a| (0..dims[a]).map(|v| v / s).collect());
        let distance = chebyshev_distance(&grid, &empty);
        Traversal {
            grid,
            to_cell,
            empty,
            distance,
        }
    }

    /// The cell grid.
    pub fn grid(&self) -> &CellGrid {
        &self.grid
    }

    /// Per-cell emptiness.
    pub fn empty_mask(&self) -> &[bool] {
        &self.empty
    }

    /// Whether a cell is empty for the transfer function.
    #[inline]
    pub fn is_empty(&self, id: CellId) -> bool {
        self.empty[id.0 as usize]
    }

    /// The cell holding integer voxel `v` (clamped into the grid).
    #[inline(always)]
    pub fn cell_of_voxel(&self, v: IVec3) -> UVec3 {
        let max = self.grid.dims().as_ivec3() - IVec3::ONE;
        let c = v.clamp(IVec3::ZERO, max);
        UVec3::new(
            self.to_cell[0][c.x as usize],
            self.to_cell[1][c.y as usize],
            self.to_cell[2][c.z as usize],
        )
    }

    /// The cell holding sample `k`.
    #[inline(always)]
    pub fn cell_at(&self, setup: &RaySetup, k: u32, dt: f32) -> UVec3 {
        self.cell_of_voxel(setup.voxel(k, dt))
    }

    /// Whether sample `k` lies in the box of cells `lo..=hi`.
    #[inline(always)]
    fn in_box(&self, setup: &RaySetup, k: u32, dt: f32, lo: UVec3, hi: UVec3) -> bool {
        let c = self.cell_at(setup, k, dt);
        c.cmpge(lo).all() && c.cmple(hi).all()
    }

    /// A first guess of the first sample after `k` outside the box of cells
    /// `lo..=hi` (exact up to rounding; callers fix it up), at most `k_end`.
    #[inline(always)]
    fn box_exit_guess(&self, setup: &RaySetup, k: u32, dt: f32, lo: UVec3, hi: UVec3) -> u32 {
        let s = self.grid.cell_size() as f32;
        let counts = self.grid.counts();
        let mut t_exit = f32::INFINITY;
        for a in 0..3 {
            let d = setup.dir[a];
            // Faces on the grid's border are not exits: positions rounded
            // past them still belong to the border cell.
            if d > 0.0 && hi[a] + 1 < counts[a] {
                t_exit = t_exit.min(((hi[a] + 1) as f32 * s - setup.origin[a]) / d);
            } else if d < 0.0 && lo[a] > 0 {
                t_exit = t_exit.min((lo[a] as f32 * s - setup.origin[a]) / d);
            }
        }
        let est = t_exit / dt;
        if est.is_nan() || est >= setup.k_end as f32 {
            return setup.k_end;
        }
        // ceil without a libm call
        let up = -floor_i32(-est);
        (up.max(0) as u32).max(k + 1)
    }

    /// The first sample index after `k` that is not in cell `c` (or
    /// `k_end`); sample `k` must be in `c`.
    pub fn segment_end(&self, setup: &RaySetup, k: u32, c: UVec3, dt: f32) -> u32 {
        let mut end = self.box_exit_guess(setup, k, dt, c, c);
        // Exact fix-up with the membership predicate (membership is a
        // contiguous run, see the module docs).
        while end > k + 1 && !self.in_box(setup, end - 1, dt, c, c) {
            end -= 1;
        }
        while end < setup.k_end && self.in_box(setup, end, dt, c, c) {
            end += 1;
        }
        end
    }

    /// Moves `ray` forward over empty cells to the first sample in a
    /// non-empty cell and returns that cell, or `None` when the ray leaves
    /// the volume first. Skipped samples are exactly transparent.
    #[inline]
    pub fn next_cell(
        &self,
        ray: &mut RayState,
        setup: &RaySetup,
        dt: f32,
        stats: &mut MarchStats,
    ) -> Option<(UVec3, CellId)> {
        let max = self.grid.counts() - UVec3::ONE;
        while ray.k < setup.k_end {
            let c = self.cell_at(setup, ray.k, dt);
            let id = self.grid.id(c);
            let d = self.distance[id.0 as usize];
            if d == 0 {
                return Some((c, id));
            }
            stats.empty_segments += 1;
            let from = ray.k;
            if d == u16::MAX {
                ray.k = setup.k_end;
            } else {
                // Every cell within d - 1 (Chebyshev) of this one is empty:
                // leap to where the ray leaves that box. Samples up to the
                // exit are inside the box, so skipping them is exact.
                let r = UVec3::splat(u32::from(d - 1));
                let lo = c.saturating_sub(r);
                let hi = (c + r).min(max);
                let mut end = self.box_exit_guess(setup, ray.k, dt, lo, hi);
                while end > ray.k + 1 && !self.in_box(setup, end - 1, dt, lo, hi) {
                    end -= 1;
                }
                ray.k = end;
            }
            stats.samples_skipped += u64::from(ray.k - from);
        }
        None
    }
}

/// Chebyshev (26-neighbour) distance transform from the non-empty cells.
fn chebyshev_distance(grid: &CellGrid, empty: &[bool]) -> Vec<u16> {
    let n = grid.n_cells() as usize;
    let mut dist = vec![u16::MAX; n];
    let mut frontier: Vec<u32> = Vec::new();
    for (i, &e) in empty.iter().enumerate() {
        if !e {
            dist[i] = 0;
            frontier.push(i as u32);
        }
    }
    let counts = grid.counts().as_ivec3();
    let mut level = 0u16;
    while !frontier.is_empty() && level < u16::MAX - 1 {
        level += 1;
        let mut next = Vec::new();
        for &i in &frontier {
            let c = grid.coords(CellId(i)).as_ivec3();
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let q = c + IVec3::new(dx, dy, dz);
                        if q.cmplt(IVec3::ZERO).any() || q.cmpge(counts).any() {
                            continue;
                        }
                        let j = grid.id(q.as_uvec3()).0 as usize;
                        if dist[j] == u16::MAX {
                            dist[j] = level;
                            next.push(j as u32);
                        }
                    }
                }
            }
        }
        frontier = next;
    }
    dist
}

/// Advances `ray` through non-empty cell `c`; returns whether it goes on.
#[inline]
pub fn march(
    ray: &mut RayState,
    setup: &RaySetup,
    c: UVec3,
    cell: &PreparedCell,
    traversal: &Traversal,
    params: &KernelParams<'_>,
    stats: &mut MarchStats,
) -> bool {
    let end = traversal.segment_end(setup, ray.k, c, params.dt);
    stats.segments += 1;
    let start = ray.k;
    let terminated_at = match params.shade {
        None => composite::<false>(ray, setup, cell, params, None, end, stats),
        Some(ref shade) => composite::<true>(ray, setup, cell, params, Some(shade), end, stats),
    };
    stats.samples += u64::from(terminated_at.unwrap_or(end) - start);
    !(ray.terminated || ray.k >= setup.k_end)
}

/// Casts one ray to completion, asking `get` for each non-empty cell it
/// enters: the traversal loop shared by every renderer that owns whole rays.
#[inline]
pub fn cast<E>(
    ray: &mut RayState,
    setup: &RaySetup,
    traversal: &Traversal,
    params: &KernelParams<'_>,
    stats: &mut MarchStats,
    mut get: impl FnMut(CellId) -> Result<std::sync::Arc<PreparedCell>, E>,
) -> Result<(), E> {
    while let Some((c, id)) = traversal.next_cell(ray, setup, params.dt, stats) {
        let cell = get(id)?;
        if !march(ray, setup, c, &cell, traversal, params, stats) {
            break;
        }
    }
    Ok(())
}

/// Composites samples `[ray.k, end)` of one cell, shading them when `SHADE`
/// (then `shade` must be `Some`); returns the index one past the
/// terminating sample if the ray terminated.
#[inline(always)]
fn composite<const SHADE: bool>(
    ray: &mut RayState,
    setup: &RaySetup,
    cell: &PreparedCell,
    params: &KernelParams<'_>,
    shade: Option<&FrameShading>,
    end: u32,
    stats: &mut MarchStats,
) -> Option<u32> {
    let (mut rgb, mut alpha) = (ray.rgb, ray.alpha);
    let mut k = ray.k;
    let mut result = None;
    let (mut read, mut composited) = (0u64, 0u64);
    while k < end {
        let pos = setup.position(k, params.dt);
        k += 1;
        let (l, f) = cell.corner(pos);
        if !cell.occupied(l) {
            continue;
        }
        read += 1;
        let value = match params.interp {
            Interp::Trilinear => cell.trilinear_value(l, f),
            Interp::Nearest => cell.value(pos, Interp::Nearest),
        };
        let e = params.lut.lookup(value);
        if e[3] <= 0.0 {
            continue;
        }
        composited += 1;
        let base = Vec3::new(e[0], e[1], e[2]);
        let c = match shade {
            Some(shade) if SHADE => {
                let g = match params.interp {
                    Interp::Trilinear => cell.trilinear_gradient(l, f),
                    Interp::Nearest => cell.gradient(pos, Interp::Nearest),
                };
                shade.shade(base, g)
            }
            _ => base,
        };
        let w = (1.0 - alpha) * e[3];
        rgb += c * w;
        alpha += w;
        if alpha >= params.threshold {
            ray.terminated = true;
            result = Some(k);
            break;
        }
    }
    ray.rgb = rgb;
    ray.alpha = alpha;
    ray.k = k;
    stats.samples_read += read;
    stats.samples_composited += composited;
    result
}
