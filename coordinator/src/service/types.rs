//! The service's domain types: what goes in and out of [`Service`]
//! (tiles, assignments, listings, file tasks) and its errors. The gRPC
//! adapter converts these to and from the wire; nothing here knows it.
//!
//! Invariant: plain data only, no wire or RPC types.

use std::path::PathBuf;
use std::sync::Arc;

use paravol_common::job::{ResolvedJob, Transport};
use paravol_daemon::counters::WorkerCounters;
use paravol_proto::PlanSummary;
use tokio::sync::mpsc;

use crate::job_store::{JobState, JobStoreError};
#[cfg(doc)]
use crate::service::Service;
use crate::service::assembly::{AssemblyError, Rgb8Frame};
use crate::service::epoch::Refused;
use crate::service::watch::StreamEnd;

/// Errors the service reports to callers (mapped to RPC codes in exactly
/// one function of the adapter).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    /// The job spec is invalid.
    #[error("{0}")]
    BadSpec(String),
    /// The token is missing or wrong.
    #[error("the submission token is missing or wrong")]
    Unauthorized,
    /// No such job.
    #[error("no job {0}")]
    NoSuchJob(u64),
    /// No such file of a job.
    #[error("job {job} has no file `{name}`")]
    NoSuchFile {
        /// The job.
        job: u64,
        /// The file asked for.
        name: String,
    },
    /// A worker is not registered (or its registration is stale).
    #[error("worker {0} is not registered; register again")]
    NotRegistered(u32),
    /// The job store failed.
    #[error(transparent)]
    Store(#[from] JobStoreError),
    /// The operating system gave no random fencing token.
    #[error("cannot draw a fencing token: {0}")]
    Random(String),
    /// The coordinator is ending the stream.
    #[error("the coordinator is shutting down; jobs resume when it restarts (paravol watch JOB)")]
    Ending(StreamEnd),
    /// The job's output directory cannot be made.
    #[error("creating {path}: {reason}")]
    OutDir {
        /// The directory.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

impl From<StreamEnd> for ServiceError {
    fn from(end: StreamEnd) -> ServiceError {
        ServiceError::Ending(end)
    }
}

/// Why a tile was refused (counted and logged by the adapter).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TileRefused {
    /// The sender is not a live registration.
    #[error("worker {0} is not a live registration")]
    NotLive(u32),
    /// No such job is running here.
    #[error("no job {0}")]
    NoSuchJob(u64),
    /// The job is not running (cancelled, failed, finished or queued).
    #[error("job {job} is {state}, not running")]
    NotRunning {
        /// The job.
        job: u64,
        /// Its state.
        state: JobState,
    },
    /// The epoch or frame does not want it.
    #[error(transparent)]
    Epoch(#[from] Refused),
    /// The pixels do not fit the layout.
    #[error(transparent)]
    Assembly(#[from] AssemblyError),
}

/// A finished tile from a worker.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TileResult {
    /// The job.
    pub job: u64,
    /// The epoch it was rendered in.
    pub epoch: u64,
    /// The sender.
    pub worker: u32,
    /// The sender's registration (its 128-bit fencing token).
    pub incarnation: u128,
    /// Job frame number.
    pub frame: u32,
    /// Region number (of the stripes or the tiles).
    pub tile: u32,
    /// A CellFlow stripe rather than a square tile.
    pub stripes: bool,
    /// f32 RGBA, zstd, as on the wire (decoded to the region's size only).
    pub pixels_zstd: Vec<u8>,
}

/// A worker of an epoch, as its peers reach it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Peer {
    /// Worker id (node id).
    pub worker: u32,
    /// gRPC cell service.
    pub grpc_addr: String,
    /// QUIC endpoint.
    pub quic_addr: String,
    /// Its QUIC certificate (DER).
    pub quic_cert: Vec<u8>,
}

/// An epoch for a worker to run.
#[derive(Debug, Clone, PartialEq)]
pub struct StartJob {
    /// The job.
    pub job: u64,
    /// The epoch.
    pub epoch: u64,
    /// The job as resolved, its dataset relative to the data root
    /// (`epoch::portable`).
    pub resolved: Arc<ResolvedJob>,
    /// The coordinator's plan of the epoch, in brief.
    pub plan: PlanSummary,
    /// The epoch's members in node order.
    pub peers: Vec<Peer>,
    /// Job frames still to render.
    pub frames: Vec<u32>,
    /// How the members exchange cells.
    pub transport: Transport,
}

/// What a worker's assignment stream carries.
#[derive(Debug, Clone, PartialEq)]
pub enum Assignment {
    /// Run an epoch.
    Start(StartJob),
    /// Stop an epoch (and any older one) of a job.
    Abort {
        /// The job.
        job: u64,
        /// The epoch.
        epoch: u64,
    },
}

/// An assignment stream.
pub type AssignmentTx = mpsc::UnboundedSender<Result<Assignment, StreamEnd>>;

/// A new registration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Registered {
    /// Worker id.
    pub worker: u32,
    /// Lease length, ms.
    pub lease_ms: u64,
    /// Fencing token (128 random bits).
    pub incarnation: u128,
}

