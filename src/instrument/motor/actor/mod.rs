//! The device actor: one task owns the [`Transport`]; callers hold a cloneable [`MotorHandle`]
//! and send it `(command, oneshot reply)` pairs over a channel. No mutex around the port.
//!
//! Flow: [`MotorHandle::connect`] opens the port and runs the connect sequence
//! ([`initialise`]): HW_REQ_INFO (serial, model, firmware), HW_NO_FLASH_PROGRAMMING, enable
//! channel 1 and read it back, set the velocity profile and the homing parameters explicitly and
//! read both back (controllers left with stale parameters have moved the wrong way, and a home
//! velocity of 0 never homes), then HW_START_UPDATEMSGS. The actor task then loops over three
//! sources: commands from handles, frames from the controller, and a 50 ms housekeeping tick.
//!
//! Routing: at most one request that expects a reply (identify, status) is in flight; its
//! reply is recognised by message id, never by arrival order, so unsolicited MOVE_COMPLETED
//! and periodic status frames that arrive meanwhile only update the cached status. A move
//! completes on a MOVE_COMPLETED whose position is within tolerance of the target; an
//! off-target MOVE_COMPLETED (a stale duplicate, or a move that really ended short) is
//! checked against a fresh status before it fails the move. Home completes on MOVE_HOMED
//! followed by a status showing the homed bit.
//!
//! Housekeeping: ACK_DCSTATUSUPDATE every `keepalive_s`; if status frames stop for
//! `status_stale_s` the actor restarts them (HW_START_UPDATEMSGS); if nothing at all arrives
//! for four times that, the link is declared dead. Every request, move, home and stop has a
//! deadline; a move or home that times out is followed by a profiled MOVE_STOP so the stage is
//! left at rest. A stop whose MOVE_STOPPED is lost still succeeds at its deadline if a status
//! received after the stop shows the stage at rest. A motion requested while any stop awaits its MOVE_STOPPED starts only after
//! it, so a late MOVE_STOPPED is never taken for the interruption of the new motion. When the port fails (USB unplug) every waiter gets
//! [`MotorError::Disconnected`] and the actor reopens the port with exponential backoff,
//! repeating the connect sequence (the controller keeps its homed state).
//!
//! Motion safety: `move_to` refuses, before anything is sent, targets outside the soft limits
//! and moves whose path touches a forbidden range. APT absolute moves travel along the
//! position counter, never the short way round, so the path is simply the interval between
//! the current counter angle and the target; forbidden ranges are on the same counter angle
//! (with soft limits inside one turn this is the physical angle).
//!
//! Files: `mod.rs` (the public types, [`MotorHandle`], the actor's state and its loop),
//! `connect.rs` ([`MotorHandle::connect`], [`initialise`]), `routing.rs` (commands, frames,
//! requests, motions and stops), `housekeeping.rs` (keep-alive, stale status, deadlines, link
//! loss and reconnect).

mod connect;
mod housekeeping;
mod routing;

pub use connect::initialise;

use super::codec::{self, DcStatus, Message, status_bits};
use super::config::{MotorConfig, Scaling};
use super::error::{MotorError, TransportError};
use super::transport::Transport;
use routing::{Motion, MotionKind, Request, StopWait};
use serde::Serialize;
use std::collections::VecDeque;
use std::time::{Duration, SystemTime};
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;

/// The single channel of a TDC001.
const CHAN: u8 = 1;
const TICK: Duration = Duration::from_millis(50);

/// Identity of the controller, from HW_GET_INFO.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct HwInfo {
    pub serial: u32,
    pub model: String,
    pub hw_type: u16,
    /// "major.interim.minor".
    pub firmware: String,
    pub notes: String,
    pub hw_version: u16,
    pub mod_state: u16,
    pub channels: u16,
}

impl From<&codec::HwInfoPayload> for HwInfo {
    fn from(p: &codec::HwInfoPayload) -> Self {
        HwInfo {
            serial: p.serial,
            model: codec::text_field(&p.model),
            hw_type: p.hw_type,
            firmware: format!("{}.{}.{}", p.firmware[2], p.firmware[1], p.firmware[0]),
            notes: codec::text_field(&p.notes),
            hw_version: p.hw_version,
            mod_state: p.mod_state,
            channels: p.channels,
        }
    }
}

