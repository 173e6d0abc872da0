//! Watching jobs: the events a watcher is sent (state, progress, the
//! frame just written, statistics summed from the workers' heartbeat
//! counters) and the open watch streams.
//!
//! Invariants:
//! - a new watcher gets the current status at once; a watcher of a job
//!   that already ended gets that one event and is not kept;
//! - a closed watcher is dropped on the next event; on shutdown every open
//!   stream ends with [`StreamEnd::ShuttingDown`] so watchers learn why;
//! - job statistics count each (epoch, worker) once, with its latest
//!   counters.

use std::collections::HashMap;

use paravol_daemon::counters::WorkerCounters;
use tokio::sync::mpsc;

use crate::job_store::JobState;

/// Why the coordinator ended a stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamEnd {
    /// The coordinator is stopping; jobs resume when it restarts.
    ShuttingDown,
}

/// What a watcher is told.
#[derive(Debug, Clone, PartialEq)]
pub struct JobEvent {
    /// The job.
    pub job: u64,
    /// Its state.
    pub state: JobState,
    /// Frames written.
    pub frames_done: u32,
    /// Frames of the job.
    pub frames_total: u32,
    /// The frame that was just written.
    pub frame: Option<u32>,
    /// Why the job failed (empty otherwise).
    pub message: String,
    /// Statistics of a job this coordinator runs (none for old jobs).
    pub stats: Option<JobStats>,
}

/// Statistics of a job.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobStats {
    /// Cells fetched from peers.
    pub cells_fetched: u64,
    /// Bytes received from peers.
    pub bytes_on_wire: u64,
    /// Cache hits.
    pub cache_hits: u64,
    /// Cache misses.
    pub cache_misses: u64,
    /// Time workers were blocked, ms.
    pub blocked_ms: u64,
    /// Time workers computed, ms.
    pub busy_ms: u64,
    /// Workers of the current epoch.
    pub workers: u32,
    /// The current epoch.
    pub epoch: u64,
    /// Per phase: "algorithm — reason".
    pub phases: Vec<String>,
    /// Workers lost during the job.
    pub worker_losses: u64,
    /// The longest time to notice a lost worker, ms.
    pub lost_detect_ms: f64,
}

/// A watch stream.
pub type EventTx = mpsc::UnboundedSender<Result<JobEvent, StreamEnd>>;

/// The latest counters of each (epoch, worker) of a job.
#[derive(Debug, Clone, Default)]
pub struct Reports {
    latest: HashMap<(u64, u32), WorkerCounters>,
}

impl Reports {
    /// Keeps `counters` from `worker` if they are later than what it had
    /// for that epoch.
    pub fn keep_latest(&mut self, worker: u32, counters: WorkerCounters) {
        let slot = self.latest.entry((counters.epoch, worker)).or_default();
        if counters.progress() >= slot.progress() {
            *slot = counters;
        }
    }

    /// Adds the counters' sums to `stats`.
    pub fn sum_into(&self, stats: &mut JobStats) {
        for c in self.latest.values() {
            stats.cells_fetched += c.cells_requested;
            stats.bytes_on_wire += c.bytes_received;
            stats.cache_hits += c.cache_hits;
            stats.cache_misses += c.cache_misses;
            stats.blocked_ms += c.blocked_ms;
            stats.busy_ms += c.busy_ms;
        }
    }
}

/// The open watch streams, per job.
#[derive(Debug, Default)]
pub struct Watchers {
    by_job: HashMap<u64, Vec<EventTx>>,
}

impl Watchers {
    /// Sends `current` to a new watcher and keeps it unless the job ended.
    pub fn subscribe(&mut self, current: JobEvent, tx: EventTx) {
        let job = current.job;
        let ended = current.state.is_terminal();
        if tx.send(Ok(current)).is_ok() && !ended {
            self.by_job.entry(job).or_default().push(tx);
        }
    }

    /// Whether anyone watches `job`.
    pub fn watched(&self, job: u64) -> bool {
        self.by_job.get(&job).is_some_and(|w| !w.is_empty())
    }

    /// Sends `event` to the job's watchers, dropping closed ones; when the
    /// event ends the job, its watchers are let go.
    pub fn notify(&mut self, event: &JobEvent) {
        if let Some(list) = self.by_job.get_mut(&event.job) {
            list.retain(|tx| tx.send(Ok(event.clone())).is_ok());
        }
        if event.state.is_terminal() {
            self.by_job.remove(&event.job);
        }
    }

    /// Ends every stream with `why`.
    pub fn close_all(&mut self, why: StreamEnd) {
        for (_, list) in self.by_job.drain() {
            for tx in list {
                let _ = tx.send(Err(why));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(job: u64, state: JobState, frames_done: u32) -> JobEvent {
        JobEvent {
            job,
            state,
            frames_done,
            frames_total: 4,
            frame: None,
            message: String::new(),
            stats: None,
        }
    }

    #[test]
    fn watchers_get_the_status_then_progress_and_let_go_at_the_end() {
        let mut w = Watchers::default();
        let (tx, mut rx) = mpsc::unbounded_channel();
        w.subscribe(event(1, JobState::Running, 1), tx);
        let (ended_tx, mut ended_rx) = mpsc::unbounded_channel();
        w.subscribe(event(2, JobState::Finished, 4), ended_tx);
        assert!(w.watched(1));
        assert!(!w.watched(2), "a watcher of an ended job is not kept");
        assert_eq!(ended_rx.try_recv().unwrap().unwrap().frames_done, 4);
        assert!(ended_rx.try_recv().is_err());
        w.notify(&event(1, JobState::Running, 2));
        w.notify(&event(1, JobState::Finished, 4));
        let got: Vec<(JobState, u32)> = std::iter::from_fn(|| rx.try_recv().ok())
            .map(|e| e.map(|e| (e.state, e.frames_done)).unwrap())
            .collect();
        assert_eq!(
            got,
            vec![
                (JobState::Running, 1),
                (JobState::Running, 2),
                (JobState::Finished, 4)
            ]
        );
        assert!(!w.watched(1));
    }

    #[test]
    fn closed_watchers_are_dropped_and_shutdown_says_why() {
        let mut w = Watchers::default();
        let (gone, gone_rx) = mpsc::unbounded_channel();
        let (tx, mut rx) = mpsc::unbounded_channel();
        w.subscribe(event(1, JobState::Running, 0), gone);
        w.subscribe(event(1, JobState::Running, 0), tx);
        drop(gone_rx);
        w.notify(&event(1, JobState::Running, 1));
        assert_eq!(w.by_job[&1].len(), 1);
        w.close_all(StreamEnd::ShuttingDown);
        let last = std::iter::from_fn(|| rx.try_recv().ok()).last().unwrap();
        assert_eq!(last, Err(StreamEnd::ShuttingDown));
        assert!(!w.watched(1));
    }

    #[test]
    fn each_epoch_and_worker_counts_once_with_its_latest_counters() {
        let mut r = Reports::default();
        let c = |epoch, busy_ms, cells_requested| WorkerCounters {
            job: 1,
            epoch,
            busy_ms,
            cells_requested,
            ..Default::default()
        };
        r.keep_latest(0, c(1, 10, 3));
        r.keep_latest(0, c(1, 30, 5));
        // An older report arriving late does not replace the newer one.
        r.keep_latest(0, c(1, 20, 4));
        r.keep_latest(1, c(1, 7, 1));
        r.keep_latest(0, c(2, 1, 1));
        let mut s = JobStats::default();
        r.sum_into(&mut s);
        assert_eq!((s.busy_ms, s.cells_fetched), (38, 7));
    }
}
