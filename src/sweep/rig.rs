//! The real device actors behind the executor's capability traits, and how the service opens
//! them: the TDC001 [`MotorHandle`] as a [`Stage`], the [`CameraHandle`] with bracketing and
//! HDR as a [`Detector`]. With `motor.port = "sim"` the APT emulator runs on a pseudo-terminal
//! and the driver talks to it over the real protocol; with `camera.backend = "sim"` the
//! simulated camera sees the emulator's angle and a synthetic Gaussian surface's Φ (Eq. 4.6,
//! `physics::truth::beckmann_flux`).

use super::devices::{
    Acquirer, Acquisition, BoxFut, Detector, DeviceError, FrameFile, Instruments, Stage,
    StageReading,
};
use super::faults::SimControls;
use super::plan::BracketOverrides;
use crate::instrument::camera::bracket::BracketPolicy;
use crate::instrument::camera::hdr::{self, FluxEstimate, HdrOptions, Roi};
use crate::instrument::camera::sim::{SimCamera, SimCameraConfig};
use crate::instrument::camera::{CameraConfig, CameraHandle, RawFrame};
use crate::instrument::motor::emulator::{Emulator, EmulatorConfig, EmulatorHandle};
use crate::instrument::motor::{MotorConfig, MotorError, MotorHandle, MotorStatus};
use crate::physics::{material, truth};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use thiserror::Error;

/// Which camera backend to open.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum CameraBackendKind {
    Sim,
    Gphoto2,
}

/// The synthetic surface seen by the simulated camera (the `[sim]` table).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimSurface {
    pub sigma_um: f64,
    pub correlation_um: f64,
    pub material: String,
    pub time_scale: f64,
}

/// Everything [`open`] needs, taken from the service configuration by its caller (this module
/// does not know the configuration file).
#[derive(Clone, Debug)]
pub struct RigSettings {
    /// A serial device path, or `sim` for the PTY emulator.
    pub motor_port: String,
    /// The driver settings, parsed and validated once.
    pub motor: MotorConfig,
    pub camera_backend: CameraBackendKind,
    /// The camera module's own table (its `CameraConfig` keys, `[camera.sim]`, gphoto2 target).
    pub camera: toml::Table,
    /// Per-frame overhead beyond the exposure, s, for duration estimates.
    pub camera_overhead_s: f64,
    pub sim: SimSurface,
    /// The fixed camera angle of the set-up (the simulated camera's specular), degrees.
    pub theta_v_deg: f64,
    pub wavelength_um: f64,
}

impl RigSettings {
    pub fn motor_is_sim(&self) -> bool {
        self.motor_port == "sim"
    }
}

#[derive(Debug, Error)]
pub enum RigError {
    #[error("[motor] settings: {0}")]
    MotorConfig(String),
    #[error("[camera] settings: {0}")]
    CameraConfig(String),
    #[error("cannot start the motor emulator: {0}")]
    Emulator(std::io::Error),
    #[error("cannot connect to the motor on {port}: {source}")]
    Motor { port: String, source: MotorError },
    #[error("[sim] settings: {0}")]
    Sim(String),
    #[error("camera: {0}")]
    Camera(String),
}

fn reading(s: MotorStatus) -> StageReading {
    StageReading {
        position_deg: s.position_deg,
        homed: s.homed,
        moving: s.moving,
        at: s.at,
    }
}

/// The rotation stage through its device actor.
pub struct MotorStage {
    motor: MotorHandle,
    /// Keeps the PTY emulator alive in simulation.
    _emulator: Option<Arc<EmulatorHandle>>,
}

impl Stage for MotorStage {
    fn move_to(&self, deg: f64) -> BoxFut<'_, Result<StageReading, DeviceError>> {
        Box::pin(async move {
            self.motor
                .move_to(deg)
                .await
                .map(reading)
                .map_err(DeviceError::from)
        })
    }
    fn home(&self) -> BoxFut<'_, Result<StageReading, DeviceError>> {
        Box::pin(async move {
            self.motor
                .home()
                .await
                .map(reading)
                .map_err(DeviceError::from)
        })
    }
    fn stop(&self) -> BoxFut<'_, Result<StageReading, DeviceError>> {
        Box::pin(async move {
            self.motor
                .stop()
                .await
                .map(reading)
                .map_err(DeviceError::from)
        })
    }
    fn status(&self) -> BoxFut<'_, Result<StageReading, DeviceError>> {
        Box::pin(async move {
            self.motor
                .status()
                .await
                .map(reading)
                .map_err(DeviceError::from)
        })
    }
}

