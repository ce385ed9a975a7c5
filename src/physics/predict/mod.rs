//! In-plane reflectance prediction (thesis ch. 8, PHYSICS.md §2–4).
//!
//! [`predict`] takes [`ProfileSet`]s and a [`PredictRequest`], validates the request and
//! dispatches on its [`Method`] (the one `match` on the method); every route returns a
//! [`Prediction`]. The MACF route ([`predict_macf`]) runs five stages, one function each,
//! handing small structs from one to the next:
//!
//! 1. *Geometry* ([`angles::geometry`] → [`angles::Geometry`]): per requested θl the half
//!    vector (hz, u = 2k h_x); angles with the light at or below the horizon or `hz < HZ_MIN`
//!    are refused with a warning. Only the distinct hz values are processed further (θl and
//!    −θl share one).
//! 2. *MPSD* ([`sampling::set_spectra`] → [`sampling::Spectra`], using [`super::mpsd`]): for
//!    every (set, hz) the 1D MPSD and its raw autocorrelation sums, in parallel (rayon), one
//!    FFT plan per length; at Chebyshev nodes in q = 2k hz and interpolated when that needs
//!    fewer transforms under a proven error bound.
//! 3. *MACF* ([`slices::macf_slices`] → [`slices::MacfSlices`], using [`super::macf`]): per
//!    azimuth group ([`slices::group_by_azimuth`]: sets whose azimuths agree modulo π) and hz,
//!    the pooled unbiased MACF, its coherent plateau c and default bandlimit, giving one
//!    diffuse slice; the slices of all groups form the 2D diffuse MACF.
//! 4. *Evaluation* ([`evaluate::evaluate`] → [`assemble::PBarTable`]): per (hz, sample
//!    azimuth φ) the projection `prj_φ(Λ_W R_diffuse)`, then its 1D Fourier transform at each u
//!    of that hz (Eq. 8.21): `P̄(u ê_φ)` in um², the expected periodogram of the W × W
//!    Kirchhoff window; the coherent part `c W² sinc²(u_x W/2) sinc²(u_y W/2)`.
//! 5. *Reflectance* ([`assemble::curves`], each value by [`assemble::reflectance`]):
//!    `Φ = [(1 + l·v)/hz]² · (|F⊥|² + |F∥|²)/2 · P̄` (Eq. 4.6, G = 1), in um².
//!
//! Request types and validation live in [`request`], the result and its [`PredictionReport`]
//! (profiles used, bandlimits, plateaus and phase sampling per hz, warnings and wall time per
//! stage) in [`report`]. CPU-heavy and synchronous: call from a worker thread.

pub mod accuracy;
pub(crate) mod angles;
pub(crate) mod anisotropy;
pub(crate) mod assemble;
pub(crate) mod cusp;
pub(crate) mod error;
pub(crate) mod evaluate;
pub(crate) mod report;
pub(crate) mod request;
pub(crate) mod sampling;
pub(crate) mod slices;

pub use accuracy::{
    Accuracy, Bandlimit, DiscretisationPart, ErrorEstimate, HzSampling, LeftOut, Precision,
    Resample, Settings,
};
pub use anisotropy::InterpolationReport;
pub use report::{
    AzimuthCurve, HzReport, Prediction, PredictionReport, ProfilesUsed, SliceReport, StageTimings,
};
pub use request::{HZ_MIN, Method, PhysicsError, PredictRequest};
pub use sampling::MpsdSampling;

use super::ProfileSet;
use crate::physics::macf::TailLevel;
use crate::physics::mpsd::fft_len_at_least;
use error::{EstimateInputs, Stages};
use slices::{CutRule, Pooled};
use std::borrow::Cow;
use std::f64::consts::TAU;
use std::time::Instant;

/// Predicts Φ(θl) for every requested sample azimuth (see the module docs for the flow).
pub fn predict(sets: &[ProfileSet], req: &PredictRequest) -> Result<Prediction, PhysicsError> {
    predict_observed(sets, req, &NoProgress)
}

/// Told how far a long prediction has come (from any thread): `what` names the work,
/// `done` of `total` units are finished. Also asked, between the MACF route's stages and
/// before each jackknife replicate, whether the prediction is still wanted: once
/// [`Progress::cancelled`] says no, the route stops with [`PhysicsError::Cancelled`] instead of
/// computing to the end (a cancelled job in the service frees its compute threads).
pub trait Progress: Sync {
    fn update(&self, what: &str, done: usize, total: usize);
    fn cancelled(&self) -> bool {
        false
    }
}

/// A [`Progress`] that ignores everything.
pub struct NoProgress;

impl Progress for NoProgress {
    fn update(&self, _: &str, _: usize, _: usize) {}
}

/// [`predict`], reporting progress of the long stages to `progress`.
pub fn predict_observed(
    sets: &[ProfileSet],
    req: &PredictRequest,
    progress: &dyn Progress,
) -> Result<Prediction, PhysicsError> {
    request::validate(req)?;
    if sets.is_empty() {
        return Err(PhysicsError::NoProfiles);
    }
    match req.method {
        Method::Macf => predict_macf_observed(sets, req, progress),
        Method::Microfacet => crate::physics::microfacet::route::predict(sets, req),
        Method::Kirchhoff2d => Err(PhysicsError::BadRequest {
            field: "method",
            why: "kirchhoff2d runs on 2D height maps (physics::kirchhoff2d), not on profile sets"
                .into(),
        }),
    }
}

