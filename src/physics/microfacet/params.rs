//! Parameters of the shaped-microfacet route, with the thesis's defaults (§7.3) and their
//! validation. Lengths in um.

use super::MicrofacetError;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A value the user fixes, or the automatic choice from the profiles alone (§7.3). In JSON and
/// on the command line: a number or `"auto"`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Choice {
    Auto,
    Value(f64),
}

impl std::str::FromStr for Choice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("auto") {
            return Ok(Choice::Auto);
        }
        match s.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(Choice::Value(v)),
            _ => Err(format!("{s:?} is neither a number nor \"auto\"")),
        }
    }
}

impl Serialize for Choice {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Choice::Auto => s.serialize_str("auto"),
            Choice::Value(v) => s.serialize_f64(*v),
        }
    }
}

impl<'de> Deserialize<'de> for Choice {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Repr {
            Number(f64),
            Text(String),
        }
        match Repr::deserialize(d)? {
            Repr::Number(v) => Ok(Choice::Value(v)),
            // JSON: a number, or exactly "auto" (the API schema's enum; the CLI parse is
            // more forgiving).
            Repr::Text(t) if t == "auto" => Ok(Choice::Auto),
            Repr::Text(t) => Err(serde::de::Error::custom(format!(
                "{t:?}: expected a number or \"auto\""
            ))),
        }
    }
}

/// Which half-vector heights the coefficients are fitted at (§7.2.2).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FitHz {
    /// `n_hz` values evenly spaced over the hz range the request needs (within (0, 1]): the
    /// facet model assumes a rough surface (Eq. 6.4, cross terms vanish), which fails at small
    /// hz where `g = (2k hz σ)²` is small, so hz values that are never evaluated only add model
    /// error.
    #[default]
    Span,
    /// The thesis's choice: `i/n_hz`, i = 1..n_hz, evenly over (0, 1].
    Unit,
}

/// Every knob of the route (thesis §7.1–7.3, §8.5.2). In JSON every field is optional
/// (missing ones take the defaults) and unknown fields are refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Smoothness weight κs (Eq. 7.5, 7.7), dimensionless in this implementation's scaling
    /// (see [`super::fit`]); default the thesis's 5·10³.
    pub kappa_s: Choice,
    /// Anisotropy weight κa (Eq. 7.6), dimensionless; default 0.
    pub kappa_a: f64,
    /// Largest facet radius r_max, um; default 3 um, or from the longest straight segment.
    pub r_max: Choice,
    /// Azimuthal basis size N_α (1: isotropic); default 2. For N_α > 1 the fit raises it to
    /// the smallest even size whose hats sit at every profile direction β and β + π (thesis
    /// §7.1.3; [`super::azimuth_basis`]): 4 for profiles along 0° and 90°.
    pub n_alpha: usize,
    /// Number of disk radii N_Ω; default 16.
    pub n_shape: usize,
    /// Number of slant angles N_θ; default 16.
    pub n_slant: usize,
    /// Frequency bins per profile direction: ω_n = 2πn/W for n = −N..N−1 (thesis: |n| < 256).
    pub freq_cutoff: usize,
    /// Number of hz values fitted jointly; default 8.
    pub n_hz: usize,
    pub fit_hz: FitHz,
    /// Constrain the coefficients to be non-negative (§6.4.1); off by default as in the thesis.
    pub nonneg: bool,
    /// Fit the MACF-bandlimited projections (§8.5.2) instead of the raw ones.
    pub bandlimited: bool,
    /// Put the fitted facet distribution into the report.
    pub facet_distribution: bool,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            kappa_s: Choice::Value(5e3),
            kappa_a: 0.0,
            r_max: Choice::Value(3.0),
            n_alpha: 2,
            n_shape: 16,
            n_slant: 16,
            freq_cutoff: 256,
            n_hz: 8,
            fit_hz: FitHz::Span,
            nonneg: false,
            bandlimited: false,
            facet_distribution: false,
        }
    }
}

/// Limits that keep a request within memory and time on a workstation.
pub const MAX_SHAPES: usize = 64;
pub const MAX_SLANTS: usize = 256;
pub const MAX_ALPHA: usize = 36;
pub const MAX_FREQ_CUTOFF: usize = 4096;
pub const MAX_HZ: usize = 32;
/// Largest dictionary (elements), which bounds the dense least-squares system.
pub const MAX_ELEMENTS: usize = 4096;

impl Params {
    /// Checks ranges for wavelength λ (um); names the field at fault.
    pub fn validate(&self, wavelength: f64) -> Result<(), MicrofacetError> {
        let bad =
            |field: &'static str, why: String| Err(MicrofacetError::BadParameter { field, why });
        if let Choice::Value(k) = self.kappa_s
            && !(k.is_finite() && k >= 0.0)
        {
            return bad("kappa_s", format!("must be a number ≥ 0 or auto, got {k}"));
        }
        if !(self.kappa_a.is_finite() && self.kappa_a >= 0.0) {
            return bad("kappa_a", format!("must be ≥ 0, got {}", self.kappa_a));
        }
        if let Choice::Value(r) = self.r_max {
            if !(r.is_finite() && r > 0.0) {
                return bad("r_max", format!("must be a positive length in um, got {r}"));
            }
            // Valid alone, but not with this wavelength: the request's fields disagree.
            let incompatible = |field: &'static str, why: String| {
                Err(MicrofacetError::Incompatible { field, why })
            };
            if r < wavelength {
                return incompatible(
                    "r_max",
                    format!(
                        "must be at least the wavelength {wavelength} um (the smallest facet radius, Eq. 7.2), got {r} um"
                    ),
                );
            }
            if self.n_shape > 1 && r <= wavelength * 1.01 {
                return incompatible(
                    "r_max",
                    format!(
                        "{r} um leaves no room for {} radii between λ = {wavelength} um and r_max; raise it or use n_shape 1",
                        self.n_shape
                    ),
                );
            }
        }
        let count = |field: &'static str, v: usize, lo: usize, hi: usize| {
            if v < lo || v > hi {
                Err(MicrofacetError::BadParameter {
                    field,
                    why: format!("must be between {lo} and {hi}, got {v}"),
                })
            } else {
                Ok(())
            }
        };
        count("n_shape", self.n_shape, 1, MAX_SHAPES)?;
        count("n_slant", self.n_slant, 1, MAX_SLANTS)?;
        count("n_alpha", self.n_alpha, 1, MAX_ALPHA)?;
        count("freq_cutoff", self.freq_cutoff, 4, MAX_FREQ_CUTOFF)?;
        count("n_hz", self.n_hz, 1, MAX_HZ)?;
        let elements = self.n_shape * (1 + (self.n_slant - 1) * self.n_alpha);
        if elements > MAX_ELEMENTS {
            // Each count is in range; their product is not.
            return Err(MicrofacetError::Incompatible {
                field: "n_shape",
                why: format!(
                    "n_shape × (1 + (n_slant − 1) × n_alpha) = {elements} dictionary elements; at most {MAX_ELEMENTS}"
                ),
            });
        }
        Ok(())
    }
}
