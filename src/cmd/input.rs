//! Opening what to render: a built-in scene, a volume file or a store, and
//! choosing its transfer function (for `convert` and the benches; `render`
//! goes through a job spec). Its defaults are the job spec's.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use paravol_common::cell::DEFAULT_CELL_SIZE;
use paravol_common::format;
use paravol_common::job::{ByteSize, DEFAULT_SCENE, DEFAULT_SCENE_SIZE};
use paravol_common::scene::{SceneSource, make_scene};
use paravol_common::source::{CellSource, VolumeSource};
use paravol_common::store::StoreSource;
use paravol_common::tf::{TransferFunction, preset};

/// Where the volume comes from.
#[derive(Debug, Clone, Args)]
pub struct InputArgs {
    /// Built-in scene: simple, capsid, density or head.
    #[arg(long, conflicts_with = "input")]
    pub scene: Option<String>,
    /// Volume file (.raw+.json, .nii, .nii.gz, .mrc/.map/.ccp4, .nrrd/.nhdr) or bricked store (.pvs).
    #[arg(long, short)]
    pub input: Option<PathBuf>,
    /// Scene size in voxels along each axis.
    #[arg(long, default_value_t = DEFAULT_SCENE_SIZE)]
    pub size: u32,
    /// Cell edge in voxels (a store keeps the cell size it was written with).
    #[arg(long)]
    pub cell: Option<u32>,
}

/// An opened input: its cells and its default transfer function.
#[derive(Debug, Clone)]
pub struct Opened {
    /// The cells.
    pub source: Arc<dyn CellSource>,
    /// The scene's preset, or a preset scaled to the file's value range.
    pub default_tf: TransferFunction,
}

impl InputArgs {
    /// The cell size asked for, or the default.
    pub fn cell_size(&self) -> u32 {
        self.cell.unwrap_or(DEFAULT_CELL_SIZE)
    }

    /// Opens the input (default: the capsid scene).
    pub fn open(&self) -> Result<Opened> {
        let cell = self.cell_size();
        if let Some(path) = &self.input {
            return open_file(path, self.cell);
        }
        let name = self.scene.as_deref().unwrap_or(DEFAULT_SCENE);
        let scene = make_scene(name, self.size)
            .with_context(|| format!("--scene {name} --size {}", self.size))?;
        let default_tf = scene.preset();
        let source = SceneSource::new(scene, cell).with_context(|| format!("--cell {cell}"))?;
        Ok(Opened {
            source: Arc::new(source),
            default_tf,
        })
    }
}

/// Opens a volume file or a store.
fn open_file(path: &Path, cell: Option<u32>) -> Result<Opened> {
    let name = path
        .file_name()
        .map(|n| {
            n.to_string_lossy()
                .split('.')
                .next()
                .unwrap_or("volume")
                .to_string()
        })
        .unwrap_or_else(|| "volume".into());
    let is_store = path.extension().is_some_and(|e| e == "pvs");
    let source: Arc<dyn CellSource> = if is_store {
        let store =
            StoreSource::open(path).with_context(|| format!("opening store {}", path.display()))?;
        if let Some(c) = cell
            && c != store.grid().cell_size()
        {
            bail!(
                "{} was written with cell size {}; --cell {c} cannot change it (convert again with --cell {c})",
                path.display(),
                store.grid().cell_size()
            );
        }
        Arc::new(store)
    } else {
        let volume = format::read_volume(path)?;
        let c = cell.unwrap_or(DEFAULT_CELL_SIZE);
        Arc::new(
            VolumeSource::new(Arc::new(volume), c, &name).with_context(|| format!("--cell {c}"))?,
        )
    };
    let default_tf = preset("soft", source.value_range()).context("default transfer function")?;
    Ok(Opened { source, default_tf })
}

/// A byte-size flag (`--cache 64MB`) in bytes, through the one parser,
/// [`ByteSize::parse`].
pub fn byte_count(text: &str) -> Result<u64, String> {
    ByteSize::parse(text).map(|b| b.0)
}
