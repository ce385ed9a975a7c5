//! A simulated camera that renders physically plausible raw frames and writes them as real DNG
//! files, so tests and the daemon's simulation mode exercise the production decode path.
//!
//! Model of one frame (all rates in DN/s at the configured ISO):
//! `rate(x, y) = (peak_dn_per_s · Φ(θl) · beam(x, y) · speckle(x, y) + ambient_dn_per_s) · filter(x, y)`
//! - `beam`: the lit footprint, an ellipse with semi-axes `beam_radius_px / |cos θl|` along x
//!   (the plane of incidence) and `beam_radius_px` along y, with a soft super-Gaussian edge
//!   `exp(-ln 2 · ρ⁴)` (half brightness on the ellipse). The caller's Φ(θl) is the brightness at
//!   the footprint's centre, relative.
//! - `speckle`: a seeded log-normal field (mean 1, `speckle_contrast` rms in log, grain
//!   `speckle_grain_px`), fixed for a given angle and seed so all exposures of one angle see the
//!   same pattern, as on a real sample.
//! - `filter`: RGGB Bayer mosaic with relative responses `filter_response` (R, G, B).
//!
//! Sensor: electrons ~ Poisson(rate · t · gain), DN = electrons / gain + Normal(0, read noise) +
//! black, rounded, clipped to [0, white]. [`SimCamera::expected_rate`] gives the noise-free rate
//! for tests (the analytic truth the HDR pipeline must recover).

use super::hdr::Roi;
use super::raw::{DngSpec, write_dng};
use super::{
    CameraBackend, CameraConfig, CameraError, CameraHealth, CameraInfo, RawFormat, RawFrame,
};
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

/// Parameters of the simulated camera and scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimCameraConfig {
    pub width: usize,
    pub height: usize,
    pub black: u16,
    pub white: u16,
    pub gain_e_per_dn: f64,
    pub read_noise_dn: f64,
    /// Green-site rate at the beam centre for Φ = 1, DN/s at ISO 100.
    pub peak_dn_per_s: f64,
    /// Stray light everywhere, DN/s.
    pub ambient_dn_per_s: f64,
    pub beam_radius_px: f64,
    /// Beam centre, pixels; `None` for the image centre.
    pub beam_center: Option<(f64, f64)>,
    pub speckle_contrast: f64,
    pub speckle_grain_px: usize,
    /// Relative response of the R, G, B filters.
    pub filter_response: [f64; 3],
    pub seed: u64,
}

impl Default for SimCameraConfig {
    fn default() -> Self {
        SimCameraConfig {
            width: 256,
            height: 192,
            black: 600,
            white: 16383,
            gain_e_per_dn: 3.0,
            read_noise_dn: 2.5,
            peak_dn_per_s: 2.0e6,
            ambient_dn_per_s: 20.0,
            beam_radius_px: 30.0,
            beam_center: None,
            speckle_contrast: 0.2,
            speckle_grain_px: 2,
            filter_response: [0.5, 1.0, 0.4],
            seed: 1,
        }
    }
}

/// Source of the current incident angle θl, degrees (e.g. the motor emulator's position).
pub type AngleSource = Arc<dyn Fn() -> f64 + Send + Sync>;
/// Relative flux Φ(θl_deg) the simulated sample reflects into the camera.
pub type Reflectance = Arc<dyn Fn(f64) -> f64 + Send + Sync>;

/// A failure the simulated camera can be told to show, so callers' handling of the field
/// failures of a real camera can be tested.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimFault {
    /// The next `n` calls fail with "PTP Device Busy".
    Busy(u32),
    /// The next capture blocks this long before answering (a wedged USB link).
    Hang(Duration),
    /// Every call fails with an I/O error until [`SimFaults::replug`].
    Unplugged,
    /// The next `n` captures deliver only the first half of the raw file (a download cut
    /// short), which the raw decoder refuses.
    Truncated(u32),
    /// The next `n` captures are white at every site (a room light left on, a shutter stuck
    /// open): nothing in them can be measured.
    Saturated(u32),
}

