//! Joint least squares for the coefficients (thesis §7.2, Eq. 7.7).
//!
//! Minimised, over the coefficients c (one per dictionary element, shared by every hz):
//! `J(c) = D(c)/D₀ + (κs/K)(1/n_hz) Σ_hz Es_hz/(ℓ_hz⁴ S_hz) + (κa/K)(1/n_hz) Σ_hz Ea_hz/(ℓ_hz² S_hz)`
//! with `K` = [`KAPPA_SCALE`].
//! - Data term (Eq. 7.7): `D = Σ_{hz,β} ∫ |p_β,hz − Σ c prj_β Ψ^hz|² dω/2π` over the bins,
//!   `D₀` the same integral of p² — a relative misfit, so κ does not depend on units.
//! - Smoothness (Eq. 7.5) `Es = ∫∫ |D²_û f|² d²u` and anisotropy (Eq. 7.6)
//!   `Ea = ∫∫ |D_û⊥ f|² d²u` of `f = Σ c Ψ^hz`, as the thesis does it (§7.2.5): 1D integrals
//!   along the rays at the hat centres α_l (lines through the origin), radial second differences
//!   for Es and differences between neighbouring rays for Ea, polar area weights. Each is
//!   scaled by the width scale ℓ (the MACF's 1/e lag) and `S = ‖P̄‖²` (Parseval of the
//!   measured MACF), which makes both dimensionless and about 1 for a smooth lobe of the
//!   data's width.
//! - The thesis ties the absolute scale of κs to its discretisation (§7.3); here `K = 5·10⁶` is
//!   a fixed convention that puts its default κs = 5·10³ at weight 10⁻³, in the middle of the
//!   stable window of §7.3.2 for rough surfaces like the thesis's (1024 lines of 80 um, g ≈
//!   10–60: the window runs from ≲ 5 to ≈ 5·10⁴ on this scale).
//! - κs = 0: the data term alone is rank-deficient (the inverse problem is ill-posed, §4.3), so
//!   its least-squares solutions form a subspace; the fit returns the κs → 0⁺ limit, the one of
//!   least Es, computed with weight [`KAPPA_ZERO`] — far below any weight that changes the
//!   fit. With bandlimited inputs (§8.5.2) that limit is accurate; with raw ones it follows the
//!   noise, as the thesis found (§7.3.2).
//!
//! Solver: columns equilibrated (unit norm in the data term), then Householder QR (faer) of
//! the data block with the right-hand side appended, QR of each regulariser block, and one
//! small QR of the stacked triangular factors per κ — the normal equations are never formed,
//! so the condition number is not squared. The condition number reported is that of the
//! final stacked, equilibrated system (ratio of extreme singular values of its R).
//! Non-negativity (`nonneg`) runs Lawson–Hanson on that triangular system.

use super::MicrofacetError;
use super::dictionary::Dictionary;
use super::inputs::{Group, Slice};
use super::model::{LineRings, RadialTable, psi_line_pair};
use super::projection::{LagGrid, project};
use faer::{Mat, Side};
use rayon::prelude::*;
use rustfft::FftPlanner;
use serde::Serialize;
use std::f64::consts::{PI, TAU};

/// Scale of κs and κa: the weight in J is κ/K (see the module docs).
pub const KAPPA_SCALE: f64 = 5e6;

/// Weight standing in for κs → 0⁺ (see the module docs).
pub const KAPPA_ZERO: f64 = 1e-10;

/// Ring sampling of the regulariser's evaluation points (see [`super::model::ring_nodes`]).
const REG_NODES_PER_ARC: f64 = 2.0;

/// The assembled least-squares system, equilibrated (see the module docs).
pub struct System {
    /// Weighted data block A·D (rows: slice-major, then bin) and its right-hand side.
    pub data: Mat<f64>,
    pub rhs: Vec<f64>,
    /// Smoothness and anisotropy blocks (already scaled by ℓ, S, n_hz; not by κ).
    pub smooth: Option<Mat<f64>>,
    pub aniso: Option<Mat<f64>>,
    /// Model values at the regulariser points (unscaled columns), for the κs peak heuristic.
    pub points: Option<Mat<f64>>,
    /// Column scales D: coefficient = D · equilibrated solution.
    pub col_scale: Vec<f64>,
    /// Rows of each slice in `data`.
    pub rows_per_slice: usize,
}

