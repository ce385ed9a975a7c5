//! THE place where job, sweep and prediction states change. Every function here opens one
//! transaction, changes the job through `queue` (the job table) and the sweep or prediction it
//! runs through `store` (the sweep table), commits, and only then publishes the
//! [`Event`]s and does the after-commit steps (control channels, waking workers). So a sweep
//! and its job are never seen half-changed, and the worker and an operator's request cannot
//! interleave between the two writes (the transaction holds SQLite's write lock).
//!
//! A sweep follows its job ([`sweep_state_for`]); only pause and resume are the sweep's own
//! ([`Service::sweep_paused`], [`Service::sweep_resumed`]). A prediction is pending while its
//! job is queued, running or interrupted, and becomes done or failed when the job ends.

use super::events::Event;
use super::{Result, Service, ServiceError};
use crate::queue::{
    Cancelled, Change, Control, ControlRx, Finished, Job, JobOutcome, JobSpec, JobState, Lane,
};
use crate::store::predictions::{PredictedCurves, PredictionState};
use crate::store::sweeps::NewSweep;
use crate::store::{SweepState, Tx, now_ms};

/// The sweep state that goes with a job state.
pub fn sweep_state_for(job: JobState) -> SweepState {
    match job {
        JobState::Queued => SweepState::Queued,
        JobState::Running => SweepState::Running,
        JobState::Succeeded => SweepState::Completed,
        JobState::Failed => SweepState::Failed,
        JobState::Cancelled => SweepState::Aborted,
        JobState::Interrupted => SweepState::Interrupted,
    }
}

/// What a finished prediction job stores with its success.
#[derive(Clone, Debug)]
pub struct PredictionResult {
    pub curves: PredictedCurves,
    pub report: serde_json::Value,
    pub csv: String,
    pub csv_components: String,
}

/// A new prediction row, validated by the caller.
#[derive(Clone, Debug)]
pub struct NewPrediction<'a> {
    pub sample_id: i64,
    pub method: &'a str,
    pub params: &'a serde_json::Value,
    pub batch_ids: &'a [i64],
}

fn job_event(job: &Job, from: Option<JobState>, to: JobState, message: &str) -> Event {
    Event::JobState {
        job_id: job.id,
        kind: job.spec.kind(),
        from,
        to,
        message: message.to_string(),
        at_ms: now_ms(),
    }
}

impl Service {
    /// Moves the sweep or prediction of `job` along with the job's change to `to`, inside
    /// `tx`; returns the events to publish after commit.
    async fn follow(
        &self,
        tx: &mut Tx,
        job: &Job,
        to: JobState,
        error: Option<&str>,
        result: Option<&PredictionResult>,
    ) -> Result<Vec<Event>> {
        let mut events = Vec::new();
        match job.spec {
            JobSpec::Sweep { sweep_id } => {
                let target = sweep_state_for(to);
                let from = self
                    .store
                    .sweep_transition(tx, sweep_id, target, error)
                    .await?;
                events.push(Event::SweepState {
                    sweep_id,
                    job_id: job.id,
                    from: Some(from),
                    to: target,
                    error: error.map(str::to_string),
                    at_ms: now_ms(),
                });
            }
            JobSpec::Predict { prediction_id } => {
                let target = match to {
                    JobState::Succeeded => {
                        let r = result.ok_or_else(|| {
                            ServiceError::Internal(format!(
                                "prediction {prediction_id} succeeded without a result"
                            ))
                        })?;
                        self.store
                            .prediction_finish(
                                tx,
                                prediction_id,
                                &r.curves,
                                &r.report,
                                &r.csv,
                                &r.csv_components,
                            )
                            .await?;
                        Some(PredictionState::Done)
                    }
                    JobState::Failed | JobState::Cancelled => {
                        let why = match to {
                            JobState::Cancelled => "cancelled by the operator",
                            _ => error.unwrap_or("failed"),
                        };
                        self.store.prediction_fail(tx, prediction_id, why).await?;
                        Some(PredictionState::Failed)
                    }
                    JobState::Queued | JobState::Running | JobState::Interrupted => None,
                };
                if let Some(t) = target {
                    events.push(Event::PredictionState {
                        prediction_id,
                        job_id: job.id,
                        from: Some(PredictionState::Pending),
                        to: t,
                        at_ms: now_ms(),
                    });
                }
            }
            JobSpec::Home | JobSpec::Move { .. } => {}
        }
        Ok(events)
    }

