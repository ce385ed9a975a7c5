//! In-plane reflectance prediction by the MACF route (thesis ch. 8, PHYSICS.md §2–4).
//!
//! [`predict`] takes [`ProfileSet`]s and a [`PredictRequest`] and returns a [`Prediction`]:
//!
//! 1. *Geometry*: per requested θl the half vector (hz, u = 2k h_x); angles with the light at or
//!    below the horizon or `hz < HZ_MIN` are refused with a warning. Only the distinct hz
//!    values are processed further (θl and −θl share one).
//! 2. *MPSD* ([`super::mpsd`]): for every (set, hz) the 1D MPSD and its raw autocorrelation
//!    sums, in parallel (rayon), one FFT plan per length.
//! 3. *MACF* ([`super::macf`]): per azimuth group (sets whose azimuths agree modulo π) and hz,
//!    the pooled unbiased MACF, its coherent plateau c and default bandlimit, giving one
//!    diffuse slice; the slices of all groups form the 2D diffuse MACF.
//! 4. *Evaluation*: per (hz, sample azimuth φ) the projection `prj_φ(Λ_W R_diffuse)` on a grid
//!    of spacing dx (trapezoid along the projection direction, 4× finer near the origin where
//!    an exponential MACF has its cusp), then its 1D Fourier transform at each u of that hz
//!    (Eq. 8.21): `P̄(u ê_φ)` in um², the expected periodogram of the W × W Kirchhoff window,
//!    `Λ_W(x, y) = (1 − |x|/W)(1 − |y|/W)`. The coherent part is
//!    `c W² sinc²(u_x W/2) sinc²(u_y W/2)`.
//! 5. `Φ = [(1 + l·v)/hz]² · (|F⊥|² + |F∥|²)/2 · P̄` (Eq. 4.6, G = 1), in um².
//!
//! The [`PredictionReport`] records profiles used, bandlimits, plateaus and phase sampling per
//! hz, warnings and wall time per stage. CPU-heavy and synchronous: call from a worker thread.

use super::geometry::{InPlane, on_sample};
use super::macf::{DiffuseSlice, Macf2d, Plateau, bandlimit, pooled_macf};
use super::material::MaterialError;
use super::mpsd::{PhaseSampling, Plans, Workspace, fft_len_for, mpsd_1d_with};
use super::truth::sinc;
use super::{ProfileError, ProfileSet, fresnel};
use num_complex::Complex64;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::time::Instant;
use thiserror::Error;

/// Smallest half-vector height predicted: below it `1/hz²` and the Kirchhoff approximation
/// itself (grazing light and view) make the number meaningless.
pub const HZ_MIN: f64 = 0.05;

/// Azimuths closer than this (rad, modulo π) are one group: the same profile direction.
const AZIMUTH_TOLERANCE: f64 = 1e-6;

/// Prediction method.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Modulated autocorrelation with circumferential interpolation (thesis ch. 8).
    #[default]
    Macf,
}

/// What to predict. Angles in rad, wavelength in um.
#[derive(Clone, Debug, PartialEq)]
pub struct PredictRequest {
    pub method: Method,
    /// Camera polar angle θv, rad.
    pub theta_v: f64,
    /// Light polar angles θl, rad (negative: on the other side of the normal from the camera).
    pub theta_l: Vec<f64>,
    /// Wavelength λ, um.
    pub wavelength: f64,
    /// Complex relative index n + iκ.
    pub index: Complex64,
    /// Sample azimuths φ of the plane of incidence, rad; one curve each.
    pub azimuths: Vec<f64>,
}

/// Why a prediction cannot be made.
#[derive(Debug, Error)]
pub enum PhysicsError {
    #[error("no profiles given")]
    NoProfiles,
    #[error("invalid request: {field} {why}")]
    BadRequest { field: &'static str, why: String },
    #[error(
        "profiles along the same azimuth {azimuth_deg}° must share the sample spacing: {first} has dx = {first_dx} um, {other} has dx = {other_dx} um"
    )]
    MixedSpacing {
        azimuth_deg: f64,
        first: String,
        first_dx: f64,
        other: String,
        other_dx: f64,
    },
    #[error(
        "scan window too short for the surface: along azimuth {azimuth_deg}° at θl = {theta_l_deg:.2}° (hz = {hz:.4}) the MACF still decays at half the scan length ({half_window_um:.3} um); longer scans are needed"
    )]
    WindowTooShort {
        azimuth_deg: f64,
        theta_l_deg: f64,
        hz: f64,
        half_window_um: f64,
    },
    #[error("no requested angle can be predicted: {0}")]
    NoUsableAngles(String),
    #[error(transparent)]
    Profile(#[from] ProfileError),
    #[error(transparent)]
    Material(#[from] MaterialError),
}

/// One predicted curve: Φ(θl) at one sample azimuth, um² (G = 1).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AzimuthCurve {
    /// Sample azimuth φ, rad.
    pub azimuth: f64,
    /// diffuse + coherent.
    pub intensity: Vec<f64>,
    pub diffuse: Vec<f64>,
    pub coherent: Vec<f64>,
}