/// Builds the data block: every element projected onto every slice's direction and hz.
pub fn data_block(
    dict: &Dictionary,
    slices: &[Slice],
    groups: &[Group],
    k: f64,
    bins_half: usize,
) -> (Mat<f64>, Vec<f64>) {
    let nb = 2 * bins_half;
    let bins: Vec<i64> = (-(bins_half as i64)..bins_half as i64).collect();
    // Lag spacing: resolve the smallest disk (16 samples across its diameter) and keep the
    // alias of the element spectra (centred within |ω| ≤ 2k, tails ~ω⁻²) far beyond the bins.
    let r_min = dict.radii()[0];
    let columns: Vec<Vec<f64>> = slices
        .par_iter()
        .map(|s| {
            let g = &groups[s.group];
            let w = g.window();
            let omega_max = TAU * bins_half as f64 / w;
            let max_delta = (PI / (3.0 * (omega_max + 2.0 * k))).min(r_min / 8.0);
            let grid = LagGrid::with_period(w, max_delta, 2 * nb);
            let fft = FftPlanner::new().plan_fft_forward(grid.len);
            project(dict, s.hz, k, g.beta, grid, s.window, &bins, fft.as_ref())
        })
        .collect();
    let total: f64 = slices
        .iter()
        .map(|s| {
            let dw = TAU / groups[s.group].window();
            s.p.iter().map(|p| p * p).sum::<f64>() * dw / TAU
        })
        .sum();
    let rows = slices.len() * nb;
    let mut a = Mat::<f64>::zeros(rows, dict.len());
    let mut rhs = vec![0.0; rows];
    for (si, (s, col)) in slices.iter().zip(&columns).enumerate() {
        let dw = TAU / groups[s.group].window();
        let wt = (dw / TAU / total).sqrt();
        for e in 0..dict.len() {
            let dst = a.col_as_slice_mut(e);
            for b in 0..nb {
                dst[si * nb + b] = wt * col[e * nb + b];
            }
        }
        for b in 0..nb {
            rhs[si * nb + b] = wt * s.p[b];
        }
    }
    (a, rhs)
}

/// Line directions of the regulariser: the hat centres modulo π (one line for N_α ≤ 2).
fn line_angles(dict: &Dictionary) -> Vec<f64> {
    let mut v: Vec<f64> = Vec::new();
    for l in 0..dict.n_alpha() {
        let a = (TAU * l as f64 / dict.n_alpha() as f64).rem_euclid(PI);
        if !v.iter().any(|b| (a - b).abs() < 1e-9) {
            v.push(a);
        }
    }
    v.sort_by(f64::total_cmp);
    v
}

/// Regulariser blocks and the point-value matrix, per hz (see the module docs).
pub struct RegGrid {
    /// Half-extent of the lines, rad/um, and their spacing.
    pub extent: f64,
    pub step: f64,
}

