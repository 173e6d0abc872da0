//! The cell layer against hostile peers: the probes that once panicked a
//! worker's node thread, forged DATA and RETURN messages, and a seeded fuzz
//! of arbitrary message sequences from honest nodes mixed with a hostile
//! one, with a checker of the directory invariants among the honest nodes.
//!
//! `PARAVOL_FUZZ_ITERS` sets the number of fuzzed runs (default: a few
//! seconds in a debug build); `fuzz/run.sh` runs many in release.

// Helpers of tests: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

mod fuzz_support;

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::Arc;

use fuzz_support::{Rng, iterations, seed};
use glam::UVec3;
use paravol_common::cell::{CellData, CellGrid, CellId};
use paravol_common::render::sample::PreparedCell;
use paravol_common::schedule::cells::{CellManager, Policy, Refusal};
use paravol_common::schedule::plan::Homes;
use paravol_common::schedule::{Action, MSG_KINDS, Msg, MsgKind, NodeId};
use paravol_common::volume::VoxelData;

fn grid() -> CellGrid {
    CellGrid::new(UVec3::splat(12), 4).unwrap()
}

/// Cell `id` of `grid`, every voxel `value`.
fn cell_of(grid: &CellGrid, id: u32, value: u8) -> Arc<PreparedCell> {
    let id = CellId(id);
    let voxels = VoxelData::U8(vec![value; grid.block_voxels()]);
    let data = CellData::from_block(id, grid.coords(id), grid.cell_size(), voxels);
    Arc::new(PreparedCell::new(&data, None))
}

fn manager(me: u32, nodes: &[u32], budget_cells: u64) -> CellManager {
    let g = grid();
    let ids: Vec<NodeId> = nodes.iter().map(|n| NodeId(*n)).collect();
    let bytes = 1000;
    let mut m = CellManager::new(NodeId(me), Homes::new(&ids, 7), budget_cells * bytes, bytes);
    m.set_grid(g);
    m
}

/// A cell whose home is `home`.
fn homed_at(m: &CellManager, home: u32) -> u32 {
    (0..grid().n_cells())
        .find(|c| m.home(CellId(*c)) == NodeId(home))
        .unwrap()
}

/// Everything a refused message must leave unchanged.
fn snapshot(m: &CellManager) -> String {
    let dir: Vec<_> = (0..grid().n_cells())
        .map(|c| m.holders(CellId(c)).to_vec())
        .collect();
    format!(
        "{:?} {:?} {:?} {} {:?}",
        m.held(),
        m.tracked(),
        dir,
        m.bytes(),
        m.deferred_forwards()
    )
}

fn refused(m: &mut CellManager, from: u32, msg: Msg, why: Refusal) {
    let before = snapshot(m);
    let count = m.stats.refused;
    let mut out = Vec::new();
    assert_eq!(m.handle(NodeId(from), msg, &mut out), Err(why));
    assert!(out.is_empty(), "a refused message acted: {out:?}");
    assert_eq!(snapshot(m), before, "a refused message changed the state");
    assert_eq!(m.stats.refused, count + 1);
}

#[test]
fn the_probe_that_panicked_a_worker_is_refused() {
    // RETURN carrying a zero cell, RETURN_ACK, then a tracked RQST: the
    // home used to insert the returned cell, drop it on the ACK while its
    // directory still listed itself, and panic serving the RQST.
    let nodes = [1, 2];
    let mut home = manager(1, &nodes, 8);
    let c = homed_at(&home, 1);
    let g = grid();
    for from in [2, 99] {
        let why = if from == 2 {
            Refusal::NotHolder
        } else {
            Refusal::NotMember
        };
        refused(
            &mut home,
            from,
            Msg::Return {
                cell: cell_of(&g, c, 0),
            },
            why,
        );
        let why = if from == 2 {
            Refusal::NotFromHome
        } else {
            Refusal::NotMember
        };
        refused(&mut home, from, Msg::ReturnAck { cell: CellId(c) }, why);
    }
    let mut out = Vec::new();
    let rqst = Msg::Rqst {
        cell: CellId(c),
        requester: NodeId(2),
        tracked: true,
    };
    home.handle(NodeId(2), rqst, &mut out).unwrap();
    assert!(matches!(out[..], [Action::LoadHome { cell }] if cell == CellId(c)));
    out.clear();
    home.home_loaded(cell_of(&g, c, 9), &mut out);
    assert!(matches!(
        &out[..],
        [Action::Send {
            to: NodeId(2),
            msg: Msg::Data { tracked: true, .. }
        }]
    ));
    assert_eq!(home.holders(CellId(c)), &[NodeId(2)]);
    assert_eq!(home.stats.anomalies, 0);
}