/// The camera with the configured bracketing and HDR options.
pub struct CameraDetector {
    camera: CameraHandle,
    cfg: CameraConfig,
    overhead_s: f64,
}

impl CameraDetector {
    /// The configured policy with the plan's overrides.
    fn policy(&self, bracket: Option<&BracketOverrides>) -> Result<BracketPolicy, DeviceError> {
        match bracket {
            None => Ok(self.cfg.bracket.clone()),
            Some(o) => o.apply(&self.cfg.bracket).map_err(DeviceError::Bracket),
        }
    }
}

struct CameraAcquirer {
    camera: CameraHandle,
    policy: BracketPolicy,
    opts: HdrOptions,
    roi: Option<Roi>,
    prev: Option<(FluxEstimate, Vec<f64>)>,
}

/// Brackets taken per point when a raw file does not decode.
const RAW_ATTEMPTS: u32 = 2;

/// Extra exposures taken at one angle when its bracket was planned from the previous angle and
/// Φ changed by more than the policy's headroom (a sweep that starts at grazing incidence and
/// climbs towards specular; a sample turned between azimuths): each is one frame more, shorter
/// than the shortest for sites saturated in every exposure, longer than the longest for a ROI
/// below the noise floor ([`BracketPolicy::retake_shorter`], [`BracketPolicy::retake_longer`]).
/// With the default step ratio of 8, four retakes span a factor of 4096 in Φ.
const RANGE_RETAKES: usize = 4;

type Measured = (FluxEstimate, hdr::IntensityMap, Roi);

impl CameraAcquirer {
    /// Captures `exposures` in order.
    async fn capture(&self, exposures: &[f64]) -> Result<Vec<RawFrame>, DeviceError> {
        let mut frames: Vec<RawFrame> = Vec::with_capacity(exposures.len());
        for &t in exposures {
            frames.push(self.camera.capture(t).await.map_err(DeviceError::from)?);
        }
        Ok(frames)
    }

    /// Runs the HDR on `frames` (raw decoding and HDR are CPU work: a blocking thread).
    async fn hdr(&self, frames: &[RawFrame]) -> Result<Measured, DeviceError> {
        let (roi, opts) = (self.roi, self.opts);
        let for_hdr = frames.to_vec();
        let measured = tokio::task::spawn_blocking(move || hdr::measure_with(&for_hdr, roi, &opts))
            .await
            .map_err(|e| DeviceError::Panicked {
                what: "HDR worker",
                detail: e.to_string(),
            })??;
        Ok(measured)
    }

    /// The bracket `exposures` with its HDR outcome, taken once more if a raw file does not
    /// decode (most likely cut short in transfer; nothing is stored yet). A capture failure is
    /// the outer error; the frames come back with any HDR failure, so that an angle whose
    /// every site clipped keeps them and needs only a shorter frame more.
    async fn bracket(
        &self,
        exposures: &[f64],
    ) -> Result<(Vec<RawFrame>, Result<Measured, DeviceError>), DeviceError> {
        let mut attempt = 1;
        loop {
            let frames = self.capture(exposures).await?;
            match self.hdr(&frames).await {
                Err(DeviceError::Hdr(hdr::HdrError::Raw(e))) if attempt < RAW_ATTEMPTS => {
                    tracing::warn!(error = %e, attempt, "a raw frame does not decode; taking the bracket again");
                    attempt += 1;
                }
                measured => return Ok((frames, measured)),
            }
        }
    }

