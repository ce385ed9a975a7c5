//! `gonio bench validate`: the end-to-end validation of the 1D routes on surfaces that are not
//! Gaussian (thesis ch. 9 on leafing-flake paint; issue "2D heightfields, synthetic surfaces
//! and the flake-paint validation"). For each case, `physics::synth` makes 2D height maps
//! (Gaussian and exponential random surfaces, an anisotropic one, leafing-flake paint), the
//! AFM simulator ([`AfmSimulator`]: tip, noise, inter-line drift, one head tilt per batch)
//! scans them along x and y, each batch's tilt is removed as uploads remove it
//! (`afm::batch::remove_tilt`), and the MACF and microfacet routes predict the in-plane
//! reflectance at sample azimuths 0° and 90° from those scan lines alone. The truth is Stam's
//! 2D Kirchhoff formula (thesis Eq. 3.28, [`kirchhoff2d`]) on the very same maps, windowed as
//! the scans are long, so both estimate the same expected periodogram of one window.
//!
//! Scores per case, route and azimuth: NRMSE against the truth's peak with G = 1 (both sides
//! are absolute, um²), and after one least-squares scale per route common to all cases (what a
//! calibration G would absorb; ideally 1); the truth's own noise (RMS of the 2D route's
//! standard error over the truth's peak) says how much of the NRMSE is the truth's. Writes
//! `DIR/validate.csv` and `DIR/summary.md`. Seeds are fixed; lengths in um, angles in degrees.

use super::{INDEX, THETA_V_DEG, WAVELENGTH};
use crate::afm::batch::remove_tilt;
use crate::cli::predict::parse_sweep;
use crate::physics::kirchhoff2d::{Kirchhoff2dOptions, kirchhoff2d};
use crate::physics::synth::{Acf, AfmSimulator, FlakePaint, RandomSurface, random_surfaces};
use crate::physics::{self, Heightfield, Method, PredictRequest, ProfileSet};
use anyhow::Context;
use clap::Args;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct ValidateBench {
    /// Fewer and smaller maps (a few minutes on two cores).
    #[arg(long)]
    pub quick: bool,
    /// Output directory.
    #[arg(long, default_value = "bench-validate")]
    pub out: PathBuf,
    /// Light angles FROM:TO:STEP, degrees (each angle is one hz of the 2D route).
    #[arg(long, default_value = "-56:6:1", allow_hyphen_values = true)]
    pub theta_l: String,
}

/// What a case's maps are made of.
#[derive(Clone, Copy, Debug)]
pub enum Kind {
    Random(RandomSurface),
    Flakes(FlakePaint),
}

/// One validation surface.
#[derive(Clone, Copy, Debug)]
pub struct Case {
    pub name: &'static str,
    pub kind: Kind,
    pub seed: u64,
}

const fn random(acf: Acf, sigma: f64, tx: f64, ty: f64) -> Kind {
    Kind::Random(RandomSurface {
        acf,
        sigma,
        tx,
        ty,
        angle: 0.0,
    })
}

/// The thesis's paint (§5.1): flakes 5–20 um across, slants of a few degrees, most of the area
/// covered, on a rough binder; `slant_deg` and `coverage` vary.
const fn flakes(slant_deg: f64, coverage: f64) -> Kind {
    Kind::Flakes(FlakePaint {
        diameter: [5.0, 20.0],
        slant_rms: slant_deg * std::f64::consts::PI / 180.0,
        coverage,
        thickness: 0.2,
        jagged: 0.2,
        binder: RandomSurface {
            acf: Acf::Gaussian,
            sigma: 0.05,
            tx: 3.0,
            ty: 3.0,
            angle: 0.0,
        },
    })
}

pub const CASES: &[Case] = &[
    Case {
        name: "gauss-iso",
        kind: random(Acf::Gaussian, 0.1, 1.5, 1.5),
        seed: 7101,
    },
    Case {
        name: "gauss-aniso-2:1",
        kind: random(Acf::Gaussian, 0.1, 2.0, 4.0),
        seed: 7102,
    },
    Case {
        name: "exponential",
        kind: random(Acf::Exponential, 0.08, 2.0, 2.0),
        seed: 7103,
    },
    Case {
        name: "flakes-3deg",
        kind: flakes(3.0, 0.9),
        seed: 7104,
    },
    Case {
        name: "flakes-6deg",
        kind: flakes(6.0, 0.95),
        seed: 7105,
    },
];

/// Sizes of a run: maps per case, map side in points, spacing (um), scan line points.
struct Sizes {
    maps: usize,
    n: usize,
    d: f64,
    line_points: usize,
    scans: usize,
}

