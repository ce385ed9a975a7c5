//! Input of the forward model: a set of 1D height profiles (scan lines) measured along one
//! azimuth. Lengths in micrometres, angles in radians (PHYSICS.md §1).
//!
//! Lines are stored row-major in one buffer so that hot loops walk memory in order. Per-line
//! offsets (inter-scanline drift, thesis §5.3.2) are kept as measured: they cancel in |F{m}|².

use thiserror::Error;

/// Why a set of lines cannot be used as profiles.
#[derive(Debug, Error, PartialEq)]
pub enum ProfileError {
    #[error("{label}: no profiles")]
    Empty { label: String },
    #[error(
        "{label}: line {line} has {got} points, expected {expected} (lines must have equal length)"
    )]
    UnequalLength {
        label: String,
        line: usize,
        got: usize,
        expected: usize,
    },
    #[error("{label}: line {line} has only {got} points; at least 4 are needed")]
    TooShort {
        label: String,
        line: usize,
        got: usize,
    },
    #[error("{label}: line {line}, point {point} is {value} (NaN/Inf heights are not allowed)")]
    NonFinite {
        label: String,
        line: usize,
        point: usize,
        value: f64,
    },
    #[error("{label}: sample spacing {dx} um is not a positive finite number")]
    BadSpacing { label: String, dx: f64 },
}

/// Profiles measured along one azimuth, sharing sample spacing and line length.
#[derive(Clone, Debug, PartialEq)]
pub struct ProfileSet {
    /// For messages and reports: file name, batch name.
    pub label: String,
    /// Direction β of the scan lines on the sample, radians.
    pub azimuth: f64,
    /// Tilt batch name (scans taken without remounting the AFM head, thesis §5.3.3).
    pub batch: String,
    dx: f64,
    points: usize,
    heights: Vec<f64>,
}

