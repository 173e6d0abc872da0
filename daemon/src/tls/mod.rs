//! Cluster identity: the cluster CA, node certificates, the rustls
//! configurations every link uses, and the identity a peer's certificate
//! carries.
//!
//! A node certificate names one node: its subject common name is the node's
//! name, its organisational unit is its [`Role`] (`worker`, `coordinator`,
//! `user`), and its one DNS subject-alternative name is the name again (plus
//! any extra names or addresses a coordinator is reached by), so a client
//! that dials a worker verifies the server *for that worker's name*.
//!
//! Invariants:
//! - every configuration here verifies the whole chain against the cluster
//!   CA and nothing else (no system roots, no pinning, no "accept any");
//! - a server built with [`NodeTls::server_config`] for a set of roles
//!   completes a handshake only with a client whose certificate chains to
//!   the CA *and* carries one of those roles;
//! - [`identity_of`] reads only certificates that already passed
//!   verification; it never trusts an unverified certificate by itself;
//! - private keys are written with mode 0600 and never logged; a CA key is
//!   needed only to issue, never to run a worker.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rcgen::{
    BasicConstraints, CertificateParams, CertificateSigningRequestParams, DistinguishedName,
    DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose, SanType,
};
use rustls::RootCertStore;
use rustls::client::WebPkiServerVerifier;
use rustls::crypto::CryptoProvider;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, UnixTime, pem::PemObject};
use rustls::server::WebPkiClientVerifier;
use rustls::server::danger::{ClientCertVerified, ClientCertVerifier};

/// What a certificate allows its holder to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// A worker: speaks for itself to the coordinator, exchanges cells with peers.
    Worker,
    /// The coordinator (server side of the API).
    Coordinator,
    /// A person or script: submits, cancels, reads.
    User,
}

impl Role {
    /// The name written into certificates.
    pub fn name(self) -> &'static str {
        match self {
            Role::Worker => "worker",
            Role::Coordinator => "coordinator",
            Role::User => "user",
        }
    }

    /// Parses a role name.
    pub fn parse(s: &str) -> Result<Role, TlsError> {
        match s {
            "worker" => Ok(Role::Worker),
            "coordinator" => Ok(Role::Coordinator),
            "user" => Ok(Role::User),
            other => Err(TlsError::Invalid(format!(
                "unknown role `{other}` (worker, coordinator or user)"
            ))),
        }
    }
}

/// Who is at the other end of a verified link.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PeerIdentity {
    /// The node's name (subject common name).
    pub name: String,
    /// Its role (subject organisational unit).
    pub role: Role,
}

impl std::fmt::Display for PeerIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}", self.role.name(), self.name)
    }
}

/// Errors of the TLS machinery; each names the file or the problem.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TlsError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A PEM, certificate, key or name is not acceptable.
    #[error("{0}")]
    Invalid(String),
}

fn invalid(what: impl std::fmt::Display) -> TlsError {
    TlsError::Invalid(what.to_string())
}

/// The crypto provider every link uses (ring: builds without cmake).
pub fn provider() -> Arc<CryptoProvider> {
    // Its lack of post-quantum key exchange is why the call is deprecated.
    #[allow(deprecated)]
    let p = rustls::crypto::ring::default_provider();
    Arc::new(p)
}

/// Reads a file, naming it on failure.
pub fn read(path: &Path) -> Result<String, TlsError> {
    std::fs::read_to_string(path).map_err(|source| TlsError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes a file; `secret` files get mode 0600 before any byte is written.
pub fn write(path: &Path, text: &str, secret: bool) -> Result<(), TlsError> {
    use std::io::Write;
    let io = |source| TlsError::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    let _ = secret;
    let mut f = options.open(path).map_err(io)?;
    f.write_all(text.as_bytes()).map_err(io)?;
    f.sync_all().map_err(io)
}

/// Checks a node name: lower-case DNS labels (`a-z`, `0-9`, `-`, dots
/// between labels), at most 253 bytes, so it is also the certificate's DNS name.
pub fn check_name(name: &str) -> Result<(), TlsError> {
    let label_ok = |l: &str| {
        !l.is_empty()
            && l.len() <= 63
            && !l.starts_with('-')
            && !l.ends_with('-')
            && l.bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
    };
    if name.is_empty() || name.len() > 253 || !name.split('.').all(label_ok) {
        return Err(invalid(format!(
            "`{name}` is not a node name: use lower-case letters, digits and '-' (DNS labels separated by dots)"
        )));
    }
    Ok(())
}

/// File names inside a CA directory.
pub const CA_CERT: &str = "ca.pem";
/// The CA's private key inside a CA directory.
pub const CA_KEY: &str = "ca.key";

/// The cluster CA: its certificate and the key that signs node certificates.
pub struct Ca {
    cert_pem: String,
    issuer: Issuer<'static, KeyPair>,
}

impl std::fmt::Debug for Ca {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ca").finish_non_exhaustive()
    }
}

/// A certificate and its private key, PEM encoded.
#[derive(Clone)]
pub struct Issued {
    /// The certificate.
    pub cert_pem: String,
    /// The private key (secret).
    pub key_pem: String,
}

impl std::fmt::Debug for Issued {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Issued")
            .field("cert_pem", &self.cert_pem)
            .field("key_pem", &"<secret>")
            .finish()
    }
}

