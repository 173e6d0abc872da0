//! `paravol check job.toml`: validates a job file without a coordinator —
//! parses it, resolves it against a data root (opening the dataset's header,
//! as a coordinator would) and prints the resolved job.
//!
//! Invariants:
//! - it resolves exactly as the coordinator and `render --job` do (the same
//!   `JobSpec::resolve` through a `DataRoot`), so a job it accepts is one
//!   they accept;
//! - an error names the file, the field and the reason, and the command
//!   exits non-zero;
//! - `submit` runs the same checks ([`validate_for_submit`]) before it
//!   connects.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use paravol_common::job::{ByteSize, DatasetRef, JobSpec, ResolvedJob};
use paravol_daemon::DataRoot;
use serde::Serialize;

use crate::output;

/// Arguments of `paravol check`.
#[derive(Debug, Clone, Args)]
pub struct CheckArgs {
    /// The job file.
    pub job: PathBuf,
    /// Directory the job's dataset paths are relative to [default: the
    /// current directory].
    #[arg(long, default_value = ".")]
    pub data_root: PathBuf,
    /// Print the resolved job as JSON.
    #[arg(long)]
    pub json: bool,
}

/// What `check` prints about a resolved job.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Job name.
    pub name: String,
    /// `scene NAME SIZE`, `store PATH` or `file PATH`.
    pub dataset: String,
    /// Volume dims in voxels.
    pub dims: [u32; 3],
    /// Voxel spacing.
    pub spacing: [f32; 3],
    /// Number of frames.
    pub frames: u32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Tile edge, pixels (the most a worker is dealt).
    pub tile_size: u32,
    /// The fewest tiles a worker should get: the edge is halved until each
    /// has this many (0: never).
    pub tiles_per_node: u32,
    /// Cell edge, voxels.
    pub cell_size: u32,
    /// Cells of the grid.
    pub cells: u64,
    /// Scheduling algorithm.
    pub algorithm: String,
    /// Cache per worker, bytes.
    pub cache_bytes: u64,
    /// Frames per phase.
    pub frames_per_phase: u32,
    /// Prefetch window, cells.
    pub prefetch_window: u32,
    /// Cell transport.
    pub transport: String,
    /// Out-of-core one-process render.
    pub out_of_core: bool,
}

impl Summary {
    /// The summary of a resolved job.
    pub fn of(job: &ResolvedJob) -> Summary {
        let cell = u64::from(job.cell_size.max(1));
        let cells = job
            .dims
            .to_array()
            .iter()
            .map(|&d| u64::from(d).div_ceil(cell))
            .product();
        let dataset = match &job.dataset {
            DatasetRef::Scene { name, size } => format!("scene {name} {size}"),
            DatasetRef::Store { path } => format!("store {}", path.display()),
            DatasetRef::File { path } => format!("file {}", path.display()),
        };
        Summary {
            name: job.name.clone(),
            dataset,
            dims: job.dims.to_array(),
            spacing: job.spacing.to_array(),
            frames: job.frames(),
            width: job.width,
            height: job.height,
            tile_size: job.tile_size,
            tiles_per_node: job.params.tiles_per_node,
            cell_size: job.cell_size,
            cells,
            algorithm: format!("{:?}", job.params.kind),
            cache_bytes: job.params.cache_bytes,
            frames_per_phase: job.params.frames_per_phase,
            prefetch_window: job.params.prefetch_window,
            transport: job.transport.name().to_string(),
            out_of_core: job.out_of_core,
        }
    }

    /// The human form, one `key: value` per line.
    pub fn text(&self) -> String {
        let [x, y, z] = self.dims;
        [
            format!("name: {}", self.name),
            format!("dataset: {}", self.dataset),
            format!("dims: {x}x{y}x{z} voxels, spacing {:?}", self.spacing),
            format!("frames: {}", self.frames),
            format!("image: {}x{}", self.width, self.height),
            if self.tiles_per_node == 0 {
                format!("tiles: {}² px", self.tile_size)
            } else {
                format!(
                    "tiles: {}² px, halved until each worker has {}",
                    self.tile_size, self.tiles_per_node
                )
            },
            format!("cells: {} of {}³ voxels", self.cells, self.cell_size),
            format!("algorithm: {}", self.algorithm),
            format!("cache per worker: {}", ByteSize(self.cache_bytes)),
            format!("frames per phase: {}", self.frames_per_phase),
            format!("prefetch window: {} cells", self.prefetch_window),
            format!("transport: {}", self.transport),
            format!("out of core: {}", self.out_of_core),
        ]
        .join("\n")
    }
}

/// Parses and resolves a job file's text against a data root: the check
/// both `check` and `submit` run.
pub fn resolve(job: &Path, text: &str, data_root: &Path) -> Result<ResolvedJob> {
    JobSpec::from_toml(text)
        .and_then(|spec| spec.resolve(&DataRoot::new(data_root)))
        .with_context(|| format!("job {}", job.display()))
}

/// What `submit` checks before it connects: every field that needs no
/// file, and the whole resolve when the dataset is a scene (it needs no
/// file) or when `data_root` names a local copy of the coordinator's.
pub fn validate_for_submit(job: &Path, text: &str, data_root: Option<&Path>) -> Result<()> {
    let spec = JobSpec::from_toml(text)
        .and_then(|spec| spec.validate().map(|()| spec))
        .with_context(|| format!("job {}", job.display()))?;
    match data_root {
        Some(root) => resolve(job, text, root).map(drop),
        None if spec.dataset.scene.is_some() => resolve(job, text, Path::new(".")).map(drop),
        None => Ok(()),
    }
}

/// Runs `paravol check`.
pub fn run(args: &CheckArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.job)
        .with_context(|| format!("reading job {}", args.job.display()))?;
    let job = resolve(&args.job, &text, &args.data_root)?;
    let summary = Summary::of(&job);
    if args.json {
        output::line(&serde_json::to_string_pretty(&summary).context("the summary as JSON")?);
    } else {
        output::line(&format!("{}: ok\n{}", args.job.display(), summary.text()));
    }
    Ok(())
}
