//! 1D modulated power spectral densities of scan lines (thesis Eq. 4.4, PHYSICS.md §3).
//!
//! For a [`ProfileSet`] of N lines of L samples (spacing dx, W = L·dx) and a half-vector height
//! `hz`, the modulation `m_j(x_n) = exp(−2i k hz z_j(x_n))` of every line is zero-padded to
//! `M ≥ 2L` points (so the inverse transform is the linear, not circular, autocorrelation) and
//! transformed with `F(ω_q) = dx Σ_n m(x_n) e^{−iω_q x_n}`, `ω_q = 2πq/(M dx)` in FFT order.
//! The result [`Mpsd1d::p`] is the per-unit-length estimate `p(ω) = (1/(N W)) Σ_j |F_j(ω)|²`
//! (um), with the exact sum rule `Σ_q p(ω_q) Δω/2π = 1` because |m| = 1.
//!
//! Each line's mean height is subtracted before forming the phase: a constant multiplies m by a
//! unit-modulus constant, so |F|² is unchanged, but the phases stay small and precise. Per-line
//! offsets (drift) therefore cancel exactly, as they must (thesis §4.1).
//!
//! Hot path: one FFT plan per length, reused; callers own a [`Workspace`] per thread; the
//! phase factors use a vectorisable sincos (`fast_sincos`) instead of libm.

use super::ProfileSet;
use rustfft::num_complex::{Complex32, Complex64};
use rustfft::{Fft, FftPlanner};
use serde::Serialize;
use std::collections::HashMap;
use std::sync::Arc;

/// How well the phase `2k hz z` is sampled along the lines (PHYSICS.md §3): the estimate is
/// meaningless where one sample step changes the phase by nearly π.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PhaseSampling {
    /// Largest `|2k hz (z_{n+1} − z_n)|`, rad.
    pub max_step: f64,
    /// Fraction of steps with `|2k hz Δz| > π/2`.
    pub fraction_above_half_pi: f64,
}

/// 1D MPSD estimate of one profile set at one `hz` (see module docs).
#[derive(Clone, Debug)]
pub struct Mpsd1d {
    /// Sample spacing, um.
    pub dx: f64,
    /// Points per line (L).
    pub points: usize,
    /// Number of lines (N).
    pub lines: usize,
    /// `p(ω_q)`, um, FFT order (q = 0, 1, …, M/2, then negative frequencies).
    pub p: Vec<f64>,
    pub phase: PhaseSampling,
}

impl Mpsd1d {
    /// FFT length M.
    pub fn fft_len(&self) -> usize {
        self.p.len()
    }
    /// Frequency of bin `q`, rad/um.
    pub fn omega(&self, q: usize) -> f64 {
        let m = self.p.len();
        let signed = if q <= m / 2 {
            q as f64
        } else {
            q as f64 - m as f64
        };
        2.0 * std::f64::consts::PI * signed / (m as f64 * self.dx)
    }
    /// `Σ_q p(ω_q) Δω/2π` — 1 up to rounding (the sum rule).
    pub fn integral(&self) -> f64 {
        self.p.iter().sum::<f64>() / (self.p.len() as f64 * self.dx)
    }
    /// Raw autocorrelation sums `A(d) = Σ_j Σ_n m_j(x_n + d) m_j*(x_n)` for lags d = 0..L−1
    /// (samples), from `p` by one inverse FFT of length M (`ifft` must have that length).
    pub fn autocorrelation_sums(
        &self,
        ifft: &dyn Fft<f64>,
        scratch: &mut Vec<Complex64>,
    ) -> Vec<Complex64> {
        let m = self.p.len();
        assert_eq!(ifft.len(), m, "inverse FFT length must match the spectrum");
        let mut buf: Vec<Complex64> = self.p.iter().map(|&v| Complex64::new(v, 0.0)).collect();
        scratch.resize(ifft.get_inplace_scratch_len(), Complex64::new(0.0, 0.0));
        ifft.process_with_scratch(&mut buf, scratch);
        // Σ_j|F_j|² = p N W / dx², and the unnormalised inverse FFT of Σ|F|² is M·A (module docs).
        let w = self.points as f64 * self.dx;
        let scale = self.lines as f64 * w / (self.dx * self.dx * m as f64);
        buf.truncate(self.points);
        buf.iter_mut().for_each(|c| *c *= scale);
        buf
    }
}