#[test]
fn a_real_return_then_a_forged_ack_cannot_unlist_the_home() {
    let nodes = [1, 2, 3];
    let mut home = manager(1, &nodes, 8);
    let c = homed_at(&home, 1);
    let g = grid();
    let mut out = Vec::new();
    let rqst = |r| Msg::Rqst {
        cell: CellId(c),
        requester: NodeId(r),
        tracked: true,
    };
    home.handle(NodeId(2), rqst(2), &mut out).unwrap();
    home.home_loaded(cell_of(&g, c, 9), &mut out);
    // Node 2 holds the tracked copy and returns it: accepted.
    out.clear();
    let ret = Msg::Return {
        cell: cell_of(&g, c, 9),
    };
    home.handle(NodeId(2), ret, &mut out).unwrap();
    assert_eq!(home.holders(CellId(c)), &[NodeId(1)]);
    // A second RETURN from the same node is a replay.
    let ret = Msg::Return {
        cell: cell_of(&g, c, 0),
    };
    refused(&mut home, 2, ret, Refusal::NotHolder);
    // Only the home acknowledges: the home never takes an ACK.
    refused(
        &mut home,
        3,
        Msg::ReturnAck { cell: CellId(c) },
        Refusal::NotFromHome,
    );
    out.clear();
    home.handle(NodeId(3), rqst(3), &mut out).unwrap();
    assert!(matches!(
        &out[..],
        [Action::Send {
            to: NodeId(3),
            msg: Msg::Data { tracked: true, .. }
        }]
    ));
}

#[test]
fn forged_data_is_refused() {
    let nodes = [1, 2];
    let mut m = manager(1, &nodes, 8);
    let g = grid();
    let c = homed_at(&m, 2);
    let data = |cell, tracked| Msg::Data { cell, tracked };
    // Nobody asked for it.
    refused(
        &mut m,
        2,
        data(cell_of(&g, c, 5), false),
        Refusal::Unrequested,
    );
    let mut out = Vec::new();
    m.request(CellId(c), false, &mut out);
    // Asked untracked, sent tracked.
    refused(
        &mut m,
        2,
        data(cell_of(&g, c, 5), true),
        Refusal::TrackedMismatch,
    );
    // From outside the epoch, or claiming to be this node.
    refused(
        &mut m,
        77,
        data(cell_of(&g, c, 5), false),
        Refusal::NotMember,
    );
    refused(&mut m, 1, data(cell_of(&g, c, 5), false), Refusal::FromSelf);
    // A block of another grid's shape under this id.
    let other = CellGrid::new(UVec3::splat(12), 3).unwrap();
    refused(
        &mut m,
        2,
        data(cell_of(&other, c, 5), false),
        Refusal::WrongShape,
    );
    // A cell id outside the grid.
    let big = CellGrid::new(UVec3::splat(64), 4).unwrap();
    let far = cell_of(&big, grid().n_cells() + 3, 5);
    refused(&mut m, 2, data(far, false), Refusal::NoSuchCell);
    // The real answer is still taken.
    m.handle(NodeId(2), data(cell_of(&g, c, 5), false), &mut out)
        .unwrap();
    assert!(m.has(CellId(c)));
    // ... once.
    refused(
        &mut m,
        2,
        data(cell_of(&g, c, 6), false),
        Refusal::Unrequested,
    );
}