#[derive(Debug, Default)]
struct FaultState {
    busy: u32,
    hang: Option<Duration>,
    unplugged: bool,
    truncated: u32,
    saturated: u32,
}

/// What a capture that passed [`SimFaults::check`] must do to its frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct FrameFault {
    truncate: bool,
    saturate: bool,
}

/// Handle to inject [`SimFault`]s into a running [`SimCamera`] (it lives on the actor thread).
#[derive(Debug, Clone, Default)]
pub struct SimFaults(Arc<Mutex<FaultState>>);

impl SimFaults {
    pub fn inject(&self, fault: SimFault) {
        let mut s = self.0.lock().unwrap_or_else(|p| p.into_inner());
        match fault {
            SimFault::Busy(n) => s.busy += n,
            SimFault::Hang(d) => s.hang = Some(d),
            SimFault::Unplugged => s.unplugged = true,
            SimFault::Truncated(n) => s.truncated += n,
            SimFault::Saturated(n) => s.saturated += n,
        }
    }

    pub fn replug(&self) {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).unplugged = false;
    }

    /// Disarms every fault (and plugs the camera back in).
    pub fn clear(&self) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner()) = FaultState::default();
    }

    /// Takes the frame faults armed for the next capture.
    fn frame_fault(&self) -> FrameFault {
        let mut s = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let take = |n: &mut u32| {
            let armed = *n > 0;
            *n = n.saturating_sub(1);
            armed
        };
        let truncate = take(&mut s.truncated);
        let saturate = take(&mut s.saturated);
        FrameFault { truncate, saturate }
    }

    /// Applies pending faults to call `op`; `Err` if the call must fail.
    fn check(&self, op: &str, capturing: bool) -> Result<(), CameraError> {
        let hang = {
            let mut s = self.0.lock().unwrap_or_else(|p| p.into_inner());
            if s.unplugged {
                return Err(CameraError::Io {
                    op: op.into(),
                    detail: "simulated camera unplugged".into(),
                });
            }
            if s.busy > 0 {
                s.busy -= 1;
                return Err(CameraError::Busy {
                    op: op.into(),
                    attempts: 1,
                });
            }
            if capturing { s.hang.take() } else { None }
        };
        if let Some(d) = hang {
            std::thread::sleep(d);
        }
        Ok(())
    }
}

/// The simulated camera; implements [`CameraBackend`].
pub struct SimCamera {
    cfg: SimCameraConfig,
    angle: AngleSource,
    reflectance: Reflectance,
    iso: u32,
    frames: u64,
    faults: SimFaults,
}

impl SimCamera {
    /// # Panics
    /// If the configuration is degenerate (zero size, odd size, white ≤ black): programmer error.
    pub fn new(
        cfg: SimCameraConfig,
        angle_source: AngleSource,
        reflectance: Reflectance,
    ) -> SimCamera {
        assert!(
            cfg.width >= 4
                && cfg.height >= 4
                && cfg.width.is_multiple_of(2)
                && cfg.height.is_multiple_of(2),
            "sim size"
        );
        assert!(cfg.white > cfg.black, "sim white level above black");
        SimCamera {
            cfg,
            angle: angle_source,
            reflectance,
            iso: 100,
            frames: 0,
            faults: SimFaults::default(),
        }
    }

    /// The handle through which tests inject faults; keep it before moving the camera into a
    /// [`super::CameraHandle`].
    pub fn faults(&self) -> SimFaults {
        self.faults.clone()
    }

    pub fn config(&self) -> &SimCameraConfig {
        &self.cfg
    }

    fn iso_scale(&self) -> f64 {
        self.iso as f64 / 100.0
    }

    fn color_at(x: usize, y: usize) -> usize {
        // RGGB: R at (even, even), B at (odd, odd), G elsewhere.
        match (y % 2, x % 2) {
            (0, 0) => 0,
            (1, 1) => 2,
            _ => 1,
        }
    }

