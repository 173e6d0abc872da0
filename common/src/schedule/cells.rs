//! A node's cells: its software cache under a byte budget, the distributed
//! directory of the cells it is home to, and the message protocol that
//! moves cells between nodes (§4.1, Fig. 4.2).
//!
//! Two kinds of copy exist. *Tracked* copies (ActiveRay) are listed in the
//! home's directory and leave a node only with the home's consent
//! (INVRQST → INV / DINV) or by returning home (§4.3.5). *Untracked* copies
//! (RayFront, CellFlow, the baselines, and a home's serving copies) are
//! private and dropped at will; their source of truth is the home's store.
//!
//! Invariants:
//! - a home's directory lists exactly the nodes holding a tracked copy or
//!   with a tracked DATA on its way to them, minus those with an INV or
//!   RETURN-ACK on its way (checked after every event by the simulator);
//! - a node other than the home never drops the last tracked copy: it asks
//!   (DINV keeps it) or returns it home; only the home may put its own cell
//!   back at rest in its store, from which it can always reload it;
//! - links are FIFO, so a holder always serves every FRWD sent to it before
//!   the INV or RETURN-ACK that ends its copy;
//! - a cell is requested at most once until it arrives;
//! - a peer's message is admitted only if an honest member could have sent
//!   it in the node's current state ([`CellManager::admit`]): it comes from
//!   another member of the epoch, names a cell of the grid, carries a block
//!   of the grid's shape, and answers something this node asked (DATA,
//!   MISS), was listed for (RETURN), or is pending (INV, DINV, RETURN-ACK),
//!   and only the home forwards, acknowledges or invalidates. Anything else
//!   is a [`Refusal`]: dropped, counted in [`CellStats::refused`], and
//!   never changes the cache or the directory, so no peer can break the
//!   invariants above or panic the node.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::cell::{CellGrid, CellId};
use crate::render::cache::IdMap;
use crate::render::sample::PreparedCell;
use crate::schedule::plan::{Homes, NodeId};
use crate::schedule::{Action, Msg};

/// Counters of cell traffic at one node.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CellStats {
    /// Cells this node asked for (its own home cells included).
    pub requested: u64,
    /// Cells this node asked other nodes for.
    pub requested_remote: u64,
    /// Cells that arrived here.
    pub received: u64,
    /// Cells this node sent.
    pub sent: u64,
    /// Cells evicted (dropped from the cache).
    pub evicted: u64,
    /// Cells returned to their home.
    pub returned_home: u64,
    /// Home cells loaded (decompressed or made) from this node's store.
    pub loaded: u64,
    /// Forwards from the home that found no copy, or a home listed without
    /// its copy (must stay 0).
    pub anomalies: u64,
    /// Peak bytes held.
    pub peak_bytes: u64,
    /// Peer messages refused as protocol errors (dropped unhandled).
    #[serde(default)]
    pub refused: u64,
    /// Cells that arrived from a node other than their home (an untracked
    /// copy from a ring neighbour, CellFlow).
    #[serde(default)]
    pub from_neighbours: u64,
    /// Neighbour requests answered MISS (then asked of the home).
    #[serde(default)]
    pub neighbour_misses: u64,
}

/// Why a peer's message was refused: the sequence would break an invariant
/// of the cell layer, so no honest member of the epoch could have sent it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Refusal {
    /// The sender is this node.
    #[error("the message claims to come from this node")]
    FromSelf,
    /// The sender is not a member of the epoch.
    #[error("the sender is not a member of the epoch")]
    NotMember,
    /// The cell id is outside the job's grid.
    #[error("the cell is outside the grid")]
    NoSuchCell,
    /// The voxel block does not have the grid's shape or place.
    #[error("the voxel block does not have the grid's shape")]
    WrongShape,
    /// Only a cell's home takes this message, and this node is not it.
    #[error("this node is not the cell's home")]
    NotHome,
    /// Only the cell's home sends this message, and the sender is not it.
    #[error("the sender is not the cell's home")]
    NotFromHome,
    /// The requester named is not the sender, or not a member.
    #[error("the requester named is not allowed")]
    WrongRequester,
    /// A cell (or a miss) this node never asked for, or a forward for a
    /// cell it neither holds nor awaits.
    #[error("this node did not ask for the cell")]
    Unrequested,
    /// A DATA whose tracking differs from the request's.
    #[error("the copy's tracking differs from the request's")]
    TrackedMismatch,
    /// A RETURN from a node the directory does not list as a holder.
    #[error("the sender does not hold a tracked copy")]
    NotHolder,
    /// An INV, DINV or RETURN-ACK for a copy with no such request pending.
    #[error("no invalidation or return of the cell is pending")]
    NotPending,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Normal,
    InvPending,
    ReturnPending,
}

