//! systemd readiness (`Type=notify`): the daemons say `READY=1` once they
//! serve and `STOPPING=1` when they begin to shut down, on the datagram
//! socket systemd names in `NOTIFY_SOCKET`.
//!
//! Invariants:
//! - without `NOTIFY_SOCKET` (not under systemd, in a container, in tests)
//!   every call is a no-op;
//! - a failed notification is logged, never fatal: readiness is a courtesy
//!   to the service manager, not a condition of serving.

use sd_notify::NotifyState;

/// Tells the service manager this daemon is ready (`READY=1`), with a
/// one-line `STATUS=`.
pub fn ready(status: &str) {
    send(&[NotifyState::Ready, NotifyState::Status(status)]);
}

/// Tells the service manager this daemon is shutting down (`STOPPING=1`).
pub fn stopping() {
    send(&[NotifyState::Stopping, NotifyState::Status("shutting down")]);
}

/// Updates the one-line status systemd shows (`STATUS=`).
pub fn status(status: &str) {
    send(&[NotifyState::Status(status)]);
}

fn send(states: &[NotifyState]) {
    if std::env::var_os("NOTIFY_SOCKET").is_none() {
        return;
    }
    if let Err(e) = sd_notify::notify(false, states) {
        tracing::warn!(error = %e, "could not notify the service manager");
    }
}
