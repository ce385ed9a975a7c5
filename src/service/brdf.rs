//! The full BRDF as a prediction: the request both `gonio brdf` and the API take (direction
//! grids and lists, channels, the `.npy` layout), its checks, the stored parameters and the
//! compute job's work.
//!
//! One grammar for both front ends: a grid axis is a list of angles or a range FROM..TO by
//! STEP (both ends included, [`expand`]); a grid is the Cartesian product θl × φl × θv × φv
//! ([`grid_rows`], θl slowest); a directions list is rows `[θl, φl, θv, φv]`. Every angle is
//! in degrees. The table (pairs × channels) is at most [`brdf::MAX_VALUES`], checked before
//! any input is read or any job is queued.
//!
//! The renderer table is a NumPy `.npy` array of little-endian float64 (format 1.0, C order),
//! shape `[θl, φl, θv, φv, channel]` for a grid and `[pair, channel]` for a directions list
//! ([`Layout`]); it holds the total BRDF f(l, v) in sr⁻¹ (thesis Eq. 3.29).

use super::{Result, Service, ServiceError};
use crate::physics::brdf::{self, BrdfError, BrdfRequest, Channel, FresnelAngle, Pair};
use crate::physics::material::Material;
use crate::physics::{Interpolation, ProfileSet};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Most channels (wavelengths) one BRDF request evaluates.
pub const MAX_CHANNELS: usize = 64;

/// The defaults of `gonio brdf`'s grid (degrees): θl 30, φl 0, θv 0..80 by 5, φv 0..350 by 10.
pub const DEFAULT_GRID: [(f64, f64, f64); 4] = [
    (30.0, 30.0, 1.0),
    (0.0, 0.0, 1.0),
    (0.0, 80.0, 5.0),
    (0.0, 350.0, 10.0),
];

/// A refused part of a BRDF request: `field` names it (a CLI flag, a file and line, or an
/// API field), `why` says what is wrong.
#[derive(Clone, Debug, PartialEq)]
pub struct SpecError {
    pub field: String,
    pub why: String,
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.field, self.why)
    }
}

impl std::error::Error for SpecError {}

impl From<SpecError> for ServiceError {
    fn from(e: SpecError) -> Self {
        ServiceError::invalid(e.field, e.why)
    }
}

fn spec_err(field: impl Into<String>, why: impl Into<String>) -> SpecError {
    SpecError {
        field: field.into(),
        why: why.into(),
    }
}

/// The angles `from, from + step, …` up to `to` (included, within 1e-9 steps), degrees. The
/// step must lead from `from` to `to` (a zero step only when they are equal); at most `limit`
/// values.
pub fn expand(
    field: &str,
    from: f64,
    to: f64,
    step: f64,
    limit: usize,
) -> std::result::Result<Vec<f64>, SpecError> {
    if !(from.is_finite() && to.is_finite() && step.is_finite()) {
        return Err(spec_err(field, "needs finite ends and step"));
    }
    if from == to {
        return Ok(vec![from]);
    }
    if step == 0.0 || (to - from) * step < 0.0 {
        return Err(spec_err(
            field,
            format!("step {step} does not lead from {from} to {to}"),
        ));
    }
    let n = ((to - from) / step + 1e-9).floor() + 1.0;
    if n > limit as f64 {
        return Err(spec_err(field, format!("{n} values, at most {limit}")));
    }
    Ok((0..n as usize).map(|i| from + i as f64 * step).collect())
}

/// Angles in degrees from `FROM:TO:STEP` (inclusive), `A,B,C` or one value (the CLI's form of
/// an axis); `flag` names the option in errors. At most `limit` values.
pub fn parse_angles(
    flag: &str,
    text: &str,
    limit: usize,
) -> std::result::Result<Vec<f64>, SpecError> {
    let field = format!("{flag} {text:?}");
    let num = |s: &str| -> std::result::Result<f64, SpecError> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| spec_err(&field, format!("{s:?} is not a number of degrees")))?;
        if !v.is_finite() {
            return Err(spec_err(&field, format!("{s} is not finite")));
        }
        Ok(v)
    };
    if text.contains(',') {
        let v: Vec<f64> = text
            .split(',')
            .map(num)
            .collect::<std::result::Result<_, _>>()?;
        if v.len() > limit {
            return Err(spec_err(
                flag,
                format!("{} values, at most {limit}", v.len()),
            ));
        }
        return Ok(v);
    }
    let parts: Vec<&str> = text.split(':').collect();
    match parts.as_slice() {
        [one] => Ok(vec![num(one)?]),
        [from, to, step] => {
            let (from, to, step) = (num(from)?, num(to)?, num(step)?);
            if step == 0.0 {
                // The CLI asks for a real step even between equal ends.
                return Err(spec_err(
                    &field,
                    format!("step {step} does not lead from {from} to {to}"),
                ));
            }
            expand(&field, from, to, step, limit)
        }
        _ => Err(spec_err(
            field.clone(),
            "expected FROM:TO:STEP, a comma list or one angle in degrees",
        )),
    }
}

