//! The coordinator's domain logic: jobs and their epochs, assignment of
//! work to live workers, frame assembly, and what happens when a worker is
//! lost. No RPC types beyond the generated messages; time comes in as an
//! argument; file writes are handed back to the caller as tasks.
//!
//! Invariants:
//! - a job runs in epochs; every membership change (a worker lost, a job
//!   resumed after a coordinator restart) starts a new epoch over the live
//!   workers with exactly the frames not yet written, and partial frames of
//!   the old epoch are discarded (they are rendered again, bit-identical);
//! - a tile is accepted only from a live registration (id and
//!   incarnation), of the job's current epoch, for a frame not yet written;
//! - a frame is recorded in the job store only after its PNG is in place,
//!   and recording is idempotent, so a restart neither loses nor duplicates
//!   a finished frame.

use std::collections::{BTreeSet, HashMap, HashSet};
use std::path::{Path, PathBuf};

use paravol_common::image::Image;
use paravol_common::job::{JobSpec, ResolvedJob};
use paravol_common::schedule::plan::TileAssignment;
use paravol_common::schedule::{JobPlan, NodeId};
use paravol_common::tile::{TileGrid, TileRect};
use paravol_proto::pb;
use tokio::sync::mpsc;

use crate::jobs::{JobId, JobState, JobStore};
use crate::registry::Registry;

/// Stripes per node for CellFlow (must match the workers' plan).
fn stripe_cyclicity(resolved: &ResolvedJob) -> u32 {
    resolved.params.stripe_cyclicity
}

/// Errors the manager reports to callers.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ManagerError {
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
    #[error("job store: {0}")]
    Store(String),
}

/// A frame ready to be written.
#[derive(Debug)]
pub struct FrameTask {
    /// Job.
    pub job: u64,
    /// Frame number.
    pub frame: u32,
    /// Its pixels.
    pub image: Image,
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

struct FrameBuf {
    image: Image,
    seen: HashSet<u32>,
    stripes: bool,
}

struct JobLive {
    spec_toml: String,
    resolved: ResolvedJob,
    frames_total: u32,
    out_dir: PathBuf,
    state: JobState,
    epoch: u64,
    nodes: Vec<u32>,
    done: BTreeSet<u32>,
    writing: BTreeSet<u32>,
    assembling: HashMap<u32, FrameBuf>,
    tiles: Vec<TileRect>,
    stripes: Vec<TileRect>,
    started_ms: u64,
    worker_losses: u64,
    detect_ms: Vec<u64>,
    phases: Vec<String>,
    frames_this_run: u32,
    /// The latest counters of each (epoch, worker) of this job.
    reports: HashMap<(u64, u32), pb::WorkerCounters>,
}

/// Counters only grow within an epoch, so the larger total is the later.
fn progress(c: &pb::WorkerCounters) -> u64 {
    c.cells_received
        + c.cells_sent
        + c.cells_loaded
        + c.bytes_sent
        + c.bytes_received
        + c.busy_ms
        + c.blocked_ms
        + c.samples
}

fn keep_latest(job: &mut JobLive, worker: u32, c: pb::WorkerCounters) {
    let slot = job.reports.entry((c.epoch, worker)).or_default();
    if progress(&c) >= progress(slot) {
        *slot = c;
    }
}

/// Assignment streams are sent `Result`s so the adapter can end them with
/// an error.
pub type AssignmentTx = mpsc::UnboundedSender<Result<pb::Assignment, tonic::Status>>;
/// Watch streams.
pub type EventTx = mpsc::UnboundedSender<Result<pb::JobEvent, tonic::Status>>;

/// The coordinator's state.
pub struct Manager {
    data_root: PathBuf,
    state_dir: PathBuf,
    token: Option<String>,
    store: JobStore,
    registry: Registry,
    streams: HashMap<u32, (u64, AssignmentTx)>,
    jobs: HashMap<u64, JobLive>,
    queue: Vec<u64>,
    active: Option<u64>,
    watchers: HashMap<u64, Vec<EventTx>>,
    shutting_down: bool,
}

impl std::fmt::Debug for Manager {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Manager")
            .field("workers", &self.registry.live().len())
            .field("jobs", &self.jobs.len())
            .field("active", &self.active)
            .finish()
    }
}

