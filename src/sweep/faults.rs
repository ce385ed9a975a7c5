//! Fault injection into the simulated instruments of a running service, so that an operator
//! (or the fault suite) can see what a sweep does when the lab misbehaves: the APT emulator's
//! "USB cable" pulled and plugged back, its wire faults, and the simulated camera's field
//! failures. [`SimControls`] holds the emulator handle and the camera's [`SimFaults`] that
//! [`super::rig::open`] kept; [`SimControls::apply`] applies one [`InjectFault`].
//!
//! Only simulated devices take faults: a real motor or camera is never touched, and a fault
//! for a device that is not simulated is refused with [`FaultError::NotSimulated`].

use crate::instrument::camera::sim::{SimFault, SimFaults};
use crate::instrument::motor::codec::id;
use crate::instrument::motor::emulator::{EmulatorHandle, Fault};
use std::sync::Arc;
use std::time::Duration;

/// One fault to inject. Counts say how many frames, commands, calls or captures it affects.
#[derive(Debug, Clone, PartialEq)]
pub enum InjectFault {
    /// The emulator's port disappears (its device link is removed, the PTY closed).
    MotorUnplug,
    /// The port comes back (a new PTY behind the same link, as a re-enumerated FTDI device).
    MotorReplug,
    /// The next `count` frames from the controller lose their first byte (garbage on the
    /// wire, which the decoder must skip).
    MotorGarbage { count: u32 },
    /// The next `count` MOVE_COMPLETED frames are not sent.
    MotorLoseMoveCompleted { count: u32 },
    /// The current or next motion freezes without completing until a stop.
    MotorStall,
    /// The controller ignores the next `count` keep-alive ACKs, so its status updates lapse.
    MotorKeepaliveLapse { count: u32 },
    /// The next `count` commands from the host get no reply.
    MotorNoReply { count: u32 },
    /// Disarms every motor wire fault (a pulled cable stays pulled: replug it).
    MotorClear,
    /// The next `count` camera calls fail with PTP Device Busy.
    CameraBusy { count: u32 },
    /// The next capture blocks for `seconds` (longer than the deadline: a timeout).
    CameraTimeout { seconds: f64 },
    /// The next `count` captures deliver half a raw file.
    CameraTruncated { count: u32 },
    /// The next `count` captures are white everywhere.
    CameraSaturated { count: u32 },
    /// The camera vanishes: every call fails with an I/O error until replugged.
    CameraVanish,
    /// The camera is back.
    CameraReplug,
    /// Disarms every camera fault (and replugs it).
    CameraClear,
}

impl InjectFault {
    /// The device the fault is for.
    pub fn device(&self) -> &'static str {
        match self {
            InjectFault::MotorUnplug
            | InjectFault::MotorReplug
            | InjectFault::MotorGarbage { .. }
            | InjectFault::MotorLoseMoveCompleted { .. }
            | InjectFault::MotorStall
            | InjectFault::MotorKeepaliveLapse { .. }
            | InjectFault::MotorNoReply { .. }
            | InjectFault::MotorClear => "motor",
            _ => "camera",
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FaultError {
    #[error(
        "the {device} is not simulated (faults are injected only into `motor.port = \"sim\"` and `camera.backend = \"sim\"`)"
    )]
    NotSimulated { device: &'static str },
    #[error("the motor emulator could not replug its port: {0}")]
    Replug(std::io::Error),
}

/// The simulated devices' fault inputs; `None` for a device that is real.
#[derive(Clone, Default)]
pub struct SimControls {
    pub emulator: Option<Arc<EmulatorHandle>>,
    pub camera: Option<SimFaults>,
}

impl std::fmt::Debug for SimControls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimControls")
            .field("emulator", &self.emulator.is_some())
            .field("camera", &self.camera.is_some())
            .finish()
    }
}

impl SimControls {
    /// Applies `fault`. Blocking for unplug and replug (the emulator thread confirms them,
    /// within 5 s): call from a blocking thread.
    pub fn apply(&self, fault: &InjectFault) -> Result<(), FaultError> {
        let device = fault.device();
        if device == "motor" {
            let emu = self
                .emulator
                .as_ref()
                .ok_or(FaultError::NotSimulated { device })?;
            match *fault {
                InjectFault::MotorUnplug => emu.unplug(),
                InjectFault::MotorReplug => emu.replug().map_err(FaultError::Replug)?,
                InjectFault::MotorGarbage { count } => {
                    emu.inject(Fault::DropBytes { only: None, count })
                }
                InjectFault::MotorLoseMoveCompleted { count } => emu.inject(Fault::DropFrames {
                    only: Some(id::MOT_MOVE_COMPLETED),
                    count,
                }),
                InjectFault::MotorStall => emu.inject(Fault::Stall),
                InjectFault::MotorKeepaliveLapse { count } => {
                    emu.inject(Fault::IgnoreAcks { count })
                }
                InjectFault::MotorNoReply { count } => emu.inject(Fault::NoReply { count }),
                InjectFault::MotorClear => emu.inject(Fault::Clear),
                _ => unreachable!("device() says motor"),
            }
            return Ok(());
        }
        let cam = self
            .camera
            .as_ref()
            .ok_or(FaultError::NotSimulated { device })?;
        match *fault {
            InjectFault::CameraBusy { count } => cam.inject(SimFault::Busy(count)),
            InjectFault::CameraTimeout { seconds } => {
                cam.inject(SimFault::Hang(Duration::from_secs_f64(seconds)))
            }
            InjectFault::CameraTruncated { count } => cam.inject(SimFault::Truncated(count)),
            InjectFault::CameraSaturated { count } => cam.inject(SimFault::Saturated(count)),
            InjectFault::CameraVanish => cam.inject(SimFault::Unplugged),
            InjectFault::CameraReplug => cam.replug(),
            InjectFault::CameraClear => cam.clear(),
            _ => unreachable!("device() says camera"),
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_device_that_is_not_simulated_refuses_faults() {
        let none = SimControls::default();
        for f in [InjectFault::MotorUnplug, InjectFault::CameraVanish] {
            let dev = f.device();
            match none.apply(&f) {
                Err(FaultError::NotSimulated { device }) => assert_eq!(device, dev),
                other => panic!("{f:?}: {other:?}"),
            }
        }
    }
}
