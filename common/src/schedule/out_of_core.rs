//! The out-of-core driver (ch. 6): one node, no network, cells from a
//! source. The RayFront node of a one-node job asks for its cells one at a
//! time in front-to-back order, each read and decompressed once per phase
//! under a memory budget far below the volume's size, while the next cells
//! of the window load in parallel.
//!
//! Invariants:
//! - the driver only moves cells and tiles; the pixels are the node's,
//!   hence bit-identical to every other renderer;
//! - at most `prefetch_window + 1` loads are in flight, so memory stays
//!   within the cache budget plus those loads.

use std::sync::Arc;
use std::sync::mpsc;

use crate::cell::CellId;
use crate::render::kernel::Traversal;
use crate::render::sample::PreparedCell;
use crate::schedule::{
    ActionHandler, Event, JobPlan, Msg, Node, NodeId, NodeStats, Poll, dispatch, spawn_home_load,
};
use crate::source::{CellSource, SourceError};

/// A finished tile of an out-of-core run.
#[derive(Debug)]
pub struct FinishedTile {
    /// Frame number.
    pub frame: u32,
    /// The region rendered.
    pub rect: crate::tile::TileRect,
    /// Its pixels.
    pub pixels: Vec<[f32; 4]>,
}

type Loaded = Result<Arc<PreparedCell>, SourceError>;

/// Carries out the node's actions in one process.
struct OneProcess<'a, F> {
    plan: &'a JobPlan,
    source: &'a Arc<dyn CellSource>,
    loaded: &'a mpsc::Sender<Loaded>,
    in_flight: &'a mut usize,
    on_tile: &'a mut F,
}

impl<F: FnMut(FinishedTile)> ActionHandler for OneProcess<'_, F> {
    type Error = std::convert::Infallible;

    // One node sends nothing: every cell is its own.
    fn send(&mut self, _to: NodeId, _msg: Msg) -> Result<(), Self::Error> {
        Ok(())
    }

    fn load_home(&mut self, cell: CellId) -> Result<(), Self::Error> {
        *self.in_flight += 1;
        let tx = self.loaded.clone();
        spawn_home_load(self.source, &self.plan.lut, cell, move |loaded| {
            let _ = tx.send(loaded);
        });
        Ok(())
    }

    fn tile_done(
        &mut self,
        frame: u32,
        tile: u32,
        stripes: bool,
        pixels: Vec<[f32; 4]>,
    ) -> Result<(), Self::Error> {
        (self.on_tile)(FinishedTile {
            frame,
            rect: self.plan.region(stripes, tile),
            pixels,
        });
        Ok(())
    }
}

