//! paravol's wire types (generated from `proto/paravol.proto`) and the one
//! place that converts between them and the domain types of `paravol-common`
//! and `paravol-daemon` (the workers' counters).
//!
//! Invariants:
//! - cells travel as their native voxel blocks (apron included),
//!   little-endian, zstd-compressed; decoding never allocates more than the
//!   block size the job's grid implies, so a hostile message cannot make a
//!   receiver allocate without bound;
//! - tile pixels travel as f32 RGBA bits, so a frame assembled from tiles is
//!   bit-identical to the frame the worker rendered.
#![deny(missing_docs)]
#![forbid(unsafe_code)]

use std::sync::Arc;

use paravol_common::cell::{CellData, CellGrid, CellId};
use paravol_common::job::Transport;
use paravol_common::render::sample::PreparedCell;
use paravol_common::schedule::{Msg, NodeId};
use paravol_common::volume::{VoxelData, VoxelType};
use paravol_daemon::counters::WorkerCounters;

/// The generated messages and services.
#[allow(
    missing_docs,
    clippy::all,
    clippy::pedantic,
    missing_debug_implementations
)]
pub mod pb {
    tonic::include_proto!("paravol.v1");
}

pub mod job;

pub use job::{PlanSummary, job_from_wire, job_to_wire, plan_from_wire, plan_to_wire};

/// Largest message either service accepts (64 MiB).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// zstd level for cells and tiles on the wire.
pub const WIRE_ZSTD_LEVEL: i32 = 1;

/// Errors decoding wire data.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WireError {
    /// A message lacks a required part.
    #[error("malformed message: {0}")]
    Malformed(String),
    /// A cell id is outside the job's grid.
    #[error("cell {cell} is outside the grid of {count} cells")]
    NoSuchCell {
        /// The id.
        cell: u32,
        /// Cells in the grid.
        count: u32,
    },
    /// Compressed data is corrupt or decompresses to the wrong size.
    #[error("{what}: {reason}")]
    Corrupt {
        /// What was being decoded.
        what: String,
        /// Why it failed.
        reason: String,
    },
}

/// A decoded peer message. Cell payloads are still compressed: decompress
/// and prepare them off the async runtime with [`decode_cell`].
#[derive(Debug)]
pub enum Incoming {
    /// A control message, ready to hand to the node.
    Control(Msg),
    /// DATA or RETURN carrying a cell.
    Cell {
        /// The cell.
        cell: CellId,
        /// Tracked copy (DATA) or not.
        tracked: bool,
        /// RETURN rather than DATA.
        is_return: bool,
        /// zstd-compressed native voxels.
        voxels_zstd: Vec<u8>,
    },
}

/// Compresses `raw` at [`WIRE_ZSTD_LEVEL`] with this thread's zstd context,
/// kept from one message to the next (a `perf` profile of a 1-worker job
/// had `ZSTD_createCCtx`, a new context per tile, at 2.7% of the worker's
/// samples, beside 2.5% for compressing the blocks; reusing it changed the
/// job's wall time by less than the VM's noise). The bytes are those of
/// `zstd::bulk::compress` (a one-shot compression with the same parameters
/// on a reset context). One context stays allocated per thread that sends.
fn compress_wire(raw: &[u8]) -> Vec<u8> {
    thread_local! {
        static COMPRESSOR: std::cell::RefCell<Option<zstd::bulk::Compressor<'static>>> =
            const { std::cell::RefCell::new(None) };
    }
    COMPRESSOR
        .with(|c| {
            let mut c = c.borrow_mut();
            if c.is_none() {
                *c = zstd::bulk::Compressor::new(WIRE_ZSTD_LEVEL).ok();
            }
            match c.as_mut() {
                Some(z) => z.compress(raw),
                None => zstd::bulk::compress(raw, WIRE_ZSTD_LEVEL),
            }
        })
        .expect("invariant: compressing to a growable buffer cannot fail")
}

