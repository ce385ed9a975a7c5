//! Stage 2 of the MACF route: the 1D MPSD autocorrelation sums per (set, hz), sampled in hz
//! either directly or at Chebyshev nodes in q = 2k hz and interpolated ([`set_spectra`],
//! [`MpsdSampling`] says which and with what error bound).

use crate::physics::ProfileSet;
use crate::physics::mpsd::{
    Forward, PhaseSampling, Plans, Workspace, block_sums, fft_len_at_least, forward_plan,
};
use num_complex::Complex64;
use rayon::prelude::*;
use serde::Serialize;
use std::f64::consts::{FRAC_PI_2, PI};
use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};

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

/// What stage 2 is asked to do (resolved from the request's [`super::accuracy::Accuracy`]).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct SamplingOptions {
    /// `None`: per-hz transforms; else the bound under which hz may be interpolated.
    pub hz_tolerance: Option<f64>,
    /// FFT length ≥ padding × points.
    pub padding: f64,
    /// Line transforms in f32 (sums still accumulated in f64).
    pub f32: bool,
}

/// Contiguous blocks of lines per set for the jackknife: `total` blocks spread over the sets
/// in proportion to their lines (at least one per set, at most one per line). Contiguous so
/// that neighbouring scan lines, which may be correlated, fall in the same block.
pub(crate) fn block_layout(sets: &[ProfileSet], total: usize) -> Vec<Vec<Range<usize>>> {
    let lines: usize = sets.iter().map(ProfileSet::len).sum();
    sets.iter()
        .map(|s| {
            let n = s.len();
            let b = ((total * n) as f64 / lines.max(1) as f64).round() as usize;
            let b = b.clamp(1, n);
            (0..b).map(|i| (i * n / b)..((i + 1) * n / b)).collect()
        })
        .collect()
}

