//! Volume sampling: nearest and trilinear values and central-difference
//! gradients, from a prepared cell or from a whole volume.
//!
//! Invariants:
//! - both paths split a position with [`split`] and interpolate with the same
//!   generic [`trilinear`], reading records built by the same formula, so a
//!   cell sample equals the whole-volume sample bit for bit wherever the
//!   position's voxel lies in the cell (the apron proptest checks it);
//! - a record is `(value, gx, gy, gz)`: the voxel value and its central
//!   difference `(v[+1] - v[-1]) / 2` on each axis under clamp-to-edge;
//!   channels are interpolated independently, so computing the value alone
//!   or the gradient alone gives the same bits as the whole record;
//! - a prepared cell marks a trilinear corner transparent only when its 2³
//!   footprint maps to zero opacity, and flat only when every value within
//!   one voxel of that footprint is equal (its gradients are then ±0), so
//!   using either mark never changes a pixel.

use std::ops::{Add, Mul, Sub};

use glam::{IVec3, UVec3, Vec3, Vec3A, Vec4};
use serde::{Deserialize, Serialize};
use wide::i16x8;

use crate::cell::{APRON, CellData, CellId};
use crate::render::Quality;
use crate::render::normals::{ZERO_NORMAL, normal_index};
use crate::tf::Lut;
use crate::volume::{ValueRange, Volume, VoxelData};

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

// The voxel-space floors live with the ray set-up in `camera` (which must
// not import `render`: that made a cycle through `render::normals`).
pub use crate::camera::{floor_i32, floor_ivec3};

