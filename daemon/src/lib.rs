//! What the worker and coordinator daemons share, so neither depends on
//! the other: the layered configuration loader (TOML file, then the
//! daemon's own `PARAVOL_*` variables through a [`config::Source`]),
//! connect-with-backoff, the shutdown signal future, and the workers' counters
//! (domain type of the heartbeat).
//!
//! Invariant: this crate knows no wire types (no `pb::`, `tonic` or
//! `prost`) and no daemon's domain; it depends on neither daemon.
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod backoff;
pub mod config;
pub mod counters;
pub mod signal;
