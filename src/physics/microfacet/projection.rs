//! Projections `prj_β Ψ_jkl` of the dictionary onto a profile direction, computed in 1D
//! (PHYSICS.md §5; thesis Eq. 4.3, 7.1).
//!
//! The projection of a 2D MPSD along the direction perpendicular to β is the 1D transform of
//! its MACF's slice along β (projection-slice theorem). An element's MACF is
//! `B̌_j(|d|) K_kl(d)` (see [`super::dictionary`]), so along β
//! `prj_β Ψ_jkl(ω) = ∫ w(d) B̌_j(|d|) K_kl(d; β) e^{−iωd} dd`, with `B̌_j` the disk's lens area
//! (compact support |d| ≤ 2r_j) and `K_kl(d; β) = ∫ A_l(α) e^{i h tanθ_k d cos(α−β)} dα` — the
//! shift `h s(θ_k, α)` of the 2D function shifts its projection by the shift's component
//! along β. `w(d)` is the weight the data went through ([`LagWindow`]: the scan window
//! `Λ_W = 1 − |d|/W` and, for bandlimited inputs, the bandlimit taper), so model and data see
//! the same estimator. Units: um (per unit length), like `p_β`.
//!
//! The lag integral runs on a grid `d_m = mδ` as one FFT of length M per element, giving the
//! values at `ω_q = 2πq/(Mδ)`; with `Mδ = W` these are the thesis's bins `ω_n = 2πn/W`.

use super::dictionary::{Azimuth, Dictionary};
use num_complex::Complex64;
use rustfft::Fft;

/// Lag grid of the 1D transforms: spacing δ (um), FFT length M, bins at `ω_q = 2πq/(Mδ)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LagGrid {
    pub delta: f64,
    pub len: usize,
}

impl LagGrid {
    /// The grid with period `period` (um; the scan window W for the thesis's bins) whose
    /// spacing is at most `max_delta`, of a length that rustfft handles fast (2^a 3^b).
    pub fn with_period(period: f64, max_delta: f64, min_len: usize) -> LagGrid {
        let want = ((period / max_delta).ceil() as usize).max(min_len).max(8);
        let len = smooth_len(want);
        LagGrid {
            delta: period / len as f64,
            len,
        }
    }
    /// Frequency of bin `q` (may be negative), rad/um.
    pub fn omega(&self, q: i64) -> f64 {
        std::f64::consts::TAU * q as f64 / (self.len as f64 * self.delta)
    }
}

/// Smallest 2^a 3^b ≥ n.
pub fn smooth_len(n: usize) -> usize {
    let mut best = n.next_power_of_two();
    let mut p3 = 1usize;
    while p3 < best {
        let mut v = p3;
        while v < n {
            v *= 2;
        }
        best = best.min(v);
        p3 *= 3;
    }
    best
}

/// Lag-domain weight applied to model and data alike.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LagWindow {
    /// Scan window W (um): `Λ_W(d) = max(0, 1 − |d|/W)`. `None`: no window (infinite scan).
    pub window: Option<f64>,
    /// Bandlimit taper `(end, ramp)` (um): 1 up to `end − ramp`, linear to 0 at `end`, 0
    /// beyond — the MACF route's truncation of the slice (§8.4.2).
    pub taper: Option<(f64, f64)>,
}

impl LagWindow {
    pub fn weight(&self, d: f64) -> f64 {
        let d = d.abs();
        let mut w = match self.window {
            Some(win) => (1.0 - d / win).max(0.0),
            None => 1.0,
        };
        if let Some((end, ramp)) = self.taper {
            w *= ((end - d) / ramp).clamp(0.0, 1.0);
        }
        w
    }
}

