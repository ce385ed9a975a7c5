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
//! are absolute, um²), and after one least-squares scale per route common to all cases run
//! (what a calibration G would absorb; ideally 1); the truth's own noise (RMS of the 2D route's
//! standard error over the truth's peak) says how much of the NRMSE is the truth's.
//!
//! **Paired statistics.** The scans are taken from the same maps the truth is computed on, so
//! each map's realization (where its flakes lie, its low-frequency heights, its mean field) is
//! in both curves and largely cancels in their difference; the truth's noise alone (or the two
//! sides' noises added as if independent) overstates how far apart the routes can be by
//! chance. The maps are the independent units, so the standard errors come from a delete-a-
//! group jackknife of the *paired* comparison (`--groups G`: the maps in G contiguous groups of
//! equal size, by default one map each): both the route (its prediction from the other groups'
//! scans) and the truth (from the other groups' windows, [`Kirchhoff2dStream::finish_groups`])
//! leave out the same group, and the NRMSE is recomputed from the two (see [`paired`]). Each
//! route then costs G + 1 predictions however many maps there are. The table gives the pooled
//! NRMSE ± that standard error, the paired noise (the NRMSE a route equal to the truth in
//! expectation would show), and whether the 2 % target is met at one-sided 95 %
//! (Student t on G − 1 degrees of freedom). Maps are made, scanned and pushed into the 2D
//! truth one at a time and then dropped, so memory holds only the scans and the per-window
//! sums (`--maps` up to 256). Writes `DIR/validate.csv`, `DIR/curves.csv` (per angle: both
//! curves, their coherent parts and the paired standard error of the difference),
//! `DIR/replicates.csv` (per replicate, angle and azimuth: both curves and the route's
//! data-dependent decisions at that hz, see [`replicate_lines`]) and `DIR/summary.md`. Seeds
//! are fixed; lengths in um, angles in degrees.

use super::{INDEX, THETA_V_DEG, WAVELENGTH};
use crate::afm::batch::remove_tilt;
use crate::cli::predict::parse_sweep;
use crate::physics::Prediction;
use crate::physics::kirchhoff2d::{Kirchhoff2dCurve, Kirchhoff2dOptions, Kirchhoff2dStream};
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
    /// Cases to run, comma-separated names as in the table (gauss-iso, gauss-aniso-2:1,
    /// exponential, flakes-3deg, flakes-6deg); all by default.
    #[arg(long)]
    pub cases: Option<String>,
    /// Maps per case (4, with --quick 2, by default), 2–256; at least 2, as the ± column
    /// comes from the spread over maps. Each map adds 16 windows to the 2D truth and 2 × 16
    /// scans (2 × 8 with --quick) to the 1D routes; maps are made, scanned and transformed
    /// one at a time, so only their scans and window sums stay in memory.
    #[arg(long)]
    pub maps: Option<usize>,
    /// Jackknife groups: the maps in G contiguous groups of maps/G, each group left out in turn
    /// (G − 1 degrees of freedom), so each route costs G + 1 predictions whatever `--maps` is.
    /// Must divide `--maps`; by default one map per group (G = maps).
    #[arg(long)]
    pub groups: Option<usize>,
}

/// The cases `--cases` names, in the order given; an unknown or repeated name is an error
/// naming the option.
fn parse_cases(list: Option<&str>) -> anyhow::Result<Vec<&'static Case>> {
    let Some(list) = list else {
        return Ok(CASES.iter().collect());
    };
    let known = || CASES.iter().map(|c| c.name).collect::<Vec<_>>().join(", ");
    let mut out: Vec<&'static Case> = Vec::new();
    for name in list.split(',').map(str::trim) {
        if name.is_empty() {
            anyhow::bail!("--cases: empty case name in {list:?} (known: {})", known());
        }
        let Some(case) = CASES.iter().find(|c| c.name == name) else {
            anyhow::bail!("--cases: unknown case {name:?} (known: {})", known());
        };
        if out.iter().any(|c| c.name == name) {
            anyhow::bail!("--cases: {name:?} is named twice");
        }
        out.push(case);
    }
    Ok(out)
}

/// `--maps`, checked: the jackknife needs two maps at least, and a run should stay in memory.
fn parse_maps(maps: Option<usize>, quick: bool) -> anyhow::Result<usize> {
    match maps {
        None => Ok(if quick { 2 } else { 4 }),
        Some(n) if n < 2 => anyhow::bail!(
            "--maps {n}: at least 2 maps are needed (the ± column is a jackknife over maps)"
        ),
        Some(n) if n > MAX_MAPS => anyhow::bail!(
            "--maps {n}: at most {MAX_MAPS} (the scans of each map stay in memory, 2 MiB a map)"
        ),
        Some(n) => Ok(n),
    }
}

/// `--groups`, checked against the maps: 2 to `maps`, and dividing `maps` (equal groups, as
/// the delete-a-group jackknife's formula assumes).
fn parse_groups(groups: Option<usize>, maps: usize) -> anyhow::Result<usize> {
    match groups {
        None => Ok(maps),
        Some(g) if g < 2 || g > maps => anyhow::bail!(
            "--groups {g}: must lie in 2..={maps} (--maps), as each group is left out in turn"
        ),
        Some(g) if !maps.is_multiple_of(g) => anyhow::bail!(
            "--groups {g}: must divide --maps {maps} (the jackknife needs groups of equal size)"
        ),
        Some(g) => Ok(g),
    }
}

/// Most maps per case `--maps` accepts (the scans of 256 maps, 2 × 16 × 32 lines of 512
/// points each, take 512 MiB; the maps themselves are not kept).
const MAX_MAPS: usize = 256;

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