/// Decompresses at most `capacity` bytes with this thread's zstd context
/// (as `zstd::bulk::decompress`, which fails on anything larger).
fn decompress_wire(bytes: &[u8], capacity: usize) -> std::io::Result<Vec<u8>> {
    thread_local! {
        static DECOMPRESSOR: std::cell::RefCell<Option<zstd::bulk::Decompressor<'static>>> =
            const { std::cell::RefCell::new(None) };
    }
    DECOMPRESSOR.with(|d| {
        let mut d = d.borrow_mut();
        if d.is_none() {
            *d = zstd::bulk::Decompressor::new().ok();
        }
        match d.as_mut() {
            Some(z) => z.decompress(bytes, capacity),
            None => zstd::bulk::decompress(bytes, capacity),
        }
    })
}

/// Compresses a cell's native voxels for the wire.
pub fn encode_cell(cell: &PreparedCell, ty: VoxelType) -> Vec<u8> {
    compress_wire(&cell.to_cell_data(ty).voxels.to_le_bytes())
}

/// Decompresses a cell, refusing anything but exactly one block of the
/// job's grid.
pub fn decode_cell(
    cell: CellId,
    bytes: &[u8],
    grid: &CellGrid,
    ty: VoxelType,
) -> Result<CellData, WireError> {
    if cell.0 >= grid.n_cells() {
        return Err(WireError::NoSuchCell {
            cell: cell.0,
            count: grid.n_cells(),
        });
    }
    let want = grid.block_voxels() * ty.size_bytes();
    let corrupt = |reason: String| WireError::Corrupt {
        what: format!("{cell}"),
        reason,
    };
    let raw = decompress_wire(bytes, want).map_err(|e| corrupt(format!("zstd: {e}")))?;
    if raw.len() != want {
        return Err(corrupt(format!(
            "decompresses to {} bytes, not the block's {want}",
            raw.len()
        )));
    }
    let voxels =
        VoxelData::from_le_bytes(ty, &raw).ok_or_else(|| corrupt("bad voxel bytes".into()))?;
    if let Some(i) = voxels.first_non_finite() {
        return Err(corrupt(format!("voxel {i} is not finite")));
    }
    Ok(CellData::from_block(
        cell,
        grid.coords(cell),
        grid.cell_size(),
        voxels,
    ))
}

/// Encodes a node message for a peer.
pub fn encode_peer(
    job: u64,
    epoch: u64,
    from: NodeId,
    msg: &Msg,
    ty: VoxelType,
) -> pb::PeerMessage {
    use pb::peer_message::Msg as M;
    let cref = |c: CellId| pb::CellRef { cell: c.0 };
    let body = match msg {
        Msg::Rqst {
            cell,
            requester,
            tracked,
        } => M::Rqst(pb::Rqst {
            cell: cell.0,
            requester: requester.0,
            tracked: *tracked,
        }),
        Msg::Frwd { cell, requester } => M::Frwd(pb::Frwd {
            cell: cell.0,
            requester: requester.0,
        }),
        Msg::Data { cell, tracked } => M::Data(pb::CellData {
            cell: cell.id.0,
            tracked: *tracked,
            voxels_zstd: encode_cell(cell, ty),
        }),
        Msg::Return { cell } => M::Ret(pb::CellData {
            cell: cell.id.0,
            tracked: true,
            voxels_zstd: encode_cell(cell, ty),
        }),
        Msg::InvRqst { cell } => M::InvRqst(cref(*cell)),
        Msg::Inv { cell } => M::Inv(cref(*cell)),
        Msg::Dinv { cell } => M::Dinv(cref(*cell)),
        Msg::ReturnAck { cell } => M::ReturnAck(cref(*cell)),
        Msg::NbrRqst { cell } => M::NbrRqst(cref(*cell)),
        Msg::Miss { cell } => M::Miss(cref(*cell)),
    };
    pb::PeerMessage {
        job_id: job,
        epoch,
        from: from.0,
        msg: Some(body),
    }
}

