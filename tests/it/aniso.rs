//! Integration tests: anisotropic surfaces. The MACF route with profiles along several
//! directions against the analytic anisotropic Beckmann–Kirchhoff series (PHYSICS.md §6),
//! both circumferential schemes, fixed seeds.
//!
//! Profiles need no 2D synthesis: a cut along direction β of the Gaussian surface with ACF
//! `σ² exp(−x'²/Tx² − y'²/Ty²)` (axes x', y' rotated by ψ from the sample's) is a 1D Gaussian
//! process with ACF `σ² exp(−d²(cos²(β−ψ)/Tx² + sin²(β−ψ)/Ty²))`, which the 1D generator makes.

use gonio::physics::geometry::InPlane;
use gonio::physics::{Interpolation, Method, PredictRequest, Prediction, ProfileSet, predict};
use gonio::physics::{fresnel, synth, truth};
use num_complex::Complex64;

const THETA_V_DEG: f64 = 24.6;
const AL: Complex64 = Complex64::new(0.8126, 6.0481);
const WAVELENGTH: f64 = 0.5;

/// An anisotropic Gaussian surface: height std σ, correlation lengths along its own axes,
/// axes rotated by ψ (rad) from the sample's x axis.
#[derive(Clone, Copy, Debug)]
struct Surface {
    sigma: f64,
    tx: f64,
    ty: f64,
    psi: f64,
}

impl Surface {
    /// Correlation length of the 1D cut along β (rad).
    fn length_along(&self, beta: f64) -> f64 {
        let a = beta - self.psi;
        (a.cos().powi(2) / (self.tx * self.tx) + a.sin().powi(2) / (self.ty * self.ty))
            .sqrt()
            .recip()
    }

    /// Scan lines along each direction (degrees), `lines` × `points` over `length` um, with
    /// per-line drift (which the MACF ignores by construction).
    fn profiles(
        &self,
        directions_deg: &[f64],
        lines: usize,
        points: usize,
        length: f64,
        seed: u64,
    ) -> Vec<ProfileSet> {
        let dx = length / points as f64;
        directions_deg
            .iter()
            .enumerate()
            .map(|(i, &deg)| {
                let t = self.length_along(deg.to_radians());
                let mut z = synth::gaussian_profiles(
                    self.sigma,
                    t,
                    lines,
                    points,
                    length,
                    seed + 10 * i as u64,
                );
                synth::add_drift(&mut z, 0.3, seed + 10 * i as u64 + 1);
                ProfileSet::new(format!("β={deg}°"), deg.to_radians(), "batch", dx, &z).unwrap()
            })
            .collect()
    }

    /// Φ (um², G = 1) of Eq. 4.6 by the anisotropic series at θl, sample azimuth φ, over a
    /// `window`-wide Kirchhoff window.
    fn flux(&self, theta_l: f64, phi: f64, window: f64) -> f64 {
        let geo = InPlane::new(THETA_V_DEG.to_radians(), theta_l);
        let k = std::f64::consts::TAU / WAVELENGTH;
        let g = truth::roughness_g(self.sigma, geo.half.hz, WAVELENGTH);
        let u = geo.frequency(k);
        let (ux, uy) = (u * phi.cos(), u * phi.sin());
        // Into the surface's own axes.
        let (s, c) = self.psi.sin_cos();
        let (ua, ub) = (ux * c + uy * s, -ux * s + uy * c);
        let p = truth::gaussian_mpsd_2d_aniso(g, self.tx, self.ty, ua, ub)
            + truth::coherent_window((-g).exp(), window, ux, uy);
        geo.geometric_factor() * fresnel::unpolarised(geo.cos_incidence(), AL) * p
    }
}

/// θl = −60:10:1 degrees.
fn sweep() -> Vec<f64> {
    (0..=70).map(|i| (-60.0 + i as f64).to_radians()).collect()
}

fn request(azimuths_deg: &[f64], interpolation: Interpolation) -> PredictRequest {
    PredictRequest {
        method: Method::Macf,
        theta_v: THETA_V_DEG.to_radians(),
        theta_l: sweep(),
        wavelength: WAVELENGTH,
        index: AL,
        azimuths: azimuths_deg.iter().map(|d| d.to_radians()).collect(),
        interpolation,
        accuracy: Default::default(),
        microfacet: Default::default(),
    }
}

