//! `gonio bench`: benchmarks whose numbers go into BENCHMARKS.md.
//!
//! `gonio bench predict` writes synthetic rough-surface scans as .gsf files (afm's writer),
//! times the `gonio predict` pipeline in-process per stage (read + tilt, MPSD, MACF,
//! evaluation), runs a NumPy peer on the same files and compares the curves, and times the raw
//! FFTs alone (same count and size, same two-core pattern) to show how close the pipeline comes
//! to raw FFT throughput. Build with `--release`.
//!
//! `gonio bench load` ([`load`]) measures the API's responsiveness while predictions compute;
//! `gonio bench soak` (`soak.rs`) runs a sweep of thousands of points and watches the daemon's
//! memory and descriptors.
//!
//! The peer is the repo's own reference, `tests/peer/numpy_macf.py` (found through the crate's
//! directory at build time), unless `--peer` names another script speaking the same contract:
//! `PEER --theta-v DEG --theta-l=FROM:TO:STEP --wavelength UM --index N+Kj --out CSV FILE.gsf…`,
//! writing `theta_l_deg,intensity` rows. The interpreter is `--python`, else `GONIO_PYTHON`,
//! else `python3`; it needs numpy and scipy.
//!
//! `gonio bench microfacet` ([`microfacet`]) times the microfacet route's fit per stage.

pub mod microfacet;

pub mod accuracy;
mod accuracy_aniso;
mod accuracy_plot;
pub mod client;
mod kirchhoff2d;
pub mod load;
mod soak;
mod validate;
mod workers;

use super::predict::{InputSpec, load_with, parse_sweep};
use crate::afm::{self, Channel};
use crate::physics::mpsd::{Plans, fft_len_for};
use crate::physics::{self, Method, PredictRequest, synth};
use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use num_complex::Complex64;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::Instant;

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: BenchWhat,
}

#[derive(Debug, Subcommand)]
pub enum BenchWhat {
    /// `gonio predict` against the NumPy peer and against raw FFT throughput.
    Predict(PredictBench),
    /// Error against run time: the accuracy knobs on synthetic surfaces with known truth.
    Accuracy(accuracy::AccuracyBench),
    /// Wall time of the microfacet fit per stage (16 × 16 × 2 dictionary, 8 hz, 512 bins,
    /// two profile directions by default).
    Microfacet(microfacet::MicrofacetBench),
    /// `gonio kirchhoff2d` time per hz and peak memory on a synthetic map, and the bare FFTs.
    Kirchhoff2d(kirchhoff2d::Kirchhoff2dBench),
    /// Status-request latency and throughput idle and while predictions run (the real daemon
    /// as a child process), and the predictions' own time.
    Load(load::LoadBench),
    /// A long simulated sweep with clients polling and the event stream open: the daemon's
    /// memory and descriptors at start and end, every point stored once.
    Soak(soak::SoakBench),
    /// Prediction throughput with 1 and 2 `gonio worker`s on PostgreSQL against the SQLite
    /// single process, and claim latency under concurrent claimers (needs a PostgreSQL server).
    Workers(workers::WorkersBench),
    /// The 1D routes from simulated AFM scans against the 2D Kirchhoff route on the same maps
    /// (Gaussian, exponential, anisotropic and leafing-flake surfaces).
    Validate(validate::ValidateBench),
}

#[derive(Debug, Args)]
pub struct PredictBench {
    /// Scan lines in total (split evenly over --files files).
    #[arg(long, default_value_t = 1024)]
    pub lines: usize,
    /// Points per line.
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// Scan length, um.
    #[arg(long, default_value_t = 80.0)]
    pub length: f64,
    /// Number of .gsf files the lines are written to (one tilt batch).
    #[arg(long, default_value_t = 4)]
    pub files: usize,
    /// Light angles FROM:TO:STEP, degrees.
    #[arg(long, default_value = "-60:10:0.5", allow_hyphen_values = true)]
    pub theta_l: String,
    /// Python interpreter with numpy and scipy for the peer.
    #[arg(long, env = "GONIO_PYTHON", default_value = "python3")]
    pub python: PathBuf,
    /// The peer script; by default the repo's reference implementation.
    #[arg(long, default_value = REFERENCE_PEER)]
    pub peer: PathBuf,
    /// Run gonio only, without a peer.
    #[arg(long)]
    pub no_peer: bool,
    /// Directory for the generated files (default: a fresh temporary directory).
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Timed repetitions of the gonio pipeline (the best is reported).
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
}

