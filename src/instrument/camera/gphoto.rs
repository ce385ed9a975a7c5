//! Nikon DSLR over libgphoto2 (cargo feature `camera-gphoto2`): [`GphotoBackend`] implements
//! [`CameraBackend`] and runs on the camera actor's thread, which puts every call under a deadline.
//!
//! Field failures of long unattended runs, and what this backend does about them:
//! - camera asleep after idle: [`CameraBackend::keep_alive`] polls the event queue; an I/O
//!   failure drops the connection so the next call reopens it;
//! - "PTP Device Busy": mapped to [`CameraError::Busy`], which the actor retries with backoff;
//! - gvfs holding the USB device: "Could not claim the USB device" becomes
//!   [`CameraError::UsbClaimed`], whose message says how to stop the gvfs gphoto2 monitor;
//! - `capturetarget` silently reverting: re-read before every capture and set back;
//! - downloads not done promptly: each frame is downloaded and deleted from the camera right after
//!   the capture, and pending "new file" events from earlier failures are cleared first;
//! - calls that hang: the actor's deadline ([`super::CameraHandle`]).
//!
//! Nikon widgets used: `imagequality` = "NEF (Raw)", `iso`, `f-number`, `shutterspeed`,
//! `capturetarget`. The shutter speed is chosen among the camera's own choices (nearest on a log
//! scale) and the frame records that choice's time, as the exact 1/3-stop power of two behind
//! the rounded name when `apex_exposure_times` is on.

use super::{
    CameraBackend, CameraConfig, CameraError, CameraHealth, CameraInfo, RawFormat, RawFrame,
    classify_gphoto_error,
};
use gphoto2::camera::CameraEvent;
use gphoto2::error::ErrorKind;
use gphoto2::list::CameraDescriptor;
use gphoto2::widget::RadioWidget;
use gphoto2::{Camera, Context};
use std::time::{Duration, SystemTime};

/// Which camera to open.
#[derive(Debug, Clone, PartialEq)]
pub enum GphotoTarget {
    /// The first camera libgphoto2 detects.
    Autodetect,
    /// A given driver model on a given port, e.g. ("Nikon DSC D7000", "usb:001,004") or
    /// ("Directory Browse", "disk:/path/to/folder").
    Port { model: String, port: String },
}

/// The libgphoto2 result code behind a `gphoto2` crate error (the crate exposes only its kind).
pub fn code_of(e: &gphoto2::Error) -> i32 {
    use gphoto2::libgphoto2_sys as sys;
    match e.kind() {
        ErrorKind::BadParameters => sys::GP_ERROR_BAD_PARAMETERS,
        ErrorKind::CameraBusy => sys::GP_ERROR_CAMERA_BUSY,
        ErrorKind::CameraError => sys::GP_ERROR_CAMERA_ERROR,
        ErrorKind::CorruptedData => sys::GP_ERROR_CORRUPTED_DATA,
        ErrorKind::DirectoryExists => sys::GP_ERROR_DIRECTORY_EXISTS,
        ErrorKind::DirectoryNotFound => sys::GP_ERROR_DIRECTORY_NOT_FOUND,
        ErrorKind::FileExists => sys::GP_ERROR_FILE_EXISTS,
        ErrorKind::FileNotFound => sys::GP_ERROR_FILE_NOT_FOUND,
        ErrorKind::FixedLimitExceeded => sys::GP_ERROR_FIXED_LIMIT_EXCEEDED,
        ErrorKind::ModelNotFound => sys::GP_ERROR_MODEL_NOT_FOUND,
        ErrorKind::NotSupported => sys::GP_ERROR_NOT_SUPPORTED,
        ErrorKind::NoMemory => sys::GP_ERROR_NO_MEMORY,
        ErrorKind::NoSpace => sys::GP_ERROR_NO_SPACE,
        ErrorKind::Io => sys::GP_ERROR_IO,
        ErrorKind::IoRead => sys::GP_ERROR_IO_READ,
        ErrorKind::IoWrite => sys::GP_ERROR_IO_WRITE,
        ErrorKind::IoUpdate => sys::GP_ERROR_IO_UPDATE,
        ErrorKind::IoSerialSpeed => sys::GP_ERROR_IO_SERIAL_SPEED,
        ErrorKind::IoUsbClearHalt => sys::GP_ERROR_IO_USB_CLEAR_HALT,
        ErrorKind::IoUsbFind => sys::GP_ERROR_IO_USB_FIND,
        ErrorKind::IoLock => sys::GP_ERROR_IO_LOCK,
        ErrorKind::OsFailure => sys::GP_ERROR_OS_FAILURE,
        ErrorKind::PathNotAbsolute => sys::GP_ERROR_PATH_NOT_ABSOLUTE,
        ErrorKind::Timeout => sys::GP_ERROR_TIMEOUT,
        ErrorKind::UnknownPort => sys::GP_ERROR_UNKNOWN_PORT,
        ErrorKind::IoUsbClaim => sys::GP_ERROR_IO_USB_CLAIM,
        ErrorKind::Other => sys::GP_ERROR,
    }
}

