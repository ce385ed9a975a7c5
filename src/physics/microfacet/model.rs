//! Evaluating dictionary elements and the fitted model in 2D (thesis Eq. 7.3–7.4).
//!
//! `Ψ_jkl(u) = ∫ B_j(|u − h tanθ_k ê_α|) A_l(α) dα`: for θ = 0 it is `2π B_j(|u|)`; otherwise a
//! ring integral over α, done by the trapezoid rule on `n` equally spaced nodes, `n` a multiple
//! of N_α so the hats' kinks fall on nodes, and large enough that consecutive ring points are
//! closer than `1/(nodes_per_arc · r_max)` (B_j oscillates with period π/r_j in |u|).
//! [`psi_direct`] evaluates J1 at every node (the slow reference); [`RadialTable`] tabulates
//! the radial profiles B_j once (linear interpolation at π/(64 r_max) steps, relative error
//! ~1e-4) so that [`psi_tabulated`] and [`Model`] cost a few flops per node.
//!
//! [`Model`] holds the fitted coefficients, which are shared across hz (§7.2.2): P̄ at any hz
//! and any frequency u (sample coordinates, rad/um) is `Σ c_jkl Ψ_jkl^hz(u)`, um². Because
//! `B_j` does not depend on hz, the sums `F_kl(D) = Σ_j c_jkl B_j(D)` are tabulated once and
//! every evaluation is one ring integral per (slant, azimuth).

use super::dictionary::{Azimuth, Dictionary};
use serde::Serialize;
use std::f64::consts::TAU;

/// Ring nodes for a ring of radius `ring` (rad/um) around points where disks up to `r_max` um
/// matter: a multiple of `n_alpha`, at least 32.
pub fn ring_nodes(ring: f64, r_max: f64, nodes_per_arc: f64, n_alpha: usize) -> usize {
    let n = (nodes_per_arc * TAU * ring * r_max).ceil() as usize + 32;
    n.div_ceil(n_alpha) * n_alpha
}

/// Block offset of (slant, azimuth) in the element order (slant, azimuth, shape).
fn block_index(dict: &Dictionary, slant: usize, azimuth: Azimuth) -> usize {
    let mut b = 0;
    for k in 0..slant {
        b += dict.azimuths_of_slant(k).len();
    }
    b + match azimuth {
        Azimuth::All => 0,
        Azimuth::Hat(l) => l,
    }
}

/// Every element's value at frequency `u` (rad/um, sample coordinates) for half-vector height
/// `hz`, evaluating J1 at every ring node (slow reference). `out` has one entry per element.
pub fn psi_direct(
    dict: &Dictionary,
    hz: f64,
    k: f64,
    u: [f64; 2],
    nodes_per_arc: f64,
    out: &mut [f64],
) {
    let nj = dict.radii().len();
    let h = -2.0 * k * hz;
    out.iter_mut().for_each(|o| *o = 0.0);
    for (slant, &s) in dict.slopes().iter().enumerate() {
        let azimuths = dict.azimuths_of_slant(slant);
        let base = block_index(dict, slant, azimuths[0]) * nj;
        if s == 0.0 {
            let q = (u[0] * u[0] + u[1] * u[1]).sqrt();
            for j in 0..nj {
                out[base + j] = TAU * dict.shape_psd(j, q);
            }
            continue;
        }
        let ring = h * s; // centre of the copy of B at angle α: ring·ê_α
        let n = ring_nodes(ring.abs(), dict.r_max(), nodes_per_arc, dict.n_alpha());
        let w = TAU / n as f64;
        for m in 0..n {
            let alpha = TAU * m as f64 / n as f64;
            let (sa, ca) = alpha.sin_cos();
            let (dx, dy) = (u[0] - ring * ca, u[1] - ring * sa);
            let q = (dx * dx + dy * dy).sqrt();
            for (a, &az) in azimuths.iter().enumerate() {
                let aw = dict.azimuth_weight(az, alpha);
                if aw == 0.0 {
                    continue;
                }
                for j in 0..nj {
                    out[base + a * nj + j] += w * aw * dict.shape_psd(j, q);
                }
            }
        }
    }
}

