//! The 2D Kirchhoff route: in-plane reflectance straight from 2D height maps by Stam's
//! formula (thesis Eq. 3.28), for users with a full map (interferometer, confocal, a complete
//! AFM image) and as the truth the 1D routes are validated against on non-Gaussian surfaces.
//!
//! [`kirchhoff2d`] takes [`Heightfield`]s, a [`PredictRequest`] (its method is ignored) and
//! [`Kirchhoff2dOptions`], and returns a [`Kirchhoff2dPrediction`]: one [`Kirchhoff2dCurve`]
//! per sample azimuth and a [`Kirchhoff2dReport`]. Flow:
//!
//! 1. *Geometry* (shared with `predict`): per θl the half vector; refused angles are warned
//!    about. Angles whose frequency disk (below) reaches past the maps' Nyquist frequency
//!    `π/dx`, `π/dy` are refused too: the maps cannot resolve them.
//! 2. *Maps and windows*: one least-squares plane per map is removed (the tilt of one mount,
//!    like one head tilt per batch; `remove_plane: false` keeps it). Each map is tiled into
//!    non-overlapping `nwx × nwy` windows (the leftover strip at the right and top is unused);
//!    a window with any missing point is left out (masked windows: no NaN and no invented
//!    height ever reaches the FFT). No complete window at all is an error naming the missing
//!    points' count and location.
//! 3. *Per hz*: `m = exp(−2ik hz z)` over each window (Eq. 3.23), its 2D DFT scaled by
//!    `dx dy` (≈ `F{m}`, Eq. 3.24–3.28; forward sign `e^{−iu·x}`, PHYSICS.md §1), all windows
//!    in parallel, one reused plan per axis, rows batched in one call. The periodogram per
//!    unit area `P_w(u_k) = |F_w(u_k)|²/(Wx Wy)` (um²) sits on the DFT grid
//!    `u_k = 2π (kx/Wx, ky/Wy)`.
//! 4. *Diffuse part*: the mean field `M̄` (the mean of `m` over all used windows) is
//!    subtracted, which on the DFT grid changes only the zero cell. For each requested
//!    frequency `u = 2k h_xy` rotated onto the sample by φ, the window's estimate is the mean
//!    of its diffuse periodogram over the grid cells within `smoothing_cells` cells of `u`
//!    (the nearest cell when none is that close): a single periodogram value scatters by
//!    100 %, the disk averages ~π s² nearly independent cells. The estimate is the mean over
//!    windows; its standard error is the spread across windows over √(windows).
//! 5. *Coherent part*: `c = |E[m]|²` estimated without the bias of the window means' scatter,
//!    `c = max(|M̄|² − s²_M/N, 0)` (`s²_M` their sample variance, N windows; N = 1: `|M̄|²`),
//!    and carried at the exact `u` as the mean field of one window,
//!    `c · |D_x(u_x)|² |D_y(u_y)|² · dx dy/(nwx nwy)` with the window's Dirichlet kernels
//!    `|D(u)|² = sin²(n u d/2)/sin²(u d/2)` (→ `c W²` at `u = 0`; the discrete form of the
//!    MACF route's `c W² sinc² sinc²`).
//! 6. *Reflectance*: Eq. 4.6 (`assemble::reflectance`, G = 1), per part.
//!
//! [`kirchhoff2d_leave_one_map_out`] also returns, for each map in turn, the curves steps 4–6
//! give from the other maps' windows (mean field and `c` included), reusing step 3's
//! transforms: the delete-one-map estimates of a jackknife over maps (`gonio bench validate`).
//! [`Kirchhoff2dStream`] runs the same steps fed one map at a time (each map dropped after its
//! windows are transformed) and leaves out groups of maps instead: the form `gonio bench
//! validate --maps 256 --groups 16` needs; both functions above are that stream.
//!
//! What the estimate converges to is the expected periodogram of one `Wx × Wy` window, the
//! quantity the MACF route reports for its window, smoothed over the disk (a relative bias of
//! about `r²/(4 σ_u²)` at a lobe of width σ_u; r, the disk radius in rad/um, is reported).
//! `m` is complex, so there is no real-to-complex saving: the real and imaginary parts would
//! need two r2c transforms, the cost of one c2c. Lengths in um, angles in rad, frequencies in
//! rad/um. CPU-heavy and synchronous: call from a worker thread.

use super::Heightfield;
use super::geometry::{InPlane, on_sample};
use super::heightfield::MissingSummary;
use super::predict::angles;
use super::predict::assemble::reflectance;
use super::predict::request::{self, PhysicsError, PredictRequest};
use rayon::prelude::*;
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};
use serde::Serialize;
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::sync::Arc;
use std::time::Instant;
use thiserror::Error;

/// Default radius of the frequency disk, in DFT cells.
pub const DEFAULT_SMOOTHING_CELLS: f64 = 2.0;
/// Fewest points per window side.
pub const MIN_WINDOW_POINTS: usize = 8;

/// How the maps are cut and the periodogram read (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Kirchhoff2dOptions {
    /// Window side in um (`None`: a quarter of the smallest map side, at least
    /// [`MIN_WINDOW_POINTS`] points; the whole map when it is smaller than 4 × that).
    pub window_um: Option<f64>,
    /// Radius of the frequency disk in DFT cells (0: the nearest cell only).
    pub smoothing_cells: f64,
    /// Remove one least-squares plane per map first.
    pub remove_plane: bool,
}

impl Default for Kirchhoff2dOptions {
    fn default() -> Self {
        Kirchhoff2dOptions {
            window_um: None,
            smoothing_cells: DEFAULT_SMOOTHING_CELLS,
            remove_plane: true,
        }
    }
}

/// Why the 2D route cannot run.
#[derive(Debug, Error)]
pub enum Kirchhoff2dError {
    #[error("no height maps given")]
    NoMaps,
    #[error(transparent)]
    Request(#[from] PhysicsError),
    #[error("invalid option: {field} {why}")]
    BadOption { field: &'static str, why: String },
    #[error(
        "maps must share the sample spacing: {first} has dx = {first_dx} um, dy = {first_dy} um; {other} has dx = {other_dx} um, dy = {other_dy} um"
    )]
    MixedSpacing {
        first: String,
        first_dx: f64,
        first_dy: f64,
        other: String,
        other_dx: f64,
        other_dy: f64,
    },
    #[error(
        "no map holds a complete {wx} × {wy}-point window ({window_x_um:.3} × {window_y_um:.3} um) without missing points: {details}"
    )]
    NoCompleteWindow {
        wx: usize,
        wy: usize,
        window_x_um: f64,
        window_y_um: f64,
        details: String,
    },
}

/// One azimuth's curve: the same type as the 1D routes' (`intensity_std` from the spread across
/// windows, `None` with one window).
pub type Kirchhoff2dCurve = super::predict::AzimuthCurve;

/// Result of [`kirchhoff2d`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Kirchhoff2dPrediction {
    /// The angles predicted (refused ones left out), rad.
    pub theta_l: Vec<f64>,
    /// One per requested azimuth, in request order.
    pub curves: Vec<Kirchhoff2dCurve>,
    pub report: Kirchhoff2dReport,
}

/// A map that entered the estimate.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MapUsed {
    pub label: String,
    pub nx: usize,
    pub ny: usize,
    pub dx_um: f64,
    pub dy_um: f64,
    /// Complete windows used.
    pub windows_used: usize,
    /// Windows left out because they hold missing points.
    pub windows_masked: usize,
    pub missing: MissingSummary,
    /// Plane removed `[a um, gx, gy]` (zeros when kept).
    pub plane: [f64; 3],
}

/// Figures for one half-vector height.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Kirchhoff2dHz {
    pub hz: f64,
    /// The predicted θl that map to this hz, degrees.
    pub theta_l_deg: Vec<f64>,
    /// Coherent fraction c = |E[m]|² (bias-corrected, see the module docs).
    pub coherent_fraction: f64,
    /// Largest phase step `2k hz |Δz|` between neighbouring points of the used windows, rad.
    pub max_phase_step: f64,
    /// Fraction of those steps above π/2.
    pub fraction_above_half_pi: f64,
}

/// Wall time per stage, seconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Kirchhoff2dTimings {
    /// Plane removal and windowing.
    pub prepare_s: f64,
    /// Modulation, FFTs and disk averages over all hz.
    pub transform_s: f64,
    /// `transform_s` per hz value.
    pub per_hz_s: f64,
    pub total_s: f64,
}

