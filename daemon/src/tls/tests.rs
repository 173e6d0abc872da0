//! Tests of the cluster identity: CA and node certificates, CSR signing for
//! the assigned name, and handshakes that admit only the allowed roles.

use super::*;

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("paravol-tls-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_ca_issues_node_certificates_that_carry_name_and_role() {
    let dir = temp("issue");
    let ca = Ca::init(&dir).unwrap();
    assert!(Ca::init(&dir).unwrap_err().to_string().contains("refusing"));
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.join(CA_KEY))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600);
    }
    let ca = Ca::load(&dir).unwrap_or(ca);
    let w = ca.issue("w1", Role::Worker, &[]).unwrap();
    let (cert, key) = w.write_to(&dir, "w1").unwrap();
    let node = NodeTls::load(&dir.join(CA_CERT), &cert, &key).unwrap();
    assert_eq!(
        node.identity,
        PeerIdentity {
            name: "w1".into(),
            role: Role::Worker
        }
    );
    let c = ca
        .issue(
            "coord",
            Role::Coordinator,
            &["127.0.0.1".into(), "coord.example".into()],
        )
        .unwrap();
    assert_eq!(
        NodeTls::from_pem(ca.cert_pem().into(), c.cert_pem, c.key_pem)
            .unwrap()
            .identity
            .role,
        Role::Coordinator
    );
    // A certificate of another CA is refused.
    let other = temp("other");
    let other_ca = Ca::init(&other).unwrap();
    let foreign = other_ca.issue("w1", Role::Worker, &[]).unwrap();
    let err = NodeTls::from_pem(
        ca.cert_pem().into(),
        foreign.cert_pem.clone(),
        foreign.key_pem,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("not issued by this cluster CA"), "{err}");
    let der = certs_of(&foreign.cert_pem, "x").unwrap().remove(0);
    assert!(node.verify_peer(&der).is_err());
    // Bad names are refused before anything is signed.
    for bad in ["", "W1", "w_1", "-w", "a..b", "w1;rm"] {
        assert!(ca.issue(bad, Role::Worker, &[]).is_err(), "{bad}");
    }
}

#[test]
fn a_csr_is_signed_for_the_assigned_name_only() {
    let dir = temp("csr");
    let ca = Ca::init(&dir).unwrap();
    let (key_pem, csr) = new_csr("asks-for-this").unwrap();
    let cert_pem = ca.sign_worker_csr(&csr, "w7").unwrap();
    let node = NodeTls::from_pem(ca.cert_pem().into(), cert_pem, key_pem).unwrap();
    assert_eq!(node.identity.name, "w7");
    assert_eq!(node.identity.role, Role::Worker);
    assert!(ca.sign_worker_csr(b"not a csr", "w7").is_err());
}

#[test]
fn servers_accept_only_the_roles_they_allow() {
    use std::io::{Read, Write};
    let dir = temp("roles");
    let ca = Ca::init(&dir).unwrap();
    let load = |name: &str, role| {
        let i = ca.issue(name, role, &[]).unwrap();
        NodeTls::from_pem(ca.cert_pem().into(), i.cert_pem, i.key_pem).unwrap()
    };
    let server = load("w1", Role::Worker);
    let config = Arc::new(server.server_config(&[Role::Worker]).unwrap());
    // Runs one in-memory handshake; Ok when both ends complete it.
    let handshake = |client: &NodeTls| -> Result<(), String> {
        let cc = Arc::new(client.client_config().unwrap());
        let name = rustls::pki_types::ServerName::try_from("w1").unwrap();
        let mut c = rustls::ClientConnection::new(cc, name).unwrap();
        let mut s = rustls::ServerConnection::new(Arc::clone(&config)).unwrap();
        for _ in 0..10 {
            let mut buf = Vec::new();
            c.write_tls(&mut buf).map_err(|e| e.to_string())?;
            s.read_tls(&mut buf.as_slice()).map_err(|e| e.to_string())?;
            s.process_new_packets().map_err(|e| e.to_string())?;
            let mut buf = Vec::new();
            s.write_tls(&mut buf).map_err(|e| e.to_string())?;
            c.read_tls(&mut buf.as_slice()).map_err(|e| e.to_string())?;
            c.process_new_packets().map_err(|e| e.to_string())?;
            if !c.is_handshaking() && !s.is_handshaking() {
                c.writer().write_all(b"x").map_err(|e| e.to_string())?;
                let mut buf = Vec::new();
                c.write_tls(&mut buf).map_err(|e| e.to_string())?;
                s.read_tls(&mut buf.as_slice()).map_err(|e| e.to_string())?;
                s.process_new_packets().map_err(|e| e.to_string())?;
                let mut got = [0u8; 1];
                s.reader().read_exact(&mut got).map_err(|e| e.to_string())?;
                let peer = s.peer_certificates().ok_or("no client certificate")?;
                assert_eq!(identity_of(&peer[0]).unwrap(), client.identity);
                return Ok(());
            }
        }
        Err("no handshake".into())
    };
    handshake(&load("w2", Role::Worker)).unwrap();
    let err = handshake(&load("alice", Role::User)).unwrap_err();
    assert!(err.contains("may not connect"), "{err}");
}