/// Radial profiles `B_j(D)` of every shape on `D = i·step`, point-major (`values[i·N_Ω + j]`)
/// so one lookup serves all shapes.
#[derive(Clone, Debug)]
pub struct RadialTable {
    step: f64,
    points: usize,
    shapes: usize,
    values: Vec<f64>,
}

impl RadialTable {
    /// Tabulates up to `d_max` rad/um.
    pub fn new(dict: &Dictionary, d_max: f64) -> RadialTable {
        let step = std::f64::consts::PI / (64.0 * dict.r_max());
        let points = (d_max / step).ceil() as usize + 2;
        let shapes = dict.radii().len();
        let mut values = Vec::with_capacity(points * shapes);
        for i in 0..points {
            let d = i as f64 * step;
            values.extend((0..shapes).map(|j| dict.shape_psd(j, d)));
        }
        RadialTable {
            step,
            points,
            shapes,
            values,
        }
    }

    /// Largest tabulated D, rad/um.
    pub fn d_max(&self) -> f64 {
        (self.points - 2) as f64 * self.step
    }

    /// `out[j] = B_j(d)` by linear interpolation (`d ≤ d_max`).
    #[inline]
    fn lookup(&self, d: f64, out: &mut [f64]) {
        let x = d / self.step;
        let i = (x as usize).min(self.points - 2);
        let f = x - i as f64;
        let lo = &self.values[i * self.shapes..(i + 1) * self.shapes];
        let hi = &self.values[(i + 1) * self.shapes..(i + 2) * self.shapes];
        for ((o, a), b) in out.iter_mut().zip(lo).zip(hi) {
            *o = a + (b - a) * f;
        }
    }
}

/// Ring nodes of every slanted slant at one hz: `(offset x, offset y)` of the copy of B at
/// each node, the node's piece (hat index) and position within it.
#[derive(Clone, Debug)]
pub struct Rings {
    rings: Vec<Ring>,
}

#[derive(Clone, Debug)]
struct Ring {
    slant: usize,
    weight: f64,
    nodes: Vec<(f64, f64, usize, f64)>,
}

impl Rings {
    pub fn new(dict: &Dictionary, hz: f64, k: f64, nodes_per_arc: f64) -> Rings {
        let h = -2.0 * k * hz;
        let na = dict.n_alpha();
        let rings = dict
            .slopes()
            .iter()
            .enumerate()
            .filter(|(_, s)| **s > 0.0)
            .map(|(slant, &s)| {
                let ring = h * s;
                let n = ring_nodes(ring.abs(), dict.r_max(), nodes_per_arc, na);
                let per_piece = n / na;
                let nodes = (0..n)
                    .map(|m| {
                        let alpha = TAU * m as f64 / n as f64;
                        let (sa, ca) = alpha.sin_cos();
                        let piece = m / per_piece;
                        let t = (m % per_piece) as f64 / per_piece as f64;
                        (ring * ca, ring * sa, piece, t)
                    })
                    .collect();
                Ring {
                    slant,
                    weight: TAU / n as f64,
                    nodes,
                }
            })
            .collect();
        Rings { rings }
    }

    /// Largest distance of a ring node from the origin, rad/um.
    pub fn radius(&self) -> f64 {
        self.rings
            .iter()
            .flat_map(|r| r.nodes.first())
            .map(|n| n.0.hypot(n.1))
            .fold(0.0, f64::max)
    }
}

