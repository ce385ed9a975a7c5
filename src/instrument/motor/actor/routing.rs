//! Routing inside the actor: commands from handles become requests (one reply frame each, at
//! most one in flight), motions (move, home) and stops; frames from the controller are matched
//! to them by message id, never by arrival order, and every status frame updates the cache.

use super::connect::controller_error;
use super::{Actor, CHAN, Command, HwInfo, MotorStatus, Reply};
use crate::instrument::motor::codec::{self, DcStatus, Message, StopMode, status_bits};
use crate::instrument::motor::config::LimitViolation;
use crate::instrument::motor::config::{secs, trapezoid_time_s};
use crate::instrument::motor::error::MotorError;
use std::time::Duration;
use tokio::time::Instant;

/// A caller's request that expects one reply frame.
pub(super) enum RequestKind {
    Identify(Reply<HwInfo>),
    Status(Reply<MotorStatus>),
}

pub(super) struct Request {
    pub(super) kind: RequestKind,
    pub(super) attempts: u32,
    /// None until sent.
    pub(super) deadline: Option<Instant>,
}

impl Request {
    pub(super) fn message(&self) -> Message {
        match self.kind {
            RequestKind::Identify(_) => Message::HwReqInfo,
            RequestKind::Status(_) => Message::MotReqDcStatusUpdate { chan: CHAN },
        }
    }
    pub(super) fn expected(&self) -> &'static str {
        match self.kind {
            RequestKind::Identify(_) => "HW_GET_INFO",
            RequestKind::Status(_) => "MOT_GET_DCSTATUSUPDATE",
        }
    }
    pub(super) fn command(&self) -> &'static str {
        match self.kind {
            RequestKind::Identify(_) => "identify",
            RequestKind::Status(_) => "status",
        }
    }
    pub(super) fn fail(self, e: MotorError) {
        match self.kind {
            RequestKind::Identify(r) => drop(r.send(Err(e))),
            RequestKind::Status(r) => drop(r.send(Err(e))),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum MotionKind {
    Home,
    Move { target_counts: i32, target_deg: f64 },
}

impl MotionKind {
    pub(super) fn command(&self) -> &'static str {
        match self {
            MotionKind::Home => "home",
            MotionKind::Move { .. } => "move_to",
        }
    }
    pub(super) fn message_id(&self) -> u16 {
        match self {
            MotionKind::Home => codec::id::MOT_MOVE_HOME,
            MotionKind::Move { .. } => codec::id::MOT_MOVE_ABSOLUTE,
        }
    }
}

/// A completion message arrived; a fresh status decides the outcome.
pub(super) struct Confirm {
    pub(super) deadline: Instant,
    pub(super) attempts: u32,
}

pub(super) struct Motion {
    pub(super) kind: MotionKind,
    pub(super) deadline: Instant,
    pub(super) timeout: Duration,
    pub(super) reply: Reply<MotorStatus>,
    pub(super) confirm: Option<Confirm>,
}

/// A MOVE_STOP sent, waiting for MOVE_STOPPED; `reply` is None for the driver's own safety
/// stops (after a timeout or a motion error).
pub(super) struct StopWait {
    pub(super) sent_at: Instant,
    pub(super) deadline: Instant,
    pub(super) timeout: Duration,
    pub(super) reply: Option<Reply<MotorStatus>>,
}

impl Actor {
    pub(super) async fn on_command(&mut self, cmd: Command) {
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

    pub(super) async fn enqueue(&mut self, kind: RequestKind) {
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
    pub(super) async fn pump_requests(&mut self) {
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
    pub(super) fn check_move(&self, deg: f64) -> Result<MotionKind, MotorError> {
        // The configuration's one copy of the limits (the plan check and the API use it too).
        let limits = self.cfg.limits();
        let from = self.scaling.counts_to_deg(self.last_dc.position);
        let refused = |v: LimitViolation| match v {
            LimitViolation::NotFinite { target_deg } => MotorError::BadTarget { target_deg },
            LimitViolation::SoftLimit {
                target_deg,
                min_deg,
                max_deg,
            } => MotorError::SoftLimit {
                target_deg,
                min_deg,
                max_deg,
            },
            LimitViolation::Inside {
                target_deg,
                range_deg,
            }
            | LimitViolation::Crosses {
                target_deg,
                range_deg,
                ..
            } => MotorError::Forbidden {
                from_deg: from,
                target_deg,
                range_deg,
            },
        };
        // Finite and inside the soft limits first; the path only means something once homed.
        if let Err(v @ (LimitViolation::NotFinite { .. } | LimitViolation::SoftLimit { .. })) =
            limits.check_target(deg)
        {
            return Err(refused(v));
        }
        if self.cfg.require_homed && self.last_dc.status & status_bits::HOMED == 0 {
            return Err(MotorError::NotHomed);
        }
        limits.check_move(from, deg).map_err(refused)?;
        Ok(MotionKind::Move {
            target_counts: self.scaling.deg_to_counts(deg),
            target_deg: deg,
        })
    }

    pub(super) async fn start_motion(&mut self, kind: MotionKind, reply: Reply<MotorStatus>) {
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

    pub(super) async fn start_stop(&mut self, reply: Reply<MotorStatus>) {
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
    pub(super) async fn issue_stop(&mut self, reply: Option<Reply<MotorStatus>>) {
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
    pub(super) async fn resume_deferred(&mut self) {
        if self.stops.is_empty()
            && let Some((kind, reply)) = self.deferred.take()
        {
            self.start_motion(kind, reply).await;
        }
    }

    pub(super) fn update_status(&mut self, s: DcStatus) -> MotorStatus {
        self.last_dc = s;
        self.last_status_at = Instant::now();
        let status = self.status();
        self.status_tx.send_replace(Some(status));
        status
    }

    pub(super) fn within_tolerance(&self, counts: i32, target_counts: i32) -> bool {
        let tol = (self.cfg.position_tolerance_deg * self.scaling.counts_per_degree).max(0.5);
        f64::from(counts.abs_diff(target_counts)) <= tol
    }

    pub(super) async fn on_frame(&mut self, frame: codec::Frame) {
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

    pub(super) async fn on_rich_response(&mut self, r: &codec::RichResponse) {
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

    pub(super) async fn on_move_completed(&mut self, status: MotorStatus) {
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

    pub(super) async fn begin_confirm(&mut self) {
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
    pub(super) async fn on_status(&mut self, status: MotorStatus) {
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
}
