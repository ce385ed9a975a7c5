//! What a prediction returns: [`Prediction`] (the curves, one [`AzimuthCurve`] per requested
//! azimuth) and its [`PredictionReport`] (profiles used, per-hz figures, sampling, warnings,
//! stage timings), and the CSV of the `gonio predict` contract ([`Prediction::write_csv`]).

use super::accuracy::{ErrorEstimate, LeftOut, Settings};
use super::request::Method;
use super::sampling::MpsdSampling;
use crate::physics::ProfileSet;
use crate::physics::microfacet::MicrofacetReport;
use crate::physics::mpsd::PhaseSampling;
use serde::Serialize;

/// One predicted curve: Φ(θl) at one sample azimuth, um² (G = 1).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AzimuthCurve {
    /// Sample azimuth φ, rad.
    pub azimuth: f64,
    /// diffuse + coherent.
    pub intensity: Vec<f64>,
    pub diffuse: Vec<f64>,
    pub coherent: Vec<f64>,
    /// Standard error of `intensity` (jackknife over blocks of lines), when it could be formed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub intensity_std: Option<Vec<f64>>,
}

/// Result of [`predict`](super::predict).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Prediction {
    /// The angles actually predicted (refused ones left out), rad.
    pub theta_l: Vec<f64>,
    /// One per requested azimuth, in request order.
    pub curves: Vec<AzimuthCurve>,
    pub report: PredictionReport,
}

/// Machine-readable account of a prediction (the `--report` JSON).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PredictionReport {
    pub method: Method,
    pub theta_v_deg: f64,
    pub wavelength_um: f64,
    /// [n, κ].
    pub index: [f64; 2],
    /// Side W of the Kirchhoff window (the longest scan), um.
    pub window_um: f64,
    /// True when a single profile azimuth was measured and the MACF was revolved.
    pub isotropic: bool,
    /// The circumferential scheme that joined the MACF slices, and why.
    pub interpolation: super::InterpolationReport,
    pub profiles: Vec<ProfilesUsed>,
    /// One entry per distinct hz, in increasing hz.
    pub hz: Vec<HzReport>,
    /// How the 1D MPSDs for those hz were obtained.
    pub mpsd_sampling: MpsdSampling,
    /// The discretisation actually used (knobs resolved against the data).
    pub settings: Option<Settings>,
    /// Estimated error, relative NRMSE (statistical and discretisation parts).
    pub error: ErrorEstimate,
    /// Each shortcut taken or term left out, with its estimated error and the time it saved.
    pub left_out: Vec<LeftOut>,
    /// What the microfacet route chose and measured (that route only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub microfacet: Option<MicrofacetReport>,
    pub warnings: Vec<String>,
    pub timings: StageTimings,
}

/// A profile set that entered the prediction.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProfilesUsed {
    pub label: String,
    pub batch: String,
    pub azimuth_deg: f64,
    pub lines: usize,
    pub points: usize,
    pub dx_um: f64,
    pub scan_length_um: f64,
}

/// Figures for one half-vector height.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct HzReport {
    pub hz: f64,
    /// The requested angles that map to this hz, degrees.
    pub theta_l_deg: Vec<f64>,
    /// Coherent fraction c = |E[m]|² used for the specular term (line-weighted over groups).
    pub coherent_fraction: f64,
    /// One per azimuth group.
    pub slices: Vec<SliceReport>,
}

/// Figures for one MACF slice (azimuth group) at one hz.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SliceReport {
    pub azimuth_deg: f64,
    pub lines: usize,
    /// Default bandlimit (support radius of the diffuse slice), um.
    pub bandlimit_um: f64,
    /// Plateau c subtracted (0 when not detected), with the tail statistics behind it.
    pub plateau: f64,
    pub tail_mean: f64,
    pub tail_std: f64,
    pub tail_drift: f64,
    /// Worst phase sampling over the group's sets.
    pub phase: PhaseSampling,
}

/// Wall time per stage, seconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StageTimings {
    pub geometry_s: f64,
    pub mpsd_s: f64,
    pub macf_s: f64,
    pub evaluate_s: f64,
    /// The error estimate (jackknife replicates, Richardson and bandlimit re-evaluations).
    pub error_s: f64,
    pub total_s: f64,
}

