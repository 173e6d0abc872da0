//! `paravol render`: one process, no cluster. Frames go to
//! `OUT/frame_0000.png` … and `OUT/animation.gif`.
//!
//! The flags build a [`JobSpec`] (flags left out keep the spec's defaults,
//! so the two can never disagree), which is resolved once into a
//! [`ResolvedJob`] and rendered; `--print-job` prints that spec as job TOML
//! instead, and `--job FILE` renders a job file.
//!
//! Invariants:
//! - nothing here builds a camera, sampling settings or a cache budget from
//!   a flag directly: every input goes through the spec and its resolution,
//!   so `paravol render FLAGS` and the job `--print-job` prints render the
//!   same pixels, here and on a cluster;
//! - output-only flags (`--out`, `--no-gif`) never enter the spec.

use std::path::{Component, Path, PathBuf};
use std::sync::{Arc, mpsc};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use paravol_common::camera::{Axis, Framing, Projection, ViewPath};
use paravol_common::image::{GifWriter, Image};
use paravol_common::job::{
    ByteSize, DEFAULT_SCENE, DatasetSpec, JobSpec, MAX_IMAGE_SIDE, ResolvedJob, TfSpec,
};
use paravol_common::render::sample::Interp;
use paravol_common::render::{FrameRenderer, FrameStats, Quality};
use paravol_common::schedule::SchedulerKind;
use paravol_common::source::CellSource;
use paravol_common::stats::Spread;
use paravol_common::tf::TransferFunction;
use paravol_daemon::DataRoot;

use super::input::InputArgs;
use crate::output;

/// Projection on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ProjectionArg {
    /// Parallel rays.
    Ortho,
    /// Rays from an eye point.
    Perspective,
}

/// Interpolation on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum InterpArg {
    /// Nearest voxel.
    Nearest,
    /// Trilinear.
    Trilinear,
}

/// `--quality` values (see `render::Quality`).
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum QualityArg {
    /// Interpolate values, then classify and shade.
    Exact,
    /// Classify voxels once, interpolate their colour and opacity.
    Preclassified,
    /// Preclassified, shaded through quantised normals.
    Quantised,
}

/// On or off.
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum Switch {
    /// Enabled.
    On,
    /// Disabled.
    Off,
}

/// Orbit axis on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum AxisArg {
    /// x axis.
    X,
    /// y axis.
    Y,
    /// z axis.
    Z,
}

/// The camera path and image. A flag left out keeps the job spec's default.
#[derive(Debug, Clone, Args)]
pub struct ViewArgs {
    /// Image size WxH [default: 256x256, the job's default].
    #[arg(long, value_parser = parse_image)]
    pub image: Option<(u32, u32)>,
    /// Number of frames of the orbit [default: 120].
    #[arg(long)]
    pub frames: Option<u32>,
    /// Degrees between frames of the orbit [default: 1].
    #[arg(long, allow_negative_numbers = true)]
    pub orbit_step: Option<f32>,
    /// Angle of the first frame, degrees [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    pub orbit_start: Option<f32>,
    /// Orbit axis [default: y].
    #[arg(long, value_enum)]
    pub axis: Option<AxisArg>,
    /// Eye elevation above the orbit plane, degrees [default: 0; before
    /// issue 9 it was 20: use --elevation 20 for the old view].
    #[arg(long, allow_negative_numbers = true)]
    pub elevation: Option<f32>,
    /// A view path in TOML (orbit or keyframes) instead of the orbit flags.
    #[arg(long)]
    pub path: Option<PathBuf>,
    /// Projection [default: ortho].
    #[arg(long, value_enum)]
    pub projection: Option<ProjectionArg>,
    /// Zoom factor (2 shows half the width) [default: 1].
    #[arg(long)]
    pub zoom: Option<f32>,
    /// What the view fits before zoom: the bounding sphere (the whole volume
    /// at every angle) or half the largest extent (one pixel per voxel
    /// face-on at zoom 1.02) [default: sphere].
    #[arg(long, value_enum)]
    pub framing: Option<FramingArg>,
}

/// Framing on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FramingArg {
    /// The volume's bounding sphere.
    Sphere,
    /// Half the volume's largest extent.
    Extent,
}