/// Smallest FFT length ≥ 2·points of the form 2^a 3^b (fast in rustfft).
pub fn fft_len_for(points: usize) -> usize {
    fft_len_at_least(2 * points)
}

/// Smallest length ≥ `want` of the form 2^a 3^b (fast in rustfft).
pub fn fft_len_at_least(want: usize) -> usize {
    let want = want.max(1);
    let mut best = want.next_power_of_two();
    let mut p3 = 1usize;
    while p3 < best {
        let mut v = p3;
        while v < want {
            v *= 2;
        }
        best = best.min(v);
        p3 *= 3;
    }
    best
}

/// FFT plans by length, forward and inverse, shared across threads.
pub struct Plans {
    planner: FftPlanner<f64>,
    forward: HashMap<usize, Arc<dyn Fft<f64>>>,
    inverse: HashMap<usize, Arc<dyn Fft<f64>>>,
}

impl Default for Plans {
    fn default() -> Self {
        Plans {
            planner: FftPlanner::new(),
            forward: HashMap::new(),
            inverse: HashMap::new(),
        }
    }
}

impl Plans {
    pub fn new() -> Self {
        Plans::default()
    }
    pub fn forward(&mut self, len: usize) -> Arc<dyn Fft<f64>> {
        let planner = &mut self.planner;
        self.forward
            .entry(len)
            .or_insert_with(|| planner.plan_fft_forward(len))
            .clone()
    }
    pub fn inverse(&mut self, len: usize) -> Arc<dyn Fft<f64>> {
        let planner = &mut self.planner;
        self.inverse
            .entry(len)
            .or_insert_with(|| planner.plan_fft_inverse(len))
            .clone()
    }
}

/// Per-thread buffers for [`mpsd_1d_with`] and [`block_sums`]; reused across calls so the hot
/// loop never allocates.
#[derive(Default)]
pub struct Workspace {
    phase: Vec<f64>,
    buf: Vec<Complex64>,
    scratch: Vec<Complex64>,
    acc: Vec<f64>,
    buf32: Vec<Complex32>,
    scratch32: Vec<Complex32>,
}

/// A forward line transform in the precision chosen for the run.
#[derive(Clone)]
pub enum Forward {
    F64(Arc<dyn Fft<f64>>),
    F32(Arc<dyn Fft<f32>>),
}

