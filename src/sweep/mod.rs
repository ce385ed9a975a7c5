//! Goniometric sweeps: plans as data, expanded to steps; the executor is the only part that
//! touches devices.
//!
//! Core types: [`plan::SweepPlan`] (the configured defaults with a request's typed
//! [`plan::PlanOverrides`]) → [`plan::Step`]s (with [`plan::check_limits`] against the stage's
//! [`plan::Limits`] and [`plan::estimate_duration`] for dry runs), the capability traits of
//! [`devices`] ([`Stage`], [`Detector`], failing with [`DeviceError`]) gathered in
//! [`Instruments`], [`rig::open`] (the real or simulated devices from [`rig::RigSettings`]),
//! the [`executor::Executor`] that runs sweep, home and move jobs and reports points and
//! pauses to an [`executor::Recorder`], [`faults`] (faults injected into the simulated
//! devices of a running service) and [`compare`] (measured curve, G, NRMSE).
//!
//! This module writes no state: the service layer implements the recorder and changes sweep
//! and job states. It does not read the configuration file either (`config` depends on it,
//! not the other way round).

pub mod compare;
pub mod devices;
pub mod executor;
pub mod faults;
pub mod plan;
pub mod rig;

pub use devices::{Detector, DeviceError, InstrumentStatus, Instruments, Stage};