/// Result of [`predict`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Prediction {
    /// The angles actually predicted (refused ones left out), rad.
    pub theta_l: Vec<f64>,
    /// One per requested azimuth, in request order.
    pub curves: Vec<AzimuthCurve>,
    pub report: PredictionReport,
}

/// Machine-readable account of a prediction (the `--report` JSON).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PredictionReport {
    pub method: Method,
    pub theta_v_deg: f64,
    pub wavelength_um: f64,
    /// [n, κ].
    pub index: [f64; 2],
    /// Side W of the Kirchhoff window (the longest scan), um.
    pub window_um: f64,
    /// True when a single profile azimuth was measured and the MACF was revolved.
    pub isotropic: bool,
    pub profiles: Vec<ProfilesUsed>,
    /// One entry per distinct hz, in increasing hz.
    pub hz: Vec<HzReport>,
    /// How the 1D MPSDs for those hz were obtained.
    pub mpsd_sampling: MpsdSampling,
    pub warnings: Vec<String>,
    pub timings: StageTimings,
}

/// A profile set that entered the prediction.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProfilesUsed {
    pub label: String,
    pub batch: String,
    pub azimuth_deg: f64,
    pub lines: usize,
    pub points: usize,
    pub dx_um: f64,
    pub scan_length_um: f64,
}

/// Figures for one half-vector height.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct HzReport {
    pub hz: f64,
    /// The requested angles that map to this hz, degrees.
    pub theta_l_deg: Vec<f64>,
    /// Coherent fraction c = |E[m]|² used for the specular term (line-weighted over groups).
    pub coherent_fraction: f64,
    /// One per azimuth group.
    pub slices: Vec<SliceReport>,
}

/// Figures for one MACF slice (azimuth group) at one hz.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SliceReport {
    pub azimuth_deg: f64,
    pub lines: usize,
    /// Default bandlimit (support radius of the diffuse slice), um.
    pub bandlimit_um: f64,
    /// Plateau c subtracted (0 when not detected), with the tail statistics behind it.
    pub plateau: f64,
    pub tail_mean: f64,
    pub tail_std: f64,
    pub tail_drift: f64,
    /// Worst phase sampling over the group's sets.
    pub phase: PhaseSampling,
}

/// Wall time per stage, seconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StageTimings {
    pub geometry_s: f64,
    pub mpsd_s: f64,
    pub macf_s: f64,
    pub evaluate_s: f64,
    pub total_s: f64,
}

impl Prediction {
    /// Writes the CSV of the `gonio predict` contract: `theta_l_deg,intensity` for one azimuth,
    /// `theta_l_deg,intensity_az<DEG>,…` for several (`azimuth_labels_deg` as the user typed
    /// them; formatted from the azimuths when not given one per curve). `components` adds
    /// `diffuse` and `coherent` columns after each intensity column.
    pub fn write_csv(
        &self,
        w: &mut impl std::io::Write,
        components: bool,
        azimuth_labels_deg: &[String],
    ) -> std::io::Result<()> {
        let labels: Vec<String> = if azimuth_labels_deg.len() == self.curves.len() {
            azimuth_labels_deg.to_vec()
        } else {
            self.curves
                .iter()
                .map(|c| format_number(c.azimuth.to_degrees()))
                .collect()
        };
        let single = self.curves.len() == 1;
        let mut header = String::from("theta_l_deg");
        for label in &labels {
            let suffix = if single {
                String::new()
            } else {
                format!("_az{label}")
            };
            header.push_str(&format!(",intensity{suffix}"));
            if components {
                header.push_str(&format!(",diffuse{suffix},coherent{suffix}"));
            }
        }
        writeln!(w, "{header}")?;
        for (i, t) in self.theta_l.iter().enumerate() {
            let mut row = format_number(t.to_degrees());
            for c in &self.curves {
                row.push_str(&format!(",{:.8e}", c.intensity[i]));
                if components {
                    row.push_str(&format!(",{:.8e},{:.8e}", c.diffuse[i], c.coherent[i]));
                }
            }
            writeln!(w, "{row}")?;
        }
        Ok(())
    }
}

