//! A job's epochs: the membership (the workers it runs on) and the frames
//! still to render, and which tiles may still count.
//!
//! Invariants:
//! - every membership change (a worker lost or gone, a job resumed after a
//!   coordinator restart) starts a new epoch over the live workers with
//!   exactly the frames neither written nor being written;
//! - a tile counts only if it is of the current epoch, from one of its
//!   members, for a frame of the job not yet written or being written;
//!   anything else (a stale tile of an old epoch, a frame already done) is
//!   refused with the reason;
//! - the epoch's screen layout and phase summary come from one plan over
//!   its members, the plan each member makes too.

use std::collections::BTreeSet;
use std::sync::Arc;

use paravol_common::job::ResolvedJob;
use paravol_common::schedule::{JobPlan, NodeId};

use crate::service::TileResult;
use crate::service::assembly::Layout;

/// Why a tile was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Refused {
    /// The tile belongs to another epoch or a worker outside this one.
    #[error("epoch {got} of worker {worker} is over (now epoch {now})")]
    StaleEpoch {
        /// The tile's epoch.
        got: u64,
        /// The current epoch.
        now: u64,
        /// The sender.
        worker: u32,
    },
    /// The frame is out of range, written or being written.
    #[error("frame {0} is not wanted")]
    UnwantedFrame(u32),
}

/// The epoch state of one job.
#[derive(Debug, Clone, Default)]
pub struct Epochs {
    /// Frames of the job.
    pub frames_total: u32,
    /// The current epoch (0: none yet).
    pub epoch: u64,
    /// Its members, in node order (empty: between epochs).
    pub nodes: Vec<u32>,
    /// Frames recorded in the job store.
    pub done: BTreeSet<u32>,
    /// Frames assembled and being written.
    pub writing: BTreeSet<u32>,
}

impl Epochs {
    /// A job of `frames_total` frames of which `done` are written.
    pub fn new(frames_total: u32, done: BTreeSet<u32>) -> Epochs {
        Epochs {
            frames_total,
            done,
            ..Epochs::default()
        }
    }

    /// Ends the current epoch; returns it and its members (to tell them).
    pub fn end(&mut self) -> (u64, Vec<u32>) {
        (self.epoch, std::mem::take(&mut self.nodes))
    }

    /// Starts epoch `epoch` over `nodes`; returns the frames it renders.
    pub fn begin(&mut self, epoch: u64, nodes: Vec<u32>) -> Vec<u32> {
        self.epoch = epoch;
        self.nodes = nodes;
        self.remaining()
    }

    /// Frames neither written nor being written.
    pub fn remaining(&self) -> Vec<u32> {
        (0..self.frames_total)
            .filter(|f| !self.done.contains(f) && !self.writing.contains(f))
            .collect()
    }

    /// Whether `worker` is a member of the current epoch.
    pub fn involves(&self, worker: u32) -> bool {
        self.nodes.contains(&worker)
    }

    /// Whether `tile` may count.
    pub fn check(&self, tile: &TileResult) -> Result<(), Refused> {
        if tile.epoch != self.epoch || !self.involves(tile.worker) {
            return Err(Refused::StaleEpoch {
                got: tile.epoch,
                now: self.epoch,
                worker: tile.worker,
            });
        }
        if tile.frame >= self.frames_total
            || self.done.contains(&tile.frame)
            || self.writing.contains(&tile.frame)
        {
            return Err(Refused::UnwantedFrame(tile.frame));
        }
        Ok(())
    }

    /// Every frame is written.
    pub fn all_done(&self) -> bool {
        self.done.len() as u32 == self.frames_total
    }
}