/// Every element's value at `u` (as [`psi_direct`]) from the tables: `rings` for the hz wanted.
/// `u` must satisfy `|u| + rings.radius() ≤ table.d_max()`.
pub fn psi_tabulated(
    dict: &Dictionary,
    table: &RadialTable,
    rings: &Rings,
    u: [f64; 2],
    out: &mut [f64],
) {
    let nj = dict.radii().len();
    let na = dict.n_alpha();
    out.iter_mut().for_each(|o| *o = 0.0);
    let mut b = vec![0.0; nj];
    table.lookup(u[0].hypot(u[1]), &mut b);
    for (o, v) in out[..nj].iter_mut().zip(&b) {
        *o = TAU * v;
    }
    for ring in &rings.rings {
        let base = block_index(dict, ring.slant, dict.azimuths_of_slant(ring.slant)[0]) * nj;
        for &(cx, cy, piece, t) in &ring.nodes {
            let q = (u[0] - cx).hypot(u[1] - cy);
            table.lookup(q, &mut b);
            if na == 1 {
                for (o, v) in out[base..base + nj].iter_mut().zip(&b) {
                    *o += ring.weight * v;
                }
            } else {
                let (w0, w1) = (ring.weight * (1.0 - t), ring.weight * t);
                let (l0, l1) = (piece, (piece + 1) % na);
                for (j, v) in b.iter().enumerate() {
                    out[base + l0 * nj + j] += w0 * v;
                    out[base + l1 * nj + j] += w1 * v;
                }
            }
        }
    }
}

/// Ring nodes for the values at a pair of points `±t ê_γ` on a line through the origin, γ a
/// hat centre modulo π. The distance from `t ê_γ` to the ring point at angle `γ + φ` depends
/// on cos φ only, and that from `−t ê_γ` is the one at `π − φ`; and the hats are symmetric
/// under reflection about the line. So half a turn of nodes (φ = 0..π) serves both points,
/// each node's value going to the hats at `γ ± φ` (for +t) and `γ + π ∓ φ` (for −t).
#[derive(Clone, Debug)]
pub struct LineRings {
    rings: Vec<LineRing>,
}

#[derive(Clone, Debug)]
struct LineRing {
    slant: usize,
    /// Ring radius |h| tan θ, rad/um.
    radius: f64,
    /// cos φ_m, m = 0..=n/2.
    cos: Vec<f64>,
    /// Weights per half-node and azimuthal function: `(plus, minus)[m·n_az + a]`.
    plus: Vec<f64>,
    minus: Vec<f64>,
}

impl LineRings {
    /// For half-vector height `hz`, wavenumber `k`, line direction `gamma` (rad).
    pub fn new(dict: &Dictionary, hz: f64, k: f64, gamma: f64, nodes_per_arc: f64) -> LineRings {
        let na = dict.n_alpha();
        let rings = dict
            .slopes()
            .iter()
            .enumerate()
            .filter(|(_, s)| **s > 0.0)
            .map(|(slant, &s)| {
                let radius = 2.0 * k * hz * s;
                // Even and a multiple of N_α, so the kinks of the hats fall on nodes from γ and
                // from γ + π.
                let n = ring_nodes(radius, dict.r_max(), nodes_per_arc, 2 * na);
                let w = TAU / n as f64;
                let azimuths = dict.azimuths_of_slant(slant);
                let n_az = azimuths.len();
                let half = n / 2;
                let mut cos = Vec::with_capacity(half + 1);
                let mut plus = vec![0.0; (half + 1) * n_az];
                let mut minus = vec![0.0; (half + 1) * n_az];
                for m in 0..=half {
                    let phi = TAU * m as f64 / n as f64;
                    cos.push(phi.cos());
                    let ends = m == 0 || m == half;
                    for (a, &az) in azimuths.iter().enumerate() {
                        let aw = |alpha: f64| dict.azimuth_weight(az, alpha);
                        // The copy of B at ring angle α sits at −radius·ê_α (h < 0), so the
                        // ring point nearest to +t ê_γ is at α = γ + π; the node φ is α − γ − π.
                        let (p, q) = (gamma + std::f64::consts::PI, gamma);
                        plus[m * n_az + a] = w * if ends {
                            aw(p + phi)
                        } else {
                            aw(p + phi) + aw(p - phi)
                        };
                        minus[m * n_az + a] = w * if ends {
                            aw(q - phi)
                        } else {
                            aw(q - phi) + aw(q + phi)
                        };
                    }
                }
                LineRing {
                    slant,
                    radius,
                    cos,
                    plus,
                    minus,
                }
            })
            .collect();
        LineRings { rings }
    }
}