/// Up to 6 decimals, trailing zeros dropped: `-59.5`, `10`, `24.6`.
fn format_number(v: f64) -> String {
    let s = format!("{:.6}", v);
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

/// One azimuth group: sets whose profile direction agrees modulo π.
struct Group {
    /// Direction in [0, π).
    beta: f64,
    /// (set index, reversed: its azimuth is beta + π).
    members: Vec<(usize, bool)>,
    dx: f64,
    lines: usize,
}

fn group_by_azimuth(sets: &[ProfileSet]) -> Result<Vec<Group>, PhysicsError> {
    let mut groups: Vec<Group> = Vec::new();
    for (i, s) in sets.iter().enumerate() {
        let a = s.azimuth.rem_euclid(TAU);
        let (beta, reversed) = if a >= PI - AZIMUTH_TOLERANCE {
            (a - PI, true)
        } else {
            (a, false)
        };
        let beta = if beta.abs() < AZIMUTH_TOLERANCE {
            0.0
        } else {
            beta.max(0.0)
        };
        match groups
            .iter_mut()
            .find(|g| (g.beta - beta).abs() < AZIMUTH_TOLERANCE)
        {
            Some(g) => {
                if ((s.dx() - g.dx) / g.dx).abs() > 1e-9 {
                    let first = &sets[g.members[0].0];
                    return Err(PhysicsError::MixedSpacing {
                        azimuth_deg: beta.to_degrees(),
                        first: first.label.clone(),
                        first_dx: first.dx(),
                        other: s.label.clone(),
                        other_dx: s.dx(),
                    });
                }
                g.members.push((i, reversed));
                g.lines += s.len();
            }
            None => groups.push(Group {
                beta,
                members: vec![(i, reversed)],
                dx: s.dx(),
                lines: s.len(),
            }),
        }
    }
    Ok(groups)
}

fn validate(req: &PredictRequest) -> Result<(), PhysicsError> {
    let bad = |field, why: String| Err(PhysicsError::BadRequest { field, why });
    if !(req.wavelength.is_finite() && req.wavelength > 0.0) {
        return bad(
            "wavelength",
            format!("must be a positive number of um, got {}", req.wavelength),
        );
    }
    if !(req.theta_v.is_finite() && req.theta_v.abs() < FRAC_PI_2) {
        return bad(
            "theta_v",
            format!(
                "must lie strictly between -90° and 90°, got {}°",
                req.theta_v.to_degrees()
            ),
        );
    }
    if !(req.index.re.is_finite()
        && req.index.im.is_finite()
        && req.index.re > 0.0
        && req.index.im >= 0.0)
    {
        return bad(
            "index",
            format!("must be n + iκ with n > 0, κ ≥ 0, got {}", req.index),
        );
    }
    if req.theta_l.is_empty() {
        return bad("theta_l", "is empty".into());
    }
    if let Some(t) = req.theta_l.iter().find(|t| !t.is_finite()) {
        return bad("theta_l", format!("contains {t}"));
    }
    if req.azimuths.is_empty() {
        return bad(
            "azimuths",
            "is empty (give at least one sample azimuth)".into(),
        );
    }
    if let Some(a) = req.azimuths.iter().find(|a| !a.is_finite()) {
        return bad("azimuths", format!("contains {a}"));
    }
    Ok(())
}

/// How the per-hz 1D MPSDs were computed.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MpsdSampling {
    /// `direct`: one set of line transforms per hz; `chebyshev`: transforms at `nodes` values
    /// of q = 2k hz, the autocorrelation sums interpolated in q (see [`set_spectra`]).
    pub scheme: String,
    /// Line transforms per set.
    pub transforms_per_set: usize,
    /// Proven bound on the resulting error of every MACF value (r(0) = 1); 0 when direct.
    pub macf_error_bound: f64,
}

/// Interpolation error allowed in the MACF, far below its estimation noise (~1e-3).
const MACF_INTERPOLATION_TOL: f64 = 1e-9;

/// Smallest number n ≥ 8 of Chebyshev nodes for which interpolating `e^{−iqΔ}` over a q
/// interval of half-width h, for every |Δ| ≤ PV (β = PV·h), errs by at most `tol`, with the
/// bound of the expansion `e^{iβx} = Σ (2 − δ_k0) i^k J_k(β) T_k(x)`: aliasing at most doubles
/// the truncated tail, `|J_k(β)| ≤ (β/2)^k/k!`, so the error is ≤ 4 (β/2)^n/n! / (1 − β/(2n+2)).
fn chebyshev_nodes_needed(beta: f64, tol: f64) -> (usize, f64) {
    let bound = |n: usize| {
        let nf = n as f64;
        if beta <= 0.0 {
            return 0.0;
        }
        if nf + 1.0 <= beta {
            return f64::INFINITY;
        }
        let log = 4.0_f64.ln() + nf * (beta / 2.0).ln() - libm::lgamma(nf + 1.0);
        log.exp() / (1.0 - beta / (2.0 * nf + 2.0))
    };
    let mut n = 8;
    while bound(n) > tol && n < 100_000 {
        n += 1;
    }
    (n, bound(n))
}