#[derive(Clone, Debug)]
struct Entry {
    cell: Arc<PreparedCell>,
    tracked: bool,
    pins: u32,
    state: State,
    last: u64,
}

/// Eviction policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Policy {
    /// Drop least recently used untracked copies when over budget.
    Lru,
    /// ActiveRay: also invalidate tracked copies from 80% of the budget and
    /// return them home from 95%.
    Directory,
}

/// A node's cells.
#[derive(Debug)]
pub struct CellManager {
    me: NodeId,
    homes: Homes,
    budget: u64,
    cell_bytes: u64,
    policy: Policy,
    cache: IdMap<CellId, Entry>,
    lru: BTreeMap<u64, CellId>,
    tick: u64,
    bytes: u64,
    requested: IdMap<CellId, bool>,
    arrived: Vec<CellId>,
    directory: IdMap<CellId, Vec<NodeId>>,
    loading: IdMap<CellId, Vec<(NodeId, bool)>>,
    pins_pending: IdMap<CellId, u32>,
    /// Forwards for cells on their way here, served when they arrive.
    deferred: IdMap<CellId, Vec<NodeId>>,
    /// The job's grid, when known: cell ids and block shapes are checked
    /// against it.
    grid: Option<CellGrid>,
    /// Traffic counters.
    pub stats: CellStats,
}

impl CellManager {
    /// The cells of node `me` with a cache of `budget` bytes, each cell
    /// counted as `cell_bytes`.
    pub fn new(me: NodeId, homes: Homes, budget: u64, cell_bytes: u64) -> CellManager {
        CellManager {
            me,
            homes,
            budget,
            cell_bytes: cell_bytes.max(1),
            policy: Policy::Lru,
            cache: IdMap::default(),
            lru: BTreeMap::new(),
            tick: 0,
            bytes: 0,
            requested: IdMap::default(),
            arrived: Vec::new(),
            directory: IdMap::default(),
            loading: IdMap::default(),
            pins_pending: IdMap::default(),
            deferred: IdMap::default(),
            grid: None,
            stats: CellStats::default(),
        }
    }

    /// Checks cell ids and the shape of arriving blocks against `grid`.
    pub fn set_grid(&mut self, grid: CellGrid) {
        self.grid = Some(grid);
    }

    /// This node.
    pub fn me(&self) -> NodeId {
        self.me
    }

    /// Sets the eviction policy.
    pub fn set_policy(&mut self, policy: Policy) {
        self.policy = policy;
    }

    /// The cache budget in bytes.
    pub fn budget(&self) -> u64 {
        self.budget
    }

    /// Bytes one cell takes.
    pub fn cell_bytes(&self) -> u64 {
        self.cell_bytes
    }

    /// Bytes held now.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// The home of a cell.
    pub fn home(&self, cell: CellId) -> NodeId {
        self.homes.home(cell)
    }

    /// Replaces the home placement (after a node is lost).
    pub fn set_homes(&mut self, homes: Homes) {
        self.homes = homes;
    }

    /// Whether the cell is held here.
    pub fn has(&self, cell: CellId) -> bool {
        self.cache.contains_key(&cell)
    }

    /// Whether the cell is held with a tracked copy.
    pub fn is_tracked(&self, cell: CellId) -> bool {
        self.cache.get(&cell).is_some_and(|e| e.tracked)
    }

