//! Modulated autocorrelation (MACF) route, thesis ch. 8.
//!
//! Flow: per azimuth group and `hz`, the raw autocorrelation sums of every set
//! ([`super::mpsd::Mpsd1d::autocorrelation_sums`]) are pooled into the unbiased 1D MACF
//! `r(d) = Σ A(d) / Σ N (L − d)` (= IFFT(p)/dx/Λ(d) for one set, so r(0) = 1 exactly) by
//! [`pooled_macf`]; [`Plateau::estimate`] measures the tail, [`TailLevel::pooled`] pools the
//! directions' tails into one level per hz with a block-jackknife standard error (the tail
//! means with each block of lines left out, [`left_out_tail_means`]), and [`coherent_levels`]
//! decides the coherent level `c = |E[m]|²` of every hz from those levels (kept in a run from
//! the lowest hz);
//! [`bandlimit`] finds the first lag where `|r − c|` increases (§8.4.2); [`DiffuseSlice`] keeps
//! `r − c` up to there. [`Macf2d`] assembles the slices into the 2D diffuse MACF, revolving
//! `Re r` when a single azimuth was measured (isotropic surface), otherwise by one of two
//! circumferential schemes ([`Interpolation`]):
//!
//! - *linear* (thesis Eq. 8.18–8.19): values linear in angle between neighbouring rays. Inexact
//!   for anisotropic surfaces: between a short and a long slice it averages values at equal
//!   radius, which widens the short side and can go negative.
//! - *elliptic*: interpolates, across angle, the radius at which each level of the MACF
//!   magnitude is reached. Writing `ρ_λ(θ)` for the radius where `|r|/|r(0)|` first drops to
//!   λ along direction θ, elliptical level sets (any surface that is a linear stretch of an
//!   isotropic one, e.g. the anisotropic Gaussian) have `1/ρ_λ(θ)² = a cos²θ + 2b cosθ sinθ +
//!   c sin²θ` with one shape for every level λ. From two directions, each level's least
//!   anisotropic such form through both (for perpendicular directions: the ellipse with its
//!   axes along them). From three or more, one ellipse for all levels, fitted to the slices'
//!   level-averaged `ln(1/ρ²)` (through the three, or least squares for more), and at θ the
//!   level radii of the two bracketing slices carried to θ along it and blended linearly in
//!   angle: exact for ellipses, still interpolating the slices otherwise, and free of the
//!   noise amplification that per-level forms through three noisy radii have along a long
//!   axis between directions. Where the data admit no positive form (directions nearly
//!   parallel with very different slices) the level radius is linear in angle instead (two
//!   directions; with more, the linear scheme runs and the reason says why). For
//!   two directions, levels below the one where the first slice reaches its bandlimit (set
//!   where noise began, not by the surface) keep the angular shape of that last informed
//!   level, scaled by the neighbouring slices' own growth in radius. The
//!   complex value at a level is the angle-linear blend of the two neighbouring rays' values
//!   at that same level, so every measured slice is reproduced and real slices stay real.
//!   It needs slice magnitudes that do not increase with lag, which the default bandlimit
//!   guarantees; otherwise the linear scheme runs.
//!
//! Lags in samples inside, um at the interfaces; angles in rad.

use num_complex::Complex64;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Pools raw autocorrelation sums of several sets sharing a sample spacing into the unbiased
/// MACF. Each part is `(sums A(d), lines N, points L, reversed)`; a reversed set (azimuth β + π)
/// contributes `conj A`, its lines running the other way. Lags up to the shortest part.
pub fn pooled_macf(parts: &[(&[Complex64], usize, usize, bool)]) -> Vec<Complex64> {
    let len = parts.iter().map(|p| p.0.len()).min().unwrap_or(0);
    (0..len)
        .map(|d| {
            let mut num = Complex64::new(0.0, 0.0);
            let mut den = 0.0;
            for &(sums, lines, points, reversed) in parts {
                num += if reversed { sums[d].conj() } else { sums[d] };
                den += (lines * (points - d)) as f64;
            }
            num / den
        })
        .collect()
}

/// The coherent plateau `c = |E[m]|²` of a MACF, estimated as the mean of `Re r` over lags well
/// beyond its decay (thesis §8.4; PHYSICS.md §4). Kept only if it stands above the standard
/// error of that mean (the tail's scatter over √(independent tail values), the tail's own
/// correlation counted), so rough surfaces, whose tail is noise around 0, get c = 0, and if the
/// tail is flat. Comparing with the scatter of single lags instead rejected real plateaus of
/// c ≈ e^{−6} on a few hundred 40-um lines (the mean of ~200 lags is ~4× surer than one lag).
/// That is the verdict on this one MACF alone, with the standard error it can give by itself;
/// the routes pool the directions with a block jackknife of the tail mean where the lines form
/// enough blocks ([`TailLevel::pooled`]), test the hz of a request in order
/// ([`coherent_levels`]), and use `c` as that decision set it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plateau {
    /// Accepted plateau (0 if not detected).
    pub c: f64,
    /// Mean of `Re r` over the tail lags, the scatter about a fitted line, and that line's
    /// change across the tail.
    pub tail_mean: f64,
    pub tail_std: f64,
    pub tail_drift: f64,
    /// Standard error of `tail_mean` from this MACF alone: `tail_std · √(τ / n)` over the n
    /// tail lags, τ their integrated autocorrelation (lags) from the residuals about the line.
    /// Too small by ~1.7× on the ~20-effective-value tails of rough surfaces (τ from strongly
    /// correlated lags is biased low, and the residuals about a fitted line understate the
    /// scatter of the mean): the fallback of [`TailLevel::pooled`] when the lines form too few
    /// blocks for the jackknife.
    pub tail_se: f64,
    /// Whether the tail is flat: its drift within 10 % of its mean or within its noise.
    pub flat: bool,
    /// Tail lags used, [from, to) in samples.
    pub tail: (usize, usize),
}

/// A plateau counts only if its mean exceeds this many standard errors of the tail mean.
pub const PLATEAU_SIGMAS: f64 = 3.0;
/// ... and if it changes by less than this fraction of itself across the tail (a MACF still
/// decaying slowly there is not a plateau: the window is too short for it).
const PLATEAU_MAX_DRIFT: f64 = 0.1;
/// A drift within this many tail standard deviations is indistinguishable from noise.
const PLATEAU_DRIFT_SIGMAS: f64 = 4.0;

impl Plateau {
    /// From an unbiased MACF over lags 0..L (only lags up to L/2 are used: beyond, too few
    /// pairs). The tail starts at twice the plain bandlimit (where |r| first increases), at
    /// least L/8 and at most L/4, and ends at L/2.
    pub fn estimate(r: &[Complex64]) -> Plateau {
        let half = r.len() / 2;
        let plain = bandlimit_search(r, 0.0, half).unwrap_or(half);
        let from = (2 * plain).max(r.len() / 8).min(r.len() / 4).max(1);
        let to = half.max(from + 1).min(r.len());
        let tail = &r[from..to];
        let n = tail.len() as f64;
        let mean = tail.iter().map(|v| v.re).sum::<f64>() / n;
        // Least-squares line through the tail: a true plateau is flat, a slow decay is not.
        let xm = (n - 1.0) / 2.0;
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for (i, v) in tail.iter().enumerate() {
            let x = i as f64 - xm;
            sxy += x * (v.re - mean);
            sxx += x * x;
        }
        let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
        let drift = slope * (n - 1.0);
        let var = tail
            .iter()
            .enumerate()
            .map(|(i, v)| (v.re - mean - slope * (i as f64 - xm)).powi(2))
            .sum::<f64>()
            / n;
        let std = var.sqrt();
        let residual = |i: usize| tail[i].re - mean - slope * (i as f64 - xm);
        let se = std * (integrated_autocorrelation(tail.len(), var, residual) / n).sqrt();
        // Noise alone tilts the fitted line too; only a drift well above the scatter counts.
        let flat =
            drift.abs() <= PLATEAU_MAX_DRIFT * mean || drift.abs() <= PLATEAU_DRIFT_SIGMAS * std;
        let c = if mean > 0.0 && mean > PLATEAU_SIGMAS * se && flat {
            mean.min(1.0)
        } else {
            0.0
        };
        Plateau {
            c,
            tail_mean: mean,
            tail_std: std,
            tail_drift: drift,
            tail_se: se,
            flat,
            tail: (from, to),
        }
    }
}

/// Integrated autocorrelation `τ = 1 + 2 Σ_{j≥1} ρ(j)` (in samples, within [1, n]) of the `n`
/// values `x(i)` of mean 0 and variance `var`, summed in adjacent pairs while a pair stays
/// positive (Geyer's initial positive sequence): the factor by which correlation inflates the
/// variance of their mean over `var / n`.
fn integrated_autocorrelation(n: usize, var: f64, x: impl Fn(usize) -> f64) -> f64 {
    if n < 4 || var <= 0.0 {
        return 1.0;
    }
    let rho = |j: usize| (0..n - j).map(|i| x(i) * x(i + j)).sum::<f64>() / (n as f64 * var);
    let mut tau = 1.0;
    let mut j = 1;
    while j + 1 < n / 2 {
        let pair = rho(j) + rho(j + 1);
        if pair <= 0.0 {
            break;
        }
        tau += 2.0 * pair;
        j += 2;
    }
    tau.clamp(1.0, n as f64)
}