/// Projects every element onto direction `beta` (rad) at half-vector height `hz` for
/// wavenumber `k` (rad/um), returning the values at the FFT bins `bins` (signed), column-major:
/// `out[e * bins.len() + b]` for element e. `fft` is a forward plan of length `grid.len`.
///
/// # Panics
/// If `fft.len() != grid.len` or the largest disk's support 2·r_max does not fit in half the
/// grid's period (programmer error: the caller sizes the grid).
#[allow(clippy::too_many_arguments)]
pub fn project(
    dict: &Dictionary,
    hz: f64,
    k: f64,
    beta: f64,
    grid: LagGrid,
    window: LagWindow,
    bins: &[i64],
    fft: &dyn Fft<f64>,
) -> Vec<f64> {
    let mut out = vec![0.0; dict.len() * bins.len()];
    let shapes = shape_table(dict, grid);
    for slant in 0..dict.slopes().len() {
        project_slant(
            dict, &shapes, slant, hz, k, beta, grid, window, bins, fft, &mut out,
        );
    }
    out
}

/// `B̌_j(d_m)` for every shape on the lag grid, m = 0..=2r_j/δ: `table[j][m]`.
pub fn shape_table(dict: &Dictionary, grid: LagGrid) -> Vec<Vec<f64>> {
    (0..dict.radii().len())
        .map(|j| {
            let m_j = (2.0 * dict.radii()[j] / grid.delta).ceil() as usize;
            (0..=m_j)
                .map(|m| dict.shape_acf(j, m as f64 * grid.delta))
                .collect()
        })
        .collect()
}