/// Decodes a peer message (cells still compressed).
pub fn decode_peer(pm: pb::PeerMessage, n_cells: u32) -> Result<(NodeId, Incoming), WireError> {
    use pb::peer_message::Msg as M;
    let check = |c: u32| {
        if c < n_cells {
            Ok(CellId(c))
        } else {
            Err(WireError::NoSuchCell {
                cell: c,
                count: n_cells,
            })
        }
    };
    let from = NodeId(pm.from);
    let msg = pm
        .msg
        .ok_or_else(|| WireError::Malformed("a peer message without a body".into()))?;
    let control = |m| Ok((from, Incoming::Control(m)));
    match msg {
        M::Rqst(r) => control(Msg::Rqst {
            cell: check(r.cell)?,
            requester: NodeId(r.requester),
            tracked: r.tracked,
        }),
        M::Frwd(f) => control(Msg::Frwd {
            cell: check(f.cell)?,
            requester: NodeId(f.requester),
        }),
        M::Data(d) => Ok((
            from,
            Incoming::Cell {
                cell: check(d.cell)?,
                tracked: d.tracked,
                is_return: false,
                voxels_zstd: d.voxels_zstd,
            },
        )),
        M::Ret(d) => Ok((
            from,
            Incoming::Cell {
                cell: check(d.cell)?,
                tracked: true,
                is_return: true,
                voxels_zstd: d.voxels_zstd,
            },
        )),
        M::InvRqst(c) => control(Msg::InvRqst {
            cell: check(c.cell)?,
        }),
        M::Inv(c) => control(Msg::Inv {
            cell: check(c.cell)?,
        }),
        M::Dinv(c) => control(Msg::Dinv {
            cell: check(c.cell)?,
        }),
        M::ReturnAck(c) => control(Msg::ReturnAck {
            cell: check(c.cell)?,
        }),
        M::NbrRqst(c) => control(Msg::NbrRqst {
            cell: check(c.cell)?,
        }),
        M::Miss(c) => control(Msg::Miss {
            cell: check(c.cell)?,
        }),
    }
}

/// Builds the node message for a decoded, prepared cell.
pub fn cell_message(cell: Arc<PreparedCell>, tracked: bool, is_return: bool) -> Msg {
    if is_return {
        Msg::Return { cell }
    } else {
        Msg::Data { cell, tracked }
    }
}

/// The wire form of a transport (the one place it is converted).
pub fn transport_to_wire(t: Transport) -> pb::Transport {
    match t {
        Transport::Grpc => pb::Transport::Grpc,
        Transport::Quic => pb::Transport::Quic,
    }
}

/// A transport from the wire; an unknown or unset value is malformed.
pub fn transport_from_wire(raw: i32) -> Result<Transport, WireError> {
    match pb::Transport::try_from(raw) {
        Ok(pb::Transport::Grpc) => Ok(Transport::Grpc),
        Ok(pb::Transport::Quic) => Ok(Transport::Quic),
        Ok(pb::Transport::Unspecified) | Err(_) => Err(WireError::Malformed(format!(
            "transport {raw} is neither gRPC nor QUIC"
        ))),
    }
}

/// Counters off the wire.
pub fn counters_from_wire(c: pb::WorkerCounters) -> WorkerCounters {
    WorkerCounters {
        job: c.job_id,
        epoch: c.epoch,
        cells_requested: c.cells_requested,
        cells_received: c.cells_received,
        cells_sent: c.cells_sent,
        cells_evicted: c.cells_evicted,
        cells_loaded: c.cells_loaded,
        bytes_sent: c.bytes_sent,
        bytes_received: c.bytes_received,
        blocked_ms: c.blocked_ms,
        busy_ms: c.busy_ms,
        cache_hits: c.cache_hits,
        cache_misses: c.cache_misses,
        postponed_rays: c.postponed_rays,
        bytes_to: c.bytes_to.into_iter().collect(),
        cells_to: c.cells_to.into_iter().collect(),
        bytes_from: c.bytes_from.into_iter().collect(),
        cells_from: c.cells_from.into_iter().collect(),
        samples: c.samples,
        cells_refused: c.cells_refused,
        gate_refused_lifetime: c.gate_refused_lifetime,
        router_refused_lifetime: c.router_refused_lifetime,
    }
}

