//! `paravol convert IN OUT`: a volume file (or a scene) into the bricked
//! store, one cell at a time.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use paravol_common::format;
use paravol_common::store::{StoreSource, read_whole_volume, write_store};

use super::input::InputArgs;
use crate::output;

/// Arguments of `paravol convert`.
#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// `IN OUT`: the input volume file and the output: a store (.pvs), or
    /// raw voxels with a JSON sidecar (.raw, for other renderers); with
    /// --scene, only `OUT`.
    #[arg(required = true, num_args = 1..=2, value_name = "IN OUT")]
    pub paths: Vec<PathBuf>,
    /// Convert a built-in scene instead of a file.
    #[arg(long)]
    pub scene: Option<String>,
    /// Scene size in voxels.
    #[arg(long, default_value_t = 256)]
    pub size: u32,
    /// Cell edge in voxels.
    #[arg(long, default_value_t = paravol_common::cell::DEFAULT_CELL_SIZE)]
    pub cell: u32,
    /// Read the store back and check its voxels' SHA-256 against the input's.
    #[arg(long)]
    pub verify: bool,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Writes the whole volume as raw voxels (x fastest, little-endian) and a
/// JSON sidecar; a store input is read back cell by cell.
fn write_raw(
    args: &ConvertArgs,
    input: Option<&std::path::Path>,
    output: &std::path::Path,
) -> Result<()> {
    let volume = match (input, &args.scene) {
        (Some(path), _) if path.extension().is_some_and(|e| e == "pvs") => {
            read_whole_volume(&StoreSource::open(path)?)?
        }
        (Some(path), _) => format::read_volume(path)?,
        (None, scene) => {
            let scene =
                paravol_common::scene::make_scene(scene.as_deref().unwrap_or("capsid"), args.size)?;
            paravol_common::scene::scene_volume(scene.as_ref())
        }
    };
    format::write_raw(&volume, output).with_context(|| format!("writing {}", output.display()))?;
    let info = format::info(&volume);
    if args.json {
        output::line(&serde_json::to_string(&serde_json::json!({
            "output": output.display().to_string(), "format": "raw",
            "dims": info.dims, "voxel_type": format!("{:?}", info.voxel_type),
            "sha256": info.sha256,
        }))?);
        return Ok(());
    }
    output::line(&format!(
        "wrote {} and its JSON sidecar: {}x{}x{} {:?}, sha256 {}",
        output.display(),
        info.dims[0],
        info.dims[1],
        info.dims[2],
        info.voxel_type,
        info.sha256
    ));
    Ok(())
}

/// Runs `paravol convert`.
pub fn run(args: ConvertArgs) -> Result<()> {
    let (input_path, output) = match (&args.scene, args.paths.as_slice()) {
        (None, [input, output]) => (Some(input.clone()), output.clone()),
        (Some(_), [output]) => (None, output.clone()),
        (None, _) => bail!("give `paravol convert IN OUT`, or `paravol convert --scene NAME OUT`"),
        (Some(_), _) => {
            bail!("with --scene, give only the output store: `paravol convert --scene NAME OUT`")
        }
    };
    if output.extension().is_some_and(|e| e == "raw") {
        return write_raw(&args, input_path.as_deref(), &output);
    }
    if output.extension().is_none_or(|e| e != "pvs") {
        bail!(
            "the output {} must end in .pvs (a bricked store) or .raw (raw + JSON sidecar)",
            output.display()
        );
    }
    let input = InputArgs {
        scene: args.scene.clone(),
        input: input_path.clone(),
        size: args.size,
        cell: Some(args.cell),
    };
    let opened = input.open()?;
    let bar = ProgressBar::new(u64::from(opened.source.grid().n_cells()));
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} cells  ETA {eta}")
            .expect("invariant: a valid progress template"),
    );
    let started = Instant::now();
    let summary = write_store(opened.source.as_ref(), &output, &mut |done, _| {
        bar.set_position(u64::from(done))
    })
    .with_context(|| format!("writing {}", output.display()))?;
    bar.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    let mut report = serde_json::json!({
        "output": output.display().to_string(), "format": "pvs", "seconds": seconds,
        "cells_total": summary.cells_total, "cells_stored": summary.cells_stored,
        "cells_constant": summary.cells_constant, "volume_bytes": summary.volume_bytes,
        "file_bytes": summary.file_bytes, "zstd_ratio": summary.ratio,
    });
    if !args.json {
        output::line(&format!(
            "wrote {} in {:.1} s: {} cells, {} stored, {} constant (not stored); {:.1} MiB of voxels -> {:.1} MiB file (zstd ratio {:.2} on stored blocks)",
            output.display(),
            seconds,
            summary.cells_total,
            summary.cells_stored,
            summary.cells_constant,
            summary.volume_bytes as f64 / 1048576.0,
            summary.file_bytes as f64 / 1048576.0,
            summary.ratio,
        ));
    }
    if args.verify {
        let store = StoreSource::open(&output)?;
        let back = format::info(&read_whole_volume(&store)?);
        let original = match &input_path {
            Some(path) => format::info(&format::read_volume(path)?),
            None => {
                let scene = paravol_common::scene::make_scene(
                    args.scene.as_deref().unwrap_or("capsid"),
                    args.size,
                )?;
                format::info(&paravol_common::scene::scene_volume(scene.as_ref()))
            }
        };
        if back.sha256 != original.sha256 {
            bail!(
                "verification failed: the store's voxels hash to {} but the input's to {}",
                back.sha256,
                original.sha256
            );
        }
        report["verified_sha256"] = serde_json::Value::String(back.sha256.clone());
        if !args.json {
            output::line(&format!(
                "verified: sha256 {} matches the input",
                back.sha256
            ));
        }
    }
    if args.json {
        output::line(&serde_json::to_string(&report)?);
    }
    Ok(())
}
