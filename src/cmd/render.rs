//! `paravol render`: one process, no cluster. Frames go to
//! `OUT/frame_0000.png` … and `OUT/animation.gif`.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use paravol_common::camera::{Axis, Camera, Projection, ViewPath};
use paravol_common::image::{GifWriter, Image};
use paravol_common::render::kernel::Shading;
use paravol_common::render::sample::Interp;
use paravol_common::render::{FrameRenderer, FrameStats, RenderSettings};
use paravol_common::tile::DEFAULT_TILE_SIZE;

use super::input::{InputArgs, Opened, transfer_function};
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

/// The camera path and image.
#[derive(Debug, Clone, Args)]
pub struct ViewArgs {
    /// Image size WxH (default: the volume's largest dim, at most 512, square).
    #[arg(long, value_parser = parse_image)]
    pub image: Option<(u32, u32)>,
    /// Number of frames of the orbit.
    #[arg(long, default_value_t = 120)]
    pub frames: u32,
    /// Degrees between frames of the orbit.
    #[arg(long, default_value_t = 1.0)]
    pub orbit_step: f32,
    /// Angle of the first frame, degrees.
    #[arg(long, default_value_t = 0.0)]
    pub orbit_start: f32,
    /// Orbit axis.
    #[arg(long, value_enum, default_value_t = AxisArg::Y)]
    pub axis: AxisArg,
    /// Eye elevation above the orbit plane, degrees.
    #[arg(long, default_value_t = 20.0)]
    pub elevation: f32,
    /// A view path in TOML (orbit or keyframes) instead of the orbit flags.
    #[arg(long)]
    pub path: Option<PathBuf>,
    /// Projection.
    #[arg(long, value_enum, default_value_t = ProjectionArg::Ortho)]
    pub projection: ProjectionArg,
    /// Zoom factor (2 shows half the width).
    #[arg(long, default_value_t = 1.0)]
    pub zoom: f32,
}

/// Sampling settings: everything that changes pixels besides volume and camera.
#[derive(Debug, Clone, Args)]
pub struct SamplingArgs {
    /// Interpolation.
    #[arg(long, value_enum, default_value_t = InterpArg::Trilinear)]
    pub interp: InterpArg,
    /// Step between samples, in voxels.
    #[arg(long, default_value_t = 1.0)]
    pub step: f32,
    /// Phong shading with three lights.
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub shading: Switch,
    /// Early ray termination threshold (1.0 turns it off).
    #[arg(long, default_value_t = 0.99)]
    pub early_termination: f32,
    /// Transfer function: a preset (simple, capsid, density, head, bone, soft) or a TOML file.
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
    /// Tile edge in pixels.
    #[arg(long, default_value_t = DEFAULT_TILE_SIZE)]
    pub tile: u32,
    /// Cell cache budget (e.g. 256MiB, 2GiB).
    #[arg(long, default_value = "256MiB", value_parser = parse_bytes)]
    pub memory: u64,
    /// Output directory.
    #[arg(long, default_value = "out/render")]
    pub out: PathBuf,
    /// Skip the animated GIF.
    #[arg(long)]
    pub no_gif: bool,
    /// Out-of-core RayFront (seed ch. 6): cells read one at a time in
    /// front-to-back order, each once per phase, within --memory.
    #[arg(long)]
    pub out_of_core: bool,
    /// Frames rendered together in one phase (out-of-core).
    #[arg(long, default_value_t = 10)]
    pub frames_per_phase: u32,
    /// Cells loaded ahead of the active one (out-of-core).
    #[arg(long, default_value_t = 4)]
    pub prefetch: u32,
}

/// Parses `WxH`.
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
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        return Err(format!(
            "image {w}x{h}: each side must be between 1 and 16384"
        ));
    }
    Ok((w, h))
}

/// Parses a byte size with an optional KiB/MiB/GiB (or K/M/G) suffix.
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let n: f64 = num
        .parse()
        .map_err(|_| format!("`{s}` is not a size like 64MiB"))?;
    let mult: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kb" | "kib" => 1024.0,
        "m" | "mb" | "mib" => 1024.0 * 1024.0,
        "g" | "gb" | "gib" => 1024.0 * 1024.0 * 1024.0,
        other => {
            return Err(format!(
                "unknown size unit `{other}` in `{s}` (use KiB, MiB or GiB)"
            ));
        }
    };
    let bytes = n * mult;
    if !(bytes.is_finite() && (1.0..1e15).contains(&bytes)) {
        return Err(format!("size `{s}` is out of range"));
    }
    Ok(bytes as u64)
}

