//! Stage 3 of the MACF route: per azimuth group ([`group_by_azimuth`]: sets whose azimuths
//! agree modulo π) and hz, the pooled unbiased MACF, its coherent plateau c and default
//! bandlimit, giving one diffuse slice; the slices of all groups form the 2D diffuse MACF
//! ([`macf_slices`], thesis Eq. 8.18–8.19).

use super::accuracy::Bandlimit;
use super::angles::Geometry;
use super::cusp::{self, CuspSlot};
use super::report::{HzReport, SliceReport, format_number};
use super::request::PhysicsError;
use super::sampling::Spectra;
use crate::physics::ProfileSet;
use crate::physics::macf::{
    DiffuseSlice, DirectionTail, Interpolation, Macf2d, Plateau, TailLevel, TailSums, bandlimit,
    coherent_levels, left_out_tail_means,
};
use crate::physics::mpsd::PhaseSampling;
use num_complex::Complex64;
use rayon::prelude::*;
use std::f64::consts::{PI, TAU};

/// Azimuths closer than this (rad, modulo π) are one group: the same profile direction.
const AZIMUTH_TOLERANCE: f64 = 1e-6;

/// One azimuth group: sets whose profile direction agrees modulo π.
pub(crate) struct Group {
    /// Direction in [0, π).
    pub beta: f64,
    /// (set index, reversed: its azimuth is beta + π).
    pub members: Vec<(usize, bool)>,
    pub dx: f64,
    pub lines: usize,
}

/// The profile direction of a scan azimuth: (β in [0, π), reversed: the azimuth is β + π).
/// Azimuths within [`AZIMUTH_TOLERANCE`] of 0 or π from either side are direction 0, so
/// 359.99999°, 0°, 179.99999° and 180° all land in one group with the right sense.
pub(crate) fn profile_direction(azimuth: f64) -> (f64, bool) {
    let a = azimuth.rem_euclid(TAU);
    let (mut beta, mut reversed) = if a >= PI { (a - PI, true) } else { (a, false) };
    if PI - beta <= AZIMUTH_TOLERANCE {
        beta = 0.0;
        reversed = !reversed;
    }
    if beta <= AZIMUTH_TOLERANCE {
        beta = 0.0;
    }
    (beta, reversed)
}