    /// The extra exposure this angle needs, if any: shorter while sites are saturated in
    /// every exposure, else longer while the ROI is below the noise floor.
    fn retake(&self, measured: &Result<Measured, DeviceError>, exposures: &[f64]) -> Option<f64> {
        match measured {
            Err(DeviceError::Hdr(hdr::HdrError::NoValidPixels { saturated, .. })) => {
                self.policy.retake_shorter(*saturated, exposures)
            }
            Ok((est, _, _)) => self
                .policy
                .retake_shorter(est.saturated_pixels, exposures)
                .or_else(|| self.policy.retake_longer(est, exposures)),
            Err(_) => None,
        }
    }
}

impl Acquirer for CameraAcquirer {
    fn acquire(&mut self) -> BoxFut<'_, Result<Acquisition, DeviceError>> {
        Box::pin(async move {
            let mut exposures = match &self.prev {
                Some((est, ex)) => self.policy.next(est, ex, est.saturated_fraction()),
                None => self.policy.first(),
            };
            let (mut frames, mut measured) = self.bracket(&exposures).await?;
            for _ in 0..RANGE_RETAKES {
                let Some(t) = self.retake(&measured, &exposures) else {
                    break;
                };
                tracing::info!(
                    exposure_s = t,
                    taken = ?exposures,
                    "the bracket planned from the previous angle does not cover this one; one more exposure"
                );
                let extra = self.capture(&[t]).await?;
                frames.extend(extra);
                exposures.push(t);
                measured = self.hdr(&frames).await;
            }
            let (est, map, roi) = measured?;
            let captured_at = frames
                .last()
                .map(|f| f.captured_at)
                .unwrap_or_else(std::time::SystemTime::now);
            self.roi = Some(roi);
            self.prev = Some((est, exposures.clone()));
            let mut npy = Vec::new();
            let map = match map.write_npy(&mut npy) {
                Ok(()) => Some(FrameFile {
                    file_name: "intensity.npy".into(),
                    bytes: npy,
                }),
                Err(e) => {
                    tracing::warn!(error = %e, "could not encode the intensity map; the point is kept without it");
                    None
                }
            };
            Ok(Acquisition {
                exposures_s: exposures,
                flux: est.phi,
                sigma: est.sigma,
                valid_pixels: est.valid_pixels as i64,
                roi,
                frames: frames
                    .into_iter()
                    .map(|f| FrameFile {
                        file_name: f.file_name,
                        bytes: f.bytes,
                    })
                    .collect(),
                map,
                captured_at,
            })
        })
    }
}

impl Detector for CameraDetector {
    fn start(
        &self,
        bracket: Option<&BracketOverrides>,
        roi: Option<Roi>,
    ) -> Result<Box<dyn Acquirer>, DeviceError> {
        let policy = self.policy(bracket)?;
        Ok(Box::new(CameraAcquirer {
            camera: self.camera.clone(),
            policy,
            opts: self.cfg.hdr_options(),
            roi,
            prev: None,
        }))
    }

    fn capture_time_s(&self, bracket: Option<&BracketOverrides>) -> Result<f64, DeviceError> {
        let first = self.policy(bracket)?.first();
        Ok(first.iter().sum::<f64>() + first.len() as f64 * self.overhead_s)
    }

    fn describe(&self) -> BoxFut<'_, Result<serde_json::Value, DeviceError>> {
        Box::pin(async move {
            let info = self.camera.identify().await.map_err(DeviceError::from)?;
            let health = self.camera.health().await.map_err(DeviceError::from)?;
            Ok(serde_json::json!({ "info": info, "health": health }))
        })
    }
}