/// One set's autocorrelation sums over a tail's lags, for [`left_out_tail_means`]: `total[i]`
/// is the raw sum `A(from + i)` over all its lines ([`super::mpsd::block_sums`]), `blocks` the
/// same sums of each block of its lines (contiguous line ranges, summing to `total`) with the
/// block's line count; `lines` N and `points` L as in [`pooled_macf`]. Only the real parts
/// count, the same for a set measured reversed (its sums enter conjugated).
#[derive(Clone, Debug, PartialEq)]
pub struct TailSums {
    pub total: Vec<Complex64>,
    pub lines: usize,
    pub points: usize,
    pub blocks: Vec<(Vec<Complex64>, usize)>,
}

/// The tail mean of one direction's pooled MACF (the sets sharing its lags, `sets`) with each
/// block of lines left out in turn, in the order of the sets and their blocks: the mean of
/// `Re r₍₋b₎(d)` over the lags `from..from + n` (n the length of the sums), where
/// `r₍₋b₎(d) = (Σ A(d) − A_b(d)) / (Σ N (L − d) − n_b (L_b − d))` is the unbiased MACF of
/// [`pooled_macf`] without block b's lines. The tail mean is linear in the sums, so each
/// replicate costs one pass over the tail lags, no transform. Unitless, as `r`. A block holding
/// every line of the direction leaves nothing to average and is skipped.
pub fn left_out_tail_means(from: usize, sets: &[TailSums]) -> Vec<f64> {
    let n = sets.iter().map(|s| s.total.len()).min().unwrap_or(0);
    let den = |d: usize| -> f64 {
        sets.iter()
            .map(|s| (s.lines * s.points.saturating_sub(d)) as f64)
            .sum()
    };
    let num: Vec<f64> = (0..n)
        .map(|i| sets.iter().map(|s| s.total[i].re).sum())
        .collect();
    let dens: Vec<f64> = (0..n).map(|i| den(from + i)).collect();
    let mut out = Vec::new();
    for s in sets {
        for (sums, lines) in &s.blocks {
            let mut total = 0.0;
            let mut usable = n > 0;
            for (i, ((num, den), sum)) in num.iter().zip(&dens).zip(sums).enumerate() {
                let d = den - (lines * s.points.saturating_sub(from + i)) as f64;
                if d <= 0.0 {
                    usable = false;
                    break;
                }
                total += (num - sum.re) / d;
            }
            if usable {
                out.push(total / n as f64);
            }
        }
    }
    out
}

/// One profile direction's share of an hz's tail level ([`TailLevel::pooled`]): its tail, its
/// line count, and its tail mean with each block of its lines left out in turn
/// ([`left_out_tail_means`]; empty when its lines were not split into blocks).
#[derive(Clone, Debug, PartialEq)]
pub struct DirectionTail {
    pub plateau: Plateau,
    pub lines: usize,
    pub left_out: Vec<f64>,
}

/// Fewest blocks of lines, over the flat directions of an hz (at least 2 in each), for the
/// jackknife standard error of [`TailLevel::pooled`]; with fewer the standard error is that of
/// [`Plateau::tail_se`]. With B blocks the jackknife variance has ~B − 1 degrees of freedom:
/// at 7 the standard error itself scatters by ~27 %, and the pipeline's default of 16 blocks
/// (`accuracy.error_blocks`) gives 15.
pub const MIN_JACKKNIFE_BLOCKS: usize = 8;

/// One hz's tail level pooled over the profile directions: the line-weighted mean of the
/// directions' flat tail means and its standard error, `√Σ w² se²` over `Σ w` (the directions'
/// lines being independent). Unitless, as `r`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TailLevel {
    pub mean: f64,
    pub se: f64,
    /// Blocks of lines behind `se` (the jackknife), or 0 where too few blocks left it to the
    /// tails' own standard errors ([`Plateau::tail_se`]).
    pub blocks: usize,
    /// The tails' own standard errors pooled the same way, whatever the blocks: smaller than
    /// `se` on rough surfaces (~1.7×), a liberal bar for the error estimate's screen of
    /// plateaus that may be there (`predict::error`).
    pub se_tau: f64,
}

impl TailLevel {
    /// From every direction's tail at one hz; `None` when no tail is flat (a MACF still
    /// decaying across its tail says nothing about its plateau).
    ///
    /// Each direction's standard error is the delete-one-block jackknife of its tail mean over
    /// contiguous blocks of its lines, `se² = (B − 1)/B Σ_b (m₍₋b₎ − m̄)²` over its B
    /// left-out tail means m₍₋b₎ (blocks of nearly equal size, as the pipeline lays them out):
    /// calibrated by construction, since the lines, not the strongly correlated lags of one
    /// tail, are the independent units, and correlation between neighbouring lines of one map
    /// stays inside a block. The τ-based [`Plateau::tail_se`] it replaces measured ~1.7× too
    /// small on rough surfaces (issue #12), which made the nominal 0.13 % test at 3 standard
    /// errors a ~4 % one. When the flat directions hold fewer than [`MIN_JACKKNIFE_BLOCKS`]
    /// blocks in all, or one of them fewer than 2, every direction's `tail_se` is used instead.
    pub fn pooled(tails: &[DirectionTail]) -> Option<TailLevel> {
        let flat: Vec<&DirectionTail> = tails.iter().filter(|t| t.plateau.flat).collect();
        let weight: f64 = flat.iter().map(|t| t.lines as f64).sum();
        if weight <= 0.0 {
            return None;
        }
        let mean = flat
            .iter()
            .map(|t| t.lines as f64 * t.plateau.tail_mean)
            .sum::<f64>()
            / weight;
        let blocks: usize = flat.iter().map(|t| t.left_out.len()).sum();
        let jackknife =
            blocks >= MIN_JACKKNIFE_BLOCKS && flat.iter().all(|t| t.left_out.len() >= 2);
        let var_tau: f64 = flat
            .iter()
            .map(|t| (t.lines as f64 * t.plateau.tail_se).powi(2))
            .sum();
        let var: f64 = if jackknife {
            flat.iter()
                .map(|t| (t.lines as f64).powi(2) * jackknife_variance(&t.left_out))
                .sum()
        } else {
            var_tau
        };
        Some(TailLevel {
            mean,
            se: var.sqrt() / weight,
            blocks: if jackknife { blocks } else { 0 },
            se_tau: var_tau.sqrt() / weight,
        })
    }
}

/// Delete-one-block jackknife variance `(B − 1)/B Σ_b (θ_b − θ̄)²` of the B replicates θ_b.
fn jackknife_variance(replicates: &[f64]) -> f64 {
    let b = replicates.len() as f64;
    let mean = replicates.iter().sum::<f64>() / b;
    (b - 1.0) / b * replicates.iter().map(|t| (t - mean).powi(2)).sum::<f64>()
}

/// The coherent fraction `c(hz) = |E[m]|²` of every hz, `m = e^{−2ik hz z}` (thesis Eq. 3.23;
/// PHYSICS.md §4), from each hz's pooled tail level (`levels[i]` at `hz[i]`): the one decision
/// both routes take. One level per hz for every profile direction, since E[m] does not depend
/// on it (deciding per direction kept the plateau along x and dropped it along y when it sat
/// near the threshold, issue #12). A level is kept if it stands [`PLATEAU_SIGMAS`] standard
/// errors above 0 *and* every lower hz with a flat tail kept its own ([`run_from_lowest_hz`]).
///
/// Why the run: a request tests the plateau at every one of its distinct hz (141 for a
/// 0.5° sweep), and on a rough surface every one of those hypotheses "c = 0" is true. Tested
/// one by one at 3 standard errors, a few nearly independent stretches of hz (tails at hz
/// further apart than ~1/(2kσ) share little) each get a chance to pass by noise, and the
/// standard error of a ~15-effective-sample tail is itself uncertain; a g ≈ 60 Gaussian kept a
/// spurious plateau in one of 12 realizations that way (63 % NRMSE). But c(hz) is the squared
/// modulus of the heights' characteristic function at q = 2k hz, e^{−(2kσ hz)²} = e^{−g} for
/// Gaussian heights: it falls with hz, so the hypotheses come in a natural order, most
/// likely false (a real plateau) first. Testing them in that order, each at the single-test
/// level, and stopping at the first one not passed is the fixed-sequence procedure (Maurer,
/// Hothorn & Lehmacher 1995): a false plateau anywhere needs the first true "c = 0" in the
/// order to pass, so the chance of any over the whole request stays that of one test (no
/// Bonferroni division by the number of hz, which would raise 3 to ~3.8 standard errors for
/// 141 hz and lose the weak real plateaus of issue #12). A surface whose c is not monotone
/// in hz (a two-level grating's |cos(qa)|²) loses its plateaus past the first zero of c; the
/// `coherent_term` error part counts what that leaves out.
pub fn coherent_levels(hz: &[f64], levels: &[Option<TailLevel>]) -> Vec<f64> {
    run_from_lowest_hz(hz, levels, PLATEAU_SIGMAS)
}

