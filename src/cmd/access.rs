//! How a client command reaches the coordinator: the URL, TLS (the
//! cluster CA, optionally a user certificate) and the token, which every
//! call carries as `authorization: Bearer` metadata (reads need it unless
//! the coordinator opens them) and submit and cancel also in their field.
//!
//! Invariant: the token comes from `--token-file`, `--token` or
//! `PARAVOL_TOKEN`; `--help` never prints its value (`hide_env_values`)
//! and nothing here logs it.

use std::path::PathBuf;

use super::exit::{self, Code, Exit};
use anyhow::{Context, Result, bail};
use clap::Args;
use paravol_proto::pb::coordinator_client::CoordinatorClient;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

/// The coordinator client every command uses.
pub type Client = CoordinatorClient<InterceptedService<Channel, Bearer>>;

/// How to reach the coordinator (flags shared by the client commands).
#[derive(Debug, Clone, Args)]
pub struct ClientArgs {
    /// The coordinator's address (https:// with TLS; http:// only when it runs with --insecure).
    #[arg(
        long,
        env = "PARAVOL_COORDINATOR",
        default_value = "https://127.0.0.1:7700"
    )]
    pub coordinator: String,
    /// The token (submission or read token); prefer --token-file.
    #[arg(long, env = "PARAVOL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// A file holding the token.
    #[arg(long, env = "PARAVOL_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// The cluster CA certificate (PEM), to verify the coordinator.
    #[arg(long, env = "PARAVOL_CA")]
    pub ca: Option<PathBuf>,
    /// A user certificate (PEM, `paravol cert issue --role user`), instead of a token.
    #[arg(long, env = "PARAVOL_CERT", requires = "key")]
    pub cert: Option<PathBuf>,
    /// The user certificate's key (PEM).
    #[arg(long, env = "PARAVOL_KEY", requires = "cert")]
    pub key: Option<PathBuf>,
}

/// Everything needed to connect: what [`ClientArgs`] resolve to.
#[derive(Clone, Default)]
pub struct Access {
    /// The coordinator's URL.
    pub url: String,
    /// The cluster CA (PEM) for https.
    pub ca_pem: Option<String>,
    /// A user certificate and key (PEM).
    pub identity: Option<(String, String)>,
    /// The token.
    pub token: Option<String>,
}

impl std::fmt::Debug for Access {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Access")
            .field("url", &self.url)
            .field("tls", &self.ca_pem.is_some())
            .field("user_cert", &self.identity.is_some())
            .field("token", &self.token.as_ref().map(|_| "<secret>"))
            .finish()
    }
}

impl ClientArgs {
    /// Reads the files the flags name.
    pub fn access(&self) -> Result<Access> {
        let read = |p: &PathBuf| {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))
        };
        let token = match (&self.token_file, &self.token) {
            (Some(f), _) => Some(read(f)?.trim().to_string()),
            (None, t) => t.clone().filter(|t| !t.is_empty()),
        };
        let identity = match (&self.cert, &self.key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            _ => None,
        };
        let ca_pem = self.ca.as_ref().map(read).transpose()?;
        Ok(Access {
            // `host:port` is https with a CA, else http (an --insecure
            // coordinator).
            url: super::cluster::endpoint_url(&self.coordinator, ca_pem.is_some()),
            ca_pem,
            identity,
            token,
        })
    }
}

impl Access {
    /// The token for a request's `token` field ("" when none).
    pub fn token(&self) -> String {
        self.token.clone().unwrap_or_default()
    }
}

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Debug, Clone)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for Bearer {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

/// Connects to the coordinator.
pub async fn connect(access: &Access) -> Result<Client> {
    let url = &access.url;
    let mut endpoint = Endpoint::from_shared(url.clone())
        .with_context(|| format!("the coordinator address {url}"))?;
    if url.starts_with("https://") {
        let Some(ca) = &access.ca_pem else {
            bail!("{url} is TLS: pass --ca (the cluster CA certificate) or set PARAVOL_CA");
        };
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
        if let Some((cert, key)) = &access.identity {
            tls = tls.identity(Identity::from_pem(cert, key));
        }
        endpoint = endpoint
            .tls_config(tls)
            .context("the client's TLS configuration")?;
    }
    let channel = match endpoint.connect().await {
        Ok(c) => c,
        Err(e) => {
            return Err(Exit::new(
                Code::Unreachable,
                format!(
                    "cannot reach the coordinator at {url} ({})",
                    exit::root_cause(&e)
                ),
            )
            .hint(super::cluster::UNREACHABLE_HINT)
            .into());
        }
    };
    let bearer = match &access.token {
        Some(t) => Some(
            format!("Bearer {t}")
                .parse()
                .context("the token is not printable ASCII")?,
        ),
        None => None,
    };
    Ok(CoordinatorClient::with_interceptor(channel, Bearer(bearer))
        .max_decoding_message_size(paravol_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(paravol_proto::MAX_MESSAGE_BYTES))
}