/// Maps a `gphoto2` crate error of operation `op` onto [`CameraError`].
pub fn map_error(op: &str, e: &gphoto2::Error) -> CameraError {
    classify_gphoto_error(op, code_of(e), &e.to_string())
}

/// Parses a shutter speed choice as libgphoto2 names it ("1/250", "0.3", "10/13", "30",
/// "1/4000s"); `None` for "Bulb", "Time" and other non-times.
pub fn parse_shutter(choice: &str) -> Option<f64> {
    let s = choice.trim().trim_end_matches('s').trim();
    let t = match s.split_once('/') {
        Some((n, d)) => n.trim().parse::<f64>().ok()? / d.trim().parse::<f64>().ok()?,
        None => s.parse::<f64>().ok()?,
    };
    (t.is_finite() && t > 0.0).then_some(t)
}

/// Parses an aperture choice ("f/16", "f/5.6", "16").
pub fn parse_f_number(choice: &str) -> Option<f64> {
    let s = choice.trim();
    let s = s
        .strip_prefix("f/")
        .or_else(|| s.strip_prefix("F/"))
        .unwrap_or(s);
    s.trim()
        .parse::<f64>()
        .ok()
        .filter(|f| f.is_finite() && *f > 0.0)
}

/// The choice nearest to `want` on a log scale, with its value.
fn nearest_choice(
    choices: &[String],
    want: f64,
    parse: fn(&str) -> Option<f64>,
) -> Option<(String, f64)> {
    choices
        .iter()
        .filter_map(|c| parse(c).map(|v| (c.clone(), v)))
        .min_by(|a, b| (a.1 / want).ln().abs().total_cmp(&(b.1 / want).ln().abs()))
}

/// A Nikon DSLR (or any libgphoto2 camera) as a [`CameraBackend`].
pub struct GphotoBackend {
    context: Context,
    target: GphotoTarget,
    camera: Option<Camera>,
    cfg: CameraConfig,
    shots: u64,
}

impl GphotoBackend {
    /// Creates the backend; the camera is opened on first use (and reopened after I/O errors).
    pub fn new(target: GphotoTarget) -> Result<GphotoBackend, CameraError> {
        let context = Context::new().map_err(|e| map_error("open", &e))?;
        Ok(GphotoBackend {
            context,
            target,
            camera: None,
            cfg: CameraConfig::default(),
            shots: 0,
        })
    }

