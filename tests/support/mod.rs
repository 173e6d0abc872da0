//! Shared helpers of the integration tests: run the `paravol` binary, and
//! start a loopback cluster (a coordinator and workers as real processes on
//! 127.0.0.1, real sockets, a real SQLite job store), submit jobs to it and
//! fetch their frames.
//!
//! Invariants:
//! - every process started here is killed and reaped when its [`Cluster`]
//!   drops, also when a test fails;
//! - each cluster works in its own fresh directory (its state and its data
//!   root), named after the test and the process id;
//! - waits are bounded: a cluster that never comes up fails the test with a
//!   message instead of hanging it.
// Test harness: a failed step should fail the test.
#![allow(clippy::unwrap_used, clippy::print_stderr, dead_code)]

pub mod tls;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use paravol_proto::pb;
use paravol_proto::pb::coordinator_client::CoordinatorClient;
use tonic::transport::Channel;

/// The `paravol` binary under test.
pub fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_paravol")
}

/// Runs `paravol ARGS` to completion.
pub fn paravol(args: &[&str]) -> Output {
    Command::new(exe())
        .args(args)
        .env("PARAVOL_LOG", "warn")
        .output()
        .expect("paravol runs")
}

/// A fresh, empty directory for `name` under the system's temp dir.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("paravol-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Sends `signal` (e.g. "INT", "TERM") to `child`, as Ctrl-C or a
/// service manager would.
pub fn signal(child: &Child, signal: &str) {
    let pid = child.id().to_string();
    let sent = Command::new("kill")
        .args([&format!("-{signal}"), &pid])
        .status()
        .unwrap();
    assert!(sent.success(), "kill -{signal} {pid}");
}

/// A port that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A coordinator and workers on loopback; killed on drop.
#[derive(Debug)]
pub struct Cluster {
    /// The coordinator process.
    pub coordinator: Option<Child>,
    /// The worker processes (`None` once a test took one away).
    pub workers: Vec<Option<Child>>,
    /// The coordinator's gRPC URL.
    pub url: String,
    /// The coordinator's port.
    pub port: u16,
    /// State directory and data root of every process.
    pub dir: PathBuf,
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

/// Starts a coordinator on `port` with its state and data root in `dir`;
/// returns it and its URL once it printed its address.
pub fn start_coordinator(dir: &Path, port: u16, tag: &str) -> (Child, String) {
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

/// Starts worker `i` with one thread, its data root `dir`, joining `url`.
pub fn start_worker(dir: &Path, url: &str, i: usize) -> Child {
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
    /// A coordinator and `workers` workers in a fresh directory for `name`.
    pub fn start(name: &str, workers: usize) -> Cluster {
        let dir = temp_dir(&format!("cluster-{name}"));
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

    /// A client, once the coordinator answers (at most 20 s).
    pub async fn client(&self) -> CoordinatorClient<Channel> {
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

    /// Returns once `n` workers are ready (at most 30 s).
    pub async fn wait_workers(&self, client: &mut CoordinatorClient<Channel>, n: usize) {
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

    /// A process's log in the cluster's directory.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(name)).unwrap_or_default()
    }
}

/// Submits a job and waits for its end; returns its id and last event.
pub async fn run_job(
    client: &mut CoordinatorClient<Channel>,
    spec_text: &str,
) -> (u64, pb::JobEvent) {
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

/// Follows a job until it finishes, fails or is cancelled (at most 120 s
/// between events).
pub async fn wait_job(client: &mut CoordinatorClient<Channel>, job: u64) -> pb::JobEvent {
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

/// The first `n` frames of a job, as the PNG bytes the coordinator wrote.
pub async fn frames_of(
    client: &mut CoordinatorClient<Channel>,
    job: u64,
    n: usize,
) -> Vec<Vec<u8>> {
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

/// The PNG frames `frame_0000.png`, … in `dir`, in order.
pub fn pngs_in(dir: &Path) -> Vec<Vec<u8>> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("frame_"))
        })
        .collect();
    names.sort();
    names.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

/// The single-process frames of a job (TOML text) resolved against `dir`,
/// as PNG bytes: what every cluster run must reproduce byte for byte.
pub fn expected_pngs(text: &str, dir: &Path) -> Vec<Vec<u8>> {
    let resolved = paravol_common::job::JobSpec::from_toml(text)
        .unwrap()
        .resolve(&paravol_daemon::DataRoot::new(dir))
        .unwrap();
    let source = resolved.open_source().unwrap();
    let r = paravol_common::render::FrameRenderer::new(
        std::sync::Arc::clone(&source),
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
            let (image, _) = r.render(c, resolved.width, resolved.height).unwrap();
            image.to_png().unwrap()
        })
        .collect()
}
