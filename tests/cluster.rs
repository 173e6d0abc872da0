//! The real cluster: a coordinator and workers as separate processes on
//! 127.0.0.1, real gRPC and QUIC sockets, a real SQLite job store.
// The helpers below are test harness: a failed step should fail the test.
#![allow(clippy::unwrap_used, clippy::print_stderr)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use paravol_common::job::JobSpec;
use paravol_common::render::FrameRenderer;
use paravol_proto::pb;
use paravol_proto::pb::coordinator_client::CoordinatorClient;
use tonic::transport::Channel;

struct Cluster {
    coordinator: Option<Child>,
    workers: Vec<Option<Child>>,
    url: String,
    port: u16,
    dir: PathBuf,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for c in self
            .workers
            .iter_mut()
            .flatten()
            .chain(self.coordinator.as_mut())
        {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_paravol")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("paravol-cluster-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn start_coordinator(dir: &Path, port: u16, tag: &str) -> (Child, String) {
    let log = std::fs::File::create(dir.join(format!("coordinator-{tag}.log"))).unwrap();
    let mut child = Command::new(exe())
        .args([
            "coordinator",
            "--insecure",
            "--print-addr",
            "--lease-ms",
            "2000",
        ])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .arg("--state-dir")
        .arg(dir.join("state"))
        .arg("--data-root")
        .arg(dir)
        .env("PARAVOL_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("coordinator: {line}"))
        .to_string();
    (child, format!("http://{addr}"))
}

fn start_worker(dir: &Path, url: &str, i: usize) -> Child {
    let log = std::fs::File::create(dir.join(format!("worker-{i}.log"))).unwrap();
    Command::new(exe())
        .args([
            "worker",
            "--insecure",
            "--listen-grpc",
            "127.0.0.1:0",
            "--listen-quic",
            "127.0.0.1:0",
            "--threads",
            "1",
        ])
        .args(["--coordinator", url, "--name", &format!("w{i}")])
        .arg("--data-root")
        .arg(dir)
        .env("PARAVOL_LOG", "info")
        .env("PARAVOL_HEARTBEAT_MS", "200")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap()
}

impl Cluster {
    fn start(name: &str, workers: usize) -> Cluster {
        let dir = temp_dir(name);
        let port = free_port();
        let (c, url) = start_coordinator(&dir, port, "0");
        let workers = (0..workers)
            .map(|i| Some(start_worker(&dir, &url, i)))
            .collect();
        Cluster {
            coordinator: Some(c),
            workers,
            url,
            port,
            dir,
        }
    }

    async fn client(&self) -> CoordinatorClient<Channel> {
        let started = Instant::now();
        loop {
            if let Ok(c) = CoordinatorClient::connect(self.url.clone()).await {
                return c;
            }
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "the coordinator never answered"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    async fn wait_workers(&self, client: &mut CoordinatorClient<Channel>, n: usize) {
        let started = Instant::now();
        loop {
            let ready = client
                .list_workers(pb::ListWorkersRequest {})
                .await
                .map(|r| r.into_inner().workers.iter().filter(|w| w.ready).count())
                .unwrap_or(0);
            if ready >= n {
                return;
            }
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "only {ready} of {n} workers came up"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(name)).unwrap_or_default()
    }
}

fn spec(algorithm: &str, transport: &str, frames: u32, size: u32) -> String {
    format!(
        r#"name = "test {algorithm} {transport}"
[dataset]
scene = "capsid"
size = {size}
[image]
width = {size}
height = {size}
[camera]
projection = "perspective"
[path]
kind = "orbit"
axis = "y"
start_deg = 10.0
step_deg = 7.0
frames = {frames}
distance = 2.4
elevation_deg = 15.0
[sampling]
early_termination = 0.97
[execution]
algorithm = "{algorithm}"
tile_size = 8
cell_size = 8
cache_per_worker = "4MiB"
frames_per_phase = 3
transport = "{transport}"
"#
    )
}

/// The single-process frames of a spec, as PNG bytes.
fn expected_pngs(spec_text: &str, dir: &Path) -> Vec<Vec<u8>> {
    let resolved = JobSpec::from_toml(spec_text)
        .unwrap()
        .resolve(&paravol_daemon::DataRoot::new(dir))
        .unwrap();
    let source = resolved.open_source().unwrap();
    let r = FrameRenderer::new(
        Arc::clone(&source),
        &resolved.tf,
        resolved.settings.clone(),
        16,
        1 << 28,
    )
    .unwrap();
    resolved
        .cameras
        .iter()
        .map(|c| {
            r.render(c, resolved.width, resolved.height)
                .unwrap()
                .0
                .to_png()
                .unwrap()
        })
        .collect()
}

async fn run_job(client: &mut CoordinatorClient<Channel>, spec_text: &str) -> (u64, pb::JobEvent) {
    let reply = client
        .submit_job(pb::SubmitJobRequest {
            spec_toml: spec_text.into(),
            token: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    (reply.job_id, wait_job(client, reply.job_id).await)
}

/// Submits a job and returns once `frames` of its frames are written.
async fn submit_and_wait_for_frames(
    client: &mut CoordinatorClient<Channel>,
    text: &str,
    frames: u32,
) -> u64 {
    let job = client
        .submit_job(pb::SubmitJobRequest {
            spec_toml: text.into(),
            token: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let mut stream = client
        .watch_job(pb::WatchJobRequest { job_id: job })
        .await
        .unwrap()
        .into_inner();
    while let Some(e) = stream.message().await.unwrap() {
        if e.frames_done >= frames {
            break;
        }
    }
    job
}

async fn wait_job(client: &mut CoordinatorClient<Channel>, job: u64) -> pb::JobEvent {
    let mut stream = client
        .watch_job(pb::WatchJobRequest { job_id: job })
        .await
        .unwrap()
        .into_inner();
    let mut last = None;
    while let Ok(Some(e)) = tokio::time::timeout(Duration::from_secs(120), stream.message())
        .await
        .unwrap()
    {
        let end = matches!(
            e.job_state(),
            pb::JobState::Finished | pb::JobState::Failed | pb::JobState::Cancelled
        );
        last = Some(e);
        if end {
            break;
        }
    }
    last.expect("a job event")
}

async fn frames_of(client: &mut CoordinatorClient<Channel>, job: u64, n: usize) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    for f in 0..n {
        let data = client
            .fetch_file(pb::FetchFileRequest {
                job_id: job,
                name: format!("frame_{f:04}.png"),
            })
            .await
            .unwrap()
            .into_inner()
            .data;
        out.push(data);
    }
    out
}

/// Each algorithm × gRPC/QUIC × 1, 2 and 4 workers: every frame equals the
/// single-process render.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_algorithm_and_transport_matches_the_single_process_render() {
    let frames = 4;
    for workers in [1usize, 2, 4] {
        let cluster = Cluster::start(&format!("match{workers}"), workers);
        let mut client = cluster.client().await;
        cluster.wait_workers(&mut client, workers).await;
        for transport in ["grpc", "quic"] {
            for algorithm in ["cellflow", "activeray", "rayfront"] {
                let text = spec(algorithm, transport, frames, 40);
                let want = expected_pngs(&text, &cluster.dir);
                let (job, end) = run_job(&mut client, &text).await;
                assert_eq!(
                    end.state, "finished",
                    "{algorithm}/{transport}/{workers}: {}",
                    end.message
                );
                let got = frames_of(&mut client, job, frames as usize).await;
                for (f, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        a == b,
                        "{algorithm} over {transport} on {workers} workers: frame {f} differs"
                    );
                }
                let gif = client
                    .fetch_file(pb::FetchFileRequest {
                        job_id: job,
                        name: "animation.gif".into(),
                    })
                    .await
                    .unwrap()
                    .into_inner()
                    .data;
                assert_eq!(&gif[..6], b"GIF89a");
            }
        }
    }
}

/// kill -9 one worker mid-job: the job completes with the same frames, the
/// loss was detected within 5 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_worker_is_replaced_and_the_frames_are_identical() {
    let mut cluster = Cluster::start("kill-worker", 3);
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 3).await;
    let frames = 24;
    let text = spec("activeray", "grpc", frames, 96);
    // Wait for the first frame, then kill a worker outright.
    let job = submit_and_wait_for_frames(&mut client, &text, 1).await;
    let mut victim = cluster.workers[1].take().unwrap();
    victim.kill().unwrap();
    let _ = victim.wait();
    let end = wait_job(&mut client, job).await;
    assert_eq!(end.state, "finished", "{}", end.message);
    let stats = end.stats.unwrap_or_default();
    assert!(stats.worker_losses >= 1, "the loss was not noticed");
    assert!(
        stats.lost_detect_ms <= 5000.0,
        "detected after {} ms",
        stats.lost_detect_ms
    );
    eprintln!("worker loss detected after {} ms", stats.lost_detect_ms);
    let want = expected_pngs(&text, &cluster.dir);
    let got = frames_of(&mut client, job, frames as usize).await;
    for (f, (a, b)) in got.iter().zip(&want).enumerate() {
        assert!(a == b, "frame {f} differs after the worker loss");
    }
    assert!(cluster.log("coordinator-0.log").contains("worker lost"));
}

/// SIGTERM one worker mid-job: it leaves at once (no lease to wait for),
/// exits cleanly, and the job completes with the same frames.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_stopped_with_sigterm_leaves_and_the_frames_are_identical() {
    let mut cluster = Cluster::start("sigterm-worker", 3);
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 3).await;
    let frames = 24;
    let text = spec("rayfront", "quic", frames, 96);
    let job = submit_and_wait_for_frames(&mut client, &text, 1).await;
    let mut victim = cluster.workers[2].take().unwrap();
    let stopped = Instant::now();
    let status = Command::new("kill")
        .args(["-TERM", &victim.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let exit = victim.wait().unwrap();
    assert!(exit.success(), "the worker exited with {exit}");
    assert!(
        stopped.elapsed() < Duration::from_secs(5),
        "the worker took {:?} to stop",
        stopped.elapsed()
    );
    let end = wait_job(&mut client, job).await;
    assert_eq!(end.state, "finished", "{}", end.message);
    let want = expected_pngs(&text, &cluster.dir);
    let got = frames_of(&mut client, job, frames as usize).await;
    for (f, (a, b)) in got.iter().zip(&want).enumerate() {
        assert!(a == b, "frame {f} differs after the worker left");
    }
    assert!(cluster.log("coordinator-0.log").contains("worker left"));
    assert!(cluster.log("worker-2.log").contains("left the cluster"));
    assert!(!cluster.log("coordinator-0.log").contains("lease lapsed"));
}

/// kill -9 the coordinator mid-job and restart it: the job completes, no
/// frame is lost or written twice.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_coordinator_resumes_without_losing_or_duplicating_frames() {
    let mut cluster = Cluster::start("kill-coordinator", 2);
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 2).await;
    let frames = 24;
    let text = spec("rayfront", "grpc", frames, 96);
    let job = submit_and_wait_for_frames(&mut client, &text, 2).await;
    let mut old = cluster.coordinator.take().unwrap();
    old.kill().unwrap();
    let _ = old.wait();
    let (c, url) = start_coordinator(&cluster.dir, cluster.port, "1");
    assert_eq!(url, cluster.url);
    cluster.coordinator = Some(c);
    let mut client = cluster.client().await;
    let end = wait_job(&mut client, job).await;
    assert_eq!(end.state, "finished", "{}", end.message);
    assert_eq!(end.frames_done, frames);
    let want = expected_pngs(&text, &cluster.dir);
    let got = frames_of(&mut client, job, frames as usize).await;
    for (f, (a, b)) in got.iter().zip(&want).enumerate() {
        assert!(a == b, "frame {f} differs after the restart");
    }
    let log = cluster.log("coordinator-1.log");
    assert!(log.contains("resuming"), "{log}");
    assert!(
        !log.contains("already recorded"),
        "a frame was written twice"
    );
}

/// Bad job specs get a clear error and the coordinator stays healthy.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_specs_are_refused_and_the_coordinator_stays_healthy() {
    let cluster = Cluster::start("bad-specs", 1);
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 1).await;
    let good = spec("rayfront", "grpc", 2, 32);
    let cases = [
        (
            good.replace(
                "scene = \"capsid\"\nsize = 32",
                "store = \"../../etc/passwd.pvs\"",
            ),
            "outside the data root",
        ),
        (
            good.replace("scene = \"capsid\"", "scene = \"blob\""),
            "unknown scene",
        ),
        (good.replace("width = 32", "width = 0"), "image.width"),
        (
            good.replace("size = 32\n[image]", "size = 0\n[image]"),
            "dataset.size",
        ),
        (
            good.replace("cache_per_worker = \"4MiB\"", "cache_per_worker = \"1KiB\""),
            "cache_per_worker",
        ),
        (good.replace("[camera]", "[camera\n"), "not valid TOML"),
        (
            good.replace("tile_size = 8", "tile_size = 8\ncolour = 3"),
            "colour",
        ),
    ];
    for (text, want) in &cases {
        let err = client
            .submit_job(pb::SubmitJobRequest {
                spec_toml: text.clone(),
                token: String::new(),
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument, "{want}: {err}");
        assert!(
            err.message().contains(want),
            "expected `{want}` in: {}",
            err.message()
        );
        // The CLI says the same.
        let file = cluster.dir.join("bad.toml");
        std::fs::write(&file, text).unwrap();
        let out = Command::new(exe())
            .args([
                "submit",
                file.to_str().unwrap(),
                "--coordinator",
                &cluster.url,
                "--detach",
            ])
            .env("PARAVOL_LOG", "warn")
            .output()
            .unwrap();
        assert!(!out.status.success());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(want), "{stderr}");
    }
    let (_, end) = run_job(&mut client, &good).await;
    assert_eq!(
        end.state, "finished",
        "the coordinator is unhealthy after bad specs: {}",
        end.message
    );
}