/// Builds Es and Ea blocks. `scales[h] = (ℓ_h, S_h)`. Returns (smooth, aniso, points).
pub fn regulariser_blocks(
    dict: &Dictionary,
    hz_values: &[f64],
    scales: &[(f64, f64)],
    k: f64,
    grid: &RegGrid,
    want_aniso: bool,
) -> (Mat<f64>, Option<Mat<f64>>, Mat<f64>) {
    let lines = line_angles(dict);
    let nt = (grid.extent / grid.step).ceil() as usize;
    let dt = grid.step;
    let per_line = 2 * nt;
    let per_hz = lines.len() * per_line;
    let n = dict.len();
    let max_ring = 2.0 * k * hz_values.iter().cloned().fold(0.0, f64::max);
    let table = RadialTable::new(dict, nt as f64 * dt + max_ring + 1.0);
    // Values at t_i = (i − nt + ½) dt along each line, per hz: rows hz-major, line, point;
    // computed in mirror pairs ±t (see `LineRings`).
    let tasks: Vec<(usize, usize, usize)> = (0..hz_values.len())
        .flat_map(|h| (0..lines.len()).flat_map(move |l| (0..nt).map(move |i| (h, l, i))))
        .collect();
    let line_rings: Vec<LineRings> = hz_values
        .iter()
        .flat_map(|&hz| lines.iter().map(move |&g| (hz, g)))
        .collect::<Vec<_>>()
        .par_iter()
        .map(|&(hz, g)| LineRings::new(dict, hz, k, g, REG_NODES_PER_ARC))
        .collect();
    let pairs: Vec<(Vec<f64>, Vec<f64>)> = tasks
        .par_iter()
        .map(|&(h, l, i)| {
            let t = (i as f64 + 0.5) * dt;
            let (mut p, mut m) = (vec![0.0; n], vec![0.0; n]);
            psi_line_pair(
                dict,
                &table,
                &line_rings[h * lines.len() + l],
                t,
                &mut p,
                &mut m,
            );
            (p, m)
        })
        .collect();
    let mut rows: Vec<Vec<f64>> = vec![Vec::new(); hz_values.len() * per_hz];
    for (&(h, l, i), (p, m)) in tasks.iter().zip(pairs) {
        let base = h * per_hz + l * per_line;
        rows[base + nt + i] = p;
        rows[base + nt - 1 - i] = m;
    }
    let points = Mat::from_fn(rows.len(), n, |i, j| rows[i][j]);
    let nh = hz_values.len() as f64;
    // Es: radial second differences along each line, weight |t| dt · π/n_lines (polar area).
    let ds_rows = hz_values.len() * lines.len() * (per_line - 2);
    let mut smooth = Mat::<f64>::zeros(ds_rows, n);
    let mut r = 0;
    for (h, &(ell, energy)) in scales.iter().enumerate() {
        let scale = 1.0 / (ell * ell * energy.sqrt() * nh.sqrt());
        for l in 0..lines.len() {
            let base = h * per_hz + l * per_line;
            for i in 1..per_line - 1 {
                let t = (i as f64 - nt as f64 + 0.5) * dt;
                let w = (t.abs() * dt * PI / lines.len() as f64).sqrt() * scale / (dt * dt);
                for j in 0..n {
                    smooth[(r, j)] = w
                        * (rows[base + i + 1][j] - 2.0 * rows[base + i][j] + rows[base + i - 1][j]);
                }
                r += 1;
            }
        }
    }
    // Ea: rays at γ (t > 0) and γ + π (t < 0), neighbours in angle; weight dρ/(ρ Δγ).
    let aniso = want_aniso.then(|| {
        let mut rays: Vec<(f64, usize, bool)> = lines
            .iter()
            .enumerate()
            .flat_map(|(l, &g)| [(g, l, false), (g + PI, l, true)])
            .collect();
        rays.sort_by(|a, b| a.0.total_cmp(&b.0));
        let nr = rays.len();
        let mut m = Mat::<f64>::zeros(hz_values.len() * nr * nt, n);
        let mut r = 0;
        for (h, &(ell, energy)) in scales.iter().enumerate() {
            let scale = 1.0 / (ell * energy.sqrt() * nh.sqrt());
            for a in 0..nr {
                let (ga, la, na) = rays[a];
                let (gb, lb, nb) = rays[(a + 1) % nr];
                let gap = (gb - ga).rem_euclid(TAU);
                let gap = if gap == 0.0 { TAU } else { gap };
                let index = |l: usize, neg: bool, i: usize| {
                    h * per_hz + l * per_line + if neg { nt - 1 - i } else { nt + i }
                };
                for i in 0..nt {
                    let rho = (i as f64 + 0.5) * dt;
                    let w = (dt / (rho * gap)).sqrt() * scale;
                    let (ia, ib) = (index(la, na, i), index(lb, nb, i));
                    for j in 0..n {
                        m[(r, j)] = w * (rows[ib][j] - rows[ia][j]);
                    }
                    r += 1;
                }
            }
        }
        m
    });
    (smooth, aniso, points)
}

/// Upper-triangular factor of `m` (thin R of its Householder QR), as an owned matrix.
fn r_factor(m: &Mat<f64>) -> Mat<f64> {
    m.qr().thin_R().to_owned()
}

/// Solution of the upper-triangular system `R x = b` (the leading n × n block).
fn back_substitute(r: &Mat<f64>, b: &[f64], n: usize) -> Vec<f64> {
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let mut s = b[i];
        for j in i + 1..n {
            s -= r[(i, j)] * x[j];
        }
        x[i] = s / r[(i, i)];
    }
    x
}