#[test]
fn forged_returns_and_control_messages_are_refused() {
    let nodes = [1, 2, 3];
    let mut m = manager(1, &nodes, 8);
    let g = grid();
    let mine = homed_at(&m, 1);
    let theirs = homed_at(&m, 2);
    let ret = |c| Msg::Return {
        cell: cell_of(&g, c, 1),
    };
    refused(&mut m, 2, ret(theirs), Refusal::NotHome);
    refused(&mut m, 2, ret(mine), Refusal::NotHolder);
    let other = CellGrid::new(UVec3::splat(12), 3).unwrap();
    let wrong = Msg::Return {
        cell: cell_of(&other, mine, 1),
    };
    refused(&mut m, 2, wrong, Refusal::WrongShape);
    let rqst = |c, r| Msg::Rqst {
        cell: CellId(c),
        requester: NodeId(r),
        tracked: true,
    };
    refused(&mut m, 2, rqst(theirs, 2), Refusal::NotHome);
    refused(&mut m, 2, rqst(mine, 3), Refusal::WrongRequester);
    let frwd = |c, r| Msg::Frwd {
        cell: CellId(c),
        requester: NodeId(r),
    };
    refused(&mut m, 3, frwd(theirs, 3), Refusal::NotFromHome);
    refused(&mut m, 2, frwd(theirs, 3), Refusal::Unrequested);
    assert_eq!(m.stats.anomalies, 1, "a home's forward that finds nothing");
    refused(&mut m, 2, frwd(theirs, 1), Refusal::WrongRequester);
    refused(&mut m, 2, frwd(theirs, 50), Refusal::WrongRequester);
    let t = CellId(theirs);
    refused(&mut m, 2, Msg::Inv { cell: t }, Refusal::NotPending);
    refused(&mut m, 2, Msg::Dinv { cell: t }, Refusal::NotPending);
    refused(&mut m, 2, Msg::ReturnAck { cell: t }, Refusal::NotPending);
    refused(&mut m, 2, Msg::Miss { cell: t }, Refusal::Unrequested);
    refused(&mut m, 3, Msg::InvRqst { cell: t }, Refusal::NotHome);
    let out_of_range = CellId(grid().n_cells());
    refused(
        &mut m,
        2,
        Msg::NbrRqst { cell: out_of_range },
        Refusal::NoSuchCell,
    );
}

/// A message in a trace.
fn show(msg: &Msg) -> String {
    match msg {
        Msg::Data { tracked, cell } => format!("Data(tracked={tracked}, side {})", cell.side),
        Msg::Return { cell } => format!("Return(side {})", cell.side),
        m => format!("{m:?}"),
    }
}

/// Honest nodes 0..H and one hostile node, on FIFO links.
struct Cluster {
    grid: CellGrid,
    nodes: Vec<CellManager>,
    hostile: NodeId,
    links: BTreeMap<(NodeId, NodeId), VecDeque<Msg>>,
    loads: Vec<(usize, CellId)>,
    /// (cell, node): tracked DATA or a FRWD for that node on its way.
    incoming: HashMap<(CellId, NodeId), u32>,
    /// (cell, node): an INV or RETURN-ACK on its way.
    ending: HashMap<(CellId, NodeId), u32>,
    /// (cell, node): the node's tracked RQST on its way to the home.
    asking: HashMap<(CellId, NodeId), u32>,
    /// Messages honest nodes refused from honest nodes.
    honest_refusals: u64,
    /// Honest messages delivered, by kind (the harness must reach them all).
    kinds: BTreeMap<MsgKind, u64>,
    /// What happened, for the report of a failure.
    trace: Vec<(Option<CellId>, String)>,
}

impl Cluster {
    fn new(rng: &mut Rng, honest: u32, hostile_member: bool) -> Cluster {
        let g = CellGrid::new(UVec3::splat(4 * (1 + rng.below(3) as u32)), 4).unwrap();
        let hostile = NodeId(honest);
        let mut ids: Vec<NodeId> = (0..honest).map(NodeId).collect();
        if hostile_member {
            ids.push(hostile);
        }
        let homes = Homes::new(&ids, rng.next());
        let cell_bytes = 100;
        let directory = rng.below(2) == 0;
        let nodes = (0..honest)
            .map(|i| {
                let budget = (1 + rng.below(6)) * cell_bytes;
                let mut m = CellManager::new(NodeId(i), homes.clone(), budget, cell_bytes);
                m.set_grid(g);
                if directory {
                    m.set_policy(Policy::Directory);
                }
                m
            })
            .collect();
        Cluster {
            grid: g,
            nodes,
            hostile,
            links: BTreeMap::new(),
            loads: Vec::new(),
            incoming: HashMap::new(),
            ending: HashMap::new(),
            asking: HashMap::new(),
            honest_refusals: 0,
            kinds: BTreeMap::new(),
            trace: Vec::new(),
        }
    }

