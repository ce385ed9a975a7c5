//! The single writer of job state changes ([`Queue::transition`]) and of `job_history` rows.
//!
//! A change is described by a [`Change`] with named fields (target state, history message,
//! error text, retry time, exit status); the transition checks it against the table in
//! [`super::state`], updates the row optimistically (`WHERE state = <the state it was read
//! in>`) and appends history, inside the caller's [`Tx`], so the service commits it together
//! with the change of the job's sweep or prediction.

use super::job::Job;
use super::state::{self, ExitStatus, JobState};
use super::{Queue, QueueError};
use crate::store::db::{self, Conn};
use crate::store::{StoreError, Tx, now_ms};

/// One state change of a job, as [`Queue::transition`] writes it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Change<'a> {
    pub to: JobState,
    /// Kept in the history row.
    pub message: &'a str,
    /// Stored on the row; `None` keeps the error already there.
    pub error: Option<&'a str>,
    /// Earliest time of the next claim, ms since the epoch; `None` clears it.
    pub not_before: Option<i64>,
    /// Stored on the row; `Some` also stamps `finished_at`, `None` clears it and leaves
    /// `finished_at` alone.
    pub exit_status: Option<ExitStatus>,
    /// `Some(worker)`: the change applies only while that worker holds the job (a runner's
    /// own outcome); a worker whose lease ran out gets [`QueueError::LeaseLost`].
    pub holder: Option<&'a str>,
}

impl<'a> Change<'a> {
    /// A change to `to` with no error, no retry time and the exit status that `to` implies
    /// ([`JobState::exit_status`]); set the other fields by name where they differ.
    pub fn new(to: JobState, message: &'a str) -> Change<'a> {
        Change {
            to,
            message,
            error: None,
            not_before: None,
            exit_status: to.exit_status(),
            holder: None,
        }
    }
}

fn exit_status_str(e: ExitStatus) -> &'static str {
    match e {
        ExitStatus::Success => "success",
        ExitStatus::Aborted => "aborted",
        ExitStatus::Failed => "failed",
    }
}

impl Queue {
    /// The single writer of state changes: checks the table, updates optimistically (the row
    /// must still be in `job.state`) and appends history, inside `tx`. Logged once committed
    /// by whoever commits (the service publishes the change as an event).
    pub(crate) async fn transition(
        &self,
        tx: &mut Tx,
        job: &Job,
        change: Change<'_>,
    ) -> Result<(), QueueError> {
        let Change {
            to,
            message,
            error,
            not_before,
            exit_status,
            holder,
        } = change;
        if state::check(job.state, to).is_none() {
            return Err(QueueError::Transition {
                id: job.id,
                state: job.state,
                to,
            });
        }
        let now = now_ms();
        let done = db::query(
            "UPDATE jobs SET state = ?1, error = coalesce(?4, error), not_before = ?5, exit_status = ?6,
                    finished_at = CASE WHEN ?6 IS NULL THEN finished_at ELSE ?7 END,
                    leased_until = CASE WHEN ?1 = 'running' THEN leased_until ELSE NULL END
             WHERE id = ?2 AND state = ?3 AND (?8 IS NULL OR worker_id = ?8)",
        )
        .bind(to.as_str())
        .bind(job.id)
        .bind(job.state.as_str())
        .bind(error)
        .bind(not_before)
        .bind(exit_status.map(exit_status_str))
        .bind(now)
        .bind(holder)
        .execute(tx.conn())
        .await
        .map_err(StoreError::db("change job state"))?;
        if done.rows_affected() == 0 {
            // Someone else changed it first; report the state it is really in.
            let current = self.get_in(tx, job.id).await?;
            if let Some(h) = holder
                && (current.state != job.state || current.worker_id.as_deref() != Some(h))
                && job.state == JobState::Running
            {
                return Err(QueueError::LeaseLost {
                    id: job.id,
                    state: current.state,
                    holder: current.worker_id.unwrap_or_else(|| "nobody".into()),
                });
            }
            return Err(QueueError::Transition {
                id: job.id,
                state: current.state,
                to,
            });
        }
        history(tx.conn(), job.id, Some(job.state), to, message).await?;
        tracing::debug!(job = job.id, kind = job.spec.kind(), from = %job.state, to = %to, message, "job state change written");
        Ok(())
    }
}

/// Appends one `job_history` row (`from` is None for the first, at enqueue).
pub(super) async fn history(
    tx: Conn<'_>,
    job: i64,
    from: Option<JobState>,
    to: JobState,
    message: &str,
) -> Result<(), StoreError> {
    db::query("INSERT INTO job_history (job_id, from_state, to_state, at, message) VALUES (?, ?, ?, ?, ?)")
        .bind(job)
        .bind(from.map(JobState::as_str))
        .bind(to.as_str())
        .bind(now_ms())
        .bind(message)
        .execute(tx)
        .await
        .map_err(StoreError::db("append job history"))?;
    Ok(())
}
