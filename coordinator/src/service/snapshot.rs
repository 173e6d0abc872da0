//! What the dashboard and the metrics read from the service: one
//! [`Snapshot`] of jobs, workers, the cell-traffic matrix and the phases;
//! a job's frame files; the heartbeat counters turned into metric
//! increments; and the change signal the dashboard's event stream waits on.
//!
//! Invariants:
//! - reading never changes the service: a snapshot is a pure function of
//!   its state, the coordinator's start in wall time and `now_ms`;
//! - every time in a snapshot is wall time (Unix ms): service times are
//!   Unix ms already (`Shared::now_ms`), shifted by `wall_start_ms` (0 for
//!   the daemon) for callers with another clock; jobs of an earlier run of
//!   the coordinator have no start or end time here (they are not live);
//! - the traffic matrix is the latest counters of each member of the
//!   latest epoch to start (so it stays after its job ends), cumulative
//!   bytes, never rates.

use std::path::PathBuf;
use std::sync::Arc;

use paravol_daemon::counters::WorkerCounters;
use paravol_dashboard as dash;
use paravol_dashboard::{Metrics, RefusalTotals, WorkerTotals};

use super::{LiveJob, Service, ServiceError, frame_name};
use crate::job_store::{JobId, JobState};

/// The most jobs a snapshot lists (newest first).
pub const SNAPSHOT_JOBS: usize = 50;

/// When a job of this coordinator run started, ended, and its current
/// epoch began (service ms).
#[derive(Debug, Clone, Default)]
pub struct JobTimes {
    /// When it first ran.
    pub started_ms: Option<u64>,
    /// When it reached a terminal state.
    pub ended_ms: Option<u64>,
    /// When the current epoch started.
    pub epoch_started_ms: u64,
    /// When the latest frame was written in this epoch.
    last_frame_ms: Option<u64>,
}

impl JobTimes {
    /// A new epoch starts at `now_ms`.
    pub fn epoch_started(&mut self, now_ms: u64) {
        self.epoch_started_ms = now_ms;
        self.last_frame_ms = None;
    }

    /// A frame was written at `now_ms`; returns the time it took to
    /// produce: since the previous frame of the epoch or the epoch's start,
    /// whichever is later (frames are rendered one after another).
    pub fn frame_done(&mut self, now_ms: u64) -> std::time::Duration {
        let from = self.last_frame_ms.unwrap_or(self.epoch_started_ms);
        self.last_frame_ms = Some(now_ms);
        std::time::Duration::from_millis(now_ms.saturating_sub(from))
    }
}

impl Service {
    /// The metrics this service counts into.
    pub fn metrics(&self) -> Arc<Metrics> {
        Arc::clone(&self.metrics)
    }

    /// A signal that ticks whenever a job, frame, epoch or worker changes.
    pub fn changes(&self) -> tokio::sync::watch::Receiver<()> {
        self.changes.subscribe()
    }

    /// Whether `token` is the submission token (or none is configured).
    pub fn accepts_token(&self, token: &str) -> bool {
        self.token
            .as_deref()
            .is_none_or(|t| paravol_dashboard::tokens_match(t, token))
    }

    /// Everything the dashboard shows, at `now_ms` (service time).
    pub fn dashboard_snapshot(
        &self,
        wall_start_ms: u64,
        now_ms: u64,
    ) -> Result<dash::Snapshot, ServiceError> {
        let wall = |ms: u64| wall_start_ms + ms;
        let mut jobs = Vec::new();
        let mut phases = Vec::new();
        for row in self.store.list_jobs()?.into_iter().take(SNAPSHOT_JOBS) {
            let id = row.id.0;
            let live = self.jobs.get(&id);
            let frames_done = match live {
                Some(j) => j.epochs.done.len() as u32,
                None => self.store.frames_done(row.id)?.len() as u32,
            };
            if let Some(j) = live {
                phases.extend(j.phases.iter().map(|p| dash::PhaseView {
                    job: id,
                    first_phase: p.first,
                    last_phase: p.last,
                    frames: p.frames,
                    algorithm: p.algorithm.clone(),
                    reason: p.reason.clone(),
                }));
            }
            jobs.push(dash::JobView {
                id,
                name: row.name,
                state: job_state(row.state),
                frames_done,
                frames_total: row.frames_total,
                started_unix_ms: live.and_then(|j| j.times.started_ms).map(wall),
                finished_unix_ms: live.and_then(|j| j.times.ended_ms).map(wall),
                failure: row.error,
            });
        }
        let active = self.queue.active().and_then(|id| self.jobs.get(&id));
        let workers = self
            .registry
            .live()
            .into_iter()
            .map(|w| {
                let state = if !self.streams.contains_key(&w.id) {
                    dash::WorkerState::Joining
                } else if active.is_some_and(|j| j.epochs.involves(w.id)) {
                    dash::WorkerState::Busy
                } else {
                    dash::WorkerState::Idle
                };
                worker_view(w, state)
            })
            .collect();
        Ok(dash::Snapshot {
            at_unix_ms: wall(now_ms),
            jobs,
            workers,
            traffic: self.traffic(wall_start_ms, now_ms),
            phases,
        })
    }