/// Φ of the simulated surface, normalised to 1 at specular so the simulated camera's
/// `peak_dn_per_s` sets the brightness. Angles in degrees at this interface.
fn sim_reflectance(cfg: &RigSettings) -> Result<Arc<dyn Fn(f64) -> f64 + Send + Sync>, RigError> {
    let sim = cfg.sim.clone();
    let wavelength = cfg.wavelength_um;
    let mat = material::lookup(&sim.material)
        .ok_or_else(|| RigError::Sim(format!("unknown material {:?}", sim.material)))?;
    let index = mat
        .index_at(wavelength)
        .map_err(|e| RigError::Sim(e.to_string()))?;
    let theta_v = cfg.theta_v_deg.to_radians();
    // Eq. 4.6 via the Beckmann-Kirchhoff series; the coherent window is left out (window 0).
    let phi = move |theta_l_deg: f64| {
        truth::beckmann_flux(
            sim.sigma_um,
            sim.correlation_um,
            theta_v,
            theta_l_deg.to_radians(),
            wavelength,
            index,
            0.0,
        )
    };
    let peak = phi(-cfg.theta_v_deg);
    if !(peak.is_finite() && peak > 0.0) {
        return Err(RigError::Sim(format!(
            "the simulated surface gives Φ = {peak} at specular"
        )));
    }
    Ok(Arc::new(move |t: f64| {
        // The light cannot be behind the sample: nothing reaches the camera beyond grazing.
        if t.abs() >= 89.9 {
            0.0
        } else {
            (phi(t) / peak).max(0.0)
        }
    }))
}

/// Opens the configured motor and camera (emulated / simulated ones for `sim`).
pub async fn open(cfg: &RigSettings) -> Result<Instruments, RigError> {
    let motor_cfg = cfg.motor.clone();
    motor_cfg
        .validate()
        .map_err(|e| RigError::MotorConfig(e.to_string()))?;
    let mut camera_table = cfg.camera.clone();
    let sim_table = camera_table.remove("sim");
    let text = |v: Option<toml::Value>| {
        v.and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default()
    };
    let gphoto_model = text(camera_table.remove("gphoto2_model"));
    let gphoto_port = text(camera_table.remove("gphoto2_port"));
    let cam_cfg: CameraConfig = toml::Value::Table(camera_table)
        .try_into()
        .map_err(|e: toml::de::Error| RigError::CameraConfig(e.to_string()))?;
    cam_cfg
        .validate()
        .map_err(|e| RigError::CameraConfig(e.to_string()))?;

    let (port, emulator) = if cfg.motor_is_sim() {
        let emu = Emulator::spawn(EmulatorConfig {
            counts_per_degree: motor_cfg.counts_per_degree,
            time_scale: cfg.sim.time_scale,
            ..EmulatorConfig::default()
        })
        .map_err(RigError::Emulator)?;
        let path = emu.pty_path().to_string_lossy().into_owned();
        tracing::info!(pty = %path, "motor: APT emulator on a pseudo-terminal");
        (path, Some(Arc::new(emu)))
    } else {
        (cfg.motor_port.clone(), None)
    };
    let motor = MotorHandle::connect(&port, motor_cfg)
        .await
        .map_err(|source| RigError::Motor {
            port: port.clone(),
            source,
        })?;

    let mut camera_faults = None;
    let camera = match cfg.camera_backend {
        CameraBackendKind::Sim => {
            let sim_cfg: SimCameraConfig = match sim_table {
                Some(t) => t.try_into().map_err(|e: toml::de::Error| {
                    RigError::CameraConfig(format!("camera.sim: {e}"))
                })?,
                None => SimCameraConfig::default(),
            };
            // The camera sees the stage angle: the emulator's in simulation, else the driver's
            // last report (a real stage in front of a simulated camera, for bench checks).
            let angle: Arc<dyn Fn() -> f64 + Send + Sync> = match &emulator {
                Some(e) => {
                    let e = e.clone();
                    Arc::new(move || e.position_deg())
                }
                None => {
                    let m = motor.clone();
                    Arc::new(move || m.last_status().map(|s| s.position_deg).unwrap_or(f64::NAN))
                }
            };
            let backend = SimCamera::new(sim_cfg, angle, sim_reflectance(cfg)?);
            camera_faults = Some(backend.faults());
            CameraHandle::spawn_with(Box::new(backend), &cam_cfg)
        }
        CameraBackendKind::Gphoto2 => open_gphoto(&gphoto_model, &gphoto_port, &cam_cfg)?,
    };
    camera
        .configure(&cam_cfg)
        .await
        .map_err(|e| RigError::Camera(e.to_string()))?;
    let simulated = emulator.is_some() || cfg.camera_backend == CameraBackendKind::Sim;
    let sim = SimControls {
        emulator: emulator.clone(),
        camera: camera_faults,
    };
    let stage = MotorStage {
        motor,
        _emulator: emulator,
    };
    let detector = CameraDetector {
        camera,
        cfg: cam_cfg,
        overhead_s: cfg.camera_overhead_s,
    };
    Ok(Instruments::new(Arc::new(stage), Arc::new(detector), simulated).with_sim(sim))
}