    fn key(msg: &Msg, to: NodeId) -> Option<(u8, CellId, NodeId)> {
        match msg {
            Msg::Data {
                cell,
                tracked: true,
            } => Some((0, cell.id, to)),
            Msg::Frwd { cell, requester } => Some((0, *cell, *requester)),
            Msg::Inv { cell } | Msg::ReturnAck { cell } => Some((1, *cell, to)),
            Msg::Rqst {
                cell,
                requester,
                tracked: true,
            } => Some((2, *cell, *requester)),
            _ => None,
        }
    }

    fn count(&mut self, msg: &Msg, to: NodeId, delta: i32) {
        if let Some((which, cell, node)) = Cluster::key(msg, to) {
            let map = match which {
                0 => &mut self.incoming,
                1 => &mut self.ending,
                _ => &mut self.asking,
            };
            let c = map.entry((cell, node)).or_default();
            *c = c.checked_add_signed(delta).unwrap();
            if *c == 0 {
                map.remove(&(cell, node));
            }
        }
    }

    fn take(&mut self, i: usize, out: Vec<Action>) {
        let me = NodeId(i as u32);
        for a in out {
            match a {
                Action::Send { to, msg } => {
                    self.note(
                        Some(msg.cell()),
                        format!("  {me} sends {to} {}", show(&msg)),
                    );
                    assert_ne!(to, me, "a node sent itself a message");
                    self.count(&msg, to, 1);
                    self.links.entry((me, to)).or_default().push_back(msg);
                }
                Action::LoadHome { cell } => {
                    assert_eq!(self.nodes[i].home(cell), me, "loads only its own cells");
                    self.loads.push((i, cell));
                }
                Action::TileDone { .. } => unreachable!("the cell layer renders nothing"),
            }
        }
    }

    /// A message the hostile node makes up.
    fn forge(&self, rng: &mut Rng) -> Msg {
        let n = self.grid.n_cells();
        let cell = CellId(if rng.below(8) == 0 {
            n + rng.below(4) as u32
        } else {
            rng.below(u64::from(n)) as u32
        });
        let node = NodeId(rng.below(self.nodes.len() as u64 + 2) as u32);
        let block = |rng: &mut Rng| {
            if rng.below(6) == 0 || cell.0 >= n {
                let other = CellGrid::new(UVec3::splat(64), 2 + rng.below(3) as u32).unwrap();
                cell_of(&other, cell.0.min(other.n_cells() - 1), 3)
            } else {
                cell_of(&self.grid, cell.0, 200)
            }
        };
        let tracked = rng.below(2) == 0;
        match rng.below(10) {
            0 => Msg::Rqst {
                cell,
                requester: if rng.below(4) == 0 {
                    node
                } else {
                    self.hostile
                },
                tracked,
            },
            1 => Msg::Frwd {
                cell,
                requester: node,
            },
            2 => Msg::Data {
                cell: block(rng),
                tracked,
            },
            3 => Msg::InvRqst { cell },
            4 => Msg::Inv { cell },
            5 => Msg::Dinv { cell },
            6 => Msg::Return { cell: block(rng) },
            7 => Msg::ReturnAck { cell },
            8 => Msg::NbrRqst { cell },
            _ => Msg::Miss { cell },
        }
    }