/// Sampling settings: everything that changes pixels besides volume and
/// camera. A flag left out keeps the job spec's default.
#[derive(Debug, Clone, Args)]
pub struct SamplingArgs {
    /// Interpolation [default: trilinear].
    #[arg(long, value_enum)]
    pub interp: Option<InterpArg>,
    /// Step between samples, in voxels [default: 1].
    #[arg(long)]
    pub step: Option<f32>,
    /// Phong shading with three lights [default: on].
    #[arg(long, value_enum)]
    pub shading: Option<Switch>,
    /// Early ray termination threshold (1.0 turns it off) [default: 0.99].
    #[arg(long)]
    pub early_termination: Option<f32>,
    /// Quality setting: exact, preclassified (voxels classified once,
    /// classified colour and opacity interpolated; faster), or
    /// quantised (preclassified, shaded through quantised normals)
    /// [default: exact].
    #[arg(long, value_enum)]
    pub quality: Option<QualityArg>,
    /// Transfer function: a preset (simple, capsid, density, head, bone, soft, labels) or a TOML file.
    #[arg(long)]
    pub tf: Option<String>,
}

/// Arguments of `paravol render`.
#[derive(Debug, Clone, Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub input: InputArgs,
    #[command(flatten)]
    pub view: ViewArgs,
    #[command(flatten)]
    pub sampling: SamplingArgs,
    /// Tile edge in pixels [default: 16].
    #[arg(long)]
    pub tile: Option<u32>,
    /// Cell cache budget, e.g. 64MB, 256MiB, 2GiB (all units powers of 1024)
    /// [default: 256MiB].
    #[arg(long)]
    pub memory: Option<ByteSize>,
    /// Out-of-core RayFront (seed ch. 6): cells read one at a time in
    /// front-to-back order, each once per phase, within --memory.
    #[arg(long)]
    pub out_of_core: bool,
    /// Frames rendered together in one phase (out-of-core) [default: 10].
    #[arg(long)]
    pub frames_per_phase: Option<u32>,
    /// Cells loaded ahead of the active one (out-of-core) [default: 4].
    #[arg(long)]
    pub prefetch: Option<u32>,
    /// Render this job file instead of building a job from the flags
    /// (--out, --no-gif, --data-root and --print-job still apply).
    #[arg(long, conflicts_with_all = JOB_FLAGS)]
    pub job: Option<PathBuf>,
    /// Print the equivalent job TOML and exit (submit it with `paravol
    /// submit`, check it with `paravol check`).
    #[arg(long)]
    pub print_job: bool,
    /// Directory relative dataset paths resolve against [default: the
    /// current directory, or an --input file's own directory].
    #[arg(long)]
    pub data_root: Option<PathBuf>,
    /// Output directory.
    #[arg(long, default_value = "out/render")]
    pub out: PathBuf,
    /// Skip the animated GIF.
    #[arg(long)]
    pub no_gif: bool,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The flags that change the job, so conflict with `--job`.
const JOB_FLAGS: [&str; 25] = [
    "scene",
    "input",
    "size",
    "cell",
    "image",
    "frames",
    "orbit_step",
    "orbit_start",
    "axis",
    "elevation",
    "path",
    "projection",
    "zoom",
    "framing",
    "interp",
    "step",
    "shading",
    "early_termination",
    "quality",
    "tf",
    "tile",
    "memory",
    "out_of_core",
    "frames_per_phase",
    "prefetch",
];