/// Machine-readable account of a 2D prediction (the `--report` JSON).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Kirchhoff2dReport {
    pub method: &'static str,
    pub theta_v_deg: f64,
    pub wavelength_um: f64,
    /// [n, κ].
    pub index: [f64; 2],
    /// Window side along x and y, um.
    pub window_um: [f64; 2],
    /// Window side along x and y, points.
    pub window_points: [usize; 2],
    /// Windows used over all maps.
    pub windows: usize,
    pub smoothing_cells: f64,
    /// Radius of the frequency disk, rad/um (along x; along y it is `smoothing_cells·2π/Wy`).
    pub smoothing_radius_rad_per_um: f64,
    pub maps: Vec<MapUsed>,
    /// One entry per distinct hz, in increasing hz.
    pub hz: Vec<Kirchhoff2dHz>,
    pub warnings: Vec<String>,
    pub timings: Kirchhoff2dTimings,
}

/// One window: map index and corner.
#[derive(Clone, Copy, Debug)]
struct Window {
    map: usize,
    i0: usize,
    j0: usize,
}

/// One requested (angle, azimuth) at a given hz: the frequency on the sample and the DFT cells
/// of its disk (indices into the transposed spectrum, `kx·nwy + ky`).
struct Target {
    angle: usize,
    azimuth: usize,
    u: [f64; 2],
    cells: Vec<usize>,
    has_zero: bool,
}

/// What one window gives at one hz.
struct WindowSums {
    /// `Σ m` over the window (the unscaled zero cell).
    f0: Complex64,
    /// Per target: `Σ |F_k|²` over its disk cells other than the zero cell (unscaled DFT).
    sums: Vec<f64>,
}

/// FFT plans and the shape of one window, shared by every window and hz.
struct Plans {
    nwx: usize,
    nwy: usize,
    fx: Arc<dyn Fft<f64>>,
    fy: Arc<dyn Fft<f64>>,
    /// Split the rows of one window across threads (few, large windows).
    inner_parallel: bool,
}

/// In-plane reflectance from 2D height maps by Stam's formula (see the module docs).
pub fn kirchhoff2d(
    maps: &[Heightfield],
    req: &PredictRequest,
    opt: &Kirchhoff2dOptions,
) -> Result<Kirchhoff2dPrediction, Kirchhoff2dError> {
    estimate(maps, req, opt, false).map(|(p, _)| p)
}

/// [`kirchhoff2d`] and, for each map in turn, the curves the other maps alone give.
#[derive(Clone, Debug, PartialEq)]
pub struct LeaveOneMapOut {
    /// The estimate from every map, exactly as [`kirchhoff2d`] returns it.
    pub full: Kirchhoff2dPrediction,
    /// `without[i]`: the curves (one per azimuth, on `full.theta_l`) from every window of the
    /// maps other than map `i`, mean field and coherent part included, as [`kirchhoff2d`]
    /// would return them for those maps alone.
    pub without: Vec<Vec<Kirchhoff2dCurve>>,
}

/// [`kirchhoff2d`] with the delete-one-map estimates a jackknife over maps needs: the maps are
/// the independent realizations (windows of one map share its large-scale structure and its
/// plane), so a standard error of anything computed from the curves is taken over maps. The
/// per-window transforms are made once and only the window averages (mean field, coherent
/// part, diffuse mean) are redone per left-out map, so this costs about what [`kirchhoff2d`]
/// costs. At least two maps must hold complete windows.
pub fn kirchhoff2d_leave_one_map_out(
    maps: &[Heightfield],
    req: &PredictRequest,
    opt: &Kirchhoff2dOptions,
) -> Result<LeaveOneMapOut, Kirchhoff2dError> {
    let (full, without) = estimate(maps, req, opt, true)?;
    Ok(LeaveOneMapOut { full, without })
}

/// The window averages of step 3–5 at one hz over the windows `keep` selects: per target the
/// diffuse mean and its standard error (NaN with one window), and the coherent fraction `c`.
struct HzEstimate {
    diffuse: Vec<f64>,
    diffuse_se: Vec<f64>,
    c: f64,
}

fn hz_estimate(
    per_window: &[WindowSums],
    keep: &[bool],
    targets: &[Target],
    n_pts: f64,
    scale: f64,
) -> HzEstimate {
    let used = || {
        per_window
            .iter()
            .zip(keep)
            .filter(|(_, k)| **k)
            .map(|(w, _)| w)
    };
    let nw = used().count() as f64;
    // Mean field and its scatter across windows.
    let means: Vec<Complex64> = used().map(|w| w.f0 / n_pts).collect();
    let m_bar = means.iter().sum::<Complex64>() / nw;
    let c = if means.len() > 1 {
        let s2 = means.iter().map(|m| (m - m_bar).norm_sqr()).sum::<f64>() / (nw - 1.0);
        (m_bar.norm_sqr() - s2 / nw).max(0.0)
    } else {
        m_bar.norm_sqr()
    };
    let mut diffuse = Vec::with_capacity(targets.len());
    let mut diffuse_se = Vec::with_capacity(targets.len());
    for (ti, t) in targets.iter().enumerate() {
        let cells = (t.cells.len() + usize::from(t.has_zero)) as f64;
        let est: Vec<f64> = used()
            .map(|w| {
                let zero = if t.has_zero {
                    (w.f0 - m_bar * n_pts).norm_sqr()
                } else {
                    0.0
                };
                (w.sums[ti] + zero) * scale / cells
            })
            .collect();
        let mean = est.iter().sum::<f64>() / nw;
        diffuse.push(mean);
        diffuse_se.push(if est.len() > 1 {
            let var = est.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (nw - 1.0);
            (var / nw).sqrt()
        } else {
            f64::NAN
        });
    }
    HzEstimate {
        diffuse,
        diffuse_se,
        c,
    }
}

/// Per-slot (angle × azimuth) parts of one estimate.
struct Parts {
    diffuse: Vec<f64>,
    diffuse_se: Vec<f64>,
    coherent: Vec<f64>,
}

impl Parts {
    fn new(slots: usize) -> Self {
        Parts {
            diffuse: vec![0.0; slots],
            diffuse_se: vec![f64::NAN; slots],
            coherent: vec![0.0; slots],
        }
    }

    /// One hz's estimate written into its targets' slots.
    fn put(
        &mut self,
        e: &HzEstimate,
        targets: &[Target],
        naz: usize,
        nw: [usize; 2],
        d: [f64; 2],
        scale: f64,
    ) {
        for (ti, t) in targets.iter().enumerate() {
            let slot = t.angle * naz + t.azimuth;
            self.diffuse[slot] = e.diffuse[ti];
            self.diffuse_se[slot] = e.diffuse_se[ti];
            self.coherent[slot] =
                e.c * dirichlet2(t.u[0], nw[0], d[0]) * dirichlet2(t.u[1], nw[1], d[1]) * scale;
        }
    }

    /// Eq. 4.6 per part; `intensity_std` only when the estimate had more than one window.
    fn curves(
        &self,
        kept: &[InPlane],
        req: &PredictRequest,
        with_std: bool,
    ) -> Vec<Kirchhoff2dCurve> {
        let naz = req.azimuths.len();
        req.azimuths
            .iter()
            .enumerate()
            .map(|(ai, &azimuth)| {
                let mut curve = Kirchhoff2dCurve {
                    azimuth,
                    intensity: Vec::with_capacity(kept.len()),
                    diffuse: Vec::with_capacity(kept.len()),
                    coherent: Vec::with_capacity(kept.len()),
                    intensity_std: with_std.then(|| Vec::with_capacity(kept.len())),
                };
                for (gi, g) in kept.iter().enumerate() {
                    let slot = gi * naz + ai;
                    let d = reflectance(g, req.index, self.diffuse[slot]);
                    let c = reflectance(g, req.index, self.coherent[slot]);
                    curve.diffuse.push(d);
                    curve.coherent.push(c);
                    curve.intensity.push(d + c);
                    if let Some(std) = &mut curve.intensity_std {
                        std.push(reflectance(g, req.index, self.diffuse_se[slot]));
                    }
                }
                curve
            })
            .collect()
    }
}

/// [`kirchhoff2d`]'s body; with `leave_out`, also the curves without each map in turn (each
/// map its own group of a [`Kirchhoff2dStream`]).
fn estimate(
    maps: &[Heightfield],
    req: &PredictRequest,
    opt: &Kirchhoff2dOptions,
    leave_out: bool,
) -> Result<(Kirchhoff2dPrediction, Vec<Vec<Kirchhoff2dCurve>>), Kirchhoff2dError> {
    let t_start = Instant::now();
    let (nwx, nwy) = check_maps(maps, opt)?;
    let mut stream = Kirchhoff2dStream::with_window(req, opt, &maps[0], nwx, nwy)?;
    stream.t_start = t_start;
    for (mi, m) in maps.iter().enumerate() {
        stream.push(m.clone(), mi)?;
    }
    let groups = if leave_out { maps.len() } else { 0 };
    stream.finish_groups(groups)
}