/// Per (set, hz) autocorrelation sums and phase sampling, laid out `set * hz.len() + hz`.
///
/// The sums `A(d; q) = Σ_j Σ_n e^{−iq(ζ_j,n+d − ζ_j,n)}` (q = 2k hz, ζ the line-centred
/// heights) are entire functions of q whose "bandwidth" is the largest peak-to-valley PV of a
/// line. When the [`chebyshev_nodes_needed`] count for the requested q range is below the
/// number of distinct hz, the line transforms run only at those Chebyshev nodes and `A` is
/// interpolated (barycentric formula) at each requested hz, with a proven error per MACF value
/// below [`MACF_INTERPOLATION_TOL`]. Phase sampling is always computed exactly per hz.
fn set_spectra(
    sets: &[ProfileSet],
    k: f64,
    hz_values: &[f64],
    allow_interpolation: bool,
) -> (Vec<SetSpectrum>, MpsdSampling) {
    let mut plans = Plans::new();
    let forward: Vec<_> = sets
        .iter()
        .map(|s| plans.forward(fft_len_for(s.points())))
        .collect();
    let inverse: Vec<_> = sets
        .iter()
        .map(|s| plans.inverse(fft_len_for(s.points())))
        .collect();
    let a = 2.0 * k;
    let (q_lo, q_hi) = (a * hz_values[0], a * hz_values[hz_values.len() - 1]);
    let pv = sets
        .iter()
        .flat_map(ProfileSet::lines)
        .map(|l| {
            let (lo, hi) = l
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &z| {
                    (lo.min(z), hi.max(z))
                });
            hi - lo
        })
        .fold(0.0, f64::max);
    let half = (q_hi - q_lo) / 2.0;
    let (nodes, bound) = chebyshev_nodes_needed(pv * half, MACF_INTERPOLATION_TOL);
    // Runs the transforms of every (set, hz) pair in `hz`, both cores.
    let transform = |hz: &[f64]| -> Vec<SetSpectrum> {
        let tasks: Vec<(usize, usize)> = (0..sets.len())
            .flat_map(|s| (0..hz.len()).map(move |h| (s, h)))
            .collect();
        tasks
            .par_iter()
            .map_init(
                || (Workspace::default(), Vec::new()),
                |(ws, scratch), &(si, hi)| {
                    let set = &sets[si];
                    let p = mpsd_1d_with(set, k, hz[hi], forward[si].as_ref(), ws);
                    let mut sums = p.autocorrelation_sums(inverse[si].as_ref(), scratch);
                    sums.truncate(set.points() / 2 + 2);
                    SetSpectrum {
                        sums,
                        phase: p.phase,
                    }
                },
            )
            .collect()
    };
    if !allow_interpolation || half <= 0.0 || nodes >= hz_values.len() {
        let sampling = MpsdSampling {
            scheme: "direct".into(),
            transforms_per_set: hz_values.len(),
            macf_error_bound: 0.0,
        };
        return (transform(hz_values), sampling);
    }
    // Chebyshev points of the first kind in q, and their barycentric weights.
    let angle = |j: usize| PI * (2 * j + 1) as f64 / (2 * nodes) as f64;
    let q_nodes: Vec<f64> = (0..nodes)
        .map(|j| (q_lo + q_hi) / 2.0 + half * angle(j).cos())
        .collect();
    let weights: Vec<f64> = (0..nodes)
        .map(|j| if j % 2 == 0 { 1.0 } else { -1.0 } * angle(j).sin())
        .collect();
    let hz_nodes: Vec<f64> = q_nodes.iter().map(|q| q / a).collect();
    let at_nodes = transform(&hz_nodes);
    // Sorted |Δz| per set, for the exact phase-sampling figures at every hz.
    let steps: Vec<Vec<f64>> = sets
        .par_iter()
        .map(|s| {
            let mut d: Vec<f64> = s
                .lines()
                .flat_map(|l| l.windows(2).map(|w| (w[1] - w[0]).abs()))
                .collect();
            d.sort_unstable_by(f64::total_cmp);
            d
        })
        .collect();
    let tasks: Vec<(usize, usize)> = (0..sets.len())
        .flat_map(|s| (0..hz_values.len()).map(move |h| (s, h)))
        .collect();
    let spectra = tasks
        .par_iter()
        .map(|&(si, hi)| {
            let q = a * hz_values[hi];
            let coeff: Vec<f64> = match q_nodes.iter().position(|&qn| qn == q) {
                Some(j) => (0..nodes).map(|i| if i == j { 1.0 } else { 0.0 }).collect(),
                None => {
                    let terms: Vec<f64> =
                        (0..nodes).map(|j| weights[j] / (q - q_nodes[j])).collect();
                    let total: f64 = terms.iter().sum();
                    terms.iter().map(|t| t / total).collect()
                }
            };
            let len = at_nodes[si * nodes].sums.len();
            let mut sums = vec![Complex64::new(0.0, 0.0); len];
            for (j, c) in coeff.iter().enumerate() {
                for (acc, v) in sums.iter_mut().zip(&at_nodes[si * nodes + j].sums) {
                    *acc += v * *c;
                }
            }
            let d = &steps[si];
            let limit = FRAC_PI_2 / q;
            let above = d.len() - d.partition_point(|&x| x <= limit);
            let phase = PhaseSampling {
                max_step: q * d.last().copied().unwrap_or(0.0),
                fraction_above_half_pi: above as f64 / d.len().max(1) as f64,
            };
            SetSpectrum { sums, phase }
        })
        .collect();
    let sampling = MpsdSampling {
        scheme: "chebyshev".into(),
        transforms_per_set: nodes,
        macf_error_bound: bound,
    };
    (spectra, sampling)
}