impl Forward {
    /// FFT length M.
    pub fn len(&self) -> usize {
        match self {
            Forward::F64(f) => f.len(),
            Forward::F32(f) => f.len(),
        }
    }
    /// Always false: a plan has a length of at least 1.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Plans a forward transform of length `len` in f64 or f32.
pub fn forward_plan(plans: &mut Plans, len: usize, f32: bool) -> Forward {
    if f32 {
        Forward::F32(FftPlanner::<f32>::new().plan_fft_forward(len))
    } else {
        Forward::F64(plans.forward(len))
    }
}

/// Raw autocorrelation sums `A(d) = Σ_j Σ_n m_j(x_n + d) m_j*(x_n)` (lags d = 0..`keep`, in
/// samples) of the lines `lines` of `set` at phase factor `a = 2k hz` (rad/um), and their phase
/// sampling. The lines are modulated one at a time (never all held), zero-padded to the plan's
/// length M (≥ 2·points: the linear correlation), transformed forward in the plan's precision;
/// |F|² is accumulated in f64 and one f64 inverse transform `ifft` of length M gives M·A.
/// Summing the result over blocks of lines gives the sums of their union exactly (linear).
///
/// # Panics
/// If `fwd.len() < 2 * set.points()` or `ifft.len() != fwd.len()` (programmer error).
pub fn block_sums(
    set: &ProfileSet,
    lines: std::ops::Range<usize>,
    a: f64,
    fwd: &Forward,
    ifft: &dyn Fft<f64>,
    keep: usize,
    ws: &mut Workspace,
) -> (Vec<Complex64>, PhaseSampling) {
    let (points, m) = (set.points(), fwd.len());
    assert!(
        m >= 2 * points && ifft.len() == m,
        "FFT length {m} does not fit {points} points"
    );
    let zero = Complex64::new(0.0, 0.0);
    ws.acc.clear();
    ws.acc.resize(m, 0.0);
    ws.phase.resize(points, 0.0);
    ws.buf.resize(m, zero);
    let (mut max_step, mut above) = (0.0_f64, 0usize);
    let n_lines = lines.len();
    for j in lines {
        let line = set.line(j);
        let mean = line.iter().sum::<f64>() / points as f64;
        let (line_max, line_above) = modulate(line, mean, a, &mut ws.phase, &mut ws.buf[..points]);
        max_step = max_step.max(line_max);
        above += line_above;
        match fwd {
            Forward::F64(fft) => {
                ws.buf[points..].fill(zero);
                ws.scratch.resize(fft.get_inplace_scratch_len(), zero);
                fft.process_with_scratch(&mut ws.buf, &mut ws.scratch);
                accumulate_power(&ws.buf, &mut ws.acc);
            }
            Forward::F32(fft) => {
                let z32 = Complex32::new(0.0, 0.0);
                ws.buf32.clear();
                ws.buf32.extend(
                    ws.buf[..points]
                        .iter()
                        .map(|c| Complex32::new(c.re as f32, c.im as f32)),
                );
                ws.buf32.resize(m, z32);
                ws.scratch32.resize(fft.get_inplace_scratch_len(), z32);
                fft.process_with_scratch(&mut ws.buf32, &mut ws.scratch32);
                for (acc, v) in ws.acc.iter_mut().zip(&ws.buf32) {
                    *acc += (v.re as f64) * (v.re as f64) + (v.im as f64) * (v.im as f64);
                }
            }
        }
    }
    let mut out: Vec<Complex64> = ws.acc.iter().map(|&v| Complex64::new(v, 0.0)).collect();
    ws.scratch.resize(ifft.get_inplace_scratch_len(), zero);
    ifft.process_with_scratch(&mut out, &mut ws.scratch);
    out.truncate(keep.min(points));
    let inv_m = 1.0 / m as f64;
    out.iter_mut().for_each(|c| *c *= inv_m);
    let steps = (n_lines * (points - 1)).max(1) as f64;
    (
        out,
        PhaseSampling {
            max_step,
            fraction_above_half_pi: above as f64 / steps,
        },
    )
}

/// 1D MPSD of `set` at `hz` for wavenumber `k = 2π/λ` (rad/um), planning its own FFT.
pub fn mpsd_1d(set: &ProfileSet, wavenumber: f64, hz: f64) -> Mpsd1d {
    let mut plans = Plans::new();
    let fft = plans.forward(fft_len_for(set.points()));
    mpsd_1d_with(set, wavenumber, hz, fft.as_ref(), &mut Workspace::default())
}

/// 1D MPSD with a caller-provided forward plan of length ≥ 2·points and workspace (hot path).
///
/// # Panics
/// If `fft.len() < 2 * set.points()` (programmer error).
pub fn mpsd_1d_with(
    set: &ProfileSet,
    wavenumber: f64,
    hz: f64,
    fft: &dyn Fft<f64>,
    ws: &mut Workspace,
) -> Mpsd1d {
    let (points, m) = (set.points(), fft.len());
    assert!(
        m >= 2 * points,
        "FFT length {m} too short for {points} points"
    );
    let zero = Complex64::new(0.0, 0.0);
    ws.buf.clear();
    ws.buf.resize(m, zero);
    ws.scratch.resize(fft.get_inplace_scratch_len(), zero);
    ws.acc.clear();
    ws.acc.resize(m, 0.0);
    let a = 2.0 * wavenumber * hz;
    ws.phase.resize(points, 0.0);
    let (mut max_step, mut above) = (0.0_f64, 0usize);
    for line in set.lines() {
        let mean = line.iter().sum::<f64>() / points as f64;
        let (line_max, line_above) = modulate(line, mean, a, &mut ws.phase, &mut ws.buf[..points]);
        max_step = max_step.max(line_max);
        above += line_above;
        ws.buf[points..].fill(zero);
        fft.process_with_scratch(&mut ws.buf, &mut ws.scratch);
        accumulate_power(&ws.buf, &mut ws.acc);
    }
    let lines = set.len();
    let dx = set.dx();
    // p = (1/(N W)) Σ |dx F|²  (Eq. 4.4 per unit length).
    let scale = dx * dx / (lines as f64 * points as f64 * dx);
    let p = ws.acc.iter().map(|v| v * scale).collect();
    let steps = (lines * (points - 1)) as f64;
    let phase = PhaseSampling {
        max_step,
        fraction_above_half_pi: above as f64 / steps,
    };
    Mpsd1d {
        dx,
        points,
        lines,
        p,
        phase,
    }
}

/// Fills `out[n] = exp(−i a (z[n] − mean))`, the surface modulation function (Eq. 3.28), via
/// the phases in `phase`; returns the largest phase step and the number of steps above π/2.
/// Dispatches to an AVX2 build of the same code when the CPU has it (the default x86-64
/// target only vectorises for SSE2).
fn modulate(
    z: &[f64],
    mean: f64,
    a: f64,
    phase: &mut [f64],
    out: &mut [Complex64],
) -> (f64, usize) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above).
            return unsafe { modulate_avx2(z, mean, a, phase, out) };
        }
    }
    modulate_generic(z, mean, a, phase, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn modulate_avx2(
    z: &[f64],
    mean: f64,
    a: f64,
    phase: &mut [f64],
    out: &mut [Complex64],
) -> (f64, usize) {
    modulate_generic(z, mean, a, phase, out)
}

#[inline(always)]
fn modulate_generic(
    z: &[f64],
    mean: f64,
    a: f64,
    phase: &mut [f64],
    out: &mut [Complex64],
) -> (f64, usize) {
    for (p, &zi) in phase.iter_mut().zip(z) {
        *p = a * (zi - mean);
    }
    let (mut max, mut above) = (0.0_f64, 0usize);
    for w in phase.windows(2) {
        let d = (w[1] - w[0]).abs();
        // `if` rather than f64::max: same result for finite input, and it vectorises.
        max = if d > max { d } else { max };
        above += usize::from(d > std::f64::consts::FRAC_PI_2);
    }
    for (o, &p) in out.iter_mut().zip(phase.iter()) {
        let (s, c) = fast_sincos(p);
        *o = Complex64::new(c, -s);
    }
    (max, above)
}

/// `acc[q] += |f[q]|²`.
fn accumulate_power(f: &[Complex64], acc: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { accumulate_power_avx2(f, acc) };
            return;
        }
    }
    accumulate_power_generic(f, acc);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn accumulate_power_avx2(f: &[Complex64], acc: &mut [f64]) {
    accumulate_power_generic(f, acc);
}