fn frame_name(frame: u32) -> String {
    format!("frame_{frame:04}.png")
}

impl Manager {
    /// A manager over `store`, resolving job paths under `data_root` and
    /// writing outputs under `state_dir/jobs`.
    pub fn new(
        store: JobStore,
        data_root: PathBuf,
        state_dir: PathBuf,
        lease_ms: u64,
        token: Option<String>,
    ) -> Manager {
        Manager {
            data_root,
            state_dir,
            token,
            store,
            registry: Registry::new(lease_ms),
            streams: HashMap::new(),
            jobs: HashMap::new(),
            queue: Vec::new(),
            active: None,
            watchers: HashMap::new(),
            shutting_down: false,
        }
    }

    /// Loads unfinished jobs from the store (after a restart): they resume
    /// with the frames not yet written once workers register.
    pub fn resume(&mut self, now_ms: u64) -> Result<usize, ManagerError> {
        let rows = self
            .store
            .unfinished_jobs()
            .map_err(|e| ManagerError::Store(e.to_string()))?;
        let mut n = 0;
        for row in rows {
            let id = row.id.0;
            let resolved = match JobSpec::from_toml(&row.spec_toml)
                .and_then(|s| s.resolve(&paravol_daemon::DataRoot::new(&self.data_root)))
            {
                Ok(r) => r,
                Err(e) => {
                    let _ = self.store.set_state(
                        row.id,
                        JobState::Failed,
                        Some(&e.to_string()),
                        now_ms,
                    );
                    continue;
                }
            };
            let done = self
                .store
                .frames_done(row.id)
                .map_err(|e| ManagerError::Store(e.to_string()))?;
            tracing::info!(
                job = id,
                frames_done = done.len(),
                frames = row.frames_total,
                "resuming a job"
            );
            let _ = self.store.add_event(
                row.id,
                "resumed",
                &format!("{} frames already written", done.len()),
                now_ms,
            );
            let live = self.job_live(
                row.name.clone(),
                row.spec_toml.clone(),
                resolved,
                self.out_dir(id),
                done,
                now_ms,
            );
            self.jobs.insert(id, live);
            self.queue.push(id);
            n += 1;
        }
        Ok(n)
    }

    fn job_live(
        &self,
        name: String,
        spec_toml: String,
        resolved: ResolvedJob,
        out_dir: PathBuf,
        done: BTreeSet<u32>,
        now_ms: u64,
    ) -> JobLive {
        let tiles = TileGrid::new(resolved.width, resolved.height, resolved.tile_size).tiles();
        let _ = name;
        JobLive {
            spec_toml,
            frames_total: resolved.cameras.len() as u32,
            resolved,
            out_dir,
            state: JobState::Queued,
            epoch: 0,
            nodes: Vec::new(),
            done,
            writing: BTreeSet::new(),
            assembling: HashMap::new(),
            tiles,
            stripes: Vec::new(),
            started_ms: now_ms,
            worker_losses: 0,
            detect_ms: Vec::new(),
            phases: Vec::new(),
            frames_this_run: 0,
            reports: HashMap::new(),
        }
    }

    /// A worker registers.
    pub fn register(&mut self, req: &pb::RegisterRequest, now_ms: u64) -> pb::RegisterReply {
        let w = self.registry.register(req, now_ms);
        tracing::info!(worker = w.id, name = %w.name, grpc = %w.grpc_addr, quic = %w.quic_addr, "worker registered");
        pb::RegisterReply {
            worker_id: w.id,
            lease_ms: self.registry.lease_ms(),
            incarnation: w.incarnation,
        }
    }

    /// A worker renews its lease.
    pub fn heartbeat(&mut self, req: pb::HeartbeatRequest, now_ms: u64) -> pb::HeartbeatReply {
        if let Some(c) = &req.counters
            && self.registry.is_live(req.worker_id, req.incarnation)
            && let Some(job) = self.jobs.get_mut(&c.job_id)
        {
            keep_latest(job, req.worker_id, c.clone());
        }
        let ok = self
            .registry
            .heartbeat(req.worker_id, req.incarnation, req.counters, now_ms);
        pb::HeartbeatReply {
            ok,
            reason: if ok {
                String::new()
            } else {
                "unknown or stale registration".into()
            },
        }
    }

