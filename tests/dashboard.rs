//! The coordinator's web dashboard and `/metrics` on a real loopback
//! cluster: a coordinator started with `--listen-http 127.0.0.1:0` and two
//! workers as separate processes; the job is submitted, watched and
//! cancelled over HTTP only, as the page and scripts do.
// Test harness: a failed step should fail the test.
#![allow(clippy::unwrap_used, clippy::print_stderr)]

mod support;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// A coordinator with a dashboard and workers; killed on drop.
struct Dashboard {
    processes: Vec<Child>,
    http: SocketAddr,
    /// Worker 0's own `/metrics` (PARAVOL_LISTEN_HTTP).
    worker_http: SocketAddr,
    dir: std::path::PathBuf,
}

impl Drop for Dashboard {
    fn drop(&mut self) {
        for p in &mut self.processes {
            let _ = p.kill();
            let _ = p.wait();
        }
    }
}

impl Dashboard {
    fn start(name: &str, workers: usize) -> Dashboard {
        let dir = support::temp_dir(name);
        let (coordinator, grpc, http) = start_coordinator(&dir);
        let mut processes = vec![coordinator];
        let worker_http: SocketAddr = format!("127.0.0.1:{}", support::free_port())
            .parse()
            .unwrap();
        for i in 0..workers {
            processes.push(start_worker(&dir, grpc, i, (i == 0).then_some(worker_http)));
        }
        Dashboard {
            processes,
            http,
            worker_http,
            dir,
        }
    }

    fn get(&self, path: &str) -> (u16, String) {
        request(self.http, "GET", path, "")
    }

    fn snapshot(&self) -> Value {
        let (status, body) = self.get("/api/snapshot");
        assert_eq!(status, 200, "{body}");
        serde_json::from_str(&body).unwrap()
    }

