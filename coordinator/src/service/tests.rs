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
    let reg = s.register(
        &WorkerHello {
            name: name.into(),
            grpc_addr: "127.0.0.1:1".into(),
            ..Default::default()
        },
        now_ms,
    );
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

/// Sends a frame's tiles and records it as written.
fn render_frame(s: &mut Service, job: u64, epoch: u64, reg: Registered, frame: u32) {
    let mut task = None;
    for t in tiles(job, epoch, reg, frame) {
        if let Some(done) = s.tile(t).unwrap() {
            task = Some(done);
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
    let first = started(&mut rx_a);
    assert_eq!(first, started(&mut rx_b));
    assert_eq!(first.frames, vec![0, 1, 2, 3]);
    assert_eq!(first.peers.len(), 2);
    render_frame(&mut s, job, first.epoch, b, 2);
    // Only a renews its lease; b is lost when its lease lapses.
    assert!(s.heartbeat(a.worker, a.incarnation, None, 900));
    s.tick(999);
    assert!(drain(&mut rx_a).is_empty());
    s.tick(1000);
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
    assert!(matches!(s.tile(late), Err(TileRefused::NotLive(_))));
    let stale = tiles(job, first.epoch, a, 0).remove(0);
    assert!(matches!(
        s.tile(stale),
        Err(TileRefused::Epoch(Refused::StaleEpoch { .. }))
    ));
    let again = tiles(job, second.epoch, a, 2).remove(0);
    assert!(matches!(
        s.tile(again),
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
        render_frame(&mut s, job, second.epoch, a, f);
    }
    let mut gif = None;
    for t in tiles(job, second.epoch, a, 3) {
        if let Some(task) = s.tile(t).unwrap() {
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
        let start = started(&mut rx);
        render_frame(&mut s, job, start.epoch, w, 1);
        // A frame assembled but not yet recorded is lost with the process.
        let mut pending = tiles(job, start.epoch, w, 0);
        pending.pop();
        for t in pending {
            assert!(s.tile(t).unwrap().is_none());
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
    let start = started(&mut rx);
    assert_eq!(start.job, job);
    assert_eq!(start.frames, vec![0, 2]);
    assert!(start.epoch > first_epoch, "epochs survive the restart");
    // A tile of the epoch before the restart is refused (the worker's old
    // registration is gone too).
    let old = tiles(job, first_epoch, w, 0).remove(0);
    assert!(matches!(
        s.tile(old),
        Err(TileRefused::Epoch(Refused::StaleEpoch { .. }))
    ));
    for f in [0, 2] {
        render_frame(&mut s, job, start.epoch, w, f);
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
