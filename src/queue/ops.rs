//! The [`Queue`] operations: enqueue, look up, claim, finish, cancel, resume, reorder, report
//! progress, recover at start-up. Every state change goes through [`Queue::transition`].
//!
//! Operations that change a job's state take the caller's [`Tx`] and return what they did; the
//! caller commits and then calls the matching after-commit step (open or forget the control
//! channel, wake workers, signal a running job). The service layer is that caller, so it can
//! change a sweep's or prediction's state in the same transaction and publish one event. The
//! `*_now` wrappers do both steps for jobs that have nothing to change alongside.

use super::control::{Control, ControlRx};
use super::job::{
    HistoryEntry, Job, JobOutcome, JobSpec, Lane, Progress, row_to_history, row_to_job,
};
use super::state::{self, JobState};
use super::transition::{Change, history};
use super::{Queue, QueueError};
use crate::store::Backend;
use crate::store::db;
use crate::store::{StoreError, Tx, now_ms, to_json};
use std::time::Duration;

/// What [`Queue::finish`] decided.
#[derive(Clone, Debug, PartialEq)]
pub struct Finished {
    pub from: JobState,
    pub to: JobState,
    /// The history message (the error for a failure).
    pub message: String,
    /// When a retried job becomes claimable again, ms since the epoch.
    pub not_before: Option<i64>,
}

/// What [`Queue::cancel`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cancelled {
    /// The job was queued or interrupted and is now cancelled.
    Now { from: JobState },
    /// The job is running: `cancel_requested` is set; signal it after commit.
    Requested,
}

/// A page of jobs, newest first by id.
#[derive(Clone, Copy, Debug, Default)]
pub struct JobFilter {
    pub state: Option<JobState>,
    /// Only jobs with an id below this (the cursor of the previous page).
    pub before: Option<i64>,
    /// At most this many (0: no limit).
    pub limit: u32,
}

