//! What one job epoch on this worker is made of, shared by the node driver
//! (`runner`) and the cell transport (`net`) so neither imports the other:
//! the epoch's id, the events that reach its driver, and its byte counters.
//!
//! Invariant: plain data and atomics only; no wire types.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use paravol_common::render::sample::PreparedCell;
use paravol_common::schedule::{Msg, NodeId};
use paravol_common::source::SourceError;

/// A job epoch: which job, which membership.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct EpochId {
    /// Job id.
    pub job: u64,
    /// Epoch.
    pub epoch: u64,
}

/// What reaches the driver.
#[derive(Debug)]
pub enum Inbound {
    /// A message from a peer (cells already decoded and prepared).
    Peer {
        /// Sender.
        from: NodeId,
        /// The message.
        msg: Msg,
    },
    /// A home cell finished loading.
    Loaded(Result<Arc<PreparedCell>, SourceError>),
    /// Stop the epoch.
    Stop,
}

/// Byte counters of the transport for one epoch.
#[derive(Debug, Default)]
pub struct Traffic {
    /// Bytes sent.
    pub sent: AtomicU64,
    /// Bytes received.
    pub received: AtomicU64,
    /// Bytes sent per peer id.
    pub sent_to: std::sync::Mutex<HashMap<u32, u64>>,
}

impl Traffic {
    /// Counts `bytes` sent to peer `to`.
    pub fn add_sent(&self, to: u32, bytes: u64) {
        self.sent.fetch_add(bytes, Ordering::Relaxed);
        *self
            .sent_to
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(to)
            .or_default() += bytes;
    }

    /// Counts `bytes` received.
    pub fn add_received(&self, bytes: u64) {
        self.received.fetch_add(bytes, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn traffic_counts_per_peer_and_epochs_order_by_job_then_epoch() {
        let t = Traffic::default();
        t.add_sent(2, 10);
        t.add_sent(2, 5);
        t.add_sent(3, 1);
        t.add_received(7);
        assert_eq!(t.sent.load(Ordering::Relaxed), 16);
        assert_eq!(t.received.load(Ordering::Relaxed), 7);
        assert_eq!(t.sent_to.lock().unwrap()[&2], 15);
        let e = |job, epoch| EpochId { job, epoch };
        assert!(e(1, 9) < e(2, 1));
        assert!(e(2, 1) < e(2, 2));
    }
}