/// A case's maps in order, one at a time: map `m` of a random surface is half `m % 2` of the
/// pair seed `case.seed + m/2` gives (the other half is kept for map `m + 1`); of flake paint,
/// seed `case.seed + m`.
struct MapSource<'a> {
    case: &'a Case,
    s: &'a Sizes,
    next: usize,
    spare: Option<Vec<f64>>,
}

impl<'a> MapSource<'a> {
    fn new(case: &'a Case, s: &'a Sizes) -> Self {
        MapSource {
            case,
            s,
            next: 0,
            spare: None,
        }
    }

    fn next_map(&mut self) -> anyhow::Result<Heightfield> {
        let (case, s, m) = (self.case, self.s, self.next);
        self.next += 1;
        match case.kind {
            Kind::Random(spec) => {
                let z = match self.spare.take() {
                    Some(z) => z,
                    None => {
                        let seed = case.seed + (m / 2) as u64;
                        let [a, b] = random_surfaces(&spec, s.n, s.n, s.d, s.d, seed)?;
                        self.spare = Some(b);
                        a
                    }
                };
                Ok(Heightfield::new(case.name, s.n, s.n, s.d, s.d, z)?)
            }
            Kind::Flakes(paint) => Ok(paint
                .generate(s.n, s.n, s.d, s.d, case.seed + m as u64)?
                .heights),
        }
    }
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

/// The simulated AFM batches of map `m`: one along x, one along y (each its own head tilt,
/// removed again per batch, when `effects.tilt`).
fn scan_map(
    map: &Heightfield,
    m: usize,
    s: &Sizes,
    seed: u64,
    effects: ScanEffects,
) -> anyhow::Result<Vec<ProfileSet>> {
    let mut sets = Vec::new();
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
    Ok(sets)
}

/// A route's curve and the truth's on the same angles, from all maps and with each group of
/// maps left out in turn (`got_without[g]`, `want_without[g]`: group `g` left out on both
/// sides; one map per group by default).
pub struct PairedCurves {
    pub got: Vec<f64>,
    pub want: Vec<f64>,
    pub got_without: Vec<Vec<f64>>,
    pub want_without: Vec<Vec<f64>>,
}

/// A paired score: the NRMSE of `scale · got` against `want` over the truth's peak, with its
/// delete-a-group jackknife.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Paired {
    /// From all maps.
    pub nrmse: f64,
    /// Jackknife standard error of `nrmse`.
    pub se: f64,
    /// RMS over angles of the jackknife standard error of the difference `scale·got − want`,
    /// over the truth's peak: the NRMSE that chance alone gives a route equal to the truth in
    /// expectation.
    pub noise: f64,
    /// The same with the two sides' jackknife errors added as if independent (unpaired):
    /// what the noise would be if the shared realization did not cancel.
    pub unpaired_noise: f64,
    /// `√max(MS_J, 0)`: the mean square (NRMSE²) with the jackknife's bias correction, which
    /// takes out the noise's own contribution to it (exact for a mean square of means).
    pub debiased: f64,
    /// One-sided bounds on the true NRMSE at the confidence of `t`: `√max(MS_J ± t·se(MS), 0)`.
    pub upper: f64,
    pub lower: f64,
}

/// Delete-one jackknife over n replicates: standard error `√((n−1)/n Σ (θ_i − θ̄)²)` and the
/// bias-corrected estimate `n θ̂ − (n−1) θ̄` (Efron & Tibshirani, ch. 10–11). With the maps in
/// n equal groups, each replicate one group left out, the same formulas hold with n the
/// number of groups (the grouped, delete-a-group jackknife: group means are independent and
/// identically distributed, so it is the plain jackknife over them; exact for the variance of a
/// mean of the maps).
fn jackknife(full: f64, without: &[f64]) -> (f64, f64) {
    let n = without.len() as f64;
    let mean = without.iter().sum::<f64>() / n;
    let ss = without.iter().map(|t| (t - mean).powi(2)).sum::<f64>();
    (((n - 1.0) / n * ss).sqrt(), n * full - (n - 1.0) * mean)
}

/// The paired score of one curve pair (see the module docs). `scale_without[i]` is the scale
/// refitted with group `i` left out (the common scale is a statistic of the maps too); `t` the
/// one-sided quantile of the stated confidence.
pub fn paired(c: &PairedCurves, scale: f64, scale_without: &[f64], t: f64) -> Paired {
    let n = c.got_without.len();
    assert!(n >= 2 && c.want_without.len() == n && scale_without.len() == n);
    let nrmse = rms_over_peak(&c.got, &c.want, scale);
    let without: Vec<f64> = (0..n)
        .map(|i| rms_over_peak(&c.got_without[i], &c.want_without[i], scale_without[i]))
        .collect();
    let (se, _) = jackknife(nrmse, &without);
    let ms_without: Vec<f64> = without.iter().map(|x| x * x).collect();
    let (se_ms, ms_j) = jackknife(nrmse * nrmse, &ms_without);
    // Per angle: the difference's jackknife error (paired) and each side's (unpaired).
    let peak = c.want.iter().cloned().fold(0.0, f64::max);
    let (mut paired_var, mut unpaired_var) = (0.0, 0.0);
    for k in 0..c.want.len() {
        let side = |v: &[Vec<f64>], s: &[f64]| -> Vec<f64> {
            v.iter().zip(s).map(|(x, s)| s * x[k]).collect()
        };
        let g = side(&c.got_without, scale_without);
        let w = side(&c.want_without, &vec![1.0; n]);
        let d: Vec<f64> = g.iter().zip(&w).map(|(a, b)| a - b).collect();
        let (se_d, _) = jackknife(scale * c.got[k] - c.want[k], &d);
        let (se_g, _) = jackknife(scale * c.got[k], &g);
        let (se_w, _) = jackknife(c.want[k], &w);
        paired_var += se_d * se_d;
        unpaired_var += se_g * se_g + se_w * se_w;
    }
    let na = c.want.len() as f64;
    let root = |x: f64| x.max(0.0).sqrt();
    Paired {
        nrmse,
        se,
        noise: (paired_var / na).sqrt() / peak,
        unpaired_noise: (unpaired_var / na).sqrt() / peak,
        debiased: root(ms_j),
        upper: root(ms_j + t * se_ms),
        lower: root(ms_j - t * se_ms),
    }
}

