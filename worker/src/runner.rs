//! The node driver: one thread per job epoch that owns the
//! `schedule::Node` state machine, feeds it messages and loaded cells, and
//! carries out its actions. Rendering and cell preparation run on rayon,
//! never on the async runtime.
//!
//! It works on domain types only (no wire types): the adapter (`grpc`)
//! converts what it emits.
//!
//! Invariants:
//! - the node sees events in the order they reached the driver, and
//!   control messages from one peer arrive in the order sent (transport
//!   FIFO), so the protocol's guarantees hold as in the simulator;
//! - after its last tile the node keeps serving cells until the epoch is
//!   stopped: other nodes may still need its home cells;
//! - the driver never dies quietly: a home cell that cannot be loaded, or a
//!   panic of the node thread, ends the epoch here and sends an
//!   [`EpochFailed`] with the cause chain to `Outputs::failures`, which the
//!   worker reports to the coordinator (so the job never hangs on it).

use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use paravol_common::cell::CellId;
use paravol_common::render::kernel::Traversal;
use paravol_common::schedule::{
    ActionHandler, Event, JobPlan, Msg, Node, NodeId, NodeStats, Poll, dispatch, spawn_home_load,
};
use paravol_common::source::CellSource;
use paravol_daemon::counters::WorkerCounters;

use crate::epoch::{EpochId, Inbound, PeerFlow, Traffic};

/// A finished tile, with its job frame number.
#[derive(Debug, Clone)]
pub struct TileOut {
    /// The epoch it belongs to.
    pub epoch: EpochId,
    /// Job frame number.
    pub frame: u32,
    /// Tile number.
    pub tile: u32,
    /// Stripes (CellFlow) or square tiles.
    pub stripes: bool,
    /// Pixels.
    pub pixels: Vec<[f32; 4]>,
}

/// Live counters of the epoch (read by heartbeats).
#[derive(Debug, Default, Clone)]
pub struct Live {
    /// The node's counters.
    pub stats: NodeStats,
    /// Time blocked waiting for cells.
    pub blocked: Duration,
    /// Time computing.
    pub busy: Duration,
    /// Tiles emitted.
    pub tiles: u64,
    /// All tiles emitted.
    pub finished: bool,
    /// A fatal error (a cell could not be loaded).
    pub error: Option<String>,
}

/// Why this worker cannot start or continue an epoch: the cause chain,
/// outermost first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpochFailed {
    /// The epoch.
    pub epoch: EpochId,
    /// Why, outermost first.
    pub causes: Vec<String>,
}