/// The demo runs with small settings and prints its summary.
#[test]
fn the_demo_runs_and_prints_its_summary() {
    let out = temp_dir("demo").join("frames");
    let o = Command::new(exe())
        .args([
            "demo",
            "--frames",
            "4",
            "--size",
            "48",
            "--compare-frames",
            "2",
            "--workers",
            "2",
        ])
        .arg("--out")
        .arg(&out)
        .env("PARAVOL_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for want in [
        "frame time",
        "cells fetched",
        "cache hit rate",
        "bytes on the wire",
        "error vs reference",
        "byte-identical",
        "cellflow",
        "activeray",
        "rayfront",
    ] {
        assert!(
            stdout.contains(want),
            "the summary lacks `{want}`:\n{stdout}"
        );
    }
    for f in 0..4 {
        assert!(out.join(format!("frame_{f:04}.png")).is_file());
    }
    assert!(out.join("animation.gif").is_file());
}

/// `paravol bench cluster` runs end to end (tiny settings) and reports
/// every row with frames identical to the single-process render. Its worker
/// has two render threads (batches handed to the pool), which the other
/// cluster tests' one-thread workers do not exercise.
#[test]
fn bench_cluster_reports_every_row_with_identical_frames() {
    let o = Command::new(exe())
        .args([
            "bench",
            "cluster",
            "--json",
            "--size",
            "32",
            "--frames",
            "2",
            "--runs",
            "1",
            "--workers",
            "1",
            "--threads-per-worker",
            "2",
        ])
        .env("PARAVOL_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 6, "2 transports x 3 algorithms");
    for r in rows {
        assert_eq!(r["identical"], true, "{r}");
        assert_eq!(r["threads_per_worker"], 2, "{r}");
        assert!(r["ms_per_frame"]["median"].as_f64().unwrap() > 0.0);
        // One paired render-from-scratch run per cluster run.
        let paired = &r["paired_time_over_render"];
        assert_eq!(paired["n"], 1, "{r}");
        assert!(paired["median"].as_f64().is_some_and(|x| x > 0.0), "{r}");
        // CPU accounting from /proc (a number, not null, on Linux; a
        // 2-frame job may take less than one 10 ms tick).
        for key in ["worker_cores", "coordinator_cores", "cpu_over_render"] {
            assert!(r[key].as_f64().is_some_and(|x| x >= 0.0), "{key}: {r}");
        }
    }
    assert!(
        report["single_process_cold_cpu_ms"]
            .as_f64()
            .is_some_and(|x| x >= 0.0),
        "{report}"
    );
    assert!(report["psnr_db"].as_f64().unwrap() > 30.0);
}

/// `paravol convert` of the capsid scene at 32³ with cells of 8 into `store`.
fn convert_capsid32(store: &Path) {
    let out = Command::new(exe())
        .args([
            "convert", "--scene", "capsid", "--size", "32", "--cell", "8",
        ])
        .arg(store)
        .env("PARAVOL_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Workers whose data root lacks the job's store say why: the worker that
/// has it renders the job alone (the other is dropped and, after two
/// failures, blocklisted), and a job no worker can run fails with the
/// cause chain instead of hanging.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_without_the_dataset_is_reported_blocklisted_and_a_job_none_can_run_fails() {
    let mut cluster = Cluster::start("missing-dataset", 1);
    let store = cluster.dir.join("capsid32.pvs");
    convert_capsid32(&store);
    // A second worker with an empty data root of its own.
    let empty = cluster.dir.join("empty-root");
    std::fs::create_dir_all(&empty).unwrap();
    let log = std::fs::File::create(cluster.dir.join("worker-1.log")).unwrap();
    let lacking = Command::new(exe())
        .args([
            "worker",
            "--insecure",
            "--listen-grpc",
            "127.0.0.1:0",
            "--listen-quic",
            "127.0.0.1:0",
        ])
        .args([
            "--threads",
            "1",
            "--coordinator",
            &cluster.url,
            "--name",
            "w1",
        ])
        .arg("--data-root")
        .arg(&empty)
        .env("PARAVOL_LOG", "info")
        .env("PARAVOL_HEARTBEAT_MS", "200")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    cluster.workers.push(Some(lacking));
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 2).await;
    let text = spec("rayfront", "grpc", 3, 32)
        .replace("scene = \"capsid\"\nsize = 32", "store = \"capsid32.pvs\"");
    let (_, end) = run_job(&mut client, &text).await;
    assert_eq!(end.state, "finished", "{}", end.message);
    let log = cluster.log("coordinator-0.log");
    assert!(log.contains("a worker cannot run its epoch"), "{log}");
    assert!(log.contains("capsid32.pvs"), "{log}");
    // Only w1 is left: it is blocklisted for a new job after two failures,
    // and the job fails with the cause.
    let mut w0 = cluster.workers[0].take().unwrap();
    w0.kill().unwrap();
    let _ = w0.wait();
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let (job, end) = run_job(&mut client, &text).await;
    assert_eq!(end.state, "failed", "{}", end.message);
    assert!(end.message.contains("w1: "), "{}", end.message);
    assert!(end.message.contains("capsid32.pvs"), "{}", end.message);
    // `paravol jobs` shows it.
    let out = Command::new(exe())
        .args(["jobs", "--coordinator", &cluster.url])
        .env("PARAVOL_LOG", "warn")
        .output()
        .unwrap();
    let listing = String::from_utf8_lossy(&out.stdout);
    let row = listing
        .lines()
        .find(|l| l.trim_start().starts_with(&job.to_string()))
        .unwrap_or_default();
    assert!(
        row.contains("failed") && row.contains("capsid32.pvs"),
        "{listing}"
    );
}

/// A client that registers during a job and sends every tile of a frame
/// (all white) gets them refused; the frames are the single-process ones,
/// and a worker that registers mid-job is taken in at the next frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_tiles_from_a_registered_client_are_refused_and_a_late_worker_joins() {
    let mut cluster = Cluster::start("rogue", 1);
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 1).await;
    let frames = 24;
    let text = spec("activeray", "grpc", frames, 96);
    let job = submit_and_wait_for_frames(&mut client, &text, 1).await;
    let rogue = client
        .register(pb::RegisterRequest {
            name: "rogue".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let white = paravol_proto::encode_pixels(&vec![[1.0, 1.0, 1.0, 1.0]; 64]);
    let forged: Vec<pb::TileResult> = (0..128u32)
        .map(|i| pb::TileResult {
            job_id: job,
            epoch: 1,
            worker_id: rogue.worker_id,
            incarnation: rogue.incarnation,
            incarnation_hi: rogue.incarnation_hi,
            frame: frames - 1,
            tile: i % 144,
            stripes: false,
            pixels_zstd: white.clone(),
        })
        .collect();
    let reply = client
        .submit_tiles(tonic::codegen::tokio_stream::iter(forged))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((reply.accepted, reply.refused), (0, 128));
    // A real worker joins now.
    cluster
        .workers
        .push(Some(start_worker(&cluster.dir, &cluster.url, 1)));
    let end = wait_job(&mut client, job).await;
    assert_eq!(end.state, "finished", "{}", end.message);
    let want = expected_pngs(&text, &cluster.dir);
    let got = frames_of(&mut client, job, frames as usize).await;
    for (f, (a, b)) in got.iter().zip(&want).enumerate() {
        assert!(a == b, "frame {f} differs");
    }
    let log = cluster.log("coordinator-0.log");
    assert!(log.contains("a worker joined"), "{log}");
    assert!(
        cluster.log("worker-1.log").contains("job epoch assigned"),
        "the late worker got no work"
    );
}

/// i10: a home cell that fails to load (a store whose cell blocks were
/// corrupted after it was written, so their checksums no longer match) is
/// reported with its cause chain instead of ending the node thread quietly;
/// the worker is blocklisted after its failed epochs and the job fails
/// naming the worker, the store, the cell and what is wrong with it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn i10_a_failed_home_load_fails_the_job_with_the_cause_chain() {
    let cluster = Cluster::start("bad-block", 1);
    let store = cluster.dir.join("capsid32-bad.pvs");
    convert_capsid32(&store);
    // Flip a byte every 64 bytes of the cell data region (after the
    // header and name, before the index): every stored block is damaged,
    // the header and index are not, so the job is accepted and planned.
    let mut bytes = std::fs::read(&store).unwrap();
    let index_at = u64::from_le_bytes(bytes[56..64].try_into().unwrap()) as usize;
    let name_len = u32::from_le_bytes(bytes[72..76].try_into().unwrap()) as usize;
    for i in ((96 + name_len)..index_at).step_by(64) {
        bytes[i] ^= 0x5a;
    }
    std::fs::write(&store, &bytes).unwrap();
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 1).await;
    let text = spec("rayfront", "grpc", 3, 32).replace(
        "scene = \"capsid\"\nsize = 32",
        "store = \"capsid32-bad.pvs\"",
    );
    let (_, end) = run_job(&mut client, &text).await;
    assert_eq!(end.state, "failed", "{}", end.message);
    // zstd finds the damage before the block checksum is reached.
    for part in [
        "w0: a home cell could not be loaded",
        "capsid32-bad.pvs",
        "corrupt",
    ] {
        assert!(end.message.contains(part), "{part} in {}", end.message);
    }
    let log = cluster.log("worker-0.log");
    assert!(log.contains("the epoch failed on this worker"), "{log}");
}
