//! Jobs fail loudly: the failures of a job's epochs, counted per worker,
//! the blocklist, and the two ways a member leaves an epoch on a failure
//! (its own report, and the progress watchdog).
//!
//! Invariants:
//! - a member is dropped from an epoch when it reports that it cannot run
//!   it (the cause chain it sends is kept), or when it still owes regions
//!   and delivered none for `progress_timeout_ms` (the watchdog); each drop
//!   counts one failure of that worker in that job, and the epoch counts as
//!   failed once, however many members it drops;
//! - a worker with `blocklist_after` failures in a job gets no more epochs
//!   of it; the job fails after `max_failed_epochs` failed epochs, or when
//!   every live worker is blocklisted, with a reason that names each
//!   failing worker and its latest cause (e.g. "w2: the epoch's job:
//!   dataset.store: capsid512.pvs not found under /srv/volumes");
//! - a report is accepted only from a live registration that is a member
//!   of the job's current epoch; anything else is refused and counted;
//! - a lease that lapses is not a failure of the job (the machine is gone,
//!   and its id never returns); leaving on purpose is not either;
//! - peer reachability ([`partition_verdict`]): members report the peers
//!   of the epoch they cannot reach (connect or keepalive timed out); a
//!   peer named by two or more reporters is dropped, and so is a reporter
//!   that cannot reach a majority of its peers (of at least two); either is
//!   blocklisted for the job at once (it would only fail the next epoch
//!   again) and a new epoch starts; a single report naming a minority of
//!   peers, or any report in a two-member epoch, drops no one.

use std::collections::{BTreeMap, BTreeSet};

use paravol_dashboard::{Failure, Refusal};

use super::{EpochFailure, Service};
use crate::job_store::{JobId, JobState};

/// The failures of one job.
#[derive(Debug, Clone, Default)]
pub struct JobFailures {
    /// Failures per worker id.
    pub per_worker: BTreeMap<u32, u32>,
    /// Each failing worker's latest cause, "name: cause".
    pub causes: BTreeMap<u32, String>,
    /// Workers that get no more epochs of the job.
    pub blocklist: BTreeSet<u32>,
    /// Epochs that ended on a failure.
    pub failed_epochs: u32,
    /// The epoch the reachability reports below are of.
    pub unreachable_epoch: u64,
    /// Per reporter: the members of that epoch it cannot reach.
    pub unreachable: BTreeMap<u32, BTreeSet<u32>>,
}

/// Whom to drop, given who cannot reach whom among `members`: each peer
/// named by two or more reporters, and each reporter that cannot reach a
/// majority of the other members (more than half), with the reason. With
/// two members nobody can tell which side is at fault: nobody is dropped
/// (a dead or stopped peer loses its lease; the watchdog catches the rest).
pub fn partition_verdict(
    reports: &BTreeMap<u32, BTreeSet<u32>>,
    members: &[u32],
) -> Vec<(u32, String)> {
    let mut out: Vec<(u32, String)> = Vec::new();
    let others = members.len().saturating_sub(1);
    for &m in members {
        let named_by: Vec<u32> = reports
            .iter()
            .filter(|(r, peers)| **r != m && members.contains(r) && peers.contains(&m))
            .map(|(r, _)| *r)
            .collect();
        if named_by.len() >= 2 {
            out.push((
                m,
                format!("unreachable from its peers (reported by workers {named_by:?})"),
            ));
        }
    }
    for (&r, peers) in reports {
        let cut: Vec<u32> = peers
            .iter()
            .copied()
            .filter(|p| *p != r && members.contains(p))
            .collect();
        if members.contains(&r)
            && others >= 2
            && 2 * cut.len() > others
            && !out.iter().any(|(w, _)| *w == r)
        {
            out.push((
                r,
                format!(
                    "cannot reach {} of its {others} peers (workers {cut:?}): cut off from the cluster",
                    cut.len()
                ),
            ));
        }
    }
    out
}

impl JobFailures {
    /// Whether `worker` is blocklisted for this job.
    pub fn blocked(&self, worker: u32) -> bool {
        self.blocklist.contains(&worker)
    }

    /// Counts a failure of `worker` (cause `cause`); true when this put it
    /// on the blocklist.
    pub fn count(&mut self, worker: u32, cause: String, blocklist_after: u32) -> bool {
        let n = self.per_worker.entry(worker).or_default();
        *n += 1;
        self.causes.insert(worker, cause);
        *n >= blocklist_after && self.blocklist.insert(worker)
    }

    /// Every failing worker's latest cause, in id order.
    pub fn summary(&self) -> String {
        self.causes.values().cloned().collect::<Vec<_>>().join("; ")
    }

