//! Integration tests: afm.