    fn publish(&self, events: Vec<Event>) {
        for e in events {
            if let Event::JobState {
                job_id,
                kind,
                from,
                to,
                message,
                ..
            } = &e
            {
                tracing::info!(job = job_id, kind, from = ?from, to = %to, message, "job state changed");
            }
            if let Event::SweepState {
                sweep_id, from, to, ..
            } = &e
            {
                tracing::info!(sweep = sweep_id, from = ?from, to = %to, "sweep state changed");
            }
            self.events.publish(e);
        }
    }

    /// Creates a queued sweep and its queued job in one transaction; returns (sweep, job) ids.
    pub(crate) async fn create_sweep_with_job(
        &self,
        new: &NewSweep<'_>,
        priority: i64,
    ) -> Result<(i64, i64)> {
        let mut tx = self.store.begin().await?;
        let sweep_id = self.store.sweep_insert(&mut tx, new).await?;
        let spec = JobSpec::Sweep { sweep_id };
        let job_id = self.queue.enqueue(&mut tx, &spec, priority).await?;
        tx.commit().await?;
        let now = now_ms();
        self.publish(vec![
            Event::JobState {
                job_id,
                kind: spec.kind(),
                from: None,
                to: JobState::Queued,
                message: "enqueued".into(),
                at_ms: now,
            },
            Event::SweepState {
                sweep_id,
                job_id,
                from: None,
                to: SweepState::Queued,
                error: None,
                at_ms: now,
            },
        ]);
        self.queue.wake_workers();
        Ok((sweep_id, job_id))
    }

    /// Creates a pending prediction and its queued job in one transaction; returns
    /// (prediction, job) ids.
    pub(crate) async fn create_prediction_with_job(
        &self,
        new: &NewPrediction<'_>,
        priority: i64,
    ) -> Result<(i64, i64)> {
        let mut tx = self.store.begin().await?;
        let prediction_id = self
            .store
            .prediction_insert(
                &mut tx,
                new.sample_id,
                new.method,
                new.params,
                new.batch_ids,
            )
            .await?;
        let spec = JobSpec::Predict { prediction_id };
        let job_id = self.queue.enqueue(&mut tx, &spec, priority).await?;
        tx.commit().await?;
        let now = now_ms();
        self.publish(vec![
            Event::JobState {
                job_id,
                kind: spec.kind(),
                from: None,
                to: JobState::Queued,
                message: "enqueued".into(),
                at_ms: now,
            },
            Event::PredictionState {
                prediction_id,
                job_id,
                from: None,
                to: PredictionState::Pending,
                at_ms: now,
            },
        ]);
        self.queue.wake_workers();
        Ok((prediction_id, job_id))
    }

    /// Queues a job that runs in nothing else (home, move).
    pub(crate) async fn create_job(&self, spec: JobSpec, priority: i64) -> Result<Job> {
        let mut tx = self.store.begin().await?;
        let id = self.queue.enqueue(&mut tx, &spec, priority).await?;
        tx.commit().await?;
        let job = self.queue.get(id).await?;
        self.publish(vec![job_event(&job, None, JobState::Queued, "enqueued")]);
        self.queue.wake_workers();
        Ok(job)
    }

