//! The QUIC endpoint of a worker: a self-signed certificate generated at
//! start-up, registered with the coordinator, and pinned by peers.
//!
//! Invariant: a client accepts a server only if it presents exactly the
//! certificate that peer registered (no certificate authority is trusted),
//! and TLS 1.3 signatures are still verified against that certificate.

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::{Context, Result};
use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::{CryptoProvider, verify_tls12_signature, verify_tls13_signature};
use rustls::pki_types::{CertificateDer, PrivateKeyDer, PrivatePkcs8KeyDer, ServerName, UnixTime};
use rustls::{DigitallySignedStruct, SignatureScheme};

/// The name every worker certificate carries.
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
    // ring, not aws-lc-rs: it builds without cmake on every machine. Its
    // lack of post-quantum key exchange is why the call is deprecated.
    #[allow(deprecated)]
    let p = rustls::crypto::ring::default_provider();
    Arc::new(p)
}

fn transport() -> Arc<quinn::TransportConfig> {
    let mut t = quinn::TransportConfig::default();
    t.max_concurrent_uni_streams(4096u32.into());
    t.keep_alive_interval(Some(std::time::Duration::from_secs(2)));
    Arc::new(t)
}

/// A server (and client) endpoint bound to `bind`.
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

/// Client configuration that accepts only `peer_cert`.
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