    /// Noise-free rate (DN/s) of every site at angle `theta_deg`, row-major.
    pub fn expected_rate(&self, theta_deg: f64) -> Vec<f64> {
        let c = &self.cfg;
        let phi = (self.reflectance)(theta_deg).max(0.0);
        let speckle = self.speckle_field(theta_deg);
        let (cx, cy) = c
            .beam_center
            .unwrap_or((c.width as f64 / 2.0, c.height as f64 / 2.0));
        let cos = theta_deg.to_radians().cos().abs().max(0.05);
        let (a, b) = (c.beam_radius_px / cos, c.beam_radius_px);
        let scale = self.iso_scale();
        let mut out = vec![0.0; c.width * c.height];
        for y in 0..c.height {
            for x in 0..c.width {
                let (dx, dy) = ((x as f64 + 0.5 - cx) / a, (y as f64 + 0.5 - cy) / b);
                let rho2 = dx * dx + dy * dy;
                let beam = (-std::f64::consts::LN_2 * rho2 * rho2).exp();
                let i = y * c.width + x;
                let lit = c.peak_dn_per_s * phi * beam * speckle[i] + c.ambient_dn_per_s;
                out[i] = lit * c.filter_response[Self::color_at(x, y)] * scale;
            }
        }
        out
    }

    /// Noise-free Φ the HDR pipeline should measure: Σ of green-site rates over `roi`, DN/s.
    pub fn expected_flux(&self, theta_deg: f64, roi: &Roi) -> f64 {
        let rate = self.expected_rate(theta_deg);
        let mut s = 0.0;
        for y in roi.y..(roi.y + roi.h).min(self.cfg.height) {
            for x in roi.x..(roi.x + roi.w).min(self.cfg.width) {
                if Self::color_at(x, y) == 1 {
                    s += rate[y * self.cfg.width + x];
                }
            }
        }
        s
    }

    /// Log-normal speckle, mean 1, from a blurred seeded Gaussian field; depends on the seed and
    /// on the angle (to 1e-3 degree), not on the frame, so every exposure of an angle agrees.
    fn speckle_field(&self, theta_deg: f64) -> Vec<f64> {
        let c = &self.cfg;
        let n = c.width * c.height;
        if c.speckle_contrast <= 0.0 {
            return vec![1.0; n];
        }
        let angle_key = (theta_deg * 1000.0).round() as i64 as u64;
        let mut rng =
            ChaCha8Rng::seed_from_u64(c.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ angle_key);
        let mut g: Vec<f64> = (0..n)
            .map(|_| rng.sample::<f64, _>(StandardNormal))
            .collect();
        let r = c.speckle_grain_px;
        if r > 0 {
            g = box_blur(&g, c.width, c.height, r);
        }
        let mean = g.iter().sum::<f64>() / n as f64;
        let sd = (g.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64)
            .sqrt()
            .max(1e-12);
        let s = c.speckle_contrast;
        g.iter()
            .map(|v| (s * (v - mean) / sd - s * s / 2.0).exp())
            .collect()
    }

    /// Renders one raw mosaic (u16 DN) at `theta_deg` for `exposure_s`, with noise from `rng`.
    pub fn render(&self, theta_deg: f64, exposure_s: f64, rng: &mut impl Rng) -> Vec<u16> {
        let c = &self.cfg;
        let gain = c.gain_e_per_dn / self.iso_scale();
        let white = c.white as f64;
        self.expected_rate(theta_deg)
            .into_iter()
            .map(|rate| {
                let mean_dn = rate * exposure_s;
                if mean_dn > 2.0 * white {
                    return c.white;
                }
                let lambda = mean_dn * gain;
                let electrons = if lambda <= 0.0 {
                    0.0
                } else if lambda > 1.0e7 {
                    lambda + lambda.sqrt() * rng.sample::<f64, _>(StandardNormal)
                } else {
                    Poisson::new(lambda)
                        .map(|p| p.sample(rng))
                        .unwrap_or(lambda)
                };
                let read: f64 = rng.sample::<f64, _>(StandardNormal) * c.read_noise_dn;
                let dn = electrons / gain + read + c.black as f64;
                dn.round().clamp(0.0, white) as u16
            })
            .collect()
    }
}

