//! The error estimate of a MACF prediction ([`estimate`] → [`ErrorEstimate`] and a standard
//! error per angle), formed from the stage-2 sums without new line transforms.
//!
//! - *Statistical*: delete-one-block jackknife. The pooled sums are linear in the lines, so
//!   each leave-one-block-out replicate is the total minus one block's sums
//!   ([`Pooled::macfs`]); stages 3–5 then run per replicate with the main run's cuts (the
//!   bandlimit is a discontinuous function of the data, for which the jackknife is
//!   inconsistent: its jumps inflated the estimate up to fivefold on rough surfaces; its
//!   effect is the separate bandlimit part) and the plateau re-estimated, and
//!   `var = (B − 1)/B Σ_b (Φ_(−b) − Φ_(·))²` per angle.
//! - *Lag sampling* (resampling along the lines and the projection quadrature): Richardson.
//!   Stages 3–5 on every second lag of the same MACF (spacing 2h, same cuts, plateaus and cusp
//!   fits) give Φ_2h; the piecewise-linear MACF and the trapezoid projection are second order,
//!   so the error at h is ≈ (Φ_2h − Φ_h)/3 — when a third level Φ_4h confirms that regime (the
//!   successive differences shrink by ≈ 4); otherwise ‖Φ_2h − Φ_h‖ itself ([`lag_sampling`]).
//! - *Bandlimit*: the change when every cut moves 25 % outward (same plateaus).
//! - *Cusp model* (where a MACF collapses within a few samples, [`super::cusp`]): the change
//!   when the exponential's rate is fitted from lag 2 instead of lag 1.
//! - *hz interpolation* and *f32 rounding*: their bounds on every MACF value times the support
//!   area π R², relative to the peak P̄ (a bound on the P̄ error, since |Λ_W| ≤ 1).
//!
//! All parts are relative NRMSE: RMS over the angles and azimuths, divided by the peak of Φ.

use super::accuracy::{DiscretisationPart, ErrorEstimate};
use super::angles::Geometry;
use super::assemble::{self, PBarTable};
use super::evaluate;
use super::report::AzimuthCurve;
use super::request::PhysicsError;
use super::sampling::Spectra;
use super::slices::{self, CutRule, Group, MacfSlices, Pooled};
use crate::physics::ProfileSet;
use crate::physics::macf::Interpolation;
use num_complex::Complex64;

/// What stages 3–5 need, shared by the main run and every estimate.
pub(crate) struct Stages<'a> {
    pub sets: &'a [ProfileSet],
    pub groups: &'a [Group],
    pub geometry: &'a Geometry,
    pub spectra: &'a Spectra,
    pub azimuths: &'a [f64],
    pub k: f64,
    pub window: f64,
    pub index: Complex64,
    /// How the slices are joined between directions, as in the main run.
    pub interpolation: Interpolation,
}

impl Stages<'_> {
    /// Stages 3, 4 and 5 on the pooled MACFs `r` under `rule`, every `lag_stride`-th lag.
    pub fn run(
        &self,
        r: &[Vec<Vec<Complex64>>],
        rule: CutRule<'_>,
        lag_stride: usize,
        warnings: &mut Vec<String>,
    ) -> Result<(MacfSlices, PBarTable, Vec<AzimuthCurve>), PhysicsError> {
        let macf = slices::macf_slices(
            self.sets,
            self.groups,
            self.geometry,
            r,
            self.spectra,
            rule,
            lag_stride,
            self.interpolation,
        )?;
        let p_bar = evaluate::evaluate(
            self.geometry,
            &macf,
            self.azimuths,
            self.k,
            self.window,
            warnings,
        );
        let curves = assemble::curves(&self.geometry.angles, self.azimuths, self.index, &p_bar);
        Ok((macf, p_bar, curves))
    }
}

/// RMS of `a − b` over every angle and azimuth, relative to the peak of `reference`.
pub(crate) fn relative_nrmse(a: &[AzimuthCurve], b: &[AzimuthCurve], peak: f64) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for (ca, cb) in a.iter().zip(b) {
        for (x, y) in ca.intensity.iter().zip(&cb.intensity) {
            sum += (x - y).powi(2);
            n += 1;
        }
    }
    if n == 0 || peak <= 0.0 {
        return 0.0;
    }
    (sum / n as f64).sqrt() / peak
}

/// Largest intensity over every curve.
pub(crate) fn peak(curves: &[AzimuthCurve]) -> f64 {
    curves
        .iter()
        .flat_map(|c| c.intensity.iter())
        .cloned()
        .fold(0.0, f64::max)
}

