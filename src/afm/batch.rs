//! Batch preprocessing (thesis §5.3): a *batch* is the set of scans taken without remounting the
//! AFM head, so they share one head tilt (§5.3.3, "no-remount multipoint measuring").
//!
//! [`remove_tilt`] estimates that tilt once for the whole batch and subtracts it from every
//! line. Per-line offsets (inter-scanline drift, §5.3.2) are free parameters of the fit and are
//! left in the data: they cancel in |F{m}|². Per-line flattening is deliberately absent: on
//! surfaces rougher than the scan window it removes real roughness (§5.3.3).

use crate::physics::ProfileSet;
use serde::Serialize;

/// How the batch tilt was estimated.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TiltMethod {
    /// All lines run along one direction (azimuth β or β + π): only the slope along the lines
    /// is observable, since across lines it is confounded with the per-line offsets.
    AlongScanLines { azimuth_rad: f64 },
    /// Lines along two or more directions: the full plane gradient is fitted.
    Plane,
    /// No lines: nothing was estimated or removed.
    Nothing,
}

/// The single tilt removed from a batch.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TiltEstimate {
    pub method: TiltMethod,
    /// Fitted plane gradient (dz/dx, dz/dy) in sample coordinates, dimensionless (um/um).
    /// For [`TiltMethod::AlongScanLines`] only the component along the lines is known; it is
    /// reported along that direction.
    pub gradient: [f64; 2],
    /// Slope removed along the scan lines of each set (um/um), in the order of the sets.
    pub slopes: Vec<f64>,
    /// Head tilt angle `atan |gradient|`, radians (a lower bound for `AlongScanLines`).
    pub tilt_rad: f64,
    /// Number of lines in the fit.
    pub lines: usize,
    /// RMS of the fit residual (heights minus line offset minus tilt), um.
    pub residual_rms_um: f64,
}

impl TiltEstimate {
    /// One sentence on how the tilt was estimated, for reports.
    pub fn describe(&self) -> String {
        match self.method {
            TiltMethod::AlongScanLines { azimuth_rad } => format!(
                "one least-squares slope {:.3e} along the scan lines (azimuth {:.1}°) for all {} lines of the batch, \
                 per-line offsets free; the tilt across lines is not observable and was left",
                self.slopes.first().copied().unwrap_or(0.0),
                azimuth_rad.to_degrees(),
                self.lines
            ),
            TiltMethod::Plane => format!(
                "one least-squares plane gradient ({:.3e}, {:.3e}) for all {} lines of the batch (several azimuths), \
                 per-line offsets free",
                self.gradient[0], self.gradient[1], self.lines
            ),
            TiltMethod::Nothing => "no lines: no tilt removed".to_string(),
        }
    }
}

/// Per-line sums of the least-squares fit with a free offset per line:
/// `S = Σ (x − x̄)²` (um²) and `C = Σ (x − x̄)(z − z̄)` (um²), x along the line.
fn line_moments(line: &[f64], dx: f64) -> (f64, f64) {
    let n = line.len() as f64;
    let xbar = (n - 1.0) / 2.0 * dx;
    let zbar = line.iter().sum::<f64>() / n;
    line.iter().enumerate().fold((0.0, 0.0), |(s, c), (k, z)| {
        let xc = k as f64 * dx - xbar;
        (s + xc * xc, c + xc * (z - zbar))
    })
}