/// 2-norm condition number of the leading n × n block of the upper-triangular `r`, estimated
/// by power iteration on RᵀR (largest singular value) and on (RᵀR)⁻¹ by triangular solves
/// (smallest), Rayleigh quotients to a relative change of 1e-6 or 300 steps: O(n²) per step
/// instead of an O(n³) SVD; both quotients approach their limits from inside, so the estimate
/// is a lower bound, within ~1 % in practice (tested against the SVD).
pub fn condition(r: &Mat<f64>, n: usize) -> f64 {
    if n == 0 {
        return 1.0;
    }
    if (0..n).any(|i| r[(i, i)] == 0.0 || !r[(i, i)].is_finite()) {
        return f64::INFINITY;
    }
    let mul = |v: &[f64]| -> Vec<f64> {
        // R v, then Rᵀ (R v).
        let rv: Vec<f64> = (0..n)
            .map(|i| (i..n).map(|j| r[(i, j)] * v[j]).sum())
            .collect();
        (0..n)
            .map(|j| (0..=j).map(|i| r[(i, j)] * rv[i]).sum())
            .collect()
    };
    let solve = |v: &[f64]| -> Vec<f64> {
        // Rᵀ y = v (forward), then R x = y (backward).
        let mut y = vec![0.0; n];
        for j in 0..n {
            let s: f64 = (0..j).map(|i| r[(i, j)] * y[i]).sum();
            y[j] = (v[j] - s) / r[(j, j)];
        }
        back_substitute(r, &y, n)
    };
    let rayleigh = |op: &dyn Fn(&[f64]) -> Vec<f64>| -> f64 {
        let mut v: Vec<f64> = (0..n)
            .map(|i| 1.0 + 0.1 * ((i * 7919) % 13) as f64)
            .collect();
        let mut lambda = 0.0_f64;
        for _ in 0..300 {
            let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            v.iter_mut().for_each(|x| *x /= norm);
            let w = op(&v);
            let next: f64 = v.iter().zip(&w).map(|(a, b)| a * b).sum();
            v = w;
            if (next - lambda).abs() <= 1e-6 * next.abs() {
                lambda = next;
                break;
            }
            lambda = next;
        }
        lambda
    };
    let hi = rayleigh(&mul);
    let inv = rayleigh(&solve);
    (hi * inv).sqrt()
}

/// Factorised system, ready for solves at any κ.
pub struct Factored {
    n: usize,
    /// (n+1) × (n+1): data block with the right-hand side appended.
    data_r: Mat<f64>,
    smooth_r: Option<Mat<f64>>,
    aniso_r: Option<Mat<f64>>,
    /// ‖rhs‖², for misfits.
    rhs_norm2: f64,
}

/// One solve's outcome (equilibrated variables).
pub struct Solved {
    pub x: Vec<f64>,
    /// Numerical rank of the stacked system (n when it has full rank).
    pub rank: usize,
    /// Condition number of the retained part (see [`condition`]).
    pub condition: f64,
    /// The stacked matrix and right-hand side that were solved (for `nonneg`).
    stacked: Mat<f64>,
    rhs: Vec<f64>,
}

impl Factored {
    pub fn new(sys: &System) -> Factored {
        let n = sys.data.ncols();
        let m = sys.data.nrows();
        let scale_cols =
            |b: &Mat<f64>| Mat::from_fn(b.nrows(), n, |i, j| b[(i, j)] * sys.col_scale[j]);
        // Unpivoted Householder QR is cheapest for the tall blocks; where a block is
        // numerically rank-deficient its R is a staircase rather than triangular with a
        // non-zero diagonal, but RᵀR still equals the block's Gram matrix, which is all the
        // stacking needs.
        let data_r = r_factor(&Mat::from_fn(m, n + 1, |i, j| {
            if j < n {
                sys.data[(i, j)] * sys.col_scale[j]
            } else {
                sys.rhs[i]
            }
        }));
        Factored {
            n,
            data_r,
            smooth_r: sys.smooth.as_ref().map(|b| r_factor(&scale_cols(b))),
            aniso_r: sys.aniso.as_ref().map(|b| r_factor(&scale_cols(b))),
            rhs_norm2: sys.rhs.iter().map(|v| v * v).sum(),
        }
    }