fn maps_of(case: &Case, s: &Sizes) -> anyhow::Result<Vec<Heightfield>> {
    let mut maps = Vec::with_capacity(s.maps);
    let mut seed = case.seed;
    while maps.len() < s.maps {
        match case.kind {
            Kind::Random(spec) => {
                for z in random_surfaces(&spec, s.n, s.n, s.d, s.d, seed)? {
                    if maps.len() < s.maps {
                        maps.push(Heightfield::new(case.name, s.n, s.n, s.d, s.d, z)?);
                    }
                }
            }
            Kind::Flakes(paint) => {
                maps.push(paint.generate(s.n, s.n, s.d, s.d, seed)?.heights);
            }
        }
        seed += 1;
    }
    Ok(maps)
}

/// What the simulated AFM adds to a map's rows.
#[derive(Clone, Copy, Debug)]
struct ScanEffects {
    /// Tip radius, um.
    tip_radius: f64,
    /// Height noise, um.
    noise: f64,
    /// Inter-line drift, um.
    drift: f64,
    /// One head tilt per batch, removed again as uploads remove it.
    tilt: bool,
}

/// The bench's simulator settings.
const BENCH_EFFECTS: ScanEffects = ScanEffects {
    tip_radius: 0.01,
    noise: 0.001,
    drift: 0.05,
    tilt: true,
};

/// The simulated AFM batches of every map: one along x, one along y (each its own head tilt,
/// removed again per batch, when `effects.tilt`).
fn scan_all(
    maps: &[Heightfield],
    s: &Sizes,
    seed: u64,
    effects: ScanEffects,
) -> anyhow::Result<Vec<ProfileSet>> {
    let mut sets = Vec::new();
    for (m, map) in maps.iter().enumerate() {
        for (k, along_y) in [false, true].into_iter().enumerate() {
            let afm = AfmSimulator {
                points: s.line_points,
                lines: 32,
                step: 1,
                line_step: 16,
                along_y,
                tip_radius: effects.tip_radius,
                noise: effects.noise,
                drift: effects.drift,
                tilt: match (effects.tilt, along_y) {
                    (false, _) => [0.0, 0.0],
                    (true, true) => [-0.0015, 0.002],
                    (true, false) => [0.002, 0.001],
                },
            };
            let batch = afm.batch(map, s.scans, seed + 10 * m as u64 + k as u64)?;
            let name = format!("map{m}-{}", if along_y { "y" } else { "x" });
            let mut scans = Vec::with_capacity(batch.scans.len());
            for (i, scan) in batch.scans.iter().enumerate() {
                scans.push(ProfileSet::new(
                    format!("{name}-{i:02}"),
                    batch.azimuth,
                    name.as_str(),
                    scan.dx,
                    &scan.lines,
                )?);
            }
            // The batch's head tilt is removed as every upload and `gonio predict` remove it
            // (`afm::batch::remove_tilt`, one slope per batch): left in, a 0.2 % slope turns the
            // phase by 2k hz · slope · x along each line and moves the coherent spike off the
            // specular angle, which the 2D truth (one plane removed per map) does not see.
            if effects.tilt {
                remove_tilt(&mut scans);
            }
            sets.extend(scans);
        }
    }
    Ok(sets)
}

/// One scored curve.
pub struct Row {
    pub case: String,
    pub route: &'static str,
    pub azimuth_deg: f64,
    /// NRMSE against the truth's peak with G = 1.
    pub nrmse: f64,
    /// NRMSE after the route's common scale.
    pub nrmse_scaled: f64,
    /// |error| at the truth's peak angle over the peak, G = 1.
    pub peak_error: f64,
    /// RMS standard error of the truth over its peak.
    pub truth_noise: f64,
    pub wall_s: f64,
    got: Vec<f64>,
    want: Vec<f64>,
}

fn rms_over_peak(got: &[f64], want: &[f64], scale: f64) -> f64 {
    let peak = want.iter().cloned().fold(0.0, f64::max);
    let ms = got
        .iter()
        .zip(want)
        .map(|(a, b)| (scale * a - b).powi(2))
        .sum::<f64>()
        / want.len() as f64;
    ms.sqrt() / peak
}

/// Relative-error weights: the least-squares scale `Σ g w / Σ g²` over curves each normalised
/// by its truth's peak, so that bright cases do not decide it alone.
fn common_scale(rows: &[&Row]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for r in rows {
        let peak = r.want.iter().cloned().fold(0.0, f64::max);
        for (g, w) in r.got.iter().zip(&r.want) {
            num += g * w / (peak * peak);
            den += g * g / (peak * peak);
        }
    }
    if den > 0.0 { num / den } else { 1.0 }
}