impl ProfileSet {
    /// Builds a set from lines of heights in um with spacing `dx` um, checking that every line
    /// has the same length and only finite values.
    pub fn new(
        label: impl Into<String>,
        azimuth: f64,
        batch: impl Into<String>,
        dx: f64,
        lines: &[Vec<f64>],
    ) -> Result<Self, ProfileError> {
        let label = label.into();
        if !(dx.is_finite() && dx > 0.0) {
            return Err(ProfileError::BadSpacing { label, dx });
        }
        let Some(first) = lines.first() else {
            return Err(ProfileError::Empty { label });
        };
        let points = first.len();
        let mut heights = Vec::with_capacity(points * lines.len());
        for (line, l) in lines.iter().enumerate() {
            if l.len() != points {
                return Err(ProfileError::UnequalLength {
                    label,
                    line,
                    got: l.len(),
                    expected: points,
                });
            }
            if l.len() < 4 {
                return Err(ProfileError::TooShort {
                    label,
                    line,
                    got: l.len(),
                });
            }
            if let Some((point, &value)) = l.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(ProfileError::NonFinite {
                    label,
                    line,
                    point,
                    value,
                });
            }
            heights.extend_from_slice(l);
        }
        Ok(ProfileSet {
            label,
            azimuth,
            batch: batch.into(),
            dx,
            points,
            heights,
        })
    }

    /// Builds a set from a row-major buffer of `points` heights per line (um), taking the
    /// buffer without copying it; the same checks as [`ProfileSet::new`].
    pub fn from_rows(
        label: impl Into<String>,
        azimuth: f64,
        batch: impl Into<String>,
        dx: f64,
        points: usize,
        heights: Vec<f64>,
    ) -> Result<Self, ProfileError> {
        let label = label.into();
        if !(dx.is_finite() && dx > 0.0) {
            return Err(ProfileError::BadSpacing { label, dx });
        }
        if points == 0 || heights.is_empty() {
            return Err(ProfileError::Empty { label });
        }
        if points < 4 {
            return Err(ProfileError::TooShort {
                label,
                line: 0,
                got: points,
            });
        }
        if !heights.len().is_multiple_of(points) {
            return Err(ProfileError::UnequalLength {
                label,
                line: heights.len() / points,
                got: heights.len() % points,
                expected: points,
            });
        }
        if let Some((i, &value)) = heights.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ProfileError::NonFinite {
                label,
                line: i / points,
                point: i % points,
                value,
            });
        }
        Ok(ProfileSet {
            label,
            azimuth,
            batch: batch.into(),
            dx,
            points,
            heights,
        })
    }

    /// Sample spacing, um.
    pub fn dx(&self) -> f64 {
        self.dx
    }
    /// Points per line.
    pub fn points(&self) -> usize {
        self.points
    }
    /// Number of lines.
    pub fn len(&self) -> usize {
        self.heights.len() / self.points
    }
    /// Always false: a set holds at least one line.
    pub fn is_empty(&self) -> bool {
        self.heights.is_empty()
    }
    /// Scan length W = points · dx, um.
    pub fn scan_length(&self) -> f64 {
        self.points as f64 * self.dx
    }
    /// Line `j`, heights in um.
    ///
    /// # Panics
    /// If `j >= self.len()`.
    pub fn line(&self, j: usize) -> &[f64] {
        &self.heights[j * self.points..(j + 1) * self.points]
    }
    /// All lines in order.
    pub fn lines(&self) -> impl ExactSizeIterator<Item = &[f64]> {
        self.heights.chunks_exact(self.points)
    }
    /// Mutable access for preprocessing (tilt removal); the shape cannot change.
    pub fn lines_mut(&mut self) -> impl ExactSizeIterator<Item = &mut [f64]> {
        self.heights.chunks_exact_mut(self.points)
    }
    /// All lines in order, for per-line work on the current rayon pool (`collect` keeps the
    /// order, so sums over the collected per-line values can run in line order).
    pub fn par_lines(&self) -> rayon::slice::ChunksExact<'_, f64> {
        use rayon::slice::ParallelSlice;
        self.heights.par_chunks_exact(self.points)
    }
    /// Mutable [`ProfileSet::par_lines`] for preprocessing; the shape cannot change.
    pub fn par_lines_mut(&mut self) -> rayon::slice::ChunksExactMut<'_, f64> {
        use rayon::slice::ParallelSliceMut;
        self.heights.par_chunks_exact_mut(self.points)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_unequal_lines_naming_the_line() {
        let err =
            ProfileSet::new("a.gsf", 0.0, "b", 0.1, &[vec![0.0; 8], vec![0.0; 7]]).unwrap_err();
        assert_eq!(
            err,
            ProfileError::UnequalLength {
                label: "a.gsf".into(),
                line: 1,
                got: 7,
                expected: 8
            }
        );
        assert!(err.to_string().contains("line 1 has 7 points"));
    }

    #[test]
    fn rejects_nan_with_position() {
        let mut l = vec![0.0; 8];
        l[5] = f64::NAN;
        let err = ProfileSet::new("x", 0.0, "b", 0.1, &[vec![0.0; 8], l]).unwrap_err();
        assert!(matches!(
            err,
            ProfileError::NonFinite {
                line: 1,
                point: 5,
                ..
            }
        ));
    }

    #[test]
    fn rows_build_the_same_set_as_lines() {
        let lines = vec![vec![1.0, 2.0, 3.0, 4.0], vec![5.0, 6.0, 7.0, 8.0]];
        let a = ProfileSet::new("x", 0.5, "b", 0.25, &lines).unwrap();
        let b = ProfileSet::from_rows("x", 0.5, "b", 0.25, 4, lines.concat()).unwrap();
        assert_eq!(a, b);
        let mut bad = lines.concat();
        bad[6] = f64::INFINITY;
        assert!(matches!(
            ProfileSet::from_rows("x", 0.0, "b", 0.25, 4, bad),
            Err(ProfileError::NonFinite {
                line: 1,
                point: 2,
                ..
            })
        ));
        assert!(ProfileSet::from_rows("x", 0.0, "b", 0.25, 4, vec![0.0; 7]).is_err());
    }

    #[test]
    fn keeps_lines_in_order() {
        let p = ProfileSet::new("x", 0.5, "b", 0.25, &[vec![1.0; 4], vec![2.0; 4]]).unwrap();
        assert_eq!(p.len(), 2);
        assert_eq!(p.line(1), &[2.0; 4]);
        assert_eq!(p.scan_length(), 1.0);
    }
}