    /// The stacked factors for weights κs, κa: `[R_data | Qᵀb; √κs R_s | 0; √κa R_a | 0]`.
    fn stacked(&self, kappa_s: f64, kappa_a: f64) -> Mat<f64> {
        let n = self.n;
        let mut blocks: Vec<(&Mat<f64>, f64)> = vec![(&self.data_r, 1.0)];
        if let Some(s) = &self.smooth_r
            && kappa_s > 0.0
        {
            blocks.push((s, kappa_s.sqrt()));
        }
        if let Some(a) = &self.aniso_r
            && kappa_a > 0.0
        {
            blocks.push((a, kappa_a.sqrt()));
        }
        let rows: usize = blocks.iter().map(|b| b.0.nrows()).sum();
        let mut m = Mat::<f64>::zeros(rows, n + 1);
        let mut at = 0;
        for (b, w) in &blocks {
            for j in 0..b.ncols().min(n + 1) {
                for i in 0..b.nrows() {
                    m[(at + i, j)] = w * b[(i, j)];
                }
            }
            at += b.nrows();
        }
        m
    }

    /// Fast solve for the κs sweep: unpivoted QR of the stacked factors and back substitution
    /// (non-finite where the stacked system is singular, which the sweep then rejects).
    pub fn solve_fast(&self, kappa_s: f64, kappa_a: f64) -> Vec<f64> {
        let n = self.n;
        let r = r_factor(&self.stacked(kappa_s, kappa_a));
        let rhs: Vec<f64> = (0..n).map(|i| r[(i, n)]).collect();
        back_substitute(&r, &rhs, n)
    }

    /// Least-squares solution for weights κs, κa (equilibrated variables): column-pivoted QR
    /// of the stacked factors and the basic solution on its numerical rank (|R_ii| above
    /// rows·ε·|R_00|, as LAPACK's xGELSY and MATLAB's backslash do), so a system the data
    /// leave underdetermined (κs = 0) still has a definite answer.
    pub fn solve(&self, kappa_s: f64, kappa_a: f64) -> Solved {
        let n = self.n;
        let full = self.stacked(kappa_s, kappa_a);
        let rows = full.nrows();
        let m = full.as_ref().submatrix(0, 0, rows, n).to_owned();
        let rhs: Vec<f64> = (0..rows).map(|i| full[(i, n)]).collect();
        let (x, rank, condition) = basic_solution(&m, &rhs);
        Solved {
            x,
            rank,
            condition,
            stacked: m,
            rhs,
        }
    }

    /// Numerical rank and condition number of the data block alone (equilibrated).
    pub fn data_condition(&self) -> (usize, f64) {
        let n = self.n;
        let m = self
            .data_r
            .as_ref()
            .submatrix(0, 0, self.data_r.nrows(), n)
            .to_owned();
        let r = m.col_piv_qr().thin_R().to_owned();
        let rank = numerical_rank(&r, m.nrows());
        (rank, condition(&r, rank))
    }

    /// ‖rhs‖² of the data block.
    pub fn rhs_norm2(&self) -> f64 {
        self.rhs_norm2
    }
}

/// Leading diagonal entries of a column-pivoted R above `rows·ε·|R_00|`.
fn numerical_rank(r: &Mat<f64>, rows: usize) -> usize {
    let size = r.nrows().min(r.ncols());
    if size == 0 {
        return 0;
    }
    let tol = rows.max(r.ncols()) as f64 * f64::EPSILON * r[(0, 0)].abs();
    (0..size).take_while(|&i| r[(i, i)].abs() > tol).count()
}

/// Basic least-squares solution of `m x ≈ rhs` (see [`Factored::solve`]): (x, rank, cond).
fn basic_solution(m: &Mat<f64>, rhs: &[f64]) -> (Vec<f64>, usize, f64) {
    let n = m.ncols();
    let qr = m.col_piv_qr();
    let q = qr.compute_thin_Q();
    let r = qr.thin_R().to_owned();
    let rank = numerical_rank(&r, m.nrows());
    let y: Vec<f64> = (0..rank)
        .map(|i| (0..m.nrows()).map(|k| q[(k, i)] * rhs[k]).sum())
        .collect();
    let z = back_substitute(&r, &y, rank);
    // A P = Q R: column j of the factorisation is column fwd[j] of m.
    let (fwd, _) = qr.P().arrays();
    let mut x = vec![0.0; n];
    for (j, v) in z.iter().enumerate() {
        x[fwd[j]] = *v;
    }
    (x, rank, condition(&r, rank))
}