/// [`project`] for the elements of one slant; writes their columns into `out` (laid out as in
/// [`project`]). `shapes` is [`shape_table`] for `grid`.
#[allow(clippy::too_many_arguments)]
pub fn project_slant(
    dict: &Dictionary,
    shapes: &[Vec<f64>],
    slant: usize,
    hz: f64,
    k: f64,
    beta: f64,
    grid: LagGrid,
    window: LagWindow,
    bins: &[i64],
    fft: &dyn Fft<f64>,
    out: &mut [f64],
) {
    let m_len = grid.len;
    assert_eq!(fft.len(), m_len, "FFT length must match the lag grid");
    let support = 2.0 * dict.r_max();
    let m_max = (support / grid.delta).ceil() as usize + 1;
    assert!(
        2 * m_max < m_len,
        "lag grid period {} um too short for disks of diameter {support} um",
        m_len as f64 * grid.delta
    );
    // h = −2k hz (§6.2); the slice of the shift's phase along β is z = h tanθ d cos(α − β).
    let h = -2.0 * k * hz;
    let slope = dict.slopes()[slant];
    // K(d_m) for every azimuthal function, m = 0..m_max, times the lag weight.
    let n_az = if dict.n_alpha() > 1 {
        1 + dict.n_alpha()
    } else {
        1
    };
    let mut kernel = if slope == 0.0 {
        let mut k = vec![Complex64::new(0.0, 0.0); (m_max + 1) * n_az];
        for m in 0..=m_max {
            k[m * n_az] = Complex64::new(std::f64::consts::TAU, 0.0);
        }
        k
    } else {
        dict.azimuthal_kernel(h * slope * grid.delta, beta, m_max)
    };
    for m in 0..=m_max {
        let w = window.weight(m as f64 * grid.delta);
        for v in &mut kernel[m * n_az..(m + 1) * n_az] {
            *v *= w;
        }
    }
    let mut buf = vec![Complex64::new(0.0, 0.0); m_len];
    let mut scratch = vec![Complex64::new(0.0, 0.0); fft.get_inplace_scratch_len()];
    let nb = bins.len();
    for (e, el) in dict.elements().iter().enumerate() {
        if el.slant != slant {
            continue;
        }
        let a = match el.azimuth {
            Azimuth::All => 0,
            Azimuth::Hat(l) => 1 + l,
        };
        let shape = &shapes[el.shape];
        let m_j = (shape.len() - 1).min(m_max);
        buf.iter_mut().for_each(|b| *b = Complex64::new(0.0, 0.0));
        for m in 0..=m_j {
            let g = kernel[m * n_az + a] * shape[m];
            buf[m] = g;
            if m > 0 {
                // The MACF is Hermitian: R(−d) = conj R(d).
                buf[m_len - m] = g.conj();
            }
        }
        fft.process_with_scratch(&mut buf, &mut scratch);
        let col = &mut out[e * nb..(e + 1) * nb];
        for (c, &q) in col.iter_mut().zip(bins) {
            let i = q.rem_euclid(m_len as i64) as usize;
            *c = grid.delta * buf[i].re;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::model::{RadialTable, Rings, psi_tabulated};
    use super::*;
    use rustfft::FftPlanner;
    use std::f64::consts::{PI, TAU};

    #[test]
    fn smooth_lengths() {
        assert_eq!(smooth_len(1000), 1024);
        assert_eq!(smooth_len(1500), 1536);
        assert_eq!(smooth_len(2049), 2187);
        let g = LagGrid::with_period(80.0, 0.03, 512);
        assert_eq!(g.len, 2916);
        assert!((g.omega(1) - TAU / 80.0).abs() < 1e-15);
    }

    #[test]
    fn one_d_projection_matches_a_brute_force_two_d_projection() {
        // λ = 1 um keeps the J1²/u² tails short enough for a brute-force v integral.
        let dict = Dictionary::new(1.0, 2.5, 2, 3, 2);
        let (k, hz, beta) = (TAU / 1.0, 0.8, 0.3);
        let grid = LagGrid {
            delta: 0.01,
            len: 1 << 15,
        };
        let window = LagWindow {
            window: None,
            taper: None,
        };
        let bins: Vec<i64> = vec![-700, -260, 0, 120, 455];
        let mut planner = FftPlanner::new();
        let fft = planner.plan_fft_forward(grid.len);
        let cols = project(&dict, hz, k, beta, grid, window, &bins, fft.as_ref());
        // Brute force: prj_β Ψ(ω) = ∫ Ψ(ω ê_β + v ê_⊥) dv/2π, Ψ by ring sums over tabulated
        // B_j (checked against direct J1 sums in `model`).
        let table = RadialTable::new(&dict, 200.0);
        let rings = Rings::new(&dict, hz, k, 6.0);
        let (cb, sb) = (beta.cos(), beta.sin());
        let (vmax, dv) = (100.0, 0.04);
        let nv = (2.0 * vmax / dv) as usize;
        let peak = cols.iter().cloned().fold(0.0, f64::max);
        let mut worst = 0.0_f64;
        for (b, &q) in bins.iter().enumerate() {
            let w = grid.omega(q);
            let mut sums = vec![0.0; dict.len()];
            let mut vals = vec![0.0; dict.len()];
            for i in 0..nv {
                let v = -vmax + (i as f64 + 0.5) * dv;
                let u = [w * cb - v * sb, w * sb + v * cb];
                psi_tabulated(&dict, &table, &rings, u, &mut vals);
                for (s, x) in sums.iter_mut().zip(&vals) {
                    *s += x * dv / TAU;
                }
            }
            for (e, s) in sums.iter().enumerate() {
                let got = cols[e * bins.len() + b];
                worst = worst.max((got - s).abs() / peak);
                assert!(
                    (got - s).abs() < 1e-3 * peak,
                    "element {:?} at ω = {w:.3}: 1D {got:.6e} vs 2D {s:.6e} (peak {peak:.3e})",
                    dict.elements()[e]
                );
            }
        }
        eprintln!("1D vs brute-force 2D projection: worst {worst:.2e} of the peak");
        // The projection conserves the sum rule: Σ_q prj(ω_q) Δω/2π = ∫ Ψ d²u/(2π)² (at d = 0).
        let all: Vec<i64> = (-(1 << 14)..(1 << 14)).collect();
        let cols = project(&dict, hz, k, beta, grid, window, &all, fft.as_ref());
        let dw = grid.omega(1);
        for (e, el) in dict.elements().iter().enumerate() {
            let s: f64 = cols[e * all.len()..(e + 1) * all.len()].iter().sum::<f64>() * dw / TAU;
            let want = dict.element_mass(*el);
            assert!((s / want - 1.0).abs() < 1e-9, "{el:?}: {s} vs {want}");
        }
        let _ = PI;
    }
}
