//! A job's epochs: the membership (the workers it runs on) and the frames
//! still to render, and which tiles may still count.
//!
//! Invariants:
//! - every membership change (a worker lost or gone, a job resumed after a
//!   coordinator restart) starts a new epoch over the live workers with
//!   exactly the frames neither written nor being written;
//! - a tile counts only if it is of the current epoch, from the member its
//!   region was dealt to, of the kind (tile or stripe) its frame's phase
//!   renders, for a frame of the job not yet written or being written;
//!   anything else (a stale tile of an old epoch, a frame already done, a
//!   region dealt to another worker) is refused with the reason;
//! - the epoch's screen layout, owners and phase summary come from one plan
//!   over its members and its frames, the very plan each member makes; the
//!   members are told its summary and the job as resolved, its dataset
//!   named relative to the data root;
//! - each member's progress (its last accepted tile) and the tiles it still
//!   owes are tracked from the moment the epoch is sent, for the watchdog.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use paravol_common::job::{DatasetRef, ResolvedJob};
use paravol_common::schedule::{JobPlan, NodeId, SchedulerKind};
use paravol_proto::PlanSummary;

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
    /// The region was dealt to another worker (or to none: the epoch is
    /// still being planned, or the number is out of range).
    #[error("{kind} {tile} of frame {frame} was not dealt to worker {worker}")]
    NotDealt {
        /// The sender.
        worker: u32,
        /// The frame.
        frame: u32,
        /// The region number.
        tile: u32,
        /// "tile" or "stripe".
        kind: &'static str,
    },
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
    /// The frames the current epoch renders, as planned.
    pub frames: Vec<u32>,
    /// The epoch's plan, once made (none while it is being planned).
    pub plan: Option<EpochPlan>,
    /// Per member: when it last made progress (the epoch was sent, or a
    /// tile of it was accepted), ms.
    pub last_progress: HashMap<u32, u64>,
    /// Per member: regions accepted from it in this epoch.
    pub received: HashMap<u32, u64>,
}

/// The coordinator's plan of one epoch: the layout for assembly, who owns
/// each region, which frames render as stripes, and the phase lines.
#[derive(Debug, Clone, Default)]
pub struct EpochPlan {
    /// Screen regions.
    pub layout: Layout,
    /// Owner (worker id) of each square tile.
    pub tile_owners: Vec<u32>,
    /// Owner of each stripe.
    pub stripe_owners: Vec<u32>,
    /// Job frames whose phase renders stripes (CellFlow).
    pub stripe_frames: BTreeSet<u32>,
    /// Per member: the regions it must deliver in this epoch.
    pub owed: HashMap<u32, u64>,
    /// Runs of phases, for progress reports.
    pub phases: Vec<PhaseRun>,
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
    /// It has no plan yet ([`Epochs::planned`] installs it).
    pub fn begin(&mut self, epoch: u64, nodes: Vec<u32>) -> Vec<u32> {
        self.epoch = epoch;
        self.nodes = nodes;
        self.plan = None;
        self.last_progress.clear();
        self.received.clear();
        self.frames = self.remaining();
        self.frames.clone()
    }

    /// The epoch's plan is made and the epoch is sent at `now_ms`: every
    /// member's progress clock starts.
    pub fn planned(&mut self, plan: EpochPlan, now_ms: u64) {
        self.last_progress = self.nodes.iter().map(|n| (*n, now_ms)).collect();
        self.received.clear();
        self.plan = Some(plan);
    }

    /// A region from `worker` was accepted at `now_ms`.
    pub fn progress(&mut self, worker: u32, now_ms: u64) {
        self.last_progress.insert(worker, now_ms);
        *self.received.entry(worker).or_default() += 1;
    }