    /// Why no worker may run the job any more.
    pub fn blocked_reason(&self, blocklist_after: u32) -> String {
        format!(
            "every live worker failed this job {blocklist_after} or more times and is blocklisted: {}",
            self.summary()
        )
    }
}

impl Service {
    /// A worker reports that it cannot start or continue an epoch. Returns
    /// whether the report was accepted (a live member of the job's current
    /// epoch).
    pub fn report_failure(&mut self, f: EpochFailure, now_ms: u64) -> bool {
        if !self.is_member(&f) {
            self.metrics.message_refused(Refusal::Stale);
            tracing::info!(
                worker = f.worker,
                job = f.job,
                epoch = f.epoch,
                "refused a failure report of a stale registration or epoch"
            );
            return false;
        }
        let cause = if f.causes.is_empty() {
            "no cause given".to_string()
        } else {
            f.causes.join(": ")
        };
        tracing::warn!(worker = f.worker, job = f.job, epoch = f.epoch, %cause, "a worker cannot run its epoch");
        self.drop_members(f.job, &[(f.worker, cause)], false, now_ms);
        true
    }

    /// Whether the reporter of `f` is a live member of its job's current
    /// epoch (else the report is refused and counted).
    fn is_member(&self, f: &EpochFailure) -> bool {
        let member = self.registry.is_live(f.worker, f.incarnation)
            && self.jobs.get(&f.job).is_some_and(|j| {
                j.state == JobState::Running
                    && j.epochs.epoch == f.epoch
                    && j.epochs.involves(f.worker)
            });
        if !member {
            self.metrics.message_refused(Refusal::Stale);
            tracing::info!(
                worker = f.worker,
                job = f.job,
                epoch = f.epoch,
                "refused a failure report of a stale registration or epoch"
            );
        }
        member
    }

    /// A member reports peers of its epoch it cannot reach (`f.causes`
    /// says how). Returns whether the report was accepted. Drops whom
    /// [`partition_verdict`] names, blocklisted for the job, and starts a
    /// new epoch; otherwise keeps the report for the next one.
    pub fn report_unreachable(&mut self, f: EpochFailure, peers: &[u32], now_ms: u64) -> bool {
        if !self.is_member(&f) {
            return false;
        }
        let Some(job) = self.jobs.get_mut(&f.job) else {
            return false;
        };
        let failures = &mut job.failures;
        if failures.unreachable_epoch != f.epoch {
            failures.unreachable_epoch = f.epoch;
            failures.unreachable.clear();
        }
        let members = job.epochs.nodes.clone();
        failures.unreachable.entry(f.worker).or_default().extend(
            peers
                .iter()
                .copied()
                .filter(|p| *p != f.worker && members.contains(p)),
        );
        let verdict = partition_verdict(&failures.unreachable, &members);
        tracing::warn!(
            worker = f.worker,
            job = f.job,
            epoch = f.epoch,
            ?peers,
            causes = %f.causes.join(": "),
            drop = ?verdict.iter().map(|v| v.0).collect::<Vec<_>>(),
            "a worker cannot reach peers"
        );
        if verdict.is_empty() {
            return true;
        }
        tracing::warn!(job = f.job, epoch = f.epoch, workers = ?verdict, "partition: dropping the cut-off workers");
        // A worker dropped because its peers cannot reach it is lost to
        // the job as surely as one whose lease lapsed (a kill -9 is found
        // this way first, within the peer timeout): count it, with the time
        // since its last heartbeat as the time to detect.
        let silent: Vec<u64> = verdict
            .iter()
            .map(|(w, _)| {
                self.registry
                    .get(*w)
                    .map_or(0, |e| now_ms.saturating_sub(e.last_seen_ms))
            })
            .collect();
        if let Some(job) = self.jobs.get_mut(&f.job) {
            job.worker_losses += silent.len() as u64;
            job.detect_ms.extend(silent);
        }
        self.drop_members(f.job, &verdict, true, now_ms);
        true
    }

    /// The progress watchdog: drops the members of the active epoch that
    /// owe regions and delivered none for the configured time.
    pub(super) fn watchdog(&mut self, now_ms: u64) {
        let Some(id) = self.queue.active() else {
            return;
        };
        let timeout = self.policy.progress_timeout_ms;
        let stalled = match self.jobs.get(&id) {
            Some(j) if j.state == JobState::Running => j.epochs.stalled(now_ms, timeout),
            _ => return,
        };
        if stalled.is_empty() {
            return;
        }
        let dropped: Vec<(u32, String)> = stalled
            .into_iter()
            .map(|w| {
                (
                    w,
                    format!("delivered no tile for {timeout} ms while it still owed tiles (progress_timeout_ms)"),
                )
            })
            .collect();
        tracing::warn!(job = id, workers = ?dropped.iter().map(|d| d.0).collect::<Vec<_>>(), "the progress watchdog drops idle members");
        self.drop_members(id, &dropped, false, now_ms);
    }