impl Issued {
    /// Writes `NAME.pem` and `NAME.key` (mode 0600) into `dir`; returns both paths.
    pub fn write_to(&self, dir: &Path, name: &str) -> Result<(PathBuf, PathBuf), TlsError> {
        let cert = dir.join(format!("{name}.pem"));
        let key = dir.join(format!("{name}.key"));
        write(&key, &self.key_pem, true)?;
        write(&cert, &self.cert_pem, false)?;
        Ok((cert, key))
    }
}

impl Ca {
    /// Makes a new CA (ten years) and writes `ca.pem` and `ca.key` into
    /// `dir`; refuses to overwrite an existing CA key.
    pub fn init(dir: &Path) -> Result<Ca, TlsError> {
        let key_path = dir.join(CA_KEY);
        if key_path.exists() {
            return Err(invalid(format!(
                "{} exists already: refusing to replace a cluster CA",
                key_path.display()
            )));
        }
        let key = KeyPair::generate().map_err(invalid)?;
        let mut params = CertificateParams::default();
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, "paravol cluster CA");
        params.distinguished_name = dn;
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        params.not_before = rcgen::date_time_ymd(2024, 1, 1);
        params.not_after = rcgen::date_time_ymd(2036, 1, 1);
        let cert = params.self_signed(&key).map_err(invalid)?;
        write(&key_path, &key.serialize_pem(), true)?;
        write(&dir.join(CA_CERT), &cert.pem(), false)?;
        Ok(Ca {
            cert_pem: cert.pem(),
            issuer: Issuer::new(params, key),
        })
    }

    /// Loads `ca.pem` and `ca.key` from `dir`.
    pub fn load(dir: &Path) -> Result<Ca, TlsError> {
        Ca::load_files(&dir.join(CA_CERT), &dir.join(CA_KEY))
    }

    /// Loads a CA from its certificate and key files.
    pub fn load_files(cert: &Path, key: &Path) -> Result<Ca, TlsError> {
        let cert_pem = read(cert)?;
        let key = KeyPair::from_pem(&read(key)?)
            .map_err(|e| invalid(format!("{}: {e}", key.display())))?;
        let issuer = Issuer::from_ca_cert_pem(&cert_pem, key)
            .map_err(|e| invalid(format!("{}: {e}", cert.display())))?;
        Ok(Ca { cert_pem, issuer })
    }

    /// The CA certificate (PEM).
    pub fn cert_pem(&self) -> &str {
        &self.cert_pem
    }

    fn params(name: &str, role: Role, extra: &[String]) -> Result<CertificateParams, TlsError> {
        check_name(name)?;
        let mut params = CertificateParams::default();
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, name);
        dn.push(DnType::OrganizationalUnitName, role.name());
        params.distinguished_name = dn;
        let mut sans = vec![SanType::DnsName(name.try_into().map_err(invalid)?)];
        for s in extra {
            sans.push(match s.parse::<std::net::IpAddr>() {
                Ok(ip) => SanType::IpAddress(ip),
                Err(_) => SanType::DnsName(
                    s.as_str()
                        .try_into()
                        .map_err(|e| invalid(format!("subject name `{s}`: {e}")))?,
                ),
            });
        }
        params.subject_alt_names = sans;
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        params.not_before = rcgen::date_time_ymd(2024, 1, 1);
        params.not_after = rcgen::date_time_ymd(2036, 1, 1);
        let mut serial = [0u8; 16];
        getrandom(&mut serial)?;
        serial[0] &= 0x7f;
        params.serial_number = Some(serial.to_vec().into());
        Ok(params)
    }

    /// Issues a certificate with a fresh key for `name` in `role`; `extra`
    /// names (DNS names or IP addresses) are added as subject names, e.g.
    /// the address a coordinator is reached by.
    pub fn issue(&self, name: &str, role: Role, extra: &[String]) -> Result<Issued, TlsError> {
        let params = Ca::params(name, role, extra)?;
        let key = KeyPair::generate().map_err(invalid)?;
        let cert = params.signed_by(&key, &self.issuer).map_err(invalid)?;
        Ok(Issued {
            cert_pem: cert.pem(),
            key_pem: key.serialize_pem(),
        })
    }

    /// Signs a certificate signing request (DER) as a worker named `name`:
    /// only the request's public key is used; name, role and extensions
    /// are this CA's.
    pub fn sign_worker_csr(&self, csr_der: &[u8], name: &str) -> Result<String, TlsError> {
        let der = rustls::pki_types::CertificateSigningRequestDer::from(csr_der.to_vec());
        let mut csr = CertificateSigningRequestParams::from_der(&der)
            .map_err(|e| invalid(format!("the certificate request does not parse: {e}")))?;
        csr.params = Ca::params(name, Role::Worker, &[])?;
        let cert = csr.signed_by(&self.issuer).map_err(invalid)?;
        Ok(cert.pem())
    }
}