/// Every element's value at `t ê_γ` (into `plus`) and `−t ê_γ` (into `minus`), `t ≥ 0`, from
/// the tables (as [`psi_tabulated`] at both points; `t + ring radius ≤ table.d_max()`).
pub fn psi_line_pair(
    dict: &Dictionary,
    table: &RadialTable,
    rings: &LineRings,
    t: f64,
    plus: &mut [f64],
    minus: &mut [f64],
) {
    let nj = dict.radii().len();
    plus.iter_mut().for_each(|o| *o = 0.0);
    minus.iter_mut().for_each(|o| *o = 0.0);
    let mut b = vec![0.0; nj];
    table.lookup(t, &mut b);
    for j in 0..nj {
        plus[j] = TAU * b[j];
        minus[j] = TAU * b[j];
    }
    for ring in &rings.rings {
        let n_az = dict.azimuths_of_slant(ring.slant).len();
        let base = block_index(dict, ring.slant, dict.azimuths_of_slant(ring.slant)[0]) * nj;
        let (r2t2, two_tr) = (t * t + ring.radius * ring.radius, 2.0 * t * ring.radius);
        for (m, &c) in ring.cos.iter().enumerate() {
            // Distance from +t ê_γ to the copy at φ from the nearest ring point: D² = t² + R²
            // − 2tR cos φ (φ = 0 is the nearest point).
            let d = (r2t2 - two_tr * c).max(0.0).sqrt();
            table.lookup(d, &mut b);
            for a in 0..n_az {
                let (wp, wm) = (ring.plus[m * n_az + a], ring.minus[m * n_az + a]);
                let out_p = &mut plus[base + a * nj..base + (a + 1) * nj];
                for (o, v) in out_p.iter_mut().zip(&b) {
                    *o += wp * v;
                }
                let out_m = &mut minus[base + a * nj..base + (a + 1) * nj];
                for (o, v) in out_m.iter_mut().zip(&b) {
                    *o += wm * v;
                }
            }
        }
    }
}

/// Fitted coefficient of one element, for the facet-distribution JSON.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FacetWeight {
    /// Disk radius, um.
    pub radius_um: f64,
    /// Slant θ_k, degrees, and its slope tan θ_k.
    pub slant_deg: f64,
    pub slope: f64,
    /// `"all"` or the hat's centre α_l, degrees.
    pub azimuth: String,
    /// The coefficient c_jkl (dimensionless: B_j carries the units).
    pub coefficient: f64,
    /// Its share of the sum rule, `c ∫Ψ d²u/(2π)²`: under the probabilistic reading (§6.4.1)
    /// the fraction of facets with this shape and orientation; the shares sum to the model's
    /// diffuse fraction.
    pub share: f64,
}

/// The fitted shaped-microfacet MPSD: coefficients shared across hz (see the module docs).
#[derive(Clone, Debug)]
pub struct Model {
    dict: Dictionary,
    coeffs: Vec<f64>,
    k: f64,
    /// `F_kl(D)` per slant: `combined[slant][i·n_az + a]`.
    combined: Vec<Vec<f64>>,
    step: f64,
    points: usize,
    nodes_per_arc: f64,
}

/// Ring sampling of the final evaluation (finer than the regulariser's).
const EVAL_NODES_PER_ARC: f64 = 4.0;

impl Model {
    /// A model from coefficients, one per element of `dict`, for wavenumber `k` (rad/um).
    ///
    /// # Panics
    /// If `coeffs.len() != dict.len()`.
    pub fn new(dict: Dictionary, coeffs: Vec<f64>, k: f64) -> Model {
        assert_eq!(coeffs.len(), dict.len(), "one coefficient per element");
        // |u| ≤ 2k (|h_xy| ≤ 1) and rings reach 2k hz tanθ ≤ 2k: D ≤ 4k, with margin.
        let table = RadialTable::new(&dict, 4.5 * k);
        let nj = dict.radii().len();
        let combined = (0..dict.slopes().len())
            .map(|slant| {
                let azimuths = dict.azimuths_of_slant(slant);
                let na = azimuths.len();
                let mut v = vec![0.0; table.points * na];
                for (a, &az) in azimuths.iter().enumerate() {
                    let base = block_index(&dict, slant, az) * nj;
                    for i in 0..table.points {
                        let row = &table.values[i * nj..(i + 1) * nj];
                        v[i * na + a] = row
                            .iter()
                            .zip(&coeffs[base..base + nj])
                            .map(|(b, c)| b * c)
                            .sum();
                    }
                }
                v
            })
            .collect();
        Model {
            step: table.step,
            points: table.points,
            dict,
            coeffs,
            k,
            combined,
            nodes_per_arc: EVAL_NODES_PER_ARC,
        }
    }

