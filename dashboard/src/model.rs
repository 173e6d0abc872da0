//! The dashboard's own domain types and the [`Backend`] trait it reads them
//! through.
//!
//! These are plain data, free of protobuf and of any daemon's internals, so
//! the coordinator (or a worker, or a test double) adapts its state to them
//! in one place. Invariants: ids are the daemon's ids unchanged; every time
//! is milliseconds since the Unix epoch; the traffic matrix holds cumulative
//! counters, never rates (rates are derived in `view`).

use serde::Serialize;

/// A job id, as the coordinator numbers jobs.
pub type JobId = u64;

/// A worker id (the node id in job plans).
pub type WorkerId = u32;

/// Where a job is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    /// Accepted, not started.
    Queued,
    /// Being rendered.
    Running,
    /// Every frame written.
    Finished,
    /// Stopped by an error.
    Failed,
    /// Stopped by a user.
    Cancelled,
}

impl JobState {
    /// Whether the job can still change (and so be cancelled).
    pub fn is_active(self) -> bool {
        matches!(self, JobState::Queued | JobState::Running)
    }
}

/// One job as the page shows it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JobView {
    /// The job.
    pub id: JobId,
    /// Its name.
    pub name: String,
    /// Its state.
    pub state: JobState,
    /// Frames written so far.
    pub frames_done: u32,
    /// Frames in all.
    pub frames_total: u32,
    /// When rendering started (None while queued).
    pub started_unix_ms: Option<u64>,
    /// When it reached a terminal state.
    pub finished_unix_ms: Option<u64>,
    /// Why it failed, if it did.
    pub failure: Option<String>,
}

/// Whether a worker is taking work.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum WorkerState {
    /// Registered, its assignment stream not yet open.
    Joining,
    /// Registered and waiting for work.
    Idle,
    /// Rendering a job.
    Busy,
}

/// One worker as the page shows it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WorkerView {
    /// The worker.
    pub id: WorkerId,
    /// Its display name.
    pub name: String,
    /// Its state.
    pub state: WorkerState,
    /// Rendering threads.
    pub threads: u32,
    /// Cell-cache hits (cumulative).
    pub cache_hits: u64,
    /// Cell-cache misses (cumulative).
    pub cache_misses: u64,
    /// Cells evicted from the cache (cumulative).
    pub cache_evictions: u64,
    /// Share of its working time spent waiting for cells, in [0, 1].
    pub blocked_share: f64,
    /// Cells processed (ray segments marched through a cell), cumulative;
    /// the page shows the rate.
    pub cells_done: u64,
    /// The paravol version it registered with (its own, not the
    /// coordinator's).
    pub version: String,
    /// Peer messages it refused (protocol errors of its epoch, and its
    /// gate's and router's refusals since it started).
    pub refused: u64,
}

/// The worker × worker byte counters: `bytes[i][j]` is what `workers[i]`
/// has sent to `workers[j]` since `since_unix_ms`.
#[derive(Clone, Debug, PartialEq, Eq, Default, Serialize)]
pub struct TrafficMatrix {
    /// When the counters started (for an average rate before a second sample).
    pub since_unix_ms: u64,
    /// When the counters were read.
    pub at_unix_ms: u64,
    /// Row and column order.
    pub workers: Vec<WorkerId>,
    /// Cumulative bytes, row = sender, column = receiver.
    pub bytes: Vec<Vec<u64>>,
}

/// The algorithm of a run of consecutive phases of a job (that share it and
/// its reason) and why the planner picked it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct PhaseView {
    /// The job.
    pub job: JobId,
    /// First phase of the run, from 0.
    pub first_phase: u32,
    /// Last phase of the run (equal to `first_phase` for a single phase).
    pub last_phase: u32,
    /// Frames the run renders.
    pub frames: u32,
    /// The algorithm (`rayfront`, `activeray`, `cellflow`).
    pub algorithm: String,
    /// Why it was chosen, in a sentence.
    pub reason: String,
}

/// Everything the page shows at one instant.
#[derive(Clone, Debug, PartialEq, Default, Serialize)]
pub struct Snapshot {
    /// When it was taken.
    pub at_unix_ms: u64,
    /// Jobs, newest first.
    pub jobs: Vec<JobView>,
    /// Live workers.
    pub workers: Vec<WorkerView>,
    /// Cell traffic between workers.
    pub traffic: TrafficMatrix,
    /// Per-phase algorithms of the jobs shown.
    pub phases: Vec<PhaseView>,
}

/// Why a cancel or a submission was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ActionError {
    /// The token is missing or wrong.
    #[error("the token is missing or wrong")]
    Unauthorized,
    /// No such job.
    #[error("no job {0}")]
    NoSuchJob(JobId),
    /// The input is invalid; `field` names where (`camera.frames`,
    /// `line 3`, …) and `reason` says why.
    #[error("{field}: {reason}")]
    Invalid {
        /// The field (or place) at fault.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The daemon failed on its side.
    #[error("internal error: {0}")]
    Internal(String),
}

/// What the dashboard needs from a daemon.
///
/// The router calls every method on a blocking thread
/// (`tokio::task::spawn_blocking`), so an implementation may take a
/// `std::sync::Mutex`, call `tokio::sync::Mutex::blocking_lock`, or read
/// SQLite and files; it should still return within milliseconds.
pub trait Backend: Send + Sync + 'static {
    /// The current state.
    fn snapshot(&self) -> Snapshot;

    /// Frame `frame` of `job` as PNG bytes, if it has been written.
    fn frame_png(&self, job: JobId, frame: u32) -> Option<Vec<u8>>;

    /// Up to `n` of the job's finished frames, newest first.
    fn latest_frames(&self, job: JobId, n: usize) -> Vec<u32>;

    /// Cancels a job; returns its state afterwards (a terminal job stays as
    /// it was, and that is not an error).
    fn cancel(&self, job: JobId, token: &str) -> Result<JobState, ActionError>;

    /// Submits a job from its TOML, with the same validation as the CLI's
    /// `submit`; returns the new job's id.
    fn submit(&self, toml: &str, token: &str) -> Result<JobId, ActionError>;

    /// Whether a request carrying `token` (None: no token) may read. A
    /// daemon without a read token returns true for every request. Use
    /// [`crate::tokens_match`] to compare.
    fn authorize_read(&self, token: Option<&str>) -> bool;

    /// A signal that ticks when the state changes, so the page updates at
    /// once rather than at the next half-second poll. None: poll only.
    fn changes(&self) -> Option<tokio::sync::watch::Receiver<()>> {
        None
    }
}