/// The MACF route (thesis ch. 8) for a validated request and at least one set: the five
/// stages of the module doc with the knobs of `req.accuracy`, or, under a tolerance, the
/// cheapest knobs whose estimated error stays below it ([`within_tolerance`]).
#[cfg(test)]
pub(crate) fn predict_macf(
    sets: &[ProfileSet],
    req: &PredictRequest,
) -> Result<Prediction, PhysicsError> {
    predict_macf_observed(sets, req, &NoProgress)
}

fn predict_macf_observed(
    sets: &[ProfileSet],
    req: &PredictRequest,
    progress: &dyn Progress,
) -> Result<Prediction, PhysicsError> {
    match req.accuracy.tolerance_pct {
        Some(pct) if !req.accuracy.exact => within_tolerance(sets, req, pct / 100.0, progress),
        _ => run_macf(sets, req, &req.accuracy, progress),
    }
}

/// Lines of a pilot run under a tolerance: enough for a stable error estimate.
const PILOT_LINES: usize = 256;

/// `--tolerance`: a pilot run on an evenly spaced subset of the lines with the automatic
/// knobs gives the statistical error per line count (it falls as 1/√N) and the
/// discretisation errors; the final run takes the fewest lines whose predicted statistical
/// error is below 70 % of the tolerance, a finer stride if the lag-sampling error exceeds 40 %
/// of it (that error falls as dx²), and the loosest hz interpolation bound that keeps its part
/// below 10 %. If even all lines cannot meet the tolerance, all are used and a warning says so.
fn within_tolerance(
    sets: &[ProfileSet],
    req: &PredictRequest,
    tol: f64,
    progress: &dyn Progress,
) -> Result<Prediction, PhysicsError> {
    let t0 = Instant::now();
    let total: usize = sets.iter().map(ProfileSet::len).sum();
    let base = Accuracy {
        tolerance_pct: None,
        ..req.accuracy.clone()
    };
    let cap = base.lines.unwrap_or(total).min(total);
    let pilot_lines = cap.min(PILOT_LINES.max(cap / 8));
    let pilot = run_macf(
        sets,
        req,
        &Accuracy {
            lines: Some(pilot_lines),
            ..base.clone()
        },
        progress,
    )?;
    let e = pilot.report.error.clone();
    let part = |what: &str| {
        e.discretisation
            .iter()
            .find(|p| p.what == what)
            .map_or(0.0, |p| p.error)
    };
    let settings = pilot
        .report
        .settings
        .clone()
        .expect("the MACF route reports settings");
    let mut note = Vec::new();
    let lines = match e.statistical {
        Some(stat) if stat > 0.0 => {
            let need = (pilot_lines as f64 * (stat / (0.7 * tol)).powi(2)).ceil() as usize;
            need.clamp(pilot_lines.min(cap), cap)
        }
        _ => cap,
    };
    let mut stride = settings.stride;
    let lag = part("lag_sampling");
    if lag > 0.4 * tol && stride > 1 {
        stride = ((stride as f64) * (0.4 * tol / lag).sqrt())
            .floor()
            .max(1.0) as usize;
    }
    let hz_part = part("hz_interpolation");
    let hz = match (base.hz, settings.hz_tolerance) {
        (HzSampling::Tolerance(_), Some(bound)) if hz_part > 0.0 => {
            HzSampling::Tolerance((bound * 0.1 * tol / hz_part).clamp(bound, 1e-3))
        }
        (h, _) => h,
    };
    let dx = if stride == settings.stride {
        base.dx
    } else {
        Resample::Um(settings.dx_um / settings.stride as f64 * stride as f64)
    };
    let same = lines == pilot_lines && stride == settings.stride && hz == base.hz;
    note.push(format!(
        "pilot on {pilot_lines} line(s) estimated {:.3} % statistical and {:.3} % lag-sampling error; chose {lines} line(s), stride {stride}",
        100.0 * e.statistical.unwrap_or(0.0),
        100.0 * lag
    ));
    let mut result = if same {
        pilot
    } else {
        run_macf(
            sets,
            req,
            &Accuracy {
                lines: Some(lines),
                dx,
                hz,
                ..base
            },
            progress,
        )?
    };
    if result.report.error.total > tol {
        result.report.warnings.push(format!(
            "estimated error {:.3} % exceeds the tolerance {:.3} %: more (or longer) scan lines are needed",
            100.0 * result.report.error.total,
            100.0 * tol
        ));
    }
    result.report.left_out.push(LeftOut {
        what: "tolerance".into(),
        detail: note.join("; "),
        error: Some(result.report.error.total),
        saved_s: None,
    });
    result.report.timings.total_s = t0.elapsed().as_secs_f64();
    Ok(result)
}

