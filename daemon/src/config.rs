//! The one layered configuration loader of both daemons: defaults (the
//! config's `Default`), then a TOML file, then `PARAVOL_<FIELD>` variables
//! for the config's own fields, checked by the daemon before any task
//! starts.
//!
//! Invariants:
//! - the environment is read only through a [`Source`], so tests pass a
//!   `HashMap` and nothing mutates the process environment;
//! - only the config's own fields are taken from the environment
//!   (`PARAVOL_LOG`, `PARAVOL_TOKEN` for the CLI and the other daemon's
//!   settings share the prefix); unknown keys in the file are errors,
//!   because the configs deny unknown fields.

use std::collections::HashMap;
use std::path::Path;

use serde::de::DeserializeOwned;

/// Where environment variables come from.
pub trait Source {
    /// Every `(name, value)` pair.
    fn vars(&self) -> Vec<(String, String)>;
}

impl Source for HashMap<String, String> {
    fn vars(&self) -> Vec<(String, String)> {
        self.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
    }
}

/// The process environment (what `main` passes).
#[derive(Debug, Clone, Copy, Default)]
pub struct ProcessEnv;

impl Source for ProcessEnv {
    fn vars(&self) -> Vec<(String, String)> {
        std::env::vars().collect()
    }
}

/// A daemon configuration the loader can fill: serde with
/// `#[serde(deny_unknown_fields, default)]`.
pub trait Layered: DeserializeOwned {
    /// The daemon's name in error messages ("worker", "coordinator").
    const DAEMON: &'static str;
    /// The fields `PARAVOL_<FIELD>` variables may set (lower case).
    const FIELDS: &'static [&'static str];
}

/// Errors loading a configuration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file or environment could not be read or parsed.
    #[error("{daemon} configuration: {reason}")]
    Load {
        /// Which daemon.
        daemon: &'static str,
        /// Why (names the file, key or variable).
        reason: String,
    },
    /// A value is out of range.
    #[error("{daemon} configuration: {field}: {reason}")]
    Field {
        /// Which daemon.
        daemon: &'static str,
        /// The field.
        field: &'static str,
        /// Why.
        reason: String,
    },
}

impl ConfigError {
    /// A field of config `T` is out of range.
    pub fn field<T: Layered>(field: &'static str, reason: impl Into<String>) -> ConfigError {
        ConfigError::Field {
            daemon: T::DAEMON,
            field,
            reason: reason.into(),
        }
    }
}

/// Loads `T`: its defaults, then `file` (if any), then the `PARAVOL_*`
/// variables of `env` that name one of `T::FIELDS`.
pub fn load<T: Layered>(file: Option<&Path>, env: &dyn Source) -> Result<T, ConfigError> {
    let mut builder = config::Config::builder();
    if let Some(path) = file {
        builder = builder.add_source(config::File::from(path).format(config::FileFormat::Toml));
    }
    let own: config::Map<String, String> = env
        .vars()
        .into_iter()
        .filter(|(k, _)| {
            k.strip_prefix("PARAVOL_")
                .is_some_and(|f| T::FIELDS.contains(&f.to_ascii_lowercase().as_str()))
        })
        .collect();
    let env_source = config::Environment::with_prefix("PARAVOL")
        .try_parsing(true)
        .source(Some(own));
    builder
        .add_source(env_source)
        .build()
        .and_then(|c| c.try_deserialize())
        .map_err(|e| ConfigError::Load {
            daemon: T::DAEMON,
            reason: e.to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields, default)]
    struct Demo {
        listen: String,
        lease_ms: u64,
        token: Option<String>,
    }

    impl Default for Demo {
        fn default() -> Demo {
            Demo {
                listen: "127.0.0.1:7700".into(),
                lease_ms: 3000,
                token: None,
            }
        }
    }

    impl Layered for Demo {
        const DAEMON: &'static str = "demo";
        const FIELDS: &'static [&'static str] = &["listen", "lease_ms", "token"];
    }

    fn env(pairs: &[(&str, &str)]) -> HashMap<String, String> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    fn temp_file(name: &str, text: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("paravol-daemon-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn defaults_then_file_then_own_variables() {
        let none: Demo = load(None, &env(&[])).unwrap();
        assert_eq!(none, Demo::default());
        let file = temp_file("layers.toml", "lease_ms = 700\nlisten = \"0.0.0.0:1\"\n");
        let got: Demo = load(
            Some(&file),
            &env(&[
                ("PARAVOL_LEASE_MS", "900"),
                ("PARAVOL_TOKEN", "secret-token"),
                // Not this config's: ignored, not an error.
                ("PARAVOL_LOG", "debug"),
                ("PARAVOL_HEARTBEAT_MS", "5"),
                ("HOME", "/root"),
            ]),
        )
        .unwrap();
        assert_eq!(
            got,
            Demo {
                listen: "0.0.0.0:1".into(),
                lease_ms: 900,
                token: Some("secret-token".into()),
            }
        );
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors_naming_the_key() {
        let file = temp_file("unknown.toml", "lease_ms = 700\nleese_ms = 1\n");
        let err = load::<Demo>(Some(&file), &env(&[]))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("demo configuration: "), "{err}");
        assert!(err.contains("leese_ms"), "{err}");
        let err = load::<Demo>(None, &env(&[("PARAVOL_LEASE_MS", "soon")]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("lease_ms"), "{err}");
        let missing = std::env::temp_dir().join("paravol-daemon-cfg-no-such-file.toml");
        let err = load::<Demo>(Some(&missing), &env(&[]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("no-such-file"), "{err}");
        let field = ConfigError::field::<Demo>("lease_ms", "5 must be at least 100").to_string();
        assert_eq!(
            field,
            "demo configuration: lease_ms: 5 must be at least 100"
        );
    }
}
