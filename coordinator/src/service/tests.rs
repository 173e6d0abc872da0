//! In-process tests of the service without sockets: a job's epochs when a
//! worker is lost, stale tiles refused, and resume from the SQLite job
//! store after a restart. Time is an argument, so no clock is involved.

use std::path::PathBuf;

use paravol_common::tile::TileGrid;
use paravol_proto::encode_pixels;
use tokio::sync::mpsc;

use super::*;
use crate::registry::WorkerHello;
use crate::service::epoch::Refused;

const SIZE: u32 = 16;
const TILE: u32 = 8;

fn spec(frames: u32) -> String {
    format!(
        r#"name = "unit"
[dataset]
scene = "capsid"
size = {SIZE}
[image]
width = {SIZE}
height = {SIZE}
[path]
kind = "orbit"
axis = "y"
start_deg = 10.0
step_deg = 7.0
frames = {frames}
[execution]
algorithm = "activeray"
tile_size = {TILE}
# The tiles these tests send are the job's 8-pixel tiles as they are.
tiles_per_node = 0
cell_size = 8
"#
    )
}

/// A fresh directory under the system temp dir, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let dir =
            std::env::temp_dir().join(format!("paravol-service-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn service(dir: &TempDir) -> Service {
    let store = JobStore::open(dir.0.join("jobs.sqlite")).unwrap();
    Service::new(store, dir.0.clone(), dir.0.clone(), 1000, None)
}

type Rx = mpsc::UnboundedReceiver<Result<Assignment, StreamEnd>>;

/// Registers a worker and opens its assignment stream.
fn join(s: &mut Service, name: &str, now_ms: u64) -> (Registered, Rx) {
    let reg = s
        .register(
            &WorkerHello {
                name: name.into(),
                grpc_addr: "127.0.0.1:1".into(),
                ..Default::default()
            },
            now_ms,
        )
        .unwrap();
    let (tx, rx) = mpsc::unbounded_channel();
    s.open_assignments(reg.worker, reg.incarnation, tx, now_ms)
        .unwrap();
    (reg, rx)
}

fn drain(rx: &mut Rx) -> Vec<Assignment> {
    std::iter::from_fn(|| rx.try_recv().ok())
        .map(|a| a.unwrap())
        .collect()
}

fn started(rx: &mut Rx) -> StartJob {
    drain(rx)
        .into_iter()
        .rev()
        .find_map(|a| match a {
            Assignment::Start(s) => Some(s),
            Assignment::Abort { .. } => None,
        })
        .expect("a start")
}

/// Every tile of `frame`, from `reg`, in `epoch`.
fn tiles(job: u64, epoch: u64, reg: Registered, frame: u32) -> Vec<TileResult> {
    TileGrid::new(SIZE, SIZE, TILE)
        .tiles()
        .iter()
        .enumerate()
        .map(|(i, r)| TileResult {
            job,
            epoch,
            worker: reg.worker,
            incarnation: reg.incarnation,
            frame,
            tile: i as u32,
            stripes: false,
            pixels_zstd: encode_pixels(&vec![[0.25, 0.5, 0.75, 1.0]; r.n_pixels()]),
        })
        .collect()
}

/// Sends a frame's tiles, each from the member of `regs` it was dealt
/// to, and records the frame as written.
fn render_frame(s: &mut Service, job: u64, epoch: u64, regs: &[Registered], frame: u32) {
    let mut task = None;
    for reg in regs {
        for t in dealt_tiles(s, job, *reg, frame, false) {
            assert_eq!(t.epoch, epoch);
            if let Some(done) = s.tile(t, 5).unwrap() {
                task = Some(done);
            }
        }
    }
    let task = task.expect("the last tile completes the frame");
    assert_eq!(task.frame, frame);
    s.frame_written(job, frame, &"a".repeat(64), 10);
}

#[test]
fn a_lost_worker_starts_a_new_epoch_with_exactly_the_unwritten_frames() {
    let dir = TempDir::new("lost");
    let mut s = service(&dir);
    let (a, mut rx_a) = join(&mut s, "a", 0);
    let (b, mut rx_b) = join(&mut s, "b", 0);
    let job = s.submit(&spec(4), "", 0).unwrap().job;
    s.plan_queued(0);
    let first = started(&mut rx_a);
    assert_eq!(first, started(&mut rx_b));
    assert_eq!(first.frames, vec![0, 1, 2, 3]);
    assert_eq!(first.peers.len(), 2);
    render_frame(&mut s, job, first.epoch, &[a, b], 2);
    // Only a renews its lease; b is lost when its lease lapses.
    assert!(s.heartbeat(a.worker, a.incarnation, None, 900));
    s.tick(999);
    assert!(drain(&mut rx_a).is_empty());
    s.tick(1000);
    s.plan_queued(1000);
    let got = drain(&mut rx_a);
    assert_eq!(
        got[0],
        Assignment::Abort {
            job,
            epoch: first.epoch
        }
    );
    let Assignment::Start(second) = &got[1] else {
        panic!("a new epoch: {got:?}")
    };
    assert_eq!(second.epoch, first.epoch + 1);
    assert_eq!(second.frames, vec![0, 1, 3]);
    assert_eq!(
        second.peers.iter().map(|p| p.worker).collect::<Vec<_>>(),
        vec![a.worker]
    );
    // b's late tiles are refused: it is no longer registered; a's tiles of
    // the old epoch are refused as stale.
    let late = tiles(job, first.epoch, b, 0).remove(0);
    assert!(matches!(s.tile(late, 1001), Err(TileRefused::NotLive(_))));
    let stale = tiles(job, first.epoch, a, 0).remove(0);
    assert!(matches!(
        s.tile(stale, 1001),
        Err(TileRefused::Epoch(Refused::StaleEpoch { .. }))
    ));
    let again = tiles(job, second.epoch, a, 2).remove(0);
    assert!(matches!(
        s.tile(again, 1001),
        Err(TileRefused::Epoch(Refused::UnwantedFrame(2)))
    ));
    // The loss shows in the job's statistics.
    let (tx, mut events) = mpsc::unbounded_channel();
    s.watch(job, tx).unwrap();
    let e = events.try_recv().unwrap().unwrap();
    let stats = e.stats.unwrap();
    assert_eq!((stats.worker_losses, stats.lost_detect_ms), (1, 1000.0));
    assert_eq!((e.state, e.frames_done), (JobState::Running, 1));
    // The rest of the frames finish the job's frames; the animation is due.
    for f in [0, 1] {
        render_frame(&mut s, job, second.epoch, &[a], f);
    }
    let mut gif = None;
    for t in tiles(job, second.epoch, a, 3) {
        if let Some(task) = s.tile(t, 1002).unwrap() {
            gif = s.frame_written(job, task.frame, &"b".repeat(64), 20);
        }
    }
    assert_eq!(
        gif.expect("the last frame asks for the animation")
            .frames
            .len(),
        4
    );
    s.job_finished(job, Ok(()), 30);
    let states: Vec<JobState> = std::iter::from_fn(|| events.try_recv().ok())
        .map(|e| e.unwrap().state)
        .collect();
    assert_eq!(states.last(), Some(&JobState::Finished));
    assert!(matches!(
        drain(&mut rx_a).last(),
        Some(Assignment::Abort { .. })
    ));
}

#[test]
fn a_restarted_service_resumes_from_the_store_with_the_frames_not_written() {
    let dir = TempDir::new("resume");
    let (job, first_epoch) = {
        let mut s = service(&dir);
        let (w, mut rx) = join(&mut s, "w", 0);
        let job = s.submit(&spec(3), "", 0).unwrap().job;
        s.plan_queued(0);
        let start = started(&mut rx);
        render_frame(&mut s, job, start.epoch, &[w], 1);
        // A frame assembled but not yet recorded is lost with the process.
        let mut pending = tiles(job, start.epoch, w, 0);
        pending.pop();
        for t in pending {
            assert!(s.tile(t, 5).unwrap().is_none());
        }
        (job, start.epoch)
        // The service is dropped here as if the process were killed.
    };
    let mut s = service(&dir);
    assert_eq!(s.resume(100).unwrap(), 1);
    let listed = s.list().unwrap();
    assert_eq!(
        (listed[0].job, listed[0].state, listed[0].frames_done),
        (job, JobState::Running, 1)
    );
    let (w, mut rx) = join(&mut s, "w", 200);
    s.plan_queued(200);
    let start = started(&mut rx);
    assert_eq!(start.job, job);
    assert_eq!(start.frames, vec![0, 2]);
    assert!(start.epoch > first_epoch, "epochs survive the restart");
    // A tile of the epoch before the restart is refused (the worker's old
    // registration is gone too).
    let old = tiles(job, first_epoch, w, 0).remove(0);
    assert!(matches!(
        s.tile(old, 201),
        Err(TileRefused::Epoch(Refused::StaleEpoch { .. }))
    ));
    for f in [0, 2] {
        render_frame(&mut s, job, start.epoch, &[w], f);
    }
    s.job_finished(job, Ok(()), 300);
    let mut again = service(&dir);
    assert_eq!(
        again.resume(400).unwrap(),
        0,
        "a finished job is not resumed"
    );
    assert_eq!(again.list().unwrap()[0].state, JobState::Finished);
}

#[test]
fn bad_specs_tokens_and_unknown_jobs_are_clear_errors() {
    let dir = TempDir::new("errors");
    let store = JobStore::open(dir.0.join("jobs.sqlite")).unwrap();
    let mut s = Service::new(
        store,
        dir.0.clone(),
        dir.0.clone(),
        1000,
        Some("sesame-1234".into()),
    );
    assert!(matches!(
        s.submit(&spec(2), "wrong", 0),
        Err(ServiceError::Unauthorized)
    ));
    let err = s.submit("name = 3", "sesame-1234", 0).unwrap_err();
    assert!(matches!(err, ServiceError::BadSpec(_)), "{err}");
    assert!(matches!(
        s.cancel(77, "sesame-1234", 0),
        Err(ServiceError::NoSuchJob(77))
    ));
    let job = s.submit(&spec(2), "sesame-1234", 0).unwrap().job;
    let c = s.cancel(job, "sesame-1234", 1).unwrap();
    assert_eq!((c.cancelled, c.state), (true, JobState::Cancelled));
    let c = s.cancel(job, "sesame-1234", 2).unwrap();
    assert_eq!((c.cancelled, c.state), (false, JobState::Cancelled));
    assert!(matches!(
        s.file_path(job, "../../etc/passwd"),
        Err(ServiceError::NoSuchFile { .. })
    ));
    let (tx, _rx) = mpsc::unbounded_channel();
    assert!(matches!(
        s.open_assignments(5, 9, tx, 0),
        Err(ServiceError::NotRegistered(5))
    ));
}

/// Tiles of `frame` that `reg` was dealt in `start`'s epoch (all tiles of
/// the frame when `all`).
fn dealt_tiles(s: &Service, job: u64, reg: Registered, frame: u32, all: bool) -> Vec<TileResult> {
    let j = &s.jobs[&job];
    let plan = j.epochs.plan.as_ref().unwrap();
    tiles(job, j.epochs.epoch, reg, frame)
        .into_iter()
        .filter(|t| all || plan.tile_owners[t.tile as usize] == reg.worker)
        .collect()
}

#[test]
fn a_rogue_client_cannot_have_forged_tiles_recorded_and_each_refusal_is_counted() {
    let dir = TempDir::new("rogue");
    let mut s = service(&dir);
    let (a, _rx_a) = join(&mut s, "a", 0);
    let (b, _rx_b) = join(&mut s, "b", 0);
    let job = s.submit(&spec(2), "", 0).unwrap().job;
    s.plan_queued(0);
    // A rogue registers after the job started (it is no member) and sends
    // every tile of frame 0, 128 times over.
    let rogue = s
        .register(
            &WorkerHello {
                name: "rogue".into(),
                ..Default::default()
            },
            1,
        )
        .unwrap();
    let mut stale = 0;
    for _ in 0..128 {
        for t in dealt_tiles(&s, job, rogue, 0, true) {
            assert!(matches!(
                s.tile(t, 2),
                Err(TileRefused::Epoch(Refused::StaleEpoch { .. }))
            ));
            stale += 1;
        }
    }
    // A member sending the regions dealt to the other member.
    let theirs: Vec<TileResult> = dealt_tiles(&s, job, a, 0, true)
        .into_iter()
        .filter(|t| !dealt_tiles(&s, job, a, 0, false).contains(t))
        .collect();
    assert!(!theirs.is_empty(), "both members own tiles");
    for t in theirs {
        assert!(matches!(
            s.tile(t, 3),
            Err(TileRefused::Epoch(Refused::NotDealt { .. }))
        ));
    }
    assert_eq!(
        s.jobs[&job].assembly.partial_frames(),
        0,
        "nothing was assembled"
    );
    let metrics = s.metrics().encode();
    assert!(
        metrics.contains(&format!(
            "paravol_tiles_refused_total{{reason=\"stale\"}} {stale}"
        )),
        "{metrics}"
    );
    assert!(
        metrics.contains("paravol_tiles_refused_total{reason=\"not_dealt\"}"),
        "{metrics}"
    );
    // The members' own tiles make the frame.
    let mut task = None;
    for reg in [a, b] {
        for t in dealt_tiles(&s, job, reg, 0, false) {
            task = s.tile(t, 4).unwrap().or(task);
        }
    }
    assert_eq!(task.expect("frame 0 complete").frame, 0);
}

#[test]
fn a_cancelled_job_refuses_tiles_and_writes_no_frame_or_animation() {
    let dir = TempDir::new("cancel");
    let mut s = service(&dir);
    let (w, _rx) = join(&mut s, "w", 0);
    let job = s.submit(&spec(2), "", 0).unwrap().job;
    s.plan_queued(0);
    let epoch = s.jobs[&job].epochs.epoch;
    // Frame 0 is complete and on its way to disk when the job is cancelled.
    let mut task = None;
    for t in tiles(job, epoch, w, 0) {
        task = s.tile(t, 1).unwrap().or(task);
    }
    let task = task.unwrap();
    std::fs::write(&task.path, task.image.to_png().unwrap()).unwrap();
    s.cancel(job, "", 2).unwrap();
    assert!(s.frame_written(job, 0, &"c".repeat(64), 3).is_none());
    assert!(
        !task.path.exists(),
        "the frame written after the cancel is removed"
    );
    assert!(s.store.frames_done(JobId(job)).unwrap().is_empty());
    for t in tiles(job, epoch, w, 1) {
        assert!(matches!(
            s.tile(t, 4),
            Err(TileRefused::NotRunning {
                state: JobState::Cancelled,
                ..
            })
        ));
    }
    // An animation that finishes after the cancel is removed too.
    let gif = s.out_dir(job).join("animation.gif");
    std::fs::write(&gif, b"GIF89a").unwrap();
    s.job_finished(job, Ok(()), 5);
    assert!(!gif.exists());
    assert_eq!(s.list().unwrap()[0].state, JobState::Cancelled);
}

#[test]
fn forged_leave_and_assignments_with_a_wrong_incarnation_are_refused_and_ids_are_never_reused() {
    let dir = TempDir::new("forged");
    let first = {
        let mut s = service(&dir);
        let (a, mut rx_a) = join(&mut s, "a", 0);
        // A forger knows a's id but not its 128-bit token.
        for wrong in [a.incarnation ^ 1, a.incarnation + 1, 0] {
            assert!(!s.leave(a.worker, wrong, 1));
            let (tx, _rx) = mpsc::unbounded_channel();
            assert!(matches!(
                s.open_assignments(a.worker, wrong, tx, 1),
                Err(ServiceError::NotRegistered(_))
            ));
        }
        assert!(
            s.heartbeat(a.worker, a.incarnation, None, 2),
            "a is still live"
        );
        // a's own stream still gets its work.
        s.submit(&spec(1), "", 3).unwrap();
        s.plan_queued(3);
        assert_eq!(started(&mut rx_a).peers[0].worker, a.worker);
        let b = s.register(&WorkerHello::default(), 4).unwrap();
        assert!(b.worker > a.worker);
        assert_ne!(b.incarnation, a.incarnation);
        assert!(s.leave(a.worker, a.incarnation, 5), "the real token leaves");
        b.worker
    };
    // A restarted coordinator never hands out an id again.
    let mut s = service(&dir);
    let c = s.register(&WorkerHello::default(), 6).unwrap();
    assert!(c.worker > first, "{} after {first}", c.worker);
    assert_eq!(
        s.store.worker_incarnation(c.worker).unwrap(),
        Some(c.incarnation),
        "the token is persisted"
    );
}

fn failure(reg: Registered, job: u64, epoch: u64, why: &str) -> EpochFailure {
    EpochFailure {
        worker: reg.worker,
        incarnation: reg.incarnation,
        job,
        epoch,
        causes: vec!["the epoch's job".into(), why.into()],
    }
}

#[test]
fn a_worker_that_cannot_run_the_epoch_is_dropped_counted_then_blocklisted() {
    let dir = TempDir::new("report");
    let mut s = service(&dir);
    let (a, _rx_a) = join(&mut s, "a", 0);
    let (b, _rx_b) = join(&mut s, "b", 0);
    let job = s.submit(&spec(2), "", 0).unwrap().job;
    s.plan_queued(0);
    let e1 = s.jobs[&job].epochs.epoch;
    let why = "dataset.store: capsid512.pvs not found under /srv/volumes";
    // A stale report (wrong epoch, wrong token) is refused.
    assert!(!s.report_failure(failure(a, job, e1 + 5, why), 1));
    let mut forged = failure(a, job, e1, why);
    forged.incarnation ^= 1;
    assert!(!s.report_failure(forged, 1));
    assert!(s.report_failure(failure(a, job, e1, why), 2));
    s.plan_queued(2);
    let e2 = s.jobs[&job].epochs.epoch;
    assert!(e2 > e1);
    assert_eq!(
        s.jobs[&job].epochs.nodes,
        vec![a.worker, b.worker],
        "one failure: a may try again"
    );
    assert!(s.report_failure(failure(a, job, e2, why), 3));
    s.plan_queued(3);
    assert_eq!(
        s.jobs[&job].epochs.nodes,
        vec![b.worker],
        "a is blocklisted"
    );
    let events = s.store.events(JobId(job)).unwrap();
    let failed: Vec<&str> = events
        .iter()
        .filter(|e| e.kind == "worker_failed")
        .map(|e| e.detail.as_str())
        .collect();
    assert_eq!(failed.len(), 2);
    assert!(
        failed[1].contains("now blocklisted") && failed[1].contains(why),
        "{failed:?}"
    );
    assert_eq!(s.list().unwrap()[0].state, JobState::Running);
}

#[test]
fn a_job_fails_loudly_after_its_failed_epochs_with_the_cause_chain() {
    let dir = TempDir::new("fails");
    let store = JobStore::open(dir.0.join("jobs.sqlite")).unwrap();
    let mut s = Service::new(store, dir.0.clone(), dir.0.clone(), 1000, None).with_policy(Policy {
        max_failed_epochs: 2,
        blocklist_after: 5,
        ..Policy::default()
    });
    let (w, _rx) = join(&mut s, "w2", 0);
    let job = s.submit(&spec(2), "", 0).unwrap().job;
    let (tx, mut events) = mpsc::unbounded_channel();
    s.watch(job, tx).unwrap();
    let why = "dataset.store: capsid512.pvs not found under /srv/volumes";
    for now in [1, 2] {
        s.plan_queued(now);
        let epoch = s.jobs[&job].epochs.epoch;
        assert!(s.report_failure(failure(w, job, epoch, why), now));
    }
    let listed = &s.list().unwrap()[0];
    assert_eq!(listed.state, JobState::Failed);
    let want = format!("w2: the epoch's job: {why}");
    assert!(listed.error.contains(&want), "{}", listed.error);
    assert!(listed.error.contains("2 epochs failed"), "{}", listed.error);
    let last = std::iter::from_fn(|| events.try_recv().ok())
        .last()
        .unwrap()
        .unwrap();
    assert_eq!(last.state, JobState::Failed);
    assert!(last.message.contains(&want), "{}", last.message);
}

#[test]
fn the_watchdog_drops_a_member_that_owes_tiles_and_delivers_none() {
    let dir = TempDir::new("watchdog");
    let store = JobStore::open(dir.0.join("jobs.sqlite")).unwrap();
    let mut s =
        Service::new(store, dir.0.clone(), dir.0.clone(), 100_000, None).with_policy(Policy {
            progress_timeout_ms: 500,
            ..Policy::default()
        });
    let (a, _rx_a) = join(&mut s, "a", 0);
    let (b, _rx_b) = join(&mut s, "b", 0);
    let job = s.submit(&spec(2), "", 0).unwrap().job;
    s.plan_queued(0);
    let e1 = s.jobs[&job].epochs.epoch;
    // b delivers a tile at 300; a heartbeats but never renders.
    let t = dealt_tiles(&s, job, b, 0, false).remove(0);
    s.tile(t, 300).unwrap();
    s.heartbeat(a.worker, a.incarnation, None, 400);
    s.tick(499);
    assert_eq!(s.jobs[&job].epochs.epoch, e1);
    s.tick(500);
    assert!(s.jobs[&job].epochs.epoch > e1, "a new epoch");
    assert_eq!(s.jobs[&job].failures.per_worker.get(&a.worker), Some(&1));
    assert_eq!(s.jobs[&job].failures.per_worker.get(&b.worker), None);
    let events = s.store.events(JobId(job)).unwrap();
    assert!(
        events
            .iter()
            .any(|e| e.kind == "worker_failed" && e.detail.contains("progress_timeout_ms")),
        "{events:?}"
    );
}

#[test]
fn a_worker_registering_mid_job_joins_at_the_next_frame() {
    let dir = TempDir::new("join");
    let mut s = service(&dir);
    let (a, _rx_a) = join(&mut s, "a", 0);
    let job = s.submit(&spec(3), "", 0).unwrap().job;
    s.plan_queued(0);
    let e1 = s.jobs[&job].epochs.epoch;
    let (c, mut rx_c) = join(&mut s, "c", 10);
    assert!(drain(&mut rx_c).is_empty(), "no work until the next frame");
    render_frame(&mut s, job, e1, &[a], 0);
    s.plan_queued(20);
    let start = started(&mut rx_c);
    assert!(start.epoch > e1);
    assert_eq!(
        start.peers.iter().map(|p| p.worker).collect::<Vec<_>>(),
        vec![a.worker, c.worker]
    );
    assert_eq!(start.frames, vec![1, 2]);
}

#[test]
fn a_resumed_job_whose_frames_are_all_written_gets_its_animation_without_workers() {
    let dir = TempDir::new("resume-gif");
    let job = {
        let mut s = service(&dir);
        let (w, _rx) = join(&mut s, "w", 0);
        let job = s.submit(&spec(2), "", 0).unwrap().job;
        s.plan_queued(0);
        let epoch = s.jobs[&job].epochs.epoch;
        render_frame(&mut s, job, epoch, &[w], 0);
        let mut last = None;
        for t in tiles(job, epoch, w, 1) {
            last = s.tile(t, 5).unwrap().or(last);
        }
        // The last frame is recorded; the process dies before the GIF.
        let gif = s.frame_written(job, last.unwrap().frame, &"d".repeat(64), 6);
        assert!(gif.is_some());
        job
    };
    let mut s = service(&dir);
    assert_eq!(s.resume(100).unwrap(), 1);
    let due = s.take_due_gifs();
    assert_eq!(due.len(), 1);
    assert_eq!((due[0].job, due[0].frames.len()), (job, 2));
    assert!(
        s.queue.active().is_none() && s.queue.waiting().next().is_none(),
        "the queue is free"
    );
    s.job_finished(job, Ok(()), 200);
    assert_eq!(s.list().unwrap()[0].state, JobState::Finished);
}

#[test]
fn a_frame_too_large_for_the_assembly_budget_is_refused_naming_field_and_budget() {
    let dir = TempDir::new("budget");
    let mut s = service(&dir);
    let big = spec(2)
        .replace(&format!("width = {SIZE}"), "width = 16384")
        .replace(&format!("height = {SIZE}"), "height = 16384");
    let err = s.submit(&big, "", 0).unwrap_err().to_string();
    assert!(err.contains("image.width"), "{err}");
    assert!(
        err.contains("assembly budget of 1024 MiB (assembly_memory)"),
        "{err}"
    );
}

#[test]
fn frame_files_of_any_number_are_served_and_only_those() {
    assert_eq!(listing::frame_name(12345), "frame_12345.png");
    for (name, want) in [
        ("frame_0007.png", Some(7)),
        ("frame_10000.png", Some(10000)),
        ("frame_007.png", None),
        ("frame_00007.png", None),
        ("frame_+007.png", None),
        ("frame_.png", None),
        ("frame_0007.png.tmp", None),
    ] {
        assert_eq!(listing::frame_of_name(name), want, "{name}");
    }
}

/// A worker's heartbeat becomes per-peer metrics labelled by the peers'
/// names, for registered peers only: ids that no worker holds (a hostile
/// or confused report) mint no series, and a stale incarnation's report
/// adds nothing.
#[test]
fn heartbeat_metrics_label_registered_peers_only() {
    let dir = TempDir::new("metrics-labels");
    let mut s = service(&dir);
    let (a, _rx_a) = join(&mut s, "alpha", 0);
    let (b, _rx_b) = join(&mut s, "beta", 0);
    let per_peer = |pairs: &[(u32, u64)]| pairs.iter().copied().collect();
    let report = WorkerCounters {
        job: 7,
        epoch: 1,
        bytes_to: per_peer(&[(b.worker, 1000), (999, 5)]),
        cells_to: per_peer(&[(b.worker, 4), (999, 1)]),
        bytes_from: per_peer(&[(b.worker, 300), (u32::MAX, 9)]),
        cells_from: per_peer(&[(b.worker, 2)]),
        ..Default::default()
    };
    assert!(s.heartbeat(a.worker, a.incarnation, Some(report.clone()), 1));
    // The same totals from a forged incarnation: refused, not counted.
    assert!(!s.heartbeat(a.worker, a.incarnation ^ 1, Some(report), 2));
    let m = s.metrics().encode();
    for line in [
        "paravol_peer_sent_bytes_total{from=\"alpha\",to=\"beta\"} 1000",
        "paravol_peer_cells_sent_total{from=\"alpha\",to=\"beta\"} 4",
        "paravol_peer_received_bytes_total{from=\"beta\",to=\"alpha\"} 300",
        "paravol_peer_cells_received_total{from=\"beta\",to=\"alpha\"} 2",
    ] {
        assert!(m.lines().any(|l| l == line), "no `{line}` in\n{m}");
    }
    assert!(
        !m.contains("999") && !m.contains(&u32::MAX.to_string()) && !m.contains("worker-"),
        "an unregistered id became a label:\n{m}"
    );
}
