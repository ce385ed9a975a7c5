//! The full BRDF for arbitrary light and view directions by the MACF route (thesis §3.2.5,
//! Eq. 3.29, with the MPSD of ch. 8).
//!
//! [`brdf`] takes [`ProfileSet`]s and a [`BrdfRequest`] (pairs of directions, one or more
//! wavelength channels) and returns a [`Brdf`]:
//!
//! 1. *Geometry*: per (pair, channel) `l`, `v` (polar angle θ from the normal, azimuth φ
//!    from the sample's x axis), `h = (l + v)/2`, `q = 2k hz` and the sample-frame frequency
//!    `u = 2k h_xy`. Everything is validated before any work: angles must be finite with
//!    |θ| < 90° (a negative θ is the azimuth φ + 180°), wavelengths positive, the table at most
//!    [`MAX_VALUES`] entries.
//! 2. *MACF per q*: the MACF depends on hz and λ only through q, so the distinct q of all
//!    channels are processed together, in chunks that bound memory, by the stages of
//!    [`super::predict`] (Chebyshev sampling in q, pooled slices, plateau, bandlimit, the
//!    circumferential [`Interpolation`]).
//! 3. *P̄ only where needed*: per (q, direction of u modulo π) one projection of the 2D MACF
//!    and its 1D transform at the signed |u| (Eq. 8.21), the slice of the 2D MPSD along the
//!    directions of u that occur, never a full 2D grid; plus the coherent window term.
//! 4. *BRDF*: `f = k² (1 + l·v)² F P̄(u) / (16π² hz² cos θl cos θv)`, sr⁻¹ (Eq. 3.29 with
//!    Stam's Eq. 3.28; `P̄` per unit area, so `f` is dimensionless per steradian). `F` is the
//!    unpolarised Fresnel reflectance at the local incidence angle `cos θ = |h|` (the facet
//!    that reflects l into v has normal h/|h|), which keeps `f(l, v) = f(v, l)`, or, with
//!    [`FresnelAngle::MeanNormal`], at θl as in Eq. 4.6, which makes `f · 16π² cos θl cos θv
//!    / k²` exactly the in-plane `Φ` of [`super::predict()`].
//!
//! Lengths in um, angles in rad, BRDF in sr⁻¹.

use super::ProfileSet;
use super::fresnel;
use super::geometry::{HalfVector, direction, dot};
use super::macf::Interpolation;
use super::predict::accuracy::{Bandlimit, DEFAULT_HZ_TOLERANCE};
use super::predict::angles::Geometry;
use super::predict::anisotropy::{InterpolationReport, interpolation_report};
use super::predict::evaluate::Projection;
use super::predict::report::format_number;
use super::predict::sampling::{MpsdSampling, SamplingOptions, block_layout, set_spectra};
use super::predict::slices::{self, CutRule, Pooled, group_by_azimuth};
use super::predict::{HZ_MIN, NoProgress, PhysicsError};
use super::truth::sinc;
use num_complex::Complex64;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::time::Instant;
use thiserror::Error;

/// Most (direction pair × channel) values one request may ask for: 4 million values take
/// ~100 MB as results, and each needs its share of projections.
pub const MAX_VALUES: usize = 4_000_000;

/// Memory budget (bytes) for the per-q spectra and MACFs held at once; q values are
/// processed in chunks that fit.
const CHUNK_BYTES: usize = 256 << 20;

/// Directions of u closer than this (rad) share a projection.
const DIRECTION_TOLERANCE: f64 = 1e-9;

/// At which angle the Fresnel reflectance is taken.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FresnelAngle {
    /// The local incidence angle on the facet h/|h|, `cos θ = |h|`: reciprocal.
    #[default]
    Half,
    /// The angle between l and the mean normal (Eq. 4.6, as `gonio predict`).
    MeanNormal,
}

/// One light–view pair, rad: polar angles from the normal, azimuths from the sample x axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pair {
    pub theta_l: f64,
    pub phi_l: f64,
    pub theta_v: f64,
    pub phi_v: f64,
}

/// One output channel: a wavelength (um) and the complex index there.
#[derive(Clone, Debug, PartialEq)]
pub struct Channel {
    /// Column label, e.g. "r" or "0.55um".
    pub label: String,
    pub wavelength: f64,
    pub index: Complex64,
}

/// What to evaluate.
#[derive(Clone, Debug, PartialEq)]
pub struct BrdfRequest {
    pub pairs: Vec<Pair>,
    pub channels: Vec<Channel>,
    pub interpolation: Interpolation,
    pub fresnel: FresnelAngle,
}

/// One BRDF value, sr⁻¹: `total = diffuse + coherent`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct BrdfValue {
    pub total: f64,
    pub diffuse: f64,
    pub coherent: f64,
}