impl Solved {
    /// Lawson–Hanson non-negative least squares on the same stacked system: minimises
    /// `‖M x − b‖` subject to x ≥ 0; the passive-set subproblems by Cholesky of the Gram matrix
    /// (with a ridge of 1e-14·trace if a passive set is numerically singular).
    pub fn nonneg(&self) -> Result<Vec<f64>, MicrofacetError> {
        let n = self.x.len();
        let m = &self.stacked;
        let h = m.transpose() * m;
        let g: Vec<f64> = (0..n)
            .map(|j| (0..m.nrows()).map(|i| m[(i, j)] * self.rhs[i]).sum())
            .collect();
        let ridge = 1e-14 * (0..n).map(|i| h[(i, i)]).sum::<f64>();
        let gmax = g.iter().fold(0.0_f64, |a, b| a.max(b.abs()));
        let tol = 1e-12 * gmax.max(f64::MIN_POSITIVE);
        let mut x = vec![0.0; n];
        let mut passive = vec![false; n];
        let grad = |x: &[f64]| -> Vec<f64> {
            (0..n)
                .map(|j| g[j] - (0..n).map(|i| h[(j, i)] * x[i]).sum::<f64>())
                .collect()
        };
        let solve_passive = |passive: &[bool]| -> Result<Vec<f64>, MicrofacetError> {
            let idx: Vec<usize> = (0..n).filter(|&i| passive[i]).collect();
            let gp = Mat::from_fn(idx.len(), 1, |a, _| g[idx[a]]);
            let factor = |extra: f64| {
                Mat::from_fn(idx.len(), idx.len(), |a, b| {
                    h[(idx[a], idx[b])] + if a == b { extra } else { 0.0 }
                })
                .llt(Side::Lower)
            };
            let llt =
                factor(0.0)
                    .or_else(|_| factor(ridge))
                    .map_err(|_| MicrofacetError::Numerical {
                        what: "the non-negative least-squares subproblem is singular".into(),
                    })?;
            let s = faer::linalg::solvers::Solve::solve(&llt, &gp);
            let mut out = vec![0.0; n];
            for (a, &i) in idx.iter().enumerate() {
                out[i] = s[(a, 0)];
            }
            Ok(out)
        };
        for _outer in 0..3 * n {
            let w = grad(&x);
            let cand = (0..n)
                .filter(|&j| !passive[j])
                .max_by(|&a, &b| w[a].total_cmp(&w[b]));
            let Some(j) = cand else { break };
            if w[j] <= tol {
                break;
            }
            passive[j] = true;
            for _inner in 0..3 * n {
                let s = solve_passive(&passive)?;
                if (0..n).filter(|&i| passive[i]).all(|i| s[i] > 0.0) {
                    x = s;
                    break;
                }
                let mut alpha = f64::INFINITY;
                for i in 0..n {
                    if passive[i] && s[i] <= 0.0 {
                        alpha = alpha.min(x[i] / (x[i] - s[i]));
                    }
                }
                for i in 0..n {
                    if passive[i] {
                        x[i] += alpha * (s[i] - x[i]);
                        if x[i] <= 1e-300 {
                            x[i] = 0.0;
                            passive[i] = false;
                        }
                    }
                }
            }
        }
        Ok(x)
    }
}

/// κs sweep of the §7.3.2 heuristic: the peak model MPSD as κs grows. κs values are weights
/// (κs/K) here; the report converts them to κs.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct KappaSweep {
    pub kappa_s: Vec<f64>,
    pub peak: Vec<f64>,
    /// The stabilising window [from, to] found, and the κs chosen in its (geometric) middle.
    pub window: Option<[f64; 2]>,
    pub chosen: f64,
}

/// Grid of the κs sweep, as weights (κs/K): 10⁻⁶ to 10⁴, 3 values per decade.
pub fn kappa_grid() -> Vec<f64> {
    (-18..=12).map(|e| 10f64.powf(e as f64 / 3.0)).collect()
}

/// A step between neighbouring κs values "stabilises" when the peak changes by at most this
/// fraction.
const STABLE_STEP: f64 = 0.02;

