//! A worker's counters for one job epoch: the worker measures them, its
//! heartbeat carries them, the coordinator keeps the latest per (epoch,
//! worker) and sums them into job statistics. Heartbeats are the only way
//! counters travel.
//!
//! Invariants:
//! - within an epoch every counter only grows, so of two reports the one
//!   with the larger [`WorkerCounters::progress`] is the later;
//! - the counters named `*_lifetime` count since the worker process
//!   started, not per epoch ([`PeerRefusals`] holds them): they never go
//!   down while the process lives, and restart from zero with it. The
//!   refusal counters are not part of `progress` (a flood of refused
//!   messages is no progress of the epoch).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};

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
    /// Cells sent to each worker id.
    pub cells_to: BTreeMap<u32, u64>,
    /// Bytes received from each worker id.
    pub bytes_from: BTreeMap<u32, u64>,
    /// Cells received from each worker id.
    pub cells_from: BTreeMap<u32, u64>,
    /// Samples taken.
    pub samples: u64,
    /// Peer messages the cell layer refused as protocol errors in this
    /// epoch (`CellStats::refused`: a sequence that would break an
    /// invariant of the directory).
    pub cells_refused: u64,
    /// Cell-service calls refused at the gate since the process started
    /// (no certificate, or not a worker's).
    pub gate_refused_lifetime: u64,
    /// Peer messages the worker's router refused since the process
    /// started (malformed, oversized, for an epoch that is not the next,
    /// over the early-message bounds). A slot for `net::Router`'s count.
    pub router_refused_lifetime: u64,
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

    /// Every refused peer message this report counts (the epoch's
    /// protocol errors and the process's gate and router refusals).
    pub fn refused(&self) -> u64 {
        self.cells_refused
            .saturating_add(self.gate_refused_lifetime)
            .saturating_add(self.router_refused_lifetime)
    }
}

/// A worker process's refusals of peer traffic outside any epoch's cell
/// layer, shared by the cell-service gate, the router and the heartbeat.
#[derive(Debug, Default)]
pub struct PeerRefusals {
    gate: AtomicU64,
    router: AtomicU64,
}

impl PeerRefusals {
    /// The gate refused a cell-service call; returns the count so far.
    pub fn gate_refused(&self) -> u64 {
        self.gate.fetch_add(1, Ordering::Relaxed) + 1
    }

    /// The router's refusals so far (it keeps its own count; the worker
    /// copies it here before each heartbeat).
    pub fn set_router_refused(&self, n: u64) {
        self.router.fetch_max(n, Ordering::Relaxed);
    }

    /// Writes the lifetime counts into a report.
    pub fn stamp(&self, c: &mut WorkerCounters) {
        c.gate_refused_lifetime = self.gate.load(Ordering::Relaxed);
        c.router_refused_lifetime = self.router.load(Ordering::Relaxed);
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

    #[test]
    fn refusals_are_stamped_and_summed_but_are_no_progress() {
        let r = PeerRefusals::default();
        assert_eq!(r.gate_refused(), 1);
        assert_eq!(r.gate_refused(), 2);
        r.set_router_refused(5);
        r.set_router_refused(3); // the router's count never goes down
        let mut c = WorkerCounters {
            cells_refused: 4,
            ..Default::default()
        };
        let before = c.progress();
        r.stamp(&mut c);
        assert_eq!((c.gate_refused_lifetime, c.router_refused_lifetime), (2, 5));
        assert_eq!(c.refused(), 11);
        assert_eq!(c.progress(), before);
    }
}