/// Why a BRDF cannot be computed.
#[derive(Debug, Error)]
pub enum BrdfError {
    #[error("invalid BRDF request: {field} {why}")]
    BadRequest { field: &'static str, why: String },
    #[error(
        "BRDF table too large: {pairs} direction pair(s) × {channels} channel(s) = {values} values, at most {max}; use a coarser grid, fewer directions or fewer channels"
    )]
    TooLarge {
        pairs: usize,
        channels: usize,
        values: usize,
        max: usize,
    },
    #[error(
        "scan window too short for the surface: along azimuth {azimuth_deg}° at hz = {hz:.4}, λ = {wavelength} um the MACF still decays at half the scan length ({half_window_um:.3} um); longer scans are needed"
    )]
    WindowTooShort {
        azimuth_deg: f64,
        hz: f64,
        wavelength: f64,
        half_window_um: f64,
    },
    #[error(transparent)]
    Physics(#[from] PhysicsError),
}

/// The result of [`brdf`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Brdf {
    /// `[pair * channels + channel]`, in request order.
    pub values: Vec<BrdfValue>,
    pub channels: usize,
    pub report: BrdfReport,
}

impl Brdf {
    /// The value of pair `p`, channel `c`.
    pub fn get(&self, p: usize, c: usize) -> BrdfValue {
        self.values[p * self.channels + c]
    }
}

/// Machine-readable account of a BRDF evaluation.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BrdfReport {
    pub fresnel: FresnelAngle,
    /// Side W of the Kirchhoff window (the longest scan), um.
    pub window_um: f64,
    pub channels: Vec<ChannelReport>,
    pub pairs: usize,
    /// Distinct q = 2k hz evaluated (over all channels): the MACFs built.
    pub q_values: usize,
    /// Distinct (q, direction of u) slices of the 2D MPSD evaluated: the projections built.
    pub projections: usize,
    pub interpolation: InterpolationReport,
    /// One per chunk of q values.
    pub mpsd_sampling: Vec<MpsdSampling>,
    pub warnings: Vec<String>,
    pub timings: BrdfTimings,
}

/// A channel as evaluated.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ChannelReport {
    pub label: String,
    pub wavelength_um: f64,
    /// [n, κ].
    pub index: [f64; 2],
}

/// Wall time per stage, seconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BrdfTimings {
    pub macf_s: f64,
    pub evaluate_s: f64,
    pub total_s: f64,
}

/// Checks every angle, channel and the table size of a request (what [`brdf`] does first),
/// so a caller can refuse a bad request before reading any input.
pub fn validate_request(req: &BrdfRequest) -> Result<(), BrdfError> {
    validate(req)
}

fn validate(req: &BrdfRequest) -> Result<(), BrdfError> {
    let bad = |field, why: String| Err(BrdfError::BadRequest { field, why });
    if req.pairs.is_empty() {
        return bad(
            "pairs",
            "is empty (give at least one light and view direction)".into(),
        );
    }
    if req.channels.is_empty() {
        return bad("channels", "is empty (give at least one wavelength)".into());
    }
    let values = req.pairs.len().saturating_mul(req.channels.len());
    if values > MAX_VALUES {
        return Err(BrdfError::TooLarge {
            pairs: req.pairs.len(),
            channels: req.channels.len(),
            values,
            max: MAX_VALUES,
        });
    }
    for c in &req.channels {
        if !(c.wavelength.is_finite() && c.wavelength > 0.0) {
            return bad(
                "wavelength",
                format!(
                    "of channel {:?} must be a positive number of um, got {}",
                    c.label, c.wavelength
                ),
            );
        }
        let m = c.index;
        if !(m.re.is_finite() && m.im.is_finite() && m.re > 0.0 && m.im >= 0.0) {
            return bad(
                "index",
                format!(
                    "of channel {:?} must be n + iκ with n > 0, κ ≥ 0, got {m}",
                    c.label
                ),
            );
        }
    }
    for (i, p) in req.pairs.iter().enumerate() {
        for (field, theta) in [("theta_l", p.theta_l), ("theta_v", p.theta_v)] {
            if !theta.is_finite() {
                return bad(field, format!("of pair {i} is {theta}"));
            }
            if theta.abs() >= FRAC_PI_2 {
                return bad(
                    field,
                    format!(
                        "of pair {i} is {}°: at or below the horizon (|θ| must be < 90°)",
                        format_number(theta.to_degrees())
                    ),
                );
            }
        }
        for (field, phi) in [("phi_l", p.phi_l), ("phi_v", p.phi_v)] {
            if !phi.is_finite() {
                return bad(field, format!("of pair {i} is {phi}"));
            }
        }
    }
    Ok(())
}