/// The tail means (clamped to 1) of the hz, taken in increasing hz, whose pooled level stands
/// `sigmas` standard errors above 0, up to the first hz with a flat tail whose level does not;
/// 0 there and at every higher hz, and at hz without a flat tail (which neither pass nor stop
/// the run). `hz[i]` belongs to `levels[i]`; any order.
pub fn run_from_lowest_hz(hz: &[f64], levels: &[Option<TailLevel>], sigmas: f64) -> Vec<f64> {
    let mut order: Vec<usize> = (0..hz.len().min(levels.len())).collect();
    order.sort_by(|&a, &b| hz[a].total_cmp(&hz[b]));
    let mut out = vec![0.0; hz.len()];
    for i in order {
        let Some(l) = levels[i] else { continue };
        if l.mean > 0.0 && l.mean > sigmas * l.se {
            out[i] = l.mean.min(1.0);
        } else {
            break;
        }
    }
    out
}

/// First lag `d ≥ 1` below `limit` with `|r(d) − c| > |r(d−1) − c|`, if any.
fn bandlimit_search(r: &[Complex64], c: f64, limit: usize) -> Option<usize> {
    let limit = limit.min(r.len());
    (1..limit).find(|&d| (r[d] - c).norm() > (r[d - 1] - c).norm())
}

/// Default bandlimit (§8.4.2) of `r − c`: the first lag (samples) where its magnitude increases,
/// searched up to half the lags; `None` if it keeps decreasing that far (window too short).
pub fn bandlimit(r: &[Complex64], c: f64) -> Option<usize> {
    bandlimit_search(r, c, r.len() / 2 + 1)
}

/// One measured radial slice of the diffuse MACF: `r(d) − c` for lags `0..cut`, tapering
/// linearly to zero at lag `cut` (the bandlimit), zero beyond.
#[derive(Clone, Debug, PartialEq)]
pub struct DiffuseSlice {
    /// Profile direction β in [0, π), rad.
    pub azimuth: f64,
    /// Lag spacing, um.
    pub dx: f64,
    /// Samples at lags 0, dx, …, (cut−1)·dx, then a final 0 at cut·dx.
    values: Vec<Complex64>,
}

impl DiffuseSlice {
    /// Keeps `r(d) − c` for `d < cut`.
    ///
    /// # Panics
    /// If `cut` is 0 or exceeds `r.len()`.
    pub fn new(azimuth: f64, dx: f64, r: &[Complex64], c: f64, cut: usize) -> Self {
        assert!(
            cut >= 1 && cut <= r.len(),
            "bandlimit {cut} outside 1..={}",
            r.len()
        );
        let mut values: Vec<Complex64> = r[..cut].iter().map(|v| v - c).collect();
        values.push(Complex64::new(0.0, 0.0));
        DiffuseSlice {
            azimuth,
            dx,
            values,
        }
    }
    /// Support radius (the bandlimit), um.
    pub fn radius(&self) -> f64 {
        (self.values.len() - 1) as f64 * self.dx
    }
    /// Piecewise-linear interpolant at lag `rho ≥ 0` (um).
    #[inline]
    pub fn eval(&self, rho: f64) -> Complex64 {
        let x = rho / self.dx;
        let i = x as usize;
        if i + 1 >= self.values.len() {
            return Complex64::new(0.0, 0.0);
        }
        let f = x - i as f64;
        self.values[i] * (1.0 - f) + self.values[i + 1] * f
    }
    /// The retained samples (lag 0 first).
    pub fn values(&self) -> &[Complex64] {
        &self.values[..self.values.len() - 1]
    }
}

/// How the 2D MACF is interpolated between measured profile directions (module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    /// Values linear in angle between neighbouring rays (thesis Eq. 8.18–8.19).
    Linear,
    /// Level radii interpolated as quadratic forms: exact for elliptical anisotropy.
    Elliptic,
    /// Elliptic when the slices admit it, linear otherwise; the choice is reported.
    #[default]
    Auto,
}

/// The scheme a [`Macf2d`] actually uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Scheme {
    /// One measured direction: `Re r` revolved.
    Isotropic,
    Linear,
    Elliptic,
}

impl Scheme {
    pub fn name(self) -> &'static str {
        match self {
            Scheme::Isotropic => "isotropic",
            Scheme::Linear => "linear",
            Scheme::Elliptic => "elliptic",
        }
    }
}

/// Angles of the radius table over [0, π) besides the measured directions themselves: the
/// level radii are smooth in angle, and linear interpolation between 256 angles errs by
/// ~(π/256)²/8 · (ε² − 1) relative to the radius for an ε:1 ellipse (3e-4 at 4:1).
const TABLE_ANGLES: usize = 256;
/// Most magnitude levels kept: the union of every slice's sample magnitudes, thinned evenly
/// beyond this (each slice is reproduced exactly while its samples are all levels).
const MAX_LEVELS: usize = 2048;
/// Share of (angle, level) cells whose quadratic form may fail to be positive before `auto`
/// concludes that the slices contradict elliptical level sets.
const AUTO_MAX_NON_POSITIVE: f64 = 0.01;
/// A level radius from the quadratic form beyond this multiple of the widest measured one is
/// not trusted (the radius is linear in angle there instead).
const MAX_FORM_REACH: f64 = 8.0;
/// Levels below this fraction of r(0) are left out of the diagnostics.
const DIAGNOSTIC_LEVEL: f64 = 0.01;

/// The level-set representation of the elliptic scheme.
#[derive(Clone, Debug)]
struct LevelSets {
    /// Number of levels L: normalised magnitudes λ_0 = 1 > λ_1 > … > λ_{L−1} = 0.
    levels: usize,
    /// Table angles in [0, π), increasing; the row for angle i holds `radius(θ_i, λ_j)`.
    angles: Vec<f64>,
    /// `[i * L + j]`: radius (um) at which level j is reached along θ_i, non-decreasing in j.
    radii: Vec<f32>,
    /// `[k * L + j]`: slice k's complex value at its own level-j radius.
    values: Vec<Complex64>,
    /// (angle, level) cells where no admissible quadratic form existed (not positive, or
    /// reaching beyond [`MAX_FORM_REACH`]; radius linear in angle there).
    non_positive: usize,
    /// Largest relative amount by which a level radius fell below the previous level's and was
    /// raised to it (level sets must nest).
    nesting: f64,
    /// Levels at or above [`DIAGNOSTIC_LEVEL`] (the ones `non_positive` and `nesting` watch).
    significant_levels: usize,
    /// With three or more directions: the common ellipse, described for the report.
    shape: Option<String>,
}

/// Weights `w_k` with `1/ρ(θ)² = Σ w_k / ρ_k²` for two directions `betas` (sorted, in [0, π),
/// distinct) at θ: the least anisotropic quadratic form through both (module docs).
fn form_weights(betas: &[f64], theta: f64) -> [(usize, f64); 2] {
    let delta = betas[1] - betas[0];
    let d = ((2.0 * (theta - betas[0])).cos() - (2.0 * (theta - betas[1])).cos())
        / (4.0 * delta.sin().powi(2));
    [(0, 0.5 + d), (1, 0.5 - d)]
}

/// Non-increasing magnitudes of a slice relative to lag 0 (`None` if they increase anywhere
/// by more than rounding, or lag 0 is zero).
fn normalised_magnitudes(slice: &DiffuseSlice) -> Option<Vec<f64>> {
    let m0 = slice.values[0].norm();
    if m0.is_nan() || m0 <= 1e-12 {
        return None;
    }
    let mut out = Vec::with_capacity(slice.values.len());
    let mut prev = f64::INFINITY;
    for v in &slice.values {
        let m = v.norm() / m0;
        if m > prev + 1e-9 {
            return None;
        }
        prev = prev.min(m);
        out.push(prev.min(1.0));
    }
    Some(out)
}

/// Exponent p of `1 − μ(d) ∝ d^p` over the first lag, from the first two lags (p = 2 for a
/// differentiable surface, 1 at an exponential ACF's cusp), clamped to [1, 2].
fn origin_exponent(mu: &[f64]) -> f64 {
    if mu.len() < 3 {
        return 1.0;
    }
    let (d1, d2) = (1.0 - mu[1], 1.0 - mu[2]);
    if d1 > 0.0 && d2 > d1 {
        (d2 / d1).log2().clamp(1.0, 2.0)
    } else {
        1.0
    }
}

