//! Goniometric sweeps: plans as data, expanded to steps; the executor is the only part that touches devices.
