//! Independent truth for tests and simulations (PHYSICS.md §6): closed-form Beckmann–Kirchhoff
//! MPSDs of Gaussian random surfaces and a slow, obviously-correct numerical Hankel transform of
//! any isotropic MACF. Nothing here shares code with the estimator in [`super::predict`].
//!
//! For a Gaussian surface (height std σ, ACF `σ² exp(−r²/T²)`, `g = (2k hz σ)²`) the expected
//! MPSD per unit area is `(2π)² e^{−g} δ²(u) + e^{−g} Σ_{m≥1} (g^m/m!) (π T²/m) e^{−|u|²T²/(4m)}`
//! (um²). The series is summed in log space, so `g` from 1e-4 to 1e3 is fine. Over a W × W
//! Kirchhoff window the delta becomes the window's mean-field term `e^{−g} W² sinc²(u_x W/2)
//! sinc²(u_y W/2)`; the diffuse series is used unconvolved (its lobe is far wider than 2π/W).

use super::fresnel;
use super::geometry::InPlane;
use num_complex::Complex64;

/// Sums `exp(log_term(m))` for m = 1, 2, … by log-sum-exp, stopping once the terms (which peak
/// near m ≈ g) have fallen 40 e-folds below the largest.
fn log_series(g: f64, log_term: impl Fn(f64) -> f64) -> f64 {
    let m_peak = g.max(1.0);
    let m_max = (m_peak + 40.0 * m_peak.sqrt() + 60.0).ceil() as usize;
    let logs: Vec<f64> = (1..=m_max).map(|m| log_term(m as f64)).collect();
    let top = logs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    if top == f64::NEG_INFINITY {
        return 0.0;
    }
    top.exp() * logs.iter().map(|l| (l - top).exp()).sum::<f64>()
}

/// `ln(e^{−g} g^m / m!)`.
fn log_poisson(g: f64, m: f64) -> f64 {
    -g + m * g.ln() - libm::lgamma(m + 1.0)
}

/// Diffuse 2D MPSD per unit area (um²) of an isotropic Gaussian surface at |u| (rad/um).
pub fn gaussian_mpsd_2d(g: f64, t: f64, u: f64) -> f64 {
    gaussian_mpsd_2d_aniso(g, t, t, u, 0.0)
}

/// Anisotropic variant, ACF `σ² exp(−x²/Tx² − y²/Ty²)`: `π T²` → `π Tx Ty`,
/// `|u|² T²` → `ux² Tx² + uy² Ty²`.
pub fn gaussian_mpsd_2d_aniso(g: f64, tx: f64, ty: f64, ux: f64, uy: f64) -> f64 {
    let q = (ux * tx).powi(2) + (uy * ty).powi(2);
    let area = std::f64::consts::PI * tx * ty;
    log_series(g, |m| log_poisson(g, m) + (area / m).ln() - q / (4.0 * m))
}

/// Diffuse 1D MPSD projection per unit length (um) at ω (rad/um):
/// `e^{−g} Σ (g^m/m!) T √(π/m) e^{−ω²T²/(4m)}`.
pub fn gaussian_mpsd_1d(g: f64, t: f64, omega: f64) -> f64 {
    let pi = std::f64::consts::PI;
    log_series(g, |m| {
        log_poisson(g, m) + (t * (pi / m).sqrt()).ln() - (omega * t).powi(2) / (4.0 * m)
    })
}

/// Expected periodogram per unit area of a `wx × wy` Kirchhoff window (um, the diffuse part)
/// of an isotropic Gaussian surface: `F{Λ_W R_diffuse}(u)` with the window's triangle
/// `Λ_W = (1 − |x|/wx)(1 − |y|/wy)`, what a windowed estimate (`kirchhoff2d`, the MACF route)
/// converges to. Every term of the series is separable, `e^{−m|x|²/T²} = e^{−mx²/T²}
/// e^{−my²/T²}`, so it is `e^{−g} Σ (g^m/m!) h_m(u_x; wx) h_m(u_y; wy)` with the 1D integrals
/// `h_m(u; W) = 2∫₀^W (1 − x/W) e^{−mx²/T²} cos(ux) dx` by composite Gauss–Legendre. Slow on
/// purpose. As `W → ∞` it tends to [`gaussian_mpsd_2d`].
pub fn gaussian_mpsd_2d_windowed(g: f64, t: f64, wx: f64, wy: f64, ux: f64, uy: f64) -> f64 {
    let h = |m: f64, u: f64, w: f64| {
        // e^{−m x²/T²} is below e^{−50} beyond 7.1 T/√m.
        let reach = (7.1 * t / m.sqrt()).min(w);
        let panel = (t / m.sqrt() / 8.0).min(std::f64::consts::PI / (4.0 * u.abs().max(1e-300)));
        let panels = (reach / panel).ceil().max(1.0) as usize;
        let step = reach / panels as f64;
        let mut sum = 0.0;
        for p in 0..panels {
            let mid = (p as f64 + 0.5) * step;
            for (x, wgt) in GL8 {
                let x = mid + 0.5 * step * x;
                sum += wgt * (1.0 - x / w) * (-m * x * x / (t * t)).exp() * (u * x).cos();
            }
        }
        sum * step
    };
    let m_peak = g.max(1.0);
    let m_max = (m_peak + 40.0 * m_peak.sqrt() + 60.0).ceil() as usize;
    (1..=m_max)
        .map(|m| {
            let m = m as f64;
            log_poisson(g, m).exp() * h(m, ux, wx) * h(m, uy, wy)
        })
        .sum()
}

