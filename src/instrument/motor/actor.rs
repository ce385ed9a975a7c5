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

use super::codec::{self, DcStatus, HomeParams, Message, StopMode, VelParams, status_bits};
use super::config::{MotorConfig, Scaling, secs, trapezoid_time_s};
use super::error::{MotorError, TransportError};
use super::transport::Transport;
use serde::Serialize;
use std::collections::VecDeque;
use std::time::{Duration, SystemTime};
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;

/// The single channel of a TDC001.
const CHAN: u8 = 1;
const TICK: Duration = Duration::from_millis(50);
/// Homing direction and limit switch written at connect: reverse, onto the reverse switch.
const HOME_DIRECTION_REVERSE: u16 = 2;
const HOME_LIMIT_REVERSE: u16 = 1;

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
    /// Opens `port_path`, runs the connect sequence and starts the actor task. Fails with a
    /// typed error (and no task left behind) if the controller cannot be set up.
    pub async fn connect(port_path: &str, cfg: MotorConfig) -> Result<MotorHandle, MotorError> {
        cfg.validate()?;
        let mut transport = Transport::open(port_path, secs(cfg.timeouts.write_s)).await?;
        let (info, dc) = initialise(&mut transport, &cfg).await?;
        let scaling = cfg.scaling();
        tracing::info!(
            port = port_path,
            serial = info.serial,
            model = %info.model,
            firmware = %info.firmware,
            "motor controller connected"
        );
        let (tx, rx) = mpsc::channel(32);
        let (status_tx, status) = watch::channel(Some(MotorStatus::from_dc(&dc, &scaling)));
        let (link_tx, link) = watch::channel(LinkState::Connected);
        let now = Instant::now();
        let actor = Actor {
            port: port_path.to_string(),
            scaling,
            cfg,
            rx,
            status_tx,
            link_tx,
            link: Some(transport),
            reconnect_at: now,
            backoff: Duration::ZERO,
            last_dc: dc,
            last_frame_at: now,
            last_status_at: now,
            last_restart_at: now,
            last_keepalive: now,
            requests: VecDeque::new(),
            motion: None,
            stops: Vec::new(),
            deferred: None,
        };
        tokio::spawn(actor.run());
        Ok(MotorHandle {
            tx,
            status,
            link,
            info,
        })
    }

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

/// Sends `msg` and waits for the first frame `pick` accepts, retrying on timeout. Frames it
/// does not want (periodic status, unsolicited completions) are skipped; a HW_RICHRESPONSE
/// about `msg` fails the exchange. Used by the connect sequence, before the actor loop runs.
async fn exchange<T>(
    t: &mut Transport,
    cfg: &MotorConfig,
    msg: Message,
    expected: &'static str,
    mut pick: impl FnMut(&Message) -> Option<T>,
) -> Result<T, MotorError> {
    let attempts = cfg.timeouts.attempts;
    for attempt in 1..=attempts {
        t.send(&msg).await?;
        let deadline = Instant::now() + secs(cfg.timeouts.reply_s);
        loop {
            match tokio::time::timeout_at(deadline, t.recv()).await {
                Ok(Ok(frame)) => {
                    if let Some(v) = pick(&frame.msg) {
                        return Ok(v);
                    }
                    if let Message::HwRichResponse(r) = &frame.msg
                        && r.msg_ident == msg.id()
                    {
                        return Err(controller_error("connect", r));
                    }
                }
                Ok(Err(e)) => return Err(e.into()),
                Err(_) => {
                    tracing::debug!(request = msg.name(), attempt, "no reply yet");
                    break;
                }
            }
        }
    }
    Err(MotorError::NoReply {
        port: t.port().to_string(),
        command: msg.name(),
        expected,
        attempts,
    })
}

fn controller_error(command: &'static str, r: &codec::RichResponse) -> MotorError {
    MotorError::Controller {
        command,
        offending: codec::name_of(r.msg_ident),
        code: r.code,
        notes: codec::text_field(&r.notes),
    }
}

