//! The MPSD dictionary Ψ_jkl of the shaped-microfacet model (thesis §7.1, Eq. 7.2–7.4;
//! PHYSICS.md §5). Lengths in um, frequencies in rad/um.
//!
//! - Shape basis (Eq. 7.2): PSDs of disks of radius `r_j ∈ [λ, r_max]`, `1/r_j` log-spaced,
//!   `B_j(u) = (λ/r_j) J1(r_j|u|)²/|u|²` (um²). `J1(r u)²/u²` has L2 norm `r·√(2π ∫J1⁴/v³)`, so
//!   the factor `λ/r_j` gives every element the same L2 norm, as Eq. 7.2 asks; it changes no fit
//!   (the solver equilibrates columns), only the scale of the coefficients. Its inverse
//!   transform is the disk autocorrelation (lens area) `a_r(d) = 2r² acos(d/2r) − (d/2)√(4r²−d²)`:
//!   `B̌_j(d) = (λ/r_j) a_{r_j}(|d|)/(4π² r_j²)`, supported on `|d| ≤ 2 r_j`.
//! - Slant basis (§7.1.2): deltas at `θ_k ∈ [0, π/4]` with `tan θ_k = k/(N_θ − 1)` equally
//!   spaced, so `h tan θ_k` is too.
//! - Azimuthal basis (§7.1.3): `N_α = 1`, the constant 1; otherwise hats
//!   `A_l(α) = max(0, 1 − N_α|α − α_l|/2π)`, `α_l = 2πl/N_α`, a partition of unity.
//!
//! Element `Ψ_jkl(u) = ∫ B_j(u − h s(θ_k, α)) A_l(α) dα` with `h = −2k hz`,
//! `s = tan θ (cos α, sin α)` (Eq. 7.4). At θ = 0 the shift vanishes and every hat gives a
//! multiple of the same function, so the unslanted elements use the constant azimuthal function
//! (the sum of the hats) once: the dictionary has `N_Ω (1 + (N_θ − 1) N_α)` elements, and none is
//! an exact multiple of another.
//!
//! The inverse transform of an element, the model MACF, is `B̌_j(|d|) K_kl(d)` with the
//! azimuthal transform `K_kl(d) = ∫ A_l(α) e^{i h tanθ_k d·ê_α} dα`; along a profile direction β
//! this is [`Dictionary::azimuthal_transforms`] at `z = h tanθ_k d`.

use super::quad::{nodes_for_bandwidth, rule_with_at_least};
use num_complex::Complex64;
use serde::Serialize;
use std::f64::consts::{PI, TAU};

/// Azimuthal basis function of an element.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Azimuth {
    /// The constant 1 (N_α = 1, and every unslanted element).
    All,
    /// Hat `A_l` centred at `α_l = 2πl/N_α`.
    Hat(usize),
}

/// One dictionary element (j, k, l).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Element {
    /// Index j into [`Dictionary::radii`].
    pub shape: usize,
    /// Index k into [`Dictionary::slopes`].
    pub slant: usize,
    pub azimuth: Azimuth,
}

/// Shape, slant and azimuthal bases and the element list (see the module docs).
#[derive(Clone, Debug)]
pub struct Dictionary {
    wavelength: f64,
    radii: Vec<f64>,
    slopes: Vec<f64>,
    n_alpha: usize,
    elements: Vec<Element>,
}