/// `sin x / x`.
pub fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-8 {
        1.0 - x * x / 6.0
    } else {
        x.sin() / x
    }
}

/// Mean-field (coherent) term of a W × W Kirchhoff window per unit area, um²:
/// `c W² sinc²(u_x W/2) sinc²(u_y W/2)`, `c = |E[m]|²`.
pub fn coherent_window(c: f64, window: f64, ux: f64, uy: f64) -> f64 {
    c * window * window * sinc(ux * window / 2.0).powi(2) * sinc(uy * window / 2.0).powi(2)
}

/// Roughness parameter `g = (2 k hz σ)²` for wavelength λ (um), hz and σ (um).
pub fn roughness_g(sigma: f64, hz: f64, wavelength: f64) -> f64 {
    let k = 2.0 * std::f64::consts::PI / wavelength;
    (2.0 * k * hz * sigma).powi(2)
}

/// Flux Φ (um², G = 1, Eq. 4.6) of an isotropic Gaussian surface in the in-plane sweep:
/// `[(1 + l·v)/hz]² · (|F⊥|² + |F∥|²)/2 · (diffuse + coherent)`, the coherent term over a
/// `window` × `window` Kirchhoff window (pass 0 to leave it out). Angles in rad, lengths in um.
pub fn beckmann_flux(
    sigma: f64,
    t: f64,
    theta_v: f64,
    theta_l: f64,
    wavelength: f64,
    index: Complex64,
    window: f64,
) -> f64 {
    let geo = InPlane::new(theta_v, theta_l);
    let k = 2.0 * std::f64::consts::PI / wavelength;
    let g = roughness_g(sigma, geo.half.hz, wavelength);
    let u = geo.frequency(k);
    let p = gaussian_mpsd_2d(g, t, u) + coherent_window((-g).exp(), window, u, 0.0);
    geo.geometric_factor() * fresnel::unpolarised(geo.cos_incidence(), index) * p
}

