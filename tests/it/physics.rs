//! Integration tests: physics. The predictor against independent truth (Beckmann–Kirchhoff
//! series, numerical Hankel transforms), on synthetic scan lines with drift and head tilt,
//! fixed seeds. Sizes follow the specification (1024 lines × 4096 points over 80 um) where the
//! accuracy claim is about them; smaller elsewhere to keep CI fast.

use gonio::physics::macf::{
    DirectionTail, Plateau, TailLevel, TailSums, coherent_levels, left_out_tail_means, pooled_macf,
};
use gonio::physics::mpsd::{self, Plans};
use gonio::physics::synth::{self, Acf};
use gonio::physics::truth;
use gonio::physics::{Method, PredictRequest, Prediction, ProfileSet, predict};
use num_complex::Complex64;
use rayon::prelude::*;

const THETA_V_DEG: f64 = 24.6;
const AL: Complex64 = Complex64::new(0.8126, 6.0481);

/// θl = −60:10:0.5 degrees, inclusive.
fn sweep() -> Vec<f64> {
    (0..=140)
        .map(|i| (-60.0 + 0.5 * i as f64).to_radians())
        .collect()
}

fn request(theta_l: Vec<f64>, index: Complex64) -> PredictRequest {
    PredictRequest {
        method: Method::Macf,
        theta_v: THETA_V_DEG.to_radians(),
        theta_l,
        wavelength: 0.5,
        index,
        azimuths: vec![0.0],
        interpolation: gonio::physics::Interpolation::Auto,
        accuracy: Default::default(),
        microfacet: Default::default(),
    }
}

/// One best-fitting slope for the whole batch with a free offset per line (thesis §5.3.3),
/// solved directly: an obviously-correct reference for the tilt step of the pipeline.
fn remove_batch_tilt(lines: &mut [Vec<f64>]) {
    let n = lines[0].len();
    let xm = (n - 1) as f64 / 2.0;
    let sxx: f64 = (0..n).map(|i| (i as f64 - xm).powi(2)).sum();
    let mut sxz = 0.0;
    for l in lines.iter() {
        let mean = l.iter().sum::<f64>() / n as f64;
        sxz += l
            .iter()
            .enumerate()
            .map(|(i, z)| (i as f64 - xm) * (z - mean))
            .sum::<f64>();
    }
    let slope_per_sample = sxz / (lines.len() as f64 * sxx);
    for l in lines.iter_mut() {
        l.iter_mut()
            .enumerate()
            .for_each(|(i, z)| *z -= slope_per_sample * i as f64);
    }
}

/// Synthetic lines of `acf`, with per-line drift and a batch tilt added and the tilt removed
/// again as the CLI does, as one profile set.
fn surface(
    acf: Acf,
    sigma: f64,
    t: f64,
    lines: usize,
    points: usize,
    length: f64,
    seed: u64,
) -> ProfileSet {
    let dx = length / points as f64;
    let mut z = synth::profiles(acf, sigma, t, lines, points, length, seed);
    synth::add_drift(&mut z, 0.5, seed + 1);
    synth::add_tilt(&mut z, 0.003, dx);
    remove_batch_tilt(&mut z);
    ProfileSet::new(format!("synthetic σ={sigma} T={t}"), 0.0, "batch", dx, &z).unwrap()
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
    // g at specular (hz = cos θv): 11.7, 32.6, 56.9.
    let cases = [(0.15, 2.0, 21), (0.25, 2.5, 22), (0.33, 2.0, 23)];
    let (lines, points, length) = (1024, 4096, 80.0);
    let mut runs = Vec::new();
    for &(sigma, t, seed) in &cases {
        let set = surface(Acf::Gaussian, sigma, t, lines, points, length, seed);
        let p = predict(&[set], &request(sweep(), AL)).unwrap();
        assert_eq!(p.theta_l.len(), 141);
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
            "σ={sigma} T={t}: NRMSE {e:.4} (unscaled {:.4}), scale {scale:.4}",
            nrmse(got, want)
        );
        assert!(e <= 0.02, "σ={sigma} T={t}: NRMSE {e}");
    }
    assert!((scale - 1.0).abs() <= 0.05, "common scale {scale}");
}

#[test]
fn smooth_surface_has_the_coherent_fraction_and_diffuse_of_the_series() {
    let (sigma, t) = (0.03, 1.5);
    let (lines, points, length) = (1024, 4096, 80.0);
    let set = surface(Acf::Gaussian, sigma, t, lines, points, length, 31);
    let p = predict(&[set], &request(sweep(), AL)).unwrap();
    for h in &p.report.hz {
        let want = (-truth::roughness_g(sigma, h.hz, 0.5)).exp();
        assert!(
            (h.coherent_fraction / want - 1.0).abs() < 0.05,
            "hz {}: c {} vs {want}",
            h.hz,
            h.coherent_fraction
        );
    }
    let c = &p.curves[0];
    assert!(
        c.intensity
            .iter()
            .chain(&c.diffuse)
            .chain(&c.coherent)
            .all(|v| v.is_finite())
    );
    // Diffuse column against the diffuse series, away from specular (θl = −24.6°).
    let tv = THETA_V_DEG.to_radians();
    let (mut got, mut want) = (Vec::new(), Vec::new());
    for (i, &tl) in p.theta_l.iter().enumerate() {
        if (tl.to_degrees() + THETA_V_DEG).abs() < 1.0 {
            continue;
        }
        got.push(c.diffuse[i]);
        want.push(truth::beckmann_flux(sigma, t, tv, tl, 0.5, AL, 0.0));
    }
    let e = nrmse(&got, &want);
    eprintln!("smooth σ=30 nm: diffuse NRMSE {e:.4}");
    assert!(e <= 0.05, "diffuse NRMSE {e}");
}

#[test]
fn exponential_surface_matches_a_numerical_hankel_transform() {
    let (sigma, t) = (0.3, 3.0);
    let (lines, points, length) = (1024, 4096, 80.0);
    let set = surface(Acf::Exponential, sigma, t, lines, points, length, 41);
    let req = request(sweep(), AL);
    let p = predict(&[set], &req).unwrap();
    let k = 2.0 * std::f64::consts::PI / 0.5;
    let want: Vec<f64> = p
        .theta_l
        .iter()
        .map(|&tl| {
            let geo = gonio::physics::geometry::InPlane::new(req.theta_v, tl);
            let g = truth::roughness_g(sigma, geo.half.hz, 0.5);
            let f = |r: f64| truth::diffuse_macf(g, Acf::Exponential.rho(r, t));
            let pbar = truth::hankel(f, geo.frequency(k), 6.0, t / g / 20.0);
            geo.geometric_factor()
                * gonio::physics::fresnel::unpolarised(geo.cos_incidence(), AL)
                * pbar
        })
        .collect();
    let e = nrmse(&p.curves[0].intensity, &want);
    eprintln!("exponential σ=0.3 T=3: NRMSE {e:.4}");
    assert!(e <= 0.05, "NRMSE {e}");
}