/// Where the non-increasing magnitude `mu` (`mu[0] = 1`, last 0, spacing `dx`) first reaches
/// `level`: (radius in um, sample index m, fraction f of the way from sample m − 1 to m in
/// level). Between samples the radius is linear in level, except over the first lag, where it
/// follows `1 − μ ∝ d^p` (`p` from [`origin_exponent`]): there a straight line would make the
/// level radii of a smooth surface scale like the square of the quadratic form, not like it.
/// `*cursor` starts the search (levels come in decreasing order).
fn level_position(
    mu: &[f64],
    dx: f64,
    p: f64,
    level: f64,
    cursor: &mut usize,
) -> (f64, usize, f64) {
    let mut m = (*cursor).max(1);
    while m < mu.len() - 1 && mu[m] > level {
        m += 1;
    }
    *cursor = m;
    let (a, b) = (mu[m - 1], mu[m]);
    let f = if a > b {
        ((a - level) / (a - b)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let radius = if m == 1 {
        dx * f.powf(1.0 / p)
    } else {
        dx * ((m - 1) as f64 + f)
    };
    (radius, m, f)
}

/// Bracketing slices of θ ∈ [0, π) among the sorted directions `betas` (wrapping past π):
/// (slice index below, slice index above, fraction of the way between them in angle).
fn bracket(betas: &[f64], order: &[usize], theta: f64) -> (usize, usize, f64) {
    let lo = betas
        .iter()
        .rposition(|&b| b <= theta)
        .unwrap_or(betas.len() - 1);
    let hi = (lo + 1) % betas.len();
    let b_lo = if betas[lo] <= theta {
        betas[lo]
    } else {
        betas[lo] - PI
    };
    let mut b_hi = betas[hi];
    if b_hi <= b_lo {
        b_hi += PI;
    }
    (order[lo], order[hi], (theta - b_lo) / (b_hi - b_lo))
}

/// Levels whose radii define the common ellipse: those every slice resolves well (not the
/// first lag's, not the noisy tail's).
const SHAPE_LEVELS: (f64, f64) = (0.1, 0.9);

/// The ellipse common to all levels, `Q(θ) = A + B cos 2θ + C sin 2θ` ∝ `1/ρ_λ(θ)²` (um⁻²
/// up to a level-dependent factor), fitted to the slices' level-averaged shape.
struct Shape {
    a: f64,
    b: f64,
    c: f64,
    directions: usize,
    /// RMS of `Q̂_k / Q(β_k) − 1` over the slices (0 for three: the fit interpolates).
    residual: f64,
}

impl Shape {
    fn q(&self, theta: f64) -> f64 {
        let (s, c) = (2.0 * theta).sin_cos();
        self.a + self.b * c + self.c * s
    }

    /// Axis ratio and long-axis direction (degrees in [0, 180)), for the report.
    fn describe(&self) -> String {
        let amp = self.b.hypot(self.c);
        let ratio = ((self.a + amp) / (self.a - amp)).sqrt();
        // Q is largest (radius shortest) at θ0; the long axis is 90° from it.
        let long = (0.5 * self.c.atan2(self.b) + std::f64::consts::FRAC_PI_2).rem_euclid(PI);
        let fit = if self.directions == 3 {
            "3 directions fix one ellipse for all levels".to_string()
        } else {
            format!(
                "{} directions: least-squares ellipse for all levels (shape residual {:.1} %)",
                self.directions,
                100.0 * self.residual
            )
        };
        format!(
            "{fit}, axes {ratio:.2}:1 with the long one at {:.1}°; level radii carried along it from the bracketing slices",
            long.to_degrees()
        )
    }
}

/// For elliptical level sets `ρ_kλ = h(λ)/√Q(β_k)` with one Q for every level λ, so the
/// level-averaged `ln(1/ρ_kλ²)` of slice k is `ln Q(β_k)` plus a constant. The average runs
/// over the [`SHAPE_LEVELS`] (weighted by their spacing, i.e. an integral over λ), which makes
/// the shape insensitive to the noise of any one level; fitting each level's ellipse through
/// three noisy radii instead amplifies that noise several times along a long axis between
/// directions. Three directions: Q through the three `Q̂_k`; four or more: least squares.
fn common_shape(
    slices: &[DiffuseSlice],
    order: &[usize],
    levels: &[f64],
    slice_radii: &[f64],
    j_tail: usize,
) -> Result<Shape, String> {
    let l = levels.len();
    let in_range = |j: usize| (SHAPE_LEVELS.0..=SHAPE_LEVELS.1).contains(&levels[j]);
    let mut chosen: Vec<usize> = (1..=j_tail).filter(|&j| in_range(j)).collect();
    if chosen.is_empty() {
        chosen = (1..=j_tail).collect();
    }
    let mut q_hat = Vec::with_capacity(order.len());
    for &k in order {
        let (mut sum, mut wsum) = (0.0, 0.0);
        for &j in &chosen {
            let r = slice_radii[k * l + j];
            let w = 0.5 * (levels[j - 1] - levels[(j + 1).min(l - 1)]);
            if r > 0.0 && w > 0.0 {
                sum += w * (-2.0 * r.ln());
                wsum += w;
            }
        }
        if wsum <= 0.0 {
            return Err(format!(
                "the MACF along {:.1}° resolves none of its levels",
                slices[k].azimuth.to_degrees()
            ));
        }
        q_hat.push((slices[k].azimuth, (sum / wsum).exp()));
    }
    // Least squares for (A, B, C) by the normal equations (exact through three directions).
    let mut m = [[0.0_f64; 4]; 3];
    for &(beta, q) in &q_hat {
        let (s, c) = (2.0 * beta).sin_cos();
        let row = [1.0, c, s];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += row[i] * row[j];
            }
            m[i][3] += row[i] * q;
        }
    }
    let solved = solve3(m).ok_or_else(|| {
        "the profile directions do not fix an ellipse (nearly parallel)".to_string()
    })?;
    let shape = Shape {
        a: solved[0],
        b: solved[1],
        c: solved[2],
        directions: order.len(),
        residual: 0.0,
    };
    let amp = shape.b.hypot(shape.c);
    let (q_min, q_max) = (shape.a - amp, shape.a + amp);
    if q_min.is_nan() || q_min <= 0.0 || q_max / q_min > MAX_FORM_REACH * MAX_FORM_REACH {
        return Err(format!(
            "no ellipse fits the slices' shapes (its axis ratio would be {})",
            if q_min > 0.0 {
                format!("{:.1}:1", (q_max / q_min).sqrt())
            } else {
                "unbounded".to_string()
            }
        ));
    }
    let residual = (q_hat
        .iter()
        .map(|&(beta, q)| (q / shape.q(beta) - 1.0).powi(2))
        .sum::<f64>()
        / q_hat.len() as f64)
        .sqrt();
    Ok(Shape { residual, ..shape })
}

/// Gaussian elimination with partial pivoting of a 3×3 system `[A | b]`; `None` if singular.
fn solve3(mut m: [[f64; 4]; 3]) -> Option<[f64; 3]> {
    let scale = m
        .iter()
        .flat_map(|r| r[..3].iter())
        .fold(0.0_f64, |a, v| a.max(v.abs()));
    for col in 0..3 {
        let pivot = (col..3).max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))?;
        if m[pivot][col].is_nan() || m[pivot][col].abs() <= 1e-9 * scale {
            return None;
        }
        m.swap(col, pivot);
        for r in col + 1..3 {
            let f = m[r][col] / m[col][col];
            let pivot_row = m[col];
            for (x, p) in m[r][col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= f * p;
            }
        }
    }
    let mut x = [0.0; 3];
    for r in (0..3).rev() {
        let s: f64 = (r + 1..3).map(|c| m[r][c] * x[c]).sum();
        x[r] = (m[r][3] - s) / m[r][r];
    }
    Some(x)
}