/// Per hz: the targets, and per used window its sums.
struct HzAccumulator {
    hz: f64,
    targets: Vec<Target>,
    per_window: Vec<WindowSums>,
    /// Largest `|Δz|` between neighbours (um), steps above π/(2q), steps.
    max_dz: f64,
    above: usize,
    steps: usize,
}

/// The 2D route fed one map at a time, so that many maps never need to be in memory together
/// (`gonio bench validate --maps 256`): each map's plane is removed, its windows transformed
/// at every hz, and only the per-window sums of steps 3–5 are kept (a complex number and one
/// sum per target, per window and hz); the map is then dropped. Every map also carries a
/// group, and [`finish_groups`](Self::finish_groups) gives the curves with each group left out
/// in turn (delete-a-group jackknife). The window is set by the first map (with
/// `window_um: None`, a quarter of *its* smaller side); later maps must share its spacing.
/// [`kirchhoff2d`] is this stream with its window set from all the maps.
pub struct Kirchhoff2dStream {
    req: PredictRequest,
    smoothing: f64,
    remove_plane: bool,
    t_start: Instant,
    warnings: Vec<String>,
    kept: Vec<InPlane>,
    first: (String, f64, f64),
    plans: Plans,
    cell: [f64; 2],
    hz: Vec<HzAccumulator>,
    /// Per used window: (map, group).
    windows: Vec<(usize, usize)>,
    used: Vec<MapUsed>,
    prepare_s: f64,
    transform_s: f64,
}

impl Kirchhoff2dStream {
    /// A stream whose window and spacing the first map sets; `first` is only looked at, push it
    /// as well.
    pub fn new(
        req: &PredictRequest,
        opt: &Kirchhoff2dOptions,
        first: &Heightfield,
    ) -> Result<Self, Kirchhoff2dError> {
        let (nwx, nwy) = check_maps(std::slice::from_ref(first), opt)?;
        Self::with_window(req, opt, first, nwx, nwy)
    }

    fn with_window(
        req: &PredictRequest,
        opt: &Kirchhoff2dOptions,
        first: &Heightfield,
        nwx: usize,
        nwy: usize,
    ) -> Result<Self, Kirchhoff2dError> {
        let t_start = Instant::now();
        request::validate(req)?;
        let (dx, dy) = (first.dx(), first.dy());
        let (wx_um, wy_um) = (nwx as f64 * dx, nwy as f64 * dy);
        let mut warnings = Vec::new();

        // 1. Geometry, then the Nyquist refusals.
        let geometry = angles::geometry(req, &mut warnings)?;
        let k = TAU / req.wavelength;
        let (cell_x, cell_y) = (TAU / wx_um, TAU / wy_um);
        let s = opt.smoothing_cells;
        let reach = |phi: f64, g: &InPlane| {
            let u = on_sample(g.frequency(k), phi);
            u[0].abs() + (s + 1.0) * cell_x < PI / dx && u[1].abs() + (s + 1.0) * cell_y < PI / dy
        };
        let (kept, aliased): (Vec<InPlane>, Vec<InPlane>) = geometry
            .angles
            .iter()
            .partition(|g| req.azimuths.iter().all(|&phi| reach(phi, g)));
        if !aliased.is_empty() {
            let list: Vec<String> = aliased
                .iter()
                .map(|g| format!("{:.6}", g.theta_l.to_degrees()))
                .collect();
            let msg = format!(
                "refused {} angle(s) whose frequency 2k h_xy lies beyond what the maps resolve (Nyquist π/dx = {:.3} rad/um, π/dy = {:.3} rad/um): θl = {}°",
                aliased.len(),
                PI / dx,
                PI / dy,
                list.join("°, ")
            );
            if kept.is_empty() {
                return Err(PhysicsError::NoUsableAngles(msg).into());
            }
            warnings.push(msg);
        }
        let mut hz_values: Vec<f64> = kept.iter().map(|g| g.half.hz).collect();
        hz_values.sort_by(f64::total_cmp);
        hz_values.dedup();
        let hz = hz_values
            .iter()
            .map(|&hz| HzAccumulator {
                hz,
                targets: kept
                    .iter()
                    .enumerate()
                    .filter(|(_, g)| g.half.hz == hz)
                    .flat_map(|(gi, g)| {
                        req.azimuths.iter().enumerate().map(move |(ai, &phi)| {
                            let u = on_sample(g.frequency(k), phi);
                            let (cells, has_zero) = disk_cells(u, s, nwx, nwy, cell_x, cell_y);
                            Target {
                                angle: gi,
                                azimuth: ai,
                                u,
                                cells,
                                has_zero,
                            }
                        })
                    })
                    .collect(),
                per_window: Vec::new(),
                max_dz: 0.0,
                above: 0,
                steps: 0,
            })
            .collect();
        let mut planner = FftPlanner::<f64>::new();
        Ok(Kirchhoff2dStream {
            req: req.clone(),
            smoothing: s,
            remove_plane: opt.remove_plane,
            t_start,
            warnings,
            kept,
            first: (first.label.clone(), dx, dy),
            plans: Plans {
                nwx,
                nwy,
                fx: planner.plan_fft_forward(nwx),
                fy: planner.plan_fft_forward(nwy),
                inner_parallel: false,
            },
            cell: [cell_x, cell_y],
            hz,
            windows: Vec::new(),
            used: Vec::new(),
            prepare_s: 0.0,
            transform_s: 0.0,
        })
    }

    /// Steps 2–5 for one more map in `group`: its plane, its windows, their transforms at every
    /// hz. A map with another spacing than the first is refused; one without a complete window
    /// is kept in the report (its count of masked windows) and adds nothing.
    pub fn push(&mut self, mut f: Heightfield, group: usize) -> Result<(), Kirchhoff2dError> {
        let (first, dx, dy) = &self.first;
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs());
        if !close(f.dx(), *dx) || !close(f.dy(), *dy) {
            return Err(Kirchhoff2dError::MixedSpacing {
                first: first.clone(),
                first_dx: *dx,
                first_dy: *dy,
                other: f.label.clone(),
                other_dx: f.dx(),
                other_dy: f.dy(),
            });
        }
        // 2. Plane and windows.
        let t0 = Instant::now();
        let mi = self.used.len();
        let plane = if self.remove_plane {
            let p = f.fit_plane();
            f.subtract_plane(p);
            p
        } else {
            [0.0; 3]
        };
        let mut windows = Vec::new();
        let (nwx, nwy) = (self.plans.nwx, self.plans.nwy);
        let (ok, masked) = tile(&f, mi, nwx, nwy, &mut windows);
        if masked > 0 {
            self.warnings.push(format!(
                "{}: left out {masked} of {} windows holding missing points ({})",
                f.label,
                ok + masked,
                f.missing_summary()
            ));
        }
        self.used.push(MapUsed {
            label: f.label.clone(),
            nx: f.nx(),
            ny: f.ny(),
            dx_um: f.dx(),
            dy_um: f.dy(),
            windows_used: ok,
            windows_masked: masked,
            missing: f.missing_summary(),
            plane,
        });
        self.prepare_s += t0.elapsed().as_secs_f64();

