//! Fresnel reflection coefficients for a complex relative index `m = n + iκ` (thesis Eq. 3.16).
//!
//! `F⊥(θ) = (cos θ − √(m² − sin²θ)) / (cos θ + √(m² − sin²θ))`,
//! `F∥(θ) = −(m² cos θ − √(m² − sin²θ)) / (m² cos θ + √(m² − sin²θ))`,
//! with θ the angle between the incident direction and the mean normal. The root is the branch
//! with non-negative imaginary part (the transmitted wave decays into the metal); for real
//! `m < 1` beyond the critical angle that is the evanescent branch, giving |F| = 1.

use num_complex::Complex64;

/// Complex coefficients `(F⊥, F∥)` at incidence angle with cosine `cos_theta` (0 ≤ cos θ ≤ 1).
pub fn coefficients(cos_theta: f64, m: Complex64) -> (Complex64, Complex64) {
    let c = cos_theta;
    let s2 = (1.0 - c * c).max(0.0);
    let m2 = m * m;
    let mut w = m2 - s2;
    // A negative real w with a signed zero imaginary part would pick the root -i√|w|.
    if w.im == 0.0 {
        w.im = 0.0;
    }
    let mut root = w.sqrt();
    if root.im < 0.0 {
        root = -root;
    }
    let perp = (c - root) / (c + root);
    let par = -(m2 * c - root) / (m2 * c + root);
    (perp, par)
}

/// Unpolarised reflectance `(|F⊥|² + |F∥|²)/2` (Eq. 4.6), dimensionless in [0, 1].
pub fn unpolarised(cos_theta: f64, m: Complex64) -> f64 {
    let (perp, par) = coefficients(cos_theta, m);
    let r = (perp.norm_sqr() + par.norm_sqr()) / 2.0;
    // Exactly grazing light (cos θ = 0) gives F = -1, 1: keep it finite and bounded.
    r.clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn normal(n: f64, k: f64) -> f64 {
        unpolarised(1.0, Complex64::new(n, k))
    }

    #[test]
    fn normal_reflectance_of_the_table_metals() {
        // PHYSICS.md §2 values, also ((n-1)² + κ²)/((n+1)² + κ²).
        assert!((normal(0.8126, 6.0481) - 0.9185).abs() < 1e-3);
        assert!((normal(0.050, 3.131) - 0.9817).abs() < 1e-3);
        assert!((normal(0.971, 1.874) - 0.4748).abs() < 1e-3);
        let (n, k) = (0.8126_f64, 6.0481_f64);
        let exact = ((n - 1.0).powi(2) + k * k) / ((n + 1.0).powi(2) + k * k);
        assert!((normal(n, k) - exact).abs() < 1e-14);
    }

    #[test]
    fn grazing_incidence_reflects_everything() {
        for m in [
            Complex64::new(0.8126, 6.0481),
            Complex64::new(1.5, 0.0),
            Complex64::new(0.05, 10.0),
        ] {
            let r = unpolarised(1e-7, m);
            assert!((r - 1.0).abs() < 1e-5, "{m}: {r}");
        }
    }

    #[test]
    fn brewster_angle_zeroes_the_parallel_coefficient_of_a_dielectric() {
        let m = 1.5_f64;
        let theta_b = m.atan();
        let (perp, par) = coefficients(theta_b.cos(), Complex64::new(m, 0.0));
        assert!(par.norm() < 1e-12, "F∥ = {par}");
        assert!(perp.norm() > 0.1);
    }

    #[test]
    fn stiff_indices_stay_finite_and_physical() {
        // κ = 10 (silver-like), n < 1 with and without absorption, total internal reflection.
        for m in [
            Complex64::new(0.05, 10.0),
            Complex64::new(0.3, 0.0),
            Complex64::new(0.5, 0.01),
        ] {
            for i in 0..=90 {
                let c = (i as f64).to_radians().cos();
                let (perp, par) = coefficients(c, m);
                assert!(
                    perp.norm() <= 1.0 + 1e-12 && par.norm() <= 1.0 + 1e-12,
                    "{m} at {i}°"
                );
                assert!(unpolarised(c, m).is_finite());
            }
        }
        // Real m = 0.5: beyond the critical angle (30°) both polarisations are totally reflected.
        let (perp, par) = coefficients(60_f64.to_radians().cos(), Complex64::new(0.5, 0.0));
        assert!((perp.norm() - 1.0).abs() < 1e-12 && (par.norm() - 1.0).abs() < 1e-12);
    }
}
