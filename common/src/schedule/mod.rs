//! The coherent algorithms as sans-IO state machines.
//!
//! A [`Node`] is one worker's share of a job. Its driver (the simulator in
//! `sim`, or the worker daemon) feeds it [`Event`]s (a message arrived, a
//! home cell finished loading) and calls [`Node::poll`] to do a bounded chunk
//! of rendering; both return [`Action`]s (send a message, load a home cell,
//! a tile is finished). A node never sleeps, spawns, reads a file or opens a
//! socket, so the very same code runs simulated and for real.
//!
//! Invariants:
//! - every algorithm renders every pixel with `render::kernel::march` on the
//!   same samples as the single-process renderer, so frames are bit-identical
//!   whatever the algorithm, node count, tile and cell size, cache or
//!   message timing (the oracle tests in `sim` check this);
//! - messages are handled between work chunks (§4.1: "messages handled
//!   between rays"), and handling never blocks;
//! - each algorithm module (`rayfront`, `activeray`, `cellflow`, `baseline`)
//!   implements one algorithm over the shared cell layer in [`cells`].
//!
//! Rooms: [`params`] (which algorithm, its knobs), [`plan`] (what every node
//! agrees on) and [`auto`] (phases and the per-phase choice), [`protocol`]
//! (messages, events, actions), [`node`] (the state machine) with [`phase`]
//! (what an algorithm sees) and [`rays`] (per-ray helpers), [`driver`] (what
//! every driver shares) and [`out_of_core`] (the one-node driver).

pub mod activeray;
pub mod auto;
pub mod baseline;
pub mod cellflow;
pub mod cells;
pub mod driver;
pub mod node;
pub mod out_of_core;
pub mod params;
pub mod phase;
pub mod plan;
pub mod protocol;
pub mod rayfront;
pub mod rays;

pub use driver::{ActionHandler, dispatch, spawn_home_load};
pub use node::{Node, Poll};
pub use params::{AlgoParams, SchedulerKind};
pub use phase::{Ctx, NodeStats, PhasePoll, Work};
pub use plan::{JobPlan, NodeId, Phase};
pub use protocol::{Action, Event, MSG_KINDS, Msg, MsgKind};
pub use rays::{
    InOrderEnd, InOrderFrames, InOrderRays, OwnedRay, RayCost, RayOutcome, TileSink, advance_batch,
    background, batch_len, frame_params, frame_rays_from, kernel_params, tag, untag, walk_cells,
};
