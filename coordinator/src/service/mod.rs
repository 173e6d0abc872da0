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
//! - a tile is accepted only from a live registration (id and 128-bit
//!   incarnation), of a running job, of its current epoch, from the member
//!   the region was dealt to, for a frame not yet written; every refusal is
//!   counted (`paravol_tiles_refused_total`); a job that ended (cancelled,
//!   failed) takes no tile and writes no frame or animation after it ended;
//! - planning never runs under the service's lock: an epoch is planned on
//!   the planner thread ([`planner`]) and sent once its plan is installed;
//! - jobs fail loudly ([`failures`]): a member that reports it cannot run
//!   an epoch, or that the progress watchdog finds idle while it owes
//!   tiles, is dropped from the epoch and counted against the job; a worker
//!   that failed a job `blocklist_after` times gets no more of its epochs,
//!   and after `max_failed_epochs` failed epochs the job fails with the
//!   causes;
//! - workers that register during a job join it at its next frame (a new
//!   epoch);
//! - the tile and stripe layout comes from the one plan made per epoch (the
//!   plan every worker of the epoch makes too), never recomputed apart;
//! - a frame is recorded in the job store only after its PNG is in place,
//!   and recording is idempotent, so a restart neither loses nor duplicates
//!   a finished frame;
//! - counters arrive only by heartbeat.

pub mod assembly;
pub mod drain;
pub mod epoch;
pub mod failures;
mod listing;
pub mod planner;
pub mod queue;
pub mod snapshot;
mod submission;
mod types;
pub mod watch;

use listing::frame_name;
pub use submission::{CheckedJob, check_submission};
pub use types::*;

