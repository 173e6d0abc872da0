//! Who may call which RPC: the coordinator's authentication and
//! authorisation, called first by every handler of [`crate::grpc`].
//!
//! The gRPC server carries an [`Auth`] into every request's extensions
//! ([`layer`]); the handlers ask it about their caller:
//! - worker RPCs (register, heartbeat, assignments, tiles, leave) need a
//!   worker certificate; `Register` binds the worker id it hands out to the
//!   exact certificate that registered, and every later call for that id
//!   must come from the same certificate, so a worker speaks only for itself;
//! - submit and cancel need the submission token or a user certificate;
//! - reads (list, watch, fetch, workers) need the read or submission token,
//!   or a user certificate, unless the configuration opens them;
//! - `JoinCluster` needs no certificate but the join token, and signs a
//!   worker certificate for the requested name with the cluster CA; it is
//!   rate limited ([`JoinLimiter`]: a token bucket per source address and
//!   one for all), and a call over the limit gets `ResourceExhausted`.
//!
//! Invariants:
//! - with TLS, a call without a verified client certificate gets no more
//!   than `JoinCluster` and the token-guarded user and read RPCs;
//! - tokens, certificate digests and fencing tokens are compared in
//!   constant time (`paravol_daemon::secret`) and never logged; every
//!   refusal is counted (`paravol_messages_refused_total{reason}`) and
//!   logged with the caller's identity;
//! - a `JoinCluster` call spends from the buckets before its token is
//!   looked at, so a wrong token costs exactly what a right one does and
//!   guessing is bounded by the rate, not by the attacker's bandwidth;
//! - in `insecure` mode (loopback experiments) no certificate exists, so
//!   worker RPCs are not checked; tokens still are when configured.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use paravol_dashboard::{Metrics, Refusal};

use paravol_daemon::secret::{Secret, same_bytes};
use paravol_daemon::tls::{Ca, PeerIdentity, Role, identity_of};
use paravol_proto::pb;
use sha2::{Digest, Sha256};
use tonic::{Request, Status};

use crate::config::Settings;
use crate::registry::WorkerHello;

/// The coordinator's access rules and the worker bindings.
#[derive(Debug)]
pub struct Auth {
    tls: bool,
    open_reads: bool,
    token: Option<Secret>,
    read_token: Option<Secret>,
    join_token: Option<Secret>,
    ca: Option<Arc<Ca>>,
    /// Worker id -> SHA-256 of the certificate that registered it.
    bound: std::sync::Mutex<HashMap<u32, [u8; 32]>>,
    refused: AtomicU64,
    joins: std::sync::Mutex<JoinLimiter>,
    metrics: Option<Arc<Metrics>>,
}

/// A token bucket's shape: `burst` calls at once, refilled at `per_second`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limit {
    /// Calls allowed at once (the bucket's size).
    pub burst: f64,
    /// Calls the bucket regains per second.
    pub per_second: f64,
}

/// `JoinCluster` from one address: 5 at once, then one every 2 s (a
/// worker joins once in its life; a host that retries after a typo gets
/// its next try in seconds).
pub const JOIN_PER_SOURCE: Limit = Limit {
    burst: 5.0,
    per_second: 0.5,
};

/// `JoinCluster` from everyone together: 20 at once, then 5 a second (a
/// rack of workers joining at once still gets in within seconds).
pub const JOIN_GLOBAL: Limit = Limit {
    burst: 20.0,
    per_second: 5.0,
};

/// The most source addresses the limiter tracks; past it, a new address
/// is held to the global bucket alone (memory stays bounded under a flood
/// from many addresses).
pub const JOIN_SOURCES_TRACKED: usize = 4096;

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

impl Bucket {
    fn full(limit: Limit, now: Instant) -> Bucket {
        Bucket {
            tokens: limit.burst,
            at: now,
        }
    }

    fn refill(&mut self, limit: Limit, now: Instant) {
        let secs = now.saturating_duration_since(self.at).as_secs_f64();
        self.tokens = (self.tokens + secs * limit.per_second).min(limit.burst);
        self.at = now;
    }
}

/// Rate limits of `JoinCluster`: a token bucket per source address and
/// one for all sources. Time comes in as an argument.
///
/// Invariant: a call is admitted only if both its source's bucket and the
/// global one hold a token, and then spends one from each; a call refused
/// by its source's bucket spends nothing from the global one, so one noisy
/// host cannot lock the others out.
#[derive(Debug)]
pub struct JoinLimiter {
    per_source: Limit,
    global: Limit,
    sources: HashMap<IpAddr, Bucket>,
    all: Bucket,
}

/// Why a call was not admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limited {
    /// Its source address is over its rate.
    Source,
    /// Everyone together is over the global rate.
    Global,
}

