//! The instrument as the operator sees it: status, home and move (queued on the instrument
//! lane, so they never interleave with a sweep) and stop (immediate: an emergency stop does not
//! wait in the queue).

use super::events::Event;
use super::{Result, Service, ServiceError};
use crate::queue::{Job, JobSpec, JobState, Lane};
use crate::store::now_ms;
use crate::sweep::InstrumentStatus;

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
        self.publish_instrument("stop").await;
        Ok((self.instruments.status().await, job.map(|j| j.id)))
    }

    /// Publishes where the stage is after `action`.
    pub(crate) async fn publish_instrument(&self, action: &'static str) {
        let st = self.instruments.status().await;
        self.events.publish(Event::Instrument {
            action,
            position_deg: st.position_deg,
            homed: st.homed,
            error: st.last_error,
            at_ms: now_ms(),
        });
    }
}
