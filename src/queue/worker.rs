//! Worker loops: claim a job of one lane, hand it to a [`Runner`], record the outcome.
//! The instrument lane has exactly one loop (one job at a time owns the motor and camera);
//! the compute lane has N loops whose runners do their work on blocking threads.

use super::{ControlRx, Job, JobOutcome, Lane, Queue};
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// How often an idle worker looks for due retries even without a wake-up.
const IDLE_POLL: Duration = Duration::from_millis(500);

/// Runs jobs of one lane. Implementations must return at safe points when the control channel
/// says `Cancel` or `Shutdown`.
pub trait Runner: Send + Sync + 'static {
    fn run(&self, job: Job, control: ControlRx) -> impl Future<Output = JobOutcome> + Send;
}

/// One worker: loops until `shutdown` turns true, finishing the job in hand first.
pub async fn run_lane<R: Runner>(
    queue: Queue,
    lane: Lane,
    runner: Arc<R>,
    mut shutdown: watch::Receiver<bool>,
) {
    loop {
        if *shutdown.borrow() {
            break;
        }
        match queue.claim(lane).await {
            Ok(Some((job, control))) => {
                let id = job.id;
                let outcome = runner.run(job, control).await;
                if let Err(e) = queue.finish(id, outcome).await {
                    tracing::error!(job = id, error = %e, "could not record job outcome");
                }
            }
            Ok(None) => {
                tokio::select! {
                    _ = queue.woken() => {}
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::queue::{Control, JobSpec, JobState};
    use crate::store::testutil::temp_store;

    /// Fails the first attempt of every job transiently, then waits for cancel on job 2.
    struct Flaky;
    impl Runner for Flaky {
        async fn run(&self, job: Job, mut control: ControlRx) -> JobOutcome {
            if job.attempts == 1 {
                return JobOutcome::Failed {
                    error: "port busy".into(),
                    transient: true,
                };
            }
            if job.spec == (JobSpec::Move { position_deg: 1.0 }) {
                while *control.borrow() != Control::Cancel {
                    if control.changed().await.is_err() {
                        break;
                    }
                }
                return JobOutcome::Cancelled;
            }
            JobOutcome::Succeeded
        }
    }

    async fn wait_for(q: &Queue, id: i64, state: JobState) {
        tokio::time::timeout(Duration::from_secs(10), async {
            while q.get(id).await.unwrap().state != state {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await
        .unwrap_or_else(|_| panic!("job {id} never reached {state}"));
    }

    #[tokio::test]
    async fn worker_retries_runs_and_cancels_running_jobs() {
        let (store, _d) = temp_store().await;
        let q = Queue::new(store, 3, Duration::from_millis(10));
        let (stop_tx, stop_rx) = watch::channel(false);
        let worker = tokio::spawn(run_lane(
            q.clone(),
            Lane::Instrument,
            Arc::new(Flaky),
            stop_rx,
        ));
        let home = q.enqueue(JobSpec::Home, 0).await.unwrap();
        wait_for(&q, home.id, JobState::Succeeded).await;
        assert_eq!(q.get(home.id).await.unwrap().attempts, 2);
        let mv = q
            .enqueue(JobSpec::Move { position_deg: 1.0 }, 0)
            .await
            .unwrap();
        tokio::time::timeout(Duration::from_secs(10), async {
            loop {
                let j = q.get(mv.id).await.unwrap();
                if j.state == JobState::Running && j.attempts == 2 {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await
        .unwrap();
        q.cancel(mv.id).await.unwrap();
        wait_for(&q, mv.id, JobState::Cancelled).await;
        stop_tx.send(true).unwrap();
        tokio::time::timeout(Duration::from_secs(10), worker)
            .await
            .unwrap()
            .unwrap();
    }
}