/// Per (set, hz): raw autocorrelation sums up to half the lags, and phase sampling.
struct SetSpectrum {
    sums: Vec<Complex64>,
    phase: PhaseSampling,
}

/// Predicts Φ(θl) for every requested sample azimuth (see the module docs for the flow).
pub fn predict(sets: &[ProfileSet], req: &PredictRequest) -> Result<Prediction, PhysicsError> {
    predict_with(sets, req, true)
}

fn predict_with(
    sets: &[ProfileSet],
    req: &PredictRequest,
    allow_interpolation: bool,
) -> Result<Prediction, PhysicsError> {
    let t_start = Instant::now();
    validate(req)?;
    if sets.is_empty() {
        return Err(PhysicsError::NoProfiles);
    }
    let Method::Macf = req.method;
    let k = TAU / req.wavelength;
    let groups = group_by_azimuth(sets)?;
    let window = sets.iter().map(ProfileSet::scan_length).fold(0.0, f64::max);
    let mut warnings = Vec::new();

    // 1. Geometry; refuse meaningless angles.
    let mut angles = Vec::new();
    let mut refused = Vec::new();
    for &t in &req.theta_l {
        let g = InPlane::new(req.theta_v, t);
        if t.abs() >= FRAC_PI_2 || g.half.hz < HZ_MIN {
            refused.push(format_number(t.to_degrees()));
        } else {
            angles.push(g);
        }
    }
    if !refused.is_empty() {
        warnings.push(format!(
            "refused {} angle(s) with the light at or below the horizon or hz < {HZ_MIN}: θl = {}°",
            refused.len(),
            refused.join("°, ")
        ));
    }
    if angles.is_empty() {
        return Err(PhysicsError::NoUsableAngles(warnings.join("; ")));
    }
    let mut hz_values: Vec<f64> = angles.iter().map(|g| g.half.hz).collect();
    hz_values.sort_by(f64::total_cmp);
    hz_values.dedup();
    let hz_index = |hz: f64| hz_values.partition_point(|&h| h < hz);
    for s in sets {
        if s.len() < 8 {
            warnings.push(format!(
                "{}: only {} line(s); the MACF estimate will be noisy",
                s.label,
                s.len()
            ));
        }
    }
    let t_geometry = t_start.elapsed().as_secs_f64();

    // 2. MPSD per (set, hz), both cores: directly, or at Chebyshev nodes in hz and
    //    interpolated when that needs fewer transforms for the same answer.
    let t0 = Instant::now();
    let (spectra, mpsd_sampling) = set_spectra(sets, k, &hz_values, allow_interpolation);
    let spectrum = |si: usize, hi: usize| &spectra[si * hz_values.len() + hi];
    let t_mpsd = t0.elapsed().as_secs_f64();

    // 3. MACF slices per (hz, group).
    let t0 = Instant::now();
    let theta_of_hz = |hz: f64| -> Vec<f64> {
        angles
            .iter()
            .filter(|g| g.half.hz == hz)
            .map(|g| g.theta_l.to_degrees())
            .collect()
    };
    let mut macfs = Vec::with_capacity(hz_values.len());
    let mut hz_reports = Vec::with_capacity(hz_values.len());
    let mut coherent = Vec::with_capacity(hz_values.len());
    for (hi, &hz) in hz_values.iter().enumerate() {
        let mut slices = Vec::with_capacity(groups.len());
        let mut slice_reports = Vec::with_capacity(groups.len());
        let mut c_weighted = 0.0;
        for g in &groups {
            let parts: Vec<(&[Complex64], usize, usize, bool)> = g
                .members
                .iter()
                .map(|&(si, rev)| {
                    (
                        spectrum(si, hi).sums.as_slice(),
                        sets[si].len(),
                        sets[si].points(),
                        rev,
                    )
                })
                .collect();
            // The pooled sums cover lags up to half the shortest line (+1): extend r to the
            // full lag range it stands for so Plateau/bandlimit see L/2 as the limit.
            let points = g
                .members
                .iter()
                .map(|&(si, _)| sets[si].points())
                .min()
                .unwrap_or(0);
            let mut r = pooled_macf(&parts);
            r.truncate(points / 2 + 1);
            let full = pad_to(&r, points);
            let plateau = Plateau::estimate(&full);
            let Some(cut) = bandlimit(&full, plateau.c) else {
                return Err(PhysicsError::WindowTooShort {
                    azimuth_deg: g.beta.to_degrees(),
                    theta_l_deg: theta_of_hz(hz).first().copied().unwrap_or(f64::NAN),
                    hz,
                    half_window_um: points as f64 * g.dx / 2.0,
                });
            };
            let slice = DiffuseSlice::new(g.beta, g.dx, &r, plateau.c, cut.min(r.len()));
            let phase = g
                .members
                .iter()
                .map(|&(si, _)| spectrum(si, hi).phase)
                .fold(PhaseSampling::default(), |a, b| PhaseSampling {
                    max_step: a.max_step.max(b.max_step),
                    fraction_above_half_pi: a.fraction_above_half_pi.max(b.fraction_above_half_pi),
                });
            c_weighted += plateau.c * g.lines as f64;
            slice_reports.push(SliceReport {
                azimuth_deg: g.beta.to_degrees(),
                lines: g.lines,
                bandlimit_um: slice.radius(),
                plateau: plateau.c,
                tail_mean: plateau.tail_mean,
                tail_std: plateau.tail_std,
                tail_drift: plateau.tail_drift,
                phase,
            });
            slices.push(slice);
        }
        let total_lines: usize = groups.iter().map(|g| g.lines).sum();
        let c = c_weighted / total_lines as f64;
        coherent.push(c);
        macfs.push(Macf2d::new(slices));
        hz_reports.push(HzReport {
            hz,
            theta_l_deg: theta_of_hz(hz),
            coherent_fraction: c,
            slices: slice_reports,
        });
    }
    phase_warnings(&hz_reports, &mut warnings);
    let t_macf = t0.elapsed().as_secs_f64();

    // 4. Evaluate per (hz, φ): projection, then its Fourier transform at each u of that hz.
    let t0 = Instant::now();
    let jobs: Vec<(usize, usize)> = (0..hz_values.len())
        .flat_map(|h| (0..req.azimuths.len()).map(move |a| (h, a)))
        .collect();
    let projections: Vec<Projection> = jobs
        .par_iter()
        .map(|&(hi, ai)| Projection::new(&macfs[hi], req.azimuths[ai], window))
        .collect();
    let mut curves: Vec<AzimuthCurve> = req
        .azimuths
        .iter()
        .map(|&azimuth| AzimuthCurve {
            azimuth,
            intensity: Vec::new(),
            diffuse: Vec::new(),
            coherent: Vec::new(),
        })
        .collect();
    let mut clamped = 0usize;
    let mut most_negative = 0.0_f64;
    for g in &angles {
        let hi = hz_index(g.half.hz);
        let u = g.frequency(k);
        let factor = g.geometric_factor() * fresnel::unpolarised(g.cos_incidence(), req.index);
        for (ai, curve) in curves.iter_mut().enumerate() {
            let mut p_diffuse = projections[hi * req.azimuths.len() + ai].transform(u);
            if p_diffuse < 0.0 {
                clamped += 1;
                most_negative = most_negative.min(p_diffuse);
                p_diffuse = 0.0;
            }
            let [ux, uy] = on_sample(u, curve.azimuth);
            let p_coherent = coherent[hi]
                * window
                * window
                * sinc(ux * window / 2.0).powi(2)
                * sinc(uy * window / 2.0).powi(2);
            let (d, c) = (factor * p_diffuse, factor * p_coherent);
            curve.diffuse.push(d);
            curve.coherent.push(c);
            curve.intensity.push(d + c);
        }
    }
    if clamped > 0 {
        warnings.push(format!(
            "{clamped} diffuse value(s) came out negative (truncation ringing or noise, most negative P = {most_negative:.3e} um²) and were set to 0"
        ));
    }
    let t_evaluate = t0.elapsed().as_secs_f64();

    let report = PredictionReport {
        method: req.method,
        theta_v_deg: req.theta_v.to_degrees(),
        wavelength_um: req.wavelength,
        index: [req.index.re, req.index.im],
        window_um: window,
        isotropic: groups.len() == 1,
        profiles: sets
            .iter()
            .map(|s| ProfilesUsed {
                label: s.label.clone(),
                batch: s.batch.clone(),
                azimuth_deg: s.azimuth.to_degrees(),
                lines: s.len(),
                points: s.points(),
                dx_um: s.dx(),
                scan_length_um: s.scan_length(),
            })
            .collect(),
        hz: hz_reports,
        mpsd_sampling,
        warnings,
        timings: StageTimings {
            geometry_s: t_geometry,
            mpsd_s: t_mpsd,
            macf_s: t_macf,
            evaluate_s: t_evaluate,
            total_s: t_start.elapsed().as_secs_f64(),
        },
    };
    Ok(Prediction {
        theta_l: angles.iter().map(|g| g.theta_l).collect(),
        curves,
        report,
    })
}

