//! `paravol bench accuracy`: speed against accuracy for every quality knob.
//!
//! For each scene the command renders one orbit with a set of settings: the
//! default, each knob varied alone from the default, and a few combined
//! "fast" and "accurate" corners (not the cartesian product, so a full run
//! stays short). It times every frame, compares two or three frames with the
//! f64 reference renderer, prints a table, and writes `accuracy.json` and one
//! chart per scene (ms/frame against PSNR, the Pareto front drawn, the
//! default marked).
//!
//! Invariants:
//! - every setting of a scene is compared with the same reference images
//!   (the default's look: its shading, the scene's transfer function, the
//!   f64 renderer at [`REFERENCE_STEP`]), so a scene's PSNR figures share one
//!   target and its front means something; a setting that turns shading off
//!   is scored by how far it is from the shaded picture;
//! - settings are interleaved frame by frame (in a rotating order), so a
//!   change of load on a shared machine falls on every setting alike;
//! - the front is `paravol_common::stats::pareto_front` of the figures, a
//!   pure function.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use paravol_common::camera::{Axis, Camera, Projection, ViewPath};
use paravol_common::cell::DEFAULT_CELL_SIZE;
use paravol_common::image::{Image, ImageDiff, compare};
use paravol_common::job::{
    CameraSpec, DatasetSpec, ExecutionSpec, ImageSpec, JobSpec, ResolvedJob, SamplingSpec, TfSpec,
};
use paravol_common::render::FrameRenderer;
use paravol_common::render::reference::{REFERENCE_STEP, render_reference};
use paravol_common::scene::{SceneSource, make_scene};
use paravol_common::sim::scenario::seed_tf;
use paravol_common::source::CellSource;
use paravol_common::tf::TransferFunction;
use serde::Serialize;

use super::input::InputArgs;
use paravol_common::stats::{Spread, Ties, dominates, pareto_front};

use crate::output;
use report::{chart, print_table};

mod report;
mod sweep;

use sweep::{Kind, Setting, sweep};

/// Arguments of `paravol bench accuracy`.
#[derive(Debug, Args)]
pub struct BenchAccuracyArgs {
    /// Print the JSON report on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Directory for `accuracy.json` and the charts (`<scene>.png`, `.svg`).
    #[arg(long, default_value = "docs/accuracy")]
    pub out: PathBuf,
    /// A short, noisy run for development: half-size scenes, 3 frames after
    /// 1 warm-up, one reference frame.
    #[arg(long)]
    pub quick: bool,
    /// Measured frames per setting (after warm-up); default 20 (at least the
    /// number of settings, so each takes every place in the rotating order),
    /// or 3 with --quick.
    #[arg(long)]
    pub frames: Option<u32>,
    /// Warm-up frames per setting; default 2, or 1 with --quick.
    #[arg(long)]
    pub warmup: Option<u32>,
    /// Frames compared with the reference (spread over the orbit); default
    /// 3, or 1 with --quick.
    #[arg(long)]
    pub reference_frames: Option<u32>,
    /// Directory with the real volumes (see its README); skipped when
    /// missing.
    #[arg(long, default_value = "../shared/data")]
    pub data: PathBuf,
    /// Only these scenes (capsid, simple, or a file stem such as
    /// colin27_t1_head); repeatable.
    #[arg(long = "scene")]
    pub scenes: Vec<String>,
    /// Relative time difference below which two settings count as equally
    /// fast when deciding the front (timings repeat to about this much).
    #[arg(long, default_value_t = 0.02)]
    pub time_tie: f64,
}

/// PSNR differences below this count as ties (far below what any knob
/// changes, far above f32 noise in the comparison).
const PSNR_TIE_DB: f64 = 0.01;

/// Where a scene's cells come from.
#[derive(Debug, Clone)]
enum Origin {
    /// A built-in scene at a size.
    Procedural { scene: &'static str, size: u32 },
    /// A volume file, opened as `paravol render --input` opens it.
    File(PathBuf),
}

/// One scene of the benchmark.
#[derive(Debug, Clone)]
struct Scene {
    /// Short name, also the chart's file stem ("capsid256").
    name: String,
    /// Chart and table title.
    title: String,
    origin: Origin,
    tf: TransferFunction,
}

impl Scene {
    fn procedural(scene: &'static str, size: u32) -> Scene {
        Scene {
            name: format!("{scene}{size}"),
            title: format!("{scene} {size}³ → {size}², α 0.01, orthographic orbit"),
            origin: Origin::Procedural { scene, size },
            tf: seed_tf(0.01, [0.6, 0.8, 1.0]),
        }
    }