/// Stage 2 of the MACF route: per (set, hz, block) autocorrelation sums and per (set, hz)
/// phase sampling.
///
/// The sums `A(d; q) = Σ_j Σ_n e^{−iq(ζ_j,n+d − ζ_j,n)}` (q = 2k hz, ζ the line-centred
/// heights) are entire functions of q whose "bandwidth" is the largest peak-to-valley PV of a
/// line. When the [`chebyshev_nodes_needed`] count for the requested q range and tolerance is
/// below the number of distinct hz, the line transforms run only at those Chebyshev nodes and
/// `A` is interpolated (barycentric formula) at each requested hz, with a proven error per
/// MACF value below the tolerance. Phase sampling is always computed exactly per hz.
/// `k` is the wavenumber 2π/λ in rad/um, `hz_values` the distinct hz in increasing order,
/// `blocks` the line ranges of [`block_layout`] (their sums are kept apart for the jackknife).
pub(crate) fn set_spectra(
    sets: &[ProfileSet],
    k: f64,
    hz_values: &[f64],
    blocks: &[Vec<Range<usize>>],
    opts: &SamplingOptions,
    progress: &dyn super::Progress,
) -> Spectra {
    let mut plans = Plans::new();
    let lens: Vec<usize> = sets
        .iter()
        .map(|s| fft_len_at_least((opts.padding * s.points() as f64).ceil() as usize))
        .collect();
    let forward: Vec<Forward> = lens
        .iter()
        .map(|&m| forward_plan(&mut plans, m, opts.f32))
        .collect();
    let inverse: Vec<_> = lens.iter().map(|&m| plans.inverse(m)).collect();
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
    let chebyshev = opts
        .hz_tolerance
        .map(|tol| chebyshev_nodes_needed(pv * half, tol))
        .filter(|&(nodes, _)| half > 0.0 && nodes < hz_values.len());
    // Runs the transforms of every (set, q) pair, both cores: per block sums, and the phase
    // sampling over all lines of the set.
    let transform = |q: &[f64]| -> Vec<(Vec<Vec<Complex64>>, PhaseSampling)> {
        let tasks: Vec<(usize, usize)> = (0..sets.len())
            .flat_map(|s| (0..q.len()).map(move |h| (s, h)))
            .collect();
        let done = AtomicUsize::new(0);
        let lines_total: usize = sets.iter().map(ProfileSet::len).sum::<usize>() * q.len();
        tasks
            .par_iter()
            .map_init(Workspace::default, |ws, &(si, qi)| {
                let set = &sets[si];
                let keep = set.points() / 2 + 2;
                let mut phase = PhaseSampling::default();
                let mut above = 0.0;
                let sums = blocks[si]
                    .iter()
                    .map(|range| {
                        let (sums, p) = block_sums(
                            set,
                            range.clone(),
                            q[qi],
                            &forward[si],
                            inverse[si].as_ref(),
                            keep,
                            ws,
                        );
                        phase.max_step = phase.max_step.max(p.max_step);
                        above += p.fraction_above_half_pi * range.len() as f64;
                        sums
                    })
                    .collect();
                phase.fraction_above_half_pi = above / set.len() as f64;
                let now = done.fetch_add(set.len(), Ordering::Relaxed) + set.len();
                progress.update("line transforms", now, lines_total);
                (sums, phase)
            })
            .collect()
    };
    let n_sets = sets.len();
    let Some((nodes, bound)) = chebyshev else {
        let q: Vec<f64> = hz_values.iter().map(|h| a * h).collect();
        let out = transform(&q);
        let mut per_set: Vec<Vec<Vec<Vec<Complex64>>>> = vec![Vec::new(); n_sets];
        let mut phase = vec![Vec::new(); n_sets];
        for (i, (sums, p)) in out.into_iter().enumerate() {
            per_set[i / q.len()].push(sums);
            phase[i / q.len()].push(p);
        }
        let coeff = (0..hz_values.len()).map(|h| vec![(h, 1.0)]).collect();
        return Spectra::new(
            per_set,
            coeff,
            phase,
            blocks.to_vec(),
            MpsdSampling {
                scheme: "direct".into(),
                transforms_per_set: hz_values.len(),
                macf_error_bound: 0.0,
            },
        );
    };
    // Chebyshev points of the first kind in q, and their barycentric weights.
    let angle = |j: usize| PI * (2 * j + 1) as f64 / (2 * nodes) as f64;
    let q_nodes: Vec<f64> = (0..nodes)
        .map(|j| (q_lo + q_hi) / 2.0 + half * angle(j).cos())
        .collect();
    let weights: Vec<f64> = (0..nodes)
        .map(|j| if j % 2 == 0 { 1.0 } else { -1.0 } * angle(j).sin())
        .collect();
    let out = transform(&q_nodes);
    let mut per_set: Vec<Vec<Vec<Vec<Complex64>>>> = vec![Vec::new(); n_sets];
    for (i, (sums, _)) in out.into_iter().enumerate() {
        per_set[i / nodes].push(sums);
    }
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
    let phase: Vec<Vec<PhaseSampling>> = steps
        .iter()
        .map(|d| {
            hz_values
                .iter()
                .map(|&hz| {
                    let q = a * hz;
                    let limit = FRAC_PI_2 / q;
                    let above = d.len() - d.partition_point(|&x| x <= limit);
                    PhaseSampling {
                        max_step: q * d.last().copied().unwrap_or(0.0),
                        fraction_above_half_pi: above as f64 / d.len().max(1) as f64,
                    }
                })
                .collect()
        })
        .collect();
    let coeff: Vec<Vec<(usize, f64)>> = hz_values
        .iter()
        .map(|&hz| {
            let q = a * hz;
            match q_nodes.iter().position(|&qn| qn == q) {
                Some(j) => vec![(j, 1.0)],
                None => {
                    let terms: Vec<f64> =
                        (0..nodes).map(|j| weights[j] / (q - q_nodes[j])).collect();
                    let total: f64 = terms.iter().sum();
                    terms
                        .iter()
                        .enumerate()
                        .map(|(j, t)| (j, t / total))
                        .collect()
                }
            }
        })
        .collect();
    Spectra::new(
        per_set,
        coeff,
        phase,
        blocks.to_vec(),
        MpsdSampling {
            scheme: "chebyshev".into(),
            transforms_per_set: nodes,
            macf_error_bound: bound,
        },
    )
}