/// One (pair, channel) after the geometry stage.
struct Point {
    /// Index into the distinct q values; `None` when hz < HZ_MIN (value 0, warned).
    q: Option<usize>,
    /// Direction key of u (index into the projections of that q) and the signed |u|.
    slice: usize,
    u_signed: f64,
    u: [f64; 2],
    /// `k² (1 + l·v)² F / (16π² hz² cos θl cos θv)`: BRDF per unit P̄, 1/(um² sr).
    factor: f64,
}

/// Evaluates the BRDF of the surface the profile sets sample (module docs for the flow).
pub fn brdf(sets: &[ProfileSet], req: &BrdfRequest) -> Result<Brdf, BrdfError> {
    brdf_with(sets, req, true)
}

fn brdf_with(
    sets: &[ProfileSet],
    req: &BrdfRequest,
    allow_interpolation: bool,
) -> Result<Brdf, BrdfError> {
    let t_start = Instant::now();
    validate(req)?;
    if sets.is_empty() {
        return Err(PhysicsError::NoProfiles.into());
    }
    let groups = group_by_azimuth(sets)?;
    let window = sets.iter().map(ProfileSet::scan_length).fold(0.0, f64::max);
    let mut warnings = Vec::new();
    // Reference wavenumber: the q of every channel is handed to the hz-based stages as
    // hz_eff = q / (2 k0).
    let k0 = TAU / req.channels[0].wavelength;

    // 1. Geometry of every (pair, channel): q, u, and the factor multiplying P̄.
    let mut q_all: Vec<f64> = Vec::new();
    let mut raw = Vec::with_capacity(req.pairs.len() * req.channels.len());
    let mut grazing = 0usize;
    for p in &req.pairs {
        let l = direction(p.theta_l, p.phi_l);
        let v = direction(p.theta_v, p.phi_v);
        let h = HalfVector::new(l, v);
        let cos_l = l[2];
        let cos_v = v[2];
        let lv = dot(l, v);
        for c in &req.channels {
            let k = TAU / c.wavelength;
            if h.hz < HZ_MIN {
                grazing += 1;
                raw.push(None);
                continue;
            }
            let cos_f = match req.fresnel {
                FresnelAngle::Half => ((1.0 + lv) / 2.0).max(0.0).sqrt(),
                FresnelAngle::MeanNormal => cos_l,
            };
            let factor = k * k * (1.0 + lv).powi(2) * fresnel::unpolarised(cos_f, c.index)
                / (16.0 * PI * PI * h.hz * h.hz * cos_l * cos_v);
            let q = 2.0 * k * h.hz;
            q_all.push(q);
            raw.push(Some((q, h.frequency(k), factor)));
        }
    }
    if grazing > 0 {
        warnings.push(format!(
            "{grazing} value(s) with light and view both so grazing that hz < {HZ_MIN} were set to 0 (the Kirchhoff approximation means nothing there)"
        ));
    }
    q_all.sort_by(f64::total_cmp);
    q_all.dedup();
    if q_all.is_empty() {
        return Err(PhysicsError::NoUsableAngles(warnings.join("; ")).into());
    }
    let q_index = |q: f64| q_all.partition_point(|&x| x < q);

    // Projection keys: per q, the distinct directions of u modulo π.
    let mut directions: Vec<Vec<f64>> = vec![Vec::new(); q_all.len()];
    let mut keyed: HashMap<(usize, u64), usize> = HashMap::new();
    let mut points = Vec::with_capacity(raw.len());
    for r in raw {
        let Some((q, u, factor)) = r else {
            points.push(Point {
                q: None,
                slice: 0,
                u_signed: 0.0,
                u: [0.0, 0.0],
                factor: 0.0,
            });
            continue;
        };
        let qi = q_index(q);
        let norm = (u[0] * u[0] + u[1] * u[1]).sqrt();
        let mut phi = if norm > 0.0 { u[1].atan2(u[0]) } else { 0.0 };
        let mut sign = 1.0;
        if phi < 0.0 {
            phi += PI;
            sign = -1.0;
        }
        if phi >= PI - DIRECTION_TOLERANCE {
            phi = 0.0;
            sign = -sign;
        }
        let key = (qi, (phi / DIRECTION_TOLERANCE).round() as u64);
        let slice = *keyed.entry(key).or_insert_with(|| {
            directions[qi].push(phi);
            directions[qi].len() - 1
        });
        points.push(Point {
            q: Some(qi),
            slice,
            u_signed: sign * norm,
            u,
            factor,
        });
    }
    let projections_total: usize = directions.iter().map(Vec::len).sum();

    // 2.–3. Per chunk of q: spectra, MACF slices, projections, then P̄ of every point.
    let per_q_bytes: usize = sets
        .iter()
        .map(|s| (s.points() / 2 + 2) * 16)
        .sum::<usize>()
        + 4 * (256 + groups.len()) * 2048;
    let chunk = (CHUNK_BYTES / per_q_bytes.max(1)).clamp(1, 4096);
    let mut p_bar = vec![(0.0_f64, 0.0_f64); points.len()];
    // Points by q, so each chunk finds its own.
    let mut by_q: Vec<Vec<usize>> = vec![Vec::new(); q_all.len()];
    for (i, p) in points.iter().enumerate() {
        if let Some(qi) = p.q {
            by_q[qi].push(i);
        }
    }
    // One block per set (no jackknife here), f64 transforms padded twice as in a prediction's
    // defaults; hz interpolated under the prediction's default bound unless told not to.
    let blocks = block_layout(sets, 1);
    let opts = SamplingOptions {
        hz_tolerance: allow_interpolation.then_some(DEFAULT_HZ_TOLERANCE),
        padding: 2.0,
        f32: false,
    };
    let mut samplings = Vec::new();
    let mut interpolation = None;
    let (mut macf_s, mut evaluate_s) = (0.0, 0.0);
    let mut clamped = 0usize;
    let mut most_negative = 0.0_f64;
    for start in (0..q_all.len()).step_by(chunk) {
        let end = (start + chunk).min(q_all.len());
        let t0 = Instant::now();
        let hz_eff: Vec<f64> = q_all[start..end].iter().map(|q| q / (2.0 * k0)).collect();
        let spectra = set_spectra(sets, k0, &hz_eff, &blocks, &opts, &NoProgress);
        let geometry = Geometry {
            angles: Vec::new(),
            hz_values: hz_eff.clone(),
        };
        let r = Pooled::new(&groups, hz_eff.len(), &spectra).macfs(sets, &groups, &spectra, None);
        let macf = slices::macf_slices(
            sets,
            &groups,
            &geometry,
            &r,
            &spectra,
            CutRule::Auto(Bandlimit::Auto),
            1,
            req.interpolation,
        )
        .map_err(|e| match e {
            PhysicsError::WindowTooShort {
                azimuth_deg,
                hz,
                half_window_um,
                ..
            } => BrdfError::WindowTooShort {
                azimuth_deg,
                // Back from hz_eff to a channel's own hz: name the first channel.
                hz,
                wavelength: req.channels[0].wavelength,
                half_window_um,
            },
            other => BrdfError::Physics(other),
        })?;
        if interpolation.is_none() {
            let mut phase_and_notes = Vec::new();
            slices::phase_warnings(&macf.hz_reports, &mut phase_and_notes);
            warnings.extend(phase_and_notes);
            interpolation = Some(interpolation_report(
                req.interpolation,
                &groups,
                &macf.macfs,
            ));
        }
        samplings.push(spectra.sampling.clone());
        macf_s += t0.elapsed().as_secs_f64();

        let t0 = Instant::now();
        let jobs: Vec<(usize, usize)> = (start..end)
            .flat_map(|qi| (0..directions[qi].len()).map(move |d| (qi, d)))
            .collect();
        let built: Vec<Projection> = jobs
            .par_iter()
            .map(|&(qi, d)| Projection::new(&macf.macfs[qi - start], directions[qi][d], window))
            .collect();
        let mut first_of_q = vec![0usize; end - start];
        let mut count = 0;
        for qi in start..end {
            first_of_q[qi - start] = count;
            count += directions[qi].len();
        }
        for qi in start..end {
            let c = macf.coherent[qi - start];
            for &i in &by_q[qi] {
                let p = &points[i];
                let mut diffuse = built[first_of_q[qi - start] + p.slice].transform(p.u_signed);
                if diffuse < 0.0 {
                    clamped += 1;
                    most_negative = most_negative.min(diffuse);
                    diffuse = 0.0;
                }
                let coherent = c
                    * window
                    * window
                    * sinc(p.u[0] * window / 2.0).powi(2)
                    * sinc(p.u[1] * window / 2.0).powi(2);
                p_bar[i] = (diffuse, coherent);
            }
        }
        evaluate_s += t0.elapsed().as_secs_f64();
    }
    if clamped > 0 {
        warnings.push(format!(
            "{clamped} diffuse value(s) came out negative (truncation ringing or noise, most negative P = {most_negative:.3e} um²) and were set to 0"
        ));
    }

    // 4. f = factor · P̄.
    let values = points
        .iter()
        .zip(&p_bar)
        .map(|(p, &(d, c))| {
            let (diffuse, coherent) = (p.factor * d, p.factor * c);
            BrdfValue {
                total: diffuse + coherent,
                diffuse,
                coherent,
            }
        })
        .collect();
    let report = BrdfReport {
        fresnel: req.fresnel,
        window_um: window,
        channels: req
            .channels
            .iter()
            .map(|c| ChannelReport {
                label: c.label.clone(),
                wavelength_um: c.wavelength,
                index: [c.index.re, c.index.im],
            })
            .collect(),
        pairs: req.pairs.len(),
        q_values: q_all.len(),
        projections: projections_total,
        interpolation: interpolation.unwrap_or_default(),
        mpsd_sampling: samplings,
        warnings,
        timings: BrdfTimings {
            macf_s,
            evaluate_s,
            total_s: t_start.elapsed().as_secs_f64(),
        },
    };
    Ok(Brdf {
        values,
        channels: req.channels.len(),
        report,
    })
}

