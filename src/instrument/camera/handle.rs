//! The camera device actor: one OS thread owns the [`CameraBackend`]; [`CameraHandle`]s send it
//! `(command, oneshot reply)` and await the reply under a deadline.
//!
//! A dedicated thread rather than a tokio task because backend calls block (libgphoto2 has no
//! async API) and may hang outright on a wedged USB link; a hung call then costs one thread, not
//! a runtime worker, and callers get [`CameraError::Timeout`] at their deadline. While idle the
//! thread calls [`CameraBackend::keep_alive`] so the camera does not fall asleep, and it retries
//! calls that fail with "camera busy" with a doubling backoff.

use super::{CameraBackend, CameraConfig, CameraError, CameraHealth, CameraInfo, RawFrame};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::time::Duration;
use tokio::sync::oneshot;

type Reply<T> = oneshot::Sender<Result<T, CameraError>>;

enum Command {
    Identify(Reply<CameraInfo>),
    Configure(Box<CameraConfig>, Reply<()>),
    Capture(f64, Reply<RawFrame>),
    Health(Reply<CameraHealth>),
}

/// Deadlines and retry policy the actor and its handles share, fixed at spawn.
#[derive(Debug, Clone, Copy)]
struct Timing {
    call: Duration,
    capture_extra: Duration,
    keepalive: Duration,
    busy_retries: u32,
    busy_backoff: Duration,
}

impl Timing {
    /// Sum of the sleeps between busy retries: backoff · (2^retries − 1).
    fn total_backoff(&self) -> Duration {
        self.busy_backoff * (2u32.saturating_pow(self.busy_retries.min(16)) - 1)
    }

    fn from_config(cfg: &CameraConfig) -> Timing {
        Timing {
            call: cfg.call_timeout(),
            capture_extra: Duration::from_secs_f64(cfg.capture_timeout_s),
            keepalive: Duration::from_secs_f64(cfg.keepalive_s),
            busy_retries: cfg.busy_retries,
            busy_backoff: Duration::from_millis(200),
        }
    }
}

/// Cloneable async handle to the camera actor.
#[derive(Clone)]
pub struct CameraHandle {
    tx: SyncSender<Command>,
    timing: Timing,
}

impl std::fmt::Debug for CameraHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraHandle")
            .field("timing", &self.timing)
            .finish()
    }
}

impl CameraHandle {
    /// Starts the actor thread for `backend` with the default deadlines of [`CameraConfig`].
    pub fn spawn(backend: Box<dyn CameraBackend>) -> CameraHandle {
        CameraHandle::spawn_with(backend, &CameraConfig::default())
    }

    /// Starts the actor thread with the deadlines, keep-alive period and busy retries of `cfg`.
    /// Does not configure the camera: call [`CameraHandle::configure`] for that.
    pub fn spawn_with(backend: Box<dyn CameraBackend>, cfg: &CameraConfig) -> CameraHandle {
        let timing = Timing::from_config(cfg);
        // A short queue: commands behind a hung call fail fast instead of piling up.
        let (tx, rx) = mpsc::sync_channel::<Command>(4);
        let spawned = std::thread::Builder::new()
            .name("camera-actor".into())
            .spawn(move || actor_loop(backend, rx, timing));
        if let Err(e) = spawned {
            // Without a thread every call reports ActorGone; say why once.
            tracing::error!(error = %e, "could not start the camera actor thread");
        }
        CameraHandle { tx, timing }
    }

    pub async fn identify(&self) -> Result<CameraInfo, CameraError> {
        self.call("identify", self.timing.call, Command::Identify)
            .await
    }

    /// Sets raw output, ISO, aperture and capture target.
    pub async fn configure(&self, cfg: &CameraConfig) -> Result<(), CameraError> {
        cfg.validate()?;
        let cfg = Box::new(cfg.clone());
        self.call("configure", self.timing.call, |r| {
            Command::Configure(cfg, r)
        })
        .await
    }