    /// Claims the next ready job of `lane`; its sweep goes running in the same transaction.
    /// A sweep job whose sweep cannot run (a database left inconsistent by an older version)
    /// fails at once instead of being claimed again and again.
    pub(crate) async fn claim(&self, lane: Lane) -> Result<Option<(Job, ControlRx)>> {
        let mut tx = self.store.begin().await?;
        let Some(job) = self.queue.claim(&mut tx, lane).await? else {
            return Ok(None);
        };
        let mut events = vec![job_event(
            &job,
            Some(JobState::Queued),
            JobState::Running,
            "claimed by a worker",
        )];
        match self
            .follow(&mut tx, &job, JobState::Running, None, None)
            .await
        {
            Ok(more) => events.extend(more),
            Err(ServiceError::Conflict(why)) => {
                let message = format!("cannot run: {why}");
                self.queue
                    .transition(
                        &mut tx,
                        &job,
                        Change {
                            error: Some(&message),
                            ..Change::new(JobState::Failed, &message)
                        },
                    )
                    .await?;
                tx.commit().await?;
                events.push(job_event(
                    &job,
                    Some(JobState::Running),
                    JobState::Failed,
                    &message,
                ));
                self.publish(events);
                return Ok(None);
            }
            Err(e) => return Err(e),
        }
        tx.commit().await?;
        let rx = self.queue.open_control(job.id);
        self.publish(events);
        Ok(Some((job, rx)))
    }

    /// Records how a running job ended, with its sweep's or prediction's state (and a
    /// prediction's result) in the same transaction.
    pub(crate) async fn finish(
        &self,
        job_id: i64,
        outcome: JobOutcome,
        result: Option<PredictionResult>,
    ) -> Result<Job> {
        let mut tx = self.store.begin().await?;
        let job = self.queue.get_in(&mut tx, job_id).await?;
        let error = match &outcome {
            JobOutcome::Failed { error, .. } => Some(error.clone()),
            JobOutcome::Cancelled => Some("aborted by the operator".to_string()),
            JobOutcome::Interrupted => {
                Some("server shut down; resume to continue after the last stored point".into())
            }
            JobOutcome::Succeeded => None,
        };
        let f: Finished = self.queue.finish(&mut tx, &job, outcome).await?;
        let mut events = vec![job_event(&job, Some(f.from), f.to, &f.message)];
        events.extend(
            self.follow(&mut tx, &job, f.to, error.as_deref(), result.as_ref())
                .await?,
        );
        tx.commit().await?;
        self.queue.finished(job_id, &f);
        self.publish(events);
        Ok(self.queue.get(job_id).await?)
    }

    /// The executor waits at a safe point: the sweep (not its job) goes paused.
    pub(crate) async fn sweep_paused(&self, job: &Job, sweep_id: i64, why: &str) -> Result<()> {
        self.sweep_own_change(job, sweep_id, SweepState::Paused, Some(why))
            .await
    }

    /// The executor continues after a pause.
    pub(crate) async fn sweep_resumed(&self, job: &Job, sweep_id: i64) -> Result<()> {
        self.sweep_own_change(job, sweep_id, SweepState::Running, None)
            .await
    }

    async fn sweep_own_change(
        &self,
        job: &Job,
        sweep_id: i64,
        to: SweepState,
        why: Option<&str>,
    ) -> Result<()> {
        let mut tx = self.store.begin().await?;
        let current = self.queue.get_in(&mut tx, job.id).await?;
        if current.state != JobState::Running {
            return Err(ServiceError::Conflict(format!(
                "job {} is {}; its sweep cannot go {to}",
                job.id, current.state
            )));
        }
        let from = self
            .store
            .sweep_transition(&mut tx, sweep_id, to, why)
            .await?;
        tx.commit().await?;
        self.publish(vec![Event::SweepState {
            sweep_id,
            job_id: job.id,
            from: Some(from),
            to,
            error: why.map(str::to_string),
            at_ms: now_ms(),
        }]);
        Ok(())
    }

