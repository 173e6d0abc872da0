//! Checking a submission: the spec parsed and resolved inside the data
//! root, its dataset opened, its frames in flight within the assembly
//! budget. It needs no service, so callers run it off the service's lock
//! and off the runtime's threads.
//!
//! Invariant: a job is queued only as a [`CheckedJob`], which only
//! [`check_submission`] makes.

use std::path::Path;

use paravol_common::job::{JobSpec, ResolvedJob};

use super::{Policy, ServiceError, assembly};

/// A job spec that passed every check of a submission: parsed, resolved
/// inside the data root, its dataset opened, its frames within the
/// assembly budget.
#[derive(Debug)]
pub struct CheckedJob {
    pub(super) spec: JobSpec,
    pub(super) resolved: ResolvedJob,
}

/// Checks a submission without the service (so callers run it off the
/// lock and off the runtime's threads: it opens the dataset).
pub fn check_submission(
    spec_toml: &str,
    data_root: &Path,
    policy: Policy,
) -> Result<CheckedJob, ServiceError> {
    let spec = JobSpec::from_toml(spec_toml).map_err(|e| ServiceError::BadSpec(e.to_string()))?;
    let resolved = spec
        .resolve(&paravol_daemon::DataRoot::new(data_root))
        .map_err(|e| ServiceError::BadSpec(e.to_string()))?;
    in_flight_frames(&resolved, policy.assembly_bytes).map_err(ServiceError::BadSpec)?;
    // Open the dataset now so a missing or corrupt store fails here.
    resolved
        .open_source()
        .map_err(|e| ServiceError::BadSpec(e.to_string()))?;
    Ok(CheckedJob { spec, resolved })
}

/// How many frames of the job may be open at once within `budget`.
pub(super) fn in_flight_frames(resolved: &ResolvedJob, budget: u64) -> Result<usize, String> {
    let per_phase = resolved
        .params
        .frames_per_phase
        .clamp(1, resolved.cameras.len().max(1) as u32);
    assembly::check_budget(
        resolved.width,
        resolved.height,
        per_phase.saturating_add(1),
        budget,
    )
}
