//! `/api/v1/instrument`: status, and home / move (queued on the instrument lane, so they never
//! interleave with a sweep) / stop (immediate); `ports` lists the machine's serial ports with
//! their USB ids (read-only, the data of `gonio motor list --json`), so the operator can find
//! the TDC001 to configure as `motor.port`.

use super::{ApiError, ApiResult, AppState};
use crate::instrument::motor::ports::{self, PortInfo, PortKind};
use crate::queue::{Job, JobSpec, JobState, Lane};
use crate::sweep::InstrumentStatus;
use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Home and move jump the queue: an operator at the bench should not wait behind sweeps.
const OPERATOR_PRIORITY: i64 = 100;

#[utoipa::path(get, path = "/api/v1/instrument", tag = "instrument",
    responses((status = 200, description = "stage position, homed, camera, last error")))]
pub async fn instrument_status(State(s): State<AppState>) -> Json<InstrumentStatus> {
    Json(s.instruments.status().await)
}

#[utoipa::path(post, path = "/api/v1/instrument/home", tag = "instrument",
    responses((status = 202, description = "homing queued on the instrument lane")))]
pub async fn instrument_home(State(s): State<AppState>) -> ApiResult<(StatusCode, Json<Job>)> {
    Ok((
        StatusCode::ACCEPTED,
        Json(s.queue.enqueue(JobSpec::Home, OPERATOR_PRIORITY).await?),
    ))
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MoveRequest {
    /// Stage angle (= θl), degrees.
    pub position_deg: f64,
}

#[utoipa::path(post, path = "/api/v1/instrument/move", tag = "instrument", request_body = MoveRequest,
    responses((status = 202, description = "move queued"), (status = 400, description = "outside the soft limits")))]
pub async fn instrument_move(
    State(s): State<AppState>,
    Json(b): Json<MoveRequest>,
) -> ApiResult<(StatusCode, Json<Job>)> {
    let limits = crate::sweep::plan::Limits::from_motor_table(&s.config.motor.driver)?;
    let p = b.position_deg;
    if !p.is_finite() || p < limits.soft_min_deg || p > limits.soft_max_deg {
        return Err(ApiError::bad(format!(
            "position_deg {p} is outside the soft limits [{}, {}]",
            limits.soft_min_deg, limits.soft_max_deg
        )));
    }
    if let Some((lo, hi)) = limits
        .forbidden_deg
        .iter()
        .find(|(lo, hi)| p >= *lo && p <= *hi)
    {
        return Err(ApiError::bad(format!(
            "position_deg {p} is inside the forbidden range [{lo}, {hi}]"
        )));
    }
    Ok((
        StatusCode::ACCEPTED,
        Json(
            s.queue
                .enqueue(JobSpec::Move { position_deg: p }, OPERATOR_PRIORITY)
                .await?,
        ),
    ))
}

#[derive(Serialize)]
pub struct Stopped {
    pub status: InstrumentStatus,
    /// The instrument job that was running and is now being cancelled, if any.
    pub cancelled_job: Option<i64>,
}

#[utoipa::path(post, path = "/api/v1/instrument/stop", tag = "instrument",
    responses((status = 200, description = "stage stopped; a running sweep or move is cancelled")))]
pub async fn instrument_stop(State(s): State<AppState>) -> ApiResult<Json<Stopped>> {
    let running = s.queue.list(Some(JobState::Running)).await?;
    let job = running.into_iter().find(|j| j.lane == Lane::Instrument);
    if let Some(j) = &job {
        s.queue.cancel(j.id).await?;
    }
    s.instruments.stop_motor().await;
    Ok(Json(Stopped {
        status: s.instruments.status().await,
        cancelled_job: job.map(|j| j.id),
    }))
}

/// Kind of serial port.
#[derive(Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum SerialPortKind {
    Usb,
    Pci,
    Bluetooth,
    Unknown,
}

/// One serial port of the machine running the service.
#[derive(Serialize, ToSchema)]
pub struct SerialPort {
    /// Device path, the value for `motor.port`.
    #[schema(example = "/dev/ttyUSB0")]
    pub port: String,
    pub kind: SerialPortKind,
    /// USB vendor id, four lowercase hex digits (USB ports only).
    #[schema(example = "0403", pattern = "^[0-9a-f]{4}$")]
    pub vid: Option<String>,
    /// USB product id, four lowercase hex digits (USB ports only).
    #[schema(example = "faf0", pattern = "^[0-9a-f]{4}$")]
    pub pid: Option<String>,
    /// USB serial number (for a TDC001, the controller's serial).
    #[schema(example = "83812345")]
    pub serial_number: Option<String>,
    pub manufacturer: Option<String>,
    pub product: Option<String>,
    /// True when the USB id is the Thorlabs TDC001's, 0403:faf0.
    pub tdc001: bool,
}

impl From<PortInfo> for SerialPort {
    fn from(p: PortInfo) -> SerialPort {
        SerialPort {
            port: p.port,
            kind: match p.kind {
                PortKind::Usb => SerialPortKind::Usb,
                PortKind::Pci => SerialPortKind::Pci,
                PortKind::Bluetooth => SerialPortKind::Bluetooth,
                PortKind::Unknown => SerialPortKind::Unknown,
            },
            vid: p.vid,
            pid: p.pid,
            serial_number: p.serial_number,
            manufacturer: p.manufacturer,
            product: p.product,
            tdc001: p.tdc001,
        }
    }
}

#[utoipa::path(get, path = "/api/v1/instrument/ports", tag = "instrument",
    responses(
        (status = 200, description = "serial ports of this machine, TDC001s (USB 0403:faf0) first", body = [SerialPort]),
        (status = 503, description = "this machine cannot list its serial ports (no sysfs)")))]
pub async fn instrument_ports() -> ApiResult<Json<Vec<SerialPort>>> {
    // Enumeration reads sysfs: keep it off the async threads.
    let found = tokio::task::spawn_blocking(ports::list)
        .await
        .map_err(|e| ApiError::Internal(format!("serial port listing panicked: {e}")))?
        .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    Ok(Json(found.into_iter().map(SerialPort::from).collect()))
}
