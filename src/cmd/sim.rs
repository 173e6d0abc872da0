//! `paravol sim`: the simulated cluster. `run` simulates one job,
//! `calibrate` measures the cost model on this machine, `figures`
//! reproduces the shapes of the seed's results as JSON and charts.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use paravol_common::camera::{Axis, Camera, Keyframe, Projection, ViewPath};
use paravol_common::render::kernel::Shading;
use paravol_common::render::sample::Interp;
use paravol_common::render::{FrameRenderer, RenderSettings};
use paravol_common::scene::{SceneSource, make_scene};
use paravol_common::schedule::{AlgoParams, JobPlan, NodeId, SchedulerKind};
use paravol_common::sim::{CostModel, NetworkConfig, SimConfig, SimResult, simulate};
use paravol_common::source::CellSource;
use paravol_common::tf::TransferFunction;
use rayon::prelude::*;
use serde::Serialize;
use serde_json::json;

use crate::chart::{Chart, Series};
use crate::output;

/// `paravol sim` subcommands.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Simulate one job and print its figures.
    Run(RunArgs),
    /// Measure the cost model (ns per sample, per segment, ...) on this machine.
    Calibrate(CalibrateArgs),
    /// Reproduce the seed's figures (speedup, frames per phase, traversals, cache size, cell size, jumps).
    Figures(FiguresArgs),
}

/// Arguments of `paravol sim run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Scene.
    #[arg(long, default_value = "capsid")]
    pub scene: String,
    /// Scene size.
    #[arg(long, default_value_t = 128)]
    pub size: u32,
    /// Cell edge.
    #[arg(long, default_value_t = 16)]
    pub cell: u32,
    /// Nodes.
    #[arg(long, default_value_t = 8)]
    pub nodes: u32,
    /// Algorithm: auto, cellflow, activeray, rayfront, scanline, spiral, hilbert.
    #[arg(long, default_value = "auto")]
    pub algorithm: String,
    /// Frames of the orbit.
    #[arg(long, default_value_t = 30)]
    pub frames: u32,
    /// Degrees between frames.
    #[arg(long, default_value_t = 1.0)]
    pub orbit_step: f32,
    /// Jump to a new view every N frames (0: smooth).
    #[arg(long, default_value_t = 0)]
    pub jump_every: u32,
    /// Frames per phase.
    #[arg(long, default_value_t = 10)]
    pub frames_per_phase: u32,
    /// Cache per node (e.g. 4MiB).
    #[arg(long, default_value = "64MiB", value_parser = super::input::byte_count)]
    pub cache: u64,
    /// RayFront prefetch window.
    #[arg(long, default_value_t = 4)]
    pub prefetch: u32,
    /// Tile edge in pixels.
    #[arg(long, default_value_t = 8)]
    pub tile: u32,
    /// Network preset: t3d, gige, fast-ethernet, ethernet-bus.
    #[arg(long, default_value = "gige")]
    pub network: String,
    /// Multiply compute costs (e.g. to model slower nodes).
    #[arg(long, default_value_t = 1.0)]
    pub slowdown: f64,
    /// Cost model JSON from `paravol sim calibrate` (default: built in).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Print the full result as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `paravol sim calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Also write the JSON to this file.
    #[arg(long)]
    pub write: Option<PathBuf>,
    /// Frames measured per configuration.
    #[arg(long, default_value_t = 6)]
    pub frames: u32,
}

/// Arguments of `paravol sim figures`.
#[derive(Debug, Args)]
pub struct FiguresArgs {
    /// Output directory for JSON and charts.
    #[arg(long, default_value = "docs/sim")]
    pub out: PathBuf,
    /// Smaller runs (fewer frames, fewer node counts) for a quick look.
    #[arg(long)]
    pub quick: bool,
    /// Cost model JSON from `paravol sim calibrate` (default: built in).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Only these figures (speedup, fpp, traversal, cache, cellsize, jumps).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
}

/// Runs `paravol sim`.
pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Run(args) => run_one(&args),
        SimCommand::Calibrate(args) => calibrate(&args),
        SimCommand::Figures(args) => figures(&args),
    }
}

fn load_cost(path: Option<&Path>) -> Result<CostModel> {
    match path {
        None => Ok(CostModel::default()),
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{} is not a cost model", p.display()))
        }
    }
}

/// One simulated job, described by plain values.
#[derive(Debug, Clone, Serialize)]
struct Scenario {
    scene: String,
    size: u32,
    cell: u32,
    image: u32,
    frames: u32,
    step_deg: f32,
    jump_every: u32,
    alpha: f32,
    interp: Interp,
    shading: bool,
    tile: u32,
    nodes: u32,
    algorithm: SchedulerKind,
    frames_per_phase: u32,
    prefetch: u32,
    cache_bytes: u64,
    network: String,
    slowdown: f64,
    /// Cells live in memory at their homes and travel raw, as in the seed:
    /// loading and receiving a cell cost a memory copy, not a store read and
    /// a decompression.
    copy_cells: bool,
}

/// Nanoseconds to copy one cell in memory on this machine.
const CELL_COPY_NS: f64 = 2_000.0;

