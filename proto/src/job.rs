//! The resolved job on the wire: [`ResolvedJob`] ↔ [`pb::ResolvedJob`], and
//! the coordinator's plan in brief ([`PlanSummary`]).
//!
//! Invariants:
//! - every float travels as its IEEE-754 bits, so a decoded job is equal to
//!   the encoded one bit for bit (cameras, spacing, transfer function,
//!   sampling) and pixels do not change with the transport of the job;
//! - a dataset path travels relative to the data root; the receiver's
//!   [`DatasetOpener`] (a worker's `paravol_daemon::DataRoot`) decides what
//!   it names, so a job can open nothing outside the receiver's data root;
//! - decoding holds the message to the limits a job file is held to (image
//!   side, frames, tile and cell size, cell count, cache, name length) and
//!   refuses anything else with an error naming the field; it never panics
//!   and allocates no more than the message already holds.

use std::path::{Path, PathBuf};

use paravol_common::camera::{Camera, Projection};
use paravol_common::job::{
    DatasetOpener, DatasetRef, MAX_CACHE_BYTES, MAX_CELL_SIZE, MAX_CELLS, MAX_FRAMES,
    MAX_FRAMES_PER_PHASE, MAX_IMAGE_SIDE, MAX_NAME_CHARS, MAX_PREFETCH_WINDOW, MAX_SCENE_SIZE,
    MAX_TILE_SIZE, MAX_TILES_PER_NODE, ResolvedJob,
};
use paravol_common::render::sample::Interp;
use paravol_common::render::shading::Shading;
use paravol_common::render::{Quality, RenderSettings};
use paravol_common::schedule::{AlgoParams, SchedulerKind};
use paravol_common::tf::TransferFunction;

use crate::{WireError, pb, transport_from_wire, transport_to_wire};

/// The coordinator's plan of an epoch, in brief: a worker whose own plan
/// has another screen layout refuses the epoch rather than send tiles the
/// coordinator would assemble wrongly.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PlanSummary {
    /// Square tiles of the screen layout.
    pub tiles: u32,
    /// CellFlow stripes of the screen layout.
    pub stripes: u32,
    /// One line per run of phases: algorithm and reason.
    pub phases: Vec<String>,
}

/// Most phase lines a plan summary may carry (one per phase at most).
const MAX_PHASE_LINES: usize = MAX_FRAMES as usize;

/// Most points in either transfer function list.
const MAX_TF_POINTS: usize = 1 << 16;

/// The summary onto the wire.
pub fn plan_to_wire(p: &PlanSummary) -> pb::PlanSummary {
    pb::PlanSummary {
        tiles: p.tiles,
        stripes: p.stripes,
        phases: p.phases.clone(),
    }
}

/// A summary off the wire.
pub fn plan_from_wire(p: pb::PlanSummary) -> Result<PlanSummary, WireError> {
    if p.phases.len() > MAX_PHASE_LINES {
        return Err(bad("plan.phases", format!("{} lines", p.phases.len())));
    }
    Ok(PlanSummary {
        tiles: p.tiles,
        stripes: p.stripes,
        phases: p.phases,
    })
}

