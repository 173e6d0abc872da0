//! The web dashboard's [`Backend`] over the coordinator's service: the
//! snapshot, frames, and the cancel and submit actions.
//!
//! Invariants:
//! - cancel and submit call the very service methods the gRPC API calls
//!   (same token check, same validation); a refused job spec names its field;
//! - reads need the read token when one is configured (the submission token
//!   also reads); otherwise they are open, like the read RPCs; tokens are
//!   compared in constant time;
//! - the service lock is held only to copy state out; frame files are read
//!   after it is released.

use paravol_common::job::{JobError, JobSpec};
use paravol_dashboard::{ActionError, Backend, JobId, JobState, Snapshot, tokens_match};

use crate::service::snapshot::job_state;
use crate::service::{ServiceError, Shared};

/// The coordinator as the dashboard sees it.
#[derive(Debug)]
pub struct CoordinatorBackend {
    shared: Shared,
    /// What to add to service times for Unix ms (0: they are Unix ms).
    wall_start_ms: u64,
    read_token: Option<String>,
    changes: tokio::sync::watch::Receiver<()>,
}

impl CoordinatorBackend {
    /// A backend over `shared`; reads need `read_token` (or the submission
    /// token) when it is set.
    pub fn new(shared: Shared, read_token: Option<String>) -> CoordinatorBackend {
        // Service times are already Unix ms (`Shared::now_ms`).
        let wall_start_ms = 0;
        let changes = shared.lock().changes();
        CoordinatorBackend {
            shared,
            wall_start_ms,
            read_token,
            changes,
        }
    }
}

impl Backend for CoordinatorBackend {
    fn snapshot(&self) -> Snapshot {
        let now = self.shared.now_ms();
        match self
            .shared
            .lock()
            .dashboard_snapshot(self.wall_start_ms, now)
        {
            Ok(s) => s,
            Err(e) => {
                tracing::error!(error = %e, "the dashboard cannot read the job store");
                Snapshot {
                    at_unix_ms: self.wall_start_ms + now,
                    ..Snapshot::default()
                }
            }
        }
    }

    fn frame_png(&self, job: JobId, frame: u32) -> Option<Vec<u8>> {
        let path = self.shared.lock().frame_file(job, frame)?;
        std::fs::read(&path)
            .map_err(|e| tracing::warn!(path = %path.display(), error = %e, "reading a frame"))
            .ok()
    }

    fn latest_frames(&self, job: JobId, n: usize) -> Vec<u32> {
        self.shared
            .lock()
            .latest_frames(job, n)
            .unwrap_or_else(|e| {
                tracing::warn!(job, error = %e, "listing a job's frames");
                Vec::new()
            })
    }

    fn cancel(&self, job: JobId, token: &str) -> Result<JobState, ActionError> {
        let now = self.shared.now_ms();
        let cancelled = self
            .shared
            .lock()
            .cancel(job, token, now)
            .map_err(|e| action_error(e, None))?;
        Ok(job_state(cancelled.state))
    }

    fn submit(&self, toml: &str, token: &str) -> Result<JobId, ActionError> {
        let now = self.shared.now_ms();
        // Check the spec (it opens the dataset) off the service's lock.
        let result = (|| {
            let (root, policy) = {
                let s = self.shared.lock();
                s.authorize(token)?;
                (s.data_root().to_path_buf(), s.policy())
            };
            let checked = crate::service::check_submission(toml, &root, policy)?;
            self.shared.lock().enqueue(checked, now)
        })();
        match result {
            Ok(s) => Ok(s.job),
            Err(e @ ServiceError::BadSpec(_)) => {
                // The service reports a refused spec as text (that is what
                // the RPC carries); check the spec again, the same way, for
                // the field at fault.
                let root = self.shared.lock().data_root().to_path_buf();
                let why = JobSpec::from_toml(toml)
                    .and_then(|s| s.resolve(&paravol_daemon::DataRoot::new(&root)))
                    .and_then(|r| r.open_source().map(|_| ()));
                Err(action_error(e, why.err().as_ref()))
            }
            Err(e) => Err(action_error(e, None)),
        }
    }

    fn authorize_read(&self, token: Option<&str>) -> bool {
        let Some(want) = &self.read_token else {
            return true;
        };
        let Some(got) = token else {
            return false;
        };
        tokens_match(want, got) || self.shared.lock().accepts_token(got)
    }

    fn changes(&self) -> Option<tokio::sync::watch::Receiver<()>> {
        Some(self.changes.clone())
    }
}

/// The one mapping from service errors to dashboard errors; `spec` is the
/// structured reason a job spec was refused, when known.
fn action_error(e: ServiceError, spec: Option<&JobError>) -> ActionError {
    match e {
        ServiceError::Unauthorized => ActionError::Unauthorized,
        ServiceError::NoSuchJob(id) => ActionError::NoSuchJob(id),
        ServiceError::BadSpec(text) => {
            let (field, reason) = match spec {
                Some(JobError::Invalid { field, reason }) => (field.clone(), reason.clone()),
                Some(
                    err @ (JobError::OutsideDataRoot { field, .. }
                    | JobError::NotFound { field, .. }),
                ) => (field.clone(), err.to_string()),
                Some(err @ JobError::Store(_)) => ("dataset.store".into(), err.to_string()),
                Some(err @ JobError::TooLarge(_)) => ("spec".into(), err.to_string()),
                Some(err @ JobError::Toml(_)) => ("toml".into(), err.to_string()),
                _ => ("spec".into(), text),
            };
            ActionError::Invalid { field, reason }
        }
        other => ActionError::Internal(other.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refused_specs_name_their_field() {
        let invalid = JobError::Invalid {
            field: "image.width".into(),
            reason: "must be at least 1".into(),
        };
        let e = action_error(ServiceError::BadSpec(invalid.to_string()), Some(&invalid));
        assert_eq!(
            e,
            ActionError::Invalid {
                field: "image.width".into(),
                reason: "must be at least 1".into()
            }
        );
        let toml = JobSpec::from_toml("[image\nwidth = 3").unwrap_err();
        let e = action_error(ServiceError::BadSpec(toml.to_string()), Some(&toml));
        assert!(matches!(e, ActionError::Invalid { field, .. } if field == "toml"));
        assert_eq!(
            action_error(ServiceError::Unauthorized, None),
            ActionError::Unauthorized
        );
        assert_eq!(
            action_error(ServiceError::NoSuchJob(7), None),
            ActionError::NoSuchJob(7)
        );
    }
}