#[test]
fn per_line_offsets_do_not_change_the_prediction() {
    let (points, length) = (1024, 20.0);
    let dx = length / points as f64;
    let z = synth::gaussian_profiles(0.2, 1.0, 64, points, length, 51);
    let mut shifted = z.clone();
    synth::add_drift(&mut shifted, 10.0, 52);
    let a = ProfileSet::new("a", 0.0, "b", dx, &z).unwrap();
    let b = ProfileSet::new("b", 0.0, "b", dx, &shifted).unwrap();
    let req = request(sweep(), AL);
    let (pa, pb) = (predict(&[a], &req).unwrap(), predict(&[b], &req).unwrap());
    let peak = pa.curves[0].intensity.iter().cloned().fold(0.0, f64::max);
    for (x, y) in pa.curves[0].intensity.iter().zip(&pb.curves[0].intensity) {
        assert!((x - y).abs() <= 1e-9 * peak, "{x} vs {y}");
    }
}

#[test]
fn macf_is_one_at_zero_lag_and_mpsd_integrates_to_one() {
    let z = synth::exponential_profiles(0.3, 3.0, 32, 1000, 20.0, 61);
    let set = ProfileSet::new("e", 0.0, "b", 0.02, &z).unwrap();
    let k = 2.0 * std::f64::consts::PI / 0.5;
    let mut plans = Plans::new();
    for hz in [0.5, 0.95] {
        let p = mpsd::mpsd_1d(&set, k, hz);
        assert!((p.integral() - 1.0).abs() < 1e-12);
        let ifft = plans.inverse(p.fft_len());
        let sums = p.autocorrelation_sums(ifft.as_ref(), &mut Vec::new());
        let r = pooled_macf(&[(&sums, set.len(), set.points(), false)]);
        assert!(
            (r[0] - Complex64::new(1.0, 0.0)).norm() < 1e-12,
            "r(0) = {}",
            r[0]
        );
        assert!(r.iter().all(|v| v.norm() <= 1.0 + 1e-9));
    }
}

#[test]
fn extreme_roughness_and_indices_give_finite_results() {
    let (lines, points, length) = (64, 1024, 40.0);
    let hz_spec = THETA_V_DEG.to_radians().cos();
    let a = 4.0 * std::f64::consts::PI / 0.5 * hz_spec;
    // σ from 1 nm to 3 um (g ≈ 5e-4 … 4700 at specular) and g = 1e-4, 1e3 exactly.
    for sigma in [0.001, 1e-4_f64.sqrt() / a, 1e3_f64.sqrt() / a, 3.0] {
        let g = (a * sigma).powi(2);
        let set = surface(Acf::Gaussian, sigma, 2.0, lines, points, length, 71);
        // Every 2°: the MACF work per hz, not the number of angles, is what this is about.
        let coarse: Vec<f64> = sweep().into_iter().step_by(4).collect();
        for index in [
            AL,
            Complex64::new(0.05, 10.0),
            Complex64::new(0.5, 0.0),
            Complex64::new(0.2, 0.3),
        ] {
            let p = predict(std::slice::from_ref(&set), &request(coarse.clone(), index)).unwrap();
            let c = &p.curves[0];
            if g > 1.0 {
                // Phase steps of ~1 rad per sample: warned about, with numbers.
                assert!(
                    p.report
                        .warnings
                        .iter()
                        .any(|w| w.contains("phase undersampled")),
                    "{:?}",
                    p.report.warnings
                );
            } else {
                assert!(
                    p.report
                        .hz
                        .iter()
                        .all(|h| (h.coherent_fraction - 1.0).abs() < 1e-3)
                );
            }
            assert!(
                c.intensity
                    .iter()
                    .chain(&c.diffuse)
                    .chain(&c.coherent)
                    .all(|v| v.is_finite() && *v >= 0.0),
                "g={g} m={index}"
            );
        }
    }
}

#[test]
fn bad_profiles_are_refused_with_their_position() {
    let mut l = vec![vec![0.0; 16]; 3];
    l[2][7] = f64::INFINITY;
    let err = ProfileSet::new("scan.gsf", 0.0, "b", 0.1, &l).unwrap_err();
    assert!(err.to_string().contains("line 2, point 7"), "{err}");
    let err =
        ProfileSet::new("scan.gsf", 0.0, "b", 0.1, &[vec![0.0; 16], vec![0.0; 15]]).unwrap_err();
    assert!(err.to_string().contains("line 1 has 15 points"), "{err}");
    let err = ProfileSet::new("scan.gsf", 0.0, "b", f64::NAN, &[vec![0.0; 16]]).unwrap_err();
    assert!(err.to_string().contains("spacing"), "{err}");
}

// ---- `gonio predict` end to end: the built binary on .gsf files written by afm's writer ----

/// Runs the gonio binary with `args`, killing it if it takes longer than two minutes.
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
    let mut stderr = String::new();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if std::time::Instant::now() > deadline {
            child.kill().unwrap();
            panic!("gonio {args:?} did not finish within 120 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    err.read_to_string(&mut stderr).unwrap();
    (status, reader.join().unwrap(), stderr)
}

/// Writes `lines` as a GSF height channel (um) of scan length `length` um.
fn write_gsf(path: &std::path::Path, lines: &[Vec<f64>], length: f64) {
    let channel = gonio::afm::Channel {
        name: "Height".into(),
        unit: "um".into(),
        nx: lines[0].len(),
        ny: lines.len(),
        size_x: length,
        size_y: length,
        xy_unit: "um".into(),
        data: lines.concat(),
    };
    gonio::afm::gsf::save(path, &channel).unwrap();
}

fn parse_csv(text: &str) -> (String, Vec<Vec<f64>>) {
    let mut lines = text.lines();
    let header = lines.next().expect("a header").to_string();
    let rows = lines
        .map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap()).collect())
        .collect();
    (header, rows)
}

#[test]
fn cli_predicts_from_gsf_files_exactly_as_the_library_does() {
    let dir = tempfile::tempdir().unwrap();
    let (points, length) = (512, 20.0);
    let dx = length / points as f64;
    let mut z = synth::gaussian_profiles(0.2, 1.0, 64, points, length, 81);
    synth::add_drift(&mut z, 0.2, 82);
    synth::add_tilt(&mut z, 0.004, dx);
    let file = dir.path().join("scan.gsf");
    write_gsf(&file, &z, length);
    let f = file.to_str().unwrap();
    let (status, stdout, stderr) =
        gonio(&["predict", "--theta-l", "-60:10:0.5", "--material", "al", f]);
    assert!(status.success(), "{stderr}");
    let (header, rows) = parse_csv(&stdout);
    assert_eq!(header, "theta_l_deg,intensity,intensity_std");
    assert_eq!(rows.len(), 141);
    assert_eq!((rows[0][0], rows[140][0]), (-60.0, 10.0));
    // Same pipeline in-process: read back (f32 on disk), one batch tilt, predict.
    let scan = gonio::afm::open(&file).unwrap();
    let mut sets = vec![
        scan.height_channel(None)
            .unwrap()
            .profile_set(f, 0.0, "azimuth 0")
            .unwrap(),
    ];
    gonio::afm::batch::remove_tilt(&mut sets);
    let al = gonio::physics::material::lookup("al")
        .unwrap()
        .index_at(0.5)
        .unwrap();
    let p = predict(&sets, &request(sweep(), al)).unwrap();
    for (row, want) in rows.iter().zip(&p.curves[0].intensity) {
        assert!(
            (row[1] - want).abs() <= 1e-7 * want.abs() + 1e-300,
            "{} vs {want}",
            row[1]
        );
    }
}

