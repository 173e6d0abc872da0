//! Draining a worker (SIGTERM, a rolling restart): the worker stays
//! registered and keeps rendering its current epoch, gets no new epoch,
//! and is released at the job's next written frame, when a new epoch
//! re-deals its tiles to the others; then it leaves.
//!
//! Invariants:
//! - a draining worker is a member of no epoch that starts after its
//!   drain began (`start_epoch` skips it);
//! - the frames already written stay written and are never rendered or
//!   recorded again; partial frames of the epoch it leaves are rendered
//!   again by the new epoch, bit-identical;
//! - an epoch that is still being planned has rendered nothing: a drain
//!   then re-deals it at once;
//! - a drain is accepted only from a live registration (id and fencing
//!   token), like `Leave`; anything else is refused and counted.

use paravol_dashboard::Refusal;

use super::Service;
use crate::job_store::JobId;

/// What the coordinator says to a worker that asks to drain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DrainReply {
    /// The worker owes nothing now (it is in no running epoch, or its
    /// epoch was re-dealt at once): it may leave.
    pub released: bool,
}

impl Service {
    /// Worker `worker` drains: it gets no new epoch, and the epoch it is
    /// in ends at the next written frame. `None` when the registration is
    /// unknown or stale.
    pub fn drain(&mut self, worker: u32, incarnation: u128, now_ms: u64) -> Option<DrainReply> {
        if !self.registry.is_live(worker, incarnation) {
            self.metrics.message_refused(Refusal::Stale);
            return None;
        }
        let first = self.draining.insert(worker);
        if first {
            tracing::info!(
                worker,
                "worker drains: no new epochs; released at the next written frame"
            );
            self.changes.send_replace(());
        }
        let Some(id) = self.active_involving(worker) else {
            return Some(DrainReply { released: true });
        };
        let planned = self.jobs.get(&id).is_some_and(|j| j.epochs.plan.is_some());
        if first {
            let _ = self.store.add_event(
                JobId(id),
                "worker_draining",
                &format!("worker {worker} drains (SIGTERM)"),
                now_ms,
            );
        }
        if !planned {
            // Nothing of the epoch was rendered yet: re-deal it now.
            self.start_epoch(id, now_ms);
            return Some(DrainReply { released: true });
        }
        Some(DrainReply { released: false })
    }

    /// Whether `worker` is draining (it gets no new epoch).
    pub fn is_draining(&self, worker: u32) -> bool {
        self.draining.contains(&worker)
    }
}
