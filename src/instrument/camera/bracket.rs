//! Exposure bracketing from angle to angle.
//!
//! [`BracketPolicy::first`] gives a wide bracket for the first angle of a sweep;
//! [`BracketPolicy::next`] adapts to the previous angle's [`FluxEstimate`]: the shortest exposure
//! keeps the ROI peak at `target_peak_fraction` of the raw range divided by `headroom` (the next
//! angle may be brighter: near specular Φ changes by several times per step), the longest lifts
//! the ROI mean `headroom` times above `noise_floor_dn`, and exposures in between are spaced by
//! at most `step_ratio`, so every site has an unsaturated exposure that is within a factor
//! `step_ratio` of saturating. Exposures are clamped to the shutter range and snapped to the
//! Nikon 1/3-stop shutter speeds. When Φ jumps by more than `headroom` between two angles,
//! [`BracketPolicy::retake_shorter`] and [`BracketPolicy::retake_longer`] name the exposure to
//! add at the same angle.

use super::hdr::FluxEstimate;
use serde::{Deserialize, Serialize};

/// Nikon D7000 shutter speeds (1/3 stop), seconds, as the camera names them.
pub const NIKON_SHUTTER_SPEEDS: [f64; 55] = [
    1.0 / 8000.0,
    1.0 / 6400.0,
    1.0 / 5000.0,
    1.0 / 4000.0,
    1.0 / 3200.0,
    1.0 / 2500.0,
    1.0 / 2000.0,
    1.0 / 1600.0,
    1.0 / 1250.0,
    1.0 / 1000.0,
    1.0 / 800.0,
    1.0 / 640.0,
    1.0 / 500.0,
    1.0 / 400.0,
    1.0 / 320.0,
    1.0 / 250.0,
    1.0 / 200.0,
    1.0 / 160.0,
    1.0 / 125.0,
    1.0 / 100.0,
    1.0 / 80.0,
    1.0 / 60.0,
    1.0 / 50.0,
    1.0 / 40.0,
    1.0 / 30.0,
    1.0 / 25.0,
    1.0 / 20.0,
    1.0 / 15.0,
    1.0 / 13.0,
    1.0 / 10.0,
    1.0 / 8.0,
    1.0 / 6.0,
    1.0 / 5.0,
    1.0 / 4.0,
    0.3,
    0.4,
    0.5,
    0.6,
    0.8,
    1.0,
    1.3,
    1.6,
    2.0,
    2.5,
    3.0,
    4.0,
    5.0,
    6.0,
    8.0,
    10.0,
    13.0,
    15.0,
    20.0,
    25.0,
    30.0,
];

/// How exposures are chosen (the `[camera.bracket]` table of the configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BracketPolicy {
    /// Exposures for the first angle, s: 1/4000 s keeps a specular peak unsaturated, 1 s lifts
    /// a 10⁻⁴ diffuse floor above read noise.
    pub initial: Vec<f64>,
    /// Shortest and longest shutter time the camera offers, s.
    pub shutter_min_s: f64,
    pub shutter_max_s: f64,
    /// The ROI peak in the shortest exposure, as a fraction of the raw range (before headroom).
    pub target_peak_fraction: f64,
    /// Safety factor for the change of Φ from one angle to the next (both directions).
    pub headroom: f64,
    /// The ROI mean (DN above black) the longest exposure must reach, before headroom.
    pub noise_floor_dn: f64,
    /// Largest ratio between consecutive exposures.
    pub step_ratio: f64,
    /// At most this many frames per angle (the ratio widens if the span needs more).
    pub max_frames: usize,
    /// Snap to [`NIKON_SHUTTER_SPEEDS`]; off for a simulated camera with continuous times.
    pub snap_to_nikon: bool,
}

impl Default for BracketPolicy {
    fn default() -> Self {
        BracketPolicy {
            initial: vec![1.0 / 4000.0, 1.0 / 500.0, 1.0 / 60.0, 1.0 / 8.0, 1.0],
            shutter_min_s: 1.0 / 8000.0,
            shutter_max_s: 30.0,
            target_peak_fraction: 0.8,
            headroom: 8.0,
            noise_floor_dn: 200.0,
            step_ratio: 8.0,
            max_frames: 6,
            snap_to_nikon: true,
        }
    }
}

