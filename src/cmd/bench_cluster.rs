//! `paravol bench cluster`: the real cluster on loopback (1, 2 and 4
//! worker processes, gRPC and QUIC, each algorithm) against `paravol
//! render` of the same frames, measured in the same run.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use paravol_common::job::JobSpec;
use paravol_common::render::FrameRenderer;
use paravol_proto::pb;
use serde::Serialize;

use super::cluster::{rpc_error, wait_for_workers};
use super::demo::{LocalCluster, connect_retry};
use crate::output;
use paravol_common::stats::Spread;

/// Arguments of `paravol bench cluster`.
#[derive(Debug, Args)]
pub struct BenchClusterArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Frames per job (an orbit about y in 1 degree steps).
    #[arg(long, default_value_t = 12)]
    pub frames: u32,
    /// Capsid size in voxels (the image is as large).
    #[arg(long, default_value_t = 256)]
    pub size: u32,
    /// Worker counts to run, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    pub workers: Vec<u32>,
    /// Transports, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "grpc,quic")]
    pub transports: Vec<String>,
    /// Algorithms, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "cellflow,activeray,rayfront"
    )]
    pub algorithms: Vec<String>,
    /// Runs of each job (the figures are the median run).
    #[arg(long, default_value_t = 3)]
    pub runs: u32,
    /// Render threads of each worker (default: the cores shared out, at
    /// least 1). `--threads-per-worker 1` shows what marching on all cores
    /// buys.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub threads_per_worker: Option<u16>,
    /// Keep each cluster's logs (coordinator and workers) in
    /// `DIR/workers-N` instead of removing them with the cluster.
    #[arg(long, value_name = "DIR")]
    pub keep_logs: Option<std::path::PathBuf>,
}

/// The figures of one cluster configuration.
#[derive(Debug, Serialize)]
struct Row {
    workers: u32,
    /// Render threads of each worker.
    threads_per_worker: usize,
    transport: String,
    algorithm: String,
    /// Wall time from submission to the last frame written, per frame
    /// (includes planning the job on every worker and loading home cells).
    ms_per_frame: Spread,
    cells_per_frame: f64,
    kib_per_frame: f64,
    /// Worker time blocked waiting for cells, per frame, summed over workers.
    blocked_ms_per_frame: f64,
    /// Blocked share of the workers' (busy + blocked) time.
    blocked_share: f64,
    /// CPU time (user + system) the workers used in the median run, over
    /// its wall time: cores kept busy. Near the machine's core count the
    /// cluster is CPU-bound, and its blocked time is largely workers waiting
    /// for peers that wait for a core. `None` where /proc is missing.
    worker_cores: Option<f64>,
    /// The same for the coordinator (tile decoding, PNG and GIF encoding).
    coordinator_cores: Option<f64>,
    /// Worker plus coordinator CPU of the median run, over the CPU of
    /// `paravol render` of the job from scratch (median run).
    cpu_over_render: Option<f64>,
    /// Paired ratios: each run's ms/frame over that of a `paravol render`
    /// of the job from scratch (files included) run just before it, in
    /// this process, while the cluster idles. Runs minutes apart on a VM
    /// can differ by more than the 10% the 1-worker target allows; a pair
    /// shares the machine's state, so this is the ratio the target reads.
    paired_time_over_render: Spread,
    /// The same pairs' CPU: worker plus coordinator CPU over the render's.
    /// `None` where /proc is missing.
    paired_cpu_over_render: Option<Spread>,
    /// Frame 0 of every run was byte-identical to the single-process PNG.
    identical: bool,
}