/// Rows `theta_l_deg,phi_l_deg,theta_v_deg,phi_v_deg` (degrees) of a directions file; a first
/// line that does not parse as numbers is a header, `#` lines are comments.
pub fn parse_directions(name: &str, text: &str) -> std::result::Result<Vec<[f64; 4]>, SpecError> {
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = || format!("{name}, line {}", i + 1);
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let parsed: std::result::Result<Vec<f64>, _> =
            fields.iter().map(|f| f.parse::<f64>()).collect();
        match parsed {
            Err(_) if i == 0 => continue,
            Err(_) => return Err(spec_err(at(), format!("{line:?} is not four numbers"))),
            Ok(v) => {
                if v.len() != 4 {
                    return Err(spec_err(
                        at(),
                        format!(
                            "{} fields, expected theta_l_deg,phi_l_deg,theta_v_deg,phi_v_deg",
                            v.len()
                        ),
                    ));
                }
                if !v.iter().all(|x| x.is_finite()) {
                    return Err(spec_err(at(), "non-finite angle"));
                }
                if rows.len() >= brdf::MAX_VALUES {
                    return Err(spec_err(
                        name,
                        format!("more than {} directions", brdf::MAX_VALUES),
                    ));
                }
                rows.push([v[0], v[1], v[2], v[3]]);
            }
        }
    }
    if rows.is_empty() {
        return Err(spec_err(name, "no directions"));
    }
    Ok(rows)
}

/// A direction grid, degrees, one list per axis.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    pub theta_l: Vec<f64>,
    pub phi_l: Vec<f64>,
    pub theta_v: Vec<f64>,
    pub phi_v: Vec<f64>,
}

impl Grid {
    /// Direction pairs of the grid.
    pub fn pairs(&self) -> usize {
        [&self.theta_l, &self.phi_l, &self.theta_v, &self.phi_v]
            .iter()
            .try_fold(1usize, |a, b| a.checked_mul(b.len()))
            .unwrap_or(usize::MAX)
    }

    /// Refuses a grid whose table (pairs × `channels`) exceeds `limit`; `field` names it.
    pub fn check_size(
        &self,
        field: &str,
        channels: usize,
        limit: usize,
    ) -> std::result::Result<(), SpecError> {
        let values = self.pairs().saturating_mul(channels);
        if values > limit {
            return Err(spec_err(
                field,
                format!(
                    "BRDF grid too large: {} × {} × {} × {} directions × {channels} channel(s) = {values} values, at most {limit}; use coarser steps or fewer channels",
                    self.theta_l.len(),
                    self.phi_l.len(),
                    self.theta_v.len(),
                    self.phi_v.len(),
                ),
            ));
        }
        Ok(())
    }
}

/// The rows `[θl, φl, θv, φv]` of a grid, θl slowest and φv fastest (the `.npy` C order).
pub fn grid_rows(g: &Grid) -> Vec<[f64; 4]> {
    let mut rows = Vec::with_capacity(g.pairs());
    for &a in &g.theta_l {
        for &b in &g.phi_l {
            for &c in &g.theta_v {
                for &d in &g.phi_v {
                    rows.push([a, b, c, d]);
                }
            }
        }
    }
    rows
}

/// How the table is laid out: the `.npy` shape and axes, and the grid's axes (degrees) when
/// it is a grid. The report of `gonio brdf` and the stored parameters carry it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Layout {
    /// Shape of the `.npy` array; the last axis is the channel.
    pub npy_shape: Vec<usize>,
    pub npy_axes: Vec<String>,
    pub theta_l_deg: Option<Vec<f64>>,
    pub phi_l_deg: Option<Vec<f64>>,
    pub theta_v_deg: Option<Vec<f64>>,
    pub phi_v_deg: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub directions_file: Option<String>,
}

