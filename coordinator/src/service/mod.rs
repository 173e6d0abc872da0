//! The coordinator's domain logic: jobs and their epochs, assignment of
//! work to live workers, frame assembly, and what happens when a worker is
//! lost. It works on domain types only (no `pb::`, no `tonic`): the gRPC
//! adapter converts at the edge. Time comes in as an argument; file writes
//! are handed back to the caller as tasks.
//!
//! Rooms: [`queue`] (which job runs), [`epoch`] (membership and the frames
//! left), [`assembly`] (tiles into frames), [`watch`] (events and
//! statistics); this module ties them to the job store and the registry.
//!
//! Invariants:
//! - a job runs in epochs; every membership change (a worker lost, a job
//!   resumed after a coordinator restart) starts a new epoch over the live
//!   workers with exactly the frames not yet written, and partial frames of
//!   the old epoch are discarded (they are rendered again, bit-identical);
//! - a tile is accepted only from a live registration (id and
//!   incarnation), of the job's current epoch, for a frame not yet written;
//! - the tile and stripe layout comes from the one plan made per epoch (the
//!   plan every worker of the epoch makes too), never recomputed apart;
//! - a frame is recorded in the job store only after its PNG is in place,
//!   and recording is idempotent, so a restart neither loses nor duplicates
//!   a finished frame;
//! - counters arrive only by heartbeat.

pub mod assembly;
pub mod epoch;
pub mod queue;
mod types;
pub mod watch;

pub use types::*;

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use paravol_common::job::{JobSpec, ResolvedJob};
use paravol_daemon::counters::WorkerCounters;

use crate::job_store::{JobId, JobState, JobStore};
use crate::registry::{Registry, WorkerHello};
use assembly::{Added, Assembly};
use epoch::{Epochs, plan_epoch};
use queue::Queue;
use watch::{EventTx, JobEvent, JobStats, Reports, StreamEnd, Watchers};

#[derive(Debug)]
struct LiveJob {
    spec_toml: String,
    resolved: ResolvedJob,
    out_dir: PathBuf,
    state: JobState,
    epochs: Epochs,
    assembly: Assembly,
    worker_losses: u64,
    detect_ms: Vec<u64>,
    phases: Vec<String>,
    reports: Reports,
}

/// The coordinator's state.
#[derive(Debug)]
pub struct Service {
    data_root: PathBuf,
    state_dir: PathBuf,
    token: Option<String>,
    store: JobStore,
    registry: Registry,
    streams: HashMap<u32, (u64, AssignmentTx)>,
    jobs: HashMap<u64, LiveJob>,
    queue: Queue,
    watchers: Watchers,
    shutting_down: bool,
}

/// The service behind its lock, with the clock the adapters read.
#[derive(Debug, Clone)]
pub struct Shared {
    /// The service.
    pub service: Arc<Mutex<Service>>,
    /// Time origin.
    pub epoch: Instant,
}

impl Shared {
    /// Milliseconds since start.
    pub fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    /// Locks the service.
    pub fn lock(&self) -> std::sync::MutexGuard<'_, Service> {
        self.service.lock().unwrap_or_else(|e| e.into_inner())
    }
}

fn frame_name(frame: u32) -> String {
    format!("frame_{frame:04}.png")
}

impl Service {
    /// A service over `store`, resolving job paths under `data_root` and
    /// writing outputs under `state_dir/jobs`.
    pub fn new(
        store: JobStore,
        data_root: PathBuf,
        state_dir: PathBuf,
        lease_ms: u64,
        token: Option<String>,
    ) -> Service {
        Service {
            data_root,
            state_dir,
            token,
            store,
            registry: Registry::new(lease_ms),
            streams: HashMap::new(),
            jobs: HashMap::new(),
            queue: Queue::default(),
            watchers: Watchers::default(),
            shutting_down: false,
        }
    }

