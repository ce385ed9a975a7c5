//! Batch preprocessing (thesis §5.3): a *batch* is the set of scans taken without remounting the
//! AFM head, so they share one head tilt (§5.3.3, "no-remount multipoint measuring").
//!
//! [`remove_tilt`] estimates that tilt once for the whole batch and subtracts it from every
//! line. Per-line offsets (inter-scanline drift, §5.3.2) are free parameters of the fit and are
//! left in the data: they cancel in |F{m}|². Per-line flattening is deliberately absent: on
//! surfaces rougher than the scan window it removes real roughness (§5.3.3).

use crate::physics::ProfileSet;
use rayon::prelude::*;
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

/// Whether to spread per-line work over threads: only when already running on a rayon pool
/// (the service's `ComputePool`, or rayon's pool that the CLI's prediction runs on, which
/// `gonio predict` enters to read its files). Elsewhere, e.g. an upload prepared on a blocking
/// thread, the work stays on the calling thread, so nothing here starts a pool of its own.
fn on_a_pool() -> bool {
    rayon::current_thread_index().is_some()
}

/// `f` of each line of `set`, in line order, in parallel when [`on_a_pool`].
fn per_line<T: Send>(set: &ProfileSet, f: impl Fn(&[f64]) -> T + Sync + Send) -> Vec<T> {
    if on_a_pool() {
        set.par_lines().map(f).collect()
    } else {
        set.lines().map(f).collect()
    }
}

/// [`per_line`] with the lines mutable.
fn per_line_mut<T: Send>(
    set: &mut ProfileSet,
    f: impl Fn(&mut [f64]) -> T + Sync + Send,
) -> Vec<T> {
    if on_a_pool() {
        set.par_lines_mut().map(f).collect()
    } else {
        set.lines_mut().map(f).collect()
    }
}

