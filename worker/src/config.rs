//! The worker's configuration: a TOML file, then `PARAVOL_*` environment
//! variables (crate `config`), checked into typed values before any task
//! starts.
//!
//! Invariant: `load` reads the environment only through the map it is
//! given, so tests pass their own map and nothing mutates the process
//! environment.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use paravol_daemon::secret::{self, Secret};
use serde::Deserialize;

/// The fields `PARAVOL_*` variables may set.
const FIELDS: &[&str] = &[
    "name",
    "coordinator",
    "listen_grpc",
    "listen_quic",
    "listen_http",
    "advertise_grpc",
    "advertise_quic",
    "data_root",
    "threads",
    "heartbeat_ms",
    "drain_ms",
    "drain_timeout_ms",
    "peer_timeout_ms",
    "insecure",
    "allow_insecure_remote",
    "ca_file",
    "ca_cert_hash",
    "cert_file",
    "key_file",
    "join_token_file",
    "state_dir",
];

pub use paravol_daemon::config::ConfigError;
use paravol_daemon::config::{Layered, Source};

/// The worker's settings with their defaults.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorkerConfig {
    /// Name shown on the dashboard (default: the host name).
    pub name: String,
    /// The coordinator's gRPC address, e.g. `https://10.0.0.1:7700`
    /// (`http://` only with `insecure`).
    pub coordinator: String,
    /// Where the cell service listens for gRPC.
    pub listen_grpc: String,
    /// Where the cell service listens for QUIC.
    pub listen_quic: String,
    /// Where `/metrics` and `/healthz` are served (none: not served).
    pub listen_http: Option<String>,
    /// The address peers should use for this worker's gRPC service (default:
    /// the bound address; set it when binding 0.0.0.0).
    pub advertise_grpc: Option<String>,
    /// The address peers should use for QUIC.
    pub advertise_quic: Option<String>,
    /// Directory holding bricked stores; job paths are relative to it.
    pub data_root: PathBuf,
    /// Rendering threads (0: one per core).
    pub threads: usize,
    /// Milliseconds between heartbeats.
    pub heartbeat_ms: u64,
    /// After SIGTERM, the longest wait (ms) for the coordinator to take
    /// this worker's leave, so its work moves to the others at once.
    pub drain_ms: u64,
    /// After SIGTERM, the longest time (ms) the worker keeps rendering its
    /// current epoch before it leaves: it takes no new work and leaves as
    /// soon as the coordinator releases it (at the job's next written
    /// frame, when its tiles are re-dealt); 0 leaves at once.
    pub drain_timeout_ms: u64,
    /// The peer timeout (ms): a peer of the epoch not reached within it
    /// (connect, HTTP/2 or QUIC keepalive, a blocked write) is reported to
    /// the coordinator as unreachable.
    pub peer_timeout_ms: u64,
    /// Plain text, no certificates: for loopback experiments only (refused
    /// on non-loopback addresses unless `allow_insecure_remote`).
    pub insecure: bool,
    /// Accept `insecure` on non-loopback addresses (loudly warned).
    pub allow_insecure_remote: bool,
    /// The cluster CA certificate (PEM): the coordinator and peers are
    /// verified against it.
    pub ca_file: Option<PathBuf>,
    /// The cluster CA's hash (`sha256:` and 64 hex digits, as `paravol
    /// cert init` prints it): without `ca_file`, the worker finds the CA in
    /// the coordinator's TLS chain and trusts it only if its key hashes to
    /// this; with `ca_file`, the file must match it.
    pub ca_cert_hash: Option<String>,
    /// This worker's certificate (PEM; default: `state_dir/worker.pem`,
    /// made by joining).
    pub cert_file: Option<PathBuf>,
    /// This worker's key (PEM; default: `state_dir/worker.key`).
    pub key_file: Option<PathBuf>,
    /// File holding the join token (else the systemd credential
    /// `join_token`): used once, when there is no certificate yet.
    pub join_token_file: Option<PathBuf>,
    /// Where a joined worker keeps its certificate and key.
    pub state_dir: PathBuf,
}

impl Default for WorkerConfig {
    fn default() -> WorkerConfig {
        WorkerConfig {
            name: hostname(),
            coordinator: "https://127.0.0.1:7700".into(),
            listen_grpc: "127.0.0.1:0".into(),
            listen_quic: "127.0.0.1:0".into(),
            listen_http: None,
            advertise_grpc: None,
            advertise_quic: None,
            data_root: PathBuf::from("."),
            threads: 0,
            heartbeat_ms: 500,
            drain_ms: 2000,
            drain_timeout_ms: 30_000,
            peer_timeout_ms: 2000,
            insecure: false,
            allow_insecure_remote: false,
            ca_file: None,
            ca_cert_hash: None,
            cert_file: None,
            key_file: None,
            join_token_file: None,
            state_dir: PathBuf::from("paravol-worker-state"),
        }
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "worker".into())
}