        // 3. Per hz: modulation, transforms and the disk sums of each window.
        let t0 = Instant::now();
        self.plans.inner_parallel = windows.len() < rayon::current_num_threads();
        let k = TAU / self.req.wavelength;
        let plans = &self.plans;
        for acc in &mut self.hz {
            let q = 2.0 * k * acc.hz;
            let sums: Vec<WindowSums> = windows
                .par_iter()
                .map_init(
                    || {
                        (
                            vec![Complex64::new(0.0, 0.0); nwx * nwy],
                            vec![Complex64::new(0.0, 0.0); nwx * nwy],
                        )
                    },
                    |(buf, tbuf), w| window_sums(&f, w, q, plans, &acc.targets, buf, tbuf),
                )
                .collect();
            acc.per_window.extend(sums);
            let (max_dz, above, steps) = phase_sampling(&f, &windows, plans, q);
            acc.max_dz = acc.max_dz.max(max_dz);
            acc.above += above;
            acc.steps += steps;
        }
        self.windows.extend(windows.iter().map(|w| (w.map, group)));
        self.transform_s += t0.elapsed().as_secs_f64();
        Ok(())
    }

    /// Steps 4–6 over every window pushed: the prediction, as [`kirchhoff2d`] returns it.
    pub fn finish(self) -> Result<Kirchhoff2dPrediction, Kirchhoff2dError> {
        self.finish_groups(0).map(|(p, _)| p)
    }

    /// Steps 4–6 over every window pushed, and (`groups` > 0) over the windows of every group
    /// but `g`, for each `g < groups` in turn: `without[g]` is what [`kirchhoff2d`] would give on
    /// the maps of the other groups alone (a group without windows leaves all of them). At
    /// least two groups must hold windows when `groups` > 0.
    pub fn finish_groups(
        mut self,
        groups: usize,
    ) -> Result<(Kirchhoff2dPrediction, Vec<Vec<Kirchhoff2dCurve>>), Kirchhoff2dError> {
        if self.windows.is_empty() {
            return Err(Kirchhoff2dError::NoCompleteWindow {
                wx: self.plans.nwx,
                wy: self.plans.nwy,
                window_x_um: self.plans.nwx as f64 * self.first.1,
                window_y_um: self.plans.nwy as f64 * self.first.2,
                details: self
                    .used
                    .iter()
                    .map(|m| format!("{} ({} × {}): {}", m.label, m.nx, m.ny, m.missing))
                    .collect::<Vec<_>>()
                    .join("; "),
            });
        }
        if self.windows.len() == 1 {
            self.warnings.push(
                "a single window: no spread across windows, so no error estimate (intensity_std)"
                    .into(),
            );
        }
        let subsets: Vec<Vec<bool>> = if groups > 0 {
            let with_windows = (0..groups)
                .filter(|&g| self.windows.iter().any(|w| w.1 == g))
                .count();
            if with_windows < 2 {
                return Err(Kirchhoff2dError::BadOption {
                    field: "maps",
                    why: format!(
                        "leaving one map (group) out needs at least two with complete windows, got {with_windows}"
                    ),
                });
            }
            (0..groups)
                .map(|g| self.windows.iter().map(|w| w.1 != g).collect())
                .collect()
        } else {
            Vec::new()
        };
        let t0 = Instant::now();
        let (nwx, nwy) = (self.plans.nwx, self.plans.nwy);
        let (dx, dy) = (self.first.1, self.first.2);
        let n_pts = (nwx * nwy) as f64;
        // P = |dx dy Σ|²/(Wx Wy) = |Σ|² dx dy / n.
        let scale = dx * dy / n_pts;
        let req = &self.req;
        let naz = req.azimuths.len();
        let kept = &self.kept;
        let mut parts = Parts::new(kept.len() * naz);
        let mut parts_without: Vec<Parts> = subsets
            .iter()
            .map(|_| Parts::new(kept.len() * naz))
            .collect();
        let all = vec![true; self.windows.len()];
        let k = TAU / req.wavelength;
        let (nw, d) = ([nwx, nwy], [dx, dy]);
        let mut hz_reports = Vec::with_capacity(self.hz.len());
        for acc in &self.hz {
            let e = hz_estimate(&acc.per_window, &all, &acc.targets, n_pts, scale);
            parts.put(&e, &acc.targets, naz, nw, d, scale);
            for (keep, p) in subsets.iter().zip(&mut parts_without) {
                let e = hz_estimate(&acc.per_window, keep, &acc.targets, n_pts, scale);
                p.put(&e, &acc.targets, naz, nw, d, scale);
            }
            hz_reports.push(Kirchhoff2dHz {
                hz: acc.hz,
                theta_l_deg: kept
                    .iter()
                    .filter(|g| g.half.hz == acc.hz)
                    .map(|g| g.theta_l.to_degrees())
                    .collect(),
                coherent_fraction: e.c,
                max_phase_step: 2.0 * k * acc.hz * acc.max_dz,
                fraction_above_half_pi: acc.above as f64 / acc.steps.max(1) as f64,
            });
        }
        let transform_s = self.transform_s + t0.elapsed().as_secs_f64();
        phase_warnings(&hz_reports, &mut self.warnings);

        // 6. Eq. 4.6 per part.
        let curves = parts.curves(kept, req, self.windows.len() > 1);
        let without = subsets
            .iter()
            .zip(&parts_without)
            .map(|(keep, p)| p.curves(kept, req, keep.iter().filter(|k| **k).count() > 1))
            .collect();
        let s = self.smoothing;
        let report = Kirchhoff2dReport {
            method: "kirchhoff2d",
            theta_v_deg: req.theta_v.to_degrees(),
            wavelength_um: req.wavelength,
            index: [req.index.re, req.index.im],
            window_um: [nwx as f64 * dx, nwy as f64 * dy],
            window_points: [nwx, nwy],
            windows: self.windows.len(),
            smoothing_cells: s,
            smoothing_radius_rad_per_um: s * self.cell[0],
            maps: self.used,
            hz: hz_reports,
            warnings: self.warnings,
            timings: Kirchhoff2dTimings {
                prepare_s: self.prepare_s,
                transform_s,
                per_hz_s: transform_s / self.hz.len() as f64,
                total_s: self.t_start.elapsed().as_secs_f64(),
            },
        };
        Ok((
            Kirchhoff2dPrediction {
                theta_l: kept.iter().map(|g| g.theta_l).collect(),
                curves,
                report,
            },
            without,
        ))
    }
}

impl Kirchhoff2dPrediction {
    /// Writes the CSV of the `gonio predict` contract (the same columns): `theta_l_deg,
    /// intensity` for one azimuth, `theta_l_deg,intensity_az<DEG>,…` for several
    /// (`azimuth_labels_deg` as the user typed them; formatted from the azimuths otherwise);
    /// with more than one window `intensity_std` (`intensity_az<DEG>_std`) follows each
    /// intensity column; `components` adds `diffuse` and `coherent` columns after those.
    pub fn write_csv(
        &self,
        w: &mut impl std::io::Write,
        components: bool,
        azimuth_labels_deg: &[String],
    ) -> std::io::Result<()> {
        super::predict::report::write_curves_csv(
            w,
            &self.theta_l,
            &self.curves,
            components,
            azimuth_labels_deg,
        )
    }
}

/// The options and the maps' shared spacing checked, and the window side in points.
fn check_maps(
    maps: &[Heightfield],
    opt: &Kirchhoff2dOptions,
) -> Result<(usize, usize), Kirchhoff2dError> {
    let first = maps.first().ok_or(Kirchhoff2dError::NoMaps)?;
    if !(opt.smoothing_cells.is_finite() && (0.0..=16.0).contains(&opt.smoothing_cells)) {
        return Err(Kirchhoff2dError::BadOption {
            field: "smoothing_cells",
            why: format!("must lie in [0, 16] cells, got {}", opt.smoothing_cells),
        });
    }
    let (dx, dy) = (first.dx(), first.dy());
    for m in &maps[1..] {
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs());
        if !close(m.dx(), dx) || !close(m.dy(), dy) {
            return Err(Kirchhoff2dError::MixedSpacing {
                first: first.label.clone(),
                first_dx: dx,
                first_dy: dy,
                other: m.label.clone(),
                other_dx: m.dx(),
                other_dy: m.dy(),
            });
        }
    }
    window_points(maps, opt)
}

/// The complete `nwx × nwy` windows of map `mi` (non-overlapping tiles from the corner; the
/// leftover strip is unused) appended to `windows`; returns (used, masked) counts.
fn tile(
    f: &Heightfield,
    mi: usize,
    nwx: usize,
    nwy: usize,
    windows: &mut Vec<Window>,
) -> (usize, usize) {
    let (mut ok, mut masked) = (0, 0);
    if f.nx() >= nwx && f.ny() >= nwy {
        for b in 0..f.ny() / nwy {
            for a in 0..f.nx() / nwx {
                let (i0, j0) = (a * nwx, b * nwy);
                if f.missing_in(i0, j0, nwx, nwy) == 0 {
                    windows.push(Window { map: mi, i0, j0 });
                    ok += 1;
                } else {
                    masked += 1;
                }
            }
        }
    }
    (ok, masked)
}

/// How [`kirchhoff2d`] would cut the maps, without transforming anything.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WindowPlan {
    /// Window side along x and y, points.
    pub window_points: [usize; 2],
    /// Window side along x and y, um.
    pub window_um: [f64; 2],
    /// Per map, in order: (complete windows, windows left out for missing points).
    pub per_map: Vec<(usize, usize)>,
}