#[test]
fn cli_writes_components_per_azimuth_and_a_report() {
    let dir = tempfile::tempdir().unwrap();
    let (points, length) = (512, 20.0);
    let a = dir.path().join("a.gsf");
    let b = dir.path().join("b.gsf");
    write_gsf(
        &a,
        &synth::gaussian_profiles(0.05, 1.0, 64, points, length, 91),
        length,
    );
    write_gsf(
        &b,
        &synth::gaussian_profiles(0.05, 1.0, 64, points, length, 92),
        length,
    );
    let out = dir.path().join("out.csv");
    let report = dir.path().join("report.json");
    let a_arg = format!("{}@0", a.display());
    let b_arg = format!("{}@90:head", b.display());
    let (status, stdout, stderr) = gonio(&[
        "predict",
        "--theta-l=-30:0:1",
        "--index",
        "0.8126+6.0481i",
        "--azimuth",
        "0",
        "--azimuth",
        "90",
        "--components",
        "--out",
        out.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        &a_arg,
        &b_arg,
    ]);
    assert!(status.success(), "{stderr}");
    assert!(stdout.is_empty(), "CSV goes to --out");
    let (header, rows) = parse_csv(&std::fs::read_to_string(&out).unwrap());
    assert_eq!(
        header,
        "theta_l_deg,intensity_az0,intensity_az0_std,diffuse_az0,coherent_az0,intensity_az90,intensity_az90_std,diffuse_az90,coherent_az90"
    );
    assert_eq!(rows.len(), 31);
    for r in &rows {
        assert!(r.iter().all(|v| v.is_finite()));
        for az in 0..2 {
            let (i, s, d, c) = (r[1 + 4 * az], r[2 + 4 * az], r[3 + 4 * az], r[4 + 4 * az]);
            assert!(s.is_finite() && s >= 0.0, "std {s} of {i}");
            assert!(
                (i - d - c).abs() <= 1e-7 * i.abs(),
                "intensity = diffuse + coherent"
            );
        }
    }
    // σ = 50 nm: a visible coherent part; g at θl = 0 is (2k hz σ)² ≈ 1.4.
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(
        json["batches"].as_array().unwrap().len(),
        2,
        "explicit :BATCH makes its own batch"
    );
    assert_eq!(json["isotropic"], false);
    let hz = json["hz"].as_array().unwrap();
    assert_eq!(hz.len(), 31);
    let c = hz.last().unwrap()["coherent_fraction"].as_f64().unwrap();
    let g = truth::roughness_g(0.05, hz.last().unwrap()["hz"].as_f64().unwrap(), 0.5);
    assert!(
        (c / (-g).exp() - 1.0).abs() < 0.2,
        "c = {c}, e^-g = {}",
        (-g).exp()
    );
    for key in ["bandlimit_um", "plateau", "phase"] {
        assert!(hz[0]["slices"][0].get(key).is_some(), "report lacks {key}");
    }
    assert!(json["timings"]["total_s"].as_f64().unwrap() > 0.0);
    assert!(json["warnings"].is_array());
    // The error estimate and what was left out, as the issue's report contract says.
    assert!(
        json["error"]["total"].as_f64().unwrap() > 0.0,
        "{}",
        json["error"]
    );
    assert!(json["error"]["statistical"].as_f64().is_some());
    assert!(
        json["left_out"]
            .as_array()
            .unwrap()
            .iter()
            .any(|l| l["what"] == "modulated_lines")
    );
    assert!(json["settings"]["lines"].as_u64().unwrap() > 0);
    assert!(
        json["batches"][0]["stats"]["lines_total"]
            .as_u64()
            .is_some()
    );
}

#[test]
fn cli_errors_name_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.gsf");
    let (status, _, stderr) = gonio(&["predict", missing.to_str().unwrap()]);
    assert!(!status.success());
    assert!(stderr.contains("nope.gsf"), "{stderr}");
    let file = dir.path().join("s.gsf");
    write_gsf(
        &file,
        &synth::gaussian_profiles(0.1, 1.0, 8, 64, 4.0, 3),
        4.0,
    );
    let f = file.to_str().unwrap();
    let (status, _, stderr) = gonio(&["predict", "--theta-l", "-60:10", f]);
    assert!(
        !status.success() && stderr.contains("FROM:TO:STEP"),
        "{stderr}"
    );
    let (status, _, stderr) = gonio(&["predict", "--material", "au", "--wavelength", "1.2", f]);
    assert!(!status.success() && stderr.contains("Rakić"), "{stderr}");
    let (status, _, stderr) = gonio(&["predict", "--index", "0.8-6i", f]);
    assert!(!status.success() && stderr.contains("κ"), "{stderr}");
}

#[test]
fn two_measured_azimuths_of_an_isotropic_surface_interpolate_to_the_series() {
    // Circumferential interpolation (Eq. 8.18–8.19) between slices at 0° and 90° (and their
    // conjugates at 180°, 270°) must reproduce an isotropic surface at any sample azimuth.
    let (sigma, t, points, length) = (0.25, 1.5, 2048, 40.0);
    let dx = length / points as f64;
    let a = synth::gaussian_profiles(sigma, t, 256, points, length, 101);
    let b = synth::gaussian_profiles(sigma, t, 256, points, length, 102);
    let sets = [
        ProfileSet::new("a", 0.0, "b", dx, &a).unwrap(),
        ProfileSet::new("b", std::f64::consts::FRAC_PI_2, "b", dx, &b).unwrap(),
    ];
    let mut req = request(sweep().into_iter().step_by(2).collect(), AL);
    req.azimuths = vec![0.0, 30_f64.to_radians(), 45_f64.to_radians()];
    let p = predict(&sets, &req).unwrap();
    assert!(!p.report.isotropic);
    let want = gaussian_truth(&p, sigma, t, length);
    for c in &p.curves {
        let e = nrmse(&c.intensity, &want);
        assert!(e <= 0.03, "azimuth {}°: NRMSE {e}", c.azimuth.to_degrees());
    }
}

// ---- the error estimate ----

