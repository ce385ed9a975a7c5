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
