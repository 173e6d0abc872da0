//! Kernel micro-benchmarks (issue 12 §3), beside `paravol bench render`.
//!
//! Seeded synthetic volumes only (the capsid scene is procedural). The frame
//! benchmark renders the view of `paravol bench render`'s capsid case:
//! capsid 256³ (or `PARAVOL_BENCH_SIZE`) → the same side in pixels, α 0.01
//! per occupied voxel, trilinear + Phong, orbit about y at 20° elevation,
//! the one-pixel-per-voxel framing (`Framing::HalfExtent`, zoom 1.02), so
//! its figures compare with that command's. Run with
//! `cargo bench -p paravol-common --bench kernel`; numbers name the machine
//! they were measured on (docs/figures.md).

use std::sync::Arc;

use glam::Vec3;
use paravol_common::camera::{Axis, Camera, Framing, Projection, ViewPath};
use paravol_common::cell::DEFAULT_CELL_SIZE;
use paravol_common::render::kernel::Shading;
use paravol_common::render::{FrameRenderer, RenderSettings};
use paravol_common::scene::{SceneSource, make_scene};
use paravol_common::source::CellSource;
use paravol_common::tf::{Lut, TransferFunction, preset};
use paravol_common::volume::ValueRange;

fn main() {
    divan::main();
}

/// The capsid/simple transfer function of `paravol bench render`.
fn seed_tf(alpha: f32) -> TransferFunction {
    TransferFunction {
        opacity: vec![[0.0, 0.0], [40.0, 0.0], [128.0, alpha], [255.0, alpha]],
        color: vec![[0.0, 0.3, 0.4, 0.5], [255.0, 0.6, 0.8, 1.0]],
    }
}

fn size() -> u32 {
    std::env::var("PARAVOL_BENCH_SIZE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(256)
}

struct Frame {
    renderer: FrameRenderer,
    cameras: Vec<Camera>,
    side: u32,
}

fn frame_setup() -> Frame {
    let side = size();
    let scene = make_scene("capsid", side).expect("capsid scene");
    let source: Arc<dyn CellSource> =
        Arc::new(SceneSource::new(scene, DEFAULT_CELL_SIZE).expect("scene source"));
    let settings = RenderSettings {
        shading: Some(Shading::default()),
        ..RenderSettings::default()
    };
    let renderer = FrameRenderer::new(Arc::clone(&source), &seed_tf(0.01), settings, 16, 1 << 30)
        .expect("renderer");
    let path = ViewPath::Orbit {
        axis: Axis::Y,
        start_deg: 0.0,
        step_deg: 1.0,
        frames: 8,
        distance: 2.5,
        elevation_deg: 20.0,
    };
    let grid = source.grid();
    let cameras = path.cameras_framed(
        grid.dims(),
        source.spacing(),
        Projection::Orthographic,
        1.02,
        Framing::HalfExtent,
    );
    Frame {
        renderer,
        cameras,
        side,
    }
}

/// One whole frame (all threads), cells cached after the first frame.
#[divan::bench(sample_count = 10, sample_size = 1)]
fn frame_capsid(bencher: divan::Bencher) {
    let frame = frame_setup();
    let mut i = 0usize;
    for cam in &frame.cameras {
        frame
            .renderer
            .render(cam, frame.side, frame.side)
            .expect("warm-up frame");
    }
    bencher.bench_local(|| {
        let cam = &frame.cameras[i % frame.cameras.len()];
        i += 1;
        frame
            .renderer
            .render(cam, frame.side, frame.side)
            .expect("frame")
    });
}

/// Transfer-function lookups: 4096 values across the domain, without and
/// with steps (the step table uses the power-of-two grid).
#[divan::bench(args = ["ramp", "labels"])]
fn lut_lookup(bencher: divan::Bencher, kind: &str) {
    let tf = match kind {
        "labels" => preset("labels", ValueRange::new(0.0, 255.0)).expect("labels preset"),
        _ => seed_tf(0.01),
    };
    let lut = Lut::new(&tf, 1.0);
    let values: Vec<f32> = (0..4096).map(|i| i as f32 * (255.0 / 4096.0)).collect();
    bencher.bench_local(|| {
        let mut acc = Vec3::ZERO;
        for &v in divan::black_box(&values) {
            let e = lut.lookup(v);
            acc += Vec3::new(e[0], e[1], e[2]) * e[3];
        }
        acc
    });
}

/// Building the table for a job.
#[divan::bench]
fn lut_build(bencher: divan::Bencher) {
    let tf = seed_tf(0.01);
    bencher.bench_local(|| Lut::new(divan::black_box(&tf), 1.0));
}
