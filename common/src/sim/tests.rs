//! The oracle: every algorithm on every simulated cluster renders exactly
//! the single-process frames; plus the algorithms' own promises.

use std::sync::Arc;

use glam::Vec3;
use proptest::prelude::*;

use super::*;
use crate::camera::{Axis, Camera, Keyframe, Projection, ViewPath};
use crate::render::shading::Shading;
use crate::render::{FrameRenderer, RenderSettings};
use crate::scene::{SceneSource, make_scene};
use crate::schedule::{AlgoParams, SchedulerKind};
use crate::tf::TransferFunction;

fn source(size: u32, cell: u32) -> Arc<SceneSource> {
    Arc::new(SceneSource::new(make_scene("capsid", size).unwrap(), cell).unwrap())
}

fn tf(alpha: f32) -> TransferFunction {
    TransferFunction {
        opacity: vec![[0.0, 0.0], [40.0, 0.0], [128.0, alpha], [255.0, alpha]],
        color: vec![[0.0, 0.3, 0.5, 1.0], [255.0, 1.0, 1.0, 1.0]],
    }
}

fn settings(threshold: f32) -> RenderSettings {
    RenderSettings {
        shading: Some(Shading::default()),
        early_termination: threshold,
        ..RenderSettings::default()
    }
}

fn orbit(src: &SceneSource, projection: Projection, frames: u32, step: f32) -> Vec<Camera> {
    let path = ViewPath::Orbit {
        axis: Axis::Y,
        start_deg: 10.0,
        step_deg: step,
        frames,
        distance: 2.2,
        elevation_deg: 25.0,
    };
    path.cameras(src.grid().dims(), src.spacing(), projection, 1.0)
}

fn jumpy(src: &SceneSource, projection: Projection) -> Vec<Camera> {
    let key = |eye: [f32; 3], frames, jump| Keyframe {
        eye,
        target: [0.0; 3],
        up: [0.0, 1.0, 0.0],
        frames,
        jump,
    };
    let path = ViewPath::Keyframes {
        keys: vec![
            key([0.3, 0.4, 2.4], 2, false),
            key([0.9, 0.5, 2.2], 1, true),
            key([-2.0, -0.9, -1.0], 2, false),
            key([-2.2, -0.6, -0.4], 1, true),
            key([1.8, 1.2, -1.1], 1, false),
        ],
    };
    path.cameras(src.grid().dims(), src.spacing(), projection, 1.0)
}

fn truth(
    src: &Arc<SceneSource>,
    tf: &TransferFunction,
    s: &RenderSettings,
    cams: &[Camera],
    w: u32,
    h: u32,
) -> Vec<Image> {
    let r = FrameRenderer::new(src.clone(), tf, s.clone(), 16, 64 << 20).unwrap();
    cams.iter().map(|c| r.render(c, w, h).unwrap().0).collect()
}

#[allow(clippy::too_many_arguments)]
fn run(
    src: &Arc<SceneSource>,
    tf: &TransferFunction,
    s: &RenderSettings,
    cams: &[Camera],
    (w, h): (u32, u32),
    tile: u32,
    nodes: u32,
    params: AlgoParams,
    config: &SimConfig,
) -> SimResult {
    let ids: Vec<NodeId> = (0..nodes).map(NodeId).collect();
    let src2 = src.clone();
    let plan = JobPlan::new(
        src.grid(),
        src.spacing(),
        &|id| src2.cell_range(id),
        tf,
        s,
        cams,
        w,
        h,
        tile,
        &ids,
        params,
    )
    .unwrap();
    simulate(Arc::new(plan), src.as_ref(), config).unwrap()
}

fn config(check: bool) -> SimConfig {
    SimConfig {
        network: NetworkConfig::preset("gige").unwrap(),
        cost: CostModel::default(),
        check_invariants: check,
        lanes: 1,
    }
}

