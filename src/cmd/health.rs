//! `paravol health ADDR`: asks a coordinator or worker the standard gRPC
//! health question (`grpc.health.v1.Health/Check`) and exits 0 only when
//! the answer is SERVING. Docker's HEALTHCHECK and scripts use it.
//!
//! Invariants:
//! - exactly one line of output (text, or one JSON object with `--json`);
//! - exit 0 for SERVING, 7 for any other answer (NOT_SERVING, an unknown
//!   service, no health service), 4 when the address does not answer
//!   within the timeout (see [`super::exit`]).

use std::time::Duration;

use anyhow::Result;
use clap::Args;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

use super::cluster::endpoint_url;
use super::exit::{Code, Exit};
use crate::output;

/// Arguments of `paravol health`.
#[derive(Debug, Args)]
pub struct HealthArgs {
    /// The daemon's gRPC address: the coordinator's API or a worker's gRPC
    /// cell service (`host:port`, `http://host:port` or `https://host:port`).
    #[arg(env = "PARAVOL_HEALTH_ADDR")]
    pub addr: String,
    /// The service to ask about ("" is the whole server; the coordinator's
    /// API is paravol.v1.Coordinator, a worker's paravol.v1.Worker).
    #[arg(long, default_value = "")]
    pub service: String,
    /// Seconds to wait for an answer.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// The cluster CA (PEM): ask over TLS (`host:port` then means https).
    #[arg(long, env = "PARAVOL_CA")]
    pub ca: Option<std::path::PathBuf>,
    /// A client certificate (PEM), for a worker's cell-service port, which
    /// takes only worker certificates.
    #[arg(long, env = "PARAVOL_CERT", requires = "key")]
    pub cert: Option<std::path::PathBuf>,
    /// The client certificate's key (PEM).
    #[arg(long, env = "PARAVOL_KEY", requires = "cert")]
    pub key: Option<std::path::PathBuf>,
}

/// The TLS settings of a check: the CA, and a client identity.
#[derive(Default)]
struct Tls {
    ca: Option<String>,
    identity: Option<(String, String)>,
}

impl HealthArgs {
    fn tls(&self) -> Result<Tls> {
        let read = |p: &std::path::PathBuf| {
            std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display()))
        };
        Ok(Tls {
            ca: self.ca.as_ref().map(read).transpose()?,
            identity: match (&self.cert, &self.key) {
                (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
                _ => None,
            },
        })
    }
}

/// What the daemon said.
#[derive(Debug)]
enum Answer {
    Status(ServingStatus),
    Refused(String),
    Unreachable(String),
}

async fn ask(url: &str, tls: &Tls, service: &str, timeout: Duration) -> Answer {
    let mut endpoint = match tonic::transport::Endpoint::from_shared(url.to_string()) {
        Ok(e) => e.connect_timeout(timeout).timeout(timeout),
        Err(e) => return Answer::Unreachable(format!("bad address: {e}")),
    };
    if url.starts_with("https://") {
        use tonic::transport::{Certificate, ClientTlsConfig, Identity};
        let mut config = ClientTlsConfig::new();
        match &tls.ca {
            Some(ca) => config = config.ca_certificate(Certificate::from_pem(ca)),
            None => return Answer::Refused("an https address needs --ca".into()),
        }
        if let Some((cert, key)) = &tls.identity {
            config = config.identity(Identity::from_pem(cert, key));
        }
        endpoint = match endpoint.tls_config(config) {
            Ok(e) => e,
            Err(e) => return Answer::Refused(format!("TLS configuration: {e}")),
        };
    }
    let channel = match tokio::time::timeout(timeout, endpoint.connect()).await {
        Ok(Ok(c)) => c,
        Ok(Err(e)) => return Answer::Unreachable(super::exit::root_cause(&e)),
        Err(_) => return Answer::Unreachable(format!("no answer within {timeout:?}")),
    };
    let request = HealthCheckRequest {
        service: service.to_string(),
    };
    match HealthClient::new(channel).check(request).await {
        Ok(r) => Answer::Status(r.into_inner().status()),
        Err(s) if s.code() == tonic::Code::Unavailable => Answer::Unreachable(s.message().into()),
        Err(s) if s.code() == tonic::Code::DeadlineExceeded => {
            Answer::Unreachable(format!("no answer within {timeout:?}"))
        }
        Err(s) if s.code() == tonic::Code::NotFound => {
            Answer::Refused(format!("unknown service {service:?}"))
        }
        Err(s) if s.code() == tonic::Code::Unimplemented => {
            Answer::Refused("it has no gRPC health service".into())
        }
        Err(s) => Answer::Refused(format!("{}: {}", s.code(), s.message())),
    }
}

/// Runs `paravol health`.
pub fn run(args: &HealthArgs) -> Result<()> {
    let tls = args.tls()?;
    let url = endpoint_url(&args.addr, tls.ca.is_some());
    let timeout = Duration::from_secs_f64(args.timeout.clamp(0.05, 3600.0));
    let answer = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(ask(&url, &tls, &args.service, timeout));
    let (status, detail, code) = match &answer {
        Answer::Status(ServingStatus::Serving) => ("SERVING", String::new(), None),
        Answer::Status(s) => (s.as_str_name(), String::new(), Some(Code::NotServing)),
        Answer::Refused(m) => ("UNKNOWN", m.clone(), Some(Code::NotServing)),
        Answer::Unreachable(m) => ("UNREACHABLE", m.clone(), Some(Code::Unreachable)),
    };
    let what = if args.service.is_empty() {
        url.clone()
    } else {
        format!("{url} ({})", args.service)
    };
    let text = if detail.is_empty() {
        format!("{what}: {status}")
    } else {
        format!("{what}: {status}: {detail}")
    };
    if args.json {
        output::line(&serde_json::to_string(&serde_json::json!({
            "addr": url, "service": args.service, "status": status, "detail": detail,
        }))?);
    } else if code.is_none() {
        output::line(&text);
    }
    match code {
        None => Ok(()),
        // With --json the object said it all; the error line repeats it
        // on stderr for humans.
        Some(code) => Err(Exit::new(code, text).into()),
    }
}