/// NRMSE per curve (relative to each truth's peak) after ONE least-squares scale common to
/// all curves, fitted on peak-normalised curves (the lab fixes G once per material).
fn nrmse_common_scale(p: &Prediction, surface: &Surface, window: f64) -> Vec<f64> {
    let runs: Vec<(Vec<f64>, Vec<f64>, f64)> = p
        .curves
        .iter()
        .map(|c| {
            let want: Vec<f64> = p
                .theta_l
                .iter()
                .map(|&t| surface.flux(t, c.azimuth, window))
                .collect();
            let peak = want.iter().cloned().fold(0.0, f64::max);
            (c.intensity.clone(), want, peak)
        })
        .collect();
    let (mut num, mut den) = (0.0, 0.0);
    for (got, want, peak) in &runs {
        for (g, w) in got.iter().zip(want) {
            num += g * w / (peak * peak);
            den += g * g / (peak * peak);
        }
    }
    let scale = num / den;
    runs.iter()
        .map(|(got, want, peak)| {
            let ms = got
                .iter()
                .zip(want)
                .map(|(g, w)| (g * scale - w).powi(2))
                .sum::<f64>()
                / want.len() as f64;
            ms.sqrt() / peak
        })
        .collect()
}

#[test]
fn a_2_to_1_anisotropic_gaussian_is_within_3_percent_at_both_azimuths() {
    // Correlation lengths 4 and 2 um along the two scan directions, lines along both (the
    // issue's case); sample azimuths along each. g at specular = 20.9.
    let surface = Surface {
        sigma: 0.2,
        tx: 4.0,
        ty: 2.0,
        psi: 0.0,
    };
    let (lines, points, length) = (512, 4096, 80.0);
    let sets = surface.profiles(&[0.0, 90.0], lines, points, length, 1100);
    let azimuths = [0.0, 90.0];
    let auto = predict(&sets, &request(&azimuths, Interpolation::Auto)).unwrap();
    assert_eq!(
        auto.report.interpolation.used, "elliptic",
        "{:?}",
        auto.report.interpolation
    );
    let linear = predict(&sets, &request(&azimuths, Interpolation::Linear)).unwrap();
    assert_eq!(linear.report.interpolation.used, "linear");
    let e_auto = nrmse_common_scale(&auto, &surface, length);
    let e_linear = nrmse_common_scale(&linear, &surface, length);
    eprintln!(
        "2:1 Gaussian, directions 0°/90°, azimuths 0°/90°: NRMSE elliptic {e_auto:.4?}, linear {e_linear:.4?}"
    );
    for e in &e_auto {
        assert!(*e <= 0.03, "elliptic NRMSE {e_auto:?}");
    }
    assert!(
        e_linear.iter().cloned().fold(0.0, f64::max) > 0.05,
        "linear {e_linear:?}"
    );
    assert!(
        auto.report
            .warnings
            .iter()
            .all(|w| !w.contains("sample azimuth")),
        "{:?}",
        auto.report.warnings
    );
}

#[test]
fn rotated_ellipses_from_three_and_four_directions_at_several_azimuths() {
    // 4:1 rotated by 30° from three directions 60° apart, and 2:1 rotated by −20° from four
    // unevenly spaced directions; sample azimuths off every axis.
    let cases = [
        (
            Surface {
                sigma: 0.15,
                tx: 4.0,
                ty: 1.0,
                psi: 30_f64.to_radians(),
            },
            vec![0.0, 60.0, 120.0],
            1200,
        ),
        (
            Surface {
                sigma: 0.2,
                tx: 3.0,
                ty: 1.5,
                psi: (-20_f64).to_radians(),
            },
            vec![0.0, 40.0, 95.0, 150.0],
            1300,
        ),
    ];
    let (lines, points, length) = (384, 4096, 80.0);
    let azimuths = [0.0, 30.0, 75.0, 120.0];
    for (surface, directions, seed) in cases {
        let sets = surface.profiles(&directions, lines, points, length, seed);
        let ell = predict(&sets, &request(&azimuths, Interpolation::Elliptic)).unwrap();
        assert_eq!(ell.report.interpolation.used, "elliptic");
        let lin = predict(&sets, &request(&azimuths, Interpolation::Linear)).unwrap();
        let (e_ell, e_lin) = (
            nrmse_common_scale(&ell, &surface, length),
            nrmse_common_scale(&lin, &surface, length),
        );
        eprintln!(
            "{surface:?} directions {directions:?}, azimuths {azimuths:?}: NRMSE elliptic {e_ell:.4?}, linear {e_lin:.4?}"
        );
        let worst = |e: &[f64]| e.iter().cloned().fold(0.0, f64::max);
        assert!(worst(&e_ell) <= 0.04, "elliptic {e_ell:?}");
        assert!(
            worst(&e_lin) > 2.0 * worst(&e_ell),
            "linear {e_lin:?} vs elliptic {e_ell:?}"
        );
        assert!(
            ell.report
                .warnings
                .iter()
                .all(|w| !w.contains("sample azimuth")),
            "{:?}",
            ell.report.warnings
        );
    }
}