impl Scenario {
    /// The seed's setting for a scene (Table 3.1): nearest, no shading,
    /// opacity 0.01, one pixel per voxel, 8x8 tiles.
    fn seed(scene: &str, size: u32, cell: u32) -> Scenario {
        Scenario {
            scene: scene.to_string(),
            size,
            cell,
            image: size,
            frames: 30,
            step_deg: 1.0,
            jump_every: 0,
            alpha: 0.01,
            interp: Interp::Nearest,
            shading: false,
            tile: 8,
            nodes: 1,
            algorithm: SchedulerKind::RayFront,
            frames_per_phase: 10,
            prefetch: 4,
            cache_bytes: 1 << 30,
            network: "t3d".into(),
            slowdown: 1.0,
            copy_cells: true,
        }
    }

    fn source(&self) -> Result<Arc<SceneSource>> {
        Ok(Arc::new(SceneSource::new(
            make_scene(&self.scene, self.size)?,
            self.cell,
        )?))
    }

    fn cameras(&self, src: &SceneSource) -> Vec<Camera> {
        let dims = src.grid().dims();
        if self.jump_every == 0 {
            let path = ViewPath::Orbit {
                axis: Axis::Y,
                start_deg: 5.0,
                step_deg: self.step_deg,
                frames: self.frames,
                distance: paravol_common::camera::DEFAULT_ORBIT_DISTANCE,
                elevation_deg: 0.0,
            };
            return path.cameras(dims, src.spacing(), Projection::Orthographic, 1.02);
        }
        // Smooth runs of `jump_every` frames, each from a new direction.
        let mut keys = Vec::new();
        let mut frames_left = self.frames;
        let mut k = 0u32;
        while frames_left > 0 {
            let run = self.jump_every.min(frames_left);
            let a = (37.0 + 113.0 * k as f32).to_radians();
            let b = (f32::from((k % 5) as u8) * 13.0 - 20.0).to_radians();
            let eye = |t: f32| {
                let a = a + (self.step_deg * t).to_radians();
                [
                    a.sin() * b.cos() * paravol_common::camera::DEFAULT_ORBIT_DISTANCE,
                    b.sin() * paravol_common::camera::DEFAULT_ORBIT_DISTANCE,
                    a.cos() * b.cos() * paravol_common::camera::DEFAULT_ORBIT_DISTANCE,
                ]
            };
            keys.push(Keyframe {
                eye: eye(0.0),
                target: [0.0; 3],
                up: [0.0, 1.0, 0.0],
                frames: run.max(2) - 1,
                jump: false,
            });
            keys.push(Keyframe {
                eye: eye((run.max(2) - 1) as f32),
                target: [0.0; 3],
                up: [0.0, 1.0, 0.0],
                frames: 1,
                jump: true,
            });
            frames_left -= run;
            k += 1;
        }
        let mut cams = ViewPath::Keyframes { keys }.cameras(
            dims,
            src.spacing(),
            Projection::Orthographic,
            1.02,
        );
        cams.truncate(self.frames as usize);
        cams
    }

    fn tf(&self) -> TransferFunction {
        TransferFunction {
            opacity: vec![
                [0.0, 0.0],
                [40.0, 0.0],
                [128.0, self.alpha],
                [255.0, self.alpha],
            ],
            color: vec![[0.0, 0.3, 0.5, 1.0], [255.0, 1.0, 1.0, 1.0]],
        }
    }

    fn settings(&self) -> RenderSettings {
        RenderSettings {
            interp: self.interp,
            shading: self.shading.then(Shading::default),
            ..RenderSettings::default()
        }
    }

    fn run(&self, cost: &CostModel) -> Result<SimResult> {
        let src = self.source()?;
        let cams = self.cameras(&src);
        let nodes: Vec<NodeId> = (0..self.nodes).map(NodeId).collect();
        let params = AlgoParams {
            kind: self.algorithm,
            frames_per_phase: self.frames_per_phase,
            prefetch_window: self.prefetch,
            cache_bytes: self.cache_bytes,
            ..AlgoParams::default()
        };
        let ranges = src.clone();
        let plan = JobPlan::new(
            src.grid(),
            src.spacing(),
            &|id| ranges.cell_range(id),
            &self.tf(),
            &self.settings(),
            &cams,
            self.image,
            self.image,
            self.tile,
            &nodes,
            params,
        )?;
        let network = NetworkConfig::preset(&self.network).with_context(|| {
            format!(
                "unknown network `{}` (known: {})",
                self.network,
                NetworkConfig::PRESETS.join(", ")
            )
        })?;
        let config = SimConfig {
            network,
            cost: CostModel {
                slowdown: self.slowdown,
                ns_per_cell_load: if self.copy_cells {
                    CELL_COPY_NS
                } else {
                    cost.ns_per_cell_load
                },
                ns_per_cell_receive: if self.copy_cells {
                    CELL_COPY_NS
                } else {
                    cost.ns_per_cell_receive
                },
                ..cost.clone()
            },
            check_invariants: false,
        };
        Ok(simulate(Arc::new(plan), src.as_ref(), &config)?)
    }