/// How the coordinator treats failing jobs, and its memory budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Policy {
    /// A member owing tiles that delivers none for this long is dropped
    /// from the epoch (ms).
    pub progress_timeout_ms: u64,
    /// Failed epochs after which the job fails.
    pub max_failed_epochs: u32,
    /// Failures of one worker in one job after which it gets no more
    /// epochs of that job.
    pub blocklist_after: u32,
    /// Bytes for assembling frames.
    pub assembly_bytes: u64,
}

impl Default for Policy {
    fn default() -> Policy {
        Policy {
            progress_timeout_ms: 60_000,
            max_failed_epochs: 5,
            blocklist_after: 2,
            assembly_bytes: 1 << 30,
        }
    }
}

/// A worker's report that it cannot start or continue an epoch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpochFailure {
    /// The reporter.
    pub worker: u32,
    /// Its registration.
    pub incarnation: u128,
    /// The job.
    pub job: u64,
    /// The epoch.
    pub epoch: u64,
    /// Why, outermost first.
    pub causes: Vec<String>,
}

/// An epoch to plan off the service's lock: the frames it renders over
/// its members.
#[derive(Debug, Clone)]
pub struct PlanRequest {
    /// The job.
    pub job: u64,
    /// The epoch.
    pub epoch: u64,
    /// Its members, in node order.
    pub nodes: Vec<u32>,
    /// The job frames it renders.
    pub frames: Vec<u32>,
    /// The job as resolved.
    pub resolved: Arc<ResolvedJob>,
}

/// An accepted job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Submitted {
    /// Its id.
    pub job: u64,
    /// Its frames.
    pub frames: u32,
    /// One line about it.
    pub summary: String,
}

/// What a cancellation found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cancelled {
    /// Whether this call cancelled it.
    pub cancelled: bool,
    /// Its state now.
    pub state: JobState,
}

/// A job in a listing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobSummary {
    /// Its id.
    pub job: u64,
    /// Its name.
    pub name: String,
    /// Its state.
    pub state: JobState,
    /// Frames written.
    pub frames_done: u32,
    /// Frames of the job.
    pub frames_total: u32,
    /// Where its frames go.
    pub out_dir: PathBuf,
    /// Why it failed (empty otherwise).
    pub error: String,
}

/// A live worker in a listing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkerInfo {
    /// Worker id.
    pub worker: u32,
    /// Display name.
    pub name: String,
    /// gRPC cell service.
    pub grpc_addr: String,
    /// QUIC endpoint.
    pub quic_addr: String,
    /// Rendering threads.
    pub threads: u32,
    /// Since its last heartbeat, ms.
    pub last_seen_ms_ago: u64,
    /// Its latest counters.
    pub counters: WorkerCounters,
    /// Its assignment stream is open (it can take work).
    pub ready: bool,
    /// The paravol version it registered with (its own).
    pub version: String,
}

/// A frame ready to be written.
#[derive(Debug)]
pub struct FrameTask {
    /// Job.
    pub job: u64,
    /// Frame number.
    pub frame: u32,
    /// Its pixels, as the PNG holds them.
    pub image: Rgb8Frame,
    /// Where to write it.
    pub path: PathBuf,
}

/// An animation ready to be written.
#[derive(Debug)]
pub struct GifTask {
    /// Job.
    pub job: u64,
    /// Frame files, in order.
    pub frames: Vec<PathBuf>,
    /// Where to write it.
    pub path: PathBuf,
}
