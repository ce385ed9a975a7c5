//! Synthetic surfaces and scan lines for tests, benchmarks, simulations and the validation
//! (PHYSICS.md §6). Lengths in um, angles in rad. Seeded ChaCha: the same seed gives the same
//! output on every machine.
//!
//! - This module: 1D profiles. A 1D cut of an isotropic 2D Gaussian random surface is a 1D
//!   Gaussian process with the same autocorrelation, so profiles are synthesised in 1D:
//!   spectral synthesis on a periodic line at least 4× longer than the profile, then one window
//!   cut from it. The spectrum is the DFT of the *sampled* autocorrelation on that periodic
//!   line, so the samples have exactly the requested covariance at lags well below the line
//!   length (no aliasing error for rough, exponential ACFs). Two independent profiles come from
//!   each complex FFT (real and imaginary parts). [`add_drift`] and [`add_tilt`] add the AFM's
//!   inter-line offsets and head tilt.
//! - [`surface`]: 2D Gaussian random surfaces ([`RandomSurface`], isotropic or anisotropic,
//!   Gaussian or exponential ACF) by 2D spectral synthesis on a periodic grid.
//! - [`flakes`]: the leafing-flake paint model ([`FlakePaint`]): planar, tilted flakes
//!   deposited one on another over a rough binder (thesis §5.1).
//! - [`scanner`]: an AFM simulator ([`AfmSimulator`]) turning a 2D surface into scan lines
//!   with a tip of finite radius, noise, inter-line drift and one head tilt per batch
//!   (thesis §5.3).

pub mod flakes;
pub mod scanner;
pub mod surface;

pub use flakes::{FlakePaint, FlakeSurface};
pub use scanner::{AfmSimulator, SimulatedScan};
pub use surface::{RandomSurface, random_surface, random_surfaces};

use crate::physics::heightfield::HeightfieldError;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rustfft::FftPlanner;
use rustfft::num_complex::Complex64;
use thiserror::Error;

/// Why a synthetic surface or scan cannot be made as asked.
#[derive(Debug, Error, PartialEq)]
pub enum SynthError {
    #[error("invalid {what}: {why} (got {got})")]
    BadParameter { what: String, why: String, got: f64 },
    #[error("{0}")]
    Unusable(String),
    #[error(transparent)]
    Heightfield(#[from] HeightfieldError),
}

impl SynthError {
    pub(crate) fn bad(what: &str, why: &str, got: f64) -> Self {
        SynthError::BadParameter {
            what: what.into(),
            why: why.into(),
            got,
        }
    }
}

/// Shape of the height autocorrelation `C(d)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Acf {
    /// `σ² exp(−d²/T²)`.
    Gaussian,
    /// `σ² exp(−|d|/T)` (non-differentiable surface).
    Exponential,
}

impl Acf {
    /// Normalised autocorrelation `C(d)/σ²` at lag `d` (um) for correlation length `t` (um).
    pub fn rho(self, d: f64, t: f64) -> f64 {
        match self {
            Acf::Gaussian => (-(d * d) / (t * t)).exp(),
            Acf::Exponential => (-d.abs() / t).exp(),
        }
    }
}

/// `lines` profiles of `points` samples over `length` um of a Gaussian process with height std
/// `sigma` (um) and Gaussian ACF of correlation length `t` (um).
pub fn gaussian_profiles(
    sigma: f64,
    t: f64,
    lines: usize,
    points: usize,
    length: f64,
    seed: u64,
) -> Vec<Vec<f64>> {
    profiles(Acf::Gaussian, sigma, t, lines, points, length, seed)
}

/// As [`gaussian_profiles`] with the exponential ACF `σ² exp(−|d|/T)`.
pub fn exponential_profiles(
    sigma: f64,
    t: f64,
    lines: usize,
    points: usize,
    length: f64,
    seed: u64,
) -> Vec<Vec<f64>> {
    profiles(Acf::Exponential, sigma, t, lines, points, length, seed)
}

