//! What the fit sees of the profiles: per (fit hz, azimuth group) the 1D MPSD projection on the
//! thesis's bins, and the automatic r_max (§7.3). Lengths in um, frequencies in rad/um.
//!
//! Flow per group (sets whose azimuths agree modulo π) and fit hz: 1D MPSDs of every set
//! ([`crate::physics::mpsd`], Eq. 4.4) → raw autocorrelation sums over all lags, per block of
//! lines → pooled unbiased MACF r(d) ([`crate::physics::macf::pooled_macf`]) → coherent plateau
//! c, decided over every fit hz and group at once exactly as the MACF route decides it (tail
//! levels with a jackknife over the blocks, [`crate::physics::macf::TailLevel::pooled`];
//! [`crate::physics::macf::coherent_levels`]), and default bandlimit ([`crate::physics::macf`],
//! §8.4.2) → the input projection
//! `p(ω_n) = dx Σ_{|d|<L} w(d) (r(d) − c) e^{−iω_n d}` at `ω_n = 2πn/W`, n = −N..N−1, with
//! `w = Λ_W` (raw: exactly the periodogram of Eq. 4.4 with the coherent spike `c W sinc²`
//! removed) or `w = Λ_W · taper` (bandlimited inputs, §8.5.2). The same `w` goes to the
//! dictionary ([`super::projection::LagWindow`]), so data and model pass through one estimator.
//!
//! The coherent part is carried separately, as in the MACF route: the facet model holds for
//! the diffuse part of a rough surface (Eq. 6.4).

use super::MicrofacetError;
use super::projection::LagWindow;
use crate::physics::ProfileSet;
use crate::physics::macf::{
    DirectionTail, Plateau, TailLevel, TailSums, bandlimit, coherent_levels, left_out_tail_means,
    pooled_macf,
};
use crate::physics::mpsd::{Forward, PhaseSampling, Plans, Workspace, block_sums, fft_len_for};
use crate::physics::predict::accuracy::DEFAULT_ERROR_BLOCKS;
use crate::physics::predict::sampling::block_layout;
use num_complex::Complex64;
use rayon::prelude::*;
use rustfft::FftPlanner;
use serde::Serialize;
use std::f64::consts::{PI, TAU};

/// Azimuths closer than this (rad, modulo π) are one profile direction.
const AZIMUTH_TOLERANCE: f64 = 1e-6;

/// Fewest lines per profile direction: with fewer, the projection is too noisy to invert
/// (thesis §7.3.2: noise is the main obstacle) — an error rather than a confident wrong answer.
pub const MIN_LINES: usize = 8;

/// Sets measured along one direction β ∈ [0, π) (modulo π).
#[derive(Clone, Debug)]
pub struct Group {
    pub beta: f64,
    /// (set index, reversed: its azimuth is β + π).
    pub members: Vec<(usize, bool)>,
    pub dx: f64,
    pub lines: usize,
    /// Shortest line length among the members, samples; the group's window is `points·dx`.
    pub points: usize,
}

impl Group {
    /// The window W of the group's projection, um.
    pub fn window(&self) -> f64 {
        self.points as f64 * self.dx
    }
}

/// Groups sets by direction modulo π and checks each group is usable.
pub fn group(sets: &[ProfileSet]) -> Result<Vec<Group>, MicrofacetError> {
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
                    return Err(MicrofacetError::MixedSpacing {
                        azimuth_deg: beta.to_degrees(),
                        first: first.label.clone(),
                        first_dx: first.dx(),
                        other: s.label.clone(),
                        other_dx: s.dx(),
                    });
                }
                g.members.push((i, reversed));
                g.lines += s.len();
                g.points = g.points.min(s.points());
            }
            None => groups.push(Group {
                beta,
                members: vec![(i, reversed)],
                dx: s.dx(),
                lines: s.len(),
                points: s.points(),
            }),
        }
    }
    for g in &groups {
        if g.lines < MIN_LINES {
            return Err(MicrofacetError::TooFewLines {
                azimuth_deg: g.beta.to_degrees(),
                lines: g.lines,
                labels: g
                    .members
                    .iter()
                    .map(|&(i, _)| sets[i].label.clone())
                    .collect(),
            });
        }
        let constant = g.members.iter().all(|&(i, _)| {
            sets[i].lines().all(|l| {
                let (lo, hi) = l
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &z| {
                        (a.min(z), b.max(z))
                    });
                hi - lo == 0.0
            })
        });
        if constant {
            return Err(MicrofacetError::ConstantProfiles {
                azimuth_deg: g.beta.to_degrees(),
            });
        }
    }
    Ok(groups)
}

