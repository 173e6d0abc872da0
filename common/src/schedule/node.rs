//! One worker's share of a job as a sans-IO state machine: [`Node`] runs
//! the plan's phases one after another, each with its algorithm, and turns
//! [`Event`]s into [`Action`]s.
//!
//! Invariants:
//! - a node never sleeps, spawns, reads a file or opens a socket: the same
//!   code runs simulated and for real;
//! - events are handled between work chunks, and handling never blocks;
//!   every chunk is bounded by the poll budget ([`Node::set_poll_budget`],
//!   about 1 ms of work by default), so a node answers within one chunk;
//! - a RayFront phase that follows the running phase is planned alongside
//!   it, one bounded planning chunk after each chunk of work (and in place
//!   of waiting), so it starts with its rays queued and its first cells on
//!   their way (double-buffered phases);
//! - a peer message the cell layer refuses is logged with the peer's id and
//!   counted (`NodeStats::cells.refused`); it never panics the node.

use std::sync::Arc;

use crate::cell::CellId;
use crate::render::kernel::Traversal;
use crate::schedule::cells::CellManager;
use crate::schedule::params::{SchedulerKind, prepared_cell_bytes};
use crate::schedule::phase::{Ctx, DEFAULT_POLL_WORK, NodeStats, PhasePoll, Work};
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