/// The cause chain of an error: its message, then each source's.
pub fn causes_of(e: &(dyn std::error::Error + 'static)) -> Vec<String> {
    let mut out = vec![e.to_string()];
    let mut next = e.source();
    while let Some(s) = next {
        out.push(s.to_string());
        next = s.source();
    }
    out
}

/// Where the driver's actions go.
#[derive(Debug, Clone)]
pub struct Outputs {
    /// Why the epoch failed, when it does (a load error, a panic).
    pub failures: tokio::sync::mpsc::UnboundedSender<EpochFailed>,
    /// Messages to peers.
    pub sends: tokio::sync::mpsc::UnboundedSender<(NodeId, Msg)>,
    /// Finished tiles.
    pub tiles: tokio::sync::mpsc::UnboundedSender<TileOut>,
    /// Woken when the counters should be reported now (the node rendered
    /// its last tile, or the epoch stopped): counters travel only by
    /// heartbeat, and this brings the next one forward.
    pub report: Arc<tokio::sync::Notify>,
}

/// A running epoch.
#[derive(Debug)]
pub struct Runner {
    /// The epoch.
    pub epoch: EpochId,
    /// Send events to the driver.
    pub inbound: mpsc::Sender<Inbound>,
    /// Live counters.
    pub live: Arc<Mutex<Live>>,
    /// The epoch's byte counters.
    pub traffic: Arc<Traffic>,
    join: Option<std::thread::JoinHandle<()>>,
}

impl Runner {
    /// Starts the driver of node `me` for `plan`, whose frame `i` is job
    /// frame `frame_numbers[i]`.
    pub fn start(
        epoch: EpochId,
        plan: Arc<JobPlan>,
        frame_numbers: Vec<u32>,
        me: NodeId,
        source: Arc<dyn CellSource>,
        outputs: Outputs,
    ) -> Runner {
        let (tx, rx) = mpsc::channel();
        let live = Arc::new(Mutex::new(Live::default()));
        let traffic = Arc::new(Traffic::default());
        let thread_live = Arc::clone(&live);
        let loader = tx.clone();
        let join = std::thread::Builder::new()
            .name(format!("node-{}-{}", epoch.job, epoch.epoch))
            .spawn(move || {
                let failures = outputs.failures.clone();
                let report = Arc::clone(&outputs.report);
                let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    drive(
                        epoch,
                        plan,
                        frame_numbers,
                        me,
                        source,
                        outputs,
                        rx,
                        loader,
                        Arc::clone(&thread_live),
                    )
                }));
                let causes = match run {
                    Ok(Ok(())) => return,
                    Ok(Err(causes)) => causes,
                    Err(panic) => {
                        let what = panic
                            .downcast_ref::<&str>()
                            .map(|s| (*s).to_string())
                            .or_else(|| panic.downcast_ref::<String>().cloned())
                            .unwrap_or_else(|| "a panic without a message".into());
                        vec!["the node thread panicked".to_string(), what]
                    }
                };
                tracing::error!(job = epoch.job, epoch = epoch.epoch, causes = ?causes, "the epoch failed on this worker");
                lock(&thread_live).error = Some(causes.join(": "));
                let _ = failures.send(EpochFailed { epoch, causes });
                report.notify_one();
            })
            .expect("invariant: the OS can start a thread");
        Runner {
            epoch,
            inbound: tx,
            live,
            traffic,
            join: Some(join),
        }
    }

    /// The epoch's counters so far.
    pub fn counters(&self) -> WorkerCounters {
        counters(self.epoch, &lock(&self.live), &self.traffic)
    }

    /// Stops the epoch, waits for its thread and returns its final counters.
    pub fn stop(mut self) -> WorkerCounters {
        let _ = self.inbound.send(Inbound::Stop);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
        self.counters()
    }
}

impl Drop for Runner {
    fn drop(&mut self) {
        let _ = self.inbound.send(Inbound::Stop);
    }
}

fn lock(live: &Mutex<Live>) -> std::sync::MutexGuard<'_, Live> {
    live.lock().unwrap_or_else(|e| e.into_inner())
}