impl Layout {
    pub fn of_grid(g: &Grid, channels: usize) -> Layout {
        Layout {
            npy_shape: vec![
                g.theta_l.len(),
                g.phi_l.len(),
                g.theta_v.len(),
                g.phi_v.len(),
                channels,
            ],
            npy_axes: ["theta_l", "phi_l", "theta_v", "phi_v", "channel"]
                .map(String::from)
                .to_vec(),
            theta_l_deg: Some(g.theta_l.clone()),
            phi_l_deg: Some(g.phi_l.clone()),
            theta_v_deg: Some(g.theta_v.clone()),
            phi_v_deg: Some(g.phi_v.clone()),
            directions_file: None,
        }
    }

    pub fn of_directions(pairs: usize, channels: usize, file: Option<String>) -> Layout {
        Layout {
            npy_shape: vec![pairs, channels],
            npy_axes: ["pair", "channel"].map(String::from).to_vec(),
            theta_l_deg: None,
            phi_l_deg: None,
            theta_v_deg: None,
            phi_v_deg: None,
            directions_file: file,
        }
    }

    /// The grid, when the layout is one.
    pub fn grid(&self) -> Option<Grid> {
        Some(Grid {
            theta_l: self.theta_l_deg.clone()?,
            phi_l: self.phi_l_deg.clone()?,
            theta_v: self.theta_v_deg.clone()?,
            phi_v: self.phi_v_deg.clone()?,
        })
    }
}

/// Channels for `waves` (label, wavelength in um): every one at the fixed `index` when given,
/// else at `material`'s index for its wavelength (an error when it is not tabulated there).
pub fn channels(
    waves: Vec<(String, f64)>,
    index: Option<Complex64>,
    material: &Material,
) -> std::result::Result<Vec<Channel>, crate::physics::material::MaterialError> {
    waves
        .into_iter()
        .map(|(label, wavelength)| {
            Ok(Channel {
                index: match index {
                    Some(m) => m,
                    None => material.index_at(wavelength)?,
                },
                label,
                wavelength,
            })
        })
        .collect()
}

/// The physics request for `rows` (degrees).
pub fn request(
    rows: &[[f64; 4]],
    channels: Vec<Channel>,
    interpolation: Interpolation,
    fresnel: FresnelAngle,
) -> BrdfRequest {
    BrdfRequest {
        pairs: rows
            .iter()
            .map(|r| Pair {
                theta_l: r[0].to_radians(),
                phi_l: r[1].to_radians(),
                theta_v: r[2].to_radians(),
                phi_v: r[3].to_radians(),
            })
            .collect(),
        channels,
        interpolation,
        fresnel,
    }
}

/// One channel as stored: its label, wavelength (um) and complex index `[n, κ]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChannelParams {
    pub label: String,
    pub wavelength_um: f64,
    pub index: [f64; 2],
}

/// A BRDF prediction's inputs as stored with it (the `brdf` object of the prediction's
/// parameters): the layout (a grid's axes), or the explicit directions, the channels and the
/// Fresnel angle. The interpolation is the prediction's `physics.interpolation`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BrdfParams {
    pub layout: Layout,
    /// The rows `[θl, φl, θv, φv]` (degrees) of a directions request; absent for a grid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub directions: Option<Vec<[f64; 4]>>,
    pub channels: Vec<ChannelParams>,
    pub fresnel: FresnelAngle,
}

impl BrdfParams {
    /// The direction rows, degrees (the grid expanded again, in the `.npy` order).
    pub fn rows(&self) -> Vec<[f64; 4]> {
        match (&self.directions, self.layout.grid()) {
            (Some(d), _) => d.clone(),
            (None, Some(g)) => grid_rows(&g),
            (None, None) => Vec::new(),
        }
    }

    pub fn request(&self, interpolation: Interpolation) -> BrdfRequest {
        let channels = self
            .channels
            .iter()
            .map(|c| Channel {
                label: c.label.clone(),
                wavelength: c.wavelength_um,
                index: Complex64::new(c.index[0], c.index[1]),
            })
            .collect();
        request(&self.rows(), channels, interpolation, self.fresnel)
    }
}

/// A computed BRDF in its stored forms.
#[derive(Clone, Debug)]
pub struct BrdfOutput {
    /// `gonio brdf`'s CSV, without and with the diffuse and coherent columns.
    pub csv: String,
    pub csv_components: String,
    /// The renderer table (module docs for its layout).
    pub npy: Vec<u8>,
    /// The physics report with the layout.
    pub report: serde_json::Value,
}

