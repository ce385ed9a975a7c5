//! Errors of the motor layers: [`TransportError`] (the serial port) wrapped by [`MotorError`]
//! (the device actor), each with the port, command or value it is about.

use super::config::ConfigError;
use std::time::Duration;

/// Failures of the serial transport.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("cannot open serial port {port}: {source}")]
    Open {
        port: String,
        #[source]
        source: tokio_serial::Error,
    },
    #[error("serial port {port}: {op} failed: {source}")]
    Io {
        port: String,
        op: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("serial port {port}: writing {msg} timed out after {after:?}")]
    WriteTimeout {
        port: String,
        msg: &'static str,
        after: Duration,
    },
    #[error("serial port {port} closed (device unplugged?)")]
    Closed { port: String },
}

/// Failures of motor commands. Every wait of the driver is bounded and ends in one of these.
#[derive(Debug, thiserror::Error)]
pub enum MotorError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(
        "{command}: no reply ({expected}) from the controller on {port} after {attempts} attempts"
    )]
    NoReply {
        port: String,
        command: &'static str,
        expected: &'static str,
        attempts: u32,
    },
    #[error("{command}: the controller did not confirm within {after:?} (port {port})")]
    Timeout {
        port: String,
        command: &'static str,
        after: Duration,
    },
    #[error(
        "move to {target_deg}° refused: outside the soft limits [{min_deg}°, {max_deg}°] (configuration soft_limits_deg)"
    )]
    SoftLimit {
        target_deg: f64,
        min_deg: f64,
        max_deg: f64,
    },
    #[error(
        "move from {from_deg:.4}° to {target_deg}° refused: the path crosses the forbidden range [{range_deg:?}]° (configuration forbidden_deg)"
    )]
    Forbidden {
        from_deg: f64,
        target_deg: f64,
        range_deg: (f64, f64),
    },
    #[error("move to {target_deg} refused: the target is not a finite angle")]
    BadTarget { target_deg: f64 },
    #[error("move refused: the stage is not homed (run home first)")]
    NotHomed,
    #[error("{command} refused: {running} is still running (stop it first)")]
    Busy {
        command: &'static str,
        running: &'static str,
    },
    #[error(
        "{command} interrupted: the controller stopped the stage at {position_deg:.4}° (status 0x{flags:08x})"
    )]
    Interrupted {
        command: &'static str,
        position_deg: f64,
        flags: u32,
    },
    #[error("{command}: limit switch hit at {position_deg:.4}° (status 0x{flags:08x})")]
    LimitSwitch {
        command: &'static str,
        position_deg: f64,
        flags: u32,
    },
    #[error(
        "{command}: the controller reports a motion error at {position_deg:.4}° (status 0x{flags:08x})"
    )]
    MotionError {
        command: &'static str,
        position_deg: f64,
        flags: u32,
    },
    #[error(
        "move to {target_deg}° ended at {position_deg:.4}° (beyond the tolerance of {tolerance_deg}°)"
    )]
    OffTarget {
        target_deg: f64,
        position_deg: f64,
        tolerance_deg: f64,
    },
    #[error("{command}: the controller rejected {offending} with code {code}: {notes}")]
    Controller {
        command: &'static str,
        offending: &'static str,
        code: u16,
        notes: String,
    },
    #[error("connect: the controller kept {what} = {got} after it was set to {sent}")]
    ConfigMismatch {
        what: &'static str,
        sent: String,
        got: String,
    },
    #[error("motor on {port} is disconnected (reconnecting)")]
    Disconnected { port: String },
    #[error("the motor task has ended")]
    ActorGone,
}

impl MotorError {
    /// Whether the same command may succeed if simply tried again later: lost or late frames,
    /// a port that is being reopened. Refusals (limits, not homed, busy), controller error
    /// reports and configuration errors need a change first.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            MotorError::Transport(_)
                | MotorError::NoReply { .. }
                | MotorError::Timeout { .. }
                | MotorError::Disconnected { .. }
        )
    }
}
