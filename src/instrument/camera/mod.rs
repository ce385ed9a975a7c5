//! Camera capture (libgphoto2 or simulated) and HDR radiometry (raw frames to flux).
//!
//! Core types and the flow through them:
//! - [`CameraBackend`] is the synchronous capability a camera driver implements (identify,
//!   configure, capture one raw frame at an exposure time, health). Two implementations:
//!   [`sim::SimCamera`] (renders a beam footprint and writes real DNG files) and, behind the
//!   cargo feature `camera-gphoto2`, `gphoto::GphotoBackend` (a Nikon DSLR over libgphoto2).
//! - [`CameraHandle`] is the device actor: one dedicated OS thread owns the backend (libgphoto2
//!   calls block and can hang), callers hold a cloneable async handle and every call is awaited
//!   with a deadline, so a hung camera turns into [`CameraError::Timeout`] instead of a stuck sweep.
//! - A capture yields a [`RawFrame`]: the file bytes exactly as the camera wrote them (NEF or DNG)
//!   plus exposure time and timestamp.
//! - [`hdr`] turns the frames of one incident angle into a [`hdr::FluxEstimate`]: rawler decode →
//!   green CFA sites → black-level subtraction → drop (near-)saturated sites per exposure →
//!   per-site Σ values / Σ exposure times (a linear [`hdr::IntensityMap`], DN/s) → Σ over a
//!   fixed square [`hdr::Roi`] (thesis §5.2.1).
//! - [`bracket::BracketPolicy`] picks the exposures of the next angle from the previous flux.
//!
//! Units: exposure times in seconds, raw levels in DN (digital numbers of the raw file), intensity
//! in DN/s, angles in degrees at this interface (the simulated camera's angle source).

pub mod bracket;
mod error;
#[cfg(feature = "camera-gphoto2")]
pub mod gphoto;
mod handle;
pub mod hdr;
pub mod raw;
pub mod sim;

pub use error::{CameraError, GpErrorCode, classify_gphoto_error};
pub use handle::CameraHandle;

use serde::{Deserialize, Serialize};
use std::time::{Duration, SystemTime};

/// Container format of a raw frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RawFormat {
    /// Nikon Electronic Format, what the D7000 writes with `imagequality` = "NEF (Raw)".
    Nef,
    /// Adobe Digital Negative, what the simulated camera writes.
    Dng,
}

impl RawFormat {
    /// The usual file extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            RawFormat::Nef => "nef",
            RawFormat::Dng => "dng",
        }
    }

    /// Guesses the format from a file name's extension (case-insensitive).
    pub fn from_file_name(name: &str) -> Option<RawFormat> {
        let ext = name.rsplit_once('.')?.1.to_ascii_lowercase();
        match ext.as_str() {
            "nef" | "nrw" => Some(RawFormat::Nef),
            "dng" => Some(RawFormat::Dng),
            _ => None,
        }
    }
}

/// One raw capture: the file bytes as written by the camera, and how they were taken.
#[derive(Clone)]
pub struct RawFrame {
    pub bytes: Vec<u8>,
    /// Exposure time actually set on the camera, seconds.
    pub exposure_s: f64,
    pub format: RawFormat,
    pub captured_at: SystemTime,
    /// Name of the file on the camera (or the simulated name), e.g. `DSC_0042.NEF`.
    pub file_name: String,
}

impl std::fmt::Debug for RawFrame {
    /// The bytes are summarised: a frame is megabytes.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawFrame")
            .field("file_name", &self.file_name)
            .field("format", &self.format)
            .field("exposure_s", &self.exposure_s)
            .field("bytes", &format_args!("{} bytes", self.bytes.len()))
            .field("captured_at", &self.captured_at)
            .finish()
    }
}

/// What a camera says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub model: String,
    /// Port or transport, e.g. `usb:001,004` or `sim`.
    pub port: String,
    /// Driver summary (libgphoto2's summary text, or the simulation's parameters).
    pub summary: String,
}

/// Result of a health check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraHealth {
    /// The camera answered and is ready to capture.
    pub ok: bool,
    /// Human-readable detail: battery level, capture target, why not ok.
    pub detail: String,
    #[serde(with = "system_time_secs")]
    pub at: SystemTime,
}

mod system_time_secs {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::time::{Duration, SystemTime, UNIX_EPOCH};