/// Removes one best-fitting tilt from all lines of all `sets`, which must form one batch.
///
/// Least squares over every line of the batch, model `z_jn = d_j + g · a_j · x_n` with `d_j`
/// free per line, `a_j = (cos β, sin β)` the direction of the set's lines and `g` the plane
/// gradient. With a single direction only `g · a` is observable and is fitted as one slope.
/// The removed ramp is centred on each line so every line's mean (its offset) is unchanged.
pub fn remove_tilt(sets: &mut [ProfileSet]) -> TiltEstimate {
    // Normal equations M g = b, M = Σ_j S_j a_j a_jᵀ, b = Σ_j C_j a_j.
    let mut m = [[0.0f64; 2]; 2];
    let mut b = [0.0f64; 2];
    let mut lines = 0;
    let mut heaviest = (0.0f64, 0.0f64);
    for set in sets.iter() {
        let a = [set.azimuth.cos(), set.azimuth.sin()];
        let (mut s_set, mut c_set) = (0.0, 0.0);
        for line in set.lines() {
            let (s, c) = line_moments(line, set.dx());
            s_set += s;
            c_set += c;
            lines += 1;
        }
        for r in 0..2 {
            b[r] += c_set * a[r];
            for k in 0..2 {
                m[r][k] += s_set * a[r] * a[k];
            }
        }
        if s_set > heaviest.0 {
            heaviest = (s_set, set.azimuth);
        }
    }
    if lines == 0 {
        return TiltEstimate {
            method: TiltMethod::Nothing,
            gradient: [0.0; 2],
            slopes: vec![0.0; sets.len()],
            tilt_rad: 0.0,
            lines: 0,
            residual_rms_um: 0.0,
        };
    }
    let trace = m[0][0] + m[1][1];
    let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    let (method, gradient) = if det > 1e-9 * trace * trace {
        let g = [
            (b[0] * m[1][1] - b[1] * m[0][1]) / det,
            (m[0][0] * b[1] - m[1][0] * b[0]) / det,
        ];
        (TiltMethod::Plane, g)
    } else {
        // One direction u (sets at β + π enter with a sign flip, which a·g already carries).
        let beta = heaviest.1;
        let u = [beta.cos(), beta.sin()];
        let s = (b[0] * u[0] + b[1] * u[1]) / trace;
        (
            TiltMethod::AlongScanLines { azimuth_rad: beta },
            [s * u[0], s * u[1]],
        )
    };
    let mut slopes = Vec::with_capacity(sets.len());
    let (mut sq, mut count) = (0.0, 0usize);
    for set in sets.iter_mut() {
        let slope = gradient[0] * set.azimuth.cos() + gradient[1] * set.azimuth.sin();
        let dx = set.dx();
        let xbar = (set.points() as f64 - 1.0) / 2.0 * dx;
        for line in set.lines_mut() {
            for (k, z) in line.iter_mut().enumerate() {
                *z -= slope * (k as f64 * dx - xbar);
            }
            let zbar = line.iter().sum::<f64>() / line.len() as f64;
            sq += line.iter().map(|z| (z - zbar) * (z - zbar)).sum::<f64>();
            count += line.len();
        }
        slopes.push(slope);
    }
    TiltEstimate {
        method,
        gradient,
        slopes,
        tilt_rad: (gradient[0].hypot(gradient[1])).atan(),
        lines,
        residual_rms_um: (sq / count as f64).sqrt(),
    }
}

/// Why a scan line was left out of a batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// A NaN or infinite height (masked or failed points).
    NonFinite,
    /// Every point has the same height: the tip was not tracking.
    Constant,
    /// Several points sit exactly at the scan's extreme value: the scanner hit its Z range
    /// and the heights there are not the surface.
    Clipped,
}

/// Lines rejected for one reason.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Rejected {
    pub reason: RejectReason,
    pub lines: usize,
    /// The first few rejected line indices (0-based rows of their scan), for messages.
    pub examples: Vec<(String, usize)>,
}

/// Points at the extreme needed to call a line clipped: `max(3, 1 %)` of the line.
fn clip_threshold(points: usize) -> usize {
    (points / 100).max(3)
}

/// The outcome of screening the lines of one scan.
#[derive(Clone, Debug)]
pub struct Screened {
    /// Kept lines, heights in um.
    pub lines: Vec<Vec<f64>>,
    /// `(row, reason)` of each rejected line.
    pub rejected: Vec<(usize, RejectReason)>,
}

/// Splits the rows of a height map (um, `nx` per row) into usable lines and rejected ones.
pub fn screen(heights_um: &[f64], nx: usize) -> Screened {
    let rejected = screen_rows(heights_um, nx);
    let mut bad = rejected.iter().map(|r| r.0).peekable();
    let mut lines = Vec::new();
    for (j, row) in heights_um.chunks_exact(nx.max(1)).enumerate() {
        if bad.peek() == Some(&j) {
            bad.next();
        } else {
            lines.push(row.to_vec());
        }
    }
    Screened { lines, rejected }
}

