//! `paravol info FILE [--json]`: dims, voxel type, spacing, value range and
//! the SHA-256 of the decoded voxels (x fastest, little-endian).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use paravol_common::format;
use paravol_common::store::{StoreSource, read_whole_volume};

use crate::output;

/// Arguments of `paravol info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// A volume file or a bricked store (.pvs).
    pub file: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `paravol info`.
pub fn run(args: InfoArgs) -> Result<()> {
    let path = &args.file;
    let volume = if path.extension().is_some_and(|e| e == "pvs") {
        let store = StoreSource::open(path)?;
        read_whole_volume(&store)
            .with_context(|| format!("reading the voxels of {}", path.display()))?
    } else {
        format::read_volume(path)?
    };
    let info = format::info(&volume);
    if args.json {
        output::line(&serde_json::to_string_pretty(&info)?);
    } else {
        output::line(&format!("file:        {}", path.display()));
        output::line(&info.to_string());
    }
    Ok(())
}