    /// A worker opens its assignment stream.
    pub fn open_assignments(
        &mut self,
        worker: u32,
        incarnation: u64,
        tx: AssignmentTx,
        now_ms: u64,
    ) -> Result<(), ManagerError> {
        if !self.registry.is_live(worker, incarnation) {
            return Err(ManagerError::NotRegistered(worker));
        }
        self.streams.insert(worker, (incarnation, tx));
        self.schedule(now_ms);
        Ok(())
    }

    /// A worker leaves on purpose (it is shutting down): its work moves to
    /// the others now rather than when its lease would lapse.
    pub fn leave(&mut self, worker: u32, incarnation: u64, now_ms: u64) -> bool {
        let Some(w) = self.registry.remove(worker, incarnation) else {
            return false;
        };
        self.streams.remove(&worker);
        tracing::info!(worker, name = %w.name, "worker left (shutting down)");
        if let Some(id) = self.active
            && self
                .jobs
                .get(&id)
                .is_some_and(|j| j.nodes.contains(&worker))
        {
            let _ = self.store.add_event(
                JobId(id),
                "worker_left",
                &format!("worker {worker} ({}) shut down", w.name),
                now_ms,
            );
            self.start_epoch(id, now_ms);
        }
        self.schedule(now_ms);
        true
    }

    /// The coordinator is stopping: ends every assignment and watch stream
    /// (watchers learn why) and stops declaring workers lost. Jobs stay in
    /// the store and resume on the next start.
    pub fn shut_down(&mut self) {
        self.shutting_down = true;
        for (_, (_, tx)) in self.streams.drain() {
            let _ = tx.send(Err(tonic::Status::unavailable(
                "the coordinator is shutting down",
            )));
        }
        for (_, list) in self.watchers.drain() {
            for tx in list {
                let _ = tx.send(Err(tonic::Status::unavailable(
                    "the coordinator is shutting down; the job resumes when it restarts (paravol watch JOB)",
                )));
            }
        }
    }

    /// Expires lapsed leases and starts work; call every few hundred ms.
    pub fn tick(&mut self, now_ms: u64) {
        if self.shutting_down {
            return;
        }
        let lost = self.registry.expire(now_ms);
        for l in &lost {
            self.streams.remove(&l.worker.id);
            tracing::warn!(worker = l.worker.id, name = %l.worker.name, silent_ms = l.silent_ms, "worker lost: its lease lapsed");
        }
        if let Some(id) = self.active {
            let lost_here: Vec<&crate::registry::Lost> = lost
                .iter()
                .filter(|l| {
                    self.jobs
                        .get(&id)
                        .is_some_and(|j| j.nodes.contains(&l.worker.id))
                })
                .collect();
            if !lost_here.is_empty() {
                let detail = lost_here
                    .iter()
                    .map(|l| {
                        format!(
                            "worker {} ({}) silent {} ms",
                            l.worker.id, l.worker.name, l.silent_ms
                        )
                    })
                    .collect::<Vec<_>>()
                    .join(", ");
                let silent: Vec<u64> = lost_here.iter().map(|l| l.silent_ms).collect();
                if let Some(job) = self.jobs.get_mut(&id) {
                    job.worker_losses += silent.len() as u64;
                    job.detect_ms.extend(silent);
                }
                let _ = self
                    .store
                    .add_event(JobId(id), "worker_lost", &detail, now_ms);
                self.start_epoch(id, now_ms);
            }
        }
        self.schedule(now_ms);
    }