    /// Whether a request for the cell is outstanding.
    pub fn is_requested(&self, cell: CellId) -> bool {
        self.requested.contains_key(&cell)
    }

    /// The outstanding request for the cell, if any: whether it is tracked.
    pub fn request_of(&self, cell: CellId) -> Option<bool> {
        self.requested.get(&cell).copied()
    }

    /// The cell, if held, without marking it recently used: for lookups
    /// from several threads at once, whose recency [`CellManager::touch`]
    /// replays afterwards.
    pub fn peek(&self, cell: CellId) -> Option<&PreparedCell> {
        self.cache.get(&cell).map(|e| &*e.cell)
    }

    /// Marks the cell recently used, if held; whether it is.
    pub fn touch(&mut self, cell: CellId) -> bool {
        self.tick += 1;
        let tick = self.tick;
        let Some(e) = self.cache.get_mut(&cell) else {
            return false;
        };
        let old = std::mem::replace(&mut e.last, tick);
        self.lru.remove(&old);
        self.lru.insert(tick, cell);
        true
    }

    /// The cell, if held (marks it recently used).
    pub fn get(&mut self, cell: CellId) -> Option<Arc<PreparedCell>> {
        if !self.touch(cell) {
            return None;
        }
        self.cache.get(&cell).map(|e| Arc::clone(&e.cell))
    }

    /// Cells that arrived since the last call.
    pub fn take_arrived(&mut self) -> Vec<CellId> {
        std::mem::take(&mut self.arrived)
    }

    /// Keeps a cell from eviction until unpinned; a cell not held yet is
    /// pinned the moment it arrives (so a prefetched cell cannot be evicted
    /// before it is used).
    pub fn pin(&mut self, cell: CellId) {
        match self.cache.get_mut(&cell) {
            Some(e) => e.pins += 1,
            None => *self.pins_pending.entry(cell).or_default() += 1,
        }
    }

    /// Undoes one [`CellManager::pin`].
    pub fn unpin(&mut self, cell: CellId) {
        match self.cache.get_mut(&cell) {
            Some(e) => e.pins = e.pins.saturating_sub(1),
            None => {
                if let Some(p) = self.pins_pending.get_mut(&cell) {
                    *p = p.saturating_sub(1);
                    if *p == 0 {
                        self.pins_pending.remove(&cell);
                    }
                }
            }
        }
    }

    /// Drops an untracked copy now (tracked copies follow the protocol).
    pub fn drop_cell(&mut self, cell: CellId) {
        if self.cache.get(&cell).is_some_and(|e| !e.tracked) {
            self.remove(cell);
            self.stats.evicted += 1;
        }
    }

    /// Asks for a cell (no-op when held or already asked for). Tracked
    /// requests go through the home's directory.
    pub fn request(&mut self, cell: CellId, tracked: bool, out: &mut Vec<Action>) {
        if self.cache.contains_key(&cell) || self.requested.contains_key(&cell) {
            return;
        }
        self.requested.insert(cell, tracked);
        self.stats.requested += 1;
        let home = self.homes.home(cell);
        if home != self.me {
            self.stats.requested_remote += 1;
        }
        if home == self.me {
            self.home_request(cell, self.me, tracked, out);
        } else {
            send(
                out,
                home,
                Msg::Rqst {
                    cell,
                    requester: self.me,
                    tracked,
                },
            );
        }
    }

    /// Asks a ring neighbour for a cell first (CellFlow); a miss falls back
    /// to the home.
    pub fn request_from_neighbour(
        &mut self,
        cell: CellId,
        neighbour: NodeId,
        out: &mut Vec<Action>,
    ) {
        if neighbour == self.me {
            self.request(cell, false, out);
            return;
        }
        if self.cache.contains_key(&cell) || self.requested.contains_key(&cell) {
            return;
        }
        self.requested.insert(cell, false);
        self.stats.requested += 1;
        self.stats.requested_remote += 1;
        send(out, neighbour, Msg::NbrRqst { cell });
    }

