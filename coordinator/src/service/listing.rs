//! What the service lists and serves: jobs, live workers, and the files
//! of a job (frames and the animation), with the one naming of frame
//! files.
//!
//! Invariant: a file is served only by a name [`frame_name`] writes (any
//! frame number, `frame_0007.png`, `frame_12345.png`) or
//! `animation.gif`, inside the job's own output directory.

use std::path::{Path, PathBuf};

use super::{JobSummary, Policy, Service, ServiceError, WorkerInfo};
use crate::job_store::JobId;

pub(super) fn frame_name(frame: u32) -> String {
    format!("frame_{frame:04}.png")
}

/// The frame number of a frame file's name (`frame_0007.png`,
/// `frame_12345.png`), only in the form [`frame_name`] writes.
pub(super) fn frame_of_name(name: &str) -> Option<u32> {
    let digits = name.strip_prefix("frame_")?.strip_suffix(".png")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let frame: u32 = digits.parse().ok()?;
    (frame_name(frame) == name).then_some(frame)
}

impl Service {
    /// Jobs, newest first.
    pub fn list(&self) -> Result<Vec<JobSummary>, ServiceError> {
        let rows = self.store.list_jobs()?;
        let mut jobs = Vec::with_capacity(rows.len());
        for r in rows {
            let done = match self.jobs.get(&r.id.0) {
                Some(j) => j.epochs.done.len() as u32,
                None => self.store.frames_done(r.id)?.len() as u32,
            };
            jobs.push(JobSummary {
                job: r.id.0,
                name: r.name,
                state: r.state,
                frames_done: done,
                frames_total: r.frames_total,
                out_dir: self.out_dir(r.id.0),
                error: r.error.unwrap_or_default(),
            });
        }
        Ok(jobs)
    }

    /// A job's output file: `frame_NNNN.png` or `animation.gif`.
    pub fn file_path(&self, job_id: u64, name: &str) -> Result<PathBuf, ServiceError> {
        let valid = name == "animation.gif" || frame_of_name(name).is_some();
        let no_file = || ServiceError::NoSuchFile {
            job: job_id,
            name: name.into(),
        };
        if !valid {
            return Err(no_file());
        }
        if self.store.get_job(JobId(job_id))?.is_none() {
            return Err(ServiceError::NoSuchJob(job_id));
        }
        let path = self.out_dir(job_id).join(name);
        if path.is_file() {
            Ok(path)
        } else {
            Err(no_file())
        }
    }

    /// Where a job's frames go: `state_dir/jobs/<id>`.
    pub fn out_dir(&self, job_id: u64) -> PathBuf {
        self.state_dir.join("jobs").join(job_id.to_string())
    }

    /// Live workers with their counters.
    pub fn list_workers(&self, now_ms: u64) -> Vec<WorkerInfo> {
        self.registry
            .live()
            .into_iter()
            .map(|w| WorkerInfo {
                worker: w.id,
                ready: self.streams.contains_key(&w.id),
                name: w.name,
                grpc_addr: w.grpc_addr,
                quic_addr: w.quic_addr,
                threads: w.threads,
                last_seen_ms_ago: now_ms.saturating_sub(w.last_seen_ms),
                counters: w.counters,
                version: w.version,
            })
            .collect()
    }

    /// The policy for failing jobs and memory.
    pub fn policy(&self) -> Policy {
        self.policy
    }

    /// The data root.
    pub fn data_root(&self) -> &Path {
        &self.data_root
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job_store::JobStore;
    use crate::registry::WorkerHello;

    #[test]
    fn each_worker_is_listed_with_the_version_it_registered_with() {
        let store = JobStore::open_in_memory().unwrap();
        let dir = std::env::temp_dir();
        let mut s = Service::new(store, dir.clone(), dir, 1000, None);
        for (name, version) in [("a", "0.1.0"), ("b", "7.7.7-next")] {
            s.register(
                &WorkerHello {
                    name: name.into(),
                    version: version.into(),
                    ..Default::default()
                },
                5,
            )
            .unwrap();
        }
        let listed: Vec<(String, String)> = s
            .list_workers(10)
            .into_iter()
            .map(|w| (w.name, w.version))
            .collect();
        assert_eq!(
            listed,
            [
                ("a".to_string(), "0.1.0".to_string()),
                ("b".to_string(), "7.7.7-next".to_string())
            ]
        );
        let shown: Vec<String> = s
            .dashboard_snapshot(0, 10)
            .unwrap()
            .workers
            .into_iter()
            .map(|w| w.version)
            .collect();
        assert_eq!(shown, ["0.1.0", "7.7.7-next"]);
    }
}
