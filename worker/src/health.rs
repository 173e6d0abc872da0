//! The worker's gRPC health service (`grpc.health.v1.Health`, on the same
//! port as its gRPC cell service) and its systemd readiness.
//!
//! Invariants:
//! - a worker is SERVING (ready) exactly while it is registered with the
//!   coordinator and its cell service is bound; before its first
//!   registration, between a lost session and the next registration, and
//!   from the moment it drains it is NOT_SERVING;
//! - the statuses of the server ("") and of `paravol.v1.Worker` move
//!   together;
//! - `READY=1` goes to systemd at the first registration, `STOPPING=1`
//!   when draining begins.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use paravol_proto::pb::worker_server::WorkerServer;
use tonic::server::NamedService;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

/// The name of the worker's cell service in health checks.
pub const SERVICE: &str = <WorkerServer<()> as NamedService>::NAME;

/// Sets the worker's health statuses.
#[derive(Debug, Clone)]
pub struct Health {
    reporter: HealthReporter,
    told_systemd: Arc<AtomicBool>,
}

/// The health reporter and the service to add to the cell service's
/// server; both statuses start NOT_SERVING.
pub async fn service() -> (
    Health,
    tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
) {
    let (reporter, server) = tonic_health::server::health_reporter();
    let health = Health {
        reporter,
        told_systemd: Arc::new(AtomicBool::new(false)),
    };
    health.set(ServingStatus::NotServing).await;
    (health, server)
}

impl Health {
    async fn set(&self, status: ServingStatus) {
        for name in ["", SERVICE] {
            self.reporter.set_service_status(name, status).await;
        }
    }

    /// Registered (as worker `id`) with the cell service bound: SERVING;
    /// `READY=1` the first time.
    pub async fn registered(&self, id: u32) {
        self.set(ServingStatus::Serving).await;
        if !self.told_systemd.swap(true, Ordering::SeqCst) {
            paravol_daemon::systemd::ready(&format!("registered as worker {id}"));
        } else {
            paravol_daemon::systemd::status(&format!("registered again as worker {id}"));
        }
    }

    /// The coordinator session ended (it will register again): NOT_SERVING.
    pub async fn unregistered(&self) {
        self.set(ServingStatus::NotServing).await;
        paravol_daemon::systemd::status("not registered; registering again");
    }

    /// Draining began: NOT_SERVING, and `STOPPING=1`.
    pub async fn draining(&self) {
        self.set(ServingStatus::NotServing).await;
        paravol_daemon::systemd::stopping();
    }
}

/// Whether a registration error is the coordinator refusing this worker's
/// version (FAILED_PRECONDITION is the one refusal `Register` makes).
pub fn is_version_refusal(e: &anyhow::Error) -> bool {
    e.chain()
        .filter_map(|c| c.downcast_ref::<tonic::Status>())
        .any(|s| s.code() == tonic::Code::FailedPrecondition)
}
