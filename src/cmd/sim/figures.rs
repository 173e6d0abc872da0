//! `paravol sim figures`: the seed's figures (speedup, frames per phase,
//! traversals, cache size, cell size, load balance vs tile size, jumps) as JSON and charts, each point
//! a [`Scenario`] simulated with the calibrated cost model.
//!
//! Invariant: deterministic for a given cost model: the same command writes
//! the same JSON (only `summary.json`'s `real_seconds` is wall clock).

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use paravol_common::schedule::SchedulerKind;
use paravol_common::sim::scenario::Scenario;
use paravol_common::sim::{CostModel, SimResult};
use rayon::prelude::*;
use serde::Serialize;
use serde_json::json;

use super::{FiguresArgs, load_cost};
use crate::chart::{Chart, Series};
use crate::output;

/// One measured point of a figure.
#[derive(Debug, Serialize, Clone)]
struct Point {
    scenario: Scenario,
    ms_per_frame: f64,
    ms_per_frame_after_distribution: f64,
    total_ms: f64,
    cells_received: u64,
    cells_received_per_node: f64,
    blocked_fraction: f64,
    ray_list_passes_per_node: f64,
    cell_loads: u64,
    bytes_on_wire: u64,
    /// Per phase, the fewest cells any node received in it.
    min_received_per_phase: Vec<u64>,
    /// Cells that came from a ring neighbour, per node.
    from_neighbours_per_node: f64,
}

fn measure(sc: &Scenario, cost: &CostModel) -> Result<(Point, SimResult)> {
    let r = sc.run(cost)?;
    let n = f64::from(sc.nodes.max(1));
    let p = Point {
        scenario: sc.clone(),
        ms_per_frame: r.ms_per_frame(),
        ms_per_frame_after_distribution: r.ms_per_frame_after_distribution(),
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
        min_received_per_phase: (0..r.phases.len())
            .map(|p| {
                r.per_node
                    .iter()
                    .map(|x| x.stats.received_per_phase.get(p).copied().unwrap_or(0))
                    .min()
                    .unwrap_or(0)
            })
            .collect(),
        from_neighbours_per_node: r
            .per_node
            .iter()
            .map(|x| x.stats.cells.from_neighbours)
            .sum::<u64>() as f64
            / n,
    };
    Ok((p, r))
}

fn measure_all(scenarios: &[Scenario], cost: &CostModel) -> Result<Vec<(Point, SimResult)>> {
    scenarios.par_iter().map(|s| measure(s, cost)).collect()
}

/// The entries of an earlier `summary.json` (none if there is no file); a
/// file that is not a JSON object is an error rather than overwritten.
fn earlier_summary(path: &Path) -> Result<serde_json::Map<String, serde_json::Value>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(serde_json::Map::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    match serde_json::from_str::<serde_json::Value>(&text) {
        Ok(serde_json::Value::Object(m)) => Ok(m),
        Ok(_) => bail!(
            "{}: not a JSON object; move it away to start a new summary",
            path.display()
        ),
        Err(e) => bail!(
            "{}: not JSON ({e}); move it away to start a new summary",
            path.display()
        ),
    }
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

pub(super) fn figures(args: &FiguresArgs) -> Result<()> {
    let cost = load_cost(args.calibration.as_deref())?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let want = |name: &str| args.only.is_empty() || args.only.iter().any(|o| o == name);
    let frames = if args.quick { 10 } else { 30 };
    let started = Instant::now();
    let slowdown = t3d_slowdown(&cost, frames)?;
    tracing::info!(slowdown, "a simulated node runs as fast as a T3D node");
    // With --only, the figures not run keep their entries in summary.json.
    let mut summary = if args.only.is_empty() {
        serde_json::Map::new()
    } else {
        earlier_summary(&args.out.join("summary.json"))?
    };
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
    if want("loadbalance") {
        summary.insert(
            "loadbalance".into(),
            fig_loadbalance(args, &cost, slowdown, frames)?,
        );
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
            let one = pts.iter().find(|p| p.scenario.nodes == 1);
            let t1 = one.map_or(1.0, |p| p.ms_per_frame);
            let t1_after = one.map_or(1.0, |p| p.ms_per_frame_after_distribution);
            chart.series.push(Series::line(
                a.name(),
                pts.iter()
                    .map(|p| (f64::from(p.scenario.nodes), t1 / p.ms_per_frame))
                    .collect(),
            ));
            for p in pts {
                let s = t1 / p.ms_per_frame;
                let s_after = t1_after / p.ms_per_frame_after_distribution;
                rows.push(json!({
                    "algorithm": a.name(), "nodes": p.scenario.nodes,
                    "seconds_per_frame": p.ms_per_frame / 1e3, "speedup": s,
                    "efficiency": s / f64::from(p.scenario.nodes),
                    "seconds_per_frame_after_distribution": p.ms_per_frame_after_distribution / 1e3,
                    "speedup_after_distribution": s_after,
                    "efficiency_after_distribution": s_after / f64::from(p.scenario.nodes),
                    "cells_received_per_node": p.cells_received_per_node,
                    "min_cells_received_per_phase": p.min_received_per_phase,
                    "cells_from_neighbours_per_node": p.from_neighbours_per_node,
                    "blocked_fraction": p.blocked_fraction,
                }));
            }
        }
        chart.write(&args.out.join(format!("speedup-{scene}{size}")))?;
        out.insert(format!("{scene}{size}"), json!(rows));
    }
    let v = serde_json::Value::Object(out);
    write_json(&args.out, "speedup", &v)?;
    let table = speedup_tables(&v);
    std::fs::write(args.out.join("speedup.md"), &table)
        .with_context(|| format!("writing {}", args.out.join("speedup.md").display()))?;
    if let Some(doc) = &args.doc {
        splice(doc, "speedup", &table)?;
    }
    output::line(&table);
    Ok(v)
}