#[inline(always)]
fn accumulate_power_generic(f: &[Complex64], acc: &mut [f64]) {
    for (a, v) in acc.iter_mut().zip(f) {
        *a += v.re * v.re + v.im * v.im;
    }
}

/// `(sin x, cos x)` for |x| < 2^50, branch-free so loops over it vectorise: reduction by π/2
/// (Cody–Waite, two-part constant, exact to ~1e-20·|x|), Taylor polynomials on [−π/4, π/4]
/// (truncation below 1e-16), quadrant fix by integer selects. Max error ~1e-15 for |x| < 1e4.
#[inline(always)]
pub fn fast_sincos(x: f64) -> (f64, f64) {
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5·2^52: adding rounds to an integer
    const PIO2_HI: f64 = 1.570_796_326_734_125_6; // fdlibm pio2_1 (33 bits)
    const PIO2_LO: f64 = 6.077_100_506_506_192e-11; // pio2_1t
    let t = x * std::f64::consts::FRAC_2_PI + MAGIC;
    let q = t.to_bits();
    let n = t - MAGIC;
    let r = (x - n * PIO2_HI) - n * PIO2_LO;
    let r2 = r * r;
    let s = r
        * (1.0
            + r2 * (-1.0 / 6.0
                + r2 * (1.0 / 120.0
                    + r2 * (-1.0 / 5040.0
                        + r2 * (1.0 / 362_880.0
                            + r2 * (-1.0 / 39_916_800.0
                                + r2 * (1.0 / 6_227_020_800.0
                                    + r2 * (-1.0 / 1_307_674_368_000.0))))))));
    let c = 1.0
        + r2 * (-0.5
            + r2 * (1.0 / 24.0
                + r2 * (-1.0 / 720.0
                    + r2 * (1.0 / 40_320.0
                        + r2 * (-1.0 / 3_628_800.0
                            + r2 * (1.0 / 479_001_600.0
                                + r2 * (-1.0 / 87_178_291_200.0
                                    + r2 * (1.0 / 20_922_789_888_000.0))))))));
    let swap = q & 1 == 1;
    let (sv, cv) = if swap { (c, s) } else { (s, c) };
    let sin_sign = (q & 2) << 62;
    let cos_sign = (q.wrapping_add(1) & 2) << 62;
    (
        f64::from_bits(sv.to_bits() ^ sin_sign),
        f64::from_bits(cv.to_bits() ^ cos_sign),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::synth;

    #[test]
    fn fast_sincos_matches_libm() {
        let mut worst = 0.0_f64;
        for i in -200_000..200_000 {
            let x = i as f64 * 1.234_567e-3 + 1e-9 * (i as f64).sin();
            let (s, c) = fast_sincos(x);
            worst = worst.max((s - x.sin()).abs()).max((c - x.cos()).abs());
        }
        assert!(worst < 2e-15, "worst error {worst}");
        for x in [0.0, -0.0, std::f64::consts::FRAC_PI_4, 1e4, -1e4] {
            let (s, c) = fast_sincos(x);
            assert!(
                (s - x.sin()).abs() < 1e-12 && (c - x.cos()).abs() < 1e-12,
                "{x}"
            );
        }
    }

    #[test]
    fn fft_lengths_are_smooth_and_long_enough() {
        assert_eq!(fft_len_for(4096), 8192);
        assert_eq!(fft_len_for(1000), 2048);
        assert_eq!(fft_len_for(1500), 3072);
        assert_eq!(fft_len_for(512), 1024);
    }

    #[test]
    fn sum_rule_holds_exactly() {
        let lines = synth::gaussian_profiles(0.2, 1.0, 16, 1000, 20.0, 3);
        let set = ProfileSet::new("s", 0.0, "b", 0.02, &lines).unwrap();
        for hz in [0.05, 0.7, 1.0] {
            let p = mpsd_1d(&set, 2.0 * std::f64::consts::PI / 0.5, hz);
            assert!(
                (p.integral() - 1.0).abs() < 1e-12,
                "hz {hz}: {}",
                p.integral()
            );
        }
    }

    #[test]
    fn per_line_offsets_cancel() {
        let lines = synth::gaussian_profiles(0.2, 1.0, 8, 512, 10.0, 4);
        let mut shifted = lines.clone();
        synth::add_drift(&mut shifted, 3.7, 9);
        let k = 2.0 * std::f64::consts::PI / 0.5;
        let a = mpsd_1d(
            &ProfileSet::new("a", 0.0, "b", 10.0 / 512.0, &lines).unwrap(),
            k,
            0.9,
        );
        let b = mpsd_1d(
            &ProfileSet::new("b", 0.0, "b", 10.0 / 512.0, &shifted).unwrap(),
            k,
            0.9,
        );
        let peak = a.p.iter().cloned().fold(0.0, f64::max);
        for (x, y) in a.p.iter().zip(&b.p) {
            assert!((x - y).abs() < 1e-9 * peak);
        }
    }

    #[test]
    fn block_sums_add_up_and_f32_stays_close() {
        let lines = synth::exponential_profiles(0.1, 0.5, 6, 64, 2.0, 8);
        let set = ProfileSet::new("a", 0.0, "b", 2.0 / 64.0, &lines).unwrap();
        let a = 2.0 * 2.0 * std::f64::consts::PI / 0.5 * 0.8;
        let mut plans = Plans::new();
        let m = fft_len_at_least(3 * 64);
        assert_eq!(m, 192);
        let (fwd, ifft) = (forward_plan(&mut plans, m, false), plans.inverse(m));
        let mut ws = Workspace::default();
        let (all, phase) = block_sums(&set, 0..6, a, &fwd, ifft.as_ref(), 40, &mut ws);
        let (b1, _) = block_sums(&set, 0..2, a, &fwd, ifft.as_ref(), 40, &mut ws);
        let (b2, _) = block_sums(&set, 2..6, a, &fwd, ifft.as_ref(), 40, &mut ws);
        assert_eq!(all.len(), 40);
        // Direct sums, lag by lag.
        for d in [0usize, 1, 9, 39] {
            let mut want = Complex64::new(0.0, 0.0);
            for l in set.lines() {
                let m: Vec<Complex64> = l
                    .iter()
                    .map(|z| Complex64::new(0.0, -a * z).exp())
                    .collect();
                for n in 0..64 - d {
                    want += m[n + d] * m[n].conj();
                }
            }
            assert!(
                (all[d] - want).norm() < 1e-9,
                "lag {d}: {} vs {want}",
                all[d]
            );
            assert!((b1[d] + b2[d] - all[d]).norm() < 1e-9);
        }
        assert!(phase.max_step > 0.0);
        let f32 = forward_plan(&mut plans, m, true);
        let (low, _) = block_sums(&set, 0..6, a, &f32, ifft.as_ref(), 40, &mut ws);
        let worst = low
            .iter()
            .zip(&all)
            .map(|(x, y)| (x - y).norm() / all[0].re)
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "f32 MACF error {worst}");
    }

    #[test]
    fn autocorrelation_sums_match_a_direct_sum() {
        let lines = synth::exponential_profiles(0.1, 0.5, 3, 64, 2.0, 5);
        let set = ProfileSet::new("a", 0.0, "b", 2.0 / 64.0, &lines).unwrap();
        let (k, hz) = (2.0 * std::f64::consts::PI / 0.5, 0.8);
        let p = mpsd_1d(&set, k, hz);
        let mut plans = Plans::new();
        let ifft = plans.inverse(p.fft_len());
        let sums = p.autocorrelation_sums(ifft.as_ref(), &mut Vec::new());
        for d in [0usize, 1, 7, 63] {
            let mut want = Complex64::new(0.0, 0.0);
            for l in set.lines() {
                let m: Vec<Complex64> = l
                    .iter()
                    .map(|z| Complex64::new(0.0, -2.0 * k * hz * z).exp())
                    .collect();
                for n in 0..64 - d {
                    want += m[n + d] * m[n].conj();
                }
            }
            assert!(
                (sums[d] - want).norm() < 1e-9,
                "lag {d}: {} vs {want}",
                sums[d]
            );
        }
        // Phase diagnostics: the largest step, by brute force.
        let max_dz = set
            .lines()
            .flat_map(|l| l.windows(2).map(|w| (w[1] - w[0]).abs()))
            .fold(0.0, f64::max);
        assert!((p.phase.max_step - 2.0 * k * hz * max_dz).abs() < 1e-12);
    }
}
