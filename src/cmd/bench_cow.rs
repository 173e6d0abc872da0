//! `paravol bench cow`: the seed's cluster of workstations (§7.3, Tables
//! 7.4/7.5) emulated on this machine. Each workstation is a worker daemon
//! in its own network namespace with a CPU quota (cgroup v1) and an
//! HTB-shaped link to a bridge; the coordinator sits on the bridge in the
//! root namespace. For every workstation count, link rate, scene and
//! algorithm it runs the job, measures frame time, time blocked and bytes,
//! checks frame 0 against the single-process render byte for byte, and
//! asks the simulator (`common::sim::cow`) for its prediction of the same
//! job on the same CPU and link figures.
//!
//! Invariants:
//! - everything the testbed makes is removed on exit, on error and on
//!   SIGINT/SIGTERM (`testbed`); a run that was SIGKILLed is swept by the
//!   next run or `bench/cow/cleanup.sh`;
//! - every link is mutual TLS under a CA made for the run (workers join
//!   with a join token), as in every other cluster;
//! - efficiency compares frame times at the same link, scene and algorithm
//!   with one workstation, measured in the same run.

mod testbed;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use paravol_common::camera::{Axis, ViewPath};
use paravol_common::job::{DatasetSpec, JobSpec, ResolvedJob};
use paravol_common::render::FrameRenderer;
use paravol_common::schedule::SchedulerKind;
use paravol_common::sim::CostModel;
use paravol_common::sim::cow::{Workstation, efficiency, predict};
use paravol_common::stats::Spread;
use paravol_proto::pb;
use serde::Serialize;

use super::cluster::{Client, is_terminal, rpc_error, state_name, wait_for_workers};
use super::demo::connect_retry;
use crate::output;

/// The real volume the testbed renders besides capsid (../shared/data).
const MRBRAIN_FILE: &str = "unc_mrbrain_small_128x128x84_u8.json";

/// Arguments of `paravol bench cow`.
#[derive(Debug, Args)]
pub struct BenchCowArgs {
    /// Print JSON (`{"rows": [...]}`) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Workstation counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    pub workstations: Vec<u32>,
    /// Link rates in Mbit/s, comma-separated (the seed's Ethernet and FDDI).
    #[arg(long, value_delimiter = ',', default_value = "10,100")]
    pub links: Vec<u32>,
    /// Algorithms, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "cellflow,activeray,rayfront"
    )]
    pub algorithms: Vec<String>,
    /// Scenes: `capsid` (generated) and `mrbrain` (the UNC MRI head,
    /// 128x128x84, from --data-dir).
    #[arg(long, value_delimiter = ',', default_value = "capsid,mrbrain")]
    pub scenes: Vec<String>,
    /// Frames per job (an orbit about y in 1 degree steps; phases of 10).
    #[arg(long, default_value_t = 30)]
    pub frames: u32,
    /// Jobs per row (the row's figures are medians).
    #[arg(long, default_value_t = 3)]
    pub runs: u32,
    /// Capsid size in voxels (the image is as large).
    #[arg(long, default_value_t = 256)]
    pub size: u32,
    /// Cores of this machine each workstation may use (CFS quota / period).
    #[arg(long, default_value_t = 0.2)]
    pub quota: f64,
    /// The CFS period in µs: a throttled workstation waits at most
    /// period × (1 − quota) for its next slice.
    #[arg(long, default_value_t = 10_000)]
    pub period_us: u32,
    /// Where the real volumes are.
    #[arg(long, default_value = "../shared/data")]
    pub data_dir: PathBuf,
    /// The simulator's cost model (`paravol sim calibrate --write`);
    /// default: the built-in calibration.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Keep the logs, certificates and state of the daemons here (default:
    /// a temporary directory, removed after a successful run).
    #[arg(long)]
    pub keep: Option<PathBuf>,
}

