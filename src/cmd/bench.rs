//! `paravol bench`: benchmarks that print figures (never timed assertions).

use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use paravol_common::camera::{Axis, DEFAULT_ORBIT_DISTANCE, Projection, ViewPath};
use paravol_common::job::{
    CameraSpec, DatasetSpec, ExecutionSpec, ImageSpec, JobSpec, SamplingSpec, TfSpec,
};
use paravol_common::render::sample::Interp;
use paravol_common::render::{FrameRenderer, Quality};
use paravol_common::sim::scenario::ONE_PIXEL_PER_VOXEL_ZOOM;
use serde::Serialize;

use crate::output;
use paravol_common::sim::scenario::seed_tf;
use paravol_common::stats::Spread;

/// Benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Single-process frame times for the DESIGN §7 cases.
    Render(BenchRenderArgs),
    /// The loopback cluster (1, 2, 4 workers; gRPC and QUIC; each algorithm) against `paravol render`.
    Cluster(super::bench_cluster::BenchClusterArgs),
    /// Speed against accuracy: every quality knob, PSNR against the reference, the Pareto front.
    Accuracy(super::bench_accuracy::BenchAccuracyArgs),
    /// Emulated workstations (namespaces, CPU quotas, 10/100 Mbit/s links) against the simulator (root).
    Cow(super::bench_cow::BenchCowArgs),
}

/// Arguments of `paravol bench render`.
#[derive(Debug, Args)]
pub struct BenchRenderArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Measured frames per case (after warm-up).
    #[arg(long, default_value_t = 24)]
    pub frames: u32,
    /// Warm-up frames per case.
    #[arg(long, default_value_t = 3)]
    pub warmup: u32,
}

/// One benchmark case.
#[derive(Debug, Clone, Serialize)]
struct Case {
    name: String,
    scene: &'static str,
    size: u32,
    image: u32,
    alpha: f32,
    interp: Interp,
    shading: bool,
    quality: Quality,
}

/// The figures of one case.
#[derive(Debug, Serialize)]
struct CaseResult {
    case: Case,
    ms_per_frame: Spread,
    samples_per_frame: f64,
    samples_per_second: f64,
    /// Kernel counters summed over the measured frames.
    march: paravol_common::render::kernel::MarchStats,
    rays_per_frame: f64,
    threads: usize,
}

/// The case as a job: one pixel per voxel, as the seed's screens (Table
/// 3.1): the half-extent framing shows 1.02 volume sides, so zoom by 1.02.
fn case_spec(case: &Case, frames: u32) -> JobSpec {
    let tf = seed_tf(case.alpha, [0.6, 0.8, 1.0]);
    JobSpec {
        name: Some(case.name.clone()),
        dataset: DatasetSpec {
            scene: Some(case.scene.to_string()),
            size: Some(case.size),
            store: None,
            file: None,
        },
        transfer_function: Some(TfSpec {
            preset: None,
            opacity: Some(tf.opacity),
            color: Some(tf.color),
        }),
        image: ImageSpec {
            width: case.image,
            height: case.image,
        },
        camera: CameraSpec {
            projection: Projection::Orthographic,
            zoom: ONE_PIXEL_PER_VOXEL_ZOOM,
            framing: paravol_common::camera::Framing::HalfExtent,
        },
        path: ViewPath::Orbit {
            axis: Axis::Y,
            start_deg: 0.0,
            step_deg: 1.0,
            frames: frames.max(1),
            distance: DEFAULT_ORBIT_DISTANCE,
            elevation_deg: 20.0,
        },
        sampling: SamplingSpec {
            interp: case.interp,
            shading: case.shading,
            quality: case.quality,
            ..SamplingSpec::default()
        },
        execution: ExecutionSpec {
            cell_size: Some(paravol_common::cell::DEFAULT_CELL_SIZE),
            ..ExecutionSpec::default()
        },
    }
}

