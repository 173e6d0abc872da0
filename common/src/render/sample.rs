//! Volume sampling: nearest and trilinear values and central-difference
//! gradients, from a prepared cell or from a whole volume.
//!
//! Invariants:
//! - both paths split a position with [`split`] and interpolate with the same
//!   generic [`trilinear`], reading records built by the same formula, so a
//!   cell sample equals the whole-volume sample bit for bit wherever the
//!   position's voxel lies in the cell (the apron proptest checks it);
//! - a record is `(value, gx, gy, gz)`: the voxel value and its central
//!   difference `(v[+1] - v[-1]) / 2` on each axis under clamp-to-edge.

use std::ops::{Add, Mul, Sub};

use glam::{IVec3, UVec3, Vec3, Vec4};
use serde::{Deserialize, Serialize};

use crate::cell::{APRON, CellData, CellId};
use crate::volume::{ValueRange, Volume};

/// How values between voxel centres are found.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Interp {
    /// The voxel containing the sample (the seed's zeroth order).
    Nearest,
    /// Trilinear between the eight surrounding voxel centres.
    #[default]
    Trilinear,
}

/// Splits a voxel-space position into the lower trilinear corner and the
/// fractional offsets (voxel centres sit at `i + 0.5`).
#[inline(always)]
pub fn split(pos: Vec3) -> (IVec3, Vec3) {
    let q = pos - Vec3::splat(0.5);
    let fl = q.floor();
    (fl.as_ivec3(), q - fl)
}

/// `a + (b - a) * t`, the one lerp every sampler uses.
#[inline(always)]
pub fn lerp<T>(a: T, b: T, t: f32) -> T
where
    T: Copy + Add<Output = T> + Sub<Output = T> + Mul<f32, Output = T>,
{
    a + (b - a) * t
}

/// Trilinear interpolation of records fetched by `at(dx, dy, dz)` (corner
/// offsets 0 or 1), x first, then y, then z.
#[inline(always)]
pub fn trilinear<T, F>(at: F, f: Vec3) -> T
where
    T: Copy + Add<Output = T> + Sub<Output = T> + Mul<f32, Output = T>,
    F: Fn(usize, usize, usize) -> T,
{
    let c00 = lerp(at(0, 0, 0), at(1, 0, 0), f.x);
    let c10 = lerp(at(0, 1, 0), at(1, 1, 0), f.x);
    let c01 = lerp(at(0, 0, 1), at(1, 0, 1), f.x);
    let c11 = lerp(at(0, 1, 1), at(1, 1, 1), f.x);
    let c0 = lerp(c00, c10, f.y);
    let c1 = lerp(c01, c11, f.y);
    lerp(c0, c1, f.z)
}

/// The record of one voxel from its value and its six neighbours.
#[inline(always)]
pub fn record(v: f32, xm: f32, xp: f32, ym: f32, yp: f32, zm: f32, zp: f32) -> Vec4 {
    Vec4::new(v, (xp - xm) * 0.5, (yp - ym) * 0.5, (zp - zm) * 0.5)
}

/// A cell ready for sampling: f32 values (and gradients when shading) over
/// its footprint `[base - 1, base + S]`.
#[derive(Clone, Debug)]
pub struct PreparedCell {
    /// Which cell.
    pub id: CellId,
    /// Grid coordinates.
    pub coords: UVec3,
    /// Voxel coordinate of the footprint's first voxel (`base - 1`).
    pub origin: IVec3,
    /// Footprint edge (`S + 2`).
    pub side: u32,
    /// Footprint value range.
    pub range: ValueRange,
    /// Values or records, `side^3`, x fastest.
    pub data: PreparedData,
}

/// The sample data of a prepared cell.
#[derive(Clone, Debug)]
pub enum PreparedData {
    /// Values only (no shading).
    Values(Vec<f32>),
    /// `(value, gradient)` records (shading).
    Records(Vec<Vec4>),
}