    fn file(path: &Path) -> Result<Scene> {
        let opened = file_input(path, DEFAULT_CELL_SIZE).open()?;
        let stem = file_stem(path);
        let dims = opened.source.grid().dims();
        let side = image_side(opened.source.as_ref());
        Ok(Scene {
            title: format!(
                "{stem} {}×{}×{} → {side}², preset soft, orthographic orbit",
                dims.x, dims.y, dims.z
            ),
            name: stem,
            origin: Origin::File(path.to_path_buf()),
            tf: opened.default_tf,
        })
    }

    /// One setting as a resolved job (images `side` pixels square): a
    /// built-in scene, or a volume file as `dataset.file` under its own
    /// directory as the data root (as `paravol render --input` does).
    fn resolve(&self, s: &Setting, options: &Options, side: u32) -> Result<ResolvedJob> {
        let (dataset, root) = match &self.origin {
            Origin::Procedural { scene, size } => (
                DatasetSpec {
                    scene: Some((*scene).to_string()),
                    size: Some(*size),
                    ..DatasetSpec::default()
                },
                None,
            ),
            Origin::File(path) => {
                let name = path
                    .file_name()
                    .with_context(|| format!("{} names no file", path.display()))?;
                let dir = match path.parent() {
                    Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
                    _ => PathBuf::from("."),
                };
                (
                    DatasetSpec {
                        file: Some(name.to_string_lossy().into_owned()),
                        ..DatasetSpec::default()
                    },
                    Some(dir),
                )
            }
        };
        let spec = JobSpec {
            name: Some(format!("{} {}", self.name, s.name)),
            dataset,
            transfer_function: Some(TfSpec {
                preset: None,
                opacity: Some(self.tf.opacity.clone()),
                color: Some(self.tf.color.clone()),
            }),
            image: ImageSpec {
                width: side,
                height: side,
            },
            camera: CameraSpec {
                projection: Projection::Orthographic,
                zoom: options.zoom,
                // One pixel per voxel, the view the figures were measured in.
                framing: paravol_common::camera::Framing::HalfExtent,
            },
            path: options.path.clone(),
            sampling: SamplingSpec {
                interp: s.render.interp,
                step: s.render.step_voxels,
                shading: s.render.shading.is_some(),
                early_termination: s.render.early_termination,
                quality: s.render.quality,
            },
            execution: ExecutionSpec {
                tile_size: s.tile,
                cell_size: Some(s.cell),
                ..ExecutionSpec::default()
            },
        };
        let job = match &root {
            None => spec.resolve(&paravol_common::job::ScenesOnly),
            Some(dir) => spec.resolve(&paravol_daemon::DataRoot::new(dir)),
        }
        .with_context(|| format!("setting {}", s.name))?;
        if job.settings != s.render {
            bail!(
                "setting {}: its render settings cannot be written as a job",
                s.name
            );
        }
        Ok(job)
    }

