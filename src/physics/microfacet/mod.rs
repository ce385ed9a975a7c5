//! Shaped-microfacet route: the 2D MPSD recovered by dictionary least squares (thesis ch. 6–7,
//! §8.5.2; PHYSICS.md §5). Lengths in um, frequencies in rad/um, angles in rad.
//!
//! The surface is an ensemble of shaped, tilted smooth facets; its expected MPSD is a linear
//! combination `Σ c_jkl Ψ_jkl` of dictionary elements (disk PSDs shifted by facet slopes and
//! spread over azimuth, Eq. 7.3–7.4) whose coefficients — a facet shape/orientation
//! distribution — do not depend on hz. [`fit`] finds them from the profiles alone:
//!
//! 1. [`inputs`]: group the sets by profile direction, and per (fit hz, direction) estimate the
//!    1D MPSD projection on the bins `ω_n = 2πn/W` (raw, or bandlimited as in §8.5.2), its
//!    coherent plateau and default bandlimit; pick r_max from the longest straight segment when
//!    asked (§7.3.3).
//! 2. [`dictionary`]: shape, slant and azimuthal bases.
//! 3. [`projection`]: `prj_β Ψ` in 1D (disk autocorrelation transform, shifted by the slant's
//!    component along β) through the data's own lag window, one FFT per element and slice.
//! 4. [`fit`]: joint least squares over every fit hz and direction with the smoothness and
//!    anisotropy regularisers (Eq. 7.5–7.7), Householder QR; κs by the stabilising-window rule
//!    of §7.3.2 when asked; optional non-negativity.
//! 5. [`model::Model`]: `P̄(u)` at any hz and frequency, plus a [`CoherentCurve`] for the
//!    specular term; the caller turns both into Φ with the same Eq. 4.6 assembly as the MACF
//!    route. [`MicrofacetReport`] records what was chosen and measured.

pub mod dictionary;
pub mod fit;
pub mod inputs;
pub mod model;
pub mod params;
pub mod projection;
mod quad;
pub(crate) mod route;

pub use dictionary::Dictionary;
pub use model::{FacetWeight, Model};
pub use params::{Choice, FitHz, Params};

use crate::physics::ProfileSet;
use crate::physics::mpsd::PhaseSampling;
use inputs::{Group, StraightSegment};
use serde::Serialize;
use std::time::Instant;
use thiserror::Error;

/// Why the microfacet fit cannot be made.
#[derive(Debug, Error)]
pub enum MicrofacetError {
    #[error("microfacet parameter {field} {why}")]
    BadParameter { field: &'static str, why: String },
    /// Each value is valid alone, but not with the others (or with the wavelength).
    #[error("microfacet parameter {field} {why}")]
    Incompatible { field: &'static str, why: String },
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
        "the microfacet fit needs at least {} profiles along each azimuth; azimuth {azimuth_deg}° has {lines} ({}); measure more lines or use --method macf", inputs::MIN_LINES, labels.join(", ")
    )]
    TooFewLines {
        azimuth_deg: f64,
        lines: usize,
        labels: Vec<String>,
    },
    #[error(
        "every profile along azimuth {azimuth_deg}° is constant: there is no roughness to fit facets to (a mirror; use --method macf)"
    )]
    ConstantProfiles { azimuth_deg: f64 },
    #[error(
        "the surface is smooth at the wavelength scale (coherent fraction ≥ {:.3} at every fitted hz): the shaped-microfacet model assumes a rough surface (thesis §6.2); use --method macf", 1.0 - SMOOTH_DIFFUSE_FRACTION
    )]
    TooSmooth,
    #[error(
        "scan window too short for the surface: along azimuth {azimuth_deg}° at hz = {hz:.4} the MACF still decays at half the scan length ({half_window_um:.3} um); longer scans are needed"
    )]
    WindowTooShort {
        azimuth_deg: f64,
        hz: f64,
        half_window_um: f64,
    },
    #[error(
        "r_max = {r_max_um} um is too large for the {window_um} um scan window along azimuth {azimuth_deg}° (facet diameters must stay below half the window); lower --r-max"
    )]
    FacetTooLarge {
        r_max_um: f64,
        window_um: f64,
        azimuth_deg: f64,
    },
    #[error("microfacet fit failed numerically: {what}")]
    Numerical { what: String },
}

/// Below this diffuse fraction 1 − c at every fit hz the surface is treated as smooth.
const SMOOTH_DIFFUSE_FRACTION: f64 = 1e-3;

