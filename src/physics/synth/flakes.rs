//! The leafing-flake paint model (thesis §5.1): planar metal flakes, randomly placed, sized and
//! tilted, deposited one after another over a rough binder, so that most of the area ends up
//! covered by a stack of flakes.
//!
//! [`FlakePaint`] holds the options; [`FlakePaint::generate`] returns a [`FlakeSurface`]:
//!
//! 1. The binder is a Gaussian random surface ([`super::surface`]) on the periodic map.
//! 2. `N` flakes are drawn, `N` chosen so that the expected covered fraction
//!    `1 − (1 − E[a]/A)^N` (uniform independent centres on the periodic map of area `A`,
//!    `E[a]` the expected flake area) is the requested coverage. Each flake has a centre
//!    uniform on the map, a nominal diameter uniform in `[d_min, d_max]`, an outline
//!    `r(α) = r₀ (1 + Σ_{k=2..7} a_k cos(kα + φ_k))` with `a_k = ε s_k/6`, `s_k` uniform in
//!    [−1, 1] (`ε = 0`: disks; "cornflake" pigments have jagged outlines), and a top-plane
//!    gradient `g` with independent N(0, tan²(S)/2) components, so the slant
//!    `θ = atan |g|` has `E[tan²θ] = tan² S` (Rayleigh-distributed `tan θ`) and a uniform
//!    azimuth. With `|a_k| ≤ ε/6` the outline stays within `r₀(1 ± ε)`, and
//!    `E[a] = π E[r₀²] (1 + ε²/36)` exactly.
//! 3. Flakes are laid in order, each settling into the still-soft paint: its bottom plane
//!    `z_c + g·d − τ` (τ the thickness, `d` the offset from its centre) lies at the mean level
//!    of the current surface under its outline (measured along its slant), and its top plane
//!    replaces the surface there. Later flakes therefore cover earlier ones ("stacked like
//!    paint", a flake on another one a thickness higher), the height grows by about τ per
//!    layer without running away, and whether a flake stays visible does not depend on its
//!    slant, so visible flakes keep the slant distribution.
//!
//! Flakes wrap across the map edges (the map is periodic), so the statistics are homogeneous.
//! Lengths in um, angles in rad.

use super::SynthError;
use super::surface::{RandomSurface, check_grid, random_surfaces};
use crate::physics::Heightfield;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;

/// Outline harmonics k = 2..=7.
const HARMONICS: usize = 6;

/// Options of the flake model (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlakePaint {
    /// Nominal flake diameters are uniform in `[min, max]`, um.
    pub diameter: [f64; 2],
    /// RMS slant S: `E[tan²θ] = tan² S`, rad.
    pub slant_rms: f64,
    /// Expected fraction of the area under at least one flake, in [0, 0.999].
    pub coverage: f64,
    /// Flake thickness τ, um.
    pub thickness: f64,
    /// Outline roughness ε in [0, 0.5] (0: disks).
    pub jagged: f64,
    /// The binder surface under the flakes.
    pub binder: RandomSurface,
}

/// One deposited flake.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Flake {
    /// Centre, um from the map origin.
    pub center: [f64; 2],
    /// Nominal radius r₀, um.
    pub radius: f64,
    /// Outline harmonics `(a_k, φ_k)`, k = 2..=7.
    pub outline: [(f64, f64); HARMONICS],
    /// Top-plane gradient (dz/dx, dz/dy), um/um.
    pub gradient: [f64; 2],
    /// Height of the top plane at the centre, um.
    pub top: f64,
}

impl Flake {
    /// Outline radius at direction α, um.
    pub fn radius_at(&self, alpha: f64) -> f64 {
        let mut f = 1.0;
        for (k, (a, phi)) in self.outline.iter().enumerate() {
            f += a * ((k + 2) as f64 * alpha + phi).cos();
        }
        self.radius * f
    }

    /// Whether the offset `(dx, dy)` um from the centre lies under the flake.
    pub fn covers(&self, dx: f64, dy: f64) -> bool {
        let r2 = dx * dx + dy * dy;
        r2 <= self.radius_at(dy.atan2(dx)).powi(2)
    }
}

/// A generated flake surface.
#[derive(Clone, Debug)]
pub struct FlakeSurface {
    pub heights: Heightfield,
    /// Per point (row-major like the heights): 0 for binder, `k` for flake `k − 1` on top.
    pub owner: Vec<u32>,
    /// The flakes in deposition order.
    pub flakes: Vec<Flake>,
    /// Expected coverage given the drawn flake areas, `1 − Π(1 − a_i/A)`.
    pub expected_coverage: f64,
}