    fn source(&self, cell: u32) -> Result<Arc<dyn CellSource>> {
        match &self.origin {
            Origin::Procedural { scene, size } => {
                let scene = make_scene(scene, *size)?;
                Ok(Arc::new(SceneSource::new(scene, cell)?))
            }
            Origin::File(path) => Ok(file_input(path, cell).open()?.source),
        }
    }
}

fn file_input(path: &Path, cell: u32) -> InputArgs {
    InputArgs {
        scene: None,
        input: Some(path.to_path_buf()),
        size: 256,
        cell: Some(cell),
    }
}

/// "colin27_t1_head" for "colin27_t1_head.nii.gz".
fn file_stem(path: &Path) -> String {
    path.file_name()
        .map(|n| {
            n.to_string_lossy()
                .split('.')
                .next()
                .unwrap_or("volume")
                .to_string()
        })
        .unwrap_or_else(|| "volume".into())
}

/// One pixel per voxel: the image side is the volume's largest dim (as
/// `paravol render` picks it).
fn image_side(source: &dyn CellSource) -> u32 {
    source.grid().dims().max_element().clamp(16, 512)
}

/// The real volumes of the data directory, in a fixed order; missing files
/// are skipped.
fn data_files(dir: &Path) -> Vec<PathBuf> {
    [
        "unc_mrbrain_small_128x128x84_u8.json",
        "colin27_t1_head.nii.gz",
        "pdb1jzv_density.ccp4",
    ]
    .iter()
    .map(|f| dir.join(f))
    .filter(|p| p.is_file())
    .collect()
}

/// Run-wide options, resolved from the arguments.
#[derive(Debug, Clone, Serialize)]
struct Options {
    quick: bool,
    frames: u32,
    warmup: u32,
    reference_frames: u32,
    reference_step_voxels: f64,
    ties: Ties,
    threads: usize,
    /// The orbit every scene is rendered along.
    path: ViewPath,
    /// Zoom of 1.02: the default framing shows 1.02 volume sides, so this
    /// gives one pixel per voxel.
    zoom: f32,
}

/// The figures of one setting on one scene.
#[derive(Debug, Serialize)]
struct SettingResult {
    setting: Setting,
    ms_per_frame: Spread,
    /// Sample positions taken in non-empty cells, per frame.
    samples_per_frame: f64,
    /// Of those, samples with non-zero opacity (shaded and composited).
    samples_composited_per_frame: f64,
    /// PSNR of the compared frames together (their pooled mean squared
    /// error), in dB.
    psnr_db: f64,
    /// Worst PSNR of a single compared frame.
    psnr_min_db: f64,
    /// Largest channel error in any compared frame.
    max_abs: f64,
    /// Root mean square channel error over the compared frames.
    rmse: f64,
    on_front: bool,
    /// Names of the settings that dominate this one.
    dominated_by: Vec<String>,
}

/// The figures of one scene.
#[derive(Debug, Serialize)]
struct SceneResult {
    name: String,
    title: String,
    dims: [u32; 3],
    image: u32,
    tf: TransferFunction,
    /// Orbit frame indices compared with the reference.
    reference_frames: Vec<usize>,
    reference_seconds: f64,
    seconds: f64,
    /// |default − control| / default, median times: how far apart two
    /// measurements of one setting came out.
    timing_noise_rel: f64,
    settings: Vec<SettingResult>,
}

impl SceneResult {
    fn default_result(&self) -> Option<&SettingResult> {
        self.settings
            .iter()
            .find(|r| r.setting.kind == Kind::Default)
    }
}

/// The whole report.
#[derive(Debug, Serialize)]
struct Report {
    options: Options,
    /// The default setting, in words.
    default: String,
    /// Design target for the default on capsid (DESIGN §7).
    target_psnr_db: f64,
    scenes: Vec<SceneResult>,
    seconds: f64,
}

/// DESIGN §7: the default must reach this PSNR on capsid.
const TARGET_PSNR_DB: f64 = 45.0;

/// Runs `paravol bench accuracy`.
pub fn run(args: &BenchAccuracyArgs) -> Result<()> {
    let started = Instant::now();
    let frames = args
        .frames
        .unwrap_or(if args.quick { 3 } else { 20 })
        .max(1);
    let warmup = args.warmup.unwrap_or(if args.quick { 1 } else { 2 });
    let reference_frames = args
        .reference_frames
        .unwrap_or(if args.quick { 1 } else { 3 })
        .clamp(1, frames);
    if !(args.time_tie.is_finite() && (0.0..0.5).contains(&args.time_tie)) {
        bail!("--time-tie {} must lie in [0, 0.5)", args.time_tie);
    }
    let options = Options {
        quick: args.quick,
        frames,
        warmup,
        reference_frames,
        reference_step_voxels: REFERENCE_STEP,
        ties: Ties {
            time_rel: args.time_tie,
            psnr_db: PSNR_TIE_DB,
        },
        threads: rayon::current_num_threads(),
        // Frames of the orbit and the warm-up frames share its start.
        path: ViewPath::Orbit {
            axis: Axis::Y,
            start_deg: 0.0,
            step_deg: 1.0,
            frames,
            distance: paravol_common::camera::DEFAULT_ORBIT_DISTANCE,
            elevation_deg: 20.0,
        },
        zoom: 1.02,
    };
    let scale = if args.quick { 2 } else { 1 };
    let mut scenes = vec![
        Scene::procedural("capsid", 256 / scale),
        Scene::procedural("simple", 128 / scale),
    ];
    for path in data_files(&args.data) {
        scenes.push(Scene::file(&path).with_context(|| format!("opening {}", path.display()))?);
    }
    if !args.scenes.is_empty() {
        scenes.retain(|s| {
            args.scenes
                .iter()
                .any(|want| s.name == *want || s.name.starts_with(want.as_str()))
        });
        if scenes.is_empty() {
            bail!("no scene matches --scene {}", args.scenes.join(", "));
        }
    }
    let settings = sweep();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut results = Vec::new();
    for scene in &scenes {
        tracing::info!(scene = %scene.name, settings = settings.len(), "benchmarking");
        let result = run_scene(scene, &settings, &options)
            .with_context(|| format!("scene {}", scene.name))?;
        chart(&result, &args.out.join(&result.name))?;
        results.push(result);
    }
    let report = Report {
        options,
        default: Setting::default_setting().describe(),
        target_psnr_db: TARGET_PSNR_DB,
        scenes: results,
        seconds: started.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_string_pretty(&report)?;
    let json_path = args.out.join("accuracy.json");
    std::fs::write(&json_path, &json)
        .with_context(|| format!("writing {}", json_path.display()))?;
    if args.json {
        output::line(&json);
    } else {
        print_table(&report, &args.out);
    }
    Ok(())
}

/// Frame indices spread evenly over `frames`: first, middle, last for 3.
fn reference_indices(frames: u32, n: u32) -> Vec<usize> {
    let (frames, n) = (frames.max(1) as usize, n.clamp(1, frames.max(1)) as usize);
    if n == 1 {
        return vec![0];
    }
    let mut out: Vec<usize> = (0..n).map(|i| i * (frames - 1) / (n - 1)).collect();
    out.dedup();
    out
}

/// Per-setting state while a scene runs.
#[derive(Debug)]
struct Run {
    renderer: FrameRenderer,
    width: u32,
    times_ms: Vec<f64>,
    samples: u64,
    composited: u64,
    diffs: Vec<ImageDiff>,
}

/// A setting's figures on one scene, before the front is known.
#[derive(Debug)]
struct Figures {
    ms: Spread,
    samples: f64,
    composited: f64,
    diff: ImageDiff,
    worst_psnr_db: f64,
}

fn run_scene(scene: &Scene, settings: &[Setting], options: &Options) -> Result<SceneResult> {
    let started = Instant::now();
    let mut sources: BTreeMap<u32, Arc<dyn CellSource>> = BTreeMap::new();
    for s in settings {
        if let std::collections::btree_map::Entry::Vacant(e) = sources.entry(s.cell) {
            e.insert(scene.source(s.cell)?);
        }
    }
    let default = settings
        .iter()
        .find(|s| s.kind == Kind::Default)
        .context("invariant: the sweep holds the default")?;
    let source = Arc::clone(&sources[&default.cell]);
    let side = image_side(source.as_ref());
    let grid = source.grid();
    let jobs = settings
        .iter()
        .map(|s| scene.resolve(s, options, side))
        .collect::<Result<Vec<_>>>()?;
    // What each setting renders: its job's values.
    let render_of = |i: usize| (&jobs[i].tf, jobs[i].settings.clone(), jobs[i].tile_size);
    let default_i = settings
        .iter()
        .position(|s| s.kind == Kind::Default)
        .context("invariant: the sweep holds the default")?;
    let cameras: Vec<Camera> = jobs[default_i].cameras.clone();
    let compared = reference_indices(options.frames, options.reference_frames);

    // The references first: one per compared camera, shared by every setting.
    let t = Instant::now();
    let mut references: BTreeMap<usize, Image> = BTreeMap::new();
    for &i in &compared {
        let (tf, render, _) = render_of(default_i);
        let image = render_reference(
            source.as_ref(),
            tf,
            &render,
            &cameras[i],
            side,
            side,
            REFERENCE_STEP,
        )
        .with_context(|| format!("reference of frame {i}"))?;
        references.insert(i, image);
    }
    let reference_seconds = t.elapsed().as_secs_f64();
    tracing::info!(scene = %scene.name, seconds = reference_seconds, frames = compared.len(), "references done");

    let mut runs = settings
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let (tf, render, tile) = render_of(i);
            let renderer =
                FrameRenderer::new(Arc::clone(&sources[&s.cell]), tf, render, tile, 1 << 30)
                    .with_context(|| format!("renderer for {}", s.name))?;
            Ok(Run {
                renderer,
                width: side,
                times_ms: Vec::new(),
                samples: 0,
                composited: 0,
                diffs: Vec::new(),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let n = runs.len();
    // Warm-up: the first frames of the orbit fill every renderer's cache.
    for camera in cameras.iter().take(options.warmup as usize) {
        for run in &runs {
            run.renderer.render(camera, run.width, run.width)?;
        }
    }
    for (f, camera) in cameras.iter().enumerate() {
        // A rotating order, so no setting always runs right after the same
        // neighbour.
        for j in 0..n {
            let run = &mut runs[(f + j) % n];
            let t = Instant::now();
            let (image, stats) = run.renderer.render(camera, run.width, run.width)?;
            run.times_ms.push(t.elapsed().as_secs_f64() * 1e3);
            run.samples += stats.march.samples;
            run.composited += stats.march.samples_composited;
            if let Some(reference) = references.get(&f) {
                run.diffs.push(compare(&image, reference)?);
            }
        }
    }

    let figures: Vec<Figures> = runs
        .iter()
        .map(|run| {
            let mse = run.diffs.iter().map(|d| d.rmse * d.rmse).sum::<f64>()
                / run.diffs.len().max(1) as f64;
            let pooled = ImageDiff {
                psnr_db: if mse == 0.0 {
                    f64::INFINITY
                } else {
                    10.0 * (1.0 / mse).log10()
                },
                max_abs: run.diffs.iter().map(|d| d.max_abs).fold(0.0, f64::max),
                rmse: mse.sqrt(),
            };
            let worst = run
                .diffs
                .iter()
                .map(|d| d.psnr_db)
                .fold(f64::INFINITY, f64::min);
            let n = run.times_ms.len().max(1) as f64;
            Figures {
                ms: Spread::of(&run.times_ms),
                samples: run.samples as f64 / n,
                composited: run.composited as f64 / n,
                diff: pooled,
                worst_psnr_db: worst,
            }
        })
        .collect();
    let points: Vec<(f64, f64)> = figures
        .iter()
        .map(|f| (f.ms.median, f.diff.psnr_db))
        .collect();
    // The control is no setting of its own: it neither lies on the front
    // nor dominates (a NaN time takes it out).
    let points: Vec<(f64, f64)> = points
        .iter()
        .zip(settings)
        .map(|(p, s)| {
            if s.kind == Kind::Control {
                (f64::NAN, p.1)
            } else {
                *p
            }
        })
        .collect();
    let on_front = pareto_front(&points, options.ties);
    let median_of = |kind: Kind| {
        settings
            .iter()
            .zip(&figures)
            .find(|(s, _)| s.kind == kind)
            .map(|(_, f)| f.ms.median)
    };
    let timing_noise_rel = match (median_of(Kind::Default), median_of(Kind::Control)) {
        (Some(a), Some(b)) if a > 0.0 => (a - b).abs() / a,
        _ => 0.0,
    };
    let results = settings
        .iter()
        .zip(&figures)
        .enumerate()
        .map(|(i, (s, f))| SettingResult {
            setting: s.clone(),
            ms_per_frame: f.ms,
            samples_per_frame: f.samples,
            samples_composited_per_frame: f.composited,
            psnr_db: f.diff.psnr_db,
            psnr_min_db: f.worst_psnr_db,
            max_abs: f.diff.max_abs,
            rmse: f.diff.rmse,
            on_front: on_front[i],
            dominated_by: settings
                .iter()
                .zip(&points)
                .filter(|(_, q)| dominates(**q, points[i], options.ties))
                .map(|(o, _)| o.name.clone())
                .collect(),
        })
        .collect();
    let dims = grid.dims();
    Ok(SceneResult {
        name: scene.name.clone(),
        title: scene.title.clone(),
        dims: [dims.x, dims.y, dims.z],
        image: side,
        tf: scene.tf.clone(),
        reference_frames: compared,
        reference_seconds,
        seconds: started.elapsed().as_secs_f64(),
        timing_noise_rel,
        settings: results,
    })
}

#[cfg(test)]
mod tests;