/// A resolved job onto the wire. A store or file path must already be
/// relative to the sender's data root (see the module invariants); a path
/// that is not UTF-8 cannot travel.
pub fn job_to_wire(job: &ResolvedJob) -> Result<pb::ResolvedJob, WireError> {
    use pb::resolved_job::Dataset;
    let text = |field: &str, path: &Path| {
        path.to_str()
            .map(str::to_string)
            .ok_or_else(|| bad(field, format!("{} is not UTF-8", path.display())))
    };
    let dataset = match &job.dataset {
        DatasetRef::Scene { name, size } => Dataset::Scene(pb::SceneRef {
            name: name.clone(),
            size: *size,
        }),
        DatasetRef::Store { path } => Dataset::Store(text("dataset.store", path)?),
        DatasetRef::File { path } => Dataset::File(text("dataset.file", path)?),
    };
    let s = &job.settings;
    let p = &job.params;
    Ok(pb::ResolvedJob {
        name: job.name.clone(),
        dataset: Some(dataset),
        dims: Some(pb::Dims {
            x: job.dims.x,
            y: job.dims.y,
            z: job.dims.z,
        }),
        spacing: Some(vec_to_wire(job.spacing)),
        tf_opacity: job
            .tf
            .opacity
            .iter()
            .flatten()
            .map(|x| x.to_bits())
            .collect(),
        tf_color: job.tf.color.iter().flatten().map(|x| x.to_bits()).collect(),
        sampling: Some(pb::Sampling {
            interp: match s.interp {
                Interp::Nearest => pb::Interp::Nearest,
                Interp::Trilinear => pb::Interp::Trilinear,
            } as i32,
            step_voxels: s.step_voxels.to_bits(),
            shading: s.shading.as_ref().map(|sh| pb::ShadingBits {
                ambient: sh.ambient.to_bits(),
                diffuse: sh.diffuse.to_bits(),
                specular: sh.specular.to_bits(),
                shininess: sh.shininess,
                lights: sh.lights.iter().flatten().map(|x| x.to_bits()).collect(),
            }),
            early_termination: s.early_termination.to_bits(),
            background: s.background.iter().map(|x| x.to_bits()).collect(),
            quality: match s.quality {
                Quality::Exact => 0,
                Quality::Preclassified => 1,
                Quality::Quantised => 2,
            },
        }),
        cameras: job.cameras.iter().map(camera_to_wire).collect(),
        width: job.width,
        height: job.height,
        tile_size: job.tile_size,
        cell_size: job.cell_size,
        params: Some(pb::AlgoParams {
            kind: p.kind.name().into(),
            frames_per_phase: p.frames_per_phase,
            prefetch_window: p.prefetch_window,
            cache_bytes: p.cache_bytes,
            tile_block: p.tile_block,
            tiles_per_node: p.tiles_per_node,
            stripe_cyclicity: p.stripe_cyclicity,
            rays_per_chunk: p.rays_per_chunk,
            jump_degrees: p.jump_degrees.to_bits(),
            seed: p.seed,
        }),
        transport: transport_to_wire(job.transport) as i32,
        out_of_core: job.out_of_core,
    })
}

/// A resolved job off the wire, its store or file looked up through
/// `datasets` (a worker passes its own data root). Every limit is checked;
/// the dataset itself is not opened here ([`ResolvedJob::open_source`]
/// opens it and refuses one whose dims, spacing or cell size differ).
pub fn job_from_wire<O: DatasetOpener + ?Sized>(
    j: pb::ResolvedJob,
    datasets: &O,
) -> Result<ResolvedJob, WireError> {
    use pb::resolved_job::Dataset;
    if j.name.chars().count() > MAX_NAME_CHARS {
        return Err(bad(
            "name",
            format!("longer than {MAX_NAME_CHARS} characters"),
        ));
    }
    let locate = |field: &str, rel: &str| -> Result<PathBuf, WireError> {
        datasets
            .locate(field, Path::new(rel))
            .map_err(|e| bad(field, e.to_string()))
    };
    let dataset = match j.dataset {
        Some(Dataset::Scene(s)) => {
            if s.size == 0 || s.size > MAX_SCENE_SIZE {
                return Err(bad(
                    "dataset.size",
                    format!("{} is not in 1..={MAX_SCENE_SIZE}", s.size),
                ));
            }
            DatasetRef::Scene {
                name: s.name,
                size: s.size,
            }
        }
        Some(Dataset::Store(rel)) => DatasetRef::Store {
            path: locate("dataset.store", &rel)?,
        },
        Some(Dataset::File(rel)) => DatasetRef::File {
            path: locate("dataset.file", &rel)?,
        },
        None => return Err(bad("dataset", "missing".into())),
    };
    let dims = j.dims.ok_or_else(|| bad("dims", "missing".into()))?;
    let dims = glam::UVec3::new(dims.x, dims.y, dims.z);
    let side = |field: &str, v: u32, max: u32| {
        if (1..=max).contains(&v) {
            Ok(v)
        } else {
            Err(bad(field, format!("{v} is not in 1..={max}")))
        }
    };
    let cell_size = side("cell_size", j.cell_size, MAX_CELL_SIZE)?;
    if dims.min_element() == 0 {
        return Err(bad("dims", format!("{dims} has an empty axis")));
    }
    let cells = dims
        .as_u64vec3()
        .map(|d| d.div_ceil(u64::from(cell_size)))
        .element_product();
    if cells > MAX_CELLS {
        return Err(bad(
            "dims",
            format!("{dims} in {cell_size}³ cells is {cells} cells; at most {MAX_CELLS}"),
        ));
    }
    let spacing = vec_from_wire(j.spacing.as_ref(), "spacing")?;
    let tf = TransferFunction {
        opacity: points::<2>(&j.tf_opacity, "transfer_function.opacity")?,
        color: points::<4>(&j.tf_color, "transfer_function.color")?,
    };
    tf.validate()
        .map_err(|e| bad("transfer_function", e.to_string()))?;
    let settings = settings_from_wire(j.sampling)?;
    if j.cameras.is_empty() || j.cameras.len() > MAX_FRAMES as usize {
        return Err(bad(
            "cameras",
            format!("{} cameras; 1..={MAX_FRAMES} are accepted", j.cameras.len()),
        ));
    }
    let cameras = j
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| camera_from_wire(c, i))
        .collect::<Result<Vec<_>, _>>()?;
    let params = params_from_wire(j.params)?;
    Ok(ResolvedJob {
        name: j.name,
        dataset,
        dims,
        spacing,
        tf,
        settings,
        cameras,
        width: side("width", j.width, MAX_IMAGE_SIDE)?,
        height: side("height", j.height, MAX_IMAGE_SIDE)?,
        tile_size: side("tile_size", j.tile_size, MAX_TILE_SIZE)?,
        cell_size,
        params,
        transport: transport_from_wire(j.transport)?,
        out_of_core: j.out_of_core,
    })
}

