//! What paravol's daemons (worker, coordinator) and one-process front ends
//! share at the I/O edge: the [`DataRoot`] that confines job files.
//!
//! Invariants:
//! - this crate depends on `common` and on no daemon: worker and
//!   coordinator both use it and still never depend on each other;
//! - every file a job names is opened through a [`DataRoot`].
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod data_root;

pub use data_root::DataRoot;