impl LevelSets {
    /// Builds the level sets of `slices` (distinct azimuths in [0, π), at least two), or says
    /// why the elliptic scheme cannot represent them.
    fn build(slices: &[DiffuseSlice]) -> Result<LevelSets, String> {
        let mut mus = Vec::with_capacity(slices.len());
        for s in slices {
            match normalised_magnitudes(s) {
                Some(mu) => mus.push(mu),
                None => {
                    return Err(format!(
                        "the MACF magnitude along {:.1}° is zero at lag 0 or increases with lag, so its level sets are undefined",
                        s.azimuth.to_degrees()
                    ));
                }
            }
        }
        let mut levels: Vec<f64> = mus.iter().flatten().copied().collect();
        levels.push(1.0);
        levels.push(0.0);
        levels.sort_by(|a, b| b.total_cmp(a));
        levels.dedup_by(|a, b| (*a - *b).abs() <= 1e-12);
        if levels.len() > MAX_LEVELS {
            // Keep levels at least 1/MAX_LEVELS apart (and 0): a slice sample between kept
            // levels is then reproduced within that fraction of r(0), wherever it lies.
            let step = 1.0 / MAX_LEVELS as f64;
            let mut kept = vec![1.0];
            for &v in &levels[1..] {
                if kept[kept.len() - 1] - v >= step {
                    kept.push(v);
                }
            }
            if kept[kept.len() - 1] > 0.0 {
                kept.push(0.0);
            }
            levels = kept;
        }
        let l = levels.len();

        // Per slice: the radius of every level and the slice's value there.
        let mut slice_radii = vec![0.0; slices.len() * l];
        let mut values = vec![Complex64::new(0.0, 0.0); slices.len() * l];
        for (k, (s, mu)) in slices.iter().zip(&mus).enumerate() {
            let p = origin_exponent(mu);
            let mut cursor = 1;
            values[k * l] = s.values[0];
            for (j, &level) in levels.iter().enumerate().skip(1) {
                let (r, m, f) = level_position(mu, s.dx, p, level, &mut cursor);
                slice_radii[k * l + j] = r;
                // The value where the level is reached: linear in level between the samples
                // (for a real slice exactly λ·r(0); complex values blend the same way).
                values[k * l + j] = s.values[m - 1] * (1.0 - f) + s.values[m] * f;
            }
        }
        // Largest level radius any slice has, per level: a quadratic form reaching far beyond
        // it is extrapolating wildly (with exact elliptic slices it stays within ~√(0.75 +
        // ε²/4) of it for an ε:1 ellipse and directions 60° apart).
        let widest: Vec<f64> = (0..l)
            .map(|j| {
                (0..slices.len())
                    .map(|k| slice_radii[k * l + j])
                    .fold(0.0, f64::max)
            })
            .collect();

        // Sorted directions (the slices are at distinct azimuths, in any order).
        let mut order: Vec<usize> = (0..slices.len()).collect();
        order.sort_by(|&a, &b| slices[a].azimuth.total_cmp(&slices[b].azimuth));
        let betas: Vec<f64> = order.iter().map(|&i| slices[i].azimuth).collect();
        let mut angles: Vec<f64> = (0..TABLE_ANGLES)
            .map(|i| i as f64 * PI / TABLE_ANGLES as f64)
            .chain(betas.iter().copied())
            .collect();
        angles.sort_by(f64::total_cmp);
        angles.dedup_by(|a, b| (*a - *b).abs() <= 1e-12);

        // Below the level where the first slice reaches its last sample before the bandlimit
        // taper, that slice says nothing about the surface (its bandlimit lies where noise
        // began): the forms stop there, at j_tail, and further out each angle scales its
        // j_tail radius by the slices' own tail growth ρ_k(λ)/ρ_k(λ_tail), linear in angle.
        let tail_level = mus
            .iter()
            .map(|mu| mu[mu.len().saturating_sub(2)])
            .fold(0.0, f64::max);
        let j_tail = levels
            .iter()
            .rposition(|&v| v >= tail_level)
            .unwrap_or(0)
            .max(1)
            .min(l - 1);
        let mut radii = vec![0.0_f32; angles.len() * l];
        let (mut non_positive, mut nesting) = (0usize, 0.0_f64);
        let mut shape = None;
        if betas.len() >= 3 {
            // One ellipse for all levels (see `common_shape`): the level radii of the two
            // bracketing slices, each carried to θ along it, blended linearly in angle.
            let fit = common_shape(slices, &order, &levels, &slice_radii, j_tail)?;
            for (i, &theta) in angles.iter().enumerate() {
                let (fa, fb, fw) = bracket(&betas, &order, theta);
                let q = fit.q(theta);
                let (ca, cb) = (
                    (1.0 - fw) * (fit.q(slices[fa].azimuth) / q).sqrt(),
                    fw * (fit.q(slices[fb].azimuth) / q).sqrt(),
                );
                let row = &mut radii[i * l..(i + 1) * l];
                for j in 1..l {
                    row[j] = (ca * slice_radii[fa * l + j] + cb * slice_radii[fb * l + j]) as f32;
                }
            }
            shape = Some(fit.describe());
        }
        // Two directions: each level's own least anisotropic form.
        let per_level = if shape.is_none() { angles.len() } else { 0 };
        for (i, &theta) in angles.iter().enumerate().take(per_level) {
            let weights: Vec<(usize, f64)> = form_weights(&betas, theta)
                .into_iter()
                .map(|(k, w)| (order[k], w))
                .collect();
            // Fallback: level radius linear in angle between the bracketing directions.
            let (fa, fb, fw) = bracket(&betas, &order, theta);
            let row = &mut radii[i * l..(i + 1) * l];
            let mut prev = 0.0_f64;
            for j in 1..l {
                let (ra, rb) = (slice_radii[fa * l + j], slice_radii[fb * l + j]);
                if j > j_tail {
                    let (ta, tb) = (slice_radii[fa * l + j_tail], slice_radii[fb * l + j_tail]);
                    let r = if ta > 0.0 && tb > 0.0 {
                        prev.max(row[j_tail] as f64 * ((1.0 - fw) * ra / ta + fw * rb / tb))
                    } else {
                        prev.max((1.0 - fw) * ra + fw * rb)
                    };
                    row[j] = r as f32;
                    prev = r;
                    continue;
                }
                let q: f64 = weights
                    .iter()
                    .map(|&(k, w)| w / slice_radii[k * l + j].powi(2))
                    .sum();
                // Diagnostics count only levels that carry weight (≥ 1 % of r(0)): far out in
                // the tails the slices end at bandlimits that no ellipse need respect.
                let significant = levels[j] >= DIAGNOSTIC_LEVEL;
                let form = if q > 0.0 && q.is_finite() {
                    1.0 / q.sqrt()
                } else {
                    f64::INFINITY
                };
                let mut r = if form <= MAX_FORM_REACH * widest[j] {
                    form
                } else {
                    if significant {
                        non_positive += 1;
                    }
                    (1.0 - fw) * ra + fw * rb
                };
                if r < prev {
                    if significant {
                        nesting = nesting.max((prev - r) / prev);
                    }
                    r = prev;
                }
                row[j] = r as f32;
                prev = r;
            }
        }
        Ok(LevelSets {
            levels: l,
            angles,
            radii,
            values,
            non_positive,
            nesting,
            significant_levels: levels[1..=j_tail]
                .iter()
                .filter(|&&v| v >= DIAGNOSTIC_LEVEL)
                .count(),
            shape,
        })
    }

    /// Largest support radius over all angles, um.
    fn support(&self) -> f64 {
        let l = self.levels;
        (0..self.angles.len())
            .map(|i| self.radii[i * l + l - 1] as f64)
            .fold(0.0, f64::max)
    }

    /// (angle, level) cells the diagnostics look at.
    fn cells(&self) -> usize {
        self.angles.len() * self.significant_levels
    }

    /// Level position (index j, fraction t towards j + 1) of radius `rho` along direction
    /// θ ∈ [0, π), or `None` outside the support.
    #[inline]
    fn locate(&self, rho: f64, theta: f64) -> Option<(usize, f64)> {
        let l = self.levels;
        let n = self.angles.len();
        let hi = self.angles.partition_point(|&a| a <= theta);
        let (i0, i1, f) = if hi == n {
            let span = PI - self.angles[n - 1] + self.angles[0];
            (n - 1, 0, (theta - self.angles[n - 1]) / span)
        } else if hi == 0 {
            (0, 0, 0.0)
        } else {
            let (a, b) = (self.angles[hi - 1], self.angles[hi]);
            (hi - 1, hi, (theta - a) / (b - a))
        };
        let (row0, row1) = (
            &self.radii[i0 * l..(i0 + 1) * l],
            &self.radii[i1 * l..(i1 + 1) * l],
        );
        let r = |j: usize| row0[j] as f64 + f * (row1[j] as f64 - row0[j] as f64);
        if rho >= r(l - 1) {
            return None;
        }
        let (mut lo, mut hi) = (0, l - 1);
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if r(mid) <= rho {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let (r0, r1) = (r(lo), r(hi));
        let t = if r1 > r0 { (rho - r0) / (r1 - r0) } else { 0.0 };
        Some((lo, t))
    }

    /// Slice k's value at level position (j, t).
    #[inline]
    fn value(&self, k: usize, j: usize, t: f64) -> Complex64 {
        let base = k * self.levels;
        self.values[base + j] * (1.0 - t) + self.values[base + j + 1] * t
    }
}

/// 2D diffuse MACF assembled from radial slices.
#[derive(Clone, Debug)]
pub struct Macf2d {
    slices: Vec<DiffuseSlice>,
    /// (angle in [0, 2π), slice index, conjugate?) sorted by angle; empty when isotropic.
    rays: Vec<(f64, usize, bool)>,
    radius: f64,
    /// Present when the elliptic scheme runs.
    levels: Option<LevelSets>,
    scheme: Scheme,
    reason: String,
}

impl Macf2d {
    /// One slice: an isotropic surface, `Re r` revolved about the origin. Several slices (at
    /// distinct azimuths in [0, π)): each gives rays at β (r) and β + π (conj r), interpolated
    /// linearly in angle between neighbours (Eq. 8.18–8.19).
    ///
    /// # Panics
    /// If `slices` is empty.
    pub fn new(slices: Vec<DiffuseSlice>) -> Self {
        Self::with_interpolation(slices, Interpolation::Linear)
    }

