//! Quantised normals and the per-frame shading table of [`Quality::Quantised`]
//! (as VolPack shades): each voxel's gradient is reduced to one of
//! `NORMAL_BINS²` directions once per cell, and a sample is shaded by
//! looking up the Phong factors of its nearest voxel's direction, computed
//! once per frame, instead of interpolating a gradient and evaluating the
//! lights per sample.
//!
//! Invariants:
//! - a sample's shaded colour depends only on its base colour, its gradient
//!   and the frame's [`FrameShading`]: the table is a pure function of the
//!   `FrameShading` (built with the same arithmetic wherever it is built),
//!   so which thread builds it, when, and how often (the caches below) never
//!   changes a bit;
//! - a normal is quantised from a voxel-space gradient alone
//!   ([`normal_index`], at cell preparation), so prepared cells do not
//!   depend on the frame; the frame's table turns each direction into world
//!   space (voxel spacing) and shades it;
//! - lighting is two-sided, so `n` and `-n` share an entry: directions are
//!   folded onto the `z >= 0` hemisphere and mapped to a square by the
//!   hemi-octahedral map (`u = x / |g|₁`, `v = y / |g|₁`, bins over `u + v`
//!   and `u - v`); a zero gradient shades as ambient only, as in `exact`.
//!
//! [`Quality::Quantised`]: crate::render::Quality::Quantised

use std::cell::RefCell;
use std::sync::{Arc, Mutex, PoisonError};

use glam::Vec3;

use crate::render::shading::FrameShading;

/// Bins per side of the direction square (`NORMAL_BINS²` directions,
/// about 2.8° apart).
pub const NORMAL_BINS: usize = 64;

/// The normal index of a zero gradient (shaded as ambient only), after
/// the `NORMAL_BINS²` directions.
pub const ZERO_NORMAL: u16 = (NORMAL_BINS * NORMAL_BINS) as u16;

/// Entries of a table: every direction and the zero gradient.
const ENTRIES: usize = NORMAL_BINS * NORMAL_BINS + 1;

/// Half of [`NORMAL_BINS`], as the scale from `[-1, 1]` to bins.
const HALF_BINS: f32 = (NORMAL_BINS / 2) as f32;

/// Tables each thread keeps (the frames it is rendering at once).
const THREAD_TABLES: usize = 4;

/// Tables the process keeps for all threads.
const SHARED_TABLES: usize = 64;

/// The quantised direction of voxel-space gradient `g`: [`ZERO_NORMAL`]
/// when `g` is zero (or not finite), else its bin: `g` folded onto
/// `z >= 0`, projected onto the octahedron (`u = x / |g|₁`,
/// `v = y / |g|₁`) and binned over `u + v` and `u - v`.
pub fn normal_index(g: Vec3) -> u16 {
    let l1 = g.x.abs() + g.y.abs() + g.z.abs();
    if !(l1 > 0.0 && l1.is_finite()) {
        return ZERO_NORMAL;
    }
    let r = 1.0f32.copysign(g.z) / l1;
    let (u, v) = (g.x * r, g.y * r);
    // `u ± v` lies in [-1, 1] up to rounding; the casts saturate below 0
    // and the `min` caps the top.
    let bin = |x: f32| (((x + 1.0) * HALF_BINS) as usize).min(NORMAL_BINS - 1);
    (bin(u - v) * NORMAL_BINS + bin(u + v)) as u16
}

/// The Phong factors of every quantised direction for one frame.
#[derive(Debug)]
pub struct ShadeTable {
    /// The frame's shading the table was built for.
    key: FrameShading,
    /// Per normal index: `ambient + diffuse · Σ|n·l|` and
    /// `specular · Σ|n·h|^shininess` for the world normal `n` of the bin's
    /// centre direction (`ambient` and 0 for [`ZERO_NORMAL`]).
    entries: Box<[[f32; 2]; ENTRIES]>,
}

impl ShadeTable {
    /// The table of `shade`. A bin's direction is a voxel-space direction
    /// (normals are quantised from voxel-space gradients, before the voxel
    /// spacing is known); its world normal is the direction scaled by the
    /// reciprocal spacing, normalised.
    pub fn new(shade: &FrameShading) -> ShadeTable {
        let (ambient, diffuse, specular) = shade.coefficients();
        let inv_spacing = shade.inv_spacing();
        let mut entries = vec![[ambient, 0.0]; ENTRIES];
        for b in 0..NORMAL_BINS {
            let t = (b as f32 + 0.5) / HALF_BINS - 1.0;
            for a in 0..NORMAL_BINS {
                let s = (a as f32 + 0.5) / HALF_BINS - 1.0;
                // Back from the square: `s = u + v`, `t = u - v`, and
                // `|u| + |v| = max(|s|, |t|) < 1`.
                let (u, v) = ((s + t) * 0.5, (s - t) * 0.5);
                let n = (Vec3::new(u, v, 1.0 - u.abs() - v.abs()) * inv_spacing).normalize();
                let (diff, spec) = shade.light_sums(n);
                entries[b * NORMAL_BINS + a] = [ambient + diffuse * diff, specular * spec];
            }
        }
        ShadeTable {
            key: *shade,
            entries: entries
                .into_boxed_slice()
                .try_into()
                .expect("invariant: the table has ENTRIES entries"),
        }
    }

