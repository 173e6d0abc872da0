//! The coordinator's gRPC health service (`grpc.health.v1.Health`, the
//! standard one load balancers, Docker and `paravol health` ask) and its
//! systemd readiness.
//!
//! Invariants:
//! - the server ("") and `paravol.v1.Coordinator` statuses are NOT_SERVING
//!   until the API listens and the unfinished jobs are resumed, SERVING
//!   while it serves, and NOT_SERVING again from the moment shutdown
//!   begins;
//! - `READY=1` goes to systemd exactly when the status turns SERVING, and
//!   `STOPPING=1` when shutdown begins.

use paravol_proto::pb::coordinator_server::CoordinatorServer;
use tonic::server::NamedService;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::service::Shared;

/// The name of the coordinator's API in health checks.
pub const SERVICE: &str = <CoordinatorServer<Shared> as NamedService>::NAME;

/// Sets the coordinator's health statuses.
#[derive(Debug, Clone)]
pub struct Health {
    reporter: HealthReporter,
}

/// The health reporter and the service to add to the API's server; both
/// statuses start NOT_SERVING.
pub async fn service() -> (
    Health,
    tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
) {
    let (reporter, server) = tonic_health::server::health_reporter();
    let health = Health { reporter };
    health.set(ServingStatus::NotServing).await;
    (health, server)
}

impl Health {
    async fn set(&self, status: ServingStatus) {
        for name in ["", SERVICE] {
            self.reporter.set_service_status(name, status).await;
        }
    }

    /// The API listens: SERVING, and `READY=1`.
    pub async fn serving(&self, addr: std::net::SocketAddr) {
        self.set(ServingStatus::Serving).await;
        paravol_daemon::systemd::ready(&format!("serving on {addr}"));
    }

    /// Shutdown began: NOT_SERVING, and `STOPPING=1`.
    pub async fn stopping(&self) {
        self.set(ServingStatus::NotServing).await;
        paravol_daemon::systemd::stopping();
    }
}
