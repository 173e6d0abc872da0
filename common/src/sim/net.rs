//! The simulated network: per-message start-up cost, per-link bandwidth,
//! latency; a switch (full-duplex link per node) or one shared medium (an
//! Ethernet bus, seed §7.3).
//!
//! Invariants:
//! - deterministic: the arrival time of a message depends only on the
//!   configuration and the send times and sizes of earlier messages;
//! - FIFO per ordered pair of nodes (the cell protocol relies on it): a
//!   message never arrives before one sent earlier on the same pair.

use serde::{Deserialize, Serialize};

/// The interconnect topology.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Medium {
    /// A switch: each node has its own full-duplex link.
    Switched,
    /// One shared medium: every message takes the bus in turn.
    Bus,
}

/// Network parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NetworkConfig {
    /// Topology.
    pub medium: Medium,
    /// Bytes per second of one link (or of the bus).
    pub bandwidth_bytes_per_s: f64,
    /// Wire latency, nanoseconds.
    pub latency_ns: u64,
    /// CPU cost of sending or receiving one message, nanoseconds.
    pub startup_ns: u64,
}

impl NetworkConfig {
    /// A named preset: `t3d` (the seed's Cray T3D: 150 MB/s, 1.5 µs start-up),
    /// `gige` (switched gigabit Ethernet), `fast-ethernet` (switched 100 Mbit/s),
    /// `ethernet-bus` (shared 10 Mbit/s Ethernet, seed §7.3).
    pub fn preset(name: &str) -> Option<NetworkConfig> {
        Some(match name {
            "t3d" => NetworkConfig {
                medium: Medium::Switched,
                bandwidth_bytes_per_s: 150e6,
                latency_ns: 1_000,
                startup_ns: 1_500,
            },
            "gige" => NetworkConfig {
                medium: Medium::Switched,
                bandwidth_bytes_per_s: 125e6,
                latency_ns: 50_000,
                startup_ns: 10_000,
            },
            "fast-ethernet" => NetworkConfig {
                medium: Medium::Switched,
                bandwidth_bytes_per_s: 12.5e6,
                latency_ns: 100_000,
                startup_ns: 20_000,
            },
            "ethernet-bus" => NetworkConfig {
                medium: Medium::Bus,
                bandwidth_bytes_per_s: 1.25e6,
                latency_ns: 200_000,
                startup_ns: 50_000,
            },
            _ => return None,
        })
    }

    /// Names of the presets.
    pub const PRESETS: &'static [&'static str] = &["t3d", "gige", "fast-ethernet", "ethernet-bus"];
}

/// Link occupancy.
#[derive(Clone, Debug)]
pub struct Network {
    config: NetworkConfig,
    up_free: Vec<u64>,
    down_free: Vec<u64>,
    bus_free: u64,
    last_arrival: std::collections::HashMap<(u32, u32), u64>,
}

impl Network {
    /// A network of `nodes` nodes.
    pub fn new(config: NetworkConfig, nodes: usize) -> Network {
        Network {
            config,
            up_free: vec![0; nodes],
            down_free: vec![0; nodes],
            bus_free: 0,
            last_arrival: std::collections::HashMap::new(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &NetworkConfig {
        &self.config
    }

    /// Transmission time of `bytes`, ns.
    fn tx(&self, bytes: u64) -> u64 {
        (bytes as f64 * 1e9 / self.config.bandwidth_bytes_per_s).ceil() as u64
    }

    /// Sends `bytes` from `from` to `to` at time `now` (ns); returns the
    /// arrival time.
    pub fn send(&mut self, from: usize, to: usize, bytes: u64, now: u64) -> u64 {
        let tx = self.tx(bytes);
        let arrival = match self.config.medium {
            Medium::Switched => {
                let start = now.max(self.up_free[from]);
                self.up_free[from] = start + tx;
                // Store and forward at the switch onto the receiver's link.
                let at_switch = start + tx + self.config.latency_ns / 2;
                let down = at_switch.max(self.down_free[to]);
                self.down_free[to] = down + tx;
                down + tx + self.config.latency_ns / 2
            }
            Medium::Bus => {
                let start = now.max(self.bus_free);
                self.bus_free = start + tx;
                start + tx + self.config.latency_ns
            }
        };
        let key = (from as u32, to as u32);
        let last = self.last_arrival.get(&key).copied().unwrap_or(0);
        let arrival = arrival.max(last);
        self.last_arrival.insert(key, arrival);
        arrival
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn links_serialise_and_stay_fifo() {
        let cfg = NetworkConfig {
            medium: Medium::Switched,
            bandwidth_bytes_per_s: 1e9,
            latency_ns: 100,
            startup_ns: 0,
        };
        let mut net = Network::new(cfg.clone(), 3);
        // 1000 bytes at 1 GB/s = 1000 ns on each link plus latency.
        assert_eq!(net.send(0, 1, 1000, 0), 2100);
        // The uplink of node 0 is busy until 1000.
        assert_eq!(net.send(0, 2, 1000, 0), 3100);
        // A small message behind a big one on the same pair stays behind it.
        let big = net.send(1, 2, 100_000, 5000);
        let small = net.send(1, 2, 10, 5001);
        assert!(small >= big);
        let mut bus = Network::new(
            NetworkConfig {
                medium: Medium::Bus,
                ..cfg
            },
            3,
        );
        let a = bus.send(0, 1, 1000, 0);
        let b = bus.send(2, 1, 1000, 0);
        assert_eq!(a, 1100);
        assert_eq!(b, 2100, "the bus carries one message at a time");
    }
}