    pub fn dictionary(&self) -> &Dictionary {
        &self.dict
    }
    pub fn coefficients(&self) -> &[f64] {
        &self.coeffs
    }

    /// `F(D)` of one slant's azimuthal function `a`, linear interpolation.
    #[inline]
    fn combined_at(&self, slant: usize, na: usize, a: usize, d: f64) -> f64 {
        let x = d / self.step;
        let i = x as usize;
        if i + 1 >= self.points {
            // Beyond the table (|u| > 2k cannot come from a real geometry): direct sum.
            let az = self.dict.azimuths_of_slant(slant)[a];
            let base = block_index(&self.dict, slant, az) * self.dict.radii().len();
            return (0..self.dict.radii().len())
                .map(|j| self.coeffs[base + j] * self.dict.shape_psd(j, d))
                .sum();
        }
        let f = x - i as f64;
        let t = &self.combined[slant];
        t[i * na + a] * (1.0 - f) + t[(i + 1) * na + a] * f
    }

    /// Diffuse MPSD `P̄(u)` per unit area at half-vector height `hz`, frequency `u` (rad/um,
    /// sample coordinates), um².
    pub fn diffuse(&self, hz: f64, u: [f64; 2]) -> f64 {
        let h = -2.0 * self.k * hz;
        let na_dict = self.dict.n_alpha();
        let mut total = 0.0;
        for (slant, &s) in self.dict.slopes().iter().enumerate() {
            if s == 0.0 {
                total += TAU * self.combined_at(slant, 1, 0, u[0].hypot(u[1]));
                continue;
            }
            let ring = h * s;
            let n = ring_nodes(ring.abs(), self.dict.r_max(), self.nodes_per_arc, na_dict);
            let w = TAU / n as f64;
            let na = self.dict.azimuths_of_slant(slant).len();
            let per_piece = n / na_dict;
            let mut sum = 0.0;
            for m in 0..n {
                let alpha = TAU * m as f64 / n as f64;
                let (sa, ca) = alpha.sin_cos();
                let q = (u[0] - ring * ca).hypot(u[1] - ring * sa);
                if na == 1 {
                    sum += self.combined_at(slant, 1, 0, q);
                } else {
                    let piece = m / per_piece;
                    let t = (m % per_piece) as f64 / per_piece as f64;
                    sum += (1.0 - t) * self.combined_at(slant, na, piece, q)
                        + t * self.combined_at(slant, na, (piece + 1) % na, q);
                }
            }
            total += w * sum;
        }
        total
    }

    /// `∫ P̄ d²u/(2π)²` of the model — its diffuse fraction; hz-independent.
    pub fn sum_rule(&self) -> f64 {
        self.dict
            .elements()
            .iter()
            .zip(&self.coeffs)
            .map(|(e, c)| c * self.dict.element_mass(*e))
            .sum()
    }

