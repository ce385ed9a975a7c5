//! In-plane reflectance prediction (thesis ch. 8, PHYSICS.md §2–4).
//!
//! [`predict`] takes [`ProfileSet`]s and a [`PredictRequest`], validates the request and
//! dispatches on its [`Method`] (the one `match` on the method); every route returns a
//! [`Prediction`]. The MACF route ([`predict_macf`]) runs five stages, one function each,
//! handing small structs from one to the next:
//!
//! 1. *Geometry* ([`angles::geometry`] → [`angles::Geometry`]): per requested θl the half
//!    vector (hz, u = 2k h_x); angles with the light at or below the horizon or `hz < HZ_MIN`
//!    are refused with a warning. Only the distinct hz values are processed further (θl and
//!    −θl share one).
//! 2. *MPSD* ([`sampling::set_spectra`] → [`sampling::Spectra`], using [`super::mpsd`]): for
//!    every (set, hz) the 1D MPSD and its raw autocorrelation sums, in parallel (rayon), one
//!    FFT plan per length; at Chebyshev nodes in q = 2k hz and interpolated when that needs
//!    fewer transforms under a proven error bound.
//! 3. *MACF* ([`slices::macf_slices`] → [`slices::MacfSlices`], using [`super::macf`]): per
//!    azimuth group ([`slices::group_by_azimuth`]: sets whose azimuths agree modulo π) and hz,
//!    the pooled unbiased MACF, its coherent plateau c and default bandlimit, giving one
//!    diffuse slice; the slices of all groups form the 2D diffuse MACF.
//! 4. *Evaluation* ([`evaluate::evaluate`] → [`assemble::PBarTable`]): per (hz, sample
//!    azimuth φ) the projection `prj_φ(Λ_W R_diffuse)`, then its 1D Fourier transform at each u
//!    of that hz (Eq. 8.21): `P̄(u ê_φ)` in um², the expected periodogram of the W × W
//!    Kirchhoff window; the coherent part `c W² sinc²(u_x W/2) sinc²(u_y W/2)`.
//! 5. *Reflectance* ([`assemble::curves`], each value by [`assemble::reflectance`]):
//!    `Φ = [(1 + l·v)/hz]² · (|F⊥|² + |F∥|²)/2 · P̄` (Eq. 4.6, G = 1), in um².
//!
//! Request types and validation live in [`request`], the result and its [`PredictionReport`]
//! (profiles used, bandlimits, plateaus and phase sampling per hz, warnings and wall time per
//! stage) in [`report`]. CPU-heavy and synchronous: call from a worker thread.

pub(crate) mod angles;
pub(crate) mod anisotropy;
pub(crate) mod assemble;
pub(crate) mod evaluate;
pub(crate) mod report;
pub(crate) mod request;
pub(crate) mod sampling;
pub(crate) mod slices;

pub use anisotropy::InterpolationReport;
pub use report::{
    AzimuthCurve, HzReport, Prediction, PredictionReport, ProfilesUsed, SliceReport, StageTimings,
};
pub use request::{HZ_MIN, Method, PhysicsError, PredictRequest};
pub use sampling::MpsdSampling;

use super::ProfileSet;
use std::f64::consts::TAU;
use std::time::Instant;

/// Predicts Φ(θl) for every requested sample azimuth (see the module docs for the flow).
pub fn predict(sets: &[ProfileSet], req: &PredictRequest) -> Result<Prediction, PhysicsError> {
    request::validate(req)?;
    if sets.is_empty() {
        return Err(PhysicsError::NoProfiles);
    }
    match req.method {
        Method::Macf => predict_macf(sets, req, true),
    }
}

