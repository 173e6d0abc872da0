//! The CLI as a service (issue 13): the daemons' log formats and colour,
//! with real processes: `PARAVOL_LOG_FORMAT=json` gives one JSON object per
//! log line; `--color always` gives ANSI escapes, `--color never` and
//! `NO_COLOR=1` (on a terminal, through `script`'s pseudo-terminal) none.
#![allow(clippy::unwrap_used)]

mod support;

use std::io::{BufRead, BufReader, Read};
use std::process::{Command, Stdio};
use std::time::Duration;

use support::{exe, temp_dir};

/// Starts an insecure coordinator on loopback with `global` flags before
/// the command and `envs`; returns its stderr once it listened and was
/// stopped (SIGTERM, so it logs its shutdown too).
fn coordinator_stderr(tag: &str, global: &[&str], envs: &[(&str, &str)]) -> String {
    let dir = temp_dir(&format!("service-cli-{tag}"));
    let mut cmd = Command::new(exe());
    cmd.args(global)
        .args(["coordinator", "--insecure", "--print-addr"])
        .args(["--listen", "127.0.0.1:0"])
        .arg("--state-dir")
        .arg(dir.join("state"))
        .arg("--data-root")
        .arg(&dir)
        .env("PARAVOL_LOG", "info")
        .env_remove("NO_COLOR")
        .env_remove("PARAVOL_LOG_FORMAT")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.starts_with("listening on "), "{line}");
    std::thread::sleep(Duration::from_millis(300));
    let pid = child.id().to_string();
    let _ = Command::new("kill").args(["-TERM", &pid]).status();
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    err
}

#[test]
fn json_log_format_gives_one_json_object_per_line() {
    let err = coordinator_stderr("json", &[], &[("PARAVOL_LOG_FORMAT", "json")]);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert!(lines.len() >= 2, "too few log lines: {err}");
    for l in &lines {
        let v: serde_json::Value =
            serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}"));
        assert!(v.is_object(), "{l}");
        assert!(
            v.get("level").is_some() && v.get("timestamp").is_some(),
            "{l}"
        );
    }
    assert!(
        lines.iter().any(|l| l.contains("coordinator listening")),
        "{err}"
    );
    // The plain format is not JSON (so the test above can tell them apart).
    let plain = coordinator_stderr("plain", &["--color", "never"], &[]);
    assert!(
        plain
            .lines()
            .any(|l| serde_json::from_str::<serde_json::Value>(l).is_err()),
        "{plain}"
    );
}

#[test]
fn color_always_gives_ansi_escapes_and_never_gives_none() {
    let always = coordinator_stderr("always", &["--color", "always"], &[]);
    assert!(
        always.contains("\x1b["),
        "no escapes with --color always: {always:?}"
    );
    let never = coordinator_stderr("never", &["--color", "never"], &[]);
    assert!(never.contains("coordinator listening"), "{never}");
    assert!(
        !never.contains('\x1b'),
        "escapes with --color never: {never:?}"
    );
}

