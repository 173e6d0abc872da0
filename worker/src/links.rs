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
//! A worker given a CA hash (`ca_cert_hash = "sha256:…"`, as kubeadm's
//! `--discovery-token-ca-cert-hash`) instead of a CA file finds the CA in
//! the chain the coordinator presents, keeps it only if its key hashes to
//! the pin (`state_dir/ca.pem`), and refuses to join otherwise; from then
//! on the CA is used exactly like a configured file.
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
//!   new key is written (mode 0600) before the certificate;
//! - with a pin, the CA (file, kept or discovered) must hash to it, or the
//!   worker stops with both hashes; discovery sends nothing but a TLS
//!   ClientHello and abandons that handshake once the chain is seen.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use paravol_daemon::counters::PeerRefusals;
use paravol_daemon::pin::CaPin;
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
        let ca = cluster_ca(settings).await?;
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

/// The cluster CA's file: the configured one, else (with a pin) the one
/// kept in the state directory, discovered on first start. With a pin the
/// CA must hash to it.
async fn cluster_ca(settings: &Settings) -> Result<PathBuf> {
    let pin = settings
        .config
        .ca_cert_hash
        .as_deref()
        .map(str::parse::<CaPin>)
        .transpose()
        .map_err(|e| anyhow::anyhow!("ca_cert_hash: {e}"))?;
    let file = match (&settings.config.ca_file, &pin) {
        (Some(file), _) => file.clone(),
        (None, Some(pin)) => {
            let kept = settings.config.state_dir.join(KEPT_CA);
            if !kept.exists() {
                let url = &settings.config.coordinator;
                let der = discover_ca(url, pin)
                    .await
                    .with_context(|| format!("finding the cluster CA pinned as {pin} at {url}"))?;
                tls::write(&kept, &paravol_daemon::pin::pem_of(&der), false)?;
                tracing::info!(%pin, ca = %kept.display(), "the coordinator's CA matches the pinned hash; kept for later starts");
            }
            kept
        }
        (None, None) => bail!("TLS needs ca_file, or ca_cert_hash to find the CA"),
    };
    if let Some(pin) = pin {
        let actual = CaPin::of_pem(&tls::read(&file)?)
            .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
        if actual != pin {
            bail!(
                "{}: the CA's key hashes to {actual}, not to the pinned ca_cert_hash {pin}; refusing to trust it",
                file.display()
            );
        }
    }
    Ok(file)
}

/// Where a worker keeps a CA it found by its pin.
pub const KEPT_CA: &str = "ca.pem";

/// The certificate of the CA `pin` names, from the chain the coordinator
/// at `url` presents.
async fn discover_ca(url: &str, pin: &CaPin) -> Result<Vec<u8>> {
    let uri: tonic::transport::Uri = url
        .parse()
        .with_context(|| format!("the coordinator address {url}"))?;
    let host = uri
        .host()
        .with_context(|| format!("the coordinator address {url} has no host"))?
        .trim_start_matches('[')
        .trim_end_matches(']')
        .to_string();
    let port = uri.port_u16().unwrap_or(443);
    let chain = tokio::task::spawn_blocking(move || presented_chain(&host, port))
        .await
        .context("the CA discovery thread")??;
    paravol_daemon::pin::find_pinned(pin, &chain).map_err(|e| anyhow::anyhow!(e))
}

