//! Stage 2 of the MACF route: the 1D MPSD autocorrelation sums per (set, hz), sampled in hz
//! either directly or at Chebyshev nodes in q = 2k hz and interpolated ([`set_spectra`],
//! [`MpsdSampling`] says which and with what error bound).

use crate::physics::ProfileSet;
use crate::physics::mpsd::{PhaseSampling, Plans, Workspace, fft_len_for, mpsd_1d_with};
use num_complex::Complex64;
use rayon::prelude::*;
use serde::Serialize;
use std::f64::consts::{FRAC_PI_2, PI};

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

/// Stage 2 of the MACF route: per (set, hz) autocorrelation sums and phase sampling.
///
/// The sums `A(d; q) = Σ_j Σ_n e^{−iq(ζ_j,n+d − ζ_j,n)}` (q = 2k hz, ζ the line-centred
/// heights) are entire functions of q whose "bandwidth" is the largest peak-to-valley PV of a
/// line. When the [`chebyshev_nodes_needed`] count for the requested q range is below the
/// number of distinct hz, the line transforms run only at those Chebyshev nodes and `A` is
/// interpolated (barycentric formula) at each requested hz, with a proven error per MACF value
/// below [`MACF_INTERPOLATION_TOL`]. Phase sampling is always computed exactly per hz.
/// `k` is the wavenumber 2π/λ in rad/um, `hz_values` the distinct hz in increasing order;
/// `allow_interpolation: false` forces per-hz transforms (tests compare the two).
pub(crate) fn set_spectra(
    sets: &[ProfileSet],
    k: f64,
    hz_values: &[f64],
    allow_interpolation: bool,
) -> Spectra {
    let (per, sampling) = sample(sets, k, hz_values, allow_interpolation);
    Spectra {
        per,
        n_hz: hz_values.len(),
        sampling,
    }
}

/// [`set_spectra`]'s work, laid out `set * hz.len() + hz`.
fn sample(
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
pub(crate) struct SetSpectrum {
    pub sums: Vec<Complex64>,
    pub phase: PhaseSampling,
}

/// The result of stage 2: every (set, hz) spectrum and how they were obtained.
pub(crate) struct Spectra {
    /// Laid out `set * n_hz + hz`.
    per: Vec<SetSpectrum>,
    n_hz: usize,
    pub sampling: MpsdSampling,
}

impl Spectra {
    /// The spectrum of set `set` at the `hz`-th distinct hz.
    pub fn get(&self, set: usize, hz: usize) -> &SetSpectrum {
        &self.per[set * self.n_hz + hz]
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
        let req = request(&deg);
        let fast = predict_macf(std::slice::from_ref(&set), &req, true).unwrap();
        let slow = predict_macf(std::slice::from_ref(&set), &req, false).unwrap();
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
