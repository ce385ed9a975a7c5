//! Stage 1 of a prediction: the in-plane geometry of every requested θl ([`geometry`]). Angles
//! with the light at or below the horizon or `hz < HZ_MIN` are refused with a warning; the
//! later stages work per distinct hz (θl and −θl share one), listed in [`Geometry::hz_values`].

use super::report::format_number;
use super::request::{HZ_MIN, PhysicsError, PredictRequest};
use crate::physics::geometry::InPlane;
use std::f64::consts::FRAC_PI_2;

/// The result of stage 1.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Geometry {
    /// The angles predicted (refused ones left out), in request order.
    pub angles: Vec<InPlane>,
    /// The distinct hz of those angles, in increasing order.
    pub hz_values: Vec<f64>,
}

impl Geometry {
    /// Position of `hz` (the hz of one of [`Geometry::angles`]) in [`Geometry::hz_values`].
    pub fn hz_index(&self, hz: f64) -> usize {
        self.hz_values.partition_point(|&h| h < hz)
    }

    /// The predicted θl that map to `hz`, degrees.
    pub fn theta_l_deg(&self, hz: f64) -> Vec<f64> {
        self.angles
            .iter()
            .filter(|g| g.half.hz == hz)
            .map(|g| g.theta_l.to_degrees())
            .collect()
    }
}

/// Stage 1: the geometry of every requested angle of a validated request; a warning names
/// the refused ones, and refusing all of them is an error.
pub(crate) fn geometry(
    req: &PredictRequest,
    warnings: &mut Vec<String>,
) -> Result<Geometry, PhysicsError> {
    let mut angles = Vec::new();
    let mut refused = Vec::new();
    for &t in &req.theta_l {
        let g = InPlane::new(req.theta_v, t);
        if t.abs() >= FRAC_PI_2 || g.half.hz < HZ_MIN {
            refused.push(format_number(t.to_degrees()));
        } else {
            angles.push(g);
        }
    }
    let refusal = (!refused.is_empty()).then(|| {
        format!(
            "refused {} angle(s) with the light at or below the horizon or hz < {HZ_MIN}: θl = {}°",
            refused.len(),
            refused.join("°, ")
        )
    });
    if angles.is_empty() {
        return Err(PhysicsError::NoUsableAngles(refusal.unwrap_or_default()));
    }
    warnings.extend(refusal);
    let mut hz_values: Vec<f64> = angles.iter().map(|g| g.half.hz).collect();
    hz_values.sort_by(f64::total_cmp);
    hz_values.dedup();
    Ok(Geometry { angles, hz_values })
}

/// Refuses the angles of `geometry` whose in-plane frequency |u| (rad/um, wavenumber `k`)
/// reaches the sampling limit π/`dx` of the analysed lines (um): beyond it the transform of
/// the sampled MACF is periodic in u and repeats the specular peak as a ghost. A warning names
/// them; refusing all of them is an error.
pub(crate) fn refuse_aliased(
    geometry: Geometry,
    k: f64,
    dx: f64,
    warnings: &mut Vec<String>,
) -> Result<Geometry, PhysicsError> {
    let limit = std::f64::consts::PI / dx;
    let (kept, refused): (Vec<InPlane>, Vec<InPlane>) = geometry
        .angles
        .into_iter()
        .partition(|g| g.frequency(k).abs() < limit);
    if refused.is_empty() {
        return Ok(Geometry {
            angles: kept,
            hz_values: geometry.hz_values,
        });
    }
    let message = format!(
        "refused {} angle(s) beyond the sampling limit |u| < π/dx = {limit:.3} rad/um of the analysed spacing {dx:.4} um (their transform would alias: a ghost of the specular peak): θl = {}°",
        refused.len(),
        refused
            .iter()
            .map(|g| format_number(g.theta_l.to_degrees()))
            .collect::<Vec<_>>()
            .join("°, ")
    );
    if kept.is_empty() {
        return Err(PhysicsError::NoUsableAngles(message));
    }
    warnings.push(message);
    let mut hz_values: Vec<f64> = kept.iter().map(|g| g.half.hz).collect();
    hz_values.sort_by(f64::total_cmp);
    hz_values.dedup();
    Ok(Geometry {
        angles: kept,
        hz_values,
    })
}