    /// Whether an honest member could have sent `msg` from `from` to this
    /// node in its current state. Reads only; [`CellManager::handle`] calls
    /// it first.
    pub fn admit(&self, from: NodeId, msg: &Msg) -> Result<(), Refusal> {
        if from == self.me {
            return Err(Refusal::FromSelf);
        }
        let member = |n: NodeId| self.homes.nodes().contains(&n);
        if !member(from) {
            return Err(Refusal::NotMember);
        }
        let id = msg.cell();
        if let Some(g) = &self.grid
            && id.0 >= g.n_cells()
        {
            return Err(Refusal::NoSuchCell);
        }
        let shape = |c: &PreparedCell| match &self.grid {
            Some(g) if c.side != g.block_side() || c.coords != g.coords(c.id) => {
                Err(Refusal::WrongShape)
            }
            _ => Ok(()),
        };
        let home = self.homes.home(id);
        let pending = |want: State| match self.cache.get(&id) {
            Some(e) if e.tracked && e.state == want => Ok(()),
            _ => Err(Refusal::NotPending),
        };
        match msg {
            Msg::Rqst { requester, .. } => {
                if home != self.me {
                    Err(Refusal::NotHome)
                } else if *requester != from {
                    Err(Refusal::WrongRequester)
                } else {
                    Ok(())
                }
            }
            Msg::Frwd { requester, .. } => {
                if from != home {
                    Err(Refusal::NotFromHome)
                } else if *requester == self.me || !member(*requester) {
                    Err(Refusal::WrongRequester)
                } else if !self.cache.contains_key(&id) && self.requested.get(&id) != Some(&true) {
                    Err(Refusal::Unrequested)
                } else {
                    Ok(())
                }
            }
            Msg::Data { cell, tracked } => {
                shape(cell)?;
                match self.requested.get(&id) {
                    None => Err(Refusal::Unrequested),
                    Some(t) if t != tracked => Err(Refusal::TrackedMismatch),
                    // The home never fetches a tracked copy of its own cell.
                    Some(_) if *tracked && home == self.me => Err(Refusal::NotHome),
                    Some(_) => Ok(()),
                }
            }
            Msg::InvRqst { .. } if home != self.me => Err(Refusal::NotHome),
            Msg::InvRqst { .. } | Msg::NbrRqst { .. } => Ok(()),
            Msg::Inv { .. } | Msg::Dinv { .. } | Msg::ReturnAck { .. } if from != home => {
                Err(Refusal::NotFromHome)
            }
            Msg::Inv { .. } | Msg::Dinv { .. } => pending(State::InvPending),
            Msg::ReturnAck { .. } => pending(State::ReturnPending),
            Msg::Return { cell } => {
                shape(cell)?;
                if home != self.me {
                    Err(Refusal::NotHome)
                } else if !self.holders(id).contains(&from) {
                    Err(Refusal::NotHolder)
                } else {
                    Ok(())
                }
            }
            Msg::Miss { .. } => match self.requested.get(&id) {
                Some(false) => Ok(()),
                _ => Err(Refusal::Unrequested),
            },
        }
    }