    /// Shaded colour of base colour `rgb` with voxel-space gradient `g`.
    #[inline(always)]
    pub fn shade(&self, rgb: Vec3, g: Vec3) -> Vec3 {
        self.shade_normal(rgb, normal_index(g))
    }

    /// Shaded colour of base colour `rgb` with quantised normal `normal`.
    #[inline(always)]
    pub fn shade_normal(&self, rgb: Vec3, normal: u16) -> Vec3 {
        let [d, s] = self.entries[usize::from(normal).min(ENTRIES - 1)];
        rgb * d + Vec3::splat(s)
    }
}

thread_local! {
    /// This thread's most recently used tables, most recent first.
    static THREAD: RefCell<Vec<Arc<ShadeTable>>> = const { RefCell::new(Vec::new()) };
}

/// The tables of recent frames, for every thread (oldest first), so a frame's
/// table is built once per process, not once per thread.
static SHARED: Mutex<Vec<Arc<ShadeTable>>> = Mutex::new(Vec::new());

/// Calls `f` with the table of `shade`, from this thread's cache, else the
/// process's, else built (and kept in both).
#[inline]
pub fn with_table<R>(shade: &FrameShading, f: impl FnOnce(&ShadeTable) -> R) -> R {
    THREAD.with(|cell| {
        let mut tables = cell.borrow_mut();
        match tables.iter().position(|t| t.key == *shade) {
            Some(0) => {}
            Some(i) => tables[..=i].rotate_right(1),
            None => {
                tables.insert(0, shared_table(shade));
                tables.truncate(THREAD_TABLES);
            }
        }
        f(&tables[0])
    })
}

/// The process's table of `shade`, built if it has none.
#[inline(never)]
fn shared_table(shade: &FrameShading) -> Arc<ShadeTable> {
    let mut shared = SHARED.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(t) = shared.iter().find(|t| t.key == *shade) {
        return Arc::clone(t);
    }
    let table = Arc::new(ShadeTable::new(shade));
    if shared.len() >= SHARED_TABLES {
        shared.remove(0);
    }
    shared.push(Arc::clone(&table));
    table
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Axis, FrameGeometry, Projection, ViewPath};
    use crate::render::shading::Shading;
    use glam::UVec3;

    fn frame_shading(deg: f32) -> FrameShading {
        let dims = UVec3::splat(16);
        let camera = ViewPath::orbit(Axis::Y, deg, 1.0, 1).cameras(
            dims,
            Vec3::ONE,
            Projection::Orthographic,
            1.0,
        )[0];
        let geometry = FrameGeometry::new(&camera, 8, 8, dims, Vec3::ONE, 1.0).unwrap();
        FrameShading::new(&Shading::default(), &geometry, Vec3::ONE)
    }

    /// The table's shading is close to the exact Phong shading for every
    /// direction, shares entries between `n` and `-n`, and shades zero
    /// gradients as ambient.
    #[test]
    fn i12_table_shading_is_close_to_phong() {
        let shade = frame_shading(30.0);
        let table = ShadeTable::new(&shade);
        let rgb = Vec3::new(0.3, 0.6, 0.9);
        let mut state = 12345u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        };
        let mut worst = 0.0f32;
        for _ in 0..20_000 {
            let g = Vec3::new(next(), next(), next()) * 40.0;
            if g.length() < 1e-3 {
                continue;
            }
            let a = table.shade(rgb, g);
            assert_eq!(a, table.shade(rgb, -g));
            assert!(normal_index(g) < ZERO_NORMAL);
            worst = worst.max((a - shade.shade(rgb, g)).abs().max_element());
        }
        // Shininess 16 over three lights: the worst bin-centre error.
        assert!(worst < 0.08, "worst channel error {worst}");
        assert_eq!(normal_index(Vec3::ZERO), ZERO_NORMAL);
        assert_eq!(normal_index(Vec3::splat(f32::NAN)), ZERO_NORMAL);
        assert_eq!(table.shade(rgb, Vec3::ZERO), rgb * 0.25);
        assert_eq!(table.shade(rgb, -Vec3::ZERO), rgb * 0.25);
    }

    /// The caches hand out the table of the frame asked for, whatever was
    /// asked before, with the bits of a freshly built table.
    #[test]
    fn i12_cached_tables_are_the_frames_tables() {
        let frames: Vec<FrameShading> = (0..7).map(|i| frame_shading(i as f32 * 13.0)).collect();
        let g = Vec3::new(0.3, -0.8, 0.5);
        let want: Vec<Vec3> = frames
            .iter()
            .map(|s| ShadeTable::new(s).shade(Vec3::ONE, g))
            .collect();
        for round in 0..3 {
            for (i, s) in frames.iter().enumerate().rev().skip(round) {
                let got = with_table(s, |t| t.shade(Vec3::ONE, g));
                assert_eq!(got, want[i], "frame {i}, round {round}");
            }
        }
    }
}