/// The ±2σ jackknife band holds the truth at ≥ 90 % of the angles where Φ is above 1 % of
/// its peak. Sizes: 64 lines of 2048 points over 40 um (σ = 0.2, T = 2, g ≈ 21 at specular)
/// keep the statistical error (~2–4 % of the peak per angle) well above the estimator's
/// systematic error (window, bandlimit and lag sampling, < 0.5 %), so the band is tested
/// rather than the bias; four seeds × ~100 angles make the coverage a pooled statistic whose
/// sampling spread (angles are correlated: ~20 independent lobes per seed) stays a few points
/// around the nominal ~94 % of a 16-block jackknife.
#[test]
fn jackknife_band_covers_the_series() {
    let (sigma, t) = (0.2, 2.0);
    let (lines, points, length) = (64, 2048, 40.0);
    let (mut inside, mut counted) = (0usize, 0usize);
    for seed in [101, 202, 303, 404] {
        let set = surface(Acf::Gaussian, sigma, t, lines, points, length, seed);
        let p = predict(&[set], &request(sweep(), AL)).unwrap();
        let want = gaussian_truth(&p, sigma, t, length);
        let peak = want.iter().cloned().fold(0.0, f64::max);
        let c = &p.curves[0];
        let std = c
            .intensity_std
            .as_ref()
            .expect("a standard error per angle");
        let (mut i_seed, mut n_seed) = (0, 0);
        for ((got, w), s) in c.intensity.iter().zip(&want).zip(std) {
            if *w > 0.01 * peak {
                n_seed += 1;
                i_seed += usize::from((got - w).abs() <= 2.0 * s);
            }
        }
        eprintln!(
            "seed {seed}: {i_seed}/{n_seed} inside ±2σ; statistical {:.4}, total {:.4}, NRMSE {:.4}",
            p.report.error.statistical.unwrap_or(f64::NAN),
            p.report.error.total,
            nrmse(&c.intensity, &want)
        );
        inside += i_seed;
        counted += n_seed;
    }
    let coverage = inside as f64 / counted as f64;
    eprintln!("coverage {coverage:.3} over {counted} angles");
    assert!(coverage >= 0.9, "coverage {coverage}");
}

/// The estimated error tracks the actual one: on a larger scan the reported total is within
/// a factor of three of the NRMSE against the series, and the report names its parts.
#[test]
fn estimated_error_tracks_the_actual_error() {
    let (sigma, t) = (0.25, 2.5);
    let (lines, points, length) = (256, 4096, 80.0);
    let set = surface(Acf::Gaussian, sigma, t, lines, points, length, 505);
    let mut req = request(sweep(), AL);
    for acc in [
        gonio::physics::Accuracy::default(),
        gonio::physics::Accuracy::exact(),
    ] {
        req.accuracy = acc;
        let p = predict(std::slice::from_ref(&set), &req).unwrap();
        let want = gaussian_truth(&p, sigma, t, length);
        let actual = nrmse(&p.curves[0].intensity, &want);
        let e = &p.report.error;
        eprintln!(
            "exact {}: actual {actual:.4}, estimated {:.4} ({:?}), stride {}, {:.3} s",
            req.accuracy.exact,
            e.total,
            e.discretisation
                .iter()
                .map(|d| (d.what.clone(), d.error))
                .collect::<Vec<_>>(),
            p.report.settings.as_ref().unwrap().stride,
            p.report.timings.total_s
        );
        assert!(e.statistical.is_some());
        assert!(e.discretisation.iter().any(|d| d.what == "lag_sampling"));
        assert!(
            e.total > actual / 3.0 && e.total < actual * 3.0,
            "estimated {} vs actual {actual}",
            e.total
        );
        assert!(
            p.report
                .left_out
                .iter()
                .any(|l| l.what == "modulated_lines")
        );
    }
}

// ---- non-differentiable surfaces at high g ----

/// The exact diffuse flux of a Gaussian-height surface with exponential ACF: the numerical
/// Hankel transform of its MACF `exp(−g(1 − ρ)) − e^{−g}` at every predicted angle.
fn exponential_truth(p: &Prediction, req: &PredictRequest, sigma: f64, t: f64) -> Vec<f64> {
    let k = 2.0 * std::f64::consts::PI / 0.5;
    p.theta_l
        .iter()
        .map(|&tl| {
            let geo = gonio::physics::geometry::InPlane::new(req.theta_v, tl);
            let g = truth::roughness_g(sigma, geo.half.hz, 0.5);
            let f = |r: f64| truth::diffuse_macf(g, Acf::Exponential.rho(r, t));
            let pbar = truth::hankel(f, geo.frequency(k), 40.0 * t / g, t / g / 20.0);
            geo.geometric_factor()
                * gonio::physics::fresnel::unpolarised(geo.cos_incidence(), AL)
                * pbar
        })
        .collect()
}

/// An exponential-ACF surface at g ≈ 64 (σ = 0.35 um) whose MACF collapses within two
/// samples at specular (a dx = g dx/T ≈ 2): the sub-sample cusp model brings the level within
/// 3 % of the exact transform (the piecewise-linear slice alone, cut a sample or two later,
/// came out ~10 % off), and the report names the model's uncertainty.
#[test]
fn an_undersampled_cusp_keeps_its_level() {
    let (sigma, t) = (0.35, 0.625);
    let (lines, points, length) = (256, 2048, 40.0);
    let set = surface(Acf::Exponential, sigma, t, lines, points, length, 71);
    let req = request(sweep(), AL);
    let p = predict(&[set], &req).unwrap();
    let want = exponential_truth(&p, &req, sigma, t);
    let got = &p.curves[0].intensity;
    let level = got.iter().sum::<f64>() / want.iter().sum::<f64>();
    let e = nrmse(got, &want);
    let part = p
        .report
        .error
        .discretisation
        .iter()
        .find(|d| d.what == "cusp_model")
        .map(|d| d.error);
    eprintln!(
        "exponential g≈64, dx {:.4} um: level {level:.4}, NRMSE {e:.4}, cusp_model part {part:?}, total estimate {:.4}",
        length / points as f64,
        p.report.error.total
    );
    assert!((level - 1.0).abs() <= 0.03, "level {level}");
    assert!(e <= 0.04, "NRMSE {e}");
    assert!(
        part.is_some(),
        "the report names the cusp model's uncertainty"
    );
    assert!(
        p.report.warnings.iter().any(|w| w.contains("cusp")),
        "{:?}",
        p.report.warnings
    );
}

// ---- the jackknife against the spread over independent realizations ----

/// One realization's prediction: Φ, its jackknife standard error, the analytic truth at the
/// same angles and the reported error estimate (statistical part, discretisation parts by name).
struct Realization {
    intensity: Vec<f64>,
    std: Vec<f64>,
    want: Vec<f64>,
    statistical: Option<f64>,
    parts: Vec<(String, f64)>,
    /// Φ of the same lines with every automatic cut moved 25 % outward
    /// (`Bandlimit::Factor(1.25)`, no jackknife), when asked for.
    wide: Option<Vec<f64>>,
}