/// The fit's view of one (fit hz, group) pair.
#[derive(Clone, Debug)]
pub struct Slice {
    pub hz: f64,
    pub group: usize,
    /// Input projection at bins n = −N..N−1, um.
    pub p: Vec<f64>,
    /// Lag weight the input went through, for the dictionary.
    pub window: LagWindow,
    /// Coherent plateau c = |E[m]|² (0 when not detected).
    pub coherent: f64,
    /// Default bandlimit, um.
    pub bandlimit_um: f64,
    /// `∫∫ |R_diffuse|² d²d` of the slice revolved, um² (the scale of ‖P̄‖² by Parseval).
    pub macf_energy: f64,
    /// First lag where `|r − c|` falls below `(1 − c)/e`, um: the width scale of the MACF.
    pub correlation_um: f64,
    pub phase: PhaseSampling,
}

/// Computes every (hz, group) slice with `bins_half` = N bins either side (n = −N..N−1).
pub fn slices(
    sets: &[ProfileSet],
    groups: &[Group],
    k: f64,
    hz_values: &[f64],
    bins_half: usize,
    bandlimited: bool,
) -> Result<Vec<Slice>, MicrofacetError> {
    // Autocorrelation sums of every (set, hz), per contiguous block of lines as the MACF route
    // keeps them (`predict::sampling::block_layout`, its default count), both cores: the
    // blocks give the jackknife standard error of the tail levels. Each line is transformed
    // once as before; a block costs one more inverse transform per (set, hz), B − 1 in all
    // beside the N line transforms.
    let blocks = block_layout(sets, DEFAULT_ERROR_BLOCKS);
    let mut plans = Plans::new();
    let forward: Vec<Forward> = sets
        .iter()
        .map(|s| Forward::F64(plans.forward(fft_len_for(s.points()))))
        .collect();
    let inverse: Vec<_> = sets
        .iter()
        .map(|s| plans.inverse(fft_len_for(s.points())))
        .collect();
    let tasks: Vec<(usize, usize)> = (0..sets.len())
        .flat_map(|s| (0..hz_values.len()).map(move |h| (s, h)))
        .collect();
    let a = 2.0 * k;
    // Per (set, hz): the sums of all lines, of each block, and the phase sampling.
    type SetSums = (Vec<Complex64>, Vec<Vec<Complex64>>, PhaseSampling);
    let spectra: Vec<SetSums> = tasks
        .par_iter()
        .map_init(Workspace::default, |ws, &(si, hi)| {
            let set = &sets[si];
            let mut phase = PhaseSampling::default();
            let mut above = 0.0;
            let mut total = vec![Complex64::new(0.0, 0.0); set.points()];
            let per_block: Vec<Vec<Complex64>> = blocks[si]
                .iter()
                .map(|range| {
                    let (mut sums, p) = block_sums(
                        set,
                        range.clone(),
                        a * hz_values[hi],
                        &forward[si],
                        inverse[si].as_ref(),
                        set.points(),
                        ws,
                    );
                    phase.max_step = phase.max_step.max(p.max_step);
                    above += p.fraction_above_half_pi * range.len() as f64;
                    total.iter_mut().zip(&sums).for_each(|(x, y)| *x += y);
                    // A tail ends by half the line: the blocks keep no more.
                    sums.truncate(set.points() / 2 + 1);
                    sums
                })
                .collect();
            phase.fraction_above_half_pi = above / set.len() as f64;
            (total, per_block, phase)
        })
        .collect();
    let spectrum = |si: usize, hi: usize| &spectra[si * hz_values.len() + hi];
    let jobs: Vec<(usize, usize)> = (0..hz_values.len())
        .flat_map(|h| (0..groups.len()).map(move |g| (h, g)))
        .collect();
    let macfs: Vec<(Vec<Complex64>, PhaseSampling)> = jobs
        .par_iter()
        .map(|&(hi, gi)| {
            let g = &groups[gi];
            let parts: Vec<(&[Complex64], usize, usize, bool)> = g
                .members
                .iter()
                .map(|&(si, rev)| {
                    (
                        &spectrum(si, hi).0[..g.points],
                        sets[si].len(),
                        sets[si].points(),
                        rev,
                    )
                })
                .collect();
            let phase = g.members.iter().map(|&(si, _)| spectrum(si, hi).2).fold(
                PhaseSampling::default(),
                |a, b| PhaseSampling {
                    max_step: a.max_step.max(b.max_step),
                    fraction_above_half_pi: a.fraction_above_half_pi.max(b.fraction_above_half_pi),
                },
            );
            (pooled_macf(&parts), phase)
        })
        .collect();
    // The coherent level of each fit hz as the MACF route decides it: the groups' tails pooled
    // with the jackknife over the blocks of lines, kept in a run from the lowest hz
    // (`macf::coherent_levels`), so both routes agree on which plateaus are real.
    let tails: Vec<DirectionTail> = jobs
        .par_iter()
        .zip(&macfs)
        .map(|(&(hi, gi), (r, _))| {
            let g = &groups[gi];
            let plateau = Plateau::estimate(r);
            let (from, to) = plateau.tail;
            let parts: Vec<TailSums> = g
                .members
                .iter()
                .map(|&(si, _)| {
                    let (total, per_block, _) = spectrum(si, hi);
                    TailSums {
                        total: total[from..to].to_vec(),
                        lines: sets[si].len(),
                        points: sets[si].points(),
                        blocks: per_block
                            .iter()
                            .zip(&blocks[si])
                            .map(|(b, range)| (b[from..to].to_vec(), range.len()))
                            .collect(),
                    }
                })
                .collect();
            DirectionTail {
                plateau,
                lines: g.lines,
                left_out: left_out_tail_means(from, &parts),
            }
        })
        .collect();
    let levels: Vec<Option<TailLevel>> = (0..hz_values.len())
        .map(|hi| TailLevel::pooled(&tails[hi * groups.len()..(hi + 1) * groups.len()]))
        .collect();
    let coherent = coherent_levels(hz_values, &levels);
    jobs.par_iter()
        .zip(&macfs)
        .map(|(&(hi, gi), (r, phase))| {
            slice(
                &groups[gi],
                gi,
                r,
                coherent[hi],
                hz_values[hi],
                bins_half,
                bandlimited,
                *phase,
            )
        })
        .collect()
}