    /// Loads unfinished jobs from the store (after a restart): they resume
    /// with the frames not yet written once workers register.
    pub fn resume(&mut self, now_ms: u64) -> Result<usize, ServiceError> {
        let rows = self.store.unfinished_jobs()?;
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
            let done = self.store.frames_done(row.id)?;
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
            let live = live_job(row.spec_toml.clone(), resolved, self.out_dir(id), done);
            self.jobs.insert(id, live);
            self.queue.push(id);
            n += 1;
        }
        Ok(n)
    }

    /// A worker registers.
    pub fn register(&mut self, hello: &WorkerHello, now_ms: u64) -> Registered {
        let w = self.registry.register(hello, now_ms);
        tracing::info!(worker = w.id, name = %w.name, grpc = %w.grpc_addr, quic = %w.quic_addr, "worker registered");
        Registered {
            worker: w.id,
            lease_ms: self.registry.lease_ms(),
            incarnation: w.incarnation,
        }
    }

    /// A worker renews its lease, with its counters; false when the
    /// registration is unknown or stale (it must register again).
    pub fn heartbeat(
        &mut self,
        worker: u32,
        incarnation: u64,
        counters: Option<WorkerCounters>,
        now_ms: u64,
    ) -> bool {
        if let Some(c) = &counters
            && self.registry.is_live(worker, incarnation)
            && let Some(job) = self.jobs.get_mut(&c.job)
        {
            job.reports.keep_latest(worker, c.clone());
        }
        self.registry
            .heartbeat(worker, incarnation, counters, now_ms)
    }

    /// A worker opens its assignment stream.
    pub fn open_assignments(
        &mut self,
        worker: u32,
        incarnation: u64,
        tx: AssignmentTx,
        now_ms: u64,
    ) -> Result<(), ServiceError> {
        if !self.registry.is_live(worker, incarnation) {
            return Err(ServiceError::NotRegistered(worker));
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
        if let Some(id) = self.active_involving(worker) {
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

    fn active_involving(&self, worker: u32) -> Option<u64> {
        self.queue
            .active()
            .filter(|id| self.jobs.get(id).is_some_and(|j| j.epochs.involves(worker)))
    }

    /// The coordinator is stopping: ends every assignment and watch stream
    /// (watchers learn why) and stops declaring workers lost. Jobs stay in
    /// the store and resume on the next start.
    pub fn shut_down(&mut self) {
        self.shutting_down = true;
        for (_, (_, tx)) in self.streams.drain() {
            let _ = tx.send(Err(StreamEnd::ShuttingDown));
        }
        self.watchers.close_all(StreamEnd::ShuttingDown);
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
        if let Some(id) = self.queue.active() {
            let lost_here: Vec<&crate::registry::Lost> = lost
                .iter()
                .filter(|l| self.active_involving(l.worker.id).is_some())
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
        if let Some(id) = self.queue.active() {
            let stalled = self
                .jobs
                .get(&id)
                .is_some_and(|j| j.epochs.nodes.iter().all(|n| !self.streams.contains_key(n)));
            if stalled && !self.streams.is_empty() {
                self.start_epoch(id, now_ms);
            }
            return;
        }
        if self.streams.is_empty() {
            return;
        }
        let jobs = &self.jobs;
        let next = self.queue.start_next(|id| {
            jobs.get(&id)
                .is_some_and(|j| matches!(j.state, JobState::Queued | JobState::Running))
        });
        if let Some(id) = next {
            let _ = self
                .store
                .set_state(JobId(id), JobState::Running, None, now_ms);
            if let Some(j) = self.jobs.get_mut(&id) {
                j.state = JobState::Running;
            }
            self.start_epoch(id, now_ms);
        }
    }

    fn send(&self, worker: u32, a: Assignment) {
        if let Some((_, tx)) = self.streams.get(&worker) {
            let _ = tx.send(Ok(a));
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
        let (old_epoch, old_nodes) = job.epochs.end();
        job.assembly.clear();
        // End the previous epoch everywhere it ran.
        for n in old_nodes {
            if let Some((_, tx)) = self.streams.get(&n) {
                let _ = tx.send(Ok(Assignment::Abort {
                    job: id,
                    epoch: old_epoch,
                }));
            }
        }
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
        let (layout, phases) = plan_epoch(&job.resolved, &nodes);
        job.assembly.start_epoch(layout);
        job.phases = phases;
        let remaining = job.epochs.begin(epoch, nodes.clone());
        let peers: Vec<Peer> = nodes
            .iter()
            .filter_map(|n| self.registry.get(*n))
            .map(|w| Peer {
                worker: w.id,
                grpc_addr: w.grpc_addr.clone(),
                quic_addr: w.quic_addr.clone(),
                quic_cert: w.quic_cert.clone(),
            })
            .collect();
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
        let start = StartJob {
            job: id,
            epoch,
            spec_toml: job.spec_toml.clone(),
            peers,
            frames: remaining,
            transport: job.resolved.transport,
        };
        for n in &nodes {
            self.send(*n, Assignment::Start(start.clone()));
        }
        self.notify(id, None);
    }

    /// The CLI submits a job.
    pub fn submit(
        &mut self,
        spec_toml: &str,
        token: &str,
        now_ms: u64,
    ) -> Result<Submitted, ServiceError> {
        self.authorize(token)?;
        let spec =
            JobSpec::from_toml(spec_toml).map_err(|e| ServiceError::BadSpec(e.to_string()))?;
        let resolved = spec
            .resolve(&paravol_daemon::DataRoot::new(&self.data_root))
            .map_err(|e| ServiceError::BadSpec(e.to_string()))?;
        // Open the dataset now so a missing or corrupt store fails here.
        resolved
            .open_source()
            .map_err(|e| ServiceError::BadSpec(e.to_string()))?;
        let frames = resolved.cameras.len() as u32;
        let name = resolved.name.clone();
        let canonical = spec.to_toml();
        let id = self
            .store
            .create_job(&name, &canonical, frames, "", now_ms)?;
        let out_dir = self.out_dir(id.0);
        std::fs::create_dir_all(&out_dir).map_err(|e| ServiceError::OutDir {
            path: out_dir.clone(),
            reason: e.to_string(),
        })?;
        let summary = format!(
            "{name}: {frames} frames {}x{}, {} algorithm, {} transport",
            resolved.width,
            resolved.height,
            resolved.params.kind.name(),
            resolved.transport.name()
        );
        tracing::info!(job = id.0, %summary, "job submitted");
        let live = live_job(canonical, resolved, out_dir, BTreeSet::new());
        self.jobs.insert(id.0, live);
        self.queue.push(id.0);
        self.schedule(now_ms);
        Ok(Submitted {
            job: id.0,
            frames,
            summary,
        })
    }

    fn authorize(&self, token: &str) -> Result<(), ServiceError> {
        match &self.token {
            Some(t) if t != token => Err(ServiceError::Unauthorized),
            _ => Ok(()),
        }
    }

    /// A tile arrives; returns a frame to write when it completes one.
    pub fn tile(&mut self, t: TileResult) -> Result<Option<FrameTask>, TileRefused> {
        if !self.registry.is_live(t.worker, t.incarnation) {
            return Err(TileRefused::NotLive(t.worker));
        }
        let job = self
            .jobs
            .get_mut(&t.job)
            .ok_or(TileRefused::NoSuchJob(t.job))?;
        job.epochs.check(&t)?;
        match job
            .assembly
            .add(t.frame, t.tile, t.stripes, &t.pixels_zstd)?
        {
            Added::Partial | Added::Duplicate => Ok(None),
            Added::Complete(image) => {
                job.epochs.writing.insert(t.frame);
                Ok(Some(FrameTask {
                    job: t.job,
                    frame: t.frame,
                    image,
                    path: job.out_dir.join(frame_name(t.frame)),
                }))
            }
        }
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
        job.epochs.writing.remove(&frame);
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
        job.epochs.done.insert(frame);
        let gif = job.epochs.all_done().then(|| GifTask {
            job: job_id,
            frames: (0..job.epochs.frames_total)
                .map(|f| job.out_dir.join(frame_name(f)))
                .collect(),
            path: job.out_dir.join("animation.gif"),
        });
        self.notify(job_id, Some(frame));
        gif
    }

    /// A frame could not be written.
    pub fn frame_failed(&mut self, job_id: u64, frame: u32, error: &str, now_ms: u64) {
        tracing::error!(job = job_id, frame, %error, "writing a frame failed");
        self.fail(job_id, &format!("writing frame {frame}: {error}"), now_ms);
    }

    /// The animation is written: the job is finished.
    pub fn job_finished(&mut self, job_id: u64, result: Result<(), String>, now_ms: u64) {
        match result {
            Ok(()) => self.end_job(job_id, JobState::Finished, None, now_ms),
            Err(e) => self.fail(job_id, &format!("writing the animation: {e}"), now_ms),
        }
    }

    fn fail(&mut self, job_id: u64, error: &str, now_ms: u64) {
        self.end_job(job_id, JobState::Failed, Some(error), now_ms);
    }

    /// Records the job's final state, stops its epoch, tells its watchers
    /// and starts the next job.
    fn end_job(&mut self, job_id: u64, state: JobState, error: Option<&str>, now_ms: u64) {
        if let Err(e) = self.store.set_state(JobId(job_id), state, error, now_ms) {
            tracing::error!(job = job_id, error = %e, "cannot record the job's end");
        }
        if let Some(job) = self.jobs.get_mut(&job_id) {
            job.state = state;
            job.assembly.clear();
            let (epoch, nodes) = (job.epochs.epoch, job.epochs.nodes.clone());
            for n in nodes {
                self.send(n, Assignment::Abort { job: job_id, epoch });
            }
        }
        self.notify(job_id, None);
        self.queue.remove(job_id);
        self.schedule(now_ms);
    }

    /// Cancels a job.
    pub fn cancel(
        &mut self,
        job_id: u64,
        token: &str,
        now_ms: u64,
    ) -> Result<Cancelled, ServiceError> {
        self.authorize(token)?;
        let state = match self.jobs.get(&job_id) {
            Some(job) => job.state,
            None => match self.store.get_job(JobId(job_id))? {
                Some(row) => {
                    return Ok(Cancelled {
                        cancelled: false,
                        state: row.state,
                    });
                }
                None => return Err(ServiceError::NoSuchJob(job_id)),
            },
        };
        if state.is_terminal() {
            return Ok(Cancelled {
                cancelled: false,
                state,
            });
        }
        self.end_job(job_id, JobState::Cancelled, None, now_ms);
        Ok(Cancelled {
            cancelled: true,
            state: JobState::Cancelled,
        })
    }

    /// A watcher subscribes; it gets the current status at once.
    pub fn watch(&mut self, job_id: u64, tx: EventTx) -> Result<(), ServiceError> {
        let event = self.event(job_id, None)?;
        self.watchers.subscribe(event, tx);
        Ok(())
    }

    fn event(&self, job_id: u64, frame: Option<u32>) -> Result<JobEvent, ServiceError> {
        if let Some(job) = self.jobs.get(&job_id) {
            let mut stats = JobStats {
                workers: job.epochs.nodes.len() as u32,
                epoch: job.epochs.epoch,
                phases: job.phases.clone(),
                worker_losses: job.worker_losses,
                lost_detect_ms: job.detect_ms.iter().copied().max().unwrap_or(0) as f64,
                ..Default::default()
            };
            job.reports.sum_into(&mut stats);
            let message = match job.state {
                JobState::Failed => self
                    .store
                    .get_job(JobId(job_id))
                    .ok()
                    .flatten()
                    .and_then(|r| r.error)
                    .unwrap_or_default(),
                _ => String::new(),
            };
            return Ok(JobEvent {
                job: job_id,
                state: job.state,
                frames_done: job.epochs.done.len() as u32,
                frames_total: job.epochs.frames_total,
                frame,
                message,
                stats: Some(stats),
            });
        }
        let row = self
            .store
            .get_job(JobId(job_id))?
            .ok_or(ServiceError::NoSuchJob(job_id))?;
        let done = self.store.frames_done(JobId(job_id))?.len() as u32;
        Ok(JobEvent {
            job: job_id,
            state: row.state,
            frames_done: done,
            frames_total: row.frames_total,
            frame,
            message: row.error.unwrap_or_default(),
            stats: None,
        })
    }

    fn notify(&mut self, job_id: u64, frame: Option<u32>) {
        if !self.watchers.watched(job_id) {
            return;
        }
        match self.event(job_id, frame) {
            Ok(event) => self.watchers.notify(&event),
            Err(e) => tracing::warn!(job = job_id, error = %e, "cannot tell the watchers"),
        }
    }

    /// Jobs, newest first.
    pub fn list(&self) -> Result<Vec<JobSummary>, ServiceError> {
        let rows = self.store.list_jobs()?;
        let mut jobs = Vec::with_capacity(rows.len());
        for r in rows {
            let done = match self.jobs.get(&r.id.0) {
                Some(j) => j.epochs.done.len() as u32,
                None => self.store.frames_done(r.id)?.len() as u32,
            };
            jobs.push(JobSummary {
                job: r.id.0,
                name: r.name,
                state: r.state,
                frames_done: done,
                frames_total: r.frames_total,
                out_dir: self.out_dir(r.id.0),
                error: r.error.unwrap_or_default(),
            });
        }
        Ok(jobs)
    }

    /// A job's output file: `frame_NNNN.png` or `animation.gif`.
    pub fn file_path(&self, job_id: u64, name: &str) -> Result<PathBuf, ServiceError> {
        let valid = name == "animation.gif"
            || (name.len() == 14
                && name.starts_with("frame_")
                && name.ends_with(".png")
                && name[6..10].bytes().all(|b| b.is_ascii_digit()));
        let no_file = || ServiceError::NoSuchFile {
            job: job_id,
            name: name.into(),
        };
        if !valid {
            return Err(no_file());
        }
        if self.store.get_job(JobId(job_id))?.is_none() {
            return Err(ServiceError::NoSuchJob(job_id));
        }
        let path = self.out_dir(job_id).join(name);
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
    pub fn list_workers(&self, now_ms: u64) -> Vec<WorkerInfo> {
        self.registry
            .live()
            .into_iter()
            .map(|w| WorkerInfo {
                worker: w.id,
                ready: self.streams.contains_key(&w.id),
                name: w.name,
                grpc_addr: w.grpc_addr,
                quic_addr: w.quic_addr,
                threads: w.threads,
                last_seen_ms_ago: now_ms.saturating_sub(w.last_seen_ms),
                counters: w.counters,
            })
            .collect()
    }

    /// The data root.
    pub fn data_root(&self) -> &Path {
        &self.data_root
    }
}

fn live_job(
    spec_toml: String,
    resolved: ResolvedJob,
    out_dir: PathBuf,
    done: BTreeSet<u32>,
) -> LiveJob {
    let frames_total = resolved.cameras.len() as u32;
    let assembly = Assembly::new(
        resolved.width,
        resolved.height,
        resolved.settings.background,
    );
    LiveJob {
        spec_toml,
        resolved,
        out_dir,
        state: JobState::Queued,
        epochs: Epochs::new(frames_total, done),
        assembly,
        worker_losses: 0,
        detect_ms: Vec::new(),
        phases: Vec::new(),
        reports: Reports::default(),
    }
}

#[cfg(test)]
mod tests;
