//! A 2D height map on a regular grid: the input of the 2D Kirchhoff route
//! ([`super::kirchhoff2d`]) and the output of the synthetic surface generators
//! ([`super::synth`]). Lengths in micrometres (PHYSICS.md §1).
//!
//! Layout: row-major `z[j * nx + i]`, `i` along x (the map's fast axis), `j` along y, the same
//! convention as `afm::Channel`. Point `(i, j)` sits at `(i·dx, j·dy)`; the map covers
//! `nx·dx × ny·dy`, each point standing for one `dx × dy` cell.
//!
//! Missing points (optical profilers leave NaN where they found no fringe contrast) are held
//! in a mask, never as NaN: [`Heightfield::new`] takes NaN/±Inf as "missing", stores 0 in their
//! place and remembers where they were, so no arithmetic over [`Heightfield::z`] can meet a
//! NaN. Consumers ask [`Heightfield::is_missing`] or, for a rectangle, [`Heightfield::missing_in`]
//! (O(1) from a summed-area table).

use serde::Serialize;
use thiserror::Error;

/// Why a grid cannot be a heightfield.
#[derive(Debug, Error, PartialEq)]
pub enum HeightfieldError {
    #[error("{label}: grid {nx} × {ny} needs at least 2 × 2 points")]
    TooSmall { label: String, nx: usize, ny: usize },
    #[error("{label}: grid {nx} × {ny} does not match {values} values")]
    Shape {
        label: String,
        nx: usize,
        ny: usize,
        values: usize,
    },
    #[error("{label}: sample spacing dx = {dx} um, dy = {dy} um must be positive and finite")]
    BadSpacing { label: String, dx: f64, dy: f64 },
    #[error("{label}: every one of the {points} points is missing (NaN)")]
    AllMissing { label: String, points: usize },
}

/// Where the missing points of a map are, for messages and reports.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MissingSummary {
    /// Number of missing points.
    pub count: usize,
    /// Fraction of all points.
    pub fraction: f64,
    /// Bounding box of the missing points, grid indices `[i_min, j_min, i_max, j_max]`
    /// (inclusive); `None` when nothing is missing.
    pub bounding_box: Option<[usize; 4]>,
    /// Up to 5 missing points `(i, j)` in row order.
    pub first: Vec<[usize; 2]>,
}

impl std::fmt::Display for MissingSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.bounding_box {
            None => write!(f, "no missing points"),
            Some([i0, j0, i1, j1]) => {
                let first: Vec<String> = self
                    .first
                    .iter()
                    .map(|[i, j]| format!("({i}, {j})"))
                    .collect();
                write!(
                    f,
                    "{} missing point(s) ({:.3} % of the map) within columns {i0}–{i1}, rows {j0}–{j1}; first at (column, row) {}",
                    self.count,
                    100.0 * self.fraction,
                    first.join(", ")
                )
            }
        }
    }
}

/// A height map in um on a regular grid with an optional mask of missing points.
#[derive(Clone, Debug, PartialEq)]
pub struct Heightfield {
    /// For messages and reports: file name, generator.
    pub label: String,
    nx: usize,
    ny: usize,
    dx: f64,
    dy: f64,
    z: Vec<f64>,
    /// Summed-area table of missing points, `(nx + 1) × (ny + 1)`; `None` when none are missing.
    missing_sat: Option<Vec<u32>>,
    missing: usize,
}

impl Heightfield {
    /// A map of `nx × ny` heights in um, row-major (`z[j * nx + i]`), spacings `dx`, `dy` um.
    /// Non-finite values are taken as missing points (see the module docs).
    pub fn new(
        label: impl Into<String>,
        nx: usize,
        ny: usize,
        dx: f64,
        dy: f64,
        mut z: Vec<f64>,
    ) -> Result<Self, HeightfieldError> {
        let label = label.into();
        if nx < 2 || ny < 2 {
            return Err(HeightfieldError::TooSmall { label, nx, ny });
        }
        if z.len() != nx * ny {
            return Err(HeightfieldError::Shape {
                label,
                nx,
                ny,
                values: z.len(),
            });
        }
        if !(dx.is_finite() && dx > 0.0 && dy.is_finite() && dy > 0.0) {
            return Err(HeightfieldError::BadSpacing { label, dx, dy });
        }
        let missing = z.iter().filter(|v| !v.is_finite()).count();
        if missing == z.len() {
            return Err(HeightfieldError::AllMissing {
                label,
                points: z.len(),
            });
        }
        let missing_sat = (missing > 0).then(|| {
            let w = nx + 1;
            let mut sat = vec![0u32; w * (ny + 1)];
            for j in 0..ny {
                let mut row = 0u32;
                for i in 0..nx {
                    let v = &mut z[j * nx + i];
                    if !v.is_finite() {
                        row += 1;
                        *v = 0.0;
                    }
                    sat[(j + 1) * w + i + 1] = sat[j * w + i + 1] + row;
                }
            }
            sat
        });
        Ok(Heightfield {
            label,
            nx,
            ny,
            dx,
            dy,
            z,
            missing_sat,
            missing,
        })
    }

