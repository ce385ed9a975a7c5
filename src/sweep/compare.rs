//! Measured versus predicted: the measured curve of a sweep (points averaged over azimuths and
//! repeats at equal θl), the calibration constant G (least squares scale from a reference
//! sample), and the agreement metrics reported for other samples.
//!
//! Conventions: measured flux in camera counts per second over the ROI; predicted flux Φ in
//! um² with G = 1 (PHYSICS.md §2, Eq. 4.6); so G is in counts/s per um². Angles in degrees.

use crate::store::sweeps::SweepPoint;
use serde::Serialize;
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum CompareError {
    #[error("only {0} measured angle(s) fall inside the predicted range; need at least 2")]
    TooFewPoints(usize),
    #[error("the prediction is zero at every measured angle, so no scale fits")]
    ZeroPrediction,
}

/// One θl of a measured curve.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MeasuredPoint {
    pub theta_l_deg: f64,
    pub flux: f64,
    /// Standard error of the mean over the averaged points (or the HDR sigma of a single one).
    pub sigma: f64,
    pub n: usize,
}

/// Averages points at equal θl (to 1e-6°) over azimuths and repeats, ascending in θl.
pub fn measured_curve(points: &[SweepPoint]) -> Vec<MeasuredPoint> {
    let mut sorted: Vec<&SweepPoint> = points.iter().collect();
    sorted.sort_by(|a, b| a.theta_l_deg.total_cmp(&b.theta_l_deg));
    let mut out: Vec<MeasuredPoint> = Vec::new();
    let mut group: Vec<&SweepPoint> = Vec::new();
    let flush = |group: &mut Vec<&SweepPoint>, out: &mut Vec<MeasuredPoint>| {
        if group.is_empty() {
            return;
        }
        let n = group.len();
        let mean = group.iter().map(|p| p.flux).sum::<f64>() / n as f64;
        // Independent errors add in quadrature; the mean's sigma is their root-sum over n.
        let sigma = group.iter().map(|p| p.sigma * p.sigma).sum::<f64>().sqrt() / n as f64;
        out.push(MeasuredPoint {
            theta_l_deg: group[0].theta_l_deg,
            flux: mean,
            sigma,
            n,
        });
        group.clear();
    };
    for p in sorted {
        if let Some(first) = group.first()
            && (p.theta_l_deg - first.theta_l_deg).abs() > 1e-6
        {
            flush(&mut group, &mut out);
        }
        group.push(p);
    }
    flush(&mut group, &mut out);
    out
}

/// Linear interpolation of `(xs, ys)` (xs ascending) at `x`; `None` outside the range.
pub fn interpolate(xs: &[f64], ys: &[f64], x: f64) -> Option<f64> {
    let n = xs.len().min(ys.len());
    if n == 0 || x < xs[0] - 1e-9 || x > xs[n - 1] + 1e-9 {
        return None;
    }
    let i = xs[..n].partition_point(|&v| v < x);
    if i == 0 {
        return Some(ys[0]);
    }
    if i >= n {
        return Some(ys[n - 1]);
    }
    let (x0, x1, y0, y1) = (xs[i - 1], xs[i], ys[i - 1], ys[i]);
    if x1 == x0 {
        return Some(y1);
    }
    Some(y0 + (y1 - y0) * (x - x0) / (x1 - x0))
}

/// Pairs of (measured, predicted-with-G=1) at the measured angles inside the predicted range.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Paired {
    pub theta_l_deg: Vec<f64>,
    pub measured: Vec<f64>,
    pub sigma: Vec<f64>,
    pub predicted: Vec<f64>,
}

pub fn pair(measured: &[MeasuredPoint], pred_theta_deg: &[f64], pred: &[f64]) -> Paired {
    let mut p = Paired {
        theta_l_deg: vec![],
        measured: vec![],
        sigma: vec![],
        predicted: vec![],
    };
    for m in measured {
        if let Some(v) = interpolate(pred_theta_deg, pred, m.theta_l_deg) {
            p.theta_l_deg.push(m.theta_l_deg);
            p.measured.push(m.flux);
            p.sigma.push(m.sigma);
            p.predicted.push(v);
        }
    }
    p
}

/// Weighted least-squares scale G minimising Σ w (m − G p)², w = 1/σ² (1 where σ is not
/// positive): G = Σ w m p / Σ w p².
pub fn fit_scale(p: &Paired) -> Result<f64, CompareError> {
    if p.measured.len() < 2 {
        return Err(CompareError::TooFewPoints(p.measured.len()));
    }
    let (mut num, mut den) = (0.0, 0.0);
    for i in 0..p.measured.len() {
        let w = if p.sigma[i] > 0.0 {
            1.0 / (p.sigma[i] * p.sigma[i])
        } else {
            1.0
        };
        num += w * p.measured[i] * p.predicted[i];
        den += w * p.predicted[i] * p.predicted[i];
    }
    if den <= 0.0 || !den.is_finite() {
        return Err(CompareError::ZeroPrediction);
    }
    Ok(num / den)
}

/// Agreement of a calibrated prediction with a measurement.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Agreement {
    /// RMS of (measured − G·predicted) divided by the measured peak.
    pub nrmse: f64,
    /// max(G·predicted) / max(measured) − 1: the error in peak height.
    pub peak_ratio_error: f64,
    pub points: usize,
}