/// Computes the BRDF of `params` from `sets` (synchronous, CPU-heavy: run it on the compute
/// pool).
pub fn compute(
    sets: &[ProfileSet],
    params: &BrdfParams,
    interpolation: Interpolation,
) -> std::result::Result<BrdfOutput, BrdfError> {
    let req = params.request(interpolation);
    let b = brdf::brdf(sets, &req)?;
    let io = |e: std::io::Error| BrdfError::BadRequest {
        field: "output",
        why: e.to_string(),
    };
    let (mut csv, mut csv_components, mut npy) = (Vec::new(), Vec::new(), Vec::new());
    b.write_csv(&mut csv, &req, false).map_err(io)?;
    b.write_csv(&mut csv_components, &req, true).map_err(io)?;
    let shape = &params.layout.npy_shape[..params.layout.npy_shape.len() - 1];
    b.write_npy(&mut npy, shape).map_err(io)?;
    let mut report = serde_json::to_value(&b.report).unwrap_or(serde_json::Value::Null);
    if let serde_json::Value::Object(m) = &mut report {
        m.insert(
            "layout".into(),
            serde_json::to_value(&params.layout).unwrap_or_default(),
        );
    }
    Ok(BrdfOutput {
        csv: String::from_utf8_lossy(&csv).into_owned(),
        csv_components: String::from_utf8_lossy(&csv_components).into_owned(),
        npy,
        report,
    })
}

/// The float64 values of an `.npy` array written by [`brdf::Brdf::write_npy`] (format 1.0,
/// little-endian, C order); `None` when the bytes are not such an array.
pub fn npy_values(bytes: &[u8]) -> Option<Vec<f64>> {
    if bytes.len() < 10 || &bytes[..8] != b"\x93NUMPY\x01\x00" {
        return None;
    }
    let header = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let data = bytes.get(10 + header..)?;
    if data.len() % 8 != 0 {
        return None;
    }
    Some(
        data.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect(),
    )
}

/// One axis of a grid in a request: a list of angles or a range (degrees).
#[derive(Clone, Debug, PartialEq)]
pub enum AxisInput {
    List(Vec<f64>),
    /// Both ends included, either way round (the step's sign is taken from the ends).
    Range {
        from: f64,
        to: f64,
        step: f64,
    },
}

/// A grid in a request; an absent axis takes `gonio brdf`'s default ([`DEFAULT_GRID`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GridInput {
    pub theta_l_deg: Option<AxisInput>,
    pub phi_l_deg: Option<AxisInput>,
    pub theta_v_deg: Option<AxisInput>,
    pub phi_v_deg: Option<AxisInput>,
}

/// The `brdf` part of a prediction request: directions or a grid (neither: the default grid),
/// the wavelengths (default: the request's `wavelength_um`) and the Fresnel angle.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BrdfInput {
    pub directions: Option<Vec<[f64; 4]>>,
    pub grid: Option<GridInput>,
    pub wavelengths_um: Option<Vec<f64>>,
    pub fresnel: FresnelAngle,
}

impl GridInput {
    /// The grid, each axis checked (`prefix` names the grid in errors).
    pub fn grid(&self, prefix: &str) -> std::result::Result<Grid, SpecError> {
        let axis = |name: &str,
                    a: &Option<AxisInput>,
                    (from, to, step): (f64, f64, f64),
                    polar: bool|
         -> std::result::Result<Vec<f64>, SpecError> {
            let field = format!("{prefix}.{name}");
            let values = match a {
                None => expand(&field, from, to, step, brdf::MAX_VALUES)?,
                Some(AxisInput::List(v)) => {
                    if v.is_empty() || v.len() > brdf::MAX_VALUES {
                        return Err(spec_err(
                            field,
                            format!("give 1 to {} angles", brdf::MAX_VALUES),
                        ));
                    }
                    v.clone()
                }
                Some(AxisInput::Range { from, to, step }) => {
                    if !(step.is_finite() && *step > 0.0) {
                        return Err(spec_err(
                            format!("{field}.step"),
                            format!("{step} must be a positive number of degrees"),
                        ));
                    }
                    expand(
                        &field,
                        *from,
                        *to,
                        step.copysign(to - from),
                        brdf::MAX_VALUES,
                    )?
                }
            };
            check_angles(&field, &values, polar)?;
            Ok(values)
        };
        Ok(Grid {
            theta_l: axis("theta_l_deg", &self.theta_l_deg, DEFAULT_GRID[0], true)?,
            phi_l: axis("phi_l_deg", &self.phi_l_deg, DEFAULT_GRID[1], false)?,
            theta_v: axis("theta_v_deg", &self.theta_v_deg, DEFAULT_GRID[2], true)?,
            phi_v: axis("phi_v_deg", &self.phi_v_deg, DEFAULT_GRID[3], false)?,
        })
    }
}