/// The rejected rows of a height map (um, `nx` per row), in row order, with the reason: NaN or
/// infinite heights, a constant row (the tip was not tracking), or clipping at the scan's
/// extreme value.
fn screen_rows(heights_um: &[f64], nx: usize) -> Vec<(usize, RejectReason)> {
    let rows = heights_um.chunks_exact(nx.max(1));
    let finite = heights_um.iter().copied().filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let mut rejected = Vec::new();
    for (j, row) in rows.enumerate() {
        let reason = if row.iter().any(|v| !v.is_finite()) {
            Some(RejectReason::NonFinite)
        } else if row.iter().all(|&v| v == row[0]) {
            Some(RejectReason::Constant)
        } else if row.iter().filter(|&&v| v == hi).count() >= clip_threshold(nx)
            || row.iter().filter(|&&v| v == lo).count() >= clip_threshold(nx)
        {
            Some(RejectReason::Clipped)
        } else {
            None
        };
        if let Some(r) = reason {
            rejected.push((j, r));
        }
    }
    rejected
}

/// Statistics of one batch after tilt removal (thesis §5.3), for reports and the API.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BatchStats {
    pub batch: String,
    /// Lines used.
    pub lines: usize,
    /// Lines offered, used or not.
    pub lines_total: usize,
    /// RMS height about each line's own mean (offsets removed for this figure only), um.
    pub rms_height_um: f64,
    /// The head tilt removed.
    pub tilt: TiltEstimate,
    /// Lag at which the mean per-line autocorrelation first falls to 1/e of its zero-lag
    /// value, um (linear interpolation between lags); `None` if it stays above within the
    /// window, i.e. the roughness scale exceeds the scan.
    pub autocorrelation_length_um: Option<f64>,
    /// How the autocorrelation length is defined, for readers of the report.
    pub autocorrelation_definition: &'static str,
    /// Fraction of offered lines that were rejected.
    pub rejected_fraction: f64,
    pub rejected: Vec<Rejected>,
}

/// Mean over lines of the biased autocovariance `C(d) = (1/N) Σ_n z_n z_{n+d}` of each
/// mean-removed line, from a zero-padded FFT (padding to ≥ 2N gives the linear, not the
/// circular, correlation). Lags are only comparable at one spacing, so only the sets sampled
/// like the first one enter; lines of different length are truncated to the shortest.
///
/// The inverse transform is linear, so the power spectra of all lines are summed first and
/// transformed back once; and two real lines share one complex transform (a in the real part,
/// b in the imaginary part: `|Z_k|² + |Z_{m−k}|² = 2(|A_k|² + |B_k|²)`), so a batch of L lines
/// costs L/2 + 1 transforms instead of 2L.
fn mean_autocovariance(sets: &[ProfileSet]) -> (Vec<f64>, f64) {
    use rustfft::{FftPlanner, num_complex::Complex64};
    let Some(dx) = sets.first().map(ProfileSet::dx) else {
        return (Vec::new(), 1.0);
    };
    let sets: Vec<&ProfileSet> = sets
        .iter()
        .filter(|s| (s.dx() - dx).abs() <= 1e-9 * dx)
        .collect();
    let Some(n) = sets.iter().map(|s| s.points()).min() else {
        return (Vec::new(), 1.0);
    };
    let m = (2 * n).next_power_of_two();
    let mut planner = FftPlanner::<f64>::new();
    let fwd = planner.plan_fft_forward(m);
    let inv = planner.plan_fft_inverse(m);
    let lines: Vec<&[f64]> = sets
        .iter()
        .flat_map(|s| s.lines())
        .map(|l| &l[..n])
        .collect();
    let mut power = vec![0.0; m];
    let mut buf = vec![Complex64::new(0.0, 0.0); m];
    for pair in lines.chunks(2) {
        buf.iter_mut().for_each(|c| *c = Complex64::new(0.0, 0.0));
        for (j, line) in pair.iter().enumerate() {
            let mean = line.iter().sum::<f64>() / n as f64;
            for (b, z) in buf.iter_mut().zip(line.iter()) {
                if j == 0 {
                    b.re = z - mean;
                } else {
                    b.im = z - mean;
                }
            }
        }
        fwd.process(&mut buf);
        if pair.len() == 2 {
            for (k, p) in power.iter_mut().enumerate() {
                *p += 0.5 * (buf[k].norm_sqr() + buf[(m - k) % m].norm_sqr());
            }
        } else {
            for (p, c) in power.iter_mut().zip(&buf) {
                *p += c.norm_sqr();
            }
        }
    }
    for (b, p) in buf.iter_mut().zip(&power) {
        *b = Complex64::new(*p, 0.0);
    }
    inv.process(&mut buf);
    let scale = m as f64 * n as f64 * lines.len().max(1) as f64;
    let acc = buf[..n].iter().map(|c| c.re / scale).collect();
    (acc, dx)
}