/// The whole run.
#[derive(Debug, Serialize)]
struct Report {
    scene: String,
    size: u32,
    frames: u32,
    cores: usize,
    /// `paravol render` of the same frames in this process, all cores,
    /// with every cell already made (warm).
    single_process_ms_per_frame: Spread,
    /// `paravol render` of the same job from scratch, in this process: a
    /// new source and renderer, cells made on demand, every frame written
    /// as PNG and the animation built (on the writer thread `paravol
    /// render` uses, into a temporary directory), as the cluster's job
    /// writes them; wall time per frame over `runs` runs. The cluster rows
    /// compare with this.
    single_process_cold_ms_per_frame: Spread,
    /// The same job from scratch without writing any file: the renderer
    /// alone (the job's tile size and cache, as `paravol render`), per
    /// frame.
    single_process_renderer_cold_ms_per_frame: Spread,
    /// CPU time of this process (user + system) per `paravol render` job
    /// from scratch, files included, in ms (median of the runs); `None`
    /// where /proc is missing.
    single_process_cold_cpu_ms: Option<f64>,
    /// Error of frame 0 (single process, so of every row: they are
    /// byte-identical) against the f64 reference at 1/8-voxel steps.
    psnr_db: f64,
    max_abs_error: f64,
    rows: Vec<Row>,
}

fn spec(size: u32, frames: u32, algorithm: &str, transport: &str) -> Result<String> {
    let mut s = JobSpec::demo_spec();
    s.name = Some(format!("bench {algorithm} {transport}"));
    s.dataset.size = Some(size);
    s.image.width = size;
    s.image.height = size;
    s.path =
        paravol_common::camera::ViewPath::orbit(paravol_common::camera::Axis::Y, 0.0, 1.0, frames);
    let text = s.to_toml();
    let text = text.replace(
        "algorithm = \"auto\"",
        &format!("algorithm = \"{algorithm}\""),
    );
    let text = text.replace(
        "transport = \"grpc\"",
        &format!("transport = \"{transport}\""),
    );
    let check = JobSpec::from_toml(&text).context("the bench spec")?;
    if check.to_toml() != text {
        bail!("internal: the bench spec did not take algorithm/transport");
    }
    Ok(text)
}