/// Coherent fraction c(hz) = |E[m]|² measured at the fit hz, for the specular term at any hz.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CoherentCurve {
    pub hz: Vec<f64>,
    pub c: Vec<f64>,
}

impl CoherentCurve {
    /// c at `hz`: for a Gaussian height distribution `ln c = −(2kσ)² hz²`, so between
    /// measured values with c > 0 it is interpolated linearly in (hz², ln c); where a
    /// neighbour is 0 (no plateau detected), linearly in c; outside the measured range the
    /// nearest segment is extended; always within [0, 1].
    pub fn at(&self, hz: f64) -> f64 {
        let n = self.hz.len();
        if n == 0 {
            return 0.0;
        }
        if n == 1 {
            return self.c[0];
        }
        let i = self.hz.partition_point(|&h| h < hz).clamp(1, n - 1);
        let (h0, h1, c0, c1) = (self.hz[i - 1], self.hz[i], self.c[i - 1], self.c[i]);
        if h1 == h0 {
            return c0;
        }
        let t = (hz * hz - h0 * h0) / (h1 * h1 - h0 * h0);
        let v = if c0 > 0.0 && c1 > 0.0 {
            (c0.ln() + t * (c1.ln() - c0.ln())).exp()
        } else {
            c0 + t * (c1 - c0)
        };
        v.clamp(0.0, 1.0)
    }
}

/// What the fit chose and measured (the `microfacet` part of the `--report` JSON).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MicrofacetReport {
    pub dictionary: DictionaryReport,
    /// "raw" or "bandlimited" (§8.5.2).
    pub inputs: String,
    /// Bins per profile direction and hz (n = −N..N−1).
    pub bins: usize,
    pub fit_hz: Vec<f64>,
    pub kappa_s: KappaReport,
    pub kappa_a: f64,
    pub r_max: RMaxReport,
    pub nonneg: bool,
    /// "householder-qr" (+ "lawson-hanson" with nonneg).
    pub solver: String,
    /// Condition number of the stacked, column-equilibrated system that was solved, and of
    /// its data block alone (what the regularisers cure).
    pub condition_number: f64,
    pub condition_number_data: f64,
    /// Numerical ranks of the two (n = dictionary size when full).
    pub rank: usize,
    pub rank_data: usize,
    /// One per (fit hz, profile direction).
    pub residuals: Vec<ResidualReport>,
    /// `∫ P̄ d²u/(2π)²` of the fitted model (its diffuse fraction; hz-independent).
    pub model_sum_rule: f64,
    /// Coefficients < 0 (allowed unless nonneg, as in the thesis §7.1).
    pub negative_coefficients: usize,
    pub timings: MicrofacetTimings,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub facet_distribution: Option<Vec<FacetWeight>>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DictionaryReport {
    pub elements: usize,
    pub n_shape: usize,
    pub n_slant: usize,
    /// N_α the dictionary was built with (see [`azimuth_basis`]).
    pub n_alpha: usize,
    /// Why N_α differs from the one requested, when it does.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n_alpha_note: Option<String>,
    pub radii_um: Vec<f64>,
    pub slopes: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct KappaReport {
    /// κs on the thesis's scale.
    pub value: f64,
    /// The weight κs/K it stands for in the objective (see [`fit`]).
    pub weight: f64,
    /// "given" or "auto".
    pub chosen: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sweep: Option<fit::KappaSweep>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RMaxReport {
    pub value_um: f64,
    /// "given" or "auto".
    pub chosen: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub segment: Option<StraightSegment>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// Fit quality of one (hz, direction) slice.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ResidualReport {
    pub hz: f64,
    pub azimuth_deg: f64,
    /// `‖p − prj Ψ c‖ / ‖p‖` over the bins.
    pub relative_residual: f64,
    pub coherent_fraction: f64,
    pub bandlimit_um: f64,
    pub phase: PhaseSampling,
}

/// Wall time per stage, seconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MicrofacetTimings {
    /// 1D MPSDs, MACFs and input projections.
    pub inputs_s: f64,
    /// Automatic r_max (0 when given).
    pub r_max_s: f64,
    /// Dictionary projections (the data block).
    pub projection_s: f64,
    /// Regulariser blocks.
    pub regulariser_s: f64,
    /// Factorisations, κs sweep, solve, condition numbers.
    pub solve_s: f64,
    pub total_s: f64,
}

/// A fitted model with its coherent curve and report.
#[derive(Clone, Debug)]
pub struct Fitted {
    pub model: Model,
    pub coherent: CoherentCurve,
    pub report: MicrofacetReport,
    pub warnings: Vec<String>,
}

/// Tolerance of a "straight" segment for r_max (§7.3.3): phase error at most π/4 at hz = 1,
/// `2k·δz ≤ π/4`, i.e. δz ≤ λ/16.
pub fn straightness_tolerance(wavelength: f64) -> f64 {
    wavelength / 16.0
}

/// The fit hz values: `n` in `[lo, hi]` (Span) or `i/n` (Unit).
pub fn fit_hz_values(params: &Params, lo: f64, hi: f64) -> Vec<f64> {
    let n = params.n_hz;
    match params.fit_hz {
        FitHz::Unit => (1..=n).map(|i| i as f64 / n as f64).collect(),
        FitHz::Span => {
            let (lo, hi) = (lo.clamp(1e-3, 1.0), hi.clamp(1e-3, 1.0));
            if n == 1 || hi - lo < 1e-9 {
                vec![(lo + hi) / 2.0]
            } else {
                (0..n)
                    .map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64)
                    .collect()
            }
        }
    }
}