    pub fn serialize<S: Serializer>(t: &SystemTime, s: S) -> Result<S::Ok, S::Error> {
        let secs = t
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        s.serialize_f64(secs)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<SystemTime, D::Error> {
        let secs = f64::deserialize(d)?;
        Ok(UNIX_EPOCH + Duration::from_secs_f64(secs.max(0.0)))
    }
}

/// Camera and radiometry settings (the `[camera]` table of the service configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// ISO sensitivity set on the camera. Low ISO keeps the full well and dynamic range.
    pub iso: u32,
    /// Aperture f-number; a high f-number makes the lens's solid angle small (thesis §5.2.2).
    pub aperture: f64,
    /// Side of the square region of interest, raw pixels (thesis §5.2.1: fixed for all angles).
    pub roi_size: usize,
    /// Fraction of the white level (above black) at which a raw site counts as near-saturated.
    pub saturation_fraction: f64,
    /// Sensor gain, electrons per DN, at `iso` (shot-noise propagation).
    pub gain_e_per_dn: f64,
    /// Read noise, DN rms (read-noise propagation).
    pub read_noise_dn: f64,
    /// libgphoto2 `capturetarget` choice: "Internal RAM" (frames are downloaded and deleted at
    /// once) or "Memory card".
    pub capture_target: String,
    /// Record a real camera's exposure as the exact 1/3-stop power of two behind the nominal
    /// shutter speed ([`bracket::apex_seconds`]) rather than the rounded name.
    pub apex_exposure_times: bool,
    /// Exposure bracketing from angle to angle.
    pub bracket: bracket::BracketPolicy,
    /// Deadline for one camera call (configure, identify, health), seconds.
    pub call_timeout_s: f64,
    /// Extra deadline on top of the exposure time for a capture and its download, seconds.
    pub capture_timeout_s: f64,
    /// Poll the camera for events when idle this long, seconds, so it does not fall asleep.
    pub keepalive_s: f64,
    /// Retries of a call that fails with "camera busy" (PTP Device Busy), with doubling backoff.
    pub busy_retries: u32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            iso: 100,
            aperture: 16.0,
            roi_size: 32,
            saturation_fraction: 0.9,
            // Nikon D7000 at ISO 100: ~49 ke- full well over 14 bits.
            gain_e_per_dn: 3.0,
            read_noise_dn: 2.5,
            capture_target: "Internal RAM".into(),
            apex_exposure_times: true,
            bracket: bracket::BracketPolicy::default(),
            call_timeout_s: 10.0,
            capture_timeout_s: 20.0,
            keepalive_s: 30.0,
            busy_retries: 5,
        }
    }
}

impl CameraConfig {
    /// The HDR options these settings imply.
    pub fn hdr_options(&self) -> hdr::HdrOptions {
        hdr::HdrOptions {
            saturation_fraction: self.saturation_fraction,
            roi_size: self.roi_size,
            noise: hdr::NoiseModel {
                gain_e_per_dn: self.gain_e_per_dn,
                read_noise_dn: self.read_noise_dn,
            },
        }
    }

    /// Checks ranges; says which field is wrong.
    pub fn validate(&self) -> Result<(), CameraError> {
        let bad = |field: &str, why: String| {
            Err(CameraError::Config {
                field: field.into(),
                reason: why,
            })
        };
        if self.iso == 0 {
            return bad("iso", "must be positive".into());
        }
        if !(self.aperture.is_finite() && self.aperture > 0.0) {
            return bad(
                "aperture",
                format!("{} is not a positive f-number", self.aperture),
            );
        }
        if self.roi_size < 2 {
            return bad(
                "roi_size",
                format!("{} px is too small (at least 2)", self.roi_size),
            );
        }
        if !(self.saturation_fraction > 0.0 && self.saturation_fraction <= 1.0) {
            return bad(
                "saturation_fraction",
                format!("{} is not in (0, 1]", self.saturation_fraction),
            );
        }
        if !(self.gain_e_per_dn.is_finite() && self.gain_e_per_dn > 0.0) {
            return bad(
                "gain_e_per_dn",
                format!("{} must be positive", self.gain_e_per_dn),
            );
        }
        if !(self.read_noise_dn.is_finite() && self.read_noise_dn >= 0.0) {
            return bad(
                "read_noise_dn",
                format!("{} must be non-negative", self.read_noise_dn),
            );
        }
        for (field, v) in [
            ("call_timeout_s", self.call_timeout_s),
            ("capture_timeout_s", self.capture_timeout_s),
            ("keepalive_s", self.keepalive_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, format!("{v} s must be positive"));
            }
        }
        self.bracket
            .validate()
            .map_err(|reason| CameraError::Config {
                field: "bracket".into(),
                reason,
            })
    }

    pub fn call_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.call_timeout_s)
    }

    /// Deadline for capturing (and downloading) one frame of `exposure_s`.
    pub fn capture_timeout(&self, exposure_s: f64) -> Duration {
        Duration::from_secs_f64(self.capture_timeout_s + exposure_s.max(0.0))
    }
}

/// The synchronous camera capability. Implementations block; [`CameraHandle`] runs them on a
/// dedicated thread and puts a deadline on every call.
pub trait CameraBackend: Send {
    /// Model, port and driver summary.
    fn identify(&mut self) -> Result<CameraInfo, CameraError>;
    /// Puts the camera into the state captures need (raw output, ISO, aperture, capture target).
    fn configure(&mut self, cfg: &CameraConfig) -> Result<(), CameraError>;
    /// Takes one raw frame at `exposure_s` and returns its file, downloaded.
    fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError>;
    /// Checks the camera answers and is ready.
    fn health(&mut self) -> Result<CameraHealth, CameraError>;
    /// Called when the actor has been idle for `keepalive_s`: poll the camera so it stays awake.
    fn keep_alive(&mut self) -> Result<(), CameraError> {
        Ok(())
    }
}