/// First lag (um) where `c[d] / c[0]` drops to 1/e, linearly interpolated.
fn one_over_e_length(c: &[f64], dx: f64) -> Option<f64> {
    let c0 = *c.first()?;
    if c0 <= 0.0 {
        return None;
    }
    let target = (-1.0f64).exp();
    c.windows(2).enumerate().find_map(|(d, w)| {
        let (a, b) = (w[0] / c0, w[1] / c0);
        (b <= target).then(|| (d as f64 + (a - target) / (a - b)) * dx)
    })
}

impl BatchStats {
    /// Statistics of `sets` (already tilt-corrected by `tilt`) with the rejections of their
    /// screening, `labels[k]` naming the scan of `screenings[k]`.
    pub fn new(
        batch: &str,
        sets: &[ProfileSet],
        tilt: TiltEstimate,
        screenings: &[(String, &Screened)],
    ) -> Self {
        let lines: usize = sets.iter().map(ProfileSet::len).sum();
        let (mut sq, mut pts) = (0.0, 0usize);
        for line in sets.iter().flat_map(ProfileSet::lines) {
            let mean = line.iter().sum::<f64>() / line.len() as f64;
            sq += line.iter().map(|z| (z - mean) * (z - mean)).sum::<f64>();
            pts += line.len();
        }
        let mut rejected: Vec<Rejected> = Vec::new();
        let mut n_rejected = 0;
        for (label, s) in screenings {
            for &(row, reason) in &s.rejected {
                n_rejected += 1;
                let r = match rejected.iter_mut().find(|r| r.reason == reason) {
                    Some(r) => r,
                    None => {
                        rejected.push(Rejected {
                            reason,
                            lines: 0,
                            examples: Vec::new(),
                        });
                        rejected.last_mut().expect("just pushed")
                    }
                };
                r.lines += 1;
                if r.examples.len() < 5 {
                    r.examples.push((label.clone(), row));
                }
            }
        }
        rejected.sort_by_key(|r| r.reason);
        let total = lines + n_rejected;
        let (acf, dx) = mean_autocovariance(sets);
        BatchStats {
            batch: batch.to_string(),
            lines,
            lines_total: total,
            rms_height_um: if pts > 0 {
                (sq / pts as f64).sqrt()
            } else {
                0.0
            },
            tilt,
            autocorrelation_length_um: one_over_e_length(&acf, dx),
            autocorrelation_definition: "1/e lag of the mean over lines of the biased autocovariance (1/N) sum z_n z_(n+d) of each mean-removed, tilt-corrected line",
            rejected_fraction: if total > 0 {
                n_rejected as f64 / total as f64
            } else {
                0.0
            },
            rejected,
        }
    }
}

/// One scan offered to a batch: a label (file name), the azimuth of its lines, its height channel.
pub struct BatchInput<'a> {
    pub label: String,
    pub azimuth_rad: f64,
    pub channel: &'a super::Channel,
}

/// A batch ready for `physics`: tilt-corrected profile sets and their statistics.
#[derive(Clone, Debug)]
pub struct Batch {
    pub sets: Vec<ProfileSet>,
    pub stats: BatchStats,
}

/// One scan screened and turned into a profile set (tilt not yet removed): the first half of
/// [`prepare`], so a caller reading many files can drop each scan before opening the next.
#[derive(Clone, Debug)]
pub struct ScreenedScan {
    pub set: ProfileSet,
    /// `(row, reason)` of each rejected line.
    pub rejected: Vec<(usize, RejectReason)>,
}

