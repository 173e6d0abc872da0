//! How this worker reaches the coordinator and its peers, and how it is
//! reached: mutual TLS under the cluster CA, or (`insecure`) plain text.
//!
//! With TLS a worker needs a certificate of role `worker`: the configured
//! files, else the one kept in its state directory, else it joins: it
//! makes a key, sends a certificate signing request with the join token to
//! the coordinator's `JoinCluster` (verifying the coordinator against the
//! CA file it was given), and keeps the signed certificate in its state
//! directory for later starts (the kubelet's TLS bootstrap).
//!
//! Invariants:
//! - with TLS every link verifies the far end against the cluster CA: the
//!   coordinator by the address in its URL, a peer by the worker name in
//!   the certificate it registered (which the coordinator took from that
//!   peer's own handshake), so a worker talks only to the peer it meant;
//! - the cell service (gRPC and QUIC) accepts only worker certificates,
//!   and hands the verified [`PeerIdentity`] to the handler (gRPC: in the
//!   request's extensions; QUIC: `quic::peer_identity`);
//! - the join token is sent only over TLS verified against the CA, and the
//!   new key is written (mode 0600) before the certificate.

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use paravol_daemon::tls::{self, NodeTls, PeerIdentity, Role, identity_of};
use paravol_proto::pb;
use paravol_proto::pb::coordinator_client::CoordinatorClient;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};

use crate::config::Settings;
use crate::net::PeerAddr;
use crate::quic;

/// This worker's links.
#[derive(Debug, Clone)]
pub enum Links {
    /// Plain-text gRPC; QUIC with a self-signed certificate peers pin.
    Insecure(Arc<quic::Identity>),
    /// Mutual TLS under the cluster CA.
    Tls(Arc<NodeTls>),
}

impl Links {
    /// The links `settings` ask for: loads this worker's certificate, or
    /// joins the cluster to get one.
    pub async fn establish(settings: &Settings) -> Result<Links> {
        if settings.config.insecure {
            tracing::warn!(
                "INSECURE: plain-text gRPC and unauthenticated QUIC; for loopback experiments only"
            );
            return Ok(Links::Insecure(Arc::new(quic::generate_identity()?)));
        }
        let ca = settings
            .config
            .ca_file
            .clone()
            .context("TLS needs ca_file")?;
        let (cert, key) = settings.cert_paths();
        if !cert.exists() || !key.exists() {
            let Some(token) = &settings.join_token else {
                bail!(
                    "no certificate at {} and no join token (join_token_file or the credential join_token) to get one",
                    cert.display()
                );
            };
            join(settings, &tls::read(&ca)?, token.expose(), &cert, &key).await?;
        }
        let node = NodeTls::load(&ca, &cert, &key)?;
        if node.identity.role != Role::Worker {
            bail!(
                "{} is a {} certificate; a worker needs a worker certificate",
                cert.display(),
                node.identity.role.name()
            );
        }
        tracing::info!(identity = %node.identity, "mutual TLS on every link");
        Ok(Links::Tls(Arc::new(node)))
    }

    /// The name peers and the coordinator know this worker by.
    pub fn name(&self, configured: &str) -> String {
        match self {
            Links::Insecure(_) => configured.to_string(),
            Links::Tls(t) => t.identity.name.clone(),
        }
    }

    /// The certificate registered with the coordinator (peers verify or
    /// pin this worker by it).
    pub fn registered_cert(&self) -> Vec<u8> {
        match self {
            Links::Insecure(id) => id.cert_der.clone(),
            Links::Tls(t) => t.cert_der.clone(),
        }
    }

    /// The QUIC endpoint, bound to `bind`.
    pub fn quic_endpoint(&self, bind: SocketAddr) -> Result<quinn::Endpoint> {
        match self {
            Links::Insecure(id) => quic::endpoint(bind, id),
            Links::Tls(t) => quic::tls_endpoint(bind, t),
        }
    }

    /// The TLS of the gRPC cell service (none: insecure).
    pub fn grpc_server_tls(&self) -> Option<ServerTlsConfig> {
        match self {
            Links::Insecure(_) => None,
            Links::Tls(t) => Some(
                ServerTlsConfig::new()
                    .identity(Identity::from_pem(&t.cert_pem, t.key_pem()))
                    .client_ca_root(Certificate::from_pem(&t.ca_pem)),
            ),
        }
    }