/// One-sided 95 % quantile of Student's t with `dof` degrees of freedom: the table for 1–30
/// (Abramowitz & Stegun, Table 26.10), then the Cornish–Fisher expansion about z = 1.6449
/// (A&S 26.7.5, error below 1e-4 past 30).
pub fn t95(dof: usize) -> f64 {
    const TABLE: [f64; 30] = [
        6.3138, 2.9200, 2.3534, 2.1318, 2.0150, 1.9432, 1.8946, 1.8595, 1.8331, 1.8125, 1.7959,
        1.7823, 1.7709, 1.7613, 1.7531, 1.7459, 1.7396, 1.7341, 1.7291, 1.7247, 1.7207, 1.7171,
        1.7139, 1.7109, 1.7081, 1.7056, 1.7033, 1.7011, 1.6991, 1.6973,
    ];
    assert!(dof >= 1);
    if dof <= 30 {
        return TABLE[dof - 1];
    }
    let (z, v) = (1.644_853_626_951_472_2_f64, dof as f64);
    let g1 = (z.powi(3) + z) / 4.0;
    let g2 = (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / 96.0;
    let g3 = (3.0 * z.powi(7) + 19.0 * z.powi(5) + 17.0 * z.powi(3) - 15.0 * z) / 384.0;
    z + g1 / v + g2 / (v * v) + g3 / (v * v * v)
}

/// What the 2 % target says of a paired score: met when the upper bound is within it, not
/// met when the lower bound is past it, otherwise not decidable at this area.
pub fn verdict(p: &Paired, target: f64) -> &'static str {
    if p.upper <= target {
        "met"
    } else if p.lower > target {
        "not met"
    } else {
        "undecided"
    }
}

/// The target: NRMSE ≤ 2 % for the better route on flake surfaces.
const TARGET: f64 = 0.02;

/// One scored curve.
pub struct Row {
    pub case: String,
    pub route: &'static str,
    pub azimuth_deg: f64,
    /// Paired score with G = 1.
    pub g1: Paired,
    /// Paired score after the route's common scale.
    pub scaled: Paired,
    /// |error| at the truth's peak angle over the peak, G = 1.
    pub peak_error: f64,
    /// RMS standard error of the truth over its peak (the 2D route's window spread).
    pub truth_noise: f64,
    pub wall_s: f64,
    curves: PairedCurves,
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
fn common_scale<'a>(curves: impl Iterator<Item = (&'a [f64], &'a [f64])>) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (got, want) in curves {
        let peak = want.iter().cloned().fold(0.0, f64::max);
        for (g, w) in got.iter().zip(want) {
            num += g * w / (peak * peak);
            den += g * g / (peak * peak);
        }
    }
    if den > 0.0 { num / den } else { 1.0 }
}

/// The route's and the truth's values on the angles both kept (both routes keep the angles
/// the 2D route kept, or fewer), paired by angle: (route, truth, truth's std, θl in rad).
fn on_shared_angles(
    p_theta: &[f64],
    got: &[f64],
    t_theta: &[f64],
    want: &[f64],
    want_std: Option<&Vec<f64>>,
) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let (mut g, mut w, mut s, mut th) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (i, tl) in p_theta.iter().enumerate() {
        if let Some(j) = t_theta.iter().position(|t| (t - tl).abs() < 1e-12) {
            g.push(got[i]);
            w.push(want[j]);
            s.push(want_std.map_or(0.0, |v| v[j]));
            th.push(*tl);
        }
    }
    (g, w, s, th)
}

/// Columns of `replicates.csv`.
const REPLICATES_HEADER: &str = "case,route,replicate,azimuth_deg,theta_l_deg,hz,route_intensity,route_coherent,truth_intensity,coherent_fraction,bandlimit_0_um,plateau_0,tail_mean_0,tail_std_0,bandlimit_1_um,plateau_1,tail_mean_1,tail_std_1\n";