/// Parses `WxH`, each side between 1 and [`MAX_IMAGE_SIDE`].
pub fn parse_image(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}` is not WxH (for example 256x256)"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<u32>()
            .map_err(|_| format!("`{v}` in `{s}` is not a number"))
    };
    let (w, h) = (parse(w)?, parse(h)?);
    if w == 0 || h == 0 || w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
        return Err(format!(
            "image {w}x{h}: each side must be between 1 and {MAX_IMAGE_SIDE}"
        ));
    }
    Ok((w, h))
}

/// A job spec and the data root its relative dataset paths resolve against.
#[derive(Debug, Clone)]
pub struct JobInput {
    /// The spec.
    pub spec: JobSpec,
    /// The data root.
    pub root: PathBuf,
}

impl RenderArgs {
    /// The job these arguments describe: the `--job` file, or the flags.
    pub fn job_input(&self) -> Result<JobInput> {
        if let Some(file) = &self.job {
            let text = std::fs::read_to_string(file)
                .with_context(|| format!("reading job {}", file.display()))?;
            let spec =
                JobSpec::from_toml(&text).with_context(|| format!("job {}", file.display()))?;
            let root = self.data_root.clone().unwrap_or_else(|| PathBuf::from("."));
            return Ok(JobInput { spec, root });
        }
        self.spec_from_flags()
    }

    /// The flags as a job spec: each flag given replaces the spec's
    /// default; each one left out keeps it.
    pub fn spec_from_flags(&self) -> Result<JobInput> {
        let (dataset, root) = self.dataset()?;
        let mut spec = JobSpec::with_dataset(dataset);
        let view = &self.view;
        if let Some((width, height)) = view.image {
            spec.image.width = width;
            spec.image.height = height;
        }
        if let Some(projection) = view.projection {
            spec.camera.projection = match projection {
                ProjectionArg::Ortho => Projection::Orthographic,
                ProjectionArg::Perspective => Projection::Perspective,
            };
        }
        if let Some(zoom) = view.zoom {
            spec.camera.zoom = zoom;
        }
        if let Some(framing) = view.framing {
            spec.camera.framing = match framing {
                FramingArg::Sphere => Framing::BoundingSphere,
                FramingArg::Extent => Framing::HalfExtent,
            };
        }
        match &view.path {
            Some(file) => {
                let text = std::fs::read_to_string(file)
                    .with_context(|| format!("reading view path {}", file.display()))?;
                spec.path = toml::from_str::<ViewPath>(&text)
                    .with_context(|| format!("view path {}", file.display()))?;
            }
            None => {
                if let ViewPath::Orbit {
                    axis,
                    start_deg,
                    step_deg,
                    frames,
                    elevation_deg,
                    ..
                } = &mut spec.path
                {
                    if let Some(a) = view.axis {
                        *axis = match a {
                            AxisArg::X => Axis::X,
                            AxisArg::Y => Axis::Y,
                            AxisArg::Z => Axis::Z,
                        };
                    }
                    set(start_deg, view.orbit_start);
                    set(step_deg, view.orbit_step);
                    set(frames, view.frames);
                    set(elevation_deg, view.elevation);
                }
            }
        }
        let sampling = &self.sampling;
        if let Some(interp) = sampling.interp {
            spec.sampling.interp = match interp {
                InterpArg::Nearest => Interp::Nearest,
                InterpArg::Trilinear => Interp::Trilinear,
            };
        }
        set(&mut spec.sampling.step, sampling.step);
        if let Some(shading) = sampling.shading {
            spec.sampling.shading = shading == Switch::On;
        }
        set(
            &mut spec.sampling.early_termination,
            sampling.early_termination,
        );
        if let Some(quality) = sampling.quality {
            spec.sampling.quality = match quality {
                QualityArg::Exact => Quality::Exact,
                QualityArg::Preclassified => Quality::Preclassified,
                QualityArg::Quantised => Quality::Quantised,
            };
        }
        if let Some(tf) = &sampling.tf {
            spec.transfer_function = Some(tf_spec(tf)?);
        }
        let ex = &mut spec.execution;
        set(&mut ex.tile_size, self.tile);
        set(&mut ex.cache_per_worker, self.memory);
        set(&mut ex.frames_per_phase, self.frames_per_phase);
        set(&mut ex.prefetch_window, self.prefetch);
        ex.cell_size = self.input.cell;
        if self.out_of_core {
            ex.out_of_core = true;
            ex.algorithm = SchedulerKind::RayFront;
        }
        Ok(JobInput { spec, root })
    }

    /// `[dataset]` and the data root: a scene, or the `--input` file named
    /// relative to the root.
    fn dataset(&self) -> Result<(DatasetSpec, PathBuf)> {
        let input = &self.input;
        let Some(file) = &input.input else {
            let dataset = DatasetSpec {
                scene: Some(input.scene.clone().unwrap_or_else(|| DEFAULT_SCENE.into())),
                size: Some(input.size),
                ..DatasetSpec::default()
            };
            let root = self.data_root.clone().unwrap_or_else(|| PathBuf::from("."));
            return Ok((dataset, root));
        };
        let (root, rel) = relative_to_root(file, self.data_root.as_deref())?;
        let rel = rel.to_string_lossy().into_owned();
        let is_store = file.extension().is_some_and(|e| e == "pvs");
        let dataset = if is_store {
            DatasetSpec {
                store: Some(rel),
                ..DatasetSpec::default()
            }
        } else {
            DatasetSpec {
                file: Some(rel),
                ..DatasetSpec::default()
            }
        };
        Ok((dataset, root))
    }
}

/// Replaces `slot` with `flag` when the flag was given.
fn set<T>(slot: &mut T, flag: Option<T>) {
    if let Some(value) = flag {
        *slot = value;
    }
}

/// `--tf`: a preset name, or a TOML file that becomes an inline
/// `[transfer_function]`.
fn tf_spec(arg: &str) -> Result<TfSpec> {
    let path = Path::new(arg);
    if arg.ends_with(".toml") || path.is_file() {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading transfer function {arg}"))?;
        let tf = TransferFunction::from_toml(&text)
            .with_context(|| format!("transfer function {arg}"))?;
        return Ok(TfSpec {
            opacity: Some(tf.opacity),
            color: Some(tf.color),
            ..TfSpec::default()
        });
    }
    Ok(TfSpec {
        preset: Some(arg.to_string()),
        ..TfSpec::default()
    })
}

/// An `--input` file as a data root and a name relative to it:
/// - with `--data-root`, the file must lie inside the root;
/// - otherwise a plain relative name (no `..`) keeps the current directory
///   as the root, and any other name (absolute, or with `..`) makes the
///   file's own directory the root.
pub fn relative_to_root(file: &Path, data_root: Option<&Path>) -> Result<(PathBuf, PathBuf)> {
    if let Some(root) = data_root {
        let canonical_root = root
            .canonicalize()
            .with_context(|| format!("--data-root {}", root.display()))?;
        let canonical = file
            .canonicalize()
            .with_context(|| format!("--input {}", file.display()))?;
        let rel = canonical.strip_prefix(&canonical_root).with_context(|| {
            format!(
                "--input {} is outside --data-root {}",
                file.display(),
                root.display()
            )
        })?;
        return Ok((root.to_path_buf(), rel.to_path_buf()));
    }
    let plain = file
        .components()
        .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if plain {
        return Ok((PathBuf::from("."), file.to_path_buf()));
    }
    let name = file
        .file_name()
        .with_context(|| format!("--input {} names no file", file.display()))?;
    let parent = match file.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok((parent, PathBuf::from(name)))
}

/// The job TOML `--print-job` prints: a comment naming the data root when
/// the dataset is a file, then the spec.
pub fn job_text(input: &JobInput) -> String {
    let ds = &input.spec.dataset;
    let mut text = String::new();
    if ds.store.is_some() || ds.file.is_some() {
        let root = input
            .root
            .canonicalize()
            .unwrap_or_else(|_| input.root.clone());
        text.push_str(&format!(
            "# data root: {} (the dataset path is relative to it: `paravol check --data-root {0}`, the daemons' --data-root)\n",
            root.display()
        ));
    }
    text.push_str(&input.spec.to_toml());
    text
}

/// Runs `paravol render`.
pub fn run(args: RenderArgs) -> Result<()> {
    let input = args.job_input()?;
    if args.print_job {
        // The job text is the command's output: it goes to stdout whole.
        output::line(job_text(&input).trim_end());
        return Ok(());
    }
    let (job, source) = input
        .spec
        .resolve_with_source(&DataRoot::new(&input.root))
        .context("the render's job")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if job.out_of_core {
        return run_out_of_core(&args, &job, source);
    }
    run_in_core(&args, &job, source)
}

/// What an in-core render did.
pub(crate) struct InCoreRun {
    /// Render time of each frame, ms (without waiting for its files).
    pub times: Vec<f64>,
    /// The kernel's counters over every frame.
    pub total: FrameStats,
    /// Cells in the grid, and of those empty for the transfer function.
    pub n_cells: usize,
    pub n_empty: usize,
    /// The renderer's cache counters.
    pub cache: paravol_common::render::cache::CacheStats,
    /// From the first frame's start to the last file written, seconds.
    pub wall: f64,
    /// The frame writer's note for the summary (the animation's path).
    pub written: String,
}

/// The in-core render of `job` into `out`: one [`FrameRenderer`] with the
/// job's cache budget, frames written as PNG (and the animation when
/// `gif`) on a thread of their own, overlapping rendering. `paravol
/// render` and `paravol bench cluster`'s single-process figure both run it.
pub(crate) fn render_in_core(
    job: &ResolvedJob,
    source: Arc<dyn CellSource>,
    out: &Path,
    gif: bool,
    progress: bool,
) -> Result<InCoreRun> {
    let (width, height) = (job.width, job.height);
    let cache_bytes = usize::try_from(job.params.cache_bytes).unwrap_or(usize::MAX);
    let renderer = FrameRenderer::new(
        Arc::clone(&source),
        &job.tf,
        job.settings.clone(),
        job.tile_size,
        cache_bytes,
    )
    .context("setting up the renderer")?;
    let cameras = &job.cameras;
    let n_cells = renderer.empty_mask().len();
    let n_empty = renderer.empty_mask().iter().filter(|e| **e).count();
    tracing::info!(
        source = %source.describe(),
        frames = cameras.len(),
        image = %format!("{width}x{height}"),
        cells = n_cells,
        empty_cells = n_empty,
        "rendering"
    );

    let bar = if progress {
        progress_bar(cameras.len())
    } else {
        ProgressBar::hidden()
    };
    // PNG and GIF encoding run on their own thread, overlapping rendering.
    let (tx, rx) = mpsc::sync_channel::<(usize, Image)>(4);
    let out_dir = out.to_path_buf();
    let writer = std::thread::spawn(move || write_frames(&out_dir, rx, gif, width, height));

    let mut times = Vec::with_capacity(cameras.len());
    let mut total = FrameStats::default();
    let started = Instant::now();
    for (i, camera) in cameras.iter().enumerate() {
        let t = Instant::now();
        let (image, stats) = renderer
            .render(camera, width, height)
            .with_context(|| format!("frame {i}"))?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        total.march.add(&stats.march);
        total.rays += stats.rays;
        if tx.send((i, image)).is_err() {
            break;
        }
        bar.inc(1);
    }
    drop(tx);
    bar.finish_and_clear();
    let written = writer
        .join()
        .map_err(|_| anyhow::anyhow!("the frame writer thread panicked"))??;
    Ok(InCoreRun {
        times,
        total,
        n_cells,
        n_empty,
        cache: renderer.cache_stats(),
        wall: started.elapsed().as_secs_f64(),
        written,
    })
}

