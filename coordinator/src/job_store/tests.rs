//! Tests of the job store: migrations, transitions, frames, corruption.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};

use super::*;

const SHA_A: &str = "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa";
const SHA_B: &str = "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef";

/// A fresh directory under the system temp dir, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let dir =
            std::env::temp_dir().join(format!("paravol-jobs-{}-{tag}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// One line per job: id, name, state, epoch, frames done of total,
/// error, times.
fn summary(store: &JobStore) -> String {
    store
        .list_jobs()
        .unwrap()
        .iter()
        .map(|j| {
            let done = store.frames_done(j.id).unwrap();
            format!(
                "{} {:?} {} epoch {} frames {:?}/{} error {:?} out {:?} at {}..{}",
                j.id,
                j.name,
                j.state,
                j.epoch,
                done,
                j.frames_total,
                j.error,
                j.out_dir,
                j.created_ms,
                j.updated_ms
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn creates_lists_and_gets_jobs() {
    let store = JobStore::open_in_memory().unwrap();
    assert!(store.list_jobs().unwrap().is_empty());
    let a = store
        .create_job(
            "capsid",
            "[dataset]\nscene = \"capsid\"\n",
            120,
            "out/1",
            1000,
        )
        .unwrap();
    let b = store
        .create_job("head", "spec b", 3, "out/2", 2000)
        .unwrap();
    assert_eq!((a, b), (JobId(1), JobId(2)));
    let row = store.get_job(a).unwrap().unwrap();
    assert_eq!(
        row,
        JobRow {
            id: a,
            name: "capsid".into(),
            spec_toml: "[dataset]\nscene = \"capsid\"\n".into(),
            state: JobState::Queued,
            frames_total: 120,
            epoch: 0,
            out_dir: "out/1".into(),
            error: None,
            created_ms: 1000,
            updated_ms: 1000,
        }
    );
    assert_eq!(store.get_job(JobId(99)).unwrap(), None);
    assert_eq!(
        store.get_job(JobId(u64::MAX)).unwrap_err().to_string(),
        "job store (in memory): reading job 18446744073709551615: there is no job 18446744073709551615"
    );
    let ids: Vec<JobId> = store.list_jobs().unwrap().iter().map(|j| j.id).collect();
    assert_eq!(ids, [b, a], "newest first");
    assert_eq!(
        summary(&store),
        "job 2 \"head\" queued epoch 0 frames {}/3 error None out \"out/2\" at 2000..2000\n\
         job 1 \"capsid\" queued epoch 0 frames {}/120 error None out \"out/1\" at 1000..1000"
    );
}

#[test]
fn state_transitions() {
    let store = JobStore::open_in_memory().unwrap();
    let id = store.create_job("j", "s", 2, "", 0).unwrap();
    store.set_state(id, JobState::Running, None, 5).unwrap();
    // Back to queued (a restart with no workers), and running again.
    store.set_state(id, JobState::Queued, None, 6).unwrap();
    store.set_state(id, JobState::Running, None, 7).unwrap();
    store.set_state(id, JobState::Running, None, 8).unwrap();
    store
        .set_state(id, JobState::Failed, Some("worker 3: out of memory"), 9)
        .unwrap();
    let row = store.get_job(id).unwrap().unwrap();
    assert_eq!(row.state, JobState::Failed);
    assert_eq!(row.error.as_deref(), Some("worker 3: out of memory"));
    assert_eq!(row.updated_ms, 9);
    // Terminal states are final; setting the same one again is a no-op.
    store
        .set_state(id, JobState::Failed, Some("again"), 10)
        .unwrap();
    let err = store
        .set_state(id, JobState::Running, None, 11)
        .unwrap_err();
    assert_eq!(
        err.to_string(),
        "job store (in memory): setting the state of job 1: a failed job cannot become running"
    );
    for terminal in [JobState::Finished, JobState::Cancelled] {
        let id = store.create_job("t", "s", 1, "", 0).unwrap();
        store.set_state(id, terminal, None, 1).unwrap();
        for next in JobState::ALL {
            assert_eq!(
                store.set_state(id, next, None, 2).is_ok(),
                next == terminal,
                "{terminal} -> {next}"
            );
        }
    }
    let err = store
        .set_state(JobId(42), JobState::Running, None, 0)
        .unwrap_err();
    assert!(
        matches!(err, JobStoreError::NoSuchJob { id: JobId(42), .. }),
        "{err}"
    );

    // Names round-trip.
    for state in JobState::ALL {
        assert_eq!(JobState::parse(state.as_str()), Some(state));
    }
    assert_eq!(JobState::parse("done"), None);
}

#[test]
fn epochs_and_events() {
    let store = JobStore::open_in_memory().unwrap();
    let id = store.create_job("j", "s", 4, "", 0).unwrap();
    assert_eq!(store.bump_epoch(id, 10).unwrap(), 1);
    assert_eq!(store.bump_epoch(id, 20).unwrap(), 2);
    let row = store.get_job(id).unwrap().unwrap();
    assert_eq!((row.epoch, row.updated_ms), (2, 20));
    assert!(matches!(
        store.bump_epoch(JobId(7), 0),
        Err(JobStoreError::NoSuchJob { .. })
    ));

    store
        .add_event(id, "epoch", "epoch 1: 3 workers", 10)
        .unwrap();
    store
        .add_event(id, "worker_lost", "worker 2 silent 3000 ms", 15)
        .unwrap();
    let events = store.events(id).unwrap();
    let seen: Vec<(u64, &str, &str)> = events
        .iter()
        .map(|e| (e.at_ms, e.kind.as_str(), e.detail.as_str()))
        .collect();
    assert_eq!(
        seen,
        [
            (10, "epoch", "epoch 1: 3 workers"),
            (15, "worker_lost", "worker 2 silent 3000 ms")
        ]
    );
    assert!(events.iter().all(|e| e.job_id == id));
    assert!(events[0].id < events[1].id);
    assert!(store.events(JobId(7)).unwrap().is_empty());
    let err = store.add_event(JobId(7), "epoch", "x", 0).unwrap_err();
    assert_eq!(
        err.to_string(),
        "job store (in memory): adding a \"epoch\" event to job 7: there is no job 7"
    );
}

#[test]
fn record_frame_is_idempotent() {
    let store = JobStore::open_in_memory().unwrap();
    let id = store.create_job("j", "s", 3, "out", 0).unwrap();
    assert!(store.record_frame(id, 1, "out/f1.png", SHA_A, 10).unwrap());
    assert!(store.record_frame(id, 0, "out/f0.png", SHA_A, 11).unwrap());
    // Again, even with another path and checksum: the first row stays.
    assert!(
        !store
            .record_frame(id, 1, "elsewhere.png", SHA_B, 12)
            .unwrap()
    );
    assert!(!store.record_frame(id, 1, "out/f1.png", SHA_A, 13).unwrap());
    assert_eq!(store.frames_done(id).unwrap(), BTreeSet::from([0, 1]));
    let (path, sha, at): (String, String, i64) = store
        .conn
        .query_row(
            "SELECT path, sha256, completed_ms FROM frames WHERE job_id = 1 AND frame = 1",
            [],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
        )
        .unwrap();
    assert_eq!((path.as_str(), sha.as_str(), at), ("out/f1.png", SHA_A, 10));

    let err = store.record_frame(id, 3, "x", SHA_A, 0).unwrap_err();
    assert_eq!(
        err.to_string(),
        "job store (in memory): recording frame 3 of job 1: the job has 3 frames (0 to 2)"
    );
    let err = store.record_frame(id, 2, "x", "abc", 0).unwrap_err();
    assert_eq!(
        err.to_string(),
        "job store (in memory): recording frame 2 of job 1: the checksum \"abc\" is not a SHA-256 (64 hex digits)"
    );
    assert!(matches!(
        store.record_frame(JobId(9), 0, "x", SHA_A, 0),
        Err(JobStoreError::NoSuchJob { .. })
    ));
    assert!(store.frames_done(JobId(9)).unwrap().is_empty());
    let err = store.create_job("j", "s", 1, "", u64::MAX).unwrap_err();
    assert!(err.to_string().contains("out of range"), "{err}");
}

#[test]
fn unfinished_jobs_and_frames_survive_a_restart() {
    let dir = TempDir::new("restart");
    let path = dir.join("jobs.sqlite");
    let (a, b, c) = {
        let store = JobStore::open(&path).unwrap();
        let a = store.create_job("a", "spec a", 4, "out/1", 100).unwrap();
        let b = store.create_job("b", "spec b", 2, "out/2", 200).unwrap();
        let c = store.create_job("c", "spec c", 1, "out/3", 300).unwrap();
        store.set_state(a, JobState::Running, None, 110).unwrap();
        assert_eq!(store.bump_epoch(a, 111).unwrap(), 1);
        for frame in [0, 2, 3] {
            assert!(store.record_frame(a, frame, "f.png", SHA_A, 120).unwrap());
        }
        store.record_frame(c, 0, "f.png", SHA_A, 310).unwrap();
        store.set_state(c, JobState::Finished, None, 320).unwrap();
        store.add_event(a, "worker_lost", "worker 1", 130).unwrap();
        (a, b, c)
        // The store is dropped here, as when the coordinator stops.
    };
    let store = JobStore::open(&path).unwrap();
    let unfinished: Vec<(JobId, JobState)> = store
        .unfinished_jobs()
        .unwrap()
        .iter()
        .map(|j| (j.id, j.state))
        .collect();
    assert_eq!(
        unfinished,
        [(a, JobState::Running), (b, JobState::Queued)],
        "oldest first"
    );
    assert_eq!(store.frames_done(a).unwrap(), BTreeSet::from([0, 2, 3]));
    assert_eq!(store.get_job(a).unwrap().unwrap().epoch, 1);
    assert_eq!(store.get_job(c).unwrap().unwrap().state, JobState::Finished);
    assert_eq!(store.events(a).unwrap().len(), 1);
    // Frames written before the restart are not recorded twice...
    assert!(!store.record_frame(a, 2, "f.png", SHA_A, 500).unwrap());
    // ...and the missing one is recorded once.
    assert!(store.record_frame(a, 1, "f.png", SHA_A, 500).unwrap());
    assert_eq!(store.frames_done(a).unwrap().len(), 4);
    // Ids are not reused.
    assert_eq!(store.create_job("d", "s", 1, "", 600).unwrap(), JobId(4));
    store.check_integrity().unwrap();
    let mode: String = store
        .conn
        .query_row("PRAGMA journal_mode", [], |r| r.get(0))
        .unwrap();
    assert_eq!(mode, "wal");
}

#[test]
fn two_connections_to_one_file_do_not_corrupt_it() {
    let dir = TempDir::new("concurrent");
    let path = dir.join("jobs.sqlite");
    let shared = {
        let store = JobStore::open(&path).unwrap();
        store.create_job("shared", "s", 200, "", 0).unwrap()
    };
    let newly: Vec<(u32, Vec<JobId>)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..2)
            .map(|t| {
                let path = path.clone();
                scope.spawn(move || {
                    let store = JobStore::open(&path).unwrap();
                    let mut newly = 0;
                    let mut own = Vec::new();
                    for i in 0..200u32 {
                        // Both connections race to record every frame.
                        if store.record_frame(shared, i, "f.png", SHA_A, 1).unwrap() {
                            newly += 1;
                        }
                        if i % 20 == 0 {
                            let id = store
                                .create_job(&format!("t{t}-{i}"), "s", 1, "", 2)
                                .unwrap();
                            store.bump_epoch(shared, 3).unwrap();
                            store
                                .add_event(shared, "epoch", &format!("from {t}"), 4)
                                .unwrap();
                            own.push(id);
                        }
                    }
                    (newly, own)
                })
            })
            .collect();
        workers.into_iter().map(|w| w.join().unwrap()).collect()
    });
    let store = JobStore::open(&path).unwrap();
    store.check_integrity().unwrap();
    // Every frame was newly recorded by exactly one connection.
    assert_eq!(newly.iter().map(|(n, _)| n).sum::<u32>(), 200);
    assert_eq!(store.frames_done(shared).unwrap().len(), 200);
    let mut ids: Vec<JobId> = newly.iter().flat_map(|(_, own)| own.clone()).collect();
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), 20, "no id handed out twice");
    assert_eq!(store.list_jobs().unwrap().len(), 21);
    assert_eq!(store.get_job(shared).unwrap().unwrap().epoch, 20);
    assert_eq!(store.events(shared).unwrap().len(), 20);
}

#[test]
fn refuses_files_that_are_not_job_stores() {
    let dir = TempDir::new("corrupt");
    let text = dir.join("notes.txt");
    std::fs::write(
        &text,
        "this is not a database, only some text that is long enough\n".repeat(20),
    )
    .unwrap();
    let err = JobStore::open(&text).unwrap_err();
    assert!(matches!(err, JobStoreError::NotADatabase { .. }), "{err:?}");
    assert_eq!(
        err.to_string(),
        format!(
            "job store {}: setting journal_mode = WAL: the file is not an SQLite database (it is corrupt, or some other kind of file)",
            text.display()
        )
    );

    // A database whose header was overwritten.
    let good = dir.join("good.sqlite");
    drop(JobStore::open(&good).unwrap());
    let mut bytes = std::fs::read(&good).unwrap();
    bytes[..16].copy_from_slice(b"garbage garbage!");
    std::fs::write(&good, bytes).unwrap();
    let _ = std::fs::remove_file(dir.join("good.sqlite-wal"));
    let _ = std::fs::remove_file(dir.join("good.sqlite-shm"));
    let err = JobStore::open(&good).unwrap_err();
    assert!(matches!(err, JobStoreError::NotADatabase { .. }), "{err:?}");
    assert!(
        err.to_string().contains(&good.display().to_string()),
        "{err}"
    );

    // Someone else's SQLite database.
    let foreign = dir.join("foreign.sqlite");
    {
        let conn = Connection::open(&foreign).unwrap();
        conn.execute_batch("CREATE TABLE photos (id INTEGER); CREATE TABLE tags (t TEXT);")
            .unwrap();
    }
    let err = JobStore::open(&foreign).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "job store {}: not a paravol job store: it has tables (photos, tags) but no schema_version",
            foreign.display()
        )
    );

    // A job store from a newer build.
    let newer = dir.join("newer.sqlite");
    drop(JobStore::open(&newer).unwrap());
    {
        let conn = Connection::open(&newer).unwrap();
        conn.execute("UPDATE schema_version SET version = 99", [])
            .unwrap();
    }
    let err = JobStore::open(&newer).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "job store {}: schema version 99 is newer than the version 3 this build knows; upgrade paravol",
            newer.display()
        )
    );

    // A directory that does not exist.
    let missing = dir.join("no/such/dir/jobs.sqlite");
    let err = JobStore::open(&missing).unwrap_err();
    assert!(
        err.to_string().starts_with(&format!(
            "job store {}: opening the database",
            missing.display()
        )),
        "{err}"
    );
}

#[test]
fn corrupt_rows_are_errors_not_panics() {
    let store = JobStore::open_in_memory().unwrap();
    let id = store.create_job("j", "s", 2, "", 0).unwrap();
    // Bypass the CHECK constraints the way a hand edit could.
    store
        .conn
        .execute_batch("PRAGMA ignore_check_constraints = ON")
        .unwrap();
    store
        .conn
        .execute(
            "UPDATE jobs SET state = 'paused', frames_total = -1 WHERE id = ?1",
            [id.0 as i64],
        )
        .unwrap();
    let err = store.get_job(id).unwrap_err();
    assert!(
        err.to_string()
            .starts_with("job store (in memory): reading job 1: "),
        "{err}"
    );
    assert!(store.list_jobs().is_err());
}