/// `f` of each `size`-long chunk of `items` (the last may be shorter), in order, in parallel
/// when [`on_a_pool`].
fn per_chunk<I: Sync, T: Send>(
    items: &[I],
    size: usize,
    f: impl Fn(&[I]) -> T + Sync + Send,
) -> Vec<T> {
    if on_a_pool() {
        items.par_chunks(size).map(f).collect()
    } else {
        items.chunks(size).map(f).collect()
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
        // Per line on the pool, summed in line order: the same sums as one sequential loop.
        let dx = set.dx();
        let moments = per_line(set, |l| line_moments(l, dx));
        for (s, c) in moments {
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
        let points = set.points();
        let line_sq = per_line_mut(set, |line| {
            for (k, z) in line.iter_mut().enumerate() {
                *z -= slope * (k as f64 * dx - xbar);
            }
            let zbar = line.iter().sum::<f64>() / line.len() as f64;
            line.iter().map(|z| (z - zbar) * (z - zbar)).sum::<f64>()
        });
        for q in line_sq {
            sq += q;
            count += points;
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

/// What one pass over a row finds: whether it holds a NaN or infinite height, and the least
/// and greatest of its finite heights (±∞ if it has none).
#[derive(Clone, Copy, Debug)]
struct RowSummary {
    non_finite: bool,
    lo: f64,
    hi: f64,
}

fn row_summary(row: &[f64]) -> RowSummary {
    let mut s = RowSummary {
        non_finite: false,
        lo: f64::INFINITY,
        hi: f64::NEG_INFINITY,
    };
    for &v in row {
        if v.is_finite() {
            s.lo = s.lo.min(v);
            s.hi = s.hi.max(v);
        } else {
            s.non_finite = true;
        }
    }
    s
}

/// The rejected rows of a height map (um, `nx` per row), in row order, with the reason: NaN or
/// infinite heights, a constant row (the tip was not tracking), or clipping at the scan's
/// extreme value.
///
/// One pass per row (on the current rayon pool) finds its finite extremes; the scan's extremes
/// are theirs, a finite row is constant when its extremes are equal, and only a row reaching
/// the scan's extreme is read again to count the points sitting there.
fn screen_rows(heights_um: &[f64], nx: usize) -> Vec<(usize, RejectReason)> {
    // Whole rows only, as `chunks_exact` would give them.
    let whole = heights_um.len() / nx.max(1) * nx.max(1);
    let summaries = per_chunk(&heights_um[..whole], nx.max(1), row_summary);
    let lo = summaries.iter().fold(f64::INFINITY, |a, s| a.min(s.lo));
    let hi = summaries.iter().fold(f64::NEG_INFINITY, |a, s| a.max(s.hi));
    let clipped_at = |row: &[f64], extreme: f64| {
        row.iter().filter(|&&v| v == extreme).count() >= clip_threshold(nx)
    };
    let mut rejected = Vec::new();
    for (j, (s, row)) in summaries
        .iter()
        .zip(heights_um.chunks_exact(nx.max(1)))
        .enumerate()
    {
        let reason = if s.non_finite {
            Some(RejectReason::NonFinite)
        } else if s.lo == s.hi {
            Some(RejectReason::Constant)
        } else if (s.hi == hi && clipped_at(row, hi)) || (s.lo == lo && clipped_at(row, lo)) {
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
    /// Lines per block of the parallel sum (even, so pairs never straddle two blocks).
    const ACF_BLOCK_LINES: usize = 32;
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
    // Blocks of lines on the current rayon pool, each summing its own power spectrum; the
    // blocks' sums are added in block order, so the result does not depend on the threads.
    let block_power = |block: &[&[f64]]| {
        let mut power = vec![0.0; m];
        let mut buf = vec![Complex64::new(0.0, 0.0); m];
        let mut scratch = vec![Complex64::new(0.0, 0.0); fwd.get_inplace_scratch_len()];
        for pair in block.chunks(2) {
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
            fwd.process_with_scratch(&mut buf, &mut scratch);
            if pair.len() == 2 {
                // Z_0 pairs with itself, Z_k with Z_(m−k).
                power[0] += buf[0].norm_sqr();
                for (k, p) in power.iter_mut().enumerate().skip(1) {
                    *p += 0.5 * (buf[k].norm_sqr() + buf[m - k].norm_sqr());
                }
            } else {
                for (p, c) in power.iter_mut().zip(&buf) {
                    *p += c.norm_sqr();
                }
            }
        }
        power
    };
    let blocks = per_chunk(&lines, ACF_BLOCK_LINES, block_power);
    let mut power = vec![0.0; m];
    for block in &blocks {
        for (p, q) in power.iter_mut().zip(block) {
            *p += q;
        }
    }
    drop(blocks);
    let mut buf: Vec<Complex64> = power.iter().map(|&p| Complex64::new(p, 0.0)).collect();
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

/// What [`finish_batch_with`] computes of a batch's [`BatchStats`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Detail {
    /// Every figure, as uploads record them.
    Full,
    /// Every figure but the autocorrelation length: it costs an FFT pass over every line and
    /// only a report shows it, so a run that writes no report skips it.
    /// `autocorrelation_length_um` is then `None` and `autocorrelation_definition` says why.
    WithoutAutocorrelation,
}

/// [`BatchStats::autocorrelation_definition`] when [`Detail::WithoutAutocorrelation`] left it out.
pub const AUTOCORRELATION_NOT_COMPUTED: &str =
    "not computed: the run asked for no report (left out to save an FFT pass over every line)";

impl BatchStats {
    /// Statistics of `sets` (already tilt-corrected by `tilt`) with the rejections of their
    /// screening, `labels[k]` naming the scan of `screenings[k]`.
    pub fn new(
        batch: &str,
        sets: &[ProfileSet],
        tilt: TiltEstimate,
        screenings: &[(String, &Screened)],
    ) -> Self {
        Self::with_detail(batch, sets, tilt, screenings, Detail::Full)
    }

    /// [`BatchStats::new`] computing only what `detail` asks for.
    pub fn with_detail(
        batch: &str,
        sets: &[ProfileSet],
        tilt: TiltEstimate,
        screenings: &[(String, &Screened)],
        detail: Detail,
    ) -> Self {
        let lines: usize = sets.iter().map(ProfileSet::len).sum();
        let (mut sq, mut pts) = (0.0, 0usize);
        for set in sets {
            // Per line on the pool, summed in line order as one sequential loop would.
            let line_sq = per_line(set, |line| {
                let mean = line.iter().sum::<f64>() / line.len() as f64;
                line.iter().map(|z| (z - mean) * (z - mean)).sum::<f64>()
            });
            for q in line_sq {
                sq += q;
                pts += set.points();
            }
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
        let (autocorrelation_length_um, autocorrelation_definition) = match detail {
            Detail::Full => {
                let (acf, dx) = mean_autocovariance(sets);
                (
                    one_over_e_length(&acf, dx),
                    "1/e lag of the mean over lines of the biased autocovariance (1/N) sum z_n z_(n+d) of each mean-removed, tilt-corrected line",
                )
            }
            Detail::WithoutAutocorrelation => (None, AUTOCORRELATION_NOT_COMPUTED),
        };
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
            autocorrelation_length_um,
            autocorrelation_definition,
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
    let heights = input.channel.heights_um()?;
    let dx = input.channel.dx_um()?;
    screen_heights(
        batch,
        input.label.clone(),
        input.azimuth_rad,
        dx,
        input.channel.nx,
        heights,
    )
}

/// [`screen_scan`] of a channel the caller gives up: its values are converted to um and
/// screened in their own buffer, which becomes the profile set's, so a file's heights are
/// held once ([`super::Channel::into_heights_um`]).
pub fn screen_channel(
    batch: &str,
    label: String,
    azimuth_rad: f64,
    channel: super::Channel,
) -> Result<ScreenedScan, super::AfmError> {
    let dx = channel.dx_um()?;
    let nx = channel.nx;
    let heights = channel.into_heights_um()?;
    screen_heights(batch, label, azimuth_rad, dx, nx, heights)
}

/// The common part of [`screen_scan`] and [`screen_channel`]: screens the rows of `heights`
/// (um, `nx` per row), keeps the surviving rows in place and builds the profile set on them.
fn screen_heights(
    batch: &str,
    label: String,
    azimuth_rad: f64,
    dx: f64,
    nx: usize,
    mut heights: Vec<f64>,
) -> Result<ScreenedScan, super::AfmError> {
    let nx = nx.max(1);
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
    let set = ProfileSet::from_rows(label, azimuth_rad, batch, dx, nx, heights)?;
    Ok(ScreenedScan { set, rejected })
}

/// The second half of [`prepare`]: removes the batch's one tilt from the screened scans and
/// computes the statistics, `labels` naming each scan for the rejection examples.
pub fn finish_batch(batch: &str, scans: Vec<ScreenedScan>) -> Batch {
    finish_batch_with(batch, scans, Detail::Full)
}

/// [`finish_batch`] computing the statistics `detail` asks for.
pub fn finish_batch_with(batch: &str, scans: Vec<ScreenedScan>, detail: Detail) -> Batch {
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
    let stats = BatchStats::with_detail(batch, &sets, tilt, &refs, detail);
    Batch { sets, stats }
}

/// Screens every scan's lines, builds the profile sets, removes the batch's one tilt and
/// computes its statistics: the one preparation of AFM files, for uploads and `gonio predict`
/// alike. Fails if a scan's units are not lengths or no line survives.
///
/// On a rayon pool the scans are screened in parallel; the first failing input (in input
/// order) gives the error, as a sequential loop would.
pub fn prepare(batch: &str, inputs: &[BatchInput<'_>]) -> Result<Batch, super::AfmError> {
    let scans = per_chunk(inputs, 1, |input| screen_scan(batch, &input[0]));
    let scans = scans.into_iter().collect::<Result<Vec<_>, _>>()?;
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

    /// The screening as first written, one pass per question: the reference for the one-pass
    /// [`screen_rows`].
    fn reference_screen_rows(heights_um: &[f64], nx: usize) -> Vec<(usize, RejectReason)> {
        let finite = heights_um.iter().copied().filter(|v| v.is_finite());
        let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let mut rejected = Vec::new();
        for (j, row) in heights_um.chunks_exact(nx.max(1)).enumerate() {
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

    #[test]
    fn one_pass_screening_matches_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        for (case, nx) in [(0, 50), (1, 300), (2, 7), (3, 1)].into_iter() {
            for trial in 0..40 {
                let rows = 30;
                // Few distinct levels, so ties with the scan's extremes happen by chance too.
                let mut h: Vec<f64> = (0..rows * nx)
                    .map(|_| f64::from(rng.random_range(-20i32..20)) * 0.125)
                    .collect();
                for _ in 0..rng.random_range(0..8) {
                    let row = rng.random_range(0..rows);
                    let cells = &mut h[row * nx..(row + 1) * nx];
                    match rng.random_range(0..7) {
                        0 => cells[rng.random_range(0..nx)] = f64::NAN,
                        1 => cells[rng.random_range(0..nx)] = f64::NEG_INFINITY,
                        2 => cells.fill(rng.random_range(-3.0..3.0)),
                        3 => cells.iter_mut().take(4).for_each(|v| *v = 1e3),
                        4 => cells.iter_mut().take(2).for_each(|v| *v = -1e3),
                        // A line of signed zeros: constant under `==`.
                        5 => cells
                            .iter_mut()
                            .enumerate()
                            .for_each(|(k, v)| *v = if k % 2 == 0 { 0.0 } else { -0.0 }),
                        _ => cells.iter_mut().for_each(|v| *v = f64::INFINITY),
                    }
                }
                assert_eq!(
                    screen_rows(&h, nx),
                    reference_screen_rows(&h, nx),
                    "case {case} trial {trial}"
                );
            }
        }
        // A map whose only finite values sit in a row that also holds a NaN.
        let h = [
            f64::NAN,
            1.0,
            2.0,
            3.0,
            f64::NAN,
            f64::NAN,
            f64::NAN,
            f64::NAN,
        ];
        assert_eq!(screen_rows(&h, 4), reference_screen_rows(&h, 4));
    }

    /// Several scans of one batch, some rows masked or clipped, heights in nm.
    fn batch_channels() -> Vec<crate::afm::Channel> {
        (0..4u64)
            .map(|f| {
                let (ny, nx) = (37 + f as usize, 96);
                let mut data: Vec<f64> = tilted(0.004, ny, nx, 0.05, 30 + f)
                    .concat()
                    .iter()
                    .map(|v| v * 1e3)
                    .collect();
                data[(f as usize + 2) * nx + 5] = f64::NAN;
                let top = data.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                data[nx * 11..nx * 11 + 3].fill(top + 1.0);
                crate::afm::Channel {
                    name: "Height".into(),
                    unit: "nm".into(),
                    nx,
                    ny,
                    size_x: nx as f64 * 0.05,
                    size_y: 1.0,
                    xy_unit: "um".into(),
                    data,
                }
            })
            .collect()
    }

    fn inputs(channels: &[crate::afm::Channel]) -> Vec<BatchInput<'_>> {
        channels
            .iter()
            .enumerate()
            .map(|(k, c)| BatchInput {
                label: format!("s{k}.gsf"),
                azimuth_rad: 0.25,
                channel: c,
            })
            .collect()
    }

    #[test]
    fn the_parallel_batch_is_the_sequential_one() {
        let channels = batch_channels();
        // Off a pool (the test's own thread) every step runs sequentially; on a pool of three
        // the scans, rows and lines are spread over the threads.
        let one = prepare("b", &inputs(&channels)).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let three = pool.install(|| prepare("b", &inputs(&channels)).unwrap());
        assert_eq!(one.sets, three.sets);
        assert_eq!(one.stats, three.stats);
        // Owned channels (converted in their own buffer) screen to the same sets.
        for (k, c) in channels.iter().enumerate() {
            let owned = screen_channel("b", format!("s{k}.gsf"), 0.25, c.clone()).unwrap();
            let borrowed = screen_scan("b", &inputs(&channels)[k]).unwrap();
            assert_eq!(
                (owned.set, owned.rejected),
                (borrowed.set, borrowed.rejected)
            );
        }
        // Against plain sequential loops over the screened lines: one slope from summed moments
        // (and the full least squares), the ramp removed line by line, the rms summed in order.
        let mut lines = Vec::new();
        for c in &channels {
            let h = c.heights_um().unwrap();
            let bad = reference_screen_rows(&h, c.nx);
            for (j, row) in h.chunks_exact(c.nx).enumerate() {
                if !bad.iter().any(|b| b.0 == j) {
                    lines.push(row.to_vec());
                }
            }
        }
        assert_eq!(lines.len(), one.stats.lines);
        assert_eq!(one.stats.lines_total - one.stats.lines, 8);
        let dx = one.sets[0].dx();
        let (mut s_sum, mut c_sum) = (0.0, 0.0);
        for l in &lines {
            let (s, c) = line_moments(l, dx);
            s_sum += s;
            c_sum += c;
        }
        let slope = one.stats.tilt.slopes[0];
        assert!(
            (slope - c_sum / s_sum).abs() < 1e-12 * slope.abs(),
            "{slope} vs {}",
            c_sum / s_sum
        );
        let full = reference_slope(&lines, dx);
        assert!(
            (slope - full).abs() < 1e-10 * full.abs(),
            "{slope} vs {full}"
        );
        assert!((slope - 0.004).abs() < 1e-4);
        // With that slope, the heights and the rms are bit for bit those of sequential loops.
        let xbar = (96.0 - 1.0) / 2.0 * dx;
        let mut sq = 0.0;
        let got: Vec<&[f64]> = one.sets.iter().flat_map(ProfileSet::lines).collect();
        for (l, g) in lines.iter_mut().zip(got) {
            for (k, z) in l.iter_mut().enumerate() {
                *z -= slope * (k as f64 * dx - xbar);
            }
            assert_eq!(l.as_slice(), g);
            let m = l.iter().sum::<f64>() / l.len() as f64;
            sq += l.iter().map(|z| (z - m) * (z - m)).sum::<f64>();
        }
        let rms = (sq / (lines.len() * 96) as f64).sqrt();
        assert_eq!(one.stats.rms_height_um, rms);
        assert_eq!(one.stats.tilt.residual_rms_um, rms);
    }

    #[test]
    fn statistics_without_autocorrelation_differ_only_there() {
        let channels = batch_channels();
        let scans = |c: &[crate::afm::Channel]| {
            inputs(c)
                .iter()
                .map(|i| screen_scan("b", i).unwrap())
                .collect::<Vec<_>>()
        };
        let full = finish_batch("b", scans(&channels));
        let lean = finish_batch_with("b", scans(&channels), Detail::WithoutAutocorrelation);
        assert_eq!(full.sets, lean.sets);
        assert!(full.stats.autocorrelation_length_um.is_some());
        assert_eq!(lean.stats.autocorrelation_length_um, None);
        assert_eq!(
            lean.stats.autocorrelation_definition,
            AUTOCORRELATION_NOT_COMPUTED
        );
        let mut restored = lean.stats.clone();
        restored.autocorrelation_length_um = full.stats.autocorrelation_length_um;
        restored.autocorrelation_definition = full.stats.autocorrelation_definition;
        assert_eq!(restored, full.stats);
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