/// The in-core render of `paravol render`, with its summary.
fn run_in_core(args: &RenderArgs, job: &ResolvedJob, source: Arc<dyn CellSource>) -> Result<()> {
    let (width, height) = (job.width, job.height);
    let cameras = &job.cameras;
    let run = render_in_core(job, Arc::clone(&source), &args.out, !args.no_gif, true)?;
    let (n_cells, n_empty, total, cache, wall) =
        (run.n_cells, run.n_empty, run.total, run.cache, run.wall);
    let spread = Spread::of(&run.times);
    let n = cameras.len().max(1) as f64;
    if args.json {
        output::line(&serde_json::to_string(&serde_json::json!({
            "frames": cameras.len(), "width": width, "height": height,
            "source": source.describe(), "out_of_core": false, "seconds": wall,
            "ms_per_frame": {"median": spread.median, "p10": spread.p10, "p90": spread.p90},
            "samples": total.march.samples, "cells": n_cells, "empty_cells": n_empty,
            "cells_loaded": cache.loads, "peak_cache_bytes": cache.peak_bytes,
            "out_dir": args.out.display().to_string(), "gif": !args.no_gif,
        }))?);
        return Ok(());
    }
    output::line(&format!(
        "rendered {} frames {width}x{height} of {} in {wall:.1} s: {:.1} ms/frame median (p10 {:.1}, p90 {:.1}); \
         {:.2} M samples/frame, {:.0}% of cells empty and skipped, {} cells loaded (peak cache {:.0} MiB)",
        cameras.len(),
        source.describe(),
        spread.median,
        spread.p10,
        spread.p90,
        total.march.samples as f64 / n / 1e6,
        100.0 * n_empty as f64 / n_cells.max(1) as f64,
        cache.loads,
        cache.peak_bytes as f64 / (1024.0 * 1024.0),
    ));
    output::line(&format!("frames in {}{}", args.out.display(), run.written));
    Ok(())
}

