//! `paravol bench cow`, the emulated cluster of workstations: it refuses
//! clearly without root; a small matrix gives rows with every field, frame 0
//! byte-identical to the single-process render; and a run interrupted with
//! SIGINT in the middle of a job leaves no namespace, veth, cgroup or
//! process behind.
//!
//! The testbed needs root, iproute2 and the cgroup v1 cpu controller; a test
//! that cannot have them prints why and returns.
#![allow(clippy::unwrap_used, clippy::print_stderr)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_paravol")
}

fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix("Uid:"))
        .and_then(|l| l.split_whitespace().nth(1).map(|u| u == "0"))
        .unwrap_or(false)
}

/// Why the testbed cannot run here, if it cannot.
fn cannot_run() -> Option<String> {
    if !is_root() {
        return Some("not root".into());
    }
    if Command::new("ip").arg("-V").output().is_err() {
        return Some("no `ip` (iproute2)".into());
    }
    if !Path::new("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").exists() {
        return Some("no cgroup v1 cpu controller at /sys/fs/cgroup/cpu".into());
    }
    None
}

/// What of run `pid`'s testbed still exists.
fn leftovers(pid: u32) -> Vec<String> {
    let tag = format!("paravol-cow-{pid}");
    let mut left = Vec::new();
    let ns = Command::new("ip").args(["netns", "list"]).output().unwrap();
    for l in String::from_utf8_lossy(&ns.stdout).lines() {
        if l.starts_with(&format!("{tag}-")) {
            left.push(format!("namespace {l}"));
        }
    }
    if Path::new(&format!("/sys/class/net/pvc{pid}")).exists() {
        left.push(format!("veth pvc{pid}"));
    }
    if Path::new(&format!("/sys/fs/cgroup/cpu/{tag}")).exists() {
        left.push(format!("cgroup {tag}"));
    }
    // Daemons: their state directories are under the run's directory,
    // named after the tag.
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.parse::<u32>().is_err() || name == pid.to_string() {
            continue;
        }
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline"))
            && String::from_utf8_lossy(&cmd).contains(&tag)
        {
            left.push(format!(
                "process {name}: {}",
                String::from_utf8_lossy(&cmd).replace('\0', " ")
            ));
        }
    }
    left
}

#[test]
fn cow_without_root_says_it_needs_root() {
    let out = if is_root() {
        // Drop to nobody for this one run.
        match Command::new("setpriv")
            .args(["--reuid=65534", "--regid=65534", "--clear-groups", exe()])
            .args(["bench", "cow", "--workstations", "1"])
            .output()
        {
            Ok(o) => o,
            Err(e) => {
                eprintln!("skipped: root, and no setpriv to drop privileges ({e})");
                return;
            }
        }
    } else {
        Command::new(exe())
            .args(["bench", "cow", "--workstations", "1"])
            .output()
            .unwrap()
    };
    let err = String::from_utf8_lossy(&out.stderr);
    if is_root() && err.contains("Permission denied") && !err.contains("root") {
        eprintln!("skipped: nobody cannot execute the test binary here: {err}");
        return;
    }
    assert!(!out.status.success());
    assert!(err.contains("must run as root"), "{err}");
}

#[test]
fn cow_small_matrix_rows_are_complete_and_frames_identical() {
    if let Some(why) = cannot_run() {
        eprintln!("skipped: {why}");
        return;
    }
    let child = Command::new(exe())
        .args([
            "bench",
            "cow",
            "--json",
            "--workstations",
            "1,2",
            "--links",
            "100",
        ])
        .args([
            "--algorithms",
            "rayfront",
            "--scenes",
            "capsid",
            "--size",
            "48",
        ])
        .args(["--frames", "3", "--runs", "1"])
        .env("PARAVOL_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("cow: testbed up: 2 workstations"),
        "progress on stderr: {err}"
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{v}");
    for r in rows {
        for f in [
            "workstations",
            "link_mbit",
            "algorithm",
            "scene",
            "ms_per_frame",
            "efficiency",
            "blocked_share",
            "sim_efficiency",
        ] {
            assert!(!r[f].is_null(), "{f} missing in {r}");
        }
        assert_eq!(r["identical"], true, "{r}");
        assert!(r["ms_per_frame"].as_f64().unwrap() > 0.0);
        assert_eq!(r["link_mbit"], 100);
    }
    let one = rows.iter().find(|r| r["workstations"] == 1).unwrap();
    assert!((one["efficiency"].as_f64().unwrap() - 1.0).abs() < 1e-9);
    assert!((one["sim_efficiency"].as_f64().unwrap() - 1.0).abs() < 1e-9);
    let two = rows.iter().find(|r| r["workstations"] == 2).unwrap();
    assert!(two["link_kib_per_frame"].as_f64().unwrap() > 0.0, "{two}");
    assert_eq!(leftovers(pid), Vec::<String>::new());
}

#[test]
fn cow_interrupted_mid_job_leaves_nothing_behind() {
    if let Some(why) = cannot_run() {
        eprintln!("skipped: {why}");
        return;
    }
    let mut child = Command::new(exe())
        .args(["bench", "cow", "--workstations", "3", "--links", "10"])
        .args([
            "--algorithms",
            "activeray",
            "--scenes",
            "capsid",
            "--size",
            "128",
        ])
        .args(["--frames", "900", "--runs", "1"])
        .env("PARAVOL_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut seen = String::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let mut line = String::new();
        if stderr.read_line(&mut line).unwrap() == 0 || Instant::now() > deadline {
            panic!("the bench ended before its testbed came up: {seen}");
        }
        seen.push_str(&line);
        if line.contains("cow: testbed up") {
            break;
        }
    }
    // Up: namespaces, veth, cgroups and daemons exist now.
    let up = leftovers(pid);
    assert!(up.iter().any(|l| l.starts_with("namespace")), "{up:?}");
    assert!(up.iter().any(|l| l.starts_with("process")), "{up:?}");
    // Let the workers register and the job start, then interrupt.
    std::thread::sleep(Duration::from_secs(4));
    let status = Command::new("kill")
        .args(["-INT", &pid.to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let mut rest = String::new();
    let _ = std::io::Read::read_to_string(&mut stderr, &mut rest);
    let status = child.wait().unwrap();
    seen.push_str(&rest);
    assert!(!status.success(), "an interrupted run fails: {seen}");
    assert!(seen.contains("interrupted"), "{seen}");
    assert!(seen.contains("cow: testbed of 3 removed"), "{seen}");
    assert_eq!(leftovers(pid), Vec::<String>::new(), "{seen}");
}