/// Runs one job; returns (wall ms/frame, stats).
async fn one_job(
    client: &mut super::cluster::Client,
    text: &str,
) -> Result<(f64, pb::JobStats, Vec<u8>)> {
    let started = Instant::now();
    let reply = client
        .submit_job(pb::SubmitJobRequest {
            spec_toml: text.into(),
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
    let mut stats = None;
    let mut done = 0;
    while let Some(e) = stream.message().await.map_err(rpc_error)? {
        done = e.frames_done;
        if e.stats.is_some() {
            stats = e.stats.clone();
        }
        match e.job_state() {
            pb::JobState::Finished => break,
            state if super::cluster::is_terminal(state) => {
                bail!(
                    "bench job {}: {} {}",
                    reply.job_id,
                    super::cluster::state_name(state),
                    e.message
                )
            }
            _ => {}
        }
    }
    let wall = started.elapsed().as_secs_f64() * 1e3 / f64::from(done.max(1));
    let png = client
        .fetch_file(pb::FetchFileRequest {
            job_id: reply.job_id,
            name: "frame_0000.png".into(),
        })
        .await
        .map_err(rpc_error)?
        .into_inner()
        .data;
    Ok((wall, stats.unwrap_or_default(), png))
}

/// Runs `paravol bench cluster`.
pub fn run(args: &BenchClusterArgs) -> Result<()> {
    if let Some(n) = args.workers.iter().find(|&&n| n == 0 || n > 64) {
        bail!("--workers {n}: a loopback cluster has 1 to 64 workers");
    }
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    // The single-process render of the same frames.
    let text = spec(args.size, args.frames, "rayfront", "grpc")?;
    let resolved =
        JobSpec::from_toml(&text)?.resolve(&paravol_daemon::DataRoot::new(std::env::temp_dir()))?;
    let source = resolved.open_source()?;
    let renderer = FrameRenderer::new(
        Arc::clone(&source),
        &resolved.tf,
        resolved.settings.clone(),
        16,
        1 << 30,
    )?;
    let (first, _) = renderer.render(&resolved.cameras[0], resolved.width, resolved.height)?;
    let first_png = first.to_png()?;
    let reference = paravol_common::render::reference::render_reference(
        source.as_ref(),
        &resolved.tf,
        &resolved.settings,
        &resolved.cameras[0],
        resolved.width,
        resolved.height,
        0.125,
    )?;
    let err = paravol_common::image::compare(&first, &reference)?;
    let mut times = Vec::new();
    for c in &resolved.cameras {
        let t = Instant::now();
        renderer.render(c, resolved.width, resolved.height)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let single = Spread::of(&times);
    let per_frame =
        |t: Instant| t.elapsed().as_secs_f64() * 1e3 / resolved.cameras.len().max(1) as f64;
    let mut renderer_cold = Vec::new();
    let mut cold = Vec::new();
    let mut cold_cpu = Vec::new();
    let out = RemovedOnDrop(
        std::env::temp_dir().join(format!("paravol-bench-render-{}", std::process::id())),
    );
    let out = &out.0;
    // `paravol render` of the job from scratch, files included: ms/frame
    // and the CPU it used (ms).
    let render_job = || -> Result<(f64, Option<f64>)> {
        let _ = std::fs::remove_dir_all(out);
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let t = Instant::now();
        let cpu = cpu_ms(std::process::id());
        super::render::render_in_core(&resolved, resolved.open_source()?, out, true, false)?;
        let ms = per_frame(t);
        Ok((ms, cpu.zip(cpu_ms(std::process::id())).map(|(a, b)| b - a)))
    };
    let job_cache = usize::try_from(resolved.params.cache_bytes).unwrap_or(usize::MAX);
    for _ in 0..args.runs.max(1) {
        let t = Instant::now();
        let source = resolved.open_source()?;
        // The job's tile size and cache, as `paravol render` uses.
        let renderer = FrameRenderer::new(
            source,
            &resolved.tf,
            resolved.settings.clone(),
            resolved.tile_size,
            job_cache,
        )?;
        for c in &resolved.cameras {
            renderer.render(c, resolved.width, resolved.height)?;
        }
        renderer_cold.push(per_frame(t));
        let (ms, cpu) = render_job()?;
        cold.push(ms);
        cold_cpu.extend(cpu);
    }
    let cold_cpu = (!cold_cpu.is_empty()).then(|| Spread::of(&cold_cpu).median);
    let cold = Spread::of(&cold);
    let renderer_cold = Spread::of(&renderer_cold);
    tracing::info!(
        warm_ms = single.median,
        cold_ms = cold.median,
        "single-process render measured"
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let mut rows = Vec::new();
    for &n in &args.workers {
        let dir = RemovedOnDrop(
            std::env::temp_dir().join(format!("paravol-bench-{}-{n}", std::process::id())),
        );
        let dir = &dir.0;
        let threads = args
            .threads_per_worker
            .map_or((cores / n as usize).max(1), usize::from);
        let cluster = LocalCluster::start(dir, n, threads)?;
        let pids = cluster.process_ids();
        let result: Result<()> = rt.block_on(async {
            let mut client = connect_retry(&cluster.access).await?;
            wait_for_workers(&mut client, n as usize, Duration::from_secs(60)).await?;
            for transport in &args.transports {
                for algorithm in &args.algorithms {
                    let text = spec(args.size, args.frames, algorithm, transport)?;
                    let mut wall = Vec::new();
                    let mut all = Vec::new();
                    let mut identical = true;
                    let (mut paired, mut paired_cpu) = (Vec::new(), Vec::new());
                    for _ in 0..args.runs.max(1) {
                        let (render_ms, render_cpu) = render_job()?;
                        let before = pids.iter().map(|&p| cpu_ms(p)).collect::<Vec<_>>();
                        let started = Instant::now();
                        let (w, st, png) = one_job(&mut client, &text).await?;
                        let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
                        let used = |range: std::ops::Range<usize>| -> Option<f64> {
                            range
                                .map(|i| Some(cpu_ms(pids[i])? - before[i]?))
                                .sum::<Option<f64>>()
                        };
                        let cores = (
                            used(1..pids.len()).map(|ms| ms / elapsed_ms),
                            used(0..1).map(|ms| ms / elapsed_ms),
                            used(0..pids.len()),
                        );
                        identical &= png == first_png;
                        paired.push(w / render_ms);
                        if let (Some(c), Some(r)) = (cores.2, render_cpu)
                            && r > 0.0
                        {
                            paired_cpu.push(c / r);
                        }
                        wall.push(w);
                        all.push((w, st, cores));
                    }
                    all.sort_by(|a, b| a.0.total_cmp(&b.0));
                    let (_, st, (worker_cores, coordinator_cores, cpu)) = &all[all.len() / 2];
                    let f = f64::from(args.frames);
                    let worker_ms = (st.busy_ms + st.blocked_ms) as f64;
                    let row = Row {
                        workers: n,
                        threads_per_worker: threads,
                        transport: transport.clone(),
                        algorithm: algorithm.clone(),
                        ms_per_frame: Spread::of(&wall),
                        cells_per_frame: st.cells_fetched as f64 / f,
                        kib_per_frame: st.bytes_on_wire as f64 / 1024.0 / f,
                        blocked_ms_per_frame: st.blocked_ms as f64 / f,
                        blocked_share: if worker_ms > 0.0 {
                            st.blocked_ms as f64 / worker_ms
                        } else {
                            0.0
                        },
                        worker_cores: *worker_cores,
                        coordinator_cores: *coordinator_cores,
                        cpu_over_render: cpu.zip(cold_cpu).map(|(c, r)| c / r),
                        paired_time_over_render: Spread::of(&paired),
                        paired_cpu_over_render: Spread::try_of(&paired_cpu),
                        identical,
                    };
                    tracing::info!(
                        workers = n,
                        %transport,
                        %algorithm,
                        ms_per_frame = row.ms_per_frame.median,
                        "measured"
                    );
                    rows.push(row);
                }
            }
            Ok(())
        });
        drop(cluster);
        if let Some(keep) = &args.keep_logs {
            let to = keep.join(format!("workers-{n}"));
            keep_logs(dir, &to).with_context(|| format!("keeping the logs in {}", to.display()))?;
        }
        result?;
    }
    let report = Report {
        scene: "capsid".into(),
        size: args.size,
        frames: args.frames,
        cores,
        single_process_ms_per_frame: single,
        single_process_cold_ms_per_frame: cold,
        single_process_renderer_cold_ms_per_frame: renderer_cold,
        single_process_cold_cpu_ms: cold_cpu,
        psnr_db: err.psnr_db,
        max_abs_error: err.max_abs,
        rows,
    };
    if args.json {
        output::line(&serde_json::to_string_pretty(&report)?);
    } else {
        print_table(args, &report);
    }
    if let Some(r) = report.rows.iter().find(|r| !r.identical) {
        bail!(
            "frame 0 of {} workers / {} / {} differs from the single-process render",
            r.workers,
            r.transport,
            r.algorithm
        );
    }
    Ok(())
}

/// A temporary directory, removed however the bench ends (an error
/// included).
struct RemovedOnDrop(std::path::PathBuf);

impl Drop for RemovedOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Copies the `*.log` files of a cluster's directory into `to`.
fn keep_logs(dir: &std::path::Path, to: &std::path::Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "log")
            && let Some(name) = path.file_name()
        {
            std::fs::copy(&path, to.join(name))?;
        }
    }
    Ok(())
}

/// Clock ticks per second of the times in `/proc/<pid>/stat` (`USER_HZ`,
/// which Linux keeps at 100 on every architecture it runs this on, whatever
/// the kernel's own tick rate).
const USER_HZ: f64 = 100.0;

/// User plus system CPU time of process `pid` and all its threads, in ms,
/// from `/proc/<pid>/stat` (fields 14 and 15); `None` where it cannot be
/// read (no /proc, or the process is gone).
fn cpu_ms(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces.
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut fields = rest.split_ascii_whitespace().skip(11);
    let utime: f64 = fields.next()?.parse().ok()?;
    let stime: f64 = fields.next()?.parse().ok()?;
    Some((utime + stime) * 1e3 / USER_HZ)
}

fn print_table(args: &BenchClusterArgs, report: &Report) {
    let cores = report.cores;
    output::line(&format!(
        "capsid {s}^3 -> {s}^2, {} frames of a y orbit (1 deg steps), {} runs per row, {} cores",
        args.frames,
        args.runs,
        cores,
        s = args.size
    ));
    output::line(&format!(
        "paravol render (one process, {} threads): {:.1} ms/frame with every cell made (p10 {:.1}, p90 {:.1}); \
         {:.1} ms/frame for the whole job from scratch with its PNG frames and animation, as the cluster writes them (min {:.1}, max {:.1}); \
         {:.1} ms/frame from scratch writing nothing (min {:.1}, max {:.1})",
        rayon::current_num_threads(),
        report.single_process_ms_per_frame.median,
        report.single_process_ms_per_frame.p10,
        report.single_process_ms_per_frame.p90,
        report.single_process_cold_ms_per_frame.median,
        report.single_process_cold_ms_per_frame.min,
        report.single_process_cold_ms_per_frame.max,
        report.single_process_renderer_cold_ms_per_frame.median,
        report.single_process_renderer_cold_ms_per_frame.min,
        report.single_process_renderer_cold_ms_per_frame.max,
    ));
    if let Some(cpu) = report.single_process_cold_cpu_ms {
        output::line(&format!(
            "paravol render from scratch used {:.2} s of CPU per job ({:.2} cores over its wall time)",
            cpu / 1e3,
            cpu / (report.single_process_cold_ms_per_frame.median * f64::from(args.frames))
        ));
    }
    output::line(&format!(
        "error of every frame below vs the f64 reference (frame 0): PSNR {:.1} dB, max abs {:.4}",
        report.psnr_db, report.max_abs_error
    ));
    output::line(&format!(
        "{:>7} {:>7} {:<9} {:<10} {:>9} {:>15} {:>11} {:>12} {:>8} {:>19} {:>11} {:>10}",
        "workers",
        "threads",
        "transport",
        "algorithm",
        "ms/frame",
        "(min-max)",
        "cells/frame",
        "KiB/frame",
        "blocked",
        "time/render",
        "cores w+c",
        "cpu/render"
    ));
    for r in &report.rows {
        output::line(&format!(
            "{:>7} {:>7} {:<9} {:<10} {:>9.1} {:>15} {:>11.1} {:>12.1} {:>7.0}% {:>19} {:>11} {:>10}",
            r.workers,
            r.threads_per_worker,
            r.transport,
            r.algorithm,
            r.ms_per_frame.median,
            format!("({:.1}-{:.1})", r.ms_per_frame.min, r.ms_per_frame.max),
            r.cells_per_frame,
            r.kib_per_frame,
            100.0 * r.blocked_share,
            format!(
                "{:.2}x ({:.2}-{:.2})",
                r.paired_time_over_render.median,
                r.paired_time_over_render.min,
                r.paired_time_over_render.max
            ),
            match (r.worker_cores, r.coordinator_cores) {
                (Some(w), Some(c)) => format!("{w:.2}+{c:.2}"),
                _ => "-".into(),
            },
            r.paired_cpu_over_render
                .map_or("-".into(), |x| format!("{:.2}x", x.median)),
        ));
    }
    output::line(
        "ms/frame: submission to last frame written, per frame (median run); \
         threads: render threads of each worker; \
         blocked: workers' time waiting for cells over busy + blocked; \
         time/render: each run's ms/frame over that of a paravol render of the job from scratch (files included) run just before it, median (min-max) of the pairs; \
         cores w+c: CPU time of the workers and of the coordinator over the job's wall time (median run; near the core count the cluster is CPU-bound, and blocked time is then mostly waiting for peers that wait for a core); \
         cpu/render: their CPU time over that paravol render's, median of the pairs",
    );
    output::line(&format!(
        "frame 0 of every run {} byte-identical to the single-process render, so every row has its error",
        if report.rows.iter().all(|r| r.identical) {
            "is"
        } else {
            "is NOT"
        }
    ));
}