/// Picks κs by §7.3.2: the peak of the fitted MPSD (largest model value at the regulariser
/// points) is computed for every κs of [`kappa_grid`]; the longest run of steps that change it
/// by at most 2 % is the stabilising window, and κs is its geometric middle.
pub fn choose_kappa(
    f: &Factored,
    points: &Mat<f64>,
    col_scale: &[f64],
    kappa_a: f64,
) -> KappaSweep {
    let grid = kappa_grid();
    let peaks: Vec<f64> = grid
        .iter()
        .map(|&ks| {
            let x = f.solve_fast(ks, kappa_a);
            let c: Vec<f64> = x.iter().zip(col_scale).map(|(x, d)| x * d).collect();
            (0..points.nrows())
                .map(|i| (0..c.len()).map(|j| points[(i, j)] * c[j]).sum::<f64>())
                .fold(f64::NEG_INFINITY, f64::max)
        })
        .collect();
    let stable: Vec<bool> = peaks
        .windows(2)
        .map(|w| {
            w[0].is_finite()
                && w[1].is_finite()
                && w[0] > 0.0
                && (w[1] / w[0] - 1.0).abs() <= STABLE_STEP
        })
        .collect();
    // Longest run of stable steps: steps a..b stable ⇒ κ values a..=b form the window.
    let (mut best, mut run_start) = (None::<(usize, usize)>, None::<usize>);
    for (i, &s) in stable.iter().chain(std::iter::once(&false)).enumerate() {
        match (s, run_start) {
            (true, None) => run_start = Some(i),
            (false, Some(a)) => {
                let len = i - a;
                if best.is_none_or(|(ba, bb)| len > bb - ba) {
                    best = Some((a, i));
                }
                run_start = None;
            }
            _ => {}
        }
    }
    match best {
        Some((a, b)) => {
            let chosen = (grid[a] * grid[b]).sqrt();
            KappaSweep {
                kappa_s: grid,
                peak: peaks,
                window: Some([grid_at(a), grid_at(b)]),
                chosen,
            }
        }
        None => {
            // No stable step at all: the flattest step.
            let i = peaks
                .windows(2)
                .enumerate()
                .min_by(|a, b| {
                    let da = (a.1[1] / a.1[0] - 1.0).abs();
                    let db = (b.1[1] / b.1[0] - 1.0).abs();
                    da.total_cmp(&db)
                })
                .map(|(i, _)| i)
                .unwrap_or(0);
            let chosen = (grid[i] * grid[i + 1]).sqrt();
            KappaSweep {
                kappa_s: grid,
                peak: peaks,
                window: None,
                chosen,
            }
        }
    }
}