/// Polar angles finite and above the horizon (|θ| < 90°), azimuths finite.
fn check_angles(field: &str, values: &[f64], polar: bool) -> std::result::Result<(), SpecError> {
    for (i, &a) in values.iter().enumerate() {
        if !a.is_finite() {
            return Err(spec_err(format!("{field}[{i}]"), "is not a finite angle"));
        }
        if polar && a.abs() >= 90.0 {
            return Err(spec_err(
                format!("{field}[{i}]"),
                format!("{a}° is at or below the horizon (|θ| must be < 90°)"),
            ));
        }
    }
    Ok(())
}

impl BrdfInput {
    /// The rows and layout for `channels` channels, every angle and the table size checked
    /// (422 naming the field), before anything is queued.
    pub fn rows(&self, channels: usize) -> Result<(Vec<[f64; 4]>, Layout, bool)> {
        match (&self.directions, &self.grid) {
            (Some(_), Some(_)) => Err(ServiceError::Conflict(
                "brdf: give directions or grid, not both".into(),
            )),
            (Some(d), None) => {
                if d.is_empty() || d.len().saturating_mul(channels) > brdf::MAX_VALUES {
                    return Err(ServiceError::invalid(
                        "brdf.directions",
                        format!(
                            "{} direction(s) × {channels} channel(s): give 1 to {} values",
                            d.len(),
                            brdf::MAX_VALUES
                        ),
                    ));
                }
                for (i, row) in d.iter().enumerate() {
                    for (j, name) in ["theta_l_deg", "phi_l_deg", "theta_v_deg", "phi_v_deg"]
                        .iter()
                        .enumerate()
                    {
                        check_angles(
                            &format!("brdf.directions[{i}].{name}"),
                            &[row[j]],
                            j % 2 == 0,
                        )
                        .map_err(|e| {
                            // One value: name the row and column, not an index into it.
                            ServiceError::invalid(e.field.trim_end_matches("[0]"), e.why)
                        })?;
                    }
                }
                Ok((
                    d.clone(),
                    Layout::of_directions(d.len(), channels, None),
                    false,
                ))
            }
            (None, g) => {
                let grid = g.clone().unwrap_or_default().grid("brdf.grid")?;
                grid.check_size("brdf.grid", channels, brdf::MAX_VALUES)?;
                Ok((grid_rows(&grid), Layout::of_grid(&grid, channels), true))
            }
        }
    }
}

impl Service {
    /// Whether the stored prediction `id` is a BRDF, and its `.npy` table once done.
    pub async fn prediction_npy(&self, id: i64) -> Result<Vec<u8>> {
        let p = self.store.prediction_get(id).await?;
        if p.params.get("brdf").is_none() {
            return Err(ServiceError::Conflict(format!(
                "prediction {id} is a θl curve, not a BRDF; the .npy table is a BRDF's (ask with \"brdf\")"
            )));
        }
        self.store.prediction_npy(id).await?.ok_or_else(|| {
            ServiceError::Conflict(format!("prediction {id} is not done yet; poll its job"))
        })
    }

    /// A BRDF prediction's values (the `.npy` table's, in its order) when it is done.
    pub async fn prediction_brdf_values(&self, id: i64) -> Result<Option<Vec<f64>>> {
        Ok(self
            .store
            .prediction_npy(id)
            .await?
            .as_deref()
            .and_then(npy_values))
    }
}