    /// The latest epoch to start, of any job of this run.
    fn latest_epoch(&self) -> Option<&LiveJob> {
        self.jobs
            .values()
            .filter(|j| j.epochs.epoch > 0 && !j.epochs.nodes.is_empty())
            .max_by_key(|j| (j.times.epoch_started_ms, j.epochs.epoch))
    }

    fn traffic(&self, wall_start_ms: u64, now_ms: u64) -> dash::TrafficMatrix {
        let Some(job) = self.latest_epoch() else {
            let workers: Vec<u32> = self.registry.live().iter().map(|w| w.id).collect();
            let n = workers.len();
            return dash::TrafficMatrix {
                since_unix_ms: wall_start_ms + now_ms,
                at_unix_ms: wall_start_ms + now_ms,
                workers,
                bytes: vec![vec![0; n]; n],
            };
        };
        let nodes = &job.epochs.nodes;
        let bytes = nodes
            .iter()
            .map(|from| {
                let row = job.reports.get(job.epochs.epoch, *from);
                nodes
                    .iter()
                    .map(|to| row.and_then(|c| c.bytes_to.get(to).copied()).unwrap_or(0))
                    .collect()
            })
            .collect();
        dash::TrafficMatrix {
            since_unix_ms: wall_start_ms + job.times.epoch_started_ms,
            at_unix_ms: wall_start_ms + now_ms,
            workers: nodes.clone(),
            bytes,
        }
    }

    /// The path of frame `frame` of `job`, if it has been written.
    pub fn frame_file(&self, job: u64, frame: u32) -> Option<PathBuf> {
        self.file_path(job, &frame_name(frame)).ok()
    }

    /// Up to `n` of the job's written frames, newest (highest) first.
    pub fn latest_frames(&self, job: u64, n: usize) -> Result<Vec<u32>, ServiceError> {
        Ok(match self.jobs.get(&job) {
            Some(j) => j.epochs.done.iter().rev().take(n).copied().collect(),
            None => self
                .store
                .frames_done(JobId(job))?
                .iter()
                .rev()
                .take(n)
                .copied()
                .collect(),
        })
    }

    /// Turns a live worker's heartbeat counters (cumulative for its epoch)
    /// into metric increments, with workers labelled by name.
    pub(super) fn report_metrics(&self, worker: u32, incarnation: u128, c: &WorkerCounters) {
        if !self.registry.is_live(worker, incarnation) {
            return;
        }
        let name = |id: u32| {
            self.registry
                .get(id)
                .map_or_else(|| format!("worker-{id}"), |w| w.name.clone())
        };
        // Only registered peers become label values: a worker's report
        // cannot mint series for ids that do not exist.
        let known = |per_peer: &std::collections::BTreeMap<u32, u64>| {
            per_peer
                .iter()
                .filter(|(id, _)| self.registry.get(**id).is_some())
                .map(|(id, n)| (name(*id), *n))
                .collect::<Vec<_>>()
        };
        let totals = WorkerTotals {
            job: c.job,
            epoch: c.epoch,
            cache_hits: c.cache_hits,
            cache_misses: c.cache_misses,
            cache_evictions: c.cells_evicted,
            blocked_ms: c.blocked_ms,
            bytes_to: known(&c.bytes_to),
            cells_to: known(&c.cells_to),
            bytes_from: known(&c.bytes_from),
            cells_from: known(&c.cells_from),
        };
        self.metrics.worker_report(&name(worker), &totals);
        self.metrics.worker_refusals(
            &name(worker),
            &RefusalTotals {
                job: c.job,
                epoch: c.epoch,
                protocol: c.cells_refused,
                gate: c.gate_refused_lifetime,
                router: c.router_refused_lifetime,
            },
        );
    }
}

fn worker_view(w: crate::registry::WorkerEntry, state: dash::WorkerState) -> dash::WorkerView {
    let c = &w.counters;
    let worked = c.busy_ms + c.blocked_ms;
    dash::WorkerView {
        id: w.id,
        state,
        threads: w.threads,
        refused: c.refused(),
        cache_hits: c.cache_hits,
        cache_misses: c.cache_misses,
        cache_evictions: c.cells_evicted,
        blocked_share: if worked == 0 {
            0.0
        } else {
            (c.blocked_ms as f64 / worked as f64).clamp(0.0, 1.0)
        },
        cells_done: c.cache_hits + c.cache_misses,
        name: w.name,
        version: w.version,
    }
}

/// The dashboard's name for a job state (the same five states).
pub fn job_state(s: JobState) -> dash::JobState {
    match s {
        JobState::Queued => dash::JobState::Queued,
        JobState::Running => dash::JobState::Running,
        JobState::Finished => dash::JobState::Finished,
        JobState::Failed => dash::JobState::Failed,
        JobState::Cancelled => dash::JobState::Cancelled,
    }
}
