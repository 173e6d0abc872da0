//! Tests of sampling: cells against whole volumes, stored gradients,
//! occupancy and flat bits, leap radii, floors, linear fields.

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
            let cell = PreparedCell::new(&raw, None);
            for gradients in [false, true] {
                for &(ox, oy, oz) in &offsets {
                    let mut pos = lo + (hi - lo) * Vec3::new(ox, oy, oz);
                    // Exercise the exact faces and corners too.
                    if ox < 0.1 { pos.x = lo.x; }
                    if oy < 0.1 { pos.y = lo.y; }
                    if oz > 0.9 { pos.z = hi.z.min(dims.z as f32) - 1e-3; }
                    for interp in [Interp::Nearest, Interp::Trilinear] {
                        let a = if gradients {
                            cell.sample(pos, interp)
                        } else {
                            Vec4::new(cell.value(pos, interp), 0.0, 0.0, 0.0)
                        };
                        let b = sample_volume(&vol, pos, interp, gradients);
                        let bits = |v: Vec4| v.to_array().map(f32::to_bits);
                        prop_assert_eq!(bits(a), bits(b), "cell {:?} pos {} {:?}", coords, pos, interp);
                    }
                }
            }
        }
    }
}

/// The stored gradients of a preclassified cell interpolate to the bits
/// of the gradients computed on the fly, at every corner, and the
/// stored classification is the table at each voxel.
#[test]
fn i12_stored_gradients_equal_computed_ones() {
    let dims = UVec3::new(13, 11, 9);
    let vol = random_volume(dims, 0, 77);
    let tf = crate::tf::TransferFunction::ramp(20.0, 200.0, 0.3, [0.2, 0.5, 0.9]);
    let settings = crate::render::RenderSettings {
        quality: Quality::Preclassified,
        ..crate::render::RenderSettings::default()
    };
    let lut = Lut::for_settings(&tf, &settings);
    let grid = CellGrid::new(dims, 5).unwrap();
    for id in grid.ids() {
        let cell = PreparedCell::new(&cut_cell(&vol, &grid, id), Some(&lut));
        assert!(cell.has_records(Quality::Preclassified));
        let s = cell.side as i32;
        for (i, &v) in cell.values.iter().enumerate() {
            assert_eq!(cell.records[i][0], lut.lookup_vec4(v));
        }
        for z in 1..=s - 3 {
            for y in 1..=s - 3 {
                for x in 1..=s - 3 {
                    let base = cell.index(IVec3::new(x, y, z));
                    for f in [Vec3::new(0.3, 0.7, 0.1), Vec3::ZERO, Vec3::splat(0.999)] {
                        let a = cell.stored_gradient_at(base, f);
                        let b = cell.trilinear_gradient_at(base, f);
                        assert_eq!(
                            a.to_array().map(f32::to_bits),
                            b.to_array().map(f32::to_bits)
                        );
                    }
                }
            }
        }
    }
}