/// A new key and a certificate signing request for it (DER); the key is
/// PEM. What a joining worker sends (only the public key is used).
pub fn new_csr(name: &str) -> Result<(String, Vec<u8>), TlsError> {
    check_name(name)?;
    let key = KeyPair::generate().map_err(invalid)?;
    let mut params = CertificateParams::default();
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, name);
    params.distinguished_name = dn;
    let csr = params.serialize_request(&key).map_err(invalid)?;
    Ok((key.serialize_pem(), csr.der().to_vec()))
}

fn getrandom(buf: &mut [u8]) -> Result<(), TlsError> {
    provider()
        .secure_random
        .fill(buf)
        .map_err(|_| invalid("no system randomness"))
}

/// A fresh token: 32 random bytes in hex (e.g. a join token).
pub fn random_token() -> Result<String, TlsError> {
    let mut bytes = [0u8; 32];
    getrandom(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// The identity a (verified) DER certificate carries.
pub fn identity_of(der: &[u8]) -> Result<PeerIdentity, TlsError> {
    let (_, cert) = x509_parser::parse_x509_certificate(der)
        .map_err(|e| invalid(format!("a certificate that does not parse: {e}")))?;
    let subject = cert.subject();
    let one = |it: &mut dyn Iterator<Item = &x509_parser::x509::AttributeTypeAndValue<'_>>,
               what: &str| {
        let v = it
            .next()
            .ok_or_else(|| invalid(format!("a certificate without a {what}")))?;
        v.as_str()
            .map(str::to_string)
            .map_err(|_| invalid(format!("a certificate whose {what} is not text")))
    };
    let name = one(&mut subject.iter_common_name(), "common name")?;
    let role = Role::parse(&one(
        &mut subject.iter_organizational_unit(),
        "role (organisational unit)",
    )?)?;
    Ok(PeerIdentity { name, role })
}

/// Parses every certificate of a PEM text.
pub fn certs_of(pem: &str, what: &str) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let certs: Vec<_> = CertificateDer::pem_slice_iter(pem.as_bytes())
        .collect::<Result<_, _>>()
        .map_err(|e| invalid(format!("{what}: {e}")))?;
    if certs.is_empty() {
        return Err(invalid(format!("{what}: no certificate in it")));
    }
    Ok(certs)
}

/// One node's TLS material: the cluster CA, its certificate and key.
#[derive(Clone)]
pub struct NodeTls {
    /// The CA certificate (PEM).
    pub ca_pem: String,
    /// This node's certificate (PEM).
    pub cert_pem: String,
    key_pem: String,
    /// This node's certificate (DER).
    pub cert_der: Vec<u8>,
    /// What this node's certificate says it is.
    pub identity: PeerIdentity,
}

impl std::fmt::Debug for NodeTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NodeTls")
            .field("identity", &self.identity)
            .finish_non_exhaustive()
    }
}

impl NodeTls {
    /// Loads the CA certificate, this node's certificate and key, and
    /// checks that the certificate chains to the CA.
    pub fn load(ca: &Path, cert: &Path, key: &Path) -> Result<NodeTls, TlsError> {
        NodeTls::from_pem(read(ca)?, read(cert)?, read(key)?)
            .map_err(|e| invalid(format!("{} with {}: {e}", cert.display(), ca.display())))
    }