/// The most lanes a node takes ([`Node::set_lanes`]): far above any
/// worker's thread count, and it keeps a poll's budget and batches bounded.
pub const MAX_LANES: u32 = 1024;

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
    /// The next phase when it is RayFront, planned during this one.
    next_front: Option<rayfront::RayFrontPhase>,
    /// Whether its cells were requested ahead.
    next_prefetched: bool,
    /// Whether the next poll plans the next phase (alternating with work).
    plan_turn: bool,
    /// Work units per poll on one thread.
    budget: u64,
    /// Threads that march this node's rays ([`Node::set_lanes`]).
    lanes: u32,
    /// Remote requests when the running phase started.
    remote_at_start: u64,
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
            next_front: None,
            next_prefetched: false,
            plan_turn: false,
            budget: DEFAULT_POLL_WORK,
            lanes: 1,
            remote_at_start: 0,
        }
    }

    /// Sets the work units a poll may do ([`Work::units`]; at least 1). The
    /// budget changes when messages are handled, never a pixel.
    pub fn set_poll_budget(&mut self, units: u64) {
        self.budget = units.max(1);
    }

    /// The work units a poll may do on one thread.
    pub fn poll_budget(&self) -> u64 {
        self.budget
    }

    /// Sets the threads that march this node's rays (1 to [`MAX_LANES`]; 1 by
    /// default, as the simulator's nodes have). A poll then does `lanes`
    /// times the budget in batches `lanes` times as large, so it stays about
    /// as long in wall time while every thread has work. Like the budget,
    /// this changes when messages are handled, never a pixel.
    pub fn set_lanes(&mut self, lanes: u32) {
        self.lanes = lanes.clamp(1, MAX_LANES);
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
        // Each arrival counts for the phase that asked for it: a cell asked
        // for ahead (RayFront's next FTBL, CellFlow's next padding) counts
        // for the next phase.
        for &id in &arrived {
            let ahead = match self.algo.as_ref() {
                Some(Algo::CellFlow(a)) => a.fetches_for_next(id),
                _ => self
                    .next_front
                    .as_ref()
                    .is_some_and(|f| f.was_prefetched(id)),
            };
            let p = self.phase + usize::from(ahead);
            let counts = &mut self.stats.received_per_phase;
            if counts.len() <= p {
                counts.resize(p + 1, 0);
            }
            counts[p] += 1;
        }
        if let Some(Algo::ActiveRay(a)) = self.algo.as_mut() {
            a.cells_arrived(&arrived, &mut self.cells);
        }
    }

    /// Does a bounded chunk of work: about the poll budget's worth of one
    /// algorithm's rendering, or of planning the next phase.
    pub fn poll(&mut self, out: &mut Vec<Action>) -> Poll {
        loop {
            if self.algo.is_none() {
                if self.phase >= self.plan.phases.len() {
                    return Poll::Done;
                }
                self.start_phase(out);
            }
            if std::mem::take(&mut self.plan_turn)
                && let Some(w) = self.plan_next(out)
            {
                self.stats.work.add(&w);
                return Poll::Worked(w);
            }
            let mut ctx = Ctx {
                me: self.me,
                plan: &self.plan,
                traversal: &self.traversal,
                cells: &mut self.cells,
                stats: &mut self.stats,
                budget: self.budget * u64::from(self.lanes),
                lanes: self.lanes,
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
                    self.plan_turn = true;
                    return Poll::Worked(w);
                }
                PhasePoll::Blocked => {
                    // Waiting for cells: plan the next phase meanwhile.
                    if let Some(w) = self.plan_next(out) {
                        self.stats.work.add(&w);
                        return Poll::Worked(w);
                    }
                    return Poll::Blocked;
                }
                PhasePoll::Finished => {
                    let fetched = match self.algo.as_ref() {
                        Some(Algo::RayFront(a)) => a.fetched(),
                        _ => self.cells.stats.requested_remote - self.remote_at_start,
                    };
                    self.stats.fetched_per_phase.push(fetched);
                    let n = self.phase + 1;
                    if self.stats.received_per_phase.len() < n {
                        self.stats.received_per_phase.resize(n, 0);
                    }
                    if let Some(Algo::CellFlow(a)) = self.algo.take() {
                        self.next_padding = a.into_next_padding();
                    }
                    self.algo = None;
                    self.phase += 1;
                }
            }
        }
    }

    /// One bounded chunk of planning the next phase, if it is RayFront and
    /// not planned yet; once planned and once the running RayFront phase
    /// has requested its last cell, the next phase's first missing cells are
    /// requested (as far as the budget has room). `None` when there is no
    /// planning to do.
    fn plan_next(&mut self, out: &mut Vec<Action>) -> Option<Work> {
        let next = self.plan.phases.get(self.phase + 1)?;
        if !matches!(
            next.algorithm,
            SchedulerKind::RayFront | SchedulerKind::Auto
        ) {
            return None;
        }
        let mut ctx = Ctx {
            me: self.me,
            plan: &self.plan,
            traversal: &self.traversal,
            cells: &mut self.cells,
            stats: &mut self.stats,
            budget: self.budget * u64::from(self.lanes),
            lanes: self.lanes,
        };
        let front = self
            .next_front
            .get_or_insert_with(|| rayfront::RayFrontPhase::new(next, &mut ctx));
        if !front.is_planned() {
            return Some(front.plan_step(&mut ctx, out));
        }
        if !self.next_prefetched
            && let Some(Algo::RayFront(current)) = self.algo.as_ref()
            && current.all_requested()
        {
            self.next_prefetched = true;
            let fits = (ctx.cells.budget() / ctx.cells.cell_bytes().max(1)).max(1) as usize;
            let room = fits.saturating_sub(current.pinned_count());
            let busy: std::collections::HashSet<CellId> =
                current.remaining().iter().copied().collect();
            front.prefetch(&mut ctx, room, |id| busy.contains(&id), out);
        }
        None
    }

    fn start_phase(&mut self, out: &mut Vec<Action>) {
        let phase = self.plan.phases[self.phase].clone();
        self.stats.algorithms.push(phase.algorithm);
        self.remote_at_start = self.cells.stats.requested_remote;
        let next = self.plan.phases.get(self.phase + 1).cloned();
        let planned = self.next_front.take();
        self.next_prefetched = false;
        let mut ctx = Ctx {
            me: self.me,
            plan: &self.plan,
            traversal: &self.traversal,
            cells: &mut self.cells,
            stats: &mut self.stats,
            budget: self.budget * u64::from(self.lanes),
            lanes: self.lanes,
        };
        let padding = self.next_padding.take();
        self.algo = Some(match phase.algorithm {
            SchedulerKind::RayFront | SchedulerKind::Auto => Algo::RayFront(
                planned.unwrap_or_else(|| rayfront::RayFrontPhase::new(&phase, &mut ctx)),
            ),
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

#[expect(
    clippy::large_enum_variant,
    reason = "a node holds one phase at a time; boxing would buy nothing"
)]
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