use std::collections::{BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use paravol_common::job::{JobSpec, ResolvedJob};
use paravol_daemon::counters::WorkerCounters;
use paravol_dashboard::{Failure, Metrics, Refusal};

use crate::job_store::{JobId, JobState, JobStore};
use crate::registry::{Registry, WorkerHello};
use assembly::{Added, Assembly};
use epoch::{EpochPlan, Epochs, PhaseRun, Refused};
use failures::JobFailures;
use queue::Queue;
use watch::{EventTx, JobEvent, JobStats, Reports, StreamEnd, Watchers};

#[derive(Debug)]
struct LiveJob {
    resolved: Arc<ResolvedJob>,
    out_dir: PathBuf,
    state: JobState,
    epochs: Epochs,
    assembly: Assembly,
    worker_losses: u64,
    detect_ms: Vec<u64>,
    phases: Vec<PhaseRun>,
    reports: Reports,
    times: snapshot::JobTimes,
    failures: JobFailures,
    /// A worker registered during the job: start a new epoch (with it) at
    /// the next frame.
    join_pending: bool,
}

/// The coordinator's state.
#[derive(Debug)]
pub struct Service {
    data_root: PathBuf,
    state_dir: PathBuf,
    token: Option<String>,
    store: JobStore,
    registry: Registry,
    streams: HashMap<u32, (u128, AssignmentTx)>,
    jobs: HashMap<u64, LiveJob>,
    queue: Queue,
    watchers: Watchers,
    shutting_down: bool,
    metrics: Arc<Metrics>,
    changes: tokio::sync::watch::Sender<()>,
    policy: Policy,
    plans: std::sync::mpsc::Sender<PlanRequest>,
    plans_rx: Option<std::sync::mpsc::Receiver<PlanRequest>>,
    due_gifs: Vec<GifTask>,
    /// Workers draining (SIGTERM): no new epochs ([`drain`]).
    draining: BTreeSet<u32>,
}

/// The service behind its lock, with the clock the adapters read.
#[derive(Debug, Clone)]
pub struct Shared {
    /// The service.
    pub service: Arc<Mutex<Service>>,
    /// Time origin (monotonic).
    pub epoch: Instant,
    /// Unix milliseconds at `epoch`.
    pub wall_start_ms: u64,
}

/// Milliseconds since the Unix epoch, now.
pub fn unix_now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl Shared {
    /// The service behind a lock, its clock starting now.
    pub fn new(service: Service) -> Shared {
        Shared {
            service: Arc::new(Mutex::new(service)),
            epoch: Instant::now(),
            wall_start_ms: unix_now_ms(),
        }
    }

    /// Unix milliseconds, advancing monotonically from the start (a wall
    /// clock step does not make leases lapse).
    pub fn now_ms(&self) -> u64 {
        self.wall_start_ms + self.epoch.elapsed().as_millis() as u64
    }

    /// Locks the service.
    pub fn lock(&self) -> std::sync::MutexGuard<'_, Service> {
        self.service.lock().unwrap_or_else(|e| e.into_inner())
    }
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
        let (plans, plans_rx) = std::sync::mpsc::channel();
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
            metrics: Arc::new(Metrics::new()),
            changes: tokio::sync::watch::Sender::new(()),
            policy: Policy::default(),
            plans,
            plans_rx: Some(plans_rx),
            due_gifs: Vec::new(),
            draining: BTreeSet::new(),
        }
    }

    /// The same service with `policy` for failing jobs and memory.
    pub fn with_policy(mut self, policy: Policy) -> Service {
        self.policy = policy;
        self
    }

    /// Animations due now (a resumed job whose every frame was already
    /// written before the restart): the caller writes them.
    pub fn take_due_gifs(&mut self) -> Vec<GifTask> {
        std::mem::take(&mut self.due_gifs)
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
            let all_done = done.len() as u32 >= row.frames_total;
            let live = live_job(resolved, self.out_dir(id), done, &self.policy);
            if all_done {
                // Every frame was recorded before the restart, the
                // animation perhaps not: write it now rather than wait for
                // a worker, so the job ends and the queue moves on.
                let gif = gif_task(id, &live);
                self.jobs.insert(id, live);
                if let Some(j) = self.jobs.get_mut(&id) {
                    j.state = JobState::Running;
                }
                self.due_gifs.push(gif);
            } else {
                self.jobs.insert(id, live);
                self.queue.push(id);
            }
            n += 1;
        }
        Ok(n)
    }

    /// A worker registers: it gets an id never given before (recorded in
    /// the job store, so also across restarts) and a random 128-bit
    /// fencing token.
    pub fn register(
        &mut self,
        hello: &WorkerHello,
        now_ms: u64,
    ) -> Result<Registered, ServiceError> {
        let incarnation =
            crate::registry::new_incarnation().map_err(|e| ServiceError::Random(e.to_string()))?;
        let id = self
            .store
            .register_worker(&hello.name, &hello.version, incarnation, now_ms)?;
        let w = self
            .registry
            .register(hello, id, incarnation, now_ms)
            .ok_or_else(|| ServiceError::Random(format!("worker id {id} is already live")))?;
        tracing::info!(worker = w.id, name = %w.name, grpc = %w.grpc_addr, quic = %w.quic_addr, "worker registered");
        self.changes.send_replace(());
        Ok(Registered {
            worker: w.id,
            lease_ms: self.registry.lease_ms(),
            incarnation: w.incarnation,
        })
    }

    /// A worker renews its lease, with its counters; false when the
    /// registration is unknown or stale (it must register again).
    pub fn heartbeat(
        &mut self,
        worker: u32,
        incarnation: u128,
        counters: Option<WorkerCounters>,
        now_ms: u64,
    ) -> bool {
        if let Some(c) = &counters
            && self.registry.is_live(worker, incarnation)
            && let Some(job) = self.jobs.get_mut(&c.job)
        {
            job.reports.keep_latest(worker, c.clone());
        }
        if let Some(c) = &counters {
            self.report_metrics(worker, incarnation, c);
        }
        let ok = self
            .registry
            .heartbeat(worker, incarnation, counters, now_ms);
        if ok {
            self.metrics.lease_renewal();
        }
        ok
    }

    /// A worker opens its assignment stream.
    pub fn open_assignments(
        &mut self,
        worker: u32,
        incarnation: u128,
        tx: AssignmentTx,
        now_ms: u64,
    ) -> Result<(), ServiceError> {
        if !self.registry.is_live(worker, incarnation) {
            self.metrics.message_refused(Refusal::Stale);
            return Err(ServiceError::NotRegistered(worker));
        }
        self.streams.insert(worker, (incarnation, tx));
        self.changes.send_replace(());
        // A worker that arrives during a job joins it at its next frame.
        if let Some(id) = self.queue.active()
            && let Some(job) = self.jobs.get_mut(&id)
            && job.state == JobState::Running
            && !job.epochs.involves(worker)
            && !job.failures.blocked(worker)
            && !job.epochs.nodes.is_empty()
        {
            job.join_pending = true;
        }
        self.schedule(now_ms);
        Ok(())
    }

    /// A worker leaves on purpose (it is shutting down): its work moves to
    /// the others now rather than when its lease would lapse.
    pub fn leave(&mut self, worker: u32, incarnation: u128, now_ms: u64) -> bool {
        let Some(w) = self.registry.remove(worker, incarnation) else {
            self.metrics.message_refused(Refusal::Stale);
            return false;
        };
        self.streams.remove(&worker);
        self.draining.remove(&worker);
        tracing::info!(worker, name = %w.name, "worker left (shutting down)");
        self.changes.send_replace(());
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
            self.metrics.failure(Failure::WorkerLost);
        }
        if !lost.is_empty() {
            self.changes.send_replace(());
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
        self.watchdog(now_ms);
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
                j.times.started_ms.get_or_insert(now_ms);
            }
            self.start_epoch(id, now_ms);
        }
    }

    pub(crate) fn send(&self, worker: u32, a: Assignment) {
        if let Some((_, tx)) = self.streams.get(&worker) {
            let _ = tx.send(Ok(a));
        }
    }

    /// A new epoch of job `id` over the live workers it may use, with the
    /// frames not yet written; it is planned off the lock ([`planner`]) and
    /// sent once planned ([`Service::epoch_planned`]).
    fn start_epoch(&mut self, id: u64, now_ms: u64) {
        let mut ready: Vec<u32> = self.streams.keys().copied().collect();
        ready.retain(|n| !self.draining.contains(n));
        ready.sort_unstable();
        let Some(job) = self.jobs.get_mut(&id) else {
            return;
        };
        let (old_epoch, old_nodes) = job.epochs.end();
        job.assembly.clear();
        job.join_pending = false;
        // End the previous epoch everywhere it ran.
        for n in old_nodes {
            if let Some((_, tx)) = self.streams.get(&n) {
                let _ = tx.send(Ok(Assignment::Abort {
                    job: id,
                    epoch: old_epoch,
                }));
            }
        }
        if job.state.is_terminal() {
            return;
        }
        let nodes: Vec<u32> = ready
            .iter()
            .copied()
            .filter(|n| !job.failures.blocked(*n))
            .collect();
        if nodes.is_empty() {
            if !ready.is_empty() {
                // Every worker there is failed this job too often.
                let why = job.failures.blocked_reason(self.policy.blocklist_after);
                self.fail(id, &why, now_ms);
                return;
            }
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
        let remaining = job.epochs.begin(epoch, nodes.clone());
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
        let _ = self.plans.send(PlanRequest {
            job: id,
            epoch,
            nodes,
            frames: remaining,
            resolved: Arc::clone(&job.resolved),
        });
        self.notify(id, None);
    }

    /// Whether epoch `epoch` of `job` still waits for its plan (a plan
    /// request superseded by a newer epoch is skipped).
    pub fn plan_wanted(&self, job: u64, epoch: u64) -> bool {
        self.jobs.get(&job).is_some_and(|j| {
            j.state == JobState::Running && j.epochs.epoch == epoch && j.epochs.plan.is_none()
        })
    }

    /// The plan of epoch `epoch` of `job` is made (or failed): install it
    /// and send the epoch to its members. A plan of an epoch that is over
    /// is dropped; a job that cannot be planned fails with the reason.
    pub fn epoch_planned(
        &mut self,
        job_id: u64,
        epoch: u64,
        plan: Result<EpochPlan, String>,
        now_ms: u64,
    ) {
        if !self.plan_wanted(job_id, epoch) {
            return;
        }
        let plan = match plan {
            Ok(p) => p,
            Err(e) => {
                tracing::error!(job = job_id, epoch, error = %e, "cannot plan the epoch");
                self.fail(job_id, &format!("planning epoch {epoch}: {e}"), now_ms);
                return;
            }
        };
        let Some(job) = self.jobs.get_mut(&job_id) else {
            return;
        };
        let summary = epoch::plan_summary(&plan.layout, &plan.phases);
        job.assembly.start_epoch(plan.layout.clone());
        job.phases = plan.phases.clone();
        job.times.epoch_started(now_ms);
        job.epochs.planned(plan, now_ms);
        self.metrics.epoch_started();
        let nodes = job.epochs.nodes.clone();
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
        let resolved = match epoch::portable(&job.resolved, &self.data_root) {
            Ok(r) => Arc::new(r),
            Err(e) => {
                tracing::error!(job = job_id, error = %e, "cannot send the job to the workers");
                self.fail(job_id, &format!("sending the job: {e}"), now_ms);
                return;
            }
        };
        let start = StartJob {
            job: job_id,
            epoch,
            resolved,
            plan: summary,
            peers,
            frames: job.epochs.frames.clone(),
            transport: job.resolved.transport,
        };
        for n in &nodes {
            self.send(*n, Assignment::Start(start.clone()));
        }
        self.notify(job_id, None);
    }

    /// The CLI submits a job.
    pub fn submit(
        &mut self,
        spec_toml: &str,
        token: &str,
        now_ms: u64,
    ) -> Result<Submitted, ServiceError> {
        self.authorize(token)?;
        let checked = check_submission(spec_toml, &self.data_root, self.policy)?;
        self.enqueue(checked, now_ms)
    }

    /// What [`check_submission`] accepted: queue it.
    pub fn enqueue(&mut self, checked: CheckedJob, now_ms: u64) -> Result<Submitted, ServiceError> {
        let CheckedJob { spec, resolved } = checked;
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
        let live = live_job(resolved, out_dir, BTreeSet::new(), &self.policy);
        self.jobs.insert(id.0, live);
        self.queue.push(id.0);
        self.schedule(now_ms);
        Ok(Submitted {
            job: id.0,
            frames,
            summary,
        })
    }

    /// Checks the submission token (for callers that check the spec off
    /// the lock with [`check_submission`]).
    pub fn authorize(&self, token: &str) -> Result<(), ServiceError> {
        match &self.token {
            Some(t) if !paravol_daemon::secret::same_str(t, token) => {
                self.metrics.message_refused(Refusal::Unauthorized);
                Err(ServiceError::Unauthorized)
            }
            _ => Ok(()),
        }
    }

    /// A tile arrives at `now_ms`; returns a frame to write when it
    /// completes one. Accepted and refused tiles are counted in the
    /// metrics (refusals by reason in `paravol_tiles_refused_total`).
    pub fn tile(&mut self, t: TileResult, now_ms: u64) -> Result<Option<FrameTask>, TileRefused> {
        let result = self.accept_tile(t, now_ms);
        match &result {
            Ok(_) => self.metrics.tile_done(),
            Err(why) => {
                let reason = match why {
                    TileRefused::NotLive(_) | TileRefused::Epoch(Refused::StaleEpoch { .. }) => {
                        Refusal::Stale
                    }
                    TileRefused::Epoch(Refused::NotDealt { .. }) => Refusal::NotDealt,
                    TileRefused::NotRunning { .. } | TileRefused::NoSuchJob(_) => {
                        Refusal::NotRunning
                    }
                    TileRefused::Assembly(assembly::AssemblyError::OverBudget { .. }) => {
                        Refusal::Oversized
                    }
                    _ => Refusal::Invalid,
                };
                self.metrics.message_refused(reason);
                self.metrics.tile_refused(reason);
            }
        }
        result
    }

    fn accept_tile(
        &mut self,
        t: TileResult,
        now_ms: u64,
    ) -> Result<Option<FrameTask>, TileRefused> {
        if !self.registry.is_live(t.worker, t.incarnation) {
            return Err(TileRefused::NotLive(t.worker));
        }
        let job = self
            .jobs
            .get_mut(&t.job)
            .ok_or(TileRefused::NoSuchJob(t.job))?;
        if job.state != JobState::Running {
            return Err(TileRefused::NotRunning {
                job: t.job,
                state: job.state,
            });
        }
        job.epochs.check(&t)?;
        let added = job
            .assembly
            .add(t.frame, t.tile, t.stripes, &t.pixels_zstd)?;
        if !matches!(added, Added::Duplicate) {
            job.epochs.progress(t.worker, now_ms);
        }
        match added {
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
        if job.state != JobState::Running {
            // The job ended (cancelled, failed) while the frame was being
            // written: it writes nothing more.
            tracing::info!(job = job_id, frame, state = %job.state, "dropping a frame of an ended job");
            let _ = std::fs::remove_file(&path);
            return None;
        }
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
        self.metrics.frame_done(job.times.frame_done(now_ms));
        let gif = job.epochs.all_done().then(|| gif_task(job_id, job));
        let join = (job.join_pending || job.epochs.nodes.iter().any(|n| self.draining.contains(n)))
            && gif.is_none();
        self.notify(job_id, Some(frame));
        if join {
            tracing::info!(
                job = job_id,
                "the membership changes (a worker joined, or one drains): a new epoch at this frame"
            );
            self.start_epoch(job_id, now_ms);
        }
        gif
    }

    /// A frame could not be written.
    pub fn frame_failed(&mut self, job_id: u64, frame: u32, error: &str, now_ms: u64) {
        tracing::error!(job = job_id, frame, %error, "writing a frame failed");
        self.metrics.failure(Failure::Frame);
        self.fail(job_id, &format!("writing frame {frame}: {error}"), now_ms);
    }

    /// The animation is written: the job is finished.
    pub fn job_finished(&mut self, job_id: u64, result: Result<(), String>, now_ms: u64) {
        if let Some(job) = self.jobs.get(&job_id)
            && job.state != JobState::Running
        {
            // Cancelled or failed while the animation was being written.
            let _ = std::fs::remove_file(job.out_dir.join("animation.gif"));
            return;
        }
        match result {
            Ok(()) => self.end_job(job_id, JobState::Finished, None, now_ms),
            Err(e) => self.fail(job_id, &format!("writing the animation: {e}"), now_ms),
        }
    }

    pub(crate) fn fail(&mut self, job_id: u64, error: &str, now_ms: u64) {
        self.metrics.failure(Failure::Job);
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
            job.times.ended_ms = Some(now_ms);
            job.assembly.clear();
            let (epoch, nodes) = job.epochs.end();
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
                phases: job.phases.iter().map(PhaseRun::line).collect(),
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
        self.changes.send_replace(());
        if !self.watchers.watched(job_id) {
            return;
        }
        match self.event(job_id, frame) {
            Ok(event) => self.watchers.notify(&event),
            Err(e) => tracing::warn!(job = job_id, error = %e, "cannot tell the watchers"),
        }
    }
}

/// The animation of a job whose frames are all written.
fn gif_task(job_id: u64, job: &LiveJob) -> GifTask {
    GifTask {
        job: job_id,
        frames: (0..job.epochs.frames_total)
            .map(|f| job.out_dir.join(frame_name(f)))
            .collect(),
        path: job.out_dir.join("animation.gif"),
    }
}

fn live_job(
    resolved: ResolvedJob,
    out_dir: PathBuf,
    done: BTreeSet<u32>,
    policy: &Policy,
) -> LiveJob {
    let frames_total = resolved.cameras.len() as u32;
    // A resumed job was checked at submission; a smaller budget since then
    // still leaves it room for one frame.
    let max_frames = submission::in_flight_frames(&resolved, policy.assembly_bytes).unwrap_or(1);
    let assembly = Assembly::new(
        resolved.width,
        resolved.height,
        resolved.settings.background,
        max_frames,
    );
    LiveJob {
        resolved: Arc::new(resolved),
        out_dir,
        state: JobState::Queued,
        epochs: Epochs::new(frames_total, done),
        assembly,
        worker_losses: 0,
        detect_ms: Vec::new(),
        phases: Vec::new(),
        reports: Reports::default(),
        times: snapshot::JobTimes::default(),
        failures: JobFailures::default(),
        join_pending: false,
    }
}

#[cfg(test)]
mod tests;