/// The windows [`kirchhoff2d`] would use, checked as it checks them (options, shared spacing,
/// a window the maps can hold, at least one complete window) but without any transform: a
/// cheap check of maps and knobs before a prediction is queued. Missing points do not depend
/// on the plane removed, so the windows are those `kirchhoff2d` uses.
pub fn plan_windows(
    maps: &[Heightfield],
    opt: &Kirchhoff2dOptions,
) -> Result<WindowPlan, Kirchhoff2dError> {
    let (nwx, nwy) = check_maps(maps, opt)?;
    let (dx, dy) = (maps[0].dx(), maps[0].dy());
    let mut windows = Vec::new();
    let per_map = maps
        .iter()
        .enumerate()
        .map(|(mi, m)| tile(m, mi, nwx, nwy, &mut windows))
        .collect();
    if windows.is_empty() {
        return Err(no_complete_window(maps, nwx, nwy, dx, dy));
    }
    Ok(WindowPlan {
        window_points: [nwx, nwy],
        window_um: [nwx as f64 * dx, nwy as f64 * dy],
        per_map,
    })
}

fn no_complete_window(
    maps: &[Heightfield],
    nwx: usize,
    nwy: usize,
    dx: f64,
    dy: f64,
) -> Kirchhoff2dError {
    let details: Vec<String> = maps
        .iter()
        .map(|f| {
            format!(
                "{} ({} × {}): {}",
                f.label,
                f.nx(),
                f.ny(),
                f.missing_summary()
            )
        })
        .collect();
    Kirchhoff2dError::NoCompleteWindow {
        wx: nwx,
        wy: nwy,
        window_x_um: nwx as f64 * dx,
        window_y_um: nwy as f64 * dy,
        details: details.join("; "),
    }
}

/// Window side in points from the options and the maps.
fn window_points(
    maps: &[Heightfield],
    opt: &Kirchhoff2dOptions,
) -> Result<(usize, usize), Kirchhoff2dError> {
    let (dx, dy) = (maps[0].dx(), maps[0].dy());
    let (mx, my) = (
        maps.iter().map(Heightfield::nx).max().unwrap_or(0),
        maps.iter().map(Heightfield::ny).max().unwrap_or(0),
    );
    let (nwx, nwy) = match opt.window_um {
        Some(w) => {
            if !(w.is_finite() && w > 0.0) {
                return Err(Kirchhoff2dError::BadOption {
                    field: "window",
                    why: format!("must be a positive number of um, got {w}"),
                });
            }
            ((w / dx).round() as usize, (w / dy).round() as usize)
        }
        None => {
            // A square window in um: a quarter of the smallest side, unless that is tiny.
            let side = maps
                .iter()
                .map(|m| m.size_x().min(m.size_y()))
                .fold(f64::INFINITY, f64::min);
            let quarter = side / 4.0;
            let w = if quarter / dx.max(dy) >= MIN_WINDOW_POINTS as f64 {
                quarter
            } else {
                side
            };
            (
                ((w / dx + 1e-9).floor() as usize).max(1),
                ((w / dy + 1e-9).floor() as usize).max(1),
            )
        }
    };
    if nwx < MIN_WINDOW_POINTS || nwy < MIN_WINDOW_POINTS {
        return Err(Kirchhoff2dError::BadOption {
            field: "window",
            why: format!(
                "gives {nwx} × {nwy} points; at least {MIN_WINDOW_POINTS} per side are needed (dx = {dx} um, dy = {dy} um)"
            ),
        });
    }
    if nwx > mx || nwy > my {
        return Err(Kirchhoff2dError::BadOption {
            field: "window",
            why: format!(
                "of {nwx} × {nwy} points is larger than every map (largest {mx} × {my} points)"
            ),
        });
    }
    Ok((nwx, nwy))
}

/// The DFT cells within `s` cells of `u` (elliptic in rad/um when the cells differ), as
/// indices `kx·nwy + ky` of the transposed spectrum, the zero cell apart; the nearest cell
/// when the disk holds none.
fn disk_cells(
    u: [f64; 2],
    s: f64,
    nwx: usize,
    nwy: usize,
    cell_x: f64,
    cell_y: f64,
) -> (Vec<usize>, bool) {
    let (cx, cy) = (u[0] / cell_x, u[1] / cell_y);
    let wrap = |k: i64, n: usize| k.rem_euclid(n as i64) as usize;
    let mut cells = Vec::new();
    let mut has_zero = false;
    let r = s.ceil() as i64 + 1;
    let (kx0, ky0) = (cx.round() as i64, cy.round() as i64);
    for kx in kx0 - r..=kx0 + r {
        for ky in ky0 - r..=ky0 + r {
            let d2 = (kx as f64 - cx).powi(2) + (ky as f64 - cy).powi(2);
            if d2 <= s * s {
                push_cell(&mut cells, &mut has_zero, wrap(kx, nwx), wrap(ky, nwy), nwy);
            }
        }
    }
    if cells.is_empty() && !has_zero {
        push_cell(
            &mut cells,
            &mut has_zero,
            wrap(kx0, nwx),
            wrap(ky0, nwy),
            nwy,
        );
    }
    (cells, has_zero)
}

fn push_cell(cells: &mut Vec<usize>, has_zero: &mut bool, kx: usize, ky: usize, nwy: usize) {
    if kx == 0 && ky == 0 {
        *has_zero = true;
    } else {
        cells.push(kx * nwy + ky);
    }
}

/// `|Σ_{n<N} e^{−i u n d}|² = sin²(N u d/2)/sin²(u d/2)` (N² at u d ∈ 2πℤ).
fn dirichlet2(u: f64, n: usize, d: f64) -> f64 {
    let half = 0.5 * u * d;
    let den = half.sin();
    if den.abs() < 1e-12 {
        return (n * n) as f64;
    }
    ((n as f64 * half).sin() / den).powi(2)
}

/// Modulation, 2D DFT and the disk sums of one window at phase scale `q = 2k hz`.
fn window_sums(
    field: &Heightfield,
    w: &Window,
    q: f64,
    plans: &Plans,
    targets: &[Target],
    buf: &mut [Complex64],
    tbuf: &mut [Complex64],
) -> WindowSums {
    let (nwx, nwy) = (plans.nwx, plans.nwy);
    let nx = field.nx();
    let z = field.z();
    // m = e^{−i q z} (Eq. 3.23); rows along x.
    let fill = |(jj, row): (usize, &mut [Complex64])| {
        let src = &z[(w.j0 + jj) * nx + w.i0..(w.j0 + jj) * nx + w.i0 + nwx];
        for (b, &h) in row.iter_mut().zip(src) {
            let (s, c) = (q * h).sin_cos();
            *b = Complex64::new(c, -s);
        }
    };
    if plans.inner_parallel {
        buf.par_chunks_mut(nwx).enumerate().for_each(fill);
    } else {
        buf.chunks_mut(nwx).enumerate().for_each(fill);
    }
    let f0: Complex64 = buf.iter().sum();
    // Rows (x), transpose, columns (y): the spectrum stays transposed, `tbuf[kx·nwy + ky]`.
    batched(&plans.fx, buf, nwx, plans.inner_parallel);
    transpose(buf, tbuf, nwx, nwy, plans.inner_parallel);
    batched(&plans.fy, tbuf, nwy, plans.inner_parallel);
    let sums = targets
        .iter()
        .map(|t| t.cells.iter().map(|&c| tbuf[c].norm_sqr()).sum())
        .collect();
    WindowSums { f0, sums }
}

/// Every length-`n` row of `buf` through `fft`, in one call per thread.
fn batched(fft: &Arc<dyn Fft<f64>>, buf: &mut [Complex64], n: usize, parallel: bool) {
    let scratch_len = fft.get_inplace_scratch_len();
    if parallel {
        let rows = buf.len() / n;
        let per = rows.div_ceil(rayon::current_num_threads().max(1)).max(1);
        buf.par_chunks_mut(per * n).for_each(|chunk| {
            let mut scratch = vec![Complex64::new(0.0, 0.0); scratch_len];
            fft.process_with_scratch(chunk, &mut scratch);
        });
    } else {
        let mut scratch = vec![Complex64::new(0.0, 0.0); scratch_len];
        fft.process_with_scratch(buf, &mut scratch);
    }
}