#[test]
fn two_three_and_four_directions_of_one_rotated_ellipse() {
    // A 2:1 ellipse rotated by 30°: two perpendicular directions assume the axes lie along
    // them (they do not), three and four directions fix the ellipse.
    let surface = Surface {
        sigma: 0.2,
        tx: 3.0,
        ty: 1.5,
        psi: 30_f64.to_radians(),
    };
    let (lines, points, length) = (384, 4096, 80.0);
    let azimuths = [0.0, 60.0, 120.0];
    let mut worst = Vec::new();
    for (directions, seed) in [
        (vec![0.0, 90.0], 1400),
        (vec![0.0, 60.0, 120.0], 1500),
        (vec![0.0, 45.0, 90.0, 135.0], 1600),
    ] {
        let sets = surface.profiles(&directions, lines, points, length, seed);
        let p = predict(&sets, &request(&azimuths, Interpolation::Auto)).unwrap();
        let e = nrmse_common_scale(&p, &surface, length);
        eprintln!(
            "rotated 2:1, {} directions: NRMSE {e:.4?} ({})",
            directions.len(),
            p.report.interpolation.reason
        );
        worst.push(e.iter().cloned().fold(0.0, f64::max));
    }
    assert!(worst[1] <= 0.04 && worst[2] <= 0.04, "{worst:?}");
    assert!(worst[0] > worst[1] && worst[0] > worst[2], "{worst:?}");
}

#[test]
fn isotropic_surfaces_agree_between_the_schemes() {
    // Two and three directions of an isotropic surface: elliptic within 1 % (NRMSE relative
    // to the peak) of the thesis's linear scheme, and on the series.
    let surface = Surface {
        sigma: 0.25,
        tx: 1.5,
        ty: 1.5,
        psi: 0.0,
    };
    let (lines, points, length) = (256, 2048, 40.0);
    for (directions, seed) in [(vec![0.0, 90.0], 1700), (vec![10.0, 70.0, 130.0], 1800)] {
        let sets = surface.profiles(&directions, lines, points, length, seed);
        let azimuths = [0.0, 45.0];
        let ell = predict(&sets, &request(&azimuths, Interpolation::Auto)).unwrap();
        let lin = predict(&sets, &request(&azimuths, Interpolation::Linear)).unwrap();
        for (a, b) in ell.curves.iter().zip(&lin.curves) {
            let peak = b.intensity.iter().cloned().fold(0.0, f64::max);
            let diffs: Vec<f64> = a
                .intensity
                .iter()
                .zip(&b.intensity)
                .map(|(x, y)| (x - y).abs() / peak)
                .collect();
            let rms = (diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64).sqrt();
            let worst = diffs.iter().cloned().fold(0.0, f64::max);
            eprintln!(
                "isotropic, directions {directions:?}, azimuth {}°: elliptic − linear RMS {rms:.4}, max {worst:.4} of the peak",
                b.azimuth.to_degrees()
            );
            // Within 1 % as an NRMSE (the measure), and no single angle beyond 2 %.
            assert!(
                rms <= 0.01 && worst <= 0.02,
                "{directions:?}: {rms} / {worst}"
            );
        }
        for e in nrmse_common_scale(&ell, &surface, length) {
            assert!(e <= 0.03, "{directions:?}: NRMSE {e}");
        }
    }
}