fn progress_bar(frames: usize) -> ProgressBar {
    let bar = ProgressBar::new(frames as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  ETA {eta}")
            .expect("invariant: a valid progress template"),
    );
    bar
}

/// The out-of-core render (`execution.out_of_core`, `--out-of-core`): the
/// one-node RayFront of ch. 6, whatever the job's algorithm.
fn run_out_of_core(
    args: &RenderArgs,
    job: &ResolvedJob,
    source: Arc<dyn CellSource>,
) -> Result<()> {
    use paravol_common::schedule::out_of_core::run_out_of_core as run_one_node;
    use paravol_common::schedule::{AlgoParams, JobPlan, NodeId};
    let (width, height) = (job.width, job.height);
    let cameras = &job.cameras;
    // Out of core is RayFront on one node (ch. 6), whatever the job asks.
    let job = ResolvedJob {
        params: AlgoParams {
            kind: SchedulerKind::RayFront,
            ..job.params.clone()
        },
        ..job.clone()
    };
    let memory = job.params.cache_bytes;
    let frames_per_phase = job.params.frames_per_phase;
    let plan = JobPlan::for_job(&job, source.as_ref(), &[NodeId(0)])
        .context("planning the out-of-core render")?;
    let per_cell = plan.cell_bytes();
    if memory < per_cell {
        bail!(
            "--memory {} is smaller than one prepared cell ({} bytes for cell size {}); give at least {} bytes",
            memory,
            per_cell,
            source.grid().cell_size(),
            per_cell
        );
    }
    let n_phases = plan.phases.len();
    let non_empty = plan.empty.iter().filter(|e| !**e).count();
    tracing::info!(
        source = %source.describe(),
        frames = cameras.len(),
        phases = n_phases,
        non_empty_cells = non_empty,
        memory_mib = memory as f64 / 1048576.0,
        "out-of-core rendering"
    );
    let plan = Arc::new(plan);
    let (tx, rx) = mpsc::sync_channel::<(usize, Image)>(4);
    let out_dir = args.out.clone();
    let gif = !args.no_gif;
    let writer = std::thread::spawn(move || write_frames(&out_dir, rx, gif, width, height));
    let bar = progress_bar(cameras.len());
    let n_tiles = plan.tiles.tiles.len();
    let bg = paravol_common::schedule::background(&plan);
    let mut pending: std::collections::BTreeMap<u32, (Image, usize)> =
        std::collections::BTreeMap::new();
    let mut next_frame = 0u32;
    let started = Instant::now();
    let mut send_error = false;
    let stats = run_one_node(plan.clone(), Arc::clone(&source), |tile| {
        let entry = pending
            .entry(tile.frame)
            .or_insert_with(|| (Image::new(width, height, bg), 0));
        entry.0.put_tile(&tile.rect, &tile.pixels);
        entry.1 += 1;
        // Frames leave in order as soon as they are complete.
        while pending.get(&next_frame).is_some_and(|(_, n)| *n == n_tiles) {
            if let Some((image, _)) = pending.remove(&next_frame) {
                send_error |= tx.send((next_frame as usize, image)).is_err();
                bar.inc(1);
            }
            next_frame += 1;
        }
    })
    .context("out-of-core rendering")?;
    drop(tx);
    bar.finish_and_clear();
    let written = writer
        .join()
        .map_err(|_| anyhow::anyhow!("the frame writer thread panicked"))??;
    if send_error {
        bail!("the frame writer stopped early");
    }
    let wall = started.elapsed().as_secs_f64();
    let loads = stats.cells.loaded;
    let ray_state_mib = (f64::from(width) * f64::from(height) * f64::from(frames_per_phase))
        * std::mem::size_of::<paravol_common::render::front::FrontRay>() as f64
        / 1048576.0;
    if args.json {
        output::line(&serde_json::to_string(&serde_json::json!({
            "frames": cameras.len(), "width": width, "height": height,
            "source": source.describe(), "out_of_core": true, "seconds": wall,
            "ms_per_frame": wall * 1e3 / cameras.len().max(1) as f64, "phases": n_phases,
            "cells_loaded": loads, "peak_cache_bytes": stats.cells.peak_bytes,
            "memory_bytes": memory, "samples": stats.work.march.samples,
            "out_dir": args.out.display().to_string(), "gif": !args.no_gif,
        }))?);
        return Ok(());
    }
    output::line(&format!(
        "rendered {} frames {width}x{height} of {} out of core in {wall:.1} s ({:.1} ms/frame): {} phases, {} cells read ({:.2} per non-empty cell per phase), peak {:.1} MiB of cells within --memory {:.1} MiB, {:.0} MiB of ray state for {} frames per phase; {:.2} M samples/frame",
        cameras.len(),
        source.describe(),
        wall * 1e3 / cameras.len().max(1) as f64,
        n_phases,
        loads,
        loads as f64 / (non_empty.max(1) * n_phases.max(1)) as f64,
        stats.cells.peak_bytes as f64 / 1048576.0,
        memory as f64 / 1048576.0,
        ray_state_mib,
        frames_per_phase,
        stats.work.march.samples as f64 / cameras.len().max(1) as f64 / 1e6,
    ));
    output::line(&format!("frames in {}{}", args.out.display(), written));
    Ok(())
}