/// The checked configuration.
#[derive(Debug, Clone)]
pub struct Settings {
    /// As configured.
    pub config: WorkerConfig,
    /// Parsed gRPC listen address.
    pub grpc: SocketAddr,
    /// Parsed QUIC listen address.
    pub quic: SocketAddr,
    /// Parsed metrics address.
    pub http: Option<SocketAddr>,
    /// Heartbeat interval.
    pub heartbeat: Duration,
    /// The longest wait for the coordinator to take the leave on SIGTERM.
    pub drain: Duration,
    /// The longest time the worker keeps its epoch after SIGTERM.
    pub drain_timeout: Duration,
    /// The peer timeout.
    pub peer_timeout: Duration,
    /// The join token (from its file or credential), if any.
    pub join_token: Option<Secret>,
}

impl Settings {
    /// Where this worker's certificate and key are (configured, or kept
    /// in the state directory after joining).
    pub fn cert_paths(&self) -> (PathBuf, PathBuf) {
        (
            self.config
                .cert_file
                .clone()
                .unwrap_or_else(|| self.config.state_dir.join("worker.pem")),
            self.config
                .key_file
                .clone()
                .unwrap_or_else(|| self.config.state_dir.join("worker.key")),
        )
    }
}

impl Layered for WorkerConfig {
    const DAEMON: &'static str = "worker";
    const FIELDS: &'static [&'static str] = FIELDS;
}

impl WorkerConfig {
    /// Loads `file` (if any), then `env` entries starting with `PARAVOL_`
    /// (e.g. `PARAVOL_COORDINATOR`, `PARAVOL_DATA_ROOT`).
    pub fn load(file: Option<&Path>, env: &dyn Source) -> Result<Settings, ConfigError> {
        let mut s = paravol_daemon::config::load::<WorkerConfig>(file, env)?.check()?;
        s.join_token = secret::load(s.config.join_token_file.as_deref(), "join_token", env)
            .map_err(|e| ConfigError::field::<WorkerConfig>("join_token_file", e))?;
        Ok(s)
    }