/// One slice from the group's pooled unbiased MACF `r` (lags 0..L) and the hz's coherent
/// level `c`.
// The slice's inputs, each independent; a struct would only rename them.
#[allow(clippy::too_many_arguments)]
pub(crate) fn slice(
    g: &Group,
    gi: usize,
    r: &[Complex64],
    c: f64,
    hz: f64,
    bins_half: usize,
    bandlimited: bool,
    phase: PhaseSampling,
) -> Result<Slice, MicrofacetError> {
    let points = r.len();
    let dx = g.dx;
    let w = points as f64 * dx;
    let Some(cut) = bandlimit(r, c) else {
        return Err(MicrofacetError::WindowTooShort {
            azimuth_deg: g.beta.to_degrees(),
            hz,
            half_window_um: w / 2.0,
        });
    };
    let window = LagWindow {
        window: Some(w),
        taper: bandlimited.then_some((cut as f64 * dx, dx)),
    };
    // p(ω_n) by one FFT of length 2L: bin q = 2n is ω = 2πn/W.
    let len = 2 * points;
    let mut buf = vec![Complex64::new(0.0, 0.0); len];
    for (d, v) in r.iter().enumerate() {
        let x = (v - c) * window.weight(d as f64 * dx);
        buf[d] = x;
        if d > 0 {
            buf[len - d] = x.conj();
        }
    }
    FftPlanner::new().plan_fft_forward(len).process(&mut buf);
    let p = (-(bins_half as i64)..bins_half as i64)
        .map(|n| dx * buf[(2 * n).rem_euclid(len as i64) as usize].re)
        .collect();
    // Scales for the regularisers: Parseval of the revolved diffuse slice, and its width.
    let diffuse = |d: usize| (r[d] - c).norm();
    let energy = TAU
        * (0..cut)
            .map(|d| diffuse(d).powi(2) * (d as f64 + 0.5) * dx * dx)
            .sum::<f64>();
    let top = diffuse(0);
    let e_fold = (0..cut)
        .find(|&d| diffuse(d) < top / std::f64::consts::E)
        .unwrap_or(cut);
    Ok(Slice {
        hz,
        group: gi,
        p,
        window,
        coherent: c,
        bandlimit_um: cut as f64 * dx,
        macf_energy: energy,
        correlation_um: (e_fold.max(1)) as f64 * dx,
        phase,
    })
}

