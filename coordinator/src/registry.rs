//! The worker registry: who is in the cluster, their leases, their
//! counters. Pure bookkeeping on domain types (no wire types); time comes in
//! as an argument.
//!
//! Invariants:
//! - a worker is live while `now - last_heartbeat < lease`; `expire`
//!   removes every worker whose lease lapsed and reports how long each was
//!   silent (the detection time);
//! - only a worker of the coordinator's own version is admitted
//!   ([`check_version`], called before [`Registry::register`]);
//! - ids are never reused and every registration gets a fresh incarnation,
//!   so results from a worker that was declared lost are refused (fencing);
//!   the caller allocates both (ids from the job store, so they are never
//!   reused across coordinator restarts either; incarnations are random
//!   128-bit tokens, see [`new_incarnation`]), and the registry refuses an
//!   id it already holds; incarnations are compared in constant time
//!   (`secret::same_u128`), so timing tells a forger nothing of a token.

use std::collections::BTreeMap;

use paravol_daemon::counters::WorkerCounters;
use paravol_daemon::secret::same_u128;

/// One registered worker.
#[derive(Debug, Clone)]
pub struct WorkerEntry {
    /// Worker id (the node id in job plans).
    pub id: u32,
    /// Fencing token of this registration.
    pub incarnation: u128,
    /// Display name.
    pub name: String,
    /// gRPC cell service address.
    pub grpc_addr: String,
    /// QUIC address.
    pub quic_addr: String,
    /// QUIC certificate (DER).
    pub quic_cert: Vec<u8>,
    /// Rendering threads.
    pub threads: u32,
    /// The paravol version it runs.
    pub version: String,
    /// Last heartbeat, ms.
    pub last_seen_ms: u64,
    /// Registered at, ms.
    pub since_ms: u64,
    /// Latest counters.
    pub counters: WorkerCounters,
}

/// What a worker says about itself when it registers.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct WorkerHello {
    /// Display name.
    pub name: String,
    /// Where peers reach its gRPC cell service.
    pub grpc_addr: String,
    /// Where peers reach its QUIC endpoint.
    pub quic_addr: String,
    /// Its QUIC certificate (DER), pinned by peers.
    pub quic_cert: Vec<u8>,
    /// Rendering threads.
    pub threads: u32,
    /// The paravol version it runs (see [`check_version`]).
    pub version: String,
}

/// Whether a worker of `version` may join a coordinator of `ours`: only
/// the same version may, because plans, cell layouts and wire messages
/// must agree byte for byte (determinism). The error says both versions.
pub fn check_version(version: &str, ours: &str) -> Result<(), String> {
    if version == ours {
        Ok(())
    } else {
        let theirs = if version.is_empty() {
            "an unknown version"
        } else {
            version
        };
        Err(format!(
            "version mismatch: this coordinator runs paravol {ours}, the worker {theirs}; run the same version on every host"
        ))
    }
}

/// A worker whose lease lapsed.
#[derive(Debug, Clone)]
pub struct Lost {
    /// The worker.
    pub worker: WorkerEntry,
    /// Milliseconds between its last heartbeat and the detection.
    pub silent_ms: u64,
}

/// The registry.
#[derive(Debug)]
pub struct Registry {
    lease_ms: u64,
    workers: BTreeMap<u32, WorkerEntry>,
}

/// A fresh fencing token: 128 random bits from the operating system, so
/// no client can guess another worker's token from its own.
pub fn new_incarnation() -> std::io::Result<u128> {
    let mut bytes = [0u8; 16];
    getrandom::getrandom(&mut bytes).map_err(|e| std::io::Error::other(e.to_string()))?;
    Ok(u128::from_le_bytes(bytes))
}

impl Registry {
    /// A registry whose leases last `lease_ms`.
    pub fn new(lease_ms: u64) -> Registry {
        Registry {
            lease_ms,
            workers: BTreeMap::new(),
        }
    }

    /// Lease length, ms.
    pub fn lease_ms(&self) -> u64 {
        self.lease_ms
    }

    /// Registers a worker under the fresh `id` and `incarnation` the
    /// caller allocated; returns its entry, or `None` if `id` is taken
    /// (ids are never reused).
    pub fn register(
        &mut self,
        req: &WorkerHello,
        id: u32,
        incarnation: u128,
        now_ms: u64,
    ) -> Option<WorkerEntry> {
        if self.workers.contains_key(&id) {
            return None;
        }
        let entry = WorkerEntry {
            id,
            incarnation,
            name: req.name.clone(),
            grpc_addr: req.grpc_addr.clone(),
            quic_addr: req.quic_addr.clone(),
            quic_cert: req.quic_cert.clone(),
            threads: req.threads,
            version: req.version.clone(),
            last_seen_ms: now_ms,
            since_ms: now_ms,
            counters: WorkerCounters::default(),
        };
        self.workers.insert(entry.id, entry.clone());
        Some(entry)
    }

