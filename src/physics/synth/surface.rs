//! Gaussian random surfaces on a 2D grid by spectral synthesis (PHYSICS.md §6).
//!
//! A [`RandomSurface`] names the height ACF `σ² ρ(x, y)`: Gaussian
//! `ρ = exp(−x'²/Tx² − y'²/Ty²)` or exponential `ρ = exp(−√(x'²/Tx² + y'²/Ty²))`, with
//! `(x', y')` the lag rotated by `angle` into the principal axes (isotropic when `Tx = Ty`).
//! [`random_surfaces`] draws two independent realisations on an `nx × ny` grid that is
//! periodic over the map (period `nx·dx × ny·dy`):
//!
//! 1. sample `σ² ρ` at the signed periodic lags (`i` and `i − nx` are the same lag; at exactly
//!    half the period both signs are averaged so the table stays even);
//! 2. its 2D DFT `S_k` is real and even; the amplitudes are `A_k = √(max(S_k, 0)/(nx·ny))`;
//! 3. `Σ_k A_k ξ_k e^{2πi k·j/n}` with `ξ_k` standard complex normal (real and imaginary
//!    parts N(0, 1)) has real and imaginary parts that are independent and have exactly the
//!    sampled periodic covariance, so one complex 2D FFT gives two surfaces.
//!
//! Periodic maps make the statistics homogeneous (every window is alike) and let the flake
//! model wrap flakes across the edges; the wrap changes the covariance only at lags near half
//! the period, far beyond any correlation length used here. Lengths in um. Seeded ChaCha: the
//! same seed gives the same surfaces on every machine.

use super::{Acf, SynthError};
use crate::physics::Heightfield;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use rustfft::FftPlanner;
use rustfft::num_complex::Complex64;

/// Largest grid synthesised (points): the complex work buffer is 16 bytes a point.
pub const MAX_POINTS: usize = 1 << 26;

/// Height statistics of a Gaussian random surface. Lengths in um, `angle` in rad.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RandomSurface {
    pub acf: Acf,
    /// Height standard deviation σ, um.
    pub sigma: f64,
    /// Correlation length along the first principal axis, um.
    pub tx: f64,
    /// Correlation length along the second principal axis, um.
    pub ty: f64,
    /// Angle of the first principal axis from the map's x axis, rad.
    pub angle: f64,
}

impl RandomSurface {
    /// Isotropic surface with correlation length `t`.
    pub fn isotropic(acf: Acf, sigma: f64, t: f64) -> Self {
        RandomSurface {
            acf,
            sigma,
            tx: t,
            ty: t,
            angle: 0.0,
        }
    }

    /// Normalised ACF `ρ(x, y)` at lag `(x, y)` um in map coordinates.
    pub fn rho(&self, x: f64, y: f64) -> f64 {
        let (s, c) = self.angle.sin_cos();
        let (xp, yp) = (x * c + y * s, -x * s + y * c);
        let q = (xp / self.tx).powi(2) + (yp / self.ty).powi(2);
        match self.acf {
            Acf::Gaussian => (-q).exp(),
            Acf::Exponential => (-q.sqrt()).exp(),
        }
    }

    fn check(&self) -> Result<(), SynthError> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !(self.sigma.is_finite() && self.sigma >= 0.0) {
            return Err(SynthError::bad("sigma", "must be ≥ 0 um", self.sigma));
        }
        if !ok(self.tx) || !ok(self.ty) {
            return Err(SynthError::bad(
                "correlation length",
                "must be > 0 um",
                self.tx.min(self.ty),
            ));
        }
        if !self.angle.is_finite() {
            return Err(SynthError::bad("angle", "must be finite", self.angle));
        }
        Ok(())
    }
}

/// Checks a grid request; `Ok` when it can be synthesised.
pub(crate) fn check_grid(nx: usize, ny: usize, dx: f64, dy: f64) -> Result<(), SynthError> {
    if nx < 2 || ny < 2 {
        return Err(SynthError::bad(
            "grid",
            "needs at least 2 × 2 points",
            nx.min(ny) as f64,
        ));
    }
    if nx.saturating_mul(ny) > MAX_POINTS {
        return Err(SynthError::bad(
            "grid",
            &format!("{nx} × {ny} exceeds {MAX_POINTS} points"),
            (nx * ny) as f64,
        ));
    }
    if !(dx.is_finite() && dx > 0.0 && dy.is_finite() && dy > 0.0) {
        return Err(SynthError::bad("spacing", "must be > 0 um", dx.min(dy)));
    }
    Ok(())
}

