//! A hostile client for the container fault suite (deploy/docker/faults.sh,
//! scenario `rogue`): it holds the cluster CA's public certificate (so it
//! can verify the servers it talks to) but no certificate of its own, and
//! tries what a rogue on the network would: register as a worker, renew a
//! guessed lease, send forged tiles, leave in another worker's name, join
//! with a guessed token, and send peer messages to a worker's cell service
//! (over TLS without a client certificate, and in plain text).
//!
//! Every attempt is printed on one line, `refused <what>: <why>` or
//! `ACCEPTED <what>`; the exit status is the number of attempts accepted
//! (0 when the cluster refused everything).
//!
//!   rogue --coordinator https://10.0.0.1:7700 --ca ca.pem --worker 10.0.0.2:7701 [--name NAME]
// A probe program: it prints its findings and fails loudly.
#![allow(clippy::print_stdout, clippy::unwrap_used, clippy::print_stderr)]

use std::time::Duration;

use paravol_proto::pb;
use paravol_proto::pb::coordinator_client::CoordinatorClient;
use paravol_proto::pb::worker_client::WorkerClient;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};

struct Args {
    coordinator: String,
    ca: String,
    worker: String,
    name: String,
}

fn args() -> Args {
    let mut a = Args {
        coordinator: String::new(),
        ca: String::new(),
        worker: String::new(),
        name: "coordinator".into(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let v = it.next().unwrap_or_default();
        match k.as_str() {
            "--coordinator" => a.coordinator = v,
            "--ca" => a.ca = v,
            "--worker" => a.worker = v,
            "--name" => a.name = v,
            _ => {
                eprintln!("rogue: unknown argument {k}");
                std::process::exit(64);
            }
        }
    }
    if a.coordinator.is_empty() || a.ca.is_empty() || a.worker.is_empty() {
        eprintln!("usage: rogue --coordinator URL --ca CA.pem --worker HOST:PORT [--name CN]");
        std::process::exit(64);
    }
    a
}

/// Counts the attempts that got through.
#[derive(Default)]
struct Tally {
    accepted: u32,
}

impl Tally {
    fn check<T: std::fmt::Debug>(&mut self, what: &str, r: Result<T, String>) {
        match r {
            Ok(v) => {
                self.accepted += 1;
                println!("ACCEPTED {what}: {v:?}");
            }
            Err(e) => println!("refused {what}: {}", e.replace('\n', " ")),
        }
    }
}

fn status(s: tonic::Status) -> String {
    format!("{:?}: {}", s.code(), s.message())
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let a = args();
    let ca = std::fs::read(&a.ca).unwrap();
    let tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&ca))
        .domain_name(a.name.clone());
    let channel = Endpoint::from_shared(a.coordinator.clone())
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect_timeout(Duration::from_secs(5))
        .timeout(Duration::from_secs(5))
        .connect()
        .await
        .unwrap_or_else(|e| {
            eprintln!("rogue: cannot reach the coordinator over TLS: {e}");
            std::process::exit(65);
        });
    let mut c = CoordinatorClient::new(channel);
    let mut t = Tally::default();

    let r = c
        .register(pb::RegisterRequest {
            name: "rogue".into(),
            grpc_addr: "10.9.9.9:7701".into(),
            quic_addr: "10.9.9.9:7702".into(),
            quic_cert: Vec::new(),
            threads: 64,
            version: env!("CARGO_PKG_VERSION").into(),
        })
        .await
        .map(|r| r.into_inner().worker_id)
        .map_err(status);
    t.check("register", r);

    let r = c
        .heartbeat(pb::HeartbeatRequest {
            worker_id: 1,
            incarnation: 2,
            counters: None,
            incarnation_hi: 0,
        })
        .await
        .map(|r| r.into_inner().ok)
        .map_err(status);
    t.check(
        "heartbeat as worker 1",
        r.and_then(|ok| if ok { Ok(ok) } else { Err("ok = false".into()) }),
    );

    // Forged tiles: white pixels for job 1, every early epoch and worker.
    let white: Vec<u8> = [1.0f32; 4]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .cycle()
        .take(16 * 16 * 16)
        .collect();
    let pixels = zstd::bulk::compress(&white, 1).unwrap();
    let tiles: Vec<pb::TileResult> = (1..=4u32)
        .flat_map(|w| {
            let pixels = pixels.clone();
            (1..=4u64).map(move |epoch| pb::TileResult {
                job_id: 1,
                epoch,
                worker_id: w,
                incarnation: 1,
                frame: 0,
                tile: 0,
                stripes: false,
                pixels_zstd: pixels.clone(),
                incarnation_hi: 0,
            })
        })
        .collect();
    let n = tiles.len();
    let r = c
        .submit_tiles(tokio_stream::iter(tiles))
        .await
        .map(|r| r.into_inner())
        .map_err(status)
        .and_then(|r| {
            if r.accepted > 0 {
                Ok(format!("{} of {n} tiles accepted", r.accepted))
            } else {
                Err(format!("0 of {n} tiles accepted, {} refused", r.refused))
            }
        });
    t.check("forged tiles", r);

    let r = c
        .leave(pb::LeaveRequest {
            worker_id: 1,
            incarnation: 2,
            ..Default::default()
        })
        .await
        .map(|r| r.into_inner().ok)
        .map_err(status)
        .and_then(|ok| if ok { Ok(ok) } else { Err("ok = false".into()) });
    t.check("leave as worker 1", r);

    let r = c
        .join_cluster(pb::JoinClusterRequest {
            token: "guessed-join-token".into(),
            name: "rogue".into(),
            csr_der: vec![0x30, 0x03, 0x02, 0x01, 0x00],
        })
        .await
        .map(|_| "a certificate")
        .map_err(status);
    t.check("join with a guessed token", r);

    // Peer messages to a worker's cell service: TLS without a client
    // certificate, then plain text.
    let rqst = || pb::PeerMessage {
        job_id: 1,
        epoch: 1,
        from: 1,
        msg: Some(pb::peer_message::Msg::Rqst(pb::Rqst {
            cell: 0,
            requester: 1,
            tracked: true,
        })),
    };
    let worker_tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&ca));
    let r = async {
        let channel = Endpoint::from_shared(format!("https://{}", a.worker))
            .map_err(|e| e.to_string())?
            .tls_config(worker_tls)
            .map_err(|e| e.to_string())?
            .connect_timeout(Duration::from_secs(5))
            .timeout(Duration::from_secs(5))
            .connect()
            .await
            .map_err(|e| format!("{e:?}"))?;
        WorkerClient::new(channel)
            .cells(tokio_stream::iter(vec![rqst(), rqst()]))
            .await
            .map(|r| r.into_inner().received)
            .map_err(status)
    }
    .await;
    t.check("peer messages over TLS without a certificate", r);
    let r = async {
        let channel = Endpoint::from_shared(format!("http://{}", a.worker))
            .map_err(|e| e.to_string())?
            .connect_timeout(Duration::from_secs(5))
            .timeout(Duration::from_secs(5))
            .connect()
            .await
            .map_err(|e| format!("{e:?}"))?;
        WorkerClient::new(channel)
            .cells(tokio_stream::iter(vec![rqst(), rqst()]))
            .await
            .map(|r| r.into_inner().received)
            .map_err(status)
    }
    .await;
    t.check("peer messages in plain text", r);
    println!("rogue: {} attempts accepted", t.accepted);
    std::process::exit(t.accepted as i32);
}