    /// Renews a lease; false when the worker is unknown or its
    /// incarnation is stale (it must register again).
    pub fn heartbeat(
        &mut self,
        id: u32,
        incarnation: u128,
        counters: Option<WorkerCounters>,
        now_ms: u64,
    ) -> bool {
        match self.workers.get_mut(&id) {
            Some(w) if same_u128(w.incarnation, incarnation) => {
                w.last_seen_ms = now_ms;
                if let Some(c) = counters {
                    w.counters = c;
                }
                true
            }
            _ => false,
        }
    }

    /// Whether `(id, incarnation)` is a live registration.
    pub fn is_live(&self, id: u32, incarnation: u128) -> bool {
        self.workers
            .get(&id)
            .is_some_and(|w| same_u128(w.incarnation, incarnation))
    }

    /// Removes and returns the workers whose lease lapsed.
    pub fn expire(&mut self, now_ms: u64) -> Vec<Lost> {
        let lapsed: Vec<u32> = self
            .workers
            .values()
            .filter(|w| now_ms.saturating_sub(w.last_seen_ms) >= self.lease_ms)
            .map(|w| w.id)
            .collect();
        lapsed
            .into_iter()
            .filter_map(|id| self.workers.remove(&id))
            .map(|w| Lost {
                silent_ms: now_ms.saturating_sub(w.last_seen_ms),
                worker: w,
            })
            .collect()
    }

    /// Removes a live registration (a worker leaving); `None` if stale.
    pub fn remove(&mut self, id: u32, incarnation: u128) -> Option<WorkerEntry> {
        if self.is_live(id, incarnation) {
            self.workers.remove(&id)
        } else {
            None
        }
    }

    /// Live workers, by id.
    pub fn live(&self) -> Vec<WorkerEntry> {
        self.workers.values().cloned().collect()
    }

    /// One worker.
    pub fn get(&self, id: u32) -> Option<&WorkerEntry> {
        self.workers.get(&id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(name: &str) -> WorkerHello {
        WorkerHello {
            name: name.into(),
            grpc_addr: "127.0.0.1:1".into(),
            ..Default::default()
        }
    }

    #[test]
    fn only_the_same_version_is_admitted() {
        assert_eq!(check_version("0.1.0", "0.1.0"), Ok(()));
        let e = check_version("0.2.0", "0.1.0").unwrap_err();
        assert!(e.contains("0.1.0") && e.contains("0.2.0"), "{e}");
        let e = check_version("", "0.1.0").unwrap_err();
        assert!(e.contains("unknown version"), "{e}");
    }

    #[test]
    fn leases_lapse_and_incarnations_fence() {
        let mut r = Registry::new(1000);
        let a = r
            .register(&req("a"), 1, new_incarnation().unwrap(), 0)
            .unwrap();
        let b = r
            .register(&req("b"), 2, new_incarnation().unwrap(), 0)
            .unwrap();
        assert_ne!(a.incarnation, b.incarnation, "tokens are random");
        assert!(
            r.register(&req("again"), 1, 5, 0).is_none(),
            "an id is never given twice"
        );
        assert!(r.heartbeat(a.id, a.incarnation, None, 900));
        assert!(!r.heartbeat(a.id, a.incarnation + 7, None, 900));
        // b is silent: lost at its lease, detection time reported.
        assert!(r.expire(999).is_empty());
        let lost = r.expire(1000);
        assert_eq!(lost.len(), 1);
        assert_eq!(lost[0].worker.id, b.id);
        assert_eq!(lost[0].silent_ms, 1000);
        // A lost worker's results are refused; registering again gives a new
        // id and incarnation.
        assert!(!r.is_live(b.id, b.incarnation));
        let b2 = r
            .register(&req("b"), 3, new_incarnation().unwrap(), 1100)
            .unwrap();
        assert_ne!(b2.id, b.id);
        assert_ne!(b2.incarnation, b.incarnation);
        assert_eq!(
            r.live().iter().map(|w| w.id).collect::<Vec<_>>(),
            vec![a.id, b2.id]
        );
    }
}
