//! Sub-sample model of a cusped diffuse MACF (non-differentiable surfaces at high g).
//!
//! A surface whose height ACF has a cusp at the origin (exponential ACF, ρ(d) ≈ 1 − |d|/T) has
//! at a high roughness g a diffuse MACF `r(d) − c ≈ A e^{−a|d|}` (Gaussian heights:
//! `r = exp(−g(1 − ρ))`, so `a ≈ g/T`, 1/um) that collapses within one or two samples. Stage 3
//! then holds that cusp as a piecewise-linear slice through two or three samples and cuts it at
//! the bandlimit a sample or two later; the transform of Eq. 8.21 weights the MACF by the lag
//! ρ (in 2D), so both the missed shape and the dropped tail shift the level of P̄ (measured:
//! ~10 % low at g ≈ 64 with the collapse within two samples).
//!
//! [`fit`] recognises the cusp from the first three lags of each slice (an exponential decays
//! as ln|r(2)| ≈ 2 ln|r(1)|, a smooth, differentiable MACF as ln|r(2)| ≈ 4 ln|r(1)|) and fits
//! `A = r(0) − c`, `a = −ln((r(1) − c)/A)/dx`. [`Correction`] then adds, per (hz, azimuth φ),
//! the difference between the exact transform of the model,
//!
//! `P̄_M(u ê_φ) = ∫₀^{2π} dα A(α) / (a(α) + i u cos(α − φ))²`   (um²),
//!
//! (the radial integral `∫₀^∞ ρ e^{−(a + iκ)ρ} dρ = 1/(a + iκ)²` done analytically; isotropic:
//! `2π A a / (a² + u²)^{3/2}`), and the same model pushed through stages 3–4 exactly as the
//! data are (sampled at the lags, cut at the same bandlimit, interpolated by
//! [`Macf2d`], projected and transformed by the same quadrature). Where the data are the model
//! the corrected P̄ is exact; where the decay is resolved the correction vanishes. The window
//! weight Λ_W is taken as 1 over the cusp (its width 1/a ≪ W). The model's uncertainty is
//! reported as the error part `cusp_model`: the change when `a` is fitted from lag 2 instead
//! of lag 1 ([`MacfSlices::with_alternative_cusps`](super::slices::MacfSlices)).

use super::evaluate::Projection;
use crate::physics::macf::{DiffuseSlice, Macf2d};
use num_complex::Complex64;
use std::f64::consts::{PI, TAU};

/// The model is applied only where the MACF falls by at least this factor of e per sample:
/// slower decays are resolved by the piecewise-linear slice (its error falls as (a dx)²).
pub(crate) const MIN_DECAY_PER_SAMPLE: f64 = 0.5;
/// Largest shape exponent p (from |r(2)| = |r(1)|^{2^p}) still taken for a cusp: p = 1 is an
/// exponential, p = 2 a Gaussian (differentiable) MACF.
const MAX_SHAPE: f64 = 1.5;
/// The lag-2 value must stand this many tail standard deviations above the noise for the
/// shape to be judged.
const NOISE_SIGMAS: f64 = 3.0;

/// One slice's place in the 2D model: its direction, spacing and cut (as stage 3 keeps it)
/// and the fitted cusp, if any.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct CuspSlot {
    /// Profile direction β in [0, π), rad.
    pub beta: f64,
    /// Lag spacing of the slice, um.
    pub dx: f64,
    /// Samples the slice keeps (its bandlimit in samples).
    pub cut: usize,
    pub fit: Option<CuspFit>,
}

/// `r(d) − c ≈ amp · exp(−rate · d)` for d ≥ 0 along β (conjugated along β + π).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct CuspFit {
    /// A = r(0) − c.
    pub amp: Complex64,
    /// a, 1/um (Re a > 0), from lag 1.
    pub rate: Complex64,
    /// a fitted from lag 2 instead: the model's uncertainty.
    pub rate_alt: Complex64,
    /// Shape exponent p of the first lags (1 for an exponential).
    pub shape: f64,
}

/// Fits the cusp of the MACF `r` (lags 0, dx, 2dx, … of one slice) with plateau `c` and tail
/// scatter `tail_std`; `None` when the first lags are resolved, not cusp-shaped, or too noisy
/// to tell. `real`: the slice is revolved as `Re r` (one measured azimuth).
pub(crate) fn fit(r: &[Complex64], c: f64, tail_std: f64, dx: f64, real: bool) -> Option<CuspFit> {
    if r.len() < 3 || !(dx.is_finite() && dx > 0.0) {
        return None;
    }
    let v = |i: usize| {
        let d = r[i] - c;
        if real { Complex64::new(d.re, 0.0) } else { d }
    };
    let (v0, v1, v2) = (v(0), v(1), v(2));
    if v0.norm() <= 0.0 || v2.norm() <= NOISE_SIGMAS * tail_std.max(0.0) || !v2.is_finite() {
        return None;
    }
    let (r1, r2) = (v1 / v0, v2 / v0);
    let (m1, m2) = (r1.norm(), r2.norm());
    if !(m2 > 0.0 && m2 < m1 && m1 < 1.0) || (real && (r1.re <= 0.0 || r2.re <= 0.0)) {
        return None;
    }
    let (l1, l2) = (-m1.ln(), -m2.ln());
    if l1 < MIN_DECAY_PER_SAMPLE {
        return None;
    }
    let shape = (l2 / l1).log2();
    if !(shape.is_finite() && shape <= MAX_SHAPE) {
        return None;
    }
    // a = −ln(r1)/dx with the principal complex log (Re a = l1/dx > 0).
    let rate = -r1.ln() / dx;
    let rate_alt = -r2.ln() / (2.0 * dx);
    if !(rate.is_finite() && rate_alt.is_finite() && rate_alt.re > 0.0) {
        return None;
    }
    Some(CuspFit {
        amp: v0,
        rate,
        rate_alt,
        shape,
    })
}

