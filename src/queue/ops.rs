//! The [`Queue`] operations: enqueue, look up, claim, finish, cancel, resume, reorder, report
//! progress, recover at start-up. Every state change goes through [`Queue::transition`].

use super::control::{Control, ControlRx};
use super::job::{
    HistoryEntry, Job, JobOutcome, JobSpec, Lane, Progress, row_to_history, row_to_job,
};
use super::state::{self, JobState};
use super::transition::{Change, history};
use super::{Queue, QueueError};
use crate::store::{StoreError, now_ms, to_json};
use sqlx::Row;
use std::time::Duration;

impl Queue {
    /// Adds a job at the back of its priority class.
    pub async fn enqueue(&self, spec: JobSpec, priority: i64) -> Result<Job, QueueError> {
        let now = now_ms();
        let mut tx = self
            .store
            .pool()
            .begin()
            .await
            .map_err(StoreError::db("enqueue job"))?;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO jobs (kind, lane, state, priority, position, payload, max_attempts, created_at)
             VALUES (?, ?, 'queued', ?, (SELECT coalesce(max(position), 0) + 1 FROM jobs), ?, ?, ?) RETURNING id",
        )
        .bind(spec.kind())
        .bind(spec.lane().as_str())
        .bind(priority)
        .bind(to_json("job payload", &spec)?)
        .bind(self.max_attempts as i64)
        .bind(now)
        .fetch_one(&mut *tx)
        .await
        .map_err(StoreError::db("enqueue job"))?;
        history(&mut tx, id, None, JobState::Queued, "enqueued").await?;
        tx.commit().await.map_err(StoreError::db("enqueue job"))?;
        tracing::info!(job = id, kind = spec.kind(), priority, "job queued");
        self.wake_workers();
        self.get(id).await
    }

    pub async fn get(&self, id: i64) -> Result<Job, QueueError> {
        let r = sqlx::query("SELECT * FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(self.store.pool())
            .await
            .map_err(StoreError::db("get job"))?
            .ok_or(QueueError::NotFound { id })?;
        row_to_job(&r)
    }

    /// Jobs in run order (ready ones first by priority and position), optionally of one state.
    pub async fn list(&self, state: Option<JobState>) -> Result<Vec<Job>, QueueError> {
        let rows = sqlx::query(
            "SELECT * FROM jobs WHERE (?1 IS NULL OR state = ?1)
             ORDER BY CASE state WHEN 'running' THEN 0 WHEN 'queued' THEN 1 ELSE 2 END,
                      priority DESC, position, id DESC",
        )
        .bind(state.map(JobState::as_str))
        .fetch_all(self.store.pool())
        .await
        .map_err(StoreError::db("list jobs"))?;
        rows.iter().map(row_to_job).collect()
    }

    pub async fn history(&self, id: i64) -> Result<Vec<HistoryEntry>, QueueError> {
        let rows = sqlx::query("SELECT * FROM job_history WHERE job_id = ? ORDER BY id")
            .bind(id)
            .fetch_all(self.store.pool())
            .await
            .map_err(StoreError::db("job history"))?;
        Ok(rows.iter().map(row_to_history).collect())
    }

    /// The latest job running or queued for a sweep.
    pub async fn job_for_sweep(&self, sweep_id: i64) -> Result<Option<Job>, QueueError> {
        let rows = sqlx::query("SELECT * FROM jobs WHERE kind = 'sweep' ORDER BY id DESC")
            .fetch_all(self.store.pool())
            .await
            .map_err(StoreError::db("find sweep job"))?;
        for r in rows {
            let job = row_to_job(&r)?;
            if job.spec == (JobSpec::Sweep { sweep_id }) {
                return Ok(Some(job));
            }
        }
        Ok(None)
    }

    /// Moves the next ready job of `lane` to running and registers its control channel.
    pub async fn claim(&self, lane: Lane) -> Result<Option<(Job, ControlRx)>, QueueError> {
        let now = now_ms();
        let mut tx = self
            .store
            .pool()
            .begin()
            .await
            .map_err(StoreError::db("claim job"))?;
        // One statement picks and marks the job, so two compute workers cannot take the same.
        let row = sqlx::query(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, started_at = ?1, not_before = NULL,
                    cancel_requested = 0
             WHERE id = (SELECT id FROM jobs WHERE lane = ?2 AND state = 'queued'
                           AND (not_before IS NULL OR not_before <= ?1)
                         ORDER BY priority DESC, position LIMIT 1)
             RETURNING *",
        )
        .bind(now)
        .bind(lane.as_str())
        .fetch_optional(&mut *tx)
        .await
        .map_err(StoreError::db("claim job"))?;
        let Some(row) = row else {
            return Ok(None);
        };
        let job = row_to_job(&row)?;
        let why = state::check(JobState::Queued, JobState::Running)
            .expect("queued -> running is allowed");
        history(
            &mut tx,
            job.id,
            Some(JobState::Queued),
            JobState::Running,
            why,
        )
        .await?;
        tx.commit().await.map_err(StoreError::db("claim job"))?;
        tracing::info!(
            job = job.id,
            kind = job.spec.kind(),
            attempt = job.attempts,
            "job state changed: queued -> running"
        );
        let rx = self.controls.register(job.id);
        Ok(Some((job, rx)))
    }

    /// Records how a running job ended.
    pub async fn finish(&self, id: i64, outcome: JobOutcome) -> Result<Job, QueueError> {
        self.controls.remove(id);
        let job = self.get(id).await?;
        let (to, error, not_before, message) = match outcome {
            JobOutcome::Succeeded => (JobState::Succeeded, None, None, "finished".to_string()),
            JobOutcome::Cancelled => (
                JobState::Cancelled,
                None,
                None,
                "cancelled at a safe point".to_string(),
            ),
            JobOutcome::Interrupted => (
                JobState::Interrupted,
                None,
                None,
                "server stopped; resumable from the last checkpoint".to_string(),
            ),
            JobOutcome::Failed { error, transient }
                if transient && job.attempts < job.max_attempts =>
            {
                let delay = self
                    .backoff
                    .mul_f64(2f64.powi(job.attempts.saturating_sub(1) as i32));
                let msg = format!(
                    "attempt {} failed ({error}); retry in {:.1} s",
                    job.attempts,
                    delay.as_secs_f64()
                );
                (
                    JobState::Queued,
                    Some(error),
                    Some(now_ms() + delay.as_millis() as i64),
                    msg,
                )
            }
            JobOutcome::Failed { error, .. } => {
                (JobState::Failed, Some(error.clone()), None, error)
            }
        };
        self.transition(
            &job,
            Change {
                error: error.as_deref(),
                not_before,
                ..Change::new(to, &message)
            },
        )
        .await?;
        if to == JobState::Queued {
            // Wake a worker once the backoff has passed.
            let q = self.clone();
            let delay = Duration::from_millis((not_before.unwrap_or(0) - now_ms()).max(0) as u64);
            tokio::spawn(async move {
                tokio::time::sleep(delay).await;
                q.wake_workers();
            });
        }
        self.get(id).await
    }

    /// Cancels a queued or interrupted job at once; asks a running one to stop at its next safe
    /// point (it then reports [`JobOutcome::Cancelled`]).
    pub async fn cancel(&self, id: i64) -> Result<Job, QueueError> {
        let job = self.get(id).await?;
        match job.state {
            JobState::Queued | JobState::Interrupted => {
                self.transition(
                    &job,
                    Change::new(JobState::Cancelled, "cancelled by the operator"),
                )
                .await?;
            }
            JobState::Running => {
                sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = ?")
                    .bind(id)
                    .execute(self.store.pool())
                    .await
                    .map_err(StoreError::db("cancel job"))?;
                self.signal(id, Control::Cancel);
                tracing::info!(job = id, "cancel requested for running job");
            }
            s => {
                return Err(QueueError::Transition {
                    id,
                    state: s,
                    to: JobState::Cancelled,
                });
            }
        }
        self.get(id).await
    }

    /// Puts an interrupted job back in the queue (a sweep then resumes after its stored points).
    pub async fn resume(&self, id: i64) -> Result<Job, QueueError> {
        let job = self.get(id).await?;
        // Running → queued is in the table for retries only; resuming is for interrupted jobs.
        if job.state != JobState::Interrupted {
            return Err(QueueError::Transition {
                id,
                state: job.state,
                to: JobState::Queued,
            });
        }
        self.transition(
            &job,
            Change::new(JobState::Queued, "resumed by the operator"),
        )
        .await?;
        // A resumed job gets a fresh budget of attempts.
        sqlx::query("UPDATE jobs SET attempts = 0 WHERE id = ?")
            .bind(id)
            .execute(self.store.pool())
            .await
            .map_err(StoreError::db("resume job"))?;
        self.wake_workers();
        self.get(id).await
    }

    /// Sends a control signal to a running job; false if it is not running here.
    pub fn signal(&self, id: i64, c: Control) -> bool {
        self.controls.signal(id, c)
    }

    /// Asks every running job to checkpoint and stop (graceful shutdown).
    pub fn signal_all(&self, c: Control) {
        self.controls.signal_all(c)
    }

    /// Changes the priority and/or moves a queued job in front of another queued job.
    pub async fn reorder(
        &self,
        id: i64,
        priority: Option<i64>,
        before: Option<i64>,
    ) -> Result<Job, QueueError> {
        let job = self.get(id).await?;
        if job.state != JobState::Queued {
            return Err(QueueError::Invalid {
                id,
                message: format!("only queued jobs can be reordered; it is {}", job.state),
            });
        }
        let mut tx = self
            .store
            .pool()
            .begin()
            .await
            .map_err(StoreError::db("reorder job"))?;
        let mut priority = priority.unwrap_or(job.priority);
        let mut position = job.position;
        if let Some(other) = before {
            let r = sqlx::query("SELECT priority, position, state FROM jobs WHERE id = ?")
                .bind(other)
                .fetch_optional(&mut *tx)
                .await
                .map_err(StoreError::db("reorder job"))?
                .ok_or(QueueError::NotFound { id: other })?;
            if r.get::<&str, _>("state") != "queued" {
                return Err(QueueError::Invalid {
                    id,
                    message: format!("job {other} is not queued, so nothing can go before it"),
                });
            }
            priority = r.get("priority");
            position = r.get("position");
            // Make room: everything from `other` on moves one back.
            sqlx::query("UPDATE jobs SET position = position + 1 WHERE position >= ?")
                .bind(position)
                .execute(&mut *tx)
                .await
                .map_err(StoreError::db("reorder job"))?;
        }
        sqlx::query("UPDATE jobs SET priority = ?, position = ? WHERE id = ?")
            .bind(priority)
            .bind(position)
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(StoreError::db("reorder job"))?;
        history(
            &mut tx,
            id,
            Some(JobState::Queued),
            JobState::Queued,
            &format!("reordered: priority {priority}"),
        )
        .await?;
        tx.commit().await.map_err(StoreError::db("reorder job"))?;
        self.get(id).await
    }

    pub async fn set_progress(&self, id: i64, p: &Progress) -> Result<(), QueueError> {
        sqlx::query("UPDATE jobs SET progress = ? WHERE id = ?")
            .bind(to_json("job progress", p)?)
            .bind(id)
            .execute(self.store.pool())
            .await
            .map_err(StoreError::db("set job progress"))?;
        Ok(())
    }

    /// Start-up: jobs the previous process left running are marked interrupted.
    pub async fn recover(&self) -> Result<Vec<Job>, QueueError> {
        let mut out = Vec::new();
        for job in self.list(Some(JobState::Running)).await? {
            self.transition(
                &job,
                Change::new(JobState::Interrupted, "server stopped while it ran"),
            )
            .await?;
            out.push(self.get(job.id).await?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::queue::ExitStatus;
    use crate::store::Store;
    use crate::store::testutil::temp_store;

    async fn queue() -> (Queue, tempfile::TempDir) {
        let (store, dir) = temp_store().await;
        (Queue::new(store, 3, Duration::from_millis(0)), dir)
    }

    /// A queued compute job for prediction `id` at `priority`.
    async fn predict_job(q: &Queue, id: i64, priority: i64) -> Job {
        q.enqueue(JobSpec::Predict { prediction_id: id }, priority)
            .await
            .unwrap()
    }

    #[tokio::test]
    async fn claims_by_priority_then_fifo_and_respects_lanes() {
        let (q, _d) = queue().await;
        let a = predict_job(&q, 1, 0).await;
        let b = predict_job(&q, 2, 0).await;
        let c = predict_job(&q, 3, 5).await;
        let h = q.enqueue(JobSpec::Home, 0).await.unwrap();
        let order: Vec<i64> = [
            q.claim(Lane::Compute).await.unwrap().unwrap().0.id,
            q.claim(Lane::Compute).await.unwrap().unwrap().0.id,
            q.claim(Lane::Compute).await.unwrap().unwrap().0.id,
        ]
        .into();
        assert_eq!(order, vec![c.id, a.id, b.id]);
        assert!(q.claim(Lane::Compute).await.unwrap().is_none());
        assert_eq!(q.claim(Lane::Instrument).await.unwrap().unwrap().0.id, h.id);
    }

    #[tokio::test]
    async fn reorder_moves_a_job_in_front() {
        let (q, _d) = queue().await;
        let a = predict_job(&q, 1, 0).await;
        let b = predict_job(&q, 2, 0).await;
        let c = predict_job(&q, 3, 0).await;
        q.reorder(c.id, None, Some(a.id)).await.unwrap();
        let first = q.claim(Lane::Compute).await.unwrap().unwrap().0;
        assert_eq!(first.id, c.id);
        let err = q.reorder(c.id, Some(1), None).await.unwrap_err();
        assert!(
            matches!(err, QueueError::Invalid { .. }),
            "running jobs are not reordered: {err}"
        );
        assert_eq!(q.claim(Lane::Compute).await.unwrap().unwrap().0.id, a.id);
        assert_eq!(q.claim(Lane::Compute).await.unwrap().unwrap().0.id, b.id);
    }

    #[tokio::test]
    async fn transient_failures_retry_until_attempts_run_out_and_history_keeps_errors() {
        let (q, _d) = queue().await;
        let j = q.enqueue(JobSpec::Home, 0).await.unwrap();
        for attempt in 1..=3 {
            let (got, _) = q
                .claim(Lane::Instrument)
                .await
                .unwrap()
                .expect("ready (zero backoff)");
            assert_eq!(got.attempts, attempt);
            let after = q
                .finish(
                    j.id,
                    JobOutcome::Failed {
                        error: format!("timeout {attempt}"),
                        transient: true,
                    },
                )
                .await
                .unwrap();
            let expect = if attempt < 3 {
                JobState::Queued
            } else {
                JobState::Failed
            };
            assert_eq!(after.state, expect, "after attempt {attempt}");
        }
        let job = q.get(j.id).await.unwrap();
        assert_eq!(job.exit_status, Some(ExitStatus::Failed));
        assert_eq!(job.error.as_deref(), Some("timeout 3"));
        let h = q.history(j.id).await.unwrap();
        let states: Vec<JobState> = h.iter().map(|e| e.to_state).collect();
        use JobState::*;
        assert_eq!(
            states,
            vec![Queued, Running, Queued, Running, Queued, Running, Failed]
        );
        assert!(h[2].message.as_deref().unwrap().contains("timeout 1"));
    }

    #[tokio::test]
    async fn backoff_delays_the_retry() {
        let (store, _d) = temp_store().await;
        let q = Queue::new(store, 3, Duration::from_secs(3600));
        let j = q.enqueue(JobSpec::Home, 0).await.unwrap();
        q.claim(Lane::Instrument).await.unwrap().unwrap();
        let after = q
            .finish(
                j.id,
                JobOutcome::Failed {
                    error: "busy".into(),
                    transient: true,
                },
            )
            .await
            .unwrap();
        assert_eq!(after.state, JobState::Queued);
        assert!(after.not_before.unwrap() > now_ms() + 3_000_000);
        assert!(
            q.claim(Lane::Instrument).await.unwrap().is_none(),
            "not before the backoff"
        );
    }

    #[tokio::test]
    async fn cancel_queued_at_once_and_running_cooperatively() {
        let (q, _d) = queue().await;
        let a = q.enqueue(JobSpec::Home, 0).await.unwrap();
        let b = q
            .enqueue(JobSpec::Move { position_deg: 3.0 }, 0)
            .await
            .unwrap();
        let (_, mut ctl) = q.claim(Lane::Instrument).await.unwrap().unwrap();
        assert_eq!(q.cancel(b.id).await.unwrap().state, JobState::Cancelled);
        let still = q.cancel(a.id).await.unwrap();
        assert_eq!(still.state, JobState::Running);
        assert!(still.cancel_requested);
        tokio::time::timeout(Duration::from_secs(5), ctl.changed())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(*ctl.borrow(), Control::Cancel);
        let done = q.finish(a.id, JobOutcome::Cancelled).await.unwrap();
        assert_eq!(
            (done.state, done.exit_status),
            (JobState::Cancelled, Some(ExitStatus::Aborted))
        );
        assert!(matches!(
            q.cancel(a.id).await,
            Err(QueueError::Transition { .. })
        ));
    }

    #[tokio::test]
    async fn recovery_marks_running_jobs_interrupted_and_resume_requeues_them() {
        let (store, dir) = temp_store().await;
        let q = Queue::new(store.clone(), 3, Duration::ZERO);
        let j = q.enqueue(JobSpec::Sweep { sweep_id: 7 }, 0).await.unwrap();
        q.claim(Lane::Instrument).await.unwrap().unwrap();
        // A new process on the same database.
        store.close().await;
        let store2 = Store::open(dir.path()).await.unwrap();
        let q2 = Queue::new(store2, 3, Duration::ZERO);
        let rec = q2.recover().await.unwrap();
        assert_eq!(rec.len(), 1);
        assert_eq!(rec[0].state, JobState::Interrupted);
        assert_eq!(q2.job_for_sweep(7).await.unwrap().unwrap().id, j.id);
        assert_eq!(q2.resume(j.id).await.unwrap().state, JobState::Queued);
        assert_eq!(
            q2.claim(Lane::Instrument).await.unwrap().unwrap().0.id,
            j.id
        );
        assert!(matches!(
            q2.resume(j.id).await,
            Err(QueueError::Transition { .. })
        ));
    }
}
