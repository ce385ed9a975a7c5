//! Integration tests: the repo's NumPy reference implementation of the MACF route
//! (`tests/peer/numpy_macf.py`, the default peer of `gonio bench predict`) against `gonio
//! predict` and against the Beckmann–Kirchhoff series (`physics::truth`), on synthetic .gsf
//! files with drift and head tilt, fixed seeds.
//!
//! The reference needs python3 with numpy and scipy: set `GONIO_PYTHON` to that interpreter
//! (`.ci/run` makes a venv and sets it). Without it the tests say so and pass without checking.

use gonio::physics::{synth, truth};
use num_complex::Complex64;
use std::path::{Path, PathBuf};
use std::process::Command;

const THETA_V_DEG: f64 = 24.6;
const AL: Complex64 = Complex64::new(0.8126, 6.0481);
const REFERENCE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/peer/numpy_macf.py");

fn python() -> Option<String> {
    let p = std::env::var("GONIO_PYTHON").ok().filter(|p| !p.is_empty());
    if p.is_none() {
        eprintln!(
            "skipped: set GONIO_PYTHON to a python3 with numpy and scipy to check tests/peer/numpy_macf.py"
        );
    }
    p
}

/// Synthetic Gaussian lines with per-line drift and a head tilt, written as one .gsf file.
fn write_surface(
    path: &Path,
    sigma: f64,
    t: f64,
    lines: usize,
    points: usize,
    length: f64,
    seed: u64,
) {
    let dx = length / points as f64;
    let mut z = synth::gaussian_profiles(sigma, t, lines, points, length, seed);
    synth::add_drift(&mut z, 0.3, seed + 1);
    synth::add_tilt(&mut z, 0.003, dx);
    let channel = gonio::afm::Channel {
        name: "Height".into(),
        unit: "um".into(),
        nx: points,
        ny: lines,
        size_x: length,
        size_y: length,
        xy_unit: "um".into(),
        data: z.concat(),
    };
    gonio::afm::gsf::save(path, &channel).unwrap();
}

