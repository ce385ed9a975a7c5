//! The sweep executor: the only code that moves the stage or captures. For each step not yet
//! stored: move → settle → acquire (bracket + HDR) → write frames atomically → store the point
//! durably → report progress; control signals (pause, cancel, shutdown) are honoured between
//! points, and the stage is stopped on abort, on failure and on shutdown.
//!
//! Resumption needs no separate checkpoint: the stored points are the checkpoint. A resumed
//! sweep expands the same plan, skips every stored step index, and re-uses the stored ROI;
//! `UNIQUE(sweep_id, step_index)` guarantees no step is stored twice.

use super::devices::{Acquirer, DeviceError, Instruments};
use super::plan::{Limits, SweepPlan, check_limits};
use crate::config::Config;
use crate::queue::worker::Runner;
use crate::queue::{Control, ControlRx, Job, JobOutcome, JobSpec, Progress, Queue};
use crate::store::sweeps::{SweepPoint, SweepState};
use crate::store::{Store, StoreError, to_ms};
use std::collections::HashSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Runs the instrument lane: sweeps, homing, single moves.
pub struct InstrumentRunner {
    pub store: Store,
    pub queue: Queue,
    pub instruments: Instruments,
    pub config: Arc<Config>,
}

/// Why a sweep stopped before its last step.
enum Stop {
    Cancelled,
    Shutdown,
    Failed { error: String, transient: bool },
}

impl From<DeviceError> for Stop {
    fn from(e: DeviceError) -> Self {
        Stop::Failed {
            error: e.message,
            transient: e.transient,
        }
    }
}

impl From<StoreError> for Stop {
    fn from(e: StoreError) -> Self {
        // A database that refuses a point is not worth hammering: fail and keep what is stored.
        Stop::Failed {
            error: e.to_string(),
            transient: false,
        }
    }
}

impl InstrumentRunner {
    fn limits(&self) -> Result<Limits, String> {
        Limits::from_motor_table(&self.config.motor.driver).map_err(|e| e.to_string())
    }

    /// Marks the sweep paused and waits for the next control signal other than Pause; returns
    /// it (Run, Cancel or Shutdown).
    async fn wait_for_resume(
        &self,
        sweep_id: i64,
        control: &mut ControlRx,
        why: &str,
    ) -> Result<Control, Stop> {
        self.store
            .sweep_set_state(sweep_id, SweepState::Paused, Some(why))
            .await?;
        tracing::info!(sweep = sweep_id, why, "sweep paused");
        loop {
            if control.changed().await.is_err() {
                return Ok(Control::Shutdown);
            }
            let c = *control.borrow_and_update();
            if c == Control::Run {
                self.store
                    .sweep_set_state(sweep_id, SweepState::Running, None)
                    .await?;
                tracing::info!(sweep = sweep_id, "sweep resumed");
            }
            if c != Control::Pause {
                return Ok(c);
            }
        }
    }

    /// Checks the control channel at a safe point between steps; `pause_reason` asks the
    /// operator for something (e.g. turning the sample) before the next step.
    async fn checkpoint(
        &self,
        sweep_id: i64,
        control: &mut ControlRx,
        pause_reason: Option<String>,
    ) -> Result<(), Stop> {
        let c = *control.borrow_and_update();
        let c = match (c, pause_reason) {
            (Control::Run, Some(why)) => self.wait_for_resume(sweep_id, control, &why).await?,
            (Control::Pause, why) => {
                let why = why.unwrap_or_else(|| "paused by the operator".into());
                self.wait_for_resume(sweep_id, control, &why).await?
            }
            (c, _) => c,
        };
        match c {
            Control::Cancel => Err(Stop::Cancelled),
            Control::Shutdown => Err(Stop::Shutdown),
            Control::Run | Control::Pause => Ok(()),
        }
    }