#[allow(clippy::too_many_arguments)]
fn drive(
    epoch: EpochId,
    plan: Arc<JobPlan>,
    frame_numbers: Vec<u32>,
    me: NodeId,
    source: Arc<dyn CellSource>,
    outputs: Outputs,
    rx: mpsc::Receiver<Inbound>,
    loader: mpsc::Sender<Inbound>,
    live: Arc<Mutex<Live>>,
) -> Result<(), Vec<String>> {
    let span = tracing::info_span!("node", job = epoch.job, epoch = epoch.epoch, worker = me.0);
    let _enter = span.enter();
    let traversal = Arc::new(Traversal::new(plan.grid, plan.empty.as_ref().clone()));
    let mut node = Node::new(me, Arc::clone(&plan), traversal);
    node.set_lanes(rayon::current_num_threads() as u32);
    let mut out = Vec::new();
    let mut done = false;
    let mut last_report = Instant::now();
    tracing::info!(
        frames = frame_numbers.len(),
        nodes = plan.nodes.len(),
        "epoch starts"
    );
    loop {
        let started = Instant::now();
        let poll = if done {
            Poll::Done
        } else {
            node.poll(&mut out)
        };
        let mut handler = Handler {
            epoch,
            frame_numbers: &frame_numbers,
            outputs: &outputs,
            loader: &loader,
            source: &source,
            plan: &plan,
            tiles: 0,
        };
        let Ok(()) = dispatch(out.drain(..), &mut handler);
        let tiles = handler.tiles;
        let worked = matches!(poll, Poll::Worked(_));
        if worked || tiles > 0 {
            let mut l = lock(&live);
            l.busy += started.elapsed();
            l.tiles += tiles;
        }
        if poll == Poll::Done && !done {
            done = true;
            let mut l = lock(&live);
            l.finished = true;
            l.stats = node.stats();
            tracing::info!(
                tiles = l.tiles,
                "all tiles rendered; serving cells until the epoch ends"
            );
            drop(l);
            outputs.report.notify_one();
        }
        if last_report.elapsed() > Duration::from_millis(200) {
            lock(&live).stats = node.stats();
            last_report = Instant::now();
        }
        // Take in what has arrived; wait only when there is nothing to do.
        let mut delivered = false;
        let mut next = match rx.try_recv() {
            Ok(ev) => Some(ev),
            Err(mpsc::TryRecvError::Empty) if worked => None,
            Err(mpsc::TryRecvError::Empty) => {
                let waited = Instant::now();
                let ev = rx.recv_timeout(Duration::from_millis(100)).ok();
                if !done {
                    lock(&live).blocked += waited.elapsed();
                }
                ev
            }
            Err(mpsc::TryRecvError::Disconnected) => return Ok(()),
        };
        while let Some(ev) = next.take() {
            delivered = true;
            match ev {
                Inbound::Stop => {
                    lock(&live).stats = node.stats();
                    outputs.report.notify_one();
                    tracing::info!("epoch stopped");
                    return Ok(());
                }
                Inbound::Peer { from, msg } => node.handle(Event::Message { from, msg }, &mut out),
                Inbound::Loaded(Ok(cell)) => node.handle(Event::HomeLoaded { cell }, &mut out),
                Inbound::Loaded(Err(e)) => {
                    tracing::error!(error = %e, "a home cell could not be loaded");
                    let mut causes = vec!["a home cell could not be loaded".to_string()];
                    causes.extend(causes_of(&e));
                    return Err(causes);
                }
            }
            next = rx.try_recv().ok();
        }
        let _ = delivered;
    }
}

/// The runner's way of carrying out the node's actions (the driver shared
/// with the simulator and the out-of-core renderer): messages to the send
/// loop, home loads on rayon back into the inbound queue, tiles (renumbered
/// to job frames) to the uplink. Nothing here fails: a closed channel means
/// the epoch is ending, and the stop arrives as an event.
struct Handler<'a> {
    epoch: EpochId,
    frame_numbers: &'a [u32],
    outputs: &'a Outputs,
    loader: &'a mpsc::Sender<Inbound>,
    source: &'a Arc<dyn CellSource>,
    plan: &'a JobPlan,
    /// Tiles emitted by this batch of actions.
    tiles: u64,
}