    /// Bytes of the whole volume as nodes hold cells (every cell, empty
    /// or not, as the seed's CS counts it: CS = total cache / volume).
    fn volume_bytes(&self) -> Result<u64> {
        let src = self.source()?;
        let side = u64::from(src.grid().block_side());
        Ok(u64::from(src.grid().n_cells()) * (side * side * side * 4 + 256))
    }
}

fn run_one(args: &RunArgs) -> Result<()> {
    let cost = load_cost(args.calibration.as_deref())?;
    let algorithm = SchedulerKind::parse(&args.algorithm)
        .with_context(|| format!("unknown algorithm `{}`", args.algorithm))?;
    if args.nodes == 0 || args.nodes > 4096 {
        bail!("--nodes {} must be between 1 and 4096", args.nodes);
    }
    let sc = Scenario {
        scene: args.scene.clone(),
        size: args.size,
        cell: args.cell,
        image: args.size,
        frames: args.frames,
        step_deg: args.orbit_step,
        jump_every: args.jump_every,
        alpha: 0.01,
        interp: Interp::Trilinear,
        shading: true,
        tile: args.tile,
        nodes: args.nodes,
        algorithm,
        frames_per_phase: args.frames_per_phase,
        prefetch: args.prefetch,
        cache_bytes: args.cache,
        network: args.network.clone(),
        slowdown: args.slowdown,
        copy_cells: false,
    };
    let started = Instant::now();
    let r = sc.run(&cost)?;
    if args.json {
        output::line(&serde_json::to_string_pretty(
            &json!({"scenario": sc, "result": r}),
        )?);
        return Ok(());
    }
    let received: u64 = r.cells_received();
    output::line(&format!(
        "simulated {} frames of {} {}^3 on {} nodes ({}, {}): {:.2} ms/frame, {} cells received ({:.1} per node per frame), {:.1}% of node time blocked on cells; {} cell loads; {:.1} s of real time",
        args.frames,
        args.scene,
        args.size,
        args.nodes,
        algorithm.name(),
        args.network,
        r.ms_per_frame(),
        received,
        received as f64 / f64::from(args.nodes) / f64::from(args.frames.max(1)),
        100.0 * r.blocked_fraction(),
        r.cell_loads,
        started.elapsed().as_secs_f64()
    ));
    for p in &r.phases {
        output::line(&format!(
            "  phase {} ({} frames): {} — {}",
            p.index, p.frames, p.algorithm, p.reason
        ));
    }
    Ok(())
}

/// Least squares with non-negative coefficients: the best fit over every
/// subset of features whose solution is non-negative.
fn nnls(rows: &[Vec<f64>], y: &[f64]) -> Vec<f64> {
    let k = rows.first().map_or(0, Vec::len);
    let mut best = (f64::INFINITY, vec![0.0; k]);
    for mask in 1u32..(1 << k) {
        let cols: Vec<usize> = (0..k).filter(|i| mask >> i & 1 == 1).collect();
        let m = cols.len();
        // Normal equations A^T A x = A^T y.
        let mut a = vec![vec![0.0; m + 1]; m];
        for (r, row) in rows.iter().enumerate() {
            for i in 0..m {
                for j in 0..m {
                    a[i][j] += row[cols[i]] * row[cols[j]];
                }
                a[i][m] += row[cols[i]] * y[r];
            }
        }
        // Gaussian elimination with partial pivoting.
        let mut ok = true;
        for c in 0..m {
            let p = (c..m)
                .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
                .unwrap_or(c);
            a.swap(c, p);
            if a[c][c].abs() < 1e-12 {
                ok = false;
                break;
            }
            let pivot = a[c].clone();
            for (r, row) in a.iter_mut().enumerate() {
                if r != c {
                    let f = row[c] / pivot[c];
                    for (x, p) in row.iter_mut().zip(&pivot).skip(c) {
                        *x -= f * p;
                    }
                }
            }
        }
        if !ok {
            continue;
        }
        let x: Vec<f64> = (0..m).map(|i| a[i][m] / a[i][i]).collect();
        if x.iter().any(|v| *v < 0.0) {
            continue;
        }
        let mut coef = vec![0.0; k];
        for (i, c) in cols.iter().enumerate() {
            coef[*c] = x[i];
        }
        let err: f64 = rows
            .iter()
            .zip(y)
            .map(|(row, yv)| {
                let p: f64 = row.iter().zip(&coef).map(|(a, b)| a * b).sum();
                (p - yv).powi(2)
            })
            .sum();
        if err < best.0 {
            best = (err, coef);
        }
    }
    best.1
}