/// Writes PNG frames (and the GIF) as they arrive; returns a note for the summary.
fn write_frames(
    dir: &Path,
    rx: mpsc::Receiver<(usize, Image)>,
    gif: bool,
    width: u32,
    height: u32,
) -> Result<String> {
    let gif_path = dir.join("animation.gif");
    let mut gif_writer = if gif && width <= 65535 && height <= 65535 {
        let file = std::fs::File::create(&gif_path)
            .with_context(|| format!("creating {}", gif_path.display()))?;
        Some(GifWriter::new(
            std::io::BufWriter::new(file),
            width,
            height,
            4,
        )?)
    } else {
        None
    };
    for (i, image) in rx {
        let path = dir.join(format!("frame_{i:04}.png"));
        let png = image.to_png()?;
        std::fs::write(&path, png).with_context(|| format!("writing {}", path.display()))?;
        if let Some(g) = gif_writer.as_mut() {
            g.add(&image)
                .with_context(|| format!("adding frame {i} to {}", gif_path.display()))?;
        }
    }
    Ok(match gif_writer {
        Some(_) => format!(", animation {}", gif_path.display()),
        None => String::new(),
    })
}

#[cfg(test)]
mod tests {
    use clap::Parser;
    use paravol_common::job::DEFAULT_SCENE_SIZE;