/// One row: a workstation count, link, algorithm and scene.
#[derive(Debug, Clone, Serialize)]
struct Row {
    workstations: u32,
    link_mbit: u32,
    algorithm: String,
    scene: String,
    /// Median over runs of submission to last frame, per frame.
    ms_per_frame: f64,
    ms_per_frame_spread: Spread,
    /// Median over runs, frames after the first phase only (the initial
    /// distribution left out, as the seed's tables do).
    ms_per_frame_after_distribution: f64,
    /// Against one workstation at the same link, scene and algorithm.
    speedup: Option<f64>,
    efficiency: Option<f64>,
    efficiency_after_distribution: Option<f64>,
    /// Workers' time blocked on cells over busy + blocked (their counters).
    blocked_share: f64,
    /// Peer bytes the workers received, per frame (their counters).
    peer_kib_per_frame: f64,
    /// Everything the workstations sent on their links, per frame
    /// (switch-port counters: cells, tiles, heartbeats, TLS, TCP/IP).
    link_kib_per_frame: f64,
    cells_per_frame: f64,
    /// Cores each workstation really used while the job ran (cpuacct; the
    /// quota is the most it may use): far below the quota while busy means
    /// the machine could not give every workstation its share.
    cores_per_workstation: Option<f64>,
    /// Frame 0 of every run was byte-identical to `paravol render`.
    identical: bool,
    sim_ms_per_frame: f64,
    sim_efficiency: Option<f64>,
    sim_efficiency_after_distribution: Option<f64>,
    sim_blocked_share: f64,
    /// sim_efficiency / efficiency − 1.
    sim_error: Option<f64>,
    runs: usize,
}

#[derive(Debug, Serialize)]
struct Report {
    machine: Machine,
    quota_cores: f64,
    period_us: u32,
    frames: u32,
    capsid_size: u32,
    /// Rows the run measured, in the order measured.
    rows: Vec<Row>,
}

#[derive(Debug, Serialize)]
struct Machine {
    cores: usize,
    cpu: String,
    kernel: String,
}

impl Machine {
    fn here() -> Machine {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| {
                t.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split(':').nth(1))
                    .map(|s| s.trim().to_string())
            })
            .unwrap_or_default();
        Machine {
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            cpu,
            kernel: std::fs::read_to_string("/proc/sys/kernel/osrelease")
                .unwrap_or_default()
                .trim()
                .to_string(),
        }
    }
}

/// A scene of the matrix: its job (any algorithm) and frame 0 as
/// `paravol render` writes it.
struct Scene {
    name: String,
    spec: JobSpec,
    resolved: ResolvedJob,
    frame0_png: Vec<u8>,
}

fn scene_spec(args: &BenchCowArgs, scene: &str) -> Result<JobSpec> {
    let mut s = JobSpec::demo_spec();
    let side = match scene {
        "capsid" => {
            s.dataset = DatasetSpec {
                scene: Some("capsid".into()),
                size: Some(args.size),
                ..DatasetSpec::default()
            };
            args.size
        }
        "mrbrain" => {
            s.dataset = DatasetSpec {
                file: Some(MRBRAIN_FILE.into()),
                ..DatasetSpec::default()
            };
            128
        }
        other => bail!("--scenes: unknown scene `{other}` (known: capsid, mrbrain)"),
    };
    s.name = Some(format!("cow {scene}"));
    s.image.width = side;
    s.image.height = side;
    s.path = ViewPath::orbit(Axis::Y, 0.0, 1.0, args.frames);
    Ok(s)
}

fn with_algorithm(spec: &JobSpec, kind: SchedulerKind) -> JobSpec {
    let mut s = spec.clone();
    s.execution.algorithm = kind;
    s
}

fn make_scene(args: &BenchCowArgs, name: &str) -> Result<Scene> {
    let spec = scene_spec(args, name)?;
    let root = paravol_daemon::DataRoot::new(&args.data_dir);
    let resolved = spec.resolve(&root).with_context(|| {
        format!(
            "scene {name}: resolving its job (the volume comes from --data-dir {})",
            args.data_dir.display()
        )
    })?;
    let source = resolved.open_source()?;
    let renderer = FrameRenderer::new(
        Arc::clone(&source),
        &resolved.tf,
        resolved.settings.clone(),
        16,
        1 << 30,
    )?;
    let (first, _) = renderer.render(&resolved.cameras[0], resolved.width, resolved.height)?;
    Ok(Scene {
        name: name.into(),
        spec,
        resolved,
        frame0_png: first.to_png()?,
    })
}

/// What one job measured.
#[derive(Debug, Clone)]
struct Measured {
    ms_per_frame: f64,
    /// When each frame was reported done, ms from submission.
    frame_done_ms: Vec<f64>,
    stats: pb::JobStats,
    link_bytes: u64,
    /// Cores each workstation used on average while the job ran.
    cores_per_workstation: Option<f64>,
    identical: bool,
}