    async fn run_sweep(
        &self,
        job: &Job,
        sweep_id: i64,
        control: &mut ControlRx,
    ) -> Result<(), Stop> {
        let sweep = self.store.sweep_get(sweep_id).await?;
        let plan: SweepPlan =
            serde_json::from_value(sweep.plan.clone()).map_err(|e| Stop::Failed {
                error: format!("stored plan unreadable: {e}"),
                transient: false,
            })?;
        let steps = plan.expand();
        let stored: HashSet<i64> = self
            .store
            .sweep_stored_steps(sweep_id)
            .await?
            .into_iter()
            .collect();
        let limits = self.limits().map_err(|error| Stop::Failed {
            error,
            transient: false,
        })?;
        let todo: Vec<_> = steps
            .iter()
            .filter(|s| !stored.contains(&(s.index as i64)))
            .cloned()
            .collect();
        // Checked from where the stage really is, once homed: an unhomed counter means nothing.
        let refuse = |start: f64| -> Result<(), Stop> {
            let violations = check_limits(&todo, &limits, start);
            match violations.first() {
                Some(v) => Err(Stop::Failed {
                    error: format!(
                        "refusing to run: {} ({} violation(s))",
                        v.message,
                        violations.len()
                    ),
                    transient: false,
                }),
                None => Ok(()),
            }
        };
        let mut here = self.instruments.stage.status().await?;
        if !here.homed {
            tracing::info!(sweep = sweep_id, "stage not homed; homing first");
            here = self.instruments.stage.home().await?;
        }
        refuse(here.position_deg)?;
        // Same ROI for every angle (thesis §5.2): a resumed sweep keeps the one it found.
        let roi = self
            .store
            .sweep_points(sweep_id)
            .await?
            .first()
            .map(|p| p.roi.clone());
        let mut acq: Box<dyn Acquirer> = self
            .instruments
            .detector
            .start(plan.bracket.as_ref(), roi)?;
        self.store
            .sweep_set_state(sweep_id, SweepState::Running, None)
            .await?;
        tracing::info!(
            sweep = sweep_id,
            total = steps.len(),
            already = stored.len(),
            "sweep running"
        );
        let started = Instant::now();
        let mut done_here = 0usize;
        let mut prev_azimuth: Option<f64> = steps
            .iter()
            .rfind(|s| stored.contains(&(s.index as i64)))
            .map(|s| s.azimuth_deg);
        let total = steps.len();
        for step in &todo {
            let azimuth_change = prev_azimuth.is_some_and(|a| (a - step.azimuth_deg).abs() > 1e-9);
            let reason = (azimuth_change && plan.pause_between_azimuths).then(|| {
                format!(
                    "turn the sample to azimuth {}° and resume",
                    step.azimuth_deg
                )
            });
            self.checkpoint(sweep_id, control, reason).await?;
            prev_azimuth = Some(step.azimuth_deg);

            let moved = self.instruments.stage.move_to(step.theta_l_deg).await?;
            let moved_at = to_ms(moved.at);
            tokio::time::sleep(Duration::from_secs_f64(plan.settle_s)).await;
            let a = acq.acquire().await?;

            let dir = format!("sweeps/{sweep_id}/step-{:05}", step.index);
            let data = self.store.data_dir().clone();
            let frames = a.frames.clone();
            let map = a.map.clone();
            // File writes fsync: keep them off the async threads.
            let (frame_paths, map_path) =
                tokio::task::spawn_blocking(move || -> Result<_, StoreError> {
                    let mut paths = Vec::new();
                    for f in &frames {
                        paths.push(data.write_atomic(
                            &format!(
                                "{dir}/{}",
                                crate::store::files::safe_file_name(&f.file_name)
                            ),
                            &f.bytes,
                        )?);
                    }
                    let map_path = match &map {
                        Some(m) => Some(data.write_atomic(
                            &format!(
                                "{dir}/{}",
                                crate::store::files::safe_file_name(&m.file_name)
                            ),
                            &m.bytes,
                        )?),
                        None => None,
                    };
                    Ok((paths, map_path))
                })
                .await
                .map_err(|e| Stop::Failed {
                    error: format!("frame writer panicked: {e}"),
                    transient: false,
                })??;

            let point = SweepPoint {
                step_index: step.index as i64,
                azimuth_deg: step.azimuth_deg,
                repeat_index: step.repeat as i64,
                theta_l_deg: step.theta_l_deg,
                position_deg: moved.position_deg,
                exposures_s: a.exposures_s.clone(),
                flux: a.flux,
                sigma: a.sigma,
                valid_pixels: a.valid_pixels,
                roi: a.roi.clone(),
                frame_paths,
                map_path,
                moved_at,
                captured_at: to_ms(a.captured_at),
            };
            // Durable (synchronous=FULL) before the next move.
            self.store.sweep_point_insert(sweep_id, &point).await?;
            done_here += 1;
            let finished = stored.len() + done_here;
            let per_step = started.elapsed().as_secs_f64() / done_here as f64;
            let progress = Progress {
                fraction: finished as f64 / total.max(1) as f64,
                step: finished as u64,
                total_steps: total as u64,
                eta_s: Some(per_step * (total - finished) as f64),
                message: format!(
                    "θl {}° (azimuth {}°, repeat {})",
                    step.theta_l_deg, step.azimuth_deg, step.repeat
                ),
            };
            if let Err(e) = self.queue.set_progress(job.id, &progress).await {
                tracing::warn!(job = job.id, error = %e, "could not store progress");
            }
        }
        Ok(())
    }