/// 8-point Gauss–Legendre nodes and weights on [−1, 1].
const GL8: [(f64, f64); 8] = [
    (-0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
    (-0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (-0.525_532_409_916_329, 0.313_706_645_877_887),
    (-0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.525_532_409_916_329, 0.313_706_645_877_887),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
];

/// 2D Fourier transform of an isotropic function at |u|, by the Hankel transform
/// `2π ∫₀^{r_max} f(r) J₀(u r) r dr`, composite 8-point Gauss–Legendre on panels no wider than
/// `panel` (um, resolve f's own scale with it) nor an eighth of a J₀ oscillation. Slow on purpose.
pub fn hankel(f: impl Fn(f64) -> f64, u: f64, r_max: f64, panel: f64) -> f64 {
    let wave = if u.abs() > 0.0 {
        std::f64::consts::PI / (4.0 * u.abs())
    } else {
        f64::INFINITY
    };
    let h = panel.min(wave);
    let panels = (r_max / h).ceil().max(1.0) as usize;
    let h = r_max / panels as f64;
    let mut sum = 0.0;
    for p in 0..panels {
        let mid = (p as f64 + 0.5) * h;
        for (x, w) in GL8 {
            let r = mid + 0.5 * h * x;
            sum += w * f(r) * libm::j0(u * r) * r;
        }
    }
    2.0 * std::f64::consts::PI * sum * 0.5 * h
}

/// Diffuse MACF of a Gaussian-process surface with normalised height ACF `rho(r)`:
/// `exp(−g(1 − ρ(r))) − e^{−g}`, written as `e^{−g}(e^{gρ} − 1)` to stay exact for small g.
pub fn diffuse_macf(g: f64, rho: f64) -> f64 {
    (-g).exp() * (g * rho).exp_m1()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn series_obeys_the_sum_rule() {
        // ∫ P̄ d²u/(2π)² = 1 − e^{−g} for the diffuse part: 2π ∫ P u du /(2π)².
        for g in [1e-4_f64, 0.5, 10.0, 60.0, 1e3] {
            let t = 1.0;
            let umax = 40.0 * (g.max(1.0)).sqrt() / t;
            let n = 20000;
            let h = umax / n as f64;
            let s: f64 = (0..n)
                .map(|i| {
                    let u = (i as f64 + 0.5) * h;
                    gaussian_mpsd_2d(g, t, u) * u * h
                })
                .sum::<f64>()
                / (2.0 * PI);
            let want = -(-g).exp_m1();
            assert!(
                (s - want).abs() < 1e-6 * want.max(1e-4) + 1e-9,
                "g={g}: {s} vs {want}"
            );
        }
    }

    #[test]
    fn rough_limit_is_the_beckmann_slope_distribution() {
        // g ≳ 50: P̄ → (π T²/g) exp(−u² T²/(4g)).
        let (g, t) = (400.0, 2.0);
        for u in [0.0, 5.0, 15.0] {
            let want = PI * t * t / g * (-(u * t) * (u * t) / (4.0 * g)).exp();
            let got = gaussian_mpsd_2d(g, t, u);
            assert!((got / want - 1.0).abs() < 0.01, "u={u}: {got} vs {want}");
        }
    }

    #[test]
    fn series_matches_a_numerical_hankel_transform() {
        for (g, t) in [(0.3, 1.0), (12.0, 2.0), (55.0, 1.5)] {
            let f = |r: f64| diffuse_macf(g, (-(r * r) / (t * t)).exp());
            for u in [0.0, 0.7, 3.0, 9.0] {
                let num = hankel(f, u, 8.0 * t, t / 50.0);
                let ser = gaussian_mpsd_2d(g, t, u);
                let peak = gaussian_mpsd_2d(g, t, 0.0);
                assert!(
                    (num - ser).abs() < 1e-7 * peak,
                    "g={g} u={u}: {num} vs {ser}"
                );
            }
        }
    }

    #[test]
    fn one_d_series_is_the_projection_of_the_two_d_series() {
        // prj P(ω) = ∫ P(ω, v) dv/(2π) — the 1D spectrum per unit length.
        let (g, t) = (8.0, 1.3);
        for w in [0.0, 1.0, 4.0] {
            let n = 4000;
            let vmax = 30.0;
            let h = 2.0 * vmax / n as f64;
            let s: f64 = (0..n)
                .map(|i| {
                    let v = -vmax + (i as f64 + 0.5) * h;
                    gaussian_mpsd_2d(g, t, (w * w + v * v).sqrt()) * h
                })
                .sum::<f64>()
                / (2.0 * PI);
            let d = gaussian_mpsd_1d(g, t, w);
            assert!((s / d - 1.0).abs() < 1e-8, "{s} vs {d}");
        }
    }

    #[test]
    fn windowed_series_tends_to_the_series_and_has_the_window_bias() {
        let (g, t) = (30.0, 1.5);
        for u in [0.0, 3.0, 8.0] {
            let inf = gaussian_mpsd_2d(g, t, u);
            let big = gaussian_mpsd_2d_windowed(g, t, 1e4, 1e4, u, 0.0);
            assert!((big / inf - 1.0).abs() < 1e-4, "u={u}: {big} vs {inf}");
        }
        // At u = 0 and large g, R ≈ exp(−g r²/T²): the triangle removes 2 E|x|/W with
        // E|x| = T/√(πg) (the half-normal mean of the x marginal).
        let w = 20.0;
        let got = gaussian_mpsd_2d_windowed(g, t, w, w, 0.0, 0.0) / gaussian_mpsd_2d(g, t, 0.0);
        let want = 1.0 - 2.0 * t / (PI * g).sqrt() / w;
        assert!((got - want).abs() < 2e-3, "{got} vs {want}");
    }

    #[test]
    fn extreme_g_stays_finite() {
        for g in [1e-4, 1e3] {
            let v = gaussian_mpsd_2d(g, 1.0, 0.5);
            assert!(v.is_finite() && v >= 0.0);
        }
        // Anisotropic with Tx = Ty is the isotropic series.
        let a = gaussian_mpsd_2d_aniso(20.0, 1.5, 1.5, 1.0, 2.0);
        assert!((a / gaussian_mpsd_2d(20.0, 1.5, 5.0_f64.sqrt()) - 1.0).abs() < 1e-12);
    }
}