/// `k` independent realizations (seeds `seed0..seed0 + k`) of `acf` at 128 lines × 2048
/// points over 40 um (the `--quick` bench size), each predicted under `accuracy` and paired
/// with its truth (the series for a Gaussian ACF, a numerical Hankel transform otherwise).
fn realizations(
    acf: Acf,
    sigma: f64,
    t: f64,
    k: usize,
    seed0: u64,
    accuracy: gonio::physics::Accuracy,
    wide: bool,
) -> Vec<Realization> {
    let (lines, points, length) = (128, 2048, 40.0);
    let dx = length / points as f64;
    let mut req = request(sweep(), AL);
    req.accuracy = accuracy;
    (0..k as u64)
        .map(|i| {
            let z = synth::profiles(acf, sigma, t, lines, points, length, seed0 + i);
            let set = ProfileSet::new("r", 0.0, "b", dx, &z).unwrap();
            let p = predict(std::slice::from_ref(&set), &req).unwrap();
            let wide = wide.then(|| {
                let mut w = req.clone();
                w.accuracy.bandlimit = gonio::physics::Bandlimit::Factor(1.25);
                w.accuracy.error_blocks = 0;
                predict(&[set], &w).unwrap().curves[0].intensity.clone()
            });
            let want = match acf {
                Acf::Gaussian => gaussian_truth(&p, sigma, t, length),
                Acf::Exponential => exponential_truth(&p, &req, sigma, t),
            };
            let c = &p.curves[0];
            Realization {
                intensity: c.intensity.clone(),
                std: c.intensity_std.clone().expect("a standard error per angle"),
                want,
                statistical: p.report.error.statistical,
                parts: (p.report.error.discretisation.iter())
                    .map(|d| (d.what.clone(), d.error))
                    .collect(),
                wide,
            }
        })
        .collect()
}

/// Per-angle spread of Φ over `k` independent realizations ([`realizations`], exact
/// accuracy) and the ratio of each realization's jackknife standard error to that spread: RMS
/// over the angles where the mean Φ is above 1 % of its peak, per realization. Returns
/// (median ratio, all ratios).
fn jackknife_over_spread(acf: Acf, sigma: f64, t: f64, k: usize, seed0: u64) -> (f64, Vec<f64>) {
    let all = realizations(
        acf,
        sigma,
        t,
        k,
        seed0,
        gonio::physics::Accuracy::exact(),
        false,
    );
    let mut actual: Vec<(f64, f64)> = all
        .iter()
        .map(|r| {
            (
                nrmse(&r.intensity, &r.want),
                r.statistical.unwrap_or(f64::NAN),
            )
        })
        .collect();
    let runs: Vec<(Vec<f64>, Vec<f64>)> = all.into_iter().map(|r| (r.intensity, r.std)).collect();
    actual.sort_by(|a, b| a.0.total_cmp(&b.0));
    eprintln!(
        "{acf:?}: NRMSE against the truth over the realizations {:.4}–{:.4} (median {:.4}); statistical part (all angles) {:?}",
        actual[0].0,
        actual[k - 1].0,
        actual[k / 2].0,
        actual
            .iter()
            .map(|a| (a.1 * 1e4).round() / 1e4)
            .collect::<Vec<_>>()
    );
    let n = runs[0].0.len();
    let kf = k as f64;
    let mean: Vec<f64> = (0..n)
        .map(|a| runs.iter().map(|r| r.0[a]).sum::<f64>() / kf)
        .collect();
    let spread: Vec<f64> = (0..n)
        .map(|a| (runs.iter().map(|r| (r.0[a] - mean[a]).powi(2)).sum::<f64>() / (kf - 1.0)).sqrt())
        .collect();
    let peak = mean.iter().cloned().fold(0.0, f64::max);
    let lit: Vec<usize> = (0..n).filter(|&a| mean[a] > 0.01 * peak).collect();
    let rms = |v: &dyn Fn(usize) -> f64| {
        (lit.iter().map(|&a| v(a).powi(2)).sum::<f64>() / lit.len() as f64).sqrt()
    };
    let s_spread = rms(&|a| spread[a]);
    let mut ratios: Vec<f64> = runs.iter().map(|r| rms(&|a| r.1[a]) / s_spread).collect();
    let per_angle: Vec<f64> = {
        let mut v: Vec<f64> = lit
            .iter()
            .map(|&a| {
                let mut q: Vec<f64> = runs.iter().map(|r| r.1[a] / spread[a]).collect();
                q.sort_by(f64::total_cmp);
                q[k / 2]
            })
            .collect();
        v.sort_by(f64::total_cmp);
        v
    };
    ratios.sort_by(f64::total_cmp);
    let median = ratios[k / 2];
    eprintln!(
        "{acf:?} σ={sigma} T={t}: spread {:.4} of the peak over {k} realizations, jackknife/spread median {median:.3} (range {:.3}–{:.3}), per-angle median ratio quartiles {:.3} {:.3} {:.3}",
        s_spread / peak,
        ratios[0],
        ratios[k - 1],
        per_angle[per_angle.len() / 4],
        per_angle[per_angle.len() / 2],
        per_angle[3 * per_angle.len() / 4],
    );
    (median, ratios)
}

/// The jackknife standard error of one realization agrees with the independent truth, the
/// spread of Φ over 12 independent realizations, within a factor 1.5 on a rough Gaussian
/// surface (g ≈ 60 at specular) and on the exponential (cusp) one (g ≈ 47). With 12
/// realizations the spread itself is known to about ±20 % (χ² with 11 degrees of freedom per
/// angle, pooled over correlated angles), well inside the factor asked.
#[test]
fn jackknife_matches_the_spread_over_realizations() {
    for (acf, sigma, t, seed0) in [
        (Acf::Gaussian, 0.339, 4.0, 7100),
        (Acf::Exponential, 0.3, 3.0, 7200),
    ] {
        let (median, _) = jackknife_over_spread(acf, sigma, t, 12, seed0);
        assert!(
            (1.0 / 1.5..=1.5).contains(&median),
            "{acf:?}: jackknife / realization spread = {median}"
        );
    }
}

