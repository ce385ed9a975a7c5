//! Sweeps: plan (dry run), create, look up, and the operator's pause / resume / cancel. The
//! plan is the configured `[sweep]` defaults with the request's typed overrides, expanded and
//! checked against the stage's one [`crate::instrument::motor::Limits`] before anything is
//! stored; the sweep and its job are created in one transaction.

use super::events::Event;
use super::{Page, Paged, Result, Service, ServiceError};
use crate::queue::{Control, Job, JobState};
use crate::store::SweepState;
use crate::store::sweeps::{NewSweep, Sweep, SweepPoint};
use crate::sweep::plan::{self, PlanOverrides, Step, SweepPlan, Violation};
use std::time::Duration;
use tokio::sync::broadcast;

/// How long a resume's reply waits for the paused executor to take it.
pub const RESUME_ACK_WAIT: Duration = Duration::from_secs(2);

/// The expanded plan with its limit check and estimate.
#[derive(Clone, Debug)]
pub struct DryRun {
    pub plan: SweepPlan,
    pub steps: Vec<Step>,
    pub violations: Vec<Violation>,
    pub estimated_duration_s: f64,
}

/// A queued sweep with its job.
#[derive(Clone, Debug)]
pub struct SweepCreated {
    pub sweep: Sweep,
    pub job: Job,
    pub estimated_duration_s: f64,
}

impl Service {
    /// Expands and checks a plan without storing anything.
    pub async fn sweep_dry_run(&self, sample_id: i64, o: &PlanOverrides) -> Result<DryRun> {
        self.store.sample_get(sample_id).await?;
        let plan = self.config.sweep.with(o)?;
        let steps = plan.expand();
        // Sweeps start from home (0°) in the worst case; the executor re-checks from the real
        // position before the first move.
        let violations = plan::check_limits(&steps, &self.limits, 0.0);
        let capture_s = self
            .instruments
            .detector
            .capture_time_s(plan.bracket.as_ref())?;
        let estimated_duration_s =
            plan::estimate_duration(&steps, &self.limits, 0.0, plan.settle_s, capture_s);
        Ok(DryRun {
            plan,
            steps,
            violations,
            estimated_duration_s,
        })
    }

    /// Queues a sweep whose plan respects the stage limits.
    pub async fn sweep_create(
        &self,
        sample_id: i64,
        o: &PlanOverrides,
        priority: i64,
    ) -> Result<SweepCreated> {
        let dry = self.sweep_dry_run(sample_id, o).await?;
        if !dry.violations.is_empty() {
            return Err(ServiceError::Limits {
                violations: dry.violations,
            });
        }
        let plan_json =
            serde_json::to_value(&dry.plan).map_err(|e| ServiceError::Internal(e.to_string()))?;
        let (sweep_id, job_id) = self
            .create_sweep_with_job(
                &NewSweep {
                    sample_id,
                    plan: &plan_json,
                    theta_v_deg: dry.plan.theta_v_deg,
                    azimuths_deg: &dry.plan.azimuths_deg,
                    total_steps: dry.steps.len(),
                },
                priority,
            )
            .await?;
        Ok(SweepCreated {
            sweep: self.store.sweep_get(sweep_id).await?,
            job: self.queue.get(job_id).await?,
            estimated_duration_s: dry.estimated_duration_s,
        })
    }

    pub async fn sweep_list(&self, sample_id: Option<i64>, page: Page) -> Result<Paged<Sweep>> {
        let rows = self
            .store
            .sweep_list(sample_id, page.before, page.limit + 1)
            .await?;
        Ok(Paged::from_fetched(rows, page.limit, |s| s.id))
    }

    /// The sweep and its latest job.
    pub async fn sweep_get(&self, id: i64) -> Result<(Sweep, Option<Job>)> {
        let sweep = self.store.sweep_get(id).await?;
        let job = self.queue.job_for_sweep(id).await?;
        Ok((sweep, job))
    }

    /// Stored points in step order, `limit` after step `after`; the cursor is the last step.
    pub async fn sweep_points(
        &self,
        id: i64,
        after: Option<i64>,
        limit: u32,
    ) -> Result<(Vec<SweepPoint>, Option<i64>)> {
        self.store.sweep_get(id).await?;
        let mut rows = self.store.sweep_points_page(id, after, limit + 1).await?;
        let more = rows.len() > limit as usize;
        rows.truncate(limit as usize);
        let next = if more {
            rows.last().map(|p| p.step_index)
        } else {
            None
        };
        Ok((rows, next))
    }

    async fn sweep_job(&self, id: i64) -> Result<(Sweep, Job)> {
        let (sweep, job) = self.sweep_get(id).await?;
        let job = job.ok_or_else(|| ServiceError::Internal(format!("sweep {id} has no job")))?;
        Ok((sweep, job))
    }

    /// Asks a running sweep to pause after its current point.
    pub async fn sweep_pause(&self, id: i64) -> Result<Sweep> {
        let (sweep, job) = self.sweep_job(id).await?;
        if job.state != JobState::Running
            || sweep.state != SweepState::Running
            || !self.queue.signal(job.id, Control::Pause)
        {
            return Err(ServiceError::Conflict(format!(
                "sweep {id} is {}, not running",
                sweep.state
            )));
        }
        Ok(self.store.sweep_get(id).await?)
    }

    /// A paused sweep continues; an interrupted one is queued again (it resumes after its last
    /// stored point) together with its job.
    ///
    /// A paused sweep's executor takes the resume at once and marks the sweep running; the
    /// reply waits for that (at most [`RESUME_ACK_WAIT`]), so a client that resumes and then
    /// polls never mistakes the pause it just ended for a new one. A sweep that pauses again
    /// straight away (its device still unplugged) is reported as it is then.
    pub async fn sweep_resume(&self, id: i64) -> Result<Sweep> {
        let (sweep, job) = self.sweep_job(id).await?;
        let mut events = self.events.subscribe();
        match (job.state, sweep.state) {
            (JobState::Running, SweepState::Paused) if self.queue.signal(job.id, Control::Run) => {
                let resumed = async {
                    loop {
                        match events.recv().await {
                            Ok(Event::SweepState {
                                sweep_id,
                                to: SweepState::Running,
                                ..
                            }) if sweep_id == id => return,
                            Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => {}
                            Err(broadcast::error::RecvError::Closed) => return,
                        }
                    }
                };
                if tokio::time::timeout(RESUME_ACK_WAIT, resumed)
                    .await
                    .is_err()
                {
                    tracing::info!(
                        sweep = id,
                        "resume signalled; the sweep has not taken it yet"
                    );
                }
            }
            (JobState::Interrupted, _) => {
                self.job_resume(job.id, "resumed by the operator").await?;
            }
            _ => {
                return Err(ServiceError::Conflict(format!(
                    "sweep {id} is {}; only paused or interrupted sweeps resume",
                    sweep.state
                )));
            }
        }
        Ok(self.store.sweep_get(id).await?)
    }

    /// Cancels a sweep: aborted at once when queued or interrupted; a running one stops the
    /// stage now and ends aborted at its next safe point.
    pub async fn sweep_cancel(&self, id: i64) -> Result<Sweep> {
        let (_, job) = self.sweep_job(id).await?;
        let job = self.job_cancel(job.id).await?;
        if job.state == JobState::Running {
            // Stop the stage now rather than at the end of the current move.
            self.instruments.stop_motor().await;
        }
        Ok(self.store.sweep_get(id).await?)
    }
}