pub fn run(b: ValidateBench) -> anyhow::Result<ExitCode> {
    let theta_l_deg = parse_sweep(&b.theta_l)?;
    // 0.078125 um spacing resolves 2k h_xy up to π/dx = 40 rad/um, past every swept angle.
    let s = if b.quick {
        Sizes {
            maps: 2,
            n: 1024,
            d: 0.078125,
            line_points: 512,
            scans: 8,
        }
    } else {
        Sizes {
            maps: 4,
            n: 2048,
            d: 0.078125,
            line_points: 512,
            scans: 16,
        }
    };
    let window = s.line_points as f64 * s.d;
    std::fs::create_dir_all(&b.out).with_context(|| format!("creating {}", b.out.display()))?;
    let azimuths = vec![0.0, std::f64::consts::FRAC_PI_2];
    let request = |method| PredictRequest {
        method,
        theta_v: THETA_V_DEG.to_radians(),
        theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
        wavelength: WAVELENGTH,
        index: INDEX,
        azimuths: azimuths.clone(),
        interpolation: Default::default(),
        accuracy: Default::default(),
        microfacet: Default::default(),
    };
    let t_all = Instant::now();
    let mut rows: Vec<Row> = Vec::new();
    let mut truth_s = Vec::new();
    for case in CASES {
        let t0 = Instant::now();
        let maps = maps_of(case, &s).with_context(|| format!("{}: making the maps", case.name))?;
        let sets = scan_all(&maps, &s, case.seed * 7, BENCH_EFFECTS)
            .with_context(|| format!("{}: scanning the maps", case.name))?;
        let made = t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let opt = Kirchhoff2dOptions {
            window_um: Some(window),
            ..Default::default()
        };
        let truth = kirchhoff2d(&maps, &request(Method::Macf), &opt)
            .with_context(|| format!("{}: the 2D route", case.name))?;
        drop(maps);
        let t_truth = t0.elapsed().as_secs_f64();
        truth_s.push((case.name, truth.report.windows, t_truth));
        eprintln!(
            "{:<16} maps and scans {made:.1} s; 2D truth {} windows of {window:.1} um in {t_truth:.1} s",
            case.name, truth.report.windows
        );
        for (route, method) in [("macf", Method::Macf), ("microfacet", Method::Microfacet)] {
            let t0 = Instant::now();
            let p = match physics::predict(&sets, &request(method)) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("{} {route}: {e}", case.name);
                    continue;
                }
            };
            let wall = t0.elapsed().as_secs_f64();
            for (ci, curve) in p.curves.iter().enumerate() {
                // Both routes keep the angles the 2D route kept, or fewer: pair by angle.
                let tc = &truth.curves[ci];
                let (mut got, mut want, mut noise) = (Vec::new(), Vec::new(), Vec::new());
                for (i, tl) in p.theta_l.iter().enumerate() {
                    if let Some(j) = truth.theta_l.iter().position(|t| (t - tl).abs() < 1e-12) {
                        got.push(curve.intensity[i]);
                        want.push(tc.intensity[j]);
                        noise.push(tc.intensity_std.as_ref().map_or(0.0, |s| s[j]));
                    }
                }
                let peak = want.iter().cloned().fold(0.0, f64::max);
                let imax = (0..want.len())
                    .max_by(|&a, &b| want[a].total_cmp(&want[b]))
                    .unwrap_or(0);
                let row = Row {
                    case: case.name.into(),
                    route,
                    azimuth_deg: curve.azimuth.to_degrees(),
                    nrmse: rms_over_peak(&got, &want, 1.0),
                    nrmse_scaled: f64::NAN,
                    peak_error: (got[imax] - want[imax]).abs() / peak,
                    truth_noise: (noise.iter().map(|s| s * s).sum::<f64>() / noise.len() as f64)
                        .sqrt()
                        / peak,
                    wall_s: wall,
                    got,
                    want,
                };
                eprintln!(
                    "{:<16} {:<10} φ {:>4.0}° NRMSE {:.4} (truth noise {:.4}) peak {:.4} {:.2} s",
                    row.case,
                    row.route,
                    row.azimuth_deg,
                    row.nrmse,
                    row.truth_noise,
                    row.peak_error,
                    row.wall_s
                );
                rows.push(row);
            }
        }
    }
    let mut scales = Vec::new();
    for route in ["macf", "microfacet"] {
        let of: Vec<&Row> = rows.iter().filter(|r| r.route == route).collect();
        let g = common_scale(&of);
        scales.push((route, g));
        for r in rows.iter_mut().filter(|r| r.route == route) {
            r.nrmse_scaled = rms_over_peak(&r.got, &r.want, g);
        }
    }
    let mut csv =
        String::from("case,route,azimuth_deg,nrmse,nrmse_scaled,peak_error,truth_noise,wall_s\n");
    for r in &rows {
        let _ = writeln!(
            csv,
            "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.3}",
            r.case,
            r.route,
            r.azimuth_deg,
            r.nrmse,
            r.nrmse_scaled,
            r.peak_error,
            r.truth_noise,
            r.wall_s
        );
    }
    let csv_path = b.out.join("validate.csv");
    std::fs::write(&csv_path, csv).with_context(|| format!("writing {}", csv_path.display()))?;
    let md = summary_md(&rows, &scales, &truth_s, &s, window, &b);
    let md_path = b.out.join("summary.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    print!("{md}");
    eprintln!(
        "{} curves in {:.1} s; wrote {} and {}",
        rows.len(),
        t_all.elapsed().as_secs_f64(),
        csv_path.display(),
        md_path.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn summary_md(
    rows: &[Row],
    scales: &[(&str, f64)],
    truth: &[(&str, usize, f64)],
    s: &Sizes,
    window: f64,
    b: &ValidateBench,
) -> String {
    let mut md = String::new();
    let _ = writeln!(
        md,
        "Per case {} map(s) of {n}² points at {d} um ({side:.1} um square); scans of {} points \
         ({window:.1} um) × 32 lines, {} scans per direction per map; θl {} at θv = {THETA_V_DEG}°, \
         λ = {WAVELENGTH} um.{}\n",
        s.maps,
        s.line_points,
        s.scans,
        b.theta_l,
        if b.quick { " (--quick)" } else { "" },
        n = s.n,
        d = s.d,
        side = s.n as f64 * s.d,
    );
    md.push_str("| case | route | φ | NRMSE (G = 1) | NRMSE (common scale) | peak error | truth noise | route s |\n|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let _ = writeln!(
            md,
            "| {} | {} | {:.0}° | {:.2} % | {:.2} % | {:.2} % | {:.2} % | {:.2} |",
            r.case,
            r.route,
            r.azimuth_deg,
            100.0 * r.nrmse,
            100.0 * r.nrmse_scaled,
            100.0 * r.peak_error,
            100.0 * r.truth_noise,
            r.wall_s
        );
    }
    md.push('\n');
    for (route, g) in scales {
        let _ = writeln!(md, "- common scale of the {route} route: {g:.4}");
    }
    for (case, windows, t) in truth {
        let _ = writeln!(md, "- 2D truth of {case}: {windows} windows, {t:.1} s");
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_scanned_lines_keep_the_maps_coherent_level() {
        // Issue #12, the bisection: rows cut straight from two 1024² gauss-iso maps (no tip,
        // noise, drift or tilt), then with every effect of the bench's simulator. The MACF
        // route's coherent fraction at specular must be found (it was 0: the plateau test
        // compared the tail mean with single-lag scatter) and stand near the maps' own
        // |mean e^{iqz}|² (averaged over the maps, as the MACF pools |·|² within a map), within
        // about 3 standard errors of the pooled tail mean (~1e-3 on 2 × 512 lines of 40 um);
        // the simulator's effects must not move it (per-line offsets cancel in the MACF).
        let s = Sizes {
            maps: 2,
            n: 1024,
            d: 0.078125,
            line_points: 512,
            scans: 8,
        };
        let maps = maps_of(&CASES[0], &s).unwrap();
        let theta_v = THETA_V_DEG.to_radians();
        let hz = crate::physics::geometry::InPlane::new(theta_v, -theta_v)
            .half
            .hz;
        let q = 4.0 * std::f64::consts::PI / WAVELENGTH * hz;
        let own = maps
            .iter()
            .map(|map| {
                let z = map.z();
                let (mut re, mut im) = (0.0, 0.0);
                for v in z {
                    let (sn, cs) = (q * v).sin_cos();
                    re += cs;
                    im += sn;
                }
                (re * re + im * im) / (z.len() * z.len()) as f64
            })
            .sum::<f64>()
            / maps.len() as f64;
        let req = PredictRequest {
            method: Method::Macf,
            theta_v,
            theta_l: vec![-theta_v],
            wavelength: WAVELENGTH,
            index: INDEX,
            azimuths: vec![0.0],
            interpolation: Default::default(),
            accuracy: Default::default(),
            microfacet: Default::default(),
        };
        // The bench's scans with the simulator's effects off, then on.
        let c = |effects| {
            let sets = scan_all(&maps, &s, 7 * 7101, effects).unwrap();
            physics::predict(&sets, &req).unwrap().report.hz[0].coherent_fraction
        };
        let off = ScanEffects {
            tip_radius: 0.0,
            noise: 0.0,
            drift: 0.0,
            tilt: false,
        };
        let rows = c(off);
        let scanned = c(BENCH_EFFECTS);
        eprintln!("own {own:.5} rows {rows:.5} scanned {scanned:.5}");
        assert!(rows > 0.0, "no plateau on rows cut from the maps");
        assert!(
            (rows - own).abs() < 3e-3,
            "rows {rows} vs the maps' own {own}"
        );
        assert!(
            (scanned / rows - 1.0).abs() < 0.05,
            "scanned {scanned} vs rows {rows}"
        );
    }
}
