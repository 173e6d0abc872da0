//! TLS helpers of the integration tests: a cluster CA and certificates
//! made with `paravol cert` (so the CLI is exercised), a coordinator that
//! serves mutual TLS and lets workers join with a token, workers with an
//! issued certificate or joining, and clients with or without a
//! certificate.
//!
//! Invariant: every process started here belongs to a [`Cluster`] (killed
//! and reaped when it drops).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use paravol_proto::pb::coordinator_client::CoordinatorClient;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

use super::{Cluster, exe, free_port, paravol, temp_dir};

/// The join token every TLS test cluster accepts.
pub const JOIN_TOKEN: &str = "join-token-for-tests-0123456789";

/// A cluster CA in `dir`, with certificates issued by `paravol cert issue`.
#[derive(Debug, Clone)]
pub struct Pki {
    /// Where the CA and the certificates are.
    pub dir: PathBuf,
}

impl Pki {
    /// `paravol cert init` in `dir/pki`, a coordinator certificate for
    /// 127.0.0.1, and the join token file.
    pub fn new(dir: &Path) -> Pki {
        let pki = Pki {
            dir: dir.join("pki"),
        };
        let out = paravol(&["cert", "init", "--dir", pki.dir.to_str().unwrap()]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        pki.issue("coordinator", "coordinator");
        std::fs::write(pki.dir.join("join_token"), format!("{JOIN_TOKEN}\n")).unwrap();
        pki
    }

    /// `paravol cert issue`: returns (cert, key).
    pub fn issue(&self, name: &str, role: &str) -> (PathBuf, PathBuf) {
        let d = self.dir.to_str().unwrap();
        let out = paravol(&[
            "cert", "issue", "--ca", d, "--name", name, "--role", role, "--out", d,
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        (
            self.dir.join(format!("{name}.pem")),
            self.dir.join(format!("{name}.key")),
        )
    }

    /// The CA certificate.
    pub fn ca(&self) -> PathBuf {
        self.dir.join("ca.pem")
    }

    /// The join token file.
    pub fn join_token(&self) -> PathBuf {
        self.dir.join("join_token")
    }
}

/// Starts a TLS coordinator on `port` (its certificate, the CA key for
/// joins, the join token, and `extra` flags); returns it and its https URL.
pub fn start_coordinator(dir: &Path, pki: &Pki, port: u16, extra: &[&str]) -> (Child, String) {
    let log = std::fs::File::create(dir.join("coordinator-0.log")).unwrap();
    let p = |name: &str| pki.dir.join(name);
    let mut child = Command::new(exe())
        .args(["coordinator", "--print-addr", "--lease-ms", "2000"])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .arg("--state-dir")
        .arg(dir.join("state"))
        .arg("--data-root")
        .arg(dir)
        .arg("--ca-file")
        .arg(pki.ca())
        .arg("--cert-file")
        .arg(p("coordinator.pem"))
        .arg("--key-file")
        .arg(p("coordinator.key"))
        .arg("--ca-key-file")
        .arg(p("ca.key"))
        .arg("--join-token-file")
        .arg(pki.join_token())
        .args(extra)
        .env("PARAVOL_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("coordinator: {line}"))
        .to_string();
    (child, format!("https://{addr}"))
}

/// How a test worker gets its certificate.
#[derive(Debug, Clone, Copy)]
pub enum Enrol<'a> {
    /// `paravol cert issue` made one for its name.
    Issued,
    /// It joins with this token file (its state directory keeps the result).
    Join(&'a Path),
    /// Neither: it uses what its state directory kept.
    Kept,
}

/// Starts TLS worker `name`.
pub fn start_worker(dir: &Path, url: &str, pki: &Pki, name: &str, enrol: Enrol<'_>) -> Child {
    let log = std::fs::File::create(dir.join(format!("worker-{name}.log"))).unwrap();
    let mut cmd = Command::new(exe());
    cmd.args([
        "worker",
        "--listen-grpc",
        "127.0.0.1:0",
        "--listen-quic",
        "127.0.0.1:0",
        "--threads",
        "1",
    ])
    .args(["--coordinator", url, "--name", name])
    .arg("--data-root")
    .arg(dir)
    .arg("--ca-file")
    .arg(pki.ca())
    .arg("--state-dir")
    .arg(dir.join(format!("state-{name}")));
    match enrol {
        Enrol::Issued => {
            let (cert, key) = pki.issue(name, "worker");
            cmd.arg("--cert-file").arg(cert).arg("--key-file").arg(key);
        }
        Enrol::Join(token) => {
            cmd.arg("--join-token-file").arg(token);
        }
        Enrol::Kept => {}
    }
    cmd.env("PARAVOL_LOG", "info")
        .env("PARAVOL_HEARTBEAT_MS", "200")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap()
}

/// A TLS cluster: worker `w0` with an issued certificate, the others
/// joining with the join token.
pub fn start(name: &str, workers: usize, extra: &[&str]) -> (Cluster, Pki) {
    let dir = temp_dir(&format!("tls-{name}"));
    let pki = Pki::new(&dir);
    let port = free_port();
    let (c, url) = start_coordinator(&dir, &pki, port, extra);
    let token = pki.join_token();
    let workers = (0..workers)
        .map(|i| {
            let enrol = if i == 0 {
                Enrol::Issued
            } else {
                Enrol::Join(&token)
            };
            Some(start_worker(&dir, &url, &pki, &format!("w{i}"), enrol))
        })
        .collect();
    let cluster = Cluster {
        coordinator: Some(c),
        workers,
        url,
        port,
        dir,
    };
    (cluster, pki)
}

/// A TLS channel to `url` verified against the CA, presenting `identity`
/// (cert, key) when given; retried for at most 20 s.
pub async fn channel(url: &str, pki: &Pki, identity: Option<(PathBuf, PathBuf)>) -> Channel {
    let ca = std::fs::read_to_string(pki.ca()).unwrap();
    let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
    if let Some((c, k)) = identity {
        tls = tls.identity(Identity::from_pem(
            std::fs::read(c).unwrap(),
            std::fs::read(k).unwrap(),
        ));
    }
    let endpoint = Endpoint::from_shared(url.to_string())
        .unwrap()
        .tls_config(tls)
        .unwrap();
    let started = Instant::now();
    loop {
        match endpoint.connect().await {
            Ok(c) => return c,
            Err(e) => assert!(
                started.elapsed() < Duration::from_secs(20),
                "no TLS connection to {url}: {e:?}"
            ),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A coordinator client holding a user certificate.
pub async fn user_client(cluster: &Cluster, pki: &Pki) -> CoordinatorClient<Channel> {
    let user = pki.dir.join("tester.pem");
    if !user.exists() {
        pki.issue("tester", "user");
    }
    let id = (user, pki.dir.join("tester.key"));
    CoordinatorClient::new(channel(&cluster.url, pki, Some(id)).await)
        .max_decoding_message_size(paravol_proto::MAX_MESSAGE_BYTES)
}