pub fn run(args: BenchArgs) -> anyhow::Result<ExitCode> {
    match args.what {
        BenchWhat::Predict(b) => bench_predict(b),
        BenchWhat::Accuracy(b) => accuracy::run(b),
        BenchWhat::Microfacet(b) => microfacet::run(b),
        BenchWhat::Kirchhoff2d(b) => kirchhoff2d::run(b),
        BenchWhat::Load(b) => load::run(b),
        BenchWhat::Soak(b) => soak::run(b),
        BenchWhat::Workers(b) => workers::run(b),
        BenchWhat::Validate(b) => validate::run(b),
    }
}

/// The repo's NumPy reference implementation of the MACF route, located at build time.
pub const REFERENCE_PEER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/peer/numpy_macf.py");

const THETA_V_DEG: f64 = 24.6;
const WAVELENGTH: f64 = 0.5;
const INDEX: Complex64 = Complex64::new(0.8126, 6.0481);

/// Writes the synthetic batch: Gaussian surface σ = 0.25 um, T = 2.5 um (g ≈ 33 at specular,
/// like the thesis's rough samples), with per-line drift and a head tilt.
fn write_files(b: &PredictBench, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if b.files == 0 || !b.lines.is_multiple_of(b.files) {
        bail!(
            "--lines {} must split evenly over --files {}",
            b.lines,
            b.files
        );
    }
    let dx = b.length / b.points as f64;
    let mut z = synth::gaussian_profiles(0.25, 2.5, b.lines, b.points, b.length, 2026);
    synth::add_drift(&mut z, 0.3, 2027);
    synth::add_tilt(&mut z, 0.002, dx);
    let per = b.lines / b.files;
    let mut paths = Vec::new();
    for (f, chunk) in z.chunks(per).enumerate() {
        let channel = Channel {
            name: "Height".into(),
            unit: "um".into(),
            nx: b.points,
            ny: per,
            size_x: b.length,
            size_y: b.length * per as f64 / b.lines as f64,
            xy_unit: "um".into(),
            data: chunk.concat(),
        };
        let path = dir.join(format!("bench-{f}.gsf"));
        afm::gsf::save(&path, &channel).with_context(|| format!("writing {}", path.display()))?;
        paths.push(path);
    }
    Ok(paths)
}

/// Best-of-`repeat` run of the in-process pipeline, with its prediction and stage times.
struct GonioRun {
    total_s: f64,
    read_tilt_s: f64,
    /// Peak resident set size of the run (best repetition), MiB, where the OS reports it.
    peak_rss_mib: Option<f64>,
    prediction: physics::Prediction,
}

fn run_gonio(
    paths: &[PathBuf],
    theta_l_deg: &[f64],
    repeat: usize,
    accuracy: physics::Accuracy,
) -> anyhow::Result<GonioRun> {
    let inputs: Vec<InputSpec> = paths
        .iter()
        .map(|p| InputSpec {
            path: p.clone(),
            azimuth_deg: Some(0.0),
            batch: Some("bench".into()),
        })
        .collect();
    let req = PredictRequest {
        method: Method::Macf,
        theta_v: THETA_V_DEG.to_radians(),
        theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
        wavelength: WAVELENGTH,
        index: INDEX,
        azimuths: vec![0.0],
        interpolation: physics::Interpolation::Auto,
        accuracy,
        microfacet: Default::default(),
    };
    let mut best: Option<GonioRun> = None;
    for _ in 0..repeat.max(1) {
        // Peak RSS counts from here: the files on disk are not in memory yet.
        let _ = std::fs::write("/proc/self/clear_refs", "5");
        let t0 = Instant::now();
        // As `gonio predict` without `--report` loads: no autocorrelation length.
        let (sets, _) = load_with(
            &inputs,
            None,
            &super::predict::TermProgress::new(),
            afm::batch::Detail::WithoutAutocorrelation,
        )?;
        let read_tilt_s = t0.elapsed().as_secs_f64();
        let prediction = physics::predict(&sets, &req)?;
        let total_s = t0.elapsed().as_secs_f64();
        drop(sets);
        if best.as_ref().is_none_or(|b| total_s < b.total_s) {
            best = Some(GonioRun {
                total_s,
                read_tilt_s,
                peak_rss_mib: accuracy::peak_rss_mib(),
                prediction,
            });
        }
    }
    Ok(best.expect("at least one repetition"))
}