/// The connect sequence (see the module doc). Returns the identity and a first status.
pub async fn initialise(
    t: &mut Transport,
    cfg: &MotorConfig,
) -> Result<(HwInfo, DcStatus), MotorError> {
    let scaling = cfg.scaling();
    let info = exchange(t, cfg, Message::HwReqInfo, "HW_GET_INFO", |m| match m {
        Message::HwGetInfo(p) => Some(HwInfo::from(&**p)),
        _ => None,
    })
    .await?;
    t.send(&Message::HwNoFlashProgramming).await?;
    t.send(&Message::ModSetChanEnableState {
        chan: CHAN,
        enabled: true,
    })
    .await?;
    let enabled = exchange(
        t,
        cfg,
        Message::ModReqChanEnableState { chan: CHAN },
        "MOD_GET_CHANENABLESTATE",
        |m| match m {
            Message::ModGetChanEnableState { enabled, .. } => Some(*enabled),
            _ => None,
        },
    )
    .await?;
    if !enabled {
        return Err(MotorError::ConfigMismatch {
            what: "channel 1 enable state",
            sent: "enabled".into(),
            got: "disabled".into(),
        });
    }
    let vel = VelParams {
        chan: u16::from(CHAN),
        min_velocity: 0,
        acceleration: scaling.acceleration_to_apt(cfg.acceleration_deg_s2),
        max_velocity: scaling.velocity_to_apt(cfg.velocity_deg_s),
    };
    t.send(&Message::MotSetVelParams(vel)).await?;
    let got = exchange(
        t,
        cfg,
        Message::MotReqVelParams { chan: CHAN },
        "MOT_GET_VELPARAMS",
        |m| match m {
            Message::MotGetVelParams(v) => Some(*v),
            _ => None,
        },
    )
    .await?;
    if got != vel {
        return Err(MotorError::ConfigMismatch {
            what: "velocity parameters",
            sent: format!("{vel:?}"),
            got: format!("{got:?}"),
        });
    }
    let home = HomeParams {
        chan: u16::from(CHAN),
        direction: HOME_DIRECTION_REVERSE,
        limit_switch: HOME_LIMIT_REVERSE,
        velocity: scaling.velocity_to_apt(cfg.home_velocity_deg_s),
        offset: 0,
    };
    t.send(&Message::MotSetHomeParams(home)).await?;
    let got = exchange(
        t,
        cfg,
        Message::MotReqHomeParams { chan: CHAN },
        "MOT_GET_HOMEPARAMS",
        |m| match m {
            Message::MotGetHomeParams(h) => Some(*h),
            _ => None,
        },
    )
    .await?;
    if got != home {
        return Err(MotorError::ConfigMismatch {
            what: "homing parameters",
            sent: format!("{home:?}"),
            got: format!("{got:?}"),
        });
    }
    t.send(&Message::HwStartUpdateMsgs).await?;
    let dc = exchange(
        t,
        cfg,
        Message::MotReqDcStatusUpdate { chan: CHAN },
        "MOT_GET_DCSTATUSUPDATE",
        |m| match m {
            Message::MotGetDcStatusUpdate(s) => Some(*s),
            _ => None,
        },
    )
    .await?;
    Ok((info, dc))
}

/// A caller's request that expects one reply frame.
enum RequestKind {
    Identify(Reply<HwInfo>),
    Status(Reply<MotorStatus>),
}

struct Request {
    kind: RequestKind,
    attempts: u32,
    /// None until sent.
    deadline: Option<Instant>,
}