/// Richardson at a resolution threshold: on the exponential surface (σ = 0.3 um, T = 3 um,
/// g ≈ 47 at specular; its MACF decays over T/g ≈ 0.064 um) the analysed spacing dx×4
/// (0.078 um) still resolves the collapse with the sub-sample cusp model, but every second lag
/// (0.156 um) does not when the model is refitted there: a plain (Φ_2h − Φ_h)/3 put the
/// lag-sampling part at 12 % against an actual error under 1 %. At dx×4 the lag-sampling and
/// cusp-model parts (in quadrature: the discretisation of the MACF at spacing h) are within a
/// factor 3 of the actual resampling error (the change from the native-spacing run on the
/// same lines), and the method names the regime check;
/// at dx×8, past the threshold (actual error tens of percent against the exact transform, a
/// numerical Hankel transform of the true MACF), the total estimate is still conservative.
#[test]
fn lag_sampling_estimate_holds_at_a_resolution_threshold() {
    let (sigma, t) = (0.3, 3.0);
    let (lines, points, length) = (128, 2048, 40.0);
    let dx = length / points as f64;
    let z = synth::profiles(Acf::Exponential, sigma, t, lines, points, length, 9005);
    let set = ProfileSet::new("exponential", 0.0, "b", dx, &z).unwrap();
    let mut req = request(sweep(), AL);
    req.accuracy = gonio::physics::Accuracy::exact();
    let native = predict(std::slice::from_ref(&set), &req).unwrap();
    let want = exponential_truth(&native, &req, sigma, t);
    let peak = want.iter().cloned().fold(0.0, f64::max);
    for factor in [4.0, 8.0] {
        req.accuracy = gonio::physics::Accuracy {
            dx: gonio::physics::Resample::Um(dx * factor),
            ..Default::default()
        };
        let p = predict(std::slice::from_ref(&set), &req).unwrap();
        assert_eq!(p.theta_l, native.theta_l);
        let got = &p.curves[0].intensity;
        let actual = nrmse(got, &want);
        let resampling = nrmse(got, &native.curves[0].intensity)
            * native.curves[0]
                .intensity
                .iter()
                .cloned()
                .fold(0.0, f64::max)
            / peak;
        let e = &p.report.error;
        let lag = e
            .discretisation
            .iter()
            .find(|d| d.what == "lag_sampling")
            .expect("a lag-sampling part");
        eprintln!(
            "dx×{factor}: actual {actual:.4} (change from native {resampling:.4}), estimated {:.4}, statistical {:.4}, parts {:?}; lag_sampling: {}",
            e.total,
            e.statistical.unwrap_or(f64::NAN),
            e.discretisation
                .iter()
                .map(|d| (d.what.clone(), d.error))
                .collect::<Vec<_>>(),
            lag.method
        );
        assert!(
            lag.method.contains("successive differences"),
            "{}",
            lag.method
        );
        // The discretisation of the MACF at lag spacing h: the piecewise-linear slices
        // (lag_sampling) and, where they collapse within a sample, the cusp model.
        let lags = e
            .discretisation
            .iter()
            .filter(|d| d.what == "lag_sampling" || d.what == "cusp_model")
            .map(|d| d.error * d.error)
            .sum::<f64>()
            .sqrt();
        if factor == 4.0 {
            assert!(
                lags >= resampling / 3.0 && lags <= 3.0 * resampling,
                "dx×4: lag_sampling ⊕ cusp_model {lags} vs actual resampling error {resampling}"
            );
        } else {
            assert!(actual > 0.1, "dx×8 is past the threshold: actual {actual}");
            assert!(
                e.total >= actual,
                "dx×8: estimated {} below actual {actual}",
                e.total
            );
        }
    }
}

// ---- the discretisation parts against the bias over realizations ----

/// RMS over the angles `lit` of the mean over realizations of `d[realization][angle]`, and
/// the noise of that mean (per-angle spread over √K, RMS over `lit`), both over `peak`. The
/// first has the noise removed in quadrature: an estimate of the systematic part alone.
fn mean_and_noise(d: &[Vec<f64>], lit: &[usize], peak: f64) -> (f64, f64) {
    let kf = d.len() as f64;
    let (mut mean_sq, mut noise_sq) = (0.0, 0.0);
    for &a in lit {
        let m = d.iter().map(|r| r[a]).sum::<f64>() / kf;
        let var = d.iter().map(|r| (r[a] - m).powi(2)).sum::<f64>() / (kf - 1.0);
        mean_sq += m * m;
        noise_sq += var / kf;
    }
    let n = lit.len() as f64;
    (
        ((mean_sq - noise_sq) / n).max(0.0).sqrt() / peak,
        (noise_sq / n).sqrt() / peak,
    )
}

/// What [`bias_and_parts`] measures, relative NRMSE (see there).
#[derive(Debug)]
struct BiasAndParts {
    /// Systematic error of Φ: the mean of Φ − truth, its noise removed, and that noise.
    bias: f64,
    bias_noise: f64,
    /// Systematic part of the change when every cut moves 25 % outward, and its noise.
    widening: f64,
    widening_noise: f64,
    /// Median over the realizations of the reported bandlimit part, and of the other
    /// discretisation parts in quadrature.
    bandlimit: f64,
    others: f64,
}

/// The systematic error of the default prediction against the reported discretisation parts,
/// over `k` independent realizations ([`realizations`]). The bias is the mean over the
/// realizations of Φ − truth (its statistical noise falls as 1/√k); the systematic part of the
/// bandlimit change is the mean of Φ(cuts × 1.25) − Φ, the very difference the bandlimit part
/// reports per realization (checked here). Both as RMS over the angles where the truth is
/// above 1 % of its peak, over that peak.
fn bias_and_parts(acf: Acf, sigma: f64, t: f64, k: usize, seed0: u64) -> BiasAndParts {
    let runs = realizations(
        acf,
        sigma,
        t,
        k,
        seed0,
        gonio::physics::Accuracy::default(),
        true,
    );
    let want = &runs[0].want;
    for r in &runs {
        assert_eq!(&r.want, want, "one truth for every realization");
    }
    let peak = want.iter().cloned().fold(0.0, f64::max);
    let lit: Vec<usize> = (0..want.len()).filter(|&a| want[a] > 0.01 * peak).collect();
    let part = |r: &Realization, what: &str| {
        r.parts
            .iter()
            .filter(|p| p.0 == what)
            .map(|p| p.1)
            .sum::<f64>()
    };
    let diff: Vec<Vec<f64>> = runs
        .iter()
        .map(|r| r.intensity.iter().zip(want).map(|(a, b)| a - b).collect())
        .collect();
    let widening: Vec<Vec<f64>> = runs
        .iter()
        .map(|r| {
            let w = r.wide.as_ref().expect("the wide-cut run");
            let d: Vec<f64> = w.iter().zip(&r.intensity).map(|(a, b)| a - b).collect();
            // The reported part is exactly this difference (all angles, over Φ's peak).
            let own_peak = r.intensity.iter().cloned().fold(0.0, f64::max);
            let rms = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt() / own_peak;
            let reported = part(r, "bandlimit");
            assert!(
                (rms - reported).abs() <= 1e-6 * reported,
                "Φ(Bandlimit::Factor(1.25)) − Φ gives {rms}, the reported bandlimit part {reported}"
            );
            d
        })
        .collect();
    let (bias, bias_noise) = mean_and_noise(&diff, &lit, peak);
    let (widening_sys, widening_noise) = mean_and_noise(&widening, &lit, peak);
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let out = BiasAndParts {
        bias,
        bias_noise,
        widening: widening_sys,
        widening_noise,
        bandlimit: median(runs.iter().map(|r| part(r, "bandlimit")).collect()),
        others: median(
            runs.iter()
                .map(|r| {
                    (r.parts.iter())
                        .filter(|p| p.0 != "bandlimit")
                        .map(|p| p.1 * p.1)
                        .sum::<f64>()
                        .sqrt()
                })
                .collect(),
        ),
    };
    eprintln!(
        "{acf:?} σ={sigma} T={t}, {k} realizations: {out:?}; median lag_sampling {:.4}, statistical {:.4}, actual NRMSE {:.4}",
        median(runs.iter().map(|r| part(r, "lag_sampling")).collect()),
        median(
            runs.iter()
                .map(|r| r.statistical.unwrap_or(f64::NAN))
                .collect()
        ),
        median(runs.iter().map(|r| nrmse(&r.intensity, &r.want)).collect()),
    );
    out
}

