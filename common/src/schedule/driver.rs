//! What every driver of a [`Node`](crate::schedule::Node) shares: one way to
//! carry out the node's [`Action`]s ([`ActionHandler`] and [`dispatch`]) and
//! one way to load a home cell off the caller's thread
//! ([`spawn_home_load`]). The simulator, the out-of-core driver and the
//! worker daemon's runner each implement the handler for their world
//! (virtual network, one process, real sockets).
//!
//! Invariant: `dispatch` hands over the actions in the order the node
//! emitted them and stops at the first error, so a driver sees exactly what
//! a hand-written `match` over the actions would have seen.

use std::sync::Arc;

use crate::cell::CellId;
use crate::render::sample::PreparedCell;
use crate::schedule::plan::NodeId;
use crate::schedule::protocol::{Action, Msg};
use crate::source::{CellSource, SourceError};
use crate::tf::Lut;

/// A driver's way of carrying out each kind of [`Action`].
pub trait ActionHandler {
    /// What may go wrong while carrying one out.
    type Error;

    /// [`Action::Send`]: deliver `msg` to node `to`.
    fn send(&mut self, to: NodeId, msg: Msg) -> Result<(), Self::Error>;

    /// [`Action::LoadHome`]: load one of the node's home cells and hand it
    /// back later as `Event::HomeLoaded`.
    fn load_home(&mut self, cell: CellId) -> Result<(), Self::Error>;

    /// [`Action::TileDone`]: tile `tile` of frame `frame` is finished
    /// (`stripes` says which regions the number refers to; see
    /// `JobPlan::region`).
    fn tile_done(
        &mut self,
        frame: u32,
        tile: u32,
        stripes: bool,
        pixels: Vec<[f32; 4]>,
    ) -> Result<(), Self::Error>;
}

/// Carries out `actions` in order with `handler`, stopping at the first
/// error.
pub fn dispatch<H: ActionHandler>(
    actions: impl IntoIterator<Item = Action>,
    handler: &mut H,
) -> Result<(), H::Error> {
    for action in actions {
        match action {
            Action::Send { to, msg } => handler.send(to, msg)?,
            Action::LoadHome { cell } => handler.load_home(cell)?,
            Action::TileDone {
                frame,
                tile,
                stripes,
                pixels,
            } => handler.tile_done(frame, tile, stripes, pixels)?,
        }
    }
    Ok(())
}

/// Loads `cell` from `source` and prepares it for `lut` on rayon, then calls
/// `deliver` with the result (on the rayon thread).
pub fn spawn_home_load(
    source: &Arc<dyn CellSource>,
    lut: &Arc<Lut>,
    cell: CellId,
    deliver: impl FnOnce(Result<Arc<PreparedCell>, SourceError>) + Send + 'static,
) {
    let (source, lut) = (Arc::clone(source), Arc::clone(lut));
    rayon::spawn(move || {
        let loaded = source
            .load_cell(cell)
            .map(|raw| Arc::new(PreparedCell::new(&raw, Some(&lut))));
        deliver(loaded);
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Records what it is asked, failing on the send to node 9.
    #[derive(Default)]
    struct Log(Vec<String>);

    impl ActionHandler for Log {
        type Error = String;
        fn send(&mut self, to: NodeId, msg: Msg) -> Result<(), String> {
            if to == NodeId(9) {
                return Err("node 9 is gone".into());
            }
            self.0
                .push(format!("send {:?} {} to {}", msg.kind(), msg.cell(), to));
            Ok(())
        }
        fn load_home(&mut self, cell: CellId) -> Result<(), String> {
            self.0.push(format!("load {cell}"));
            Ok(())
        }
        fn tile_done(
            &mut self,
            frame: u32,
            tile: u32,
            stripes: bool,
            pixels: Vec<[f32; 4]>,
        ) -> Result<(), String> {
            self.0.push(format!(
                "tile {frame}/{tile} stripes {stripes}, {} px",
                pixels.len()
            ));
            Ok(())
        }
    }

    fn check(actions: Vec<Action>, expect: expect_test::Expect) {
        let mut log = Log::default();
        let result = dispatch(actions, &mut log);
        expect.assert_eq(&format!("{}\n{result:?}", log.0.join("\n")));
    }

    #[test]
    fn dispatch_keeps_order_and_stops_at_the_first_error() {
        let send = |to, cell| Action::Send {
            to: NodeId(to),
            msg: Msg::Inv { cell: CellId(cell) },
        };
        check(
            vec![
                Action::LoadHome { cell: CellId(3) },
                send(1, 4),
                Action::TileDone {
                    frame: 2,
                    tile: 5,
                    stripes: true,
                    pixels: vec![[0.0; 4]; 6],
                },
            ],
            expect_test::expect![[r#"
                load cell 3
                send Inv cell 4 to node 1
                tile 2/5 stripes true, 6 px
                Ok(())"#]],
        );
        check(
            vec![send(9, 1), Action::LoadHome { cell: CellId(3) }],
            expect_test::expect![[r#"

                Err("node 9 is gone")"#]],
        );
    }
}