    /// As [`Macf2d::new`] with the circumferential scheme chosen by `interpolation` (module
    /// docs); [`Macf2d::scheme`] and [`Macf2d::reason`] say which one runs and why.
    ///
    /// # Panics
    /// If `slices` is empty.
    pub fn with_interpolation(slices: Vec<DiffuseSlice>, interpolation: Interpolation) -> Self {
        assert!(!slices.is_empty(), "no MACF slices");
        let mut radius = slices.iter().map(DiffuseSlice::radius).fold(0.0, f64::max);
        let mut rays = Vec::new();
        if slices.len() == 1 {
            return Macf2d {
                slices,
                rays,
                radius,
                levels: None,
                scheme: Scheme::Isotropic,
                reason:
                    "one profile direction: the surface is taken as isotropic and Re r revolved"
                        .into(),
            };
        }
        for (i, s) in slices.iter().enumerate() {
            rays.push((s.azimuth.rem_euclid(TAU), i, false));
            rays.push(((s.azimuth + PI).rem_euclid(TAU), i, true));
        }
        rays.sort_by(|a, b| a.0.total_cmp(&b.0));
        let k = slices.len();
        let fit = match k {
            2 => {
                let gap = (slices[0].azimuth - slices[1].azimuth).rem_euclid(PI);
                let gap = gap.min(PI - gap).to_degrees();
                if (gap - 90.0).abs() < 1e-6 {
                    "2 perpendicular directions: ellipses with their axes along them".to_string()
                } else {
                    format!(
                        "2 directions {gap:.1}° apart: the least anisotropic ellipse through both"
                    )
                }
            }
            _ => format!("{k} directions"),
        };
        let (levels, scheme, reason) = match interpolation {
            Interpolation::Linear => (
                None,
                Scheme::Linear,
                "linear in angle between neighbouring rays (requested; thesis Eq. 8.18)".into(),
            ),
            Interpolation::Elliptic | Interpolation::Auto => match LevelSets::build(&slices) {
                Err(why) => (
                    None,
                    Scheme::Linear,
                    format!("linear in angle (thesis Eq. 8.18): elliptic impossible, {why}"),
                ),
                Ok(ls) => {
                    let share = ls.non_positive as f64 / ls.cells().max(1) as f64;
                    let mut notes = String::new();
                    if ls.non_positive > 0 {
                        notes.push_str(&format!(
                            "; no admissible quadratic form in {:.2} % of (angle, level) cells, level radius linear in angle there",
                            100.0 * share
                        ));
                    }
                    if ls.nesting > 1e-6 {
                        notes.push_str(&format!(
                            "; level sets crossed by up to {:.2} % of their radius and were nested",
                            100.0 * ls.nesting
                        ));
                    }
                    if interpolation == Interpolation::Auto && share > AUTO_MAX_NON_POSITIVE {
                        (
                            None,
                            Scheme::Linear,
                            format!(
                                "linear in angle (thesis Eq. 8.18): the slices contradict elliptical level sets{notes}"
                            ),
                        )
                    } else {
                        let how = if interpolation == Interpolation::Auto {
                            "auto"
                        } else {
                            "requested"
                        };
                        let fit = ls.shape.clone().unwrap_or(fit);
                        (
                            Some(ls),
                            Scheme::Elliptic,
                            format!("elliptic ({how}): {fit}{notes}"),
                        )
                    }
                }
            },
        };
        if let Some(ls) = &levels {
            radius = ls.support();
        }
        Macf2d {
            slices,
            rays,
            radius,
            levels,
            scheme,
            reason,
        }
    }

    /// Radius outside which the diffuse MACF is zero, um.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// Whether the surface is treated as isotropic (one measured azimuth).
    pub fn is_isotropic(&self) -> bool {
        self.rays.is_empty()
    }

    /// The circumferential scheme in use.
    pub fn scheme(&self) -> Scheme {
        self.scheme
    }

    /// Why that scheme runs (with any fallbacks it needed), for reports.
    pub fn reason(&self) -> &str {
        &self.reason
    }

    /// The measured slices, in the order given.
    pub fn slices(&self) -> &[DiffuseSlice] {
        &self.slices
    }

    /// Smallest lag spacing of the slices, um.
    pub fn min_dx(&self) -> f64 {
        self.slices
            .iter()
            .map(|s| s.dx)
            .fold(f64::INFINITY, f64::min)
    }

    /// Diffuse MACF at lag (x, y), um.
    #[inline]
    pub fn eval(&self, x: f64, y: f64) -> Complex64 {
        let rho = (x * x + y * y).sqrt();
        if rho >= self.radius {
            return Complex64::new(0.0, 0.0);
        }
        if self.rays.is_empty() {
            return Complex64::new(self.slices[0].eval(rho).re, 0.0);
        }
        let alpha = y.atan2(x).rem_euclid(TAU);
        // Bracketing rays, wrapping around 2π (Eq. 8.18).
        let n = self.rays.len();
        let hi = self.rays.partition_point(|r| r.0 <= alpha);
        let (a, b) = (self.rays[(hi + n - 1) % n], self.rays[hi % n]);
        let mut span = b.0 - a.0;
        let mut off = alpha - a.0;
        if span <= 0.0 {
            span += TAU;
        }
        if off < 0.0 {
            off += TAU;
        }
        let w = off / span;
        match &self.levels {
            None => {
                let ray = |(_, i, conj): (f64, usize, bool)| {
                    let v = self.slices[i].eval(rho);
                    if conj { v.conj() } else { v }
                };
                ray(a) * (1.0 - w) + ray(b) * w
            }
            Some(ls) => {
                let theta = if alpha >= PI { alpha - PI } else { alpha };
                let Some((j, t)) = ls.locate(rho, theta) else {
                    return Complex64::new(0.0, 0.0);
                };
                let ray = |(_, i, conj): (f64, usize, bool)| {
                    let v = ls.value(i, j, t);
                    if conj { v.conj() } else { v }
                };
                ray(a) * (1.0 - w) + ray(b) * w
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(re: f64) -> Complex64 {
        Complex64::new(re, 0.0)
    }

    #[test]
    fn bandlimit_is_the_first_increase() {
        let r: Vec<Complex64> = [1.0, 0.5, 0.2, 0.1, 0.12, 0.05, 0.0, 0.0, 0.0, 0.0]
            .map(c)
            .to_vec();
        assert_eq!(bandlimit(&r, 0.0), Some(4));
        // Monotone over the searched half: the window is too short.
        let r: Vec<Complex64> = (0..10).map(|i| c(1.0 - i as f64 * 0.01)).collect();
        assert_eq!(bandlimit(&r, 0.0), None);
    }

    #[test]
    fn plateau_is_found_for_smooth_and_not_for_rough() {
        // Smooth: decays from 1 to 0.6, then noise of 1e-3 around it.
        let n = 4000;
        let noise = |i: usize| 1e-3 * ((i as f64 * 12.9898).sin() * 43758.5453).fract();
        let smooth: Vec<Complex64> = (0..n)
            .map(|i| c(0.6 + 0.4 * (-(i as f64) / 30.0).exp() + noise(i)))
            .collect();
        let p = Plateau::estimate(&smooth);
        assert!((p.c - 0.6).abs() < 2e-3, "{p:?}");
        let rough: Vec<Complex64> = (0..n)
            .map(|i| c((-(i as f64) / 10.0).exp() + noise(i) - 5e-4))
            .collect();
        assert_eq!(Plateau::estimate(&rough).c, 0.0);
    }

    /// A small deterministic generator in [−0.5, 0.5).
    fn sequence(seed: u64) -> impl FnMut() -> f64 {
        let mut state = seed;
        move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        }
    }

    #[test]
    fn left_out_tail_means_match_the_macf_recomputed_without_each_block() {
        // Two sets of one direction (different lengths, one reversed), in 3 and 2 blocks of
        // arbitrary sums: each replicate against `pooled_macf` of the sums with that block
        // subtracted and its lines removed (the slow, obviously correct way).
        let mut rnd = sequence(3);
        let mut make = |points: usize, lines: &[usize]| -> Vec<Vec<Complex64>> {
            lines
                .iter()
                .map(|&n| {
                    (0..points)
                        .map(|d| {
                            let scale = (n * (points - d)) as f64;
                            Complex64::new(scale * (0.1 + rnd()), scale * rnd())
                        })
                        .collect()
                })
                .collect()
        };
        let (la, lb) = (64, 48);
        let (na, nb) = ([3, 4, 3], [5, 5]);
        let (a, b) = (make(la, &na), make(lb, &nb));
        let sum = |blocks: &[Vec<Complex64>]| -> Vec<Complex64> {
            (0..blocks[0].len())
                .map(|d| blocks.iter().map(|x| x[d]).sum())
                .collect()
        };
        let (ta, tb) = (sum(&a), sum(&b));
        let (from, to) = (6, 24);
        let tail = |v: &[Complex64]| v[from..to].to_vec();
        let sets = [
            TailSums {
                total: tail(&ta),
                lines: 10,
                points: la,
                blocks: a.iter().zip(na).map(|(x, n)| (tail(x), n)).collect(),
            },
            TailSums {
                total: tail(&tb),
                lines: 10,
                points: lb,
                blocks: b.iter().zip(nb).map(|(x, n)| (tail(x), n)).collect(),
            },
        ];
        let got = left_out_tail_means(from, &sets);
        assert_eq!(got.len(), 5);
        let conj = |v: &[Complex64]| v.iter().map(|x| x.conj()).collect::<Vec<_>>();
        let minus = |t: &[Complex64], x: &[Complex64]| {
            t.iter().zip(x).map(|(t, x)| t - x).collect::<Vec<_>>()
        };
        let mut want = Vec::new();
        for (i, x) in a.iter().enumerate() {
            let rest = minus(&ta, x);
            let r = pooled_macf(&[(&rest, 10 - na[i], la, false), (&conj(&tb), 10, lb, true)]);
            want.push(r[from..to].iter().map(|v| v.re).sum::<f64>() / (to - from) as f64);
        }
        for (i, x) in b.iter().enumerate() {
            let rest = conj(&minus(&tb, x));
            let r = pooled_macf(&[(&ta, 10, la, false), (&rest, 10 - nb[i], lb, true)]);
            want.push(r[from..to].iter().map(|v| v.re).sum::<f64>() / (to - from) as f64);
        }
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-12, "{got:?} vs {want:?}");
        }
        // A block with every line of the direction leaves nothing: skipped.
        let alone = [TailSums {
            total: tail(&ta),
            lines: 10,
            points: la,
            blocks: vec![(tail(&ta), 10)],
        }];
        assert!(left_out_tail_means(from, &alone).is_empty());
    }