/// Where the longest straight segment of the profiles was found (§7.3.3).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StraightSegment {
    /// Length of the segment, um (its half is the automatic r_max).
    pub length_um: f64,
    /// Tolerance: every point lies within this vertical distance of one straight line, um.
    pub tolerance_um: f64,
    pub label: String,
    pub line: usize,
    /// First sample of the segment.
    pub start: usize,
}

/// Longest run of consecutive samples, over every line of every set, that lies within vertical
/// distance `tol` (um) of some straight line — a facet flat to the wavelength scale.
pub fn longest_straight_segment(sets: &[ProfileSet], tol: f64) -> StraightSegment {
    let lines: Vec<(usize, usize)> = sets
        .iter()
        .enumerate()
        .flat_map(|(s, set)| (0..set.len()).map(move |l| (s, l)))
        .collect();
    let best = lines
        .par_iter()
        .map(|&(s, l)| {
            let z = sets[s].line(l);
            let (len, start) = longest_in_line(z, 2.0 * tol);
            ((len.saturating_sub(1)) as f64 * sets[s].dx(), s, l, start)
        })
        .reduce(|| (0.0, 0, 0, 0), |a, b| if b.0 > a.0 { b } else { a });
    StraightSegment {
        length_um: best.0,
        tolerance_um: tol,
        label: sets[best.1].label.clone(),
        line: best.2,
        start: best.3,
    }
}

/// (samples, start) of the longest window of `z` whose minimal vertical strip width is at most
/// `width`. Slides a window one longer than the best so far: straightness is inherited by
/// sub-windows, so this finds the maximum with O(n) window checks.
fn longest_in_line(z: &[f64], width: f64) -> (usize, usize) {
    let n = z.len();
    let mut best = n.min(2);
    let mut start = 0;
    let mut a = 0;
    while a + best < n {
        if strip_width(&z[a..a + best + 1]) <= width {
            best += 1;
            start = a;
        } else {
            a += 1;
        }
    }
    (best, start)
}

/// Minimal vertical width of a strip between two parallel lines containing the points
/// `(i, z_i)`: the minimum over slopes s of `max(z − s i) − min(z − s i)`, a convex piecewise-
/// linear function of s whose breakpoints are the edge slopes of the convex hull.
pub fn strip_width(z: &[f64]) -> f64 {
    if z.len() <= 2 {
        return 0.0;
    }
    let (upper, lower) = hulls(z);
    let edge_slopes = upper
        .windows(2)
        .chain(lower.windows(2))
        .map(|e| (z[e[1]] - z[e[0]]) / (e[1] - e[0]) as f64);
    let mut best = f64::INFINITY;
    for s in edge_slopes {
        let hi = upper
            .iter()
            .map(|&i| z[i] - s * i as f64)
            .fold(f64::NEG_INFINITY, f64::max);
        let lo = lower
            .iter()
            .map(|&i| z[i] - s * i as f64)
            .fold(f64::INFINITY, f64::min);
        best = best.min(hi - lo);
    }
    best.max(0.0)
}