impl SamplingArgs {
    /// The render settings these flags give.
    pub fn settings(&self) -> RenderSettings {
        RenderSettings {
            interp: match self.interp {
                InterpArg::Nearest => Interp::Nearest,
                InterpArg::Trilinear => Interp::Trilinear,
            },
            step_voxels: self.step,
            shading: (self.shading == Switch::On).then(Shading::default),
            early_termination: self.early_termination,
            background: [0.0, 0.0, 0.0],
        }
    }
}

impl ViewArgs {
    /// The view path.
    pub fn path(&self) -> Result<ViewPath> {
        let path = match &self.path {
            Some(file) => {
                let text = std::fs::read_to_string(file)
                    .with_context(|| format!("reading view path {}", file.display()))?;
                toml::from_str::<ViewPath>(&text)
                    .with_context(|| format!("view path {}", file.display()))?
            }
            None => ViewPath::Orbit {
                axis: match self.axis {
                    AxisArg::X => Axis::X,
                    AxisArg::Y => Axis::Y,
                    AxisArg::Z => Axis::Z,
                },
                start_deg: self.orbit_start,
                step_deg: self.orbit_step,
                frames: self.frames,
                distance: paravol_common::camera::DEFAULT_ORBIT_DISTANCE,
                elevation_deg: self.elevation,
            },
        };
        path.validate().context("view path")?;
        Ok(path)
    }

    /// Image size for a volume.
    pub fn image_size(&self, opened: &Opened) -> (u32, u32) {
        self.image.unwrap_or_else(|| {
            let side = opened.source.grid().dims().max_element().clamp(16, 512);
            (side, side)
        })
    }

    /// The projection.
    pub fn projection(&self) -> Projection {
        match self.projection {
            ProjectionArg::Ortho => Projection::Orthographic,
            ProjectionArg::Perspective => Projection::Perspective,
        }
    }

    /// Cameras for every frame.
    pub fn cameras(&self, opened: &Opened) -> Result<Vec<Camera>> {
        if !(self.zoom.is_finite() && self.zoom > 0.0 && self.zoom < 1e4) {
            bail!("--zoom {} must be a positive number", self.zoom);
        }
        let grid = opened.source.grid();
        Ok(self.path()?.cameras(
            grid.dims(),
            opened.source.spacing(),
            self.projection(),
            self.zoom,
        ))
    }
}

/// Median and spread of a set of timings.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Spread {
    /// Median.
    pub median: f64,
    /// 10th percentile.
    pub p10: f64,
    /// 90th percentile.
    pub p90: f64,
    /// Smallest.
    pub min: f64,
    /// Largest.
    pub max: f64,
    /// Samples.
    pub n: usize,
}

impl Spread {
    /// Summarises `values` (not empty).
    pub fn of(values: &[f64]) -> Spread {
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        Spread {
            median: at(0.5),
            p10: at(0.1),
            p90: at(0.9),
            min: v[0],
            max: v[v.len() - 1],
            n: v.len(),
        }
    }
}

/// Runs `paravol render`.
pub fn run(args: RenderArgs) -> Result<()> {
    let opened = args.input.open()?;
    let tf = transfer_function(args.sampling.tf.as_deref(), &opened)?;
    let settings = args.sampling.settings();
    let (width, height) = args.view.image_size(&opened);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if args.out_of_core {
        return run_out_of_core(&args, &opened, &tf, &settings, (width, height));
    }
    let renderer = FrameRenderer::new(
        opened.source.clone(),
        &tf,
        settings,
        args.tile,
        args.memory as usize,
    )
    .context("setting up the renderer")?;
    let cameras = args.view.cameras(&opened)?;
    let n_cells = renderer.empty_mask().len();
    let n_empty = renderer.empty_mask().iter().filter(|e| **e).count();
    tracing::info!(
        source = %opened.source.describe(),
        frames = cameras.len(),
        image = %format!("{width}x{height}"),
        cells = n_cells,
        empty_cells = n_empty,
        "rendering"
    );

    let bar = ProgressBar::new(cameras.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  ETA {eta}")
            .expect("invariant: a valid progress template"),
    );
    // PNG and GIF encoding run on their own thread, overlapping rendering.
    let (tx, rx) = mpsc::sync_channel::<(usize, Image)>(4);
    let out_dir = args.out.clone();
    let gif = !args.no_gif;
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
    let wall = started.elapsed().as_secs_f64();

    let spread = Spread::of(&times);
    let n = cameras.len().max(1) as f64;
    let cache = renderer.cache_stats();
    output::line(&format!(
        "rendered {} frames {width}x{height} of {} in {wall:.1} s: {:.1} ms/frame median (p10 {:.1}, p90 {:.1}); \
         {:.2} M samples/frame, {:.0}% of cells empty and skipped, {} cells loaded (peak cache {:.0} MiB)",
        cameras.len(),
        opened.source.describe(),
        spread.median,
        spread.p10,
        spread.p90,
        total.march.samples as f64 / n / 1e6,
        100.0 * n_empty as f64 / n_cells.max(1) as f64,
        cache.loads,
        cache.peak_bytes as f64 / (1024.0 * 1024.0),
    ));
    output::line(&format!("frames in {}{}", args.out.display(), written));
    Ok(())
}

