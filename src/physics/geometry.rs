//! Illumination and viewing geometry (PHYSICS.md §1, thesis §3.2.4).
//!
//! Directions are unit vectors from the sample towards the light (`l`) and the camera (`v`), in
//! the frame of the plane of incidence: x along the plane, z the macroscopic normal. The half
//! vector `h = (l + v)/2` is *not* normalised; its height `hz` sets the phase scale of the
//! modulation function and its in-plane part gives the frequency `u = 2k h_xy` (rad/um) at which
//! the MPSD is read. The sample azimuth `φ` rotates that frequency into sample coordinates.

/// A 3-vector (x, y, z).
pub type Vec3 = [f64; 3];

/// Unit direction with polar angle `theta` from the normal and azimuth `azimuth` (both rad).
pub fn direction(theta: f64, azimuth: f64) -> Vec3 {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = azimuth.sin_cos();
    [st * ca, st * sa, ct]
}

/// Dot product.
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The half vector `h = (l + v)/2` of two unit directions.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HalfVector {
    /// z component (dimensionless, ≤ 1).
    pub hz: f64,
    /// xy part, in the frame the directions were given in.
    pub hxy: [f64; 2],
}

impl HalfVector {
    /// Half vector of light direction `l` and view direction `v` (unit vectors).
    pub fn new(l: Vec3, v: Vec3) -> Self {
        HalfVector {
            hz: (l[2] + v[2]) / 2.0,
            hxy: [(l[0] + v[0]) / 2.0, (l[1] + v[1]) / 2.0],
        }
    }

    /// Frequency `u = 2k h_xy` at which the MPSD is read, rad/um (Eq. 3.28); `k = 2π/λ`.
    pub fn frequency(&self, wavenumber: f64) -> [f64; 2] {
        [
            2.0 * wavenumber * self.hxy[0],
            2.0 * wavenumber * self.hxy[1],
        ]
    }
}

/// One angle of the in-plane gonioreflectometer sweep (thesis §5.2): the camera fixed at `θv`,
/// the light at `θl`, both in the plane of incidence (x z).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InPlane {
    pub theta_l: f64,
    pub theta_v: f64,
    /// Light direction `l = (sin θl, 0, cos θl)`.
    pub l: Vec3,
    /// View direction `v = (sin θv, 0, cos θv)`.
    pub v: Vec3,
    pub half: HalfVector,
}

impl InPlane {
    pub fn new(theta_v: f64, theta_l: f64) -> Self {
        let l = direction(theta_l, 0.0);
        let v = direction(theta_v, 0.0);
        InPlane {
            theta_l,
            theta_v,
            l,
            v,
            half: HalfVector::new(l, v),
        }
    }

    /// Geometric factor `[(1 + l·v)/hz]²` of Eq. 4.6 (dimensionless).
    pub fn geometric_factor(&self) -> f64 {
        let g = (1.0 + dot(self.l, self.v)) / self.half.hz;
        g * g
    }

    /// Signed frequency along the plane of incidence, `u = 2k h_x`, rad/um.
    pub fn frequency(&self, wavenumber: f64) -> f64 {
        2.0 * wavenumber * self.half.hxy[0]
    }

    /// Cosine of the angle between `l` and the mean normal, the Fresnel angle (Eq. 3.16).
    pub fn cos_incidence(&self) -> f64 {
        self.l[2]
    }
}

/// Rotates an in-plane frequency `u` (along the plane of incidence) into sample coordinates
/// when the plane of incidence lies at sample azimuth `phi` (rad): `u (cos φ, sin φ)`.
pub fn on_sample(u: f64, phi: f64) -> [f64; 2] {
    let (s, c) = phi.sin_cos();
    [u * c, u * s]
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn specular_direction_has_no_in_plane_frequency() {
        let tv = 24.6_f64.to_radians();
        let g = InPlane::new(tv, -tv);
        assert!(g.half.hxy[0].abs() < 1e-15);
        assert!((g.half.hz - tv.cos()).abs() < 1e-15);
        // At specular l·v = cos 2θv, so (1 + l·v)/hz = 2 cos²θv / cos θv = 2 cos θv.
        assert!((g.geometric_factor() - (2.0 * tv.cos()).powi(2)).abs() < 1e-12);
    }

    #[test]
    fn frequency_scales_with_wavenumber_and_rotates_with_azimuth() {
        let g = InPlane::new(0.3, 0.5);
        let k = 2.0 * PI / 0.5;
        let u = g.frequency(k);
        assert!((u - 2.0 * k * (0.5_f64.sin() + 0.3_f64.sin()) / 2.0).abs() < 1e-12);
        let [ux, uy] = on_sample(u, PI / 2.0);
        assert!(ux.abs() < 1e-12 && (uy - u).abs() < 1e-12);
    }

    #[test]
    fn general_half_vector_matches_in_plane() {
        let g = InPlane::new(0.2, -0.7);
        let h = HalfVector::new(direction(-0.7, 0.0), direction(0.2, 0.0));
        assert!((h.hz - g.half.hz).abs() < 1e-15 && (h.hxy[0] - g.half.hxy[0]).abs() < 1e-15);
        // Out of plane: azimuth π/2 puts the frequency on y.
        let h = HalfVector::new(direction(0.4, PI / 2.0), direction(0.4, PI / 2.0));
        assert!(h.hxy[0].abs() < 1e-15 && (h.hxy[1] - 0.4_f64.sin()).abs() < 1e-15);
    }
}
