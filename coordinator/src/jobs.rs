//! The job store: jobs, their finished frames and their history in one
//! SQLite database, so a restarted coordinator resumes where it stopped.
//!
//! Tables: `jobs` (one row per submitted job), `frames` (one row per frame
//! written, keyed by `(job_id, frame)`), `events` (a history: worker lost,
//! epoch change, resumed, ...) and `schema_version` (one row; later versions
//! migrate from it).
//!
//! Invariants:
//! - a frame is recorded at most once: `record_frame` keeps the first row and
//!   reports a repeat as `false`, so across coordinator restarts and racing
//!   connections no frame is lost or counted twice;
//! - a finished, failed or cancelled job never changes state again;
//! - time comes in as an argument (`now_ms`, milliseconds since the Unix
//!   epoch); nothing here reads a clock;
//! - every write runs in an `IMMEDIATE` transaction, and file databases use
//!   WAL with `synchronous=NORMAL`, so concurrent connections to one file
//!   serialise their writes instead of corrupting it;
//! - every error names the database file and the operation.
//!
//! All calls are synchronous; async callers wrap them in `spawn_blocking`.

use std::collections::BTreeSet;
use std::fmt;
use std::path::Path;
use std::time::Duration;

use rusqlite::types::{Assign, FromSql, FromSqlError, FromSqlResult, ToSql, ValueRef};
use rusqlite::{
    Connection, ErrorCode, OpenFlags, OptionalExtension, Row, Transaction, TransactionBehavior,
    params,
};
use serde::{Deserialize, Serialize};

/// Identifies a job; never reused within one database.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct JobId(pub u64);

impl fmt::Display for JobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "job {}", self.0)
    }
}

/// Where a job is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    /// Accepted, not started.
    Queued,
    /// Being rendered.
    Running,
    /// Every frame written (terminal).
    Finished,
    /// Stopped by an error (terminal).
    Failed,
    /// Stopped by a user (terminal).
    Cancelled,
}

impl JobState {
    /// Every state.
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Finished,
        JobState::Failed,
        JobState::Cancelled,
    ];

    /// The lowercase name stored in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Finished => "finished",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Parses a lowercase name.
    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|state| state.as_str() == s)
    }

    /// True for finished, failed and cancelled.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Finished | JobState::Failed | JobState::Cancelled
        )
    }

    /// Whether a job in this state may be set to `next`: a queued or running
    /// job may go anywhere (a running job goes back to queued when the
    /// coordinator restarts without workers); a terminal state is final,
    /// though setting it again is a harmless no-op.
    pub fn can_become(self, next: JobState) -> bool {
        !self.is_terminal() || self == next
    }
}

impl fmt::Display for JobState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl ToSql for JobState {
    fn to_sql(&self, a: Assign<'_>) -> rusqlite::Result<()> {
        self.as_str().to_sql(a)
    }
}

impl FromSql for JobState {
    fn column_result(value: ValueRef<'_>) -> FromSqlResult<JobState> {
        let text = value.as_str()?;
        JobState::parse(text)
            .ok_or_else(|| FromSqlError::Other(format!("unknown job state {text:?}").into()))
    }
}

/// One row of `jobs`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct JobRow {
    /// The job.
    pub id: JobId,
    /// Its name.
    pub name: String,
    /// The spec it was submitted with (canonical TOML).
    pub spec_toml: String,
    /// Its state.
    pub state: JobState,
    /// Frames it has in all.
    pub frames_total: u32,
    /// Assignment epoch: bumped whenever the tiles are dealt anew.
    pub epoch: u64,
    /// Where its frames go.
    pub out_dir: String,
    /// Why it failed, if it did.
    pub error: Option<String>,
    /// When it was created, ms since the Unix epoch.
    pub created_ms: u64,
    /// When its row last changed, ms since the Unix epoch.
    pub updated_ms: u64,
}

/// One row of `events`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EventRow {
    /// Event number, increasing in the order events were added.
    pub id: u64,
    /// The job.
    pub job_id: JobId,
    /// When, ms since the Unix epoch.
    pub at_ms: u64,
    /// What kind (`worker_lost`, `epoch`, `resumed`, ...).
    pub kind: String,
    /// Free text.
    pub detail: String,
}