fn run_case(case: &Case, frames: u32, warmup: u32) -> Result<CaseResult> {
    let job = case_spec(case, frames)
        .resolve(&paravol_common::job::ScenesOnly)
        .with_context(|| format!("case {}", case.name))?;
    let source = job.open_source()?;
    let renderer = FrameRenderer::new(
        source,
        &job.tf,
        job.settings.clone(),
        job.tile_size,
        1 << 30,
    )
    .context("renderer")?;
    let cameras = &job.cameras;
    for camera in cameras.iter().take(warmup as usize) {
        renderer.render(camera, case.image, case.image)?;
    }
    let mut times = Vec::new();
    let mut samples = 0u64;
    let mut rays = 0u64;
    let mut march = paravol_common::render::kernel::MarchStats::default();
    for camera in cameras {
        let t = Instant::now();
        let (_, stats) = renderer.render(camera, case.image, case.image)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        samples += stats.march.samples;
        rays += stats.rays;
        march.add(&stats.march);
    }
    let spread = Spread::of(&times);
    let n = cameras.len() as f64;
    let total_s: f64 = times.iter().sum::<f64>() / 1e3;
    Ok(CaseResult {
        case: case.clone(),
        ms_per_frame: spread,
        samples_per_frame: samples as f64 / n,
        samples_per_second: samples as f64 / total_s,
        march,
        rays_per_frame: rays as f64 / n,
        threads: rayon::current_num_threads(),
    })
}

/// Runs a benchmark.
pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Render(args) => bench_render(&args),
        BenchCommand::Cluster(args) => super::bench_cluster::run(&args),
        BenchCommand::Accuracy(args) => super::bench_accuracy::run(&args),
        BenchCommand::Cow(args) => super::bench_cow::run(&args),
    }
}

fn bench_render(args: &BenchRenderArgs) -> Result<()> {
    let case = |name: &str, scene, size, alpha| Case {
        name: name.to_string(),
        scene,
        size,
        image: size,
        alpha,
        interp: Interp::Trilinear,
        shading: true,
        quality: Quality::Exact,
    };
    let cases = [
        case("capsid256 a0.01 trilinear+shading", "capsid", 256, 0.01),
        Case {
            quality: Quality::Preclassified,
            ..case(
                "capsid256 a0.01 trilinear+shading preclassified",
                "capsid",
                256,
                0.01,
            )
        },
        Case {
            quality: Quality::Quantised,
            ..case(
                "capsid256 a0.01 trilinear+shading quantised",
                "capsid",
                256,
                0.01,
            )
        },
        case("capsid256 a1.0 trilinear+shading", "capsid", 256, 1.0),
        case("simple128 a0.01 trilinear+shading", "simple", 128, 0.01),
    ];
    let mut results = Vec::new();
    for c in &cases {
        tracing::info!(case = %c.name, "benchmarking");
        results.push(run_case(c, args.frames, args.warmup)?);
    }
    if args.json {
        output::line(&serde_json::to_string_pretty(&results)?);
        return Ok(());
    }
    output::line(&format!(
        "{:<50} {:>9} {:>9} {:>9} {:>12} {:>10}",
        "case (image = volume side)", "median ms", "p10 ms", "p90 ms", "Msamples/fr", "Msamples/s"
    ));
    for r in &results {
        output::line(&format!(
            "{:<50} {:>9.2} {:>9.2} {:>9.2} {:>12.2} {:>10.1}",
            r.case.name,
            r.ms_per_frame.median,
            r.ms_per_frame.p10,
            r.ms_per_frame.p90,
            r.samples_per_frame / 1e6,
            r.samples_per_second / 1e6
        ));
    }
    output::line(&format!(
        "{} frames per case after {} warm-up, {} rayon threads, orthographic orbit about y (1 deg steps, 20 deg elevation), one pixel per voxel",
        args.frames,
        args.warmup,
        rayon::current_num_threads()
    ));
    Ok(())
}
