//! The job queue: jobs wait in submission order and one runs at a time
//! over every live worker.
//!
//! Invariants:
//! - at most one job is active;
//! - a job is in the queue at most once, and jobs start in the order they
//!   were queued, skipping those that are no longer runnable (cancelled
//!   while waiting).

use std::collections::VecDeque;

/// Waiting jobs and the active one.
#[derive(Debug, Default)]
pub struct Queue {
    waiting: VecDeque<u64>,
    active: Option<u64>,
}

impl Queue {
    /// Queues `job` (once).
    pub fn push(&mut self, job: u64) {
        if self.active != Some(job) && !self.waiting.contains(&job) {
            self.waiting.push_back(job);
        }
    }

    /// The running job.
    pub fn active(&self) -> Option<u64> {
        self.active
    }

    /// Jobs waiting to start.
    pub fn waiting(&self) -> impl Iterator<Item = u64> + '_ {
        self.waiting.iter().copied()
    }

    /// Forgets `job`: out of the queue, and no longer active.
    pub fn remove(&mut self, job: u64) {
        self.waiting.retain(|j| *j != job);
        if self.active == Some(job) {
            self.active = None;
        }
    }

    /// With no job active, makes the first waiting job for which
    /// `runnable` holds the active one (dropping the unrunnable ones before
    /// it) and returns it.
    pub fn start_next(&mut self, runnable: impl Fn(u64) -> bool) -> Option<u64> {
        if self.active.is_some() {
            return None;
        }
        while let Some(job) = self.waiting.pop_front() {
            if runnable(job) {
                self.active = Some(job);
                return Some(job);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_job_at_a_time_in_order_skipping_the_unrunnable() {
        let mut q = Queue::default();
        for j in [1, 2, 3, 2] {
            q.push(j);
        }
        assert_eq!(q.waiting().collect::<Vec<_>>(), vec![1, 2, 3]);
        assert_eq!(q.start_next(|_| true), Some(1));
        // Busy: nothing else starts, and the active job is not queued again.
        assert_eq!(q.start_next(|_| true), None);
        q.push(1);
        assert_eq!(q.waiting().collect::<Vec<_>>(), vec![2, 3]);
        q.remove(1);
        assert_eq!(q.active(), None);
        // Job 2 was cancelled while waiting.
        assert_eq!(q.start_next(|j| j != 2), Some(3));
        q.remove(3);
        assert_eq!(q.start_next(|_| true), None);
    }
}