    /// Starts the next queued job, or a new epoch of the active one if it
    /// has no live worker left.
    fn schedule(&mut self, now_ms: u64) {
        if let Some(id) = self.active {
            let stalled = self
                .jobs
                .get(&id)
                .is_some_and(|j| j.nodes.iter().all(|n| !self.streams.contains_key(n)));
            if stalled && !self.streams.is_empty() {
                self.start_epoch(id, now_ms);
            }
            return;
        }
        if self.streams.is_empty() {
            return;
        }
        while let Some(id) = self.queue.first().copied() {
            self.queue.remove(0);
            if self
                .jobs
                .get(&id)
                .is_some_and(|j| j.state == JobState::Queued || j.state == JobState::Running)
            {
                self.active = Some(id);
                let _ = self
                    .store
                    .set_state(JobId(id), JobState::Running, None, now_ms);
                if let Some(j) = self.jobs.get_mut(&id) {
                    j.state = JobState::Running;
                    j.started_ms = now_ms;
                }
                self.start_epoch(id, now_ms);
                return;
            }
        }
    }

    /// A new epoch of job `id` over the live workers with the frames not yet
    /// written.
    fn start_epoch(&mut self, id: u64, now_ms: u64) {
        let mut nodes: Vec<u32> = self.streams.keys().copied().collect();
        nodes.sort_unstable();
        let Some(job) = self.jobs.get_mut(&id) else {
            return;
        };
        let old_nodes = std::mem::take(&mut job.nodes);
        // End the previous epoch everywhere it ran.
        for n in &old_nodes {
            if let Some((_, tx)) = self.streams.get(n) {
                let _ = tx.send(Ok(pb::Assignment {
                    kind: Some(pb::assignment::Kind::Abort(pb::AbortJob {
                        job_id: id,
                        epoch: job.epoch,
                    })),
                }));
            }
        }
        job.assembling.clear();
        if nodes.is_empty() {
            tracing::warn!(
                job = id,
                "no live worker: the job waits for one to register"
            );
            return;
        }
        let epoch = match self.store.bump_epoch(JobId(id), now_ms) {
            Ok(e) => e,
            Err(e) => {
                tracing::error!(job = id, error = %e, "cannot record the new epoch");
                return;
            }
        };
        job.epoch = epoch;
        job.nodes = nodes.clone();
        let remaining: Vec<u32> = (0..job.frames_total)
            .filter(|f| !job.done.contains(f) && !job.writing.contains(f))
            .collect();
        job.frames_this_run = remaining.len() as u32;
        job.stripes = TileAssignment::stripes(
            job.resolved.width,
            job.resolved.height,
            &nodes.iter().map(|n| NodeId(*n)).collect::<Vec<_>>(),
            stripe_cyclicity(&job.resolved),
        )
        .tiles;
        job.phases = phase_summary(&job.resolved, &nodes);
        let peers: Vec<pb::Peer> = nodes
            .iter()
            .filter_map(|n| self.registry.get(*n))
            .map(|w| pb::Peer {
                worker_id: w.id,
                grpc_addr: w.grpc_addr.clone(),
                quic_addr: w.quic_addr.clone(),
                quic_cert: w.quic_cert.clone(),
            })
            .collect();
        let transport = match job.resolved.transport {
            paravol_common::job::Transport::Grpc => "grpc",
            paravol_common::job::Transport::Quic => "quic",
        };
        tracing::info!(
            job = id,
            epoch,
            workers = nodes.len(),
            frames = remaining.len(),
            "epoch starts"
        );
        let _ = self.store.add_event(
            JobId(id),
            "epoch",
            &format!(
                "epoch {epoch}: {} workers, {} frames",
                nodes.len(),
                remaining.len()
            ),
            now_ms,
        );
        if remaining.is_empty() {
            return;
        }
        for n in &nodes {
            if let Some((_, tx)) = self.streams.get(n) {
                let _ = tx.send(Ok(pb::Assignment {
                    kind: Some(pb::assignment::Kind::Start(pb::StartJob {
                        job_id: id,
                        epoch,
                        spec_toml: job.spec_toml.clone(),
                        peers: peers.clone(),
                        frames: remaining.clone(),
                        transport: transport.into(),
                    })),
                }));
            }
        }
        self.notify(id, -1, "running");
    }

