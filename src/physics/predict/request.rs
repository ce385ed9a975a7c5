//! What a prediction is asked for ([`PredictRequest`], [`Method`]), its validation, and why one
//! cannot be made ([`PhysicsError`]). Angles in rad, wavelength in um.

use super::accuracy::Accuracy;
use crate::physics::ProfileError;
use crate::physics::macf::Interpolation;
use crate::physics::material::MaterialError;
use crate::physics::microfacet::{self, MicrofacetError};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};
use std::f64::consts::FRAC_PI_2;
use thiserror::Error;

/// Smallest half-vector height predicted: below it `1/hz²` and the Kirchhoff approximation
/// itself (grazing light and view) make the number meaningless.
pub const HZ_MIN: f64 = 0.05;

/// Largest |n + iκ| accepted: far beyond any material (metals in the far infrared reach ~100),
/// far below where `m²` in the Fresnel coefficients overflows (|m| ~ 1e154).
pub const MAX_INDEX: f64 = 1e4;

/// Prediction method.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Modulated autocorrelation with circumferential interpolation (thesis ch. 8).
    #[default]
    Macf,
    /// Shaped microfacets fitted by dictionary least squares (thesis ch. 6–7).
    Microfacet,
    /// Stam's formula straight from 2D height maps (thesis Eq. 3.28): `physics::kirchhoff2d`,
    /// which takes heightfields, not profile sets, so [`predict`](super::predict) refuses it.
    Kirchhoff2d,
}

/// What to predict. Angles in rad, wavelength in um.
#[derive(Clone, Debug, PartialEq)]
pub struct PredictRequest {
    pub method: Method,
    /// Camera polar angle θv, rad.
    pub theta_v: f64,
    /// Light polar angles θl, rad (negative: on the other side of the normal from the camera).
    pub theta_l: Vec<f64>,
    /// Wavelength λ, um.
    pub wavelength: f64,
    /// Complex relative index n + iκ.
    pub index: Complex64,
    /// Sample azimuths φ of the plane of incidence, rad; one curve each.
    pub azimuths: Vec<f64>,
    /// How the 2D MACF is interpolated between measured profile directions.
    pub interpolation: Interpolation,
    /// Discretisation knobs (default: automatic; [`Accuracy::exact`]: every shortcut off).
    pub accuracy: Accuracy,
    /// Knobs of the microfacet route (ignored by the others).
    pub microfacet: microfacet::Params,
}

/// Why a prediction cannot be made.
#[derive(Debug, Error)]
pub enum PhysicsError {
    #[error("no profiles given")]
    NoProfiles,
    #[error("invalid request: {field} {why}")]
    BadRequest { field: &'static str, why: String },
    #[error(
        "profiles along the same azimuth {azimuth_deg}° must share the sample spacing: {first} has dx = {first_dx} um, {other} has dx = {other_dx} um"
    )]
    MixedSpacing {
        azimuth_deg: f64,
        first: String,
        first_dx: f64,
        other: String,
        other_dx: f64,
    },
    #[error(
        "scan window too short for the surface: along azimuth {azimuth_deg}° at θl = {theta_l_deg:.2}° (hz = {hz:.4}) the MACF still decays at half the scan length ({half_window_um:.3} um); longer scans are needed"
    )]
    WindowTooShort {
        azimuth_deg: f64,
        theta_l_deg: f64,
        hz: f64,
        half_window_um: f64,
    },
    #[error("no requested angle can be predicted: {0}")]
    NoUsableAngles(String),
    #[error(transparent)]
    Profile(#[from] ProfileError),
    #[error(transparent)]
    Material(#[from] MaterialError),
    #[error(transparent)]
    Microfacet(#[from] MicrofacetError),
    /// The caller's [`super::Progress::cancelled`] said stop.
    #[error("cancelled")]
    Cancelled,
}

/// Checks the request's numbers before any work: every route relies on them being finite and
/// in range.
pub(crate) fn validate(req: &PredictRequest) -> Result<(), PhysicsError> {
    let bad = |field, why: String| Err(PhysicsError::BadRequest { field, why });
    if !(req.wavelength.is_finite() && req.wavelength > 0.0) {
        return bad(
            "wavelength",
            format!("must be a positive number of um, got {}", req.wavelength),
        );
    }
    if !(req.theta_v.is_finite() && req.theta_v.abs() < FRAC_PI_2) {
        return bad(
            "theta_v",
            format!(
                "must lie strictly between -90° and 90°, got {}°",
                req.theta_v.to_degrees()
            ),
        );
    }
    if !(req.index.re.is_finite()
        && req.index.im.is_finite()
        && req.index.re > 0.0
        && req.index.im >= 0.0)
    {
        return bad(
            "index",
            format!("must be n + iκ with n > 0, κ ≥ 0, got {}", req.index),
        );
    }
    if req.index.norm() > MAX_INDEX {
        return bad(
            "index",
            format!(
                "|n + iκ| = {:.3e} is beyond {MAX_INDEX:e}: no material comes near (metals in the far infrared reach ~100), and the Fresnel formula would overflow",
                req.index.norm()
            ),
        );
    }
    if req.theta_l.is_empty() {
        return bad("theta_l", "is empty".into());
    }
    if let Some(t) = req.theta_l.iter().find(|t| !t.is_finite()) {
        return bad("theta_l", format!("contains {t}"));
    }
    if req.azimuths.is_empty() {
        return bad(
            "azimuths",
            "is empty (give at least one sample azimuth)".into(),
        );
    }
    if let Some(a) = req.azimuths.iter().find(|a| !a.is_finite()) {
        return bad("azimuths", format!("contains {a}"));
    }
    if req.method == Method::Microfacet {
        req.microfacet.validate(req.wavelength)?;
    }
    req.accuracy.validate()
}