    /// Checks every field.
    pub fn check(mut self) -> Result<Settings, ConfigError> {
        // The default coordinator, in the scheme the mode speaks.
        if self.insecure && self.coordinator == "https://127.0.0.1:7700" {
            self.coordinator = "http://127.0.0.1:7700".into();
        }
        let addr = |field: &'static str, s: &str| {
            s.parse::<SocketAddr>().map_err(|e| {
                ConfigError::field::<WorkerConfig>(
                    field,
                    format!("`{s}` is not an address like 127.0.0.1:7701 ({e})"),
                )
            })
        };
        let grpc = addr("listen_grpc", &self.listen_grpc)?;
        let quic = addr("listen_quic", &self.listen_quic)?;
        let http = match &self.listen_http {
            Some(a) => Some(addr("listen_http", a)?),
            None => None,
        };
        if !(self.coordinator.starts_with("http://") || self.coordinator.starts_with("https://")) {
            return Err(ConfigError::field::<WorkerConfig>(
                "coordinator",
                format!("`{}` must start with http:// or https://", self.coordinator),
            ));
        }
        if !(50..=60_000).contains(&self.heartbeat_ms) {
            return Err(ConfigError::field::<WorkerConfig>(
                "heartbeat_ms",
                format!("{} must be between 50 and 60000", self.heartbeat_ms),
            ));
        }
        if self.drain_timeout_ms > 3_600_000 {
            return Err(ConfigError::field::<WorkerConfig>(
                "drain_timeout_ms",
                format!("{} is over an hour", self.drain_timeout_ms),
            ));
        }
        if !(200..=600_000).contains(&self.peer_timeout_ms) {
            return Err(ConfigError::field::<WorkerConfig>(
                "peer_timeout_ms",
                format!("{} must be between 200 and 600000", self.peer_timeout_ms),
            ));
        }
        if self.threads > 4096 {
            return Err(ConfigError::field::<WorkerConfig>(
                "threads",
                format!("{} is absurd", self.threads),
            ));
        }
        let field = |f: &'static str, e: String| ConfigError::field::<WorkerConfig>(f, e);
        if self.insecure {
            if !self.coordinator.starts_with("http://") {
                return Err(field(
                    "coordinator",
                    "insecure mode speaks plain text: use http://".into(),
                ));
            }
            let remote = [grpc, quic].into_iter().find(|a| !a.ip().is_loopback());
            if let Some(a) = remote
                && !self.allow_insecure_remote
            {
                return Err(field(
                    "insecure",
                    format!(
                        "refusing plain text on {a}, which is not a loopback address: give the worker a CA and a join token or certificate (docs/deploy.md), or set allow_insecure_remote on a network you trust"
                    ),
                ));
            }
        } else {
            if !self.coordinator.starts_with("https://") {
                return Err(field(
                    "coordinator",
                    format!(
                        "`{}`: TLS needs https:// (or set insecure for a loopback experiment)",
                        self.coordinator
                    ),
                ));
            }
            if let Some(pin) = &self.ca_cert_hash {
                pin.parse::<paravol_daemon::pin::CaPin>()
                    .map_err(|e| field("ca_cert_hash", e))?;
            }
            if self.ca_file.is_none() && self.ca_cert_hash.is_none() {
                return Err(field("ca_file", "TLS needs the cluster CA certificate, or ca_cert_hash to find it (or set insecure for a loopback experiment)".into()));
            }
        }
        Ok(Settings {
            join_token: None,
            grpc,
            quic,
            http,
            heartbeat: Duration::from_millis(self.heartbeat_ms),
            drain: Duration::from_millis(self.drain_ms),
            drain_timeout: Duration::from_millis(self.drain_timeout_ms),
            peer_timeout: Duration::from_millis(self.peer_timeout_ms),
            config: self,
        })
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    #[test]
    fn file_then_environment() {
        let dir = std::env::temp_dir().join(format!("paravol-wcfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("worker.toml");
        std::fs::write(
            &file,
            "coordinator = \"http://10.0.0.1:7700\"\nheartbeat_ms = 700\n",
        )
        .unwrap();
        let env: HashMap<String, String> = [
            ("PARAVOL_HEARTBEAT_MS".to_string(), "900".to_string()),
            ("PARAVOL_DATA_ROOT".to_string(), "/srv/data".to_string()),
            ("HOME".to_string(), "/root".to_string()),
            ("PARAVOL_LOG".to_string(), "debug".to_string()),
            ("PARAVOL_TOKEN".to_string(), "for-the-cli".to_string()),
            ("PARAVOL_INSECURE".to_string(), "true".to_string()),
        ]
        .into();
        let s = WorkerConfig::load(Some(&file), &env).unwrap();
        assert_eq!(s.config.coordinator, "http://10.0.0.1:7700");
        assert_eq!(s.heartbeat, Duration::from_millis(900));
        assert_eq!(s.config.data_root, PathBuf::from("/srv/data"));
        assert_eq!(s.drain_timeout, Duration::from_secs(30));
    }

    #[test]
    fn bad_values_name_the_field() {
        let env: HashMap<String, String> = [
            ("PARAVOL_LISTEN_GRPC".to_string(), "nowhere".to_string()),
            ("PARAVOL_INSECURE".to_string(), "true".to_string()),
        ]
        .into();
        let err = WorkerConfig::load(None, &env).unwrap_err().to_string();
        assert!(err.contains("listen_grpc"), "{err}");
        let env: HashMap<String, String> = [(
            "PARAVOL_COORDINATOR".to_string(),
            "10.0.0.1:7700".to_string(),
        )]
        .into();
        let err = WorkerConfig::load(None, &env).unwrap_err().to_string();
        assert!(err.contains("coordinator"), "{err}");
        // TLS is the default: https and a CA; insecure stays on loopback.
        let env: HashMap<String, String> = [(
            "PARAVOL_COORDINATOR".to_string(),
            "https://10.0.0.1:7700".to_string(),
        )]
        .into();
        let err = WorkerConfig::load(None, &env).unwrap_err().to_string();
        assert!(err.contains("ca_file"), "{err}");
        let env: HashMap<String, String> = [
            ("PARAVOL_INSECURE".to_string(), "true".to_string()),
            (
                "PARAVOL_LISTEN_QUIC".to_string(),
                "0.0.0.0:7702".to_string(),
            ),
        ]
        .into();
        let err = WorkerConfig::load(None, &env).unwrap_err().to_string();
        assert!(err.contains("not a loopback address"), "{err}");
    }
}