/// Runs a one-node plan to completion, calling `on_tile` for each tile as
/// it finishes. Returns the node's counters.
pub fn run_out_of_core(
    plan: Arc<JobPlan>,
    source: Arc<dyn CellSource>,
    mut on_tile: impl FnMut(FinishedTile),
) -> Result<NodeStats, SourceError> {
    let me = plan.nodes[0];
    debug_assert_eq!(plan.nodes, vec![me], "the out-of-core driver runs one node");
    let traversal = Arc::new(Traversal::new(plan.grid, plan.empty.as_ref().clone()));
    let mut node = Node::new(NodeId(me.0), Arc::clone(&plan), traversal);
    let (tx, rx) = mpsc::channel::<Loaded>();
    let mut in_flight = 0usize;
    let mut out = Vec::new();
    loop {
        let poll = node.poll(&mut out);
        let mut handler = OneProcess {
            plan: &plan,
            source: &source,
            loaded: &tx,
            in_flight: &mut in_flight,
            on_tile: &mut on_tile,
        };
        let Ok(()) = dispatch(out.drain(..), &mut handler);
        // Take in whatever has loaded; wait only when blocked.
        let deliver = |node: &mut Node, loaded: Loaded, out: &mut Vec<_>| {
            loaded.map(|cell| node.handle(Event::HomeLoaded { cell }, out))
        };
        let mut delivered = false;
        while let Ok(loaded) = rx.try_recv() {
            in_flight -= 1;
            delivered = true;
            deliver(&mut node, loaded, &mut out)?;
        }
        match poll {
            Poll::Done => return Ok(node.stats()),
            Poll::Worked(_) => {}
            // Cells just delivered may unblock it: poll again first.
            Poll::Blocked if delivered => {}
            Poll::Blocked => {
                if in_flight == 0 && out.is_empty() {
                    return Err(SourceError::Store {
                        path: source.describe(),
                        message:
                            "the out-of-core driver stalled: the node waits for a cell nobody is loading"
                                .into(),
                    });
                }
                if out.is_empty()
                    && let Ok(loaded) = rx.recv()
                {
                    in_flight -= 1;
                    deliver(&mut node, loaded, &mut out)?;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Axis, Projection, ViewPath};
    use crate::cell::CellData;
    use crate::render::{FrameRenderer, RenderSettings};
    use crate::scene::{SceneSource, make_scene};
    use crate::schedule::{AlgoParams, SchedulerKind};
    use crate::volume::ValueRange;
    use std::collections::BTreeMap;
    use std::sync::Mutex;

    /// A source that counts loads per cell.
    #[derive(Debug)]
    struct Counting {
        inner: SceneSource,
        loads: Mutex<BTreeMap<CellId, u32>>,
    }

    impl CellSource for Counting {
        fn grid(&self) -> crate::cell::CellGrid {
            self.inner.grid()
        }
        fn voxel_type(&self) -> crate::volume::VoxelType {
            self.inner.voxel_type()
        }
        fn spacing(&self) -> glam::Vec3 {
            self.inner.spacing()
        }
        fn cell_range(&self, id: CellId) -> ValueRange {
            self.inner.cell_range(id)
        }
        fn load_cell(&self, id: CellId) -> Result<CellData, SourceError> {
            *self.loads.lock().unwrap().entry(id).or_default() += 1;
            self.inner.load_cell(id)
        }
        fn describe(&self) -> String {
            self.inner.describe()
        }
    }

    /// Out of core: a budget of a few cells, each cell read exactly once per
    /// phase, empty cells never, and the frames of the in-core renderer.
    #[test]
    fn out_of_core_reads_each_cell_once_per_phase() {
        let scene = make_scene("capsid", 64).unwrap();
        let tf = scene.preset();
        let counting = Arc::new(Counting {
            inner: SceneSource::new(scene, 8).unwrap(),
            loads: Mutex::default(),
        });
        let settings = RenderSettings {
            early_termination: 1.0,
            ..RenderSettings::default()
        };
        let path = ViewPath::orbit(Axis::Y, 5.0, 7.0, 9);
        let cams = path.cameras(
            counting.grid().dims(),
            counting.spacing(),
            Projection::Perspective,
            1.0,
        );
        let side = u64::from(counting.grid().block_side());
        let per = side * side * side * 4 + 256;
        let params = AlgoParams {
            kind: SchedulerKind::RayFront,
            frames_per_phase: 3,
            prefetch_window: 2,
            cache_bytes: 4 * per,
            ..AlgoParams::default()
        };
        let c2 = counting.clone();
        let plan = Arc::new(
            JobPlan::new(
                counting.grid(),
                counting.spacing(),
                &|id| c2.cell_range(id),
                &tf,
                &settings,
                &cams,
                40,
                32,
                8,
                &[NodeId(0)],
                params,
            )
            .unwrap(),
        );
        let mut frames: Vec<crate::image::Image> = cams
            .iter()
            .map(|_| crate::image::Image::new(40, 32, crate::schedule::background(&plan)))
            .collect();
        let stats = run_out_of_core(plan.clone(), counting.clone(), |t| {
            frames[t.frame as usize].put_tile(&t.rect, &t.pixels)
        })
        .unwrap();
        let loads = counting.loads.lock().unwrap().clone();
        // Thrashless: exactly one read per cell of each phase's FTBL that was
        // not still cached from the previous phase.
        let ftbl: u64 = stats.ftbl_per_phase.iter().sum();
        assert_eq!(stats.cells.loaded, ftbl);
        assert_eq!(
            loads.values().map(|n| u64::from(*n)).sum::<u64>(),
            stats.cells.loaded
        );
        let reference = FrameRenderer::new(counting.clone(), &tf, settings, 16, 1 << 30).unwrap();
        for (f, cam) in cams.iter().enumerate() {
            assert!(
                frames[f].bits() == reference.render(cam, 40, 32).unwrap().0.bits(),
                "frame {f}"
            );
        }
        let phases = plan.phases.len() as u32;
        assert!(phases >= 3);
        for (id, n) in &loads {
            assert!(!plan.is_empty(*id), "{id} is empty but was read");
            assert!(*n <= phases, "{id} read {n} times over {phases} phases");
        }
        assert!(stats.cells.peak_bytes <= 4 * per + per);
    }
}