    fn camera(&mut self) -> Result<&Camera, CameraError> {
        if self.camera.is_none() {
            let cam = match &self.target {
                GphotoTarget::Autodetect => self.context.autodetect_camera().wait(),
                GphotoTarget::Port { model, port } => self
                    .context
                    .get_camera(&CameraDescriptor {
                        model: model.clone(),
                        port: port.clone(),
                    })
                    .wait(),
            }
            .map_err(|e| match map_error("open", &e) {
                CameraError::Driver { message, .. } => CameraError::NotFound {
                    op: "open".into(),
                    detail: message,
                },
                other => other,
            })?;
            self.camera = Some(cam);
        }
        Ok(self.camera.as_ref().expect("camera opened above"))
    }

    /// Maps an error and, when the link is gone or wedged, forgets the camera so the next call
    /// reopens it (a camera that fell asleep comes back this way).
    fn fail(&mut self, op: &str, e: &gphoto2::Error) -> CameraError {
        let err = map_error(op, e);
        if matches!(
            err,
            CameraError::Io { .. } | CameraError::NotFound { .. } | CameraError::Timeout { .. }
        ) {
            self.camera = None;
        }
        err
    }

    fn radio(&mut self, key: &str) -> Result<RadioWidget, CameraError> {
        let r = self.camera()?.config_key::<RadioWidget>(key).wait();
        r.map_err(|e| match self.fail(key, &e) {
            CameraError::Driver { message, .. }
            | CameraError::Unsupported {
                detail: message, ..
            } => CameraError::Setting {
                widget: key.into(),
                value: String::new(),
                reason: format!("the camera has no such setting ({message})"),
            },
            other => other,
        })
    }

    fn set_radio(&mut self, key: &str, choice: &str) -> Result<(), CameraError> {
        let w = self.radio(key)?;
        if w.choice() == choice {
            return Ok(());
        }
        let choices: Vec<String> = w.choices_iter().collect();
        if !choices.iter().any(|c| c == choice) {
            return Err(CameraError::Setting {
                widget: key.into(),
                value: choice.into(),
                reason: format!("not offered; the camera offers {choices:?}"),
            });
        }
        w.set_choice(choice).map_err(|e| self.fail(key, &e))?;
        let r = self.camera()?.set_config(&w).wait();
        r.map_err(|e| self.fail(key, &e))
    }

    /// Re-reads `capturetarget` and sets it back if it reverted (seen on Nikons after sleep).
    fn ensure_capture_target(&mut self) -> Result<(), CameraError> {
        let wanted = self.cfg.capture_target.clone();
        let found = self.radio("capturetarget")?.choice();
        if found == wanted {
            return Ok(());
        }
        tracing::warn!(found, wanted, "capturetarget reverted; setting it back");
        self.set_radio("capturetarget", &wanted)?;
        let now = self.radio("capturetarget")?.choice();
        if now != wanted {
            return Err(CameraError::CaptureTarget { wanted, found: now });
        }
        Ok(())
    }