/// Times `count` forward FFTs of length `len` on both cores, as the pipeline runs them.
fn raw_fft_seconds(count: usize, len: usize) -> f64 {
    let mut plans = Plans::new();
    let fft = plans.forward(len);
    let t0 = Instant::now();
    (0..count).into_par_iter().for_each_init(
        || {
            let buf: Vec<Complex64> = (0..len)
                .map(|i| Complex64::from_polar(1.0, i as f64 * 0.37))
                .collect();
            (
                buf,
                vec![Complex64::new(0.0, 0.0); fft.get_inplace_scratch_len()],
            )
        },
        |(buf, scratch), _| fft.process_with_scratch(buf, scratch),
    );
    t0.elapsed().as_secs_f64()
}

/// The peer's wall time, s, and its (θl degrees, intensity) rows.
type PeerRun = (f64, Vec<(f64, f64)>);

/// Runs the peer; `None` with `--no-peer`. A missing script or interpreter, or a failing peer,
/// is an error: a benchmark that silently drops its comparison would mislead.
fn run_peer(b: &PredictBench, paths: &[PathBuf], dir: &Path) -> anyhow::Result<Option<PeerRun>> {
    if b.no_peer {
        return Ok(None);
    }
    if !b.peer.is_file() {
        bail!(
            "peer script {} not found (give --peer, or --no-peer)",
            b.peer.display()
        );
    }
    eprintln!("peer: {} {}", b.python.display(), b.peer.display());
    let out = dir.join("peer.csv");
    let t0 = Instant::now();
    let status = Command::new(&b.python)
        .arg(&b.peer)
        .args([
            "--theta-v",
            &THETA_V_DEG.to_string(),
            &format!("--theta-l={}", b.theta_l),
        ])
        .args([
            "--wavelength",
            &WAVELENGTH.to_string(),
            "--index",
            "0.8126+6.0481j",
            "--out",
        ])
        .arg(&out)
        .args(paths)
        .status()
        .with_context(|| {
            format!(
                "running {} (set --python or GONIO_PYTHON to an interpreter with numpy and scipy, or give --no-peer)",
                b.python.display()
            )
        })?;
    let seconds = t0.elapsed().as_secs_f64();
    if !status.success() {
        bail!("the peer {} failed ({status})", b.peer.display());
    }
    let text =
        std::fs::read_to_string(&out).with_context(|| format!("reading {}", out.display()))?;
    let mut rows = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let (t, v) = line
            .split_once(',')
            .with_context(|| format!("peer CSV line {}: {line:?}", n + 1))?;
        rows.push((t.trim().parse()?, v.trim().parse()?));
    }
    Ok(Some((seconds, rows)))
}

