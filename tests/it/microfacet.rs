//! Integration tests: the shaped-microfacet route (`Method::Microfacet`) through
//! `physics::predict`, against independent truth: the Beckmann–Kirchhoff series of isotropic
//! Gaussian surfaces with one common scale and its rough (geometric-optics) limit; degenerate
//! inputs give errors; the CLI contract. Synthetic surfaces with fixed seeds.

use gonio::physics::geometry::InPlane;
use gonio::physics::microfacet::{Choice, Params};
use gonio::physics::{
    Method, PhysicsError, PredictRequest, Prediction, ProfileSet, fresnel, predict, synth, truth,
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
        interpolation: Default::default(),
        accuracy: Default::default(),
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
fn one_radius_with_a_large_facet_approaches_the_geometric_optics_limit() {
    // Very rough (g ≈ 100 at specular): the Beckmann series tends to the slope distribution,
    // P̄(u) = π T²/g · exp(−u² T²/(4g)) (Beckmann's rough limit, g = (2kσ hz)²). One facet
    // radius (N_Ω = 1) large against λ makes each dictionary element a narrow ring at the
    // facet's slope, so the fitted model is a slope histogram: the classic microfacet model.
    // "Large" is bounded by the slant comb: the rings, 2k·hz·Δslope ≈ 0.34 rad/um apart for
    // 64 slants, must stay closer than the disk PSD's width ~π/r_max, so r_max = 3 um = 6λ.
    let (sigma, t) = (0.5, 3.0);
    let set = gaussian_set(sigma, t, 1024, 4096, 80.0, 77);
    let params = Params {
        n_shape: 1,
        n_slant: 64,
        n_alpha: 1,
        r_max: Choice::Value(3.0),
        ..Params::default()
    };
    let p = predict(&[set], &request(params)).unwrap();
    let k = std::f64::consts::TAU / 0.5;
    let tv = THETA_V_DEG.to_radians();
    let want: Vec<f64> = p
        .theta_l
        .iter()
        .map(|&tl| {
            let g = InPlane::new(tv, tl);
            let gg = truth::roughness_g(sigma, g.half.hz, 0.5);
            let u = g.frequency(k);
            g.geometric_factor()
                * fresnel::unpolarised(g.cos_incidence(), AL)
                * std::f64::consts::PI
                * t
                * t
                / gg
                * (-(u * t).powi(2) / (4.0 * gg)).exp()
        })
        .collect();
    let e = nrmse(&p.curves[0].diffuse, &want);
    let r = p.report.microfacet.as_ref().unwrap();
    eprintln!(
        "rough limit: NRMSE {e:.4}; condition number {:.2e}; diffuse fraction {:.4}",
        r.condition_number, r.model_sum_rule
    );
    // All light is diffuse in this limit.
    assert!(
        (r.model_sum_rule - 1.0).abs() <= 0.02,
        "{}",
        r.model_sum_rule
    );
    assert!(e <= 0.03, "NRMSE vs the geometric-optics limit {e}");
}

#[test]
fn bandlimited_inputs_without_smoothing_and_the_nonneg_fit_match_the_series() {
    // Two settings the defaults do not exercise, on the middle surface of the common-scale
    // test (g ≈ 32.6 at specular): κs = 0 (no smoothness term, Eq. 7.5 off) fitted to the
    // MACF-bandlimited projections (§8.5.2), and the non-negative fit (§6.4.1). Each is scored
    // against the windowed Beckmann series after its own least-squares scale.
    let (sigma, t) = (0.25, 2.5);
    let set = gaussian_set(sigma, t, 1024, 4096, 80.0, 22);
    let scaled_nrmse = |got: &[f64], want: &[f64]| {
        let peak = want.iter().cloned().fold(0.0, f64::max);
        let (num, den) = got.iter().zip(want).fold((0.0, 0.0), |(n, d), (g, w)| {
            (n + g * w / (peak * peak), d + g * g / (peak * peak))
        });
        let s = num / den;
        let scaled: Vec<f64> = got.iter().map(|g| g * s).collect();
        (nrmse(&scaled, want), s)
    };

    let bandlimited = Params {
        kappa_s: Choice::Value(0.0),
        bandlimited: true,
        ..Params::default()
    };
    let p = predict(std::slice::from_ref(&set), &request(bandlimited)).unwrap();
    let r = p.report.microfacet.as_ref().unwrap();
    assert_eq!(r.inputs, "bandlimited");
    assert_eq!(r.kappa_s.value, 0.0, "{:?}", r.kappa_s);
    let want = gaussian_truth(&p, sigma, t, 80.0);
    let (e, s) = scaled_nrmse(&p.curves[0].intensity, &want);
    eprintln!(
        "κs = 0, bandlimited: NRMSE {e:.4}, scale {s:.4}, condition number {:.2e}",
        r.condition_number
    );
    assert!(r.condition_number.is_finite());
    assert!(e <= 0.05, "κs = 0 bandlimited: NRMSE {e}");
    assert!((s - 1.0).abs() <= 0.1, "κs = 0 bandlimited: scale {s}");

    let nonneg = Params {
        nonneg: true,
        facet_distribution: true,
        ..Params::default()
    };
    let p = predict(std::slice::from_ref(&set), &request(nonneg)).unwrap();
    let r = p.report.microfacet.as_ref().unwrap();
    assert!(
        r.nonneg && r.solver.contains("lawson-hanson"),
        "{}",
        r.solver
    );
    assert_eq!(r.negative_coefficients, 0);
    let facets = r
        .facet_distribution
        .as_ref()
        .expect("facet distribution asked for");
    assert!(
        facets.iter().all(|f| f.coefficient >= 0.0),
        "a negative facet coefficient"
    );
    // Every dictionary element is a non-negative PSD, so a non-negative model predicts no
    // value below zero (up to rounding).
    let top = p.curves[0].diffuse.iter().cloned().fold(0.0, f64::max);
    assert!(p.curves[0].diffuse.iter().all(|&v| v >= -1e-12 * top));
    let want = gaussian_truth(&p, sigma, t, 80.0);
    let (e, s) = scaled_nrmse(&p.curves[0].intensity, &want);
    eprintln!("nonneg: NRMSE {e:.4}, scale {s:.4}");
    assert!(e <= 0.05, "nonneg: NRMSE {e}");
    assert!((s - 1.0).abs() <= 0.1, "nonneg: scale {s}");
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

/// Runs the gonio binary with `args`, killing it if it takes longer than three minutes.
fn gonio(args: &[&str]) -> (std::process::ExitStatus, String, String) {
    use std::io::Read;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("gonio runs");
    let (mut out, mut err) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        out.read_to_string(&mut s).unwrap();
        s
    });
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(180);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if std::time::Instant::now() > deadline {
            child.kill().unwrap();
            panic!("gonio {args:?} did not finish within 180 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut stderr = String::new();
    err.read_to_string(&mut stderr).unwrap();
    (status, reader.join().unwrap(), stderr)
}

#[test]
fn cli_method_microfacet_follows_the_predict_contract_and_reports_its_choices() {
    let dir = tempfile::tempdir().unwrap();
    let (points, length) = (1024, 40.0);
    let z = synth::gaussian_profiles(0.25, 2.5, 64, points, length, 31);
    let file = dir.path().join("scan.gsf");
    let channel = gonio::afm::Channel {
        name: "Height".into(),
        unit: "um".into(),
        nx: points,
        ny: z.len(),
        size_x: length,
        size_y: length,
        xy_unit: "um".into(),
        data: z.concat(),
    };
    gonio::afm::gsf::save(&file, &channel).unwrap();
    let report = dir.path().join("report.json");
    let (status, out, err) = gonio(&[
        "predict",
        "--method",
        "microfacet",
        "--theta-l=-40:0:2",
        "--components",
        "--kappa-s",
        "auto",
        "--r-max",
        "auto",
        "--n-shape",
        "8",
        "--n-slant",
        "8",
        "--facet-distribution",
        "--report",
        report.to_str().unwrap(),
        file.to_str().unwrap(),
    ]);
    assert!(status.success(), "{err}");
    let mut lines = out.lines();
    assert_eq!(
        lines.next().unwrap(),
        "theta_l_deg,intensity,diffuse,coherent"
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 21);
    for r in &rows {
        assert!(r.iter().all(|v| v.is_finite()), "{r:?}");
        assert!(
            (r[1] - r[2] - r[3]).abs() <= 1e-6 * r[1].abs().max(1e-300),
            "{r:?}"
        );
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(json["method"], "microfacet");
    let m = &json["microfacet"];
    assert_eq!(m["dictionary"]["elements"], 8 * (1 + 7 * 2));
    assert_eq!(m["kappa_s"]["chosen"], "auto");
    assert_eq!(m["r_max"]["chosen"], "auto");
    assert!(m["r_max"]["segment"]["length_um"].as_f64().unwrap() > 0.0);
    assert!(m["condition_number"].as_f64().unwrap() >= 1.0);
    assert_eq!(m["residuals"].as_array().unwrap().len(), 8);
    assert!(m["timings"]["solve_s"].as_f64().unwrap() >= 0.0);
    assert_eq!(m["facet_distribution"].as_array().unwrap().len(), 8 * 15);

    // Microfacet knobs with another method are refused, naming them.
    let (status, _, err) = gonio(&[
        "predict",
        "--kappa-s",
        "10",
        "--nonneg",
        file.to_str().unwrap(),
    ]);
    assert!(!status.success());
    assert!(
        err.contains("--kappa-s, --nonneg apply to --method microfacet only"),
        "{err}"
    );
    let (status, _, err) = gonio(&[
        "predict",
        "--method",
        "microfacet",
        "--kappa-s",
        "much",
        file.to_str().unwrap(),
    ]);
    assert!(!status.success());
    assert!(err.contains("neither a number nor \"auto\""), "{err}");
}
