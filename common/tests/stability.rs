//! The stability suite (issue 5, item 3): each algorithm in the regime where
//! the seed says it fails, and the numerics where ray casters usually break.
//!
//! Every case must end with the correct image, bit for bit, and with bounded
//! work:
//! - geometric cases render with [`FrameRenderer`] over several cell and
//!   tile sizes and are compared with a whole-volume renderer written here
//!   (every sample read from the whole volume: no cells, no skipping), and,
//!   where a closed form exists (coverage of an opaque box, the background of
//!   a transparent function), with that too; their work is bounded by the
//!   sample lattice (`samples + samples_skipped` never exceeds the lattice
//!   positions and equals them when early termination is off);
//! - algorithm cases run `common::sim` for N virtual nodes and compare every
//!   frame with the single-process render; their work is bounded by the
//!   counters of each algorithm's promise (cells fetched per phase, fetches
//!   per marched segment, peak cache bytes);
//! - NaN and infinite voxels are rejected where the documented rule says
//!   (`Volume::new`, the readers, the store writer), with an error naming the
//!   voxel, never a panic.
//!
//! `docs/stability.md` lists the cases, what happens and why.
#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use glam::{UVec3, Vec3};
use paravol_common::camera::{
    Axis, Camera, FrameGeometry, Framing, Keyframe, Projection, ViewPath,
};
use paravol_common::cell::CellId;
use paravol_common::image::Image;
use paravol_common::job::{DatasetRef, ResolvedJob, Transport};
use paravol_common::render::front::FtbOrder;
use paravol_common::render::kernel::{RayState, Traversal};
use paravol_common::render::sample::{Interp, sample_volume};
use paravol_common::render::shading::{FrameShading, Shading};
use paravol_common::render::{FrameRenderer, FrameStats, Quality, RenderSettings};
use paravol_common::scene::{SceneSource, make_scene};
use paravol_common::schedule::{AlgoParams, JobPlan, MsgKind, NodeId, SchedulerKind, walk_cells};
use paravol_common::sim::{CostModel, NetworkConfig, SimConfig, SimResult, simulate};
use paravol_common::source::{CellSource, VolumeSource};
use paravol_common::tf::{Lut, TransferFunction};
use paravol_common::volume::{Volume, VoxelData, voxel_count};

// ---------------------------------------------------------------------------
// Volumes, transfer functions, settings, cameras.
// ---------------------------------------------------------------------------