/// The speedup tables as Markdown, from `speedup.json`'s rows: for each
/// scene and node count, each algorithm's seconds per frame from t = 0 with
/// its efficiency, the efficiency after the initial distribution, and for
/// CellFlow the fewest cells a node received in any phase after the first.
fn speedup_tables(v: &serde_json::Value) -> String {
    let mut md = String::new();
    let algos = ["cellflow", "activeray", "rayfront"];
    let Some(scenes) = v.as_object() else {
        return md;
    };
    for (scene, rows) in scenes {
        let rows = rows.as_array().cloned().unwrap_or_default();
        let get = |a: &str, n: u64| {
            rows.iter()
                .find(|r| r["algorithm"] == a && r["nodes"].as_u64() == Some(n))
                .cloned()
        };
        let mut nodes: Vec<u64> = rows.iter().filter_map(|r| r["nodes"].as_u64()).collect();
        nodes.sort_unstable();
        nodes.dedup();
        md += &format!(
            "**{scene}** (seconds per frame from t = 0 (efficiency) / efficiency after the initial distribution; blocked share; CellFlow: fewest cells a node received in a phase after the first)\n\n"
        );
        md += "| nodes | CellFlow | CellFlow min cells/phase | ActiveRay | RayFront |\n";
        md += "|---:|---:|---:|---:|---:|\n";
        for n in nodes {
            let mut line = format!("| {n} |");
            for a in algos {
                let Some(r) = get(a, n) else {
                    line += " – |";
                    continue;
                };
                line += &format!(
                    " {:.3} ({:.2}) / {:.2}; {:.0}% |",
                    r["seconds_per_frame"].as_f64().unwrap_or(0.0),
                    r["efficiency"].as_f64().unwrap_or(0.0),
                    r["efficiency_after_distribution"].as_f64().unwrap_or(0.0),
                    100.0 * r["blocked_fraction"].as_f64().unwrap_or(0.0),
                );
                if a == "cellflow" {
                    let later: Vec<u64> = r["min_cells_received_per_phase"]
                        .as_array()
                        .map(|p| p.iter().skip(1).filter_map(|x| x.as_u64()).collect())
                        .unwrap_or_default();
                    line += &match later.iter().min() {
                        Some(m) => format!(" {m} |"),
                        None => " – |".into(),
                    };
                }
            }
            md += &line;
            md += "\n";
        }
        md += "\n";
    }
    md
}