    /// The CLI submits a job.
    pub fn submit(
        &mut self,
        spec_toml: &str,
        token: &str,
        now_ms: u64,
    ) -> Result<pb::SubmitJobReply, ManagerError> {
        if let Some(t) = &self.token
            && t != token
        {
            return Err(ManagerError::Unauthorized);
        }
        let spec =
            JobSpec::from_toml(spec_toml).map_err(|e| ManagerError::BadSpec(e.to_string()))?;
        let resolved = spec
            .resolve(&paravol_daemon::DataRoot::new(&self.data_root))
            .map_err(|e| ManagerError::BadSpec(e.to_string()))?;
        // Open the dataset now so a missing or corrupt store fails here.
        resolved
            .open_source()
            .map_err(|e| ManagerError::BadSpec(e.to_string()))?;
        let frames = resolved.cameras.len() as u32;
        let name = resolved.name.clone();
        let canonical = spec.to_toml();
        let id = self
            .store
            .create_job(&name, &canonical, frames, "", now_ms)
            .map_err(|e| ManagerError::Store(e.to_string()))?;
        let out_dir = self.out_dir(id.0);
        std::fs::create_dir_all(&out_dir)
            .map_err(|e| ManagerError::Store(format!("creating {}: {e}", out_dir.display())))?;
        let summary = format!(
            "{name}: {frames} frames {}x{}, {} algorithm, {} transport",
            resolved.width,
            resolved.height,
            resolved.params.kind.name(),
            match resolved.transport {
                paravol_common::job::Transport::Grpc => "grpc",
                paravol_common::job::Transport::Quic => "quic",
            }
        );
        tracing::info!(job = id.0, %summary, "job submitted");
        let live = self.job_live(name, canonical, resolved, out_dir, BTreeSet::new(), now_ms);
        self.jobs.insert(id.0, live);
        self.queue.push(id.0);
        self.schedule(now_ms);
        Ok(pb::SubmitJobReply {
            job_id: id.0,
            frames,
            summary,
        })
    }

    /// A tile arrives; returns a frame to write when it completes one.
    pub fn tile(&mut self, mut t: pb::TileResult) -> Result<Option<FrameTask>, String> {
        if !self.registry.is_live(t.worker_id, t.incarnation) {
            return Err(format!("worker {} is not a live registration", t.worker_id));
        }
        let job = self
            .jobs
            .get_mut(&t.job_id)
            .ok_or_else(|| format!("no job {}", t.job_id))?;
        if let Some(c) = t.counters.take() {
            keep_latest(job, t.worker_id, c);
            if t.pixels_zstd.is_empty() {
                return Ok(None);
            }
        }
        if t.epoch != job.epoch || !job.nodes.contains(&t.worker_id) {
            return Err(format!("epoch {} is over (now {})", t.epoch, job.epoch));
        }
        if t.frame >= job.frames_total
            || job.done.contains(&t.frame)
            || job.writing.contains(&t.frame)
        {
            return Err(format!("frame {} is not wanted", t.frame));
        }
        let rects = if t.stripes { &job.stripes } else { &job.tiles };
        let rect = *rects
            .get(t.tile as usize)
            .ok_or_else(|| format!("tile {} out of range", t.tile))?;
        let pixels = paravol_proto::decode_pixels(&t.pixels_zstd, rect.n_pixels())
            .map_err(|e| e.to_string())?;
        let bg = job.resolved.settings.background;
        let (w, h) = (job.resolved.width, job.resolved.height);
        let buf = job.assembling.entry(t.frame).or_insert_with(|| FrameBuf {
            image: Image::new(w, h, [bg[0], bg[1], bg[2], 0.0]),
            seen: HashSet::new(),
            stripes: t.stripes,
        });
        if buf.stripes != t.stripes {
            return Err(format!("frame {} mixes tiles and stripes", t.frame));
        }
        if !buf.seen.insert(t.tile) {
            return Ok(None);
        }
        buf.image.put_tile(&rect, &pixels);
        if buf.seen.len() < rects.len() {
            return Ok(None);
        }
        let buf = job
            .assembling
            .remove(&t.frame)
            .expect("invariant: just completed");
        job.writing.insert(t.frame);
        Ok(Some(FrameTask {
            job: t.job_id,
            frame: t.frame,
            image: buf.image,
            path: job.out_dir.join(frame_name(t.frame)),
        }))
    }

