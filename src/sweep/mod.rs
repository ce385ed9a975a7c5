//! Goniometric sweeps: plans as data, expanded to steps; the executor is the only part that
//! touches devices.
//!
//! Core types: [`plan::SweepPlan`] → [`plan::Step`]s (with [`plan::check_limits`] and
//! [`plan::estimate_duration`] for dry runs), the capability traits of [`devices`]
//! ([`Stage`], [`Detector`]) gathered in [`Instruments`], the [`executor::InstrumentRunner`]
//! that runs sweep, home and move jobs, and [`compare`] (measured curve, G, NRMSE).

pub mod compare;
pub mod devices;
pub mod executor;
pub mod plan;
pub mod rig;

pub use devices::{Detector, InstrumentStatus, Instruments, Stage};