/// The jackknife standard error of every intensity, `[azimuth][angle]`, or why there is none.
pub(crate) fn jackknife(
    stages: &Stages<'_>,
    pooled: &Pooled,
    main: &MacfSlices,
    progress: &dyn super::Progress,
) -> Result<Vec<Vec<f64>>, String> {
    let blocks: Vec<(usize, usize)> = stages
        .spectra
        .blocks
        .iter()
        .enumerate()
        .flat_map(|(s, b)| (0..b.len()).map(move |i| (s, i)))
        .collect();
    let b = blocks.len();
    if b < 2 {
        return Err(format!(
            "{b} block of lines: a jackknife needs at least 2 (give more lines or error_blocks ≥ 2)"
        ));
    }
    // Leaving out a group's only block would remove that azimuth, not resample it.
    for g in stages.groups {
        let nb: usize = g
            .members
            .iter()
            .map(|&(si, _)| stages.spectra.blocks[si].len())
            .sum();
        if nb < 2 {
            return Err(format!(
                "the lines along azimuth {:.1}° form {nb} block: a jackknife needs at least 2 per azimuth",
                g.beta.to_degrees()
            ));
        }
    }
    let mut sum: Vec<Vec<f64>> = Vec::new();
    let mut sum_sq: Vec<Vec<f64>> = Vec::new();
    let mut ignored = Vec::new();
    for (i, &(s, blk)) in blocks.iter().enumerate() {
        progress.update("error estimate", i, b);
        if progress.cancelled() {
            return Err("cancelled".into());
        }
        let r = pooled.macfs(stages.sets, stages.groups, stages.spectra, Some((s, blk)));
        let (_, _, curves) = stages
            .run(&r, CutRule::FixedCuts(main), 1, &mut ignored)
            .map_err(|e| format!("a jackknife replicate failed: {e}"))?;
        if sum.is_empty() {
            sum = curves
                .iter()
                .map(|c| vec![0.0; c.intensity.len()])
                .collect();
            sum_sq = sum.clone();
        }
        for (ci, c) in curves.iter().enumerate() {
            for (i, v) in c.intensity.iter().enumerate() {
                sum[ci][i] += v;
                sum_sq[ci][i] += v * v;
            }
        }
    }
    let bf = b as f64;
    Ok(sum
        .iter()
        .zip(&sum_sq)
        .map(|(s, q)| {
            s.iter()
                .zip(q)
                .map(|(s, q)| {
                    // (B − 1)/B Σ (θ_b − θ̄)² = (B − 1)/B (Σθ² − (Σθ)²/B), clamped at 0 against
                    // rounding.
                    let var = (bf - 1.0) / bf * (q - s * s / bf);
                    var.max(0.0).sqrt()
                })
                .collect()
        })
        .collect())
}

/// Stages 3–5 at `stride` times the lag spacing of `r` with the main run's cuts, plateaus and
/// cusp fits: one coarser level of the same discretisation (the sub-sample cusp model, fitted
/// once in um⁻¹ from the finest lags, is part of the scheme; refitted from the coarse lags it
/// is lost where the coarse decay sinks into the noise, a different scheme, not a coarser one).
fn coarse_level(
    stages: &Stages<'_>,
    r: &[Vec<Vec<Complex64>>],
    main: &MacfSlices,
    stride: usize,
) -> Option<Vec<AzimuthCurve>> {
    let mut ignored = Vec::new();
    let (mut macf, _, curves) = stages
        .run(r, CutRule::Fixed(main, 1.0), stride, &mut ignored)
        .ok()?;
    let mut changed = false;
    for (c, m) in macf
        .cusps
        .iter_mut()
        .flatten()
        .zip(main.cusps.iter().flatten())
    {
        if c.fit != m.fit {
            c.fit = m.fit;
            changed = true;
        }
    }
    if !changed {
        return Some(curves);
    }
    let p_bar = evaluate::evaluate(
        stages.geometry,
        &macf,
        stages.azimuths,
        stages.k,
        stages.window,
        &mut ignored,
    );
    Some(assemble::curves(
        &stages.geometry.angles,
        stages.azimuths,
        stages.index,
        &p_bar,
    ))
}

/// Range of the ratio of successive differences `‖Φ_4h − Φ_2h‖ / ‖Φ_2h − Φ_h‖` taken as the
/// second-order regime (4 expected; 2.5–6.5 is an order between 1.3 and 2.7).
pub(crate) const RICHARDSON_RATIO: (f64, f64) = (2.5, 6.5);