fn bad(field: &str, reason: String) -> WireError {
    WireError::Malformed(format!("job field {field}: {reason}"))
}

fn vec_to_wire(v: glam::Vec3) -> pb::Vec3Bits {
    pb::Vec3Bits {
        x: v.x.to_bits(),
        y: v.y.to_bits(),
        z: v.z.to_bits(),
    }
}

/// A finite vector off the wire.
fn vec_from_wire(v: Option<&pb::Vec3Bits>, field: &str) -> Result<glam::Vec3, WireError> {
    let v = v.ok_or_else(|| bad(field, "missing".into()))?;
    let out = glam::Vec3::new(
        f32::from_bits(v.x),
        f32::from_bits(v.y),
        f32::from_bits(v.z),
    );
    if out.is_finite() {
        Ok(out)
    } else {
        Err(bad(field, format!("{out} is not finite")))
    }
}

/// Finite floats from their bits.
fn floats(bits: &[u32], field: &str) -> Result<Vec<f32>, WireError> {
    bits.iter()
        .map(|b| f32::from_bits(*b))
        .map(|x| {
            x.is_finite()
                .then_some(x)
                .ok_or_else(|| bad(field, format!("{x} is not finite")))
        })
        .collect()
}

/// Flattened points of `N` floats each.
fn points<const N: usize>(bits: &[u32], field: &str) -> Result<Vec<[f32; N]>, WireError> {
    if !bits.len().is_multiple_of(N) || bits.len() / N > MAX_TF_POINTS {
        return Err(bad(
            field,
            format!(
                "{} values are not up to {MAX_TF_POINTS} points of {N}",
                bits.len()
            ),
        ));
    }
    let values = floats(bits, field)?;
    Ok(values
        .chunks_exact(N)
        .map(|c| std::array::from_fn(|i| c[i]))
        .collect())
}

fn settings_from_wire(s: Option<pb::Sampling>) -> Result<RenderSettings, WireError> {
    let s = s.ok_or_else(|| bad("sampling", "missing".into()))?;
    let interp = match pb::Interp::try_from(s.interp) {
        Ok(pb::Interp::Nearest) => Interp::Nearest,
        Ok(pb::Interp::Trilinear) => Interp::Trilinear,
        Ok(pb::Interp::Unspecified) | Err(_) => {
            return Err(bad(
                "sampling.interp",
                format!("{} is neither nearest nor trilinear", s.interp),
            ));
        }
    };
    let background: [f32; 3] = floats(&s.background, "sampling.background")?
        .try_into()
        .map_err(|v: Vec<f32>| bad("sampling.background", format!("{} values, not 3", v.len())))?;
    let shading = match s.shading {
        None => None,
        Some(sh) => {
            let lights = points::<3>(&sh.lights, "sampling.shading.lights")?;
            if lights.len() > 3 {
                return Err(bad(
                    "sampling.shading.lights",
                    format!("{} lights; at most 3", lights.len()),
                ));
            }
            let k = floats(&[sh.ambient, sh.diffuse, sh.specular], "sampling.shading")?;
            Some(Shading {
                ambient: k[0],
                diffuse: k[1],
                specular: k[2],
                shininess: sh.shininess,
                lights,
            })
        }
    };
    let step = floats(&[s.step_voxels, s.early_termination], "sampling")?;
    let settings = RenderSettings {
        interp,
        step_voxels: step[0],
        shading,
        early_termination: step[1],
        background,
        quality: match s.quality {
            0 => Quality::Exact,
            1 => Quality::Preclassified,
            2 => Quality::Quantised,
            q => {
                return Err(bad(
                    "sampling.quality",
                    format!("{q} is not a quality setting"),
                ));
            }
        },
    };
    settings
        .validate()
        .map_err(|e| bad("sampling", e.to_string()))?;
    Ok(settings)
}

