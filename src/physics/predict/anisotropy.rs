//! Anisotropy in the MACF route: which circumferential scheme joined the slices and why
//! ([`InterpolationReport`], [`interpolation_report`]), and the warnings the measured
//! directions call for ([`direction_warnings`]):
//!
//! - a sample azimuth whose P̄ depends on the MACF in directions no profile was measured near:
//!   P̄(u ê_φ) is the transform of the projection of R across φ (Eq. 8.21), governed by R along
//!   φ (the width of the lobe) and along φ + 90° (the projection), so either lying more than 45°
//!   from every measured direction means the interpolation is extrapolating there;
//! - a single measured direction whose MACF has an imaginary part above its noise: `Im r ≠ 0`
//!   means height differences are not symmetric along the lines (tilted facets, ripples), so
//!   the surface is not isotropic, and revolving `Re r` drops that part.

use super::report::format_number;
use super::slices::{Group, MacfSlices};
use crate::physics::macf::{Interpolation, Macf2d, Scheme};
use serde::Serialize;
use std::f64::consts::{FRAC_PI_2, PI};

/// Which scheme joined the MACF slices, and why (the report's `interpolation`).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct InterpolationReport {
    /// What the request asked for.
    pub requested: Interpolation,
    /// "isotropic", "linear" or "elliptic"; "mixed" when it differed between hz values.
    pub used: String,
    /// Why, from the MACF of the first hz (and how many hz differed).
    pub reason: String,
    /// The measured profile directions, degrees in [0, 180).
    pub directions_deg: Vec<f64>,
}

/// The report of the schemes the per-hz MACFs used.
pub(crate) fn interpolation_report(
    requested: Interpolation,
    groups: &[Group],
    macfs: &[Macf2d],
) -> InterpolationReport {
    let directions_deg = groups.iter().map(|g| g.beta.to_degrees()).collect();
    let Some(first) = macfs.first() else {
        return InterpolationReport {
            requested,
            directions_deg,
            ..InterpolationReport::default()
        };
    };
    let others: Vec<Scheme> = macfs
        .iter()
        .map(Macf2d::scheme)
        .filter(|&s| s != first.scheme())
        .collect();
    let (used, reason) = if others.is_empty() {
        (
            first.scheme().name().to_string(),
            first.reason().to_string(),
        )
    } else {
        (
            "mixed".to_string(),
            format!(
                "{} at the first hz; {} of {} hz used {}",
                first.reason(),
                others.len(),
                macfs.len(),
                others[0].name()
            ),
        )
    };
    InterpolationReport {
        requested,
        used,
        reason,
        directions_deg,
    }
}

/// A direction farther than this from every measured one (rad) is not constrained by them.
const UNCONSTRAINED: f64 = PI / 4.0;
/// The imaginary part of a single direction's MACF counts when it exceeds this share of
/// |r(0) − c| and this many times the scatter of the MACF tail (its noise).
const IMAGINARY_SHARE: f64 = 0.05;
const IMAGINARY_SIGMAS: f64 = 5.0;

/// Angular distance (rad, modulo π) from `theta` to the nearest of `betas`.
fn nearest(betas: &[f64], theta: f64) -> f64 {
    betas
        .iter()
        .map(|b| {
            let d = (theta - b).rem_euclid(PI);
            d.min(PI - d)
        })
        .fold(f64::INFINITY, f64::min)
}

/// The warnings of the module docs, for sample azimuths `azimuths` (rad).
pub(crate) fn direction_warnings(
    groups: &[Group],
    azimuths: &[f64],
    macf: &MacfSlices,
    warnings: &mut Vec<String>,
) {
    let betas: Vec<f64> = groups.iter().map(|g| g.beta).collect();
    let measured = betas
        .iter()
        .map(|b| format!("{}°", format_number(b.to_degrees())))
        .collect::<Vec<_>>()
        .join(", ");
    if betas.len() > 1 {
        let scheme = macf.macfs.first().map_or("linear", |m| m.scheme().name());
        for &phi in azimuths {
            let (worst, at) = [phi, phi + FRAC_PI_2]
                .into_iter()
                .map(|t| (nearest(&betas, t), t))
                .fold((0.0, phi), |a, b| if b.0 > a.0 { b } else { a });
            if worst > UNCONSTRAINED + 1e-9 {
                warnings.push(format!(
                    "sample azimuth {}°: P̄ there depends on the MACF along {}°, {}° from the nearest measured profile direction ({measured}); the {scheme} interpolation extrapolates it — add profiles along a direction near {}°",
                    format_number(phi.to_degrees()),
                    format_number(at.rem_euclid(PI).to_degrees()),
                    format_number(worst.to_degrees()),
                    format_number(at.rem_euclid(PI).to_degrees()),
                ));
            }
        }
        return;
    }
    // One direction: look for an imaginary part above the noise, at any hz.
    let mut worst: Option<(f64, f64, f64)> = None; // (share of r(0), hz, noise share)
    for (m, h) in macf.macfs.iter().zip(&macf.hz_reports) {
        let Some(slice) = m.slices().first() else {
            continue;
        };
        let values = slice.values();
        let m0 = values.first().map_or(0.0, |v| v.norm());
        if m0 <= 0.0 {
            continue;
        }
        let imag = values.iter().map(|v| v.im.abs()).fold(0.0, f64::max);
        let noise = h.slices.first().map_or(0.0, |s| s.tail_std);
        if imag > IMAGINARY_SHARE * m0
            && imag > IMAGINARY_SIGMAS * noise
            && worst.is_none_or(|w| imag / m0 > w.0)
        {
            worst = Some((imag / m0, h.hz, noise / m0));
        }
    }
    if let Some((share, hz, noise)) = worst {
        warnings.push(format!(
            "one profile direction ({measured}) was measured and the surface is taken as isotropic, but its MACF has an imaginary part of up to {:.1} % of r(0) (hz = {hz:.4}; noise ~{:.2} %): height differences are not symmetric along the lines, so the surface is anisotropic and revolving Re r drops that part — measure a second direction",
            100.0 * share,
            100.0 * noise
        ));
    }
}