/// Screens the lines of `input` ([`screen`]'s rules) and builds its profile set, moving the
/// converted heights rather than copying them line by line. Fails if the units are not
/// lengths or no line survives.
pub fn screen_scan(batch: &str, input: &BatchInput<'_>) -> Result<ScreenedScan, super::AfmError> {
    let mut heights = input.channel.heights_um()?;
    let dx = input.channel.dx_um()?;
    let nx = input.channel.nx.max(1);
    let rejected = screen_rows(&heights, nx);
    if !rejected.is_empty() {
        // Keep the surviving rows in place, in order.
        let mut keep = 0;
        let mut next_bad = rejected.iter().map(|r| r.0).peekable();
        for row in 0..heights.len() / nx {
            if next_bad.peek() == Some(&row) {
                next_bad.next();
                continue;
            }
            if keep != row {
                heights.copy_within(row * nx..(row + 1) * nx, keep * nx);
            }
            keep += 1;
        }
        heights.truncate(keep * nx);
    }
    heights.truncate(heights.len() / nx * nx);
    let set = ProfileSet::from_rows(
        input.label.clone(),
        input.azimuth_rad,
        batch,
        dx,
        nx,
        heights,
    )?;
    Ok(ScreenedScan { set, rejected })
}

/// The second half of [`prepare`]: removes the batch's one tilt from the screened scans and
/// computes the statistics, `labels` naming each scan for the rejection examples.
pub fn finish_batch(batch: &str, scans: Vec<ScreenedScan>) -> Batch {
    let mut sets = Vec::with_capacity(scans.len());
    let mut screenings = Vec::with_capacity(scans.len());
    for s in scans {
        screenings.push((
            s.set.label.clone(),
            Screened {
                lines: Vec::new(),
                rejected: s.rejected,
            },
        ));
        sets.push(s.set);
    }
    let tilt = remove_tilt(&mut sets);
    let refs: Vec<(String, &Screened)> = screenings.iter().map(|(l, s)| (l.clone(), s)).collect();
    let stats = BatchStats::new(batch, &sets, tilt, &refs);
    Batch { sets, stats }
}

