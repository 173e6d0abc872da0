//! The protocol between a node and the world: the messages nodes exchange
//! (§4.1's six kinds, plus return-to-home and CellFlow's neighbour
//! requests), the [`Event`]s a driver feeds a node and the [`Action`]s a node
//! asks its driver to perform.
//!
//! Invariants:
//! - a message names its cell, so counters and the simulator's traffic
//!   accounting need nothing but the message;
//! - only [`Msg::Data`] and [`Msg::Return`] carry voxels.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::cell::CellId;
use crate::render::sample::PreparedCell;
use crate::schedule::plan::NodeId;

/// A message between nodes (§4.1's six kinds, plus return-to-home and the
/// neighbour requests of CellFlow).
#[derive(Clone, Debug)]
pub enum Msg {
    /// RQST: ask a cell's home for it.
    Rqst {
        /// The cell.
        cell: CellId,
        /// Who wants it.
        requester: NodeId,
        /// Whether the copy is tracked by the directory (ActiveRay).
        tracked: bool,
    },
    /// FRWD: the home asks a holder to send the cell to the requester.
    Frwd {
        /// The cell.
        cell: CellId,
        /// Who wants it.
        requester: NodeId,
    },
    /// DATA: a cell.
    Data {
        /// The cell.
        cell: Arc<PreparedCell>,
        /// Whether the copy is tracked.
        tracked: bool,
    },
    /// INVRQST: may I drop my copy?
    InvRqst {
        /// The cell.
        cell: CellId,
    },
    /// INV: yes, drop it.
    Inv {
        /// The cell.
        cell: CellId,
    },
    /// DINV: no, yours is the last copy.
    Dinv {
        /// The cell.
        cell: CellId,
    },
    /// Return a copy to its home (memory 95% full, §4.3.5).
    Return {
        /// The cell.
        cell: Arc<PreparedCell>,
    },
    /// The home has the returned copy.
    ReturnAck {
        /// The cell.
        cell: CellId,
    },
    /// CellFlow: ask a ring neighbour for a cell.
    NbrRqst {
        /// The cell.
        cell: CellId,
    },
    /// CellFlow: the neighbour has no copy.
    Miss {
        /// The cell.
        cell: CellId,
    },
}

/// Kinds of message, for counters.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MsgKind {
    /// RQST.
    Rqst,
    /// FRWD.
    Frwd,
    /// DATA.
    Data,
    /// INVRQST.
    InvRqst,
    /// INV.
    Inv,
    /// DINV.
    Dinv,
    /// RETURN.
    Return,
    /// RETURN-ACK.
    ReturnAck,
    /// Neighbour request.
    NbrRqst,
    /// Neighbour miss.
    Miss,
}

/// Every message kind.
pub const MSG_KINDS: [MsgKind; 10] = [
    MsgKind::Rqst,
    MsgKind::Frwd,
    MsgKind::Data,
    MsgKind::InvRqst,
    MsgKind::Inv,
    MsgKind::Dinv,
    MsgKind::Return,
    MsgKind::ReturnAck,
    MsgKind::NbrRqst,
    MsgKind::Miss,
];

impl Msg {
    /// The message's kind.
    pub fn kind(&self) -> MsgKind {
        match self {
            Msg::Rqst { .. } => MsgKind::Rqst,
            Msg::Frwd { .. } => MsgKind::Frwd,
            Msg::Data { .. } => MsgKind::Data,
            Msg::InvRqst { .. } => MsgKind::InvRqst,
            Msg::Inv { .. } => MsgKind::Inv,
            Msg::Dinv { .. } => MsgKind::Dinv,
            Msg::Return { .. } => MsgKind::Return,
            Msg::ReturnAck { .. } => MsgKind::ReturnAck,
            Msg::NbrRqst { .. } => MsgKind::NbrRqst,
            Msg::Miss { .. } => MsgKind::Miss,
        }
    }

    /// The cell the message is about.
    pub fn cell(&self) -> CellId {
        match self {
            Msg::Rqst { cell, .. }
            | Msg::Frwd { cell, .. }
            | Msg::InvRqst { cell }
            | Msg::Inv { cell }
            | Msg::Dinv { cell }
            | Msg::ReturnAck { cell }
            | Msg::NbrRqst { cell }
            | Msg::Miss { cell } => *cell,
            Msg::Data { cell, .. } | Msg::Return { cell } => cell.id,
        }
    }

    /// Whether it carries a cell's voxels.
    pub fn carries_cell(&self) -> bool {
        matches!(self, Msg::Data { .. } | Msg::Return { .. })
    }
}

/// Something that happened to a node.
#[derive(Clone, Debug)]
pub enum Event {
    /// A message arrived.
    Message {
        /// The sender.
        from: NodeId,
        /// The message.
        msg: Msg,
    },
    /// A home cell this node asked to load is ready.
    HomeLoaded {
        /// The cell, prepared.
        cell: Arc<PreparedCell>,
    },
}

/// Something a node asks its driver to do.
#[derive(Clone, Debug)]
pub enum Action {
    /// Send a message.
    Send {
        /// Recipient.
        to: NodeId,
        /// The message.
        msg: Msg,
    },
    /// Load (read and decompress, or make) one of this node's home cells
    /// and hand it back as [`Event::HomeLoaded`].
    LoadHome {
        /// The cell.
        cell: CellId,
    },
    /// A tile of a frame is finished.
    TileDone {
        /// Frame number.
        frame: u32,
        /// Tile number in the algorithm's regions.
        tile: u32,
        /// Which regions the tile number refers to.
        stripes: bool,
        /// Row-major pixels of the tile.
        pixels: Vec<[f32; 4]>,
    },
}
