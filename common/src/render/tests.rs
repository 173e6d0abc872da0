//! Renderer tests: determinism across execution parameters, agreement with
//! whole-volume sampling, analytic volumes, convergence and empty cells.

use std::sync::Arc;

use glam::{UVec3, Vec3};

use super::reference::render_reference;
use super::sample::{Interp, sample_volume};
use super::shading::{FrameShading, Shading};
use super::*;
use crate::camera::{Axis, Projection, ViewPath};
use crate::image::compare;
use crate::scene::{SceneSource, make_scene, scene_volume};
use crate::source::VolumeSource;
use crate::tf::preset;
use crate::volume::{ValueRange, Volume, VoxelData, voxel_count};

fn cameras(dims: UVec3, projection: Projection, n: u32) -> Vec<Camera> {
    let path = ViewPath::Orbit {
        axis: Axis::Y,
        start_deg: 17.0,
        step_deg: 41.0,
        frames: n,
        distance: 2.2,
        elevation_deg: 23.0,
    };
    path.cameras(dims, Vec3::ONE, projection, 1.0)
}

fn settings(interp: Interp, shaded: bool) -> RenderSettings {
    RenderSettings {
        interp,
        shading: shaded.then(Shading::default),
        // Terminates some rays early so that path is exercised too.
        early_termination: 0.95,
        ..RenderSettings::default()
    }
}