/// Fits the shaped-microfacet model to `sets` for wavelength λ (um), the evaluation needing hz
/// in `[hz_lo, hz_hi]` (see [`FitHz::Span`]). See the module docs for the flow.
pub fn fit(
    sets: &[ProfileSet],
    wavelength: f64,
    hz_lo: f64,
    hz_hi: f64,
    params: &Params,
) -> Result<Fitted, MicrofacetError> {
    let t_start = Instant::now();
    params.validate(wavelength)?;
    let k = std::f64::consts::TAU / wavelength;
    let mut warnings = Vec::new();
    let groups = inputs::group(sets)?;
    let hz_values = fit_hz_values(params, hz_lo, hz_hi);
    // The azimuthal basis for the measured directions (§7.1.3), before any costly stage.
    let (n_alpha, n_alpha_note) = azimuth_basis(params.n_alpha, &groups);
    if let Some(note) = &n_alpha_note
        && n_alpha == params.n_alpha
    {
        warnings.push(note.clone());
    }
    let params = &Params {
        n_alpha,
        ..params.clone()
    };
    let elements = params.n_shape * (1 + (params.n_slant - 1) * n_alpha);
    if elements > params::MAX_ELEMENTS {
        return Err(MicrofacetError::Incompatible {
            field: "n_alpha",
            why: format!(
                "{} ({}) makes n_shape × (1 + (n_slant − 1) × n_alpha) = {elements} dictionary elements; at most {}: lower n_shape or n_slant",
                n_alpha,
                n_alpha_note.as_deref().unwrap_or(""),
                params::MAX_ELEMENTS
            ),
        });
    }

    // Bins: the thesis's |n| < 256, but never beyond the profiles' Nyquist frequency.
    let nyquist = groups.iter().map(|g| g.points / 2).min().unwrap_or(0);
    let bins_half = params.freq_cutoff.min(nyquist);
    if bins_half < params.freq_cutoff {
        warnings.push(format!(
            "freq_cutoff {} exceeds the profiles' Nyquist bin {nyquist}; using {bins_half}",
            params.freq_cutoff
        ));
    }

    // r_max: given, or half the longest straight segment (§7.3.3).
    let t0 = Instant::now();
    let w_min = groups
        .iter()
        .map(Group::window)
        .fold(f64::INFINITY, f64::min);
    let (r_max, r_report) = match params.r_max {
        Choice::Value(r) => (
            r,
            RMaxReport {
                value_um: r,
                chosen: "given".into(),
                segment: None,
                note: None,
            },
        ),
        Choice::Auto => {
            let seg = inputs::longest_straight_segment(sets, straightness_tolerance(wavelength));
            let raw = seg.length_um / 2.0;
            let lo = if params.n_shape > 1 {
                2.0 * wavelength
            } else {
                wavelength
            };
            let r = raw.clamp(lo, (w_min / 4.0).max(lo));
            let note = (r != raw).then(|| {
                format!(
                    "half the longest straight segment is {raw:.3} um; kept within [{lo:.3}, {:.3}] um (the dictionary needs r_max ≥ {lo:.3} um and facets below a quarter of the window)",
                    w_min / 4.0
                )
            });
            (
                r,
                RMaxReport {
                    value_um: r,
                    chosen: "auto".into(),
                    segment: Some(seg),
                    note,
                },
            )
        }
    };
    let t_rmax = t0.elapsed().as_secs_f64();
    for g in &groups {
        if 4.0 * r_max > g.window() {
            return Err(MicrofacetError::FacetTooLarge {
                r_max_um: r_max,
                window_um: g.window(),
                azimuth_deg: g.beta.to_degrees(),
            });
        }
    }

    let t0 = Instant::now();
    let slices = inputs::slices(sets, &groups, k, &hz_values, bins_half, params.bandlimited)?;
    if slices
        .iter()
        .all(|s| 1.0 - s.coherent < SMOOTH_DIFFUSE_FRACTION)
    {
        return Err(MicrofacetError::TooSmooth);
    }
    let t_inputs = t0.elapsed().as_secs_f64();

    fit_slices(
        Stage1 {
            wavelength,
            groups: &groups,
            slices: &slices,
            hz_values,
            bins_half,
            r_max,
            r_report,
            n_alpha_note,
            warnings,
            t_start,
            t_rmax,
            t_inputs,
        },
        params,
    )
}