impl JoinLimiter {
    /// A limiter with these limits, its buckets full at `now`.
    pub fn new(per_source: Limit, global: Limit, now: Instant) -> JoinLimiter {
        JoinLimiter {
            per_source,
            global,
            sources: HashMap::new(),
            all: Bucket::full(global, now),
        }
    }

    /// Admits a call from `source` (unknown: the global bucket alone) at
    /// `now`, spending a token from each bucket it passes.
    pub fn admit(&mut self, source: Option<IpAddr>, now: Instant) -> Result<(), Limited> {
        self.all.refill(self.global, now);
        let per = self.per_source;
        if let Some(ip) = source {
            if !self.sources.contains_key(&ip) && self.sources.len() >= JOIN_SOURCES_TRACKED {
                // Forget the sources whose buckets have refilled: they are
                // as if never seen.
                self.sources.retain(|_, b| {
                    b.refill(per, now);
                    b.tokens < per.burst
                });
            }
            if self.sources.contains_key(&ip) || self.sources.len() < JOIN_SOURCES_TRACKED {
                let b = self.sources.entry(ip).or_insert(Bucket::full(per, now));
                b.refill(per, now);
                if b.tokens < 1.0 {
                    return Err(Limited::Source);
                }
                if self.all.tokens < 1.0 {
                    return Err(Limited::Global);
                }
                b.tokens -= 1.0;
                self.all.tokens -= 1.0;
                return Ok(());
            }
        }
        if self.all.tokens < 1.0 {
            return Err(Limited::Global);
        }
        self.all.tokens -= 1.0;
        Ok(())
    }

    /// How long until `source` may call again (for the refusal's message).
    pub fn retry_after(&self, source: Option<IpAddr>) -> Duration {
        let own = source
            .and_then(|ip| self.sources.get(&ip))
            .map_or(0.0, |b| {
                (1.0 - b.tokens).max(0.0) / self.per_source.per_second
            });
        let all = (1.0 - self.all.tokens).max(0.0) / self.global.per_second;
        Duration::from_secs_f64(own.max(all))
    }
}

/// A verified caller: its identity and the digest of its certificate.
#[derive(Debug, Clone)]
pub struct Caller {
    /// What its certificate says.
    pub identity: PeerIdentity,
    cert: Vec<u8>,
    digest: [u8; 32],
}

impl Auth {
    /// The rules of `settings`.
    pub fn new(settings: &Settings) -> Auth {
        Auth {
            tls: settings.tls.is_some(),
            open_reads: settings.config.open_reads,
            token: settings.secrets.token.clone(),
            read_token: settings.secrets.read_token.clone(),
            join_token: settings.secrets.join_token.clone(),
            ca: settings.ca.clone(),
            bound: std::sync::Mutex::new(HashMap::new()),
            refused: AtomicU64::new(0),
            joins: std::sync::Mutex::new(JoinLimiter::new(
                JOIN_PER_SOURCE,
                JOIN_GLOBAL,
                Instant::now(),
            )),
            metrics: None,
        }
    }

    /// Counts refusals into `metrics` as well
    /// (`paravol_messages_refused_total{reason}`).
    pub fn with_metrics(mut self, metrics: Arc<Metrics>) -> Auth {
        self.metrics = Some(metrics);
        self
    }

    fn count(&self, reason: Refusal) {
        self.refused.fetch_add(1, Ordering::Relaxed);
        if let Some(m) = &self.metrics {
            m.message_refused(reason);
        }
    }

    /// Whether clients present certificates (not `insecure`).
    pub fn tls(&self) -> bool {
        self.tls
    }

    /// The caller holds a worker certificate (any worker).
    pub fn worker_role(&self, caller: Option<&Caller>, what: &str) -> Result<(), Status> {
        self.need_role(caller.cloned(), Role::Worker, what)
            .map(|_| ())
    }