impl PreparedCell {
    /// Prepares a cell; `gradients` adds central differences for shading.
    pub fn new(cell: &CellData, gradients: bool) -> PreparedCell {
        let side = cell.cell_size + 2;
        let n = (side * side * side) as usize;
        // Footprint voxel (x, y, z) is block voxel (x + 1, y + 1, z + 1).
        let off = APRON - 1;
        let data = if gradients {
            let mut recs = Vec::with_capacity(n);
            for z in 0..side {
                for y in 0..side {
                    for x in 0..side {
                        let (bx, by, bz) = (x + off, y + off, z + off);
                        let at = |x, y, z| cell.local_f32(x, y, z);
                        recs.push(record(
                            at(bx, by, bz),
                            at(bx - 1, by, bz),
                            at(bx + 1, by, bz),
                            at(bx, by - 1, bz),
                            at(bx, by + 1, bz),
                            at(bx, by, bz - 1),
                            at(bx, by, bz + 1),
                        ));
                    }
                }
            }
            PreparedData::Records(recs)
        } else {
            let mut vals = Vec::with_capacity(n);
            for z in 0..side {
                for y in 0..side {
                    for x in 0..side {
                        vals.push(cell.local_f32(x + off, y + off, z + off));
                    }
                }
            }
            PreparedData::Values(vals)
        };
        PreparedCell {
            id: cell.id,
            coords: cell.coords,
            origin: cell.origin() + IVec3::splat(off as i32),
            side,
            range: cell.range,
            data,
        }
    }

    /// Bytes held.
    pub fn size_bytes(&self) -> usize {
        std::mem::size_of::<PreparedCell>()
            + match &self.data {
                PreparedData::Values(v) => v.len() * 4,
                PreparedData::Records(r) => r.len() * 16,
            }
    }

    /// Footprint-local linear index of voxel `v`, clamped so the trilinear
    /// corner `v + 1` stays inside.
    #[inline(always)]
    pub fn local_index(&self, v: IVec3) -> usize {
        let l = (v - self.origin).clamp(IVec3::ZERO, IVec3::splat(self.side as i32 - 2));
        let s = self.side as usize;
        (l.z as usize * s + l.y as usize) * s + l.x as usize
    }

    /// The interpolated record (or value in `.x`) at voxel-space `pos`.
    #[inline(always)]
    pub fn sample(&self, pos: Vec3, interp: Interp) -> Vec4 {
        let s = self.side as usize;
        match interp {
            Interp::Nearest => {
                let v = pos.floor().as_ivec3();
                let l = (v - self.origin).clamp(IVec3::ZERO, IVec3::splat(self.side as i32 - 1));
                let idx = (l.z as usize * s + l.y as usize) * s + l.x as usize;
                match &self.data {
                    PreparedData::Values(vals) => Vec4::new(vals[idx], 0.0, 0.0, 0.0),
                    PreparedData::Records(recs) => recs[idx],
                }
            }
            Interp::Trilinear => {
                let (i, f) = split(pos);
                let base = self.local_index(i);
                match &self.data {
                    PreparedData::Values(vals) => {
                        let corner = &vals[base..base + s * s + s + 2];
                        let v = trilinear(|dx, dy, dz| corner[dz * s * s + dy * s + dx], f);
                        Vec4::new(v, 0.0, 0.0, 0.0)
                    }
                    PreparedData::Records(recs) => {
                        let corner = &recs[base..base + s * s + s + 2];
                        trilinear(|dx, dy, dz| corner[dz * s * s + dy * s + dx], f)
                    }
                }
            }
        }
    }
}

