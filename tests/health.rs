//! Health and readiness of the daemons over real sockets: the gRPC health
//! service of a coordinator and of a worker (NOT_SERVING until the worker
//! is registered, SERVING after), `paravol health`'s exit statuses, and
//! systemd's readiness protocol through a real `NOTIFY_SOCKET` (a unix
//! datagram socket bound by the test).
#![allow(clippy::unwrap_used, clippy::print_stderr)]

mod support;

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use support::{exe, free_port, temp_dir};

fn health(addr: &str, extra: &[&str]) -> Output {
    Command::new(exe())
        .arg("health")
        .arg(addr)
        .args(extra)
        .env("PARAVOL_LOG", "warn")
        .output()
        .unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Kills and reaps on drop.
struct Guard(Vec<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `paravol health ADDR` until its status is `code` (at most 30 s).
fn wait_health(addr: &str, code: i32) -> Output {
    let started = Instant::now();
    loop {
        let o = health(addr, &["--timeout", "1"]);
        if o.status.code() == Some(code) {
            return o;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "{addr} never answered with status {code}; last: {:?} {} {}",
            o.status,
            stdout(&o),
            String::from_utf8_lossy(&o.stderr)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn coordinator(dir: &Path, port: u16, notify: Option<&Path>) -> Child {
    let mut cmd = Command::new(exe());
    cmd.args(["coordinator", "--insecure", "--lease-ms", "2000"])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .arg("--state-dir")
        .arg(dir.join("state"))
        .arg("--data-root")
        .arg(dir)
        .env("PARAVOL_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("coordinator.log")).unwrap());
    if let Some(sock) = notify {
        cmd.env("NOTIFY_SOCKET", sock);
    }
    cmd.spawn().unwrap()
}

fn worker(dir: &Path, coordinator: &str, grpc_port: u16, notify: Option<&Path>) -> Child {
    let mut cmd = Command::new(exe());
    cmd.args([
        "worker",
        "--insecure",
        "--listen-quic",
        "127.0.0.1:0",
        "--threads",
        "1",
    ])
    .args(["--listen-grpc", &format!("127.0.0.1:{grpc_port}")])
    .args(["--coordinator", coordinator, "--data-root"])
    .arg(dir)
    .env("PARAVOL_LOG", "info")
    .env("PARAVOL_HEARTBEAT_MS", "200")
    .stdout(Stdio::null())
    .stderr(std::fs::File::create(dir.join("worker.log")).unwrap());
    if let Some(sock) = notify {
        cmd.env("NOTIFY_SOCKET", sock);
    }
    cmd.spawn().unwrap()
}

/// The datagrams on `sock` within `within`, joined.
fn datagrams(sock: &UnixDatagram, within: Duration, until: &str) -> String {
    let started = Instant::now();
    let mut all = String::new();
    let mut buf = [0u8; 4096];
    while started.elapsed() < within && !all.contains(until) {
        sock.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        if let Ok(n) = sock.recv(&mut buf) {
            all.push_str(&String::from_utf8_lossy(&buf[..n]));
            all.push('\n');
        }
    }
    all
}

fn sigterm(child: &Child) {
    let ok = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill -TERM");
}

#[test]
fn a_coordinator_serves_health_and_tells_systemd_it_is_ready() {
    let dir = temp_dir("health-coordinator");
    let sock_path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    let port = free_port();
    let mut guard = Guard(vec![coordinator(&dir, port, Some(&sock_path))]);
    let said = datagrams(&sock, Duration::from_secs(20), "READY=1");
    assert!(
        said.contains("READY=1"),
        "no READY=1 on NOTIFY_SOCKET: {said:?}"
    );
    // Ready means it answers: the health service says SERVING at once.
    let addr = format!("127.0.0.1:{port}");
    let o = health(&addr, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stdout(&o));
    assert!(stdout(&o).contains("SERVING"), "{}", stdout(&o));
    let o = health(
        &format!("http://{addr}"),
        &["--service", "paravol.v1.Coordinator", "--json"],
    );
    assert_eq!(o.status.code(), Some(0));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["status"], "SERVING");
    // An unknown service is not SERVING (7), an address nobody listens on
    // is unreachable (4).
    let o = health(&addr, &["--service", "no.such.Service"]);
    assert_eq!(o.status.code(), Some(7), "{o:?}");
    let o = health(&format!("127.0.0.1:{}", free_port()), &["--json"]);
    assert_eq!(o.status.code(), Some(4), "{o:?}");
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["status"], "UNREACHABLE");
    // SIGTERM: STOPPING=1 before it exits.
    sigterm(&guard.0[0]);
    let said = datagrams(&sock, Duration::from_secs(20), "STOPPING=1");
    assert!(said.contains("STOPPING=1"), "no STOPPING=1: {said:?}");
    let status = guard.0[0].wait().unwrap();
    assert!(status.success(), "{status:?}");
    guard.0.clear();
}

#[test]
fn a_worker_is_not_serving_until_it_is_registered() {
    let dir = temp_dir("health-worker");
    let sock_path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    let coordinator_port = free_port();
    let grpc_port = free_port();
    let url = format!("http://127.0.0.1:{coordinator_port}");
    // The worker first: its cell service binds, but no coordinator answers.
    let mut guard = Guard(vec![worker(&dir, &url, grpc_port, Some(&sock_path))]);
    let waddr = format!("127.0.0.1:{grpc_port}");
    let o = wait_health(&waddr, 7);
    assert!(stdout(&o).is_empty(), "one line, on stderr: {o:?}");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(err.contains("NOT_SERVING"), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    let said = datagrams(&sock, Duration::from_millis(500), "READY=1");
    assert!(
        !said.contains("READY=1"),
        "READY=1 before registration: {said:?}"
    );
    // The coordinator comes up: the worker registers and turns SERVING,
    // and tells systemd.
    guard.0.push(coordinator(&dir, coordinator_port, None));
    let o = wait_health(&waddr, 0);
    assert!(stdout(&o).contains("SERVING"), "{}", stdout(&o));
    let o = health(&waddr, &["--service", "paravol.v1.Worker"]);
    assert_eq!(o.status.code(), Some(0), "{o:?}");
    let said = datagrams(&sock, Duration::from_secs(10), "READY=1");
    assert!(
        said.contains("READY=1"),
        "no READY=1 after registration: {said:?}"
    );
    // The coordinator goes away: the worker is NOT_SERVING again until it
    // can register again.
    let mut c = guard.0.pop().unwrap();
    c.kill().unwrap();
    c.wait().unwrap();
    wait_health(&waddr, 7);
    // Draining on SIGTERM: STOPPING=1.
    sigterm(&guard.0[0]);
    let said = datagrams(&sock, Duration::from_secs(20), "STOPPING=1");
    assert!(said.contains("STOPPING=1"), "no STOPPING=1: {said:?}");
}