fn cell_bytes(src: &SceneSource) -> u64 {
    let side = u64::from(src.grid().block_side());
    side * side * side * 4 + 256
}

fn assert_frames(result: &SimResult, want: &[Image], what: &str) {
    assert_eq!(result.images.len(), want.len(), "{what}");
    for (f, (a, b)) in result.images.iter().zip(want).enumerate() {
        assert!(
            a.bits() == b.bits(),
            "{what}: frame {f} differs from the single-process render"
        );
    }
}

/// Every algorithm × nodes {1,2,3,4,8} × tile sizes × cache budgets from a
/// few cells (below one frame's working set) to the whole volume × both
/// projections renders the single-process frames bit for bit. At 8 nodes
/// the 30-pixel-wide image has fewer columns than CellFlow's 32 stripes, so
/// its stripes are cut into bands: banded deals are checked too.
#[test]
fn oracle_every_algorithm_matches_the_single_process_render() {
    let eight: Vec<NodeId> = (0..8).map(NodeId).collect();
    let banded = crate::schedule::plan::TileAssignment::column_stripes(30, 22, &eight, 4);
    assert!(
        banded.tiles.iter().any(|r| r.h < 22),
        "8 nodes deal banded stripes"
    );
    let src = source(40, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let non_empty = src.grid().n_cells() as u64;
    let per = cell_bytes(&src);
    let kinds = [
        SchedulerKind::RayFront,
        SchedulerKind::ActiveRay,
        SchedulerKind::CellFlow,
        SchedulerKind::Auto,
        SchedulerKind::Scanline,
        SchedulerKind::Spiral,
        SchedulerKind::Hilbert,
    ];
    let mut runs = 0;
    for projection in [Projection::Orthographic, Projection::Perspective] {
        let cams = orbit(&src, projection, 4, 35.0);
        let (w, h) = (30, 22);
        let want = truth(&src, &tf, &s, &cams, w, h);
        for kind in kinds {
            for nodes in [1u32, 2, 3, 4, 8] {
                // The job's tiles as they are (0), or halved until each node
                // has the default tiles per node (5-pixel tiles become
                // 2-pixel ones up to 4 nodes and 1-pixel ones at 8).
                for (tile, budget_cells, per_node) in [
                    (8u32, 3u64, 0u32),
                    (5, 25, AlgoParams::default().tiles_per_node),
                    (16, non_empty + 5, 0),
                ] {
                    let params = AlgoParams {
                        kind,
                        frames_per_phase: 2,
                        cache_bytes: budget_cells * per,
                        prefetch_window: 2,
                        tiles_per_node: per_node,
                        ..AlgoParams::default()
                    };
                    let check = kind == SchedulerKind::ActiveRay && nodes <= 4;
                    let r = run(
                        &src,
                        &tf,
                        &s,
                        &cams,
                        (w, h),
                        tile,
                        nodes,
                        params,
                        &config(check),
                    );
                    assert_frames(
                        &r,
                        &want,
                        &format!(
                            "{kind:?} {projection:?} nodes {nodes} tile {tile} tiles per node {per_node} cache {budget_cells} cells"
                        ),
                    );
                    runs += 1;
                }
            }
        }
    }
    assert_eq!(runs, 2 * 7 * 5 * 3);
}

/// RayFront is thrashless: cells fetched per phase equal the distinct
/// non-home cells the phase needs, exactly, at every cache of W + 1 cells
/// or more (no early termination, so every FTBL cell is needed).
#[test]
fn rayfront_fetches_each_needed_cell_once_per_phase() {
    let src = source(48, 8);
    let tf = tf(0.02);
    let s = settings(1.0);
    let cams = orbit(&src, Projection::Orthographic, 6, 4.0);
    let per = cell_bytes(&src);
    for w in [0u32, 1, 4] {
        for cache_cells in [u64::from(w) + 1, u64::from(w) + 3, 1000] {
            for nodes in [1u32, 3, 8] {
                let params = AlgoParams {
                    kind: SchedulerKind::RayFront,
                    frames_per_phase: 3,
                    prefetch_window: w,
                    cache_bytes: cache_cells * per,
                    ..AlgoParams::default()
                };
                let r = run(
                    &src,
                    &tf,
                    &s,
                    &cams,
                    (32, 32),
                    8,
                    nodes,
                    params,
                    &config(false),
                );
                for n in &r.per_node {
                    assert_eq!(
                        n.stats.fetched_per_phase,
                        n.stats
                            .needed_per_phase
                            .iter()
                            .zip(0..)
                            .map(|(x, _)| *x)
                            .collect::<Vec<_>>(),
                        "W {w} cache {cache_cells} nodes {nodes} node {}",
                        n.node
                    );
                    assert!(
                        n.stats.cells.peak_bytes <= cache_cells.max(u64::from(w) + 1) * per + per,
                        "W {w} cache {cache_cells} nodes {nodes}: peak {} cells",
                        n.stats.cells.peak_bytes / per
                    );
                }
            }
        }
    }
}

/// ActiveRay completes with the directory exact after every event, at the
/// smallest budgets, on 1, 2 and 8 nodes.
#[test]
fn activeray_keeps_directory_invariants_at_tiny_budgets() {
    let src = source(40, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let per = cell_bytes(&src);
    let cams = jumpy(&src, Projection::Perspective);
    let want = truth(&src, &tf, &s, &cams, 24, 24);
    for nodes in [1u32, 2, 8] {
        for budget in [1u64, 2, 6] {
            let params = AlgoParams {
                kind: SchedulerKind::ActiveRay,
                cache_bytes: budget * per,
                rays_per_chunk: 3,
                ..AlgoParams::default()
            };
            let r = run(
                &src,
                &tf,
                &s,
                &cams,
                (24, 24),
                6,
                nodes,
                params,
                &config(true),
            );
            assert_frames(
                &r,
                &want,
                &format!("activeray nodes {nodes} budget {budget}"),
            );
            let returned: u64 = r.per_node.iter().map(|n| n.stats.cells.returned_home).sum();
            let dinv: u64 = r
                .per_node
                .iter()
                .map(|n| n.messages_sent[&MsgKind::Dinv])
                .sum();
            if nodes > 1 && budget <= 2 {
                assert!(
                    returned + dinv > 0,
                    "tiny caches must exercise return-to-home or DINV"
                );
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    /// Random event orders (network timings, chunk sizes, placements)
    /// never break the directory, never deadlock, never change a pixel.
    #[test]
    fn activeray_survives_random_event_orders(
        latency in 0u64..400_000,
        startup in 0u64..50_000,
        bandwidth in 1e6f64..1e9,
        chunk in 1u32..40,
        seed in any::<u64>(),
        nodes in 2u32..6,
        budget in 1u64..12,
        bus in any::<bool>(),
    ) {
        let src = source(32, 8);
        let tf = tf(0.05);
        let s = settings(0.97);
        let cams = jumpy(&src, Projection::Orthographic);
        let want = truth(&src, &tf, &s, &cams, 20, 18);
        let params = AlgoParams {
            kind: SchedulerKind::ActiveRay,
            cache_bytes: budget * cell_bytes(&src),
            rays_per_chunk: chunk,
            seed,
            ..AlgoParams::default()
        };
        let cfg = SimConfig {
            network: NetworkConfig {
                medium: if bus { Medium::Bus } else { Medium::Switched },
                bandwidth_bytes_per_s: bandwidth,
                latency_ns: latency,
                startup_ns: startup,
            },
            cost: CostModel::default(),
            check_invariants: true,
            lanes: 1,
        };
        let r = run(&src, &tf, &s, &cams, (20, 18), 5, nodes, params, &cfg);
        for (a, b) in r.images.iter().zip(&want) {
            prop_assert!(a.bits() == b.bits());
        }
    }
}

/// ActiveRay looks ahead: on a network slow enough that a frame's last
/// rays wait for cells, a node opens the next frame of the phase and
/// marches its rays meanwhile, and the frames are still the single-process
/// ones.
#[test]
fn activeray_opens_the_next_frame_while_rays_wait() {
    let src = source(32, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let cams = orbit(&src, Projection::Orthographic, 6, 3.0);
    let want = truth(&src, &tf, &s, &cams, 24, 24);
    let params = AlgoParams {
        kind: SchedulerKind::ActiveRay,
        frames_per_phase: 6,
        ..AlgoParams::default()
    };
    let slow = SimConfig {
        network: NetworkConfig {
            medium: Medium::Switched,
            bandwidth_bytes_per_s: 1e9,
            latency_ns: 20_000_000,
            startup_ns: 0,
        },
        ..config(true)
    };
    // `slow` checks the directory's invariants after every event.
    let r = run(&src, &tf, &s, &cams, (24, 24), 8, 4, params, &slow);
    assert_frames(&r, &want, "activeray look-ahead, 4 nodes");
    let early: Vec<u64> = r
        .per_node
        .iter()
        .map(|n| n.stats.frames_opened_early)
        .collect();
    assert!(
        early.iter().filter(|&&e| e > 0).count() >= 2,
        "nodes opening a frame early on a 20 ms network: {early:?}"
    );
}

/// CellFlow on a smooth path fetches nothing inside a phase; on a jumpy
/// path it fetches on demand and still renders the right frames.
#[test]
fn cellflow_smooth_needs_no_fetch_and_jumpy_is_correct() {
    let src = source(48, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let per = cell_bytes(&src);
    let params = AlgoParams {
        kind: SchedulerKind::CellFlow,
        frames_per_phase: 4,
        cache_bytes: 10_000 * per,
        ..AlgoParams::default()
    };
    let smooth = orbit(&src, Projection::Orthographic, 12, 2.0);
    for nodes in [1u32, 3, 8] {
        let r = run(
            &src,
            &tf,
            &s,
            &smooth,
            (32, 32),
            8,
            nodes,
            params.clone(),
            &config(false),
        );
        assert_frames(
            &r,
            &truth(&src, &tf, &s, &smooth, 32, 32),
            "cellflow smooth",
        );
        for n in &r.per_node {
            assert_eq!(
                n.stats.demand_fetches, 0,
                "node {} fetched inside a phase",
                n.node
            );
        }
        assert!(r.phases.len() >= 3);
    }
    let jumps = jumpy(&src, Projection::Orthographic);
    let r = run(
        &src,
        &tf,
        &s,
        &jumps,
        (32, 32),
        8,
        4,
        params,
        &config(false),
    );
    assert_frames(&r, &truth(&src, &tf, &s, &jumps, 32, 32), "cellflow jumpy");
    let demand: u64 = r.per_node.iter().map(|n| n.stats.demand_fetches).sum();
    assert!(demand > 0, "a jump must fall back to fetch-on-demand");
}

/// The same seed and configuration give the same JSON, byte for byte.
#[test]
fn simulation_is_deterministic() {
    let src = source(40, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let cams = orbit(&src, Projection::Perspective, 5, 10.0);
    for kind in [
        SchedulerKind::RayFront,
        SchedulerKind::ActiveRay,
        SchedulerKind::CellFlow,
        SchedulerKind::Auto,
    ] {
        let params = AlgoParams {
            kind,
            cache_bytes: 20 * cell_bytes(&src),
            ..AlgoParams::default()
        };
        let a = run(
            &src,
            &tf,
            &s,
            &cams,
            (28, 28),
            7,
            5,
            params.clone(),
            &config(false),
        );
        let b = run(&src, &tf, &s, &cams, (28, 28), 7, 5, params, &config(false));
        let ja = serde_json::to_string(&a).unwrap();
        let jb = serde_json::to_string(&b).unwrap();
        assert_eq!(ja, jb, "{kind:?}");
        assert!(a.total_ns > 0);
    }
}

#[test]
fn auto_logs_a_reason_for_every_phase() {
    let src = source(40, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let cams = jumpy(&src, Projection::Orthographic);
    let params = AlgoParams {
        kind: SchedulerKind::Auto,
        cache_bytes: 1000 * cell_bytes(&src),
        ..AlgoParams::default()
    };
    let r = run(&src, &tf, &s, &cams, (20, 20), 5, 3, params, &config(false));
    assert!(r.phases.iter().all(|p| !p.reason.is_empty()));
    assert!(
        r.phases.iter().any(|p| p.algorithm == "activeray"),
        "{:?}",
        r.phases
    );
    let _ = Vec3::ZERO;
}

#[test]
fn frame_time_after_distribution_leaves_the_first_phase_out() {
    let frame = |frame, phase, done_ns| FrameReport {
        frame,
        phase,
        done_ns,
    };
    let mut r = SimResult {
        nodes: 1,
        total_ns: 50_000_000,
        frames: vec![
            frame(0, 0, 20_000_000),
            frame(1, 0, 30_000_000),
            frame(2, 1, 40_000_000),
            frame(3, 1, 50_000_000),
        ],
        per_node: Vec::new(),
        phases: Vec::new(),
        cell_loads: 0,
        images: Vec::new(),
    };
    assert_eq!(r.distribution_ns(), Some(30_000_000));
    assert!((r.ms_per_frame() - 12.5).abs() < 1e-9);
    assert!((r.ms_per_frame_after_distribution() - 10.0).abs() < 1e-9);
    for f in &mut r.frames {
        f.phase = 0;
    }
    assert_eq!(r.distribution_ns(), None);
    assert!((r.ms_per_frame_after_distribution() - 12.5).abs() < 1e-9);
}

/// Under a y orbit CellFlow's stripes are vertical and cells really flow:
/// every node receives cells for every phase after the first (counted as
/// the growth of its received cells when the job gets one more phase).
#[test]
fn cellflow_cells_flow_in_every_phase_under_a_y_orbit() {
    let src = source(48, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let params = AlgoParams {
        kind: SchedulerKind::CellFlow,
        frames_per_phase: 4,
        cache_bytes: 10_000 * cell_bytes(&src),
        // Two stripes per node: with one, an edge stripe of this small
        // capsid can find a phase's skewed X inside the previous one's.
        stripe_cyclicity: 2,
        ..AlgoParams::default()
    };
    for nodes in [2u32, 4] {
        let received = |phases: u32| -> Vec<u64> {
            let cams = orbit(&src, Projection::Orthographic, 4 * phases, 5.0);
            let r = run(
                &src,
                &tf,
                &s,
                &cams,
                (32, 32),
                8,
                nodes,
                params.clone(),
                &config(false),
            );
            assert_eq!(r.phases.len() as u32, phases);
            assert!(
                r.phases.iter().all(|p| p.reason.contains("vertical")),
                "{:?}",
                r.phases
            );
            r.per_node.iter().map(|n| n.stats.cells.received).collect()
        };
        let mut before = received(1);
        for phases in 2..=4 {
            let now = received(phases);
            for (node, (a, b)) in before.iter().zip(&now).enumerate() {
                assert!(
                    b > a,
                    "{nodes} nodes: node {node} received no cell for phase {}",
                    phases - 1
                );
            }
            before = now;
        }
    }
}

/// Issue 11: polls are bounded (a small budget keeps every poll within the
/// budget plus one indivisible step, where a whole cell activation or a
/// whole phase set-up is far larger), and neither the budget nor the number
/// of rayon threads changes a bit.
#[test]
fn i11_bounded_polls_and_rayon_batches_give_the_same_bits() {
    let src = source(48, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let cams = orbit(&src, Projection::Orthographic, 6, 3.0);
    let (w, h) = (40, 40);
    let want = truth(&src, &tf, &s, &cams, w, h);
    // One indivisible step: a ray group (one 8x8 tile of a frame) through
    // one 8^3 cell (at most ~14 samples and segments a ray), a tile's ray
    // set-up, about one ray a lane over the budget through every cell it
    // holds, one frame's padding.
    let step: u64 = 64 * 2 * 14 + 48 * 3;
    for kind in [
        SchedulerKind::RayFront,
        SchedulerKind::ActiveRay,
        SchedulerKind::CellFlow,
    ] {
        let mut unbounded_max = 0;
        for (slowdown, threads, lanes) in [(1.0, 2, 1), (1e9, 1, 1), (1e9, 2, 3), (100.0, 1, 2)] {
            let params = AlgoParams {
                kind,
                frames_per_phase: 3,
                cache_bytes: 400 * cell_bytes(&src),
                ..AlgoParams::default()
            };
            let cfg = SimConfig {
                cost: CostModel {
                    slowdown,
                    ..CostModel::default()
                },
                lanes,
                ..config(false)
            };
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let r = pool.install(|| run(&src, &tf, &s, &cams, (w, h), 8, 1, params, &cfg));
            assert_frames(
                &r,
                &want,
                &format!("{kind:?} slowdown {slowdown} threads {threads} lanes {lanes}"),
            );
            // A node of `lanes` lanes does that many budgets a poll, and its
            // batches of rays are that many times larger.
            let budget = poll_budget(&cfg.cost) * u64::from(lanes);
            let step = step * u64::from(lanes);
            let max = r.per_node.iter().map(|n| n.max_poll_units).max().unwrap();
            if slowdown == 1.0 {
                unbounded_max = max;
            } else {
                assert!(
                    max <= budget + step,
                    "{kind:?}: a poll of {max} units with a budget of {budget}"
                );
            }
        }
        // The default budget (1 ms) lets polls grow past the small bound:
        // the bound above is a real constraint.
        assert!(
            unbounded_max > MIN_POLL_WORK + step,
            "{kind:?}: {unbounded_max}"
        );
    }
}

/// Issue 11: under a y orbit CellFlow's cells flow between ring
/// neighbours: every node receives cells in every phase after the first,
/// and most of them come from a neighbour rather than the home.
#[test]
fn i11_cellflow_receives_cells_from_neighbours_in_every_phase() {
    let src = source(48, 8);
    let tf = tf(0.05);
    let s = settings(0.97);
    let params = AlgoParams {
        kind: SchedulerKind::CellFlow,
        frames_per_phase: 4,
        cache_bytes: 10_000 * cell_bytes(&src),
        stripe_cyclicity: 2,
        ..AlgoParams::default()
    };
    let cams = orbit(&src, Projection::Orthographic, 16, 5.0);
    for nodes in [2u32, 4] {
        let r = run(
            &src,
            &tf,
            &s,
            &cams,
            (32, 32),
            8,
            nodes,
            params.clone(),
            &config(false),
        );
        assert_frames(&r, &truth(&src, &tf, &s, &cams, 32, 32), "cellflow");
        assert_eq!(r.phases.len(), 4);
        for n in &r.per_node {
            assert_eq!(n.stats.received_per_phase.len(), 4, "node {}", n.node);
            for (p, got) in n.stats.received_per_phase.iter().enumerate().skip(1) {
                assert!(
                    *got > 0,
                    "{nodes} nodes: node {} phase {p}: {:?}",
                    n.node,
                    r.per_node
                        .iter()
                        .map(|n| (&n.stats.received_per_phase, &n.stats.cells))
                        .collect::<Vec<_>>()
                );
            }
            assert_eq!(n.stats.demand_fetches, 0, "node {}", n.node);
        }
        let (from_neighbours, misses) = r.neighbour_totals();
        assert!(
            from_neighbours > 2 * misses,
            "{nodes} nodes: {from_neighbours} cells from neighbours, {misses} misses"
        );
    }
}