/// Lines of `replicates.csv`: per replicate (`all`, or the group left out), azimuth and angle,
/// the route's curve and coherent part, the truth's curve, and the route's data-dependent
/// decisions at that angle's hz (coherent fraction; per MACF slice, in report order, its
/// bandlimit, plateau kept and tail statistics): where a delete-one prediction jumps, these say
/// which step moved.
fn replicate_lines<'a>(
    out: &mut String,
    case: &str,
    route: &str,
    replicates: impl Iterator<Item = (String, &'a Prediction, &'a Vec<Kirchhoff2dCurve>)>,
    truth_theta: &[f64],
) {
    for (name, p, truth) in replicates {
        for (ci, curve) in p.curves.iter().enumerate() {
            for (i, tl) in p.theta_l.iter().enumerate() {
                let Some(j) = truth_theta.iter().position(|t| (t - tl).abs() < 1e-12) else {
                    continue;
                };
                let deg = tl.to_degrees();
                let hz = p
                    .report
                    .hz
                    .iter()
                    .find(|h| h.theta_l_deg.iter().any(|d| (d - deg).abs() < 1e-9));
                let _ = write!(
                    out,
                    "{case},{route},{name},{},{deg:.4},{},{:.6e},{:.6e},{:.6e},{}",
                    curve.azimuth.to_degrees(),
                    hz.map_or(String::new(), |h| format!("{:.6}", h.hz)),
                    curve.intensity[i],
                    curve.coherent[i],
                    truth[ci].intensity[j],
                    hz.map_or(String::new(), |h| format!("{:.6e}", h.coherent_fraction)),
                );
                for k in 0..2 {
                    match hz.and_then(|h| h.slices.get(k)) {
                        Some(sl) => {
                            let _ = write!(
                                out,
                                ",{:.4},{:.6e},{:.6e},{:.6e}",
                                sl.bandlimit_um, sl.plateau, sl.tail_mean, sl.tail_std
                            );
                        }
                        None => out.push_str(",,,,"),
                    }
                }
                out.push('\n');
            }
        }
    }
}

/// Per-angle lines of `curves.csv` for one row.
struct AngleLines {
    theta_l: Vec<f64>,
    got_coherent: Vec<f64>,
    want_coherent: Vec<f64>,
}