/// Counters onto the wire.
pub fn counters_to_wire(c: WorkerCounters) -> pb::WorkerCounters {
    pb::WorkerCounters {
        job_id: c.job,
        epoch: c.epoch,
        cells_requested: c.cells_requested,
        cells_received: c.cells_received,
        cells_sent: c.cells_sent,
        cells_evicted: c.cells_evicted,
        cells_loaded: c.cells_loaded,
        bytes_sent: c.bytes_sent,
        bytes_received: c.bytes_received,
        blocked_ms: c.blocked_ms,
        busy_ms: c.busy_ms,
        cache_hits: c.cache_hits,
        cache_misses: c.cache_misses,
        postponed_rays: c.postponed_rays,
        bytes_to: c.bytes_to.into_iter().collect(),
        cells_to: c.cells_to.into_iter().collect(),
        bytes_from: c.bytes_from.into_iter().collect(),
        cells_from: c.cells_from.into_iter().collect(),
        samples: c.samples,
        cells_refused: c.cells_refused,
        gate_refused_lifetime: c.gate_refused_lifetime,
        router_refused_lifetime: c.router_refused_lifetime,
    }
}

/// Compresses a tile's pixels (f32 RGBA bits, little-endian).
pub fn encode_pixels(pixels: &[[f32; 4]]) -> Vec<u8> {
    let mut raw = Vec::with_capacity(pixels.len() * 16);
    for c in pixels.iter().flatten() {
        raw.extend_from_slice(&c.to_le_bytes());
    }
    compress_wire(&raw)
}

/// Decompresses a tile's pixels, refusing anything but `n_pixels` pixels.
pub fn decode_pixels(bytes: &[u8], n_pixels: usize) -> Result<Vec<[f32; 4]>, WireError> {
    let want = n_pixels * 16;
    let corrupt = |reason: String| WireError::Corrupt {
        what: "tile pixels".into(),
        reason,
    };
    let raw = decompress_wire(bytes, want).map_err(|e| corrupt(format!("zstd: {e}")))?;
    if raw.len() != want {
        return Err(corrupt(format!("{} bytes, not {want}", raw.len())));
    }
    Ok(raw
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8), f(12)]
        })
        .collect())
}

/// A 128-bit fencing token as its two wire halves `(incarnation,
/// incarnation_hi)`: the low and the high 64 bits.
pub fn incarnation_to_wire(token: u128) -> (u64, u64) {
    (token as u64, (token >> 64) as u64)
}