/// The analysed lines: an evenly spaced subset of `lines` in total (spread over the sets in
/// proportion to their lines), every `stride`-th sample of each (line j starting at sample
/// j mod stride, so the retained positions rotate over the lines). Borrowed when neither
/// applies.
fn analysed_sets(
    sets: &[ProfileSet],
    lines: Option<usize>,
    stride: usize,
) -> Result<Cow<'_, [ProfileSet]>, PhysicsError> {
    let total: usize = sets.iter().map(ProfileSet::len).sum();
    let lines = lines.filter(|&n| n < total);
    if lines.is_none() && stride == 1 {
        return Ok(Cow::Borrowed(sets));
    }
    let mut out = Vec::with_capacity(sets.len());
    for s in sets {
        let n = s.len();
        let keep = match lines {
            Some(want) => ((want * n) as f64 / total as f64)
                .round()
                .clamp(1.0, n as f64) as usize,
            None => n,
        };
        let points = s.points() / stride;
        let chosen: Vec<Vec<f64>> = (0..keep)
            .map(|i| {
                let j = if keep == n {
                    i
                } else {
                    ((2 * i + 1) * n) / (2 * keep)
                };
                let line = s.line(j);
                let o = j % stride;
                (0..points).map(|p| line[o + p * stride]).collect()
            })
            .collect();
        out.push(ProfileSet::new(
            s.label.clone(),
            s.azimuth,
            s.batch.clone(),
            s.dx() * stride as f64,
            &chosen,
        )?);
    }
    Ok(Cow::Owned(out))
}

/// Fewest points a line keeps under an explicit `dx`.
const MIN_POINTS_EXPLICIT: usize = 16;

