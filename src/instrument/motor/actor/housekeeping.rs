//! Housekeeping of the actor, every tick: keep-alive (ACK_DCSTATUSUPDATE), restarting stale
//! status updates, declaring a silent link dead, deadlines of requests, motions and stops, and
//! after a link loss failing every waiter and reconnecting with exponential backoff.

use super::connect::initialise;
use super::routing::Confirm;
use super::{Actor, CHAN, LinkState};
use crate::instrument::motor::codec::Message;
use crate::instrument::motor::config::secs;
use crate::instrument::motor::error::MotorError;
use crate::instrument::motor::transport::Transport;
use tokio::time::Instant;

impl Actor {
    pub(super) async fn housekeeping(&mut self) {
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
    pub(super) fn link_lost(&mut self, why: String) {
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

    pub(super) async fn try_reconnect(&mut self) {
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
