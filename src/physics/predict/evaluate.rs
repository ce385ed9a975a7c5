//! Stage 4 of the MACF route: per (hz, sample azimuth φ) the projection `prj_φ(Λ_W R_diffuse)`
//! ([`Projection`]) on a grid of spacing dx (trapezoid along the projection direction, 4×
//! finer near the origin where an exponential MACF has its cusp), then its 1D Fourier
//! transform at each u of that hz (Eq. 8.21): `P̄(u ê_φ)` in um², the expected periodogram of
//! the W × W Kirchhoff window, `Λ_W(x, y) = (1 − |x|/W)(1 − |y|/W)`. The coherent part is
//! `c W² sinc²(u_x W/2) sinc²(u_y W/2)` ([`evaluate`]).

use super::angles::Geometry;
use super::assemble::{PBar, PBarTable};
use super::cusp::Correction;
use super::slices::MacfSlices;
use crate::physics::geometry::on_sample;
use crate::physics::macf::Macf2d;
use crate::physics::truth::sinc;
use num_complex::Complex64;
use rayon::prelude::*;

/// Stage 4: P̄ (diffuse and coherent, um²) at every predicted angle of `geometry` and sample
/// azimuth of `azimuths` (rad), for wavenumber `k` (rad/um) and Kirchhoff window side `window`
/// (um). Negative diffuse values (truncation ringing or noise) are set to 0 with a warning.
pub(crate) fn evaluate(
    geometry: &Geometry,
    slices: &MacfSlices,
    azimuths: &[f64],
    k: f64,
    window: f64,
    warnings: &mut Vec<String>,
) -> PBarTable {
    let jobs: Vec<(usize, usize)> = (0..geometry.hz_values.len())
        .flat_map(|h| (0..azimuths.len()).map(move |a| (h, a)))
        .collect();
    let projections: Vec<(Projection, Option<Correction>)> = jobs
        .par_iter()
        .map(|&(hi, ai)| {
            (
                Projection::new(&slices.macfs[hi], azimuths[ai], window),
                Correction::new(&slices.cusps[hi], azimuths[ai], window),
            )
        })
        .collect();
    let mut table = PBarTable::new(geometry.angles.len(), azimuths.len());
    let mut clamped = 0usize;
    let mut most_negative = 0.0_f64;
    for g in &geometry.angles {
        let hi = geometry.hz_index(g.half.hz);
        let u = g.frequency(k);
        for (ai, &azimuth) in azimuths.iter().enumerate() {
            let (projection, cusp) = &projections[hi * azimuths.len() + ai];
            let mut p_diffuse = projection.transform(u) + cusp.as_ref().map_or(0.0, |c| c.at(u));
            if p_diffuse < 0.0 {
                clamped += 1;
                most_negative = most_negative.min(p_diffuse);
                p_diffuse = 0.0;
            }
            let [ux, uy] = on_sample(u, azimuth);
            let p_coherent = slices.coherent[hi]
                * window
                * window
                * sinc(ux * window / 2.0).powi(2)
                * sinc(uy * window / 2.0).powi(2);
            table.push(PBar {
                diffuse: p_diffuse,
                coherent: p_coherent,
            });
        }
    }
    if clamped > 0 {
        warnings.push(format!(
            "{clamped} diffuse value(s) came out negative (truncation ringing or noise, most negative P = {most_negative:.3e} um²) and were set to 0"
        ));
    }
    table
}

/// `prj_φ(Λ_W R)(s)` on the grid `s_i = i δ`, i ≥ 0 (Hermitian: `prj(−s) = conj prj(s)`).
/// Also the slice of the 2D MPSD along any direction for [`crate::physics::brdf`].
pub(crate) struct Projection {
    delta: f64,
    values: Vec<Complex64>,
}

/// Samples along the projection direction per grid step near the origin, and how far out
/// (in grid steps) that finer sampling is kept: an exponential MACF has a cusp at 0 that the
/// trapezoid rule resolves only with sub-sample steps.
const FINE_SUBSTEPS: usize = 4;
const FINE_RADIUS: usize = 8;

impl Projection {
    pub(crate) fn new(macf: &Macf2d, phi: f64, window: f64) -> Projection {
        let delta = macf.min_dx();
        let radius = macf.radius();
        let n_s = (radius / delta).ceil() as usize + 1;
        let (sp, cp) = phi.sin_cos();
        let values = (0..n_s)
            .map(|i| {
                let s = i as f64 * delta;
                let dt = if i < FINE_RADIUS {
                    delta / FINE_SUBSTEPS as f64
                } else {
                    delta
                };
                let t_max = (radius * radius - s * s).max(0.0).sqrt();
                let n_t = (t_max / dt).ceil() as i64;
                let mut sum = Complex64::new(0.0, 0.0);
                for j in -n_t..=n_t {
                    let t = j as f64 * dt;
                    // p = s ê_φ + t ê_⊥ in sample coordinates.
                    let (x, y) = (s * cp - t * sp, s * sp + t * cp);
                    let lambda =
                        (1.0 - x.abs() / window).max(0.0) * (1.0 - y.abs() / window).max(0.0);
                    sum += macf.eval(x, y) * lambda;
                }
                sum * dt
            })
            .collect();
        Projection { delta, values }
    }

    /// `P̄(u ê_φ) = ∫ prj(s) e^{−ius} ds` (Eq. 8.21) by the trapezoid rule, um²; real because
    /// the MACF is Hermitian.
    pub(crate) fn transform(&self, u: f64) -> f64 {
        let mut sum = 0.5 * self.values[0].re;
        for (i, v) in self.values.iter().enumerate().skip(1) {
            let (s, c) = (u * i as f64 * self.delta).sin_cos();
            // Re(v e^{−ius}) = v.re cos + v.im sin.
            sum += v.re * c + v.im * s;
        }
        2.0 * self.delta * sum
    }
}
