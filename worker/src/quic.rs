//! The QUIC endpoint of a worker.
//!
//! With TLS (the default) both ends present their cluster certificates:
//! the server accepts only clients whose certificate chains to the cluster
//! CA and says role `worker`, and a client accepts a server only if its
//! certificate chains to the CA and names the peer it dialled (the worker
//! name in the certificate that peer registered with). In `insecure` mode
//! (loopback experiments) each worker makes a self-signed certificate at
//! start-up and peers pin the one it registered; clients are anonymous.
//!
//! Invariants:
//! - with TLS, a QUIC connection exists only between two workers of the
//!   cluster CA; [`peer_identity`] is the verified identity of the far end;
//! - pinning is used only in `insecure` mode, where there is no CA; TLS 1.3
//!   signatures are verified against the pinned certificate.

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::{Context, Result};
use paravol_daemon::tls::{NodeTls, PeerIdentity, Role, identity_of};
use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::{CryptoProvider, verify_tls12_signature, verify_tls13_signature};
use rustls::pki_types::{CertificateDer, PrivateKeyDer, PrivatePkcs8KeyDer, ServerName, UnixTime};
use rustls::{DigitallySignedStruct, SignatureScheme};

/// The name every self-signed (insecure-mode) certificate carries.
pub const SERVER_NAME: &str = "paravol-worker";

/// A worker's QUIC identity.
#[derive(Debug, Clone)]
pub struct Identity {
    /// DER certificate (sent to the coordinator, pinned by peers).
    pub cert_der: Vec<u8>,
    key_der: Vec<u8>,
}

/// Makes a fresh self-signed identity.
pub fn generate_identity() -> Result<Identity> {
    let key = rcgen::generate_simple_self_signed(vec![SERVER_NAME.to_string()])
        .context("generating the QUIC certificate")?;
    Ok(Identity {
        cert_der: key.cert.der().to_vec(),
        key_der: key.signing_key.serialize_der(),
    })
}

fn provider() -> Arc<CryptoProvider> {
    paravol_daemon::tls::provider()
}

fn transport() -> Arc<quinn::TransportConfig> {
    let mut t = quinn::TransportConfig::default();
    t.max_concurrent_uni_streams(4096u32.into());
    t.keep_alive_interval(Some(std::time::Duration::from_secs(2)));
    Arc::new(t)
}

/// The transport of a connection to a peer: keepalive at half the peer
/// timeout and an idle timeout of the peer timeout, so a peer that stops
/// answering (stopped, partitioned) closes the connection within it (the
/// idle timeout in force is the smaller of the two ends').
pub fn peer_transport(timeout: std::time::Duration) -> Arc<quinn::TransportConfig> {
    let mut t = quinn::TransportConfig::default();
    t.max_concurrent_uni_streams(4096u32.into());
    t.keep_alive_interval(Some(timeout / 2));
    t.max_idle_timeout(quinn::IdleTimeout::try_from(timeout).ok());
    Arc::new(t)
}

/// A server (and client) endpoint with the cluster certificate of `tls`,
/// accepting only worker certificates of the cluster CA.
pub fn tls_endpoint(bind: SocketAddr, tls: &NodeTls) -> Result<quinn::Endpoint> {
    let config = tls
        .server_config(&[Role::Worker])
        .context("the QUIC server certificate")?;
    let crypto =
        quinn::crypto::rustls::QuicServerConfig::try_from(config).context("QUIC server TLS")?;
    let mut server = quinn::ServerConfig::with_crypto(Arc::new(crypto));
    server.transport_config(transport());
    quinn::Endpoint::server(server, bind).with_context(|| format!("binding QUIC on {bind}"))
}

/// Client configuration that presents this worker's certificate and
/// verifies the server against the cluster CA (the server name, the
/// peer's worker name, is given to `connect_with`).
pub fn tls_client_config(tls: &NodeTls) -> Result<quinn::ClientConfig> {
    let config = tls.client_config().context("the QUIC client certificate")?;
    let crypto =
        quinn::crypto::rustls::QuicClientConfig::try_from(config).context("QUIC client TLS")?;
    let mut client = quinn::ClientConfig::new(Arc::new(crypto));
    client.transport_config(transport());
    Ok(client)
}

/// The verified identity of a connection's far end (`None` in insecure
/// mode, where clients are anonymous).
pub fn peer_identity(conn: &quinn::Connection) -> Option<PeerIdentity> {
    let certs = conn
        .peer_identity()?
        .downcast::<Vec<CertificateDer<'static>>>()
        .ok()?;
    identity_of(certs.first()?).ok()
}

/// An insecure-mode server (and client) endpoint bound to `bind`.
pub fn endpoint(bind: SocketAddr, identity: &Identity) -> Result<quinn::Endpoint> {
    let cert = CertificateDer::from(identity.cert_der.clone());
    let key = PrivateKeyDer::Pkcs8(PrivatePkcs8KeyDer::from(identity.key_der.clone()));
    let tls = rustls::ServerConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .context("TLS 1.3")?
        .with_no_client_auth()
        .with_single_cert(vec![cert], key)
        .context("the QUIC certificate")?;
    let crypto =
        quinn::crypto::rustls::QuicServerConfig::try_from(tls).context("QUIC server TLS")?;
    let mut server = quinn::ServerConfig::with_crypto(Arc::new(crypto));
    server.transport_config(transport());
    quinn::Endpoint::server(server, bind).with_context(|| format!("binding QUIC on {bind}"))
}

/// Insecure-mode client configuration that accepts only `peer_cert`.
pub fn client_config(peer_cert: &[u8]) -> Result<quinn::ClientConfig> {
    let verifier = Arc::new(Pinned {
        cert: peer_cert.to_vec(),
        provider: provider(),
    });
    let tls = rustls::ClientConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .context("TLS 1.3")?
        .dangerous()
        .with_custom_certificate_verifier(verifier)
        .with_no_client_auth();
    let crypto =
        quinn::crypto::rustls::QuicClientConfig::try_from(tls).context("QUIC client TLS")?;
    let mut client = quinn::ClientConfig::new(Arc::new(crypto));
    client.transport_config(transport());
    Ok(client)
}

/// Certificate pinning.
#[derive(Debug)]
struct Pinned {
    cert: Vec<u8>,
    provider: Arc<CryptoProvider>,
}

impl ServerCertVerifier for Pinned {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        if end_entity.as_ref() == self.cert.as_slice() {
            Ok(ServerCertVerified::assertion())
        } else {
            Err(rustls::Error::InvalidCertificate(
                rustls::CertificateError::UnknownIssuer,
            ))
        }
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        verify_tls12_signature(
            message,
            cert,
            dss,
            &self.provider.signature_verification_algorithms,
        )
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        verify_tls13_signature(
            message,
            cert,
            dss,
            &self.provider.signature_verification_algorithms,
        )
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.provider
            .signature_verification_algorithms
            .supported_schemes()
    }
}