#[cfg(feature = "camera-gphoto2")]
fn open_gphoto(model: &str, port: &str, cfg: &CameraConfig) -> Result<CameraHandle, RigError> {
    use crate::instrument::camera::gphoto::{GphotoBackend, GphotoTarget};
    let target = if model.is_empty() && port.is_empty() {
        GphotoTarget::Autodetect
    } else {
        GphotoTarget::Port {
            model: model.to_string(),
            port: port.to_string(),
        }
    };
    let backend = GphotoBackend::new(target).map_err(|e| RigError::Camera(e.to_string()))?;
    Ok(CameraHandle::spawn_with(Box::new(backend), cfg))
}

#[cfg(not(feature = "camera-gphoto2"))]
fn open_gphoto(_model: &str, _port: &str, _cfg: &CameraConfig) -> Result<CameraHandle, RigError> {
    Err(RigError::Camera(
        "camera.backend = \"gphoto2\" needs a build with `--features camera-gphoto2`; use \"sim\" otherwise".into(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    /// A simulated camera whose sample is 10⁴ times brighter at positive angles than at
    /// negative ones, looking at the angle in `angle` (f64 bits).
    fn step_camera(angle: &Arc<AtomicU64>) -> SimCamera {
        let a = angle.clone();
        let source: Arc<dyn Fn() -> f64 + Send + Sync> =
            Arc::new(move || f64::from_bits(a.load(Ordering::SeqCst)));
        let phi: Arc<dyn Fn(f64) -> f64 + Send + Sync> =
            Arc::new(|t: f64| if t > 0.0 { 1.0 } else { 1e-4 });
        SimCamera::new(SimCameraConfig::default(), source, phi)
    }

    /// An angle 10⁴ times brighter than the one the bracket was planned from clips every
    /// site of the planned bracket; the acquirer takes shorter frames at that angle until the
    /// ROI is measured, and the flux matches the simulated camera's noise-free truth.
    #[tokio::test]
    async fn a_jump_in_flux_beyond_the_headroom_is_measured_with_extra_exposures() {
        let angle = Arc::new(AtomicU64::new((-30.0f64).to_bits()));
        let cfg = CameraConfig::default();
        let truth = step_camera(&angle);
        let camera = CameraHandle::spawn_with(Box::new(step_camera(&angle)), &cfg);
        camera.configure(&cfg).await.unwrap();
        let mut acq = CameraAcquirer {
            camera,
            policy: cfg.bracket.clone(),
            opts: cfg.hdr_options(),
            roi: None,
            prev: None,
        };
        let dark = acq.acquire().await.unwrap();
        let want = truth.expected_flux(-30.0, &dark.roi);
        assert!(
            (dark.flux / want - 1.0).abs() < 0.05,
            "{} vs {want}",
            dark.flux
        );

        let (est, ex) = acq.prev.clone().unwrap();
        let planned = acq.policy.next(&est, &ex, est.saturated_fraction());
        angle.store(30.0f64.to_bits(), Ordering::SeqCst);
        let bright = acq.acquire().await.unwrap();
        let want = truth.expected_flux(30.0, &bright.roi);
        assert!(
            (bright.flux / want - 1.0).abs() < 0.05,
            "{} vs {want} with exposures {:?} (planned {planned:?})",
            bright.flux,
            bright.exposures_s
        );
        assert!(
            bright.exposures_s.len() > planned.len(),
            "extra exposures: {:?}, planned {planned:?}",
            bright.exposures_s
        );
        let shortest = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(shortest(&bright.exposures_s) < shortest(&planned));
        assert_eq!(bright.frames.len(), bright.exposures_s.len());
    }
}
