//! Integration tests: motor.
