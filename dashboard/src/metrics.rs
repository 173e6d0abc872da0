//! Prometheus metrics (crate `prometheus-client`), served at `/metrics`.
//!
//! The coordinator and the workers each own one [`Metrics`] and call its
//! methods where things happen; `/metrics` encodes the registry in the
//! OpenMetrics text format, which Prometheus scrapes natively.
//! Invariants: every name is `paravol_<what>[_<unit>]` and every counter ends
//! in `_total` (the crate appends the unit and `_total` itself, so the names
//! below are registered without them); label values come from a closed set
//! (worker names, [`Failure`], [`Refusal`]) so cardinality stays bounded;
//! counters only rise — [`Metrics::worker_report`] turns a worker's
//! cumulative, per-epoch figures into increments, counting anew when the
//! (job, epoch) changes and treating a figure that went down as restarted.

use std::collections::HashMap;
use std::sync::Mutex;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::{Registry, Unit};

/// The `Content-Type` of [`Metrics::encode`]'s output.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// What failed, for `paravol_failures_total{kind}`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Failure {
    /// A job ended failed.
    Job,
    /// A frame could not be written.
    Frame,
    /// A worker's lease lapsed.
    WorkerLost,
    /// A worker was dropped from an epoch (it reported that it cannot run
    /// it, or the progress watchdog found it idle).
    Epoch,
}

impl Failure {
    fn label(self) -> &'static str {
        match self {
            Failure::Job => "job",
            Failure::Frame => "frame",
            Failure::WorkerLost => "worker_lost",
            Failure::Epoch => "epoch",
        }
    }
}

/// Why a message was refused, for `paravol_messages_refused_total{reason}`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Refusal {
    /// Missing or wrong token.
    Unauthorized,
    /// From a stale incarnation or epoch.
    Stale,
    /// Fails a check (bad ids, bad sizes, bad encoding).
    Invalid,
    /// Over a size cap.
    Oversized,
    /// A tile of a region dealt to another worker.
    NotDealt,
    /// A tile of a job that is not running (cancelled, failed, unknown).
    NotRunning,
    /// Over a rate limit (`JoinCluster` from one address, or in all).
    RateLimited,
}

impl Refusal {
    fn label(self) -> &'static str {
        match self {
            Refusal::Unauthorized => "unauthorized",
            Refusal::Stale => "stale",
            Refusal::Invalid => "invalid",
            Refusal::Oversized => "oversized",
            Refusal::NotDealt => "not_dealt",
            Refusal::NotRunning => "not_running",
            Refusal::RateLimited => "rate_limited",
        }
    }
}

/// A worker's cumulative figures for its current job epoch, as it reports
/// them in each heartbeat.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct WorkerTotals {
    /// The job the figures belong to.
    pub job: u64,
    /// Its epoch: the worker's figures restart from zero in each.
    pub epoch: u64,
    /// Cell-cache hits.
    pub cache_hits: u64,
    /// Cell-cache misses.
    pub cache_misses: u64,
    /// Cells evicted.
    pub cache_evictions: u64,
    /// Time spent waiting for cells, ms.
    pub blocked_ms: u64,
    /// Bytes sent to each peer, by the peer's label (its name).
    pub bytes_to: Vec<(String, u64)>,
    /// Cells sent to each peer.
    pub cells_to: Vec<(String, u64)>,
    /// Bytes received from each peer.
    pub bytes_from: Vec<(String, u64)>,
    /// Cells received from each peer.
    pub cells_from: Vec<(String, u64)>,
}

