//! The reference renderer: what "correct" means for accuracy figures.
//!
//! f64 throughout, a fine step (default 1/8 voxel), trilinear values and
//! gradients, the transfer function evaluated exactly (no lookup table),
//! opacity corrected exactly per sample, and no early termination.
//!
//! Invariants:
//! - it skips a cell only when the exact transfer function is zero over the
//!   cell's whole footprint range, so skipping changes nothing;
//! - it shares rays (origin, direction) with the fast renderer, so the error
//!   figures measure sampling, interpolation and arithmetic, not geometry.

use std::sync::Arc;

use glam::{DVec3, DVec4, IVec3};

use crate::camera::{Camera, FrameGeometry};
use crate::image::Image;
use crate::render::cache::CellCache;
use crate::render::sample::PreparedCell;
use crate::render::{RenderError, RenderSettings};
use crate::source::CellSource;
use crate::tf::TransferFunction;
use rayon::prelude::*;

/// Default reference step in voxels.
pub const REFERENCE_STEP: f64 = 0.125;

/// Highest opacity of `tf` anywhere in `[lo, hi]`.
pub fn max_opacity_in(tf: &TransferFunction, lo: f64, hi: f64) -> f64 {
    let mut m = tf.opacity_at(lo).max(tf.opacity_at(hi));
    for p in &tf.opacity {
        let x = f64::from(p[0]);
        if x >= lo && x <= hi {
            m = m.max(f64::from(p[1]));
        }
    }
    m
}

/// Renders the reference image of one frame.
pub fn render_reference(
    source: &dyn CellSource,
    tf: &TransferFunction,
    settings: &RenderSettings,
    camera: &Camera,
    width: u32,
    height: u32,
    step_voxels: f64,
) -> Result<Image, RenderError> {
    tf.validate()?;
    settings.validate()?;
    let grid = source.grid();
    let spacing = source.spacing();
    // The fast renderer's geometry gives the rays; the step is ours.
    let geometry = FrameGeometry::new(camera, width, height, grid.dims(), spacing, 1.0)?;
    let dt = step_voxels * f64::from(spacing.min_element());
    let empty: Vec<bool> = grid
        .ids()
        .map(|id| {
            let r = source.cell_range(id);
            max_opacity_in(tf, f64::from(r.min), f64::from(r.max)) == 0.0
        })
        .collect();
    let cache = CellCache::new(512 << 20, None);
    let shade = settings.shading.clone();
    let lights: Vec<(DVec3, DVec3)> = match &settings.shading {
        None => Vec::new(),
        Some(s) => {
            let to_viewer = -geometry.view_dir.as_dvec3();
            s.lights
                .iter()
                .map(|l| {
                    let w = (geometry.right.as_dvec3() * f64::from(l[0])
                        + geometry.up.as_dvec3() * f64::from(l[1])
                        + to_viewer * f64::from(l[2]))
                    .normalize_or_zero();
                    (w, (w + to_viewer).normalize_or_zero())
                })
                .collect()
        }
    };
    let inv_spacing = spacing.as_dvec3().recip();
    let background = glam::Vec3::from(settings.background).as_dvec3();
    let rows: Vec<Vec<[f32; 4]>> = (0..height)
        .into_par_iter()
        .map(|y| {
            let mut last: Option<Arc<PreparedCell>> = None;
            (0..width)
                .map(|x| {
                    let Some(ray) = geometry.ray(x, y) else {
                        return Ok([
                            background.x as f32,
                            background.y as f32,
                            background.z as f32,
                            0.0,
                        ]);
                    };
                    let o = ray.origin.as_dvec3();
                    let d = ray.dir.as_dvec3();
                    let Some((t0, t1)) = interval(o, d, grid.dims().as_dvec3()) else {
                        return Ok([
                            background.x as f32,
                            background.y as f32,
                            background.z as f32,
                            0.0,
                        ]);
                    };
                    let mut rgb = DVec3::ZERO;
                    let mut alpha = 0.0f64;
                    let k0 = (t0.max(0.0) / dt).ceil() as u64;
                    let k1 = (t1 / dt).floor() as u64;
                    for k in k0..=k1 {
                        let p = o + d * (k as f64 * dt);
                        let voxel = p.floor().as_ivec3();
                        let c = grid.cell_of_voxel(voxel);
                        let id = grid.id(c);
                        if empty[id.0 as usize] {
                            continue;
                        }
                        let cell = match &last {
                            Some(cell) if cell.coords == c => Arc::clone(cell),
                            _ => {
                                let cell = cache.get(source, id)?;
                                last = Some(Arc::clone(&cell));
                                cell
                            }
                        };
                        let r = sample_f64(&cell, p);
                        let a = tf.opacity_at(r.x).clamp(0.0, 1.0);
                        if a == 0.0 {
                            continue;
                        }
                        let a = 1.0 - (1.0 - a).powf(step_voxels);
                        let base = DVec3::from(tf.color_at(r.x));
                        let colour = match &shade {
                            None => base,
                            Some(s) => {
                                let g = DVec3::new(r.y, r.z, r.w) * inv_spacing;
                                let len = g.length();
                                if len < 1e-6 {
                                    base * f64::from(s.ambient)
                                } else {
                                    let n = g / len;
                                    let (mut diff, mut spec) = (0.0, 0.0);
                                    for (l, h) in &lights {
                                        diff += n.dot(*l).abs();
                                        spec += n.dot(*h).abs().powi(s.shininess);
                                    }
                                    base * (f64::from(s.ambient) + f64::from(s.diffuse) * diff)
                                        + DVec3::splat(f64::from(s.specular) * spec)
                                }
                            }
                        };
                        let w = (1.0 - alpha) * a;
                        rgb += colour * w;
                        alpha += w;
                    }
                    let c = rgb + background * (1.0 - alpha);
                    Ok([c.x as f32, c.y as f32, c.z as f32, alpha as f32])
                })
                .collect::<Result<Vec<_>, RenderError>>()
        })
        .collect::<Result<_, RenderError>>()?;
    Ok(Image {
        width,
        height,
        pixels: rows.into_iter().flatten().collect(),
    })
}

