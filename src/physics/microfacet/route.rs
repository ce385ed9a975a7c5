//! The microfacet route of [`crate::physics::predict`] (`Method::Microfacet`): the same
//! request and [`Prediction`] contract as the MACF route, with P̄ from the fitted facet model.
//!
//! Flow: stage 1 of the MACF route (geometry, refused angles) → [`super::fit`] over the hz
//! span the predicted angles need → per (angle, sample azimuth φ) the diffuse
//! `P̄(u ê_φ) = Σ c_jkl Ψ_jkl^hz(u ê_φ)` ([`super::Model::diffuse`], um²) and the coherent
//! `c(hz) W² sinc²(u_x W/2) sinc²(u_y W/2)` with c from the fit's [`super::CoherentCurve`] →
//! Eq. 4.6 by the shared [`assemble`] stage. Negative diffuse values (the coefficients may be
//! negative, §7.1) are set to 0 with a warning, as the MACF route does.

use super::MicrofacetReport;
use crate::physics::ProfileSet;
use crate::physics::geometry::on_sample;
use crate::physics::predict::angles;
use crate::physics::predict::assemble::{self, PBar, PBarTable};
use crate::physics::predict::{
    HzReport, MpsdSampling, PhysicsError, PredictRequest, Prediction, PredictionReport,
    ProfilesUsed, StageTimings,
};
use crate::physics::truth::sinc;
use std::f64::consts::TAU;
use std::time::Instant;

/// Predicts Φ(θl) per sample azimuth by the microfacet route, for a validated request and at
/// least one set.
pub(crate) fn predict(
    sets: &[ProfileSet],
    req: &PredictRequest,
) -> Result<Prediction, PhysicsError> {
    let t_start = Instant::now();
    let k = TAU / req.wavelength;
    let window = sets.iter().map(ProfileSet::scan_length).fold(0.0, f64::max);
    let mut warnings = Vec::new();
    let geometry = angles::geometry(req, &mut warnings)?;
    let t_geometry = t_start.elapsed().as_secs_f64();

    let lo = geometry.hz_values[0];
    let hi = geometry.hz_values[geometry.hz_values.len() - 1];
    let fitted = super::fit(sets, req.wavelength, lo, hi, &req.microfacet)?;
    warnings.extend(fitted.warnings.iter().cloned());

    let t0 = Instant::now();
    let mut table = PBarTable::new(geometry.angles.len(), req.azimuths.len());
    let (mut clamped, mut most_negative) = (0usize, 0.0_f64);
    for g in &geometry.angles {
        let u = g.frequency(k);
        let c = fitted.coherent.at(g.half.hz);
        for &azimuth in &req.azimuths {
            let uv = on_sample(u, azimuth);
            let mut diffuse = fitted.model.diffuse(g.half.hz, uv);
            if diffuse < 0.0 {
                clamped += 1;
                most_negative = most_negative.min(diffuse);
                diffuse = 0.0;
            }
            let coherent = c
                * window
                * window
                * sinc(uv[0] * window / 2.0).powi(2)
                * sinc(uv[1] * window / 2.0).powi(2);
            table.push(PBar { diffuse, coherent });
        }
    }
    if clamped > 0 {
        warnings.push(format!(
            "set {clamped} negative diffuse P̄ value(s) of the facet model to 0 (most negative {most_negative:.3e} um²)"
        ));
    }
    let curves = assemble::curves(&geometry.angles, &req.azimuths, req.index, &table);
    let t_evaluate = t0.elapsed().as_secs_f64();

    let report: MicrofacetReport = fitted.report;
    let hz = geometry
        .hz_values
        .iter()
        .map(|&h| HzReport {
            hz: h,
            theta_l_deg: geometry.theta_l_deg(h),
            coherent_fraction: fitted.coherent.at(h),
            slices: Vec::new(),
        })
        .collect();
    let mut azimuths: Vec<f64> = sets
        .iter()
        .map(|s| s.azimuth.rem_euclid(std::f64::consts::PI))
        .collect();
    azimuths.sort_by(f64::total_cmp);
    azimuths.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    let timings = StageTimings {
        geometry_s: t_geometry,
        mpsd_s: report.timings.inputs_s,
        macf_s: report.timings.total_s - report.timings.inputs_s,
        evaluate_s: t_evaluate,
        total_s: t_start.elapsed().as_secs_f64(),
        ..StageTimings::default()
    };
    let report = PredictionReport {
        method: req.method,
        theta_v_deg: req.theta_v.to_degrees(),
        wavelength_um: req.wavelength,
        index: [req.index.re, req.index.im],
        window_um: window,
        isotropic: azimuths.len() == 1,
        profiles: sets.iter().map(ProfilesUsed::from).collect(),
        hz,
        mpsd_sampling: MpsdSampling {
            scheme: "direct".into(),
            transforms_per_set: report.fit_hz.len(),
            macf_error_bound: 0.0,
        },
        microfacet: Some(report),
        warnings,
        timings,
        // The MACF route's discretisation settings and error estimate do not apply here.
        ..PredictionReport::default()
    };
    Ok(Prediction {
        theta_l: geometry.angles.iter().map(|g| g.theta_l).collect(),
        curves,
        report,
    })
}
