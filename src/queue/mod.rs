//! Durable job queue on a hand-written SQLite table, with explicit state transitions.
