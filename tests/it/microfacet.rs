//! Integration tests: the shaped-microfacet route (`Method::Microfacet`) through
//! `physics::predict`, against independent truth: the Beckmann–Kirchhoff series of isotropic
//! Gaussian surfaces with one common scale; degenerate inputs give errors. Synthetic surfaces
//! with fixed seeds.

use gonio::physics::microfacet::{Choice, Params};
use gonio::physics::{
    Method, PhysicsError, PredictRequest, Prediction, ProfileSet, predict, synth, truth,
};
use num_complex::Complex64;

const THETA_V_DEG: f64 = 24.6;
const AL: Complex64 = Complex64::new(0.8126, 6.0481);

/// θl = −60:10:0.5 degrees, inclusive.
fn sweep() -> Vec<f64> {
    (0..=140)
        .map(|i| (-60.0 + 0.5 * i as f64).to_radians())
        .collect()
}

fn request(params: Params) -> PredictRequest {
    PredictRequest {
        method: Method::Microfacet,
        theta_v: THETA_V_DEG.to_radians(),
        theta_l: sweep(),
        wavelength: 0.5,
        index: AL,
        azimuths: vec![0.0],
        microfacet: params,
    }
}

fn gaussian_set(
    sigma: f64,
    t: f64,
    lines: usize,
    points: usize,
    length: f64,
    seed: u64,
) -> ProfileSet {
    let z = synth::gaussian_profiles(sigma, t, lines, points, length, seed);
    ProfileSet::new(
        format!("σ={sigma} T={t}"),
        0.0,
        "b",
        length / points as f64,
        &z,
    )
    .unwrap()
}

fn nrmse(got: &[f64], want: &[f64]) -> f64 {
    let peak = want.iter().cloned().fold(0.0, f64::max);
    let ms = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        / want.len() as f64;
    ms.sqrt() / peak
}

fn gaussian_truth(p: &Prediction, sigma: f64, t: f64, window: f64) -> Vec<f64> {
    let tv = THETA_V_DEG.to_radians();
    p.theta_l
        .iter()
        .map(|&tl| truth::beckmann_flux(sigma, t, tv, tl, 0.5, AL, window))
        .collect()
}

#[test]
fn gaussian_surfaces_match_the_series_with_one_common_scale() {
    // The three surfaces of the MACF route's test (g at specular 11.7, 32.6, 56.9), κs chosen
    // automatically from the profiles (§7.3.2).
    let cases = [(0.15, 2.0, 21), (0.25, 2.5, 22), (0.33, 2.0, 23)];
    let (lines, points, length) = (1024, 4096, 80.0);
    let params = Params {
        kappa_s: Choice::Auto,
        ..Params::default()
    };
    let mut runs = Vec::new();
    for &(sigma, t, seed) in &cases {
        let set = gaussian_set(sigma, t, lines, points, length, seed);
        let p = predict(&[set], &request(params.clone())).unwrap();
        assert_eq!(p.theta_l.len(), 141);
        let r = p.report.microfacet.as_ref().expect("microfacet report");
        assert_eq!(r.kappa_s.chosen, "auto");
        assert!(r.condition_number.is_finite());
        let want = gaussian_truth(&p, sigma, t, length);
        let peak = want.iter().cloned().fold(0.0, f64::max);
        runs.push((p.curves[0].intensity.clone(), want, peak));
    }
    // One scale for all three, least squares on peak-normalised curves.
    let (mut num, mut den) = (0.0, 0.0);
    for (got, want, peak) in &runs {
        for (g, w) in got.iter().zip(want) {
            num += g * w / (peak * peak);
            den += g * g / (peak * peak);
        }
    }
    let scale = num / den;
    for ((got, want, _), (sigma, t, _)) in runs.iter().zip(&cases) {
        let scaled: Vec<f64> = got.iter().map(|g| g * scale).collect();
        let e = nrmse(&scaled, want);
        eprintln!(
            "microfacet σ={sigma} T={t}: NRMSE {e:.4} (unscaled {:.4}), scale {scale:.4}",
            nrmse(got, want)
        );
        assert!(e <= 0.03, "σ={sigma} T={t}: NRMSE {e}");
    }
    assert!((scale - 1.0).abs() <= 0.05, "common scale {scale}");
}

#[test]
fn degenerate_inputs_are_errors_through_predict() {
    let one = gaussian_set(0.25, 1.5, 1, 1024, 20.0, 5);
    let err = predict(&[one], &request(Params::default())).unwrap_err();
    assert!(matches!(err, PhysicsError::Microfacet(_)), "{err}");
    assert!(err.to_string().contains("at least 8 profiles"), "{err}");
    let flat = ProfileSet::new("flat", 0.0, "b", 0.02, &vec![vec![0.3; 1024]; 16]).unwrap();
    let err = predict(&[flat], &request(Params::default())).unwrap_err();
    assert!(err.to_string().contains("constant"), "{err}");
    let tiny = gaussian_set(0.25, 2.0, 32, 128, 2.0, 6);
    let err = predict(std::slice::from_ref(&tiny), &request(Params::default())).unwrap_err();
    assert!(
        err.to_string()
            .contains("too large for the 2 um scan window"),
        "{err}"
    );
    // A bad knob is refused before any work, naming the field.
    let bad = Params {
        n_slant: 0,
        ..Params::default()
    };
    let err = predict(&[tiny], &request(bad)).unwrap_err();
    assert!(err.to_string().contains("n_slant"), "{err}");
}