    /// Handles a message from `from`. A message [`CellManager::admit`]
    /// refuses is dropped and counted, and changes nothing else.
    pub fn handle(&mut self, from: NodeId, msg: Msg, out: &mut Vec<Action>) -> Result<(), Refusal> {
        if let Err(r) = self.admit(from, &msg) {
            self.stats.refused += 1;
            if matches!(msg, Msg::Frwd { .. }) && r == Refusal::Unrequested {
                // A forward from the home that found no copy: impossible
                // among honest nodes on FIFO links.
                self.stats.anomalies += 1;
            }
            return Err(r);
        }
        match msg {
            Msg::Rqst {
                cell,
                requester,
                tracked,
            } => self.home_request(cell, requester, tracked, out),
            Msg::Frwd { cell, requester } => {
                if let Some(e) = self.cache.get(&cell) {
                    let c = Arc::clone(&e.cell);
                    self.send_data(requester, c, true, out);
                } else {
                    // Our own copy is on its way (the home listed us when it
                    // sent it): pass the cell on the moment it lands. (A
                    // forward for a cell neither held nor awaited is refused
                    // by `admit`: with FIFO links it cannot happen.)
                    let waiting = self.deferred.entry(cell).or_default();
                    if !waiting.contains(&requester) {
                        waiting.push(requester);
                    }
                }
            }
            Msg::Data { cell, tracked } => {
                if !tracked && from != self.homes.home(cell.id) {
                    self.stats.from_neighbours += 1;
                }
                self.receive(cell, tracked, out)
            }
            Msg::InvRqst { cell } => {
                let holders = self.directory.entry(cell).or_default();
                if holders.contains(&from) && holders.len() > 1 {
                    holders.retain(|h| *h != from);
                    send(out, from, Msg::Inv { cell });
                } else if !holders.contains(&from) {
                    send(out, from, Msg::Inv { cell });
                } else {
                    send(out, from, Msg::Dinv { cell });
                }
            }
            Msg::Inv { cell } => {
                if self.cache.contains_key(&cell) {
                    self.remove(cell);
                    self.stats.evicted += 1;
                }
            }
            Msg::Dinv { cell } => {
                self.tick += 1;
                let tick = self.tick;
                if let Some(e) = self.cache.get_mut(&cell) {
                    e.state = State::Normal;
                    let old = std::mem::replace(&mut e.last, tick);
                    self.lru.remove(&old);
                    self.lru.insert(tick, cell);
                }
            }
            Msg::Return { cell } => {
                let id = cell.id;
                let holders = self.directory.entry(id).or_default();
                holders.retain(|h| *h != from);
                if !holders.contains(&self.me) {
                    holders.push(self.me);
                }
                if let Some(e) = self.cache.get_mut(&id) {
                    e.tracked = true;
                } else {
                    self.insert(cell, true);
                }
                send(out, from, Msg::ReturnAck { cell: id });
                self.make_room(out);
            }
            Msg::ReturnAck { cell } => {
                if self.cache.contains_key(&cell) {
                    self.remove(cell);
                    self.stats.returned_home += 1;
                }
            }
            Msg::NbrRqst { cell } => {
                if let Some(e) = self.cache.get(&cell) {
                    let c = Arc::clone(&e.cell);
                    self.send_data(from, c, false, out);
                } else {
                    send(out, from, Msg::Miss { cell });
                }
            }
            Msg::Miss { cell } => {
                self.stats.neighbour_misses += 1;
                let home = self.homes.home(cell);
                if home == self.me {
                    self.home_request(cell, self.me, false, out);
                } else {
                    send(
                        out,
                        home,
                        Msg::Rqst {
                            cell,
                            requester: self.me,
                            tracked: false,
                        },
                    );
                }
            }
        }
        Ok(())
    }

    /// A home cell finished loading from this node's store.
    pub fn home_loaded(&mut self, cell: Arc<PreparedCell>, out: &mut Vec<Action>) {
        self.stats.loaded += 1;
        let id = cell.id;
        let waiting = self.loading.remove(&id).unwrap_or_default();
        let mut mine = None;
        for (requester, tracked) in waiting {
            if tracked {
                let d = self.directory.entry(id).or_default();
                if !d.contains(&requester) {
                    d.push(requester);
                }
            }
            if requester == self.me {
                mine = Some(tracked);
            } else {
                self.send_data(requester, Arc::clone(&cell), tracked, out);
            }
        }
        match mine {
            Some(tracked) => self.receive(cell, tracked, out),
            None if !self.cache.contains_key(&id)
                && self.bytes + self.cell_bytes <= self.budget =>
            {
                // Keep a serving copy while there is room; it is the first
                // thing evicted.
                self.insert(cell, false);
            }
            None => {}
        }
    }