fn camera_to_wire(c: &Camera) -> pb::CameraBits {
    pb::CameraBits {
        projection: match c.projection {
            Projection::Orthographic => pb::Projection::Orthographic,
            Projection::Perspective => pb::Projection::Perspective,
        } as i32,
        eye: Some(vec_to_wire(c.eye)),
        target: Some(vec_to_wire(c.target)),
        up: Some(vec_to_wire(c.up)),
        fov_y_deg: c.fov_y_deg.to_bits(),
        ortho_height: c.ortho_height.to_bits(),
    }
}

fn camera_from_wire(c: &pb::CameraBits, i: usize) -> Result<Camera, WireError> {
    let field = format!("cameras[{i}]");
    let projection = match pb::Projection::try_from(c.projection) {
        Ok(pb::Projection::Orthographic) => Projection::Orthographic,
        Ok(pb::Projection::Perspective) => Projection::Perspective,
        Ok(pb::Projection::Unspecified) | Err(_) => {
            return Err(bad(
                &field,
                format!(
                    "projection {} is neither orthographic nor perspective",
                    c.projection
                ),
            ));
        }
    };
    let lens = floats(&[c.fov_y_deg, c.ortho_height], &field)?;
    Ok(Camera {
        projection,
        eye: vec_from_wire(c.eye.as_ref(), &field)?,
        target: vec_from_wire(c.target.as_ref(), &field)?,
        up: vec_from_wire(c.up.as_ref(), &field)?,
        fov_y_deg: lens[0],
        ortho_height: lens[1],
    })
}

fn params_from_wire(p: Option<pb::AlgoParams>) -> Result<AlgoParams, WireError> {
    let p = p.ok_or_else(|| bad("params", "missing".into()))?;
    let kind = SchedulerKind::parse(&p.kind)
        .ok_or_else(|| bad("params.kind", format!("{:?} is no scheduler", p.kind)))?;
    let within = |field: &str, v: u32, lo: u32, max: u32| {
        if (lo..=max).contains(&v) {
            Ok(v)
        } else {
            Err(bad(field, format!("{v} is not in {lo}..={max}")))
        }
    };
    if p.cache_bytes > MAX_CACHE_BYTES {
        return Err(bad(
            "params.cache_bytes",
            format!("{} is more than {MAX_CACHE_BYTES}", p.cache_bytes),
        ));
    }
    let jump = floats(&[p.jump_degrees], "params.jump_degrees")?;
    Ok(AlgoParams {
        kind,
        frames_per_phase: within(
            "params.frames_per_phase",
            p.frames_per_phase,
            1,
            MAX_FRAMES_PER_PHASE,
        )?,
        prefetch_window: within(
            "params.prefetch_window",
            p.prefetch_window,
            0,
            MAX_PREFETCH_WINDOW,
        )?,
        cache_bytes: p.cache_bytes,
        tile_block: within("params.tile_block", p.tile_block, 1, MAX_FRAMES)?,
        tiles_per_node: within(
            "params.tiles_per_node",
            p.tiles_per_node,
            0,
            MAX_TILES_PER_NODE,
        )?,
        stripe_cyclicity: within("params.stripe_cyclicity", p.stripe_cyclicity, 1, MAX_FRAMES)?,
        rays_per_chunk: within("params.rays_per_chunk", p.rays_per_chunk, 1, MAX_FRAMES)?,
        jump_degrees: jump[0],
        seed: p.seed,
    })
}

#[cfg(test)]
mod tests;
