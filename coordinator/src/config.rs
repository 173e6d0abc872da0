//! The coordinator's configuration: a TOML file, then `PARAVOL_*`
//! environment variables (crate `config`), checked before anything starts.
//!
//! Invariant: `load` reads the environment only through the map it is
//! given, so tests pass their own map.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use paravol_daemon::secret::{self, Secret};
use paravol_daemon::tls::{Ca, NodeTls};

use paravol_common::units::ByteSize;
use serde::Deserialize;

use crate::service::Policy;

/// The fields `PARAVOL_*` variables may set.
const FIELDS: &[&str] = &[
    "listen",
    "listen_http",
    "data_root",
    "state_dir",
    "lease_ms",
    "token",
    "read_token",
    "progress_timeout_ms",
    "max_failed_epochs",
    "blocklist_after",
    "assembly_memory",
    "insecure",
    "allow_insecure_remote",
    "ca_file",
    "ca_key_file",
    "cert_file",
    "key_file",
    "token_file",
    "read_token_file",
    "join_token_file",
    "open_reads",
];

pub use paravol_daemon::config::ConfigError;
use paravol_daemon::config::{Layered, Source};

/// The coordinator's settings with their defaults.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CoordinatorConfig {
    /// Where the gRPC API listens.
    pub listen: String,
    /// Directory holding bricked stores; job paths must stay inside it.
    pub data_root: PathBuf,
    /// Directory for the job database and the jobs' frames.
    pub state_dir: PathBuf,
    /// A worker silent this long is lost (ms).
    pub lease_ms: u64,
    /// Token that submissions and cancellations must carry (none: open).
    pub token: Option<String>,
    /// Where the web dashboard and `/metrics` listen (none: not served).
    pub listen_http: Option<String>,
    /// Token the dashboard's pages, JSON and `/metrics` need (none: reads
    /// are open, as the read RPCs are); the submission token is accepted
    /// for reads too.
    pub read_token: Option<String>,
    /// A member of an epoch that still owes tiles and delivers none for
    /// this long (ms) is dropped from the epoch (the progress watchdog).
    pub progress_timeout_ms: u64,
    /// A job fails after this many failed epochs (a member dropped by the
    /// watchdog or reporting that it cannot run the epoch).
    pub max_failed_epochs: u32,
    /// A worker that failed a job this many times gets no more epochs of
    /// it (the blocklist).
    pub blocklist_after: u32,
    /// Memory for assembling frames ("1GiB"); a job whose frames in flight
    /// need more is refused at submission.
    pub assembly_memory: ByteSize,
    /// Plain text, no certificates: for loopback experiments only (refused
    /// on a non-loopback address unless `allow_insecure_remote`).
    pub insecure: bool,
    /// Accept `insecure` on a non-loopback address (loudly warned).
    pub allow_insecure_remote: bool,
    /// The cluster CA certificate (PEM); clients are verified against it.
    pub ca_file: Option<PathBuf>,
    /// The CA's key: lets the coordinator sign the certificates of workers
    /// that join with the join token (none: joining is off).
    pub ca_key_file: Option<PathBuf>,
    /// The coordinator's certificate (PEM, role coordinator).
    pub cert_file: Option<PathBuf>,
    /// The coordinator's private key (PEM).
    pub key_file: Option<PathBuf>,
    /// File holding the submission token (else the systemd credential
    /// `token`, else `token`).
    pub token_file: Option<PathBuf>,
    /// File holding the read token (else the credential `read_token`).
    pub read_token_file: Option<PathBuf>,
    /// File holding the join token (else the credential `join_token`).
    pub join_token_file: Option<PathBuf>,
    /// Reads (list, watch, fetch, workers, the dashboard) need no token.
    pub open_reads: bool,
}