/// Screens every scan's lines, builds the profile sets, removes the batch's one tilt and
/// computes its statistics: the one preparation of AFM files, for uploads and `gonio predict`
/// alike. Fails if a scan's units are not lengths or no line survives.
pub fn prepare(batch: &str, inputs: &[BatchInput<'_>]) -> Result<Batch, super::AfmError> {
    let scans = inputs
        .iter()
        .map(|input| screen_scan(batch, input))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(finish_batch(batch, scans))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Lines `z = offset_j + slope·x + noise`, x = n·dx.
    fn tilted(slope: f64, lines: usize, points: usize, dx: f64, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..lines)
            .map(|_| {
                let d: f64 = rng.random_range(-5.0..5.0);
                (0..points)
                    .map(|n| d + slope * n as f64 * dx + rng.random_range(-0.01..0.01))
                    .collect()
            })
            .collect()
    }

    /// Slow reference: the full least-squares system in unknowns (slope, d_1..d_L), solved by
    /// Gaussian elimination on its normal equations.
    fn reference_slope(lines: &[Vec<f64>], dx: f64) -> f64 {
        let l = lines.len();
        let n = l + 1;
        let mut a = vec![vec![0.0; n + 1]; n];
        for (j, line) in lines.iter().enumerate() {
            for (k, z) in line.iter().enumerate() {
                let mut row = vec![0.0; n];
                row[0] = k as f64 * dx;
                row[j + 1] = 1.0;
                for r in 0..n {
                    for c in 0..n {
                        a[r][c] += row[r] * row[c];
                    }
                    a[r][n] += row[r] * z;
                }
            }
        }
        for p in 0..n {
            let piv = (p..n)
                .max_by(|&x, &y| a[x][p].abs().total_cmp(&a[y][p].abs()))
                .unwrap();
            a.swap(p, piv);
            let pivot_row = a[p].clone();
            for (r, row) in a.iter_mut().enumerate() {
                if r != p {
                    let f = row[p] / pivot_row[p];
                    row.iter_mut()
                        .zip(&pivot_row)
                        .skip(p)
                        .for_each(|(x, y)| *x -= f * y);
                }
            }
        }
        a[0][n] / a[0][0]
    }

    #[test]
    fn one_slope_matches_the_full_least_squares_with_free_offsets() {
        let lines = tilted(0.02, 12, 64, 0.25, 7);
        let mut sets = [ProfileSet::new("a", 0.0, "b", 0.25, &lines).unwrap()];
        let est = remove_tilt(&mut sets);
        let r = reference_slope(&lines, 0.25);
        assert!(
            (est.slopes[0] - r).abs() < 1e-12,
            "{} vs {r}",
            est.slopes[0]
        );
        assert!((est.slopes[0] - 0.02).abs() < 1e-4);
        assert!(matches!(est.method, TiltMethod::AlongScanLines { .. }));
        assert_eq!(est.lines, 12);
        // Offsets are left alone: each line keeps its mean.
        for (orig, now) in lines.iter().zip(sets[0].lines()) {
            let m0 = orig.iter().sum::<f64>() / 64.0;
            let m1 = now.iter().sum::<f64>() / 64.0;
            assert!((m0 - m1).abs() < 1e-12);
        }
        assert!(est.residual_rms_um < 0.01);
    }

    #[test]
    fn several_sets_of_one_batch_share_the_slope() {
        let a = tilted(-0.01, 5, 32, 0.5, 1);
        let b = tilted(-0.01, 7, 48, 0.25, 2);
        let mut sets = [
            ProfileSet::new("a", 0.3, "b", 0.5, &a).unwrap(),
            ProfileSet::new("b", 0.3, "b", 0.25, &b).unwrap(),
        ];
        let est = remove_tilt(&mut sets);
        assert_eq!(est.slopes[0], est.slopes[1]);
        assert!((est.slopes[0] + 0.01).abs() < 1e-4);
        // Antiparallel lines see the opposite slope and are fitted as one direction.
        let c = tilted(0.01, 5, 32, 0.5, 3);
        let mut sets = [
            ProfileSet::new("a", 0.3, "b", 0.5, &a).unwrap(),
            ProfileSet::new("c", 0.3 + std::f64::consts::PI, "b", 0.5, &c).unwrap(),
        ];
        let est = remove_tilt(&mut sets);
        assert!(matches!(est.method, TiltMethod::AlongScanLines { .. }));
        assert!((est.slopes[0] + 0.01).abs() < 1e-4 && (est.slopes[1] - 0.01).abs() < 1e-4);
    }

    #[test]
    fn two_azimuths_recover_the_plane() {
        let (gx, gy) = (0.003, -0.007);
        let x = tilted(gx, 6, 40, 0.5, 4);
        let y = tilted(gy, 6, 40, 0.5, 5);
        let mut sets = [
            ProfileSet::new("x", 0.0, "b", 0.5, &x).unwrap(),
            ProfileSet::new("y", std::f64::consts::FRAC_PI_2, "b", 0.5, &y).unwrap(),
        ];
        let est = remove_tilt(&mut sets);
        assert_eq!(est.method, TiltMethod::Plane);
        assert!(
            (est.gradient[0] - gx).abs() < 1e-4 && (est.gradient[1] - gy).abs() < 1e-4,
            "{:?}",
            est.gradient
        );
        assert!((est.tilt_rad - gx.hypot(gy).atan()).abs() < 1e-4);
    }

    #[test]
    fn real_per_line_slopes_are_not_flattened() {
        // Lines with different slopes (a roughness scale beyond the window) and no tilt: the
        // batch slope is their mean (zero), so each line keeps its own slope.
        let lines: Vec<Vec<f64>> = [0.05, -0.05, 0.02, -0.02]
            .iter()
            .map(|s| (0..16).map(|n| s * n as f64).collect())
            .collect();
        let mut sets = [ProfileSet::new("a", 0.0, "b", 1.0, &lines).unwrap()];
        let est = remove_tilt(&mut sets);
        assert!(est.slopes[0].abs() < 1e-15);
        for (orig, now) in lines.iter().zip(sets[0].lines()) {
            assert!(orig.iter().zip(now).all(|(a, b)| (a - b).abs() < 1e-12));
        }
    }

    #[test]
    fn screening_names_each_reason() {
        let nx = 200;
        let mut h: Vec<f64> = (0..nx * 4)
            .map(|k| ((k * 7919) % 113) as f64 * 0.01)
            .collect();
        h[5] = f64::NAN; // row 0
        h[nx..2 * nx].iter_mut().for_each(|v| *v = 0.3); // row 1 constant
        h[2 * nx..2 * nx + 4].iter_mut().for_each(|v| *v = 10.0); // row 2 clipped at the max
        let s = screen(&h, nx);
        assert_eq!(
            s.rejected,
            vec![
                (0, RejectReason::NonFinite),
                (1, RejectReason::Constant),
                (2, RejectReason::Clipped)
            ]
        );
        assert_eq!(s.lines.len(), 1);
    }

    #[test]
    fn autocorrelation_length_of_an_exponential_process() {
        // AR(1) lines z_n = a z_(n-1) + e: ACF a^d, so the 1/e length is -dx / ln a.
        let (a, dx, n) = (0.9f64, 0.05, 4096);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let lines: Vec<Vec<f64>> = (0..64)
            .map(|_| {
                let mut z = 0.0;
                (0..n)
                    .map(|_| {
                        z = a * z + rng.random_range(-1.0..1.0);
                        z
                    })
                    .collect()
            })
            .collect();
        let sets = [ProfileSet::new("ar", 0.0, "b", dx, &lines).unwrap()];
        let tilt = TiltEstimate {
            method: TiltMethod::Nothing,
            gradient: [0.0; 2],
            slopes: vec![0.0],
            tilt_rad: 0.0,
            lines: 64,
            residual_rms_um: 0.0,
        };
        let st = BatchStats::new("b", &sets, tilt, &[]);
        let want = -dx / a.ln();
        let got = st.autocorrelation_length_um.unwrap();
        assert!((got - want).abs() < 0.05 * want, "{got} vs {want}");
        // A set at another spacing cannot be averaged lag by lag: it is left out.
        let coarse: Vec<Vec<f64>> = (0..8)
            .map(|_| (0..64).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let mixed = [
            sets[0].clone(),
            ProfileSet::new("coarse", 0.0, "b", 0.5, &coarse).unwrap(),
        ];
        let st2 = BatchStats::new("b", &mixed, st.tilt.clone(), &[]);
        assert_eq!(st2.autocorrelation_length_um, Some(got));
        // Reference: the mean of direct sums over all lines against the FFT route, for an
        // even and an odd number of lines (two lines share a transform; the last one of an
        // odd count has its own).
        for used in [64, 63, 1] {
            let some = [ProfileSet::new("ar", 0.0, "b", dx, &lines[..used]).unwrap()];
            let (c, _) = mean_autocovariance(&some);
            for d in [0, 1, 7, 30, n - 1] {
                let all = lines[..used]
                    .iter()
                    .map(|l| {
                        let m = l.iter().sum::<f64>() / n as f64;
                        (0..n - d).map(|k| (l[k] - m) * (l[k + d] - m)).sum::<f64>() / n as f64
                    })
                    .sum::<f64>()
                    / used as f64;
                assert!(
                    (c[d] - all).abs() < 1e-9 * c[0],
                    "{used} lines, lag {d}: {} vs {all}",
                    c[d]
                );
            }
        }
    }

    #[test]
    fn prepare_reports_rejections_and_removes_one_tilt() {
        let nx = 64;
        let lines = tilted(0.01, 10, nx, 0.1, 9);
        let mut data: Vec<f64> = lines.concat();
        data[3 * nx + 2] = f64::INFINITY;
        let ch = crate::afm::Channel {
            name: "Height".into(),
            unit: "um".into(),
            nx,
            ny: 10,
            size_x: 6.4,
            size_y: 1.0,
            xy_unit: "um".into(),
            data,
        };
        let b = prepare(
            "b1",
            &[BatchInput {
                label: "s.gsf".into(),
                azimuth_rad: 0.0,
                channel: &ch,
            }],
        )
        .unwrap();
        assert_eq!((b.stats.lines, b.stats.lines_total), (9, 10));
        assert!((b.stats.rejected_fraction - 0.1).abs() < 1e-15);
        assert_eq!(b.stats.rejected[0].reason, RejectReason::NonFinite);
        assert_eq!(b.stats.rejected[0].examples, vec![("s.gsf".to_string(), 3)]);
        assert!((b.stats.tilt.slopes[0] - 0.01).abs() < 1e-3);
        // Noise is uniform in ±0.01 um: rms 0.01/√3 once offsets and tilt are gone.
        assert!((b.stats.rms_height_um - 0.01 / 3f64.sqrt()).abs() < 1e-3);
    }
}
