//! Small statistics shared by the benches and the simulator's front ends:
//! the spread of a set of timings and the Pareto front of (time, accuracy)
//! points.
//!
//! Invariant: every function here is pure and deterministic on its input
//! (no clock, no randomness), so reports built from them are reproducible.

pub mod pareto;
pub mod spread;

pub use pareto::{Ties, dominates, front_line, pareto_front};
pub use spread::Spread;