    fn step(&mut self, rng: &mut Rng, hostile_active: bool) {
        let h = self.nodes.len();
        let n = u64::from(self.grid.n_cells());
        let mut out = Vec::new();
        match rng.below(16) {
            0..=2 => {
                let i = rng.below(h as u64) as usize;
                let cell = CellId(rng.below(n) as u32);
                let tracked = rng.below(2) == 0;
                self.note(Some(cell), format!("{i} requests tracked={tracked}"));
                self.nodes[i].request(cell, tracked, &mut out);
                self.take(i, out);
            }
            3 => {
                let i = rng.below(h as u64) as usize;
                let cell = CellId(rng.below(n) as u32);
                let nb = NodeId(rng.below(h as u64) as u32);
                self.note(Some(cell), format!("{i} asks neighbour {nb}"));
                self.nodes[i].request_from_neighbour(cell, nb, &mut out);
                self.take(i, out);
            }
            4 => {
                let i = rng.below(h as u64) as usize;
                let cell = CellId(rng.below(n) as u32);
                if rng.below(2) == 0 {
                    self.note(Some(cell), format!("{i} drops"));
                    self.nodes[i].drop_cell(cell);
                } else {
                    self.nodes[i].pin(cell);
                    self.note(None, format!("{i} makes room"));
                    self.nodes[i].make_room(&mut out);
                    self.nodes[i].unpin(cell);
                }
                self.take(i, out);
            }
            5..=6 if !self.loads.is_empty() => {
                let k = rng.below(self.loads.len() as u64) as usize;
                let (i, cell) = self.loads.swap_remove(k);
                let c = cell_of(&self.grid, cell.0, 100);
                self.note(Some(cell), format!("{i} loaded"));
                self.nodes[i].home_loaded(c, &mut out);
                self.take(i, out);
            }
            7 if hostile_active => {
                let to = rng.below(h as u64) as usize;
                let msg = self.forge(rng);
                let what = format!("hostile -> {to}: {}", show(&msg));
                let cell = msg.cell();
                let r = self.nodes[to].handle(self.hostile, msg, &mut out);
                self.note(Some(cell), format!("{what}: {r:?}"));
                self.take(to, out);
            }
            _ => self.deliver_one(rng),
        }
    }

    fn deliver_one(&mut self, rng: &mut Rng) {
        if self.links.is_empty() {
            return;
        }
        let k = rng.below(self.links.len() as u64) as usize;
        let key = *self.links.keys().nth(k).unwrap();
        let (from, to) = key;
        let q = self.links.get_mut(&key).unwrap();
        let msg = q.pop_front().unwrap();
        if q.is_empty() {
            self.links.remove(&key);
        }
        if to == self.hostile {
            // Swallowed: what the home believes is on its way stays so.
            return;
        }
        self.count(&msg, to, -1);
        *self.kinds.entry(msg.kind()).or_default() += 1;
        let i = to.0 as usize;
        let mut out = Vec::new();
        let what = format!("{from} -> {to}: {}", show(&msg));
        let cell = msg.cell();
        let r = self.nodes[i].handle(from, msg, &mut out);
        self.note(Some(cell), format!("{what}: {r:?}"));
        if r.is_err() {
            self.honest_refusals += 1;
        }
        self.take(i, out);
    }

    fn note(&mut self, cell: Option<CellId>, what: String) {
        self.trace.push((cell, what));
    }

