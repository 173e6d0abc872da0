//! The worker's one adapter between the coordinator's protobuf messages
//! and its domain types: assignments in, registrations, tiles and counters
//! out. (Peer cell messages are converted in `paravol_proto`, used by
//! `net`.)
//!
//! Invariant: the runner never sees a `pb::` type; an assignment that does
//! not decode (no body, an unknown transport) is refused with the reason.

use anyhow::{Result, bail};
use paravol_common::job::Transport;
use paravol_daemon::counters::WorkerCounters;
use paravol_proto::pb;

use crate::epoch::EpochId;
use crate::net::{PeerAddr, resolve};
use crate::runner::TileOut;

/// An epoch to run.
#[derive(Debug, Clone)]
pub struct EpochStart {
    /// Which job and epoch.
    pub epoch: EpochId,
    /// The job spec (TOML).
    pub spec_toml: String,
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

/// Decodes an assignment.
pub fn order(a: pb::Assignment) -> Result<Order> {
    match a.kind {
        Some(pb::assignment::Kind::Start(s)) => Ok(Order::Start(EpochStart {
            epoch: EpochId {
                job: s.job_id,
                epoch: s.epoch,
            },
            transport: paravol_proto::transport_from_wire(s.transport)?,
            spec_toml: s.spec_toml,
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
pub fn heartbeat(worker: u32, incarnation: u64, counters: WorkerCounters) -> pb::HeartbeatRequest {
    pb::HeartbeatRequest {
        worker_id: worker,
        incarnation,
        counters: Some(paravol_proto::counters_to_wire(counters)),
    }
}

/// A finished tile for the coordinator.
pub fn tile(t: TileOut, worker: u32, incarnation: u64) -> pb::TileResult {
    pb::TileResult {
        job_id: t.epoch.job,
        epoch: t.epoch.epoch,
        worker_id: worker,
        incarnation,
        frame: t.frame,
        tile: t.tile,
        stripes: t.stripes,
        pixels_zstd: paravol_proto::encode_pixels(&t.pixels),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn assignments_decode_and_bad_ones_are_refused() {
        let start = pb::Assignment {
            kind: Some(pb::assignment::Kind::Start(pb::StartJob {
                job_id: 4,
                epoch: 2,
                spec_toml: "name = \"x\"".into(),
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
        let Order::Start(s) = order(start.clone()).unwrap() else {
            panic!("a start")
        };
        assert_eq!(s.epoch, EpochId { job: 4, epoch: 2 });
        assert_eq!(s.transport, Transport::Quic);
        assert_eq!(s.frames, vec![3, 5]);
        assert_eq!(s.peers[0].quic, Some("127.0.0.1:6".parse().unwrap()));
        let mut unknown = start;
        if let Some(pb::assignment::Kind::Start(s)) = unknown.kind.as_mut() {
            s.transport = 0;
        }
        assert!(order(unknown).is_err());
        assert!(order(pb::Assignment { kind: None }).is_err());
        let abort = pb::Assignment {
            kind: Some(pb::assignment::Kind::Abort(pb::AbortJob {
                job_id: 4,
                epoch: 3,
            })),
        };
        assert!(matches!(
            order(abort).unwrap(),
            Order::Abort(EpochId { job: 4, epoch: 3 })
        ));
    }
}