    /// The coefficients by radius, slant and azimuth (§6.4.1).
    pub fn facet_distribution(&self) -> Vec<FacetWeight> {
        let d = &self.dict;
        d.elements()
            .iter()
            .zip(&self.coeffs)
            .map(|(e, &c)| FacetWeight {
                radius_um: d.radii()[e.shape],
                slant_deg: d.slopes()[e.slant].atan().to_degrees(),
                slope: d.slopes()[e.slant],
                azimuth: match e.azimuth {
                    Azimuth::All => "all".into(),
                    Azimuth::Hat(l) => format!("{}", 360.0 * l as f64 / d.n_alpha() as f64),
                },
                coefficient: c,
                share: c * d.element_mass(*e),
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_pairs_match_pointwise_evaluation() {
        for na in [1usize, 2, 3] {
            let dict = Dictionary::new(0.5, 2.0, 3, 4, na);
            let (k, hz) = (TAU / 0.5, 0.8);
            let table = RadialTable::new(&dict, 4.5 * k);
            let rings = Rings::new(&dict, hz, k, 6.0);
            let mut angles: Vec<f64> = (0..na)
                .map(|l| (TAU * l as f64 / na as f64).rem_euclid(std::f64::consts::PI))
                .collect();
            angles.dedup();
            let n = dict.len();
            let (mut p, mut m, mut a, mut b) =
                (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
            for &g in &angles {
                let lines = LineRings::new(&dict, hz, k, g, 6.0);
                for t in [0.0, 0.7, 3.1, 11.0] {
                    psi_line_pair(&dict, &table, &lines, t, &mut p, &mut m);
                    let (s, c) = g.sin_cos();
                    psi_tabulated(&dict, &table, &rings, [t * c, t * s], &mut a);
                    psi_tabulated(&dict, &table, &rings, [-t * c, -t * s], &mut b);
                    let peak = a.iter().chain(&b).cloned().fold(0.0, f64::max);
                    for e in 0..n {
                        assert!(
                            (p[e] - a[e]).abs() < 2e-4 * peak,
                            "N_α {na} γ {g} t {t} e {e}: {} vs {}",
                            p[e],
                            a[e]
                        );
                        assert!(
                            (m[e] - b[e]).abs() < 2e-4 * peak,
                            "N_α {na} γ {g} −t {t} e {e}: {} vs {}",
                            m[e],
                            b[e]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn tables_and_model_agree_with_direct_evaluation() {
        let dict = Dictionary::new(0.5, 2.0, 3, 4, 2);
        let (k, hz) = (TAU / 0.5, 0.7);
        let table = RadialTable::new(&dict, 4.5 * k);
        let rings = Rings::new(&dict, hz, k, 4.0);
        let coeffs: Vec<f64> = (0..dict.len())
            .map(|i| 1.0 + 0.3 * (i as f64 * 1.7).sin())
            .collect();
        let model = Model::new(dict.clone(), coeffs.clone(), k);
        let mut direct = vec![0.0; dict.len()];
        let mut tab = vec![0.0; dict.len()];
        let mut peak = 0.0_f64;
        let mut worst = 0.0_f64;
        let mut worst_model = 0.0_f64;
        for (x, y) in [
            (0.0, 0.0),
            (1.3, -0.4),
            (-6.0, 2.0),
            (9.5, 0.1),
            (0.2, 14.0),
        ] {
            psi_direct(&dict, hz, k, [x, y], 8.0, &mut direct);
            psi_tabulated(&dict, &table, &rings, [x, y], &mut tab);
            for (a, b) in direct.iter().zip(&tab) {
                peak = peak.max(a.abs());
                worst = worst.max((a - b).abs());
            }
            let want: f64 = direct.iter().zip(&coeffs).map(|(a, c)| a * c).sum();
            let got = model.diffuse(hz, [x, y]);
            worst_model = worst_model.max((got - want).abs() / want.abs().max(1e-3));
        }
        assert!(
            worst < 1e-3 * peak,
            "tabulated vs direct: {worst} (peak {peak})"
        );
        assert!(worst_model < 1e-3, "model vs direct: {worst_model}");
        // The model's sum rule is the coefficient-weighted masses.
        let want: f64 = dict
            .elements()
            .iter()
            .zip(&coeffs)
            .map(|(e, c)| c * dict.element_mass(*e))
            .sum();
        assert!((model.sum_rule() - want).abs() < 1e-15);
        let shares: f64 = model.facet_distribution().iter().map(|f| f.share).sum();
        assert!((shares - want).abs() < 1e-12);
    }
}