    /// The trace of one cell (and the cell-less events).
    fn story(&self, cell: CellId) -> String {
        self.trace
            .iter()
            .filter(|(c, _)| c.is_none_or(|c| c == cell))
            .map(|(_, w)| w.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// Every honest home's directory, the hostile node aside, lists exactly
    /// the honest nodes with a tracked copy or one on its way that they
    /// still await, minus those whose copy is being ended. Nodes whose
    /// tracked RQST the home has not served yet (on its way, or waiting for
    /// the load) are left out of the comparison: a hostile member can hand
    /// them a copy first, and the home lists them when it serves the RQST,
    /// which FIFO links deliver before anything else they send about it.
    fn check(&self) -> Result<(), String> {
        let mut actual: HashMap<CellId, Vec<NodeId>> = HashMap::new();
        let mut add = |c: CellId, n: NodeId| {
            let v = actual.entry(c).or_default();
            if !v.contains(&n) {
                v.push(n);
            }
        };
        for m in &self.nodes {
            for c in m.tracked() {
                if !self.ending.contains_key(&(c, m.me())) {
                    add(c, m.me());
                }
            }
            for (c, r) in m.deferred_forwards() {
                add(c, r);
            }
        }
        for &(c, n) in self.incoming.keys() {
            // A tracked copy on its way counts while its node awaits one (a
            // forged copy may have answered the request first; a FRWD the
            // hostile node swallowed never arrives).
            if n != self.hostile && self.nodes[n.0 as usize].request_of(c) == Some(true) {
                add(c, n);
            }
        }
        for c in 0..self.grid.n_cells() {
            let c = CellId(c);
            let home = self.nodes[0].home(c);
            if home == self.hostile {
                continue;
            }
            let m = &self.nodes[home.0 as usize];
            let mut pending = m.awaiting_load(c);
            pending.extend(
                self.asking
                    .keys()
                    .filter(|(cc, _)| *cc == c)
                    .map(|(_, n)| *n),
            );
            pending.push(self.hostile);
            let mut listed: Vec<NodeId> = m
                .holders(c)
                .iter()
                .copied()
                .filter(|n| !pending.contains(n))
                .collect();
            listed.sort_unstable();
            let mut held = actual
                .get(&c)
                .cloned()
                .unwrap_or_default()
                .into_iter()
                .filter(|n| !pending.contains(n))
                .collect::<Vec<_>>();
            held.sort_unstable();
            if listed != held {
                return Err(format!(
                    "{c}: home {home} lists {listed:?}, honest holders are {held:?}\n{}",
                    self.story(c)
                ));
            }
        }
        Ok(())
    }
}

fn run(seed: u64, hostile: u8) -> Result<Cluster, String> {
    let mut rng = Rng::new(seed);
    let honest = 2 + rng.below(3) as u32;
    let mut c = Cluster::new(&mut rng, honest, hostile == 2);
    let steps = 50 + rng.below(400);
    for s in 0..steps {
        c.step(&mut rng, hostile > 0);
        c.check()
            .map_err(|e| format!("seed {seed:#x}, step {s}: {e}"))?;
    }
    // Drain every link and load: the honest state settles consistent.
    let mut guard = 0;
    while !c.links.is_empty() || !c.loads.is_empty() {
        if !c.loads.is_empty() {
            let (i, cell) = c.loads.pop().unwrap();
            let mut out = Vec::new();
            let cd = cell_of(&c.grid, cell.0, 100);
            c.nodes[i].home_loaded(cd, &mut out);
            c.take(i, out);
        }
        c.deliver_one(&mut rng);
        c.check()
            .map_err(|e| format!("seed {seed:#x}, drain: {e}"))?;
        guard += 1;
        assert!(guard < 100_000, "seed {seed:#x}: messages never settle");
    }
    Ok(c)
}

#[test]
fn fuzz_honest_clusters_refuse_nothing_and_keep_the_directory() {
    let mut kinds: BTreeMap<MsgKind, u64> = BTreeMap::new();
    for i in 0..iterations(2000) {
        let seed = seed(0xC0FFEE, i);
        let c = run(seed, 0).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            c.honest_refusals, 0,
            "seed {seed:#x}: an honest message was refused"
        );
        for n in &c.nodes {
            assert_eq!(n.stats.anomalies, 0, "seed {seed:#x}");
            assert_eq!(n.stats.refused, 0, "seed {seed:#x}");
        }
        for (k, n) in c.kinds {
            *kinds.entry(k).or_default() += n;
        }
    }
    for k in MSG_KINDS {
        assert!(
            kinds.contains_key(&k),
            "no honest {k:?} was ever delivered: {kinds:?}"
        );
    }
}

#[test]
fn fuzz_a_hostile_peer_cannot_panic_nodes_or_break_honest_directories() {
    let mut refused = 0;
    for i in 0..iterations(2000) {
        let seed = seed(0xBAD, i);
        // Alternately outside the epoch and a member of it.
        let c = run(seed, 1 + (i % 2) as u8).unwrap_or_else(|e| panic!("{e}"));
        refused += c.nodes.iter().map(|n| n.stats.refused).sum::<u64>();
    }
    assert!(
        refused > 0,
        "the hostile node never sent anything refusable"
    );
}