    /// A frame's PNG is in place: record it; returns the animation task
    /// when it was the job's last frame.
    pub fn frame_written(
        &mut self,
        job_id: u64,
        frame: u32,
        sha256: &str,
        now_ms: u64,
    ) -> Option<GifTask> {
        let job = self.jobs.get_mut(&job_id)?;
        job.writing.remove(&frame);
        let path = job.out_dir.join(frame_name(frame));
        match self.store.record_frame(
            JobId(job_id),
            frame,
            &path.to_string_lossy(),
            sha256,
            now_ms,
        ) {
            Ok(true) => {}
            Ok(false) => tracing::warn!(job = job_id, frame, "frame was already recorded"),
            Err(e) => {
                tracing::error!(job = job_id, frame, error = %e, "cannot record a frame");
                return None;
            }
        }
        job.done.insert(frame);
        let all = job.done.len() as u32 == job.frames_total;
        self.notify(job_id, i64::from(frame), "running");
        let job = self.jobs.get(&job_id)?;
        all.then(|| GifTask {
            job: job_id,
            frames: (0..job.frames_total)
                .map(|f| job.out_dir.join(frame_name(f)))
                .collect(),
            path: job.out_dir.join("animation.gif"),
        })
    }

    /// A frame could not be written.
    pub fn frame_failed(&mut self, job_id: u64, frame: u32, error: &str, now_ms: u64) {
        tracing::error!(job = job_id, frame, %error, "writing a frame failed");
        self.fail(job_id, &format!("writing frame {frame}: {error}"), now_ms);
    }

    /// The animation is written: the job is finished.
    pub fn job_finished(&mut self, job_id: u64, result: Result<(), String>, now_ms: u64) {
        match result {
            Ok(()) => {
                let _ = self
                    .store
                    .set_state(JobId(job_id), JobState::Finished, None, now_ms);
                if let Some(j) = self.jobs.get_mut(&job_id) {
                    j.state = JobState::Finished;
                }
                self.end_job(job_id, "finished", now_ms);
            }
            Err(e) => self.fail(job_id, &format!("writing the animation: {e}"), now_ms),
        }
    }

    fn fail(&mut self, job_id: u64, error: &str, now_ms: u64) {
        let _ = self
            .store
            .set_state(JobId(job_id), JobState::Failed, Some(error), now_ms);
        if let Some(j) = self.jobs.get_mut(&job_id) {
            j.state = JobState::Failed;
        }
        self.end_job(job_id, "failed", now_ms);
    }

    fn end_job(&mut self, job_id: u64, state: &str, now_ms: u64) {
        if let Some(job) = self.jobs.get(&job_id) {
            for n in &job.nodes {
                if let Some((_, tx)) = self.streams.get(n) {
                    let _ = tx.send(Ok(pb::Assignment {
                        kind: Some(pb::assignment::Kind::Abort(pb::AbortJob {
                            job_id,
                            epoch: job.epoch,
                        })),
                    }));
                }
            }
        }
        self.notify(job_id, -1, state);
        self.watchers.remove(&job_id);
        if self.active == Some(job_id) {
            self.active = None;
        }
        self.queue.retain(|q| *q != job_id);
        self.schedule(now_ms);
    }

    /// Cancels a job.
    pub fn cancel(
        &mut self,
        job_id: u64,
        token: &str,
        now_ms: u64,
    ) -> Result<pb::CancelJobReply, ManagerError> {
        if let Some(t) = &self.token
            && t != token
        {
            return Err(ManagerError::Unauthorized);
        }
        let Some(job) = self.jobs.get_mut(&job_id) else {
            let row = self
                .store
                .get_job(JobId(job_id))
                .map_err(|e| ManagerError::Store(e.to_string()))?;
            return match row {
                Some(r) => Ok(pb::CancelJobReply {
                    cancelled: false,
                    state: r.state.as_str().into(),
                }),
                None => Err(ManagerError::NoSuchJob(job_id)),
            };
        };
        if matches!(
            job.state,
            JobState::Finished | JobState::Failed | JobState::Cancelled
        ) {
            return Ok(pb::CancelJobReply {
                cancelled: false,
                state: job.state.as_str().into(),
            });
        }
        job.state = JobState::Cancelled;
        let _ = self
            .store
            .set_state(JobId(job_id), JobState::Cancelled, None, now_ms);
        self.end_job(job_id, "cancelled", now_ms);
        Ok(pb::CancelJobReply {
            cancelled: true,
            state: "cancelled".into(),
        })
    }