impl Request {
    fn message(&self) -> Message {
        match self.kind {
            RequestKind::Identify(_) => Message::HwReqInfo,
            RequestKind::Status(_) => Message::MotReqDcStatusUpdate { chan: CHAN },
        }
    }
    fn expected(&self) -> &'static str {
        match self.kind {
            RequestKind::Identify(_) => "HW_GET_INFO",
            RequestKind::Status(_) => "MOT_GET_DCSTATUSUPDATE",
        }
    }
    fn command(&self) -> &'static str {
        match self.kind {
            RequestKind::Identify(_) => "identify",
            RequestKind::Status(_) => "status",
        }
    }
    fn fail(self, e: MotorError) {
        match self.kind {
            RequestKind::Identify(r) => drop(r.send(Err(e))),
            RequestKind::Status(r) => drop(r.send(Err(e))),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum MotionKind {
    Home,
    Move { target_counts: i32, target_deg: f64 },
}

impl MotionKind {
    fn command(&self) -> &'static str {
        match self {
            MotionKind::Home => "home",
            MotionKind::Move { .. } => "move_to",
        }
    }
    fn message_id(&self) -> u16 {
        match self {
            MotionKind::Home => codec::id::MOT_MOVE_HOME,
            MotionKind::Move { .. } => codec::id::MOT_MOVE_ABSOLUTE,
        }
    }
}

/// A completion message arrived; a fresh status decides the outcome.
struct Confirm {
    deadline: Instant,
    attempts: u32,
}

struct Motion {
    kind: MotionKind,
    deadline: Instant,
    timeout: Duration,
    reply: Reply<MotorStatus>,
    confirm: Option<Confirm>,
}

/// A MOVE_STOP sent, waiting for MOVE_STOPPED; `reply` is None for the driver's own safety
/// stops (after a timeout or a motion error).
struct StopWait {
    sent_at: Instant,
    deadline: Instant,
    timeout: Duration,
    reply: Option<Reply<MotorStatus>>,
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

    async fn on_command(&mut self, cmd: Command) {
        match cmd {
            Command::Identify(r) => self.enqueue(RequestKind::Identify(r)).await,
            Command::Status(r) => self.enqueue(RequestKind::Status(r)).await,
            Command::Home(r) => self.start_motion(MotionKind::Home, r).await,
            Command::MoveTo(deg, r) => match self.check_move(deg) {
                Ok(kind) => self.start_motion(kind, r).await,
                Err(e) => drop(r.send(Err(e))),
            },
            Command::Stop(r) => self.start_stop(r).await,
        }
    }

    async fn enqueue(&mut self, kind: RequestKind) {
        let req = Request {
            kind,
            attempts: 0,
            deadline: None,
        };
        if self.link.is_none() {
            req.fail(self.disconnected());
            return;
        }
        self.requests.push_back(req);
        self.pump_requests().await;
    }

    /// Sends the front request if it has not been sent yet.
    async fn pump_requests(&mut self) {
        let Some(front) = self.requests.front() else {
            return;
        };
        if front.deadline.is_some() {
            return;
        }
        let msg = front.message();
        match self.send(msg).await {
            Ok(()) => {
                let deadline = Instant::now() + secs(self.cfg.timeouts.reply_s);
                if let Some(front) = self.requests.front_mut() {
                    front.attempts += 1;
                    front.deadline = Some(deadline);
                }
            }
            Err(e) => {
                // A failed write took the link down and link_lost has failed the whole queue
                // already; this only guards against a request left behind.
                if let Some(front) = self.requests.pop_front() {
                    front.fail(e);
                }
            }
        }
    }

    /// Validates a target before anything is sent: finite, homed, soft limits, forbidden path.
    fn check_move(&self, deg: f64) -> Result<MotionKind, MotorError> {
        if !deg.is_finite() {
            return Err(MotorError::BadTarget { target_deg: deg });
        }
        let (min_deg, max_deg) = self.cfg.soft_limits_deg;
        if deg < min_deg || deg > max_deg {
            return Err(MotorError::SoftLimit {
                target_deg: deg,
                min_deg,
                max_deg,
            });
        }
        if self.cfg.require_homed && self.last_dc.status & status_bits::HOMED == 0 {
            return Err(MotorError::NotHomed);
        }
        let from = self.scaling.counts_to_deg(self.last_dc.position);
        if let Some(range) = crossed_forbidden(from, deg, &self.cfg.forbidden_deg) {
            return Err(MotorError::Forbidden {
                from_deg: from,
                target_deg: deg,
                range_deg: range,
            });
        }
        Ok(MotionKind::Move {
            target_counts: self.scaling.deg_to_counts(deg),
            target_deg: deg,
        })
    }

    async fn start_motion(&mut self, kind: MotionKind, reply: Reply<MotorStatus>) {
        if self.link.is_none() {
            drop(reply.send(Err(self.disconnected())));
            return;
        }
        let running = self
            .motion
            .as_ref()
            .map(|m| m.kind)
            .or(self.deferred.as_ref().map(|d| d.0));
        if let Some(running) = running {
            let e = MotorError::Busy {
                command: kind.command(),
                running: running.command(),
            };
            drop(reply.send(Err(e)));
            return;
        }
        if !self.stops.is_empty() {
            self.deferred = Some((kind, reply));
            return;
        }
        let t = &self.cfg.timeouts;
        let (msg, timeout) = match kind {
            MotionKind::Home => (Message::MotMoveHome { chan: CHAN }, secs(t.home_s)),
            MotionKind::Move { target_counts, .. } => {
                let distance = self.scaling.counts_to_deg(target_counts)
                    - self.scaling.counts_to_deg(self.last_dc.position);
                let motion_s = trapezoid_time_s(
                    distance,
                    self.cfg.velocity_deg_s,
                    self.cfg.acceleration_deg_s2,
                );
                let timeout = secs(motion_s * t.move_factor + t.move_margin_s);
                (
                    Message::MotMoveAbsolute {
                        chan: u16::from(CHAN),
                        position: target_counts,
                    },
                    timeout,
                )
            }
        };
        match self.send(msg).await {
            Ok(()) => {
                tracing::debug!(command = kind.command(), ?timeout, "motion started");
                self.motion = Some(Motion {
                    kind,
                    deadline: Instant::now() + timeout,
                    timeout,
                    reply,
                    confirm: None,
                });
            }
            Err(e) => drop(reply.send(Err(e))),
        }
    }

    async fn start_stop(&mut self, reply: Reply<MotorStatus>) {
        if self.link.is_none() {
            drop(reply.send(Err(self.disconnected())));
            return;
        }
        // A motion not yet started is simply not started.
        if let Some((kind, r)) = self.deferred.take() {
            let status = self.status();
            drop(r.send(Err(MotorError::Interrupted {
                command: kind.command(),
                position_deg: status.position_deg,
                flags: status.flags,
            })));
        }
        self.issue_stop(Some(reply)).await;
    }

    /// Sends a profiled MOVE_STOP and registers the wait for MOVE_STOPPED.
    async fn issue_stop(&mut self, reply: Option<Reply<MotorStatus>>) {
        let msg = Message::MotMoveStop {
            chan: CHAN,
            mode: StopMode::Profiled,
        };
        match self.send(msg).await {
            Ok(()) => {
                let decel_s = self.cfg.velocity_deg_s / self.cfg.acceleration_deg_s2;
                let timeout = secs(self.cfg.timeouts.stop_s + decel_s);
                let now = Instant::now();
                self.stops.push(StopWait {
                    sent_at: now,
                    deadline: now + timeout,
                    timeout,
                    reply,
                });
            }
            Err(e) => {
                if let Some(r) = reply {
                    drop(r.send(Err(e)));
                }
            }
        }
    }

    /// Starts the deferred motion once no stop is outstanding.
    async fn resume_deferred(&mut self) {
        if self.stops.is_empty()
            && let Some((kind, reply)) = self.deferred.take()
        {
            self.start_motion(kind, reply).await;
        }
    }

    fn update_status(&mut self, s: DcStatus) -> MotorStatus {
        self.last_dc = s;
        self.last_status_at = Instant::now();
        let status = self.status();
        self.status_tx.send_replace(Some(status));
        status
    }

    fn within_tolerance(&self, counts: i32, target_counts: i32) -> bool {
        let tol = (self.cfg.position_tolerance_deg * self.scaling.counts_per_degree).max(0.5);
        f64::from(counts.abs_diff(target_counts)) <= tol
    }

    async fn on_frame(&mut self, frame: codec::Frame) {
        self.last_frame_at = Instant::now();
        match frame.msg {
            Message::MotGetDcStatusUpdate(s) => {
                let status = self.update_status(s);
                self.on_status(status).await;
            }
            Message::MotMoveCompleted(s) => {
                let status = self.update_status(s);
                self.on_move_completed(status).await;
                self.on_status(status).await;
            }
            Message::MotMoveStopped(s) => {
                let status = self.update_status(s);
                for stop in self.stops.drain(..) {
                    if let Some(r) = stop.reply {
                        drop(r.send(Ok(status)));
                    }
                }
                if let Some(m) = self.motion.take() {
                    let (command, position_deg, flags) =
                        (m.kind.command(), status.position_deg, status.flags);
                    let limits = status_bits::FORWARD_LIMIT | status_bits::REVERSE_LIMIT;
                    let e = if flags & limits != 0 {
                        MotorError::LimitSwitch {
                            command,
                            position_deg,
                            flags,
                        }
                    } else {
                        MotorError::Interrupted {
                            command,
                            position_deg,
                            flags,
                        }
                    };
                    drop(m.reply.send(Err(e)));
                }
                self.resume_deferred().await;
            }
            Message::MotMoveHomed { .. } => {
                if matches!(&self.motion, Some(m) if m.kind == MotionKind::Home) {
                    self.begin_confirm().await;
                }
            }
            Message::HwGetInfo(p) => {
                if matches!(
                    self.requests.front(),
                    Some(Request {
                        kind: RequestKind::Identify(_),
                        deadline: Some(_),
                        ..
                    })
                ) {
                    if let Some(Request {
                        kind: RequestKind::Identify(r),
                        ..
                    }) = self.requests.pop_front()
                    {
                        drop(r.send(Ok(HwInfo::from(&*p))));
                    }
                    self.pump_requests().await;
                }
            }
            Message::HwRichResponse(r) => {
                tracing::warn!(
                    offending = codec::name_of(r.msg_ident),
                    code = r.code,
                    notes = %codec::text_field(&r.notes),
                    "controller error report"
                );
                self.on_rich_response(&r).await;
            }
            Message::HwResponse => {
                tracing::warn!(port = %self.port, "controller reports an error (HW_RESPONSE)")
            }
            Message::HwDisconnect => self.link_lost("the controller announced a disconnect".into()),
            other => tracing::debug!(msg = other.name(), "frame ignored"),
        }
    }

    async fn on_rich_response(&mut self, r: &codec::RichResponse) {
        let front_matches = self
            .requests
            .front()
            .is_some_and(|q| q.deadline.is_some() && q.message().id() == r.msg_ident);
        if front_matches {
            if let Some(q) = self.requests.pop_front() {
                let command = q.command();
                q.fail(controller_error(command, r));
            }
            self.pump_requests().await;
        }
        if self
            .motion
            .as_ref()
            .is_some_and(|m| m.kind.message_id() == r.msg_ident)
            && let Some(m) = self.motion.take()
        {
            drop(m.reply.send(Err(controller_error(m.kind.command(), r))));
        }
    }

    async fn on_move_completed(&mut self, status: MotorStatus) {
        let Some(Motion {
            kind: MotionKind::Move { target_counts, .. },
            ..
        }) = &self.motion
        else {
            return;
        };
        if self.within_tolerance(status.position_counts, *target_counts) {
            if let Some(m) = self.motion.take() {
                drop(m.reply.send(Ok(status)));
            }
        } else {
            // A duplicate of an older completion, or a move that really ended short: a fresh
            // status tells which.
            tracing::debug!(
                position = status.position_counts,
                target = *target_counts,
                "off-target MOVE_COMPLETED"
            );
            self.begin_confirm().await;
        }
    }

    async fn begin_confirm(&mut self) {
        let deadline = Instant::now() + secs(self.cfg.timeouts.reply_s);
        if let Some(m) = self.motion.as_mut() {
            m.confirm = Some(Confirm {
                deadline,
                attempts: 1,
            });
        }
        if let Err(e) = self
            .send(Message::MotReqDcStatusUpdate { chan: CHAN })
            .await
            && let Some(m) = self.motion.take()
        {
            drop(m.reply.send(Err(e)));
        }
    }

    /// Any status frame: answers a status request, decides a pending confirmation, and fails a
    /// motion on a motion-error report.
    async fn on_status(&mut self, status: MotorStatus) {
        let answers_request = matches!(
            self.requests.front(),
            Some(Request {
                kind: RequestKind::Status(_),
                deadline: Some(_),
                ..
            })
        );
        if answers_request {
            if let Some(Request {
                kind: RequestKind::Status(r),
                ..
            }) = self.requests.pop_front()
            {
                drop(r.send(Ok(status)));
            }
            self.pump_requests().await;
        }
        let Some(m) = &self.motion else { return };
        let kind = m.kind;
        if status.flags & status_bits::MOTION_ERROR != 0 {
            if let Some(m) = self.motion.take() {
                let e = MotorError::MotionError {
                    command: kind.command(),
                    position_deg: status.position_deg,
                    flags: status.flags,
                };
                drop(m.reply.send(Err(e)));
            }
            self.issue_stop(None).await;
            return;
        }
        if m.confirm.is_none() {
            return;
        }
        let outcome = match kind {
            MotionKind::Home => {
                (status.homed && status.flags & status_bits::HOMING == 0).then_some(Ok(status))
            }
            MotionKind::Move {
                target_counts,
                target_deg,
            } => {
                if status.moving {
                    // Still on its way: the completion was stale; wait for the real one.
                    if let Some(m) = self.motion.as_mut() {
                        m.confirm = None;
                    }
                    None
                } else if self.within_tolerance(status.position_counts, target_counts) {
                    Some(Ok(status))
                } else {
                    Some(Err(MotorError::OffTarget {
                        target_deg,
                        position_deg: status.position_deg,
                        tolerance_deg: self.cfg.position_tolerance_deg,
                    }))
                }
            }
        };
        if let Some(result) = outcome
            && let Some(m) = self.motion.take()
        {
            drop(m.reply.send(result));
        }
    }

    async fn housekeeping(&mut self) {
        let now = Instant::now();
        if self.link.is_none() {
            if now >= self.reconnect_at {
                self.try_reconnect().await;
            }
            return;
        }
        let t = self.cfg.timeouts.clone();
        if now.duration_since(self.last_keepalive) >= secs(t.keepalive_s) {
            self.last_keepalive = now;
            if self.send(Message::MotAckDcStatusUpdate).await.is_err() {
                return;
            }
        }
        if now.duration_since(self.last_frame_at) >= secs(4.0 * t.status_stale_s) {
            self.link_lost(format!(
                "no frame from the controller for {:.1} s",
                now.duration_since(self.last_frame_at).as_secs_f64()
            ));
            return;
        }
        if now.duration_since(self.last_status_at) >= secs(t.status_stale_s)
            && now.duration_since(self.last_restart_at) >= secs(t.status_stale_s)
        {
            tracing::warn!(port = %self.port, "status updates stopped; restarting them");
            self.last_restart_at = now;
            if self.send(Message::HwStartUpdateMsgs).await.is_err()
                || self
                    .send(Message::MotReqDcStatusUpdate { chan: CHAN })
                    .await
                    .is_err()
            {
                return;
            }
        }
        // The request in flight.
        if self
            .requests
            .front()
            .and_then(|q| q.deadline)
            .is_some_and(|deadline| now >= deadline)
        {
            let exhausted = self
                .requests
                .front()
                .is_some_and(|q| q.attempts >= t.attempts);
            if exhausted {
                if let Some(q) = self.requests.pop_front() {
                    let e = MotorError::NoReply {
                        port: self.port.clone(),
                        command: q.command(),
                        expected: q.expected(),
                        attempts: q.attempts,
                    };
                    q.fail(e);
                }
            } else if let Some(q) = self.requests.front_mut() {
                tracing::debug!(
                    request = q.command(),
                    attempt = q.attempts,
                    "no reply, retrying"
                );
                q.deadline = None;
            }
            self.pump_requests().await;
        }
        // The motion in flight, and its confirmation.
        let mut resend_confirm = false;
        let timed_out = self.motion.as_ref().is_some_and(|m| now >= m.deadline);
        let confirm_due = self
            .motion
            .as_ref()
            .and_then(|m| m.confirm.as_ref())
            .is_some_and(|c| now >= c.deadline);
        if timed_out && let Some(m) = self.motion.take() {
            let e = MotorError::Timeout {
                port: self.port.clone(),
                command: m.kind.command(),
                after: m.timeout,
            };
            tracing::warn!(error = %e, "motion timed out; stopping the stage");
            drop(m.reply.send(Err(e)));
            self.issue_stop(None).await;
        } else if confirm_due && let Some(mut m) = self.motion.take() {
            let attempts = m.confirm.as_ref().map_or(0, |c| c.attempts);
            if attempts >= t.attempts {
                let e = MotorError::NoReply {
                    port: self.port.clone(),
                    command: m.kind.command(),
                    expected: "MOT_GET_DCSTATUSUPDATE",
                    attempts,
                };
                drop(m.reply.send(Err(e)));
            } else {
                m.confirm = Some(Confirm {
                    deadline: now + secs(t.reply_s),
                    attempts: attempts + 1,
                });
                self.motion = Some(m);
                resend_confirm = true;
            }
        }
        if resend_confirm {
            let _ = self
                .send(Message::MotReqDcStatusUpdate { chan: CHAN })
                .await;
        }
        // Stops.
        let port = self.port.clone();
        let (expired, pending): (Vec<_>, Vec<_>) = std::mem::take(&mut self.stops)
            .into_iter()
            .partition(|s| now >= s.deadline);
        self.stops = pending;
        for s in expired {
            // MOVE_STOPPED lost: a status received after the stop that shows the stage at rest
            // is the controller's confirmation too.
            let status = self.status();
            let at_rest = self.last_status_at > s.sent_at && !status.moving;
            let result = if at_rest {
                tracing::debug!("no MOVE_STOPPED, but the status shows the stage at rest");
                Ok(status)
            } else {
                Err(MotorError::Timeout {
                    port: port.clone(),
                    command: "stop",
                    after: s.timeout,
                })
            };
            match (s.reply, result) {
                (Some(r), result) => drop(r.send(result)),
                (None, Err(e)) => tracing::warn!(error = %e, "safety stop not confirmed"),
                (None, Ok(_)) => {}
            }
        }
        self.resume_deferred().await;
    }

    /// The port failed: fail every waiter and schedule a reconnect.
    fn link_lost(&mut self, why: String) {
        if self.link.take().is_none() {
            return;
        }
        tracing::warn!(port = %self.port, reason = %why, "motor link lost; will reconnect");
        for q in self.requests.drain(..) {
            q.fail(MotorError::Disconnected {
                port: self.port.clone(),
            });
        }
        if let Some(m) = self.motion.take() {
            drop(m.reply.send(Err(MotorError::Disconnected {
                port: self.port.clone(),
            })));
        }
        for s in self.stops.drain(..) {
            if let Some(r) = s.reply {
                drop(r.send(Err(MotorError::Disconnected {
                    port: self.port.clone(),
                })));
            }
        }
        if let Some((_, r)) = self.deferred.take() {
            drop(r.send(Err(MotorError::Disconnected {
                port: self.port.clone(),
            })));
        }
        self.backoff = secs(self.cfg.timeouts.reconnect_min_s);
        self.reconnect_at = Instant::now() + self.backoff;
        self.link_tx.send_replace(LinkState::Reconnecting);
    }

    async fn try_reconnect(&mut self) {
        let attempt = async {
            let mut t = Transport::open(&self.port, secs(self.cfg.timeouts.write_s)).await?;
            let (info, dc) = initialise(&mut t, &self.cfg).await?;
            Ok::<_, MotorError>((t, info, dc))
        };
        match attempt.await {
            Ok((t, info, dc)) => {
                tracing::info!(port = %self.port, serial = info.serial, "motor link re-established");
                let now = Instant::now();
                self.link = Some(t);
                self.last_frame_at = now;
                self.last_restart_at = now;
                self.last_keepalive = now;
                self.update_status(dc);
                self.link_tx.send_replace(LinkState::Connected);
            }
            Err(e) => {
                self.backoff = (self.backoff * 2).min(secs(self.cfg.timeouts.reconnect_max_s));
                self.reconnect_at = Instant::now() + self.backoff;
                tracing::debug!(port = %self.port, error = %e, next_in = ?self.backoff, "reconnect failed");
            }
        }
    }
}

/// The first forbidden range that the path from `from` to `to` (degrees) touches, if any.
pub fn crossed_forbidden(from: f64, to: f64, forbidden: &[(f64, f64)]) -> Option<(f64, f64)> {
    let (lo, hi) = if from <= to { (from, to) } else { (to, from) };
    forbidden.iter().copied().find(|&(a, b)| lo <= b && a <= hi)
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
