//! Connect with backoff: retry an async attempt with doubling delays up to
//! a ceiling, forever or until a deadline. The worker's registration, its
//! peer lanes and the demo's wait for a starting coordinator use it.
//!
//! Invariant: time is tokio's clock, so tests drive it with
//! `tokio::time::pause()`; a failed attempt is logged, never a panic.

use std::fmt::Display;
use std::future::Future;
use std::time::Duration;

/// How to retry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    /// The first delay.
    pub first: Duration,
    /// The longest delay.
    pub max: Duration,
    /// Give up (return the last error) once this long has passed since the
    /// first attempt; `None`: retry for ever.
    pub give_up_after: Option<Duration>,
}

impl Backoff {
    /// Doubling delays from `first` to `max`, for ever.
    pub fn new(first: Duration, max: Duration) -> Backoff {
        Backoff {
            first,
            max,
            give_up_after: None,
        }
    }

    /// The same delays, giving up after `limit`.
    pub fn give_up_after(self, limit: Duration) -> Backoff {
        Backoff {
            give_up_after: Some(limit),
            ..self
        }
    }

    /// The delay after `failures` failed attempts (1 for the first).
    pub fn delay(&self, failures: u32) -> Duration {
        let doublings = failures.saturating_sub(1).min(30);
        self.first.saturating_mul(1u32 << doublings).min(self.max)
    }
}

/// Calls `attempt` until it succeeds (or the policy gives up), sleeping the
/// policy's delay between tries. `what` names the target in the logs: the
/// first failure is a warning, later ones are debug lines.
pub async fn connect_with_backoff<T, E, F, Fut>(
    what: &str,
    policy: Backoff,
    mut attempt: F,
) -> Result<T, E>
where
    E: Display,
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, E>>,
{
    let started = tokio::time::Instant::now();
    let mut failures = 0u32;
    loop {
        match attempt().await {
            Ok(v) => return Ok(v),
            Err(e) => {
                if policy
                    .give_up_after
                    .is_some_and(|limit| started.elapsed() >= limit)
                {
                    return Err(e);
                }
                failures = failures.saturating_add(1);
                if failures == 1 {
                    tracing::warn!(target = what, error = %e, "cannot connect; retrying");
                } else {
                    tracing::debug!(target = what, error = %e, failures, "cannot connect; retrying");
                }
                tokio::time::sleep(policy.delay(failures)).await;
            }
        }
    }
}

/// [`connect_with_backoff`] for ever: returns the value once an attempt
/// succeeds (any deadline in `policy` is ignored).
pub async fn connect_forever<T, E, F, Fut>(what: &str, policy: Backoff, mut attempt: F) -> T
where
    E: Display,
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, E>>,
{
    let policy = Backoff {
        give_up_after: None,
        ..policy
    };
    loop {
        if let Ok(v) = connect_with_backoff(what, policy, &mut attempt).await {
            return v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    #[test]
    fn delays_double_up_to_the_ceiling() {
        let b = Backoff::new(Duration::from_millis(100), Duration::from_secs(2));
        let ms: Vec<u128> = (1..=7).map(|f| b.delay(f).as_millis()).collect();
        assert_eq!(ms, vec![100, 200, 400, 800, 1600, 2000, 2000]);
        assert_eq!(b.delay(u32::MAX), Duration::from_secs(2));
    }

    #[tokio::test(start_paused = true)]
    async fn retries_until_the_attempt_succeeds() {
        let tries = Cell::new(0u32);
        let start = tokio::time::Instant::now();
        let policy = Backoff::new(Duration::from_millis(100), Duration::from_millis(300));
        let got: Result<&str, String> = connect_with_backoff("test", policy, || {
            tries.set(tries.get() + 1);
            let n = tries.get();
            async move {
                if n < 5 {
                    Err(format!("try {n}"))
                } else {
                    Ok("up")
                }
            }
        })
        .await;
        assert_eq!(got, Ok("up"));
        assert_eq!(tries.get(), 5);
        // Slept 100 + 200 + 300 + 300 ms of paused time.
        assert_eq!(start.elapsed(), Duration::from_millis(900));
    }

    #[tokio::test(start_paused = true)]
    async fn forever_ignores_the_deadline() {
        let tries = Cell::new(0u32);
        let policy = Backoff::new(Duration::from_millis(10), Duration::from_millis(10))
            .give_up_after(Duration::ZERO);
        let got = connect_forever("test", policy, || {
            tries.set(tries.get() + 1);
            let n = tries.get();
            async move { if n < 4 { Err("no") } else { Ok(n) } }
        })
        .await;
        assert_eq!(got, 4);
    }

    #[tokio::test(start_paused = true)]
    async fn gives_up_after_the_deadline_with_the_last_error() {
        let tries = Cell::new(0u32);
        let policy = Backoff::new(Duration::from_millis(100), Duration::from_millis(100))
            .give_up_after(Duration::from_millis(450));
        let got: Result<(), String> = connect_with_backoff("test", policy, || {
            tries.set(tries.get() + 1);
            let n = tries.get();
            async move { Err(format!("refused {n}")) }
        })
        .await;
        // Tries at 0, 100, 200, 300, 400 and 500 ms; the last is past the limit.
        assert_eq!(got, Err("refused 6".to_string()));
    }
}