/// One warning naming the hz where the cusp model was applied and the steepest decay.
pub(crate) fn warning(slices: &super::slices::MacfSlices, warnings: &mut Vec<String>) {
    let mut hz = Vec::new();
    let mut steepest = 0.0_f64;
    for (h, slots) in slices.hz_reports.iter().zip(&slices.cusps) {
        let decay = slots
            .iter()
            .filter_map(|s| s.fit.as_ref().map(|f| f.rate.re * s.dx))
            .fold(0.0, f64::max);
        if decay > 0.0 {
            hz.push(h.hz);
            steepest = steepest.max(decay);
        }
    }
    if let (Some(lo), Some(hi)) = (
        hz.iter().copied().reduce(f64::min),
        hz.iter().copied().reduce(f64::max),
    ) {
        warnings.push(format!(
            "the MACF collapses within a few samples at {} hz value(s) ({lo:.3}..{hi:.3}; down by up to e^-{steepest:.1} per sample, a cusp: non-differentiable surface): modelled below one sample as A·exp(−a|d|); the error part cusp_model says how sure that is",
            hz.len()
        ));
    }
}

/// The model along one ray of the 2D MACF: `amp e^{−rate ρ}`.
#[derive(Clone, Copy, Debug)]
struct Ray {
    angle: f64,
    amp: Complex64,
    rate: Complex64,
}

/// Per (hz, φ): exact minus pipeline transform of the fitted model, um².
pub(crate) struct Correction {
    model: Projection,
    /// Rays sorted by angle (anisotropic); empty when isotropic.
    rays: Vec<Ray>,
    /// The revolved real model (isotropic).
    isotropic: Option<(f64, f64)>,
    phi: f64,
}

impl Correction {
    /// For the slices `slots` of one hz (in stage-3 order), sample azimuth `phi` (rad) and
    /// window side `window` (um). `None` when no slice has a cusp.
    pub fn new(slots: &[CuspSlot], phi: f64, window: f64) -> Option<Correction> {
        if slots.iter().all(|s| s.fit.is_none()) {
            return None;
        }
        let isotropic = slots.len() == 1;
        let slices: Vec<DiffuseSlice> = slots
            .iter()
            .map(|s| {
                let cut = s.cut.max(1);
                let r: Vec<Complex64> = (0..cut)
                    .map(|i| match &s.fit {
                        Some(f) => f.amp * (-f.rate * (i as f64 * s.dx)).exp(),
                        None => Complex64::new(0.0, 0.0),
                    })
                    .collect();
                DiffuseSlice::new(s.beta, s.dx, &r, 0.0, cut)
            })
            .collect();
        let model = Projection::new(&Macf2d::new(slices), phi, window);
        let (rays, iso) = if isotropic {
            let f = slots[0].fit.as_ref()?;
            (Vec::new(), Some((f.amp.re, f.rate.re)))
        } else {
            let zero = Complex64::new(0.0, 0.0);
            let one = Complex64::new(1.0, 0.0);
            let mut rays = Vec::with_capacity(2 * slots.len());
            for s in slots {
                let (amp, rate) = s.fit.as_ref().map_or((zero, one), |f| (f.amp, f.rate));
                rays.push(Ray {
                    angle: s.beta.rem_euclid(TAU),
                    amp,
                    rate,
                });
                rays.push(Ray {
                    angle: (s.beta + PI).rem_euclid(TAU),
                    amp: amp.conj(),
                    rate: rate.conj(),
                });
            }
            rays.sort_by(|a, b| a.angle.total_cmp(&b.angle));
            (rays, None)
        };
        Some(Correction {
            model,
            rays,
            isotropic: iso,
            phi,
        })
    }

    /// The correction to add to the diffuse P̄ at frequency `u` (rad/um), um².
    pub fn at(&self, u: f64) -> f64 {
        self.exact(u) - self.model.transform(u)
    }

    /// The exact transform of the model (no window weight), um².
    fn exact(&self, u: f64) -> f64 {
        if let Some((amp, a)) = self.isotropic {
            return TAU * amp * a / (a * a + u * u).powf(1.5);
        }
        exact_rays(&self.rays, u, self.phi)
    }
}