pub(crate) fn group_by_azimuth(sets: &[ProfileSet]) -> Result<Vec<Group>, PhysicsError> {
    let mut groups: Vec<Group> = Vec::new();
    for (i, s) in sets.iter().enumerate() {
        let (beta, reversed) = profile_direction(s.azimuth);
        let same = |g: &Group| {
            let d = (g.beta - beta).abs();
            d.min(PI - d) < AZIMUTH_TOLERANCE
        };
        match groups.iter_mut().find(|g| same(g)) {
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

/// One warning per set with too few lines for a trustworthy MACF.
pub(super) fn few_lines_warnings(sets: &[ProfileSet], warnings: &mut Vec<String>) {
    for s in sets {
        if s.len() < 8 {
            warnings.push(format!(
                "{}: only {} line(s); the MACF estimate will be noisy",
                s.label,
                s.len()
            ));
        }
    }
}

/// The result of stage 3, one entry per distinct hz (in [`Geometry::hz_values`] order).
#[derive(Clone)]
pub(crate) struct MacfSlices {
    /// The 2D diffuse MACF (plateau removed), unitless (r(0) = 1 − c).
    pub macfs: Vec<Macf2d>,
    /// Coherent fraction c, line-weighted over the groups.
    pub coherent: Vec<f64>,
    /// `[hz][group]`: the cut (samples of the unit lag stride) and plateau used.
    pub cuts: Vec<Vec<usize>>,
    pub plateaus: Vec<Vec<f64>>,
    /// Per hz: the groups' flat tails pooled ([`TailLevel::pooled`], the standard error a
    /// jackknife over the blocks of lines in the main run), what the plateau decision
    /// ([`crate::physics::macf::coherent_levels`]) saw; `None` where no tail is flat.
    pub levels: Vec<Option<TailLevel>>,
    pub hz_reports: Vec<HzReport>,
    /// `[hz][group]`: each slice's place in the sub-sample cusp model and its fit, if any
    /// ([`cusp`]).
    pub cusps: Vec<Vec<CuspSlot>>,
}

impl MacfSlices {
    /// Whether any slice's MACF was modelled below one sample.
    pub fn has_cusps(&self) -> bool {
        self.cusps.iter().flatten().any(|s| s.fit.is_some())
    }

    /// The same slices with every cusp rate fitted from lag 2 instead of lag 1: evaluated,
    /// the spread of the cusp model ([`cusp::Correction`]).
    pub fn with_alternative_cusps(&self) -> MacfSlices {
        let mut out = self.clone();
        for slot in out.cusps.iter_mut().flatten() {
            if let Some(f) = slot.fit.as_mut() {
                f.rate = f.rate_alt;
            }
        }
        out
    }
}

/// Pooled numerators `Σ_sets A(d)` per `[hz][group]` (reversed sets conjugated), lags up to
/// the group's shortest line: everything stage 3 needs from stage 2 besides line counts.
pub(crate) struct Pooled {
    num: Vec<Vec<Vec<Complex64>>>,
}

impl Pooled {
    /// Pools every set's total sums, per hz and group.
    pub fn new(groups: &[Group], n_hz: usize, spectra: &Spectra) -> Pooled {
        let num = (0..n_hz)
            .map(|hi| {
                groups
                    .iter()
                    .map(|g| {
                        let mut acc: Option<Vec<Complex64>> = None;
                        for &(si, rev) in &g.members {
                            let mut s = spectra.total(si, hi);
                            if rev {
                                s.iter_mut().for_each(|v| *v = v.conj());
                            }
                            acc = Some(match acc {
                                None => s,
                                Some(mut a) => {
                                    a.truncate(s.len());
                                    a.iter_mut().zip(&s).for_each(|(x, y)| *x += y);
                                    a
                                }
                            });
                        }
                        acc.unwrap_or_default()
                    })
                    .collect()
            })
            .collect();
        Pooled { num }
    }

    /// The unbiased MACF `r(d) = Σ A(d) / Σ N (L − d)` per `[hz][group]` (Eq. 8.9 pooled over
    /// sets), with block `leave_out = (set, block)` removed from numerator and line count: a
    /// jackknife replicate formed by subtraction, without new transforms.
    pub fn macfs(
        &self,
        sets: &[ProfileSet],
        groups: &[Group],
        spectra: &Spectra,
        leave_out: Option<(usize, usize)>,
    ) -> Vec<Vec<Vec<Complex64>>> {
        self.num
            .iter()
            .enumerate()
            .map(|(hi, per_group)| {
                groups
                    .iter()
                    .zip(per_group)
                    .map(|(g, num)| {
                        let mut num = num.clone();
                        let mut lines: Vec<(usize, usize)> = g
                            .members
                            .iter()
                            .map(|&(si, _)| (sets[si].len(), sets[si].points()))
                            .collect();
                        if let Some((ls, lb)) = leave_out
                            && let Some(pos) = g.members.iter().position(|&(si, _)| si == ls)
                        {
                            let rev = g.members[pos].1;
                            let b = spectra.block(ls, hi, lb);
                            for (x, y) in num.iter_mut().zip(&b) {
                                *x -= if rev { y.conj() } else { *y };
                            }
                            lines[pos].0 -= spectra.blocks[ls][lb].len();
                        }
                        num.iter()
                            .enumerate()
                            .map(|(d, v)| {
                                let den: usize =
                                    lines.iter().map(|&(n, l)| n * l.saturating_sub(d)).sum();
                                v / den.max(1) as f64
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect()
    }
}

/// How stage 3 chooses the cut and the plateau.
#[derive(Clone, Copy)]
pub(crate) enum CutRule<'a> {
    /// From the data: plateau, then the bandlimit of the request.
    Auto(Bandlimit),
    /// Exactly these cuts (scaled by `factor`) and plateaus (discretisation estimates).
    Fixed(&'a MacfSlices, f64),
    /// These cuts; the plateau re-estimated as the tail mean where these slices have one
    /// (jackknife replicates: the cut is a discontinuous function of the data, for which the
    /// jackknife is inconsistent, while the plateau level is a smooth one).
    FixedCuts(&'a MacfSlices),
}

/// Stage 3: the diffuse MACF and coherent fraction per hz from the pooled MACFs
/// `r[hz][group]` ([`Pooled::macfs`]), keeping every `lag_stride`-th lag (2: the coarser grid
/// of a Richardson estimate). Fails with [`PhysicsError::WindowTooShort`] when a slice still
/// decays at half the scan length. The slices of each hz are joined by `interpolation`
/// ([`Macf2d::with_interpolation`]).
// Each argument is an independent input of the stage (the estimates vary rule, stride and
// MACFs separately); a struct would only rename them.
#[allow(clippy::too_many_arguments)]
pub(crate) fn macf_slices(
    sets: &[ProfileSet],
    groups: &[Group],
    geometry: &Geometry,
    r_all: &[Vec<Vec<Complex64>>],
    spectra: &Spectra,
    rule: CutRule<'_>,
    lag_stride: usize,
    interpolation: Interpolation,
) -> Result<MacfSlices, PhysicsError> {
    let n_hz = geometry.hz_values.len();
    // One measured direction: the slice is revolved as Re r (Macf2d), and so is its cusp.
    let isotropic = groups.len() == 1;
    let mut macfs = Vec::with_capacity(n_hz);
    let mut hz_reports = Vec::with_capacity(n_hz);
    let mut coherent = Vec::with_capacity(n_hz);
    let (mut cuts, mut plateaus) = (Vec::with_capacity(n_hz), Vec::with_capacity(n_hz));
    let mut cusps = Vec::with_capacity(n_hz);
    // The pooled sums cover lags up to half the shortest line (+1): r is extended to the full
    // lag range it stands for so Plateau/bandlimit see L/2 as the limit.
    let points_of = |g: &Group| {
        g.members
            .iter()
            .map(|&(si, _)| sets[si].points())
            .min()
            .unwrap_or(0)
    };
    let macf_of = |hi: usize, gi: usize| {
        let mut r = r_all[hi][gi].clone();
        r.truncate(points_of(&groups[gi]) / 2 + 1);
        r
    };
    // Every (hz, group) tail first: the coherent level of an hz is decided over all hz at once
    // (`macf::coherent_levels`, a run from the lowest hz). On the full data (rule `Auto`) each
    // tail also carries its means with every block of lines left out, for the jackknife
    // standard error of the level (`TailLevel::pooled`); replicates and fixed plateaus use
    // the level alone.
    let jackknife = matches!(rule, CutRule::Auto(_));
    let tails: Vec<Vec<DirectionTail>> = (0..n_hz)
        .into_par_iter()
        .map(|hi| {
            (groups.iter().enumerate())
                .map(|(gi, g)| {
                    let r = macf_of(hi, gi);
                    let plateau = Plateau::estimate(&pad_to(&r, points_of(g)));
                    let left_out = if jackknife {
                        tail_replicates(sets, g, spectra, hi, plateau.tail)
                    } else {
                        Vec::new()
                    };
                    DirectionTail {
                        plateau,
                        lines: g.lines,
                        left_out,
                    }
                })
                .collect()
        })
        .collect();
    let levels: Vec<Option<TailLevel>> = tails.iter().map(|t| TailLevel::pooled(t)).collect();
    let c_all: Option<Vec<f64>> = match rule {
        CutRule::Fixed(..) => None,
        // Jackknife replicates: the level where the full data kept one, re-estimated.
        CutRule::FixedCuts(m) => Some(
            (0..n_hz)
                .map(|hi| match levels[hi] {
                    Some(l) if m.coherent[hi] > 0.0 => l.mean.clamp(0.0, 1.0),
                    _ => 0.0,
                })
                .collect(),
        ),
        CutRule::Auto(_) => Some(coherent_levels(&geometry.hz_values, &levels)),
    };
    for (hi, &hz) in geometry.hz_values.iter().enumerate() {
        let mut slices = Vec::with_capacity(groups.len());
        let mut slice_reports = Vec::with_capacity(groups.len());
        let (mut hz_cuts, mut hz_plateaus) = (Vec::new(), Vec::new());
        let mut hz_cusps = Vec::with_capacity(groups.len());
        let mut c_weighted = 0.0;
        let c_hz = c_all.as_ref().map(|c| c[hi]);
        for (gi, g) in groups.iter().enumerate() {
            let (r, points) = (macf_of(hi, gi), points_of(g));
            let tail = tails[hi][gi].plateau;
            let too_short = || PhysicsError::WindowTooShort {
                azimuth_deg: g.beta.to_degrees(),
                theta_l_deg: geometry
                    .theta_l_deg(hz)
                    .first()
                    .copied()
                    .unwrap_or(f64::NAN),
                hz,
                half_window_um: points as f64 * g.dx / 2.0,
            };
            let (plateau, cut) = match rule {
                CutRule::Fixed(m, factor) => {
                    let p = Plateau {
                        c: m.plateaus[hi][gi],
                        ..tail
                    };
                    let cut = ((m.cuts[hi][gi] as f64 * factor).round() as usize).max(1);
                    (p, cut)
                }
                CutRule::FixedCuts(m) => (
                    Plateau {
                        c: c_hz.unwrap_or(0.0),
                        ..tail
                    },
                    m.cuts[hi][gi],
                ),
                CutRule::Auto(bl) => {
                    let full = pad_to(&r, points);
                    let plateau = Plateau {
                        c: c_hz.unwrap_or(0.0),
                        ..tail
                    };
                    let auto = bandlimit(&full, plateau.c);
                    let cut = match (bl, auto) {
                        (Bandlimit::Um(v), _) => ((v / g.dx).round() as usize).max(1),
                        (Bandlimit::Auto, Some(c)) => c,
                        (Bandlimit::Factor(f), Some(c)) => ((c as f64 * f).round() as usize).max(1),
                        (_, None) => return Err(too_short()),
                    };
                    (plateau, cut)
                }
            };
            let cut = cut.min(r.len());
            let (slice, slot) = if lag_stride > 1 {
                let coarse: Vec<Complex64> = r.iter().step_by(lag_stride).copied().collect();
                let coarse_cut = cut.div_ceil(lag_stride).clamp(1, coarse.len());
                let dx = g.dx * lag_stride as f64;
                (
                    DiffuseSlice::new(g.beta, dx, &coarse, plateau.c, coarse_cut),
                    CuspSlot {
                        beta: g.beta,
                        dx,
                        cut: coarse_cut,
                        fit: cusp::fit(&coarse, plateau.c, plateau.tail_std, dx, isotropic),
                    },
                )
            } else {
                (
                    DiffuseSlice::new(g.beta, g.dx, &r, plateau.c, cut),
                    CuspSlot {
                        beta: g.beta,
                        dx: g.dx,
                        cut,
                        fit: cusp::fit(&r, plateau.c, plateau.tail_std, g.dx, isotropic),
                    },
                )
            };
            hz_cusps.push(slot);
            let phase = g.members.iter().map(|&(si, _)| spectra.phase(si, hi)).fold(
                PhaseSampling::default(),
                |a, b| PhaseSampling {
                    max_step: a.max_step.max(b.max_step),
                    fraction_above_half_pi: a.fraction_above_half_pi.max(b.fraction_above_half_pi),
                },
            );
            c_weighted += plateau.c * g.lines as f64;
            hz_cuts.push(cut);
            hz_plateaus.push(plateau.c);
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
        cuts.push(hz_cuts);
        plateaus.push(hz_plateaus);
        cusps.push(hz_cusps);
        macfs.push(Macf2d::with_interpolation(slices, interpolation));
        hz_reports.push(HzReport {
            hz,
            theta_l_deg: geometry.theta_l_deg(hz),
            coherent_fraction: c,
            slices: slice_reports,
        });
    }
    Ok(MacfSlices {
        macfs,
        coherent,
        cuts,
        plateaus,
        levels,
        hz_reports,
        cusps,
    })
}

/// The tail mean of group `g`'s pooled MACF at the `hz`-th distinct hz over the lags `tail`,
/// with each block of its sets' lines left out in turn ([`left_out_tail_means`]), from the
/// stage-2 sums of the tail lags alone: per (hz, group) one pass over B blocks × the tail's
/// lags (× the Chebyshev nodes when hz is interpolated), no transform.
fn tail_replicates(
    sets: &[ProfileSet],
    g: &Group,
    spectra: &Spectra,
    hz: usize,
    tail: (usize, usize),
) -> Vec<f64> {
    let parts: Vec<TailSums> = g
        .members
        .iter()
        .map(|&(si, _)| {
            let (total, blocks) = spectra.tail_sums(si, hz, tail.0..tail.1);
            TailSums {
                total,
                lines: sets[si].len(),
                points: sets[si].points(),
                blocks: blocks
                    .into_iter()
                    .zip(&spectra.blocks[si])
                    .map(|(b, range)| (b, range.len()))
                    .collect(),
            }
        })
        .collect();
    left_out_tail_means(tail.0, &parts)
}

/// `r` extended with zeros to `len` lags, so lag-range rules (L/2, L/4, …) apply to the full
/// line length while only the first half was computed.
fn pad_to(r: &[Complex64], len: usize) -> Vec<Complex64> {
    let mut v = r.to_vec();
    v.resize(len.max(r.len()), Complex64::new(0.0, 0.0));
    v
}

/// One summary warning for undersampled phases (PHYSICS.md §3: meaningless as |2k hz Δz| → π).
pub(crate) fn phase_warnings(hz: &[HzReport], warnings: &mut Vec<String>) {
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

/// A plateau accepted only because its tail's drift is within the tail noise (the drift
/// exceeds 10 % of the level) is uncertain by about that drift: one warning, worst case named.
pub(super) fn drift_warnings(hz: &[HzReport], warnings: &mut Vec<String>) {
    let drifting: Vec<(&HzReport, &SliceReport)> = hz
        .iter()
        .flat_map(|h| h.slices.iter().map(move |s| (h, s)))
        .filter(|(_, s)| s.plateau > 0.0 && s.tail_drift.abs() > 0.1 * s.plateau)
        .collect();
    if let Some((h, s)) = drifting.iter().max_by(|a, b| {
        (a.1.tail_drift.abs() / a.1.plateau).total_cmp(&(b.1.tail_drift.abs() / b.1.plateau))
    }) {
        warnings.push(format!(
            "the MACF tail drifts within its noise at {} of {} hz value(s): worst at hz = {:.4} (azimuth {}°), plateau {:.3e} drifting by {:.3e} ({:.0} %) across the tail (scatter {:.1e}); the coherent fraction there is uncertain by about the drift (longer lines would settle it)",
            drifting.len(),
            hz.len(),
            h.hz,
            format_number(s.azimuth_deg),
            s.plateau,
            s.tail_drift,
            100.0 * s.tail_drift.abs() / s.plateau,
            s.tail_std
        ));
    }
}

#[cfg(test)]
mod tests {
    use crate::physics::ProfileSet;
    use crate::physics::predict::tests::request;
    use crate::physics::predict::{PhysicsError, predict};

    /// The route's tail levels (the fast path: the tail lags of every block interpolated in
    /// hz, `left_out_tail_means`) against the slow, obviously correct jackknife: every
    /// leave-one-block-out MACF formed whole by `Pooled::macfs`, its tail mean over the main
    /// run's tail lags, per direction `(B − 1)/B Σ (m_b − m̄)²`, the flat directions added in
    /// quadrature with their line weights. Two directions, one of them measured by two sets
    /// (one reversed, of another length), hz interpolated at Chebyshev nodes.
    #[test]
    fn the_tail_level_standard_error_is_the_jackknife_of_the_replicate_macfs() {
        use super::super::NoProgress;
        use super::super::accuracy::Bandlimit;
        use super::super::angles::Geometry;
        use super::super::sampling::{SamplingOptions, block_layout, set_spectra};
        use super::{CutRule, Pooled, group_by_azimuth, macf_slices, pad_to};
        use crate::physics::macf::{Interpolation, Plateau};
        use crate::physics::synth;
        use num_complex::Complex64;
        // σ = 0.08 um, T = 1 um, λ = 0.5 um: g ≈ 2.4–3.3 over the hz, a plateau of c ≈ 0.04–0.09.
        let set = |label: &str, az: f64, lines: usize, points: usize, seed: u64| {
            let length = points as f64 * 0.0625;
            let z = synth::gaussian_profiles(0.08, 1.0, lines, points, length, seed);
            ProfileSet::new(label, az, "b", 0.0625, &z).unwrap()
        };
        let sets = vec![
            set("a", 0.0, 64, 256, 41),
            set("b", std::f64::consts::PI, 32, 240, 42),
            set("c", std::f64::consts::FRAC_PI_2, 48, 256, 43),
        ];
        let k = std::f64::consts::TAU / 0.5;
        let hz: Vec<f64> = (0..40).map(|i| 0.78 + 0.004 * i as f64).collect();
        let geometry = Geometry {
            angles: Vec::new(),
            hz_values: hz.clone(),
        };
        let groups = group_by_azimuth(&sets).unwrap();
        assert_eq!(groups.len(), 2);
        let opts = SamplingOptions {
            hz_tolerance: Some(1e-10),
            padding: 2.0,
            f32: false,
        };
        for total in [16, 1] {
            let blocks = block_layout(&sets, total);
            let spectra = set_spectra(&sets, k, &hz, &blocks, &opts, &NoProgress);
            assert_eq!(spectra.sampling.scheme, "chebyshev");
            let pooled = Pooled::new(&groups, hz.len(), &spectra);
            let r = pooled.macfs(&sets, &groups, &spectra, None);
            let main = macf_slices(
                &sets,
                &groups,
                &geometry,
                &r,
                &spectra,
                CutRule::Auto(Bandlimit::Auto),
                1,
                Interpolation::Auto,
            )
            .unwrap();
            let points = |g: &super::Group| {
                g.members
                    .iter()
                    .map(|&(si, _)| sets[si].points())
                    .min()
                    .unwrap()
            };
            let tail = |r: &[Complex64], g: &super::Group| {
                let mut r = r.to_vec();
                r.truncate(points(g) / 2 + 1);
                Plateau::estimate(&pad_to(&r, points(g)))
            };
            let replicates: Vec<(usize, Vec<Vec<Vec<Complex64>>>)> = (0..sets.len())
                .flat_map(|si| (0..blocks[si].len()).map(move |b| (si, b)))
                .map(|(si, b)| (si, pooled.macfs(&sets, &groups, &spectra, Some((si, b)))))
                .collect();
            let n_blocks: usize = blocks.iter().map(Vec::len).sum();
            for hi in 0..hz.len() {
                let (mut var, mut weight, mut sum) = (0.0, 0.0, 0.0);
                for (gi, g) in groups.iter().enumerate() {
                    let p = tail(&r[hi][gi], g);
                    assert!(p.flat, "hz {}: the tails of this surface are flat", hz[hi]);
                    let mean_over = |v: &[Complex64]| {
                        v[p.tail.0..p.tail.1].iter().map(|x| x.re).sum::<f64>()
                            / (p.tail.1 - p.tail.0) as f64
                    };
                    let m: Vec<f64> = (replicates.iter())
                        .filter(|(si, _)| g.members.iter().any(|&(s, _)| s == *si))
                        .map(|(_, rep)| mean_over(&rep[hi][gi]))
                        .collect();
                    let b = m.len() as f64;
                    let mbar = m.iter().sum::<f64>() / b;
                    let var_g = if n_blocks >= 8 {
                        (b - 1.0) / b * m.iter().map(|x| (x - mbar).powi(2)).sum::<f64>()
                    } else {
                        p.tail_se.powi(2)
                    };
                    let w = g.lines as f64;
                    var += w * w * var_g;
                    sum += w * p.tail_mean;
                    weight += w;
                }
                let level = main.levels[hi].expect("flat tails give a level");
                let want = var.sqrt() / weight;
                assert!(
                    (level.mean - sum / weight).abs() < 1e-12,
                    "hz {}: {level:?}",
                    hz[hi]
                );
                assert!(
                    (level.se / want - 1.0).abs() < 1e-6,
                    "{total} blocks, hz {}: se {} vs the slow jackknife {want}",
                    hz[hi],
                    level.se
                );
                assert_eq!(level.blocks, if n_blocks >= 8 { n_blocks } else { 0 });
            }
        }
    }

    #[test]
    fn a_plateau_drifting_within_its_noise_is_warned() {
        use super::{HzReport, SliceReport, drift_warnings};
        let slice = |plateau: f64, drift: f64| SliceReport {
            azimuth_deg: 0.0,
            lines: 64,
            bandlimit_um: 1.0,
            plateau,
            tail_mean: plateau,
            tail_std: 0.01,
            tail_drift: drift,
            phase: Default::default(),
        };
        let hz = |h: f64, s: SliceReport| HzReport {
            hz: h,
            theta_l_deg: vec![],
            coherent_fraction: s.plateau,
            slices: vec![s],
        };
        // Flat, drifting but rejected (c = 0), and accepted while drifting by 30 %.
        let reports = vec![
            hz(0.5, slice(0.2, 0.001)),
            hz(0.6, slice(0.0, 0.03)),
            hz(0.7, slice(0.1, -0.03)),
        ];
        let mut w = Vec::new();
        drift_warnings(&reports, &mut w);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].contains("1 of 3 hz") && w[0].contains("hz = 0.7000"),
            "{}",
            w[0]
        );
        assert!(w[0].contains("(30 %)"), "{}", w[0]);
        let mut none = Vec::new();
        drift_warnings(&reports[..2], &mut none);
        assert!(none.is_empty(), "{none:?}");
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
}