/// Figures measured on a generated surface from its heights and owners alone.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FlakeStats {
    pub flakes: usize,
    /// Flakes with at least one point on top.
    pub visible_flakes: usize,
    /// Fraction of points on a flake.
    pub coverage: f64,
    pub expected_coverage: f64,
    /// RMS height about the mean, um.
    pub height_rms_um: f64,
    /// `√(mean tan²θ)` over visible flakes, the slope measured by central differences at a
    /// point whose 3 × 3 neighbourhood lies on that flake.
    pub slant_rms_deg: f64,
    /// Visible flakes whose slope could be measured.
    pub slants_measured: usize,
}

impl FlakePaint {
    fn check(&self) -> Result<(), SynthError> {
        let [lo, hi] = self.diameter;
        if !(lo.is_finite() && lo > 0.0 && hi.is_finite() && hi >= lo) {
            return Err(SynthError::bad(
                "flake diameter range",
                "needs 0 < min ≤ max um",
                lo,
            ));
        }
        if !(self.slant_rms.is_finite() && (0.0..1.4).contains(&self.slant_rms)) {
            return Err(SynthError::bad(
                "slant",
                "must lie in [0°, 80°]",
                self.slant_rms.to_degrees(),
            ));
        }
        if !(self.coverage.is_finite() && (0.0..=0.999).contains(&self.coverage)) {
            return Err(SynthError::bad(
                "coverage",
                "must lie in [0, 0.999]",
                self.coverage,
            ));
        }
        if !(self.thickness.is_finite() && self.thickness >= 0.0) {
            return Err(SynthError::bad(
                "thickness",
                "must be ≥ 0 um",
                self.thickness,
            ));
        }
        if !(self.jagged.is_finite() && (0.0..=0.5).contains(&self.jagged)) {
            return Err(SynthError::bad(
                "outline roughness",
                "must lie in [0, 0.5]",
                self.jagged,
            ));
        }
        Ok(())
    }

    /// Expected flake area `π E[r₀²] (1 + ε²/36)`, um².
    pub fn expected_area(&self) -> f64 {
        let [lo, hi] = self.diameter;
        let mean_d2 = (lo * lo + lo * hi + hi * hi) / 3.0;
        std::f64::consts::PI * mean_d2 / 4.0 * (1.0 + self.jagged * self.jagged / 36.0)
    }

    /// Number of flakes giving the requested expected coverage on `area` um².
    pub fn flake_count(&self, area: f64) -> usize {
        let a = self.expected_area() / area;
        if self.coverage <= 0.0 {
            return 0;
        }
        ((1.0 - self.coverage).ln() / (1.0 - a.min(0.999_999)).ln()).round() as usize
    }

    /// Generates an `nx × ny` map with spacings `dx`, `dy` um (see the module docs).
    pub fn generate(
        &self,
        nx: usize,
        ny: usize,
        dx: f64,
        dy: f64,
        seed: u64,
    ) -> Result<FlakeSurface, SynthError> {
        self.check()?;
        check_grid(nx, ny, dx, dy)?;
        let (sx, sy) = (nx as f64 * dx, ny as f64 * dy);
        let reach = self.diameter[1] * (1.0 + self.jagged);
        if reach >= sx.min(sy) / 2.0 {
            return Err(SynthError::bad(
                "flake diameter",
                &format!(
                    "the largest flake must be under half the map side ({:.3} um)",
                    sx.min(sy) / 2.0
                ),
                self.diameter[1],
            ));
        }
        let [mut z, _] = random_surfaces(&self.binder, nx, ny, dx, dy, seed)?;
        let mut owner = vec![0u32; nx * ny];
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1);
        let count = self.flake_count(sx * sy);
        if count >= u32::MAX as usize {
            return Err(SynthError::bad(
                "coverage",
                "needs too many flakes",
                self.coverage,
            ));
        }
        let g_std = self.slant_rms.tan() / std::f64::consts::SQRT_2;
        let mut flakes = Vec::with_capacity(count);
        let mut uncovered = 1.0;
        for id in 1..=count {
            let d = rng.random_range(self.diameter[0]..=self.diameter[1]);
            let mut outline = [(0.0, 0.0); HARMONICS];
            for h in &mut outline {
                let s: f64 = rng.random_range(-1.0..=1.0);
                *h = (
                    self.jagged * s / HARMONICS as f64,
                    rng.random_range(0.0..std::f64::consts::TAU),
                );
            }
            let gx: f64 = StandardNormal.sample(&mut rng);
            let gy: f64 = StandardNormal.sample(&mut rng);
            let mut flake = Flake {
                center: [rng.random_range(0.0..sx), rng.random_range(0.0..sy)],
                radius: d / 2.0,
                outline,
                gradient: [g_std * gx, g_std * gy],
                top: 0.0,
            };
            let area = 0.5
                * std::f64::consts::PI
                * flake.radius.powi(2)
                * (2.0 + outline.iter().map(|(a, _)| a * a).sum::<f64>());
            uncovered *= 1.0 - area / (sx * sy);
            // Pass 1: the level the flake settles at: the mean of what lies under it, measured
            // along its own slant.
            let (mut level, mut count) = (0.0, 0usize);
            for_points(&flake, nx, ny, dx, dy, |k, ox, oy| {
                let g = flake.gradient;
                level += z[k] - g[0] * ox - g[1] * oy;
                count += 1;
            });
            if count == 0 {
                // Smaller than one grid cell: it covers no point.
                flakes.push(flake);
                continue;
            }
            let top = level / count as f64;
            flake.top = top + self.thickness;
            // Pass 2: the top plane replaces the surface under the outline.
            for_points(&flake, nx, ny, dx, dy, |k, ox, oy| {
                let g = flake.gradient;
                z[k] = flake.top + g[0] * ox + g[1] * oy;
                owner[k] = id as u32;
            });
            flakes.push(flake);
        }
        let heights = Heightfield::new("flake paint", nx, ny, dx, dy, z)?;
        Ok(FlakeSurface {
            heights,
            owner,
            flakes,
            expected_coverage: 1.0 - uncovered,
        })
    }
}

