//! Modulated autocorrelation (MACF) route, thesis ch. 8.
//!
//! Flow: per azimuth group and `hz`, the raw autocorrelation sums of every set
//! ([`super::mpsd::Mpsd1d::autocorrelation_sums`]) are pooled into the unbiased 1D MACF
//! `r(d) = Σ A(d) / Σ N (L − d)` (= IFFT(p)/dx/Λ(d) for one set, so r(0) = 1 exactly) by
//! [`pooled_macf`]; [`Plateau::estimate`] finds the coherent level `c = |E[m]|²` from the tail;
//! [`bandlimit`] finds the first lag where `|r − c|` increases (§8.4.2); [`DiffuseSlice`] keeps
//! `r − c` up to there. [`Macf2d`] assembles the slices into the 2D diffuse MACF by
//! circumferential linear interpolation (Eq. 8.18–8.19), or revolves `Re r` when a single
//! azimuth was measured (isotropic surface). Lags in samples inside, um at the interfaces.

use num_complex::Complex64;
use std::f64::consts::{PI, TAU};

/// Pools raw autocorrelation sums of several sets sharing a sample spacing into the unbiased
/// MACF. Each part is `(sums A(d), lines N, points L, reversed)`; a reversed set (azimuth β + π)
/// contributes `conj A`, its lines running the other way. Lags up to the shortest part.
pub fn pooled_macf(parts: &[(&[Complex64], usize, usize, bool)]) -> Vec<Complex64> {
    let len = parts.iter().map(|p| p.0.len()).min().unwrap_or(0);
    (0..len)
        .map(|d| {
            let mut num = Complex64::new(0.0, 0.0);
            let mut den = 0.0;
            for &(sums, lines, points, reversed) in parts {
                num += if reversed { sums[d].conj() } else { sums[d] };
                den += (lines * (points - d)) as f64;
            }
            num / den
        })
        .collect()
}

/// The coherent plateau `c = |E[m]|²` of a MACF, estimated as the mean of `Re r` over lags well
/// beyond its decay (thesis §8.4; PHYSICS.md §4). Kept only if it stands above the tail's own
/// scatter, so rough surfaces, whose tail is noise around 0, get c = 0, and if the tail is flat.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plateau {
    /// Accepted plateau (0 if not detected).
    pub c: f64,
    /// Mean of `Re r` over the tail lags, the scatter about a fitted line, and that line's
    /// change across the tail.
    pub tail_mean: f64,
    pub tail_std: f64,
    pub tail_drift: f64,
    /// Tail lags used, [from, to) in samples.
    pub tail: (usize, usize),
}

/// A plateau counts only if its mean exceeds this many standard deviations of the tail.
const PLATEAU_SIGMAS: f64 = 3.0;
/// ... and if it changes by less than this fraction of itself across the tail (a MACF still
/// decaying slowly there is not a plateau: the window is too short for it).
const PLATEAU_MAX_DRIFT: f64 = 0.1;
/// A drift within this many tail standard deviations is indistinguishable from noise.
const PLATEAU_DRIFT_SIGMAS: f64 = 4.0;

impl Plateau {
    /// From an unbiased MACF over lags 0..L (only lags up to L/2 are used: beyond, too few
    /// pairs). The tail starts at twice the plain bandlimit (where |r| first increases), at
    /// least L/8 and at most L/4, and ends at L/2.
    pub fn estimate(r: &[Complex64]) -> Plateau {
        let half = r.len() / 2;
        let plain = bandlimit_search(r, 0.0, half).unwrap_or(half);
        let from = (2 * plain).max(r.len() / 8).min(r.len() / 4).max(1);
        let to = half.max(from + 1).min(r.len());
        let tail = &r[from..to];
        let n = tail.len() as f64;
        let mean = tail.iter().map(|v| v.re).sum::<f64>() / n;
        // Least-squares line through the tail: a true plateau is flat, a slow decay is not.
        let xm = (n - 1.0) / 2.0;
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for (i, v) in tail.iter().enumerate() {
            let x = i as f64 - xm;
            sxy += x * (v.re - mean);
            sxx += x * x;
        }
        let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
        let drift = slope * (n - 1.0);
        let var = tail
            .iter()
            .enumerate()
            .map(|(i, v)| (v.re - mean - slope * (i as f64 - xm)).powi(2))
            .sum::<f64>()
            / n;
        let std = var.sqrt();
        // Noise alone tilts the fitted line too; only a drift well above the scatter counts.
        let flat =
            drift.abs() <= PLATEAU_MAX_DRIFT * mean || drift.abs() <= PLATEAU_DRIFT_SIGMAS * std;
        let c = if mean > 0.0 && mean > PLATEAU_SIGMAS * std && flat {
            mean.min(1.0)
        } else {
            0.0
        };
        Plateau {
            c,
            tail_mean: mean,
            tail_std: std,
            tail_drift: drift,
            tail: (from, to),
        }
    }
}

