//! `gonio bench accuracy`: error against run time. Sweeps the discretisation knobs
//! ([`KNOBS`]) over synthetic surfaces with known truth ([`CASES`]: `physics::synth` lines,
//! `physics::truth` series or Hankel transforms), and writes `DIR/accuracy.csv`
//! (`case,lines,dx_um,hz_tolerance,precision,bandlimit,nrmse,peak_error,wall_s,peak_rss_mib`,
//! then `method,setting,estimated_error,estimated_parts`), `DIR/accuracy.svg`/`.png` (error against wall time,
//! log–log, Pareto front per case; [`super::accuracy_plot`]) and `DIR/summary.md` (the
//! recommended default and why). Seeds are fixed. A case or a knob setting is one row of its
//! table. The anisotropic cases ([`super::accuracy_aniso`]) add rows with the settings
//! `linear` and `elliptic` (the circumferential interpolation) and their own summary section.

use super::{INDEX, THETA_V_DEG, WAVELENGTH};
use crate::cli::predict::parse_sweep;
use crate::physics::geometry::InPlane;
use crate::physics::synth::{self, Acf};
use crate::physics::{
    self, Accuracy, Bandlimit, HzSampling, Method, Precision, PredictRequest, ProfileSet, Resample,
    fresnel, truth,
};
use anyhow::Context;
use clap::Args;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct AccuracyBench {
    /// Smaller surfaces and fewer settings (under a minute on two cores; run in CI).
    #[arg(long)]
    pub quick: bool,
    /// Output directory.
    #[arg(long, default_value = "bench-accuracy")]
    pub out: PathBuf,
    /// Light angles FROM:TO:STEP, degrees.
    #[arg(long, default_value = "-60:10:0.5", allow_hyphen_values = true)]
    pub theta_l: String,
}

/// The known truth of a case.
#[derive(Clone, Copy, Debug)]
pub enum Truth {
    /// Beckmann–Kirchhoff series of a Gaussian surface (with the window's coherent term).
    Series,
    /// Numerical Hankel transform of the exact diffuse MACF (any ACF shape).
    Hankel,
}

/// One synthetic surface.
#[derive(Clone, Copy, Debug)]
pub struct Case {
    pub name: &'static str,
    pub acf: Acf,
    /// Height std σ and correlation length T, um.
    pub sigma: f64,
    pub t: f64,
    pub truth: Truth,
    pub seed: u64,
}

/// g at specular is (2k cos θv σ)² = (22.85 σ)² at θv = 24.6°, λ = 0.5 um; T gives rms slopes
/// of 0.1–0.2, so every lobe lies inside the swept angles.
pub const CASES: &[Case] = &[
    Case {
        name: "gauss-g5",
        acf: Acf::Gaussian,
        sigma: 0.098,
        t: 1.5,
        truth: Truth::Series,
        seed: 9001,
    },
    Case {
        name: "gauss-g20",
        acf: Acf::Gaussian,
        sigma: 0.196,
        t: 2.5,
        truth: Truth::Series,
        seed: 9002,
    },
    Case {
        name: "gauss-g60",
        acf: Acf::Gaussian,
        sigma: 0.339,
        t: 4.0,
        truth: Truth::Series,
        seed: 9003,
    },
    Case {
        name: "smooth-g0.5",
        acf: Acf::Gaussian,
        sigma: 0.03,
        t: 1.5,
        truth: Truth::Series,
        seed: 9004,
    },
    Case {
        name: "exponential-g47",
        acf: Acf::Exponential,
        sigma: 0.3,
        t: 3.0,
        truth: Truth::Hankel,
        seed: 9005,
    },
    Case {
        name: "rough-g300",
        acf: Acf::Gaussian,
        sigma: 0.758,
        t: 8.0,
        truth: Truth::Series,
        seed: 9006,
    },
];

/// One knob setting: a name and the [`Accuracy`] it stands for, given the native spacing
/// (um) and the number of lines. `quick` settings also run under `--quick`.
pub struct Knob {
    pub name: &'static str,
    pub quick: bool,
    pub accuracy: fn(dx: f64, lines: usize) -> Accuracy,
}