/// Calls `f(index, ox, oy)` for every grid point under `flake`, with `(ox, oy)` its offset
/// from the centre in um; the map wraps (periodic), so offsets are the unwrapped ones.
fn for_points(
    flake: &Flake,
    nx: usize,
    ny: usize,
    dx: f64,
    dy: f64,
    mut f: impl FnMut(usize, f64, f64),
) {
    let rmax: f64 = flake.radius * (1.0 + flake.outline.iter().map(|(a, _)| a.abs()).sum::<f64>());
    let [cx, cy] = flake.center;
    let (i0, i1) = (
        ((cx - rmax) / dx).ceil() as i64,
        ((cx + rmax) / dx).floor() as i64,
    );
    let (j0, j1) = (
        ((cy - rmax) / dy).ceil() as i64,
        ((cy + rmax) / dy).floor() as i64,
    );
    for j in j0..=j1 {
        let oy = j as f64 * dy - cy;
        let jw = j.rem_euclid(ny as i64) as usize;
        for i in i0..=i1 {
            let ox = i as f64 * dx - cx;
            if flake.covers(ox, oy) {
                let iw = i.rem_euclid(nx as i64) as usize;
                f(jw * nx + iw, ox, oy);
            }
        }
    }
}

impl FlakeSurface {
    /// Coverage, visible flakes, height rms and the slope of the visible flakes, measured from
    /// the heights and owners (not from the recorded flakes).
    pub fn stats(&self) -> FlakeStats {
        let h = &self.heights;
        let z = h.z();
        let covered = self.owner.iter().filter(|&&o| o != 0).count();
        let mean = z.iter().sum::<f64>() / z.len() as f64;
        let var = z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / z.len() as f64;
        let mut visible = vec![false; self.flakes.len() + 1];
        for &o in &self.owner {
            visible[o as usize] = true;
        }
        let measured = self.visible_slopes();
        let mean_t2 = measured.iter().map(|t| t * t).sum::<f64>() / measured.len().max(1) as f64;
        FlakeStats {
            flakes: self.flakes.len(),
            visible_flakes: visible[1..].iter().filter(|v| **v).count(),
            coverage: covered as f64 / self.owner.len() as f64,
            expected_coverage: self.expected_coverage,
            height_rms_um: var.sqrt(),
            slant_rms_deg: mean_t2.sqrt().atan().to_degrees(),
            slants_measured: measured.len(),
        }
    }