#[test]
fn warnings_name_unconstrained_azimuths_and_asymmetric_single_directions() {
    let surface = Surface {
        sigma: 0.2,
        tx: 2.0,
        ty: 1.0,
        psi: 0.0,
    };
    let (lines, points, length) = (64, 1024, 20.0);
    // Directions 0° and 30°: P̄ at any sample azimuth depends on the MACF across the 150° gap.
    let sets = surface.profiles(&[0.0, 30.0], lines, points, length, 1900);
    let mut req = request(&[0.0, 100.0], Interpolation::Auto);
    req.theta_l = vec![(-20.0_f64).to_radians()];
    let p = predict(&sets, &req).unwrap();
    let w: Vec<&String> = p
        .report
        .warnings
        .iter()
        .filter(|w| w.contains("sample azimuth"))
        .collect();
    assert_eq!(w.len(), 2, "{:?}", p.report.warnings);
    assert!(
        w[1].contains("sample azimuth 100°") && w[1].contains("from the nearest"),
        "{}",
        w[1]
    );
    // 0° and 90°: nothing is more than 45° from a measured direction.
    let sets = surface.profiles(&[0.0, 90.0], lines, points, length, 1910);
    let p = predict(&sets, &req).unwrap();
    assert!(
        p.report
            .warnings
            .iter()
            .all(|w| !w.contains("sample azimuth")),
        "{:?}",
        p.report.warnings
    );

    // One direction of a sawtooth surface (slow rises over random lengths, sharp drops):
    // height differences are skewed, Im r ≠ 0, warned.
    let dx = length / points as f64;
    let unit = |n: u64| {
        // A fixed hash to [0, 1): the facets' lengths, the same on every run.
        let x = n.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (n >> 7);
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let saw: Vec<Vec<f64>> = (0..lines)
        .map(|j| {
            let mut z = Vec::with_capacity(points);
            let (mut facet, mut start, mut n) = (0.5 + unit(j as u64 * 1000), 0.0, 0u64);
            for i in 0..points {
                let x = i as f64 * dx;
                while x >= start + facet {
                    start += facet;
                    n += 1;
                    facet = 0.5 + unit(j as u64 * 1000 + n);
                }
                z.push(0.1 * (x - start) / facet);
            }
            z
        })
        .collect();
    let set = ProfileSet::new("saw", 0.0, "b", dx, &saw).unwrap();
    let p = predict(&[set], &req).unwrap();
    assert!(p.report.isotropic);
    assert!(
        p.report
            .warnings
            .iter()
            .any(|w| w.contains("imaginary part") && w.contains("measure a second direction")),
        "{:?}",
        p.report.warnings
    );
    // An isotropic Gaussian along one direction: its Im r is noise, no warning.
    let sets = Surface {
        sigma: 0.2,
        tx: 1.0,
        ty: 1.0,
        psi: 0.0,
    }
    .profiles(&[0.0], 256, 2048, 40.0, 1920);
    let p = predict(&sets, &req).unwrap();
    assert!(
        p.report.warnings.iter().all(|w| !w.contains("imaginary")),
        "{:?}",
        p.report.warnings
    );
    assert_eq!(p.report.interpolation.used, "isotropic");
}

#[test]
fn directions_group_across_the_wrap_at_0_and_180_degrees() {
    // Lines at 0°, 180° (run backwards), 359.99999° and 179.99999° are one direction; 90°
    // and −90° another. The grouped prediction equals the one with exact angles.
    let surface = Surface {
        sigma: 0.2,
        tx: 2.0,
        ty: 1.0,
        psi: 0.0,
    };
    let (lines, points, length) = (32, 1024, 20.0);
    let base = surface.profiles(&[0.0, 90.0], lines, points, length, 2000);
    let reversed = |s: &ProfileSet, deg: f64| {
        let z: Vec<Vec<f64>> = s
            .lines()
            .map(|l| l.iter().rev().copied().collect())
            .collect();
        ProfileSet::new("rev", deg.to_radians(), "batch", s.dx(), &z).unwrap()
    };
    let renamed = |s: &ProfileSet, deg: f64| {
        let z: Vec<Vec<f64>> = s.lines().map(|l| l.to_vec()).collect();
        ProfileSet::new("same", deg.to_radians(), "batch", s.dx(), &z).unwrap()
    };
    let exact = vec![
        base[0].clone(),
        reversed(&base[0], 180.0),
        base[1].clone(),
        reversed(&base[1], 270.0),
    ];
    let wrapped = vec![
        renamed(&base[0], 359.99999),
        reversed(&base[0], 179.99999),
        renamed(&base[1], -270.0),
        reversed(&base[1], -90.0),
    ];
    let mut req = request(&[0.0, 45.0], Interpolation::Auto);
    req.theta_l = vec![(-30.0_f64).to_radians(), (-10.0_f64).to_radians()];
    let (a, b) = (
        predict(&exact, &req).unwrap(),
        predict(&wrapped, &req).unwrap(),
    );
    assert_eq!(b.report.hz[0].slices.len(), 2, "two directions, not four");
    let dirs = &b.report.interpolation.directions_deg;
    assert!(
        dirs.len() == 2 && dirs[0] == 0.0 && (dirs[1] - 90.0).abs() < 1e-9,
        "{dirs:?}"
    );
    for (x, y) in a.curves.iter().zip(&b.curves) {
        for (p, q) in x.intensity.iter().zip(&y.intensity) {
            assert!((p - q).abs() <= 1e-9 * p.abs(), "{p} vs {q}");
        }
    }
}
