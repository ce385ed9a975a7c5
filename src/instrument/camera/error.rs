//! [`CameraError`], and the mapping from libgphoto2 result codes and messages onto it.
//!
//! The mapping is a pure function of (operation, code, message) so it is tested without a camera
//! and without libgphoto2; the gphoto2 backend only converts the crate's error into a code first.

use thiserror::Error;

/// Everything a camera call can fail with. Each variant says which operation failed and, where
/// the user can do something about it, what to do.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CameraError {
    #[error("camera {op}: no answer within {after_s:.1} s (the camera or USB link hung)")]
    Timeout { op: String, after_s: f64 },
    #[error("camera {op}: camera busy (PTP Device Busy) after {attempts} attempts")]
    Busy { op: String, attempts: u32 },
    #[error(
        "camera {op}: could not claim the USB device: another program holds it, usually the \
         desktop's gvfs gphoto2 volume monitor. Fix: `pkill -f gvfs-gphoto2-volume-monitor` (or \
         `systemctl --user mask gvfs-gphoto2-volume-monitor`), then unplug and replug the camera"
    )]
    UsbClaimed { op: String },
    #[error("camera {op}: no camera found ({detail}); is it connected, switched on and awake?")]
    NotFound { op: String, detail: String },
    #[error("camera {op}: USB I/O failed ({detail}); the camera may be asleep or unplugged")]
    Io { op: String, detail: String },
    #[error("camera {op}: not supported by this camera or driver ({detail})")]
    Unsupported { op: String, detail: String },
    #[error("camera setting `{widget}` = {value:?}: {reason}")]
    Setting {
        widget: String,
        value: String,
        reason: String,
    },
    #[error("camera capture target reverted to {found:?} and could not be set back to {wanted:?}")]
    CaptureTarget { wanted: String, found: String },
    #[error("camera download of {file}: {detail}")]
    Download { file: String, detail: String },
    #[error("camera {op}: libgphoto2 error {code}: {message}")]
    Driver {
        op: String,
        code: i32,
        message: String,
    },
    #[error("camera configuration `{field}`: {reason}")]
    Config { field: String, reason: String },
    #[error("camera exposure {exposure_s} s: {reason}")]
    Exposure { exposure_s: f64, reason: String },
    #[error("simulated camera: {0}")]
    Sim(String),
    #[error("camera actor stopped (its thread panicked or the backend was dropped)")]
    ActorGone,
}

impl CameraError {
    /// Worth retrying the same call after a short wait.
    pub fn is_busy(&self) -> bool {
        matches!(self, CameraError::Busy { .. })
    }

    /// Whether a job that failed with this may succeed when simply run again later: a hung or
    /// busy camera, a USB transfer that failed. Settings, refusals and a missing camera need a
    /// change first.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            CameraError::Timeout { .. } | CameraError::Busy { .. } | CameraError::Io { .. }
        )
    }
}

/// libgphoto2 result codes (`gphoto2-result.h`, `gphoto2-port-result.h`); stable ABI values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GpErrorCode;

impl GpErrorCode {
    pub const GENERIC: i32 = -1;
    pub const BAD_PARAMETERS: i32 = -2;
    pub const NOT_SUPPORTED: i32 = -6;
    pub const IO: i32 = -7;
    pub const TIMEOUT: i32 = -10;
    pub const IO_INIT: i32 = -31;
    pub const IO_READ: i32 = -34;
    pub const IO_WRITE: i32 = -35;
    pub const IO_USB_CLEAR_HALT: i32 = -51;
    pub const IO_USB_FIND: i32 = -52;
    pub const IO_USB_CLAIM: i32 = -53;
    pub const IO_LOCK: i32 = -60;
    pub const CORRUPTED_DATA: i32 = -102;
    pub const MODEL_NOT_FOUND: i32 = -105;
    pub const DIRECTORY_NOT_FOUND: i32 = -107;
    pub const FILE_NOT_FOUND: i32 = -108;
    pub const CAMERA_BUSY: i32 = -110;
    pub const CANCEL: i32 = -112;
    pub const CAMERA_ERROR: i32 = -113;
    pub const UNKNOWN_PORT: i32 = -5;
}