/// The azimuthal basis size the fit uses for `requested` hats and the measured directions
/// (thesis §7.1.3), with a note when it is not `requested`.
///
/// The hats sit at `α_l = 2πl/N_α`. The thesis's rule: the basis must hold the pair centred
/// at β and β + π of every measured direction β, the two that resolve `prj_β P`; a hat
/// centred at β + π/2 projects symmetrically along β and resolves nothing there. Its default
/// N_α = 2 (hats at 0 and π) serves profiles along 0° alone. With profiles along 0° and 90°
/// it is worse than unresolving: the MPSD of a surface with symmetric height statistics is
/// centrosymmetric, `P̄(u) = P̄(−u)`, and the only centrosymmetric combination of the hats at
/// 0 and π is their sum, the constant — the model is isotropic and fits one slope width to two
/// different projections (the anisotropic Gaussian of issue #12). So for N_α > 1 the size is
/// raised to the smallest even N_α ≥ `requested` with every β on a hat centre (β N_α/2π an
/// integer), at most [`params::MAX_ALPHA`]; if there is none the request stands and the note
/// says which directions are not resolved. N_α = 1 (isotropic by request) is kept.
pub fn azimuth_basis(requested: usize, groups: &[Group]) -> (usize, Option<String>) {
    if requested <= 1 {
        return (requested, None);
    }
    let on_centres = |n: usize| {
        n.is_multiple_of(2)
            && groups.iter().all(|g| {
                let x = g.beta * n as f64 / std::f64::consts::TAU;
                (x - x.round()).abs() < 1e-6
            })
    };
    if on_centres(requested) {
        return (requested, None);
    }
    let degrees = groups
        .iter()
        .map(|g| format!("{:.4}°", g.beta.to_degrees()))
        .collect::<Vec<_>>()
        .join(", ");
    match (requested..=params::MAX_ALPHA).find(|&n| on_centres(n)) {
        Some(n) => (
            n,
            Some(format!(
                "n_alpha raised from {requested} to {n}: the azimuth hats must include the pair centred at β and β + π of every profile direction ({degrees}) to resolve its anisotropy (thesis §7.1.3)"
            )),
        ),
        None => (
            requested,
            Some(format!(
                "no n_alpha up to {} puts azimuth hats at β and β + π of every profile direction ({degrees}); anisotropy along the directions off the hat centres is not resolved (thesis §7.1.3)",
                params::MAX_ALPHA
            )),
        ),
    }
}

/// What [`fit`] hands from its input stage to the dictionary and solve stages.
pub(crate) struct Stage1<'a> {
    pub wavelength: f64,
    pub groups: &'a [Group],
    pub slices: &'a [inputs::Slice],
    pub hz_values: Vec<f64>,
    /// Bins either side, n = −N..N−1.
    pub bins_half: usize,
    pub r_max: f64,
    pub r_report: RMaxReport,
    /// Why the fit's N_α (in the params it is given) differs from the one requested.
    pub n_alpha_note: Option<String>,
    pub warnings: Vec<String>,
    pub t_start: Instant,
    pub t_rmax: f64,
    pub t_inputs: f64,
}