/// Every leap radius keeps its promise: each corner within Chebyshev
/// distance `R` of a corner with radius `R` is transparent and lies in
/// `2..=side-4`; and radii are not all zero on a sparse cell.
#[test]
fn leap_radii_are_safe() {
    let scene = crate::scene::make_scene("capsid", 64).unwrap();
    let volume = crate::scene::scene_volume(scene.as_ref());
    let tf = crate::tf::TransferFunction {
        opacity: vec![[0.0, 0.0], [40.0, 0.0], [128.0, 0.01], [255.0, 0.01]],
        color: vec![[0.0, 0.5, 0.7, 0.9]],
    };
    let lut = Lut::new(&tf, 1.0);
    let mut leaps = 0usize;
    for cell_size in [8u32, 16, 32] {
        let grid = CellGrid::new(volume.dims(), cell_size).unwrap();
        for id in grid.ids() {
            let cell = PreparedCell::new(&cut_cell(&volume, &grid, id), Some(&lut));
            let s = cell.side as i32;
            for z in 1..=s - 3 {
                for y in 1..=s - 3 {
                    for x in 1..=s - 3 {
                        let byte = cell.occupancy_at(cell.index(IVec3::new(x, y, z)));
                        let r = i32::from(byte >> LEAP_SHIFT);
                        if r == 0 {
                            continue;
                        }
                        leaps += 1;
                        assert_eq!(byte & OCCUPIED, 0);
                        for dz in -r..=r {
                            for dy in -r..=r {
                                for dx in -r..=r {
                                    let c = IVec3::new(x + dx, y + dy, z + dz);
                                    assert!(c.min_element() >= 2 && c.max_element() <= s - 4);
                                    assert!(
                                        !cell.occupied(c),
                                        "corner {c} within {r} of ({x}, {y}, {z})"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    assert!(leaps > 1000, "{leaps} corners with a leap radius");
}

/// A volume of constant blocks of five voxels (so some 4³
/// neighbourhoods are all one value), three levels, or plain noise
/// (`kind` 3), in u8, u16 or f32 by `kind % 3`.
fn blocky_volume(dims: UVec3, kind: u8, seed: u64) -> Volume {
    let n = voxel_count(dims);
    let noise = random_volume(dims, kind % 3, seed);
    let level = |i: usize| {
        let (x, y, z) = (
            i as u32 % dims.x,
            (i as u32 / dims.x) % dims.y,
            i as u32 / (dims.x * dims.y),
        );
        let h = (x / 5 * 73_856_093) ^ (y / 5 * 19_349_663) ^ (z / 5 * 83_492_791) ^ seed as u32;
        h % 3
    };
    if kind == 3 {
        return noise;
    }
    let data = match kind % 3 {
        0 => VoxelData::U8((0..n).map(|i| level(i) as u8 * 100).collect()),
        1 => VoxelData::U16((0..n).map(|i| level(i) as u16 * 1000).collect()),
        _ => VoxelData::F32((0..n).map(|i| level(i) as f32 * 90.5 - 40.0).collect()),
    };
    Volume::new(dims, Vec3::ONE, data).unwrap()
}

/// The occupancy bytes' [`OCCUPIED`] and [`FLAT`] bits are their
/// definition, corner by corner: occupied unless the 2³ footprint's
/// table entries span only transparent intervals, flat when the 4³
/// neighbourhood's values have one bit pattern, nothing outside
/// `1..=side-3`. Every voxel type, blocks and noise, a table with
/// steps, several cell sizes (prepared one after the other, so the
/// per-thread scratch carries stale entries from cell to cell).
#[test]
fn i12_occupancy_equals_its_definition() {
    let dims = UVec3::new(23, 19, 17);
    let step_tf = crate::tf::TransferFunction {
        opacity: vec![
            [0.0, 0.0],
            [100.0, 0.0],
            [100.0, 0.4],
            [150.0, 0.1],
            [1000.0, 0.0],
        ],
        color: vec![[0.0, 0.2, 0.5, 0.9]],
    };
    let ramp = crate::tf::TransferFunction::ramp(20.0, 200.0, 0.3, [0.2, 0.5, 0.9]);
    let mut flats = 0usize;
    let mut occupied = 0usize;
    for (kind, seed) in [(0u8, 3u64), (1, 5), (2, 7), (3, 11), (3, 13)] {
        let vol = blocky_volume(dims, kind, seed);
        for tf in [&step_tf, &ramp] {
            let lut = Lut::new(tf, 1.0);
            for cell_size in [12u32, 4, 7] {
                let grid = CellGrid::new(dims, cell_size).unwrap();
                for id in grid.ids() {
                    let cell = PreparedCell::new(&cut_cell(&vol, &grid, id), Some(&lut));
                    let s = cell.side as i32;
                    let at = |x: i32, y: i32, z: i32| cell.values[cell.index(IVec3::new(x, y, z))];
                    for z in 0..s {
                        for y in 0..s {
                            for x in 0..s {
                                let l = IVec3::new(x, y, z);
                                let byte = cell.occupancy_at(cell.index(l)) & (OCCUPIED | FLAT);
                                let corner = l.min_element() >= 1 && l.max_element() <= s - 3;
                                let mut expect = 0;
                                if corner {
                                    let (mut lo, mut hi) = (u16::MAX, 0u16);
                                    for d in 0..8 {
                                        let e = lut.entry(at(
                                            x + (d & 1),
                                            y + (d >> 1 & 1),
                                            z + (d >> 2),
                                        ));
                                        lo = lo.min(e);
                                        hi = hi.max(e);
                                    }
                                    if !lut.entries_transparent(lo, hi) {
                                        let bits = at(x, y, z).to_bits();
                                        let flat = (-1..=2).all(|dz| {
                                            (-1..=2).all(|dy| {
                                                (-1..=2).all(|dx| {
                                                    at(x + dx, y + dy, z + dz).to_bits() == bits
                                                })
                                            })
                                        });
                                        expect = OCCUPIED | if flat { FLAT } else { 0 };
                                    }
                                }
                                assert_eq!(
                                    byte, expect,
                                    "kind {kind} cell {id:?} size {cell_size} corner {l}"
                                );
                                flats += usize::from(byte & FLAT != 0);
                                occupied += usize::from(byte & OCCUPIED != 0);
                            }
                        }
                    }
                }
            }
        }
    }
    assert!(
        flats > 100 && occupied > flats,
        "{flats} flat of {occupied} occupied corners"
    );
}

#[test]
fn floor_matches_libm() {
    for x in [
        -3.5f32, -1.0, -0.5, -1e-7, 0.0, 1e-7, 0.5, 0.99999994, 1.0, 255.5, 4095.999, -0.0,
    ] {
        assert_eq!(floor_i32(x), x.floor() as i32, "{x}");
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