/// The lag-sampling part: Richardson from Φ_h (`curves`) and Φ_2h, trusted only when a third
/// level Φ_4h shows the coarse levels in the second-order regime. The piecewise-linear MACF
/// and the trapezoid projection are second order, so there e_h ≈ (Φ_2h − Φ_h)/3. Past a
/// resolution threshold (a MACF that collapses within a sample at 2h but not at h) the
/// differences do not shrink as h²; then the estimate falls back to ‖Φ_2h − Φ_h‖ itself (an
/// upper bound on e_h whenever the error at least doubles from h to 2h, i.e. converges at
/// first order or better: ‖e_2h‖ − ‖e_h‖ ≤ ‖Φ_2h − Φ_h‖), and the method says so.
/// `None` when not even the 2h level runs.
pub(crate) fn lag_sampling(
    stages: &Stages<'_>,
    r: &[Vec<Vec<Complex64>>],
    main: &MacfSlices,
    curves: &[AzimuthCurve],
    peak: f64,
) -> Option<DiscretisationPart> {
    let coarse = coarse_level(stages, r, main, 2)?;
    let d1 = relative_nrmse(&coarse, curves, peak);
    let d2 = coarse_level(stages, r, main, 4).map(|c| relative_nrmse(&c, &coarse, peak));
    let (error, method) = richardson(d1, d2);
    Some(DiscretisationPart {
        what: "lag_sampling".into(),
        error,
        method,
    })
}

/// The lag-sampling error at h from the successive differences `d1 = ‖Φ_2h − Φ_h‖` and
/// `d2 = ‖Φ_4h − Φ_2h‖` (`None`: no 4h level), and the method text saying which rule applied.
fn richardson(d1: f64, d2: Option<f64>) -> (f64, String) {
    let same = "same cuts, plateaus and cusp fits";
    match d2 {
        _ if d1 == 0.0 => (
            0.0,
            format!("Richardson: Φ at twice the lag spacing equals Φ ({same})"),
        ),
        None => (
            d1 / 3.0,
            format!(
                "Richardson: (Φ at twice the lag spacing − Φ)/3, {same}; no third level to check the regime (too few lags at 4×)"
            ),
        ),
        Some(d2) => {
            let q = d2 / d1;
            if (RICHARDSON_RATIO.0..=RICHARDSON_RATIO.1).contains(&q) {
                (
                    d1 / 3.0,
                    format!(
                        "Richardson: (Φ at twice the lag spacing − Φ)/3, {same}; successive differences at 4h, 2h, h shrink by {q:.2} (4 expected): second-order regime"
                    ),
                )
            } else {
                (
                    d1,
                    format!(
                        "|Φ at twice the lag spacing − Φ| itself, {same}: successive differences at 4h, 2h, h shrink by {q:.2}, outside {}–{} (4 expected), so the coarse levels are not in the second-order regime and (Φ_2h − Φ)/3 is not trusted",
                        RICHARDSON_RATIO.0, RICHARDSON_RATIO.1
                    ),
                )
            }
        }
    }
}

/// Inputs of [`estimate`] beyond the stages.
pub(crate) struct EstimateInputs<'a> {
    pub pooled: &'a Pooled,
    pub r: &'a [Vec<Vec<Complex64>>],
    pub main: &'a MacfSlices,
    pub p_bar: &'a PBarTable,
    pub curves: &'a [AzimuthCurve],
    /// Bound on every MACF value from hz interpolation (0 when per hz).
    pub hz_bound: f64,
    /// Bound on every MACF value from f32 transforms (0 in f64).
    pub f32_bound: f64,
    /// Whether to run the jackknife.
    pub jackknife: bool,
}