/// Stages 2–5 of [`fit`] from the slices: dictionary, projections, regularisers, solve and
/// model. Split from [`fit`] so tests can feed exact projections (no synthesis noise).
pub(crate) fn fit_slices(stage: Stage1<'_>, params: &Params) -> Result<Fitted, MicrofacetError> {
    let Stage1 {
        wavelength,
        groups,
        slices,
        hz_values,
        bins_half,
        r_max,
        r_report,
        n_alpha_note,
        mut warnings,
        t_start,
        t_rmax,
        t_inputs,
    } = stage;
    let k = std::f64::consts::TAU / wavelength;
    let t0 = Instant::now();
    let dict = Dictionary::new(
        wavelength,
        r_max,
        params.n_shape,
        params.n_slant,
        params.n_alpha,
    );
    let (data, rhs) = fit::data_block(&dict, slices, groups, k, bins_half);
    let t_projection = t0.elapsed().as_secs_f64();

    let t0 = Instant::now();
    // The smoothness block is needed for every κs, including the κs → 0⁺ limit.
    let want_aniso = params.kappa_a > 0.0 && params.n_alpha > 1;
    // ℓ and ‖P̄‖² per fit hz, averaged over directions.
    let scales: Vec<(f64, f64)> = hz_values
        .iter()
        .map(|&hz| {
            let mine: Vec<&inputs::Slice> = slices.iter().filter(|s| s.hz == hz).collect();
            let n = mine.len() as f64;
            let ell = mine.iter().map(|s| s.correlation_um).sum::<f64>() / n;
            let energy =
                mine.iter().map(|s| s.macf_energy).sum::<f64>() / n * std::f64::consts::TAU.powi(2);
            (ell, energy.max(f64::MIN_POSITIVE))
        })
        .collect();
    let omega_max = groups
        .iter()
        .map(|g| std::f64::consts::TAU * bins_half as f64 / g.window())
        .fold(0.0, f64::max);
    let step_grid = groups
        .iter()
        .map(|g| std::f64::consts::TAU / g.window())
        .fold(f64::INFINITY, f64::min);
    let grid = fit::RegGrid {
        extent: omega_max,
        step: step_grid.max(std::f64::consts::PI / (8.0 * r_max)),
    };
    let (smooth, aniso, points) =
        fit::regulariser_blocks(&dict, &hz_values, &scales, k, &grid, want_aniso);
    let t_regulariser = t0.elapsed().as_secs_f64();

    let t0 = Instant::now();
    let col_scale: Vec<f64> = (0..data.ncols())
        .map(|j| {
            let n = data
                .col_as_slice(j)
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt();
            if n > 0.0 { 1.0 / n } else { 1.0 }
        })
        .collect();
    let system = fit::System {
        data,
        rhs,
        smooth: Some(smooth),
        aniso,
        points: Some(points),
        col_scale,
        rows_per_slice: 2 * bins_half,
    };
    let factored = fit::Factored::new(&system);
    let weight_a = params.kappa_a / fit::KAPPA_SCALE;
    let (weight_s, kappa_report) = match params.kappa_s {
        Choice::Value(v) => (
            if v == 0.0 {
                fit::KAPPA_ZERO
            } else {
                v / fit::KAPPA_SCALE
            },
            KappaReport {
                value: v,
                weight: if v == 0.0 {
                    fit::KAPPA_ZERO
                } else {
                    v / fit::KAPPA_SCALE
                },
                chosen: if v == 0.0 {
                    "given (0: the κs → 0⁺ limit)"
                } else {
                    "given"
                }
                .into(),
                sweep: None,
            },
        ),
        Choice::Auto => {
            let points = system
                .points
                .as_ref()
                .expect("the point block is always built");
            let mut sweep = fit::choose_kappa(&factored, points, &system.col_scale, weight_a);
            if sweep.window.is_none() {
                warnings.push(format!(
                    "κs sweep found no stable window (peak changes > 2 % per step); using the flattest step, κs = {:.3e}",
                    sweep.chosen * fit::KAPPA_SCALE
                ));
            }
            let weight = sweep.chosen;
            // Report on the κs scale.
            sweep
                .kappa_s
                .iter_mut()
                .for_each(|v| *v *= fit::KAPPA_SCALE);
            sweep.chosen *= fit::KAPPA_SCALE;
            if let Some(w) = &mut sweep.window {
                w.iter_mut().for_each(|v| *v *= fit::KAPPA_SCALE);
            }
            (
                weight,
                KappaReport {
                    value: sweep.chosen,
                    weight,
                    chosen: "auto".into(),
                    sweep: Some(sweep),
                },
            )
        }
    };
    let solved = factored.solve(weight_s, if want_aniso { weight_a } else { 0.0 });
    let x = if params.nonneg {
        solved.nonneg()?
    } else {
        solved.x.clone()
    };
    let coeffs: Vec<f64> = x
        .iter()
        .zip(&system.col_scale)
        .map(|(x, d)| x * d)
        .collect();
    if let Some(bad) = coeffs.iter().position(|c| !c.is_finite()) {
        return Err(MicrofacetError::Numerical {
            what: format!(
                "coefficient {bad} is not finite (condition number {:.3e}); raise --kappa-s or shrink the dictionary",
                solved.condition
            ),
        });
    }
    let condition_number = solved.condition;
    let (rank_data, condition_number_data) = factored.data_condition();
    if solved.rank < system.col_scale.len() {
        warnings.push(format!(
            "the stacked system has numerical rank {} of {} (κs = {:.3e}); the basic least-squares solution sets the undetermined coefficients to 0",
            solved.rank,
            system.col_scale.len(),
            kappa_report.value
        ));
    }
    // Residual per slice, from the unequilibrated data block.
    let nb = system.rows_per_slice;
    let residuals: Vec<ResidualReport> = slices
        .iter()
        .enumerate()
        .map(|(si, s)| {
            let (mut num, mut den) = (0.0, 0.0);
            for b in 0..nb {
                let row = si * nb + b;
                let model: f64 = (0..coeffs.len())
                    .map(|j| system.data[(row, j)] * coeffs[j])
                    .sum();
                num += (system.rhs[row] - model).powi(2);
                den += system.rhs[row].powi(2);
            }
            ResidualReport {
                hz: s.hz,
                azimuth_deg: groups[s.group].beta.to_degrees(),
                relative_residual: (num / den.max(f64::MIN_POSITIVE)).sqrt(),
                coherent_fraction: s.coherent,
                bandlimit_um: s.bandlimit_um,
                phase: s.phase,
            }
        })
        .collect();
    let t_solve = t0.elapsed().as_secs_f64();

    let coherent = CoherentCurve {
        hz: hz_values.clone(),
        c: hz_values
            .iter()
            .map(|&hz| {
                let (mut c, mut lines) = (0.0, 0usize);
                for s in slices.iter().filter(|s| s.hz == hz) {
                    c += s.coherent * groups[s.group].lines as f64;
                    lines += groups[s.group].lines;
                }
                c / lines.max(1) as f64
            })
            .collect(),
    };
    let negative = coeffs.iter().filter(|c| **c < 0.0).count();
    let model = Model::new(dict.clone(), coeffs, k);
    let report = MicrofacetReport {
        dictionary: DictionaryReport {
            elements: dict.len(),
            n_shape: params.n_shape,
            n_slant: params.n_slant,
            n_alpha: params.n_alpha,
            n_alpha_note,
            radii_um: dict.radii().to_vec(),
            slopes: dict.slopes().to_vec(),
        },
        inputs: if params.bandlimited {
            "bandlimited"
        } else {
            "raw"
        }
        .into(),
        bins: 2 * bins_half,
        fit_hz: hz_values,
        kappa_s: kappa_report,
        kappa_a: params.kappa_a,
        r_max: r_report,
        nonneg: params.nonneg,
        solver: if params.nonneg {
            "householder-qr + lawson-hanson".into()
        } else {
            "householder-qr".into()
        },
        condition_number,
        condition_number_data,
        rank: solved.rank,
        rank_data,
        residuals,
        model_sum_rule: model.sum_rule(),
        negative_coefficients: negative,
        timings: MicrofacetTimings {
            inputs_s: t_inputs,
            r_max_s: t_rmax,
            projection_s: t_projection,
            regulariser_s: t_regulariser,
            solve_s: t_solve,
            total_s: t_start.elapsed().as_secs_f64(),
        },
        facet_distribution: params
            .facet_distribution
            .then(|| model.facet_distribution()),
    };
    Ok(Fitted {
        model,
        coherent,
        report,
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::synth;

    fn gaussian_set(lines: usize, points: usize, length: f64, sigma: f64, t: f64) -> ProfileSet {
        let z = synth::gaussian_profiles(sigma, t, lines, points, length, 3);
        ProfileSet::new("g", 0.0, "b", length / points as f64, &z).unwrap()
    }

    #[test]
    fn degenerate_inputs_are_errors_not_nan() {
        let p = Params::default();
        // One profile.
        let one = gaussian_set(1, 1024, 20.0, 0.25, 1.5);
        let err = fit(&[one], 0.5, 0.7, 0.95, &p).unwrap_err();
        assert!(
            matches!(err, MicrofacetError::TooFewLines { lines: 1, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("at least 8 profiles"), "{err}");
        // Constant profiles.
        let flat = ProfileSet::new("flat", 0.0, "b", 0.02, &vec![vec![0.3; 1024]; 16]).unwrap();
        let err = fit(&[flat], 0.5, 0.7, 0.95, &p).unwrap_err();
        assert!(
            matches!(err, MicrofacetError::ConstantProfiles { .. }),
            "{err}"
        );
        // Smooth at the wavelength scale (σ = 1 nm): no facets to fit.
        let smooth = gaussian_set(32, 1024, 20.0, 0.001, 1.5);
        let err = fit(&[smooth], 0.5, 0.7, 0.95, &p).unwrap_err();
        assert!(matches!(err, MicrofacetError::TooSmooth), "{err}");
        // Tiny windows: facets larger than the window allows, then a window shorter than the
        // surface's correlation — ramps with Gaussian-quantile slopes, whose MACF
        // r(d) ≈ exp(−(q σ_s d)²/2) still decays smoothly at half the 5 um window.
        let tiny = gaussian_set(32, 128, 2.0, 0.25, 2.0);
        let err = fit(std::slice::from_ref(&tiny), 0.5, 0.7, 0.95, &p).unwrap_err();
        assert!(
            matches!(err, MicrofacetError::FacetTooLarge { .. }),
            "{err}"
        );
        let (points, dx) = (256, 5.0 / 256.0);
        let ramps: Vec<Vec<f64>> = (0..256)
            .map(|j| {
                let q = (j as f64 + 0.5) / 256.0;
                // Quantile of N(0, 1) by bisection on erf.
                let (mut lo, mut hi) = (-6.0, 6.0);
                for _ in 0..60 {
                    let mid = 0.5 * (lo + hi);
                    if 0.5 * (1.0 + libm::erf(mid / 2.0_f64.sqrt())) < q {
                        lo = mid
                    } else {
                        hi = mid
                    }
                }
                (0..points).map(|i| 0.017 * lo * i as f64 * dx).collect()
            })
            .collect();
        let ramps = ProfileSet::new("ramps", 0.0, "b", dx, &ramps).unwrap();
        let small = Params {
            r_max: Choice::Value(1.0),
            ..Params::default()
        };
        let err = fit(&[ramps], 0.5, 0.7, 0.95, &small).unwrap_err();
        assert!(
            matches!(err, MicrofacetError::WindowTooShort { .. }),
            "{err}"
        );
        assert!(err.to_string().contains("longer scans"), "{err}");
        // Parameters out of range name their field.
        let bad = Params {
            n_shape: 0,
            ..Params::default()
        };
        let err = fit(std::slice::from_ref(&tiny), 0.5, 0.7, 0.95, &bad).unwrap_err();
        assert!(err.to_string().contains("n_shape"), "{err}");
        let bad = Params {
            r_max: Choice::Value(0.3),
            ..Params::default()
        };
        assert!(
            fit(std::slice::from_ref(&tiny), 0.5, 0.7, 0.95, &bad)
                .unwrap_err()
                .to_string()
                .contains("r_max")
        );
        let bad = Params {
            kappa_s: Choice::Value(f64::NAN),
            ..Params::default()
        };
        assert!(
            fit(&[tiny], 0.5, 0.7, 0.95, &bad)
                .unwrap_err()
                .to_string()
                .contains("kappa_s")
        );
    }

    #[test]
    fn a_small_rough_fit_is_finite_and_reports_what_it_did() {
        let set = gaussian_set(64, 1024, 20.0, 0.25, 1.5);
        let p = Params {
            n_shape: 6,
            n_slant: 8,
            r_max: Choice::Value(2.0),
            facet_distribution: true,
            ..Params::default()
        };
        let f = fit(&[set], 0.5, 0.7, 0.95, &p).unwrap();
        let r = &f.report;
        assert_eq!(r.dictionary.elements, 6 * (1 + 7 * 2));
        assert_eq!(r.fit_hz.len(), 8);
        assert_eq!(r.residuals.len(), 8);
        assert!(r.condition_number.is_finite() && r.condition_number >= 1.0);
        assert!(r.residuals.iter().all(|x| x.relative_residual.is_finite()));
        assert_eq!(
            r.facet_distribution.as_ref().map(Vec::len),
            Some(r.dictionary.elements)
        );
        // The diffuse fraction of a rough surface is ~1 (|E[m]|² ≈ 0).
        assert!((r.model_sum_rule - 1.0).abs() < 0.1, "{}", r.model_sum_rule);
        for hz in [0.7, 0.8, 0.95] {
            for u in [0.0, 3.0, -7.0] {
                assert!(f.model.diffuse(hz, [u, 0.0]).is_finite());
            }
            assert!(f.coherent.at(hz).is_finite());
        }
        let json = serde_json::to_string(r).unwrap();
        assert!(json.contains("\"condition_number\"") && json.contains("\"kappa_s\""));
    }

    #[test]
    fn the_azimuth_hats_sit_at_every_profile_direction_and_its_opposite() {
        let groups = |deg: &[f64]| -> Vec<Group> {
            deg.iter()
                .map(|d| Group {
                    beta: d.to_radians(),
                    members: vec![],
                    dx: 0.1,
                    lines: 8,
                    points: 64,
                })
                .collect()
        };
        // Hats at 2πl/N_α hold β and β + π for every β exactly when N_α is even and each
        // β N_α/2π an integer: checked here against that definition, by the hat centres.
        let holds = |n: usize, deg: &[f64]| {
            let centres: Vec<f64> = (0..n).map(|l| 360.0 * l as f64 / n as f64).collect();
            deg.iter().all(|b| {
                [*b, b + 180.0].iter().all(|a| {
                    centres
                        .iter()
                        .any(|c| ((a - c).rem_euclid(360.0)).min((c - a).rem_euclid(360.0)) < 1e-9)
                })
            })
        };
        for (requested, dirs, want) in [
            (2, &[0.0][..], 2),
            (2, &[0.0, 90.0][..], 4),
            (4, &[0.0, 90.0][..], 4),
            (3, &[0.0][..], 4),
            (2, &[0.0, 45.0, 90.0][..], 8),
            (6, &[0.0, 60.0, 120.0][..], 6),
            (2, &[90.0][..], 4),
            (2, &[0.0, 30.0][..], 12),
        ] {
            let (n, note) = azimuth_basis(requested, &groups(dirs));
            assert_eq!(n, want, "{requested} hats, directions {dirs:?}");
            assert!(holds(n, dirs), "{n} hats miss {dirs:?}");
            assert!(
                (requested..n).all(|m| !holds(m, dirs)),
                "{n} is not the smallest"
            );
            assert_eq!(note.is_some(), n != requested);
            if let Some(note) = note {
                assert!(
                    note.contains("§7.1.3") && note.contains(&format!("to {n}")),
                    "{note}"
                );
            }
        }
        // Isotropic by request stays isotropic.
        assert_eq!(azimuth_basis(1, &groups(&[0.0, 90.0])), (1, None));
        // No hat grid up to MAX_ALPHA holds 0° and 17.3°: the request stands, with a note.
        let (n, note) = azimuth_basis(2, &groups(&[0.0, 17.3]));
        assert_eq!(n, 2);
        assert!(note.unwrap().contains("not resolved"));
    }

    #[test]
    fn coherent_curve_interpolates_gaussian_log_c_exactly() {
        // ln c = −a hz² for a Gaussian height distribution: exact between and beyond nodes.
        let a = 3.0;
        let hz = vec![0.6, 0.8, 1.0];
        let c: Vec<f64> = hz.iter().map(|h: &f64| (-a * h * h).exp()).collect();
        let curve = CoherentCurve { hz, c };
        for h in [0.5, 0.65, 0.9, 1.0] {
            assert!(
                (curve.at(h) / (-a * h * h).exp() - 1.0).abs() < 1e-12,
                "{h}"
            );
        }
        let zero = CoherentCurve {
            hz: vec![0.6, 1.0],
            c: vec![0.2, 0.0],
        };
        assert!((zero.at(0.8) - 0.2 * (1.0 - (0.64 - 0.36) / 0.64)).abs() < 1e-12);
    }
}