async fn one_job(
    client: &mut Client,
    bed: &testbed::Testbed,
    spec: &JobSpec,
    frames: usize,
    expected_png: &[u8],
) -> Result<Measured> {
    let before = bed.link_bytes()?;
    let cpu_before = bed.cpu_seconds();
    let started = Instant::now();
    let reply = client
        .submit_job(pb::SubmitJobRequest {
            spec_toml: spec.to_toml(),
            token: String::new(),
        })
        .await
        .map_err(rpc_error)?
        .into_inner();
    let mut stream = client
        .watch_job(pb::WatchJobRequest {
            job_id: reply.job_id,
        })
        .await
        .map_err(rpc_error)?
        .into_inner();
    let mut done = vec![f64::NAN; frames];
    let mut stats = None;
    while let Some(e) = stream.message().await.map_err(rpc_error)? {
        let at = started.elapsed().as_secs_f64() * 1e3;
        if let Ok(f) = usize::try_from(e.frame)
            && f < frames
            && done[f].is_nan()
        {
            done[f] = at;
        }
        if e.stats.is_some() {
            stats = e.stats.clone();
        }
        match e.job_state() {
            pb::JobState::Finished => break,
            state if is_terminal(state) => {
                bail!("job {}: {} {}", reply.job_id, state_name(state), e.message)
            }
            _ => {}
        }
    }
    let wall = started.elapsed().as_secs_f64() * 1e3;
    let last = done
        .iter()
        .copied()
        .filter(|t| !t.is_nan())
        .fold(0.0, f64::max);
    let end = if last > 0.0 { last } else { wall };
    for t in &mut done {
        if t.is_nan() {
            *t = end;
        }
    }
    let after = bed.link_bytes()?;
    let cores_per_workstation = match (cpu_before, bed.cpu_seconds()) {
        (Some(a), Some(b)) if wall > 0.0 => Some((b - a) / (wall / 1e3) / f64::from(bed.hosts())),
        _ => None,
    };
    let png = client
        .fetch_file(pb::FetchFileRequest {
            job_id: reply.job_id,
            name: "frame_0000.png".into(),
        })
        .await
        .map_err(rpc_error)?
        .into_inner()
        .data;
    Ok(Measured {
        ms_per_frame: end / frames.max(1) as f64,
        frame_done_ms: done,
        stats: stats.unwrap_or_default(),
        link_bytes: after.0.saturating_sub(before.0),
        cores_per_workstation,
        identical: png == expected_png,
    })
}

type Key = (u32, u32, String, String);