/// `r` extended with zeros to `len` lags, so lag-range rules (L/2, L/4, …) apply to the full
/// line length while only the first half was computed.
fn pad_to(r: &[Complex64], len: usize) -> Vec<Complex64> {
    let mut v = r.to_vec();
    v.resize(len.max(r.len()), Complex64::new(0.0, 0.0));
    v
}

/// One summary warning for undersampled phases (PHYSICS.md §3: meaningless as |2k hz Δz| → π).
fn phase_warnings(hz: &[HzReport], warnings: &mut Vec<String>) {
    let bad: Vec<(&HzReport, &SliceReport)> = hz
        .iter()
        .flat_map(|h| h.slices.iter().map(move |s| (h, s)))
        .filter(|(_, s)| s.phase.fraction_above_half_pi > 0.01)
        .collect();
    if let Some((h, s)) = bad.iter().max_by(|a, b| {
        a.1.phase
            .fraction_above_half_pi
            .total_cmp(&b.1.phase.fraction_above_half_pi)
    }) {
        warnings.push(format!(
            "phase undersampled at {} of {} hz value(s): worst at hz = {:.4} (azimuth {}°), {:.1} % of sample steps change the phase by more than π/2 (largest {:.2} rad); the surface is too steep for this sampling",
            bad.len(),
            hz.len(),
            h.hz,
            format_number(s.azimuth_deg),
            100.0 * s.phase.fraction_above_half_pi,
            s.phase.max_step
        ));
    }
}

