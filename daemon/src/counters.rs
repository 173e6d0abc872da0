//! A worker's counters for one job epoch: the worker measures them, its
//! heartbeat carries them, the coordinator keeps the latest per (epoch,
//! worker) and sums them into job statistics. Heartbeats are the only way
//! counters travel.
//!
//! Invariant: within an epoch every counter only grows, so of two reports
//! the one with the larger [`WorkerCounters::progress`] is the later.

use std::collections::BTreeMap;

/// Counters of one worker in one job epoch.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct WorkerCounters {
    /// The job (0: no job yet).
    pub job: u64,
    /// The epoch.
    pub epoch: u64,
    /// Cells asked of other workers.
    pub cells_requested: u64,
    /// Cells received from peers.
    pub cells_received: u64,
    /// Cells sent to peers.
    pub cells_sent: u64,
    /// Cells dropped from the cache.
    pub cells_evicted: u64,
    /// Home cells loaded from the dataset.
    pub cells_loaded: u64,
    /// Bytes sent to peers.
    pub bytes_sent: u64,
    /// Bytes received from peers.
    pub bytes_received: u64,
    /// Time blocked waiting for cells, ms.
    pub blocked_ms: u64,
    /// Time computing, ms.
    pub busy_ms: u64,
    /// Ray segments that found their cell cached.
    pub cache_hits: u64,
    /// Ray segments that had to wait for a cell.
    pub cache_misses: u64,
    /// Rays postponed for a missing cell.
    pub postponed_rays: u64,
    /// Bytes sent to each worker id (the traffic matrix row).
    pub bytes_to: BTreeMap<u32, u64>,
    /// Samples taken.
    pub samples: u64,
}

impl WorkerCounters {
    /// A monotone measure of how far the epoch has got (the sum of the
    /// counters that only grow).
    pub fn progress(&self) -> u64 {
        [
            self.cells_received,
            self.cells_sent,
            self.cells_loaded,
            self.bytes_sent,
            self.bytes_received,
            self.busy_ms,
            self.blocked_ms,
            self.samples,
        ]
        .iter()
        .fold(0u64, |a, b| a.saturating_add(*b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_grows_with_every_growing_counter() {
        let a = WorkerCounters {
            cells_sent: 3,
            busy_ms: 10,
            ..Default::default()
        };
        let b = WorkerCounters {
            samples: 1,
            ..a.clone()
        };
        assert_eq!(a.progress(), 13);
        assert!(b.progress() > a.progress());
        let huge = WorkerCounters {
            bytes_sent: u64::MAX,
            samples: 5,
            ..Default::default()
        };
        assert_eq!(huge.progress(), u64::MAX);
    }
}