pub const KNOBS: &[Knob] = &[
    Knob {
        name: "exact",
        quick: true,
        accuracy: |_, _| Accuracy::exact(),
    },
    Knob {
        name: "default",
        quick: true,
        accuracy: |_, _| Accuracy::default(),
    },
    Knob {
        name: "dx×2",
        quick: true,
        accuracy: |dx, _| with_dx(dx * 2.0),
    },
    Knob {
        name: "dx×4",
        quick: true,
        accuracy: |dx, _| with_dx(dx * 4.0),
    },
    Knob {
        name: "dx×8",
        quick: true,
        accuracy: |dx, _| with_dx(dx * 8.0),
    },
    Knob {
        name: "dx×16",
        quick: false,
        accuracy: |dx, _| with_dx(dx * 16.0),
    },
    Knob {
        name: "lines/4",
        quick: true,
        accuracy: |_, n| Accuracy {
            lines: Some(n / 4),
            ..Accuracy::default()
        },
    },
    Knob {
        name: "lines/16",
        quick: false,
        accuracy: |_, n| Accuracy {
            lines: Some(n / 16),
            ..Accuracy::default()
        },
    },
    Knob {
        name: "f32-native",
        quick: true,
        accuracy: |_, _| Accuracy {
            dx: Resample::Native,
            precision: Precision::F32,
            ..Accuracy::default()
        },
    },
    Knob {
        name: "hz-1e-4",
        quick: false,
        accuracy: |_, _| Accuracy {
            hz: HzSampling::Tolerance(1e-4),
            ..Accuracy::default()
        },
    },
    Knob {
        name: "per-hz",
        quick: false,
        accuracy: |_, _| Accuracy {
            hz: HzSampling::PerHz,
            ..Accuracy::exact()
        },
    },
    Knob {
        name: "bandlimit×0.75",
        quick: false,
        accuracy: |_, _| Accuracy {
            bandlimit: Bandlimit::Factor(0.75),
            ..Accuracy::default()
        },
    },
    Knob {
        name: "bandlimit×1.5",
        quick: false,
        accuracy: |_, _| Accuracy {
            bandlimit: Bandlimit::Factor(1.5),
            ..Accuracy::default()
        },
    },
    Knob {
        name: "padding-3",
        quick: false,
        accuracy: |_, _| Accuracy {
            padding: 3.0,
            ..Accuracy::default()
        },
    },
    Knob {
        name: "tolerance-2%",
        quick: true,
        accuracy: |_, _| Accuracy {
            tolerance_pct: Some(2.0),
            ..Accuracy::default()
        },
    },
];

fn with_dx(dx: f64) -> Accuracy {
    Accuracy {
        dx: Resample::Um(dx),
        ..Accuracy::default()
    }
}

/// One row of accuracy.csv.
#[derive(Clone, Debug)]
pub struct Row {
    pub case: String,
    pub setting: String,
    pub lines: usize,
    pub dx_um: f64,
    pub hz_tolerance: String,
    pub precision: String,
    pub bandlimit: String,
    pub nrmse: f64,
    pub peak_error: f64,
    pub wall_s: f64,
    pub peak_rss_mib: Option<f64>,
    pub estimated_error: f64,
    /// The estimate's parts, `name=value` joined by `;` (statistical first, then each
    /// discretisation part), so an estimate far from the actual error shows which part is off.
    pub estimated_parts: String,
}

/// `statistical=…;lag_sampling=…;…` of an error estimate (relative NRMSE each).
pub(crate) fn parts(e: &crate::physics::predict::ErrorEstimate) -> String {
    let mut out: Vec<String> = Vec::new();
    if let Some(s) = e.statistical {
        out.push(format!("statistical={s:.4e}"));
    }
    for d in &e.discretisation {
        out.push(format!("{}={:.4e}", d.what, d.error));
    }
    out.join(";")
}

/// Resets the kernel's peak-RSS mark of this process (Linux `clear_refs` 5); false elsewhere.
pub(crate) fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Peak resident set size since the last reset, MiB (Linux `VmHWM`).
pub(crate) fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Φ of the truth at every angle of `p` (the window's coherent term included for the series).
fn truth_curve(case: &Case, theta_l: &[f64], window: f64) -> Vec<f64> {
    let tv = THETA_V_DEG.to_radians();
    let k = std::f64::consts::TAU / WAVELENGTH;
    theta_l
        .iter()
        .map(|&tl| match case.truth {
            Truth::Series => {
                truth::beckmann_flux(case.sigma, case.t, tv, tl, WAVELENGTH, INDEX, window)
            }
            Truth::Hankel => {
                let geo = InPlane::new(tv, tl);
                let g = truth::roughness_g(case.sigma, geo.half.hz, WAVELENGTH);
                let acf = case.acf;
                let f = |r: f64| truth::diffuse_macf(g, acf.rho(r, case.t));
                // The MACF has decayed to e^{-g}-level noise by a few T/g; integrate well past.
                let r_max = (8.0 * case.t / g.max(1.0))
                    .max(2.0 * case.t)
                    .min(window / 2.0);
                let pbar = truth::hankel(f, geo.frequency(k), r_max, case.t / g.max(1.0) / 20.0);
                geo.geometric_factor() * fresnel::unpolarised(geo.cos_incidence(), INDEX) * pbar
            }
        })
        .collect()
}

/// (NRMSE against the truth's peak, relative error at the truth's peak angle).
fn errors(got: &[f64], want: &[f64]) -> (f64, f64) {
    let (imax, peak) = want
        .iter()
        .cloned()
        .enumerate()
        .fold((0, 0.0), |a, (i, v)| if v > a.1 { (i, v) } else { a });
    let ms = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        / want.len() as f64;
    (ms.sqrt() / peak, (got[imax] - want[imax]).abs() / peak)
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |v| format!("{v:.1}"))
}