    /// Calls refused so far (rogue or misconfigured clients).
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }

    fn refuse(&self, who: Option<&Caller>, what: &str, why: &str) -> Status {
        self.count(Refusal::Unauthorized);
        let caller = who.map_or_else(
            || "an unauthenticated client".to_string(),
            |c| c.identity.to_string(),
        );
        tracing::warn!(%caller, rpc = what, reason = why, "refused");
        Status::permission_denied(format!("{what}: {why}"))
    }

    fn unauthenticated(&self, what: &str, why: &str) -> Status {
        self.count(Refusal::Unauthorized);
        tracing::warn!(
            caller = "an unauthenticated client",
            rpc = what,
            reason = why,
            "refused"
        );
        Status::unauthenticated(format!("{what}: {why}"))
    }

    fn bound(&self) -> std::sync::MutexGuard<'_, HashMap<u32, [u8; 32]>> {
        self.bound.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// `Register`: the caller must hold a worker certificate; the hello's
    /// name and certificate become the certificate's (peers verify each
    /// other by them). Returns the caller, for [`Auth::bind`].
    pub fn register(
        &self,
        caller: Option<Caller>,
        mut hello: WorkerHello,
    ) -> Result<(WorkerHello, Option<Caller>), Status> {
        if !self.tls {
            return Ok((hello, None));
        }
        let c = self.need_role(caller, Role::Worker, "Register")?;
        hello.name = c.identity.name.clone();
        hello.quic_cert = c.cert.clone();
        Ok((hello, Some(c)))
    }

    /// Binds a registered worker id to the certificate that registered it.
    pub fn bind(&self, id: u32, caller: Option<&Caller>) {
        if let Some(c) = caller {
            self.bound().insert(id, c.digest);
        }
    }

    /// Forgets a worker id (it left).
    pub fn unbind(&self, id: u32) {
        self.bound().remove(&id);
    }

    fn need_role(&self, caller: Option<Caller>, role: Role, what: &str) -> Result<Caller, Status> {
        match caller {
            None => {
                Err(self
                    .unauthenticated(what, "a client certificate of the cluster CA is required"))
            }
            Some(c) if c.identity.role != role => Err(self.refuse(
                Some(&c),
                what,
                &format!("needs a {} certificate", role.name()),
            )),
            Some(c) => Ok(c),
        }
    }

    /// A worker RPC for `worker_id`: the caller must be the certificate
    /// that registered that id.
    pub fn worker(
        &self,
        caller: Option<Caller>,
        worker_id: u32,
        what: &str,
    ) -> Result<Option<Caller>, Status> {
        if !self.tls {
            return Ok(None);
        }
        let c = self.need_role(caller, Role::Worker, what)?;
        if self.speaks_for(&c, worker_id) {
            Ok(Some(c))
        } else {
            Err(self.refuse(
                Some(&c),
                what,
                &format!("this certificate did not register worker {worker_id}"),
            ))
        }
    }

    /// Whether `caller` registered `worker_id` (always, without TLS).
    pub fn speaks_for(&self, caller: &Caller, worker_id: u32) -> bool {
        self.bound()
            .get(&worker_id)
            .is_some_and(|d| same_bytes(d, &caller.digest))
    }

    /// A refused tile (counted and logged).
    pub fn refuse_tile(&self, caller: Option<&Caller>, worker_id: u32) {
        let _ = self.refuse(
            caller,
            "SubmitTiles",
            &format!("a tile for worker {worker_id} from another certificate"),
        );
    }

    fn token_matches(&self, token: &str, read: bool) -> bool {
        !token.is_empty()
            && (self.token.as_ref().is_some_and(|t| t.matches(token))
                || (read && self.read_token.as_ref().is_some_and(|t| t.matches(token))))
    }

    /// Submit and cancel: the submission token (field or bearer metadata)
    /// or a user certificate; open only without TLS and without a token.
    pub fn user(
        &self,
        caller: Option<&Caller>,
        field: &str,
        bearer: Option<&str>,
        what: &str,
    ) -> Result<String, Status> {
        // The service checks the token again: once the caller is
        // authorised here, it is handed the configured one.
        let configured = self.token.as_ref().map(|t| t.expose().to_string());
        if caller.is_some_and(|c| c.identity.role == Role::User)
            || self.token_matches(field, false)
            || bearer.is_some_and(|b| self.token_matches(b, false))
            || (!self.tls && self.token.is_none())
        {
            return Ok(configured.unwrap_or_default());
        }
        Err(self.unauthenticated(
            what,
            "the submission token is missing or wrong (or use a user certificate)",
        ))
    }

    /// Reads: open when configured so (or without TLS and without any
    /// token); else a read or submission token, or a user certificate.
    pub fn read(
        &self,
        caller: Option<&Caller>,
        bearer: Option<&str>,
        what: &str,
    ) -> Result<(), Status> {
        if self.open_reads
            || (!self.tls && self.token.is_none() && self.read_token.is_none())
            || caller.is_some_and(|c| c.identity.role == Role::User)
            || bearer.is_some_and(|b| self.token_matches(b, true))
        {
            return Ok(());
        }
        Err(self.unauthenticated(
            what,
            "reads need the read token (authorization: Bearer) or a user certificate",
        ))
    }

    /// `JoinCluster` from `source` at `now`: spends from the rate limits
    /// (before anything else, so every call costs the same), checks the
    /// join token and signs a worker certificate for the requested name.
    pub fn join(
        &self,
        r: &pb::JoinClusterRequest,
        source: Option<IpAddr>,
        now: Instant,
    ) -> Result<pb::JoinClusterReply, Status> {
        let admitted = {
            let mut joins = self.joins.lock().unwrap_or_else(|e| e.into_inner());
            joins
                .admit(source, now)
                .map_err(|why| (why, joins.retry_after(source)))
        };
        if let Err((why, retry)) = admitted {
            self.count(Refusal::RateLimited);
            let scope = match why {
                Limited::Source => "from this address",
                Limited::Global => "in all",
            };
            let n = self.refused();
            if n <= 16 || n.is_power_of_two() {
                tracing::warn!(source = ?source, rpc = "JoinCluster", limit = scope, "refused: over the rate limit");
            }
            return Err(Status::resource_exhausted(format!(
                "JoinCluster: too many attempts {scope}; try again in {:.1} s",
                retry.as_secs_f64().max(0.1)
            )));
        }
        let (Some(token), Some(ca)) = (&self.join_token, &self.ca) else {
            return Err(self.refuse(
                None,
                "JoinCluster",
                "joining is off (no join token or no CA key configured)",
            ));
        };
        if !token.matches(&r.token) {
            return Err(self.unauthenticated("JoinCluster", "the join token is wrong"));
        }
        let cert_pem = ca
            .sign_worker_csr(&r.csr_der, &r.name)
            .map_err(|e| Status::invalid_argument(e.to_string()))?;
        tracing::info!(name = %r.name, "a worker joined: certificate issued");
        Ok(pb::JoinClusterReply {
            cert_pem,
            ca_pem: ca.cert_pem().to_string(),
        })
    }
}