impl Brdf {
    /// Writes the CSV of `gonio brdf`: `theta_l_deg,phi_l_deg,theta_v_deg,phi_v_deg`, then per
    /// channel `brdf_<label>` (sr⁻¹) and, with `components`, `diffuse_<label>,coherent_<label>`.
    pub fn write_csv(
        &self,
        w: &mut impl std::io::Write,
        req: &BrdfRequest,
        components: bool,
    ) -> std::io::Result<()> {
        let mut header = String::from("theta_l_deg,phi_l_deg,theta_v_deg,phi_v_deg");
        for c in &req.channels {
            header.push_str(&format!(",brdf_{}", c.label));
            if components {
                header.push_str(&format!(",diffuse_{0},coherent_{0}", c.label));
            }
        }
        writeln!(w, "{header}")?;
        for (i, p) in req.pairs.iter().enumerate() {
            let mut row = [p.theta_l, p.phi_l, p.theta_v, p.phi_v]
                .map(|a| format_number(a.to_degrees()))
                .join(",");
            for c in 0..self.channels {
                let v = self.get(i, c);
                row.push_str(&format!(",{:.8e}", v.total));
                if components {
                    row.push_str(&format!(",{:.8e},{:.8e}", v.diffuse, v.coherent));
                }
            }
            writeln!(w, "{row}")?;
        }
        Ok(())
    }