impl Queue {
    /// Adds a job at the back of its priority class, inside `tx`; returns its id. Call
    /// [`Queue::wake_workers`] after commit.
    pub async fn enqueue(
        &self,
        tx: &mut Tx,
        spec: &JobSpec,
        priority: i64,
    ) -> Result<i64, QueueError> {
        let (sweep_id, prediction_id) = match *spec {
            JobSpec::Sweep { sweep_id } => (Some(sweep_id), None),
            JobSpec::Predict { prediction_id } => (None, Some(prediction_id)),
            JobSpec::Home | JobSpec::Move { .. } => (None, None),
        };
        let id: i64 = db::query(
            "INSERT INTO jobs (kind, lane, state, priority, position, payload, max_attempts, created_at,
                               sweep_id, prediction_id)
             VALUES (?, ?, 'queued', ?, (SELECT coalesce(max(position), 0) + 1 FROM jobs), ?, ?, ?, ?, ?)
             RETURNING id",
        )
        .bind(spec.kind())
        .bind(spec.lane().as_str())
        .bind(priority)
        .bind(to_json("job payload", spec)?)
        .bind(self.max_attempts as i64)
        .bind(now_ms())
        .bind(sweep_id)
        .bind(prediction_id)
        .scalar(tx.conn())
        .await
        .map_err(StoreError::db("enqueue job"))?;
        history(tx.conn(), id, None, JobState::Queued, "enqueued").await?;
        Ok(id)
    }

    /// [`Queue::enqueue`] in a transaction of its own, waking the workers.
    pub async fn enqueue_now(&self, spec: JobSpec, priority: i64) -> Result<Job, QueueError> {
        let mut tx = self.store.begin().await?;
        let id = self.enqueue(&mut tx, &spec, priority).await?;
        tx.commit().await?;
        tracing::info!(job = id, kind = spec.kind(), priority, "job queued");
        self.wake_workers();
        self.get(id).await
    }

    pub async fn get(&self, id: i64) -> Result<Job, QueueError> {
        let r = db::query("SELECT * FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(self.store.pool())
            .await
            .map_err(StoreError::db("get job"))?
            .ok_or(QueueError::NotFound { id })?;
        row_to_job(&r)
    }

    /// The job as `tx` sees it.
    pub async fn get_in(&self, tx: &mut Tx, id: i64) -> Result<Job, QueueError> {
        let r = db::query("SELECT * FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(tx.conn())
            .await
            .map_err(StoreError::db("get job"))?
            .ok_or(QueueError::NotFound { id })?;
        row_to_job(&r)
    }

    /// Jobs in run order (running, then queued by priority and position, then the rest newest
    /// first), optionally of one state.
    pub async fn list(&self, state: Option<JobState>) -> Result<Vec<Job>, QueueError> {
        let rows = db::query(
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

    /// One page of jobs, newest first (`before` is the id cursor).
    pub async fn page(&self, f: JobFilter) -> Result<Vec<Job>, QueueError> {
        let rows = db::query(
            "SELECT * FROM jobs WHERE (?1 IS NULL OR state = ?1) AND (?2 IS NULL OR id < ?2)
             ORDER BY id DESC LIMIT ?3",
        )
        .bind(f.state.map(JobState::as_str))
        .bind(f.before)
        .bind(if f.limit == 0 {
            i64::MAX
        } else {
            i64::from(f.limit)
        })
        .fetch_all(self.store.pool())
        .await
        .map_err(StoreError::db("list jobs"))?;
        rows.iter().map(row_to_job).collect()
    }

    /// Jobs per (lane, state), for metrics.
    pub async fn counts(&self) -> Result<Vec<(Lane, JobState, i64)>, QueueError> {
        let rows = db::query("SELECT lane, state, count(*) AS n FROM jobs GROUP BY lane, state")
            .fetch_all(self.store.pool())
            .await
            .map_err(StoreError::db("count jobs"))?;
        let mut out = Vec::new();
        for r in rows {
            let lane = match r.get::<&str, _>("lane") {
                "instrument" => Lane::Instrument,
                _ => Lane::Compute,
            };
            if let Some(st) = JobState::parse(r.get::<&str, _>("state")) {
                out.push((lane, st, r.get("n")));
            }
        }
        Ok(out)
    }

    pub async fn history(&self, id: i64) -> Result<Vec<HistoryEntry>, QueueError> {
        let rows = db::query("SELECT * FROM job_history WHERE job_id = ? ORDER BY id")
            .bind(id)
            .fetch_all(self.store.pool())
            .await
            .map_err(StoreError::db("job history"))?;
        Ok(rows.iter().map(row_to_history).collect())
    }

    /// The latest job of a sweep (an index lookup on `jobs.sweep_id`).
    pub async fn job_for_sweep(&self, sweep_id: i64) -> Result<Option<Job>, QueueError> {
        let r = db::query("SELECT * FROM jobs WHERE sweep_id = ? ORDER BY id DESC LIMIT 1")
            .bind(sweep_id)
            .fetch_optional(self.store.pool())
            .await
            .map_err(StoreError::db("find sweep job"))?;
        r.map(|r| row_to_job(&r)).transpose()
    }

    /// The latest job of a sweep as `tx` sees it.
    pub async fn job_for_sweep_in(
        &self,
        tx: &mut Tx,
        sweep_id: i64,
    ) -> Result<Option<Job>, QueueError> {
        let r = db::query("SELECT * FROM jobs WHERE sweep_id = ? ORDER BY id DESC LIMIT 1")
            .bind(sweep_id)
            .fetch_optional(tx.conn())
            .await
            .map_err(StoreError::db("find sweep job"))?;
        r.map(|r| row_to_job(&r)).transpose()
    }

    /// The latest job of a prediction (an index lookup on `jobs.prediction_id`).
    pub async fn job_for_prediction(&self, prediction_id: i64) -> Result<Option<Job>, QueueError> {
        let r = db::query("SELECT * FROM jobs WHERE prediction_id = ? ORDER BY id DESC LIMIT 1")
            .bind(prediction_id)
            .fetch_optional(self.store.pool())
            .await
            .map_err(StoreError::db("find prediction job"))?;
        r.map(|r| row_to_job(&r)).transpose()
    }

    /// Moves the next ready job of `lane` to running inside `tx`. After commit, open its
    /// control channel with [`Queue::open_control`].
    pub async fn claim(&self, tx: &mut Tx, lane: Lane) -> Result<Option<Job>, QueueError> {
        let now = now_ms();
        // One statement picks and marks the job, so two workers cannot take the same. SQLite
        // has one writer at a time (BEGIN IMMEDIATE), so the optimistic update is enough;
        // PostgreSQL workers on other hosts claim concurrently, and SKIP LOCKED lets each take
        // a different row instead of queueing behind (or failing on) the row another holds.
        let sql = match tx.backend() {
            Backend::Sqlite => {
                "UPDATE jobs SET state = 'running', attempts = attempts + 1, started_at = ?1, not_before = NULL,
                        cancel_requested = 0, worker_id = ?3, leased_until = ?4
                 WHERE id = (SELECT id FROM jobs WHERE lane = ?2 AND state = 'queued'
                               AND (not_before IS NULL OR not_before <= ?1)
                             ORDER BY priority DESC, position LIMIT 1)
                 RETURNING *"
            }
            Backend::Postgres => {
                "UPDATE jobs SET state = 'running', attempts = attempts + 1, started_at = ?1, not_before = NULL,
                        cancel_requested = 0, worker_id = ?3, leased_until = ?4
                 WHERE id = (SELECT id FROM jobs WHERE lane = ?2 AND state = 'queued'
                               AND (not_before IS NULL OR not_before <= ?1)
                             ORDER BY priority DESC, position LIMIT 1 FOR UPDATE SKIP LOCKED)
                 RETURNING *"
            }
        };
        let row = db::query(sql)
            .bind(now)
            .bind(lane.as_str())
            .bind(&*self.holder)
            .bind(now + self.lease_ms())
            .fetch_optional(tx.conn())
            .await
            .map_err(StoreError::db("claim job"))?;
        let Some(row) = row else {
            return Ok(None);
        };
        let job = row_to_job(&row)?;
        let why = state::check(JobState::Queued, JobState::Running)
            .expect("queued -> running is allowed");
        history(
            tx.conn(),
            job.id,
            Some(JobState::Queued),
            JobState::Running,
            why,
        )
        .await?;
        Ok(Some(job))
    }

    /// Opens the control channel of a job whose claim was committed.
    pub fn open_control(&self, id: i64) -> ControlRx {
        self.controls.register(id)
    }

    /// Records how a running job ended, inside `tx`; a transient failure with attempts left
    /// goes back to queued with exponential backoff. After commit call [`Queue::finished`].
    pub async fn finish(
        &self,
        tx: &mut Tx,
        job: &Job,
        outcome: JobOutcome,
    ) -> Result<Finished, QueueError> {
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
            tx,
            job,
            Change {
                error: error.as_deref(),
                not_before,
                // Only the worker that holds the job may end it (see `lease`).
                holder: (job.state == JobState::Running).then_some(&*self.holder),
                ..Change::new(to, &message)
            },
        )
        .await?;
        Ok(Finished {
            from: job.state,
            to,
            message,
            not_before,
        })
    }

    /// After a committed [`Queue::finish`]: forgets the control channel and, for a retry,
    /// wakes a worker once the backoff has passed.
    pub fn finished(&self, id: i64, f: &Finished) {
        self.controls.remove(id);
        if f.to == JobState::Queued {
            let q = self.clone();
            let delay = Duration::from_millis((f.not_before.unwrap_or(0) - now_ms()).max(0) as u64);
            tokio::spawn(async move {
                tokio::time::sleep(delay).await;
                q.wake_workers();
            });
        }
    }

    /// Cancels a queued or interrupted job at once; marks a running one `cancel_requested`
    /// (signal it with [`Control::Cancel`] after commit; it then reports
    /// [`JobOutcome::Cancelled`] at its next safe point).
    pub async fn cancel(&self, tx: &mut Tx, job: &Job) -> Result<Cancelled, QueueError> {
        match job.state {
            JobState::Queued | JobState::Interrupted => {
                self.transition(
                    tx,
                    job,
                    Change::new(JobState::Cancelled, "cancelled by the operator"),
                )
                .await?;
                Ok(Cancelled::Now { from: job.state })
            }
            JobState::Running => {
                db::query("UPDATE jobs SET cancel_requested = 1 WHERE id = ?")
                    .bind(job.id)
                    .execute(tx.conn())
                    .await
                    .map_err(StoreError::db("cancel job"))?;
                Ok(Cancelled::Requested)
            }
            s => Err(QueueError::Transition {
                id: job.id,
                state: s,
                to: JobState::Cancelled,
            }),
        }
    }

    /// Puts an interrupted job back in the queue with a fresh budget of attempts, inside `tx`
    /// (a sweep then resumes after its stored points). Wake the workers after commit.
    pub async fn resume(&self, tx: &mut Tx, job: &Job, message: &str) -> Result<(), QueueError> {
        // Running → queued is in the table for retries only; resuming is for interrupted jobs.
        if job.state != JobState::Interrupted {
            return Err(QueueError::Transition {
                id: job.id,
                state: job.state,
                to: JobState::Queued,
            });
        }
        self.transition(tx, job, Change::new(JobState::Queued, message))
            .await?;
        db::query("UPDATE jobs SET attempts = 0 WHERE id = ?")
            .bind(job.id)
            .execute(tx.conn())
            .await
            .map_err(StoreError::db("resume job"))?;
        Ok(())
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
        let mut tx = self.store.begin().await?;
        let job = self.get_in(&mut tx, id).await?;
        if job.state != JobState::Queued {
            return Err(QueueError::Invalid {
                id,
                message: format!("only queued jobs can be reordered; it is {}", job.state),
            });
        }
        let mut priority = priority.unwrap_or(job.priority);
        let mut position = job.position;
        if let Some(other) = before {
            let r = db::query("SELECT priority, position, state FROM jobs WHERE id = ?")
                .bind(other)
                .fetch_optional(tx.conn())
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
            db::query("UPDATE jobs SET position = position + 1 WHERE position >= ?")
                .bind(position)
                .execute(tx.conn())
                .await
                .map_err(StoreError::db("reorder job"))?;
        }
        db::query("UPDATE jobs SET priority = ?, position = ? WHERE id = ?")
            .bind(priority)
            .bind(position)
            .bind(id)
            .execute(tx.conn())
            .await
            .map_err(StoreError::db("reorder job"))?;
        history(
            tx.conn(),
            id,
            Some(JobState::Queued),
            JobState::Queued,
            &format!("reordered: priority {priority}"),
        )
        .await?;
        tx.commit().await?;
        self.get(id).await
    }

    pub async fn set_progress(&self, id: i64, p: &Progress) -> Result<(), QueueError> {
        db::query("UPDATE jobs SET progress = ? WHERE id = ?")
            .bind(to_json("job progress", p)?)
            .bind(id)
            .execute(self.store.pool())
            .await
            .map_err(StoreError::db("set job progress"))?;
        Ok(())
    }

    /// Start-up, inside `tx`: jobs the previous process left running are marked interrupted;
    /// returns them as they were (state running).
    pub async fn recover(&self, tx: &mut Tx) -> Result<Vec<Job>, QueueError> {
        // SQLite has one process, so whatever ran is this one's. On PostgreSQL compute jobs may
        // be running on other hosts' workers: only the instrument lane is this process's;
        // a compute job it ran before it stopped is reaped once its lease runs out.
        let rows = db::query(
            "SELECT * FROM jobs WHERE state = 'running' AND (?1 = 'sqlite' OR lane = 'instrument')
             ORDER BY id",
        )
        .bind(tx.backend().as_str())
        .fetch_all(tx.conn())
        .await
        .map_err(StoreError::db("recover jobs"))?;
        let jobs = rows.iter().map(row_to_job).collect::<Result<Vec<_>, _>>()?;
        for job in &jobs {
            self.transition(
                tx,
                job,
                Change::new(JobState::Interrupted, "server stopped while it ran"),
            )
            .await?;
        }
        Ok(jobs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::queue::ExitStatus;
    use crate::store::testutil::{TestDb, test_dbs};

    /// A sample named `name` with one pending prediction (the job's link column is a foreign
    /// key, so the prediction must exist); returns the prediction id.
    async fn prediction_row(q: &Queue, name: &str) -> i64 {
        let s = q
            .store
            .sample_create(crate::store::samples::NewSample {
                name: name.into(),
                material: "Al".into(),
                notes: String::new(),
            })
            .await
            .unwrap();
        let mut tx = q.store.begin().await.unwrap();
        let id = q
            .store
            .prediction_insert(&mut tx, s.id, "macf", &serde_json::json!({}), &[])
            .await
            .unwrap();
        tx.commit().await.unwrap();
        id
    }

    /// A queued compute job for a new prediction at `priority`.
    async fn predict_job(q: &Queue, n: i64, priority: i64) -> Job {
        let id = prediction_row(q, &format!("s{n}")).await;
        let j = q
            .enqueue_now(JobSpec::Predict { prediction_id: id }, priority)
            .await
            .unwrap();
        assert_eq!(q.job_for_prediction(id).await.unwrap().unwrap().id, j.id);
        j
    }

    // Each operation in a transaction of its own, as the service would do it.
    impl Queue {
        async fn claim_now(&self, lane: Lane) -> Result<Option<(Job, ControlRx)>, QueueError> {
            let mut tx = self.store.begin().await?;
            let job = self.claim(&mut tx, lane).await?;
            tx.commit().await?;
            Ok(job.map(|j| {
                let rx = self.open_control(j.id);
                (j, rx)
            }))
        }
        async fn finish_now(&self, id: i64, outcome: JobOutcome) -> Result<Job, QueueError> {
            let mut tx = self.store.begin().await?;
            let job = self.get_in(&mut tx, id).await?;
            let f = self.finish(&mut tx, &job, outcome).await?;
            tx.commit().await?;
            self.finished(id, &f);
            self.get(id).await
        }
        async fn cancel_now(&self, id: i64) -> Result<Job, QueueError> {
            let mut tx = self.store.begin().await?;
            let job = self.get_in(&mut tx, id).await?;
            let c = self.cancel(&mut tx, &job).await?;
            tx.commit().await?;
            if c == Cancelled::Requested {
                self.signal(id, Control::Cancel);
            }
            self.get(id).await
        }
        async fn resume_now(&self, id: i64) -> Result<Job, QueueError> {
            let mut tx = self.store.begin().await?;
            let job = self.get_in(&mut tx, id).await?;
            self.resume(&mut tx, &job, "resumed by the operator")
                .await?;
            tx.commit().await?;
            self.get(id).await
        }
        async fn recover_now(&self) -> Result<Vec<Job>, QueueError> {
            let mut tx = self.store.begin().await?;
            let jobs = self.recover(&mut tx).await?;
            tx.commit().await?;
            let mut out = Vec::new();
            for j in jobs {
                out.push(self.get(j.id).await?);
            }
            Ok(out)
        }
    }

    #[tokio::test]
    async fn claims_by_priority_then_fifo_and_respects_lanes() {
        for t in test_dbs().await {
            claims_by_priority_then_fifo_and_respects_lanes_on(&t).await;
        }
    }

    async fn claims_by_priority_then_fifo_and_respects_lanes_on(t: &TestDb) {
        let (q, _d) = (Queue::new(t.store.clone(), 3, Duration::ZERO), &t.dir);
        let a = predict_job(&q, 1, 0).await;
        let b = predict_job(&q, 2, 0).await;
        let c = predict_job(&q, 3, 5).await;
        let h = q.enqueue_now(JobSpec::Home, 0).await.unwrap();
        let order: Vec<i64> = [
            q.claim_now(Lane::Compute).await.unwrap().unwrap().0.id,
            q.claim_now(Lane::Compute).await.unwrap().unwrap().0.id,
            q.claim_now(Lane::Compute).await.unwrap().unwrap().0.id,
        ]
        .into();
        assert_eq!(order, vec![c.id, a.id, b.id]);
        assert!(q.claim_now(Lane::Compute).await.unwrap().is_none());
        assert_eq!(
            q.claim_now(Lane::Instrument).await.unwrap().unwrap().0.id,
            h.id
        );
    }

    #[tokio::test]
    async fn reorder_moves_a_job_in_front() {
        for t in test_dbs().await {
            reorder_moves_a_job_in_front_on(&t).await;
        }
    }

    async fn reorder_moves_a_job_in_front_on(t: &TestDb) {
        let (q, _d) = (Queue::new(t.store.clone(), 3, Duration::ZERO), &t.dir);
        let a = predict_job(&q, 1, 0).await;
        let b = predict_job(&q, 2, 0).await;
        let c = predict_job(&q, 3, 0).await;
        q.reorder(c.id, None, Some(a.id)).await.unwrap();
        let first = q.claim_now(Lane::Compute).await.unwrap().unwrap().0;
        assert_eq!(first.id, c.id);
        let err = q.reorder(c.id, Some(1), None).await.unwrap_err();
        assert!(
            matches!(err, QueueError::Invalid { .. }),
            "running jobs are not reordered: {err}"
        );
        assert_eq!(
            q.claim_now(Lane::Compute).await.unwrap().unwrap().0.id,
            a.id
        );
        assert_eq!(
            q.claim_now(Lane::Compute).await.unwrap().unwrap().0.id,
            b.id
        );
    }

    #[tokio::test]
    async fn transient_failures_retry_until_attempts_run_out_and_history_keeps_errors() {
        for t in test_dbs().await {
            transient_failures_retry_until_attempts_run_out_and_history_keeps_errors_on(&t).await;
        }
    }

    async fn transient_failures_retry_until_attempts_run_out_and_history_keeps_errors_on(
        t: &TestDb,
    ) {
        let (q, _d) = (Queue::new(t.store.clone(), 3, Duration::ZERO), &t.dir);
        let j = q.enqueue_now(JobSpec::Home, 0).await.unwrap();
        for attempt in 1..=3 {
            let (got, _) = q
                .claim_now(Lane::Instrument)
                .await
                .unwrap()
                .expect("ready (zero backoff)");
            assert_eq!(got.attempts, attempt);
            let after = q
                .finish_now(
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
        for t in test_dbs().await {
            backoff_delays_the_retry_on(&t).await;
        }
    }

    async fn backoff_delays_the_retry_on(t: &TestDb) {
        let (store, _d) = (t.store.clone(), &t.dir);
        let q = Queue::new(store, 3, Duration::from_secs(3600));
        let j = q.enqueue_now(JobSpec::Home, 0).await.unwrap();
        q.claim_now(Lane::Instrument).await.unwrap().unwrap();
        let after = q
            .finish_now(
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
            q.claim_now(Lane::Instrument).await.unwrap().is_none(),
            "not before the backoff"
        );
    }

    #[tokio::test]
    async fn cancel_queued_at_once_and_running_cooperatively() {
        for t in test_dbs().await {
            cancel_queued_at_once_and_running_cooperatively_on(&t).await;
        }
    }

    async fn cancel_queued_at_once_and_running_cooperatively_on(t: &TestDb) {
        let (q, _d) = (Queue::new(t.store.clone(), 3, Duration::ZERO), &t.dir);
        let a = q.enqueue_now(JobSpec::Home, 0).await.unwrap();
        let b = q
            .enqueue_now(JobSpec::Move { position_deg: 3.0 }, 0)
            .await
            .unwrap();
        let (_, mut ctl) = q.claim_now(Lane::Instrument).await.unwrap().unwrap();
        assert_eq!(q.cancel_now(b.id).await.unwrap().state, JobState::Cancelled);
        let still = q.cancel_now(a.id).await.unwrap();
        assert_eq!(still.state, JobState::Running);
        assert!(still.cancel_requested);
        tokio::time::timeout(Duration::from_secs(5), ctl.changed())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(*ctl.borrow(), Control::Cancel);
        let done = q.finish_now(a.id, JobOutcome::Cancelled).await.unwrap();
        assert_eq!(
            (done.state, done.exit_status),
            (JobState::Cancelled, Some(ExitStatus::Aborted))
        );
        assert!(matches!(
            q.cancel_now(a.id).await,
            Err(QueueError::Transition { .. })
        ));
    }

    #[tokio::test]
    async fn recovery_marks_running_jobs_interrupted_and_resume_requeues_them() {
        for t in test_dbs().await {
            recovery_marks_running_jobs_interrupted_and_resume_requeues_them_on(&t).await;
        }
    }

    async fn recovery_marks_running_jobs_interrupted_and_resume_requeues_them_on(t: &TestDb) {
        let store = t.store.clone();
        let q = Queue::new(store.clone(), 3, Duration::ZERO);
        let sample = store
            .sample_create(crate::store::samples::NewSample {
                name: "s".into(),
                material: "Al".into(),
                notes: String::new(),
            })
            .await
            .unwrap();
        let mut tx = store.begin().await.unwrap();
        let sweep = store
            .sweep_insert(
                &mut tx,
                &crate::store::sweeps::NewSweep {
                    sample_id: sample.id,
                    plan: &serde_json::json!({}),
                    theta_v_deg: 24.6,
                    azimuths_deg: &[0.0],
                    total_steps: 1,
                },
            )
            .await
            .unwrap();
        tx.commit().await.unwrap();
        let j = q
            .enqueue_now(JobSpec::Sweep { sweep_id: sweep }, 0)
            .await
            .unwrap();
        q.claim_now(Lane::Instrument).await.unwrap().unwrap();
        // A new process on the same database.
        store.close().await;
        let store2 = t.reopen().await;
        let q2 = Queue::new(store2, 3, Duration::ZERO);
        let rec = q2.recover_now().await.unwrap();
        assert_eq!(rec.len(), 1);
        assert_eq!(rec[0].state, JobState::Interrupted);
        assert_eq!(q2.job_for_sweep(sweep).await.unwrap().unwrap().id, j.id);
        assert_eq!(q2.resume_now(j.id).await.unwrap().state, JobState::Queued);
        assert_eq!(
            q2.claim_now(Lane::Instrument).await.unwrap().unwrap().0.id,
            j.id
        );
        assert!(matches!(
            q2.resume_now(j.id).await,
            Err(QueueError::Transition { .. })
        ));
    }

    #[tokio::test]
    async fn a_worker_whose_lease_expired_cannot_end_the_job_another_worker_took() {
        for t in test_dbs().await {
            a_worker_whose_lease_expired_cannot_end_the_job_another_worker_took_on(&t).await;
        }
    }

    async fn a_worker_whose_lease_expired_cannot_end_the_job_another_worker_took_on(t: &TestDb) {
        // Two processes on one database: a with a lease that runs out at once, b the reaper
        // and second claimer.
        let a = Queue::new(t.store.clone(), 3, Duration::ZERO).with_lease(Duration::from_millis(1));
        let b = Queue::new(t.store.clone(), 3, Duration::ZERO);
        assert_ne!(a.holder(), b.holder());
        let j = predict_job(&a, 1, 0).await;
        let (got, _) = a.claim_now(Lane::Compute).await.unwrap().unwrap();
        assert_eq!(got.worker_id.as_deref(), Some(a.holder()));
        tokio::time::sleep(Duration::from_millis(20)).await;
        // b's reaper: the expired job goes back to the queue through the table.
        let mut tx = t.store.begin().await.unwrap();
        let expired = b.expired(&mut tx).await.unwrap();
        assert_eq!(expired.iter().map(|j| j.id).collect::<Vec<_>>(), vec![j.id]);
        b.transition(
            &mut tx,
            &expired[0],
            Change::new(JobState::Queued, "lease expired"),
        )
        .await
        .unwrap();
        tx.commit().await.unwrap();
        let (again, _) = b.claim_now(Lane::Compute).await.unwrap().unwrap();
        assert_eq!((again.id, again.attempts), (j.id, 2));
        assert_eq!(again.worker_id.as_deref(), Some(b.holder()));
        let lease = again.leased_until.unwrap() - now_ms();
        assert!(lease > 25_000 && lease <= 30_000, "lease {lease} ms");
        // a comes back late: refused, and nothing changes.
        let late = a.finish_now(j.id, JobOutcome::Succeeded).await.unwrap_err();
        assert!(
            matches!(&late, QueueError::LeaseLost { state: JobState::Running, holder, .. } if holder == b.holder()),
            "{late}"
        );
        assert_eq!(a.renew_leases().await.unwrap(), 0, "a holds nothing");
        assert_eq!(b.renew_leases().await.unwrap(), 1);
        // Nothing is expired while b renews.
        let mut tx = t.store.begin().await.unwrap();
        assert!(a.expired(&mut tx).await.unwrap().is_empty());
        drop(tx);
        let done = b.finish_now(j.id, JobOutcome::Succeeded).await.unwrap();
        assert_eq!(done.state, JobState::Succeeded);
        assert_eq!(done.leased_until, None);
        let states: Vec<JobState> = b
            .history(j.id)
            .await
            .unwrap()
            .iter()
            .map(|h| h.to_state)
            .collect();
        use JobState::*;
        assert_eq!(states, vec![Queued, Running, Queued, Running, Succeeded]);
    }

    #[tokio::test]
    async fn a_cancel_asked_on_another_host_reaches_the_job_at_its_workers_next_heartbeat() {
        for t in test_dbs().await {
            a_cancel_asked_on_another_host_reaches_the_job_at_its_workers_next_heartbeat_on(&t)
                .await;
        }
    }

    async fn a_cancel_asked_on_another_host_reaches_the_job_at_its_workers_next_heartbeat_on(
        t: &TestDb,
    ) {
        // serve answers the API; worker holds the job (two processes on one database).
        let serve = Queue::new(t.store.clone(), 3, Duration::ZERO);
        let worker = Queue::new(t.store.clone(), 3, Duration::ZERO);
        let j = predict_job(&serve, 1, 0).await;
        let (_, ctl) = worker.claim_now(Lane::Compute).await.unwrap().unwrap();
        let asked = serve.cancel_now(j.id).await.unwrap();
        assert_eq!(asked.state, JobState::Running);
        assert!(asked.cancel_requested);
        // serve has no channel for it; the worker has not heard yet.
        assert_eq!(*ctl.borrow(), Control::Run);
        assert_eq!(worker.renew_leases().await.unwrap(), 1);
        assert_eq!(*ctl.borrow(), Control::Cancel);
        let done = worker
            .finish_now(j.id, JobOutcome::Cancelled)
            .await
            .unwrap();
        assert_eq!(done.state, JobState::Cancelled);
        assert_eq!(done.worker_id.as_deref(), Some(worker.holder()));
    }

    #[tokio::test]
    async fn workers_report_themselves_and_the_jobs_they_hold() {
        for t in test_dbs().await {
            workers_report_themselves_and_the_jobs_they_hold_on(&t).await;
        }
    }

    async fn workers_report_themselves_and_the_jobs_they_hold_on(t: &TestDb) {
        let a = Queue::new(t.store.clone(), 3, Duration::ZERO);
        let b = Queue::new(t.store.clone(), 3, Duration::ZERO);
        a.register(crate::queue::Role::Serve, 0).await.unwrap();
        b.register(crate::queue::Role::Worker, 2).await.unwrap();
        let j = predict_job(&a, 1, 0).await;
        b.claim_now(Lane::Compute).await.unwrap().unwrap();
        b.beat().await.unwrap();
        let w = a.workers(60_000).await.unwrap();
        assert_eq!(w.len(), 2, "{w:?}");
        // Found by id: the list is in id order, and ids end in a per-process counter, so
        // "…:10" sorts before "…:9" once enough queues were made.
        let find = |id: &str| {
            w.iter()
                .find(|x| x.id == id)
                .unwrap_or_else(|| panic!("{id}: {w:?}"))
        };
        let (sa, sb) = (find(a.holder()), find(b.holder()));
        assert_eq!(
            (sa.id.as_str(), sa.role.as_str(), sa.slots),
            (a.holder(), "serve", 0)
        );
        assert_eq!(
            (sb.id.as_str(), sb.role.as_str(), sb.slots),
            (b.holder(), "worker", 2)
        );
        assert_eq!(sb.pid, i64::from(std::process::id()));
        assert_eq!(sb.current_jobs, vec![j.id]);
        assert!(sa.current_jobs.is_empty());
        assert!(sb.heartbeat_at >= sb.started_at);
        b.unregister().await.unwrap();
        let w = a.workers(60_000).await.unwrap();
        let stopped = w.iter().find(|x| x.id == b.holder()).unwrap();
        assert!(stopped.stopped_at.is_some(), "{w:?}");
        let running = w.iter().find(|x| x.id == a.holder()).unwrap();
        assert!(running.stopped_at.is_none(), "{w:?}");
    }
}
