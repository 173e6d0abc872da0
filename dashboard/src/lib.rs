//! paravol's web dashboard and Prometheus metrics, as a library the daemons
//! mount.
//!
//! A daemon implements [`Backend`] over its own state (in this crate's plain
//! types, no protobuf), keeps one [`Metrics`] that it updates where things
//! happen, and runs [`serve`] on its `--listen-http` listener with its
//! shutdown future. A daemon without a page (a worker) serves only its
//! metrics with [`metrics_router`] (or [`serve_metrics`]). The page (`assets/`) is embedded in the binary: no CDN, no
//! external fonts, because the machines have no internet.
//!
//! Invariants: this crate depends on no other paravol crate, so worker and
//! coordinator can both use it without depending on each other; reads need a
//! token the backend accepts unless it says reads are open; tokens are
//! compared with [`tokens_match`] (constant time) and never echoed.

#![forbid(unsafe_code)]

mod auth;
mod metrics;
mod model;
mod server;
mod view;

#[cfg(test)]
mod tests;

pub use auth::{COOKIE_NAME, tokens_match};
pub use metrics::{
    CONTENT_TYPE as METRICS_CONTENT_TYPE, Failure, Metrics, Refusal, RefusalTotals, WorkerTotals,
};
pub use model::{
    ActionError, Backend, JobId, JobState, JobView, PhaseView, Snapshot, TrafficMatrix, WorkerId,
    WorkerState, WorkerView,
};
pub use server::{
    EVENT_INTERVAL, MAX_BODY_BYTES, SHUTDOWN_GRACE, metrics_router, router, serve, serve_metrics,
};
pub use view::{
    FrameStrip, JobRow, PageView, RateTracker, TrafficCell, TrafficView, WorkerRow, focus_job,
    page_view,
};
