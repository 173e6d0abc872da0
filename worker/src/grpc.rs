//! The worker's one adapter between the coordinator's protobuf messages
//! and its domain types: assignments in, registrations, tiles and counters
//! out. (Peer cell messages are converted in `paravol_proto`, used by
//! `net`.)
//!
//! Invariants:
//! - the runner never sees a `pb::` type; an assignment that does not
//!   decode (no body, an unknown transport, a job value beyond the limits
//!   of a job file) is refused with the reason;
//! - the job arrives resolved; its store or file is looked up only inside
//!   this worker's own data root.

use std::sync::Arc;

use anyhow::{Context, Result, bail};
use paravol_common::job::{DatasetOpener, ResolvedJob, Transport};
use paravol_daemon::counters::WorkerCounters;
use paravol_proto::{PlanSummary, pb};

use crate::epoch::EpochId;
use crate::net::{PeerAddr, resolve};
use crate::runner::{EpochFailed, TileOut};

/// An epoch to run.
#[derive(Debug, Clone)]
pub struct EpochStart {
    /// Which job and epoch.
    pub epoch: EpochId,
    /// The job as the coordinator resolved it, its dataset inside this
    /// worker's data root.
    pub job: Arc<ResolvedJob>,
    /// The coordinator's plan of the epoch, in brief.
    pub plan: PlanSummary,
    /// The members in node order.
    pub peers: Vec<PeerAddr>,
    /// Job frames still to render.
    pub frames: Vec<u32>,
    /// How the members exchange cells.
    pub transport: Transport,
}

/// What the coordinator asks.
#[derive(Debug, Clone)]
pub enum Order {
    /// Run an epoch.
    Start(EpochStart),
    /// Stop this epoch and older ones of the job.
    Abort(EpochId),
}

/// Decodes an assignment, looking the job's dataset up in `datasets` (this
/// worker's data root).
pub fn order<O: DatasetOpener + ?Sized>(a: pb::Assignment, datasets: &O) -> Result<Order> {
    match a.kind {
        Some(pb::assignment::Kind::Start(s)) => Ok(Order::Start(EpochStart {
            job: Arc::new(
                paravol_proto::job_from_wire(
                    s.job.context("an epoch start without its job")?,
                    datasets,
                )
                .context("the epoch's job")?,
            ),
            plan: paravol_proto::plan_from_wire(
                s.plan.context("an epoch start without its plan summary")?,
            )?,
            epoch: EpochId {
                job: s.job_id,
                epoch: s.epoch,
            },
            transport: paravol_proto::transport_from_wire(s.transport)?,
            peers: s
                .peers
                .into_iter()
                .map(|p| PeerAddr {
                    id: paravol_common::schedule::NodeId(p.worker_id),
                    quic: resolve(&p.quic_addr),
                    grpc: p.grpc_addr,
                    cert: p.quic_cert,
                })
                .collect(),
            frames: s.frames,
        })),
        Some(pb::assignment::Kind::Abort(a)) => Ok(Order::Abort(EpochId {
            job: a.job_id,
            epoch: a.epoch,
        })),
        None => bail!("an assignment without a body"),
    }
}

/// This worker's registration, as sent.
#[derive(Debug, Clone)]
pub struct Hello {
    /// Display name.
    pub name: String,
    /// Advertised gRPC address.
    pub grpc_addr: String,
    /// Advertised QUIC address.
    pub quic_addr: String,
    /// QUIC certificate (DER).
    pub quic_cert: Vec<u8>,
    /// Rendering threads.
    pub threads: u32,
}

/// A registration request.
pub fn register_request(h: &Hello) -> pb::RegisterRequest {
    pb::RegisterRequest {
        name: h.name.clone(),
        grpc_addr: h.grpc_addr.clone(),
        quic_addr: h.quic_addr.clone(),
        quic_cert: h.quic_cert.clone(),
        threads: h.threads,
        version: env!("CARGO_PKG_VERSION").into(),
    }
}

/// A heartbeat carrying the current counters.
pub fn heartbeat(worker: u32, incarnation: u128, counters: WorkerCounters) -> pb::HeartbeatRequest {
    let (incarnation, incarnation_hi) = paravol_proto::incarnation_to_wire(incarnation);
    pb::HeartbeatRequest {
        worker_id: worker,
        incarnation,
        incarnation_hi,
        counters: Some(paravol_proto::counters_to_wire(counters)),
    }
}

/// The refusals of a report, as this worker's own metrics count them.
pub fn refusal_totals(c: &WorkerCounters) -> paravol_dashboard::RefusalTotals {
    paravol_dashboard::RefusalTotals {
        job: c.job,
        epoch: c.epoch,
        protocol: c.cells_refused,
        gate: c.gate_refused_lifetime,
        router: c.router_refused_lifetime,
    }
}