/// Nanoseconds per ray-cell step of traversal (next cell, segment end),
/// measured by walking every ray of a capsid frame without sampling.
fn measure_walk_ns() -> Result<f64> {
    let src = SceneSource::new(make_scene("capsid", 128)?, 16)?;
    let lut = paravol_common::tf::Lut::new(&Scenario::seed("capsid", 128, 16).tf(), 1.0);
    let traversal = paravol_common::render::kernel::Traversal::new(
        src.grid(),
        src.grid()
            .ids()
            .map(|id| lut.is_transparent(src.cell_range(id)))
            .collect(),
    );
    let cams = ViewPath::orbit(Axis::Y, 5.0, 7.0, 4).cameras(
        src.grid().dims(),
        src.spacing(),
        Projection::Orthographic,
        1.02,
    );
    let mut steps = 0u64;
    let t = Instant::now();
    for cam in &cams {
        let g = paravol_common::camera::FrameGeometry::new(
            cam,
            128,
            128,
            src.grid().dims(),
            src.spacing(),
            1.0,
        )?;
        for y in 0..128 {
            for x in 0..128 {
                if let Some(r) = g.ray(x, y) {
                    steps += paravol_common::schedule::walk_cells(&r, &traversal, g.dt, |_, _| {});
                }
            }
        }
    }
    Ok(t.elapsed().as_nanos() as f64 / steps.max(1) as f64)
}