/// `∫₀^{2π} dα m(α) / …` over the sectors between consecutive rays, the model interpolated
/// linearly in angle as [`Macf2d`] interpolates the slices; composite midpoint rule with
/// enough nodes to resolve the integrand's width ~|a|/u around cos(α − φ) = 0.
fn exact_rays(rays: &[Ray], u: f64, phi: f64) -> f64 {
    let n = rays.len();
    let term = |r: &Ray, kappa: f64| {
        let d = r.rate + Complex64::new(0.0, kappa);
        r.amp / (d * d)
    };
    let mut total = Complex64::new(0.0, 0.0);
    for j in 0..n {
        let (a, b) = (&rays[j], &rays[(j + 1) % n]);
        let mut span = b.angle - a.angle;
        if span <= 0.0 {
            span += TAU;
        }
        let width = a.rate.re.min(b.rate.re).max(1e-12);
        let nodes = (32.0 + 16.0 * span * u.abs() / width).ceil().min(20_000.0) as usize;
        let h = span / nodes as f64;
        for m in 0..nodes {
            let w = (m as f64 + 0.5) / nodes as f64;
            let alpha = a.angle + w * span;
            let kappa = u * (alpha - phi).cos();
            total += (term(a, kappa) * (1.0 - w) + term(b, kappa) * w) * h;
        }
    }
    total.re
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::truth;

    fn exponential(a: f64, dx: f64, n: usize) -> Vec<Complex64> {
        (0..n)
            .map(|i| Complex64::new((-a * i as f64 * dx).exp(), 0.0))
            .collect()
    }

    #[test]
    fn fits_an_exponential_and_refuses_smooth_or_resolved_decays() {
        let dx = 0.08;
        let f = fit(&exponential(20.0, dx, 8), 0.0, 1e-4, dx, true).expect("a cusp");
        assert!((f.rate.re - 20.0).abs() < 1e-9 && (f.rate_alt.re - 20.0).abs() < 1e-9);
        assert!((f.shape - 1.0).abs() < 1e-9);
        // A Gaussian MACF exp(−(d/ℓ)²) falling as fast at lag 1: shape 2, not a cusp.
        let gauss: Vec<Complex64> = (0..8)
            .map(|i| Complex64::new((-(i as f64 * 1.26f64.sqrt()).powi(2)).exp(), 0.0))
            .collect();
        assert!(fit(&gauss, 0.0, 1e-4, dx, true).is_none());
        // Resolved: e^{−0.1} per sample.
        assert!(fit(&exponential(1.25, dx, 8), 0.0, 1e-4, dx, true).is_none());
        // Lag 2 lost in the noise.
        assert!(fit(&exponential(40.0, dx, 8), 0.0, 0.01, dx, true).is_none());
    }

    /// The angular quadrature of the anisotropic form against the closed isotropic form,
    /// with two identical slices (the same model on every ray).
    #[test]
    fn ray_quadrature_matches_the_closed_form() {
        let a = Complex64::new(12.0, 0.0);
        let amp = Complex64::new(0.9, 0.0);
        let rays: Vec<Ray> = [0.0, PI / 2.0, PI, 1.5 * PI]
            .iter()
            .map(|&angle| Ray {
                angle,
                amp,
                rate: a,
            })
            .collect();
        for u in [0.0, 3.0, 12.0, 40.0] {
            let closed = TAU * amp.re * a.re / (a.re * a.re + u * u).powf(1.5);
            let quad = exact_rays(&rays, u, 0.3);
            assert!(
                (quad / closed - 1.0).abs() < 1e-6,
                "u {u}: {quad} vs {closed}"
            );
        }
    }

    /// Pipeline + correction on a pure exponential collapsing within two samples gives its
    /// exact transform (numerical Hankel transform, independent of the closed form), while
    /// the pipeline alone misses it by several per cent.
    #[test]
    fn corrected_transform_of_an_undersampled_cusp_is_exact() {
        let (a, dx, window) = (25.0, 0.08, 80.0);
        let r = exponential(a, dx, 3);
        let f = fit(&r, 0.0, 1e-5, dx, true).unwrap();
        let slot = CuspSlot {
            beta: 0.0,
            dx,
            cut: 3,
            fit: Some(f),
        };
        let corr = Correction::new(std::slice::from_ref(&slot), 0.0, window).unwrap();
        let slice = DiffuseSlice::new(0.0, dx, &r, 0.0, 3);
        let pipeline = Projection::new(&Macf2d::new(vec![slice]), 0.0, window);
        for u in [0.0, 5.0, 15.0] {
            let want = truth::hankel(|rho| (-a * rho).exp(), u, 2.0, 1.0 / a / 20.0);
            let plain = pipeline.transform(u);
            let fixed = plain + corr.at(u);
            assert!(
                (fixed / want - 1.0).abs() < 0.01,
                "u {u}: corrected {fixed} vs {want}"
            );
            if u == 0.0 {
                assert!(
                    (plain / want - 1.0).abs() > 0.05,
                    "uncorrected {plain} vs {want}"
                );
            }
        }
    }
}
