//! `paravol sim calibrate`: measures the cost model on this machine. Frame
//! times of a few scenarios, rendered single-threaded, are fitted on the
//! kernel's counters (`paravol_common::sim::fit`); planning walks and cell
//! costs are timed directly.
//!
//! Invariant: every measured configuration is a [`Scenario`], resolved like
//! any job, so the calibration renders what the simulator simulates.

use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use paravol_common::render::FrameRenderer;
use paravol_common::render::sample::Interp;
use paravol_common::sim::CostModel;
use paravol_common::sim::fit::{fit_error, nnls};
use paravol_common::sim::scenario::Scenario;
use paravol_common::source::CellSource;

use super::CalibrateArgs;
use crate::output;

/// Nanoseconds per ray-cell step of traversal (next cell, segment end),
/// measured by walking every ray of a capsid frame without sampling.
fn measure_walk_ns() -> Result<f64> {
    let sc = Scenario {
        frames: 4,
        step_deg: 7.0,
        ..Scenario::seed("capsid", 128, 16)
    };
    let job = sc.resolve()?;
    let src = job.open_source()?;
    let lut = paravol_common::tf::Lut::new(&job.tf, job.settings.step_voxels);
    let traversal = paravol_common::render::kernel::Traversal::new(
        src.grid(),
        src.grid()
            .ids()
            .map(|id| lut.is_transparent(src.cell_range(id)))
            .collect(),
    );
    let cams = &job.cameras;
    let mut steps = 0u64;
    let t = Instant::now();
    for cam in cams {
        let g = paravol_common::camera::FrameGeometry::new(
            cam,
            job.width,
            job.height,
            job.dims,
            job.spacing,
            job.settings.step_voxels,
        )?;
        for y in 0..job.height {
            for x in 0..job.width {
                if let Some(r) = g.ray(x, y) {
                    steps += paravol_common::schedule::walk_cells(&r, &traversal, g.dt, |_, _| {});
                }
            }
        }
    }
    Ok(t.elapsed().as_nanos() as f64 / steps.max(1) as f64)
}

/// Nanoseconds per box test of CellFlow's padding projection (a cell's or
/// a cell column's box projected and matched against a node's stripes),
/// measured on simple128 at 128 nodes, the seed's setting, where each node
/// owns banded pieces of columns: every node's padding, phase by phase
/// (the seed's frames per phase).
fn measure_box_test_ns() -> Result<f64> {
    use paravol_common::schedule::plan::{JobPlan, NodeId};
    let sc = Scenario {
        nodes: 128,
        ..Scenario::seed("simple", 128, 8)
    };
    let job = sc.resolve()?;
    let source = job.open_source()?;
    let nodes: Vec<NodeId> = (0..sc.nodes).map(NodeId).collect();
    let plan = JobPlan::for_job(&job, source.as_ref(), &nodes)?;
    let mut tests = 0u64;
    let t = Instant::now();
    for &me in &nodes {
        let rects: Vec<_> = plan
            .stripes
            .tiles_of(me)
            .iter()
            .map(|&s| plan.stripes.tiles[s as usize])
            .collect();
        let mut cells = std::collections::BTreeSet::new();
        for f in 0..plan.frames.len() as u32 {
            if f % sc.frames_per_phase.max(1) == 0 {
                cells.clear();
            }
            tests +=
                paravol_common::schedule::cellflow::padding_box_tests(&plan, f, &rects, &mut cells);
        }
    }
    Ok(t.elapsed().as_nanos() as f64 / tests.max(1) as f64)
}

pub(super) fn calibrate(args: &CalibrateArgs) -> Result<()> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let walk_ns = pool.install(measure_walk_ns)?;
    let box_test_ns = pool.install(measure_box_test_ns)?;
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
        let sc = Scenario {
            alpha,
            interp,
            shading,
            frames: args.frames.max(2),
            step_deg: 7.0,
            ..Scenario::seed(scene, size, 16)
        };
        let mut spec = sc.spec();
        if alpha == 0.0 {
            // The scene's own preset.
            spec.transfer_function = None;
        }
        let job = spec.resolve(&paravol_common::job::ScenesOnly)?;
        let source: Arc<dyn CellSource> = job.open_source()?;
        let r = FrameRenderer::new(source.clone(), &job.tf, job.settings.clone(), 16, 1 << 30)?;
        let cams = &job.cameras;
        pool.install(|| -> Result<()> {
            r.render(&cams[0], size, size)?;
            for cam in cams {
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
    let job = Scenario::seed("capsid", 128, 16).resolve()?;
    let src = job.open_source()?;
    let lut = paravol_common::tf::Lut::new(&job.tf, job.settings.step_voxels);
    let store_path =
        std::env::temp_dir().join(format!("paravol-calibrate-{}.pvs", std::process::id()));
    paravol_common::store::write_store(src.as_ref(), &store_path, &mut |_, _| {})?;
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
    let error = fit_error(&rows, &totals, &coef);
    let text = serde_json::to_string_pretty(&model)?;
    output::line(&text);
    output::line(&format!(
        "fit over {} frames of {} configurations (1 thread): relative error median {:.1}%, worst {:.1}%",
        ys.len(),
        configs.len(),
        100.0 * error.median,
        100.0 * error.worst
    ));
    // Not a term of the model: the simulator charges CellFlow's box tests
    // as planning-walk steps (`walked`), so this says how far that is off.
    output::line(&format!(
        "CellFlow padding: {box_test_ns:.1} ns per box test (simple128, 128 nodes; charged as a walk step, {walk_ns:.1} ns)"
    ));
    if let Some(path) = &args.write {
        std::fs::write(path, format!("{text}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
