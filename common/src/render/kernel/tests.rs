//! Tests of the ray-casting kernel: integer voxel indices against the float path, leaps, preclassified cells, and the march against whole-volume sampling.

use std::sync::Arc;

use super::*;
use crate::camera::{Axis, FrameGeometry, Projection, ViewPath};
use crate::cell::cut_cell;
use crate::render::sample::sample_volume;
use crate::render::shading::Shading;
use crate::scene::{make_scene, scene_volume};
use crate::tf::{TransferFunction, preset};
use crate::volume::{ValueRange, Volume};

thread_local! {
    /// Forces the kernel's integer voxel indices (blocks of any side).
    pub(super) static INTEGER_INDEX: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Every sample of every ray from the whole volume, as the definition.
fn whole_volume_ray(volume: &Volume, setup: &RaySetup, params: &KernelParams<'_>) -> RayState {
    let mut ray = RayState::start(setup);
    for k in setup.k_first..setup.k_end {
        let r = sample_volume(
            volume,
            setup.position(k, params.dt),
            params.interp,
            params.shade.is_some(),
        );
        let e = params.lut.lookup(r.x);
        if e[3] <= 0.0 {
            continue;
        }
        let base = Vec3::new(e[0], e[1], e[2]);
        let c = match &params.shade {
            None => base,
            Some(s) => s.shade(base, Vec3::new(r.y, r.z, r.w)),
        };
        let w = (1.0 - ray.alpha) * e[3];
        ray.rgb += c * w;
        ray.alpha += w;
        if ray.alpha >= params.threshold {
            ray.terminated = true;
            break;
        }
    }
    ray
}

/// A preclassified table with cells prepared without it (no records,
/// no occupancy) renders the same bits as with cells prepared for it.
#[test]
fn i12_preclassified_cells_without_records_march_alike() {
    let scene = make_scene("capsid", 24).unwrap();
    let volume = Arc::new(scene_volume(scene.as_ref()));
    let tf = preset("capsid", ValueRange::new(0.0, 255.0)).unwrap();
    let tf = TransferFunction {
        opacity: tf
            .opacity
            .iter()
            .map(|p| [p[0], (p[1] * 20.0).min(1.0)])
            .collect(),
        ..tf
    };
    let settings = crate::render::RenderSettings {
        quality: Quality::Preclassified,
        ..crate::render::RenderSettings::default()
    };
    let lut = Lut::for_settings(&tf, &settings);
    let dims = volume.dims();
    let grid = CellGrid::new(dims, 8).unwrap();
    let prepare = |lut: Option<&Lut>| -> Vec<Arc<PreparedCell>> {
        grid.ids()
            .map(|id| Arc::new(PreparedCell::new(&cut_cell(&volume, &grid, id), lut)))
            .collect()
    };
    let (with, without) = (prepare(Some(&lut)), prepare(None));
    assert!(with.iter().all(|c| c.has_records(Quality::Preclassified)));
    assert!(
        !without
            .iter()
            .any(|c| c.has_records(Quality::Preclassified))
    );
    let empty = with.iter().map(|c| lut.is_transparent(c.range)).collect();
    let traversal = Traversal::new(grid, empty);
    let camera = ViewPath::orbit(Axis::Y, 23.0, 1.0, 1).cameras(
        dims,
        Vec3::ONE,
        Projection::Perspective,
        1.2,
    )[0];
    let geometry = FrameGeometry::new(&camera, 23, 21, dims, Vec3::ONE, 1.0).unwrap();
    let params = KernelParams {
        lut: &lut,
        dt: geometry.dt,
        interp: Interp::Trilinear,
        threshold: 0.95,
        shade: Some(FrameShading::new(&Shading::default(), &geometry, Vec3::ONE)),
    };
    let mut visible = 0;
    for y in 0..geometry.height {
        for x in 0..geometry.width {
            let Some(setup) = geometry.ray(x, y) else {
                continue;
            };
            let run = |cells: &[Arc<PreparedCell>]| {
                let mut ray = RayState::start(&setup);
                let mut stats = MarchStats::default();
                cast::<()>(&mut ray, &setup, &traversal, &params, &mut stats, |id| {
                    Ok(Arc::clone(&cells[id.0 as usize]))
                })
                .unwrap();
                [ray.rgb.x, ray.rgb.y, ray.rgb.z, ray.alpha].map(f32::to_bits)
            };
            let a = run(&with);
            assert_eq!(a, run(&without), "({x}, {y})");
            visible += usize::from(f32::from_bits(a[3]) > 0.0);
        }
    }
    assert!(visible > 50, "{visible} visible rays");
}

/// `cast` equals whole-volume sampling bit for bit, with float and
/// integer voxel indices, for steps from a tenth of a voxel to several
/// voxels, and each `march` ends exactly where `segment_end` says.
#[test]
fn cast_matches_whole_volume_and_segment_end() {
    let scene = make_scene("capsid", 24).unwrap();
    let volume = Arc::new(scene_volume(scene.as_ref()));
    let tf = preset("capsid", ValueRange::new(0.0, 255.0)).unwrap();
    let tf = TransferFunction {
        opacity: tf
            .opacity
            .iter()
            .map(|p| [p[0], (p[1] * 20.0).min(1.0)])
            .collect(),
        ..tf
    };
    let dims = volume.dims();
    let mut checked = 0u64;
    for (cell_size, step, projection, interp, shaded) in [
        (5, 0.37, Projection::Perspective, Interp::Trilinear, true),
        (8, 1.0, Projection::Orthographic, Interp::Trilinear, true),
        (7, 2.6, Projection::Perspective, Interp::Nearest, true),
        (16, 0.11, Projection::Orthographic, Interp::Trilinear, false),
        (3, 1.3, Projection::Orthographic, Interp::Nearest, false),
    ] {
        let grid = CellGrid::new(dims, cell_size).unwrap();
        let lut = Lut::new(&tf, step);
        let cells: Vec<Arc<PreparedCell>> = grid
            .ids()
            .map(|id| Arc::new(PreparedCell::new(&cut_cell(&volume, &grid, id), Some(&lut))))
            .collect();
        let empty = cells.iter().map(|c| lut.is_transparent(c.range)).collect();
        let traversal = Traversal::new(grid, empty);
        let path = ViewPath::Orbit {
            axis: Axis::Y,
            start_deg: 11.0,
            step_deg: 67.0,
            frames: 3,
            distance: 1.7,
            elevation_deg: 31.0,
        };
        for camera in path.cameras(dims, Vec3::ONE, projection, 1.3) {
            let geometry = FrameGeometry::new(&camera, 19, 17, dims, Vec3::ONE, step).unwrap();
            let params = KernelParams {
                lut: &lut,
                dt: geometry.dt,
                interp,
                threshold: 0.9,
                shade: shaded.then(|| FrameShading::new(&Shading::default(), &geometry, Vec3::ONE)),
            };
            for y in 0..geometry.height {
                for x in 0..geometry.width {
                    let Some(setup) = geometry.ray(x, y) else {
                        continue;
                    };
                    let want = whole_volume_ray(&volume, &setup, &params);
                    for integer in [false, true] {
                        INTEGER_INDEX.with(|f| f.set(integer));
                        let mut ray = RayState::start(&setup);
                        let mut stats = MarchStats::default();
                        while let Some((c, id)) =
                            traversal.next_cell(&mut ray, &setup, geometry.dt, &mut stats)
                        {
                            let end = traversal.segment_end(&setup, ray.k, c, geometry.dt);
                            let cell = &cells[id.0 as usize];
                            let more =
                                march(&mut ray, &setup, c, cell, &traversal, &params, &mut stats);
                            if ray.terminated {
                                assert!(ray.k <= end);
                            } else {
                                assert_eq!(ray.k, end, "segment end in {c}");
                            }
                            if !more {
                                break;
                            }
                        }
                        INTEGER_INDEX.with(|f| f.set(false));
                        let bits =
                            |r: &RayState| [r.rgb.x, r.rgb.y, r.rgb.z, r.alpha].map(f32::to_bits);
                        assert_eq!(
                            bits(&ray),
                            bits(&want),
                            "cell {cell_size} step {step} {projection:?} {interp:?} ({x}, {y})"
                        );
                        checked += u64::from(want.alpha > 0.0);
                    }
                }
            }
        }
    }
    assert!(checked > 500, "too few visible rays: {checked}");
}
