//! The cluster under hostile clients, with real processes and sockets
//! (issue 10, identity): mutual TLS on every link, a worker speaks only
//! for itself, joining needs the join token, tokens guard users and reads,
//! and frames rendered over TLS equal the single-process render.
#![allow(clippy::unwrap_used)]

mod support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use paravol_proto::pb;
use paravol_proto::pb::coordinator_client::CoordinatorClient;
use paravol_proto::pb::worker_client::WorkerClient;
use support::tls::{self, Enrol, Pki};
use support::{Cluster, expected_pngs, frames_of, paravol, run_job};
use tonic::transport::Channel;

fn spec(transport: &str) -> String {
    format!(
        r#"name = "tls {transport}"
[dataset]
scene = "capsid"
size = 32
[image]
width = 32
height = 32
[path]
kind = "orbit"
axis = "y"
start_deg = 10.0
step_deg = 9.0
frames = 3
distance = 2.4
elevation_deg = 15.0
[execution]
algorithm = "rayfront"
tile_size = 8
cell_size = 8
cache_per_worker = "1MiB"
transport = "{transport}"
"#
    )
}

async fn ready_workers(client: &mut CoordinatorClient<Channel>, n: usize) -> Vec<pb::WorkerInfo> {
    let started = Instant::now();
    loop {
        if let Ok(r) = client.list_workers(pb::ListWorkersRequest {}).await {
            let ready: Vec<_> = r
                .into_inner()
                .workers
                .into_iter()
                .filter(|w| w.ready)
                .collect();
            if ready.len() >= n {
                return ready;
            }
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "fewer than {n} workers came up"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Two workers (one with an issued certificate, one joined with the token)
/// render over TLS, on gRPC and on QUIC, exactly the single-process frames.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_over_mutual_tls_equal_the_single_process_render() {
    let (cluster, pki) = tls::start("frames", 2, &[]);
    let mut client = tls::user_client(&cluster, &pki).await;
    let workers = ready_workers(&mut client, 2).await;
    let mut names: Vec<_> = workers.iter().map(|w| w.name.clone()).collect();
    names.sort();
    assert_eq!(names, ["w0", "w1"], "names come from the certificates");
    assert!(
        cluster.dir.join("state-w1/worker.pem").exists(),
        "the joined worker keeps its certificate"
    );
    for transport in ["grpc", "quic"] {
        let text = spec(transport);
        let want = expected_pngs(&text, &cluster.dir);
        let (job, end) = run_job(&mut client, &text).await;
        assert_eq!(end.state, "finished", "{transport}: {}", end.message);
        let got = frames_of(&mut client, job, want.len()).await;
        assert!(
            got == want,
            "{transport}: frames over TLS differ from the single-process render"
        );
    }
}

/// Without a certificate a client can neither register, heartbeat, send
/// tiles, nor reach a worker's cell service (gRPC or QUIC); a user
/// certificate cannot send peer messages either.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_without_a_certificate_cannot_register_send_tiles_or_peer_messages() {
    let (cluster, pki) = tls::start("nocert", 1, &[]);
    let mut user = tls::user_client(&cluster, &pki).await;
    let w0 = ready_workers(&mut user, 1).await.remove(0);
    let mut anon = CoordinatorClient::new(tls::channel(&cluster.url, &pki, None).await);
    let hello = pb::RegisterRequest {
        name: "rogue".into(),
        grpc_addr: "127.0.0.1:1".into(),
        quic_addr: "127.0.0.1:1".into(),
        quic_cert: vec![],
        threads: 1,
        version: env!("CARGO_PKG_VERSION").into(),
    };
    let e = anon.register(hello.clone()).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e:?}");
    let e = anon
        .heartbeat(pb::HeartbeatRequest {
            worker_id: w0.worker_id,
            incarnation: 1,
            incarnation_hi: 0,
            counters: None,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated);
    let tile = pb::TileResult {
        job_id: 1,
        epoch: 1,
        worker_id: w0.worker_id,
        incarnation: 1,
        incarnation_hi: 0,
        frame: 0,
        tile: 0,
        stripes: false,
        pixels_zstd: vec![0; 16],
    };
    let e = anon
        .submit_tiles(tokio_stream::iter(vec![tile]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated);
    // Plain text to the TLS port gets nowhere.
    let plain = cluster.url.replace("https://", "http://");
    if let Ok(mut c) = CoordinatorClient::connect(plain).await {
        assert!(c.register(hello).await.is_err());
    }
    // The worker's gRPC cell service: no certificate, then a user's.
    let peer = pb::PeerMessage::default();
    let cell_url = format!("https://{}", w0.grpc_addr);
    for identity in [None, Some(pki.issue("mallory", "user"))] {
        let ca = std::fs::read_to_string(pki.ca()).unwrap();
        let mut cfg = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(ca))
            .domain_name("w0");
        if let Some((c, k)) = &identity {
            cfg = cfg.identity(tonic::transport::Identity::from_pem(
                std::fs::read(c).unwrap(),
                std::fs::read(k).unwrap(),
            ));
        }
        let endpoint = tonic::transport::Endpoint::from_shared(cell_url.clone())
            .unwrap()
            .tls_config(cfg)
            .unwrap();
        let sent = match endpoint.connect().await {
            Err(_) => None,
            Ok(ch) => Some(
                WorkerClient::new(ch)
                    .cells(tokio_stream::iter(vec![peer.clone()]))
                    .await,
            ),
        };
        assert!(
            !matches!(sent, Some(Ok(_))),
            "a peer message without a worker certificate was accepted ({identity:?})"
        );
    }
    // The worker's QUIC endpoint: no certificate, then a user's.
    let quic: std::net::SocketAddr = w0.quic_addr.parse().unwrap();
    let ca = std::fs::read_to_string(pki.ca()).unwrap();
    let user_cert = pki.issue("eve", "user");
    for identity in [None, Some(user_cert)] {
        assert!(
            !quic_peer_accepted(quic, &ca, identity).await,
            "a QUIC connection without a worker certificate was accepted"
        );
    }
    drop(cluster);
}

/// Whether the worker's QUIC endpoint at `addr` keeps a connection from a
/// client with `identity` (cert, key) open long enough to take a stream.
async fn quic_peer_accepted(
    addr: std::net::SocketAddr,
    ca_pem: &str,
    identity: Option<(std::path::PathBuf, std::path::PathBuf)>,
) -> bool {
    use rustls::pki_types::pem::PemObject;
    let mut roots = rustls::RootCertStore::empty();
    for c in rustls::pki_types::CertificateDer::pem_slice_iter(ca_pem.as_bytes()) {
        roots.add(c.unwrap()).unwrap();
    }
    let builder = rustls::ClientConfig::builder_with_provider(paravol_daemon::tls::provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .unwrap()
        .with_root_certificates(roots);
    let config = match identity {
        None => builder.with_no_client_auth(),
        Some((c, k)) => {
            let chain = rustls::pki_types::CertificateDer::pem_file_iter(c)
                .unwrap()
                .map(|c| c.unwrap())
                .collect();
            let key = rustls::pki_types::PrivateKeyDer::from_pem_file(k).unwrap();
            builder.with_client_auth_cert(chain, key).unwrap()
        }
    };
    let crypto = quinn::crypto::rustls::QuicClientConfig::try_from(config).unwrap();
    let client = quinn::ClientConfig::new(Arc::new(crypto));
    let endpoint = quinn::Endpoint::client("127.0.0.1:0".parse().unwrap()).unwrap();
    let Ok(connecting) = endpoint.connect_with(client, addr, "w0") else {
        return false;
    };
    let Ok(Ok(conn)) = tokio::time::timeout(Duration::from_secs(5), connecting).await else {
        return false;
    };
    // TLS 1.3 refuses a client certificate after the client finished: the
    // connection is closed at once.
    if let Ok(mut s) = conn.open_uni().await {
        let _ = s.write_all(&[0, 0, 0, 0]).await;
        let _ = s.finish();
    }
    tokio::time::timeout(Duration::from_secs(3), conn.closed())
        .await
        .is_err()
}

/// A worker certificate registers only as itself: it cannot heartbeat,
/// leave, take the assignments of, or send tiles for another worker id.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_certificate_cannot_speak_for_another_worker() {
    let (cluster, pki) = tls::start("impostor", 1, &[]);
    let mut user = tls::user_client(&cluster, &pki).await;
    let w0 = ready_workers(&mut user, 1).await.remove(0);
    let rogue_id = pki.issue("rogue", "worker");
    let mut rogue = CoordinatorClient::new(tls::channel(&cluster.url, &pki, Some(rogue_id)).await);
    let me = rogue
        .register(pb::RegisterRequest {
            name: "pretends-to-be-w0".into(),
            grpc_addr: "127.0.0.1:1".into(),
            quic_addr: "127.0.0.1:1".into(),
            quic_cert: vec![1, 2, 3],
            threads: 1,
            version: env!("CARGO_PKG_VERSION").into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_ne!(me.worker_id, w0.worker_id);
    // Its own registration works (the checks are not a blanket refusal).
    let own = rogue
        .heartbeat(pb::HeartbeatRequest {
            worker_id: me.worker_id,
            incarnation: me.incarnation,
            incarnation_hi: me.incarnation_hi,
            counters: None,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(own.ok);
    let denied = |e: tonic::Status| assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
    denied(
        rogue
            .heartbeat(pb::HeartbeatRequest {
                worker_id: w0.worker_id,
                incarnation: 1,
                incarnation_hi: 0,
                counters: None,
            })
            .await
            .unwrap_err(),
    );
    for incarnation in 0..4 {
        denied(
            rogue
                .leave(pb::LeaveRequest {
                    worker_id: w0.worker_id,
                    incarnation,
                    incarnation_hi: 0,
                    ..Default::default()
                })
                .await
                .unwrap_err(),
        );
    }
    denied(
        rogue
            .assignments(pb::AssignmentsRequest {
                worker_id: w0.worker_id,
                incarnation: 1,
                incarnation_hi: 0,
            })
            .await
            .unwrap_err(),
    );
    let tile = pb::TileResult {
        job_id: 1,
        epoch: 1,
        worker_id: w0.worker_id,
        incarnation: 1,
        incarnation_hi: 0,
        frame: 0,
        tile: 0,
        stripes: false,
        pixels_zstd: vec![0; 16],
    };
    let reply = rogue
        .submit_tiles(tokio_stream::iter(vec![tile]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((reply.accepted, reply.refused), (0, 1));
    // The coordinator took the name from the certificate, and w0 is still there.
    let list = user
        .list_workers(pb::ListWorkersRequest {})
        .await
        .unwrap()
        .into_inner()
        .workers;
    assert!(
        list.iter()
            .any(|w| w.worker_id == w0.worker_id && w.name == "w0")
    );
    assert!(
        list.iter()
            .any(|w| w.worker_id == me.worker_id && w.name == "rogue")
    );
    assert!(cluster.log("coordinator-0.log").contains("refused"));
}

/// A wrong join token is refused (the worker exits saying so); the right
/// one gets a certificate kept in the state directory, used by later starts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_join_token_bootstraps_a_worker_and_a_wrong_token_is_refused() {
    let (mut cluster, pki) = tls::start("join", 0, &[]);
    let wrong = cluster.dir.join("wrong_token");
    std::fs::write(&wrong, "not-the-join-token-at-all\n").unwrap();
    let mut bad = tls::start_worker(&cluster.dir, &cluster.url, &pki, "w5", Enrol::Join(&wrong));
    let status = wait_exit(&mut bad, Duration::from_secs(30));
    assert!(!status.success());
    let log = cluster.log("worker-w5.log");
    assert!(log.contains("join token is wrong"), "{log}");
    assert!(!cluster.dir.join("state-w5/worker.pem").exists());
    // The right token.
    let good = tls::start_worker(
        &cluster.dir,
        &cluster.url,
        &pki,
        "w5",
        Enrol::Join(&pki.join_token()),
    );
    cluster.workers.push(Some(good));
    let mut user = tls::user_client(&cluster, &pki).await;
    let first = ready_workers(&mut user, 1).await.remove(0);
    assert_eq!(first.name, "w5");
    let cert = cluster.dir.join("state-w5/worker.pem");
    assert!(cert.exists());
    // A later start without any token uses the kept certificate.
    let mut old = cluster.workers.pop().unwrap().unwrap();
    old.kill().unwrap();
    old.wait().unwrap();
    let again = tls::start_worker(&cluster.dir, &cluster.url, &pki, "w5", Enrol::Kept);
    cluster.workers.push(Some(again));
    let started = Instant::now();
    loop {
        let list = user
            .list_workers(pb::ListWorkersRequest {})
            .await
            .unwrap()
            .into_inner()
            .workers;
        if list
            .iter()
            .any(|w| w.ready && w.worker_id != first.worker_id && w.name == "w5")
        {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the restarted worker never registered"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn wait_exit(child: &mut std::process::Child, limit: Duration) -> std::process::ExitStatus {
    let started = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        assert!(started.elapsed() < limit, "the process did not exit");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Submissions need the submission token (or a user certificate), reads
/// the read token; the CLI reads tokens from files and never shows them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn users_need_tokens_or_certificates_and_tokens_are_never_echoed() {
    let dir = support::temp_dir("tls-tokens");
    let pki = Pki::new(&dir);
    std::fs::write(dir.join("submit"), "submit-token-abcdefgh\n").unwrap();
    std::fs::write(dir.join("read"), "read-token-12345678\n").unwrap();
    let (c, url) = tls::start_coordinator(
        &dir,
        &pki,
        support::free_port(),
        &[
            "--token-file",
            dir.join("submit").to_str().unwrap(),
            "--read-token-file",
            dir.join("read").to_str().unwrap(),
        ],
    );
    let cluster = Cluster {
        coordinator: Some(c),
        workers: Vec::new(),
        url: url.clone(),
        port: 0,
        dir: dir.clone(),
    };
    let mut anon = CoordinatorClient::new(tls::channel(&url, &pki, None).await);
    let e = anon.list_jobs(pb::ListJobsRequest {}).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated);
    // The chunked download is a read too: refused without a token.
    let Err(e) = anon
        .fetch_file_chunks(pb::FetchFileRequest {
            job_id: 1,
            name: "animation.gif".into(),
        })
        .await
    else {
        panic!("an anonymous chunked fetch was answered");
    };
    assert_eq!(e.code(), tonic::Code::Unauthenticated);
    let bearer = |t: &str, m: pb::ListJobsRequest| {
        let mut r = tonic::Request::new(m);
        r.metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
        r
    };
    assert!(
        anon.list_jobs(bearer("read-token-12345678", pb::ListJobsRequest {}))
            .await
            .is_ok()
    );
    assert!(
        anon.list_jobs(bearer("read-token-12345679", pb::ListJobsRequest {}))
            .await
            .is_err()
    );
    let submit = |token: &str| pb::SubmitJobRequest {
        spec_toml: "not = [valid".into(),
        token: token.into(),
    };
    // The read token does not submit; the submission token passes the gate
    // (and the broken spec is then refused as such).
    let e = anon
        .submit_job(submit("read-token-12345678"))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated);
    let e = anon
        .submit_job(submit("submit-token-abcdefgh"))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    // A user certificate submits without a token.
    let mut user = tls::user_client(&cluster, &pki).await;
    let e = user.submit_job(submit("")).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    // The CLI: a token file works, no token is refused with a hint.
    let ca = pki.ca();
    let base = [
        "jobs",
        "--coordinator",
        url.as_str(),
        "--ca",
        ca.to_str().unwrap(),
    ];
    let read = dir.join("read");
    let ok = paravol(&[&base[..], &["--token-file", read.to_str().unwrap()][..]].concat());
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let no = paravol(&base);
    assert!(!no.status.success());
    assert!(String::from_utf8_lossy(&no.stderr).contains("--token-file"));
    // --help never prints the token's value.
    let help = std::process::Command::new(support::exe())
        .args(["jobs", "--help"])
        .env("PARAVOL_TOKEN", "very-secret-token-value")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&help.stdout);
    assert!(text.contains("--token"), "{text}");
    assert!(!text.contains("very-secret-token-value"), "{text}");
    drop(cluster);
}

/// Plain text is refused on a non-loopback address.
#[test]
fn insecure_is_refused_off_loopback() {
    let dir = support::temp_dir("insecure-remote");
    let out = paravol(&[
        "coordinator",
        "--insecure",
        "--listen",
        "0.0.0.0:0",
        "--state-dir",
        dir.join("s").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a loopback address"));
    // And TLS without certificates says what is missing.
    let out = paravol(&["coordinator", "--listen", "127.0.0.1:0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("ca_file"));
}

/// i10: join attempts are rate limited per source address before the token
/// is even looked at: the first five from 127.0.0.1 are judged (a wrong
/// token is refused as such), the next are refused as over the limit with
/// a retry time, and the bucket refills (one more after 2 s).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn i10_join_attempts_over_the_rate_limit_are_refused_and_the_limit_refills() {
    let (cluster, pki) = tls::start("join-limit", 0, &[]);
    let mut anonymous = CoordinatorClient::new(tls::channel(&cluster.url, &pki, None).await);
    let attempt = |token: &str| pb::JoinClusterRequest {
        token: token.into(),
        name: "guess".into(),
        csr_der: Vec::new(),
    };
    let mut codes = Vec::new();
    for i in 0..8 {
        let e = anonymous
            .join_cluster(attempt(&format!("guess-{i}")))
            .await
            .unwrap_err();
        codes.push((e.code(), e.message().to_string()));
    }
    for (code, message) in &codes[..5] {
        assert_eq!(*code, tonic::Code::Unauthenticated, "{message}");
    }
    for (code, message) in &codes[5..] {
        assert_eq!(*code, tonic::Code::ResourceExhausted, "{message}");
        assert!(
            message.contains("too many attempts from this address")
                && message.contains("try again in"),
            "{message}"
        );
    }
    // Even the right token waits for the bucket: no guessing around it.
    let e = anonymous
        .join_cluster(attempt(tls::JOIN_TOKEN))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e}");
    // 0.5 attempts per second refill: after 2.2 s one attempt is judged.
    tokio::time::sleep(Duration::from_millis(2200)).await;
    let e = anonymous
        .join_cluster(attempt("guess-again"))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");
    let log = cluster.log("coordinator-0.log");
    assert!(log.contains("over the rate limit"), "{log}");
}

/// A worker that joins with only the CA's hash (`--ca-cert-hash`, as
/// kubeadm's discovery hash) and the join token.
fn pinned_worker(cluster: &Cluster, pki: &Pki, name: &str, pin: &str) -> std::process::Child {
    let dir = &cluster.dir;
    let log = std::fs::File::create(dir.join(format!("worker-{name}.log"))).unwrap();
    std::process::Command::new(support::exe())
        .args([
            "worker",
            "--listen-grpc",
            "127.0.0.1:0",
            "--listen-quic",
            "127.0.0.1:0",
        ])
        .args([
            "--threads",
            "1",
            "--coordinator",
            &cluster.url,
            "--name",
            name,
        ])
        .args(["--ca-cert-hash", pin])
        .arg("--join-token-file")
        .arg(pki.join_token())
        .arg("--data-root")
        .arg(dir)
        .arg("--state-dir")
        .arg(dir.join(format!("state-{name}")))
        .env("PARAVOL_LOG", "info")
        .env("PARAVOL_HEARTBEAT_MS", "200")
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap()
}

/// i10: `paravol cert hash` prints the CA's pin; a worker given only the
/// pin and the join token finds the CA in the coordinator's chain, keeps
/// it and joins; a worker with a wrong pin stops naming both hashes and
/// never sends its join token (no certificate is issued to it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn i10_a_worker_joins_by_the_ca_hash_and_a_wrong_hash_is_refused() {
    let (mut cluster, pki) = tls::start("ca-pin", 0, &[]);
    let out = paravol(&["cert", "hash", "--ca", pki.dir.to_str().unwrap()]);
    assert!(out.status.success());
    let pin = String::from_utf8(out.stdout).unwrap().trim().to_string();
    assert!(
        pin.starts_with("sha256:") && pin.len() == "sha256:".len() + 64,
        "{pin}"
    );

    let wrong = format!("sha256:{}", "0".repeat(64));
    let mut bad = pinned_worker(&cluster, &pki, "w8", &wrong);
    let status = wait_exit(&mut bad, Duration::from_secs(30));
    assert!(!status.success());
    let log = cluster.log("worker-w8.log");
    assert!(log.contains(&wrong) && log.contains("refus"), "{log}");
    assert!(!cluster.dir.join("state-w8/worker.pem").exists());
    assert!(!cluster.dir.join("state-w8/ca.pem").exists());
    let coordinator = cluster.log("coordinator-0.log");
    assert!(
        !coordinator.contains("certificate issued"),
        "a worker with a wrong pin was issued a certificate:\n{coordinator}"
    );

    let good = pinned_worker(&cluster, &pki, "w9", &pin);
    cluster.workers.push(Some(good));
    let mut user = tls::user_client(&cluster, &pki).await;
    let joined = ready_workers(&mut user, 1).await.remove(0);
    assert_eq!(joined.name, "w9");
    let kept = std::fs::read_to_string(cluster.dir.join("state-w9/ca.pem")).unwrap();
    let ca = std::fs::read_to_string(pki.ca()).unwrap();
    assert_eq!(
        paravol_daemon::pin::CaPin::of_pem(&kept).unwrap(),
        paravol_daemon::pin::CaPin::of_pem(&ca).unwrap()
    );
    assert!(cluster.dir.join("state-w9/worker.pem").exists());
}