impl Default for CoordinatorConfig {
    fn default() -> CoordinatorConfig {
        CoordinatorConfig {
            listen: "127.0.0.1:7700".into(),
            data_root: PathBuf::from("."),
            state_dir: PathBuf::from("paravol-state"),
            lease_ms: 3000,
            token: None,
            listen_http: None,
            read_token: None,
            progress_timeout_ms: 60_000,
            max_failed_epochs: 5,
            blocklist_after: 2,
            assembly_memory: ByteSize(1 << 30),
            insecure: false,
            allow_insecure_remote: false,
            ca_file: None,
            ca_key_file: None,
            cert_file: None,
            key_file: None,
            token_file: None,
            read_token_file: None,
            join_token_file: None,
            open_reads: false,
        }
    }
}

/// The checked configuration.
#[derive(Debug, Clone)]
pub struct Settings {
    /// As configured.
    pub config: CoordinatorConfig,
    /// Parsed listen address.
    pub listen: SocketAddr,
    /// Parsed dashboard address.
    pub listen_http: Option<SocketAddr>,
    /// The tokens, read from their files or credentials.
    pub secrets: Secrets,
    /// The coordinator's TLS identity (none: `insecure`).
    pub tls: Option<NodeTls>,
    /// The CA that signs joining workers (needs `ca_key_file`).
    pub ca: Option<Arc<Ca>>,
}

/// The coordinator's tokens (each `None` when not configured).
#[derive(Debug, Clone, Default)]
pub struct Secrets {
    /// Submissions and cancellations (also reads).
    pub token: Option<Secret>,
    /// Reads.
    pub read_token: Option<Secret>,
    /// Joining workers.
    pub join_token: Option<Secret>,
}

impl Layered for CoordinatorConfig {
    const DAEMON: &'static str = "coordinator";
    const FIELDS: &'static [&'static str] = FIELDS;
}

impl CoordinatorConfig {
    /// The job-failure and memory policy these settings give the service.
    pub fn policy(&self) -> Policy {
        Policy {
            progress_timeout_ms: self.progress_timeout_ms,
            max_failed_epochs: self.max_failed_epochs,
            blocklist_after: self.blocklist_after,
            assembly_bytes: self.assembly_memory.0,
        }
    }

    /// Loads `file` (if any), then `PARAVOL_*` entries of `env`.
    pub fn load(file: Option<&Path>, env: &dyn Source) -> Result<Settings, ConfigError> {
        let mut s = paravol_daemon::config::load::<CoordinatorConfig>(file, env)?.check()?;
        s.secrets = s.config.secrets(env)?;
        Ok(s)
    }