    /// Clears pending events; files announced by earlier captures that were never downloaded
    /// are deleted so the camera's buffer does not fill up.
    fn drain_events(&mut self) -> Result<(), CameraError> {
        for _ in 0..64 {
            let ev = match self.camera()?.wait_event(Duration::ZERO).wait() {
                Ok(ev) => ev,
                // A driver without events has nothing pending.
                Err(e) if e.kind() == ErrorKind::NotSupported => return Ok(()),
                Err(e) => return Err(self.fail("poll events", &e)),
            };
            match ev {
                CameraEvent::Timeout => return Ok(()),
                CameraEvent::NewFile(path) => {
                    let (folder, name) = (path.folder().to_string(), path.name().to_string());
                    tracing::warn!(folder, name, "deleting a frame that was never downloaded");
                    let r = self.camera()?.fs().delete_file(&folder, &name).wait();
                    if let Err(e) = r {
                        tracing::warn!(error = %e, "could not delete a stale frame");
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// All files on the camera (or under a Directory Browse folder), as (folder, name).
    pub fn list_files(&mut self) -> Result<Vec<(String, String)>, CameraError> {
        let mut out = Vec::new();
        let mut folders = vec!["/".to_string()];
        while let Some(folder) = folders.pop() {
            let cam = self.camera()?;
            let files = cam.fs().list_files(&folder).wait();
            let subs = cam.fs().list_folders(&folder).wait();
            let files = files.map_err(|e| self.fail(&format!("list {folder}"), &e))?;
            let subs = subs.map_err(|e| self.fail(&format!("list {folder}"), &e))?;
            out.extend(files.map(|f| (folder.clone(), f)));
            let base = if folder == "/" {
                String::new()
            } else {
                folder.clone()
            };
            folders.extend(subs.map(|s| format!("{base}/{s}")));
        }
        out.sort();
        Ok(out)
    }

    /// Downloads one file into memory.
    pub fn download(&mut self, folder: &str, name: &str) -> Result<Vec<u8>, CameraError> {
        let file_op = format!("{folder}/{name}");
        let cam = self.camera()?;
        let file = cam.fs().download(folder, name).wait();
        let file = file.map_err(|e| self.fail(&file_op, &e))?;
        let data = file.get_data(&self.context).wait();
        let data = data.map_err(|e| self.fail(&file_op, &e))?;
        if data.is_empty() {
            return Err(CameraError::Download {
                file: file_op,
                detail: "the camera sent an empty file".into(),
            });
        }
        Ok(data.into_vec())
    }
}

impl CameraBackend for GphotoBackend {
    fn identify(&mut self) -> Result<CameraInfo, CameraError> {
        let cam = self.camera()?;
        let model = cam.abilities().model().to_string();
        let port = cam.port_info().map(|p| p.path()).unwrap_or_default();
        let summary = match cam.summary() {
            Ok(s) => s,
            // Some drivers (Directory Browse, some PTP models) have no summary: not a failure.
            Err(e) if e.kind() == ErrorKind::NotSupported => "(the driver gives no summary)".into(),
            Err(e) => return Err(self.fail("identify", &e)),
        };
        Ok(CameraInfo {
            model,
            port,
            summary,
        })
    }

    fn configure(&mut self, cfg: &CameraConfig) -> Result<(), CameraError> {
        cfg.validate()?;
        self.cfg = cfg.clone();
        // Raw output: the NEF choice ("NEF (Raw)" on the D7000), never NEF+JPEG.
        let q = self.radio("imagequality")?;
        let choices: Vec<String> = q.choices_iter().collect();
        let nef = choices
            .iter()
            .find(|c| c.as_str() == "NEF (Raw)")
            .or_else(|| {
                choices
                    .iter()
                    .find(|c| c.starts_with("NEF") && !c.contains('+'))
            })
            .cloned()
            .ok_or_else(|| CameraError::Setting {
                widget: "imagequality".into(),
                value: "NEF (Raw)".into(),
                reason: format!("no raw-only choice among {choices:?}"),
            })?;
        self.set_radio("imagequality", &nef)?;
        self.set_radio("iso", &cfg.iso.to_string())?;
        let f = self.radio("f-number")?;
        let choices: Vec<String> = f.choices_iter().collect();
        let (choice, value) =
            nearest_choice(&choices, cfg.aperture, parse_f_number).ok_or_else(|| {
                CameraError::Setting {
                    widget: "f-number".into(),
                    value: cfg.aperture.to_string(),
                    reason: format!("no f-number among {choices:?}"),
                }
            })?;
        if (value / cfg.aperture).ln().abs() > 0.12 {
            return Err(CameraError::Setting {
                widget: "f-number".into(),
                value: cfg.aperture.to_string(),
                reason: format!(
                    "nearest available is {choice}; is the lens mounted and set to its minimum aperture?"
                ),
            });
        }
        self.set_radio("f-number", &choice)?;
        self.set_radio("capturetarget", &cfg.capture_target)?;
        Ok(())
    }

    fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError> {
        self.drain_events()?;
        self.ensure_capture_target()?;
        let w = self.radio("shutterspeed")?;
        let choices: Vec<String> = w.choices_iter().collect();
        let (choice, actual) =
            nearest_choice(&choices, exposure_s, parse_shutter).ok_or_else(|| {
                CameraError::Setting {
                    widget: "shutterspeed".into(),
                    value: exposure_s.to_string(),
                    reason: format!(
                        "no timed shutter speed among {choices:?}; is the mode dial on M?"
                    ),
                }
            })?;
        // More than 1/6 stop away means the camera cannot give this exposure.
        if (actual / exposure_s).log2().abs() > 1.0 / 6.0 + 1e-9 {
            return Err(CameraError::Exposure {
                exposure_s,
                reason: format!("nearest shutter speed the camera offers is {choice}"),
            });
        }
        self.set_radio("shutterspeed", &choice)?;
        let path = self.camera()?.capture_image().wait();
        let path = path.map_err(|e| self.fail("capture", &e))?;
        let captured_at = SystemTime::now();
        let (folder, name) = (path.folder().to_string(), path.name().to_string());
        let bytes = self.download(&folder, &name)?;
        // Free the camera's buffer at once; a leftover is cleared by the next drain anyway.
        let del = self.camera()?.fs().delete_file(&folder, &name).wait();
        if let Err(e) = del {
            tracing::debug!(error = %e, name, "could not delete the frame from the camera");
        }
        self.shots += 1;
        let format = RawFormat::from_file_name(&name).ok_or_else(|| CameraError::Download {
            file: name.clone(),
            detail: "not a NEF or DNG file: is imagequality still NEF (Raw)?".into(),
        })?;
        Ok(RawFrame {
            bytes,
            exposure_s: actual,
            format,
            captured_at,
            file_name: name,
        })
    }

    fn health(&mut self) -> Result<CameraHealth, CameraError> {
        let target = self.radio("capturetarget").map(|w| w.choice());
        let battery = self
            .camera()?
            .config_key::<gphoto2::widget::TextWidget>("batterylevel")
            .wait()
            .map(|w| w.value())
            .unwrap_or_else(|_| "unknown".into());
        let at = SystemTime::now();
        Ok(match target {
            Ok(t) if t == self.cfg.capture_target => CameraHealth {
                ok: true,
                detail: format!(
                    "battery {battery}, capture target {t}, {} frames",
                    self.shots
                ),
                at,
            },
            Ok(t) => CameraHealth {
                ok: false,
                detail: format!("capture target is {t:?}, not {:?}", self.cfg.capture_target),
                at,
            },
            Err(e) => CameraHealth {
                ok: false,
                detail: e.to_string(),
                at,
            },
        })
    }

    fn keep_alive(&mut self) -> Result<(), CameraError> {
        if self.camera.is_none() {
            // Nothing to keep awake; do not open a camera nobody asked for.
            return Ok(());
        }
        match self.camera()?.wait_event(Duration::from_millis(10)).wait() {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == ErrorKind::NotSupported => Ok(()),
            Err(e) => Err(self.fail("keep-alive", &e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::instrument::camera::GpErrorCode;
    use gphoto2::libgphoto2_sys as sys;

    #[test]
    fn our_result_codes_are_libgphoto2s() {
        for (ours, theirs) in [
            (GpErrorCode::GENERIC, sys::GP_ERROR),
            (GpErrorCode::BAD_PARAMETERS, sys::GP_ERROR_BAD_PARAMETERS),
            (GpErrorCode::NOT_SUPPORTED, sys::GP_ERROR_NOT_SUPPORTED),
            (GpErrorCode::IO, sys::GP_ERROR_IO),
            (GpErrorCode::TIMEOUT, sys::GP_ERROR_TIMEOUT),
            (GpErrorCode::IO_READ, sys::GP_ERROR_IO_READ),
            (GpErrorCode::IO_USB_FIND, sys::GP_ERROR_IO_USB_FIND),
            (GpErrorCode::IO_USB_CLAIM, sys::GP_ERROR_IO_USB_CLAIM),
            (GpErrorCode::MODEL_NOT_FOUND, sys::GP_ERROR_MODEL_NOT_FOUND),
            (GpErrorCode::FILE_NOT_FOUND, sys::GP_ERROR_FILE_NOT_FOUND),
            (GpErrorCode::CAMERA_BUSY, sys::GP_ERROR_CAMERA_BUSY),
            (GpErrorCode::CAMERA_ERROR, sys::GP_ERROR_CAMERA_ERROR),
            (GpErrorCode::UNKNOWN_PORT, sys::GP_ERROR_UNKNOWN_PORT),
        ] {
            assert_eq!(ours, theirs);
        }
    }

    #[test]
    fn crate_errors_map_through_their_codes() {
        let busy = gphoto2::Error::new(sys::GP_ERROR_CAMERA_BUSY, None);
        assert!(map_error("capture", &busy).is_busy());
        let claim = gphoto2::Error::new(sys::GP_ERROR_IO_USB_CLAIM, None);
        assert_eq!(
            map_error("open", &claim),
            CameraError::UsbClaimed { op: "open".into() }
        );
        // libgphoto2's own text for the code is part of the message.
        let io = gphoto2::Error::new(sys::GP_ERROR_IO_READ, None);
        assert!(matches!(map_error("capture", &io), CameraError::Io { .. }));
        let ptp = gphoto2::Error::new(sys::GP_ERROR, Some("PTP Device Busy".into()));
        assert!(map_error("capture", &ptp).is_busy());
    }

    #[test]
    fn nikon_choices_parse() {
        assert_eq!(parse_shutter("1/250"), Some(0.004));
        assert_eq!(parse_shutter("0.3"), Some(0.3));
        assert_eq!(parse_shutter("30"), Some(30.0));
        assert_eq!(parse_shutter("1/4000s"), Some(0.00025));
        assert!((parse_shutter("10/13").unwrap() - 0.769_230_769).abs() < 1e-8);
        assert_eq!(parse_shutter("Bulb"), None);
        assert_eq!(parse_f_number("f/5.6"), Some(5.6));
        assert_eq!(parse_f_number("16"), Some(16.0));
        let choices: Vec<String> = ["1/125", "1/100", "1/80", "Bulb"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        assert_eq!(
            nearest_choice(&choices, 0.0095, parse_shutter).unwrap().0,
            "1/100"
        );
    }

    // The Directory Browse test below: a simulated camera at specular (θl = −θv) on a lobe with
    // a diffuse floor writes the frames that libgphoto2 then lists and downloads.
    use crate::instrument::camera::hdr::{self, HdrOptions, Roi};
    use crate::instrument::camera::sim::{SimCamera, SimCameraConfig};
    use crate::instrument::camera::{CameraBackend, CameraConfig, CameraHandle, RawFrame};
    use std::sync::Arc;
    use std::time::Duration;

    const THETA_V: f64 = 24.6;

    fn sim_at_specular(seed: u64) -> SimCamera {
        let cfg = SimCameraConfig {
            seed,
            ..Default::default()
        };
        let lobe = |theta_deg: f64| {
            1.0e-4 + (1.0 - 1.0e-4) * (-((theta_deg + THETA_V) / 6.0).powi(2)).exp()
        };
        SimCamera::new(cfg, Arc::new(|| -THETA_V), Arc::new(lobe))
    }

    fn options() -> HdrOptions {
        let sim = SimCameraConfig::default();
        let mut o = CameraConfig::default().hdr_options();
        o.noise.gain_e_per_dn = sim.gain_e_per_dn;
        o.noise.read_noise_dn = sim.read_noise_dn;
        o
    }

    async fn bounded<T>(f: impl std::future::Future<Output = T>) -> T {
        tokio::time::timeout(Duration::from_secs(60), f)
            .await
            .expect("camera call hung")
    }

    /// libgphoto2's "Directory Browse" driver (port `disk:PATH`) stands in for a camera's storage:
    /// the backend lists and downloads through the real library, and camera settings it lacks turn
    /// into clear errors instead of hangs.
    #[tokio::test]
    async fn directory_browse_lists_and_downloads_frames_through_the_real_library() {
        let mut cam = sim_at_specular(21);
        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join("DCIM").join("100NIKON");
        std::fs::create_dir_all(&folder).unwrap();
        let frames: Vec<RawFrame> = [1.0 / 2000.0, 1.0 / 250.0]
            .iter()
            .map(|&t| cam.capture(t).unwrap())
            .collect();
        for (k, f) in frames.iter().enumerate() {
            std::fs::write(folder.join(format!("DSC_000{}.DNG", k + 1)), &f.bytes).unwrap();
        }
        let target = GphotoTarget::Port {
            model: "Directory Browse".into(),
            port: format!("disk:{}", dir.path().display()),
        };
        // libgphoto2 calls block: run them off the async runtime, under a deadline.
        let listed = tokio::time::timeout(
            Duration::from_secs(60),
            tokio::task::spawn_blocking(move || {
                let mut b = GphotoBackend::new(target.clone()).unwrap();
                let info = b.identify().unwrap();
                let files = b.list_files().unwrap();
                let mut got = Vec::new();
                for (folder, name) in &files {
                    if name.starts_with("DSC_") {
                        got.push((name.clone(), b.download(folder, name).unwrap()));
                    }
                }
                let missing = b.download("/DCIM/100NIKON", "DSC_9999.DNG").unwrap_err();
                (info, files, got, missing, target)
            }),
        )
        .await
        .expect("libgphoto2 hung")
        .unwrap();
        let (info, files, got, missing, target) = listed;
        assert_eq!(info.model, "Directory Browse");
        assert!(
            files
                .iter()
                .any(|(f, n)| f.ends_with("DCIM/100NIKON") && n == "DSC_0001.DNG"),
            "{files:?}"
        );
        assert_eq!(got.len(), 2, "{files:?}");
        for (name, bytes) in &got {
            let k: usize = name[4..8].parse().unwrap();
            assert!(
                bytes == &frames[k - 1].bytes,
                "{name} downloaded differs from the file"
            );
        }
        assert!(
            matches!(
                missing,
                CameraError::Download { .. } | CameraError::Driver { .. }
            ),
            "{missing:?}"
        );
        // The downloaded frames go through the HDR pipeline like captures.
        let downloaded: Vec<RawFrame> = got
            .iter()
            .zip(&frames)
            .map(|((name, bytes), f)| RawFrame {
                bytes: bytes.clone(),
                file_name: name.clone(),
                ..f.clone()
            })
            .collect();
        let (est, _, _) = hdr::measure_with(
            &downloaded,
            Some(Roi {
                x: 112,
                y: 80,
                w: 32,
                h: 32,
            }),
            &options(),
        )
        .unwrap();
        assert!(est.phi > 0.0 && est.saturated_pixels == 0);

        // Through the actor: a "camera" without Nikon widgets gives a setting error naming the widget.
        let handle = CameraHandle::spawn(Box::new(GphotoBackend::new(target).unwrap()));
        let err = bounded(handle.configure(&CameraConfig::default()))
            .await
            .unwrap_err();
        assert!(
            matches!(err, CameraError::Setting { ref widget, .. } if widget == "imagequality"),
            "{err:?}"
        );
        let err = bounded(handle.capture(0.01)).await.unwrap_err();
        assert!(
            err.to_string().contains("capturetarget") || err.to_string().contains("shutterspeed"),
            "{err}"
        );
    }
}