    /// Takes one raw frame at `exposure_s` seconds, downloaded.
    pub async fn capture(&self, exposure_s: f64) -> Result<RawFrame, CameraError> {
        if !(exposure_s.is_finite() && exposure_s > 0.0 && exposure_s <= 3600.0) {
            return Err(CameraError::Exposure {
                exposure_s,
                reason: "must be in (0, 3600] s".into(),
            });
        }
        let deadline = self.timing.capture_extra + Duration::from_secs_f64(exposure_s);
        self.call("capture", deadline, |r| Command::Capture(exposure_s, r))
            .await
    }

    pub async fn health(&self) -> Result<CameraHealth, CameraError> {
        self.call("health", self.timing.call, Command::Health).await
    }

    async fn call<T>(
        &self,
        op: &str,
        deadline: Duration,
        make: impl FnOnce(Reply<T>) -> Command,
    ) -> Result<T, CameraError> {
        // Busy retries sleep on the actor thread: the caller waits for them on top of the
        // call's own deadline, so a camera that is only busy is not reported as hung.
        let deadline = deadline + self.timing.total_backoff();
        let (reply_tx, reply_rx) = oneshot::channel();
        match self.tx.try_send(make(reply_tx)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                // The actor is stuck in an earlier call that outlived its deadline.
                return Err(CameraError::Timeout {
                    op: format!("{op} (queued behind earlier calls that have not returned)"),
                    after_s: 0.0,
                });
            }
            Err(TrySendError::Disconnected(_)) => return Err(CameraError::ActorGone),
        }
        match tokio::time::timeout(deadline, reply_rx).await {
            Ok(Ok(result)) => result,
            Ok(Err(_)) => Err(CameraError::ActorGone),
            Err(_) => Err(CameraError::Timeout {
                op: op.into(),
                after_s: deadline.as_secs_f64(),
            }),
        }
    }
}

fn actor_loop(mut backend: Box<dyn CameraBackend>, rx: mpsc::Receiver<Command>, timing: Timing) {
    loop {
        match rx.recv_timeout(timing.keepalive) {
            Ok(Command::Identify(r)) => {
                let _ = r.send(with_retry("identify", &timing, || backend.identify()));
            }
            Ok(Command::Configure(cfg, r)) => {
                let _ = r.send(with_retry("configure", &timing, || backend.configure(&cfg)));
            }
            Ok(Command::Capture(t, r)) => {
                let _ = r.send(with_retry("capture", &timing, || backend.capture(t)));
            }
            Ok(Command::Health(r)) => {
                let _ = r.send(with_retry("health", &timing, || backend.health()));
            }
            Err(RecvTimeoutError::Timeout) => {
                if let Err(e) = guarded("keep-alive", || backend.keep_alive()) {
                    tracing::warn!(error = %e, "camera keep-alive failed");
                }
            }
            Err(RecvTimeoutError::Disconnected) => return,
        }
    }
}

/// Runs `f`, retrying while the camera reports busy (PTP Device Busy), with doubling backoff.
fn with_retry<T>(
    op: &str,
    timing: &Timing,
    mut f: impl FnMut() -> Result<T, CameraError>,
) -> Result<T, CameraError> {
    let mut wait = timing.busy_backoff;
    let mut attempts = 1;
    loop {
        match guarded(op, &mut f) {
            Err(e) if e.is_busy() && attempts <= timing.busy_retries => {
                tracing::info!(op, attempts, "camera busy, retrying in {:?}", wait);
                std::thread::sleep(wait);
                wait *= 2;
                attempts += 1;
            }
            Err(CameraError::Busy { op, .. }) => return Err(CameraError::Busy { op, attempts }),
            other => return other,
        }
    }
}

