//! `gonio bench microfacet`: wall time of the shaped-microfacet fit (thesis ch. 7) per stage,
//! on synthetic isotropic Gaussian scans measured along two profile directions (β = 0° and
//! 90°), for the reference size: 16 radii × 16 slants × 2 azimuth hats, 8 hz,
//! 512 frequency bins (with two directions the fit raises the hats to 4, one pair at each
//! direction, thesis §7.1.3: the line says how many were used). Prints one line per repetition and the best; `--json` writes the best
//! run's stage times and fit figures. Build with `--release`.

use crate::physics::microfacet::{self, Choice, MicrofacetTimings};
use crate::physics::{ProfileSet, synth};
use anyhow::{Context, bail};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct MicrofacetBench {
    /// Scan lines per profile direction.
    #[arg(long, default_value_t = 512)]
    pub lines: usize,
    /// Points per line.
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// Scan length, um.
    #[arg(long, default_value_t = 80.0)]
    pub length: f64,
    /// Profile directions (1: β = 0° only; 2: β = 0° and 90°).
    #[arg(long, default_value_t = 2)]
    pub directions: usize,
    /// Disk radii N_Ω.
    #[arg(long, default_value_t = 16)]
    pub n_shape: usize,
    /// Slant angles N_θ.
    #[arg(long, default_value_t = 16)]
    pub n_slant: usize,
    /// Azimuth hats N_α.
    #[arg(long, default_value_t = 2)]
    pub n_alpha: usize,
    /// hz values fitted jointly.
    #[arg(long, default_value_t = 8)]
    pub n_hz: usize,
    /// Bins per direction are 2 × this (|n| < N).
    #[arg(long, default_value_t = 256)]
    pub freq_cutoff: usize,
    /// Smoothness weight κs, or `auto` (adds the κs sweep to the time).
    #[arg(long, default_value = "5000")]
    pub kappa_s: Choice,
    /// Timed repetitions (the best is reported).
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Write the best run as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct BenchResult {
    lines_per_direction: usize,
    points: usize,
    length_um: f64,
    directions: usize,
    dictionary_elements: usize,
    n_hz: usize,
    bins: usize,
    kappa_s: f64,
    condition_number: f64,
    worst_relative_residual: f64,
    /// Best wall time of `microfacet::fit`, seconds, and its stages.
    fit_s: f64,
    timings: MicrofacetTimings,
    all_runs_s: Vec<f64>,
    threads: usize,
}

pub fn run(b: MicrofacetBench) -> anyhow::Result<ExitCode> {
    if !(1..=2).contains(&b.directions) {
        bail!("--directions must be 1 or 2, got {}", b.directions);
    }
    let dx = b.length / b.points as f64;
    // σ = 0.25 um, T = 2.5 um: g ≈ 33 at specular, the rough regime the route is for.
    let sets: Vec<ProfileSet> = (0..b.directions)
        .map(|d| {
            let z = synth::gaussian_profiles(0.25, 2.5, b.lines, b.points, b.length, 5 + d as u64);
            ProfileSet::new(
                format!("β = {}°", 90 * d),
                std::f64::consts::FRAC_PI_2 * d as f64,
                "bench",
                dx,
                &z,
            )
        })
        .collect::<Result<_, _>>()
        .context("building the synthetic profile sets")?;
    let params = microfacet::Params {
        kappa_s: b.kappa_s,
        n_shape: b.n_shape,
        n_slant: b.n_slant,
        n_alpha: b.n_alpha,
        n_hz: b.n_hz,
        freq_cutoff: b.freq_cutoff,
        ..microfacet::Params::default()
    };
    eprintln!(
        "microfacet fit: {} direction(s) × {} lines × {} points, dictionary {} × {} × {}, {} hz, {} bins, κs {:?}, {} thread(s)",
        b.directions,
        b.lines,
        b.points,
        b.n_shape,
        b.n_slant,
        b.n_alpha,
        b.n_hz,
        2 * b.freq_cutoff,
        b.kappa_s,
        rayon::current_num_threads()
    );
    let mut runs = Vec::new();
    let mut best: Option<(f64, microfacet::Fitted)> = None;
    for i in 0..b.repeat.max(1) {
        let t0 = Instant::now();
        // The hz span of the default sweep θl = −60..10° at θv = 24.6°.
        let fitted = microfacet::fit(&sets, 0.5, 0.7, 0.955, &params)?;
        let s = t0.elapsed().as_secs_f64();
        let t = &fitted.report.timings;
        eprintln!(
            "run {}: {s:.3} s (inputs {:.3}, projections {:.3}, regularisers {:.3}, solve {:.3})",
            i + 1,
            t.inputs_s,
            t.projection_s,
            t.regulariser_s,
            t.solve_s
        );
        runs.push(s);
        if best.as_ref().is_none_or(|(b, _)| s < *b) {
            best = Some((s, fitted));
        }
    }
    let (fit_s, fitted) = best.expect("at least one run");
    let r = &fitted.report;
    let result = BenchResult {
        lines_per_direction: b.lines,
        points: b.points,
        length_um: b.length,
        directions: b.directions,
        dictionary_elements: r.dictionary.elements,
        n_hz: r.fit_hz.len(),
        bins: r.bins,
        kappa_s: r.kappa_s.value,
        condition_number: r.condition_number,
        worst_relative_residual: r
            .residuals
            .iter()
            .map(|x| x.relative_residual)
            .fold(0.0, f64::max),
        fit_s,
        timings: r.timings.clone(),
        all_runs_s: runs,
        threads: rayon::current_num_threads(),
    };
    println!(
        "best fit {fit_s:.3} s for {} elements (N_α = {}), {} hz, {} bins × {} direction(s) (target < 2 s); condition number {:.3e}, worst residual {:.4}",
        result.dictionary_elements,
        r.dictionary.n_alpha,
        result.n_hz,
        result.bins,
        result.directions,
        result.condition_number,
        result.worst_relative_residual
    );
    for w in &fitted.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(path) = &b.json {
        let json = serde_json::to_string_pretty(&result).context("encoding the result")?;
        std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}
