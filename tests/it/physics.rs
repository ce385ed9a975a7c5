//! Integration tests: physics.