/// Errors of the job store. Each names the database file and the operation.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// SQLite refused an operation.
    #[error("job store {file}: {operation}: {source}")]
    Sqlite {
        /// The database file.
        file: String,
        /// What was being done.
        operation: String,
        /// SQLite's error.
        #[source]
        source: rusqlite::Error,
    },
    /// The file is not an SQLite database.
    #[error(
        "job store {file}: {operation}: the file is not an SQLite database (it is corrupt, or some other kind of file)"
    )]
    NotADatabase {
        /// The database file.
        file: String,
        /// What was being done.
        operation: String,
    },
    /// An SQLite database, but not one this program made.
    #[error("job store {file}: not a paravol job store: {reason}")]
    Foreign {
        /// The database file.
        file: String,
        /// Why not.
        reason: String,
    },
    /// The database was written by a newer version.
    #[error(
        "job store {file}: schema version {found} is newer than the version {supported} this build knows; upgrade paravol"
    )]
    NewerSchema {
        /// The database file.
        file: String,
        /// The version in the file.
        found: i64,
        /// The newest version this build knows.
        supported: i64,
    },
    /// No job has this id.
    #[error("job store {file}: {operation}: there is no {id}")]
    NoSuchJob {
        /// The database file.
        file: String,
        /// What was being done.
        operation: String,
        /// The id asked for.
        id: JobId,
    },
    /// The state change is not allowed.
    #[error("job store {file}: setting the state of {id}: a {from} job cannot become {to}")]
    BadTransition {
        /// The database file.
        file: String,
        /// The job.
        id: JobId,
        /// Its state.
        from: JobState,
        /// The state asked for.
        to: JobState,
    },
    /// The frame number is past the job's last frame.
    #[error(
        "job store {file}: recording frame {frame} of {id}: the job has {frames_total} frames (0 to {})",
        frames_total.saturating_sub(1)
    )]
    FrameOutOfRange {
        /// The database file.
        file: String,
        /// The job.
        id: JobId,
        /// The frame asked for.
        frame: u32,
        /// Frames the job has.
        frames_total: u32,
    },
    /// An argument cannot be stored.
    #[error("job store {file}: {operation}: {reason}")]
    Invalid {
        /// The database file.
        file: String,
        /// What was being done.
        operation: String,
        /// What is wrong.
        reason: String,
    },
}

/// The schema version this build writes.
pub const SCHEMA_VERSION: i64 = MIGRATIONS.len() as i64;

/// The jobs, frames and events of one coordinator, in SQLite.
#[derive(Debug)]
pub struct JobStore {
    conn: Connection,
    file: String,
}

impl JobStore {
    /// Opens (creating if absent) the database at `path`, in WAL mode, and
    /// creates or migrates its schema.
    pub fn open(path: impl AsRef<Path>) -> Result<JobStore, StoreError> {
        let path = path.as_ref();
        let file = path.display().to_string();
        // No URI flag: a file name is only ever a file name.
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE
            | OpenFlags::SQLITE_OPEN_CREATE
            | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = Connection::open_with_flags(path, flags)
            .map_err(|e| sqlite_error(&file, "opening the database", e))?;
        let store = JobStore { conn, file };
        store.configure(true)?;
        store.migrate()?;
        Ok(store)
    }

    /// A private in-memory database (for tests).
    pub fn open_in_memory() -> Result<JobStore, StoreError> {
        let file = "(in memory)".to_string();
        let conn = Connection::open_in_memory()
            .map_err(|e| sqlite_error(&file, "opening the database", e))?;
        let store = JobStore { conn, file };
        store.configure(false)?;
        store.migrate()?;
        Ok(store)
    }

    /// The database file as shown in messages (`(in memory)` for an in-memory database).
    pub fn file(&self) -> &str {
        &self.file
    }

    /// Adds a queued job at epoch 0.
    pub fn create_job(
        &self,
        name: &str,
        spec_toml: &str,
        frames_total: u32,
        out_dir: &str,
        now_ms: u64,
    ) -> Result<JobId, StoreError> {
        let op = "creating a job";
        let now = self.time(op, now_ms)?;
        let tx = self.write(op)?;
        tx.execute(
            "INSERT INTO jobs (name, spec_toml, state, frames_total, epoch, out_dir, error, created_ms, updated_ms)
             VALUES (?1, ?2, ?3, ?4, 0, ?5, NULL, ?6, ?6)",
            params![name, spec_toml, JobState::Queued, frames_total, out_dir, now],
        )
        .map_err(|e| self.error(op, e))?;
        // AUTOINCREMENT rowids start at 1 and only grow.
        let id = JobId(tx.last_insert_rowid().unsigned_abs());
        self.commit(tx, op)?;
        Ok(id)
    }

