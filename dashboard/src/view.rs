//! What the page receives: a [`Snapshot`] plus the figures derived from it
//! (progress, frames per second, ETA, cache hit rate, bytes per second).
//!
//! Deriving here rather than in JavaScript keeps the page small and the
//! arithmetic unit-tested. Invariants: every derived figure is finite (a
//! rate without a time span is None or 0, never NaN or infinity); the traffic
//! and cell rates come from two samples at least [`MIN_RATE_INTERVAL_MS`]
//! apart, or, before a second sample exists, from the average since the
//! traffic counters began (so the first page load already shows where cells
//! flow) and 0 for cells (whose counters carry no start time).

use std::collections::HashMap;
use std::sync::Mutex;

use serde::Serialize;

use crate::model::{JobId, JobState, JobView, PhaseView, Snapshot, WorkerId, WorkerView};

/// The shortest span two traffic samples must cover to give a rate.
pub const MIN_RATE_INTERVAL_MS: u64 = 250;

/// How many recent frames the strip shows.
pub const STRIP_FRAMES: usize = 8;

/// The page's whole state, as sent by `/api/snapshot` and `/api/events`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PageView {
    /// When the snapshot was taken.
    pub at_unix_ms: u64,
    /// Jobs, newest first.
    pub jobs: Vec<JobRow>,
    /// Live workers.
    pub workers: Vec<WorkerRow>,
    /// The traffic heatmap.
    pub traffic: TrafficView,
    /// Per-phase algorithms.
    pub phases: Vec<PhaseView>,
    /// The job whose frames the page shows, and its latest frames.
    pub frames: Option<FrameStrip>,
}

/// A job with its derived figures.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JobRow {
    /// The job as the backend reported it.
    #[serde(flatten)]
    pub job: JobView,
    /// Frames done over frames in all, in [0, 1].
    pub progress: f64,
    /// Frames per second since it started, once a frame is done.
    pub frames_per_s: Option<f64>,
    /// Seconds left at that pace, while it runs.
    pub eta_s: Option<f64>,
    /// Whether the Cancel button applies.
    pub cancellable: bool,
}

/// A worker with its derived figures.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WorkerRow {
    /// The worker as the backend reported it.
    #[serde(flatten)]
    pub worker: WorkerView,
    /// Hits over lookups, once there was a lookup.
    pub cache_hit_rate: Option<f64>,
    /// Cells processed per second, recently (0 until a second sample).
    pub cells_per_s: f64,
}

/// The traffic matrix as rates.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrafficView {
    /// When the counters were read.
    pub at_unix_ms: u64,
    /// Row and column order.
    pub workers: Vec<WorkerId>,
    /// One entry per (sender, receiver) pair, row-major.
    pub cells: Vec<TrafficCell>,
    /// The largest rate, for the colour scale (0 when nothing flows).
    pub max_bytes_per_s: f64,
}

/// One (sender, receiver) pair.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrafficCell {
    /// Sender.
    pub from: WorkerId,
    /// Receiver.
    pub to: WorkerId,
    /// Bytes sent so far.
    pub bytes: u64,
    /// Bytes per second, recently.
    pub bytes_per_s: f64,
}

/// The frames the page shows.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrameStrip {
    /// Whose frames.
    pub job: JobId,
    /// Frame numbers, newest first.
    pub frames: Vec<u32>,
}

/// Turns successive cumulative counters (the traffic matrix, each worker's
/// cells) into rates; shared by every client so that one more open page does
/// not shorten the sampling span.
#[derive(Debug, Default)]
pub struct RateTracker {
    traffic: Sampler<(WorkerId, WorkerId)>,
    cells: Sampler<WorkerId>,
}

#[derive(Debug)]
struct Sampler<K> {
    last: Mutex<Option<Sample<K>>>,
}

impl<K> Default for Sampler<K> {
    fn default() -> Sampler<K> {
        Sampler {
            last: Mutex::new(None),
        }
    }
}

#[derive(Debug)]
struct Sample<K> {
    at_ms: u64,
    counts: HashMap<K, u64>,
    rates: HashMap<K, f64>,
}

impl<K: std::hash::Hash + Eq + Copy> Sampler<K> {
    /// The rate of every counter in `now` (read at `at_ms`), updating the
    /// stored sample when enough time has passed since it. Before a second
    /// sample the rate is the average since `since_ms`, or 0 without one.
    fn rates(&self, at_ms: u64, since_ms: Option<u64>, now: HashMap<K, u64>) -> HashMap<K, f64> {
        let average = |count: u64| {
            since_ms.map_or(0.0, |since| per_second(count, at_ms.saturating_sub(since)))
        };
        let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        let fresh: HashMap<K, f64> = match last.as_ref() {
            Some(prev) if at_ms < prev.at_ms + MIN_RATE_INTERVAL_MS => {
                // Too soon for a new rate: keep the last ones.
                return now
                    .iter()
                    .map(|(&k, &c)| (k, prev.rates.get(&k).copied().unwrap_or_else(|| average(c))))
                    .collect();
            }
            Some(prev) => {
                let span_ms = at_ms - prev.at_ms;
                now.iter()
                    .map(|(&k, &c)| {
                        let before = prev.counts.get(&k).copied().unwrap_or(0);
                        // A counter that went down was reset (a new epoch):
                        // everything it holds came within the span.
                        let delta = if c >= before { c - before } else { c };
                        (k, per_second(delta, span_ms))
                    })
                    .collect()
            }
            None => now.iter().map(|(&k, &c)| (k, average(c))).collect(),
        };
        let rates = fresh.clone();
        *last = Some(Sample {
            at_ms,
            counts: now,
            rates: fresh,
        });
        rates
    }
}