impl Prediction {
    /// Writes the CSV of the `gonio predict` contract: `theta_l_deg,intensity` for one azimuth,
    /// `theta_l_deg,intensity_az<DEG>,…` for several (`azimuth_labels_deg` as the user typed
    /// them; formatted from the azimuths when not given one per curve). When every curve has a
    /// standard error, `intensity_std` (`intensity_az<DEG>_std`) follows each intensity column;
    /// `components` adds `diffuse` and `coherent` columns after those.
    pub fn write_csv(
        &self,
        w: &mut impl std::io::Write,
        components: bool,
        azimuth_labels_deg: &[String],
    ) -> std::io::Result<()> {
        write_curves_csv(
            w,
            &self.theta_l,
            &self.curves,
            components,
            azimuth_labels_deg,
        )
    }
}

/// The CSV of the `gonio predict` contract for any route's curves (MACF, microfacet and
/// `kirchhoff2d` write the same columns); see [`Prediction::write_csv`].
pub(crate) fn write_curves_csv(
    w: &mut impl std::io::Write,
    theta_l: &[f64],
    curves: &[AzimuthCurve],
    components: bool,
    azimuth_labels_deg: &[String],
) -> std::io::Result<()> {
    let labels: Vec<String> = if azimuth_labels_deg.len() == curves.len() {
        azimuth_labels_deg.to_vec()
    } else {
        curves
            .iter()
            .map(|c| format_number(c.azimuth.to_degrees()))
            .collect()
    };
    let single = curves.len() == 1;
    let with_std = !curves.is_empty()
        && curves.iter().all(|c| {
            c.intensity_std
                .as_ref()
                .is_some_and(|s| s.len() == c.intensity.len())
        });
    let mut header = String::from("theta_l_deg");
    for label in &labels {
        let suffix = if single {
            String::new()
        } else {
            format!("_az{label}")
        };
        header.push_str(&format!(",intensity{suffix}"));
        if with_std {
            header.push_str(&format!(",intensity{suffix}_std"));
        }
        if components {
            header.push_str(&format!(",diffuse{suffix},coherent{suffix}"));
        }
    }
    writeln!(w, "{header}")?;
    for (i, t) in theta_l.iter().enumerate() {
        let mut row = format_number(t.to_degrees());
        for c in curves {
            row.push_str(&format!(",{:.8e}", c.intensity[i]));
            if let (true, Some(std)) = (with_std, &c.intensity_std) {
                row.push_str(&format!(",{:.8e}", std[i]));
            }
            if components {
                row.push_str(&format!(",{:.8e},{:.8e}", c.diffuse[i], c.coherent[i]));
            }
        }
        writeln!(w, "{row}")?;
    }
    Ok(())
}

/// Up to 6 decimals, trailing zeros dropped: `-59.5`, `10`, `24.6`.
pub(crate) fn format_number(v: f64) -> String {
    let s = format!("{:.6}", v);
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

impl From<&ProfileSet> for ProfilesUsed {
    fn from(s: &ProfileSet) -> Self {
        ProfilesUsed {
            label: s.label.clone(),
            batch: s.batch.clone(),
            azimuth_deg: s.azimuth.to_degrees(),
            lines: s.len(),
            points: s.points(),
            dx_um: s.dx(),
            scan_length_um: s.scan_length(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn csv_headers_follow_the_contract() {
        let curve = |a: f64| AzimuthCurve {
            azimuth: a,
            intensity: vec![3.0],
            diffuse: vec![1.0],
            coherent: vec![2.0],
            intensity_std: None,
        };
        let mut p = Prediction {
            theta_l: vec![-0.5_f64.to_radians()],
            curves: vec![curve(0.0)],
            report: PredictionReport::default(),
        };
        let mut out = Vec::new();
        p.write_csv(&mut out, false, &["0".into()]).unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "theta_l_deg,intensity\n-0.5,3.00000000e0\n"
        );
        p.curves.push(curve(FRAC_PI_2));
        let mut out = Vec::new();
        p.write_csv(&mut out, true, &["0".into(), "90".into()])
            .unwrap();
        let text = String::from_utf8(out).unwrap();
        assert_eq!(
            text.lines().next().unwrap(),
            "theta_l_deg,intensity_az0,diffuse_az0,coherent_az0,intensity_az90,diffuse_az90,coherent_az90"
        );
        for c in &mut p.curves {
            c.intensity_std = Some(vec![0.25]);
        }
        let mut out = Vec::new();
        p.write_csv(&mut out, false, &["0".into(), "90".into()])
            .unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "theta_l_deg,intensity_az0,intensity_az0_std,intensity_az90,intensity_az90_std\n-0.5,3.00000000e0,2.50000000e-1,3.00000000e0,2.50000000e-1\n"
        );
    }
}