/// Longest single exposure a bracket may ask for, s: an hour, far beyond a DSLR's 30 s timed
/// range, and small enough that every duration estimate built from it stays finite.
pub const MAX_EXPOSURE_S: f64 = 3600.0;

impl BracketPolicy {
    /// Checks ranges; the error says which field and why.
    pub fn validate(&self) -> Result<(), String> {
        if self.initial.is_empty() || self.initial.iter().any(|t| !(t.is_finite() && *t > 0.0)) {
            return Err(format!(
                "initial exposures {:?} must be positive seconds",
                self.initial
            ));
        }
        if self.shutter_max_s > MAX_EXPOSURE_S {
            return Err(format!(
                "shutter_max_s {} s is above the longest exposure taken, {MAX_EXPOSURE_S} s",
                self.shutter_max_s
            ));
        }
        if !(self.shutter_min_s > 0.0
            && self.shutter_min_s < self.shutter_max_s
            && self.shutter_max_s.is_finite())
        {
            return Err(format!(
                "shutter range {}..{} s is empty",
                self.shutter_min_s, self.shutter_max_s
            ));
        }
        if !(self.target_peak_fraction > 0.0 && self.target_peak_fraction <= 1.0) {
            return Err(format!(
                "target_peak_fraction {} is not in (0, 1]",
                self.target_peak_fraction
            ));
        }
        if !(self.headroom >= 1.0 && self.headroom.is_finite()) {
            return Err(format!("headroom {} must be at least 1", self.headroom));
        }
        if !(self.noise_floor_dn > 0.0 && self.noise_floor_dn.is_finite()) {
            return Err(format!(
                "noise_floor_dn {} must be positive",
                self.noise_floor_dn
            ));
        }
        if !(self.step_ratio > 1.0 && self.step_ratio.is_finite()) {
            return Err(format!("step_ratio {} must be above 1", self.step_ratio));
        }
        if self.max_frames == 0 {
            return Err("max_frames must be at least 1".into());
        }
        Ok(())
    }

    /// Exposures for the first angle of a sweep.
    pub fn first(&self) -> Vec<f64> {
        let mut ts: Vec<f64> = self.initial.iter().map(|&t| self.clamp_snap(t)).collect();
        ts.sort_by(f64::total_cmp);
        ts.dedup();
        ts
    }

    /// Exposures for the next angle, from the previous angle's estimate, its exposures and the
    /// fraction of its ROI that was saturated in every exposure.
    pub fn next(
        &self,
        prev: &FluxEstimate,
        prev_exposures: &[f64],
        saturated_fraction: f64,
    ) -> Vec<f64> {
        let prev_min = prev_exposures
            .iter()
            .copied()
            .filter(|t| *t > 0.0)
            .fold(f64::INFINITY, f64::min);
        let prev_max = prev_exposures.iter().copied().fold(0.0f64, f64::max);
        if !prev_min.is_finite() {
            return self.first();
        }
        let range = if prev.range_dn > 0.0 {
            prev.range_dn
        } else {
            1.0
        };
        let peak_known = prev.peak_rate.is_finite() && prev.peak_rate > 0.0;
        let t_short = if saturated_fraction > 0.0 {
            // The peak was clipped even in the shortest exposure: its level is unknown.
            prev_min / (self.headroom * self.step_ratio)
        } else if peak_known {
            self.target_peak_fraction * range / (prev.peak_rate * self.headroom)
        } else {
            // No light at all in the ROI: keep the short end, the long end grows below.
            prev_min
        };
        let t_long = if prev.mean_rate > 0.0 && prev.mean_rate.is_finite() {
            self.headroom * self.noise_floor_dn / prev.mean_rate
        } else {
            prev_max * self.step_ratio
        };
        let t_short = t_short.clamp(self.shutter_min_s, self.shutter_max_s);
        let t_long = t_long.clamp(t_short, self.shutter_max_s);
        let span = t_long / t_short;
        let mut steps = (span.ln() / self.step_ratio.ln()).ceil().max(0.0) as usize;
        steps = steps.min(self.max_frames - 1);
        let ratio = if steps == 0 {
            1.0
        } else {
            span.powf(1.0 / steps as f64)
        };
        let mut ts = Vec::with_capacity(steps + 1);
        for k in 0..=steps {
            let t = t_short * ratio.powi(k as i32);
            // The shortest snaps down (never brighter than planned), the rest to the nearest.
            let s = if k == 0 {
                self.clamp_snap_down(t)
            } else {
                self.clamp_snap(t)
            };
            ts.push(s);
        }
        ts.sort_by(f64::total_cmp);
        ts.dedup();
        ts
    }

