//! The cluster CA pinned by its hash, as kubeadm's
//! `--discovery-token-ca-cert-hash sha256:<hex>`: a worker that has the
//! join token and this short string, but no CA file, can still make sure
//! the coordinator it joins is the cluster's before it sends the token.
//!
//! The hash is the SHA-256 of the CA certificate's DER-encoded
//! SubjectPublicKeyInfo (the key, not the certificate: a CA re-issued over
//! the same key keeps its pin), written `sha256:` and 64 lower-case hex
//! digits, exactly kubeadm's format.
//!
//! Invariants:
//! - a pin is parsed before any connection is made; anything but
//!   `sha256:` and 64 hex digits is refused;
//! - [`find_pinned`] accepts only a certificate whose key hashes to the
//!   pin, and that certificate is a CA; the caller then verifies the
//!   server's chain and name against it as with a CA file, so the pin
//!   replaces the file, never the verification.

use sha2::{Digest, Sha256};

use crate::secret::same_bytes;

/// The prefix of every pin.
pub const PREFIX: &str = "sha256:";

/// A parsed pin: the SHA-256 of a CA's SubjectPublicKeyInfo.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct CaPin([u8; 32]);

impl std::fmt::Debug for CaPin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{self}")
    }
}

impl std::fmt::Display for CaPin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(PREFIX)?;
        for b in self.0 {
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}

impl std::str::FromStr for CaPin {
    type Err = String;

    fn from_str(s: &str) -> Result<CaPin, String> {
        let hex = s.trim().strip_prefix(PREFIX).ok_or_else(|| {
            format!("`{s}`: a CA hash is `sha256:` and 64 hex digits (paravol cert init prints it)")
        })?;
        if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(format!(
                "`{s}`: a CA hash is `sha256:` and 64 hex digits (paravol cert init prints it)"
            ));
        }
        let mut out = [0u8; 32];
        for (i, byte) in out.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16)
                .map_err(|e| format!("`{s}`: {e}"))?;
        }
        Ok(CaPin(out))
    }
}

impl CaPin {
    /// The pin of a DER certificate (the hash of its public key info).
    pub fn of_cert(der: &[u8]) -> Result<CaPin, String> {
        let (_, cert) = x509_parser::parse_x509_certificate(der)
            .map_err(|e| format!("a certificate that does not parse: {e}"))?;
        Ok(CaPin(
            Sha256::digest(cert.tbs_certificate.subject_pki.raw).into(),
        ))
    }

    /// The pin of the first certificate of a PEM text (a `ca.pem`).
    pub fn of_pem(pem: &str) -> Result<CaPin, String> {
        let certs = crate::tls::certs_of(pem, "the CA certificate").map_err(|e| e.to_string())?;
        CaPin::of_cert(certs[0].as_ref())
    }

    /// Whether `der` is a certificate whose key this pins (in constant
    /// time; a certificate that does not parse matches nothing).
    pub fn matches(&self, der: &[u8]) -> bool {
        CaPin::of_cert(der).is_ok_and(|p| same_bytes(&p.0, &self.0))
    }
}

/// Of the certificates a server presented (leaf first), the CA this pin
/// names, as DER; or an error listing what was presented instead.
pub fn find_pinned(pin: &CaPin, presented: &[Vec<u8>]) -> Result<Vec<u8>, String> {
    if let Some(ca) = presented.iter().find(|c| pin.matches(c) && is_ca(c)) {
        return Ok(ca.clone());
    }
    let seen: Vec<String> = presented
        .iter()
        .map(|c| CaPin::of_cert(c).map_or_else(|e| e, |p| p.to_string()))
        .collect();
    Err(format!(
        "the coordinator presented no CA certificate whose key hashes to the pinned {pin} (it presented {}: {}); refusing to join a cluster that is not the one pinned",
        seen.len(),
        if seen.is_empty() {
            "nothing".to_string()
        } else {
            seen.join(", ")
        }
    ))
}

fn is_ca(der: &[u8]) -> bool {
    x509_parser::parse_x509_certificate(der).is_ok_and(|(_, c)| c.is_ca())
}

/// A DER certificate as PEM (to keep a discovered CA in a file).
pub fn pem_of(der: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut b64 = String::with_capacity(der.len().div_ceil(3) * 4);
    for chunk in der.chunks(3) {
        let n = chunk
            .iter()
            .enumerate()
            .fold(0u32, |a, (i, b)| a | (u32::from(*b) << (16 - 8 * i)));
        for i in 0..4 {
            if i <= chunk.len() {
                b64.push(ALPHABET[((n >> (18 - 6 * i)) & 63) as usize] as char);
            } else {
                b64.push('=');
            }
        }
    }
    let mut out = String::from("-----BEGIN CERTIFICATE-----\n");
    for line in b64.as_bytes().chunks(64) {
        out.push_str(std::str::from_utf8(line).expect("invariant: base64 is ASCII"));
        out.push('\n');
    }
    out.push_str("-----END CERTIFICATE-----\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tls::{Ca, Role, certs_of};

    #[test]
    fn the_pin_names_the_ca_and_nothing_else() {
        let dir = std::env::temp_dir().join(format!("paravol-pin-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (a, b) = (dir.join("a"), dir.join("b"));
        std::fs::create_dir_all(&a).unwrap();
        std::fs::create_dir_all(&b).unwrap();
        let ca = Ca::init(&a).unwrap();
        let other = Ca::init(&b).unwrap();
        let pin = CaPin::of_pem(ca.cert_pem()).unwrap();
        let text = pin.to_string();
        assert!(
            text.starts_with("sha256:") && text.len() == 7 + 64,
            "{text}"
        );
        assert_eq!(text.parse::<CaPin>().unwrap(), pin);
        let ca_der = certs_of(ca.cert_pem(), "ca").unwrap()[0].to_vec();
        let other_der = certs_of(other.cert_pem(), "ca").unwrap()[0].to_vec();
        assert!(pin.matches(&ca_der));
        assert!(!pin.matches(&other_der));
        assert!(!pin.matches(b"not a certificate"));
        // The CA is found in a presented chain; a leaf with the CA's name
        // elsewhere, or another CA, is not it.
        let leaf = ca.issue("coord", Role::Coordinator, &[]).unwrap();
        let leaf_der = certs_of(&leaf.cert_pem, "leaf").unwrap()[0].to_vec();
        assert_eq!(
            find_pinned(&pin, &[leaf_der.clone(), ca_der.clone()]).unwrap(),
            ca_der
        );
        let e = find_pinned(&pin, &[leaf_der.clone(), other_der.clone()]).unwrap_err();
        assert!(e.contains(&text) && e.contains("presented 2"), "{e}");
        assert!(
            e.contains(&CaPin::of_cert(&other_der).unwrap().to_string()),
            "{e}"
        );
        assert!(find_pinned(&pin, &[leaf_der]).is_err());
        // PEM of the DER reads back as the same certificate.
        assert_eq!(
            certs_of(&pem_of(&ca_der), "back").unwrap()[0].as_ref(),
            ca_der.as_slice()
        );
        // Malformed pins are refused with the expected form.
        for bad in [
            "",
            "sha256:",
            "sha1:00",
            &text[..70],
            &format!("{text}0"),
            &text.replace("sha256:", ""),
        ] {
            let e = bad.parse::<CaPin>().unwrap_err();
            assert!(e.contains("64 hex digits"), "{bad}: {e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