/// One MACF run with the knobs `acc` (no tolerance search).
fn run_macf(
    sets: &[ProfileSet],
    req: &PredictRequest,
    acc: &Accuracy,
    progress: &dyn Progress,
) -> Result<Prediction, PhysicsError> {
    let t_start = Instant::now();
    let k = TAU / req.wavelength;
    let window = sets.iter().map(ProfileSet::scan_length).fold(0.0, f64::max);
    let mut warnings = Vec::new();

    // 1. Geometry; refuse meaningless angles.
    let geometry = angles::geometry(req, &mut warnings)?;
    slices::few_lines_warnings(sets, &mut warnings);

    // The knobs against the data: stride, lines, precision, hz sampling.
    let hz_max = geometry.hz_values[geometry.hz_values.len() - 1];
    let q_max = 2.0 * k * hz_max;
    let u_max = geometry
        .angles
        .iter()
        .map(|g| g.frequency(k).abs())
        .fold(0.0, f64::max);
    let min_points = sets.iter().map(ProfileSet::points).min().unwrap_or(0);
    let native_dx = sets
        .iter()
        .map(ProfileSet::dx)
        .fold(f64::INFINITY, f64::min);
    let stride = if acc.exact {
        1
    } else {
        match acc.dx {
            Resample::Auto => accuracy::auto_stride(sets, q_max, u_max),
            Resample::Native => 1,
            Resample::Um(v) => {
                let f = accuracy::stride_for(native_dx, v);
                if f == 1 && v < native_dx * (1.0 - 1e-9) {
                    warnings.push(format!(
                        "dx {v} um is finer than the measured spacing {native_dx:.4} um: the measured spacing is used"
                    ));
                }
                if min_points / f < MIN_POINTS_EXPLICIT {
                    return Err(PhysicsError::BadRequest {
                        field: "accuracy.dx",
                        why: format!(
                            "{v} um leaves {} point(s) per line of {min_points}; at least {MIN_POINTS_EXPLICIT} are needed",
                            min_points / f
                        ),
                    });
                }
                f
            }
        }
    };
    // Angles at or beyond the sampling limit of the analysed spacing would alias.
    let geometry = angles::refuse_aliased(geometry, k, native_dx * stride as f64, &mut warnings)?;
    let lines = if acc.exact { None } else { acc.lines };
    let analysed = analysed_sets(sets, lines, stride)?;
    let sets_a: &[ProfileSet] = &analysed;
    let groups = slices::group_by_azimuth(sets_a)?;
    // Blocks of lines for the jackknife of the error estimate and of the plateau decision's
    // tail levels (`macf::TailLevel::pooled`): with the error estimate off, the default count
    // still, so that switching it off does not change which plateaus are kept (the blocks
    // cost one inverse transform each per (set, hz) beside the line transforms).
    let blocks = sampling::block_layout(
        sets_a,
        if acc.error_blocks >= 2 {
            acc.error_blocks
        } else {
            accuracy::DEFAULT_ERROR_BLOCKS
        },
    );
    let fft_len = sets_a
        .iter()
        .map(|s| fft_len_at_least((acc.padding * s.points() as f64).ceil() as usize))
        .max()
        .unwrap_or(2);
    let f32 = match (acc.exact, acc.precision) {
        (true, _) | (false, Precision::F64) => false,
        (false, Precision::F32) => true,
        (false, Precision::Auto) => {
            let c_est = coherent_estimate(sets_a, 2.0 * k * geometry.hz_values[0]);
            accuracy::f32_macf_error(fft_len) < accuracy::F32_MAX_RELATIVE * (1.0 - c_est)
        }
    };
    let hz_tolerance = match acc.hz {
        HzSampling::Tolerance(t) => Some(t),
        HzSampling::PerHz => None,
    };
    let opts = sampling::SamplingOptions {
        hz_tolerance,
        padding: acc.padding,
        f32,
    };
    let t_geometry = t_start.elapsed().as_secs_f64();

    // 2. MPSD sums per (set, hz, block), both cores: directly, or at Chebyshev nodes in hz
    //    and interpolated when that needs fewer transforms under the bound.
    let t0 = Instant::now();
    let spectra = sampling::set_spectra(sets_a, k, &geometry.hz_values, &blocks, &opts, progress);
    let t_mpsd = t0.elapsed().as_secs_f64();
    if progress.cancelled() {
        return Err(PhysicsError::Cancelled);
    }

    // 3. MACF slices per (hz, group).
    let t0 = Instant::now();
    let pooled = Pooled::new(&groups, geometry.hz_values.len(), &spectra);
    let r = pooled.macfs(sets_a, &groups, &spectra, None);
    let macf = slices::macf_slices(
        sets_a,
        &groups,
        &geometry,
        &r,
        &spectra,
        CutRule::Auto(acc.bandlimit),
        1,
        req.interpolation,
    )?;
    slices::phase_warnings(&macf.hz_reports, &mut warnings);
    slices::drift_warnings(&macf.hz_reports, &mut warnings);
    cusp::warning(&macf, &mut warnings);
    anisotropy::direction_warnings(&groups, &req.azimuths, &macf, &mut warnings);
    let interpolation = anisotropy::interpolation_report(req.interpolation, &groups, &macf.macfs);
    let t_macf = t0.elapsed().as_secs_f64();

    // 4. Evaluate per (hz, φ): projection, then its Fourier transform at each u of that hz;
    // 5. Eq. 4.6 per (θl, φ).
    let t0 = Instant::now();
    let p_bar = evaluate::evaluate(&geometry, &macf, &req.azimuths, k, window, &mut warnings);
    let mut curves = assemble::curves(&geometry.angles, &req.azimuths, req.index, &p_bar);
    let t_evaluate = t0.elapsed().as_secs_f64();
    if progress.cancelled() {
        return Err(PhysicsError::Cancelled);
    }

    // The error estimate from the same sums: jackknife, Richardson, bandlimit, bounds.
    let t0 = Instant::now();
    let stages = Stages {
        sets: sets_a,
        groups: &groups,
        geometry: &geometry,
        spectra: &spectra,
        azimuths: &req.azimuths,
        k,
        window,
        index: req.index,
        interpolation: req.interpolation,
    };
    let f32_bound = if f32 {
        accuracy::f32_macf_error(fft_len)
    } else {
        0.0
    };
    let (std, error) = error::estimate(
        &stages,
        &EstimateInputs {
            pooled: &pooled,
            r: &r,
            main: &macf,
            p_bar: &p_bar,
            curves: &curves,
            hz_bound: spectra.sampling.macf_error_bound,
            f32_bound,
            jackknife: acc.error_blocks >= 2,
        },
        progress,
    );
    if progress.cancelled() {
        return Err(PhysicsError::Cancelled);
    }
    if let Some(std) = std {
        for (c, s) in curves.iter_mut().zip(std) {
            c.intensity_std = Some(s);
        }
    }
    let t_error = t0.elapsed().as_secs_f64();

    let analysed_lines: usize = sets_a.iter().map(ProfileSet::len).sum();
    let all_lines: usize = sets.iter().map(ProfileSet::len).sum();
    let settings = Settings {
        lines: analysed_lines,
        stride,
        dx_um: native_dx * stride as f64,
        hz_tolerance,
        padding: acc.padding,
        bandlimit: acc.bandlimit,
        precision: if f32 { "f32" } else { "f64" },
        error_blocks: if acc.error_blocks >= 2 {
            spectra.blocks.iter().map(Vec::len).sum()
        } else {
            0
        },
    };
    let left_out = left_out(&LeftOutInputs {
        settings: &settings,
        all_lines,
        native_fft_len: sets
            .iter()
            .map(|s| fft_len_at_least((acc.padding * s.points() as f64).ceil() as usize))
            .max()
            .unwrap_or(2),
        fft_len,
        n_hz: geometry.hz_values.len(),
        n_azimuths: req.azimuths.len(),
        sampling: &spectra.sampling,
        error: &error,
        t_mpsd,
        macf: &macf,
    });

    let report = PredictionReport {
        method: req.method,
        theta_v_deg: req.theta_v.to_degrees(),
        wavelength_um: req.wavelength,
        index: [req.index.re, req.index.im],
        window_um: window,
        isotropic: groups.len() == 1,
        interpolation,
        profiles: sets.iter().map(ProfilesUsed::from).collect(),
        hz: macf.hz_reports,
        mpsd_sampling: spectra.sampling.clone(),
        settings: Some(settings),
        error,
        left_out,
        microfacet: None,
        warnings,
        timings: StageTimings {
            geometry_s: t_geometry,
            mpsd_s: t_mpsd,
            macf_s: t_macf,
            evaluate_s: t_evaluate,
            error_s: t_error,
            total_s: t_start.elapsed().as_secs_f64(),
        },
    };
    Ok(Prediction {
        theta_l: geometry.angles.iter().map(|g| g.theta_l).collect(),
        curves,
        report,
    })
}

