//! The bricked store (placeholder until the store lands).