/// First lag `d ≥ 1` below `limit` with `|r(d) − c| > |r(d−1) − c|`, if any.
fn bandlimit_search(r: &[Complex64], c: f64, limit: usize) -> Option<usize> {
    let limit = limit.min(r.len());
    (1..limit).find(|&d| (r[d] - c).norm() > (r[d - 1] - c).norm())
}

/// Default bandlimit (§8.4.2) of `r − c`: the first lag (samples) where its magnitude increases,
/// searched up to half the lags; `None` if it keeps decreasing that far (window too short).
pub fn bandlimit(r: &[Complex64], c: f64) -> Option<usize> {
    bandlimit_search(r, c, r.len() / 2 + 1)
}

/// One measured radial slice of the diffuse MACF: `r(d) − c` for lags `0..cut`, tapering
/// linearly to zero at lag `cut` (the bandlimit), zero beyond.
#[derive(Clone, Debug, PartialEq)]
pub struct DiffuseSlice {
    /// Profile direction β in [0, π), rad.
    pub azimuth: f64,
    /// Lag spacing, um.
    pub dx: f64,
    /// Samples at lags 0, dx, …, (cut−1)·dx, then a final 0 at cut·dx.
    values: Vec<Complex64>,
}

impl DiffuseSlice {
    /// Keeps `r(d) − c` for `d < cut`.
    ///
    /// # Panics
    /// If `cut` is 0 or exceeds `r.len()`.
    pub fn new(azimuth: f64, dx: f64, r: &[Complex64], c: f64, cut: usize) -> Self {
        assert!(
            cut >= 1 && cut <= r.len(),
            "bandlimit {cut} outside 1..={}",
            r.len()
        );
        let mut values: Vec<Complex64> = r[..cut].iter().map(|v| v - c).collect();
        values.push(Complex64::new(0.0, 0.0));
        DiffuseSlice {
            azimuth,
            dx,
            values,
        }
    }
    /// Support radius (the bandlimit), um.
    pub fn radius(&self) -> f64 {
        (self.values.len() - 1) as f64 * self.dx
    }
    /// Piecewise-linear interpolant at lag `rho ≥ 0` (um).
    #[inline]
    pub fn eval(&self, rho: f64) -> Complex64 {
        let x = rho / self.dx;
        let i = x as usize;
        if i + 1 >= self.values.len() {
            return Complex64::new(0.0, 0.0);
        }
        let f = x - i as f64;
        self.values[i] * (1.0 - f) + self.values[i + 1] * f
    }
    /// The retained samples (lag 0 first).
    pub fn values(&self) -> &[Complex64] {
        &self.values[..self.values.len() - 1]
    }
}

/// 2D diffuse MACF assembled from radial slices.
#[derive(Clone, Debug)]
pub struct Macf2d {
    slices: Vec<DiffuseSlice>,
    /// (angle in [0, 2π), slice index, conjugate?) sorted by angle; empty when isotropic.
    rays: Vec<(f64, usize, bool)>,
    radius: f64,
}