    async fn sweep(&self, job: &Job, sweep_id: i64, mut control: ControlRx) -> JobOutcome {
        let result = self.run_sweep(job, sweep_id, &mut control).await;
        let (state, outcome, error) = match result {
            Ok(()) => (SweepState::Completed, JobOutcome::Succeeded, None),
            Err(stop) => {
                // Whatever ended the sweep early, the stage must not keep moving.
                self.instruments.stop_motor().await;
                // An emergency stop interrupts the move in flight, which the driver reports as
                // an error; with a cancel or shutdown pending, that is the operator's doing.
                let stop = match (*control.borrow(), stop) {
                    (Control::Cancel, Stop::Failed { .. }) => Stop::Cancelled,
                    (Control::Shutdown, Stop::Failed { .. }) => Stop::Shutdown,
                    (_, stop) => stop,
                };
                match stop {
                    Stop::Cancelled => (
                        SweepState::Aborted,
                        JobOutcome::Cancelled,
                        Some("aborted by the operator".to_string()),
                    ),
                    Stop::Shutdown => (
                        SweepState::Interrupted,
                        JobOutcome::Interrupted,
                        Some(
                            "server shut down; resume to continue after the last stored point"
                                .to_string(),
                        ),
                    ),
                    Stop::Failed { error, transient } => {
                        self.instruments.record_error(&error);
                        let retry = transient && job.attempts < job.max_attempts;
                        let state = if retry {
                            SweepState::Queued
                        } else {
                            SweepState::Failed
                        };
                        (
                            state,
                            JobOutcome::Failed {
                                error: error.clone(),
                                transient,
                            },
                            Some(error),
                        )
                    }
                }
            }
        };
        if let Err(e) = self
            .store
            .sweep_set_state(sweep_id, state, error.as_deref())
            .await
        {
            tracing::error!(sweep = sweep_id, error = %e, "could not record sweep state");
        }
        tracing::info!(sweep = sweep_id, state = state.as_str(), "sweep stopped");
        outcome
    }

    async fn single_move(&self, deg: f64) -> Result<(), DeviceError> {
        let limits = self.limits().map_err(|message| DeviceError {
            message,
            transient: false,
        })?;
        let here = self.instruments.stage.status().await?;
        let step = super::plan::Step {
            index: 0,
            azimuth_deg: 0.0,
            repeat: 0,
            theta_l_deg: deg,
        };
        if let Some(v) = check_limits(&[step], &limits, here.position_deg).first() {
            return Err(DeviceError {
                message: v.message.clone(),
                transient: false,
            });
        }
        self.instruments.stage.move_to(deg).await.map(|_| ())
    }
}

fn device_outcome(r: Result<(), DeviceError>, instruments: &Instruments) -> JobOutcome {
    match r {
        Ok(()) => JobOutcome::Succeeded,
        Err(e) => {
            instruments.record_error(&e.message);
            JobOutcome::Failed {
                error: e.message,
                transient: e.transient,
            }
        }
    }
}

