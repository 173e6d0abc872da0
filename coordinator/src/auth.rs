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
//!   worker certificate for the requested name with the cluster CA.
//!
//! Invariants:
//! - with TLS, a call without a verified client certificate gets no more
//!   than `JoinCluster` and the token-guarded user and read RPCs;
//! - tokens are compared in constant time (`Secret::matches`) and never
//!   logged; every refusal is counted and logged with the caller's identity;
//! - in `insecure` mode (loopback experiments) no certificate exists, so
//!   worker RPCs are not checked; tokens still are when configured.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use paravol_daemon::secret::Secret;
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
        self.refused.fetch_add(1, Ordering::Relaxed);
        let caller = who.map_or_else(
            || "an unauthenticated client".to_string(),
            |c| c.identity.to_string(),
        );
        tracing::warn!(%caller, rpc = what, reason = why, "refused");
        Status::permission_denied(format!("{what}: {why}"))
    }

    fn unauthenticated(&self, what: &str, why: &str) -> Status {
        self.refused.fetch_add(1, Ordering::Relaxed);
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
        self.bound().get(&worker_id) == Some(&caller.digest)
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

    /// `JoinCluster`: checks the join token and signs a worker certificate
    /// for the requested name.
    pub fn join(&self, r: &pb::JoinClusterRequest) -> Result<pb::JoinClusterReply, Status> {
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