    fn client_tls(&self, t: &NodeTls) -> ClientTlsConfig {
        ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(&t.ca_pem))
            .identity(Identity::from_pem(&t.cert_pem, t.key_pem()))
    }

    /// The coordinator's endpoint.
    pub fn coordinator(&self, url: &str) -> Result<Endpoint> {
        let e = Endpoint::from_shared(url.to_string())
            .with_context(|| format!("the coordinator address {url}"))?;
        match self {
            Links::Insecure(_) => Ok(e),
            Links::Tls(t) => e
                .tls_config(self.client_tls(t))
                .context("the coordinator's TLS configuration"),
        }
    }

    /// A peer's gRPC cell service, verified as the worker it registered as.
    pub fn peer_grpc(&self, peer: &PeerAddr) -> Result<Endpoint> {
        match self {
            Links::Insecure(_) => Endpoint::from_shared(format!("http://{}", peer.grpc))
                .with_context(|| format!("a peer's address {}", peer.grpc)),
            Links::Tls(t) => {
                let name = peer_name(peer)?;
                Endpoint::from_shared(format!("https://{}", peer.grpc))
                    .with_context(|| format!("a peer's address {}", peer.grpc))?
                    .tls_config(self.client_tls(t).domain_name(name))
                    .context("a peer's TLS configuration")
            }
        }
    }

    /// The QUIC client configuration for a peer and the server name to
    /// dial it by.
    pub fn peer_quic(&self, peer: &PeerAddr) -> Result<(quinn::ClientConfig, String)> {
        match self {
            Links::Insecure(_) => Ok((
                quic::client_config(&peer.cert)?,
                quic::SERVER_NAME.to_string(),
            )),
            Links::Tls(t) => Ok((quic::tls_client_config(t)?, peer_name(peer)?)),
        }
    }
}

/// The worker name in the certificate a peer registered with.
fn peer_name(peer: &PeerAddr) -> Result<String> {
    let id = identity_of(&peer.cert).with_context(|| format!("peer {}'s certificate", peer.id))?;
    if id.role != Role::Worker {
        bail!(
            "peer {} registered a {} certificate",
            peer.id,
            id.role.name()
        );
    }
    Ok(id.name)
}

/// The verified worker identity of a cell-service request: TLS callers
/// must hold a worker certificate; it travels on in the request's
/// extensions as a [`PeerIdentity`]. Insecure callers pass with none.
pub fn cell_service_gate(
    tls: bool,
) -> impl FnMut(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Clone {
    move |mut request: tonic::Request<()>| {
        if !tls {
            return Ok(request);
        }
        let identity = request
            .peer_certs()
            .and_then(|c| c.first().map(|d| identity_of(d)))
            .transpose()
            .map_err(|e| tonic::Status::unauthenticated(e.to_string()))?;
        match identity {
            Some(id) if id.role == Role::Worker => {
                request.extensions_mut().insert::<PeerIdentity>(id);
                Ok(request)
            }
            Some(id) => {
                tracing::warn!(caller = %id, "refused a peer stream: not a worker certificate");
                Err(tonic::Status::permission_denied(format!(
                    "{id} may not send peer messages"
                )))
            }
            None => Err(tonic::Status::unauthenticated(
                "a worker certificate of the cluster CA is required",
            )),
        }
    }
}

/// Joins the cluster: a fresh key and CSR, the join token, a certificate
/// signed by the coordinator's CA, kept at `cert` and `key`.
async fn join(
    settings: &Settings,
    ca_pem: &str,
    token: &str,
    cert: &std::path::Path,
    key: &std::path::Path,
) -> Result<()> {
    let name = settings.config.name.clone();
    tls::check_name(&name).context("the worker's name becomes its certificate's name")?;
    let (key_pem, csr_der) = tls::new_csr(&name)?;
    let url = settings.config.coordinator.clone();
    let channel = Endpoint::from_shared(url.clone())
        .with_context(|| format!("the coordinator address {url}"))?
        .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca_pem)))
        .context("the join TLS configuration")?
        .connect()
        .await
        .with_context(|| format!("joining: connecting to {url}"))?;
    let reply = CoordinatorClient::new(channel)
        .join_cluster(pb::JoinClusterRequest {
            token: token.to_string(),
            name: name.clone(),
            csr_der,
        })
        .await
        .map_err(|s| {
            anyhow::anyhow!(
                "the coordinator refused to let {name} join: {}",
                s.message()
            )
        })?
        .into_inner();
    // The certificate must be for this key and from this CA.
    NodeTls::from_pem(ca_pem.to_string(), reply.cert_pem.clone(), key_pem.clone())
        .context("the certificate the coordinator signed")?;
    tls::write(key, &key_pem, true)?;
    tls::write(cert, &reply.cert_pem, false)?;
    tracing::info!(name, cert = %cert.display(), "joined the cluster; certificate kept for later starts");
    Ok(())
}