/// Maps a libgphoto2 failure of operation `op` (result `code`, message text) to a [`CameraError`].
///
/// The message is consulted as well as the code because libgphoto2 drivers report some field
/// failures only in text: the PTP driver says "PTP Device Busy" under a generic error, and gvfs
/// holding the device surfaces as "Could not claim the USB device" under I/O errors.
pub fn classify_gphoto_error(op: &str, code: i32, message: &str) -> CameraError {
    let lower = message.to_ascii_lowercase();
    let op_s = op.to_string();
    if code == GpErrorCode::IO_USB_CLAIM
        || lower.contains("could not claim")
        || lower.contains("claim the usb")
    {
        return CameraError::UsbClaimed { op: op_s };
    }
    if code == GpErrorCode::CAMERA_BUSY
        || lower.contains("device busy")
        || lower.contains("camera is busy")
    {
        return CameraError::Busy {
            op: op_s,
            attempts: 1,
        };
    }
    match code {
        // A USB read/write timeout inside libgphoto2: the link or a sleeping camera, not our
        // deadline (that is `Timeout`); reported as I/O so the backend reconnects.
        GpErrorCode::TIMEOUT => CameraError::Io {
            op: op_s,
            detail: format!("libgphoto2 timed out: {message}"),
        },
        GpErrorCode::MODEL_NOT_FOUND | GpErrorCode::IO_USB_FIND | GpErrorCode::UNKNOWN_PORT => {
            CameraError::NotFound {
                op: op_s,
                detail: message.to_string(),
            }
        }
        GpErrorCode::IO
        | GpErrorCode::IO_INIT
        | GpErrorCode::IO_READ
        | GpErrorCode::IO_WRITE
        | GpErrorCode::IO_USB_CLEAR_HALT
        | GpErrorCode::IO_LOCK => CameraError::Io {
            op: op_s,
            detail: message.to_string(),
        },
        GpErrorCode::NOT_SUPPORTED => CameraError::Unsupported {
            op: op_s,
            detail: message.to_string(),
        },
        GpErrorCode::FILE_NOT_FOUND
        | GpErrorCode::DIRECTORY_NOT_FOUND
        | GpErrorCode::CORRUPTED_DATA => CameraError::Download {
            file: op_s,
            detail: message.to_string(),
        },
        _ => CameraError::Driver {
            op: op_s,
            code,
            message: message.to_string(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn busy_is_recognised_by_code_and_by_ptp_text() {
        assert!(
            classify_gphoto_error("capture", GpErrorCode::CAMERA_BUSY, "Camera is busy").is_busy()
        );
        // The PTP driver reports PTP_RC_DeviceBusy as text under a generic error.
        let e = classify_gphoto_error("capture", GpErrorCode::GENERIC, "PTP Device Busy");
        assert_eq!(
            e,
            CameraError::Busy {
                op: "capture".into(),
                attempts: 1
            }
        );
    }

    #[test]
    fn usb_claim_says_how_to_free_the_device_from_gvfs() {
        for (code, msg) in [
            (GpErrorCode::IO_USB_CLAIM, "Could not claim the USB device"),
            (GpErrorCode::IO, "Could not claim the USB device"),
        ] {
            let e = classify_gphoto_error("open", code, msg);
            assert_eq!(e, CameraError::UsbClaimed { op: "open".into() });
            let text = e.to_string();
            assert!(text.contains("gvfs-gphoto2-volume-monitor"), "{text}");
        }
    }

    #[test]
    fn codes_map_to_their_variants() {
        let io = classify_gphoto_error("capture", GpErrorCode::IO_READ, "I/O problem");
        assert!(matches!(io, CameraError::Io { ref op, .. } if op == "capture"));
        let nf = classify_gphoto_error("open", GpErrorCode::MODEL_NOT_FOUND, "Unknown model");
        assert!(matches!(nf, CameraError::NotFound { .. }));
        let nf = classify_gphoto_error(
            "open",
            GpErrorCode::IO_USB_FIND,
            "Could not find the requested device",
        );
        assert!(matches!(nf, CameraError::NotFound { .. }));
        let to = classify_gphoto_error(
            "capture",
            GpErrorCode::TIMEOUT,
            "Timeout reading from or writing to the port",
        );
        assert!(
            matches!(to, CameraError::Io { ref detail, .. } if detail.contains("timed out")),
            "{to:?}"
        );
        let ns = classify_gphoto_error(
            "trigger",
            GpErrorCode::NOT_SUPPORTED,
            "Unsupported operation",
        );
        assert!(matches!(ns, CameraError::Unsupported { .. }));
        let dl = classify_gphoto_error(
            "DSC_0001.NEF",
            GpErrorCode::FILE_NOT_FOUND,
            "File not found",
        );
        assert!(matches!(dl, CameraError::Download { ref file, .. } if file == "DSC_0001.NEF"));
        let other = classify_gphoto_error("configure", -113, "Unspecified camera error");
        assert_eq!(
            other,
            CameraError::Driver {
                op: "configure".into(),
                code: -113,
                message: "Unspecified camera error".into()
            }
        );
    }
}