    /// Cancels a job: at once when queued or interrupted (its sweep is aborted, its prediction
    /// failed, in the same transaction); a running one is asked to stop at its next safe point
    /// and ends through [`Service::finish`].
    pub async fn job_cancel(&self, job_id: i64) -> Result<Job> {
        let mut tx = self.store.begin().await?;
        let job = self.queue.get_in(&mut tx, job_id).await?;
        let c = self.queue.cancel(&mut tx, &job).await?;
        let mut events = Vec::new();
        if let Cancelled::Now { from } = c {
            events.push(job_event(
                &job,
                Some(from),
                JobState::Cancelled,
                "cancelled by the operator",
            ));
            events.extend(
                self.follow(
                    &mut tx,
                    &job,
                    JobState::Cancelled,
                    Some("aborted before it ran"),
                    None,
                )
                .await?,
            );
        }
        tx.commit().await?;
        if c == Cancelled::Requested {
            self.queue.signal(job_id, Control::Cancel);
            tracing::info!(job = job_id, "cancel requested for running job");
        }
        self.publish(events);
        Ok(self.queue.get(job_id).await?)
    }

    /// Puts an interrupted job back in the queue, with its sweep, in one transaction.
    pub(crate) async fn job_resume(&self, job_id: i64, message: &str) -> Result<Job> {
        let mut tx = self.store.begin().await?;
        let job = self.queue.get_in(&mut tx, job_id).await?;
        self.queue.resume(&mut tx, &job, message).await?;
        let mut events = vec![job_event(&job, Some(job.state), JobState::Queued, message)];
        events.extend(
            self.follow(&mut tx, &job, JobState::Queued, None, None)
                .await?,
        );
        tx.commit().await?;
        self.publish(events);
        self.queue.wake_workers();
        Ok(self.queue.get(job_id).await?)
    }

    /// Start-up: jobs the previous process left running are marked interrupted with their
    /// sweeps (resumable by the operator); interrupted prediction jobs are queued again at
    /// once, since a prediction is a pure computation that is safe to run again.
    pub(crate) async fn recover(&self) -> Result<Vec<Job>> {
        let mut tx = self.store.begin().await?;
        let jobs = self.queue.recover(&mut tx).await?;
        let mut events = Vec::new();
        for job in &jobs {
            tracing::warn!(
                job = job.id,
                kind = job.spec.kind(),
                "job was running when the server stopped; now interrupted"
            );
            events.push(job_event(
                job,
                Some(JobState::Running),
                JobState::Interrupted,
                "server stopped while it ran",
            ));
            let why = "server stopped mid-sweep; resume to continue";
            match self
                .follow(&mut tx, job, JobState::Interrupted, Some(why), None)
                .await
            {
                Ok(more) => events.extend(more),
                // A sweep already in an end state keeps it; the job alone is interrupted.
                Err(ServiceError::Conflict(e)) => {
                    tracing::warn!(job = job.id, error = %e, "sweep not marked interrupted")
                }
                Err(e) => return Err(e),
            }
        }
        tx.commit().await?;
        self.publish(events);
        let interrupted_predictions = interrupted_jobs(self, Lane::Compute).await?;
        for id in interrupted_predictions {
            self.job_resume(id, "re-queued at start-up: predictions are safe to rerun")
                .await?;
        }
        Ok(jobs)
    }
}

impl Service {
    /// The reaper: running compute jobs whose lease ran out (their worker died, hung or lost
    /// the database) go back to the queue through the table, or fail with their prediction
    /// when no attempt is left; one transaction for all, then one event each. Returns how many.
    pub(crate) async fn reap_expired(&self) -> Result<usize> {
        let mut tx = self.store.begin().await?;
        let jobs = self.queue.expired(&mut tx).await?;
        let mut events = Vec::new();
        for job in &jobs {
            let holder = job.worker_id.as_deref().unwrap_or("an unknown worker");
            if job.attempts < job.max_attempts {
                let msg = format!(
                    "lease of {holder} expired without a heartbeat (attempt {} of {}); queued again",
                    job.attempts, job.max_attempts
                );
                self.queue
                    .transition(&mut tx, job, Change::new(JobState::Queued, &msg))
                    .await?;
                events.push(job_event(
                    job,
                    Some(JobState::Running),
                    JobState::Queued,
                    &msg,
                ));
            } else {
                let msg = format!(
                    "lease of {holder} expired without a heartbeat on the last attempt ({} of {})",
                    job.attempts, job.max_attempts
                );
                self.queue
                    .transition(
                        &mut tx,
                        job,
                        Change {
                            error: Some(&msg),
                            ..Change::new(JobState::Failed, &msg)
                        },
                    )
                    .await?;
                events.push(job_event(
                    job,
                    Some(JobState::Running),
                    JobState::Failed,
                    &msg,
                ));
                events.extend(
                    self.follow(&mut tx, job, JobState::Failed, Some(&msg), None)
                        .await?,
                );
            }
        }
        tx.commit().await?;
        for job in &jobs {
            tracing::warn!(job = job.id, worker = ?job.worker_id, "lease expired; job reaped");
        }
        if !jobs.is_empty() {
            self.queue.wake_workers();
        }
        self.publish(events);
        Ok(jobs.len())
    }
}