/// A deliberately simple renderer: every sample of every ray read from the
/// whole volume, no cells, no skipping. It defines what the cell renderer
/// must reproduce bit for bit.
fn render_whole_volume(
    volume: &Volume,
    tf: &TransferFunction,
    settings: &RenderSettings,
    camera: &Camera,
    width: u32,
    height: u32,
) -> Image {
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
    let table = shade
        .as_ref()
        .filter(|_| settings.quality == Quality::Quantised)
        .map(super::normals::ShadeTable::new);
    let threshold = settings.kernel_threshold();
    let bg = Vec3::from(settings.background);
    let mut img = Image::new(width, height, [0.0; 4]);
    for y in 0..height {
        for x in 0..width {
            let mut ray = RayState::default();
            if let Some(setup) = geometry.ray(x, y) {
                for k in setup.k_first..setup.k_end {
                    let pos = setup.position(k, geometry.dt);
                    let r = sample_volume(volume, pos, settings.interp, shade.is_some());
                    let e = if settings.quality != Quality::Exact
                        && settings.interp == Interp::Trilinear
                    {
                        classified_whole_volume(volume, &lut, pos).to_array()
                    } else {
                        lut.lookup(r.x)
                    };
                    if e[3] <= 0.0 {
                        continue;
                    }
                    let base = Vec3::new(e[0], e[1], e[2]);
                    let g = Vec3::new(r.y, r.z, r.w);
                    let c = match (&table, &shade) {
                        (Some(t), _) if settings.interp == Interp::Trilinear => {
                            // The gradient of the voxel nearest the sample.
                            let (i, f) = super::sample::split(pos);
                            let near = glam::BVec3::new(f.x >= 0.5, f.y >= 0.5, f.z >= 0.5);
                            let v =
                                i + glam::IVec3::select(near, glam::IVec3::ONE, glam::IVec3::ZERO);
                            let r = sample_volume(volume, v.as_vec3() + 0.5, Interp::Nearest, true);
                            t.shade(base, Vec3::new(r.y, r.z, r.w))
                        }
                        (Some(t), _) => t.shade(base, g),
                        (None, Some(s)) => s.shade(base, g),
                        (None, None) => base,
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
    img
}

/// The definition of [`Quality::Preclassified`]'s classification: the
/// trilinear interpolation of the table at the eight voxels around `pos`.
fn classified_whole_volume(volume: &Volume, lut: &Lut, pos: Vec3) -> glam::Vec4 {
    let (i, f) = super::sample::split(pos);
    super::sample::trilinear(
        |dx, dy, dz| {
            let v = i + glam::IVec3::new(dx as i32, dy as i32, dz as i32);
            lut.lookup_vec4(volume.value_clamped(i64::from(v.x), i64::from(v.y), i64::from(v.z)))
        },
        f,
    )
}

fn render_with(
    source: Arc<dyn CellSource>,
    tf: &TransferFunction,
    s: &RenderSettings,
    tile: u32,
    cam: &Camera,
    w: u32,
    h: u32,
) -> Image {
    let r = FrameRenderer::new(source, tf, s.clone(), tile, 64 << 20).unwrap();
    r.render(cam, w, h).unwrap().0
}

/// A scene, its volume, a transfer function and an image size, to be
/// rendered through cells and tiles of many sizes.
struct Split<'a> {
    scene: &'a Arc<dyn crate::scene::Scene>,
    volume: &'a Arc<Volume>,
    tf: &'a TransferFunction,
    size: (u32, u32),
}

impl Split<'_> {
    /// Renders view `cam` with settings `s` through cells of each size in `cells` and
    /// tiles of 1, 7, 16 and 64 pixels, from the scene (even tile sizes)
    /// and from its volume (odd ones), and checks every frame equals
    /// `truth` bit for bit.
    fn assert_every_split_renders(
        &self,
        cam: &Camera,
        truth: &Image,
        s: &RenderSettings,
        cells: &[u32],
        what: &str,
    ) {
        let (w, h) = self.size;
        for &cell in cells {
            let from_scene: Arc<dyn CellSource> =
                Arc::new(SceneSource::new(self.scene.clone(), cell).unwrap());
            let from_volume: Arc<dyn CellSource> =
                Arc::new(VolumeSource::new(self.volume.clone(), cell, "v").unwrap());
            for tile in [1, 7, 16, 64] {
                let src = if tile % 2 == 0 {
                    &from_scene
                } else {
                    &from_volume
                };
                let img = render_with(src.clone(), self.tf, s, tile, cam, w, h);
                assert_eq!(img.bits(), truth.bits(), "{what} cell {cell} tile {tile}");
            }
        }
    }
}

/// Determinism: the same frames bit for bit for tile sizes 1, 7, 16, 64 and
/// cell sizes 8, 16, 32, 13, nearest and trilinear, shaded and not, both
/// projections; and all of them equal the whole-volume renderer.
#[test]
fn frames_do_not_depend_on_tile_or_cell_size() {
    let scene = make_scene("capsid", 40).unwrap();
    let volume = Arc::new(scene_volume(scene.as_ref()));
    let tf = preset("capsid", ValueRange::new(0.0, 255.0)).unwrap();
    // Stronger opacity so shading and early termination matter.
    let tf = TransferFunction {
        opacity: tf
            .opacity
            .iter()
            .map(|p| [p[0], (p[1] * 30.0).min(1.0)])
            .collect(),
        ..tf
    };
    let (w, h) = (37, 29);
    let split = Split {
        scene: &scene,
        volume: &volume,
        tf: &tf,
        size: (w, h),
    };
    for projection in [Projection::Orthographic, Projection::Perspective] {
        for cam in cameras(volume.dims(), projection, 2) {
            for interp in [Interp::Nearest, Interp::Trilinear] {
                for shaded in [false, true] {
                    let s = settings(interp, shaded);
                    let truth = render_whole_volume(&volume, &tf, &s, &cam, w, h);
                    assert!(
                        truth.pixels.iter().any(|p| p[3] > 0.1),
                        "the view must show something"
                    );
                    let what = format!("{projection:?} {interp:?} shaded {shaded}");
                    split.assert_every_split_renders(&cam, &truth, &s, &[8, 16, 32, 13], &what);
                }
            }
        }
    }
}

/// Each quality setting is deterministic: the same frames bit for bit for
/// tile sizes 1, 7, 16, 64 and cell sizes 8, 13, 32, from a scene or a
/// volume, both projections, shaded or not, and they equal the setting's
/// whole-volume definition; preclassified differs from exact, except with
/// nearest sampling, where it is the same image; quantised is preclassified
/// where nothing is shaded and differs from it where something is.
#[test]
fn i12_quality_settings_do_not_depend_on_tile_or_cell_size() {
    let scene = make_scene("capsid", 36).unwrap();
    let volume = Arc::new(scene_volume(scene.as_ref()));
    let tf = preset("capsid", ValueRange::new(0.0, 255.0)).unwrap();
    let tf = TransferFunction {
        opacity: tf
            .opacity
            .iter()
            .map(|p| [p[0], (p[1] * 30.0).min(1.0)])
            .collect(),
        ..tf
    };
    let (w, h) = (33, 27);
    let split = Split {
        scene: &scene,
        volume: &volume,
        tf: &tf,
        size: (w, h),
    };
    for projection in [Projection::Orthographic, Projection::Perspective] {
        let cam = cameras(volume.dims(), projection, 1)[0];
        for (interp, shaded) in [
            (Interp::Trilinear, true),
            (Interp::Trilinear, false),
            (Interp::Nearest, true),
        ] {
            let exact = settings(interp, shaded);
            let exact_truth = render_whole_volume(&volume, &tf, &exact, &cam, w, h);
            let mut pre_truth = None;
            for quality in [Quality::Preclassified, Quality::Quantised] {
                let s = RenderSettings {
                    quality,
                    ..exact.clone()
                };
                let truth = render_whole_volume(&volume, &tf, &s, &cam, w, h);
                assert!(truth.pixels.iter().any(|p| p[3] > 0.1));
                if quality == Quality::Preclassified && interp == Interp::Nearest {
                    assert_eq!(truth.bits(), exact_truth.bits());
                } else {
                    assert_ne!(truth.bits(), exact_truth.bits(), "{projection:?} {shaded}");
                    let e = compare(&truth, &exact_truth).unwrap();
                    // A small volume, a dense function: nearest-voxel normals
                    // (quantised) cost a few dB more than preclassification alone.
                    let bound = if quality == Quality::Quantised {
                        26.0
                    } else {
                        30.0
                    };
                    assert!(
                        e.psnr_db > bound,
                        "{quality:?} is {:.1} dB from exact",
                        e.psnr_db
                    );
                }
                match &pre_truth {
                    None => pre_truth = Some(truth.clone()),
                    Some(pre) if shaded => assert_ne!(truth.bits(), pre.bits()),
                    Some(pre) => assert_eq!(truth.bits(), pre.bits()),
                }
                let what = format!("{quality:?} {projection:?} {interp:?} shaded {shaded}");
                split.assert_every_split_renders(&cam, &truth, &s, &[8, 13, 32], &what);
            }
        }
    }
}

/// Early termination at 1.0 is off: the result equals a huge threshold.
#[test]
fn early_termination_of_one_is_off() {
    let s = RenderSettings {
        early_termination: 1.0,
        ..RenderSettings::default()
    };
    assert_eq!(s.kernel_threshold(), f32::INFINITY);
}

fn constant_volume(dims: UVec3, value: u8) -> Arc<Volume> {
    Arc::new(
        Volume::new(
            dims,
            Vec3::ONE,
            VoxelData::U8(vec![value; voxel_count(dims)]),
        )
        .unwrap(),
    )
}

/// A constant-density slab: opacity along a ray of length L is
/// `1 - exp(-sigma L)` with `sigma = -ln(1 - a)`, within one sample.
#[test]
fn constant_slab_matches_beer_lambert() {
    let dims = UVec3::new(24, 24, 64);
    let vol = constant_volume(dims, 200);
    let a = 0.02f32;
    let tf = TransferFunction {
        opacity: vec![[0.0, a], [255.0, a]],
        color: vec![[0.0, 1.0, 1.0, 1.0]],
    };
    let sigma = -(1.0 - f64::from(a)).ln();
    for step in [1.0f32, 0.5, 0.25] {
        let s = RenderSettings {
            step_voxels: step,
            shading: None,
            early_termination: 1.0,
            ..RenderSettings::default()
        };
        // Looking straight down z: the path length is the depth, 64 voxels.
        let cam = Camera {
            projection: Projection::Orthographic,
            eye: Vec3::new(0.0, 0.0, 100.0),
            target: Vec3::ZERO,
            up: Vec3::Y,
            fov_y_deg: 30.0,
            ortho_height: 16.0,
        };
        let src: Arc<dyn CellSource> =
            Arc::new(VolumeSource::new(vol.clone(), 16, "slab").unwrap());
        let img = render_with(src, &tf, &s, 16, &cam, 8, 8);
        let length = 64.0f64;
        let want = 1.0 - (-sigma * length).exp();
        // One sample more or less changes the opacity by at most this.
        let dt = f64::from(step);
        let tolerance = (-sigma * (length - dt)).exp() - (-sigma * length).exp() + 1e-5;
        for p in &img.pixels {
            let got = f64::from(p[3]);
            assert!(
                (got - want).abs() <= tolerance,
                "step {step}: alpha {got} vs {want} ± {tolerance}"
            );
            // White, unshaded, over black: colour equals opacity.
            assert!((f64::from(p[0]) - got).abs() < 1e-5);
        }
    }
}

/// A sphere's silhouette covers pi r^2 pixels within one ring of pixels.
#[test]
fn sphere_silhouette_area() {
    let n = 64u32;
    let radius = 20.0f32;
    let centre = Vec3::splat(n as f32 * 0.5);
    let data: Vec<u8> = (0..voxel_count(UVec3::splat(n)))
        .map(|i| {
            let (x, y, z) = (i as u32 % n, (i as u32 / n) % n, i as u32 / (n * n));
            let p = UVec3::new(x, y, z).as_vec3() + 0.5;
            if p.distance(centre) <= radius { 255 } else { 0 }
        })
        .collect();
    let vol = Arc::new(Volume::new(UVec3::splat(n), Vec3::ONE, VoxelData::U8(data)).unwrap());
    let tf = TransferFunction {
        opacity: vec![[0.0, 0.0], [127.0, 0.0], [128.0, 1.0]],
        color: vec![[0.0, 1.0, 1.0, 1.0]],
    };
    let s = RenderSettings {
        shading: None,
        step_voxels: 0.25,
        ..RenderSettings::default()
    };
    // One pixel per voxel: the view is n voxels high.
    let cam = Camera {
        projection: Projection::Orthographic,
        eye: Vec3::new(0.3, 0.2, 100.0),
        target: Vec3::ZERO,
        up: Vec3::Y,
        fov_y_deg: 30.0,
        ortho_height: n as f32,
    };
    let src: Arc<dyn CellSource> = Arc::new(VolumeSource::new(vol, 16, "sphere").unwrap());
    let img = render_with(src, &tf, &s, 16, &cam, n, n);
    let covered = img.pixels.iter().filter(|p| p[3] > 0.5).count() as f64;
    let r = f64::from(radius);
    let area = std::f64::consts::PI * r * r;
    let ring = 2.0 * std::f64::consts::PI * r;
    assert!(
        (covered - area).abs() <= ring,
        "covered {covered} vs {area:.1} ± {ring:.1}"
    );
}

/// Error against the reference falls as the step shrinks.
#[test]
fn error_falls_as_the_step_shrinks() {
    let scene = make_scene("simple", 48).unwrap();
    let src: Arc<dyn CellSource> = Arc::new(SceneSource::new(scene.clone(), 16).unwrap());
    let tf = TransferFunction {
        opacity: vec![[0.0, 0.0], [40.0, 0.0], [128.0, 0.08], [255.0, 0.08]],
        ..scene.preset()
    };
    let cam = cameras(UVec3::splat(48), Projection::Orthographic, 1)[0];
    let base = RenderSettings {
        early_termination: 1.0,
        ..RenderSettings::default()
    };
    let reference = render_reference(src.as_ref(), &tf, &base, &cam, 48, 48, 1.0 / 16.0).unwrap();
    let mut last = 0.0;
    for step in [2.0f32, 1.0, 0.5, 0.25] {
        let s = RenderSettings {
            step_voxels: step,
            ..base.clone()
        };
        let img = render_with(src.clone(), &tf, &s, 16, &cam, 48, 48);
        let e = compare(&img, &reference).unwrap();
        assert!(
            e.psnr_db > last,
            "step {step}: {:.2} dB is not above {last:.2} dB",
            e.psnr_db
        );
        last = e.psnr_db;
    }
    assert!(last > 40.0, "finest step reaches only {last:.2} dB");
}

/// A transfer function that makes everything transparent renders the
/// background without touching a single voxel.
#[test]
fn transparent_tf_touches_no_voxel() {
    let scene = make_scene("capsid", 64).unwrap();
    let src: Arc<dyn CellSource> = Arc::new(SceneSource::new(scene, 16).unwrap());
    let tf = TransferFunction {
        opacity: vec![[0.0, 0.0], [255.0, 0.0]],
        color: vec![[0.0, 1.0, 1.0, 1.0]],
    };
    let s = RenderSettings {
        background: [0.1, 0.2, 0.3],
        ..RenderSettings::default()
    };
    let r = FrameRenderer::new(src, &tf, s, 16, 64 << 20).unwrap();
    let cam = cameras(UVec3::splat(64), Projection::Perspective, 1)[0];
    let (img, stats) = r.render(&cam, 32, 32).unwrap();
    assert_eq!(stats.march.samples, 0);
    assert!(stats.march.samples_skipped > 0);
    assert_eq!(r.cache_stats().loads, 0, "no cell may be made or loaded");
    assert!(r.empty_mask().iter().all(|e| *e));
    assert!(img.pixels.iter().all(|p| *p == [0.1, 0.2, 0.3, 0.0]));
}

/// A source that records which cells were loaded.
#[derive(Debug)]
struct Recording {
    inner: Arc<dyn CellSource>,
    loaded: std::sync::Mutex<std::collections::BTreeSet<CellId>>,
}

impl CellSource for Recording {
    fn grid(&self) -> crate::cell::CellGrid {
        self.inner.grid()
    }
    fn voxel_type(&self) -> crate::volume::VoxelType {
        self.inner.voxel_type()
    }
    fn spacing(&self) -> Vec3 {
        self.inner.spacing()
    }
    fn cell_range(&self, id: CellId) -> ValueRange {
        self.inner.cell_range(id)
    }
    fn load_cell(&self, id: CellId) -> Result<crate::cell::CellData, crate::source::SourceError> {
        self.loaded.lock().unwrap().insert(id);
        self.inner.load_cell(id)
    }
    fn describe(&self) -> String {
        self.inner.describe()
    }
}

/// Empty-cell skipping is exact: the cells the transfer function empties are
/// never loaded.
#[test]
fn only_non_empty_cells_are_loaded() {
    let scene = make_scene("capsid", 128).unwrap();
    let inner: Arc<dyn CellSource> = Arc::new(SceneSource::new(scene.clone(), 8).unwrap());
    let recording = Arc::new(Recording {
        inner,
        loaded: Default::default(),
    });
    let tf = scene.preset();
    let r = FrameRenderer::new(
        recording.clone(),
        &tf,
        RenderSettings::default(),
        16,
        1 << 30,
    )
    .unwrap();
    let cam = cameras(UVec3::splat(128), Projection::Orthographic, 1)[0];
    let (_, stats) = r.render(&cam, 64, 64).unwrap();
    let loaded = recording.loaded.lock().unwrap().clone();
    assert!(!loaded.is_empty());
    for id in &loaded {
        assert!(
            !r.empty_mask()[id.0 as usize],
            "{id} is empty but was loaded"
        );
    }
    assert!(stats.march.empty_segments > 0);
    // The capsid is hollow: most cells are empty.
    let non_empty = r.empty_mask().iter().filter(|e| !**e).count();
    assert!(non_empty * 2 < r.empty_mask().len(), "{non_empty}");
}

/// Labels 0, 1, 2: a ball of 1 holding a ball of 2.
fn label_volume(n: u32) -> Arc<Volume> {
    let centre = Vec3::splat(n as f32 * 0.5);
    let data: Vec<u8> = (0..voxel_count(UVec3::splat(n)))
        .map(|i| {
            let (x, y, z) = (i as u32 % n, (i as u32 / n) % n, i as u32 / (n * n));
            let d = (UVec3::new(x, y, z).as_vec3() + 0.5).distance(centre);
            if d <= n as f32 * 0.2 {
                2
            } else if d <= n as f32 * 0.4 {
                1
            } else {
                0
            }
        })
        .collect();
    Arc::new(Volume::new(UVec3::splat(n), Vec3::ONE, VoxelData::U8(data)).unwrap())
}

/// Issue 12: on a label map with steps at 1 and 2 the quantised quality agrees
/// with the f64 reference on the same lattice (the table interpolated
/// across the steps and gave about 22 dB).
#[test]
fn i12_label_map_matches_the_reference() {
    let n = 32;
    let vol = label_volume(n);
    let tf = TransferFunction {
        opacity: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 0.05], [2.0, 0.05], [2.0, 0.3]],
        color: vec![
            [0.0, 0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 0.6, 0.2],
            [2.0, 1.0, 0.6, 0.2],
            [2.0, 0.2, 0.4, 1.0],
        ],
    };
    // The reference samples trilinearly; so does the quantised path here.
    for shaded in [false, true] {
        let s = RenderSettings {
            early_termination: 1.0,
            ..settings(Interp::Trilinear, shaded)
        };
        for cam in cameras(UVec3::splat(n), Projection::Orthographic, 2) {
            let src: Arc<dyn CellSource> =
                Arc::new(VolumeSource::new(vol.clone(), 16, "labels").unwrap());
            let img = render_with(src.clone(), &tf, &s, 16, &cam, 48, 48);
            let reference = render_reference(src.as_ref(), &tf, &s, &cam, 48, 48, 1.0).unwrap();
            let e = compare(&img, &reference).unwrap();
            assert!(
                e.psnr_db > 50.0,
                "shaded {shaded}: {:.1} dB, want above 50 dB",
                e.psnr_db
            );
        }
    }
}

/// Issue 12: a constant volume shows as the top of a scaled preset, the
/// same whatever the constant (180 rendered black with `soft`, 77 did not).
#[test]
fn i12_constant_volumes_render_alike() {
    let dims = UVec3::splat(16);
    let cam = cameras(dims, Projection::Orthographic, 1)[0];
    for name in ["soft", "bone", "density"] {
        let mut centres = Vec::new();
        for value in [180u8, 77, 0, 1, 255] {
            let vol = constant_volume(dims, value);
            let tf = preset(name, vol.value_range()).unwrap();
            let src: Arc<dyn CellSource> = Arc::new(VolumeSource::new(vol, 8, "const").unwrap());
            let img = render_with(
                src,
                &tf,
                &settings(Interp::Trilinear, true),
                8,
                &cam,
                16,
                16,
            );
            let centre = img.pixels[(8 * 16 + 8) as usize];
            assert!(centre[3] > 0.5, "{name} on constant {value}: {centre:?}");
            centres.push(centre);
        }
        for c in &centres {
            for (a, b) in c.iter().zip(&centres[0]) {
                assert!((a - b).abs() < 1e-3, "{name}: {centres:?}");
            }
        }
    }
}

/// Issue 12: a frame with the eye on the orbit axis is the limit of the
/// frames approaching it, and pole frames still turn with the angle.
#[test]
fn i12_pole_frames_are_the_limit_and_turn() {
    // A block in one corner of the x-z plane, so a turn about y shows.
    let n = 32u32;
    let data: Vec<u8> = (0..voxel_count(UVec3::splat(n)))
        .map(|i| {
            let (x, z) = (i as u32 % n, i as u32 / (n * n));
            if x < 12 && z < 8 { 200 } else { 0 }
        })
        .collect();
    let vol = Arc::new(Volume::new(UVec3::splat(n), Vec3::ONE, VoxelData::U8(data)).unwrap());
    let src: Arc<dyn CellSource> = Arc::new(VolumeSource::new(vol, 16, "corner").unwrap());
    let tf = TransferFunction::ramp(50.0, 200.0, 0.1, [1.0, 0.8, 0.6]);
    let s = settings(Interp::Trilinear, true);
    let frame = |angle: f32, elevation_deg: f32| {
        let path = ViewPath::Orbit {
            axis: Axis::Y,
            start_deg: angle,
            step_deg: 1.0,
            frames: 1,
            distance: 2.5,
            elevation_deg,
        };
        let cam = path.cameras(UVec3::splat(32), Vec3::ONE, Projection::Perspective, 1.0)[0];
        render_with(src.clone(), &tf, &s, 16, &cam, 48, 48)
    };
    for angle in [0.0, 40.0] {
        let near = frame(angle, 89.9);
        let pole = frame(angle, 90.0);
        let e = compare(&pole, &near).unwrap();
        assert!(e.psnr_db > 35.0, "{angle}°: {:.1} dB", e.psnr_db);
    }
    let e = compare(&frame(0.0, 90.0), &frame(40.0, 90.0)).unwrap();
    assert!(
        e.psnr_db < 30.0,
        "pole frames do not turn: {:.1} dB",
        e.psnr_db
    );
}

/// Issue 12: the `quantised` quality (preclassified + quantised normals) changes
/// pixels only within a stated bound on capsid 64³: against the f64
/// reference it stays above 42 dB and loses at most 4 dB against
/// `preclassified` (measured: about 43.9 dB against 47.1 dB), for both
/// projections.
#[test]
fn i12_quantised_quality_stays_close_to_the_reference() {
    let scene = make_scene("capsid", 64).unwrap();
    let src: Arc<dyn CellSource> = Arc::new(SceneSource::new(scene, 16).unwrap());
    let tf = preset("capsid", ValueRange::new(0.0, 255.0)).unwrap();
    let exact = RenderSettings::default();
    let (w, h) = (64, 64);
    for projection in [Projection::Orthographic, Projection::Perspective] {
        let cam = cameras(src.grid().dims(), projection, 1)[0];
        let reference = render_reference(src.as_ref(), &tf, &exact, &cam, w, h, 0.25).unwrap();
        let psnr = |quality| {
            let s = RenderSettings {
                quality,
                ..exact.clone()
            };
            let img = render_with(src.clone(), &tf, &s, 16, &cam, w, h);
            compare(&img, &reference).unwrap().psnr_db
        };
        let (pre, quantised) = (psnr(Quality::Preclassified), psnr(Quality::Quantised));
        assert!(
            quantised > 42.0 && quantised > pre - 4.0,
            "{projection:?}: quantised {quantised:.2} dB, preclassified {pre:.2} dB, exact {:.2} dB",
            psnr(Quality::Exact)
        );
    }
}