pub fn agreement(p: &Paired, g: f64) -> Result<Agreement, CompareError> {
    let n = p.measured.len();
    if n < 2 {
        return Err(CompareError::TooFewPoints(n));
    }
    let peak_m = p.measured.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let peak_p = p
        .predicted
        .iter()
        .map(|v| g * v)
        .fold(f64::NEG_INFINITY, f64::max);
    let mse = p
        .measured
        .iter()
        .zip(&p.predicted)
        .map(|(m, v)| (m - g * v).powi(2))
        .sum::<f64>()
        / n as f64;
    let scale = if peak_m > 0.0 { peak_m } else { 1.0 };
    Ok(Agreement {
        nrmse: mse.sqrt() / scale,
        peak_ratio_error: peak_p / scale - 1.0,
        points: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pt(step: i64, theta: f64, flux: f64, sigma: f64) -> SweepPoint {
        SweepPoint {
            step_index: step,
            azimuth_deg: 0.0,
            repeat_index: 0,
            theta_l_deg: theta,
            position_deg: theta,
            exposures_s: vec![],
            flux,
            sigma,
            valid_pixels: 1,
            roi: crate::instrument::camera::hdr::Roi {
                x: 0,
                y: 0,
                w: 1,
                h: 1,
            },
            frame_paths: vec![],
            map_path: None,
            moved_at: 0,
            captured_at: 0,
        }
    }

    #[test]
    fn measured_curve_averages_equal_angles() {
        let c = measured_curve(&[
            pt(0, -20.0, 10.0, 3.0),
            pt(2, -30.0, 1.0, 1.0),
            pt(1, -20.0, 14.0, 4.0),
        ]);
        assert_eq!(c.len(), 2);
        assert_eq!((c[0].theta_l_deg, c[0].flux, c[0].n), (-30.0, 1.0, 1));
        assert_eq!((c[1].flux, c[1].n), (12.0, 2));
        assert!((c[1].sigma - 2.5).abs() < 1e-12, "sqrt(9 + 16) / 2");
    }

    #[test]
    fn interpolation_is_linear_and_refuses_to_extrapolate() {
        let xs = [0.0, 1.0, 3.0];
        let ys = [0.0, 10.0, 30.0];
        assert_eq!(interpolate(&xs, &ys, 2.0), Some(20.0));
        assert_eq!(interpolate(&xs, &ys, 0.5), Some(5.0));
        assert_eq!(interpolate(&xs, &ys, 3.0), Some(30.0));
        assert_eq!(interpolate(&xs, &ys, 3.5), None);
    }

    #[test]
    fn scale_recovers_g_exactly_and_matches_the_normal_equation_with_noise() {
        let pred = [1.0, 2.0, 4.0, 8.0];
        let exact = Paired {
            theta_l_deg: vec![0.0, 1.0, 2.0, 3.0],
            measured: pred.iter().map(|p| 3.5 * p).collect(),
            sigma: vec![0.0; 4],
            predicted: pred.to_vec(),
        };
        assert!((fit_scale(&exact).unwrap() - 3.5).abs() < 1e-12);
        let a = agreement(&exact, 3.5).unwrap();
        assert!(a.nrmse.abs() < 1e-12 && a.peak_ratio_error.abs() < 1e-12);

        // Unweighted, m = [3, 7, 14, 29]: G = Σmp/Σp² = (3+14+56+232)/85 = 305/85.
        let noisy = Paired {
            measured: vec![3.0, 7.0, 14.0, 29.0],
            ..exact.clone()
        };
        let g = fit_scale(&noisy).unwrap();
        assert!((g - 305.0 / 85.0).abs() < 1e-12);
        let a = agreement(&noisy, g).unwrap();
        let resid: f64 = [3.0, 7.0, 14.0, 29.0]
            .iter()
            .zip(pred)
            .map(|(m, p)| (m - g * p).powi(2))
            .sum();
        assert!((a.nrmse - (resid / 4.0).sqrt() / 29.0).abs() < 1e-12);
        assert!((a.peak_ratio_error - (8.0 * g / 29.0 - 1.0)).abs() < 1e-12);

        // Weights: a point with a huge sigma barely counts.
        let weighted = Paired {
            measured: vec![3.0, 7.0, 14.0, 1e6],
            sigma: vec![1.0, 1.0, 1.0, 1e9],
            ..exact
        };
        assert!((fit_scale(&weighted).unwrap() - (3.0 + 14.0 + 56.0) / 21.0).abs() < 1e-3);
    }

    #[test]
    fn degenerate_comparisons_are_errors() {
        let one = Paired {
            theta_l_deg: vec![0.0],
            measured: vec![1.0],
            sigma: vec![0.0],
            predicted: vec![1.0],
        };
        assert_eq!(fit_scale(&one), Err(CompareError::TooFewPoints(1)));
        let zero = Paired {
            theta_l_deg: vec![0.0, 1.0],
            measured: vec![1.0, 2.0],
            sigma: vec![0.0; 2],
            predicted: vec![0.0; 2],
        };
        assert_eq!(fit_scale(&zero), Err(CompareError::ZeroPrediction));
    }
}
