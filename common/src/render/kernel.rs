//! The ray-casting kernel: advance one ray through the samples that fall in
//! one cell, front to back.
//!
//! Every algorithm (single process, RayFront, ActiveRay, CellFlow, the
//! baselines) renders by calling [`march`] with the cell its ray is in, so the
//! arithmetic per sample is one piece of code.
//!
//! Invariants:
//! - the samples of a ray inside cell `c` are exactly the contiguous run of
//!   `k` whose voxel `floor(p_k)` lies in `c`; [`march`] takes them four at a
//!   time and stops at the first position outside the cell's bounds, an exact
//!   float form of the same predicate ([`Traversal::segment_end`] finds the
//!   same end by a guess and an exact fix-up), never by accumulation, so how
//!   a ray is split into cells never changes which samples it takes or their
//!   order;
//! - positions are computed per lane with the arithmetic of
//!   [`RaySetup::position`] (`origin + dir * (k as f32 * dt)`, no fused
//!   multiply-add), so vector and scalar code give the same bits;
//! - an empty cell's samples have opacity exactly 0 (see `tf`), and so do the
//!   samples of a corner the cell marks transparent, so skipping them leaves
//!   the ray's state bit-identical; a group whose last corner carries a leap
//!   radius `R` skips the next `floor((R - 2 LEAP_MARGIN) / step)` samples
//!   (`step` the largest per-sample move on an axis), which lie within `R`
//!   of it and so are in the cell and transparent (see `sample::LEAP_SHIFT`);
//! - compositing is front to back in f32: `w = (1 - A) a; C += w c; A += w`,
//!   stopping at the first sample where `A >= threshold` (a threshold of 1 or
//!   more never stops early).

use glam::{IVec3, UVec3, Vec3};
use serde::{Deserialize, Serialize};
use wide::f32x4;

use crate::camera::RaySetup;
use crate::cell::{CellGrid, CellId};
use crate::render::Quality;
use crate::render::normals::{ShadeTable, with_table};
use crate::render::sample::{FLAT, Interp, LEAP_SHIFT, OCCUPIED, PreparedCell, floor_i32};
use crate::render::shading::FrameShading;
use crate::tf::Lut;

/// The margin, in voxels, a leap keeps from its radius for the rounding of
/// positions (far below it for coordinates under 2^16).
const LEAP_MARGIN: f32 = 1.0 / 32.0;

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

/// How the kernel shades a sample: Phong with the sample's interpolated
/// gradient ([`FrameShading`]) or the quantised normals' table
/// ([`ShadeTable`], [`Quality::Quantised`]).
pub trait Shader {
    /// Shaded colour of a sample with base colour `rgb` whose lower
    /// trilinear corner has block index `corner` in `cell`, with fractions
    /// `f`, at position `pos`; `flat` when the corner's occupancy byte says
    /// every gradient around it is zero. `TRILINEAR` and `PRE` are
    /// [`composite`]'s.
    fn shade_sample<const TRILINEAR: bool, const PRE: bool>(
        &self,
        rgb: Vec3,
        cell: &PreparedCell,
        corner: usize,
        f: Vec3,
        pos: Vec3,
        flat: bool,
    ) -> Vec3;
}

impl Shader for FrameShading {
    #[inline(always)]
    fn shade_sample<const TRILINEAR: bool, const PRE: bool>(
        &self,
        rgb: Vec3,
        cell: &PreparedCell,
        corner: usize,
        f: Vec3,
        pos: Vec3,
        flat: bool,
    ) -> Vec3 {
        // A flat corner's gradient is ±0 on every axis, which shades as
        // the zero vector.
        if flat {
            return self.shade(rgb, Vec3::ZERO);
        }
        let g = if PRE {
            cell.stored_gradient_at(corner, f)
        } else if TRILINEAR {
            cell.trilinear_gradient_at(corner, f)
        } else {
            cell.gradient(pos, Interp::Nearest)
        };
        self.shade(rgb, g)
    }
}