    /// The same from PEM texts.
    pub fn from_pem(
        ca_pem: String,
        cert_pem: String,
        key_pem: String,
    ) -> Result<NodeTls, TlsError> {
        let cert = certs_of(&cert_pem, "the node certificate")?.remove(0);
        PrivateKeyDer::from_pem_slice(key_pem.as_bytes())
            .map_err(|e| invalid(format!("the node key: {e}")))?;
        let identity = identity_of(&cert)?;
        let tls = NodeTls {
            cert_der: cert.to_vec(),
            ca_pem,
            cert_pem,
            key_pem,
            identity,
        };
        tls.verify_peer(&tls.cert_der)
            .map_err(|e| invalid(format!("not issued by this cluster CA ({e})")))?;
        Ok(tls)
    }

    /// The private key (PEM), for tonic's identity.
    pub fn key_pem(&self) -> &str {
        &self.key_pem
    }

    fn roots(&self) -> Result<Arc<RootCertStore>, TlsError> {
        let mut roots = RootCertStore::empty();
        for c in certs_of(&self.ca_pem, "the CA certificate")? {
            roots
                .add(c)
                .map_err(|e| invalid(format!("the CA certificate: {e}")))?;
        }
        Ok(Arc::new(roots))
    }

    fn chain_and_key(
        &self,
    ) -> Result<(Vec<CertificateDer<'static>>, PrivateKeyDer<'static>), TlsError> {
        let chain = certs_of(&self.cert_pem, "the node certificate")?;
        let key = PrivateKeyDer::from_pem_slice(self.key_pem.as_bytes())
            .map_err(|e| invalid(format!("the node key: {e}")))?;
        Ok((chain, key))
    }

    /// Verifies a client certificate (DER, no intermediates) against the
    /// CA; returns its identity.
    pub fn verify_peer(&self, der: &[u8]) -> Result<PeerIdentity, TlsError> {
        let verifier = WebPkiClientVerifier::builder_with_provider(self.roots()?, provider())
            .build()
            .map_err(invalid)?;
        let cert = CertificateDer::from(der.to_vec());
        verifier
            .verify_client_cert(&cert, &[], UnixTime::now())
            .map_err(invalid)?;
        identity_of(der)
    }

    /// A TLS 1.3 server configuration presenting this node's certificate
    /// and requiring a client certificate from the CA with one of `roles`.
    pub fn server_config(&self, roles: &[Role]) -> Result<rustls::ServerConfig, TlsError> {
        let inner = WebPkiClientVerifier::builder_with_provider(self.roots()?, provider())
            .build()
            .map_err(invalid)?;
        let verifier = Arc::new(RoleVerifier {
            inner,
            roles: roles.to_vec(),
        });
        let (chain, key) = self.chain_and_key()?;
        rustls::ServerConfig::builder_with_provider(provider())
            .with_protocol_versions(&[&rustls::version::TLS13])
            .map_err(invalid)?
            .with_client_cert_verifier(verifier)
            .with_single_cert(chain, key)
            .map_err(invalid)
    }

    /// A TLS 1.3 client configuration presenting this node's certificate
    /// and verifying servers against the CA (the server name is checked
    /// by the caller's connect).
    pub fn client_config(&self) -> Result<rustls::ClientConfig, TlsError> {
        let verifier = WebPkiServerVerifier::builder_with_provider(self.roots()?, provider())
            .build()
            .map_err(invalid)?;
        let (chain, key) = self.chain_and_key()?;
        rustls::ClientConfig::builder_with_provider(provider())
            .with_protocol_versions(&[&rustls::version::TLS13])
            .map_err(invalid)?
            .with_webpki_verifier(verifier)
            .with_client_auth_cert(chain, key)
            .map_err(invalid)
    }
}

/// The CA's verification, then the role check.
#[derive(Debug)]
struct RoleVerifier {
    inner: Arc<dyn ClientCertVerifier>,
    roles: Vec<Role>,
}

impl ClientCertVerifier for RoleVerifier {
    fn root_hint_subjects(&self) -> &[rustls::DistinguishedName] {
        self.inner.root_hint_subjects()
    }

    fn verify_client_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        intermediates: &[CertificateDer<'_>],
        now: UnixTime,
    ) -> Result<ClientCertVerified, rustls::Error> {
        let ok = self
            .inner
            .verify_client_cert(end_entity, intermediates, now)?;
        match identity_of(end_entity) {
            Ok(id) if self.roles.contains(&id.role) => Ok(ok),
            Ok(id) => Err(rustls::Error::General(format!("{id} may not connect here"))),
            Err(e) => Err(rustls::Error::General(e.to_string())),
        }
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        self.inner.verify_tls12_signature(message, cert, dss)
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        self.inner.verify_tls13_signature(message, cert, dss)
    }

    fn supported_verify_schemes(&self) -> Vec<rustls::SignatureScheme> {
        self.inner.supported_verify_schemes()
    }
}

#[cfg(test)]
mod tests;