    /// Reads the tokens: each from its file, else its systemd credential,
    /// else (submission and read tokens) the inline value.
    pub fn secrets(&self, env: &dyn Source) -> Result<Secrets, ConfigError> {
        let load = |field: &'static str, file: &Option<PathBuf>, inline: &Option<String>| {
            let bad = |e: String| ConfigError::field::<CoordinatorConfig>(field, e);
            match secret::load(file.as_deref(), field.trim_end_matches("_file"), env)
                .map_err(bad)?
            {
                Some(s) => Ok(Some(s)),
                None => inline
                    .as_ref()
                    .map(|t| Secret::new(t.clone()))
                    .transpose()
                    .map_err(bad),
            }
        };
        Ok(Secrets {
            token: load("token_file", &self.token_file, &self.token)?,
            read_token: load("read_token_file", &self.read_token_file, &self.read_token)?,
            join_token: load("join_token_file", &self.join_token_file, &None)?,
        })
    }

    /// Loads the certificates, or checks that `insecure` is allowed here.
    fn tls(&self, listen: SocketAddr) -> Result<(Option<NodeTls>, Option<Arc<Ca>>), ConfigError> {
        let field = |f: &'static str, e: String| ConfigError::field::<CoordinatorConfig>(f, e);
        if self.insecure {
            if !listen.ip().is_loopback() && !self.allow_insecure_remote {
                return Err(field(
                    "insecure",
                    format!(
                        "refusing plain text on {listen}, which is not a loopback address: give the coordinator certificates (docs/deploy.md), or set allow_insecure_remote on a network you trust"
                    ),
                ));
            }
            return Ok((None, None));
        }
        let need = |f: &'static str, v: &Option<PathBuf>| {
            v.clone().ok_or_else(|| {
                field(f, "TLS needs ca_file, cert_file and key_file (see `paravol cert`), or set insecure for a loopback experiment".into())
            })
        };
        let (ca, cert, key) = (
            need("ca_file", &self.ca_file)?,
            need("cert_file", &self.cert_file)?,
            need("key_file", &self.key_file)?,
        );
        let tls = NodeTls::load(&ca, &cert, &key).map_err(|e| field("cert_file", e.to_string()))?;
        let signer = match &self.ca_key_file {
            Some(k) => Some(Arc::new(
                Ca::load_files(&ca, k).map_err(|e| field("ca_key_file", e.to_string()))?,
            )),
            None => None,
        };
        Ok((Some(tls), signer))
    }

    /// Checks every field.
    pub fn check(self) -> Result<Settings, ConfigError> {
        let listen = self.listen.parse::<SocketAddr>().map_err(|e| {
            ConfigError::field::<CoordinatorConfig>(
                "listen",
                format!(
                    "`{}` is not an address like 127.0.0.1:7700 ({e})",
                    self.listen
                ),
            )
        })?;
        if !(100..=600_000).contains(&self.lease_ms) {
            return Err(ConfigError::field::<CoordinatorConfig>(
                "lease_ms",
                format!("{} must be between 100 and 600000", self.lease_ms),
            ));
        }
        let listen_http = match &self.listen_http {
            None => None,
            Some(a) => Some(a.parse::<SocketAddr>().map_err(|e| {
                ConfigError::field::<CoordinatorConfig>(
                    "listen_http",
                    format!("`{a}` is not an address like 127.0.0.1:8080 ({e})"),
                )
            })?),
        };
        let ranges: [(&str, u64, u64, u64); 3] = [
            (
                "progress_timeout_ms",
                self.progress_timeout_ms,
                1_000,
                86_400_000,
            ),
            (
                "max_failed_epochs",
                u64::from(self.max_failed_epochs),
                1,
                1_000,
            ),
            ("blocklist_after", u64::from(self.blocklist_after), 1, 1_000),
        ];
        for (field, value, lo, hi) in ranges {
            if !(lo..=hi).contains(&value) {
                return Err(ConfigError::field::<CoordinatorConfig>(
                    field,
                    format!("{value} must be between {lo} and {hi}"),
                ));
            }
        }
        if self.assembly_memory.0 < (1 << 20) {
            return Err(ConfigError::field::<CoordinatorConfig>(
                "assembly_memory",
                format!("{} is below the minimum of 1MiB", self.assembly_memory),
            ));
        }
        for (field, token) in [("token", &self.token), ("read_token", &self.read_token)] {
            if token.as_ref().is_some_and(|t| t.len() < 8) {
                return Err(ConfigError::field::<CoordinatorConfig>(
                    field,
                    "a token must have at least 8 characters",
                ));
            }
        }
        let (tls, ca) = self.tls(listen)?;
        Ok(Settings {
            listen,
            listen_http,
            secrets: Secrets::default(),
            tls,
            ca,
            config: self,
        })
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    fn insecure(mut env: HashMap<String, String>) -> HashMap<String, String> {
        env.insert("PARAVOL_INSECURE".into(), "true".into());
        env
    }

    #[test]
    fn tls_is_the_default_and_insecure_stays_on_loopback() {
        let none: HashMap<String, String> = HashMap::new();
        let err = CoordinatorConfig::load(None, &none)
            .unwrap_err()
            .to_string();
        assert!(err.contains("ca_file"), "{err}");
        let mut remote = insecure(HashMap::new());
        remote.insert("PARAVOL_LISTEN".into(), "0.0.0.0:7700".into());
        let err = CoordinatorConfig::load(None, &remote)
            .unwrap_err()
            .to_string();
        assert!(err.contains("not a loopback address"), "{err}");
        remote.insert("PARAVOL_ALLOW_INSECURE_REMOTE".into(), "true".into());
        assert!(
            CoordinatorConfig::load(None, &remote)
                .unwrap()
                .tls
                .is_none()
        );
    }

    #[test]
    fn tokens_come_from_files_and_never_print() {
        let dir = std::env::temp_dir().join(format!("paravol-ccfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("token"), "submit-secret-1\n").unwrap();
        std::fs::write(dir.join("join_token"), "join-secret-22\n").unwrap();
        let mut env = insecure(HashMap::new());
        env.insert(
            "PARAVOL_TOKEN_FILE".into(),
            dir.join("token").display().to_string(),
        );
        env.insert("CREDENTIALS_DIRECTORY".into(), dir.display().to_string());
        let s = CoordinatorConfig::load(None, &env).unwrap();
        assert!(s.secrets.token.as_ref().unwrap().matches("submit-secret-1"));
        assert!(
            s.secrets
                .join_token
                .as_ref()
                .unwrap()
                .matches("join-secret-22")
        );
        assert!(s.secrets.read_token.is_none());
        let shown = format!("{:?}", s.secrets);
        assert!(
            !shown.contains("secret-1") && !shown.contains("secret-22"),
            "{shown}"
        );
    }

    #[test]
    fn defaults_and_environment() {
        let env: HashMap<String, String> = [
            ("PARAVOL_LEASE_MS".to_string(), "2500".to_string()),
            (
                "PARAVOL_STATE_DIR".to_string(),
                "/var/lib/paravol".to_string(),
            ),
        ]
        .into();
        let env = insecure(env);
        let s = CoordinatorConfig::load(None, &env).unwrap();
        assert_eq!(s.config.lease_ms, 2500);
        assert_eq!(s.config.state_dir, PathBuf::from("/var/lib/paravol"));
        assert_eq!(s.listen_http, None);
        let http: HashMap<String, String> =
            [("PARAVOL_LISTEN_HTTP".to_string(), "127.0.0.1:0".to_string())].into();
        let s = CoordinatorConfig::load(None, &insecure(http)).unwrap();
        assert_eq!(s.listen_http, Some("127.0.0.1:0".parse().unwrap()));
        let bad_http: HashMap<String, String> =
            [("PARAVOL_LISTEN_HTTP".to_string(), "nowhere".to_string())].into();
        assert!(
            CoordinatorConfig::load(None, &insecure(bad_http))
                .unwrap_err()
                .to_string()
                .contains("listen_http")
        );
        let policy: HashMap<String, String> = [
            (
                "PARAVOL_PROGRESS_TIMEOUT_MS".to_string(),
                "5000".to_string(),
            ),
            ("PARAVOL_MAX_FAILED_EPOCHS".to_string(), "3".to_string()),
            ("PARAVOL_BLOCKLIST_AFTER".to_string(), "1".to_string()),
            ("PARAVOL_ASSEMBLY_MEMORY".to_string(), "64MiB".to_string()),
        ]
        .into();
        let p = CoordinatorConfig::load(None, &insecure(policy))
            .unwrap()
            .config
            .policy();
        assert_eq!(
            (
                p.progress_timeout_ms,
                p.max_failed_epochs,
                p.blocklist_after,
                p.assembly_bytes
            ),
            (5000, 3, 1, 64 << 20)
        );
        for (key, value, field) in [
            ("PARAVOL_PROGRESS_TIMEOUT_MS", "10", "progress_timeout_ms"),
            ("PARAVOL_MAX_FAILED_EPOCHS", "0", "max_failed_epochs"),
            ("PARAVOL_BLOCKLIST_AFTER", "0", "blocklist_after"),
            ("PARAVOL_ASSEMBLY_MEMORY", "1KiB", "assembly_memory"),
        ] {
            let env: HashMap<String, String> = [(key.to_string(), value.to_string())].into();
            let err = CoordinatorConfig::load(None, &insecure(env))
                .unwrap_err()
                .to_string();
            assert!(err.contains(field), "{key}={value}: {err}");
        }
        let bad: HashMap<String, String> =
            [("PARAVOL_LEASE_MS".to_string(), "5".to_string())].into();
        assert!(
            CoordinatorConfig::load(None, &insecure(bad))
                .unwrap_err()
                .to_string()
                .contains("lease_ms")
        );
    }
}