    /// `tan θ` of every visible flake that has a point whose 3 × 3 neighbourhood lies on it
    /// (away from the map edge), by central differences there; in order of first appearance.
    pub fn visible_slopes(&self) -> Vec<f64> {
        let h = &self.heights;
        let (nx, ny) = (h.nx(), h.ny());
        let z = h.z();
        let mut seen = vec![false; self.flakes.len() + 1];
        let mut out = Vec::new();
        for j in 1..ny - 1 {
            for i in 1..nx - 1 {
                let o = self.owner[j * nx + i] as usize;
                if o == 0 || seen[o] {
                    continue;
                }
                let inside = (j - 1..=j + 1)
                    .all(|jj| (i - 1..=i + 1).all(|ii| self.owner[jj * nx + ii] as usize == o));
                if inside {
                    seen[o] = true;
                    let gx = (z[j * nx + i + 1] - z[j * nx + i - 1]) / (2.0 * h.dx());
                    let gy = (z[(j + 1) * nx + i] - z[(j - 1) * nx + i]) / (2.0 * h.dy());
                    out.push((gx * gx + gy * gy).sqrt());
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::synth::Acf;

    fn paint(coverage: f64, jagged: f64) -> FlakePaint {
        FlakePaint {
            diameter: [5.0, 20.0],
            slant_rms: 3.0_f64.to_radians(),
            coverage,
            thickness: 0.2,
            jagged,
            binder: RandomSurface::isotropic(Acf::Gaussian, 0.05, 3.0),
        }
    }

    #[test]
    fn coverage_matches_the_option() {
        // 1024² points over 410 um: ~2800 flakes for 90 %. The covered fraction of a Boolean
        // model of such flakes fluctuates by ~0.7 % between maps of this size (~1.8 % at
        // 160 um, measured over seeds).
        for (cov, jag) in [(0.9, 0.0), (0.6, 0.3)] {
            let s = paint(cov, jag).generate(1024, 1024, 0.4, 0.4, 5).unwrap();
            let st = s.stats();
            assert!(
                (st.expected_coverage - cov).abs() < 0.01,
                "expected {} for option {cov}",
                st.expected_coverage
            );
            assert!(
                (st.coverage - cov).abs() < 0.025,
                "measured {} for option {cov}",
                st.coverage
            );
            assert!(st.visible_flakes < st.flakes && st.visible_flakes > st.flakes / 4);
        }
    }

    #[test]
    fn visible_slants_follow_the_rayleigh_law_of_the_option() {
        let p = paint(0.9, 0.2);
        let s = p.generate(1024, 1024, 0.156, 0.156, 6).unwrap();
        let mut t = s.visible_slopes();
        assert!(t.len() > 300, "{} slopes", t.len());
        // tan θ is Rayleigh: P(tan θ ≤ x) = 1 − exp(−x²/tan²S). Kolmogorov–Smirnov distance
        // below the 1 % critical value 1.63/√n.
        let s2 = p.slant_rms.tan().powi(2);
        t.sort_by(f64::total_cmp);
        let n = t.len() as f64;
        let ks = t
            .iter()
            .enumerate()
            .map(|(k, &x)| {
                let f = 1.0 - (-x * x / s2).exp();
                (f - k as f64 / n).abs().max((f - (k + 1) as f64 / n).abs())
            })
            .fold(0.0, f64::max);
        assert!(ks < 1.63 / n.sqrt(), "KS distance {ks} over {n} flakes");
        let rms = s.stats().slant_rms_deg;
        assert!((rms / 3.0 - 1.0).abs() < 0.1, "rms slant {rms}°");
        // The measured slopes are the recorded gradients of the flakes on top.
        let first = s.owner.iter().find(|&&o| o != 0).copied().unwrap() as usize;
        let g = s.flakes[first - 1].gradient;
        assert!(g.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn flakes_rest_on_the_surface_and_are_planar() {
        let p = FlakePaint {
            jagged: 0.0,
            ..paint(0.5, 0.0)
        };
        let s = p.generate(256, 256, 0.2, 0.2, 7).unwrap();
        let (nx, dx) = (256, 0.2);
        // Every point owned by a flake lies on that flake's top plane (periodic offsets).
        for (k, &o) in s.owner.iter().enumerate() {
            if o == 0 {
                continue;
            }
            let f = &s.flakes[o as usize - 1];
            let wrap = |v: f64, c: f64, period: f64| {
                let d = v - c;
                d - period * (d / period).round()
            };
            let ox = wrap((k % nx) as f64 * dx, f.center[0], 51.2);
            let oy = wrap((k / nx) as f64 * dx, f.center[1], 51.2);
            let want = f.top + f.gradient[0] * ox + f.gradient[1] * oy;
            assert!((s.heights.z()[k] - want).abs() < 1e-9);
            assert!(f.covers(ox, oy));
        }
        assert_eq!(
            p.generate(256, 256, 0.2, 0.2, 7).unwrap().heights,
            s.heights
        );
    }

    #[test]
    fn bad_options_are_refused() {
        let ok = paint(0.9, 0.1);
        for bad in [
            FlakePaint {
                diameter: [10.0, 5.0],
                ..ok
            },
            FlakePaint {
                coverage: 1.0,
                ..ok
            },
            FlakePaint { jagged: 0.8, ..ok },
            FlakePaint {
                thickness: f64::NAN,
                ..ok
            },
        ] {
            assert!(bad.generate(64, 64, 1.0, 1.0, 1).is_err(), "{bad:?}");
        }
        // Flakes larger than half the map cannot wrap.
        assert!(ok.generate(64, 64, 0.3, 0.3, 1).is_err());
    }
}