    #[test]
    fn the_pooled_level_jackknifes_block_means_and_falls_back_to_tau() {
        // Blocks of equal size whose lines all have r(d) = x_b over the tail: the tail mean is
        // linear, so the jackknife standard error must be exactly the textbook one of a mean of
        // B values, s_x / √B (s_x their sample standard deviation).
        let mut rnd = sequence(11);
        let (points, n_b, from, to) = (200, 4, 25, 100);
        let direction = |xs: &[f64]| -> DirectionTail {
            let lines = n_b * xs.len();
            let block = |x: f64| -> Vec<Complex64> {
                (from..to)
                    .map(|d| Complex64::new(x * (n_b * (points - d)) as f64, 0.0))
                    .collect()
            };
            let blocks: Vec<(Vec<Complex64>, usize)> =
                xs.iter().map(|&x| (block(x), n_b)).collect();
            let total = (0..to - from)
                .map(|i| blocks.iter().map(|b| b.0[i]).sum())
                .collect();
            let left_out = left_out_tail_means(
                from,
                &[TailSums {
                    total,
                    lines,
                    points,
                    blocks,
                }],
            );
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            DirectionTail {
                plateau: Plateau {
                    c: 0.0,
                    tail_mean: mean,
                    tail_std: 0.01,
                    tail_drift: 0.0,
                    tail_se: 0.123,
                    flat: true,
                    tail: (from, to),
                },
                lines,
                left_out,
            }
        };
        let textbook = |xs: &[f64]| {
            let b = xs.len() as f64;
            let m = xs.iter().sum::<f64>() / b;
            (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (b - 1.0) / b).sqrt()
        };
        let xs: Vec<f64> = (0..16).map(|_| 0.01 * rnd()).collect();
        let one = direction(&xs);
        let level = TailLevel::pooled(std::slice::from_ref(&one)).unwrap();
        assert_eq!((level.blocks, level.se_tau), (16, 0.123));
        assert!((level.mean - one.plateau.tail_mean).abs() < 1e-15);
        assert!((level.se / textbook(&xs) - 1.0).abs() < 1e-9, "{level:?}");
        // Two directions (12 and 6 blocks): line-weighted mean, errors added in quadrature.
        let ys: Vec<f64> = (0..6).map(|_| 0.02 * rnd()).collect();
        let two = [direction(&xs[..12]), direction(&ys)];
        let level = TailLevel::pooled(&two).unwrap();
        let (w1, w2) = (48.0, 24.0);
        let want =
            ((w1 * textbook(&xs[..12])).powi(2) + (w2 * textbook(&ys)).powi(2)).sqrt() / (w1 + w2);
        assert_eq!(level.blocks, 18);
        assert!((level.se / want - 1.0).abs() < 1e-9, "{level:?} vs {want}");
        // A direction that is not flat takes no part.
        let mut bent = two.clone();
        bent[1].plateau.flat = false;
        let level = TailLevel::pooled(&bent).unwrap();
        assert!((level.se / textbook(&xs[..12]) - 1.0).abs() < 1e-9);
        // Fewer than MIN_JACKKNIFE_BLOCKS blocks in all, or a direction with one: τ's errors.
        let few = direction(&xs[..7]);
        let level = TailLevel::pooled(std::slice::from_ref(&few)).unwrap();
        assert_eq!((level.blocks, level.se), (0, 0.123));
        let mut single = two.clone();
        single[1].left_out.truncate(1);
        let level = TailLevel::pooled(&single).unwrap();
        assert_eq!(level.blocks, 0);
        assert!((level.se - (w1 * w1 + w2 * w2).sqrt() * 0.123 / (w1 + w2)).abs() < 1e-15);
        bent[0].plateau.flat = false;
        assert_eq!(TailLevel::pooled(&bent), None);
    }

    #[test]
    fn pooled_macf_is_unbiased_and_conjugates_reversed_sets() {
        // Two sets of one line each, sums for a constant r = e^{iθ d}: A(d) = N (L − d) r(d).
        let theta = 0.1;
        let make = |l: usize| -> Vec<Complex64> {
            (0..l)
                .map(|d| Complex64::from_polar((l - d) as f64, theta * d as f64))
                .collect()
        };
        let (a, b) = (make(16), make(12));
        let bc: Vec<Complex64> = b.iter().map(|v| v.conj()).collect();
        let r = pooled_macf(&[(&a, 1, 16, false), (&bc, 1, 12, true)]);
        assert_eq!(r.len(), 12);
        for (d, v) in r.iter().enumerate() {
            assert!((v - Complex64::from_polar(1.0, theta * d as f64)).norm() < 1e-12);
        }
    }

    #[test]
    fn slices_interpolate_radially_and_circumferentially() {
        let r: Vec<Complex64> = (0..5)
            .map(|i| Complex64::new(1.0 - 0.2 * i as f64, 0.1 * i as f64))
            .collect();
        let s = DiffuseSlice::new(0.0, 0.5, &r, 0.0, 4);
        assert_eq!(s.radius(), 2.0);
        assert!((s.eval(0.25) - Complex64::new(0.9, 0.05)).norm() < 1e-12);
        assert!(
            (s.eval(1.75) - r[3] * 0.5).norm() < 1e-12,
            "tapers to 0 at the bandlimit"
        );
        assert_eq!(s.eval(2.5), Complex64::new(0.0, 0.0));
        // Isotropic: Re r revolved.
        let iso = Macf2d::new(vec![s.clone()]);
        assert!((iso.eval(0.0, 0.5) - Complex64::new(0.8, 0.0)).norm() < 1e-12);
        // Two slices at 0 and π/2 with different values: halfway in angle is the mean, and
        // the ray at π is the conjugate of the ray at 0 (Hermitian MACF).
        let flat = |v: f64| DiffuseSlice::new(0.0, 0.5, &[c(v); 5], 0.0, 4);
        let mut s0 = flat(0.0);
        s0.values[1] = Complex64::new(0.4, 0.2);
        let mut s1 = flat(0.0);
        s1.azimuth = PI / 2.0;
        s1.values[1] = c(0.8);
        let m = Macf2d::new(vec![s0, s1]);
        let d = 0.5 / 2.0_f64.sqrt();
        assert!((m.eval(d, d) - Complex64::new(0.6, 0.1)).norm() < 1e-12);
        assert!((m.eval(-0.5, 0.0) - Complex64::new(0.4, -0.2)).norm() < 1e-12);
        assert!((m.eval(-d, -d) - Complex64::new(0.6, -0.1)).norm() < 1e-12);
    }

    /// Exact radial slices of the diffuse MACF `e^{−g}(e^{gρ} − 1)` of an anisotropic Gaussian
    /// surface, height ACF `σ² exp(−x'²/Tx² − y'²/Ty²)` in axes rotated by ψ: along β the ACF
    /// is Gaussian with `1/T_β² = cos²(β − ψ)/Tx² + sin²(β − ψ)/Ty²`.
    fn gaussian_slices(
        g: f64,
        (tx, ty, psi): (f64, f64, f64),
        betas_deg: &[f64],
        dx: f64,
    ) -> Vec<DiffuseSlice> {
        let reach = 6.0 * tx.max(ty);
        betas_deg
            .iter()
            .map(|b| {
                let beta = b.to_radians();
                let inv_t2 =
                    (beta - psi).cos().powi(2) / (tx * tx) + (beta - psi).sin().powi(2) / (ty * ty);
                let n = (reach / dx) as usize;
                let r: Vec<Complex64> = (0..n)
                    .map(|i| {
                        let d = i as f64 * dx;
                        c((-g).exp() * (g * (-d * d * inv_t2).exp()).exp_m1())
                    })
                    .collect();
                DiffuseSlice::new(beta, dx, &r, 0.0, n)
            })
            .collect()
    }

