//! Shutdown signals: a future that resolves on SIGTERM or Ctrl-C (SIGINT),
//! for `run(.., shutdown)` in both daemons.
//!
//! Invariant: the handlers are installed when [`shutdown_signal`] returns,
//! not when the future is first polled, so a signal that arrives between
//! the two is not lost (and does not kill the process).

use std::future::Future;

/// Which signal ended the wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// SIGTERM (systemd, docker stop, kill).
    Terminate,
    /// SIGINT (Ctrl-C).
    Interrupt,
}

/// Installs the handlers and returns a future that resolves on the first
/// SIGTERM or SIGINT. Needs a tokio runtime.
pub fn shutdown_signal() -> std::io::Result<impl Future<Output = Signal> + Send + 'static> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate())?;
        let mut int = signal(SignalKind::interrupt())?;
        Ok(async move {
            tokio::select! {
                _ = term.recv() => Signal::Terminate,
                _ = int.recv() => Signal::Interrupt,
            }
        })
    }
    #[cfg(not(unix))]
    {
        Ok(async {
            let _ = tokio::signal::ctrl_c().await;
            Signal::Interrupt
        })
    }
}

/// [`shutdown_signal`] as a plain `()` future for `run`; if the handlers
/// cannot be installed, waits for Ctrl-C alone.
pub async fn terminated() {
    match shutdown_signal() {
        Ok(wait) => {
            let got = wait.await;
            tracing::info!(signal = ?got, "shutdown signal");
        }
        Err(e) => {
            tracing::warn!(error = %e, "cannot install the SIGTERM handler; waiting for Ctrl-C");
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn resolves_on_sigterm_sent_to_this_process() {
        let wait = shutdown_signal().unwrap();
        let status = std::process::Command::new("kill")
            .arg("-TERM")
            .arg(std::process::id().to_string())
            .status()
            .unwrap();
        assert!(status.success());
        let got = tokio::time::timeout(Duration::from_secs(10), wait)
            .await
            .expect("the signal future resolves");
        assert_eq!(got, Signal::Terminate);
    }
}