/// Runs `paravol bench cow`.
pub fn run(args: &BenchCowArgs) -> Result<()> {
    testbed::preflight()?;
    if let Some(n) = args.workstations.iter().find(|&&n| n == 0 || n > 32) {
        bail!("--workstations {n}: the testbed has 1 to 32 workstations");
    }
    if let Some(l) = args.links.iter().find(|&&l| l == 0 || l > 10_000) {
        bail!("--links {l}: a link rate is 1 to 10000 Mbit/s");
    }
    if !(args.quota > 0.0 && args.quota <= 64.0) {
        bail!(
            "--quota {}: a CPU quota is a positive number of cores",
            args.quota
        );
    }
    if args.frames == 0 || args.runs == 0 {
        bail!("--frames and --runs must be at least 1");
    }
    let kinds: Vec<(String, SchedulerKind)> = args
        .algorithms
        .iter()
        .map(|a| {
            SchedulerKind::parse(a)
                .map(|k| (a.clone(), k))
                .with_context(|| format!("--algorithms: unknown algorithm `{a}`"))
        })
        .collect::<Result<_>>()?;
    let cost = match &args.calibration {
        None => CostModel::default(),
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{} is not a cost model", p.display()))?,
    };
    for tag in testbed::sweep_stale() {
        output::note(&format!("removed what an earlier run ({tag}) left behind"));
    }
    let exe = std::env::current_exe().context("finding the paravol executable")?;
    let data_root = std::fs::canonicalize(&args.data_dir).unwrap_or_else(|_| args.data_dir.clone());
    let mut scenes = Vec::new();
    for name in &args.scenes {
        output::note(&format!(
            "cow: rendering frame 0 of {name} in this process (the reference bytes)"
        ));
        scenes.push(make_scene(args, name)?);
    }
    let dir = args.keep.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("paravol-cow-{}", std::process::id()))
    });
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let mut measured: HashMap<Key, Vec<Measured>> = HashMap::new();
    let mut order: Vec<Key> = Vec::new();
    let started = Instant::now();
    let outcome: Result<()> = rt.block_on(async {
        // Handlers before the first namespace: a signal from here on is
        // seen at the next await, and the testbed is torn down.
        let signal = paravol_daemon::signal::shutdown_signal()
            .context("installing the SIGINT/SIGTERM handlers")?;
        tokio::pin!(signal);
        let mut counts = args.workstations.clone();
        counts.sort_unstable();
        counts.dedup();
        for &n in &counts {
            let spec = testbed::Spec {
                hosts: n,
                quota_cores: args.quota,
                period_us: args.period_us,
                link_mbit: args.links[0],
                exe: exe.clone(),
                data_root: data_root.clone(),
                dir: dir.join(format!("ws{n}")),
            };
            // A kept directory of an earlier run: its CA must not be reused.
            let _ = std::fs::remove_dir_all(&spec.dir);
            let mut bed = testbed::Testbed::up(spec)?;
            output::note(&format!(
                "cow: testbed up: {n} workstations ({} cores each, {} µs period) in namespaces {}-h1..h{n}, coordinator {}",
                args.quota, args.period_us, bed.tag, bed.url
            ));
            let result = tokio::select! {
                biased;
                s = &mut signal => Err(anyhow::anyhow!("interrupted ({s:?}); the testbed is being removed")),
                r = measure_testbed(args, &mut bed, n, &scenes, &kinds, &mut measured, &mut order, started) => r,
            };
            let left = bed.teardown();
            output::note(&format!(
                "cow: testbed of {n} removed{}",
                if left.is_empty() {
                    String::new()
                } else {
                    format!("; LEFT: {}", left.join(", "))
                }
            ));
            result?;
        }
        Ok(())
    });
    match &outcome {
        Ok(()) => {
            if args.keep.is_none() {
                let _ = std::fs::remove_dir_all(&dir);
            }
        }
        Err(_) => output::note(&format!(
            "cow: the daemons' logs are kept in {}",
            dir.display()
        )),
    }
    outcome?;
    output::note("cow: simulating every row with the same CPU quota and link");
    let rows = rows(args, &scenes, &kinds, &measured, &order, &cost)?;
    let report = Report {
        machine: Machine::here(),
        quota_cores: args.quota,
        period_us: args.period_us,
        frames: args.frames,
        capsid_size: args.size,
        rows,
    };
    if args.json {
        output::line(&serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    if let Some(r) = report.rows.iter().find(|r| !r.identical) {
        bail!(
            "frame 0 of {} workstations / {} Mbit/s / {} / {} differs from paravol render",
            r.workstations,
            r.link_mbit,
            r.algorithm,
            r.scene
        );
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
async fn measure_testbed(
    args: &BenchCowArgs,
    bed: &mut testbed::Testbed,
    n: u32,
    scenes: &[Scene],
    kinds: &[(String, SchedulerKind)],
    measured: &mut HashMap<Key, Vec<Measured>>,
    order: &mut Vec<Key>,
    started: Instant,
) -> Result<()> {
    let mut client = connect_retry(&bed.access).await?;
    if let Err(e) = wait_for_workers(&mut client, n as usize, Duration::from_secs(90)).await {
        bed.check_alive()?;
        return Err(e);
    }
    for &link in &args.links {
        bed.shape(link)?;
        for scene in scenes {
            for (name, kind) in kinds {
                let spec = with_algorithm(&scene.spec, *kind);
                let key = (n, link, name.clone(), scene.name.clone());
                for run in 0..args.runs {
                    let m = one_job(
                        &mut client,
                        bed,
                        &spec,
                        scene.resolved.cameras.len(),
                        &scene.frame0_png,
                    )
                    .await
                    .with_context(|| {
                        format!("{n} workstations, {link} Mbit/s, {name}, {}", scene.name)
                    })?;
                    output::note(&format!(
                        "cow: [{:>5.0} s] {n} ws, {link:>3} Mbit/s, {name:<9} {:<7} run {}: {:.1} ms/frame, {:.0}% blocked, {:.3} cores/ws used, frame 0 {}",
                        started.elapsed().as_secs_f64(),
                        scene.name,
                        run + 1,
                        m.ms_per_frame,
                        100.0 * blocked_share(&m.stats),
                        m.cores_per_workstation.unwrap_or(f64::NAN),
                        if m.identical { "identical" } else { "DIFFERS" }
                    ));
                    if !order.contains(&key) {
                        order.push(key.clone());
                    }
                    measured.entry(key.clone()).or_default().push(m);
                }
            }
        }
    }
    bed.check_alive()
}

fn blocked_share(s: &pb::JobStats) -> f64 {
    let t = (s.busy_ms + s.blocked_ms) as f64;
    if t > 0.0 {
        s.blocked_ms as f64 / t
    } else {
        0.0
    }
}

/// Frame time after the first phase: the frames of later phases over the
/// time from the last frame of the first phase to the last frame.
fn after_distribution(done_ms: &[f64], phase_of: &[u32]) -> f64 {
    let first_end = done_ms
        .iter()
        .zip(phase_of)
        .filter(|(_, p)| **p == 0)
        .map(|(t, _)| *t)
        .fold(0.0, f64::max);
    let later = phase_of.iter().filter(|p| **p > 0).count();
    let end = done_ms.iter().copied().fold(0.0, f64::max);
    if later == 0 {
        end / done_ms.len().max(1) as f64
    } else {
        (end - first_end).max(0.0) / later as f64
    }
}

fn median(v: &[f64]) -> f64 {
    Spread::try_of(v).map_or(0.0, |s| s.median)
}

fn rows(
    args: &BenchCowArgs,
    scenes: &[Scene],
    kinds: &[(String, SchedulerKind)],
    measured: &HashMap<Key, Vec<Measured>>,
    order: &[Key],
    cost: &CostModel,
) -> Result<Vec<Row>> {
    // The simulator's run of every (workstations, link, algorithm, scene)
    // the rows and their one-workstation baselines need.
    let mut sims: HashMap<Key, paravol_common::sim::SimResult> = HashMap::new();
    let kind_of: HashMap<&str, SchedulerKind> =
        kinds.iter().map(|(n, k)| (n.as_str(), *k)).collect();
    for key in order {
        for n in [1, key.0] {
            let k = (n, key.1, key.2.clone(), key.3.clone());
            if sims.contains_key(&k) {
                continue;
            }
            let scene = scenes
                .iter()
                .find(|s| s.name == k.3)
                .expect("invariant: rows are of the run's scenes");
            let mut job = scene.resolved.clone();
            job.params.kind = kind_of[k.2.as_str()];
            let source = job.open_source()?;
            let station = Workstation {
                quota_cores: args.quota,
                link_mbit: f64::from(k.1),
            };
            let t = Instant::now();
            let r = predict(&job, source.as_ref(), n, &station, cost).with_context(|| {
                format!(
                    "simulating {n} workstations, {} Mbit/s, {}, {}",
                    k.1, k.2, k.3
                )
            })?;
            output::note(&format!(
                "cow: sim {n} ws, {:>3} Mbit/s, {:<9} {:<7}: {:.1} ms/frame ({:.1} s)",
                k.1,
                k.2,
                k.3,
                r.ms_per_frame(),
                t.elapsed().as_secs_f64()
            ));
            sims.insert(k, r);
        }
    }
    let mut rows = Vec::new();
    for key in order {
        let runs = &measured[key];
        let sim = &sims[key];
        let phase_of: Vec<u32> = {
            let mut p = vec![0; runs[0].frame_done_ms.len()];
            for f in &sim.frames {
                if let Some(slot) = p.get_mut(f.frame as usize) {
                    *slot = f.phase;
                }
            }
            p
        };
        let times: Vec<f64> = runs.iter().map(|m| m.ms_per_frame).collect();
        let after: Vec<f64> = runs
            .iter()
            .map(|m| after_distribution(&m.frame_done_ms, &phase_of))
            .collect();
        // The counters of the median run.
        let mut by_time: Vec<&Measured> = runs.iter().collect();
        by_time.sort_by(|a, b| a.ms_per_frame.total_cmp(&b.ms_per_frame));
        let mid = by_time[by_time.len() / 2];
        let frames = f64::from(args.frames);
        let base_key = (1, key.1, key.2.clone(), key.3.clone());
        let base = measured.get(&base_key);
        let t1 = base.map(|b| median(&b.iter().map(|m| m.ms_per_frame).collect::<Vec<_>>()));
        let t1_after = base.map(|b| {
            median(
                &b.iter()
                    .map(|m| after_distribution(&m.frame_done_ms, &phase_of))
                    .collect::<Vec<_>>(),
            )
        });
        let tn = median(&times);
        let tn_after = median(&after);
        let eff = t1.map(|t1| efficiency(t1, tn, key.0));
        let sim1 = &sims[&base_key];
        let sim_eff = efficiency(sim1.ms_per_frame(), sim.ms_per_frame(), key.0);
        let sim_eff_after = efficiency(
            sim1.ms_per_frame_after_distribution(),
            sim.ms_per_frame_after_distribution(),
            key.0,
        );
        rows.push(Row {
            workstations: key.0,
            link_mbit: key.1,
            algorithm: key.2.clone(),
            scene: key.3.clone(),
            ms_per_frame: tn,
            ms_per_frame_spread: Spread::try_of(&times).expect("invariant: at least one run"),
            ms_per_frame_after_distribution: tn_after,
            speedup: t1.map(|t1| if tn > 0.0 { t1 / tn } else { 0.0 }),
            efficiency: eff,
            efficiency_after_distribution: t1_after.map(|t1| efficiency(t1, tn_after, key.0)),
            blocked_share: blocked_share(&mid.stats),
            peer_kib_per_frame: mid.stats.bytes_on_wire as f64 / 1024.0 / frames,
            link_kib_per_frame: mid.link_bytes as f64 / 1024.0 / frames,
            cells_per_frame: mid.stats.cells_fetched as f64 / frames,
            cores_per_workstation: mid.cores_per_workstation,
            identical: runs.iter().all(|m| m.identical),
            sim_ms_per_frame: sim.ms_per_frame(),
            sim_efficiency: Some(sim_eff),
            sim_efficiency_after_distribution: Some(sim_eff_after),
            sim_blocked_share: sim.blocked_fraction(),
            sim_error: eff.filter(|e| *e > 0.0).map(|e| sim_eff / e - 1.0),
            runs: runs.len(),
        });
    }
    Ok(rows)
}

fn print_table(report: &Report) {
    output::line(&format!(
        "COW testbed: {} cores ({}), workstations of {} cores each (CFS period {} µs), {} frames per job (y orbit, 1 deg steps), capsid {}^3",
        report.machine.cores,
        report.machine.cpu,
        report.quota_cores,
        report.period_us,
        report.frames,
        report.capsid_size
    ));
    output::line(&format!(
        "{:<8} {:<10} {:>4} {:>5} {:>9} {:>15} {:>8} {:>6} {:>6} {:>8} {:>10} {:>10} {:>8} {:>9} {:>8} {:>6}",
        "scene",
        "algorithm",
        "link",
        "ws",
        "ms/frame",
        "(min-max)",
        "speedup",
        "eff",
        "eff>0",
        "blocked",
        "peerKiB/f",
        "linkKiB/f",
        "cores/ws",
        "sim ms/f",
        "sim eff",
        "same"
    ));
    let opt = |v: Option<f64>, w: usize, p: usize| {
        v.map_or_else(|| format!("{:>w$}", "-"), |v| format!("{v:>w$.p$}"))
    };
    for r in &report.rows {
        output::line(&format!(
            "{:<8} {:<10} {:>4} {:>5} {:>9.1} {:>15} {} {} {} {:>7.0}% {:>10.1} {:>10.1} {} {:>9.1} {} {:>6}",
            r.scene,
            r.algorithm,
            r.link_mbit,
            r.workstations,
            r.ms_per_frame,
            format!(
                "({:.1}-{:.1})",
                r.ms_per_frame_spread.min, r.ms_per_frame_spread.max
            ),
            opt(r.speedup, 8, 2),
            opt(r.efficiency, 6, 2),
            opt(r.efficiency_after_distribution, 6, 2),
            100.0 * r.blocked_share,
            r.peer_kib_per_frame,
            r.link_kib_per_frame,
            opt(r.cores_per_workstation, 8, 3),
            r.sim_ms_per_frame,
            opt(r.sim_efficiency, 8, 2),
            if r.identical { "yes" } else { "NO" }
        ));
    }
    output::line(
        "ms/frame: submission to last frame, per frame (median of runs); eff: T(1)/(n·T(n)) at the same link; \
         eff>0: frames after the first phase only; blocked: workers' time waiting for cells over busy + blocked; \
         peer: cell traffic the workers counted; link: all bytes the workstations sent (switch ports); \
         cores/ws: CPU each workstation really used (cpuacct) while the job ran; \
         sim: the simulator's prediction for the same quota and link; same: frame 0 byte-identical to paravol render",
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn after_distribution_leaves_the_first_phase_out() {
        // Phase 0 ends at 100 ms; 2 later frames end by 140 ms.
        let done = [60.0, 100.0, 120.0, 140.0];
        assert_eq!(after_distribution(&done, &[0, 0, 1, 1]), 20.0);
        // One phase: the time from submission.
        assert_eq!(after_distribution(&done, &[0, 0, 0, 0]), 35.0);
    }
}
