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
use paravol_common::cell::{CellId, DEFAULT_CELL_SIZE};
use paravol_common::render::sample::PreparedCell;
use paravol_common::render::shading::Shading;
use paravol_common::render::{FrameRenderer, Quality, RenderSettings};
use paravol_common::scene::{SceneSource, make_scene};
use paravol_common::source::CellSource;
use paravol_common::tf::{Lut, TransferFunction, preset};
use paravol_common::volume::ValueRange;

fn main() {
    // `PARAVOL_PROFILE_FRAMES=n`: render n frames of the capsid case after
    // the warm-up and print the kernel counters instead of benchmarking:
    // the run to give `valgrind --tool=callgrind` (whose instruction counts
    // are stable on a loaded machine), e.g. with
    // `--toggle-collect='*profile_frames*'`.
    if let Some(n) = std::env::var("PARAVOL_PROFILE_FRAMES")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
    {
        // `PARAVOL_PROFILE_QUALITY=preclassified` (or `quantised`) profiles that
        // setting.
        let quality = std::env::var("PARAVOL_PROFILE_QUALITY")
            .ok()
            .and_then(|q| Quality::from_name(&q))
            .unwrap_or_default();
        let frame = frame_setup(quality);
        for cam in &frame.cameras {
            frame
                .renderer
                .render(cam, frame.side, frame.side)
                .expect("warm-up frame");
        }
        profile_frames(&frame, n);
        return;
    }
    divan::main();
}

/// Renders `n` frames of the orbit and prints their summed counters.
#[inline(never)]
#[allow(clippy::print_stdout)] // a benchmark's output is its figures
fn profile_frames(frame: &Frame, n: usize) {
    let mut march = paravol_common::render::kernel::MarchStats::default();
    let mut rays = 0;
    for i in 0..n {
        let cam = &frame.cameras[i % frame.cameras.len()];
        let (_, stats) = frame
            .renderer
            .render(cam, frame.side, frame.side)
            .expect("frame");
        march.add(&stats.march);
        rays += stats.rays;
    }
    println!("frames {n} rays {rays} {march:?}");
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

fn frame_setup(quality: Quality) -> Frame {
    let side = size();
    let scene = make_scene("capsid", side).expect("capsid scene");
    let source: Arc<dyn CellSource> =
        Arc::new(SceneSource::new(scene, DEFAULT_CELL_SIZE).expect("scene source"));
    let settings = RenderSettings {
        shading: Some(Shading::default()),
        quality,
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

/// One whole frame (all threads), cells cached after the first frame, for
/// each quality setting.
#[divan::bench(sample_count = 10, sample_size = 1, args = ["exact", "preclassified", "quantised"])]
fn frame_capsid(bencher: divan::Bencher, quality: &str) {
    let frame = frame_setup(Quality::from_name(quality).expect("a quality setting"));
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

/// Preparing one cell for sampling (f32 values and the occupancy bytes
/// for the table): what a cache miss costs besides the load. The cell is
/// the non-empty cell of capsid 256³ with the widest value range, loaded
/// once outside the timing.
#[divan::bench(sample_count = 20, args = ["exact", "preclassified"])]
fn prepare_cell(bencher: divan::Bencher, quality: &str) {
    let scene = make_scene("capsid", size()).expect("capsid scene");
    let source = SceneSource::new(scene, DEFAULT_CELL_SIZE).expect("scene source");
    let settings = RenderSettings {
        quality: Quality::from_name(quality).expect("a quality setting"),
        ..RenderSettings::default()
    };
    let lut = Lut::for_settings(&seed_tf(0.01), &settings);
    let grid = source.grid();
    let id = (0..grid.n_cells())
        .map(CellId)
        .filter(|&id| !lut.is_transparent(source.cell_range(id)))
        .max_by_key(|&id| source.cell_range(id).max as i64 - source.cell_range(id).min as i64)
        .expect("a non-empty cell");
    let raw = source.load_cell(id).expect("cell");
    bencher.bench_local(|| PreparedCell::new(divan::black_box(&raw), Some(&lut)));
}

/// Building the table for a job.
#[divan::bench]
fn lut_build(bencher: divan::Bencher) {
    let tf = seed_tf(0.01);
    bencher.bench_local(|| Lut::new(divan::black_box(&tf), 1.0));
}
