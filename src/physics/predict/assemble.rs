//! Stage 5 of a prediction: the reflectance of Eq. 4.6 from the expected periodogram P̄.
//!
//! [`reflectance`] is the one place Eq. 4.6 is written; any route that produces P̄ per
//! (angle, sample azimuth) in a [`PBarTable`] gets its curves from [`curves`].

use super::report::AzimuthCurve;
use crate::physics::fresnel;
use crate::physics::geometry::InPlane;
use num_complex::Complex64;

/// `Φ = [(1 + l·v)/hz]² · (|F⊥|² + |F∥|²)/2 · P̄` (Eq. 4.6, G = 1): the reflected flux at the
/// in-plane geometry `g` for a surface of complex relative index `index` (n + iκ), in the
/// units of `p_bar` (um² for P̄ in um²). Fresnel at the angle of incidence on the mean plane.
pub(crate) fn reflectance(g: &InPlane, index: Complex64, p_bar: f64) -> f64 {
    g.geometric_factor() * fresnel::unpolarised(g.cos_incidence(), index) * p_bar
}

/// P̄ at one (angle, sample azimuth), um²: the diffuse and the coherent (specular) part.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct PBar {
    pub diffuse: f64,
    pub coherent: f64,
}

/// P̄ per predicted angle and sample azimuth, filled angle by angle (azimuths in request
/// order within each angle).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct PBarTable {
    azimuths: usize,
    values: Vec<PBar>,
}

impl PBarTable {
    pub fn new(angles: usize, azimuths: usize) -> PBarTable {
        PBarTable {
            azimuths,
            values: Vec::with_capacity(angles * azimuths),
        }
    }

    /// Appends the value of the next (angle, azimuth) in angle-major order.
    pub fn push(&mut self, p: PBar) {
        self.values.push(p);
    }

    pub fn get(&self, angle: usize, azimuth: usize) -> PBar {
        self.values[angle * self.azimuths + azimuth]
    }
}

/// Stage 5: one [`AzimuthCurve`] per sample azimuth, Φ per angle of `angles` by
/// [`reflectance`] of each part of P̄.
///
/// # Panics
/// If `p` does not hold a value for every (angle, azimuth).
pub(crate) fn curves(
    angles: &[InPlane],
    azimuths: &[f64],
    index: Complex64,
    p: &PBarTable,
) -> Vec<AzimuthCurve> {
    assert_eq!(
        p.values.len(),
        angles.len() * azimuths.len(),
        "P̄ table does not match the angles and azimuths"
    );
    let mut curves: Vec<AzimuthCurve> = azimuths
        .iter()
        .map(|&azimuth| AzimuthCurve {
            azimuth,
            intensity: Vec::with_capacity(angles.len()),
            diffuse: Vec::with_capacity(angles.len()),
            coherent: Vec::with_capacity(angles.len()),
            intensity_std: None,
        })
        .collect();
    for (gi, g) in angles.iter().enumerate() {
        for (ai, curve) in curves.iter_mut().enumerate() {
            let pb = p.get(gi, ai);
            let (d, c) = (
                reflectance(g, index, pb.diffuse),
                reflectance(g, index, pb.coherent),
            );
            curve.diffuse.push(d);
            curve.coherent.push(c);
            curve.intensity.push(d + c);
        }
    }
    curves
}