/// The one plan of an epoch over `nodes` (the plan every worker of the
/// epoch makes): its screen layout for assembly, and each phase's
/// algorithm and reason for progress reports. Empty when it cannot be
/// planned (the workers then fail the same way and no tile arrives).
pub fn plan_epoch(resolved: &ResolvedJob, nodes: &[u32]) -> (Layout, Vec<String>) {
    let plan = resolved
        .open_source()
        .map_err(|e| e.to_string())
        .and_then(|source| {
            let node_ids: Vec<NodeId> = nodes.iter().map(|n| NodeId(*n)).collect();
            let ranges = Arc::clone(&source);
            JobPlan::new(
                source.grid(),
                source.spacing(),
                &|id| ranges.cell_range(id),
                &resolved.tf,
                &resolved.settings,
                &resolved.cameras,
                resolved.width,
                resolved.height,
                resolved.tile_size,
                &node_ids,
                resolved.params.clone(),
            )
            .map_err(|e| e.to_string())
        });
    let plan = match plan {
        Ok(p) => p,
        Err(e) => {
            tracing::warn!(error = %e, "cannot plan the epoch");
            return (Layout::default(), Vec::new());
        }
    };
    let layout = Layout {
        tiles: plan.tiles.tiles.clone(),
        stripes: plan.stripes.tiles.clone(),
    };
    (layout, phase_lines(&plan))
}

/// Consecutive phases with the same choice and reason share a line.
fn phase_lines(plan: &JobPlan) -> Vec<String> {
    let mut lines = Vec::new();
    let mut run: Option<(u32, u32, usize, String, String)> = None;
    let flush = |lines: &mut Vec<String>, r: (u32, u32, usize, String, String)| {
        let (first, last, frames, alg, why) = r;
        let which = if first == last {
            format!("phase {first}")
        } else {
            format!("phases {first}-{last}")
        };
        lines.push(format!("{which} ({frames} frames): {alg} — {why}"));
    };
    for p in &plan.phases {
        let (alg, why) = (p.algorithm.name().to_string(), p.reason.clone());
        match run.as_mut() {
            Some(r) if r.3 == alg && r.4 == why => {
                r.1 = p.index;
                r.2 += p.frames.len();
            }
            _ => {
                if let Some(r) = run.take() {
                    flush(&mut lines, r);
                }
                run = Some((p.index, p.index, p.frames.len(), alg, why));
            }
        }
    }
    if let Some(r) = run.take() {
        flush(&mut lines, r);
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile(epoch: u64, worker: u32, frame: u32) -> TileResult {
        TileResult {
            job: 1,
            epoch,
            worker,
            incarnation: 1,
            frame,
            tile: 0,
            stripes: false,
            pixels_zstd: Vec::new(),
        }
    }

    #[test]
    fn a_lost_worker_gives_a_new_epoch_with_exactly_the_unwritten_frames() {
        let mut e = Epochs::new(6, BTreeSet::from([1]));
        assert_eq!(e.begin(1, vec![0, 1, 2]), vec![0, 2, 3, 4, 5]);
        // Frame 0 is written, frame 3 is being written, then worker 1 is lost.
        e.done.insert(0);
        e.writing.insert(3);
        assert_eq!(e.end(), (1, vec![0, 1, 2]));
        assert!(e.nodes.is_empty());
        assert_eq!(e.begin(2, vec![0, 2]), vec![2, 4, 5]);
        assert!(!e.involves(1));
        // The frame being written lands; the rest follow.
        e.writing.remove(&3);
        e.done.extend([3, 2, 4, 5]);
        assert!(e.all_done());
        assert!(e.remaining().is_empty());
    }

    #[test]
    fn stale_tiles_and_unwanted_frames_are_refused() {
        let mut e = Epochs::new(4, BTreeSet::new());
        e.begin(1, vec![0, 1]);
        assert_eq!(e.check(&tile(1, 1, 2)), Ok(()));
        e.end();
        e.begin(2, vec![0]);
        // A tile of the old epoch, and one from a worker outside the new one.
        assert_eq!(
            e.check(&tile(1, 0, 2)),
            Err(Refused::StaleEpoch {
                got: 1,
                now: 2,
                worker: 0
            })
        );
        assert!(matches!(
            e.check(&tile(2, 1, 2)),
            Err(Refused::StaleEpoch { .. })
        ));
        e.done.insert(2);
        e.writing.insert(3);
        for f in [2, 3, 4] {
            assert_eq!(e.check(&tile(2, 0, f)), Err(Refused::UnwantedFrame(f)));
        }
        assert_eq!(e.check(&tile(2, 0, 0)), Ok(()));
    }
}