impl Macf2d {
    /// One slice: an isotropic surface, `Re r` revolved about the origin. Several slices (at
    /// distinct azimuths in [0, π)): each gives rays at β (r) and β + π (conj r), interpolated
    /// linearly in angle between neighbours (Eq. 8.18–8.19).
    ///
    /// # Panics
    /// If `slices` is empty.
    pub fn new(slices: Vec<DiffuseSlice>) -> Self {
        assert!(!slices.is_empty(), "no MACF slices");
        let radius = slices.iter().map(DiffuseSlice::radius).fold(0.0, f64::max);
        let mut rays = Vec::new();
        if slices.len() > 1 {
            for (i, s) in slices.iter().enumerate() {
                rays.push((s.azimuth.rem_euclid(TAU), i, false));
                rays.push(((s.azimuth + PI).rem_euclid(TAU), i, true));
            }
            rays.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        Macf2d {
            slices,
            rays,
            radius,
        }
    }

    /// Radius outside which the diffuse MACF is zero, um.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// Whether the surface is treated as isotropic (one measured azimuth).
    pub fn is_isotropic(&self) -> bool {
        self.rays.is_empty()
    }

    /// Smallest lag spacing of the slices, um.
    pub fn min_dx(&self) -> f64 {
        self.slices
            .iter()
            .map(|s| s.dx)
            .fold(f64::INFINITY, f64::min)
    }

    /// Diffuse MACF at lag (x, y), um.
    #[inline]
    pub fn eval(&self, x: f64, y: f64) -> Complex64 {
        let rho = (x * x + y * y).sqrt();
        if rho >= self.radius {
            return Complex64::new(0.0, 0.0);
        }
        if self.rays.is_empty() {
            return Complex64::new(self.slices[0].eval(rho).re, 0.0);
        }
        let alpha = y.atan2(x).rem_euclid(TAU);
        // Bracketing rays, wrapping around 2π (Eq. 8.18).
        let n = self.rays.len();
        let hi = self.rays.partition_point(|r| r.0 <= alpha);
        let (a, b) = (self.rays[(hi + n - 1) % n], self.rays[hi % n]);
        let mut span = b.0 - a.0;
        let mut off = alpha - a.0;
        if span <= 0.0 {
            span += TAU;
        }
        if off < 0.0 {
            off += TAU;
        }
        let w = off / span;
        let ray = |(_, i, conj): (f64, usize, bool)| {
            let v = self.slices[i].eval(rho);
            if conj { v.conj() } else { v }
        };
        ray(a) * (1.0 - w) + ray(b) * w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(re: f64) -> Complex64 {
        Complex64::new(re, 0.0)
    }

    #[test]
    fn bandlimit_is_the_first_increase() {
        let r: Vec<Complex64> = [1.0, 0.5, 0.2, 0.1, 0.12, 0.05, 0.0, 0.0, 0.0, 0.0]
            .map(c)
            .to_vec();
        assert_eq!(bandlimit(&r, 0.0), Some(4));
        // Monotone over the searched half: the window is too short.
        let r: Vec<Complex64> = (0..10).map(|i| c(1.0 - i as f64 * 0.01)).collect();
        assert_eq!(bandlimit(&r, 0.0), None);
    }

    #[test]
    fn plateau_is_found_for_smooth_and_not_for_rough() {
        // Smooth: decays from 1 to 0.6, then noise of 1e-3 around it.
        let n = 4000;
        let noise = |i: usize| 1e-3 * ((i as f64 * 12.9898).sin() * 43758.5453).fract();
        let smooth: Vec<Complex64> = (0..n)
            .map(|i| c(0.6 + 0.4 * (-(i as f64) / 30.0).exp() + noise(i)))
            .collect();
        let p = Plateau::estimate(&smooth);
        assert!((p.c - 0.6).abs() < 2e-3, "{p:?}");
        let rough: Vec<Complex64> = (0..n)
            .map(|i| c((-(i as f64) / 10.0).exp() + noise(i) - 5e-4))
            .collect();
        assert_eq!(Plateau::estimate(&rough).c, 0.0);
    }

    #[test]
    fn pooled_macf_is_unbiased_and_conjugates_reversed_sets() {
        // Two sets of one line each, sums for a constant r = e^{iθ d}: A(d) = N (L − d) r(d).
        let theta = 0.1;
        let make = |l: usize| -> Vec<Complex64> {
            (0..l)
                .map(|d| Complex64::from_polar((l - d) as f64, theta * d as f64))
                .collect()
        };
        let (a, b) = (make(16), make(12));
        let bc: Vec<Complex64> = b.iter().map(|v| v.conj()).collect();
        let r = pooled_macf(&[(&a, 1, 16, false), (&bc, 1, 12, true)]);
        assert_eq!(r.len(), 12);
        for (d, v) in r.iter().enumerate() {
            assert!((v - Complex64::from_polar(1.0, theta * d as f64)).norm() < 1e-12);
        }
    }

    #[test]
    fn slices_interpolate_radially_and_circumferentially() {
        let r: Vec<Complex64> = (0..5)
            .map(|i| Complex64::new(1.0 - 0.2 * i as f64, 0.1 * i as f64))
            .collect();
        let s = DiffuseSlice::new(0.0, 0.5, &r, 0.0, 4);
        assert_eq!(s.radius(), 2.0);
        assert!((s.eval(0.25) - Complex64::new(0.9, 0.05)).norm() < 1e-12);
        assert!(
            (s.eval(1.75) - r[3] * 0.5).norm() < 1e-12,
            "tapers to 0 at the bandlimit"
        );
        assert_eq!(s.eval(2.5), Complex64::new(0.0, 0.0));
        // Isotropic: Re r revolved.
        let iso = Macf2d::new(vec![s.clone()]);
        assert!((iso.eval(0.0, 0.5) - Complex64::new(0.8, 0.0)).norm() < 1e-12);
        // Two slices at 0 and π/2 with different values: halfway in angle is the mean, and
        // the ray at π is the conjugate of the ray at 0 (Hermitian MACF).
        let flat = |v: f64| DiffuseSlice::new(0.0, 0.5, &[c(v); 5], 0.0, 4);
        let mut s0 = flat(0.0);
        s0.values[1] = Complex64::new(0.4, 0.2);
        let mut s1 = flat(0.0);
        s1.azimuth = PI / 2.0;
        s1.values[1] = c(0.8);
        let m = Macf2d::new(vec![s0, s1]);
        let d = 0.5 / 2.0_f64.sqrt();
        assert!((m.eval(d, d) - Complex64::new(0.6, 0.1)).norm() < 1e-12);
        assert!((m.eval(-0.5, 0.0) - Complex64::new(0.4, -0.2)).norm() < 1e-12);
        assert!((m.eval(-d, -d) - Complex64::new(0.6, -0.1)).norm() < 1e-12);
    }
}