/// `(theta_l_deg, intensity)` rows of a CSV, found by header name: gonio adds columns (such as
/// `intensity_std`) that the reference does not print, and the comparison is about these two.
fn rows(csv: &str) -> Vec<(f64, f64)> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("no {name} column in {csv}"))
    };
    let (a, b) = (col("theta_l_deg"), col("intensity"));
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[a].parse().unwrap(), f[b].parse().unwrap())
        })
        .collect()
}

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().expect("the command starts");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    eprint!("{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// Both curves over the angles both predicted.
struct Curves {
    angles: Vec<f64>,
    reference: Vec<f64>,
    gonio: Vec<f64>,
}

/// Runs the reference and `gonio predict` on the same inputs (`FILE[@AZ]` specs).
fn both(python: &str, inputs: &[String], theta_l: &str) -> Curves {
    let reference = run(Command::new(python)
        .arg(REFERENCE)
        .args([
            "--theta-v",
            &THETA_V_DEG.to_string(),
            &format!("--theta-l={theta_l}"),
            "--wavelength",
            "0.5",
            "--index",
            "0.8126+6.0481j",
        ])
        .args(inputs));
    let gonio = run(Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args([
            "predict",
            // The reference does the full computation; gonio's defaults may take shortcuts
            // whose error they estimate, so the implementation comparison is with --exact.
            "--exact",
            "--theta-v",
            &THETA_V_DEG.to_string(),
            &format!("--theta-l={theta_l}"),
            "--wavelength",
            "0.5",
            "--index",
            "0.8126+6.0481i",
        ])
        .args(inputs));
    let (r, g) = (rows(&reference), rows(&gonio));
    assert_eq!(r.len(), g.len(), "same angles predicted");
    for (a, b) in r.iter().zip(&g) {
        assert!((a.0 - b.0).abs() < 1e-6, "angles {} vs {}", a.0, b.0);
    }
    Curves {
        angles: r.iter().map(|v| v.0).collect(),
        reference: r.iter().map(|v| v.1).collect(),
        gonio: g.iter().map(|v| v.1).collect(),
    }
}

/// Largest |a − b| over the largest |b|.
fn max_diff_over_peak(a: &[f64], b: &[f64]) -> f64 {
    let peak = b.iter().cloned().fold(0.0, f64::max);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
        / peak
}

/// Root-mean-square difference over the peak of `want`.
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

fn series(theta_l_deg: &[f64], sigma: f64, t: f64, window: f64) -> Vec<f64> {
    theta_l_deg
        .iter()
        .map(|d| {
            truth::beckmann_flux(
                sigma,
                t,
                THETA_V_DEG.to_radians(),
                d.to_radians(),
                0.5,
                AL,
                window,
            )
        })
        .collect()
}

#[test]
fn numpy_reference_agrees_with_gonio_and_the_series_on_a_rough_surface() {
    let Some(python) = python() else { return };
    // g ≈ 33 at specular: all diffuse. Two files of one batch (tilt fitted across both).
    let (sigma, t, points, length) = (0.25, 1.5, 2048, 40.0);
    let dir = tempfile::tempdir().unwrap();
    let files: Vec<PathBuf> = (0..2)
        .map(|i| dir.path().join(format!("rough{i}.gsf")))
        .collect();
    for (i, f) in files.iter().enumerate() {
        write_surface(f, sigma, t, 128, points, length, 40 + 2 * i as u64);
    }
    let inputs: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
    let Curves {
        angles,
        reference: r,
        gonio: g,
    } = both(&python, &inputs, "-60:10:1");
    let want = series(&angles, sigma, t, length);
    let vs_gonio = max_diff_over_peak(&r, &g);
    let (r_truth, g_truth) = (nrmse(&r, &want), nrmse(&g, &want));
    eprintln!(
        "rough: reference vs gonio max diff/peak {vs_gonio:.4}; NRMSE vs series: reference {r_truth:.4}, gonio {g_truth:.4}"
    );
    // The same estimator on the same lines, with its own quadrature (projection grid, Fourier
    // sum): within 0.2 % of the peak (1e-4 observed).
    assert!(vs_gonio < 2e-3, "reference vs gonio: {vs_gonio}");
    // Against the series: the estimation noise of 256 lines, as the library's own test allows.
    assert!(r_truth < 0.05, "reference vs series: NRMSE {r_truth}");
    assert!(g_truth < 0.05, "gonio vs series: NRMSE {g_truth}");
}

#[test]
fn numpy_reference_agrees_on_the_coherent_spike_of_a_smooth_surface() {
    let Some(python) = python() else { return };
    // σ = 0.02 um: g ≈ 0.21 at specular, so c = e^{−g} ≈ 0.81 of the light is coherent.
    let (sigma, t, points, length) = (0.02, 1.0, 2048, 40.0);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("smooth.gsf");
    write_surface(&file, sigma, t, 128, points, length, 60);
    // Steps of 0.5° from −34.6° put one angle on specular (−24.6°).
    let Curves {
        angles,
        reference: r,
        gonio: g,
    } = both(&python, &[file.display().to_string()], "-34.6:-14.6:0.5");
    let at = angles
        .iter()
        .position(|a| (a + THETA_V_DEG).abs() < 1e-6)
        .expect("specular in the sweep");
    let want = series(&angles, sigma, t, length);
    let spike = |v: &[f64]| v[at] / want[at] - 1.0;
    eprintln!(
        "smooth: specular vs series: reference {:+.4}, gonio {:+.4}; reference vs gonio max diff/peak {:.2e}",
        spike(&r),
        spike(&g),
        max_diff_over_peak(&r, &g)
    );
    // The spike is c W² times the geometry: c is estimated from the same lines by both.
    assert!(
        spike(&r).abs() < 0.02,
        "reference spike off by {}",
        spike(&r)
    );
    assert!(spike(&g).abs() < 0.02, "gonio spike off by {}", spike(&g));
    assert!(max_diff_over_peak(&r, &g) < 2e-3);
    // Off specular the light is diffuse: both follow the series' wide lobe.
    let off: Vec<usize> = (0..angles.len())
        .filter(|&i| (angles[i] + THETA_V_DEG).abs() > 3.0)
        .collect();
    let pick = |v: &[f64]| off.iter().map(|&i| v[i]).collect::<Vec<f64>>();
    let (r_off, g_off, w_off) = (pick(&r), pick(&g), pick(&want));
    let (e_r, e_g) = (nrmse(&r_off, &w_off), nrmse(&g_off, &w_off));
    eprintln!("smooth, off specular: NRMSE vs series: reference {e_r:.4}, gonio {e_g:.4}");
    assert!(e_r < 0.02 && e_g < 0.02, "off-specular NRMSE {e_r}, {e_g}");
}

#[test]
fn numpy_reference_interpolates_two_azimuths_as_gonio_does() {
    let Some(python) = python() else { return };
    // An isotropic surface measured along 0° and 90°: circumferential interpolation of the
    // two slices (Eq. 8.18–8.19) must give the isotropic series, and both codes the same curve.
    let (sigma, t, points, length) = (0.25, 1.5, 2048, 40.0);
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("az0.gsf"), dir.path().join("az90.gsf"));
    write_surface(&a, sigma, t, 128, points, length, 70);
    write_surface(&b, sigma, t, 128, points, length, 72);
    let inputs = [format!("{}@0", a.display()), format!("{}@90", b.display())];
    let Curves {
        angles,
        reference: r,
        gonio: g,
    } = both(&python, &inputs, "-60:10:1");
    let want = series(&angles, sigma, t, length);
    let vs_gonio = max_diff_over_peak(&r, &g);
    let e_r = nrmse(&r, &want);
    eprintln!("two azimuths: reference vs gonio {vs_gonio:.4}, reference vs series NRMSE {e_r:.4}");
    assert!(vs_gonio < 2e-3, "reference vs gonio: {vs_gonio}");
    assert!(e_r < 0.06, "reference vs series: NRMSE {e_r}");
}

#[test]
fn numpy_reference_names_bad_input() {
    let Some(python) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.gsf");
    std::fs::write(
        &bad,
        b"Gwyddion Simple Field 1.0\nXRes = 4\nYRes = 2\n\0\0\0",
    )
    .unwrap();
    let out = Command::new(&python)
        .arg(REFERENCE)
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.gsf") && err.contains("XReal"), "{err}");
}
