//! What the executor needs from the instruments, as two small capability traits (bluesky's
//! protocols): a [`Stage`] that moves and reports where it is, and a [`Detector`] that acquires
//! one point (exposure bracket → HDR flux). `rig.rs` implements them for the motor and camera
//! device actors; [`Instruments`] is the pair plus the last error, shared with the API for
//! status and emergency stop.

use serde::Serialize;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

pub type BoxFut<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// A device failure; `transient` ones (timeouts, busy) are worth a retry of the job.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct DeviceError {
    pub message: String,
    pub transient: bool,
}

/// A stage reading with its time.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StageReading {
    pub position_deg: f64,
    pub homed: bool,
    pub moving: bool,
    #[serde(skip)]
    pub at: SystemTime,
}

pub trait Stage: Send + Sync {
    /// Returns once the move completed (or fails with a timeout).
    fn move_to(&self, deg: f64) -> BoxFut<'_, Result<StageReading, DeviceError>>;
    fn home(&self) -> BoxFut<'_, Result<StageReading, DeviceError>>;
    fn stop(&self) -> BoxFut<'_, Result<StageReading, DeviceError>>;
    fn status(&self) -> BoxFut<'_, Result<StageReading, DeviceError>>;
}

/// One raw frame to keep in the data dir.
#[derive(Clone, Debug)]
pub struct FrameFile {
    pub file_name: String,
    pub bytes: Vec<u8>,
}

/// The result of acquiring one point.
#[derive(Clone, Debug)]
pub struct Acquisition {
    pub exposures_s: Vec<f64>,
    /// Counts per second summed over the ROI.
    pub flux: f64,
    pub sigma: f64,
    pub valid_pixels: i64,
    pub roi: serde_json::Value,
    pub frames: Vec<FrameFile>,
    /// The linear intensity map, encoded for storage (e.g. 16-bit PNG), if the detector makes one.
    pub map: Option<FrameFile>,
    pub captured_at: SystemTime,
}

/// Per-sweep detector state: the bracket policy's memory and the fixed ROI (the same ROI for
/// all angles, thesis §5.2).
pub trait Acquirer: Send {
    fn acquire(&mut self) -> BoxFut<'_, Result<Acquisition, DeviceError>>;
}

pub trait Detector: Send + Sync {
    /// Starts a sweep's acquisition with the plan's bracket policy JSON (`None`: default).
    /// `roi` re-uses a stored ROI when a sweep resumes.
    fn start(
        &self,
        bracket: Option<&serde_json::Value>,
        roi: Option<serde_json::Value>,
    ) -> Result<Box<dyn Acquirer>, DeviceError>;
    /// Seconds one acquisition takes with this policy (exposures plus overhead), for estimates.
    fn capture_time_s(&self, bracket: Option<&serde_json::Value>) -> Result<f64, String>;
    /// Identification and health for the status endpoint.
    fn describe(&self) -> BoxFut<'_, Result<serde_json::Value, DeviceError>>;
}

/// Snapshot for `/api/v1/instrument` and `/metrics`.
#[derive(Clone, Debug, Serialize)]
pub struct InstrumentStatus {
    pub position_deg: Option<f64>,
    pub homed: bool,
    pub moving: bool,
    pub camera: Option<serde_json::Value>,
    pub last_error: Option<String>,
    pub simulated: bool,
}

/// The instruments of the service. Only the sweep executor moves or captures; the API reads
/// status and may stop the stage (an emergency stop must not wait in the queue).
#[derive(Clone)]
pub struct Instruments {
    pub stage: Arc<dyn Stage>,
    pub detector: Arc<dyn Detector>,
    last_error: Arc<Mutex<Option<String>>>,
    pub simulated: bool,
}

impl Instruments {
    pub fn new(stage: Arc<dyn Stage>, detector: Arc<dyn Detector>, simulated: bool) -> Instruments {
        Instruments {
            stage,
            detector,
            last_error: Arc::new(Mutex::new(None)),
            simulated,
        }
    }

    pub fn record_error(&self, e: &str) {
        *self.last_error.lock().expect("last_error lock") = Some(e.to_string());
    }

    pub fn last_error(&self) -> Option<String> {
        self.last_error.lock().expect("last_error lock").clone()
    }

    pub async fn status(&self) -> InstrumentStatus {
        let (stage, camera) = tokio::join!(self.stage.status(), self.detector.describe());
        let mut last_error = self.last_error();
        let (position_deg, homed, moving) = match stage {
            Ok(r) => (Some(r.position_deg), r.homed, r.moving),
            Err(e) => {
                last_error = Some(format!("stage: {e}"));
                (None, false, false)
            }
        };
        let camera = match camera {
            Ok(c) => Some(c),
            Err(e) => {
                last_error = Some(format!("camera: {e}"));
                None
            }
        };
        InstrumentStatus {
            position_deg,
            homed,
            moving,
            camera,
            last_error,
            simulated: self.simulated,
        }
    }

    /// Stops the stage now; failures are recorded, not returned (nothing better can be done).
    pub async fn stop_motor(&self) {
        if let Err(e) = self.stage.stop().await {
            tracing::error!(error = %e, "stage stop failed");
            self.record_error(&format!("stop failed: {e}"));
        }
    }
}