/// Parameter interval of the ray inside `[0, size]`.
fn interval(o: DVec3, d: DVec3, size: DVec3) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    for a in 0..3 {
        if d[a] == 0.0 {
            if o[a] < 0.0 || o[a] > size[a] {
                return None;
            }
        } else {
            let (mut ta, mut tb) = (-o[a] / d[a], (size[a] - o[a]) / d[a]);
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
            }
            t0 = t0.max(ta);
            t1 = t1.min(tb);
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

/// Trilinear value and central-difference gradient in f64.
fn sample_f64(cell: &PreparedCell, p: DVec3) -> DVec4 {
    let q = p - DVec3::splat(0.5);
    let fl = q.floor();
    let f = q - fl;
    let i = fl.as_ivec3();
    let v = |x: i32, y: i32, z: i32| f64::from(cell.voxel(IVec3::new(x, y, z)));
    let at = |dx: i32, dy: i32, dz: i32| -> DVec4 {
        let (x, y, z) = (i.x + dx, i.y + dy, i.z + dz);
        DVec4::new(
            v(x, y, z),
            (v(x + 1, y, z) - v(x - 1, y, z)) * 0.5,
            (v(x, y + 1, z) - v(x, y - 1, z)) * 0.5,
            (v(x, y, z + 1) - v(x, y, z - 1)) * 0.5,
        )
    };
    let l = |a: DVec4, b: DVec4, t: f64| a + (b - a) * t;
    let c00 = l(at(0, 0, 0), at(1, 0, 0), f.x);
    let c10 = l(at(0, 1, 0), at(1, 1, 0), f.x);
    let c01 = l(at(0, 0, 1), at(1, 0, 1), f.x);
    let c11 = l(at(0, 1, 1), at(1, 1, 1), f.x);
    l(l(c00, c10, f.y), l(c01, c11, f.y), f.z)
}