/// Mean over (a few) lines of `|mean_n exp(−iq (z_n − z̄))|²`: an upper estimate of the
/// coherent fraction c = |E[m]|² at `q` (the per-line mean adds ~1/L), before any transform.
fn coherent_estimate(sets: &[ProfileSet], q: f64) -> f64 {
    let lines: Vec<&[f64]> = sets.iter().flat_map(ProfileSet::lines).collect();
    let every = (lines.len() / 32).max(1);
    let (mut sum, mut n) = (0.0, 0usize);
    for line in lines.iter().step_by(every) {
        let mean = line.iter().sum::<f64>() / line.len() as f64;
        let (mut re, mut im) = (0.0, 0.0);
        for z in line.iter() {
            let (s, c) = (q * (z - mean)).sin_cos();
            re += c;
            im -= s;
        }
        let l = line.len() as f64;
        sum += (re * re + im * im) / (l * l);
        n += 1;
    }
    (sum / n.max(1) as f64).min(1.0)
}

/// What [`left_out`] needs.
struct LeftOutInputs<'a> {
    settings: &'a Settings,
    all_lines: usize,
    native_fft_len: usize,
    fft_len: usize,
    n_hz: usize,
    n_azimuths: usize,
    sampling: &'a MpsdSampling,
    error: &'a ErrorEstimate,
    t_mpsd: f64,
    macf: &'a slices::MacfSlices,
}