/// The verified caller of a request: its client certificate's identity
/// (tonic has verified the chain against the CA during the handshake).
pub fn caller<T>(request: &Request<T>) -> Option<Caller> {
    let certs = request.peer_certs()?;
    let cert = certs.first()?.to_vec();
    let identity = identity_of(&cert).ok()?;
    let digest = Sha256::digest(&cert).into();
    Some(Caller {
        identity,
        cert,
        digest,
    })
}

/// The `authorization: Bearer <token>` of a request.
pub fn bearer<T>(request: &Request<T>) -> Option<String> {
    let v = request.metadata().get("authorization")?.to_str().ok()?;
    v.strip_prefix("Bearer ").map(str::to_string)
}

/// The rules of a request (put there by [`layer`]).
pub fn of<T>(request: &Request<T>) -> Result<Arc<Auth>, Status> {
    request
        .extensions()
        .get::<Arc<Auth>>()
        .cloned()
        .ok_or_else(|| Status::internal("invariant: the server installs the access rules"))
}

/// An interceptor that hands `auth` to every request.
pub fn layer(auth: Arc<Auth>) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |mut request: Request<()>| {
        request.extensions_mut().insert(Arc::clone(&auth));
        Ok(request)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_burst_from_one_source_is_limited_and_refills_with_time() {
        let t0 = Instant::now();
        let per = Limit {
            burst: 3.0,
            per_second: 1.0,
        };
        let all = Limit {
            burst: 5.0,
            per_second: 1.0,
        };
        let mut l = JoinLimiter::new(per, all, t0);
        let a: Option<IpAddr> = Some("10.0.0.1".parse().unwrap());
        let b: Option<IpAddr> = Some("10.0.0.2".parse().unwrap());
        let admitted: Vec<bool> = (0..5).map(|_| l.admit(a, t0).is_ok()).collect();
        assert_eq!(admitted, [true, true, true, false, false]);
        assert_eq!(l.admit(a, t0), Err(Limited::Source));
        assert!(l.retry_after(a) >= Duration::from_millis(999));
        // Another source still gets in, until the global bucket is empty
        // (source a's refusals spent none of it).
        assert_eq!(l.admit(b, t0), Ok(()));
        assert_eq!(l.admit(b, t0), Ok(()));
        assert_eq!(l.admit(b, t0), Err(Limited::Global));
        assert_eq!(l.admit(None, t0), Err(Limited::Global));
        // One second later one call each is back.
        let t1 = t0 + Duration::from_secs(1);
        assert_eq!(l.admit(a, t1), Ok(()));
        assert_eq!(l.admit(a, t1), Err(Limited::Source));
    }

    #[test]
    fn the_sources_tracked_stay_bounded() {
        let t0 = Instant::now();
        let lots = Limit {
            burst: 1e9,
            per_second: 1e9,
        };
        let mut l = JoinLimiter::new(JOIN_PER_SOURCE, lots, t0);
        for i in 0..(JOIN_SOURCES_TRACKED as u32 + 100) {
            let ip = IpAddr::from(i.to_be_bytes());
            assert!(l.admit(Some(ip), t0).is_ok());
        }
        assert!(l.sources.len() <= JOIN_SOURCES_TRACKED);
        // Once their buckets refill they are forgotten to make room.
        let later = t0 + Duration::from_secs(60);
        assert!(l.admit(Some("192.0.2.1".parse().unwrap()), later).is_ok());
        assert!(l.sources.len() < 10, "{}", l.sources.len());
    }
}
