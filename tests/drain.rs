//! Drain on SIGTERM (issue 10 §6), with real processes on 127.0.0.1: a
//! worker sent SIGTERM mid-job keeps rendering its epoch until the
//! coordinator releases it at the next written frame, then leaves and
//! exits 0; its tiles are re-dealt in a new epoch, so a rolling restart of
//! every worker loses no frame, writes none twice, and every frame is
//! byte-identical to the single-process render.
// Test harness: a failed step should fail the test.
#![allow(clippy::unwrap_used, clippy::print_stderr)]

mod support;

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use paravol_proto::pb;
use paravol_proto::pb::coordinator_client::CoordinatorClient;
use support::{Cluster, expected_pngs, frames_of, start_worker, wait_job};
use tonic::transport::Channel;

fn spec(frames: u32) -> String {
    format!(
        r#"name = "drain"
[dataset]
scene = "capsid"
size = 96
[image]
width = 96
height = 96
[path]
kind = "orbit"
axis = "y"
start_deg = 10.0
step_deg = 7.0
frames = {frames}
distance = 2.4
elevation_deg = 15.0
[execution]
algorithm = "rayfront"
tile_size = 8
cell_size = 8
frames_per_phase = 1
transport = "grpc"
"#
    )
}

async fn submit(client: &mut CoordinatorClient<Channel>, text: &str) -> u64 {
    client
        .submit_job(pb::SubmitJobRequest {
            spec_toml: text.into(),
            token: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .job_id
}

/// Frames written so far.
async fn frames_done(client: &mut CoordinatorClient<Channel>, job: u64) -> u32 {
    let jobs = client
        .list_jobs(pb::ListJobsRequest {})
        .await
        .unwrap()
        .into_inner()
        .jobs;
    jobs.iter()
        .find(|j| j.job_id == job)
        .map_or(0, |j| j.frames_done)
}

/// Waits until `n` frames of `job` are written (at most 60 s).
async fn wait_frames(client: &mut CoordinatorClient<Channel>, job: u64, n: u32) {
    let started = Instant::now();
    while frames_done(client, job).await < n {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "job {job} never reached {n} frames"
        );
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
}

/// SIGTERM to `child`; waits for its exit (at most `limit`) and returns
/// how long it took.
fn terminate(child: &mut Child, limit: Duration) -> Duration {
    let t0 = Instant::now();
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    loop {
        if let Some(exit) = child.try_wait().unwrap() {
            assert!(exit.success(), "the worker exited with {exit}");
            return t0.elapsed();
        }
        assert!(
            t0.elapsed() < limit,
            "the worker did not exit within {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// One worker drains mid-job: it stays until a frame is written after the
/// SIGTERM (it finished its share of the epoch up to that frame), is
/// released, leaves and exits 0; the job finishes with every frame
/// byte-identical on the two left.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_draining_worker_stays_until_released_and_the_frames_are_identical() {
    let mut cluster = Cluster::start("drain-one", 3);
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 3).await;
    let frames = 16;
    let text = spec(frames);
    let job = submit(&mut client, &text).await;
    wait_frames(&mut client, job, 2).await;
    let before = frames_done(&mut client, job).await;
    let mut victim = cluster.workers[1].take().unwrap();
    let took = terminate(&mut victim, Duration::from_secs(40));
    let after = frames_done(&mut client, job).await;
    let end = wait_job(&mut client, job).await;
    assert_eq!(end.state, "finished", "{}", end.message);
    let log = cluster.log("worker-1.log");
    assert!(
        log.contains("drained: the coordinator released this worker"),
        "{log}"
    );
    assert!(log.contains("left the cluster"), "{log}");
    assert!(!log.contains("drain timeout passed"), "{log}");
    // Released at a frame boundary: a frame was written while it drained
    // (unless the job was already at its last frame).
    assert!(
        after > before || after == frames,
        "no frame written during the drain ({before} -> {after}, {took:?})"
    );
    let coordinator = cluster.log("coordinator-0.log");
    assert!(coordinator.contains("worker drains"), "{coordinator}");
    assert!(!coordinator.contains("lease lapsed"), "{coordinator}");
    let want = expected_pngs(&text, &cluster.dir);
    let got = frames_of(&mut client, job, frames as usize).await;
    for (f, (a, b)) in got.iter().zip(&want).enumerate() {
        assert!(a == b, "frame {f} differs after the drain");
    }
    eprintln!("drained in {took:?}: frames {before} -> {after}");
}

/// A rolling restart: every worker in turn gets SIGTERM mid-job and a
/// fresh worker takes its place; the job finishes with every frame written
/// once and byte-identical to the single-process render.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rolling_restart_of_every_worker_loses_no_frame() {
    let mut cluster = Cluster::start("drain-rolling", 3);
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 3).await;
    let frames = 24;
    let text = spec(frames);
    let job = submit(&mut client, &text).await;
    for i in 0..3 {
        wait_frames(&mut client, job, 2 + 5 * i as u32).await;
        let mut old = cluster.workers[i].take().unwrap();
        let took = terminate(&mut old, Duration::from_secs(40));
        eprintln!("worker {i} drained in {took:?}");
        let fresh = start_worker(&cluster.dir, &cluster.url, 3 + i);
        cluster.workers.push(Some(fresh));
    }
    let end = wait_job(&mut client, job).await;
    assert_eq!(end.state, "finished", "{}", end.message);
    assert_eq!(end.frames_done, frames);
    for i in 0..3 {
        let log = cluster.log(&format!("worker-{i}.log"));
        assert!(log.contains("left the cluster"), "worker {i}: {log}");
        assert!(!log.contains("drain timeout passed"), "worker {i}: {log}");
    }
    let coordinator = cluster.log("coordinator-0.log");
    assert!(
        !coordinator.contains("was already recorded"),
        "a frame was recorded twice"
    );
    let want = expected_pngs(&text, &cluster.dir);
    let got = frames_of(&mut client, job, frames as usize).await;
    for (f, (a, b)) in got.iter().zip(&want).enumerate() {
        assert!(a == b, "frame {f} differs after the rolling restart");
    }
}