    /// Members that still owe regions and made no progress for
    /// `timeout_ms` at `now_ms` (none before the plan is sent).
    pub fn stalled(&self, now_ms: u64, timeout_ms: u64) -> Vec<u32> {
        let Some(plan) = &self.plan else {
            return Vec::new();
        };
        self.nodes
            .iter()
            .copied()
            .filter(|n| {
                let owed = plan.owed.get(n).copied().unwrap_or(0);
                let got = self.received.get(n).copied().unwrap_or(0);
                let since = self.last_progress.get(n).copied().unwrap_or(now_ms);
                got < owed && now_ms.saturating_sub(since) >= timeout_ms
            })
            .collect()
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
        let kind = if tile.stripes { "stripe" } else { "tile" };
        let not_dealt = Refused::NotDealt {
            worker: tile.worker,
            frame: tile.frame,
            tile: tile.tile,
            kind,
        };
        let Some(plan) = &self.plan else {
            return Err(not_dealt);
        };
        if plan.stripe_frames.contains(&tile.frame) != tile.stripes {
            return Err(not_dealt);
        }
        let owners = if tile.stripes {
            &plan.stripe_owners
        } else {
            &plan.tile_owners
        };
        match owners.get(tile.tile as usize) {
            Some(owner) if *owner == tile.worker => Ok(()),
            _ => Err(not_dealt),
        }
    }

    /// Every frame is written.
    pub fn all_done(&self) -> bool {
        self.done.len() as u32 == self.frames_total
    }
}

/// A run of consecutive phases of an epoch's plan that share their
/// algorithm and the reason it was chosen.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PhaseRun {
    /// First phase of the run.
    pub first: u32,
    /// Last phase of the run.
    pub last: u32,
    /// Frames the run renders.
    pub frames: u32,
    /// The algorithm's name.
    pub algorithm: String,
    /// Why the planner chose it.
    pub reason: String,
}

impl PhaseRun {
    /// The run in one line, as progress reports show it.
    pub fn line(&self) -> String {
        let which = if self.first == self.last {
            format!("phase {}", self.first)
        } else {
            format!("phases {}-{}", self.first, self.last)
        };
        format!(
            "{which} ({} frames): {} — {}",
            self.frames, self.algorithm, self.reason
        )
    }
}

/// The one plan of an epoch over `nodes` rendering job frames `frames`
/// (the plan every worker of the epoch makes from the same frames): its
/// screen layout and owners for assembly, and each run of phases'
/// algorithm and reason for progress reports. Slow for large grids: call
/// it off the service's lock and off the runtime's threads.
pub fn plan_epoch(
    resolved: &ResolvedJob,
    frames: &[u32],
    nodes: &[u32],
) -> Result<EpochPlan, String> {
    let node_ids: Vec<NodeId> = nodes.iter().map(|n| NodeId(*n)).collect();
    let epoch_job = resolved.for_frames(frames).map_err(|e| e.to_string())?;
    let source = epoch_job
        .open_source()
        .map_err(|e| format!("opening the dataset: {e}"))?;
    let plan = JobPlan::for_job(&epoch_job, source.as_ref(), &node_ids)
        .map_err(|e| format!("planning: {e}"))?;
    let layout = Layout {
        tiles: plan.tiles.tiles.clone(),
        stripes: plan.stripes.tiles.clone(),
    };
    let ids = |a: &paravol_common::schedule::plan::TileAssignment| -> Vec<u32> {
        a.owners.iter().map(|o| o.0).collect()
    };
    let (tile_owners, stripe_owners) = (ids(&plan.tiles), ids(&plan.stripes));
    let mut stripe_frames = BTreeSet::new();
    let mut owed: HashMap<u32, u64> = nodes.iter().map(|n| (*n, 0)).collect();
    for phase in &plan.phases {
        let stripes = phase.algorithm == SchedulerKind::CellFlow;
        let owners = if stripes {
            &stripe_owners
        } else {
            &tile_owners
        };
        for &local in &phase.frames {
            let Some(&job_frame) = frames.get(local as usize) else {
                return Err(format!(
                    "the plan renders frame {local} of {}",
                    frames.len()
                ));
            };
            if stripes {
                stripe_frames.insert(job_frame);
            }
            for o in owners {
                *owed.entry(*o).or_default() += 1;
            }
        }
    }
    Ok(EpochPlan {
        phases: phase_runs(&plan),
        layout,
        tile_owners,
        stripe_owners,
        stripe_frames,
        owed,
    })
}

/// What the workers are told of the epoch's plan (each checks its own
/// plan's screen layout against it).
pub fn plan_summary(layout: &Layout, phases: &[PhaseRun]) -> PlanSummary {
    PlanSummary {
        tiles: layout.tiles.len() as u32,
        stripes: layout.stripes.len() as u32,
        phases: phases.iter().map(PhaseRun::line).collect(),
    }
}