/// `paravol render --out-of-core`: the one-node RayFront of ch. 6.
fn run_out_of_core(
    args: &RenderArgs,
    opened: &Opened,
    tf: &paravol_common::tf::TransferFunction,
    settings: &RenderSettings,
    (width, height): (u32, u32),
) -> Result<()> {
    use paravol_common::schedule::local::run_local;
    use paravol_common::schedule::{AlgoParams, JobPlan, NodeId, SchedulerKind};
    let cameras = args.view.cameras(opened)?;
    let source = opened.source.clone();
    let ranges = source.clone();
    let params = AlgoParams {
        kind: SchedulerKind::RayFront,
        frames_per_phase: args.frames_per_phase.max(1),
        prefetch_window: args.prefetch,
        cache_bytes: args.memory,
        ..AlgoParams::default()
    };
    let plan = JobPlan::new(
        source.grid(),
        source.spacing(),
        &|id| ranges.cell_range(id),
        tf,
        settings,
        &cameras,
        width,
        height,
        args.tile,
        &[NodeId(0)],
        params,
    )
    .context("planning the out-of-core render")?;
    let per_cell = paravol_common::schedule::auto::prepared_cell_bytes(&plan);
    if args.memory < per_cell {
        bail!(
            "--memory {} is smaller than one prepared cell ({} bytes for cell size {}); give at least {} bytes",
            args.memory,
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
        memory_mib = args.memory as f64 / 1048576.0,
        "out-of-core rendering"
    );
    let plan = std::sync::Arc::new(plan);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let (tx, rx) = mpsc::sync_channel::<(usize, Image)>(4);
    let out_dir = args.out.clone();
    let gif = !args.no_gif;
    let writer = std::thread::spawn(move || write_frames(&out_dir, rx, gif, width, height));
    let bar = ProgressBar::new(cameras.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  ETA {eta}")
            .expect("invariant: a valid progress template"),
    );
    let n_tiles = plan.tiles.tiles.len();
    let bg = paravol_common::schedule::background(&plan);
    let mut pending: std::collections::BTreeMap<u32, (Image, usize)> =
        std::collections::BTreeMap::new();
    let mut next_frame = 0u32;
    let started = Instant::now();
    let mut send_error = false;
    let stats = run_local(plan.clone(), source.clone(), |tile| {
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
    let ray_state_mib =
        (f64::from(width) * f64::from(height) * f64::from(args.frames_per_phase.max(1)))
            * std::mem::size_of::<paravol_common::render::front::FrontRay>() as f64
            / 1048576.0;
    output::line(&format!(
        "rendered {} frames {width}x{height} of {} out of core in {wall:.1} s ({:.1} ms/frame): {} phases, {} cells read ({:.2} per non-empty cell per phase), peak {:.1} MiB of cells within --memory {:.1} MiB, {:.0} MiB of ray state for {} frames per phase; {:.2} M samples/frame",
        cameras.len(),
        source.describe(),
        wall * 1e3 / cameras.len().max(1) as f64,
        n_phases,
        loads,
        loads as f64 / (non_empty.max(1) * n_phases.max(1)) as f64,
        stats.cells.peak_bytes as f64 / 1048576.0,
        args.memory as f64 / 1048576.0,
        ray_state_mib,
        args.frames_per_phase,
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
    use super::*;

    #[test]
    fn parses_sizes_and_images() {
        assert_eq!(parse_bytes("64MiB").unwrap(), 64 << 20);
        assert_eq!(parse_bytes("2G").unwrap(), 2 << 30);
        assert_eq!(parse_bytes("4096").unwrap(), 4096);
        assert!(parse_bytes("12 parsecs").is_err());
        assert!(parse_bytes("-5M").is_err());
        assert_eq!(parse_image("256x128").unwrap(), (256, 128));
        assert!(parse_image("0x5").is_err());
        assert!(parse_image("big").is_err());
    }
}
