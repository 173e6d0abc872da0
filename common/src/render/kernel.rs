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

use glam::{UVec3, Vec3};
use serde::{Deserialize, Serialize};

use crate::camera::{FrameGeometry, RaySetup};
use crate::cell::CellGrid;
use crate::render::sample::{Interp, PreparedCell};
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
            spec += n.dot(self.halfway[i]).abs().powi(self.shininess);
        }
        rgb * (self.ambient + self.diffuse * diff) + Vec3::splat(self.specular * spec)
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
    /// Samples evaluated (voxels read).
    pub samples: u64,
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
        self.samples_skipped += o.samples_skipped;
        self.segments += o.segments;
        self.empty_segments += o.empty_segments;
    }
}

/// What a ray does after a cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// Continues in the cell at these grid coordinates.
    Next(UVec3),
    /// Finished: left the volume or terminated early.
    Done,
}

/// The cell holding sample `k`.
#[inline]
pub fn cell_at(setup: &RaySetup, k: u32, dt: f32, grid: &CellGrid) -> UVec3 {
    grid.cell_of_voxel(setup.voxel(k, dt))
}

/// The first sample index after `k` that is not in cell `c` (or `k_end`);
/// sample `k` must be in `c`.
pub fn segment_end(setup: &RaySetup, k: u32, c: UVec3, dt: f32, grid: &CellGrid) -> u32 {
    let s = grid.cell_size() as f32;
    let counts = grid.counts();
    let mut t_exit = f32::INFINITY;
    for a in 0..3 {
        let d = setup.dir[a];
        if d > 0.0 && c[a] + 1 < counts[a] {
            t_exit = t_exit.min(((c[a] + 1) as f32 * s - setup.origin[a]) / d);
        } else if d < 0.0 && c[a] > 0 {
            t_exit = t_exit.min((c[a] as f32 * s - setup.origin[a]) / d);
        }
    }
    let mut end = if t_exit.is_finite() {
        let est = (t_exit / dt).ceil();
        if est >= setup.k_end as f32 {
            setup.k_end
        } else {
            (est as u32).max(k + 1)
        }
    } else {
        setup.k_end
    };
    // Exact fix-up with the membership predicate (membership is a
    // contiguous run, see the module docs).
    let inside = |k: u32| cell_at(setup, k, dt, grid) == c;
    while end > k + 1 && !inside(end - 1) {
        end -= 1;
    }
    while end < setup.k_end && inside(end) {
        end += 1;
    }
    end
}

/// Advances `ray` through cell `c`. `cell` is `None` when the cell is empty
/// for the transfer function; its samples are then skipped unread.
#[inline]
pub fn march(
    ray: &mut RayState,
    setup: &RaySetup,
    c: UVec3,
    cell: Option<&PreparedCell>,
    grid: &CellGrid,
    params: &KernelParams<'_>,
    stats: &mut MarchStats,
) -> Step {
    let dt = params.dt;
    let end = segment_end(setup, ray.k, c, dt, grid);
    match cell {
        None => {
            stats.empty_segments += 1;
            stats.samples_skipped += u64::from(end - ray.k);
            ray.k = end;
        }
        Some(cell) => {
            stats.segments += 1;
            let start = ray.k;
            let terminated_at = match params.shade {
                None => composite(ray, setup, cell, params, end),
                Some(ref shade) => composite_shaded(ray, setup, cell, params, shade, end),
            };
            let stop = terminated_at.unwrap_or(end);
            stats.samples += u64::from(stop - start);
        }
    }
    if ray.terminated || ray.k >= setup.k_end {
        Step::Done
    } else {
        Step::Next(cell_at(setup, ray.k, dt, grid))
    }
}

/// Composites samples `[ray.k, end)` without shading; returns the index one
/// past the terminating sample if the ray terminated.
#[inline(always)]
fn composite(
    ray: &mut RayState,
    setup: &RaySetup,
    cell: &PreparedCell,
    params: &KernelParams<'_>,
    end: u32,
) -> Option<u32> {
    let (mut rgb, mut alpha) = (ray.rgb, ray.alpha);
    let mut k = ray.k;
    let mut result = None;
    while k < end {
        let pos = setup.position(k, params.dt);
        k += 1;
        let v = cell.sample(pos, params.interp).x;
        let e = params.lut.lookup(v);
        if e[3] <= 0.0 {
            continue;
        }
        let w = (1.0 - alpha) * e[3];
        rgb += Vec3::new(e[0], e[1], e[2]) * w;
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
    result
}

/// As [`composite`], with Phong shading.
#[inline(always)]
fn composite_shaded(
    ray: &mut RayState,
    setup: &RaySetup,
    cell: &PreparedCell,
    params: &KernelParams<'_>,
    shade: &FrameShading,
    end: u32,
) -> Option<u32> {
    let (mut rgb, mut alpha) = (ray.rgb, ray.alpha);
    let mut k = ray.k;
    let mut result = None;
    while k < end {
        let pos = setup.position(k, params.dt);
        k += 1;
        let r = cell.sample(pos, params.interp);
        let e = params.lut.lookup(r.x);
        if e[3] <= 0.0 {
            continue;
        }
        let c = shade.shade(Vec3::new(e[0], e[1], e[2]), Vec3::new(r.y, r.z, r.w));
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
    result
}