pub fn run(b: ValidateBench) -> anyhow::Result<ExitCode> {
    let theta_l_deg = parse_sweep(&b.theta_l)?;
    let cases = parse_cases(b.cases.as_deref())?;
    let maps = parse_maps(b.maps, b.quick)?;
    let groups = parse_groups(b.groups, maps)?;
    // Contiguous groups of maps/groups maps each.
    let group_of = |m: usize| m / (maps / groups);
    // 0.078125 um spacing resolves 2k h_xy up to π/dx = 40 rad/um, past every swept angle.
    let s = if b.quick {
        Sizes {
            maps,
            n: 1024,
            d: 0.078125,
            line_points: 512,
            scans: 8,
        }
    } else {
        Sizes {
            maps,
            n: 2048,
            d: 0.078125,
            line_points: 512,
            scans: 16,
        }
    };
    let t = t95(groups - 1);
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
        // The routes' own error estimate is not scored here (the bench's ± is the jackknife
        // over maps) and costs a share of every one of the G + 1 predictions; off, the curves
        // and the plateau decision are unchanged (it still uses the default blocks of lines).
        accuracy: crate::physics::Accuracy {
            error_blocks: 0,
            ..Default::default()
        },
        microfacet: Default::default(),
    };
    let t_all = Instant::now();
    let mut rows: Vec<Row> = Vec::new();
    let mut angle_lines: Vec<AngleLines> = Vec::new();
    let mut truth_s = Vec::new();
    let mut replicates = String::from(REPLICATES_HEADER);
    for case in &cases {
        // Map by map: made, scanned, pushed into the 2D truth, dropped; only the scans stay.
        let t0 = Instant::now();
        let opt = Kirchhoff2dOptions {
            window_um: Some(window),
            ..Default::default()
        };
        let truth_req = request(Method::Macf);
        let mut source = MapSource::new(case, &s);
        let mut stream = None;
        let mut per_group: Vec<Vec<ProfileSet>> = vec![Vec::new(); groups];
        let (mut made, mut pushed) = (0.0, 0.0);
        for m in 0..s.maps {
            let t1 = Instant::now();
            let map = source
                .next_map()
                .with_context(|| format!("{}: making map {m}", case.name))?;
            let sets = scan_map(&map, m, &s, case.seed * 7, BENCH_EFFECTS)
                .with_context(|| format!("{}: scanning map {m}", case.name))?;
            per_group[group_of(m)].extend(sets);
            made += t1.elapsed().as_secs_f64();
            let t1 = Instant::now();
            let st = match stream.as_mut() {
                Some(st) => st,
                None => stream.insert(
                    Kirchhoff2dStream::new(&truth_req, &opt, &map)
                        .with_context(|| format!("{}: the 2D route", case.name))?,
                ),
            };
            st.push(map, group_of(m))
                .with_context(|| format!("{}: the 2D route on map {m}", case.name))?;
            pushed += t1.elapsed().as_secs_f64();
        }
        let Some(stream) = stream else {
            anyhow::bail!("{}: no maps", case.name);
        };
        let t1 = Instant::now();
        let (truth_full, truth_without) = stream
            .finish_groups(groups)
            .with_context(|| format!("{}: the 2D route", case.name))?;
        let t_truth = pushed + t1.elapsed().as_secs_f64();
        let windows = truth_full.report.windows;
        truth_s.push((case.name, windows, t_truth));
        eprintln!(
            "{:<16} maps and scans {made:.1} s; 2D truth {windows} windows of {window:.1} um, and each of {groups} groups left out, in {t_truth:.1} s ({:.1} s in all)",
            case.name,
            t0.elapsed().as_secs_f64()
        );
        let all: Vec<ProfileSet> = per_group.iter().flatten().cloned().collect();
        for (route, method) in [("macf", Method::Macf), ("microfacet", Method::Microfacet)] {
            let t0 = Instant::now();
            let p = match physics::predict(&all, &request(method)) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("{} {route}: {e}", case.name);
                    continue;
                }
            };
            let wall = t0.elapsed().as_secs_f64();
            // The same route on the scans of every group but one, each group in turn.
            let t0 = Instant::now();
            let mut without = Vec::with_capacity(groups);
            for g in 0..groups {
                let sets: Vec<ProfileSet> = per_group
                    .iter()
                    .enumerate()
                    .filter(|(h, _)| *h != g)
                    .flat_map(|(_, v)| v.iter().cloned())
                    .collect();
                without.push(physics::predict(&sets, &request(method)).with_context(|| {
                    format!("{} {route}: the prediction without group {g}", case.name)
                })?);
            }
            let wall_jack = t0.elapsed().as_secs_f64();
            replicate_lines(
                &mut replicates,
                case.name,
                route,
                std::iter::once(("all".to_string(), &p, &truth_full.curves)).chain(
                    without
                        .iter()
                        .zip(&truth_without)
                        .enumerate()
                        .map(|(g, (pw, tw))| (g.to_string(), pw, tw)),
                ),
                &truth_full.theta_l,
            );
            for (ci, curve) in p.curves.iter().enumerate() {
                let tc = &truth_full.curves[ci];
                let (got, want, noise, theta) = on_shared_angles(
                    &p.theta_l,
                    &curve.intensity,
                    &truth_full.theta_l,
                    &tc.intensity,
                    tc.intensity_std.as_ref(),
                );
                let (mut got_without, mut want_without) = (Vec::new(), Vec::new());
                for (g, (pw, tw)) in without.iter().zip(&truth_without).enumerate() {
                    let (gw, w, _, th) = on_shared_angles(
                        &pw.theta_l,
                        &pw.curves[ci].intensity,
                        &truth_full.theta_l,
                        &tw[ci].intensity,
                        None,
                    );
                    anyhow::ensure!(
                        th == theta,
                        "{} {route}: without group {g} the route kept other angles than with it",
                        case.name
                    );
                    got_without.push(gw);
                    want_without.push(w);
                }
                let pick = |v: &[f64], th: &[f64], of: &[f64]| -> Vec<f64> {
                    th.iter()
                        .map(|x| v[of.iter().position(|t| t == x).unwrap_or(0)])
                        .collect()
                };
                angle_lines.push(AngleLines {
                    got_coherent: pick(&curve.coherent, &theta, &p.theta_l),
                    want_coherent: pick(&tc.coherent, &theta, &truth_full.theta_l),
                    theta_l: theta,
                });
                let peak = want.iter().cloned().fold(0.0, f64::max);
                let imax = (0..want.len())
                    .max_by(|&a, &b| want[a].total_cmp(&want[b]))
                    .unwrap_or(0);
                let curves = PairedCurves {
                    got,
                    want,
                    got_without,
                    want_without,
                };
                let ones = vec![1.0; groups];
                let g1 = paired(&curves, 1.0, &ones, t);
                let row = Row {
                    case: case.name.into(),
                    route,
                    azimuth_deg: curve.azimuth.to_degrees(),
                    g1,
                    scaled: g1,
                    peak_error: (curves.got[imax] - curves.want[imax]).abs() / peak,
                    truth_noise: (noise.iter().map(|s| s * s).sum::<f64>() / noise.len() as f64)
                        .sqrt()
                        / peak,
                    wall_s: wall,
                    curves,
                };
                eprintln!(
                    "{:<16} {:<10} φ {:>4.0}° NRMSE {:.4} ± {:.4} (paired noise {:.4}, unpaired {:.4}, truth noise {:.4}) peak {:.4} {:.2} s + {:.1} s without each group",
                    row.case,
                    row.route,
                    row.azimuth_deg,
                    g1.nrmse,
                    g1.se,
                    g1.noise,
                    g1.unpaired_noise,
                    row.truth_noise,
                    row.peak_error,
                    row.wall_s,
                    wall_jack
                );
                rows.push(row);
            }
        }
    }
    // One scale per route over all cases run, refitted with each group left out (group g of
    // every case: the cases' maps are independent, so this is still a delete-a-group jackknife).
    let mut scales = Vec::new();
    for route in ["macf", "microfacet"] {
        let of = || rows.iter().filter(|r| r.route == route);
        let g = common_scale(of().map(|r| (&r.curves.got[..], &r.curves.want[..])));
        let g_without: Vec<f64> = (0..groups)
            .map(|i| {
                common_scale(
                    of().map(|r| (&r.curves.got_without[i][..], &r.curves.want_without[i][..])),
                )
            })
            .collect();
        let (g_se, _) = jackknife(g, &g_without);
        scales.push((route, g, g_se));
        for r in rows.iter_mut().filter(|r| r.route == route) {
            r.scaled = paired(&r.curves, g, &g_without, t);
        }
    }
    let mut csv = String::from(
        "case,route,azimuth_deg,nrmse,nrmse_se,paired_noise,unpaired_noise,nrmse_debiased,nrmse_upper95,nrmse_lower95,target_2pct,nrmse_scaled,nrmse_scaled_se,peak_error,truth_noise,wall_s\n",
    );
    for r in &rows {
        let _ = writeln!(
            csv,
            "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{},{:.6},{:.6},{:.6},{:.6},{:.3}",
            r.case,
            r.route,
            r.azimuth_deg,
            r.g1.nrmse,
            r.g1.se,
            r.g1.noise,
            r.g1.unpaired_noise,
            r.g1.debiased,
            r.g1.upper,
            r.g1.lower,
            verdict(&r.g1, TARGET),
            r.scaled.nrmse,
            r.scaled.se,
            r.peak_error,
            r.truth_noise,
            r.wall_s
        );
    }
    let csv_path = b.out.join("validate.csv");
    std::fs::write(&csv_path, csv).with_context(|| format!("writing {}", csv_path.display()))?;
    let replicates_path = b.out.join("replicates.csv");
    std::fs::write(&replicates_path, replicates)
        .with_context(|| format!("writing {}", replicates_path.display()))?;
    let curves_path = b.out.join("curves.csv");
    std::fs::write(&curves_path, curves_csv(&rows, &angle_lines))
        .with_context(|| format!("writing {}", curves_path.display()))?;
    let md = summary_md(&rows, &scales, &truth_s, &s, groups, window, &b);
    let md_path = b.out.join("summary.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    print!("{md}");
    eprintln!(
        "{} curves in {:.1} s; wrote {}, {}, {} and {}",
        rows.len(),
        t_all.elapsed().as_secs_f64(),
        csv_path.display(),
        curves_path.display(),
        replicates_path.display(),
        md_path.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Per angle: both curves, their coherent parts, the truth's window spread and the paired
/// jackknife error of the difference (G = 1), for finding where a route and the truth part.
fn curves_csv(rows: &[Row], lines: &[AngleLines]) -> String {
    let mut csv = String::from(
        "case,route,azimuth_deg,theta_l_deg,route_intensity,route_coherent,truth_intensity,truth_coherent,diff,diff_se\n",
    );
    for (r, a) in rows.iter().zip(lines) {
        let c = &r.curves;
        let n = c.got_without.len();
        for k in 0..c.want.len() {
            let d: Vec<f64> = (0..n)
                .map(|i| c.got_without[i][k] - c.want_without[i][k])
                .collect();
            let (se, _) = jackknife(c.got[k] - c.want[k], &d);
            let _ = writeln!(
                csv,
                "{},{},{},{:.4},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e}",
                r.case,
                r.route,
                r.azimuth_deg,
                a.theta_l[k].to_degrees(),
                c.got[k],
                a.got_coherent[k],
                c.want[k],
                a.want_coherent[k],
                c.got[k] - c.want[k],
                se
            );
        }
    }
    csv
}

fn summary_md(
    rows: &[Row],
    scales: &[(&str, f64, f64)],
    truth: &[(&str, usize, f64)],
    s: &Sizes,
    groups: usize,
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
    let _ = writeln!(
        md,
        "± is the delete-a-group jackknife of the paired comparison ({} maps in {groups} groups of \
         {}); \"paired noise\" is the NRMSE chance alone gives a route equal to the truth in expectation (unpaired: \
         the two sides' errors added as if independent); \"95 % upper\" bounds the true NRMSE \
         (bias-corrected mean square + t·se, t = {:.3} on {} degrees of freedom); \"≤ 2 %\" is \
         met when that bound is within 2 %, not met when the lower bound is past it.\n",
        s.maps,
        s.maps / groups,
        t95(groups - 1),
        groups - 1
    );
    md.push_str("| case | route | φ | NRMSE (G = 1) | paired noise | unpaired noise | 95 % upper | ≤ 2 % | NRMSE (common scale) | peak error | truth noise | route s |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let _ = writeln!(
            md,
            "| {} | {} | {:.0}° | {:.2} ± {:.2} % | {:.2} % | {:.2} % | {:.2} % | {} | {:.2} ± {:.2} % | {:.2} % | {:.2} % | {:.2} |",
            r.case,
            r.route,
            r.azimuth_deg,
            100.0 * r.g1.nrmse,
            100.0 * r.g1.se,
            100.0 * r.g1.noise,
            100.0 * r.g1.unpaired_noise,
            100.0 * r.g1.upper,
            verdict(&r.g1, TARGET),
            100.0 * r.scaled.nrmse,
            100.0 * r.scaled.se,
            100.0 * r.peak_error,
            100.0 * r.truth_noise,
            r.wall_s
        );
    }
    md.push('\n');
    for (route, g, se) in scales {
        let _ = writeln!(
            md,
            "- common scale of the {route} route over the cases run: {g:.4} ± {se:.4}"
        );
    }
    for (case, windows, t) in truth {
        let _ = writeln!(
            md,
            "- 2D truth of {case}: {windows} windows, and each group left out, {t:.1} s"
        );
    }
    // The target per flake case and azimuth: the better route's verdict.
    let mut flake_cases: Vec<&str> = Vec::new();
    for r in rows.iter().filter(|r| r.case.starts_with("flakes")) {
        if !flake_cases.contains(&r.case.as_str()) {
            flake_cases.push(&r.case);
        }
    }
    for case in flake_cases {
        for az in [0.0, 90.0] {
            let best = rows
                .iter()
                .filter(|r| r.case == case && (r.azimuth_deg - az).abs() < 1e-6)
                .min_by(|a, b| a.g1.nrmse.total_cmp(&b.g1.nrmse));
            if let Some(r) = best {
                let _ = writeln!(
                    md,
                    "- 2 % target, {case} at φ = {az:.0}°: better route {}, {:.2} ± {:.2} %, upper bound {:.2} %: {}",
                    r.route,
                    100.0 * r.g1.nrmse,
                    100.0 * r.g1.se,
                    100.0 * r.g1.upper,
                    verdict(&r.g1, TARGET)
                );
            }
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Monte Carlo of the paired score where everything is known: `n` maps, per map a curve
    /// `truth_i = f + S_i + ε_i` and `route_i = f + b + S_i + e_i` over K angles, with `S_i` a
    /// large realization part shared by both sides (as the scans and the windows of one map
    /// share it) and `e`, `ε` each side's own noise; pooled curves are means over maps, the
    /// delete-one curves means over the others. The peak `f = 1` at one angle carries no noise
    /// (the other angles stay below 0.7), so the normalisation is exact. Known: the pooled
    /// difference has variance `(σ_e² + σ_ε²)/n` per angle whatever `S` is, true MS =
    /// mean b², and the raw MS is high by the mean of that variance. With `groups` < `n` the
    /// maps form that many contiguous groups of equal size and each group is left out in turn
    /// (the `--groups` jackknife), which estimates the same variances on `groups − 1` degrees
    /// of freedom.
    fn monte_carlo(
        b_rms: f64,
        reps: usize,
        seed: u64,
        n: usize,
        groups: usize,
    ) -> (Vec<Paired>, f64, f64, f64) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        assert!(n.is_multiple_of(groups));
        let (k, k0) = (25usize, 12usize);
        let f: Vec<f64> = (0..k)
            .map(|j| {
                if j == k0 {
                    1.0
                } else {
                    0.7 / (1.0 + ((j as f64 - k0 as f64) / 4.0).powi(2))
                }
            })
            .collect();
        // A bias shape with RMS b_rms over the angles, zero at the peak.
        let shape: Vec<f64> = (0..k)
            .map(|j| if j == k0 { 0.0 } else { (j as f64 * 0.7).sin() })
            .collect();
        let shape_rms = (shape.iter().map(|x| x * x).sum::<f64>() / k as f64).sqrt();
        let bias: Vec<f64> = shape.iter().map(|x| b_rms * x / shape_rms).collect();
        let (sig_s, sig_e, sig_t) = (0.10, 0.03, 0.03);
        let mask = |j: usize| if j == k0 { 0.0 } else { 1.0 };
        let var_d = (sig_e * sig_e + sig_t * sig_t) / n as f64 * (k - 1) as f64 / k as f64;
        let var_u = (sig_e * sig_e + sig_t * sig_t + 2.0 * sig_s * sig_s) / n as f64
            * (k - 1) as f64
            / k as f64;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut g = || -> f64 { StandardNormal.sample(&mut rng) };
        let t = t95(groups - 1);
        let group_of = |i: usize| i / (n / groups);
        let mut out = Vec::with_capacity(reps);
        for _ in 0..reps {
            let mut route = vec![vec![0.0; k]; n];
            let mut truth = vec![vec![0.0; k]; n];
            for i in 0..n {
                for j in 0..k {
                    let shared = sig_s * g() * mask(j);
                    truth[i][j] = f[j] + shared + sig_t * g() * mask(j);
                    route[i][j] = f[j] + bias[j] + shared + sig_e * g() * mask(j);
                }
            }
            let mean_of = |v: &[Vec<f64>], skip: Option<usize>| -> Vec<f64> {
                let used: Vec<&Vec<f64>> = (0..n)
                    .filter(|&i| Some(group_of(i)) != skip)
                    .map(|i| &v[i])
                    .collect();
                (0..k)
                    .map(|j| used.iter().map(|c| c[j]).sum::<f64>() / used.len() as f64)
                    .collect()
            };
            let c = PairedCurves {
                got: mean_of(&route, None),
                want: mean_of(&truth, None),
                got_without: (0..groups).map(|g| mean_of(&route, Some(g))).collect(),
                want_without: (0..groups).map(|g| mean_of(&truth, Some(g))).collect(),
            };
            out.push(paired(&c, 1.0, &vec![1.0; groups], t));
        }
        (out, var_d, var_u, b_rms * b_rms)
    }

    #[test]
    fn paired_jackknife_sees_only_the_unshared_noise_and_removes_its_bias() {
        check_paired_jackknife(0.03, 8, 8, 12);
    }

    #[test]
    fn grouped_jackknife_estimates_the_same_variance_with_fewer_replicates() {
        // 32 maps in 8 groups of 4: the known variances are those of 32 maps (a quarter of the
        // 8-map ones), the jackknife sees them through 8 replicates; half the bias keeps the
        // raw mean square's excess as large a part of it as in the 8-map test.
        check_paired_jackknife(0.015, 32, 8, 13);
        let (ps, ..) = monte_carlo(0.02, 2000, 35, 32, 8);
        let met = ps.iter().filter(|p| verdict(p, TARGET) == "met").count() as f64 / 2000.0;
        eprintln!("grouped: P(met | 2 %) {met:.3}");
        assert!(met <= 0.07, "{met}");
    }

    fn check_paired_jackknife(b_rms: f64, n: usize, groups: usize, seed: u64) {
        let reps = 4000;
        let (ps, var_d, var_u, ms_true) = monte_carlo(b_rms, reps, seed, n, groups);
        let mean = |f: &dyn Fn(&Paired) -> f64| ps.iter().map(f).sum::<f64>() / reps as f64;
        // The paired noise estimates the pooled difference's own variance (not the shared
        // part's: that is 22× larger here), the unpaired one adds the shared part twice.
        let noise2 = mean(&|p| p.noise * p.noise);
        let unpaired2 = mean(&|p| p.unpaired_noise * p.unpaired_noise);
        eprintln!(
            "noise² {noise2:.3e} (known {var_d:.3e}), unpaired² {unpaired2:.3e} (known {var_u:.3e})"
        );
        assert!((noise2 / var_d - 1.0).abs() < 0.04, "{noise2} vs {var_d}");
        assert!(
            (unpaired2 / var_u - 1.0).abs() < 0.04,
            "{unpaired2} vs {var_u}"
        );
        // The raw mean square is high by that variance; the jackknife's correction removes it.
        let ms_raw = mean(&|p| p.nrmse * p.nrmse);
        let ms_j = mean(&|p| p.debiased * p.debiased);
        eprintln!("MS raw {ms_raw:.3e}, debiased {ms_j:.3e}, true {ms_true:.3e}");
        assert!((ms_raw / (ms_true + var_d) - 1.0).abs() < 0.03, "{ms_raw}");
        assert!(ms_raw / ms_true > 1.2);
        assert!((ms_j / ms_true - 1.0).abs() < 0.04, "{ms_j} vs {ms_true}");
        // The jackknife standard error of the NRMSE against its actual spread over the
        // replicates (the slow reference).
        let m = mean(&|p| p.nrmse);
        let var = ps.iter().map(|p| (p.nrmse - m).powi(2)).sum::<f64>() / (reps - 1) as f64;
        let se2 = mean(&|p| p.se * p.se);
        eprintln!("NRMSE {m:.4}: spread² {var:.3e}, mean jackknife se² {se2:.3e}");
        assert!((se2 / var - 1.0).abs() < 0.2, "{se2} vs {var}");
    }

    #[test]
    fn the_2pct_verdict_holds_its_confidence() {
        // True NRMSE exactly at the target: "met" must be rare (nominal 5 %, one-sided);
        // at half the target it should be the usual outcome, and "not met" at twice it.
        let count = |b: f64, what: &str| {
            let (ps, ..) = monte_carlo(b, 2000, 34, 8, 8);
            ps.iter().filter(|p| verdict(p, TARGET) == what).count() as f64 / ps.len() as f64
        };
        let at = count(0.02, "met");
        let half = count(0.01, "met");
        let twice = count(0.04, "not met");
        let wrong = count(0.01, "not met");
        eprintln!(
            "P(met | 2 %) {at:.3}, P(met | 1 %) {half:.3}, P(not met | 4 %) {twice:.3}, P(not met | 1 %) {wrong:.3}"
        );
        assert!(at <= 0.07, "{at}");
        assert!(half >= 0.5, "{half}");
        assert!(twice >= 0.5, "{twice}");
        assert!(wrong <= 0.01, "{wrong}");
    }

    #[test]
    fn t95_matches_the_integrated_t_density() {
        // ∫₀^t f_ν = 0.45 by Simpson's rule on the density with its constant from
        // Γ((ν+1)/2)/Γ(ν/2) (r₁ = 1/√π, r₂ = √π/2, r_{ν+2} = r_ν (ν+1)/ν).
        // r[ν % 2] holds r_ν for the current parity.
        let mut r = [
            std::f64::consts::PI.sqrt() / 2.0,
            1.0 / std::f64::consts::PI.sqrt(),
        ];
        for nu in 1..=120usize {
            if nu > 2 {
                let prev = r[nu % 2];
                r[nu % 2] = prev * (nu - 1) as f64 / (nu - 2) as f64;
            }
            let v = nu as f64;
            let c = r[nu % 2] / (v * std::f64::consts::PI).sqrt();
            let dens = |x: f64| c * (1.0 + x * x / v).powf(-(v + 1.0) / 2.0);
            let t = t95(nu);
            let m = 4000;
            let h = t / m as f64;
            let sum: f64 = (0..=m)
                .map(|i| {
                    let w = if i == 0 || i == m {
                        1.0
                    } else if i % 2 == 1 {
                        4.0
                    } else {
                        2.0
                    };
                    w * dens(i as f64 * h)
                })
                .sum();
            let p = sum * h / 3.0;
            assert!((p - 0.45).abs() < 1e-4, "ν = {nu}: P(0 < T < {t}) = {p}");
        }
    }

    #[test]
    fn cases_and_maps_options_are_checked() {
        let two = parse_cases(Some("flakes-3deg, flakes-6deg")).unwrap();
        assert_eq!(
            two.iter().map(|c| c.name).collect::<Vec<_>>(),
            ["flakes-3deg", "flakes-6deg"]
        );
        assert_eq!(parse_cases(None).unwrap().len(), CASES.len());
        for (bad, says) in [
            ("flakes-9deg", "unknown case \"flakes-9deg\""),
            ("gauss-iso,gauss-iso", "named twice"),
            ("gauss-iso,", "empty case name"),
        ] {
            let e = parse_cases(Some(bad)).unwrap_err().to_string();
            assert!(e.starts_with("--cases") && e.contains(says), "{e}");
        }
        assert_eq!(parse_maps(None, false).unwrap(), 4);
        assert_eq!(parse_maps(None, true).unwrap(), 2);
        assert_eq!(parse_maps(Some(16), false).unwrap(), 16);
        assert_eq!(parse_maps(Some(256), false).unwrap(), 256);
        for bad in [0, 1, MAX_MAPS + 1] {
            let e = parse_maps(Some(bad), false).unwrap_err().to_string();
            assert!(e.starts_with(&format!("--maps {bad}:")), "{e}");
        }
        assert_eq!(parse_groups(None, 12).unwrap(), 12);
        assert_eq!(parse_groups(Some(4), 12).unwrap(), 4);
        assert_eq!(parse_groups(Some(16), 256).unwrap(), 16);
        for (bad, maps, says) in [
            (1, 12, "must lie in 2..=12"),
            (13, 12, "must lie in 2..=12"),
            (5, 12, "must divide --maps 12"),
        ] {
            let e = parse_groups(Some(bad), maps).unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("--groups {bad}:")) && e.contains(says),
                "{e}"
            );
        }
    }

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
        let mut source = MapSource::new(&CASES[0], &s);
        let maps: Vec<Heightfield> = (0..2).map(|_| source.next_map().unwrap()).collect();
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
            let sets: Vec<ProfileSet> = maps
                .iter()
                .enumerate()
                .flat_map(|(m, map)| scan_map(map, m, &s, 7 * 7101, effects).unwrap())
                .collect();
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