    /// Polls the snapshot until `done` holds (at most `limit`).
    fn wait_for(&self, what: &str, limit: Duration, done: impl Fn(&Value) -> bool) -> Value {
        let started = Instant::now();
        loop {
            let s = self.snapshot();
            if done(&s) {
                return s;
            }
            assert!(
                started.elapsed() < limit,
                "timed out waiting for {what}; last snapshot: {s}\ncoordinator log:\n{}",
                std::fs::read_to_string(self.dir.join("coordinator.log")).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// `paravol_frames_done_total` in a fresh scrape, which must parse.
    fn frames_done_metric(&self) -> f64 {
        let (status, text) = self.get("/metrics");
        assert_eq!(status, 200, "{text}");
        let samples = parse_metrics(&text);
        samples
            .iter()
            .find(|(name, _)| name == "paravol_frames_done_total")
            .map(|(_, v)| *v)
            .unwrap_or_else(|| panic!("no paravol_frames_done_total in\n{text}"))
    }
}

/// Starts `paravol coordinator --listen-http 127.0.0.1:0 --print-addr`;
/// returns it and the two addresses it printed, in order.
fn start_coordinator(dir: &Path) -> (Child, SocketAddr, SocketAddr) {
    let log = std::fs::File::create(dir.join("coordinator.log")).unwrap();
    let mut child = Command::new(support::exe())
        .args([
            "coordinator",
            "--insecure",
            "--print-addr",
            "--lease-ms",
            "2000",
        ])
        .args(["--listen", "127.0.0.1:0", "--listen-http", "127.0.0.1:0"])
        .arg("--state-dir")
        .arg(dir.join("state"))
        .arg("--data-root")
        .arg(dir)
        .env("PARAVOL_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = |prefix: &str, suffix: &str| {
        let mut l = String::new();
        out.read_line(&mut l).unwrap();
        l.trim()
            .strip_prefix(prefix)
            .and_then(|a| a.strip_suffix(suffix))
            .unwrap_or_else(|| panic!("coordinator printed {l:?}, not {prefix}ADDR{suffix}"))
            .parse::<SocketAddr>()
            .unwrap()
    };
    let grpc = line("listening on ", "");
    let http = line("dashboard on http://", "/");
    (child, grpc, http)
}

/// Starts worker `i` with one thread; with `http`, it serves its own
/// metrics there (set through the environment, as a service would).
fn start_worker(dir: &Path, grpc: SocketAddr, i: usize, http: Option<SocketAddr>) -> Child {
    let log = std::fs::File::create(dir.join(format!("worker-{i}.log"))).unwrap();
    let mut cmd = Command::new(support::exe());
    cmd.args(["worker", "--insecure", "--listen-grpc", "127.0.0.1:0"])
        .args(["--listen-quic", "127.0.0.1:0", "--threads", "1"])
        .args(["--coordinator", &format!("http://{grpc}")])
        .args(["--name", &format!("w{i}")])
        .arg("--data-root")
        .arg(dir)
        .env("PARAVOL_LOG", "info")
        .env("PARAVOL_HEARTBEAT_MS", "200")
        .stdout(Stdio::null())
        .stderr(log);
    if let Some(http) = http {
        cmd.env("PARAVOL_LISTEN_HTTP", http.to_string());
    }
    cmd.spawn().unwrap()
}

fn sum_of(metrics: &str, name: &str) -> f64 {
    parse_metrics(metrics)
        .iter()
        .filter(|(n, _)| n == name)
        .map(|(_, v)| v)
        .sum()
}

/// One HTTP/1.1 request with `Connection: close`; returns the status and
/// the body as text.
fn request(addr: SocketAddr, method: &str, path: &str, body: &str) -> (u16, String) {
    let (status, bytes) = request_bytes(addr, method, path, body);
    (status, String::from_utf8(bytes).unwrap())
}

/// One HTTP/1.1 request with `Connection: close`; returns the status and
/// the body.
fn request_bytes(addr: SocketAddr, method: &str, path: &str, body: &str) -> (u16, Vec<u8>) {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    write!(
        stream,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
         Content-Type: application/toml\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut raw = Vec::new();
    stream.read_to_end(&mut raw).unwrap();
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let head = String::from_utf8(raw[..split].to_vec()).unwrap();
    let rest = &raw[split + 4..];
    let status = head.split(' ').nth(1).and_then(|s| s.parse().ok()).unwrap();
    let chunked = head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked");
    let body = if chunked {
        dechunk(rest)
    } else {
        rest.to_vec()
    };
    (status, body)
}

fn dechunk(mut rest: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = rest.windows(2).position(|w| w == b"\r\n") {
        let size = std::str::from_utf8(&rest[..eol]).unwrap();
        let n = usize::from_str_radix(size.trim(), 16).unwrap();
        if n == 0 {
            break;
        }
        let tail = &rest[eol + 2..];
        out.extend_from_slice(&tail[..n]);
        rest = &tail[n + 2..];
    }
    out
}

/// The samples of an OpenMetrics text exposition; panics on a line that is
/// neither a comment nor `name[{labels}] value`, or without `# EOF` last.
fn parse_metrics(text: &str) -> Vec<(String, f64)> {
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.last(), Some(&"# EOF"), "no `# EOF` at the end");
    let mut samples = Vec::new();
    for line in lines.iter().filter(|l| !l.starts_with('#')) {
        let (series, value) = line
            .rsplit_once(' ')
            .unwrap_or_else(|| panic!("not a sample: {line}"));
        let name = series.split('{').next().unwrap();
        assert!(
            name.starts_with("paravol_")
                && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_'),
            "bad metric name in {line}"
        );
        if let Some(labels) = series.strip_prefix(name) {
            assert!(
                labels.is_empty() || (labels.starts_with('{') && labels.ends_with('}')),
                "bad labels in {line}"
            );
        }
        let value: f64 = value
            .parse()
            .unwrap_or_else(|_| panic!("bad value in {line}"));
        samples.push((name.to_string(), value));
    }
    samples
}

/// Frames of the job to cancel: far more than render before the cancel.
const FRAMES: u32 = 3000;

fn job_spec(frames: u32, width: u32) -> String {
    job_spec_with("activeray", frames, width)
}

fn job_spec_with(algorithm: &str, frames: u32, width: u32) -> String {
    format!(
        r#"name = "dashboard test"
[dataset]
scene = "capsid"
size = 64
[image]
width = {width}
height = 64
[path]
kind = "orbit"
axis = "y"
step_deg = 3.0
frames = {frames}
[execution]
algorithm = "{algorithm}"
tile_size = 8
cell_size = 8
cache_per_worker = "2MiB"
frames_per_phase = 4
"#
    )
}

fn job(snapshot: &Value, id: u64) -> Option<&Value> {
    snapshot["jobs"]
        .as_array()?
        .iter()
        .find(|j| j["id"].as_u64() == Some(id))
}

fn frames_done(snapshot: &Value, id: u64) -> u64 {
    job(snapshot, id).map_or(0, |j| j["frames_done"].as_u64().unwrap())
}

/// Submit, watch, scrape and cancel one long ActiveRay job on two workers,
/// all over HTTP.
#[test]
fn the_dashboard_shows_a_real_job_its_traffic_and_metrics_and_cancels_it() {
    let d = Dashboard::start("dashboard", 2);
    assert_eq!(d.get("/healthz"), (200, "ok\n".to_string()));
    d.wait_for("two idle workers", Duration::from_secs(30), |s| {
        let w = s["workers"].as_array().unwrap();
        w.len() == 2 && w.iter().all(|w| w["state"] == "idle")
    });

    // A refused job names its field, like `paravol submit`.
    let (status, body) = request(d.http, "POST", "/api/jobs", &job_spec(4, 0));
    assert_eq!(status, 422, "{body}");
    let refused: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(refused["field"], "image.width", "{body}");

    let (status, body) = request(d.http, "POST", "/api/jobs", &job_spec(FRAMES, 64));
    assert_eq!(status, 201, "{body}");
    let id = serde_json::from_str::<Value>(&body).unwrap()["job_id"]
        .as_u64()
        .unwrap();

    let s = d.wait_for("the first frame", Duration::from_secs(60), |s| {
        frames_done(s, id) >= 1
    });
    assert_eq!(job(&s, id).unwrap()["state"], "running");
    assert!(
        s["workers"]
            .as_array()
            .unwrap()
            .iter()
            .all(|w| w["state"] == "busy"),
        "{s}"
    );
    let phases = s["phases"].as_array().unwrap();
    assert!(
        phases
            .iter()
            .any(|p| p["job"].as_u64() == Some(id) && p["algorithm"] == "activeray"),
        "{s}"
    );
    let first_scrape = d.frames_done_metric();
    assert!(first_scrape >= 1.0, "{first_scrape}");

    let s = d.wait_for(
        "cells flowing between the workers",
        Duration::from_secs(60),
        |s| {
            s["traffic"]["cells"]
                .as_array()
                .unwrap()
                .iter()
                .any(|c| c["from"] != c["to"] && c["bytes"].as_u64().unwrap() > 0)
        },
    );
    assert_eq!(s["traffic"]["workers"].as_array().unwrap().len(), 2);
    let done = frames_done(&s, id);
    d.wait_for("more frames", Duration::from_secs(60), |s| {
        frames_done(s, id) >= done + 2
    });
    let second_scrape = d.frames_done_metric();
    assert!(
        second_scrape >= first_scrape + 2.0,
        "paravol_frames_done_total went from {first_scrape} to {second_scrape}"
    );
    let (_, metrics) = d.get("/metrics");
    for rising in [
        "paravol_tiles_done_total",
        "paravol_lease_renewals_total",
        "paravol_epochs_total",
        "paravol_peer_sent_bytes_total",
        "paravol_peer_cells_sent_total",
        "paravol_peer_received_bytes_total",
        "paravol_peer_cells_received_total",
    ] {
        let total = sum_of(&metrics, rising);
        assert!(total > 0.0, "{rising} is {total}\n{metrics}");
    }
    // Failures are series before the first one (at 0 in this healthy job).
    assert!(
        metrics.contains("paravol_failures_total{kind=\"worker_lost\"} 0"),
        "{metrics}"
    );
    // The worker's own metrics, from the counters its heartbeats carry
    // (polled: its next heartbeat may not have come yet).
    let started = Instant::now();
    loop {
        let (status, own) = request(d.worker_http, "GET", "/metrics", "");
        assert_eq!(status, 200, "{own}");
        let renewals = sum_of(&own, "paravol_lease_renewals_total");
        let lookups =
            sum_of(&own, "paravol_cache_hits_total") + sum_of(&own, "paravol_cache_misses_total");
        if renewals > 0.0 && lookups > 0.0 {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "worker metrics never rose\n{own}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (status, png) = request_bytes(d.http, "GET", &format!("/api/jobs/{id}/frames/0.png"), "");
    assert_eq!(status, 200);
    assert!(png.starts_with(b"\x89PNG"), "not a PNG");

    // Cancel from the dashboard: the job stops and the workers go idle.
    let (status, body) = request(d.http, "POST", &format!("/api/jobs/{id}/cancel"), "");
    assert_eq!(status, 200, "{body}");
    assert_eq!(
        serde_json::from_str::<Value>(&body).unwrap()["state"],
        "cancelled"
    );
    d.wait_for(
        "idle workers after the cancel",
        Duration::from_secs(30),
        |s| {
            s["workers"]
                .as_array()
                .unwrap()
                .iter()
                .all(|w| w["state"] == "idle")
        },
    );
    // A frame already being written may still land; then nothing more.
    std::thread::sleep(Duration::from_millis(500));
    let settled = frames_done(&d.snapshot(), id);
    std::thread::sleep(Duration::from_millis(1500));
    let s = d.snapshot();
    assert_eq!(job(&s, id).unwrap()["state"], "cancelled");
    assert_eq!(frames_done(&s, id), settled, "frames kept coming");
    assert!(
        settled < u64::from(FRAMES),
        "the job ran to its end before the cancel"
    );
}

/// The per-peer samples of `family` in a scrape: (from, to) -> value.
fn per_pair(metrics: &str, family: &str) -> std::collections::BTreeMap<(String, String), f64> {
    let label = |labels: &str, key: &str| {
        labels
            .split(',')
            .find_map(|kv| kv.strip_prefix(&format!("{key}=\"")))
            .and_then(|v| v.strip_suffix('"'))
            .unwrap_or_else(|| panic!("no {key} label in {labels}"))
            .to_string()
    };
    metrics
        .lines()
        .filter_map(|l| l.strip_prefix(family)?.strip_prefix('{'))
        .map(|l| {
            let (labels, value) = l.rsplit_once("} ").unwrap();
            (
                (label(labels, "from"), label(labels, "to")),
                value.parse().unwrap(),
            )
        })
        .collect()
}

/// Every cell and byte one worker reports sending to a peer, that peer
/// reports receiving from it, summed over a whole job: the coordinator's
/// `/metrics` after a CellFlow job (the algorithm whose traffic is all
/// worker to worker) and an ActiveRay job on three workers. The reports
/// are the workers' last heartbeats, so the scrape is read once it stops
/// changing.
#[test]
fn per_peer_traffic_balances_sent_against_received() {
    let d = Dashboard::start("balance", 3);
    d.wait_for("three idle workers", Duration::from_secs(30), |s| {
        let w = s["workers"].as_array().unwrap();
        w.len() == 3 && w.iter().all(|w| w["state"] == "idle")
    });
    for algorithm in ["cellflow", "activeray"] {
        let (status, body) = request(
            d.http,
            "POST",
            "/api/jobs",
            &job_spec_with(algorithm, 24, 64),
        );
        assert_eq!(status, 201, "{body}");
        let id = serde_json::from_str::<Value>(&body).unwrap()["job_id"]
            .as_u64()
            .unwrap();
        d.wait_for("the job to finish", Duration::from_secs(120), |s| {
            job(s, id).is_some_and(|j| j["state"] == "finished")
        });
        // The last heartbeats (every 200 ms) carry the final counts.
        let started = Instant::now();
        let mut last = String::new();
        let metrics = loop {
            std::thread::sleep(Duration::from_millis(600));
            let (status, now) = d.get("/metrics");
            assert_eq!(status, 200, "{now}");
            let peers = |m: &str| {
                m.lines()
                    .filter(|l| l.starts_with("paravol_peer_"))
                    .map(str::to_string)
                    .collect::<Vec<_>>()
            };
            if peers(&now) == peers(&last) {
                break now;
            }
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "the peer counters never settled"
            );
            last = now;
        };
        for (sent, received) in [
            (
                "paravol_peer_cells_sent_total",
                "paravol_peer_cells_received_total",
            ),
            (
                "paravol_peer_sent_bytes_total",
                "paravol_peer_received_bytes_total",
            ),
        ] {
            let (sent, received) = (per_pair(&metrics, sent), per_pair(&metrics, received));
            assert!(
                sent.values().sum::<f64>() > 0.0,
                "{algorithm}: no traffic\n{metrics}"
            );
            assert_eq!(
                sent, received,
                "{algorithm}: per-peer sent and received differ\n{metrics}"
            );
        }
    }
}

/// `paravol demo --hold`: the demo prints its dashboard's URL, runs its
/// job, says it holds, and the dashboard keeps serving the finished job
/// until Ctrl-C, which ends the demo with status 0 and stops the cluster.
#[test]
fn demo_hold_keeps_the_dashboard_serving_until_ctrl_c() {
    let dir = support::temp_dir("demo-hold");
    let mut demo = Command::new(support::exe())
        .args(["demo", "--workers", "2", "--frames", "3", "--size", "32"])
        .args(["--compare-frames", "0", "--hold", "--out"])
        .arg(dir.join("out"))
        .env("PARAVOL_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.join("demo.err")).unwrap())
        .spawn()
        .unwrap();
    // Read stdout on a thread so a demo that never holds fails the test
    // instead of hanging it.
    let (tx, rx) = std::sync::mpsc::channel();
    let stdout = demo.stdout.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut seen = Vec::new();
    let mut url = None;
    while !seen.iter().any(|l: &String| l.starts_with("holding: ")) {
        let line = rx
            .recv_timeout(Duration::from_secs(240))
            .unwrap_or_else(|_| {
                let _ = demo.kill();
                panic!(
                    "the demo never said it holds; stdout so far:\n{}\nstderr:\n{}",
                    seen.join("\n"),
                    std::fs::read_to_string(dir.join("demo.err")).unwrap_or_default()
                )
            });
        if let Some(rest) = line.strip_prefix("dashboard: ") {
            url = rest.split_whitespace().next().map(str::to_string);
        }
        seen.push(line);
    }
    let url = url.unwrap_or_else(|| panic!("no dashboard line in\n{}", seen.join("\n")));
    let http: SocketAddr = url
        .strip_prefix("http://")
        .and_then(|a| a.trim_end_matches('/').parse().ok())
        .unwrap_or_else(|| panic!("not an http:// address: {url}"));
    assert!(
        seen.last().unwrap().contains(&url),
        "the hold line names the dashboard: {seen:?}"
    );

    // Still serving after the job, and again a moment later.
    for _ in 0..2 {
        let (status, page) = request(http, "GET", "/", "");
        assert_eq!(status, 200);
        assert!(page.contains("<html"), "{page}");
        let (status, body) = request(http, "GET", "/api/snapshot", "");
        assert_eq!(status, 200, "{body}");
        let s: Value = serde_json::from_str(&body).unwrap();
        let jobs = s["jobs"].as_array().unwrap();
        assert!(
            jobs.iter()
                .any(|j| j["state"] == "finished" && j["frames_done"] == 3),
            "the finished demo job is on the dashboard: {s}"
        );
        std::thread::sleep(Duration::from_millis(700));
    }

    // Ctrl-C ends the hold: status 0, and the dashboard is gone.
    support::signal(&demo, "INT");
    let started = Instant::now();
    let status = loop {
        if let Some(s) = demo.try_wait().unwrap() {
            break s;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the demo did not end after Ctrl-C"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(
        status.success(),
        "{status}; stderr:\n{}",
        std::fs::read_to_string(dir.join("demo.err")).unwrap_or_default()
    );
    assert!(
        TcpStream::connect_timeout(&http, Duration::from_secs(2)).is_err(),
        "the dashboard still answers after the demo ended"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
