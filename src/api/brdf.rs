//! The `brdf` object of `POST /api/v1/predictions`: the full BRDF f(l, v) of a sample for any
//! light and view directions, as `gonio brdf` computes it, queued as a compute job like every
//! prediction (same queue, workers, priority, cancel, list, GET).
//!
//! Why a field on predictions rather than a resource of its own: a BRDF is one more way of
//! predicting from the same sample, batches, material and MACF knobs, and a lab script
//! already holds the prediction workflow (POST, follow the 202's Location or the job, GET as
//! JSON or CSV); the table is one more download format of the same resource
//! (`?format=npy`), and lists, pagination, cancel and priority need no second copy.
//!
//! The request types here are the API's; the service's [`BrdfInput`] is what they become.
//! [`request_schema`] is the hand-written schema of the object (the untagged axis forms and
//! item ranges the derive cannot state).

use crate::physics::brdf::{FresnelAngle, MAX_VALUES};
use crate::service::brdf::{AxisInput, BrdfInput, BrdfParams, GridInput, MAX_CHANNELS};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use utoipa::ToSchema;

/// One grid axis: a list of angles or a range (degrees, both ends included).
#[derive(Debug, Deserialize)]
#[serde(untagged)]
pub enum AxisBody {
    List(Vec<f64>),
    Range(RangeBody),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeBody {
    pub from: f64,
    pub to: f64,
    pub step: f64,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridBody {
    pub theta_l_deg: Option<AxisBody>,
    pub phi_l_deg: Option<AxisBody>,
    pub theta_v_deg: Option<AxisBody>,
    pub phi_v_deg: Option<AxisBody>,
}

#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FresnelBody {
    #[default]
    Half,
    MeanNormal,
}

/// The `brdf` request object (schema: [`request_schema`]).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrdfCreate {
    pub directions: Option<Vec<[f64; 4]>>,
    pub grid: Option<GridBody>,
    pub wavelengths_um: Option<Vec<f64>>,
    #[serde(default)]
    pub fresnel: FresnelBody,
}

fn axis(a: Option<AxisBody>) -> Option<AxisInput> {
    a.map(|a| match a {
        AxisBody::List(v) => AxisInput::List(v),
        AxisBody::Range(r) => AxisInput::Range {
            from: r.from,
            to: r.to,
            step: r.step,
        },
    })
}

impl From<BrdfCreate> for BrdfInput {
    fn from(b: BrdfCreate) -> Self {
        BrdfInput {
            directions: b.directions,
            grid: b.grid.map(|g| GridInput {
                theta_l_deg: axis(g.theta_l_deg),
                phi_l_deg: axis(g.phi_l_deg),
                theta_v_deg: axis(g.theta_v_deg),
                phi_v_deg: axis(g.phi_v_deg),
            }),
            wavelengths_um: b.wavelengths_um,
            fresnel: match b.fresnel {
                FresnelBody::Half => FresnelAngle::Half,
                FresnelBody::MeanNormal => FresnelAngle::MeanNormal,
            },
        }
    }
}

/// The `.npy` layout, stated once for the schema and the operation descriptions.
pub const NPY_LAYOUT: &str = "The table (`?format=npy`, as `gonio brdf --npy` writes it) is a \
    NumPy .npy array, format 1.0, little-endian float64, C order, of the total BRDF f(l, v) in \
    sr⁻¹: shape [θl, φl, θv, φv, channel] for a grid (θl slowest), [pair, channel] for a \
    directions list; `brdf.npy_shape` and `brdf.npy_axes` of the prediction say which. The CSV \
    (`?format=csv`, `components=true` adds diffuse and coherent columns) has one row per \
    direction pair: theta_l_deg,phi_l_deg,theta_v_deg,phi_v_deg, then brdf_<channel> per channel.";

