//! The coordinator's one adapter between protobuf messages and the
//! service's domain types, in both directions.
//!
//! Invariant: every `pb::` ↔ domain conversion of the coordinator is here
//! (the transport's and the counters', shared with the worker, are in
//! `paravol_proto`); wire enums that do not decode are refused, never
//! guessed.

use paravol_proto::counters_to_wire;
use paravol_proto::pb;

use crate::job_store::JobState;
use crate::registry::WorkerHello;
use crate::service::watch::{JobEvent, JobStats};
use crate::service::{
    Assignment, Cancelled, EpochFailure, JobSummary, Registered, Submitted, TileResult, WorkerInfo,
};

/// A registration request.
pub fn hello(r: &pb::RegisterRequest) -> WorkerHello {
    WorkerHello {
        name: r.name.clone(),
        grpc_addr: r.grpc_addr.clone(),
        quic_addr: r.quic_addr.clone(),
        quic_cert: r.quic_cert.clone(),
        threads: r.threads,
        version: r.version.clone(),
    }
}

/// A registration reply.
pub fn registered(r: Registered) -> pb::RegisterReply {
    let (incarnation, incarnation_hi) = paravol_proto::incarnation_to_wire(r.incarnation);
    pb::RegisterReply {
        worker_id: r.worker,
        lease_ms: r.lease_ms,
        incarnation,
        incarnation_hi,
        coordinator_version: env!("CARGO_PKG_VERSION").into(),
    }
}

/// A worker's failure report off the wire.
pub fn epoch_failure(r: pb::EpochFailureReport) -> EpochFailure {
    EpochFailure {
        worker: r.worker_id,
        incarnation: paravol_proto::incarnation_from_wire(r.incarnation, r.incarnation_hi),
        job: r.job_id,
        epoch: r.epoch,
        causes: r.causes,
    }
}

/// A tile off the wire.
pub fn tile(t: pb::TileResult) -> TileResult {
    TileResult {
        job: t.job_id,
        epoch: t.epoch,
        worker: t.worker_id,
        incarnation: paravol_proto::incarnation_from_wire(t.incarnation, t.incarnation_hi),
        frame: t.frame,
        tile: t.tile,
        stripes: t.stripes,
        pixels_zstd: t.pixels_zstd,
    }
}

/// An assignment onto the wire.
pub fn assignment(a: Assignment) -> pb::Assignment {
    use pb::assignment::Kind;
    let kind = match a {
        Assignment::Start(s) => Kind::Start(pb::StartJob {
            job_id: s.job,
            epoch: s.epoch,
            job: Some(
                paravol_proto::job_to_wire(&s.resolved)
                    .expect("invariant: epoch::portable names a dataset in UTF-8"),
            ),
            plan: Some(paravol_proto::plan_to_wire(&s.plan)),
            peers: s
                .peers
                .into_iter()
                .map(|p| pb::Peer {
                    worker_id: p.worker,
                    grpc_addr: p.grpc_addr,
                    quic_addr: p.quic_addr,
                    quic_cert: p.quic_cert,
                })
                .collect(),
            frames: s.frames,
            transport: paravol_proto::transport_to_wire(s.transport) as i32,
        }),
        Assignment::Abort { job, epoch } => Kind::Abort(pb::AbortJob { job_id: job, epoch }),
    };
    pb::Assignment { kind: Some(kind) }
}

/// A job state onto the wire.
pub fn job_state(s: JobState) -> pb::JobState {
    match s {
        JobState::Queued => pb::JobState::Queued,
        JobState::Running => pb::JobState::Running,
        JobState::Finished => pb::JobState::Finished,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
    }
}

/// Job statistics onto the wire.
pub fn stats(s: JobStats) -> pb::JobStats {
    pb::JobStats {
        cells_fetched: s.cells_fetched,
        bytes_on_wire: s.bytes_on_wire,
        cache_hits: s.cache_hits,
        cache_misses: s.cache_misses,
        blocked_ms: s.blocked_ms,
        busy_ms: s.busy_ms,
        ms_per_frame: 0.0,
        workers: s.workers,
        epoch: s.epoch,
        phases: s.phases,
        worker_losses: s.worker_losses,
        lost_detect_ms: s.lost_detect_ms,
    }
}

/// A job event onto the wire.
pub fn event(e: JobEvent) -> pb::JobEvent {
    pb::JobEvent {
        job_id: e.job,
        state: e.state.as_str().into(),
        job_state: job_state(e.state) as i32,
        frames_done: e.frames_done,
        frames_total: e.frames_total,
        frame: e.frame.map_or(-1, i64::from),
        message: e.message,
        stats: e.stats.map(stats),
    }
}

/// A job listing onto the wire.
pub fn jobs(list: Vec<JobSummary>) -> pb::ListJobsReply {
    pb::ListJobsReply {
        jobs: list
            .into_iter()
            .map(|j| pb::JobSummary {
                job_id: j.job,
                name: j.name,
                state: job_state(j.state) as i32,
                frames_done: j.frames_done,
                frames_total: j.frames_total,
                out_dir: j.out_dir.to_string_lossy().into_owned(),
                error: j.error,
            })
            .collect(),
    }
}

/// A worker listing onto the wire.
pub fn workers(list: Vec<WorkerInfo>) -> pb::ListWorkersReply {
    pb::ListWorkersReply {
        workers: list
            .into_iter()
            .map(|w| pb::WorkerInfo {
                worker_id: w.worker,
                name: w.name,
                grpc_addr: w.grpc_addr,
                quic_addr: w.quic_addr,
                threads: w.threads,
                last_seen_ms_ago: w.last_seen_ms_ago,
                counters: Some(counters_to_wire(w.counters)),
                ready: w.ready,
                // The version the worker itself registered with.
                version: w.version,
            })
            .collect(),
    }
}

/// A submission reply.
pub fn submitted(s: Submitted) -> pb::SubmitJobReply {
    pb::SubmitJobReply {
        job_id: s.job,
        frames: s.frames,
        summary: s.summary,
    }
}

/// A cancellation reply.
pub fn cancelled(c: Cancelled) -> pb::CancelJobReply {
    pb::CancelJobReply {
        cancelled: c.cancelled,
        state: job_state(c.state) as i32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_map_one_to_one() {
        let wire: Vec<i32> = JobState::ALL.iter().map(|s| job_state(*s) as i32).collect();
        assert_eq!(wire, vec![1, 2, 3, 4, 5]);
    }
}
