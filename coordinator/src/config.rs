//! The coordinator's configuration: a TOML file, then `PARAVOL_*`
//! environment variables (crate `config`), checked before anything starts.
//!
//! Invariant: `load` reads the environment only through the map it is
//! given, so tests pass their own map.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;

/// The fields `PARAVOL_*` variables may set.
const FIELDS: &[&str] = &["listen", "data_root", "state_dir", "lease_ms", "token"];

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
}

impl Default for CoordinatorConfig {
    fn default() -> CoordinatorConfig {
        CoordinatorConfig {
            listen: "127.0.0.1:7700".into(),
            data_root: PathBuf::from("."),
            state_dir: PathBuf::from("paravol-state"),
            lease_ms: 3000,
            token: None,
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
}

impl Layered for CoordinatorConfig {
    const DAEMON: &'static str = "coordinator";
    const FIELDS: &'static [&'static str] = FIELDS;
}

impl CoordinatorConfig {
    /// Loads `file` (if any), then `PARAVOL_*` entries of `env`.
    pub fn load(file: Option<&Path>, env: &dyn Source) -> Result<Settings, ConfigError> {
        paravol_daemon::config::load::<CoordinatorConfig>(file, env)?.check()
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
        if self.token.as_ref().is_some_and(|t| t.len() < 8) {
            return Err(ConfigError::field::<CoordinatorConfig>(
                "token",
                "a token must have at least 8 characters",
            ));
        }
        Ok(Settings {
            listen,
            config: self,
        })
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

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
        let s = CoordinatorConfig::load(None, &env).unwrap();
        assert_eq!(s.config.lease_ms, 2500);
        assert_eq!(s.config.state_dir, PathBuf::from("/var/lib/paravol"));
        let bad: HashMap<String, String> =
            [("PARAVOL_LEASE_MS".to_string(), "5".to_string())].into();
        assert!(
            CoordinatorConfig::load(None, &bad)
                .unwrap_err()
                .to_string()
                .contains("lease_ms")
        );
    }
}
