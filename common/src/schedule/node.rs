//! One worker's share of a job as a sans-IO state machine: [`Node`] runs
//! the plan's phases one after another, each with its algorithm, and turns
//! [`Event`]s into [`Action`]s.
//!
//! Invariants:
//! - a node never sleeps, spawns, reads a file or opens a socket: the same
//!   code runs simulated and for real;
//! - events are handled between work chunks, and handling never blocks;
//! - a peer message the cell layer refuses is logged with the peer's id and
//!   counted (`NodeStats::cells.refused`); it never panics the node.

use std::sync::Arc;

use crate::cell::CellId;
use crate::render::kernel::Traversal;
use crate::schedule::cells::CellManager;
use crate::schedule::params::{SchedulerKind, prepared_cell_bytes};
use crate::schedule::phase::{Ctx, NodeStats, PhasePoll, Work};
use crate::schedule::plan::{JobPlan, NodeId};
use crate::schedule::protocol::{Action, Event};
use crate::schedule::{activeray, baseline, cellflow, rayfront};

/// What a poll achieved.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Poll {
    /// Some work was done.
    Worked(Work),
    /// Nothing can proceed until a message or a home cell arrives.
    Blocked,
    /// Every phase is finished.
    Done,
}

/// One worker's share of a job.
#[derive(Debug)]
pub struct Node {
    me: NodeId,
    plan: Arc<JobPlan>,
    traversal: Arc<Traversal>,
    cells: CellManager,
    stats: NodeStats,
    phase: usize,
    algo: Option<Algo>,
    /// CellFlow's prefetch for the next phase, started during this one.
    next_padding: Option<Vec<CellId>>,
}

impl Node {
    /// Node `me` of `plan`; `traversal` is shared by all nodes of the job.
    pub fn new(me: NodeId, plan: Arc<JobPlan>, traversal: Arc<Traversal>) -> Node {
        let cell_bytes = prepared_cell_bytes(&plan.grid);
        let mut cells =
            CellManager::new(me, plan.homes.clone(), plan.params.cache_bytes, cell_bytes);
        cells.set_grid(plan.grid);
        Node {
            me,
            plan,
            traversal,
            cells,
            stats: NodeStats::default(),
            phase: 0,
            algo: None,
            next_padding: None,
        }
    }

    /// This node.
    pub fn id(&self) -> NodeId {
        self.me
    }

    /// Counters so far.
    pub fn stats(&self) -> NodeStats {
        let mut s = self.stats.clone();
        s.cells = self.cells.stats.clone();
        s
    }

    /// The cell layer (for invariant checks).
    pub fn cells(&self) -> &CellManager {
        &self.cells
    }

    /// The phase being rendered (or the number of phases when done).
    pub fn phase(&self) -> usize {
        self.phase
    }

    /// Handles an event; never blocks.
    pub fn handle(&mut self, event: Event, out: &mut Vec<Action>) {
        match event {
            Event::Message { from, msg } => {
                let kind = msg.kind();
                let cell = msg.cell();
                if let Err(refusal) = self.cells.handle(from, msg, out) {
                    let refused = self.cells.stats.refused;
                    // Every refusal is counted; the first few and then one
                    // in each power of two are logged, so a flood cannot
                    // flood the log.
                    if refused <= 16 || refused.is_power_of_two() {
                        tracing::warn!(
                            peer = %from,
                            kind = ?kind,
                            %cell,
                            %refusal,
                            refused,
                            "refused a peer message: protocol error"
                        );
                    }
                }
            }
            Event::HomeLoaded { cell } => self.cells.home_loaded(cell, out),
        }
        let arrived = self.cells.take_arrived();
        if arrived.is_empty() {
            return;
        }
        if let Some(Algo::ActiveRay(a)) = self.algo.as_mut() {
            a.cells_arrived(&arrived, &mut self.cells);
        }
    }

    /// Does a bounded chunk of work.
    pub fn poll(&mut self, out: &mut Vec<Action>) -> Poll {
        loop {
            if self.algo.is_none() {
                if self.phase >= self.plan.phases.len() {
                    return Poll::Done;
                }
                self.start_phase(out);
            }
            let mut ctx = Ctx {
                me: self.me,
                plan: &self.plan,
                traversal: &self.traversal,
                cells: &mut self.cells,
                stats: &mut self.stats,
            };
            let result = match self.algo.as_mut().expect("invariant: a phase is running") {
                Algo::RayFront(a) => a.poll(&mut ctx, out),
                Algo::ActiveRay(a) => a.poll(&mut ctx, out),
                Algo::CellFlow(a) => a.poll(&mut ctx, out),
                Algo::Baseline(a) => a.poll(&mut ctx, out),
            };
            match result {
                PhasePoll::Worked(w) => {
                    self.stats.work.add(&w);
                    return Poll::Worked(w);
                }
                PhasePoll::Blocked => return Poll::Blocked,
                PhasePoll::Finished => {
                    let fetched = self.cells.stats.requested_remote;
                    let before: u64 = self.stats.fetched_per_phase.iter().sum();
                    self.stats.fetched_per_phase.push(fetched - before);
                    if let Some(Algo::CellFlow(a)) = self.algo.take() {
                        self.next_padding = a.into_next_padding();
                    }
                    self.algo = None;
                    self.phase += 1;
                }
            }
        }
    }

    fn start_phase(&mut self, out: &mut Vec<Action>) {
        let phase = self.plan.phases[self.phase].clone();
        self.stats.algorithms.push(phase.algorithm);
        let next = self.plan.phases.get(self.phase + 1).cloned();
        let mut ctx = Ctx {
            me: self.me,
            plan: &self.plan,
            traversal: &self.traversal,
            cells: &mut self.cells,
            stats: &mut self.stats,
        };
        let padding = self.next_padding.take();
        self.algo = Some(match phase.algorithm {
            SchedulerKind::RayFront | SchedulerKind::Auto => {
                Algo::RayFront(rayfront::RayFrontPhase::new(&phase, &mut ctx, out))
            }
            SchedulerKind::ActiveRay => {
                Algo::ActiveRay(activeray::ActiveRayPhase::new(&phase, &mut ctx, out))
            }
            SchedulerKind::CellFlow => Algo::CellFlow(cellflow::CellFlowPhase::new(
                &phase,
                next.as_ref(),
                padding,
                &mut ctx,
                out,
            )),
            kind @ (SchedulerKind::Scanline | SchedulerKind::Spiral | SchedulerKind::Hilbert) => {
                Algo::Baseline(baseline::BaselinePhase::new(&phase, kind, &mut ctx, out))
            }
        });
    }
}

enum Algo {
    RayFront(rayfront::RayFrontPhase),
    ActiveRay(activeray::ActiveRayPhase),
    CellFlow(cellflow::CellFlowPhase),
    Baseline(baseline::BaselinePhase),
}

impl std::fmt::Debug for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Algo::RayFront(_) => "RayFront",
            Algo::ActiveRay(_) => "ActiveRay",
            Algo::CellFlow(_) => "CellFlow",
            Algo::Baseline(_) => "Baseline",
        })
    }
}