impl RateTracker {
    /// Bytes per second of every (sender, receiver) pair in `traffic`.
    pub fn traffic_rates(
        &self,
        traffic: &crate::model::TrafficMatrix,
    ) -> HashMap<(WorkerId, WorkerId), f64> {
        self.traffic.rates(
            traffic.at_unix_ms,
            Some(traffic.since_unix_ms),
            matrix_entries(traffic),
        )
    }

    /// Cells per second of every worker, from their cumulative `cells_done`.
    pub fn cell_rates(&self, at_ms: u64, workers: &[WorkerView]) -> HashMap<WorkerId, f64> {
        let counts = workers.iter().map(|w| (w.id, w.cells_done)).collect();
        self.cells.rates(at_ms, None, counts)
    }
}

/// Builds the page's view of `snapshot`. `frames` is the strip of the job
/// [`focus_job`] picked, if any.
pub fn page_view(snapshot: Snapshot, rates: &RateTracker, frames: Option<FrameStrip>) -> PageView {
    let now = snapshot.at_unix_ms;
    let jobs = snapshot.jobs.into_iter().map(|j| job_row(j, now)).collect();
    let cell_rates = rates.cell_rates(now, &snapshot.workers);
    let workers = snapshot
        .workers
        .into_iter()
        .map(|w| {
            let lookups = w.cache_hits.saturating_add(w.cache_misses);
            WorkerRow {
                cache_hit_rate: (lookups > 0).then(|| w.cache_hits as f64 / lookups as f64),
                cells_per_s: cell_rates.get(&w.id).copied().unwrap_or(0.0),
                worker: WorkerView {
                    blocked_share: finite_share(w.blocked_share),
                    ..w
                },
            }
        })
        .collect();
    let rate_of = rates.traffic_rates(&snapshot.traffic);
    let traffic = &snapshot.traffic;
    let mut cells = Vec::new();
    for (i, &from) in traffic.workers.iter().enumerate() {
        for (j, &to) in traffic.workers.iter().enumerate() {
            let bytes = cell_bytes(traffic, i, j);
            let bytes_per_s = rate_of.get(&(from, to)).copied().unwrap_or(0.0);
            cells.push(TrafficCell {
                from,
                to,
                bytes,
                bytes_per_s,
            });
        }
    }
    let max_bytes_per_s = cells.iter().map(|c| c.bytes_per_s).fold(0.0, f64::max);
    PageView {
        at_unix_ms: now,
        jobs,
        workers,
        traffic: TrafficView {
            at_unix_ms: traffic.at_unix_ms,
            workers: traffic.workers.clone(),
            cells,
            max_bytes_per_s,
        },
        phases: snapshot.phases,
        frames,
    }
}

/// The job whose frames the page shows: the newest running job, else the
/// newest job that has a frame done.
pub fn focus_job(jobs: &[JobView]) -> Option<JobId> {
    jobs.iter()
        .find(|j| j.state == JobState::Running)
        .or_else(|| jobs.iter().find(|j| j.frames_done > 0))
        .map(|j| j.id)
}

fn job_row(job: JobView, now_ms: u64) -> JobRow {
    let progress = if job.frames_total == 0 {
        0.0
    } else {
        (job.frames_done as f64 / job.frames_total as f64).clamp(0.0, 1.0)
    };
    let end_ms = job.finished_unix_ms.unwrap_or(now_ms);
    let frames_per_s = job
        .started_unix_ms
        .filter(|_| job.frames_done > 0)
        .map(|start| end_ms.saturating_sub(start))
        .filter(|&span_ms| span_ms > 0)
        .map(|span_ms| per_second(u64::from(job.frames_done), span_ms));
    let eta_s = frames_per_s
        .filter(|&fps| job.state == JobState::Running && fps > 0.0)
        .map(|fps| f64::from(job.frames_total.saturating_sub(job.frames_done)) / fps);
    JobRow {
        progress,
        frames_per_s,
        eta_s,
        cancellable: job.state.is_active(),
        job,
    }
}

fn matrix_entries(traffic: &crate::model::TrafficMatrix) -> HashMap<(WorkerId, WorkerId), u64> {
    let mut out = HashMap::new();
    for (i, &from) in traffic.workers.iter().enumerate() {
        for (j, &to) in traffic.workers.iter().enumerate() {
            out.insert((from, to), cell_bytes(traffic, i, j));
        }
    }
    out
}