/// `prj_φ(Λ_W R)(s)` on the grid `s_i = i δ`, i ≥ 0 (Hermitian: `prj(−s) = conj prj(s)`).
struct Projection {
    delta: f64,
    values: Vec<Complex64>,
}

/// Samples along the projection direction per grid step near the origin, and how far out
/// (in grid steps) that finer sampling is kept: an exponential MACF has a cusp at 0 that the
/// trapezoid rule resolves only with sub-sample steps.
const FINE_SUBSTEPS: usize = 4;
const FINE_RADIUS: usize = 8;

impl Projection {
    fn new(macf: &Macf2d, phi: f64, window: f64) -> Projection {
        let delta = macf.min_dx();
        let radius = macf.radius();
        let n_s = (radius / delta).ceil() as usize + 1;
        let (sp, cp) = phi.sin_cos();
        let values = (0..n_s)
            .map(|i| {
                let s = i as f64 * delta;
                let dt = if i < FINE_RADIUS {
                    delta / FINE_SUBSTEPS as f64
                } else {
                    delta
                };
                let t_max = (radius * radius - s * s).max(0.0).sqrt();
                let n_t = (t_max / dt).ceil() as i64;
                let mut sum = Complex64::new(0.0, 0.0);
                for j in -n_t..=n_t {
                    let t = j as f64 * dt;
                    // p = s ê_φ + t ê_⊥ in sample coordinates.
                    let (x, y) = (s * cp - t * sp, s * sp + t * cp);
                    let lambda =
                        (1.0 - x.abs() / window).max(0.0) * (1.0 - y.abs() / window).max(0.0);
                    sum += macf.eval(x, y) * lambda;
                }
                sum * dt
            })
            .collect();
        Projection { delta, values }
    }