/// A panicking backend must not kill the actor silently: report it as a driver error.
fn guarded<T>(op: &str, f: impl FnOnce() -> Result<T, CameraError>) -> Result<T, CameraError> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|_| {
        Err(CameraError::Driver {
            op: op.into(),
            code: 0,
            message: "camera backend panicked".into(),
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU32, Ordering};
    use std::time::SystemTime;

    /// A backend that is busy a set number of times, hangs on request, and counts keep-alives.
    struct Scripted {
        busy_left: u32,
        hang_capture: bool,
        keepalives: Arc<AtomicU32>,
    }

    impl CameraBackend for Scripted {
        fn identify(&mut self) -> Result<CameraInfo, CameraError> {
            if self.busy_left > 0 {
                self.busy_left -= 1;
                return Err(CameraError::Busy {
                    op: "identify".into(),
                    attempts: 1,
                });
            }
            Ok(CameraInfo {
                model: "scripted".into(),
                port: "none".into(),
                summary: String::new(),
            })
        }
        fn configure(&mut self, _cfg: &CameraConfig) -> Result<(), CameraError> {
            Ok(())
        }
        fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError> {
            if self.hang_capture {
                std::thread::sleep(Duration::from_secs(5));
            }
            Ok(RawFrame {
                bytes: vec![1, 2, 3],
                exposure_s,
                format: super::super::RawFormat::Dng,
                captured_at: SystemTime::now(),
                file_name: "x.dng".into(),
            })
        }
        fn health(&mut self) -> Result<CameraHealth, CameraError> {
            panic!("health check exploded")
        }
        fn keep_alive(&mut self) -> Result<(), CameraError> {
            self.keepalives.fetch_add(1, Ordering::SeqCst);
            Ok(())
        }
    }

    fn fast_config() -> CameraConfig {
        CameraConfig {
            call_timeout_s: 2.0,
            capture_timeout_s: 0.2,
            keepalive_s: 0.05,
            busy_retries: 3,
            ..Default::default()
        }
    }

    #[tokio::test]
    async fn busy_is_retried_then_reported_with_the_attempt_count() {
        let ka = Arc::new(AtomicU32::new(0));
        let cam = CameraHandle::spawn_with(
            Box::new(Scripted {
                busy_left: 2,
                hang_capture: false,
                keepalives: ka.clone(),
            }),
            &fast_config(),
        );
        let info = tokio::time::timeout(Duration::from_secs(10), cam.identify())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(info.model, "scripted");

        let cam = CameraHandle::spawn_with(
            Box::new(Scripted {
                busy_left: 100,
                hang_capture: false,
                keepalives: ka,
            }),
            &fast_config(),
        );
        let err = tokio::time::timeout(Duration::from_secs(10), cam.identify())
            .await
            .unwrap()
            .unwrap_err();
        assert_eq!(
            err,
            CameraError::Busy {
                op: "identify".into(),
                attempts: 4
            }
        );
    }

    #[tokio::test]
    async fn a_hung_capture_times_out_and_a_panic_becomes_an_error() {
        let ka = Arc::new(AtomicU32::new(0));
        let cam = CameraHandle::spawn_with(
            Box::new(Scripted {
                busy_left: 0,
                hang_capture: true,
                keepalives: ka.clone(),
            }),
            &fast_config(),
        );
        let err = tokio::time::timeout(Duration::from_secs(10), cam.capture(0.01))
            .await
            .unwrap()
            .unwrap_err();
        assert!(
            matches!(err, CameraError::Timeout { ref op, .. } if op == "capture"),
            "{err:?}"
        );
        assert!(matches!(
            cam.capture(-1.0).await,
            Err(CameraError::Exposure { .. })
        ));

        let cam = CameraHandle::spawn_with(
            Box::new(Scripted {
                busy_left: 0,
                hang_capture: false,
                keepalives: ka.clone(),
            }),
            &fast_config(),
        );
        let err = tokio::time::timeout(Duration::from_secs(10), cam.health())
            .await
            .unwrap()
            .unwrap_err();
        assert!(
            matches!(err, CameraError::Driver { ref message, .. } if message.contains("panicked"))
        );
        // The actor survived the panic.
        let frame = tokio::time::timeout(Duration::from_secs(10), cam.capture(0.5))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(frame.exposure_s, 0.5);
    }

    #[tokio::test]
    async fn idle_actor_keeps_the_camera_awake() {
        let ka = Arc::new(AtomicU32::new(0));
        let cam = CameraHandle::spawn_with(
            Box::new(Scripted {
                busy_left: 0,
                hang_capture: false,
                keepalives: ka.clone(),
            }),
            &fast_config(),
        );
        // Wait (bounded) until at least two keep-alives happened while idle.
        tokio::time::timeout(Duration::from_secs(10), async {
            while ka.load(Ordering::SeqCst) < 2 {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await
        .expect("no keep-alive while idle");
        drop(cam);
    }
}