/// Why this worker cannot run an epoch, for the coordinator.
pub fn epoch_failure(f: EpochFailed, worker: u32, incarnation: u128) -> pb::EpochFailureReport {
    let (incarnation, incarnation_hi) = paravol_proto::incarnation_to_wire(incarnation);
    pb::EpochFailureReport {
        worker_id: worker,
        incarnation,
        incarnation_hi,
        job_id: f.epoch.job,
        epoch: f.epoch.epoch,
        causes: f.causes,
        ..Default::default()
    }
}

/// The job and epoch an assignment names, read before it is decoded (so a
/// start that cannot be decoded, e.g. for a dataset this worker lacks, can
/// still be reported as a failure of that epoch).
pub fn assignment_epoch(a: &pb::Assignment) -> Option<EpochId> {
    match &a.kind {
        Some(pb::assignment::Kind::Start(s)) => Some(EpochId {
            job: s.job_id,
            epoch: s.epoch,
        }),
        _ => None,
    }
}

/// The verified worker identity of a peer's cell-service request, put
/// there by `links::cell_service_gate` (`None` in insecure mode): what the
/// cell layer matches against the epoch's members.
pub fn peer_of<T>(request: &tonic::Request<T>) -> Option<&paravol_daemon::tls::PeerIdentity> {
    request
        .extensions()
        .get::<paravol_daemon::tls::PeerIdentity>()
}

/// A finished tile for the coordinator.
pub fn tile(t: TileOut, worker: u32, incarnation: u128) -> pb::TileResult {
    let (incarnation, incarnation_hi) = paravol_proto::incarnation_to_wire(incarnation);
    pb::TileResult {
        job_id: t.epoch.job,
        epoch: t.epoch.epoch,
        worker_id: worker,
        incarnation,
        incarnation_hi,
        frame: t.frame,
        tile: t.tile,
        stripes: t.stripes,
        pixels_zstd: paravol_proto::encode_pixels(&t.pixels),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small scene job, resolved as the coordinator would.
    fn job() -> ResolvedJob {
        paravol_common::job::JobSpec::from_toml(
            "[dataset]\nscene = \"simple\"\nsize = 16\n[path]\nkind = \"orbit\"\naxis = \"y\"\nstart_deg = 0.0\nstep_deg = 5.0\nframes = 6\ndistance = 2.5\nelevation_deg = 10.0\n",
        )
        .unwrap()
        .resolve(&paravol_common::job::ScenesOnly)
        .unwrap()
    }

    #[test]
    fn assignments_decode_and_bad_ones_are_refused() {
        let no_root = &paravol_common::job::ScenesOnly;
        let job = job();
        let start = pb::Assignment {
            kind: Some(pb::assignment::Kind::Start(pb::StartJob {
                job_id: 4,
                epoch: 2,
                job: Some(paravol_proto::job_to_wire(&job).unwrap()),
                plan: Some(pb::PlanSummary {
                    tiles: 4,
                    stripes: 2,
                    phases: Vec::new(),
                }),
                peers: vec![pb::Peer {
                    worker_id: 7,
                    grpc_addr: "127.0.0.1:5".into(),
                    quic_addr: "127.0.0.1:6".into(),
                    quic_cert: vec![1, 2],
                }],
                frames: vec![3, 5],
                transport: pb::Transport::Quic as i32,
            })),
        };
        let Order::Start(s) = order(start.clone(), no_root).unwrap() else {
            panic!("a start")
        };
        assert_eq!(s.epoch, EpochId { job: 4, epoch: 2 });
        assert_eq!(s.transport, Transport::Quic);
        assert_eq!(s.frames, vec![3, 5]);
        assert_eq!(*s.job, job);
        assert_eq!((s.plan.tiles, s.plan.stripes), (4, 2));
        assert_eq!(s.peers[0].quic, Some("127.0.0.1:6".parse().unwrap()));
        let broken = |f: &dyn Fn(&mut pb::StartJob)| {
            let mut a = start.clone();
            if let Some(pb::assignment::Kind::Start(s)) = a.kind.as_mut() {
                f(s);
            }
            order(a, no_root).unwrap_err().to_string()
        };
        assert!(broken(&|s| s.transport = 0).contains("transport"));
        assert!(broken(&|s| s.job = None).contains("without its job"));
        assert!(broken(&|s| s.plan = None).contains("plan summary"));
        // A job value out of bounds, and a store this worker has no root for.
        let width = broken(&|s| s.job.as_mut().unwrap().width = 0);
        assert!(width.contains("the epoch's job"), "{width}");
        let store = broken(&|s| {
            s.job.as_mut().unwrap().dataset =
                Some(pb::resolved_job::Dataset::Store("../outside.pvs".into()))
        });
        assert!(store.contains("the epoch's job"), "{store}");
        assert!(order(pb::Assignment { kind: None }, no_root).is_err());
        let abort = pb::Assignment {
            kind: Some(pb::assignment::Kind::Abort(pb::AbortJob {
                job_id: 4,
                epoch: 3,
            })),
        };
        assert!(matches!(
            order(abort, no_root).unwrap(),
            Order::Abort(EpochId { job: 4, epoch: 3 })
        ));
    }
}