    /// Points along x.
    pub fn nx(&self) -> usize {
        self.nx
    }
    /// Points along y.
    pub fn ny(&self) -> usize {
        self.ny
    }
    /// Spacing along x, um.
    pub fn dx(&self) -> f64 {
        self.dx
    }
    /// Spacing along y, um.
    pub fn dy(&self) -> f64 {
        self.dy
    }
    /// Extent along x, `nx·dx` um.
    pub fn size_x(&self) -> f64 {
        self.nx as f64 * self.dx
    }
    /// Extent along y, `ny·dy` um.
    pub fn size_y(&self) -> f64 {
        self.ny as f64 * self.dy
    }
    /// All heights, row-major; missing points read 0 (check [`Heightfield::is_missing`]).
    pub fn z(&self) -> &[f64] {
        &self.z
    }
    /// Row `j` (constant y), heights in um; missing points read 0.
    ///
    /// # Panics
    /// If `j >= ny`.
    pub fn row(&self, j: usize) -> &[f64] {
        &self.z[j * self.nx..(j + 1) * self.nx]
    }
    /// Height at `(i, j)`, `None` if missing.
    ///
    /// # Panics
    /// If `(i, j)` is outside the grid.
    pub fn at(&self, i: usize, j: usize) -> Option<f64> {
        assert!(i < self.nx && j < self.ny, "({i}, {j}) outside the map");
        (!self.is_missing(i, j)).then(|| self.z[j * self.nx + i])
    }
    /// Whether point `(i, j)` is missing.
    pub fn is_missing(&self, i: usize, j: usize) -> bool {
        self.missing_in(i, j, 1, 1) > 0
    }
    /// Number of missing points in total.
    pub fn missing_count(&self) -> usize {
        self.missing
    }
    /// Number of missing points in the `w × h` rectangle with corner `(i0, j0)`, O(1).
    ///
    /// # Panics
    /// If the rectangle leaves the grid.
    pub fn missing_in(&self, i0: usize, j0: usize, w: usize, h: usize) -> usize {
        assert!(
            i0 + w <= self.nx && j0 + h <= self.ny,
            "rectangle outside the map"
        );
        let Some(sat) = &self.missing_sat else {
            return 0;
        };
        let s = self.nx + 1;
        let (i1, j1) = (i0 + w, j0 + h);
        (sat[j1 * s + i1] + sat[j0 * s + i0] - sat[j0 * s + i1] - sat[j1 * s + i0]) as usize
    }
    /// Count and location of the missing points.
    pub fn missing_summary(&self) -> MissingSummary {
        if self.missing == 0 {
            return MissingSummary::default();
        }
        let (mut i0, mut j0, mut i1, mut j1) = (usize::MAX, usize::MAX, 0, 0);
        let mut first = Vec::new();
        for j in 0..self.ny {
            if self.missing_in(0, j, self.nx, 1) == 0 {
                continue;
            }
            for i in 0..self.nx {
                if self.is_missing(i, j) {
                    i0 = i0.min(i);
                    i1 = i1.max(i);
                    j0 = j0.min(j);
                    j1 = j1.max(j);
                    if first.len() < 5 {
                        first.push([i, j]);
                    }
                }
            }
        }
        MissingSummary {
            count: self.missing,
            fraction: self.missing as f64 / (self.nx * self.ny) as f64,
            bounding_box: Some([i0, j0, i1, j1]),
            first,
        }
    }

    /// Least-squares plane `z ≈ a + gx·x + gy·y` over the present points: `[a, gx, gy]`
    /// (um, um/um, um/um), x and y in um from the map origin.
    pub fn fit_plane(&self) -> [f64; 3] {
        // Centred sums, so the 3 × 3 normal equations decouple into a 2 × 2 system.
        let (mut n, mut sx, mut sy, mut sz) = (0.0, 0.0, 0.0, 0.0);
        self.for_present(|x, y, z| {
            n += 1.0;
            sx += x;
            sy += y;
            sz += z;
        });
        let (mx, my, mz) = (sx / n, sy / n, sz / n);
        let (mut xx, mut xy, mut yy, mut xz, mut yz) = (0.0, 0.0, 0.0, 0.0, 0.0);
        self.for_present(|x, y, z| {
            let (x, y, z) = (x - mx, y - my, z - mz);
            xx += x * x;
            xy += x * y;
            yy += y * y;
            xz += x * z;
            yz += y * z;
        });
        let det = xx * yy - xy * xy;
        let (gx, gy) = if det > 1e-12 * (xx * yy).max(f64::MIN_POSITIVE) {
            ((yy * xz - xy * yz) / det, (xx * yz - xy * xz) / det)
        } else {
            // Present points on a line: only the slope along it is defined.
            (if xx > 0.0 { xz / xx } else { 0.0 }, 0.0)
        };
        [mz - gx * mx - gy * my, gx, gy]
    }