/// Whole-volume sampling with the same arithmetic as [`PreparedCell::sample`]:
/// the definition that cells must reproduce.
pub fn sample_volume(volume: &Volume, pos: Vec3, interp: Interp, gradients: bool) -> Vec4 {
    let at = |v: IVec3| -> Vec4 {
        let get =
            |x: i32, y: i32, z: i32| volume.value_clamped(i64::from(x), i64::from(y), i64::from(z));
        if gradients {
            record(
                get(v.x, v.y, v.z),
                get(v.x - 1, v.y, v.z),
                get(v.x + 1, v.y, v.z),
                get(v.x, v.y - 1, v.z),
                get(v.x, v.y + 1, v.z),
                get(v.x, v.y, v.z - 1),
                get(v.x, v.y, v.z + 1),
            )
        } else {
            Vec4::new(get(v.x, v.y, v.z), 0.0, 0.0, 0.0)
        }
    };
    match interp {
        Interp::Nearest => at(pos.floor().as_ivec3()),
        Interp::Trilinear => {
            let (i, f) = split(pos);
            if gradients {
                trilinear(
                    |dx, dy, dz| at(i + IVec3::new(dx as i32, dy as i32, dz as i32)),
                    f,
                )
            } else {
                let v = trilinear(
                    |dx, dy, dz| at(i + IVec3::new(dx as i32, dy as i32, dz as i32)).x,
                    f,
                );
                Vec4::new(v, 0.0, 0.0, 0.0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cell::{CellGrid, cut_cell};
    use crate::volume::{VoxelData, voxel_count};
    use proptest::prelude::*;

    fn random_volume(dims: UVec3, kind: u8, seed: u64) -> Volume {
        let n = voxel_count(dims);
        let mut state = seed | 1;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let data = match kind % 3 {
            0 => VoxelData::U8((0..n).map(|_| next() as u8).collect()),
            1 => VoxelData::U16((0..n).map(|_| next() as u16).collect()),
            _ => VoxelData::F32(
                (0..n)
                    .map(|_| (next() % 100_000) as f32 * 0.013 - 300.0)
                    .collect(),
            ),
        };
        Volume::new(dims, Vec3::ONE, data).unwrap()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(96))]
        /// Every sample position inside every cell (and a little outside the
        /// box, as rounding allows) samples identically from the cell.
        #[test]
        fn cell_sampling_equals_volume_sampling(
            dx in 1u32..19, dy in 1u32..19, dz in 1u32..19,
            cell_size in 1u32..11,
            kind in 0u8..3,
            seed in any::<u64>(),
            offsets in proptest::collection::vec((0.0f32..1.0, 0.0f32..1.0, 0.0f32..1.0), 24),
        ) {
            let dims = UVec3::new(dx, dy, dz);
            let vol = random_volume(dims, kind, seed);
            let grid = CellGrid::new(dims, cell_size).unwrap();
            for id in grid.ids() {
                let raw = cut_cell(&vol, &grid, id);
                let coords = grid.coords(id);
                let lo = grid.base(coords).as_vec3();
                let hi = (lo + Vec3::splat(cell_size as f32)).min(dims.as_vec3());
                for gradients in [false, true] {
                    let cell = PreparedCell::new(&raw, gradients);
                    for &(ox, oy, oz) in &offsets {
                        let mut pos = lo + (hi - lo) * Vec3::new(ox, oy, oz);
                        // Exercise the exact faces and corners too.
                        if ox < 0.1 { pos.x = lo.x; }
                        if oy < 0.1 { pos.y = lo.y; }
                        if oz > 0.9 { pos.z = hi.z.min(dims.z as f32) - 1e-3; }
                        for interp in [Interp::Nearest, Interp::Trilinear] {
                            let a = cell.sample(pos, interp);
                            let b = sample_volume(&vol, pos, interp, gradients);
                            let bits = |v: Vec4| v.to_array().map(f32::to_bits);
                            prop_assert_eq!(bits(a), bits(b), "cell {:?} pos {} {:?}", coords, pos, interp);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn trilinear_reproduces_linear_fields() {
        let dims = UVec3::new(6, 5, 4);
        let n = voxel_count(dims);
        let data: Vec<f32> = (0..n)
            .map(|i| {
                let (x, y, z) = (i % 6, (i / 6) % 5, i / 30);
                (2 * x + 3 * y + 5 * z) as f32
            })
            .collect();
        let vol = Volume::new(dims, Vec3::ONE, VoxelData::F32(data)).unwrap();
        let s = sample_volume(&vol, Vec3::new(2.25, 2.5, 1.75), Interp::Trilinear, true);
        // Centre (i + 0.5): value at (1.75, 2.0, 1.25) of 2x + 3y + 5z.
        assert!((s.x - (3.5 + 6.0 + 6.25)).abs() < 1e-5, "{s}");
        assert!((s.y - 2.0).abs() < 1e-6 && (s.z - 3.0).abs() < 1e-6 && (s.w - 5.0).abs() < 1e-6);
    }
}