    /// Drops `members` (with their causes) from job `id`'s epoch: counts
    /// their failures and the failed epoch (`blocklist`: and blocklists
    /// them at once), then fails the job or starts a new epoch without the
    /// blocklisted.
    fn drop_members(&mut self, id: u64, members: &[(u32, String)], blocklist: bool, now_ms: u64) {
        let (after, max_epochs) = (self.policy.blocklist_after, self.policy.max_failed_epochs);
        let mut events = Vec::new();
        let Some(job) = self.jobs.get_mut(&id) else {
            return;
        };
        for (worker, cause) in members {
            let name = self
                .registry
                .get(*worker)
                .map_or_else(|| format!("worker {worker}"), |w| w.name.clone());
            let mut blocked = job
                .failures
                .count(*worker, format!("{name}: {cause}"), after);
            if blocklist {
                blocked |= job.failures.blocklist.insert(*worker);
            }
            let n = job.failures.per_worker.get(worker).copied().unwrap_or(0);
            events.push(format!(
                "{name} (worker {worker}) failed ({n} of {after}{}): {cause}",
                if blocked { ", now blocklisted" } else { "" }
            ));
            self.metrics.failure(Failure::Epoch);
        }
        job.failures.failed_epochs += 1;
        let failed_epochs = job.failures.failed_epochs;
        let summary = job.failures.summary();
        for e in &events {
            let _ = self.store.add_event(JobId(id), "worker_failed", e, now_ms);
        }
        if failed_epochs >= max_epochs {
            self.fail(
                id,
                &format!(
                    "{failed_epochs} epochs failed (max_failed_epochs {max_epochs}): {summary}"
                ),
                now_ms,
            );
            return;
        }
        self.start_epoch(id, now_ms);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failures_count_per_worker_and_blocklist_at_the_threshold() {
        let mut f = JobFailures::default();
        assert!(!f.count(2, "w2: dataset missing".into(), 2));
        assert!(!f.blocked(2));
        assert!(f.count(2, "w2: dataset still missing".into(), 2));
        assert!(f.blocked(2));
        assert!(!f.count(2, "w2: again".into(), 2), "blocklisted once");
        f.count(1, "w1: thread panicked".into(), 2);
        assert_eq!(f.summary(), "w1: thread panicked; w2: again");
        assert!(f.blocked_reason(2).contains("w2: again"));
    }

    fn reports(list: &[(u32, &[u32])]) -> BTreeMap<u32, BTreeSet<u32>> {
        list.iter()
            .map(|(r, p)| (*r, p.iter().copied().collect()))
            .collect()
    }

    fn dropped(list: &[(u32, &[u32])], members: &[u32]) -> Vec<u32> {
        partition_verdict(&reports(list), members)
            .into_iter()
            .map(|v| v.0)
            .collect()
    }

    #[test]
    fn a_worker_cut_off_from_its_peers_is_the_one_dropped() {
        let members = [1, 2, 3, 4];
        // One reporter naming one of three peers: nobody yet.
        assert!(dropped(&[(1, &[3])], &members).is_empty());
        // A second reporter names the same peer: that peer goes.
        assert_eq!(dropped(&[(1, &[3]), (2, &[3])], &members), vec![3]);
        // The cut-off worker reports first: it cannot reach a majority.
        assert_eq!(dropped(&[(3, &[1, 2, 4])], &members), vec![3]);
        assert_eq!(dropped(&[(3, &[1, 2])], &members), vec![3]);
        // Both views agree: dropped once.
        assert_eq!(
            dropped(&[(3, &[1, 2, 4]), (1, &[3]), (2, &[3])], &members),
            vec![3]
        );
        // Two of four peers of five is not a majority; non-members and
        // self-reports do not count.
        assert!(dropped(&[(1, &[2, 3, 1, 9])], &[1, 2, 3, 4, 5]).is_empty());
        // Two workers that cannot reach each other: no verdict (the one
        // that is really gone loses its lease).
        assert!(dropped(&[(1, &[2])], &[1, 2]).is_empty());
        assert!(dropped(&[(1, &[2]), (2, &[1])], &[1, 2]).is_empty());
        // Three: a reporter cut from both others goes.
        assert_eq!(dropped(&[(1, &[2, 3])], &[1, 2, 3]), vec![1]);
        assert!(dropped(&[(1, &[2])], &[1, 2, 3]).is_empty());
        // A reporter outside the epoch names nobody.
        assert!(dropped(&[(9, &[3]), (1, &[3])], &members).is_empty());
    }
}