/// `a` (`ny` rows of `nx`) into `out` (`nx` rows of `ny`), in cache-sized tiles.
fn transpose(a: &[Complex64], out: &mut [Complex64], nx: usize, ny: usize, parallel: bool) {
    const TILE: usize = 32;
    let body = |(tile, chunk): (usize, &mut [Complex64])| {
        let i0 = tile * TILE;
        let rows = chunk.len() / ny;
        for j0 in (0..ny).step_by(TILE) {
            for di in 0..rows {
                let col = i0 + di;
                for j in j0..(j0 + TILE).min(ny) {
                    chunk[di * ny + j] = a[j * nx + col];
                }
            }
        }
    };
    if parallel {
        out.par_chunks_mut(ny * TILE).enumerate().for_each(body);
    } else {
        out.chunks_mut(ny * TILE).enumerate().for_each(body);
    }
}

/// Largest `|Δz|` (um) between x and y neighbours inside one map's used windows, the count of
/// those steps above `π/(2q)` (a phase step above π/2) and the count of steps.
fn phase_sampling(
    f: &Heightfield,
    windows: &[Window],
    plans: &Plans,
    q: f64,
) -> (f64, usize, usize) {
    let (nwx, nwy) = (plans.nwx, plans.nwy);
    let thr = FRAC_PI_2 / q;
    let (nx, z) = (f.nx(), f.z());
    windows
        .par_iter()
        .map(|w| {
            let (mut max, mut above, mut steps) = (0.0f64, 0usize, 0usize);
            for j in w.j0..w.j0 + nwy {
                for i in w.i0..w.i0 + nwx {
                    let h = z[j * nx + i];
                    let mut step = |d: f64| {
                        let d = d.abs();
                        max = max.max(d);
                        above += usize::from(d > thr);
                        steps += 1;
                    };
                    if i + 1 < w.i0 + nwx {
                        step(z[j * nx + i + 1] - h);
                    }
                    if j + 1 < w.j0 + nwy {
                        step(z[(j + 1) * nx + i] - h);
                    }
                }
            }
            (max, above, steps)
        })
        .reduce(|| (0.0, 0, 0), |a, b| (a.0.max(b.0), a.1 + b.1, a.2 + b.2))
}

