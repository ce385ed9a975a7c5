//! The instrument as the operator sees it: status, home and move (queued on the instrument
//! lane, so they never interleave with a sweep) and stop (immediate: an emergency stop does not
//! wait in the queue); and, for simulated devices only, fault injection (immediate too: a
//! fault is meant to hit whatever is running).

use super::events::Event;
use super::{Result, Service, ServiceError};
use crate::queue::{Job, JobSpec, JobState, Lane};
use crate::store::now_ms;
use crate::sweep::InstrumentStatus;
use crate::sweep::faults::{FaultError, InjectFault};

/// Home and move jump the queue: an operator at the bench should not wait behind sweeps.
pub const OPERATOR_PRIORITY: i64 = 100;

impl Service {
    pub async fn instrument_status(&self) -> InstrumentStatus {
        self.instruments.status().await
    }

    pub async fn instrument_home(&self) -> Result<Job> {
        self.create_job(JobSpec::Home, OPERATOR_PRIORITY).await
    }

    /// Queues a move to `deg` if the stage limits allow that target.
    pub async fn instrument_move(&self, deg: f64) -> Result<Job> {
        self.limits
            .check_target(deg)
            .map_err(|v| ServiceError::invalid("position_deg", v.to_string()))?;
        self.create_job(JobSpec::Move { position_deg: deg }, OPERATOR_PRIORITY)
            .await
    }

    /// Stops the stage now and cancels the running instrument job, if any; returns the status
    /// and that job's id.
    pub async fn instrument_stop(&self) -> Result<(InstrumentStatus, Option<i64>)> {
        let running = self.queue.list(Some(JobState::Running)).await?;
        let job = running.into_iter().find(|j| j.lane == Lane::Instrument);
        if let Some(j) = &job {
            match self.job_cancel(j.id).await {
                // It ended between the look-up and the cancel: nothing left to cancel.
                Ok(_) | Err(ServiceError::Conflict(_)) => {}
                Err(e) => return Err(e),
            }
        }
        self.instruments.stop_motor().await;
        // One status read serves the event and the reply: each read may wait on a busy device.
        let st = self.instruments.status().await;
        self.publish_instrument_status("stop", &st);
        Ok((st, job.map(|j| j.id)))
    }

    /// Injects `fault` into the simulated motor or camera; a device that is real refuses
    /// (conflict). Logged at warn, so a fault in the journal is never mistaken for the lab's.
    pub async fn instrument_sim_fault(&self, fault: InjectFault) -> Result<()> {
        let sim = self.instruments.sim.clone();
        let what = format!("{fault:?}");
        tokio::task::spawn_blocking(move || sim.apply(&fault))
            .await
            .map_err(|e| ServiceError::Internal(format!("fault injection panicked: {e}")))?
            .map_err(|e| match e {
                FaultError::NotSimulated { .. } => ServiceError::Conflict(e.to_string()),
                FaultError::Replug(_) => ServiceError::Internal(e.to_string()),
            })?;
        // No status is read here: it would be a command to the device, and a fault armed for
        // the next commands (no reply, busy) must meet the sweep's, not this one.
        tracing::warn!(fault = %what, "simulated fault injected by the operator");
        Ok(())
    }

    /// Publishes where the stage is after `action`.
    pub(crate) async fn publish_instrument(&self, action: &'static str) {
        let st = self.instruments.status().await;
        self.publish_instrument_status(action, &st);
    }

    /// Publishes `st` as where the stage is after `action`.
    fn publish_instrument_status(&self, action: &'static str, st: &InstrumentStatus) {
        self.events.publish(Event::Instrument {
            action,
            position_deg: st.position_deg,
            homed: st.homed,
            error: st.last_error.clone(),
            at_ms: now_ms(),
        });
    }
}