    fn gaussian_truth(g: f64, (tx, ty, psi): (f64, f64, f64), x: f64, y: f64) -> f64 {
        let (s, co) = psi.sin_cos();
        let (xr, yr) = (x * co + y * s, -x * s + y * co);
        (-g).exp() * (g * (-(xr * xr) / (tx * tx) - (yr * yr) / (ty * ty)).exp()).exp_m1()
    }

    /// Largest |MACF − truth| over a polar grid out to `reach`, relative to the value at 0.
    fn worst_error(m: &Macf2d, g: f64, shape: (f64, f64, f64), reach: f64) -> f64 {
        let peak = gaussian_truth(g, shape, 0.0, 0.0);
        let mut worst: f64 = 0.0;
        for ia in 0..180 {
            let a = (ia as f64 + 0.37) * TAU / 180.0;
            for ir in 0..200 {
                let r = ir as f64 * reach / 200.0;
                let (x, y) = (r * a.cos(), r * a.sin());
                let got = m.eval(x, y);
                worst = worst.max((got - gaussian_truth(g, shape, x, y)).norm() / peak);
            }
        }
        worst
    }

    #[test]
    fn elliptic_scheme_reproduces_anisotropic_gaussian_macfs_and_linear_does_not() {
        let deg = |d: f64| d.to_radians();
        // (g, (Tx, Ty, rotation ψ), measured directions): 2:1 and 4:1, rotated ellipses,
        // 2 perpendicular directions along the axes, 3 even, 4 even and 4 uneven.
        type Case<'a> = (f64, (f64, f64, f64), &'a [f64]);
        let cases: [Case; 6] = [
            (3.0, (4.0, 2.0, 0.0), &[0.0, 90.0]),
            (3.0, (4.0, 2.0, deg(30.0)), &[0.0, 60.0, 120.0]),
            (20.0, (2.0, 1.0, deg(-25.0)), &[10.0, 70.0, 130.0]),
            (3.0, (4.0, 1.0, deg(20.0)), &[0.0, 45.0, 90.0, 135.0]),
            (8.0, (4.0, 1.0, deg(35.0)), &[10.0, 50.0, 100.0, 160.0]),
            (0.5, (1.0, 4.0, deg(90.0)), &[0.0, 90.0]),
        ];
        for (g, shape, betas) in cases {
            let slices = gaussian_slices(g, shape, betas, 0.01);
            let reach = 3.0 * shape.0.max(shape.1);
            let ell = Macf2d::with_interpolation(slices.clone(), Interpolation::Auto);
            assert_eq!(ell.scheme(), Scheme::Elliptic, "{}", ell.reason());
            let lin = Macf2d::with_interpolation(slices, Interpolation::Linear);
            let (e_ell, e_lin) = (
                worst_error(&ell, g, shape, reach),
                worst_error(&lin, g, shape, reach),
            );
            eprintln!(
                "g {g} shape {shape:?} directions {betas:?}: worst error elliptic {e_ell:.2e}, linear {e_lin:.2e} ({})",
                ell.reason()
            );
            assert!(e_ell < 2e-3, "elliptic {e_ell}");
            assert!(e_lin > 0.05, "linear {e_lin}");
        }
    }

    #[test]
    fn the_schemes_integrate_to_the_known_volumes() {
        // ∫ R d²x is P̄(0). Small g: R ≈ g ρ, ∫ = g π Tx Ty exactly for the ellipse (elliptic),
        // while values linear in angle between Tx and Ty slices (axes measured) integrate to
        // g π (Tx² + Ty²)/2: 5π/4π = 25 % too much for 2:1 (the in-plane peak error).
        let g = 1e-6;
        let shape = (2.0, 1.0, 0.0);
        let slices = gaussian_slices(g, shape, &[0.0, 90.0], 0.005);
        let volume = |m: &Macf2d| {
            let (h, n) = (0.01, 1400);
            let mut sum = 0.0;
            for i in -n..=n {
                for j in -n / 2..=n / 2 {
                    sum += m.eval(i as f64 * h, j as f64 * h).re;
                }
            }
            sum * h * h
        };
        let exact = g * PI * 2.0;
        let ell = volume(&Macf2d::with_interpolation(
            slices.clone(),
            Interpolation::Elliptic,
        ));
        let lin = volume(&Macf2d::with_interpolation(slices, Interpolation::Linear));
        assert!((ell / exact - 1.0).abs() < 2e-3, "elliptic {}", ell / exact);
        assert!((lin / exact - 1.25).abs() < 3e-3, "linear {}", lin / exact);
    }

    #[test]
    fn elliptic_keeps_measured_slices_and_hermitian_symmetry() {
        // Complex slices (a tilted-facet surface has Im r ≠ 0): along every measured β the
        // elliptic MACF is the slice, along β + π its conjugate.
        let make = |beta_deg: f64, scale: f64, phase: f64| {
            let r: Vec<Complex64> = (0..200)
                .map(|i| {
                    let d = i as f64 * 0.02;
                    Complex64::from_polar((-(d / scale).powi(2)).exp(), phase * d)
                })
                .collect();
            DiffuseSlice::new(beta_deg.to_radians(), 0.02, &r, 0.0, 200)
        };
        let slices = vec![
            make(0.0, 1.0, 0.3),
            make(50.0, 1.6, -0.2),
            make(120.0, 1.2, 0.1),
        ];
        let m = Macf2d::with_interpolation(slices.clone(), Interpolation::Elliptic);
        assert_eq!(m.scheme(), Scheme::Elliptic);
        for s in &slices {
            let (sb, cb) = s.azimuth.sin_cos();
            for i in 0..150 {
                let rho = i as f64 * 0.0237;
                let want = s.eval(rho);
                let got = m.eval(rho * cb, rho * sb);
                assert!(
                    (got - want).norm() < 1e-6,
                    "{}° at {rho}: {got} vs {want}",
                    s.azimuth.to_degrees()
                );
                let back = m.eval(-rho * cb, -rho * sb);
                assert!((back - want.conj()).norm() < 1e-6);
            }
        }
        // Everywhere: R(−d) = conj R(d).
        for (x, y) in [(0.3, 0.7), (-1.1, 0.4), (0.05, -2.0)] {
            assert!((m.eval(-x, -y) - m.eval(x, y).conj()).norm() < 1e-12);
        }
    }

    #[test]
    fn auto_says_when_elliptic_cannot_run() {
        let flat = |beta_deg: f64, values: &[f64]| {
            let r: Vec<Complex64> = values.iter().map(|&v| c(v)).collect();
            DiffuseSlice::new(beta_deg.to_radians(), 0.1, &r, 0.0, r.len())
        };
        // A magnitude that rises again has no level sets: linear, with the reason.
        let m = Macf2d::with_interpolation(
            vec![
                flat(0.0, &[1.0, 0.5, 0.7, 0.2]),
                flat(90.0, &[1.0, 0.6, 0.3, 0.1]),
            ],
            Interpolation::Auto,
        );
        assert_eq!(m.scheme(), Scheme::Linear);
        assert!(m.reason().contains("increases"), "{}", m.reason());
        // Two directions 5° apart whose slices differ 3:1 in scale: no positive quadratic form
        // passes through both over most angles.
        let gauss = |beta: f64, t: f64| {
            let r: Vec<f64> = (0..100)
                .map(|i| (-(i as f64 * 0.1 / t).powi(2)).exp())
                .collect();
            flat(beta, &r)
        };
        let slices = vec![gauss(0.0, 1.0), gauss(5.0, 3.0)];
        let m = Macf2d::with_interpolation(slices.clone(), Interpolation::Auto);
        assert_eq!(m.scheme(), Scheme::Linear, "{}", m.reason());
        assert!(m.reason().contains("contradict"), "{}", m.reason());
        // Asked for explicitly, elliptic runs with the level radius linear in angle there.
        let m = Macf2d::with_interpolation(slices, Interpolation::Elliptic);
        assert_eq!(m.scheme(), Scheme::Elliptic);
        assert!(
            m.reason().contains("linear in angle there"),
            "{}",
            m.reason()
        );
        assert!(m.eval(0.2, 3.0).re.is_finite());
        // One direction: isotropic whatever was asked.
        let m = Macf2d::with_interpolation(vec![gauss(0.0, 1.0)], Interpolation::Elliptic);
        assert_eq!(m.scheme(), Scheme::Isotropic);
    }

    #[test]
    fn two_directions_of_an_isotropic_surface_stay_isotropic() {
        // The least anisotropic ellipse through two equal slices is the circle, at any angle
        // between the directions.
        let g = 2.0;
        for betas in [[0.0, 90.0], [20.0, 65.0], [0.0, 30.0]] {
            let slices = gaussian_slices(g, (1.5, 1.5, 0.0), &betas, 0.01);
            let m = Macf2d::with_interpolation(slices, Interpolation::Auto);
            assert_eq!(m.scheme(), Scheme::Elliptic);
            let e = worst_error(&m, g, (1.5, 1.5, 0.0), 5.0);
            assert!(e < 1e-3, "{betas:?}: {e}");
        }
    }
}