/// The result of stage 2: per (set, node, block) autocorrelation sums at the transformed q
/// values (the requested hz, or Chebyshev nodes), the coefficients that give each requested
/// hz from them, and per (set, hz) phase sampling.
pub(crate) struct Spectra {
    /// `[set][node][block]`, lags 0..points/2+2.
    nodes: Vec<Vec<Vec<Vec<Complex64>>>>,
    /// `[set][node]`: the sum over blocks.
    totals: Vec<Vec<Vec<Complex64>>>,
    /// `[hz]`: (node, coefficient) pairs.
    coeff: Vec<Vec<(usize, f64)>>,
    /// `[set][hz]`.
    phase: Vec<Vec<PhaseSampling>>,
    /// `[set]`: the line ranges of the blocks.
    pub blocks: Vec<Vec<Range<usize>>>,
    pub sampling: MpsdSampling,
}

impl Spectra {
    fn new(
        nodes: Vec<Vec<Vec<Vec<Complex64>>>>,
        coeff: Vec<Vec<(usize, f64)>>,
        phase: Vec<Vec<PhaseSampling>>,
        blocks: Vec<Vec<Range<usize>>>,
        sampling: MpsdSampling,
    ) -> Spectra {
        let totals = nodes
            .iter()
            .map(|per_node| {
                per_node
                    .iter()
                    .map(|per_block| {
                        let mut t = per_block[0].clone();
                        for b in &per_block[1..] {
                            t.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                        }
                        t
                    })
                    .collect()
            })
            .collect();
        Spectra {
            nodes,
            totals,
            coeff,
            phase,
            blocks,
            sampling,
        }
    }

    /// The sums at the `hz`-th distinct hz over the lags `lags` (all kept lags when `None`),
    /// from the sums `at(node)` of every transformed node.
    fn combine<'a>(
        &self,
        hz: usize,
        lags: Option<Range<usize>>,
        at: impl Fn(usize) -> &'a [Complex64],
    ) -> Vec<Complex64> {
        let terms = &self.coeff[hz];
        let part = |j: usize| {
            let v = at(j);
            match &lags {
                Some(r) => &v[r.start.min(v.len())..r.end.min(v.len())],
                None => v,
            }
        };
        let mut out = part(terms[0].0)
            .iter()
            .map(|v| v * terms[0].1)
            .collect::<Vec<_>>();
        for &(j, c) in &terms[1..] {
            out.iter_mut().zip(part(j)).for_each(|(o, v)| *o += v * c);
        }
        out
    }

    /// Autocorrelation sums of every line of set `set` at the `hz`-th distinct hz.
    pub fn total(&self, set: usize, hz: usize) -> Vec<Complex64> {
        self.combine(hz, None, |j| &self.totals[set][j])
    }

    /// The sums of block `block` of set `set` alone at the `hz`-th distinct hz.
    pub fn block(&self, set: usize, hz: usize, block: usize) -> Vec<Complex64> {
        self.combine(hz, None, |j| &self.nodes[set][j][block])
    }

    /// [`Spectra::total`] and every [`Spectra::block`] of set `set` over the lags `lags` only
    /// (a tail: interpolating just those in hz costs that fraction of the whole).
    pub fn tail_sums(
        &self,
        set: usize,
        hz: usize,
        lags: Range<usize>,
    ) -> (Vec<Complex64>, Vec<Vec<Complex64>>) {
        let total = self.combine(hz, Some(lags.clone()), |j| &self.totals[set][j]);
        let blocks = (0..self.blocks[set].len())
            .map(|b| self.combine(hz, Some(lags.clone()), |j| &self.nodes[set][j][b]))
            .collect();
        (total, blocks)
    }

    /// Phase sampling of set `set` at the `hz`-th distinct hz.
    pub fn phase(&self, set: usize, hz: usize) -> PhaseSampling {
        self.phase[set][hz]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::predict::predict_macf;
    use crate::physics::predict::tests::request;
    use crate::physics::synth;

    #[test]
    fn chebyshev_sampling_in_hz_agrees_with_direct_transforms() {
        let (points, length) = (1024, 20.0);
        let lines = synth::gaussian_profiles(0.2, 1.0, 64, points, length, 12);
        let set = ProfileSet::new("g", 0.0, "b", length / points as f64, &lines).unwrap();
        let deg: Vec<f64> = (0..=140).map(|i| -60.0 + 0.5 * i as f64).collect();
        let mut req = request(&deg);
        req.accuracy = crate::physics::Accuracy::exact();
        let fast = predict_macf(std::slice::from_ref(&set), &req).unwrap();
        req.accuracy.hz = crate::physics::HzSampling::PerHz;
        let slow = predict_macf(std::slice::from_ref(&set), &req).unwrap();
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
}
