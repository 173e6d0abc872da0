//! What the worker and coordinator daemons (and the one-process front ends)
//! share at the I/O edge, so neither daemon depends on the other: the
//! [`DataRoot`] that confines the files a job names, the layered
//! configuration loader (TOML file, then the daemon's own `PARAVOL_*`
//! variables through a [`config::Source`]), connect-with-backoff, the
//! shutdown signal future, systemd readiness notifications, the workers'
//! counters (domain type of the heartbeat), the cluster's TLS identity
//! (`tls`: CA, node certificates, rustls configurations, peer identity) and
//! tokens (`secret`).
//!
//! Invariants:
//! - this crate knows no wire types (no `pb::`, `tonic` or `prost`) and no
//!   daemon's domain; it depends on `common` and on neither daemon;
//! - every file a job names is opened through a [`DataRoot`].
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod backoff;
pub mod config;
pub mod counters;
pub mod data_root;
pub mod pin;
pub mod secret;
pub mod signal;
pub mod systemd;
pub mod tls;

pub use data_root::DataRoot;