/// The full estimate: per-angle standard errors (when available) and the [`ErrorEstimate`].
pub(crate) fn estimate(
    stages: &Stages<'_>,
    inp: &EstimateInputs<'_>,
    progress: &dyn super::Progress,
) -> (Option<Vec<Vec<f64>>>, ErrorEstimate) {
    let peak = peak(inp.curves);
    let mut est = ErrorEstimate::default();
    let mut ignored = Vec::new();
    let std = if inp.jackknife {
        match jackknife(stages, inp.pooled, inp.main, progress) {
            Ok(std) => {
                let (mut sum, mut n) = (0.0, 0usize);
                for v in std.iter().flatten() {
                    sum += v * v;
                    n += 1;
                }
                est.statistical = Some(if peak > 0.0 && n > 0 {
                    (sum / n as f64).sqrt() / peak
                } else {
                    0.0
                });
                est.statistical_method = format!(
                    "delete-one-block jackknife over {} contiguous blocks of lines (replicates by subtracting each block's sums)",
                    stages.spectra.blocks.iter().map(Vec::len).sum::<usize>()
                );
                Some(std)
            }
            Err(why) => {
                est.statistical_method = format!("not estimated: {why}");
                None
            }
        }
    } else {
        est.statistical_method = "not estimated: error_blocks = 0".into();
        None
    };
    if let Some(part) = lag_sampling(stages, inp.r, inp.main, inp.curves, peak) {
        est.discretisation.push(part);
    }
    if let Ok((_, _, wide)) = stages.run(inp.r, CutRule::Fixed(inp.main, 1.25), 1, &mut ignored) {
        est.discretisation.push(DiscretisationPart {
            what: "bandlimit".into(),
            error: relative_nrmse(&wide, inp.curves, peak),
            method: "change when every cut moves 25 % outward, same plateaus".into(),
        });
    }
    if inp.main.has_cusps() {
        let alt = inp.main.with_alternative_cusps();
        let p_alt = evaluate::evaluate(
            stages.geometry,
            &alt,
            stages.azimuths,
            stages.k,
            stages.window,
            &mut ignored,
        );
        let curves = assemble::curves(
            &stages.geometry.angles,
            stages.azimuths,
            stages.index,
            &p_alt,
        );
        est.discretisation.push(DiscretisationPart {
            what: "cusp_model".into(),
            error: relative_nrmse(&curves, inp.curves, peak),
            method: "sub-sample exponential cusp model: change when its rate is fitted from lag 2 instead of lag 1".into(),
        });
    }
    let radius = inp
        .main
        .macfs
        .iter()
        .map(|m| m.radius())
        .fold(0.0, f64::max);
    let p_peak = (0..stages.geometry.angles.len())
        .flat_map(|i| (0..stages.azimuths.len()).map(move |a| (i, a)))
        .map(|(i, a)| {
            let p = inp.p_bar.get(i, a);
            p.diffuse + p.coherent
        })
        .fold(0.0, f64::max);
    let area = std::f64::consts::PI * radius * radius;
    let rel_bound = |b: f64| if p_peak > 0.0 { b * area / p_peak } else { 0.0 };
    if inp.hz_bound > 0.0 {
        est.discretisation.push(DiscretisationPart {
            what: "hz_interpolation".into(),
            error: rel_bound(inp.hz_bound),
            method: "proven bound on every MACF value × support area π R², over the peak P̄".into(),
        });
    }
    if inp.f32_bound > 0.0 {
        est.discretisation.push(DiscretisationPart {
            what: "precision".into(),
            error: rel_bound(inp.f32_bound),
            method: "f32 rounding bound on every MACF value × support area π R², over the peak P̄"
                .into(),
        });
    }
    // A plateau the decision left out (c = 0 at an hz, `macf::coherent_levels`) is still
    // measured by its pooled tail mean, the unbiased estimate of the level left out (the
    // unbiased MACF tends to c = |E m|² at long lags). Where that level is probably real, the
    // specular term at it is what leaving it out costs: a plateau of c ≈ e^{−5} on 128 lines of
    // 40 um sits below 3 standard errors and is most of the error at specular. "Probably real"
    // is the same run from the lowest hz as the decision's, at 2 standard errors instead of 3
    // (an error estimate had better count a spike that may be there): taken hz by hz, some of
    // the ~100 tails of a rough surface (g ≥ 20, noise about 0) stand 2 standard errors up by
    // chance, and a spike of ~1e-3 × W² there is several times their actual error. Past the
    // run, the level is the one the nearest kept plateau at a lower hz implies for Gaussian
    // heights, c(hz) = e^{−(2k hz σ)²} = c₁^{(hz/hz₁)²} (thesis Eq. 3.23, PHYSICS.md §4;
    // unitless): what a plateau too noisy to measure most probably was. Rough surfaces keep
    // no plateau and count nothing.
    // The screen's standard error is the tails' own (τ), not the decision's jackknife: ~1.7×
    // smaller on rough surfaces, so 2 of them are ~1.2 calibrated ones, the bar this screen
    // was measured at (`a_rejected_plateau_is_counted_at_its_size`; rough surfaces of the
    // accuracy bench count nothing); at 2 jackknife standard errors the plateau of 128 gauss-g5
    // lines went uncounted (part 0 against the series' 31 %).
    let hz: Vec<f64> = inp.main.hz_reports.iter().map(|h| h.hz).collect();
    let screen: Vec<Option<crate::physics::macf::TailLevel>> = (inp.main.levels.iter())
        .map(|l| l.map(|l| crate::physics::macf::TailLevel { se: l.se_tau, ..l }))
        .collect();
    let probable = crate::physics::macf::run_from_lowest_hz(&hz, &screen, 2.0);
    // Past the screen's run, the anchor is the nearest lower hz whose plateau was kept or
    // passed the screen (the decision's calibrated standard error keeps fewer plateaus than
    // the screen passes: anchoring on kept ones alone lost the 128 gauss-g5 lines' spike).
    let known: Vec<(f64, f64)> = (inp.main.hz_reports.iter())
        .zip(&probable)
        .map(|(h, &p)| {
            (
                h.hz,
                if h.coherent_fraction > 0.0 {
                    h.coherent_fraction
                } else {
                    p
                },
            )
        })
        .collect();
    let hidden: Vec<f64> = inp
        .main
        .hz_reports
        .iter()
        .zip(&probable)
        .map(|(h, &probable)| {
            if h.coherent_fraction > 0.0 {
                0.0
            } else if probable > 0.0 {
                probable
            } else {
                known
                    .iter()
                    .filter(|&&(hz, c)| c > 0.0 && hz < h.hz)
                    .max_by(|a, b| a.0.total_cmp(&b.0))
                    .map_or(0.0, |&(hz, c)| c.powf((h.hz / hz).powi(2)))
            }
        })
        .collect();
    if hidden.iter().any(|&c| c > 0.0) && peak > 0.0 {
        // Over the peak of the curves with the spike put back, as an actual error is taken
        // over the truth's peak, which carries it: the diffuse peak alone can be several
        // times lower.
        let (mut sum, mut n, mut peak_with) = (0.0, 0usize, peak);
        for (i, g) in stages.geometry.angles.iter().enumerate() {
            let c = hidden[stages.geometry.hz_index(g.half.hz)];
            let u = g.frequency(stages.k);
            for (a, &phi) in stages.azimuths.iter().enumerate() {
                let [ux, uy] = crate::physics::geometry::on_sample(u, phi);
                let p = crate::physics::truth::coherent_window(c, stages.window, ux, uy);
                let spike = assemble::reflectance(g, stages.index, p);
                let with = inp.curves.get(a).and_then(|cv| cv.intensity.get(i));
                peak_with = peak_with.max(with.map_or(0.0, |v| v + spike));
                sum += spike.powi(2);
                n += 1;
            }
        }
        est.discretisation.push(DiscretisationPart {
            what: "coherent_term".into(),
            error: (sum / n.max(1) as f64).sqrt() / peak_with,
            method: "the specular term of each rejected plateau, at its tail mean in the run from the lowest hz of levels 2 standard errors above 0, else at the level the nearest kept plateau at a lower hz implies for Gaussian heights; over the peak with it".into(),
        });
    }
    let disc: f64 = est.discretisation.iter().map(|p| p.error * p.error).sum();
    est.total = (est.statistical.unwrap_or(0.0).powi(2) + disc).sqrt();
    (std, est)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn richardson_trusts_only_the_second_order_regime() {
        // Φ_h = Φ + C h²: differences C(4 − 1)h² and C(16 − 4)h², ratio 4, error C h².
        let c = 0.02;
        let (e, m) = richardson(3.0 * c, Some(12.0 * c));
        assert!((e - c).abs() < 1e-15, "{e}");
        assert!(
            m.contains("4.00") && m.contains("second-order regime"),
            "{m}"
        );
        // Past a threshold between h and 2h: Φ_4h ≈ Φ_2h (ratio ≈ 0): the difference itself.
        let (e, m) = richardson(0.36, Some(0.02));
        assert_eq!(e, 0.36);
        assert!(m.contains("not trusted") && m.contains("0.06"), "{m}");
        // First order (ratio 2, outside the range): the difference, which bounds C h there.
        let (e, _) = richardson(c, Some(2.0 * c));
        assert_eq!(e, c);
        let (e, m) = richardson(0.09, None);
        assert!(
            (e - 0.03).abs() < 1e-15 && m.contains("no third level"),
            "{m}"
        );
        assert_eq!(richardson(0.0, Some(0.1)).0, 0.0);
    }
}