/// The bandlimit part against the systematic error of the default prediction, over 48
/// independent realizations at the `--quick` size, on a g ≈ 60 Gaussian surface and the
/// exponential (g ≈ 47) one. Measured (relative NRMSE; bias and widening over the angles where
/// the truth is above 1 % of its peak, ± the noise of the mean over 48; parts as reported,
/// all angles, median over the realizations):
///
/// | case | bias of Φ | systematic widening | bandlimit part | other parts |
/// |---|---|---|---|---|
/// | Gaussian g≈60 | 0.28 ± 0.53 % | 0.00 ± 0.28 % | 1.44 % | 0.54 % |
/// | exponential | 0.70 ± 0.36 % | 0.42 ± 0.22 % | 1.39 % | 0.52 % |
///
/// ("systematic widening": the mean of Φ(cuts × 1.25) − Φ, the difference the bandlimit part
/// reports per realization.) So the discretisation parts together bound the bias with room
/// (1.5 % against ≤ 1.1 % at one noise above), and the bandlimit part is not more than 3× the
/// bias plus its noise (1.8× and 1.3×), the threshold for calling it grossly conservative.
/// But it is 2.2–5× its own systematic part: per realization the widening change is mostly
/// the statistical scatter of the MACF over the extra 25 % of lags (zero-mean noise, whose
/// mean over the realizations vanishes), which is not an error of Φ (those lags are not used).
/// On the exponential case the systematic widening with the other parts in quadrature
/// (0.67 %) accounts for the bias (0.70 %); the other parts alone (0.52 %) would not.
#[test]
fn bandlimit_part_against_the_bias_over_realizations() {
    for (acf, sigma, t, seed0) in [
        (Acf::Gaussian, 0.339, 4.0, 7300),
        (Acf::Exponential, 0.3, 3.0, 7400),
    ] {
        let m = bias_and_parts(acf, sigma, t, 48, seed0);
        let disc = m.bandlimit.hypot(m.others);
        assert!(
            disc >= m.bias + m.bias_noise,
            "{acf:?}: discretisation parts {disc} do not bound the bias: {m:?}"
        );
        assert!(
            m.bandlimit <= 3.0 * (m.bias + m.bias_noise),
            "{acf:?}: bandlimit part more than 3× the bias plus its noise: {m:?}"
        );
        assert!(
            m.bandlimit >= 1.5 * (m.widening + m.widening_noise),
            "{acf:?}: bandlimit part no longer mostly the scatter of the extra lags: {m:?}"
        );
    }
}

// ---- the coherent plateau decision against realizations with a known level ----

/// The distinct hz of `theta_l` (rad) at θv = 24.6°, ascending.
fn distinct_hz(theta_l: &[f64]) -> Vec<f64> {
    let tv = THETA_V_DEG.to_radians();
    let mut hz: Vec<f64> = theta_l
        .iter()
        .map(|&tl| gonio::physics::geometry::InPlane::new(tv, tl).half.hz)
        .collect();
    hz.sort_by(f64::total_cmp);
    hz.dedup();
    hz
}

/// Contiguous blocks of lines the routes split the lines into for the jackknife (their default
/// `accuracy.error_blocks`; a single set gets all of them).
const BLOCKS: usize = 16;

/// Every hz's tail of the pooled unbiased MACF of `set` (one profile direction), as the routes
/// measure it (λ = 0.5 um): the autocorrelation sums of [`BLOCKS`] contiguous blocks of lines
/// (`mpsd::block_sums`), `Plateau::estimate` of r over lags 0..L from their total, and the tail
/// means with each block left out (`left_out_tail_means`), for `TailLevel::pooled`.
fn tails_at(set: &ProfileSet, hz: &[f64]) -> Vec<DirectionTail> {
    let k = 2.0 * std::f64::consts::PI / 0.5;
    let (n, points) = (set.len(), set.points());
    let len = mpsd::fft_len_for(points);
    let mut plans = Plans::new();
    let forward = mpsd::Forward::F64(plans.forward(len));
    let inverse = plans.inverse(len);
    let ranges: Vec<std::ops::Range<usize>> = (0..BLOCKS)
        .map(|b| b * n / BLOCKS..(b + 1) * n / BLOCKS)
        .collect();
    hz.par_iter()
        .map_init(mpsd::Workspace::default, |ws, &h| {
            let blocks: Vec<Vec<Complex64>> = ranges
                .iter()
                .map(|r| {
                    let a = 2.0 * k * h;
                    mpsd::block_sums(set, r.clone(), a, &forward, inverse.as_ref(), points, ws).0
                })
                .collect();
            let total: Vec<Complex64> = (0..points)
                .map(|d| blocks.iter().map(|b| b[d]).sum())
                .collect();
            let plateau = Plateau::estimate(&pooled_macf(&[(&total, n, points, false)]));
            let (from, to) = plateau.tail;
            let sums = TailSums {
                total: total[from..to].to_vec(),
                lines: n,
                points,
                blocks: (blocks.iter().zip(&ranges))
                    .map(|(b, r)| (b[from..to].to_vec(), r.len()))
                    .collect(),
            };
            DirectionTail {
                plateau,
                lines: n,
                left_out: left_out_tail_means(from, &[sums]),
            }
        })
        .collect()
}

/// Mean and sample standard deviation.
fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|z| (z - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    (mean, sd)
}