/// Spectral synthesis (see the module docs). Sample spacing `length / points`.
///
/// # Panics
/// If `points < 2` or `length`, `t` are not positive (programmer error: test inputs).
pub fn profiles(
    acf: Acf,
    sigma: f64,
    t: f64,
    lines: usize,
    points: usize,
    length: f64,
    seed: u64,
) -> Vec<Vec<f64>> {
    assert!(
        points >= 2 && length > 0.0 && t > 0.0,
        "bad synthesis parameters"
    );
    let dx = length / points as f64;
    let n = (4 * points).next_power_of_two();
    // Spectrum of the sampled periodic ACF: S_k = Σ_d C(d) e^{-2πi kd/n}, real and even.
    let mut planner = FftPlanner::<f64>::new();
    let fft = planner.plan_fft_forward(n);
    let mut spec: Vec<Complex64> = (0..n)
        .map(|i| {
            let d = i.min(n - i) as f64 * dx;
            Complex64::new(sigma * sigma * acf.rho(d, t), 0.0)
        })
        .collect();
    fft.process(&mut spec);
    // Amplitudes so that z_j = Re/Im Σ_k A_k ξ_k e^{2πi kj/n} has covariance C (ξ complex normal).
    let amp: Vec<f64> = spec
        .iter()
        .map(|s| (s.re.max(0.0) / n as f64).sqrt())
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(lines);
    let mut buf = vec![Complex64::new(0.0, 0.0); n];
    while out.len() < lines {
        for (b, a) in buf.iter_mut().zip(&amp) {
            let re: f64 = StandardNormal.sample(&mut rng);
            let im: f64 = StandardNormal.sample(&mut rng);
            *b = Complex64::new(re * a, im * a);
        }
        // The sign of the exponent does not matter for a real even spectrum.
        fft.process(&mut buf);
        out.push(buf[..points].iter().map(|c| c.re).collect());
        if out.len() < lines {
            out.push(buf[..points].iter().map(|c| c.im).collect());
        }
    }
    out
}

/// Adds an independent random offset (std `std` um) to each line: inter-scanline drift.
pub fn add_drift(lines: &mut [Vec<f64>], std: f64, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for line in lines {
        let d: f64 = StandardNormal.sample(&mut rng);
        line.iter_mut().for_each(|z| *z += std * d);
    }
}

/// Adds the same slope (um per um) along every line, sample spacing `dx` um: head tilt.
pub fn add_tilt(lines: &mut [Vec<f64>], slope: f64, dx: f64) {
    for line in lines {
        for (i, z) in line.iter_mut().enumerate() {
            *z += slope * dx * i as f64;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sample covariance at `lag`, using the known zero mean (a per-line mean would bias it).
    fn sample_acf(lines: &[Vec<f64>], lag: usize) -> f64 {
        let mut s = 0.0;
        let mut n = 0usize;
        for l in lines {
            for i in 0..l.len() - lag {
                s += l[i] * l[i + lag];
                n += 1;
            }
        }
        s / n as f64
    }

    #[test]
    fn synthesised_profiles_have_the_requested_covariance() {
        let (sigma, t) = (0.2, 1.0);
        let lines = gaussian_profiles(sigma, t, 128, 2048, 40.0, 7);
        assert_eq!(lines.len(), 128);
        let dx = 40.0 / 2048.0;
        for lag in [0usize, 25, 51] {
            let want = sigma * sigma * Acf::Gaussian.rho(lag as f64 * dx, t);
            let got = sample_acf(&lines, lag);
            // 128 lines of 40 um with T = 1 um: ~3 % scatter of the variance.
            assert!(
                (got - want).abs() < 0.07 * sigma * sigma,
                "lag {lag}: {got} vs {want}"
            );
        }
        // Exponential ACF: the one-sample structure function 2σ²(1 − e^{−dx/T}) is what the
        // phase steps see; it must hold to a few %, not be smoothed away by aliasing.
        let (sigma, t) = (0.3, 3.0);
        let lines = exponential_profiles(sigma, t, 128, 2048, 40.0, 8);
        let mut sf = 0.0;
        let mut n = 0;
        for l in &lines {
            for w in l.windows(2) {
                sf += (w[1] - w[0]).powi(2);
                n += 1;
            }
        }
        let got = sf / n as f64;
        let want = 2.0 * sigma * sigma * (1.0 - (-dx / t).exp());
        assert!((got / want - 1.0).abs() < 0.02, "{got} vs {want}");
    }

    #[test]
    fn same_seed_same_profiles_and_drift_tilt_do_what_they_say() {
        let a = gaussian_profiles(0.1, 1.0, 3, 64, 5.0, 1);
        assert_eq!(a, gaussian_profiles(0.1, 1.0, 3, 64, 5.0, 1));
        assert_ne!(a, gaussian_profiles(0.1, 1.0, 3, 64, 5.0, 2));
        let mut b = a.clone();
        add_drift(&mut b, 1.0, 3);
        let d0 = b[0][0] - a[0][0];
        assert!(
            b[0].iter()
                .zip(&a[0])
                .all(|(x, y)| ((x - y) - d0).abs() < 1e-12)
        );
        let mut c = a.clone();
        add_tilt(&mut c, 0.01, 0.5);
        assert!((c[2][10] - a[2][10] - 0.05).abs() < 1e-12);
    }
}
