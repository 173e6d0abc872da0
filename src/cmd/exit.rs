//! Exit statuses a script can act on, and the errors that carry them.
//!
//! | status | meaning |
//! | --- | --- |
//! | 0 | success (for `health`: SERVING) |
//! | 1 | any other error |
//! | 2 | bad command line (clap) |
//! | 3 | the job was refused: invalid locally, or refused by the coordinator (a bad spec or token) |
//! | 4 | the coordinator (or the daemon `health` asked) is unreachable |
//! | 5 | the job failed |
//! | 6 | the job was cancelled |
//! | 7 | `health`: the daemon answers but is not SERVING |
//! | 130 | interrupted (Ctrl-C); a submitted job goes on |
//!
//! Invariants:
//! - the table above is the one in docs/cli.md and README.md, and
//!   [`Code`]'s values are its statuses;
//! - an [`Exit`] anywhere in an error's chain decides the status, and is
//!   printed as one line (its message, then its hint) without causes.

use std::fmt;

/// An exit status with a meaning.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Code {
    /// Any other error.
    Failure = 1,
    /// The job was refused (invalid, or refused by the coordinator).
    Refused = 3,
    /// The coordinator or daemon could not be reached.
    Unreachable = 4,
    /// The job failed.
    JobFailed = 5,
    /// The job was cancelled.
    Cancelled = 6,
    /// `health`: the daemon is not SERVING.
    NotServing = 7,
    /// Interrupted by Ctrl-C.
    Interrupted = 130,
}

/// An error that ends the program with a [`Code`].
#[derive(Debug, Clone)]
pub struct Exit {
    /// The status.
    pub code: Code,
    /// What happened, one line.
    pub message: String,
    /// What to do about it, if anything.
    pub hint: Option<String>,
}

impl Exit {
    /// An exit with `code` and `message`.
    pub fn new(code: Code, message: impl Into<String>) -> Exit {
        Exit {
            code,
            message: message.into(),
            hint: None,
        }
    }

    /// The same, with a hint.
    pub fn hint(mut self, hint: impl Into<String>) -> Exit {
        self.hint = Some(hint.into());
        self
    }
}

impl fmt::Display for Exit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)?;
        if let Some(h) = &self.hint {
            write!(f, "; {h}")?;
        }
        Ok(())
    }
}

impl std::error::Error for Exit {}

/// The [`Exit`] in an error's chain, if any.
pub fn exit_of(err: &anyhow::Error) -> Option<&Exit> {
    err.chain().find_map(|e| e.downcast_ref::<Exit>())
}

/// The status an error ends the program with.
pub fn status(err: &anyhow::Error) -> u8 {
    exit_of(err).map_or(Code::Failure as u8, |e| e.code as u8)
}

/// The deepest cause of an error: for a refused connection, "Connection
/// refused (os error 111)" rather than "transport error".
pub fn root_cause(err: &(dyn std::error::Error + 'static)) -> String {
    let mut last: &(dyn std::error::Error + 'static) = err;
    while let Some(next) = last.source() {
        last = next;
    }
    last.to_string()
}

/// The causes worth printing: each one that does not repeat the text of the
/// one before it (tonic and hyper nest the same failure several times).
pub fn distinct_causes(err: &anyhow::Error) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if text.is_empty() || out.iter().any(|o| o.contains(&text)) {
            continue;
        }
        out.push(text);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;

    #[test]
    fn an_exit_under_context_decides_the_status() {
        let err = Err::<(), _>(Exit::new(Code::Cancelled, "job 3 was cancelled"))
            .context("following job 3")
            .unwrap_err();
        assert_eq!(status(&err), 6);
        assert_eq!(exit_of(&err).map(|e| e.code), Some(Code::Cancelled));
        assert_eq!(status(&anyhow::anyhow!("plain")), 1);
    }

    #[test]
    fn repeated_causes_are_printed_once() {
        let err = Err::<(), _>(anyhow::anyhow!("connection refused"))
            .context("tcp connect error: connection refused")
            .context("transport error")
            .unwrap_err();
        assert_eq!(
            distinct_causes(&err),
            vec!["transport error", "tcp connect error: connection refused"]
        );
    }
}