/// Two independent realisations of `spec` on an `nx × ny` grid with spacings `dx`, `dy` um,
/// row-major heights in um (see the module docs).
pub fn random_surfaces(
    spec: &RandomSurface,
    nx: usize,
    ny: usize,
    dx: f64,
    dy: f64,
    seed: u64,
) -> Result<[Vec<f64>; 2], SynthError> {
    spec.check()?;
    check_grid(nx, ny, dx, dy)?;
    let signed = |i: usize, n: usize| -> [f64; 2] {
        // Lags of index i on a periodic axis: both signs at exactly half the period.
        if 2 * i == n {
            [i as f64, -(i as f64)]
        } else if 2 * i < n {
            [i as f64, i as f64]
        } else {
            [i as f64 - n as f64, i as f64 - n as f64]
        }
    };
    let var = spec.sigma * spec.sigma;
    let mut buf: Vec<Complex64> = (0..nx * ny)
        .into_par_iter()
        .map(|k| {
            let (lx, ly) = (signed(k % nx, nx), signed(k / nx, ny));
            let mut s = 0.0;
            for x in lx {
                for y in ly {
                    s += spec.rho(x * dx, y * dy);
                }
            }
            Complex64::new(var * s / 4.0, 0.0)
        })
        .collect();
    let mut planner = FftPlanner::<f64>::new();
    fft2(&mut planner, &mut buf, nx, ny, true);
    let norm = (nx * ny) as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for b in &mut buf {
        let a = (b.re.max(0.0) / norm).sqrt();
        let re: f64 = StandardNormal.sample(&mut rng);
        let im: f64 = StandardNormal.sample(&mut rng);
        *b = Complex64::new(a * re, a * im);
    }
    // The sign of the exponent does not matter for a real even spectrum.
    fft2(&mut planner, &mut buf, nx, ny, true);
    Ok([
        buf.iter().map(|c| c.re).collect(),
        buf.iter().map(|c| c.im).collect(),
    ])
}

/// One realisation of `spec` as a [`Heightfield`] labelled `label`.
pub fn random_surface(
    label: &str,
    spec: &RandomSurface,
    nx: usize,
    ny: usize,
    dx: f64,
    dy: f64,
    seed: u64,
) -> Result<Heightfield, SynthError> {
    let [z, _] = random_surfaces(spec, nx, ny, dx, dy, seed)?;
    Ok(Heightfield::new(label, nx, ny, dx, dy, z)?)
}

/// In-place 2D DFT of a row-major `nx × ny` grid (forward `e^{−2πi k·j/n}`, or inverse
/// without the 1/n factor): all rows in one batched call per thread, then the columns
/// through a transpose.
pub(crate) fn fft2(
    planner: &mut FftPlanner<f64>,
    buf: &mut [Complex64],
    nx: usize,
    ny: usize,
    forward: bool,
) {
    let plan = |p: &mut FftPlanner<f64>, n: usize| {
        if forward {
            p.plan_fft_forward(n)
        } else {
            p.plan_fft_inverse(n)
        }
    };
    let (fx, fy) = (plan(planner, nx), plan(planner, ny));
    let rows = |b: &mut [Complex64], fft: &std::sync::Arc<dyn rustfft::Fft<f64>>, n: usize| {
        let chunk = n * (b.len() / n / rayon::current_num_threads().max(1)).max(1);
        b.par_chunks_mut(chunk).for_each(|c| {
            let mut scratch = vec![Complex64::new(0.0, 0.0); fft.get_inplace_scratch_len()];
            fft.process_with_scratch(c, &mut scratch);
        });
    };
    rows(buf, &fx, nx);
    let mut t = transpose(buf, nx, ny);
    rows(&mut t, &fy, ny);
    let back = transpose(&t, ny, nx);
    buf.copy_from_slice(&back);
}