/// Maps the physics' refusal of a BRDF request to the API field it came from.
pub fn request_error(e: BrdfError, grid: bool) -> ServiceError {
    match e {
        BrdfError::BadRequest { field, why } => {
            let f = if grid {
                format!("brdf.grid.{field}_deg")
            } else if matches!(field, "wavelength" | "index") {
                field.to_string()
            } else {
                "brdf.directions".to_string()
            };
            ServiceError::invalid(f, why)
        }
        e @ BrdfError::TooLarge { .. } => ServiceError::invalid("brdf", e.to_string()),
        e => ServiceError::Internal(e.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angles_are_ranges_lists_or_one_value() {
        assert_eq!(parse_angles("--phi-v", "0:350:10", 1000).unwrap().len(), 36);
        assert_eq!(
            parse_angles("--phi-v", "10, 20,45", 1000).unwrap(),
            vec![10.0, 20.0, 45.0]
        );
        assert_eq!(parse_angles("--theta-l", "-30", 1000).unwrap(), vec![-30.0]);
        let e = parse_angles("--theta-v", "0:80", 1000)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--theta-v") && e.contains("FROM:TO:STEP"), "{e}");
        assert!(parse_angles("--phi-l", "0:10:-1", 1000).is_err());
        assert!(parse_angles("--phi-l", "5:5:0", 1000).is_err());
        assert!(
            parse_angles("--phi-l", "0:1e9:1e-3", 1000)
                .unwrap_err()
                .to_string()
                .contains("at most")
        );
        assert!(parse_angles("--phi-l", "nan", 1000).is_err());
    }

    #[test]
    fn direction_files_name_the_bad_line() {
        let rows = parse_directions(
            "d.csv",
            "theta_l_deg,phi_l_deg,theta_v_deg,phi_v_deg\n10,0,20,180\n# c\n30,5,40,90\n",
        )
        .unwrap();
        assert_eq!(
            rows,
            vec![[10.0, 0.0, 20.0, 180.0], [30.0, 5.0, 40.0, 90.0]]
        );
        let e = parse_directions("d.csv", "10,0,20,180\n10,0,x,1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("d.csv, line 2"), "{e}");
        let e = parse_directions("d.csv", "10,0,20\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("3 fields"), "{e}");
        assert!(parse_directions("d.csv", "a,b,c,d\n").is_err());
    }

    #[test]
    fn a_request_grid_is_the_cli_grid_and_its_limits_name_the_field() {
        let g = GridInput {
            theta_l_deg: Some(AxisInput::List(vec![20.0, 45.0])),
            phi_l_deg: None,
            // Either way round, as the prediction's θl range.
            theta_v_deg: Some(AxisInput::Range {
                from: 80.0,
                to: 0.0,
                step: 5.0,
            }),
            phi_v_deg: Some(AxisInput::Range {
                from: 0.0,
                to: 350.0,
                step: 10.0,
            }),
        }
        .grid("brdf.grid")
        .unwrap();
        assert_eq!(g.phi_l, vec![0.0]);
        assert_eq!(g.phi_v, parse_angles("--phi-v", "0:350:10", 1000).unwrap());
        assert_eq!(
            g.theta_v,
            parse_angles("--theta-v", "80:0:-5", 1000).unwrap()
        );
        assert_eq!(grid_rows(&g).len(), 2 * 17 * 36);
        assert_eq!(grid_rows(&g)[1], [20.0, 0.0, 80.0, 10.0]);
        let l = Layout::of_grid(&g, 3);
        assert_eq!(l.npy_shape, vec![2, 1, 17, 36, 3]);
        assert_eq!(l.grid().unwrap(), g);

        let below = GridInput {
            theta_v_deg: Some(AxisInput::List(vec![10.0, 90.0])),
            ..Default::default()
        }
        .grid("brdf.grid")
        .unwrap_err();
        assert_eq!(below.field, "brdf.grid.theta_v_deg[1]");
        assert!(below.why.contains("horizon"), "{below}");
        let nan = GridInput {
            phi_l_deg: Some(AxisInput::List(vec![f64::NAN])),
            ..Default::default()
        }
        .grid("brdf.grid")
        .unwrap_err();
        assert_eq!(nan.field, "brdf.grid.phi_l_deg[0]");
        let big = Grid {
            theta_l: vec![0.0; 100],
            phi_l: vec![0.0; 100],
            theta_v: vec![0.0; 100],
            phi_v: vec![0.0; 100],
        };
        let e = big
            .check_size("brdf.grid", 1, brdf::MAX_VALUES)
            .unwrap_err();
        assert_eq!(e.field, "brdf.grid");
        assert!(e.why.contains("100000000 values"), "{e}");
    }

    #[test]
    fn npy_values_read_back_what_write_npy_wrote() {
        let b = brdf::Brdf {
            values: (0..6)
                .map(|i| brdf::BrdfValue {
                    total: i as f64 * 0.25 + 1e-300,
                    diffuse: 0.0,
                    coherent: 0.0,
                })
                .collect(),
            channels: 2,
            report: Default::default(),
        };
        let mut bytes = Vec::new();
        b.write_npy(&mut bytes, &[3]).unwrap();
        let v = npy_values(&bytes).unwrap();
        assert_eq!(v, b.values.iter().map(|x| x.total).collect::<Vec<_>>());
        assert!(npy_values(b"not numpy").is_none());
    }
}