    /// After a step whose ROI still has `saturated_pixels` green sites saturated in every
    /// exposure (Φ changed by more than `headroom` since the previous angle; from
    /// [`FluxEstimate::saturated_pixels`], or from [`HdrError::NoValidPixels`] when the whole ROI
    /// clipped), the extra, shorter exposure to take at the same angle before measuring again.
    /// `None` when nothing is saturated or the shutter is already at its shortest (then the step
    /// must be flagged).
    ///
    /// [`HdrError::NoValidPixels`]: super::hdr::HdrError::NoValidPixels
    pub fn retake_shorter(&self, saturated_pixels: usize, exposures: &[f64]) -> Option<f64> {
        if saturated_pixels == 0 {
            return None;
        }
        let t_min = exposures
            .iter()
            .copied()
            .filter(|t| *t > 0.0)
            .fold(f64::INFINITY, f64::min);
        if !t_min.is_finite() || t_min <= self.shutter_min_s * (1.0 + 1e-9) {
            return None;
        }
        Some(self.clamp_snap_down(t_min / self.step_ratio))
    }

    /// After a step whose ROI mean stayed below `noise_floor_dn` even in the longest exposure
    /// (Φ fell by more than `headroom`), the extra, longer exposure to take at the same angle;
    /// `None` when the floor was reached or the shutter is already at its longest.
    pub fn retake_longer(&self, est: &FluxEstimate, exposures: &[f64]) -> Option<f64> {
        let t_max = exposures.iter().copied().fold(0.0f64, f64::max);
        if est.mean_rate * t_max >= self.noise_floor_dn
            || t_max >= self.shutter_max_s * (1.0 - 1e-9)
        {
            return None;
        }
        // Twice the floor, so that noise in this estimate of the mean does not force a third take.
        let want = if est.mean_rate > 0.0 {
            2.0 * self.noise_floor_dn / est.mean_rate
        } else {
            t_max * self.step_ratio
        };
        let t = self.clamp_snap(want.max(t_max * 1.5));
        (t > t_max).then_some(t)
    }

    fn clamp_snap(&self, t: f64) -> f64 {
        let t = t.clamp(self.shutter_min_s, self.shutter_max_s);
        if self.snap_to_nikon {
            snap_nearest(t, self.shutter_min_s, self.shutter_max_s)
        } else {
            t
        }
    }

    fn clamp_snap_down(&self, t: f64) -> f64 {
        let t = t.clamp(self.shutter_min_s, self.shutter_max_s);
        if !self.snap_to_nikon {
            return t;
        }
        NIKON_SHUTTER_SPEEDS
            .iter()
            .copied()
            .filter(|&s| s <= t * (1.0 + 1e-9) && s >= self.shutter_min_s * (1.0 - 1e-9))
            .fold(None, |acc: Option<f64>, s| {
                Some(acc.map_or(s, |a| a.max(s)))
            })
            .unwrap_or_else(|| snap_nearest(t, self.shutter_min_s, self.shutter_max_s))
    }
}

/// The true duration behind a nominal shutter speed: cameras step the shutter in exact
/// 1/3-stop powers of two (APEX) and print rounded names, so "1/125" lasts 2⁻⁷ s = 1/128 s and
/// "1/60" lasts 1/64 s. Using the names as times would mis-weight exposures in the HDR
/// combination by up to 7 % (1/60 against 1/8); this maps a name's value to the power of two.
pub fn apex_seconds(nominal_s: f64) -> f64 {
    if !(nominal_s.is_finite() && nominal_s > 0.0) {
        return nominal_s;
    }
    ((3.0 * nominal_s.log2()).round() / 3.0).exp2()
}