    /// A watcher subscribes; it gets the current status at once.
    pub fn watch(&mut self, job_id: u64, tx: EventTx) -> Result<(), ManagerError> {
        let event = self.event(job_id, -1, None)?;
        let terminal = matches!(event.state.as_str(), "finished" | "failed" | "cancelled");
        let _ = tx.send(Ok(event));
        if !terminal {
            self.watchers.entry(job_id).or_default().push(tx);
        }
        Ok(())
    }

    fn event(
        &self,
        job_id: u64,
        frame: i64,
        state: Option<&str>,
    ) -> Result<pb::JobEvent, ManagerError> {
        if let Some(job) = self.jobs.get(&job_id) {
            let mut stats = pb::JobStats {
                workers: job.nodes.len() as u32,
                epoch: job.epoch,
                phases: job.phases.clone(),
                worker_losses: job.worker_losses,
                lost_detect_ms: job.detect_ms.iter().copied().max().unwrap_or(0) as f64,
                ..Default::default()
            };
            for c in job.reports.values() {
                stats.cells_fetched += c.cells_requested;
                stats.bytes_on_wire += c.bytes_received;
                stats.cache_hits += c.cache_hits;
                stats.cache_misses += c.cache_misses;
                stats.blocked_ms += c.blocked_ms;
                stats.busy_ms += c.busy_ms;
            }
            let message = match state.unwrap_or(job.state.as_str()) {
                "failed" => self
                    .store
                    .get_job(JobId(job_id))
                    .ok()
                    .flatten()
                    .and_then(|r| r.error)
                    .unwrap_or_default(),
                _ => String::new(),
            };
            return Ok(pb::JobEvent {
                job_id,
                state: state.unwrap_or(job.state.as_str()).into(),
                frames_done: job.done.len() as u32,
                frames_total: job.frames_total,
                frame,
                message,
                stats: Some(stats),
            });
        }
        let row = self
            .store
            .get_job(JobId(job_id))
            .map_err(|e| ManagerError::Store(e.to_string()))?
            .ok_or(ManagerError::NoSuchJob(job_id))?;
        let done = self
            .store
            .frames_done(JobId(job_id))
            .map(|d| d.len())
            .unwrap_or(0) as u32;
        Ok(pb::JobEvent {
            job_id,
            state: row.state.as_str().into(),
            frames_done: done,
            frames_total: row.frames_total,
            frame,
            message: row.error.unwrap_or_default(),
            stats: None,
        })
    }

    fn notify(&mut self, job_id: u64, frame: i64, state: &str) {
        let Ok(event) = self.event(job_id, frame, Some(state)) else {
            return;
        };
        if let Some(ws) = self.watchers.get_mut(&job_id) {
            ws.retain(|tx| tx.send(Ok(event.clone())).is_ok());
        }
    }

    /// Jobs, newest first.
    pub fn list(&self) -> Result<pb::ListJobsReply, ManagerError> {
        let rows = self
            .store
            .list_jobs()
            .map_err(|e| ManagerError::Store(e.to_string()))?;
        let jobs = rows
            .into_iter()
            .map(|r| {
                let done = self
                    .jobs
                    .get(&r.id.0)
                    .map(|j| j.done.len() as u32)
                    .unwrap_or_else(|| {
                        self.store
                            .frames_done(r.id)
                            .map(|d| d.len() as u32)
                            .unwrap_or(0)
                    });
                pb::JobSummary {
                    job_id: r.id.0,
                    name: r.name,
                    state: r.state.as_str().into(),
                    frames_done: done,
                    frames_total: r.frames_total,
                    out_dir: self.out_dir(r.id.0).to_string_lossy().into_owned(),
                    error: r.error.unwrap_or_default(),
                }
            })
            .collect();
        Ok(pb::ListJobsReply { jobs })
    }

