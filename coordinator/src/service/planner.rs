//! The planner: epochs are planned on a thread of their own, never under
//! the service's lock and never on the async runtime's threads, so one
//! large job (a 4096³ volume in 16³ cells) cannot starve heartbeats and
//! have live workers declared lost.
//!
//! Invariants:
//! - the service only queues a [`PlanRequest`] under its lock; the plan is
//!   made with the lock released and installed with
//!   [`Service::epoch_planned`], which drops a plan of an epoch that is
//!   over;
//! - a request whose epoch was superseded before it was planned is skipped.

use std::sync::mpsc::Receiver;

use super::epoch::plan_epoch;
use super::{PlanRequest, Service, Shared};

impl Service {
    /// The queue of plan requests, for the one planner ([`spawn`]); `None`
    /// once taken.
    pub fn take_plan_requests(&mut self) -> Option<Receiver<PlanRequest>> {
        self.plans_rx.take()
    }

    /// Plans every queued request now, on this thread (tests drive the
    /// service without a planner thread).
    #[cfg(test)]
    pub(crate) fn plan_queued(&mut self, now_ms: u64) {
        let Some(rx) = self.plans_rx.take() else {
            return;
        };
        while let Ok(req) = rx.try_recv() {
            if self.plan_wanted(req.job, req.epoch) {
                let plan = plan_epoch(&req.resolved, &req.frames, &req.nodes);
                self.epoch_planned(req.job, req.epoch, plan, now_ms);
            }
        }
        self.plans_rx = Some(rx);
    }
}

/// Starts the planner thread of `shared`'s service; it ends when the
/// service is dropped. Does nothing if a planner already runs.
pub fn spawn(shared: &Shared) -> std::io::Result<()> {
    let Some(rx) = shared.lock().take_plan_requests() else {
        return Ok(());
    };
    let shared = shared.clone();
    std::thread::Builder::new()
        .name("planner".into())
        .spawn(move || {
            while let Ok(req) = rx.recv() {
                if !shared.lock().plan_wanted(req.job, req.epoch) {
                    continue;
                }
                let started = std::time::Instant::now();
                let plan = plan_epoch(&req.resolved, &req.frames, &req.nodes);
                tracing::info!(
                    job = req.job,
                    epoch = req.epoch,
                    ms = started.elapsed().as_millis() as u64,
                    "epoch planned"
                );
                let now = shared.now_ms();
                shared.lock().epoch_planned(req.job, req.epoch, plan, now);
            }
        })
        .map(|_| ())
}