    /// The job, or `None` if there is none with this id.
    pub fn get_job(&self, id: JobId) -> Result<Option<JobRow>, StoreError> {
        let op = format!("reading {id}");
        let key = self.key(&op, id)?;
        self.conn
            .query_row(
                &format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = ?1"),
                [key],
                job_row,
            )
            .optional()
            .map_err(|e| self.error(&op, e))
    }

    /// Every job, newest first.
    pub fn list_jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        self.jobs_where("listing the jobs", "1 ORDER BY id DESC")
    }

    /// Queued and running jobs, oldest first: what a restarted coordinator
    /// resumes.
    pub fn unfinished_jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        self.jobs_where(
            "listing the unfinished jobs",
            "state IN ('queued', 'running') ORDER BY id ASC",
        )
    }

    /// Sets a job's state and error text (`None` clears it). A terminal
    /// state is final (see [`JobState::can_become`]).
    pub fn set_state(
        &self,
        id: JobId,
        state: JobState,
        error: Option<&str>,
        now_ms: u64,
    ) -> Result<(), StoreError> {
        let op = format!("setting the state of {id}");
        let (key, now) = (self.key(&op, id)?, self.time(&op, now_ms)?);
        let tx = self.write(&op)?;
        let from: Option<JobState> = tx
            .query_row("SELECT state FROM jobs WHERE id = ?1", [key], |row| {
                row.get(0)
            })
            .optional()
            .map_err(|e| self.error(&op, e))?;
        let Some(from) = from else {
            return Err(self.no_such_job(&op, id));
        };
        if !from.can_become(state) {
            return Err(StoreError::BadTransition {
                file: self.file.clone(),
                id,
                from,
                to: state,
            });
        }
        tx.execute(
            "UPDATE jobs SET state = ?2, error = ?3, updated_ms = ?4 WHERE id = ?1",
            params![key, state, error, now],
        )
        .map_err(|e| self.error(&op, e))?;
        self.commit(tx, &op)
    }

    /// Increments a job's epoch and returns the new value.
    pub fn bump_epoch(&self, id: JobId, now_ms: u64) -> Result<u64, StoreError> {
        let op = format!("bumping the epoch of {id}");
        let (key, now) = (self.key(&op, id)?, self.time(&op, now_ms)?);
        let tx = self.write(&op)?;
        let epoch: Option<u64> = tx
            .query_row(
                "UPDATE jobs SET epoch = epoch + 1, updated_ms = ?2 WHERE id = ?1 RETURNING epoch",
                params![key, now],
                |row| get_u64(row, 0),
            )
            .optional()
            .map_err(|e| self.error(&op, e))?;
        let Some(epoch) = epoch else {
            return Err(self.no_such_job(&op, id));
        };
        self.commit(tx, &op)?;
        Ok(epoch)
    }

    /// Records that `frame` of job `id` was written to `path` with checksum
    /// `sha256` (64 hex digits). Returns `true` if this recorded it, `false`
    /// if it was already recorded, in which case the first row is kept.
    pub fn record_frame(
        &self,
        id: JobId,
        frame: u32,
        path: &str,
        sha256: &str,
        now_ms: u64,
    ) -> Result<bool, StoreError> {
        let op = format!("recording frame {frame} of {id}");
        let (key, now) = (self.key(&op, id)?, self.time(&op, now_ms)?);
        if sha256.len() != 64 || !sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(self.invalid(
                &op,
                format!("the checksum {sha256:?} is not a SHA-256 (64 hex digits)"),
            ));
        }
        let tx = self.write(&op)?;
        let total: Option<u32> = tx
            .query_row(
                "SELECT frames_total FROM jobs WHERE id = ?1",
                [key],
                |row| row.get(0),
            )
            .optional()
            .map_err(|e| self.error(&op, e))?;
        let Some(frames_total) = total else {
            return Err(self.no_such_job(&op, id));
        };
        if frame >= frames_total {
            return Err(StoreError::FrameOutOfRange {
                file: self.file.clone(),
                id,
                frame,
                frames_total,
            });
        }
        let inserted = tx
            .execute(
                "INSERT INTO frames (job_id, frame, path, sha256, completed_ms)
                 VALUES (?1, ?2, ?3, ?4, ?5)
                 ON CONFLICT (job_id, frame) DO NOTHING",
                params![key, frame, path, sha256, now],
            )
            .map_err(|e| self.error(&op, e))?
            == 1;
        if inserted {
            tx.execute(
                "UPDATE jobs SET updated_ms = ?2 WHERE id = ?1",
                params![key, now],
            )
            .map_err(|e| self.error(&op, e))?;
        } else {
            let first: String = tx
                .query_row(
                    "SELECT sha256 FROM frames WHERE job_id = ?1 AND frame = ?2",
                    params![key, frame],
                    |row| row.get(0),
                )
                .map_err(|e| self.error(&op, e))?;
            if !first.eq_ignore_ascii_case(sha256) {
                // Frames are bit-identical by design; a different checksum
                // means a determinism bug, worth a loud note.
                tracing::warn!(job = id.0, frame, first = %first, again = %sha256,
                    "a frame was written again with a different checksum; the first is kept");
            }
        }
        self.commit(tx, &op)?;
        Ok(inserted)
    }

    /// The frames of job `id` recorded so far (empty for an unknown job).
    pub fn frames_done(&self, id: JobId) -> Result<BTreeSet<u32>, StoreError> {
        let op = format!("reading the frames of {id}");
        let key = self.key(&op, id)?;
        let mut stmt = self
            .conn
            .prepare_cached("SELECT frame FROM frames WHERE job_id = ?1")
            .map_err(|e| self.error(&op, e))?;
        let frames = stmt
            .query_map([key], |row| row.get::<_, u32>(0))
            .map_err(|e| self.error(&op, e))?
            .collect::<Result<BTreeSet<u32>, _>>()
            .map_err(|e| self.error(&op, e))?;
        Ok(frames)
    }

    /// Adds an event to job `id`'s history.
    pub fn add_event(
        &self,
        id: JobId,
        kind: &str,
        detail: &str,
        now_ms: u64,
    ) -> Result<(), StoreError> {
        let op = format!("adding a {kind:?} event to {id}");
        let (key, now) = (self.key(&op, id)?, self.time(&op, now_ms)?);
        let tx = self.write(&op)?;
        let exists = tx
            .query_row("SELECT 1 FROM jobs WHERE id = ?1", [key], |_| Ok(()))
            .optional()
            .map_err(|e| self.error(&op, e))?
            .is_some();
        if !exists {
            return Err(self.no_such_job(&op, id));
        }
        tx.execute(
            "INSERT INTO events (job_id, at_ms, kind, detail) VALUES (?1, ?2, ?3, ?4)",
            params![key, now, kind, detail],
        )
        .map_err(|e| self.error(&op, e))?;
        self.commit(tx, &op)
    }

    /// Job `id`'s history, oldest first (empty for an unknown job).
    pub fn events(&self, id: JobId) -> Result<Vec<EventRow>, StoreError> {
        let op = format!("reading the events of {id}");
        let key = self.key(&op, id)?;
        let mut stmt = self
            .conn
            .prepare_cached(
                "SELECT id, job_id, at_ms, kind, detail FROM events WHERE job_id = ?1 ORDER BY id",
            )
            .map_err(|e| self.error(&op, e))?;
        let rows = stmt
            .query_map([key], |row| {
                Ok(EventRow {
                    id: get_u64(row, 0)?,
                    job_id: JobId(get_u64(row, 1)?),
                    at_ms: get_u64(row, 2)?,
                    kind: row.get(3)?,
                    detail: row.get(4)?,
                })
            })
            .map_err(|e| self.error(&op, e))?
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| self.error(&op, e))?;
        Ok(rows)
    }

    /// Runs SQLite's full integrity check.
    pub fn check_integrity(&self) -> Result<(), StoreError> {
        let op = "checking integrity";
        let mut stmt = self
            .conn
            .prepare("PRAGMA integrity_check")
            .map_err(|e| self.error(op, e))?;
        let problems = stmt
            .query_map([], |row| row.get::<_, String>(0))
            .map_err(|e| self.error(op, e))?
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| self.error(op, e))?;
        if problems != ["ok"] {
            return Err(self.invalid(op, problems.join("; ")));
        }
        Ok(())
    }

    /// Connection settings: WAL and `synchronous=NORMAL` for files, foreign
    /// keys, and a busy timeout so concurrent writers wait for each other.
    fn configure(&self, file: bool) -> Result<(), StoreError> {
        let op = "configuring the connection";
        self.conn
            .busy_timeout(BUSY_TIMEOUT)
            .map_err(|e| self.error(op, e))?;
        if file {
            let mode: String = self
                .conn
                .query_row("PRAGMA journal_mode = WAL", [], |row| row.get(0))
                .map_err(|e| self.error("setting journal_mode = WAL", e))?;
            if !mode.eq_ignore_ascii_case("wal") {
                tracing::warn!(file = %self.file, mode = %mode,
                    "the job store could not use WAL; concurrent readers will wait for writers");
            }
            self.conn
                .execute_batch("PRAGMA synchronous = NORMAL")
                .map_err(|e| self.error("setting synchronous = NORMAL", e))?;
        }
        self.conn
            .execute_batch("PRAGMA foreign_keys = ON")
            .map_err(|e| self.error("enabling foreign keys", e))
    }

    /// Creates the schema in an empty database, or migrates an older one.
    fn migrate(&self) -> Result<(), StoreError> {
        let op = "reading the schema version";
        let tx = self.write(op)?;
        let has_version: bool = tx
            .query_row(
                "SELECT EXISTS (SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_version')",
                [],
                |row| row.get(0),
            )
            .map_err(|e| self.error(op, e))?;
        let version: i64 = if has_version {
            let version: Option<i64> = tx
                .query_row("SELECT version FROM schema_version", [], |row| row.get(0))
                .optional()
                .map_err(|e| self.error(op, e))?;
            version.ok_or_else(|| StoreError::Foreign {
                file: self.file.clone(),
                reason: "its schema_version table is empty".into(),
            })?
        } else {
            let tables: Vec<String> = {
                let mut stmt = tx
                    .prepare(
                        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name",
                    )
                    .map_err(|e| self.error(op, e))?;
                stmt.query_map([], |row| row.get(0))
                    .map_err(|e| self.error(op, e))?
                    .collect::<Result<_, _>>()
                    .map_err(|e| self.error(op, e))?
            };
            if !tables.is_empty() {
                return Err(StoreError::Foreign {
                    file: self.file.clone(),
                    reason: format!(
                        "it has tables ({}) but no schema_version",
                        tables.join(", ")
                    ),
                });
            }
            tx.execute_batch(
                "CREATE TABLE schema_version (version INTEGER NOT NULL);
                 INSERT INTO schema_version (version) VALUES (0);",
            )
            .map_err(|e| self.error("creating the schema", e))?;
            0
        };
        if version > SCHEMA_VERSION {
            return Err(StoreError::NewerSchema {
                file: self.file.clone(),
                found: version,
                supported: SCHEMA_VERSION,
            });
        }
        if version < 0 {
            return Err(StoreError::Foreign {
                file: self.file.clone(),
                reason: format!("schema version {version} is negative"),
            });
        }
        for (step, sql) in MIGRATIONS.iter().enumerate().skip(version as usize) {
            let to = step as i64 + 1;
            let op = format!("migrating the schema to version {to}");
            tx.execute_batch(sql).map_err(|e| self.error(&op, e))?;
            tx.execute("UPDATE schema_version SET version = ?1", [to])
                .map_err(|e| self.error(&op, e))?;
            tracing::info!(file = %self.file, version = to, "job store schema migrated");
        }
        self.commit(tx, "creating the schema")
    }

    fn jobs_where(&self, op: &str, condition: &str) -> Result<Vec<JobRow>, StoreError> {
        let mut stmt = self
            .conn
            .prepare_cached(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE {condition}"))
            .map_err(|e| self.error(op, e))?;
        let rows = stmt
            .query_map([], job_row)
            .map_err(|e| self.error(op, e))?
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| self.error(op, e))?;
        Ok(rows)
    }

    /// Starts a write transaction that takes the write lock at once, so two
    /// connections never deadlock upgrading read locks.
    fn write(&self, op: &str) -> Result<Transaction<'_>, StoreError> {
        Transaction::new_unchecked(&self.conn, TransactionBehavior::Immediate)
            .map_err(|e| self.error(op, e))
    }

    fn commit(&self, tx: Transaction<'_>, op: &str) -> Result<(), StoreError> {
        tx.commit().map_err(|e| self.error(op, e))
    }

    fn error(&self, op: &str, e: rusqlite::Error) -> StoreError {
        sqlite_error(&self.file, op, e)
    }

    fn invalid(&self, op: &str, reason: String) -> StoreError {
        StoreError::Invalid {
            file: self.file.clone(),
            operation: op.to_string(),
            reason,
        }
    }

    fn no_such_job(&self, op: &str, id: JobId) -> StoreError {
        StoreError::NoSuchJob {
            file: self.file.clone(),
            operation: op.to_string(),
            id,
        }
    }

    /// A job id as SQLite's signed integer.
    fn key(&self, op: &str, id: JobId) -> Result<i64, StoreError> {
        i64::try_from(id.0).map_err(|_| self.no_such_job(op, id))
    }

    /// A time as SQLite's signed integer.
    fn time(&self, op: &str, now_ms: u64) -> Result<i64, StoreError> {
        i64::try_from(now_ms)
            .map_err(|_| self.invalid(op, format!("the time {now_ms} ms is out of range")))
    }
}