/// A worker's refused peer messages, as its heartbeat reports them, for
/// `paravol_messages_refused_total{reason, worker}`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RefusalTotals {
    /// The job of the report.
    pub job: u64,
    /// Its epoch (`protocol` restarts from zero in each).
    pub epoch: u64,
    /// Protocol errors of the cell layer in this epoch
    /// (`reason="peer_protocol"`).
    pub protocol: u64,
    /// Cell-service calls refused at the gate since the worker started
    /// (`reason="peer_gate"`).
    pub gate: u64,
    /// Peer messages the router refused since the worker started
    /// (`reason="peer_router"`).
    pub router: u64,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct PeerLabels {
    from: String,
    to: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct WorkerLabels {
    worker: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct KindLabels {
    kind: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ReasonLabels {
    reason: String,
}

type SecondsCounter = Counter<f64, AtomicU64>;

/// The registry and its metrics. Cheap to call from any thread.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    frames_done: Counter,
    tiles_done: Counter,
    peer_cells_sent: Family<PeerLabels, Counter>,
    peer_cells_received: Family<PeerLabels, Counter>,
    peer_sent_bytes: Family<PeerLabels, Counter>,
    peer_received_bytes: Family<PeerLabels, Counter>,
    cache_hits: Family<WorkerLabels, Counter>,
    cache_misses: Family<WorkerLabels, Counter>,
    cache_evictions: Family<WorkerLabels, Counter>,
    blocked_seconds: Family<WorkerLabels, SecondsCounter>,
    frame_latency: Histogram,
    lease_renewals: Counter,
    epochs: Counter,
    failures: Family<KindLabels, Counter>,
    /// Labels `reason`, and `worker` for what a worker refused (a label
    /// set of its own per source, hence pairs rather than a struct).
    messages_refused: Family<Vec<(&'static str, String)>, Counter>,
    tiles_refused: Family<ReasonLabels, Counter>,
    /// Per worker, its latest report in each of its most recent
    /// [`EPOCHS_REMEMBERED`] (job, epoch)s, newest last.
    last_reports: Mutex<HashMap<String, Vec<WorkerTotals>>>,
    /// Per worker, its refusal reports like `last_reports`.
    last_refusals: Mutex<HashMap<String, Vec<RefusalTotals>>>,
}

impl Default for Metrics {
    fn default() -> Metrics {
        Metrics::new()
    }
}

impl Metrics {
    /// A registry with every paravol metric at zero.
    pub fn new() -> Metrics {
        let mut registry = Registry::with_prefix("paravol");
        let frames_done = Counter::default();
        let tiles_done = Counter::default();
        let peer_cells_sent = Family::default();
        let peer_cells_received = Family::default();
        let peer_sent_bytes = Family::default();
        let peer_received_bytes = Family::default();
        let cache_hits = Family::default();
        let cache_misses = Family::default();
        let cache_evictions = Family::default();
        let blocked_seconds = Family::default();
        // 10 ms to about 80 s, doubling.
        let frame_latency = Histogram::new(exponential_buckets(0.01, 2.0, 14));
        let lease_renewals = Counter::default();
        let epochs = Counter::default();
        let failures: Family<KindLabels, Counter> = Family::default();
        // Every kind shows from the first scrape, at 0: an alert on a
        // rise needs the series before the first failure.
        for kind in [
            Failure::Job,
            Failure::Frame,
            Failure::WorkerLost,
            Failure::Epoch,
        ] {
            drop(failures.get_or_create(&KindLabels {
                kind: kind.label().into(),
            }));
        }
        let messages_refused = Family::default();
        let tiles_refused = Family::default();
        let r = &mut registry;
        r.register(
            "frames_done",
            "Frames assembled and written",
            frames_done.clone(),
        );
        r.register("tiles_done", "Tiles rendered", tiles_done.clone());
        r.register(
            "peer_cells_sent",
            "Cells sent, by sender and receiver",
            peer_cells_sent.clone(),
        );
        r.register(
            "peer_cells_received",
            "Cells received, by sender and receiver",
            peer_cells_received.clone(),
        );
        r.register_with_unit(
            "peer_sent",
            "Cell bytes sent, by sender and receiver",
            Unit::Bytes,
            peer_sent_bytes.clone(),
        );
        r.register_with_unit(
            "peer_received",
            "Cell bytes received, by sender and receiver",
            Unit::Bytes,
            peer_received_bytes.clone(),
        );
        r.register(
            "cache_hits",
            "Cell-cache hits, by worker",
            cache_hits.clone(),
        );
        r.register(
            "cache_misses",
            "Cell-cache misses, by worker",
            cache_misses.clone(),
        );
        r.register(
            "cache_evictions",
            "Cells evicted from the cache, by worker",
            cache_evictions.clone(),
        );
        r.register_with_unit(
            "blocked",
            "Time rays waited for cells, by worker",
            Unit::Seconds,
            blocked_seconds.clone(),
        );
        r.register_with_unit(
            "frame_latency",
            "Time to produce each frame: from the previous frame of its epoch (or the epoch's start) to its PNG being recorded",
            Unit::Seconds,
            frame_latency.clone(),
        );
        r.register(
            "lease_renewals",
            "Worker lease renewals",
            lease_renewals.clone(),
        );
        r.register(
            "epochs",
            "Job epochs started (tiles dealt anew)",
            epochs.clone(),
        );
        r.register("failures", "Failures, by kind", failures.clone());
        r.register(
            "messages_refused",
            "Refused or invalid messages, by reason",
            messages_refused.clone(),
        );
        r.register(
            "tiles_refused",
            "Tiles refused by the coordinator, by reason",
            tiles_refused.clone(),
        );
        Metrics {
            registry,
            tiles_refused,
            frames_done,
            tiles_done,
            peer_cells_sent,
            peer_cells_received,
            peer_sent_bytes,
            peer_received_bytes,
            cache_hits,
            cache_misses,
            cache_evictions,
            blocked_seconds,
            frame_latency,
            lease_renewals,
            epochs,
            failures,
            messages_refused,
            last_reports: Mutex::new(HashMap::new()),
            last_refusals: Mutex::new(HashMap::new()),
        }
    }

    /// A frame was written, `latency` after the one before it (or after
    /// its epoch started).
    pub fn frame_done(&self, latency: Duration) {
        self.frames_done.inc();
        self.frame_latency.observe(latency.as_secs_f64());
    }

    /// A tile was rendered (or arrived at the coordinator).
    pub fn tile_done(&self) {
        self.tiles_done.inc();
    }

    /// `from` sent `n` cells to `to`.
    pub fn peer_cells_sent(&self, from: &str, to: &str, n: u64) {
        self.peer_cells_sent
            .get_or_create(&peer(from, to))
            .inc_by(n);
    }

    /// `to` received `n` cells from `from`.
    pub fn peer_cells_received(&self, from: &str, to: &str, n: u64) {
        self.peer_cells_received
            .get_or_create(&peer(from, to))
            .inc_by(n);
    }

    /// `from` sent `n` bytes of cells to `to`.
    pub fn peer_bytes_sent(&self, from: &str, to: &str, n: u64) {
        self.peer_sent_bytes
            .get_or_create(&peer(from, to))
            .inc_by(n);
    }

    /// `to` received `n` bytes of cells from `from`.
    pub fn peer_bytes_received(&self, from: &str, to: &str, n: u64) {
        self.peer_received_bytes
            .get_or_create(&peer(from, to))
            .inc_by(n);
    }

    /// Cache activity of `worker` since the last call.
    pub fn cache(&self, worker: &str, hits: u64, misses: u64, evictions: u64) {
        let w = worker_labels(worker);
        self.cache_hits.get_or_create(&w).inc_by(hits);
        self.cache_misses.get_or_create(&w).inc_by(misses);
        self.cache_evictions.get_or_create(&w).inc_by(evictions);
    }

    /// `worker`'s rays waited `blocked` for cells since the last call.
    pub fn blocked(&self, worker: &str, blocked: Duration) {
        self.blocked_seconds
            .get_or_create(&worker_labels(worker))
            .inc_by(blocked.as_secs_f64());
    }

    /// A worker renewed its lease.
    pub fn lease_renewal(&self) {
        self.lease_renewals.inc();
    }

    /// A job epoch started.
    pub fn epoch_started(&self) {
        self.epochs.inc();
    }

    /// Something failed.
    pub fn failure(&self, kind: Failure) {
        self.failures
            .get_or_create(&KindLabels {
                kind: kind.label().into(),
            })
            .inc();
    }

    /// A tile was refused.
    pub fn tile_refused(&self, reason: Refusal) {
        self.tiles_refused
            .get_or_create(&ReasonLabels {
                reason: reason.label().into(),
            })
            .inc();
    }

    /// A message was refused.
    pub fn message_refused(&self, reason: Refusal) {
        self.messages_refused
            .get_or_create(&vec![("reason", reason.label().to_string())])
            .inc();
    }

    /// A worker's heartbeat reported `totals`: adds what rose since its
    /// previous report to `paravol_messages_refused_total{reason, worker}`.
    /// The protocol count restarts with each (job, epoch); the gate and
    /// router counts with the worker process (a count that went down is a
    /// restarted worker: all of it is new).
    pub fn worker_refusals(&self, worker: &str, totals: &RefusalTotals) {
        let mut last = self.last_refusals.lock().unwrap_or_else(|e| e.into_inner());
        let reports = last.entry(worker.to_string()).or_default();
        // The lifetime counts: against the newest report of any epoch.
        let newest = reports.last().cloned().unwrap_or_default();
        let lifetime = |now: u64, then: u64| if now >= then { now - then } else { now };
        // The protocol count: against this (job, epoch)'s own latest
        // report, as in `worker_report`.
        let key = (totals.job, totals.epoch);
        let protocol_before = match reports.iter().position(|b| (b.job, b.epoch) == key) {
            Some(i) => reports.remove(i).protocol,
            None => 0,
        };
        for (reason, n) in [
            (
                "peer_protocol",
                totals.protocol.saturating_sub(protocol_before),
            ),
            ("peer_gate", lifetime(totals.gate, newest.gate)),
            ("peer_router", lifetime(totals.router, newest.router)),
        ] {
            let labels = vec![
                ("reason", reason.to_string()),
                ("worker", worker.to_string()),
            ];
            // Created at zero too, so a scrape shows the series before the
            // first refusal.
            self.messages_refused.get_or_create(&labels).inc_by(n);
        }
        reports.push(RefusalTotals {
            protocol: totals.protocol.max(protocol_before),
            ..totals.clone()
        });
        if reports.len() > EPOCHS_REMEMBERED {
            reports.remove(0);
        }
    }

    /// A worker's heartbeat reported `totals` (cumulative for its epoch):
    /// adds what rose since its previous report to the cache, blocked and
    /// sent-bytes counters. The coordinator calls this; a worker exporting
    /// its own metrics calls the individual methods instead.
    pub fn worker_report(&self, worker: &str, totals: &WorkerTotals) {
        let mut last = self.last_reports.lock().unwrap_or_else(|e| e.into_inner());
        let epochs = last.entry(worker.to_string()).or_default();
        let key = (totals.job, totals.epoch);
        // The previous report of the same (job, epoch), wherever it sits:
        // a report of another epoch in between (the previous epoch's final
        // counters while this one starts, or the reverse as it stops) must
        // not make this epoch's totals count twice.
        let before = match epochs.iter().position(|b| (b.job, b.epoch) == key) {
            Some(i) => epochs.remove(i),
            None => WorkerTotals::default(),
        };
        epochs.push(latest(&before, totals));
        if epochs.len() > EPOCHS_REMEMBERED {
            epochs.remove(0);
        }
        drop(last);
        // Within an epoch the counters only grow, so a lower figure is an
        // older report arriving late: nothing new.
        let rise = |now: u64, then: u64| now.saturating_sub(then);

        self.cache(
            worker,
            rise(totals.cache_hits, before.cache_hits),
            rise(totals.cache_misses, before.cache_misses),
            rise(totals.cache_evictions, before.cache_evictions),
        );
        self.blocked(
            worker,
            Duration::from_millis(rise(totals.blocked_ms, before.blocked_ms)),
        );
        // Each per-peer figure: what rose since the previous report.
        let rises = |now: &[(String, u64)], then: &[(String, u64)]| {
            now.iter()
                .map(|(peer, n)| {
                    let was = then.iter().find(|(p, _)| p == peer).map_or(0, |(_, b)| *b);
                    (peer.clone(), rise(*n, was))
                })
                .collect::<Vec<_>>()
        };
        for (to, n) in rises(&totals.bytes_to, &before.bytes_to) {
            self.peer_bytes_sent(worker, &to, n);
        }
        for (to, n) in rises(&totals.cells_to, &before.cells_to) {
            self.peer_cells_sent(worker, &to, n);
        }
        for (from, n) in rises(&totals.bytes_from, &before.bytes_from) {
            self.peer_bytes_received(&from, worker, n);
        }
        for (from, n) in rises(&totals.cells_from, &before.cells_from) {
            self.peer_cells_received(&from, worker, n);
        }
    }

    /// The registry in the OpenMetrics text format (see [`CONTENT_TYPE`]).
    pub fn encode(&self) -> String {
        let mut out = String::new();
        // Writing to a String cannot fail, and every metric here encodes;
        // an error would be a bug in the crate, so log it and serve what
        // was written.
        if let Err(e) = prometheus_client::encoding::text::encode(&mut out, &self.registry) {
            tracing::error!(error = %e, "encoding metrics failed");
        }
        out
    }
}

/// Reports of a worker's (job, epoch)s remembered, so that reports of a
/// few epochs interleaving (one stopping as the next starts) each count
/// once; an epoch older than these that reports again counts anew.
const EPOCHS_REMEMBERED: usize = 4;

/// The later of two reports of one epoch, figure by figure (the counters
/// only grow, so the larger is the later; a late, older report changes
/// nothing).
fn latest(before: &WorkerTotals, now: &WorkerTotals) -> WorkerTotals {
    let peers = |a: &[(String, u64)], b: &[(String, u64)]| {
        let mut out: Vec<(String, u64)> = b.to_vec();
        for (peer, n) in a {
            match out.iter_mut().find(|(p, _)| p == peer) {
                Some((_, m)) => *m = (*m).max(*n),
                None => out.push((peer.clone(), *n)),
            }
        }
        out
    };
    WorkerTotals {
        job: now.job,
        epoch: now.epoch,
        cache_hits: before.cache_hits.max(now.cache_hits),
        cache_misses: before.cache_misses.max(now.cache_misses),
        cache_evictions: before.cache_evictions.max(now.cache_evictions),
        blocked_ms: before.blocked_ms.max(now.blocked_ms),
        bytes_to: peers(&before.bytes_to, &now.bytes_to),
        cells_to: peers(&before.cells_to, &now.cells_to),
        bytes_from: peers(&before.bytes_from, &now.bytes_from),
        cells_from: peers(&before.cells_from, &now.cells_from),
    }
}

fn peer(from: &str, to: &str) -> PeerLabels {
    PeerLabels {
        from: from.into(),
        to: to.into(),
    }
}

fn worker_labels(worker: &str) -> WorkerLabels {
    WorkerLabels {
        worker: worker.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refused_line(m: &Metrics, reason: &str, worker: &str) -> Option<u64> {
        let want =
            format!("paravol_messages_refused_total{{reason=\"{reason}\",worker=\"{worker}\"}} ");
        m.encode()
            .lines()
            .find_map(|l| l.strip_prefix(&want).map(|v| v.parse().unwrap()))
    }

    #[test]
    fn worker_refusals_rise_by_increments_per_epoch_and_per_process() {
        let m = Metrics::new();
        let t = |epoch, protocol, gate| RefusalTotals {
            job: 1,
            epoch,
            protocol,
            gate,
            router: 0,
        };
        m.worker_refusals("w1", &t(1, 2, 3));
        m.worker_refusals("w1", &t(1, 5, 3));
        assert_eq!(refused_line(&m, "peer_protocol", "w1"), Some(5));
        assert_eq!(refused_line(&m, "peer_gate", "w1"), Some(3));
        assert_eq!(refused_line(&m, "peer_router", "w1"), Some(0));
        // A new epoch: the protocol count starts again; the gate's goes on.
        m.worker_refusals("w1", &t(2, 1, 4));
        assert_eq!(refused_line(&m, "peer_protocol", "w1"), Some(6));
        assert_eq!(refused_line(&m, "peer_gate", "w1"), Some(4));
        // A restarted worker process: its gate count starts again.
        m.worker_refusals("w1", &t(2, 1, 2));
        assert_eq!(refused_line(&m, "peer_gate", "w1"), Some(6));
        // The coordinator's own refusals keep their one label.
        m.message_refused(Refusal::RateLimited);
        assert!(
            m.encode()
                .contains("paravol_messages_refused_total{reason=\"rate_limited\"} 1"),
            "{}",
            m.encode()
        );
    }

    /// Heartbeats of two epochs interleave as one stops and the next
    /// starts (and a report with no job can come between): each epoch's
    /// totals count once, and a late, older report adds nothing.
    #[test]
    fn interleaved_epoch_reports_count_each_epoch_once() {
        let m = Metrics::new();
        let report = |job, epoch, cells, hits| WorkerTotals {
            job,
            epoch,
            cache_hits: hits,
            cells_to: vec![("w2".into(), cells)],
            cells_from: vec![("w3".into(), cells * 2)],
            ..Default::default()
        };
        let line = |series: &str| {
            m.encode().lines().find_map(|l| {
                l.strip_prefix(&format!("{series} "))
                    .map(|v| v.parse::<u64>().unwrap())
            })
        };
        for (job, epoch, cells, hits) in [
            (1, 1, 10, 100),
            (0, 0, 0, 0), // between epochs: no runner, no job
            (1, 1, 30, 300),
            (1, 2, 5, 50),   // the next epoch starts
            (1, 1, 30, 300), // the previous epoch's final counters again
            (1, 1, 20, 200), // an older report, late
            (1, 2, 7, 70),
        ] {
            m.worker_report("w1", &report(job, epoch, cells, hits));
        }
        let sent = "paravol_peer_cells_sent_total{from=\"w1\",to=\"w2\"}";
        let received = "paravol_peer_cells_received_total{from=\"w3\",to=\"w1\"}";
        assert_eq!(line(sent), Some(30 + 7), "{}", m.encode());
        assert_eq!(line(received), Some(60 + 14));
        assert_eq!(
            line("paravol_cache_hits_total{worker=\"w1\"}"),
            Some(300 + 70)
        );
        // Protocol refusals per epoch likewise.
        let refusals = |epoch, protocol| RefusalTotals {
            job: 1,
            epoch,
            protocol,
            gate: 0,
            router: 0,
        };
        for (epoch, protocol) in [(1, 2), (2, 1), (1, 2), (2, 3)] {
            m.worker_refusals("w1", &refusals(epoch, protocol));
        }
        assert_eq!(refused_line(&m, "peer_protocol", "w1"), Some(2 + 3));
    }
}
