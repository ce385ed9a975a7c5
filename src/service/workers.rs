//! Worker loops: claim a job of one lane (through [`super::lifecycle`]), run it, finish it
//! (through `lifecycle` again, so the job and its sweep or prediction end together). The
//! instrument lane has exactly one loop (one job at a time owns the motor and camera); the
//! compute lane has N loops whose work runs in the shared [`ComputePool`].
//!
//! [`SweepRecorder`] is the executor's [`Recorder`]: it keeps each measured point (frames
//! written atomically, the row on the `synchronous=FULL` connection), stores the progress and
//! publishes both as events, and turns the executor's pause and resume into sweep state
//! changes through the table.

use super::compute::ComputePool;
use super::events::Event;
use super::{Service, compute};
use crate::queue::{ControlRx, Job, JobOutcome, JobSpec, Lane, Progress};
use crate::store::sweeps::SweepPoint;
use crate::store::{StoreError, now_ms, to_ms};
use crate::sweep::devices::{Acquisition, BoxFut, StageReading};
use crate::sweep::executor::{Checkpoint, Executor, RecordError, Recorder};
use crate::sweep::plan::{Step, SweepPlan};
use std::time::Duration;
use tokio::sync::watch;

/// How often an idle worker looks for due retries even without a wake-up.
const IDLE_POLL: Duration = Duration::from_millis(500);

/// One worker: loops until `shutdown` turns true, finishing the job in hand first.
pub async fn run_lane(
    service: Service,
    lane: Lane,
    pool: ComputePool,
    mut shutdown: watch::Receiver<bool>,
) {
    let executor = Executor {
        instruments: service.instruments().clone(),
        limits: service.limits().clone(),
    };
    loop {
        if *shutdown.borrow() {
            break;
        }
        match service.claim(lane).await {
            Ok(Some((job, mut control))) => {
                let id = job.id;
                let (outcome, result) =
                    run_job(&service, &executor, &pool, &job, &mut control).await;
                let interrupted = outcome == JobOutcome::Interrupted;
                match service.finish(id, outcome, result).await {
                    Ok(_) if interrupted && job.lane == Lane::Compute => {
                        // A prediction is a pure computation: queue it again at once, so
                        // another worker (or this process when it starts again) finishes it.
                        if let Err(e) = service
                            .job_resume(
                                id,
                                "re-queued: its worker stopped; predictions are safe to rerun",
                            )
                            .await
                        {
                            tracing::error!(job = id, error = %e, "could not queue an interrupted prediction again");
                        }
                    }
                    Ok(_) => {}
                    Err(e) => {
                        tracing::error!(job = id, error = %e, "could not record job outcome");
                    }
                }
                if matches!(job.spec, JobSpec::Home | JobSpec::Move { .. }) {
                    service.publish_instrument(job.spec.kind()).await;
                }
            }
            Ok(None) => {
                tokio::select! {
                    _ = service.queue().woken() => {}
                    _ = tokio::time::sleep(IDLE_POLL) => {}
                    _ = shutdown.changed() => {}
                }
            }
            Err(e) => {
                tracing::error!(lane = lane.as_str(), error = %e, "could not claim a job");
                tokio::time::sleep(IDLE_POLL).await;
            }
        }
    }
    tracing::info!(lane = lane.as_str(), "worker stopped");
}