    /// `P̄(u ê_φ) = ∫ prj(s) e^{−ius} ds` (Eq. 8.21) by the trapezoid rule, um²; real because
    /// the MACF is Hermitian.
    fn transform(&self, u: f64) -> f64 {
        let mut sum = 0.5 * self.values[0].re;
        for (i, v) in self.values.iter().enumerate().skip(1) {
            let (s, c) = (u * i as f64 * self.delta).sin_cos();
            // Re(v e^{−ius}) = v.re cos + v.im sin.
            sum += v.re * c + v.im * s;
        }
        2.0 * self.delta * sum
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::{synth, truth};

    fn request(theta_l_deg: &[f64]) -> PredictRequest {
        PredictRequest {
            method: Method::Macf,
            theta_v: 24.6_f64.to_radians(),
            theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
            wavelength: 0.5,
            index: Complex64::new(0.8126, 6.0481),
            azimuths: vec![0.0],
        }
    }

    #[test]
    fn csv_headers_follow_the_contract() {
        let curve = |a: f64| AzimuthCurve {
            azimuth: a,
            intensity: vec![3.0],
            diffuse: vec![1.0],
            coherent: vec![2.0],
        };
        let mut p = Prediction {
            theta_l: vec![-0.5_f64.to_radians()],
            curves: vec![curve(0.0)],
            report: PredictionReport::default(),
        };
        let mut out = Vec::new();
        p.write_csv(&mut out, false, &["0".into()]).unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "theta_l_deg,intensity\n-0.5,3.00000000e0\n"
        );
        p.curves.push(curve(FRAC_PI_2));
        let mut out = Vec::new();
        p.write_csv(&mut out, true, &["0".into(), "90".into()])
            .unwrap();
        let text = String::from_utf8(out).unwrap();
        assert_eq!(
            text.lines().next().unwrap(),
            "theta_l_deg,intensity_az0,diffuse_az0,coherent_az0,intensity_az90,diffuse_az90,coherent_az90"
        );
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
    fn a_window_shorter_than_the_correlation_is_an_error() {
        // Lines that are ramps with Gaussian-quantile slopes: r(d) ≈ exp(−(a σ_s d)²/2) still
        // decays smoothly at half the 5 um window, with no plateau to explain it away.
        let (points, dx) = (256, 5.0 / 256.0);
        let lines: Vec<Vec<f64>> = (0..256)
            .map(|j| {
                let q = (j as f64 + 0.5) / 256.0;
                // Quantile of N(0, 1) by bisection on erf (slow, obviously correct).
                let (mut lo, mut hi) = (-6.0, 6.0);
                for _ in 0..60 {
                    let mid = 0.5 * (lo + hi);
                    if 0.5 * (1.0 + libm::erf(mid / 2.0_f64.sqrt())) < q {
                        lo = mid
                    } else {
                        hi = mid
                    }
                }
                let slope = 0.017 * lo;
                (0..points).map(|i| slope * i as f64 * dx).collect()
            })
            .collect();
        let set = ProfileSet::new("ramps", 0.0, "b", dx, &lines).unwrap();
        let err = predict(&[set], &request(&[-20.0])).unwrap_err();
        assert!(matches!(err, PhysicsError::WindowTooShort { .. }), "{err}");
        assert!(err.to_string().contains("longer scans"));
    }

    #[test]
    fn chebyshev_sampling_in_hz_agrees_with_direct_transforms() {
        let (points, length) = (1024, 20.0);
        let lines = synth::gaussian_profiles(0.2, 1.0, 64, points, length, 12);
        let set = ProfileSet::new("g", 0.0, "b", length / points as f64, &lines).unwrap();
        let deg: Vec<f64> = (0..=140).map(|i| -60.0 + 0.5 * i as f64).collect();
        let req = request(&deg);
        let fast = predict_with(std::slice::from_ref(&set), &req, true).unwrap();
        let slow = predict_with(std::slice::from_ref(&set), &req, false).unwrap();
        assert_eq!(fast.report.mpsd_sampling.scheme, "chebyshev");
        assert!(
            fast.report.mpsd_sampling.transforms_per_set < 60,
            "{:?}",
            fast.report.mpsd_sampling
        );
        assert_eq!(slow.report.mpsd_sampling.scheme, "direct");
        let peak = slow.curves[0].intensity.iter().cloned().fold(0.0, f64::max);
        for (a, b) in fast.curves[0]
            .intensity
            .iter()
            .zip(&slow.curves[0].intensity)
        {
            assert!((a - b).abs() < 1e-6 * peak, "{a} vs {b}");
        }
        for (a, b) in fast.report.hz.iter().zip(&slow.report.hz) {
            assert_eq!(a.slices[0].bandlimit_um, b.slices[0].bandlimit_um);
            assert!((a.slices[0].phase.max_step - b.slices[0].phase.max_step).abs() < 1e-9);
            assert!(
                (a.slices[0].phase.fraction_above_half_pi
                    - b.slices[0].phase.fraction_above_half_pi)
                    .abs()
                    < 1e-12
            );
        }
    }

    #[test]
    fn chebyshev_node_bound_is_the_bessel_tail() {
        // β = 5: the tail 4 Σ_{k≥n} |J_k(5)| must lie below the bound that picked n.
        let (n, bound) = chebyshev_nodes_needed(5.0, 1e-9);
        let tail: f64 = (n..n + 40)
            .map(|k| libm::jn(k as i32, 5.0).abs())
            .sum::<f64>()
            * 4.0;
        assert!(
            bound <= 1e-9 && tail <= bound,
            "n {n}: tail {tail} bound {bound}"
        );
        assert_eq!(chebyshev_nodes_needed(0.0, 1e-9).0, 8);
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
}
