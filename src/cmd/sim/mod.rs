//! `paravol sim`: the simulated cluster. `run` simulates one job,
//! `calibrate` measures the cost model on this machine, `figures`
//! reproduces the shapes of the seed's results as JSON and charts.
//!
//! Invariant: this module parses, calls and prints; scenarios, the fit and
//! the simulator live in `paravol_common::sim`.

mod calibrate;
mod figures;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use paravol_common::render::sample::Interp;
use paravol_common::schedule::SchedulerKind;
use paravol_common::sim::CostModel;
use paravol_common::sim::scenario::Scenario;
use serde_json::json;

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
    #[arg(long, default_value = "64MiB", value_parser = crate::cmd::input::byte_count)]
    pub cache: u64,
    /// RayFront prefetch window.
    #[arg(long, default_value_t = 4)]
    pub prefetch: u32,
    /// Tile edge in pixels.
    #[arg(long, default_value_t = 8)]
    pub tile: u32,
    /// The fewest tiles a node is dealt: the tile edge is halved until each
    /// node has this many (0: keep --tile).
    #[arg(long, default_value_t = paravol_common::schedule::params::DEFAULT_TILES_PER_NODE)]
    pub tiles_per_node: u32,
    /// Network preset: t3d, gige, fast-ethernet, ethernet-bus.
    #[arg(long, default_value = "gige")]
    pub network: String,
    /// Multiply compute costs (e.g. to model slower nodes).
    #[arg(long, default_value_t = 1.0)]
    pub slowdown: f64,
    /// Cost model JSON from `paravol sim calibrate` (default: built in).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// The seed's setting (Table 3.1), as `sim figures` runs its speedup
    /// and load-balance scenarios: nearest sampling, no shading, cells
    /// that travel raw (a copy, not a decompression). Without it: trilinear,
    /// shaded, compressed cells, as paravol renders by default. Add the
    /// figures' `--slowdown` (logged by `sim figures`), `--network t3d`
    /// and cache to reproduce one of their rows.
    #[arg(long)]
    pub seed_setting: bool,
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
    /// Only these figures (speedup, fpp, traversal, cache, cellsize, loadbalance, jumps);
    /// the others keep their entries in summary.json.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Also write the generated tables into this Markdown file, between its
    /// `<!-- sim:speedup -->` and `<!-- /sim:speedup -->` markers (e.g. docs/simulation.md).
    #[arg(long)]
    pub doc: Option<PathBuf>,
}

/// Runs `paravol sim`.
pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Run(args) => run_one(&args),
        SimCommand::Calibrate(args) => calibrate::calibrate(&args),
        SimCommand::Figures(args) => figures::figures(&args),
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

fn run_one(args: &RunArgs) -> Result<()> {
    let cost = load_cost(args.calibration.as_deref())?;
    let algorithm = SchedulerKind::parse(&args.algorithm)
        .with_context(|| format!("unknown algorithm `{}`", args.algorithm))?;
    if args.nodes == 0 || args.nodes > 4096 {
        bail!("--nodes {} must be between 1 and 4096", args.nodes);
    }
    let seed = Scenario::seed(&args.scene, args.size, args.cell);
    let sc = Scenario {
        scene: args.scene.clone(),
        size: args.size,
        cell: args.cell,
        image: args.size,
        frames: args.frames,
        step_deg: args.orbit_step,
        jump_every: args.jump_every,
        alpha: 0.01,
        interp: if args.seed_setting {
            seed.interp
        } else {
            Interp::Trilinear
        },
        shading: if args.seed_setting {
            seed.shading
        } else {
            true
        },
        tile: args.tile,
        tiles_per_node: args.tiles_per_node,
        nodes: args.nodes,
        algorithm,
        frames_per_phase: args.frames_per_phase,
        prefetch: args.prefetch,
        cache_bytes: args.cache,
        network: args.network.clone(),
        slowdown: args.slowdown,
        copy_cells: if args.seed_setting {
            seed.copy_cells
        } else {
            false
        },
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
        let got: Vec<u64> = r
            .per_node
            .iter()
            .map(|n| {
                n.stats
                    .received_per_phase
                    .get(p.index as usize)
                    .copied()
                    .unwrap_or(0)
            })
            .collect();
        output::line(&format!(
            "  phase {} ({} frames): {} — {}; cells received per node {}–{}",
            p.index,
            p.frames,
            p.algorithm,
            p.reason,
            got.iter().min().unwrap_or(&0),
            got.iter().max().unwrap_or(&0)
        ));
    }
    let (from_neighbours, misses) = r.neighbour_totals();
    let max_poll = r
        .per_node
        .iter()
        .map(|n| n.max_poll_units)
        .max()
        .unwrap_or(0);
    output::line(&format!(
        "  {from_neighbours} cells from ring neighbours ({misses} neighbour misses); largest poll {max_poll} work units (budget {})",
        paravol_common::sim::poll_budget(&CostModel {
            slowdown: args.slowdown,
            ..cost.clone()
        })
    ));
    output::line(&format!(
        "  {:.2} ms/frame from t = 0, {:.2} ms/frame after the initial distribution",
        r.ms_per_frame(),
        r.ms_per_frame_after_distribution()
    ));
    Ok(())
}