/// The job as it travels to the workers: its store or file named relative
/// to the data root (each worker confines the name to its own data root),
/// everything else as resolved.
pub fn portable(resolved: &ResolvedJob, data_root: &Path) -> Result<ResolvedJob, String> {
    let relative = |path: &Path| -> Result<PathBuf, String> {
        let root = data_root
            .canonicalize()
            .map_err(|e| format!("the data root {}: {e}", data_root.display()))?;
        let rel = path.strip_prefix(&root).map_err(|_| {
            format!(
                "{} is not inside the data root {}",
                path.display(),
                root.display()
            )
        })?;
        match rel.to_str() {
            Some(_) => Ok(rel.to_path_buf()),
            None => Err(format!("{} is not UTF-8 and cannot travel", rel.display())),
        }
    };
    let dataset = match &resolved.dataset {
        DatasetRef::Scene { .. } => resolved.dataset.clone(),
        DatasetRef::Store { path } => DatasetRef::Store {
            path: relative(path)?,
        },
        DatasetRef::File { path } => DatasetRef::File {
            path: relative(path)?,
        },
    };
    Ok(ResolvedJob {
        dataset,
        ..resolved.clone()
    })
}

/// Consecutive phases with the same choice and reason share a run.
fn phase_runs(plan: &JobPlan) -> Vec<PhaseRun> {
    let mut runs: Vec<PhaseRun> = Vec::new();
    for p in &plan.phases {
        let (algorithm, reason) = (p.algorithm.name().to_string(), p.reason.clone());
        let frames = p.frames.len() as u32;
        match runs.last_mut() {
            Some(r) if r.algorithm == algorithm && r.reason == reason => {
                r.last = p.index;
                r.frames += frames;
            }
            _ => runs.push(PhaseRun {
                first: p.index,
                last: p.index,
                frames,
                algorithm,
                reason,
            }),
        }
    }
    runs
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

    /// A plan whose one square tile is dealt to `owner` and whose frame 3
    /// renders as stripes (one stripe, also `owner`'s).
    fn owned_by(owner: u32) -> EpochPlan {
        EpochPlan {
            tile_owners: vec![owner],
            stripe_owners: vec![owner],
            stripe_frames: BTreeSet::from([3]),
            owed: HashMap::from([(owner, 2)]),
            ..EpochPlan::default()
        }
    }

    #[test]
    fn stale_tiles_and_unwanted_frames_are_refused() {
        let mut e = Epochs::new(4, BTreeSet::new());
        e.begin(1, vec![0, 1]);
        // Nothing is dealt before the plan is installed.
        assert!(matches!(
            e.check(&tile(1, 1, 2)),
            Err(Refused::NotDealt { .. })
        ));
        e.planned(owned_by(1), 0);
        assert_eq!(e.check(&tile(1, 1, 2)), Ok(()));
        // A member sending a region dealt to another member, and a square
        // tile of a frame its phase renders as stripes.
        assert_eq!(
            e.check(&tile(1, 0, 2)),
            Err(Refused::NotDealt {
                worker: 0,
                frame: 2,
                tile: 0,
                kind: "tile"
            })
        );
        assert!(matches!(
            e.check(&tile(1, 1, 3)),
            Err(Refused::NotDealt { .. })
        ));
        let mut stripe = tile(1, 1, 3);
        stripe.stripes = true;
        assert_eq!(e.check(&stripe), Ok(()));
        e.end();
        e.begin(2, vec![0]);
        e.planned(owned_by(0), 0);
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

    #[test]
    fn the_watchdog_finds_members_that_owe_tiles_and_went_quiet() {
        let mut e = Epochs::new(4, BTreeSet::new());
        e.begin(1, vec![0, 1]);
        assert!(e.stalled(10_000, 100).is_empty(), "not sent yet");
        let mut plan = owned_by(0);
        plan.owed = HashMap::from([(0, 2), (1, 1)]);
        e.planned(plan, 1000);
        assert!(e.stalled(1099, 100).is_empty());
        assert_eq!(e.stalled(1100, 100), vec![0, 1]);
        // Worker 1 delivers what it owes: it is done, not stalled; worker 0
        // delivers one of two and its clock restarts.
        e.progress(1, 1050);
        e.progress(0, 1080);
        assert!(e.stalled(1179, 100).is_empty());
        assert_eq!(e.stalled(5000, 100), vec![0]);
    }
}