/// The stage's state as last reported by the controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MotorStatus {
    /// Position counter in degrees (counts / counts_per_degree).
    pub position_deg: f64,
    /// The raw position counter, encoder counts.
    pub position_counts: i32,
    pub homed: bool,
    pub moving: bool,
    /// The controller's status bits (see `codec::status_bits`).
    pub flags: u32,
    /// When the host received the frame this status comes from.
    pub at: SystemTime,
}

impl MotorStatus {
    fn from_dc(s: &DcStatus, scaling: &Scaling) -> MotorStatus {
        MotorStatus {
            position_deg: scaling.counts_to_deg(s.position),
            position_counts: s.position,
            homed: s.status & status_bits::HOMED != 0,
            moving: s.status & status_bits::IN_MOTION != 0,
            flags: s.status,
            at: SystemTime::now(),
        }
    }
}

/// Whether the actor currently has the port open.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum LinkState {
    Connected,
    Reconnecting,
}

type Reply<T> = oneshot::Sender<Result<T, MotorError>>;

enum Command {
    Identify(Reply<HwInfo>),
    Home(Reply<MotorStatus>),
    MoveTo(f64, Reply<MotorStatus>),
    Stop(Reply<MotorStatus>),
    Status(Reply<MotorStatus>),
}

/// Cloneable handle to the motor actor. Dropping the last handle ends the actor, which then
/// stops the controller's status updates and closes the port.
#[derive(Debug, Clone)]
pub struct MotorHandle {
    tx: mpsc::Sender<Command>,
    status: watch::Receiver<Option<MotorStatus>>,
    link: watch::Receiver<LinkState>,
    info: HwInfo,
}

impl MotorHandle {
    async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, MotorError> {
        let (tx, rx) = oneshot::channel();
        self.tx
            .send(make(tx))
            .await
            .map_err(|_| MotorError::ActorGone)?;
        rx.await.map_err(|_| MotorError::ActorGone)?
    }

    /// Asks the controller for its identity (HW_REQ_INFO → HW_GET_INFO).
    pub async fn identify(&self) -> Result<HwInfo, MotorError> {
        self.call(Command::Identify).await
    }

    /// Homes the stage; returns once MOVE_HOMED arrived and a status shows the homed bit.
    pub async fn home(&self) -> Result<MotorStatus, MotorError> {
        self.call(Command::Home).await
    }

    /// Moves to an absolute angle (degrees on the homed counter); returns after MOVE_COMPLETED
    /// at the target. The timeout is derived from distance, velocity and acceleration.
    pub async fn move_to(&self, deg: f64) -> Result<MotorStatus, MotorError> {
        self.call(|r| Command::MoveTo(deg, r)).await
    }

    /// Profiled stop; returns the status of MOVE_STOPPED. A move in progress fails with
    /// [`MotorError::Interrupted`].
    pub async fn stop(&self) -> Result<MotorStatus, MotorError> {
        self.call(Command::Stop).await
    }

    /// A fresh status from the controller (MOT_REQ_DCSTATUSUPDATE).
    pub async fn status(&self) -> Result<MotorStatus, MotorError> {
        self.call(Command::Status).await
    }

    /// The last status received, without asking the controller (None never after connect).
    pub fn last_status(&self) -> Option<MotorStatus> {
        *self.status.borrow()
    }

    /// Whether the actor has the port open right now.
    pub fn link_state(&self) -> LinkState {
        *self.link.borrow()
    }

    /// Waits until the link state is `state` (e.g. after an unplug, until reconnected).
    pub async fn wait_for_link(&mut self, state: LinkState) -> Result<(), MotorError> {
        self.link
            .wait_for(|s| *s == state)
            .await
            .map_err(|_| MotorError::ActorGone)?;
        Ok(())
    }

    /// The identity read at connect.
    pub fn info(&self) -> &HwInfo {
        &self.info
    }
}

