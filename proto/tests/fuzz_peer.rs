//! Seeded fuzzing of peer-message decoding: protobuf bytes -> `PeerMessage`
//! -> domain message -> decompressed cell. Arbitrary bytes and mutations of
//! every valid message kind must decode to a checked message or a clear
//! error, never a panic; a decoded cell is exactly one block of the grid.
//!
//! `PARAVOL_FUZZ_ITERS` sets the iterations, `PARAVOL_FUZZ_SEED` shifts the
//! seeds; `fuzz/run.sh` runs it long in release.

// Helpers of tests: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

#[path = "../../common/tests/fuzz_support/mod.rs"]
mod fuzz_support;

use std::sync::Arc;

use fuzz_support::{Rng, iterations, mutate, seed};
use glam::UVec3;
use paravol_common::cell::{CellData, CellGrid, CellId};
use paravol_common::render::sample::PreparedCell;
use paravol_common::schedule::{Msg, NodeId};
use paravol_common::volume::{VoxelData, VoxelType};
use paravol_proto::{Incoming, decode_cell, decode_peer, encode_peer, pb};
use prost::Message;

fn cell(grid: &CellGrid, ty: VoxelType, id: u32, rng: &mut Rng) -> Arc<PreparedCell> {
    let id = CellId(id);
    let n = grid.block_voxels();
    let voxels = match ty {
        VoxelType::U8 => VoxelData::U8(rng.bytes(n)),
        VoxelType::U16 => VoxelData::U16((0..n).map(|_| rng.next() as u16).collect()),
        VoxelType::F32 => VoxelData::F32((0..n).map(|_| rng.below(100) as f32).collect()),
    };
    let data = CellData::from_block(id, grid.coords(id), grid.cell_size(), voxels);
    Arc::new(PreparedCell::new(&data, None))
}

fn message(rng: &mut Rng, grid: &CellGrid, ty: VoxelType) -> Msg {
    let c = rng.below(u64::from(grid.n_cells())) as u32;
    let id = CellId(c);
    let node = NodeId(rng.below(5) as u32);
    match rng.below(10) {
        0 => Msg::Rqst {
            cell: id,
            requester: node,
            tracked: rng.below(2) == 0,
        },
        1 => Msg::Frwd {
            cell: id,
            requester: node,
        },
        2 => Msg::Data {
            cell: cell(grid, ty, c, rng),
            tracked: rng.below(2) == 0,
        },
        3 => Msg::Return {
            cell: cell(grid, ty, c, rng),
        },
        4 => Msg::InvRqst { cell: id },
        5 => Msg::Inv { cell: id },
        6 => Msg::Dinv { cell: id },
        7 => Msg::ReturnAck { cell: id },
        8 => Msg::NbrRqst { cell: id },
        _ => Msg::Miss { cell: id },
    }
}

/// Decodes wire bytes all the way; checks what comes out.
fn decode_all(bytes: &[u8], grid: &CellGrid, ty: VoxelType) {
    let Ok(pm) = pb::PeerMessage::decode(bytes) else {
        return;
    };
    let Ok((_, incoming)) = decode_peer(pm, grid.n_cells()) else {
        return;
    };
    match incoming {
        Incoming::Control(m) => assert!(m.cell().0 < grid.n_cells()),
        Incoming::Cell {
            cell, voxels_zstd, ..
        } => {
            assert!(cell.0 < grid.n_cells());
            if let Ok(d) = decode_cell(cell, &voxels_zstd, grid, ty) {
                assert_eq!(d.voxels.len(), grid.block_voxels());
                assert_eq!(d.voxels.voxel_type(), ty);
            }
        }
    }
}

#[test]
fn fuzz_peer_message_decoding() {
    let types = [VoxelType::U8, VoxelType::U16, VoxelType::F32];
    for i in 0..iterations(20_000) {
        let mut rng = Rng::new(seed(0x9ee7, i));
        let grid = CellGrid::new(
            UVec3::splat(4 + rng.below(9) as u32),
            2 + rng.below(3) as u32,
        )
        .unwrap();
        let ty = *rng.pick(&types);
        let msg = message(&mut rng, &grid, ty);
        let pm = encode_peer(
            rng.next(),
            rng.next(),
            NodeId(rng.below(9) as u32),
            &msg,
            ty,
        );
        let valid = pm.encode_to_vec();
        if i % 16 == 0 {
            // Valid messages round-trip.
            let back = pb::PeerMessage::decode(valid.as_slice()).unwrap();
            let (_, inc) = decode_peer(back, grid.n_cells()).unwrap();
            if let Incoming::Cell {
                cell, voxels_zstd, ..
            } = inc
            {
                decode_cell(cell, &voxels_zstd, &grid, ty).unwrap();
            }
        }
        match rng.below(6) {
            0 => {
                let n = rng.below(300) as usize;
                decode_all(&rng.bytes(n), &grid, ty);
            }
            1 => {
                // A valid envelope around a mutated cell payload.
                if let Some(
                    pb::peer_message::Msg::Data(mut d) | pb::peer_message::Msg::Ret(mut d),
                ) = pm.msg.clone()
                {
                    d.voxels_zstd = mutate(&mut rng, &d.voxels_zstd);
                    let raw = mutate(&mut rng, &d.voxels_zstd);
                    // Also an uncompressed-looking payload of any size.
                    let _ = decode_cell(CellId(d.cell), &raw, &grid, ty);
                    let pm = pb::PeerMessage {
                        msg: Some(pb::peer_message::Msg::Data(d)),
                        ..pm.clone()
                    };
                    decode_all(&pm.encode_to_vec(), &grid, ty);
                }
            }
            _ => decode_all(&mutate(&mut rng, &valid), &grid, ty),
        }
    }
}

#[test]
fn a_cell_of_another_size_or_outside_the_grid_is_refused() {
    let mut rng = Rng::new(1);
    let grid = CellGrid::new(UVec3::splat(8), 4).unwrap();
    let other = CellGrid::new(UVec3::splat(8), 2).unwrap();
    let small = cell(&other, VoxelType::U8, 0, &mut rng);
    let z = paravol_proto::encode_cell(&small, VoxelType::U8);
    let e = decode_cell(CellId(0), &z, &grid, VoxelType::U8).unwrap_err();
    assert!(e.to_string().contains("not the block's"), "{e}");
    let big = cell(&grid, VoxelType::U16, 0, &mut rng);
    let z = paravol_proto::encode_cell(&big, VoxelType::U16);
    // Twice the bytes of a u8 block: refused without decompressing it all.
    assert!(decode_cell(CellId(0), &z, &grid, VoxelType::U8).is_err());
    let pm = encode_peer(
        1,
        1,
        NodeId(0),
        &Msg::Inv { cell: CellId(8) },
        VoxelType::U8,
    );
    let e = decode_peer(pm, grid.n_cells()).unwrap_err();
    assert!(e.to_string().contains("outside the grid"), "{e}");
}