fn box_blur(v: &[f64], w: usize, h: usize, r: usize) -> Vec<f64> {
    let mut tmp = vec![0.0; v.len()];
    for y in 0..h {
        for x in 0..w {
            let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
            tmp[y * w + x] = v[y * w + a..=y * w + b].iter().sum::<f64>() / (b - a + 1) as f64;
        }
    }
    let mut out = vec![0.0; v.len()];
    for y in 0..h {
        let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
        for x in 0..w {
            out[y * w + x] = (a..=b).map(|yy| tmp[yy * w + x]).sum::<f64>() / (b - a + 1) as f64;
        }
    }
    out
}

impl CameraBackend for SimCamera {
    fn identify(&mut self) -> Result<CameraInfo, CameraError> {
        self.faults.check("identify", false)?;
        let c = &self.cfg;
        Ok(CameraInfo {
            model: "gonio simulated camera".into(),
            port: "sim".into(),
            summary: format!(
                "{}x{} RGGB, black {}, white {}, gain {} e-/DN, read noise {} DN, seed {}",
                c.width, c.height, c.black, c.white, c.gain_e_per_dn, c.read_noise_dn, c.seed
            ),
        })
    }

    fn configure(&mut self, cfg: &CameraConfig) -> Result<(), CameraError> {
        self.faults.check("configure", false)?;
        cfg.validate()?;
        self.iso = cfg.iso;
        Ok(())
    }

    fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError> {
        if !(exposure_s.is_finite() && exposure_s > 0.0) {
            return Err(CameraError::Exposure {
                exposure_s,
                reason: "must be a positive time".into(),
            });
        }
        self.faults.check("capture", true)?;
        let theta = (self.angle)();
        let phi = (self.reflectance)(theta);
        if !(theta.is_finite() && phi.is_finite() && phi >= 0.0) {
            return Err(CameraError::Sim(format!(
                "reflectance at θl = {theta}° is {phi}, not a flux"
            )));
        }
        self.frames += 1;
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.cfg.seed ^ self.frames.wrapping_mul(0xD1B5_4A32_D192_ED03),
        );
        let fault = self.faults.frame_fault();
        let mut data = self.render(theta, exposure_s, &mut rng);
        if fault.saturate {
            data.fill(self.cfg.white);
        }
        let mut bytes = write_dng(&DngSpec {
            width: self.cfg.width,
            height: self.cfg.height,
            data: &data,
            cfa: "RGGB",
            black: self.cfg.black,
            white: self.cfg.white,
            make: "gonio",
            model: "SimCamera",
            exposure_s: Some(exposure_s),
        })
        .map_err(|e| CameraError::Sim(e.to_string()))?;
        if fault.truncate {
            bytes.truncate(bytes.len() / 2);
        }
        Ok(RawFrame {
            bytes,
            exposure_s,
            format: RawFormat::Dng,
            captured_at: SystemTime::now(),
            file_name: format!("SIM_{:05}.DNG", self.frames),
        })
    }

    fn health(&mut self) -> Result<CameraHealth, CameraError> {
        self.faults.check("health", false)?;
        Ok(CameraHealth {
            ok: true,
            detail: format!("simulated, {} frames taken", self.frames),
            at: SystemTime::now(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(phi: f64) -> SimCamera {
        SimCamera::new(
            SimCameraConfig::default(),
            Arc::new(|| -24.6),
            Arc::new(move |_| phi),
        )
    }

    #[test]
    fn rendered_frames_have_the_simulated_mean_and_noise() {
        // No speckle, no beam variation inside a small patch at the centre: the sample mean and
        // variance of the raw values must match rate·t + black and shot + read noise.
        let cfg = SimCameraConfig {
            speckle_contrast: 0.0,
            ..Default::default()
        };
        let c = SimCamera::new(cfg.clone(), Arc::new(|| 0.0), Arc::new(|_| 1.0));
        let t = 1.0 / 1000.0;
        let rate = c.expected_rate(0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let frame = c.render(0.0, t, &mut rng);
        let (mut s, mut s2, mut n, mut mean_expected) = (0.0, 0.0, 0.0, 0.0);
        for y in 90..102 {
            for x in 122..134 {
                if SimCamera::color_at(x, y) == 1 {
                    let v = frame[y * cfg.width + x] as f64 - cfg.black as f64;
                    s += v;
                    s2 += v * v;
                    n += 1.0;
                    mean_expected += rate[y * cfg.width + x] * t;
                }
            }
        }
        let mean = s / n;
        mean_expected /= n;
        let var = s2 / n - mean * mean;
        let var_expected =
            mean_expected / cfg.gain_e_per_dn + cfg.read_noise_dn.powi(2) + 1.0 / 12.0;
        assert!(
            (mean / mean_expected - 1.0).abs() < 0.01,
            "{mean} vs {mean_expected}"
        );
        assert!(
            (var / var_expected - 1.0).abs() < 0.25,
            "{var} vs {var_expected}"
        );
    }

    #[test]
    fn footprint_widens_with_one_over_cos_theta() {
        let cfg = SimCameraConfig {
            speckle_contrast: 0.0,
            ambient_dn_per_s: 0.0,
            ..Default::default()
        };
        let c = SimCamera::new(cfg.clone(), Arc::new(|| 0.0), Arc::new(|_| 1.0));
        let half_width = |theta: f64| {
            let r = c.expected_rate(theta);
            let row = cfg.height / 2 - 1; // odd row: G at even x
            let centre = r[row * cfg.width + cfg.width / 2];
            (0..cfg.width / 2)
                .filter(|x| x % 2 == 0)
                .map(|x| cfg.width / 2 + x)
                .take_while(|&x| x < cfg.width && r[row * cfg.width + x] > centre / 2.0)
                .count() as f64
                * 2.0
        };
        let w0 = half_width(0.0);
        let w60 = half_width(60.0);
        assert!((w60 / w0 - 2.0).abs() < 0.15, "{w0} {w60}");
    }

    #[test]
    fn armed_frame_faults_cut_or_whiten_the_next_captures_only() {
        let mut c = cam(0.5);
        let faults = c.faults();
        faults.inject(SimFault::Truncated(1));
        let cut = c.capture(0.002).unwrap();
        let whole = c.capture(0.002).unwrap();
        assert!(cut.bytes.len() * 2 <= whole.bytes.len() + 1, "half a file");
        assert!(super::super::raw::decode(&cut.bytes, &cut.file_name).is_err());
        let m = super::super::raw::decode(&whole.bytes, &whole.file_name).unwrap();
        assert!(
            m.data.iter().any(|&v| v < 16383.0),
            "a clean frame is not white"
        );
        faults.inject(SimFault::Saturated(1));
        let white = c.capture(0.002).unwrap();
        let m = super::super::raw::decode(&white.bytes, &white.file_name).unwrap();
        assert!(
            m.data.iter().all(|&v| v == 16383.0),
            "every site at the white level"
        );
        let after = c.capture(0.002).unwrap();
        let m = super::super::raw::decode(&after.bytes, &after.file_name).unwrap();
        assert!(
            m.data.iter().any(|&v| v < 16383.0),
            "the fault was for one capture"
        );
        faults.inject(SimFault::Unplugged);
        assert!(c.capture(0.002).is_err());
        faults.clear();
        assert!(c.capture(0.002).is_ok(), "clear plugs the camera back");
    }

    #[test]
    fn capture_writes_a_dng_that_decodes_to_the_sim_geometry() {
        let mut c = cam(0.5);
        let f = c.capture(0.002).unwrap();
        assert_eq!(f.format, RawFormat::Dng);
        let m = super::super::raw::decode(&f.bytes, &f.file_name).unwrap();
        assert_eq!(
            (m.width, m.height, m.cfa_name().as_str()),
            (256, 192, "RGGB")
        );
        assert_eq!((m.black_at(0, 0), m.white), (600.0, 16383.0));
        assert!(c.capture(f64::NAN).is_err());
        let mut bad = SimCamera::new(
            SimCameraConfig::default(),
            Arc::new(|| 0.0),
            Arc::new(|_| f64::NAN),
        );
        assert!(matches!(bad.capture(0.01), Err(CameraError::Sim(_))));
    }
}