/// Replaces the text between `<!-- sim:NAME -->` and `<!-- /sim:NAME -->`
/// in the Markdown file `doc` with `text`.
fn splice(doc: &Path, name: &str, text: &str) -> Result<()> {
    let old = std::fs::read_to_string(doc).with_context(|| format!("reading {}", doc.display()))?;
    let (open, close) = (
        format!("<!-- sim:{name} -->"),
        format!("<!-- /sim:{name} -->"),
    );
    let (Some(a), Some(b)) = (old.find(&open), old.find(&close)) else {
        anyhow::bail!("{} has no {open} ... {close} section", doc.display());
    };
    let new = format!("{}{open}\n{text}{}", &old[..a], &old[b..]);
    std::fs::write(doc, new).with_context(|| format!("writing {}", doc.display()))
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
        // The figure's 32-pixel tiles as they are (4 a node).
        tiles_per_node: 0,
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

/// Figs 4.3 (ActiveRay) and 5.9 (RayFront): time each of 8 nodes spends
/// per frame as a function of tile size, on simple128 and capsid256, with
/// the balanced tile deal. A node's time is its busy time (work and
/// messages); the spread between the busiest and the idlest node is the
/// static load imbalance.
fn fig_loadbalance(
    args: &FiguresArgs,
    cost: &CostModel,
    slowdown: f64,
    frames: u32,
) -> Result<serde_json::Value> {
    let tiles: &[u32] = if args.quick {
        &[4, 16, 64]
    } else {
        &[4, 8, 16, 32, 64, 128]
    };
    let nodes = 8u32;
    let algos = [SchedulerKind::ActiveRay, SchedulerKind::RayFront];
    let mut out = serde_json::Map::new();
    for (scene, size, cell) in [("simple", 128u32, 8u32), ("capsid", 256, 16)] {
        let base = Scenario {
            frames,
            slowdown,
            nodes,
            ..Scenario::seed(scene, size, cell)
        };
        let volume = base.volume_bytes()?;
        let cache = ((volume as f64 * 3.5) / f64::from(nodes)) as u64;
        let scenarios: Vec<Scenario> = algos
            .iter()
            .flat_map(|&a| tiles.iter().map(move |&t| (a, t)))
            .map(|(a, t)| Scenario {
                algorithm: a,
                tile: t,
                // The tile size is what the figure varies.
                tiles_per_node: 0,
                cache_bytes: cache,
                ..base.clone()
            })
            .collect();
        let results = measure_all(&scenarios, cost)?;
        let mut rows = Vec::new();
        for &a in &algos {
            let mut chart = Chart::new(
                &format!(
                    "{scene}{size}, {nodes} nodes, {}: time per frame by node",
                    a.name()
                ),
                "tile size (pixels)",
                "seconds per frame (simulated T3D)",
            );
            chart.log_x = true;
            let mut lines: [Vec<(f64, f64)>; 4] = Default::default();
            for (p, r) in results.iter().filter(|(p, _)| p.scenario.algorithm == a) {
                let per_frame = |ns: u64| ns as f64 / 1e9 / f64::from(frames.max(1));
                let busy: Vec<f64> = r.per_node.iter().map(|n| per_frame(n.busy_ns)).collect();
                let lo = busy.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = busy.iter().copied().fold(0.0, f64::max);
                let mean = busy.iter().sum::<f64>() / busy.len().max(1) as f64;
                let t = f64::from(p.scenario.tile);
                lines[0].push((t, lo));
                lines[1].push((t, mean));
                lines[2].push((t, hi));
                lines[3].push((t, p.ms_per_frame / 1e3));
                rows.push(json!({
                    "algorithm": a.name(), "tile": p.scenario.tile, "nodes": nodes,
                    "seconds_per_frame": p.ms_per_frame / 1e3,
                    "busy_seconds_per_frame_by_node": busy,
                    "busy_min": lo, "busy_mean": mean, "busy_max": hi,
                    "imbalance": if mean > 0.0 { hi / mean } else { 1.0 },
                    "blocked_fraction": p.blocked_fraction,
                }));
            }
            for (name, line) in ["idlest node", "mean node", "busiest node", "frame time"]
                .iter()
                .zip(lines)
            {
                chart.series.push(Series::line(name, line));
            }
            chart.write(
                &args
                    .out
                    .join(format!("loadbalance-{scene}{size}-{}", a.name())),
            )?;
        }
        out.insert(format!("{scene}{size}"), json!(rows));
    }
    let v = serde_json::Value::Object(out);
    write_json(&args.out, "loadbalance", &v)?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--only` merges into an earlier summary: none is an empty one, an
    /// object is kept, and anything else is an error naming the file.
    #[test]
    fn earlier_summary_is_kept_or_refused_never_overwritten() {
        let dir = std::env::temp_dir().join(format!("paravol-summary-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("summary.json");
        let _ = std::fs::remove_file(&path);
        assert!(earlier_summary(&path).unwrap().is_empty());
        std::fs::write(&path, r#"{"fpp": [1, 2]}"#).unwrap();
        assert_eq!(earlier_summary(&path).unwrap()["fpp"], json!([1, 2]));
        for bad in ["[1, 2]", "{not json"] {
            std::fs::write(&path, bad).unwrap();
            let e = format!("{:#}", earlier_summary(&path).unwrap_err());
            assert!(e.contains("summary.json"), "{e}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