/// The standard error of the tail level is calibrated, and the guard against false plateaus
/// (`macf::coherent_levels`) holds at its nominal level: 32 independent rough Gaussian
/// realizations (σ = 0.339 um, T = 4 um, 128 lines × 2048 points over 40 um, the surfaces of
/// `jackknife_matches_the_spread_over_realizations`; g = 36–77 over the 0.5° sweep, so the true
/// c ≤ e^{−36} ≈ 0: the tail mean's truth is 0 and any kept plateau is false).
///
/// Calibration: z = tail mean / standard error at the lowest hz, one per realization
/// (independent). With a right standard error z has mean 0 and standard deviation 1 — exactly
/// 1 for a normal z, √(15/13) = 1.074 for the Student t₁₅ that a jackknife variance with
/// 16 − 1 degrees of freedom makes of it. The sample standard deviation s of 32 draws has
/// 31 s²/σ² distributed as χ²₃₁, whose 0.5 % and 99.5 % quantiles (14.46, 55.0) put s within
/// [0.683 σ, 1.332 σ] with 99 % probability: the band [0.68, 1.43] spans σ from 1 to 1.074.
/// The τ-based standard error it replaces gave s = 1.71 on these seeds (measured 2026-12-24;
/// below 1.43 with probability ~3 % if that were its true scatter). The mean must lie within
/// 3 s/√32 of 0.
///
/// False plateaus: the run from the lowest hz makes the whole sweep one test at 3 standard
/// errors, passed by chance with probability 0.13 % (normal) to 0.45 % (t₁₅): 0.04–0.14
/// expected over the 32; at most 1 is allowed (2 or more has probability < 1 % at 0.14).
#[test]
fn rough_realizations_keep_no_coherent_plateau() {
    let (sigma, t, lines, points, length) = (0.339, 4.0, 128, 2048, 40.0);
    let hz = distinct_hz(&sweep());
    struct Run {
        /// Kept hz with the jackknife standard error, and with τ's (the former one).
        kept: usize,
        kept_tau: usize,
        /// z at the lowest hz, both ways.
        z: f64,
        z_tau: f64,
        /// Largest z over the hz, and the hz 3 standard errors up on their own.
        z_max: f64,
        alone: usize,
        blocks: usize,
    }
    let runs: Vec<Run> = (0..32u64)
        .into_par_iter()
        .map(|i| {
            let z = synth::profiles(Acf::Gaussian, sigma, t, lines, points, length, 8100 + i);
            let set = ProfileSet::new("r", 0.0, "b", length / points as f64, &z).unwrap();
            let tails = tails_at(&set, &hz);
            let levels: Vec<Option<TailLevel>> = tails
                .iter()
                .map(|d| TailLevel::pooled(std::slice::from_ref(d)))
                .collect();
            let tau: Vec<Option<TailLevel>> = tails
                .iter()
                .map(|d| {
                    let alone = DirectionTail {
                        left_out: Vec::new(),
                        ..d.clone()
                    };
                    TailLevel::pooled(&[alone])
                })
                .collect();
            let kept = |l: &[Option<TailLevel>]| {
                coherent_levels(&hz, l).iter().filter(|&&c| c > 0.0).count()
            };
            // z of every tail, flat or not (a tail that is not flat takes no part in the
            // decision, but its mean and standard error are still a draw to calibrate on).
            let zs: Vec<f64> = tails
                .iter()
                .map(|d| {
                    let flat = DirectionTail {
                        plateau: Plateau {
                            flat: true,
                            ..d.plateau
                        },
                        ..d.clone()
                    };
                    let l = TailLevel::pooled(&[flat]).unwrap();
                    assert_eq!(l.blocks, BLOCKS, "the standard error from the jackknife");
                    d.plateau.tail_mean / l.se
                })
                .collect();
            Run {
                kept: kept(&levels),
                kept_tau: kept(&tau),
                z: zs[0],
                z_tau: tails[0].plateau.tail_mean / tails[0].plateau.tail_se,
                z_max: zs.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
                alone: (tails.iter().zip(&zs))
                    .filter(|(d, z)| d.plateau.flat && **z > 3.0)
                    .count(),
                blocks: levels.iter().flatten().map(|l| l.blocks).min().unwrap_or(0),
            }
        })
        .collect();
    let count = |f: &dyn Fn(&Run) -> bool| runs.iter().filter(|r| f(r)).count();
    let false_plateaus = count(&|r| r.kept > 0);
    let (mean, sd) = mean_sd(&runs.iter().map(|r| r.z).collect::<Vec<_>>());
    let (mean_tau, sd_tau) = mean_sd(&runs.iter().map(|r| r.z_tau).collect::<Vec<_>>());
    eprintln!(
        "{} hz, {} realizations: lowest-hz z mean {mean:.2} sd {sd:.2} with the jackknife, mean {mean_tau:.2} sd {sd_tau:.2} with τ; realizations with a kept plateau {false_plateaus} (τ: {}), with one hz alone 3 standard errors up {}; largest z per realization {:?}",
        hz.len(),
        runs.len(),
        count(&|r| r.kept_tau > 0),
        count(&|r| r.alone > 0),
        runs.iter()
            .map(|r| (r.z_max * 100.0).round() / 100.0)
            .collect::<Vec<_>>()
    );
    assert!(
        runs.iter().all(|r| r.blocks == BLOCKS),
        "every level from the jackknife"
    );
    assert!(false_plateaus <= 1, "{false_plateaus} false plateaus");
    assert!((0.68..=1.43).contains(&sd), "lowest-hz z scatter {sd}");
    let n = runs.len() as f64;
    assert!(mean.abs() < 3.0 * sd / n.sqrt(), "lowest-hz z mean {mean}");
}

/// The guard keeps the weak real plateau of issue #12: Gaussian lines as the validation bench
/// scans them (σ = 0.1 um, T = 1.5 um, 512 points over 40 um, 1024 lines: one bench direction
/// of two maps), over the bench's sweep θl = −56°..1° (g = 3.4–5.7, c = e^{−g} = 0.033–0.0032).
/// Every hz up to specular (g = 5.22, e^{−g} = 0.0054) must keep its plateau (a run cut short
/// by the guard would lose it), and there c must agree with e^{−g} within 3 of its standard
/// errors, widened by twice what the sample's own σ (known to ~0.5 % from ~27000 correlation
/// lengths) moves e^{−g} by (2g δσ/σ).
#[test]
fn a_weak_plateau_is_kept_over_a_sweep_at_its_level() {
    let (sigma, t, lines, points, length) = (0.1, 1.5, 1024, 512, 40.0);
    // The bench's whole degrees, and the specular angle itself.
    let theta_l: Vec<f64> = (-56..=1)
        .map(|d| d as f64)
        .chain([-THETA_V_DEG])
        .map(f64::to_radians)
        .collect();
    let hz = distinct_hz(&theta_l);
    let z = synth::profiles(Acf::Gaussian, sigma, t, lines, points, length, 8300);
    let set = ProfileSet::new("g", 0.0, "b", length / points as f64, &z).unwrap();
    let tails = tails_at(&set, &hz);
    let levels: Vec<Option<TailLevel>> = tails
        .iter()
        .map(|d| TailLevel::pooled(std::slice::from_ref(d)))
        .collect();
    assert!(levels.iter().all(|l| l.is_some_and(|l| l.blocks == BLOCKS)));
    let c = coherent_levels(&hz, &levels);
    let tv = THETA_V_DEG.to_radians();
    let spec = gonio::physics::geometry::InPlane::new(tv, -tv).half.hz;
    for (i, &h) in hz.iter().enumerate() {
        let g = truth::roughness_g(sigma, h, 0.5);
        let l = levels[i].unwrap_or(TailLevel {
            mean: 0.0,
            se: 0.0,
            blocks: 0,
            se_tau: 0.0,
        });
        eprintln!(
            "hz {h:.4} g {g:.2} e^-g {:.5} c {:.5} tail mean {:.5} se {:.5}",
            (-g).exp(),
            c[i],
            l.mean,
            l.se
        );
        if h <= spec + 1e-12 {
            assert!(c[i] > 0.0, "hz {h} (g {g}): plateau rejected, {l:?}");
        }
    }
    let i = hz.iter().position(|&h| (h - spec).abs() < 1e-12).unwrap();
    let g = truth::roughness_g(sigma, spec, 0.5);
    let want = (-g).exp();
    let se = levels[i].unwrap().se;
    let allowed = 3.0 * se + want * 2.0 * g * 0.01;
    assert!(
        (c[i] - want).abs() < allowed,
        "c {} at specular vs e^-g {want} (allowed {allowed})",
        c[i]
    );
}