fn calibrate(args: &CalibrateArgs) -> Result<()> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let walk_ns = pool.install(measure_walk_ns)?;
    // (scene, size, alpha, interp, shading)
    let configs = [
        ("capsid", 128, 0.01, Interp::Trilinear, true),
        ("capsid", 128, 0.01, Interp::Nearest, false),
        ("capsid", 128, 1.0, Interp::Trilinear, true),
        ("capsid", 128, 0.2, Interp::Trilinear, false),
        ("simple", 128, 0.01, Interp::Trilinear, true),
        ("simple", 128, 0.5, Interp::Nearest, true),
        ("head", 128, 0.0, Interp::Trilinear, true),
        ("density", 128, 0.0, Interp::Trilinear, true),
    ];
    let mut rows = Vec::new();
    let mut ys = Vec::new();
    let mut totals = Vec::new();
    for (scene, size, alpha, interp, shading) in configs {
        let sc_scene = make_scene(scene, size)?;
        let tf = if alpha == 0.0 {
            sc_scene.preset()
        } else {
            Scenario {
                alpha,
                ..Scenario::seed(scene, size, 16)
            }
            .tf()
        };
        let source: Arc<dyn CellSource> = Arc::new(SceneSource::new(sc_scene, 16)?);
        let settings = RenderSettings {
            interp,
            shading: shading.then(Shading::default),
            ..RenderSettings::default()
        };
        let r = FrameRenderer::new(source.clone(), &tf, settings, 16, 1 << 30)?;
        let cams = ViewPath::orbit(Axis::Y, 5.0, 7.0, args.frames.max(2)).cameras(
            source.grid().dims(),
            source.spacing(),
            Projection::Orthographic,
            1.02,
        );
        pool.install(|| -> Result<()> {
            r.render(&cams[0], size, size)?;
            for cam in &cams {
                let t = Instant::now();
                let (_, s) = r.render(cam, size, size)?;
                let ns = t.elapsed().as_nanos() as f64;
                let m = s.march;
                // Every term is fitted, the per-segment cost too: a kernel
                // segment is not a planning walk step (that one is
                // measured directly, for the planners).
                rows.push(vec![
                    m.samples as f64,
                    m.samples_read as f64,
                    m.samples_composited as f64,
                    s.rays as f64,
                    m.segments as f64,
                    m.empty_segments as f64,
                ]);
                ys.push(ns);
                totals.push(ns);
            }
            Ok(())
        })?;
    }
    let coef = nnls(&rows, &ys);
    // Cell load (read a store cell, decompress, prepare) and receive
    // (decompress + prepare) costs, on capsid 128 in a temporary store.
    let src = SceneSource::new(make_scene("capsid", 128)?, 16)?;
    let lut = paravol_common::tf::Lut::new(&Scenario::seed("capsid", 128, 16).tf(), 1.0);
    let store_path =
        std::env::temp_dir().join(format!("paravol-calibrate-{}.pvs", std::process::id()));
    paravol_common::store::write_store(&src, &store_path, &mut |_, _| {})?;
    let store = paravol_common::store::StoreSource::open(&store_path)?;
    let ids: Vec<_> = src
        .grid()
        .ids()
        .filter(|id| !lut.is_transparent(src.cell_range(*id)))
        .collect();
    let t = Instant::now();
    let mut wires = Vec::new();
    for id in &ids {
        let raw = store.load_cell(*id)?;
        let _ = paravol_common::render::sample::PreparedCell::new(&raw, Some(&lut));
        wires.push((zstd::bulk::compress(&raw.voxels.to_le_bytes(), 1)?, raw));
    }
    let load_ns = t.elapsed().as_nanos() as f64 / ids.len().max(1) as f64;
    let _ = std::fs::remove_file(&store_path);
    let t = Instant::now();
    for (wire, raw) in &wires {
        let bytes = zstd::bulk::decompress(wire, raw.size_bytes())?;
        let voxels =
            paravol_common::volume::VoxelData::from_le_bytes(raw.voxels.voxel_type(), &bytes)
                .context("decoding a cell")?;
        let cell =
            paravol_common::cell::CellData::from_block(raw.id, raw.coords, raw.cell_size, voxels);
        let _ = paravol_common::render::sample::PreparedCell::new(&cell, Some(&lut));
    }
    let receive_ns = t.elapsed().as_nanos() as f64 / wires.len().max(1) as f64;
    let model = CostModel {
        ns_per_sample: coef[0],
        ns_per_read: coef[1],
        ns_per_composited: coef[2],
        ns_per_segment: coef[4],
        ns_per_empty_segment: coef[5],
        ns_per_ray: coef[3],
        ns_per_walk: walk_ns,
        ns_per_cell_load: load_ns,
        ns_per_cell_receive: receive_ns,
        slowdown: 1.0,
    };
    // How well the model explains the measurements.
    let mut errors: Vec<f64> = rows
        .iter()
        .zip(&totals)
        .map(|(row, total)| {
            let p: f64 = row.iter().zip(&coef).map(|(a, b)| a * b).sum::<f64>();
            ((p - total) / total).abs()
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let worst = errors.last().copied().unwrap_or(0.0);
    let median = errors.get(errors.len() / 2).copied().unwrap_or(0.0);
    let text = serde_json::to_string_pretty(&model)?;
    output::line(&text);
    output::line(&format!(
        "fit over {} frames of {} configurations (1 thread): relative error median {:.1}%, worst {:.1}%",
        ys.len(),
        configs.len(),
        100.0 * median,
        100.0 * worst
    ));
    if let Some(path) = &args.write {
        std::fs::write(path, format!("{text}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// One measured point of a figure.
#[derive(Debug, Serialize, Clone)]
struct Point {
    scenario: Scenario,
    ms_per_frame: f64,
    total_ms: f64,
    cells_received: u64,
    cells_received_per_node: f64,
    blocked_fraction: f64,
    ray_list_passes_per_node: f64,
    cell_loads: u64,
    bytes_on_wire: u64,
}

fn measure(sc: &Scenario, cost: &CostModel) -> Result<(Point, SimResult)> {
    let r = sc.run(cost)?;
    let n = f64::from(sc.nodes.max(1));
    let p = Point {
        scenario: sc.clone(),
        ms_per_frame: r.ms_per_frame(),
        total_ms: r.total_ns as f64 / 1e6,
        cells_received: r.cells_received(),
        cells_received_per_node: r.cells_received() as f64 / n,
        blocked_fraction: r.blocked_fraction(),
        ray_list_passes_per_node: r
            .per_node
            .iter()
            .map(|x| x.stats.ray_list_passes)
            .sum::<u64>() as f64
            / n,
        cell_loads: r.cell_loads,
        bytes_on_wire: r.per_node.iter().map(|x| x.bytes_sent).sum(),
    };
    Ok((p, r))
}

fn measure_all(scenarios: &[Scenario], cost: &CostModel) -> Result<Vec<(Point, SimResult)>> {
    scenarios.par_iter().map(|s| measure(s, cost)).collect()
}

fn write_json(dir: &Path, name: &str, value: &serde_json::Value) -> Result<()> {
    let path = dir.join(format!("{name}.json"));
    std::fs::write(&path, serde_json::to_string_pretty(value)? + "\n")
        .with_context(|| format!("writing {}", path.display()))
}

/// The factor that makes one simulated node as slow as one 150 MHz Alpha of
/// the seed's Cray T3D: the seed's capsid256 RayFront frame on one node
/// (Table 5.2, 14.74 s) over ours.
fn t3d_slowdown(cost: &CostModel, frames: u32) -> Result<f64> {
    let sc = Scenario {
        frames,
        ..Scenario::seed("capsid", 256, 16)
    };
    let r = sc.run(cost)?;
    Ok(14_740.0 / r.ms_per_frame().max(1e-6))
}

fn figures(args: &FiguresArgs) -> Result<()> {
    let cost = load_cost(args.calibration.as_deref())?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let want = |name: &str| args.only.is_empty() || args.only.iter().any(|o| o == name);
    let frames = if args.quick { 10 } else { 30 };
    let started = Instant::now();
    let slowdown = t3d_slowdown(&cost, frames)?;
    tracing::info!(slowdown, "a simulated node runs as fast as a T3D node");
    let mut summary = serde_json::Map::new();
    summary.insert("t3d_slowdown".into(), json!(slowdown));
    summary.insert("cost_model".into(), serde_json::to_value(&cost)?);
    if want("speedup") {
        summary.insert(
            "speedup".into(),
            fig_speedup(args, &cost, slowdown, frames)?,
        );
    }
    if want("fpp") {
        summary.insert("fpp".into(), fig_fpp(args, &cost, slowdown)?);
    }
    if want("traversal") {
        summary.insert(
            "traversal".into(),
            fig_traversal(args, &cost, slowdown, frames)?,
        );
    }
    if want("cache") {
        summary.insert("cache".into(), fig_cache(args, &cost, slowdown)?);
    }
    if want("cellsize") {
        summary.insert("cellsize".into(), fig_cellsize(args, &cost, slowdown)?);
    }
    if want("jumps") {
        summary.insert("jumps".into(), fig_jumps(args, &cost, slowdown, frames)?);
    }
    summary.insert(
        "real_seconds".into(),
        json!(started.elapsed().as_secs_f64()),
    );
    write_json(&args.out, "summary", &serde_json::Value::Object(summary))?;
    output::line(&format!(
        "figures in {} ({:.0} s)",
        args.out.display(),
        started.elapsed().as_secs_f64()
    ));
    Ok(())
}

/// Tables 3.2, 4.2, 5.2 and Figs 3.8, 4.7, 5.10, 7.1: speedup and efficiency.
fn fig_speedup(
    args: &FiguresArgs,
    cost: &CostModel,
    slowdown: f64,
    frames: u32,
) -> Result<serde_json::Value> {
    let nodes: Vec<u32> = if args.quick {
        vec![1, 4, 16, 64]
    } else {
        vec![1, 2, 4, 8, 16, 32, 64, 128]
    };
    let algos = [
        SchedulerKind::CellFlow,
        SchedulerKind::ActiveRay,
        SchedulerKind::RayFront,
    ];
    let mut out = serde_json::Map::new();
    for (scene, size, cell) in [("simple", 128u32, 8u32), ("capsid", 256, 16)] {
        let base = Scenario {
            frames,
            slowdown,
            ..Scenario::seed(scene, size, cell)
        };
        let volume = base.volume_bytes()?;
        let mut scenarios = Vec::new();
        for &a in &algos {
            for &n in &nodes {
                // CS 3.5 (§4.4.4): the caches of all nodes hold 3.5 volumes.
                let cache = ((volume as f64 * 3.5) / f64::from(n)).max(volume as f64 / 8.0) as u64;
                scenarios.push(Scenario {
                    algorithm: a,
                    nodes: n,
                    cache_bytes: if a == SchedulerKind::CellFlow {
                        volume * 2
                    } else {
                        cache
                    },
                    ..base.clone()
                });
            }
        }
        let results = measure_all(&scenarios, cost)?;
        let mut chart = Chart::new(
            &format!("{scene}{size}: speedup (simulated T3D, {frames} frames)"),
            "nodes",
            "speedup",
        );
        chart.log_x = true;
        chart.log_y = true;
        chart.series.push(Series::line(
            "ideal",
            nodes
                .iter()
                .map(|&n| (f64::from(n), f64::from(n)))
                .collect(),
        ));
        let mut rows = Vec::new();
        for &a in &algos {
            let pts: Vec<&Point> = results
                .iter()
                .map(|(p, _)| p)
                .filter(|p| p.scenario.algorithm == a)
                .collect();
            let t1 = pts
                .iter()
                .find(|p| p.scenario.nodes == 1)
                .map_or(1.0, |p| p.ms_per_frame);
            chart.series.push(Series::line(
                a.name(),
                pts.iter()
                    .map(|p| (f64::from(p.scenario.nodes), t1 / p.ms_per_frame))
                    .collect(),
            ));
            for p in pts {
                let s = t1 / p.ms_per_frame;
                rows.push(json!({
                    "algorithm": a.name(), "nodes": p.scenario.nodes,
                    "seconds_per_frame": p.ms_per_frame / 1e3, "speedup": s,
                    "efficiency": s / f64::from(p.scenario.nodes),
                    "cells_received_per_node": p.cells_received_per_node,
                    "blocked_fraction": p.blocked_fraction,
                }));
            }
        }
        chart.write(&args.out.join(format!("speedup-{scene}{size}")))?;
        out.insert(format!("{scene}{size}"), json!(rows));
    }
    let v = serde_json::Value::Object(out);
    write_json(&args.out, "speedup", &v)?;
    Ok(v)
}

/// Fig. 5.7: RayFront cells received and time vs frames per phase, 30 frames.
fn fig_fpp(args: &FiguresArgs, cost: &CostModel, slowdown: f64) -> Result<serde_json::Value> {
    let fpps = [1u32, 2, 3, 5, 6, 10, 15, 30];
    let base = Scenario {
        frames: 30,
        nodes: 16,
        slowdown,
        cache_bytes: 64 << 20,
        ..Scenario::seed("simple", 128, 8)
    };
    let scenarios: Vec<Scenario> = fpps
        .iter()
        .map(|&f| Scenario {
            frames_per_phase: f,
            ..base.clone()
        })
        .collect();
    let results = measure_all(&scenarios, cost)?;
    let mut cells = Chart::new(
        "simple128, 16 nodes, 30 frames: cells received per node",
        "frames per phase",
        "cells received per node",
    );
    cells.log_y = true;
    cells.series.push(Series::line(
        "rayfront",
        results
            .iter()
            .map(|(p, _)| {
                (
                    f64::from(p.scenario.frames_per_phase),
                    p.cells_received_per_node,
                )
            })
            .collect(),
    ));
    cells.write(&args.out.join("fpp-cells"))?;
    let mut time = Chart::new(
        "simple128, 16 nodes: time for 30 frames",
        "frames per phase",
        "seconds (simulated T3D)",
    );
    time.series.push(Series::line(
        "rayfront",
        results
            .iter()
            .map(|(p, _)| (f64::from(p.scenario.frames_per_phase), p.total_ms / 1e3))
            .collect(),
    ));
    time.write(&args.out.join("fpp-time"))?;
    let v = json!(
        results
            .iter()
            .map(|(p, _)| json!({
                "frames_per_phase": p.scenario.frames_per_phase,
                "cells_received_per_node": p.cells_received_per_node,
                "seconds_for_30_frames": p.total_ms / 1e3,
            }))
            .collect::<Vec<_>>()
    );
    write_json(&args.out, "fpp", &v)?;
    Ok(v)
}

/// Fig. 5.8: scan-line, spiral, Hilbert and RayFront traversal vs cache size.
fn fig_traversal(
    args: &FiguresArgs,
    cost: &CostModel,
    slowdown: f64,
    frames: u32,
) -> Result<serde_json::Value> {
    let base = Scenario {
        frames,
        nodes: 8,
        slowdown,
        tile: 32,
        frames_per_phase: 1,
        prefetch: 2,
        ..Scenario::seed("simple", 128, 8)
    };
    let side = 8u64 + 4;
    let per = side * side * side * 4 + 256;
    let caches = [4u64, 8, 16, 32, 64, 128, 256, 512];
    let algos = [
        SchedulerKind::Scanline,
        SchedulerKind::Spiral,
        SchedulerKind::Hilbert,
        SchedulerKind::RayFront,
    ];
    let scenarios: Vec<Scenario> = algos
        .iter()
        .flat_map(|&a| caches.iter().map(move |&c| (a, c)))
        .map(|(a, c)| Scenario {
            algorithm: a,
            cache_bytes: c * per,
            ..base.clone()
        })
        .collect();
    let results = measure_all(&scenarios, cost)?;
    let mut chart = Chart::new(
        &format!("simple128, 8 nodes: time for {frames} frames"),
        "cache per node (cells)",
        "seconds (simulated T3D)",
    );
    chart.log_x = true;
    let mut cells = Chart::new(
        "simple128, 8 nodes: cells received per node",
        "cache per node (cells)",
        "cells received per node",
    );
    cells.log_x = true;
    cells.log_y = true;
    let mut rows = Vec::new();
    for &a in &algos {
        let pts: Vec<&Point> = results
            .iter()
            .map(|(p, _)| p)
            .filter(|p| p.scenario.algorithm == a)
            .collect();
        chart.series.push(Series::line(
            a.name(),
            pts.iter()
                .map(|p| ((p.scenario.cache_bytes / per) as f64, p.total_ms / 1e3))
                .collect(),
        ));
        cells.series.push(Series::line(
            a.name(),
            pts.iter()
                .map(|p| {
                    (
                        (p.scenario.cache_bytes / per) as f64,
                        p.cells_received_per_node,
                    )
                })
                .collect(),
        ));
        for p in pts {
            rows.push(
                json!({"algorithm": a.name(), "cache_cells": p.scenario.cache_bytes / per,
                "seconds": p.total_ms / 1e3, "cells_received_per_node": p.cells_received_per_node}),
            );
        }
    }
    chart.write(&args.out.join("traversal-time"))?;
    cells.write(&args.out.join("traversal-cells"))?;
    let v = json!(rows);
    write_json(&args.out, "traversal", &v)?;
    Ok(v)
}

/// Figs. 4.5 and 4.6: ActiveRay time, ray-list passes and cells received vs
/// software-cache size (CS = total cache / volume) on 16 nodes.
fn fig_cache(args: &FiguresArgs, cost: &CostModel, slowdown: f64) -> Result<serde_json::Value> {
    let cs = [1.2f64, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 16.0];
    let mut out = serde_json::Map::new();
    let mut time = Chart::new(
        "ActiveRay, 16 nodes, 20 frames: time normalised to CS = 16",
        "CS (total cache / volume)",
        "normalised time",
    );
    let mut passes = Chart::new(
        "ActiveRay, 16 nodes, 20 frames: ray-list passes per node",
        "CS",
        "passes per node",
    );
    let mut cells = Chart::new(
        "ActiveRay, 16 nodes, 20 frames: cells received per node",
        "CS",
        "cells received per node",
    );
    for (scene, size, cell) in [("simple", 128u32, 8u32), ("capsid", 256, 16)] {
        let base = Scenario {
            frames: 20,
            step_deg: 3.0,
            nodes: 16,
            slowdown,
            algorithm: SchedulerKind::ActiveRay,
            ..Scenario::seed(scene, size, cell)
        };
        let volume = base.volume_bytes()?;
        let scenarios: Vec<Scenario> = cs
            .iter()
            .map(|&c| Scenario {
                cache_bytes: (volume as f64 * c / 16.0) as u64,
                ..base.clone()
            })
            .collect();
        let results = measure_all(&scenarios, cost)?;
        let t16 = results.last().map_or(1.0, |(p, _)| p.total_ms);
        let name = format!("{scene}{size}");
        time.series.push(Series::line(
            &name,
            results
                .iter()
                .zip(&cs)
                .map(|((p, _), c)| (*c, p.total_ms / t16))
                .collect(),
        ));
        passes.series.push(Series::line(
            &name,
            results
                .iter()
                .zip(&cs)
                .map(|((p, _), c)| (*c, p.ray_list_passes_per_node))
                .collect(),
        ));
        cells.series.push(Series::line(
            &name,
            results
                .iter()
                .zip(&cs)
                .map(|((p, _), c)| (*c, p.cells_received_per_node))
                .collect(),
        ));
        out.insert(
            name,
            json!(results.iter().zip(&cs).map(|((p, _), c)| json!({
                "cs": c, "normalised_time": p.total_ms / t16, "seconds_per_frame": p.ms_per_frame / 1e3,
                "ray_list_passes_per_node": p.ray_list_passes_per_node,
                "cells_received_per_node": p.cells_received_per_node,
            })).collect::<Vec<_>>()),
        );
    }
    time.write(&args.out.join("cache-time"))?;
    passes.write(&args.out.join("cache-passes"))?;
    cells.write(&args.out.join("cache-cells"))?;
    let v = serde_json::Value::Object(out);
    write_json(&args.out, "cache", &v)?;
    Ok(v)
}

/// Table 4.1: ActiveRay frame time vs cell size, capsid256 on 16 nodes, CS 3.5.
fn fig_cellsize(args: &FiguresArgs, cost: &CostModel, slowdown: f64) -> Result<serde_json::Value> {
    let mut rows = Vec::new();
    let mut scenarios = Vec::new();
    for cell in [8u32, 16, 32] {
        let base = Scenario {
            frames: 10,
            step_deg: 3.0,
            nodes: 16,
            slowdown,
            algorithm: SchedulerKind::ActiveRay,
            ..Scenario::seed("capsid", 256, cell)
        };
        let volume = base.volume_bytes()?;
        scenarios.push(Scenario {
            cache_bytes: (volume as f64 * 3.5 / 16.0) as u64,
            ..base
        });
    }
    let results = measure_all(&scenarios, cost)?;
    let mut chart = Chart::new(
        "capsid256, ActiveRay, 16 nodes, CS 3.5",
        "cell edge (voxels)",
        "seconds per frame (simulated T3D)",
    );
    chart.log_x = true;
    chart.series.push(Series::line(
        "activeray",
        results
            .iter()
            .map(|(p, _)| (f64::from(p.scenario.cell), p.ms_per_frame / 1e3))
            .collect(),
    ));
    chart.write(&args.out.join("cellsize"))?;
    for (p, _) in &results {
        rows.push(
            json!({"cell": p.scenario.cell, "seconds_per_frame": p.ms_per_frame / 1e3,
            "cells_received_per_node": p.cells_received_per_node}),
        );
    }
    let v = json!(rows);
    write_json(&args.out, "cellsize", &v)?;
    Ok(v)
}

/// Fig. 4.4: ActiveRay cells fetched per frame, smooth vs jumping every ten frames.
fn fig_jumps(
    args: &FiguresArgs,
    cost: &CostModel,
    slowdown: f64,
    frames: u32,
) -> Result<serde_json::Value> {
    let base = Scenario {
        frames,
        step_deg: 3.0,
        nodes: 16,
        slowdown,
        algorithm: SchedulerKind::ActiveRay,
        ..Scenario::seed("capsid", 256, 16)
    };
    let volume = base.volume_bytes()?;
    let smooth = Scenario {
        cache_bytes: (volume as f64 * 3.5 / 16.0) as u64,
        ..base
    };
    let jumpy = Scenario {
        jump_every: 10,
        ..smooth.clone()
    };
    let results = measure_all(&[smooth, jumpy], cost)?;
    let mut chart = Chart::new(
        "capsid256, ActiveRay, 16 nodes: cells fetched per frame",
        "frame",
        "cells fetched (all nodes)",
    );
    let mut rows = serde_json::Map::new();
    for ((p, r), name) in results.iter().zip(["smooth", "jump every 10 frames"]) {
        let n = r
            .per_node
            .first()
            .map_or(0, |x| x.stats.fetched_per_frame.len());
        let per_frame: Vec<u64> = (0..n)
            .map(|f| {
                r.per_node
                    .iter()
                    .map(|x| x.stats.fetched_per_frame.get(f).copied().unwrap_or(0))
                    .sum()
            })
            .collect();
        chart.series.push(Series::line(
            name,
            per_frame
                .iter()
                .enumerate()
                .map(|(f, c)| (f as f64, *c as f64))
                .collect(),
        ));
        rows.insert(
            name.into(),
            json!({"seconds_per_frame": p.ms_per_frame / 1e3, "cells_per_frame": per_frame,
            "blocked_fraction": p.blocked_fraction}),
        );
    }
    chart.write(&args.out.join("jumps"))?;
    let v = serde_json::Value::Object(rows);
    write_json(&args.out, "jumps", &v)?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nnls_recovers_non_negative_coefficients() {
        let rows: Vec<Vec<f64>> = (0..20)
            .map(|i| vec![f64::from(i), f64::from(i * i % 7), 1.0])
            .collect();
        let y: Vec<f64> = rows.iter().map(|r| 3.0 * r[0] + 0.5 * r[1] + 2.0).collect();
        let c = nnls(&rows, &y);
        assert!(
            (c[0] - 3.0).abs() < 1e-6 && (c[1] - 0.5).abs() < 1e-6 && (c[2] - 2.0).abs() < 1e-6,
            "{c:?}"
        );
    }
}