/// Splits a voxel-space position into the lower trilinear corner and the
/// fractional offsets (voxel centres sit at `i + 0.5`).
#[inline(always)]
pub fn split(pos: Vec3) -> (IVec3, Vec3) {
    let q = pos - Vec3::splat(0.5);
    let fl = floor_ivec3(q);
    (fl, q - fl.as_vec3())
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

/// A cell ready for sampling: f32 values over its whole stored block (apron
/// included) and, when a lookup table was given, a byte per trilinear corner
/// that is set unless every sample with that lower corner is transparent (its
/// 2³ footprint maps to zero opacity).
///
/// Gradients are central differences computed on the fly, only for samples
/// that are not transparent, from the same values with the same arithmetic
/// as [`sample_volume`], so they match it bit for bit.
#[derive(Clone, Debug)]
pub struct PreparedCell {
    /// Which cell.
    pub id: CellId,
    /// Grid coordinates.
    pub coords: UVec3,
    /// Voxel coordinate of the block's first voxel (`base - APRON`).
    pub origin: IVec3,
    /// Voxel coordinate of the core's first voxel.
    pub base: IVec3,
    /// Block edge (`S + 2 APRON`).
    pub side: u32,
    /// Footprint value range.
    pub range: ValueRange,
    values: Vec<f32>,
    /// One byte per block voxel: 1 unless every sample whose (clamped)
    /// lower trilinear corner is that voxel is transparent. Only corners in
    /// `1..=side-3` are ever looked up (see [`corner_occupancy`]).
    occupancy: Vec<u8>,
    /// For [`Quality::Preclassified`] and [`Quality::Quantised`] (empty
    /// otherwise): per block voxel
    /// its classification (`Lut::lookup` of its value: colour and
    /// corrected opacity) and its central-difference gradient
    /// `(gx, gy, gz, 0)` (0 on the block's outer layer, which no corner
    /// reads), interleaved so a corner's x neighbour is in the same line.
    records: Vec<[Vec4; 2]>,
    /// For [`Quality::Quantised`] (empty otherwise): per block voxel the
    /// quantised direction of its central-difference gradient
    /// ([`normal_index`]; [`ZERO_NORMAL`] on the block's outer layer, which
    /// no sample's nearest voxel is).
    normals: Vec<u16>,
}

impl PreparedCell {
    /// Prepares a cell. With a lookup table, corners whose footprint maps to
    /// zero opacity are marked so their samples are skipped unread.
    pub fn new(cell: &CellData, lut: Option<&Lut>) -> PreparedCell {
        let side = cell.side();
        let n = (side * side * side) as usize;
        let values = cell.voxels.to_f32_vec();
        let occupancy = match lut {
            None => vec![OCCUPIED; n],
            Some(lut) => {
                let mut occupancy = corner_occupancy(&values, &cell.voxels, side as usize, lut);
                add_leap_radii(&mut occupancy, side as usize);
                occupancy
            }
        };
        let records = match lut {
            Some(lut) if lut.quality() != Quality::Exact => {
                classified_records(&values, side as usize, lut)
            }
            _ => Vec::new(),
        };
        let normals = match lut {
            Some(lut) if lut.quality() == Quality::Quantised => {
                voxel_normals(&values, side as usize)
            }
            _ => Vec::new(),
        };
        let origin = cell.origin();
        PreparedCell {
            id: cell.id,
            coords: cell.coords,
            origin,
            base: origin + IVec3::splat(APRON as i32),
            side,
            range: cell.range,
            values,
            occupancy,
            records,
            normals,
        }
    }

    /// Bytes held.
    pub fn size_bytes(&self) -> usize {
        std::mem::size_of::<PreparedCell>()
            + self.values.len() * 4
            + self.occupancy.len()
            + self.records.len() * std::mem::size_of::<[Vec4; 2]>()
            + self.normals.len() * 2
    }

    /// Whether the cell holds what `quality` samples beyond the values:
    /// the preclassified records ([`Quality::Preclassified`]), and the
    /// quantised normals ([`Quality::Quantised`]).
    pub fn has_records(&self, quality: Quality) -> bool {
        match quality {
            Quality::Exact => true,
            Quality::Preclassified => !self.records.is_empty(),
            Quality::Quantised => !self.records.is_empty() && !self.normals.is_empty(),
        }
    }

    /// This cell with the records for `lut` (the same records
    /// [`PreparedCell::new`] stores for its quality setting).
    pub fn with_records(&self, lut: &Lut) -> PreparedCell {
        let s = self.side as usize;
        PreparedCell {
            records: classified_records(&self.values, s, lut),
            normals: match lut.quality() {
                Quality::Quantised => voxel_normals(&self.values, s),
                _ => Vec::new(),
            },
            ..self.clone()
        }
    }

    /// The quantised normal of the voxel nearest a sample with lower corner
    /// at block index `base` and fractions `f`: the corner's neighbour at
    /// offset 1 on each axis whose fraction is at least 0.5.
    #[inline(always)]
    pub(crate) fn nearest_normal_at(&self, base: usize, f: Vec3) -> u16 {
        let s = self.side as usize;
        let i = base
            + usize::from(f.x >= 0.5)
            + usize::from(f.y >= 0.5) * s
            + usize::from(f.z >= 0.5) * s * s;
        self.normals[i]
    }

    /// Trilinear interpolation of the stored classifications (colour and
    /// corrected opacity) from the corner with block index `base`.
    #[inline(always)]
    pub(crate) fn classified_at(&self, base: usize, f: Vec3) -> Vec4 {
        let s = self.side as usize;
        let c = &self.records[base..base + s * s + s + 2];
        trilinear(|dx, dy, dz| c[dz * s * s + dy * s + dx][0], f)
    }

    /// Trilinear interpolation of the stored gradients from the corner with
    /// block index `base`: the bits of
    /// [`PreparedCell::trilinear_gradient_at`] (the same differences and
    /// the same lerps, lane by lane).
    #[inline(always)]
    pub(crate) fn stored_gradient_at(&self, base: usize, f: Vec3) -> Vec3 {
        let s = self.side as usize;
        let c = &self.records[base..base + s * s + s + 2];
        trilinear(|dx, dy, dz| c[dz * s * s + dy * s + dx][1], f).truncate()
    }

    /// The block-local lower trilinear corner and the fractions at `pos`,
    /// clamped so every neighbour a gradient needs is inside the block.
    #[inline(always)]
    pub fn corner(&self, pos: Vec3) -> (IVec3, Vec3) {
        let (i, f) = split(pos);
        let l = (i - self.origin).clamp(IVec3::ONE, IVec3::splat(self.side as i32 - 3));
        (l, f)
    }

    /// False when a sample with block-local lower corner `l` is certainly
    /// transparent (its 2³ footprint maps to zero opacity).
    #[inline(always)]
    pub fn occupied(&self, l: IVec3) -> bool {
        self.occupied_at(self.index(l))
    }

    /// [`PreparedCell::occupied`] for the corner with block index `i`.
    #[inline(always)]
    pub(crate) fn occupied_at(&self, i: usize) -> bool {
        self.occupancy_at(i) & OCCUPIED != 0
    }

    /// The occupancy byte ([`OCCUPIED`], [`FLAT`]) of the corner with block
    /// index `i`.
    #[inline(always)]
    pub(crate) fn occupancy_at(&self, i: usize) -> u8 {
        self.occupancy[i]
    }

    /// False when the sample at `pos` is certainly transparent.
    #[inline(always)]
    pub fn maybe_opaque(&self, pos: Vec3) -> bool {
        self.occupied(self.corner(pos).0)
    }

    /// The block-local voxel holding `pos` (nearest sampling).
    #[inline(always)]
    fn nearest(&self, pos: Vec3) -> IVec3 {
        (floor_ivec3(pos) - self.origin).clamp(IVec3::ONE, IVec3::splat(self.side as i32 - 2))
    }

    #[inline(always)]
    pub(crate) fn index(&self, l: IVec3) -> usize {
        let s = self.side as usize;
        (l.z as usize * s + l.y as usize) * s + l.x as usize
    }

    /// Trilinear value from corner `l` with fractions `f`.
    #[inline(always)]
    pub fn trilinear_value(&self, l: IVec3, f: Vec3) -> f32 {
        self.trilinear_value_at(self.index(l), f)
    }

    /// [`PreparedCell::trilinear_value`] for the corner with block index `base`.
    #[inline(always)]
    pub(crate) fn trilinear_value_at(&self, base: usize, f: Vec3) -> f32 {
        let s = self.side as usize;
        let c = &self.values[base..base + s * s + s + 2];
        trilinear(|dx, dy, dz| c[dz * s * s + dy * s + dx], f)
    }

    /// Trilinear interpolation of the corners' central differences, from
    /// corner `l` with fractions `f`.
    #[inline(always)]
    pub fn trilinear_gradient(&self, l: IVec3, f: Vec3) -> Vec3 {
        self.trilinear_gradient_at(self.index(l), f)
    }

    /// [`PreparedCell::trilinear_gradient`] for the corner with block index
    /// `base`.
    #[inline(always)]
    pub(crate) fn trilinear_gradient_at(&self, base: usize, f: Vec3) -> Vec3 {
        let s = self.side as usize;
        let (sy, sz) = (s, s * s);
        // Every voxel the eight corners' differences need lies within one
        // voxel of the 2x2x2 corner block.
        let v = &self.values[base - sz - sy - 1..base + 2 * sz + 2 * sy + 3];
        let o = sz + sy + 1;
        let g = |d: usize| corner_gradient(v, o + d, sy, sz);
        let c00 = lerp(g(0), g(1), f.x);
        let c10 = lerp(g(sy), g(sy + 1), f.x);
        let c01 = lerp(g(sz), g(sz + 1), f.x);
        let c11 = lerp(g(sz + sy), g(sz + sy + 1), f.x);
        let c0 = lerp(c00, c10, f.y);
        let c1 = lerp(c01, c11, f.y);
        lerp(c0, c1, f.z).into()
    }

    /// The interpolated value at voxel-space `pos`.
    #[inline(always)]
    pub fn value(&self, pos: Vec3, interp: Interp) -> f32 {
        match interp {
            Interp::Nearest => self.values[self.index(self.nearest(pos))],
            Interp::Trilinear => {
                let (l, f) = self.corner(pos);
                self.trilinear_value(l, f)
            }
        }
    }

    /// Central-difference gradient of block voxel `l`.
    #[inline(always)]
    fn voxel_gradient(&self, l: IVec3) -> Vec3 {
        let at = |x: i32, y: i32, z: i32| self.values[self.index(l + IVec3::new(x, y, z))];
        Vec3::new(
            (at(1, 0, 0) - at(-1, 0, 0)) * 0.5,
            (at(0, 1, 0) - at(0, -1, 0)) * 0.5,
            (at(0, 0, 1) - at(0, 0, -1)) * 0.5,
        )
    }

    /// The interpolated gradient at `pos` (voxel units).
    #[inline(always)]
    pub fn gradient(&self, pos: Vec3, interp: Interp) -> Vec3 {
        match interp {
            Interp::Nearest => self.voxel_gradient(self.nearest(pos)),
            Interp::Trilinear => {
                let (l, f) = self.corner(pos);
                self.trilinear_gradient(l, f)
            }
        }
    }

    /// Value and gradient as one record (the form of [`sample_volume`]).
    pub fn sample(&self, pos: Vec3, interp: Interp) -> Vec4 {
        let g = self.gradient(pos, interp);
        Vec4::new(self.value(pos, interp), g.x, g.y, g.z)
    }

    /// The raw cell back in its native voxel type (exact: the values came
    /// from that type), for sending it to another node.
    pub fn to_cell_data(&self, ty: crate::volume::VoxelType) -> CellData {
        use crate::volume::{VoxelData, VoxelType};
        let voxels = match ty {
            VoxelType::U8 => VoxelData::U8(self.values.iter().map(|&v| v as u8).collect()),
            VoxelType::U16 => VoxelData::U16(self.values.iter().map(|&v| v as u16).collect()),
            VoxelType::F32 => VoxelData::F32(self.values.clone()),
        };
        CellData {
            id: self.id,
            coords: self.coords,
            cell_size: self.side - 2 * APRON,
            voxels,
            range: self.range,
        }
    }

    /// Value of the voxel at global coordinates `v` (clamped into the block).
    pub fn voxel(&self, v: IVec3) -> f32 {
        let l = (v - self.origin).clamp(IVec3::ZERO, IVec3::splat(self.side as i32 - 1));
        self.values[self.index(l)]
    }
}

/// Bit of an occupancy byte: some sample with this lower corner may be
/// visible.
pub(crate) const OCCUPIED: u8 = 1;

/// Bit of an occupancy byte: every voxel within one of the corner's 2³
/// block (`l-1..=l+2` on each axis) has the same value, so every central
/// difference a sample with this corner uses is ±0 and its gradient has
/// length 0, for trilinear and nearest sampling alike.
pub(crate) const FLAT: u8 = 2;

/// Bits `LEAP_SHIFT..8` of a transparent corner's occupancy byte: its leap
/// radius `R`, at most [`MAX_LEAP`]: every corner within Chebyshev
/// distance `R` of it is transparent and lies in `2..=side-4` on every
/// axis (the corners of positions inside the cell's core). A position
/// within `R` (exclusive) of a position with this corner has its corner
/// within `R` (`|floor(a) - floor(b)| <= floor(|a - b|) + 1`), so it is
/// in the cell and transparent.
pub(crate) const LEAP_SHIFT: u32 = 2;

/// The largest leap radius an occupancy byte holds.
pub(crate) const MAX_LEAP: u32 = 63;

/// Per block voxel `l`, [`OCCUPIED`] unless the footprint of a sample with
/// lower corner `l` (voxels `l..=l+1` on each axis: all a trilinear sample
/// reads, and the voxel a nearest sample reads) maps to zero opacity, and
/// [`FLAT`] as defined there. Minima and maxima are taken separably, one
/// axis at a time; entries of corners outside `1..=side-3` stay 0 and are
/// never looked up (corners are clamped into that range).
///
/// `raw` is the cell's own voxels: a u8 cell's table entries come from a
/// 256-entry table of [`Lut::entry`] (the same entries, one float
/// conversion per value instead of per voxel). The passes run in
/// per-thread scratch buffers; what a pass leaves past its end (the last
/// `stride` entries, stale from an earlier pass or cell) is never read for
/// a corner in `1..=side-3` (`i12_occupancy_equals_its_definition` checks
/// the bytes against the definition, corner by corner).
fn corner_occupancy(values: &[f32], raw: &VoxelData, s: usize, lut: &Lut) -> Vec<u8> {
    let n = values.len();
    SCRATCH.with(|scratch| {
        let mut guard = scratch.borrow_mut();
        let OccupancyScratch {
            lo,
            hi,
            tmp_lo,
            tmp_hi,
            eq,
            flat,
            tmp_flat,
        } = &mut *guard;
        // Table entries are monotone in the value, so the footprint's
        // extreme entries are the entries of its extreme values: extremes
        // over `i..=i+1` per axis.
        lo.clear();
        match raw {
            VoxelData::U8(v) if v.len() == n => {
                let table: [i16; 256] = std::array::from_fn(|b| lut.entry(b as f32) as i16);
                lo.extend(v.iter().map(|&b| table[usize::from(b)]));
            }
            _ => lo.extend(values.iter().map(|&v| lut.entry(v) as i16)),
        }
        hi.clear();
        hi.extend_from_slice(lo);
        for buf in [&mut *tmp_lo, &mut *tmp_hi] {
            buf.resize(n, 0);
        }
        for stride in [1, s, s * s] {
            window_min_max(tmp_lo, tmp_hi, lo, hi, stride);
            std::mem::swap(lo, tmp_lo);
            std::mem::swap(hi, tmp_hi);
        }
        // Flat: one bit pattern over `i-1..=i+2` on every axis. `eq` holds,
        // per voxel, whether its bits equal its +x, +y and +z neighbour's
        // (bits 0, 1, 2); a window is constant along an axis when its three
        // neighbouring pairs are, and the constant rows (then planes) of a
        // window agree when their first voxels' pairs do.
        eq.clear();
        eq.resize(n, 0);
        for (bit, stride) in [(0u32, 1), (1, s), (2, s * s)] {
            let m = n.saturating_sub(stride);
            let (a, b, e) = (&values[..m], &values[stride..stride + m], &mut eq[..m]);
            for ((e, a), b) in e.iter_mut().zip(a).zip(b) {
                *e |= u8::from(a.to_bits() == b.to_bits()) << bit;
            }
        }
        // Along x: `eq` bit 0 at i-1, i, i+1.
        flat.clear();
        flat.resize(n, 0);
        if n >= 3 {
            let m = n - 2;
            let (e0, e1, e2, f) = (&eq[..m], &eq[1..m + 1], &eq[2..m + 2], &mut flat[1..m + 1]);
            for i in 0..m {
                f[i] = e0[i] & e1[i] & e2[i] & 1;
            }
        }
        // Along y, then z: the window's four constant rows (planes), and
        // their first voxels' pairs at -1, 0, +1.
        for (bit, stride) in [(1u32, s), (2, s * s)] {
            tmp_flat.clear();
            tmp_flat.resize(n, 0);
            if n >= 3 * stride {
                let m = n - 3 * stride;
                let (f0, f1, f2, f3) = (
                    &flat[..m],
                    &flat[stride..stride + m],
                    &flat[2 * stride..2 * stride + m],
                    &flat[3 * stride..3 * stride + m],
                );
                let (e0, e1, e2) = (
                    &eq[..m],
                    &eq[stride..stride + m],
                    &eq[2 * stride..2 * stride + m],
                );
                let out = &mut tmp_flat[stride..stride + m];
                for i in 0..m {
                    out[i] = f0[i] & f1[i] & f2[i] & f3[i] & (e0[i] & e1[i] & e2[i]) >> bit & 1;
                }
            }
            std::mem::swap(flat, tmp_flat);
        }
        let mut occupancy = vec![0u8; n];
        for z in 1..s - 2 {
            for y in 1..s - 2 {
                let row = (z * s + y) * s;
                let range = row + 1..row + s - 2;
                let cells = occupancy[range.clone()].iter_mut();
                let extremes = lo[range.clone()].iter().zip(&hi[range.clone()]);
                for (o, ((&lo, &hi), &flat)) in cells.zip(extremes.zip(&flat[range])) {
                    if !lut.entries_transparent(lo as u16, hi as u16) {
                        *o = OCCUPIED | if flat != 0 { FLAT } else { 0 };
                    }
                }
            }
        }
        occupancy
    })
}

/// The working buffers of [`corner_occupancy`], reused from cell to cell.
#[derive(Default)]
struct OccupancyScratch {
    lo: Vec<i16>,
    hi: Vec<i16>,
    tmp_lo: Vec<i16>,
    tmp_hi: Vec<i16>,
    eq: Vec<u8>,
    flat: Vec<u8>,
    tmp_flat: Vec<u8>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<OccupancyScratch> = std::cell::RefCell::default();
}

/// The records of [`PreparedCell::records`] for a block of side `s`.
fn classified_records(values: &[f32], s: usize, lut: &Lut) -> Vec<[Vec4; 2]> {
    let mut records: Vec<[Vec4; 2]> = values
        .iter()
        .map(|&v| [lut.lookup_vec4(v), Vec4::ZERO])
        .collect();
    for z in 1..s.saturating_sub(1) {
        for y in 1..s - 1 {
            for x in 1..s - 1 {
                let i = (z * s + y) * s + x;
                records[i][1] = corner_gradient(values, i, s, s * s).extend(0.0);
            }
        }
    }
    records
}

/// The normals of [`PreparedCell::normals`] for a block of side `s`.
fn voxel_normals(values: &[f32], s: usize) -> Vec<u16> {
    let mut normals = vec![ZERO_NORMAL; values.len()];
    for z in 1..s.saturating_sub(1) {
        for y in 1..s - 1 {
            for x in 1..s - 1 {
                let i = (z * s + y) * s + x;
                normals[i] = normal_index(corner_gradient(values, i, s, s * s).into());
            }
        }
    }
    normals
}

/// Adds the leap radii ([`LEAP_SHIFT`]) to a block's occupancy bytes:
/// per transparent corner `c`, `R = min(d - 1, f)` with `d` the Chebyshev
/// distance to the nearest occupied corner (capped) and `f` the distance
/// to the faces of the core's corners `2..=side-4`. Blocks wider than 64
/// keep no radii (rows are bit masks); so does a block too small to leap in.
fn add_leap_radii(occupancy: &mut [u8], s: usize) {
    if !(8..=64).contains(&s) {
        return;
    }
    let core = s - 4;
    // The largest face distance, plus one: distances beyond it never matter.
    let levels = (core / 2 + 1).min(MAX_LEAP as usize + 1);
    let full = if s == 64 { u64::MAX } else { (1u64 << s) - 1 };
    let mut covered: Vec<u64> = (0..s * s)
        .map(|row| {
            let bytes = &occupancy[row * s..row * s + s];
            // Eight bytes' OCCUPIED bits at a time, gathered into the top
            // byte by a multiply (no two partial products meet).
            bytes.chunks(8).enumerate().fold(0u64, |m, (c, chunk)| {
                let mut word = [0u8; 8];
                word[..chunk.len()].copy_from_slice(chunk);
                let bits = u64::from_le_bytes(word) & 0x0101_0101_0101_0101;
                m | (bits.wrapping_mul(0x0102_0408_1020_4080) >> 56) << (8 * c)
            })
        })
        .collect();
    let mut distance = vec![u8::MAX; s * s * s];
    let mut grown = vec![0u64; s * s];
    let mut tmp = vec![0u64; s * s];
    for r in 1..=levels {
        // Dilate by one along x, then y, then z (a 3x3x3 cube).
        for (t, &m) in tmp.iter_mut().zip(&covered) {
            *t = (m | m << 1 | m >> 1) & full;
        }
        for z in 0..s {
            for y in 0..s {
                let row = z * s + y;
                let lo = if y > 0 { tmp[row - 1] } else { 0 };
                let hi = if y + 1 < s { tmp[row + 1] } else { 0 };
                grown[row] = tmp[row] | lo | hi;
            }
        }
        for z in 0..s {
            for y in 0..s {
                let row = z * s + y;
                let lo = if z > 0 { grown[row - s] } else { 0 };
                let hi = if z + 1 < s { grown[row + s] } else { 0 };
                tmp[row] = grown[row] | lo | hi;
            }
        }
        for (row, (&now, &before)) in tmp.iter().zip(&covered).enumerate() {
            let mut new = now & !before;
            while new != 0 {
                let x = new.trailing_zeros() as usize;
                new &= new - 1;
                distance[row * s + x] = r as u8;
            }
        }
        std::mem::swap(&mut covered, &mut tmp);
    }
    // Per coordinate, the distance to the faces of the core's corners.
    let face: Vec<usize> = (0..s)
        .map(|c| {
            if (3..core).contains(&c) {
                (c - 2).min(core - c)
            } else {
                0
            }
        })
        .collect();
    for z in 3..core {
        for y in 3..core {
            let row = (z * s + y) * s;
            let face_zy = face[z].min(face[y]);
            let bytes = &mut occupancy[row + 3..row + core];
            let dist = &distance[row + 3..row + core];
            for ((byte, &d), &face_x) in bytes.iter_mut().zip(dist).zip(&face[3..core]) {
                if *byte & OCCUPIED != 0 {
                    continue;
                }
                let radius = usize::from(d)
                    .saturating_sub(1)
                    .min(face_zy.min(face_x))
                    .min(MAX_LEAP as usize);
                *byte |= (radius as u8) << LEAP_SHIFT;
            }
        }
    }
}

/// `lo_out[i] = min(lo[i], lo[i + offset])` and `hi_out[i] = max(hi[i],
/// hi[i + offset])` wherever both exist (the rest of the outputs keeps its
/// values), eight lanes at a time.
#[inline]
fn window_min_max(lo_out: &mut [i16], hi_out: &mut [i16], lo: &[i16], hi: &[i16], offset: usize) {
    let m = lo.len().min(hi.len()).saturating_sub(offset);
    let (lo_out, hi_out) = (&mut lo_out[..m], &mut hi_out[..m]);
    let (lo_a, lo_b) = (&lo[..m], &lo[offset..offset + m]);
    let (hi_a, hi_b) = (&hi[..m], &hi[offset..offset + m]);
    let lanes = |v: &[i16]| i16x8::new(v.try_into().expect("invariant: chunks of 8"));
    let whole = m - m % 8;
    let outs = lo_out.chunks_exact_mut(8).zip(hi_out.chunks_exact_mut(8));
    let los = lo_a.chunks_exact(8).zip(lo_b.chunks_exact(8));
    let his = hi_a.chunks_exact(8).zip(hi_b.chunks_exact(8));
    for ((lo_o, hi_o), ((la, lb), (ha, hb))) in outs.zip(los.zip(his)) {
        lo_o.copy_from_slice(&lanes(la).min(lanes(lb)).to_array());
        hi_o.copy_from_slice(&lanes(ha).max(lanes(hb)).to_array());
    }
    for i in whole..m {
        lo_out[i] = lo_a[i].min(lo_b[i]);
        hi_out[i] = hi_a[i].max(hi_b[i]);
    }
}

/// Central differences at index `i` of a block with strides 1, `sy`, `sz`.
#[inline(always)]
fn corner_gradient(v: &[f32], i: usize, sy: usize, sz: usize) -> Vec3A {
    Vec3A::new(
        (v[i + 1] - v[i - 1]) * 0.5,
        (v[i + sy] - v[i - sy]) * 0.5,
        (v[i + sz] - v[i - sz]) * 0.5,
    )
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
        Interp::Nearest => at(floor_ivec3(pos)),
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
mod tests;