/// The Nikon shutter speed nearest to `t` on a log scale, within `[min, max]`.
pub fn snap_nearest(t: f64, min: f64, max: f64) -> f64 {
    NIKON_SHUTTER_SPEEDS
        .iter()
        .copied()
        .filter(|&s| s >= min * (1.0 - 1e-9) && s <= max * (1.0 + 1e-9))
        .min_by(|a, b| (a / t).ln().abs().total_cmp(&(b / t).ln().abs()))
        .unwrap_or(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(peak: f64, mean: f64) -> FluxEstimate {
        FluxEstimate {
            phi: mean * 100.0,
            sigma: 1.0,
            valid_pixels: 100,
            roi_pixels: 100,
            saturated_pixels: 0,
            peak_rate: peak,
            mean_rate: mean,
            range_dn: 15871.0,
        }
    }

    #[test]
    fn apex_times_are_the_powers_of_two_behind_the_names() {
        assert!((apex_seconds(1.0 / 125.0) - 1.0 / 128.0).abs() < 1e-15);
        assert!((apex_seconds(1.0 / 60.0) - 1.0 / 64.0).abs() < 1e-15);
        assert!((apex_seconds(1.0 / 8000.0) - 1.0 / 8192.0).abs() < 1e-15);
        assert!((apex_seconds(30.0) - 32.0).abs() < 1e-12);
        assert!((apex_seconds(1.0 / 50.0) - 2f64.powf(-17.0 / 3.0)).abs() < 1e-15);
        // Every Nikon name is within 1/6 stop of its true time.
        for t in NIKON_SHUTTER_SPEEDS {
            assert!((apex_seconds(t) / t).log2().abs() < 1.0 / 6.0, "{t}");
        }
    }

    #[test]
    fn snapping_picks_nikon_speeds() {
        assert_eq!(snap_nearest(0.0041, 1.0 / 8000.0, 30.0), 1.0 / 250.0);
        assert_eq!(snap_nearest(100.0, 1.0 / 8000.0, 30.0), 30.0);
        assert_eq!(snap_nearest(0.3, 1.0 / 8000.0, 30.0), 0.3);
        let p = BracketPolicy::default();
        assert_eq!(
            p.first(),
            vec![1.0 / 4000.0, 1.0 / 500.0, 1.0 / 60.0, 1.0 / 8.0, 1.0]
        );
    }

    #[test]
    fn next_keeps_the_peak_below_target_over_headroom_and_lifts_the_mean() {
        let p = BracketPolicy::default();
        let e = est(1.0e6, 2.0e5);
        let ts = p.next(&e, &[0.001, 0.01], 0.0);
        let t0 = ts[0];
        // Shortest: peak·t ≤ 0.8·range/8 (snapped down), and within one 1/3 stop of it.
        let planned = 0.8 * 15871.0 / (1.0e6 * 8.0);
        assert!(
            t0 <= planned * (1.0 + 1e-9) && t0 > planned / 2f64.powf(1.0 / 3.0) * 0.99,
            "{ts:?}"
        );
        let tl = *ts.last().unwrap();
        assert!(tl * 2.0e5 >= 8.0 * 200.0 * 0.85, "{ts:?}");
        for w in ts.windows(2) {
            assert!(w[1] / w[0] <= 8.0 * 1.3, "{ts:?}");
        }
    }

    #[test]
    fn saturation_in_every_exposure_shortens_the_bracket_sharply() {
        let p = BracketPolicy {
            snap_to_nikon: false,
            ..Default::default()
        };
        let ts = p.next(&est(5.0e5, 1.0e5), &[0.01, 0.1], 0.3);
        assert!((ts[0] - 0.01 / 64.0).abs() < 1e-12, "{ts:?}");
        let p = BracketPolicy::default();
        assert!(p.validate().is_ok());
        let bad = BracketPolicy {
            step_ratio: 1.0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("step_ratio"));
    }
}