/// The certificates a TLS server presents (leaf first). The handshake is
/// abandoned as soon as they are seen (the verifier refuses every chain
/// after recording it), so nothing is ever sent over it.
fn presented_chain(host: &str, port: u16) -> Result<Vec<Vec<u8>>> {
    use std::net::ToSocketAddrs;
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let provider = tls::provider();
    let verifier = Arc::new(Capture {
        seen: Arc::clone(&seen),
        provider: Arc::clone(&provider),
    });
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .context("the discovery TLS configuration")?
        .dangerous()
        .with_custom_certificate_verifier(verifier)
        .with_no_client_auth();
    let name = rustls::pki_types::ServerName::try_from(host.to_string())
        .with_context(|| format!("{host} is not a server name"))?;
    let mut conn = rustls::ClientConnection::new(Arc::new(config), name)
        .context("the discovery TLS connection")?;
    let addr = (host, port)
        .to_socket_addrs()
        .with_context(|| format!("resolving {host}:{port}"))?
        .next()
        .with_context(|| format!("{host}:{port} resolves to no address"))?;
    let timeout = std::time::Duration::from_secs(10);
    let mut sock = std::net::TcpStream::connect_timeout(&addr, timeout)
        .with_context(|| format!("connecting to {addr}"))?;
    sock.set_read_timeout(Some(timeout))?;
    sock.set_write_timeout(Some(timeout))?;
    let mut last = None;
    while conn.is_handshaking() {
        if let Err(e) = conn.complete_io(&mut sock) {
            last = Some(e);
            break;
        }
    }
    let chain = std::mem::take(&mut *seen.lock().unwrap_or_else(|e| e.into_inner()));
    if chain.is_empty() {
        bail!(
            "{addr} presented no certificate{}",
            last.map(|e| format!(": {e}")).unwrap_or_default()
        );
    }
    Ok(chain)
}

/// A verifier that records the presented chain and refuses it, ending the
/// handshake (used only to find a pinned CA).
#[derive(Debug)]
struct Capture {
    seen: Arc<std::sync::Mutex<Vec<Vec<u8>>>>,
    provider: Arc<rustls::crypto::CryptoProvider>,
}

impl rustls::client::danger::ServerCertVerifier for Capture {
    fn verify_server_cert(
        &self,
        end_entity: &rustls::pki_types::CertificateDer<'_>,
        intermediates: &[rustls::pki_types::CertificateDer<'_>],
        _server_name: &rustls::pki_types::ServerName<'_>,
        _ocsp_response: &[u8],
        _now: rustls::pki_types::UnixTime,
    ) -> Result<rustls::client::danger::ServerCertVerified, rustls::Error> {
        let mut seen = self.seen.lock().unwrap_or_else(|e| e.into_inner());
        seen.push(end_entity.to_vec());
        seen.extend(intermediates.iter().map(|c| c.to_vec()));
        Err(rustls::Error::General(
            "discovery only: the chain is checked against the pin".into(),
        ))
    }

    fn verify_tls12_signature(
        &self,
        _message: &[u8],
        _cert: &rustls::pki_types::CertificateDer<'_>,
        _dss: &rustls::DigitallySignedStruct,
    ) -> Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        Err(rustls::Error::General("discovery only".into()))
    }

    fn verify_tls13_signature(
        &self,
        _message: &[u8],
        _cert: &rustls::pki_types::CertificateDer<'_>,
        _dss: &rustls::DigitallySignedStruct,
    ) -> Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        Err(rustls::Error::General("discovery only".into()))
    }

    fn supported_verify_schemes(&self) -> Vec<rustls::SignatureScheme> {
        self.provider
            .signature_verification_algorithms
            .supported_schemes()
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
/// Every refusal is counted in `refusals` (heartbeat and `/metrics`).
pub fn cell_service_gate(
    tls: bool,
    refusals: Arc<PeerRefusals>,
) -> impl FnMut(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Clone {
    move |mut request: tonic::Request<()>| {
        if !tls {
            return Ok(request);
        }
        let identity = request
            .peer_certs()
            .and_then(|c| c.first().map(|d| identity_of(d)))
            .transpose();
        let refuse = |status: tonic::Status| {
            let n = refusals.gate_refused();
            if n <= 16 || n.is_power_of_two() {
                tracing::warn!(refused = n, "refused a peer stream: {}", status.message());
            }
            status
        };
        match identity {
            Ok(Some(id)) if id.role == Role::Worker => {
                request.extensions_mut().insert::<PeerIdentity>(id);
                Ok(request)
            }
            Ok(Some(id)) => Err(refuse(tonic::Status::permission_denied(format!(
                "{id} may not send peer messages: not a worker certificate"
            )))),
            Ok(None) => Err(refuse(tonic::Status::unauthenticated(
                "a worker certificate of the cluster CA is required",
            ))),
            Err(e) => Err(refuse(tonic::Status::unauthenticated(e.to_string()))),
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