struct Actor {
    port: String,
    cfg: MotorConfig,
    scaling: Scaling,
    rx: mpsc::Receiver<Command>,
    status_tx: watch::Sender<Option<MotorStatus>>,
    link_tx: watch::Sender<LinkState>,
    link: Option<Transport>,
    reconnect_at: Instant,
    backoff: Duration,
    last_dc: DcStatus,
    last_frame_at: Instant,
    last_status_at: Instant,
    last_restart_at: Instant,
    last_keepalive: Instant,
    /// Front entry is the one in flight.
    requests: VecDeque<Request>,
    motion: Option<Motion>,
    stops: Vec<StopWait>,
    /// A motion asked for while a stop is outstanding: started once MOVE_STOPPED arrived, so
    /// that MOVE_STOPPED cannot be taken for the new motion's interruption.
    deferred: Option<(MotionKind, Reply<MotorStatus>)>,
}

async fn recv_on(link: &mut Option<Transport>) -> Result<codec::Frame, TransportError> {
    match link {
        Some(t) => t.recv().await,
        None => std::future::pending().await,
    }
}

impl Actor {
    async fn run(mut self) {
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                cmd = self.rx.recv() => match cmd {
                    Some(cmd) => self.on_command(cmd).await,
                    None => break,
                },
                frame = recv_on(&mut self.link) => match frame {
                    Ok(frame) => self.on_frame(frame).await,
                    Err(e) => self.link_lost(e.to_string()),
                },
                _ = tick.tick() => self.housekeeping().await,
            }
        }
        if let Some(t) = self.link.as_mut() {
            // Be a polite host: the controller need not keep streaming to nobody.
            let _ = t.send(&Message::HwStopUpdateMsgs).await;
        }
        tracing::debug!(port = %self.port, "motor actor ended");
    }

    fn disconnected(&self) -> MotorError {
        MotorError::Disconnected {
            port: self.port.clone(),
        }
    }

    fn status(&self) -> MotorStatus {
        MotorStatus::from_dc(&self.last_dc, &self.scaling)
    }

    /// Sends on the link; a failure takes the link down and is returned for the caller's reply.
    async fn send(&mut self, msg: Message) -> Result<(), MotorError> {
        let Some(t) = self.link.as_mut() else {
            return Err(self.disconnected());
        };
        match t.send(&msg).await {
            Ok(()) => Ok(()),
            Err(e) => {
                let text = e.to_string();
                self.link_lost(text);
                Err(e.into())
            }
        }
    }
}

/// The first forbidden range that the path from `from` to `to` (degrees) touches, if any
/// ([`super::Limits::crossed`], the one definition the plan check and the API share).
pub fn crossed_forbidden(from: f64, to: f64, forbidden: &[(f64, f64)]) -> Option<(f64, f64)> {
    super::config::Limits {
        soft_min_deg: f64::NEG_INFINITY,
        soft_max_deg: f64::INFINITY,
        forbidden_deg: forbidden.to_vec(),
        velocity_deg_s: 1.0,
        acceleration_deg_s2: 1.0,
    }
    .crossed(from, to)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forbidden_path_checks() {
        let f = [(80.0, 100.0)];
        assert_eq!(crossed_forbidden(0.0, 90.0, &f), Some((80.0, 100.0)));
        assert_eq!(crossed_forbidden(0.0, 120.0, &f), Some((80.0, 100.0)));
        assert_eq!(crossed_forbidden(120.0, 0.0, &f), Some((80.0, 100.0)));
        assert_eq!(crossed_forbidden(0.0, 79.9, &f), None);
        assert_eq!(crossed_forbidden(100.1, 150.0, &f), None);
        assert_eq!(crossed_forbidden(0.0, 80.0, &f), Some((80.0, 100.0)));
    }

    #[test]
    fn hw_info_firmware_is_major_interim_minor() {
        let p = codec::HwInfoPayload {
            serial: 83_812_345,
            model: codec::to_text_field("TDC001"),
            hw_type: 16,
            firmware: [7, 0, 2, 0],
            notes: codec::to_text_field("APT DC Motor Controller"),
            hw_version: 3,
            mod_state: 0,
            channels: 1,
        };
        let info = HwInfo::from(&p);
        assert_eq!(info.firmware, "2.0.7");
        assert_eq!(info.model, "TDC001");
        assert_eq!(info.notes, "APT DC Motor Controller");
    }
}