/// A 64-bit mix (splitmix64 finaliser): deterministic noise.
fn mix(mut x: u64) -> u64 {
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// A u8 volume from a function of the voxel.
fn volume_of(dims: UVec3, f: impl Fn(UVec3) -> u8) -> Arc<Volume> {
    let mut data = Vec::with_capacity(voxel_count(dims));
    for z in 0..dims.z {
        for y in 0..dims.y {
            for x in 0..dims.x {
                data.push(f(UVec3::new(x, y, z)));
            }
        }
    }
    Arc::new(Volume::new(dims, Vec3::ONE, VoxelData::U8(data)).unwrap())
}

/// A noisy blob: random values 40..=255 inside the ellipsoid inscribed in
/// the box, 0 outside, so some cells are empty and most are not.
fn blob(dims: UVec3, seed: u64) -> Arc<Volume> {
    volume_of(dims, |v| {
        let p = (v.as_vec3() + 0.5) / dims.as_vec3() * 2.0 - 1.0;
        if p.length_squared() <= 1.0 {
            let h = mix(seed ^ mix(u64::from(v.x) | u64::from(v.y) << 20 | u64::from(v.z) << 40));
            40 + (h % 216) as u8
        } else {
            0
        }
    })
}

/// Noise in bands along x, with zero bands `x mod 16 in {7..=15, 0}` ten
/// voxels wide: cells of 4 or 8 inside a zero band are empty although the
/// voxel one past their far face is opaque, so a ray leaving empty space
/// meets material at once (an off-by-one leap shows).
fn bands(dims: UVec3, seed: u64) -> Arc<Volume> {
    volume_of(dims, |v| {
        let b = v.x % 16;
        if b == 0 || b >= 7 {
            0
        } else {
            let h = mix(seed ^ mix(u64::from(v.x) | u64::from(v.y) << 20 | u64::from(v.z) << 40));
            40 + (h % 216) as u8
        }
    })
}

/// Every voxel random in 1..=255 (no empty cell anywhere).
fn noise(dims: UVec3, seed: u64) -> Arc<Volume> {
    volume_of(dims, |v| {
        let h = mix(seed ^ mix(u64::from(v.x) | u64::from(v.y) << 20 | u64::from(v.z) << 40));
        1 + (h % 255) as u8
    })
}

/// A ramp with colour varying over the values.
fn ramp_tf() -> TransferFunction {
    TransferFunction {
        opacity: vec![[0.0, 0.0], [30.0, 0.0], [200.0, 0.35], [255.0, 0.6]],
        color: vec![[0.0, 0.2, 0.4, 1.0], [255.0, 1.0, 0.9, 0.6]],
    }
}

/// Opacity 1 for every value, one colour exact in f32.
fn opaque_tf() -> TransferFunction {
    TransferFunction {
        opacity: vec![[0.0, 1.0], [255.0, 1.0]],
        color: vec![[0.0, 1.0, 0.5, 0.25]],
    }
}

/// Opacity 0 for every value.
fn transparent_tf() -> TransferFunction {
    TransferFunction {
        opacity: vec![[0.0, 0.0], [255.0, 0.0]],
        color: vec![[0.0, 1.0, 1.0, 1.0]],
    }
}

/// The settings a case sweeps: (trilinear, shaded, threshold 0.95) and
/// (nearest, unshaded, early termination off).
fn both_settings() -> [RenderSettings; 2] {
    [
        RenderSettings {
            interp: Interp::Trilinear,
            shading: Some(Shading::default()),
            early_termination: 0.95,
            ..RenderSettings::default()
        },
        RenderSettings {
            interp: Interp::Nearest,
            shading: None,
            early_termination: 1.0,
            background: [0.1, 0.2, 0.3],
            ..RenderSettings::default()
        },
    ]
}

/// Unshaded, trilinear, early termination off.
fn plain() -> RenderSettings {
    RenderSettings {
        shading: None,
        early_termination: 1.0,
        ..RenderSettings::default()
    }
}

/// An orthographic camera looking from direction `from` at the centre.
fn ortho(from: Vec3, up: Vec3, height: f32) -> Camera {
    Camera {
        projection: Projection::Orthographic,
        eye: from * 100.0,
        target: Vec3::ZERO,
        up,
        fov_y_deg: 30.0,
        ortho_height: height,
    }
}

/// A perspective camera at `eye` (world units) looking at `target`.
fn persp(eye: Vec3, target: Vec3, up: Vec3, fov_y_deg: f32) -> Camera {
    Camera {
        projection: Projection::Perspective,
        eye,
        target,
        up,
        fov_y_deg,
        ortho_height: 1.0,
    }
}

/// An orbit with elevation, in both projections.
fn orbit_both(dims: UVec3, frames: u32, zoom: f32) -> Vec<Camera> {
    let path = ViewPath::Orbit {
        axis: Axis::Y,
        start_deg: 13.0,
        step_deg: 360.0 / frames as f32 + 7.0,
        frames,
        distance: 2.3,
        elevation_deg: 27.0,
    };
    let mut cams = path.cameras_framed(
        dims,
        Vec3::ONE,
        Projection::Orthographic,
        zoom,
        Framing::HalfExtent,
    );
    cams.extend(path.cameras_framed(
        dims,
        Vec3::ONE,
        Projection::Perspective,
        zoom,
        Framing::HalfExtent,
    ));
    cams
}

// ---------------------------------------------------------------------------
// The whole-volume renderer and the geometric check.
// ---------------------------------------------------------------------------

/// What the whole-volume renderer saw.
#[derive(Debug, Default, Clone, Copy)]
struct Truth {
    /// Rays that meet the volume box.
    rays: u64,
    /// Sample positions on those rays (the lattice inside the box).
    lattice: u64,
    /// Samples whose position has at least two coordinates on cell faces.
    corner_samples: u64,
}

/// Every sample of every ray read from the whole volume, no cells, no
/// skipping: the definition the cell renderer must reproduce bit for bit.
fn render_whole_volume(
    volume: &Volume,
    tf: &TransferFunction,
    settings: &RenderSettings,
    camera: &Camera,
    (width, height): (u32, u32),
    cell_size: u32,
) -> (Image, Truth) {
    let lut = Lut::new(tf, settings.step_voxels);
    let geometry = FrameGeometry::new(
        camera,
        width,
        height,
        volume.dims(),
        volume.spacing(),
        settings.step_voxels,
    )
    .unwrap();
    let shade = settings
        .shading
        .as_ref()
        .map(|s| FrameShading::new(s, &geometry, volume.spacing()));
    let threshold = settings.kernel_threshold();
    let bg = Vec3::from(settings.background);
    let mut img = Image::new(width, height, [0.0; 4]);
    let mut truth = Truth::default();
    let on_face = |x: f32| x == (x / cell_size as f32).round() * cell_size as f32;
    for y in 0..height {
        for x in 0..width {
            let mut ray = RayState::default();
            if let Some(setup) = geometry.ray(x, y) {
                truth.rays += 1;
                truth.lattice += u64::from(setup.n_samples());
                for k in setup.k_first..setup.k_end {
                    let pos = setup.position(k, geometry.dt);
                    if pos.to_array().iter().filter(|c| on_face(**c)).count() >= 2 {
                        truth.corner_samples += 1;
                    }
                    let r = sample_volume(volume, pos, settings.interp, shade.is_some());
                    let e = lut.lookup(r.x);
                    if e[3] <= 0.0 {
                        continue;
                    }
                    let base = Vec3::new(e[0], e[1], e[2]);
                    let c = match &shade {
                        None => base,
                        Some(s) => s.shade(base, Vec3::new(r.y, r.z, r.w)),
                    };
                    let w = (1.0 - ray.alpha) * e[3];
                    ray.rgb += c * w;
                    ray.alpha += w;
                    if ray.alpha >= threshold {
                        break;
                    }
                }
            }
            img.pixels[(y * width + x) as usize] = ray.pixel(bg);
        }
    }
    (img, truth)
}

/// One frame of a geometric case as the cell renderer made it.
#[derive(Debug, Clone)]
struct Rendered {
    image: Image,
    stats: FrameStats,
    truth: Truth,
}

/// Renders every camera with `FrameRenderer` for every cell and tile size
/// and checks each frame bit for bit against the whole-volume renderer and
/// its work against the lattice. Returns the frames of the first cell and
/// tile size, for closed-form checks.
#[allow(clippy::too_many_arguments)]
fn check_frames(
    what: &str,
    volume: &Arc<Volume>,
    tf: &TransferFunction,
    settings: &RenderSettings,
    cameras: &[Camera],
    size: (u32, u32),
    cells: &[u32],
    tiles: &[u32],
) -> Vec<Rendered> {
    let mut first = Vec::new();
    let renderers: Vec<(u32, u32, FrameRenderer)> = cells
        .iter()
        .flat_map(|&cell| {
            let source: Arc<dyn CellSource> =
                Arc::new(VolumeSource::new(volume.clone(), cell, what).unwrap());
            tiles.iter().map(move |&tile| {
                let r = FrameRenderer::new(source.clone(), tf, settings.clone(), tile, 256 << 20)
                    .unwrap();
                (cell, tile, r)
            })
        })
        .collect();
    for (f, cam) in cameras.iter().enumerate() {
        let (want, truth) = render_whole_volume(volume, tf, settings, cam, size, cells[0]);
        for (cell, tile, r) in &renderers {
            let (img, stats) = r.render(cam, size.0, size.1).unwrap();
            let at = format!("{what}: frame {f} ({cam:?}) cell {cell} tile {tile}");
            if img.bits() != want.bits() {
                let bad = img
                    .pixels
                    .iter()
                    .zip(&want.pixels)
                    .position(|(a, b)| a.map(f32::to_bits) != b.map(f32::to_bits))
                    .unwrap_or(0);
                panic!(
                    "{at}: pixel {bad} is {:?}, the whole-volume render has {:?}",
                    img.pixels[bad], want.pixels[bad]
                );
            }
            assert_eq!(stats.rays, truth.rays, "{at}: rays cast");
            let m = stats.march;
            let taken = m.samples + m.samples_skipped;
            if settings.early_termination >= 1.0 {
                assert_eq!(taken, truth.lattice, "{at}: every lattice position once");
            } else {
                assert!(taken <= truth.lattice, "{at}: {taken} > {}", truth.lattice);
            }
            assert!(m.samples_read <= m.samples && m.samples_composited <= m.samples_read);
            assert!(
                stats.cell_requests <= m.segments,
                "{at}: a cell fetched for no segment"
            );
            // The cache outlives the frames and holds every cell, so each
            // non-empty cell is loaded once, or once per thread when tiles
            // on several threads miss it at the same moment.
            let non_empty = r.empty_mask().iter().filter(|e| !**e).count() as u64;
            let threads = rayon::current_num_threads() as u64;
            assert!(
                r.cache_stats().loads <= non_empty * threads,
                "{at}: {} loads of {non_empty} non-empty cells",
                r.cache_stats().loads
            );
            if first.len() == f {
                first.push(Rendered {
                    image: img,
                    stats,
                    truth,
                });
            }
        }
    }
    first
}

/// Pixels whose opacity is above zero.
fn covered(img: &Image) -> usize {
    img.pixels.iter().filter(|p| p[3] > 0.0).count()
}

// ---------------------------------------------------------------------------
// Geometric cases.
// ---------------------------------------------------------------------------

/// Dims whose half-diagonal is an integer (8² + 16² + 16² = 24²), so the
/// orthographic image plane sits at an integer voxel depth and, with a step
/// of one voxel, axis-aligned samples land exactly on voxel and cell faces.
const LATTICE_DIMS: UVec3 = UVec3::new(16, 16, 8);

/// Rays exactly along each axis, both directions, with pixel centres on
/// every half voxel: every second ray runs along cell faces and edges, and
/// its samples sit exactly on cell corners.
#[test]
fn rays_along_an_axis_through_cell_corners() {
    let dims = LATTICE_DIMS;
    let volumes = [blob(dims, 1), bands(dims, 11)];
    // Odd image, half-voxel pixels: the centre pixel is on the axis.
    let (w, h) = (41u32, 41u32);
    let height = h as f32 * 0.5;
    let mut cams = Vec::new();
    for (from, up) in [
        (Vec3::Z, Vec3::Y),
        (Vec3::NEG_Z, Vec3::Y),
        (Vec3::X, Vec3::Y),
        (Vec3::NEG_X, Vec3::Z),
        (Vec3::Y, Vec3::Z),
        (Vec3::NEG_Y, Vec3::X),
    ] {
        cams.push(ortho(from, up, height));
    }
    // Perspective down each axis: the centre ray runs along the axis.
    cams.push(persp(Vec3::new(0.0, 0.0, 24.0), Vec3::ZERO, Vec3::Y, 40.0));
    cams.push(persp(Vec3::new(-30.0, 0.0, 0.0), Vec3::ZERO, Vec3::Y, 40.0));
    let mut corner_samples = 0;
    for volume in &volumes {
        for s in both_settings() {
            let frames = check_frames(
                "axis",
                volume,
                &ramp_tf(),
                &s,
                &cams,
                (w, h),
                &[8, 4, 5],
                &[1, 16],
            );
            corner_samples += frames.iter().map(|f| f.truth.corner_samples).sum::<u64>();
            assert!(frames.iter().all(|f| covered(&f.image) > 100));
        }
    }
    let volume = &volumes[0];
    assert!(
        corner_samples > 1000,
        "the case must put samples on cell corners: {corner_samples}"
    );
    // Closed form: with an opaque function an orthographic view down an
    // axis covers exactly the pixel centres inside the closed face
    // rectangle (the faces themselves included).
    let frames = check_frames(
        "axis opaque",
        volume,
        &opaque_tf(),
        &plain(),
        &cams[..1],
        (w, h),
        &[8],
        &[16],
    );
    // Pixel centres at x = 8 + 0.5 (i - 20), i = 0..41: 0 <= x <= 16 for
    // i = 4..=36 (33 columns); the same for y.
    assert_eq!(covered(&frames[0].image), 33 * 33);
}

/// Rays along a face diagonal and along the body diagonal: they cross two
/// or three cell faces at once.
#[test]
fn rays_along_face_and_body_diagonals() {
    let dims = UVec3::new(32, 32, 16);
    let d = 1.0 / 2f32.sqrt();
    let mut cams = vec![
        ortho(Vec3::new(d, d, 0.0), Vec3::Z, 48.0),
        ortho(Vec3::new(-d, 0.0, d), Vec3::Y, 48.0),
        ortho(Vec3::new(0.0, -d, -d), Vec3::X, 48.0),
        ortho(Vec3::ONE.normalize(), Vec3::Y, 48.0),
        ortho(-Vec3::ONE.normalize(), Vec3::Z, 48.0),
    ];
    // Perspective eyes on the diagonals: the centre ray runs along them.
    cams.push(persp(Vec3::new(20.0, 20.0, 0.0), Vec3::ZERO, Vec3::Z, 50.0));
    cams.push(persp(Vec3::splat(-15.0), Vec3::ZERO, Vec3::Y, 50.0));
    for volume in [blob(dims, 2), bands(dims, 12)] {
        for s in both_settings() {
            check_frames(
                "diagonal",
                &volume,
                &ramp_tf(),
                &s,
                &cams,
                (31, 31),
                &[8, 4],
                &[1, 16],
            );
        }
    }
}

/// Rays exactly in the planes of the volume's faces, and a hair outside.
#[test]
fn rays_grazing_the_faces() {
    let dims = UVec3::new(16, 12, 10);
    let volume = noise(dims, 3);
    // One pixel per voxel, pixel centres on integer x = 0..=16 and
    // y = 0..=12: the first and last column and row lie in the faces.
    let (w, h) = (dims.x + 1, dims.y + 1);
    let on_faces = ortho(Vec3::Z, Vec3::Y, h as f32);
    // Shifted by a thousandth of a voxel: the last column and the top row
    // now lie just outside.
    let shifted = Camera {
        target: Vec3::new(1e-3, 1e-3, 0.0),
        eye: on_faces.eye + Vec3::new(1e-3, 1e-3, 0.0),
        ..on_faces
    };
    let frames = check_frames(
        "grazing opaque",
        &volume,
        &opaque_tf(),
        &plain(),
        &[on_faces, shifted],
        (w, h),
        &[4, 16],
        &[1, 5],
    );
    assert_eq!(covered(&frames[0].image), (w * h) as usize);
    assert_eq!(covered(&frames[1].image), (dims.x * dims.y) as usize);
    for f in &frames {
        // Every covered pixel is exactly the opaque colour.
        for p in f.image.pixels.iter().filter(|p| p[3] > 0.0) {
            assert_eq!(*p, [1.0, 0.5, 0.25, 1.0]);
        }
    }
    // Perspective eyes in the planes of faces: a row of rays in each face.
    let cams = [
        persp(
            Vec3::new(8.0, 0.0, 30.0),
            Vec3::new(8.0, 0.0, 0.0),
            Vec3::Y,
            50.0,
        ),
        persp(
            Vec3::new(0.0, -6.0, 25.0),
            Vec3::new(0.0, -6.0, 0.0),
            Vec3::Y,
            60.0,
        ),
        persp(
            Vec3::new(-8.0, 6.0, -20.0),
            Vec3::new(-8.0, 6.0, 0.0),
            Vec3::Y,
            70.0,
        ),
        ortho(Vec3::X, Vec3::Y, h as f32),
    ];
    for s in both_settings() {
        check_frames(
            "grazing",
            &volume,
            &ramp_tf(),
            &s,
            &cams,
            (w, h),
            &[4, 16],
            &[1, 16],
        );
    }
}

/// Volumes one voxel thick along an axis, seen obliquely and edge on (rays
/// inside the slab run parallel to both its faces).
#[test]
fn dims_of_one_along_an_axis() {
    for dims in [
        UVec3::new(1, 12, 12),
        UVec3::new(12, 1, 12),
        UVec3::new(12, 12, 1),
        UVec3::new(1, 1, 12),
    ] {
        let volume = noise(dims, 4);
        let mut cams = orbit_both(dims, 3, 1.0);
        for (from, up) in [(Vec3::X, Vec3::Y), (Vec3::Y, Vec3::Z), (Vec3::Z, Vec3::Y)] {
            cams.push(ortho(from, up, 14.0));
        }
        for s in both_settings() {
            let frames = check_frames(
                &format!("dims {dims}"),
                &volume,
                &ramp_tf(),
                &s,
                &cams,
                (25, 25),
                &[1, 4, 16],
                &[1, 16],
            );
            assert!(frames.iter().any(|f| covered(&f.image) > 0), "{dims}");
        }
    }
}

/// A 1×1×1 volume: one voxel, one cell, every sample clamped to it.
#[test]
fn a_single_voxel_volume() {
    let dims = UVec3::ONE;
    let volume = volume_of(dims, |_| 180);
    let mut cams = orbit_both(dims, 4, 1.0);
    cams.push(ortho(Vec3::Z, Vec3::Y, 2.0));
    cams.push(persp(Vec3::new(0.0, 0.0, 1.5), Vec3::ZERO, Vec3::Y, 60.0));
    for s in both_settings() {
        let frames = check_frames(
            "1x1x1",
            &volume,
            &ramp_tf(),
            &s,
            &cams,
            (16, 16),
            &[1, 2, 16],
            &[1, 16],
        );
        assert!(frames.iter().all(|f| covered(&f.image) > 0));
    }
    // Closed form: an orthographic view 2 voxels high on 8×8 pixels puts 4×4
    // pixel centres (x = 0.125, 0.375, 0.625, 0.875) inside the voxel.
    let frames = check_frames(
        "1x1x1 opaque",
        &volume,
        &opaque_tf(),
        &plain(),
        &[ortho(Vec3::Z, Vec3::Y, 2.0)],
        (8, 8),
        &[1, 16],
        &[1, 8],
    );
    assert_eq!(covered(&frames[0].image), 16);
}

/// Cells larger than the whole volume: one partial cell holds everything.
/// A cell of 253 voxels has a 257-voxel block, past the kernel's float
/// index limit (256), so the integer index path runs in a normal build.
#[test]
fn cells_larger_than_the_volume() {
    let dims = UVec3::new(10, 7, 5);
    let volume = blob(dims, 5);
    let cams = orbit_both(dims, 3, 1.0);
    for s in both_settings() {
        let frames = check_frames(
            "cells > volume",
            &volume,
            &ramp_tf(),
            &s,
            &cams,
            (24, 24),
            &[16, 64, 3],
            &[1, 16],
        );
        assert!(frames.iter().all(|f| covered(&f.image) > 0));
    }
    let small = blob(UVec3::new(4, 3, 5), 6);
    let cams = orbit_both(small.dims(), 2, 1.0);
    check_frames(
        "cell 253",
        &small,
        &ramp_tf(),
        &both_settings()[0],
        &cams,
        (12, 12),
        &[253, 2],
        &[16],
    );
}

/// An all-opaque function: every ray stops at its first sample, with the
/// function's colour exactly, so coverage is the silhouette and the work is
/// one sample per ray.
#[test]
fn all_opaque_transfer_function() {
    let dims = UVec3::new(20, 17, 13);
    let volume = noise(dims, 7);
    let cams = orbit_both(dims, 4, 0.8);
    let unshaded = RenderSettings {
        shading: None,
        ..RenderSettings::default()
    };
    let frames = check_frames(
        "opaque",
        &volume,
        &opaque_tf(),
        &unshaded,
        &cams,
        (32, 32),
        &[8, 16],
        &[1, 16],
    );
    for f in &frames {
        assert_eq!(covered(&f.image) as u64, f.truth.rays);
        for p in &f.image.pixels {
            assert!(
                *p == [1.0, 0.5, 0.25, 1.0] || *p == [0.0, 0.0, 0.0, 0.0],
                "{p:?}"
            );
        }
        let m = f.stats.march;
        assert_eq!(m.samples, f.truth.rays, "one sample per ray");
        assert_eq!(m.samples_composited, f.truth.rays);
        assert_eq!(m.samples_skipped, 0);
    }
    // Shaded, and with early termination off: still opacity exactly 1.
    let shaded = RenderSettings {
        early_termination: 1.0,
        ..RenderSettings::default()
    };
    let frames = check_frames(
        "opaque shaded",
        &volume,
        &opaque_tf(),
        &shaded,
        &cams,
        (32, 32),
        &[8],
        &[16],
    );
    for f in &frames {
        assert_eq!(covered(&f.image) as u64, f.truth.rays);
        assert!(f.image.pixels.iter().all(|p| p[3] == 0.0 || p[3] == 1.0));
        assert_eq!(f.stats.march.samples, f.truth.lattice);
    }
}

/// An all-transparent function: the background everywhere, no sample taken,
/// no cell loaded, every lattice position leapt over.
#[test]
fn all_transparent_transfer_function() {
    let dims = UVec3::new(20, 17, 13);
    let volume = noise(dims, 8);
    let cams = orbit_both(dims, 4, 1.0);
    for s in both_settings() {
        let frames = check_frames(
            "transparent",
            &volume,
            &transparent_tf(),
            &s,
            &cams,
            (24, 24),
            &[8, 5],
            &[1, 16],
        );
        let bg = [s.background[0], s.background[1], s.background[2], 0.0];
        for f in &frames {
            assert!(f.image.pixels.iter().all(|p| *p == bg));
            let m = f.stats.march;
            assert_eq!(m.samples, 0);
            assert_eq!(m.segments, 0);
            assert_eq!(f.stats.cell_requests, 0);
            assert_eq!(m.samples_skipped, f.truth.lattice);
            assert!(f.truth.rays > 0);
        }
    }
}

/// A zero-width ramp (a step at 100) and a function whose every point sits
/// at one value: cells below the step are empty and never loaded, cells
/// reaching it are not, and the frames match the whole-volume render.
#[test]
fn zero_width_transfer_function_ramp() {
    let dims = UVec3::new(24, 24, 24);
    // Octants of constant 99, 100 and 101 and a noisy rest.
    let volume = volume_of(dims, |v| match (v.x < 12, v.y < 12, v.z < 12) {
        (true, true, true) => 99,
        (false, true, true) => 100,
        (true, false, true) => 101,
        _ => (mix(u64::from(v.x + 24 * v.y + 576 * v.z)) % 256) as u8,
    });
    let step = TransferFunction {
        opacity: vec![[0.0, 0.0], [100.0, 0.0], [100.0, 0.7], [255.0, 0.7]],
        color: vec![[0.0, 0.9, 0.6, 0.3], [255.0, 0.3, 0.6, 0.9]],
    };
    let point = TransferFunction {
        opacity: vec![[100.0, 0.0], [100.0, 0.5]],
        color: vec![[100.0, 1.0, 1.0, 1.0]],
    };
    let cams = orbit_both(dims, 3, 1.0);
    for tf in [&step, &point] {
        for s in both_settings() {
            check_frames(
                "zero-width ramp",
                &volume,
                tf,
                &s,
                &cams,
                (24, 24),
                &[4, 8],
                &[16],
            );
        }
        // Cells of 4 inside the 101 octant (footprint all 101) are not
        // empty, and the table gives 101 the step's upper opacity.
        let src: Arc<dyn CellSource> = Arc::new(VolumeSource::new(volume.clone(), 4, "s").unwrap());
        let r = FrameRenderer::new(src.clone(), tf, plain(), 16, 1 << 20).unwrap();
        let id = |c: UVec3| src.grid().id(c).0 as usize;
        assert!(
            !r.empty_mask()[id(UVec3::new(1, 4, 1))],
            "101 is above the step"
        );
        let lut = Lut::new(tf, 1.0);
        assert_eq!(lut.alpha(101.0), tf.opacity[tf.opacity.len() - 1][1]);
    }
    // The step inside the domain: 99 maps to exactly 0, so the 99 octant's
    // cells are empty, never loaded, and skipped.
    let src: Arc<dyn CellSource> = Arc::new(VolumeSource::new(volume.clone(), 4, "s").unwrap());
    let r = FrameRenderer::new(src.clone(), &step, plain(), 16, 1 << 20).unwrap();
    assert!(r.empty_mask()[src.grid().id(UVec3::new(1, 1, 1)).0 as usize]);
    assert_eq!(Lut::new(&step, 1.0).alpha(99.0), 0.0);
}

/// Extreme zoom in (a view a ten-thousandth of the volume wide) and out
/// (the volume a fraction of a pixel, or seen from 5000 radii away).
#[test]
fn extreme_zoom_in_and_out() {
    let dims = UVec3::new(24, 20, 16);
    let volume = blob(dims, 9);
    let (w, h) = (24u32, 24u32);
    for s in both_settings() {
        // In: every pixel's ray meets the volume near its centre.
        let cams = orbit_both(dims, 2, 1e4);
        let frames = check_frames(
            "zoom in",
            &volume,
            &ramp_tf(),
            &s,
            &cams,
            (w, h),
            &[8, 16],
            &[1, 16],
        );
        for f in &frames {
            assert_eq!(f.truth.rays, u64::from(w * h));
        }
        // Out: the orthographic volume spans ~0.02 pixel, so at most one
        // pixel centre can fall inside it.
        let cams = orbit_both(dims, 2, 1e-3);
        let frames = check_frames(
            "zoom out",
            &volume,
            &ramp_tf(),
            &s,
            &cams[..2],
            (w, h),
            &[8, 16],
            &[1, 16],
        );
        for f in &frames {
            assert!(f.truth.rays <= 1, "{}", f.truth.rays);
        }
        // Perspective from far away, framed to fit: a long way to the
        // first sample (k ~ 10^5), the same image whoever renders it.
        let far = ViewPath::Orbit {
            axis: Axis::Y,
            start_deg: 20.0,
            step_deg: 50.0,
            frames: 2,
            distance: 5000.0,
            elevation_deg: 10.0,
        };
        let cams = far.cameras_framed(
            dims,
            Vec3::ONE,
            Projection::Perspective,
            1.0,
            Framing::HalfExtent,
        );
        let frames = check_frames(
            "far eye",
            &volume,
            &ramp_tf(),
            &s,
            &cams,
            (w, h),
            &[8, 16],
            &[1, 16],
        );
        for f in &frames {
            assert!(covered(&f.image) > 50);
        }
        // Perspective at the widest field of view the framing allows.
        let cams = orbit_both(dims, 2, 1e-4);
        check_frames(
            "wide",
            &volume,
            &ramp_tf(),
            &s,
            &cams[2..],
            (w, h),
            &[8],
            &[16],
        );
    }
}

/// Very thin and very long volumes: rays cross hundreds of cells along one
/// axis and none along the others.
#[test]
fn very_thin_and_very_long_volumes() {
    for dims in [
        UVec3::new(256, 2, 2),
        UVec3::new(2, 2, 256),
        UVec3::new(1, 64, 64),
        UVec3::new(64, 1, 64),
    ] {
        let volume = noise(dims, 10);
        let mut cams = orbit_both(dims, 2, 1.0);
        // Along the long axis and across it.
        let long = if dims.x >= dims.z { Vec3::X } else { Vec3::Z };
        cams.push(ortho(long, Vec3::Y, 8.0));
        cams.push(ortho(Vec3::Y, long, dims.max_element() as f32));
        for s in both_settings() {
            let frames = check_frames(
                &format!("dims {dims}"),
                &volume,
                &ramp_tf(),
                &s,
                &cams,
                (32, 32),
                &[8, 16],
                &[16],
            );
            // The framing fits the longest axis, so a 2-voxel-thin side
            // may fall between pixel centres in some views, not in all.
            let seen = frames.iter().filter(|f| covered(&f.image) > 0).count();
            assert!(seen >= 3, "{dims}: {seen} frames show the volume");
        }
    }
    // Thin and long by spacing rather than by count: a slab of 48×48×2
    // voxels twelve times as deep as wide, and a rod of 8×8×16 voxels ten
    // times as long as wide (the step follows the smallest spacing).
    for (dims, spacing) in [
        (UVec3::new(48, 48, 2), Vec3::new(1.0, 1.0, 12.0)),
        (UVec3::new(8, 8, 16), Vec3::new(0.1, 0.1, 1.0)),
    ] {
        let data = noise(dims, 13).data().clone();
        let volume = Arc::new(Volume::new(dims, spacing, data).unwrap());
        let path = ViewPath::Orbit {
            axis: Axis::Y,
            start_deg: 13.0,
            step_deg: 71.0,
            frames: 2,
            distance: 2.3,
            elevation_deg: 27.0,
        };
        let mut cams = path.cameras_framed(
            dims,
            spacing,
            Projection::Orthographic,
            1.0,
            Framing::HalfExtent,
        );
        cams.extend(path.cameras_framed(
            dims,
            spacing,
            Projection::Perspective,
            1.0,
            Framing::HalfExtent,
        ));
        for s in both_settings() {
            let frames = check_frames(
                &format!("dims {dims} spacing {spacing}"),
                &volume,
                &ramp_tf(),
                &s,
                &cams,
                (24, 24),
                &[8, 3],
                &[16],
            );
            assert!(frames.iter().all(|f| covered(&f.image) > 0), "{dims}");
        }
    }
}

// ---------------------------------------------------------------------------
// The algorithms where the seed says they fail, on the simulated cluster.
// ---------------------------------------------------------------------------

/// The capsid scene, 40³ in cells of 8 (125 cells, most of them empty).
fn capsid() -> Arc<SceneSource> {
    Arc::new(SceneSource::new(make_scene("capsid", 40).unwrap(), 8).unwrap())
}

/// The capsid shell at `alpha` per voxel.
fn shell_tf(alpha: f32) -> TransferFunction {
    TransferFunction {
        opacity: vec![[0.0, 0.0], [40.0, 0.0], [128.0, alpha], [255.0, alpha]],
        color: vec![[0.0, 0.3, 0.5, 1.0], [255.0, 1.0, 1.0, 1.0]],
    }
}

/// Shaded trilinear at an early-termination threshold (1.0 = off, so
/// every cell of a ray's path is needed and fetch counts are exact).
fn shaded(threshold: f32) -> RenderSettings {
    RenderSettings {
        shading: Some(Shading::default()),
        early_termination: threshold,
        ..RenderSettings::default()
    }
}

fn keyframe(eye: [f32; 3], target: [f32; 3], frames: u32, jump: bool) -> Keyframe {
    Keyframe {
        eye,
        target,
        up: [0.0, 1.0, 0.0],
        frames,
        jump,
    }
}

/// A keyframe path with two abrupt jumps between smooth stretches.
fn jumpy_path(src: &SceneSource, projection: Projection) -> Vec<Camera> {
    let o = [0.0; 3];
    ViewPath::Keyframes {
        keys: vec![
            keyframe([0.3, 0.4, 2.4], o, 3, false),
            keyframe([0.9, 0.5, 2.2], o, 1, true),
            keyframe([-2.0, -0.9, -1.0], o, 3, false),
            keyframe([-2.2, -0.6, -0.4], o, 1, true),
            keyframe([1.8, 1.2, -1.1], o, 2, false),
            keyframe([1.5, 1.6, -1.2], o, 1, false),
        ],
    }
    .cameras_framed(
        src.grid().dims(),
        src.spacing(),
        projection,
        1.0,
        Framing::HalfExtent,
    )
}

/// Bytes the nodes count per prepared cell (f32 block plus bookkeeping).
fn cell_bytes(src: &SceneSource) -> u64 {
    let side = u64::from(src.grid().block_side());
    side * side * side * 4 + 256
}

/// The single-process frames.
fn truth(
    src: &Arc<SceneSource>,
    tf: &TransferFunction,
    s: &RenderSettings,
    cams: &[Camera],
    (w, h): (u32, u32),
) -> Vec<Image> {
    let r = FrameRenderer::new(src.clone(), tf, s.clone(), 16, 64 << 20).unwrap();
    cams.iter().map(|c| r.render(c, w, h).unwrap().0).collect()
}

/// A job planned for `nodes` virtual nodes and simulated on gigabit
/// Ethernet, with the directory invariants checked after every event when
/// `check`.
#[allow(clippy::too_many_arguments)]
fn simulate_job(
    src: &Arc<SceneSource>,
    tf: &TransferFunction,
    s: &RenderSettings,
    cams: &[Camera],
    (w, h): (u32, u32),
    tile: u32,
    nodes: u32,
    params: AlgoParams,
    check: bool,
) -> (Arc<JobPlan>, SimResult) {
    let ids: Vec<NodeId> = (0..nodes).map(NodeId).collect();
    let grid = src.grid();
    let job = ResolvedJob {
        name: "stability".into(),
        dataset: DatasetRef::Scene {
            name: "stability".into(),
            size: grid.dims().max_element(),
        },
        dims: grid.dims(),
        spacing: src.spacing(),
        tf: tf.clone(),
        settings: s.clone(),
        cameras: cams.to_vec(),
        width: w,
        height: h,
        tile_size: tile,
        cell_size: grid.cell_size(),
        params,
        transport: Transport::Grpc,
        out_of_core: false,
    };
    let plan = Arc::new(JobPlan::for_job(&job, src.as_ref(), &ids).unwrap());
    let config = SimConfig {
        network: NetworkConfig::preset("gige").unwrap(),
        cost: CostModel::default(),
        check_invariants: check,
        lanes: 1,
    };
    let result = simulate(plan.clone(), src.as_ref(), &config).unwrap();
    (plan, result)
}

fn assert_frames(result: &SimResult, want: &[Image], what: &str) {
    assert_eq!(result.images.len(), want.len(), "{what}");
    for (f, (a, b)) in result.images.iter().zip(want).enumerate() {
        assert!(
            a.bits() == b.bits(),
            "{what}: frame {f} differs from the single-process render"
        );
    }
}

/// The distinct non-empty cells the rays of `frames` over `regions` (tile
/// numbers of `stripes` or `tiles`) enter: a node's working set.
fn cells_entered(plan: &JobPlan, frames: &[u32], regions: &[u32], stripes: bool) -> Vec<CellId> {
    let traversal = Traversal::new(plan.grid, plan.empty.as_ref().clone());
    let assignment = if stripes { &plan.stripes } else { &plan.tiles };
    let mut cells = std::collections::BTreeSet::new();
    for &f in frames {
        let g = &plan.frames[f as usize];
        for &t in regions {
            for (x, y) in assignment.tiles[t as usize].pixels() {
                if let Some(setup) = g.ray(x, y) {
                    walk_cells(&setup, &traversal, g.dt, |id, _| {
                        cells.insert(id);
                    });
                }
            }
        }
    }
    cells.into_iter().collect()
}

/// Messages a node sent, of every kind.
fn messages(n: &paravol_common::sim::NodeReport) -> u64 {
    n.messages_sent.values().sum()
}

/// CellFlow on a keyframe path with abrupt jumps (§3.6: "not particularly
/// suited for rotations with large rotational steps"). A jump leaves the
/// padding, so the phase falls back to fetch-on-demand; the frames stay
/// exact and no phase fetches a cell twice.
#[test]
fn cellflow_on_a_path_with_abrupt_jumps() {
    let src = capsid();
    let tf = shell_tf(0.05);
    let s = shaded(0.97);
    let cams = jumpy_path(&src, Projection::Orthographic);
    let size = (32, 32);
    let want = truth(&src, &tf, &s, &cams, size);
    let per = cell_bytes(&src);
    for nodes in [1u32, 3, 8] {
        for cache_cells in [10_000u64, 12] {
            let params = AlgoParams {
                kind: SchedulerKind::CellFlow,
                frames_per_phase: 3,
                cache_bytes: cache_cells * per,
                ..AlgoParams::default()
            };
            let (plan, r) = simulate_job(&src, &tf, &s, &cams, size, 8, nodes, params, false);
            let what = format!("cellflow jumps, {nodes} nodes, cache {cache_cells} cells");
            assert_frames(&r, &want, &what);
            let jumps = plan.phases.iter().filter(|p| p.jump).count();
            assert_eq!(jumps, 2, "{what}: the path must jump twice");
            let demand: u64 = r.per_node.iter().map(|n| n.stats.demand_fetches).sum();
            assert!(
                demand > 0,
                "{what}: a jump must fall back to fetch-on-demand"
            );
            // A request costs at most NBRRQST, MISS, RQST and DATA.
            let asked: u64 = r.per_node.iter().map(|n| n.stats.cells.requested).sum();
            let sent: u64 = r.per_node.iter().map(messages).sum();
            assert!(
                sent <= 4 * asked,
                "{what}: {sent} messages for {asked} requests"
            );
            for n in &r.per_node {
                // Each phase asks for each cell of its padding (the cells its
                // stripes' rays enter) at most once, plus, below the padding
                // or after a jump, one fetch on demand per segment at most.
                let stripes = plan.stripes.tiles_of(NodeId(n.node));
                let padding: u64 = plan
                    .phases
                    .iter()
                    .map(|p| cells_entered(&plan, &p.frames, &stripes, true).len() as u64)
                    .sum();
                let st = &n.stats;
                let node = format!("{what}: node {}", n.node);
                assert!(
                    st.demand_fetches <= st.work.march.segments,
                    "{node}: {} demand fetches for {} segments",
                    st.demand_fetches,
                    st.work.march.segments
                );
                assert!(
                    st.cells.requested <= padding + st.demand_fetches,
                    "{node}: asked for {} cells; paddings {padding}, on demand {}",
                    st.cells.requested,
                    st.demand_fetches
                );
                if cache_cells > padding {
                    // A cache that holds the padding: the jump phases alone
                    // fetch, each cell once.
                    assert!(st.cells.requested <= padding, "{node}");
                }
            }
        }
    }
}

/// ActiveRay with a cache smaller than one frame's working set (§4.4.3:
/// thrashing, and more passes over the ray list), on 1, 2 and 8 nodes: it
/// completes (no deadlock), keeps the directory exact after every event,
/// never loses the last copy, and every fetch serves at least one segment.
#[test]
fn activeray_with_a_cache_below_one_frames_working_set() {
    let src = capsid();
    let tf = shell_tf(0.05);
    let s = shaded(0.97);
    let cams = jumpy_path(&src, Projection::Perspective);
    let size = (24, 24);
    let want = truth(&src, &tf, &s, &cams, size);
    let per = cell_bytes(&src);
    for nodes in [1u32, 2, 8] {
        for budget in [1u64, 3] {
            let params = AlgoParams {
                kind: SchedulerKind::ActiveRay,
                cache_bytes: budget * per,
                rays_per_chunk: 4,
                ..AlgoParams::default()
            };
            let (plan, r) = simulate_job(&src, &tf, &s, &cams, size, 6, nodes, params, true);
            let what = format!("activeray {nodes} nodes, cache {budget} cells");
            assert_frames(&r, &want, &what);
            for n in &r.per_node {
                let node = format!("{what}: node {}", n.node);
                let tiles = plan.tiles.tiles_of(NodeId(n.node));
                let sets: Vec<u64> = (0..cams.len() as u32)
                    .map(|f| cells_entered(&plan, &[f], &tiles, false).len() as u64)
                    .collect();
                let (least, most) = (sets.iter().min().unwrap(), sets.iter().max().unwrap());
                // The regime: every frame needs more cells than fit.
                assert!(budget < *least, "{node}: working sets {sets:?}");
                let st = &n.stats;
                // Every fetch serves at least one segment: the arrival is
                // pinned until the rays it woke have marched through it.
                assert!(
                    st.cells.requested <= st.work.march.segments,
                    "{node}: {} cells fetched for {} segments",
                    st.cells.requested,
                    st.work.march.segments
                );
                assert_eq!(
                    st.fetched_per_frame.iter().sum::<u64>(),
                    st.cells.requested_remote,
                    "{node}"
                );
                // The budget is soft: cells pinned for the rays they woke
                // and copies awaiting INV or RETURN-ACK stay, so a node may
                // hold up to one frame's working set beyond the budget, never
                // more.
                assert!(
                    st.cells.peak_bytes <= (budget + most) * per,
                    "{node}: held {} cells, budget {budget}, working set {most}",
                    st.cells.peak_bytes / per
                );
            }
            if nodes > 1 {
                let returned: u64 = r.per_node.iter().map(|n| n.stats.cells.returned_home).sum();
                let dinv: u64 = r
                    .per_node
                    .iter()
                    .map(|n| n.messages_sent[&MsgKind::Dinv])
                    .sum();
                assert!(
                    returned + dinv > 0,
                    "{what}: return-to-home or DINV must run"
                );
            }
        }
    }
}

/// RayFront across octant boundaries within one animation: the orbit turns
/// through 90° and 180°, so the front-to-back order changes and the frames
/// split into phases, each thrashless.
#[test]
fn rayfront_across_octant_boundaries() {
    let src = capsid();
    let tf = shell_tf(0.02);
    let s = shaded(1.0);
    // 72° to 192° in 8° steps: smooth (no jump), through 90° and 180°.
    let path = ViewPath::Orbit {
        axis: Axis::Y,
        start_deg: 72.0,
        step_deg: 8.0,
        frames: 16,
        distance: 2.2,
        elevation_deg: 20.0,
    };
    let cams = path.cameras_framed(
        src.grid().dims(),
        src.spacing(),
        Projection::Orthographic,
        1.0,
        Framing::HalfExtent,
    );
    let size = (32, 32);
    let want = truth(&src, &tf, &s, &cams, size);
    let per = cell_bytes(&src);
    for nodes in [1u32, 3, 8] {
        let params = AlgoParams {
            kind: SchedulerKind::RayFront,
            frames_per_phase: 10,
            prefetch_window: 2,
            cache_bytes: 6 * per,
            ..AlgoParams::default()
        };
        let (plan, r) = simulate_job(&src, &tf, &s, &cams, size, 8, nodes, params, false);
        let what = format!("rayfront octants, {nodes} nodes");
        assert_frames(&r, &want, &what);
        let orders: std::collections::HashSet<FtbOrder> =
            plan.phases.iter().filter_map(|p| p.order).collect();
        assert_eq!(orders.len(), 3, "{what}: three octants");
        assert!(plan.phases.iter().all(|p| !p.jump), "{what}: a smooth path");
        let longest = plan.phases.iter().map(|p| p.frames.len()).max().unwrap();
        assert!(longest >= 8, "{what}: phases of many frames");
        assert_rayfront_thrashless(&plan, &r, 6, &what);
    }
}

/// RayFront's promise with early termination off: cells fetched per phase
/// equal the distinct non-home cells the phase needs, exactly; each cell the
/// node's rays enter is activated exactly once per phase; a lone node loads
/// each FTBL cell it does not keep once per phase; and the cache never holds
/// more than `budget` cells plus the one arriving.
fn assert_rayfront_thrashless(plan: &JobPlan, r: &SimResult, budget: u64, what: &str) {
    let cell = {
        let side = u64::from(plan.grid.block_side());
        side * side * side * 4 + 256
    };
    for n in &r.per_node {
        let node = format!("{what}: node {}", n.node);
        let st = &n.stats;
        assert_eq!(st.fetched_per_phase, st.needed_per_phase, "{node}");
        let tiles = plan.tiles.tiles_of(NodeId(n.node));
        let entered: u64 = plan
            .phases
            .iter()
            .map(|p| cells_entered(plan, &p.frames, &tiles, false).len() as u64)
            .sum();
        assert_eq!(
            st.ray_list_passes, entered,
            "{node}: one activation per cell and phase"
        );
        if r.per_node.len() == 1 {
            assert_eq!(
                st.cells.loaded,
                st.ftbl_per_phase.iter().sum::<u64>(),
                "{node}"
            );
        }
        assert!(
            st.cells.peak_bytes <= (budget + 1) * cell,
            "{node}: held {} cells, budget {budget}",
            st.cells.peak_bytes / cell
        );
    }
}

/// RayFront in perspective with the eye inside the volume: rays leave the
/// eye's cell in every direction, the order is by distance from the eye's
/// cell, and phases split as the eye crosses cell slabs.
#[test]
fn rayfront_perspective_with_the_eye_inside() {
    let src = capsid();
    let tf = shell_tf(0.03);
    let s = shaded(1.0);
    let cams = ViewPath::Keyframes {
        keys: vec![
            keyframe([0.05, 0.02, 0.3], [0.0, 0.0, -1.0], 6, false),
            keyframe([-0.2, 0.1, 0.15], [0.3, -0.2, -1.0], 6, false),
            keyframe([-0.1, -0.25, -0.2], [0.9, 0.2, -0.6], 1, false),
        ],
    }
    .cameras_framed(
        src.grid().dims(),
        src.spacing(),
        Projection::Perspective,
        1.0,
        Framing::HalfExtent,
    );
    let size = (28, 28);
    let want = truth(&src, &tf, &s, &cams, size);
    let per = cell_bytes(&src);
    for nodes in [1u32, 4] {
        let params = AlgoParams {
            kind: SchedulerKind::RayFront,
            frames_per_phase: 10,
            prefetch_window: 1,
            cache_bytes: 3 * per,
            ..AlgoParams::default()
        };
        let (plan, r) = simulate_job(&src, &tf, &s, &cams, size, 7, nodes, params, false);
        let what = format!("rayfront eye inside, {nodes} nodes");
        assert_frames(&r, &want, &what);
        let dims = src.grid().dims().as_vec3();
        for g in &plan.frames {
            let e = g.voxel_eye();
            assert!(
                e.cmpgt(Vec3::ZERO).all() && e.cmplt(dims).all(),
                "{what}: eye {e}"
            );
        }
        let eyes: std::collections::HashSet<FtbOrder> =
            plan.phases.iter().filter_map(|p| p.order).collect();
        assert!(eyes.len() >= 3, "{what}: the eye must cross cell slabs");
        assert!(
            plan.phases.iter().any(|p| p.frames.len() >= 3),
            "{what}: phases of several frames"
        );
        assert_rayfront_thrashless(&plan, &r, 3, &what);
    }
}

/// RayFront with a cache of one cell (§5.2.3: "the latency of the requested
/// cell may not be completely hidden"): the window shrinks to nothing, the
/// node waits for every cell, and still fetches each once per phase.
#[test]
fn rayfront_with_a_cache_of_one_cell() {
    let src = capsid();
    let tf = shell_tf(0.02);
    let s = shaded(1.0);
    let path = ViewPath::Orbit {
        axis: Axis::Y,
        start_deg: 10.0,
        step_deg: 5.0,
        frames: 4,
        distance: 2.2,
        elevation_deg: 25.0,
    };
    for projection in [Projection::Orthographic, Projection::Perspective] {
        let cams = path.cameras_framed(
            src.grid().dims(),
            src.spacing(),
            projection,
            1.0,
            Framing::HalfExtent,
        );
        let size = (24, 24);
        let want = truth(&src, &tf, &s, &cams, size);
        let per = cell_bytes(&src);
        for nodes in [1u32, 3] {
            for window in [0u32, 4] {
                let params = AlgoParams {
                    kind: SchedulerKind::RayFront,
                    frames_per_phase: 2,
                    prefetch_window: window,
                    cache_bytes: per,
                    ..AlgoParams::default()
                };
                let (plan, r) = simulate_job(&src, &tf, &s, &cams, size, 8, nodes, params, false);
                let what = format!("rayfront one cell, {projection:?}, {nodes} nodes, W {window}");
                assert_frames(&r, &want, &what);
                assert_rayfront_thrashless(&plan, &r, 1, &what);
                let blocked: u64 = r.per_node.iter().map(|n| n.blocked_ns).sum();
                assert!(
                    nodes == 1 || blocked > 0,
                    "{what}: one cell cannot hide latency"
                );
            }
        }
    }
}

/// Every algorithm with an all-transparent function: the background, and
/// not one cell requested, loaded or sent.
#[test]
fn every_algorithm_with_an_all_transparent_function() {
    let src = capsid();
    let tf = transparent_tf();
    let s = RenderSettings {
        background: [0.2, 0.1, 0.0],
        ..shaded(0.97)
    };
    let cams = jumpy_path(&src, Projection::Orthographic);
    for kind in [
        SchedulerKind::RayFront,
        SchedulerKind::ActiveRay,
        SchedulerKind::CellFlow,
        SchedulerKind::Auto,
        SchedulerKind::Hilbert,
    ] {
        let params = AlgoParams {
            kind,
            cache_bytes: 4 * cell_bytes(&src),
            ..AlgoParams::default()
        };
        let (_, r) = simulate_job(&src, &tf, &s, &cams, (20, 20), 5, 3, params, true);
        for img in &r.images {
            assert!(
                img.pixels.iter().all(|p| *p == [0.2, 0.1, 0.0, 0.0]),
                "{kind:?}"
            );
        }
        assert_eq!(r.cell_loads, 0, "{kind:?}");
        for n in &r.per_node {
            assert_eq!(n.stats.cells.requested, 0, "{kind:?}");
            assert_eq!(n.stats.work.march.samples, 0, "{kind:?}");
            assert_eq!(messages(n), 0, "{kind:?}");
        }
    }
}

// ---------------------------------------------------------------------------
// NaN and infinite voxels: the documented rule is rejection at load.
// ---------------------------------------------------------------------------

/// The non-finite values, with how an error prints them.
const NON_FINITE: [(f32, &str); 4] = [
    (f32::NAN, "NaN"),
    (f32::INFINITY, "inf"),
    (f32::NEG_INFINITY, "-inf"),
    (-f32::NAN, "NaN"),
];

/// An f32 volume built in memory with a NaN or an infinity anywhere is
/// refused by `Volume::new` with an error naming the voxel, never a panic
/// (rule: ARCHITECTURE.md "Bad input"; `volume.rs` module docs).
#[test]
fn nan_and_inf_voxels_are_rejected_when_a_volume_is_built() {
    let dims = UVec3::new(5, 4, 3);
    let n = voxel_count(dims);
    for (bad, shown) in NON_FINITE {
        for index in [0, 1, 27, n - 1] {
            let mut data = vec![0.5f32; n];
            data[index] = bad;
            let err = Volume::new(dims, Vec3::ONE, VoxelData::F32(data)).unwrap_err();
            let (x, y, z) = (index % 5, index / 5 % 4, index / 20);
            assert_eq!(
                err.to_string(),
                format!(
                    "voxel {index} (x {x}, y {y}, z {z}) is {shown}: NaN and infinite voxels are rejected"
                )
            );
        }
        // The first offender is named when there are several.
        let mut data = vec![0.5f32; n];
        data[40] = bad;
        data[7] = f32::INFINITY;
        let err = Volume::new(dims, Vec3::ONE, VoxelData::F32(data)).unwrap_err();
        assert!(err.to_string().starts_with("voxel 7 "), "{err}");
    }
    // Finite extremes are accepted: the rule is about NaN and infinity.
    let extremes = [
        -0.0,
        f32::MIN_POSITIVE / 2.0,
        f32::MAX,
        -f32::MAX,
        1e38,
        -1e-38,
    ];
    let mut data = vec![0.0f32; n];
    data[..extremes.len()].copy_from_slice(&extremes);
    Volume::new(dims, Vec3::ONE, VoxelData::F32(data)).unwrap();
}

/// The readers take the same path: a raw f32 file with a NaN, or an f64
/// file whose value overflows f32 to infinity, is refused naming the file.
#[test]
fn nan_and_inf_voxels_are_rejected_by_the_readers() {
    let sidecar = br#"{"dims": [2, 2, 1], "dtype": "f32"}"#;
    for (bad, shown) in NON_FINITE {
        let bytes: Vec<u8> = [1.0f32, bad, 2.0, 3.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let len = bytes.len() as u64;
        let err = paravol_common::format::decode_raw(
            sidecar,
            "v.json",
            bytes.as_slice(),
            "v.raw",
            Some(len),
        )
        .unwrap_err();
        assert_eq!(
            err.to_string(),
            format!(
                "v.raw: voxel 1 (x 1, y 0, z 0) is {shown}: NaN and infinite voxels are rejected"
            )
        );
    }
    let bytes: Vec<u8> = [0.0f64, 0.0, 0.0, 1e300]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let err = paravol_common::format::decode_raw(
        br#"{"dims": [2, 2, 1], "dtype": "f64"}"#,
        "w.json",
        bytes.as_slice(),
        "w.raw",
        None,
    )
    .unwrap_err();
    assert!(
        err.to_string()
            .starts_with("w.raw: voxel 3 (x 1, y 1, z 0) is inf"),
        "{err}"
    );
}

/// A source that hands out a NaN although `Volume::new` forbids it (a
/// buggy procedural source, say).
#[derive(Debug)]
struct Poisoned {
    inner: VolumeSource,
    bad: f32,
}

impl CellSource for Poisoned {
    fn grid(&self) -> paravol_common::cell::CellGrid {
        self.inner.grid()
    }
    fn voxel_type(&self) -> paravol_common::volume::VoxelType {
        self.inner.voxel_type()
    }
    fn spacing(&self) -> Vec3 {
        self.inner.spacing()
    }
    fn cell_range(&self, id: CellId) -> paravol_common::volume::ValueRange {
        self.inner.cell_range(id)
    }
    fn load_cell(
        &self,
        id: CellId,
    ) -> Result<paravol_common::cell::CellData, paravol_common::source::SourceError> {
        let mut cell = self.inner.load_cell(id)?;
        if id.0 == 1
            && let VoxelData::F32(v) = &mut cell.voxels
        {
            v[5] = self.bad;
        }
        Ok(cell)
    }
    fn describe(&self) -> String {
        "poisoned".into()
    }
}

/// The store writer checks every cell again, so a source that breaks the
/// rule cannot get a NaN or an infinity onto disk; no file is left behind.
#[test]
fn nan_and_inf_voxels_never_reach_the_store() {
    let dims = UVec3::new(8, 4, 4);
    let data: Vec<f32> = (0..voxel_count(dims)).map(|i| i as f32 * 0.25).collect();
    let volume = Arc::new(Volume::new(dims, Vec3::ONE, VoxelData::F32(data)).unwrap());
    let dir = std::env::temp_dir();
    for (bad, shown) in NON_FINITE {
        let source = Poisoned {
            inner: VolumeSource::new(volume.clone(), 4, "f").unwrap(),
            bad,
        };
        let path = dir.join(format!(
            "paravol-stability-{}-{shown}.pvs",
            std::process::id()
        ));
        let err = paravol_common::store::write_store(&source, &path, &mut |_, _| {}).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("cell 1: block voxel 5 is") && text.contains(shown),
            "{text}"
        );
        assert!(
            text.contains("NaN and infinite voxels are rejected"),
            "{text}"
        );
        assert!(!path.exists(), "a failed write leaves no store");
    }
}

/// Large finite voxels render finite pixels, bit-identical to the
/// whole-volume render: neighbour differences up to 2.5·10^38 stay finite in
/// the one `lerp` and in the central differences (see docs/stability.md for
/// what happens nearer f32::MAX).
#[test]
fn large_finite_voxels_render_finite_pixels() {
    let dims = UVec3::new(12, 10, 8);
    let n = voxel_count(dims);
    let data: Vec<f32> = (0..n)
        .map(|i| match mix(i as u64) % 4 {
            0 => 1e38,
            1 => -1e38,
            2 => 0.0,
            _ => 1.5e38,
        })
        .collect();
    let volume = Arc::new(Volume::new(dims, Vec3::ONE, VoxelData::F32(data)).unwrap());
    let tf = TransferFunction {
        opacity: vec![[-1e38, 0.0], [0.0, 0.2], [1e38, 0.6]],
        color: vec![[-1e38, 1.0, 0.0, 0.0], [1e38, 0.0, 1.0, 0.0]],
    };
    let cams = orbit_both(dims, 2, 1.0);
    for s in both_settings() {
        let frames = check_frames(
            "large values",
            &volume,
            &tf,
            &s,
            &cams,
            (20, 20),
            &[4, 16],
            &[16],
        );
        for f in &frames {
            assert!(
                f.image
                    .pixels
                    .iter()
                    .all(|p| p.iter().all(|c| c.is_finite()))
            );
            assert!(covered(&f.image) > 0);
        }
    }
}

/// Issue 12: the `quantised` quality (quantised normals through a per-frame
/// table, cached per thread and per process) renders the same bits for
/// every scheduler, node count, cache size, cell size and thread count,
/// over frames interleaved in phases (more frames than a thread caches
/// tables for).
#[test]
fn i12_quantised_quality_is_the_same_everywhere() {
    let tf = shell_tf(0.05);
    let s = RenderSettings {
        quality: Quality::Quantised,
        ..shaded(0.97)
    };
    let src = capsid();
    let cams = jumpy_path(&src, Projection::Perspective);
    let size = (32, 32);
    let want = truth(&src, &tf, &s, &cams, size);
    let exact = truth(&src, &tf, &shaded(0.97), &cams, size);
    assert!(want.iter().zip(&exact).any(|(a, b)| a.bits() != b.bits()));
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        for cell in [8, 13] {
            let other =
                Arc::new(SceneSource::new(make_scene("capsid", 40).unwrap(), cell).unwrap());
            for (tile, cache) in [(16, 64 << 20), (5, 1 << 20)] {
                let r = FrameRenderer::new(other.clone(), &tf, s.clone(), tile, cache).unwrap();
                for (f, cam) in cams.iter().enumerate() {
                    let img = pool.install(|| r.render(cam, size.0, size.1).unwrap().0);
                    assert!(
                        img.bits() == want[f].bits(),
                        "{threads} threads, cell {cell}, tile {tile}: frame {f}"
                    );
                }
            }
        }
    }
    let per = cell_bytes(&src) * 9;
    for kind in [
        SchedulerKind::CellFlow,
        SchedulerKind::ActiveRay,
        SchedulerKind::RayFront,
        SchedulerKind::Scanline,
        SchedulerKind::Hilbert,
    ] {
        for nodes in [1u32, 3] {
            for cache_cells in [10_000u64, 12] {
                let params = AlgoParams {
                    kind,
                    frames_per_phase: 6,
                    cache_bytes: cache_cells * per,
                    ..AlgoParams::default()
                };
                let (_, r) = simulate_job(&src, &tf, &s, &cams, size, 8, nodes, params, false);
                let what = format!("quantised, {kind:?}, {nodes} nodes, cache {cache_cells} cells");
                assert_frames(&r, &want, &what);
            }
        }
    }
}
