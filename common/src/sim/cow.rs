//! The emulated cluster of workstations (`paravol bench cow`, seed §7.3)
//! as the simulator sees it: N nodes, each with a CPU quota (a fraction of
//! one core of this machine) and its own full-duplex link of a given rate
//! to a switch, running the same job the testbed runs.
//!
//! The prediction uses the calibrated [`CostModel`] slowed down by the
//! quota (a node with 0.25 of a core does a chunk of work in 4 times the
//! calibrated time), so the CPU cost of handling a message is scaled the
//! same way; the link is [`Medium::Switched`] at the shaped rate, as the
//! testbed's bridge with one HTB-shaped veth per host is.
//!
//! Invariants:
//! - the prediction is a plain simulation of the resolved job: the same
//!   `JobPlan::for_job` and `simulate` every other scenario uses;
//! - efficiency is `T(1) / (n · T(n))` for frame times at the same link,
//!   the definition the measured rows use.

use std::sync::Arc;

use crate::job::ResolvedJob;
use crate::schedule::{JobPlan, NodeId};
use crate::sim::{CostModel, Medium, NetworkConfig, SimConfig, SimError, SimResult, simulate};
use crate::source::CellSource;

/// Wire latency of one hop through the testbed's bridge (veth, bridge,
/// veth, and the TCP/TLS stack on both ends), nanoseconds.
pub const TESTBED_LATENCY_NS: u64 = 100_000;

/// CPU time of sending or receiving one message on one full core of this
/// machine (gRPC framing and TLS), nanoseconds; the `fast-ethernet`
/// preset's figure, divided by the quota for a workstation.
pub const TESTBED_STARTUP_NS: u64 = 20_000;

/// One emulated workstation: its CPU share and its link.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Workstation {
    /// Cores of this machine the workstation may use (cgroup CFS quota
    /// over period), e.g. 0.25.
    pub quota_cores: f64,
    /// Its link rate in Mbit/s, each way.
    pub link_mbit: f64,
}

impl Workstation {
    /// The simulator configuration for workstations like this one, with
    /// the compute model `cost` (from `paravol sim calibrate`).
    pub fn sim_config(&self, cost: &CostModel) -> SimConfig {
        let slowdown = 1.0 / self.quota_cores.max(1e-3);
        SimConfig {
            network: NetworkConfig {
                medium: Medium::Switched,
                bandwidth_bytes_per_s: self.link_mbit * 1e6 / 8.0,
                latency_ns: TESTBED_LATENCY_NS,
                startup_ns: (TESTBED_STARTUP_NS as f64 * slowdown).round() as u64,
            },
            cost: CostModel {
                slowdown: cost.slowdown * slowdown,
                ..cost.clone()
            },
            check_invariants: false,
            lanes: 1,
        }
    }
}

/// Simulates `job` on `nodes` workstations like `station`.
pub fn predict(
    job: &ResolvedJob,
    source: &dyn CellSource,
    nodes: u32,
    station: &Workstation,
    cost: &CostModel,
) -> Result<SimResult, SimError> {
    let ids: Vec<NodeId> = (0..nodes.max(1)).map(NodeId).collect();
    let plan = JobPlan::for_job(job, source, &ids)?;
    simulate(Arc::new(plan), source, &station.sim_config(cost))
}

/// Parallel efficiency of `n` nodes: `t1 / (n · tn)` (1 is linear
/// speedup); 0 when a time is not positive.
pub fn efficiency(t1: f64, tn: f64, n: u32) -> f64 {
    if t1 > 0.0 && tn > 0.0 && n > 0 {
        t1 / (f64::from(n) * tn)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::{DatasetSpec, ExecutionSpec, JobSpec};
    use crate::schedule::SchedulerKind;

    #[test]
    fn a_quota_slows_compute_and_messages_and_the_link_is_the_rate() {
        let station = Workstation {
            quota_cores: 0.25,
            link_mbit: 10.0,
        };
        let c = station.sim_config(&CostModel::default());
        assert_eq!(c.cost.slowdown, 4.0);
        assert_eq!(c.network.startup_ns, 4 * TESTBED_STARTUP_NS);
        assert_eq!(c.network.bandwidth_bytes_per_s, 1.25e6);
        assert_eq!(c.network.medium, Medium::Switched);
        assert_eq!(efficiency(8.0, 1.0, 8), 1.0);
        assert_eq!(efficiency(8.0, 2.0, 8), 0.5);
        assert_eq!(efficiency(8.0, 0.0, 8), 0.0);
    }

    #[test]
    fn a_slower_link_never_predicts_a_faster_cluster() {
        let mut spec = JobSpec::with_dataset(DatasetSpec {
            scene: Some("simple".into()),
            size: Some(32),
            ..DatasetSpec::default()
        });
        spec.image.width = 32;
        spec.image.height = 32;
        spec.path = crate::camera::ViewPath::orbit(crate::camera::Axis::Y, 0.0, 1.0, 4);
        spec.execution = ExecutionSpec {
            algorithm: SchedulerKind::RayFront,
            cell_size: Some(8),
            ..ExecutionSpec::default()
        };
        let job = spec.resolve(&crate::job::ScenesOnly).unwrap();
        let source = job.open_source().unwrap();
        let time = |mbit: f64| {
            let station = Workstation {
                quota_cores: 0.25,
                link_mbit: mbit,
            };
            let r = predict(&job, source.as_ref(), 2, &station, &CostModel::default()).unwrap();
            assert_eq!((r.nodes, r.frames.len()), (2, 4));
            r.total_ns
        };
        assert!(time(10.0) >= time(100.0));
    }
}