    /// The tracked holders of a home cell (for invariant checks).
    pub fn holders(&self, cell: CellId) -> &[NodeId] {
        self.directory.get(&cell).map_or(&[], |v| v.as_slice())
    }

    /// Nodes waiting for a tracked copy of a home cell that is loading (for
    /// invariant checks: the directory lists them when it is loaded).
    pub fn awaiting_load(&self, cell: CellId) -> Vec<NodeId> {
        self.loading
            .get(&cell)
            .map(|w| w.iter().filter(|(_, t)| *t).map(|(n, _)| *n).collect())
            .unwrap_or_default()
    }

    /// Cells held with a tracked copy (for invariant checks).
    pub fn tracked(&self) -> Vec<CellId> {
        let mut v: Vec<CellId> = self
            .cache
            .iter()
            .filter(|(_, e)| e.tracked)
            .map(|(id, _)| *id)
            .collect();
        v.sort_unstable();
        v
    }

    /// Every cell held, least recently used first (for invariant checks).
    pub fn recency(&self) -> Vec<CellId> {
        self.lru.values().copied().collect()
    }

    /// Every cell held.
    pub fn held(&self) -> Vec<CellId> {
        let mut v: Vec<CellId> = self.cache.keys().copied().collect();
        v.sort_unstable();
        v
    }

    fn home_request(
        &mut self,
        cell: CellId,
        requester: NodeId,
        tracked: bool,
        out: &mut Vec<Action>,
    ) {
        // The home never fetches its own cell over the network: it loads it
        // from its store. (Forwarding its own request raced with a holder
        // returning the cell and delivered a second, untracked-by-anyone copy.)
        if tracked && requester != self.me {
            let n = self.homes.nodes().len().max(1) as u32;
            let dist = |h: NodeId| {
                let d = h.0.abs_diff(requester.0) % n;
                d.min(n - d)
            };
            let holders = self.directory.entry(cell).or_default();
            let closest = holders
                .iter()
                .copied()
                .filter(|h| *h != requester)
                .min_by_key(|h| (dist(*h), h.0));
            if let Some(h) = closest {
                if !holders.contains(&requester) {
                    holders.push(requester);
                }
                if h != self.me {
                    send(out, h, Msg::Frwd { cell, requester });
                    return;
                }
                // The directory lists the home only while it holds the
                // cell; should that ever fail, unlist the home and load.
                if let Some(e) = self.cache.get(&cell) {
                    let c = Arc::clone(&e.cell);
                    self.send_data(requester, c, true, out);
                    return;
                }
                self.stats.anomalies += 1;
                holders.retain(|x| *x != self.me);
                return self.home_request(cell, requester, tracked, out);
            }
        }
        // No tracked copy elsewhere: serve the copy held here, or load it.
        if let Some(e) = self.cache.get(&cell) {
            let c = Arc::clone(&e.cell);
            if tracked {
                let d = self.directory.entry(cell).or_default();
                if !d.contains(&requester) {
                    d.push(requester);
                }
            }
            self.send_data(requester, c, tracked, out);
            return;
        }
        let waiting = self.loading.entry(cell).or_default();
        let first = waiting.is_empty();
        // One entry per (requester, tracking): a repeated request (a peer
        // can send any number) does not grow the list.
        if !waiting.contains(&(requester, tracked)) {
            waiting.push((requester, tracked));
        }
        if first {
            out.push(Action::LoadHome { cell });
        }
    }

    fn send_data(
        &mut self,
        to: NodeId,
        cell: Arc<PreparedCell>,
        tracked: bool,
        out: &mut Vec<Action>,
    ) {
        if to == self.me {
            self.receive(cell, tracked, out);
            return;
        }
        self.stats.sent += 1;
        send(out, to, Msg::Data { cell, tracked });
    }