/// Ids of the interrupted jobs of `lane`.
async fn interrupted_jobs(s: &Service, lane: Lane) -> Result<Vec<i64>> {
    Ok(s.queue
        .list(Some(JobState::Interrupted))
        .await
        .map_err(ServiceError::from)?
        .into_iter()
        .filter(|j| j.lane == lane)
        .map(|j| j.id)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::queue::state as job_state;
    use crate::service::testutil::service;
    use crate::store::samples::NewSample;
    use crate::store::sweep_state;

    /// Every job transition carries the sweep along a transition of the sweep table, from
    /// each sweep state that can go with the job's state (a running job's sweep is running or
    /// paused); and every pair of states is covered.
    #[test]
    fn every_job_transition_has_a_sweep_transition() {
        let sweep_states_of = |j: JobState| -> Vec<SweepState> {
            match j {
                JobState::Running => vec![SweepState::Running, SweepState::Paused],
                other => vec![sweep_state_for(other)],
            }
        };
        for from in JobState::ALL {
            for to in JobState::ALL {
                if job_state::check(from, to).is_none() {
                    continue;
                }
                for s in sweep_states_of(from) {
                    let target = sweep_state_for(to);
                    assert!(
                        sweep_state::check(s, target).is_some(),
                        "job {from} -> {to} needs sweep {s} -> {target}"
                    );
                }
            }
        }
        // The sweep's own changes happen while the job runs.
        assert!(sweep_state::check(SweepState::Running, SweepState::Paused).is_some());
        assert!(sweep_state::check(SweepState::Paused, SweepState::Running).is_some());
        // And no sweep transition exists that no job transition or pause explains.
        for &(f, t, _) in sweep_state::TRANSITIONS {
            let explained = (f, t) == (SweepState::Running, SweepState::Paused)
                || (f, t) == (SweepState::Paused, SweepState::Running)
                || JobState::ALL.iter().any(|&jf| {
                    JobState::ALL.iter().any(|&jt| {
                        job_state::check(jf, jt).is_some()
                            && sweep_states_of(jf).contains(&f)
                            && sweep_state_for(jt) == t
                    })
                });
            assert!(explained, "sweep {f} -> {t} has no job transition");
        }
    }

    async fn sweep(svc: &Service) -> (i64, i64) {
        let s = svc
            .store
            .sample_create(NewSample {
                name: "s".into(),
                material: "Al".into(),
                notes: String::new(),
            })
            .await
            .unwrap();
        let plan = serde_json::json!({});
        svc.create_sweep_with_job(
            &NewSweep {
                sample_id: s.id,
                plan: &plan,
                theta_v_deg: 24.6,
                azimuths_deg: &[0.0],
                total_steps: 2,
            },
            0,
        )
        .await
        .unwrap()
    }

    async fn states(svc: &Service, sweep: i64, job: i64) -> (SweepState, JobState) {
        (
            svc.store.sweep_get(sweep).await.unwrap().state,
            svc.queue.get(job).await.unwrap().state,
        )
    }

    #[tokio::test]
    async fn sweep_and_job_change_together_and_events_follow_commits() {
        let (svc, _log, _d) = service().await;
        let mut rx = svc.events().subscribe();
        let (sw, job) = sweep(&svc).await;
        assert_eq!(
            states(&svc, sw, job).await,
            (SweepState::Queued, JobState::Queued)
        );
        let (claimed, _ctl) = svc.claim(Lane::Instrument).await.unwrap().unwrap();
        assert_eq!(claimed.id, job);
        assert_eq!(
            states(&svc, sw, job).await,
            (SweepState::Running, JobState::Running)
        );
        svc.sweep_paused(&claimed, sw, "turn the sample")
            .await
            .unwrap();
        assert_eq!(
            states(&svc, sw, job).await,
            (SweepState::Paused, JobState::Running)
        );
        svc.finish(job, JobOutcome::Interrupted, None)
            .await
            .unwrap();
        assert_eq!(
            states(&svc, sw, job).await,
            (SweepState::Interrupted, JobState::Interrupted)
        );
        svc.job_resume(job, "resumed by the operator")
            .await
            .unwrap();
        assert_eq!(
            states(&svc, sw, job).await,
            (SweepState::Queued, JobState::Queued)
        );
        svc.job_cancel(job).await.unwrap();
        assert_eq!(
            states(&svc, sw, job).await,
            (SweepState::Aborted, JobState::Cancelled)
        );
        let mut seen = Vec::new();
        while let Ok(e) = rx.try_recv() {
            if let Event::SweepState { to, .. } = e {
                seen.push(to);
            }
        }
        use SweepState::*;
        assert_eq!(
            seen,
            vec![Queued, Running, Paused, Interrupted, Queued, Aborted]
        );
        // Nothing leaves an end state, for the sweep or the job.
        assert!(matches!(
            svc.job_cancel(job).await,
            Err(ServiceError::Conflict(_))
        ));
        assert!(svc.claim(Lane::Instrument).await.unwrap().is_none());
    }

    #[tokio::test]
    async fn a_transient_failure_requeues_both_and_a_final_one_fails_both() {
        let (svc, _log, _d) = service().await;
        let (sw, job) = sweep(&svc).await;
        for attempt in 1..=3 {
            svc.claim(Lane::Instrument).await.unwrap().unwrap();
            let failed = JobOutcome::Failed {
                error: format!("timeout {attempt}"),
                transient: true,
            };
            svc.finish(job, failed, None).await.unwrap();
            let expect = if attempt < 3 {
                (SweepState::Queued, JobState::Queued)
            } else {
                (SweepState::Failed, JobState::Failed)
            };
            assert_eq!(states(&svc, sw, job).await, expect, "attempt {attempt}");
        }
        let s = svc.store.sweep_get(sw).await.unwrap();
        assert_eq!(s.last_error.as_deref(), Some("timeout 3"));
        assert!(s.finished_at.is_some());
    }

    #[tokio::test]
    async fn recovery_interrupts_sweeps_and_requeues_predictions() {
        let (svc, _log, _d) = service().await;
        let (sw, job) = sweep(&svc).await;
        let sample = svc.store.sweep_get(sw).await.unwrap().sample_id;
        let (pred, pjob) = svc
            .create_prediction_with_job(
                &NewPrediction {
                    sample_id: sample,
                    method: "macf",
                    params: &serde_json::json!({}),
                    batch_ids: &[],
                },
                0,
            )
            .await
            .unwrap();
        svc.claim(Lane::Instrument).await.unwrap().unwrap();
        svc.claim(Lane::Compute).await.unwrap().unwrap();
        let rec = svc.recover().await.unwrap();
        assert_eq!(rec.len(), 2);
        assert_eq!(
            states(&svc, sw, job).await,
            (SweepState::Interrupted, JobState::Interrupted)
        );
        assert_eq!(svc.queue.get(pjob).await.unwrap().state, JobState::Queued);
        assert_eq!(
            svc.store.prediction_get(pred).await.unwrap().state,
            PredictionState::Pending
        );
        // The prediction job is found by its indexed column.
        assert_eq!(
            svc.queue
                .job_for_prediction(pred)
                .await
                .unwrap()
                .unwrap()
                .id,
            pjob
        );
    }
}
