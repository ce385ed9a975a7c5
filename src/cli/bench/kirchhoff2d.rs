//! `gonio bench kirchhoff2d`: time per hz and peak memory of the 2D Kirchhoff route on a
//! synthetic `n × n` Gaussian map (the BENCHMARKS.md figure for 2048²), next to the time of
//! the bare 2D FFTs of the same size, to show how FFT-bound the route is. Build with
//! `--release`.

use crate::physics::kirchhoff2d::{self, Kirchhoff2dOptions};
use crate::physics::synth::{Acf, RandomSurface, random_surface};
use crate::physics::{Method, PredictRequest};
use anyhow::Context;
use clap::Args;
use num_complex::Complex64;
use rayon::prelude::*;
use rustfft::FftPlanner;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct Kirchhoff2dBench {
    /// Map side, points.
    #[arg(long, default_value_t = 2048)]
    pub points: usize,
    /// Map side, um.
    #[arg(long, default_value_t = 160.0)]
    pub length: f64,
    /// Window side, um (default: the whole map, one window).
    #[arg(long)]
    pub window: Option<f64>,
    /// Light angles FROM:TO:STEP, degrees (one hz each unless ±θl pairs are asked).
    #[arg(long, default_value = "-60:10:5", allow_hyphen_values = true)]
    pub theta_l: String,
    /// Timed repetitions (the best is reported).
    #[arg(long, default_value_t = 2)]
    pub repeat: usize,
}

/// Peak resident set size of this process, MiB (Linux `VmHWM`; `None` elsewhere).
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

pub fn run(b: Kirchhoff2dBench) -> anyhow::Result<ExitCode> {
    let n = b.points;
    let d = b.length / n as f64;
    let spec = RandomSurface::isotropic(Acf::Gaussian, 0.1, 1.5);
    let t0 = Instant::now();
    let map = random_surface("bench", &spec, n, n, d, d, 1).context("synthesising the map")?;
    eprintln!(
        "map {n} × {n} over {} um (σ = 0.1 um, T = 1.5 um) in {:.2} s",
        b.length,
        t0.elapsed().as_secs_f64()
    );
    let deg = crate::cli::predict::parse_sweep(&b.theta_l)?;
    let req = PredictRequest {
        method: Method::default(),
        theta_v: 24.6_f64.to_radians(),
        theta_l: deg.iter().map(|x| x.to_radians()).collect(),
        wavelength: 0.5,
        index: Complex64::new(0.8126, 6.0481),
        azimuths: vec![0.0],
        interpolation: Default::default(),
        accuracy: Default::default(),
        microfacet: Default::default(),
    };
    let opt = Kirchhoff2dOptions {
        window_um: Some(b.window.unwrap_or(b.length)),
        ..Default::default()
    };
    let mut best: Option<kirchhoff2d::Kirchhoff2dReport> = None;
    for _ in 0..b.repeat.max(1) {
        let p = kirchhoff2d::kirchhoff2d(std::slice::from_ref(&map), &req, &opt)?;
        if best
            .as_ref()
            .is_none_or(|r| p.report.timings.per_hz_s < r.timings.per_hz_s)
        {
            best = Some(p.report);
        }
    }
    let r = best.expect("at least one run");
    // The bare FFTs: one 2D transform of a window per hz, same plans, same thread pattern.
    let [nwx, nwy] = r.window_points;
    let mut planner = FftPlanner::<f64>::new();
    let (fx, fy) = (planner.plan_fft_forward(nwx), planner.plan_fft_forward(nwy));
    let mut buf = vec![Complex64::new(1.0, 0.5); nwx * nwy];
    let mut tbuf = buf.clone();
    let t0 = Instant::now();
    let reps = 3;
    for _ in 0..reps {
        for w in [(&fx, &mut buf, nwx), (&fy, &mut tbuf, nwy)] {
            let (fft, b, len) = w;
            let rows = b.len() / len;
            let per = rows.div_ceil(rayon::current_num_threads().max(1)).max(1);
            b.par_chunks_mut(per * len).for_each(|c| {
                let mut s = vec![Complex64::new(0.0, 0.0); fft.get_inplace_scratch_len()];
                fft.process_with_scratch(c, &mut s);
            });
        }
    }
    let fft_s = t0.elapsed().as_secs_f64() / reps as f64 * r.windows as f64;
    println!(
        "kirchhoff2d {n}² map, {} window(s) of {nwx} × {nwy}, {} hz: {:.3} s per hz (bare 2D FFTs {:.3} s per hz, {:.0} %), total {:.2} s, peak RSS {}, {} threads",
        r.windows,
        r.hz.len(),
        r.timings.per_hz_s,
        fft_s,
        100.0 * fft_s / r.timings.per_hz_s,
        r.timings.total_s,
        peak_rss_mib().map_or("unknown".into(), |m| format!("{m:.0} MiB")),
        rayon::current_num_threads()
    );
    Ok(ExitCode::SUCCESS)
}