impl Runner for InstrumentRunner {
    async fn run(&self, job: Job, control: ControlRx) -> JobOutcome {
        match job.spec {
            JobSpec::Sweep { sweep_id } => self.sweep(&job, sweep_id, control).await,
            JobSpec::Home => device_outcome(
                self.instruments.stage.home().await.map(|_| ()),
                &self.instruments,
            ),
            JobSpec::Move { position_deg } => {
                device_outcome(self.single_move(position_deg).await, &self.instruments)
            }
            JobSpec::Predict { .. } => JobOutcome::Failed {
                error: "predict is a compute job".into(),
                transient: false,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::queue::{JobState, Lane};
    use crate::store::samples::NewSample;
    use crate::store::testutil::temp_store;
    use crate::sweep::devices::{Acquisition, BoxFut, Detector, FrameFile, Stage, StageReading};
    use std::sync::Mutex;
    use std::time::SystemTime;

    /// Records every command; positions are exact.
    #[derive(Default)]
    struct Log {
        moves: Mutex<Vec<f64>>,
        stops: Mutex<u32>,
    }
    struct FakeStage(Arc<Log>);
    fn at(p: f64) -> StageReading {
        StageReading {
            position_deg: p,
            homed: true,
            moving: false,
            at: SystemTime::now(),
        }
    }
    impl Stage for FakeStage {
        fn move_to(&self, deg: f64) -> BoxFut<'_, Result<StageReading, DeviceError>> {
            self.0.moves.lock().unwrap().push(deg);
            Box::pin(async move { Ok(at(deg)) })
        }
        fn home(&self) -> BoxFut<'_, Result<StageReading, DeviceError>> {
            Box::pin(async { Ok(at(0.0)) })
        }
        fn stop(&self) -> BoxFut<'_, Result<StageReading, DeviceError>> {
            *self.0.stops.lock().unwrap() += 1;
            Box::pin(async { Ok(at(0.0)) })
        }
        fn status(&self) -> BoxFut<'_, Result<StageReading, DeviceError>> {
            let p = self.0.moves.lock().unwrap().last().copied().unwrap_or(0.0);
            Box::pin(async move { Ok(at(p)) })
        }
    }
    /// Flux = 1000 + position, from the stage log.
    struct FakeDetector(Arc<Log>);
    struct FakeAcq(Arc<Log>);
    impl Acquirer for FakeAcq {
        fn acquire(&mut self) -> BoxFut<'_, Result<Acquisition, DeviceError>> {
            let p = self.0.moves.lock().unwrap().last().copied().unwrap_or(0.0);
            Box::pin(async move {
                Ok(Acquisition {
                    exposures_s: vec![0.01],
                    flux: 1000.0 + p,
                    sigma: 1.0,
                    valid_pixels: 4,
                    roi: serde_json::json!({"x": 1}),
                    frames: vec![FrameFile {
                        file_name: "f.dng".into(),
                        bytes: vec![1, 2, 3],
                    }],
                    map: None,
                    captured_at: SystemTime::now(),
                })
            })
        }
    }
    impl Detector for FakeDetector {
        fn start(
            &self,
            _: Option<&serde_json::Value>,
            _: Option<serde_json::Value>,
        ) -> Result<Box<dyn Acquirer>, DeviceError> {
            Ok(Box::new(FakeAcq(self.0.clone())))
        }
        fn capture_time_s(&self, _: Option<&serde_json::Value>) -> Result<f64, String> {
            Ok(0.0)
        }
        fn describe(&self) -> BoxFut<'_, Result<serde_json::Value, DeviceError>> {
            Box::pin(async { Ok(serde_json::Value::Null) })
        }
    }

    async fn setup(angles: &[f64]) -> (InstrumentRunner, Arc<Log>, i64, tempfile::TempDir) {
        let (store, dir) = temp_store().await;
        let log = Arc::new(Log::default());
        let instruments = Instruments::new(
            Arc::new(FakeStage(log.clone())),
            Arc::new(FakeDetector(log.clone())),
            true,
        );
        let cfg = Config::default();
        let queue = Queue::new(store.clone(), 1, Duration::ZERO);
        let s = store
            .sample_create(NewSample {
                name: "s".into(),
                material: "Al".into(),
                notes: "".into(),
            })
            .await
            .unwrap();
        let mut plan = cfg.sweep.clone();
        plan.theta_l_deg = Some(angles.to_vec());
        plan.settle_s = 0.0;
        let sw = store
            .sweep_create(
                s.id,
                &serde_json::to_value(&plan).unwrap(),
                24.6,
                &[0.0],
                angles.len(),
            )
            .await
            .unwrap();
        let runner = InstrumentRunner {
            store,
            queue,
            instruments,
            config: Arc::new(cfg),
        };
        (runner, log, sw.id, dir)
    }

    #[tokio::test]
    async fn resumed_sweep_measures_only_the_missing_steps() {
        let angles = [-30.0, -25.0, -20.0, -15.0, -10.0];
        let (r, log, sweep, dir) = setup(&angles).await;
        // Steps 0 and 1 were stored before a crash.
        for (i, a) in angles.iter().take(2).enumerate() {
            let p = crate::store::sweeps::SweepPoint {
                step_index: i as i64,
                azimuth_deg: 0.0,
                repeat_index: 0,
                theta_l_deg: *a,
                position_deg: *a,
                exposures_s: vec![],
                flux: -1.0,
                sigma: 0.0,
                valid_pixels: 0,
                roi: serde_json::json!({"x": 1}),
                frame_paths: vec![],
                map_path: None,
                moved_at: 0,
                captured_at: 0,
            };
            r.store.sweep_point_insert(sweep, &p).await.unwrap();
        }
        r.queue
            .enqueue(JobSpec::Sweep { sweep_id: sweep }, 0)
            .await
            .unwrap();
        let (job, ctl) = r.queue.claim(Lane::Instrument).await.unwrap().unwrap();
        assert_eq!(r.run(job.clone(), ctl).await, JobOutcome::Succeeded);
        assert_eq!(*log.moves.lock().unwrap(), vec![-20.0, -15.0, -10.0]);
        let pts = r.store.sweep_points(sweep).await.unwrap();
        let flux: Vec<f64> = pts.iter().map(|p| p.flux).collect();
        assert_eq!(
            flux,
            vec![-1.0, -1.0, 980.0, 985.0, 990.0],
            "old points kept, new ones measured"
        );
        assert!(dir.path().join(&pts[4].frame_paths[0]).is_file());
        assert_eq!(
            r.store.sweep_get(sweep).await.unwrap().state,
            SweepState::Completed
        );
        let progress = r.queue.get(job.id).await.unwrap().progress.unwrap();
        assert_eq!(
            (progress.step, progress.total_steps, progress.fraction),
            (5, 5, 1.0)
        );
    }

    #[tokio::test]
    async fn cancel_stops_the_stage_and_aborts_between_points() {
        let (r, log, sweep, _dir) = setup(&[-30.0, -25.0, -20.0]).await;
        r.queue
            .enqueue(JobSpec::Sweep { sweep_id: sweep }, 0)
            .await
            .unwrap();
        let (job, ctl) = r.queue.claim(Lane::Instrument).await.unwrap().unwrap();
        assert!(r.queue.signal(job.id, Control::Cancel));
        let outcome = r.run(job.clone(), ctl).await;
        assert_eq!(outcome, JobOutcome::Cancelled);
        assert!(
            log.moves.lock().unwrap().is_empty(),
            "nothing moves after a cancel"
        );
        assert_eq!(*log.stops.lock().unwrap(), 1);
        assert_eq!(
            r.store.sweep_get(sweep).await.unwrap().state,
            SweepState::Aborted
        );
        let done = r.queue.finish(job.id, outcome).await.unwrap();
        assert_eq!(done.state, JobState::Cancelled);
    }

    #[tokio::test]
    async fn shutdown_leaves_the_sweep_interrupted_and_pause_waits_for_resume() {
        let (r, log, sweep, _dir) = setup(&[-30.0, -25.0]).await;
        let r = Arc::new(r);
        r.queue
            .enqueue(JobSpec::Sweep { sweep_id: sweep }, 0)
            .await
            .unwrap();
        let (job, ctl) = r.queue.claim(Lane::Instrument).await.unwrap().unwrap();
        r.queue.signal(job.id, Control::Pause);
        let rr = r.clone();
        let j = job.clone();
        let task = tokio::spawn(async move { rr.run(j, ctl).await });
        tokio::time::timeout(Duration::from_secs(10), async {
            while r.store.sweep_get(sweep).await.unwrap().state != SweepState::Paused {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        })
        .await
        .unwrap();
        assert!(
            log.moves.lock().unwrap().is_empty(),
            "paused before the first move"
        );
        r.queue.signal(job.id, Control::Shutdown);
        let outcome = tokio::time::timeout(Duration::from_secs(10), task)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(outcome, JobOutcome::Interrupted);
        assert_eq!(
            r.store.sweep_get(sweep).await.unwrap().state,
            SweepState::Interrupted
        );
        assert_eq!(
            *log.stops.lock().unwrap(),
            1,
            "the motor is stopped on shutdown"
        );
    }
}
