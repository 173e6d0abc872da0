//! The exit statuses scripts rely on (docs/cli.md), with real processes:
//! an unreachable coordinator (4), a job refused locally or by the
//! coordinator (3), a failed job (5), a cancelled job (6); and what the
//! client prints on the way (one line with a hint, progress lines when
//! stderr is not a terminal, `--json`).
#![allow(clippy::unwrap_used, clippy::print_stderr)]

mod support;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use support::{exe, free_port, start_coordinator, temp_dir};

fn run(args: &[&str], cwd: &Path) -> Output {
    Command::new(exe())
        .args(args)
        .current_dir(cwd)
        .env("PARAVOL_LOG", "warn")
        .env_remove("PARAVOL_COORDINATOR")
        .output()
        .unwrap()
}

fn err(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn out(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

struct Guard(Vec<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

const SCENE_JOB: &str = r#"
[dataset]
scene = "simple"
size = 16

[image]
width = 16
height = 16

[path]
kind = "orbit"
axis = "y"
start_deg = 0.0
step_deg = 5.0
frames = 2
distance = 2.5
elevation_deg = 20.0
"#;

#[test]
fn an_unreachable_coordinator_is_status_4_in_one_line_with_a_hint() {
    let dir = temp_dir("exit-unreachable");
    std::fs::write(dir.join("job.toml"), SCENE_JOB).unwrap();
    // No scheme: `host:port` is accepted as http://host:port.
    let addr = format!("127.0.0.1:{}", free_port());
    for args in [
        vec!["submit", "job.toml", "--coordinator", &addr],
        vec!["jobs", "--coordinator", &addr],
        vec!["workers", "--coordinator", &addr],
    ] {
        let o = run(&args, &dir);
        assert_eq!(o.status.code(), Some(4), "{args:?}: {}", err(&o));
        let e = err(&o);
        assert_eq!(e.lines().count(), 1, "{args:?}: one line: {e}");
        assert!(e.contains(&format!("http://{addr}")), "{e}");
        assert!(e.contains("PARAVOL_COORDINATOR"), "a hint: {e}");
    }
}

#[test]
fn a_job_refused_locally_or_by_the_coordinator_is_status_3() {
    let dir = temp_dir("exit-refused");
    // Invalid locally: refused before any connection (the address would
    // be status 4).
    std::fs::write(
        dir.join("bad.toml"),
        SCENE_JOB.replace("width = 16", "width = 0"),
    )
    .unwrap();
    let addr = format!("127.0.0.1:{}", free_port());
    let o = run(&["submit", "bad.toml", "--coordinator", &addr], &dir);
    assert_eq!(o.status.code(), Some(3), "{}", err(&o));
    assert!(err(&o).contains("width"), "names the field: {}", err(&o));
    // Valid here, refused there: a store the coordinator's data root
    // does not have.
    let (c, url) = start_coordinator(&dir, free_port(), "refused");
    let _guard = Guard(vec![c]);
    std::fs::write(
        dir.join("store.toml"),
        SCENE_JOB.replace("scene = \"simple\"\nsize = 16", "store = \"missing.pvs\""),
    )
    .unwrap();
    let o = run(&["submit", "store.toml", "--coordinator", &url], &dir);
    assert_eq!(o.status.code(), Some(3), "{}", err(&o));
    assert!(err(&o).contains("refused"), "{}", err(&o));
}

#[test]
fn a_cancelled_job_is_status_6_and_submit_shows_progress_without_a_terminal() {
    let dir = temp_dir("exit-cancelled");
    std::fs::write(dir.join("job.toml"), SCENE_JOB).unwrap();
    // A coordinator without workers: the job stays queued.
    let (c, url) = start_coordinator(&dir, free_port(), "cancel");
    // Killed when the test ends, however it ends.
    let _guard = Guard(vec![c]);
    let addr = url.trim_start_matches("http://").to_string();
    let mut submit = Command::new(exe())
        .args(["submit", "job.toml", "--coordinator", &addr])
        .current_dir(&dir)
        .env("PARAVOL_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(submit.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    let id: u64 = first
        .strip_prefix("submitted job ")
        .and_then(|r| r.split(':').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{first}"));
    // Let the watch start, then cancel from another process.
    std::thread::sleep(Duration::from_millis(500));
    let o = run(&["cancel", &id.to_string(), "--coordinator", &addr], &dir);
    assert!(o.status.success(), "{}", err(&o));
    let started = Instant::now();
    let status = loop {
        if let Some(s) = submit.try_wait().unwrap() {
            break s;
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "submit did not end"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut submit.stderr.take().unwrap(), &mut stderr).unwrap();
    assert_eq!(status.code(), Some(6), "{stderr}");
    // stderr is a pipe: progress lines instead of a bar, the queued state
    // included.
    assert!(stderr.contains(&format!("job {id}: queued")), "{stderr}");
    assert!(stderr.contains("cancelled"), "{stderr}");
    // Watching the cancelled job says the same, as JSON too.
    let o = run(
        &["watch", &id.to_string(), "--coordinator", &addr, "--json"],
        &dir,
    );
    assert_eq!(o.status.code(), Some(6), "{}", err(&o));
    let v: serde_json::Value = serde_json::from_str(out(&o).trim()).unwrap();
    assert_eq!(v["state"], "cancelled");
    assert_eq!(v["id"], id);
    // The default download directory is per job.
    assert!(dir.join(format!("out/job-{id}")).is_dir());
}

#[test]
fn a_failed_job_is_status_5() {
    let dir = temp_dir("exit-failed");
    // A job on a store, queued (no workers), whose store is gone when the
    // coordinator restarts: resuming it fails the job.
    let o = run(
        &[
            "convert", "--scene", "simple", "--size", "16", "--cell", "8", "x.pvs",
        ],
        &dir,
    );
    assert!(o.status.success(), "{}", err(&o));
    std::fs::write(
        dir.join("job.toml"),
        SCENE_JOB.replace("scene = \"simple\"\nsize = 16", "store = \"x.pvs\""),
    )
    .unwrap();
    let port = free_port();
    let (c, url) = start_coordinator(&dir, port, "before");
    let mut guard = Guard(vec![c]);
    let o = run(
        &[
            "submit",
            "job.toml",
            "--coordinator",
            &url,
            "--detach",
            "--json",
        ],
        &dir,
    );
    assert!(o.status.success(), "{}", err(&o));
    let v: serde_json::Value = serde_json::from_str(out(&o).trim()).unwrap();
    let id = v["id"].as_u64().unwrap();
    let mut c = guard.0.pop().unwrap();
    c.kill().unwrap();
    c.wait().unwrap();
    std::fs::remove_file(dir.join("x.pvs")).unwrap();
    let (c, url) = start_coordinator(&dir, port, "after");
    guard.0.push(c);
    let o = run(&["watch", &id.to_string(), "--coordinator", &url], &dir);
    assert_eq!(o.status.code(), Some(5), "{}", err(&o));
    assert!(err(&o).contains(&format!("job {id} failed")), "{}", err(&o));
}