pub fn run(b: AccuracyBench) -> anyhow::Result<ExitCode> {
    let theta_l_deg = parse_sweep(&b.theta_l)?;
    let (lines, points, length) = if b.quick {
        (128, 2048, 40.0)
    } else {
        (512, 4096, 80.0)
    };
    std::fs::create_dir_all(&b.out).with_context(|| format!("creating {}", b.out.display()))?;
    let dx = length / points as f64;
    let mut rows = Vec::new();
    let t_all = Instant::now();
    for case in CASES {
        // The very rough case needs a window of many correlation lengths.
        let z = synth::profiles(
            case.acf, case.sigma, case.t, lines, points, length, case.seed,
        );
        let set = ProfileSet::new(case.name, 0.0, "bench", dx, &z)?;
        drop(z);
        let mut want: Option<Vec<f64>> = None;
        for knob in KNOBS.iter().filter(|k| k.quick || !b.quick) {
            let req = PredictRequest {
                method: Method::Macf,
                theta_v: THETA_V_DEG.to_radians(),
                theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
                wavelength: WAVELENGTH,
                index: INDEX,
                azimuths: vec![0.0],
                interpolation: crate::physics::Interpolation::Auto,
                accuracy: (knob.accuracy)(dx, lines),
                microfacet: Default::default(),
            };
            let rss = reset_peak_rss();
            let t0 = Instant::now();
            let p = match physics::predict(std::slice::from_ref(&set), &req) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("{} {}: {e}", case.name, knob.name);
                    continue;
                }
            };
            let wall = t0.elapsed().as_secs_f64();
            let want = want.get_or_insert_with(|| truth_curve(case, &p.theta_l, length));
            let (nrmse, peak_error) = errors(&p.curves[0].intensity, want);
            let s = p.report.settings.clone().expect("MACF settings");
            let row = Row {
                case: case.name.into(),
                setting: knob.name.into(),
                lines: s.lines,
                dx_um: s.dx_um,
                hz_tolerance: s.hz_tolerance.map_or("per-hz".into(), |t| format!("{t:e}")),
                precision: s.precision.into(),
                bandlimit: s.bandlimit.to_string(),
                nrmse,
                peak_error,
                wall_s: wall,
                peak_rss_mib: if rss { peak_rss_mib() } else { None },
                estimated_error: p.report.error.total,
                estimated_parts: parts(&p.report.error),
            };
            eprintln!(
                "{:<16} {:<15} lines {:>4} dx {:.4} {} NRMSE {:.4} (est. {:.4}: {}) peak {:.4} {:.3} s",
                row.case,
                row.setting,
                row.lines,
                row.dx_um,
                row.precision,
                row.nrmse,
                row.estimated_error,
                row.estimated_parts,
                row.peak_error,
                row.wall_s
            );
            rows.push(row);
        }
    }
    // The anisotropic cases: linear against elliptic interpolation, several directions.
    let (aniso_rows, aniso_runs) =
        super::accuracy_aniso::run(b.quick, &theta_l_deg, lines, points, length)?;
    rows.extend(aniso_rows);
    let csv = b.out.join("accuracy.csv");
    std::fs::write(&csv, to_csv(&rows)).with_context(|| format!("writing {}", csv.display()))?;
    super::accuracy_plot::write(&rows, &b.out)?;
    let summary = b.out.join("summary.md");
    let mut md = summary_md(&rows, b.quick, lines, points, length);
    md.push_str(&super::accuracy_aniso::summary_md(&aniso_runs));
    std::fs::write(&summary, md).with_context(|| format!("writing {}", summary.display()))?;
    eprintln!(
        "{} runs in {:.1} s; wrote {}, accuracy.svg, accuracy.png, summary.md",
        rows.len(),
        t_all.elapsed().as_secs_f64(),
        csv.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// The CSV of the contract, then `method,setting,estimated_error,estimated_parts`.
pub fn to_csv(rows: &[Row]) -> String {
    let mut s = String::from(
        "case,lines,dx_um,hz_tolerance,precision,bandlimit,nrmse,peak_error,wall_s,peak_rss_mib,method,setting,estimated_error,estimated_parts\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{:.6},{},{},{},{:.6e},{:.6e},{:.4},{},macf,{},{:.6e},{}",
            r.case,
            r.lines,
            r.dx_um,
            r.hz_tolerance,
            r.precision,
            r.bandlimit,
            r.nrmse,
            r.peak_error,
            r.wall_s,
            fmt_opt(r.peak_rss_mib),
            r.setting,
            r.estimated_error,
            r.estimated_parts
        );
    }
    s
}