/// This process's heartbeat, every `workers.heartbeat_s` until `shutdown`: renews the leases
/// of the jobs it holds, stamps its `workers` row, and reaps leases other processes let run
/// out. A database that does not answer is retried at the next beat; with `give_up` (a
/// `gonio worker`) that many failed beats in a row end the loop with the reason, which the
/// worker reports before it exits (its leases then run out and other workers take its jobs).
pub async fn heartbeat(
    service: Service,
    mut shutdown: watch::Receiver<bool>,
    give_up: Option<u32>,
) -> Option<String> {
    let every = Duration::from_secs_f64(service.config().workers.heartbeat_s);
    let mut failures = 0u32;
    loop {
        let beat = async {
            service.queue().renew_leases().await?;
            service.queue().beat().await?;
            service.reap_expired().await?;
            Ok::<_, super::ServiceError>(())
        };
        match tokio::time::timeout(every.max(Duration::from_secs(1)) * 2, beat).await {
            Ok(Ok(())) => {
                if failures > 0 {
                    tracing::info!(after = failures, "database answers again");
                }
                failures = 0;
            }
            Ok(Err(e)) => {
                failures += 1;
                tracing::warn!(error = %e, failures, "heartbeat failed");
                if give_up.is_some_and(|n| failures >= n) {
                    return Some(format!(
                        "the database failed {failures} heartbeats in a row, {:.1} s apart: {e}",
                        every.as_secs_f64()
                    ));
                }
            }
            Err(_) => {
                failures += 1;
                tracing::warn!(failures, "heartbeat timed out");
                if give_up.is_some_and(|n| failures >= n) {
                    return Some(format!(
                        "the database did not answer {failures} heartbeats in a row, {:.1} s apart",
                        every.as_secs_f64()
                    ));
                }
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(every) => {}
            _ = shutdown.changed() => {}
        }
        if *shutdown.borrow() {
            return None;
        }
    }
}

async fn run_job(
    service: &Service,
    executor: &Executor,
    pool: &ComputePool,
    job: &Job,
    control: &mut ControlRx,
) -> (JobOutcome, Option<super::lifecycle::PredictionResult>) {
    match job.spec {
        JobSpec::Sweep { sweep_id } => {
            let plan = match service.store().sweep_get(sweep_id).await.map(|s| {
                serde_json::from_value::<SweepPlan>(s.plan)
                    .map_err(|e| format!("stored plan unreadable: {e}"))
            }) {
                Ok(Ok(plan)) => plan,
                Ok(Err(error)) => {
                    return (
                        JobOutcome::Failed {
                            error,
                            transient: false,
                        },
                        None,
                    );
                }
                Err(e) => {
                    return (
                        JobOutcome::Failed {
                            transient: matches!(e, StoreError::Db { .. }),
                            error: e.to_string(),
                        },
                        None,
                    );
                }
            };
            let rec = SweepRecorder {
                service: service.clone(),
                job: job.clone(),
                sweep_id,
            };
            (executor.sweep(&plan, &rec, control).await, None)
        }
        JobSpec::Home => (executor.home().await, None),
        JobSpec::Move { position_deg } => (executor.move_to(position_deg).await, None),
        JobSpec::Predict { prediction_id } => {
            compute::run(service.store(), pool, prediction_id, control).await
        }
    }
}

/// The recorder of one running sweep.
pub struct SweepRecorder {
    service: Service,
    job: Job,
    sweep_id: i64,
}

fn rec_err(e: impl std::fmt::Display) -> RecordError {
    RecordError(e.to_string())
}

impl SweepRecorder {
    async fn keep(
        &self,
        step: &Step,
        moved: &StageReading,
        a: Acquisition,
        progress: Progress,
    ) -> Result<(), RecordError> {
        let store = self.service.store();
        let dir = format!("sweeps/{}/step-{:05}", self.sweep_id, step.index);
        let data = store.data_dir().clone();
        let frames = a.frames;
        let map = a.map;
        // File writes fsync: keep them off the async threads.
        let (frame_paths, map_path) =
            tokio::task::spawn_blocking(move || -> Result<_, StoreError> {
                let name = |f: &str| format!("{dir}/{}", crate::store::files::safe_file_name(f));
                let mut paths = Vec::new();
                for f in &frames {
                    paths.push(data.write_atomic(&name(&f.file_name), &f.bytes)?);
                }
                let map_path = match &map {
                    Some(m) => Some(data.write_atomic(&name(&m.file_name), &m.bytes)?),
                    None => None,
                };
                Ok((paths, map_path))
            })
            .await
            .map_err(|e| rec_err(format!("frame writer panicked: {e}")))?
            .map_err(rec_err)?;
        let point = SweepPoint {
            step_index: step.index as i64,
            azimuth_deg: step.azimuth_deg,
            repeat_index: step.repeat as i64,
            theta_l_deg: step.theta_l_deg,
            position_deg: moved.position_deg,
            exposures_s: a.exposures_s,
            flux: a.flux,
            sigma: a.sigma,
            valid_pixels: a.valid_pixels,
            roi: a.roi,
            frame_paths,
            map_path,
            moved_at: to_ms(moved.at),
            captured_at: to_ms(a.captured_at),
        };
        store
            .sweep_point_insert(self.sweep_id, &point)
            .await
            .map_err(rec_err)?;
        let events = self.service.events();
        events.publish(Event::SweepPoint {
            sweep_id: self.sweep_id,
            step_index: point.step_index,
            theta_l_deg: point.theta_l_deg,
            position_deg: point.position_deg,
            flux: point.flux,
            sigma: point.sigma,
            at_ms: now_ms(),
        });
        if let Err(e) = self
            .service
            .queue()
            .set_progress(self.job.id, &progress)
            .await
        {
            tracing::warn!(job = self.job.id, error = %e, "could not store progress");
        }
        events.publish(Event::JobProgress {
            job_id: self.job.id,
            progress,
            at_ms: now_ms(),
        });
        Ok(())
    }
}

impl Recorder for SweepRecorder {
    fn checkpoint(&self) -> BoxFut<'_, Result<Checkpoint, RecordError>> {
        Box::pin(async move {
            let store = self.service.store();
            let stored_steps = store
                .sweep_stored_steps(self.sweep_id)
                .await
                .map_err(rec_err)?
                .into_iter()
                .collect();
            let roi = store
                .sweep_points(self.sweep_id)
                .await
                .map_err(rec_err)?
                .first()
                .map(|p| p.roi);
            Ok(Checkpoint { stored_steps, roi })
        })
    }

    fn point<'a>(
        &'a self,
        step: &'a Step,
        moved: &'a StageReading,
        acquisition: Acquisition,
        progress: Progress,
    ) -> BoxFut<'a, Result<(), RecordError>> {
        Box::pin(self.keep(step, moved, acquisition, progress))
    }

    fn paused<'a>(&'a self, why: &'a str) -> BoxFut<'a, Result<(), RecordError>> {
        Box::pin(async move {
            self.service
                .sweep_paused(&self.job, self.sweep_id, why)
                .await
                .map_err(rec_err)
        })
    }

    fn resumed(&self) -> BoxFut<'_, Result<(), RecordError>> {
        Box::pin(async move {
            self.service
                .sweep_resumed(&self.job, self.sweep_id)
                .await
                .map_err(rec_err)
        })
    }
}