    fn receive(&mut self, cell: Arc<PreparedCell>, tracked: bool, out: &mut Vec<Action>) {
        let id = cell.id;
        self.requested.remove(&id);
        if let Some(e) = self.cache.get_mut(&id) {
            e.tracked |= tracked;
        } else {
            self.insert(cell, tracked);
        }
        self.stats.received += 1;
        self.arrived.push(id);
        if let Some(waiting) = self.deferred.remove(&id)
            && let Some(e) = self.cache.get(&id)
        {
            let c = Arc::clone(&e.cell);
            for requester in waiting {
                self.send_data(requester, Arc::clone(&c), true, out);
            }
        }
        self.make_room(out);
    }

    /// Requesters of forwards waiting for a cell to arrive here (for
    /// invariant checks: their copies are on their way).
    pub fn deferred_forwards(&self) -> Vec<(CellId, NodeId)> {
        self.deferred
            .iter()
            .flat_map(|(c, rs)| rs.iter().map(move |r| (*c, *r)))
            .collect()
    }

    fn insert(&mut self, cell: Arc<PreparedCell>, tracked: bool) {
        self.tick += 1;
        let id = cell.id;
        self.lru.insert(self.tick, id);
        let pins = self.pins_pending.remove(&id).unwrap_or(0);
        self.cache.insert(
            id,
            Entry {
                cell,
                tracked,
                pins,
                state: State::Normal,
                last: self.tick,
            },
        );
        self.bytes += self.cell_bytes;
        self.stats.peak_bytes = self.stats.peak_bytes.max(self.bytes);
    }

    fn remove(&mut self, cell: CellId) {
        if let Some(e) = self.cache.remove(&cell) {
            self.lru.remove(&e.last);
            self.bytes -= self.cell_bytes;
        }
    }

    /// Brings the cache back under its budget.
    pub fn make_room(&mut self, out: &mut Vec<Action>) {
        // Untracked, unpinned copies go first, least recently used first.
        // The newest cell always stays: it has just arrived for rays that
        // have not run yet (their algorithm pins it when it hears of it), so
        // even a budget below one cell makes progress.
        let newest = self.lru.values().next_back().copied();
        if self.bytes > self.budget {
            let victims: Vec<CellId> = self
                .lru
                .values()
                .copied()
                .filter(|id| {
                    Some(*id) != newest
                        && self
                            .cache
                            .get(id)
                            .is_some_and(|e| !e.tracked && e.pins == 0)
                })
                .collect();
            for id in victims {
                if self.bytes <= self.budget {
                    break;
                }
                self.remove(id);
                self.stats.evicted += 1;
            }
        }
        if self.policy != Policy::Directory {
            return;
        }
        let low = self.budget / 5 * 4;
        let high = self.budget / 20 * 19;
        let pending_bytes = self
            .cache
            .values()
            .filter(|e| e.state != State::Normal)
            .count() as u64
            * self.cell_bytes;
        let mut projected = self.bytes - pending_bytes;
        if projected <= low {
            return;
        }
        let candidates: Vec<CellId> = self
            .lru
            .values()
            .copied()
            .filter(|id| {
                Some(*id) != newest
                    && self
                        .cache
                        .get(id)
                        .is_some_and(|e| e.tracked && e.pins == 0 && e.state == State::Normal)
            })
            .collect();
        for id in candidates {
            if projected <= low {
                break;
            }
            let home = self.homes.home(id);
            if home == self.me {
                // The home's own copy: drop it if others hold one, else put
                // it back at rest in the store (it can always be reloaded).
                let holders = self.directory.entry(id).or_default();
                holders.retain(|h| *h != self.me);
                self.remove(id);
                self.stats.evicted += 1;
            } else if let Some(e) = self.cache.get_mut(&id)
                && self.bytes >= high
            {
                e.state = State::ReturnPending;
                let cell = Arc::clone(&e.cell);
                self.stats.sent += 1;
                send(out, home, Msg::Return { cell });
            } else if let Some(e) = self.cache.get_mut(&id) {
                e.state = State::InvPending;
                send(out, home, Msg::InvRqst { cell: id });
            }
            projected -= self.cell_bytes;
        }
    }
}

fn send(out: &mut Vec<Action>, to: NodeId, msg: Msg) {
    out.push(Action::Send { to, msg });
}