/// Indices of the rows of one case on its Pareto front (no other row is both faster and
/// more accurate), fastest first.
pub fn pareto(rows: &[&Row]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..rows.len())
        .filter(|&i| {
            !rows.iter().enumerate().any(|(j, o)| {
                j != i
                    && o.wall_s <= rows[i].wall_s
                    && o.nrmse <= rows[i].nrmse
                    && (o.wall_s < rows[i].wall_s || o.nrmse < rows[i].nrmse)
            })
        })
        .collect();
    idx.sort_by(|&a, &b| rows[a].wall_s.total_cmp(&rows[b].wall_s));
    idx
}

/// summary.md: per case the default against exact, the Pareto front, and the recommendation.
fn summary_md(rows: &[Row], quick: bool, lines: usize, points: usize, length: f64) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# gonio bench accuracy{}\n",
        if quick { " --quick" } else { "" }
    );
    let _ = writeln!(
        s,
        "Synthetic scans of {lines} lines × {points} points over {length} um per case, θv = {THETA_V_DEG}°, λ = {WAVELENGTH} um, Al; NRMSE against the known truth, relative to its peak.\n"
    );
    let _ = writeln!(
        s,
        "| case | exact NRMSE | default NRMSE | Δ (points) | exact s | default s | speed-up | default estimated error | Pareto front (fastest first) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    let mut worst_delta = f64::NEG_INFINITY;
    let mut speedups = Vec::new();
    let mut cases: Vec<&str> = rows.iter().map(|r| r.case.as_str()).collect();
    cases.dedup();
    for case in cases {
        let of: Vec<&Row> = rows.iter().filter(|r| r.case == case).collect();
        let find = |name: &str| of.iter().find(|r| r.setting == name).copied();
        let front: Vec<String> = pareto(&of).iter().map(|&i| of[i].setting.clone()).collect();
        if let (Some(e), Some(d)) = (find("exact"), find("default")) {
            let delta = 100.0 * (d.nrmse - e.nrmse);
            worst_delta = worst_delta.max(delta);
            speedups.push(e.wall_s / d.wall_s);
            let _ = writeln!(
                s,
                "| {case} | {:.3} % | {:.3} % | {delta:+.3} | {:.3} | {:.3} | {:.1}× | {:.3} % | {} |",
                100.0 * e.nrmse,
                100.0 * d.nrmse,
                e.wall_s,
                d.wall_s,
                e.wall_s / d.wall_s,
                100.0 * d.estimated_error,
                front.join(", ")
            );
        }
    }
    let min_speedup = speedups.iter().cloned().fold(f64::INFINITY, f64::min);
    let _ = writeln!(s, "\n## Recommended default\n");
    if worst_delta <= 0.2 {
        let _ = writeln!(
            s,
            "`auto` (the default of every knob). Over these cases it costs at most {worst_delta:+.3} points of NRMSE against `--exact` (budget +0.2) and is at least {min_speedup:.1}× faster. It resamples the lines only as far as the phase and the MACF decay at the highest hz allow, transforms in f32 only where the rounding is far below the diffuse MACF, keeps the proven 1e-9 hz interpolation, and reports a jackknife standard error per angle at the cost of the later stages only."
        );
    } else {
        let _ = writeln!(
            s,
            "`auto` exceeds the +0.2-point budget on some case (worst {worst_delta:+.3} points): use `--exact` or `--dx native` for such surfaces until the automatic resampling rule is tightened."
        );
    }
    let _ = writeln!(
        s,
        "\nEach row of accuracy.csv also gives the error gonio itself estimated (`estimated_error`: jackknife and discretisation parts), to be read against the actual `nrmse`. Timings are wall-clock on a shared machine: compare rows of one run only."
    );
    s
}
