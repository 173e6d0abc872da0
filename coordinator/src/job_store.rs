//! The job store: jobs, their finished frames and their history in one
//! SQLite database, so a restarted coordinator resumes where it stopped.
//!
//! Tables: `jobs` (one row per submitted job), `frames` (one row per frame
//! written, keyed by `(job_id, frame)`), `events` (a history: worker lost,
//! epoch change, resumed, ...), `workers` (one row per registration: its
//! never-reused id and its fencing token; see `workers`) and
//! `schema_version` (one row; later versions migrate from it).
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
pub enum JobStoreError {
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
    pub fn open(path: impl AsRef<Path>) -> Result<JobStore, JobStoreError> {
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
    pub fn open_in_memory() -> Result<JobStore, JobStoreError> {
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
    ) -> Result<JobId, JobStoreError> {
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
    pub fn get_job(&self, id: JobId) -> Result<Option<JobRow>, JobStoreError> {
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
    pub fn list_jobs(&self) -> Result<Vec<JobRow>, JobStoreError> {
        self.jobs_where("listing the jobs", "1 ORDER BY id DESC")
    }

    /// Queued and running jobs, oldest first: what a restarted coordinator
    /// resumes.
    pub fn unfinished_jobs(&self) -> Result<Vec<JobRow>, JobStoreError> {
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
    ) -> Result<(), JobStoreError> {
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
            return Err(JobStoreError::BadTransition {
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
    pub fn bump_epoch(&self, id: JobId, now_ms: u64) -> Result<u64, JobStoreError> {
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
    ) -> Result<bool, JobStoreError> {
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
            return Err(JobStoreError::FrameOutOfRange {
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
    pub fn frames_done(&self, id: JobId) -> Result<BTreeSet<u32>, JobStoreError> {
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
    ) -> Result<(), JobStoreError> {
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
    pub fn events(&self, id: JobId) -> Result<Vec<EventRow>, JobStoreError> {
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
    pub fn check_integrity(&self) -> Result<(), JobStoreError> {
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
    fn configure(&self, file: bool) -> Result<(), JobStoreError> {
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
    fn migrate(&self) -> Result<(), JobStoreError> {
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
            version.ok_or_else(|| JobStoreError::Foreign {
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
                return Err(JobStoreError::Foreign {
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
            return Err(JobStoreError::NewerSchema {
                file: self.file.clone(),
                found: version,
                supported: SCHEMA_VERSION,
            });
        }
        if version < 0 {
            return Err(JobStoreError::Foreign {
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

    fn jobs_where(&self, op: &str, condition: &str) -> Result<Vec<JobRow>, JobStoreError> {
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
    fn write(&self, op: &str) -> Result<Transaction<'_>, JobStoreError> {
        Transaction::new_unchecked(&self.conn, TransactionBehavior::Immediate)
            .map_err(|e| self.error(op, e))
    }

    fn commit(&self, tx: Transaction<'_>, op: &str) -> Result<(), JobStoreError> {
        tx.commit().map_err(|e| self.error(op, e))
    }

    fn error(&self, op: &str, e: rusqlite::Error) -> JobStoreError {
        sqlite_error(&self.file, op, e)
    }

    fn invalid(&self, op: &str, reason: String) -> JobStoreError {
        JobStoreError::Invalid {
            file: self.file.clone(),
            operation: op.to_string(),
            reason,
        }
    }

    fn no_such_job(&self, op: &str, id: JobId) -> JobStoreError {
        JobStoreError::NoSuchJob {
            file: self.file.clone(),
            operation: op.to_string(),
            id,
        }
    }

    /// A job id as SQLite's signed integer.
    fn key(&self, op: &str, id: JobId) -> Result<i64, JobStoreError> {
        i64::try_from(id.0).map_err(|_| self.no_such_job(op, id))
    }

    /// A time as SQLite's signed integer.
    fn time(&self, op: &str, now_ms: u64) -> Result<i64, JobStoreError> {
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
    // Version 2: worker registrations, so ids are never reused across
    // restarts (AUTOINCREMENT never hands out a rowid twice) and each
    // registration's fencing token is on record.
    "CREATE TABLE workers (
         id INTEGER PRIMARY KEY AUTOINCREMENT,
         name TEXT NOT NULL,
         incarnation TEXT NOT NULL CHECK (length(incarnation) = 32),
         registered_ms INTEGER NOT NULL
     );",
    // Version 3: each registration's paravol version (`paravol workers`
    // shows each worker's own); older rows get the empty string.
    "ALTER TABLE workers ADD COLUMN version TEXT NOT NULL DEFAULT '';",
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

fn sqlite_error(file: &str, op: &str, e: rusqlite::Error) -> JobStoreError {
    if let rusqlite::Error::SqliteFailure(failure, _) = &e
        && failure.code == ErrorCode::NotADatabase
    {
        return JobStoreError::NotADatabase {
            file: file.to_string(),
            operation: op.to_string(),
        };
    }
    JobStoreError::Sqlite {
        file: file.to_string(),
        operation: op.to_string(),
        source: e,
    }
}

mod workers;

#[cfg(test)]
mod tests;