/// The MACF route (thesis ch. 8) for a validated request and at least one set; the five
/// stages of the module doc. `allow_interpolation: false` forces per-hz line transforms.
pub(crate) fn predict_macf(
    sets: &[ProfileSet],
    req: &PredictRequest,
    allow_interpolation: bool,
) -> Result<Prediction, PhysicsError> {
    let t_start = Instant::now();
    let k = TAU / req.wavelength;
    let groups = slices::group_by_azimuth(sets)?;
    let window = sets.iter().map(ProfileSet::scan_length).fold(0.0, f64::max);
    let mut warnings = Vec::new();

    // 1. Geometry; refuse meaningless angles.
    let geometry = angles::geometry(req, &mut warnings)?;
    slices::few_lines_warnings(sets, &mut warnings);
    let t_geometry = t_start.elapsed().as_secs_f64();

    // 2. MPSD per (set, hz), both cores: directly, or at Chebyshev nodes in hz and
    //    interpolated when that needs fewer transforms for the same answer.
    let t0 = Instant::now();
    let spectra = sampling::set_spectra(sets, k, &geometry.hz_values, allow_interpolation);
    let t_mpsd = t0.elapsed().as_secs_f64();

    // 3. MACF slices per (hz, group).
    let t0 = Instant::now();
    let macf = slices::macf_slices(sets, &groups, &geometry, &spectra, req.interpolation)?;
    slices::phase_warnings(&macf.hz_reports, &mut warnings);
    anisotropy::direction_warnings(&groups, &req.azimuths, &macf, &mut warnings);
    let interpolation = anisotropy::interpolation_report(req.interpolation, &groups, &macf.macfs);
    let t_macf = t0.elapsed().as_secs_f64();

    // 4. Evaluate per (hz, φ): projection, then its Fourier transform at each u of that hz;
    // 5. Eq. 4.6 per (θl, φ).
    let t0 = Instant::now();
    let p_bar = evaluate::evaluate(&geometry, &macf, &req.azimuths, k, window, &mut warnings);
    let curves = assemble::curves(&geometry.angles, &req.azimuths, req.index, &p_bar);
    let t_evaluate = t0.elapsed().as_secs_f64();

    let report = PredictionReport {
        method: req.method,
        theta_v_deg: req.theta_v.to_degrees(),
        wavelength_um: req.wavelength,
        index: [req.index.re, req.index.im],
        window_um: window,
        isotropic: groups.len() == 1,
        interpolation,
        profiles: sets.iter().map(ProfilesUsed::from).collect(),
        hz: macf.hz_reports,
        mpsd_sampling: spectra.sampling,
        warnings,
        timings: StageTimings {
            geometry_s: t_geometry,
            mpsd_s: t_mpsd,
            macf_s: t_macf,
            evaluate_s: t_evaluate,
            total_s: t_start.elapsed().as_secs_f64(),
        },
    };
    Ok(Prediction {
        theta_l: geometry.angles.iter().map(|g| g.theta_l).collect(),
        curves,
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::fresnel;
    use crate::physics::geometry::InPlane;
    use crate::physics::{synth, truth};
    use num_complex::Complex64;

    /// A MACF request at θv = 24.6°, λ = 0.5 um, aluminium-like index, azimuth 0.
    pub(super) fn request(theta_l_deg: &[f64]) -> PredictRequest {
        PredictRequest {
            method: Method::Macf,
            theta_v: 24.6_f64.to_radians(),
            theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
            wavelength: 0.5,
            index: Complex64::new(0.8126, 6.0481),
            azimuths: vec![0.0],
            interpolation: crate::physics::macf::Interpolation::Auto,
        }
    }

    #[test]
    fn a_flat_mirror_is_all_coherent() {
        let lines = vec![vec![0.25; 256]; 4];
        let set = ProfileSet::new("flat", 0.0, "b", 0.05, &lines).unwrap();
        let req = request(&[-24.6, -24.0, -10.0]);
        let p = predict(&[set], &req).unwrap();
        let c = &p.curves[0];
        assert!(
            p.report
                .hz
                .iter()
                .all(|h| (h.coherent_fraction - 1.0).abs() < 1e-12)
        );
        // At specular: [(1 + l·v)/hz]² F W² with c = 1.
        let g = InPlane::new(req.theta_v, req.theta_l[0]);
        let want = g.geometric_factor()
            * fresnel::unpolarised(g.cos_incidence(), req.index)
            * (256.0 * 0.05_f64).powi(2);
        assert!(
            (c.coherent[0] / want - 1.0).abs() < 1e-9,
            "{} vs {want}",
            c.coherent[0]
        );
        assert!(c.diffuse.iter().all(|d| d.abs() < 1e-9 * want));
        assert!(c.intensity.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn refuses_grazing_angles_and_bad_requests() {
        let lines = synth::gaussian_profiles(0.05, 1.0, 4, 256, 10.0, 1);
        let set = ProfileSet::new("s", 0.0, "b", 10.0 / 256.0, &lines).unwrap();
        let p = predict(std::slice::from_ref(&set), &request(&[-90.0, -30.0, 95.0])).unwrap();
        assert_eq!(p.theta_l.len(), 1);
        assert!(
            p.report
                .warnings
                .iter()
                .any(|w| w.contains("refused 2 angle"))
        );
        assert!(matches!(
            predict(std::slice::from_ref(&set), &request(&[90.0])),
            Err(PhysicsError::NoUsableAngles(_))
        ));
        let mut req = request(&[0.0]);
        req.wavelength = -1.0;
        assert!(matches!(
            predict(std::slice::from_ref(&set), &req),
            Err(PhysicsError::BadRequest {
                field: "wavelength",
                ..
            })
        ));
        let mut req = request(&[0.0]);
        req.theta_l.push(f64::NAN);
        assert!(matches!(
            predict(std::slice::from_ref(&set), &req),
            Err(PhysicsError::BadRequest {
                field: "theta_l",
                ..
            })
        ));
        assert!(matches!(
            predict(&[], &request(&[0.0])),
            Err(PhysicsError::NoProfiles)
        ));
        let other = ProfileSet::new("t", 0.0, "b", 0.5, &lines).unwrap();
        let err = predict(&[set, other], &request(&[0.0])).unwrap_err();
        assert!(
            err.to_string().contains("share the sample spacing"),
            "{err}"
        );
    }

    #[test]
    fn small_rough_case_agrees_with_the_series() {
        // A cheap version of the integration test: 256 lines, 2048 points over 40 um.
        let (sigma, t) = (0.25, 1.5);
        let (points, length) = (2048, 40.0);
        let lines = synth::gaussian_profiles(sigma, t, 256, points, length, 11);
        let set = ProfileSet::new("g", 0.0, "b", length / points as f64, &lines).unwrap();
        let deg: Vec<f64> = (0..=70).map(|i| -60.0 + i as f64).collect();
        let req = request(&deg);
        let p = predict(&[set], &req).unwrap();
        let truth: Vec<f64> = p
            .theta_l
            .iter()
            .map(|&tl| truth::beckmann_flux(sigma, t, req.theta_v, tl, 0.5, req.index, length))
            .collect();
        let peak = truth.iter().cloned().fold(0.0, f64::max);
        let got = &p.curves[0].intensity;
        let rms = (got
            .iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            / truth.len() as f64)
            .sqrt();
        eprintln!("small rough case: NRMSE {:.4}", rms / peak);
        assert!(rms / peak < 0.05, "NRMSE {}", rms / peak);
    }
}
