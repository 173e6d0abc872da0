//! Router tests against an in-memory backend.
