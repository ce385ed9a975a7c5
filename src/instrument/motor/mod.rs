//! TDC001 DC servo controller driving a CR1-Z7 rotation stage, over the Thorlabs APT protocol.
//!
//! Three layers and an emulator:
//! - [`codec`]: pure bytes ⇄ [`codec::Message`]; resynchronises on garbage.
//! - [`transport`]: owns the serial port (115200 8N1, RTS/CTS), frames with the codec, bounds
//!   every write.
//! - [`actor`]: one task owns the transport; [`MotorHandle`] (cloneable) sends it commands with
//!   a oneshot reply. It routes unsolicited MOVE_COMPLETED and status frames, keeps the
//!   controller's status messages alive, enforces soft limits and forbidden ranges, and
//!   reconnects after a USB unplug.
//! - [`emulator`]: the same protocol on a pseudo-terminal, for tests and `--sim` mode.
//! - [`ports`]: the machine's serial ports with their USB ids, the TDC001s marked
//!   (`gonio motor list`, `GET /api/v1/instrument/ports`).
//!
//! Angles are degrees at this interface ([`MotorConfig`], [`MotorStatus`]) and encoder counts on
//! the wire, counts = counts_per_degree × deg.
//!
//! # Bench check of counts per degree
//! Sources disagree on the CR1-Z7 (1638.4 counts/deg from Thorlabs' stage configuration,
//! 12288 elsewhere), so it is configuration. To check a stage: mark the rotating platform
//! against the fixed base, then `gonio motor --port /dev/ttyUSB0 home`, and
//! `gonio motor --port /dev/ttyUSB0 --soft-max 370 move 360`. The mark must come back to
//! where it was after exactly one turn; with the wrong value the stage turns 7.5× too far or
//! too short, which cannot be missed. A finer check: `move 90` and read the stage's vernier.

pub mod actor;
pub mod codec;
pub mod config;
pub mod emulator;
pub mod error;
pub mod ports;
pub mod transport;

pub use actor::{HwInfo, LinkState, MotorHandle, MotorStatus};
pub use config::{LimitViolation, Limits, MotorConfig, Scaling, Timeouts};
pub use error::{MotorError, TransportError};