/// A 128-bit fencing token from its two wire halves (low, high).
pub fn incarnation_from_wire(lo: u64, hi: u64) -> u128 {
    (u128::from(hi) << 64) | u128::from(lo)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reused_contexts_give_the_one_shot_bytes_and_keep_the_size_bound() {
        let inputs: Vec<Vec<u8>> = vec![
            vec![0u8; 4096],
            (0..70_000u32)
                .flat_map(|i| i.wrapping_mul(2_654_435_761).to_le_bytes())
                .collect(),
            b"a short message".to_vec(),
            Vec::new(),
            vec![7u8; 1 << 20],
        ];
        // Twice over, so every input after the first meets a used context.
        for raw in inputs.iter().chain(&inputs) {
            let z = compress_wire(raw);
            assert_eq!(z, zstd::bulk::compress(raw, WIRE_ZSTD_LEVEL).unwrap());
            assert_eq!(&decompress_wire(&z, raw.len()).unwrap(), raw);
            if !raw.is_empty() {
                assert!(decompress_wire(&z, raw.len() - 1).is_err());
            }
        }
        // A failed decompression leaves the context usable.
        assert!(decompress_wire(b"garbage", 100).is_err());
        let z = compress_wire(&inputs[0]);
        assert_eq!(decompress_wire(&z, 4096).unwrap(), inputs[0]);
    }

    #[test]
    fn incarnations_travel_as_two_halves() {
        for t in [
            0u128,
            1,
            u128::from(u64::MAX),
            u128::MAX,
            0x0123_4567_89ab_cdef_fedc_ba98_7654_3210,
        ] {
            let (lo, hi) = incarnation_to_wire(t);
            assert_eq!(incarnation_from_wire(lo, hi), t);
        }
        assert_eq!(incarnation_to_wire(1u128 << 64), (0, 1));
    }
    use paravol_common::scene::{SceneSource, make_scene};
    use paravol_common::source::CellSource;

    #[test]
    fn cells_round_trip_bit_for_bit_and_bad_bytes_are_refused() {
        let src = SceneSource::new(make_scene("density", 32).unwrap(), 8).unwrap();
        let grid = src.grid();
        for id in [CellId(0), CellId(21), CellId(63)] {
            let raw = src.load_cell(id).unwrap();
            let prepared = Arc::new(PreparedCell::new(&raw, None));
            let msg = Msg::Data {
                cell: prepared,
                tracked: true,
            };
            let pm = encode_peer(7, 3, NodeId(2), &msg, VoxelType::F32);
            let (from, incoming) = decode_peer(pm, grid.n_cells()).unwrap();
            assert_eq!(from, NodeId(2));
            let Incoming::Cell {
                cell, voxels_zstd, ..
            } = incoming
            else {
                panic!("a cell message")
            };
            let back = decode_cell(cell, &voxels_zstd, &grid, VoxelType::F32).unwrap();
            assert_eq!(back, raw);
        }
        // Wrong size, garbage, out-of-grid ids.
        let small = zstd::bulk::compress(&[0u8; 10], 1).unwrap();
        assert!(decode_cell(CellId(0), &small, &grid, VoxelType::F32).is_err());
        assert!(decode_cell(CellId(0), b"garbage", &grid, VoxelType::F32).is_err());
        assert!(matches!(
            decode_cell(CellId(10_000), &small, &grid, VoxelType::F32),
            Err(WireError::NoSuchCell { .. })
        ));
        // A zstd bomb: far more than one block.
        let bomb = zstd::bulk::compress(&vec![0u8; 64 << 20], 19).unwrap();
        assert!(decode_cell(CellId(0), &bomb, &grid, VoxelType::F32).is_err());
        let pm = pb::PeerMessage {
            job_id: 1,
            epoch: 1,
            from: 0,
            msg: None,
        };
        assert!(decode_peer(pm, 10).is_err());
    }

    #[test]
    fn transports_round_trip_and_unknown_ones_are_refused() {
        for t in [Transport::Grpc, Transport::Quic] {
            assert_eq!(transport_from_wire(transport_to_wire(t) as i32).unwrap(), t);
        }
        assert!(transport_from_wire(0).is_err());
        assert!(transport_from_wire(99).is_err());
    }

    #[test]
    fn counters_survive_the_round_trip() {
        let c = WorkerCounters {
            job: 3,
            epoch: 2,
            cells_requested: 1,
            cells_received: 2,
            cells_sent: 3,
            cells_evicted: 4,
            cells_loaded: 5,
            bytes_sent: 6,
            bytes_received: 7,
            blocked_ms: 8,
            busy_ms: 9,
            cache_hits: 10,
            cache_misses: 11,
            postponed_rays: 12,
            bytes_to: [(1, 13), (4, 14)].into(),
            cells_to: [(1, 2)].into(),
            bytes_from: [(4, 19)].into(),
            cells_from: [(4, 1)].into(),
            samples: 15,
            cells_refused: 16,
            gate_refused_lifetime: 17,
            router_refused_lifetime: 18,
        };
        assert_eq!(counters_from_wire(counters_to_wire(c.clone())), c);
    }

    #[test]
    fn pixels_round_trip() {
        let px: Vec<[f32; 4]> = (0..37)
            .map(|i| [i as f32 * 0.1, -0.0, f32::MIN_POSITIVE, 1.0])
            .collect();
        let back = decode_pixels(&encode_pixels(&px), 37).unwrap();
        assert_eq!(
            back.iter().map(|p| p.map(f32::to_bits)).collect::<Vec<_>>(),
            px.iter().map(|p| p.map(f32::to_bits)).collect::<Vec<_>>()
        );
        assert!(decode_pixels(&encode_pixels(&px), 36).is_err());
    }
}
