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

use serde::Deserialize;

/// The fields `PARAVOL_*` variables may set.
const FIELDS: &[&str] = &[
    "name",
    "coordinator",
    "listen_grpc",
    "listen_quic",
    "advertise_grpc",
    "advertise_quic",
    "data_root",
    "threads",
    "heartbeat_ms",
    "drain_ms",
];

pub use paravol_daemon::config::ConfigError;
use paravol_daemon::config::{Layered, Source};

/// The worker's settings with their defaults.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorkerConfig {
    /// Name shown on the dashboard (default: the host name).
    pub name: String,
    /// The coordinator's gRPC address, e.g. `http://10.0.0.1:7700`.
    pub coordinator: String,
    /// Where the cell service listens for gRPC.
    pub listen_grpc: String,
    /// Where the cell service listens for QUIC.
    pub listen_quic: String,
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
}

impl Default for WorkerConfig {
    fn default() -> WorkerConfig {
        WorkerConfig {
            name: hostname(),
            coordinator: "http://127.0.0.1:7700".into(),
            listen_grpc: "127.0.0.1:0".into(),
            listen_quic: "127.0.0.1:0".into(),
            advertise_grpc: None,
            advertise_quic: None,
            data_root: PathBuf::from("."),
            threads: 0,
            heartbeat_ms: 500,
            drain_ms: 2000,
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
    /// Heartbeat interval.
    pub heartbeat: Duration,
    /// The longest wait for the coordinator to take the leave on SIGTERM.
    pub drain: Duration,
}

impl Layered for WorkerConfig {
    const DAEMON: &'static str = "worker";
    const FIELDS: &'static [&'static str] = FIELDS;
}

impl WorkerConfig {
    /// Loads `file` (if any), then `env` entries starting with `PARAVOL_`
    /// (e.g. `PARAVOL_COORDINATOR`, `PARAVOL_DATA_ROOT`).
    pub fn load(file: Option<&Path>, env: &dyn Source) -> Result<Settings, ConfigError> {
        paravol_daemon::config::load::<WorkerConfig>(file, env)?.check()
    }

    /// Checks every field.
    pub fn check(self) -> Result<Settings, ConfigError> {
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
        if self.threads > 4096 {
            return Err(ConfigError::field::<WorkerConfig>(
                "threads",
                format!("{} is absurd", self.threads),
            ));
        }
        Ok(Settings {
            grpc,
            quic,
            heartbeat: Duration::from_millis(self.heartbeat_ms),
            drain: Duration::from_millis(self.drain_ms),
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
        ]
        .into();
        let s = WorkerConfig::load(Some(&file), &env).unwrap();
        assert_eq!(s.config.coordinator, "http://10.0.0.1:7700");
        assert_eq!(s.heartbeat, Duration::from_millis(900));
        assert_eq!(s.config.data_root, PathBuf::from("/srv/data"));
    }

    #[test]
    fn bad_values_name_the_field() {
        let env: HashMap<String, String> =
            [("PARAVOL_LISTEN_GRPC".to_string(), "nowhere".to_string())].into();
        let err = WorkerConfig::load(None, &env).unwrap_err().to_string();
        assert!(err.contains("listen_grpc"), "{err}");
        let env: HashMap<String, String> = [(
            "PARAVOL_COORDINATOR".to_string(),
            "10.0.0.1:7700".to_string(),
        )]
        .into();
        let err = WorkerConfig::load(None, &env).unwrap_err().to_string();
        assert!(err.contains("coordinator"), "{err}");
    }
}