/// Each shortcut taken and term left out, with its estimated error and the time it saved
/// (line transforms cost ∝ lines × M log M; the saving is scaled from this run's stage 2).
fn left_out(inp: &LeftOutInputs<'_>) -> Vec<LeftOut> {
    let s = inp.settings;
    let part = |what: &str| {
        inp.error
            .discretisation
            .iter()
            .find(|p| p.what == what)
            .map(|p| p.error)
    };
    let cost = |m: usize| m as f64 * (m as f64).log2();
    let mut out = Vec::new();
    if s.stride > 1 {
        let f = s.stride as f64;
        out.push(LeftOut {
            what: "resampling".into(),
            detail: format!(
                "every {}th sample kept (dx {:.4} → {:.4} um): the phase and the MACF stay resolved at the highest hz",
                s.stride,
                s.dx_um / f,
                s.dx_um
            ),
            error: part("lag_sampling").map(|e| e * (1.0 - 1.0 / (f * f))),
            saved_s: Some(inp.t_mpsd * (cost(inp.native_fft_len) / cost(inp.fft_len) - 1.0)),
        });
    }
    if s.lines < inp.all_lines {
        let ratio = inp.all_lines as f64 / s.lines as f64;
        out.push(LeftOut {
            what: "lines".into(),
            detail: format!(
                "{} of {} lines used (an evenly spaced subset)",
                s.lines, inp.all_lines
            ),
            error: inp
                .error
                .statistical
                .map(|e| e * (1.0 - 1.0 / ratio.sqrt())),
            saved_s: Some(inp.t_mpsd * (ratio - 1.0)),
        });
    }
    if inp.sampling.scheme == "chebyshev" {
        out.push(LeftOut {
            what: "hz_interpolation".into(),
            detail: format!(
                "lines transformed at {} Chebyshev nodes in q instead of at each of the {} distinct hz (MACF error bound {:.1e})",
                inp.sampling.transforms_per_set, inp.n_hz, inp.sampling.macf_error_bound
            ),
            error: part("hz_interpolation"),
            saved_s: Some(
                inp.t_mpsd * (inp.n_hz as f64 / inp.sampling.transforms_per_set as f64 - 1.0),
            ),
        });
    }
    if s.precision == "f32" {
        out.push(LeftOut {
            what: "precision".into(),
            detail: "line transforms in f32 (power and correlation sums in f64): its rounding is far below the diffuse MACF".into(),
            error: part("precision"),
            saved_s: None,
        });
    }
    // Rejected plateaus (c = 0 at an hz): their largest pooled tail mean and its standard
    // error, and where the run of kept plateaus from the lowest hz stopped.
    let rejected: Vec<(f64, TailLevel)> = (inp.macf.hz_reports.iter())
        .zip(&inp.macf.levels)
        .filter(|(h, _)| h.coherent_fraction == 0.0)
        .filter_map(|(h, l)| l.map(|l| (h.hz, l)))
        .collect();
    let rejected_hz = inp.macf.coherent.iter().filter(|&&c| c == 0.0).count();
    if rejected_hz > 0 {
        let largest = rejected
            .iter()
            .map(|&(_, l)| l)
            .max_by(|a, b| a.mean.total_cmp(&b.mean))
            .unwrap_or(TailLevel {
                mean: 0.0,
                se: 0.0,
                blocks: 0,
                se_tau: 0.0,
            });
        let se_from = if largest.blocks > 0 {
            format!("jackknife over {} blocks of lines", largest.blocks)
        } else {
            "from the tail's own correlation: too few blocks of lines for a jackknife".into()
        };
        let stop = rejected
            .iter()
            .map(|&(hz, _)| hz)
            .min_by(f64::total_cmp)
            .map_or(String::new(), |hz| {
                format!(", the run stopped at hz {hz:.4}")
            });
        out.push(LeftOut {
            what: "coherent_term".into(),
            detail: format!(
                "at {rejected_hz} of {} hz no coherent plateau was kept: kept are only levels 3 standard errors above 0 in a run from the lowest hz (largest rejected tail mean {:.1e}, standard error {:.1e}, {se_from}{stop}); the specular term there is left out",
                inp.n_hz, largest.mean, largest.se
            ),
            error: part("coherent_term"),
            saved_s: None,
        });
    }
    out.push(LeftOut {
        what: "hz_not_requested".into(),
        detail: format!(
            "only the {} distinct hz of the requested angles and the in-plane slices of {} azimuth(s) are evaluated, no full 2D map",
            inp.n_hz, inp.n_azimuths
        ),
        error: Some(0.0),
        saved_s: None,
    });
    out.push(LeftOut {
        what: "modulated_lines".into(),
        detail: "lines are modulated and transformed one at a time per thread; no modulated line is held".into(),
        error: Some(0.0),
        saved_s: None,
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::fresnel;
    use crate::physics::geometry::InPlane;
    use crate::physics::{synth, truth};
    use num_complex::Complex64;

    /// A MACF request at θv = 24.6°, λ = 0.5 um, aluminium-like index, azimuth 0.
    pub(super) fn request(theta_l_deg: &[f64]) -> PredictRequest {
        PredictRequest {
            method: Method::Macf,
            theta_v: 24.6_f64.to_radians(),
            theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
            wavelength: 0.5,
            index: Complex64::new(0.8126, 6.0481),
            azimuths: vec![0.0],
            interpolation: crate::physics::macf::Interpolation::Auto,
            accuracy: Accuracy::default(),
            microfacet: Default::default(),
        }
    }

    #[test]
    fn a_flat_mirror_is_all_coherent() {
        let lines = vec![vec![0.25; 256]; 4];
        let set = ProfileSet::new("flat", 0.0, "b", 0.05, &lines).unwrap();
        let req = request(&[-24.6, -24.0, -10.0]);
        let p = predict(&[set], &req).unwrap();
        let c = &p.curves[0];
        assert!(
            p.report
                .hz
                .iter()
                .all(|h| (h.coherent_fraction - 1.0).abs() < 1e-12)
        );
        // At specular: [(1 + l·v)/hz]² F W² with c = 1.
        let g = InPlane::new(req.theta_v, req.theta_l[0]);
        let want = g.geometric_factor()
            * fresnel::unpolarised(g.cos_incidence(), req.index)
            * (256.0 * 0.05_f64).powi(2);
        assert!(
            (c.coherent[0] / want - 1.0).abs() < 1e-9,
            "{} vs {want}",
            c.coherent[0]
        );
        assert!(c.diffuse.iter().all(|d| d.abs() < 1e-9 * want));
        assert!(c.intensity.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn refuses_grazing_angles_and_bad_requests() {
        let lines = synth::gaussian_profiles(0.05, 1.0, 4, 256, 10.0, 1);
        let set = ProfileSet::new("s", 0.0, "b", 10.0 / 256.0, &lines).unwrap();
        let p = predict(std::slice::from_ref(&set), &request(&[-90.0, -30.0, 95.0])).unwrap();
        assert_eq!(p.theta_l.len(), 1);
        assert!(
            p.report
                .warnings
                .iter()
                .any(|w| w.contains("refused 2 angle"))
        );
        assert!(matches!(
            predict(std::slice::from_ref(&set), &request(&[90.0])),
            Err(PhysicsError::NoUsableAngles(_))
        ));
        let mut req = request(&[0.0]);
        req.wavelength = -1.0;
        assert!(matches!(
            predict(std::slice::from_ref(&set), &req),
            Err(PhysicsError::BadRequest {
                field: "wavelength",
                ..
            })
        ));
        let mut req = request(&[0.0]);
        req.theta_l.push(f64::NAN);
        assert!(matches!(
            predict(std::slice::from_ref(&set), &req),
            Err(PhysicsError::BadRequest {
                field: "theta_l",
                ..
            })
        ));
        assert!(matches!(
            predict(&[], &request(&[0.0])),
            Err(PhysicsError::NoProfiles)
        ));
        let other = ProfileSet::new("t", 0.0, "b", 0.5, &lines).unwrap();
        let err = predict(&[set, other], &request(&[0.0])).unwrap_err();
        assert!(
            err.to_string().contains("share the sample spacing"),
            "{err}"
        );
    }

    #[test]
    fn angles_beyond_the_sampling_limit_are_refused() {
        // dx = 0.6 um: π/dx = 5.24 rad/um; θl = −60° (|u| = 5.65) and 10° (7.41) alias.
        let lines = synth::gaussian_profiles(0.05, 3.0, 16, 512, 307.2, 5);
        let set = ProfileSet::new("coarse", 0.0, "b", 0.6, &lines).unwrap();
        let mut req = request(&[-60.0, -30.0, -24.6, 10.0]);
        req.accuracy = Accuracy::exact();
        let p = predict(std::slice::from_ref(&set), &req).unwrap();
        let kept: Vec<f64> = p.theta_l.iter().map(|t| t.to_degrees()).collect();
        assert_eq!(kept.len(), 2, "{kept:?}");
        assert!((kept[0] + 30.0).abs() < 1e-9 && (kept[1] + 24.6).abs() < 1e-9);
        let w = p
            .report
            .warnings
            .iter()
            .find(|w| w.contains("sampling limit"))
            .expect("a warning names the aliased angles");
        assert!(w.contains("θl = -60°, 10°"), "{w}");
        let mut all = request(&[-60.0, 10.0]);
        all.accuracy = Accuracy::exact();
        assert!(matches!(
            predict(std::slice::from_ref(&set), &all),
            Err(PhysicsError::NoUsableAngles(m)) if m.contains("sampling limit")
        ));
    }

    #[test]
    fn a_dx_leaving_too_few_points_is_refused() {
        let lines = synth::gaussian_profiles(0.05, 1.0, 8, 256, 10.0, 4);
        let set = ProfileSet::new("s", 0.0, "b", 10.0 / 256.0, &lines).unwrap();
        let mut req = request(&[-30.0, -24.6]);
        // 1 um of a 10 um line at 0.039 um spacing: stride 25, 10 points left.
        req.accuracy.dx = Resample::Um(1.0);
        match predict(std::slice::from_ref(&set), &req) {
            Err(PhysicsError::BadRequest {
                field: "accuracy.dx",
                why,
            }) => assert!(why.contains("10 point(s)"), "{why}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn absurd_indices_are_refused_and_large_ones_stay_finite() {
        let lines = synth::gaussian_profiles(0.1, 1.0, 8, 256, 10.0, 3);
        let set = ProfileSet::new("s", 0.0, "b", 10.0 / 256.0, &lines).unwrap();
        let mut req = request(&[-40.0, -24.6, 0.0]);
        req.index = Complex64::new(1e200, 1e200);
        match predict(std::slice::from_ref(&set), &req) {
            Err(PhysicsError::BadRequest {
                field: "index",
                why,
            }) => {
                assert!(why.contains("beyond"), "{why}")
            }
            other => panic!("{other:?}"),
        }
        // A far-infrared metal (|m| ~ 140): finite, below the perfect conductor.
        req.index = Complex64::new(100.0, 100.0);
        let p = predict(std::slice::from_ref(&set), &req).unwrap();
        assert!(
            p.curves[0]
                .intensity
                .iter()
                .all(|v| v.is_finite() && *v >= 0.0)
        );
    }

    #[test]
    fn small_rough_case_agrees_with_the_series() {
        // A cheap version of the integration test: 256 lines, 2048 points over 40 um.
        let (sigma, t) = (0.25, 1.5);
        let (points, length) = (2048, 40.0);
        let lines = synth::gaussian_profiles(sigma, t, 256, points, length, 11);
        let set = ProfileSet::new("g", 0.0, "b", length / points as f64, &lines).unwrap();
        let deg: Vec<f64> = (0..=70).map(|i| -60.0 + i as f64).collect();
        let req = request(&deg);
        let p = predict(&[set], &req).unwrap();
        let truth: Vec<f64> = p
            .theta_l
            .iter()
            .map(|&tl| truth::beckmann_flux(sigma, t, req.theta_v, tl, 0.5, req.index, length))
            .collect();
        let peak = truth.iter().cloned().fold(0.0, f64::max);
        let got = &p.curves[0].intensity;
        let rms = (got
            .iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            / truth.len() as f64)
            .sqrt();
        eprintln!("small rough case: NRMSE {:.4}", rms / peak);
        assert!(rms / peak < 0.05, "NRMSE {}", rms / peak);
    }

    /// `|mean over every sample of e^{−iqz}|²`: the lines' own coherent fraction at `q`, an
    /// estimate of |E m|² independent of the MACF (no per-line offsets in synthetic lines; its
    /// bias, about (1 − c) × correlation length / total length, is far below the test's
    /// tolerances).
    fn grand_coherent_fraction(lines: &[Vec<f64>], q: f64) -> f64 {
        let (mut re, mut im, mut n) = (0.0, 0.0, 0usize);
        for z in lines.iter().flatten() {
            let (s, c) = (q * z).sin_cos();
            re += c;
            im -= s;
            n += 1;
        }
        (re * re + im * im) / (n * n) as f64
    }

    #[test]
    fn a_weak_coherent_plateau_is_kept_at_its_level() {
        // Issue #12: Gaussian lines as the validation bench scans them (40 um, σ = 0.1 um,
        // T = 1.5 um), g ≈ 5.2 at specular, c = e^{−g} ≈ 0.005. The tail of ~200 lags is a
        // far surer estimate than any one lag: the plateau test used to compare the tail mean
        // with the scatter of single lags (~0.003 here) and rejected it.
        let (sigma, t, points, length) = (0.1, 1.5, 512, 40.0);
        let lines = synth::gaussian_profiles(sigma, t, 2048, points, length, 12);
        let set = ProfileSet::new("g", 0.0, "b", length / points as f64, &lines).unwrap();
        let req = request(&[-24.6]);
        let p = predict(&[set], &req).unwrap();
        let h = &p.report.hz[0];
        let g = truth::roughness_g(sigma, h.hz, 0.5);
        let q = 4.0 * std::f64::consts::PI / 0.5 * h.hz;
        let own = grand_coherent_fraction(&lines, q);
        let sl = &h.slices[0];
        eprintln!(
            "c {:.5} e^-g {:.5} own {own:.5} tail std {:.5}",
            h.coherent_fraction,
            (-g).exp(),
            sl.tail_std
        );
        assert!(h.coherent_fraction > 0.0, "plateau rejected: {sl:?}");
        assert!(
            sl.tail_std * 3.0 > h.coherent_fraction,
            "this case must be one the single-lag test rejected: {sl:?}"
        );
        // Within 25 % of the lines' own level (~2.5 standard errors of the tail mean at 2048
        // lines) and within 40 % of e^{−g} (the sample's σ moves c by −2g δσ/σ too).
        assert!(
            (h.coherent_fraction / own - 1.0).abs() < 0.25,
            "c {} vs the lines' own {own}",
            h.coherent_fraction
        );
        assert!(
            (h.coherent_fraction / (-g).exp() - 1.0).abs() < 0.4,
            "c {} vs e^-g {}",
            h.coherent_fraction,
            (-g).exp()
        );
        assert!(p.report.left_out.iter().all(|l| l.what != "coherent_term"));
    }

    #[test]
    fn a_rejected_plateau_is_counted_at_its_size() {
        // Issue #9: gauss-g5 lines (σ = 0.098 um, T = 1.5 um, 40 um) in batches of 128 down to
        // 32 lines: c = e^{−g} ≈ 0.006 falls below 3 standard errors of the tail mean in some
        // (the 128 lines of `gonio bench accuracy --quick`: tail mean 0.0023) and is left out. Wherever it is, the error part `coherent_term` must
        // be of the size of the specular term left out, which the Beckmann series gives (flux
        // with the window's coherent term minus without); it used to count only tails 4
        // standard errors above 0, i.e. none of the rejected ones, and said 0.04 % against 7.9 %.
        let (sigma, t, points, length) = (0.098, 1.5, 2048, 40.0);
        let all = synth::gaussian_profiles(sigma, t, 128, points, length, 9001);
        let deg = [
            -40.0, -30.0, -26.0, -25.0, -24.6, -24.0, -23.0, -20.0, -10.0,
        ];
        let req = request(&deg);
        let mut rejected = 0;
        for n in [128, 64, 32] {
            let set = ProfileSet::new("g", 0.0, "b", length / points as f64, &all[..n]).unwrap();
            let p = predict(&[set], &req).unwrap();
            let spec = p
                .report
                .hz
                .iter()
                .find(|h| h.theta_l_deg.contains(&-24.6))
                .unwrap();
            let part = p
                .report
                .error
                .discretisation
                .iter()
                .find(|d| d.what == "coherent_term");
            eprintln!(
                "{n} lines: c {:.2e} tail mean {:.2e} part {:?}",
                spec.coherent_fraction,
                spec.slices[0].tail_mean,
                part.map(|d| d.error)
            );
            if spec.coherent_fraction > 0.0 {
                continue;
            }
            rejected += 1;
            let flux = |tl: f64, w: f64| {
                truth::beckmann_flux(sigma, t, req.theta_v, tl, 0.5, req.index, w)
            };
            let peak = p
                .theta_l
                .iter()
                .map(|&tl| flux(tl, length))
                .fold(0.0, f64::max);
            let left = p
                .theta_l
                .iter()
                .map(|&tl| (flux(tl, length) - flux(tl, 0.0)).powi(2))
                .sum::<f64>()
                / p.theta_l.len() as f64;
            let want = left.sqrt() / peak;
            let part = part.expect("no coherent_term part").error;
            eprintln!("  coherent_term part {part:.4} vs the series' {want:.4}");
            assert!(
                part > want / 3.0 && part < want * 3.0,
                "{n} lines: coherent_term part {part} vs the series' left-out spike {want}"
            );
            let note = p
                .report
                .left_out
                .iter()
                .find(|l| l.what == "coherent_term")
                .unwrap();
            assert!(note.detail.contains("standard error"), "{}", note.detail);
        }
        assert!(rejected > 0, "no batch left the plateau out");
    }

    /// A [`Progress`] that counts the jackknife's replicates and says stop at the `stop_at`-th.
    struct StopAt {
        stop_at: usize,
        replicates: std::sync::atomic::AtomicUsize,
    }

    impl Progress for StopAt {
        fn update(&self, what: &str, _: usize, _: usize) {
            if what == "error estimate" {
                self.replicates
                    .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            }
        }
        fn cancelled(&self) -> bool {
            self.replicates.load(std::sync::atomic::Ordering::SeqCst) >= self.stop_at
        }
    }

    #[test]
    fn a_cancel_stops_the_route_before_the_next_replicate() {
        let lines = synth::gaussian_profiles(0.25, 1.5, 64, 1024, 20.0, 5);
        let set = ProfileSet::new("g", 0.0, "b", 20.0 / 1024.0, &lines).unwrap();
        let req = request(&[-40.0, -30.0, -24.6, -20.0]);
        // Not cancelled: every block's replicate runs (16 by default) and the route succeeds.
        let all = StopAt {
            stop_at: usize::MAX,
            replicates: Default::default(),
        };
        predict_observed(std::slice::from_ref(&set), &req, &all).unwrap();
        let n = all.replicates.into_inner();
        assert_eq!(n, accuracy::DEFAULT_ERROR_BLOCKS, "replicates run");
        // Cancelled at the third replicate: no fourth starts and the route says so.
        let three = StopAt {
            stop_at: 3,
            replicates: Default::default(),
        };
        let err = predict_observed(&[set], &req, &three).unwrap_err();
        assert!(matches!(err, PhysicsError::Cancelled), "{err}");
        assert_eq!(three.replicates.into_inner(), 3);
    }
}