/// `nx × ny` row-major → `ny × nx` row-major, in cache-sized tiles.
fn transpose(a: &[Complex64], nx: usize, ny: usize) -> Vec<Complex64> {
    const TILE: usize = 32;
    let mut out = vec![Complex64::new(0.0, 0.0); a.len()];
    out.par_chunks_mut(ny * TILE)
        .enumerate()
        .for_each(|(tile_row, chunk)| {
            // `chunk` holds output rows i = tile_row·TILE .. (one per input column i).
            let i0 = tile_row * TILE;
            let rows = chunk.len() / ny;
            for j0 in (0..ny).step_by(TILE) {
                for j in j0..(j0 + TILE).min(ny) {
                    for di in 0..rows {
                        chunk[di * ny + j] = a[j * nx + i0 + di];
                    }
                }
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sample covariance at lag `(lx, ly)` grid steps, periodic, known zero mean.
    fn cov(z: &[f64], nx: usize, ny: usize, lx: usize, ly: usize) -> f64 {
        let mut s = 0.0;
        for j in 0..ny {
            for i in 0..nx {
                s += z[j * nx + i] * z[((j + ly) % ny) * nx + (i + lx) % nx];
            }
        }
        s / (nx * ny) as f64
    }

    #[test]
    fn fft2_matches_a_direct_dft() {
        let (nx, ny) = (6, 4);
        let a: Vec<Complex64> = (0..nx * ny)
            .map(|k| Complex64::new((k as f64 * 0.7).sin(), (k as f64 * 0.3).cos()))
            .collect();
        let mut b = a.clone();
        fft2(&mut FftPlanner::new(), &mut b, nx, ny, true);
        for (p, q) in [(0usize, 0usize), (1, 2), (5, 3)] {
            let mut want = Complex64::new(0.0, 0.0);
            for j in 0..ny {
                for i in 0..nx {
                    let ph = -2.0
                        * std::f64::consts::PI
                        * (p as f64 * i as f64 / nx as f64 + q as f64 * j as f64 / ny as f64);
                    want += a[j * nx + i] * Complex64::from_polar(1.0, ph);
                }
            }
            assert!((b[q * nx + p] - want).norm() < 1e-12, "({p}, {q})");
        }
    }

    #[test]
    fn anisotropic_surfaces_have_the_requested_covariance() {
        let spec = RandomSurface {
            acf: Acf::Gaussian,
            sigma: 0.2,
            tx: 1.0,
            ty: 2.5,
            angle: 0.0,
        };
        let (nx, ny, d) = (512, 512, 0.2);
        let [a, b] = random_surfaces(&spec, nx, ny, d, d, 3).unwrap();
        let var = spec.sigma * spec.sigma;
        // 102 × 102 um with Tx Ty = 2.5 um²: the sample variance scatters by
        // √(2 · (π Tx Ty/2)/A) ≈ 2.7 % per realisation (lag products alike).
        for (lx, ly) in [(0usize, 0usize), (5, 0), (0, 5), (0, 12), (4, 4)] {
            let want = var * spec.rho(lx as f64 * d, ly as f64 * d);
            for z in [&a, &b] {
                let got = cov(z, nx, ny, lx, ly);
                assert!(
                    (got - want).abs() < 0.1 * var,
                    "lag ({lx}, {ly}): {got} vs {want}"
                );
            }
        }
        // The two halves are independent.
        let cross: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum::<f64>() / a.len() as f64;
        assert!(cross.abs() < 0.05 * var, "{cross}");
        // Rotating the axes by 90° swaps the correlation lengths.
        let rot = RandomSurface {
            angle: std::f64::consts::FRAC_PI_2,
            ..spec
        };
        assert!((rot.rho(0.0, 1.0) - spec.rho(1.0, 0.0)).abs() < 1e-12);
    }

    #[test]
    fn exponential_surface_keeps_its_one_step_structure_function() {
        let spec = RandomSurface::isotropic(Acf::Exponential, 0.3, 3.0);
        let (n, d) = (512, 0.05);
        let [z, _] = random_surfaces(&spec, n, n, d, d, 9).unwrap();
        let mut sf = 0.0;
        for j in 0..n {
            for i in 0..n - 1 {
                sf += (z[j * n + i + 1] - z[j * n + i]).powi(2);
            }
        }
        let got = sf / (n * (n - 1)) as f64;
        let want = 2.0 * 0.09 * (1.0 - (-d / 3.0_f64).exp());
        assert!((got / want - 1.0).abs() < 0.03, "{got} vs {want}");
    }

    #[test]
    fn same_seed_same_surface_and_bad_specs_are_refused() {
        let spec = RandomSurface::isotropic(Acf::Gaussian, 0.1, 1.0);
        let a = random_surfaces(&spec, 16, 8, 0.2, 0.2, 1).unwrap();
        assert_eq!(a, random_surfaces(&spec, 16, 8, 0.2, 0.2, 1).unwrap());
        assert_ne!(a, random_surfaces(&spec, 16, 8, 0.2, 0.2, 2).unwrap());
        let bad = RandomSurface { tx: 0.0, ..spec };
        assert!(random_surfaces(&bad, 16, 8, 0.2, 0.2, 1).is_err());
        assert!(random_surfaces(&spec, 1, 8, 0.2, 0.2, 1).is_err());
        assert!(random_surfaces(&spec, 16, 8, -0.2, 0.2, 1).is_err());
    }
}