    /// Subtracts the plane `a + gx·x + gy·y` from every present point.
    pub fn subtract_plane(&mut self, plane: [f64; 3]) {
        let [a, gx, gy] = plane;
        for j in 0..self.ny {
            let y = j as f64 * self.dy;
            for i in 0..self.nx {
                if !self.is_missing(i, j) {
                    self.z[j * self.nx + i] -= a + gx * i as f64 * self.dx + gy * y;
                }
            }
        }
    }

    /// The `w × h` sub-map with corner `(i0, j0)`, its missing points kept.
    ///
    /// # Panics
    /// If the rectangle leaves the grid or is smaller than 2 × 2.
    pub fn crop(&self, i0: usize, j0: usize, w: usize, h: usize) -> Heightfield {
        assert!(i0 + w <= self.nx && j0 + h <= self.ny && w >= 2 && h >= 2);
        let mut z = Vec::with_capacity(w * h);
        for j in j0..j0 + h {
            for i in i0..i0 + w {
                z.push(if self.is_missing(i, j) {
                    f64::NAN
                } else {
                    self.z[j * self.nx + i]
                });
            }
        }
        Heightfield::new(self.label.clone(), w, h, self.dx, self.dy, z)
            .expect("a crop of a valid map with a present point is valid")
    }

    fn for_present(&self, mut f: impl FnMut(f64, f64, f64)) {
        for j in 0..self.ny {
            let y = j as f64 * self.dy;
            let full = self.missing_in(0, j, self.nx, 1) == 0;
            for (i, &z) in self.row(j).iter().enumerate() {
                if full || !self.is_missing(i, j) {
                    f(i as f64 * self.dx, y, z);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_points_are_masked_counted_and_located() {
        let mut z = vec![1.0; 6 * 4];
        z[2 * 6 + 3] = f64::NAN;
        z[3 * 6 + 5] = f64::INFINITY;
        let h = Heightfield::new("m", 6, 4, 0.5, 0.25, z).unwrap();
        assert_eq!(h.missing_count(), 2);
        assert!(h.z().iter().all(|v| v.is_finite()));
        assert_eq!(h.at(3, 2), None);
        assert_eq!(h.at(0, 0), Some(1.0));
        assert_eq!(h.missing_in(0, 0, 6, 2), 0);
        assert_eq!(h.missing_in(3, 2, 3, 2), 2);
        assert_eq!(h.missing_in(4, 2, 2, 2), 1);
        let s = h.missing_summary();
        assert_eq!(s.bounding_box, Some([3, 2, 5, 3]));
        assert_eq!(s.first, vec![[3, 2], [5, 3]]);
        assert!(s.to_string().contains("2 missing point(s)"), "{s}");
        let all = Heightfield::new("n", 2, 2, 1.0, 1.0, vec![f64::NAN; 4]).unwrap_err();
        assert!(matches!(all, HeightfieldError::AllMissing { .. }));
    }

    #[test]
    fn plane_fit_recovers_a_plane_and_ignores_missing_points() {
        let (nx, ny) = (9, 7);
        let mut z: Vec<f64> = (0..nx * ny)
            .map(|k| {
                let (i, j) = ((k % nx) as f64, (k / nx) as f64);
                0.3 + 0.01 * i * 0.2 - 0.02 * j * 0.1
            })
            .collect();
        z[10] = f64::NAN;
        z[11] = f64::NAN;
        let mut h = Heightfield::new("p", nx, ny, 0.2, 0.1, z).unwrap();
        let [a, gx, gy] = h.fit_plane();
        assert!((a - 0.3).abs() < 1e-12 && (gx - 0.01).abs() < 1e-12 && (gy + 0.02).abs() < 1e-12);
        h.subtract_plane([a, gx, gy]);
        assert!(h.z().iter().all(|v| v.abs() < 1e-12));
    }

    #[test]
    fn bad_grids_are_refused() {
        assert!(matches!(
            Heightfield::new("a", 1, 5, 1.0, 1.0, vec![0.0; 5]),
            Err(HeightfieldError::TooSmall { .. })
        ));
        assert!(matches!(
            Heightfield::new("a", 2, 2, 1.0, 1.0, vec![0.0; 5]),
            Err(HeightfieldError::Shape { .. })
        ));
        assert!(matches!(
            Heightfield::new("a", 2, 2, 0.0, 1.0, vec![0.0; 4]),
            Err(HeightfieldError::BadSpacing { .. })
        ));
        let c = Heightfield::new("c", 3, 3, 1.0, 1.0, (0..9).map(f64::from).collect()).unwrap();
        let s = c.crop(1, 1, 2, 2);
        assert_eq!(s.z(), &[4.0, 5.0, 7.0, 8.0]);
    }
}