fn bench_predict(b: PredictBench) -> anyhow::Result<ExitCode> {
    let theta_l_deg = parse_sweep(&b.theta_l)?;
    let tmp;
    let dir = match &b.dir {
        Some(d) => {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            d.clone()
        }
        None => {
            tmp = std::env::temp_dir().join(format!("gonio-bench-{}", std::process::id()));
            std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
            tmp
        }
    };
    eprintln!(
        "writing {} lines × {} points over {} um to {} file(s) in {}",
        b.lines,
        b.points,
        b.length,
        b.files,
        dir.display()
    );
    let paths = write_files(&b, &dir)?;

    let exact = run_gonio(&paths, &theta_l_deg, b.repeat, physics::Accuracy::exact())?;
    let g = run_gonio(&paths, &theta_l_deg, b.repeat, physics::Accuracy::default())?;
    let t = &g.prediction.report.timings;
    let n_hz = g.prediction.report.hz.len();
    let fft_len = fft_len_for(b.points);
    let sampling = &g.prediction.report.mpsd_sampling;
    let ran = b.lines * sampling.transforms_per_set;
    let raw_ran = raw_fft_seconds(ran, fft_len);
    let raw_direct = raw_fft_seconds(b.lines * n_hz, fft_len);
    let peer = run_peer(&b, &paths, &dir)?;

    let threads = rayon::current_num_threads();
    println!("| quantity | value |");
    println!("|---|---|");
    println!(
        "| input | {} lines × {} points, {} angles, {} distinct hz |",
        b.lines,
        b.points,
        theta_l_deg.len(),
        n_hz
    );
    println!("| threads | {threads} |");
    println!(
        "| gonio total (best of {}) | {:.3} s |",
        b.repeat.max(1),
        g.total_s
    );
    println!("| · read + tilt | {:.3} s |", g.read_tilt_s);
    println!(
        "| · MPSD (phases + FFTs + autocorrelation) | {:.3} s |",
        t.mpsd_s
    );
    println!(
        "| · MACF (plateau, bandlimit, slices) | {:.3} s |",
        t.macf_s
    );
    println!(
        "| · evaluation (projection + transform) | {:.3} s |",
        t.evaluate_s
    );
    println!(
        "| MPSD sampling | {} ({} transforms per line, MACF error bound {:.1e}) |",
        sampling.scheme, sampling.transforms_per_set, sampling.macf_error_bound
    );
    println!("| raw FFTs alone, the {ran} × {fft_len} actually run | {raw_ran:.3} s |");
    println!(
        "| MPSD stage / those raw FFTs | {:.2} |",
        t.mpsd_s / raw_ran
    );
    println!(
        "| raw FFTs a per-hz method needs ({} × {fft_len}) | {raw_direct:.3} s |",
        b.lines * n_hz
    );
    if let Some((peer_s, rows)) = peer {
        if rows.len() != g.prediction.theta_l.len() {
            bail!(
                "the peer wrote {} rows, gonio predicted {} angles",
                rows.len(),
                g.prediction.theta_l.len()
            );
        }
        let ours = &g.prediction.curves[0].intensity;
        let peak = ours.iter().cloned().fold(0.0, f64::max);
        let (mut max_rel, mut max_peak) = (0.0_f64, 0.0_f64);
        let mut compared = 0;
        for ((td, v), (ot, o)) in rows.iter().zip(g.prediction.theta_l.iter().zip(ours)) {
            if (td - ot.to_degrees()).abs() > 1e-3 {
                bail!("peer angle {td} does not match ours {}", ot.to_degrees());
            }
            compared += 1;
            max_peak = max_peak.max((o - v).abs() / peak);
            if *v > 1e-3 * peak {
                max_rel = max_rel.max((o - v).abs() / v.abs());
            }
        }
        let name = b.peer.file_name().map_or_else(
            || b.peer.display().to_string(),
            |n| n.to_string_lossy().into(),
        );
        println!("| numpy peer ({name}) | {peer_s:.3} s |");
        println!("| speed-up over the peer | {:.1}× |", peer_s / g.total_s);
        println!(
            "| max relative difference (points above 1e-3 of peak, {compared} angles) | {:.2} % |",
            100.0 * max_rel
        );
        println!("| max difference / peak | {:.2} % |", 100.0 * max_peak);
    }
    // Default against --exact, both against the Beckmann truth of the synthetic surface.
    let truth: Vec<f64> = g
        .prediction
        .theta_l
        .iter()
        .map(|&tl| {
            physics::truth::beckmann_flux(
                0.25,
                2.5,
                THETA_V_DEG.to_radians(),
                tl,
                WAVELENGTH,
                INDEX,
                b.length,
            )
        })
        .collect();
    let nrmse = |p: &physics::Prediction| {
        let peak = truth.iter().cloned().fold(0.0, f64::max);
        let ms = p.curves[0]
            .intensity
            .iter()
            .zip(&truth)
            .map(|(a, t)| (a - t).powi(2))
            .sum::<f64>()
            / truth.len() as f64;
        ms.sqrt() / peak
    };
    let heights_mib = (b.lines * b.points * 8) as f64 / (1024.0 * 1024.0);
    let rss = |r: &GonioRun| {
        r.peak_rss_mib.map_or("n/a".to_string(), |m| {
            format!("{m:.0} MiB ({:.1}× the heights)", m / heights_mib)
        })
    };
    println!();
    println!("| run | total | NRMSE vs Beckmann | estimated error | peak RSS | settings |");
    println!("|---|---|---|---|---|---|");
    for (name, r) in [("--exact", &exact), ("default", &g)] {
        let s = r.prediction.report.settings.as_ref();
        println!(
            "| {name} | {:.3} s | {:.3} % | {:.3} % | {} | {} |",
            r.total_s,
            100.0 * nrmse(&r.prediction),
            100.0 * r.prediction.report.error.total,
            rss(r),
            s.map_or(String::new(), |s| format!(
                "{} lines, dx {:.4} um, {}, {} jackknife blocks",
                s.lines, s.dx_um, s.precision, s.error_blocks
            ))
        );
    }
    println!(
        "| default vs --exact | {:.1}× faster | {:+.3} points | | heights {heights_mib:.0} MiB | |",
        exact.total_s / g.total_s,
        100.0 * (nrmse(&g.prediction) - nrmse(&exact.prediction))
    );
    Ok(ExitCode::SUCCESS)
}