impl Dictionary {
    /// Builds the bases for wavelength λ (um), largest radius `r_max` (um), `n_shape` radii,
    /// `n_slant` slants and `n_alpha` azimuthal functions. Elements are ordered by slant, then
    /// azimuth, then shape.
    ///
    /// # Panics
    /// If a count is 0, λ is not positive, `r_max < λ`, or `r_max == λ` with several radii
    /// (callers validate user input first: [`super::Params::validate`]).
    pub fn new(
        wavelength: f64,
        r_max: f64,
        n_shape: usize,
        n_slant: usize,
        n_alpha: usize,
    ) -> Dictionary {
        assert!(n_shape > 0 && n_slant > 0 && n_alpha > 0, "empty basis");
        assert!(
            wavelength > 0.0 && r_max >= wavelength,
            "need r_max ≥ λ > 0"
        );
        assert!(
            n_shape == 1 || r_max > wavelength,
            "several radii need r_max > λ"
        );
        // 1/r log-spaced from 1/λ down to 1/r_max (Eq. 7.2); one radius: r_max itself (§7.3.6).
        let radii: Vec<f64> = if n_shape == 1 {
            vec![r_max]
        } else {
            let (a, b) = ((1.0 / wavelength).ln(), (1.0 / r_max).ln());
            (0..n_shape)
                .map(|j| 1.0 / (a + (b - a) * j as f64 / (n_shape - 1) as f64).exp())
                .collect()
        };
        let slopes: Vec<f64> = if n_slant == 1 {
            vec![0.0]
        } else {
            (0..n_slant)
                .map(|k| k as f64 / (n_slant - 1) as f64)
                .collect()
        };
        let mut elements = Vec::new();
        for (k, &s) in slopes.iter().enumerate() {
            let azimuths: Vec<Azimuth> = if s == 0.0 || n_alpha == 1 {
                vec![Azimuth::All]
            } else {
                (0..n_alpha).map(Azimuth::Hat).collect()
            };
            for azimuth in azimuths {
                for shape in 0..radii.len() {
                    elements.push(Element {
                        shape,
                        slant: k,
                        azimuth,
                    });
                }
            }
        }
        Dictionary {
            wavelength,
            radii,
            slopes,
            n_alpha,
            elements,
        }
    }

    pub fn wavelength(&self) -> f64 {
        self.wavelength
    }
    /// Disk radii r_j, um, decreasing 1/r (increasing r).
    pub fn radii(&self) -> &[f64] {
        &self.radii
    }
    /// Slopes tan θ_k, from 0 to 1.
    pub fn slopes(&self) -> &[f64] {
        &self.slopes
    }
    pub fn n_alpha(&self) -> usize {
        self.n_alpha
    }
    pub fn elements(&self) -> &[Element] {
        &self.elements
    }
    pub fn len(&self) -> usize {
        self.elements.len()
    }
    pub fn is_empty(&self) -> bool {
        self.elements.is_empty()
    }
    /// Largest radius, um.
    pub fn r_max(&self) -> f64 {
        self.radii[self.radii.len() - 1]
    }
    /// Azimuthal functions per slanted slant: the hats, or the one constant.
    pub fn azimuths_of_slant(&self, k: usize) -> Vec<Azimuth> {
        if self.slopes[k] == 0.0 || self.n_alpha == 1 {
            vec![Azimuth::All]
        } else {
            (0..self.n_alpha).map(Azimuth::Hat).collect()
        }
    }

    /// Shape PSD `B_j(u)` at |u| = `u` rad/um, um² (Eq. 7.2 with the equal-norm factor).
    pub fn shape_psd(&self, j: usize, u: f64) -> f64 {
        let r = self.radii[j];
        let x = r * u.abs();
        // B = λ r (J1(x)/x)²; J1(x)/x = 1/2 − x²/16 + x⁴/384 − … near 0.
        let s = if x < 1e-3 {
            0.5 - x * x / 16.0 + x.powi(4) / 384.0
        } else {
            libm::j1(x) / x
        };
        self.wavelength * r * s * s
    }

    /// Inverse transform of the shape PSD at lag |d| (um): `(λ/r) a_r(|d|)/(4π² r²)`, where
    /// `a_r` is the lens area of two disks of radius r at distance |d|.
    pub fn shape_acf(&self, j: usize, d: f64) -> f64 {
        let r = self.radii[j];
        self.wavelength / r * lens_area(r, d.abs()) / (4.0 * PI * PI * r * r)
    }