/// How long a connection waits for another's write lock.
const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// The schema, one step per version: step `i` takes version `i` to `i + 1`.
/// Never edit a released step; add a new one.
const MIGRATIONS: &[&str] = &[
    // Version 1.
    "CREATE TABLE jobs (
         id INTEGER PRIMARY KEY AUTOINCREMENT,
         name TEXT NOT NULL,
         spec_toml TEXT NOT NULL,
         state TEXT NOT NULL
             CHECK (state IN ('queued', 'running', 'finished', 'failed', 'cancelled')),
         frames_total INTEGER NOT NULL CHECK (frames_total >= 0),
         epoch INTEGER NOT NULL DEFAULT 0 CHECK (epoch >= 0),
         out_dir TEXT NOT NULL,
         error TEXT,
         created_ms INTEGER NOT NULL,
         updated_ms INTEGER NOT NULL
     );
     CREATE INDEX jobs_by_state ON jobs (state);
     CREATE TABLE frames (
         job_id INTEGER NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
         frame INTEGER NOT NULL CHECK (frame >= 0),
         path TEXT NOT NULL,
         sha256 TEXT NOT NULL,
         completed_ms INTEGER NOT NULL,
         PRIMARY KEY (job_id, frame)
     ) WITHOUT ROWID;
     CREATE TABLE events (
         id INTEGER PRIMARY KEY AUTOINCREMENT,
         job_id INTEGER NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
         at_ms INTEGER NOT NULL,
         kind TEXT NOT NULL,
         detail TEXT NOT NULL
     );
     CREATE INDEX events_by_job ON events (job_id, id);",
];