    use super::*;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        render: RenderArgs,
    }

    fn spec(flags: &[&str]) -> JobSpec {
        let mut argv = vec!["render"];
        argv.extend_from_slice(flags);
        Cli::parse_from(argv).render.spec_from_flags().unwrap().spec
    }

    #[test]
    fn parses_images() {
        assert_eq!(parse_image("256x128").unwrap(), (256, 128));
        assert!(parse_image("0x5").is_err());
        assert!(parse_image("big").is_err());
        assert!(parse_image("16385x2").is_err());
    }

    #[test]
    fn bare_flags_are_the_default_job() {
        // No flag: the spec's defaults, the demo's scene, orbit and tables.
        let bare = spec(&[]);
        let demo = JobSpec::demo_spec();
        assert_eq!(bare, JobSpec { name: None, ..demo });
        assert_eq!(bare.dataset.size, Some(DEFAULT_SCENE_SIZE));
        // The one memory parser: 64MB is 64 MiB, as it always was here.
        let m = spec(&["--memory", "64MB", "--tile", "8", "--prefetch", "2"]);
        assert_eq!(m.execution.cache_per_worker, ByteSize(64 << 20));
        assert_eq!((m.execution.tile_size, m.execution.prefetch_window), (8, 2));
    }

    #[test]
    fn input_files_are_named_relative_to_a_root() {
        let abs = Path::new("/data/volumes/head.nii.gz");
        assert_eq!(
            relative_to_root(abs, None).unwrap(),
            (PathBuf::from("/data/volumes"), PathBuf::from("head.nii.gz"))
        );
        assert_eq!(
            relative_to_root(Path::new("volumes/head.nii"), None).unwrap(),
            (PathBuf::from("."), PathBuf::from("volumes/head.nii"))
        );
        assert_eq!(
            relative_to_root(Path::new("../head.nii"), None).unwrap(),
            (PathBuf::from(".."), PathBuf::from("head.nii"))
        );
        let s = spec(&["--input", "/data/x.pvs", "--cell", "8"]);
        assert_eq!(s.dataset.store.as_deref(), Some("x.pvs"));
        assert_eq!(s.execution.cell_size, Some(8));
        let f = spec(&["--input", "/data/x.nrrd"]);
        assert_eq!(f.dataset.file.as_deref(), Some("x.nrrd"));
        assert_eq!(f.dataset.size, None);
    }
}