/// Runs `paravol coordinator` for two seconds on a pseudo-terminal
/// (`script`), so `--color auto` sees a terminal; returns what it wrote.
fn on_a_terminal(tag: &str, no_color: Option<&str>) -> String {
    let dir = temp_dir(&format!("service-cli-tty-{tag}"));
    let inner = format!(
        "timeout -s TERM 2 {} coordinator --insecure --listen 127.0.0.1:0 --state-dir {} --data-root {}",
        exe(),
        dir.join("state").display(),
        dir.display()
    );
    let mut cmd = Command::new("script");
    cmd.args(["-q", "-e", "-c", &inner, "/dev/null"])
        .env("PARAVOL_LOG", "info")
        .env_remove("NO_COLOR")
        .stdin(Stdio::null());
    if let Some(v) = no_color {
        cmd.env("NO_COLOR", v);
    }
    let out = cmd.output().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn no_color_turns_colour_off_even_on_a_terminal() {
    if Command::new("script").arg("--version").output().is_err() {
        // Without util-linux's `script` there is no terminal to test on.
        return;
    }
    let tty = on_a_terminal("auto", None);
    assert!(tty.contains("coordinator listening"), "{tty:?}");
    assert!(
        tty.contains("\x1b["),
        "auto on a terminal gave no colour: {tty:?}"
    );
    let plain = on_a_terminal("no-color", Some("1"));
    assert!(plain.contains("coordinator listening"), "{plain:?}");
    assert!(
        !plain.contains("\x1b["),
        "NO_COLOR=1 still coloured: {plain:?}"
    );
}

/// `paravol workers --watch` without a terminal: a table per refresh with
/// the counters the issue names and the worker × worker byte matrix as
/// rates, rows that show the job's cache traffic, and Ctrl-C ends it with
/// status 0.
#[test]
fn workers_watch_refreshes_a_table_of_counters_and_the_byte_matrix() {
    let cluster = support::Cluster::start("workers-watch", 2);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut c = cluster.client().await;
        cluster.wait_workers(&mut c, 2).await;
    });
    let mut watch = Command::new(exe())
        .args(["workers", "--watch", "--interval", "0.3"])
        .args(["--coordinator", &cluster.url])
        .env("PARAVOL_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = watch.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = BufReader::new(stdout).read_to_string(&mut text);
        text
    });
    // A small ActiveRay job with a cache too small for the volume, so
    // cells move between the two workers while the table refreshes.
    let spec = r#"name = "watch"
[dataset]
scene = "capsid"
size = 64
[image]
width = 64
height = 64
[path]
kind = "orbit"
axis = "y"
step_deg = 5.0
frames = 12
[execution]
algorithm = "activeray"
tile_size = 8
cell_size = 8
cache_per_worker = "1MiB"
"#;
    rt.block_on(async {
        let mut c = cluster.client().await;
        let (_, end) = support::run_job(&mut c, spec).await;
        assert_eq!(end.job_state(), paravol_proto::pb::JobState::Finished);
    });
    // Let a few more refreshes carry the job's last heartbeats.
    std::thread::sleep(Duration::from_millis(1500));
    support::signal(&watch, "INT");
    let status = watch.wait().unwrap();
    let text = reader.join().unwrap();
    let mut err = String::new();
    let _ = watch.stderr.take().unwrap().read_to_string(&mut err);
    assert!(status.success(), "{status}: {err}\n{text}");
    assert!(
        !text.contains("\x1b["),
        "no screen control without a terminal"
    );

    let refreshes: Vec<&str> = text.split("live workers at ").skip(1).collect();
    assert!(refreshes.len() >= 3, "a few refreshes: {text}");
    for r in &refreshes {
        let header = r.lines().nth(1).unwrap_or_default();
        for column in [
            "hits",
            "misses",
            "evicted",
            "postponed",
            "hit rate",
            "blocked",
            "cells/s",
        ] {
            assert!(header.contains(column), "column {column} in {header:?}");
        }
    }
    // From the second refresh on, the matrix is a rate over the interval.
    assert!(
        refreshes[0].contains("bytes sent (MiB), row -> column"),
        "{}",
        refreshes[0]
    );
    assert!(
        refreshes[1].contains("bytes sent (MiB/s), row -> column"),
        "{}",
        refreshes[1]
    );
    // Some refresh shows the job's cache traffic: a row with hits or misses.
    let counted = refreshes.iter().any(|r| {
        r.lines().skip(2).take(2).any(|row| {
            let f: Vec<&str> = row.split_whitespace().collect();
            f.len() >= 9 && (f[5] != "0" || f[6] != "0")
        })
    });
    assert!(counted, "no refresh showed cache hits or misses:\n{text}");
    // Rows are the two workers, by name.
    let last = refreshes.last().unwrap();
    assert!(last.contains(" w0 ") && last.contains(" w1 "), "{last}");
}