fn phase_warnings(hz: &[Kirchhoff2dHz], warnings: &mut Vec<String>) {
    if let Some(worst) = hz
        .iter()
        .filter(|h| h.max_phase_step > FRAC_PI_2)
        .max_by(|a, b| a.max_phase_step.total_cmp(&b.max_phase_step))
    {
        warnings.push(format!(
            "phase sampling: at hz = {:.4} the phase 2k hz z steps by up to {:.3} rad between neighbouring map points ({:.3} % of steps above π/2); the map is too coarse for the Kirchhoff integral there",
            worst.hz,
            worst.max_phase_step,
            100.0 * worst.fraction_above_half_pi
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::Method;
    use crate::physics::fresnel;
    use crate::physics::synth::{Acf, RandomSurface, random_surface};
    use num_complex::Complex64 as C;

    fn request(theta_l_deg: &[f64], azimuths_deg: &[f64]) -> PredictRequest {
        PredictRequest {
            method: Method::default(),
            theta_v: 24.6_f64.to_radians(),
            theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
            wavelength: 0.5,
            index: C::new(0.8126, 6.0481),
            azimuths: azimuths_deg.iter().map(|d| d.to_radians()).collect(),
            interpolation: Default::default(),
            accuracy: Default::default(),
            microfacet: Default::default(),
        }
    }

    /// Brute force of the same estimator, written from Eq. 3.22–3.24 directly: for every
    /// window and every DFT cell `u_k` of the disk, `|dx dy Σ_x (e^{−2ik h·[x, z(x)]} − M̄
    /// e^{−i u_k·x})|²/(Wx Wy)` as a direct double sum (no FFT), with `h_z` the hz of the angle
    /// and the disk enumerated over all signed cells; the coherent part from the direct sum
    /// `Σ_x e^{−i u·x}` at the exact u; Eq. 4.6 written out.
    fn brute_force(
        f: &Heightfield,
        nw: usize,
        req: &PredictRequest,
        s: f64,
    ) -> Vec<Vec<(f64, f64, f64)>> {
        let k = TAU / req.wavelength;
        let (dx, dy) = (f.dx(), f.dy());
        let corners: Vec<(usize, usize)> = (0..f.ny() / nw)
            .flat_map(|b| (0..f.nx() / nw).map(move |a| (a * nw, b * nw)))
            .collect();
        let mut out = Vec::new();
        for &phi in &req.azimuths {
            let mut row = Vec::new();
            for &tl in &req.theta_l {
                let g = InPlane::new(req.theta_v, tl);
                let hz = g.half.hz;
                let u = on_sample(2.0 * k * g.half.hxy[0], phi);
                let cell = TAU / (nw as f64 * dx);
                let n = nw as i64;
                let mut cells = Vec::new();
                for kx in -n / 2..(n + 1) / 2 {
                    for ky in -n / 2..(n + 1) / 2 {
                        let uk = [kx as f64 * cell, ky as f64 * TAU / (nw as f64 * dy)];
                        // Nearest periodic image of the cell to u.
                        let (ix, iy) = (
                            kx as f64 + ((u[0] / cell - kx as f64) / n as f64).round() * n as f64,
                            ky as f64
                                + ((u[1] * nw as f64 * dy / TAU - ky as f64) / n as f64).round()
                                    * n as f64,
                        );
                        let d2 =
                            (ix - u[0] / cell).powi(2) + (iy - u[1] * nw as f64 * dy / TAU).powi(2);
                        if d2 <= s * s {
                            cells.push(uk);
                        }
                    }
                }
                let m_at = |x: f64, y: f64, z: f64, uk: [f64; 2]| {
                    // e^{−2ik h·[x, z]} with h_xy = u_k/2k: the cell's frequency, the angle's hz.
                    C::from_polar(1.0, -(uk[0] * x + uk[1] * y + 2.0 * k * hz * z))
                };
                let mut mean = C::new(0.0, 0.0);
                let mut window_means = Vec::new();
                for &(i0, j0) in &corners {
                    let mut sm = C::new(0.0, 0.0);
                    for j in j0..j0 + nw {
                        for i in i0..i0 + nw {
                            sm += m_at(0.0, 0.0, f.at(i, j).unwrap(), [0.0, 0.0]);
                        }
                    }
                    window_means.push(sm / (nw * nw) as f64);
                    mean += sm;
                }
                let mean = mean / (corners.len() * nw * nw) as f64;
                let mut diffuse = 0.0;
                for &(i0, j0) in &corners {
                    let mut acc = 0.0;
                    for &uk in &cells {
                        let mut sum = C::new(0.0, 0.0);
                        for j in j0..j0 + nw {
                            for i in i0..i0 + nw {
                                let (x, y) = ((i - i0) as f64 * dx, (j - j0) as f64 * dy);
                                sum += m_at(x, y, f.at(i, j).unwrap(), uk)
                                    - mean * C::from_polar(1.0, -(uk[0] * x + uk[1] * y));
                            }
                        }
                        acc += (sum * dx * dy).norm_sqr() / (nw as f64 * dx * nw as f64 * dy);
                    }
                    diffuse += acc / cells.len() as f64;
                }
                diffuse /= corners.len() as f64;
                let nwin = corners.len() as f64;
                let s2 = window_means
                    .iter()
                    .map(|m| (m - mean).norm_sqr())
                    .sum::<f64>()
                    / (nwin - 1.0);
                let c = (mean.norm_sqr() - s2 / nwin).max(0.0);
                let mut d = C::new(0.0, 0.0);
                for j in 0..nw {
                    for i in 0..nw {
                        d += C::from_polar(1.0, -(u[0] * i as f64 * dx + u[1] * j as f64 * dy));
                    }
                }
                let coherent = c * (d * dx * dy).norm_sqr() / (nw as f64 * dx * nw as f64 * dy);
                let factor = ((1.0 + tl.cos() * req.theta_v.cos() + tl.sin() * req.theta_v.sin())
                    / hz)
                    .powi(2)
                    * fresnel::unpolarised(tl.cos(), req.index);
                row.push((
                    factor * diffuse,
                    factor * coherent,
                    factor * (diffuse + coherent),
                ));
            }
            out.push(row);
        }
        out
    }

    #[test]
    fn matches_a_brute_force_direct_sum_of_stams_formula() {
        // Smooth enough that the coherent part matters, rough enough for a diffuse lobe.
        let spec = RandomSurface::isotropic(Acf::Gaussian, 0.03, 0.4);
        let f = random_surface("small", &spec, 24, 24, 0.1, 0.1, 4).unwrap();
        let req = request(&[-24.6, -20.0, -5.0, 10.0], &[0.0, 30.0]);
        let opt = Kirchhoff2dOptions {
            window_um: Some(1.2),
            smoothing_cells: 1.5,
            remove_plane: false,
        };
        let p = kirchhoff2d(std::slice::from_ref(&f), &req, &opt).unwrap();
        assert_eq!(p.report.windows, 4);
        let want = brute_force(&f, 12, &req, 1.5);
        for (ai, curve) in p.curves.iter().enumerate() {
            for (gi, &(d, c, t)) in want[ai].iter().enumerate() {
                for (got, want, what) in [
                    (curve.diffuse[gi], d, "diffuse"),
                    (curve.coherent[gi], c, "coherent"),
                    (curve.intensity[gi], t, "intensity"),
                ] {
                    assert!(
                        (got - want).abs() <= 1e-6 * want.abs().max(1e-300),
                        "azimuth {ai}, angle {gi}, {what}: {got} vs {want}"
                    );
                }
            }
        }
        assert!(p.report.hz.iter().any(|h| h.coherent_fraction > 0.1));
        assert!(p.curves[0].coherent[0] > p.curves[0].diffuse[0]);
    }

    #[test]
    fn masked_windows_are_left_out_and_all_masked_is_refused_with_the_location() {
        let spec = RandomSurface::isotropic(Acf::Gaussian, 0.1, 0.5);
        let full = random_surface("m", &spec, 64, 64, 0.1, 0.1, 2).unwrap();
        let mut z = full.z().to_vec();
        z[5 * 64 + 40] = f64::NAN;
        let holed = Heightfield::new("holed", 64, 64, 0.1, 0.1, z.clone()).unwrap();
        let req = request(&[-24.6, -10.0], &[0.0]);
        let opt = Kirchhoff2dOptions {
            window_um: Some(1.6),
            remove_plane: false,
            ..Default::default()
        };
        let p = kirchhoff2d(std::slice::from_ref(&holed), &req, &opt).unwrap();
        assert_eq!(p.report.windows, 15);
        assert_eq!(p.report.maps[0].windows_masked, 1);
        assert!(
            p.report
                .warnings
                .iter()
                .any(|w| w.contains("left out 1 of 16"))
        );
        assert!(p.curves[0].intensity.iter().all(|v| v.is_finite()));
        // The masked window does not enter: whatever else it holds, the result is the same.
        for j in 0..16 {
            for i in 32..48 {
                if (i, j) != (40, 5) {
                    z[j * 64 + i] = 5.0 * ((i * 7 + j * 3) as f64).sin();
                }
            }
        }
        let other = Heightfield::new("o", 64, 64, 0.1, 0.1, z).unwrap();
        let q = kirchhoff2d(&[other], &req, &opt).unwrap();
        assert_eq!(q.curves, p.curves);
        // One point missing in every window: refused, saying how many and where.
        let mut z = full.z().to_vec();
        for b in 0..4 {
            for a in 0..4 {
                z[(b * 16 + 3) * 64 + a * 16 + 3] = f64::NAN;
            }
        }
        let all = Heightfield::new("all", 64, 64, 0.1, 0.1, z).unwrap();
        let err = kirchhoff2d(&[all], &req, &opt).unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, Kirchhoff2dError::NoCompleteWindow { .. }));
        assert!(
            text.contains("16 missing point(s)") && text.contains("(3, 3)"),
            "{text}"
        );
    }

    #[test]
    fn a_flat_mirror_is_all_coherent_and_bad_options_are_refused() {
        let f = Heightfield::new("flat", 32, 32, 0.1, 0.1, vec![0.3; 1024]).unwrap();
        let req = request(&[-24.6, -15.0], &[0.0]);
        let p = kirchhoff2d(std::slice::from_ref(&f), &req, &Default::default()).unwrap();
        assert_eq!(p.report.window_points, [8, 8]);
        let g = InPlane::new(req.theta_v, req.theta_l[0]);
        let want = reflectance(&g, req.index, 0.8 * 0.8);
        let c = &p.curves[0];
        assert!(
            (c.coherent[0] / want - 1.0).abs() < 1e-9,
            "{} vs {want}",
            c.coherent[0]
        );
        assert!(c.diffuse.iter().all(|d| d.abs() < 1e-12 * want));
        assert!((p.report.hz[0].coherent_fraction - 1.0).abs() < 1e-12);
        for opt in [
            Kirchhoff2dOptions {
                window_um: Some(0.5),
                ..Default::default()
            },
            Kirchhoff2dOptions {
                window_um: Some(10.0),
                ..Default::default()
            },
            Kirchhoff2dOptions {
                smoothing_cells: f64::NAN,
                ..Default::default()
            },
        ] {
            assert!(matches!(
                kirchhoff2d(std::slice::from_ref(&f), &req, &opt),
                Err(Kirchhoff2dError::BadOption { .. })
            ));
        }
        let other = Heightfield::new("g", 32, 32, 0.2, 0.1, vec![0.0; 1024]).unwrap();
        assert!(matches!(
            kirchhoff2d(&[f.clone(), other], &req, &Default::default()),
            Err(Kirchhoff2dError::MixedSpacing { .. })
        ));
        // 1 um spacing cannot resolve 2k h_x at θl = −80°.
        let coarse = Heightfield::new("c", 64, 64, 1.0, 1.0, vec![0.0; 4096]).unwrap();
        let p = kirchhoff2d(
            &[coarse],
            &request(&[-80.0, -24.6], &[0.0]),
            &Default::default(),
        )
        .unwrap();
        assert_eq!(p.theta_l.len(), 1);
        assert!(p.report.warnings.iter().any(|w| w.contains("Nyquist")));
    }

    #[test]
    fn gaussian_surfaces_agree_with_the_windowed_beckmann_series() {
        // σ = 0.1 um, T = 1.5 um: g ≈ 5.6 at specular, c ≈ e^{−g}. Four 1024² maps over
        // 81.92 um, 20.48-um windows: 64 windows; a disk of 3 cells averages ~28 cells, so the
        // estimate scatters by ~1/√(64·28) ≈ 2.4 % per angle, which the reported standard
        // error shows.
        let (sigma, t) = (0.1, 1.5);
        let spec = RandomSurface::isotropic(Acf::Gaussian, sigma, t);
        let (n, d) = (1024, 0.08);
        let maps: Vec<Heightfield> = (0..2)
            .flat_map(|seed| {
                let [a, b] =
                    crate::physics::synth::random_surfaces(&spec, n, n, d, d, 40 + seed).unwrap();
                [a, b].map(|z| Heightfield::new("g", n, n, d, d, z).unwrap())
            })
            .collect();
        // 2° steps across the whole lobe, so its area and width can be read off the curve.
        let deg: Vec<f64> = (0..36).map(|i| -56.0 + 2.0 * i as f64).collect();
        let req = request(&deg, &[0.0]);
        let opt = Kirchhoff2dOptions {
            window_um: Some(20.48),
            smoothing_cells: 3.0,
            remove_plane: false,
        };
        let p = kirchhoff2d(&maps, &req, &opt).unwrap();
        assert_eq!(p.report.windows, 64);
        let k = TAU / req.wavelength;
        let w = 20.48;
        let truth: Vec<f64> = p
            .theta_l
            .iter()
            .map(|&tl| {
                let g = InPlane::new(req.theta_v, tl);
                let gg = crate::physics::truth::roughness_g(sigma, g.half.hz, req.wavelength);
                let u = g.frequency(k);
                let diffuse = crate::physics::truth::gaussian_mpsd_2d_windowed(gg, t, w, w, u, 0.0);
                let coherent = (-gg).exp() * dirichlet2(u, 256, d) * d * d;
                reflectance(&g, req.index, diffuse + coherent)
            })
            .collect();
        let got = &p.curves[0].intensity;
        let std = p.curves[0].intensity_std.as_ref().unwrap();
        let peak = truth.iter().cloned().fold(0.0, f64::max);
        let rms = (got
            .iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            / truth.len() as f64)
            .sqrt();
        let mean_rel_std = std.iter().zip(got).map(|(s, v)| s / v).sum::<f64>() / std.len() as f64;
        eprintln!(
            "kirchhoff2d vs Beckmann series: NRMSE {:.4}, mean relative standard error {:.4}",
            rms / peak,
            mean_rel_std
        );
        assert!(rms / peak <= 0.03, "NRMSE {}", rms / peak);
        // The error estimate is of the size of the actual error.
        assert!(
            mean_rel_std > 0.005 && mean_rel_std < 0.06,
            "{mean_rel_std}"
        );
        // The specular peak is where the series has it.
        let imax = |v: &[f64]| (0..v.len()).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap();
        assert_eq!(imax(got), imax(&truth));
        // Sum rule over the sweep: the lobe's area (trapezoid in θl) carries the energy the
        // series gives it, within its standard error.
        let area = |v: &[f64]| {
            p.theta_l
                .windows(2)
                .zip(v.windows(2))
                .map(|(t, y)| (t[1] - t[0]) * (y[0] + y[1]) / 2.0)
                .sum::<f64>()
        };
        let area_ratio = area(got) / area(&truth);
        // Width: the lobe's RMS angular width about its centroid (second moment in θl), an
        // integral like the area, so it does not hang on one sample or the coherent spike.
        let rms_width = |v: &[f64]| {
            let a = area(v);
            let moment = |f: &dyn Fn(f64) -> f64| {
                p.theta_l
                    .windows(2)
                    .zip(v.windows(2))
                    .map(|(t, y)| (t[1] - t[0]) * (f(t[0]) * y[0] + f(t[1]) * y[1]) / 2.0)
                    .sum::<f64>()
                    / a
            };
            let c = moment(&|t| t);
            moment(&|t| (t - c) * (t - c)).sqrt()
        };
        let width_ratio = rms_width(got) / rms_width(&truth);
        // The area's standard error if the per-angle errors were fully correlated (an upper
        // bound): Σ std·Δθ over the area.
        let area_se = area(std) / area(got);
        eprintln!(
            "lobe area ratio {area_ratio:.4} (standard error at most {area_se:.4}), RMS width ratio {width_ratio:.4} (series RMS width {:.2}°)",
            rms_width(&truth).to_degrees()
        );
        // Within twice that bound: a lost or doubled factor, a wrong Jacobian or a missing
        // coherent term moves the area by far more.
        assert!(
            (area_ratio - 1.0).abs() <= 2.0 * area_se,
            "area ratio {area_ratio}, standard error at most {area_se}"
        );
        assert!(area_se < 0.04, "{area_se}");
        assert!(
            (width_ratio - 1.0).abs() <= 0.05,
            "RMS width ratio {width_ratio}"
        );
    }

    /// The leave-out tests' surface: anisotropic Gaussian, σ = 0.05 um, T = 0.4 × 0.6 um.
    fn small_spec() -> RandomSurface {
        RandomSurface {
            acf: Acf::Gaussian,
            sigma: 0.05,
            tx: 0.4,
            ty: 0.6,
            angle: 0.0,
        }
    }

    /// `n` anisotropic Gaussian maps of 48 × 48 points at 0.1 um (seeds from `seed`), map
    /// `holed` with one missing point at flat index `at`: the leave-out tests' surfaces.
    fn small_maps_with_a_hole(n: usize, seed: u64, holed: usize, at: usize) -> Vec<Heightfield> {
        let spec = small_spec();
        let mut maps: Vec<Heightfield> = (0..n)
            .map(|i| {
                random_surface(&format!("m{i}"), &spec, 48, 48, 0.1, 0.1, seed + i as u64).unwrap()
            })
            .collect();
        let mut z = maps[holed].z().to_vec();
        z[at] = f64::NAN;
        maps[holed] = Heightfield::new(format!("m{holed}"), 48, 48, 0.1, 0.1, z).unwrap();
        maps
    }

    /// Three angles with exact specular, two azimuths, 1.6-um windows.
    fn small_request() -> (PredictRequest, Kirchhoff2dOptions) {
        (
            request(&[-40.0, -24.6, -10.0], &[0.0, 90.0]),
            Kirchhoff2dOptions {
                window_um: Some(1.6),
                ..Default::default()
            },
        )
    }

    #[test]
    fn leaving_a_map_out_gives_what_the_other_maps_alone_give() {
        // The jackknife's delete-one curves reuse the per-window transforms of the full run;
        // the slow reference is a fresh `kirchhoff2d` on the other maps only (its own planes,
        // windows, mean field and coherent part). One map has a missing point, so a masked
        // window is in play; angles include exact specular (the zero cell and the coherent
        // part) and two azimuths.
        let maps = small_maps_with_a_hole(3, 40, 1, 5 * 48 + 30);
        let (req, opt) = small_request();
        let loo = kirchhoff2d_leave_one_map_out(&maps, &req, &opt).unwrap();
        let plain = kirchhoff2d(&maps, &req, &opt).unwrap();
        assert_eq!(
            (&loo.full.theta_l, &loo.full.curves),
            (&plain.theta_l, &plain.curves)
        );
        assert_eq!(loo.without.len(), 3);
        let close = |a: &[f64], b: &[f64], what: &str| {
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(b) {
                assert!(
                    (x - y).abs() <= 1e-12 * y.abs().max(1e-300),
                    "{what}: {x} vs {y}"
                );
            }
        };
        for i in 0..3 {
            let others: Vec<Heightfield> = (0..3)
                .filter(|&j| j != i)
                .map(|j| maps[j].clone())
                .collect();
            let fresh = kirchhoff2d(&others, &req, &opt).unwrap();
            assert_eq!(fresh.theta_l, loo.full.theta_l);
            for (a, b) in loo.without[i].iter().zip(&fresh.curves) {
                close(&a.intensity, &b.intensity, "intensity");
                close(&a.diffuse, &b.diffuse, "diffuse");
                close(&a.coherent, &b.coherent, "coherent");
                close(
                    a.intensity_std.as_ref().unwrap(),
                    b.intensity_std.as_ref().unwrap(),
                    "intensity_std",
                );
            }
            // The left-out map changes the estimate (the test is not comparing a copy).
            assert!(loo.without[i][0].intensity != loo.full.curves[0].intensity);
        }
        // One map cannot be left out.
        assert!(matches!(
            kirchhoff2d_leave_one_map_out(&maps[..1], &req, &opt),
            Err(Kirchhoff2dError::BadOption { field: "maps", .. })
        ));
    }

    #[test]
    fn a_stream_of_maps_in_groups_gives_what_the_other_groups_alone_give() {
        // Four maps pushed one at a time in two groups (maps 0–1, 2–3), one with a missing
        // point; the slow reference is a fresh `kirchhoff2d` on all maps, and on the other
        // group's maps alone, each with its own planes, windows, mean field and coherent part.
        let maps = small_maps_with_a_hole(4, 60, 2, 40 * 48 + 3);
        let (req, opt) = small_request();
        let mut stream = Kirchhoff2dStream::new(&req, &opt, &maps[0]).unwrap();
        for (i, m) in maps.iter().enumerate() {
            stream.push(m.clone(), i / 2).unwrap();
        }
        let (full, without) = stream.finish_groups(2).unwrap();
        let plain = kirchhoff2d(&maps, &req, &opt).unwrap();
        assert_eq!(
            (&full.theta_l, &full.curves),
            (&plain.theta_l, &plain.curves)
        );
        assert_eq!(full.report.hz, plain.report.hz);
        assert_eq!(full.report.maps, plain.report.maps);
        assert_eq!(full.report.warnings, plain.report.warnings);
        assert_eq!(without.len(), 2);
        for (g, left_out) in without.iter().enumerate() {
            let others: Vec<Heightfield> = maps
                .iter()
                .enumerate()
                .filter(|(i, _)| i / 2 != g)
                .map(|(_, m)| m.clone())
                .collect();
            let fresh = kirchhoff2d(&others, &req, &opt).unwrap();
            for (a, b) in left_out.iter().zip(&fresh.curves) {
                for (x, y) in [
                    (&a.intensity, &b.intensity),
                    (&a.diffuse, &b.diffuse),
                    (&a.coherent, &b.coherent),
                    (
                        a.intensity_std.as_ref().unwrap(),
                        b.intensity_std.as_ref().unwrap(),
                    ),
                ] {
                    assert_eq!(x.len(), y.len());
                    for (x, y) in x.iter().zip(y) {
                        assert!((x - y).abs() <= 1e-12 * y.abs().max(1e-300), "{x} vs {y}");
                    }
                }
            }
            assert!(without[g][0].intensity != full.curves[0].intensity);
        }
        // A map of another spacing is refused by name; one group cannot be left out.
        let mut stream = Kirchhoff2dStream::new(&req, &opt, &maps[0]).unwrap();
        let odd = random_surface("odd", &small_spec(), 48, 48, 0.2, 0.1, 9).unwrap();
        let e = stream.push(odd, 1).unwrap_err();
        assert!(matches!(e, Kirchhoff2dError::MixedSpacing { ref other, .. } if other == "odd"));
        stream.push(maps[0].clone(), 0).unwrap();
        assert!(matches!(
            stream.finish_groups(2),
            Err(Kirchhoff2dError::BadOption { field: "maps", .. })
        ));
    }
}