/// Upper and lower convex hulls of `(i, z_i)` (monotone chain), as indices.
fn hulls(z: &[f64]) -> (Vec<usize>, Vec<usize>) {
    // cross > 0: b turns left from a→c... for (a, b, c) with increasing x.
    let cross = |a: usize, b: usize, c: usize| {
        let (ax, bx, cx) = (a as f64, b as f64, c as f64);
        (bx - ax) * (z[c] - z[a]) - (z[b] - z[a]) * (cx - ax)
    };
    let mut upper: Vec<usize> = Vec::new();
    let mut lower: Vec<usize> = Vec::new();
    for i in 0..z.len() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], i) >= 0.0 {
            upper.pop();
        }
        upper.push(i);
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], i) <= 0.0 {
            lower.pop();
        }
        lower.push(i);
    }
    (upper, lower)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Slow reference: golden-section search on the convex width(s).
    fn width_by_search(z: &[f64]) -> f64 {
        let w = |s: f64| {
            let v: Vec<f64> = z
                .iter()
                .enumerate()
                .map(|(i, y)| y - s * i as f64)
                .collect();
            v.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
                - v.iter().cloned().fold(f64::INFINITY, f64::min)
        };
        let (mut a, mut b) = (-100.0, 100.0);
        for _ in 0..300 {
            let m1 = a + (b - a) * 0.381_966;
            let m2 = a + (b - a) * 0.618_034;
            if w(m1) < w(m2) { b = m2 } else { a = m1 }
        }
        w((a + b) / 2.0)
    }

    #[test]
    fn the_fit_keeps_the_plateaus_the_macf_route_keeps() {
        // gauss-g5 lines (σ = 0.098 um, T = 1.5 um, 40 um) in two directions, 96 and 64 lines:
        // c = e^{−g} ≈ 0.004–0.03 over the angles, near the threshold at the higher hz. Both
        // routes take one decision (block-jackknife levels, run from the lowest hz): the same
        // coherent level at every hz, some kept and some not.
        use crate::physics::predict::{Accuracy, Method, PredictRequest, predict};
        use crate::physics::synth;
        let (sigma, t, points, length) = (0.098, 1.5, 1024, 40.0);
        let dx = length / points as f64;
        let make = |az: f64, lines: usize, seed: u64| {
            let z = synth::gaussian_profiles(sigma, t, lines, points, length, seed);
            ProfileSet::new(format!("g{seed}"), az, "b", dx, &z).unwrap()
        };
        let sets = vec![
            make(0.0, 96, 9101),
            make(std::f64::consts::FRAC_PI_2, 64, 9102),
        ];
        let req = PredictRequest {
            method: Method::Macf,
            theta_v: 24.6_f64.to_radians(),
            theta_l: [
                -56.0_f64, -50.0, -44.0, -38.0, -32.0, -26.0, -24.6, -20.0, -14.0, -8.0, -2.0,
            ]
            .iter()
            .map(|d| d.to_radians())
            .collect(),
            wavelength: 0.5,
            index: Complex64::new(0.8126, 6.0481),
            azimuths: vec![0.0],
            interpolation: Default::default(),
            accuracy: Accuracy::exact(),
            microfacet: Default::default(),
        };
        let p = predict(&sets, &req).unwrap();
        let hz: Vec<f64> = p.report.hz.iter().map(|h| h.hz).collect();
        let groups = group(&sets).unwrap();
        let k = TAU / 0.5;
        let fit = slices(&sets, &groups, k, &hz, 64, false).unwrap();
        let (mut kept, mut rejected) = (0, 0);
        for h in &p.report.hz {
            let mine: Vec<&Slice> = fit.iter().filter(|s| s.hz == h.hz).collect();
            assert_eq!(mine.len(), 2);
            for s in mine {
                assert!(
                    (s.coherent - h.coherent_fraction).abs()
                        <= 1e-9 * h.coherent_fraction.max(1e-3),
                    "hz {}: fit c {} vs macf c {}",
                    h.hz,
                    s.coherent,
                    h.coherent_fraction
                );
            }
            if h.coherent_fraction > 0.0 {
                kept += 1
            } else {
                rejected += 1
            }
        }
        eprintln!("{kept} hz kept, {rejected} rejected");
        assert!(kept > 0 && rejected > 0, "{kept} kept, {rejected} rejected");
    }

    #[test]
    fn strip_width_matches_a_direct_minimisation() {
        let mut seed = 1u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for n in [3usize, 4, 7, 20, 64] {
            for _ in 0..20 {
                let slope = 3.0 * rnd();
                let z: Vec<f64> = (0..n).map(|i| slope * i as f64 + rnd()).collect();
                let (a, b) = (strip_width(&z), width_by_search(&z));
                assert!((a - b).abs() < 1e-9, "n {n}: {a} vs {b}");
            }
        }
        assert_eq!(strip_width(&[1.0, 2.0, 3.0, 4.0]), 0.0);
    }

    #[test]
    fn longest_segment_is_found_on_a_polyline() {
        // A tent: 0..40 rising (straight), 40..100 falling, then noise-free flat 100..130.
        let z: Vec<f64> = (0..130)
            .map(|i| {
                let i = i as f64;
                if i <= 40.0 {
                    0.1 * i
                } else if i <= 100.0 {
                    4.0 - 0.05 * (i - 40.0)
                } else {
                    1.0 + 0.3 * ((i - 100.0) * 0.7).sin()
                }
            })
            .collect();
        let (len, start) = longest_in_line(&z, 1e-9);
        assert_eq!((len, start), (61, 40));
        let set = ProfileSet::new("tent", 0.0, "b", 0.5, &[z.clone(), z]).unwrap();
        let s = longest_straight_segment(&[set], 1e-9 / 2.0);
        assert!((s.length_um - 30.0).abs() < 1e-12, "{s:?}");
    }
}