const JOB_COLUMNS: &str =
    "id, name, spec_toml, state, frames_total, epoch, out_dir, error, created_ms, updated_ms";

/// A `jobs` row in [`JOB_COLUMNS`] order; out-of-range values are errors.
fn job_row(row: &Row<'_>) -> rusqlite::Result<JobRow> {
    Ok(JobRow {
        id: JobId(get_u64(row, 0)?),
        name: row.get(1)?,
        spec_toml: row.get(2)?,
        state: row.get(3)?,
        frames_total: row.get(4)?,
        epoch: get_u64(row, 5)?,
        out_dir: row.get(6)?,
        error: row.get(7)?,
        created_ms: get_u64(row, 8)?,
        updated_ms: get_u64(row, 9)?,
    })
}

/// A non-negative integer column (rusqlite reads `u64` only with a feature
/// this workspace does not enable).
fn get_u64(row: &Row<'_>, idx: usize) -> rusqlite::Result<u64> {
    let value: i64 = row.get(idx)?;
    u64::try_from(value).map_err(|_| rusqlite::Error::IntegralValueOutOfRange(idx, value))
}

fn sqlite_error(file: &str, op: &str, e: rusqlite::Error) -> StoreError {
    if let rusqlite::Error::SqliteFailure(failure, _) = &e
        && failure.code == ErrorCode::NotADatabase
    {
        return StoreError::NotADatabase {
            file: file.to_string(),
            operation: op.to_string(),
        };
    }
    StoreError::Sqlite {
        file: file.to_string(),
        operation: op.to_string(),
        source: e,
    }
}

#[cfg(test)]
mod tests {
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
            matches!(err, StoreError::NoSuchJob { id: JobId(42), .. }),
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
            Err(StoreError::NoSuchJob { .. })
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
            Err(StoreError::NoSuchJob { .. })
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
        assert!(matches!(err, StoreError::NotADatabase { .. }), "{err:?}");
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
        assert!(matches!(err, StoreError::NotADatabase { .. }), "{err:?}");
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
                "job store {}: schema version 99 is newer than the version 1 this build knows; upgrade paravol",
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
}