/// A ragged or short matrix reads as zeros rather than panicking.
fn cell_bytes(traffic: &crate::model::TrafficMatrix, row: usize, col: usize) -> u64 {
    traffic
        .bytes
        .get(row)
        .and_then(|r| r.get(col))
        .copied()
        .unwrap_or(0)
}

fn per_second(count: u64, span_ms: u64) -> f64 {
    if span_ms == 0 {
        0.0
    } else {
        count as f64 * 1000.0 / span_ms as f64
    }
}

fn finite_share(x: f64) -> f64 {
    if x.is_finite() {
        x.clamp(0.0, 1.0)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TrafficMatrix;

    fn matrix(at_ms: u64, bytes: Vec<Vec<u64>>) -> TrafficMatrix {
        TrafficMatrix {
            since_unix_ms: 0,
            at_unix_ms: at_ms,
            workers: vec![1, 2],
            bytes,
        }
    }

    fn rate(r: &HashMap<(WorkerId, WorkerId), f64>, from: WorkerId, to: WorkerId) -> f64 {
        r.get(&(from, to)).copied().unwrap_or(f64::NAN)
    }

    #[test]
    fn rates_are_averages_then_deltas_and_survive_resets() {
        let t = RateTracker::default();
        // First sample: the average since the counters began.
        let r = t.traffic_rates(&matrix(2000, vec![vec![0, 1000], vec![0, 0]]));
        assert_eq!(rate(&r, 1, 2), 500.0);
        // Too soon for a new rate: the last one stands.
        let r = t.traffic_rates(&matrix(2100, vec![vec![0, 9000], vec![0, 0]]));
        assert_eq!(rate(&r, 1, 2), 500.0);
        // One second later: the delta over that second.
        let r = t.traffic_rates(&matrix(3000, vec![vec![0, 4000], vec![0, 0]]));
        assert_eq!(rate(&r, 1, 2), 3000.0);
        // The counter restarted (a new epoch): what it holds is new.
        let r = t.traffic_rates(&matrix(4000, vec![vec![0, 200], vec![0, 0]]));
        assert_eq!(rate(&r, 1, 2), 200.0);
        assert_eq!(rate(&r, 2, 1), 0.0);
    }

    #[test]
    fn cell_rates_start_at_zero_then_follow_the_counter() {
        let worker = |cells_done| WorkerView {
            id: 4,
            name: "w".into(),
            state: crate::model::WorkerState::Busy,
            threads: 1,
            cache_hits: 0,
            cache_misses: 0,
            cache_evictions: 0,
            blocked_share: 0.0,
            cells_done,
            version: "0.1.0".into(),
            refused: 0,
        };
        let t = RateTracker::default();
        assert_eq!(t.cell_rates(1000, &[worker(50)]).get(&4), Some(&0.0));
        assert_eq!(t.cell_rates(1500, &[worker(250)]).get(&4), Some(&400.0));
    }

    #[test]
    fn a_ragged_matrix_reads_as_zeros() {
        let snapshot = Snapshot {
            at_unix_ms: 1000,
            traffic: matrix(1000, vec![vec![5]]),
            ..Snapshot::default()
        };
        let view = page_view(snapshot, &RateTracker::default(), None);
        let bytes: Vec<u64> = view.traffic.cells.iter().map(|c| c.bytes).collect();
        assert_eq!(bytes, vec![5, 0, 0, 0]);
    }

    #[test]
    fn derived_job_figures_are_finite() {
        let job = |state, done, total, started, finished| JobView {
            id: 1,
            name: "j".into(),
            state,
            frames_done: done,
            frames_total: total,
            started_unix_ms: started,
            finished_unix_ms: finished,
            failure: None,
        };
        let queued = job_row(job(JobState::Queued, 0, 0, None, None), 5000);
        assert_eq!(
            (queued.progress, queued.frames_per_s, queued.eta_s),
            (0.0, None, None)
        );
        assert!(queued.cancellable);
        // Started this very millisecond: no span, so no rate.
        let instant = job_row(job(JobState::Running, 1, 4, Some(5000), None), 5000);
        assert_eq!((instant.frames_per_s, instant.eta_s), (None, None));
        let done = job_row(job(JobState::Finished, 4, 4, Some(1000), Some(3000)), 9000);
        assert_eq!(
            (done.progress, done.frames_per_s, done.eta_s),
            (1.0, Some(2.0), None)
        );
        assert!(!done.cancellable);
    }

    #[test]
    fn focus_prefers_the_running_job() {
        let job = |id, state, done| JobView {
            id,
            name: String::new(),
            state,
            frames_done: done,
            frames_total: 4,
            started_unix_ms: None,
            finished_unix_ms: None,
            failure: None,
        };
        let jobs = [
            job(3, JobState::Queued, 0),
            job(2, JobState::Finished, 4),
            job(1, JobState::Running, 1),
        ];
        assert_eq!(focus_job(&jobs), Some(1));
        assert_eq!(focus_job(&jobs[..2]), Some(2));
        assert_eq!(focus_job(&jobs[..1]), None);
    }
}