    /// A job's output file: `frame_NNNN.png` or `animation.gif`.
    pub fn file_path(&self, job_id: u64, name: &str) -> Result<PathBuf, ManagerError> {
        let valid = name == "animation.gif"
            || (name.len() == 14
                && name.starts_with("frame_")
                && name.ends_with(".png")
                && name[6..10].bytes().all(|b| b.is_ascii_digit()));
        let no_file = || ManagerError::NoSuchFile {
            job: job_id,
            name: name.into(),
        };
        if !valid {
            return Err(no_file());
        }
        if self
            .store
            .get_job(JobId(job_id))
            .map_err(|e| ManagerError::Store(e.to_string()))?
            .is_none()
        {
            return Err(ManagerError::NoSuchJob(job_id));
        }
        let out_dir = self.out_dir(job_id);
        let path = out_dir.join(name);
        if path.is_file() {
            Ok(path)
        } else {
            Err(no_file())
        }
    }

    /// Where a job's frames go: `state_dir/jobs/<id>`.
    pub fn out_dir(&self, job_id: u64) -> PathBuf {
        self.state_dir.join("jobs").join(job_id.to_string())
    }

    /// Live workers with their counters.
    pub fn list_workers(&self, now_ms: u64) -> pb::ListWorkersReply {
        pb::ListWorkersReply {
            workers: self
                .registry
                .live()
                .into_iter()
                .map(|w| pb::WorkerInfo {
                    worker_id: w.id,
                    ready: self.streams.contains_key(&w.id),
                    name: w.name,
                    grpc_addr: w.grpc_addr,
                    quic_addr: w.quic_addr,
                    threads: w.threads,
                    last_seen_ms_ago: now_ms.saturating_sub(w.last_seen_ms),
                    counters: Some(w.counters),
                })
                .collect(),
        }
    }

    /// Live workers (for status displays).
    pub fn workers(&self) -> Vec<crate::registry::WorkerEntry> {
        self.registry.live()
    }

    /// The data root.
    pub fn data_root(&self) -> &Path {
        &self.data_root
    }
}

/// Each phase's algorithm and reason for `nodes` (the plan every worker of
/// the epoch computes), for progress reports.
fn phase_summary(resolved: &ResolvedJob, nodes: &[u32]) -> Vec<String> {
    let Ok(source) = resolved.open_source() else {
        return Vec::new();
    };
    let node_ids: Vec<NodeId> = nodes.iter().map(|n| NodeId(*n)).collect();
    let ranges = source.clone();
    match JobPlan::new(
        source.grid(),
        source.spacing(),
        &|id| ranges.cell_range(id),
        &resolved.tf,
        &resolved.settings,
        &resolved.cameras,
        resolved.width,
        resolved.height,
        resolved.tile_size,
        &node_ids,
        resolved.params.clone(),
    ) {
        Ok(plan) => {
            // Consecutive phases with the same choice and reason share a line.
            let mut lines = Vec::new();
            let mut run: Option<(u32, u32, usize, String, String)> = None;
            let flush = |lines: &mut Vec<String>, r: (u32, u32, usize, String, String)| {
                let (first, last, frames, alg, why) = r;
                let which = if first == last {
                    format!("phase {first}")
                } else {
                    format!("phases {first}-{last}")
                };
                lines.push(format!("{which} ({frames} frames): {alg} — {why}"));
            };
            for p in &plan.phases {
                let (alg, why) = (p.algorithm.name().to_string(), p.reason.clone());
                match run.as_mut() {
                    Some(r) if r.3 == alg && r.4 == why => {
                        r.1 = p.index;
                        r.2 += p.frames.len();
                    }
                    _ => {
                        if let Some(r) = run.take() {
                            flush(&mut lines, r);
                        }
                        run = Some((p.index, p.index, p.frames.len(), alg, why));
                    }
                }
            }
            if let Some(r) = run.take() {
                flush(&mut lines, r);
            }
            lines
        }
        Err(_) => Vec::new(),
    }
}