/// The schema of the `brdf` request object: every range and item count the service checks
/// one field at a time (the table size, pairs × channels ≤ `MAX_VALUES`, is the product of
/// several fields: a 422 naming `brdf.grid` or `brdf.directions`).
pub fn request_schema() -> Value {
    let polar = json!({"type": "number", "exclusiveMinimum": -90.0, "exclusiveMaximum": 90.0});
    let azimuth = json!({"type": "number"});
    let axis = |item: &Value, lo: Option<f64>, hi: Option<f64>, default: &str| {
        let mut end = json!({"type": "number"});
        if let (Some(lo), Some(hi)) = (lo, hi) {
            end = json!({"type": "number", "exclusiveMinimum": lo, "exclusiveMaximum": hi});
        }
        json!({
            "description": format!("a list of angles in degrees, or a range {{from, to, step}} \
                (both ends included, either way round); default {default}"),
            "oneOf": [
                {"type": "array", "items": item, "minItems": 1, "maxItems": MAX_VALUES},
                {"type": "object", "additionalProperties": false,
                 "required": ["from", "to", "step"],
                 "properties": {"from": end, "to": end,
                    "step": {"type": "number", "exclusiveMinimum": 0.0}}}
            ]
        })
    };
    json!({
        "type": ["object", "null"],
        "additionalProperties": false,
        "description": format!("A full BRDF for arbitrary light and view directions instead of \
            θl curves (the MACF route of `gonio brdf`). Give `directions` or `grid`, not both \
            (409); neither: the default grid. With `brdf`, theta_v_deg, theta_l_deg, theta_l, \
            azimuths_deg, physics.accuracy and a method other than macf are refused (409). At \
            most {MAX_VALUES} values (pairs × channels, 422). Angles: θ from the normal \
            (|θ| < 90°; a negative θ is the azimuth φ + 180°), φ from the sample's x axis (the \
            fast-scan direction of 0° uploads). {NPY_LAYOUT}"),
        "properties": {
            "directions": {
                "type": ["array", "null"],
                "description": "direction pairs [theta_l_deg, phi_l_deg, theta_v_deg, phi_v_deg]",
                "minItems": 1, "maxItems": MAX_VALUES,
                "items": {"type": "array", "minItems": 4, "maxItems": 4,
                    "prefixItems": [polar, azimuth, polar, azimuth],
                    "items": {"type": "number"}}
            },
            "grid": {
                "type": ["object", "null"],
                "additionalProperties": false,
                "description": "the Cartesian product θl × φl × θv × φv",
                "properties": {
                    "theta_l_deg": axis(&polar, Some(-90.0), Some(90.0), "[30]"),
                    "phi_l_deg": axis(&azimuth, None, None, "[0]"),
                    "theta_v_deg": axis(&polar, Some(-90.0), Some(90.0), "0 to 80 by 5"),
                    "phi_v_deg": axis(&azimuth, None, None, "0 to 350 by 10")
                }
            },
            "wavelengths_um": {
                "type": ["array", "null"],
                "description": "one channel per wavelength (default: [wavelength_um]); each \
                    channel's index from `index`, else from the material's table",
                "minItems": 1, "maxItems": MAX_CHANNELS,
                "items": {"type": "number", "exclusiveMinimum": 0.0}
            },
            "fresnel": {
                "type": "string", "enum": ["half", "mean_normal"],
                "description": "half (default): Fresnel at the facet's incidence angle, \
                    reciprocal in l and v; mean_normal: at θl, as the θl curves (Eq. 4.6)"
            }
        }
    })
}

/// A channel of a BRDF prediction.
#[derive(Debug, Serialize, ToSchema)]
pub struct BrdfChannelBody {
    pub label: String,
    pub wavelength_um: f64,
    /// n and κ of the complex index n + iκ.
    pub index: [f64; 2],
}

/// A BRDF prediction's table: its layout and, in `GET /api/v1/predictions/{id}` once done,
/// its values.
#[derive(Debug, Serialize, ToSchema)]
pub struct BrdfBody {
    /// Shape of the table; the last axis is the channel.
    pub npy_shape: Vec<usize>,
    /// "theta_l", "phi_l", "theta_v", "phi_v", "channel" for a grid; "pair", "channel" for a
    /// directions list.
    pub npy_axes: Vec<String>,
    /// A grid's axes, degrees (absent for a directions list, whose rows are in
    /// `params.brdf.directions`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub theta_l_deg: Option<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub phi_l_deg: Option<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub theta_v_deg: Option<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub phi_v_deg: Option<Vec<f64>>,
    pub channels: Vec<BrdfChannelBody>,
    /// "half" or "mean_normal".
    pub fresnel: String,
    /// The total BRDF in sr⁻¹, flattened in the table's C order (the `.npy` values): only in
    /// the GET of one done prediction, not in lists.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub values: Option<Vec<f64>>,
}

impl BrdfBody {
    /// The body of stored parameters (`params.brdf`), `None` for a curve prediction.
    pub fn of_params(params: &Value) -> Option<BrdfBody> {
        let p: BrdfParams = serde_json::from_value(params.get("brdf")?.clone()).ok()?;
        Some(BrdfBody {
            npy_shape: p.layout.npy_shape,
            npy_axes: p.layout.npy_axes,
            theta_l_deg: p.layout.theta_l_deg,
            phi_l_deg: p.layout.phi_l_deg,
            theta_v_deg: p.layout.theta_v_deg,
            phi_v_deg: p.layout.phi_v_deg,
            channels: p
                .channels
                .into_iter()
                .map(|c| BrdfChannelBody {
                    label: c.label,
                    wavelength_um: c.wavelength_um,
                    index: c.index,
                })
                .collect(),
            fresnel: match p.fresnel {
                FresnelAngle::Half => "half",
                FresnelAngle::MeanNormal => "mean_normal",
            }
            .into(),
            values: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schema_names_the_fields_the_request_takes() {
        let s = request_schema();
        let props: Vec<&String> = s["properties"].as_object().unwrap().keys().collect();
        let mut want = vec!["directions", "fresnel", "grid", "wavelengths_um"];
        want.sort();
        let mut got: Vec<&str> = props.iter().map(|s| s.as_str()).collect();
        got.sort();
        assert_eq!(got, want);
        // Every documented field deserialises, and an unknown one is refused.
        let b: BrdfCreate = serde_json::from_value(json!({
            "grid": {"theta_l_deg": [20, 45], "phi_l_deg": {"from": 0, "to": 90, "step": 45},
                     "theta_v_deg": [10], "phi_v_deg": [0]},
            "wavelengths_um": [0.5], "fresnel": "mean_normal"}))
        .unwrap();
        let i = BrdfInput::from(b);
        assert_eq!(i.fresnel, FresnelAngle::MeanNormal);
        let g = i.grid.unwrap().grid("g").unwrap();
        assert_eq!(g.phi_l, vec![0.0, 45.0, 90.0]);
        assert!(serde_json::from_value::<BrdfCreate>(json!({"grid": {"theta": [1]}})).is_err());
        assert!(serde_json::from_value::<BrdfCreate>(json!({"directions": [[1, 2, 3]]})).is_err());
    }
}