    /// Value of the azimuthal function at α (rad).
    pub fn azimuth_weight(&self, a: Azimuth, alpha: f64) -> f64 {
        match a {
            Azimuth::All => 1.0,
            Azimuth::Hat(l) => {
                let n = self.n_alpha as f64;
                let mut d = (alpha - TAU * l as f64 / n).rem_euclid(TAU);
                if d > PI {
                    d -= TAU;
                }
                (1.0 - n * d.abs() / TAU).max(0.0)
            }
        }
    }

    /// `∫ A(α) dα` over one turn.
    pub fn azimuth_mass(&self, a: Azimuth) -> f64 {
        match a {
            Azimuth::All => TAU,
            Azimuth::Hat(_) => TAU / self.n_alpha as f64,
        }
    }

    /// `∫ Ψ_e d²u/(2π)²`, the share of the sum rule `∫ P̄ d²u/(2π)² = 1` one unit of the
    /// element's coefficient carries: `B̌_j(0) ∫A = λ/(4π r_j) ∫A` (shifts keep integrals).
    pub fn element_mass(&self, e: Element) -> f64 {
        self.shape_acf(e.shape, 0.0) * self.azimuth_mass(e.azimuth)
    }

    /// Azimuthal transforms `∫ A(α) e^{iz cos(α − β)} dα` of every azimuthal function at once:
    /// `out[0]` for [`Azimuth::All`], `out[1 + l]` for hat l (when N_α > 1).
    ///
    /// The constant gives `2π J0(z)`; the hats are integrated piece by piece (between
    /// neighbouring centres each is linear) by Gauss–Legendre rules sized for the phase's
    /// bandwidth |z|·π/N_α, exact to rounding.
    pub fn azimuthal_transforms(&self, z: f64, beta: f64, out: &mut [Complex64]) {
        out.iter_mut().for_each(|o| *o = Complex64::new(0.0, 0.0));
        out[0] = Complex64::new(TAU * libm::j0(z), 0.0);
        if self.n_alpha == 1 {
            return;
        }
        let n = self.n_alpha;
        let width = TAU / n as f64;
        let rule = rule_with_at_least(nodes_for_bandwidth(z * width / 2.0));
        for piece in 0..n {
            let a0 = width * piece as f64;
            let half = width / 2.0;
            let mid = a0 + half;
            let (mut down, mut up) = (Complex64::new(0.0, 0.0), Complex64::new(0.0, 0.0));
            for (x, w) in rule.nodes.iter().zip(&rule.weights) {
                let alpha = mid + half * x;
                let (s, c) = (z * (alpha - beta).cos()).sin_cos();
                let e = Complex64::new(c, s) * (w * half);
                // On this piece hat `piece` falls from 1 to 0 and hat `piece + 1` rises.
                let rise = (x + 1.0) / 2.0;
                down += e * (1.0 - rise);
                up += e * rise;
            }
            out[1 + piece] += down;
            out[1 + (piece + 1) % n] += up;
        }
    }
    /// Azimuthal transforms at every lag `z_m = m·z_step`, m = 0..=m_max, for all azimuthal
    /// functions at once: `out[m·n + a]` with `n = 1 + N_α` (or 1 when N_α = 1) and `a` as in
    /// [`Self::azimuthal_transforms`]. The hats use one Gauss–Legendre rule sized for the
    /// largest |z| and advance each node's phasor `e^{i z cos(α−β)}` from lag to lag by one
    /// complex multiplication (relative drift ~ m·1e-16).
    pub fn azimuthal_kernel(&self, z_step: f64, beta: f64, m_max: usize) -> Vec<Complex64> {
        let n_az = if self.n_alpha > 1 {
            1 + self.n_alpha
        } else {
            1
        };
        let mut out = vec![Complex64::new(0.0, 0.0); (m_max + 1) * n_az];
        for m in 0..=m_max {
            out[m * n_az] = Complex64::new(TAU * libm::j0(z_step * m as f64), 0.0);
        }
        if self.n_alpha == 1 {
            return out;
        }
        let n = self.n_alpha;
        let width = TAU / n as f64;
        let half = width / 2.0;
        let z_max = z_step.abs() * m_max as f64;
        let rule = rule_with_at_least(nodes_for_bandwidth(z_max * half));
        for piece in 0..n {
            let mid = width * piece as f64 + half;
            let (down, up) = (1 + piece, 1 + (piece + 1) % n);
            for (x, w) in rule.nodes.iter().zip(&rule.weights) {
                let alpha = mid + half * x;
                let (s, c) = (z_step * (alpha - beta).cos()).sin_cos();
                let step = Complex64::new(c, s);
                let rise = (x + 1.0) / 2.0;
                let (wd, wu) = (w * half * (1.0 - rise), w * half * rise);
                let mut p = Complex64::new(1.0, 0.0);
                for m in 0..=m_max {
                    out[m * n_az + down] += p * wd;
                    out[m * n_az + up] += p * wu;
                    p *= step;
                }
            }
        }
        out
    }
}