impl Shader for ShadeTable {
    /// With the preclassified records (trilinear): the quantised normal of
    /// the voxel nearest the sample (among its corner's eight, the one at
    /// offset 1 on each axis whose fraction is at least 0.5), stored in the
    /// cell; otherwise (nearest sampling) the quantised normal of the
    /// sample's gradient, the voxel's.
    #[inline(always)]
    fn shade_sample<const TRILINEAR: bool, const PRE: bool>(
        &self,
        rgb: Vec3,
        cell: &PreparedCell,
        corner: usize,
        f: Vec3,
        pos: Vec3,
        _flat: bool,
    ) -> Vec3 {
        if TRILINEAR && PRE {
            self.shade_normal(rgb, cell.nearest_normal_at(corner, f))
        } else if TRILINEAR {
            self.shade(rgb, cell.trilinear_gradient_at(corner, f))
        } else {
            self.shade(rgb, cell.gradient(pos, Interp::Nearest))
        }
    }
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
    /// Of those, samples that read voxels (their trilinear corner is not
    /// marked transparent).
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

/// The positions whose voxel lies in a box of cells: `lo <= p < hi` on
/// every axis (lanes x, y, z; lane 3 is unbounded), unbounded on the grid's
/// border faces (positions rounded past them still belong to the border
/// cell, as [`Traversal::cell_of_voxel`] clamps).
#[derive(Clone, Copy, Debug)]
struct CellBounds {
    lo: f32x4,
    hi: f32x4,
}

impl CellBounds {
    /// Whether position `p` (lanes x, y, z, 0) lies inside.
    #[inline(always)]
    fn contains(&self, p: f32x4) -> bool {
        (p.simd_ge(self.lo) & p.simd_lt(self.hi)).to_bitmask() == 0b1111
    }
}

/// `(x, y, z, 0)` as a vector.
#[inline(always)]
fn lanes3(v: Vec3) -> f32x4 {
    f32x4::new([v.x, v.y, v.z, 0.0])
}

/// The position of sample `k` as lanes `(x, y, z, 0)`, with the arithmetic
/// of [`RaySetup::position`].
#[inline(always)]
fn position4(origin: f32x4, dir: f32x4, k: u32, dt: f32) -> f32x4 {
    origin + dir * f32x4::splat(k as f32 * dt)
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
    /// The largest voxel coordinate per axis (`dims - 1`, lane 3 unused).
    max_voxel: f32x4,
    /// The grid's extent in voxels per axis (`counts * S`, lane 3 0).
    extent: f32x4,
}

impl Traversal {
    /// Builds the tables for `grid` with per-cell emptiness `empty`.
    pub fn new(grid: CellGrid, empty: Vec<bool>) -> Traversal {
        let dims = grid.dims();
        let s = grid.cell_size();
        let to_cell = [0, 1, 2].map(|a| (0..dims[a]).map(|v| v / s).collect());
        let distance = chebyshev_distance(&grid, &empty);
        let max = dims.saturating_sub(UVec3::ONE).as_vec3();
        Traversal {
            grid,
            to_cell,
            empty,
            distance,
            max_voxel: lanes3(max),
            extent: lanes3((grid.counts() * s).as_vec3()),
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

    /// The position bounds of cell `c` (see [`Traversal::box_bounds`]).
    #[inline(always)]
    fn cell_bounds(&self, c: UVec3) -> CellBounds {
        self.box_bounds(c, 0.0)
    }

    /// The position bounds of the box of cells within Chebyshev distance `r`
    /// of cell `c` (clipped to the grid): `floor(p)` lies in the box (after
    /// the clamp of [`Traversal::cell_of_voxel`]) exactly when `p` is inside
    /// them, since `floor(p) >= n` iff `p >= n` and `floor(p) < n` iff
    /// `p < n` for integer `n`. Every quantity is a small integer, exact in
    /// f32.
    #[inline(always)]
    fn box_bounds(&self, c: UVec3, r: f32) -> CellBounds {
        let c = lanes3(c.as_vec3());
        let s = f32x4::splat(self.grid.cell_size() as f32);
        let lo = (c - f32x4::splat(r)) * s;
        let hi = (c + f32x4::splat(r + 1.0)) * s;
        CellBounds {
            lo: lo
                .simd_le(f32x4::ZERO)
                .select(f32x4::splat(f32::NEG_INFINITY), lo),
            hi: hi
                .simd_ge(self.extent)
                .select(f32x4::splat(f32::INFINITY), hi),
        }
    }

    /// The cell holding position `p` (lanes x, y, z, 0), as
    /// `cell_of_voxel(floor_ivec3(p))`: clamping first gives the same voxel
    /// (`floor(clamp(p, 0, n - 1)) = clamp(floor(p), 0, n - 1)` for integer
    /// `n`), and truncation is the floor of a non-negative value.
    #[inline(always)]
    fn cell_of_position(&self, p: f32x4) -> UVec3 {
        let v = p
            .fast_max(f32x4::ZERO)
            .fast_min(self.max_voxel)
            .fast_trunc_int()
            .to_array();
        UVec3::new(
            self.to_cell[0][v[0] as usize],
            self.to_cell[1][v[1] as usize],
            self.to_cell[2][v[2] as usize],
        )
    }

    /// The cell holding sample `k`.
    #[inline(always)]
    pub fn cell_at(&self, setup: &RaySetup, k: u32, dt: f32) -> UVec3 {
        self.cell_of_position(lanes3(setup.position(k, dt)))
    }

    /// A first guess of the first sample after `k` outside `bounds` (exact
    /// up to rounding; callers fix it up), at most `k_end`. `origin`, `dir`
    /// and `inv_dir` are the ray's, as lanes.
    #[inline(always)]
    fn exit_guess(
        setup: &RaySetup,
        (origin, dir, inv_dir): (f32x4, f32x4, f32x4),
        k: u32,
        dt: f32,
        bounds: &CellBounds,
    ) -> u32 {
        // The face the ray leaves through on each axis; unbounded faces and
        // axes it does not move along give no exit.
        let face = dir.simd_gt(f32x4::ZERO).select(bounds.hi, bounds.lo);
        let t = ((face - origin) * inv_dir).to_array();
        let moving = dir.simd_ne(f32x4::ZERO).to_bitmask();
        let mut t_exit = f32::INFINITY;
        for (a, &t) in t.iter().enumerate().take(3) {
            if moving >> a & 1 == 1 {
                t_exit = t_exit.min(t);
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
        let ray = (
            lanes3(setup.origin),
            lanes3(setup.dir),
            lanes3(setup.inv_dir),
        );
        let bounds = self.cell_bounds(c);
        let at = |k: u32| position4(ray.0, ray.1, k, dt);
        let mut end = Self::exit_guess(setup, ray, k, dt, &bounds);
        // Exact fix-up with the membership predicate (membership is a
        // contiguous run, see the module docs).
        while end > k + 1 && !bounds.contains(at(end - 1)) {
            end -= 1;
        }
        while end < setup.k_end && bounds.contains(at(end)) {
            end += 1;
        }
        end
    }

    /// Moves `ray` forward over empty cells to the first sample in a
    /// non-empty cell and returns that cell, or `None` when the ray leaves
    /// the volume first. Skipped samples are exactly transparent.
    ///
    /// The common case, a ray already in a non-empty cell, is inlined; leaps
    /// are taken out of line.
    #[inline(always)]
    pub fn next_cell(
        &self,
        ray: &mut RayState,
        setup: &RaySetup,
        dt: f32,
        stats: &mut MarchStats,
    ) -> Option<(UVec3, CellId)> {
        if ray.k >= setup.k_end {
            return None;
        }
        let c = self.cell_at(setup, ray.k, dt);
        let id = self.grid.id(c);
        if self.distance[id.0 as usize] == 0 {
            return Some((c, id));
        }
        self.leap(ray, setup, dt, stats, c, id)
    }

    /// [`Traversal::next_cell`] from sample `ray.k`, which lies in empty
    /// cell `c` (`id`).
    #[inline(never)]
    fn leap(
        &self,
        ray: &mut RayState,
        setup: &RaySetup,
        dt: f32,
        stats: &mut MarchStats,
        mut c: UVec3,
        mut id: CellId,
    ) -> Option<(UVec3, CellId)> {
        let lanes = (
            lanes3(setup.origin),
            lanes3(setup.dir),
            lanes3(setup.inv_dir),
        );
        let at = |k: u32| position4(lanes.0, lanes.1, k, dt);
        loop {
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
                let bounds = self.box_bounds(c, f32::from(d - 1));
                let mut end = Self::exit_guess(setup, lanes, ray.k, dt, &bounds);
                while end > ray.k + 1 && !bounds.contains(at(end - 1)) {
                    end -= 1;
                }
                ray.k = end;
            }
            stats.samples_skipped += u64::from(ray.k - from);
            if ray.k >= setup.k_end {
                return None;
            }
            c = self.cell_of_position(at(ray.k));
            id = self.grid.id(c);
        }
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
    stats.segments += 1;
    let start = ray.k;
    let bounds = traversal.cell_bounds(c);
    let quality = params.lut.quality();
    // Nearest sampling classifies one voxel, so preclassification changes
    // nothing there and the exact path serves it.
    let pre = quality != Quality::Exact && params.interp == Interp::Trilinear;
    let owned;
    let cell = if pre && !cell.has_records(quality) {
        // A cell prepared without the job's table (never on the renderers'
        // paths, which prepare with it): build the same records here.
        owned = cell.with_records(params.lut);
        &owned
    } else {
        cell
    };
    let (end, terminated_at) = match &params.shade {
        Some(shade) if quality == Quality::Quantised => with_table(shade, |table| {
            dispatch(ray, setup, cell, &bounds, params, pre, Some(table), stats)
        }),
        Some(shade) => dispatch(ray, setup, cell, &bounds, params, pre, Some(shade), stats),
        None => dispatch::<FrameShading>(ray, setup, cell, &bounds, params, pre, None, stats),
    };
    stats.samples += u64::from(terminated_at.unwrap_or(end) - start);
    !(ray.terminated || ray.k >= setup.k_end)
}

/// [`composite`] for the interpolation, the records (`pre`) and the
/// shader (`None`: unshaded).
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the one call site's state, passed on
fn dispatch<S: Shader>(
    ray: &mut RayState,
    setup: &RaySetup,
    cell: &PreparedCell,
    bounds: &CellBounds,
    params: &KernelParams<'_>,
    pre: bool,
    shade: Option<&S>,
    stats: &mut MarchStats,
) -> (u32, Option<u32>) {
    match (shade.is_some(), params.interp, pre) {
        (false, Interp::Trilinear, false) => {
            composite::<false, true, false, S>(ray, setup, cell, bounds, params, None, stats)
        }
        (false, Interp::Trilinear, true) => {
            composite::<false, true, true, S>(ray, setup, cell, bounds, params, None, stats)
        }
        (false, Interp::Nearest, _) => {
            composite::<false, false, false, S>(ray, setup, cell, bounds, params, None, stats)
        }
        (true, Interp::Trilinear, false) => {
            composite::<true, true, false, S>(ray, setup, cell, bounds, params, shade, stats)
        }
        (true, Interp::Trilinear, true) => {
            composite::<true, true, true, S>(ray, setup, cell, bounds, params, shade, stats)
        }
        (true, Interp::Nearest, _) => {
            composite::<true, false, false, S>(ray, setup, cell, bounds, params, shade, stats)
        }
    }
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

/// `floor` of each lane as a float, with the arithmetic of [`floor_i32`]
/// (exact for |x| < 2^24).
#[inline(always)]
fn floor4(x: f32x4) -> f32x4 {
    let t = f32x4::from_i32x4(x.fast_trunc_int());
    t - (t.simd_gt(x) & f32x4::splat(1.0))
}

/// Truncation of each lane toward zero, as a float: the floor of lanes that
/// are not negative.
#[inline(always)]
fn trunc4(x: f32x4) -> f32x4 {
    f32x4::from_i32x4(x.fast_trunc_int())
}

/// Largest block side whose voxel indices are exact in f32 (`side^3 <= 2^24`).
const FLOAT_INDEX_MAX_SIDE: u32 = 256;

/// Whether voxel indices of a block of this side are computed in f32 (else
/// lane by lane in integers, the same indices).
#[cfg(not(test))]
#[inline(always)]
fn float_index(side: u32) -> bool {
    side <= FLOAT_INDEX_MAX_SIDE
}

/// As the non-test version, unless a test forces the integer path.
#[cfg(test)]
fn float_index(side: u32) -> bool {
    side <= FLOAT_INDEX_MAX_SIDE && !tests::INTEGER_INDEX.with(std::cell::Cell::get)
}

/// Composites the samples of one cell from `ray.k` on, four sample
/// positions at a time, shading them when `SHADE` (then `shade` must be
/// `Some`), interpolating trilinearly when `TRILINEAR` (else nearest), and
/// interpolating the cell's preclassified records when `PRE` (with
/// `TRILINEAR`; the cell must hold them).
/// Returns one past the cell's last sample and, if the ray terminated, one
/// past the terminating sample.
///
/// The cell's samples are the run of `k` whose position lies in `bounds`
/// (the predicate of [`Traversal::cell_at`]); sample `ray.k` is always
/// taken, as the caller found it in the cell.
#[inline(always)]
fn composite<const SHADE: bool, const TRILINEAR: bool, const PRE: bool, S: Shader>(
    ray: &mut RayState,
    setup: &RaySetup,
    cell: &PreparedCell,
    bounds: &CellBounds,
    params: &KernelParams<'_>,
    shade: Option<&S>,
    stats: &mut MarchStats,
) -> (u32, Option<u32>) {
    let lanes = f32x4::new([0.0, 1.0, 2.0, 3.0]);
    let dt = f32x4::splat(params.dt);
    let o = setup.origin.to_array().map(f32x4::splat);
    let d = setup.dir.to_array().map(f32x4::splat);
    let lo = bounds.lo.to_array().map(f32x4::splat);
    let hi = bounds.hi.to_array().map(f32x4::splat);
    let k_end = f32x4::splat(setup.k_end as f32);
    let half = f32x4::splat(0.5);
    let origin = cell.origin.as_vec3().to_array().map(f32x4::splat);
    let l_min = f32x4::splat(1.0);
    let l_max = f32x4::splat(cell.side as f32 - 3.0);
    let side = f32x4::splat(cell.side as f32);
    let float_index = float_index(cell.side);
    // Off the grid's lower faces every position in the cell is at least 1,
    // so `q = p - 0.5` is positive and truncation is its floor. (Lanes past
    // the cell may truncate differently; they are masked off, and their
    // clamped corners are only read as occupancy bytes.)
    let interior = (bounds.lo.simd_gt(f32x4::NEG_INFINITY).to_bitmask() & 0b111) == 0b111;
    let s = cell.side as usize;
    // Samples per voxel of Chebyshev distance, for leaps.
    let inv_step = 1.0 / (setup.dir.abs().max_element() * params.dt);

    let (mut rgb, mut alpha) = (ray.rgb, ray.alpha);
    let mut k = ray.k;
    let mut force_first = 1u32;
    let mut result = None;
    let (mut read, mut composited) = (0u64, 0u64);
    // Sample indices k..k+4 as floats (exact below 2^24). They advance by a
    // constant 4 while groups are full, so a group's positions do not wait
    // for the previous group's membership test.
    let mut kf = f32x4::splat(k as f32) + lanes;
    'groups: loop {
        // Positions with the arithmetic of `RaySetup::position`.
        let t = kf * dt;
        let p = [o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t];
        let inside = p[0].simd_ge(lo[0])
            & p[0].simd_lt(hi[0])
            & p[1].simd_ge(lo[1])
            & p[1].simd_lt(hi[1])
            & p[2].simd_ge(lo[2])
            & p[2].simd_lt(hi[2])
            & kf.simd_lt(k_end);
        // Membership is a contiguous run: the cell's samples in this group
        // are the lanes before the first one outside.
        let n_in = (!(inside.to_bitmask() | force_first)).trailing_zeros();
        force_first = 0;
        // Lower trilinear corners, block-local and clamped as in
        // `PreparedCell::corner`.
        let q = [p[0] - half, p[1] - half, p[2] - half];
        let fl = if interior {
            [trunc4(q[0]), trunc4(q[1]), trunc4(q[2])]
        } else {
            [floor4(q[0]), floor4(q[1]), floor4(q[2])]
        };
        let l = [
            (fl[0] - origin[0]).fast_max(l_min).fast_min(l_max),
            (fl[1] - origin[1]).fast_max(l_min).fast_min(l_max),
            (fl[2] - origin[2]).fast_max(l_min).fast_min(l_max),
        ];
        let idx: [usize; 4] = if float_index {
            ((l[2] * side + l[1]) * side + l[0])
                .fast_trunc_int()
                .to_array()
                .map(|i| i as u32 as usize)
        } else {
            let [x, y, z] = l.map(|v| v.fast_trunc_int().to_array());
            std::array::from_fn(|i| {
                (z[i] as u32 as usize * s + y[i] as u32 as usize) * s + x[i] as u32 as usize
            })
        };
        // Every lane's corner is clamped into the block, so all four bytes
        // can be read; lanes past the cell are masked off.
        let bytes = u32::from_le_bytes(idx.map(|i| cell.occupancy_at(i)));
        let in_cell = ((1u64 << (8 * n_in)) - 1) as u32;
        let mut occupied = bytes & in_cell & (u32::from(OCCUPIED) * 0x0101_0101);
        if occupied != 0 {
            let f = [
                (q[0] - fl[0]).to_array(),
                (q[1] - fl[1]).to_array(),
                (q[2] - fl[2]).to_array(),
            ];
            let p = p.map(f32x4::to_array);
            while occupied != 0 {
                let bit = occupied.trailing_zeros();
                let i = (bit / 8) as usize;
                occupied &= occupied - 1;
                let flat = bytes >> (bit & !7) & u32::from(FLAT) != 0;
                read += 1;
                let f = Vec3::new(f[0][i], f[1][i], f[2][i]);
                let pos = Vec3::new(p[0][i], p[1][i], p[2][i]);
                let e = if PRE {
                    cell.classified_at(idx[i], f)
                } else {
                    let value = if TRILINEAR {
                        cell.trilinear_value_at(idx[i], f)
                    } else {
                        cell.value(pos, Interp::Nearest)
                    };
                    params.lut.lookup_vec4(value)
                };
                if e.w <= 0.0 {
                    continue;
                }
                composited += 1;
                let base = e.truncate();
                let c = match shade {
                    Some(shade) if SHADE => {
                        shade.shade_sample::<TRILINEAR, PRE>(base, cell, idx[i], f, pos, flat)
                    }
                    _ => base,
                };
                let w = (1.0 - alpha) * e.w;
                rgb += c * w;
                alpha += w;
                if alpha >= params.threshold {
                    ray.terminated = true;
                    k += i as u32 + 1;
                    result = Some(k);
                    break 'groups;
                }
            }
        }
        if n_in < 4 {
            k += n_in;
            break;
        }
        k += 4;
        // Lane 3's corner is transparent with a leap radius: the samples
        // within it are in the cell and transparent (`LEAP_SHIFT`).
        let radius = bytes >> (24 + LEAP_SHIFT);
        if radius != 0 {
            let n = ((radius as f32 - 2.0 * LEAP_MARGIN) * inv_step) as u32;
            if n > 0 {
                k = k.saturating_add(n).min(setup.k_end);
                if k >= setup.k_end {
                    break;
                }
                kf = f32x4::splat(k as f32) + lanes;
                continue;
            }
        }
        kf += f32x4::splat(4.0);
        if k >= setup.k_end {
            break;
        }
    }
    ray.rgb = rgb;
    ray.alpha = alpha;
    ray.k = k;
    stats.samples_read += read;
    stats.samples_composited += composited;
    (k, result)
}

#[cfg(test)]
mod tests;
