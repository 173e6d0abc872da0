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

/// Peers tracked per epoch in [`Traffic::peers`]: far above any epoch's
/// membership, so a hostile sender id cannot grow the map without bound
/// (traffic from peers past the bound is still in the totals).
pub const PEERS_TRACKED: usize = 1024;

/// What flowed between this worker and one peer in an epoch.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct PeerFlow {
    /// Bytes sent to the peer.
    pub bytes_sent: u64,
    /// Cells sent to the peer (DATA and RETURN messages).
    pub cells_sent: u64,
    /// Bytes received from the peer.
    pub bytes_received: u64,
    /// Cells received from the peer.
    pub cells_received: u64,
}

/// Byte and cell counters of the transport for one epoch.
#[derive(Debug, Default)]
pub struct Traffic {
    /// Bytes sent.
    pub sent: AtomicU64,
    /// Bytes received.
    pub received: AtomicU64,
    /// Per peer id (at most [`PEERS_TRACKED`] peers).
    pub peers: std::sync::Mutex<HashMap<u32, PeerFlow>>,
}

impl Traffic {
    fn peer(&self, id: u32, add: impl FnOnce(&mut PeerFlow)) {
        let mut peers = self.peers.lock().unwrap_or_else(|e| e.into_inner());
        if peers.len() < PEERS_TRACKED || peers.contains_key(&id) {
            add(peers.entry(id).or_default());
        }
    }

    /// Counts a message of `bytes` sent to peer `to`; `cell` when it
    /// carries a cell.
    pub fn add_sent(&self, to: u32, bytes: u64, cell: bool) {
        self.sent.fetch_add(bytes, Ordering::Relaxed);
        self.peer(to, |f| {
            f.bytes_sent += bytes;
            f.cells_sent += u64::from(cell);
        });
    }

    /// Counts `bytes` received (every message the epoch's route took).
    pub fn add_received(&self, bytes: u64) {
        self.received.fetch_add(bytes, Ordering::Relaxed);
    }

    /// Counts a message of `bytes` from peer `from` that was accepted
    /// (decoded and handed on); `cell` when it carries a cell.
    pub fn add_received_from(&self, from: u32, bytes: u64, cell: bool) {
        self.peer(from, |f| {
            f.bytes_received += bytes;
            f.cells_received += u64::from(cell);
        });
    }

    /// A copy of the per-peer flows.
    pub fn flows(&self) -> HashMap<u32, PeerFlow> {
        self.peers.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn traffic_counts_per_peer_and_epochs_order_by_job_then_epoch() {
        let t = Traffic::default();
        t.add_sent(2, 10, true);
        t.add_sent(2, 5, false);
        t.add_sent(3, 1, false);
        t.add_received(7);
        t.add_received_from(3, 7, true);
        assert_eq!(t.sent.load(Ordering::Relaxed), 16);
        assert_eq!(t.received.load(Ordering::Relaxed), 7);
        let flows = t.flows();
        assert_eq!(
            flows[&2],
            PeerFlow {
                bytes_sent: 15,
                cells_sent: 1,
                ..PeerFlow::default()
            }
        );
        assert_eq!((flows[&3].bytes_received, flows[&3].cells_received), (7, 1));
        let e = |job, epoch| EpochId { job, epoch };
        assert!(e(1, 9) < e(2, 1));
        assert!(e(2, 1) < e(2, 2));
    }

    #[test]
    fn hostile_sender_ids_cannot_grow_the_peer_map() {
        let t = Traffic::default();
        for id in 0..(PEERS_TRACKED as u32 + 500) {
            t.add_received_from(id, 1, false);
        }
        t.add_sent(0, 4, true);
        let flows = t.flows();
        assert_eq!(flows.len(), PEERS_TRACKED);
        assert_eq!(flows[&0].bytes_sent, 4, "a tracked peer still counts");
    }
}