/// Area of the intersection of two disks of radius r whose centres are `d ≥ 0` apart, um²:
/// the autocorrelation of the disk's indicator.
pub fn lens_area(r: f64, d: f64) -> f64 {
    if d >= 2.0 * r {
        return 0.0;
    }
    2.0 * r * r * (d / (2.0 * r)).acos() - 0.5 * d * (4.0 * r * r - d * d).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dict() -> Dictionary {
        Dictionary::new(0.5, 3.0, 6, 5, 2)
    }

    #[test]
    fn bases_follow_the_thesis() {
        let d = dict();
        let r = d.radii();
        assert!((r[0] - 0.5).abs() < 1e-12 && (r[5] - 3.0).abs() < 1e-12);
        // 1/r log-spaced: constant ratio of consecutive 1/r.
        let ratio = r[1] / r[0];
        for w in r.windows(2) {
            assert!((w[1] / w[0] - ratio).abs() < 1e-12);
        }
        assert_eq!(d.slopes(), &[0.0, 0.25, 0.5, 0.75, 1.0]);
        // θ_max = π/4.
        assert!((d.slopes()[4].atan() - PI / 4.0).abs() < 1e-15);
        // 6 shapes × (1 unslanted + 4 slants × 2 hats).
        assert_eq!(d.len(), 6 * (1 + 4 * 2));
        // Hats are a partition of unity, peak 1 at their centres, zero at the neighbours'.
        for i in 0..100 {
            let a = i as f64 * 0.0731 - 1.0;
            let s = d.azimuth_weight(Azimuth::Hat(0), a) + d.azimuth_weight(Azimuth::Hat(1), a);
            assert!((s - 1.0).abs() < 1e-12);
        }
        assert_eq!(d.azimuth_weight(Azimuth::Hat(1), PI), 1.0);
        assert!(d.azimuth_weight(Azimuth::Hat(1), 0.0).abs() < 1e-15);
        let d4 = Dictionary::new(0.5, 2.0, 2, 2, 4);
        assert!(d4.azimuth_weight(Azimuth::Hat(0), PI / 2.0).abs() < 1e-15);
        assert!((d4.azimuth_weight(Azimuth::Hat(0), PI / 4.0) - 0.5).abs() < 1e-15);
        assert!(d4.azimuth_weight(Azimuth::Hat(0), PI).abs() < 1e-15);
    }

    /// 2D radial integral `2π ∫ f(u) u du`, slow midpoint sum (test reference).
    fn radial_integral(f: impl Fn(f64) -> f64, umax: f64, n: usize) -> f64 {
        let h = umax / n as f64;
        (0..n)
            .map(|i| {
                let u = (i as f64 + 0.5) * h;
                f(u) * u * h
            })
            .sum::<f64>()
            * TAU
    }

    #[test]
    fn shape_psds_have_equal_l2_norm_and_the_lens_area_as_transform() {
        let d = dict();
        let norms: Vec<f64> = (0..d.radii().len())
            .map(|j| radial_integral(|u| d.shape_psd(j, u).powi(2), 200.0, 400_000).sqrt())
            .collect();
        for n in &norms {
            assert!((n / norms[0] - 1.0).abs() < 1e-4, "{norms:?}");
        }
        for j in [0, 3, 5] {
            // ∫ B d²u/(2π)² = B̌(0), the lens area at 0 being the disk's area.
            let mass = radial_integral(|u| d.shape_psd(j, u), 3000.0, 3_000_000) / (TAU * TAU);
            let want = d.shape_acf(j, 0.0);
            // The J1²/u² tail beyond 3000 rad/um carries ~ λ/(2π² r² 3000) of it.
            assert!((mass / want - 1.0).abs() < 2e-3, "j {j}: {mass} vs {want}");
            // B(0) = ∫ B̌ d²d.
            let r = d.radii()[j];
            let area = radial_integral(|x| d.shape_acf(j, x), 2.0 * r, 100_000);
            assert!((area / d.shape_psd(j, 0.0) - 1.0).abs() < 1e-8);
        }
        assert_eq!(lens_area(1.0, 2.0), 0.0);
        assert!((lens_area(1.0, 0.0) - PI).abs() < 1e-15);
    }

    #[test]
    fn azimuthal_kernel_matches_single_transforms() {
        let d = Dictionary::new(0.5, 2.0, 2, 3, 4);
        let (step, beta, m_max) = (0.37, 0.9, 400);
        let kern = d.azimuthal_kernel(step, beta, m_max);
        let mut one = vec![Complex64::new(0.0, 0.0); 5];
        for m in [0usize, 1, 17, 255, 400] {
            d.azimuthal_transforms(step * m as f64, beta, &mut one);
            for a in 0..5 {
                assert!((kern[m * 5 + a] - one[a]).norm() < 1e-11, "m {m} a {a}");
            }
        }
        let d1 = Dictionary::new(0.5, 2.0, 2, 3, 1);
        let kern = d1.azimuthal_kernel(step, beta, 10);
        assert!((kern[10] - Complex64::new(TAU * libm::j0(3.7), 0.0)).norm() < 1e-15);
    }

    #[test]
    fn azimuthal_transforms_sum_to_the_constant_and_match_direct_sums() {
        let d = Dictionary::new(0.5, 2.0, 2, 3, 3);
        let mut out = vec![Complex64::new(0.0, 0.0); 4];
        for z in [0.0, 0.3, 7.0, 60.0, 310.0] {
            for beta in [0.0, 0.4, 2.0] {
                d.azimuthal_transforms(z, beta, &mut out);
                let hats: Complex64 = out[1..].iter().sum();
                assert!(
                    (hats - out[0]).norm() < 1e-11,
                    "z {z}, β {beta}: {hats} vs {}",
                    out[0]
                );
                // Direct trapezoid sum over a fine periodic grid (kinks on nodes).
                let n = 60_000;
                for l in 0..3 {
                    let mut s = Complex64::new(0.0, 0.0);
                    for m in 0..n {
                        let a = TAU * m as f64 / n as f64;
                        let w = d.azimuth_weight(Azimuth::Hat(l), a);
                        s += Complex64::from_polar(w, z * (a - beta).cos());
                    }
                    s *= TAU / n as f64;
                    assert!(
                        (s - out[1 + l]).norm() < 1e-6 * (1.0 + z / 50.0),
                        "z {z} hat {l}: {s} vs {}",
                        out[1 + l]
                    );
                }
            }
        }
    }
}