fn grid_at(i: usize) -> f64 {
    kappa_grid()[i]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn qr_route_solves_a_regularised_problem_like_the_normal_equations() {
        // A small well-conditioned problem: both routes must agree.
        let (m, n) = (60, 8);
        let a = Mat::from_fn(m, n, |i, j| {
            ((i * 7 + j * 3) as f64 * 0.37).sin() + if i == j { 2.0 } else { 0.0 }
        });
        let rhs: Vec<f64> = (0..m).map(|i| (i as f64 * 0.21).cos()).collect();
        let l = Mat::from_fn(n - 1, n, |i, j| {
            if j == i {
                -1.0
            } else if j == i + 1 {
                1.0
            } else {
                0.0
            }
        });
        let sys = System {
            data: a.clone(),
            rhs: rhs.clone(),
            smooth: Some(l.clone()),
            aniso: None,
            points: None,
            col_scale: vec![1.0; n],
            rows_per_slice: m,
        };
        let f = Factored::new(&sys);
        let kappa = 0.7;
        let s = f.solve(kappa, 0.0);
        // Normal equations: (AᵀA + κ LᵀL) x = Aᵀb.
        let lhs = a.transpose() * &a + (l.transpose() * &l) * faer::Scale(kappa);
        let b = Mat::from_fn(m, 1, |i, _| rhs[i]);
        let r = a.transpose() * &b;
        let llt = lhs.llt(Side::Lower).unwrap();
        let x = faer::linalg::solvers::Solve::solve(&llt, &r);
        for j in 0..n {
            assert!(
                (s.x[j] - x[(j, 0)]).abs() < 1e-10,
                "{j}: {} vs {}",
                s.x[j],
                x[(j, 0)]
            );
        }
        // Condition number against the singular values of the stacked matrix directly, and the
        // estimator on a harder matrix with singular values spread over 1e9.
        let u = Mat::from_fn(40, 40, |i, j| ((i * 13 + j * 29) as f64 * 0.61).sin());
        let q = u.qr().compute_thin_Q();
        let spread = Mat::from_fn(40, 40, |i, j| {
            q[(i, j)] * 10f64.powf(-9.0 * j as f64 / 39.0)
        });
        let hard = &spread * q.transpose();
        let sv = hard.singular_values().unwrap();
        let est = condition(&r_factor(&hard), 40);
        assert!(
            (est / (sv[0] / sv[39]) - 1.0).abs() < 0.01,
            "{est} vs {}",
            sv[0] / sv[39]
        );
        let stacked = Mat::from_fn(m + n - 1, n, |i, j| {
            if i < m {
                a[(i, j)]
            } else {
                kappa.sqrt() * l[(i - m, j)]
            }
        });
        let sv = stacked.singular_values().unwrap();
        let want = sv[0] / sv[sv.len() - 1];
        assert!(
            (s.condition / want - 1.0).abs() < 1e-3,
            "{} vs {want}",
            s.condition
        );
        assert_eq!(s.rank, n);
    }

    #[test]
    fn basic_solution_handles_dependent_columns() {
        // Column 3 = column 0 + 2·column 1: rank 4 of 5; the residual must be that of the
        // independent columns' least-squares fit.
        let (m, n) = (25, 5);
        let mut a = Mat::from_fn(m, n, |i, j| {
            ((i * 3 + j * 17) as f64 * 0.29).sin() + if i == j { 1.0 } else { 0.0 }
        });
        for i in 0..m {
            a[(i, 3)] = a[(i, 0)] + 2.0 * a[(i, 1)];
        }
        let rhs: Vec<f64> = (0..m).map(|i| (i as f64 * 0.77).cos()).collect();
        let (x, rank, cond) = basic_solution(&a, &rhs);
        assert_eq!(rank, 4);
        assert!(cond.is_finite());
        let resid = |a: &Mat<f64>, x: &[f64]| -> f64 {
            (0..m)
                .map(|i| ((0..a.ncols()).map(|j| a[(i, j)] * x[j]).sum::<f64>() - rhs[i]).powi(2))
                .sum()
        };
        let keep = [0usize, 1, 2, 4];
        let sub = Mat::from_fn(m, 4, |i, c| a[(i, keep[c])]);
        let b = Mat::from_fn(m, 1, |i, _| rhs[i]);
        let s = faer::linalg::solvers::SolveLstsq::solve_lstsq(&sub.qr(), &b);
        let want = resid(&sub, &(0..4).map(|c| s[(c, 0)]).collect::<Vec<_>>());
        assert!(
            (resid(&a, &x) - want).abs() < 1e-10,
            "{} vs {want}",
            resid(&a, &x)
        );
    }

    #[test]
    fn nonneg_matches_a_brute_force_over_active_sets() {
        let (m, n) = (30, 5);
        let a = Mat::from_fn(m, n, |i, j| {
            ((i * 5 + j * 11) as f64 * 0.53).cos() + 0.1 * j as f64
        });
        let rhs: Vec<f64> = (0..m).map(|i| ((i as f64) * 0.9).sin() - 0.2).collect();
        let sys = System {
            data: a.clone(),
            rhs: rhs.clone(),
            smooth: None,
            aniso: None,
            points: None,
            col_scale: vec![1.0; n],
            rows_per_slice: m,
        };
        let f = Factored::new(&sys);
        let x = f.solve(0.0, 0.0).nonneg().unwrap();
        assert!(x.iter().all(|v| *v >= 0.0));
        let misfit = |x: &[f64]| -> f64 {
            (0..m)
                .map(|i| ((0..n).map(|j| a[(i, j)] * x[j]).sum::<f64>() - rhs[i]).powi(2))
                .sum()
        };
        // Every subset's unconstrained solution that is feasible is a candidate; the NNLS
        // optimum is the best of them.
        let mut best = misfit(&vec![0.0; n]);
        for mask in 1u32..(1 << n) {
            let idx: Vec<usize> = (0..n).filter(|j| mask & (1 << j) != 0).collect();
            let sub = Mat::from_fn(m, idx.len(), |i, c| a[(i, idx[c])]);
            let b = Mat::from_fn(m, 1, |i, _| rhs[i]);
            let s = faer::linalg::solvers::SolveLstsq::solve_lstsq(&sub.qr(), &b);
            if (0..idx.len()).all(|c| s[(c, 0)] >= 0.0) {
                let mut full = vec![0.0; n];
                for (c, &j) in idx.iter().enumerate() {
                    full[j] = s[(c, 0)];
                }
                best = best.min(misfit(&full));
            }
        }
        assert!(
            (misfit(&x) - best).abs() < 1e-10 * best.max(1.0),
            "{} vs {best}",
            misfit(&x)
        );
    }
}