    /// Writes the total BRDF as a NumPy `.npy` array (format 1.0, little-endian float64,
    /// C order) of shape `shape` followed by the channel axis; `shape` must multiply out to
    /// the number of pairs (e.g. `[n_θl, n_φl, n_θv, n_φv]` for a grid in that order).
    ///
    /// # Panics
    /// If `shape` does not multiply out to the number of pairs (programmer error).
    pub fn write_npy(&self, w: &mut impl std::io::Write, shape: &[usize]) -> std::io::Result<()> {
        let pairs = self.values.len() / self.channels;
        assert_eq!(
            shape.iter().product::<usize>(),
            pairs,
            "npy shape {shape:?} vs {pairs} pairs"
        );
        let dims: Vec<String> = shape
            .iter()
            .chain(std::iter::once(&self.channels))
            .map(usize::to_string)
            .collect();
        let mut header = format!(
            "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}{}), }}",
            dims.join(", "),
            if dims.len() == 1 { "," } else { "" }
        );
        // Magic (6) + version (2) + length (2) + header, padded with spaces to a multiple of
        // 64 and ended by a newline (the format's alignment rule).
        let unpadded = 10 + header.len() + 1;
        header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
        header.push('\n');
        w.write_all(b"\x93NUMPY\x01\x00")?;
        w.write_all(&(header.len() as u16).to_le_bytes())?;
        w.write_all(header.as_bytes())?;
        for v in &self.values {
            w.write_all(&v.total.to_le_bytes())?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::predict::{Accuracy, HzSampling, Method, PredictRequest, predict_macf};
    use crate::physics::{synth, truth};

    const AL: Complex64 = Complex64::new(0.8126, 6.0481);

    fn deg(d: f64) -> f64 {
        d.to_radians()
    }

    /// Profiles of the Gaussian surface with ACF `σ² exp(−x²/Tx² − y²/Ty²)` along each of
    /// `directions_deg` (a cut along β is the 1D process with `1/T² = cos²β/Tx² + sin²β/Ty²`).
    fn surface(
        sigma: f64,
        (tx, ty): (f64, f64),
        directions_deg: &[f64],
        (lines, points, length): (usize, usize, f64),
        seed: u64,
    ) -> Vec<ProfileSet> {
        let dx = length / points as f64;
        directions_deg
            .iter()
            .enumerate()
            .map(|(i, &d)| {
                let b = deg(d);
                let t = (b.cos().powi(2) / (tx * tx) + b.sin().powi(2) / (ty * ty))
                    .sqrt()
                    .recip();
                let z = synth::gaussian_profiles(sigma, t, lines, points, length, seed + i as u64);
                ProfileSet::new(format!("{d}"), b, "b", dx, &z).unwrap()
            })
            .collect()
    }

    fn request(pairs: Vec<Pair>, fresnel: FresnelAngle) -> BrdfRequest {
        BrdfRequest {
            pairs,
            channels: vec![Channel {
                label: "g".into(),
                wavelength: 0.5,
                index: AL,
            }],
            interpolation: Interpolation::Auto,
            fresnel,
        }
    }

    /// The BRDF by the anisotropic Beckmann series (PHYSICS.md §6) with the same factor:
    /// half-vector Fresnel, the coherent window left out (rough surfaces only).
    fn series(sigma: f64, (tx, ty): (f64, f64), p: &Pair, wavelength: f64) -> f64 {
        let (l, v) = (direction(p.theta_l, p.phi_l), direction(p.theta_v, p.phi_v));
        let h = HalfVector::new(l, v);
        let k = TAU / wavelength;
        let g = truth::roughness_g(sigma, h.hz, wavelength);
        let u = h.frequency(k);
        let pbar = truth::gaussian_mpsd_2d_aniso(g, tx, ty, u[0], u[1]);
        let lv = dot(l, v);
        let f = fresnel::unpolarised(((1.0 + lv) / 2.0).sqrt(), AL);
        k * k * (1.0 + lv).powi(2) * f * pbar / (16.0 * PI * PI * h.hz * h.hz * l[2] * v[2])
    }

    fn out_of_plane_pairs() -> Vec<Pair> {
        let mut pairs = Vec::new();
        for tl in [20.0, 45.0] {
            for pv in [100.0, 135.0, 160.0, 180.0, 200.0, 250.0] {
                for tv in (0..=12).map(|i| 5.0 * i as f64) {
                    pairs.push(Pair {
                        theta_l: deg(tl),
                        phi_l: deg(10.0),
                        theta_v: deg(tv),
                        phi_v: deg(pv),
                    });
                }
            }
        }
        pairs
    }

    fn nrmse(got: &[f64], want: &[f64]) -> f64 {
        let peak = want.iter().cloned().fold(0.0, f64::max);
        let ms = got
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            / want.len() as f64;
        ms.sqrt() / peak
    }

    #[test]
    fn in_plane_with_mean_normal_fresnel_is_the_predicted_flux() {
        // f · 16π² cos θl cos θv / k² with Fresnel at θl is Eq. 4.6's Φ: the same slices of
        // the same MACFs, reached from arbitrary directions instead of the in-plane sweep.
        let sets = surface(0.2, (2.0, 1.0), &[0.0, 90.0], (64, 1024, 20.0), 7);
        let (theta_v, phi) = (deg(24.6), deg(30.0));
        let theta_l: Vec<f64> = (0..=16).map(|i| deg(-60.0 + 5.0 * i as f64)).collect();
        let pred = PredictRequest {
            method: Method::Macf,
            theta_v,
            theta_l: theta_l.clone(),
            wavelength: 0.5,
            index: AL,
            azimuths: vec![phi],
            interpolation: Interpolation::Auto,
            // Per-hz transforms in f64 on the native grid, as brdf_with(.., false) computes.
            accuracy: Accuracy {
                hz: HzSampling::PerHz,
                ..Accuracy::exact()
            },
            microfacet: Default::default(),
        };
        let p = predict_macf(&sets, &pred).unwrap();
        let pairs: Vec<Pair> = theta_l
            .iter()
            .map(|&t| Pair {
                theta_l: t,
                phi_l: phi,
                theta_v,
                phi_v: phi,
            })
            .collect();
        let b = brdf_with(
            &sets,
            &request(pairs.clone(), FresnelAngle::MeanNormal),
            false,
        )
        .unwrap();
        assert_eq!(b.report.interpolation.used, "elliptic");
        let k = TAU / 0.5;
        let peak = p.curves[0].intensity.iter().cloned().fold(0.0, f64::max);
        for (i, pair) in pairs.iter().enumerate() {
            let phi_b =
                b.get(i, 0).total * 16.0 * PI * PI * pair.theta_l.cos() * theta_v.cos() / (k * k);
            let want = p.curves[0].intensity[i];
            assert!(
                (phi_b - want).abs() <= 1e-9 * peak,
                "θl {}: {phi_b} vs {want}",
                pair.theta_l.to_degrees()
            );
        }
    }

    #[test]
    fn swapping_light_and_view_changes_nothing_with_the_half_vector_fresnel() {
        let sets = surface(0.2, (2.0, 1.0), &[0.0, 60.0, 120.0], (64, 1024, 20.0), 8);
        let mut pairs = Vec::new();
        for (tl, pl, tv, pv) in [
            (10.0, 0.0, 40.0, 170.0),
            (35.0, 80.0, 5.0, 300.0),
            (60.0, 200.0, 30.0, 10.0),
            (-20.0, 45.0, 50.0, 45.0),
        ] {
            let p = Pair {
                theta_l: deg(tl),
                phi_l: deg(pl),
                theta_v: deg(tv),
                phi_v: deg(pv),
            };
            pairs.push(p);
            pairs.push(Pair {
                theta_l: p.theta_v,
                phi_l: p.phi_v,
                theta_v: p.theta_l,
                phi_v: p.phi_l,
            });
        }
        let half = brdf(&sets, &request(pairs.clone(), FresnelAngle::Half)).unwrap();
        let mean = brdf(&sets, &request(pairs.clone(), FresnelAngle::MeanNormal)).unwrap();
        for i in (0..pairs.len()).step_by(2) {
            let (a, b) = (half.get(i, 0).total, half.get(i + 1, 0).total);
            assert!(
                a > 0.0 && (a - b).abs() <= 1e-12 * a,
                "pair {i}: {a} vs {b}"
            );
            // Fresnel at θl is not reciprocal: the ratio is F(θl)/F(θv).
            let (c, d) = (mean.get(i, 0).total, mean.get(i + 1, 0).total);
            let ratio = fresnel::unpolarised(pairs[i].theta_l.cos(), AL)
                / fresnel::unpolarised(pairs[i].theta_v.cos(), AL);
            assert!((c / d / ratio - 1.0).abs() < 1e-12, "pair {i}");
        }
    }

    #[test]
    fn out_of_plane_values_follow_the_beckmann_series() {
        // Isotropic (one direction) and 2:1 anisotropic (directions 0°/90°) rough Gaussian
        // surfaces, light and view out of any common plane with the normal.
        let pairs = out_of_plane_pairs();
        for (shape, directions, seed) in [
            ((1.5, 1.5), vec![0.0], 30),
            ((3.0, 1.5), vec![0.0, 90.0], 40),
        ] {
            let sigma = 0.25;
            let sets = surface(sigma, shape, &directions, (256, 2048, 40.0), seed);
            let b = brdf(&sets, &request(pairs.clone(), FresnelAngle::Half)).unwrap();
            let got: Vec<f64> = (0..pairs.len()).map(|i| b.get(i, 0).total).collect();
            let want: Vec<f64> = pairs.iter().map(|p| series(sigma, shape, p, 0.5)).collect();
            let e = nrmse(&got, &want);
            eprintln!(
                "out of plane, T = {shape:?}, directions {directions:?}: NRMSE {e:.4} ({} q values, {} projections)",
                b.report.q_values, b.report.projections
            );
            assert!(e <= 0.05, "NRMSE {e}");
            if directions.len() > 1 {
                let mut lin = request(pairs.clone(), FresnelAngle::Half);
                lin.interpolation = Interpolation::Linear;
                let l = brdf(&sets, &lin).unwrap();
                let got: Vec<f64> = (0..pairs.len()).map(|i| l.get(i, 0).total).collect();
                let e_lin = nrmse(&got, &want);
                eprintln!("  linear interpolation: NRMSE {e_lin:.4}");
                assert!(e_lin > e, "linear {e_lin} vs elliptic {e}");
            }
        }
    }

    #[test]
    fn directional_albedo_is_below_one_and_that_of_the_series() {
        // ∫ f cos θv dΩv over the hemisphere (midpoint rule): at most 1, and equal to the
        // series' own albedo on the same grid (both include the Fresnel loss).
        let (sigma, shape) = (0.2, (2.0, 2.0));
        let sets = surface(sigma, shape, &[0.0], (256, 2048, 40.0), 50);
        let (n_t, n_p) = (45, 48);
        let (dt, dp) = (FRAC_PI_2 / n_t as f64, TAU / n_p as f64);
        for theta_l in [deg(0.0), deg(40.0)] {
            let mut pairs = Vec::new();
            let mut weights = Vec::new();
            for i in 0..n_t {
                let tv = (i as f64 + 0.5) * dt;
                for j in 0..n_p {
                    pairs.push(Pair {
                        theta_l,
                        phi_l: 0.0,
                        theta_v: tv,
                        phi_v: (j as f64 + 0.5) * dp,
                    });
                    weights.push(tv.cos() * tv.sin() * dt * dp);
                }
            }
            let b = brdf(&sets, &request(pairs.clone(), FresnelAngle::Half)).unwrap();
            let albedo: f64 = (0..pairs.len())
                .map(|i| b.get(i, 0).total * weights[i])
                .sum();
            let series_albedo: f64 = pairs
                .iter()
                .zip(&weights)
                .map(|(p, w)| series(sigma, shape, p, 0.5) * w)
                .sum();
            let normal = fresnel::unpolarised(1.0, AL);
            eprintln!(
                "θl {:.0}°: albedo {albedo:.4}, series {series_albedo:.4}, normal reflectance {normal:.4}",
                theta_l.to_degrees()
            );
            assert!(albedo <= 1.0 && albedo > 0.8 * normal, "{albedo}");
            assert!(
                (albedo / series_albedo - 1.0).abs() < 0.03,
                "{albedo} vs {series_albedo}"
            );
        }
    }

    #[test]
    fn bad_requests_are_refused_before_any_work() {
        let sets = surface(0.2, (1.0, 1.0), &[0.0], (4, 256, 10.0), 9);
        let ok = Pair {
            theta_l: deg(10.0),
            phi_l: 0.0,
            theta_v: deg(20.0),
            phi_v: 1.0,
        };
        let err = |pairs: Vec<Pair>| {
            brdf(&sets, &request(pairs, FresnelAngle::Half))
                .unwrap_err()
                .to_string()
        };
        assert!(
            err(vec![Pair {
                theta_v: deg(90.0),
                ..ok
            }])
            .contains("below the horizon")
        );
        assert!(
            err(vec![Pair {
                theta_l: deg(-95.0),
                ..ok
            }])
            .contains("below the horizon")
        );
        assert!(
            err(vec![
                ok,
                Pair {
                    phi_v: f64::NAN,
                    ..ok
                }
            ])
            .contains("phi_v of pair 1 is NaN")
        );
        assert!(err(vec![]).contains("empty"));
        let many = vec![ok; MAX_VALUES / 2 + 1];
        let mut req = request(many, FresnelAngle::Half);
        req.channels.push(req.channels[0].clone());
        let t0 = Instant::now();
        let e = brdf(&sets, &req).unwrap_err();
        assert!(matches!(e, BrdfError::TooLarge { .. }), "{e}");
        assert!(t0.elapsed().as_secs_f64() < 1.0);
        let mut req = request(vec![ok], FresnelAngle::Half);
        req.channels[0].wavelength = -0.5;
        assert!(
            brdf(&sets, &req)
                .unwrap_err()
                .to_string()
                .contains("wavelength")
        );
        // Grazing on both sides: hz < HZ_MIN, set to 0 with a warning, never NaN.
        let graze = Pair {
            theta_l: deg(89.0),
            phi_l: 0.0,
            theta_v: deg(88.5),
            phi_v: 0.3,
        };
        let b = brdf(&sets, &request(vec![ok, graze], FresnelAngle::Half)).unwrap();
        assert_eq!(b.get(1, 0).total, 0.0);
        assert!(b.report.warnings.iter().any(|w| w.contains("grazing")));
        assert!(b.values.iter().all(|v| v.total.is_finite()));
    }

    #[test]
    fn npy_follows_the_format_specification() {
        // NumPy format 1.0: magic, version, little-endian header length, a dict literal padded
        // with spaces to a multiple of 64 bytes ending in '\n', then the C-order data.
        let b = Brdf {
            values: (0..12)
                .map(|i| BrdfValue {
                    total: i as f64 * 0.5,
                    diffuse: 0.0,
                    coherent: 0.0,
                })
                .collect(),
            channels: 3,
            report: BrdfReport::default(),
        };
        let mut out = Vec::new();
        b.write_npy(&mut out, &[2, 1, 2, 1]).unwrap();
        assert_eq!(&out[..8], b"\x93NUMPY\x01\x00");
        let len = u16::from_le_bytes([out[8], out[9]]) as usize;
        assert_eq!((10 + len) % 64, 0);
        let header = std::str::from_utf8(&out[10..10 + len]).unwrap();
        assert!(header.ends_with('\n'));
        assert_eq!(
            header.trim_end(),
            "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 1, 2, 1, 3), }"
        );
        let data: Vec<f64> = out[10 + len..]
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(data, (0..12).map(|i| i as f64 * 0.5).collect::<Vec<_>>());
        let mut one = Vec::new();
        Brdf {
            values: vec![BrdfValue::default(); 2],
            channels: 1,
            report: BrdfReport::default(),
        }
        .write_npy(&mut one, &[2])
        .unwrap();
        assert!(
            std::str::from_utf8(&one[10..74])
                .unwrap()
                .contains("'shape': (2, 1), ")
        );
    }
}