impl ActionHandler for Handler<'_> {
    type Error = std::convert::Infallible;

    fn send(&mut self, to: NodeId, msg: Msg) -> Result<(), Self::Error> {
        let _ = self.outputs.sends.send((to, msg));
        Ok(())
    }

    fn load_home(&mut self, cell: CellId) -> Result<(), Self::Error> {
        let tx = self.loader.clone();
        spawn_home_load(self.source, &self.plan.lut, cell, move |loaded| {
            let _ = tx.send(Inbound::Loaded(loaded));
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
        self.tiles += 1;
        let _ = self.outputs.tiles.send(TileOut {
            epoch: self.epoch,
            frame: self.frame_numbers[frame as usize],
            tile,
            stripes,
            pixels,
        });
        Ok(())
    }
}

/// One figure of every peer's flow, for the heartbeat's per-peer maps
/// (peers with nothing to report are left out).
fn per_peer(
    flows: &std::collections::HashMap<u32, PeerFlow>,
    figure: impl Fn(&PeerFlow) -> u64,
) -> std::collections::BTreeMap<u32, u64> {
    flows
        .iter()
        .map(|(id, f)| (*id, figure(f)))
        .filter(|(_, n)| *n > 0)
        .collect()
}

/// The counters of an epoch as the coordinator sees them.
pub fn counters(epoch: EpochId, live: &Live, traffic: &Traffic) -> WorkerCounters {
    use std::sync::atomic::Ordering;
    let s = &live.stats;
    let flows = traffic.flows();
    WorkerCounters {
        job: epoch.job,
        epoch: epoch.epoch,
        cells_requested: s.cells.requested_remote,
        cells_received: s.cells.received,
        cells_sent: s.cells.sent,
        cells_evicted: s.cells.evicted,
        cells_loaded: s.cells.loaded,
        bytes_sent: traffic.sent.load(Ordering::Relaxed),
        bytes_received: traffic.received.load(Ordering::Relaxed),
        bytes_to: per_peer(&flows, |f| f.bytes_sent),
        cells_to: per_peer(&flows, |f| f.cells_sent),
        bytes_from: per_peer(&flows, |f| f.bytes_received),
        cells_from: per_peer(&flows, |f| f.cells_received),
        blocked_ms: live.blocked.as_millis() as u64,
        busy_ms: live.busy.as_millis() as u64,
        postponed_rays: s.postponed_rays,
        samples: s.work.march.samples,
        cache_misses: s.cells.requested,
        cache_hits: s.work.march.segments.saturating_sub(s.cells.requested),
        cells_refused: s.cells.refused,
        // Lifetime counts: stamped by the worker (`PeerRefusals::stamp`).
        gate_refused_lifetime: 0,
        router_refused_lifetime: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug)]
    struct Outer(std::io::Error);

    impl std::fmt::Display for Outer {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("opening the dataset")
        }
    }

    impl std::error::Error for Outer {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.0)
        }
    }

    /// Every frame's pixels, row by row.
    type Frames = Vec<Vec<[f32; 4]>>;

    /// `algorithm` on the simple scene, 24³ voxels in 8³ cells (27 cells),
    /// 40×32 pixels in 8×8 tiles (20, so the plan deals them halved:
    /// `tiles_per_node`), four frames of an orbit, planned for `nodes`
    /// nodes.
    fn plan(algorithm: &str, nodes: u32) -> (Arc<JobPlan>, Arc<dyn CellSource>) {
        let spec = paravol_common::job::JobSpec::from_toml(&format!(
            r#"
[dataset]
scene = "simple"
size = 24
[image]
width = 40
height = 32
[path]
kind = "orbit"
axis = "y"
start_deg = 10.0
step_deg = 30.0
frames = 4
distance = 2.5
[execution]
algorithm = "{algorithm}"
tile_size = 8
cell_size = 8
frames_per_phase = 2
"#
        ))
        .unwrap();
        let job = spec.resolve(&paravol_common::job::ScenesOnly).unwrap();
        let source = job.open_source().unwrap();
        let ids: Vec<NodeId> = (0..nodes).map(NodeId).collect();
        let plan = JobPlan::for_job(&job, source.as_ref(), &ids).unwrap();
        (Arc::new(plan), source)
    }

    /// Runs the job on one runner per node, all in this process (their
    /// node threads share rayon's global pool), their messages relayed in
    /// memory, and returns the frames the tiles make. Fails, rather than
    /// hangs, when a node stops making progress: every runner must finish
    /// within a minute and stop within ten seconds.
    fn run_in_process(algorithm: &str, nodes: u32) -> Frames {
        let (plan, source) = plan(algorithm, nodes);
        let (tiles_tx, mut tiles_rx) = tokio::sync::mpsc::unbounded_channel();
        let (failures_tx, mut failures_rx) = tokio::sync::mpsc::unbounded_channel();
        let mut runners = Vec::new();
        let mut sends = Vec::new();
        for n in 0..nodes {
            let (sends_tx, sends_rx) = tokio::sync::mpsc::unbounded_channel();
            let epoch = EpochId { job: 7, epoch: 1 };
            let frames = (0..plan.cameras.len() as u32).collect();
            runners.push(Runner::start(
                epoch,
                Arc::clone(&plan),
                frames,
                NodeId(n),
                Arc::clone(&source),
                Outputs {
                    failures: failures_tx.clone(),
                    sends: sends_tx,
                    tiles: tiles_tx.clone(),
                    report: Arc::new(tokio::sync::Notify::new()),
                },
            ));
            sends.push(sends_rx);
        }
        let inbounds: Vec<_> = runners.iter().map(|r| r.inbound.clone()).collect();
        for (n, mut rx) in sends.into_iter().enumerate() {
            let inbounds = inbounds.clone();
            std::thread::spawn(move || {
                while let Some((to, msg)) = rx.blocking_recv() {
                    let _ = inbounds[to.0 as usize].send(Inbound::Peer {
                        from: NodeId(n as u32),
                        msg,
                    });
                }
            });
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        while !runners.iter().all(|r| lock(&r.live).finished) {
            if let Ok(f) = failures_rx.try_recv() {
                panic!("{algorithm}: an epoch failed: {f:?}");
            }
            assert!(
                Instant::now() < deadline,
                "{algorithm} on {nodes} nodes: not finished after a minute"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        for r in runners {
            let stopping = Instant::now();
            let _ = r.stop();
            assert!(
                stopping.elapsed() < Duration::from_secs(10),
                "{algorithm}: a finished epoch took {:?} to stop",
                stopping.elapsed()
            );
        }
        assert!(failures_rx.try_recv().is_err());
        let (w, h) = (plan.width as usize, plan.height as usize);
        let mut frames = vec![vec![[f32::NAN; 4]; w * h]; plan.cameras.len()];
        let mut seen = std::collections::HashSet::new();
        while let Ok(t) = tiles_rx.try_recv() {
            assert!(
                seen.insert((t.frame, t.tile, t.stripes)),
                "{algorithm}: tile {} of frame {} came twice",
                t.tile,
                t.frame
            );
            let layout = if t.stripes {
                &plan.stripes
            } else {
                &plan.tiles
            };
            let r = layout.tiles[t.tile as usize];
            assert_eq!(t.pixels.len(), (r.w * r.h) as usize);
            for (row, line) in t.pixels.chunks_exact(r.w as usize).enumerate() {
                let at = (r.y as usize + row) * w + r.x as usize;
                frames[t.frame as usize][at..at + line.len()].copy_from_slice(line);
            }
        }
        for (f, frame) in frames.iter().enumerate() {
            assert!(
                frame.iter().flatten().all(|c| !c.is_nan()),
                "{algorithm}: frame {f} has pixels no tile covered"
            );
        }
        frames
    }

    /// Several nodes of one job run side by side in one process, their
    /// node threads sharing rayon's global pool: every node keeps answering
    /// its peers while the others march, every epoch finishes and stops, and
    /// the frames are those of one node alone, bit for bit. (A design that
    /// ran each drive loop as a job of the shared pool failed this: a
    /// waiting pool thread took up a second node's loop and froze the first
    /// under it.)
    #[test]
    fn nodes_in_one_process_finish_stop_and_match_one_node() {
        for algorithm in ["activeray", "cellflow", "rayfront"] {
            let one = run_in_process(algorithm, 1);
            for nodes in [2, 3] {
                let many = run_in_process(algorithm, nodes);
                let same = one
                    .iter()
                    .flatten()
                    .zip(many.iter().flatten())
                    .all(|(a, b)| a.map(f32::to_bits) == b.map(f32::to_bits));
                assert!(
                    same,
                    "{algorithm}: {nodes} nodes gave other pixels than one node"
                );
            }
        }
    }

    #[test]
    fn the_cause_chain_lists_every_source_outermost_first() {
        let e = Outer(std::io::Error::other(
            "capsid512.pvs not found under /srv/volumes",
        ));
        assert_eq!(
            causes_of(&e),
            vec![
                "opening the dataset".to_string(),
                "capsid512.pvs not found under /srv/volumes".to_string()
            ]
        );
    }
}
